//! The assembly of the controller's duty frames into complete sets.

use can_protocol::DutySet;

/// Assembles duty sets from duty frames (all frames of a set carry the same counter).
pub(super) struct DutyAssembler {
    pub(super) set: DutySet,
    pub(super) have: Vec<bool>,
    pub(super) counter: Option<u8>,
    /// Wire time of the set's frames received so far, s.
    pub(super) wire: f64,
}

impl DutyAssembler {
    pub(super) fn new(of: usize) -> Self {
        DutyAssembler {
            set: DutySet::default(),
            have: vec![false; of],
            counter: None,
            wire: 0.0,
        }
    }

    /// Note frame `k` of a set with `counter` (its values already decoded into `set`) that
    /// took `wire` seconds on the wire; the set's total wire time when it is complete.
    pub(super) fn add(&mut self, k: usize, counter: u8, wire: f64) -> Option<f64> {
        if self.counter != Some(counter) {
            self.have.fill(false);
            self.counter = Some(counter);
            self.wire = 0.0;
        }
        self.have[k] = true;
        self.wire += wire;
        if self.have.iter().all(|&h| h) {
            self.have.fill(false);
            self.counter = None;
            Some(std::mem::take(&mut self.wire))
        } else {
            None
        }
    }
}
