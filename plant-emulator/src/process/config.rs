//! The plant process's configuration: the clock, the CLI's values, the plant file
//! (`--config`), the cut schedule and the faults, validated before the bus is joined.

use crate::faults::{Fault, FaultClass};
use anyhow::Context;
use can_protocol::messages::TelPlant;
use can_protocol::Message as _;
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
    type Err = can_protocol::error::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lockstep" => Ok(Clock::Lockstep),
            "realtime" => Ok(Clock::Realtime),
            _ => Err(can_protocol::error::UnknownName::new(
                "clock",
                s,
                ["lockstep", "realtime"],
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

/// A value of the plant file or command line that the plant cannot take.
#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum ValueError {
    /// Outside its range.
    #[error("{what} must be {expected}, got {got}")]
    Range {
        /// The value's name (start, feed, stop, speed).
        what: &'static str,
        /// The range, in words and the unit the user gives it in.
        expected: String,
        /// The value as given.
        got: f64,
    },
}

/// The fastest feed the plant takes, m/min: above the feed of any moulder or planer (they
/// reach a few hundred m/min); a larger one is a typo (1e308 was accepted and overflowed).
pub const MAX_FEED_M_PER_MIN: f64 = 600.0;

impl CutSchedule {
    /// A cut from its values as a user gives them (start s, feed m/min, stop s), checked for
    /// the plant file and the command line alike: start finite and ≥ 0, feed finite in
    /// [0, [`MAX_FEED_M_PER_MIN`]], stop finite and after the start. The error names the value.
    pub fn checked(
        start_s: f64,
        feed_m_per_min: f64,
        stop_s: Option<f64>,
    ) -> Result<CutSchedule, ValueError> {
        let range = |what, expected: String, got| ValueError::Range {
            what,
            expected,
            got,
        };
        if !(start_s.is_finite() && start_s >= 0.0) {
            return Err(range("start", "≥ 0 s".into(), start_s));
        }
        if !(feed_m_per_min.is_finite() && (0.0..=MAX_FEED_M_PER_MIN).contains(&feed_m_per_min)) {
            return Err(range(
                "feed",
                format!("in [0, {MAX_FEED_M_PER_MIN}] m/min"),
                feed_m_per_min,
            ));
        }
        if let Some(stop) = stop_s {
            if !(stop.is_finite() && stop > start_s) {
                return Err(range(
                    "stop",
                    format!("after the start ({start_s} s)"),
                    stop,
                ));
            }
        }
        Ok(CutSchedule {
            start: start_s,
            feed: feed_m_per_min / 60.0,
            stop: stop_s,
        })
    }
}

/// An initial spin speed given in rpm, checked (plant file and command line alike): finite and
/// within what TEL_PLANT.SpinSpeed reports (amb.dbc). Returns it in rad/s.
pub fn initial_speed(r: f64) -> Result<f64, ValueError> {
    let omega = rpm(r);
    let (lo, hi) = TelPlant::range(TelPlant::SPIN_SPEED);
    if r.is_finite() && (lo..=hi).contains(&omega) {
        Ok(omega)
    } else {
        Err(ValueError::Range {
            what: "speed",
            expected: format!(
                "within what TEL_PLANT.SpinSpeed carries ({:.0} to {:.0} rpm)",
                to_rpm(lo),
                to_rpm(hi)
            ),
            got: r,
        })
    }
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
    /// Lockstep: the wall time, in all, that waits for missing duty sets may take; once it is
    /// spent the plant runs on without waiting for the controller (`None`: no bound).
    pub lockstep_budget: Option<Duration>,
    /// Lockstep: integrate a period up to the earliest arrival of its duty set while the
    /// controller computes that set (false: only once the set is in; the same results, for
    /// checking exactly that).
    pub integrate_ahead: bool,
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
    /// A foreign drive's frame layout to speak instead of `amb.dbc`'s control frames: a
    /// layout file ([`load_layout`]).
    pub layout: Option<PathBuf>,
}

/// The drive's watchdog by default: periods without a valid duty set before the bridges are
/// latched off (1 ms at the FD profile's 4 kHz).
pub const DEFAULT_WATCHDOG_PERIODS: u32 = 4;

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
            watchdog_periods: DEFAULT_WATCHDOG_PERIODS,
            compute_time: can_protocol::bench::NOMINAL_COMPUTE_TIME,
            telemetry_every: 1,
            lockstep_timeout: Duration::from_millis(200),
            lockstep_budget: None,
            integrate_ahead: true,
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
            layout: None,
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
    pub fn to_fault(&self) -> Result<Fault, crate::faults::FaultError> {
        use crate::faults::FaultError;
        let class: FaultClass = self.class.parse()?;
        let target = match &self.target {
            None => 0,
            Some(toml::Value::String(s)) => crate::faults::parse_target(class, s)?,
            Some(toml::Value::Integer(n)) => crate::faults::parse_target(class, &n.to_string())?,
            Some(other) => return Err(FaultError::TargetType(other.to_string())),
        };
        class.check_param(self.param)?;
        if !(self.at_s.is_finite() && self.at_s >= 0.0) {
            return Err(FaultError::Time {
                what: "at_s",
                bound: "≥ 0",
                value: self.at_s,
            });
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(FaultError::Time {
                    what: "duration_s",
                    bound: "> 0",
                    value: d,
                });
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

/// The example plant file (`plant-emulator/examples/plant.toml`): every key, documented.
pub const EXAMPLE_TOML: &str = include_str!("../../examples/plant.toml");

/// A layout file: the drive's DBC (a path relative to the file) and the signal mapping of its
/// sensor and duty messages, in the format of the controller's `[mapping]`
/// (`can_protocol::mapping`), e.g. `plant-emulator/examples/drive-b/layout.toml`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LayoutFile {
    dbc: PathBuf,
    mapping: can_protocol::mapping::MappingFile,
}

/// Read a layout file into the codec of the drive's side of its mapping.
pub fn load_layout(path: &Path) -> anyhow::Result<can_protocol::mapping::MappedCodec> {
    let text = spindle::file::read_text(path)?;
    let f: LayoutFile = toml::from_str(&text).with_context(|| format!("{}", path.display()))?;
    let dbc = path.parent().unwrap_or(Path::new(".")).join(&f.dbc);
    let cat = can_protocol::Catalog::from_file(&dbc)
        .with_context(|| format!("{}: dbc = {}", path.display(), f.dbc.display()))?;
    can_protocol::mapping::MappedCodec::new(&cat, &f.mapping)
        .with_context(|| format!("{}: [mapping]", path.display()))
}

/// Read a plant TOML file into a config (the spindle path is relative to the file).
pub fn load_plant_file(path: &Path, bus: BusSpec) -> anyhow::Result<PlantConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    parse_plant_file(&text, path, bus)
}

/// A plant file's text into a config, as if read from `path` (which errors name, and the
/// spindle path is relative to): every value checked, the error naming the file and key.
pub fn parse_plant_file(text: &str, path: &Path, bus: BusSpec) -> anyhow::Result<PlantConfig> {
    let f: PlantFile = spindle::file::parse_toml(text, &path.display().to_string())?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let spindle = match &f.spindle {
        Some(p) => Spindle::from_file(&dir.join(p))?,
        None => Spindle::nominal(),
    };
    let mut cfg = PlantConfig::new(f.bus.clone().unwrap_or(bus), spindle);
    let at = |key: &str, msg: String| anyhow::anyhow!("{}: key `{key}`: {msg}", path.display());
    if let Some(p) = &f.profile {
        cfg.profile = p
            .parse()
            .map_err(|e: can_protocol::error::UnknownName| at("profile", e.to_string()))?;
    }
    if let Some(c) = &f.clock {
        cfg.clock = c
            .parse()
            .map_err(|e: can_protocol::error::UnknownName| at("clock", e.to_string()))?;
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
        cfg.speed = initial_speed(r).map_err(|e| at("speed_rpm", e.to_string()))?;
    }
    if let Some(c) = &f.cut {
        cfg.cut = Some(
            CutSchedule::checked(c.start_s, c.feed_m_per_min, c.stop_s)
                .map_err(|e| at("cut", e.to_string()))?,
        );
    }
    for (n, ff) in f.fault.iter().enumerate() {
        cfg.faults.push(
            ff.to_fault()
                .map_err(|e| at(&format!("fault[{n}]"), e.to_string()))?,
        );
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

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> anyhow::Result<PlantConfig> {
        parse_plant_file(text, Path::new("p.toml"), "local:x".parse().unwrap())
    }

    #[test]
    fn the_example_loads_with_its_values() {
        let c = load(EXAMPLE_TOML).unwrap();
        assert_eq!(c.duration, Some(2.0));
        assert!((c.speed - 100.0 * std::f64::consts::TAU / 60.0).abs() < 1e-12);
        let cut = c.cut.unwrap();
        assert_eq!((cut.start, cut.stop), (0.5, Some(1.8)));
        assert!((cut.feed - 0.785 / 60.0).abs() < 1e-15);
        assert_eq!(c.faults.len(), 1);
    }

    #[test]
    fn impossible_values_name_the_file_and_key() {
        for (from, to, key) in [
            ("speed_rpm = 100.0", "speed_rpm = nan", "speed_rpm"),
            // TEL_PLANT.SpinSpeed carries ±21 474 rad/s (±205 063 rpm).
            ("speed_rpm = 100.0", "speed_rpm = 1e308", "speed_rpm"),
            ("speed_rpm = 100.0", "speed_rpm = -210000", "speed_rpm"),
            ("feed_m_per_min = 0.785", "feed_m_per_min = 1e308", "cut"),
            ("feed_m_per_min = 0.785", "feed_m_per_min = -1", "cut"),
            ("feed_m_per_min = 0.785", "feed_m_per_min = 601", "cut"),
            ("start_s = 0.5", "start_s = -1", "cut"),
            ("start_s = 0.5", "start_s = nan", "cut"),
            ("stop_s = 1.8", "stop_s = 0.4", "cut"),
            ("duration_s = 2.0", "duration_s = 0", "duration_s"),
            (
                "compute_time_us = 20.0",
                "compute_time_us = -1",
                "compute_time_us",
            ),
            (
                "watchdog_periods = 4",
                "watchdog_periods = 0",
                "watchdog_periods",
            ),
        ] {
            assert!(EXAMPLE_TOML.contains(from), "{from}");
            let e = format!(
                "{:#}",
                load(&EXAMPLE_TOML.replacen(from, to, 1)).unwrap_err()
            );
            assert!(e.contains("p.toml") && e.contains(key), "{to}: {e}");
        }
        // The fastest feed and a speed at the signal's limit are still taken.
        assert!(load(&EXAMPLE_TOML.replacen("0.785", "600", 1)).is_ok());
        assert!(
            load(&EXAMPLE_TOML.replacen("speed_rpm = 100.0", "speed_rpm = -205000", 1)).is_ok()
        );
    }
}
