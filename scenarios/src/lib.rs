//! amb-hil scenario runner. Orchestration, metrics and Rerun recordings arrive with issue 5;
//! this crate exists so the workspace layout of DESIGN §2 is in place.
