//! The scenario runner of amb-hil (`hil`): scenario files ([`scenario`]), the metrics of
//! docs/architecture.md §7 ([`metrics`]), the Rerun recording ([`record`]), and a run with
//! the plant and controller processes on any bus ([`run`]).

pub mod campaign;
pub mod conformance;
pub mod doctor;
pub mod dut;
pub mod evaluate;
pub mod grid;
pub mod merge;
pub mod metrics;
pub mod plot;
pub mod record;
pub mod report;
pub mod run;
pub mod scenario;
pub mod shard;
pub mod speed;
pub mod study;
