//! The engines' files in deploy/: the Kubernetes Indexed Job and merge Job and the GitHub
//! Actions workflow pass their published schemas (`kubernetes-validate --strict`,
//! `check-jsonschema`: no cluster here for `kubectl apply --dry-run=server`), and together
//! with the Dockerfile run the same `hil campaign` command on a campaign that loads.
//!
//! YAML is read by python3's PyYAML (converted to JSON); without it, or without a
//! validator, the test prints a loud SKIPPED line (.ci/run installs all three).

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::root;

/// Every YAML document of a file as JSON, or None without python3 + PyYAML.
fn yaml_docs(path: &Path) -> Option<Vec<Value>> {
    let o = Command::new("python3")
        .args([
            "-c",
            "import json, sys, yaml; print(json.dumps(list(yaml.safe_load_all(open(sys.argv[1])))))",
        ])
        .arg(path)
        .output()
        .ok()?;
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        if err.contains("No module named 'yaml'") {
            return None;
        }
        panic!("{}: not YAML: {err}", path.display());
    }
    Some(serde_json::from_slice(&o.stdout).unwrap())
}

/// Validate files against their published schemas with a tool nobody here wrote, or None
/// when the tool is not installed: `kubernetes-validate --strict` (the Kubernetes 1.37
/// OpenAPI schemas it carries; strict: an unknown field is an error, as the API server's
/// strict field validation makes it) or `check-jsonschema --builtin-schema
/// vendor.github-workflows` (SchemaStore's workflow schema, which it carries). Returns the
/// tool's verdict and its output.
fn validate(tool: &str, files: &[&Path]) -> Option<(bool, String)> {
    let mut cmd = match tool {
        "kubernetes-validate" => {
            let mut c = Command::new("kubernetes-validate");
            c.arg("--strict");
            c
        }
        "check-jsonschema" => {
            let mut c = Command::new("check-jsonschema");
            c.args(["--builtin-schema", "vendor.github-workflows"]);
            c
        }
        _ => unreachable!("{tool}"),
    };
    let o = cmd.args(files).output().ok()?;
    Some((
        o.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        ),
    ))
}

/// The engines' files pass their schemas, and a copy with one misspelt field does not (so a
/// validator that accepts everything fails this test).
#[test]
fn the_manifests_and_the_workflow_pass_their_schemas() {
    let dir = common::tmp("deploy", "schemas");
    std::fs::create_dir_all(&dir).unwrap();
    let cases = [
        (
            "kubernetes-validate",
            vec![
                root().join("deploy/k8s/campaign-job.yaml"),
                root().join("deploy/k8s/merge-job.yaml"),
            ],
            ("completionMode:", "completionMod:"),
        ),
        (
            "check-jsonschema",
            vec![root().join("deploy/github-actions/campaign.yml")],
            ("runs-on:", "runs_on:"),
        ),
    ];
    for (tool, files, (from, to)) in cases {
        let paths: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
        let Some((ok, out)) = validate(tool, &paths) else {
            common::skip(
                "the_manifests_and_the_workflow_pass_their_schemas",
                &format!("{tool} is not installed (.ci/run installs it)"),
            );
            continue;
        };
        assert!(ok, "{tool}: {out}");
        let text = std::fs::read_to_string(&files[0]).unwrap();
        assert!(text.contains(from), "{}", files[0].display());
        let bad = dir.join(files[0].file_name().unwrap());
        std::fs::write(&bad, text.replacen(from, to, 1)).unwrap();
        let (ok, out) = validate(tool, &[&bad]).unwrap();
        assert!(!ok, "{tool} accepted a misspelt field: {out}");
        assert!(
            out.contains(to.trim_end_matches(':')) || out.contains("required"),
            "{tool}: {out}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// What the schema does not say: a Job's pods never restart in place, and every mounted
/// volume is declared.
fn check_job(job: &Value, file: &str) {
    assert_eq!(job["apiVersion"], "batch/v1", "{file}");
    assert_eq!(job["kind"], "Job", "{file}");
    let pod = &job["spec"]["template"]["spec"];
    // A Job's pods must not restart in place (Always is rejected for Jobs).
    assert!(
        matches!(pod["restartPolicy"].as_str(), Some("Never" | "OnFailure")),
        "{file}"
    );
    let containers = pod["containers"].as_array().unwrap();
    assert!(!containers.is_empty(), "{file}");
    for c in containers {
        for m in c["volumeMounts"].as_array().into_iter().flatten() {
            let name = m["name"].as_str().unwrap();
            assert!(
                pod["volumes"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|v| v["name"] == name),
                "{file}: volume {name} not declared"
            );
        }
    }
    if job["spec"].get("backoffLimitPerIndex").is_some() {
        assert_eq!(job["spec"]["completionMode"], "Indexed", "{file}");
    }
}

fn shell_line(c: &Value) -> String {
    c["args"][0].as_str().unwrap().to_string()
}

/// The campaign command a file runs: from `hil campaign` (or `campaign` as the image's
/// argument) to the first option that differs per engine.
fn campaign_command(line: &str) -> String {
    let start = line.find("campaign scenarios/").unwrap();
    let line = &line[start..];
    let end = line.find(" --shard").or(line.find(" --out")).unwrap();
    line[..end].split_whitespace().collect::<Vec<_>>().join(" ")
}

#[test]
fn the_engines_run_the_same_campaign_command() {
    let k8s = root().join("deploy/k8s/campaign-job.yaml");
    let Some(docs) = yaml_docs(&k8s) else {
        common::skip(
            "the_engines_run_the_same_campaign_command",
            "python3 with PyYAML (import yaml) is not available",
        );
        return;
    };
    let job = docs.iter().find(|d| d["kind"] == "Job").unwrap();
    check_job(job, "campaign-job.yaml");
    let spec = &job["spec"];
    assert_eq!(spec["completionMode"], "Indexed");
    let n = spec["completions"].as_u64().unwrap();
    assert!(n >= 2);
    assert!(spec["parallelism"].as_u64().unwrap() <= n);
    let c = &spec["template"]["spec"]["containers"][0];
    // hil reads the pod's index and the count: JOB_COMPLETIONS must be the completions.
    let env = c["env"].as_array().unwrap();
    let completions = env.iter().find(|e| e["name"] == "JOB_COMPLETIONS").unwrap();
    assert_eq!(completions["value"].as_str().unwrap(), n.to_string());
    let k8s_line = shell_line(c);
    assert!(
        k8s_line.contains("shard-$JOB_COMPLETION_INDEX"),
        "{k8s_line}"
    );
    assert!(
        !k8s_line.contains("--shard"),
        "the shard comes from the Job: {k8s_line}"
    );
    // The PVC the pods mount is in the same file.
    let claim = job["spec"]["template"]["spec"]["volumes"][0]["persistentVolumeClaim"]["claimName"]
        .as_str()
        .unwrap();
    assert!(docs
        .iter()
        .any(|d| d["kind"] == "PersistentVolumeClaim" && d["metadata"]["name"] == claim));

    let merge = yaml_docs(&root().join("deploy/k8s/merge-job.yaml")).unwrap();
    check_job(&merge[0], "merge-job.yaml");
    let merge_line = shell_line(&merge[0]["spec"]["template"]["spec"]["containers"][0]);
    assert!(
        merge_line.contains("hil merge /results/shard-*"),
        "{merge_line}"
    );

    let gh = yaml_docs(&root().join("deploy/github-actions/campaign.yml")).unwrap();
    let wf = &gh[0];
    // PyYAML reads the key `on` as the boolean true (YAML 1.1).
    assert!(wf.get("on").or(wf.get("true")).is_some(), "no trigger");
    let jobs = wf["jobs"].as_object().unwrap();
    let shard = &jobs["shard"];
    let matrix: Vec<u64> = shard["strategy"]["matrix"]["shard"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let m = matrix.len() as u64;
    assert_eq!(matrix, (1..=m).collect::<Vec<_>>());
    assert_eq!(shard["strategy"]["fail-fast"], false);
    assert_eq!(shard["needs"], "image");
    let step = shard["steps"]
        .as_array()
        .unwrap()
        .iter()
        .find_map(|s| s["run"].as_str().filter(|r| r.contains("campaign ")))
        .unwrap();
    assert!(
        step.contains(&format!("--shard ${{{{ matrix.shard }}}}/{m}")),
        "{step}"
    );
    let merge_job = &jobs["merge"];
    assert_eq!(merge_job["needs"], "shard");
    let merge_step = merge_job["steps"]
        .as_array()
        .unwrap()
        .iter()
        .find_map(|s| s["run"].as_str().filter(|r| r.contains("merge ")))
        .unwrap();
    for k in 1..=m {
        assert!(
            merge_step.contains(&format!("/results/shard-{k}")),
            "{merge_step}"
        );
    }
    for j in jobs.values() {
        assert!(j["runs-on"].is_string() && j["steps"].is_array());
    }

    // One command on both engines, on a campaign that loads.
    assert_eq!(campaign_command(&k8s_line), campaign_command(step));
    let file = campaign_command(step)
        .split_whitespace()
        .nth(1)
        .unwrap()
        .to_string();
    let c = scenarios::campaign::Campaign::from_file(&root().join(&file)).unwrap();
    assert!(c.runs >= 500);

    // The image builds the three binaries hil needs side by side.
    let docker = std::fs::read_to_string(root().join("deploy/Dockerfile")).unwrap();
    for b in ["hil", "controller", "plant-emulator"] {
        assert!(docker.contains(&format!("target/debug/{b}")), "{b}");
    }
    assert!(docker.contains("ENTRYPOINT [\"hil\"]"));
    assert!(docker.contains("COPY scenarios/campaigns/"));
}
