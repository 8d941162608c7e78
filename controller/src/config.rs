//! Controller configuration (TOML): the nominal spindle, tuning per bus profile, the
//! trajectory, supervisor limits, the bus, and the frame mapping (DBC + signals), so that
//! pointing the controller at real drives is an edit of this file.

use crate::cycle::{Limits, Poles, Tuning};
use crate::estimator::ObserverTuning;
use crate::learning::LearningConfig;
use crate::mapping::MappingFile;
use crate::prefilter::PrefilterConfig;
use crate::trajectory::{Geometry, LagCompensation, Lead, Shape, Trajectory};
use can_protocol::{BusSpec, Profile};
use serde::Deserialize;
use spindle::Spindle;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};

/// The built-in default configuration (also `controller/controller.toml`).
pub const DEFAULT_TOML: &str = include_str!("../controller.toml");

/// Configuration errors, naming file and key: the same file errors as the spindle
/// file's (I/O, TOML syntax with line, bad value with its key), or a bad mapping.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// Reading, parsing or a bad value (of this file or of the spindle file it names).
    #[error(transparent)]
    File(#[from] spindle::SpindleError),
    /// The mapping.
    #[error("{0}")]
    Mapping(String),
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct File {
    spindle: Option<PathBuf>,
    bus: BusFile,
    tuning: TuningFiles,
    trajectory: TrajectoryFile,
    supervisor: SupervisorFile,
    mapping: Option<MappingFile>,
    #[serde(default)]
    learning: LearningFile,
    #[serde(default)]
    cutting: CuttingFile,
    #[serde(default)]
    prefilter: PrefilterFile,
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields, default)]
struct PrefilterFile {
    revolutions: u32,
    max_frequency_hz: f64,
    saturated_frequency_hz: f64,
    saturation_share: f64,
    min_share: f64,
    max_gain: f64,
    max_phase_deg: f64,
}

impl Default for PrefilterFile {
    fn default() -> Self {
        let d = PrefilterConfig::default();
        PrefilterFile {
            revolutions: d.revolutions,
            max_frequency_hz: d.max_frequency,
            saturated_frequency_hz: d.saturated_frequency,
            saturation_share: d.saturation_share,
            min_share: d.min_share,
            max_gain: d.max_gain,
            max_phase_deg: d.max_phase.to_degrees(),
        }
    }
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields, default)]
struct CuttingFile {
    feedforward: bool,
}

impl Default for CuttingFile {
    fn default() -> Self {
        CuttingFile { feedforward: true }
    }
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields, default)]
struct LearningFile {
    enabled: bool,
    separate_runout: bool,
    runout_orders: u32,
    runout_revolutions: u32,
    max_runout_um: f64,
    max_frequency_hz: f64,
    gain: f64,
    leak: f64,
}

impl Default for LearningFile {
    fn default() -> Self {
        let d = LearningConfig::default();
        LearningFile {
            enabled: false,
            separate_runout: d.separate_runout,
            runout_orders: d.runout_orders,
            runout_revolutions: d.runout_revolutions,
            max_runout_um: d.max_runout * 1e6,
            max_frequency_hz: d.max_frequency,
            gain: d.gain,
            leak: d.leak,
        }
    }
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct BusFile {
    spec: BusSpec,
    profile: String,
    dbc: Option<PathBuf>,
    sensor_timeout_ms: f64,
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct TuningFiles {
    fd: TuningFile,
    classic: TuningFile,
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct TuningFile {
    radial_poles_hz: [f64; 2],
    tilt_poles_hz: [f64; 2],
    axial_poles_hz: [f64; 2],
    observer_pole_hz: f64,
    angle_bandwidth_hz: f64,
    current_bandwidth_hz: f64,
    k1: f64,
    k2: f64,
    k3: f64,
    /// Lag compensation method: "model" (the loop model's inverse) or "paper" (k1..k3);
    /// files without it keep the paper's method.
    #[serde(default = "paper_lead")]
    compensation: String,
    /// The harmonic prefilter on this profile ([`crate::prefilter`], parameters in
    /// `[prefilter]`); files without it keep it off.
    #[serde(default)]
    prefilter: bool,
    /// Sensor sample → duty effective; default: worst-case wire time of the profile's
    /// control frames plus 20 µs of compute.
    loop_delay_us: Option<f64>,
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct TrajectoryFile {
    tool_radius_mm: f64,
    positions: u32,
    edges: u32,
    angle_offset_deg: f64,
    ramp_time_s: f64,
    #[serde(default = "paper_shape")]
    shape: String,
    transition_deg: Option<f64>,
}

fn paper_shape() -> String {
    "paper".into()
}

fn paper_lead() -> String {
    "paper".into()
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct SupervisorFile {
    lift_time_s: f64,
    land_time_s: f64,
    max_bad_sets: u32,
    error_limit_um: f64,
    innovation_limit_um: f64,
    current_mismatch_a: f64,
    current_mismatch_periods: u32,
    disturbance_feedforward: bool,
    stuck_samples: u32,
}

/// A resolved controller configuration.
#[derive(Clone, Debug)]
pub struct ControllerConfig {
    /// The nominal spindle.
    pub spindle: Spindle,
    /// Bus.
    pub bus: BusSpec,
    /// Profile.
    pub profile: Profile,
    /// DBC file (None: the built-in catalog).
    pub dbc: Option<PathBuf>,
    /// Frame mapping (None: the built-in profile's frames).
    pub mapping: Option<MappingFile>,
    /// Wall-clock time without sensor frames before the sensor watchdog fires.
    pub sensor_timeout: std::time::Duration,
    /// Tuning of the chosen profile.
    pub tuning: Tuning,
    /// Lag-compensation gains of the chosen profile.
    pub comp: LagCompensation,
    /// Supervisor limits.
    pub limits: Limits,
    /// Trajectory.
    pub trajectory: Trajectory,
    /// Learning compensation (None: off).
    pub learning: Option<LearningConfig>,
    /// Feed the predicted cutting force forward when the machine announces a cut.
    pub cut_feedforward: bool,
    /// Harmonic prefilter of the compensated trajectory (None: off).
    pub prefilter: Option<PrefilterConfig>,
    /// How long to spin on a `local:` bus before sleeping (`--bus-spin-us`; the runner sets
    /// it in lockstep, zero otherwise: see `can_protocol::bus::LOCKSTEP_SPIN`).
    pub bus_spin: std::time::Duration,
    /// The compute time TEL_CTL reports, s, in place of the measured one
    /// (`--telemetry-compute-time-us`; the runner gives lockstep runs the plant's modelled
    /// compute time, so that two runs send the same telemetry). The report's figures stay
    /// measured.
    pub telemetry_compute_time: Option<f64>,
}

/// Worst-case wire time of one sensor set and one duty set of the profile plus 20 µs of
/// compute: when a duty set takes effect after its sensor sample.
pub fn default_loop_delay(profile: Profile) -> f64 {
    let codec = can_protocol::ProfileCodec::new(can_protocol::Catalog::amb(), profile)
        .expect("the built-in catalog has both profiles");
    codec.worst_case_load() * profile.period() + can_protocol::bench::NOMINAL_COMPUTE_TIME
}

fn hz(v: f64) -> f64 {
    v * TAU
}

impl ControllerConfig {
    /// The built-in defaults.
    pub fn default_config() -> ControllerConfig {
        Self::default_for(None)
    }

    /// The built-in defaults, for another bus profile than the file's if given (its tuning
    /// and period).
    pub fn default_for(profile: Option<Profile>) -> ControllerConfig {
        // The embedded file is validated by a unit test.
        ControllerConfig::parse(
            DEFAULT_TOML,
            "controller/controller.toml",
            Path::new("."),
            profile,
            &[],
        )
        .expect("the built-in controller configuration is valid")
    }

    /// A configuration file (or the built-in one) with `settings` applied on top and
    /// `profile` (if given) in place of `[bus] profile`.
    pub fn load(
        path: Option<&Path>,
        profile: Option<Profile>,
        settings: &[spindle::file::Setting],
    ) -> Result<ControllerConfig, ConfigError> {
        match path {
            Some(path) => {
                let text = spindle::file::read_text(path)?;
                let dir = path.parent().unwrap_or(Path::new("."));
                ControllerConfig::parse(&text, &path.display().to_string(), dir, profile, settings)
            }
            None => ControllerConfig::parse(
                DEFAULT_TOML,
                "controller/controller.toml",
                Path::new("."),
                profile,
                settings,
            ),
        }
    }

    /// Read a configuration file (paths inside are relative to it); `profile` overrides its
    /// `[bus] profile`.
    pub fn from_file(
        path: &Path,
        profile: Option<Profile>,
    ) -> Result<ControllerConfig, ConfigError> {
        Self::load(Some(path), profile, &[])
    }

    /// Parse configuration text; relative paths resolve against `dir`.
    pub fn from_toml_str(
        text: &str,
        file: &str,
        dir: &Path,
    ) -> Result<ControllerConfig, ConfigError> {
        Self::parse(text, file, dir, None, &[])
    }

    /// Parse configuration text with `settings` applied on top, and `profile` (if given) in
    /// place of `[bus] profile`.
    pub fn parse(
        text: &str,
        file: &str,
        dir: &Path,
        profile: Option<Profile>,
        settings: &[spindle::file::Setting],
    ) -> Result<ControllerConfig, ConfigError> {
        let f: File = spindle::file::parse_toml_with(text, file, settings)?;
        let bad = |key: &str, message: String| {
            ConfigError::File(spindle::SpindleError::Invalid {
                file: file.to_string(),
                key: key.to_string(),
                message,
            })
        };
        let spindle = match &f.spindle {
            Some(p) => Spindle::from_file(&dir.join(p))?,
            None => Spindle::nominal(),
        };
        let profile: Profile = match profile {
            Some(p) => p,
            None => f
                .bus
                .profile
                .parse()
                .map_err(|e: can_protocol::error::UnknownName| bad("bus.profile", e.to_string()))?,
        };
        let tf = match profile {
            Profile::Fd => (&f.tuning.fd, "tuning.fd"),
            Profile::Classic => (&f.tuning.classic, "tuning.classic"),
        };
        let (t, tkey) = tf;
        let tuning = tuning(t, tkey, profile, &bad)?;
        let period = tuning.period;
        let nyquist = 0.5 / period;
        let comp = LagCompensation {
            k1: t.k1,
            k2: t.k2,
            k3: t.k3,
        };
        let trajectory = trajectory(&f.trajectory, t, tkey, &tuning, comp, &bad)?;
        let limits = limits(&f.supervisor, &bad)?;
        let lf = &f.learning;
        // The runout is identified for the learner and for the prefilter (which measures the
        // loop against the runout-free tool plane); only the learner learns.
        let runout_only = !lf.enabled && t.prefilter && lf.separate_runout;
        // Checked whether on or not: a typo must not wait until the feature is switched on.
        check_learning(lf, nyquist, &bad)?;
        let learning = (lf.enabled || runout_only).then(|| LearningConfig {
            learn: lf.enabled,
            separate_runout: lf.separate_runout,
            runout_orders: lf.runout_orders,
            runout_revolutions: lf.runout_revolutions,
            max_runout: lf.max_runout_um / 1e6,
            max_frequency: lf.max_frequency_hz,
            gain: lf.gain,
            leak: lf.leak,
        });

        let pf = &f.prefilter;
        // Checked whether on or not (the classic profile keeps it off by default).
        check_prefilter(pf, &bad)?;
        let prefilter = t.prefilter.then(|| PrefilterConfig {
            revolutions: pf.revolutions,
            // Below the profile's Nyquist frequency, with a margin (0.8).
            max_frequency: pf.max_frequency_hz.min(0.8 * nyquist),
            saturated_frequency: pf.saturated_frequency_hz.min(0.8 * nyquist),
            saturation_share: pf.saturation_share,
            min_share: pf.min_share,
            max_gain: pf.max_gain,
            max_phase: pf.max_phase_deg.to_radians(),
        });

        // A watchdog of more than a minute watches nothing (and 1e308 ms is no Duration:
        // found by the loaders' fuzzing, it panicked).
        if !(f.bus.sensor_timeout_ms > 0.0 && f.bus.sensor_timeout_ms <= 60_000.0) {
            return Err(bad(
                "bus.sensor_timeout_ms",
                format!("must be in (0, 60000] ms, got {}", f.bus.sensor_timeout_ms),
            ));
        }
        Ok(ControllerConfig {
            spindle,
            bus: f.bus.spec.clone(),
            profile,
            dbc: f.bus.dbc.as_ref().map(|p| dir.join(p)),
            mapping: f.mapping.clone(),
            sensor_timeout: std::time::Duration::from_secs_f64(f.bus.sensor_timeout_ms * 1e-3),
            tuning,
            comp,
            limits,
            trajectory,
            learning,
            cut_feedforward: f.cutting.feedforward,
            prefilter,
            bus_spin: std::time::Duration::ZERO,
            telemetry_compute_time: None,
        })
    }
}

/// The error of a key of the file being read.
type Bad<'a> = dyn Fn(&str, String) -> ConfigError + 'a;

/// The loop tuning of the profile (`[tuning.fd]` or `[tuning.classic]`, read from `t` under
/// `tkey`): poles, observer, current loop and loop delay, each below the profile's Nyquist
/// frequency where it must be.
fn tuning(t: &TuningFile, tkey: &str, profile: Profile, bad: &Bad) -> Result<Tuning, ConfigError> {
    let pos = |key: &str, v: f64| -> Result<f64, ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(bad(
                &format!("{tkey}.{key}"),
                format!("must be > 0, got {v}"),
            ))
        }
    };
    let pair = |key: &str, v: [f64; 2]| -> Result<[f64; 2], ConfigError> {
        Ok([hz(pos(key, v[0])?), hz(pos(key, v[1])?)])
    };
    let period = profile.period();
    let tuning = Tuning {
        period,
        poles: Poles {
            radial: pair("radial_poles_hz", t.radial_poles_hz)?,
            tilt: pair("tilt_poles_hz", t.tilt_poles_hz)?,
            axial: pair("axial_poles_hz", t.axial_poles_hz)?,
        },
        observer: ObserverTuning {
            position_pole: hz(pos("observer_pole_hz", t.observer_pole_hz)?),
            angle_bandwidth: hz(pos("angle_bandwidth_hz", t.angle_bandwidth_hz)?),
        },
        current_bandwidth: hz(pos("current_bandwidth_hz", t.current_bandwidth_hz)?),
        loop_delay: match t.loop_delay_us {
            Some(d) if d.is_finite() && d >= 0.0 => d * 1e-6,
            Some(d) => {
                return Err(bad(
                    &format!("{tkey}.loop_delay_us"),
                    format!("must be ≥ 0, got {d}"),
                ))
            }
            None => default_loop_delay(profile),
        },
    };
    let nyquist = 0.5 / period;
    for (k, v) in [
        ("observer_pole_hz", t.observer_pole_hz),
        ("current_bandwidth_hz", t.current_bandwidth_hz),
    ] {
        if v >= nyquist {
            return Err(bad(
                &format!("{tkey}.{k}"),
                format!(
                    "{v} Hz is above the Nyquist frequency of the {} profile ({nyquist} Hz)",
                    profile.name()
                ),
            ));
        }
    }
    Ok(tuning)
}

/// The trajectory (`[trajectory]`) with the profile's lag compensation (`comp`, and the lead
/// the tuning `t` names under `tkey`).
fn trajectory(
    tr: &TrajectoryFile,
    t: &TuningFile,
    tkey: &str,
    tuning: &Tuning,
    comp: LagCompensation,
    bad: &Bad,
) -> Result<Trajectory, ConfigError> {
    let period = tuning.period;
    let geometry = Geometry::from_positions(tr.tool_radius_mm * 1e-3, tr.positions, tr.edges)
        .map_err(|e| bad("trajectory", e.to_string()))?;
    let mut trajectory = Trajectory::new(geometry, tr.angle_offset_deg.to_radians(), period);
    trajectory.comp = comp;
    trajectory.ramp_time = tr.ramp_time_s.max(0.0);
    let transition = match tr.transition_deg {
        Some(d) if d.is_finite() && d > 0.0 => d.to_radians(),
        Some(d) => {
            return Err(bad(
                "trajectory.transition_deg",
                format!("must be > 0, got {d}"),
            ))
        }
        None => geometry.phi_l,
    };
    let room = 0.5 * (TAU / f64::from(tr.edges) - geometry.phi_l);
    if transition > room {
        return Err(bad(
            "trajectory.transition_deg",
            format!(
                "{:.3}° leaves no room between the windows (at most {:.3}°)",
                transition.to_degrees(),
                room.to_degrees()
            ),
        ));
    }
    trajectory.shape = Shape::from_name(&tr.shape, transition)
        .map_err(|e| bad("trajectory.shape", e.to_string()))?;
    trajectory.lead = match t.compensation.as_str() {
        "model" => Lead::Model {
            delay: tuning.force_delay(),
        },
        "paper" => Lead::Paper,
        other => {
            return Err(bad(
                &format!("{tkey}.compensation"),
                format!("unknown method '{other}' (model, paper)"),
            ))
        }
    };
    Ok(trajectory)
}

/// The supervisor's limits (`[supervisor]`), each > 0.
fn limits(s: &SupervisorFile, bad: &Bad) -> Result<Limits, ConfigError> {
    let positive = |v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(())
        }
    };
    Ok(Limits {
        lift_time: positive(s.lift_time_s)
            .map_err(|_| bad("supervisor.lift_time_s", "must be > 0".into()))?,
        land_time: positive(s.land_time_s)
            .map_err(|_| bad("supervisor.land_time_s", "must be > 0".into()))?,
        max_bad_sets: s.max_bad_sets,
        error_limit: positive(s.error_limit_um)
            .map_err(|_| bad("supervisor.error_limit_um", "must be > 0".into()))?
            * 1e-6,
        innovation_limit: positive(s.innovation_limit_um)
            .map_err(|_| bad("supervisor.innovation_limit_um", "must be > 0".into()))?
            * 1e-6,
        current_mismatch: positive(s.current_mismatch_a)
            .map_err(|_| bad("supervisor.current_mismatch_a", "must be > 0".into()))?,
        current_mismatch_periods: s.current_mismatch_periods,
        disturbance_feedforward: s.disturbance_feedforward,
        stuck_samples: s.stuck_samples.max(2),
    })
}

/// The `[learning]` table's values, checked whether learning is on or not (a typo must not wait
/// until the feature is switched on).
fn check_learning(lf: &LearningFile, nyquist: f64, bad: &Bad) -> Result<(), ConfigError> {
    if !(lf.gain > 0.0 && lf.gain < 2.0) {
        return Err(bad(
            "learning.gain",
            format!("must be in (0, 2), got {}", lf.gain),
        ));
    }
    if !(0.0..1.0).contains(&lf.leak) {
        return Err(bad(
            "learning.leak",
            format!("must be in [0, 1), got {}", lf.leak),
        ));
    }
    if !(lf.max_frequency_hz > 0.0 && lf.max_frequency_hz < nyquist) {
        return Err(bad(
            "learning.max_frequency_hz",
            format!("must be in (0, {nyquist}) Hz, got {}", lf.max_frequency_hz),
        ));
    }
    if !(lf.max_runout_um.is_finite() && lf.max_runout_um > 0.0) {
        return Err(bad(
            "learning.max_runout_um",
            format!("must be > 0, got {}", lf.max_runout_um),
        ));
    }
    if lf.runout_orders == 0 || lf.runout_orders > 32 || lf.runout_revolutions == 0 {
        return Err(bad(
            "learning.runout_orders",
            "runout_orders must be in 1..=32 and runout_revolutions ≥ 1".into(),
        ));
    }
    Ok(())
}

/// The `[prefilter]` table's values, checked whether the prefilter is on or not (the classic
/// profile keeps it off by default).
fn check_prefilter(pf: &PrefilterFile, bad: &Bad) -> Result<(), ConfigError> {
    if pf.revolutions == 0 || pf.revolutions > 100 {
        return Err(bad(
            "prefilter.revolutions",
            format!("must be in 1..=100, got {}", pf.revolutions),
        ));
    }
    if !(pf.max_frequency_hz.is_finite() && pf.max_frequency_hz > 0.0) {
        return Err(bad(
            "prefilter.max_frequency_hz",
            format!("must be > 0 Hz, got {}", pf.max_frequency_hz),
        ));
    }
    if !(pf.saturated_frequency_hz > 0.0 && pf.saturated_frequency_hz <= pf.max_frequency_hz) {
        return Err(bad(
            "prefilter.saturated_frequency_hz",
            format!(
                "must be in (0, max_frequency_hz = {}] Hz, got {}",
                pf.max_frequency_hz, pf.saturated_frequency_hz
            ),
        ));
    }
    if !(0.0..1.0).contains(&pf.saturation_share) {
        return Err(bad(
            "prefilter.saturation_share",
            format!("must be in [0, 1), got {}", pf.saturation_share),
        ));
    }
    if !(0.0..1.0).contains(&pf.min_share) {
        return Err(bad(
            "prefilter.min_share",
            format!("must be in [0, 1), got {}", pf.min_share),
        ));
    }
    if !(pf.max_gain.is_finite() && pf.max_gain > 1.0) {
        return Err(bad(
            "prefilter.max_gain",
            format!("must be > 1, got {}", pf.max_gain),
        ));
    }
    if !(pf.max_phase_deg > 0.0 && pf.max_phase_deg < 90.0) {
        return Err(bad(
            "prefilter.max_phase_deg",
            format!("must be in (0, 90)°, got {}", pf.max_phase_deg),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sensor_timeout_no_duration_can_hold_is_an_error_not_a_panic() {
        // Found by scenarios/tests/loader_props.rs: 1e308 ms passed `> 0` and panicked in
        // Duration::from_secs_f64.
        for v in ["1e308", "nan", "-1.0", "0.0", "60001.0"] {
            let text = DEFAULT_TOML.replace(
                "sensor_timeout_ms = 200.0",
                &format!("sensor_timeout_ms = {v}"),
            );
            assert_ne!(text, DEFAULT_TOML);
            let e = ControllerConfig::parse(&text, "c.toml", Path::new("."), None, &[])
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("c.toml") && e.contains("bus.sensor_timeout_ms"),
                "{v}: {e}"
            );
        }
        let ok = DEFAULT_TOML.replace("sensor_timeout_ms = 200.0", "sensor_timeout_ms = 60000.0");
        assert!(ControllerConfig::parse(&ok, "c.toml", Path::new("."), None, &[]).is_ok());
    }

    #[test]
    fn default_is_valid() {
        let c = ControllerConfig::default_config();
        assert_eq!(c.profile, Profile::Fd);
        assert!((c.trajectory.geometry.phi_l.to_degrees() - 3.6).abs() < 1e-12);
        // The prefilter is on by default on FD (off on classic) and needs the runout
        // identified, not learned.
        assert_eq!(c.prefilter, Some(PrefilterConfig::default()));
        assert_eq!(
            c.learning,
            Some(LearningConfig {
                learn: false,
                ..LearningConfig::default()
            })
        );
        let off = |extra: &[&str]| {
            let set: Vec<spindle::file::Setting> =
                extra.iter().map(|s| s.parse().unwrap()).collect();
            ControllerConfig::load(None, None, &set)
        };
        let plain = off(&["tuning.fd.prefilter=false"]).unwrap();
        assert!(plain.learning.is_none() && plain.prefilter.is_none());
        for (key, bad) in [
            ("prefilter.revolutions", "0"),
            ("prefilter.max_frequency_hz", "-5.0"),
            ("prefilter.saturated_frequency_hz", "1e6"),
            ("prefilter.saturation_share", "1.0"),
            ("prefilter.min_share", "1.5"),
            ("prefilter.max_gain", "0.5"),
            ("prefilter.max_phase_deg", "nan"),
        ] {
            let e = off(&[&format!("{key}={bad}")]).unwrap_err().to_string();
            assert!(e.contains(key), "{key}: {e}");
        }
        // The file's [learning] values are the documented defaults; settings switch it on and
        // bad values name their key.
        let on = |extra: &[&str]| {
            let mut set: Vec<spindle::file::Setting> =
                vec!["learning.enabled=true".parse().unwrap()];
            set.extend(extra.iter().map(|s| s.parse().unwrap()));
            ControllerConfig::load(None, None, &set)
        };
        assert_eq!(on(&[]).unwrap().learning, Some(LearningConfig::default()));
        let e = on(&["learning.gain=2.5"]).unwrap_err().to_string();
        assert!(e.contains("learning.gain"), "{e}");
        let e = on(&["trajectory.shape=\"spiral\""])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("trajectory.shape") && e.contains("spiral"),
            "{e}"
        );
        let e = on(&["trajectory.transition_deg=120"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("transition_deg"), "{e}");
    }

    #[test]
    fn errors_name_file_and_key() {
        let e = ControllerConfig::from_toml_str(
            &DEFAULT_TOML.replacen("profile = \"fd\"", "profile = \"fdx\"", 1),
            "c.toml",
            Path::new("."),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("c.toml") && e.contains("bus.profile"), "{e}");
        let e = ControllerConfig::from_toml_str(
            &DEFAULT_TOML.replacen("[bus]", "[bus]\nspeed = 3", 1),
            "c.toml",
            Path::new("."),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("line") && e.contains("speed"), "{e}");
        let e = ControllerConfig::from_toml_str(
            &DEFAULT_TOML.replacen("observer_pole_hz = 150.0", "observer_pole_hz = 4000.0", 1),
            "c.toml",
            Path::new("."),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("tuning.fd.observer_pole_hz") && e.contains("Nyquist"),
            "{e}"
        );
    }
}
