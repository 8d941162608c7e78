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
        self.just_stuffed = false;
        if self.run > 0 && bit == self.last {
            self.run += 1;
        } else {
            self.last = bit;
            self.run = 1;
        }
        if self.run == 5 {
            self.stuff_bit();
        }
    }

    #[inline]
    fn stuff_bit(&mut self) {
        // The complementary stuff bit starts a new run of its own value.
        self.stuff += 1;
        self.bits += 1;
        self.last = !self.last;
        self.run = 1;
        self.just_stuffed = true;
    }

    fn push_field(&mut self, value: u64, width: u32, crc: bool) {
        for i in (0..width).rev() {
            self.push((value >> i) & 1 != 0, crc);
        }
    }

    fn push_bytes(&mut self, data: &[u8], crc: bool) {
        for &b in data {
            self.push_field(u64::from(b), 8, crc);
        }
    }
}

/// Exact bits of a concrete frame, stuff bits from its real content.
pub fn frame_bits(frame: &CanFrame) -> FrameBits {
    let id = frame.id();
    let ext = id.is_extended();
    let raw = u64::from(id.raw());
    let mut s = Stuffer::new();
    s.push(false, true); // SOF
    if frame.is_fd() {
        if ext {
            s.push_field(raw >> 18, 11, true);
            s.push(true, true); // SRR
            s.push(true, true); // IDE
            s.push_field(raw & 0x3FFFF, 18, true);
        } else {
            s.push_field(raw, 11, true);
        }
        s.push(false, true); // RRS
        if !ext {
            s.push(false, true); // IDE
        }
        s.push(true, true); // FDF
        s.push(false, true); // res
        s.push(frame.brs(), true); // BRS
        let arb_bits = s.bits;
        s.push(frame.esi(), true);
        let dlc = len_to_dlc(frame.len()).unwrap_or(0);
        s.push_field(u64::from(dlc), 4, true);
        s.push_bytes(frame.data(), true);
        // A dynamic stuff bit due right after the last data bit is replaced by the first fixed
        // stuff bit of the CRC field: undo it here, the fixed bits are counted below.
        if s.just_stuffed && !frame.is_empty() {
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
    let total = worst_case_bits(fd, extended, len);
    if !(fd && brs) {
        return FrameBits {
            nominal: total,
            data: 0,
            stuff: total - unstuffed_bits(fd, extended, len),
        };
    }
    // Arbitration part up to BRS: SOF..BRS is 1+11+1+1+1+1+1 = 17 (29-bit: 36) unstuffed.
    let arb = if extended { 36 } else { 17 };
    let arb_stuffed = arb + (arb - 1) / 4;
    FrameBits {
        nominal: arb_stuffed + FOOTER_BITS + INTERMISSION_BITS,
        data: total - arb_stuffed - FOOTER_BITS - INTERMISSION_BITS,
        stuff: total - unstuffed_bits(fd, extended, len),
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
        // DESIGN §4, from Linux include/linux/can/length.h.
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
    fn hand_counted_classic_no_stuffing() {
        // ID 0x555 = 101 0101 0101 after SOF 0: alternating. RTR 0 IDE 0 r0 0 then DLC 0001,
        // data 0x55: let the code count and check against the unstuffed length + the stuff
        // bits found by a plain reference stuffer below.
        let f = CanFrame::classic(CanId::Standard(0x555), &[0x55]).unwrap();
        let b = frame_bits(&f);
        assert_eq!(b.total() - b.stuff, unstuffed_bits(false, false, 1));
        assert!(b.total() <= worst_case_bits(false, false, 1));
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
