//! The controller of amb-hil — the device under test: the paper's flatness-based cascade
//! (estimation, trajectory with lag compensation, imposed error dynamics, rigid inverse,
//! allocation, inverse force law, current loop) and its supervisor, as plain functions over
//! plain data ([`cycle::Controller`]), plus the process shell ([`process`]) that runs it on
//! sensor frames from the emulator or from real drives.

pub mod config;
pub mod current;
pub mod cutting;
pub mod cycle;
pub mod estimator;
pub mod learning;
pub mod prefilter;
pub mod process;
pub mod rigid;
pub mod trajectory;

/// Re-export: the frame mapping lives in `can-protocol` (any DBC, any layout).
pub use can_protocol::mapping;
pub use config::ControllerConfig;
pub use cycle::{Cause, Command, Controller, Input, Output, State};
