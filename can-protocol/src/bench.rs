//! Typed messages of the bench on top of the catalog: sensor sets and duty sets for each bus
//! profile, and a helper to encode any message by signal name with E2E protection.
//!
//! Signals are bound to quantities by name (`PosFrontY`, `CoilCur3`, `Duty8`, …) once, when a
//! [`ProfileCodec`] is built; encoding and decoding then touch only precompiled accessors.

use crate::dbc::{Catalog, MessageDef};
use crate::e2e;
use crate::error::CodecError;
use crate::frame::CanFrame;
use crate::wire::{self, Bitrates};

/// Number of displacement probes: front y, front z, rear y, rear z, axial.
pub const PROBES: usize = 5;
/// Number of coils: 1-3 front bearing, 4-6 rear bearing, 7-8 axial bearing.
pub const COILS: usize = 8;

/// The controller's compute time per cycle that the bench assumes where it cannot measure it,
/// s: the lockstep plant's modelled arrival offset, the controller's default loop delay, and
/// what TEL_CTL reports in lockstep.
pub const NOMINAL_COMPUTE_TIME: f64 = 20e-6;

/// A bus profile of docs/architecture.md §4.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// Classic CAN, 1 Mbit/s, 1 kHz control rate.
    Classic,
    /// CAN FD, 1 Mbit/s arbitration, 5 Mbit/s data with BRS, 4 kHz control rate.
    Fd,
}

impl Profile {
    /// The `AmbProfile` attribute value of this profile's control frames.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Classic => "classic",
            Profile::Fd => "fd",
        }
    }
    /// Control rate, Hz.
    pub fn rate_hz(self) -> f64 {
        match self {
            Profile::Classic => 1000.0,
            Profile::Fd => 4000.0,
        }
    }
    /// Control period, s.
    pub fn period(self) -> f64 {
        1.0 / self.rate_hz()
    }
    /// Bitrates of the profile.
    pub fn bitrates(self) -> Bitrates {
        match self {
            Profile::Classic => Bitrates::CLASSIC_1M,
            Profile::Fd => Bitrates::FD_1M_5M,
        }
    }
}

impl std::str::FromStr for Profile {
    type Err = crate::error::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [Profile::Classic, Profile::Fd]
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| crate::error::UnknownName::new("bus profile", s, ["classic", "fd"]))
    }
}

/// One sample of all plant sensors (SI units).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SensorSet {
    /// Probe displacements, m: front y, front z, rear y, rear z, axial.
    pub positions: [f64; PROBES],
    /// Encoder count modulo 16384.
    pub encoder_count: u16,
    /// Index pulse seen since the previous sample.
    pub encoder_index: bool,
    /// All probes within range.
    pub valid: bool,
    /// Coil currents, A.
    pub currents: [f64; COILS],
    /// Bridge enable mask (FD profile carries it in the sensor frame).
    pub bridge_enable: u8,
    /// Drive fault code (FD profile carries it in the sensor frame).
    pub drive_fault: u8,
}

impl SensorSet {
    /// A rotor hovering at the centre with the nominal bias currents of docs/architecture.md §9
    /// (magnet 1 of each radial bearing 2.19 A, magnets 2 and 3 1.18 A), a few µm of
    /// displacement on each probe, all bridges on: example content for benchmarks and tests.
    pub fn hovering() -> SensorSet {
        SensorSet {
            positions: [1e-6, -2e-6, 3e-6, -4e-6, 5e-6],
            encoder_count: 4321,
            encoder_index: false,
            valid: true,
            currents: [2.19, 1.18, 1.18, 2.19, 1.18, 1.18, 0.5, -0.5],
            bridge_enable: 0xFF,
            drive_fault: 0,
        }
    }
}

/// One set of bridge duty cycles in [-1, 1].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DutySet {
    /// Duty of each coil's bridge.
    pub duties: [f64; COILS],
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Field {
    Pos(usize),
    EncCount,
    EncIndex,
    Valid,
    Cur(usize),
    Bridge,
    Fault,
    Duty(usize),
    E2e,
}

fn field_of(name: &str) -> Option<Field> {
    let idx = |prefix: &str, n: usize| {
        name.strip_prefix(prefix)
            .and_then(|d| d.parse::<usize>().ok())
            .filter(|&k| (1..=n).contains(&k))
            .map(|k| k - 1)
    };
    Some(match name {
        "PosFrontY" => Field::Pos(0),
        "PosFrontZ" => Field::Pos(1),
        "PosRearY" => Field::Pos(2),
        "PosRearZ" => Field::Pos(3),
        "PosAxial" => Field::Pos(4),
        "EncCount" => Field::EncCount,
        "EncIndex" => Field::EncIndex,
        "SensValid" => Field::Valid,
        "BridgeEnable" => Field::Bridge,
        "DriveFault" => Field::Fault,
        crate::dbc::E2E_CRC_SIGNAL | crate::dbc::E2E_COUNTER_SIGNAL => Field::E2e,
        _ => {
            if let Some(k) = idx("CoilCur", COILS) {
                Field::Cur(k)
            } else if let Some(k) = idx("Duty", COILS) {
                Field::Duty(k)
            } else {
                return None;
            }
        }
    })
}

#[derive(Clone, Debug)]
struct Bound {
    msg: usize,
    fields: Vec<(usize, Field)>,
}

/// Encoder/decoder of one profile's control frames.
#[derive(Clone, Debug)]
pub struct ProfileCodec {
    cat: Catalog,
    profile: Profile,
    sensors: Vec<Bound>,
    duties: Vec<Bound>,
}

/// Which part of a profile's frame set a frame was.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Sensor frame number `k` of the profile (0-based), with its E2E counter.
    Sensors {
        /// Frame number within the sensor set.
        k: usize,
        /// Number of sensor frames per set.
        of: usize,
        /// E2E counter.
        counter: u8,
    },
    /// Duty frame number `k` of the profile, with its E2E counter.
    Duties {
        /// Frame number within the duty set.
        k: usize,
        /// Number of duty frames per set.
        of: usize,
        /// E2E counter.
        counter: u8,
    },
}

/// Why a control frame was not accepted.
#[derive(Clone, Debug, PartialEq)]
pub enum Rejection {
    /// Not a control frame of this profile.
    NotControl,
    /// Wrong length or format for its id.
    Malformed(CodecError),
    /// CRC mismatch.
    BadCrc,
}

impl ProfileCodec {
    /// Bind a catalog's control messages of `profile` (by the `AmbProfile` attribute; the
    /// transmitter PLANT sends sensors, CTL sends duties) to the typed sets.
    pub fn new(cat: &Catalog, profile: Profile) -> Result<ProfileCodec, CodecError> {
        let mut sensors = Vec::new();
        let mut duties = Vec::new();
        for (mi, m) in cat.messages().iter().enumerate() {
            if m.profile.as_deref() != Some(profile.name()) {
                continue;
            }
            if m.e2e.is_none() {
                return Err(CodecError::Mapping {
                    message: m.name.clone(),
                    what: "control frame without E2E protection".into(),
                });
            }
            let mut fields = Vec::new();
            for (si, s) in m.signals.iter().enumerate() {
                let f = field_of(&s.name).ok_or_else(|| CodecError::Mapping {
                    message: m.name.clone(),
                    what: format!("signal '{}' has no quantity", s.name),
                })?;
                if f != Field::E2e {
                    fields.push((si, f));
                }
            }
            let is_duty = fields.iter().any(|(_, f)| matches!(f, Field::Duty(_)));
            let b = Bound { msg: mi, fields };
            if is_duty {
                duties.push(b);
            } else {
                sensors.push(b);
            }
        }
        let covered = |bs: &[Bound], want: &dyn Fn(Field) -> bool, n: usize| {
            bs.iter()
                .flat_map(|b| b.fields.iter())
                .filter(|(_, f)| want(*f))
                .count()
                == n
        };
        if !covered(&sensors, &|f| matches!(f, Field::Pos(_)), PROBES)
            || !covered(&sensors, &|f| matches!(f, Field::Cur(_)), COILS)
        {
            return Err(CodecError::Mapping {
                message: profile.name().into(),
                what: "sensor frames must carry 5 positions and 8 currents".into(),
            });
        }
        if !covered(&duties, &|f| matches!(f, Field::Duty(_)), COILS) {
            return Err(CodecError::Mapping {
                message: profile.name().into(),
                what: "duty frames must carry 8 duties".into(),
            });
        }
        Ok(ProfileCodec {
            cat: cat.clone(),
            profile,
            sensors,
            duties,
        })
    }

    /// The profile.
    pub fn profile(&self) -> Profile {
        self.profile
    }

    /// The catalog.
    pub fn catalog(&self) -> &Catalog {
        &self.cat
    }

    /// Sensor frames per set.
    pub fn sensor_frames(&self) -> usize {
        self.sensors.len()
    }

    /// Duty frames per set.
    pub fn duty_frames(&self) -> usize {
        self.duties.len()
    }

    /// The least time a duty set of this profile can take on the wire, s: its frames
    /// without a dynamic stuff bit, with the data-phase bitrate wherever FD allows it. No
    /// duty set of this profile, whatever its values, arrives sooner after it is sent.
    pub fn duty_wire_min(&self) -> f64 {
        let rates = self.profile.bitrates();
        self.duties
            .iter()
            .map(|b| best_case_time(self.cat.message_at(b.msg), rates))
            .sum()
    }

    fn encode_set(
        &self,
        bound: &[Bound],
        counter: u8,
        out: &mut Vec<CanFrame>,
        value: &dyn Fn(Field) -> f64,
    ) -> Result<(), CodecError> {
        for b in bound {
            let m = self.cat.message_at(b.msg);
            let mut f = m.empty_frame();
            let data = f.data_mut();
            for &(si, field) in &b.fields {
                let v = value(field);
                // Clamp to the signal's range: a sensor saturates, a duty is limited.
                let s = &m.signals[si];
                s.encode(data, v.clamp(s.min, s.max), &m.name)?;
            }
            e2e::protect(m, &mut f, counter);
            out.push(f);
        }
        Ok(())
    }

    /// Encode a sensor set into the profile's sensor frames (values outside a signal's range
    /// saturate at its limit, as a real sensor does); appends to `out`.
    pub fn encode_sensors(
        &self,
        s: &SensorSet,
        counter: u8,
        out: &mut Vec<CanFrame>,
    ) -> Result<(), CodecError> {
        self.encode_set(&self.sensors, counter, out, &|f| match f {
            Field::Pos(i) => s.positions[i],
            Field::Cur(i) => s.currents[i],
            Field::EncCount => f64::from(s.encoder_count % 16384),
            Field::EncIndex => f64::from(u8::from(s.encoder_index)),
            Field::Valid => f64::from(u8::from(s.valid)),
            Field::Bridge => f64::from(s.bridge_enable),
            Field::Fault => f64::from(s.drive_fault),
            Field::Duty(_) | Field::E2e => 0.0,
        })
    }

    /// Encode a duty set (duties limited to [-1, 1]); appends to `out`.
    pub fn encode_duties(
        &self,
        d: &DutySet,
        counter: u8,
        out: &mut Vec<CanFrame>,
    ) -> Result<(), CodecError> {
        self.encode_set(&self.duties, counter, out, &|f| match f {
            Field::Duty(i) => d.duties[i],
            _ => 0.0,
        })
    }

    /// Bus load of this profile's control frames for concrete content: the exact wire time of
    /// one sensor set and one duty set (stuff bits from their bytes) times the control rate.
    pub fn control_load(&self, sensors: &SensorSet, duties: &DutySet) -> Result<f64, CodecError> {
        let mut frames = Vec::with_capacity(self.sensors.len() + self.duties.len());
        self.encode_sensors(sensors, 0, &mut frames)?;
        self.encode_duties(duties, 0, &mut frames)?;
        Ok(wire::bus_load(
            &frames,
            self.profile.rate_hz(),
            self.profile.bitrates(),
        ))
    }

    /// Worst-case bus load of this profile's control frames (every frame at its maximum
    /// stuffing, the kernel's bound) times the control rate.
    pub fn worst_case_load(&self) -> f64 {
        let rates = self.profile.bitrates();
        let per_cycle: f64 = self
            .sensors
            .iter()
            .chain(&self.duties)
            .map(|b| {
                let m = self.cat.message_at(b.msg);
                wire::worst_case_frame_bits(m.fd, m.brs(), m.id.is_extended(), m.len)
                    .duration(rates)
            })
            .sum();
        per_cycle * self.profile.rate_hz()
    }

    fn find(&self, frame: &CanFrame) -> Option<(bool, usize, &Bound)> {
        let mi = self.cat.index_of_id(frame.id())?;
        if let Some(k) = self.sensors.iter().position(|b| b.msg == mi) {
            return Some((true, k, &self.sensors[k]));
        }
        self.duties
            .iter()
            .position(|b| b.msg == mi)
            .map(|k| (false, k, &self.duties[k]))
    }

    /// True when the frame's id is one of this profile's duty frames (length and CRC not
    /// checked).
    pub fn is_duty_frame(&self, frame: &CanFrame) -> bool {
        matches!(self.find(frame), Some((false, _, _)))
    }

    /// True when the frame's id is one of this profile's sensor frames.
    pub fn is_sensor_frame(&self, frame: &CanFrame) -> bool {
        matches!(self.find(frame), Some((true, _, _)))
    }

    /// Message definition of a control frame of this profile, if it is one.
    pub fn message_of(&self, frame: &CanFrame) -> Option<&MessageDef> {
        self.find(frame).map(|(_, _, b)| self.cat.message_at(b.msg))
    }

    /// Decode a control frame of this profile into `sensors` or `duties` (only the fields it
    /// carries are written), after length and CRC checks.
    pub fn decode(
        &self,
        frame: &CanFrame,
        sensors: &mut SensorSet,
        duties: &mut DutySet,
    ) -> Result<Part, Rejection> {
        let (is_sensor, k, b) = self.find(frame).ok_or(Rejection::NotControl)?;
        let m = self.cat.message_at(b.msg);
        m.check_frame(frame).map_err(Rejection::Malformed)?;
        let counter = e2e::verify(m, frame).ok_or(Rejection::BadCrc)?;
        let d = frame.data();
        for &(si, field) in &b.fields {
            let s = &m.signals[si];
            let v = s.decode(d);
            match field {
                Field::Pos(i) => sensors.positions[i] = v,
                Field::Cur(i) => sensors.currents[i] = v,
                Field::EncCount => sensors.encoder_count = v as u16,
                Field::EncIndex => sensors.encoder_index = v != 0.0,
                Field::Valid => sensors.valid = v != 0.0,
                Field::Bridge => sensors.bridge_enable = v as u8,
                Field::Fault => sensors.drive_fault = v as u8,
                Field::Duty(i) => duties.duties[i] = v,
                Field::E2e => {}
            }
        }
        Ok(if is_sensor {
            Part::Sensors {
                k,
                of: self.sensors.len(),
                counter,
            }
        } else {
            Part::Duties {
                k,
                of: self.duties.len(),
                counter,
            }
        })
    }
}

/// The least time a frame of message `m` takes on the wire at `rates`, s: no dynamic stuff
/// bit, the data-phase bitrate wherever FD allows it.
pub fn best_case_time(m: &MessageDef, rates: Bitrates) -> f64 {
    wire::best_case_frame_bits(m.fd, m.brs(), m.id.is_extended(), m.len).duration(rates)
}

/// Encode a message by signal name (unnamed signals are 0) and protect it with `counter`.
pub fn encode_named(
    cat: &Catalog,
    message: &str,
    values: &[(&str, f64)],
    counter: u8,
) -> Result<CanFrame, CodecError> {
    let m = cat.message(message)?;
    let mut f = m.empty_frame();
    for (name, v) in values {
        let s = m.signal(name)?;
        s.encode(f.data_mut(), *v, &m.name)?;
    }
    e2e::protect(m, &mut f, counter);
    Ok(f)
}

/// Decode a protected frame by name: `None` when the id is unknown, an error for wrong
/// length or CRC; values by signal name.
pub fn decode_named<'a>(
    cat: &'a Catalog,
    frame: &CanFrame,
) -> Option<Result<(&'a MessageDef, Vec<f64>), Rejection>> {
    let m = cat.by_id(frame.id())?;
    Some((|| {
        let v = m.decode(frame).map_err(Rejection::Malformed)?;
        if m.e2e.is_some() && e2e::verify(m, frame).is_none() {
            return Err(Rejection::BadCrc);
        }
        Ok((m, v))
    })())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unknown_profile_is_named_with_the_choices() {
        let e = "fdx".parse::<Profile>().unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown bus profile 'fdx' (one of: classic, fd)"
        );
        assert_eq!("fd".parse::<Profile>(), Ok(Profile::Fd));
        assert_eq!("classic".parse::<Profile>(), Ok(Profile::Classic));
    }

    #[test]
    fn no_duty_set_is_shorter_on_the_wire_than_the_least() {
        // Many duty sets, their counters (and so CRCs) varying: the exact wire time of each
        // (real stuff bits) is never below the bound, and the bound is within the stuff bits
        // of the shortest seen (a bound of zero would pass the first test only).
        for p in [Profile::Classic, Profile::Fd] {
            let c = ProfileCodec::new(Catalog::amb(), p).unwrap();
            let least = c.duty_wire_min();
            let mut shortest = f64::INFINITY;
            let mut frames = Vec::new();
            for k in 0..4000u32 {
                let x = f64::from(k);
                let d = DutySet {
                    duties: std::array::from_fn(|i| ((x * 0.37 + i as f64) * 1.3).sin()),
                };
                frames.clear();
                c.encode_duties(&d, k as u8, &mut frames).unwrap();
                let t = crate::wire::wire_time(&frames, p.bitrates());
                assert!(t >= least, "{p:?}: {t} < {least}");
                shortest = shortest.min(t);
            }
            let bits = p.bitrates().data;
            let stuffable: f64 = frames
                .iter()
                .map(|f| f64::from(crate::wire::worst_case_bits(f.is_fd(), false, f.len())))
                .sum();
            assert!(shortest - least < 0.25 * stuffable / bits, "{p:?}");
            assert!(least > 0.0);
        }
    }

    fn sample() -> SensorSet {
        SensorSet {
            positions: [12.3e-6, -45.6e-6, 0.2e-6, -250.0e-6, 3.1e-6],
            encoder_count: 16383,
            encoder_index: true,
            valid: true,
            currents: [2.19, 1.18, 1.18, 2.2, -1.0, 0.0, 3.3, 4.4],
            bridge_enable: 0xFF,
            drive_fault: 0,
        }
    }

    #[test]
    fn sensor_and_duty_sets_roundtrip_both_profiles() {
        for p in [Profile::Classic, Profile::Fd] {
            let c = ProfileCodec::new(Catalog::amb(), p).unwrap();
            let s = sample();
            let mut frames = Vec::new();
            c.encode_sensors(&s, 42, &mut frames).unwrap();
            assert_eq!(frames.len(), if p == Profile::Classic { 4 } else { 1 });
            let mut got = SensorSet::default();
            let mut dd = DutySet::default();
            for f in &frames {
                match c.decode(f, &mut got, &mut dd).unwrap() {
                    Part::Sensors { counter, .. } => assert_eq!(counter, 42),
                    other => panic!("{other:?}"),
                }
            }
            for i in 0..PROBES {
                assert!(
                    (got.positions[i] - s.positions[i]).abs() <= 0.05e-6 + 1e-12,
                    "{p:?} probe {i}"
                );
            }
            let lsb = if p == Profile::Classic { 0.004 } else { 0.0005 };
            for i in 0..COILS {
                assert!(
                    (got.currents[i] - s.currents[i]).abs() <= lsb / 2.0 + 1e-12,
                    "{p:?} coil {i}"
                );
            }
            assert_eq!(got.encoder_count, 16383);
            assert!(got.encoder_index && got.valid);

            let d = DutySet {
                duties: [1.0, -1.0, 0.5, -0.25, 0.0, 0.123, -0.9999, 2.0],
            };
            let mut frames = Vec::new();
            c.encode_duties(&d, 7, &mut frames).unwrap();
            let mut back = DutySet::default();
            for f in &frames {
                assert!(matches!(
                    c.decode(f, &mut got, &mut back).unwrap(),
                    Part::Duties { counter: 7, .. }
                ));
            }
            let lsb = if p == Profile::Classic {
                0.0005
            } else {
                0.00005
            };
            for i in 0..7 {
                assert!((back.duties[i] - d.duties[i]).abs() <= lsb / 2.0 + 1e-12);
            }
            assert_eq!(back.duties[7], 1.0, "duty limited to 1");
        }
    }

    #[test]
    fn corrupted_and_foreign_frames_are_rejected() {
        let c = ProfileCodec::new(Catalog::amb(), Profile::Fd).unwrap();
        let mut frames = Vec::new();
        c.encode_sensors(&sample(), 1, &mut frames).unwrap();
        let mut bad = frames[0];
        bad.data_mut()[10] ^= 1;
        let (mut s, mut d) = (SensorSet::default(), DutySet::default());
        assert_eq!(c.decode(&bad, &mut s, &mut d), Err(Rejection::BadCrc));
        let classic = ProfileCodec::new(Catalog::amb(), Profile::Classic).unwrap();
        assert_eq!(
            classic.decode(&frames[0], &mut s, &mut d),
            Err(Rejection::NotControl)
        );
        let short = CanFrame::fd(frames[0].id(), &[0u8; 8], true).unwrap();
        assert!(matches!(
            c.decode(&short, &mut s, &mut d),
            Err(Rejection::Malformed(_))
        ));
    }

    #[test]
    fn bus_load_of_both_profiles() {
        // Hand sums (kernel worst-case lengths, docs/architecture.md §4):
        // classic: 6 frames × 135 bits at 1 Mbit/s per 1 ms → 81.0 %.
        let c = ProfileCodec::new(Catalog::amb(), Profile::Classic).unwrap();
        assert!(
            (c.worst_case_load() - 0.810).abs() < 1e-9,
            "{}",
            c.worst_case_load()
        );
        // fd: FD_SENS 32 B: 22+256 = 278 stuffed to 347, + CRC-21 field 33 + 9 + 3 = 392 bits;
        // SOF..BRS 17 bits stuffed to 21, + 12 after the CRC field = 33 at 1 Mbit/s, 359 at
        // 5 Mbit/s → 104.8 us. FD_DUTY 20 B: 182 → 227, + 45 = 272 bits: 33 + 239/5 → 80.8 us.
        // (104.8 + 80.8) us per 250 us → 74.24 %.
        let f = ProfileCodec::new(Catalog::amb(), Profile::Fd).unwrap();
        assert!(
            (f.worst_case_load() - 0.7424).abs() < 1e-9,
            "{}",
            f.worst_case_load()
        );
        // Concrete content stuffs less than the worst case, but never less than unstuffed.
        for codec in [&c, &f] {
            let l = codec.control_load(&sample(), &DutySet::default()).unwrap();
            println!(
                "{}: control load {:.2} % for a hovering sample, worst case {:.2} %",
                codec.profile().name(),
                100.0 * l,
                100.0 * codec.worst_case_load()
            );
            assert!(
                l <= codec.worst_case_load() && l > 0.5 * codec.worst_case_load(),
                "{l}"
            );
        }
    }

    #[test]
    fn named_encode() {
        let f = encode_named(
            Catalog::amb(),
            "HB_CTL",
            &[("State", 3.0), ("Uptime", 12.5)],
            9,
        )
        .unwrap();
        let (m, v) = decode_named(Catalog::amb(), &f).unwrap().unwrap();
        assert_eq!(m.name, "HB_CTL");
        assert_eq!(v[m.signal_index("State").unwrap()], 3.0);
        assert_eq!(v[m.signal_index("Uptime").unwrap()], 12.5);
        assert!(encode_named(Catalog::amb(), "HB_CTL", &[("Nope", 1.0)], 0).is_err());
    }
}
