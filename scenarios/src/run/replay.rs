//! The recorder's work alone: a lockstep run's `bus.log` fed through the same capture as a
//! run (decoding, tables, `bus.log`, the Rerun series and their file), with no plant, no
//! controller and no bus. What it costs per simulated second is the share of the two cores
//! that recording takes from a lockstep run (`hil bench`).

use super::capture::{Capture, LogClock};
use super::{safe_name, RunEnd};
use crate::record::{Recording, Sink};
use crate::scenario::Scenario;
use anyhow::Context;
use can_protocol::candump::LogReader;
use can_protocol::frame::KernelFrame;
use can_protocol::messages::TelPlant;
use can_protocol::{Message as _, Received};
use std::path::Path;
use std::time::Instant;

/// What recording a run cost, replayed.
#[derive(Clone, Copy, Debug)]
pub struct RecorderCost {
    /// Frames fed through the recorder.
    pub frames: u64,
    /// Simulated time they cover (the last plant telemetry's), s.
    pub sim_s: f64,
    /// CPU time of this process (all threads, Rerun's writer too) from the first frame to the
    /// recording closed, s.
    pub cpu_s: f64,
    /// Wall time of the same, s.
    pub wall_s: f64,
}

/// Feed `bus_log` (stamped in simulated time, as lockstep writes it) through a recorder of
/// scenario `sc` writing into `out` (`bus.log`, `run.rrd`), as fast as it goes. The log is
/// read into memory first, so its reading is not counted.
pub fn replay(sc: &Scenario, bus_log: &Path, out: &Path) -> anyhow::Result<RecorderCost> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let file = std::fs::File::open(bus_log).with_context(|| format!("{}", bus_log.display()))?;
    let name = bus_log.display().to_string();
    let mut frames = Vec::new();
    for rec in LogReader::new(std::io::BufReader::new(file), &name) {
        let rec = rec?;
        let KernelFrame::Data(frame) = rec.frame else {
            continue;
        };
        frames.push(Received {
            frame,
            timestamp_ns: rec.timestamp_us * 1000,
            own: false,
        });
    }
    let wall0 = Instant::now();
    let cpu0 = crate::speed::cpu_times().0;
    let mut rec = Recording::new(&sc.name, Sink::File(&out.join("run.rrd")))?;
    rec.as_points("error/in_window")?;
    let mut cap = Capture::new(sc, LogClock::Simulated(safe_name(&sc.name)), out, rec)?;
    for r in &frames {
        if let Some((m, _)) = cap.frame(r)? {
            if m.name == TelPlant::NAME {
                cap.periodic(sc)?;
            }
        }
    }
    cap.close_record(sc, &RunEnd::PlantFinished)?;
    let sim_s = cap.sim;
    cap.rec.flush(&cap.events)?;
    cap.rec.finish()?;
    Ok(RecorderCost {
        frames: frames.len() as u64,
        sim_s,
        cpu_s: crate::speed::cpu_times().0 - cpu0,
        wall_s: wall0.elapsed().as_secs_f64(),
    })
}
