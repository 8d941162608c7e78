//! The conformance table of a foreign controller: every check of every scenario it was run
//! on, its value and verdict (pass, fail, not applicable), beside the built-in controller's
//! from a reference run of the same catalog. Written by `hil run --all --dut CMD` as
//! `conformance.md` and `conformance.csv`.

use crate::dut::Dut;
use crate::evaluate::CheckResult;
use crate::scenario::Scenario;
use anyhow::Context;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// One row: a check of a scenario, for the DUT and for the reference.
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    /// Scenario name.
    pub scenario: String,
    /// The check as the JUnit case names it (`run completes` for the run itself).
    pub check: String,
    /// The DUT's value (empty when none) and verdict.
    pub dut: (String, String),
    /// The reference's value and verdict (empty without a reference run).
    pub reference: (String, String),
}

/// A run's checks from its `metrics.json`: (name, value, verdict) with the run's own row
/// first; `None` when the run left no readable file, or one of another controller than
/// `dut` (the `dut` field of metrics.json).
fn read_run(dir: &Path, dut: &str) -> Option<Vec<(String, String, String)>> {
    let text = std::fs::read_to_string(dir.join("metrics.json")).ok()?;
    let j: serde_json::Value = serde_json::from_str(&text).ok()?;
    if j["dut"].as_str() != Some(dut) {
        return None;
    }
    let end = j["end"].as_str().unwrap_or("").to_string();
    let verdict = if end.starts_with("skipped:") {
        "N/A"
    } else if matches!(end.as_str(), "plant finished" | "duration reached")
        || end.starts_with("plant killed by the timeline")
    {
        "PASS"
    } else {
        "FAIL"
    };
    let mut rows = vec![("run completes".to_string(), end, verdict.to_string())];
    for c in j["checks"].as_array().into_iter().flatten() {
        let Ok(c) = serde_json::from_value::<CheckJson>(c.clone()) else {
            continue;
        };
        rows.push((c.name(), c.value_text(), c.verdict().into()));
    }
    Some(rows)
}

/// The fields of a check in `metrics.json` the table needs.
#[derive(serde::Deserialize)]
struct CheckJson {
    metric: String,
    probe: Option<String>,
    from_s: f64,
    to_s: f64,
    value: Option<f64>,
    bound: String,
    pass: bool,
    report_only: Option<String>,
    not_applicable: Option<String>,
}

impl CheckJson {
    fn name(&self) -> String {
        crate::evaluate::label(
            &self.metric,
            self.probe.as_deref(),
            self.from_s,
            self.to_s,
            &self.bound,
        )
    }
    fn value_text(&self) -> String {
        match (&self.not_applicable, self.value) {
            (Some(why), _) => why.clone(),
            (None, Some(v)) => format!("{v:.4}"),
            (None, None) => "NaN".into(),
        }
    }
    fn verdict(&self) -> &'static str {
        crate::evaluate::verdict(
            self.pass,
            self.report_only.is_some(),
            self.not_applicable.is_some(),
        )
    }
}

/// Every row of the table: each scenario's checks as the scenario file lists them (so none
/// is missing, even of a run that was skipped or never wrote its results), with the DUT's
/// results from `OUT/<scenario>/` (only of the scenarios in `ran`, this invocation's) and the
/// built-in controller's from `REFERENCE/<scenario>/`.
pub fn rows(
    dut: &Dut,
    scenarios: &[Scenario],
    ran: &BTreeSet<String>,
    out: &Path,
    reference: Option<&Path>,
) -> Vec<Row> {
    let mut rows = Vec::new();
    let this = dut.to_string();
    for sc in scenarios {
        let dut = ran
            .contains(&sc.name)
            .then(|| read_run(&out.join(&sc.name), &this))
            .flatten();
        let refr = reference.and_then(|r| read_run(&r.join(&sc.name), "builtin"));
        let lookup = |runs: &Option<Vec<(String, String, String)>>, name: &str, k: usize| {
            runs.as_ref()
                .and_then(|r| r.get(k).filter(|x| x.0 == name))
                .map(|x| (x.1.clone(), x.2.clone()))
        };
        let mut names = vec!["run completes".to_string()];
        names.extend(
            sc.checks
                .iter()
                .map(|c| CheckResult::unevaluated(c).label()),
        );
        for (k, name) in names.iter().enumerate() {
            let dut_cell = lookup(&dut, name, k).unwrap_or_else(|| {
                let why = match dut.as_ref().map(|d| d[0].1.as_str()) {
                    Some(end) if end.starts_with("skipped:") => end.to_string(),
                    Some(end) => format!("not evaluated: {end}"),
                    None => "not run".into(),
                };
                let verdict = if why.starts_with("skipped:") {
                    "N/A"
                } else {
                    "FAIL"
                };
                (why, verdict.to_string())
            });
            rows.push(Row {
                scenario: sc.name.clone(),
                check: name.clone(),
                dut: dut_cell,
                reference: lookup(&refr, name, k).unwrap_or_default(),
            });
        }
    }
    rows
}

/// Write `conformance.md` and `conformance.csv` into `out`; returns the Markdown's path.
pub fn write(
    dut: &Dut,
    scenarios: &[Scenario],
    ran: &BTreeSet<String>,
    reference: Option<&Path>,
    out: &Path,
) -> anyhow::Result<PathBuf> {
    let rows = rows(dut, scenarios, ran, out, reference);
    let count = |v: &str| rows.iter().filter(|r| r.dut.1 == v).count();
    let mut md = format!(
        "# Conformance of {}\n\n{} checks in {} scenarios: {} pass, {} fail, {} not applicable, \
         {} report rows.{}\n\n",
        dut.describe(),
        rows.len(),
        scenarios.len(),
        count("PASS"),
        count("FAIL"),
        count("N/A"),
        count("ROW") + count("NOTE"),
        match reference {
            Some(r) => format!(" Reference: the built-in controller, {}.", r.display()),
            None => " No reference run given (--reference).".into(),
        }
    );
    md.push_str("| scenario | check | DUT value | DUT | reference value | reference |\n");
    md.push_str("|---|---|---|---|---|---|\n");
    let cell = |s: &str| s.replace('|', "\\|");
    let mut csv =
        String::from("scenario,check,dut_value,dut_verdict,reference_value,reference_verdict\n");
    let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
    for r in &rows {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} |\n",
            cell(&r.scenario),
            cell(&r.check),
            cell(&r.dut.0),
            r.dut.1,
            cell(&r.reference.0),
            r.reference.1
        ));
        csv.push_str(&format!(
            "{},{},{},{},{},{}\n",
            q(&r.scenario),
            q(&r.check),
            q(&r.dut.0),
            r.dut.1,
            q(&r.reference.0),
            r.reference.1
        ));
    }
    let p = out.join("conformance.md");
    std::fs::write(&p, md).with_context(|| format!("writing {}", p.display()))?;
    let c = out.join("conformance.csv");
    std::fs::write(&c, csv).with_context(|| format!("writing {}", c.display()))?;
    Ok(p)
}
