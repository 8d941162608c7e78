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
use crate::shard::{self, Shard};
use anyhow::Context;
use plant_emulator::faults::{parse_target, Fault, FaultClass, ALL_CLASSES};
use plant_emulator::rng::Rng;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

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
}

impl Invariant {
    /// Whether it applies to a run with these faults: not when a fault's class is in
    /// `unless_class`; with `only_class`, only when a fault's class is in it; with
    /// `after_fault`, only when the run has a fault.
    pub fn applies(&self, faults: &[Fault]) -> bool {
        let has = |list: &[FaultClass]| faults.iter().any(|f| list.contains(&f.class));
        !has(&self.unless)
            && (self.only.is_empty() || has(&self.only))
            && (!self.after_fault || !faults.is_empty())
    }

    /// The check's window in a run: its own `from_s`/`to_s`, or with `after_fault` offsets
    /// from the earliest fault's start; the end at most `duration`. None when it would
    /// start at or after the end.
    fn window(&self, faults: &[Fault], duration: f64) -> Option<(f64, Option<f64>)> {
        let get = |k: &str| self.check.get(k).and_then(toml_num);
        let t0 = if self.after_fault {
            faults.iter().map(|f| f.start).fold(f64::INFINITY, f64::min)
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
    /// Read a campaign file: every key and distribution checked, the base scenario loaded,
    /// each invariant loaded as a check of the base. Errors name the file and the key.
    pub fn from_file(path: &Path) -> Result<Campaign, ScenarioError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
            file: file.clone(),
            source: e,
        })?;
        let f: File = spindle::file::parse_toml(&text, &file)?;
        let bad = |key: &str, message: String| ScenarioError::Invalid {
            file: file.clone(),
            key: key.to_string(),
            message,
        };
        let dir = path.parent().unwrap_or(Path::new("."));
        let base_path = dir.join(&f.base);
        let base = Scenario::from_file(&base_path).map_err(|e| bad("base", e.to_string()))?;
        let base_text = std::fs::read_to_string(&base_path)
            .map_err(|e| bad("base", format!("{}: {e}", base_path.display())))?;
        let mut base_table: toml::Table = spindle::file::parse_toml(&base_text, &file)?;
        // The run's file lives elsewhere: the base's relative paths become absolute.
        let base_dir = std::path::absolute(base_path.parent().unwrap_or(Path::new(".")))
            .map_err(|e| bad("base", e.to_string()))?;
        for k in ["spindle", "controller_spindle", "controller"] {
            if let Some(toml::Value::String(p)) = base_table.get_mut(k) {
                *p = base_dir.join(&*p).display().to_string();
            }
        }
        if !f.keep_base_checks {
            base_table.remove("check");
        }
        if f.runs == 0 || f.runs > 10_000_000 {
            return Err(bad(
                "runs",
                format!("must be in 1..=10000000, got {}", f.runs),
            ));
        }
        let profiles = match &f.profile {
            None => Vec::new(),
            Some(toml::Value::String(s)) => vec![s.clone()],
            Some(toml::Value::Array(a)) => a
                .iter()
                .map(|v| v.as_str().map(str::to_string))
                .collect::<Option<Vec<_>>>()
                .filter(|v| !v.is_empty())
                .ok_or_else(|| bad("profile", "expected a list of profile names".into()))?,
            Some(v) => {
                return Err(bad(
                    "profile",
                    format!("expected a name or a list, got {v}"),
                ))
            }
        };
        for p in &profiles {
            p.parse::<can_protocol::Profile>()
                .map_err(|e: String| bad("profile", e))?;
        }
        let speed = match &f.speed_rpm {
            None => None,
            Some(v) => {
                let d = Dist::parse(v, None).map_err(|e| bad("speed_rpm", e))?;
                let (lo, hi) = d.range();
                for rpm in [lo, hi] {
                    base.at_speed(rpm)
                        .map_err(|e| bad("speed_rpm", e.to_string()))?;
                }
                Some(d)
            }
        };
        let faults = match &f.fault {
            None => None,
            Some(ff) => Some(fault_spec(ff, base.duration, &|k, m| bad(k, m))?),
        };
        // Spindle tolerances: leaves are distributions, nominal values from the base's file
        // with the base's own settings.
        let nominal_text = match &base.spindle {
            Some(p) => std::fs::read_to_string(p)
                .map_err(|e| bad("spindle_settings", format!("{}: {e}", p.display())))?,
            None => spindle::NOMINAL_TOML.to_string(),
        };
        let mut nominal_table: toml::Table =
            spindle::file::parse_toml(&nominal_text, "the base's spindle file")?;
        for s in &base.spindle_settings {
            set_dotted(&mut nominal_table, &s.key, s.value.clone());
        }
        let mut spindle = Vec::new();
        for (key, v) in dist_leaves(&f.spindle_settings) {
            let k = format!("spindle_settings.{key}");
            let nominal_value = get_dotted(&nominal_table, &key)
                .ok_or_else(|| bad(&k, "no such number in the base's spindle file".into()))?;
            let integer = matches!(nominal_value, toml::Value::Integer(_));
            let nominal = toml_num(nominal_value).ok_or_else(|| {
                bad(
                    &k,
                    format!("the spindle file's value {nominal_value} is not a number"),
                )
            })?;
            let dist = Dist::parse(&v, Some(nominal)).map_err(|e| bad(&k, e))?;
            let (lo, hi) = dist.range();
            for x in [lo, hi] {
                let mut settings = base.spindle_settings.clone();
                settings.push(spindle_setting(&key, x, integer));
                spindle::Spindle::load(base.spindle.as_deref(), &settings)
                    .map_err(|e| bad(&k, format!("at {x}: {e}")))?;
            }
            spindle.push(SpindleDist {
                key,
                dist,
                nominal,
                integer,
            });
        }
        let mut invariants = Vec::new();
        for (n, t) in f.invariant.iter().enumerate() {
            invariants.push(invariant(t, n, &base_table, &base_path, &|k, m| bad(k, m))?);
        }
        let mut names = std::collections::BTreeSet::new();
        for (n, inv) in invariants.iter().enumerate() {
            if !names.insert(inv.name.clone()) || inv.name == RUN_COMPLETES {
                return Err(bad(
                    &format!("invariant[{n}].name"),
                    format!("'{}' is taken (names must be unique)", inv.name),
                ));
            }
        }
        let record = f
            .record
            .iter()
            .enumerate()
            .map(|(k, m)| {
                let metric: Metric = m.parse().map_err(|e| bad(&format!("record[{k}]"), e))?;
                if metric.needs_probe() {
                    return Err(bad(
                        &format!("record[{k}]"),
                        format!("{metric} needs a probe"),
                    ));
                }
                Ok(metric)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Campaign {
            name: path
                .file_stem()
                .map_or("campaign".into(), |s| s.to_string_lossy().into_owned()),
            path: path.to_path_buf(),
            description: f.description,
            base,
            base_table,
            runs: f.runs,
            seed: f.seed,
            profiles,
            speed,
            faults,
            spindle,
            invariants,
            record,
        })
    }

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

    /// The shortest duration shrinking may try for a run failing `invariant`: after the
    /// last event and fault start, the cut's start and the end of the invariant's own
    /// window (a check over a window cut short would fail for want of data, not for the
    /// failure being shrunk).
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
            if let Some((_, Some(to))) = inv.window(&spec.faults, spec.duration) {
                t = t.max(to);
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
            base_events: match self.base_table.get("event") {
                Some(toml::Value::Array(a)) => a.len(),
                _ => 0,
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

/// The distribution leaves of a nested settings table: (dotted key, value).
fn dist_leaves(t: &toml::Table) -> Vec<(String, toml::Value)> {
    const KINDS: [&str; 3] = ["uniform", "log_uniform", "tolerance_pct"];
    spindle::file::dotted_leaves(t, &|inner| {
        inner.keys().any(|k| KINDS.contains(&k.as_str()))
    })
}

fn get_dotted<'a>(t: &'a toml::Table, key: &str) -> Option<&'a toml::Value> {
    let mut parts = key.split('.');
    let mut v = t.get(parts.next()?)?;
    for p in parts {
        v = v.as_table()?.get(p)?;
    }
    Some(v)
}

fn set_dotted(t: &mut toml::Table, key: &str, value: toml::Value) {
    let parts: Vec<&str> = key.split('.').collect();
    let Some((last, path)) = parts.split_last() else {
        return;
    };
    let mut t = t;
    for p in path {
        let entry = t
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if !entry.is_table() {
            *entry = toml::Value::Table(toml::Table::new());
        }
        let Some(inner) = entry.as_table_mut() else {
            return;
        };
        t = inner;
    }
    t.insert(last.to_string(), value);
}

type Bad<'a> = dyn Fn(&str, String) -> ScenarioError + 'a;

fn classes_of(v: &toml::Value, key: &str, bad: &Bad) -> Result<Vec<FaultClass>, ScenarioError> {
    match v {
        toml::Value::String(s) if s == "all" => Ok(ALL_CLASSES.to_vec()),
        toml::Value::Array(a) if !a.is_empty() => a
            .iter()
            .map(|c| {
                c.as_str()
                    .ok_or_else(|| format!("expected a class name, got {c}"))
                    .and_then(str::parse::<FaultClass>)
                    .map_err(|m| bad(key, m))
            })
            .collect(),
        other => Err(bad(
            key,
            format!("expected \"all\" or a list of fault classes, got {other}"),
        )),
    }
}

fn fault_spec(ff: &FaultFile, duration: f64, bad: &Bad) -> Result<FaultSpec, ScenarioError> {
    let classes = classes_of(&ff.classes, "fault.classes", bad)?;
    let count = match &ff.count {
        None => (1, 1),
        Some(toml::Value::Integer(n)) if (0..=16).contains(n) => (*n as u32, *n as u32),
        Some(toml::Value::Array(a)) => {
            match a.iter().map(|v| v.as_integer()).collect::<Vec<_>>()[..] {
                [Some(lo), Some(hi)] if 0 <= lo && lo <= hi && hi <= 16 => (lo as u32, hi as u32),
                _ => {
                    return Err(bad(
                        "fault.count",
                        format!(
                            "expected [lo, hi] in 0..=16, got {}",
                            toml::Value::Array(a.clone())
                        ),
                    ))
                }
            }
        }
        Some(v) => {
            return Err(bad(
                "fault.count",
                format!("expected 0..=16 or [lo, hi], got {v}"),
            ))
        }
    };
    let at = Dist::parse(&ff.at_s, None).map_err(|e| bad("fault.at_s", e))?;
    let (lo, hi) = at.range();
    if !(lo >= 0.0 && hi < duration) {
        return Err(bad(
            "fault.at_s",
            format!("must lie in [0, {duration}) s (the base's duration), got [{lo}, {hi}]"),
        ));
    }
    let dur = match &ff.duration_s {
        None => None,
        Some(v) => {
            let d = Dist::parse(v, None).map_err(|e| bad("fault.duration_s", e))?;
            if d.range().0 <= 0.0 {
                return Err(bad("fault.duration_s", "must be > 0".into()));
            }
            Some(d)
        }
    };
    let mut params: Vec<Option<Dist>> = ALL_CLASSES.iter().map(|c| default_param(*c)).collect();
    for (name, v) in &ff.param {
        let key = format!("fault.param.{name}");
        let class: FaultClass = name.parse().map_err(|m| bad(&key, m))?;
        if default_param(class).is_none() {
            return Err(bad(&key, format!("{class} takes no parameter")));
        }
        let d = Dist::parse(v, None).map_err(|e| bad(&key, e))?;
        let (lo, hi) = d.range();
        for p in [lo, hi] {
            class.check_param(p).map_err(|m| bad(&key, m))?;
        }
        params[class_index(class)] = Some(d);
    }
    let mut targets: Vec<Vec<u8>> = ALL_CLASSES
        .iter()
        .map(|c| (0..=c.max_target()).collect())
        .collect();
    for (name, v) in &ff.target {
        let key = format!("fault.target.{name}");
        let class: FaultClass = name.parse().map_err(|m| bad(&key, m))?;
        let list = v
            .as_array()
            .filter(|a| !a.is_empty())
            .ok_or_else(|| bad(&key, format!("expected a list of targets, got {v}")))?;
        targets[class_index(class)] = list
            .iter()
            .map(|t| {
                let s = match t {
                    toml::Value::String(s) => s.clone(),
                    other => other.to_string(),
                };
                parse_target(class, &s).map_err(|m| bad(&key, m))
            })
            .collect::<Result<_, _>>()?;
    }
    Ok(FaultSpec {
        classes,
        count,
        at,
        duration: dur,
        params,
        targets,
    })
}

fn invariant(
    t: &toml::Table,
    n: usize,
    base_table: &toml::Table,
    base_path: &Path,
    bad: &Bad,
) -> Result<Invariant, ScenarioError> {
    let key = |k: &str| format!("invariant[{n}].{k}");
    let mut check = t.clone();
    let name = match check.remove("name") {
        Some(toml::Value::String(s)) if !s.trim().is_empty() => s,
        _ => return Err(bad(&key("name"), "an invariant needs a name".into())),
    };
    let list = |check: &mut toml::Table, k: &str| match check.remove(k) {
        None => Ok(Vec::new()),
        Some(v) => classes_of(&v, &key(k), bad),
    };
    let unless = list(&mut check, "unless_class")?;
    let only = list(&mut check, "only_class")?;
    let after_fault = match check.remove("after_fault") {
        None => false,
        Some(toml::Value::Boolean(b)) => b,
        Some(v) => {
            return Err(bad(
                &key("after_fault"),
                format!("expected true or false, got {v}"),
            ))
        }
    };
    if check.contains_key("report_only") {
        return Err(bad(
            &key("report_only"),
            "an invariant is a requirement, not a report row".into(),
        ));
    }
    // The check syntax and evaluation are the scenario's: load it as the base's only check.
    let mut probe = base_table.clone();
    probe.remove("check");
    probe.insert(
        "check".into(),
        toml::Value::Array(vec![toml::Value::Table(check.clone())]),
    );
    let text = toml::to_string(&probe).map_err(|e| bad(&key("metric"), e.to_string()))?;
    Scenario::from_toml_str(&text, base_path).map_err(|e| {
        let msg = e
            .to_string()
            .replace("check[0]", &format!("invariant[{n}]"));
        bad(&format!("invariant[{n}]"), msg)
    })?;
    Ok(Invariant {
        name,
        check,
        unless,
        only,
        after_fault,
    })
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

/// What shrinking moves a run towards.
#[derive(Clone, Debug, Default)]
pub struct ShrinkContext {
    /// The base's first speed, rpm.
    pub base_rpm: Option<f64>,
    /// Nominal spindle values by key.
    pub nominal: BTreeMap<String, f64>,
    /// Number of events of the base.
    pub base_events: usize,
    /// Control period, s (the shortest fault duration tried).
    pub period: f64,
}

/// The outcome of shrinking.
#[derive(Clone, Debug)]
pub struct Shrunk {
    /// The smallest run found that still fails.
    pub spec: RunSpec,
    /// Candidates evaluated (runs).
    pub tried: usize,
    /// Candidates accepted.
    pub accepted: usize,
}

/// Shrink a failing run: greedy passes that each try to drop a fault, drop a base event,
/// shorten the duration (bisection down to `min_duration`), shorten each fault and move its
/// parameter towards the benign value, put the speed and profile back to the base's and the
/// spindle settings back to nominal (bisection when the whole step does not fail), keeping a
/// change whenever `fails` says the candidate still fails the same invariant. Passes repeat
/// until one changes nothing or `budget` candidates were evaluated. `fails` returns None for
/// a candidate that is not a valid scenario (not counted).
pub fn shrink(
    start: &RunSpec,
    ctx: &ShrinkContext,
    budget: usize,
    min_duration: impl Fn(&RunSpec) -> f64,
    mut fails: impl FnMut(&RunSpec) -> anyhow::Result<Option<bool>>,
) -> anyhow::Result<Shrunk> {
    let mut cur = start.clone();
    let tried = std::cell::Cell::new(0usize);
    let accepted = std::cell::Cell::new(0usize);
    // Try a candidate: true keeps it.
    let mut attempt = |cand: RunSpec, cur: &mut RunSpec| -> anyhow::Result<bool> {
        if tried.get() >= budget || cand == *cur {
            return Ok(false);
        }
        match fails(&cand)? {
            None => Ok(false),
            Some(f) => {
                tried.set(tried.get() + 1);
                if f {
                    accepted.set(accepted.get() + 1);
                    *cur = cand;
                }
                Ok(f)
            }
        }
    };
    // Bisect a number from `value` (fails) towards `target` (assumed not to): `steps`
    // halvings, each kept when it still fails.
    // halvings, each kept when it still fails; candidates are rounded by `round` (short
    // numbers in the reproducer, and a search that stops once rounding repeats a value).
    fn bisect(
        steps: usize,
        (target, value): (f64, f64),
        round: fn(f64) -> f64,
        set: &dyn Fn(&mut RunSpec, f64),
        cur: &mut RunSpec,
        attempt: &mut dyn FnMut(RunSpec, &mut RunSpec) -> anyhow::Result<bool>,
    ) -> anyhow::Result<()> {
        let (mut lo, mut hi) = (target, value);
        for _ in 0..steps {
            let mid = round(0.5 * (lo + hi));
            if mid == hi || mid == lo {
                break;
            }
            let mut cand = cur.clone();
            set(&mut cand, mid);
            if attempt(cand, cur)? {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        Ok(())
    }
    loop {
        let before = cur.clone();
        for k in (0..cur.faults.len()).rev() {
            let mut cand = cur.clone();
            cand.faults.remove(k);
            attempt(cand, &mut cur)?;
        }
        for k in 0..ctx.base_events {
            if !cur.dropped_events.contains(&k) {
                let mut cand = cur.clone();
                cand.dropped_events.push(k);
                cand.dropped_events.sort_unstable();
                attempt(cand, &mut cur)?;
            }
        }
        let floor = min_duration(&cur);
        if cur.duration > floor + 1e-9 {
            let d = cur.duration;
            bisect(
                4,
                (floor, d),
                ceil_ms,
                &|s, v| s.duration = v,
                &mut cur,
                &mut attempt,
            )?;
        }
        for k in 0..cur.faults.len() {
            if let Some(d) = cur.faults[k].duration {
                let p = ctx.period.max(1e-6);
                if d > p {
                    let set = move |s: &mut RunSpec, v: f64| s.faults[k].duration = Some(v);
                    bisect(3, (p, d), sig2, &set, &mut cur, &mut attempt)?;
                }
            }
            let f = cur.faults[k];
            if default_param(f.class).is_some() && f.param != benign_param(f.class) {
                let set = move |s: &mut RunSpec, v: f64| s.faults[k].param = v;
                bisect(
                    3,
                    (benign_param(f.class), f.param),
                    sig2,
                    &set,
                    &mut cur,
                    &mut attempt,
                )?;
            }
        }
        if let Some(rpm) = cur.rpm {
            let mut cand = cur.clone();
            cand.rpm = None;
            if !attempt(cand, &mut cur)? {
                if let Some(base) = ctx.base_rpm {
                    bisect(
                        3,
                        (base, rpm),
                        f64::round,
                        &|s, v| s.rpm = Some(v),
                        &mut cur,
                        &mut attempt,
                    )?;
                }
            }
        }
        if cur.profile.is_some() {
            let mut cand = cur.clone();
            cand.profile = None;
            attempt(cand, &mut cur)?;
        }
        for key in cur
            .spindle
            .iter()
            .map(|(k, _)| k.clone())
            .collect::<Vec<_>>()
        {
            let Some(k) = cur.spindle.iter().position(|(n, _)| *n == key) else {
                continue;
            };
            let mut cand = cur.clone();
            cand.spindle.remove(k);
            if !attempt(cand, &mut cur)? {
                if let Some(&nominal) = ctx.nominal.get(&key) {
                    let v = cur.spindle[k].1;
                    let set = move |s: &mut RunSpec, x: f64| s.spindle[k].1 = x;
                    bisect(2, (nominal, v), sig3, &set, &mut cur, &mut attempt)?;
                }
            }
        }
        if cur == before || tried.get() >= budget {
            break;
        }
    }
    Ok(Shrunk {
        spec: cur,
        tried: tried.get(),
        accepted: accepted.get(),
    })
}

/// Options of a campaign.
#[derive(Clone, Debug)]
pub struct CampaignOptions {
    /// Output directory: `run-00017/` per run, the merged results beside them.
    pub out: PathBuf,
    /// The runs of this shard only.
    pub shard: Shard,
    /// Local parallel runs.
    pub jobs: usize,
    /// Keep every run's recording and bus log (otherwise metrics, JUnit and logs only).
    pub keep: bool,
    /// Runs shrinking may spend per failing run (0: no shrinking).
    pub shrink_budget: usize,
}

fn run_rendered(r: &Rendered, dir: &Path, keep: bool) -> anyhow::Result<RunOutcome> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    crate::study::run_trial(&rt, &r.scenario, dir, keep)
}

/// The invariants a run failed, `run completes` first.
pub fn failed_invariants(r: &Rendered, o: &RunOutcome) -> Vec<String> {
    let mut failed = Vec::new();
    if !o.end.planned() {
        failed.push(RUN_COMPLETES.to_string());
    }
    for (name, c) in r.names.iter().zip(&o.checks) {
        if !c.counts() && !failed.contains(name) {
            failed.push(name.clone());
        }
    }
    failed
}

/// The directory of run `index` under `out`.
pub fn run_dir(out: &Path, index: u64) -> PathBuf {
    out.join(format!("run-{index:05}"))
}

/// One run of the campaign, with shrinking when it fails: writes the expanded scenario,
/// the run's outputs, `minimal.toml` and `campaign.json` into its directory. Returns the
/// failed invariants.
fn campaign_run(
    c: &Campaign,
    spec: &RunSpec,
    r: &Rendered,
    opts: &CampaignOptions,
) -> anyhow::Result<Vec<String>> {
    let dir = run_dir(&opts.out, spec.index);
    let file = dir.join(format!("{}-{:05}.toml", c.name, spec.index));
    std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
    std::fs::write(&file, &r.text).with_context(|| file.display().to_string())?;
    let outcome = run_rendered(r, &dir, opts.keep);
    let (outcome, failed) = match outcome {
        Ok(o) => {
            let f = failed_invariants(r, &o);
            (Some(o), f)
        }
        Err(e) => {
            std::fs::write(dir.join("error.txt"), format!("{e:#}\n"))?;
            (None, vec![RUN_COMPLETES.to_string()])
        }
    };
    let mut minimal = None;
    let mut shrink_info = serde_json::Value::Null;
    if let (Some(target), true) = (failed.first(), opts.shrink_budget > 0) {
        let mut k = 0usize;
        let shrunk = shrink(
            spec,
            &c.shrink_context(),
            opts.shrink_budget,
            |s| c.min_duration(s, target),
            |cand| {
                k += 1;
                let cdir = dir.join("shrink").join(format!("{k:02}"));
                let path = cdir.join(format!("{}-{:05}-s{k:02}.toml", c.name, spec.index));
                let Ok(cr) = c.render(cand, &path) else {
                    return Ok(None);
                };
                std::fs::create_dir_all(&cdir)?;
                std::fs::write(&path, &cr.text)?;
                let still = match run_rendered(&cr, &cdir, false) {
                    Ok(o) => failed_invariants(&cr, &o).contains(target),
                    Err(_) => target == RUN_COMPLETES,
                };
                Ok(Some(still))
            },
        )?;
        let path = dir.join("minimal.toml");
        let m = c.render(&shrunk.spec, &path)?;
        let events = m.scenario.events.len();
        let text = format!(
            "# Minimal reproducer: still fails invariant '{target}' of campaign {} run {} \
             ({} of {} shrinking runs kept; {events} events, {} s).\n{}",
            c.name, spec.index, shrunk.accepted, shrunk.tried, shrunk.spec.duration, m.text
        );
        std::fs::write(&path, text)?;
        minimal = Some(format!("run-{:05}/minimal.toml", spec.index));
        shrink_info = serde_json::json!({
            "invariant": target,
            "tried": shrunk.tried,
            "accepted": shrunk.accepted,
            "events": events,
            "faults": shrunk.spec.faults.iter().map(ToString::to_string).collect::<Vec<_>>(),
            "duration_s": shrunk.spec.duration,
        });
    }
    let row = c.row(spec, r, outcome.as_ref(), &failed, minimal.as_deref());
    let json = serde_json::json!({
        "campaign": c.name,
        "index": spec.index,
        "id": Campaign::run_id(spec.index),
        "run_seed": run_seed(c.seed, spec.index),
        "scenario": file.file_name().map(|f| f.to_string_lossy().into_owned()),
        "pass": failed.is_empty(),
        "failed": failed,
        "fault_classes": spec.faults.iter().map(|f| f.class.to_string()).collect::<Vec<_>>(),
        "wall_time_s": outcome.as_ref().map_or(0.0, |o| o.wall_time_s),
        "minimal": minimal,
        "shrink": shrink_info,
        "row": row,
    });
    std::fs::write(
        dir.join("campaign.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    Ok(failed)
}

/// Run a campaign's runs of one shard on `jobs` threads: every run is expanded and loaded
/// first (a bad draw fails before anything runs), then run, shrunk if it fails, and the
/// merged results (`crate::merge`) written into the output directory. Prints progress to
/// stderr. Returns the merge's summary.
pub fn run_campaign(c: &Campaign, opts: &CampaignOptions) -> anyhow::Result<crate::merge::Merged> {
    let indices: Vec<u64> = (0..c.runs)
        .filter(|i| opts.shard.contains(&Campaign::run_id(*i)))
        .collect();
    let mut items = Vec::with_capacity(indices.len());
    for &i in &indices {
        let spec = c.expand(i);
        let path = run_dir(&opts.out, i).join(format!("{}-{i:05}.toml", c.name));
        let r = c.render(&spec, &path)?;
        items.push((spec, r));
    }
    std::fs::create_dir_all(&opts.out).with_context(|| opts.out.display().to_string())?;
    let total = items.len();
    eprintln!(
        "campaign {}: {total} of {} runs in shard {}, {} at a time",
        c.name, c.runs, opts.shard, opts.jobs
    );
    let done = AtomicUsize::new(0);
    let failures = AtomicUsize::new(0);
    let t0 = Instant::now();
    let results = shard::parallel(
        opts.jobs,
        &items,
        can_protocol::shell::stop_requested,
        |(spec, r)| {
            let res = campaign_run(c, spec, r, opts);
            let n = done.fetch_add(1, Ordering::SeqCst) + 1;
            let status = match &res {
                Ok(f) if f.is_empty() => "pass".to_string(),
                Ok(f) => {
                    failures.fetch_add(1, Ordering::SeqCst);
                    format!("FAIL {}", f.join("; "))
                }
                Err(e) => {
                    failures.fetch_add(1, Ordering::SeqCst);
                    format!("ERROR {e:#}")
                }
            };
            let el = t0.elapsed().as_secs_f64();
            let eta = el / n as f64 * (total - n) as f64;
            eprintln!(
                "[{n}/{total}] run {} ({}): {status} — {} failed, ETA {eta:.0} s",
                spec.index,
                if spec.faults.is_empty() {
                    "no fault".to_string()
                } else {
                    spec.faults
                        .iter()
                        .map(|f| f.class.to_string())
                        .collect::<Vec<_>>()
                        .join("+")
                },
                failures.load(Ordering::SeqCst)
            );
            res
        },
    );
    for (k, r) in results.into_iter().enumerate() {
        if let Some(Err(e)) = r {
            return Err(e.context(format!("run {}", indices[k])));
        }
    }
    crate::merge::merge(std::slice::from_ref(&opts.out), &opts.out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        std::fs::create_dir_all(dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const BASE: &str = r#"
description = "base"
duration_s = 1.0
[[event]]
at_s = 0.02
action = "levitate"
[[event]]
at_s = 0.1
action = "speed"
rpm = 100.0
[[check]]
metric = "touchdowns"
equals = 0
"#;

    fn campaign(extra: &str) -> Result<Campaign, ScenarioError> {
        // One directory per call: the tests run in parallel.
        static N: AtomicUsize = AtomicUsize::new(0);
        let dir = std::env::temp_dir().join(format!(
            "amb-hil-campaign-unit-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::SeqCst)
        ));
        write(&dir, "base.toml", BASE);
        let p = write(
            &dir,
            "c.toml",
            &format!("description = \"c\"\nbase = \"base.toml\"\nruns = 10\nseed = 5\n{extra}"),
        );
        Campaign::from_file(&p)
    }

    #[test]
    fn draws_follow_the_documented_order() {
        let c = campaign(
            r#"
profile = ["fd", "classic"]
speed_rpm = { uniform = [50.0, 250.0] }
[fault]
classes = ["sensor_stuck", "dc_link_sag"]
count = [1, 2]
at_s = { uniform = [0.3, 0.7] }
duration_s = { log_uniform = [0.001, 0.1] }
[spindle_settings]
rotor.mass_kg = { tolerance_pct = 5.0 }
sensors.encoder_counts = { uniform = [16000, 17000] }
[[invariant]]
name = "no touchdown"
metric = "touchdowns"
equals = 0
"#,
        )
        .unwrap();
        for index in [0, 3, 7] {
            // The draws by hand from the documented seed and order.
            let seed = shard::splitmix64(shard::splitmix64(5) ^ index);
            let mut rng = Rng::new(seed);
            let u: Vec<f64> = (0..16).map(|_| rng.uniform()).collect();
            let s = c.expand(index);
            assert_eq!(
                s.profile.as_deref(),
                Some(if u[0] < 0.5 { "fd" } else { "classic" })
            );
            assert!((s.rpm.unwrap() - (50.0 + 200.0 * u[1])).abs() < 1e-9);
            // Spindle keys in key order: rotor.mass_kg, then sensors.encoder_counts.
            assert_eq!(s.spindle[0].0, "rotor.mass_kg");
            assert!((s.spindle[0].1 - (9.5 + 1.0 * u[2])).abs() < 1e-9);
            assert_eq!(s.spindle[1].1, (16000.0 + 1000.0 * u[3]).round());
            let n = if u[4] < 0.5 { 1 } else { 2 };
            assert_eq!(s.faults.len(), n);
            for (k, f) in s.faults.iter().enumerate() {
                let v = &u[5 + 5 * k..];
                let stuck = v[0] < 0.5;
                assert_eq!(
                    f.class,
                    if stuck {
                        FaultClass::SensorStuck
                    } else {
                        FaultClass::DcLinkSag
                    }
                );
                // Five probes for a stuck sensor, one target for a sag.
                assert_eq!(f.target, if stuck { (v[1] * 5.0) as u8 } else { 0 });
                let param = if stuck { 0.0 } else { 0.3 + 0.65 * v[2] };
                assert!((f.param - param).abs() < 1e-12);
                assert!((f.start - (0.3 + 0.4 * v[3])).abs() < 1e-12);
                let d = (0.001f64.ln() + v[4] * (0.1f64.ln() - 0.001f64.ln())).exp();
                assert!((f.duration.unwrap() - d).abs() < 1e-12);
            }
            // Reproducible from (campaign, index) alone.
            assert_eq!(c.expand(index), s);
        }
    }

    #[test]
    fn a_rendered_run_is_the_base_with_the_draws_and_the_invariants() {
        let c = campaign(
            r#"
[fault]
classes = ["loss_burst"]
at_s = 0.5
duration_s = 0.002
[fault.target]
loss_burst = ["to_controller"]
[[invariant]]
name = "no touchdown"
unless_class = ["sensor_dead"]
metric = "touchdowns"
equals = 0
[[invariant]]
name = "sensor loss only"
only_class = ["sensor_dead"]
metric = "touchdowns"
max = 1
[[invariant]]
name = "recovers"
after_fault = true
from_s = 0.1
to_s = 0.3
metric = "final_state"
equals = 3
"#,
        )
        .unwrap();
        let s = c.expand(4);
        assert_eq!(
            s.faults,
            vec![Fault {
                class: FaultClass::LossBurst,
                target: 1,
                param: 0.0,
                start: 0.5,
                duration: Some(0.002)
            }]
        );
        let dir =
            std::env::temp_dir().join(format!("amb-hil-campaign-render-{}", std::process::id()));
        let path = dir.join("c-00004.toml");
        let r = c.render(&s, &path).unwrap();
        let sc = &r.scenario;
        assert_eq!(sc.name, "c-00004");
        // The base's own check is dropped (keep_base_checks = false); "sensor loss only" does
        // not apply to a loss burst; "recovers" is over [0.6, 0.8] s.
        assert_eq!(r.names, vec!["no touchdown", "recovers"]);
        assert_eq!(sc.checks.len(), 2);
        assert_eq!((sc.checks[1].from, sc.checks[1].to), (0.6, 0.8));
        assert_eq!(sc.events.len(), 3);
        assert_eq!(sc.plant_faults()[0].to_string(), "loss_burst:1:0@0.5+0.002");
        // What is written loads to the same scenario.
        write(&dir, "c-00004.toml", &r.text);
        let again = Scenario::from_file(&path).unwrap();
        assert_eq!(again.events, sc.events);
        assert_eq!(again.checks, sc.checks);
    }

    #[test]
    fn bad_campaigns_name_the_key() {
        for (extra, key) in [
            ("colour = 1", "colour"),
            ("[fault]\nclasses = [\"sensor_stuk\"]\nat_s = 0.5", "fault.classes"),
            ("[fault]\nclasses = \"all\"\nat_s = 1.5", "fault.at_s"),
            ("[fault]\nclasses = \"all\"\nat_s = { gauss = [0, 1] }", "fault.at_s"),
            (
                "[fault]\nclasses = \"all\"\nat_s = 0.5\n[fault.param]\nloss_random = { uniform = [0.1, 2.0] }",
                "fault.param.loss_random",
            ),
            (
                "[fault]\nclasses = \"all\"\nat_s = 0.5\n[fault.param]\nsensor_stuck = 1.0",
                "fault.param.sensor_stuck",
            ),
            ("[spindle_settings]\nrotor.mass_lb = { tolerance_pct = 5 }", "spindle_settings.rotor.mass_lb"),
            ("[spindle_settings]\nrotor.mass_kg = { uniform = [-1.0, 10.0] }", "spindle_settings.rotor.mass_kg"),
            ("speed_rpm = { log_uniform = [0.0, 10.0] }", "speed_rpm"),
            ("profile = [\"fd\", \"canopen\"]", "profile"),
            ("[[invariant]]\nmetric = \"touchdowns\"\nequals = 0", "invariant[0].name"),
            ("[[invariant]]\nname = \"x\"\nmetric = \"touchdown\"\nequals = 0", "invariant[0]"),
            ("[[invariant]]\nname = \"x\"\nmetric = \"touchdowns\"", "invariant[0]"),
            ("record = [\"probe_error_mean_um\"]", "record[0]"),
        ] {
            let e = campaign(extra).unwrap_err().to_string();
            assert!(e.contains("c.toml") && e.contains(key), "{extra}: {e}");
        }
    }

    #[test]
    fn shrinking_keeps_only_what_the_failure_needs() {
        // Fails when a sensor_dead fault of ≥ 0.05 s is in a run of ≥ 0.4 s, whatever the
        // rest: the minimum is that one fault, shortened to 0.05 s, in a 0.4 s run, at the
        // base's speed, profile and spindle.
        let dead = Fault {
            class: FaultClass::SensorDead,
            target: 2,
            param: 0.0,
            start: 0.3,
            duration: Some(0.2),
        };
        let start = RunSpec {
            index: 9,
            profile: Some("classic".into()),
            rpm: Some(180.0),
            faults: vec![
                Fault {
                    class: FaultClass::CoilOpen,
                    target: 1,
                    param: 0.0,
                    start: 0.2,
                    duration: None,
                },
                dead,
                Fault {
                    class: FaultClass::CutImpulse,
                    target: 0,
                    param: 120.0,
                    start: 0.6,
                    duration: Some(0.01),
                },
            ],
            spindle: vec![("rotor.mass_kg".into(), 10.4)],
            duration: 1.0,
            dropped_events: Vec::new(),
        };
        let ctx = ShrinkContext {
            base_rpm: Some(100.0),
            nominal: [("rotor.mass_kg".to_string(), 10.0)].into(),
            base_events: 2,
            period: 250e-6,
        };
        let mut runs = 0;
        let fails = |s: &RunSpec| -> anyhow::Result<Option<bool>> {
            runs += 1;
            Ok(Some(
                s.duration >= 0.4
                    && s.faults.iter().any(|f| {
                        f.class == FaultClass::SensorDead && f.duration.unwrap_or(1.0) >= 0.05
                    }),
            ))
        };
        let out = shrink(&start, &ctx, 200, |_| 0.1, fails).unwrap();
        let s = &out.spec;
        assert_eq!(s.faults.len(), 1);
        assert_eq!(s.faults[0].class, FaultClass::SensorDead);
        let d = s.faults[0].duration.unwrap();
        assert!((0.05..0.07).contains(&d), "{d}");
        assert!((0.4..0.45).contains(&s.duration), "{}", s.duration);
        assert_eq!((s.rpm, s.profile.as_deref()), (None, None));
        assert!(s.spindle.is_empty());
        // Both base events are unneeded too.
        assert_eq!(s.dropped_events, vec![0, 1]);
        assert_eq!(out.tried, runs);
        // The budget is a hard limit.
        let out = shrink(&start, &ctx, 3, |_| 0.1, |_| Ok(Some(true))).unwrap();
        assert_eq!(out.tried, 3);
    }
}
