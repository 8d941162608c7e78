//! amb.dbc against cantools: it loads without warnings (strict), decodes every message our
//! encoder produced to the same physical values, and what it encodes decodes the same in ours.

use std::path::PathBuf;
use std::process::Command;

use can_protocol::frame::{CanFrame, CanId};
use can_protocol::Catalog;
use serde_json::{json, Value};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn python() -> Command {
    let mut c = Command::new("python3");
    c.arg(root().join("tests/cantools/check.py"))
        .arg(root().join("can-protocol/amb.dbc"));
    c
}

#[test]
fn cantools_agrees_with_our_codec_on_every_message() {
    let ok = Command::new("python3")
        .args(["-c", "import cantools"])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    assert!(
        ok,
        "cantools is not installed (pip install cantools): this check never skips"
    );
    let dir = std::env::temp_dir().join(format!("amb-cantools-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cat = Catalog::amb();

    // Ours → cantools.
    let mut cases = Vec::new();
    for (k, m) in cat.messages().iter().enumerate() {
        for j in 0..25 {
            let vals: Vec<f64> = m
                .signals
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    // A deterministic spread over the range, limits included.
                    let u = ((k * 31 + i * 17 + j * 7) % 25) as f64 / 24.0;
                    let v = s.min + u * (s.max - s.min);
                    if s.unit.is_empty()
                        && s.factor == 1.0
                        && s.kind != can_protocol::dbc::SignalKind::Float32
                    {
                        v.round()
                    } else if s.kind == can_protocol::dbc::SignalKind::Float32 {
                        (u - 0.5) * 1e4
                    } else {
                        v
                    }
                })
                .collect();
            let f = m.encode(&vals).unwrap();
            let hex: String = f.data().iter().map(|b| format!("{b:02x}")).collect();
            let values: serde_json::Map<String, Value> = m
                .signals
                .iter()
                .zip(&vals)
                .map(|(s, v)| (s.name.clone(), json!(v)))
                .collect();
            cases.push(json!({"message": m.name, "id": m.id.raw(), "fd": m.fd, "hex": hex, "values": values}));
        }
    }
    let inp = dir.join("ours.json");
    std::fs::write(&inp, serde_json::to_string(&cases).unwrap()).unwrap();
    let out = python().arg("decode").arg(&inp).output().unwrap();
    assert!(
        out.status.success(),
        "cantools decode: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );

    // cantools → ours.
    let enc = dir.join("theirs.json");
    let out = python().arg("encode").arg(&enc).output().unwrap();
    assert!(
        out.status.success(),
        "cantools encode: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let theirs: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(&enc).unwrap()).unwrap();
    let mut seen = std::collections::HashSet::new();
    for c in &theirs {
        let name = c["message"].as_str().unwrap();
        let m = cat.message(name).unwrap();
        assert_eq!(
            u64::from(m.id.raw()),
            c["id"].as_u64().unwrap(),
            "{name}: id"
        );
        let hex = c["hex"].as_str().unwrap();
        let bytes: Vec<u8> = (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
            .collect();
        let id = CanId::standard(c["id"].as_u64().unwrap() as u16).unwrap();
        let f = if c["fd"].as_bool().unwrap() {
            CanFrame::fd(id, &bytes, true).unwrap()
        } else {
            CanFrame::classic(id, &bytes).unwrap()
        };
        let (dm, vals) = cat.decode(&f).unwrap();
        assert_eq!(dm.name, name);
        for (s, v) in dm.signals.iter().zip(&vals) {
            let want = c["values"][&s.name].as_f64().unwrap();
            let tol = if s.kind == can_protocol::dbc::SignalKind::Float32 {
                want.abs() * 1e-6
            } else {
                s.factor.abs() * 0.5 * (1.0 + 1e-9) + want.abs() * 1e-13
            };
            assert!(
                (v - want).abs() <= tol,
                "{name}.{}: cantools {want}, ours {v}",
                s.name
            );
        }
        seen.insert(name.to_string());
    }
    assert_eq!(seen.len(), cat.messages().len(), "every message checked");
    let _ = std::fs::remove_dir_all(&dir);
}
