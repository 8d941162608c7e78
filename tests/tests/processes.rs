//! The plant-emulator and controller processes on one `local:` bus, a host in the test.

use amb_tests::bin;
use can_protocol::bench::{decode_named, encode_named};
use can_protocol::{Bus, BusItem, BusOptions, BusSpec, Catalog};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn controller_levitates_the_emulated_spindle_in_lockstep() {
    let bus: BusSpec = format!("local:e2e-{}", std::process::id()).parse().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut host = rt.block_on(Bus::open(&bus, BusOptions::default())).unwrap();
    let scratch = tempfile::Builder::new()
        .prefix("amb-e2e-")
        .tempdir()
        .unwrap();
    let ctl_report = scratch.path().join("ctl.json");
    let plant_report = scratch.path().join("plant.json");
    let mut ctl = Command::new(bin("controller"))
        .args([
            "--bus",
            &bus.to_string(),
            "--report",
            ctl_report.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let plant = Command::new(bin("plant-emulator"))
        .args([
            "--bus",
            &bus.to_string(),
            "--clock",
            "lockstep",
            "--duration",
            "1.0",
            "--report",
            plant_report.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let cat = Catalog::amb();
    let mut states = Vec::new();
    let mut sent = false;
    let mut last_y = None;
    let deadline = Instant::now() + Duration::from_secs(60);
    rt.block_on(async {
        while Instant::now() < deadline {
            let Ok(Ok(BusItem::Frame(r))) =
                tokio::time::timeout(Duration::from_secs(5), host.recv()).await
            else {
                break;
            };
            let Some(Ok((m, v))) = decode_named(cat, &r.frame) else {
                continue;
            };
            match m.name.as_str() {
                "TEL_PLANT" => {
                    let t = v[m.signal_index("SimTime").unwrap()];
                    last_y = Some((t, v[m.signal_index("TrueY").unwrap()]));
                    if !sent && t > 0.05 {
                        let f = encode_named(cat, "HOST_MODE", &[("Command", 1.0)], 0).unwrap();
                        host.send(&f).await.unwrap();
                        sent = true;
                    }
                }
                "HB_CTL" => {
                    let s = v[m.signal_index("State").unwrap()] as u8;
                    if states.last() != Some(&s) {
                        states.push(s);
                    }
                }
                "HB_PLANT" if v[m.signal_index("State").unwrap()] == 4.0 => break,
                _ => {}
            }
        }
    });
    let out = plant.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "plant: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Stop the controller as an operator would.
    unsafe_kill(ctl.id());
    let status = ctl.wait().unwrap();
    assert!(status.success(), "controller exit {status:?}");
    let (t, y) = last_y.expect("telemetry");
    assert!(t > 0.99, "{t}");
    // Idle(1) → LiftOff(2) → Hover(3), and the rotor at the centre within a few µm.
    assert!(states.windows(2).any(|w| w == [2, 3]), "{states:?}");
    assert!(y.abs() < 5e-6, "y = {y}");
    let p: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&plant_report).unwrap()).unwrap();
    assert_eq!(p["touchdowns"], 0);
    assert_eq!(p["watchdog_trips"], 0);
    assert_eq!(p["missed_commands"], 0);
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&ctl_report).unwrap()).unwrap();
    assert_eq!(c["cycles"], 4000);
    // Sensor set in → duty set out, from the frame's bus stamp: ordered quantiles, and on the
    // same clock as the controller's (a stamp of another clock would give years).
    let f = |k: &str| c[k].as_f64().unwrap_or_else(|| panic!("{k}: {c}"));
    let (p50, p99, max) = (f("latency_p50_s"), f("latency_p99_s"), f("latency_max_s"));
    assert!(
        0.0 < p50 && p50 <= p99 && p99 <= max && max < 10.0,
        "{p50} {p99} {max}"
    );
    assert!(c["latency_over_period"].is_u64(), "{c}");
}

fn unsafe_kill(pid: u32) {
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(pid.to_string())
        .status();
}
