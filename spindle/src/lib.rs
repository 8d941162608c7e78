//! The spindle description shared by the plant (its *true* model) and the controller (its
//! *nominal* model): the TOML file format, its validation, and the magnetic-bearing geometry
//! and force law both sides use (docs/architecture.md §6).
//!
//! Coordinates: x axial (towards the tool), y vertical up, z horizontal; gravity −y. A point
//! of the rotor axis at axial position `a` (from the centre of mass) is displaced by
//! y(a) = y + a·θ, z(a) = z − a·ψ. Radial magnet k pulls the rotor along
//! n_k = (cos α_k, −sin α_k) in (y, z); its gap is g_k = s − n_k·(y(a), z(a)) and its force
//! F = μ i² / g² (eq. 7 of the paper with the axes of docs/architecture.md §6). The coil inductance
//! L(g) = 2μ/g + L_leak comes from the same magnetic model, so the co-energy ½ L(g) i²
//! gives back exactly that force.
//!
//! Everything here is SI. The file carries the unit in each key name (`air_gap_mm`).

use std::path::Path;

pub mod file;
pub mod geometry;
pub mod workpiece;

pub use file::SpindleError;
pub use geometry::{Bearing, Kind, MagnetState, Magnets, Pose, COILS, RADIAL_MAGNETS};

/// Standard gravity, m/s².
pub const G: f64 = 9.81;

/// The nominal lab spindle of docs/architecture.md §9, as TOML (also `spindle/nominal.toml`).
pub const NOMINAL_TOML: &str = include_str!("../nominal.toml");

/// Rigid rotor.
#[derive(Clone, Debug, PartialEq)]
pub struct Rotor {
    /// Mass m, kg.
    pub mass: f64,
    /// Length, m.
    pub length: f64,
    /// Radius at the backup bearings and probes, m.
    pub radius: f64,
    /// Polar moment of inertia J1 (spin axis), kg m².
    pub spin_inertia: f64,
    /// Transverse moment of inertia J2, kg m².
    pub transverse_inertia: f64,
}

/// Axial positions (from the centre of mass, +x towards the tool), m.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// Front radial bearing, +l_f.
    pub front_bearing: f64,
    /// Rear radial bearing, −l_r.
    pub rear_bearing: f64,
    /// Front probe plane.
    pub front_sensor: f64,
    /// Rear probe plane.
    pub rear_sensor: f64,
    /// Tool plane.
    pub tool: f64,
    /// Front backup bearing.
    pub front_backup: f64,
    /// Rear backup bearing.
    pub rear_backup: f64,
}

/// One kind of electromagnet (all magnets of the radial bearings, or the two axial ones).
#[derive(Clone, Debug, PartialEq)]
pub struct MagnetSpec {
    /// Nominal air gap s at the centred rotor, m.
    pub air_gap: f64,
    /// Force constant μ of eq. (7), N m²/A².
    pub mu: f64,
    /// Leakage inductance added to 2μ/g, H.
    pub leakage_inductance: f64,
    /// Coil resistance, Ω.
    pub resistance: f64,
    /// Current at which the iron saturates at the nominal gap, A (`None`: no saturation).
    pub saturation_current: Option<f64>,
    /// Bias force F_0 (the least force any magnet of a pair/triple is asked for), N.
    pub bias_force: f64,
}

/// Transistor bridge of one coil.
#[derive(Clone, Debug, PartialEq)]
pub struct Drive {
    /// DC-link voltage U_dc, V.
    pub dc_link: f64,
    /// Current limit of the bridge, A.
    pub current_limit: f64,
    /// PWM frequency, Hz.
    pub pwm_frequency: f64,
    /// Dead time per switching edge, s (0: ideal bridge).
    pub dead_time: f64,
    /// Model the PWM current ripple (otherwise the averaged bridge model).
    pub ripple: bool,
}

/// Backup (touchdown) bearings.
#[derive(Clone, Debug, PartialEq)]
pub struct Backup {
    /// Radial clearance, m (the rotor rests on it at start).
    pub radial_clearance: f64,
    /// Axial clearance, m.
    pub axial_clearance: f64,
    /// Contact stiffness, N/m.
    pub stiffness: f64,
    /// Contact damping, N s/m.
    pub damping: f64,
    /// Coulomb friction coefficient.
    pub friction: f64,
}

/// One harmonic of the per-revolution target runout seen by a probe.
#[derive(Clone, Debug, PartialEq)]
pub struct Runout {
    /// Probe index (0 front y, 1 front z, 2 rear y, 3 rear z, 4 axial).
    pub probe: usize,
    /// Harmonic of the spin angle (1 = once per revolution).
    pub harmonic: u32,
    /// Amplitude, m.
    pub amplitude: f64,
    /// Phase, rad.
    pub phase: f64,
}

/// Displacement probes, current sensors and encoder.
#[derive(Clone, Debug, PartialEq)]
pub struct Sensors {
    /// Quantisation step of the displacement probes, m.
    pub resolution: f64,
    /// White noise, m rms.
    pub noise_rms: f64,
    /// First-order bandwidth, Hz.
    pub bandwidth: f64,
    /// Measuring range ±, m (readings clip there and are flagged invalid).
    pub range: f64,
    /// Constant bias per probe, m.
    pub bias: [f64; 5],
    /// Target runout harmonics.
    pub runout: Vec<Runout>,
    /// Current-sensor noise, A rms.
    pub current_noise_rms: f64,
    /// Encoder counts per revolution.
    pub encoder_counts: u32,
}

/// Spindle motor (spin axis).
#[derive(Clone, Debug, PartialEq)]
pub struct Motor {
    /// Acceleration limit, rad/s².
    pub max_acceleration: f64,
    /// Time constant of the speed loop, s.
    pub speed_time_constant: f64,
}

impl Motor {
    /// The spin acceleration of the drive's speed loop at speed ω for a set speed and an
    /// acceleration limit (0: the motor's own): a proportional loop with time constant τ,
    /// limited to ±min(limit, max_acceleration): clamp((ω_set − ω)/τ, ±a_max), rad/s².
    #[inline]
    pub fn acceleration(&self, setpoint: f64, limit: f64, omega: f64) -> f64 {
        let amax = if limit > 0.0 {
            limit.min(self.max_acceleration)
        } else {
            self.max_acceleration
        };
        ((setpoint - omega) / self.speed_time_constant).clamp(-amax, amax)
    }
}

/// Mechanical unbalance.
#[derive(Clone, Debug, PartialEq)]
pub struct Unbalance {
    /// Mass times eccentricity, kg m.
    pub mass_eccentricity: f64,
    /// Axial position of the unbalance plane, m.
    pub x: f64,
    /// Angular position relative to the encoder zero, rad.
    pub phase: f64,
}

/// The cutting tool on the rotor.
#[derive(Clone, Debug, PartialEq)]
pub struct Tool {
    /// Radius R of the cutting circle, m.
    pub radius: f64,
    /// Number of edges (evenly spaced).
    pub edges: u32,
    /// Angle of edge 1 at encoder zero, measured so that the edge points straight down at
    /// spin angle φ = offset, rad.
    pub edge_offset: f64,
}

/// The workpiece and the cutting-force model.
#[derive(Clone, Debug, PartialEq)]
pub struct Workpiece {
    /// Specific cutting force k_c, N/m².
    pub specific_cutting_force: f64,
    /// Ratio of radial (thrust) to tangential cutting force.
    pub radial_force_ratio: f64,
    /// Cutting width b, m.
    pub width: f64,
    /// Depth of cut above the flat level of the edge path, m.
    pub depth_of_cut: f64,
    /// Length of the board, m.
    pub length: f64,
    /// Cell size of the height map, m.
    pub resolution: f64,
}

/// Model switches.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelOptions {
    /// Include the gyroscopic terms J1·ω of the equations of motion.
    pub gyroscopic: bool,
}

/// A complete spindle description in SI units.
#[derive(Clone, Debug, PartialEq)]
pub struct Spindle {
    /// Rotor.
    pub rotor: Rotor,
    /// Axial layout.
    pub layout: Layout,
    /// Radial bearing magnets (6).
    pub radial: MagnetSpec,
    /// Angles α_k of the three magnets of each radial bearing, rad.
    pub magnet_angles: [f64; 3],
    /// Axial bearing magnets (2).
    pub axial: MagnetSpec,
    /// Bridges.
    pub drive: Drive,
    /// Backup bearings.
    pub backup: Backup,
    /// Sensors.
    pub sensors: Sensors,
    /// Motor.
    pub motor: Motor,
    /// Unbalance.
    pub unbalance: Unbalance,
    /// Tool.
    pub tool: Tool,
    /// Workpiece.
    pub workpiece: Workpiece,
    /// Model switches.
    pub model: ModelOptions,
}

impl Spindle {
    /// The nominal lab spindle of docs/architecture.md §9.
    pub fn nominal() -> Spindle {
        // The embedded file is validated by a unit test; failing here would be a build defect.
        Spindle::from_toml_str(NOMINAL_TOML, "spindle/nominal.toml")
            .expect("the embedded nominal spindle file is valid")
    }

    /// Read and validate a spindle file.
    pub fn from_file(path: &Path) -> Result<Spindle, SpindleError> {
        Spindle::load(Some(path), &[])
    }

    /// Parse and validate spindle TOML; `source` names it in errors.
    pub fn from_toml_str(text: &str, source: &str) -> Result<Spindle, SpindleError> {
        Spindle::from_toml_str_with(text, source, &[])
    }

    /// A spindle file (None: the nominal one) with `settings` applied on top.
    pub fn load(path: Option<&Path>, settings: &[file::Setting]) -> Result<Spindle, SpindleError> {
        match path {
            Some(p) => {
                let text = file::read_text(p)?;
                Spindle::from_toml_str_with(&text, &p.display().to_string(), settings)
            }
            None => Spindle::from_toml_str_with(NOMINAL_TOML, "spindle/nominal.toml", settings),
        }
    }

    /// Parse spindle TOML with `settings` applied on top, and validate it.
    pub fn from_toml_str_with(
        text: &str,
        source: &str,
        settings: &[file::Setting],
    ) -> Result<Spindle, SpindleError> {
        let raw: file::SpindleFile = file::parse_toml_with(text, source, settings)?;
        raw.into_spindle(source)
    }

    /// The magnets of this spindle (positions, directions, constants).
    pub fn magnets(&self) -> Magnets {
        Magnets::new(self)
    }

    /// Front bearing lever arm l_f, m.
    pub fn l_f(&self) -> f64 {
        self.layout.front_bearing
    }

    /// Rear bearing lever arm l_r (positive), m.
    pub fn l_r(&self) -> f64 {
        -self.layout.rear_bearing
    }

    /// Weight m·g, N.
    pub fn weight(&self) -> f64 {
        self.rotor.mass * G
    }
}

/// Deserialize helper used by the file module.
pub(crate) fn default_true() -> bool {
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_drive_is_a_limited_proportional_speed_loop() {
        // Nominal motor: τ = 0.05 s, a_max = 100 rad/s². 0.5 rad/s below the set speed:
        // 0.5/0.05 = 10 rad/s²; 10 rad/s below: 200 rad/s², limited to 100; a commanded
        // limit of 40 rad/s² limits it further; at the set speed nothing.
        let m = Spindle::nominal().motor;
        assert!(
            (m.speed_time_constant - 0.05).abs() < 1e-12
                && (m.max_acceleration - 100.0).abs() < 1e-12
        );
        assert!((m.acceleration(10.47, 0.0, 9.97) - 10.0).abs() < 1e-9);
        assert!((m.acceleration(10.47, 0.0, 0.47) - 100.0).abs() < 1e-9);
        assert!((m.acceleration(0.0, 0.0, 10.0) + 100.0).abs() < 1e-9);
        assert!((m.acceleration(10.47, 40.0, 0.47) - 40.0).abs() < 1e-9);
        assert!((m.acceleration(10.47, 500.0, 0.47) - 100.0).abs() < 1e-9);
        assert_eq!(m.acceleration(10.47, 0.0, 10.47), 0.0);
    }

    #[test]
    fn nominal_file_is_valid_and_matches_design_table() {
        let s = Spindle::nominal();
        assert_eq!(s.rotor.mass, 10.0);
        assert_eq!(s.rotor.length, 0.6);
        // A steel cylinder of 10 kg, 0.6 m, r = 26 mm: J1 = m r²/2, J2 = m(3r² + l²)/12.
        let r = s.rotor.radius;
        assert!((s.rotor.spin_inertia - 10.0 * r * r / 2.0).abs() < 0.01e-3);
        let j2 = 10.0 * (3.0 * r * r + 0.36) / 12.0;
        assert!((s.rotor.transverse_inertia - j2).abs() / j2 < 0.01);
        assert_eq!(s.radial.air_gap, 0.5e-3);
        assert_eq!(s.backup.radial_clearance, 0.25e-3);
        // L(s) = 2 μ / s = 14.4 mH.
        let l = s
            .magnets()
            .inductance(geometry::Kind::Radial, s.radial.air_gap);
        assert!((l - 14.4e-3).abs() < 1e-9, "{l}");
        assert_eq!(s.sensors.encoder_counts, 16384);
    }
}
