//! Studies whose trials are independent, so that they spread over shards (machines, an
//! Indexed Job's pods) and local threads: a tuning study as the full grid of its parameter
//! box (`--search grid`), a ceiling study as the scan alone (`--search scan`). The default
//! searches refine around what they found so far and are sequential by nature.
//!
//! Trial k of a study has the stable id of its point (the settings' text, or the speed), and
//! belongs to the shard of that id's hash ([`Shard::contains`]): adding a parameter value
//! does not move the others. Each shard writes `study.json` (the study's description and its
//! trials' results, no wall times); [`merge_studies`] checks that the shards describe the
//! same study and together hold every trial once, and writes what the unsharded study writes,
//! the same bytes: one function ([`finish`]) writes both.

use super::*;
use crate::shard::{self, Shard};
use anyhow::bail;
use can_protocol::error::UnknownName;
use serde::{Deserialize, Serialize};

/// How `hil tune` searches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TuneSearch {
    /// [`coordinate_search`]: refines around the best point; sequential.
    Coordinate,
    /// Every point of the grid, `points` values per parameter: independent trials.
    Grid,
}

impl std::str::FromStr for TuneSearch {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<TuneSearch, UnknownName> {
        match s {
            "coordinate" => Ok(TuneSearch::Coordinate),
            "grid" => Ok(TuneSearch::Grid),
            _ => Err(UnknownName::new("search", s, ["coordinate", "grid"])),
        }
    }
}

/// How `hil ceiling` searches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CeilingSearch {
    /// [`highest_passing`]: the scan, then a bisection; sequential.
    Bisect,
    /// The scan alone (the ceiling to within one step): independent trials.
    Scan,
}

impl std::str::FromStr for CeilingSearch {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<CeilingSearch, UnknownName> {
        match s {
            "bisect" => Ok(CeilingSearch::Bisect),
            "scan" => Ok(CeilingSearch::Scan),
            _ => Err(UnknownName::new("search", s, ["bisect", "scan"])),
        }
    }
}

/// Where and how a study's independent trials run.
#[derive(Clone, Copy, Debug)]
pub struct Spread {
    /// The trials of this shard only.
    pub shard: Shard,
    /// Local parallel runs.
    pub jobs: usize,
}

/// One trial's result as `study.json` keeps it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Record {
    /// Position in the study's list of points.
    index: usize,
    /// Stable id (what the shard is chosen by).
    id: String,
    /// The point: parameter values, or [speed in rpm].
    x: Vec<f64>,
    /// Tuning: the objective (None: infeasible).
    value: Option<f64>,
    /// Ceiling: every check passed.
    pass: bool,
    /// Ceiling: the failed checks, as text.
    failed: Vec<String>,
    /// Ceiling: each check's (metric, value; None when not a number).
    checks: Vec<(String, Option<f64>)>,
}

/// The two studies with independent trials (`study.json` writes "tune" or "ceiling").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
enum Kind {
    Tune,
    Ceiling,
}

/// What a shard (or the whole study) wrote: its description, then its trials.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct StudyFile {
    /// Which study.
    study: Kind,
    /// The scenario's name.
    scenario: String,
    /// The space searched, as text (parameters and objective, or the speed range).
    space: String,
    /// Number of points in the whole study.
    total: usize,
    /// Tuning: the parameters (the result's settings are made from them).
    params: Vec<Param>,
    /// The header of the study's table (trials.csv or speeds.csv).
    header: String,
    /// The shard this file holds ("1/1": all of it).
    shard: String,
    /// Tuning: the objective at the scenario's own settings (in the shard that ran it).
    baseline: Option<Record>,
    /// Its trials, by index.
    trials: Vec<Record>,
}

/// The full grid of `points` values per parameter (the first parameter varies slowest).
pub fn grid_points(params: &[Param], points: usize) -> Vec<Vec<f64>> {
    let points = points.max(2);
    let mut out = vec![Vec::new()];
    for p in params {
        let step = (p.hi - p.lo) / (points - 1) as f64;
        out = out
            .into_iter()
            .flat_map(|x| {
                (0..points).map(move |k| {
                    let mut x = x.clone();
                    x.push(p.lo + step * k as f64);
                    x
                })
            })
            .collect();
    }
    out
}

fn settings_text(params: &[Param], x: &[f64]) -> String {
    settings_of(params, x)
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(" ")
}

/// Run the trials of this shard on `jobs` threads (each on its own runtime), in index order.
fn run_points<T: Sync>(
    items: &[(usize, T)],
    jobs: usize,
    f: impl Fn(&tokio::runtime::Runtime, usize, &T) -> anyhow::Result<Record> + Sync,
) -> anyhow::Result<Vec<Record>> {
    let results = shard::parallel(
        jobs,
        items,
        can_protocol::shell::stop_requested,
        |(k, item)| -> anyhow::Result<Record> { f(&trial_runtime()?, *k, item) },
    );
    let mut out = Vec::new();
    for r in results {
        match r {
            Some(r) => out.push(r?),
            None => bail!("interrupted"),
        }
    }
    Ok(out)
}

/// A tuning study over the full grid, the trials of `spread.shard` on `spread.jobs` threads.
/// Unsharded it writes what [`tune`] writes (`trials.csv`, and `best.toml` from the caller)
/// and returns the result; a shard writes `study.json` and its own `trials.csv` and returns
/// None (its best is not the study's: [`merge_studies`] picks that).
pub fn tune_grid(
    base: &Scenario,
    params: &[Param],
    objective: &Objective,
    points: usize,
    opts: &StudyOptions,
    spread: Spread,
) -> anyhow::Result<Option<TuneResult>> {
    std::fs::create_dir_all(&opts.out).with_context(|| format!("{}", opts.out.display()))?;
    let sc = with_objective(base, objective);
    let grid = grid_points(params, points);
    let mut items: Vec<(usize, Vec<f64>)> = grid
        .iter()
        .enumerate()
        .filter(|(_, x)| spread.shard.contains(&settings_text(params, x)))
        .map(|(k, x)| (k, x.clone()))
        .collect();
    const BASELINE: usize = usize::MAX;
    if spread.shard.contains("baseline") {
        items.push((BASELINE, Vec::new()));
    }
    eprintln!(
        "tune {}: {} of {} trials in shard {}, {} at a time",
        base.name,
        items.len(),
        grid.len() + 1,
        spread.shard,
        spread.jobs
    );
    let mut records = run_points(&items, spread.jobs, |rt, k, x| {
        let (id, dir, trial) = if k == BASELINE {
            ("baseline".to_string(), "baseline".to_string(), sc.clone())
        } else {
            (
                settings_text(params, x),
                format!("trial-{k:03}"),
                sc.with_settings(&settings_of(params, x))?,
            )
        };
        let o = run_trial(rt, &trial, &opts.out.join(&dir), opts.keep, &opts.dut)?;
        let value = objective_of(&o, objective);
        eprintln!(
            "  {dir}: {id} → {}",
            value.map_or("infeasible".into(), |v| format!("{v:.4}"))
        );
        Ok(Record {
            index: k,
            id,
            x: x.clone(),
            value,
            pass: o.pass,
            failed: Vec::new(),
            checks: Vec::new(),
        })
    })?;
    let baseline = records
        .iter()
        .position(|r| r.index == BASELINE)
        .map(|k| records.remove(k));
    let study = StudyFile {
        study: Kind::Tune,
        scenario: base.name.clone(),
        space: format!(
            "grid of {points} per parameter: {}; minimise {}@{}:{}",
            params
                .iter()
                .map(|p| format!("{}={}:{}", p.key, p.lo, p.hi))
                .collect::<Vec<_>>()
                .join(" "),
            objective.metric,
            objective.from,
            objective.to
        ),
        total: grid.len(),
        params: params.to_vec(),
        header: params_header(params, objective),
        shard: spread.shard.to_string(),
        baseline,
        trials: records,
    };
    finish(&study, &opts.out).map(|r| r.and_then(Finished::tune))
}

/// A ceiling study as the scan alone, the speeds of `spread.shard` on `spread.jobs` threads:
/// the ceiling to within one step. Unsharded it writes `speeds.csv` as [`ceiling`] does and
/// returns the result; a shard writes `study.json` and returns None.
pub fn ceiling_scan(
    base: &Scenario,
    (lo, hi, step): (f64, f64, f64),
    opts: &StudyOptions,
    spread: Spread,
) -> anyhow::Result<Option<CeilingResult>> {
    std::fs::create_dir_all(&opts.out).with_context(|| format!("{}", opts.out.display()))?;
    let grid = scan_grid(lo, hi, step);
    let items: Vec<(usize, f64)> = grid
        .iter()
        .enumerate()
        .filter(|(_, rpm)| spread.shard.contains(&format!("{rpm} rpm")))
        .map(|(k, rpm)| (k, *rpm))
        .collect();
    eprintln!(
        "ceiling {}: {} of {} speeds in shard {}, {} at a time",
        base.name,
        items.len(),
        grid.len(),
        spread.shard,
        spread.jobs
    );
    let records = run_points(&items, spread.jobs, |rt, k, &rpm| {
        let t = speed_trial(rt, base, rpm, opts)?;
        Ok(Record {
            index: k,
            id: format!("{rpm} rpm"),
            x: vec![rpm],
            value: None,
            pass: t.pass,
            failed: t.failed,
            checks: t
                .values
                .into_iter()
                .map(|(m, v)| (m, Some(v).filter(|v| v.is_finite())))
                .collect(),
        })
    })?;
    let study = StudyFile {
        study: Kind::Ceiling,
        scenario: base.name.clone(),
        space: format!("scan {lo}..{hi} rpm every {step} rpm"),
        total: grid.len(),
        params: Vec::new(),
        header: speeds_header(base),
        shard: spread.shard.to_string(),
        baseline: None,
        trials: records,
    };
    finish(&study, &opts.out).map(|r| r.and_then(Finished::ceiling))
}

/// What a whole study found.
pub enum Finished {
    /// A tuning study.
    Tune(TuneResult),
    /// A ceiling study.
    Ceiling(CeilingResult),
}

impl Finished {
    fn tune(self) -> Option<TuneResult> {
        match self {
            Finished::Tune(t) => Some(t),
            Finished::Ceiling(_) => None,
        }
    }
    fn ceiling(self) -> Option<CeilingResult> {
        match self {
            Finished::Ceiling(c) => Some(c),
            Finished::Tune(_) => None,
        }
    }
}

/// Write a study's files into `out`: always `study.json`; with every trial present, the
/// study's table (`trials.csv` with its header, or `speeds.csv`) and its result. A shard's
/// table holds its own trials and gives no result.
fn finish(study: &StudyFile, out: &Path) -> anyhow::Result<Option<Finished>> {
    let path = out.join("study.json");
    std::fs::write(&path, serde_json::to_string_pretty(study)? + "\n")
        .with_context(|| path.display().to_string())?;
    let whole = study.trials.len() == study.total;
    if study.study == Kind::Tune {
        let trials: Vec<Trial> = study
            .trials
            .iter()
            .map(|r| Trial {
                x: r.x.clone(),
                value: r.value,
            })
            .collect();
        write_trials_csv(&out.join("trials.csv"), &study.header, &trials)?;
        if !whole {
            return Ok(None);
        }
        // The smallest objective; among equals the first in grid order (as the coordinate
        // search keeps the first of equals).
        let mut best: Option<&Trial> = None;
        for t in &trials {
            if let Some(v) = t.value {
                if best.is_none_or(|b| b.value.is_none_or(|bv| v < bv)) {
                    best = Some(t);
                }
            }
        }
        let params = &study.params;
        let (x, value) = match best {
            Some(t) => (t.x.clone(), t.value),
            None => (params.iter().map(|p| 0.5 * (p.lo + p.hi)).collect(), None),
        };
        Ok(Some(Finished::Tune(TuneResult {
            best: settings_of(params, &x),
            value,
            baseline: study.baseline.as_ref().and_then(|b| b.value),
            trials,
        })))
    } else {
        let tried: Vec<SpeedTrial> = study
            .trials
            .iter()
            .map(|r| SpeedTrial {
                rpm: r.x[0],
                pass: r.pass,
                failed: r.failed.clone(),
                values: r
                    .checks
                    .iter()
                    .map(|(m, v)| (m.clone(), v.unwrap_or(f64::NAN)))
                    .collect(),
            })
            .collect();
        write_speeds_csv(&out.join("speeds.csv"), &study.header, &tried)?;
        if !whole {
            return Ok(None);
        }
        let results: Vec<(f64, bool)> = tried.iter().map(|t| (t.rpm, t.pass)).collect();
        Ok(Some(Finished::Ceiling(CeilingResult {
            rpm: top_of_scan(&results).map(|(_, rpm)| rpm),
            tried,
        })))
    }
}

/// Merge the `study.json` of shards (directories) into `out`: the same study (description
/// and size), every trial exactly once; writes what the unsharded study writes and returns
/// its result.
pub fn merge_studies(dirs: &[PathBuf], out: &Path) -> anyhow::Result<Finished> {
    let mut merged: Option<StudyFile> = None;
    for d in dirs {
        let path = d.join("study.json");
        let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
        let s: StudyFile = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a study.json", path.display()))?;
        match &mut merged {
            None => merged = Some(s),
            Some(m) => {
                let what = |s: &StudyFile| {
                    (
                        s.study,
                        s.scenario.clone(),
                        s.space.clone(),
                        s.total,
                        s.header.clone(),
                    )
                };
                if what(m) != what(&s) {
                    bail!(
                        "{}: another study ({:?} of {}, {}) than {:?} of {} ({})",
                        path.display(),
                        s.study,
                        s.scenario,
                        s.space,
                        m.study,
                        m.scenario,
                        m.space
                    );
                }
                if m.baseline.is_some() && s.baseline.is_some() {
                    bail!(
                        "{}: the baseline is in two shards (overlapping shards?)",
                        path.display()
                    );
                }
                m.baseline = m.baseline.take().or(s.baseline);
                m.trials.extend(s.trials);
            }
        }
    }
    let Some(mut m) = merged else {
        bail!("no study directories given");
    };
    m.trials.sort_by_key(|r| r.index);
    if let Some(w) = m.trials.windows(2).find(|w| w[0].index == w[1].index) {
        bail!(
            "trial {} ({}) is in two shards (overlapping shards?)",
            w[0].index,
            w[0].id
        );
    }
    if m.trials.len() != m.total {
        let have: std::collections::BTreeSet<usize> = m.trials.iter().map(|r| r.index).collect();
        let missing: Vec<String> = (0..m.total)
            .filter(|k| !have.contains(k))
            .take(10)
            .map(|k| k.to_string())
            .collect();
        bail!(
            "{} of {} trials are missing (a shard not given?): trial {}{}",
            m.total - m.trials.len(),
            m.total,
            missing.join(", "),
            if m.total - m.trials.len() > missing.len() {
                ", …"
            } else {
                ""
            }
        );
    }
    if m.study == Kind::Tune && m.baseline.is_none() {
        bail!("the baseline trial is in no shard given (a shard missing?)");
    }
    m.shard = Shard::ALL.to_string();
    std::fs::create_dir_all(out).with_context(|| out.display().to_string())?;
    finish(&m, out)?.ok_or_else(|| anyhow::anyhow!("incomplete study"))
}

/// Whether a directory holds a study's `study.json` (what `hil merge` tells studies by).
pub fn is_study(dir: &Path) -> bool {
    dir.join("study.json").is_file()
}
