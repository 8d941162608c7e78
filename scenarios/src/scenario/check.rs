//! The checks of a scenario file: each `[[check]]` parsed into a [`Check`] (metric, probe,
//! window, bounds, reference), every mistake named by its key.

use super::event::Bad;
use super::*;
use crate::metrics::Metric;
use can_protocol::error::UnknownName;

/// `check[n]`, checked, in a scenario of `duration` s.
pub(super) fn check(
    n: usize,
    c: &CheckFile,
    duration: f64,
    bad: &Bad,
) -> Result<Check, ScenarioError> {
    let key = |k: &str| format!("check[{n}].{k}");
    let metric: Metric = c
        .metric
        .parse()
        .map_err(|e: UnknownName| bad(&key("metric"), e.to_string()))?;
    let probe = match (&c.probe, metric.needs_probe()) {
        (Some(p), true) => Some(
            spindle::file::PROBE_NAMES
                .iter()
                .position(|n| n == p)
                .ok_or_else(|| {
                    bad(
                        &key("probe"),
                        format!(
                            "unknown probe '{p}' (one of: {})",
                            spindle::file::PROBE_NAMES.join(", ")
                        ),
                    )
                })?,
        ),
        (None, true) => {
            return Err(bad(&key("probe"), format!("{metric} needs a probe")));
        }
        (Some(_), false) => {
            return Err(bad(
                &key("probe"),
                format!("{metric} is not a per-probe metric"),
            ));
        }
        (None, false) => None,
    };
    if c.min.is_none() && c.max.is_none() && c.equals.is_none() {
        return Err(bad(&key("max"), "a check needs min, max or equals".into()));
    }
    let from = c.from_s.unwrap_or(0.0);
    let to = c.to_s.unwrap_or(duration);
    if from >= to || from.is_nan() || to.is_nan() {
        return Err(bad(&key("to_s"), format!("window [{from}, {to}] is empty")));
    }
    // A window the run never reaches has no data: its check could only pass on nothing.
    if from < 0.0 || to > duration + 1e-9 {
        return Err(bad(
            &key(if from < 0.0 { "from_s" } else { "to_s" }),
            format!("window [{from}, {to}] s is not inside the run's [0, {duration}] s"),
        ));
    }
    if let (Some(lo), Some(hi)) = (c.min, c.max) {
        if lo > hi {
            return Err(bad(&key("max"), format!("min {lo} is above max {hi}")));
        }
    }
    if let (Metric::FinalState, Some(e)) = (metric, c.equals) {
        if !(0.0..=6.0).contains(&e) || e.fract() != 0.0 {
            return Err(bad(
                &key("equals"),
                format!("{e} is no controller state (0 Init … 6 Fault)"),
            ));
        }
    }
    let reference = match &c.reference {
        None => None,
        Some(r) => Some(reference(r, metric, (from, to), duration, &key, bad)?),
    };
    for (k, v) in [("min", c.min), ("max", c.max), ("equals", c.equals)] {
        if v.is_some_and(|v| !v.is_finite()) {
            return Err(bad(&key(k), "bound is not a finite number".into()));
        }
    }
    if c.report_only
        .as_deref()
        .is_some_and(|r| r.trim().is_empty())
    {
        return Err(bad(&key("report_only"), "give the reason".into()));
    }
    Ok(Check {
        metric,
        probe,
        reference,
        report_only: c.report_only.clone(),
        from,
        to,
        min: c.min,
        max: c.max,
        equals: c.equals,
    })
}

/// A check's reference: another metric or window of the same run, `check[n].reference`.
fn reference(
    r: &ReferenceFile,
    metric: Metric,
    (from, to): (f64, f64),
    duration: f64,
    key: &dyn Fn(&str) -> String,
    bad: &Bad,
) -> Result<Reference, ScenarioError> {
    let rkey = |k: &str| key(&format!("reference.{k}"));
    let rm = match &r.metric {
        Some(m) => m
            .parse()
            .map_err(|e: UnknownName| bad(&rkey("metric"), e.to_string()))?,
        None => metric,
    };
    if rm.needs_probe() != metric.needs_probe() {
        return Err(bad(
            &rkey("metric"),
            "a per-probe metric is compared only with another per-probe metric \
                 (of the same probe)"
                .into(),
        ));
    }
    let (rf, rt) = (r.from_s.unwrap_or(from), r.to_s.unwrap_or(to));
    if rf >= rt || rf.is_nan() || rt.is_nan() {
        return Err(bad(&rkey("to_s"), format!("window [{rf}, {rt}] is empty")));
    }
    if rf < 0.0 || rt > duration + 1e-9 {
        return Err(bad(
            &rkey("to_s"),
            format!("window [{rf}, {rt}] s is not inside the run's [0, {duration}] s"),
        ));
    }
    let compare = match r.compare.as_deref() {
        None | Some("difference") => Compare::Difference,
        Some("ratio") => Compare::Ratio,
        Some(o) => {
            return Err(bad(
                &rkey("compare"),
                format!("unknown comparison '{o}' (difference, ratio)"),
            ))
        }
    };
    if rm == metric && (rf, rt) == (from, to) {
        return Err(bad(
            &key("reference"),
            "the reference is the check itself (give another metric or window)".into(),
        ));
    }
    Ok(Reference {
        metric: rm,
        from: rf,
        to: rt,
        compare,
    })
}
