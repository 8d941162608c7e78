//! What the process tests of `hil` share: the repository root, scratch directories, `hil`
//! with a clean environment, and finding a run's processes by their command lines.
#![allow(dead_code)] // each test target uses its own part

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root (the catalog's paths are relative to it).
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// A fresh (removed) scratch path for this test process: `<tmp>/amb-hil-<what>-<pid>-<name>`.
/// Whatever is there when the test process exits is removed, whether its tests passed or not
/// (set `AMB_KEEP_TEST_FILES` to keep it for a look after a failure).
pub fn tmp(what: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("amb-hil-{what}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    remove_at_exit(&d);
    d
}

/// The scratch paths [`tmp`] handed out, removed by [`remove_scratch`] at exit.
static SCRATCH: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// Remove `p` (file or directory) when this process exits.
fn remove_at_exit(p: &Path) {
    static REGISTER: std::sync::Once = std::sync::Once::new();
    // SAFETY: atexit takes a plain function that runs once, after main (the test harness
    // returns from main or calls exit, both run it).
    REGISTER.call_once(|| unsafe {
        libc::atexit(remove_scratch);
    });
    SCRATCH
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push(p.to_path_buf());
}

extern "C" fn remove_scratch() {
    if std::env::var_os("AMB_KEEP_TEST_FILES").is_some() {
        return;
    }
    let paths = std::mem::take(&mut *SCRATCH.lock().unwrap_or_else(|e| e.into_inner()));
    for p in paths {
        if p.is_dir() {
            let _ = std::fs::remove_dir_all(&p);
        } else {
            let _ = std::fs::remove_file(&p);
        }
    }
}

/// `hil ARGS` from the repository root, without the Indexed Job variables of the caller's
/// environment, plus `env`.
pub fn hil(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hil"));
    c.current_dir(root())
        .args(args)
        .env_remove("JOB_COMPLETION_INDEX")
        .env_remove("JOB_COMPLETIONS");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

/// Pids of the processes whose command line contains every one of `parts`.
pub fn pids_with(parts: &[&str]) -> Vec<i32> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if parts.iter().all(|p| cmd.contains(p)) {
            found.push(pid);
        }
    }
    found
}

/// `hil run FILE --out DIR`.
pub fn run(file: &Path, out: &Path) -> Output {
    hil(
        &[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        &[],
    )
}

/// Two runs of one scenario recorded the same: `bus.log` and `surface.csv` byte for byte, and
/// `metrics.json` equal but for the fields that are wall time, name the run's private bus,
/// say where its processes ran or name its controller (README, "Repeatability").
pub fn assert_same_run(name: &str, a: &Path, b: &Path) {
    let dirs = [a, b];
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).ok();
    let (a, b) = (
        read(dirs[0], "bus.log").unwrap(),
        read(dirs[1], "bus.log").unwrap(),
    );
    let (la, lb) = (String::from_utf8(a).unwrap(), String::from_utf8(b).unwrap());
    // A whole run's frames, the host's among them (HB_HOST, HOST_MODE).
    assert!(la.lines().count() > 2_000, "{name}");
    for id in [" 700#", " 050#"] {
        assert!(la.contains(id), "{name}: no{id} in bus.log");
    }
    if let Some((k, (x, y))) = la
        .lines()
        .zip(lb.lines())
        .enumerate()
        .find(|(_, (x, y))| x != y)
    {
        panic!("{name}: bus.log line {}: {x} vs {y}", k + 1);
    }
    assert_eq!(la.len(), lb.len(), "{name}: bus.log lengths");
    assert_eq!(
        read(dirs[0], "surface.csv"),
        read(dirs[1], "surface.csv"),
        "{name}: surface.csv"
    );
    let metrics = |d: &Path| {
        let mut m: serde_json::Value =
            serde_json::from_slice(&read(d, "metrics.json").unwrap()).unwrap();
        let o = m.as_object_mut().unwrap();
        for k in ["bus", "wall_time_s", "real_time_factor", "cores", "dut"] {
            assert!(o.remove(k).is_some(), "{k}");
        }
        o["metrics"].as_object_mut().unwrap().retain(|k, _| {
            !k.parse::<scenarios::metrics::Metric>()
                .is_ok_and(|m| m.wall_clock())
        });
        m
    };
    assert_eq!(metrics(dirs[0]), metrics(dirs[1]), "{name}: metrics.json");
}

/// Skip a test that needs a tool this machine lacks, saying so where a passing run shows it:
/// on the process's stderr itself, past libtest's capture (which takes only `print!` and
/// `eprint!`). With `AMB_REQUIRE_TOOLS` set (`.ci/run` installs every such tool and sets it)
/// the missing tool fails the test instead.
pub fn skip(test: &str, why: &str) {
    use std::io::Write as _;
    assert!(
        std::env::var_os("AMB_REQUIRE_TOOLS").is_none(),
        "{test}: {why}, and AMB_REQUIRE_TOOLS is set (CI installs it)"
    );
    let _ = writeln!(std::io::stderr(), "SKIPPED {test}: {why}");
}
