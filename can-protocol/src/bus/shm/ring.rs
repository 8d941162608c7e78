//! The shared-memory ring of one `local:` node (its layout, the single writer's seqlock, a
//! reader's copy, the published read cursors) and the hello that hands a ring's descriptor to
//! a peer (`SCM_RIGHTS`). See the parent module for how nodes use them.

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::sync::atomic::{fence, AtomicU32, AtomicU64, Ordering};

use super::super::local::{cvt, HEADER};
use crate::frame::CANFD_MTU;

/// Slots per ring: 16 384 frames, 2 MiB (a container's `/dev/shm` is often 64 MiB, and a
/// campaign with `-j 2` has six nodes). The plant of the paper scenario writes about 16 000
/// frames per simulated second: a second of simulated time, or about 90 ms of wall time at
/// 11× real time, that a reader may fall behind before it loses a frame. The recorder never
/// lags more than the runner's pace (50 ms simulated, about 800 frames).
pub const RING_SLOTS: u64 = 1 << 14;
const SLOT_BYTES: usize = 128;
/// Packet words per slot (24-byte header + the largest kernel frame, rounded up).
pub(super) const SLOT_WORDS: usize = (HEADER + CANFD_MTU).div_ceil(8);
const RING_HEADER: usize = 2048;
const RING_MAGIC: u64 = u64::from_le_bytes(*b"AMBRING2");
/// Peers whose read cursors a node publishes in its ring's header (a bus has a handful of
/// nodes; beyond this many a player does not wait for this reader, see [`RingHeader`]).
pub(super) const CURSORS: usize = 64;
/// The stamp of a slot being written.
const BUSY: u64 = u64::MAX;

/// The header of a ring, at the start of its file. Each word has its own cache line where two
/// processes write it.
#[repr(C)]
pub(super) struct RingHeader {
    pub(super) magic: AtomicU64,
    pub(super) slots: AtomicU64,
    pub(super) node_id: AtomicU64,
    _pad0: [u64; 5],
    /// Frames written so far (the next sequence number).
    pub(super) head: AtomicU64,
    _pad1: [u64; 7],
    /// 1 while the ring's owner sleeps waiting for frames: a writer clears it and rings the
    /// owner's bell.
    pub(super) parked: AtomicU32,
    /// 1 when the ring's owner reads the bus (every node but a player, see
    /// [`BusOptions::pace_to_readers`]).
    pub(super) reader: AtomicU32,
    /// 1 when the owner reads more peers than [`CURSORS`]: a peer without an entry is then
    /// read without being published, and a player does not wait for this reader.
    pub(super) cursors_full: AtomicU32,
    _pad2: [u32; 13],
    /// How far the owner has read each peer's ring: written by the owner only, after each
    /// poll; read by a player before it overwrites a slot.
    pub(super) cursors: [Cursor; CURSORS],
}

/// One published read cursor: whose ring, and the next sequence number the owner will read.
#[repr(C)]
pub(super) struct Cursor {
    /// The peer's node id + 1; 0 for a free entry.
    pub(super) peer: AtomicU64,
    pub(super) cursor: AtomicU64,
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
pub(super) struct Ring {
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
    pub(super) fn create(path: &Path, node_id: u32) -> io::Result<(Ring, OwnedFd)> {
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
    pub(super) fn open_path(path: &Path, node_id: u32) -> Option<Ring> {
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .ok()?;
        Self::open(&OwnedFd::from(f), node_id)
    }

    /// Map a peer's ring from the descriptor its hello carried; `None` unless it is a ring of
    /// this layout that belongs to `node_id`.
    pub(super) fn open(fd: &OwnedFd, node_id: u32) -> Option<Ring> {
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

    pub(super) fn header(&self) -> &RingHeader {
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

    /// Publish every packet below `head`: readers see them from now on, all at once.
    pub(super) fn publish(&self, head: u64) {
        self.header().head.store(head, Ordering::Release);
    }

    /// Write packet `seq` into its slot without moving the head (the single writer only): a
    /// reader sees it only once [`Ring::publish`] passes it.
    pub(super) fn write_unpublished(&self, seq: u64, packet: &[u8]) {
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
    }

    /// Copy packet `seq` into `out`: its length, or `None` when the slot no longer (or not
    /// yet) holds it.
    pub(super) fn read(&self, seq: u64, out: &mut [u8; SLOT_WORDS * 8]) -> Option<usize> {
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

/// A node's bell in bus directory `dir`: `<node-id>.bell` (its ring is `<node-id>.ring`).
pub(super) fn bell_path(dir: &Path, node_id: u32) -> PathBuf {
    dir.join(format!("{node_id:08x}.bell"))
}

/// Remove a node's files: its bell and, next to it, its ring.
pub(super) fn remove_node_files(bell: &Path) {
    let _ = std::fs::remove_file(bell);
    let _ = std::fs::remove_file(bell.with_extension("ring"));
}

/// Hello packet: magic, then the sender's node id (its ring's fd rides along).
pub(super) const HELLO: &[u8; 4] = b"AMBH";

/// Send our hello with our ring's descriptor.
pub(super) fn send_hello(fd: RawFd, node_id: u32, ring: RawFd) -> io::Result<()> {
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
pub(super) fn recv_msg(fd: RawFd, buf: &mut [u8]) -> io::Result<(usize, Option<OwnedFd>)> {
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
