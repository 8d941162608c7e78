//! Each new metric family on synthetic records whose answer is known by construction.
use super::*;
use std::f64::consts::TAU;

const T: f64 = 250e-6;

fn table(
    names: &[&str],
    rows: usize,
    f: impl Fn(usize, &str) -> f64,
    t: impl Fn(usize) -> f64,
) -> Table {
    Table {
        t: (0..rows).map(&t).collect(),
        names: names.iter().map(|n| n.to_string()).collect(),
        cols: names
            .iter()
            .map(|n| (0..rows).map(|k| f(k, n)).collect())
            .collect(),
    }
}

fn scenario() -> Scenario {
    Scenario::from_toml_str(
        "description = \"synthetic\"\nduration_s = 1.0\n",
        Path::new("synthetic.toml"),
    )
    .unwrap()
}

fn data<'a>(
    sc: &'a Scenario,
    spindle: &'a spindle::Spindle,
    tables: &'a BTreeMap<String, Table>,
    plant: &'a serde_json::Value,
    controller: &'a serde_json::Value,
) -> RunData<'a> {
    RunData {
        sc,
        spindle,
        tables,
        surface: None,
        plant,
        controller,
        sensitivity: &[],
        missed: 0,
        control_frames: &[],
        foreign: false,
    }
}

/// Plant telemetry of a rotor at y = A sin(2π 50 t), tilted by a constant θ, spinning at
/// ω = 10 rad/s, with a force F rotating at ω split 70/30 between the bearings.
fn telemetry(rows: usize) -> Table {
    let (a, theta, w, f) = (5e-6, 2e-5, 10.0, 12.0);
    table(
        &[
            "TrueX",
            "TrueY",
            "TrueZ",
            "TruePsi",
            "TrueTheta",
            "SpinSpeed",
            "BearingForceYF",
            "BearingForceYR",
            "BearingForceZF",
            "BearingForceZR",
            "CutForceY",
            "CutForceZ",
        ],
        rows,
        |k, n| {
            let t = k as f64 * T;
            match n {
                "TrueY" => a * (TAU * 50.0 * t).sin(),
                "TrueTheta" => theta,
                "SpinSpeed" => w,
                "BearingForceYF" => 0.7 * f * (w * t).cos() - 30.0,
                "BearingForceYR" => 0.3 * f * (w * t).cos() - 20.0,
                "BearingForceZF" => 0.7 * f * (w * t).sin(),
                "BearingForceZR" => 0.3 * f * (w * t).sin(),
                "CutForceY" if k == 7 => 3.0,
                "CutForceZ" if k == 7 => -4.0,
                _ => 0.0,
            }
        },
        |k| k as f64 * T,
    )
}

#[test]
fn probe_metrics_compare_the_reading_with_the_truth_at_the_probe_plane() {
    let (sc, s) = (scenario(), spindle::Spindle::nominal());
    let rows = 4000;
    let tel = telemetry(rows);
    // The front vertical probe reads the truth at its plane (y + a_f θ) plus 3 µm of
    // offset plus a ±1 µm square wave (rms 1 µm); sent at its period's start, so stamped
    // with the previous period's time (as the recorder does).
    let truth = |k: usize| tel.cols[1][k] + (s.layout.front_sensor - 0.0) * tel.cols[4][k];
    let sens = table(
        &["PosFrontY"],
        rows,
        |k, _| truth(k) + 3e-6 + if k % 2 == 0 { 1e-6 } else { -1e-6 },
        |k| k.saturating_sub(1) as f64 * T,
    );
    let tables = BTreeMap::from([
        ("TEL_PLANT".to_string(), tel),
        ("FD_SENS".to_string(), sens),
    ]);
    let null = serde_json::Value::Null;
    let d = data(&sc, &s, &tables, &null, &null);
    let v = |m| d.value(m, Some(0), 0.1, 0.9);
    // The square wave averages to within 1/n µm over the n ≈ 3200 readings of the window.
    assert!((v(Metric::ProbeErrorMeanUm) - 3.0).abs() < 1e-3);
    assert!((v(Metric::ProbeErrorRmsUm) - 1.0).abs() < 1e-3);
    // The truth's mean: the tilt's a_f θ (the sine averages out over whole cycles).
    let tilt_um = s.layout.front_sensor * 2e-5 * 1e6;
    assert!((v(Metric::ProbeTrueMeanUm) - tilt_um).abs() < 1e-3);
    assert!((v(Metric::ProbeTruePeakUm) - (5.0 + tilt_um)).abs() < 0.01);
    assert!((v(Metric::ProbeReadingPeakUm) - (5.0 + tilt_um + 4.0)).abs() < 0.01);
    // No probe, no value.
    assert!(d.value(Metric::ProbeErrorMeanUm, None, 0.1, 0.9).is_nan());
}

#[test]
fn mechanics_metrics_of_a_rotating_force_and_a_spin_speed() {
    let (sc, s) = (scenario(), spindle::Spindle::nominal());
    // 10 rad/s for 0.9425 s = 1.5 revolutions... use whole revolutions: 2π/10 × 3.
    let rows = (3.0 * TAU / 10.0 / T).round() as usize + 1;
    let tables = BTreeMap::from([("TEL_PLANT".to_string(), telemetry(rows))]);
    let null = serde_json::Value::Null;
    let d = data(&sc, &s, &tables, &null, &null);
    let end = (rows - 1) as f64 * T;
    // F = 12 N rotating, split between the bearings, offsets (gravity) removed.
    assert!((d.value(Metric::NetBearingForce1xN, None, 0.0, end) - 12.0).abs() < 0.05);
    assert!((d.value(Metric::SpinSpeedRpm, None, 0.0, end) - 10.0 * 60.0 / TAU).abs() < 1e-9);
    // |(3, −4)| = 5 N at one sample.
    assert!((d.value(Metric::CutForcePeakN, None, 0.0, end) - 5.0).abs() < 1e-12);
    assert_eq!(d.value(Metric::CutForcePeakN, None, 0.1, end), 0.0);
}

#[test]
fn fault_evidence_adds_both_receivers_and_relative_checks_subtract() {
    let (sc, s) = (scenario(), spindle::Spindle::nominal());
    let tables = BTreeMap::new();
    let plant = serde_json::json!({
        "faults": { "corrupted": 7, "dropped_tx": 2, "dropped_rx": 3, "duplicated": 4,
                    "stale": 1, "delayed": 4, "delay_total_s": 2e-4, "encoder_counts_missed": 9 },
        "rejected": { "bad_crc": 3, "repeated": 2, "lost": 5 },
    });
    let controller =
        serde_json::json!({ "bad_crc": 4, "repeated": 2, "lost": 1, "sensor_timeouts": 0 });
    let d = data(&sc, &s, &tables, &plant, &controller);
    let v = |m| d.value(m, None, 0.0, 1.0);
    assert_eq!(v(Metric::FramesCorrupted), 7.0);
    assert_eq!(v(Metric::FramesDropped), 5.0);
    assert_eq!(v(Metric::RejectedBadCrc), 7.0);
    assert_eq!(v(Metric::RejectedRepeated), 4.0);
    assert_eq!(v(Metric::FramesLost), 6.0);
    assert!((v(Metric::AddedLatencyMeanUs) - 50.0).abs() < 1e-9);
    assert_eq!(v(Metric::EncoderCountsMissed), 9.0);
    // rejected − corrupted = 0: a relative check against another metric.
    let check = |compare| Check {
        metric: Metric::RejectedBadCrc,
        probe: None,
        reference: Some(crate::scenario::Reference {
            metric: Metric::FramesCorrupted,
            from: 0.0,
            to: 1.0,
            compare,
        }),
        report_only: None,
        from: 0.0,
        to: 1.0,
        min: None,
        max: None,
        equals: Some(0.0),
    };
    let r = d.check(&check(crate::scenario::Compare::Difference));
    assert!(r.pass && r.value == 0.0, "{r:?}");
    let r = d.check(&check(crate::scenario::Compare::Ratio));
    assert!(!r.pass && r.value == 1.0, "{r:?}");
    // A report row never fails the verdict, whatever its bound.
    let mut row = check(crate::scenario::Compare::Ratio);
    row.report_only = Some("a known weakness".into());
    let r = d.check(&row);
    assert!(!r.pass && r.counts() && r.verdict() == "NOTE");
}
