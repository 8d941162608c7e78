//! Fault injection: every fault class of the DBC's `HOST_FAULT.FaultClass`, scheduled (CLI
//! or TOML: start time and duration) or injected and cleared by host command frames.
//!
//! Bus faults act where frames leave and enter the plant (one place owns the virtual wire);
//! sensor, drive and mechanical faults act on the physics.
//!
//! Targets: for bus faults 0 = both directions, 1 = plant → controller (sensor frames),
//! 2 = controller → plant (duty frames); for sensor faults the probe (0 front y, 1 front z,
//! 2 rear y, 3 rear z, 4 axial); for coil faults the coil (0-based, 0..=7). Parameters in
//! SI units: probabilities, seconds, metres, newtons, kg m, fractions of U_dc.

mod error;
pub use error::FaultError;

use crate::plant::SensorFaults;
use crate::rng::Rng;
use can_protocol::bench::PROBES;
use can_protocol::CanFrame;
use spindle::COILS;
use std::fmt;
use std::str::FromStr;

/// Fault classes, with the codes of `HOST_FAULT.FaultClass`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FaultClass {
    /// Random frame loss; param = probability per frame.
    LossRandom = 1,
    /// Every frame lost while active (a burst).
    LossBurst = 2,
    /// Extra latency of the duty set; param = seconds.
    ExtraLatency = 3,
    /// Random extra latency, uniform in [0, param] seconds.
    LatencyJitter = 4,
    /// Corrupted payload (the CRC no longer matches); param = probability per frame.
    CorruptCrc = 5,
    /// Frames sent twice; param = probability per frame.
    Duplicate = 6,
    /// The previous cycle's frames are sent again instead of new ones.
    Stale = 7,
    /// Probe output frozen at its value when the fault starts.
    SensorStuck = 8,
    /// Probe dead: output at the negative rail (out of range).
    SensorDead = 9,
    /// Extra probe noise; param = m rms.
    SensorNoisy = 10,
    /// Probe offset; param = m.
    SensorOffset = 11,
    /// Probe saturates at ± param m.
    SensorSaturated = 12,
    /// Encoder misses counts; param = probability per count.
    EncoderMissingCounts = 13,
    /// Coil open circuit.
    CoilOpen = 14,
    /// Bridge failure: the bridge stops switching and reports the fault.
    BridgeFailure = 15,
    /// DC-link sag; param = remaining fraction of U_dc.
    DcLinkSag = 16,
    /// Cutting-force impulse (a knot); param = N on the tool (thrust up and tangential).
    CutImpulse = 17,
    /// Unbalance step at the tool plane; param = kg m.
    UnbalanceStep = 18,
}

/// All classes in code order.
pub const ALL_CLASSES: [FaultClass; 18] = [
    FaultClass::LossRandom,
    FaultClass::LossBurst,
    FaultClass::ExtraLatency,
    FaultClass::LatencyJitter,
    FaultClass::CorruptCrc,
    FaultClass::Duplicate,
    FaultClass::Stale,
    FaultClass::SensorStuck,
    FaultClass::SensorDead,
    FaultClass::SensorNoisy,
    FaultClass::SensorOffset,
    FaultClass::SensorSaturated,
    FaultClass::EncoderMissingCounts,
    FaultClass::CoilOpen,
    FaultClass::BridgeFailure,
    FaultClass::DcLinkSag,
    FaultClass::CutImpulse,
    FaultClass::UnbalanceStep,
];

impl FaultClass {
    /// From the DBC code.
    pub fn from_code(code: u8) -> Option<FaultClass> {
        ALL_CLASSES.iter().copied().find(|c| *c as u8 == code)
    }

    /// The DBC's name (`LossRandom`, …).
    pub fn name(self) -> &'static str {
        match self {
            FaultClass::LossRandom => "LossRandom",
            FaultClass::LossBurst => "LossBurst",
            FaultClass::ExtraLatency => "ExtraLatency",
            FaultClass::LatencyJitter => "LatencyJitter",
            FaultClass::CorruptCrc => "CorruptCrc",
            FaultClass::Duplicate => "Duplicate",
            FaultClass::Stale => "Stale",
            FaultClass::SensorStuck => "SensorStuck",
            FaultClass::SensorDead => "SensorDead",
            FaultClass::SensorNoisy => "SensorNoisy",
            FaultClass::SensorOffset => "SensorOffset",
            FaultClass::SensorSaturated => "SensorSaturated",
            FaultClass::EncoderMissingCounts => "EncoderMissingCounts",
            FaultClass::CoilOpen => "CoilOpen",
            FaultClass::BridgeFailure => "BridgeFailure",
            FaultClass::DcLinkSag => "DcLinkSag",
            FaultClass::CutImpulse => "CutImpulse",
            FaultClass::UnbalanceStep => "UnbalanceStep",
        }
    }

    /// The snake_case name used in TOML and on the command line (`loss_random`, …).
    pub fn snake_name(self) -> String {
        let mut out = String::new();
        for (k, ch) in self.name().chars().enumerate() {
            if ch.is_uppercase() {
                if k > 0 {
                    out.push('_');
                }
                out.extend(ch.to_lowercase());
            } else {
                out.push(ch);
            }
        }
        out
    }

    /// Largest valid target of this class.
    pub fn max_target(self) -> u8 {
        use FaultClass::*;
        match self {
            LossRandom | LossBurst | CorruptCrc | Duplicate | Stale => 2,
            ExtraLatency | LatencyJitter => 0,
            SensorStuck | SensorDead | SensorNoisy | SensorOffset | SensorSaturated => {
                PROBES as u8 - 1
            }
            CoilOpen | BridgeFailure => COILS as u8 - 1,
            EncoderMissingCounts | DcLinkSag | CutImpulse | UnbalanceStep => 0,
        }
    }

    /// Check a parameter's range; the error says what is expected.
    pub fn check_param(self, p: f64) -> Result<(), FaultError> {
        use FaultClass::*;
        let ok = p.is_finite()
            && match self {
                LossRandom | CorruptCrc | Duplicate | EncoderMissingCounts => {
                    (0.0..=1.0).contains(&p)
                }
                DcLinkSag => (0.0..=1.0).contains(&p),
                ExtraLatency | LatencyJitter => (0.0..=1.0).contains(&p),
                SensorNoisy | SensorSaturated | UnbalanceStep => p >= 0.0,
                _ => true,
            };
        if ok {
            Ok(())
        } else {
            Err(FaultError::ParamRange {
                class: self,
                param: p,
                expected: match self {
                    LossRandom | CorruptCrc | Duplicate | EncoderMissingCounts => {
                        "a probability in [0, 1]"
                    }
                    DcLinkSag => "the remaining fraction of U_dc, in [0, 1]",
                    ExtraLatency | LatencyJitter => "seconds in [0, 1]",
                    _ => "a finite, non-negative number",
                },
            })
        }
    }
}

impl fmt::Display for FaultClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.snake_name())
    }
}

impl FromStr for FaultClass {
    type Err = can_protocol::error::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ALL_CLASSES
            .iter()
            .copied()
            .find(|c| c.snake_name() == s || c.name() == s)
            .ok_or_else(|| {
                can_protocol::error::UnknownName::new(
                    "fault class",
                    s,
                    ALL_CLASSES.iter().map(|c| c.snake_name()),
                )
            })
    }
}

/// Parse a target given by name or number for a class.
pub fn parse_target(class: FaultClass, s: &str) -> Result<u8, FaultError> {
    use FaultClass::*;
    // Names belong to the classes they make sense for.
    let named = match class {
        LossRandom | LossBurst | CorruptCrc | Duplicate | Stale => match s {
            "both" => Some(0),
            "to_controller" | "sensors" => Some(1),
            "to_plant" | "duties" => Some(2),
            _ => None,
        },
        SensorStuck | SensorDead | SensorNoisy | SensorOffset | SensorSaturated => {
            spindle::file::PROBE_NAMES
                .iter()
                .position(|p| *p == s)
                .map(|k| k as u8)
        }
        CoilOpen | BridgeFailure => s
            .strip_prefix("coil")
            .and_then(|n| n.parse::<u8>().ok())
            .filter(|n| (1..=COILS as u8).contains(n))
            .map(|n| n - 1),
        _ => None,
    };
    let t = match named {
        Some(t) => t,
        None => s.parse::<u8>().map_err(|_| FaultError::Target {
            class,
            target: s.into(),
        })?,
    };
    if t > class.max_target() {
        return Err(FaultError::TargetRange { class, target: t });
    }
    Ok(t)
}

/// One fault: what, where, how strong, when.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fault {
    /// Class.
    pub class: FaultClass,
    /// Target (see the module doc).
    pub target: u8,
    /// Parameter (SI).
    pub param: f64,
    /// Start, simulated seconds.
    pub start: f64,
    /// Duration, s (`None`: until cleared or the end of the run).
    pub duration: Option<f64>,
}

impl Fault {
    /// Active at time t?
    pub fn active(&self, t: f64) -> bool {
        t >= self.start && self.duration.is_none_or(|d| t < self.start + d)
    }
}

impl fmt::Display for Fault {
    /// The syntax [`Fault::from_str`] reads (`loss_random:2:0.05@1+0.5`): a fault given to the
    /// plant on its command line reads back as the same fault.
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(
            f,
            "{}:{}:{}@{}",
            self.class, self.target, self.param, self.start
        )?;
        if let Some(d) = self.duration {
            write!(f, "+{d}")?;
        }
        Ok(())
    }
}

impl FromStr for Fault {
    type Err = FaultError;
    /// `CLASS[:TARGET[:PARAM]]@START[+DURATION]`, e.g. `sensor_stuck:front_y@0.5+0.1`,
    /// `loss_random:to_plant:0.05@1.0+0.5`, `dc_link_sag::0.6@0.8`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let syntax = |why: String| FaultError::Syntax {
            fault: s.into(),
            why,
        };
        let (what, when) = s
            .split_once('@')
            .ok_or_else(|| syntax("expected CLASS[:TARGET[:PARAM]]@START[+DURATION]".into()))?;
        let mut parts = what.split(':');
        let class: FaultClass = parts.next().unwrap_or("").parse()?;
        let target = match parts.next() {
            None | Some("") => 0,
            Some(t) => parse_target(class, t)?,
        };
        let param = match parts.next() {
            None | Some("") => 0.0,
            Some(p) => p
                .parse::<f64>()
                .map_err(|_| syntax(format!("bad parameter '{p}'")))?,
        };
        if parts.next().is_some() {
            return Err(syntax("too many ':' fields".into()));
        }
        class
            .check_param(param)
            .map_err(|e| syntax(e.to_string()))?;
        let (start, duration) = match when.split_once('+') {
            Some((a, d)) => (a, Some(d)),
            None => (when, None),
        };
        let start: f64 = start
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite() && *v >= 0.0)
            .ok_or_else(|| syntax(format!("bad start time '{start}'")))?;
        let duration = match duration {
            None => None,
            Some(d) => Some(
                d.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && *v > 0.0)
                    .ok_or_else(|| syntax(format!("bad duration '{d}'")))?,
            ),
        };
        Ok(Fault {
            class,
            target,
            param,
            start,
            duration,
        })
    }
}

/// A frame as it leaves the plant after the bus faults.
#[derive(Clone, Debug, Default)]
pub struct Outgoing {
    /// Frames to put on the bus.
    pub frames: Vec<CanFrame>,
    /// Whether the controller gets a complete, new, valid sensor set (and so will answer).
    pub complete: bool,
}

/// Counters of what the fault layer did.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct FaultCounts {
    /// Frames dropped, plant → controller.
    pub dropped_tx: u64,
    /// Frames dropped, controller → plant.
    pub dropped_rx: u64,
    /// Frames corrupted (both directions).
    pub corrupted: u64,
    /// Frames duplicated.
    pub duplicated: u64,
    /// Stale sets substituted.
    pub stale: u64,
    /// Duty sets given extra latency.
    pub delayed: u64,
    /// The extra latency given to them, summed, s.
    pub delay_total_s: f64,
    /// Encoder counts missed (the physics' encoder, counted by the plant).
    pub encoder_counts_missed: u64,
}

/// The fault layer's state: scheduled faults, host-injected faults, held values.
#[derive(Clone, Debug)]
pub struct FaultState {
    scheduled: Vec<Fault>,
    injected: Vec<Fault>,
    stuck_values: [Option<f64>; PROBES],
    last_tx: Vec<CanFrame>,
    last_rx: Vec<CanFrame>,
    rng: Rng,
    /// What was done.
    pub counts: FaultCounts,
}

impl FaultState {
    /// A fault layer with a schedule; `seed` drives its random draws.
    pub fn new(schedule: Vec<Fault>, seed: u64) -> FaultState {
        FaultState {
            scheduled: schedule,
            injected: Vec::new(),
            stuck_values: [None; PROBES],
            last_tx: Vec::new(),
            last_rx: Vec::new(),
            rng: Rng::new(seed ^ 0xFA17_FA17),
            counts: FaultCounts::default(),
        }
    }

    /// Inject a fault now (host command): active from `t` until cleared.
    pub fn inject(&mut self, class: FaultClass, target: u8, param: f64, t: f64) {
        self.clear(class, target);
        self.injected.push(Fault {
            class,
            target,
            param,
            start: t,
            duration: None,
        });
    }

    /// Clear injected faults of a class and target (host command).
    pub fn clear(&mut self, class: FaultClass, target: u8) {
        self.injected
            .retain(|f| !(f.class == class && f.target == target));
    }

    /// Clear every injected fault and end every scheduled one (host command).
    pub fn clear_all(&mut self, t: f64) {
        self.injected.clear();
        for f in &mut self.scheduled {
            if f.active(t) {
                f.duration = Some((t - f.start).max(0.0));
            }
        }
    }

    /// Faults active at t.
    pub fn active(&self, t: f64) -> impl Iterator<Item = &Fault> {
        self.scheduled
            .iter()
            .chain(&self.injected)
            .filter(move |f| f.active(t))
    }

    fn any(&self, t: f64, class: FaultClass) -> Option<&Fault> {
        self.active(t).find(|f| f.class == class)
    }

    fn direction_hits(&self, t: f64, class: FaultClass, dir: u8) -> Option<f64> {
        self.active(t)
            .filter(|f| f.class == class && (f.target == 0 || f.target == dir))
            .map(|f| f.param)
            .reduce(f64::max)
    }

    /// Sensor faults in force at t; `filtered` are the probes' current readings (held
    /// when a stuck fault starts).
    pub fn sensor_faults(&mut self, t: f64, readings: &[f64; PROBES]) -> SensorFaults {
        let mut sf = SensorFaults::default();
        let mut stuck_now = [false; PROBES];
        let active: Vec<Fault> = self.active(t).cloned().collect();
        for f in &active {
            let k = usize::from(f.target).min(PROBES - 1);
            match f.class {
                FaultClass::SensorStuck => {
                    stuck_now[k] = true;
                    let held = *self.stuck_values[k].get_or_insert(readings[k]);
                    sf.stuck[k] = Some(held);
                }
                FaultClass::SensorDead => sf.dead[k] = true,
                FaultClass::SensorNoisy => sf.extra_noise[k] = sf.extra_noise[k].max(f.param),
                FaultClass::SensorOffset => sf.offset[k] += f.param,
                FaultClass::SensorSaturated => {
                    sf.saturate[k] = Some(sf.saturate[k].map_or(f.param, |s: f64| s.min(f.param)))
                }
                FaultClass::EncoderMissingCounts => sf.encoder_miss = sf.encoder_miss.max(f.param),
                _ => {}
            }
        }
        for (k, now) in stuck_now.iter().enumerate() {
            if !now {
                self.stuck_values[k] = None;
            }
        }
        sf
    }

    /// Drive and mechanical faults at t: (coil open mask, bridge failed mask, DC-link
    /// factor, extra tool force (y, z), extra unbalance).
    pub fn drive_faults(&self, t: f64, radial_ratio: f64) -> DriveFaults {
        let mut d = DriveFaults {
            dc_link_factor: 1.0,
            ..DriveFaults::default()
        };
        for f in self.active(t) {
            let c = usize::from(f.target).min(COILS - 1);
            match f.class {
                FaultClass::CoilOpen => d.coil_open[c] = true,
                FaultClass::BridgeFailure => d.bridge_failed[c] = true,
                FaultClass::DcLinkSag => d.dc_link_factor = d.dc_link_factor.min(f.param),
                FaultClass::CutImpulse => {
                    d.extra_force.0 += radial_ratio * f.param;
                    d.extra_force.1 += f.param;
                }
                FaultClass::UnbalanceStep => d.extra_unbalance += f.param,
                _ => {}
            }
        }
        d
    }

    fn corrupt(frame: &mut CanFrame, rng: &mut Rng) {
        // Flip one payload bit outside the CRC byte: the receiver's CRC check must fail.
        let len = frame.len();
        if len > 1 {
            let byte = 1 + (rng.next_u64() as usize) % (len - 1);
            let bit = (rng.next_u64() % 8) as u8;
            frame.data_mut()[byte] ^= 1 << bit;
        }
    }

    /// Apply the plant → controller bus faults to one cycle's sensor frames.
    pub fn outgoing(&mut self, t: f64, frames: Vec<CanFrame>) -> Outgoing {
        const DIR: u8 = 1;
        if self.direction_hits(t, FaultClass::Stale, DIR).is_some() && !self.last_tx.is_empty() {
            self.counts.stale += 1;
            return Outgoing {
                frames: self.last_tx.clone(),
                complete: false,
            };
        }
        self.last_tx.clone_from(&frames);
        let burst = self.direction_hits(t, FaultClass::LossBurst, DIR).is_some();
        let p_loss = self
            .direction_hits(t, FaultClass::LossRandom, DIR)
            .unwrap_or(0.0);
        let p_corrupt = self
            .direction_hits(t, FaultClass::CorruptCrc, DIR)
            .unwrap_or(0.0);
        let p_dup = self
            .direction_hits(t, FaultClass::Duplicate, DIR)
            .unwrap_or(0.0);
        let mut out = Outgoing {
            frames: Vec::with_capacity(frames.len() + 1),
            complete: true,
        };
        for mut f in frames {
            if burst || self.rng.chance(p_loss) {
                self.counts.dropped_tx += 1;
                out.complete = false;
                continue;
            }
            if self.rng.chance(p_corrupt) {
                Self::corrupt(&mut f, &mut self.rng);
                self.counts.corrupted += 1;
                out.complete = false;
            }
            if self.rng.chance(p_dup) {
                self.counts.duplicated += 1;
                out.frames.push(f);
            }
            out.frames.push(f);
        }
        out
    }

    /// Apply the controller → plant bus faults to one received frame: none, one or two
    /// frames come out (stale: the last frame of the same id instead of the new one).
    pub fn incoming(&mut self, t: f64, mut f: CanFrame) -> Vec<CanFrame> {
        const DIR: u8 = 2;
        let id = f.id();
        if self.direction_hits(t, FaultClass::Stale, DIR).is_some() {
            if let Some(old) = self.last_rx.iter().find(|o| o.id() == id) {
                self.counts.stale += 1;
                return vec![*old];
            }
        }
        match self.last_rx.iter_mut().find(|o| o.id() == id) {
            Some(slot) => slot.clone_from(&f),
            None => self.last_rx.push(f),
        }
        let burst = self.direction_hits(t, FaultClass::LossBurst, DIR).is_some();
        let p_loss = self
            .direction_hits(t, FaultClass::LossRandom, DIR)
            .unwrap_or(0.0);
        if burst || self.rng.chance(p_loss) {
            self.counts.dropped_rx += 1;
            return Vec::new();
        }
        let p_corrupt = self
            .direction_hits(t, FaultClass::CorruptCrc, DIR)
            .unwrap_or(0.0);
        if self.rng.chance(p_corrupt) {
            Self::corrupt(&mut f, &mut self.rng);
            self.counts.corrupted += 1;
        }
        let p_dup = self
            .direction_hits(t, FaultClass::Duplicate, DIR)
            .unwrap_or(0.0);
        if self.rng.chance(p_dup) {
            self.counts.duplicated += 1;
            return vec![f, f];
        }
        vec![f]
    }

    /// Extra latency of the duty set received at t, s.
    pub fn extra_latency(&mut self, t: f64) -> f64 {
        let fixed = self
            .any(t, FaultClass::ExtraLatency)
            .map_or(0.0, |f| f.param);
        let jitter = self
            .any(t, FaultClass::LatencyJitter)
            .map_or(0.0, |f| f.param);
        let extra = fixed
            + if jitter > 0.0 {
                jitter * self.rng.uniform()
            } else {
                0.0
            };
        if extra > 0.0 {
            self.counts.delayed += 1;
            self.counts.delay_total_s += extra;
        }
        extra
    }
}

/// Drive and mechanical faults in force.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DriveFaults {
    /// Coils with an open circuit.
    pub coil_open: [bool; COILS],
    /// Bridges that failed.
    pub bridge_failed: [bool; COILS],
    /// Remaining fraction of the DC-link voltage.
    pub dc_link_factor: f64,
    /// Extra force on the tool (y, z), N.
    pub extra_force: (f64, f64),
    /// Extra unbalance, kg m.
    pub extra_unbalance: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use can_protocol::bench::{ProfileCodec, SensorSet};
    use can_protocol::{Catalog, DutySet, Profile};

    #[test]
    fn names_codes_and_parsing() {
        for (k, c) in ALL_CLASSES.iter().enumerate() {
            assert_eq!(*c as usize, k + 1);
            assert_eq!(FaultClass::from_code(k as u8 + 1), Some(*c));
            assert_eq!(c.snake_name().parse::<FaultClass>().unwrap(), *c);
            assert_eq!(c.name().parse::<FaultClass>().unwrap(), *c);
        }
        // The DBC's value table names the same classes with the same codes.
        let m = Catalog::amb().message("HOST_FAULT").unwrap();
        let s = m.signal("FaultClass").unwrap();
        for c in ALL_CLASSES {
            assert_eq!(s.label(c as i64), Some(c.name()), "{c}");
        }
        let f: Fault = "loss_random:to_plant:0.05@1.0+0.5".parse().unwrap();
        assert_eq!(
            (f.class, f.target, f.param, f.start, f.duration),
            (FaultClass::LossRandom, 2, 0.05, 1.0, Some(0.5))
        );
        // Display writes what FromStr reads (the runner passes faults to the plant so).
        for text in [
            "loss_random:to_plant:0.05@1.0+0.5",
            "sensor_offset:front_z:2e-5@0.6+0.25",
            "dc_link_sag::0.6@0.8",
        ] {
            let f: Fault = text.parse().unwrap();
            assert_eq!(f.to_string().parse::<Fault>().unwrap(), f, "{text} → {f}");
        }
        let f: Fault = "coil_open:coil3@0.2".parse().unwrap();
        assert_eq!((f.target, f.duration), (2, None));
        let f: Fault = "sensor_stuck:rear_z@0".parse().unwrap();
        assert_eq!(f.target, 3);
        // Each mistake is named for what it is.
        for (bad, want) in [
            ("nope@1", "unknown fault class 'nope'"),
            (
                "loss_random:to_plant:2@1",
                "fault 'loss_random:to_plant:2@1': parameter 2 out of range for loss_random (a probability in [0, 1])",
            ),
            ("sensor_dead:coil9@1", "bad fault target 'coil9' for sensor_dead"),
            ("coil_open:coil9@1", "bad fault target 'coil9' for coil_open"),
            ("coil_open:9@1", "target 9 out of range for coil_open (0..=7)"),
            (
                "dc_link_sag::0.5",
                "fault 'dc_link_sag::0.5': expected CLASS[:TARGET[:PARAM]]@START[+DURATION]",
            ),
            ("dc_link_sag::0.5@-1", "fault 'dc_link_sag::0.5@-1': bad start time '-1'"),
            ("dc_link_sag::0.5@1+0", "fault 'dc_link_sag::0.5@1+0': bad duration '0'"),
        ] {
            let e = bad.parse::<Fault>().unwrap_err().to_string();
            assert!(e.starts_with(want), "{bad}: {e}");
        }
    }

    #[test]
    fn bus_faults_on_frames() {
        let codec = ProfileCodec::new(Catalog::amb(), Profile::Classic).unwrap();
        let mut frames = Vec::new();
        codec
            .encode_sensors(&SensorSet::hovering(), 1, &mut frames)
            .unwrap();
        // Burst: everything lost, the controller will not answer.
        let mut fs = FaultState::new(vec!["loss_burst:to_controller@1+1".parse().unwrap()], 1);
        let out = fs.outgoing(0.5, frames.clone());
        assert!(out.complete && out.frames.len() == 4);
        let out = fs.outgoing(1.5, frames.clone());
        assert!(!out.complete && out.frames.is_empty());
        // Duty direction untouched by a to_controller fault.
        assert_eq!(fs.incoming(1.5, frames[0]).len(), 1);
        // Corruption: every frame fails its CRC.
        let mut fs = FaultState::new(vec!["corrupt_crc:both:1@0".parse().unwrap()], 1);
        let out = fs.outgoing(0.0, frames.clone());
        let mut s = SensorSet::default();
        let mut d = DutySet::default();
        for f in &out.frames {
            assert!(codec.decode(f, &mut s, &mut d).is_err());
        }
        // Random loss at 30 %: close to 30 % of 4000 frames dropped (binomial σ ≈ 29).
        let mut fs = FaultState::new(vec!["loss_random:both:0.3@0".parse().unwrap()], 2);
        let mut sent = 0;
        for _ in 0..1000 {
            sent += fs.outgoing(0.0, frames.clone()).frames.len();
        }
        let lost = 4000 - sent;
        assert!((1080..=1320).contains(&lost), "{lost}");
        // Stale: the previous set again.
        let mut fs = FaultState::new(vec!["stale:to_controller@1+1".parse().unwrap()], 1);
        fs.outgoing(0.0, frames.clone());
        let mut newer = Vec::new();
        codec
            .encode_sensors(&SensorSet::hovering(), 2, &mut newer)
            .unwrap();
        let out = fs.outgoing(1.2, newer);
        assert_eq!(out.frames, frames);
        assert!(!out.complete);
    }

    #[test]
    fn stuck_sensor_holds_its_value_and_releases() {
        let mut fs = FaultState::new(vec!["sensor_stuck:front_y@1+1".parse().unwrap()], 1);
        let mut r = [1e-6, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(fs.sensor_faults(0.5, &r).stuck[0], None);
        assert_eq!(fs.sensor_faults(1.0, &r).stuck[0], Some(1e-6));
        r[0] = 5e-6;
        assert_eq!(fs.sensor_faults(1.5, &r).stuck[0], Some(1e-6));
        assert_eq!(fs.sensor_faults(2.5, &r).stuck[0], None);
    }

    #[test]
    fn host_inject_and_clear() {
        let mut fs = FaultState::new(vec!["dc_link_sag::0.5@0".parse().unwrap()], 1);
        fs.inject(FaultClass::CoilOpen, 4, 0.0, 1.0);
        let d = fs.drive_faults(1.0, 0.5);
        assert!(d.coil_open[4] && d.dc_link_factor == 0.5);
        fs.clear(FaultClass::CoilOpen, 4);
        assert!(!fs.drive_faults(1.0, 0.5).coil_open[4]);
        fs.clear_all(2.0);
        assert_eq!(fs.drive_faults(2.0, 0.5).dc_link_factor, 1.0);
    }
}
