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
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{fence, Ordering};
use std::time::{Duration, Instant};

use tokio::io::unix::AsyncFd;

use super::local::{
    accept_all, base_dir, bus_dir, connect_to, listen_at, private_dir, send_packet, wait_readable,
    Epoll, Rx, HEADER, MAGIC, NODE_COUNTER, PER_POLL, RESCAN,
};
use super::{now_ns, BusError, BusItem, BusOptions, BusStats};
use crate::frame::{CanFrame, CANFD_MTU};

/// A spinning reader yields the core every this many polls of the rings. On 2 cores three
/// processes share them in lockstep (plant, controller, recorder): the one that waits gives
/// its core to whichever has work, at once. The paper scenario, six interleaved runs each on
/// the 2-core VM (2026-12-23): median 11.2× real time yielding every 2 polls, 11.1× every
/// poll, 10.2× every 64.
const SPIN_YIELD_EVERY: u32 = 2;

/// Poll the sockets (new peers, doorbells, peers gone) at least this often while busy.
const SOCKET_POLL: Duration = Duration::from_millis(1);

mod ring;

pub use ring::RING_SLOTS;
use ring::{bell_path, recv_msg, remove_node_files, send_hello, Ring, CURSORS, HELLO, SLOT_WORDS};

/// Another node, as this one knows it (from its hello).
struct Peer {
    id: u32,
    ring: Ring,
    /// Next sequence number to read from its ring.
    cursor: u64,
    /// Our entry for it in our ring's published cursors, if one was free.
    entry: Option<usize>,
    /// When we last looked at its head, ns (before the look: whatever it published before
    /// then, we have read).
    read_at: u64,
    /// The send time of the last packet we read from it, ns (its times only grow).
    max_ts: u64,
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
    /// Causal order: when the sockets were last looked at before a delivery (looks made to
    /// send do not deliver, so they do not count).
    last_delivery_look: Instant,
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
            let bell_path = bell_path(&dir, node_id);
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
            last_delivery_look: Instant::now(),
            pace: opts.pace_to_readers,
            rx: Rx::new(opts),
            packet: [0; HEADER + CANFD_MTU],
            slot_buf: [0; SLOT_WORDS * 8],
            rbuf: [0; 64],
        };
        // Every node but a player reads, from its join on (a dump stopped before its first
        // receive must still hold a player): a node that never reads holds a player until it
        // leaves, and the player says which one it waits for.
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
                            read_at: 0,
                            max_ts: 0,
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

    /// Whether this node paces its sends to its readers ([`BusOptions::pace_to_readers`]).
    pub fn paces(&self) -> bool {
        self.pace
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
        if rx.opts.causal_order {
            // Only causal order needs it: no clock read per peer and poll otherwise.
            p.read_at = now_ns();
        }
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
            if let Some(ts) = rx.take(&buf[..n]) {
                p.max_ts = p.max_ts.max(ts);
            }
        }
        true
    }

    /// Send a frame to every other node (and to ourselves with `receive_own`).
    pub fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        self.send_all(std::slice::from_ref(frame))
    }

    /// Send frames in their order, published together: a reader sees all of them or none, and
    /// is woken once. A controller's duty set and the telemetry of the same cycle go out this
    /// way, so no frame of its cycle can follow the plant's next period (lockstep logs file
    /// every frame of a cycle under its period), and the plant wakes once per period.
    pub fn send_all(&mut self, frames: &[CanFrame]) -> Result<(), BusError> {
        if self.last_socket_poll.elapsed() >= SOCKET_POLL {
            // Hellos of new nodes (to ring when they park) and peers gone.
            self.poll_sockets()?;
        }
        for frame in frames {
            let ts = self.rx.send_time();
            let n = super::local::fill_packet(&mut self.packet, self.seq, ts, frame);
            self.ring.write_unpublished(self.seq, &self.packet[..n]);
            self.seq += 1;
            self.rx.stats.tx_frames += 1;
            self.rx.own(frame, ts);
        }
        self.ring.publish(self.seq);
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
        Ok(())
    }

    /// Accept connections, take in hellos (of nodes that joined after us), drain doorbells; a peer whose every connection closed is read to the end and let go.
    /// Whether a peer was let go (its ring was read during this look).
    fn poll_sockets(&mut self) -> Result<bool, BusError> {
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
                                        read_at: 0,
                                        max_ts: 0,
                                    });
                                }
                                None => {
                                    self.rx.stats.rx_malformed += 1;
                                    // Not read: say so, or a player would wait for us.
                                    let _ = self.publish_new(id, u64::MAX);
                                }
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
            let mut left = Vec::new();
            self.peers.retain_mut(|p| {
                if conns.iter().any(|c| c.peer == Some(p.id)) {
                    return true;
                }
                Self::read_peer(rx, p, buf);
                if let Some(i) = p.entry {
                    own.cursors[i].peer.store(0, Ordering::Release);
                }
                left.push(p.id);
                false
            });
            // A node that leaves removes its own files; a killed one leaves them, and its bell
            // then refuses: remove them now, not when the next node joins or leaves.
            for id in left {
                let bell = bell_path(&self.dir, id);
                if connect_to(&bell).is_err_and(|e| e.kind() == io::ErrorKind::ConnectionRefused) {
                    remove_node_files(&bell);
                    self.rx.stats.peers_removed += 1;
                }
            }
        }
        Ok(gone)
    }

    /// Read every peer's ring into the batch (see [`Self::flush_read`]); whether any frame
    /// was there.
    ///
    /// The rings are read one after the other, so a frame read from a later ring may answer
    /// one that an earlier ring received after it was read (the controller's duty set to a
    /// sensor set). A second look at all rings but the last catches those: every frame
    /// delivered comes with the frames of other senders it could have been a reaction to,
    /// and the merge by send time puts them first.
    fn read_rings(&mut self) -> bool {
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
        any
    }

    /// Deliver what was read: merged by send time, or in causal order up to what every
    /// peer's ring has been read past.
    fn flush_read(&mut self) {
        if self.rx.opts.causal_order {
            // What every peer's ring has been read past (its newest packet, or the look at it
            // minus the clocks' possible disagreement): nothing that caused a packet sent
            // before then can still be unread.
            let margin = super::CAUSAL_MARGIN.as_nanos() as u64;
            let limit = self
                .peers
                .iter()
                .map(|p| p.max_ts.max(p.read_at.saturating_sub(margin)))
                .min()
                .unwrap_or(u64::MAX);
            self.rx.flush_until(limit);
        } else {
            self.rx.flush();
        }
    }

    /// Whether frames that were read wait for [`BusOptions::causal_order`].
    pub fn held(&self) -> bool {
        self.rx.held()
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
        let since = Instant::now();
        let mut said = false;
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
            if !said && since.elapsed() > Duration::from_secs(1) {
                said = true;
                let slow: Vec<String> = self
                    .peers
                    .iter()
                    .filter(|p| {
                        self.read_by(p)
                            .is_some_and(|c| seq.saturating_sub(c) >= RING_SLOTS)
                    })
                    .map(|p| format!("{:08x}", p.id))
                    .collect();
                tracing::warn!(
                    "waiting for node {} to read (stopped or slow)",
                    slow.join(", ")
                );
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

    /// One non-waiting look: the sockets when due (or asked), then the rings; in causal
    /// order the rings, then the sockets when due, then what may be delivered.
    fn poll(&mut self, sockets: bool) -> Result<(), BusError> {
        if self.rx.opts.causal_order {
            // A peer not known yet is not waited for, so what answers its frames could come
            // before them: a packet is delivered only once the sockets have been looked at
            // after it was read. It was published before that look began, and so was the
            // hello of every node whose frame caused it (a node says hello to every node
            // before it sends). The rings are read at every poll, the sockets only every
            // SOCKET_POLL: a causal reader's frames come in batches about that old, and it
            // makes no system call per poll (before: one accept and one receive per
            // connection at every poll).
            self.read_rings();
            if sockets || self.last_delivery_look.elapsed() >= SOCKET_POLL {
                // A look that let a peer go read its ring while it looked: look once more,
                // so that what it read was read before a look too.
                while self.poll_sockets()? {}
                self.last_delivery_look = self.last_socket_poll;
                self.flush_read();
            }
            return Ok(());
        }
        if sockets || self.last_socket_poll.elapsed() >= SOCKET_POLL {
            self.poll_sockets()?;
        }
        self.read_rings();
        self.flush_read();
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
                // The clock is read every 16 polls, the core yielded every SPIN_YIELD_EVERY.
                while !self.rings_ready() && (!n.is_multiple_of(16) || Instant::now() < until) {
                    n = n.wrapping_add(1);
                    if n.is_multiple_of(SPIN_YIELD_EVERY) {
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
            // Held frames become deliverable with time alone: look again within the margin.
            let park = if self.rx.held() {
                super::CAUSAL_MARGIN
            } else {
                RESCAN
            };
            let waited = tokio::time::timeout(park, wait_readable(&self.epoll)).await;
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
