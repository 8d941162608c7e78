//! Wire timing: the exact number of bits a concrete frame occupies on the bus, its duration
//! for given bitrates, the worst case per length (Linux `include/linux/can/length.h`), and
//! the bus load of a set of frames sent at a rate.
//!
//! Bit model (ISO 11898-1:2015):
//! - classic: SOF, arbitration (11-bit: ID, RTR; 29-bit: ID-A, SRR, IDE, ID-B, RTR), control
//!   (IDE/r1, r0, DLC), data, CRC-15 — all dynamically stuffed (a complementary bit after five
//!   equal bits, stuff bits counting toward the next run) — then CRC delimiter, ACK slot, ACK
//!   delimiter, EOF (7) and the 3-bit intermission.
//! - FD: SOF, ID (and SRR, IDE, ID-B), RRS, IDE, FDF, res, BRS, ESI, DLC, data dynamically
//!   stuffed; then the stuff count (3-bit Gray code of the dynamic stuff bits mod 8 + parity)
//!   and CRC-17 (≤ 16 bytes) or CRC-21 (> 16 bytes) with fixed stuff bits (one before the stuff
//!   count and one after every 4 bits: 6 for CRC-17, 7 for CRC-21); then delimiter, ACK, EOF,
//!   intermission. The fixed stuff bit that opens the CRC field takes the place of a dynamic
//!   stuff bit the data's last five bits would otherwise call for.
//! - With BRS, bits from SOF through BRS are counted at the nominal (arbitration) rate and
//!   bits from ESI through the CRC delimiter at the data rate; ACK, EOF and intermission
//!   again at the nominal rate. (The switch happens at the sample points of BRS and of the
//!   CRC delimiter; counting each of those two bits wholly on one side errs by under one bit.)

use crate::frame::{len_to_dlc, CanFrame};

/// Bits after the CRC field: ACK slot, ACK delimiter, EOF (7).
const FOOTER_BITS: u32 = 9;
/// Intermission (first part of the inter-frame space).
const INTERMISSION_BITS: u32 = 3;

/// Nominal (arbitration) and data-phase bitrates, bit/s.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Bitrates {
    /// Nominal (arbitration-phase) bitrate, bit/s.
    pub nominal: f64,
    /// Data-phase bitrate for FD frames with BRS, bit/s.
    pub data: f64,
}

impl Bitrates {
    /// Classic CAN at 1 Mbit/s.
    pub const CLASSIC_1M: Bitrates = Bitrates {
        nominal: 1e6,
        data: 1e6,
    };
    /// CAN FD at 1 Mbit/s arbitration, 5 Mbit/s data.
    pub const FD_1M_5M: Bitrates = Bitrates {
        nominal: 1e6,
        data: 5e6,
    };
}

/// Bits of one frame on the wire, split by phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct FrameBits {
    /// Bits sent at the nominal rate (all bits of classic frames and FD frames without BRS).
    pub nominal: u32,
    /// Bits sent at the data rate (FD frames with BRS).
    pub data: u32,
    /// Stuff bits among them (dynamic and fixed).
    pub stuff: u32,
}

impl FrameBits {
    /// Total bits including stuff bits and intermission.
    pub fn total(&self) -> u32 {
        self.nominal + self.data
    }

    /// Time on the wire, seconds.
    pub fn duration(&self, rates: Bitrates) -> f64 {
        f64::from(self.nominal) / rates.nominal + f64::from(self.data) / rates.data
    }
}

/// Dynamic bit stuffer that also runs the classic CRC-15 over the unstuffed bits.
struct Stuffer {
    last: bool,
    run: u32,
    bits: u32,
    stuff: u32,
    crc15: u16,
    just_stuffed: bool,
}

impl Stuffer {
    fn new() -> Self {
        Stuffer {
            last: false,
            run: 0,
            bits: 0,
            stuff: 0,
            crc15: 0,
            just_stuffed: false,
        }
    }

    #[inline]
    fn push(&mut self, bit: bool, crc: bool) {
        if crc {
            let top = ((self.crc15 >> 14) & 1) != 0;
            self.crc15 = (self.crc15 << 1) & 0x7FFF;
            if top ^ bit {
                self.crc15 ^= 0x4599;
            }
        }
        self.bits += 1;
        let (last, run, stuffed) = stuff_step(self.last, self.run, bit);
        self.last = last;
        self.run = run;
        self.just_stuffed = stuffed;
        if stuffed {
            self.stuff += 1;
            self.bits += 1;
        }
    }

    fn push_field(&mut self, value: u64, width: u32, crc: bool) {
        for i in (0..width).rev() {
            self.push((value >> i) & 1 != 0, crc);
        }
    }

    fn push_bytes(&mut self, data: &[u8], crc: bool) {
        if crc {
            for &b in data {
                self.push_field(u64::from(b), 8, crc);
            }
            return;
        }
        // Without the CRC a byte at a time: the stuffer's state (run length and level) and
        // the byte give the state after it and the stuff bits in it ([`STUFF_BYTE`]).
        for &b in data {
            let e = STUFF_BYTE[stuff_state(self.last, self.run) * 256 + usize::from(b)];
            self.last = e & 1 != 0;
            self.run = u32::from((e >> 1) & 7);
            let stuffed = u32::from((e >> 4) & 3);
            self.stuff += stuffed;
            self.bits += 8 + stuffed;
            self.just_stuffed = e & 0x40 != 0;
        }
    }
}

/// The stuffing rule for one bit after a run of `run` bits at level `last` (run 0: none
/// yet): the level and run after it, and whether a stuff bit follows it (after five equal
/// bits; the complementary stuff bit starts a new run of its own level).
const fn stuff_step(last: bool, run: u32, bit: bool) -> (bool, u32, bool) {
    let (last, run) = if run > 0 && bit == last {
        (last, run + 1)
    } else {
        (bit, 1)
    };
    if run == 5 {
        (!last, 1, true)
    } else {
        (last, run, false)
    }
}

/// Index of a stuffer state in [`STUFF_BYTE`]: run length (0 before the first bit, else
/// 1..=4) and the level of that run.
const fn stuff_state(last: bool, run: u32) -> usize {
    run as usize * 2 + last as usize
}

/// The stuffer over one byte (MSB first), for each state ([`stuff_state`]) and byte: bit 0
/// the level after it, bits 1–3 the run length after it, bits 4–5 the stuff bits inserted
/// (at most 2 in 8 bits), bit 6 whether the byte's last bit was followed by a stuff bit.
/// [`stuff_step`] bit by bit, run at compile time.
const STUFF_BYTE: [u8; 10 * 256] = {
    let mut t = [0u8; 10 * 256];
    let mut run0 = 0u32;
    while run0 <= 4 {
        let mut lvl = 0u32;
        while lvl <= 1 {
            let mut byte = 0usize;
            while byte < 256 {
                let (mut last, mut run, mut stuffed, mut just) = (lvl == 1, run0, 0u8, false);
                let mut i = 8;
                while i > 0 {
                    i -= 1;
                    let step = stuff_step(last, run, (byte >> i) & 1 == 1);
                    (last, run, just) = step;
                    stuffed += just as u8;
                }
                t[stuff_state(lvl == 1, run0) * 256 + byte] =
                    last as u8 | ((run as u8) << 1) | (stuffed << 4) | ((just as u8) << 6);
                byte += 1;
            }
            lvl += 1;
        }
        run0 += 1;
    }
    t
};

/// Exact bits of a concrete frame, stuff bits from its real content.
pub fn frame_bits(frame: &CanFrame) -> FrameBits {
    let id = frame.id();
    let ext = id.is_extended();
    let raw = u64::from(id.raw());
    let mut s = Stuffer::new();
    // The classic CRC-15 is run only for classic frames (an FD frame's CRC field has a fixed
    // length, counted below).
    s.push(false, !frame.is_fd()); // SOF
    if frame.is_fd() {
        if ext {
            s.push_field(raw >> 18, 11, false);
            s.push(true, false); // SRR
            s.push(true, false); // IDE
            s.push_field(raw & 0x3FFFF, 18, false);
        } else {
            s.push_field(raw, 11, false);
        }
        s.push(false, false); // RRS
        if !ext {
            s.push(false, false); // IDE
        }
        s.push(true, false); // FDF
        s.push(false, false); // res
        s.push(frame.brs(), false); // BRS
        let arb_bits = s.bits;
        s.push(frame.esi(), false);
        let dlc = len_to_dlc(frame.len()).unwrap_or(0);
        s.push_field(u64::from(dlc), 4, false);
        s.push_bytes(frame.data(), false);
        // A dynamic stuff bit due right after the last bit before the CRC field (the last
        // data bit, or the DLC's of an empty frame) is replaced by the first fixed stuff bit
        // of the CRC field (ISO 11898-1: whatever field precedes it): undo it here, the fixed
        // bits are counted below.
        if s.just_stuffed {
            s.stuff -= 1;
            s.bits -= 1;
        }
        let crc_len: u32 = if frame.len() <= 16 { 17 } else { 21 };
        let fixed = (4 + crc_len).div_ceil(4);
        let crc_field = 4 + crc_len + fixed + 1; // stuff count, CRC, fixed stuff bits, delimiter
        let total_stuff = s.stuff + fixed;
        let after_arb = s.bits - arb_bits + crc_field;
        if frame.brs() {
            FrameBits {
                nominal: arb_bits + FOOTER_BITS + INTERMISSION_BITS,
                data: after_arb,
                stuff: total_stuff,
            }
        } else {
            FrameBits {
                nominal: arb_bits + after_arb + FOOTER_BITS + INTERMISSION_BITS,
                data: 0,
                stuff: total_stuff,
            }
        }
    } else {
        if ext {
            s.push_field(raw >> 18, 11, true);
            s.push(true, true); // SRR
            s.push(true, true); // IDE
            s.push_field(raw & 0x3FFFF, 18, true);
            s.push(frame.is_remote(), true); // RTR
            s.push(false, true); // r1
            s.push(false, true); // r0
        } else {
            s.push_field(raw, 11, true);
            s.push(frame.is_remote(), true); // RTR
            s.push(false, true); // IDE
            s.push(false, true); // r0
        }
        s.push_field(frame.len() as u64, 4, true);
        s.push_bytes(frame.data(), true);
        let crc = s.crc15;
        s.push_field(u64::from(crc), 15, false);
        FrameBits {
            nominal: s.bits + 1 + FOOTER_BITS + INTERMISSION_BITS,
            data: 0,
            stuff: s.stuff,
        }
    }
}

/// Unstuffed length of a frame of `len` payload bytes, bits (stuff count and fixed stuff bits
/// of FD frames included, as the kernel counts them).
pub fn unstuffed_bits(fd: bool, extended: bool, len: usize) -> u32 {
    let (stuffed_region, tail) = region_bits(fd, extended, len);
    stuffed_region + tail
}

/// Worst-case length of a frame of `len` payload bytes, bits: the stuffed region grows by
/// one bit every four after the first (the kernel's `can_bitstuffing_len`).
pub fn worst_case_bits(fd: bool, extended: bool, len: usize) -> u32 {
    let (stuffed_region, tail) = region_bits(fd, extended, len);
    stuffed_region + (stuffed_region - 1) / 4 + tail
}

/// (bits of the dynamically stuffed region, bits after it) for a frame format and length.
fn region_bits(fd: bool, extended: bool, len: usize) -> (u32, u32) {
    let data = 8 * len as u32;
    if fd {
        let header = if extended { 41 } else { 22 };
        let crc_field = if len <= 16 { 28 } else { 33 };
        (header + data, crc_field + FOOTER_BITS + INTERMISSION_BITS)
    } else {
        let header = if extended { 39 } else { 19 };
        (header + data + 15, 1 + FOOTER_BITS + INTERMISSION_BITS)
    }
}

/// Worst-case bits of a frame of `len` bytes split by phase (for a given BRS setting).
pub fn worst_case_frame_bits(fd: bool, brs: bool, extended: bool, len: usize) -> FrameBits {
    // Arbitration part up to BRS: SOF..BRS is 1+11+1+1+1+1+1 = 17 (29-bit: 36) unstuffed.
    let arb = arbitration_bits(extended);
    split_by_phase(
        fd,
        brs,
        extended,
        len,
        worst_case_bits(fd, extended, len),
        arb + (arb - 1) / 4,
    )
}

/// Fewest bits a frame of `len` bytes takes, split by phase (for a given BRS setting): no
/// dynamic stuff bit (an FD frame's stuff count and fixed stuff bits included). Every frame
/// of this format, whatever its payload, takes at least this many bits in each phase.
pub fn best_case_frame_bits(fd: bool, brs: bool, extended: bool, len: usize) -> FrameBits {
    split_by_phase(
        fd,
        brs,
        extended,
        len,
        unstuffed_bits(fd, extended, len),
        arbitration_bits(extended),
    )
}

/// Unstuffed bits of an FD frame's arbitration phase, SOF to BRS.
fn arbitration_bits(extended: bool) -> u32 {
    if extended {
        36
    } else {
        17
    }
}

/// `total` bits of a frame split into the nominal and the data phase, the arbitration phase
/// taking `arb_stuffed` of them (FD with BRS; otherwise all at the nominal rate).
fn split_by_phase(
    fd: bool,
    brs: bool,
    extended: bool,
    len: usize,
    total: u32,
    arb_stuffed: u32,
) -> FrameBits {
    let stuff = total - unstuffed_bits(fd, extended, len);
    if !(fd && brs) {
        return FrameBits {
            nominal: total,
            data: 0,
            stuff,
        };
    }
    FrameBits {
        nominal: arb_stuffed + FOOTER_BITS + INTERMISSION_BITS,
        data: total - arb_stuffed - FOOTER_BITS - INTERMISSION_BITS,
        stuff,
    }
}

/// Time the given frames occupy the wire, seconds.
pub fn wire_time(frames: &[CanFrame], rates: Bitrates) -> f64 {
    frames.iter().map(|f| frame_bits(f).duration(rates)).sum()
}

/// Bus load (0..1+) of `frames` sent once per cycle at `rate_hz` cycles per second.
pub fn bus_load(frames: &[CanFrame], rate_hz: f64, rates: Bitrates) -> f64 {
    wire_time(frames, rates) * rate_hz
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::CanId;

    #[test]
    fn kernel_worst_case_table() {
        // docs/architecture.md §4, from Linux include/linux/can/length.h.
        assert_eq!(unstuffed_bits(false, false, 8), 111);
        assert_eq!(worst_case_bits(false, false, 8), 135);
        assert_eq!(unstuffed_bits(false, true, 8), 131);
        assert_eq!(worst_case_bits(false, true, 8), 160);
        assert_eq!(unstuffed_bits(true, false, 64), 579);
        assert_eq!(worst_case_bits(true, false, 64), 712);
        assert_eq!(unstuffed_bits(true, true, 64), 598);
        assert_eq!(worst_case_bits(true, true, 64), 736);
    }

    #[test]
    fn hand_counted_classic_all_zero() {
        // ID 0, DLC 0: 19 zero header bits + CRC-15 of zeros (= 0) → 34 zeros in the stuffed
        // region; a stuff bit after every 5 → 6 stuff bits; + delimiter, ACK, EOF, IFS = 13.
        let f = CanFrame::classic(CanId::Standard(0), &[]).unwrap();
        let b = frame_bits(&f);
        assert_eq!(b.stuff, 6);
        assert_eq!(b.total(), 34 + 6 + 13);
    }

    #[test]
    fn hand_counted_classic_stuffed() {
        // ID 0x555, one byte 0x55; the 42 bits SOF..CRC, with the two stuff bits in [ ]:
        //   SOF 0 | ID 101 0101 0101 | RTR 0, IDE 0, r0 0 | DLC 00[1]01 | data 0101 0101 |
        //   CRC 1111[0] 000 1001 0111
        // RTR, IDE, r0 and the first two DLC bits are five zeros: a 1 follows. The data's last
        // 1 and the CRC's first four 1s are five ones: a 0 follows; that 0 and the next three
        // zeros make only four. The CRC-15 of the 27 bits SOF..data is 0x7897 (long division
        // by x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1, as `reference_crc15`).
        // Total: 42 + 2 stuff + delimiter, ACK, ACK delimiter, EOF 7, IFS 3 = 57.
        let f = CanFrame::classic(CanId::Standard(0x555), &[0x55]).unwrap();
        let (bits, _) = reference_bits(&f);
        assert_eq!(reference_crc15(&bits[..27]), 0x7897);
        let b = frame_bits(&f);
        assert_eq!(b.stuff, 2);
        assert_eq!(b.total(), 42 + 2 + 13);
        assert_eq!(b.total() - b.stuff, unstuffed_bits(false, false, 1));
    }

    /// Bits of a frame from SOF to the end of its dynamically stuffed region, MSB first,
    /// dominant = `false`, field by field as ISO 11898-1:2015 §10.4 lists them (classic:
    /// through the CRC-15 sequence; FD: through the last data bit), and how many of them
    /// run through BRS (FD). Written apart from `frame_bits` to check it.
    fn reference_bits(f: &CanFrame) -> (Vec<bool>, usize) {
        fn put(bits: &mut Vec<bool>, value: u64, width: u32) {
            bits.extend((0..width).rev().map(|i| (value >> i) & 1 == 1));
        }
        let raw = u64::from(f.id().raw());
        let ext = f.id().is_extended();
        let mut b = vec![false]; // SOF
        if ext {
            put(&mut b, raw >> 18, 11); // base identifier
            b.extend([true, true]); // SRR, IDE
            put(&mut b, raw & 0x3FFFF, 18); // identifier extension
        } else {
            put(&mut b, raw, 11);
        }
        if f.is_fd() {
            b.push(false); // RRS
            if !ext {
                b.push(false); // IDE
            }
            b.extend([true, false, f.brs()]); // FDF, res, BRS
            let through_brs = b.len();
            b.push(f.esi());
            let lengths = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];
            let dlc = lengths.iter().position(|&n| n == f.len()).unwrap();
            put(&mut b, dlc as u64, 4);
            for &byte in f.data() {
                put(&mut b, u64::from(byte), 8);
            }
            (b, through_brs)
        } else {
            b.push(f.is_remote()); // RTR
            b.extend([false, false]); // IDE and r0 (base format), r1 and r0 (extended)
            put(&mut b, f.len() as u64, 4); // DLC (a remote frame's requested length)
            for &byte in f.data() {
                put(&mut b, u64::from(byte), 8);
            }
            let crc = reference_crc15(&b);
            put(&mut b, crc, 15);
            let n = b.len();
            (b, n)
        }
    }

    /// CRC-15 as the remainder of the long division of M(x)·x^15 by
    /// x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1, one bit at a time.
    fn reference_crc15(bits: &[bool]) -> u64 {
        let g: Vec<bool> = (0..16)
            .map(|j| [15, 14, 10, 8, 7, 4, 3, 0].contains(&(15 - j)))
            .collect();
        let mut r = bits.to_vec();
        r.extend([false; 15]);
        for i in 0..bits.len() {
            if r[i] {
                for (j, &gj) in g.iter().enumerate() {
                    r[i + j] ^= gj;
                }
            }
        }
        r[bits.len()..]
            .iter()
            .fold(0, |acc, &b| (acc << 1) | u64::from(b))
    }

    /// Bit stuffing as ISO 11898-1 (frame coding) states it: whenever the last five bits of
    /// the stream as sent (stuff bits included) are equal, send their complement next. With
    /// `after_last` false no stuff bit follows the final input bit (FD: the fixed stuff bit
    /// that opens the CRC field is sent in its place).
    fn reference_stuffed(bits: &[bool], after_last: bool) -> Vec<bool> {
        let mut out: Vec<bool> = Vec::new();
        for (k, &b) in bits.iter().enumerate() {
            out.push(b);
            let five_equal = out.len() >= 5 && out[out.len() - 5..].iter().all(|&x| x == b);
            if five_equal && (after_last || k + 1 < bits.len()) {
                out.push(!b);
            }
        }
        out
    }

    /// The wire bits of a frame from the reference pieces above.
    fn reference_frame_bits(f: &CanFrame) -> FrameBits {
        let (bits, through_brs) = reference_bits(f);
        // ACK slot, ACK delimiter, EOF (7), intermission (3); the CRC delimiter is added
        // where it belongs (the data phase of an FD frame with BRS).
        let footer = 2 + 7 + 3;
        let (total, stuff) = if f.is_fd() {
            let sent = reference_stuffed(&bits, false);
            // The CRC field: stuff count (3-bit Gray code + parity) and CRC-17 (≤ 16 bytes)
            // or CRC-21, a fixed stuff bit before its first bit and after every fourth one.
            let field = 4 + if f.len() <= 16 { 17 } else { 21 };
            let fixed = 1 + (1..field).filter(|k| k % 4 == 0).count();
            (
                sent.len() + field + fixed + 1 + footer,
                sent.len() - bits.len() + fixed,
            )
        } else {
            let sent = reference_stuffed(&bits, true);
            (sent.len() + 1 + footer, sent.len() - bits.len())
        };
        let nominal = if f.brs() {
            reference_stuffed(&bits[..through_brs], true).len() + footer
        } else {
            total
        };
        FrameBits {
            nominal: nominal as u32,
            data: (total - nominal) as u32,
            stuff: stuff as u32,
        }
    }

    #[test]
    fn reference_crc_matches_the_catalogue_check_value() {
        // CRC-15/CAN (RevEng catalogue: poly 0x4599, init 0, no reflection, no xor-out)
        // of the ASCII bytes "123456789" is 0x059E.
        let bits: Vec<bool> = b"123456789"
            .iter()
            .flat_map(|&c| (0..8).rev().map(move |i| (c >> i) & 1 == 1))
            .collect();
        assert_eq!(reference_crc15(&bits), 0x059E);
    }

    #[test]
    fn stuff_bits_match_a_reference_stuffer() {
        // Frames that need stuffing (runs of zeros and ones in ids and payloads) and some
        // that need little, both formats and id lengths, every classic and FD length.
        let ids = [
            CanId::Standard(0),
            CanId::Standard(0x7FF),
            CanId::Standard(0x555),
            CanId::Standard(0x0F0),
            CanId::Standard(0x3C3),
            CanId::Extended(0),
            CanId::Extended(0x1FFF_FFFF),
            CanId::Extended(0x1ABC_DEF0),
            CanId::Extended(0x0AAA_AAAA),
        ];
        let patterns = [0x00u8, 0xFF, 0xAA, 0x0F, 0xF0, 0x3C, 0x1F];
        let mut stuffed = 0;
        for id in ids {
            for len in 0..=8usize {
                for pat in patterns {
                    let f = CanFrame::classic(id, &vec![pat; len]).unwrap();
                    assert_eq!(frame_bits(&f), reference_frame_bits(&f), "{f:?}");
                    stuffed += usize::from(frame_bits(&f).stuff > 0);
                }
                let f = CanFrame::remote(id, len as u8).unwrap();
                assert_eq!(frame_bits(&f), reference_frame_bits(&f), "{f:?}");
            }
            // FD frames with a payload (empty ones: the next test).
            for len in crate::frame::FD_LENGTHS.into_iter().filter(|&n| n > 0) {
                for pat in patterns {
                    for (brs, esi) in [(true, false), (true, true), (false, false)] {
                        let mut f = CanFrame::fd(id, &vec![pat; len], brs).unwrap();
                        f.set_esi(esi);
                        assert_eq!(frame_bits(&f), reference_frame_bits(&f), "{f:?}");
                    }
                }
            }
        }
        // The comparison covered frames with stuff bits (all-zero ones have plenty).
        assert!(stuffed > 100, "{stuffed}");
    }

    #[test]
    fn stuff_bits_of_random_payloads_match_the_reference() {
        // Payloads of every byte value in every stuffer state (the byte-wise stuffer's table
        // has 10 states × 256 bytes): 20 000 frames of pseudo-random content (a fixed
        // xorshift sequence), ids and lengths, against the bit-by-bit reference.
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for _ in 0..20_000 {
            let r = next();
            let id = if r & 1 == 0 {
                CanId::Standard((r >> 8) as u16 & 0x7FF)
            } else {
                CanId::Extended((r >> 8) as u32 & 0x1FFF_FFFF)
            };
            let fd = (r >> 40) & 1 == 1;
            let lens: &[usize] = if fd {
                &crate::frame::FD_LENGTHS
            } else {
                &[0, 1, 2, 3, 4, 5, 6, 7, 8]
            };
            let len = lens[(r >> 48) as usize % lens.len()];
            let data: Vec<u8> = (0..len).map(|_| next() as u8).collect();
            let f = if fd {
                CanFrame::fd(id, &data, (r >> 41) & 1 == 1).unwrap()
            } else {
                CanFrame::classic(id, &data).unwrap()
            };
            assert_eq!(frame_bits(&f), reference_frame_bits(&f), "{f:?}");
        }
    }

    #[test]
    fn empty_fd_frames_match_the_reference() {
        // A dynamic stuff bit due after the last bit before the CRC field is replaced by the
        // first fixed stuff bit whichever field that last bit is in, so also after the DLC of
        // an empty frame (ISO 11898-1:2015 frame coding; the CTU CAN FD core tests it for the
        // field preceding the stuff count, its issue #297). Hand count, ID 0, no data, BRS 1,
        // ESI 0:
        //   SOF + ID + RRS + IDE = 14 zeros: a 1 after the 5th and after the 10th (2 stuff
        //   bits, 4 zeros left), FDF 1, res 0, BRS 1, then ESI 0 + DLC 0000 = 5 zeros, whose
        //   stuff bit is the CRC field's first fixed one; CRC field 4 + 17 + 6 fixed stuff
        //   bits + delimiter = 28; ACK, ACK delimiter, EOF, IFS = 12.
        let f = CanFrame::fd(CanId::Standard(0), &[], true).unwrap();
        let b = frame_bits(&f);
        assert_eq!(b.stuff, 2 + 6, "{b:?}");
        assert_eq!(b.total(), 22 + 2 + 28 + 12, "{b:?}");
        for raw in [0, 0x7FF, 0x555, 0x0F0, 0x120] {
            for id in [CanId::Standard(raw), CanId::Extended(u32::from(raw) << 18)] {
                for (brs, esi) in [(true, false), (true, true), (false, false)] {
                    let mut f = CanFrame::fd(id, &[], brs).unwrap();
                    f.set_esi(esi);
                    assert_eq!(frame_bits(&f), reference_frame_bits(&f), "{f:?}");
                }
            }
        }
    }

    #[test]
    fn hand_counted_fd_all_zero_64() {
        // Header: SOF + 11 zero id + RRS + IDE = 14 zeros (2 stuff bits, run of 4 left), FDF=1,
        // res=0, BRS=1, ESI=0, DLC=1111 — no stuffing there; then 512 zeros: 102 stuff bits.
        // Fixed CRC field (CRC-21) 33 bits with 7 fixed stuff bits; footer 9; IFS 3.
        let f = CanFrame::fd(CanId::Standard(0), &[0u8; 64], true).unwrap();
        let b = frame_bits(&f);
        assert_eq!(b.stuff, 2 + 102 + 7);
        assert_eq!(b.total(), 22 + 512 + 104 + 33 + 9 + 3);
        // Arbitration phase: SOF..BRS = 17 bits + 2 stuff bits, plus footer and IFS.
        assert_eq!(b.nominal, 19 + 12);
        assert_eq!(b.data, b.total() - 31);
    }

    /// `b` is no shorter than the best case in either phase, and no faster on the wire.
    fn assert_within_best_case(b: &FrameBits, fd: bool, brs: bool, ext: bool, len: usize) {
        let best = best_case_frame_bits(fd, brs, ext, len);
        assert!(
            b.nominal >= best.nominal && b.data >= best.data,
            "{b:?} {best:?}"
        );
        assert_eq!(best.nominal + best.data, unstuffed_bits(fd, ext, len));
        for rates in [Bitrates::CLASSIC_1M, Bitrates::FD_1M_5M] {
            assert!(b.duration(rates) >= best.duration(rates));
        }
    }

    #[test]
    fn best_case_of_an_fd_frame_by_hand() {
        // 24 bytes, 11-bit id, BRS: SOF..BRS 17 bits, then ESI, DLC (5), 192 data bits and the
        // CRC-21 field (stuff count 4, CRC 21, 7 fixed stuff bits, delimiter: 33) at the data
        // rate; ACK, delimiter, EOF (9) and intermission (3) at the nominal rate again.
        let b = best_case_frame_bits(true, true, false, 24);
        assert_eq!(b.nominal, 17 + 9 + 3);
        assert_eq!(b.data, 5 + 192 + 33);
        assert_eq!(b.stuff, 0);
        assert!((b.duration(Bitrates::FD_1M_5M) - (29e-6 + 230.0 / 5e6)).abs() < 1e-15);
        // Classic, 8 bytes: 19 + 64 + 15 stuffed-region bits, CRC delimiter, ACK, EOF, IFS.
        let c = best_case_frame_bits(false, false, false, 8);
        assert_eq!((c.nominal, c.data), (19 + 64 + 15 + 1 + 9 + 3, 0));
    }

    #[test]
    fn concrete_frames_within_kernel_bounds() {
        for len in [0usize, 1, 5, 8] {
            for pat in [0x00u8, 0xFF, 0xAA, 0x0F, 0x3C] {
                for ext in [false, true] {
                    let id = if ext {
                        CanId::Extended(0x1ABC_DEF0 & 0x1FFF_FFFF)
                    } else {
                        CanId::Standard(0x3C3)
                    };
                    let f = CanFrame::classic(id, &vec![pat; len]).unwrap();
                    let b = frame_bits(&f);
                    assert_within_best_case(&b, false, false, ext, len);
                    assert!(b.total() >= unstuffed_bits(false, ext, len));
                    assert!(b.total() <= worst_case_bits(false, ext, len), "{f:?}");
                    assert_eq!(b.total() - b.stuff, unstuffed_bits(false, ext, len));
                }
            }
        }
        for len in crate::frame::FD_LENGTHS {
            for pat in [0x00u8, 0xFF, 0xAA, 0x0F] {
                let f = CanFrame::fd(CanId::Standard(0x120), &vec![pat; len], true).unwrap();
                let b = frame_bits(&f);
                assert_within_best_case(&b, true, true, false, len);
                let slow = CanFrame::fd(CanId::Extended(0x1ABC_DEF0), &vec![pat; len], false);
                let slow = slow.unwrap();
                assert_within_best_case(&frame_bits(&slow), true, false, true, len);
                assert!(b.total() <= worst_case_bits(true, false, len), "{f:?}");
                assert_eq!(
                    b.total() - b.stuff,
                    unstuffed_bits(true, false, len) - if len <= 16 { 6 } else { 7 },
                    "{len}"
                );
            }
        }
    }

    #[test]
    fn durations() {
        let f = CanFrame::classic(CanId::Standard(0), &[]).unwrap();
        assert!((frame_bits(&f).duration(Bitrates::CLASSIC_1M) - 53e-6).abs() < 1e-12);
        let g = CanFrame::fd(CanId::Standard(0), &[0u8; 64], true).unwrap();
        let b = frame_bits(&g);
        let t = b.duration(Bitrates::FD_1M_5M);
        assert!((t - (31e-6 + f64::from(b.total() - 31) / 5e6)).abs() < 1e-12);
    }
}
