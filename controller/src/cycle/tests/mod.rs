//! Unit tests of the supervisor in [`Controller::command`], [`Controller::sensor_timeout`] and
//! [`Controller::step`] (docs/architecture.md §8.8), driven through the public interface
//! with synthetic sensor sets from a kinematic stand-in for the plant ([`Bench`]).
//!
//! Expected values come from the design, not from the code: the state and cause codes from
//! the DBC value tables (`VAL_ 1794 State/Cause`, `VAL_ 384 DriveFault` in
//! `can-protocol/amb.dbc`), thresholds and timings from §8.8 and `controller/controller.toml`
//! (checked against the loaded configuration by `design_limits_are_the_configured_ones`).
//!
//! # Transition table
//!
//! "levitating" = LiftOff, Hover, Tracking, Landing. A controlled landing ("→ Landing c →
//! Fault c") ramps down over `land_time` and then latches Fault with the landing's cause.
//! Rows are exercised by `transition_table` (one row per from-state) and, for bounds and
//! thresholds, by the focused tests named in the last column.
//!
//! | from | trigger | to | cause | focused test |
//! |---|---|---|---|---|
//! | (new) | `Controller::new` | Idle | Startup | `starts_idle_after_startup` |
//! | Idle | `Levitate` | LiftOff | HostCommand | |
//! | LiftOff | ramp end (`lift_time`, 0.3 s) with \|y\|, \|z\| < 10 µm | Hover | LiftOffDone | `lift_off_reaches_hover_at_the_ramp_end` |
//! | LiftOff | still \|y\| or \|z\| ≥ 10 µm 0.5 s after the ramp end | Landing → Fault | LimitExceeded | `lift_off_that_does_not_converge_lands_half_a_second_after_the_ramp_end` |
//! | Hover | `TrackOn`, then the spin angle passes the start angle | Tracking | HostCommand | `tracking_starts_where_the_angle_passes_the_start_angle` |
//! | Tracking | `TrackOff`, then the amplitude ramp reaches 0 | Hover | HostCommand | `tracking_returns_to_hover_only_after_the_ramp_out` |
//! | LiftOff, Hover, Tracking | `Land` or `Shutdown` | Landing | HostCommand | `shutdown_finishes_once_down` |
//! | Landing (host) | ramp end (`land_time`, 0.3 s) | Idle | LandingDone | `landing_ends_at_the_end_of_its_ramp` |
//! | Landing (fault c) | ramp end | Fault | c | `landing_ends_at_the_end_of_its_ramp` |
//! | Fault | `ResetFault` | Idle | HostCommand | `reset_fault_clears_the_replaced_probe` |
//! | levitating | `sensor_timeout()` (no frame for 200 ms) | Fault | SensorTimeout | |
//! | levitating | 9th unusable set in a row (> `max_bad_sets` = 8) | Fault | E2eError | `e2e_fault_on_the_ninth_unusable_set_in_a_row` |
//! | levitating | bridges not all enabled and `DriveFault` = 1 Watchdog | Fault | DriveFault | `drive_faults` |
//! | levitating, no fault landing | `DriveFault` 2–5 (Overcurrent, DcLinkUndervoltage, CoilOpen, BridgeFailure) | Landing → Fault | DriveFault | `drive_faults` |
//! | LiftOff, Hover, Tracking | a probe at ≥ 99.9 % of its range (1 mm) | Landing → Fault | Implausible | `probe_range_threshold_is_99_9_percent` |
//! | Hover, Tracking | a probe's innovation > 60 µm | Landing → Fault | Implausible | `innovation_threshold_is_60_um` |
//! | Hover, Tracking | a probe reads the same value 40 times in a row | Landing → Fault | Implausible | `stuck_probe_is_not_flagged_before_40_identical_readings` |
//! | Hover, Tracking | `SensValid` clear | Landing → Fault | Implausible | |
//! | Hover, Tracking | a coil's current off its reference by > 1.5 A for > 200 fresh sets | Landing → Fault | Implausible | `current_mismatch_lands_on_the_201st_fresh_set` |
//! | Hover, Tracking | \|y_ref − y\| or \|z_ref − z\| > 150 µm | Landing → Fault | LimitExceeded | `error_limit_is_150_um` |
//!
//! No transition (each also a row of `transition_table`): `Levitate` outside Idle; `Land`,
//! `Shutdown` in Idle or Fault (`Shutdown` then only ends the process); `TrackOn` outside
//! Hover and Tracking (not remembered for later); `TrackOff` in Hover; `ResetFault` outside
//! Fault; `sensor_timeout()`, unusable sets and drive faults in Idle or Fault; a drive fault
//! during a fault landing (the landing keeps its cause); probe checks in Landing, Idle and
//! Fault; innovation, stuck probe and `SensValid` in LiftOff. `Init` (0) is never entered.
//!

use super::*;
use crate::config::ControllerConfig;
use crate::rigid::{allocate, allocate_axial, currents_for};

use Cause as C;
use State as S;

mod detectors;
mod table;
mod timing;

// ----- The design (docs/architecture.md §8.8, §9; controller/controller.toml) -----

/// Unusable sensor sets in a row bridged by prediction; one more is an E2E fault.
const MAX_BAD_SETS: u32 = 8;
/// Identical readings in a row that mean a stuck probe.
const STUCK_SAMPLES: u32 = 40;
/// Current error that counts as a mismatch, A.
const MISMATCH_A: f64 = 1.5;
/// Fresh sets of mismatch tolerated; one more lands.
const MISMATCH_PERIODS: u32 = 200;
/// Reference error that lands, m.
const ERROR_LIMIT: f64 = 150e-6;
/// Probe innovation that lands, m.
const INNOVATION_LIMIT: f64 = 60e-6;
/// Probe range ± (§9), m, and the fraction of it that is implausible.
const PROBE_RANGE: f64 = 1e-3;
const RANGE_FRACTION: f64 = 0.999;
/// Lift-off and landing ramps, s; the time a lift-off may take past its ramp to converge, s.
const LIFT_TIME: f64 = 0.3;
const LAND_TIME: f64 = 0.3;
const CONVERGE_GRACE: f64 = 0.5;
/// Trajectory amplitude ramp, s.
const TRACK_RAMP: f64 = 0.05;

const DBC: &str = include_str!("../../../../can-protocol/amb.dbc");

/// The value table `VAL_ <id> <signal> …` of amb.dbc as (value, name).
fn value_table(id: u32, signal: &str) -> Vec<(u8, String)> {
    let head = format!("VAL_ {id} {signal} ");
    let line = DBC
        .lines()
        .find(|l| l.starts_with(&head))
        .unwrap_or_else(|| panic!("no {head}in amb.dbc"));
    let parts: Vec<&str> = line[head.len()..].split('"').collect();
    parts
        .chunks(2)
        .filter(|c| c.len() == 2)
        .map(|c| {
            let v = c[0].split_whitespace().last().expect("a value");
            (v.parse().expect("a number"), c[1].to_string())
        })
        .collect()
}

/// The code of a named value in a DBC value table.
fn code(id: u32, signal: &str, name: &str) -> u8 {
    value_table(id, signal)
        .into_iter()
        .find(|(_, n)| n == name)
        .unwrap_or_else(|| panic!("{name} not in VAL_ {id} {signal}"))
        .0
}

/// A `DRV_STATUS.DriveFault` code by name.
fn drive_fault(name: &str) -> u8 {
    code(0x180, "DriveFault", name)
}

// ----- The bench -----

/// How the bench's coil currents answer the controller.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Currents {
    /// Zero while the controller is in Idle or Fault (duties zero), otherwise the nominal
    /// hover currents (a rotor held at the centre).
    Hover,
    /// Each coil carries the previous period's reference (an ideal current loop).
    FollowRef,
}

/// A kinematic stand-in for the plant: the rotor sits where the controller's reference puts
/// it one period later, on the backup bearing while the bridges are off; probes carry the
/// nominal 0.2 µm rms noise; the spindle turns at 60 rpm.
#[derive(Clone)]
struct Bench {
    ctl: Controller,
    s: Spindle,
    t: f64,
    /// True pose (x, y, z, ψ, θ) at the next sample.
    pose: [f64; 5],
    /// Displacement added to the pose the rotor takes.
    offset: [f64; 5],
    /// The rotor follows the reference (false: it stays on the backup bearing).
    follow: bool,
    currents: Currents,
    hover: [f64; COILS],
    phi: f64,
    omega: f64,
    rng: u64,
    last: Output,
}

/// The nominal hover currents: bearing forces for zero acceleration (gravity only),
/// allocated with the bias force on the unloaded magnets, through the force law at the
/// centred pose (§8.5, §8.6).
fn hover_currents(s: &Spindle) -> [f64; COILS] {
    let f = RigidModel::new(s).inverse(&[0.0; 4]);
    let f0 = s.radial.bias_force;
    let front = allocate(f[0], f[1], f0);
    let rear = allocate(f[2], f[3], f0);
    let axial = allocate_axial(0.0, s.axial.bias_force);
    let forces = [
        front[0], front[1], front[2], rear[0], rear[1], rear[2], axial[0], axial[1],
    ];
    currents_for(
        &s.magnets(),
        &forces,
        &Pose::default(),
        s.drive.current_limit,
    )
    .0
}

impl Bench {
    /// The default controller (fd profile), in Idle, the rotor on the backup bearing.
    fn new() -> Bench {
        let cfg = ControllerConfig::default_config();
        let ctl = Controller::new(&cfg.spindle, cfg.tuning, cfg.limits, cfg.trajectory.clone());
        let s = cfg.spindle.clone();
        let c = s.backup.radial_clearance;
        Bench {
            hover: hover_currents(&s),
            ctl,
            t: cfg.tuning.period,
            pose: [0.0, -c, 0.0, 0.0, 0.0],
            offset: [0.0; 5],
            follow: true,
            currents: Currents::Hover,
            phi: 0.3,
            omega: TAU,
            rng: 0x2545_f491_4f6c_dd1d,
            last: Output::default(),
            s,
        }
    }

    fn noise(&mut self) -> f64 {
        self.rng = self
            .rng
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        let u = (self.rng >> 11) as f64 / (1u64 << 53) as f64;
        // Uniform, 0.2 µm rms.
        (u - 0.5) * 0.2e-6 * 12f64.sqrt()
    }

    /// The sensor set of the next period.
    fn sample(&mut self) -> Input {
        let prev = self.phi;
        self.phi += self.omega * self.t;
        let counts = self.s.sensors.encoder_counts;
        let count = (self.phi.rem_euclid(TAU) / TAU * f64::from(counts)).floor() as u32 % counts;
        let index = (self.phi / TAU).floor() != (prev / TAU).floor();
        let [x, y, z, psi, theta] = self.pose;
        let p = Pose {
            x,
            y,
            z,
            psi,
            theta,
        };
        let (yf, zf) = p.at(self.s.layout.front_sensor);
        let (yr, zr) = p.at(self.s.layout.rear_sensor);
        let range = self.s.sensors.range;
        let mut positions = [yf, zf, yr, zr, x];
        let mut valid = true;
        for p in &mut positions {
            let v = *p + self.noise();
            valid &= v.abs() < range;
            *p = v.clamp(-range, range);
        }
        let currents = match self.currents {
            Currents::FollowRef => self.last.current_ref,
            Currents::Hover if matches!(self.ctl.state(), State::Idle | State::Fault) => {
                [0.0; COILS]
            }
            Currents::Hover => self.hover,
        };
        Input {
            sensors: SensorSet {
                positions,
                encoder_count: count as u16,
                encoder_index: index,
                valid,
                currents,
                bridge_enable: 0xFF,
                drive_fault: 0,
            },
            fresh: true,
            dc_link: self.s.drive.dc_link,
        }
    }

    /// One period, the sensor set changed by `f` before the controller sees it.
    fn step_with(&mut self, f: impl FnOnce(&mut Input)) -> Output {
        let mut input = self.sample();
        f(&mut input);
        let out = self.ctl.step(&input);
        self.last = out;
        let c = self.s.backup.radial_clearance;
        let down = matches!(self.ctl.state(), State::Idle | State::Fault) || !self.follow;
        let target = if down {
            [0.0, -c, 0.0, 0.0, 0.0]
        } else {
            [0.0, out.ref_y.y.max(-c), out.ref_z, 0.0, 0.0]
        };
        self.pose = std::array::from_fn(|k| target[k] + self.offset[k]);
        out
    }

    fn step(&mut self) -> Output {
        self.step_with(|_| {})
    }

    fn run(&mut self, n: usize) {
        for _ in 0..n {
            self.step();
        }
    }

    /// Periods in a duration that is a whole number of them.
    fn periods(&self, seconds: f64) -> usize {
        (seconds / self.t).round() as usize
    }

    /// Periods in one revolution.
    fn revolution(&self) -> usize {
        (TAU / self.omega / self.t).ceil() as usize
    }

    fn sc(&self) -> (State, Cause) {
        (self.ctl.state(), self.ctl.cause())
    }

    fn cmd(&mut self, c: Command) {
        self.ctl.command(c);
    }

    /// Step until the state or cause changes (at most `max` periods); the periods run.
    fn run_until_change(&mut self, max: usize) -> Option<usize> {
        let from = self.sc();
        (1..=max).find(|_| {
            self.step();
            self.sc() != from
        })
    }

    fn track_on(&mut self, start_angle: f64) {
        self.cmd(Command::TrackOn {
            compensate: false,
            start_angle,
            ramp_time: 0.0,
        });
    }

    /// The estimated spin angle of the last period, in [0, 2π).
    fn angle(&self) -> f64 {
        self.last.estimate.phi.rem_euclid(TAU)
    }
}

// ----- Setups: a bench in each state -----

/// Idle, the angle loop locked (0.2 s on the backup bearing).
fn idle() -> Bench {
    let mut b = Bench::new();
    b.run(800);
    assert_eq!(b.sc(), (State::Idle, Cause::Startup));
    b
}

/// Four periods into the lift-off ramp.
fn lift_off() -> Bench {
    let mut b = idle();
    b.cmd(Command::Levitate);
    b.run(4);
    assert_eq!(b.sc(), (State::LiftOff, Cause::HostCommand));
    b
}

/// Hovering for 0.05 s.
fn hover() -> Bench {
    let mut b = idle();
    b.cmd(Command::Levitate);
    b.run_until_change(2 * b.periods(LIFT_TIME));
    b.run(200);
    assert_eq!(b.sc(), (State::Hover, Cause::LiftOffDone));
    b
}

/// Tracking at full amplitude.
fn tracking() -> Bench {
    let mut b = hover();
    b.track_on(b.angle() + 0.5);
    b.run_until_change(b.revolution());
    b.run(b.periods(TRACK_RAMP) + 10);
    assert_eq!(b.sc(), (State::Tracking, Cause::HostCommand));
    assert_eq!(b.ctl.trajectory.scale, 1.0);
    b
}

/// Four periods into a landing the host asked for.
fn landing() -> Bench {
    let mut b = hover();
    b.cmd(Command::Land);
    b.run(4);
    assert_eq!(b.sc(), (State::Landing, Cause::HostCommand));
    b
}

/// Four periods into a landing after a fault (SensValid clear).
fn fault_landing() -> Bench {
    let mut b = hover();
    b.step_with(|i| i.sensors.valid = false);
    b.run(4);
    assert_eq!(b.sc(), (State::Landing, Cause::Implausible));
    b
}

/// Latched fault (the drive's watchdog in hover; a cause no row's trigger has).
fn fault() -> Bench {
    let mut b = hover();
    watchdog(&mut b);
    b.run(4);
    assert_eq!(b.sc(), (State::Fault, Cause::DriveFault));
    b
}

// ----- Triggers -----

fn levitate(b: &mut Bench) {
    b.cmd(Command::Levitate);
}
fn land(b: &mut Bench) {
    b.cmd(Command::Land);
}
fn shutdown(b: &mut Bench) {
    b.cmd(Command::Shutdown);
}
/// TrackOn half a radian ahead, then one revolution.
fn track_on(b: &mut Bench) {
    b.track_on(b.angle() + 0.5);
    b.run(b.revolution());
}
/// TrackOff, then the amplitude ramp and two periods.
fn track_off(b: &mut Bench) {
    b.cmd(Command::TrackOff);
    b.run(b.periods(TRACK_RAMP) + 2);
}
fn reset_fault(b: &mut Bench) {
    b.cmd(Command::ResetFault);
}
fn timeout(b: &mut Bench) {
    b.ctl.sensor_timeout();
}
/// One more unusable set in a row than tolerated.
fn bad_sets(b: &mut Bench) {
    for _ in 0..=MAX_BAD_SETS {
        b.step_with(|i| i.fresh = false);
    }
}
/// Twenty unusable sets in a row.
fn many_bad_sets(b: &mut Bench) {
    for _ in 0..20 {
        b.step_with(|i| i.fresh = false);
    }
}
fn watchdog(b: &mut Bench) {
    let code = drive_fault("Watchdog");
    b.step_with(|i| {
        i.sensors.bridge_enable = 0;
        i.sensors.drive_fault = code;
    });
}
fn overcurrent(b: &mut Bench) {
    let code = drive_fault("Overcurrent");
    b.step_with(|i| i.sensors.drive_fault = code);
}
/// Front y at the end of its range for one sample.
fn out_of_range(b: &mut Bench) {
    b.step_with(|i| i.sensors.positions[0] = PROBE_RANGE);
}
/// Rear z 70 µm off for one sample.
fn jump(b: &mut Bench) {
    b.step_with(|i| i.sensors.positions[3] += INNOVATION_LIMIT + 10e-6);
}
/// Rear y frozen for 45 samples.
fn stuck(b: &mut Bench) {
    let mut v = None;
    for _ in 0..45 {
        b.step_with(|i| i.sensors.positions[2] = *v.get_or_insert(i.sensors.positions[2]));
    }
}
fn invalid(b: &mut Bench) {
    b.step_with(|i| i.sensors.valid = false);
}
/// Coil 1 open (measured 0 A) for one set more than tolerated. Without the disturbance
/// feed-forward: the bench's rotor does not answer forces, so the disturbance observer
/// would explain the missing force away and pull the reference down to the measurement.
fn coil_open(b: &mut Bench) {
    b.ctl.limits.disturbance_feedforward = false;
    for _ in 0..=MISMATCH_PERIODS {
        b.step_with(|i| i.sensors.currents[0] = 0.0);
    }
}
/// The rotor pushed away 1 µm per period along `axis` until the state changes.
fn drift(b: &mut Bench, axis: usize) {
    let from = b.sc();
    for _ in 0..1000 {
        b.offset[axis] += 1e-6;
        b.step();
        if b.sc() != from {
            return;
        }
    }
}
fn drift_y(b: &mut Bench) {
    drift(b, 1);
}
fn drift_z(b: &mut Bench) {
    drift(b, 2);
}
/// The rotor stays on the backup bearing (the currents follow their references).
fn stays_down(b: &mut Bench) {
    b.follow = false;
    b.currents = Currents::FollowRef;
    b.run_until_change(b.periods(LIFT_TIME + CONVERGE_GRACE) + 10);
}
/// Until the lift-off or landing ramp ends.
fn ramp_end(b: &mut Bench) {
    b.run_until_change(b.periods(LIFT_TIME.max(LAND_TIME)) + 10);
}
