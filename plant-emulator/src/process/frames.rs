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

/// The frame layout the plant speaks: the bench's own (`amb.dbc`, by profile) or a foreign
/// drive's (a DBC and a signal mapping, `--layout`): the controller then talks to the plant as
/// to that drive, with no gateway between them.
pub(super) enum Layout {
    /// `amb.dbc`'s control frames of the profile.
    Amb(can_protocol::ProfileCodec),
    /// A foreign drive's frames, with the bitrates of the profile.
    Mapped(
        Box<can_protocol::mapping::MappedCodec>,
        can_protocol::wire::Bitrates,
    ),
}

/// A duty frame the layout took: its index in the set and its E2E counter (`None`:
/// unprotected, as many drives' frames are).
pub(super) type DutyPart = (usize, Option<u8>);

impl Layout {
    /// The sensor set's frames (and the drive's DC link, V, where the layout carries it).
    pub(super) fn encode_sensors(
        &self,
        s: &can_protocol::SensorSet,
        dc_link: f64,
        counter: u8,
        out: &mut Vec<can_protocol::CanFrame>,
    ) -> Result<(), can_protocol::CodecError> {
        match self {
            Layout::Amb(c) => c.encode_sensors(s, counter, out),
            Layout::Mapped(m, _) => {
                m.encode_sensors(s, dc_link, counter, out);
                Ok(())
            }
        }
    }

    /// Whether a frame is one of the layout's duty frames (its id).
    pub(super) fn is_duty_frame(&self, f: &can_protocol::CanFrame) -> bool {
        match self {
            Layout::Amb(c) => c.is_duty_frame(f),
            Layout::Mapped(m, _) => m.duty_index(f).is_some(),
        }
    }

    /// Decode a duty frame into `duties` after its checks.
    pub(super) fn decode_duties(
        &self,
        f: &can_protocol::CanFrame,
        scratch: &mut can_protocol::SensorSet,
        duties: &mut DutySet,
    ) -> Result<Option<DutyPart>, can_protocol::bench::Rejection> {
        match self {
            Layout::Amb(c) => match c.decode(f, scratch, duties)? {
                can_protocol::bench::Part::Duties { k, counter, .. } => {
                    Ok(Some((k, Some(counter))))
                }
                can_protocol::bench::Part::Sensors { .. } => Ok(None),
            },
            Layout::Mapped(m, _) => m.decode_duties(f, duties).map(Some),
        }
    }

    /// Frames per duty set.
    pub(super) fn duty_frames(&self) -> usize {
        match self {
            Layout::Amb(c) => c.duty_frames(),
            Layout::Mapped(m, _) => m.duty_frames(),
        }
    }

    /// The least wire time of a duty set, s.
    pub(super) fn duty_wire_min(&self) -> f64 {
        match self {
            Layout::Amb(c) => c.duty_wire_min(),
            Layout::Mapped(m, rates) => m.duty_wire_min(*rates),
        }
    }
}
