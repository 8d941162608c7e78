//! `amb-can send`: process tests.

use super::*;

// ---------------------------------------------------------------------------------------------
// send

#[test]
fn send_prints_on_a_dump_as_candump_l_lines() {
    // cansend syntax (can-utils cansend.c usage text): `<can_id>#{data}`, `<can_id>#R{len}`,
    // `<can_id>##<flags>{data}`; the id has 3 (SFF) or 8 (EFF) hex digits — 8 digits mean a
    // 29-bit id even when the value is small; data is hex, optionally with '.' between bytes;
    // the FD flags digit is canfd_frame.flags (BRS 1, ESI 2). The first seven inputs are
    // cansend's own usage examples. candump -L prints the id as %03X / %08X, the data as
    // upper-case hex without separators, a remote frame as R plus its length digit when
    // non-zero, and an FD frame as `##` plus the flags digit: the kernel (Linux ≥ 6.0) sets
    // CANFD_FDF (4) on every FD frame it delivers, so `##1` comes out as `##5`
    // (docs/architecture.md §3.3).
    let seq64: Vec<u8> = (0..64).collect();
    let cases: Vec<(String, String)> = [
        ("5A1#11.2233.44556677.88", "5A1#1122334455667788"),
        ("123#DEADBEEF", "123#DEADBEEF"),
        ("5AA#", "5AA#"),
        ("123##1", "123##5"),
        ("213##311", "213##711"),
        ("1F334455#1122334455667788", "1F334455#1122334455667788"),
        ("123#R", "123#R"),
        ("1f334455#deadbeef", "1F334455#DEADBEEF"),
        ("00000123#", "00000123#"),
        ("00000123#R3", "00000123#R3"),
        ("7FF#R8", "7FF#R8"),
        ("000#00", "000#00"),
        ("123##0AABB", "123##4AABB"),
        ("1FFFFFFF##2", "1FFFFFFF##6"),
    ]
    .iter()
    .map(|(a, b)| (a.to_string(), b.to_string()))
    .chain([
        (
            format!("120##1{}", "AA".repeat(32)),
            format!("120##5{}", "AA".repeat(32)),
        ),
        (
            format!("7FF##1{}", hex(&seq64).to_lowercase()),
            format!("7FF##5{}", hex(&seq64)),
        ),
    ])
    .collect();
    let b = Bench::new("send");
    let dump = b.dump(cases.len() + 2);
    let t0 = now_us();
    // All but two in one call (sent in order), then one call per frame.
    let (many, single) = cases.split_at(cases.len() - 2);
    let mut args = vec!["send", b.spec()];
    args.extend(many.iter().map(|(i, _)| i.as_str()));
    assert!(b.run(&args).status.success());
    for (i, _) in single {
        assert!(b.run(&["send", b.spec(), i]).status.success());
    }
    // Two frames of the same id in one call keep their order too.
    assert!(b
        .run(&["send", b.spec(), "321#01", "321#02"])
        .status
        .success());
    let t1 = now_us();
    let got = dumped_frames(&dump.finish(), &b.bus, t0, t1);
    let mut want: Vec<&str> = cases.iter().map(|(_, o)| o.as_str()).collect();
    want.extend(["321#01", "321#02"]);
    assert_eq!(got, want);
}

#[test]
fn send_rejects_bad_frames_and_sends_nothing() {
    let b = Bench::new("sendbad");
    let dump = b.dump(1);
    for (frame, names) in [
        ("12#00", &["'12#00'", "2 digits"][..]),
        ("1234#00", &["'1234#00'", "4 digits"][..]),
        ("123#0", &["'123#0'", "odd number"][..]),
        ("123#GG", &["'123#GG'", "GG"][..]),
        ("800#00", &["'800#00'", "0x800"][..]),
        ("20000000#00", &["'20000000#00'"][..]),
        (
            "123#001122334455667788",
            &["'123#001122334455667788'", "9 bytes"][..],
        ),
        ("123##9AA", &["'123##9AA'", "flags"][..]),
        ("123##", &["'123##'", "flags"][..]),
        ("123#R9", &["'123#R9'"][..]),
        ("123", &["'123'", "'#'"][..]),
        ("XYZ#00", &["'XYZ#00'", "XYZ"][..]),
        (
            "20000080#0000000000000000",
            &["error frames cannot be sent"][..],
        ),
    ] {
        // A good frame first: nothing at all may be sent when any frame is bad.
        assert_error(&b.run(&["send", b.spec(), "111#11", frame]), names, frame);
    }
    assert_error(&b.run(&["send", "tcp:x", "123#00"]), &["tcp:x"], "bad bus");
    assert_error(&b.run(&["send", b.spec()]), &["<FRAMES>"], "no frame");
    // The dump's first frame is the one sent after all the bad calls: none of them sent
    // anything (frames of earlier processes would be queued before it).
    let t0 = now_us();
    assert!(b.run(&["send", b.spec(), "7FF#01"]).status.success());
    assert_eq!(
        dumped_frames(&dump.finish(), &b.bus, t0, now_us()),
        ["7FF#01"]
    );
}

/// Frames that overflow a stalled listener of `local-sock:`: the transport drops them
/// (docs/architecture.md §3.1a: "a full connection loses the frame and counts tx_dropped").
/// On `local:` only the reader can know (see `dump_reports_frames_lost_a_whole_ring_behind`).
pub(crate) const OVERFLOW: usize = 30_000;

#[test]
fn send_does_not_exit_0_silently_when_frames_are_lost() {
    let b = Bench::on("local-sock", "sendloss");
    let dump = b.peer("dump", &["--idle-timeout", "3"]);
    stop(dump.pid());
    let frames: Vec<String> = (0..OVERFLOW)
        .map(|i| format!("{:03X}#{:04X}", i % 0x800, i))
        .collect();
    let mut args = vec!["send", b.spec()];
    args.extend(frames.iter().map(String::as_str));
    let sent = b.run(&args);
    resume(dump.pid());
    let got = dump_lines(&dump.finish()).len();
    assert!(
        got < OVERFLOW,
        "precondition: the stopped dump's connection overflows ({got} of {OVERFLOW} arrived)"
    );
    assert!(
        !sent.status.success() || !sent.stderr.is_empty(),
        "send: {got} of {OVERFLOW} frames arrived, yet it exited {} with empty stderr",
        sent.status
    );
}
