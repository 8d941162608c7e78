//! `socketcan:IFACE`: kernel SocketCAN through the `socketcan` crate (tokio), CAN FD on,
//! kernel receive timestamps (`SO_TIMESTAMPNS`), kernel-side filters, error frames as
//! [`BusEvent`]s.

use socketcan::{
    tokio::CanFdSocket, CanAnyFrame, CanDataFrame, CanFdFrame, CanFilter, CanRemoteFrame,
    EmbeddedFrame, ExtendedId, Id, SocketOptions, StandardId,
};

use super::{BusError, BusEvent, BusItem, BusOptions, BusStats, Received};
use crate::frame::{CanFrame, CanId};

/// Kernel error class bits (`include/uapi/linux/can/error.h`).
const CAN_ERR_BUSOFF: u32 = 0x0000_0040;
const CAN_ERR_RESTARTED: u32 = 0x0000_0100;

/// A node on a SocketCAN interface.
pub struct SocketCanBus {
    iface: String,
    sock: CanFdSocket,
    stats: BusStats,
}

fn to_socketcan(frame: &CanFrame) -> Option<CanAnyFrame> {
    let id: Id = match frame.id() {
        CanId::Standard(i) => Id::Standard(StandardId::new(i)?),
        CanId::Extended(i) => Id::Extended(ExtendedId::new(i)?),
    };
    if frame.is_fd() {
        let mut f = CanFdFrame::new(id, frame.data())?;
        f.set_brs(frame.brs());
        f.set_esi(frame.esi());
        Some(CanAnyFrame::Fd(f))
    } else if frame.is_remote() {
        Some(CanAnyFrame::Remote(CanRemoteFrame::new_remote(
            id,
            frame.len(),
        )?))
    } else {
        Some(CanAnyFrame::Normal(CanDataFrame::new(id, frame.data())?))
    }
}

fn our_id(id: Id) -> Result<CanId, crate::error::FrameError> {
    match id {
        Id::Standard(s) => CanId::standard(s.as_raw()),
        Id::Extended(e) => CanId::extended(e.as_raw()),
    }
}

impl SocketCanBus {
    /// Open a CAN FD raw socket on `iface`.
    pub fn open(iface: &str, opts: BusOptions) -> Result<SocketCanBus, BusError> {
        let io = |err: std::io::Error| BusError::Io {
            bus: format!("socketcan:{iface}"),
            err,
        };
        let sock = CanFdSocket::open(iface).map_err(io)?;
        if !opts.filters.is_empty() {
            let filters: Vec<CanFilter> = opts
                .filters
                .iter()
                .map(|f| CanFilter::new(f.id, f.mask))
                .collect();
            sock.set_filters(&filters).map_err(io)?;
        }
        sock.set_recv_own_msgs(opts.receive_own).map_err(io)?;
        if opts.error_frames {
            sock.set_error_filter_accept_all().map_err(io)?;
        }
        sock.set_recv_timestamp(true).map_err(io)?;
        Ok(SocketCanBus {
            iface: iface.to_string(),
            sock,
            stats: BusStats::default(),
        })
    }

    /// Interface name.
    pub fn iface(&self) -> &str {
        &self.iface
    }

    /// Counters.
    pub fn stats(&self) -> BusStats {
        self.stats
    }

    /// Send a frame; a full transmit queue waits for room (as the kernel socket does).
    pub async fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        let f = to_socketcan(frame).ok_or_else(|| BusError::Io {
            bus: format!("socketcan:{}", self.iface),
            err: std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("frame {frame:?} not representable"),
            ),
        })?;
        self.sock
            .write_frame(&f)
            .await
            .map_err(|err| BusError::Io {
                bus: format!("socketcan:{}", self.iface),
                err,
            })?;
        self.stats.tx_frames += 1;
        Ok(())
    }

    fn convert(&mut self, f: CanAnyFrame, ts: std::time::SystemTime) -> Option<BusItem> {
        let timestamp_ns = ts
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        let frame = match f {
            CanAnyFrame::Normal(d) => our_id(d.id())
                .ok()
                .and_then(|id| CanFrame::classic(id, d.data()).ok()),
            CanAnyFrame::Remote(r) => our_id(r.id())
                .ok()
                .and_then(|id| CanFrame::remote(id, r.dlc() as u8).ok()),
            CanAnyFrame::Fd(d) => our_id(d.id()).ok().and_then(|id| {
                let mut g = CanFrame::fd(id, d.data(), d.is_brs()).ok()?;
                g.set_esi(d.is_esi());
                Some(g)
            }),
            CanAnyFrame::Error(e) => {
                let class = e.error_bits();
                let mut data = [0u8; 8];
                let src = e.data();
                data[..src.len().min(8)].copy_from_slice(&src[..src.len().min(8)]);
                let ev = if class & CAN_ERR_BUSOFF != 0 {
                    BusEvent::BusOff
                } else if class & CAN_ERR_RESTARTED != 0 {
                    BusEvent::Restarted
                } else {
                    BusEvent::ErrorFrame {
                        class,
                        data,
                        timestamp_ns,
                    }
                };
                return Some(BusItem::Event(ev));
            }
        };
        match frame {
            Some(frame) => {
                self.stats.rx_frames += 1;
                Some(BusItem::Frame(Received {
                    frame,
                    timestamp_ns,
                    own: false,
                }))
            }
            None => {
                self.stats.rx_malformed += 1;
                None
            }
        }
    }

    /// Receive the next frame or event, with the kernel's receive timestamp.
    pub async fn recv(&mut self) -> Result<BusItem, BusError> {
        loop {
            let (f, ts) =
                self.sock
                    .read_frame_with_timestamp()
                    .await
                    .map_err(|err| BusError::Io {
                        bus: format!("socketcan:{}", self.iface),
                        err,
                    })?;
            if let Some(it) = self.convert(f, ts) {
                return Ok(it);
            }
        }
    }

    /// Receive without waiting (timestamp taken now: the non-blocking read path of the
    /// socketcan crate carries no kernel timestamp).
    pub fn try_recv(&mut self) -> Result<Option<BusItem>, BusError> {
        loop {
            match self.sock.try_read_frame() {
                Ok(f) => {
                    if let Some(it) = self.convert(f, std::time::SystemTime::now()) {
                        return Ok(Some(it));
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(None),
                Err(err) => {
                    return Err(BusError::Io {
                        bus: format!("socketcan:{}", self.iface),
                        err,
                    })
                }
            }
        }
    }
}
