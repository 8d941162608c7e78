//! Bus transports behind one async interface, chosen by one string used everywhere (CLI and
//! TOML): `local:NAME` (the embedded userspace bus over shared memory, the default),
//! `local-sock:NAME` (the same bus over Unix sockets, the transport before shared memory, kept
//! for comparison) or `socketcan:IFACE` (kernel SocketCAN: `vcan0`, `can0`).

pub mod local;
mod rx;
pub mod shm;
#[cfg(target_os = "linux")]
pub mod socketcan;

use std::fmt;
use std::str::FromStr;
use std::time::{SystemTime, UNIX_EPOCH};

use thiserror::Error;

use crate::frame::CanFrame;

/// Longest bus name `BusSpec` accepts (a `local:` name must also fit a socket path:
/// [`local::max_name_len`]).
pub const MAX_NAME_LEN: usize = 64;

/// Whether `c` may appear in a bus name (which must not start with '.' either: no hidden or
/// `..` directories).
pub fn name_byte_ok(c: u8) -> bool {
    c.is_ascii_alphanumeric() || b"-_.".contains(&c)
}

/// Which bus to join.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum BusSpec {
    /// The embedded userspace bus of that name (per user, per host), over shared memory.
    Local(String),
    /// The embedded userspace bus of that name over Unix sockets (`local-sock:`).
    LocalSock(String),
    /// A kernel SocketCAN interface.
    SocketCan(String),
}

impl FromStr for BusSpec {
    type Err = BusError;
    fn from_str(s: &str) -> Result<Self, BusError> {
        let bad = |why: &str| BusError::BadSpec {
            spec: s.to_string(),
            why: why.to_string(),
        };
        let (kind, name) = s
            .split_once(':')
            .ok_or_else(|| bad("expected 'local:NAME', 'local-sock:NAME' or 'socketcan:IFACE'"))?;
        let valid = !name.is_empty()
            && name.len() <= MAX_NAME_LEN
            && name.bytes().all(name_byte_ok)
            && !name.starts_with('.');
        if !valid {
            return Err(bad(
                "the name must be 1-64 characters of A-Z a-z 0-9 - _ . (not starting with '.')",
            ));
        }
        match kind {
            "local" => Ok(BusSpec::Local(name.to_string())),
            "local-sock" => Ok(BusSpec::LocalSock(name.to_string())),
            "socketcan" => {
                if name.len() > 15 {
                    return Err(bad("interface names have at most 15 characters"));
                }
                Ok(BusSpec::SocketCan(name.to_string()))
            }
            _ => Err(bad(
                "unknown transport (expected 'local', 'local-sock' or 'socketcan')",
            )),
        }
    }
}

impl fmt::Display for BusSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BusSpec::Local(n) => write!(f, "local:{n}"),
            BusSpec::LocalSock(n) => write!(f, "local-sock:{n}"),
            BusSpec::SocketCan(n) => write!(f, "socketcan:{n}"),
        }
    }
}

impl BusSpec {
    /// The interface name used in candump logs: the SocketCAN interface, or the local bus name.
    pub fn iface_name(&self) -> &str {
        match self {
            BusSpec::Local(n) | BusSpec::LocalSock(n) | BusSpec::SocketCan(n) => n,
        }
    }
}

impl<'de> serde::Deserialize<'de> for BusSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl serde::Serialize for BusSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// A receive filter with the kernel's semantics: a frame passes when
/// `(frame_word & mask) == (id & mask)`, where words carry the EFF flag (bit 31) for 29-bit ids.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Filter {
    /// Identifier word (with `0x8000_0000` for extended ids).
    pub id: u32,
    /// Mask word.
    pub mask: u32,
}

impl Filter {
    /// Exactly one standard id.
    pub fn standard(id: u16) -> Self {
        Filter {
            id: u32::from(id),
            mask: 0x8000_07FF,
        }
    }
    /// Exactly one extended id.
    pub fn extended(id: u32) -> Self {
        Filter {
            id: id | 0x8000_0000,
            mask: 0x9FFF_FFFF,
        }
    }
    /// Whether a frame passes this filter.
    pub fn matches(&self, frame: &CanFrame) -> bool {
        (frame.id().kernel_word() & self.mask) == (self.id & self.mask)
    }
}

/// How long plant and controller spin on `local:` before they sleep in a lockstep run
/// ([`BusOptions::spin`]): the other side answers within its compute time (tens of µs), and a
/// sleep costs a wake-up of tens of µs on a VM. Measured in `hil bench` (README).
pub const LOCKSTEP_SPIN: std::time::Duration = std::time::Duration::from_micros(200);

/// How to join a bus.
#[derive(Clone, Debug)]
pub struct BusOptions {
    /// Receive our own frames too (SocketCAN's `CAN_RAW_RECV_OWN_MSGS`), marked as own.
    pub receive_own: bool,
    /// Receive filters; empty means everything.
    pub filters: Vec<Filter>,
    /// Receive error frames and bus-state events (SocketCAN); always on for `local:`.
    pub error_frames: bool,
    /// `local:` only: how long `recv` polls the rings before it sleeps. Worth it where an
    /// answer comes within microseconds (the lockstep handoff between plant and controller);
    /// zero (the default) sleeps at once, which costs a wake-up of tens of µs per sleep.
    pub spin: std::time::Duration,
    /// `local:` only: this node is a player (`amb-can play`). Before each frame it waits until
    /// every reading node has room for it in this node's ring, so a slow reader slows the
    /// player down instead of losing frames; and it reads nothing itself, so two players never
    /// wait for each other. Off (the default) a sender never waits, as on a real CAN bus.
    pub pace_to_readers: bool,
    /// `local:` only: deliver a frame only once every frame that can have caused it has been
    /// read, so that frames of several senders come in an order that respects cause and
    /// effect (a recorder's): a frame is held until every other sender's ring has been read
    /// past its send time, or read [`CAUSAL_MARGIN`] after it, and until the next look at
    /// the sockets after it was read (every 1 ms: so that a node that joined a moment ago
    /// is known and waited for). Off (the default) frames come as soon as they are read,
    /// merged by send time within each read.
    pub causal_order: bool,
}

/// How far two cores' clocks may disagree, at most, for [`BusOptions::causal_order`]: a
/// frame is surely visible in its ring to a read this long after its send time.
pub const CAUSAL_MARGIN: std::time::Duration = std::time::Duration::from_millis(1);

impl Default for BusOptions {
    fn default() -> Self {
        BusOptions {
            receive_own: false,
            filters: Vec::new(),
            error_frames: true,
            spin: std::time::Duration::ZERO,
            pace_to_readers: false,
            causal_order: false,
        }
    }
}

/// A received frame with its receive timestamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Received {
    /// The frame.
    pub frame: CanFrame,
    /// Receive time, nanoseconds since the Unix epoch (kernel timestamp on SocketCAN; the
    /// moment the sender put it on the bus for `local:`).
    pub timestamp_ns: u64,
    /// True when this node sent the frame itself (only with `receive_own`).
    pub own: bool,
}

/// Something that happened on the bus other than a data frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BusEvent {
    /// An error frame (class bits and detail bytes as in the kernel's `can/error.h`).
    ErrorFrame {
        /// Error class bits.
        class: u32,
        /// Detail bytes.
        data: [u8; 8],
        /// Timestamp, ns since the epoch.
        timestamp_ns: u64,
    },
    /// The controller went bus-off.
    BusOff,
    /// The controller restarted after bus-off.
    Restarted,
    /// Frames from a sender that this node missed (its queue was full): counted by sequence.
    Missed {
        /// Sending node's id.
        sender: u32,
        /// Frames missed.
        frames: u64,
    },
}

impl std::fmt::Display for BusEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self {
            BusEvent::ErrorFrame { class, data, .. } => {
                write!(f, "error frame, class 0x{class:08X}, data ")?;
                data.iter().try_for_each(|b| write!(f, "{b:02X}"))
            }
            BusEvent::BusOff => f.write_str("bus-off"),
            BusEvent::Restarted => f.write_str("restarted after bus-off"),
            BusEvent::Missed { sender, frames } => {
                write!(f, "missed {frames} frames from node {sender:08x}")
            }
        }
    }
}

/// What `recv` returns.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BusItem {
    /// A data or remote frame.
    Frame(Received),
    /// A bus event.
    Event(BusEvent),
}

/// Counters every transport keeps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct BusStats {
    /// Frames sent.
    pub tx_frames: u64,
    /// Frames received (after filters).
    pub rx_frames: u64,
    /// Frames not delivered to a peer because its queue was full (sender side).
    pub tx_dropped: u64,
    /// Frames this node missed, found by sequence gaps (receiver side).
    pub rx_missed: u64,
    /// Datagrams or frames received that could not be parsed.
    pub rx_malformed: u64,
    /// Peers found dead and removed.
    pub peers_removed: u64,
}

/// Bus errors.
#[derive(Debug, Error)]
pub enum BusError {
    /// A bus string that is not `local:NAME` or `socketcan:IFACE`.
    #[error("bad bus '{spec}': {why}")]
    BadSpec {
        /// The string.
        spec: String,
        /// Why.
        why: String,
    },
    /// The local bus directory is unsafe or unusable.
    #[error("local bus directory {path}: {why}")]
    Directory {
        /// Path.
        path: String,
        /// Why.
        why: String,
    },
    /// An I/O error on the named bus.
    #[error("bus {bus}: {err}")]
    Io {
        /// Bus string.
        bus: String,
        /// Error.
        err: std::io::Error,
    },
    /// SocketCAN is not available on this platform.
    #[error("bus {0}: SocketCAN is only available on Linux")]
    Unsupported(String),
}

/// Nanoseconds since the Unix epoch, now.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// A joined bus.
pub enum Bus {
    /// The embedded userspace bus over shared memory.
    Local(Box<shm::ShmBus>),
    /// The embedded userspace bus over Unix sockets.
    LocalSock(Box<local::LocalBus>),
    /// Kernel SocketCAN.
    #[cfg(target_os = "linux")]
    SocketCan(socketcan::SocketCanBus),
}

impl Bus {
    /// Join the bus named by `spec`. Must be called inside a tokio runtime.
    pub async fn open(spec: &BusSpec, opts: BusOptions) -> Result<Bus, BusError> {
        match spec {
            BusSpec::Local(name) => Ok(Bus::Local(Box::new(shm::ShmBus::open(name, opts)?))),
            BusSpec::LocalSock(name) => {
                Ok(Bus::LocalSock(Box::new(local::LocalBus::open(name, opts)?)))
            }
            #[cfg(target_os = "linux")]
            BusSpec::SocketCan(iface) => {
                Ok(Bus::SocketCan(socketcan::SocketCanBus::open(iface, opts)?))
            }
            #[cfg(not(target_os = "linux"))]
            BusSpec::SocketCan(_) => Err(BusError::Unsupported(spec.to_string())),
        }
    }

    /// Send a frame. Never blocks on a slow receiver (a full peer drops and counts), except
    /// on `local:` with [`BusOptions::pace_to_readers`], which waits for room in every reader.
    pub async fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        match self {
            Bus::Local(b) => {
                b.wait_for_readers().await?;
                b.send(frame)
            }
            Bus::LocalSock(b) => b.send(frame),
            #[cfg(target_os = "linux")]
            Bus::SocketCan(b) => b.send(frame).await,
        }
    }

    /// Send frames in their order as one batch: on `local:` published together (a reader sees
    /// all or none of them, and is woken once); elsewhere one after the other, as [`Bus::send`].
    pub async fn send_all(&mut self, frames: &[CanFrame]) -> Result<(), BusError> {
        match self {
            Bus::Local(b) if !b.paces() => b.send_all(frames),
            _ => {
                for f in frames {
                    self.send(f).await?;
                }
                Ok(())
            }
        }
    }

    /// Receive the next frame or event.
    pub async fn recv(&mut self) -> Result<BusItem, BusError> {
        match self {
            Bus::Local(b) => b.recv().await,
            Bus::LocalSock(b) => b.recv().await,
            #[cfg(target_os = "linux")]
            Bus::SocketCan(b) => b.recv().await,
        }
    }

    /// Whether frames that were read are held back by [`BusOptions::causal_order`] (they come
    /// once the other senders' rings are read past them, within [`CAUSAL_MARGIN`], at the
    /// next look at the sockets, every 1 ms).
    pub fn held(&self) -> bool {
        match self {
            Bus::Local(b) => b.held(),
            _ => false,
        }
    }

    /// Receive without waiting: `None` when nothing is queued.
    pub fn try_recv(&mut self) -> Result<Option<BusItem>, BusError> {
        match self {
            Bus::Local(b) => b.try_recv(),
            Bus::LocalSock(b) => b.try_recv(),
            #[cfg(target_os = "linux")]
            Bus::SocketCan(b) => b.try_recv(),
        }
    }

    /// Counters.
    pub fn stats(&self) -> BusStats {
        match self {
            Bus::Local(b) => b.stats(),
            Bus::LocalSock(b) => b.stats(),
            #[cfg(target_os = "linux")]
            Bus::SocketCan(b) => b.stats(),
        }
    }

    /// The spec this bus was opened with.
    pub fn spec(&self) -> BusSpec {
        match self {
            Bus::Local(b) => BusSpec::Local(b.name().to_string()),
            Bus::LocalSock(b) => BusSpec::LocalSock(b.name().to_string()),
            #[cfg(target_os = "linux")]
            Bus::SocketCan(b) => BusSpec::SocketCan(b.iface().to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::CanId;

    #[test]
    fn spec_strings() {
        assert_eq!(
            "local:bench1".parse::<BusSpec>().unwrap(),
            BusSpec::Local("bench1".into())
        );
        assert_eq!(
            "socketcan:vcan0".parse::<BusSpec>().unwrap(),
            BusSpec::SocketCan("vcan0".into())
        );
        for bad in [
            "vcan0",
            "tcp:x",
            "local:",
            "local:../x",
            "local:a/b",
            "socketcan:averyveryverylongname",
        ] {
            let e = bad.parse::<BusSpec>().unwrap_err();
            assert!(e.to_string().contains(bad), "{e}");
        }
        assert_eq!(BusSpec::Local("x".into()).to_string(), "local:x");
        assert_eq!(
            "local-sock:x".parse::<BusSpec>().unwrap(),
            BusSpec::LocalSock("x".into())
        );
        assert_eq!(BusSpec::LocalSock("x".into()).to_string(), "local-sock:x");
    }

    #[test]
    fn kernel_filter_semantics() {
        let std = CanFrame::classic(CanId::Standard(0x123), &[]).unwrap();
        let ext = CanFrame::classic(CanId::Extended(0x123), &[]).unwrap();
        assert!(Filter::standard(0x123).matches(&std));
        assert!(!Filter::standard(0x123).matches(&ext));
        assert!(Filter::extended(0x123).matches(&ext));
        let range = Filter {
            id: 0x100,
            mask: 0x700,
        };
        assert!(range.matches(&std));
        assert!(
            range.matches(&ext),
            "no EFF bit in mask: both formats pass, as in the kernel"
        );
    }
}
