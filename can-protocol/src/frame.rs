//! CAN and CAN FD frames as plain values, and the kernel's `can_frame` / `canfd_frame`
//! byte layouts (16 B / 72 B) that both the SocketCAN and the `local:` transports carry.

use crate::error::FrameError;

/// Largest payload of a CAN FD frame, bytes.
pub const CANFD_MAX_LEN: usize = 64;
/// Largest payload of a classic CAN frame, bytes.
pub const CAN_MAX_LEN: usize = 8;
/// Size of the kernel's `struct can_frame`, bytes.
pub const CAN_MTU: usize = 16;
/// Size of the kernel's `struct canfd_frame`, bytes.
pub const CANFD_MTU: usize = 72;

/// Kernel flag bits in `can_id`.
const CAN_EFF_FLAG: u32 = 0x8000_0000;
const CAN_RTR_FLAG: u32 = 0x4000_0000;
const CAN_ERR_FLAG: u32 = 0x2000_0000;
const CAN_SFF_MASK: u32 = 0x0000_07FF;
const CAN_EFF_MASK: u32 = 0x1FFF_FFFF;
/// Kernel `canfd_frame.flags`: bit rate switch.
pub const CANFD_BRS: u8 = 0x01;
/// Kernel `canfd_frame.flags`: error state indicator.
pub const CANFD_ESI: u8 = 0x02;
/// Kernel `canfd_frame.flags`: frame is FD (set by the kernel on receive, optional on send).
pub const CANFD_FDF: u8 = 0x04;

/// A CAN identifier: 11-bit standard or 29-bit extended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CanId {
    /// 11-bit identifier.
    Standard(u16),
    /// 29-bit identifier.
    Extended(u32),
}

impl CanId {
    /// A standard id, checked to fit 11 bits.
    pub fn standard(id: u16) -> Result<Self, FrameError> {
        if u32::from(id) > CAN_SFF_MASK {
            return Err(FrameError::IdOutOfRange {
                id: u32::from(id),
                bits: 11,
            });
        }
        Ok(CanId::Standard(id))
    }

    /// An extended id, checked to fit 29 bits.
    pub fn extended(id: u32) -> Result<Self, FrameError> {
        if id > CAN_EFF_MASK {
            return Err(FrameError::IdOutOfRange { id, bits: 29 });
        }
        Ok(CanId::Extended(id))
    }

    /// The numeric identifier without flags.
    pub fn raw(self) -> u32 {
        match self {
            CanId::Standard(id) => u32::from(id),
            CanId::Extended(id) => id,
        }
    }

    /// Hex digits an id is written with in logs and on the command line (can-utils: 3 for
    /// 11-bit, 8 for 29-bit ids), at least.
    pub fn hex_width(self) -> usize {
        match self {
            CanId::Standard(_) => 3,
            CanId::Extended(_) => 8,
        }
    }

    /// True for 29-bit identifiers.
    pub fn is_extended(self) -> bool {
        matches!(self, CanId::Extended(_))
    }

    /// The kernel's `can_id` word (with `CAN_EFF_FLAG` for extended ids).
    pub fn kernel_word(self) -> u32 {
        match self {
            CanId::Standard(id) => u32::from(id),
            CanId::Extended(id) => id | CAN_EFF_FLAG,
        }
    }
}

impl std::fmt::Display for CanId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:0w$X}", self.raw(), w = self.hex_width())
    }
}

/// A data frame, classic or FD. Remote frames are classic frames with `rtr` set and no data.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    id: CanId,
    len: u8,
    data: [u8; CANFD_MAX_LEN],
    fd: bool,
    brs: bool,
    esi: bool,
    rtr: bool,
}

impl std::fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "CanFrame({})", crate::candump::format_frame(self))
    }
}

/// The payload lengths a CAN FD frame can have (DLC 0..15).
pub const FD_LENGTHS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// DLC for a payload length, if the length is a valid FD length.
pub fn len_to_dlc(len: usize) -> Option<u8> {
    FD_LENGTHS.iter().position(|&l| l == len).map(|p| p as u8)
}

impl CanFrame {
    /// A classic data frame with up to 8 bytes.
    pub fn classic(id: CanId, data: &[u8]) -> Result<Self, FrameError> {
        if data.len() > CAN_MAX_LEN {
            return Err(FrameError::BadLength {
                len: data.len(),
                fd: false,
            });
        }
        Ok(Self::build(id, data, false, false))
    }

    /// A CAN FD data frame; the length must be one of [`FD_LENGTHS`].
    pub fn fd(id: CanId, data: &[u8], brs: bool) -> Result<Self, FrameError> {
        if len_to_dlc(data.len()).is_none() {
            return Err(FrameError::BadLength {
                len: data.len(),
                fd: true,
            });
        }
        Ok(Self::build(id, data, true, brs))
    }

    /// A classic remote frame asking for `dlc` bytes.
    pub fn remote(id: CanId, dlc: u8) -> Result<Self, FrameError> {
        if usize::from(dlc) > CAN_MAX_LEN {
            return Err(FrameError::BadLength {
                len: usize::from(dlc),
                fd: false,
            });
        }
        let mut f = Self::build(id, &[], false, false);
        f.len = dlc;
        f.rtr = true;
        Ok(f)
    }

    fn build(id: CanId, data: &[u8], fd: bool, brs: bool) -> Self {
        let mut d = [0u8; CANFD_MAX_LEN];
        d[..data.len()].copy_from_slice(data);
        CanFrame {
            id,
            len: data.len() as u8,
            data: d,
            fd,
            brs: brs && fd,
            esi: false,
            rtr: false,
        }
    }

    /// The identifier.
    #[inline]
    pub fn id(&self) -> CanId {
        self.id
    }
    /// Payload bytes (empty for remote frames).
    #[inline]
    pub fn data(&self) -> &[u8] {
        if self.rtr {
            &[]
        } else {
            &self.data[..usize::from(self.len)]
        }
    }
    /// Mutable payload bytes.
    #[inline]
    pub fn data_mut(&mut self) -> &mut [u8] {
        let n = if self.rtr { 0 } else { usize::from(self.len) };
        &mut self.data[..n]
    }
    /// Payload length in bytes (for remote frames: the requested DLC).
    #[inline]
    pub fn len(&self) -> usize {
        usize::from(self.len)
    }
    /// True when the payload is empty.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// True for CAN FD frames.
    #[inline]
    pub fn is_fd(&self) -> bool {
        self.fd
    }
    /// Bit rate switch (FD only).
    pub fn brs(&self) -> bool {
        self.brs
    }
    /// Error state indicator (FD only).
    pub fn esi(&self) -> bool {
        self.esi
    }
    /// Set the error state indicator (FD frames only; ignored on classic frames).
    pub fn set_esi(&mut self, esi: bool) {
        self.esi = esi && self.fd;
    }
    /// True for remote (RTR) frames.
    pub fn is_remote(&self) -> bool {
        self.rtr
    }

    /// The kernel's layout: 16 bytes `can_frame` for classic frames, 72 bytes `canfd_frame`
    /// for FD frames. Returns the number of bytes written into `out`.
    pub fn to_kernel_bytes(&self, out: &mut [u8; CANFD_MTU]) -> usize {
        out.fill(0);
        let mut word = self.id.kernel_word();
        if self.rtr {
            word |= CAN_RTR_FLAG;
        }
        out[0..4].copy_from_slice(&word.to_ne_bytes());
        out[4] = self.len;
        if self.fd {
            let mut flags = CANFD_FDF;
            if self.brs {
                flags |= CANFD_BRS;
            }
            if self.esi {
                flags |= CANFD_ESI;
            }
            out[5] = flags;
            out[8..8 + self.len()].copy_from_slice(self.data());
            CANFD_MTU
        } else {
            out[8..8 + self.data().len()].copy_from_slice(self.data());
            CAN_MTU
        }
    }

    /// Parse the kernel's layout (16 bytes: classic, 72 bytes: FD). Error frames
    /// (`CAN_ERR_FLAG`) are returned as [`KernelFrame::Error`].
    pub fn from_kernel_bytes(bytes: &[u8]) -> Result<KernelFrame, FrameError> {
        let fd = match bytes.len() {
            CAN_MTU => false,
            CANFD_MTU => true,
            n => return Err(FrameError::BadMtu(n)),
        };
        let word = u32::from_ne_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
        let len = usize::from(bytes[4]);
        if word & CAN_ERR_FLAG != 0 {
            let mut data = [0u8; 8];
            data.copy_from_slice(&bytes[8..16]);
            return Ok(KernelFrame::Error {
                class: word & CAN_EFF_MASK,
                data,
            });
        }
        let id = if word & CAN_EFF_FLAG != 0 {
            CanId::Extended(word & CAN_EFF_MASK)
        } else {
            CanId::standard((word & CAN_SFF_MASK) as u16)?
        };
        if fd {
            let flags = bytes[5];
            let mut f = CanFrame::fd(
                id,
                bytes
                    .get(8..8 + len)
                    .ok_or(FrameError::BadLength { len, fd })?,
                flags & CANFD_BRS != 0,
            )?;
            f.esi = flags & CANFD_ESI != 0;
            Ok(KernelFrame::Data(f))
        } else if word & CAN_RTR_FLAG != 0 {
            Ok(KernelFrame::Data(CanFrame::remote(id, len.min(8) as u8)?))
        } else {
            if len > CAN_MAX_LEN {
                return Err(FrameError::BadLength { len, fd });
            }
            Ok(KernelFrame::Data(CanFrame::classic(
                id,
                &bytes[8..8 + len],
            )?))
        }
    }
}

/// What a kernel-layout buffer holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelFrame {
    /// A data or remote frame.
    Data(CanFrame),
    /// An error frame: the error class bits of `can_id` and the 8 detail bytes
    /// (see the kernel's `include/uapi/linux/can/error.h`).
    Error {
        /// Error class (`CAN_ERR_*` bits of `can_id`, without `CAN_ERR_FLAG`).
        class: u32,
        /// Error detail bytes.
        data: [u8; 8],
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_layout_roundtrip_classic_and_fd() {
        let f = CanFrame::classic(CanId::Standard(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap();
        let mut buf = [0u8; CANFD_MTU];
        let n = f.to_kernel_bytes(&mut buf);
        assert_eq!(n, 16);
        // can_id in host order, len, then data at offset 8 (the kernel's struct can_frame).
        assert_eq!(u32::from_ne_bytes(buf[0..4].try_into().unwrap()), 0x123);
        assert_eq!(buf[4], 4);
        assert_eq!(&buf[8..12], &[0xDE, 0xAD, 0xBE, 0xEF]);
        assert_eq!(
            CanFrame::from_kernel_bytes(&buf[..n]).unwrap(),
            KernelFrame::Data(f)
        );

        let g = CanFrame::fd(CanId::Extended(0x1234567), &[7u8; 12], true).unwrap();
        let n = g.to_kernel_bytes(&mut buf);
        assert_eq!(n, 72);
        assert_eq!(
            u32::from_ne_bytes(buf[0..4].try_into().unwrap()),
            0x8123_4567
        );
        assert_eq!(buf[5], CANFD_FDF | CANFD_BRS);
        assert_eq!(
            CanFrame::from_kernel_bytes(&buf[..n]).unwrap(),
            KernelFrame::Data(g)
        );
    }

    #[test]
    fn invalid_lengths_are_errors() {
        assert!(CanFrame::classic(CanId::Standard(1), &[0; 9]).is_err());
        assert!(CanFrame::fd(CanId::Standard(1), &[0; 9], false).is_err());
        assert!(CanFrame::fd(CanId::Standard(1), &[0; 12], false).is_ok());
        assert!(CanId::standard(0x800).is_err());
        assert!(CanId::extended(0x2000_0000).is_err());
        assert!(CanFrame::from_kernel_bytes(&[0u8; 20]).is_err());
        let mut bad = [0u8; 16];
        bad[4] = 9;
        assert!(CanFrame::from_kernel_bytes(&bad).is_err());
    }
}
