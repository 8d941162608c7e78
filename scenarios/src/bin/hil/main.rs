//! `hil`: run scenarios (plant + controller processes on a bus), check them, record them.

use anyhow::Context;
use can_protocol::BusSpec;
use clap::{Parser, Subcommand};
use scenarios::scenario::Scenario;
use std::path::{Path, PathBuf};

mod run;

/// The amb-hil scenario runner.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run one scenario (or the whole catalog with --all); exit non-zero on a failed check.
    Run(run::RunArgs),
    /// Run a campaign: randomised runs of a base scenario checked against invariants, the
    /// failing ones shrunk to a minimal scenario; the merged results in the output directory.
    Campaign(CampaignArgs),
    /// Merge run directories (campaign shards, `hil run --all` outputs) into one JUnit file,
    /// one results table (CSV, Arrow IPC) and one summary.
    Merge(MergeArgs),
    /// The operating grid (issue 11): every grid point with each compensation method, tabled
    /// (lag, overshoot, window error, surface) into OUT/grid.md and OUT/grid.csv.
    Grid(GridArgs),
    /// Record a bus without starting anything (e.g. a real bench on socketcan:can0).
    Observe(ObserveArgs),
    /// Tune controller settings for a scenario: minimise an objective metric by a coordinate
    /// grid search over scenario runs (the scenario's other checks are constraints).
    Tune(TuneArgs),
    /// The speed ceiling: the highest rpm at which every check of a scenario passes (speed
    /// events and feed rescaled), by bisection.
    Ceiling(CeilingArgs),
    /// What this machine can do: wake-up latency at each profile's control period (as
    /// cyclictest), SocketCAN, SCHED_FIFO and locked-memory permissions, and which control
    /// rates the real-time clock can hold here.
    Doctor {
        /// Measurement per rate and policy, s (0.05 to 600).
        #[arg(long, default_value_t = 2.0, value_parser = scenarios::doctor::parse_seconds)]
        seconds: f64,
    },
    /// Run the validation scenarios and studies, draw the figures and write the report
    /// (docs/validation.md and docs/figures/); exit non-zero if a check failed.
    Report {
        /// Catalog directory.
        #[arg(long, default_value = "scenarios/catalog")]
        catalog: PathBuf,
        /// The Markdown report (figures go to figures/ beside it).
        #[arg(long, default_value = "docs/validation.md")]
        doc: PathBuf,
        /// Output directory of the runs.
        #[arg(long, default_value = "out/report")]
        runs: PathBuf,
    },
    /// List the catalog, one line per scenario.
    /// How fast a lockstep run goes on this machine: the scenario on `local:` and on
    /// `local-sock:`, and the in-process loop for the same simulated time, each RUNS times,
    /// interleaved; prints the median real-time factors and their ratios.
    Bench {
        /// Scenario file.
        #[arg(default_value = "scenarios/catalog/paper_compensated.toml")]
        scenario: PathBuf,
        /// Runs of each way (the median is reported).
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u16).range(1..=100))]
        runs: u16,
        /// Output directory of the runs.
        #[arg(long, default_value = "out/bench")]
        out: PathBuf,
    },
    List {
        /// Catalog directory.
        #[arg(long, default_value = "scenarios/catalog")]
        catalog: PathBuf,
    },
}

/// The arguments of `hil campaign`.
#[derive(clap::Args, Debug)]
struct CampaignArgs {
    /// Campaign file.
    campaign: PathBuf,
    /// Output directory (run-00017/ per run; junit.xml, results.csv, results.arrow,
    /// summary.txt).
    #[arg(long, default_value = "out/campaign")]
    out: PathBuf,
    /// Only the runs of shard M/N (by the hash of the run's index; default: from
    /// JOB_COMPLETION_INDEX / JOB_COMPLETIONS when set, else all).
    #[arg(long, value_name = "M/N")]
    shard: Option<scenarios::shard::Shard>,
    /// Parallel runs (default: the cores).
    #[arg(short = 'j', long)]
    jobs: Option<usize>,
    /// Keep every run's recording and bus log.
    #[arg(long)]
    keep: bool,
    /// Runs that shrinking may spend on each failing run (0: do not shrink).
    #[arg(long, default_value_t = 40)]
    shrink_budget: usize,
    /// Exit 0 when runs fail (only errors fail): for a shard whose failures the merge
    /// step reports, e.g. a Kubernetes Indexed Job pod that must not be retried.
    #[arg(long)]
    allow_failures: bool,
    /// The device under test of every run: builtin or a command line (see `hil run --dut`).
    #[arg(long, default_value = "builtin", value_name = "builtin|CMD", value_parser = parse_started_dut)]
    dut: scenarios::dut::Dut,
}

/// A `--dut` for runs that go several at a time on buses of their own: `external` is no
/// choice there (one controller on one bus).
fn parse_started_dut(s: &str) -> Result<scenarios::dut::Dut, String> {
    match s.parse::<scenarios::dut::Dut>() {
        Ok(scenarios::dut::Dut::External) => Err(
            "external: a campaign's or study's runs go on fresh buses of their own, where no \
             external controller is; give a command that starts one"
                .into(),
        ),
        Ok(d) => Ok(d),
        Err(e) => Err(e.to_string()),
    }
}

/// The arguments of `hil tune`.
#[derive(clap::Args, Debug)]
struct TuneArgs {
    /// Scenario file.
    scenario: PathBuf,
    /// A parameter and its range, KEY=LO:HI (repeatable), e.g. tuning.fd.k1=0:8.
    #[arg(long = "param", required = true)]
    params: Vec<scenarios::study::Param>,
    /// What to minimise, METRIC@FROM:TO, e.g. window_error_rms_um@0.6:0.9.
    #[arg(long)]
    objective: scenarios::study::Objective,
    /// Grid points per parameter and round.
    #[arg(long, default_value_t = 5)]
    points: usize,
    /// Rounds of refinement (coordinate search).
    #[arg(long, default_value_t = 2)]
    rounds: usize,
    /// coordinate: refine around the best point, round after round (sequential); grid:
    /// every point of the grid, POINTS values per parameter (independent trials: --shard, -j).
    #[arg(long, default_value = "coordinate")]
    search: scenarios::study::TuneSearch,
    /// Only the trials of shard M/N (grid search; by the hash of the trial's settings;
    /// default: from JOB_COMPLETION_INDEX / JOB_COMPLETIONS when set, else all). Merge the
    /// shards' directories with `hil merge`.
    #[arg(long, value_name = "M/N")]
    shard: Option<scenarios::shard::Shard>,
    /// Parallel runs (grid search; default: the cores).
    #[arg(short = 'j', long)]
    jobs: Option<usize>,
    /// Output directory (trials.csv, best.toml, study.json, one directory per trial).
    #[arg(long, default_value = "out/tune")]
    out: PathBuf,
    /// Keep every trial's recording and bus log.
    #[arg(long)]
    keep: bool,
    /// Controller settings on top of the scenario's, KEY=VALUE (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    settings: Vec<spindle::file::Setting>,
    /// The most runs the study may take: a larger one is refused before it starts.
    #[arg(long, default_value_t = scenarios::study::DEFAULT_MAX_RUNS, value_name = "N")]
    max_runs: u64,
}

/// The arguments of `hil grid`.
#[derive(clap::Args, Debug)]
struct GridArgs {
    /// Bus profile.
    #[arg(long, default_value = "fd")]
    profile: can_protocol::Profile,
    /// Methods (columns), comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "conventional,paper,model,prefilter,learning"
    )]
    methods: Vec<scenarios::grid::Method>,
    /// Output directory.
    #[arg(long, default_value = "out/grid")]
    out: PathBuf,
    /// Parallel runs (default: the cores).
    #[arg(short = 'j', long)]
    jobs: Option<usize>,
    /// Keep each run's recording and bus log.
    #[arg(long)]
    keep: bool,
    /// Instead of running: write the catalog's grid scenarios (the profile's default
    /// method, issue 11's targets as checks) into this directory.
    #[arg(long, value_name = "DIR")]
    write_catalog: Option<PathBuf>,
}

/// The arguments of `hil ceiling`.
#[derive(clap::Args, Debug)]
struct CeilingArgs {
    /// Scenario file.
    scenario: PathBuf,
    /// Lowest speed, rpm (must pass).
    #[arg(long, default_value_t = 50.0)]
    lo: f64,
    /// Highest speed, rpm.
    #[arg(long, default_value_t = 1000.0)]
    hi: f64,
    /// Scan step, rpm.
    #[arg(long, default_value_t = 25.0)]
    step: f64,
    /// Resolution of the final bisection, rpm.
    #[arg(long, default_value_t = 2.0)]
    tol: f64,
    /// bisect: the scan, then a bisection to TOL (sequential); scan: the scan alone, the
    /// ceiling to within STEP (independent trials: --shard, -j).
    #[arg(long, default_value = "bisect")]
    search: scenarios::study::CeilingSearch,
    /// Only the speeds of shard M/N (scan search; by the hash of the speed; default: from
    /// JOB_COMPLETION_INDEX / JOB_COMPLETIONS when set, else all). Merge the shards'
    /// directories with `hil merge`.
    #[arg(long, value_name = "M/N")]
    shard: Option<scenarios::shard::Shard>,
    /// Parallel runs (scan search; default: the cores).
    #[arg(short = 'j', long)]
    jobs: Option<usize>,
    /// Output directory (speeds.csv, study.json with the scan search, one directory per
    /// speed).
    #[arg(long, default_value = "out/ceiling")]
    out: PathBuf,
    /// Keep every run's recording and bus log.
    #[arg(long)]
    keep: bool,
    /// Controller settings on top of the scenario's, KEY=VALUE (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    settings: Vec<spindle::file::Setting>,
    /// The most runs the study may take: a larger one is refused before it starts.
    #[arg(long, default_value_t = scenarios::study::DEFAULT_MAX_RUNS, value_name = "N")]
    max_runs: u64,
    /// The device under test of every run: builtin or a command line (see `hil run --dut`).
    #[arg(long, default_value = "builtin", value_name = "builtin|CMD", value_parser = parse_started_dut)]
    dut: scenarios::dut::Dut,
}

/// The arguments of `hil observe`.
#[derive(clap::Args, Debug)]
struct ObserveArgs {
    /// Bus to record.
    #[arg(long)]
    bus: BusSpec,
    /// Output directory.
    #[arg(long, default_value = "out/observe")]
    out: PathBuf,
    /// Stop after this many seconds, in (0, 86400] (default: Ctrl-C).
    #[arg(long, value_parser = parse_duration)]
    duration: Option<f64>,
}

/// An `observe --duration`: finite, in (0, 86400] s.
fn parse_duration(s: &str) -> Result<f64, can_protocol::error::BadValue> {
    can_protocol::shell::seconds_in(s, 0.0, false, 86_400.0)
}

/// The arguments of `hil merge`.
#[derive(clap::Args, Debug)]
struct MergeArgs {
    /// Directories holding run directories (or runs).
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
    /// Output directory.
    #[arg(long, default_value = "out/merged")]
    out: PathBuf,
}

/// The multi-threaded runtime: what Rerun's gRPC client (a live viewer, `--spawn`,
/// `--connect`) needs, because it blocks on its sends, which a current-thread runtime cannot
/// allow (it panicked); one worker is enough, the run loop itself is a single task driven by
/// `block_on`. `hil report`, `observe` and the coordinate and bisection studies use it too;
/// a run recorded to a file uses [`run_runtime`].
fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
}

/// The runtime of one run: current-thread when the recording goes to a file
/// ([`scenarios::study::trial_runtime`]), multi-threaded for a live viewer ([`runtime`]).
pub(crate) fn run_runtime(viewer: bool) -> std::io::Result<tokio::runtime::Runtime> {
    if viewer {
        runtime()
    } else {
        scenarios::study::trial_runtime()
    }
}

pub(crate) fn catalog(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading the catalog {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    if v.is_empty() {
        anyhow::bail!(
            "the catalog {} holds no scenario file (*.toml)",
            dir.display()
        );
    }
    v.sort();
    Ok(v)
}

fn main() -> std::process::ExitCode {
    // A user error prints as one line, never with a backtrace (see shell::run_main).
    can_protocol::shell::run_main(try_main)
}

fn try_main() -> anyhow::Result<()> {
    can_protocol::shell::init_logging();
    can_protocol::shell::install_stop_handlers();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Campaign(a) => campaign_cmd(a),
        Cmd::Bench {
            scenario,
            runs,
            out,
        } => {
            let sc = Scenario::from_file(&scenario)?;
            let rt = run_runtime(false)?;
            let ways = scenarios::speed::bench(&rt, &sc, usize::from(runs), &out)?;
            print!("{}", scenarios::speed::table(&sc, &ways));
            Ok(())
        }
        Cmd::Doctor { seconds } => {
            print!(
                "{}",
                scenarios::doctor::report(std::time::Duration::from_secs_f64(seconds))
            );
            Ok(())
        }
        Cmd::Merge(a) => merge_cmd(a),
        Cmd::Observe(a) => observe_cmd(a),
        Cmd::Tune(a) => tune_cmd(a),
        Cmd::Ceiling(a) => ceiling_cmd(a),
        Cmd::Report { catalog, doc, runs } => {
            let rt = runtime()?;
            let opts = scenarios::report::ReportOptions { catalog, doc, runs };
            let pass = scenarios::report::report(&rt, &opts)?;
            println!("report written to {}", opts.doc.display());
            if pass {
                Ok(())
            } else {
                eprintln!("some checks failed (see the report's last table)");
                std::process::exit(1)
            }
        }
        Cmd::Grid(a) => grid_cmd(a),
        Cmd::List { catalog: dir } => {
            for p in catalog(&dir)? {
                let s = Scenario::from_file(&p)?;
                println!(
                    "{:<32} {:>7} {:>4.1} s  {}",
                    s.name,
                    s.profile.name(),
                    s.duration,
                    s.description
                );
            }
            Ok(())
        }
        Cmd::Run(a) => run::run_cmd(a),
    }
}

/// `hil campaign`.
fn campaign_cmd(args: CampaignArgs) -> anyhow::Result<()> {
    let CampaignArgs {
        campaign,
        out,
        shard,
        jobs,
        keep,
        shrink_budget,
        allow_failures,
        dut,
    } = args;
    dut.check_program().map_err(anyhow::Error::msg)?;
    let c = scenarios::campaign::Campaign::from_file(&campaign)?;
    let opts = scenarios::campaign::CampaignOptions {
        out: out.clone(),
        shard: scenarios::shard::Shard::resolve(shard).map_err(anyhow::Error::msg)?,
        jobs: jobs.unwrap_or_else(scenarios::shard::default_jobs).max(1),
        keep,
        shrink_budget,
        dut,
    };
    let m = scenarios::campaign::run_campaign(&c, &opts)?;
    print!("{}", m.summary);
    println!(
        "  outputs: {}/{{junit.xml, results.csv, results.arrow, summary.txt, run-*/}}",
        out.display()
    );
    if can_protocol::shell::stop_requested() {
        anyhow::bail!("interrupted: the results cover the runs that finished");
    }
    if m.failed() == 0 || allow_failures {
        Ok(())
    } else {
        std::process::exit(1)
    }
}

/// `hil merge`.
fn merge_cmd(args: MergeArgs) -> anyhow::Result<()> {
    let MergeArgs { dirs, out } = args;
    use scenarios::study::{self, Finished};
    if dirs.iter().any(|d| study::is_study(d)) {
        if let Some(d) = dirs.iter().find(|d| !study::is_study(d)) {
            anyhow::bail!(
                "{}: no study.json, but other directories hold a study's shards",
                d.display()
            );
        }
        match study::merge_studies(&dirs, &out)? {
            Finished::Tune(r) => print_tune(&r, &out)?,
            Finished::Ceiling(r) => print_ceiling(&r, &out),
        }
        return Ok(());
    }
    let m = scenarios::merge::merge(&dirs, &out)?;
    print!("{}", m.summary);
    println!(
        "  outputs: {}/{{junit.xml, results.csv, results.arrow, summary.txt}}",
        out.display()
    );
    if m.failed() == 0 {
        Ok(())
    } else {
        std::process::exit(1)
    }
}

/// `hil observe`.
fn observe_cmd(args: ObserveArgs) -> anyhow::Result<()> {
    let ObserveArgs { bus, out, duration } = args;
    let rt = runtime()?;
    let o = rt.block_on(scenarios::run::observe(&bus, &out, duration))?;
    println!(
        "observed {}: {} frames, {:.2} s, {} missed; outputs in {}/{{run.rrd, bus.log, metrics.json}}",
        o.bus,
        o.frames,
        o.wall_time_s,
        o.metrics.get("missed_frames").copied().unwrap_or(0.0),
        out.display()
    );
    if o.pass {
        Ok(())
    } else {
        std::process::exit(1)
    }
}

/// What a study starts from: the scenario with the extra settings, a runtime, the options.
fn study_setup(
    scenario: &Path,
    settings: &[spindle::file::Setting],
    out: &Path,
    keep: bool,
    dut: scenarios::dut::Dut,
) -> anyhow::Result<(
    Scenario,
    tokio::runtime::Runtime,
    scenarios::study::StudyOptions,
)> {
    let sc = Scenario::from_file(scenario)?.with_settings(settings)?;
    let opts = scenarios::study::StudyOptions {
        out: out.to_path_buf(),
        keep,
        dut,
    };
    Ok((sc, runtime()?, opts))
}

/// Print a tuning study's result and write `best.toml` (the best settings, ready for a
/// scenario's or the controller's file).
fn print_tune(r: &scenarios::study::TuneResult, out: &Path) -> anyhow::Result<()> {
    let fmt = |v: Option<f64>| v.map_or("infeasible".into(), |v| format!("{v:.4}"));
    println!(
        "{} at the scenario's settings, {} at the best of {} trials:",
        fmt(r.baseline),
        fmt(r.value),
        r.trials.len()
    );
    let mut toml = String::from("[controller_settings]\n");
    for s in &r.best {
        println!("  {s}");
        toml.push_str(&format!("\"{}\" = {}\n", s.key, s.value));
    }
    let path = out.join("best.toml");
    std::fs::write(&path, toml).with_context(|| path.display().to_string())?;
    println!("  outputs: {}/{{trials.csv, best.toml}}", out.display());
    Ok(())
}

/// Print a ceiling study's result.
fn print_ceiling(r: &scenarios::study::CeilingResult, out: &Path) {
    match r.rpm {
        Some(v) => println!("speed ceiling {v:.1} rpm ({} speeds tried)", r.tried.len()),
        None => println!(
            "fails already at the lowest speed, {} rpm",
            r.tried.first().map_or(f64::NAN, |t| t.rpm)
        ),
    }
    println!("  outputs: {}/speeds.csv", out.display());
}

/// Where a study's trials run: the shard (refused for a sequential search, whose trials
/// depend on each other) and the local parallel runs.
fn study_spread(
    shard: Option<scenarios::shard::Shard>,
    jobs: Option<usize>,
    independent: bool,
    search: &str,
) -> anyhow::Result<scenarios::study::Spread> {
    let s = scenarios::shard::Shard::resolve(shard).map_err(anyhow::Error::msg)?;
    if s != scenarios::shard::Shard::ALL && !independent {
        anyhow::bail!(
            "shard {s}: the {search} search is sequential (each trial depends on the last); \
             shard the independent one instead (--search {})",
            if search == "coordinate" {
                "grid"
            } else {
                "scan"
            }
        );
    }
    Ok(scenarios::study::Spread {
        shard: s,
        jobs: jobs.unwrap_or_else(scenarios::shard::default_jobs).max(1),
    })
}

/// What a shard of a study says when it is done (its result is the merge's).
fn shard_done(spread: &scenarios::study::Spread, out: &Path, table: &str) {
    println!(
        "shard {} done; merge the shards with `hil merge`",
        spread.shard
    );
    println!("  outputs: {}/{{study.json, {table}}}", out.display());
}

/// `hil tune`.
fn tune_cmd(args: TuneArgs) -> anyhow::Result<()> {
    let TuneArgs {
        scenario,
        params,
        objective,
        points,
        rounds,
        search,
        shard,
        jobs,
        out,
        keep,
        settings,
        max_runs,
    } = args;
    use scenarios::study::TuneSearch;
    let runs = scenarios::study::tune_runs(
        &params,
        points,
        rounds,
        search == TuneSearch::Grid,
        max_runs,
    )?;
    let spread = study_spread(shard, jobs, search == TuneSearch::Grid, "coordinate")?;
    // A tuning study sets the built-in controller's settings: it tunes nothing else.
    let (sc, rt, opts) = study_setup(
        &scenario,
        &settings,
        &out,
        keep,
        scenarios::dut::Dut::Builtin,
    )?;
    if !(objective.from >= 0.0 && objective.to <= sc.duration && objective.from < objective.to) {
        anyhow::bail!(
            "--objective {}@{}:{}: the window must lie inside the scenario's 0..{} s and not be \
             empty",
            objective.metric,
            objective.from,
            objective.to,
            sc.duration
        );
    }
    eprintln!("tune: at most {runs} runs");
    print!("{} of {}: ", objective.metric, sc.name);
    let r = match search {
        TuneSearch::Coordinate => {
            scenarios::study::tune(&rt, &sc, &params, &objective, points, rounds, &opts)?
        }
        TuneSearch::Grid => {
            match scenarios::study::tune_grid(&sc, &params, &objective, points, &opts, spread)? {
                Some(r) => r,
                None => {
                    shard_done(&spread, &out, "trials.csv");
                    return Ok(());
                }
            }
        }
    };
    print_tune(&r, &out)
}

/// `hil ceiling`.
fn ceiling_cmd(args: CeilingArgs) -> anyhow::Result<()> {
    let CeilingArgs {
        scenario,
        lo,
        hi,
        step,
        tol,
        search,
        shard,
        jobs,
        out,
        keep,
        settings,
        dut,
        max_runs,
    } = args;
    use scenarios::study::CeilingSearch;
    let bisect = (search == CeilingSearch::Bisect).then_some(tol);
    scenarios::study::ceiling_runs(lo, hi, step, bisect, max_runs)?;
    dut.check_program().map_err(anyhow::Error::msg)?;
    let spread = study_spread(shard, jobs, search == CeilingSearch::Scan, "bisect")?;
    let (sc, rt, opts) = study_setup(&scenario, &settings, &out, keep, dut)?;
    print!("{}: ", sc.name);
    let r = match search {
        CeilingSearch::Bisect => scenarios::study::ceiling(&rt, &sc, (lo, hi, step, tol), &opts)?,
        CeilingSearch::Scan => {
            match scenarios::study::ceiling_scan(&sc, (lo, hi, step), &opts, spread)? {
                Some(r) => r,
                None => {
                    shard_done(&spread, &out, "speeds.csv");
                    return Ok(());
                }
            }
        }
    };
    print_ceiling(&r, &out);
    Ok(())
}

/// `hil grid`.
fn grid_cmd(args: GridArgs) -> anyhow::Result<()> {
    let GridArgs {
        profile,
        methods,
        out,
        jobs,
        keep,
        write_catalog,
    } = args;
    use scenarios::grid;
    if let Some(dir) = write_catalog {
        for (name, text) in grid::catalog(profile)? {
            let path = dir.join(format!("{name}.toml"));
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
            println!("{}", path.display());
        }
        return Ok(());
    }
    let opts = grid::GridOptions {
        profile,
        methods,
        out,
        jobs: jobs.unwrap_or_else(scenarios::shard::default_jobs).max(1),
        keep,
    };
    let cells = grid::study(&opts)?;
    println!("\n{}", grid::markdown(&cells, &opts.methods));
    println!(
        "{} of {} cells meet issue 11's targets; {}/grid.md, grid.csv",
        cells.iter().filter(|c| c.meets_targets()).count(),
        cells.len(),
        opts.out.display()
    );
    Ok(())
}
