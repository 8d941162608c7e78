//! What is wrong with a fault given on the command line, in a plant file or a scenario.

use super::FaultClass;

/// A fault that cannot be: its class, target, parameter or times.
#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum FaultError {
    /// No such fault class.
    #[error(transparent)]
    Class(#[from] can_protocol::error::UnknownName),
    /// A target that is neither one of the class's names nor a number.
    #[error("bad fault target '{target}' for {class}")]
    Target {
        /// The fault's class.
        class: FaultClass,
        /// The target as given.
        target: String,
    },
    /// A target number beyond the class's targets.
    #[error("target {target} out of range for {class} (0..={})", .class.max_target())]
    TargetRange {
        /// The fault's class.
        class: FaultClass,
        /// The target number.
        target: u8,
    },
    /// A parameter outside the class's range.
    #[error("parameter {param} out of range for {class} ({expected})")]
    ParamRange {
        /// The fault's class.
        class: FaultClass,
        /// The parameter as given (SI units).
        param: f64,
        /// What the class expects.
        expected: &'static str,
    },
    /// A fault in the command-line syntax that does not read.
    #[error("fault '{fault}': {why}")]
    Syntax {
        /// The fault as given.
        fault: String,
        /// What does not read.
        why: String,
    },
    /// A start before 0 or a duration not above 0, s.
    #[error("{what} must be {bound}, got {value}")]
    Time {
        /// `at_s`, `duration_s`, or the part of the fault syntax.
        what: &'static str,
        /// "≥ 0" or "> 0".
        bound: &'static str,
        /// The value given, s.
        value: f64,
    },
    /// A TOML target that is neither a string nor an integer.
    #[error("target must be a name or a number, got {0}")]
    TargetType(String),
}
