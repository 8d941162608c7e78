//! amb-hil controller. The control library and the process arrive with issue 4; this crate
//! exists so the workspace layout of DESIGN §2 is in place.
