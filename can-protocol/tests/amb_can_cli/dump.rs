//! `amb-can dump`: process tests.

use super::*;

// ---------------------------------------------------------------------------------------------
// dump

/// A path as a command-line argument (test paths are UTF-8).
pub(crate) fn arg(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn dump_stops_after_n_frames_or_when_idle() {
    let b = Bench::new("dumpn");
    let dump = b.dump(2);
    let t0 = now_us();
    let sent = b.run(&["send", b.spec(), "123#01", "123#02", "123#03"]);
    assert!(sent.status.success(), "{sent:?}");
    let t1 = now_us();
    // -n 2: the first two frames, then it exits by itself (status 0).
    assert_eq!(
        dumped_frames(&dump.finish(), &b.bus, t0, t1),
        ["123#01", "123#02"]
    );

    // --idle-timeout on a quiet bus: no output, status 0.
    let quiet = b.peer("dump", &["--idle-timeout", "0.2"]).finish();
    assert!(quiet.status.success(), "{quiet:?}");
    assert!(
        quiet.stdout.is_empty() && quiet.stderr.is_empty(),
        "{quiet:?}"
    );
}

#[test]
fn dump_rejects_bad_input() {
    let b = Bench::new("dumpbad");
    for (bus, names) in [
        ("tcp:x", &["tcp:x", "unknown transport"][..]),
        ("vcan0", &["vcan0"][..]),
        ("local:a/b", &["local:a/b"][..]),
        ("local:", &["local:"][..]),
        // A SocketCAN interface that does not exist: a runtime error naming it (the reason
        // depends on the host: no such device, or no CAN support at all).
        ("socketcan:ambnosuch0", &["socketcan:ambnosuch0"][..]),
    ] {
        assert_error(&b.run(&["dump", bus, "--idle-timeout", "1"]), names, bus);
    }
    let missing = b.xdg.join("no-such-dir").join("ready");
    assert_error(
        &b.run(&[
            "dump",
            b.spec(),
            "--idle-timeout",
            "1",
            "--ready-file",
            arg(&missing),
        ]),
        &[arg(&missing)],
        "ready file in a missing directory",
    );
    assert_error(
        &b.run(&["dump", b.spec(), "--idle-timeout", "soon"]),
        &["soon", "--idle-timeout"],
        "idle timeout not a number",
    );
    assert_error(
        &b.run(&["dump", b.spec(), "-n", "x3"]),
        &["x3"],
        "bad count",
    );
}

#[test]
fn dump_rejects_a_bad_idle_timeout_without_panicking() {
    let b = Bench::new("dumpidle");
    for t in ["--idle-timeout=-1", "--idle-timeout=nan"] {
        assert_error(&b.run(&["dump", b.spec(), t]), &["idle"], t);
    }
}

#[test]
fn dump_reports_frames_lost_a_whole_ring_behind() {
    // On `local:` a writer that does not wait (`play --no-wait`, every node but a player)
    // never learns of a slow reader: the reader that fell a whole ring behind must say so
    // itself, with the exact count, in the log where the gap is (a `#` comment line, which
    // canplayer and our reader skip) and on stderr, and fail when asked to.
    let ring = can_protocol::bus::shm::RING_SLOTS as usize;
    let n = ring + 4321;
    let b = Bench::new("ringloss");
    let (played, out) = play_past_a_stopped_dump(&b, n, &["--no-wait"], &["--fail-on-loss"]);
    assert!(played.status.success(), "{played:?}");
    assert!(
        !out.status.success(),
        "the dump has holes and --fail-on-loss"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("missed {} frames", n - ring)),
        "{err}"
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    let gap = lines.next().unwrap();
    assert!(
        gap.starts_with(&format!("# missed {} frames from node ", n - ring)),
        "{gap}"
    );
    assert_eq!(
        lines.clone().count(),
        ring,
        "the newest ring of frames is kept"
    );
    assert!(
        lines
            .next()
            .unwrap()
            .ends_with(&format!("#{:08X}", n - ring)),
        "the oldest kept frame follows the gap"
    );
    // The log with its comment reads back, frames only.
    let back = can_protocol::candump::read_log(text.as_bytes(), "dump").unwrap();
    assert_eq!(back.len(), ring);
    // Without --fail-on-loss the same gap is reported and the dump exits 0.
    let b = Bench::new("ringloss0");
    let (_, out) = play_past_a_stopped_dump(&b, n, &["--no-wait"], &[]);
    assert!(out.status.success(), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("# missed "));
}

#[test]
fn a_dump_with_holes_stopped_by_a_signal_still_fails_on_loss() {
    // Ended by SIGINT (as a soak or a user ends it) instead of its idle timeout, a dump that
    // fell a whole ring behind and was asked to fail on loss exits 1 and says how many frames
    // it missed; the same dump without a gap exits 0 (the signal itself is no failure).
    let n = can_protocol::bus::shm::RING_SLOTS as usize + 4321;
    let ring = can_protocol::bus::shm::RING_SLOTS as usize;
    for (tag, frames, fails) in [("siglossy", n, true), ("sigclean", 100, false)] {
        let b = Bench::new(tag);
        let file = super::play::numbered_log(&b, frames);
        let dump = b.peer("dump", &["--fail-on-loss"]);
        stop(dump.pid());
        let played = b.run(&["play", b.spec(), arg(&file), "--fast", "--no-wait"]);
        assert!(played.status.success(), "{played:?}");
        resume(dump.pid());
        // Let it read what the ring holds, then interrupt it.
        std::thread::sleep(Duration::from_millis(500));
        // SAFETY: kill(2) on the pid of a child this test spawned and still owns.
        assert_eq!(
            unsafe { libc::kill(dump.pid() as libc::pid_t, libc::SIGINT) },
            0
        );
        let out = dump.finish();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(!out.status.success(), fails, "{tag}: {out:?}");
        if fails {
            assert!(
                err.contains(&format!("missed {} frames", n - ring)),
                "{err}"
            );
        }
    }
}
