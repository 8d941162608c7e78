//! # can-protocol
//!
//! The bench bus of amb-hil: the frame catalog (`amb.dbc`, parsed with `can-dbc` and compiled
//! into fast signal accessors), typed sensor and duty sets for both bus profiles, E2E
//! protection (counter + CRC-8/SAE-J1850), the wire-time model, bus transports (`local:` and
//! `socketcan:`), and candump logs. It depends on nothing else of amb-hil.

pub mod bench;
pub mod bus;
pub mod candump;
pub mod codegen;
pub mod dbc;
pub mod e2e;
pub mod error;
pub mod frame;
pub mod hash;
pub mod mapping;
pub mod messages;
pub mod rt;
pub mod shell;
pub mod typed;
pub mod values;
pub mod wire;

pub use bench::{DutySet, Profile, ProfileCodec, SensorSet};
pub use bus::{Bus, BusEvent, BusItem, BusOptions, BusSpec, Filter, Received};
pub use dbc::{Catalog, MessageDef, SignalDef};
pub use error::{CodecError, DbcLoadError, FrameError};
pub use frame::{CanFrame, CanId};
pub use messages::AnyMessage;
pub use typed::{decode_as, Message, Signal};
