//! A signal mapping: which message and signal of *any* DBC carries each quantity of a
//! sensor set and a duty set, with a scale to SI. This is how the controller talks to real
//! drives with their own frame layout: a TOML mapping plus their DBC, no code.
//!
//! SI value = DBC physical value × `scale` + `offset` (sensors); DBC physical value =
//! (SI value − `offset`) / `scale` (duties). Messages that carry `E2E_CRC`/`E2E_Counter`
//! (and `E2EDataId`) are checked and protected; others are taken as they come.

use crate::bench::{DutySet, SensorSet, COILS, PROBES};
use crate::dbc::Catalog;
use crate::e2e::{self, E2eReceiver, E2eStatus};
use crate::frame::CanFrame;
use serde::Deserialize;
use std::collections::BTreeMap;

/// One mapped signal.
#[derive(Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SignalRef {
    /// Message name in the DBC.
    pub message: String,
    /// Signal name in that message.
    pub signal: String,
    /// SI per DBC physical unit.
    #[serde(default = "one")]
    pub scale: f64,
    /// SI offset.
    #[serde(default)]
    pub offset: f64,
}

fn one() -> f64 {
    1.0
}

/// The `[mapping]` table.
#[derive(Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MappingFile {
    /// Message whose arrival completes a sensor set (default: the last sensor message).
    pub trigger: Option<String>,
    /// Sensor quantities: front_y, front_z, rear_y, rear_z, axial, encoder_count,
    /// encoder_index, valid, current1..current8, bridge_enable, drive_fault, dc_link.
    pub sensors: BTreeMap<String, SignalRef>,
    /// Duty quantities duty1..duty8.
    pub duties: BTreeMap<String, SignalRef>,
}

/// What a quantity is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Quantity {
    Pos(usize),
    EncCount,
    EncIndex,
    Valid,
    Cur(usize),
    Bridge,
    Fault,
    DcLink,
}

fn quantity(name: &str) -> Option<Quantity> {
    const POS: [&str; PROBES] = ["front_y", "front_z", "rear_y", "rear_z", "axial"];
    if let Some(k) = POS.iter().position(|p| *p == name) {
        return Some(Quantity::Pos(k));
    }
    Some(match name {
        "encoder_count" => Quantity::EncCount,
        "encoder_index" => Quantity::EncIndex,
        "valid" => Quantity::Valid,
        "bridge_enable" => Quantity::Bridge,
        "drive_fault" => Quantity::Fault,
        "dc_link" => Quantity::DcLink,
        _ => {
            let k: usize = name.strip_prefix("current")?.parse().ok()?;
            if !(1..=COILS).contains(&k) {
                return None;
            }
            Quantity::Cur(k - 1)
        }
    })
}

/// Mapping errors.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MappingError {
    /// Bad entry.
    #[error("mapping: {0}")]
    Invalid(String),
}

#[derive(Clone, Debug)]
struct Bound {
    signal: usize,
    scale: f64,
    offset: f64,
}

#[derive(Clone, Debug)]
struct SensorMsg {
    msg: usize,
    fields: Vec<(Quantity, Bound)>,
    /// Part of the periodic set (not only status).
    in_set: bool,
    rx: E2eReceiver,
}

#[derive(Clone, Debug)]
struct DutyMsg {
    msg: usize,
    fields: Vec<(usize, Bound)>,
}

/// Receive-side outcome of one frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Received {
    /// Not a mapped sensor message.
    Ignored,
    /// Part of a set, stored.
    Stored,
    /// The trigger arrived and every message of the set was fresh: a complete set.
    Complete,
    /// The trigger arrived but some message of the set was missing or bad.
    Incomplete,
    /// Rejected: wrong length.
    Malformed,
    /// Rejected: CRC mismatch.
    BadCrc,
    /// Rejected: repeated E2E counter (stale).
    Repeated,
}

/// A compiled mapping over a catalog.
#[derive(Clone, Debug)]
pub struct MappedCodec {
    cat: Catalog,
    sensors: Vec<SensorMsg>,
    duties: Vec<DutyMsg>,
    trigger: usize,
    fresh: Vec<bool>,
    set: SensorSet,
    dc_link: Option<f64>,
    last_counter: Option<u8>,
    /// Frames lost according to E2E counters.
    pub lost: u64,
    /// The last period (trigger counter) whose set was taken or counted as missed.
    accounted: Option<u8>,
    /// Periods that ended without a complete, valid set, not yet taken by
    /// [`MappedCodec::take_missed_periods`].
    missed: u32,
}

/// Counter distances at or above this are taken as a step back (a late or foreign frame),
/// not as periods that passed: half the 8-bit counter's range.
const COUNTER_AHEAD: u8 = 128;

/// A mapped signal bound to the DBC: its message's index and the signal with its scale and
/// offset; `what` names the mapping key in errors.
fn bind(cat: &Catalog, r: &SignalRef, what: &str) -> Result<(usize, Bound), MappingError> {
    let mi = cat.message_index(&r.message).map_err(|_| {
        MappingError::Invalid(format!("{what}: no message '{}' in the DBC", r.message))
    })?;
    let msg = cat.message_at(mi);
    let si = msg.signal_index(&r.signal).map_err(|_| {
        MappingError::Invalid(format!(
            "{what}: message '{}' has no signal '{}'",
            r.message, r.signal
        ))
    })?;
    if !(r.scale.is_finite() && r.scale != 0.0 && r.offset.is_finite()) {
        return Err(MappingError::Invalid(format!(
            "{what}: scale must be non-zero and finite"
        )));
    }
    Ok((
        mi,
        Bound {
            signal: si,
            scale: r.scale,
            offset: r.offset,
        },
    ))
}

/// The duty messages of the mapping: each of duty1..duty8 mapped once, grouped by message.
fn bind_duties(
    cat: &Catalog,
    map: &std::collections::BTreeMap<String, SignalRef>,
) -> Result<Vec<DutyMsg>, MappingError> {
    let mut duties: Vec<DutyMsg> = Vec::new();
    for (name, r) in map {
        let k: usize = name
            .strip_prefix("duty")
            .and_then(|n| n.parse().ok())
            .filter(|k| (1..=COILS).contains(k))
            .ok_or_else(|| {
                MappingError::Invalid(format!("unknown duty quantity '{name}' (duty1..duty8)"))
            })?;
        let (mi, b) = bind(cat, r, &format!("duties.{name}"))?;
        match duties.iter_mut().find(|d| d.msg == mi) {
            Some(d) => d.fields.push((k - 1, b)),
            None => duties.push(DutyMsg {
                msg: mi,
                fields: vec![(k - 1, b)],
            }),
        }
    }
    if duties.iter().map(|d| d.fields.len()).sum::<usize>() != COILS {
        return Err(MappingError::Invalid(
            "duties: all of duty1..duty8 must be mapped once".into(),
        ));
    }
    Ok(duties)
}

impl MappedCodec {
    /// Compile a mapping against a catalog; every name must exist.
    pub fn new(cat: &Catalog, m: &MappingFile) -> Result<MappedCodec, MappingError> {
        let mut sensors: Vec<SensorMsg> = Vec::new();
        let mut seen = Vec::new();
        for (name, r) in &m.sensors {
            let q = quantity(name).ok_or_else(|| {
                MappingError::Invalid(format!(
                    "unknown sensor quantity '{name}' (front_y, front_z, rear_y, rear_z, axial, \
                     encoder_count, encoder_index, valid, current1..current8, bridge_enable, \
                     drive_fault, dc_link)"
                ))
            })?;
            let (mi, b) = bind(cat, r, &format!("sensors.{name}"))?;
            let in_set = !matches!(q, Quantity::Bridge | Quantity::Fault | Quantity::DcLink);
            match sensors.iter_mut().find(|s| s.msg == mi) {
                Some(s) => {
                    s.fields.push((q, b));
                    s.in_set |= in_set;
                }
                None => sensors.push(SensorMsg {
                    msg: mi,
                    fields: vec![(q, b)],
                    in_set,
                    rx: E2eReceiver::new(1e9),
                }),
            }
            seen.push(q);
        }
        for k in 0..PROBES {
            if !seen.contains(&Quantity::Pos(k)) {
                return Err(MappingError::Invalid(format!(
                    "sensors: probe {k} is not mapped"
                )));
            }
        }
        for k in 0..COILS {
            if !seen.contains(&Quantity::Cur(k)) {
                return Err(MappingError::Invalid(format!(
                    "sensors: current{} is not mapped",
                    k + 1
                )));
            }
        }
        if !seen.contains(&Quantity::EncCount) {
            return Err(MappingError::Invalid(
                "sensors: encoder_count is not mapped".into(),
            ));
        }
        // Keep the DBC's order of messages (the order a drive sends them in).
        sensors.sort_by_key(|s| s.msg);
        let trigger = match &m.trigger {
            Some(t) => {
                let mi = cat
                    .message_index(t)
                    .map_err(|_| MappingError::Invalid(format!("trigger: no message '{t}'")))?;
                sensors.iter().position(|s| s.msg == mi).ok_or_else(|| {
                    MappingError::Invalid(format!("trigger '{t}' carries no mapped sensor signal"))
                })?
            }
            None => sensors
                .iter()
                .rposition(|s| s.in_set)
                .ok_or_else(|| MappingError::Invalid("no sensor message".into()))?,
        };
        let mut duties = bind_duties(cat, &m.duties)?;
        duties.sort_by_key(|d| d.msg);
        let n = sensors.len();
        Ok(MappedCodec {
            cat: cat.clone(),
            sensors,
            duties,
            trigger,
            fresh: vec![false; n],
            set: SensorSet {
                valid: true,
                bridge_enable: 0xFF,
                ..SensorSet::default()
            },
            dc_link: None,
            last_counter: None,
            lost: 0,
            accounted: None,
            missed: 0,
        })
    }

    /// The built-in mapping of a bus profile onto `amb.dbc`.
    pub fn builtin(profile: crate::Profile) -> MappingFile {
        let text = match profile {
            crate::Profile::Fd => include_str!("../mappings/fd.toml"),
            crate::Profile::Classic => include_str!("../mappings/classic.toml"),
        };
        #[derive(Deserialize)]
        struct Wrap {
            mapping: MappingFile,
        }
        // The built-in files are checked by a unit test.
        toml::from_str::<Wrap>(text)
            .expect("built-in mapping parses")
            .mapping
    }

    /// The catalog.
    pub fn catalog(&self) -> &Catalog {
        &self.cat
    }

    /// The sensor set assembled so far (complete after [`Received::Complete`]).
    pub fn sensors(&self) -> &SensorSet {
        &self.set
    }

    /// E2E counter of the last trigger frame, if it is protected: a duty set echoes it.
    pub fn last_counter(&self) -> Option<u8> {
        self.last_counter
    }

    /// DC-link voltage, if mapped and received, V.
    pub fn dc_link(&self) -> Option<f64> {
        self.dc_link
    }

    /// Take one received frame.
    pub fn receive(&mut self, frame: &CanFrame, now: f64) -> Received {
        let Some(mi) = self.cat.index_of_id(frame.id()) else {
            return Received::Ignored;
        };
        let Some(k) = self.sensors.iter().position(|s| s.msg == mi) else {
            return Received::Ignored;
        };
        let msg = self.cat.message_at(mi);
        if msg.check_frame(frame).is_err() {
            self.fresh[k] = false;
            return self.settle(k, Received::Malformed, None);
        }
        // The frame's counter as written, good CRC or not (period accounting only).
        let counter = msg
            .e2e
            .map(|e| msg.signals[e.counter_signal].raw_bits(frame.data()) as u8);
        if msg.e2e.is_some() {
            match self.sensors[k].rx.classify(msg, frame, now) {
                E2eStatus::BadCrc => {
                    self.fresh[k] = false;
                    return self.settle(k, Received::BadCrc, counter);
                }
                E2eStatus::Repeated => {
                    self.fresh[k] = false;
                    return self.settle(k, Received::Repeated, counter);
                }
                E2eStatus::Lost(n) => self.lost += u64::from(n),
                E2eStatus::Ok => {}
            }
            if k == self.trigger {
                self.last_counter = e2e::verify(msg, frame);
            }
        }
        let d = frame.data();
        for (q, b) in &self.sensors[k].fields {
            let v = msg.signals[b.signal].decode(d) * b.scale + b.offset;
            match *q {
                Quantity::Pos(i) => self.set.positions[i] = v,
                Quantity::Cur(i) => self.set.currents[i] = v,
                Quantity::EncCount => self.set.encoder_count = v.round().rem_euclid(65536.0) as u16,
                Quantity::EncIndex => self.set.encoder_index = v != 0.0,
                Quantity::Valid => self.set.valid = v != 0.0,
                Quantity::Bridge => self.set.bridge_enable = v.clamp(0.0, 255.0) as u8,
                Quantity::Fault => self.set.drive_fault = v.clamp(0.0, 255.0) as u8,
                Quantity::DcLink => self.dc_link = Some(v),
            }
        }
        if self.sensors[k].in_set {
            self.fresh[k] = true;
        }
        self.settle(k, Received::Stored, counter)
    }

    fn settle(&mut self, k: usize, r: Received, counter: Option<u8>) -> Received {
        if k != self.trigger {
            return r;
        }
        let complete = self
            .sensors
            .iter()
            .zip(&self.fresh)
            .all(|(s, &f)| f || !s.in_set);
        self.fresh.fill(false);
        let r = match r {
            Received::Stored if complete => Received::Complete,
            Received::Stored => Received::Incomplete,
            other => other,
        };
        self.account(r, counter);
        r
    }

    /// Count the periods that ended without a complete, valid set, by the trigger frame's
    /// E2E counter (one per period: a drive sends one set per control period). A frame of
    /// period q ends every period before it; a complete set of q is q's set; an incomplete
    /// one ends q as well. A bad or repeated copy of a period whose set still arrives counts
    /// nothing: AUTOSAR E2E judges the receiver's cycle, not each frame (README,
    /// "Unusable sensor sets"). The counter of a frame whose CRC failed is believed only as the
    /// one after the next (below); a counter that seems to lie ahead by half the range or more
    /// is taken as behind and ignored. A trigger without E2E has no counter: then each
    /// incomplete set is one period.
    fn account(&mut self, r: Received, counter: Option<u8>) {
        let Some(q) = counter else {
            if r == Received::Incomplete {
                self.missed += 1;
            }
            return;
        };
        let Some(a) = self.accounted else {
            // The first frame seen: nothing before it is known.
            match r {
                Received::Complete => self.accounted = Some(q),
                Received::Incomplete => {
                    self.missed += 1;
                    self.accounted = Some(q);
                }
                _ => self.accounted = Some(q.wrapping_sub(1)),
            }
            return;
        };
        let d = q.wrapping_sub(a);
        if d == 0 || d >= COUNTER_AHEAD {
            return;
        }
        match r {
            // Periods a+1 ..= q-1 had no set; q's is this one.
            Received::Complete => {
                self.missed += u32::from(d - 1);
                self.accounted = Some(q);
            }
            // Periods a+1 ..= q had no set.
            Received::Incomplete => {
                self.missed += u32::from(d);
                self.accounted = Some(q);
            }
            // A frame that failed its CRC may carry any counter: it is believed only when it
            // is the one after the next (period a+1 is then over without a set, q's may still
            // come), which a stream of corrupted sets gives period after period and a
            // corrupted counter byte only 1 time in 256.
            Received::BadCrc if d == 2 => {
                self.missed += 1;
                self.accounted = Some(q.wrapping_sub(1));
            }
            _ => {}
        }
    }

    /// The periods that ended without a complete, valid set since the last call (the
    /// controller predicts through each of them once).
    pub fn take_missed_periods(&mut self) -> u32 {
        std::mem::take(&mut self.missed)
    }

    /// Encode a duty set (values saturate at the signals' ranges) with E2E `counter` where
    /// the message is protected; appends to `out`.
    pub fn encode_duties(&self, d: &DutySet, counter: u8, out: &mut Vec<CanFrame>) {
        for dm in &self.duties {
            let msg = self.cat.message_at(dm.msg);
            let mut f = msg.empty_frame();
            let data = f.data_mut();
            for (c, b) in &dm.fields {
                let v = (d.duties[*c] - b.offset) / b.scale;
                msg.signals[b.signal].encode_saturating(data, v);
            }
            if msg.e2e.is_some() {
                e2e::protect(msg, &mut f, counter);
            }
            out.push(f);
        }
    }
}

/// The drive's side of a mapping: what a plant emulator speaking a foreign layout sends (the
/// sensor set) and takes (the duty set) — the mirror image of the controller's side above.
impl MappedCodec {
    /// Encode a sensor set and the drive's DC-link voltage (V) into the mapped sensor
    /// messages, in the DBC's order with the trigger last (values saturate at the signals'
    /// ranges, as a sensor does); E2E `counter` where a message is protected.
    pub fn encode_sensors(
        &self,
        s: &SensorSet,
        dc_link: f64,
        counter: u8,
        out: &mut Vec<CanFrame>,
    ) {
        let order = (0..self.sensors.len())
            .filter(|&k| k != self.trigger)
            .chain(std::iter::once(self.trigger));
        for k in order {
            let sm = &self.sensors[k];
            let msg = self.cat.message_at(sm.msg);
            let mut f = msg.empty_frame();
            let data = f.data_mut();
            for (q, b) in &sm.fields {
                let si = match *q {
                    Quantity::Pos(i) => s.positions[i],
                    Quantity::Cur(i) => s.currents[i],
                    Quantity::EncCount => f64::from(s.encoder_count),
                    Quantity::EncIndex => f64::from(u8::from(s.encoder_index)),
                    Quantity::Valid => f64::from(u8::from(s.valid)),
                    Quantity::Bridge => f64::from(s.bridge_enable),
                    Quantity::Fault => f64::from(s.drive_fault),
                    Quantity::DcLink => dc_link,
                };
                msg.signals[b.signal].encode_saturating(data, (si - b.offset) / b.scale);
            }
            if msg.e2e.is_some() {
                e2e::protect(msg, &mut f, counter);
            }
            out.push(f);
        }
    }

    /// Duty messages per duty set.
    pub fn duty_frames(&self) -> usize {
        self.duties.len()
    }

    /// The index of a frame's message among the duty messages, if it is one.
    pub fn duty_index(&self, frame: &CanFrame) -> Option<usize> {
        let mi = self.cat.index_of_id(frame.id())?;
        self.duties.iter().position(|d| d.msg == mi)
    }

    /// Decode a duty frame into `duties` (the duties it carries) after its length and, where
    /// protected, CRC checks: its index among the duty messages and its E2E counter (`None`
    /// when the message has no E2E protection).
    pub fn decode_duties(
        &self,
        frame: &CanFrame,
        duties: &mut DutySet,
    ) -> Result<(usize, Option<u8>), crate::bench::Rejection> {
        use crate::bench::Rejection;
        let k = self.duty_index(frame).ok_or(Rejection::NotControl)?;
        let msg = self.cat.message_at(self.duties[k].msg);
        msg.check_frame(frame).map_err(Rejection::Malformed)?;
        let counter = match msg.e2e {
            Some(_) => Some(e2e::verify(msg, frame).ok_or(Rejection::BadCrc)?),
            None => None,
        };
        for (c, b) in &self.duties[k].fields {
            duties.duties[*c] = msg.signals[b.signal].decode(frame.data()) * b.scale + b.offset;
        }
        Ok((k, counter))
    }

    /// The least time a duty set takes on the wire at `rates`, s (see
    /// [`crate::ProfileCodec::duty_wire_min`]).
    pub fn duty_wire_min(&self, rates: crate::wire::Bitrates) -> f64 {
        self.duties
            .iter()
            .map(|d| crate::bench::best_case_time(self.cat.message_at(d.msg), rates))
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::ProfileCodec;
    use crate::Profile;

    #[test]
    fn builtin_mappings_agree_with_the_profile_codec() {
        // The built-in mapping and the bench's ProfileCodec read and write the same frames.
        for profile in [Profile::Fd, Profile::Classic] {
            let cat = Catalog::amb();
            let mut m = MappedCodec::new(cat, &MappedCodec::builtin(profile)).unwrap();
            let pc = ProfileCodec::new(cat, profile).unwrap();
            let s = SensorSet::hovering();
            let mut frames = Vec::new();
            pc.encode_sensors(&s, 3, &mut frames).unwrap();
            let mut last = Received::Ignored;
            for f in &frames {
                last = m.receive(f, 0.0);
            }
            assert_eq!(last, Received::Complete, "{profile:?}");
            let got = m.sensors();
            for k in 0..PROBES {
                assert!((got.positions[k] - s.positions[k]).abs() < 1e-9);
            }
            for k in 0..COILS {
                assert!((got.currents[k] - s.currents[k]).abs() < 0.003);
            }
            assert_eq!(got.encoder_count, s.encoder_count);
            let d = DutySet {
                duties: [0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7, -0.8],
            };
            let mut a = Vec::new();
            m.encode_duties(&d, 9, &mut a);
            let mut b = Vec::new();
            pc.encode_duties(&d, 9, &mut b).unwrap();
            assert_eq!(a, b);
            // Repeating the set is stale: not complete.
            let mut last = Received::Ignored;
            for f in &frames {
                last = m.receive(f, 0.0);
            }
            assert_eq!(last, Received::Repeated);
        }
    }

    /// Periods without a usable set, counted per period by the E2E counter (hand-counted):
    /// sets 0..=3 arrive; twelve corrupted copies of set 4's frames arrive before its genuine
    /// set (no period lost); set 5 is lost whole; set 6 comes only corrupted, then set 7 and
    /// set 8 arrive; a repeat of set 8 counts nothing.
    #[test]
    fn unusable_sets_are_counted_per_period_not_per_frame() {
        for profile in [Profile::Fd, Profile::Classic] {
            let cat = Catalog::amb();
            let mut m = MappedCodec::new(cat, &MappedCodec::builtin(profile)).unwrap();
            let pc = ProfileCodec::new(cat, profile).unwrap();
            let set = |c: u8| {
                let mut frames = Vec::new();
                pc.encode_sensors(&SensorSet::hovering(), c, &mut frames)
                    .unwrap();
                frames
            };
            // A flipped CRC byte (counter and data as sent); unprotected frames stay as sent.
            let corrupt = |mut f: CanFrame| {
                let msg = cat.message_at(cat.index_of_id(f.id()).unwrap());
                if let Some(e) = msg.e2e {
                    f.data_mut()[e.crc_byte] ^= 0x5A;
                }
                f
            };
            let mut feed = |frames: &[CanFrame]| -> (Received, u32) {
                let mut last = Received::Ignored;
                for f in frames {
                    last = m.receive(f, 0.0);
                }
                (last, m.take_missed_periods())
            };
            for c in 0..=3 {
                assert_eq!(
                    feed(&set(c)),
                    (Received::Complete, 0),
                    "{profile:?} set {c}"
                );
            }
            let bad4: Vec<CanFrame> = (0..12).flat_map(|_| set(4)).map(corrupt).collect();
            assert_eq!(
                feed(&bad4).1,
                0,
                "{profile:?}: copies of a period still to come"
            );
            assert_eq!(feed(&set(4)), (Received::Complete, 0), "{profile:?}");
            // Set 5 lost: set 6's corrupted trigger ends period 5.
            let bad6: Vec<CanFrame> = set(6).into_iter().map(corrupt).collect();
            assert_eq!(feed(&bad6).1, 1, "{profile:?}: period 5");
            // A corrupted frame whose counter byte is garbage far ahead (set 60's) says nothing.
            let garbage: Vec<CanFrame> = set(60).into_iter().map(corrupt).collect();
            assert_eq!(feed(&garbage).1, 0, "{profile:?}: a corrupted counter");
            // Set 7 complete: period 6 had no set.
            assert_eq!(
                feed(&set(7)),
                (Received::Complete, 1),
                "{profile:?}: period 6"
            );
            assert_eq!(feed(&set(8)), (Received::Complete, 0), "{profile:?}");
            assert_eq!(feed(&set(8)), (Received::Repeated, 0), "{profile:?}");
            // A wrap of the counter is one period too: 255 → 0.
            for c in 9..=255u8 {
                feed(&set(c));
            }
            assert_eq!(feed(&set(0)), (Received::Complete, 0), "{profile:?}: wrap");
        }
    }

    #[test]
    fn bad_mappings_are_errors() {
        let cat = Catalog::amb();
        let mut m = MappedCodec::builtin(Profile::Fd);
        m.sensors.remove("rear_z");
        assert!(MappedCodec::new(cat, &m)
            .unwrap_err()
            .to_string()
            .contains("probe 3"));
        let mut m = MappedCodec::builtin(Profile::Fd);
        m.duties.get_mut("duty3").unwrap().signal = "Nope".into();
        let e = MappedCodec::new(cat, &m).unwrap_err().to_string();
        assert!(e.contains("duties.duty3") && e.contains("Nope"), "{e}");
    }
}
