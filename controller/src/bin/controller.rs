//! `controller`: the flatness-based cascade on a CAN bus, against the emulator or real drives.

use anyhow::Context;
use can_protocol::BusSpec;
use clap::Parser;
use controller::config::ControllerConfig;
use controller::process;
use std::path::PathBuf;

/// The controller of amb-hil. Event-driven on sensor sets: one duty set per complete, valid
/// sensor set; host commands (HOST_MODE/TRAJ/COMP); state changes in HB_CTL; internals in
/// TEL_CTL.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    /// Controller TOML (bus, profile, DBC and mapping, tuning, trajectory, limits); default:
    /// the built-in configuration (controller/controller.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Bus, overriding the file: local:NAME or socketcan:IFACE.
    #[arg(long)]
    bus: Option<BusSpec>,
    /// Bus profile, overriding the file: fd or classic.
    #[arg(long)]
    profile: Option<can_protocol::Profile>,
    /// Nominal spindle file, overriding the configuration's.
    #[arg(long)]
    spindle: Option<PathBuf>,
    /// A setting on top of the configuration file, KEY=VALUE with a dotted key, e.g.
    /// `--set trajectory.shape=windowed --set tuning.fd.k1=4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    settings: Vec<spindle::file::Setting>,
    /// Write the run report (JSON) at the end.
    #[arg(long)]
    report: Option<PathBuf>,
    /// On a `local:` bus, spin this long for the next sensor set before sleeping (lockstep
    /// runs, where it comes within the plant's compute time); 0 sleeps at once.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=1_000_000))]
    bus_spin_us: u32,
    /// Report this compute time in TEL_CTL, µs, instead of the measured one (lockstep runs:
    /// the plant's modelled compute time, so that two runs' logs are identical); the report's
    /// compute-time figures stay measured.
    #[arg(long, value_parser = telemetry_compute_time_us)]
    telemetry_compute_time_us: Option<f64>,
    /// Real time: SCHED_FIFO, a fixed core and locked memory for the control loop.
    #[command(flatten)]
    rt: can_protocol::rt::RtArgs,
}

/// A compute time TEL_CTL.ComputeTime can carry, µs.
fn telemetry_compute_time_us(s: &str) -> Result<f64, can_protocol::error::BadValue> {
    use can_protocol::{messages::TelCtl, Message};
    let (lo, hi) = TelCtl::range(TelCtl::COMPUTE_TIME);
    match s.parse::<f64>() {
        Ok(us) if us.is_finite() && (lo..=hi).contains(&(us * 1e-6)) => Ok(us),
        _ => Err(can_protocol::error::BadValue::new(
            "compute time",
            s,
            format!(
                "not a number of µs that TEL_CTL.ComputeTime carries ({} to {} µs)",
                lo * 1e6,
                hi * 1e6
            ),
        )),
    }
}

fn main() -> std::process::ExitCode {
    can_protocol::shell::run_main(try_main)
}

fn try_main() -> anyhow::Result<()> {
    // First: a stop signal from now on (even while the configuration loads) ends the run
    // cleanly with its report, never by the default action of the signal.
    can_protocol::shell::install_stop_handlers();
    can_protocol::shell::init_logging();
    let cli = Cli::parse();
    let mut cfg = ControllerConfig::load(cli.config.as_deref(), cli.profile, &cli.settings)?;
    if let Some(b) = cli.bus {
        cfg.bus = b;
    }
    cfg.bus_spin = std::time::Duration::from_micros(u64::from(cli.bus_spin_us));
    cfg.telemetry_compute_time = cli.telemetry_compute_time_us.map(|us| us * 1e-6);
    if let Some(s) = &cli.spindle {
        cfg.spindle = spindle::Spindle::from_file(s)?;
    }
    // The control loop runs on this thread.
    cli.rt.apply()?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let r = rt.block_on(process::run(cfg, cli.report))?;
    eprintln!(
        "controller: {} cycles, {} bad sets ({} bad CRC, {} repeated, {} malformed, {} lost), \
         compute p50 {:.1} µs p99 {:.1} µs max {:.1} µs, sensors in → duties out p50 {:.1} µs \
         p99 {:.1} µs max {:.1} µs ({} over the period), final state {}, end: {}",
        r.cycles,
        r.bad_sets,
        r.bad_crc,
        r.repeated,
        r.malformed,
        r.lost,
        r.compute_p50_s * 1e6,
        r.compute_p99_s * 1e6,
        r.compute_max_s * 1e6,
        r.latency_p50_s * 1e6,
        r.latency_p99_s * 1e6,
        r.latency_max_s * 1e6,
        r.latency_over_period,
        r.state,
        r.end
    );
    Ok(())
}
