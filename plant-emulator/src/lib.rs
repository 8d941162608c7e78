//! amb-hil plant emulator. The physics and the process arrive with issue 3; this crate
//! exists so the workspace layout of DESIGN §2 is in place.
