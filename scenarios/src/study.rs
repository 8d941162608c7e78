//! Studies over many scenario runs: automatic tuning of controller settings (a coordinate
//! grid search that refines around the best point) and the speed ceiling (the highest spin
//! speed at which a scenario's checks still pass, by bisection).
//!
//! The searches are plain functions over an evaluation closure, so they are tested on
//! functions with known answers; [`tune`] and [`ceiling`] connect them to [`crate::run`].

use crate::run::{run, RunOptions, RunOutcome};
use crate::scenario::{Check, Scenario};
use anyhow::Context;
use can_protocol::error::{BadValue, UnknownName};
use spindle::file::Setting;
use std::io::Write;
use std::path::{Path, PathBuf};

/// A tuned parameter: a dotted controller setting and its search range. A key ending in
/// `[]` sets both entries of a pair (e.g. `tuning.fd.radial_poles_hz[]`: a double pole).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Param {
    /// Dotted key of the controller configuration, e.g. `tuning.fd.k1`.
    pub key: String,
    /// Lower bound.
    pub lo: f64,
    /// Upper bound.
    pub hi: f64,
}

impl std::str::FromStr for Param {
    type Err = BadValue;
    fn from_str(s: &str) -> Result<Param, BadValue> {
        let bad = |why: String| BadValue::new("parameter", s, why);
        let (key, range) = s
            .split_once('=')
            .ok_or_else(|| bad("expected KEY=LO:HI".into()))?;
        let (lo, hi) = range
            .split_once(':')
            .ok_or_else(|| bad("expected a range LO:HI".into()))?;
        let num = |v: &str| {
            v.trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(format!("'{v}' is not a number")))
        };
        let (lo, hi) = (num(lo)?, num(hi)?);
        if lo >= hi {
            return Err(bad(format!("empty range {lo}..{hi}")));
        }
        if key.trim().is_empty() {
            return Err(bad("empty key".into()));
        }
        Ok(Param {
            key: key.trim().to_string(),
            lo,
            hi,
        })
    }
}

/// What a tuning run minimises: a metric over a time window.
#[derive(Clone, Debug, PartialEq)]
pub struct Objective {
    /// Metric.
    pub metric: crate::metrics::Metric,
    /// Window start, s.
    pub from: f64,
    /// Window end, s.
    pub to: f64,
}

impl std::str::FromStr for Objective {
    type Err = BadValue;
    fn from_str(s: &str) -> Result<Objective, BadValue> {
        let bad = |why: String| BadValue::new("objective", s, why);
        let (metric, window) = s
            .split_once('@')
            .ok_or_else(|| bad("expected METRIC@FROM:TO".into()))?;
        let metric: crate::metrics::Metric = metric
            .parse()
            .map_err(|e: UnknownName| bad(e.to_string()))?;
        if metric.needs_probe() {
            return Err(bad(format!("{metric} is a per-probe metric")));
        }
        let (a, b) = window
            .split_once(':')
            .ok_or_else(|| bad("expected a window FROM:TO".into()))?;
        let (from, to) = match (a.parse::<f64>(), b.parse::<f64>()) {
            (Ok(a), Ok(b)) if a < b => (a, b),
            _ => return Err(bad(format!("bad window '{window}'"))),
        };
        Ok(Objective { metric, from, to })
    }
}

/// One evaluated point of a search.
#[derive(Clone, Debug, PartialEq)]
pub struct Trial {
    /// Parameter values.
    pub x: Vec<f64>,
    /// Objective (None: infeasible, a constraint failed).
    pub value: Option<f64>,
}

/// Coordinate grid search: from the centre of the box, each round sweeps every parameter in
/// turn over `points` values of its current range (the others held), keeps the best, and
/// narrows that parameter's range to one grid step either side of it. Returns the best
/// point and every trial (each point evaluated once).
pub fn coordinate_search(
    params: &[Param],
    points: usize,
    rounds: usize,
    mut f: impl FnMut(&[f64]) -> anyhow::Result<Option<f64>>,
) -> anyhow::Result<(Vec<f64>, Option<f64>, Vec<Trial>)> {
    let points = points.max(3);
    let mut range: Vec<(f64, f64)> = params.iter().map(|p| (p.lo, p.hi)).collect();
    let mut x: Vec<f64> = params.iter().map(|p| 0.5 * (p.lo + p.hi)).collect();
    let mut trials: Vec<Trial> = Vec::new();
    let mut eval = |x: &[f64], trials: &mut Vec<Trial>| -> anyhow::Result<Option<f64>> {
        if let Some(t) = trials.iter().find(|t| t.x == x) {
            return Ok(t.value);
        }
        let value = f(x)?;
        trials.push(Trial {
            x: x.to_vec(),
            value,
        });
        Ok(value)
    };
    let mut best = eval(&x, &mut trials)?;
    for _ in 0..rounds {
        for i in 0..params.len() {
            let (lo, hi) = range[i];
            let step = (hi - lo) / (points - 1) as f64;
            for k in 0..points {
                let mut c = x.clone();
                c[i] = lo + step * k as f64;
                let v = eval(&c, &mut trials)?;
                if let Some(v) = v {
                    if best.is_none_or(|b| v < b) {
                        best = Some(v);
                        x = c;
                    }
                }
            }
            range[i] = (
                (x[i] - step).max(params[i].lo),
                (x[i] + step).min(params[i].hi),
            );
        }
    }
    Ok((x, best, trials))
}

/// The result of a speed search: the highest passing value (None when none passes) and
/// every (value, passed) evaluated, in order.
pub type Bisection = (Option<f64>, Vec<(f64, bool)>);

/// The top of the passing range that starts at `lo`: a scan of the whole grid lo, lo + step,
/// …, hi (every point is evaluated, for the record), then a bisection between the last grid
/// point of the first passing run and the first failing one, to within `tol`. A speed that
/// passes again above a failing one (a resonance can do that) does not count: everything
/// up to the ceiling passes. None when `lo` fails.
pub fn highest_passing(
    lo: f64,
    hi: f64,
    step: f64,
    tol: f64,
    mut pass: impl FnMut(f64) -> anyhow::Result<bool>,
) -> anyhow::Result<Bisection> {
    let mut tried = Vec::new();
    let mut test = |v: f64, tried: &mut Vec<(f64, bool)>| -> anyhow::Result<bool> {
        let p = pass(v)?;
        tried.push((v, p));
        Ok(p)
    };
    let grid = scan_grid(lo, hi, step);
    let mut results = Vec::with_capacity(grid.len());
    for &g in &grid {
        results.push((g, test(g, &mut tried)?));
    }
    let Some((k, good)) = top_of_scan(&results) else {
        return Ok((None, tried));
    };
    let Some(&bad) = grid.get(k + 1) else {
        return Ok((Some(good), tried));
    };
    let (mut good, mut bad) = (good, bad);
    while bad - good > tol.max(1e-12) {
        let mid = 0.5 * (good + bad);
        if test(mid, &mut tried)? {
            good = mid;
        } else {
            bad = mid;
        }
    }
    Ok((Some(good), tried))
}

/// The scan of a speed search: lo, lo + step, …, and hi.
pub fn scan_grid(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    let n = ((hi - lo) / step.max(1e-12)).floor() as usize;
    let mut grid: Vec<f64> = (0..=n).map(|k| lo + step * k as f64).collect();
    if grid.last().is_some_and(|&g| hi - g > 1e-9) {
        grid.push(hi);
    }
    grid
}

/// The top of the passing run that starts at the scan's first point, (index, value), over
/// (value, passed) in scan order; None when the first point fails.
pub fn top_of_scan(results: &[(f64, bool)]) -> Option<(usize, f64)> {
    results
        .iter()
        .take_while(|r| r.1)
        .enumerate()
        .last()
        .map(|(k, r)| (k, r.0))
}

/// Options shared by the studies.
#[derive(Clone, Debug)]
pub struct StudyOptions {
    /// Output directory (one subdirectory per trial, plus the study's CSV).
    pub out: PathBuf,
    /// Keep each trial's recording and bus log (otherwise only its metrics and JUnit).
    pub keep: bool,
    /// The device under test of every trial.
    pub dut: crate::dut::Dut,
}

/// Run one scenario of a study, campaign or grid into `out`, quietly (no progress, no viewer,
/// a fresh bus); without `keep` the recording, the bus log and the surface table are removed
/// afterwards (the metrics and the JUnit file stay).
pub(crate) fn run_trial(
    rt: &tokio::runtime::Runtime,
    sc: &Scenario,
    out: &Path,
    keep: bool,
    dut: &crate::dut::Dut,
) -> anyhow::Result<RunOutcome> {
    let opts = RunOptions {
        bus: None,
        clock: None,
        out: out.to_path_buf(),
        spawn: false,
        connect: None,
        progress: false,
        // Trials go several at a time (-j): the scheduler places them.
        pin_cores: false,
        dut: dut.clone(),
        dut_timeout: crate::dut::DEFAULT_TIMEOUT,
    };
    let o = rt
        .block_on(run(sc, &opts))
        .with_context(|| format!("trial {}", out.display()))?;
    // A trial whose controller never came judged nothing: the study cannot go on.
    if let crate::run::RunEnd::NoController(why) = &o.end {
        anyhow::bail!("trial {}: {why}", out.display());
    }
    if !keep {
        for f in ["run.rrd", "bus.log", "surface.csv"] {
            let _ = std::fs::remove_file(out.join(f));
        }
    }
    Ok(o)
}

/// The runtime of one run on its own thread (`hil run` to a file, `-j`, campaigns, sharded
/// studies, `hil bench`): a current-thread runtime, so a run's children are forked by, and
/// die with, that thread, and the recorder's naps between batches are that thread's own
/// sleep rather than a worker's timer waking it.
pub fn trial_runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
}

/// The outcome of a tuning study.
#[derive(Clone, Debug)]
pub struct TuneResult {
    /// The best settings found.
    pub best: Vec<Setting>,
    /// Their objective value.
    pub value: Option<f64>,
    /// The objective at the scenario's own settings.
    pub baseline: Option<f64>,
    /// Every trial.
    pub trials: Vec<Trial>,
}

/// Objective value of a run, or None when any check on another metric failed or the run
/// did not end as planned.
fn objective_of(o: &RunOutcome, objective: &Objective) -> Option<f64> {
    let mut value = None;
    for c in &o.checks {
        if c.metric == objective.metric && c.from_s == objective.from && c.to_s == objective.to {
            value = Some(c.value).filter(|v| v.is_finite());
        } else if !c.counts() {
            return None;
        }
    }
    if !o.end.planned() {
        return None;
    }
    value
}

fn settings_of(params: &[Param], x: &[f64]) -> Vec<Setting> {
    params
        .iter()
        .zip(x)
        .map(|(p, v)| match p.key.strip_suffix("[]") {
            Some(key) => Setting {
                key: key.to_string(),
                value: toml::Value::Array(vec![toml::Value::Float(*v); 2]),
            },
            None => Setting {
                key: p.key.clone(),
                value: toml::Value::Float(*v),
            },
        })
        .collect()
}

/// The scenario with a report-only check of the objective's metric over its window (the
/// scenario's own checks stay the constraints).
fn with_objective(base: &Scenario, objective: &Objective) -> Scenario {
    let mut sc = base.clone();
    sc.checks.push(Check {
        metric: objective.metric,
        probe: None,
        reference: None,
        report_only: None,
        from: objective.from,
        to: objective.to,
        min: None,
        max: None,
        equals: None,
    });
    sc
}

/// The header of `trials.csv`: the parameter keys, then the objective's metric.
fn params_header(params: &[Param], objective: &Objective) -> String {
    let head: Vec<&str> = params.iter().map(|p| p.key.as_str()).collect();
    format!("{},{}", head.join(","), objective.metric)
}

/// Write `trials.csv`: the header, then per trial its parameter values and objective
/// (empty: infeasible).
fn write_trials_csv(path: &Path, header: &str, trials: &[Trial]) -> anyhow::Result<()> {
    let mut csv = std::fs::File::create(path).with_context(|| path.display().to_string())?;
    writeln!(csv, "{header}")?;
    for t in trials {
        let xs: Vec<String> = t.x.iter().map(|v| v.to_string()).collect();
        writeln!(
            csv,
            "{},{}",
            xs.join(","),
            t.value.map_or(String::new(), |v| v.to_string())
        )?;
    }
    Ok(())
}

/// Tune controller settings for a scenario: minimise `objective` over the parameter box by
/// [`coordinate_search`], each point one run of the scenario (the scenario's other checks
/// are the constraints). Writes `trials.csv` into the output directory.
pub fn tune(
    rt: &tokio::runtime::Runtime,
    base: &Scenario,
    params: &[Param],
    objective: &Objective,
    points: usize,
    rounds: usize,
    opts: &StudyOptions,
) -> anyhow::Result<TuneResult> {
    std::fs::create_dir_all(&opts.out).with_context(|| format!("{}", opts.out.display()))?;
    let with_objective = with_objective(base, objective);
    let mut n = 0;
    let baseline = objective_of(
        &run_trial(
            rt,
            &with_objective,
            &opts.out.join("baseline"),
            opts.keep,
            &opts.dut,
        )?,
        objective,
    );
    let (x, value, trials) = coordinate_search(params, points, rounds, |x| {
        n += 1;
        let sc = with_objective.with_settings(&settings_of(params, x))?;
        let o = run_trial(
            rt,
            &sc,
            &opts.out.join(format!("trial-{n:03}")),
            opts.keep,
            &opts.dut,
        )?;
        let v = objective_of(&o, objective);
        eprintln!(
            "  trial {n:3}: {} → {}",
            settings_of(params, x)
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(" "),
            v.map_or("infeasible".into(), |v| format!("{v:.4}"))
        );
        Ok(v)
    })?;
    write_trials_csv(
        &opts.out.join("trials.csv"),
        &params_header(params, objective),
        &trials,
    )?;
    Ok(TuneResult {
        best: settings_of(params, &x),
        value,
        baseline,
        trials,
    })
}

/// One speed of a ceiling study.
#[derive(Clone, Debug)]
pub struct SpeedTrial {
    /// Speed, rpm.
    pub rpm: f64,
    /// Every check passed.
    pub pass: bool,
    /// The failed checks, as text.
    pub failed: Vec<String>,
    /// Each check's (metric, value), in the scenario's order.
    pub values: Vec<(String, f64)>,
}

/// The outcome of a speed-ceiling study.
#[derive(Clone, Debug)]
pub struct CeilingResult {
    /// Highest passing speed, rpm (None: no speed passes).
    pub rpm: Option<f64>,
    /// Every speed tried, in order.
    pub tried: Vec<SpeedTrial>,
}

/// One speed of a ceiling study: the scenario rescaled to `rpm` ([`Scenario::at_speed`]),
/// run into `<rpm>rpm/`.
fn speed_trial(
    rt: &tokio::runtime::Runtime,
    base: &Scenario,
    rpm: f64,
    opts: &StudyOptions,
) -> anyhow::Result<SpeedTrial> {
    let sc = base.at_speed(rpm)?;
    let o = run_trial(
        rt,
        &sc,
        &opts.out.join(format!("{rpm:.1}rpm")),
        opts.keep,
        &opts.dut,
    )?;
    let failed: Vec<String> = o
        .checks
        .iter()
        .filter(|c| !c.counts())
        .map(|c| format!("{} = {:.3} ({})", c.metric, c.value, c.bound))
        .collect();
    eprintln!(
        "  {rpm:7.1} rpm: {}",
        if o.pass {
            "pass".to_string()
        } else {
            failed.join("; ")
        }
    );
    Ok(SpeedTrial {
        rpm,
        pass: o.pass,
        failed,
        values: o
            .checks
            .iter()
            .map(|c| (c.metric.name().to_string(), c.value))
            .collect(),
    })
}

/// The header of `speeds.csv`: speed, verdict, each check of the scenario with its window,
/// the failed checks.
fn speeds_header(base: &Scenario) -> String {
    let names: Vec<String> = base
        .checks
        .iter()
        .map(|c| format!("{}[{}:{}]", c.metric, c.from, c.to))
        .collect();
    format!("rpm,pass,{},failed", names.join(","))
}

/// Write `speeds.csv`: the header, then one row per speed tried.
fn write_speeds_csv(path: &Path, header: &str, tried: &[SpeedTrial]) -> anyhow::Result<()> {
    let mut csv = std::fs::File::create(path).with_context(|| path.display().to_string())?;
    writeln!(csv, "{header}")?;
    for t in tried {
        let v: Vec<String> = t.values.iter().map(|(_, v)| v.to_string()).collect();
        writeln!(
            csv,
            "{},{},{},\"{}\"",
            t.rpm,
            t.pass,
            v.join(","),
            t.failed.join("; ")
        )?;
    }
    Ok(())
}

/// The highest spin speed in [lo, hi] rpm at which every check of the scenario passes (the
/// scenario rescaled by [`Scenario::at_speed`]): a scan every `step` rpm, then bisection to
/// within `tol` rpm ([`highest_passing`]). Writes `speeds.csv`.
pub fn ceiling(
    rt: &tokio::runtime::Runtime,
    base: &Scenario,
    (lo, hi, step, tol): (f64, f64, f64, f64),
    opts: &StudyOptions,
) -> anyhow::Result<CeilingResult> {
    std::fs::create_dir_all(&opts.out).with_context(|| format!("{}", opts.out.display()))?;
    let mut tried = Vec::new();
    let (rpm, _) = highest_passing(lo, hi, step, tol, |rpm| {
        let t = speed_trial(rt, base, rpm, opts)?;
        let pass = t.pass;
        tried.push(t);
        Ok(pass)
    })?;
    write_speeds_csv(&opts.out.join("speeds.csv"), &speeds_header(base), &tried)?;
    Ok(CeilingResult { rpm, tried })
}

mod bounds;
mod sharded;
pub use bounds::{ceiling_runs, tune_runs, StudyBoundError, DEFAULT_MAX_RUNS};
pub use sharded::{
    ceiling_scan, grid_points, is_study, merge_studies, tune_grid, CeilingSearch, Finished, Spread,
    TuneSearch,
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coordinate_search_finds_the_minimum_of_a_coupled_quadratic() {
        // f = (x−1.3)² + 2(y+0.4)² + 0.5(x−1.3)(y+0.4) + 7: minimum 7 at (1.3, −0.4) (the
        // quadratic form is positive definite: 1·2 − 0.25² > 0).
        let params: Vec<Param> = ["a=-2:4", "b=-3:3"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        let (x, best, trials) = coordinate_search(&params, 5, 12, |x| {
            let (u, v) = (x[0] - 1.3, x[1] + 0.4);
            Ok(Some(u * u + 2.0 * v * v + 0.5 * u * v + 7.0))
        })
        .unwrap();
        assert!(
            (x[0] - 1.3).abs() < 0.02 && (x[1] + 0.4).abs() < 0.02,
            "{x:?}"
        );
        assert!((best.unwrap() - 7.0).abs() < 1e-3);
        // No point is evaluated twice.
        for (i, t) in trials.iter().enumerate() {
            assert!(trials[..i].iter().all(|u| u.x != t.x));
        }
    }

    #[test]
    fn coordinate_search_respects_constraints() {
        // Minimum of x² at 0, but x < 0.5 is infeasible: the best is the smallest feasible
        // grid point at or above 0.5.
        let params = vec!["x=-1:3".parse::<Param>().unwrap()];
        let (x, best, _) =
            coordinate_search(&params, 9, 8, |x| Ok((x[0] >= 0.5).then_some(x[0] * x[0]))).unwrap();
        assert!(x[0] >= 0.5 && x[0] < 0.52, "{x:?}");
        assert!((best.unwrap() - x[0] * x[0]).abs() < 1e-12);
    }

    #[test]
    fn bisection_finds_the_threshold() {
        let (v, tried) = highest_passing(50.0, 1000.0, 50.0, 1.0, |r| Ok(r <= 437.2)).unwrap();
        let v = v.unwrap();
        assert!(v <= 437.2 && v > 436.2, "{v}");
        assert!(tried.len() <= 20 + 6, "{}", tried.len());
        // Not monotonic: a failing band (a resonance) between passing ones. The ceiling is
        // the top of the first passing range; the grid is still evaluated to its end.
        let ok = |r: f64| !(212.0..=260.0).contains(&r) && r <= 437.2;
        let (v, tried) = highest_passing(50.0, 1000.0, 50.0, 1.0, |r| Ok(ok(r))).unwrap();
        let v = v.unwrap();
        assert!(v < 212.0 && v > 211.0, "{v}");
        assert!(tried.iter().any(|t| t.0 == 1000.0));
        assert_eq!(
            highest_passing(50.0, 1000.0, 50.0, 1.0, |r| Ok(r > 60.0))
                .unwrap()
                .0,
            None
        );
        assert_eq!(
            highest_passing(100.0, 1000.0, 100.0, 1.0, |_| Ok(false))
                .unwrap()
                .0,
            None
        );
        assert_eq!(
            highest_passing(100.0, 1000.0, 100.0, 1.0, |_| Ok(true))
                .unwrap()
                .0,
            Some(1000.0)
        );
    }

    #[test]
    fn parameters_and_objectives_parse_with_clear_errors() {
        let p: Param = "tuning.fd.k1=0:8".parse().unwrap();
        assert_eq!((p.key.as_str(), p.lo, p.hi), ("tuning.fd.k1", 0.0, 8.0));
        let e = |s: &str| s.parse::<Param>().unwrap_err().to_string();
        assert_eq!(e("k1=3:1"), "parameter 'k1=3:1': empty range 3..1");
        assert_eq!(e("k1=a:1"), "parameter 'k1=a:1': 'a' is not a number");
        let pair = settings_of(&["a.b[]=1:2".parse().unwrap()], &[1.5]);
        assert_eq!(pair[0].to_string(), "a.b=[1.5, 1.5]");
        let o: Objective = "window_error_rms_um@0.6:0.9".parse().unwrap();
        assert_eq!((o.from, o.to), (0.6, 0.9));
        assert!("nope@0:1"
            .parse::<Objective>()
            .unwrap_err()
            .to_string()
            .starts_with("objective 'nope@0:1': unknown metric 'nope'"));
    }
}
