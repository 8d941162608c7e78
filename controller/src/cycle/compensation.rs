//! The compensations' parts of a control cycle: the probes' tool plane, the prefilter's
//! identification, the learner and the cutting-force feed-forward.

use super::*;
use crate::estimator::Estimate;
use crate::trajectory::smooth_step;
use spindle::workpiece::CutForce;
use spindle::COILS;
use std::f64::consts::TAU;

impl Controller {
    /// The tool-plane y the probes measure (runout-free when the runout is separated), m:
    /// what the prefilter identifies the loop by and the learner learns from (one signal, so
    /// that the response the prefilter hands to the learner is the learner's).
    pub(super) fn tool_y(&self, est: &Estimate, probes: &[f64; 5]) -> f64 {
        let m = self.estimator.measured(probes, est.pose.x);
        let arm = self.spindle.layout.tool - est.pose.x;
        m[1] + arm * m[4]
    }

    /// The prefilter's part of a cycle with a fresh sensor set: identify while tracking with
    /// compensation at full amplitude and before any cut is announced (the cutting force is
    /// not the loop's response).
    pub(super) fn identify(&mut self, est: &Estimate, tool: f64) {
        let Some(f) = self.prefilter.as_mut() else {
            return;
        };
        let t = &self.trajectory;
        if self.state != State::Tracking || t.scale < 1.0 || !t.compensate || self.cut.is_some() {
            // A revolution is identified without a break or not at all.
            f.interrupt();
            return;
        }
        let p = t.phase(est.phi);
        if f.sample(
            p,
            est.omega,
            t.fundamental_order(),
            t.ideal(est.phi).0,
            tool,
            self.saturated,
        ) {
            self.trajectory.prefilter = f.correction.clone();
            if f.done() {
                // The learner's corrections pass through the same loop: it learns with the
                // inverse of the identified response where there is one.
                if let Some(l) = self.learner.as_mut() {
                    l.set_response(&f.response);
                }
            }
        }
    }

    /// The learning compensation's part of a cycle with a fresh sensor set: runout
    /// identification in hover, learning while tracking at full amplitude.
    pub(super) fn learn(&mut self, est: &Estimate, currents: &[f64; COILS], tool_y: f64) {
        let Some(l) = self.learner.as_mut() else {
            return;
        };
        let phi = est.phi.rem_euclid(TAU);
        match self.state {
            State::Hover => {
                let d = [
                    est.disturbance[1],
                    est.disturbance[2],
                    est.disturbance[3],
                    est.disturbance[4],
                ];
                if l.hover_sample(self.tuning.period, phi, est.omega, &d, currents) {
                    let k = self.estimator.stiffness(&l.mean_currents());
                    let est = &self.estimator;
                    l.finish_identification(&k, |q| est.probes_of(q));
                    self.estimator.runout = l.runout.clone();
                }
                if l.revolutions > 0 {
                    l.reset_learning();
                    self.trajectory.learned = Default::default();
                }
            }
            // The learner waits for the prefilter's identification: a correction learned
            // meanwhile would be taken for the loop's response.
            State::Tracking
                if self.trajectory.scale >= 1.0
                    && !self.prefilter.as_ref().is_some_and(|f| {
                        self.trajectory.compensate && self.cut.is_none() && !f.done()
                    }) =>
            {
                let ideal = self.trajectory.ideal(phi).0;
                if l.tracking_sample(phi, est.omega, tool_y - ideal) {
                    self.trajectory.learned = l.correction.clone();
                }
            }
            // A revolution is learned without a break or not at all.
            _ => l.interrupt(),
        }
    }

    /// The cutting-force model's part of a cycle: cut the controller's board with the planned
    /// tips, predict the force the force path's delay ahead (returned as the accelerations
    /// it causes, to be subtracted from the demanded ones) and over the coming period (the
    /// estimator's known inputs at the next sample: the observers' accelerations and the
    /// angle loop's braking).
    pub(super) fn cut_feedforward_step(
        &mut self,
        est: &Estimate,
        base: &[f64; 5],
    ) -> ([f64; 5], CutForce) {
        self.estimator.known = [0.0; 5];
        self.estimator.angle.known_accel = 0.0;
        let theta = self.tuning.force_delay();
        let levitated = matches!(self.state, State::Hover | State::Tracking);
        let (Some(model), true, true) = (self.cut.as_mut(), self.cut_feedforward, levitated) else {
            return ([0.0; 5], CutForce::default());
        };
        let s = smooth_step(self.trajectory.scale);
        let traj = &self.trajectory;
        let plan = |phi: f64| (base[1] + s * traj.ideal(phi).0, base[2]);
        let (phi, omega, t) = (est.phi, est.omega, self.tuning.period);
        let (y, z) = plan(phi);
        model.advance(t, phi, y, z);
        let force = |dt: f64| {
            let p = phi + omega * dt;
            let (y, z) = plan(p);
            model.force(dt, p, omega, y, z)
        };
        let ff = model.accelerations(&force(theta));
        let coming = force(0.5 * t);
        self.estimator.known = model.accelerations(&coming);
        // The spin: the cut's braking and the drive's speed loop pushing back against it (the
        // nominal spindle file's motor model at the estimated speed, with the machine's last
        // speed command), so that the angle loop expects the dip the plant has.
        let drive = self.speed_command.map_or(0.0, |(set, limit)| {
            self.spindle.motor.acceleration(set, limit, omega)
        });
        self.estimator.angle.known_accel = model.spin_acceleration(&coming) + drive;
        (ff, force(0.0))
    }
}
