//! `local:NAME`: an embedded userspace CAN bus between processes on one host. No root, no
//! daemon, no network.
//!
//! A bus is a directory (mode 0700, owned by the user) under `$XDG_RUNTIME_DIR/amb-hil/` or
//! `/tmp/amb-hil-<uid>/`. Each node binds one Unix datagram socket `<node-id>.sock` in it and
//! sends every frame to every other node's socket. A datagram is a 24-byte header (magic
//! `AMB1`, sender id, sequence number, send time) followed by the kernel's own `can_frame`
//! (16 B) or `canfd_frame` (72 B), so this transport and SocketCAN carry identical frame
//! bytes.
//!
//! Guarantees: a node receives every other node's frames in the order they were sent (Unix
//! datagram sockets are FIFO per sender); sending never blocks — a receiver whose queue is
//! full (the kernel's `net.unix.max_dgram_qlen`, 512 datagrams by default) loses the frame,
//! the sender counts it in `tx_dropped` and the receiver sees the sequence gap as a
//! [`BusEvent::Missed`]; a node that died (socket refused) is dropped and its file removed;
//! buses of different names share nothing.

use std::collections::{HashMap, VecDeque};
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant, SystemTime};

use tokio::net::UnixDatagram;

use super::{now_ns, BusError, BusEvent, BusItem, BusOptions, BusStats, Received};
use crate::frame::{CanFrame, KernelFrame, CANFD_MTU};

const MAGIC: &[u8; 4] = b"AMB1";
const HEADER: usize = 24;
/// Rescan the directory at least this often even when its mtime did not change.
const RESCAN: Duration = Duration::from_millis(200);

static NODE_COUNTER: AtomicU32 = AtomicU32::new(0);

/// The directory that holds all local buses of this user.
pub fn base_dir() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR") {
        Some(x) if Path::new(&x).is_dir() => Path::new(&x).join("amb-hil"),
        _ => PathBuf::from(format!("/tmp/amb-hil-{}", unsafe { libc::getuid() })),
    }
}

/// Create (or check) a private directory: a real directory, owned by us, mode 0700.
fn private_dir(path: &Path) -> Result<(), BusError> {
    let derr = |why: String| BusError::Directory {
        path: path.display().to_string(),
        why,
    };
    match std::fs::DirBuilder::new().mode(0o700).create(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(derr(e.to_string())),
    }
    let md = std::fs::symlink_metadata(path).map_err(|e| derr(e.to_string()))?;
    if !md.file_type().is_dir() {
        return Err(derr("exists and is not a directory".into()));
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    if md.uid() != uid {
        return Err(derr(format!(
            "owned by uid {}, not by us (uid {uid})",
            md.uid()
        )));
    }
    if md.permissions().mode() & 0o077 != 0 {
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o700))
            .map_err(|e| derr(format!("cannot make it private: {e}")))?;
    }
    Ok(())
}

struct Peer {
    path: PathBuf,
}

/// A node on a local bus.
pub struct LocalBus {
    name: String,
    dir: PathBuf,
    path: PathBuf,
    sock: UnixDatagram,
    node_id: u32,
    seq: u64,
    peers: Vec<Peer>,
    dir_mtime: Option<SystemTime>,
    last_scan: Instant,
    opts: BusOptions,
    pending: VecDeque<BusItem>,
    rx_seq: HashMap<u32, u64>,
    stats: BusStats,
    dgram: [u8; HEADER + CANFD_MTU],
    rbuf: [u8; HEADER + CANFD_MTU + 8],
}

impl LocalBus {
    /// Join (creating if needed) the local bus `name`. Needs a tokio runtime.
    pub fn open(name: &str, opts: BusOptions) -> Result<LocalBus, BusError> {
        Self::open_in(&base_dir(), name, opts)
    }

    /// Join a local bus under an explicit base directory (tests).
    pub fn open_in(base: &Path, name: &str, opts: BusOptions) -> Result<LocalBus, BusError> {
        private_dir(base)?;
        let dir = base.join(name);
        private_dir(&dir)?;
        let io = |err: std::io::Error| BusError::Io {
            bus: format!("local:{name}"),
            err,
        };
        let pid = std::process::id();
        let (sock, path, node_id) = loop {
            let n = NODE_COUNTER.fetch_add(1, Ordering::Relaxed);
            let node_id = pid.wrapping_mul(4096).wrapping_add(n);
            let path = dir.join(format!("{node_id:08x}.sock"));
            match UnixDatagram::bind(&path) {
                Ok(s) => break (s, path, node_id),
                Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => {
                    // A file of a dead node with the same id: remove it if nobody listens.
                    let probe = std::os::unix::net::UnixDatagram::unbound().map_err(io)?;
                    if probe.connect(&path).is_err() {
                        let _ = std::fs::remove_file(&path);
                    }
                    if n > 1_000_000 {
                        return Err(io(e));
                    }
                }
                Err(e) => return Err(io(e)),
            }
        };
        let mut bus = LocalBus {
            name: name.to_string(),
            dir,
            path,
            sock,
            node_id,
            seq: 0,
            peers: Vec::new(),
            dir_mtime: None,
            last_scan: Instant::now() - RESCAN * 2,
            opts,
            pending: VecDeque::new(),
            rx_seq: HashMap::new(),
            stats: BusStats::default(),
            dgram: [0; HEADER + CANFD_MTU],
            rbuf: [0; HEADER + CANFD_MTU + 8],
        };
        bus.dgram[0..4].copy_from_slice(MAGIC);
        bus.dgram[4..8].copy_from_slice(&node_id.to_le_bytes());
        bus.refresh_peers(true);
        Ok(bus)
    }

    /// The bus name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// This node's id (as other nodes see it in [`BusEvent::Missed`]).
    pub fn node_id(&self) -> u32 {
        self.node_id
    }

    /// Number of other nodes currently known.
    pub fn peer_count(&mut self) -> usize {
        self.refresh_peers(true);
        self.peers.len()
    }

    /// Counters.
    pub fn stats(&self) -> BusStats {
        self.stats
    }

    fn refresh_peers(&mut self, force: bool) {
        let mtime = std::fs::metadata(&self.dir).and_then(|m| m.modified()).ok();
        if !force && mtime == self.dir_mtime && self.last_scan.elapsed() < RESCAN {
            return;
        }
        self.dir_mtime = mtime;
        self.last_scan = Instant::now();
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return;
        };
        let mut peers: Vec<Peer> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "sock") && *p != self.path)
            .map(|path| Peer { path })
            .collect();
        peers.sort_by(|a, b| a.path.cmp(&b.path));
        self.peers = peers;
    }

    /// Send a frame to every other node (and to ourselves with `receive_own`).
    pub fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        self.refresh_peers(false);
        let ts = now_ns();
        self.dgram[8..16].copy_from_slice(&self.seq.to_le_bytes());
        self.dgram[16..24].copy_from_slice(&ts.to_le_bytes());
        let mut kbuf = [0u8; CANFD_MTU];
        let n = frame.to_kernel_bytes(&mut kbuf);
        self.dgram[HEADER..HEADER + n].copy_from_slice(&kbuf[..n]);
        let len = HEADER + n;
        self.seq += 1;
        let mut i = 0;
        while i < self.peers.len() {
            match self
                .sock
                .try_send_to(&self.dgram[..len], &self.peers[i].path)
            {
                Ok(_) => i += 1,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    self.stats.tx_dropped += 1;
                    i += 1;
                }
                Err(e)
                    if e.kind() == std::io::ErrorKind::ConnectionRefused
                        || e.kind() == std::io::ErrorKind::NotFound =>
                {
                    let dead = self.peers.remove(i);
                    if e.kind() == std::io::ErrorKind::ConnectionRefused {
                        let _ = std::fs::remove_file(&dead.path);
                    }
                    self.stats.peers_removed += 1;
                }
                Err(err) => {
                    return Err(BusError::Io {
                        bus: format!("local:{}", self.name),
                        err,
                    })
                }
            }
        }
        self.stats.tx_frames += 1;
        if self.opts.receive_own && self.passes(frame) {
            self.pending.push_back(BusItem::Frame(Received {
                frame: *frame,
                timestamp_ns: ts,
                own: true,
            }));
        }
        Ok(())
    }

    fn passes(&self, frame: &CanFrame) -> bool {
        self.opts.filters.is_empty() || self.opts.filters.iter().any(|f| f.matches(frame))
    }

    /// Parse one datagram of `n` bytes in `rbuf` into `pending` (a gap event before its frame).
    fn take(&mut self, n: usize) {
        let d = &self.rbuf[..n];
        if n < HEADER || &d[0..4] != MAGIC {
            self.stats.rx_malformed += 1;
            return;
        }
        let word = |r: std::ops::Range<usize>| {
            d[r].iter()
                .rev()
                .fold(0u64, |a, &b| (a << 8) | u64::from(b))
        };
        let sender = word(4..8) as u32;
        let seq = word(8..16);
        let ts = word(16..24);
        let frame = match CanFrame::from_kernel_bytes(&d[HEADER..]) {
            Ok(KernelFrame::Data(f)) => f,
            Ok(KernelFrame::Error { class, data }) => {
                self.pending.push_back(BusItem::Event(BusEvent::ErrorFrame {
                    class,
                    data,
                    timestamp_ns: ts,
                }));
                return;
            }
            Err(_) => {
                self.stats.rx_malformed += 1;
                return;
            }
        };
        if let Some(prev) = self.rx_seq.insert(sender, seq) {
            if seq > prev + 1 {
                let missed = seq - prev - 1;
                self.stats.rx_missed += missed;
                self.pending.push_back(BusItem::Event(BusEvent::Missed {
                    sender,
                    frames: missed,
                }));
            }
        }
        if self.passes(&frame) {
            self.stats.rx_frames += 1;
            self.pending.push_back(BusItem::Frame(Received {
                frame,
                timestamp_ns: ts,
                own: false,
            }));
        }
    }

    /// Receive the next frame or event.
    pub async fn recv(&mut self) -> Result<BusItem, BusError> {
        loop {
            if let Some(it) = self.pending.pop_front() {
                return Ok(it);
            }
            let n = self
                .sock
                .recv(&mut self.rbuf)
                .await
                .map_err(|err| BusError::Io {
                    bus: format!("local:{}", self.name),
                    err,
                })?;
            self.take(n);
        }
    }

    /// Receive without waiting.
    pub fn try_recv(&mut self) -> Result<Option<BusItem>, BusError> {
        loop {
            if let Some(it) = self.pending.pop_front() {
                return Ok(Some(it));
            }
            match self.sock.try_recv(&mut self.rbuf) {
                Ok(n) => self.take(n),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(None),
                Err(err) => {
                    return Err(BusError::Io {
                        bus: format!("local:{}", self.name),
                        err,
                    })
                }
            }
        }
    }
}

impl Drop for LocalBus {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}
