//! The controller runs drives with another frame layout from configuration alone
//! (controller/examples/drive-b: Motorola, µm, mA, %, no E2E): a gateway in this test
//! translates between the emulator's amb.dbc frames and drive-b's, and the controller,
//! configured with drive-b.toml, levitates the emulated spindle through it.

use amb_tests::bin;
use can_protocol::bench::{decode_named, encode_named, Part};
use can_protocol::{
    Bus, BusItem, BusOptions, BusSpec, Catalog, DutySet, Profile, ProfileCodec, SensorSet,
};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn controller_drives_a_foreign_layout_from_its_toml() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let dir = root.join("controller/examples/drive-b");
    let drive = Catalog::from_file(&dir.join("drive-b.dbc")).unwrap();
    let amb = Catalog::amb();
    let pid = std::process::id();
    let bus_a: BusSpec = format!("local:fd-a-{pid}").parse().unwrap();
    let bus_b: BusSpec = format!("local:fd-b-{pid}").parse().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (mut a, mut b) = rt.block_on(async {
        (
            Bus::open(&bus_a, BusOptions::default()).await.unwrap(),
            Bus::open(&bus_b, BusOptions::default()).await.unwrap(),
        )
    });
    let report = tempfile::TempPath::try_from_path(
        std::env::temp_dir().join(format!("amb-fd-plant-{pid}.json")),
    )
    .unwrap();
    let mut ctl = Command::new(bin("controller"))
        .args([
            "--config",
            dir.join("drive-b.toml").to_str().unwrap(),
            "--bus",
            &bus_b.to_string(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let plant = Command::new(bin("plant-emulator"))
        .args([
            "--bus",
            &bus_a.to_string(),
            "--clock",
            "lockstep",
            "--profile",
            "fd",
            "--duration",
            "1.0",
            "--report",
            report.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let codec = ProfileCodec::new(amb, Profile::Fd).unwrap();
    let mut hover = false;
    let mut last_y = f64::NAN;
    rt.block_on(async {
        let mut s = SensorSet::default();
        let mut d = DutySet::default();
        let mut counter = 0u8;
        let mut pwm = [None::<[f64; 4]>; 2];
        let mut levitate_sent = false;
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            tokio::select! {
                r = a.recv() => {
                    let Ok(BusItem::Frame(r)) = r else { continue };
                    let f = r.frame;
                    if let Ok(Part::Sensors { counter: c, .. }) = codec.decode(&f, &mut s, &mut d) {
                        counter = c;
                        let um = |v: f64| v * 1e6;
                        let ma = |v: f64| v * 1e3;
                        let frames = [
                            encode_named(&drive, "DRV_POS", &[("FrontY", um(s.positions[0])), ("FrontZ", um(s.positions[1])), ("RearY", um(s.positions[2])), ("RearZ", um(s.positions[3]))], 0),
                            encode_named(&drive, "DRV_AUX", &[("Axial", um(s.positions[4])), ("Encoder", f64::from(s.encoder_count)), ("Index", f64::from(u8::from(s.encoder_index))), ("ProbesOk", f64::from(u8::from(s.valid))), ("Enable", f64::from(s.bridge_enable)), ("Fault", f64::from(s.drive_fault)), ("Link", 48.0)], 0),
                            encode_named(&drive, "DRV_CUR_A", &[("I1", ma(s.currents[0])), ("I2", ma(s.currents[1])), ("I3", ma(s.currents[2])), ("I4", ma(s.currents[3]))], 0),
                            encode_named(&drive, "DRV_CUR_B", &[("I5", ma(s.currents[4])), ("I6", ma(s.currents[5])), ("I7", ma(s.currents[6])), ("I8", ma(s.currents[7]))], 0),
                        ];
                        for fr in frames {
                            b.send(&fr.unwrap()).await.unwrap();
                        }
                        continue;
                    }
                    if let Some(Ok((m, v))) = decode_named(amb, &f) {
                        match m.name.as_str() {
                            "HB_PLANT" => {
                                b.send(&f).await.unwrap();
                                if v[m.signal_index("State").unwrap()] == 4.0 {
                                    break;
                                }
                            }
                            "TEL_PLANT" => {
                                last_y = v[m.signal_index("TrueY").unwrap()];
                                if !levitate_sent && v[m.signal_index("SimTime").unwrap()] > 0.05 {
                                    let cmd = encode_named(amb, "HOST_MODE", &[("Command", 1.0)], 0).unwrap();
                                    b.send(&cmd).await.unwrap();
                                    levitate_sent = true;
                                }
                            }
                            _ => {}
                        }
                    }
                }
                r = b.recv() => {
                    let Ok(BusItem::Frame(r)) = r else { continue };
                    let f = r.frame;
                    if let Some(Ok((m, v))) = decode_named(&drive, &f) {
                        let k = match m.name.as_str() { "CTL_PWM_A" => 0, "CTL_PWM_B" => 1, _ => continue };
                        pwm[k] = Some([v[0] / 100.0, v[1] / 100.0, v[2] / 100.0, v[3] / 100.0]);
                        if let [Some(p), Some(q)] = pwm {
                            let duties = DutySet { duties: [p[0], p[1], p[2], p[3], q[0], q[1], q[2], q[3]] };
                            let mut out = Vec::new();
                            codec.encode_duties(&duties, counter, &mut out).unwrap();
                            for fr in &out {
                                a.send(fr).await.unwrap();
                            }
                            pwm = [None, None];
                        }
                        continue;
                    }
                    if let Some(Ok((m, v))) = decode_named(amb, &f) {
                        if m.name == "HB_CTL" {
                            if v[m.signal_index("State").unwrap()] == 3.0 {
                                hover = true;
                            }
                            a.send(&f).await.unwrap();
                        }
                    }
                }
            }
        }
    });
    let out = plant.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "plant: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(ctl.id().to_string())
        .status();
    let status = ctl.wait().unwrap();
    assert!(status.success(), "controller: {status:?}");
    let p: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert!(
        hover,
        "the controller reached Hover through drive-b's frames"
    );
    assert!(last_y.abs() < 5e-6, "y = {last_y}");
    assert_eq!(p["touchdowns"], 0);
    assert_eq!(p["missed_commands"], 0);
    assert_eq!(p["duty_sets"], 4000);
}
