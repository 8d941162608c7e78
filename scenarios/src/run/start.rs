//! How a run's controller comes on the bus: waiting for its first heartbeat (or its exit,
//! or a stop), and the outcome of a scenario that cannot be run with the run's device under
//! test.

use super::capture::Capture;
use super::children::Children;
use super::outputs::{self, junit};
use super::{RunEnd, RunOptions, RunOutcome, Traces};
use crate::scenario::{Process, Scenario};
use can_protocol::messages::HbCtl;
use can_protocol::{Bus, BusItem, Message as _};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// The outcome of a scenario that cannot be run with the run's device under test: nothing
/// started, its `metrics.json` and `junit.xml` (every case skipped) say why.
pub(super) fn skipped(sc: &Scenario, opts: &RunOptions, why: String) -> anyhow::Result<RunOutcome> {
    let o = RunOutcome {
        scenario: sc.name.clone(),
        description: sc.description.clone(),
        dut: opts.dut.to_string(),
        bus: String::new(),
        sim_time_s: 0.0,
        wall_time_s: 0.0,
        real_time_factor: 0.0,
        cores: None,
        loop_cpu_s: 0.0,
        metrics: BTreeMap::new(),
        checks: Vec::new(),
        frames: 0,
        end: RunEnd::Skipped(why),
        pass: false,
        sensitivity: Vec::new(),
        traces: Traces::default(),
    };
    let out = &opts.out;
    outputs::write_file(
        &out.join("metrics.json"),
        &serde_json::to_string_pretty(&o)?,
    )?;
    outputs::write_file(&out.join("junit.xml"), &junit(&o))?;
    Ok(o)
}

/// How long a lockstep run waits for its controller's first heartbeat before starting the
/// plant anyway (the plant then waits for the controller itself).
pub(super) const CONTROLLER_START: Duration = Duration::from_secs(10);

/// What waiting for the controller's first heartbeat found.
pub(super) enum Heard {
    /// Its first HB_CTL came in.
    Heartbeat,
    /// Ctrl-C or SIGTERM came first.
    Interrupted,
    /// The process the runner started exited first (its status).
    Exited(std::process::ExitStatus),
    /// Nothing within the time given.
    Nothing,
}

/// Record what comes until the controller's first heartbeat (or `within`, or the
/// controller's exit).
pub(super) async fn wait_for_controller(
    host: &mut Bus,
    kids: &mut Children,
    cap: &mut Capture,
    within: Duration,
) -> anyhow::Result<Heard> {
    let end = Instant::now() + within;
    while Instant::now() < end {
        if can_protocol::shell::stop_requested() {
            return Ok(Heard::Interrupted);
        }
        match tokio::time::timeout(Duration::from_millis(20), host.recv()).await {
            Ok(item) => match item? {
                BusItem::Frame(r) => {
                    if matches!(cap.frame(&r)?, Some((m, _)) if m.name == HbCtl::NAME) {
                        return Ok(Heard::Heartbeat);
                    }
                }
                BusItem::Event(e) => cap.bus_event(e),
            },
            Err(_) if kids.has_exited(Process::Controller) => {
                return Ok(kids
                    .died(Process::Controller)
                    .map_or(Heard::Nothing, Heard::Exited));
            }
            Err(_) => {}
        }
    }
    Ok(Heard::Nothing)
}
