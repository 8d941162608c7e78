//! `hil run --dut`: the device under test as a choice of the run. The built-in controller
//! started through a command template gives the same run as the default; controllers that
//! never answer, die, or misbehave each get a verdict that names them, leave no process and
//! no bus behind, and keep the plant's report.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{assert_same_run, pids_with, root};

fn out(name: &str) -> PathBuf {
    common::tmp("dut", name)
}

fn catalog(name: &str) -> PathBuf {
    root()
        .join("scenarios/catalog")
        .join(format!("{name}.toml"))
}

/// The built-in controller binary beside `hil`.
fn controller() -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_hil"))
        .parent()
        .unwrap()
        .join("controller")
}

/// `hil run FILE --out DIR --no-pin ARGS` from the repository root.
fn hil_run(file: &Path, dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hil"))
        .current_dir(root())
        .arg("run")
        .arg(file)
        .arg("--out")
        .arg(dir)
        .arg("--no-pin")
        .args(args)
        .env_remove("JOB_COMPLETION_INDEX")
        .env_remove("JOB_COMPLETIONS")
        .output()
        .unwrap()
}

fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn metrics(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap()
}

/// The built-in controller's command line for a lockstep FD run of a scenario without
/// controller files or settings, written out as docs/dut.md tells a user to (the runner's
/// own choice for the built-in: the lockstep sensor timeout, its spin, the modelled compute
/// time in TEL_CTL, its report in its directory).
fn builtin_template() -> String {
    format!(
        "{} --bus {{bus}} --profile {{profile}} --set bus.sensor_timeout_ms=60000 \
         --report {{out}}/controller.json --bus-spin-us 200 --telemetry-compute-time-us 20",
        controller().display()
    )
}

#[test]
fn the_builtin_controller_through_a_command_template_gives_the_default_run() {
    for name in ["liftoff", "fault_sensor_stuck", "fault_loss_burst"] {
        let file = catalog(name);
        let sc = scenarios::scenario::Scenario::from_file(&file).unwrap();
        assert!(
            sc.controller.is_none()
                && sc.controller_settings.is_empty()
                && sc.controller_spindle.is_none()
                && sc.compute_time_us.is_none(),
            "{name}: the template below gives no controller files or settings"
        );
        let a = out(&format!("same-{name}-builtin"));
        let b = out(&format!("same-{name}-template"));
        let ra = hil_run(&file, &a, &[]);
        assert!(ra.status.success(), "{name}: {}", text(&ra));
        let rb = hil_run(&file, &b, &["--dut", &builtin_template()]);
        assert!(rb.status.success(), "{name}: {}", text(&rb));
        assert_same_run(name, &a, &b);
        assert_eq!(metrics(&b)["dut"], builtin_template().as_str());
        // Its report is in its own directory, and the checks that read it were made.
        assert!(b.join("dut/controller.json").exists(), "{name}");
        let na = metrics(&b)["checks"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| !c["not_applicable"].is_null())
            .count();
        assert_eq!(
            na, 0,
            "{name}: a check not applicable to a controller that reports"
        );
    }
}

/// No process of the run is left, and the run's bus directory is gone.
fn assert_nothing_left(dir: &Path, marker: &str) {
    let m = metrics(dir);
    let bus = m["bus"].as_str().unwrap_or_default().to_string();
    assert!(
        pids_with(&[marker]).is_empty(),
        "a process with {marker} outlived the run"
    );
    if let Some(name) = bus.strip_prefix("local:") {
        let d = can_protocol::bus::local::base_dir().join(name);
        assert!(!d.exists(), "{} left behind", d.display());
    }
}

#[test]
fn a_controller_that_never_answers_is_named_and_the_run_exits_3() {
    let dir = out("never");
    // A program that never joins the bus: it sleeps (a marker in its argv finds it).
    let marker = format!("{}.5", std::process::id() % 1000 + 3000);
    let dut = format!("sleep {marker}");
    let r = hil_run(
        &catalog("liftoff"),
        &dir,
        &["--dut", &dut, "--dut-timeout", "1"],
    );
    let t = text(&r);
    assert_eq!(r.status.code(), Some(3), "{t}");
    assert!(
        t.contains(&format!("controller `{dut}` sent no HB_CTL within 1 s")),
        "{t}"
    );
    let m = metrics(&dir);
    assert_eq!(m["pass"], false);
    assert!(m["end"].as_str().unwrap().contains("sent no HB_CTL"), "{m}");
    let junit = std::fs::read_to_string(dir.join("junit.xml")).unwrap();
    assert!(
        junit.contains("<failure message=\"controller `sleep"),
        "{junit}"
    );
    assert_nothing_left(&dir, &marker);
}

#[test]
fn a_controller_that_dies_mid_run_is_named_and_the_plant_report_is_kept() {
    let dir = out("dies");
    // The built-in controller killed by timeout(1) 0.5 s after its start, in a real-time
    // lift-off (1 s of simulated time takes 1 s of wall time after the start): it dies
    // mid-run.
    let dut = format!("timeout -s KILL 0.5 {}", builtin_template());
    let r = hil_run(
        &catalog("liftoff"),
        &dir,
        &["--dut", &dut, "--clock", "realtime"],
    );
    let t = text(&r);
    assert_eq!(r.status.code(), Some(1), "{t}");
    let m = metrics(&dir);
    let end = m["end"].as_str().unwrap();
    assert!(
        end.starts_with("controller `timeout -s KILL 0.5") && end.contains("exited with"),
        "{end}"
    );
    assert!(
        m["sim_time_s"].as_f64().unwrap() < 0.9,
        "the controller died before the end: {m}"
    );
    // The plant's report is there and says how far it ran.
    let plant: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("plant.json")).unwrap()).unwrap();
    assert!(plant["cycles"].as_u64().unwrap() > 0, "{plant}");
    assert_nothing_left(&dir, "timeout -s KILL 0.5");
}

#[test]
fn a_bad_dut_is_refused_before_anything_starts() {
    let dir = out("bad");
    for (dut, want) in [
        ("python3 c.py --port {port}", "unknown placeholder {port}"),
        ("python3 'c.py", "unterminated single quote"),
        ("", "empty command"),
    ] {
        let r = hil_run(&catalog("liftoff"), &dir, &["--dut", dut]);
        let t = text(&r);
        assert_eq!(r.status.code(), Some(2), "{dut}: {t}");
        assert!(t.contains(want), "{dut}: {t}");
    }
    assert!(!dir.join("metrics.json").exists());
}

#[test]
fn an_external_controller_skips_the_scenarios_that_kill_it() {
    let dir = out("external-kill");
    let bus = format!("local:dut-external-{}", std::process::id());
    let r = hil_run(
        &catalog("killed_controller"),
        &dir,
        &["--dut", "external", "--bus", &bus],
    );
    let t = text(&r);
    assert!(r.status.success(), "{t}");
    assert!(t.contains("SKIPPED"), "{t}");
    let junit = std::fs::read_to_string(dir.join("junit.xml")).unwrap();
    assert!(
        junit.contains("<skipped message=\"skipped: its timeline kills the controller"),
        "{junit}"
    );
}

/// Whether the Python controller can run here (python-can, cantools and the bench's `amb`
/// interface installed: `pip install ./python`). Without them its tests are skipped, loudly;
/// with `AMB_REQUIRE_TOOLS` set (CI installs them) a missing one fails instead.
fn python_ready(test: &str) -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import can, cantools, amb_hil_can"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        common::skip(
            test,
            "python3 with python-can, cantools and amb_hil_can not found \
             (pip install 'cantools==45.1.0' ./python)",
        );
    }
    ok
}

/// The Python controller's command line, with `extra` arguments.
fn python_dut(extra: &str) -> String {
    format!(
        "python3 {} --bus {{bus}} --profile {{profile}} --clock {{clock}} --out {{out}} {extra}",
        root()
            .join("examples/python-controller/controller.py")
            .display()
    )
}

#[test]
fn the_python_controller_lifts_off_and_two_lockstep_runs_log_the_same() {
    if !python_ready("the_python_controller_lifts_off_and_two_lockstep_runs_log_the_same") {
        return;
    }
    // TEL_CTL's compute time is the one wall-clock figure a controller puts on the bus: the
    // controller reports a fixed one (as the built-in does in lockstep).
    let dut = python_dut("--telemetry-compute-time-us 20");
    let dirs: Vec<PathBuf> = (0..2).map(|k| out(&format!("python-{k}"))).collect();
    for d in &dirs {
        let r = hil_run(&catalog("liftoff"), d, &["--dut", &dut]);
        assert!(r.status.success(), "{}", text(&r));
        assert!(text(&r).contains("=> PASS"), "{}", text(&r));
    }
    assert_same_run("liftoff (python)", &dirs[0], &dirs[1]);
    // Its own report, read for the checks that need one.
    let rep: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dirs[0].join("dut/controller.json")).unwrap())
            .unwrap();
    assert!(rep["bad_crc"].is_number(), "{rep}");
}

#[test]
fn misbehaving_python_controllers_each_get_a_verdict_that_names_what_they_did() {
    if !python_ready("misbehaving_python_controllers_each_get_a_verdict_that_names_what_they_did") {
        return;
    }
    for (mode, want) in [
        (
            "--misbehave every-other",
            "periods not answered within the plant's lockstep wait",
        ),
        (
            "--misbehave wrong-counter",
            "duty frames rejected: their counter echoes none of the plant's",
        ),
        ("--die-after-sets 1000", "exited with exit status: 1"),
    ] {
        let dir = out(&format!("misbehave-{}", mode.replace([' ', '-'], "")));
        let dut = python_dut(mode);
        let r = hil_run(&catalog("liftoff"), &dir, &["--dut", &dut]);
        let t = text(&r);
        assert_eq!(r.status.code(), Some(1), "{mode}: {t}");
        assert!(t.contains(want), "{mode}: {t}");
        assert!(t.contains("=> FAIL"), "{mode}: {t}");
        let m = metrics(&dir);
        match mode {
            // The plant's own counts say it, and bound the run: 25 waits of 200 ms.
            "--misbehave every-other" => {
                assert!(m["metrics"]["lockstep_timeouts"].as_f64().unwrap() >= 25.0);
                assert!(m["metrics"]["lockstep_gave_up_s"].as_f64().unwrap() < 0.1);
            }
            "--misbehave wrong-counter" => {
                assert!(m["metrics"]["rejected_wrong_echo"].as_f64().unwrap() > 100.0);
            }
            _ => assert!(
                m["end"]
                    .as_str()
                    .unwrap()
                    .starts_with("controller `python3"),
                "{m}"
            ),
        }
        assert!(dir.join("plant.json").exists(), "{mode}: plant.json kept");
        assert_nothing_left(&dir, dir.to_str().unwrap());
    }
}

#[test]
fn a_controller_with_its_own_frame_layout_lifts_off_with_no_gateway() {
    // The built-in controller configured for drive B (its DBC, Motorola, µm, mA, %) against
    // the plant speaking drive B's layout (plant-emulator/examples/drive-b): two processes on
    // the bus, nothing translating between them.
    let dir = out("drive-b");
    let file = root().join("plant-emulator/examples/drive-b/liftoff.toml");
    let r = hil_run(&file, &dir, &[]);
    assert!(r.status.success(), "{}", text(&r));
    let log = std::fs::read_to_string(dir.join("bus.log")).unwrap();
    let has = |id: &str| log.lines().any(|l| l.contains(&format!(" {id}#")));
    // Drive B's sensor and PWM frames are on the bus, the bench's own control frames are not.
    for id in ["210", "211", "212", "213", "220", "221"] {
        assert!(has(id), "no {id} in bus.log");
    }
    for id in ["100", "103", "0A0", "120", "0B0"] {
        assert!(!has(id), "{id} in bus.log");
    }
    let ps: Vec<i32> = pids_with(&[dir.to_str().unwrap()]);
    assert!(ps.is_empty(), "processes left: {ps:?}");
}

#[test]
fn a_run_whose_controller_never_came_judges_nothing_left_by_an_earlier_run() {
    // The built-in's run leaves plant.json and metrics.json; a second run into the same
    // directory whose controller never comes must not read them: every check fails
    // unevaluated.
    let dir = out("stale");
    let r = hil_run(&catalog("liftoff"), &dir, &[]);
    assert!(r.status.success(), "{}", text(&r));
    let r = hil_run(
        &catalog("liftoff"),
        &dir,
        &["--dut", "sleep 30.25", "--dut-timeout", "1"],
    );
    assert_eq!(r.status.code(), Some(3), "{}", text(&r));
    assert!(!dir.join("plant.json").exists(), "the earlier plant.json");
    let m = metrics(&dir);
    for c in m["checks"].as_array().unwrap() {
        assert_eq!(c["pass"], false, "{c}");
        assert!(c["value"].is_null(), "{c}");
    }
    assert_nothing_left(&dir, "sleep 30.25");
}

#[test]
fn the_builtin_controller_started_by_hand_is_an_external_dut() {
    // Started first, as an ECU is: it says nothing until a plant asks for it (HB_PLANT
    // WaitingForController). (It serves one run: left hovering, it faults on the next run's
    // plant, whose rotor lies on the backup bearings, as docs/dut.md §6 says.)
    let bus = format!("local:dut-ecu-{}", std::process::id());
    let ecu = Command::new(controller())
        .args(["--bus", &bus, "--profile", "fd"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    /// The controller is stopped however the test ends.
    struct Ecu(std::process::Child);
    impl Drop for Ecu {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut ecu = Ecu(ecu);
    let dir = out("ecu");
    let r = hil_run(
        &catalog("liftoff"),
        &dir,
        &["--dut", "external", "--bus", &bus],
    );
    assert!(r.status.success(), "{}", text(&r));
    assert_eq!(metrics(&dir)["dut"], "external");
    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(ecu.0.id() as libc::pid_t, libc::SIGTERM);
    }
    assert!(ecu.0.wait().unwrap().success());
}

#[test]
fn a_dut_program_that_does_not_exist_is_refused_before_anything_starts() {
    let dir = out("noprog");
    for (dut, want) in [
        ("/nonexistent/ctl --bus {bus}", "not an executable file"),
        ("no-such-controller-here {bus}", "not on PATH"),
        ("{bus} x", "holds a placeholder"),
    ] {
        let r = hil_run(&catalog("liftoff"), &dir, &["--dut", dut]);
        let t = text(&r);
        assert_eq!(r.status.code(), Some(1), "{dut}: {t}");
        assert!(t.contains(want), "{dut}: {t}");
    }
    assert!(!dir.exists(), "a run started");
}
