//! `hil`'s command line refuses what it cannot do, naming the value and the reason: a
//! duration that is no duration, an empty catalog, an Indexed Job index past its count; and
//! `--all` writes one subdirectory per scenario however many there are.

mod common;
use common::{hil, root, tmp};

fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn observe_refuses_a_duration_that_is_no_duration() {
    for d in ["nan", "-1", "0", "inf"] {
        let o = hil(
            &[
                "observe",
                "--bus",
                "local:cli-x",
                &format!("--duration={d}"),
            ],
            &[],
        );
        assert_eq!(o.status.code(), Some(2), "{d}: {}", text(&o));
        assert!(text(&o).contains("(0, 86400]"), "{d}: {}", text(&o));
    }
}

#[test]
fn an_empty_catalog_is_an_error_not_a_silent_success() {
    let dir = tmp("cli", "empty-catalog");
    std::fs::create_dir_all(&dir).unwrap();
    let d = dir.to_str().unwrap();
    for args in [
        vec!["run", "--all", "--catalog", d],
        vec!["list", "--catalog", d],
    ] {
        let o = hil(&args, &[]);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", text(&o));
        assert!(
            text(&o).contains("holds no scenario file"),
            "{args:?}: {}",
            text(&o)
        );
    }
}

#[test]
fn an_indexed_job_index_past_its_count_names_both_variables() {
    let o = hil(
        &[
            "run",
            "--all",
            "--out",
            tmp("cli", "shard").to_str().unwrap(),
        ],
        &[("JOB_COMPLETION_INDEX", "5"), ("JOB_COMPLETIONS", "2")],
    );
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(
        t.contains("JOB_COMPLETION_INDEX") && t.contains("JOB_COMPLETIONS (2)"),
        "{t}"
    );
    assert!(!t.contains("6/2"), "{t}");
}

#[test]
fn all_writes_one_subdirectory_per_scenario_even_for_one() {
    let cat = tmp("cli", "one-catalog");
    std::fs::create_dir_all(&cat).unwrap();
    std::fs::copy(
        root().join("scenarios/catalog/liftoff.toml"),
        cat.join("liftoff.toml"),
    )
    .unwrap();
    let out = tmp("cli", "one-out");
    let o = hil(
        &[
            "run",
            "--all",
            "--catalog",
            cat.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-pin",
        ],
        &[],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(out.join("liftoff/metrics.json").exists());
    assert!(!out.join("metrics.json").exists());
}
