//! End-to-end protection: an 8-bit counter and a CRC-8/SAE-J1850 (the CRC of the AUTOSAR E2E
//! profiles: poly 0x1D, init 0xFF, xorout 0xFF, no reflection) over the message's data id
//! (low byte, then high byte) and every payload byte except the CRC byte.
//!
//! The receiver side classifies each frame as ok, repeated, lost-before (a gap in the
//! counter), bad CRC, or reports staleness when nothing new arrived within a timeout.

use crate::dbc::MessageDef;
use crate::frame::CanFrame;

const fn crc8_table() -> [u8; 256] {
    let mut t = [0u8; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u8;
        let mut b = 0;
        while b < 8 {
            c = if c & 0x80 != 0 {
                (c << 1) ^ 0x1D
            } else {
                c << 1
            };
            b += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}

/// The tables of the CRC over eight bytes at a time: `[k][x]` is the state after byte `x`
/// followed by `k` zero bytes, from state 0 (`[0]` is the byte-at-a-time table). The CRC is
/// linear, so the state after eight bytes is the xor of `[7][state ^ b0]`, `[6][b1]`, …,
/// `[0][b7]`: eight independent look-ups instead of a chain of eight.
const fn crc8_tables() -> [[u8; 256]; 8] {
    let mut t = [crc8_table(); 8];
    let mut k = 1;
    while k < 8 {
        let mut i = 0;
        while i < 256 {
            t[k][i] = t[0][t[k - 1][i] as usize];
            i += 1;
        }
        k += 1;
    }
    t
}

static CRC8_TABLES: [[u8; 256]; 8] = crc8_tables();

/// Continue a CRC-8/SAE-J1850 computation (state before the final xor).
#[inline]
pub fn crc8_update(mut state: u8, bytes: &[u8]) -> u8 {
    let t = &CRC8_TABLES;
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        state = t[7][usize::from(state ^ c[0])]
            ^ t[6][usize::from(c[1])]
            ^ t[5][usize::from(c[2])]
            ^ t[4][usize::from(c[3])]
            ^ t[3][usize::from(c[4])]
            ^ t[2][usize::from(c[5])]
            ^ t[1][usize::from(c[6])]
            ^ t[0][usize::from(c[7])];
    }
    for &b in chunks.remainder() {
        state = t[0][usize::from(state ^ b)];
    }
    state
}

/// CRC-8/SAE-J1850 of a byte string (check value of "123456789" is 0x4B).
pub fn crc8_sae_j1850(bytes: &[u8]) -> u8 {
    crc8_update(0xFF, bytes) ^ 0xFF
}

/// The E2E CRC of a payload: over data id (low, high) and all bytes but `crc_byte`.
#[inline]
pub fn e2e_crc(data_id: u16, payload: &[u8], crc_byte: usize) -> u8 {
    let [lo, hi] = data_id.to_le_bytes();
    let mut s = crc8_update(0xFF, &[lo, hi]);
    s = crc8_update(s, &payload[..crc_byte]);
    s = crc8_update(s, &payload[crc_byte + 1..]);
    s ^ 0xFF
}

/// Write counter and CRC into a frame of a protected message. Messages without E2E
/// protection are left unchanged.
#[inline]
pub fn protect(msg: &MessageDef, frame: &mut CanFrame, counter: u8) {
    if let Some(e) = msg.e2e {
        let data = frame.data_mut();
        msg.signals[e.counter_signal].encode_raw(data, u64::from(counter));
        data[e.crc_byte] = e2e_crc(e.data_id, data, e.crc_byte);
    }
}

/// Check a protected frame: `Some(counter)` when the CRC matches, `None` when it does not.
/// The frame must already have the message's length (see [`MessageDef::check_frame`]).
#[inline]
pub fn verify(msg: &MessageDef, frame: &CanFrame) -> Option<u8> {
    let e = msg.e2e?;
    let data = frame.data();
    if data.len() <= e.crc_byte || data[e.crc_byte] != e2e_crc(e.data_id, data, e.crc_byte) {
        return None;
    }
    Some(msg.signals[e.counter_signal].raw_bits(data) as u8)
}

/// How a received protected frame relates to the ones before it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum E2eStatus {
    /// CRC good, counter is the next one (or the first frame seen).
    Ok,
    /// CRC good, counter equal to the previous frame's: a repetition.
    Repeated,
    /// CRC good, `n` frames were lost before this one.
    Lost(u8),
    /// CRC does not match: the frame is unusable.
    BadCrc,
}

/// Receiver-side E2E state of one message.
#[derive(Clone, Debug)]
pub struct E2eReceiver {
    last: Option<u8>,
    last_ok_at: Option<f64>,
    timeout: f64,
    /// Frames classified, by outcome: ok, repeated, lost events, frames lost in total, bad CRC.
    pub counts: E2eCounts,
}

/// Counters of a receiver's classifications.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct E2eCounts {
    /// Frames classified ok.
    pub ok: u64,
    /// Repeated frames.
    pub repeated: u64,
    /// Frames that arrived after a gap.
    pub gaps: u64,
    /// Frames missing in all gaps together.
    pub lost: u64,
    /// Frames with a bad CRC.
    pub bad_crc: u64,
    /// Times the stream went stale.
    pub stale: u64,
}

impl E2eReceiver {
    /// A receiver that calls the stream stale when no new frame arrived for `timeout` seconds.
    pub fn new(timeout: f64) -> Self {
        E2eReceiver {
            last: None,
            last_ok_at: None,
            timeout,
            counts: E2eCounts::default(),
        }
    }

    /// Classify a frame received at time `now` (seconds, any monotonic origin).
    pub fn classify(&mut self, msg: &MessageDef, frame: &CanFrame, now: f64) -> E2eStatus {
        let Some(counter) = verify(msg, frame) else {
            self.counts.bad_crc += 1;
            return E2eStatus::BadCrc;
        };
        self.classify_counter(counter, now)
    }

    /// Classify a counter whose CRC was already found good.
    pub fn classify_counter(&mut self, counter: u8, now: f64) -> E2eStatus {
        let status = match self.last {
            None => E2eStatus::Ok,
            Some(prev) => match counter.wrapping_sub(prev) {
                0 => E2eStatus::Repeated,
                1 => E2eStatus::Ok,
                d => E2eStatus::Lost(d - 1),
            },
        };
        match status {
            E2eStatus::Ok => self.counts.ok += 1,
            E2eStatus::Repeated => self.counts.repeated += 1,
            E2eStatus::Lost(n) => {
                self.counts.gaps += 1;
                self.counts.lost += u64::from(n);
            }
            E2eStatus::BadCrc => {}
        }
        if status != E2eStatus::Repeated {
            self.last = Some(counter);
            self.last_ok_at = Some(now);
        }
        status
    }

    /// True when no new frame arrived within the timeout before `now` (also before the first).
    /// Each transition into staleness is counted once.
    pub fn check_stale(&mut self, now: f64) -> bool {
        match self.last_ok_at {
            Some(t) if now - t <= self.timeout => false,
            Some(_) => {
                self.counts.stale += 1;
                // Forget the time so the same staleness is counted once; the counter stays so
                // a gap is still seen when the stream resumes.
                self.last_ok_at = None;
                true
            }
            None => true,
        }
    }

    /// Forget the stream (e.g. after the sender restarted).
    pub fn reset(&mut self) {
        self.last = None;
        self.last_ok_at = None;
    }
}

/// Receivers for several messages, one [`E2eReceiver`] per CAN id, created on first sight
/// (for sporadic frames such as host commands).
#[derive(Clone, Debug, Default)]
pub struct E2eReceivers {
    by_id: Vec<(u32, E2eReceiver)>,
}

impl E2eReceivers {
    /// Classify a protected frame of `msg` received at `now`.
    pub fn classify(&mut self, msg: &MessageDef, frame: &CanFrame, now: f64) -> E2eStatus {
        let id = frame.id().raw();
        let k = match self.by_id.iter().position(|(i, _)| *i == id) {
            Some(k) => k,
            None => {
                // Sporadic messages never go stale.
                self.by_id.push((id, E2eReceiver::new(f64::INFINITY)));
                self.by_id.len() - 1
            }
        };
        self.by_id[k].1.classify(msg, frame, now)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dbc::Catalog;

    #[test]
    fn crc8_sae_j1850_check_value() {
        // The catalogue check value of CRC-8/SAE-J1850 (reveng, AUTOSAR SWS CRC library).
        assert_eq!(crc8_sae_j1850(b"123456789"), 0x4B);
        // AUTOSAR SWS CRC Library, CRC8 (SAE J1850) test vectors.
        assert_eq!(crc8_sae_j1850(&[0x00, 0x00, 0x00, 0x00]), 0x59);
        assert_eq!(crc8_sae_j1850(&[0xF2, 0x01, 0x83]), 0x37);
        assert_eq!(crc8_sae_j1850(&[0x0F, 0xAA, 0x00, 0x55]), 0x79);
        assert_eq!(crc8_sae_j1850(&[0xFF, 0xFF, 0xFF, 0xFF]), 0x74);
    }

    /// The CRC's definition bit by bit (a shift register, poly 0x1D, MSB first), no table.
    fn crc8_bitwise(mut state: u8, bytes: &[u8]) -> u8 {
        for &b in bytes {
            state ^= b;
            for _ in 0..8 {
                state = if state & 0x80 != 0 {
                    (state << 1) ^ 0x1D
                } else {
                    state << 1
                };
            }
        }
        state
    }

    #[test]
    fn eight_bytes_at_a_time_is_the_shift_register_for_every_length_and_start() {
        // Lengths across the chunk boundaries up to a 64-byte FD payload and more, from
        // every starting state, over bytes that are not a pattern (xorshift).
        let mut x = 0x9E37_79B9_7F4A_7C15_u64;
        let bytes: Vec<u8> = (0..80)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 56) as u8
            })
            .collect();
        for len in 0..=bytes.len() {
            for start in 0..=255u8 {
                assert_eq!(
                    crc8_update(start, &bytes[..len]),
                    crc8_bitwise(start, &bytes[..len]),
                    "length {len}, start {start:#04x}"
                );
            }
        }
    }

    #[test]
    fn protect_then_verify_and_classify() {
        let m = Catalog::amb().message("CL_SENS_POS_A").unwrap();
        let mut rx = E2eReceiver::new(0.005);
        let send = |c: u8| {
            let mut f = m.empty_frame();
            protect(m, &mut f, c);
            f
        };
        let f0 = send(254);
        assert_eq!(verify(m, &f0), Some(254));
        assert_eq!(rx.classify(m, &f0, 0.0), E2eStatus::Ok);
        assert_eq!(rx.classify(m, &send(255), 0.001), E2eStatus::Ok);
        assert_eq!(rx.classify(m, &send(255), 0.002), E2eStatus::Repeated);
        // wraps 255 → 0, then skips 1 and 2.
        assert_eq!(rx.classify(m, &send(0), 0.003), E2eStatus::Ok);
        assert_eq!(rx.classify(m, &send(3), 0.004), E2eStatus::Lost(2));
        let mut bad = send(4);
        bad.data_mut()[5] ^= 0x10;
        assert_eq!(rx.classify(m, &bad, 0.005), E2eStatus::BadCrc);
        assert!(!rx.check_stale(0.008));
        assert!(rx.check_stale(0.0095));
        assert_eq!(
            rx.counts,
            E2eCounts {
                ok: 3,
                repeated: 1,
                gaps: 1,
                lost: 2,
                bad_crc: 1,
                stale: 1
            }
        );
    }

    #[test]
    fn crc_covers_data_id() {
        let c = Catalog::amb();
        let a = c.message("HB_PLANT").unwrap();
        let b = c.message("HB_CTL").unwrap();
        let mut f = a.empty_frame();
        protect(a, &mut f, 7);
        // Same layout, different data id: a frame of one never verifies as the other.
        assert_eq!(verify(a, &f), Some(7));
        assert_eq!(verify(b, &f), None);
    }
}
