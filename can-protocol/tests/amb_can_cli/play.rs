//! `amb-can play`: process tests.

use super::*;

// ---------------------------------------------------------------------------------------------
// play

#[test]
fn play_delivers_every_frame_in_order_keeping_its_timing() {
    let b = Bench::new("play");
    // Offsets from the first frame, µs, and frames; the error frame is not replayed.
    let log = [
        (0, "123#DEADBEEF"),
        (50_000, "1F334455#1122334455667788"),
        (100_000, "20000080#0000000000000000"),
        (120_000, "213##711"),
        (150_000, "7FF#R8"),
        (200_000, "00000123#"),
        (300_000, &*format!("120##5{}", "AA".repeat(32))),
        (300_000, "5AA#00"),
    ];
    let base = 1_700_000_000_000_000u64;
    let text: String = log
        .iter()
        .map(|(dt, f)| {
            let t = base + dt;
            format!("({}.{:06}) vcan0 {f}\n", t / 1_000_000, t % 1_000_000)
        })
        .collect();
    let file = b.file("run.log", &text);
    let want: Vec<(u64, &str)> = log
        .iter()
        .filter(|(_, f)| !f.starts_with("20000080"))
        .map(|(dt, f)| (*dt, *f))
        .collect();
    let dump = b.dump(want.len());
    let t0 = now_us();
    let started = Instant::now();
    let out = b.run(&["play", b.spec(), arg(&file)]);
    let took = started.elapsed();
    assert!(out.status.success() && out.stderr.is_empty(), "{out:?}");
    let lines = dump_lines(&dump.finish());
    let got: Vec<&str> = lines.iter().map(|l| l.frame.as_str()).collect();
    assert_eq!(got, want.iter().map(|(_, f)| *f).collect::<Vec<_>>());
    // Timing kept: no frame leaves before its offset from the start (the transport stamps
    // each frame with its send time; 1 ms allowed for wall against monotonic clock).
    for (l, (dt, _)) in lines.iter().zip(&want) {
        assert!(l.ts_us + 1000 >= t0 + dt, "{l:?} sent before +{dt} µs");
        assert_eq!(l.iface, b.bus);
    }
    assert!(took >= Duration::from_millis(300), "{took:?}");
}

#[test]
fn play_fast_delivers_every_frame_in_order_back_to_back() {
    let b = Bench::new("playfast");
    // 60 frames of all kinds a minute apart: an hour of log.
    let frames: Vec<String> = (0..60u32)
        .map(|i| match i % 3 {
            0 => format!("{:03X}#{:02X}{:02X}", 0x100 + i, i, 255 - i),
            1 => format!("{:08X}#{:02X}", 0x1000_0000 + i, i),
            _ => format!("{:03X}##5{}", 0x200 + i, hex(&[i as u8; 12])),
        })
        .collect();
    let text: String = frames
        .iter()
        .enumerate()
        .map(|(i, f)| format!("({}.000000) can0 {f}\n", 1_700_000_000 + 60 * i))
        .collect();
    let file = b.file("hour.log", &text);
    let dump = b.dump(frames.len());
    let t0 = now_us();
    let out = b.run(&["play", b.spec(), arg(&file), "--fast"]);
    assert!(out.status.success() && out.stderr.is_empty(), "{out:?}");
    let t1 = now_us();
    // Everything within the play call (an hour of timestamps ignored).
    assert_eq!(dumped_frames(&dump.finish(), &b.bus, t0, t1), frames);
    assert!(t1 - t0 < 600_000_000);
}

#[test]
fn play_rejects_bad_input() {
    let b = Bench::new("playbad");
    let missing = b.xdg.join("missing.log");
    let bad = b.file(
        "bad.log",
        "(1.000000) vcan0 123#00\n(1.000001) vcan0 12#00\n",
    );
    let bad_name = format!("{}:2", arg(&bad));
    let s = b.spec();
    for (args, names) in [
        (vec!["play", s, arg(&missing)], vec![arg(&missing)]),
        (vec!["play", s, arg(&bad)], vec![bad_name.as_str(), "12"]),
        (vec!["play", "tcp:x", arg(&bad)], vec!["tcp:x"]),
        (vec!["play", s], vec!["<LOG>"]),
        // Not a log, and endless: refused at its first line, not read into memory.
        (
            vec!["play", s, "/dev/zero"],
            vec!["/dev/zero:1", "longer than"],
        ),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}

/// A candump log of `n` frames (frame i: id i mod 0x800, data i as 8 hex digits).
pub(crate) fn numbered_log(b: &Bench, n: usize) -> PathBuf {
    let text: String = (0..n)
        .map(|i| format!("(1.{i:06}) can0 {:03X}#{:08X}\n", i % 0x800, i))
        .collect();
    b.file("big.log", &text)
}

/// `play --fast PLAY_ARGS` a numbered log of `n` frames while a listening dump is stopped;
/// the dump is resumed after the play. Both outputs.
pub(crate) fn play_past_a_stopped_dump(
    b: &Bench,
    n: usize,
    play_args: &[&str],
    dump_args: &[&str],
) -> (Output, Output) {
    let file = numbered_log(b, n);
    let mut args = vec!["--idle-timeout", "3"];
    args.extend(dump_args);
    let dump = b.peer("dump", &args);
    stop(dump.pid());
    let mut play = vec!["play", b.spec(), arg(&file), "--fast"];
    play.extend(play_args);
    let played = b.run(&play);
    resume(dump.pid());
    (played, dump.finish())
}

#[test]
fn play_waits_for_a_stopped_dump_on_local_and_loses_nothing() {
    // A listener stopped for 2 s while a log of more than a ring plays: on `local:` play waits
    // for it (back-pressure), and every frame arrives in order. Without the wait the play ends
    // within the 2 s and the dump finds only the newest ring of frames.
    let n = can_protocol::bus::shm::RING_SLOTS as usize + 4321;
    let b = Bench::new("playwait");
    let file = numbered_log(&b, n);
    let dump = b.peer("dump", &["--idle-timeout", "3", "--fail-on-loss"]);
    stop(dump.pid());
    let mut play = b
        .cmd()
        .args(["play", b.spec(), arg(&file), "--fast"])
        .spawn()
        .expect("amb-can binary");
    let deadline = Instant::now() + Duration::from_secs(2);
    while Instant::now() < deadline && play.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(10));
    }
    resume(dump.pid());
    // The dump's output is read while play finishes: a full pipe would stop the dump again.
    let dumped = std::thread::spawn(move || dump.finish());
    let played = collect(play, "play");
    assert!(played.status.success(), "{played:?}");
    let out = dumped.join().unwrap();
    let lines = dump_lines(&out);
    assert_eq!(lines.len(), n, "every frame arrived, none lost");
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l.frame, format!("{:03X}#{:08X}", i % 0x800, i), "in order");
    }
}

#[test]
fn play_does_not_exit_0_silently_when_frames_are_lost() {
    // A listening dump that cannot keep up (here: stopped while the log plays; a running
    // dump that writes to a file also lost 12 % of a 100000-frame --fast play on the
    // development machine, silently).
    let b = Bench::on("local-sock", "playloss");
    let (played, dumped) = play_past_a_stopped_dump(&b, OVERFLOW, &[], &[]);
    let got = dump_lines(&dumped).len();
    assert!(
        got < OVERFLOW,
        "precondition: the stopped dump's connection overflows ({got} of {OVERFLOW} arrived)"
    );
    assert!(
        !played.status.success() || !played.stderr.is_empty(),
        "play --fast: {got} of {OVERFLOW} frames arrived, yet it exited {} with empty stderr",
        played.status
    );
}
