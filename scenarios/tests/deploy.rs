//! The engines' files in deploy/: the Kubernetes Indexed Job and merge Job, the GitHub
//! Actions workflow and the Dockerfile parse, carry the fields their schemas require (the
//! batch/v1 Job fields checked by hand: no cluster here for `kubectl --dry-run=server`), and
//! run the same `hil campaign` command on a campaign that loads.
//!
//! YAML is read by python3's PyYAML (converted to JSON); without it the test prints a loud
//! SKIPPED line.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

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

/// The fields of batch/v1 JobSpec and core/v1 PodSpec's containers that the manifests may
/// use (a key outside them is a typo the API server would reject in strict mode).
const JOB_SPEC: &[&str] = &[
    "activeDeadlineSeconds",
    "backoffLimit",
    "backoffLimitPerIndex",
    "completionMode",
    "completions",
    "managedBy",
    "manualSelector",
    "maxFailedIndexes",
    "parallelism",
    "podFailurePolicy",
    "podReplacementPolicy",
    "selector",
    "successPolicy",
    "suspend",
    "template",
    "ttlSecondsAfterFinished",
];
const CONTAINER: &[&str] = &[
    "args",
    "command",
    "env",
    "image",
    "imagePullPolicy",
    "name",
    "resources",
    "volumeMounts",
    "workingDir",
];

fn check_job(job: &Value, file: &str) {
    assert_eq!(job["apiVersion"], "batch/v1", "{file}");
    assert_eq!(job["kind"], "Job", "{file}");
    assert!(
        job["metadata"]["name"]
            .as_str()
            .is_some_and(|n| !n.is_empty()),
        "{file}"
    );
    let spec = job["spec"].as_object().unwrap();
    for k in spec.keys() {
        assert!(
            JOB_SPEC.contains(&k.as_str()),
            "{file}: unknown JobSpec field {k}"
        );
    }
    let pod = &job["spec"]["template"]["spec"];
    // A Job's pods must not restart in place (Always is rejected for Jobs).
    assert!(
        matches!(pod["restartPolicy"].as_str(), Some("Never" | "OnFailure")),
        "{file}"
    );
    let containers = pod["containers"].as_array().unwrap();
    assert!(!containers.is_empty(), "{file}");
    for c in containers {
        for k in c.as_object().unwrap().keys() {
            assert!(
                CONTAINER.contains(&k.as_str()),
                "{file}: unknown container field {k}"
            );
        }
        assert!(c["name"].is_string() && c["image"].is_string(), "{file}");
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
    if spec.contains_key("backoffLimitPerIndex") {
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
        println!("SKIPPED: python3 with PyYAML (import yaml) is not available");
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
