//! `amb-can echo` and `amb-can bits`: process tests.

use super::*;

// ---------------------------------------------------------------------------------------------
// echo

/// The next frame a node receives, within [`DEADLINE`].
async fn next(n: &mut ShmBus) -> Result<CanFrame, tokio::time::error::Elapsed> {
    tokio::time::timeout(DEADLINE, async {
        loop {
            if let BusItem::Frame(r) = n.recv().await.unwrap() {
                return r.frame;
            }
        }
    })
    .await
}

#[test]
fn echo_sends_every_frame_back_onto_the_bus() {
    // `echo` joins the bus and sends each frame it receives straight back — to every node on
    // the bus, as any send does — and stops after -n frames. The test's nodes join before
    // echo, so its join-time scan finds them.
    let b = Bench::new("echo");
    let frames = [
        CanFrame::classic(CanId::Standard(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap(),
        CanFrame::fd(CanId::Extended(0x1F33_4455), &[0x5A; 64], true).unwrap(),
        CanFrame::remote(CanId::Standard(0x7FF), 3).unwrap(),
    ];
    let rt = rt();
    let (mut a, mut c) = rt.block_on(async { (b.node(), b.node()) });
    let echo = b.peer("echo", &["-n", &frames.len().to_string()]);
    rt.block_on(async {
        assert_eq!(a.peer_count(), 2, "c and echo");
        for f in &frames {
            a.send(f).unwrap();
        }
        // The sender gets its frames back, in order.
        for f in &frames {
            assert_eq!(&next(&mut a).await.expect("echoed frame"), f);
        }
        // A bystander sees each twice: the original and echo's copy.
        let mut seen = Vec::new();
        for _ in 0..2 * frames.len() {
            seen.push(format!("{:?}", next(&mut c).await.expect("frame")));
        }
        seen.sort();
        let mut want: Vec<String> = frames
            .iter()
            .flat_map(|f| [format!("{f:?}"), format!("{f:?}")])
            .collect();
        want.sort();
        assert_eq!(seen, want);
    });
    let out = echo.finish();
    assert!(
        out.status.success() && out.stdout.is_empty() && out.stderr.is_empty(),
        "{out:?}"
    );
    // It stopped after -n 3 and sent nothing else.
    rt.block_on(async {
        assert!(a.try_recv().unwrap().is_none());
        assert!(c.try_recv().unwrap().is_none());
    });
}

#[test]
fn echo_rejects_bad_input() {
    let b = Bench::new("echobad");
    let missing = b.xdg.join("no-such-dir").join("ready");
    for (args, names) in [
        (vec!["echo", "tcp:x"], vec!["tcp:x"]),
        (vec!["echo", "local:../up"], vec!["local:../up"]),
        (
            vec!["echo", b.spec(), "--ready-file", arg(&missing)],
            vec![arg(&missing)],
        ),
        (vec!["echo", b.spec(), "-n", "many"], vec!["many"]),
        (vec!["echo"], vec!["<BUS>"]),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}

// ---------------------------------------------------------------------------------------------
// bits

/// Total bits, stuff bits, bits at the nominal rate, bits at the data rate, µs on the wire.
type BitCount = (u32, u32, u32, u32, f64);

/// `FRAME: T bits (S stuff), N at nominal rate, D at data rate, X us` → (T, S, N, D, X).
pub(crate) fn bits_line(frame: &str, out: &Output) -> BitCount {
    let text = stdout_of(out);
    let rest = text
        .trim_end()
        .strip_prefix(&format!("{frame}: "))
        .unwrap_or_else(|| panic!("{text}"));
    let nums: Vec<f64> = rest
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    assert_eq!(nums.len(), 5, "{text}");
    assert!(rest.ends_with(" us"), "{text}");
    (
        nums[0] as u32,
        nums[1] as u32,
        nums[2] as u32,
        nums[3] as u32,
        nums[4],
    )
}

#[test]
fn bits_match_hand_counts() {
    // ISO 11898-1:2015 frame layout. Classic: SOF, ID (11; extended: 11, SRR, IDE, 18), RTR,
    // IDE/r1, r0, DLC (4), data, CRC-15 — stuffed: a complementary bit after five equal bits
    // (stuff bits count toward the next run) — then CRC delimiter, ACK slot, ACK delimiter,
    // EOF (7) and the 3-bit intermission: 13 bits. Stuff bits are in [ ] below.
    // FD: SOF, ID, RRS, IDE, FDF, res, BRS (SOF..BRS at the nominal rate), ESI, DLC, data
    // (stuffed, at the data rate with BRS), then the CRC field at the data rate: stuff count
    // (4) and CRC-17 (≤ 16 bytes) or CRC-21 with a fixed stuff bit before it and after every
    // 4 bits (6 / 7), and the CRC delimiter; ACK, ACK delimiter, EOF, intermission (12) at
    // the nominal rate. The fixed stuff bit opening the CRC field stands in for a dynamic one
    // due after the last data (or DLC) bit.
    let b = Bench::new("bits");

    // 000#: 19 zeros SOF..DLC and CRC-15 of zeros = 0: 34 zeros, a stuff bit after each 5th
    //   00000[1]00000[1]00000[1]00000[1]00000[1]00000[1]0000  → 34 + 6 + 13 = 53.
    let zeros = "0".repeat(19);
    assert_eq!(crc15(&bits_of(&zeros)), 0);
    // 555#55: SOF 0 | ID 101 0101 0101 | RTR IDE r0 000 | DLC 0001 | 0101 0101 | CRC 0x7897
    //   0 10101010101 000 00[1]01 01010101 1111[0]000 1001 0111  → 42 + 2 + 13 = 57.
    assert_eq!(crc15(&bits_of("0 10101010101 000 0001 01010101")), 0x7897);
    // 00000000#: SOF + ID-A 12 zeros, SRR IDE 11, ID-B 18 zeros + RTR r1 r0 + DLC 0000 = 25
    //   zeros, CRC-15 0x4610 = 100 0110 0001 0000:
    //   00000[1]00000[1]00 11 00000[1]00000[1]00000[1]00000[1]00000[1] 100011000010000
    //   → 54 + 7 + 13 = 74.
    assert_eq!(
        crc15(&bits_of(&format!("{}11{}", "0".repeat(12), "0".repeat(25)))),
        0x4610
    );
    // 000##1 (FD, BRS, empty): SOF..IDE 14 zeros 00000[1]00000[1]0000, FDF 1, res 0, BRS 1 →
    //   19 bits at the nominal rate; ESI + DLC 00000 (its stuff bit is the CRC field's fixed
    //   one); CRC field 4 + 17 + 6 + delimiter = 28: data phase 5 + 28 = 33; nominal
    //   19 + 12 = 31; stuff 2 + 6 = 8; 31 µs + 33 / 5 Mbit/s = 37.6 µs.
    // 000##4 (FD, no BRS): 14 zeros as above, FDF 1, then res BRS ESI DLC 00 = five zeros
    //   [1], DLC 00: 3 dynamic stuff bits; 22 + 3 + 28 + 12 = 65, all nominal; stuff 9.
    // 120##1 + 32 × AA: SOF + ID 001 0010 0000: 0 001 001 00000[1], RRS IDE 00, FDF res BRS
    //   101: 18 nominal bits; ESI 0, DLC 1101 (32 bytes), 1010… data: no stuffing; CRC-21
    //   field 4 + 21 + 7 + 1 = 33; data phase 1 + 4 + 256 + 33 = 294; nominal 18 + 12 = 30;
    //   total 324, stuff 1 + 7 = 8; 30 µs + 294 / 5 Mbit/s = 88.8 µs (2 Mbit/s: 177 µs).
    let aa = format!("120##1{}", "AA".repeat(32));
    let cases: Vec<(&str, Vec<&str>, BitCount)> = vec![
        ("000#", vec![], (53, 6, 53, 0, 53.0)),
        ("000#", vec!["--nominal", "500000"], (53, 6, 53, 0, 106.0)),
        ("555#55", vec![], (57, 2, 57, 0, 57.0)),
        ("00000000#", vec![], (74, 7, 74, 0, 74.0)),
        ("000##1", vec![], (64, 8, 31, 33, 37.6)),
        ("000##1", vec!["--data", "2e6"], (64, 8, 31, 33, 47.5)),
        ("000##4", vec![], (65, 9, 65, 0, 65.0)),
        (&aa, vec![], (324, 8, 30, 294, 88.8)),
        (&aa, vec!["--data", "2000000"], (324, 8, 30, 294, 177.0)),
    ];
    for (frame, opts, want) in cases {
        let mut args = vec!["bits", frame];
        args.extend(opts.iter());
        let got = bits_line(frame, &b.run(&args));
        assert_eq!(
            (got.0, got.1, got.2, got.3),
            (want.0, want.1, want.2, want.3),
            "{args:?}"
        );
        assert!((got.4 - want.4).abs() < 1e-9, "{args:?}: {} us", got.4);
        assert_eq!(got.0, got.2 + got.3, "{args:?}");
    }
}

#[test]
fn bits_rejects_bad_input() {
    let b = Bench::new("bitsbad");
    for (args, names) in [
        (vec!["bits", "12#00"], vec!["'12#00'"]),
        (vec!["bits", "123#GG"], vec!["'123#GG'"]),
        (vec!["bits", "123##1AABBCCDDEEFF001122"], vec!["9 bytes"]),
        (
            vec!["bits", "20000080#0000000000000000"],
            vec!["error frames"],
        ),
        (vec!["bits", "123#00", "--nominal", "fast"], vec!["fast"]),
        (vec!["bits"], vec!["<FRAME>"]),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}

#[test]
fn bits_rejects_bitrates_that_are_not_positive() {
    let b = Bench::new("bitsrate");
    for rate in ["--nominal=0", "--data=0", "--nominal=-1e6", "--nominal=nan"] {
        let out = b.run(&["bits", "000#", rate]);
        let name = rate.split('=').next().unwrap();
        assert_error(&out, &[name], rate);
    }
}
