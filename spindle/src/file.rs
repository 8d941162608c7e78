//! The spindle TOML file: raw layout (units in key names), conversion to SI, validation.

use crate::*;
use serde::Deserialize;

/// Errors reading a spindle file (or any amb-hil TOML file): each names the file and, for
/// syntax errors, the line; for bad values, the key.
#[derive(Debug, thiserror::Error)]
pub enum SpindleError {
    /// The file could not be read.
    #[error("{file}: {err}")]
    Io {
        /// File.
        file: String,
        /// Cause (in the message, so not also a source: it would print twice in a chain).
        err: std::io::Error,
    },
    /// TOML syntax error, unknown key or wrong type (with line and column).
    #[error("{file}: {message}")]
    Parse {
        /// File.
        file: String,
        /// What and where.
        message: String,
    },
    /// A value is out of its physical range.
    #[error("{file}: key `{key}`: {message}")]
    Invalid {
        /// File.
        file: String,
        /// Dotted key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

/// The text of a configuration file (spindle, controller, scenario, campaign); a file that
/// cannot be read is an error naming it and the system's reason.
pub fn read_text(path: &std::path::Path) -> Result<String, SpindleError> {
    std::fs::read_to_string(path).map_err(|err| SpindleError::Io {
        file: path.display().to_string(),
        err,
    })
}

/// Parse TOML text into `T`; syntax errors, unknown keys and wrong types become
/// [`SpindleError::Parse`] naming `file`, line and column.
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    file: &str,
) -> Result<T, SpindleError> {
    toml::from_str(text).map_err(|e| SpindleError::Parse {
        file: file.to_string(),
        message: describe_toml_error(text, &e),
    })
}

/// One `KEY=VALUE` setting applied on top of a TOML file (like a parameter set in a test
/// bench): a dotted key and a TOML value (a bare word that is not TOML is a string).
#[derive(Clone, Debug, PartialEq)]
pub struct Setting {
    /// Dotted key, e.g. `trajectory.shape`.
    pub key: String,
    /// Value.
    pub value: toml::Value,
}

impl std::fmt::Display for Setting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}={}", self.key, self.value)
    }
}

/// A `KEY=VALUE` setting that does not read.
#[derive(Clone, Debug, thiserror::Error, PartialEq, Eq)]
pub enum SettingError {
    /// No `=`.
    #[error("setting '{0}': expected KEY=VALUE")]
    NoValue(String),
    /// An empty key, or an empty part between dots.
    #[error("setting '{0}': empty key or key part")]
    EmptyKey(String),
}

impl std::str::FromStr for Setting {
    type Err = SettingError;
    fn from_str(s: &str) -> Result<Setting, SettingError> {
        let (key, value) = s
            .split_once('=')
            .ok_or_else(|| SettingError::NoValue(s.into()))?;
        let key = key.trim();
        if key.is_empty() || key.split('.').any(|part| part.trim().is_empty()) {
            return Err(SettingError::EmptyKey(s.into()));
        }
        let value = value.trim();
        let value = match toml::from_str::<toml::Table>(&format!("v = {value}")) {
            Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(value.into())),
            Err(_) => toml::Value::String(value.into()),
        };
        Ok(Setting {
            key: key.to_string(),
            value,
        })
    }
}

/// The settings of a (nested) TOML table as dotted keys, in key order.
pub fn flatten_settings(table: &toml::Table) -> Vec<Setting> {
    dotted_leaves(table, &|_| false)
        .into_iter()
        .map(|(key, value)| Setting { key, value })
        .collect()
}

/// The leaves of a nested TOML table as (dotted key, value), in key order; a sub-table for
/// which `is_leaf` holds is a leaf itself (e.g. a distribution `{ uniform = [..] }`).
pub fn dotted_leaves(
    table: &toml::Table,
    is_leaf: &dyn Fn(&toml::Table) -> bool,
) -> Vec<(String, toml::Value)> {
    fn walk(
        prefix: &str,
        t: &toml::Table,
        is_leaf: &dyn Fn(&toml::Table) -> bool,
        out: &mut Vec<(String, toml::Value)>,
    ) {
        for (k, v) in t {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            match v {
                toml::Value::Table(inner) if !is_leaf(inner) => walk(&key, inner, is_leaf, out),
                _ => out.push((key, v.clone())),
            }
        }
    }
    let mut out = Vec::new();
    walk("", table, is_leaf, &mut out);
    out
}

/// Parse TOML text into `T` after applying `settings` (each replaces or adds its key);
/// errors name `file` and the setting.
pub fn parse_toml_with<T: serde::de::DeserializeOwned>(
    text: &str,
    file: &str,
    settings: &[Setting],
) -> Result<T, SpindleError> {
    if settings.is_empty() {
        return parse_toml(text, file);
    }
    let mut table: toml::Table = parse_toml(text, file)?;
    for s in settings {
        let invalid = |message: String| SpindleError::Invalid {
            file: file.to_string(),
            key: s.key.clone(),
            message,
        };
        let parts: Vec<&str> = s.key.split('.').map(str::trim).collect();
        let (last, path) = parts
            .split_last()
            .ok_or_else(|| invalid("empty key".into()))?;
        let mut t = &mut table;
        for p in path {
            t = match t
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            {
                toml::Value::Table(inner) => inner,
                _ => return Err(invalid(format!("'{p}' is a value, not a table"))),
            };
        }
        t.insert(last.to_string(), s.value.clone());
    }
    let list = settings
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    table
        .try_into()
        .map_err(|e: toml::de::Error| SpindleError::Parse {
            file: file.to_string(),
            message: format!("with the settings {list}: {}", e.message()),
        })
}

/// A toml error with its line and column spelled out.
pub fn describe_toml_error(text: &str, e: &toml::de::Error) -> String {
    let msg = e.message().to_string();
    match e.span() {
        Some(span) => {
            let (line, col) = line_col(text, span.start);
            format!("line {line}, column {col}: {msg}")
        }
        None => msg,
    }
}

/// 1-based line and column of a byte offset.
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SpindleFile {
    rotor: RotorFile,
    layout: LayoutFile,
    radial_bearing: MagnetFile,
    axial_bearing: MagnetFile,
    drive: DriveFile,
    backup_bearing: BackupFile,
    sensors: SensorsFile,
    motor: MotorFile,
    #[serde(default)]
    unbalance: UnbalanceFile,
    tool: ToolFile,
    workpiece: WorkpieceFile,
    #[serde(default)]
    model: ModelFile,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RotorFile {
    mass_kg: f64,
    length_m: f64,
    radius_mm: f64,
    spin_inertia_kg_m2: f64,
    transverse_inertia_kg_m2: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LayoutFile {
    front_bearing_x_m: f64,
    rear_bearing_x_m: f64,
    front_sensor_x_m: f64,
    rear_sensor_x_m: f64,
    tool_x_m: f64,
    front_backup_x_m: f64,
    rear_backup_x_m: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MagnetFile {
    /// Radial bearings only.
    magnet_angles_deg: Option<[f64; 3]>,
    air_gap_mm: f64,
    mu_n_m2_per_a2: f64,
    #[serde(default)]
    leakage_inductance_mh: f64,
    resistance_ohm: f64,
    #[serde(default)]
    saturation_current_a: f64,
    bias_force_n: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DriveFile {
    dc_link_v: f64,
    current_limit_a: f64,
    pwm_frequency_khz: f64,
    #[serde(default)]
    dead_time_us: f64,
    #[serde(default)]
    ripple: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BackupFile {
    radial_clearance_mm: f64,
    axial_clearance_mm: f64,
    contact_stiffness_n_per_m: f64,
    contact_damping_n_s_per_m: f64,
    friction_coefficient: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RunoutFile {
    probe: String,
    harmonic: u32,
    amplitude_um: f64,
    #[serde(default)]
    phase_deg: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SensorsFile {
    resolution_um: f64,
    noise_rms_um: f64,
    bandwidth_khz: f64,
    range_mm: f64,
    #[serde(default)]
    bias_um: [f64; 5],
    #[serde(default)]
    current_noise_ma: f64,
    encoder_counts: u32,
    #[serde(default)]
    runout: Vec<RunoutFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MotorFile {
    max_acceleration_rad_s2: f64,
    speed_time_constant_s: f64,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct UnbalanceFile {
    #[serde(default)]
    mass_eccentricity_g_mm: f64,
    #[serde(default)]
    x_m: f64,
    #[serde(default)]
    phase_deg: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ToolFile {
    radius_mm: f64,
    edges: u32,
    #[serde(default)]
    edge_offset_deg: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WorkpieceFile {
    specific_cutting_force_n_per_mm2: f64,
    radial_force_ratio: f64,
    width_mm: f64,
    depth_of_cut_mm: f64,
    length_mm: f64,
    resolution_um: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    #[serde(default = "crate::default_true")]
    gyroscopic: bool,
}

impl Default for ModelFile {
    fn default() -> Self {
        ModelFile { gyroscopic: true }
    }
}

/// Probe names in file order.
pub const PROBE_NAMES: [&str; 5] = ["front_y", "front_z", "rear_y", "rear_z", "axial"];

struct Check<'a> {
    file: &'a str,
}

impl Check<'_> {
    fn err(&self, key: &str, message: impl Into<String>) -> SpindleError {
        SpindleError::Invalid {
            file: self.file.to_string(),
            key: key.to_string(),
            message: message.into(),
        }
    }
    fn positive(&self, key: &str, v: f64) -> Result<f64, SpindleError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be a positive number, got {v}")))
        }
    }
    fn non_negative(&self, key: &str, v: f64) -> Result<f64, SpindleError> {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be zero or positive, got {v}")))
        }
    }
    fn finite(&self, key: &str, v: f64) -> Result<f64, SpindleError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be a finite number, got {v}")))
        }
    }
}

fn magnet(c: &Check, table: &str, m: &MagnetFile) -> Result<MagnetSpec, SpindleError> {
    let k = |name: &str| format!("{table}.{name}");
    let sat = c.non_negative(&k("saturation_current_a"), m.saturation_current_a)?;
    if sat > 0.0 && m.leakage_inductance_mh <= 0.0 {
        return Err(c.err(
            &k("leakage_inductance_mh"),
            "a saturating magnet needs a leakage inductance > 0 (the coil keeps an inductance \
             when the iron saturates)",
        ));
    }
    Ok(MagnetSpec {
        air_gap: c.positive(&k("air_gap_mm"), m.air_gap_mm)? * 1e-3,
        mu: c.positive(&k("mu_n_m2_per_a2"), m.mu_n_m2_per_a2)?,
        leakage_inductance: c.non_negative(&k("leakage_inductance_mh"), m.leakage_inductance_mh)?
            * 1e-3,
        resistance: c.positive(&k("resistance_ohm"), m.resistance_ohm)?,
        saturation_current: (sat > 0.0).then_some(sat),
        bias_force: c.non_negative(&k("bias_force_n"), m.bias_force_n)?,
    })
}

/// The axial positions (`[layout]`): each on its side of the centre of mass and on the rotor,
/// the probe planes apart.
fn layout(c: &Check, l: &LayoutFile, rotor: &Rotor) -> Result<Layout, SpindleError> {
    let half = rotor.length / 2.0;
    let on_rotor = |key: &str, v: f64, sign: f64| -> Result<f64, SpindleError> {
        let v = c.finite(key, v)?;
        if v * sign <= 0.0 {
            return Err(c.err(
                key,
                format!(
                    "must be {} of the centre of mass, got {v} m",
                    if sign > 0.0 {
                        "in front (> 0)"
                    } else {
                        "behind (< 0)"
                    }
                ),
            ));
        }
        if v.abs() > half + 1e-12 {
            return Err(c.err(
                key,
                format!("{v} m is beyond the rotor end (length {} m)", rotor.length),
            ));
        }
        Ok(v)
    };
    let layout = Layout {
        front_bearing: on_rotor("layout.front_bearing_x_m", l.front_bearing_x_m, 1.0)?,
        rear_bearing: on_rotor("layout.rear_bearing_x_m", l.rear_bearing_x_m, -1.0)?,
        front_sensor: on_rotor("layout.front_sensor_x_m", l.front_sensor_x_m, 1.0)?,
        rear_sensor: on_rotor("layout.rear_sensor_x_m", l.rear_sensor_x_m, -1.0)?,
        tool: on_rotor("layout.tool_x_m", l.tool_x_m, 1.0)?,
        front_backup: on_rotor("layout.front_backup_x_m", l.front_backup_x_m, 1.0)?,
        rear_backup: on_rotor("layout.rear_backup_x_m", l.rear_backup_x_m, -1.0)?,
    };
    if (layout.front_sensor - layout.rear_sensor).abs() < 1e-3 {
        return Err(c.err(
            "layout.front_sensor_x_m",
            "the two probe planes must be apart to measure tilt",
        ));
    }
    Ok(layout)
}

/// The probes and the encoder (`[sensors]`): bias, runout terms, noise, bandwidth, a range
/// that covers the backup bearing's `radial_clearance`.
fn sensors(c: &Check, s: &SensorsFile, radial_clearance: f64) -> Result<Sensors, SpindleError> {
    let mut bias = [0.0; 5];
    for (k, v) in s.bias_um.iter().enumerate() {
        bias[k] = c.finite("sensors.bias_um", *v)? * 1e-6;
    }
    let mut runout = Vec::new();
    for (n, r) in s.runout.iter().enumerate() {
        let key = |f: &str| format!("sensors.runout[{n}].{f}");
        let probe = PROBE_NAMES
            .iter()
            .position(|p| *p == r.probe)
            .ok_or_else(|| {
                c.err(
                    &key("probe"),
                    format!(
                        "unknown probe '{}' (expected one of {})",
                        r.probe,
                        PROBE_NAMES.join(", ")
                    ),
                )
            })?;
        if r.harmonic == 0 {
            return Err(c.err(&key("harmonic"), "harmonic must be 1 or more"));
        }
        runout.push(Runout {
            probe,
            harmonic: r.harmonic,
            amplitude: c.non_negative(&key("amplitude_um"), r.amplitude_um)? * 1e-6,
            phase: c.finite(&key("phase_deg"), r.phase_deg)?.to_radians(),
        });
    }
    if s.encoder_counts < 4 {
        return Err(c.err(
            "sensors.encoder_counts",
            "need at least 4 counts per revolution",
        ));
    }
    let sensors = Sensors {
        resolution: c.positive("sensors.resolution_um", s.resolution_um)? * 1e-6,
        noise_rms: c.non_negative("sensors.noise_rms_um", s.noise_rms_um)? * 1e-6,
        bandwidth: c.positive("sensors.bandwidth_khz", s.bandwidth_khz)? * 1e3,
        range: c.positive("sensors.range_mm", s.range_mm)? * 1e-3,
        bias,
        runout,
        current_noise_rms: c.non_negative("sensors.current_noise_ma", s.current_noise_ma)? * 1e-3,
        encoder_counts: s.encoder_counts,
    };
    if sensors.range <= radial_clearance {
        return Err(c.err(
            "sensors.range_mm",
            "the probe range must cover the backup clearance",
        ));
    }
    Ok(sensors)
}

/// The backup bearings (`[backup_bearing]`): clearances that catch the rotor before it
/// touches a magnet of the `radial` or `axial` bearing.
fn backup(
    c: &Check,
    b: &BackupFile,
    radial: &MagnetSpec,
    axial: &MagnetSpec,
) -> Result<Backup, SpindleError> {
    let backup = Backup {
        radial_clearance: c
            .positive("backup_bearing.radial_clearance_mm", b.radial_clearance_mm)?
            * 1e-3,
        axial_clearance: c.positive("backup_bearing.axial_clearance_mm", b.axial_clearance_mm)?
            * 1e-3,
        stiffness: c.positive(
            "backup_bearing.contact_stiffness_n_per_m",
            b.contact_stiffness_n_per_m,
        )?,
        damping: c.non_negative(
            "backup_bearing.contact_damping_n_s_per_m",
            b.contact_damping_n_s_per_m,
        )?,
        friction: c.non_negative(
            "backup_bearing.friction_coefficient",
            b.friction_coefficient,
        )?,
    };
    // The backup bearing must catch the rotor before it touches a magnet: moving towards
    // a magnet by the full clearance closes that gap by the clearance.
    if backup.radial_clearance >= radial.air_gap {
        return Err(c.err(
            "backup_bearing.radial_clearance_mm",
            format!(
                "the backup clearance ({} mm) must be smaller than the radial air gap \
                 ({} mm), or the rotor lands on a magnet",
                backup.radial_clearance * 1e3,
                radial.air_gap * 1e3
            ),
        ));
    }
    if backup.axial_clearance >= axial.air_gap {
        return Err(c.err(
            "backup_bearing.axial_clearance_mm",
            format!(
                "the axial backup clearance ({} mm) must be smaller than the axial air gap \
                 ({} mm)",
                backup.axial_clearance * 1e3,
                axial.air_gap * 1e3
            ),
        ));
    }
    Ok(backup)
}

/// The radial bearing's magnet angles, rad: three, magnet 1 on top; the axial bearing has none.
fn magnet_angles(
    c: &Check,
    radial: &MagnetFile,
    axial: &MagnetFile,
) -> Result<[f64; 3], SpindleError> {
    let angles_deg = radial.magnet_angles_deg.ok_or_else(|| {
        c.err(
            "radial_bearing.magnet_angles_deg",
            "missing: three angles in degrees",
        )
    })?;
    if axial.magnet_angles_deg.is_some() {
        return Err(c.err(
            "axial_bearing.magnet_angles_deg",
            "the axial bearing has two opposing magnets on the axis: no angles",
        ));
    }
    let mut magnet_angles = [0.0; 3];
    for (k, a) in angles_deg.iter().enumerate() {
        magnet_angles[k] = c
            .finite("radial_bearing.magnet_angles_deg", *a)?
            .to_radians();
    }
    if angles_deg[0].abs() > 1e-9 {
        return Err(c.err(
            "radial_bearing.magnet_angles_deg",
            "magnet 1 must be on top (0°): it carries the weight and the allocation of \
             §3.7 assumes it",
        ));
    }
    // Magnets only attract: they can push the rotor in every radial direction only when they
    // surround it, every gap between neighbouring magnets below 180° (three at one angle, or
    // all on one side, leave a direction no current can produce).
    let mut around: Vec<f64> = angles_deg.iter().map(|a| a.rem_euclid(360.0)).collect();
    around.sort_by(f64::total_cmp);
    let gaps = [
        around[1] - around[0],
        around[2] - around[1],
        360.0 - around[2] + around[0],
    ];
    if gaps.iter().any(|&g| g >= 180.0 - 1e-9) {
        return Err(c.err(
            "radial_bearing.magnet_angles_deg",
            format!(
                "the three magnets must surround the rotor (every gap between neighbours \
                 below 180°), got gaps of {:.0}°, {:.0}° and {:.0}°",
                gaps[0], gaps[1], gaps[2]
            ),
        ));
    }
    Ok(magnet_angles)
}

impl SpindleFile {
    pub(crate) fn into_spindle(self, file: &str) -> Result<Spindle, SpindleError> {
        let c = Check { file };
        let r = &self.rotor;
        let rotor = Rotor {
            mass: c.positive("rotor.mass_kg", r.mass_kg)?,
            length: c.positive("rotor.length_m", r.length_m)?,
            radius: c.positive("rotor.radius_mm", r.radius_mm)? * 1e-3,
            spin_inertia: c.positive("rotor.spin_inertia_kg_m2", r.spin_inertia_kg_m2)?,
            transverse_inertia: c
                .positive("rotor.transverse_inertia_kg_m2", r.transverse_inertia_kg_m2)?,
        };
        let layout = layout(&c, &self.layout, &rotor)?;
        let magnet_angles = magnet_angles(&c, &self.radial_bearing, &self.axial_bearing)?;
        let radial = magnet(&c, "radial_bearing", &self.radial_bearing)?;
        let axial = magnet(&c, "axial_bearing", &self.axial_bearing)?;
        let d = &self.drive;
        let drive = Drive {
            dc_link: c.positive("drive.dc_link_v", d.dc_link_v)?,
            current_limit: c.positive("drive.current_limit_a", d.current_limit_a)?,
            pwm_frequency: c.positive("drive.pwm_frequency_khz", d.pwm_frequency_khz)? * 1e3,
            dead_time: c.non_negative("drive.dead_time_us", d.dead_time_us)? * 1e-6,
            ripple: d.ripple,
        };
        if drive.dead_time * drive.pwm_frequency >= 0.5 {
            return Err(c.err(
                "drive.dead_time_us",
                "dead time must be well below half a PWM period",
            ));
        }
        let backup = backup(&c, &self.backup_bearing, &radial, &axial)?;
        let sensors = sensors(&c, &self.sensors, backup.radial_clearance)?;
        let m = &self.motor;
        let motor = Motor {
            max_acceleration: c
                .positive("motor.max_acceleration_rad_s2", m.max_acceleration_rad_s2)?,
            speed_time_constant: c
                .positive("motor.speed_time_constant_s", m.speed_time_constant_s)?,
        };
        let u = &self.unbalance;
        let unbalance = Unbalance {
            mass_eccentricity: c
                .non_negative("unbalance.mass_eccentricity_g_mm", u.mass_eccentricity_g_mm)?
                * 1e-6,
            x: c.finite("unbalance.x_m", u.x_m)?,
            phase: c.finite("unbalance.phase_deg", u.phase_deg)?.to_radians(),
        };
        let t = &self.tool;
        if t.edges == 0 || t.edges > 15 {
            return Err(c.err("tool.edges", format!("must be 1..=15, got {}", t.edges)));
        }
        let tool = Tool {
            radius: c.positive("tool.radius_mm", t.radius_mm)? * 1e-3,
            edges: t.edges,
            edge_offset: c
                .finite("tool.edge_offset_deg", t.edge_offset_deg)?
                .to_radians(),
        };
        let w = &self.workpiece;
        let workpiece = Workpiece {
            specific_cutting_force: c.non_negative(
                "workpiece.specific_cutting_force_n_per_mm2",
                w.specific_cutting_force_n_per_mm2,
            )? * 1e6,
            radial_force_ratio: c
                .non_negative("workpiece.radial_force_ratio", w.radial_force_ratio)?,
            width: c.positive("workpiece.width_mm", w.width_mm)? * 1e-3,
            depth_of_cut: c.non_negative("workpiece.depth_of_cut_mm", w.depth_of_cut_mm)? * 1e-3,
            length: c.positive("workpiece.length_mm", w.length_mm)? * 1e-3,
            resolution: c.positive("workpiece.resolution_um", w.resolution_um)? * 1e-6,
        };
        if workpiece.length / workpiece.resolution > 2.0e7 {
            return Err(c.err(
                "workpiece.resolution_um",
                "more than 20 million height-map cells: use a coarser resolution",
            ));
        }
        if workpiece.depth_of_cut >= tool.radius {
            return Err(c.err(
                "workpiece.depth_of_cut_mm",
                "depth of cut must be smaller than the tool radius",
            ));
        }
        Ok(Spindle {
            rotor,
            layout,
            radial,
            magnet_angles,
            axial,
            drive,
            backup,
            sensors,
            motor,
            unbalance,
            tool,
            workpiece,
            model: ModelOptions {
                gyroscopic: self.model.gyroscopic,
            },
        })
    }
}

#[cfg(test)]
mod tests;
