//! What every typed message of [`crate::messages`] can do: encode itself into an
//! E2E-protected frame and decode itself from one, through the compiled accessors of
//! [`Catalog::amb`]. The structs themselves are generated from `amb.dbc` (`codegen.rs`).

use crate::bench::{decode_named, Rejection};
use crate::dbc::{Catalog, MessageDef};
use crate::e2e;
use crate::error::CodecError;
use crate::frame::CanFrame;
use crate::messages::AnyMessage;

/// A signal of a message of `amb.dbc`, named by a generated constant (`TelPlant::TRUE_Y`):
/// where its value is among the message's decoded values, and its DBC name (the key of the
/// recorder's tables).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Signal {
    /// Index in the message's signals, DBC order.
    pub index: usize,
    /// The DBC's name of the signal.
    pub name: &'static str,
}

/// A message of `amb.dbc` as a struct (generated in [`crate::messages`]).
pub trait Message: Sized {
    /// Position of the message in [`Catalog::amb`]'s messages.
    const INDEX: usize;
    /// The DBC's name of the message.
    const NAME: &'static str;

    /// The fields as (signal index, physical value), the E2E signals left out.
    fn values(&self) -> impl Iterator<Item = (usize, f64)>;

    /// The struct from a decoded frame's values (every signal, DBC order); an error for a
    /// code that the signal's value table does not have.
    fn from_values(values: &[f64]) -> Result<Self, CodecError>;

    /// The message's definition in [`Catalog::amb`].
    fn def() -> &'static MessageDef {
        Catalog::amb().message_at(Self::INDEX)
    }

    /// What signal `s` of this message carries, (min, max) in its physical unit (the
    /// generated constants name the built-in catalog's signals, so no lookup can fail).
    fn range(s: Signal) -> (f64, f64) {
        let g = &Self::def().signals[s.index];
        (g.min, g.max)
    }

    /// Encode, protected with `counter`; each value saturates at its signal's range (a
    /// measured quantity on a real bus does) and NaN encodes as 0.
    fn encode(&self, counter: u8) -> CanFrame {
        let m = Self::def();
        let mut f = m.empty_frame();
        let data = f.data_mut();
        for (i, v) in self.values() {
            m.signals[i].encode_saturating(data, v);
        }
        e2e::protect(m, &mut f, counter);
        f
    }

    /// Encode, protected with `counter`; a value outside its signal's range is an error
    /// naming message and signal (commands, whose values are checked where they are made).
    fn encode_checked(&self, counter: u8) -> Result<CanFrame, CodecError> {
        let m = Self::def();
        let mut f = m.empty_frame();
        let data = f.data_mut();
        for (i, v) in self.values() {
            m.signals[i].encode(data, v, &m.name)?;
        }
        e2e::protect(m, &mut f, counter);
        Ok(f)
    }
}

/// The value-table enum of a decoded code; an error naming the signal for a code the table
/// does not have.
pub(crate) fn table<T: FromCode>(message: &str, signal: &str, v: f64) -> Result<T, CodecError> {
    T::from_value(v).ok_or_else(|| CodecError::UnknownCode {
        message: message.to_string(),
        signal: signal.to_string(),
        value: v,
    })
}

/// A value-table enum of [`crate::values`].
pub(crate) trait FromCode: Sized {
    fn from_value(v: f64) -> Option<Self>;
}

impl AnyMessage {
    /// Decode any frame of `amb.dbc`: `None` for an id the catalog does not have; a rejection
    /// for a wrong length, a bad CRC or a code outside a value table. With the frame's E2E
    /// counter, if the message is protected.
    pub fn decode(frame: &CanFrame) -> Option<Result<(AnyMessage, Option<u8>), Rejection>> {
        let cat = Catalog::amb();
        let index = cat.index_of_id(frame.id())?;
        Some(decode_named(cat, frame)?.and_then(|(m, v)| {
            let msg = AnyMessage::from_values(index, &v).map_err(Rejection::Malformed)?;
            Ok((msg, e2e::verify(m, frame)))
        }))
    }
}

/// Decode a frame as message `M`: `None` for a frame of another id.
pub fn decode_as<M: Message>(frame: &CanFrame) -> Option<Result<(M, Option<u8>), Rejection>> {
    let cat = Catalog::amb();
    if cat.index_of_id(frame.id())? != M::INDEX {
        return None;
    }
    Some(decode_named(cat, frame)?.and_then(|(m, v)| {
        let msg = M::from_values(&v).map_err(Rejection::Malformed)?;
        Ok((msg, e2e::verify(m, frame)))
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::encode_named;
    use crate::messages::{HbCtl, HostMode, TelPlant};
    use crate::values::{CtlCause, CtlState, HostCommand};

    /// A typed frame is the frame the by-name codec makes of the same values, and decodes
    /// back through both.
    #[test]
    fn typed_frames_are_the_by_name_frames() {
        let cat = Catalog::amb();
        let hb = HbCtl {
            state: CtlState::Tracking,
            cause: CtlCause::HostCommand,
            uptime: 12.345,
        };
        let by_name = encode_named(
            cat,
            "HB_CTL",
            &[("State", 4.0), ("Cause", 1.0), ("Uptime", 12.345)],
            9,
        )
        .unwrap();
        assert_eq!(hb.encode(9), by_name);
        assert_eq!(hb.encode_checked(9).unwrap(), by_name);
        assert_eq!(decode_as::<HbCtl>(&by_name), Some(Ok((hb, Some(9)))));
        assert_eq!(
            AnyMessage::decode(&by_name),
            Some(Ok((AnyMessage::HbCtl(hb), Some(9))))
        );
        assert_eq!(decode_as::<HostMode>(&by_name), None, "another id");
        // A signal constant is the DBC's name and position.
        let m = cat.message("TEL_PLANT").unwrap();
        assert_eq!(
            m.signals[TelPlant::TRUE_Y.index].name,
            TelPlant::TRUE_Y.name
        );
        assert_eq!(TelPlant::TRUE_Y.name, "TrueY");
        assert_eq!(TelPlant::NAME, "TEL_PLANT");
    }

    #[test]
    fn saturating_and_checked_encoding_and_unknown_codes() {
        let mode = HostMode {
            command: HostCommand::TrackOn,
            lag_compensation: true,
            start_angle: 1e9,
            ramp_time: f64::NAN,
        };
        // Saturated at the DBC maximum, NaN as 0 ...
        let (back, _) = decode_as::<HostMode>(&mode.encode(0)).unwrap().unwrap();
        let max = HostMode::def().signals[HostMode::START_ANGLE.index].max;
        assert_eq!(back.start_angle, max);
        assert_eq!(back.ramp_time, 0.0);
        assert!(back.lag_compensation);
        // ... or refused, naming message and signal.
        let err = mode.encode_checked(0).unwrap_err().to_string();
        assert!(err.contains("HOST_MODE.StartAngle"), "{err}");
        // A command code outside HOST_MODE.Command's table (a foreign node's frame, E2E
        // valid) is refused at decode.
        let m = HostMode::def();
        let mut f = m.empty_frame();
        m.signals[HostMode::COMMAND.index].encode_raw(f.data_mut(), 200);
        e2e::protect(m, &mut f, 0);
        match decode_as::<HostMode>(&f) {
            Some(Err(Rejection::Malformed(CodecError::UnknownCode { signal, value, .. }))) => {
                assert_eq!((signal.as_str(), value), ("Command", 200.0));
            }
            other => panic!("{other:?}"),
        }
    }
}
