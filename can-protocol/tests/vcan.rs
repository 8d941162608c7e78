//! Our `socketcan:` backend against can-utils on a real kernel vcan interface.
//!
//! Runs when `vcan0` exists (inside the CI VM of `tests/vcan-vm/`, or a host with
//! `modprobe vcan`). Without it, each test prints a loud SKIPPED line; with
//! `AMB_REQUIRE_VCAN=1` (as CI sets inside the VM) a missing interface is a failure.

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::Duration;

use can_protocol::bus::{Bus, BusItem, BusOptions, BusSpec};
use can_protocol::candump::{format_frame, LogRecord, LogWriter};
use can_protocol::frame::{CanFrame, CanId, KernelFrame};
use can_protocol::{Catalog, Profile, ProfileCodec, SensorSet};

const IFACE: &str = "vcan0";

fn have_vcan() -> bool {
    let present = std::path::Path::new("/sys/class/net").join(IFACE).exists();
    if !present {
        assert!(
            std::env::var("AMB_REQUIRE_VCAN").is_err(),
            "AMB_REQUIRE_VCAN is set but there is no {IFACE}"
        );
        // Written past libtest's capture, so that a passing run shows it.
        use std::io::Write as _;
        let _ = writeln!(
            std::io::stderr(),
            "\n*** SKIPPED: no {IFACE} on this machine (kernel without CAN). CI runs this test inside tests/vcan-vm. ***\n"
        );
    }
    present
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// Frames of every message of the catalog, classic and FD, with content from the encoder.
fn catalog_frames() -> Vec<CanFrame> {
    let mut out = Vec::new();
    for (k, m) in Catalog::amb().messages().iter().enumerate() {
        let vals: Vec<f64> = m
            .signals
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let u = ((k * 7 + i * 3) % 11) as f64 / 10.0;
                if s.kind == can_protocol::dbc::SignalKind::Float32 {
                    u * 100.0
                } else {
                    s.min + u * (s.max - s.min)
                }
            })
            .collect();
        let mut f = m.encode(&vals).unwrap();
        can_protocol::e2e::protect(m, &mut f, k as u8);
        out.push(f);
    }
    out.push(CanFrame::classic(CanId::Extended(0x1ABCDE), &[1, 2, 3]).unwrap());
    out.push(CanFrame::fd(CanId::Standard(0x7A), &[0x55; 64], false).unwrap());
    out
}

async fn open() -> Bus {
    Bus::open(&BusSpec::SocketCan(IFACE.into()), BusOptions::default())
        .await
        .expect("open vcan0")
}

#[test]
fn our_frames_appear_byte_for_byte_in_candump() {
    if !have_vcan() {
        return;
    }
    let mut dump = Command::new("candump")
        .args(["-L", IFACE])
        .stdout(Stdio::piped())
        .spawn()
        .expect("candump (can-utils)");
    let mut lines = std::io::BufReader::new(dump.stdout.take().unwrap()).lines();
    let frames = catalog_frames();
    rt().block_on(async {
        let mut bus = open().await;
        // Wait until candump listens: send a probe until it shows up.
        let probe = CanFrame::classic(CanId::Standard(0x7FF), &[0xAA]).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in lines.by_ref() {
                if tx.send(l.unwrap()).is_err() {
                    break;
                }
            }
        });
        loop {
            bus.send(&probe).await.unwrap();
            if let Ok(l) = rx.recv_timeout(Duration::from_millis(200)) {
                assert!(l.ends_with(&format!("{IFACE} 7FF#AA")), "{l}");
                break;
            }
        }
        while rx.recv_timeout(Duration::from_millis(100)).is_ok() {}
        for f in &frames {
            bus.send(f).await.unwrap();
        }
        for f in &frames {
            let l = rx
                .recv_timeout(Duration::from_secs(5))
                .expect("candump line");
            let want = format!("{IFACE} {}", format_frame(f));
            assert!(
                l.ends_with(&want),
                "candump printed '{l}', we sent '{want}'"
            );
        }
    });
    let _ = dump.kill();
    let _ = dump.wait();
}

#[test]
fn cansend_frames_are_received_and_decoded() {
    if !have_vcan() {
        return;
    }
    rt().block_on(async {
        let mut bus = open().await;
        // A sensor set through the FD profile, sent by cansend, decoded by ours.
        let codec = ProfileCodec::new(Catalog::amb(), Profile::Fd).unwrap();
        let s = SensorSet::hovering();
        let mut sens = Vec::new();
        codec.encode_sensors(&s, 77, &mut sens).unwrap();
        let classic = CanFrame::classic(CanId::Standard(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap();
        let remote = CanFrame::remote(CanId::Extended(0x1234567), 0).unwrap();
        let sent = [classic, sens[0], remote];
        for f in &sent {
            let arg = format_frame(f).replacen("##5", "##1", 1);
            let st = Command::new("cansend")
                .args([IFACE, &arg])
                .status()
                .expect("cansend (can-utils)");
            assert!(st.success(), "cansend {arg}");
        }
        let mut got = Vec::new();
        while got.len() < sent.len() {
            match tokio::time::timeout(Duration::from_secs(5), bus.recv())
                .await
                .expect("frame")
                .unwrap()
            {
                BusItem::Frame(r) => {
                    let now = can_protocol::bus::now_ns();
                    assert!(
                        r.timestamp_ns <= now && now - r.timestamp_ns < 5_000_000_000,
                        "kernel timestamp"
                    );
                    got.push(r.frame)
                }
                BusItem::Event(e) => panic!("{e:?}"),
            }
        }
        assert_eq!(got, sent);
        let (mut back, mut d) = (SensorSet::default(), Default::default());
        codec.decode(&got[1], &mut back, &mut d).unwrap();
        assert_eq!(back.encoder_count, s.encoder_count);
        for i in 0..5 {
            assert!((back.positions[i] - s.positions[i]).abs() < 0.051e-6);
        }
    });
}

#[test]
fn our_log_replays_with_canplayer() {
    if !have_vcan() {
        return;
    }
    let frames = catalog_frames();
    let path = std::env::temp_dir().join(format!("amb-vcan-{}.log", std::process::id()));
    let mut w = LogWriter::new(std::fs::File::create(&path).unwrap());
    for (i, f) in frames.iter().enumerate() {
        w.write(&LogRecord {
            timestamp_us: 1_700_000_000_000_000 + 1000 * i as u64,
            iface: IFACE.into(),
            frame: KernelFrame::Data(*f),
        })
        .unwrap();
    }
    w.flush().unwrap();
    drop(w);
    rt().block_on(async {
        let mut bus = open().await;
        let st = Command::new("canplayer")
            .arg("-I")
            .arg(&path)
            .status()
            .expect("canplayer (can-utils)");
        assert!(st.success());
        for f in &frames {
            match tokio::time::timeout(Duration::from_secs(5), bus.recv())
                .await
                .expect("frame")
                .unwrap()
            {
                BusItem::Frame(r) => assert_eq!(r.frame, *f),
                BusItem::Event(e) => panic!("{e:?}"),
            }
        }
    });
    let _ = std::fs::remove_file(&path);
}
