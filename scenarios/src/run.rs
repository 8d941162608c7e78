//! Running a scenario: start `controller` and `plant-emulator` on a bus, join it as passive
//! recorder and host, play the timeline, stop everything cleanly, compute metrics, check,
//! and write the outputs (Rerun recording, candump log, metrics JSON, JUnit XML, summary).

mod capture;
mod children;
mod claim;
mod cores;
mod observe;
mod outputs;
mod pace;
mod replay;
mod start;

pub use children::bin_dir;
pub use observe::observe;
pub use outputs::{junit, summary, xml};
pub use pace::{hold_point, PACE};
pub use replay::{replay, RecorderCost};

use crate::dut::Dut;
use crate::evaluate::{read_surface, sensitivity_curve, CheckResult, RunData, SensitivityPoint};
use crate::record::{Recording, Sink};
use crate::scenario::{Process, Scenario};
use anyhow::Context;
use can_protocol::messages::{HbCtl, HbPlant, TelPlant};
use can_protocol::values::PlantState;
use can_protocol::{Bus, BusItem, BusOptions, BusSpec, Message};
use capture::{edge_path, run_recording, traces, Capture, FlushTiming, LogClock};
use children::{exited, Children};
use claim::{lock_out, refuse_another_run, run_bus, safe_name, sweep_killed_runs};
use cores::Layout;
use pace::Pacer;
use plant_emulator::process::Clock;
use start::{skipped, wait_for_controller, Heard, CONTROLLER_START};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How long the recorder sleeps when it has read everything: it reads the bus in batches of
/// about this much wall time (the plant runs on meanwhile, up to [`PACE`] ahead).
const RECORDER_BATCH: Duration = Duration::from_millis(1);

/// How long a run on a bus that may lose frames waits for the plant's telemetry at an event's
/// hold point before it takes that telemetry as lost (the plant waits there for the event's
/// acknowledgement; see `supervise`). A lockstep period takes under 2 ms of wall time even in
/// the emulated vcan VM.
const LOST_TELEMETRY: Duration = Duration::from_secs(2);

/// The recorder looks at its wall-clock watches once per this many frames (and whenever no
/// frame is queued).
const CLOCK_EVERY: u32 = 32;

/// Options of one run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Bus (default: a fresh `local:` name).
    pub bus: Option<BusSpec>,
    /// Clock override.
    pub clock: Option<Clock>,
    /// Output directory.
    pub out: PathBuf,
    /// Stream to a viewer spawned for the run instead of writing `run.rrd`.
    pub spawn: bool,
    /// Stream to a running viewer or Rerun gRPC server at this URL instead of writing
    /// `run.rrd` (wins over `spawn`).
    pub connect: Option<String>,
    /// Print a progress line.
    pub progress: bool,
    /// Place the run's processes on the cores (`run::cores`) when it is a lockstep run on
    /// `local:` writing `run.rrd`, this process may use exactly two cores, and nothing else of
    /// ours runs beside it (one run at a time); otherwise the scheduler places them.
    pub pin_cores: bool,
    /// The device under test: which controller answers the plant (docs/dut.md).
    pub dut: Dut,
    /// How long a foreign controller (`--dut CMD`, `--dut external`) has to send its first
    /// heartbeat before the run ends without starting the plant.
    pub dut_timeout: Duration,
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
    /// No controller came on the bus (a foreign one's first heartbeat did not come in time):
    /// the plant was never started.
    NoController(String),
    /// The scenario cannot be run with this device under test (why): nothing was started.
    Skipped(String),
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
            RunEnd::Failed(why) | RunEnd::NoController(why) => f.write_str(why),
            RunEnd::Skipped(why) => write!(f, "skipped: {why}"),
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
    /// The device under test (`builtin`, `external` or the command template).
    pub dut: String,
    /// Bus used.
    pub bus: String,
    /// Simulated time reached, s.
    pub sim_time_s: f64,
    /// Wall time, s.
    pub wall_time_s: f64,
    /// Simulated / wall.
    pub real_time_factor: f64,
    /// Where the run's processes ran, when it placed them (`run::cores`; `null` when the
    /// scheduler did): this machine's, not the run's, so it is not compared between runs.
    pub cores: Option<String>,
    /// CPU time of the runner process (all its threads) during the run loop, s: wall-clock
    /// driven, so kept out of metrics.json. It is this run's only when the process runs one
    /// at a time, as `hil bench` does (which prints it); `hil run -j N` runs share it.
    #[serde(skip)]
    pub loop_cpu_s: f64,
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

/// Run one scenario: join the bus, start the controller and the plant, play the timeline
/// while recording, stop everything, then evaluate and write the outputs.
pub async fn run(sc: &Scenario, opts: &RunOptions) -> anyhow::Result<RunOutcome> {
    let out = &opts.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let _lock = lock_out(out)?;
    outputs::remove_earlier(out);
    if let (false, Some((what, at))) = (opts.dut.started_by_runner(), sc.controller_process_event())
    {
        let why = format!(
            "its timeline {what} the controller at {at} s, which the runner cannot do to an \
             external controller"
        );
        return skipped(sc, opts, why);
    }
    sweep_killed_runs();
    let bus = run_bus(sc, opts)?;
    let clock = opts.clock.unwrap_or(sc.clock);
    // A scenario that needs the real-time clock is measured against this machine first; where
    // the machine cannot hold its rate it is skipped, saying why: none of its checks could
    // mean anything (its safety checks included).
    if let (true, Clock::Realtime) = (sc.needs_realtime, clock) {
        let c = crate::doctor::check_rate_normal(sc.profile, Duration::from_millis(500));
        let watchdog = sc
            .watchdog_periods
            .unwrap_or(plant_emulator::process::DEFAULT_WATCHDOG_PERIODS);
        if let Err(why) = c.verdict(watchdog) {
            let why = format!(
                "this machine cannot hold {:.0} Hz in real time: {why} (hil doctor)",
                sc.profile.rate_hz()
            );
            return skipped(sc, opts, why);
        }
    }
    let plant_spindle = sc.plant_spindle()?;
    // The recorder takes every frame after what caused it, whatever the cores' clocks say.
    let host_opts = BusOptions {
        causal_order: true,
        ..BusOptions::default()
    };
    let mut host = Bus::open(&bus, host_opts)
        .await
        .with_context(|| format!("joining {bus}"))?;
    if opts.bus.is_some() && matches!(bus, BusSpec::Local(_) | BusSpec::LocalSock(_)) {
        refuse_another_run(&mut host, &bus, opts.dut == Dut::External).await?;
    }
    let rrd = out.join("run.rrd");
    let sink = match (&opts.connect, opts.spawn) {
        (Some(url), _) => Sink::Connect(url.clone()),
        (None, true) => Sink::Spawn,
        (None, false) => Sink::File(&rrd),
    };
    // Before the recording and the children start: they inherit the recorder's core.
    // Only the built-in controller is placed: a foreign one's processes are its own.
    let layout = (opts.pin_cores
        && opts.dut.is_builtin()
        && clock == Clock::Lockstep
        && matches!(bus, BusSpec::Local(_))
        && matches!(sink, Sink::File(_)))
    .then(Layout::take)
    .flatten();
    let rec = run_recording(sc, sink)?;
    // In lockstep bus.log is stamped in simulated time and names the scenario as its
    // interface (what two runs of it have in common); in real time, the transport's stamps
    // and the bus's name.
    let log_clock = match clock {
        Clock::Lockstep => LogClock::Simulated(safe_name(&sc.name)),
        Clock::Realtime => LogClock::Transport(bus.iface_name().to_string()),
    };
    let mut cap = Capture::new(sc, log_clock, FlushTiming::Wall, out, rec)?;

    let mut kids = Children::for_run(sc, &bus, out, clock, &opts.dut, opts.dut_timeout)?;
    if let Some(l) = layout {
        kids.place(l);
    }
    // Lockstep on `local:` loses no frame: the start is a handshake of frames, not of
    // wall-clock repeats. The controller is on the bus (its first heartbeat is in) before the
    // plant starts, so the plant's announcement reaches it and the runner, and each answers it
    // once: two runs log the same start.
    // (`local-sock:` drops a frame when a socket buffer is full: not lossless.)
    let lossless = clock == Clock::Lockstep && matches!(bus, BusSpec::Local(_));
    // A foreign controller is waited for on every bus: it may never come (an ECU not
    // powered, a program that fails to join), and then no plant is started. One already on
    // the bus (`external`) may say nothing until a plant asks (HB_PLANT WaitingForController):
    // its plant starts at once, and `supervise` waits for its first HB_CTL.
    let mut no_controller = None;
    if let Err(e) = kids.spawn(Process::Controller) {
        if opts.dut.is_builtin() {
            return Err(e);
        }
        no_controller = Some(format!("{e:#}"));
    }
    let mut interrupted = false;
    if no_controller.is_none() && matches!(opts.dut, Dut::Command { .. }) {
        match wait_for_controller(&mut host, &mut kids, &mut cap, opts.dut_timeout).await? {
            Heard::Heartbeat => {}
            Heard::Interrupted => interrupted = true,
            Heard::Exited(s) => {
                no_controller = Some(format!(
                    "{} exited with {s} before its first HB_CTL (controller.stderr.log)",
                    opts.dut.describe()
                ))
            }
            Heard::Nothing => {
                no_controller = Some(format!(
                    "{} sent no HB_CTL within {} s on {bus} (docs/dut.md, start-up; --dut-timeout)",
                    opts.dut.describe(),
                    opts.dut_timeout.as_secs_f64()
                ))
            }
        }
    } else if lossless && opts.dut.is_builtin() {
        wait_for_controller(&mut host, &mut kids, &mut cap, CONTROLLER_START).await?;
    }
    let wall0 = Instant::now();
    let cpu0 = crate::speed::cpu_times().0;
    let mut pacer = Pacer::new(sc, &plant_spindle, lossless);
    let end = match no_controller {
        Some(why) => {
            cap.log_event(why.clone(), "ERROR");
            RunEnd::NoController(why)
        }
        None if interrupted => RunEnd::Interrupted,
        None => {
            kids.spawn(Process::Plant)?;
            supervise(sc, opts, &mut host, &mut kids, &mut cap, &mut pacer, wall0).await?
        }
    };
    let wall = wall0.elapsed().as_secs_f64();
    let loop_cpu = crate::speed::cpu_times().0 - cpu0;
    if opts.progress {
        eprintln!();
    }
    // Stop: release the plant's pacing, stop the controller, wait for the plant.
    pacer.release(&mut host).await;
    log_sent(&mut pacer, &mut cap)?;
    let ctl_status = kids.terminate(Process::Controller);
    let plant_status = kids.terminate(Process::Plant);
    cap.close(&mut host, sc, &end)?;
    // A run that reached its end with a child that failed is named by that child's failure
    // (metrics.json `end`, the JUnit "run completes" case, the summary), not "plant finished".
    let end = match (plant_status, ctl_status) {
        _ if end != RunEnd::PlantFinished => end,
        (Some(s), _) if !s.success() => RunEnd::Failed(exited("plant", Process::Plant, s)),
        (_, Some(s)) if !s.success() && !kids.killed(Process::Controller) => {
            RunEnd::Failed(exited(&opts.dut.describe(), Process::Controller, s))
        }
        _ => end,
    };
    drop(host);
    // A child the timeline killed (or that crashed) left its files; the runner, the last node,
    // removes its own bus once every node on it is dead.
    if let (BusSpec::Local(name), None) = (&bus, &opts.bus) {
        can_protocol::bus::local::sweep_dead_buses(&can_protocol::bus::local::base_dir(), |n| {
            n == name
        });
    }
    // The processes are gone: the recorder's thread gets its cores back and the claim is free.
    kids.unplace();
    let ran = Ran {
        bus: bus.to_string(),
        wall,
        cores: kids.cores(),
        dut: opts.dut.clone(),
    };
    let mut o = finish(sc, out, &plant_spindle, cap, end, ran)?;
    o.loop_cpu_s = loop_cpu;
    Ok(o)
}

/// Watch the children, pace the plant and record every frame until the run ends; returns how.
async fn supervise(
    sc: &Scenario,
    opts: &RunOptions,
    host: &mut Bus,
    kids: &mut Children,
    cap: &mut Capture,
    pacer: &mut Pacer,
    wall0: Instant,
) -> anyhow::Result<RunEnd> {
    // Children are looked at this often (each look is a system call per child).
    let mut kids_seen = Instant::now() - Duration::from_secs(1);
    // The first look at the cores at once: it starts the first watch's window.
    let mut cores_seen = Instant::now() - cores::WATCH_EVERY;
    let mut last_progress = Instant::now();
    let mut sim_moved = (0.0f64, Instant::now());
    // An external controller has not been heard yet (its plant asks for it: see `run`).
    let mut unheard = opts.dut == Dut::External;
    // The plant exited: how the run ended, once what it sent before is all recorded (a
    // recorder behind by up to PACE would otherwise lose the end of the run).
    let mut plant_gone: Option<RunEnd> = None;
    let mut quiet = false;
    // Frames taken since the clocks were last looked at.
    let mut unclocked = 0u32;
    loop {
        if can_protocol::shell::stop_requested() {
            return Ok(RunEnd::Interrupted);
        }
        if kids.killed(Process::Plant) {
            // The timeline killed the plant: nothing simulates any more.
            return Ok(RunEnd::PlantKilled { at: cap.sim });
        }
        // The wall-clock watches (a stall, the children, the heartbeat) once per CLOCK_EVERY
        // frames and whenever the queue ran dry: a clock read costs about as much as
        // recording a frame, and a batch of frames takes well under a millisecond.
        if unclocked == 0 {
            let now = Instant::now();
            if unheard && now - wall0 > opts.dut_timeout {
                return Ok(RunEnd::NoController(format!(
                    "{} sent no HB_CTL within {} s on {} in answer to the plant's \
                     WaitingForController (docs/dut.md, start-up; --dut-timeout)",
                    opts.dut.describe(),
                    opts.dut_timeout.as_secs_f64(),
                    host.spec()
                )));
            }
            if cap.sim != sim_moved.0 {
                sim_moved = (cap.sim, now);
            } else if now - sim_moved.1 > Duration::from_secs(20) {
                let why = format!("stalled: simulated time stuck at {:.4} s for 20 s", cap.sim);
                return Ok(RunEnd::Failed(why));
            } else if now - sim_moved.1 > LOST_TELEMETRY {
                // On a bus that may lose frames (SocketCAN, `local-sock:`), the plant's
                // telemetry of the period its hold ends in may be lost: the plant then waits
                // for the event's acknowledgement, and the runner for that telemetry. Seen
                // once in the vcan VM (stuck at 0.0172 s before the first event, at 0.02 s).
                if let Some(last) = pacer.lost_hold(cap.sim) {
                    tracing::warn!(
                        "no plant telemetry for {} s at t = {:.4} s, the plant held for the \
                         event at its hold point: taken as lost on this bus, the event goes ahead",
                        LOST_TELEMETRY.as_secs(),
                        cap.sim
                    );
                    pacer.telemetry(host, kids, &mut cap.events, last).await?;
                    log_sent(pacer, cap)?;
                    sim_moved = (cap.sim, now);
                }
            }
            if now - kids_seen >= Duration::from_millis(2) {
                kids_seen = now;
                if let Some(end) = watch_children(kids, cap, &mut plant_gone) {
                    return Ok(end);
                }
            }
            if kids.placed() && now - cores_seen >= cores::WATCH_EVERY {
                cores_seen = now;
                kids.watch_layout(cap.sim);
            }
            // Heartbeat with the acknowledged time (pacing), also while waiting for the start.
            pacer.keep_alive(host, cap.started).await?;
            log_sent(pacer, cap)?;
        }
        unclocked = (unclocked + 1) % CLOCK_EVERY;
        if unclocked == 0 && !kids.placed() {
            // A batch is long work beside a spinning plant or controller: give the core to
            // whichever waits on it between every CLOCK_EVERY frames (the critical path
            // waits for at most that many frames' work, not a scheduler slice). Under a
            // layout the recorder has its core to itself during a batch.
            std::thread::yield_now();
        }
        let Some(item) = host.try_recv()? else {
            unclocked = 0;
            match &plant_gone {
                // The plant is gone and its frames are in: what is left can only be queued,
                // but the controller's answer to its last frames may still be on its way: the
                // run ends after one batch time without a frame.
                Some(RunEnd::PlantFinished) if quiet => return Ok(plant_end(sc, cap.sim)),
                Some(e) if quiet => return Ok(e.clone()),
                // Frames held for their causes are not quiet (they come within the margin and
                // the next look at the sockets).
                Some(_) => quiet = !host.held(),
                None if wall0.elapsed() > Duration::from_secs(30) && !cap.started => {
                    return Ok(RunEnd::Failed("the plant never started".into()));
                }
                None => {}
            }
            // Nothing queued: look again after RECORDER_BATCH. The recorder reads in batches,
            // never woken per frame (a wake-up costs more than a frame). Under a layout the
            // batch is over: the pair has a core each until the next.
            if kids.placed() && plant_gone.is_none() {
                kids.batch_ends();
                tokio::time::sleep(cores::BATCH_GAP).await;
            } else {
                tokio::time::sleep(RECORDER_BATCH).await;
            }
            continue;
        };
        quiet = false;
        kids.batch_begins();
        let r = match item {
            BusItem::Frame(r) => r,
            BusItem::Event(e) => {
                cap.bus_event(e);
                continue;
            }
        };
        let Some((m, v)) = cap.frame(&r)? else {
            continue;
        };
        match m.name.as_str() {
            HbCtl::NAME => {
                unheard = false;
                pacer.controller_heartbeat(host, cap.sim).await?;
                log_sent(pacer, cap)?;
                cap.controller_state(m, &v);
            }
            HbPlant::NAME => match PlantState::from_value(v[HbPlant::STATE.index]) {
                Some(PlantState::Stopping) if cap.started => return Ok(plant_end(sc, cap.sim)),
                Some(PlantState::WaitingForController) if !cap.started => {
                    pacer.plant_waiting(host).await?;
                    log_sent(pacer, cap)?;
                }
                _ => {}
            },
            TelPlant::NAME => {
                pacer
                    .telemetry(host, kids, &mut cap.events, cap.sim)
                    .await?;
                log_sent(pacer, cap)?;
                cap.periodic(sc)?;
                if opts.progress && last_progress.elapsed() > Duration::from_millis(500) {
                    last_progress = Instant::now();
                    progress_line(sc, cap, wall0);
                }
            }
            _ => {}
        }
    }
}

/// The runner's frames since the last look into `bus.log`, where they were decided.
fn log_sent(pacer: &mut Pacer, cap: &mut Capture) -> anyhow::Result<()> {
    for f in pacer.take_sent() {
        cap.own_frame(&f)?;
    }
    Ok(())
}

/// How a plant that stopped on its own ended the run: finished when its last period is the
/// scenario's last (the recorder has seen it), else stopped early — by a signal sent to it
/// (`kill -INT`), which it answers like its end: that is the run's failure, not its end.
fn plant_end(sc: &Scenario, sim: f64) -> RunEnd {
    let period = sc.profile.period();
    if sim + 1.5 * period >= sc.duration {
        RunEnd::PlantFinished
    } else {
        RunEnd::Failed(format!(
            "plant stopped at t = {sim:.4} s, before the end ({} s): it was stopped from outside \
             (plant.json's \"end\" says how; plant.stderr.log)",
            sc.duration
        ))
    }
}

/// One look at the children: a plant that exited is noted in `plant_gone` (the run ends once
/// its frames are in); a controller that died on its own ends the run now.
fn watch_children(
    kids: &mut Children,
    cap: &mut Capture,
    plant_gone: &mut Option<RunEnd>,
) -> Option<RunEnd> {
    if plant_gone.is_none() {
        if let Some(s) = kids.died(Process::Plant) {
            *plant_gone = Some(if s.success() {
                // Judged once its frames are in (`plant_end`).
                RunEnd::PlantFinished
            } else {
                RunEnd::Failed(exited("plant", Process::Plant, s))
            });
        }
    }
    if plant_gone.is_none() && !kids.killed(Process::Controller) {
        if let Some(s) = kids.died(Process::Controller) {
            // Not the timeline's doing: the run is over (a plant still waiting for its
            // controller would wait forever), and the crash is its end.
            cap.log_event(format!("controller exited with {s}"), "ERROR");
            return Some(RunEnd::Failed(exited(
                &kids.controller_name(),
                Process::Controller,
                s,
            )));
        }
    }
    None
}

/// The progress line: simulated time, the controller's last state, the speed.
fn progress_line(sc: &Scenario, cap: &Capture, wall0: Instant) {
    let wall = wall0.elapsed().as_secs_f64();
    eprint!(
        "\r{}: t = {:.2}/{:.2} s  {}  {:.1}× real time   ",
        sc.name,
        cap.sim,
        sc.duration,
        cap.events
            .iter()
            .rev()
            .find(|e| e.text.starts_with("controller"))
            .map_or("", |e| e.text.as_str()),
        cap.sim / wall.max(1e-9)
    );
}

/// What a run's outcome takes from the run beside its capture.
struct Ran {
    /// The bus, as `metrics.json` names it.
    bus: String,
    /// The run loop's wall time, s.
    wall: f64,
    /// Where the processes ran (`Children::cores`).
    cores: Option<String>,
    /// The device under test.
    dut: Dut,
}

/// After the processes are gone: the static parts of the recording, the metrics and checks,
/// and the outputs (`metrics.json`, `junit.xml`, `sensitivity.csv`).
fn finish(
    sc: &Scenario,
    out: &Path,
    plant_spindle: &spindle::Spindle,
    mut cap: Capture,
    end: RunEnd,
    ran: Ran,
) -> anyhow::Result<RunOutcome> {
    let Ran {
        bus,
        wall,
        cores,
        dut,
    } = ran;
    let read_json = |name: &str| -> serde_json::Value {
        std::fs::read_to_string(out.join(name))
            .ok()
            .and_then(|s| serde_json::from_str(&s).ok())
            .unwrap_or(serde_json::Value::Null)
    };
    let plant_report = read_json("plant.json");
    // The built-in controller's report is the run's; a foreign one's, if it writes one, is in
    // its own directory; an external controller's is nowhere the runner knows.
    let controller_report = match &dut {
        Dut::Builtin => read_json("controller.json"),
        Dut::Command { .. } => read_json("dut/controller.json"),
        Dut::External => serde_json::Value::Null,
    };
    let surface = read_surface(&out.join("surface.csv"));
    let (path, reach) = edge_path(&cap.tables, sc, plant_spindle).unzip();
    record_surface(
        &mut cap.rec,
        sc,
        surface.as_ref(),
        path.clone(),
        reach.as_deref(),
    )?;
    cap.rec.flush(&cap.events)?;
    cap.rec.finish()?;

    let sensitivity = sc
        .sensitivity
        .as_ref()
        .map(|sw| sensitivity_curve(&cap.tables, sw))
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
        spindle: plant_spindle,
        tables: &cap.tables,
        surface: surface.as_ref(),
        plant: &plant_report,
        controller: &controller_report,
        missed: cap.missed,
        control_frames: &cap.control_frames,
        foreign: !dut.is_builtin(),
    };
    let metrics_all = data.run_wide(sc.duration);
    // A run whose plant never started has nothing to check: every check fails unevaluated.
    let checks: Vec<CheckResult> = match end {
        RunEnd::NoController(_) => sc.checks.iter().map(CheckResult::unevaluated).collect(),
        _ => sc.checks.iter().map(|c| data.check(c)).collect(),
    };
    let pass = end.planned() && checks.iter().all(CheckResult::counts);
    let outcome = RunOutcome {
        scenario: sc.name.clone(),
        description: sc.description.clone(),
        dut: dut.to_string(),
        bus,
        sim_time_s: cap.sim,
        wall_time_s: wall,
        cores,
        real_time_factor: cap.sim / wall.max(1e-9),
        loop_cpu_s: 0.0,
        metrics: metrics_all,
        checks,
        frames: cap.frames,
        end,
        pass,
        sensitivity,
        traces: traces(&cap.tables, sc, surface, path),
    };
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&outcome)?,
    )?;
    std::fs::write(out.join("junit.xml"), junit(&outcome))?;
    Ok(outcome)
}

/// Snapshots of the generated surface in the recording over a cut: enough that scrubbing the
/// time shows it grow, few enough to keep the file small.
const SURFACE_SNAPSHOTS: usize = 50;

/// The generated surface and the edge tips' path in the recording. The surface is logged as
/// it is cut: at [`SURFACE_SNAPSHOTS`] times over the cut, the part the tips have reached by
/// then (`reach`, from [`edge_path`]), so the viewer shows it growing under the time cursor
/// and whole at the end; the edge path is static.
fn record_surface(
    rec: &mut Recording,
    sc: &Scenario,
    surface: Option<&(Vec<f64>, Vec<f64>)>,
    path: Option<Vec<Vec<(f32, f32)>>>,
    reach: Option<&[(f64, f64)]>,
) -> anyhow::Result<()> {
    let radius = sc.trajectory.geometry.radius;
    if let Some((u, h)) = surface {
        // The cut part, height above the centred tool's lowest tip (−R), x in 0.1 mm.
        let top = h.first().copied().unwrap_or(0.0);
        let last = h.iter().rposition(|&v| v < top - 1e-9).unwrap_or(0);
        let pts: Vec<(f32, f32)> = u[..=last]
            .iter()
            .zip(&h[..=last])
            .step_by(2)
            .map(|(&u, &h)| ((u * 1e4) as f32, ((h + radius) * 1e6) as f32))
            .collect();
        const ORANGE: [u8; 3] = [230, 160, 40];
        match reach.filter(|r| r.len() >= 2) {
            Some(r) => {
                let (t0, t1) = (r[0].0, r[r.len() - 1].0);
                for j in 1..=SURFACE_SNAPSHOTS {
                    let t = t0 + (t1 - t0) * j as f64 / SURFACE_SNAPSHOTS as f64;
                    // How far the tips had reached by t, in the recording's 0.1 mm.
                    let k = r.partition_point(|p| p.0 <= t).max(1);
                    let u_max = (r[k - 1].1 * 1e4) as f32;
                    let n = pts.partition_point(|p| p.0 <= u_max);
                    rec.line_at("surface/generated", t, vec![pts[..n].to_vec()], ORANGE)?;
                }
                // Whole from the end of the cut on (the last snapshot may miss the rounding).
                rec.line_at("surface/generated", t1, vec![pts], ORANGE)?;
            }
            None => rec.static_line("surface/generated", vec![pts], ORANGE)?,
        }
    }
    if let Some(strips) = path {
        rec.static_line("surface/edge_tips", strips, [80, 160, 255])?;
    }
    Ok(())
}
