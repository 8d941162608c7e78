//! The plant process's configuration: the clock, the CLI's values, the plant file
//! (`--config`), the cut schedule and the faults, validated before the bus is joined.

use crate::faults::{Fault, FaultClass};
use anyhow::Context;
use can_protocol::{BusSpec, Profile};
use serde::Deserialize;
use spindle::Spindle;
use std::path::{Path, PathBuf};
use std::time::Duration;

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
