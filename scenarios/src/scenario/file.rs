//! The schema of a scenario file as serde reads it (checked and turned into a [`Scenario`]
//! by `Scenario::from_toml_str`).

use serde::Deserialize;
use std::path::PathBuf;

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
pub(super) struct File {
    pub(super) description: String,
    #[serde(default = "fd")]
    pub(super) profile: String,
    #[serde(default = "lockstep")]
    pub(super) clock: String,
    #[serde(default)]
    pub(super) needs_realtime: bool,
    #[serde(default = "one")]
    pub(super) seed: u64,
    pub(super) duration_s: f64,
    pub(super) spindle: Option<PathBuf>,
    pub(super) controller_spindle: Option<PathBuf>,
    pub(super) controller: Option<PathBuf>,
    #[serde(default)]
    pub(super) plant: PlantFile,
    pub(super) cut: Option<CutFile>,
    #[serde(default)]
    pub(super) controller_settings: toml::Table,
    #[serde(default)]
    pub(super) spindle_settings: toml::Table,
    pub(super) sensitivity: Option<SensitivityFile>,
    #[serde(default)]
    pub(super) event: Vec<EventFile>,
    #[serde(default)]
    pub(super) check: Vec<CheckFile>,
}

pub(super) fn fd() -> String {
    "fd".into()
}
pub(super) fn lockstep() -> String {
    "lockstep".into()
}
pub(super) fn one() -> u64 {
    1
}

#[derive(Deserialize, Debug, Default)]
#[serde(deny_unknown_fields)]
pub(super) struct PlantFile {
    pub(super) watchdog_periods: Option<u32>,
    pub(super) compute_time_us: Option<f64>,
    pub(super) layout: Option<PathBuf>,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
pub(super) struct CutFile {
    pub(super) start_s: f64,
    pub(super) feed_m_per_min: f64,
    #[serde(default = "yes")]
    pub(super) announce: bool,
}

pub(super) fn yes() -> bool {
    true
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
pub(super) struct SensitivityFile {
    pub(super) probes: Vec<String>,
    pub(super) start_s: f64,
    pub(super) amplitude_um: f64,
    pub(super) f_min_hz: f64,
    pub(super) f_max_hz: f64,
    pub(super) points: u32,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
pub(super) struct EventFile {
    pub(super) at_s: f64,
    pub(super) action: String,
    pub(super) rpm: Option<f64>,
    pub(super) accel_rad_s2: Option<f64>,
    pub(super) compensate: Option<bool>,
    pub(super) start_angle_deg: Option<f64>,
    pub(super) ramp_time_s: Option<f64>,
    pub(super) class: Option<String>,
    pub(super) target: Option<toml::Value>,
    pub(super) param: Option<f64>,
    pub(super) duration_s: Option<f64>,
    pub(super) process: Option<String>,
    pub(super) k1: Option<f64>,
    pub(super) k2: Option<f64>,
    pub(super) k3: Option<f64>,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
pub(super) struct CheckFile {
    pub(super) metric: String,
    pub(super) from_s: Option<f64>,
    pub(super) to_s: Option<f64>,
    pub(super) min: Option<f64>,
    pub(super) max: Option<f64>,
    pub(super) equals: Option<f64>,
    pub(super) probe: Option<String>,
    pub(super) reference: Option<ReferenceFile>,
    pub(super) report_only: Option<String>,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
pub(super) struct ReferenceFile {
    pub(super) metric: Option<String>,
    pub(super) from_s: Option<f64>,
    pub(super) to_s: Option<f64>,
    pub(super) compare: Option<String>,
}
