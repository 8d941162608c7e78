//! Running a scenario: start `controller` and `plant-emulator` on a bus, join it as passive
//! recorder and host, play the timeline, stop everything cleanly, compute metrics, check,
//! and write the outputs (Rerun recording, candump log, metrics JSON, JUnit XML, summary).

mod children;
mod observe;
mod outputs;

pub use children::bin_dir;
pub use observe::observe;
pub use outputs::{junit, summary, xml};

use crate::evaluate::{
    ideal_y, read_surface, sensitivity_curve, CheckResult, RunData, SensitivityPoint, DUTY_MSGS,
    SENSOR_CURRENT_MSGS, SENSOR_POSITION_MSGS,
};
use crate::metrics;
use crate::record::{LogEvent, Recording, Table};
use crate::scenario::{Action, Process, Scenario};
use anyhow::{bail, Context};
use can_protocol::bench::{decode_named, encode_named};
use can_protocol::candump::LogWriter;
use can_protocol::values::{CtlState, HostCommand, HostState, PlantState};
use can_protocol::{
    wire, Bus, BusEvent, BusItem, BusOptions, BusSpec, CanFrame, Catalog, ProfileCodec,
};
use children::{exited, Children};
use plant_emulator::process::Clock;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// How the runner paces a lockstep plant: the host acknowledges this much simulated time
/// ahead (HB_HOST.Uptime), but never past the hold point of the next timeline event. The
/// recorder may lag the plant by this much: 50 ms let the paper scenario run 1.7× faster
/// than 5 ms (9.1× against 5.4× real time, `local:`, 2 cores, before the recorder read in
/// batches), with the same metrics.
pub const PACE: f64 = 0.05;

/// How long the recorder sleeps when it has read everything: it reads the bus in batches of
/// about this much wall time (the plant runs on meanwhile, up to [`PACE`] ahead).
const RECORDER_BATCH: Duration = Duration::from_millis(1);

/// Resolution of HB_HOST.Uptime, s.
const UPTIME_LSB: f64 = 0.001;

/// Where a lockstep plant is held for a timeline event at `at`: the acknowledgement (on the
/// Uptime grid, below the event's period start) and the start of the last period the plant
/// runs under it. The runner sends the event's commands once that period's telemetry is in:
/// the plant then waits for the next acknowledgement, so every command reaches the
/// controller after that period's sensor set and before the next one — the same period in
/// every run (at most 1 ms before the first period starting at or after `at`), which makes
/// lockstep runs repeatable.
pub fn hold_point(at: f64, period: f64) -> (f64, f64) {
    let k_event = (at / period - 1e-6).ceil().max(0.0);
    let ack = ((k_event * period - 0.5 * period) / UPTIME_LSB).floor() * UPTIME_LSB;
    let last = (ack / period + 1e-6).floor() * period;
    (ack, last)
}

/// The next acknowledgement: PACE beyond the last one and beyond the plant's time `sim`,
/// never past `limit` (the next event's hold point).
fn next_ack(ack: f64, sim: f64, limit: f64) -> f64 {
    (ack + PACE).max(sim + PACE).min(limit)
}

/// Options of one run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Bus (default: a fresh `local:` name).
    pub bus: Option<BusSpec>,
    /// Clock override.
    pub clock: Option<Clock>,
    /// Output directory.
    pub out: PathBuf,
    /// Stream to a live viewer instead of writing `run.rrd`.
    pub spawn: bool,
    /// Print a progress line.
    pub progress: bool,
}

/// Telemetry frames [`SimStamps`] keeps: a second of simulated time at 4 kHz, far more than a
/// frame can be late (the recorder reads the senders one after the other, and the plant never
/// runs more than [`PACE`] ahead of what the recorder has seen).
const STAMP_HISTORY: usize = 4096;

/// The simulated time of recorded frames: that of the latest plant telemetry *sent* before
/// them. A frame that reaches the recorder after later telemetry frames (its sender's ring was
/// read after the plant's) still gets its own period, so the record is repeatable.
#[derive(Default)]
struct SimStamps {
    recent: std::collections::VecDeque<(u64, f64)>,
}

impl SimStamps {
    /// A telemetry frame sent at `ts_ns` for simulated time `sim`.
    fn telemetry(&mut self, ts_ns: u64, sim: f64) {
        self.recent.push_back((ts_ns, sim));
        if self.recent.len() > STAMP_HISTORY {
            self.recent.pop_front();
        }
    }

    /// Simulated time of a frame sent at `ts_ns` (the oldest kept if it predates them all).
    fn at(&self, ts_ns: u64) -> f64 {
        self.recent
            .iter()
            .rev()
            .find(|(t, _)| *t <= ts_ns)
            .or(self.recent.front())
            .map_or(0.0, |(_, s)| *s)
    }
}

/// Time series of a run kept for reports (not serialised).
#[derive(Clone, Debug, Default)]
pub struct Traces {
    /// Plant telemetry time, s.
    pub t: Vec<f64>,
    /// True rotor y, m.
    pub true_y: Vec<f64>,
    /// True tool-centre y, m.
    pub tool_y: Vec<f64>,
    /// Spin angle, rad.
    pub spin_angle: Vec<f64>,
    /// Spin speed, rad/s.
    pub spin_speed: Vec<f64>,
    /// The ideal trajectory at the spin angle, m.
    pub ideal_y: Vec<f64>,
    /// Controller telemetry time, s.
    pub t_ctl: Vec<f64>,
    /// The controller's y reference (with lag compensation and learning), m.
    pub ref_y: Vec<f64>,
    /// Generated surface (u m, height m).
    pub surface: Option<(Vec<f64>, Vec<f64>)>,
    /// Edge tips near the bottom in board coordinates (u 0.1 mm, µm above −R), per pass.
    pub edge_path: Option<Vec<Vec<(f32, f32)>>>,
}

/// How a run ended.
#[derive(Clone, Debug, PartialEq)]
pub enum RunEnd {
    /// The plant reached the scenario's duration.
    PlantFinished,
    /// The timeline killed the plant: the simulation ends there, as scripted.
    PlantKilled {
        /// Simulated time of the kill, s.
        at: f64,
    },
    /// `hil observe`: its wall-clock duration was reached.
    DurationReached,
    /// Ctrl-C or SIGTERM.
    Interrupted,
    /// Something failed: a child (named, with its status and log), a stall, a plant that
    /// never started.
    Failed(String),
}

impl RunEnd {
    /// Whether the run ended as its scenario planned (only then can it pass).
    pub fn planned(&self) -> bool {
        matches!(
            self,
            RunEnd::PlantFinished | RunEnd::PlantKilled { .. } | RunEnd::DurationReached
        )
    }
}

impl std::fmt::Display for RunEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self {
            RunEnd::PlantFinished => f.write_str("plant finished"),
            RunEnd::PlantKilled { at } => write!(f, "plant killed by the timeline at {at} s"),
            RunEnd::DurationReached => f.write_str("duration reached"),
            RunEnd::Interrupted => f.write_str("interrupted"),
            RunEnd::Failed(why) => f.write_str(why),
        }
    }
}

impl serde::Serialize for RunEnd {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// What a run produced.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RunOutcome {
    /// Scenario name.
    pub scenario: String,
    /// Description.
    pub description: String,
    /// Bus used.
    pub bus: String,
    /// Simulated time reached, s.
    pub sim_time_s: f64,
    /// Wall time, s.
    pub wall_time_s: f64,
    /// Simulated / wall.
    pub real_time_factor: f64,
    /// Metrics over the whole run.
    pub metrics: BTreeMap<String, f64>,
    /// Checks.
    pub checks: Vec<CheckResult>,
    /// Frames recorded.
    pub frames: u64,
    /// Why the run ended.
    pub end: RunEnd,
    /// All checks passed and the run ended as planned.
    pub pass: bool,
    /// Measured sensitivity (ISO 14839-3), when the scenario sweeps.
    pub sensitivity: Vec<SensitivityPoint>,
    /// Time series for reports.
    #[serde(skip)]
    pub traces: Traces,
}

/// The bus of a run without `--bus`: `hil-<pid>-<scenario>`, private to this runner process.
/// The scenario name comes from a file name ("my liftoff.toml", "lift:off.toml"), so every
/// character a bus name does not accept becomes '-', and the name is cut to `max` bytes (the
/// longest that fits a socket path, `local::max_name_len`). The pid part is never cut: runs
/// of two runners must not share a bus (a too long base directory then fails at the join,
/// naming the socket path).
fn run_bus_name(scenario: &str, pid: u32, max: usize) -> String {
    let mut name = format!("hil-{pid}-");
    let keep = max.max(name.len());
    name.extend(scenario.chars().map(|c| {
        if c.is_ascii() && can_protocol::bus::name_byte_ok(c as u8) {
            c
        } else {
            '-'
        }
    }));
    // Only ASCII left: a byte length is a char boundary.
    name.truncate(keep);
    name
}

/// Run one scenario.
pub async fn run(sc: &Scenario, opts: &RunOptions) -> anyhow::Result<RunOutcome> {
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let bus: BusSpec = match &opts.bus {
        Some(b) => b.clone(),
        None => {
            let max = can_protocol::bus::local::max_name_len(&can_protocol::bus::local::base_dir());
            format!("local:{}", run_bus_name(&sc.name, std::process::id(), max))
                .parse()
                .map_err(|e| anyhow::anyhow!("{e}"))?
        }
    };
    let clock = opts.clock.unwrap_or(sc.clock);
    let plant_spindle = sc.plant_spindle()?;
    let out = &opts.out;
    let cat = Catalog::amb();
    let mut host = Bus::open(&bus, BusOptions::default())
        .await
        .with_context(|| format!("joining {bus}"))?;
    let rrd = out.join("run.rrd");
    let mut rec = Recording::new(
        &sc.name,
        if opts.spawn {
            None
        } else {
            Some(rrd.as_path())
        },
    )?;
    rec.as_points("error/in_window")?;
    let mut log = LogWriter::new(std::io::BufWriter::new(
        std::fs::File::create(out.join("bus.log")).context("bus.log")?,
    ));
    let iface = bus.iface_name().to_string();

    let mut kids = Children::for_run(sc, &bus, out, clock);
    kids.spawn(Process::Controller)?;
    kids.spawn(Process::Plant)?;

    let wall0 = Instant::now();
    let mut tables: BTreeMap<String, Table> = BTreeMap::new();
    let mut events: Vec<LogEvent> = Vec::new();
    let mut sim = 0.0f64;
    let mut next_event = 0;
    let mut counters: BTreeMap<&'static str, u8> = BTreeMap::new();
    let mut frames: u64 = 0;
    let mut missed: u64 = 0;
    let mut control_frames: Vec<(f64, f64)> = Vec::new();
    let rates = sc.profile.bitrates();
    // Children are looked at this often (each look is a system call per child).
    let mut kids_seen = Instant::now() - Duration::from_secs(1);
    let mut last_sensor_ns: u64 = 0;
    let mut load_mark = (0usize, 0.0f64);
    let codec = ProfileCodec::new(cat, sc.profile)?;
    let mut last_flush = 0.0;
    let mut last_progress = Instant::now();
    let mut last_state: Option<f64> = None;
    let mut stamps = SimStamps::default();
    let hb_host = |state: HostState, uptime: f64, c: u8| {
        encode_named(
            cat,
            "HB_HOST",
            &[("State", state.value()), ("Uptime", uptime)],
            c,
        )
    };
    let mut hb_counter = 0u8;
    // Let the plant run the first interval (up to the first event's hold point).
    let period = sc.profile.period();
    let timeline = sc.timeline(&plant_spindle);
    let hold_ack = |k: usize| {
        timeline
            .get(k)
            .map_or(f64::INFINITY, |e| hold_point(e.at, period).0)
    };
    let mut ack = PACE.min(hold_ack(0)).max(0.0);
    let end: RunEnd;
    let mut idle_since = Instant::now();
    let mut started = false;
    let mut sim_moved = (0.0f64, Instant::now());
    // The plant exited: how the run ended, once what it sent before is all recorded (a
    // recorder behind by up to PACE would otherwise lose the end of the run).
    let mut plant_gone: Option<RunEnd> = None;
    let mut quiet = false;
    // A restarted controller is not on the bus yet: the plant is held.
    let mut restarting = false;
    loop {
        if sim != sim_moved.0 {
            sim_moved = (sim, Instant::now());
        } else if sim_moved.1.elapsed() > Duration::from_secs(20) {
            end = RunEnd::Failed(format!(
                "stalled: simulated time stuck at {sim:.4} s for 20 s"
            ));
            break;
        }
        if can_protocol::shell::stop_requested() {
            end = RunEnd::Interrupted;
            break;
        }
        if kids.killed(Process::Plant) {
            // The timeline killed the plant: nothing simulates any more.
            end = RunEnd::PlantKilled { at: sim };
            break;
        }
        let look = kids_seen.elapsed() >= Duration::from_millis(2);
        if look {
            kids_seen = Instant::now();
        }
        if look && plant_gone.is_none() {
            if let Some(s) = kids.died(Process::Plant) {
                plant_gone = Some(if s.success() {
                    RunEnd::PlantFinished
                } else {
                    RunEnd::Failed(exited("plant", s))
                });
            }
        }
        if look && plant_gone.is_none() && !kids.killed(Process::Controller) {
            if let Some(s) = kids.died(Process::Controller) {
                // Not the timeline's doing: the run is over (a plant still waiting for its
                // controller would wait forever), and the crash is its end.
                events.push(LogEvent {
                    t: sim,
                    text: format!("controller exited with {s}"),
                    level: "ERROR",
                });
                end = RunEnd::Failed(exited("controller", s));
                break;
            }
        }
        // Heartbeat with the acknowledged time (pacing), also while waiting for the start.
        let since = idle_since.elapsed();
        if (!started && since > Duration::from_millis(5)) || since > Duration::from_millis(50) {
            let f = hb_host(HostState::Running, ack, hb_counter)?;
            hb_counter = hb_counter.wrapping_add(1);
            host.send(&f).await?;
            idle_since = Instant::now();
        }
        let item = if let Some(e) = &plant_gone {
            // The plant is gone and its frames are in: what is left can only be queued, but
            // the controller's answer to its last frames may still be on its way: the run
            // ends after one batch time without a frame.
            match host.try_recv()? {
                Some(it) => {
                    quiet = false;
                    it
                }
                None if !quiet => {
                    quiet = true;
                    tokio::time::sleep(RECORDER_BATCH).await;
                    continue;
                }
                None => {
                    end = e.clone();
                    break;
                }
            }
        } else {
            match host.try_recv()? {
                Some(it) => it,
                None => {
                    // Nothing queued: look again after RECORDER_BATCH. The recorder reads in
                    // batches, never woken per frame (a wake-up costs more than a frame).
                    if wall0.elapsed() > Duration::from_secs(30) && !started {
                        end = RunEnd::Failed("the plant never started".into());
                        break;
                    }
                    tokio::time::sleep(RECORDER_BATCH).await;
                    continue;
                }
            }
        };
        let r = match item {
            BusItem::Frame(r) => r,
            BusItem::Event(BusEvent::Missed { frames: n, .. }) => {
                missed += n;
                events.push(LogEvent {
                    t: sim,
                    text: format!("recorder missed {n} frames"),
                    level: "ERROR",
                });
                continue;
            }
            BusItem::Event(e) => {
                events.push(LogEvent {
                    t: sim,
                    text: format!("bus event {e:?}"),
                    level: "WARN",
                });
                continue;
            }
        };
        frames += 1;
        let f = r.frame;
        if let Err(e) = log.write_frame(r.timestamp_ns, &iface, &f) {
            bail!("writing bus.log: {e}");
        }
        let decoded = decode_named(cat, &f);
        if let Some(Ok((m, v))) = &decoded {
            if m.name == "TEL_PLANT" {
                started = true;
                sim = v[m.signal_index("SimTime").unwrap_or(0)];
                stamps.telemetry(r.timestamp_ns, sim);
            }
        }
        let stamp = stamps.at(r.timestamp_ns);
        if codec.message_of(&f).is_some() {
            control_frames.push((stamp, wire::frame_bits(&f).duration(rates)));
            if codec.is_sensor_frame(&f) {
                last_sensor_ns = r.timestamp_ns;
            } else if last_sensor_ns > 0 && r.timestamp_ns >= last_sensor_ns {
                rec.push(
                    "timing/round_trip_us",
                    sim,
                    (r.timestamp_ns - last_sensor_ns) as f64 * 1e-3,
                );
                last_sensor_ns = 0;
            }
        }
        let Some(Ok((m, v))) = decoded else {
            continue;
        };
        let name = m.name.as_str();
        record_row(&mut tables, m, &v, stamp);
        match name {
            "HB_CTL" => {
                let limit = hold_ack(next_event);
                if restarting && limit > ack + 1e-9 {
                    // The restarted controller is here: let the plant run on.
                    ack = next_ack(ack, sim, limit);
                    let f = hb_host(HostState::Running, ack, hb_counter)?;
                    hb_counter = hb_counter.wrapping_add(1);
                    host.send(&f).await?;
                    idle_since = Instant::now();
                }
                restarting = false;
                let st = v[m.signal_index("State").unwrap_or(0)];
                let cause = v[m.signal_index("Cause").unwrap_or(0)];
                if last_state != Some(st) {
                    let s = m
                        .signal("State")
                        .ok()
                        .and_then(|s| s.label(st as i64))
                        .unwrap_or("?")
                        .to_string();
                    let c = m
                        .signal("Cause")
                        .ok()
                        .and_then(|s| s.label(cause as i64))
                        .unwrap_or("?")
                        .to_string();
                    let level = if CtlState::from_value(st) == Some(CtlState::Fault) {
                        "ERROR"
                    } else {
                        "INFO"
                    };
                    events.push(LogEvent {
                        t: sim,
                        text: format!("controller → {s} ({c})"),
                        level,
                    });
                    last_state = Some(st);
                }
            }
            "HB_PLANT"
                if started
                    && PlantState::from_value(v[m.signal_index("State").unwrap_or(0)])
                        == Some(PlantState::Stopping) =>
            {
                end = RunEnd::PlantFinished;
                break;
            }
            "TEL_PLANT" => {
                // Timeline events whose hold point the plant has reached.
                while next_event < timeline.len()
                    && sim + 1e-7 >= hold_point(timeline[next_event].at, period).1
                {
                    let e = timeline[next_event].clone();
                    next_event += 1;
                    if matches!(e.action, Action::Restart(Process::Controller)) {
                        // Hold the plant until the new process is on the bus (its first
                        // heartbeat), or how far it runs meanwhile depends on the machine.
                        restarting = true;
                    }
                    do_event(
                        &e.action,
                        e.at,
                        &mut host,
                        &mut kids,
                        &mut counters,
                        &mut events,
                    )
                    .await?;
                }
                let limit = hold_ack(next_event);
                if !restarting && sim + PACE >= ack - 1e-9 && limit > ack + 1e-9 {
                    ack = next_ack(ack, sim, limit);
                    let f = hb_host(HostState::Running, ack, hb_counter)?;
                    hb_counter = hb_counter.wrapping_add(1);
                    host.send(&f).await?;
                    idle_since = Instant::now();
                }
                if sim - load_mark.1 >= 0.05 {
                    let wire: f64 = control_frames[load_mark.0..].iter().map(|(_, d)| d).sum();
                    let load = wire / (sim - load_mark.1);
                    rec.push("timing/bus_load_pct", sim, load * 100.0);
                    load_mark = (control_frames.len(), sim);
                }
                if sim - last_flush >= 0.1 {
                    feed_recording(&mut rec, &tables, sc, last_flush, sim);
                    rec.flush(&events)?;
                    last_flush = sim;
                }
                if opts.progress && last_progress.elapsed() > Duration::from_millis(500) {
                    last_progress = Instant::now();
                    let wall = wall0.elapsed().as_secs_f64();
                    eprint!(
                        "\r{}: t = {:.2}/{:.2} s  {}  {:.1}× real time   ",
                        sc.name,
                        sim,
                        sc.duration,
                        events
                            .iter()
                            .rev()
                            .find(|e| e.text.starts_with("controller"))
                            .map_or("", |e| e.text.as_str()),
                        sim / wall.max(1e-9)
                    );
                }
            }
            _ => {}
        }
    }
    let wall = wall0.elapsed().as_secs_f64();
    if opts.progress {
        eprintln!();
    }
    // Stop: release the plant's pacing, stop the controller, wait for the plant.
    if let Ok(f) = hb_host(HostState::Stopping, f64::MAX.min(4e6), hb_counter) {
        let _ = host.send(&f).await;
    }
    let ctl_status = kids.terminate(Process::Controller);
    let plant_status = kids.terminate(Process::Plant);
    // Drain what is still queued for the record.
    while let Ok(Some(BusItem::Frame(r))) = host.try_recv() {
        frames += 1;
        let _ = log.write_frame(r.timestamp_ns, &iface, &r.frame);
    }
    log.flush().context("bus.log")?;
    missed += host.stats().rx_missed;
    feed_recording(&mut rec, &tables, sc, last_flush, f64::INFINITY);
    events.push(LogEvent {
        t: sim,
        text: format!("run ended: {end}"),
        level: "INFO",
    });

    let read_json = |name: &str| -> serde_json::Value {
        std::fs::read_to_string(out.join(name))
            .ok()
            .and_then(|s| serde_json::from_str(&s).ok())
            .unwrap_or(serde_json::Value::Null)
    };
    let plant_report = read_json("plant.json");
    let controller_report = read_json("controller.json");
    let surface = read_surface(&out.join("surface.csv"));
    let radius = sc.trajectory.geometry.radius;
    if let Some((u, h)) = &surface {
        // The cut part, height above the centred tool's lowest tip (−R), x in 0.1 mm.
        let top = h.first().copied().unwrap_or(0.0);
        let last = h.iter().rposition(|&v| v < top - 1e-9).unwrap_or(0);
        let pts: Vec<(f32, f32)> = u[..=last]
            .iter()
            .zip(&h[..=last])
            .step_by(2)
            .map(|(&u, &h)| ((u * 1e4) as f32, ((h + radius) * 1e6) as f32))
            .collect();
        rec.static_line("surface/generated", vec![pts], [230, 160, 40])?;
    }
    if let Some(strips) = edge_path(&tables, sc, &plant_spindle) {
        rec.static_line("surface/edge_tips", strips, [80, 160, 255])?;
    }
    rec.flush(&events)?;
    rec.finish()?;

    // Metrics and checks.
    let sensitivity = sc
        .sensitivity
        .as_ref()
        .map(|sw| sensitivity_curve(&tables, sw))
        .unwrap_or_default();
    if !sensitivity.is_empty() {
        let mut csv = String::from("probe,freq_hz,magnitude,at_s\n");
        for p in &sensitivity {
            csv.push_str(&format!(
                "{},{},{},{}\n",
                p.probe, p.freq_hz, p.magnitude, p.at_s
            ));
        }
        std::fs::write(out.join("sensitivity.csv"), csv).context("sensitivity.csv")?;
    }
    let data = RunData {
        sensitivity: &sensitivity,
        sc,
        spindle: &plant_spindle,
        tables: &tables,
        surface: surface.as_ref(),
        plant: &plant_report,
        controller: &controller_report,
        missed,
        control_frames: &control_frames,
    };
    let metrics_all = data.run_wide(sc.duration);
    let checks: Vec<CheckResult> = sc.checks.iter().map(|c| data.check(c)).collect();
    // A run that reached its end with a child that failed is named by that child's failure
    // (metrics.json `end`, the JUnit "run completes" case, the summary), not "plant finished".
    let end = match (plant_status, ctl_status) {
        _ if end != RunEnd::PlantFinished => end,
        (Some(s), _) if !s.success() => RunEnd::Failed(exited("plant", s)),
        (_, Some(s)) if !s.success() && !kids.killed(Process::Controller) => {
            RunEnd::Failed(exited("controller", s))
        }
        _ => end,
    };
    let ended_ok = end.planned();
    let pass = ended_ok && checks.iter().all(CheckResult::counts);
    let traces = traces(&tables, sc, surface, edge_path(&tables, sc, &plant_spindle));
    let outcome = RunOutcome {
        scenario: sc.name.clone(),
        description: sc.description.clone(),
        bus: bus.to_string(),
        sim_time_s: sim,
        wall_time_s: wall,
        real_time_factor: sim / wall.max(1e-9),
        metrics: metrics_all,
        checks,
        frames,
        end,
        pass,
        sensitivity,
        traces,
    };
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&outcome)?,
    )?;
    std::fs::write(out.join("junit.xml"), junit(&outcome))?;
    Ok(outcome)
}

async fn do_event(
    action: &Action,
    at: f64,
    host: &mut Bus,
    kids: &mut Children,
    counters: &mut BTreeMap<&'static str, u8>,
    events: &mut Vec<LogEvent>,
) -> anyhow::Result<()> {
    let cat = Catalog::amb();
    let mut send =
        |msg: &'static str, values: Vec<(&'static str, f64)>| -> anyhow::Result<CanFrame> {
            let c = counters.entry(msg).or_insert(0);
            let f = encode_named(cat, msg, &values, *c)?;
            *c = c.wrapping_add(1);
            Ok(f)
        };
    let (frames, text): (Vec<CanFrame>, String) = match action {
        Action::Levitate => (
            vec![send(
                "HOST_MODE",
                vec![("Command", HostCommand::Levitate.value())],
            )?],
            "levitate".into(),
        ),
        Action::Land => (
            vec![send(
                "HOST_MODE",
                vec![("Command", HostCommand::Land.value())],
            )?],
            "land".into(),
        ),
        Action::TrackOn {
            compensate,
            start_angle,
            ramp_time,
        } => (
            vec![send(
                "HOST_MODE",
                vec![
                    ("Command", HostCommand::TrackOn.value()),
                    ("LagCompensation", f64::from(u8::from(*compensate))),
                    ("StartAngle", *start_angle),
                    ("RampTime", *ramp_time),
                ],
            )?],
            format!(
                "tracking on (lag compensation {})",
                if *compensate { "on" } else { "off" }
            ),
        ),
        Action::TrackOff => (
            vec![send(
                "HOST_MODE",
                vec![("Command", HostCommand::TrackOff.value())],
            )?],
            "tracking off".into(),
        ),
        Action::ResetFault => (
            vec![send(
                "HOST_MODE",
                vec![("Command", HostCommand::ResetFault.value())],
            )?],
            "reset fault".into(),
        ),
        Action::Speed { omega, accel } => (
            vec![send(
                "HOST_SPEED",
                vec![("SpeedSetpoint", *omega), ("AccelLimit", *accel)],
            )?],
            format!("speed {:.0} rpm", plant_emulator::process::to_rpm(*omega)),
        ),
        Action::Compensation { k1, k2, k3 } => (
            vec![send(
                "HOST_COMP",
                vec![("K1", *k1), ("K2", *k2), ("K3", *k3)],
            )?],
            format!("compensation k1 {k1} k2 {k2} k3 {k3}"),
        ),
        Action::Fault(f) => (
            Vec::new(),
            format!(
                "fault {} target {} param {}{}",
                f.class,
                f.target,
                f.param,
                f.duration.map_or(String::new(), |d| format!(" for {d} s"))
            ),
        ),
        Action::Kill(p) => {
            kids.kill(*p);
            (Vec::new(), format!("killed {p:?}"))
        }
        Action::Restart(p) => {
            kids.spawn(*p)?;
            (Vec::new(), format!("restarted {p:?}"))
        }
        Action::Cut {
            feed,
            depth,
            approach,
        } => (
            vec![send(
                "HOST_CUT",
                vec![
                    ("FeedRate", *feed),
                    ("DepthOfCut", *depth),
                    ("Approach", *approach),
                ],
            )?],
            format!(
                "cut announced: feed {:.3} m/min, depth {:.0} µm",
                feed * 60.0,
                depth * 1e6
            ),
        ),
    };
    for f in &frames {
        host.send(f).await?;
    }
    let level = if matches!(action, Action::Fault(_) | Action::Kill(_)) {
        "WARN"
    } else {
        "INFO"
    };
    events.push(LogEvent { t: at, text, level });
    Ok(())
}

/// Append one decoded frame to its message's table at simulated time `sim`.
fn record_row(
    tables: &mut BTreeMap<String, Table>,
    m: &can_protocol::MessageDef,
    v: &[f64],
    sim: f64,
) {
    let tab = tables.entry(m.name.clone()).or_insert_with(|| Table {
        names: m.signals.iter().map(|s| s.name.clone()).collect(),
        cols: vec![Vec::new(); m.signals.len()],
        ..Table::default()
    });
    tab.t.push(sim);
    for (c, x) in tab.cols.iter_mut().zip(v) {
        c.push(*x);
    }
}

/// Time series for Rerun from the decoded tables, samples with t in [from, to).
fn feed_recording(
    rec: &mut Recording,
    tables: &BTreeMap<String, Table>,
    sc: &Scenario,
    from: f64,
    to: f64,
) {
    let geom = sc.trajectory.geometry;
    let tracking = |t: f64| {
        tables
            .get("TEL_CTL")
            .and_then(|c| c.at("CtlState", t))
            .is_some_and(|s| CtlState::from_value(s) == Some(CtlState::Tracking))
    };
    if let Some(p) = tables.get("TEL_PLANT") {
        let col = |n: &str| p.col(n).unwrap_or(&[]);
        let (ty, y, z, phi, w) = (
            col("ToolY"),
            col("TrueY"),
            col("TrueZ"),
            col("SpinAngle"),
            col("SpinSpeed"),
        );
        for k in p.t.partition_point(|&t| t < from)..p.t.partition_point(|&t| t < to) {
            let t = p.t[k];
            rec.push("tracking/true", t, y[k] * 1e6);
            rec.push("tracking/true_z", t, z[k] * 1e6);
            if tracking(t) {
                let ideal = ideal_y(sc, phi[k]);
                rec.push("tracking/ideal", t, ideal * 1e6);
                let e = (ty[k] - ideal) * 1e6;
                rec.push("error/tool_centre", t, e);
                if metrics::in_window(phi[k], sc.trajectory.angle_offset, geom.phi_l, geom.edges) {
                    rec.push("error/in_window", t, e);
                }
            }
            rec.push("forces/cut_y", t, col("CutForceY")[k]);
            rec.push("forces/bearing_front_y", t, col("BearingForceYF")[k]);
            rec.push("forces/bearing_rear_y", t, col("BearingForceYR")[k]);
            rec.push("timing/spin_rpm", t, plant_emulator::process::to_rpm(w[k]));
        }
    }
    if let Some(c) = tables.get("TEL_CTL") {
        let col = |n: &str| c.col(n).unwrap_or(&[]);
        for k in c.t.partition_point(|&t| t < from)..c.t.partition_point(|&t| t < to) {
            let t = c.t[k];
            rec.push("tracking/reference", t, col("RefY")[k] * 1e6);
            rec.push("tracking/estimate", t, col("EstY")[k] * 1e6);
            rec.push("timing/compute_us", t, col("ComputeTime")[k] * 1e6);
            for j in 1..=8 {
                let n = format!("CurRef{j}");
                rec.push(&format!("currents/ref/coil{j}"), t, col(&n)[k]);
            }
        }
    }
    // Measured: the vertical probes as the controller receives them.
    for msg in SENSOR_POSITION_MSGS[..2].iter().copied() {
        if let Some(s) = tables.get(msg) {
            for (sig, path) in [
                ("PosFrontY", "tracking/probe_front_y"),
                ("PosRearY", "tracking/probe_rear_y"),
            ] {
                if let Some(c) = s.col(sig) {
                    let r = s.t.partition_point(|&t| t < from)..s.t.partition_point(|&t| t < to);
                    for (t, v) in s.t[r.clone()].iter().zip(&c[r]) {
                        rec.push(path, *t, v * 1e6);
                    }
                }
            }
        }
    }
    for msg in DUTY_MSGS {
        if let Some(s) = tables.get(msg) {
            for j in 1..=8 {
                if let Some(c) = s.col(&format!("Duty{j}")) {
                    let r = s.t.partition_point(|&t| t < from)..s.t.partition_point(|&t| t < to);
                    for (t, v) in s.t[r.clone()].iter().zip(&c[r]) {
                        rec.push(&format!("duties/coil{j}"), *t, *v);
                    }
                }
            }
        }
    }
    for msg in SENSOR_CURRENT_MSGS {
        if let Some(s) = tables.get(msg) {
            for j in 1..=8 {
                let n = format!("CoilCur{j}");
                if let Some(c) = s.col(&n) {
                    let r = s.t.partition_point(|&t| t < from)..s.t.partition_point(|&t| t < to);
                    for (t, v) in s.t[r.clone()].iter().zip(&c[r]) {
                        rec.push(&format!("currents/measured/coil{j}"), *t, *v);
                    }
                }
            }
        }
    }
}

/// The path of the edge tips near the bottom (|β − π| ≤ φ_l) in board coordinates while the
/// board feeds: (u in 0.1 mm, height above −R in µm), one strip per pass.
fn edge_path(
    tables: &BTreeMap<String, Table>,
    sc: &Scenario,
    spindle: &spindle::Spindle,
) -> Option<Vec<Vec<(f32, f32)>>> {
    let (start, feed) = sc.cut?;
    let p = tables.get("TEL_PLANT")?;
    let board = plant_emulator::workpiece::Board::new(spindle, feed / 60.0, start);
    let edges = plant_emulator::workpiece::Edges::new(&spindle.tool);
    let geom = sc.trajectory.geometry;
    let (ty, tz, phi) = (p.col("ToolY")?, p.col("ToolZ")?, p.col("SpinAngle")?);
    let mut strips: Vec<Vec<(f32, f32)>> = Vec::new();
    let mut open = false;
    for k in 0..p.t.len() {
        let t = p.t[k];
        if t < start {
            continue;
        }
        let mut near = false;
        for e in 0..edges.count() {
            let beta = edges.beta(e, phi[k]).rem_euclid(std::f64::consts::TAU);
            if (beta - std::f64::consts::PI).abs() <= geom.phi_l {
                let (y, z) = edges.tip(e, phi[k], ty[k], tz[k]);
                let u = board.u_of(z, t);
                if u >= 0.0 {
                    if !open {
                        strips.push(Vec::new());
                        open = true;
                    }
                    if let Some(s) = strips.last_mut() {
                        s.push(((u * 1e4) as f32, ((y + spindle.tool.radius) * 1e6) as f32));
                    }
                    near = true;
                }
            }
        }
        if !near {
            open = false;
        }
    }
    (!strips.is_empty()).then_some(strips)
}

/// The time series a report draws.
fn traces(
    tables: &BTreeMap<String, Table>,
    sc: &Scenario,
    surface: Option<(Vec<f64>, Vec<f64>)>,
    edge_path: Option<Vec<Vec<(f32, f32)>>>,
) -> Traces {
    let mut tr = Traces {
        surface,
        edge_path,
        ..Traces::default()
    };
    if let Some(p) = tables.get("TEL_PLANT") {
        let col = |n: &str| p.col(n).map(<[f64]>::to_vec).unwrap_or_default();
        tr.t = p.t.clone();
        tr.true_y = col("TrueY");
        tr.tool_y = col("ToolY");
        tr.spin_angle = col("SpinAngle");
        tr.spin_speed = col("SpinSpeed");
        tr.ideal_y = tr.spin_angle.iter().map(|&phi| ideal_y(sc, phi)).collect();
    }
    if let Some(c) = tables.get("TEL_CTL") {
        tr.t_ctl = c.t.clone();
        tr.ref_y = c.col("RefY").map(<[f64]>::to_vec).unwrap_or_default();
    }
    tr
}

#[cfg(test)]
mod hold_tests {
    use super::hold_point;

    #[test]
    fn the_plant_is_held_just_before_the_events_period() {
        for period in [250e-6, 1e-3] {
            for at in [0.0, 0.02, 0.35, 0.1234, 1.0, 2.000_1] {
                let (ack, last) = hold_point(at, period);
                // On the Uptime grid (1 ms).
                assert!((ack * 1e3 - (ack * 1e3).round()).abs() < 1e-9, "{ack}");
                // The plant runs periods starting at or before ack; the last of them starts
                // before the event and at most 1 ms plus a period before it.
                assert!(last <= ack + 1e-12);
                // Commands land at the start of period last + T: not after the event's period
                // (the first starting at or after `at`), at most 1 ms (+ T/2) before it.
                let event_period = (at / period - 1e-6).ceil().max(0.0) * period;
                let lands = last + period;
                assert!(lands <= event_period + 1e-12, "{at}: {lands}");
                if at >= 2e-3 {
                    assert!(
                        event_period - lands <= 1e-3 + 0.5 * period + 1e-12,
                        "{at}: {lands}"
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod bus_name_tests {
    use super::run_bus_name;
    use can_protocol::bus::local::{base_dir, max_name_len};
    use can_protocol::BusSpec;

    #[test]
    fn every_scenario_file_name_gives_a_valid_bus_name() {
        let long = "x".repeat(200);
        let max = max_name_len(&base_dir());
        assert_eq!(run_bus_name("my liftoff", 42, max), "hil-42-my-liftoff");
        assert_eq!(run_bus_name("lift:off", 42, max), "hil-42-lift-off");
        assert_eq!(run_bus_name("lévitation", 42, max), "hil-42-l-vitation");
        // 4194304: the ceiling of pid_max on 64-bit Linux, as many digits as a pid can have.
        for pid in [1, 42, 4_194_304] {
            for sc in ["my liftoff", "lift:off", long.as_str(), "", "../x", "a/b"] {
                for m in [max, 30] {
                    let name = run_bus_name(sc, pid, m);
                    assert!(name.len() <= m, "{name}: over {m}");
                    assert!(name.starts_with(&format!("hil-{pid}-")), "{name}");
                    let spec: BusSpec = format!("local:{name}").parse().unwrap();
                    assert_eq!(spec, BusSpec::Local(name));
                }
            }
        }
        assert_eq!(run_bus_name(&long, 42, max).len(), max);
    }
}
