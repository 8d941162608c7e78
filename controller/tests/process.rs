//! The controller process on a `local:` bus against a scripted stand-in plant: bad frames
//! are counted and never fatal; one duty set per valid sensor set; the sensor watchdog.

use can_protocol::bench::{decode_named, encode_named};
use can_protocol::{
    Bus, BusItem, BusOptions, BusSpec, CanFrame, CanId, Catalog, Profile, ProfileCodec, SensorSet,
};
use std::process::{Command, Stdio};
use std::time::Duration;

async fn next_named(b: &mut Bus, name: &str, wait: Duration) -> Option<Vec<f64>> {
    let cat = Catalog::amb();
    let end = tokio::time::Instant::now() + wait;
    loop {
        let left = end.saturating_duration_since(tokio::time::Instant::now());
        let Ok(Ok(BusItem::Frame(r))) = tokio::time::timeout(left, b.recv()).await else {
            return None;
        };
        if let Some(Ok((m, v))) = decode_named(cat, &r.frame) {
            if m.name == name {
                return Some(v);
            }
        }
    }
}

/// The controller's report file, removed when the test ends (passed or not).
struct Report(tempfile::TempPath);

impl Report {
    /// The report the controller wrote at its end.
    fn read(&self) -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(&self.0).unwrap()).unwrap()
    }
}

/// The controller process on a fresh `local:` bus named after `name`, with a report file;
/// the runtime and this test's own node on the bus.
fn start(name: &str) -> (tokio::runtime::Runtime, Bus, std::process::Child, Report) {
    let pid = std::process::id();
    let bus: BusSpec = format!("local:{name}-{pid}").parse().unwrap();
    let report = Report(
        tempfile::TempPath::try_from_path(
            std::env::temp_dir().join(format!("amb-{name}-{pid}.json")),
        )
        .unwrap(),
    );
    let rt = tokio::runtime::Runtime::new().unwrap();
    let b = rt.block_on(Bus::open(&bus, BusOptions::default())).unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_controller"))
        .args([
            "--bus",
            &bus.to_string(),
            "--report",
            report.0.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    (rt, b, child, report)
}

#[test]
fn bad_frames_are_counted_and_the_watchdog_fires() {
    let (rt, mut b, mut child, report) = start("ctl");
    let cat = Catalog::amb();
    let codec = ProfileCodec::new(cat, Profile::Fd).unwrap();
    let mut duty_sets = 0;
    let mut states = Vec::new();
    rt.block_on(async {
        // The controller announces itself.
        let hb = next_named(&mut b, "HB_CTL", Duration::from_secs(10))
            .await
            .expect("HB_CTL at start");
        assert_eq!(hb[2], 1.0, "Idle");
        let send_set = |counter: u8| {
            let mut f = Vec::new();
            let mut s = SensorSet::hovering();
            s.positions = [0.0, 0.0, 0.0, 0.0, 0.0];
            s.positions[0] = -0.25e-3;
            s.positions[2] = -0.25e-3;
            codec.encode_sensors(&s, counter, &mut f).unwrap();
            f
        };
        // Junk: short FD_SENS, bad CRC FD_SENS, unknown id, remote frame, host commands
        // with an unknown command and an impossible trajectory (N = 51 with 2 edges).
        let id = CanId::standard(0x120).unwrap();
        b.send(&CanFrame::fd(id, &[0u8; 12], true).unwrap())
            .await
            .unwrap();
        let mut bad = send_set(0)[0];
        bad.data_mut()[5] ^= 4;
        b.send(&bad).await.unwrap();
        b.send(&CanFrame::classic(CanId::standard(0x6AA).unwrap(), &[1, 2]).unwrap())
            .await
            .unwrap();
        b.send(&CanFrame::remote(id, 8).unwrap()).await.unwrap();
        b.send(
            &encode_named(cat, "HOST_MODE", &[("Command", 6.0)], 0)
                .map(|mut f| {
                    f.data_mut()[2] = 99;
                    can_protocol::e2e::protect(cat.message("HOST_MODE").unwrap(), &mut f, 0);
                    f
                })
                .unwrap(),
        )
        .await
        .unwrap();
        b.send(
            &encode_named(
                cat,
                "HOST_TRAJ",
                &[("ToolRadius", 0.0625), ("Positions", 51.0), ("Edges", 2.0)],
                0,
            )
            .unwrap(),
        )
        .await
        .unwrap();
        // Valid sets: each answered by one duty set.
        for k in 1..=50u8 {
            for f in send_set(k) {
                b.send(&f).await.unwrap();
            }
            if next_named(&mut b, "FD_DUTY", Duration::from_secs(5))
                .await
                .is_some()
            {
                duty_sets += 1;
            }
        }
        // A repeated set (same counter) is stale: no answer.
        for f in send_set(50) {
            b.send(&f).await.unwrap();
        }
        assert!(next_named(&mut b, "FD_DUTY", Duration::from_millis(100))
            .await
            .is_none());
        // Levitate, a few sets, then silence: the sensor watchdog puts it in Fault with
        // cause SensorTimeout (4).
        b.send(&encode_named(cat, "HOST_MODE", &[("Command", 1.0)], 1).unwrap())
            .await
            .unwrap();
        for k in 51..=60u8 {
            for f in send_set(k) {
                b.send(&f).await.unwrap();
            }
            let _ = next_named(&mut b, "FD_DUTY", Duration::from_secs(5)).await;
        }
        loop {
            let Some(v) = next_named(&mut b, "HB_CTL", Duration::from_secs(3)).await else {
                break;
            };
            states.push((v[2], v[3]));
            if v[2] == 6.0 {
                break;
            }
        }
    });
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status();
    let status = child.wait().unwrap();
    assert!(status.success());
    assert_eq!(duty_sets, 50);
    assert!(states.contains(&(6.0, 4.0)), "{states:?}");
    let r = report.read();
    // The short FD_SENS and the remote frame with its id.
    assert_eq!(r["malformed"], 2, "{r}");
    assert!(r["bad_crc"].as_u64().unwrap() >= 1, "{r}");
    assert_eq!(r["bad_commands"], 2, "{r}");
    assert_eq!(r["repeated"], 1, "{r}");
    assert_eq!(r["sensor_timeouts"], 1, "{r}");
}

/// Unusable sensor sets are counted per control period, not per frame (README, "Unusable
/// sensor sets"): twelve corrupted copies of a set beside every genuine set cost no period,
/// while nine sets missing in a row (counter 70 → 80) are the ninth unusable period in a row
/// (> max_bad_sets = 8) and fault the levitating controller with cause E2eError (5).
#[test]
fn a_burst_of_bad_frames_beside_every_genuine_set_is_no_lost_period() {
    let (rt, mut b, mut child, report) = start("ctl-burst");
    let cat = Catalog::amb();
    let codec = ProfileCodec::new(cat, Profile::Fd).unwrap();
    let set = |counter: u8| {
        let mut f = Vec::new();
        let mut s = SensorSet::hovering();
        s.positions = [0.0; 5];
        codec.encode_sensors(&s, counter, &mut f).unwrap();
        f
    };
    let mut states = Vec::new();
    let mut after_gap = Vec::new();
    let state_at = cat
        .message("TEL_CTL")
        .unwrap()
        .signal_index("CtlState")
        .unwrap();
    rt.block_on(async {
        next_named(&mut b, "HB_CTL", Duration::from_secs(10))
            .await
            .expect("HB_CTL at start");
        b.send(&encode_named(cat, "HOST_MODE", &[("Command", 1.0)], 0).unwrap())
            .await
            .unwrap();
        for k in 0..=70u8 {
            if k >= 30 {
                // Twelve copies of this period's set with a bad CRC, then the set itself.
                for _ in 0..12 {
                    let mut bad = set(k)[0];
                    bad.data_mut()[5] ^= 4;
                    b.send(&bad).await.unwrap();
                }
            }
            for f in set(k) {
                b.send(&f).await.unwrap();
            }
            // Every genuine set is answered; its telemetry says the state.
            let tel = next_named(&mut b, "TEL_CTL", Duration::from_secs(5))
                .await
                .expect("TEL_CTL for every genuine set");
            states.push(tel[state_at]);
        }
        // Sets 71..=79 never arrive; 80 does: nine periods without a set.
        for f in set(80) {
            b.send(&f).await.unwrap();
        }
        while let Some(v) = next_named(&mut b, "HB_CTL", Duration::from_millis(100)).await {
            after_gap.push((v[2], v[3]));
            if v[2] == 6.0 {
                break;
            }
        }
    });
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status();
    assert!(child.wait().unwrap().success());
    assert_eq!(states.len(), 71);
    assert!(
        states[1..].iter().all(|&s| s == 2.0 || s == 3.0),
        "lifting off or hovering, never Fault, through the bursts: {states:?}"
    );
    assert!(
        after_gap.contains(&(6.0, 5.0)),
        "E2E fault after the gap: {after_gap:?}"
    );
    let r = report.read();
    assert_eq!(r["bad_crc"], 41 * 12, "{r}");
    // The nine periods of the gap, and nothing for the bursts.
    assert_eq!(r["bad_sets"], 9, "{r}");
}
