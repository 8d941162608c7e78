//! `amb-can signal`: process tests.

use super::*;

// ---------------------------------------------------------------------------------------------
// signal

/// The test DBC of a foreign device: no E2E signals, a Motorola (big-endian) signal with an
/// offset, and a signed Intel one.
pub(crate) const FOREIGN_DBC: &str = r#"VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 291 TEST_MSG: 4 A
 SG_ Temp : 7|12@0+ (0.5,-40) [-40|2007.5] "degC" B
 SG_ Level : 16|8@1- (0.25,10) [-22|41.75] "%" B
"#;

/// Bench payloads worked out by hand from amb.dbc (Intel byte order: a signal at start bit
/// s with n bits takes bits s..s+n of the little-endian payload; raw = value / factor,
/// two's complement for signed signals), byte 1 the E2E counter, byte 0 the CRC.
pub(crate) fn host_mode_payload() -> Vec<u8> {
    // HOST_MODE (0x050) Command=1 (16|8) LagCompensation=1 (24|1)
    // StartAngle=1.2345 rad (32|16, 0.0001: raw 12345 = 0x3039) RampTime=0.25 s (48|16,
    // 0.001: raw 250 = 0x00FA), counter 5.
    with_e2e_crc(0x050, vec![0, 0x05, 0x01, 0x01, 0x39, 0x30, 0xFA, 0x00])
}

pub(crate) fn host_speed_payload() -> Vec<u8> {
    // HOST_SPEED (0x051) SpeedSetpoint=-10.47 rad/s (16|24 signed, 0.001: raw -10470 =
    // 0xFFD71A in 24 bits) AccelLimit=100 rad/s^2 (40|24, 0.01: raw 10000 = 0x002710),
    // counter 255.
    with_e2e_crc(0x051, vec![0, 0xFF, 0x1A, 0xD7, 0xFF, 0x10, 0x27, 0x00])
}

pub(crate) fn cl_duty_a_payload() -> Vec<u8> {
    // CL_DUTY_A (0x0A0), 12-bit signed duties, 0.0005: Duty1=0.5 (16|12: raw 1000 = 0x3E8),
    // Duty2=-0.25 (28|12: raw -500 = 0xE0C), Duty3=1 (40|12: raw 2000 = 0x7D0), Duty4=-1
    // (52|12: raw -2000 = 0x830). Byte 2 = E8, byte 3 = C (Duty2's low nibble) << 4 | 3,
    // byte 4 = E0, byte 5 = D0, byte 6 = 0 << 4 | 7, byte 7 = 83. Counter 200.
    with_e2e_crc(0x0A0, vec![0, 200, 0xE8, 0xC3, 0xE0, 0xD0, 0x07, 0x83])
}

pub(crate) fn fd_duty_payload() -> Vec<u8> {
    // FD_DUTY (0x0B0, 20 bytes, CAN FD with BRS), 16-bit signed duties, 0.00005:
    // Duty1=-0.5 (16|16: raw -10000 = 0xD8F0), Duty8=0.25 (128|16: raw 5000 = 0x1388),
    // the others 0; counter 9.
    let mut p = vec![0u8; 20];
    p[1] = 9;
    p[2..4].copy_from_slice(&[0xF0, 0xD8]);
    p[16..18].copy_from_slice(&[0x88, 0x13]);
    with_e2e_crc(0x0B0, p)
}

#[test]
fn the_e2e_crc_of_this_file_matches_the_published_check_values() {
    // CRC-8/SAE-J1850: check value of "123456789" 0x4B (RevEng catalogue); AUTOSAR SWS CRC
    // Library test vectors.
    assert_eq!(crc8_j1850(b"123456789"), 0x4B);
    assert_eq!(crc8_j1850(&[0x00, 0x00, 0x00, 0x00]), 0x59);
    assert_eq!(crc8_j1850(&[0xF2, 0x01, 0x83]), 0x37);
    assert_eq!(crc8_j1850(&[0xFF, 0xFF, 0xFF, 0xFF]), 0x74);
    // CRC-15/CAN: check value 0x059E.
    let ascii: String = b"123456789".iter().map(|c| format!("{c:08b}")).collect();
    assert_eq!(crc15(&bits_of(&ascii)), 0x059E);
}

#[test]
fn signal_encodes_by_the_dbc_layout_with_e2e() {
    let b = Bench::new("signal");
    let dbc = b.file("foreign.dbc", FOREIGN_DBC);
    let cases: Vec<(Vec<&str>, String)> = vec![
        (
            vec![
                "HOST_MODE",
                "Command=1",
                "LagCompensation=1",
                "StartAngle=1.2345",
                "RampTime=0.25",
                "--counter",
                "5",
            ],
            format!("050#{}", hex(&host_mode_payload())),
        ),
        (
            vec![
                "HOST_SPEED",
                "SpeedSetpoint=-10.47",
                "AccelLimit=100",
                "--counter",
                "255",
            ],
            format!("051#{}", hex(&host_speed_payload())),
        ),
        (
            vec![
                "CL_DUTY_A",
                "Duty1=0.5",
                "Duty2=-0.25",
                "Duty3=1",
                "Duty4=-1",
                "--counter",
                "200",
            ],
            format!("0A0#{}", hex(&cl_duty_a_payload())),
        ),
        (
            vec!["FD_DUTY", "Duty1=-0.5", "Duty8=0.25", "--counter", "9"],
            format!("0B0##5{}", hex(&fd_duty_payload())),
        ),
        // No values: every signal 0, counter 0 — only the CRC is not zero.
        (
            vec!["HOST_MODE"],
            format!("050#{}", hex(&with_e2e_crc(0x050, vec![0; 8]))),
        ),
        // A foreign DBC without E2E signals: nothing filled in. Temp=210 degC is raw
        // (210 + 40) / 0.5 = 500 = 0x1F4, Motorola from bit 7: byte 0 = 1F, byte 1 = 4_;
        // Level=8 % is raw (8 - 10) / 0.25 = -8 = 0xF8 in byte 2.
        (
            vec!["TEST_MSG", "Temp=210", "Level=8", "--dbc", arg(&dbc)],
            "123#1F40F800".to_string(),
        ),
    ];
    let dump = b.dump(cases.len());
    let t0 = now_us();
    for (args, want) in &cases {
        let mut a = vec!["signal", b.spec()];
        a.extend(args);
        // signal prints the frame it sent.
        assert_eq!(stdout_of(&b.run(&a)).trim_end(), want, "{args:?}");
    }
    let got = dumped_frames(&dump.finish(), &b.bus, t0, now_us());
    let want: Vec<&str> = cases.iter().map(|(_, w)| w.as_str()).collect();
    assert_eq!(got, want);
}

#[test]
fn signal_rejects_bad_input() {
    let b = Bench::new("signalbad");
    let bad_dbc = b.file("bad.dbc", "VERSION \"\"\nBO_ 1 X: 8 Y\n garbage here\n");
    let missing = b.xdg.join("missing.dbc");
    let s = b.spec();
    for (args, names) in [
        (vec!["signal", s, "NO_SUCH"], vec!["NO_SUCH"]),
        (
            vec!["signal", s, "HOST_MODE", "Bogus=1"],
            vec!["Bogus", "HOST_MODE"],
        ),
        (vec!["signal", s, "HOST_MODE", "Command=abc"], vec!["abc"]),
        (
            vec!["signal", s, "HOST_MODE", "Command"],
            vec!["'Command'", "SIGNAL=VALUE"],
        ),
        (
            vec!["signal", s, "HOST_MODE", "Command=7"],
            vec!["Command", "7"],
        ),
        (
            vec!["signal", s, "HOST_MODE", "Command=nan"],
            vec!["Command", "NaN"],
        ),
        (
            vec!["signal", s, "HOST_MODE", "--counter", "256"],
            vec!["256", "--counter"],
        ),
        (
            vec!["signal", s, "HOST_MODE", "--dbc", arg(&missing)],
            vec![arg(&missing)],
        ),
        (
            vec!["signal", s, "HOST_MODE", "--dbc", arg(&bad_dbc)],
            vec![arg(&bad_dbc)],
        ),
        (vec!["signal", "tcp:x", "HOST_MODE"], vec!["tcp:x"]),
        (vec!["signal", s], vec!["<MESSAGE>"]),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}
