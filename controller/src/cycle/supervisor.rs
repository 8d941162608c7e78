//! The supervisor's parts of a control cycle: the input's checks, the ramps' and tracking's
//! timing, the start of a tracking phase.

use super::*;

impl Controller {
    /// The input's part of the supervisor: the drive's status, the run of unusable sets and,
    /// for a fresh set, its plausibility.
    #[inline]
    pub(super) fn supervise_input(&mut self, s: &SensorSet, fresh: bool) {
        // Drive status (FD carries it in the sensor frame; classic in DRV_STATUS, which
        // the process merges into the set).
        let levitating = matches!(
            self.state,
            State::LiftOff | State::Hover | State::Tracking | State::Landing
        );
        if levitating && self.cycles > 2 {
            if s.bridge_enable != 0xFF && s.drive_fault == 1 {
                // The drive's watchdog switched the bridges off: nothing left to control.
                self.fault_off(Cause::DriveFault);
            } else if s.drive_fault != 0 && self.fault_after_landing.is_none() {
                self.land(Cause::DriveFault, true);
            }
        }
        if self.bad_sets > self.limits.max_bad_sets && levitating {
            self.fault_off(Cause::E2eError);
        }
        if fresh {
            if let Some(c) = self.plausibility(s) {
                if matches!(self.state, State::Hover | State::Tracking | State::LiftOff) {
                    self.land(c, true);
                }
            }
        }
    }

    /// The supervisor's timing: the end of a lift-off or landing ramp, the end of tracking.
    #[inline]
    pub(super) fn supervise_timing(&mut self, est: &Estimate) {
        let t = self.tuning.period;
        // Supervisor timing.
        match self.state {
            State::LiftOff | State::Landing => {
                self.ramp_t += t;
                // Summed periods fall short of the length by rounding (1200 × 250 µs is just
                // under 0.3 s): the ramp ends on its last period, not one later.
                if self.ramp_t >= self.ramp_len - 1e-6 * t {
                    if self.state == State::LiftOff {
                        let e = est.pose.y.abs().max(est.pose.z.abs());
                        if e < 10e-6 {
                            self.hold = [0.0; 5];
                            self.go(State::Hover, Cause::LiftOffDone);
                        } else if self.ramp_t > self.ramp_len + 0.5 {
                            self.land(Cause::LimitExceeded, true);
                        }
                    } else {
                        match self.fault_after_landing.take() {
                            Some(c) => self.fault_off(c),
                            None => self.go(State::Idle, Cause::LandingDone),
                        }
                        self.current.reset();
                    }
                }
            }
            State::Tracking if self.trajectory.idle() && self.pending_track.is_none() => {
                self.go(State::Hover, Cause::HostCommand);
            }
            _ => {}
        }
    }

    /// Start a requested tracking phase when the spin angle `phi` crosses its start angle.
    #[inline]
    pub(super) fn start_tracking(&mut self, phi: f64) {
        if let Some((comp, start, ramp)) = self.pending_track {
            let crossed = {
                let prev = self.last_phi;
                if prev <= phi {
                    prev < start && start <= phi
                } else {
                    start > prev || start <= phi
                }
            };
            if crossed || self.state == State::Tracking {
                self.trajectory.compensate = comp;
                // A new tracking phase: the prefilter identifies the loop afresh and the
                // learner starts from nothing (both belong to the last phase's speed and lead).
                self.restart_prefilter();
                self.trajectory.learned = Default::default();
                if let Some(l) = self.learner.as_mut() {
                    l.reset_learning();
                }
                if ramp > 0.0 {
                    self.trajectory.ramp_time = ramp;
                }
                self.trajectory.target = 1.0;
                self.pending_track = None;
                self.go(State::Tracking, Cause::HostCommand);
            }
        }
    }
}
