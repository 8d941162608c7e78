//! Reading a campaign file: every key and distribution checked, errors naming the file and
//! the key.

use super::*;
use crate::metrics::Metric;
use crate::scenario::{Scenario, ScenarioError};
use can_protocol::error::UnknownName;
use plant_emulator::faults::{parse_target, FaultClass, ALL_CLASSES};
use std::path::Path;

impl Campaign {
    /// Read a campaign file: every key and distribution checked, the base scenario loaded,
    /// each invariant loaded as a check of the base. Errors name the file and the key.
    pub fn from_file(path: &Path) -> Result<Campaign, ScenarioError> {
        let file = path.display().to_string();
        let text = spindle::file::read_text(path)?;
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
        let profiles = profiles(&f.profile, &bad)?;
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
        let spindle = spindle_dists(&f.spindle_settings, &base, &bad)?;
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
                let metric: Metric = m
                    .parse()
                    .map_err(|e: UnknownName| bad(&format!("record[{k}]"), e.to_string()))?;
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
}

/// The campaign's `profile`: a name or a list of names, each a bus profile.
fn profiles(profile: &Option<toml::Value>, bad: &Bad) -> Result<Vec<String>, ScenarioError> {
    let profiles = match profile {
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
            .map_err(|e| bad("profile", e.to_string()))?;
    }
    Ok(profiles)
}

/// The spindle tolerances (`[spindle_settings]`): each leaf a distribution around the base's
/// nominal value, checked at both ends of its range.
fn spindle_dists(
    settings: &toml::Table,
    base: &Scenario,
    bad: &Bad,
) -> Result<Vec<SpindleDist>, ScenarioError> {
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
    for (key, v) in dist_leaves(settings) {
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
    Ok(spindle)
}

/// The distribution leaves of a nested settings table: (dotted key, value).
pub(super) fn dist_leaves(t: &toml::Table) -> Vec<(String, toml::Value)> {
    const KINDS: [&str; 3] = ["uniform", "log_uniform", "tolerance_pct"];
    spindle::file::dotted_leaves(t, &|inner| {
        inner.keys().any(|k| KINDS.contains(&k.as_str()))
    })
}

pub(super) fn get_dotted<'a>(t: &'a toml::Table, key: &str) -> Option<&'a toml::Value> {
    let mut parts = key.split('.');
    let mut v = t.get(parts.next()?)?;
    for p in parts {
        v = v.as_table()?.get(p)?;
    }
    Some(v)
}

pub(super) fn set_dotted(t: &mut toml::Table, key: &str, value: toml::Value) {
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

pub(super) type Bad<'a> = dyn Fn(&str, String) -> ScenarioError + 'a;

pub(super) fn classes_of(
    v: &toml::Value,
    key: &str,
    bad: &Bad,
) -> Result<Vec<FaultClass>, ScenarioError> {
    match v {
        toml::Value::String(s) if s == "all" => Ok(ALL_CLASSES.to_vec()),
        toml::Value::Array(a) if !a.is_empty() => a
            .iter()
            .map(|c| {
                c.as_str()
                    .ok_or_else(|| format!("expected a class name, got {c}"))
                    .and_then(|s| s.parse::<FaultClass>().map_err(|e| e.to_string()))
                    .map_err(|m| bad(key, m))
            })
            .collect(),
        other => Err(bad(
            key,
            format!("expected \"all\" or a list of fault classes, got {other}"),
        )),
    }
}

pub(super) fn fault_spec(
    ff: &FaultFile,
    duration: f64,
    bad: &Bad,
) -> Result<FaultSpec, ScenarioError> {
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
        let class: FaultClass = name
            .parse()
            .map_err(|m: UnknownName| bad(&key, m.to_string()))?;
        if default_param(class).is_none() {
            return Err(bad(&key, format!("{class} takes no parameter")));
        }
        let d = Dist::parse(v, None).map_err(|e| bad(&key, e))?;
        let (lo, hi) = d.range();
        for p in [lo, hi] {
            class.check_param(p).map_err(|m| bad(&key, m.to_string()))?;
        }
        params[class_index(class)] = Some(d);
    }
    let mut targets: Vec<Vec<u8>> = ALL_CLASSES
        .iter()
        .map(|c| (0..=c.max_target()).collect())
        .collect();
    for (name, v) in &ff.target {
        let key = format!("fault.target.{name}");
        let class: FaultClass = name
            .parse()
            .map_err(|m: UnknownName| bad(&key, m.to_string()))?;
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
                parse_target(class, &s).map_err(|m| bad(&key, m.to_string()))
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

pub(super) fn invariant(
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
    let min_duration = match check.remove("min_fault_duration_s") {
        None => 0.0,
        Some(v) => match v.as_float().or(v.as_integer().map(|i| i as f64)) {
            Some(d) if d.is_finite() && d >= 0.0 => d,
            _ => {
                return Err(bad(
                    &key("min_fault_duration_s"),
                    format!("expected a duration ≥ 0 s, got {v}"),
                ))
            }
        },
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
        min_duration,
    })
}
