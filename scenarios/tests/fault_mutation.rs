//! Mutation check of the fault catalog: every catalog scenario that injects a fault must
//! fail when run without it (`hil run --without-faults`). A fault scenario whose checks pass
//! with its fault switched off tests nothing about that fault.
//!
//! Prints the table (scenario, checks failed without the fault) with `--nocapture`.

use std::path::PathBuf;
use std::process::Command;

mod common;
use common::root;

/// The ride-through fault scenarios whose checks once passed with the fault switched off
/// (issue 16): each must be in the catalog and caught by the check below.
const RIDE_THROUGH: [&str; 12] = [
    "fault_corrupt_crc",
    "fault_duplicate",
    "fault_loss_random",
    "fault_loss_burst",
    "fault_stale",
    "fault_latency_jitter",
    "fault_extra_latency",
    "fault_encoder_missing_counts",
    "fault_sensor_noisy",
    "fault_sensor_offset",
    "fault_sensor_saturated",
    "fault_unbalance_step",
];

#[test]
fn every_fault_scenario_fails_without_its_fault() {
    let catalog = root().join("scenarios/catalog");
    let mut with_faults: Vec<(String, PathBuf)> = std::fs::read_dir(&catalog)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .filter(|p| {
            let text = std::fs::read_to_string(p).unwrap();
            text.lines().any(|l| l.trim() == "action = \"fault\"")
        })
        .map(|p| (p.file_stem().unwrap().to_string_lossy().into_owned(), p))
        .collect();
    with_faults.sort();
    for name in RIDE_THROUGH {
        assert!(
            with_faults.iter().any(|(n, _)| n == name),
            "{name} is not a fault scenario of the catalog"
        );
    }
    let mut survivors = Vec::new();
    println!("{:<32} checks failed without the fault", "scenario");
    for (name, path) in &with_faults {
        let out = common::tmp("mutation", name);
        let o = Command::new(env!("CARGO_BIN_EXE_hil"))
            .current_dir(root())
            .args(["run", path.to_str().unwrap(), "--without-faults", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        let m: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("metrics.json")).unwrap_or_default(),
        )
        .unwrap_or_else(|e| {
            panic!(
                "{name}: no metrics.json ({e})\n{}",
                String::from_utf8_lossy(&o.stderr)
            )
        });
        // The run itself must end as planned: the mutation is caught by a check, not by a
        // crash of the bench.
        assert_eq!(m["end"], "plant finished", "{name}");
        let failed: Vec<String> = m["checks"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["pass"] == false)
            .map(|c| {
                format!(
                    "{}{}",
                    c["metric"].as_str().unwrap(),
                    c["probe"]
                        .as_str()
                        .map_or(String::new(), |p| format!("({p})"))
                )
            })
            .collect();
        println!("{name:<32} {}", failed.join(", "));
        if failed.is_empty() || o.status.code() != Some(1) {
            survivors.push(name.clone());
        }
        let _ = std::fs::remove_dir_all(&out);
    }
    assert!(
        survivors.is_empty(),
        "these fault scenarios pass with their fault switched off: {survivors:?}"
    );
}
