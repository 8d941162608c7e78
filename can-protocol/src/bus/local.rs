//! `local-sock:NAME`: the embedded userspace CAN bus between processes on one host over Unix
//! sockets, the transport `local:` had before shared memory ([`super::shm`]); kept selectable
//! to compare against. No root, no daemon, no network. Also the home of what both local
//! transports share: the bus directory, its privacy checks, the socket helpers and the
//! receive side (`Rx`).
//!
//! A bus is a directory (mode 0700, owned by the user) under [`base_dir`], removed by the last node to leave. Each node listens on one Unix
//! `SOCK_SEQPACKET` socket `<node-id>.sock` in it, connects to every other node's socket, and
//! writes every frame to each connection. A packet is a 24-byte header (magic `AMB1`, sender id, sequence number,
//! send time) followed by the kernel's own `can_frame` (16 B) or `canfd_frame` (72 B), so this
//! transport and SocketCAN carry identical frame bytes.
//!
//! Why connected sequenced packets and not datagrams: an unconnected Unix datagram receiver
//! queues only `net.unix.max_dgram_qlen` packets (10 by default), far too few for a recorder;
//! a connection is bounded by its send buffer instead (several hundred frames per peer).
//!
//! Guarantees: a node receives every other node's frames in the order they were sent (one
//! FIFO connection per sender); sending never blocks — a connection whose buffer is full
//! loses the frame, the sender counts it in `tx_dropped` and the receiver sees the sequence
//! gap as a [`super::BusEvent::Missed`]; a node that died (connection reset or refused) is dropped
//! and its stale socket file removed; buses of different names share nothing.

use std::collections::HashMap;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant, SystemTime};

use tokio::io::unix::AsyncFd;

use super::{BusError, BusItem, BusOptions, BusStats};
use crate::frame::{CanFrame, CANFD_MTU};

pub(crate) use super::rx::{fill_packet, Rx};

pub(crate) const MAGIC: &[u8; 4] = b"AMB1";
pub(crate) const HEADER: usize = 24;
/// Rescan the directory at least this often even when its mtime did not change.
pub(crate) const RESCAN: Duration = Duration::from_millis(200);
/// A directory mtime younger than this may hide further changes in the same clock tick.
pub(crate) const RECENT: Duration = Duration::from_millis(50);
/// Send buffer asked for on each connection (the kernel caps it at `wmem_max`).
const SNDBUF: libc::c_int = 4 << 20;

pub(crate) static NODE_COUNTER: AtomicU32 = AtomicU32::new(0);

/// The directory that holds all local buses of this user: `$XDG_RUNTIME_DIR/amb-hil`, else
/// `/dev/shm/amb-hil-<uid>` (memory, like the runtime directory: the shared-memory rings of
/// `local:` must not be written back to a disk), else `/tmp/amb-hil-<uid>`.
pub fn base_dir() -> PathBuf {
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    match std::env::var_os("XDG_RUNTIME_DIR") {
        Some(x) if Path::new(&x).is_dir() => Path::new(&x).join("amb-hil"),
        _ if Path::new("/dev/shm").is_dir() => PathBuf::from(format!("/dev/shm/amb-hil-{uid}")),
        _ => PathBuf::from(format!("/tmp/amb-hil-{uid}")),
    }
}

/// Longest file name a node puts in a bus directory: its socket `<node-id:08x>.sock` and, while
/// binding, `<node-id:08x>.binding` (see `listen_at`; a node id is a u32, at most 8 hex digits).
const NODE_FILE_MAX: usize = "01234567.binding".len();

/// Longest `local:` name whose sockets fit under `base` (pass [`base_dir`] for the real
/// buses): a socket path `base/NAME/<node file>` must fit `sun_path` with its terminating NUL
/// (108 bytes on Linux), and a name is never longer than [`super::MAX_NAME_LEN`]. Zero when
/// `base` itself is too long for any name.
pub fn max_name_len(base: &Path) -> usize {
    // SAFETY: sockaddr_un is plain old data; all-zero is a valid value.
    let a: libc::sockaddr_un = unsafe { std::mem::zeroed() };
    // The NUL, the two '/' around NAME and the node's file name.
    let fixed = 1 + 2 + NODE_FILE_MAX + base.as_os_str().len();
    a.sun_path
        .len()
        .saturating_sub(fixed)
        .min(super::MAX_NAME_LEN)
}

/// The directory of bus `name` under `base`, both private (see [`private_dir`]).
pub(crate) fn bus_dir(base: &Path, name: &str) -> Result<PathBuf, BusError> {
    private_dir(base)?;
    let dir = base.join(name);
    private_dir(&dir)?;
    Ok(dir)
}

/// Create (or check) a private directory: a real directory, owned by us, mode 0700.
pub(crate) fn private_dir(path: &Path) -> Result<(), BusError> {
    let derr = |why: String| BusError::Directory {
        path: path.display().to_string(),
        why,
    };
    match std::fs::DirBuilder::new().mode(0o700).create(path) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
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

pub(crate) fn cvt(r: libc::c_int) -> io::Result<libc::c_int> {
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(r)
    }
}

fn sockaddr(path: &Path) -> io::Result<(libc::sockaddr_un, libc::socklen_t)> {
    // SAFETY: sockaddr_un is plain old data; all-zero is a valid value.
    let mut a: libc::sockaddr_un = unsafe { std::mem::zeroed() };
    a.sun_family = libc::AF_UNIX as libc::sa_family_t;
    let bytes = path.as_os_str().as_bytes();
    if bytes.len() >= a.sun_path.len() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("socket path too long: {}", path.display()),
        ));
    }
    for (d, s) in a.sun_path.iter_mut().zip(bytes) {
        *d = *s as libc::c_char;
    }
    let len = std::mem::size_of::<libc::sa_family_t>() + bytes.len() + 1;
    Ok((a, len as libc::socklen_t))
}

fn seqpacket() -> io::Result<OwnedFd> {
    // SAFETY: plain syscall; the returned fd is owned by the OwnedFd.
    let fd = cvt(unsafe {
        libc::socket(
            libc::AF_UNIX,
            libc::SOCK_SEQPACKET | libc::SOCK_NONBLOCK | libc::SOCK_CLOEXEC,
            0,
        )
    })?;
    // SAFETY: fd is a fresh, valid descriptor we own.
    Ok(unsafe { OwnedFd::from_raw_fd(fd) })
}

pub(crate) fn listen_at(path: &Path) -> io::Result<OwnedFd> {
    // Bind and listen under a private name, then give the socket its public name with
    // link(2): a peer scanning the directory never finds a socket that is bound but not yet
    // listening (it would be refused and taken for a dead node's leftover).
    let tmp = path.with_extension("binding");
    let _ = std::fs::remove_file(&tmp);
    let fd = seqpacket()?;
    let (a, len) = sockaddr(&tmp)?;
    // SAFETY: a is a valid sockaddr_un of length len.
    cvt(unsafe { libc::bind(fd.as_raw_fd(), &a as *const _ as *const libc::sockaddr, len) })?;
    // SAFETY: valid listening-capable fd.
    let listened = cvt(unsafe { libc::listen(fd.as_raw_fd(), 128) });
    let linked = listened.and_then(|_| std::fs::hard_link(&tmp, path));
    let _ = std::fs::remove_file(&tmp);
    match linked {
        Ok(()) => Ok(fd),
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
            Err(io::Error::from(io::ErrorKind::AddrInUse))
        }
        Err(e) => Err(e),
    }
}

/// How old a `.binding` socket must be to be taken for a node killed while it joined.
const STALE_BINDING: std::time::Duration = std::time::Duration::from_secs(1);

/// Remove the bus directories under `base` whose name `candidate` accepts and whose every node
/// is dead: what a SIGKILLed run leaves (its nodes died at once, none could remove its
/// files). Only candidates are probed (a probe is a connection a live node would see, so a
/// caller passes the names it knows to be dead owners'). A directory counts as dead
/// when it holds only node files (`.sock`, `.bell`, `.ring`, `.binding`) and every socket
/// among them refuses a connection, a `.binding` one only when it is older than a second (a
/// node killed while it joined; one binding right now is left alone, as is a live socket or
/// any other file). Returns the number of directories removed. A node that
/// joins a swept bus at this moment finds its directory gone when it binds and creates it
/// again (`open_in`), as when the last node leaves.
pub fn sweep_dead_buses(base: &Path, candidate: impl Fn(&str) -> bool) -> usize {
    let Ok(rd) = std::fs::read_dir(base) else {
        return 0;
    };
    let mut removed = 0;
    let dirs = rd.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| {
        p.is_dir()
            && p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(&candidate)
    });
    for dir in dirs {
        let Ok(files) = std::fs::read_dir(&dir) else {
            continue;
        };
        let files: Vec<PathBuf> = files.filter_map(|e| e.ok()).map(|e| e.path()).collect();
        let ext = |p: &Path| {
            p.extension()
                .and_then(|x| x.to_str())
                .unwrap_or("")
                .to_string()
        };
        let node_files = files
            .iter()
            .all(|p| matches!(ext(p).as_str(), "sock" | "bell" | "ring" | "binding"));
        let refused = |p: &Path| matches!(connect_to(p), Err(e) if e.kind() == io::ErrorKind::ConnectionRefused);
        // A node binds, listens and links in microseconds: a `.binding` that refuses and is
        // older than a second is one killed in between, not one binding right now.
        let stale = |p: &Path| {
            std::fs::metadata(p)
                .and_then(|m| m.modified())
                .is_ok_and(|t| t.elapsed().is_ok_and(|age| age > STALE_BINDING))
        };
        let all_dead = files.iter().all(|p| match ext(p).as_str() {
            "sock" | "bell" => refused(p),
            "binding" => refused(p) && stale(p),
            _ => true,
        });
        if node_files && all_dead {
            for f in &files {
                let _ = std::fs::remove_file(f);
            }
            if std::fs::remove_dir(&dir).is_ok() {
                removed += 1;
            }
        }
    }
    removed
}

pub(crate) fn connect_to(path: &Path) -> io::Result<OwnedFd> {
    let fd = seqpacket()?;
    let (a, len) = sockaddr(path)?;
    // SAFETY: a is a valid sockaddr_un of length len.
    cvt(unsafe { libc::connect(fd.as_raw_fd(), &a as *const _ as *const libc::sockaddr, len) })?;
    let v: libc::c_int = SNDBUF;
    // SAFETY: setsockopt with a c_int option value; failure only means a smaller buffer.
    unsafe {
        libc::setsockopt(
            fd.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_SNDBUF,
            &v as *const _ as *const libc::c_void,
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
    }
    Ok(fd)
}

/// Packets read from one connection per poll at most (the rest wait for the next poll). Large
/// enough to drain any socket buffer: the merge by send time holds only among the packets of
/// one poll.
pub(crate) const PER_POLL: usize = 65536;

pub(crate) fn send_packet(fd: RawFd, buf: &[u8]) -> io::Result<usize> {
    // SAFETY: buf is valid for buf.len() bytes.
    let r = unsafe {
        libc::send(
            fd,
            buf.as_ptr() as *const libc::c_void,
            buf.len(),
            libc::MSG_DONTWAIT | libc::MSG_NOSIGNAL,
        )
    };
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(r as usize)
    }
}

pub(crate) fn recv_packet(fd: RawFd, buf: &mut [u8]) -> io::Result<usize> {
    // SAFETY: buf is valid for buf.len() bytes.
    let r = unsafe {
        libc::recv(
            fd,
            buf.as_mut_ptr() as *mut libc::c_void,
            buf.len(),
            libc::MSG_DONTWAIT,
        )
    };
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(r as usize)
    }
}

pub(crate) struct Epoll(OwnedFd);

impl AsRawFd for Epoll {
    fn as_raw_fd(&self) -> RawFd {
        self.0.as_raw_fd()
    }
}

impl Epoll {
    pub(crate) fn new() -> io::Result<Epoll> {
        // SAFETY: plain syscall; the fd is owned below.
        let fd = cvt(unsafe { libc::epoll_create1(libc::EPOLL_CLOEXEC) })?;
        // SAFETY: fresh valid fd.
        Ok(Epoll(unsafe { OwnedFd::from_raw_fd(fd) }))
    }
    pub(crate) fn add(&self, fd: RawFd) -> io::Result<()> {
        let mut ev = libc::epoll_event {
            events: libc::EPOLLIN as u32,
            u64: fd as u64,
        };
        // SAFETY: ev is a valid epoll_event.
        cvt(unsafe { libc::epoll_ctl(self.0.as_raw_fd(), libc::EPOLL_CTL_ADD, fd, &mut ev) })
            .map(|_| ())
    }
    pub(crate) fn del(&self, fd: RawFd) {
        // SAFETY: removing an fd; errors (already closed) are harmless.
        unsafe {
            libc::epoll_ctl(
                self.0.as_raw_fd(),
                libc::EPOLL_CTL_DEL,
                fd,
                std::ptr::null_mut(),
            );
        }
    }
}

/// Accept every pending connection on `listener` (non-blocking, close-on-exec) and register
/// each with `epoll`.
pub(crate) fn accept_all(listener: &OwnedFd, epoll: &Epoll) -> io::Result<Vec<OwnedFd>> {
    let mut out = Vec::new();
    loop {
        // SAFETY: accept4 on a listening socket; the fd is owned below.
        let fd = unsafe {
            libc::accept4(
                listener.as_raw_fd(),
                std::ptr::null_mut(),
                std::ptr::null_mut(),
                libc::SOCK_NONBLOCK | libc::SOCK_CLOEXEC,
            )
        };
        if fd < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::WouldBlock || e.kind() == io::ErrorKind::ConnectionAborted
            {
                return Ok(out);
            }
            return Err(e);
        }
        // SAFETY: accept4 returned a fresh valid fd.
        let c = unsafe { OwnedFd::from_raw_fd(fd) };
        epoll.add(c.as_raw_fd())?;
        out.push(c);
    }
}

/// Wait until `epoll` has something ready. Level-triggered: the cached readiness is cleared
/// only when epoll says nothing is ready, so no wake-up is lost.
pub(crate) async fn wait_readable(epoll: &AsyncFd<Epoll>) -> io::Result<()> {
    let mut guard = epoll.readable().await?;
    let mut ev = [libc::epoll_event { events: 0, u64: 0 }; 1];
    // SAFETY: ev is a valid buffer of one event; zero timeout.
    let n = unsafe { libc::epoll_wait(epoll.get_ref().as_raw_fd(), ev.as_mut_ptr(), 1, 0) };
    if n <= 0 {
        guard.clear_ready();
    }
    Ok(())
}

struct Peer {
    path: PathBuf,
    conn: Option<OwnedFd>,
}

/// A node on a local bus.
pub struct LocalBus {
    name: String,
    dir: PathBuf,
    path: PathBuf,
    listener: OwnedFd,
    epoll: AsyncFd<Epoll>,
    inbound: Vec<OwnedFd>,
    node_id: u32,
    seq: u64,
    peers: Vec<Peer>,
    dir_mtime: Option<SystemTime>,
    last_scan: Instant,
    rx: Rx,
    packet: [u8; HEADER + CANFD_MTU],
    rbuf: [u8; HEADER + CANFD_MTU + 8],
}

impl LocalBus {
    /// Join (creating if needed) the local bus `name`. Needs a tokio runtime.
    pub fn open(name: &str, opts: BusOptions) -> Result<LocalBus, BusError> {
        Self::open_in(&base_dir(), name, opts)
    }

    /// Join a local bus under an explicit base directory (tests).
    pub fn open_in(base: &Path, name: &str, opts: BusOptions) -> Result<LocalBus, BusError> {
        let dir = bus_dir(base, name)?;
        let io = |err: io::Error| BusError::Io {
            bus: format!("local-sock:{name}"),
            err,
        };
        let pid = std::process::id();
        let mut recreated = 0;
        let (listener, path, node_id) = loop {
            let n = NODE_COUNTER.fetch_add(1, Ordering::Relaxed);
            let node_id = pid.wrapping_mul(4096).wrapping_add(n);
            let path = dir.join(format!("{node_id:08x}.sock"));
            match listen_at(&path) {
                Ok(s) => break (s, path, node_id),
                Err(e) if e.kind() == io::ErrorKind::AddrInUse => {
                    // A file of a dead node with the same id: remove it if nobody listens.
                    if connect_to(&path).is_err() {
                        let _ = std::fs::remove_file(&path);
                    }
                    if n > 1_000_000 {
                        return Err(io(e));
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::NotFound && recreated < 100 => {
                    // The bus's last node left between `private_dir` above and our bind, and
                    // removed the then empty directory (see Drop): create it again.
                    recreated += 1;
                    private_dir(&dir)?;
                }
                Err(e) => return Err(io(e)),
            }
        };
        let ep = Epoll::new().map_err(io)?;
        ep.add(listener.as_raw_fd()).map_err(io)?;
        // SAFETY: the epoll fd is owned by `ep`, which the AsyncFd owns and drops last; it is
        // never closed while registered.
        let epoll = unsafe { AsyncFd::register_with_interest(ep, tokio::io::Interest::READABLE) }
            .map_err(|e| io(e.into_parts().1))?;
        let mut bus = LocalBus {
            name: name.to_string(),
            dir,
            path,
            listener,
            epoll,
            inbound: Vec::new(),
            node_id,
            seq: 0,
            peers: Vec::new(),
            dir_mtime: None,
            last_scan: Instant::now(),
            rx: Rx::new(opts),
            packet: [0; HEADER + CANFD_MTU],
            rbuf: [0; HEADER + CANFD_MTU + 8],
        };
        bus.packet[0..4].copy_from_slice(MAGIC);
        bus.packet[4..8].copy_from_slice(&node_id.to_le_bytes());
        bus.refresh_peers(true);
        Ok(bus)
    }

    /// The bus name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// This node's id (as other nodes see it in [`super::BusEvent::Missed`]).
    pub fn node_id(&self) -> u32 {
        self.node_id
    }

    /// Number of other nodes currently known (rescans the bus directory).
    pub fn peer_count(&mut self) -> usize {
        self.refresh_peers(true);
        self.peers.len()
    }

    /// Counters.
    pub fn stats(&self) -> BusStats {
        self.rx.stats
    }

    fn refresh_peers(&mut self, force: bool) {
        let mtime = std::fs::metadata(&self.dir).and_then(|m| m.modified()).ok();
        // File-system timestamps are coarse (a kernel tick): a second change within the same
        // tick leaves the mtime unchanged, so a recent mtime always means "look again".
        let recent = mtime
            .and_then(|m| SystemTime::now().duration_since(m).ok())
            .is_none_or(|age| age < RECENT);
        if !force && !recent && mtime == self.dir_mtime && self.last_scan.elapsed() < RESCAN {
            return;
        }
        self.dir_mtime = mtime;
        self.last_scan = Instant::now();
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return;
        };
        let mut found: Vec<PathBuf> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "sock") && *p != self.path)
            .collect();
        found.sort();
        // Keep existing connections; add new peers (connected lazily on first send).
        let mut old: HashMap<PathBuf, Peer> =
            self.peers.drain(..).map(|p| (p.path.clone(), p)).collect();
        self.peers = found
            .into_iter()
            .map(|path| old.remove(&path).unwrap_or(Peer { path, conn: None }))
            .collect();
    }

    /// Send a frame to every other node (and to ourselves with `receive_own`).
    pub fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        self.refresh_peers(false);
        let ts = self.rx.send_time();
        let len = fill_packet(&mut self.packet, self.seq, ts, frame);
        self.seq += 1;
        let mut i = 0;
        while i < self.peers.len() {
            let peer = &mut self.peers[i];
            if peer.conn.is_none() {
                match connect_to(&peer.path) {
                    Ok(c) => peer.conn = Some(c),
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                        // Its accept backlog is full: it is not keeping up.
                        self.rx.stats.tx_dropped += 1;
                        i += 1;
                        continue;
                    }
                    Err(e) => {
                        if e.kind() == io::ErrorKind::ConnectionRefused {
                            let _ = std::fs::remove_file(&peer.path);
                        }
                        self.peers.remove(i);
                        self.rx.stats.peers_removed += 1;
                        continue;
                    }
                }
            }
            let fd = peer.conn.as_ref().map(|c| c.as_raw_fd()).unwrap_or(-1);
            match send_packet(fd, &self.packet[..len]) {
                Ok(_) => i += 1,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    self.rx.stats.tx_dropped += 1;
                    i += 1;
                }
                Err(_) => {
                    // Reset or broken pipe: the node died. Its file may remain if it was killed.
                    let dead = self.peers.remove(i);
                    if connect_to(&dead.path).is_err() {
                        let _ = std::fs::remove_file(&dead.path);
                    }
                    self.rx.stats.peers_removed += 1;
                }
            }
        }
        self.rx.stats.tx_frames += 1;
        self.rx.own(frame, ts);
        Ok(())
    }

    /// Accept new connections and read what is queued, without waiting: everything queued on
    /// every connection (up to a bound per connection), merged by send time. Packets from
    /// different senders thus come out in the order they were sent — a frame sent before
    /// another node reacted to a later one is read first — which keeps lockstep runs
    /// repeatable (a host command never overtakes the sensor set it followed).
    fn poll_sockets(&mut self) -> Result<bool, BusError> {
        let ioerr = |name: &str, err: io::Error| BusError::Io {
            bus: format!("local-sock:{name}"),
            err,
        };
        let new =
            accept_all(&self.listener, self.epoll.get_ref()).map_err(|e| ioerr(&self.name, e))?;
        self.inbound.extend(new);
        let mut any = false;
        let mut idx = 0;
        while idx < self.inbound.len() {
            let fd = self.inbound[idx].as_raw_fd();
            let mut closed = false;
            for _ in 0..PER_POLL {
                match recv_packet(fd, &mut self.rbuf) {
                    Ok(0) => {
                        // Orderly shutdown: the sender closed the connection.
                        closed = true;
                        break;
                    }
                    Ok(n) => {
                        let _ = self.rx.take(&self.rbuf[..n]);
                        any = true;
                    }
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                    Err(_) => {
                        closed = true;
                        break;
                    }
                }
            }
            if closed {
                self.epoll.get_ref().del(fd);
                self.inbound.remove(idx);
            } else {
                idx += 1;
            }
        }
        self.rx.flush();
        Ok(any)
    }

    /// Receive the next frame or event.
    pub async fn recv(&mut self) -> Result<BusItem, BusError> {
        loop {
            if let Some(it) = self.rx.pending.pop_front() {
                return Ok(it);
            }
            if self.poll_sockets()? {
                continue;
            }
            wait_readable(&self.epoll)
                .await
                .map_err(|err| BusError::Io {
                    bus: format!("local-sock:{}", self.name),
                    err,
                })?;
        }
    }

    /// Receive without waiting.
    pub fn try_recv(&mut self) -> Result<Option<BusItem>, BusError> {
        loop {
            if let Some(it) = self.rx.pending.pop_front() {
                return Ok(Some(it));
            }
            if !self.poll_sockets()? {
                return Ok(None);
            }
        }
    }
}

impl Drop for LocalBus {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        // The last node to leave removes the bus directory, or every run would leave one
        // behind. rmdir(2) removes only an empty directory, so a node still on the bus (its
        // socket file) keeps it, and a node joining at this moment finds it gone when it
        // binds and creates it again (`open_in`): the race is harmless.
        let _ = std::fs::remove_dir(&self.dir);
    }
}

#[cfg(test)]
mod fuzz {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: crate::shell::fuzz_cases(), ..ProptestConfig::default() })]

        /// Any datagram a peer could send, with or without the magic and a plausible header,
        /// is taken as a frame, an event or a counted malformed packet: never a panic, and a
        /// packet shorter than the header or without the magic is always counted malformed.
        #[test]
        fn arbitrary_packets_never_panic(
            magic in any::<bool>(),
            header in proptest::collection::vec(any::<u8>(), 0..HEADER + 80),
        ) {
            let mut d = header;
            if magic && d.len() >= 4 {
                d[..4].copy_from_slice(MAGIC);
            }
            let mut rx = Rx::new(BusOptions::default());
            let before = rx.stats.rx_malformed;
            let _ = rx.take(&d);
            // Whatever send time the packet claimed (u64::MAX too), ours still reads.
            let _ = rx.send_time();
            if d.len() < HEADER || &d[0..4] != MAGIC {
                prop_assert_eq!(rx.stats.rx_malformed, before + 1);
                prop_assert!(!rx.held());
            }
        }
    }
}
