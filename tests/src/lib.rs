//! End-to-end tests of amb-hil across crates and tools (see `tests/`): the bench catalog
//! against cantools today; plant, controller and runner across processes as they arrive.
