//! The recorder's work alone: a lockstep run's `bus.log` fed through a recorder set up as a
//! run's (decoding, tables, `bus.log`, the Rerun series and their file, flushed at the run's
//! pace), with no plant, no controller and no bus (`hil bench`). On two cores, its CPU time
//! per simulated second estimates what recording takes from plant and controller.
//!
//! What differs from a run: the replay has no timeline (no host commands decided, no events
//! but the controller's state changes), and the frames a run only logged after its loop
//! (drained at the end) are decoded here too; the runner's own frames are logged, not decoded,
//! as in a run.

use super::capture::{run_recording, Capture, FlushTiming, LogClock};
use super::claim::safe_name;
use super::RunEnd;
use crate::record::Sink;
use crate::scenario::Scenario;
use anyhow::{bail, Context};
use can_protocol::candump::LogReader;
use can_protocol::frame::KernelFrame;
use can_protocol::messages::{HbCtl, TelPlant};
use can_protocol::{Catalog, Message as _, Received};
use std::path::Path;
use std::time::Instant;

/// What recording a run cost, replayed.
#[derive(Clone, Copy, Debug)]
pub struct RecorderCost {
    /// Frames fed through the recorder.
    pub frames: u64,
    /// Simulated time they cover (the last plant telemetry's), s.
    pub sim_s: f64,
    /// CPU time of this process (all threads, Rerun's writer too) while the frames went
    /// through, s: what a run's loop spends on recording ([`super::RunOutcome::loop_cpu_s`]).
    pub loop_cpu_s: f64,
    /// Wall time of the same, s.
    pub loop_wall_s: f64,
    /// CPU time from the recording's creation to its file closed, s.
    pub cpu_s: f64,
}

/// Feed `bus_log` (a lockstep run's of scenario `sc`: stamped in simulated time, on the
/// interface named after the scenario) through a recorder writing into `out` (`bus.log`,
/// `run.rrd`), as fast as it goes, its series flushed as often as the run that wrote the log
/// flushed them (it ran at real-time factor `rtf`). The log is read into memory first: its
/// reading is not counted.
pub fn replay(sc: &Scenario, bus_log: &Path, out: &Path, rtf: f64) -> anyhow::Result<RecorderCost> {
    let name = bus_log.display().to_string();
    if !(rtf.is_finite() && rtf > 0.0) {
        bail!("replaying {name}: the run's real-time factor must be a positive number, not {rtf}");
    }
    let file = std::fs::File::open(bus_log).with_context(|| name.clone())?;
    let iface = safe_name(&sc.name);
    let cat = Catalog::amb();
    // Each frame, and whether the runner sent it (its own frames are logged, not decoded).
    let mut frames = Vec::new();
    for rec in LogReader::new(std::io::BufReader::new(file), &name) {
        let rec = rec?;
        if rec.iface != iface {
            bail!(
                "{name}: a frame on '{}', not '{iface}': only a lockstep run's bus.log of {} \
                 (stamped in simulated time) can be replayed",
                rec.iface,
                sc.name
            );
        }
        let KernelFrame::Data(frame) = rec.frame else {
            continue;
        };
        let host = cat
            .by_id(frame.id())
            .is_some_and(|m| m.transmitter.as_deref() == Some("HOST"));
        let r = Received {
            frame,
            timestamp_ns: rec.timestamp_us.saturating_mul(1000),
            own: false,
        };
        frames.push((r, host));
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let cpu0 = crate::speed::cpu_times().0;
    let rec = run_recording(sc, Sink::File(&out.join("run.rrd")))?;
    let timing = FlushTiming::Replayed { rtf };
    let mut cap = Capture::new(sc, LogClock::Simulated(iface), timing, out, rec)?;
    let (wall0, loop0) = (Instant::now(), crate::speed::cpu_times().0);
    for (r, host) in &frames {
        if *host {
            cap.own_frame(&r.frame)?;
            continue;
        }
        match cap.frame(r)? {
            Some((m, _)) if m.name == TelPlant::NAME => cap.periodic(sc)?,
            Some((m, v)) if m.name == HbCtl::NAME => cap.controller_state(m, &v),
            _ => {}
        }
    }
    let loop_cpu_s = crate::speed::cpu_times().0 - loop0;
    let loop_wall_s = wall0.elapsed().as_secs_f64();
    if !cap.started {
        bail!("{name}: no plant telemetry ({}) to replay", TelPlant::NAME);
    }
    cap.close_record(sc, &RunEnd::PlantFinished)?;
    let sim_s = cap.sim;
    cap.rec.flush(&cap.events)?;
    cap.rec.finish()?;
    Ok(RecorderCost {
        frames: frames.len() as u64,
        sim_s,
        loop_cpu_s,
        loop_wall_s,
        cpu_s: crate::speed::cpu_times().0 - cpu0,
    })
}
