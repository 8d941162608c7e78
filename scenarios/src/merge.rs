//! Merging run outputs — the shards of a campaign or of `hil run --all`, from any number of
//! machines — into one JUnit file, one results table (CSV and Arrow IPC) and one summary.
//!
//! Every run directory directly under a given directory (or the directory itself) counts:
//! a campaign run by its `campaign.json` (its row was written by the campaign), a scenario
//! run by its `metrics.json` (scenario, verdict, failed checks and every run-wide metric).
//! Rows are ordered by (campaign, index) and scenario name, never by where or when they
//! ran, so the merged files are the same bytes however the runs were sharded; the only
//! wall-time fields are the JUnit suites' `time` attributes and the summary's last line.

use crate::run::xml;
use anyhow::{bail, Context};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

mod influence;

/// One run's row.
#[derive(Clone, Debug)]
pub struct Row {
    /// Campaign name ("" for a scenario run).
    pub campaign: String,
    /// Index in the campaign (0 for a scenario run).
    pub index: u64,
    /// Scenario name.
    pub scenario: String,
    /// The run's directory name.
    pub dir: String,
    /// Where it was found.
    pub path: PathBuf,
    /// Columns and values (as text; empty: no value).
    pub cols: Vec<(String, String)>,
    /// The run's JUnit `<testsuite>` element.
    pub junit: String,
    /// Passed.
    pub pass: bool,
    /// What failed (invariants or checks).
    pub failed: Vec<String>,
    /// The fault classes of a campaign run.
    pub classes: Vec<String>,
    /// Its minimal reproducer (path relative to the run's parent directory).
    pub minimal: Option<String>,
    /// Wall time, s.
    pub wall: f64,
}

/// What a merge found.
#[derive(Clone, Debug)]
pub struct Merged {
    /// Rows in output order.
    pub rows: Vec<Row>,
    /// The summary's text (also in `summary.txt`).
    pub summary: String,
}

impl Merged {
    /// Number of failed runs.
    pub fn failed(&self) -> usize {
        self.rows.iter().filter(|r| !r.pass).count()
    }
}

fn read_json(p: &Path) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(p).with_context(|| p.display().to_string())?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))
}

/// The `<testsuite>` element of a run's junit.xml (without the XML declaration); a run
/// without one (it failed to start) gets a suite with one failed case.
fn junit_suite(dir: &Path, scenario: &str) -> String {
    match std::fs::read_to_string(dir.join("junit.xml")) {
        Ok(t) => t
            .lines()
            .filter(|l| !l.starts_with("<?xml"))
            .map(|l| format!("  {l}\n"))
            .collect(),
        Err(_) => {
            let why = std::fs::read_to_string(dir.join("error.txt"))
                .unwrap_or_else(|_| "no junit.xml".into());
            format!(
                "  <testsuite name=\"{s}\" tests=\"1\" failures=\"1\">\n    <testcase classname=\"{s}\" name=\"run completes\"><failure message=\"{}\"/></testcase>\n  </testsuite>\n",
                xml(why.trim()),
                s = xml(scenario)
            )
        }
    }
}

fn num(v: &serde_json::Value) -> String {
    match v.as_f64() {
        Some(x) if x.is_finite() => x.to_string(),
        _ => String::new(),
    }
}

fn row_of(dir: &Path) -> anyhow::Result<Option<Row>> {
    let name = dir
        .file_name()
        .map_or(String::new(), |n| n.to_string_lossy().into_owned());
    if dir.join("campaign.json").is_file() {
        let j = read_json(&dir.join("campaign.json"))?;
        let cols: Vec<(String, String)> = j["row"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|p| Some((p[0].as_str()?.to_string(), p[1].as_str()?.to_string())))
                    .collect()
            })
            .unwrap_or_default();
        let scenario = cols
            .iter()
            .find(|(k, _)| k == "scenario")
            .map_or(name.clone(), |(_, v)| v.clone());
        let strings = |k: &str| -> Vec<String> {
            j[k].as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|v| v.as_str().map(str::to_string))
                        .collect()
                })
                .unwrap_or_default()
        };
        return Ok(Some(Row {
            campaign: j["campaign"].as_str().unwrap_or("").to_string(),
            index: j["index"].as_u64().unwrap_or(0),
            junit: junit_suite(dir, &scenario),
            scenario,
            dir: name,
            path: dir.to_path_buf(),
            cols,
            pass: j["pass"].as_bool().unwrap_or(false),
            failed: strings("failed"),
            classes: strings("fault_classes"),
            minimal: j["minimal"].as_str().map(str::to_string),
            wall: j["wall_time_s"].as_f64().unwrap_or(0.0),
        }));
    }
    if !dir.join("metrics.json").is_file() {
        return Ok(None);
    }
    let m = read_json(&dir.join("metrics.json"))?;
    let scenario = m["scenario"].as_str().unwrap_or(&name).to_string();
    let failed: Vec<String> = m["checks"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter(|c| crate::evaluate::CheckResult::failed_in_json(c))
                .map(|c| {
                    format!(
                        "{}[{}, {}]",
                        c["metric"].as_str().unwrap_or("?"),
                        num(&c["from_s"]),
                        num(&c["to_s"])
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    let end = m["end"].as_str().unwrap_or("").to_string();
    let pass = m["pass"].as_bool().unwrap_or(false);
    let mut cols = vec![
        ("scenario".to_string(), scenario.clone()),
        ("pass".into(), pass.to_string()),
        ("end".into(), end),
        ("failed".into(), failed.join("; ")),
    ];
    if let Some(metrics) = m["metrics"].as_object() {
        let sorted: BTreeMap<&String, &serde_json::Value> = metrics.iter().collect();
        for (k, v) in sorted {
            cols.push((format!("metric.{k}"), num(v)));
        }
    }
    Ok(Some(Row {
        campaign: String::new(),
        index: 0,
        junit: junit_suite(dir, &scenario),
        scenario,
        dir: name,
        path: dir.to_path_buf(),
        cols,
        pass,
        failed,
        classes: Vec::new(),
        minimal: None,
        wall: m["wall_time_s"].as_f64().unwrap_or(0.0),
    }))
}

/// Every run under the directories, in output order. Two copies of one run (shards that
/// overlap, a directory given twice) are an error naming both.
pub fn collect(dirs: &[PathBuf]) -> anyhow::Result<Vec<Row>> {
    let mut rows: Vec<Row> = Vec::new();
    for d in dirs {
        if !d.is_dir() {
            bail!("{}: not a directory", d.display());
        }
        if let Some(r) = row_of(d)? {
            rows.push(r);
            continue;
        }
        let mut subs: Vec<PathBuf> = std::fs::read_dir(d)
            .with_context(|| d.display().to_string())?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        subs.sort();
        for s in subs {
            if let Some(r) = row_of(&s)? {
                rows.push(r);
            }
        }
    }
    rows.sort_by(|a, b| {
        (&a.campaign, a.index, &a.scenario).cmp(&(&b.campaign, b.index, &b.scenario))
    });
    for w in rows.windows(2) {
        if (&w[0].campaign, w[0].index, &w[0].scenario)
            == (&w[1].campaign, w[1].index, &w[1].scenario)
        {
            bail!(
                "run {} is in both {} and {} (overlapping shards?)",
                w[0].scenario,
                w[0].path.display(),
                w[1].path.display()
            );
        }
    }
    Ok(rows)
}

/// The union of the rows' columns, in the order of first appearance.
fn columns(rows: &[Row]) -> Vec<String> {
    let mut cols: Vec<String> = Vec::new();
    for r in rows {
        for (k, _) in &r.cols {
            if !cols.contains(k) {
                cols.push(k.clone());
            }
        }
    }
    cols
}

fn cell<'a>(r: &'a Row, col: &str) -> &'a str {
    r.cols
        .iter()
        .find(|(k, _)| k == col)
        .map_or("", |(_, v)| v.as_str())
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// The results table as CSV (RFC 4180 quoting; empty field: no value).
pub fn csv(rows: &[Row]) -> String {
    let cols = columns(rows);
    let mut out = cols
        .iter()
        .map(|c| csv_field(c))
        .collect::<Vec<_>>()
        .join(",");
    out.push('\n');
    for r in rows {
        let line: Vec<String> = cols.iter().map(|c| csv_field(cell(r, c))).collect();
        out.push_str(&line.join(","));
        out.push('\n');
    }
    out
}

/// A column's Arrow type: Int64, Float64 or Boolean when every value that is there parses as
/// one, else Utf8 (empty cells are nulls).
fn column_type(rows: &[Row], col: &str) -> arrow_schema::DataType {
    use arrow_schema::DataType;
    let vals: Vec<&str> = rows
        .iter()
        .map(|r| cell(r, col))
        .filter(|v| !v.is_empty())
        .collect();
    if vals.is_empty() {
        DataType::Utf8
    } else if vals.iter().all(|v| v.parse::<i64>().is_ok()) {
        DataType::Int64
    } else if vals.iter().all(|v| v.parse::<f64>().is_ok()) {
        DataType::Float64
    } else if vals.iter().all(|v| *v == "true" || *v == "false") {
        DataType::Boolean
    } else {
        DataType::Utf8
    }
}

/// The results table as an Arrow IPC file (pandas: `pyarrow.ipc.open_file(...).read_pandas()`,
/// polars: `pl.read_ipc(...)`), typed by `column_type` (Int64, Float64, Boolean or Utf8 by the values).
pub fn arrow_ipc(rows: &[Row]) -> anyhow::Result<Vec<u8>> {
    use arrow_array::{ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
    use arrow_schema::{DataType, Field, Schema};
    let cols = columns(rows);
    let mut fields = Vec::new();
    let mut arrays: Vec<ArrayRef> = Vec::new();
    for c in &cols {
        let ty = column_type(rows, c);
        let vals = rows
            .iter()
            .map(|r| Some(cell(r, c)).filter(|v| !v.is_empty()));
        let a: ArrayRef = match ty {
            DataType::Int64 => Arc::new(
                vals.map(|v| v.and_then(|v| v.parse().ok()))
                    .collect::<Int64Array>(),
            ),
            DataType::Float64 => Arc::new(
                vals.map(|v| v.and_then(|v| v.parse().ok()))
                    .collect::<Float64Array>(),
            ),
            DataType::Boolean => Arc::new(
                vals.map(|v| v.map(|v| v == "true"))
                    .collect::<BooleanArray>(),
            ),
            _ => Arc::new(vals.collect::<StringArray>()),
        };
        fields.push(Field::new(c, ty, true));
        arrays.push(a);
    }
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), arrays)?;
    let mut buf = Vec::new();
    {
        let mut w = arrow_ipc::writer::FileWriter::try_new(&mut buf, &schema)?;
        w.write(&batch)?;
        w.finish()?;
    }
    Ok(buf)
}

/// One JUnit file: every run's `<testsuite>` in one `<testsuites>`.
pub fn junit(rows: &[Row]) -> String {
    let tests: usize = rows
        .iter()
        .map(|r| r.junit.matches("<testcase").count())
        .sum();
    let failures: usize = rows
        .iter()
        .map(|r| r.junit.matches("<failure").count())
        .sum();
    let mut out = String::from("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    let _ = writeln!(
        out,
        "<testsuites name=\"amb-hil\" tests=\"{tests}\" failures=\"{failures}\">"
    );
    for r in rows {
        out.push_str(&r.junit);
    }
    out.push_str("</testsuites>\n");
    out
}

/// The summary: runs, failures by invariant and fault class, the draws ranked by how well
/// they separate failing from passing runs, the failing runs with their minimal
/// reproducers; the last line is the summed wall time.
pub fn summary(rows: &[Row]) -> String {
    let mut out = String::new();
    let failed: Vec<&Row> = rows.iter().filter(|r| !r.pass).collect();
    let campaigns: std::collections::BTreeSet<&str> = rows
        .iter()
        .map(|r| r.campaign.as_str())
        .filter(|c| !c.is_empty())
        .collect();
    let _ = writeln!(
        out,
        "{}: {} runs, {} passed, {} failed",
        if campaigns.is_empty() {
            "scenarios".to_string()
        } else {
            format!(
                "campaign {}",
                campaigns.iter().copied().collect::<Vec<_>>().join(", ")
            )
        },
        rows.len(),
        rows.len() - failed.len(),
        failed.len()
    );
    if !failed.is_empty() {
        let mut table: BTreeMap<(&str, String), usize> = BTreeMap::new();
        for r in &failed {
            let class = if r.classes.is_empty() {
                "-".to_string()
            } else {
                r.classes.join("+")
            };
            for f in &r.failed {
                *table.entry((f.as_str(), class.clone())).or_default() += 1;
            }
        }
        let _ = writeln!(out, "\nfailures by invariant and fault class:");
        let _ = writeln!(
            out,
            "  {:<36} {:<32} {:>5}",
            "invariant", "fault class", "runs"
        );
        for ((inv, class), n) in &table {
            let _ = writeln!(out, "  {inv:<36} {class:<32} {n:>5}");
        }
        let ranked = influence::ranked(rows, &columns(rows));
        if !ranked.is_empty() {
            let _ = writeln!(
                out,
                "\ninfluence of the draws on failing (|2·AUC − 1|; failures.svg):\n  {}",
                ranked
                    .iter()
                    .map(|r| format!("{} {:.2}", r.column, r.influence))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let _ = writeln!(out, "\nfailing runs:");
        for r in &failed {
            let _ = writeln!(
                out,
                "  {:<24} {}{}",
                r.scenario,
                r.failed.join("; "),
                r.minimal
                    .as_ref()
                    .map_or(String::new(), |m| format!("  → minimal: {m}"))
            );
        }
    }
    let wall: f64 = rows.iter().map(|r| r.wall).sum();
    let _ = writeln!(out, "\nwall time: {wall:.1} s summed over runs");
    out
}

/// Merge the runs under `dirs` into `out`: `junit.xml`, `results.csv`, `results.arrow`,
/// `summary.txt`, and for a campaign `failures.svg` (the runs over the two draws that
/// decide pass or fail most, module `influence`).
pub fn merge(dirs: &[PathBuf], out: &Path) -> anyhow::Result<Merged> {
    let rows = collect(dirs)?;
    if rows.is_empty() {
        bail!(
            "no runs under {} (a run directory holds campaign.json or metrics.json)",
            dirs.iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    std::fs::create_dir_all(out).with_context(|| out.display().to_string())?;
    let write = |name: &str, bytes: &[u8]| {
        std::fs::write(out.join(name), bytes).with_context(|| out.join(name).display().to_string())
    };
    write("junit.xml", junit(&rows).as_bytes())?;
    write("results.csv", csv(&rows).as_bytes())?;
    write("results.arrow", &arrow_ipc(&rows)?)?;
    let summary = summary(&rows);
    write("summary.txt", summary.as_bytes())?;
    if rows.iter().any(|r| !r.campaign.is_empty()) {
        influence::plot(&out.join("failures.svg"), &rows, &columns(&rows))?;
    }
    Ok(Merged { rows, summary })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(campaign: &str, index: u64, cols: &[(&str, &str)], pass: bool) -> Row {
        Row {
            campaign: campaign.into(),
            index,
            scenario: format!("{campaign}-{index:05}"),
            dir: format!("run-{index:05}"),
            path: PathBuf::new(),
            cols: cols.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
            junit: format!(
                "  <testsuite name=\"s{index}\">\n    <testcase name=\"a\">{}</testcase>\n  </testsuite>\n",
                if pass { "" } else { "<failure message=\"x\"/>" }
            ),
            pass,
            failed: if pass { vec![] } else { vec!["no touchdown".into()] },
            classes: vec!["sensor_dead".into()],
            minimal: (!pass).then(|| format!("run-{index:05}/minimal.toml")),
            wall: 1.5,
        }
    }

    #[test]
    fn csv_junit_and_summary_by_hand() {
        let rows = vec![
            row(
                "c",
                0,
                &[("index", "0"), ("failed", ""), ("x", "1.5")],
                true,
            ),
            row(
                "c",
                1,
                &[("index", "1"), ("failed", "a, b"), ("y", "q\"z")],
                false,
            ),
        ];
        assert_eq!(
            csv(&rows),
            "index,failed,x,y\n0,,1.5,\n1,\"a, b\",,\"q\"\"z\"\n"
        );
        let j = junit(&rows);
        assert!(j.starts_with("<?xml"));
        assert_eq!(j.matches("<testsuites").count(), 1);
        assert!(j.contains("<testsuites name=\"amb-hil\" tests=\"2\" failures=\"1\">"));
        let s = summary(&rows);
        assert!(
            s.starts_with("campaign c: 2 runs, 1 passed, 1 failed\n"),
            "{s}"
        );
        assert!(
            s.contains("no touchdown")
                && s.contains("sensor_dead")
                && s.contains("run-00001/minimal.toml")
        );
        assert!(s.ends_with("wall time: 3.0 s summed over runs\n"));
        assert_eq!(column_type(&rows, "index"), arrow_schema::DataType::Int64);
        assert_eq!(column_type(&rows, "x"), arrow_schema::DataType::Float64);
        assert_eq!(column_type(&rows, "y"), arrow_schema::DataType::Utf8);
    }

    #[test]
    fn the_arrow_file_reads_back() {
        let rows = vec![
            row(
                "c",
                0,
                &[("index", "0"), ("pass", "true"), ("v", "2.5")],
                true,
            ),
            row(
                "c",
                1,
                &[("index", "1"), ("pass", "false"), ("v", "")],
                false,
            ),
        ];
        let bytes = arrow_ipc(&rows).unwrap();
        let mut r =
            arrow_ipc::reader::FileReader::try_new(std::io::Cursor::new(bytes), None).unwrap();
        let b = r.next().unwrap().unwrap();
        assert_eq!((b.num_rows(), b.num_columns()), (2, 3));
        use arrow_array::Array;
        let v = b
            .column(2)
            .as_any()
            .downcast_ref::<arrow_array::Float64Array>()
            .unwrap();
        assert_eq!(v.value(0), 2.5);
        assert!(v.is_null(1));
        let p = b
            .column(1)
            .as_any()
            .downcast_ref::<arrow_array::BooleanArray>()
            .unwrap();
        assert!(p.value(0) && !p.value(1));
    }
}
