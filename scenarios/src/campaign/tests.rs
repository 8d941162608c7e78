use super::*;
use std::sync::atomic::{AtomicUsize, Ordering};

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

const BASE: &str = r#"
description = "base"
duration_s = 1.0
[[event]]
at_s = 0.02
action = "levitate"
[[event]]
at_s = 0.1
action = "speed"
rpm = 100.0
[[check]]
metric = "touchdowns"
equals = 0
"#;

fn campaign(extra: &str) -> Result<Campaign, ScenarioError> {
    // One directory per call: the tests run in parallel.
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!(
        "amb-hil-campaign-unit-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    write(&dir, "base.toml", BASE);
    let p = write(
        &dir,
        "c.toml",
        &format!("description = \"c\"\nbase = \"base.toml\"\nruns = 10\nseed = 5\n{extra}"),
    );
    let c = Campaign::from_file(&p);
    // Loaded: the files are not read again.
    let _ = std::fs::remove_dir_all(&dir);
    c
}

#[test]
fn draws_follow_the_documented_order() {
    let c = campaign(
        r#"
profile = ["fd", "classic"]
speed_rpm = { uniform = [50.0, 250.0] }
[fault]
classes = ["sensor_stuck", "dc_link_sag"]
count = [1, 2]
at_s = { uniform = [0.3, 0.7] }
duration_s = { log_uniform = [0.001, 0.1] }
[spindle_settings]
rotor.mass_kg = { tolerance_pct = 5.0 }
sensors.encoder_counts = { uniform = [16000, 17000] }
[[invariant]]
name = "no touchdown"
metric = "touchdowns"
equals = 0
"#,
    )
    .unwrap();
    for index in [0, 3, 7] {
        // The draws by hand from the documented seed and order.
        let seed = shard::splitmix64(shard::splitmix64(5) ^ index);
        let mut rng = Rng::new(seed);
        let u: Vec<f64> = (0..16).map(|_| rng.uniform()).collect();
        let s = c.expand(index);
        assert_eq!(
            s.profile.as_deref(),
            Some(if u[0] < 0.5 { "fd" } else { "classic" })
        );
        assert!((s.rpm.unwrap() - (50.0 + 200.0 * u[1])).abs() < 1e-9);
        // Spindle keys in key order: rotor.mass_kg, then sensors.encoder_counts.
        assert_eq!(s.spindle[0].0, "rotor.mass_kg");
        assert!((s.spindle[0].1 - (9.5 + 1.0 * u[2])).abs() < 1e-9);
        assert_eq!(s.spindle[1].1, (16000.0 + 1000.0 * u[3]).round());
        let n = if u[4] < 0.5 { 1 } else { 2 };
        assert_eq!(s.faults.len(), n);
        for (k, f) in s.faults.iter().enumerate() {
            let v = &u[5 + 5 * k..];
            let stuck = v[0] < 0.5;
            assert_eq!(
                f.class,
                if stuck {
                    FaultClass::SensorStuck
                } else {
                    FaultClass::DcLinkSag
                }
            );
            // Five probes for a stuck sensor, one target for a sag.
            assert_eq!(f.target, if stuck { (v[1] * 5.0) as u8 } else { 0 });
            let param = if stuck { 0.0 } else { 0.3 + 0.65 * v[2] };
            assert!((f.param - param).abs() < 1e-12);
            assert!((f.start - (0.3 + 0.4 * v[3])).abs() < 1e-12);
            let d = (0.001f64.ln() + v[4] * (0.1f64.ln() - 0.001f64.ln())).exp();
            assert!((f.duration.unwrap() - d).abs() < 1e-12);
        }
        // Reproducible from (campaign, index) alone.
        assert_eq!(c.expand(index), s);
    }
}

#[test]
fn a_rendered_run_is_the_base_with_the_draws_and_the_invariants() {
    let c = campaign(
        r#"
[fault]
classes = ["loss_burst"]
at_s = 0.5
duration_s = 0.002
[fault.target]
loss_burst = ["to_controller"]
[[invariant]]
name = "no touchdown"
unless_class = ["sensor_dead"]
metric = "touchdowns"
equals = 0
[[invariant]]
name = "sensor loss only"
only_class = ["sensor_dead"]
metric = "touchdowns"
max = 1
[[invariant]]
name = "recovers"
after_fault = true
from_s = 0.1
to_s = 0.3
metric = "final_state"
equals = 3
"#,
    )
    .unwrap();
    let s = c.expand(4);
    assert_eq!(
        s.faults,
        vec![Fault {
            class: FaultClass::LossBurst,
            target: 1,
            param: 0.0,
            start: 0.5,
            duration: Some(0.002)
        }]
    );
    let dir = tempfile::Builder::new()
        .prefix("amb-hil-campaign-render-")
        .tempdir()
        .unwrap();
    let path = dir.path().join("c-00004.toml");
    let r = c.render(&s, &path).unwrap();
    let sc = &r.scenario;
    assert_eq!(sc.name, "c-00004");
    // The base's own check is dropped (keep_base_checks = false); "sensor loss only" does
    // not apply to a loss burst; "recovers" is over [0.6, 0.8] s.
    assert_eq!(r.names, vec!["no touchdown", "recovers"]);
    assert_eq!(sc.checks.len(), 2);
    assert_eq!((sc.checks[1].from, sc.checks[1].to), (0.6, 0.8));
    assert_eq!(sc.events.len(), 3);
    assert_eq!(sc.plant_faults()[0].to_string(), "loss_burst:1:0@0.5+0.002");
    // What is written loads to the same scenario.
    write(dir.path(), "c-00004.toml", &r.text);
    let again = Scenario::from_file(&path).unwrap();
    assert_eq!(again.events, sc.events);
    assert_eq!(again.checks, sc.checks);
}

#[test]
fn bad_campaigns_name_the_key() {
    for (extra, key) in [
        ("colour = 1", "colour"),
        ("[fault]\nclasses = [\"sensor_stuk\"]\nat_s = 0.5", "fault.classes"),
        ("[fault]\nclasses = \"all\"\nat_s = 1.5", "fault.at_s"),
        ("[fault]\nclasses = \"all\"\nat_s = { gauss = [0, 1] }", "fault.at_s"),
        (
            "[fault]\nclasses = \"all\"\nat_s = 0.5\n[fault.param]\nloss_random = { uniform = [0.1, 2.0] }",
            "fault.param.loss_random",
        ),
        (
            "[fault]\nclasses = \"all\"\nat_s = 0.5\n[fault.param]\nsensor_stuck = 1.0",
            "fault.param.sensor_stuck",
        ),
        ("[spindle_settings]\nrotor.mass_lb = { tolerance_pct = 5 }", "spindle_settings.rotor.mass_lb"),
        ("[spindle_settings]\nrotor.mass_kg = { uniform = [-1.0, 10.0] }", "spindle_settings.rotor.mass_kg"),
        ("speed_rpm = { log_uniform = [0.0, 10.0] }", "speed_rpm"),
        ("profile = [\"fd\", \"canopen\"]", "profile"),
        ("[[invariant]]\nmetric = \"touchdowns\"\nequals = 0", "invariant[0].name"),
        ("[[invariant]]\nname = \"x\"\nmetric = \"touchdown\"\nequals = 0", "invariant[0]"),
        ("[[invariant]]\nname = \"x\"\nmetric = \"touchdowns\"", "invariant[0]"),
        ("record = [\"probe_error_mean_um\"]", "record[0]"),
    ] {
        let e = campaign(extra).unwrap_err().to_string();
        assert!(e.contains("c.toml") && e.contains(key), "{extra}: {e}");
    }
}

#[test]
fn shrinking_keeps_only_what_the_failure_needs() {
    // Fails when a sensor_dead fault of ≥ 0.05 s is in a run of ≥ 0.4 s, whatever the
    // rest: the minimum is that one fault, shortened to 0.05 s, in a 0.4 s run, at the
    // base's speed, profile and spindle.
    let dead = Fault {
        class: FaultClass::SensorDead,
        target: 2,
        param: 0.0,
        start: 0.3,
        duration: Some(0.2),
    };
    let start = RunSpec {
        index: 9,
        profile: Some("classic".into()),
        rpm: Some(180.0),
        faults: vec![
            Fault {
                class: FaultClass::CoilOpen,
                target: 1,
                param: 0.0,
                start: 0.2,
                duration: None,
            },
            dead,
            Fault {
                class: FaultClass::CutImpulse,
                target: 0,
                param: 120.0,
                start: 0.6,
                duration: Some(0.01),
            },
        ],
        spindle: vec![("rotor.mass_kg".into(), 10.4)],
        duration: 1.0,
        dropped_events: Vec::new(),
    };
    let ctx = ShrinkContext {
        base_rpm: Some(100.0),
        nominal: [("rotor.mass_kg".to_string(), 10.0)].into(),
        droppable_events: vec![0, 1],
        period: 250e-6,
    };
    let mut runs = 0;
    let fails = |s: &RunSpec| -> anyhow::Result<Option<bool>> {
        runs += 1;
        Ok(Some(
            s.duration >= 0.4
                && s.faults.iter().any(|f| {
                    f.class == FaultClass::SensorDead && f.duration.unwrap_or(1.0) >= 0.05
                }),
        ))
    };
    let out = shrink(&start, &ctx, 200, |_| 0.1, fails).unwrap();
    let s = &out.spec;
    assert_eq!(s.faults.len(), 1);
    assert_eq!(s.faults[0].class, FaultClass::SensorDead);
    let d = s.faults[0].duration.unwrap();
    assert!((0.05..0.07).contains(&d), "{d}");
    assert!((0.4..0.45).contains(&s.duration), "{}", s.duration);
    assert_eq!((s.rpm, s.profile.as_deref()), (None, None));
    assert!(s.spindle.is_empty());
    // Both base events are unneeded too.
    assert_eq!(s.dropped_events, vec![0, 1]);
    assert_eq!(out.tried, runs);
    // The budget is a hard limit.
    let out = shrink(&start, &ctx, 3, |_| 0.1, |_| Ok(Some(true))).unwrap();
    assert_eq!(out.tried, 3);
}

#[test]
fn an_invariant_can_count_only_faults_long_enough_to_be_detected() {
    let c = campaign(
        r#"
[fault]
classes = ["sensor_stuck"]
at_s = 0.5
[[invariant]]
name = "stuck probe detected"
only_class = ["sensor_stuck"]
after_fault = true
min_fault_duration_s = 0.02
metric = "detect_time_ms"
max = 20.0
"#,
    )
    .unwrap();
    let inv = &c.invariants[0];
    let stuck = |start: f64, duration: Option<f64>| Fault {
        class: FaultClass::SensorStuck,
        target: 0,
        param: 0.0,
        start,
        duration,
    };
    // 10 ms is too short for 40 readings at 4 kHz to be detected; 20 ms and "to the end"
    // count.
    assert!(!inv.applies(&[stuck(0.5, Some(0.01))]));
    assert!(inv.applies(&[stuck(0.5, Some(0.02))]));
    assert!(inv.applies(&[stuck(0.5, None)]));
    // The window starts at the counted fault, not at an earlier short one.
    let both = [stuck(0.4, Some(0.001)), stuck(0.6, None)];
    assert!(inv.applies(&both));
    assert_eq!(inv.window(&both, 1.0).unwrap().0, 0.6);
    // A bad value is named.
    let e = campaign(
        "[fault]\nclasses = [\"sensor_stuck\"]\nat_s = 0.5\n[[invariant]]\nname = \"x\"\nmin_fault_duration_s = -1\nmetric = \"touchdowns\"\nequals = 0\n",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("min_fault_duration_s"), "{e}");
}
