//! The plant process: joins a bus, runs the physics period by period as the time master
//! (lockstep or real time), sends sensor, status and truth-telemetry frames, applies duty
//! frames at their modeled arrival time, obeys host commands, injects faults, and guards
//! the bridges with a drive-side watchdog.
//!
//! Protocol contract with the controller: after each complete, new, valid sensor set the
//! controller sends exactly one duty set. In lockstep the plant waits for it (or a wall-clock
//! timeout, counted as a missed command); the plant knows when its own fault injection
//! spoiled a sensor set and then does not wait.

use crate::faults::{Fault, FaultClass, FaultCounts, FaultState};
use crate::plant::Plant;
use anyhow::{bail, Context};
use can_protocol::bench::{Part, Rejection, SensorSet};
use can_protocol::candump::LogWriter;
use can_protocol::e2e::{E2eReceiver, E2eReceivers, E2eStatus};
use can_protocol::values::{DriveFault, FaultAction, HostCommand, HostState, PlantState};
use can_protocol::wire;
use can_protocol::{
    Bus, BusEvent, BusItem, BusOptions, BusSpec, CanFrame, Catalog, DutySet, MessageEncoder,
    Profile, ProfileCodec,
};
use serde::Deserialize;
use spindle::{Spindle, COILS};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The plant's clock.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Clock {
    /// Virtual time: send sensors, wait for the duty set (or a timeout), integrate.
    Lockstep,
    /// Wall-clock periods on this thread: sleep, then spin to the deadline.
    Realtime,
}

impl std::str::FromStr for Clock {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lockstep" => Ok(Clock::Lockstep),
            "realtime" => Ok(Clock::Realtime),
            _ => Err(format!(
                "unknown clock '{s}' (expected 'lockstep' or 'realtime')"
            )),
        }
    }
}

/// Scheduled cutting.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CutSchedule {
    /// When the board starts feeding, s.
    pub start: f64,
    /// Feed velocity, m/s.
    pub feed: f64,
    /// When the feed stops, s.
    pub stop: Option<f64>,
}

/// Everything a plant run needs.
#[derive(Clone, Debug)]
pub struct PlantConfig {
    /// Bus to join.
    pub bus: BusSpec,
    /// Bus profile of the control frames.
    pub profile: Profile,
    /// Clock.
    pub clock: Clock,
    /// Seed of every random draw.
    pub seed: u64,
    /// The true spindle.
    pub spindle: Spindle,
    /// Simulated duration, s (`None`: until stopped).
    pub duration: Option<f64>,
    /// Periods without a valid duty set before the drive switches the bridges off.
    pub watchdog_periods: u32,
    /// Modeled controller compute time (lockstep), s.
    pub compute_time: f64,
    /// Send TEL_PLANT every n periods (0: never).
    pub telemetry_every: u32,
    /// Wall-clock wait for a missing duty set in lockstep.
    pub lockstep_timeout: Duration,
    /// Wall-clock wait for the controller's heartbeat before starting (lockstep).
    pub wait_controller: Duration,
    /// Wait for the host's heartbeat before starting.
    pub wait_host: bool,
    /// Lockstep: never run ahead of the host's acknowledged time (`HB_HOST.Uptime`) — the
    /// recorder then never falls behind and host commands land within this interval.
    pub pace_host: bool,
    /// Initial spin setpoint, rad/s.
    pub speed: f64,
    /// Cutting.
    pub cut: Option<CutSchedule>,
    /// Scheduled faults.
    pub faults: Vec<Fault>,
    /// Stepped-sine excitation of probe signals (sensitivity measurement).
    pub sweep: Option<crate::sweep::SweepSpec>,
    /// Log every frame sent and received (candump -L format).
    pub candump: Option<PathBuf>,
    /// Write the generated surface (CSV u_m,height_m) at the end.
    pub surface_out: Option<PathBuf>,
    /// Write the run report (JSON) at the end.
    pub report: Option<PathBuf>,
}

impl PlantConfig {
    /// Defaults for a bus and spindle.
    pub fn new(bus: BusSpec, spindle: Spindle) -> PlantConfig {
        PlantConfig {
            bus,
            profile: Profile::Fd,
            clock: Clock::Lockstep,
            seed: 1,
            spindle,
            duration: None,
            watchdog_periods: 4,
            compute_time: 20e-6,
            telemetry_every: 1,
            lockstep_timeout: Duration::from_millis(200),
            wait_controller: Duration::from_secs(10),
            wait_host: false,
            pace_host: false,
            speed: 0.0,
            cut: None,
            faults: Vec::new(),
            sweep: None,
            candump: None,
            surface_out: None,
            report: None,
        }
    }
}

/// The plant TOML file (every key optional; the command line overrides).
#[derive(Deserialize, Default, Debug)]
#[serde(deny_unknown_fields)]
pub struct PlantFile {
    /// Bus.
    pub bus: Option<BusSpec>,
    /// "fd" or "classic".
    pub profile: Option<String>,
    /// "lockstep" or "realtime".
    pub clock: Option<String>,
    /// Seed.
    pub seed: Option<u64>,
    /// Spindle file, relative to this file.
    pub spindle: Option<PathBuf>,
    /// Duration, s.
    pub duration_s: Option<f64>,
    /// Watchdog periods.
    pub watchdog_periods: Option<u32>,
    /// Modeled compute time, µs.
    pub compute_time_us: Option<f64>,
    /// Telemetry decimation.
    pub telemetry_every: Option<u32>,
    /// Initial speed, rpm.
    pub speed_rpm: Option<f64>,
    /// Cutting.
    pub cut: Option<CutFile>,
    /// Faults.
    #[serde(default)]
    pub fault: Vec<FaultFile>,
}

/// `[cut]` of the plant file.
#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
pub struct CutFile {
    /// Start of the feed, s.
    pub start_s: f64,
    /// Feed, m/min.
    pub feed_m_per_min: f64,
    /// End of the feed, s.
    pub stop_s: Option<f64>,
}

/// `[[fault]]` of the plant file.
#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
pub struct FaultFile {
    /// Class (snake_case or the DBC name).
    pub class: String,
    /// Target by name or number.
    pub target: Option<toml::Value>,
    /// Parameter (SI).
    #[serde(default)]
    pub param: f64,
    /// Start, s.
    pub at_s: f64,
    /// Duration, s.
    pub duration_s: Option<f64>,
}

impl FaultFile {
    /// The fault this entry describes; errors say what is wrong.
    pub fn to_fault(&self) -> Result<Fault, String> {
        let class: FaultClass = self.class.parse()?;
        let target = match &self.target {
            None => 0,
            Some(toml::Value::String(s)) => crate::faults::parse_target(class, s)?,
            Some(toml::Value::Integer(n)) => crate::faults::parse_target(class, &n.to_string())?,
            Some(other) => return Err(format!("target must be a name or a number, got {other}")),
        };
        class.check_param(self.param)?;
        if !(self.at_s.is_finite() && self.at_s >= 0.0) {
            return Err(format!("at_s must be ≥ 0, got {}", self.at_s));
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(format!("duration_s must be > 0, got {d}"));
            }
        }
        Ok(Fault {
            class,
            target,
            param: self.param,
            start: self.at_s,
            duration: self.duration_s,
        })
    }
}

/// Read a plant TOML file into a config (the spindle path is relative to the file).
pub fn load_plant_file(path: &Path, bus: BusSpec) -> anyhow::Result<PlantConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let f: PlantFile = spindle::file::parse_toml(&text, &path.display().to_string())?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let spindle = match &f.spindle {
        Some(p) => Spindle::from_file(&dir.join(p))?,
        None => Spindle::nominal(),
    };
    let mut cfg = PlantConfig::new(f.bus.clone().unwrap_or(bus), spindle);
    let at = |key: &str, msg: String| anyhow::anyhow!("{}: key `{key}`: {msg}", path.display());
    if let Some(p) = &f.profile {
        cfg.profile = p.parse().map_err(|e: String| at("profile", e))?;
    }
    if let Some(c) = &f.clock {
        cfg.clock = c.parse().map_err(|e: String| at("clock", e))?;
    }
    if let Some(s) = f.seed {
        cfg.seed = s;
    }
    if let Some(d) = f.duration_s {
        if !(d.is_finite() && d > 0.0) {
            return Err(at("duration_s", format!("must be > 0, got {d}")));
        }
        cfg.duration = Some(d);
    }
    if let Some(n) = f.watchdog_periods {
        if n == 0 {
            return Err(at("watchdog_periods", "must be ≥ 1".into()));
        }
        cfg.watchdog_periods = n;
    }
    if let Some(c) = f.compute_time_us {
        if !(c.is_finite() && c >= 0.0) {
            return Err(at("compute_time_us", format!("must be ≥ 0, got {c}")));
        }
        cfg.compute_time = c * 1e-6;
    }
    if let Some(n) = f.telemetry_every {
        cfg.telemetry_every = n;
    }
    if let Some(r) = f.speed_rpm {
        cfg.speed = rpm(r);
    }
    if let Some(c) = &f.cut {
        if !(c.feed_m_per_min.is_finite() && c.feed_m_per_min >= 0.0) {
            return Err(at(
                "cut.feed_m_per_min",
                format!("must be ≥ 0, got {}", c.feed_m_per_min),
            ));
        }
        cfg.cut = Some(CutSchedule {
            start: c.start_s,
            feed: c.feed_m_per_min / 60.0,
            stop: c.stop_s,
        });
    }
    for (n, ff) in f.fault.iter().enumerate() {
        cfg.faults
            .push(ff.to_fault().map_err(|e| at(&format!("fault[{n}]"), e))?);
    }
    Ok(cfg)
}

/// rpm → rad/s.
pub fn rpm(r: f64) -> f64 {
    r * std::f64::consts::TAU / 60.0
}

/// rad/s → rpm.
pub fn to_rpm(omega: f64) -> f64 {
    omega * 60.0 / std::f64::consts::TAU
}

/// Frames the plant rejected, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Rejections {
    /// Wrong length or format for a known id.
    pub malformed: u64,
    /// CRC mismatch.
    pub bad_crc: u64,
    /// Repeated E2E counter (stale or duplicated).
    pub repeated: u64,
    /// Duty frames lost in transit (E2E counter gaps).
    pub lost: u64,
    /// Host frames with unusable content (unknown command, bad fault).
    pub bad_command: u64,
}

/// What a run did, for the exit report and `--report`.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RunReport {
    /// Clock.
    pub clock: Option<Clock>,
    /// Profile name.
    pub profile: String,
    /// Periods run.
    pub cycles: u64,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Wall time, s.
    pub wall_time_s: f64,
    /// Simulated over wall time.
    pub real_time_factor: f64,
    /// Periods in which no valid duty set arrived while the controller was expected.
    pub missed_commands: u64,
    /// Duty sets applied.
    pub duty_sets: u64,
    /// Drive watchdog trips.
    pub watchdog_trips: u64,
    /// Rejected frames.
    pub rejected: Rejections,
    /// What the fault layer did.
    pub faults: FaultCounts,
    /// Touchdowns on the backup bearings.
    pub touchdowns: u32,
    /// Largest period-start jitter, s (real time).
    pub jitter_max_s: f64,
    /// 99th percentile of the period-start jitter, s (real time).
    pub jitter_p99_s: f64,
    /// Periods that overran their deadline (real time).
    pub overruns: u64,
    /// Mean modeled command latency (sensor frame start → duty applied), s.
    pub latency_mean_s: f64,
    /// Bus counters.
    pub bus: can_protocol::bus::BusStats,
    /// Why the run ended.
    pub end: String,
}

struct Encoders {
    status: MessageEncoder,
    timing: MessageEncoder,
    heartbeat: MessageEncoder,
    telemetry: MessageEncoder,
}

impl Encoders {
    fn new(cat: &Catalog) -> anyhow::Result<Encoders> {
        Ok(Encoders {
            status: MessageEncoder::new(
                cat,
                "DRV_STATUS",
                &[
                    "BridgeEnable",
                    "DriveFault",
                    "FaultCoilMask",
                    "DcLinkVoltage",
                    "WatchdogTrips",
                ],
            )?,
            timing: MessageEncoder::new(
                cat,
                "PLANT_TIMING",
                &["JitterMax", "Overruns", "MissedCommands"],
            )?,
            heartbeat: MessageEncoder::new(cat, "HB_PLANT", &["State", "Cause", "Uptime"])?,
            telemetry: MessageEncoder::new(
                cat,
                "TEL_PLANT",
                &[
                    "SimTime",
                    "TrueY",
                    "TrueZ",
                    "TrueX",
                    "TruePsi",
                    "TrueTheta",
                    "SpinAngle",
                    "SpinSpeed",
                    "ToolY",
                    "ToolZ",
                    "CutForceY",
                    "CutForceZ",
                    "BearingForceYF",
                    "BearingForceZF",
                    "BearingForceYR",
                    "BearingForceZR",
                    "AxialForce",
                    "DcLinkVoltage",
                    "Touchdowns",
                    "Contact",
                ],
            )?,
        })
    }
}

/// Assembles duty sets from duty frames (all frames of a set carry the same counter).
struct DutyAssembler {
    set: DutySet,
    have: Vec<bool>,
    counter: Option<u8>,
    /// Wire time of the set's frames received so far, s.
    wire: f64,
}

impl DutyAssembler {
    fn new(of: usize) -> Self {
        DutyAssembler {
            set: DutySet::default(),
            have: vec![false; of],
            counter: None,
            wire: 0.0,
        }
    }

    /// Note frame `k` of a set with `counter` (its values already decoded into `set`) that
    /// took `wire` seconds on the wire; the set's total wire time when it is complete.
    fn add(&mut self, k: usize, counter: u8, wire: f64) -> Option<f64> {
        if self.counter != Some(counter) {
            self.have.fill(false);
            self.counter = Some(counter);
            self.wire = 0.0;
        }
        self.have[k] = true;
        self.wire += wire;
        if self.have.iter().all(|&h| h) {
            self.have.fill(false);
            self.counter = None;
            Some(std::mem::take(&mut self.wire))
        } else {
            None
        }
    }
}

/// The running plant node.
struct Node {
    cfg: PlantConfig,
    bus: Bus,
    iface: String,
    codec: ProfileCodec,
    enc: Encoders,
    plant: Plant,
    faults: FaultState,
    duty_rx: Vec<E2eReceiver>,
    /// E2E state per host message id.
    host_rx: E2eReceivers,
    assembler: DutyAssembler,
    scratch_sensors: SensorSet,
    /// Duty sets waiting for their arrival time: (time, set).
    pending: Vec<(f64, DutySet)>,
    counters: [u8; 8],
    sensor_counter: u8,
    log: Option<LogWriter<std::io::BufWriter<std::fs::File>>>,
    report: RunReport,
    bridges_latched_off: bool,
    drive_fault: u8,
    /// Coils with an open circuit or a failed bridge (DRV_STATUS.FaultCoilMask).
    fault_coil_mask: u8,
    since_duty: u32,
    ever_duty: bool,
    expect_controller: bool,
    speed_setpoint: f64,
    accel_limit: f64,
    shutdown: bool,
    latency_sum: f64,
    wall_start: Instant,
    last_status: (u8, u8),
    /// Raw duty frames received during the current period (before faults).
    raw_duty_frames: usize,
    /// The fault layer dropped or altered a duty frame this period.
    reply_spoiled: bool,
    /// Time of the current period's sensor frames, s.
    period_start: f64,
    /// Wire time of the current period's sensor frames, s.
    sensor_wire: f64,
    /// Wall-clock instant of the current period's start (real time).
    period_wall: Instant,
    /// Simulated time the host has acknowledged (pacing), s.
    host_ack: f64,
}

const CNT_STATUS: usize = 0;
const CNT_TIMING: usize = 1;
const CNT_HB: usize = 2;
const CNT_TEL: usize = 3;

impl Node {
    fn log_frame(&mut self, t: f64, f: &CanFrame) {
        if let Some(log) = &mut self.log {
            let ns = (t * 1e9).round() as u64;
            if let Err(e) = log.write_frame(ns, &self.iface, f) {
                tracing::error!("candump log: {e}; logging stops");
                self.log = None;
            }
        }
    }

    /// Log time of an event: virtual time in lockstep, wall time in real time.
    fn log_time(&self, sim: f64) -> f64 {
        match self.cfg.clock {
            Clock::Lockstep => sim,
            Clock::Realtime => can_protocol::bus::now_ns() as f64 * 1e-9,
        }
    }

    async fn send_all(&mut self, frames: &[CanFrame]) -> anyhow::Result<()> {
        let t = self.log_time(self.plant.t);
        for f in frames {
            self.bus.send(f).await?;
            self.log_frame(t, f);
        }
        Ok(())
    }

    fn bump(&mut self, k: usize) -> u8 {
        let c = self.counters[k];
        self.counters[k] = c.wrapping_add(1);
        c
    }

    fn heartbeat_state(&self) -> u8 {
        if self.shutdown {
            PlantState::Stopping.code()
        } else if self.bridges_latched_off {
            PlantState::BridgesOff.code()
        } else if !self.ever_duty {
            PlantState::WaitingForController.code()
        } else {
            PlantState::Running.code()
        }
    }

    /// Apply faults and host state to the physics inputs for this period.
    fn update_inputs(&mut self) {
        let t = self.plant.t;
        let s = &self.cfg.spindle;
        let d = self.faults.drive_faults(t, s.workpiece.radial_force_ratio);
        let inp = &mut self.plant.inputs;
        for c in 0..COILS {
            inp.bridge_on[c] = !self.bridges_latched_off && !d.bridge_failed[c];
            inp.coil_open[c] = d.coil_open[c];
        }
        inp.dc_link = s.drive.dc_link * d.dc_link_factor;
        inp.extra_force = d.extra_force;
        inp.extra_unbalance = d.extra_unbalance;
        inp.speed_setpoint = self.speed_setpoint;
        inp.accel_limit = self.accel_limit;
        let fault = if self.bridges_latched_off {
            DriveFault::Watchdog.code()
        } else if d.bridge_failed.iter().any(|&b| b) {
            DriveFault::BridgeFailure.code()
        } else if d.coil_open.iter().any(|&b| b) {
            DriveFault::CoilOpen.code()
        } else if d.dc_link_factor < 0.7 {
            DriveFault::DcLinkUndervoltage.code()
        } else {
            DriveFault::None.code()
        };
        self.drive_fault = fault;
        self.fault_coil_mask = (0..COILS)
            .filter(|&c| d.coil_open[c] || d.bridge_failed[c])
            .fold(0u8, |m, c| m | (1 << c));
        if let Some(cut) = self.cfg.cut {
            if self.plant.board.is_none() && t >= cut.start - 1e-12 {
                self.plant.start_cut(cut.feed);
                tracing::info!(t, feed = cut.feed, "board starts feeding");
            }
            if let Some(stop) = cut.stop {
                if t >= stop - 1e-12 && self.plant.board.as_ref().is_some_and(|b| b.feed > 0.0) {
                    self.plant.stop_feed();
                    tracing::info!(t, "feed stops");
                }
            }
        }
    }

    fn bridge_mask(&self) -> u8 {
        self.plant
            .inputs
            .bridge_on
            .iter()
            .enumerate()
            .fold(0u8, |m, (c, &on)| if on { m | (1 << c) } else { m })
    }

    /// Sample, encode, fault and send this period's frames. Returns whether a reply is due.
    async fn send_period(&mut self, k: u64) -> anyhow::Result<bool> {
        let t = self.plant.t;
        // Probe readings before faults (held by a stuck fault when it starts).
        let clean = self.plant.filtered_probes();
        let sf = self.faults.sensor_faults(t, &clean);
        let mut set = self.plant.sample(&sf);
        set.bridge_enable = self.bridge_mask();
        set.drive_fault = self.drive_fault;
        let mut frames = Vec::with_capacity(4);
        self.codec
            .encode_sensors(&set, self.sensor_counter, &mut frames)?;
        self.sensor_counter = self.sensor_counter.wrapping_add(1);
        let out = self.faults.outgoing(t, frames);
        self.sensor_wire = wire::wire_time(&out.frames, self.cfg.profile.bitrates());
        self.period_start = t;
        // In lockstep, status, heartbeat and telemetry go out before the sensor set: whatever
        // answers the sensor set (the duty set) is then always sent after this period's
        // telemetry, which the recorder stamps it with. In real time the sensor set goes
        // first: on a wire, frames before it would delay it.
        let mut all = Vec::with_capacity(4);
        let period = self.cfg.profile.period();
        let status = (self.bridge_mask(), self.drive_fault);
        // Status 10 times per 100 periods and at every change.
        if k.is_multiple_of(10) || status != self.last_status {
            self.last_status = status;
            let c = self.bump(CNT_STATUS);
            all.push(self.enc.status.encode(
                &[
                    f64::from(status.0),
                    f64::from(status.1),
                    f64::from(self.fault_coil_mask),
                    self.plant.inputs.dc_link,
                    self.report.watchdog_trips as f64,
                ],
                c,
            ));
        }
        let every_100ms = (0.1 / period).round().max(1.0) as u64;
        if k.is_multiple_of(every_100ms) {
            let c = self.bump(CNT_HB);
            let state = self.heartbeat_state();
            all.push(
                self.enc
                    .heartbeat
                    .encode(&[f64::from(state), f64::from(self.drive_fault), t], c),
            );
            let c = self.bump(CNT_TIMING);
            all.push(self.enc.timing.encode(
                &[
                    self.report.jitter_max_s,
                    self.report.overruns as f64,
                    self.report.missed_commands as f64,
                ],
                c,
            ));
        }
        if self.cfg.telemetry_every > 0 && k.is_multiple_of(u64::from(self.cfg.telemetry_every)) {
            let f = self.plant.forces();
            let x = self.plant.x;
            let (ty, tz) = self.plant.tool_centre();
            let contact = f.contact.iter().any(|&c| c);
            let c = self.bump(CNT_TEL);
            all.push(self.enc.telemetry.encode(
                &[
                    t,
                    x[1],
                    x[2],
                    x[0],
                    x[3],
                    x[4],
                    x[10].rem_euclid(std::f64::consts::TAU),
                    x[11],
                    ty,
                    tz,
                    f.cut.fy + self.plant.inputs.extra_force.0,
                    f.cut.fz + self.plant.inputs.extra_force.1,
                    f.bearing[0],
                    f.bearing[1],
                    f.bearing[2],
                    f.bearing[3],
                    f.bearing[4],
                    self.plant.inputs.dc_link,
                    f64::from(self.plant.touchdowns),
                    f64::from(u8::from(contact)),
                ],
                c,
            ));
        }
        let at = match self.cfg.clock {
            Clock::Realtime => 0,
            Clock::Lockstep => all.len(),
        };
        all.splice(at..at, out.frames);
        self.send_all(&all).await?;
        Ok(out.complete)
    }

    /// Handle one received item. Returns true when it was one of the profile's duty frames.
    fn handle(&mut self, item: BusItem, rx_offset: f64) -> bool {
        let r = match item {
            BusItem::Frame(r) => r,
            BusItem::Event(BusEvent::Missed { sender, frames }) => {
                tracing::warn!(sender, frames, "missed frames on the bus");
                return false;
            }
            BusItem::Event(e) => {
                tracing::warn!(?e, "bus event");
                return false;
            }
        };
        let frame = r.frame;
        if self.codec.is_duty_frame(&frame) {
            self.raw_duty_frames += 1;
            let t_now = self.plant.t;
            let out = self.faults.incoming(t_now, frame);
            if out.is_empty() || out.iter().any(|f| *f != frame) {
                // Our own fault injection spoiled this reply: it will not complete.
                self.reply_spoiled = true;
            }
            for f in out {
                self.accept_duty_frame(f, rx_offset);
            }
            return true;
        }
        match Catalog::amb().by_id(frame.id()).map(|m| m.name.as_str()) {
            Some("HOST_MODE") | Some("HOST_SPEED") | Some("HOST_FAULT") => {
                let t = self.log_time(self.plant.t);
                self.log_frame(t, &frame);
                self.host_frame(&frame);
            }
            Some("HB_HOST") => {
                if let Some(Ok((m, v))) = can_protocol::bench::decode_named(Catalog::amb(), &frame)
                {
                    let get = |n: &str| m.signal_index(n).map(|i| v[i]).unwrap_or(0.0);
                    // State 2 = Stopping: the host no longer paces.
                    self.host_ack =
                        if HostState::from_value(get("State")) == Some(HostState::Stopping) {
                            f64::INFINITY
                        } else {
                            self.host_ack.max(get("Uptime"))
                        };
                }
            }
            Some("HB_CTL") => {
                if !self.expect_controller {
                    tracing::info!("controller heartbeat: waiting for duty sets again");
                }
                self.expect_controller = true;
            }
            _ => {}
        }
        false
    }

    fn accept_duty_frame(&mut self, f: CanFrame, rx_offset: f64) {
        let mut duties = self.assembler.set;
        let part = self
            .codec
            .decode(&f, &mut self.scratch_sensors, &mut duties);
        let (k, counter) = match part {
            Ok(Part::Duties { k, counter, .. }) => (k, counter),
            Ok(Part::Sensors { .. }) => return,
            Err(Rejection::BadCrc) => {
                self.report.rejected.bad_crc += 1;
                return;
            }
            Err(Rejection::Malformed(e)) => {
                self.report.rejected.malformed += 1;
                tracing::debug!("malformed duty frame: {e}");
                return;
            }
            Err(Rejection::NotControl) => return,
        };
        match self.duty_rx[k].classify_counter(counter, self.plant.t) {
            E2eStatus::Repeated => {
                self.report.rejected.repeated += 1;
                return;
            }
            E2eStatus::Lost(n) => self.report.rejected.lost += u64::from(n),
            E2eStatus::Ok | E2eStatus::BadCrc => {}
        }
        self.assembler.set = duties;
        let t = self.log_time(self.period_start + rx_offset);
        self.log_frame(t, &f);
        let wire = wire::frame_bits(&f).duration(self.cfg.profile.bitrates());
        if let Some(duty_wire) = self.assembler.add(k, counter, wire) {
            let set = self.assembler.set;
            let extra = self.faults.extra_latency(self.plant.t);
            let arrival = self.period_start + self.sensor_wire + rx_offset + duty_wire + extra;
            self.latency_sum += arrival - self.period_start;
            self.pending.push((arrival, set));
            self.report.duty_sets += 1;
            self.since_duty = 0;
            if !self.ever_duty {
                tracing::info!("first duty set: controller is running");
            }
            self.ever_duty = true;
            self.expect_controller = true;
        }
    }

    fn host_frame(&mut self, frame: &CanFrame) {
        let cat = Catalog::amb();
        let Some(res) = can_protocol::bench::decode_named(cat, frame) else {
            return;
        };
        let (m, v) = match res {
            Ok(x) => x,
            Err(Rejection::BadCrc) => {
                self.report.rejected.bad_crc += 1;
                return;
            }
            Err(_) => {
                self.report.rejected.malformed += 1;
                return;
            }
        };
        if self.host_rx.classify(m, frame, self.plant.t) == E2eStatus::Repeated {
            self.report.rejected.repeated += 1;
            return;
        }
        let get = |name: &str| m.signal_index(name).map(|i| v[i]).unwrap_or(0.0);
        let t = self.plant.t;
        match m.name.as_str() {
            "HOST_MODE" => match HostCommand::from_value(get("Command")) {
                Some(HostCommand::ResetFault) => {
                    // ResetFault: the drive re-arms if the cause is gone.
                    if self.bridges_latched_off {
                        tracing::info!(t, "host reset: bridges re-enabled");
                    }
                    self.bridges_latched_off = false;
                    self.since_duty = 0;
                }
                Some(HostCommand::Shutdown) => {
                    tracing::info!(t, "host shutdown");
                    self.shutdown = true;
                }
                Some(_) => {}
                None => self.report.rejected.bad_command += 1,
            },
            "HOST_SPEED" => {
                self.speed_setpoint = get("SpeedSetpoint");
                self.accel_limit = get("AccelLimit");
                tracing::info!(t, speed = self.speed_setpoint, "speed setpoint");
            }
            "HOST_FAULT" => {
                let code = get("FaultClass") as u8;
                let target = get("FaultTarget") as u8;
                let action = FaultAction::from_value(get("FaultAction"));
                let param = get("FaultParam");
                match (action, FaultClass::from_code(code)) {
                    (Some(FaultAction::ClearAll), _) => self.faults.clear_all(t),
                    (Some(FaultAction::Inject), Some(c))
                        if target <= c.max_target() && c.check_param(param).is_ok() =>
                    {
                        tracing::info!(t, class = %c, target, param, "fault injected by host");
                        self.faults.inject(c, target, param, t);
                    }
                    (Some(FaultAction::Clear), Some(c)) => self.faults.clear(c, target),
                    _ => {
                        tracing::warn!(code, target, ?action, param, "unusable fault command");
                        self.report.rejected.bad_command += 1;
                    }
                }
            }
            _ => {}
        }
    }

    /// Integrate the period [t_k, t_k + T], applying duty sets at their arrival times.
    fn integrate(&mut self, t_end: f64) {
        let apply = !self.bridges_latched_off;
        self.plant.run_period(t_end, &mut self.pending, apply);
    }

    /// Watchdog bookkeeping at the end of a period.
    fn watchdog(&mut self, got_set: bool) {
        if got_set {
            return;
        }
        if self.expect_controller {
            self.report.missed_commands += 1;
        }
        if !self.ever_duty {
            return;
        }
        self.since_duty = self.since_duty.saturating_add(1);
        if self.since_duty >= self.cfg.watchdog_periods && !self.bridges_latched_off {
            self.bridges_latched_off = true;
            self.report.watchdog_trips += 1;
            self.plant.inputs.duty = [0.0; COILS];
            tracing::warn!(
                t = self.plant.t,
                periods = self.since_duty,
                "drive watchdog: no valid duty set, bridges off"
            );
        }
        // A controller silent for long is gone: stop waiting for it in lockstep.
        if self.since_duty >= 4 * self.cfg.watchdog_periods.max(25) {
            self.expect_controller = false;
        }
    }
}

/// Run a plant until its duration, a host shutdown or a stop signal.
pub async fn run(cfg: PlantConfig) -> anyhow::Result<RunReport> {
    let opts = BusOptions {
        // Lockstep: the duty set comes back within the controller's compute time.
        spin: match cfg.clock {
            Clock::Lockstep => can_protocol::bus::LOCKSTEP_SPIN,
            Clock::Realtime => std::time::Duration::ZERO,
        },
        ..BusOptions::default()
    };
    let bus = Bus::open(&cfg.bus, opts)
        .await
        .with_context(|| format!("joining {}", cfg.bus))?;
    let cat = Catalog::amb();
    let codec = ProfileCodec::new(cat, cfg.profile)?;
    let log = match &cfg.candump {
        Some(p) => Some(LogWriter::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        ))),
        None => None,
    };
    let mut plant = Plant::new(&cfg.spindle, cfg.seed);
    plant.inputs.speed_setpoint = cfg.speed;
    if let Some(sw) = &cfg.sweep {
        sw.validate(cfg.profile.period())
            .map_err(|e| anyhow::anyhow!("--sweep {sw}: {e}"))?;
        plant.sweep = Some(crate::sweep::Sweep::new(sw));
    }
    let n_duty = codec.duty_frames();
    let mut node = Node {
        iface: cfg.bus.iface_name().to_string(),
        bus,
        enc: Encoders::new(cat)?,
        plant,
        faults: FaultState::new(cfg.faults.clone(), cfg.seed),
        duty_rx: (0..n_duty).map(|_| E2eReceiver::new(1.0)).collect(),
        host_rx: E2eReceivers::default(),
        assembler: DutyAssembler::new(n_duty),
        scratch_sensors: SensorSet::default(),
        pending: Vec::new(),
        counters: [0; 8],
        sensor_counter: 0,
        log,
        report: RunReport {
            clock: Some(cfg.clock),
            profile: cfg.profile.name().to_string(),
            ..RunReport::default()
        },
        bridges_latched_off: false,
        drive_fault: 0,
        fault_coil_mask: 0,
        since_duty: 0,
        ever_duty: false,
        expect_controller: false,
        speed_setpoint: cfg.speed,
        accel_limit: 0.0,
        shutdown: false,
        latency_sum: 0.0,
        wall_start: Instant::now(),
        last_status: (0xFF, 0xFF),
        raw_duty_frames: 0,
        reply_spoiled: false,
        period_start: 0.0,
        sensor_wire: 0.0,
        period_wall: Instant::now(),
        host_ack: 0.0,
        codec,
        cfg,
    };
    node.wait_start().await?;
    node.wall_start = Instant::now();
    let result = match node.cfg.clock {
        Clock::Lockstep => node.lockstep().await,
        Clock::Realtime => node.realtime().await,
    };
    node.finish(result).await
}

impl Node {
    /// Before the first period: heartbeats while waiting for the controller (and host).
    async fn wait_start(&mut self) -> anyhow::Result<()> {
        let deadline = Instant::now() + self.cfg.wait_controller;
        let mut host_seen = !self.cfg.wait_host;
        let mut last_hb = Instant::now() - Duration::from_secs(1);
        while Instant::now() < deadline && !can_protocol::shell::stop_requested() {
            if self.expect_controller && host_seen {
                return Ok(());
            }
            if last_hb.elapsed() >= Duration::from_millis(100) {
                last_hb = Instant::now();
                let c = self.bump(CNT_HB);
                let f = self.enc.heartbeat.encode(
                    &[f64::from(PlantState::WaitingForController.code()), 0.0, 0.0],
                    c,
                );
                self.bus.send(&f).await?;
            }
            match tokio::time::timeout(Duration::from_millis(20), self.bus.recv()).await {
                Ok(Ok(BusItem::Frame(r))) => {
                    let name = Catalog::amb().by_id(r.frame.id()).map(|m| m.name.clone());
                    match name.as_deref() {
                        Some("HB_CTL") => self.expect_controller = true,
                        Some("HB_HOST") => host_seen = true,
                        Some("HOST_MODE") | Some("HOST_SPEED") | Some("HOST_FAULT") => {
                            self.host_frame(&r.frame)
                        }
                        _ => {}
                    }
                }
                Ok(Ok(_)) | Err(_) => {}
                Ok(Err(e)) => return Err(e.into()),
            }
        }
        if !self.expect_controller {
            tracing::warn!(
                "no controller heartbeat within {:?}: running without waiting for duty sets",
                self.cfg.wait_controller
            );
        }
        Ok(())
    }

    fn done(&self, k: u64) -> Option<&'static str> {
        if can_protocol::shell::stop_requested() {
            return Some("stop signal");
        }
        if self.shutdown {
            return Some("host shutdown");
        }
        if let Some(d) = self.cfg.duration {
            if k as f64 * self.cfg.profile.period() >= d - 1e-9 {
                return Some("duration reached");
            }
        }
        None
    }

    /// Pacing: wait until the host has acknowledged time `t`.
    async fn wait_for_host(&mut self, t: f64) -> anyhow::Result<()> {
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.host_ack < t - 1e-9 && !can_protocol::shell::stop_requested() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                tracing::warn!(t, "host stopped acknowledging for 30 s: pacing off");
                self.cfg.pace_host = false;
                return Ok(());
            }
            match tokio::time::timeout(left.min(Duration::from_millis(100)), self.bus.recv()).await
            {
                Ok(item) => {
                    self.handle(item?, self.cfg.compute_time);
                }
                Err(_) => continue,
            }
        }
        Ok(())
    }

    async fn lockstep(&mut self) -> anyhow::Result<&'static str> {
        let period = self.cfg.profile.period();
        let mut k: u64 = 0;
        loop {
            if let Some(why) = self.done(k) {
                return Ok(why);
            }
            if self.cfg.pace_host {
                self.wait_for_host(k as f64 * period).await?;
            }
            self.update_inputs();
            let reply_due = self.send_period(k).await?;
            self.raw_duty_frames = 0;
            self.reply_spoiled = false;
            let sets_before = self.report.duty_sets;
            let n_duty = self.codec.duty_frames();
            let wait = reply_due && self.expect_controller;
            let deadline = Instant::now() + self.cfg.lockstep_timeout;
            // Wait for the reply if one is due (until a valid set completes, or the fault
            // layer spoiled all of it, or the timeout), then drain what is already there.
            loop {
                let waiting = wait
                    && self.report.duty_sets == sets_before
                    && !(self.reply_spoiled && self.raw_duty_frames >= n_duty);
                let item = if waiting {
                    let left = deadline.saturating_duration_since(Instant::now());
                    match tokio::time::timeout(left, self.bus.recv()).await {
                        Ok(r) => Some(r?),
                        Err(_) => None,
                    }
                } else {
                    self.bus.try_recv()?
                };
                let Some(item) = item else {
                    if waiting {
                        tracing::debug!(k, "lockstep timeout waiting for the duty set");
                        if self.bridges_latched_off {
                            // The watchdog already tripped and the controller is still
                            // silent: stop waiting for it (its heartbeat brings it back).
                            tracing::info!(k, "controller silent after the watchdog: running on");
                            self.expect_controller = false;
                        }
                    }
                    break;
                };
                // Arrival offset in lockstep: the modeled compute time.
                self.handle(item, self.cfg.compute_time);
                if can_protocol::shell::stop_requested() {
                    break;
                }
            }
            let got = self.report.duty_sets > sets_before;
            self.watchdog(got);
            k += 1;
            self.integrate(k as f64 * period);
            self.report.cycles = k;
        }
    }

    async fn realtime(&mut self) -> anyhow::Result<&'static str> {
        let period = self.cfg.profile.period();
        let period_d = Duration::from_secs_f64(period);
        let start = Instant::now();
        let mut jitters: Vec<f64> = Vec::new();
        let mut k: u64 = 0;
        loop {
            if let Some(why) = self.done(k) {
                let mut j = jitters;
                j.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
                if !j.is_empty() {
                    self.report.jitter_p99_s = j[(j.len() * 99 / 100).min(j.len() - 1)];
                }
                return Ok(why);
            }
            let ideal = start + period_d * (k as u32);
            let now = Instant::now();
            let jitter = now.saturating_duration_since(ideal).as_secs_f64();
            jitters.push(jitter);
            self.report.jitter_max_s = self.report.jitter_max_s.max(jitter);
            self.period_wall = now;
            self.update_inputs();
            self.send_period(k).await?;
            self.raw_duty_frames = 0;
            self.reply_spoiled = false;
            let sets_before = self.report.duty_sets;
            let next = ideal + period_d;
            // Spin for the duty set, sleep once it is in, spin the last 100 µs.
            loop {
                let now = Instant::now();
                if now >= next {
                    break;
                }
                match self.bus.try_recv()? {
                    Some(item) => {
                        let offset = self.period_wall.elapsed().as_secs_f64();
                        self.handle(item, offset);
                    }
                    None => {
                        let left = next - now;
                        let settled = self.report.duty_sets > sets_before || self.reply_spoiled;
                        if settled && left > Duration::from_micros(150) {
                            std::thread::sleep(left - Duration::from_micros(100));
                        } else {
                            tokio::task::yield_now().await;
                        }
                    }
                }
            }
            let got = self.report.duty_sets > sets_before;
            self.watchdog(got);
            k += 1;
            self.integrate(k as f64 * period);
            self.report.cycles = k;
            if Instant::now() > next + period_d {
                self.report.overruns += 1;
            }
        }
    }

    async fn finish(mut self, result: anyhow::Result<&'static str>) -> anyhow::Result<RunReport> {
        let end = match &result {
            Ok(why) => why.to_string(),
            Err(e) => format!("error: {e:#}"),
        };
        // Tell the bus we are stopping (best effort).
        self.shutdown = true;
        let c = self.bump(CNT_HB);
        let hb = self.enc.heartbeat.encode(
            &[f64::from(PlantState::Stopping.code()), 0.0, self.plant.t],
            c,
        );
        let _ = self.bus.send(&hb).await;
        self.log_frame(self.log_time(self.plant.t), &hb);
        if let Some(log) = &mut self.log {
            log.flush().context("flushing the candump log")?;
        }
        let wall = self.wall_start.elapsed().as_secs_f64();
        let r = &mut self.report;
        r.sim_time_s = self.plant.t;
        r.wall_time_s = wall;
        r.real_time_factor = if wall > 0.0 { self.plant.t / wall } else { 0.0 };
        r.faults = self.faults.counts;
        r.faults.encoder_counts_missed = self.plant.encoder_counts_missed();
        r.touchdowns = self.plant.touchdowns;
        r.latency_mean_s = if r.duty_sets > 0 {
            self.latency_sum / r.duty_sets as f64
        } else {
            0.0
        };
        r.bus = self.bus.stats();
        r.end = end;
        if let Some(p) = &self.cfg.surface_out {
            write_surface(&self.plant, p)?;
        }
        if let Some(p) = &self.cfg.report {
            std::fs::write(p, serde_json::to_string_pretty(&self.report)?)
                .with_context(|| format!("writing {}", p.display()))?;
        }
        result?;
        Ok(self.report)
    }
}

/// Write the generated surface as CSV (u_m,height_m) over the board.
pub fn write_surface(plant: &Plant, path: &Path) -> anyhow::Result<()> {
    let Some(b) = &plant.board else {
        bail!(
            "no surface to write to {}: the run had no cutting",
            path.display()
        );
    };
    let mut out = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    writeln!(out, "u_m,height_m")?;
    for (u, h) in b.profile(0.0, b.length()) {
        writeln!(out, "{u:.7},{h:.10}")?;
    }
    out.flush()?;
    Ok(())
}
