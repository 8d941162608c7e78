//! `hil` as a user runs it: outputs of a run, a failing check's exit status, bad files,
//! and `hil observe` of a bus it did not start.

use can_protocol::candump::read_log;
use can_protocol::frame::KernelFrame;
use can_protocol::Catalog;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn out(name: &str) -> PathBuf {
    common::tmp("test", name)
}

/// A fresh scratch directory for this test with a scenario file `NAME.toml` in it.
fn scratch_scenario(name: &str, toml: &str) -> (PathBuf, PathBuf) {
    let dir = out(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, toml).unwrap();
    (dir, file)
}

/// `hil run FILE --out DIR` from the repository root.
fn hil_run(file: &Path, out_dir: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hil"));
    c.current_dir(root())
        .arg("run")
        .arg(file)
        .arg("--out")
        .arg(out_dir);
    c
}

mod common;
use common::{assert_same_run, hil, pids_with, root};

#[test]
fn a_run_writes_every_output_and_a_failed_check_fails_the_run() {
    let dir = out("liftoff");
    let o = Command::new(env!("CARGO_BIN_EXE_hil"))
        .current_dir(root())
        .args([
            "run",
            "scenarios/catalog/liftoff.toml",
            "--out",
            dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("PASS final_state"), "{stdout}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["pass"], true);
    // The run is recorded to its end: the last telemetry the runner took into its tables is
    // that of the last period of the scenario's duration (liftoff.toml: 1.0 s, FD: 250 µs
    // periods, telemetry every period). A recorder that stopped when the plant exited lost
    // the frames it had not read yet.
    let sim = m["sim_time_s"].as_f64().unwrap();
    assert!(
        (sim - (1.0 - 250e-6)).abs() < 1e-9,
        "recorded up to {sim} s of 1.0 s"
    );
    // The bus log is a complete candump file: as many records as frames recorded.
    let recs = read_log(
        std::io::BufReader::new(std::fs::File::open(dir.join("bus.log")).unwrap()),
        "bus.log",
    )
    .unwrap();
    assert_eq!(recs.len() as u64, m["frames"].as_u64().unwrap());
    // In lockstep it is stamped in simulated time on an interface named after the scenario:
    // each TEL_PLANT at the SimTime it carries (the plant's own clock, decoded here), every
    // other frame at the time of one of them (the period it is filed under) or at 0 (before
    // the first). The log is in arrival order: a frame filed under an earlier period may
    // follow later telemetry (the recorder reads the senders' rings in batches).
    let mut tel_times = std::collections::BTreeSet::new();
    let mut others = Vec::new();
    for r in &recs {
        assert_eq!(r.iface, "liftoff");
        let KernelFrame::Data(f) = r.frame else {
            continue;
        };
        if let Some(Ok((m, v))) = can_protocol::bench::decode_named(Catalog::amb(), &f) {
            if m.name == "TEL_PLANT" {
                let sim = v[m.signal_index("SimTime").unwrap()];
                let t = r.timestamp_us as f64 * 1e-6;
                assert!(
                    (t - sim).abs() <= 0.5e-6,
                    "TEL_PLANT of {sim} s logged at {t} s"
                );
                tel_times.insert(r.timestamp_us);
                continue;
            }
        }
        others.push(r.timestamp_us);
    }
    assert_eq!(
        tel_times.len(),
        4000,
        "one telemetry per period of 1 s at 4 kHz"
    );
    for t in others {
        assert!(
            t == 0 || tel_times.contains(&t),
            "a frame at {t} µs, no period's time"
        );
    }
    let junit = std::fs::read_to_string(dir.join("junit.xml")).unwrap();
    assert!(
        junit.contains("<testsuite name=\"liftoff\"") && junit.matches("<testcase").count() == 6,
        "{junit}"
    );
    assert!(std::fs::metadata(dir.join("run.rrd")).unwrap().len() > 10_000);

    // The same scenario with an impossible bound: exit status 1 and a JUnit failure.
    let text = std::fs::read_to_string(root().join("scenarios/catalog/liftoff.toml")).unwrap();
    let bad = out("impossible.toml");
    std::fs::write(&bad, text.replace("max = 5.0", "max = 0.0")).unwrap();
    let dir2 = out("impossible");
    let o = Command::new(env!("CARGO_BIN_EXE_hil"))
        .current_dir(root())
        .args([
            "run",
            bad.to_str().unwrap(),
            "--out",
            dir2.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(std::fs::read_to_string(dir2.join("junit.xml"))
        .unwrap()
        .contains("<failure"));
}

#[test]
fn bad_scenario_files_name_file_and_place() {
    let bad = out("bad.toml");
    std::fs::write(
        &bad,
        "description = \"x\"\nduration_s = 1.0\n[[event]]\nat_s = 0.1\naction = \"levitat\"\n",
    )
    .unwrap();
    // `hil run FILE` that must fail: its standard error.
    let refused = |file: &Path| {
        let o = Command::new(env!("CARGO_BIN_EXE_hil"))
            .arg("run")
            .arg(file)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{}", file.display());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = refused(&bad);
    assert!(
        e.contains("bad.toml") && e.contains("event[0].action"),
        "{e}"
    );
    // A file that is not there: its name and the system's reason, once (the reason used to
    // print twice, as the message's and again as its source's).
    let e = refused(&out("no-such-scenario.toml"));
    assert!(e.contains("no-such-scenario.toml"), "{e}");
    let why = std::io::Error::from_raw_os_error(2).to_string();
    assert_eq!(e.matches(why.as_str()).count(), 1, "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    let o = Command::new(env!("CARGO_BIN_EXE_hil"))
        .current_dir(root())
        .args(["list"])
        .output()
        .unwrap();
    let list = String::from_utf8_lossy(&o.stdout);
    assert!(
        list.lines().count() >= 20 && list.contains("paper_compensated"),
        "{list}"
    );
}

#[test]
fn observe_records_a_bus_it_did_not_start() {
    let bus = format!("local:observe-{}", std::process::id());
    let dir = out("observe");
    let mut obs = Command::new(env!("CARGO_BIN_EXE_hil"))
        .args([
            "observe",
            "--bus",
            &bus,
            "--out",
            dir.to_str().unwrap(),
            "--duration",
            "3",
        ])
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(300));
    let bin = std::env::current_exe()
        .unwrap()
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .to_path_buf();
    let plant = Command::new(bin.join("plant-emulator"))
        .args(["--bus", &bus, "--duration", "0.2", "--wait-controller", "0"])
        .output()
        .unwrap();
    assert!(
        plant.status.success(),
        "{}",
        String::from_utf8_lossy(&plant.stderr)
    );
    assert!(obs.wait().unwrap().success());
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    // 800 periods of FD: at least the 800 sensor frames and 800 telemetry frames.
    assert!(m["frames"].as_u64().unwrap() >= 1600, "{m}");
    assert_eq!(m["metrics"]["missed_frames"], 0.0);
    assert!(dir.join("run.rrd").exists() && dir.join("bus.log").exists());
}

/// The part of a lockstep run's `bus.log` that is the same every run by design: per message,
/// its payloads in the order sent. Left out: the timestamps (simulated time, but a frame on a
/// period boundary may be filed in either period), the
/// interleaving of plant and controller frames (two connections the recorder merges),
/// heartbeats (also sent on wall-clock intervals while the processes wait for each other),
/// and TEL_CTL's ComputeTime (a wall-time measurement), zeroed with the E2E_CRC over it.
fn telemetry_streams(dir: &Path) -> BTreeMap<String, Vec<Vec<u8>>> {
    let cat = Catalog::amb();
    let recs = read_log(
        std::io::BufReader::new(std::fs::File::open(dir.join("bus.log")).unwrap()),
        "bus.log",
    )
    .unwrap();
    let mut streams: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    for r in recs {
        let KernelFrame::Data(f) = r.frame else {
            continue;
        };
        let name = cat
            .by_id(f.id())
            .map_or_else(|| f.id().to_string(), |m| m.name.clone());
        if name.starts_with("HB_") {
            continue;
        }
        let mut data = f.data().to_vec();
        if name == "TEL_CTL" {
            let m = cat.message("TEL_CTL").unwrap();
            for s in ["ComputeTime", "E2E_CRC"] {
                m.signal(s).unwrap().encode_raw(&mut data, 0);
            }
        }
        streams.entry(name).or_default().push(data);
    }
    streams
}

#[test]
fn lockstep_runs_are_repeatable() {
    // The runner holds the plant at each timeline event's period, so commands land in the
    // same period every run: two runs of a scenario with levitation, speed, tracking and a
    // lag-compensation switch give bit-identical telemetry (README), compared frame by frame
    // as recorded on the bus (sensor sets, duty sets, plant and controller telemetry).
    let text = r#"
description = "repeatability"
profile = "fd"
duration_s = 0.9
[[event]]
at_s = 0.02
action = "levitate"
[[event]]
at_s = 0.05
action = "speed"
rpm = 100.0
[[event]]
at_s = 0.37
action = "track_on"
compensate = true
ramp_time_s = 0.02
[[event]]
at_s = 0.6
action = "compensation"
k1 = 4.0
k2 = 0.0
k3 = 1.0
[[check]]
metric = "window_error_rms_um"
from_s = 0.45
to_s = 0.9
min = 0
"#;
    let dir = out("repeat");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("repeat.toml");
    std::fs::write(&file, text).unwrap();
    let mut runs = Vec::new();
    let mut logs = Vec::new();
    for k in 0..2 {
        let o = dir.join(format!("run{k}"));
        let r = Command::new(env!("CARGO_BIN_EXE_hil"))
            .current_dir(root())
            .args(["run", file.to_str().unwrap(), "--out", o.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stdout));
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(o.join("metrics.json")).unwrap())
                .unwrap();
        runs.push(m);
        logs.push(telemetry_streams(&o));
    }
    // Every period's sensor set and plant telemetry is in the record (0.9 s at 4 kHz), and
    // the controller's streams are there: the comparison is of whole runs.
    for name in ["FD_SENS", "TEL_PLANT"] {
        assert_eq!(logs[0].get(name).map_or(0, Vec::len), 3600, "{name}");
    }
    for name in ["FD_DUTY", "TEL_CTL"] {
        assert!(logs[0].get(name).is_some_and(|v| !v.is_empty()), "{name}");
    }
    assert_eq!(
        logs[0].keys().collect::<Vec<_>>(),
        logs[1].keys().collect::<Vec<_>>()
    );
    for (name, a) in &logs[0] {
        let b = &logs[1][name];
        let first = a.iter().zip(b).position(|(x, y)| x != y);
        assert!(
            a.len() == b.len() && first.is_none(),
            "{name}: {} vs {} frames, first difference at frame {first:?}",
            a.len(),
            b.len()
        );
    }
    // The metrics too: the recorder stamps every frame with the simulated time of the
    // telemetry sent before it, and the controller's report counts no sensor watchdog after
    // the plant announced its end (it used to count 0 or 1, by how fast the controller was
    // stopped). Sums over frames may add in another order when two senders' frames arrive
    // interleaved differently: equal to 1e-9 relative.
    let (ma, mb) = (&runs[0]["metrics"], &runs[1]["metrics"]);
    let keys: Vec<_> = ma.as_object().unwrap().keys().collect();
    assert_eq!(keys, mb.as_object().unwrap().keys().collect::<Vec<_>>());
    for k in keys {
        // Wall time by definition (README, "Repeatability"): not compared.
        if k.parse::<scenarios::metrics::Metric>()
            .is_ok_and(|m| m.wall_clock())
        {
            continue;
        }
        let (a, b) = (ma[k].as_f64(), mb[k].as_f64());
        let same = match (a, b) {
            (Some(a), Some(b)) => a == b || (a - b).abs() <= 1e-9 * a.abs().max(b.abs()),
            _ => ma[k] == mb[k],
        };
        assert!(same, "{k}: {} vs {}", ma[k], mb[k]);
    }
    assert_eq!(ma["sensor_timeouts"].as_f64(), Some(0.0));
    assert!(runs.iter().all(|m| m["metrics"]["duty_sets"].is_number()));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn lockstep_runs_write_byte_identical_logs() {
    // Two runs each of lift-off, a stuck sensor fault and the paper's compensated cut: bus.log
    // (every frame on the bus, the runner's own included) and surface.csv byte for byte, and
    // metrics.json equal but for the fields that are wall time, name this run's private bus
    // or say where its processes ran, by definition (README, "Repeatability"). The first run
    // is placed on two cores (a claim of its own: no other test's run holds it), the second is
    // left to the scheduler (`--no-pin`).
    let cores = two_cores();
    for name in ["liftoff", "fault_sensor_stuck", "paper_compensated"] {
        let file = root()
            .join("scenarios/catalog")
            .join(format!("{name}.toml"));
        let dirs: Vec<PathBuf> = (0..2)
            .map(|k| {
                let o = out(&format!("identical-{name}-{k}"));
                let _ = std::fs::remove_dir_all(&o);
                let mut c = hil_run(&file, &o);
                if k == 0 {
                    placeable(&mut c, &o.with_extension("lock"), cores);
                } else {
                    c.arg("--no-pin");
                }
                let r = c.output().unwrap();
                assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stdout));
                let placed = placed(&o, cores);
                assert_eq!(
                    placed,
                    cores.is_some() && k == 0,
                    "{name} run {k}: {:?}",
                    placed_as(&o)
                );
                o
            })
            .collect();
        let lines = std::fs::read_to_string(dirs[0].join("bus.log")).unwrap();
        assert!(lines.lines().count() > 10_000, "{name}");
        assert_same_run(name, &dirs[0], &dirs[1]);
        // The recorder alone (`hil bench`'s replay) takes the run's frames in the run's order
        // and writes the same bus.log: its stamps come from the frames, not from the clock.
        let sc = scenarios::scenario::Scenario::from_file(&file).unwrap();
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dirs[0].join("metrics.json")).unwrap()).unwrap();
        let o = out(&format!("identical-{name}-replay"));
        let _ = std::fs::remove_dir_all(&o);
        let rtf = m["real_time_factor"].as_f64().unwrap();
        let r = scenarios::run::replay(&sc, &dirs[0].join("bus.log"), &o, rtf).unwrap();
        let again = std::fs::read_to_string(o.join("bus.log")).unwrap();
        assert!(
            again == lines,
            "{name}: the replay's bus.log differs from the run's"
        );
        assert_eq!(
            r.frames,
            lines.lines().count() as u64,
            "{name}: frames, bus.log's lines"
        );
        // (serde_json reads a float to within an ulp, not always exactly.)
        let sim = m["sim_time_s"].as_f64().unwrap();
        assert!(
            (r.sim_s - sim).abs() <= 1e-12,
            "{name}: simulated time {} vs {sim}",
            r.sim_s
        );
        assert!(
            r.loop_cpu_s > 0.0 && r.cpu_s >= r.loop_cpu_s,
            "{name}: {r:?}"
        );
        // Another scenario's log is not taken for this one's.
        let other = scenarios::scenario::Scenario::from_file(
            &root().join("scenarios/catalog/timing_classic.toml"),
        )
        .unwrap();
        let e = scenarios::run::replay(&other, &dirs[0].join("bus.log"), &o, rtf).unwrap_err();
        assert!(
            format!("{e:#}").contains("only a lockstep run's bus.log"),
            "{e:#}"
        );
        for d in dirs.into_iter().chain([o]) {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// The first two cores this test process may use, from the kernel's `Cpus_allowed_list`
/// ("0-1,4"); `None` on a machine of one.
fn two_cores() -> Option<[usize; 2]> {
    let text = std::fs::read_to_string("/proc/self/status").unwrap();
    let list = text
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim();
    let cores: Vec<usize> = list
        .split(',')
        .flat_map(|r| {
            let (a, b) = r.split_once('-').unwrap_or((r, r));
            a.parse::<usize>().unwrap()..=b.parse::<usize>().unwrap()
        })
        .collect();
    (cores.len() >= 2).then(|| [cores[0], cores[1]])
}

/// Make `hil` a run that places its processes: on two cores only (so that a machine with more
/// places too), with a claim file of its own (`AMB_HIL_PLACED_LOCK`).
fn placeable(c: &mut Command, claim: &Path, cores: Option<[usize; 2]>) {
    use std::os::unix::process::CommandExt;
    c.env("AMB_HIL_PLACED_LOCK", claim);
    if let Some([a, b]) = cores {
        // SAFETY: between fork and exec only sched_setaffinity on the child itself, with a
        // set built on its stack (async-signal-safe).
        unsafe {
            c.pre_exec(move || {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_SET(a, &mut set);
                libc::CPU_SET(b, &mut set);
                if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
}

/// What a run's metrics.json says of where its processes ran.
fn placed_as(dir: &Path) -> serde_json::Value {
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap();
    m["cores"].clone()
}

/// Whether the run placed its processes, and if so the plant on the first of `cores` and the
/// other two on the second (for all the run, or until other processes crowded the cores:
/// tests run beside each other).
fn placed(dir: &Path, cores: Option<[usize; 2]>) -> bool {
    match placed_as(dir) {
        serde_json::Value::Null => false,
        serde_json::Value::String(s) => {
            let [a, b] = cores.expect("placed on a machine of one core");
            let layout = format!(
                "plant on core {a}, controller and recorder on core {b} (the controller on core \
                 {a} while the recorder works through a batch)"
            );
            let rest = s
                .strip_prefix(&layout)
                .unwrap_or_else(|| panic!("cores: {s}"));
            assert!(
                rest.is_empty() || rest.starts_with("; given up at t = "),
                "cores: {s}"
            );
            true
        }
        v => panic!("cores: {v}"),
    }
}

#[test]
fn one_run_at_a_time_is_placed() {
    // While a run holds the claim (here the test holds it, as a placed run would), another
    // lockstep run is left to the scheduler; once it is free, a run on two cores is placed,
    // and a placed run that finds another busy process on its cores gives its layout up.
    let cores = two_cores();
    let dir = out("placed");
    std::fs::create_dir_all(&dir).unwrap();
    let lock = dir.join("claim.lock");
    let claim = std::fs::File::create(&lock).unwrap();
    // SAFETY: flock on a descriptor this test owns.
    assert_eq!(
        unsafe {
            libc::flock(
                std::os::fd::AsRawFd::as_raw_fd(&claim),
                libc::LOCK_EX | libc::LOCK_NB,
            )
        },
        0
    );
    let run = |k: usize, scenario: &str| {
        let o = dir.join(format!("run-{k}"));
        let file = root().join(format!("scenarios/catalog/{scenario}.toml"));
        let mut c = hil_run(&file, &o);
        placeable(&mut c, &lock, cores);
        let r = c.output().unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stdout));
        (o, String::from_utf8_lossy(&r.stdout).into_owned())
    };
    let (o, stdout) = run(0, "liftoff");
    assert!(!placed(&o, cores), "{stdout}");
    assert!(!stdout.contains("placed:"), "{stdout}");
    drop(claim);
    let (o, stdout) = run(1, "liftoff");
    assert_eq!(placed(&o, cores), cores.is_some(), "{stdout}");
    assert_eq!(
        stdout.contains("\n  placed: plant on core"),
        cores.is_some(),
        "{stdout}"
    );
    let Some([a, b]) = cores else {
        return;
    };
    // A busy process on the two cores (here `yes`) beside a placed run of the paper scenario
    // (0.7 s and more of wall time, the watch's verdict comes after 0.4 s): the run gives its
    // layout up and says when and why.
    struct Busy(std::process::Child);
    impl Drop for Busy {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let _busy = Busy(
        Command::new("taskset")
            .args(["-c", &format!("{a},{b}"), "yes"])
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let (o, stdout) = run(2, "paper_compensated");
    assert!(placed(&o, cores), "{stdout}");
    let cores = placed_as(&o);
    let s = cores.as_str().unwrap();
    assert!(s.contains("; given up at t = "), "{s}");
    assert!(s.contains(" s, other processes taking "), "{s}");
}

/// Two runs of scenario `name`, written to `a` and `b`, are the same: bus.log (every frame
/// on the bus, the runner's own included) and surface.csv byte for byte, metrics.json equal
/// but for the fields that are wall time, name the run's private bus or say where its
/// processes ran, by definition.
#[test]
fn integrating_ahead_changes_nothing() {
    // The lockstep plant integrates each period up to the earliest arrival of its duty set
    // while the controller computes it; integrating only once the set is in must give the
    // same run, to the bit: the plant's final-state digest, bus.log, surface.csv, metrics.
    // The scenarios: the paper's cut; a killed controller whose missing sets trip the
    // watchdog (the period that trips it zeroes the duties from its start) and a host reset
    // re-arming the drive; an extra latency and a random latency jitter (both move the sets'
    // arrivals and draw from the fault layer's generator); duplicated and randomly lost
    // frames in both directions (repeated counters, spoiled replies); a watchdog trip by lost
    // sensor frames; the classic profile (a duty set of two frames).
    let plant = |d: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(d.join("plant.json")).unwrap()).unwrap()
    };
    for name in [
        "paper_compensated",
        "actions_recovery",
        "fault_extra_latency",
        "fault_latency_jitter",
        "fault_duplicate",
        "fault_loss_random",
        "fault_loss_burst_long",
        "timing_classic",
    ] {
        let file = root()
            .join("scenarios/catalog")
            .join(format!("{name}.toml"));
        let dirs: Vec<PathBuf> = [false, true]
            .into_iter()
            .map(|after_reply| {
                let o = out(&format!("ahead-{name}-{after_reply}"));
                let _ = std::fs::remove_dir_all(&o);
                let mut c = hil_run(&file, &o);
                if after_reply {
                    c.env("AMB_PLANT_INTEGRATE_AFTER_REPLY", "1");
                } else {
                    c.env_remove("AMB_PLANT_INTEGRATE_AFTER_REPLY");
                }
                let r = c.output().unwrap();
                assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stdout));
                o
            })
            .collect();
        let (ahead, after) = (plant(&dirs[0]), plant(&dirs[1]));
        let n = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap();
        // Each run did what it was asked: integrated ahead (not once the watchdog latched
        // the bridges: fault_loss_burst_long's last 3120 periods), or never, the same periods
        // waiting for a reply in both.
        assert!(
            n(&ahead, "integrated_ahead") >= n(&ahead, "cycles") / 4,
            "{name}: {ahead}"
        );
        assert_eq!(n(&after, "integrated_ahead"), 0, "{name}");
        assert_eq!(
            n(&ahead, "integrated_ahead") + n(&ahead, "integrated_after_reply"),
            n(&after, "integrated_after_reply"),
            "{name}"
        );
        for v in [&ahead, &after] {
            assert_eq!(n(v, "arrivals_before_integrated"), 0, "{name}");
        }
        if name == "actions_recovery" {
            // The periods that could trip the watchdog waited for their reply.
            assert!(n(&ahead, "integrated_after_reply") > 0, "{name}");
        }
        assert_eq!(
            ahead["state_digest"], after["state_digest"],
            "{name}: final state"
        );
        assert_same_run(name, &dirs[0], &dirs[1]);
        for d in dirs {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

#[test]
fn a_user_error_is_one_line_without_a_backtrace() {
    // Developer machines often set RUST_BACKTRACE: a missing file is still no bug.
    let missing = out("no-such-scenario.toml");
    let o = Command::new(env!("CARGO_BIN_EXE_hil"))
        .args(["run", missing.to_str().unwrap()])
        .env("RUST_BACKTRACE", "1")
        .env("RUST_LIB_BACKTRACE", "1")
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.lines()
            .any(|l| l.starts_with("error: ") && l.contains("no-such-scenario.toml")),
        "{e}"
    );
    assert!(!e.to_lowercase().contains("backtrace"), "{e}");
}

#[test]
fn a_controller_that_dies_during_the_run_is_named_as_the_runs_failure() {
    // SIGKILL the controller once the run is under way (found by its report path in this
    // test's own output directory, so no other run is touched): the run must fail and say
    // why in metrics.json and in the JUnit "run completes" case, not end as "plant finished".
    let (dir, file) = scratch_scenario(
        "killed-controller",
        "description = \"hover long enough to be killed\"\nduration_s = 6.0\n\
         [[event]]\nat_s = 0.02\naction = \"levitate\"\n\
         [[check]]\nmetric = \"touchdowns\"\nequals = 0\n",
    );
    let run_dir = dir.join("run");
    let mut hil = hil_run(&file, &run_dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let report = run_dir.join("controller.json");
    let report = report.to_str().unwrap();
    // Wait until the run is under way: the controller process exists and the recorder has
    // logged the closed loop for a while (readiness, not a sleep that hopes).
    let log = run_dir.join("bus.log");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    let pid = loop {
        let pid = pids_with(&["controller", report]).first().copied();
        let logged = std::fs::metadata(&log).map_or(0, |m| m.len());
        if let (Some(p), true) = (pid, logged > 256 * 1024) {
            break p;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the run never got under way"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    // SAFETY: kill(2) on a pid read from /proc a moment ago, our grandchild.
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
    let status = hil.wait().unwrap();
    assert!(!status.success());
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("metrics.json")).unwrap())
            .unwrap();
    let end = m["end"].as_str().unwrap();
    assert!(
        end.contains("controller") && end.contains("SIGKILL"),
        "{end}"
    );
    assert_eq!(m["pass"], false);
    let junit = std::fs::read_to_string(run_dir.join("junit.xml")).unwrap();
    assert!(
        junit.contains("name=\"run completes\"><failure message=\"controller exited"),
        "{junit}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_plant_killed_by_the_timeline_ends_the_run_and_loses_no_other_record() {
    // The `kill` action on the plant: the run ends there, as scripted (the checks decide
    // the verdict); what the other processes wrote survives (the controller's report, the bus
    // log up to the kill, the Rerun recording).
    let (dir, file) = scratch_scenario(
        "killed-plant",
        "description = \"the plant killed while hovering\"\nduration_s = 2.0\n\
         [[event]]\nat_s = 0.02\naction = \"levitate\"\n\
         [[event]]\nat_s = 0.5\naction = \"kill\"\nprocess = \"plant\"\n\
         [[check]]\nmetric = \"touchdowns\"\nequals = 0\n",
    );
    let run_dir = dir.join("run");
    let o = hil_run(&file, &run_dir).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("metrics.json")).unwrap())
            .unwrap();
    let end = m["end"].as_str().unwrap();
    assert!(
        end.starts_with("plant killed by the timeline at 0.49"),
        "{end}"
    );
    // Killed at 0.5 s: the simulation stopped there (within the 5 ms the runner paces ahead).
    let sim = m["sim_time_s"].as_f64().unwrap();
    assert!((0.49..0.52).contains(&sim), "{sim}");
    let ctl: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("controller.json")).unwrap())
            .unwrap();
    // Hovering when it was stopped — or, when stopping it took longer than its sensor
    // watchdog (200 ms of wall time without a sensor frame, a loaded machine), in Fault
    // because of exactly that: both are what a controller whose plant vanished must do.
    let last = ctl["transitions"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .clone();
    assert!(
        ctl["state"] == "Hover" || last == serde_json::json!(["Fault", "SensorTimeout"]),
        "{ctl}"
    );
    let recs = read_log(
        std::io::BufReader::new(std::fs::File::open(run_dir.join("bus.log")).unwrap()),
        "bus.log",
    )
    .unwrap();
    assert_eq!(recs.len() as u64, m["frames"].as_u64().unwrap());
    let rrd = std::fs::read(run_dir.join("run.rrd")).unwrap();
    assert!(rrd.len() > 10_000);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn spawn_without_a_display_is_a_clear_error_before_anything_starts() {
    // `--spawn` streams to a live viewer; one that cannot open a window would leave the run
    // waiting forever (it hung, and before that the gRPC client panicked in the runtime).
    let dir = out("spawn-no-display");
    let o = Command::new(env!("CARGO_BIN_EXE_hil"))
        .current_dir(root())
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .args(["run", "scenarios/catalog/liftoff.toml", "--spawn", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("--spawn") && stderr.contains("DISPLAY"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    // Nothing ran: no bus log, no process report.
    assert!(!dir.join("bus.log").exists() && !dir.join("plant.json").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_second_run_on_a_taken_bus_or_into_a_taken_directory_is_refused_and_the_first_goes_on() {
    let (dir, file) = scratch_scenario(
        "taken",
        "description = \"hover long enough for a second run to try\"\nduration_s = 4.0\n\
         [[event]]\nat_s = 0.02\naction = \"levitate\"\n\
         [[check]]\nmetric = \"touchdowns\"\nequals = 0\n",
    );
    let bus = format!("local:taken-{}", std::process::id());
    let first_out = dir.join("first");
    let mut first = hil_run(&file, &first_out)
        .args(["--bus", &bus])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // The first run is under way: its plant is up.
    let report = first_out.join("plant.json");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while pids_with(&["plant-emulator", report.to_str().unwrap()]).is_empty() {
        assert!(
            std::time::Instant::now() < deadline,
            "the first run never started"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    // Another run on the same bus: refused, naming the bus, before it starts anything.
    let o = hil_run(&file, &dir.join("second"))
        .args(["--bus", &bus])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains(&bus) && err.contains("another run"), "{err}");
    assert!(!dir.join("second/plant.json").exists());
    // Another run into the same directory: refused by its lock.
    let o = hil_run(&file, &first_out).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("another run is writing into this directory"),
        "{err}"
    );
    // The first run went on undisturbed.
    assert!(first.wait().unwrap().success());
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(first_out.join("metrics.json")).unwrap())
            .unwrap();
    assert_eq!(m["pass"], true, "{m}");
    assert_eq!(m["end"], "plant finished");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_scenario_name_with_a_space_gives_a_bus_log_that_reads_back() {
    let dir = out("space");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("lift off.toml");
    std::fs::copy(root().join("scenarios/catalog/liftoff.toml"), &file).unwrap();
    let o = hil(
        &[
            "run",
            file.to_str().unwrap(),
            "--out",
            dir.join("run").to_str().unwrap(),
        ],
        &[],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs = read_log(
        std::io::BufReader::new(std::fs::File::open(dir.join("run/bus.log")).unwrap()),
        "bus.log",
    )
    .unwrap();
    assert!(recs.len() > 4000 && recs.iter().all(|r| r.iface == "lift-off"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn doctor_measures_each_rate_under_each_policy_and_names_bad_input() {
    let o = hil(&["doctor", "--seconds", "0.05"], &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    // 0.05 s of wake-ups at 250 µs and at 1 ms: 200 and 50 samples per policy measured.
    let samples = |rate: &str, policy: &str| -> Option<u64> {
        let line = text
            .lines()
            .find(|l| l.trim_start().starts_with(rate) && l.contains(policy))?;
        line.split_whitespace().nth(4)?.parse().ok()
    };
    assert_eq!(samples("fd (250 µs)", "normal"), Some(200), "{text}");
    assert_eq!(samples("classic (1000 µs)", "normal"), Some(50), "{text}");
    for part in [
        "SCHED_FIFO:",
        "locked memory: RLIMIT_MEMLOCK",
        "SocketCAN: raw sockets",
        "fd        4000 Hz: normal policy",
        "classic   1000 Hz: normal policy",
    ] {
        assert!(text.contains(part), "{part} missing:\n{text}");
    }
    let bad = hil(&["doctor", "--seconds", "0"], &[]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("seconds '0': not a number in [0.05, 600]"),
        "{err}"
    );
}
