//! `amb-can decode`: process tests.

use super::*;

// ---------------------------------------------------------------------------------------------
// decode

/// `NAME: Sig=v unit, …` of one decoded line, as (signal, value, unit).
pub(crate) fn decoded(body: &str) -> (String, Vec<(String, f64, String)>) {
    let (name, sigs) = body.split_once(": ").unwrap();
    let sigs = sigs
        .split(", ")
        .map(|s| {
            let (n, v) = s.split_once('=').unwrap();
            let (v, u) = v.split_once(' ').unwrap_or((v, ""));
            (n.to_string(), v.parse().unwrap(), u.to_string())
        })
        .collect();
    (name.to_string(), sigs)
}

pub(crate) fn assert_decoded(line: &str, ts: &str, msg: &str, want: &[(&str, f64, &str)]) {
    let body = line
        .strip_prefix(&format!("{ts} bench "))
        .unwrap_or_else(|| panic!("{line}"));
    let (name, got) = decoded(body);
    assert_eq!(name, msg, "{line}");
    assert_eq!(got.len(), want.len(), "{line}");
    for ((gn, gv, gu), (wn, wv, wu)) in got.iter().zip(want) {
        assert_eq!((gn.as_str(), gu.as_str()), (*wn, *wu), "{line}");
        assert!(
            (gv - wv).abs() <= 1e-9 * wv.abs().max(1.0),
            "{line}: {gn} = {gv}, want {wv}"
        );
    }
}

#[test]
fn decode_prints_signal_values_by_the_dbc_scaling() {
    let b = Bench::new("decode");
    let mode = host_mode_payload();
    let speed = host_speed_payload();
    let duty = cl_duty_a_payload();
    let fd = fd_duty_payload();
    let log = format!(
        "(1700000000.000001) bench 050#{}\n\
         (1700000000.000250) bench 051#{}\n\
         (1700000000.001000) bench 0A0#{}\n\
         (1700000000.002000) bench 0B0##5{}\n\
         (1700000000.003000) bench 7FF#00\n\
         (1700000000.004000) bench 20000080#0000000000000000\n\
         \n\
         (1700000000.005000) bench 050#0001\n",
        hex(&mode),
        hex(&speed),
        hex(&duty),
        hex(&fd)
    );
    let file = b.file("run.log", &log);
    let text = stdout_of(&b.run(&["decode", arg(&file)]));
    let lines: Vec<&str> = text.lines().collect();
    // One line per data frame; the error frame and the blank line print nothing.
    assert_eq!(lines.len(), 6, "{text}");
    // The values are raw × factor from the payloads above.
    assert_decoded(
        lines[0],
        "(1700000000.000001)",
        "HOST_MODE",
        &[
            ("E2E_CRC", f64::from(mode[0]), ""),
            ("E2E_Counter", 5.0, ""),
            ("Command", 1.0, ""),
            ("LagCompensation", 1.0, ""),
            ("StartAngle", 1.2345, "rad"),
            ("RampTime", 0.25, "s"),
        ],
    );
    assert_decoded(
        lines[1],
        "(1700000000.000250)",
        "HOST_SPEED",
        &[
            ("E2E_CRC", f64::from(speed[0]), ""),
            ("E2E_Counter", 255.0, ""),
            ("SpeedSetpoint", -10.47, "rad/s"),
            ("AccelLimit", 100.0, "rad/s^2"),
        ],
    );
    assert_decoded(
        lines[2],
        "(1700000000.001000)",
        "CL_DUTY_A",
        &[
            ("E2E_CRC", f64::from(duty[0]), ""),
            ("E2E_Counter", 200.0, ""),
            ("Duty1", 0.5, ""),
            ("Duty2", -0.25, ""),
            ("Duty3", 1.0, ""),
            ("Duty4", -1.0, ""),
        ],
    );
    let mut fd_want = vec![
        ("E2E_CRC", f64::from(fd[0]), ""),
        ("E2E_Counter", 9.0, ""),
        ("Duty1", -0.5, ""),
    ];
    for n in ["Duty2", "Duty3", "Duty4", "Duty5", "Duty6", "Duty7"] {
        fd_want.push((n, 0.0, ""));
    }
    fd_want.push(("Duty8", 0.25, ""));
    assert_decoded(lines[3], "(1700000000.002000)", "FD_DUTY", &fd_want);
    // Frames the catalog cannot decode are listed with the reason.
    assert!(
        lines[4].starts_with("(1700000000.003000) bench 7FF#00: ") && lines[4].contains("unknown"),
        "{}",
        lines[4]
    );
    assert!(
        lines[5].starts_with("(1700000000.005000) bench 050#0001: HOST_MODE")
            && lines[5].contains("2 bytes"),
        "{}",
        lines[5]
    );
}

#[test]
fn decode_with_a_foreign_dbc() {
    let b = Bench::new("decodedbc");
    let dbc = b.file("foreign.dbc", FOREIGN_DBC);
    // Temp: Motorola, 12 bits from bit 7 = byte 0 and the high nibble of byte 1, value
    // raw × 0.5 − 40; Level: byte 2 signed, raw × 0.25 + 10.
    let log = "(1.000000) bench 123#1F40F800\n\
               (1.000001) bench 123#00000000\n\
               (1.000002) bench 123#FFF07F00\n\
               (1.000003) bench 123#000F80FF\n";
    let file = b.file("foreign.log", log);
    let text = stdout_of(&b.run(&["decode", arg(&file), "--dbc", arg(&dbc)]));
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    let want = [
        (500.0 * 0.5 - 40.0, -8.0 * 0.25 + 10.0), // 210 degC, 8 %
        (-40.0, 10.0),
        (4095.0 * 0.5 - 40.0, 127.0 * 0.25 + 10.0), // 2007.5, 41.75
        (-40.0, -128.0 * 0.25 + 10.0),              // byte 1's low nibble is not Temp's; -22
    ];
    for (i, (l, (t, lv))) in lines.iter().zip(want).enumerate() {
        assert_decoded(
            l,
            &format!("(1.00000{i})"),
            "TEST_MSG",
            &[("Temp", t, "degC"), ("Level", lv, "%")],
        );
    }
}

#[test]
fn decode_rejects_bad_input() {
    let b = Bench::new("decodebad");
    let missing = b.xdg.join("missing.log");
    let good = b.file("good.log", "(1.000000) bench 123#00\n");
    let bad = b.file(
        "bad.log",
        "(1.000000) bench 123#00\n(1.000001) bench 123#0\n",
    );
    let bad_ts = b.file("badts.log", "(1.01) bench 123#00\n");
    let missing_dbc = b.xdg.join("missing.dbc");
    let bad_dbc = b.file("bad.dbc", "VERSION \"\"\nBO_ 1 X: 8 Y\n garbage here\n");
    let bad_at = format!("{}:2", arg(&bad));
    let bad_ts_at = format!("{}:1", arg(&bad_ts));
    let bad_dbc_at = format!("{}:3", arg(&bad_dbc));
    for (args, names) in [
        (vec!["decode", arg(&missing)], vec![arg(&missing)]),
        (vec!["decode", arg(&bad)], vec![bad_at.as_str(), "odd"]),
        (
            vec!["decode", arg(&bad_ts)],
            vec![bad_ts_at.as_str(), "1.01"],
        ),
        (
            vec!["decode", arg(&good), "--dbc", arg(&missing_dbc)],
            vec![arg(&missing_dbc)],
        ),
        (
            vec!["decode", arg(&good), "--dbc", arg(&bad_dbc)],
            vec![bad_dbc_at.as_str()],
        ),
        (vec!["decode"], vec!["<LOG>"]),
        // Not a log, and endless: refused at its first line, not read into memory.
        (
            vec!["decode", "/dev/zero"],
            vec!["/dev/zero:1", "longer than"],
        ),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}
