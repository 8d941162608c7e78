//! `hil run`: one scenario or the catalog, with the device under test of the user's choice,
//! and the conformance table of a foreign one.

use super::{catalog, run_runtime};
use anyhow::Context;
use can_protocol::BusSpec;
use plant_emulator::process::Clock;
use scenarios::run::{run, summary, RunEnd, RunOptions};
use scenarios::scenario::Scenario;
use std::path::PathBuf;

/// The arguments of `hil run`.
#[derive(clap::Args, Debug)]
pub(crate) struct RunArgs {
    /// Scenario file.
    scenario: Option<PathBuf>,
    /// Run every scenario of the catalog directory.
    #[arg(long)]
    all: bool,
    /// Catalog directory.
    #[arg(long, default_value = "scenarios/catalog")]
    catalog: PathBuf,
    /// Bus (default: a fresh local: bus per run).
    #[arg(long)]
    bus: Option<BusSpec>,
    /// Clock override: lockstep or realtime.
    #[arg(long)]
    clock: Option<Clock>,
    /// Output directory (with --all: one subdirectory per scenario).
    #[arg(long, default_value = "out")]
    out: PathBuf,
    /// Stream to a Rerun viewer spawned for the run instead of writing run.rrd (needs a
    /// display).
    #[arg(long, conflicts_with = "connect")]
    spawn: bool,
    /// Stream to a running Rerun viewer or server (`rerun`, `rerun --serve-grpc`) instead of
    /// writing run.rrd; URL default rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = scenarios::record::DEFAULT_CONNECT)]
    connect: Option<String>,
    /// Run without the scenarios' fault events (a mutation check: a fault scenario whose
    /// checks still pass without its fault does not test its fault).
    #[arg(long)]
    without_faults: bool,
    /// Only the scenarios of shard M/N (by the hash of the scenario's name; default: from
    /// JOB_COMPLETION_INDEX / JOB_COMPLETIONS when set, else all).
    #[arg(long, value_name = "M/N")]
    shard: Option<scenarios::shard::Shard>,
    /// Parallel runs (default: the cores; 1 with --bus or --spawn).
    #[arg(short = 'j', long)]
    jobs: Option<usize>,
    /// Leave the processes of a lockstep run to the scheduler. By default, when one run at a
    /// time goes on a machine of two cores, the plant gets one core and the controller and the
    /// recorder the other (the controller joins the plant while the recorder works through a
    /// batch): faster, see the README.
    #[arg(long)]
    no_pin: bool,
    /// The device under test: `builtin` (this workspace's controller), `external` (a
    /// controller already on the bus: an ECU, a program started by hand), or a command line
    /// that starts one, with placeholders {bus} {profile} {out} {clock} {period_us} {seed}
    /// {duration} {tool_radius_m} {positions} {edges} {angle_offset_rad} (docs/dut.md).
    #[arg(long, default_value = "builtin", value_name = "builtin|external|CMD")]
    dut: scenarios::dut::Dut,
    /// How long a foreign controller has to send its first heartbeat (HB_CTL), s; after
    /// that the run ends without starting the plant, and hil exits with status 3.
    #[arg(long, default_value_t = 10.0, value_name = "S", value_parser = parse_timeout)]
    dut_timeout: f64,
    /// With --all and a foreign --dut: the directory of a `hil run --all` of the built-in
    /// controller whose values the conformance table sets beside the DUT's (default: none).
    #[arg(long, value_name = "DIR")]
    reference: Option<PathBuf>,
    /// Exit 0 when scenarios fail (errors still fail, and a controller that never answered
    /// still exits 3): for a conformance run, whose table is its result.
    #[arg(long)]
    allow_failures: bool,
}

/// A `--dut-timeout`: finite, in (0, 3600] s.
fn parse_timeout(s: &str) -> Result<f64, can_protocol::error::BadValue> {
    can_protocol::shell::seconds_in(s, 0.0, false, 3600.0)
}

/// `hil run`.
pub(crate) fn run_cmd(args: RunArgs) -> anyhow::Result<()> {
    let RunArgs {
        scenario,
        all,
        catalog: dir,
        bus,
        clock,
        out,
        spawn,
        connect,
        without_faults,
        shard,
        jobs,
        no_pin,
        dut,
        dut_timeout,
        reference,
        allow_failures,
    } = args;
    dut.check_program().map_err(anyhow::Error::msg)?;
    if dut == scenarios::dut::Dut::External && bus.is_none() {
        anyhow::bail!(
            "--dut external: give the --bus the controller is on (a run's own fresh bus has \
             no controller on it)"
        );
    }
    if dut == scenarios::dut::Dut::External && jobs.is_some_and(|j| j > 1) {
        anyhow::bail!("-j with --dut external: one external controller serves one run at a time");
    }
    if let Some(r) = &reference {
        if dut.is_builtin() || !all {
            anyhow::bail!(
                "--reference: the conformance table of `--all` with a foreign --dut sets the \
                 built-in controller's run beside it"
            );
        }
        if !r.is_dir() {
            anyhow::bail!(
                "--reference {}: no such directory (a `hil run --all --out DIR`)",
                r.display()
            );
        }
    }
    let files = match (scenario, all) {
        (Some(p), false) => vec![p],
        (None, true) => catalog(&dir)?,
        _ => anyhow::bail!("give one SCENARIO file or --all"),
    };
    // Read every file first: a bad file fails before anything runs.
    let all_scenarios = files
        .iter()
        .map(|p| Scenario::from_file(p))
        .map(|s| {
            s.map(|s| {
                if without_faults {
                    s.without_faults()
                } else {
                    s
                }
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let n_all = all_scenarios.len();
    let shard = scenarios::shard::Shard::resolve(shard).map_err(anyhow::Error::msg)?;
    let scenarios: Vec<Scenario> = all_scenarios
        .into_iter()
        .filter(|s| shard.contains(&s.name))
        .collect();
    // One bus for every run, or one viewer, or one external controller: one run at a time.
    let shared =
        bus.is_some() || spawn || connect.is_some() || dut == scenarios::dut::Dut::External;
    let jobs = match jobs {
        Some(j) if j > 1 && shared => {
            anyhow::bail!("-j {j} with --bus, --spawn or --connect would share one bus or viewer")
        }
        Some(j) => j.max(1),
        None if shared => 1,
        None => scenarios::shard::default_jobs(),
    };
    scenarios::doctor::warn_if_cannot_hold(&scenarios, clock);
    let n = scenarios.len();
    if shard != scenarios::shard::Shard::ALL {
        println!("shard {shard}: {n} of {n_all} scenarios");
    }
    let stdout = std::sync::Mutex::new(());
    let started = std::time::Instant::now();
    let results = scenarios::shard::parallel(
        jobs,
        &scenarios,
        can_protocol::shell::stop_requested,
        |sc| -> anyhow::Result<(String, RunEnd, bool, f64)> {
            // With --all, one subdirectory per scenario, however many there are.
            let dir_out = if all { out.join(&sc.name) } else { out.clone() };
            let opts = RunOptions {
                bus: bus.clone(),
                clock,
                out: dir_out.clone(),
                spawn,
                connect: connect.clone(),
                progress: jobs == 1,
                pin_cores: jobs.min(n) == 1 && !no_pin,
                dut: dut.clone(),
                dut_timeout: std::time::Duration::from_secs_f64(dut_timeout),
            };
            let o = run_runtime(spawn || connect.is_some())?
                .block_on(run(sc, &opts))
                .with_context(|| format!("scenario {}", sc.name))?;
            let mut text = Vec::new();
            summary(&o, &mut text)?;
            let _lock = stdout.lock();
            print!("{}", String::from_utf8_lossy(&text));
            let recording = if spawn || connect.is_some() {
                ""
            } else {
                "run.rrd, "
            };
            println!(
                "  outputs: {}/{{{recording}bus.log, metrics.json, junit.xml}}",
                dir_out.display()
            );
            Ok((sc.name.clone(), o.end.clone(), o.pass, o.wall_time_s))
        },
    );
    let mut failed = Vec::new();
    let mut skipped = 0;
    let mut passed = 0;
    let mut no_controller = false;
    let mut total_wall = 0.0;
    // The scenarios this invocation ran (a stop leaves the rest unrun).
    let mut ran = std::collections::BTreeSet::new();
    for r in results.into_iter().flatten() {
        let (name, end, pass, wall) = r?;
        total_wall += wall;
        ran.insert(name.clone());
        match end {
            RunEnd::Skipped(_) => skipped += 1,
            RunEnd::NoController(_) => {
                no_controller = true;
                failed.push(name);
            }
            _ if !pass => failed.push(name),
            _ => passed += 1,
        }
    }
    if n > 1 && !dut.is_builtin() {
        let table =
            scenarios::conformance::write(&dut, &scenarios, &ran, reference.as_deref(), &out)?;
        println!("conformance of {}: {}", dut.describe(), table.display());
    }
    if n > 1 {
        // The elapsed time of the whole catalog, and the run loops' summed wall time.
        println!(
            "{} of {} scenarios passed{} in {:.1} s ({} at a time; run loops {:.1} s in all){}",
            passed,
            n,
            if skipped > 0 {
                format!(" ({skipped} skipped)")
            } else {
                String::new()
            },
            started.elapsed().as_secs_f64(),
            jobs.min(n),
            total_wall,
            if failed.is_empty() {
                String::new()
            } else {
                format!("; failed: {}", failed.join(", "))
            }
        );
    }
    if no_controller {
        eprintln!("no controller answered ({}): exit status 3", dut.describe());
        std::process::exit(3)
    }
    if failed.is_empty() || allow_failures {
        Ok(())
    } else {
        std::process::exit(1)
    }
}
