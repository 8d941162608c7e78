//! `hil campaign` as CI runs it: the same 40-run campaign unsharded with two parallel runs, and as
//! four shards (separate processes, one from the Kubernetes Indexed Job variables) merged by
//! `hil merge`, give the same bytes (apart from the wall-time fields); a run's expanded
//! scenario reproduces it under `hil run`; a failing run's minimal.toml still fails the same
//! invariant with only the fault that causes it.

use std::path::{Path, PathBuf};

mod common;
use common::{hil, root};

fn tmp(name: &str) -> PathBuf {
    common::tmp("campaign", name)
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// JUnit without its wall-time attributes (`time="…"`).
fn without_times(xml: &[u8]) -> String {
    let s = String::from_utf8_lossy(xml);
    let mut out = String::new();
    let mut rest: &str = &s;
    while let Some(k) = rest.find(" time=\"") {
        out.push_str(&rest[..k]);
        let after = &rest[k + 7..];
        rest = &after[after.find('"').map_or(after.len(), |e| e + 1)..];
    }
    out.push_str(rest);
    out
}

/// The summary without its last line (the summed wall time).
fn without_wall(text: &[u8]) -> String {
    let s = String::from_utf8_lossy(text);
    s.lines()
        .filter(|l| !l.starts_with("wall time:"))
        .collect::<Vec<_>>()
        .join("\n")
}

const CAMPAIGN: &str = "scenarios/tests/campaign/small.toml";

#[test]
fn four_shards_merged_equal_one_unsharded_run() {
    let whole = tmp("whole");
    let o = hil(
        &[
            "campaign",
            CAMPAIGN,
            "--out",
            whole.to_str().unwrap(),
            "-j",
            "2",
            "--shrink-budget",
            "16",
        ],
        &[],
    );
    // Some runs fail (loss bursts drop frames): exit status 1, the summary on stdout.
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(1),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("campaign small: 40 runs"), "{stdout}");

    let shards: Vec<PathBuf> = (1..=4).map(|m| tmp(&format!("shard{m}"))).collect();
    let mut sizes = Vec::new();
    for (m, dir) in shards.iter().enumerate() {
        let spec = format!("{}/4", m + 1);
        let args = [
            "campaign",
            CAMPAIGN,
            "--out",
            dir.to_str().unwrap(),
            "-j",
            "1",
            "--shrink-budget",
            "16",
        ];
        // Shard 3 as a Kubernetes Indexed Job pod sees it: index 2 of 4 completions.
        let o = if m == 2 {
            hil(
                &args,
                &[("JOB_COMPLETION_INDEX", "2"), ("JOB_COMPLETIONS", "4")],
            )
        } else {
            let mut a = args.to_vec();
            a.extend(["--shard", &spec]);
            hil(&a, &[])
        };
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(&format!("in shard {spec}")), "{err}");
        let runs = std::fs::read_dir(dir)
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .starts_with("run-")
            })
            .count();
        sizes.push(runs);
    }
    assert_eq!(sizes.iter().sum::<usize>(), 40, "{sizes:?}");
    assert!(sizes.iter().all(|&n| n > 0), "{sizes:?}");

    let merged = tmp("merged");
    let mut args = vec!["merge", "--out", merged.to_str().unwrap()];
    args.extend(shards.iter().map(|d| d.to_str().unwrap()));
    let o = hil(&args, &[]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    for f in ["results.csv", "results.arrow", "failures.svg"] {
        assert!(
            read(&whole.join(f)) == read(&merged.join(f)),
            "{f} differs between the unsharded run and the merged shards"
        );
    }
    let (a, b) = (
        read(&whole.join("junit.xml")),
        read(&merged.join("junit.xml")),
    );
    assert_eq!(without_times(&a), without_times(&b));
    assert_eq!(
        String::from_utf8_lossy(&a).matches("<testsuites").count(),
        1
    );
    // One suite per run: 40, each with its "run completes" case and the invariants.
    assert_eq!(
        String::from_utf8_lossy(&a).matches("<testsuite ").count(),
        40
    );
    assert_eq!(
        without_wall(&read(&whole.join("summary.txt"))),
        without_wall(&read(&merged.join("summary.txt")))
    );
    // Merging a shard twice is refused.
    let o = hil(
        &[
            "merge",
            "--out",
            tmp("twice").to_str().unwrap(),
            shards[0].to_str().unwrap(),
            shards[0].to_str().unwrap(),
        ],
        &[],
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("overlapping shards"));

    // The failing runs (by the table), each reproduced from its own expanded file and
    // shrunk to the fault that drops frames.
    let csv = String::from_utf8_lossy(&read(&whole.join("results.csv"))).into_owned();
    let head: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
    let failing: Vec<Vec<String>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>())
        .filter(|r| r[col("pass")] == "false")
        .collect();
    assert!(!failing.is_empty());
    for r in &failing {
        // Of these five classes only a loss burst drops frames.
        assert!(r[col("all_faults")].contains("loss_burst"), "{r:?}");
        assert!(r[col("failed")].contains("no frame dropped"), "{r:?}");
    }
    let r = &failing[0];
    let index: u64 = r[col("index")].parse().unwrap();
    let run_dir = whole.join(format!("run-{index:05}"));
    let file = run_dir.join(format!("small-{index:05}.toml"));
    let again = tmp("again");
    let o = common::run(&file, &again);
    assert_eq!(o.status.code(), Some(1));
    let checks = |p: &Path| -> Vec<(String, f64, bool)> {
        let m: serde_json::Value = serde_json::from_slice(&read(&p.join("metrics.json"))).unwrap();
        m["checks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| {
                (
                    c["metric"].as_str().unwrap().to_string(),
                    c["value"].as_f64().unwrap(),
                    c["pass"].as_bool().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(checks(&run_dir), checks(&again));

    let minimal = run_dir.join("minimal.toml");
    let text = String::from_utf8_lossy(&read(&minimal)).into_owned();
    assert!(
        text.contains("still fails invariant 'no frame dropped'"),
        "{text}"
    );
    assert_eq!(text.matches("action = \"fault\"").count(), 1, "{text}");
    assert!(text.contains("class = \"loss_burst\""), "{text}");
    assert!(text.matches("[[event]]").count() <= 2, "{text}");
    let shrunk = tmp("minimal");
    let o = common::run(&minimal, &shrunk);
    assert_eq!(o.status.code(), Some(1));
    let c = checks(&shrunk);
    assert!(
        c.iter()
            .any(|(m, v, pass)| m == "frames_dropped" && *v > 0.0 && !pass),
        "{c:?}"
    );
    for d in [whole, merged, again, shrunk].iter().chain(&shards) {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn a_bad_campaign_fails_before_any_run() {
    let dir = tmp("bad");
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    let base = root().join("scenarios/tests/campaign/base.toml");
    std::fs::write(
        &bad,
        format!(
            "description = \"x\"\nbase = \"{}\"\nruns = 3\n[fault]\nclasses = \"all\"\nat_s = {{ uniform = [0.1, 0.5] }}\n",
            base.display()
        ),
    )
    .unwrap();
    let out = dir.join("out");
    let o = hil(
        &[
            "campaign",
            bad.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        &[],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("bad.toml") && err.contains("fault.at_s"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The stuck-probe rule of the campaign's base is set wrong through `[controller_settings]`
/// (`supervisor.stuck_samples` = 100 000 instead of 40): the campaign finds runs whose stuck
/// probe is not caught, and shrinks one to the lift-off and the stuck fault. The reproducer
/// fails under `hil run`, and the same file with the setting put back passes (detection in
/// 39 periods, 9.75 ms + one period of stamping, docs/architecture.md §8.8): it fails for
/// the weakened setting, not for a run too short or a rotor at rest.
#[test]
fn a_weakened_controller_setting_is_found_and_shrunk_to_two_events() {
    let out = tmp("weakened");
    let o = hil(
        &[
            "campaign",
            "scenarios/tests/campaign/weakened.toml",
            "--out",
            out.to_str().unwrap(),
            "-j",
            "2",
            "--shrink-budget",
            "16",
        ],
        &[],
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(1), "{stdout}");
    let csv = String::from_utf8_lossy(&read(&out.join("results.csv"))).into_owned();
    let head: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    // Exactly the runs with a stuck probe fail, and only the detection invariant.
    assert!(rows.iter().any(|r| r[col("pass")] == "false"), "{csv}");
    for r in &rows {
        let stuck = r[col("all_faults")].contains("sensor_stuck");
        assert_eq!(r[col("pass")] == "false", stuck, "{r:?}");
        if stuck {
            assert_eq!(
                r[col("failed")],
                "stuck probe detected within 20 ms",
                "{r:?}"
            );
        }
    }
    let r = rows.iter().find(|r| r[col("pass")] == "false").unwrap();
    let index: u64 = r[col("index")].parse().unwrap();
    let minimal = out.join(format!("run-{index:05}/minimal.toml"));
    let text = String::from_utf8_lossy(&read(&minimal)).into_owned();
    assert!(text.matches("[[event]]").count() <= 2, "{text}");
    assert_eq!(
        text.matches("class = \"sensor_stuck\"").count(),
        1,
        "{text}"
    );
    assert!(!text.contains("sensor_offset"), "{text}");

    let detect = |dir: &Path| -> (bool, f64) {
        let m: serde_json::Value =
            serde_json::from_slice(&read(&dir.join("metrics.json"))).unwrap();
        let c = m["checks"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["metric"] == "detect_time_ms")
            .unwrap();
        (
            c["pass"].as_bool().unwrap(),
            c["value"].as_f64().unwrap_or(f64::NAN),
        )
    };
    let weak = tmp("weakened-minimal");
    let o = common::run(&minimal, &weak);
    assert_eq!(o.status.code(), Some(1));
    assert!(!detect(&weak).0);
    let fixed_file = out.join("fixed.toml");
    let fixed_text: String = text
        .lines()
        .filter(|l| !l.contains("supervisor.stuck_samples"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert!(
        text.contains("\"supervisor.stuck_samples\" = 100000"),
        "{text}"
    );
    std::fs::write(&fixed_file, fixed_text).unwrap();
    let fixed = tmp("weakened-fixed");
    let o = common::run(&fixed_file, &fixed);
    let (pass, ms) = detect(&fixed);
    assert!(
        o.status.success() && pass,
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    // 40 readings in a row: 39 periods of 250 µs after the first, plus one period of stamping.
    assert!((9.75..=10.0 + 1e-9).contains(&ms), "{ms}");
    for d in [out, weak, fixed] {
        let _ = std::fs::remove_dir_all(d);
    }
}
