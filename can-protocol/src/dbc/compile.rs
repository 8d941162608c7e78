//! Compiling a parsed DBC into the catalog's accessors: each signal's bit layout and scaling,
//! each message's E2E protection and profile, and errors that name the line they come from.

use can_dbc::{AttributeValue, ByteOrder, Dbc, MultiplexIndicator, ValueType};

use super::*;

/// The DBC being compiled: parsed, as text (for line numbers) and by name (for errors).
pub(super) struct Source<'a> {
    pub(super) dbc: &'a Dbc,
    pub(super) text: &'a str,
    pub(super) name: &'a str,
}

impl Source<'_> {
    /// An error at `line` of the source.
    fn err(&self, line: Option<usize>, message: String) -> DbcLoadError {
        DbcLoadError {
            source_name: self.name.to_string(),
            line,
            message,
        }
    }
}

/// The value of message attribute `name` of `m`, if set.
pub(super) fn message_attr(dbc: &Dbc, m: &can_dbc::Message, name: &str) -> Option<AttributeValue> {
    dbc.attribute_values_message
        .iter()
        .find(|a| a.message_id == m.id && a.name == name)
        .map(|a| a.value.clone())
}

/// Where a signal of `size` bits starting at DBC bit `start` lies in the frame: first and last
/// byte, the shift of its lowest bit in its first byte, and every bit it covers. Positions in a
/// linear numbering: little-endian bit index, or big-endian index where bit 0 is the MSB of
/// byte 0.
pub(super) fn bit_layout(
    order: BitOrder,
    start: u32,
    size: u32,
) -> (usize, usize, u32, Vec<usize>) {
    match order {
        BitOrder::LittleEndian => {
            let last = u64::from(start) + u64::from(size) - 1;
            let fb = (start / 8) as usize;
            let lb = (last / 8) as usize;
            let bits = (u64::from(start)..=last).map(|b| b as usize).collect();
            (fb, lb, start % 8, bits)
        }
        BitOrder::BigEndian => {
            let msb = u64::from((start / 8) * 8 + (7 - start % 8));
            let last = msb + u64::from(size) - 1;
            let fb = (msb / 8) as usize;
            let lb = (last / 8) as usize;
            let bits = (msb..=last)
                .map(|p| ((p / 8) * 8 + (7 - p % 8)) as usize)
                .collect();
            (fb, lb, 7 - (last % 8) as u32, bits)
        }
    }
}

/// One signal of message `m` compiled: bits within the frame and not shared (marked in
/// `used`), kind, factor and offset usable, physical range, value table and comment.
pub(super) fn compile_signal(
    src: &Source,
    m: &can_dbc::Message,
    s: &can_dbc::Signal,
    bo_line: Option<usize>,
    len: usize,
    used: &mut [bool],
) -> Result<SignalDef, DbcLoadError> {
    let sg_line = bo_line
        .and_then(|l| find_line(src.text, l, &["SG_ ", &s.name]))
        .or(bo_line);
    let serr = |what: String| src.err(sg_line, format!("{}.{}: {what}", m.name, s.name));
    if s.multiplexer_indicator != MultiplexIndicator::Plain {
        return Err(serr("multiplexed signals are not supported".into()));
    }
    let size = u32::try_from(s.size).unwrap_or(u32::MAX);
    let start = u32::try_from(s.start_bit).unwrap_or(u32::MAX);
    if size == 0 || size > 64 {
        return Err(serr(format!("size {size} bits (1..64 supported)")));
    }
    let ext = src
        .dbc
        .signal_extended_value_type_list
        .iter()
        .find(|x| x.message_id == m.id && x.signal_name == s.name)
        .map(|x| x.signal_extended_value_type);
    let kind = match ext {
        Some(can_dbc::SignalExtendedValueType::IEEEfloat32Bit) => SignalKind::Float32,
        Some(can_dbc::SignalExtendedValueType::IEEEdouble64bit) => SignalKind::Float64,
        _ => match s.value_type {
            ValueType::Signed => SignalKind::Signed,
            ValueType::Unsigned => SignalKind::Unsigned,
        },
    };
    if (kind == SignalKind::Float32 && size != 32) || (kind == SignalKind::Float64 && size != 64) {
        return Err(serr(format!("float signal of {size} bits")));
    }
    if kind == SignalKind::Signed && size < 2 {
        return Err(serr("signed signal of 1 bit".into()));
    }
    let order = match s.byte_order {
        ByteOrder::LittleEndian => BitOrder::LittleEndian,
        ByteOrder::BigEndian => BitOrder::BigEndian,
    };
    let (first_byte, last_byte, shift, bits) = bit_layout(order, start, size);
    if last_byte >= len {
        return Err(serr(format!(
            "bits {start}|{size} reach beyond the {len}-byte frame"
        )));
    }
    for b in bits {
        if used[b] {
            return Err(serr(format!("bit {b} overlaps another signal")));
        }
        used[b] = true;
    }
    if s.factor == 0.0 || !s.factor.is_finite() || !s.offset.is_finite() {
        return Err(serr(format!(
            "factor {} / offset {} unusable",
            s.factor, s.offset
        )));
    }
    // Range: what the bits can hold, narrowed by the DBC's [min|max] unless it is [0|0].
    // The largest float below the power of two `lim` that is an integer: 2^n − 1 up to 53 bits;
    // beyond, 2^n − 1 rounds up to 2^n, which the bits cannot hold (it would encode as 0, or
    // with the sign bit set).
    let below = |lim: f64| (lim - 1.0).min(lim.next_down());
    let (rmin, rmax) = match kind {
        SignalKind::Unsigned => (0.0, below(2f64.powi(size as i32))),
        SignalKind::Signed => (
            -2f64.powi(size as i32 - 1),
            below(2f64.powi(size as i32 - 1)),
        ),
        SignalKind::Float32 => (f64::from(f32::MIN), f64::from(f32::MAX)),
        SignalKind::Float64 => (f64::MIN, f64::MAX),
    };
    let (mut pmin, mut pmax) = match kind {
        SignalKind::Float32 | SignalKind::Float64 => (rmin, rmax),
        _ => {
            let a = rmin * s.factor + s.offset;
            let b = rmax * s.factor + s.offset;
            (a.min(b), a.max(b))
        }
    };
    let (dmin, dmax) = (numeric(&s.min), numeric(&s.max));
    if !(dmin == 0.0 && dmax == 0.0) {
        if dmin > dmax {
            return Err(serr(format!("minimum {dmin} above maximum {dmax}")));
        }
        pmin = pmin.max(dmin);
        pmax = pmax.min(dmax);
    }
    let values = src
        .dbc
        .value_descriptions_for_signal(m.id, &s.name)
        .map(|v| v.iter().map(|d| (d.id, d.description.clone())).collect())
        .unwrap_or_default();
    Ok(SignalDef {
        name: s.name.clone(),
        start_bit: start,
        size,
        order,
        kind,
        factor: s.factor,
        offset: s.offset,
        min: pmin,
        max: pmax,
        unit: s.unit.clone(),
        comment: src
            .dbc
            .signal_comment(m.id, &s.name)
            .unwrap_or_default()
            .to_string(),
        values,
        first_byte,
        last_byte,
        shift,
        raw_min: rmin,
        raw_max: rmax,
        word: super::word_window(order, first_byte, last_byte, shift, len),
    })
}

/// The E2E protection of message `m`: a byte-aligned 8-bit CRC signal, a counter and the
/// `E2EDataId` attribute, or neither signal.
pub(super) fn e2e_spec(
    src: &Source,
    m: &can_dbc::Message,
    signals: &[SignalDef],
    bo_line: Option<usize>,
) -> Result<Option<E2eSpec>, DbcLoadError> {
    let attr = |name: &str| message_attr(src.dbc, m, name);
    let crc = signals.iter().position(|s| s.name == E2E_CRC_SIGNAL);
    let ctr = signals.iter().position(|s| s.name == E2E_COUNTER_SIGNAL);
    Ok(match (crc, ctr) {
        (Some(c), Some(k)) => {
            let cs = &signals[c];
            if cs.size != 8 || cs.order != BitOrder::LittleEndian || !cs.start_bit.is_multiple_of(8)
            {
                return Err(src.err(
                    bo_line,
                    format!(
                        "{}: {E2E_CRC_SIGNAL} must be a byte-aligned 8-bit Intel signal",
                        m.name
                    ),
                ));
            }
            let data_id = match attr("E2EDataId") {
                Some(AttributeValue::Uint(v)) => u16::try_from(v).ok(),
                Some(AttributeValue::Int(v)) => u16::try_from(v).ok(),
                _ => None,
            }
            .ok_or_else(|| {
                src.err(
                    bo_line,
                    format!(
                        "{}: protected message without an E2EDataId attribute (0..65535)",
                        m.name
                    ),
                )
            })?;
            Some(E2eSpec {
                data_id,
                crc_signal: c,
                crc_byte: (cs.start_bit / 8) as usize,
                counter_signal: k,
            })
        }
        (None, None) => None,
        _ => {
            return Err(src.err(
                bo_line,
                format!(
                    "{}: {E2E_CRC_SIGNAL} and {E2E_COUNTER_SIGNAL} go together",
                    m.name
                ),
            ))
        }
    })
}

/// 1-based line of the first line containing all of `needles` in order, at or after `from`.
pub(super) fn find_line(text: &str, from: usize, needles: &[&str]) -> Option<usize> {
    text.lines()
        .enumerate()
        .skip(from.saturating_sub(1))
        .find_map(|(i, l)| {
            let mut rest = l;
            for n in needles {
                match rest.find(n) {
                    Some(p) => rest = &rest[p + n.len()..],
                    None => return None,
                }
            }
            Some(i + 1)
        })
}

pub(super) fn pest_line(msg: &str) -> Option<usize> {
    let p = msg.find("--> ")?;
    let rest = &msg[p + 4..];
    let end = rest.find(':')?;
    rest[..end].trim().parse().ok()
}

pub(super) fn numeric(v: &can_dbc::NumericValue) -> f64 {
    match *v {
        can_dbc::NumericValue::Uint(u) => u as f64,
        can_dbc::NumericValue::Int(i) => i as f64,
        can_dbc::NumericValue::Double(d) => d,
    }
}
