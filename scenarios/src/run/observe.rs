//! Recording a bus the runner did not start (a real bench).

use super::capture::{feed_recording, record_row, SERIES_FLUSH};
use super::{RunEnd, RunOutcome, Traces};
use crate::evaluate::RunData;
use crate::record::{LogEvent, Recording, Table};
use crate::scenario::Scenario;
use anyhow::Context;
use can_protocol::bench::decode_named;
use can_protocol::candump::LogWriter;
use can_protocol::messages::{HbCtl, TelPlant};
use can_protocol::Message as _;
use can_protocol::{Bus, BusEvent, BusItem, BusOptions, BusSpec, Catalog};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

/// Record a bus without starting anything (a real bench): bus log, decoded tables, Rerun
/// recording and the run-wide metrics, until Ctrl-C or `duration` seconds of wall time.
pub async fn observe(
    bus: &BusSpec,
    out: &Path,
    duration: Option<f64>,
) -> anyhow::Result<RunOutcome> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let sc = Scenario::from_toml_str(
        "description = \"observed bus\"\nduration_s = 3600.0\n",
        &out.join("observe.toml"),
    )?;
    let cat = Catalog::amb();
    let mut host = Bus::open(bus, BusOptions::default())
        .await
        .with_context(|| format!("joining {bus}"))?;
    let rrd = out.join("run.rrd");
    let mut rec = Recording::new("observe", crate::record::Sink::File(&rrd))?;
    let mut log = LogWriter::new(std::io::BufWriter::new(
        std::fs::File::create(out.join("bus.log")).context("bus.log")?,
    ));
    let iface = bus.iface_name().to_string();
    let wall0 = Instant::now();
    let mut tables: BTreeMap<String, Table> = BTreeMap::new();
    let mut events = Vec::new();
    let (mut sim, mut frames, mut missed, mut last_flush) = (0.0f64, 0u64, 0u64, 0.0f64);
    let mut flushed_at = Instant::now();
    let end = loop {
        if can_protocol::shell::stop_requested() {
            break RunEnd::Interrupted;
        }
        if duration.is_some_and(|d| wall0.elapsed().as_secs_f64() >= d) {
            break RunEnd::DurationReached;
        }
        let Ok(item) = tokio::time::timeout(Duration::from_millis(100), host.recv()).await else {
            continue;
        };
        let r = match item? {
            BusItem::Frame(r) => r,
            BusItem::Event(BusEvent::Missed { frames: n, .. }) => {
                missed += n;
                continue;
            }
            BusItem::Event(_) => continue,
        };
        frames += 1;
        log.write_frame(r.timestamp_ns, &iface, &r.frame)
            .context("bus.log")?;
        let Some(Ok((m, v))) = decode_named(cat, &r.frame) else {
            continue;
        };
        if m.name == TelPlant::NAME {
            sim = v[TelPlant::SIM_TIME.index];
        } else if !tables.contains_key(TelPlant::NAME) {
            // No emulator telemetry on a real bench: wall time since joining.
            sim = wall0.elapsed().as_secs_f64();
        }
        if m.name == HbCtl::NAME {
            events.push(LogEvent {
                t: sim,
                text: format!(
                    "{} state {} cause {}",
                    HbCtl::NAME,
                    v[HbCtl::STATE.index],
                    v[HbCtl::CAUSE.index]
                ),
                level: "INFO",
            });
        }
        record_row(&mut tables, m, &v, sim);
        if sim > last_flush && flushed_at.elapsed() >= SERIES_FLUSH {
            feed_recording(&mut rec, &tables, &sc, last_flush, sim)?;
            rec.flush(&events)?;
            last_flush = sim;
            flushed_at = Instant::now();
        }
    };
    log.flush().context("bus.log")?;
    feed_recording(&mut rec, &tables, &sc, last_flush, f64::INFINITY)?;
    rec.flush(&events)?;
    rec.finish()?;
    let wall = wall0.elapsed().as_secs_f64();
    let null = serde_json::Value::Null;
    let nominal = spindle::Spindle::nominal();
    let data = RunData {
        sc: &sc,
        spindle: &nominal,
        tables: &tables,
        surface: None,
        plant: &null,
        controller: &null,
        missed,
        control_frames: &[],
        sensitivity: &[],
        foreign: true,
    };
    let metrics_all = data.run_wide(sim.max(1e-9));
    let outcome = RunOutcome {
        scenario: "observe".into(),
        description: format!("observed {bus}"),
        dut: "external".into(),
        bus: bus.to_string(),
        sim_time_s: sim,
        wall_time_s: wall,
        real_time_factor: sim / wall.max(1e-9),
        // An observer starts no process.
        cores: None,
        loop_cpu_s: 0.0,
        metrics: metrics_all,
        checks: Vec::new(),
        frames,
        end,
        pass: missed == 0,
        sensitivity: Vec::new(),
        traces: Traces::default(),
    };
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&outcome)?,
    )?;
    Ok(outcome)
}
