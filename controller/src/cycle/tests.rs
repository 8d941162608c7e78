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

const DBC: &str = include_str!("../../../can-protocol/amb.dbc");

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

// ----- The table -----

type Sc = (State, Cause);

struct Row {
    name: &'static str,
    setup: fn() -> Bench,
    trigger: fn(&mut Bench),
    /// Transitions announced by the trigger, in order.
    announced: &'static [Sc],
    /// Transitions announced afterwards with nominal sensor sets, over a lift-off or
    /// landing ramp and a little more.
    then: &'static [Sc],
}

use Cause as C;
use State as S;

const HOST_LANDING: &[Sc] = &[(S::Landing, C::HostCommand)];
const LANDED: &[Sc] = &[(S::Idle, C::LandingDone)];
const HOVER: &[Sc] = &[(S::Hover, C::LiftOffDone)];
const IMPLAUSIBLE: &[Sc] = &[(S::Landing, C::Implausible)];
const FAULT_IMPLAUSIBLE: &[Sc] = &[(S::Fault, C::Implausible)];
const LIMIT: &[Sc] = &[(S::Landing, C::LimitExceeded)];
const FAULT_LIMIT: &[Sc] = &[(S::Fault, C::LimitExceeded)];
const DRIVE_LANDING: &[Sc] = &[(S::Landing, C::DriveFault)];
const FAULT_DRIVE: &[Sc] = &[(S::Fault, C::DriveFault)];
const FAULT_TIMEOUT: &[Sc] = &[(S::Fault, C::SensorTimeout)];
const FAULT_E2E: &[Sc] = &[(S::Fault, C::E2eError)];
const NONE: &[Sc] = &[];

fn row(
    name: &'static str,
    setup: fn() -> Bench,
    trigger: fn(&mut Bench),
    announced: &'static [Sc],
    then: &'static [Sc],
) -> Row {
    Row {
        name,
        setup,
        trigger,
        announced,
        then,
    }
}

fn rows() -> Vec<Row> {
    vec![
        // Host commands.
        row(
            "Idle + Levitate",
            idle,
            levitate,
            &[(S::LiftOff, C::HostCommand)],
            HOVER,
        ),
        row("LiftOff + Levitate", lift_off, levitate, NONE, HOVER),
        row("Hover + Levitate", hover, levitate, NONE, NONE),
        row("Tracking + Levitate", tracking, levitate, NONE, NONE),
        row("Landing + Levitate", landing, levitate, NONE, LANDED),
        row("Fault + Levitate", fault, levitate, NONE, NONE),
        row("LiftOff + Land", lift_off, land, HOST_LANDING, LANDED),
        row("Hover + Land", hover, land, HOST_LANDING, LANDED),
        row("Tracking + Land", tracking, land, HOST_LANDING, LANDED),
        row("Idle + Land", idle, land, NONE, NONE),
        row("Fault + Land", fault, land, NONE, NONE),
        row(
            "LiftOff + Shutdown",
            lift_off,
            shutdown,
            HOST_LANDING,
            LANDED,
        ),
        row("Hover + Shutdown", hover, shutdown, HOST_LANDING, LANDED),
        row(
            "Tracking + Shutdown",
            tracking,
            shutdown,
            HOST_LANDING,
            LANDED,
        ),
        row("Idle + Shutdown", idle, shutdown, NONE, NONE),
        row("Fault + Shutdown", fault, shutdown, NONE, NONE),
        row(
            "Hover + TrackOn",
            hover,
            track_on,
            &[(S::Tracking, C::HostCommand)],
            NONE,
        ),
        row("Idle + TrackOn", idle, track_on, NONE, NONE),
        row(
            "LiftOff + TrackOn (not remembered)",
            lift_off,
            track_on,
            HOVER,
            NONE,
        ),
        row("Landing + TrackOn", landing, track_on, LANDED, NONE),
        row("Fault + TrackOn", fault, track_on, NONE, NONE),
        row(
            "Tracking + TrackOff",
            tracking,
            track_off,
            &[(S::Hover, C::HostCommand)],
            NONE,
        ),
        row("Hover + TrackOff", hover, track_off, NONE, NONE),
        row(
            "Fault + ResetFault",
            fault,
            reset_fault,
            &[(S::Idle, C::HostCommand)],
            NONE,
        ),
        row("Idle + ResetFault", idle, reset_fault, NONE, NONE),
        row("Hover + ResetFault", hover, reset_fault, NONE, NONE),
        row(
            "fault Landing + ResetFault",
            fault_landing,
            reset_fault,
            NONE,
            FAULT_IMPLAUSIBLE,
        ),
        // Sensor watchdog.
        row("LiftOff + timeout", lift_off, timeout, FAULT_TIMEOUT, NONE),
        row("Hover + timeout", hover, timeout, FAULT_TIMEOUT, NONE),
        row("Tracking + timeout", tracking, timeout, FAULT_TIMEOUT, NONE),
        row("Landing + timeout", landing, timeout, FAULT_TIMEOUT, NONE),
        row("Idle + timeout", idle, timeout, NONE, NONE),
        row("Fault + timeout", fault, timeout, NONE, NONE),
        // Unusable sets.
        row("LiftOff + 9 bad sets", lift_off, bad_sets, FAULT_E2E, NONE),
        row("Hover + 9 bad sets", hover, bad_sets, FAULT_E2E, NONE),
        row("Tracking + 9 bad sets", tracking, bad_sets, FAULT_E2E, NONE),
        row("Landing + 9 bad sets", landing, bad_sets, FAULT_E2E, NONE),
        row("Idle + 20 bad sets", idle, many_bad_sets, NONE, NONE),
        row("Fault + 20 bad sets", fault, many_bad_sets, NONE, NONE),
        // Drive status.
        row("LiftOff + watchdog", lift_off, watchdog, FAULT_DRIVE, NONE),
        row("Hover + watchdog", hover, watchdog, FAULT_DRIVE, NONE),
        row("Tracking + watchdog", tracking, watchdog, FAULT_DRIVE, NONE),
        row("Landing + watchdog", landing, watchdog, FAULT_DRIVE, NONE),
        row("Idle + watchdog", idle, watchdog, NONE, NONE),
        row(
            "LiftOff + overcurrent",
            lift_off,
            overcurrent,
            DRIVE_LANDING,
            FAULT_DRIVE,
        ),
        row(
            "Hover + overcurrent",
            hover,
            overcurrent,
            DRIVE_LANDING,
            FAULT_DRIVE,
        ),
        row(
            "Tracking + overcurrent",
            tracking,
            overcurrent,
            DRIVE_LANDING,
            FAULT_DRIVE,
        ),
        row(
            "Landing + overcurrent",
            landing,
            overcurrent,
            DRIVE_LANDING,
            FAULT_DRIVE,
        ),
        row(
            "fault Landing + overcurrent",
            fault_landing,
            overcurrent,
            NONE,
            FAULT_IMPLAUSIBLE,
        ),
        row("Idle + overcurrent", idle, overcurrent, NONE, NONE),
        // Probe plausibility.
        row(
            "LiftOff + out of range",
            lift_off,
            out_of_range,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Hover + out of range",
            hover,
            out_of_range,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + out of range",
            tracking,
            out_of_range,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Landing + out of range",
            landing,
            out_of_range,
            NONE,
            LANDED,
        ),
        row("Idle + out of range", idle, out_of_range, NONE, NONE),
        row(
            "Hover + innovation",
            hover,
            jump,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + innovation",
            tracking,
            jump,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row("LiftOff + innovation", lift_off, jump, NONE, HOVER),
        row(
            "Hover + stuck probe",
            hover,
            stuck,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + stuck probe",
            tracking,
            stuck,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row("LiftOff + stuck probe", lift_off, stuck, NONE, HOVER),
        row(
            "Hover + SensValid clear",
            hover,
            invalid,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + SensValid clear",
            tracking,
            invalid,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row("LiftOff + SensValid clear", lift_off, invalid, NONE, HOVER),
        // Current plausibility.
        row(
            "Hover + coil open",
            hover,
            coil_open,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + coil open",
            tracking,
            coil_open,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        // Limits.
        row("Hover + y error", hover, drift_y, LIMIT, FAULT_LIMIT),
        row("Hover + z error", hover, drift_z, LIMIT, FAULT_LIMIT),
        row("Tracking + y error", tracking, drift_y, LIMIT, FAULT_LIMIT),
        row(
            "LiftOff, rotor stays down",
            lift_off,
            stays_down,
            LIMIT,
            FAULT_LIMIT,
        ),
        // Ramp ends.
        row("LiftOff ramp end", lift_off, ramp_end, HOVER, NONE),
        row("host Landing ramp end", landing, ramp_end, LANDED, NONE),
        row(
            "fault Landing ramp end",
            fault_landing,
            ramp_end,
            FAULT_IMPLAUSIBLE,
            NONE,
        ),
    ]
}

#[test]
fn transition_table() {
    let mut failures = Vec::new();
    for r in rows() {
        let mut b = (r.setup)();
        let before = b.sc();
        let n0 = b.ctl.transitions.len();
        (r.trigger)(&mut b);
        let announced = b.ctl.transitions[n0..].to_vec();
        let now = r.announced.last().copied().unwrap_or(before);
        if announced != r.announced || b.sc() != now {
            failures.push(format!(
                "{}: announced {announced:?}, now {:?}; expected {:?}, now {now:?}",
                r.name,
                b.sc(),
                r.announced
            ));
            continue;
        }
        // Afterwards, with nominal sets and the rotor free again.
        b.offset = [0.0; 5];
        b.follow = true;
        b.currents = Currents::Hover;
        let n1 = b.ctl.transitions.len();
        b.run(b.periods(LIFT_TIME.max(LAND_TIME)) + 20);
        let then = b.ctl.transitions[n1..].to_vec();
        let end = r.then.last().copied().unwrap_or(now);
        if then != r.then || b.sc() != end {
            failures.push(format!(
                "{} (afterwards): announced {then:?}, now {:?}; expected {:?}, now {end:?}",
                r.name,
                b.sc(),
                r.then
            ));
        }
    }
    assert!(failures.is_empty(), "\n{}", failures.join("\n"));
}

// ----- Codes and configuration -----

#[test]
fn state_and_cause_codes_are_the_dbcs() {
    let states = [
        S::Init,
        S::Idle,
        S::LiftOff,
        S::Hover,
        S::Tracking,
        S::Landing,
        S::Fault,
    ];
    for (id, signal) in [(0x702, "State"), (0x310, "CtlState")] {
        let table = value_table(id, signal);
        assert_eq!(table.len(), states.len(), "{signal}");
        for s in states {
            assert_eq!(
                s as u8,
                code(id, signal, &format!("{s:?}")),
                "{signal} {s:?}"
            );
        }
    }
    let causes = [
        (C::None, "None"),
        (C::HostCommand, "HostCommand"),
        (C::LiftOffDone, "LiftOffDone"),
        (C::LandingDone, "LandingDone"),
        (C::SensorTimeout, "SensorTimeout"),
        (C::E2eError, "E2EError"),
        (C::Implausible, "Implausible"),
        (C::LimitExceeded, "LimitExceeded"),
        (C::DriveFault, "DriveFault"),
        (C::Startup, "Startup"),
    ];
    assert_eq!(value_table(0x702, "Cause").len(), causes.len());
    for (c, name) in causes {
        assert_eq!(c as u8, code(0x702, "Cause", name), "{name}");
    }
    // The drive's codes mean the same in both frames that carry them.
    assert_eq!(
        value_table(0x120, "DriveFault"),
        value_table(0x180, "DriveFault")
    );
}

#[test]
fn design_limits_are_the_configured_ones() {
    let cfg = ControllerConfig::default_config();
    let l = cfg.limits;
    assert_eq!(l.max_bad_sets, MAX_BAD_SETS);
    assert_eq!(l.stuck_samples, STUCK_SAMPLES);
    assert_eq!(l.current_mismatch, MISMATCH_A);
    assert_eq!(l.current_mismatch_periods, MISMATCH_PERIODS);
    assert!((l.error_limit - ERROR_LIMIT).abs() < 1e-12);
    assert!((l.innovation_limit - INNOVATION_LIMIT).abs() < 1e-12);
    assert_eq!(l.lift_time, LIFT_TIME);
    assert_eq!(l.land_time, LAND_TIME);
    assert_eq!(cfg.spindle.sensors.range, PROBE_RANGE);
    assert_eq!(cfg.trajectory.ramp_time, TRACK_RAMP);
    assert_eq!(cfg.sensor_timeout, std::time::Duration::from_millis(200));
    // The bench's hover currents are §9's: 2.19 A on magnet 1, 1.18 A on the others.
    let h = hover_currents(&cfg.spindle);
    for (k, want) in [2.19, 1.18, 1.18, 2.19, 1.18, 1.18, 1.18, 1.18]
        .into_iter()
        .enumerate()
    {
        assert!((h[k] - want).abs() < 0.01, "coil {}: {}", k + 1, h[k]);
    }
}

#[test]
fn starts_idle_after_startup() {
    let b = Bench::new();
    assert_eq!(b.sc(), (S::Idle, C::Startup));
    assert_eq!(b.ctl.transitions, vec![(S::Idle, C::Startup)]);
    assert!(!b.ctl.finished());
}

// ----- Timing of the ramps -----

#[test]
fn lift_off_reaches_hover_at_the_ramp_end() {
    let mut b = idle();
    b.cmd(Command::Levitate);
    let n = b.run_until_change(2 * b.periods(LIFT_TIME));
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
    let e = b.last.estimate.pose;
    assert!(e.y.abs() < 10e-6 && e.z.abs() < 10e-6, "{e:?}");
    // The ramp ends after lift_time / T periods (1200); the summed ramp time reaches
    // lift_time one period late (see ramps_end_on_their_last_period).
    let want = b.periods(LIFT_TIME);
    assert!(
        matches!(n, Some(k) if (want..=want + 1).contains(&k)),
        "{n:?}"
    );
}

#[test]
fn lift_off_that_converges_late_still_reaches_hover() {
    let mut b = idle();
    b.cmd(Command::Levitate);
    // Held on the backup bearing for 0.4 s of the 0.5 s allowed past the ramp, then free.
    b.follow = false;
    b.currents = Currents::FollowRef;
    b.run(b.periods(LIFT_TIME + 0.4));
    assert_eq!(b.sc(), (S::LiftOff, C::HostCommand));
    b.follow = true;
    let n = b.run_until_change(b.periods(0.1) - 1);
    assert!(n.is_some());
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
}

#[test]
fn lift_off_that_does_not_converge_lands_half_a_second_after_the_ramp_end() {
    let mut b = idle();
    b.cmd(Command::Levitate);
    b.follow = false;
    b.currents = Currents::FollowRef;
    let n = b.run_until_change(2 * b.periods(LIFT_TIME + CONVERGE_GRACE));
    assert_eq!(b.sc(), (S::Landing, C::LimitExceeded));
    // The first period that ends more than 0.5 s after the ramp end.
    assert_eq!(n, Some(b.periods(LIFT_TIME + CONVERGE_GRACE) + 1));
    b.run_until_change(2 * b.periods(LAND_TIME));
    assert_eq!(b.sc(), (S::Fault, C::LimitExceeded));
}

#[test]
fn landing_ends_at_the_end_of_its_ramp() {
    for (name, fault, end) in [
        ("host", false, (S::Idle, C::LandingDone)),
        ("fault", true, (S::Fault, C::Implausible)),
    ] {
        let mut b = hover();
        // The period that starts the landing is its first.
        let n = if fault {
            invalid(&mut b);
            b.run_until_change(2 * b.periods(LAND_TIME)).map(|k| k + 1)
        } else {
            land(&mut b);
            b.run_until_change(2 * b.periods(LAND_TIME))
        };
        assert_eq!(b.sc(), end, "{name}");
        // On the backup bearing: zero duties from now on.
        assert_eq!(b.step().duties, [0.0; COILS], "{name}");
        let want = b.periods(LAND_TIME);
        assert!(
            matches!(n, Some(k) if (want..=want + 1).contains(&k)),
            "{name}: {n:?}"
        );
    }
}

#[test]
fn ramps_end_on_their_last_period() {
    let mut b = idle();
    b.cmd(Command::Levitate);
    let n = b.run_until_change(2 * b.periods(LIFT_TIME));
    assert_eq!(n, Some(b.periods(LIFT_TIME)), "lift-off");
    b.run(100);
    land(&mut b);
    let n = b.run_until_change(2 * b.periods(LAND_TIME));
    assert_eq!(n, Some(b.periods(LAND_TIME)), "landing");
}

// ----- Tracking -----

/// The angle went past `start` (in [0, 2π)) from `prev` to `now` (a small forward step).
fn passes(prev: f64, now: f64, start: f64) -> bool {
    let step = (now - prev).rem_euclid(TAU);
    let to_start = (start - prev).rem_euclid(TAU);
    to_start > 0.0 && to_start <= step
}

#[test]
fn tracking_starts_where_the_angle_passes_the_start_angle() {
    let base = hover();
    for start in [0.5, 3.0, TAU - 0.01, 0.0, -1.0, TAU + 1.0] {
        let mut b = base.clone();
        let s = f64::rem_euclid(start, TAU);
        b.track_on(start);
        let mut prev = b.angle();
        let mut n = 0;
        while b.ctl.state() == S::Hover {
            n += 1;
            assert!(
                n <= b.revolution() + 1,
                "start {start}: not tracking after a revolution"
            );
            b.step();
            let now = b.angle();
            // Tracking from the first sample at or past the start angle, not before.
            assert_eq!(
                b.ctl.state() == S::Tracking,
                passes(prev, now, s),
                "start {start}: {prev} → {now}"
            );
            prev = now;
        }
        assert_eq!(b.sc(), (S::Tracking, C::HostCommand), "start {start}");
        // Amplitude ramps in from zero.
        assert!(b.ctl.trajectory.scale > 0.0 && b.ctl.trajectory.scale < 0.1);
    }
}

#[test]
fn tracking_returns_to_hover_only_after_the_ramp_out() {
    let mut b = tracking();
    b.cmd(Command::TrackOff);
    let mut n = 0;
    while b.ctl.state() == S::Tracking {
        n += 1;
        assert!(n <= 2 * b.periods(TRACK_RAMP), "still tracking");
        let scale = b.ctl.trajectory.scale;
        b.step();
        if b.ctl.state() == S::Hover {
            // The amplitude was already zero when the supervisor decided.
            assert_eq!(scale, 0.0);
        }
    }
    assert_eq!(b.sc(), (S::Hover, C::HostCommand));
    // The ramp-out lasts ramp_time / T periods; the supervisor sees its end on the next.
    let want = b.periods(TRACK_RAMP);
    assert!((want..=want + 1).contains(&n), "{n}");
    // TrackOn during the ramp-out resumes tracking without a transition.
    let mut b = tracking();
    b.cmd(Command::TrackOff);
    b.run(10);
    let n0 = b.ctl.transitions.len();
    b.track_on(0.0);
    b.run(b.periods(TRACK_RAMP) + 10);
    assert_eq!(b.ctl.transitions.len(), n0);
    assert_eq!(b.ctl.trajectory.scale, 1.0);
}

// ----- Fault detectors -----

#[test]
fn e2e_fault_on_the_ninth_unusable_set_in_a_row() {
    let mut b = hover();
    for _ in 0..MAX_BAD_SETS {
        b.step_with(|i| i.fresh = false);
    }
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
    // A usable set starts the count again.
    b.step();
    for _ in 0..MAX_BAD_SETS {
        b.step_with(|i| i.fresh = false);
    }
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
    b.step_with(|i| i.fresh = false);
    assert_eq!(b.sc(), (S::Fault, C::E2eError));
    // Duties zero at once.
    assert_eq!(b.step_with(|i| i.fresh = false).duties, [0.0; COILS]);
}

#[test]
fn drive_faults() {
    let base = hover();
    // Bridges (all or one) switched off by the watchdog: no controlled landing possible.
    for mask in [0x00, 0xFE, 0x7F] {
        let mut b = base.clone();
        let code = drive_fault("Watchdog");
        b.step_with(|i| {
            i.sensors.bridge_enable = mask;
            i.sensors.drive_fault = code;
        });
        assert_eq!(b.sc(), (S::Fault, C::DriveFault), "mask {mask:#x}");
        assert_eq!(b.step().duties, [0.0; COILS]);
    }
    // Any other fault: controlled landing (the code standing), then Fault.
    for name in [
        "Overcurrent",
        "DcLinkUndervoltage",
        "CoilOpen",
        "BridgeFailure",
    ] {
        let mut b = base.clone();
        let code = drive_fault(name);
        assert!(code > 1, "{name}");
        b.step_with(|i| i.sensors.drive_fault = code);
        assert_eq!(b.sc(), (S::Landing, C::DriveFault), "{name}");
        let n0 = b.ctl.transitions.len();
        for _ in 0..b.periods(LAND_TIME) + 2 {
            b.step_with(|i| i.sensors.drive_fault = code);
        }
        assert_eq!(b.sc(), (S::Fault, C::DriveFault), "{name}");
        assert_eq!(
            b.ctl.transitions[n0..],
            [(S::Fault, C::DriveFault)],
            "{name}"
        );
    }
    // Bridges partly off without a fault code: no drive fault.
    let mut b = base.clone();
    for _ in 0..100 {
        b.step_with(|i| i.sensors.bridge_enable = 0x0F);
    }
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
}

#[test]
fn probe_range_threshold_is_99_9_percent() {
    // In LiftOff only the range is checked (no innovation), so the threshold shows alone.
    let base = lift_off();
    for k in 0..5 {
        for sign in [1.0, -1.0] {
            let mut b = base.clone();
            b.step_with(|i| i.sensors.positions[k] = sign * 0.998 * PROBE_RANGE);
            assert_eq!(b.sc(), (S::LiftOff, C::HostCommand), "probe {k}, {sign}");
            let mut b = base.clone();
            b.step_with(|i| i.sensors.positions[k] = sign * RANGE_FRACTION * PROBE_RANGE);
            assert_eq!(b.sc(), (S::Landing, C::Implausible), "probe {k}, {sign}");
        }
    }
}

#[test]
fn innovation_threshold_is_60_um() {
    let base = hover();
    for k in 0..5 {
        for sign in [1.0, -1.0] {
            let mut b = base.clone();
            b.step_with(|i| i.sensors.positions[k] += sign * (INNOVATION_LIMIT - 10e-6));
            assert_eq!(b.sc(), (S::Hover, C::LiftOffDone), "probe {k}, {sign}");
            let mut b = base.clone();
            b.step_with(|i| i.sensors.positions[k] += sign * (INNOVATION_LIMIT + 10e-6));
            assert_eq!(b.sc(), (S::Landing, C::Implausible), "probe {k}, {sign}");
        }
    }
}

/// Hover, probe `k` frozen from the next reading on; the reading (1 = the first of the
/// identical ones) on which the controller lands, if within 100.
fn stuck_detected_at(base: &Bench, k: usize) -> Option<u32> {
    let mut b = base.clone();
    let mut v = None;
    (1..=100).find(|_| {
        b.step_with(|i| i.sensors.positions[k] = *v.get_or_insert(i.sensors.positions[k]));
        b.sc() != (S::Hover, C::LiftOffDone)
    })
}

#[test]
fn stuck_probe_is_not_flagged_before_40_identical_readings() {
    let base = hover();
    for k in 0..5 {
        let n = stuck_detected_at(&base, k);
        assert!(
            matches!(n, Some(n) if n >= STUCK_SAMPLES),
            "probe {k}: landed on identical reading {n:?}"
        );
        // Exactness: stuck_probe_is_flagged_on_the_40th_identical_reading.
        assert!(n <= Some(STUCK_SAMPLES + 1), "probe {k}: {n:?}");
    }
    // Two values alternating: noise-free, but not stuck.
    let mut b = base.clone();
    for j in 0..200 {
        b.step_with(|i| i.sensors.positions[1] = if j % 2 == 0 { 0.1e-6 } else { -0.1e-6 });
    }
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
}

#[test]
fn stuck_probe_is_flagged_on_the_40th_identical_reading() {
    let base = hover();
    for k in 0..5 {
        assert_eq!(
            stuck_detected_at(&base, k),
            Some(STUCK_SAMPLES),
            "probe {k}"
        );
    }
}

#[test]
fn current_mismatch_lands_on_the_201st_fresh_set() {
    let mut base = hover();
    // The references then stay at the hover currents whatever the measured currents do
    // (with the feed-forward the disturbance observer would pull them towards the
    // measurement in this bench, whose rotor ignores the currents).
    base.ctl.limits.disturbance_feedforward = false;
    base.run(100);
    for c in 0..COILS {
        // 0.1 A inside the limit: never.
        let mut b = base.clone();
        let h = b.hover[c];
        for _ in 0..2 * MISMATCH_PERIODS {
            b.step_with(|i| i.sensors.currents[c] = h + MISMATCH_A - 0.1);
        }
        assert_eq!(b.sc(), (S::Hover, C::LiftOffDone), "coil {}", c + 1);
        // 0.1 A beyond it: on the 201st fresh set.
        let mut b = base.clone();
        let bad = |b: &mut Bench| {
            b.step_with(|i| i.sensors.currents[c] = h + MISMATCH_A + 0.1);
        };
        for _ in 0..MISMATCH_PERIODS {
            bad(&mut b);
        }
        assert_eq!(b.sc(), (S::Hover, C::LiftOffDone), "coil {}", c + 1);
        bad(&mut b);
        assert_eq!(b.sc(), (S::Landing, C::Implausible), "coil {}", c + 1);
    }
}

#[test]
fn error_limit_is_150_um() {
    for (name, setup, axis) in [
        ("hover y", hover as fn() -> Bench, 1),
        ("hover z", hover, 2),
        ("tracking y", tracking, 1),
    ] {
        let mut b = setup();
        let from = b.sc();
        let mut n = 0;
        loop {
            n += 1;
            assert!(n < 1000, "{name}: no landing");
            b.offset[axis] += 1e-6;
            let o = b.step();
            let e = (o.ref_y.y - o.estimate.pose.y)
                .abs()
                .max((o.ref_z - o.estimate.pose.z).abs());
            // Lands on the first period with an error beyond the limit, not before.
            assert_eq!(b.sc() != from, e > ERROR_LIMIT, "{name}: error {e}");
            if b.sc() != from {
                break;
            }
        }
        assert_eq!(b.sc(), (S::Landing, C::LimitExceeded), "{name}");
    }
}

// ----- Shutdown and reset -----

#[test]
fn shutdown_finishes_once_down() {
    let mut b = hover();
    b.cmd(Command::Shutdown);
    assert_eq!(b.sc(), (S::Landing, C::HostCommand));
    while b.ctl.state() == S::Landing {
        assert!(!b.ctl.finished());
        b.step();
    }
    assert_eq!(b.sc(), (S::Idle, C::LandingDone));
    assert!(b.ctl.finished());
    for setup in [idle as fn() -> Bench, fault] {
        let mut b = setup();
        let n0 = b.ctl.transitions.len();
        b.cmd(Command::Shutdown);
        assert!(b.ctl.finished());
        assert_eq!(b.ctl.transitions.len(), n0);
    }
}

/// Lift off a rotor tilted by 20 µrad in θ and return the estimated θ in hover.
fn hover_tilt(b: &mut Bench) -> f64 {
    b.offset[4] = 20e-6;
    b.run(100);
    b.cmd(Command::Levitate);
    b.run_until_change(2 * b.periods(LIFT_TIME));
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
    b.run(200);
    b.last.estimate.pose.theta
}

#[test]
fn reset_fault_clears_the_replaced_probe() {
    // Front y out of range in hover: landing with front y replaced by rear y, Fault.
    let mut b = hover();
    out_of_range(&mut b);
    b.run_until_change(2 * b.periods(LAND_TIME));
    assert_eq!(b.sc(), (S::Fault, C::Implausible));
    b.cmd(Command::ResetFault);
    assert_eq!(b.sc(), (S::Idle, C::HostCommand));
    // After the reset every probe counts again: the tilt is seen.
    let theta = hover_tilt(&mut b);
    assert!((theta - 20e-6).abs() < 5e-6, "θ {theta}");
}

// ----- Bugs -----

#[test]
fn host_land_during_a_fault_landing_keeps_the_fault() {
    let mut ends = Vec::new();
    for c in [Command::Land, Command::Shutdown] {
        let mut b = fault_landing();
        b.cmd(c);
        b.run(b.periods(LAND_TIME) + 10);
        ends.push((c, b.sc()));
    }
    assert!(
        ends.iter().all(|e| e.1 == (S::Fault, C::Implausible)),
        "{ends:?}"
    );
}

#[test]
fn probe_out_of_range_outside_a_fault_does_not_degrade_a_later_levitation() {
    let mut b = idle();
    out_of_range(&mut b);
    b.run(100);
    assert_eq!(b.sc(), (S::Idle, C::Startup));
    let idle = hover_tilt(&mut b);
    let mut b = landing();
    out_of_range(&mut b);
    b.run_until_change(2 * b.periods(LAND_TIME));
    assert_eq!(b.sc(), (S::Idle, C::LandingDone));
    let landed = hover_tilt(&mut b);
    // Both see the true 20 µrad.
    assert!(
        [idle, landed].iter().all(|t| (t - 20e-6).abs() < 5e-6),
        "θ after Idle {idle}, after a host landing {landed}"
    );
}
