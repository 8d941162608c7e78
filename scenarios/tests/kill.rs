//! The kill matrix (issue 13): SIGKILL and SIGINT of each of `hil`, the plant and the
//! controller, at three moments of a run (as soon as both children are up; mid-run; late, in
//! the cut). For every case: `hil` ends, no process of the run outlives it, no bus directory
//! of the run is left (after a SIGKILL of `hil`, the next run sweeps it), and the outputs are
//! valid or the failure is named: `metrics.json` says why the run ended and `junit.xml` fails
//! "run completes"; each child's report is there unless that child was SIGKILLed (the plant's
//! too when interrupted before its cut); after a SIGKILL of `hil` itself, `bus.log` holds whole
//! lines (the last one possibly cut at a page boundary, where the kernel stops a write when its
//! process is killed) and `run.rrd` the readable prefix that README's "What survives a kill"
//! promises.

use can_protocol::candump::read_log;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::root;

/// Ten seconds of hover at 100 rpm with a cut from 8 s (f_z = L, two edges).
const SCENARIO: &str = r#"description = "kill matrix: lift-off, 100 rpm, a cut late in the run"
duration_s = 10.0
[cut]
start_s = 8.0
feed_m_per_min = 0.785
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

/// Pids of the processes whose command line contains `part`.
fn pids_with(part: &str) -> Vec<i32> {
    common::pids_with(&[part])
}

/// Whether process `pid` runs (an exited process not yet reaped has an empty command line).
fn running(pid: i32) -> bool {
    std::fs::read(format!("/proc/{pid}/cmdline")).is_ok_and(|c| !c.is_empty())
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Target {
    Hil,
    Plant,
    Controller,
}

#[derive(Clone, Copy, Debug)]
enum Moment {
    /// Both children are up (before the lift-off is done).
    Startup,
    /// 40 % of an unkilled run's wall time after that.
    Mid,
    /// 75 %: in the cut.
    Late,
}

fn hil_run(file: &Path, out: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_hil"))
        .current_dir(root())
        .arg("run")
        .arg(file)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Wait for a child to end, at most `limit`.
fn wait(child: &mut Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let end = Instant::now() + limit;
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return Some(s);
        }
        if Instant::now() > end {
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn rerun(args: &[&str], file: &Path) -> Option<bool> {
    Command::new("rerun")
        .args(args)
        .arg(file)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .ok()
        .map(|s| s.success())
}

/// One case; returns what went wrong (empty: nothing).
fn case(
    file: &Path,
    dir: &Path,
    sig: i32,
    target: Target,
    moment: Moment,
    w: Duration,
) -> Vec<String> {
    let name = format!(
        "{target:?}-{}-{moment:?}",
        if sig == libc::SIGKILL { "KILL" } else { "INT" }
    );
    let mut bad = Vec::new();
    // The moments are placed by an earlier run's wall time; a run that comes out faster on a
    // noisy machine may end before a late kill. That case is then run again, killed sooner
    // (the kill is what is tested; a run that ended first tests nothing). The run has ended
    // for this purpose once the plant has: `hil` writes its outputs after that, longer than
    // a quarter of the run when the lockstep is fast.
    let mut attempt = 0;
    let (mut hil, out, plant, controller) = loop {
        let out = dir.join(format!("{name}-{attempt}"));
        let mut hil = hil_run(file, &out);
        let run_dir = out.to_str().unwrap().to_string();
        // Both children up: their command lines name files in the run's directory.
        let up = Instant::now() + Duration::from_secs(60);
        let (plant, controller) = loop {
            let p = pids_with("plant-emulator --bus").into_iter().find(|&p| {
                std::fs::read(format!("/proc/{p}/cmdline"))
                    .is_ok_and(|c| String::from_utf8_lossy(&c).contains(&run_dir))
            });
            let c = pids_with(&format!("{run_dir}/controller.json"))
                .first()
                .copied();
            if let (Some(p), Some(c)) = (p, c) {
                break (p, c);
            }
            assert!(Instant::now() < up, "{name}: the children never came up");
            std::thread::sleep(Duration::from_millis(5));
        };
        let delay = match moment {
            Moment::Startup => Duration::ZERO,
            Moment::Mid => w.mul_f64(0.4),
            Moment::Late => w.mul_f64(0.75),
        };
        std::thread::sleep(delay.mul_f64(0.6f64.powi(attempt)));
        if hil.try_wait().unwrap().is_none() && running(plant) {
            break (hil, out, plant, controller);
        }
        attempt += 1;
        if attempt == 4 {
            bad.push(format!(
                "{name}: the run ended before the kill in 4 tries (moment too late)"
            ));
            return bad;
        }
    };
    let run_dir = out.to_str().unwrap().to_string();
    let pid = match target {
        Target::Hil => hil.id() as i32,
        Target::Plant => plant,
        Target::Controller => controller,
    };
    // SAFETY: kill(2) on a process of this run (our child or its child).
    unsafe {
        libc::kill(pid, sig);
    }
    let Some(status) = wait(&mut hil, Duration::from_secs(60)) else {
        let _ = hil.kill();
        bad.push(format!("{name}: hil did not end"));
        return bad;
    };
    if status.success() {
        bad.push(format!("{name}: hil exited 0"));
    }
    // No process of the run outlives it (PR_SET_PDEATHSIG reaches the children at once).
    let gone = Instant::now() + Duration::from_secs(3);
    while !pids_with(&run_dir).is_empty() && Instant::now() < gone {
        std::thread::sleep(Duration::from_millis(10));
    }
    if !pids_with(&run_dir).is_empty() {
        bad.push(format!("{name}: orphans {:?}", pids_with(&run_dir)));
    }
    if target == Target::Hil && sig == libc::SIGKILL {
        // Whole lines in bus.log, a readable prefix in run.rrd. A SIGKILL during a write ends
        // it where the kernel stopped copying, between two pages of the file: the last line
        // can be cut there, and only there (seen: a file of 7 430 144 bytes, 1814 pages,
        // ending inside a line).
        let log = std::fs::read(out.join("bus.log")).unwrap_or_default();
        let whole = log.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        if whole < log.len() && !log.len().is_multiple_of(4096) {
            bad.push(format!(
                "{name}: bus.log ends inside a line at byte {}, not at a page boundary",
                log.len()
            ));
        }
        match read_log(&log[..whole], "bus.log") {
            // Killed at startup, before the first write-through, it may hold nothing yet.
            Ok(frames) if !frames.is_empty() || matches!(moment, Moment::Startup) => {}
            Ok(_) => bad.push(format!("{name}: bus.log is empty")),
            Err(e) => bad.push(format!("{name}: bus.log: {e}")),
        }
        if rerun(&["rrd", "print"], &out.join("run.rrd")) == Some(false) {
            bad.push(format!("{name}: run.rrd is not readable"));
        }
        return bad;
    }
    let m: serde_json::Value = match std::fs::read_to_string(out.join("metrics.json")) {
        Ok(t) => serde_json::from_str(&t).unwrap(),
        Err(e) => {
            bad.push(format!("{name}: no metrics.json: {e}"));
            return bad;
        }
    };
    let end = m["end"].as_str().unwrap_or("").to_string();
    let named = match (target, sig) {
        (Target::Hil, _) => end == "interrupted",
        (Target::Plant, libc::SIGKILL) => end.contains("plant") && end.contains("SIGKILL"),
        (Target::Plant, _) => end.contains("plant stopped"),
        (Target::Controller, libc::SIGKILL) => {
            end.contains("controller") && end.contains("SIGKILL")
        }
        (Target::Controller, _) => end.contains("controller exited"),
    };
    if !named || m["pass"] != false {
        bad.push(format!(
            "{name}: metrics.json end '{end}', pass {}",
            m["pass"]
        ));
    }
    let junit = std::fs::read_to_string(out.join("junit.xml")).unwrap_or_default();
    if !junit.contains("name=\"run completes\"><failure") {
        bad.push(format!("{name}: junit.xml does not fail 'run completes'"));
    }
    for (child, report) in [
        (Target::Plant, "plant.json"),
        (Target::Controller, "controller.json"),
    ] {
        let killed = target == child && sig == libc::SIGKILL;
        if !killed && !out.join(report).exists() {
            bad.push(format!("{name}: no {report}"));
        }
    }
    if rerun(&["rrd", "verify"], &out.join("run.rrd")) == Some(false) {
        bad.push(format!("{name}: run.rrd does not verify"));
    }
    bad
}

#[test]
fn every_process_killed_or_interrupted_at_any_moment_leaves_no_orphan_and_a_named_failure() {
    let dir = common::tmp("kill", "runs");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("kill.toml");
    std::fs::write(&file, SCENARIO).unwrap();
    // An unkilled run: it passes, and its wall time places the moments.
    let mut base = hil_run(&file, &dir.join("whole"));
    assert!(wait(&mut base, Duration::from_secs(120)).unwrap().success());
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("whole/metrics.json")).unwrap())
            .unwrap();
    let w = Duration::from_secs_f64(m["wall_time_s"].as_f64().unwrap());
    let bus_base = can_protocol::bus::local::base_dir();
    let mut bad = Vec::new();
    let mut cases = 0;
    for sig in [libc::SIGKILL, libc::SIGINT] {
        for target in [Target::Hil, Target::Plant, Target::Controller] {
            for moment in [Moment::Startup, Moment::Mid, Moment::Late] {
                bad.extend(case(&file, &dir, sig, target, moment, w));
                cases += 1;
            }
        }
    }
    assert_eq!(cases, 18);
    // One more run sweeps what the SIGKILLed runners left; then no bus of this test's runs.
    let mut sweep = hil_run(&file, &dir.join("sweep"));
    let _ = wait(&mut sweep, Duration::from_secs(120));
    let left: Vec<String> = std::fs::read_dir(&bus_base)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("hil-") && n.ends_with("-kill"))
        .collect();
    if !left.is_empty() {
        bad.push(format!("bus directories left: {left:?}"));
    }
    assert!(
        bad.is_empty(),
        "{} of 18 cases failed:\n{}",
        bad.len(),
        bad.join("\n")
    );
    let _ = std::fs::remove_dir_all(&dir);
}
