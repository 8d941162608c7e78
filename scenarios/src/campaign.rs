//! Campaigns: many runs of one base scenario with randomised faults, speed, profile and
//! spindle tolerances, each checked against invariants, failing runs shrunk to a minimal
//! reproducer (docs/architecture.md §7.6).
//!
//! A run is a function of (campaign file, index) alone: its random source is
//! [`plant_emulator::rng::Rng`] seeded with [`run_seed`]`(seed, index)`, and its draws come
//! in a fixed order, each item taking exactly one uniform number whether its distribution
//! needs it or not (so a fixed value or a short class list never shifts the others):
//!
//! 1. profile (an entry of the list), 2. speed, 3. each spindle setting in key order,
//! 4. the number of faults, 5. per fault: class, target, parameter, start, duration.
//!
//! [`Campaign::expand`] gives the run's [`RunSpec`]; [`Campaign::render`] turns it into a
//! scenario file (the base scenario's TOML with the draws applied and the invariants as
//! `[[check]]`s) that `hil run` loads and reproduces the run with.

use crate::metrics::Metric;
use crate::run::RunOutcome;
use crate::scenario::{Scenario, ScenarioError};
use crate::shard::{self};
use plant_emulator::faults::{Fault, FaultClass, ALL_CLASSES};
use plant_emulator::rng::Rng;
use serde::Deserialize;
use std::path::{Path, PathBuf};

mod execute;
mod file;
use file::set_dotted;
mod shrink;

pub use execute::{failed_invariants, run_campaign, run_dir, CampaignOptions};
pub use shrink::{shrink, ShrinkContext, Shrunk};

/// The name of the invariant a run fails when it did not end as planned (a process crashed,
/// the simulation stalled): every run must complete.
pub const RUN_COMPLETES: &str = "run completes";

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct File {
    description: String,
    base: PathBuf,
    runs: u64,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    keep_base_checks: bool,
    profile: Option<toml::Value>,
    speed_rpm: Option<toml::Value>,
    fault: Option<FaultFile>,
    #[serde(default)]
    spindle_settings: toml::Table,
    #[serde(default)]
    invariant: Vec<toml::Table>,
    #[serde(default)]
    record: Vec<String>,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct FaultFile {
    classes: toml::Value,
    count: Option<toml::Value>,
    at_s: toml::Value,
    duration_s: Option<toml::Value>,
    #[serde(default)]
    param: toml::Table,
    #[serde(default)]
    target: toml::Table,
}

/// A distribution of one number.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Dist {
    /// Always this value.
    Fixed(f64),
    /// Uniform in [lo, hi].
    Uniform(f64, f64),
    /// Log-uniform in [lo, hi] (0 < lo): uniform in ln x.
    LogUniform(f64, f64),
}

impl Dist {
    /// The value at the uniform number u ∈ [0, 1): the inverse of the distribution function.
    pub fn at(self, u: f64) -> f64 {
        match self {
            Dist::Fixed(v) => v,
            Dist::Uniform(lo, hi) => lo + u * (hi - lo),
            Dist::LogUniform(lo, hi) => (lo.ln() + u * (hi.ln() - lo.ln())).exp(),
        }
    }

    /// Smallest and largest value.
    pub fn range(self) -> (f64, f64) {
        match self {
            Dist::Fixed(v) => (v, v),
            Dist::Uniform(lo, hi) | Dist::LogUniform(lo, hi) => (lo, hi),
        }
    }

    /// A number, `{ uniform = [lo, hi] }`, `{ log_uniform = [lo, hi] }` or, with a nominal
    /// value, `{ tolerance_pct = p }` (uniform within ±p % of it).
    fn parse(v: &toml::Value, nominal: Option<f64>) -> Result<Dist, String> {
        let num = |v: &toml::Value| match v {
            toml::Value::Float(f) if f.is_finite() => Some(*f),
            toml::Value::Integer(i) => Some(*i as f64),
            _ => None,
        };
        let expected = if nominal.is_some() {
            "a number, { uniform = [lo, hi] }, { log_uniform = [lo, hi] } or { tolerance_pct = p }"
        } else {
            "a number, { uniform = [lo, hi] } or { log_uniform = [lo, hi] }"
        };
        if let Some(x) = num(v) {
            return Ok(Dist::Fixed(x));
        }
        let toml::Value::Table(t) = v else {
            return Err(format!("expected {expected}, got {v}"));
        };
        if t.len() != 1 {
            return Err(format!("expected {expected}, got {v}"));
        }
        let Some((kind, arg)) = t.iter().next().map(|(k, a)| (k.as_str(), a)) else {
            return Err(format!("expected {expected}, got {v}"));
        };
        let pair = || -> Result<(f64, f64), String> {
            match arg
                .as_array()
                .map(|a| a.iter().map(num).collect::<Vec<_>>())
            {
                Some(v) if v.len() == 2 => match (v[0], v[1]) {
                    (Some(lo), Some(hi)) if lo <= hi => Ok((lo, hi)),
                    (Some(lo), Some(hi)) => Err(format!("{kind}: lo {lo} > hi {hi}")),
                    _ => Err(format!("{kind}: [lo, hi] must be finite numbers")),
                },
                _ => Err(format!("{kind}: expected [lo, hi], got {arg}")),
            }
        };
        match (kind, nominal) {
            ("uniform", _) => pair().map(|(lo, hi)| Dist::Uniform(lo, hi)),
            ("log_uniform", _) => {
                let (lo, hi) = pair()?;
                if lo > 0.0 {
                    Ok(Dist::LogUniform(lo, hi))
                } else {
                    Err(format!("log_uniform: lo must be > 0, got {lo}"))
                }
            }
            ("tolerance_pct", Some(nom)) => match num(arg) {
                Some(p) if (0.0..100.0).contains(&p) => {
                    let (a, b) = (nom * (1.0 - p / 100.0), nom * (1.0 + p / 100.0));
                    Ok(Dist::Uniform(a.min(b), a.max(b)))
                }
                _ => Err(format!("tolerance_pct must be in [0, 100), got {arg}")),
            },
            _ => Err(format!(
                "unknown distribution '{kind}' (expected {expected})"
            )),
        }
    }
}

/// The default parameter distribution of a fault class (SI units, ranges around the fault
/// catalog's scenarios); None for classes without a parameter.
pub fn default_param(class: FaultClass) -> Option<Dist> {
    use FaultClass::*;
    Some(match class {
        LossRandom | CorruptCrc => Dist::Uniform(0.005, 0.2),
        Duplicate => Dist::Uniform(0.01, 0.3),
        ExtraLatency | LatencyJitter => Dist::LogUniform(1e-5, 5e-4),
        SensorNoisy => Dist::LogUniform(2e-7, 5e-6),
        SensorOffset => Dist::Uniform(-3e-5, 3e-5),
        SensorSaturated => Dist::LogUniform(2e-5, 3e-4),
        EncoderMissingCounts => Dist::LogUniform(1e-3, 0.1),
        DcLinkSag => Dist::Uniform(0.3, 0.95),
        CutImpulse => Dist::LogUniform(10.0, 300.0),
        UnbalanceStep => Dist::LogUniform(1e-4, 1e-2),
        LossBurst | Stale | SensorStuck | SensorDead | CoilOpen | BridgeFailure => return None,
    })
}

/// The parameter at which a class does nothing (shrinking moves parameters towards it):
/// the full DC link for a sag, zero for every other class.
pub fn benign_param(class: FaultClass) -> f64 {
    if class == FaultClass::DcLinkSag {
        1.0
    } else {
        0.0
    }
}

/// The seed of run `index` of a campaign with `seed`: splitmix64(splitmix64(seed) ⊕ index).
pub fn run_seed(seed: u64, index: u64) -> u64 {
    shard::splitmix64(shard::splitmix64(seed) ^ index)
}

/// Entry ⌊u·n⌋ of n (u ∈ [0, 1)).
fn pick(u: f64, n: usize) -> usize {
    ((u * n as f64) as usize).min(n.saturating_sub(1))
}

/// What one run of a campaign is: the draws, and what shrinking removed from the base.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSpec {
    /// Index in the campaign.
    pub index: u64,
    /// Bus profile (None: the base scenario's).
    pub profile: Option<String>,
    /// Spin speed of every speed event, rpm (None: the base's).
    pub rpm: Option<f64>,
    /// Faults added to the base's timeline.
    pub faults: Vec<Fault>,
    /// Spindle settings on top of the base's (None-free: removed ones are nominal).
    pub spindle: Vec<(String, f64)>,
    /// Simulated duration, s.
    pub duration: f64,
    /// Base events left out (indices in the base file's order).
    pub dropped_events: Vec<usize>,
}

/// An invariant: a `[[check]]` every run must pass, possibly only for some fault classes.
#[derive(Clone, Debug)]
pub struct Invariant {
    /// Name (the merged table's column, the failure table's row).
    pub name: String,
    check: toml::Table,
    unless: Vec<FaultClass>,
    only: Vec<FaultClass>,
    after_fault: bool,
    /// `min_fault_duration_s`: only faults lasting at least this long count for `only_class`
    /// and `after_fault` (a fault shorter than what its detection needs, e.g. a probe stuck
    /// for fewer than `stuck_samples` readings, cannot be detected, by design).
    min_duration: f64,
}

impl Invariant {
    /// Whether it applies to a run with these faults: not when a fault's class is in
    /// `unless_class`; with `only_class`, only when a fault's class is in it; with
    /// `after_fault`, only when the run has a fault; with `min_fault_duration_s`, only faults
    /// at least that long (or lasting to the end) count for the last two.
    pub fn applies(&self, faults: &[Fault]) -> bool {
        let has = |list: &[FaultClass]| faults.iter().any(|f| list.contains(&f.class));
        let long = |f: &&Fault| f.duration.is_none_or(|d| d >= self.min_duration);
        let counted: Vec<&Fault> = faults.iter().filter(long).collect();
        !has(&self.unless)
            && (self.only.is_empty() || counted.iter().any(|f| self.only.contains(&f.class)))
            && (!self.after_fault || !counted.is_empty())
    }

    /// The check's window in a run: its own `from_s`/`to_s`, or with `after_fault` offsets
    /// from the earliest counted fault's start (see [`Invariant::applies`]); the end at most `duration`. None when it would
    /// start at or after the end.
    fn window(&self, faults: &[Fault], duration: f64) -> Option<(f64, Option<f64>)> {
        let get = |k: &str| self.check.get(k).and_then(toml_num);
        let t0 = if self.after_fault {
            faults
                .iter()
                .filter(|f| f.duration.is_none_or(|d| d >= self.min_duration))
                .map(|f| f.start)
                .fold(f64::INFINITY, f64::min)
        } else {
            0.0
        };
        let from = t0 + get("from_s").unwrap_or(0.0);
        let to = get("to_s").map(|t| (t0 + t).min(duration));
        (from < to.unwrap_or(duration)).then_some((from, to))
    }
}

fn toml_num(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Float(f) => Some(*f),
        toml::Value::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

#[derive(Clone, Debug)]
struct FaultSpec {
    classes: Vec<FaultClass>,
    count: (u32, u32),
    at: Dist,
    duration: Option<Dist>,
    /// Parameter distribution by class (index in ALL_CLASSES).
    params: Vec<Option<Dist>>,
    /// Allowed targets by class.
    targets: Vec<Vec<u8>>,
}

#[derive(Clone, Debug)]
struct SpindleDist {
    key: String,
    dist: Dist,
    nominal: f64,
    integer: bool,
}

/// A loaded campaign file.
#[derive(Clone, Debug)]
pub struct Campaign {
    /// The campaign file.
    pub path: PathBuf,
    /// Its stem (run names are `NAME-00017`).
    pub name: String,
    /// One line.
    pub description: String,
    /// The base scenario.
    pub base: Scenario,
    base_table: toml::Table,
    /// Number of runs.
    pub runs: u64,
    /// Seed.
    pub seed: u64,
    profiles: Vec<String>,
    speed: Option<Dist>,
    faults: Option<FaultSpec>,
    spindle: Vec<SpindleDist>,
    /// Invariants, in file order.
    pub invariants: Vec<Invariant>,
    /// Run-wide metrics recorded as columns of the results table.
    pub record: Vec<Metric>,
}

/// A run's scenario file and what its checks are.
#[derive(Clone, Debug)]
pub struct Rendered {
    /// The scenario file's text.
    pub text: String,
    /// It, loaded.
    pub scenario: Scenario,
    /// Invariant name of each check of the scenario, in order (base checks: `base: METRIC`).
    pub names: Vec<String>,
}

impl Campaign {
    /// The stable id of run `index` (what shards hash).
    pub fn run_id(index: u64) -> String {
        index.to_string()
    }

    /// Run `index`'s draws (module doc: the order).
    pub fn expand(&self, index: u64) -> RunSpec {
        let mut rng = Rng::new(run_seed(self.seed, index));
        let u = rng.uniform();
        let profile = (!self.profiles.is_empty())
            .then(|| self.profiles[pick(u, self.profiles.len())].clone());
        let u = rng.uniform();
        let rpm = self.speed.map(|d| d.at(u));
        let spindle = self
            .spindle
            .iter()
            .map(|s| {
                let x = s.dist.at(rng.uniform());
                (s.key.clone(), if s.integer { x.round() } else { x })
            })
            .collect();
        let u = rng.uniform();
        let mut faults = Vec::new();
        if let Some(fs) = &self.faults {
            let (lo, hi) = fs.count;
            let n = lo + pick(u, (hi - lo + 1) as usize) as u32;
            for _ in 0..n {
                let u: [f64; 5] = std::array::from_fn(|_| rng.uniform());
                let class = fs.classes[pick(u[0], fs.classes.len())];
                let k = class_index(class);
                let targets = &fs.targets[k];
                faults.push(Fault {
                    class,
                    target: targets[pick(u[1], targets.len())],
                    param: fs.params[k].map_or(0.0, |d| d.at(u[2])),
                    start: fs.at.at(u[3]),
                    duration: fs.duration.map(|d| d.at(u[4])),
                });
            }
        }
        RunSpec {
            index,
            profile,
            rpm,
            faults,
            spindle,
            duration: self.base.duration,
            dropped_events: Vec::new(),
        }
    }

    /// The scenario file of a run, written to be read from `path` (which names the
    /// scenario: `path`'s stem).
    pub fn render(&self, spec: &RunSpec, path: &Path) -> Result<Rendered, ScenarioError> {
        let mut t = self.base_table.clone();
        let faults_text = if spec.faults.is_empty() {
            "no fault".to_string()
        } else {
            spec.faults
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        };
        t.insert(
            "description".into(),
            format!(
                "campaign {} run {}: {faults_text} ({})",
                self.name, spec.index, self.base.description
            )
            .into(),
        );
        t.insert("duration_s".into(), spec.duration.into());
        if let Some(p) = &spec.profile {
            t.insert("profile".into(), p.clone().into());
        }
        let mut events: Vec<toml::Value> = match t.remove("event") {
            Some(toml::Value::Array(a)) => a
                .into_iter()
                .enumerate()
                .filter(|(k, _)| !spec.dropped_events.contains(k))
                .map(|(_, e)| e)
                .collect(),
            _ => Vec::new(),
        };
        if let Some(rpm) = spec.rpm {
            for e in &mut events {
                if let Some(e) = e.as_table_mut() {
                    if e.get("action").and_then(|a| a.as_str()) == Some("speed") {
                        e.insert("rpm".into(), rpm.into());
                    }
                }
            }
            if let Some((start, feed)) = self.base.at_speed(rpm)?.cut {
                if let Some(toml::Value::Table(cut)) = t.get_mut("cut") {
                    cut.insert("start_s".into(), start.into());
                    cut.insert("feed_m_per_min".into(), feed.into());
                }
            }
        }
        for f in &spec.faults {
            let mut e = toml::Table::new();
            e.insert("at_s".into(), f.start.into());
            e.insert("action".into(), "fault".into());
            e.insert("class".into(), f.class.to_string().into());
            e.insert("target".into(), i64::from(f.target).into());
            e.insert("param".into(), f.param.into());
            if let Some(d) = f.duration {
                e.insert("duration_s".into(), d.into());
            }
            events.push(toml::Value::Table(e));
        }
        t.insert("event".into(), toml::Value::Array(events));
        if !spec.spindle.is_empty() {
            let mut ss = match t.remove("spindle_settings") {
                Some(toml::Value::Table(s)) => s,
                _ => toml::Table::new(),
            };
            for (key, x) in &spec.spindle {
                let integer = self.spindle.iter().any(|s| &s.key == key && s.integer);
                let s = spindle_setting(key, *x, integer);
                set_dotted(&mut ss, &s.key, s.value);
            }
            t.insert("spindle_settings".into(), toml::Value::Table(ss));
        }
        let names = self.render_checks(spec, &mut t);
        let body = toml::to_string(&t).map_err(|e| ScenarioError::Invalid {
            file: self.path.display().to_string(),
            key: format!("run[{}]", spec.index),
            message: e.to_string(),
        })?;
        let text = format!(
            "# Run {} of campaign {} (seed {}, run seed {:#018x}), expanded by `hil campaign`.\n\
             # `hil run` this file to reproduce the run.\n{body}",
            spec.index,
            self.path.display(),
            self.seed,
            run_seed(self.seed, spec.index)
        );
        let scenario =
            Scenario::from_toml_str(&text, path).map_err(|e| ScenarioError::Invalid {
                file: self.path.display().to_string(),
                key: format!("run[{}]", spec.index),
                message: e.to_string(),
            })?;
        Ok(Rendered {
            text,
            scenario,
            names,
        })
    }

    /// The run's checks into `t`: the base's (if kept) and the invariants that apply to its
    /// faults, over their windows; returns the checks' names in order.
    fn render_checks(&self, spec: &RunSpec, t: &mut toml::Table) -> Vec<String> {
        let mut names: Vec<String> = match t.get("check") {
            Some(toml::Value::Array(a)) => a
                .iter()
                .map(|c| {
                    format!(
                        "base: {}",
                        c.get("metric").and_then(|m| m.as_str()).unwrap_or("?")
                    )
                })
                .collect(),
            _ => Vec::new(),
        };
        let mut checks = match t.remove("check") {
            Some(toml::Value::Array(a)) => a,
            _ => Vec::new(),
        };
        for inv in &self.invariants {
            if !inv.applies(&spec.faults) {
                continue;
            }
            let Some((from, to)) = inv.window(&spec.faults, spec.duration) else {
                continue;
            };
            let mut c = inv.check.clone();
            c.insert("from_s".into(), from.into());
            match to {
                Some(to) => c.insert("to_s".into(), to.into()),
                None => c.remove("to_s"),
            };
            checks.push(toml::Value::Table(c));
            names.push(inv.name.clone());
        }
        if !checks.is_empty() {
            t.insert("check".into(), toml::Value::Array(checks));
        }
        names
    }

    /// The shortest duration shrinking may try for a run failing `invariant`: after the
    /// last event and fault start, the cut's start and the end of the invariant's own
    /// window (a check over a window cut short would fail for want of data, not for the
    /// failure being shrunk), and for a bound on the detection time, the window's start plus
    /// that bound.
    pub fn min_duration(&self, spec: &RunSpec, invariant: &str) -> f64 {
        let period = self.base.profile.period().max(1e-3);
        let mut t = 2.0 * period;
        if let Some(toml::Value::Array(a)) = self.base_table.get("event") {
            for (k, e) in a.iter().enumerate() {
                if !spec.dropped_events.contains(&k) {
                    t = t.max(e.get("at_s").and_then(toml_num).unwrap_or(0.0) + period);
                }
            }
        }
        for f in &spec.faults {
            t = t.max(f.start + period);
        }
        if let Some((start, _)) = self.base.cut {
            t = t.max(start + period);
        }
        if let Some(inv) = self.invariants.iter().find(|i| i.name == invariant) {
            match inv.window(&spec.faults, spec.duration) {
                Some((_, Some(to))) => t = t.max(to),
                // A bound on the time to an answer is observable only in a run that lasts
                // that long after the window's start (a shorter one fails it vacuously).
                Some((from, None))
                    if inv.check.get("metric").and_then(|m| m.as_str())
                        == Some(Metric::DetectTimeMs.name()) =>
                {
                    if let Some(max_ms) = inv.check.get("max").and_then(toml_num) {
                        t = t.max(from + max_ms * 1e-3 + period);
                    }
                }
                _ => {}
            }
        }
        t
    }

    /// What shrinking moves a run towards: the base's speed and the nominal spindle values.
    pub fn shrink_context(&self) -> ShrinkContext {
        let base_rpm = self.base.events.iter().find_map(|e| match e.action {
            crate::scenario::Action::Speed { omega, .. } => {
                Some(plant_emulator::process::to_rpm(omega))
            }
            _ => None,
        });
        ShrinkContext {
            base_rpm,
            nominal: self
                .spindle
                .iter()
                .map(|s| (s.key.clone(), s.nominal))
                .collect(),
            droppable_events: match self.base_table.get("event") {
                Some(toml::Value::Array(a)) => a
                    .iter()
                    .enumerate()
                    .filter(|(_, e)| e.get("action").and_then(|a| a.as_str()) != Some("levitate"))
                    .map(|(k, _)| k)
                    .collect(),
                _ => Vec::new(),
            },
            period: self.base.profile.period(),
        }
    }

    /// The columns of the results table for a run (module `merge` writes them): the draws,
    /// the verdict, each invariant's value (empty when it does not apply), the recorded
    /// metrics.
    fn row(
        &self,
        spec: &RunSpec,
        r: &Rendered,
        o: Option<&RunOutcome>,
        failed: &[String],
        minimal: Option<&str>,
    ) -> Vec<(String, String)> {
        let num = |x: f64| {
            if x.is_finite() {
                x.to_string()
            } else {
                String::new()
            }
        };
        let first = spec.faults.first();
        let mut row = vec![
            ("index".to_string(), spec.index.to_string()),
            ("scenario".into(), r.scenario.name.clone()),
            ("pass".into(), failed.is_empty().to_string()),
            (
                "end".into(),
                o.map_or("error".into(), |o| o.end.to_string()),
            ),
            ("failed".into(), failed.join("; ")),
            ("profile".into(), r.scenario.profile.name().to_string()),
            ("rpm".into(), spec.rpm.map_or(String::new(), num)),
            ("faults".into(), spec.faults.len().to_string()),
            (
                "fault_class".into(),
                first.map_or(String::new(), |f| f.class.to_string()),
            ),
            (
                "fault_target".into(),
                first.map_or(String::new(), |f| f.target.to_string()),
            ),
            (
                "fault_param".into(),
                first.map_or(String::new(), |f| num(f.param)),
            ),
            (
                "fault_at_s".into(),
                first.map_or(String::new(), |f| num(f.start)),
            ),
            (
                "fault_duration_s".into(),
                first.and_then(|f| f.duration).map_or(String::new(), num),
            ),
            (
                "all_faults".into(),
                spec.faults
                    .iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join(" "),
            ),
        ];
        for s in &self.spindle {
            let v = spec
                .spindle
                .iter()
                .find(|(k, _)| *k == s.key)
                .map(|(_, v)| *v);
            row.push((format!("spindle.{}", s.key), v.map_or(String::new(), num)));
        }
        for inv in &self.invariants {
            let v = o.and_then(|o| {
                r.names
                    .iter()
                    .position(|n| *n == inv.name)
                    .and_then(|k| o.checks.get(k))
                    .map(|c| c.value)
            });
            row.push((
                format!("invariant.{}", inv.name),
                v.map_or(String::new(), num),
            ));
        }
        for m in &self.record {
            let v = o.and_then(|o| o.metrics.get(m.name()).copied());
            row.push((format!("metric.{m}"), v.map_or(String::new(), num)));
        }
        row.push(("minimal".into(), minimal.unwrap_or("").to_string()));
        row
    }
}

fn class_index(class: FaultClass) -> usize {
    ALL_CLASSES.iter().position(|c| *c == class).unwrap_or(0)
}

fn spindle_setting(key: &str, x: f64, integer: bool) -> spindle::file::Setting {
    spindle::file::Setting {
        key: key.to_string(),
        value: if integer {
            toml::Value::Integer(x.round() as i64)
        } else {
            toml::Value::Float(x)
        },
    }
}

/// Up to the next millisecond (durations shrinking tries).
fn ceil_ms(x: f64) -> f64 {
    (x * 1e3).ceil() / 1e3
}

/// `x` to `digits` significant digits, as the shortest decimal that prints so.
fn significant(x: f64, digits: usize) -> f64 {
    format!("{:.*e}", digits.saturating_sub(1), x)
        .parse()
        .unwrap_or(x)
}

fn sig2(x: f64) -> f64 {
    significant(x, 2)
}

fn sig3(x: f64) -> f64 {
    significant(x, 3)
}

#[cfg(test)]
mod tests;
