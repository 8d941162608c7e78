//! Typed errors of the protocol crate. Every error names what (message, signal, line) and
//! never panics the caller.

use thiserror::Error;

/// Errors building or parsing a single frame.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FrameError {
    /// An identifier does not fit its format.
    #[error("CAN id 0x{id:X} does not fit {bits} bits")]
    IdOutOfRange {
        /// The identifier.
        id: u32,
        /// 11 or 29.
        bits: u32,
    },
    /// A payload length that the frame format cannot carry.
    #[error("payload of {len} bytes is not a valid {} length", if *fd { "CAN FD" } else { "classic CAN" })]
    BadLength {
        /// Offending length.
        len: usize,
        /// Whether an FD frame was meant.
        fd: bool,
    },
    /// A kernel-layout buffer of neither 16 nor 72 bytes.
    #[error("kernel frame buffer of {0} bytes (expected 16 or 72)")]
    BadMtu(usize),
}

/// A DBC file that cannot be used: a parse error or a definition the codec rejects.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{source_name}{}: {message}", line.map(|l| format!(":{l}")).unwrap_or_default())]
pub struct DbcLoadError {
    /// File name (or other label) of the DBC text.
    pub source_name: String,
    /// 1-based line of the offending definition, where known.
    pub line: Option<usize>,
    /// What is wrong.
    pub message: String,
}

/// A value given as text — a command-line argument, an environment variable — that does not
/// read: what it was for, what came, and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{what} '{given}': {why}")]
pub struct BadValue {
    /// What the value is for (`shard`, `objective`, `seconds`, an option or variable name).
    pub what: &'static str,
    /// The text given.
    pub given: String,
    /// What is wrong, or what was expected.
    pub why: String,
}

impl BadValue {
    /// `given` for `what` does not read, because of `why`.
    pub fn new(what: &'static str, given: &str, why: impl Into<String>) -> BadValue {
        BadValue {
            what,
            given: given.to_string(),
            why: why.into(),
        }
    }
}

/// A name that is none of the names a choice has (a profile, a metric, a fault class, a
/// search): what was being chosen, what came, and every name there is.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("unknown {what} '{got}' (one of: {})", .choices.join(", "))]
pub struct UnknownName {
    /// What the name names (`bus profile`, `metric`, …).
    pub what: &'static str,
    /// The name given.
    pub got: String,
    /// The names there are.
    pub choices: Vec<String>,
}

impl UnknownName {
    /// `got` is none of `choices` for `what`.
    pub fn new<S: Into<String>>(
        what: &'static str,
        got: &str,
        choices: impl IntoIterator<Item = S>,
    ) -> Self {
        UnknownName {
            what,
            got: got.to_string(),
            choices: choices.into_iter().map(Into::into).collect(),
        }
    }
}

/// Errors encoding or decoding messages of a catalog.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CodecError {
    /// No message of that name in the catalog.
    #[error("unknown message '{0}'")]
    UnknownMessage(String),
    /// No message with that CAN id in the catalog.
    #[error("unknown CAN id {0}")]
    UnknownId(String),
    /// No signal of that name in the message.
    #[error("message '{message}' has no signal '{signal}'")]
    UnknownSignal {
        /// Message name.
        message: String,
        /// Signal name.
        signal: String,
    },
    /// A physical value outside the signal's range.
    #[error("{message}.{signal}: value {value} outside [{min}, {max}]")]
    OutOfRange {
        /// Message name.
        message: String,
        /// Signal name.
        signal: String,
        /// Offending physical value.
        value: f64,
        /// Smallest encodable value.
        min: f64,
        /// Largest encodable value.
        max: f64,
    },
    /// A decoded code that the signal's value table (`VAL_`) does not have.
    #[error("{message}.{signal}: code {value} is not in the signal's value table")]
    UnknownCode {
        /// Message name.
        message: String,
        /// Signal name.
        signal: String,
        /// The decoded value.
        value: f64,
    },
    /// A frame whose length differs from the message definition.
    #[error("{message}: frame of {got} bytes, definition says {expected}")]
    WrongLength {
        /// Message name.
        message: String,
        /// Bytes received.
        got: usize,
        /// Bytes defined.
        expected: usize,
    },
    /// A frame whose FD flag differs from the message definition.
    #[error("{message}: frame format is {got}, definition says {expected}")]
    WrongFormat {
        /// Message name.
        message: String,
        /// Format received.
        got: &'static str,
        /// Format defined.
        expected: &'static str,
    },
    /// Wrong number of values for a message.
    #[error("{message}: {got} values given for {expected} signals")]
    ValueCount {
        /// Message name.
        message: String,
        /// Values given.
        got: usize,
        /// Signals defined.
        expected: usize,
    },
    /// A message that the typed layer needs but that lacks E2E protection or a signal.
    #[error("{message}: {what}")]
    Mapping {
        /// Message name.
        message: String,
        /// What is missing.
        what: String,
    },
    /// A frame-level error.
    #[error(transparent)]
    Frame(#[from] FrameError),
}
