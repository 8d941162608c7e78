//! `hil tune --search grid` and `hil ceiling --search scan` as a farm runs them: the same
//! study unsharded with two parallel runs, and as two shards (separate processes, one from the
//! Kubernetes Indexed Job variables) merged by `hil merge`, give the same optimum, the same
//! verdict for every trial and the same values (to 1e-9 relative: the recorder's stamping can
//! flip a last digit under load, README "Repeatability"); the ceiling is the hand answer of
//! the scenario's bound; a sequential search refuses a shard before running, and a merge
//! refuses overlapping or missing shards.

use std::path::{Path, PathBuf};
use std::process::Output;

mod common;
use common::hil;

fn tmp(name: &str) -> PathBuf {
    common::tmp("study", name)
}

fn ok(o: &Output) -> String {
    let out = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{out}");
    out
}

/// A CSV's rows as fields (no quoted commas in the columns compared here).
fn table(p: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .lines()
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

/// Two tables agree: the same header and text fields, numbers to 1e-9 relative.
fn same_table(a: &[Vec<String>], b: &[Vec<String>]) {
    assert_eq!(a.len(), b.len(), "{a:?}\n{b:?}");
    for (ra, rb) in a.iter().zip(b) {
        assert_eq!(ra.len(), rb.len(), "{ra:?} {rb:?}");
        for (x, y) in ra.iter().zip(rb) {
            match (x.parse::<f64>(), y.parse::<f64>()) {
                (Ok(u), Ok(v)) => assert!((u - v).abs() <= 1e-9 * u.abs().max(v.abs()), "{x} {y}"),
                _ => assert_eq!(x, y),
            }
        }
    }
}

const SPIN: &str = "scenarios/tests/study/spin.toml";

/// Two shards, the second as an Indexed Job pod (index 1 of 2), merged.
fn sharded(args: &[&str], name: &str) -> (PathBuf, Vec<PathBuf>) {
    let shards: Vec<PathBuf> = (1..=2).map(|m| tmp(&format!("{name}-shard{m}"))).collect();
    let mut a: Vec<&str> = args.to_vec();
    a.extend(["--shard", "1/2", "--out", shards[0].to_str().unwrap()]);
    let out = ok(&hil(&a, &[]));
    assert!(
        out.contains("in shard 1/2") && out.contains("merge the shards"),
        "{out}"
    );
    let mut a: Vec<&str> = args.to_vec();
    a.extend(["--out", shards[1].to_str().unwrap()]);
    let out = ok(&hil(
        &a,
        &[("JOB_COMPLETION_INDEX", "1"), ("JOB_COMPLETIONS", "2")],
    ));
    assert!(out.contains("in shard 2/2"), "{out}");
    let merged = tmp(&format!("{name}-merged"));
    ok(&hil(
        &[
            "merge",
            "--out",
            merged.to_str().unwrap(),
            shards[0].to_str().unwrap(),
            shards[1].to_str().unwrap(),
        ],
        &[],
    ));
    // A shard given twice, or one left out, is refused.
    let twice = hil(
        &[
            "merge",
            "--out",
            tmp("twice").to_str().unwrap(),
            shards[0].to_str().unwrap(),
            shards[0].to_str().unwrap(),
        ],
        &[],
    );
    assert!(
        String::from_utf8_lossy(&twice.stderr).contains("overlapping shards"),
        "{}",
        String::from_utf8_lossy(&twice.stderr)
    );
    let one = hil(
        &[
            "merge",
            "--out",
            tmp("one").to_str().unwrap(),
            shards[1].to_str().unwrap(),
        ],
        &[],
    );
    assert!(
        String::from_utf8_lossy(&one.stderr).contains("missing"),
        "{}",
        String::from_utf8_lossy(&one.stderr)
    );
    (merged, shards)
}

#[test]
fn a_sharded_speed_scan_finds_the_ceiling_of_the_unsharded_one() {
    let scan = [
        "ceiling", SPIN, "--lo", "100", "--hi", "500", "--step", "100", "--search", "scan",
    ];
    let whole = tmp("ceiling-whole");
    let mut a = scan.to_vec();
    a.extend(["-j", "2", "--out", whole.to_str().unwrap()]);
    let out = ok(&hil(&a, &[]));
    // The scenario holds the speed at or below 310 rpm from 0.6 s: 100, 200 and 300 rpm pass,
    // 400 and 500 do not (docs of spin.toml).
    assert!(
        out.contains("speed ceiling 300.0 rpm (5 speeds tried)"),
        "{out}"
    );
    let (merged, shards) = sharded(&scan, "ceiling");
    let t = table(&merged.join("speeds.csv"));
    same_table(&t, &table(&whole.join("speeds.csv")));
    let verdicts: Vec<(&str, &str)> = t[1..]
        .iter()
        .map(|r| (r[0].as_str(), r[1].as_str()))
        .collect();
    assert_eq!(
        verdicts,
        [
            ("100", "true"),
            ("200", "true"),
            ("300", "true"),
            ("400", "false"),
            ("500", "false")
        ]
    );
    // The bisecting search is sequential: a shard is refused before anything runs.
    let seq = tmp("ceiling-seq");
    let o = hil(
        &[
            "ceiling",
            SPIN,
            "--shard",
            "1/2",
            "--out",
            seq.to_str().unwrap(),
        ],
        &[],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("sequential") && err.contains("--search scan"),
        "{err}"
    );
    assert!(!seq.exists());
    for d in [whole, merged].iter().chain(&shards) {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn a_sharded_grid_tuning_picks_the_optimum_of_the_unsharded_one() {
    let tune = [
        "tune",
        SPIN,
        "--search",
        "grid",
        "--param",
        "tuning.fd.radial_poles_hz[]=30:90",
        "--points",
        "3",
        "--objective",
        "coil_current_ac_rms_a@0.5:0.8",
    ];
    let whole = tmp("tune-whole");
    let mut a = tune.to_vec();
    a.extend(["-j", "2", "--out", whole.to_str().unwrap()]);
    ok(&hil(&a, &[]));
    let (merged, shards) = sharded(&tune, "tune");
    let t = table(&merged.join("trials.csv"));
    same_table(&t, &table(&whole.join("trials.csv")));
    // The grid: 30, 60, 90 Hz, each trial feasible (the scenario's check passes).
    let x: Vec<&str> = t[1..].iter().map(|r| r[0].as_str()).collect();
    assert_eq!(x, ["30", "60", "90"]);
    // The best is the smallest objective of the table, and both wrote it.
    let best = t[1..]
        .iter()
        .min_by(|a, b| {
            a[1].parse::<f64>()
                .unwrap()
                .total_cmp(&b[1].parse::<f64>().unwrap())
        })
        .unwrap();
    let best_toml = std::fs::read_to_string(merged.join("best.toml")).unwrap();
    assert_eq!(
        best_toml,
        format!(
            "[controller_settings]\n\"tuning.fd.radial_poles_hz\" = [{0}.0, {0}.0]\n",
            best[0]
        )
    );
    assert_eq!(
        best_toml,
        std::fs::read_to_string(whole.join("best.toml")).unwrap()
    );
    // The coordinate search is sequential: a shard from the Job variables is refused too.
    let seq = tmp("tune-seq");
    let mut a: Vec<&str> = tune
        .iter()
        .copied()
        .filter(|s| *s != "grid" && *s != "--search")
        .collect();
    a.extend(["--out", seq.to_str().unwrap()]);
    let o = hil(
        &a,
        &[("JOB_COMPLETION_INDEX", "0"), ("JOB_COMPLETIONS", "2")],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("sequential") && err.contains("--search grid"),
        "{err}"
    );
    for d in [whole, merged, seq].iter().chain(&shards) {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn studies_that_cannot_run_or_would_not_end_are_refused_before_the_first_run() {
    // Each fails at once with the reason, before any run (issue: `--step 0` once asked for
    // 7.6 TB, `--points 100000` grew to 24 GB).
    let ceiling = "scenarios/catalog/ceiling_fd.toml";
    let tune = "scenarios/catalog/tune_fd.toml";
    let out = common::tmp("study", "refused");
    let o = out.to_str().unwrap();
    let k = "--param=tuning.fd.k1=0:8";
    let cases: [(&[&str], &str); 7] = [
        (
            &["ceiling", ceiling, "--step", "0", "--out", o],
            "--step 0: must be above 0",
        ),
        (
            &["ceiling", ceiling, "--step=-5", "--out", o],
            "--step -5: must be above 0",
        ),
        (
            &[
                "ceiling", ceiling, "--hi", "1e9", "--step", "1e-9", "--out", o,
            ],
            "more than the bound of 10000",
        ),
        (
            &["ceiling", ceiling, "--lo", "300", "--hi", "50", "--out", o],
            "must be above the lowest",
        ),
        (
            &[
                "tune",
                tune,
                "--search",
                "grid",
                "--points",
                "100000",
                k,
                "--param=tuning.fd.k2=0:2",
                "--param=tuning.fd.k3=0:2",
                "--objective",
                "window_error_rms_um@0.6:0.9",
                "--out",
                o,
            ],
            "more than the bound of 10000",
        ),
        (
            &[
                "tune",
                tune,
                "--points",
                "0",
                k,
                "--objective",
                "window_error_rms_um@0.6:0.9",
                "--out",
                o,
            ],
            "--points 0",
        ),
        (
            &[
                "tune",
                tune,
                "--rounds",
                "0",
                k,
                "--objective",
                "window_error_rms_um@0.6:0.9",
                "--out",
                o,
            ],
            "--rounds 0",
        ),
    ];
    for (args, want) in cases {
        let r = common::hil(args, &[]);
        let text = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(1), "{args:?}: {text}");
        assert!(text.contains(want), "{args:?}: {text}");
        // Refused before the first run: nothing was written.
        assert!(!out.exists(), "{args:?}: a run started");
    }
}
