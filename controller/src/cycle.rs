//! One control cycle, without I/O: estimate → supervisor → references → imposed error
//! dynamics (14) → rigid inverse (15) → allocation (§3.7) → inverse force law (7) →
//! current loop → duties. Plain data in, plain data out.

use crate::current::CurrentLoop;
use crate::cutting::{CutModel, CutPlan};
use crate::estimator::{Estimate, Estimator, ObserverTuning};
use crate::rigid::{allocate, allocate_axial, currents_for, RigidModel};
use crate::trajectory::{smooth_step, Geometry, LagCompensation, Lead, Reference, Trajectory};
use can_protocol::bench::SensorSet;
use spindle::{Pose, Spindle, COILS};
use std::f64::consts::TAU;

/// Supervisor states and transition causes: the DBC's value tables (`CtlState` /
/// `HB_CTL.State`, `HB_CTL.Cause`), defined once in `can_protocol::values`.
pub use can_protocol::values::{CtlCause as Cause, CtlState as State};

/// Host commands (DBC `HOST_MODE.Command` and the other host frames).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Command {
    /// Lift off.
    Levitate,
    /// Land.
    Land,
    /// Start tracking at a spin angle, with or without lag compensation, amplitude ramp.
    TrackOn {
        /// Use lag compensation.
        compensate: bool,
        /// Spin angle at which the ramp-in starts, rad.
        start_angle: f64,
        /// Ramp time, s (0: the configured one).
        ramp_time: f64,
    },
    /// Stop tracking (ramp out, then hover).
    TrackOff,
    /// Leave the fault state.
    ResetFault,
    /// Land and stop.
    Shutdown,
    /// New trajectory geometry.
    Trajectory {
        /// Tool radius, m.
        radius: f64,
        /// N.
        positions: u32,
        /// Edges.
        edges: u32,
        /// Angle of the start of window 1, rad.
        angle_offset: f64,
    },
    /// New lag compensation gains (selects the paper's method, [`Lead::Paper`]).
    Compensation(LagCompensation),
    /// A cut announced by the machine (feed 0: the cut is over).
    Cut(CutPlan),
    /// The machine's speed command to the spindle drive (`HOST_SPEED`), which the
    /// controller hears on the bus: the set speed, rad/s, and its acceleration limit, rad/s²
    /// (0: the drive's own).
    Speed {
        /// Set speed, rad/s.
        setpoint: f64,
        /// Acceleration limit, rad/s² (0: none beyond the drive's).
        accel_limit: f64,
    },
}

/// Error-dynamics poles (λ1, λ2) per axis group, rad/s.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Poles {
    /// y and z.
    pub radial: [f64; 2],
    /// ψ and θ.
    pub tilt: [f64; 2],
    /// x.
    pub axial: [f64; 2],
}

/// Supervisor limits and timings.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Limits {
    /// Lift-off ramp duration, s.
    pub lift_time: f64,
    /// Landing ramp duration, s.
    pub land_time: f64,
    /// Invalid sensor sets in a row bridged by prediction before the fault.
    pub max_bad_sets: u32,
    /// Position error beyond which levitation is unsafe, m.
    pub error_limit: f64,
    /// Probe innovation beyond which a probe is implausible, m.
    pub innovation_limit: f64,
    /// Current error (measured vs reference) that counts as a mismatch, A.
    pub current_mismatch: f64,
    /// Periods of mismatch before the fault.
    pub current_mismatch_periods: u32,
    /// Subtract the observers' disturbance estimate from the demanded accelerations.
    pub disturbance_feedforward: bool,
    /// Identical probe readings in a row that mean a stuck probe.
    pub stuck_samples: u32,
}

/// Controller tuning for one bus profile.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Tuning {
    /// Control period, s.
    pub period: f64,
    /// Error-dynamics poles.
    pub poles: Poles,
    /// Observer.
    pub observer: ObserverTuning,
    /// Current-loop bandwidth, rad/s.
    pub current_bandwidth: f64,
    /// Time from a sensor sample to its duty set taking effect, s.
    pub loop_delay: f64,
}

impl Tuning {
    /// The force path's delay θ: from the sensor sample to the duty taking effect (the loop
    /// delay), then one period over which the current loop moves the current to its new
    /// reference (its model feed-forward L di_ref/dt acts over the period); see
    /// [`Lead::Model`].
    pub fn force_delay(&self) -> f64 {
        self.loop_delay + self.period
    }

    /// The highest frequency the learning compensation may learn, Hz: where the force path's
    /// delay θ alone costs 45° of phase, f = 1/(8θ). The scalar learner converges only where
    /// the loop's phase stays within ±90° (|1 − γT| < 1), and θ is the part of that phase the
    /// model knows for certain (FD: θ = 456 µs, 274 Hz; classic: 1.83 ms, 68 Hz — beyond it a
    /// 250 Hz limit made the learner diverge and the rotor touch down).
    pub fn learning_limit(&self) -> f64 {
        1.0 / (8.0 * self.force_delay())
    }
}

/// One cycle's input.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Input {
    /// The sensor set (only meaningful when `fresh`).
    pub sensors: SensorSet,
    /// A complete, new set that passed the E2E check.
    pub fresh: bool,
    /// DC-link voltage, V.
    pub dc_link: f64,
}

/// One cycle's output.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Output {
    /// Duties of the eight bridges.
    pub duties: [f64; COILS],
    /// Reference currents, A.
    pub current_ref: [f64; COILS],
    /// Demanded bearing forces F_yf, F_zf, F_yr, F_zr, F_x, N.
    pub forces: [f64; 5],
    /// Reference of y.
    pub ref_y: Reference,
    /// Reference of z.
    pub ref_z: f64,
    /// Cutting force (y, z) on the tool the model predicts for this sample, N.
    pub cut_force: (f64, f64),
    /// The estimate.
    pub estimate: Estimate,
}

/// The controller state machine and cascade.
#[derive(Clone, Debug)]
pub struct Controller {
    spindle: Spindle,
    tuning: Tuning,
    limits: Limits,
    model: RigidModel,
    magnets: spindle::Magnets,
    estimator: Estimator,
    current: CurrentLoop,
    /// The trajectory generator.
    pub trajectory: Trajectory,
    state: State,
    cause: Cause,
    /// Transitions not yet announced (state, cause).
    pub transitions: Vec<(State, Cause)>,
    ramp_from: [f64; 5],
    ramp_to: [f64; 5],
    ramp_t: f64,
    ramp_len: f64,
    /// Pose held in hover (x, y, z, ψ, θ).
    hold: [f64; 5],
    pending_track: Option<(bool, f64, f64)>,
    last_phi: f64,
    bad_sets: u32,
    mismatch: u32,
    bad_probe: [bool; 5],
    /// Per probe: last reading and how many samples in a row it was exactly the same.
    repeats: [(f64, u32); 5],
    fault_after_landing: Option<Cause>,
    shutdown: bool,
    last_current_ref: [f64; COILS],
    last_sensors: SensorSet,
    /// Cycles run.
    pub cycles: u64,
    /// Learning compensation (None: off).
    pub learner: Option<crate::learning::Learner>,
    /// Harmonic prefilter of the compensated trajectory (None: off).
    pub prefilter: Option<crate::prefilter::Prefilter>,
    /// Feed the predicted cutting force forward once a cut is announced.
    pub cut_feedforward: bool,
    /// The controller's model of the board being cut (None: no cut announced).
    pub cut: Option<CutModel>,
    /// The machine's last speed command to the drive (set speed rad/s, acceleration limit
    /// rad/s²), heard on the bus.
    pub speed_command: Option<(f64, f64)>,
    /// Duties of the last cycle at their limit (|d| ≥ 99.9 %, the bridges' full voltage).
    saturated: u32,
}

/// Imposed error dynamics (14) per flat output (x, y, z, ψ, θ) with the corrected eq. (13):
/// a = a_ref + (λ1 + λ2)(v_ref − v) + λ1 λ2 (q_ref − q), so that
/// (d/dt + λ1)(d/dt + λ2) e = 0 for e = q_ref − q. (The paper prints
/// ë = (λ1+λ2) ė − λ1 λ1 e: a sign and an index slip.)
#[inline]
pub fn imposed_dynamics(
    poles: &Poles,
    q_ref: &[f64; 5],
    v_ref: &[f64; 5],
    a_ref: &[f64; 5],
    q: &[f64; 5],
    v: &[f64; 5],
) -> [f64; 5] {
    let groups = [
        poles.axial,
        poles.radial,
        poles.radial,
        poles.tilt,
        poles.tilt,
    ];
    std::array::from_fn(|k| {
        let [l1, l2] = groups[k];
        a_ref[k] + (l1 + l2) * (v_ref[k] - v[k]) + l1 * l2 * (q_ref[k] - q[k])
    })
}

fn flat(p: &Pose) -> [f64; 5] {
    [p.x, p.y, p.z, p.psi, p.theta]
}

impl Controller {
    /// A controller for a nominal spindle, tuning, limits and trajectory geometry.
    pub fn new(s: &Spindle, tuning: Tuning, limits: Limits, traj: Trajectory) -> Controller {
        Controller {
            model: RigidModel::new(s),
            magnets: s.magnets(),
            estimator: Estimator::new(s, tuning.period, tuning.observer),
            current: CurrentLoop::new(
                s,
                tuning.period,
                tuning.current_bandwidth,
                tuning.loop_delay,
            ),
            spindle: s.clone(),
            trajectory: traj,
            tuning,
            limits,
            state: State::Idle,
            cause: Cause::Startup,
            transitions: vec![(State::Idle, Cause::Startup)],
            ramp_from: [0.0; 5],
            ramp_to: [0.0; 5],
            ramp_t: 0.0,
            ramp_len: 1.0,
            hold: [0.0; 5],
            pending_track: None,
            last_phi: 0.0,
            bad_sets: 0,
            mismatch: 0,
            bad_probe: [false; 5],
            repeats: [(f64::NAN, 0); 5],
            fault_after_landing: None,
            shutdown: false,
            last_current_ref: [0.0; COILS],
            last_sensors: SensorSet::default(),
            cycles: 0,
            learner: None,
            prefilter: None,
            cut_feedforward: true,
            cut: None,
            speed_command: None,
            saturated: 0,
        }
    }

    /// The nominal spindle with the tool the trajectory is planned for: its radius and edges,
    /// edge 1 pointing down at the middle of cutting window 1 (the trajectory's definition of
    /// the windows), so that the cutting model and the trajectory agree on where the edges are.
    fn cutting_spindle(&self) -> Spindle {
        let mut s = self.spindle.clone();
        let g = self.trajectory.geometry;
        s.tool.radius = g.radius;
        s.tool.edges = g.edges;
        s.tool.edge_offset = self.trajectory.angle_offset + 0.5 * g.phi_l;
        s
    }

    /// Switch the learning compensation on (see [`crate::learning`]). The learned frequencies
    /// stop at the loop model's robustness margin, [`Tuning::learning_limit`], whatever the
    /// configuration asks.
    pub fn enable_learning(&mut self, mut config: crate::learning::LearningConfig) {
        config.max_frequency = config.max_frequency.min(self.tuning.learning_limit());
        self.learner = Some(crate::learning::Learner::new(config));
    }

    /// Switch the harmonic prefilter on (see [`crate::prefilter`]): it identifies the loop in
    /// each compensated tracking phase and corrects the trajectory.
    pub fn enable_prefilter(&mut self, config: crate::prefilter::PrefilterConfig) {
        self.prefilter = Some(crate::prefilter::Prefilter::new(config));
    }

    /// Drop the prefilter's correction and identify the loop afresh.
    fn restart_prefilter(&mut self) {
        self.trajectory.prefilter = Default::default();
        if let Some(f) = self.prefilter.as_mut() {
            f.reset();
        }
    }

    /// The estimator.
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// State now.
    pub fn state(&self) -> State {
        self.state
    }

    /// Cause of the last transition.
    pub fn cause(&self) -> Cause {
        self.cause
    }

    /// True once a shutdown was requested and the rotor is down.
    pub fn finished(&self) -> bool {
        self.shutdown && matches!(self.state, State::Idle | State::Fault)
    }

    /// The tuning.
    pub fn tuning(&self) -> &Tuning {
        &self.tuning
    }

    fn go(&mut self, s: State, c: Cause) {
        if self.state != s || self.cause != c {
            self.state = s;
            self.cause = c;
            self.transitions.push((s, c));
        }
    }

    fn start_ramp(&mut self, from: [f64; 5], to: [f64; 5], len: f64) {
        self.ramp_from = from;
        self.ramp_to = to;
        self.ramp_t = 0.0;
        self.ramp_len = len.max(self.tuning.period);
    }

    /// The resting pose on the backup bearing (just touching).
    fn landing_pose(&self) -> [f64; 5] {
        let c = self.spindle.backup.radial_clearance;
        [0.0, -c - 5e-6, 0.0, 0.0, 0.0]
    }

    fn land(&mut self, cause: Cause, fault: bool) {
        if matches!(self.state, State::Idle | State::Fault) {
            return;
        }
        // A host Land or Shutdown during a fault's landing changes nothing: the landing
        // already runs, and it ends in Fault (only ResetFault leaves a fault).
        if !fault && self.state == State::Landing && self.fault_after_landing.is_some() {
            return;
        }
        let from = self.hold_now();
        let to = self.landing_pose();
        self.start_ramp(from, to, self.limits.land_time);
        self.trajectory.target = 0.0;
        self.trajectory.scale = 0.0;
        self.pending_track = None;
        self.fault_after_landing = fault.then_some(cause);
        self.go(State::Landing, cause);
    }

    fn fault_off(&mut self, cause: Cause) {
        self.trajectory.scale = 0.0;
        self.trajectory.target = 0.0;
        self.pending_track = None;
        self.current.reset();
        self.go(State::Fault, cause);
    }

    fn hold_now(&self) -> [f64; 5] {
        match self.state {
            State::LiftOff | State::Landing => self.ramp_value(),
            State::Hover | State::Tracking => self.hold,
            _ => flat(&self.estimator.pose()),
        }
    }

    fn ramp_value(&self) -> [f64; 5] {
        let s = smooth_step(self.ramp_t / self.ramp_len);
        std::array::from_fn(|k| self.ramp_from[k] + s * (self.ramp_to[k] - self.ramp_from[k]))
    }

    /// Apply a host command.
    pub fn command(&mut self, cmd: Command) {
        match cmd {
            Command::Levitate => {
                if self.state == State::Idle {
                    // A new levitation trusts every probe again and starts its own count of
                    // unusable sets: what was flagged outside a fault (a probe out of range
                    // while resting, sets lost while idle) is checked afresh.
                    self.bad_probe = [false; 5];
                    self.bad_sets = 0;
                    let from = flat(&self.estimator.pose());
                    self.start_ramp(from, [0.0; 5], self.limits.lift_time);
                    self.hold = [0.0; 5];
                    self.current.reset();
                    for o in &mut self.estimator.axes {
                        o.x[2] = 0.0;
                    }
                    self.go(State::LiftOff, Cause::HostCommand);
                }
            }
            Command::Land => self.land(Cause::HostCommand, false),
            Command::TrackOn {
                compensate,
                start_angle,
                ramp_time,
            } => {
                if matches!(self.state, State::Hover | State::Tracking) {
                    self.pending_track = Some((compensate, start_angle.rem_euclid(TAU), ramp_time));
                }
            }
            Command::TrackOff => {
                self.pending_track = None;
                self.trajectory.target = 0.0;
            }
            Command::ResetFault => {
                if self.state == State::Fault {
                    self.bad_sets = 0;
                    self.mismatch = 0;
                    self.bad_probe = [false; 5];
                    self.fault_after_landing = None;
                    self.estimator.reset();
                    self.current.reset();
                    self.go(State::Idle, Cause::HostCommand);
                }
            }
            Command::Shutdown => {
                self.shutdown = true;
                self.land(Cause::HostCommand, false);
            }
            Command::Trajectory {
                radius,
                positions,
                edges,
                angle_offset,
            } => {
                if self.state != State::Tracking {
                    if let Ok(g) = Geometry::from_positions(radius, positions, edges) {
                        self.trajectory.geometry = g;
                        self.trajectory.angle_offset = angle_offset;
                    }
                }
            }
            Command::Compensation(c) => {
                self.trajectory.comp = c;
                self.trajectory.lead = Lead::Paper;
                // The loop the prefilter identified had the other lead: identify it again.
                self.restart_prefilter();
            }
            Command::Speed {
                setpoint,
                accel_limit,
            } => self.speed_command = Some((setpoint, accel_limit)),
            Command::Cut(plan) => {
                let radius = self.trajectory.geometry.radius;
                self.cut = (plan.feed > 0.0 && plan.validate(radius).is_ok())
                    .then(|| CutModel::new(&self.cutting_spindle(), plan));
                self.estimator.known = [0.0; 5];
                self.estimator.angle.known_accel = 0.0;
            }
        }
    }

    /// Note that the sensor stream timed out (the process watchdog).
    pub fn sensor_timeout(&mut self) {
        if !matches!(self.state, State::Idle | State::Fault) {
            self.fault_off(Cause::SensorTimeout);
        }
    }

    fn plausibility(&mut self, s: &SensorSet) -> Option<Cause> {
        let range = self.spindle.sensors.range;
        let pred = self.estimator.pose();
        let expect = [
            pred.at(self.spindle.layout.front_sensor).0,
            pred.at(self.spindle.layout.front_sensor).1,
            pred.at(self.spindle.layout.rear_sensor).0,
            pred.at(self.spindle.layout.rear_sensor).1,
            pred.x,
        ];
        let mut bad = None;
        // Innovation checks only once free of the backup bearing (contact makes the
        // model's prediction poor during lift-off).
        let levitated = matches!(self.state, State::Hover | State::Tracking);
        for (k, (&v, &e)) in s.positions.iter().zip(&expect).enumerate() {
            let out = v.abs() >= range * 0.999;
            let jump = levitated && (v - e).abs() > self.limits.innovation_limit;
            // A live probe always shows noise: the same reading many samples in a row is a
            // stuck probe (or a frozen value upstream).
            let r = &mut self.repeats[k];
            if v == r.0 {
                r.1 += 1;
            } else {
                *r = (v, 0);
            }
            // r.1 counts the repeats after the first reading: `stuck_samples` identical
            // readings in a row are r.1 = stuck_samples − 1.
            let stuck = levitated && r.1 + 1 >= self.limits.stuck_samples;
            if out || jump || stuck {
                self.bad_probe[k] = true;
                bad = Some(Cause::Implausible);
            }
        }
        if !s.valid && levitated {
            bad = Some(Cause::Implausible);
        }
        bad
    }

    /// Probe readings with implausible probes replaced by their mirror in the other plane
    /// (tilt assumed zero) — enough for a controlled landing.
    fn degraded(&self, s: &SensorSet) -> [f64; 5] {
        let mut p = s.positions;
        let mirror = [2usize, 3, 0, 1];
        for k in 0..4 {
            if self.bad_probe[k] && !self.bad_probe[mirror[k]] {
                p[k] = s.positions[mirror[k]];
            }
        }
        if self.bad_probe[4] {
            p[4] = 0.0;
        }
        p
    }

    /// One control cycle.
    pub fn step(&mut self, input: &Input) -> Output {
        self.cycles += 1;
        let t = self.tuning.period;
        let s = if input.fresh {
            self.bad_sets = 0;
            input.sensors
        } else {
            self.bad_sets += 1;
            self.last_sensors
        };
        self.supervise_input(&s, input.fresh);
        let probes = self.degraded(&s);
        let est = if input.fresh {
            self.last_sensors = s;
            self.estimator
                .update(&probes, &s.currents, s.encoder_count, s.encoder_index)
        } else {
            // Bridge a missing set with the observers' prediction.
            self.estimator.predict(&self.last_current_ref)
        };

        self.supervise_timing(&est);
        // Tracking start at the requested angle.
        let phi = est.phi.rem_euclid(TAU);
        self.start_tracking(phi);
        self.last_phi = phi;
        self.trajectory.step_ramp();

        let mut out = Output {
            estimate: est,
            ..Output::default()
        };
        if matches!(self.state, State::Idle | State::Fault | State::Init) {
            self.last_current_ref = [0.0; COILS];
            return out;
        }

        // References.
        let base = match self.state {
            State::LiftOff | State::Landing => self.ramp_value(),
            _ => self.hold,
        };
        let ramp_rate: [f64; 5] = if matches!(self.state, State::LiftOff | State::Landing) {
            let s0 = smooth_step(self.ramp_t / self.ramp_len);
            let s1 = smooth_step((self.ramp_t + t) / self.ramp_len);
            std::array::from_fn(|k| (s1 - s0) / t * (self.ramp_to[k] - self.ramp_from[k]))
        } else {
            [0.0; 5]
        };
        let r = self.trajectory.reference(est.phi, est.omega);
        let mut q_ref = base;
        let mut v_ref = ramp_rate;
        let mut a_ref = [0.0; 5];
        q_ref[1] += r.y;
        v_ref[1] += r.v;
        a_ref[1] += r.a;
        if input.fresh {
            let tool = self.tool_y(&est, &probes);
            self.learn(&est, &s.currents, tool);
            self.identify(&est, tool);
        }
        out.ref_y = Reference {
            y: q_ref[1],
            v: v_ref[1],
            a: a_ref[1],
        };
        out.ref_z = q_ref[2];

        // Imposed error dynamics (14) with the corrected eq. (13):
        // a = a_ref + (λ1+λ2)(v_ref − v) + λ1λ2 (q_ref − q).
        let q = flat(&est.pose);
        let v = flat(&est.rate);
        let mut a = imposed_dynamics(&self.tuning.poles, &q_ref, &v_ref, &a_ref, &q, &v);
        if self.limits.disturbance_feedforward {
            for (ak, d) in a.iter_mut().zip(est.disturbance) {
                *ak -= d;
            }
        }
        let (cut, cut_now) = self.cut_feedforward_step(&est, &base);
        for (ak, ck) in a.iter_mut().zip(cut) {
            *ak -= ck;
        }
        out.cut_force = (cut_now.fy, cut_now.fz);
        if matches!(self.state, State::Hover | State::Tracking)
            && ((q_ref[1] - q[1]).abs() > self.limits.error_limit
                || (q_ref[2] - q[2]).abs() > self.limits.error_limit)
        {
            self.land(Cause::LimitExceeded, true);
        }
        // Rigid inverse (15), corrected: F = M⁻¹ (a − g_vec).
        let f = self.model.inverse(&[a[1], a[2], a[3], a[4]]);
        let fx = self.spindle.rotor.mass * a[0];
        out.forces = [f[0], f[1], f[2], f[3], fx];
        let i_ref = self.current_references(&f, fx, &est, &s.currents, input.fresh);
        out.current_ref = i_ref;
        out.duties = self
            .current
            .step(&i_ref, &s.currents, &est.pose, &est.rate, input.dc_link);
        self.saturated = out.duties.iter().filter(|d| d.abs() >= 0.999).count() as u32;
        self.last_current_ref = i_ref;
        out
    }

    /// The coil current references for the bearing forces `f` and the axial force `fx`:
    /// allocation (§3.7) and the inverse force law (7), and the current plausibility check
    /// against the measured `currents`.
    #[inline]
    fn current_references(
        &mut self,
        f: &[f64; 4],
        fx: f64,
        est: &Estimate,
        currents: &[f64; COILS],
        fresh: bool,
    ) -> [f64; COILS] {
        // Allocation (§3.7) and inverse force law (7).
        let f0 = self.spindle.radial.bias_force;
        let front = allocate(f[0], f[1], f0);
        let rear = allocate(f[2], f[3], f0);
        let axial = allocate_axial(fx, self.spindle.axial.bias_force);
        let magnet_forces = [
            front[0], front[1], front[2], rear[0], rear[1], rear[2], axial[0], axial[1],
        ];
        // With the model lead, invert the force law at the pose expected when the force acts
        // (the force path's delay ahead), not at the sampled one: the bearings' negative
        // stiffness would otherwise act on a gap θ old.
        let force_pose = match self.trajectory.lead {
            Lead::Model { delay } if self.trajectory.compensate => {
                est.pose.advanced(&est.rate, delay)
            }
            _ => est.pose,
        };
        let (i_ref, _limited) = currents_for(
            &self.magnets,
            &magnet_forces,
            &force_pose,
            self.spindle.drive.current_limit,
        );
        // Current plausibility: a coil whose current cannot follow its reference.
        let mismatch = (0..COILS)
            .any(|c| (self.last_current_ref[c] - currents[c]).abs() > self.limits.current_mismatch);
        self.mismatch = if mismatch && fresh {
            self.mismatch + 1
        } else {
            0
        };
        if self.mismatch > self.limits.current_mismatch_periods
            && self.fault_after_landing.is_none()
        {
            self.land(Cause::Implausible, true);
        }
        i_ref
    }
}

mod compensation;
mod supervisor;

#[cfg(test)]
mod tests;
