//! `plant-emulator`: the simulated spindle, drives and sensors on a CAN bus.

use anyhow::Context;
use can_protocol::BusSpec;
use clap::Parser;
use plant_emulator::faults::Fault;
use plant_emulator::process::{
    self, initial_speed, load_plant_file, Clock, CutSchedule, PlantConfig,
};
use spindle::Spindle;
use std::path::PathBuf;
use std::time::Duration;

/// The plant emulator of amb-hil: rotor, magnets, coils, bridges, sensors, backup bearings
/// and workpiece, as the time master of a CAN bus.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    /// Plant TOML file (bus, profile, clock, seed, spindle, duration, cut, [[fault]]); the
    /// options below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Bus: local:NAME or socketcan:IFACE.
    #[arg(long)]
    bus: Option<BusSpec>,
    /// Bus profile: fd (4 kHz) or classic (1 kHz).
    #[arg(long)]
    profile: Option<can_protocol::Profile>,
    /// Clock: lockstep (virtual time, deterministic) or realtime.
    #[arg(long)]
    clock: Option<Clock>,
    /// Seed of every random draw (noise, faults).
    #[arg(long)]
    seed: Option<u64>,
    /// Spindle description (TOML); default: the nominal lab spindle.
    #[arg(long)]
    spindle: Option<PathBuf>,
    /// A setting on top of the spindle file, KEY=VALUE (repeatable), e.g.
    /// --spindle-set rotor.mass_kg=12.
    #[arg(long = "spindle-set", value_name = "KEY=VALUE")]
    spindle_settings: Vec<spindle::file::Setting>,
    /// Simulated duration in seconds (default: until stopped).
    #[arg(long)]
    duration: Option<f64>,
    /// Fault: CLASS[:TARGET[:PARAM]]@START[+DURATION], e.g. sensor_stuck:front_y@0.5+0.1
    /// (repeatable).
    #[arg(long = "fault")]
    faults: Vec<Fault>,
    /// Stepped-sine excitation of probe signals for the ISO 14839-3 sensitivity:
    /// PROBE[+PROBE…]:AMPLITUDE_UM:F_MIN_HZ:F_MAX_HZ:POINTS@START_S,
    /// e.g. front_y+rear_y:2:10:1500:24@0.5.
    #[arg(long)]
    sweep: Option<plant_emulator::sweep::SweepSpec>,
    /// Start feeding the board at this simulated time, s.
    #[arg(long)]
    cut_at: Option<f64>,
    /// Feed of the board, m/min (default 0.785: f_z = L with two edges at 100 rpm).
    #[arg(long, default_value_t = 0.785)]
    feed_m_per_min: f64,
    /// Initial spin setpoint, rpm.
    #[arg(long)]
    speed_rpm: Option<f64>,
    /// Periods without a valid duty set before the bridges switch off.
    #[arg(long)]
    watchdog_periods: Option<u32>,
    /// Modeled controller compute time in lockstep, µs.
    #[arg(long)]
    compute_time_us: Option<f64>,
    /// Send truth telemetry every N periods (0: never).
    #[arg(long)]
    telemetry_every: Option<u32>,
    /// Lockstep: wall-clock wait for a missing duty set, ms.
    #[arg(long, default_value_t = 200)]
    lockstep_timeout_ms: u64,
    /// Lockstep: the wall time, in all, that waits for missing duty sets may take, ms; then
    /// the plant runs on without waiting for the controller (a controller that skips periods
    /// cannot stall the run). Default: no bound.
    #[arg(long)]
    lockstep_budget_ms: Option<u64>,
    /// Speak a foreign drive's frame layout instead of amb.dbc's control frames: a layout
    /// file (its DBC and signal mapping, e.g. plant-emulator/examples/drive-b/layout.toml).
    #[arg(long, value_name = "FILE")]
    layout: Option<PathBuf>,
    /// Lockstep: integrate each period only once its duty set is in, not up to the set's
    /// earliest arrival while the controller computes it (slower, the same results: for
    /// checking that). Also set by the environment variable AMB_PLANT_INTEGRATE_AFTER_REPLY
    /// (any value), which reaches a plant that `hil` starts.
    #[arg(long)]
    integrate_after_reply: bool,
    /// Wall-clock wait for the controller's heartbeat before starting, s.
    #[arg(long, default_value_t = 10.0)]
    wait_controller: f64,
    /// Wait for the host's heartbeat (HB_HOST) before starting.
    #[arg(long)]
    wait_host: bool,
    /// Lockstep: never run ahead of the simulated time the host acknowledges in HB_HOST
    /// (Uptime); the runner uses this so its record is complete.
    #[arg(long)]
    pace_host: bool,
    /// Log every frame sent and received, candump -L format (virtual time in lockstep).
    #[arg(long)]
    candump: Option<PathBuf>,
    /// Write the generated surface (CSV) at the end.
    #[arg(long)]
    surface_out: Option<PathBuf>,
    /// Write the run report (JSON) at the end.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Real time: SCHED_FIFO, a fixed core, locked memory for the period thread.
    #[command(flatten)]
    rt: can_protocol::rt::RtArgs,
}

fn main() -> std::process::ExitCode {
    // A user error prints as one line, never with a backtrace (see shell::run_main).
    can_protocol::shell::run_main(try_main)
}

fn try_main() -> anyhow::Result<()> {
    // First: a stop signal from now on (even while the configuration loads) ends the run
    // cleanly with its report, never by the default action of the signal.
    can_protocol::shell::install_stop_handlers();
    can_protocol::shell::init_logging();
    let cli = Cli::parse();
    let default_bus: BusSpec = "local:amb".parse().map_err(anyhow::Error::msg)?;
    let mut cfg = match &cli.config {
        Some(p) => load_plant_file(p, cli.bus.clone().unwrap_or(default_bus))?,
        None => PlantConfig::new(cli.bus.clone().unwrap_or(default_bus), Spindle::nominal()),
    };
    if let Some(b) = cli.bus {
        cfg.bus = b;
    }
    if cli.spindle.is_some() || !cli.spindle_settings.is_empty() {
        cfg.spindle = Spindle::load(cli.spindle.as_deref(), &cli.spindle_settings)?;
    }
    if let Some(p) = cli.profile {
        cfg.profile = p;
    }
    if let Some(c) = cli.clock {
        cfg.clock = c;
    }
    if let Some(s) = cli.seed {
        cfg.seed = s;
    }
    if let Some(d) = cli.duration {
        anyhow::ensure!(d.is_finite() && d > 0.0, "--duration must be > 0, got {d}");
        cfg.duration = Some(d);
    }
    cfg.faults.extend(cli.faults);
    cfg.sweep = cli.sweep;
    if let Some(t) = cli.cut_at {
        cfg.cut = Some(
            CutSchedule::checked(t, cli.feed_m_per_min, None)
                .map_err(|e| anyhow::anyhow!("--cut-at / --feed-m-per-min: {e}"))?,
        );
    }
    if let Some(r) = cli.speed_rpm {
        cfg.speed = initial_speed(r).map_err(|e| anyhow::anyhow!("--speed-rpm: {e}"))?;
    }
    if let Some(n) = cli.watchdog_periods {
        anyhow::ensure!(n >= 1, "--watchdog-periods must be ≥ 1");
        cfg.watchdog_periods = n;
    }
    if let Some(c) = cli.compute_time_us {
        anyhow::ensure!(c.is_finite() && c >= 0.0, "--compute-time-us must be ≥ 0");
        cfg.compute_time = c * 1e-6;
    }
    if let Some(n) = cli.telemetry_every {
        cfg.telemetry_every = n;
    }
    cfg.lockstep_timeout = Duration::from_millis(cli.lockstep_timeout_ms);
    cfg.lockstep_budget = cli.lockstep_budget_ms.map(Duration::from_millis);
    if let Some(l) = &cli.layout {
        // Checked before the bus is joined: a bad file is an error naming it.
        plant_emulator::process::load_layout(l)?;
        cfg.layout = Some(l.clone());
    }
    cfg.integrate_ahead = !(cli.integrate_after_reply
        || std::env::var_os("AMB_PLANT_INTEGRATE_AFTER_REPLY").is_some());
    anyhow::ensure!(
        cli.wait_controller.is_finite() && cli.wait_controller >= 0.0,
        "--wait-controller must be ≥ 0"
    );
    cfg.wait_controller = Duration::from_secs_f64(cli.wait_controller);
    cfg.wait_host = cli.wait_host || cli.pace_host;
    cfg.pace_host = cli.pace_host;
    cfg.candump = cli.candump;
    cfg.surface_out = cli.surface_out;
    cfg.report = cli.report;
    let clock = cfg.clock;
    let rt = cli.rt;
    anyhow::ensure!(
        !rt.any() || clock == Clock::Realtime,
        "{} needs --clock realtime",
        if rt.rt_priority.is_some() {
            "--rt-priority"
        } else {
            "--cpu"
        }
    );
    let report = match clock {
        // The real-time loop gets a dedicated thread with its own single-threaded runtime.
        Clock::Realtime => std::thread::Builder::new()
            .name("plant-rt".into())
            .spawn(move || {
                rt.apply()?;
                tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .context("tokio runtime")?
                    .block_on(process::run(cfg))
            })
            .context("spawning the real-time thread")?
            .join()
            .map_err(|_| anyhow::anyhow!("the real-time thread panicked"))??,
        Clock::Lockstep => tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("tokio runtime")?
            .block_on(process::run(cfg))?,
    };
    eprintln!(
        "plant: {} periods ({:.3} s simulated) in {:.3} s wall: {:.2}× real time; {} duty sets, \
         {} missed, {} watchdog trips, {} touchdowns; rejected: {} bad CRC, {} malformed, {} \
         repeated; jitter max {:.1} µs p99 {:.1} µs, {} overruns; end: {}",
        report.cycles,
        report.sim_time_s,
        report.wall_time_s,
        report.real_time_factor,
        report.duty_sets,
        report.missed_commands,
        report.watchdog_trips,
        report.touchdowns,
        report.rejected.bad_crc,
        report.rejected.malformed,
        report.rejected.repeated,
        report.jitter_max_s * 1e6,
        report.jitter_p99_s * 1e6,
        report.overruns,
        report.end
    );
    Ok(())
}
