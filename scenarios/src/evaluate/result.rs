//! The result of a check, its verdict and its name in tables: one place for what the
//! summary, JUnit, the merge and the conformance table say of a check.

use super::evaluate;
use crate::metrics::Metric;
use crate::scenario::Check;

/// The result of one check.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CheckResult {
    /// Metric.
    pub metric: Metric,
    /// Its probe, for a per-probe metric.
    pub probe: Option<&'static str>,
    /// What the value was set against (relative checks): the reference's value, its metric
    /// and window, and how it was compared.
    pub reference: Option<String>,
    /// Window start, s.
    pub from_s: f64,
    /// Window end, s.
    pub to_s: f64,
    /// Value.
    pub value: f64,
    /// Bound as text.
    pub bound: String,
    /// Passed.
    pub pass: bool,
    /// A report row, not a requirement (its reason): `pass` says whether the bound held, and
    /// the run's verdict ignores it.
    pub report_only: Option<String>,
    /// Not applicable to this run's controller (why: what it does not provide); `pass` is
    /// false, and the run's verdict ignores it.
    pub not_applicable: Option<String>,
}

impl CheckResult {
    /// A check not evaluated (value NaN, failed): its name and bound as a result would show
    /// them.
    pub fn unevaluated(c: &Check) -> CheckResult {
        evaluate(c, f64::NAN)
    }

    /// Whether it counts for the run's verdict: it passed, or it is a report row.
    pub fn counts(&self) -> bool {
        self.pass || self.report_only.is_some() || self.not_applicable.is_some()
    }

    /// PASS, FAIL, N/A (not applicable to the controller), or for a report row ROW (the
    /// bound held) / NOTE (it did not).
    pub fn verdict(&self) -> &'static str {
        verdict(
            self.pass,
            self.report_only.is_some(),
            self.not_applicable.is_some(),
        )
    }

    /// The check's name in tables: metric, probe, window and bound.
    pub fn label(&self) -> String {
        label(
            self.metric.name(),
            self.probe,
            self.from_s,
            self.to_s,
            &self.bound,
        )
    }
}

/// A check's verdict from what its result says: N/A (not applicable), or PASS / FAIL, or for
/// a report row ROW (the bound held) / NOTE (it did not).
pub fn verdict(pass: bool, report_only: bool, not_applicable: bool) -> &'static str {
    match (not_applicable, pass, report_only) {
        (true, _, _) => "N/A",
        (false, true, false) => "PASS",
        (false, false, false) => "FAIL",
        (false, true, true) => "ROW",
        (false, false, true) => "NOTE",
    }
}

/// A check's name in tables: `metric[ probe] [from, to] bound`.
pub fn label(metric: &str, probe: Option<&str>, from: f64, to: f64, bound: &str) -> String {
    let probe = probe.map(|p| format!(" {p}")).unwrap_or_default();
    format!("{metric}{probe} [{from}, {to}] {bound}")
}

impl CheckResult {
    /// Whether a check result serialised into `metrics.json` failed the run: not passed, and
    /// neither a report row nor not applicable.
    pub fn failed_in_json(c: &serde_json::Value) -> bool {
        c["pass"] == false && c["report_only"].is_null() && c["not_applicable"].is_null()
    }
}
