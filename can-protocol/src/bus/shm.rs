//! `local:NAME`: the embedded userspace bus over shared memory — one single-writer ring per
//! node, read by every other node with its own cursor. No root, no daemon, no network, and no
//! system call on the path of a frame.
//!
//! A bus is a directory (mode 0700, owned by the user) under [`super::local::base_dir`] (the
//! same directory as the socket transport `local-sock:`; the two use different file names and
//! never see each other), removed by the last node to leave. In it each node has two files:
//! its ring `<node-id>.ring` (mode 0600) and a Unix `SOCK_SEQPACKET` socket `<node-id>.bell`.
//!
//! - **Ring**: a header and [`RING_SLOTS`] slots of 128 bytes. A slot holds the same packet
//!   that `local-sock:` sends — a 24-byte header (magic `AMB1`, sender id, sequence number, send
//!   time) and the kernel's own `can_frame` (16 B) or `canfd_frame` (72 B) — behind a stamp that
//!   makes it a seqlock: the writer marks the slot busy, writes it, stamps it with the sequence
//!   number and publishes the ring's head. A reader copies a slot and keeps it only when the
//!   stamp was the one it expected before and after the copy.
//! - **Joining**: a new node creates its ring, then its bell, then maps the rings of the nodes
//!   it finds in the directory, connects to their bells and sends each a hello (its node id, its
//!   ring's descriptor passed with `SCM_RIGHTS`); the node accepting the connection maps that
//!   ring. So each pair of nodes shares one connection, opened by the later one, and a node that
//!   joins, sends and leaves at once is still read: its ring travels with the hello, before its
//!   first frame, and outlives its file.
//! - **Doorbell**: a reader with nothing to read raises the `parked` word in its own ring's
//!   header and sleeps in epoll on its connections; a writer that finds a reader parked after
//!   publishing a frame clears the word and sends it one byte. A reader that keeps up is never
//!   woken by a system call, and one that sleeps is woken once.
//! - **Leaving, dying**: a closed connection (end of file, reset) means the peer is gone: its
//!   ring is read to the end, then let go. A bell that refuses connections is a dead node's
//!   leftover: the node that finds it removes it and its ring.
//!
//! Guarantees, the same as `local-sock:` except where said: a node receives every frame another
//! node sent after it joined, per sender in the order sent, merged across senders by send time
//! (among the frames of one poll); sending never blocks and never fails for a slow reader — a
//! reader that falls a whole ring behind loses the oldest frames and sees the gap as a
//! [`super::BusEvent::Missed`] (the sender does not wait, so its `tx_dropped` stays 0); buses of
//! different names share nothing.
//!
//! Players ([`BusOptions::pace_to_readers`], `amb-can play`) are the exception: every reading
//! node publishes, in its own ring's header, how far it has read each peer's ring (after each
//! poll, once the slots are copied), and a player waits before a frame that would overwrite a
//! slot some reader has not read. So a slow or stopped reader slows the player down and loses
//! nothing; a player reads nothing and publishes no cursor, so players never wait for each
//! other.
//!
//! Optional spinning ([`BusOptions::spin`]): a reader that expects an answer within
//! microseconds (the lockstep handoff between plant and controller) polls the rings for that
//! long before it parks, yielding the core between polls.

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::sync::atomic::{fence, AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::io::unix::AsyncFd;

use super::local::{
    accept_all, base_dir, bus_dir, connect_to, cvt, listen_at, private_dir, send_packet,
    wait_readable, Epoll, Rx, HEADER, MAGIC, NODE_COUNTER, PER_POLL, RESCAN,
};
use super::{now_ns, BusError, BusItem, BusOptions, BusStats};
use crate::frame::{CanFrame, CANFD_MTU};

/// Slots per ring: 16 384 frames, 2 MiB (a container's `/dev/shm` is often 64 MiB, and a
/// campaign with `-j 2` has six nodes). The plant of the paper scenario writes about 16 000
/// frames per simulated second: a second of simulated time, or about 90 ms of wall time at
/// 11× real time, that a reader may fall behind before it loses a frame. The recorder never
/// lags more than the runner's pace (50 ms simulated, about 800 frames).
pub const RING_SLOTS: u64 = 1 << 14;
const SLOT_BYTES: usize = 128;
/// Packet words per slot (24-byte header + the largest kernel frame, rounded up).
const SLOT_WORDS: usize = (HEADER + CANFD_MTU).div_ceil(8);
const RING_HEADER: usize = 2048;
const RING_MAGIC: u64 = u64::from_le_bytes(*b"AMBRING2");
/// Peers whose read cursors a node publishes in its ring's header (a bus has a handful of
/// nodes; beyond this many a player does not wait for this reader, see [`RingHeader`]).
const CURSORS: usize = 64;
/// The stamp of a slot being written.
const BUSY: u64 = u64::MAX;
/// Poll the sockets (new peers, doorbells, peers gone) at least this often while busy.
const SOCKET_POLL: Duration = Duration::from_millis(1);

/// The header of a ring, at the start of its file. Each word has its own cache line where two
/// processes write it.
#[repr(C)]
struct RingHeader {
    magic: AtomicU64,
    slots: AtomicU64,
    node_id: AtomicU64,
    _pad0: [u64; 5],
    /// Frames written so far (the next sequence number).
    head: AtomicU64,
    _pad1: [u64; 7],
    /// 1 while the ring's owner sleeps waiting for frames: a writer clears it and rings the
    /// owner's bell.
    parked: AtomicU32,
    /// 1 when the ring's owner reads the bus (every node but a player, see
    /// [`BusOptions::pace_to_readers`]).
    reader: AtomicU32,
    /// 1 when the owner reads more peers than [`CURSORS`]: a peer without an entry is then
    /// read without being published, and a player does not wait for this reader.
    cursors_full: AtomicU32,
    _pad2: [u32; 13],
    /// How far the owner has read each peer's ring: written by the owner only, after each
    /// poll; read by a player before it overwrites a slot.
    cursors: [Cursor; CURSORS],
}

/// One published read cursor: whose ring, and the next sequence number the owner will read.
#[repr(C)]
struct Cursor {
    /// The peer's node id + 1; 0 for a free entry.
    peer: AtomicU64,
    cursor: AtomicU64,
}

#[repr(C)]
struct Slot {
    /// Sequence number + 1 of the packet in the slot; [`BUSY`] while being written.
    stamp: AtomicU64,
    len: AtomicU64,
    words: [AtomicU64; SLOT_WORDS],
}

const _: () = assert!(std::mem::size_of::<RingHeader>() <= RING_HEADER);
const _: () = assert!(std::mem::size_of::<Slot>() <= SLOT_BYTES);

/// A ring mapped into this process (our own, or a peer's).
struct Ring {
    base: NonNull<u8>,
    len: usize,
}

// SAFETY: the mapping is shared memory accessed only through atomics.
unsafe impl Send for Ring {}

impl Ring {
    fn bytes(slots: u64) -> usize {
        RING_HEADER + slots as usize * SLOT_BYTES
    }

    /// Create our ring file (exclusive, 0600) and map it.
    fn create(path: &Path, node_id: u32) -> io::Result<(Ring, OwnedFd)> {
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)?;
        let len = Self::bytes(RING_SLOTS);
        // Allocated now, not on first touch: a full tmpfs fails the join with an error
        // instead of killing the writer with SIGBUS in the middle of a run.
        // SAFETY: posix_fallocate on our own fd.
        let r = unsafe { libc::posix_fallocate(f.as_raw_fd(), 0, len as libc::off_t) };
        if r != 0 {
            let _ = std::fs::remove_file(path);
            return Err(io::Error::from_raw_os_error(r));
        }
        let ring = Self::map(f.as_raw_fd(), len)?;
        let h = ring.header();
        h.slots.store(RING_SLOTS, Ordering::Relaxed);
        h.node_id.store(u64::from(node_id), Ordering::Relaxed);
        // Readers take a ring only once its magic is there.
        h.magic.store(RING_MAGIC, Ordering::Release);
        Ok((ring, OwnedFd::from(f)))
    }

    /// Map a peer's ring file found in the directory.
    fn open_path(path: &Path, node_id: u32) -> Option<Ring> {
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .ok()?;
        Self::open(&OwnedFd::from(f), node_id)
    }

    /// Map a peer's ring from the descriptor its hello carried; `None` unless it is a ring of
    /// this layout that belongs to `node_id`.
    fn open(fd: &OwnedFd, node_id: u32) -> Option<Ring> {
        // SAFETY: fstat into a zeroed stat buffer.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        // SAFETY: valid fd and buffer.
        cvt(unsafe { libc::fstat(fd.as_raw_fd(), &mut st) }).ok()?;
        let len = Self::bytes(RING_SLOTS);
        if st.st_size != len as libc::off_t {
            return None;
        }
        let ring = Self::map(fd.as_raw_fd(), len).ok()?;
        let h = ring.header();
        (h.magic.load(Ordering::Acquire) == RING_MAGIC
            && h.slots.load(Ordering::Relaxed) == RING_SLOTS
            && h.node_id.load(Ordering::Relaxed) == u64::from(node_id))
        .then_some(ring)
    }

    fn map(fd: RawFd, len: usize) -> io::Result<Ring> {
        // SAFETY: a fresh shared mapping of an fd we hold open; checked for failure below.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd,
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(io::Error::last_os_error());
        }
        Ok(Ring {
            base: NonNull::new(p.cast()).ok_or_else(|| io::Error::other("mmap returned null"))?,
            len,
        })
    }

    fn header(&self) -> &RingHeader {
        // SAFETY: the mapping is at least RING_HEADER bytes, page aligned, and RingHeader is
        // made of atomics (any bit pattern is valid).
        unsafe { &*self.base.as_ptr().cast::<RingHeader>() }
    }

    fn slot(&self, seq: u64) -> &Slot {
        let i = (seq % RING_SLOTS) as usize;
        // SAFETY: i < RING_SLOTS, so the slot lies inside the mapping; 128-byte aligned; atomics.
        unsafe {
            &*self
                .base
                .as_ptr()
                .add(RING_HEADER + i * SLOT_BYTES)
                .cast::<Slot>()
        }
    }

    /// Write packet `seq` (the single writer only).
    fn write(&self, seq: u64, packet: &[u8]) {
        let s = self.slot(seq);
        s.stamp.store(BUSY, Ordering::Relaxed);
        fence(Ordering::Release);
        let mut w = [0u8; SLOT_WORDS * 8];
        w[..packet.len()].copy_from_slice(packet);
        for (i, word) in s.words.iter().enumerate() {
            let mut b = [0u8; 8];
            b.copy_from_slice(&w[i * 8..i * 8 + 8]);
            word.store(u64::from_ne_bytes(b), Ordering::Relaxed);
        }
        s.len.store(packet.len() as u64, Ordering::Relaxed);
        s.stamp.store(seq + 1, Ordering::Release);
        self.header().head.store(seq + 1, Ordering::Release);
    }

    /// Copy packet `seq` into `out`: its length, or `None` when the slot no longer (or not
    /// yet) holds it.
    fn read(&self, seq: u64, out: &mut [u8; SLOT_WORDS * 8]) -> Option<usize> {
        let s = self.slot(seq);
        let s1 = s.stamp.load(Ordering::Acquire);
        if s1 != seq + 1 {
            return None;
        }
        let len = s.len.load(Ordering::Relaxed) as usize;
        for (i, word) in s.words.iter().enumerate() {
            out[i * 8..i * 8 + 8].copy_from_slice(&word.load(Ordering::Relaxed).to_ne_bytes());
        }
        fence(Ordering::Acquire);
        (s.stamp.load(Ordering::Relaxed) == s1 && len <= out.len()).then_some(len)
    }
}

impl Drop for Ring {
    fn drop(&mut self) {
        // SAFETY: unmapping exactly the mapping made in `map`; nothing borrows it any more.
        unsafe {
            libc::munmap(self.base.as_ptr().cast(), self.len);
        }
    }
}

/// Remove a node's files: its bell and, next to it, its ring.
fn remove_node_files(bell: &Path) {
    let _ = std::fs::remove_file(bell);
    let _ = std::fs::remove_file(bell.with_extension("ring"));
}

/// Hello packet: magic, then the sender's node id (its ring's fd rides along).
const HELLO: &[u8; 4] = b"AMBH";

/// Send our hello with our ring's descriptor.
fn send_hello(fd: RawFd, node_id: u32, ring: RawFd) -> io::Result<()> {
    let mut data = [0u8; 8];
    data[..4].copy_from_slice(HELLO);
    data[4..].copy_from_slice(&node_id.to_le_bytes());
    let mut iov = libc::iovec {
        iov_base: data.as_mut_ptr().cast(),
        iov_len: data.len(),
    };
    // Room for one descriptor, aligned for cmsghdr.
    let mut space = [0u64; 8];
    // SAFETY: CMSG_SPACE is a pure size computation.
    let clen = unsafe { libc::CMSG_SPACE(std::mem::size_of::<RawFd>() as u32) } as usize;
    // SAFETY: msghdr is plain old data; the pointers set below outlive the call.
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = space.as_mut_ptr().cast();
    msg.msg_controllen = clen as _;
    // SAFETY: the control buffer holds one cmsghdr with one fd (clen ≤ 64 bytes).
    unsafe {
        let c = libc::CMSG_FIRSTHDR(&msg);
        (*c).cmsg_level = libc::SOL_SOCKET;
        (*c).cmsg_type = libc::SCM_RIGHTS;
        (*c).cmsg_len = libc::CMSG_LEN(std::mem::size_of::<RawFd>() as u32) as _;
        std::ptr::write_unaligned(libc::CMSG_DATA(c).cast::<RawFd>(), ring);
    }
    // SAFETY: msg is fully initialised.
    let r = unsafe { libc::sendmsg(fd, &msg, libc::MSG_DONTWAIT | libc::MSG_NOSIGNAL) };
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(())
    }
}

/// Receive one packet; with any descriptor that came with it.
fn recv_msg(fd: RawFd, buf: &mut [u8]) -> io::Result<(usize, Option<OwnedFd>)> {
    let mut iov = libc::iovec {
        iov_base: buf.as_mut_ptr().cast(),
        iov_len: buf.len(),
    };
    let mut space = [0u64; 8];
    // SAFETY: msghdr is plain old data; the pointers set below outlive the call.
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = space.as_mut_ptr().cast();
    msg.msg_controllen = std::mem::size_of_val(&space) as _;
    // SAFETY: msg describes valid buffers.
    let r = unsafe { libc::recvmsg(fd, &mut msg, libc::MSG_DONTWAIT | libc::MSG_CMSG_CLOEXEC) };
    if r < 0 {
        return Err(io::Error::last_os_error());
    }
    let mut got = None;
    // SAFETY: walking the control messages the kernel wrote into our buffer.
    unsafe {
        let mut c = libc::CMSG_FIRSTHDR(&msg);
        while !c.is_null() {
            if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SCM_RIGHTS {
                let n = ((*c).cmsg_len as usize - libc::CMSG_LEN(0) as usize)
                    / std::mem::size_of::<RawFd>();
                for k in 0..n {
                    let f = std::ptr::read_unaligned(libc::CMSG_DATA(c).cast::<RawFd>().add(k));
                    let f = OwnedFd::from_raw_fd(f);
                    // Keep the first; any other descriptor is closed here.
                    if got.is_none() {
                        got = Some(f);
                    }
                }
            }
            c = libc::CMSG_NXTHDR(&msg, c);
        }
    }
    Ok((r as usize, got))
}

/// Another node, as this one knows it (from its hello).
struct Peer {
    id: u32,
    ring: Ring,
    /// Next sequence number to read from its ring.
    cursor: u64,
    /// Our entry for it in our ring's published cursors, if one was free.
    entry: Option<usize>,
}

/// A connection to another node (either of us may have opened it).
struct Conn {
    fd: OwnedFd,
    /// The node at the other end, once its hello came.
    peer: Option<u32>,
}

/// A node on a shared-memory local bus.
pub struct ShmBus {
    name: String,
    dir: PathBuf,
    /// Our bell; our ring is the file next to it (`.ring`).
    bell_path: PathBuf,
    listener: OwnedFd,
    epoll: AsyncFd<Epoll>,
    conns: Vec<Conn>,
    node_id: u32,
    seq: u64,
    ring: Ring,
    ring_fd: OwnedFd,
    peers: Vec<Peer>,
    last_socket_poll: Instant,
    /// [`BusOptions::pace_to_readers`].
    pace: bool,
    rx: Rx,
    packet: [u8; HEADER + CANFD_MTU],
    slot_buf: [u8; SLOT_WORDS * 8],
    rbuf: [u8; 64],
}

impl ShmBus {
    /// Join (creating if needed) the local bus `name`. Needs a tokio runtime.
    pub fn open(name: &str, opts: BusOptions) -> Result<ShmBus, BusError> {
        Self::open_in(&base_dir(), name, opts)
    }

    /// Join a local bus under an explicit base directory (tests).
    pub fn open_in(base: &Path, name: &str, opts: BusOptions) -> Result<ShmBus, BusError> {
        let dir = bus_dir(base, name)?;
        let io = |err: io::Error| BusError::Io {
            bus: format!("local:{name}"),
            err,
        };
        let pid = std::process::id();
        let mut recreated = 0;
        let (ring, ring_fd, listener, bell_path, node_id) = loop {
            let n = NODE_COUNTER.fetch_add(1, Ordering::Relaxed);
            if n > 1_000_000 {
                return Err(io(io::Error::from(io::ErrorKind::AddrInUse)));
            }
            let node_id = pid.wrapping_mul(4096).wrapping_add(n);
            let bell_path = dir.join(format!("{node_id:08x}.bell"));
            let ring_path = bell_path.with_extension("ring");
            // The ring first: a node that finds the bell finds a complete ring next to it.
            let (ring, ring_fd) = match Ring::create(&ring_path, node_id) {
                Ok(r) => r,
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
                    // A dead node's leftover with the same id: remove it if nobody listens.
                    if connect_to(&bell_path).is_err() {
                        remove_node_files(&bell_path);
                    }
                    continue;
                }
                Err(e) if e.kind() == io::ErrorKind::NotFound && recreated < 100 => {
                    // The bus's last node left between `private_dir` above and here, and
                    // removed the then empty directory (see Drop): create it again.
                    recreated += 1;
                    private_dir(&dir)?;
                    continue;
                }
                Err(e) => return Err(io(e)),
            };
            match listen_at(&bell_path) {
                Ok(l) => break (ring, ring_fd, l, bell_path, node_id),
                Err(e) => {
                    let _ = std::fs::remove_file(&ring_path);
                    if e.kind() != io::ErrorKind::AddrInUse {
                        return Err(io(e));
                    }
                }
            }
        };
        let ep = Epoll::new().map_err(io)?;
        ep.add(listener.as_raw_fd()).map_err(io)?;
        // SAFETY: the epoll fd is owned by `ep`, which the AsyncFd owns and drops last; it is
        // never closed while registered.
        let epoll = unsafe { AsyncFd::register_with_interest(ep, tokio::io::Interest::READABLE) }
            .map_err(|e| io(e.into_parts().1))?;
        let mut bus = ShmBus {
            name: name.to_string(),
            dir,
            bell_path,
            listener,
            epoll,
            conns: Vec::new(),
            node_id,
            seq: 0,
            ring,
            ring_fd,
            peers: Vec::new(),
            last_socket_poll: Instant::now(),
            pace: opts.pace_to_readers,
            rx: Rx::new(opts),
            packet: [0; HEADER + CANFD_MTU],
            slot_buf: [0; SLOT_WORDS * 8],
            rbuf: [0; 64],
        };
        if !bus.pace {
            bus.ring.header().reader.store(1, Ordering::Release);
        }
        bus.packet[0..4].copy_from_slice(MAGIC);
        bus.packet[4..8].copy_from_slice(&node_id.to_le_bytes());
        bus.greet_all().map_err(io)?;
        Ok(bus)
    }

    /// Map the ring of every node in the directory, connect to its bell and say hello;
    /// remove dead nodes' files.
    fn greet_all(&mut self) -> io::Result<()> {
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return Ok(());
        };
        let mut found: Vec<PathBuf> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "bell") && *p != self.bell_path)
            .collect();
        found.sort();
        for path in found {
            let ring_path = path.with_extension("ring");
            let id = path
                .file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| u32::from_str_radix(s, 16).ok());
            // A full accept backlog (a node busy for a moment) is waited for, up to 20 ms.
            let mut connected = connect_to(&path);
            for _ in 0..20 {
                match &connected {
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(1));
                        connected = connect_to(&path);
                    }
                    _ => break,
                }
            }
            match connected {
                Ok(c) => {
                    let (Some(id), Some(ring)) =
                        (id, id.and_then(|i| Ring::open_path(&ring_path, i)))
                    else {
                        continue;
                    };
                    if send_hello(c.as_raw_fd(), self.node_id, self.ring_fd.as_raw_fd()).is_ok() {
                        self.epoll.get_ref().add(c.as_raw_fd())?;
                        self.conns.push(Conn {
                            fd: c,
                            peer: Some(id),
                        });
                        // What it sent before we joined is not ours.
                        let cursor = ring.header().head.load(Ordering::Acquire);
                        self.rx.expect(id, cursor);
                        let entry = self.publish_new(id, cursor);
                        self.peers.push(Peer {
                            id,
                            ring,
                            cursor,
                            entry,
                        });
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {
                    // Nobody listens: a dead node's leftovers.
                    remove_node_files(&path);
                    self.rx.stats.peers_removed += 1;
                }
                // A backlog still full after 20 ms (a node not keeping up) or a node leaving
                // right now: that pair will not hear each other (docs/architecture.md §3.1).
                Err(_) => {}
            }
        }
        Ok(())
    }

    /// The bus name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// This node's id (as other nodes see it in [`super::BusEvent::Missed`]).
    pub fn node_id(&self) -> u32 {
        self.node_id
    }

    /// Number of other nodes whose rings this node reads (after taking in the hellos that
    /// are there; a node that joined this instant may not be counted yet).
    pub fn peer_count(&mut self) -> usize {
        let _ = self.poll_sockets();
        self.peers.len()
    }

    /// Counters.
    pub fn stats(&self) -> BusStats {
        self.rx.stats
    }

    /// Read what a peer's ring holds beyond our cursor into the batch; whether anything was.
    fn read_peer(rx: &mut Rx, p: &mut Peer, buf: &mut [u8; SLOT_WORDS * 8]) -> bool {
        let head = p.ring.header().head.load(Ordering::Acquire);
        if head <= p.cursor {
            return false;
        }
        // Fallen a whole ring behind: the oldest are overwritten. The packets' sequence
        // numbers show the gap (a Missed event before the next frame).
        p.cursor = p.cursor.max(head.saturating_sub(RING_SLOTS));
        while p.cursor < head {
            let seq = p.cursor;
            p.cursor += 1;
            let Some(n) = p.ring.read(seq, buf) else {
                continue;
            };
            rx.take(&buf[..n]);
        }
        true
    }

    /// Send a frame to every other node (and to ourselves with `receive_own`).
    pub fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        if self.last_socket_poll.elapsed() >= SOCKET_POLL {
            // Hellos of new nodes (to ring when they park) and peers gone.
            self.poll_sockets()?;
        }
        let ts = now_ns();
        self.packet[8..16].copy_from_slice(&self.seq.to_le_bytes());
        self.packet[16..24].copy_from_slice(&ts.to_le_bytes());
        let mut kbuf = [0u8; CANFD_MTU];
        let n = frame.to_kernel_bytes(&mut kbuf);
        self.packet[HEADER..HEADER + n].copy_from_slice(&kbuf[..n]);
        self.ring.write(self.seq, &self.packet[..HEADER + n]);
        self.seq += 1;
        // Against a reader that parks at this moment: it raises `parked` and then looks at
        // our head; we published the head and now look at `parked` — one of us sees the other.
        fence(Ordering::SeqCst);
        for p in &self.peers {
            let h = p.ring.header();
            if h.parked.load(Ordering::Relaxed) != 0 && h.parked.swap(0, Ordering::AcqRel) != 0 {
                if let Some(c) = self.conns.iter().find(|c| c.peer == Some(p.id)) {
                    // A full connection already holds a wake-up; a broken one shows as end
                    // of file when we next poll it.
                    let _ = send_packet(c.fd.as_raw_fd(), &[1]);
                }
            }
        }
        self.rx.stats.tx_frames += 1;
        self.rx.own(frame, ts);
        Ok(())
    }

    /// Accept connections, take in hellos (of nodes that joined after us), drain doorbells; a peer whose every connection closed is read to the end and let go.
    fn poll_sockets(&mut self) -> Result<(), BusError> {
        self.last_socket_poll = Instant::now();
        let ioerr = |name: &str, err: io::Error| BusError::Io {
            bus: format!("local:{name}"),
            err,
        };
        let new =
            accept_all(&self.listener, self.epoll.get_ref()).map_err(|e| ioerr(&self.name, e))?;
        self.conns
            .extend(new.into_iter().map(|fd| Conn { fd, peer: None }));
        let mut gone = false;
        let mut idx = 0;
        while idx < self.conns.len() {
            let fd = self.conns[idx].fd.as_raw_fd();
            let mut closed = false;
            for _ in 0..PER_POLL {
                match recv_msg(fd, &mut self.rbuf) {
                    Ok((0, _)) => {
                        closed = true;
                        break;
                    }
                    Ok((8, Some(ring_fd))) if &self.rbuf[..4] == HELLO => {
                        let id = u32::from_le_bytes([
                            self.rbuf[4],
                            self.rbuf[5],
                            self.rbuf[6],
                            self.rbuf[7],
                        ]);
                        self.conns[idx].peer = Some(id);
                        if !self.peers.iter().any(|p| p.id == id) {
                            // It joined after us: all it sent is ours.
                            match Ring::open(&ring_fd, id) {
                                Some(ring) => {
                                    self.rx.expect(id, 0);
                                    // It may have parked before we knew it, waiting for a
                                    // frame we already sent: wake it.
                                    fence(Ordering::SeqCst);
                                    if ring.header().parked.swap(0, Ordering::AcqRel) != 0 {
                                        let fd = self.conns[idx].fd.as_raw_fd();
                                        let _ = send_packet(fd, &[1]);
                                    }
                                    let entry = self.publish_new(id, 0);
                                    self.peers.push(Peer {
                                        id,
                                        ring,
                                        cursor: 0,
                                        entry,
                                    });
                                }
                                None => self.rx.stats.rx_malformed += 1,
                            }
                        }
                    }
                    // A doorbell (or anything else: nothing to do but wake up).
                    Ok(_) => {}
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                    Err(_) => {
                        closed = true;
                        break;
                    }
                }
            }
            if closed {
                self.epoll.get_ref().del(fd);
                self.conns.remove(idx);
                gone = true;
            } else {
                idx += 1;
            }
        }
        if gone {
            // Peers without a connection left: read what they sent, then let them go.
            let conns = &self.conns;
            let (rx, buf, own) = (&mut self.rx, &mut self.slot_buf, self.ring.header());
            self.peers.retain_mut(|p| {
                if conns.iter().any(|c| c.peer == Some(p.id)) {
                    return true;
                }
                Self::read_peer(rx, p, buf);
                if let Some(i) = p.entry {
                    own.cursors[i].peer.store(0, Ordering::Release);
                }
                false
            });
        }
        Ok(())
    }

    /// Read every peer's ring into `pending`; whether any frame was there.
    ///
    /// The rings are read one after the other, so a frame read from a later ring may answer
    /// one that an earlier ring received after it was read (the controller's duty set to a
    /// sensor set). A second look at all rings but the last catches those: every frame
    /// delivered comes with the frames of other senders it could have been a reaction to,
    /// and the merge by send time puts them first.
    fn poll_rings(&mut self) -> bool {
        let mut any = false;
        for p in &mut self.peers {
            any |= Self::read_peer(&mut self.rx, p, &mut self.slot_buf);
        }
        let n = self.peers.len();
        if any && n > 1 {
            for p in &mut self.peers[..n - 1] {
                Self::read_peer(&mut self.rx, p, &mut self.slot_buf);
            }
        }
        if any {
            // Published only now, once the slots are copied: a player may overwrite them.
            let own = self.ring.header();
            for p in &self.peers {
                if let Some(i) = p.entry {
                    own.cursors[i].cursor.store(p.cursor, Ordering::Release);
                }
            }
        }
        self.rx.flush();
        any
    }

    /// Take a free entry of our published cursors for a new peer, starting at `cursor`.
    fn publish_new(&self, id: u32, cursor: u64) -> Option<usize> {
        let own = self.ring.header();
        let taken: Vec<usize> = self.peers.iter().filter_map(|p| p.entry).collect();
        let Some(i) = (0..CURSORS).find(|i| !taken.contains(i)) else {
            own.cursors_full.store(1, Ordering::Release);
            return None;
        };
        own.cursors[i].cursor.store(cursor, Ordering::Relaxed);
        own.cursors[i]
            .peer
            .store(u64::from(id) + 1, Ordering::Release);
        Some(i)
    }

    /// How far a reading peer has read our ring, as it published it; `None` for a peer that
    /// does not read (a player) or does not publish us (its table is full).
    fn read_by(&self, p: &Peer) -> Option<u64> {
        let h = p.ring.header();
        if h.reader.load(Ordering::Acquire) == 0 {
            return None;
        }
        let me = u64::from(self.node_id) + 1;
        match h
            .cursors
            .iter()
            .find(|c| c.peer.load(Ordering::Acquire) == me)
        {
            Some(c) => Some(c.cursor.load(Ordering::Acquire)),
            // It has not taken our hello in yet; it will read our ring from its start.
            None if h.cursors_full.load(Ordering::Acquire) == 0 => Some(0),
            None => None,
        }
    }

    /// With [`BusOptions::pace_to_readers`]: wait until the next frame overwrites no slot
    /// that a reading peer has not read yet. A peer that leaves or dies is let go by the
    /// socket poll, so the wait ends with it.
    pub async fn wait_for_readers(&mut self) -> Result<(), BusError> {
        if !self.pace {
            return Ok(());
        }
        let mut spins = 0u32;
        loop {
            if self.last_socket_poll.elapsed() >= SOCKET_POLL {
                self.poll_sockets()?;
            }
            let seq = self.seq;
            if !self
                .peers
                .iter()
                .filter_map(|p| self.read_by(p))
                .any(|c| seq.saturating_sub(c) >= RING_SLOTS)
            {
                return Ok(());
            }
            // A reader that keeps up frees room within microseconds; one that is stopped may
            // take any time: yield first, then sleep.
            spins += 1;
            if spins < 64 {
                std::thread::yield_now();
            } else {
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
        }
    }

    /// Whether a peer's ring holds something beyond our cursor (no copy).
    fn rings_ready(&self) -> bool {
        self.peers
            .iter()
            .any(|p| p.ring.header().head.load(Ordering::Acquire) > p.cursor)
    }

    /// One non-waiting look: the sockets when due (or asked), then the rings.
    fn poll(&mut self, sockets: bool) -> Result<(), BusError> {
        if sockets || self.last_socket_poll.elapsed() >= SOCKET_POLL {
            self.poll_sockets()?;
        }
        self.poll_rings();
        Ok(())
    }

    /// Receive the next frame or event: spin for [`BusOptions::spin`] when nothing is
    /// there, then sleep until a writer rings, a node connects or leaves (or 200 ms pass: a
    /// safety net).
    pub async fn recv(&mut self) -> Result<BusItem, BusError> {
        let mut sockets = false;
        loop {
            if let Some(it) = self.rx.pending.pop_front() {
                return Ok(it);
            }
            self.poll(sockets)?;
            sockets = false;
            if !self.rx.pending.is_empty() {
                continue;
            }
            if !self.rx.opts.spin.is_zero() {
                let until = Instant::now() + self.rx.opts.spin;
                let mut n = 0u32;
                // The clock is read every 16 polls, the core yielded every 64.
                while !self.rings_ready() && (!n.is_multiple_of(16) || Instant::now() < until) {
                    n = n.wrapping_add(1);
                    if n.is_multiple_of(64) {
                        std::thread::yield_now();
                    } else {
                        std::hint::spin_loop();
                    }
                }
                if self.rings_ready() {
                    continue;
                }
            }
            // Park: raise the word, then look once more (see `send`).
            self.ring.header().parked.store(1, Ordering::Relaxed);
            fence(Ordering::SeqCst);
            if self.rings_ready() {
                self.ring.header().parked.store(0, Ordering::Relaxed);
                continue;
            }
            let waited = tokio::time::timeout(RESCAN, wait_readable(&self.epoll)).await;
            self.ring.header().parked.store(0, Ordering::Relaxed);
            if let Ok(r) = waited {
                r.map_err(|err| BusError::Io {
                    bus: format!("local:{}", self.name),
                    err,
                })?;
            }
            sockets = true;
        }
    }

    /// Receive without waiting.
    pub fn try_recv(&mut self) -> Result<Option<BusItem>, BusError> {
        if let Some(it) = self.rx.pending.pop_front() {
            return Ok(Some(it));
        }
        self.poll(false)?;
        Ok(self.rx.pending.pop_front())
    }
}

impl Drop for ShmBus {
    fn drop(&mut self) {
        remove_node_files(&self.bell_path);
        // Dead nodes' leftovers (a killed process removes nothing): their bells refuse.
        if let Ok(rd) = std::fs::read_dir(&self.dir) {
            for p in rd.filter_map(|e| e.ok()).map(|e| e.path()) {
                if p.extension().is_some_and(|x| x == "bell")
                    && connect_to(&p).is_err_and(|e| e.kind() == io::ErrorKind::ConnectionRefused)
                {
                    remove_node_files(&p);
                }
            }
        }
        // The last node to leave removes the bus directory (see `local::LocalBus`'s Drop).
        let _ = std::fs::remove_dir(&self.dir);
    }
}
