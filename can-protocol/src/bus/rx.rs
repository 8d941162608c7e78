//! The receive side both local transports share ([`Rx`]) and the packet they carry: a 24-byte
//! header — magic, sender id, sequence number, send time — then the kernel frame bytes.

use std::collections::VecDeque;

use super::local::{HEADER, MAGIC};
use super::{now_ns, BusEvent, BusItem, BusOptions, BusStats, Received};
use crate::frame::{CanFrame, KernelFrame, CANFD_MTU};

/// How far ahead of this node's clock a peer's send time may be and still be followed, ns.
const FUTURE: u64 = 1_000_000_000;

/// Senders whose sequence numbers a node follows at once (a bus has a handful).
const MAX_SENDERS: usize = 256;

/// The receive side both local transports share: filters, the packets of one poll merged by
/// send time, sequence-gap detection per sender, and the counters.
pub(crate) struct Rx {
    pub(crate) opts: BusOptions,
    pub(crate) pending: VecDeque<BusItem>,
    /// Packets of one poll, merged by their send time before they join `pending`.
    batch: Vec<(u64, BusItem)>,
    /// The next sequence number expected from each sender (a bus has a handful of senders,
    /// and this is looked at for every packet: a scan beats hashing).
    rx_seq: Vec<(u32, u64)>,
    /// The latest send time read from any peer, ns (see [`Rx::send_time`]).
    latest_seen: u64,
    /// The send time of our last frame, ns.
    last_sent: u64,
    pub(crate) stats: BusStats,
}

impl Rx {
    pub(crate) fn new(opts: BusOptions) -> Rx {
        Rx {
            opts,
            pending: VecDeque::new(),
            batch: Vec::new(),
            rx_seq: Vec::new(),
            latest_seen: 0,
            last_sent: 0,
            stats: BusStats::default(),
        }
    }

    /// The send time of a frame sent now, ns: the clock, but never at or before a frame this
    /// node has read (a Lamport clock on top of the wall clock). Two processes on two cores
    /// read clocks that may disagree by a few µs, which is the whole hand-off between plant
    /// and controller: the duty set answering a sensor set was once stamped before the plant
    /// telemetry sent ahead of that sensor set, so a reader merging senders by send time put
    /// the answer before what it answered. A frame sent after one was read is now always
    /// stamped after it.
    /// A sender's own times also only grow, so that its ring is in the order of its times.
    /// A peer's stamp more than [`FUTURE`] ahead of our clock (a stepped clock, a foreign node)
    /// is not followed, or every node would stamp after it until the clocks caught up.
    pub(crate) fn send_time(&mut self) -> u64 {
        let now = now_ns();
        let seen = if self.latest_seen > now.saturating_add(FUTURE) {
            0
        } else {
            self.latest_seen
        };
        let t = now
            .max(seen.saturating_add(1))
            .max(self.last_sent.saturating_add(1));
        self.last_sent = t;
        t
    }

    /// Expect `seq` next from `sender`: a later first packet shows the frames before it as
    /// missed (without this, the first packet of a sender only sets where counting starts).
    pub(crate) fn expect(&mut self, sender: u32, seq: u64) {
        self.next_seq(sender, seq);
    }

    /// Set the sequence number expected next from `sender`; returns the one expected before
    /// (`None` for a sender not seen yet). At most [`MAX_SENDERS`] are kept, the first seen
    /// forgotten first: packets claiming ever new sender ids cost neither memory nor a longer
    /// scan, and a forgotten sender's next packet only sets where counting starts again.
    fn next_seq(&mut self, sender: u32, next: u64) -> Option<u64> {
        match self.rx_seq.iter_mut().find(|(s, _)| *s == sender) {
            Some((_, n)) => Some(std::mem::replace(n, next)),
            None => {
                if self.rx_seq.len() >= MAX_SENDERS {
                    self.rx_seq.remove(0);
                }
                self.rx_seq.push((sender, next));
                None
            }
        }
    }

    pub(crate) fn passes(&self, frame: &CanFrame) -> bool {
        self.opts.filters.is_empty() || self.opts.filters.iter().any(|f| f.matches(frame))
    }

    /// Queue our own frame (with `receive_own`).
    pub(crate) fn own(&mut self, frame: &CanFrame, ts: u64) {
        if self.opts.receive_own && self.passes(frame) {
            self.pending.push_back(BusItem::Frame(Received {
                frame: *frame,
                timestamp_ns: ts,
                own: true,
            }));
        }
    }

    /// Move the packets of this poll to `pending`, merged by send time. Stable: a sender's
    /// own packets keep their order (a gap event before its frame).
    pub(crate) fn flush(&mut self) {
        self.flush_until(u64::MAX);
    }

    /// Move the packets of the polls so far sent at or before `limit` (ns) to `pending`,
    /// merged by send time; the later ones wait for the next poll.
    pub(crate) fn flush_until(&mut self, limit: u64) {
        self.batch.sort_by_key(|(ts, _)| *ts);
        let n = self.batch.partition_point(|(ts, _)| *ts <= limit);
        self.pending
            .extend(self.batch.drain(..n).map(|(_, item)| item));
    }

    /// Whether packets wait in the batch for a later poll.
    pub(crate) fn held(&self) -> bool {
        !self.batch.is_empty()
    }

    /// Parse one packet (24-byte header + kernel frame bytes) into the batch, a gap event
    /// before its frame.
    /// Returns the packet's send time (`None` for a packet that is not one).
    pub(crate) fn take(&mut self, d: &[u8]) -> Option<u64> {
        let n = d.len();
        if n < HEADER || &d[0..4] != MAGIC {
            self.stats.rx_malformed += 1;
            return None;
        }
        let word = |r: std::ops::Range<usize>| {
            d[r].iter()
                .rev()
                .fold(0u64, |a, &b| (a << 8) | u64::from(b))
        };
        let sender = word(4..8) as u32;
        let seq = word(8..16);
        let ts = word(16..24);
        self.latest_seen = self.latest_seen.max(ts);
        let frame = match CanFrame::from_kernel_bytes(&d[HEADER..]) {
            Ok(KernelFrame::Data(f)) => f,
            Ok(KernelFrame::Error { class, data }) => {
                self.batch.push((
                    ts,
                    BusItem::Event(BusEvent::ErrorFrame {
                        class,
                        data,
                        timestamp_ns: ts,
                    }),
                ));
                return Some(ts);
            }
            Err(_) => {
                self.stats.rx_malformed += 1;
                return None;
            }
        };
        if let Some(next) = self.next_seq(sender, seq.wrapping_add(1)) {
            if seq > next {
                let missed = seq - next;
                self.stats.rx_missed += missed;
                self.batch.push((
                    ts,
                    BusItem::Event(BusEvent::Missed {
                        sender,
                        frames: missed,
                    }),
                ));
            }
        }
        if self.passes(&frame) {
            self.stats.rx_frames += 1;
            self.batch.push((
                ts,
                BusItem::Frame(Received {
                    frame,
                    timestamp_ns: ts,
                    own: false,
                }),
            ));
        }
        Some(ts)
    }
}

/// Write sequence number `seq`, send time `ts` and `frame` (kernel bytes) into `packet`,
/// whose magic and sender id are already there (the layout above [`HEADER`]); returns the
/// packet's length.
pub(crate) fn fill_packet(packet: &mut [u8], seq: u64, ts: u64, frame: &CanFrame) -> usize {
    packet[8..16].copy_from_slice(&seq.to_le_bytes());
    packet[16..24].copy_from_slice(&ts.to_le_bytes());
    let mut kbuf = [0u8; CANFD_MTU];
    let n = frame.to_kernel_bytes(&mut kbuf);
    packet[HEADER..HEADER + n].copy_from_slice(&kbuf[..n]);
    HEADER + n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::CanId;

    /// A packet as a ring or socket carries it: header, then the kernel frame.
    fn packet(sender: u32, seq: u64) -> Vec<u8> {
        let mut p = vec![0u8; HEADER + CANFD_MTU];
        p[0..4].copy_from_slice(MAGIC);
        p[4..8].copy_from_slice(&sender.to_le_bytes());
        let f = CanFrame::classic(CanId::Standard(0x123), &[1, 2]).unwrap();
        let n = fill_packet(&mut p, seq, 1_000 + seq, &f);
        p.truncate(n);
        p
    }

    #[test]
    fn gaps_are_counted_per_sender_and_the_sender_table_stays_bounded() {
        let mut rx = Rx::new(BusOptions::default());
        for seq in [0, 1, 4] {
            rx.take(&packet(7, seq));
        }
        assert_eq!(rx.stats.rx_missed, 2, "2 and 3 missed");
        // 300 more senders: 256 are followed, sender 7 (the first seen) is forgotten.
        for s in 100..400 {
            rx.take(&packet(s, 0));
        }
        assert_eq!(rx.rx_seq.len(), MAX_SENDERS);
        // A forgotten sender's next packet restarts its count; a followed one still counts.
        rx.take(&packet(7, 10));
        assert_eq!(rx.stats.rx_missed, 2);
        rx.take(&packet(399, 3));
        assert_eq!(rx.stats.rx_missed, 4, "1 and 2 of sender 399 missed");
    }
}
