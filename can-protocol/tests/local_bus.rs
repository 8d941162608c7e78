//! The two local transports, `local:` (shared-memory rings) and `local-sock:` (Unix sockets):
//! ordering, loopback, filters, isolation, privacy, stalled and dead nodes, and frames crossing
//! process boundaries (the `amb-can` tool as the other process). The tests both must pass are
//! written once (`both!`) and instantiated for each.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use can_protocol::bus::local::{max_name_len, LocalBus};
use can_protocol::bus::shm::{ShmBus, RING_SLOTS};
use can_protocol::bus::{BusEvent, BusItem, BusOptions, Filter, MAX_NAME_LEN};
use can_protocol::candump::format_frame;
use can_protocol::frame::{CanFrame, CanId};

fn tmp_base(tag: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("amb-lb-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    p
}

fn frame(i: u32) -> CanFrame {
    if i.is_multiple_of(3) {
        CanFrame::fd(
            CanId::Standard((i % 0x7FF) as u16),
            &[(i & 0xFF) as u8; 12],
            true,
        )
        .unwrap()
    } else {
        CanFrame::classic(CanId::Extended(i), &i.to_le_bytes()).unwrap()
    }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// The API both transports have (the tests below use nothing else).
trait Node: Sized {
    fn open_in(
        base: &Path,
        name: &str,
        opts: BusOptions,
    ) -> Result<Self, can_protocol::bus::BusError>;
    fn send(&mut self, f: &CanFrame) -> Result<(), can_protocol::bus::BusError>;
    async fn recv(&mut self) -> Result<BusItem, can_protocol::bus::BusError>;
    fn try_recv(&mut self) -> Result<Option<BusItem>, can_protocol::bus::BusError>;
    fn stats(&self) -> can_protocol::bus::BusStats;
}

macro_rules! node {
    ($t:ty) => {
        impl Node for $t {
            fn open_in(
                base: &Path,
                name: &str,
                opts: BusOptions,
            ) -> Result<Self, can_protocol::bus::BusError> {
                <$t>::open_in(base, name, opts)
            }
            fn send(&mut self, f: &CanFrame) -> Result<(), can_protocol::bus::BusError> {
                <$t>::send(self, f)
            }
            async fn recv(&mut self) -> Result<BusItem, can_protocol::bus::BusError> {
                <$t>::recv(self).await
            }
            fn try_recv(&mut self) -> Result<Option<BusItem>, can_protocol::bus::BusError> {
                <$t>::try_recv(self)
            }
            fn stats(&self) -> can_protocol::bus::BusStats {
                <$t>::stats(self)
            }
        }
    };
}
node!(LocalBus);
node!(ShmBus);

async fn recv_frame<B: Node>(b: &mut B) -> CanFrame {
    loop {
        match tokio::time::timeout(Duration::from_secs(5), b.recv())
            .await
            .expect("frame within 5 s")
            .unwrap()
        {
            BusItem::Frame(r) => return r.frame,
            BusItem::Event(_) => {}
        }
    }
}

fn order_loopback_filters_isolation_privacy<B: Node>(tag: &str) {
    rt().block_on(async {
        let base = tmp_base(&format!("basic-{tag}"));
        let mut a = B::open_in(
            &base,
            "one",
            BusOptions {
                receive_own: true,
                ..Default::default()
            },
        )
        .unwrap();
        let mut b = B::open_in(&base, "one", BusOptions::default()).unwrap();
        let mut c = B::open_in(
            &base,
            "one",
            BusOptions {
                filters: vec![Filter::standard(0x003)],
                ..Default::default()
            },
        )
        .unwrap();
        let mut other = B::open_in(&base, "two", BusOptions::default()).unwrap();
        for d in [base.clone(), base.join("one")] {
            let mode = std::fs::metadata(&d).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o700, "{}", d.display());
        }
        for i in 0..300 {
            a.send(&frame(i)).unwrap();
        }
        for i in 0..300 {
            assert_eq!(recv_frame(&mut b).await, frame(i), "order at {i}");
        }
        // Own frames come back marked own, in order.
        for i in 0..300 {
            match a.try_recv().unwrap().unwrap() {
                BusItem::Frame(r) => {
                    assert!(r.own);
                    assert_eq!(r.frame, frame(i));
                }
                e => panic!("{e:?}"),
            }
        }
        // Filter: only 0x003 (standard) passes: frame(3).
        assert_eq!(recv_frame(&mut c).await, frame(3));
        assert!(c.try_recv().unwrap().is_none());
        // Isolation: bus "two" saw nothing.
        assert!(other.try_recv().unwrap().is_none());
        assert_eq!(b.stats().tx_dropped, 0);
        // b's frames reach a but not b itself.
        b.send(&frame(1)).unwrap();
        assert_eq!(recv_frame(&mut a).await, frame(1));
        assert!(b.try_recv().unwrap().is_none());
        other.send(&frame(2)).unwrap();
        drop((a, b, c, other));
        let _ = std::fs::remove_dir_all(&base);
    });
}

fn the_last_node_to_leave_removes_the_bus_directory<B: Node>(tag: &str) {
    rt().block_on(async {
        let base = tmp_base(&format!("rmdir-{tag}"));
        let dir = base.join("gone");
        let a = B::open_in(&base, "gone", BusOptions::default()).unwrap();
        let b = B::open_in(&base, "gone", BusOptions::default()).unwrap();
        drop(a);
        assert!(dir.is_dir(), "a node is still on the bus");
        drop(b);
        assert!(!dir.exists(), "{} left behind", dir.display());
        // A node joining later creates it again, and takes it away again.
        let c = B::open_in(&base, "gone", BusOptions::default()).unwrap();
        assert!(dir.is_dir());
        drop(c);
        assert!(!dir.exists());
        let _ = std::fs::remove_dir_all(&base);
    });
}

fn a_name_of_the_advertised_length_fits_the_socket_path<B: Node>(tag: &str) {
    rt().block_on(async {
        // A base long enough that the socket path, not MAX_NAME_LEN, limits the name.
        let mut base = tmp_base(&format!("limit-{tag}")).into_os_string();
        while base.len() < 60 {
            base.push("x");
        }
        let base = PathBuf::from(base);
        let _ = std::fs::remove_dir_all(&base);
        let max = max_name_len(&base);
        assert!(max > 0 && max < MAX_NAME_LEN, "{max}");
        let fits = B::open_in(&base, &"n".repeat(max), BusOptions::default());
        assert!(fits.is_ok(), "{:?}", fits.as_ref().err());
        drop(fits);
        let e = B::open_in(&base, &"n".repeat(max + 1), BusOptions::default());
        assert!(e.is_err(), "one byte more must not fit");
        let _ = std::fs::remove_dir_all(&base);
    });
}

/// The tests both transports must pass, once per transport (`sock::…`, `shm::…`).
macro_rules! both {
    ($m:ident, $t:ty) => {
        mod $m {
            use super::*;

            #[test]
            fn order_loopback_filters_isolation_privacy() {
                super::order_loopback_filters_isolation_privacy::<$t>(stringify!($m));
            }

            #[test]
            fn the_last_node_to_leave_removes_the_bus_directory() {
                super::the_last_node_to_leave_removes_the_bus_directory::<$t>(stringify!($m));
            }

            #[test]
            fn a_name_of_the_advertised_length_fits_the_socket_path() {
                super::a_name_of_the_advertised_length_fits_the_socket_path::<$t>(stringify!($m));
            }
        }
    };
}
both!(sock, LocalBus);
both!(shm, ShmBus);

#[test]
fn sock_stalled_receiver_never_blocks_others_and_drops_are_counted() {
    rt().block_on(async {
        let base = tmp_base("stall");
        let mut tx = LocalBus::open_in(&base, "s", BusOptions::default()).unwrap();
        let mut live = LocalBus::open_in(&base, "s", BusOptions::default()).unwrap();
        let mut stalled = LocalBus::open_in(&base, "s", BusOptions::default()).unwrap();
        // Send until the stalled node's connection buffer is full, plus as many again.
        let mut n = 0u32;
        let mut got = 0u32;
        let mut full_at = None;
        while full_at.is_none_or(|f: u32| n < 2 * f) {
            assert!(n < 1_000_000, "a stalled node's buffer must fill");
            tx.send(&frame(n)).unwrap();
            n += 1;
            if full_at.is_none() && tx.stats().tx_dropped > 0 {
                full_at = Some(n);
            }
            // The live node keeps up; the stalled one never reads.
            while let Some(it) = live.try_recv().unwrap() {
                if let BusItem::Frame(r) = it {
                    assert_eq!(r.frame, frame(got));
                    got += 1;
                }
            }
        }
        while got < n {
            assert_eq!(recv_frame(&mut live).await, frame(got));
            got += 1;
        }
        let dropped = tx.stats().tx_dropped;
        assert!(dropped > 0);
        // The stalled node now reads: what it lost is reported as a Missed event with the
        // same count the sender recorded.
        let mut missed = 0;
        let mut frames = 0;
        while let Some(it) = stalled.try_recv().unwrap() {
            match it {
                BusItem::Frame(_) => frames += 1,
                BusItem::Event(BusEvent::Missed { frames: m, sender }) => {
                    assert_eq!(sender, tx.node_id());
                    missed += m;
                }
                e => panic!("{e:?}"),
            }
        }
        // Frames lost at the tail (after the last one it got) are not yet visible as a gap.
        tx.send(&frame(0)).unwrap();
        while let Some(it) = stalled.try_recv().unwrap() {
            match it {
                BusItem::Frame(_) => frames += 1,
                BusItem::Event(BusEvent::Missed { frames: m, .. }) => missed += m,
                e => panic!("{e:?}"),
            }
        }
        assert_eq!(missed, dropped);
        assert_eq!(frames + missed, u64::from(n) + 1);
        let _ = std::fs::remove_dir_all(&base);
    });
}

fn spawn_dump(base: &Path, bus: &str, n: usize, ready: &Path) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_amb-can"))
        .args([
            "dump",
            bus,
            "-n",
            &n.to_string(),
            "--idle-timeout",
            "10",
            "--ready-file",
        ])
        .arg(ready)
        .env("XDG_RUNTIME_DIR", base)
        .stdout(Stdio::piped())
        .spawn()
        .expect("amb-can binary (cargo builds it for this test)")
}

fn wait_for(p: &Path) {
    for _ in 0..500 {
        if p.exists() {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("{} never appeared", p.display());
}

/// A temporary runtime directory `tag` with an `amb-can dump` of `n` frames on `bus`, and a
/// second dump on it killed (it leaves its files behind): (runtime dir, bus base dir, the
/// live dump).
fn dump_and_dead_node(tag: &str, bus: &str, n: usize) -> (PathBuf, PathBuf, std::process::Child) {
    let xdg = tmp_base(tag);
    std::fs::create_dir_all(&xdg).unwrap();
    let base = xdg.join("amb-hil");
    let ready = xdg.join("ready");
    let child = spawn_dump(&xdg, bus, n, &ready);
    wait_for(&ready);
    let ready2 = xdg.join("ready2");
    let mut doomed = spawn_dump(&xdg, bus, 1_000_000, &ready2);
    wait_for(&ready2);
    doomed.kill().unwrap();
    doomed.wait().unwrap();
    (xdg, base, child)
}

/// The dump exits with frames 0..n, in order, each as the candump line of `frame(i)`.
fn assert_dump_got(child: std::process::Child, n: usize) {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), n);
    for (i, l) in lines.iter().enumerate() {
        let want = format_frame(&frame(i as u32));
        assert!(
            l.ends_with(&format!(" p {want}")),
            "line {i}: {l} (want {want})"
        );
    }
}

#[test]
fn sock_frames_cross_processes_in_order_and_dead_nodes_are_dropped() {
    let n = 200;
    // A dump of n frames, and a second process that dies without cleaning up.
    let (xdg, base, child) = dump_and_dead_node("proc-sock", "local-sock:p", n);
    rt().block_on(async {
        let mut tx = LocalBus::open_in(&base, "p", BusOptions::default()).unwrap();
        assert_eq!(tx.peer_count(), 2, "live dump + dead node's socket file");
        // All frames but the last: the dump exits (removing its socket file) only once it
        // has the n-th, so here it is still on the bus and the count below sees it.
        for i in 0..n as u32 - 1 {
            tx.send(&frame(i)).unwrap();
        }
        assert_eq!(tx.stats().peers_removed, 1, "the dead node is dropped");
        assert_eq!(tx.peer_count(), 1, "and its socket file removed");
        tx.send(&frame(n as u32 - 1)).unwrap();
    });
    assert_dump_got(child, n);
    let _ = std::fs::remove_dir_all(&xdg);
}

#[test]
fn shm_a_reader_a_whole_ring_behind_sees_the_gap_and_nobody_waits() {
    rt().block_on(async {
        let base = tmp_base("stall-shm");
        let mut tx = ShmBus::open_in(&base, "s", BusOptions::default()).unwrap();
        let mut live = ShmBus::open_in(&base, "s", BusOptions::default()).unwrap();
        let mut stalled = ShmBus::open_in(&base, "s", BusOptions::default()).unwrap();
        while tx.peer_count() < 2 || live.peer_count() < 2 || stalled.peer_count() < 2 {
            tokio::task::yield_now().await;
        }
        // The stalled node reads the first frame, then nothing while the sender writes a
        // whole ring and 5000 frames more; the live node keeps up.
        let n = RING_SLOTS as u32 + 5000;
        tx.send(&frame(0)).unwrap();
        assert_eq!(recv_frame(&mut stalled).await, frame(0));
        let mut got = 0u32;
        for i in 1..n {
            tx.send(&frame(i)).unwrap();
            if i % 1000 == 0 {
                while let Some(it) = live.try_recv().unwrap() {
                    if let BusItem::Frame(r) = it {
                        assert_eq!(r.frame, frame(got));
                        got += 1;
                    }
                }
            }
        }
        while got < n {
            assert_eq!(recv_frame(&mut live).await, frame(got));
            got += 1;
        }
        assert_eq!(
            tx.stats().tx_dropped,
            0,
            "a writer never knows of slow readers"
        );
        // What was overwritten before the stalled node read it: frames 1 .. n - RING_SLOTS,
        // one Missed event with that count from the sender, then the last RING_SLOTS frames.
        let want_missed = u64::from(n) - RING_SLOTS - 1;
        match stalled.try_recv().unwrap().unwrap() {
            BusItem::Event(BusEvent::Missed { sender, frames }) => {
                assert_eq!(sender, tx.node_id());
                assert_eq!(frames, want_missed);
            }
            e => panic!("{e:?}"),
        }
        for i in (n - RING_SLOTS as u32)..n {
            match stalled.try_recv().unwrap().unwrap() {
                BusItem::Frame(r) => assert_eq!(r.frame, frame(i), "frame {i}"),
                e => panic!("{e:?}"),
            }
        }
        assert!(stalled.try_recv().unwrap().is_none());
        assert_eq!(stalled.stats().rx_missed, want_missed);
        let _ = std::fs::remove_dir_all(&base);
    });
}

/// Send frame `i` as a player does: wait for room, then send.
async fn paced(tx: &mut ShmBus, i: u32) {
    tx.wait_for_readers().await.unwrap();
    tx.send(&frame(i)).unwrap();
}

#[test]
fn shm_a_player_waits_for_readers_not_for_players_and_not_for_the_gone() {
    rt().block_on(async {
        let base = tmp_base("pace-shm");
        let player = BusOptions {
            pace_to_readers: true,
            ..BusOptions::default()
        };
        let mut tx = ShmBus::open_in(&base, "p", player.clone()).unwrap();
        let other_player = ShmBus::open_in(&base, "p", player).unwrap();
        let mut reader = ShmBus::open_in(&base, "p", BusOptions::default()).unwrap();
        while tx.peer_count() < 2 || reader.peer_count() < 2 {
            tokio::task::yield_now().await;
        }
        // A whole ring fits without waiting (the other player reads nothing and is not
        // waited for); frame RING_SLOTS would overwrite frame 0, which the reader has not read.
        let ring = RING_SLOTS as u32;
        for i in 0..ring {
            tokio::time::timeout(Duration::from_secs(5), paced(&mut tx, i))
                .await
                .expect("a ring's worth never waits");
        }
        let blocked = tokio::time::timeout(Duration::from_millis(300), tx.wait_for_readers()).await;
        assert!(blocked.is_err(), "the next frame waits for the reader");
        // The reader takes one frame: its poll copies every slot written so far out of the
        // ring (into its queue), so exactly one more ring fits.
        assert_eq!(recv_frame(&mut reader).await, frame(0));
        for i in ring..2 * ring {
            tokio::time::timeout(Duration::from_secs(5), paced(&mut tx, i))
                .await
                .expect("room for what was read");
        }
        let blocked = tokio::time::timeout(Duration::from_millis(300), tx.wait_for_readers()).await;
        assert!(blocked.is_err(), "and no more");
        // The reader leaves: the player is no longer held (its connection closes).
        drop(reader);
        tokio::time::timeout(Duration::from_secs(5), tx.wait_for_readers())
            .await
            .expect("a reader that left holds nobody")
            .unwrap();
        assert_eq!(tx.stats().tx_dropped, 0);
        drop(other_player);
        let _ = std::fs::remove_dir_all(&base);
    });
}

#[test]
fn shm_a_node_that_joins_sends_and_leaves_at_once_is_read_to_the_end() {
    rt().block_on(async {
        let base = tmp_base("brief-shm");
        let mut stay = ShmBus::open_in(&base, "b", BusOptions::default()).unwrap();
        {
            let mut brief = ShmBus::open_in(&base, "b", BusOptions::default()).unwrap();
            for i in 0..50 {
                brief.send(&frame(i)).unwrap();
            }
        }
        // Its bell is gone and it never heard from us: its ring came with its hello.
        for i in 0..50 {
            assert_eq!(recv_frame(&mut stay).await, frame(i));
        }
        assert!(stay.try_recv().unwrap().is_none());
        assert_eq!(stay.peer_count(), 0, "and it is let go");
        let _ = std::fs::remove_dir_all(&base);
    });
}

#[test]
fn shm_frames_cross_processes_in_order_and_dead_nodes_are_removed() {
    let n = 200;
    // A dump of n frames, and a second process that dies without cleaning up: its bell stays
    // behind.
    let (xdg, base, child) = dump_and_dead_node("proc-shm", "local:p", n);
    let bells = |dir: &Path| {
        std::fs::read_dir(dir)
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .path()
                    .extension()
                    .is_some_and(|x| x == "bell")
            })
            .count()
    };
    // The live dump sees the dead one's connection close and its bell refuse, and removes its
    // files — when it had taken the dead one's hello before the kill; otherwise they stay
    // until the next node joins. A bell nobody listens at (a node killed with nobody on the
    // bus) is removed by the next node to join, too.
    let t0 = std::time::Instant::now();
    while bells(&base.join("p")) > 1 && t0.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let left = bells(&base.join("p")) as u64 - 1;
    assert!(left <= 1, "the live dump's bell and at most the dead one's");
    dead_socket(&base.join("p").join("0000dead.bell"));
    rt().block_on(async {
        let mut tx = ShmBus::open_in(&base, "p", BusOptions::default()).unwrap();
        assert_eq!(
            tx.stats().peers_removed,
            1 + left,
            "the dead nodes' bells refused"
        );
        assert_eq!(bells(&base.join("p")), 2, "the dump's and ours");
        while tx.peer_count() < 1 {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        // Pauses let the dump park, so that frames also wake it through its bell.
        for i in 0..n as u32 {
            tx.send(&frame(i)).unwrap();
            if i % 20 == 0 {
                tokio::time::sleep(Duration::from_millis(3)).await;
            }
        }
    });
    assert_dump_got(child, n);
    let _ = std::fs::remove_dir_all(&xdg);
}

#[test]
fn shm_a_reader_killed_mid_run_is_swept_by_the_node_that_stays() {
    // A node on the bus, a dump that joins it and is SIGKILLed: the node's next polls see the
    // connection close and the bell refuse, and remove the dump's bell and ring, with nobody
    // joining or leaving afterwards.
    let xdg = tmp_base("killed-reader");
    std::fs::create_dir_all(&xdg).unwrap();
    let base = xdg.join("amb-hil");
    let dir = base.join("k");
    let files = || std::fs::read_dir(&dir).unwrap().count();
    rt().block_on(async {
        let mut tx = ShmBus::open_in(&base, "k", BusOptions::default()).unwrap();
        let ready = xdg.join("ready");
        let mut dump = spawn_dump(&xdg, "local:k", 1_000_000, &ready);
        wait_for(&ready);
        while tx.peer_count() < 1 {
            tx.try_recv().unwrap();
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        tx.send(&frame(0)).unwrap();
        assert_eq!(files(), 4, "two bells, two rings");
        dump.kill().unwrap();
        dump.wait().unwrap();
        let t0 = std::time::Instant::now();
        while files() > 2 && t0.elapsed() < Duration::from_secs(5) {
            tx.try_recv().unwrap();
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert_eq!(files(), 2, "only our bell and ring are left");
        assert_eq!(tx.stats().peers_removed, 1);
        assert_eq!(tx.peer_count(), 0);
        tx.send(&frame(1)).unwrap();
    });
    let _ = std::fs::remove_dir_all(&xdg);
}

/// Bind a Unix seqpacket socket at `path` and close it: a file a connection is refused at,
/// as a killed node leaves it.
fn dead_socket(path: &Path) {
    let l = std::os::unix::net::UnixListener::bind(path).unwrap();
    drop(l);
}

/// Set a file's modification time `secs` into the past.
fn age(path: &Path, secs: i64) {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime into a valid struct; utimensat on a valid path with two timespecs.
    unsafe {
        libc::clock_gettime(libc::CLOCK_REALTIME, &mut now);
        now.tv_sec -= secs;
        let times = [now, now];
        assert_eq!(
            libc::utimensat(libc::AT_FDCWD, c.as_ptr(), times.as_ptr(), 0),
            0
        );
    }
}

#[test]
fn the_sweep_takes_a_node_killed_while_it_joined_but_not_one_joining_now() {
    let base = tmp_base("sweep");
    let mk = |name: &str, binding_age: i64| {
        let d = base.join(name);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("00001000.ring"), b"ring").unwrap();
        let b = d.join("00001000.binding");
        dead_socket(&b);
        age(&b, binding_age);
        d
    };
    // Killed between bind and link a minute ago: swept. Binding this instant: left.
    let killed = mk("hil-1-1-killed", 60);
    let joining = mk("hil-1-2-joining", 0);
    // A dead node's bell beside its ring: swept (as before).
    let dead = base.join("hil-1-3-dead");
    std::fs::create_dir_all(&dead).unwrap();
    dead_socket(&dead.join("00002000.bell"));
    std::fs::write(dead.join("00002000.ring"), b"ring").unwrap();
    let removed = can_protocol::bus::local::sweep_dead_buses(&base, |n| n.starts_with("hil-1-"));
    assert_eq!(removed, 2);
    assert!(!killed.exists() && !dead.exists());
    assert!(
        joining.join("00001000.binding").exists(),
        "a node joining now is left alone"
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// A causal reader (the runner's recorder) never delivers an answer before the frame it
/// answers, also when that frame came from a node that joined a moment ago and whose hello
/// the reader has not taken in yet. Twenty late joiners, each asking once, while the reader
/// polls all the time: a reader that delivered what it read before it looked at its sockets
/// again would hand out some answers first (it knows only the answering node then).
#[test]
fn a_causal_reader_gives_an_answer_to_a_late_joiner_after_the_frame_it_answers() {
    const ROUNDS: u8 = 20;
    let base = tmp_base("causal");
    let causal = BusOptions {
        causal_order: true,
        ..Default::default()
    };
    let reader_rt = rt();
    let mut reader = {
        let _in = reader_rt.enter();
        ShmBus::open_in(&base, "c", causal).unwrap()
    };
    let side = base.clone();
    let mut asking = Some(std::thread::spawn(move || {
        rt().block_on(async {
            let mut answerer = ShmBus::open_in(&side, "c", BusOptions::default()).unwrap();
            for i in 0..ROUNDS {
                let mut joiner = ShmBus::open_in(&side, "c", BusOptions::default()).unwrap();
                let question = CanFrame::classic(CanId::Standard(0x100), &[i]).unwrap();
                joiner.send(&question).unwrap();
                assert_eq!(recv_frame(&mut answerer).await, question);
                let answer = CanFrame::classic(CanId::Standard(0x200), &[i]).unwrap();
                answerer.send(&answer).unwrap();
                // The next joiner comes after the reader has had a moment for this one.
                tokio::time::sleep(Duration::from_millis(3)).await;
                drop(joiner);
            }
        })
    }));
    let mut seen = Vec::new();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while seen.len() < 2 * usize::from(ROUNDS) {
        assert!(std::time::Instant::now() < deadline, "{seen:x?}");
        if asking.as_ref().is_some_and(|a| a.is_finished()) {
            // A panic there fails the test at once (its message is above), not at the deadline.
            asking
                .take()
                .unwrap()
                .join()
                .expect("the asking side failed");
        }
        if let Some(BusItem::Frame(r)) = reader.try_recv().unwrap() {
            seen.push((r.frame.id().raw(), r.frame.data()[0]));
        }
    }
    if let Some(a) = asking {
        a.join().expect("the asking side failed");
    }
    let expected: Vec<(u32, u8)> = (0..ROUNDS).flat_map(|i| [(0x100, i), (0x200, i)]).collect();
    assert_eq!(seen, expected, "every question before its answer");
    drop(reader);
    let _ = std::fs::remove_dir_all(&base);
}
