//! The frame catalog: a DBC file parsed with `can-dbc` (a parser only) and compiled into
//! per-signal accessors that encode and decode physical values directly in frame bytes.
//!
//! Supported: standard and extended ids, classic and FD messages (`VFrameFormat`), Intel
//! (little-endian) and Motorola (big-endian) signals of 1..64 bits, signed and unsigned,
//! factor/offset, IEEE float32/float64 (`SIG_VALTYPE_`), value tables, comments, and the
//! bench's own message attributes `E2EDataId` and `AmbProfile`. Not supported, and rejected
//! with an error naming the message: multiplexed signals.

use std::collections::HashMap;
use std::path::Path;
use std::sync::OnceLock;

use can_dbc::{AttributeValue, Dbc, MessageId};

use crate::error::{CodecError, DbcLoadError};
use crate::frame::{len_to_dlc, CanFrame, CanId};

/// The bench's own catalog, `can-protocol/amb.dbc`, compiled in.
pub const AMB_DBC: &str = include_str!("../amb.dbc");

/// Name of the E2E CRC signal in protected messages.
pub const E2E_CRC_SIGNAL: &str = "E2E_CRC";
/// Name of the E2E counter signal in protected messages.
pub const E2E_COUNTER_SIGNAL: &str = "E2E_Counter";

/// How a signal's raw bits are interpreted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SignalKind {
    /// Unsigned integer, then factor and offset.
    Unsigned,
    /// Two's-complement integer, then factor and offset.
    Signed,
    /// IEEE 754 single (32 bits).
    Float32,
    /// IEEE 754 double (64 bits).
    Float64,
}

/// Bit order of a signal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BitOrder {
    /// Intel, `@1`: start bit is the LSB.
    LittleEndian,
    /// Motorola, `@0`: start bit is the MSB (DBC sawtooth numbering).
    BigEndian,
}

/// A compiled signal: where it lives in the frame and how to scale it.
#[derive(Clone, Debug)]
pub struct SignalDef {
    /// Signal name.
    pub name: String,
    /// DBC start bit.
    pub start_bit: u32,
    /// Length in bits.
    pub size: u32,
    /// Bit order.
    pub order: BitOrder,
    /// Value interpretation.
    pub kind: SignalKind,
    /// Physical = raw × factor + offset.
    pub factor: f64,
    /// Physical = raw × factor + offset.
    pub offset: f64,
    /// Smallest encodable physical value (the DBC minimum, narrowed to what the bits hold).
    pub min: f64,
    /// Largest encodable physical value (the DBC maximum, narrowed to what the bits hold).
    pub max: f64,
    /// Unit string.
    pub unit: String,
    /// Signal comment (`CM_ SG_`), empty if none.
    pub comment: String,
    /// Value table (`VAL_`): raw value → label.
    pub values: Vec<(i64, String)>,
    first_byte: usize,
    last_byte: usize,
    shift: u32,
    /// The smallest raw integer the bits hold (integer kinds), for the encoder's range check.
    raw_min: f64,
    /// The largest raw integer the bits hold that a float can carry: 2^n − 1 up to 53 bits,
    /// the float just below 2^n beyond.
    raw_max: f64,
    /// An (unaligned) 8-byte window of the message that holds the whole signal, when one
    /// does: its first byte and the shift of the signal's lowest bit in the window read as one
    /// `u64` in the signal's byte order. Encoding and decoding then take one load and one
    /// store instead of a loop over the bytes.
    word: Option<(usize, u32)>,
}

/// The 8-byte window of a `len`-byte message holding a signal (see [`SignalDef`]'s `word`),
/// or `None` for a message shorter than 8 bytes or a signal spread over 9.
pub(crate) fn word_window(
    order: BitOrder,
    first_byte: usize,
    last_byte: usize,
    shift: u32,
    len: usize,
) -> Option<(usize, u32)> {
    if len < 8 || last_byte - first_byte > 7 {
        return None;
    }
    // The window starts at the signal's first byte, or ends with the message.
    let base = first_byte.min(len - 8);
    let sh = match order {
        BitOrder::LittleEndian => 8 * (first_byte - base) as u32 + shift,
        // Read big-endian, the window's last byte is its lowest.
        BitOrder::BigEndian => 8 * (base + 7 - last_byte) as u32 + shift,
    };
    Some((base, sh))
}

/// The low `size` bits (1..=64) set.
#[inline]
fn mask64(size: u32) -> u64 {
    u64::MAX >> (64 - size)
}

/// An 8-byte window read as one integer in `order`.
#[inline]
fn word_load(order: BitOrder, bytes: [u8; 8]) -> u64 {
    match order {
        BitOrder::LittleEndian => u64::from_le_bytes(bytes),
        BitOrder::BigEndian => u64::from_be_bytes(bytes),
    }
}

/// An integer as the 8 bytes of a window in `order` (the inverse of [`word_load`]).
#[inline]
fn word_store(order: BitOrder, v: u64) -> [u8; 8] {
    match order {
        BitOrder::LittleEndian => v.to_le_bytes(),
        BitOrder::BigEndian => v.to_be_bytes(),
    }
}

/// `x` rounded to the nearest integer, ties away from zero: `f64::round` exactly, but
/// without its library call (on x86-64 without SSE4.1, the baseline the workspace builds
/// for, `round` is a software routine; a frame's encoding rounds every integer signal, and
/// the lockstep period encodes about 60 of them on its critical path).
#[inline]
fn round_half_away(x: f64) -> f64 {
    // From 2^52 on every f64 is an integer (and NaN stays NaN).
    if x.is_nan() || x.abs() >= 4_503_599_627_370_496.0 {
        return x;
    }
    let t = x as i64 as f64; // towards zero, exact in this range
    let d = x - t; // exact: |d| < 1 and t is x with its fraction cut off
    if d >= 0.5 {
        t + 1.0
    } else if d <= -0.5 {
        t - 1.0
    } else {
        // Keep the sign of a negative value that rounds to zero, as `round` does.
        t.copysign(x)
    }
}

fn mask(size: u32) -> u128 {
    if size >= 128 {
        u128::MAX
    } else {
        (1u128 << size) - 1
    }
}

impl SignalDef {
    /// Raw bits of the signal in `data` (zero-extended). `data` must hold the whole message.
    #[inline]
    pub fn raw_bits(&self, data: &[u8]) -> u64 {
        if let Some((base, sh)) = self.word {
            if let Some(w) = data.get(base..base + 8) {
                let v = word_load(self.order, w.try_into().expect("8 bytes"));
                return (v >> sh) & mask64(self.size);
            }
        }
        let bytes = &data[self.first_byte..=self.last_byte];
        let acc = match self.order {
            BitOrder::LittleEndian => bytes
                .iter()
                .rev()
                .fold(0u128, |a, &b| (a << 8) | u128::from(b)),
            BitOrder::BigEndian => bytes.iter().fold(0u128, |a, &b| (a << 8) | u128::from(b)),
        };
        ((acc >> self.shift) & mask(self.size)) as u64
    }

    /// Write the low `size` bits of `raw` as the signal's bits in `data`, the other bits
    /// left as they are.
    #[inline]
    fn put_raw_bits(&self, data: &mut [u8], raw: u64) {
        if let Some((base, sh)) = self.word {
            if let Some(w) = data.get_mut(base..base + 8) {
                let m = mask64(self.size) << sh;
                let old = word_load(self.order, (&*w).try_into().expect("8 bytes"));
                w.copy_from_slice(&word_store(self.order, (old & !m) | ((raw << sh) & m)));
                return;
            }
        }
        let bytes = &mut data[self.first_byte..=self.last_byte];
        let m = mask(self.size) << self.shift;
        let v = (u128::from(raw) << self.shift) & m;
        match self.order {
            BitOrder::LittleEndian => {
                for (i, b) in bytes.iter_mut().enumerate() {
                    let s = 8 * i as u32;
                    let bm = (m >> s) as u8;
                    *b = (*b & !bm) | ((v >> s) as u8 & bm);
                }
            }
            BitOrder::BigEndian => {
                let n = bytes.len();
                for (i, b) in bytes.iter_mut().enumerate() {
                    let s = 8 * (n - 1 - i) as u32;
                    let bm = (m >> s) as u8;
                    *b = (*b & !bm) | ((v >> s) as u8 & bm);
                }
            }
        }
    }

    /// Raw integer value (sign-extended for signed signals; float bit patterns unchanged).
    #[inline]
    pub fn raw_value(&self, data: &[u8]) -> i128 {
        let bits = self.raw_bits(data);
        match self.kind {
            SignalKind::Signed => {
                let sh = 64 - self.size;
                i128::from(((bits << sh) as i64) >> sh)
            }
            _ => i128::from(bits),
        }
    }

    /// Physical value of the signal in `data`.
    #[inline]
    pub fn decode(&self, data: &[u8]) -> f64 {
        let bits = self.raw_bits(data);
        let raw = match self.kind {
            SignalKind::Unsigned => bits as f64,
            SignalKind::Signed => {
                let sh = 64 - self.size;
                (((bits << sh) as i64) >> sh) as f64
            }
            SignalKind::Float32 => f64::from(f32::from_bits(bits as u32)),
            SignalKind::Float64 => f64::from_bits(bits),
        };
        raw * self.factor + self.offset
    }

    /// Smallest change of the physical value this signal can carry (|factor|).
    pub fn resolution(&self) -> f64 {
        self.factor.abs()
    }

    /// Encode a physical value into `data`, checking it against the signal's range.
    /// `message` is only used to name the message in the error.
    #[inline]
    pub fn encode(&self, data: &mut [u8], value: f64, message: &str) -> Result<(), CodecError> {
        match self.raw_of(value) {
            Some(bits) => {
                self.put_raw_bits(data, bits);
                Ok(())
            }
            None => Err(self.out_of_range(value, message)),
        }
    }

    /// Encode `value` as a measured quantity: NaN as 0, anything else saturated at the
    /// signal's range; a value that still rounds outside the raw range leaves the bits as
    /// they are (what [`SignalDef::encode`] refuses).
    #[inline]
    pub(crate) fn encode_saturating(&self, data: &mut [u8], value: f64) {
        let v = if value.is_nan() {
            0.0
        } else {
            value.clamp(self.min, self.max)
        };
        if let Some(bits) = self.raw_of(v) {
            self.put_raw_bits(data, bits);
        }
    }

    /// The raw bits that encode `value`, or `None` for a value outside the signal's range
    /// (see [`SignalDef::encode`]).
    #[inline]
    fn raw_of(&self, value: f64) -> Option<u64> {
        let half = 0.5 * self.factor.abs();
        if !(value >= self.min - half && value <= self.max + half) {
            return None;
        }
        let scaled = (value - self.offset) / self.factor;
        Some(match self.kind {
            SignalKind::Float32 => u64::from((scaled as f32).to_bits()),
            SignalKind::Float64 => scaled.to_bits(),
            SignalKind::Unsigned => {
                let r = round_half_away(scaled);
                if !(self.raw_min..=self.raw_max).contains(&r) {
                    return None;
                }
                r as u64
            }
            SignalKind::Signed => {
                let r = round_half_away(scaled);
                if !(self.raw_min..=self.raw_max).contains(&r) {
                    return None;
                }
                (r as i64) as u64 & mask64(self.size)
            }
        })
    }

    /// The error of a value outside the range (out of line: the encoder's loop stays small).
    #[cold]
    #[inline(never)]
    fn out_of_range(&self, value: f64, message: &str) -> CodecError {
        CodecError::OutOfRange {
            message: message.to_string(),
            signal: self.name.clone(),
            value,
            min: self.min,
            max: self.max,
        }
    }

    /// Encode a raw integer (already scaled) into `data`, its bits above the signal's size
    /// dropped; used for counters and CRCs.
    pub fn encode_raw(&self, data: &mut [u8], raw: u64) {
        self.put_raw_bits(data, raw);
    }

    /// Label of a raw value from the signal's value table.
    pub fn label(&self, raw: i64) -> Option<&str> {
        self.values
            .iter()
            .find(|(v, _)| *v == raw)
            .map(|(_, s)| s.as_str())
    }
}

/// E2E protection of a message: where counter and CRC sit, and the data id.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct E2eSpec {
    /// Per-message data id included in the CRC (low byte first).
    pub data_id: u16,
    /// Index of the CRC signal.
    pub crc_signal: usize,
    /// Byte that holds the CRC.
    pub crc_byte: usize,
    /// Index of the counter signal.
    pub counter_signal: usize,
}

/// A compiled message.
#[derive(Clone, Debug)]
pub struct MessageDef {
    /// Message name.
    pub name: String,
    /// CAN identifier.
    pub id: CanId,
    /// Payload length, bytes.
    pub len: usize,
    /// CAN FD frame (`VFrameFormat` StandardCAN_FD / ExtendedCAN_FD); sent with BRS.
    pub fd: bool,
    /// Transmitting node.
    pub transmitter: Option<String>,
    /// Bus profile of a control frame (`AmbProfile`: "classic" or "fd"); None for others.
    pub profile: Option<String>,
    /// E2E protection, if the message has `E2E_CRC` and `E2E_Counter` signals.
    pub e2e: Option<E2eSpec>,
    /// Signals, in DBC order.
    pub signals: Vec<SignalDef>,
    /// Message comment.
    pub comment: String,
}

impl MessageDef {
    /// Index of a signal by name.
    pub fn signal_index(&self, name: &str) -> Result<usize, CodecError> {
        self.signals
            .iter()
            .position(|s| s.name == name)
            .ok_or_else(|| CodecError::UnknownSignal {
                message: self.name.clone(),
                signal: name.to_string(),
            })
    }

    /// A signal by name.
    pub fn signal(&self, name: &str) -> Result<&SignalDef, CodecError> {
        Ok(&self.signals[self.signal_index(name)?])
    }

    /// Whether its frames switch to the data bitrate (BRS): every FD frame of the bench's
    /// catalog does, and its wire-time bounds count on that.
    pub fn brs(&self) -> bool {
        self.fd
    }

    /// An all-zero frame of this message's id, length and format.
    pub fn empty_frame(&self) -> CanFrame {
        let zeros = [0u8; 64];
        if self.fd {
            CanFrame::fd(self.id, &zeros[..self.len], self.brs()).expect("length validated at load")
        } else {
            CanFrame::classic(self.id, &zeros[..self.len]).expect("length validated at load")
        }
    }

    /// Encode one physical value per signal (in [`MessageDef::signals`] order) into a frame.
    pub fn encode(&self, values: &[f64]) -> Result<CanFrame, CodecError> {
        if values.len() != self.signals.len() {
            return Err(CodecError::ValueCount {
                message: self.name.clone(),
                got: values.len(),
                expected: self.signals.len(),
            });
        }
        let mut frame = self.empty_frame();
        for (s, &v) in self.signals.iter().zip(values) {
            s.encode(frame.data_mut(), v, &self.name)?;
        }
        Ok(frame)
    }

    /// Check that a frame has this message's length and format.
    pub fn check_frame(&self, frame: &CanFrame) -> Result<(), CodecError> {
        let fmt = |fd: bool| if fd { "CAN FD" } else { "classic" };
        if frame.is_fd() != self.fd {
            return Err(CodecError::WrongFormat {
                message: self.name.clone(),
                got: fmt(frame.is_fd()),
                expected: fmt(self.fd),
            });
        }
        if frame.len() != self.len || frame.is_remote() {
            return Err(CodecError::WrongLength {
                message: self.name.clone(),
                got: frame.data().len(),
                expected: self.len,
            });
        }
        Ok(())
    }

    /// Decode every signal of a frame (after checking its length and format).
    pub fn decode(&self, frame: &CanFrame) -> Result<Vec<f64>, CodecError> {
        self.check_frame(frame)?;
        Ok(self
            .signals
            .iter()
            .map(|s| s.decode(frame.data()))
            .collect())
    }
}

/// A compiled DBC: messages by name and by id.
#[derive(Clone, Debug)]
pub struct Catalog {
    messages: Vec<MessageDef>,
    /// (id, index) sorted by id: looked up for every frame in every process, where a binary
    /// search over a few dozen ids is cheaper than hashing one.
    by_id: Vec<(CanId, usize)>,
    by_name: HashMap<String, usize>,
}

impl Catalog {
    /// The bench's own catalog (`amb.dbc`), compiled once.
    pub fn amb() -> &'static Catalog {
        static CAT: OnceLock<Catalog> = OnceLock::new();
        CAT.get_or_init(|| {
            Catalog::from_dbc_str(AMB_DBC, "amb.dbc").expect("amb.dbc is valid (tested)")
        })
    }

    /// Read and compile a DBC file.
    pub fn from_file(path: &Path) -> Result<Catalog, DbcLoadError> {
        let name = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| DbcLoadError {
            source_name: name.clone(),
            line: None,
            message: e.to_string(),
        })?;
        let text = String::from_utf8_lossy(&bytes);
        Catalog::from_dbc_str(&text, &name)
    }

    /// Compile DBC text; `source_name` labels errors (a file name).
    pub fn from_dbc_str(text: &str, source_name: &str) -> Result<Catalog, DbcLoadError> {
        let err = |line: Option<usize>, message: String| DbcLoadError {
            source_name: source_name.to_string(),
            line,
            message,
        };
        let dbc = Dbc::try_from(text).map_err(|e| {
            let msg = e.to_string();
            let line = pest_line(&msg).or_else(|| match &e {
                can_dbc::DbcError::InvalidFloat(s)
                | can_dbc::DbcError::InvalidInt(s)
                | can_dbc::DbcError::InvalidUint(s)
                | can_dbc::DbcError::InvalidNumericValue(s)
                | can_dbc::DbcError::UnknownMultiplexIndicator(s) => find_line(text, 1, &[s]),
                can_dbc::DbcError::MessageIdOutOfRange(id) => {
                    find_line(text, 1, &["BO_ ", &id.to_string()])
                }
                _ => None,
            });
            let first = msg.lines().next().unwrap_or("parse error").to_string();
            err(line, format!("DBC parse error: {first}"))
        })?;

        let src = Source {
            dbc: &dbc,
            text,
            name: source_name,
        };
        let mut messages = Vec::with_capacity(dbc.messages.len());
        let mut by_id = HashMap::new();
        let mut by_name = HashMap::new();
        for m in &dbc.messages {
            let raw_id = match m.id {
                MessageId::Standard(i) => u32::from(i),
                MessageId::Extended(i) => i,
            };
            let bo_line = find_line(text, 1, &["BO_ ", &format!("{raw_id} "), &m.name]);
            let id = match m.id {
                MessageId::Standard(i) => CanId::standard(i),
                MessageId::Extended(i) => CanId::extended(i),
            }
            .map_err(|e| err(bo_line, format!("message {}: {e}", m.name)))?;
            let attr = |name: &str| message_attr(&dbc, m, name);
            let fd = match attr("VFrameFormat") {
                Some(AttributeValue::Uint(v)) => v == 14 || v == 15,
                Some(AttributeValue::Int(v)) => v == 14 || v == 15,
                Some(AttributeValue::String(s)) => s.ends_with("CAN_FD"),
                _ => false,
            };
            let len = usize::try_from(m.size).unwrap_or(usize::MAX);
            let len_ok = if fd {
                len_to_dlc(len).is_some()
            } else {
                len <= 8
            };
            if !len_ok {
                return Err(err(
                    bo_line,
                    format!(
                        "message {}: length {len} is not a valid {} length",
                        m.name,
                        if fd { "CAN FD" } else { "classic CAN" }
                    ),
                ));
            }
            let profile = match attr("AmbProfile") {
                Some(AttributeValue::String(s)) if !s.is_empty() => Some(s),
                _ => None,
            };
            let mut signals = Vec::with_capacity(m.signals.len());
            let mut used = vec![false; len * 8];
            for s in &m.signals {
                signals.push(compile_signal(&src, m, s, bo_line, len, &mut used)?);
            }
            let e2e = e2e_spec(&src, m, &signals, bo_line)?;
            let idx = messages.len();
            if by_id.insert(id, idx).is_some() {
                return Err(err(
                    bo_line,
                    format!("message {}: CAN id {id} defined twice", m.name),
                ));
            }
            if by_name.insert(m.name.clone(), idx).is_some() {
                return Err(err(
                    bo_line,
                    format!("message name {} defined twice", m.name),
                ));
            }
            messages.push(MessageDef {
                name: m.name.clone(),
                id,
                len,
                fd,
                transmitter: m.transmitter.clone(),
                profile,
                e2e,
                signals,
                comment: dbc.message_comment(m.id).unwrap_or_default().to_string(),
            });
        }
        let mut by_id: Vec<(CanId, usize)> = by_id.into_iter().collect();
        by_id.sort_unstable();
        Ok(Catalog {
            messages,
            by_id,
            by_name,
        })
    }

    /// All messages, in DBC order.
    pub fn messages(&self) -> &[MessageDef] {
        &self.messages
    }

    /// A message by name.
    pub fn message(&self, name: &str) -> Result<&MessageDef, CodecError> {
        self.by_name
            .get(name)
            .map(|&i| &self.messages[i])
            .ok_or_else(|| CodecError::UnknownMessage(name.to_string()))
    }

    /// The physical range `[min, max]` of `message.signal` (what a frame can carry): the
    /// check of a value against its frame before it is ever encoded.
    pub fn signal_range(&self, message: &str, signal: &str) -> Result<(f64, f64), CodecError> {
        let g = self.message(message)?.signal(signal)?;
        Ok((g.min, g.max))
    }

    /// Index of a message by name (stable for the catalog's lifetime).
    pub fn message_index(&self, name: &str) -> Result<usize, CodecError> {
        self.by_name
            .get(name)
            .copied()
            .ok_or_else(|| CodecError::UnknownMessage(name.to_string()))
    }

    /// A message by index.
    pub fn message_at(&self, index: usize) -> &MessageDef {
        &self.messages[index]
    }

    /// A message by CAN id.
    pub fn by_id(&self, id: CanId) -> Option<&MessageDef> {
        self.index_of_id(id).map(|i| &self.messages[i])
    }

    /// Index of a message by CAN id.
    pub fn index_of_id(&self, id: CanId) -> Option<usize> {
        self.by_id
            .binary_search_by_key(&id, |&(i, _)| i)
            .ok()
            .map(|k| self.by_id[k].1)
    }

    /// Decode any frame of the catalog: the message and its physical values.
    pub fn decode(&self, frame: &CanFrame) -> Result<(&MessageDef, Vec<f64>), CodecError> {
        let m = self
            .by_id(frame.id())
            .ok_or_else(|| CodecError::UnknownId(frame.id().to_string()))?;
        Ok((m, m.decode(frame)?))
    }

    /// Control messages of a bus profile (`AmbProfile` attribute), in DBC order.
    pub fn profile_messages<'a>(
        &'a self,
        profile: &'a str,
    ) -> impl Iterator<Item = &'a MessageDef> + 'a {
        self.messages
            .iter()
            .filter(move |m| m.profile.as_deref() == Some(profile))
    }
}

mod compile;
use compile::{compile_signal, e2e_spec, find_line, message_attr, pest_line, Source};

#[cfg(test)]
mod tests;
