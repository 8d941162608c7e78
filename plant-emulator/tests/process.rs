//! The plant process on a `local:` bus against an in-test stand-in controller: lockstep
//! determinism, the drive watchdog, bad frames, host commands, real time.

use can_protocol::bench::{decode_named, encode_named, Part};
use can_protocol::candump::read_log;
use can_protocol::{
    Bus, BusItem, BusOptions, BusSpec, CanFrame, CanId, Catalog, DutySet, Profile, ProfileCodec,
    SensorSet,
};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// A scratch file `<tmp>/amb-plant-test-<pid>-<name>`, removed when it goes out of scope (the
/// test passed or not).
fn tmp(name: &str) -> tempfile::TempPath {
    tempfile::TempPath::try_from_path(
        std::env::temp_dir().join(format!("amb-plant-test-{}-{name}", std::process::id())),
    )
    .unwrap()
}

fn unique_bus(tag: &str) -> BusSpec {
    format!("local:plant-{tag}-{}", std::process::id())
        .parse()
        .unwrap()
}

/// What the stand-in does after `answer_for` sensor sets.
#[derive(Clone, Copy, PartialEq)]
enum After {
    Silence,
    Continue,
}

async fn send_junk(b: &mut Bus, codec: &ProfileCodec, profile: Profile) {
    let cat = Catalog::amb();
    // A duty frame of the wrong length, one with a bad CRC, an unknown id, a host fault
    // command with an unknown class: all must be rejected without harm.
    let duty_id = if profile == Profile::Fd { 0xB0 } else { 0xA0 };
    let short = CanFrame::classic(CanId::standard(duty_id).unwrap(), &[1, 2, 3]).unwrap();
    b.send(&short).await.unwrap();
    let mut d = Vec::new();
    codec
        .encode_duties(&DutySet::default(), 200, &mut d)
        .unwrap();
    let mut bad = d[0];
    bad.data_mut()[3] ^= 0x10;
    b.send(&bad).await.unwrap();
    b.send(&CanFrame::classic(CanId::standard(0x7AB).unwrap(), &[0; 8]).unwrap())
        .await
        .unwrap();
    let f = encode_named(cat, "HOST_FAULT", &[("FaultClass", 99.0)], 0).unwrap();
    b.send(&f).await.unwrap();
}

/// A stand-in controller: heartbeat, then one duty set per complete sensor set (constant
/// duties on the top magnets), until `answer_for` sets; optional junk frames first.
async fn stand_in(
    bus: BusSpec,
    profile: Profile,
    answer_for: u64,
    after: After,
    junk: bool,
) -> u64 {
    let mut b = Bus::open(&bus, BusOptions::default()).await.unwrap();
    let cat = Catalog::amb();
    let codec = ProfileCodec::new(cat, profile).unwrap();
    let hb = encode_named(cat, "HB_CTL", &[("State", 1.0)], 0).unwrap();
    b.send(&hb).await.unwrap();
    let mut sensors = SensorSet::default();
    let mut scratch = DutySet::default();
    let mut have = vec![false; codec.sensor_frames()];
    let mut answered = 0u64;
    let mut counter = 0u8;
    loop {
        let item = match tokio::time::timeout(Duration::from_secs(3), b.recv()).await {
            Ok(Ok(i)) => i,
            _ => return answered,
        };
        let BusItem::Frame(r) = item else { continue };
        if let Some(Ok((m, v))) = decode_named(cat, &r.frame) {
            if m.name == "HB_PLANT" {
                let state = v[m.signal_index("State").unwrap()];
                if state == 4.0 {
                    return answered; // plant stopping
                }
                // Answer the plant's heartbeat with ours, so it knows we are here.
                b.send(&hb).await.unwrap();
            }
        }
        if let Ok(Part::Sensors { k, .. }) = codec.decode(&r.frame, &mut sensors, &mut scratch) {
            have[k] = true;
            if have.iter().all(|&h| h) {
                have.fill(false);
                if junk && answered == 0 {
                    send_junk(&mut b, &codec, profile).await;
                }
                if answered >= answer_for && after == After::Silence {
                    continue;
                }
                let mut d = DutySet::default();
                d.duties[0] = 0.02 + 1e-3 * (sensors.positions[0] * 1e4).tanh();
                d.duties[3] = 0.02;
                let mut frames = Vec::new();
                codec.encode_duties(&d, counter, &mut frames).unwrap();
                counter = counter.wrapping_add(1);
                for f in &frames {
                    b.send(f).await.unwrap();
                }
                answered += 1;
            }
        }
    }
}

fn plant(bus: &BusSpec, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_plant-emulator"));
    c.arg("--bus").arg(bus.to_string()).args(args);
    c.stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

fn run_with_stand_in_on(
    bus: BusSpec,
    args: &[&str],
    profile: Profile,
    answer_for: u64,
    after: After,
    junk: bool,
) -> (std::process::Output, u64) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let ctl = rt.spawn(stand_in(bus.clone(), profile, answer_for, after, junk));
    std::thread::sleep(Duration::from_millis(100));
    let out = plant(&bus, args).output().unwrap();
    let answered = rt.block_on(ctl).unwrap();
    (out, answered)
}

fn run_with_stand_in(
    tag: &str,
    args: &[&str],
    profile: Profile,
    answer_for: u64,
    after: After,
    junk: bool,
) -> (std::process::Output, u64) {
    // The stand-in joins first so the plant sees its heartbeat.
    run_with_stand_in_on(unique_bus(tag), args, profile, answer_for, after, junk)
}

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn lockstep_runs_are_identical_for_a_seed() {
    let mut logs = Vec::new();
    for (n, seed) in ["7", "7", "8"].iter().enumerate() {
        let log = tmp(&format!("det-{n}.log"));
        let args = [
            "--clock",
            "lockstep",
            "--profile",
            "fd",
            "--duration",
            "0.1",
            "--seed",
            seed,
            "--fault",
            "loss_random:to_plant:0.02@0.02+0.05",
            "--fault",
            "sensor_noisy:front_y:1e-6@0.0",
            "--wait-controller",
            "5",
            "--candump",
            log.to_str().unwrap(),
        ];
        // Same bus name every time: it is written in the log.
        let (out, _) = run_with_stand_in_on(
            unique_bus("det"),
            &args,
            Profile::Fd,
            u64::MAX,
            After::Continue,
            false,
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        logs.push(std::fs::read(&log).unwrap());
    }
    assert!(!logs[0].is_empty());
    let first_difference = |a: &[u8], b: &[u8]| {
        let (a, b) = (String::from_utf8_lossy(a), String::from_utf8_lossy(b));
        a.lines().zip(b.lines()).position(|(x, y)| x != y).map(|n| {
            format!(
                "line {}: {} vs {}",
                n + 1,
                a.lines().nth(n).unwrap(),
                b.lines().nth(n).unwrap()
            )
        })
    };
    assert!(
        logs[0] == logs[1],
        "same seed, same candump log; {:?}",
        first_difference(&logs[0], &logs[1])
    );
    assert!(logs[0] != logs[2], "another seed, another run");
    // The log is a valid candump file with 400 sensor frames (0.1 s at 4 kHz).
    let recs = read_log(std::io::Cursor::new(&logs[0]), "det-0.log").unwrap();
    let n_sens = recs
        .iter()
        .filter(|r| matches!(&r.frame, can_protocol::frame::KernelFrame::Data(f) if f.id().raw() == 0x120))
        .count();
    assert_eq!(n_sens, 400);
}

#[test]
fn drive_watchdog_switches_the_bridges_off() {
    let log = tmp("wd.log");
    let rep = tmp("wd.json");
    let args = [
        "--clock",
        "lockstep",
        "--profile",
        "classic",
        "--duration",
        "0.2",
        "--watchdog-periods",
        "4",
        "--lockstep-timeout-ms",
        "20",
        "--wait-controller",
        "5",
        "--candump",
        log.to_str().unwrap(),
        "--report",
        rep.to_str().unwrap(),
    ];
    let (out, answered) =
        run_with_stand_in("wd", &args, Profile::Classic, 50, After::Silence, false);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(answered, 50);
    let r = report(&rep);
    assert_eq!(r["watchdog_trips"], 1);
    // DRV_STATUS: bridges on with no fault until the controller fell silent after period
    // 50; bridges off with DriveFault = Watchdog (1) from period 54 (4 missing sets) on.
    let cat = Catalog::amb();
    let recs = read_log(
        std::io::BufReader::new(std::fs::File::open(&log).unwrap()),
        "wd.log",
    )
    .unwrap();
    let mut first_off = None;
    for rec in &recs {
        let can_protocol::frame::KernelFrame::Data(f) = &rec.frame else {
            continue;
        };
        if let Some(Ok((m, v))) = decode_named(cat, f) {
            if m.name == "DRV_STATUS" {
                let t = rec.timestamp_us as f64 * 1e-6;
                let on = v[m.signal_index("BridgeEnable").unwrap()];
                let fault = v[m.signal_index("DriveFault").unwrap()];
                if fault == 1.0 && first_off.is_none() {
                    assert_eq!(on, 0.0);
                    first_off = Some(t);
                }
                if first_off.is_none() {
                    assert_eq!((on, fault), (255.0, 0.0), "at {t}");
                }
            }
        }
    }
    let t_off = first_off.expect("a watchdog status frame");
    assert!((t_off - 0.054).abs() < 0.5e-3, "bridges off at {t_off} s");
}

#[test]
fn bad_frames_are_counted_not_fatal() {
    let rep = tmp("junk.json");
    let args = [
        "--clock",
        "lockstep",
        "--profile",
        "fd",
        "--duration",
        "0.05",
        "--wait-controller",
        "5",
        "--report",
        rep.to_str().unwrap(),
    ];
    let (out, _) = run_with_stand_in("junk", &args, Profile::Fd, u64::MAX, After::Continue, true);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = report(&rep);
    assert_eq!(r["rejected"]["malformed"], 1);
    assert_eq!(r["rejected"]["bad_crc"], 1);
    assert_eq!(r["rejected"]["bad_command"], 1);
    assert_eq!(r["duty_sets"], 200);
    assert_eq!(r["watchdog_trips"], 0);
}

#[test]
fn bad_command_line_and_files_are_clear_errors() {
    let bus = unique_bus("cli");
    let out = plant(&bus, &["--fault", "sensor_stuck:coil9@1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("coil9") || e.contains("target"), "{e}");
    let bad = tmp("bad-plant.toml");
    std::fs::write(
        &bad,
        "duration_s = 1.0\n[[fault]]\nclass = \"coil_open\"\ntarget = \"coil12\"\nat_s = 0.1\n",
    )
    .unwrap();
    let out = plant(&bus, &["--config", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("bad-plant.toml") && e.contains("fault[0]"),
        "{e}"
    );
    std::fs::write(&bad, "duration = 1.0\n").unwrap();
    let out = plant(&bus, &["--config", bad.to_str().unwrap()])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && e.contains("line 1"), "{e}");
}

#[test]
fn realtime_clock_runs_and_reports_timing() {
    let rep = tmp("rt.json");
    let args = [
        "--clock",
        "realtime",
        "--profile",
        "classic",
        "--duration",
        "0.2",
        "--wait-controller",
        "5",
        "--report",
        rep.to_str().unwrap(),
    ];
    let (out, answered) = run_with_stand_in(
        "rt",
        &args,
        Profile::Classic,
        u64::MAX,
        After::Continue,
        false,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = report(&rep);
    assert_eq!(r["cycles"], 200);
    assert!(answered >= 150, "{answered}");
    // Every period after the first starts when the previous one has ended and its physics
    // has been integrated, which takes time, so each start is strictly late: the 99th
    // percentile is > 0. It is one of the same 200 samples whose largest is the maximum.
    let (p99, max) = (
        r["jitter_p99_s"].as_f64().unwrap(),
        r["jitter_max_s"].as_f64().unwrap(),
    );
    assert!(p99 > 0.0 && p99 <= max, "jitter p99 {p99} s, max {max} s");
    assert!(
        r["wall_time_s"].as_f64().unwrap() >= 0.2 * 0.99,
        "real time cannot run faster than the clock"
    );
}
