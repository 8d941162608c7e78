//! Which drawn parameters of a campaign decide pass or fail, and the picture of it: the
//! failing and passing runs over the two most influential parameters (`failures.svg`).
//!
//! A parameter's influence is how well its value alone separates the failing runs from the
//! passing ones: the area under the ROC curve of "fails" against the value (the
//! Mann–Whitney U statistic over n_fail · n_pass, ties counted ½), folded to
//! |2·AUC − 1| ∈ [0, 1]: 0 when failing and passing runs are spread alike, 1 when every
//! failing run lies above (or below) every passing one. It is rank-based, so a log-uniform
//! draw (fault durations) counts as much as a uniform one.

use super::Row;
use crate::plot::{figure, Panel, Series};
use std::path::Path;

/// Whether a results column is a campaign's draw (a parameter of the run, not an outcome):
/// the speed, the first fault's parameter, start and duration, and the spindle settings.
pub fn is_draw(col: &str) -> bool {
    matches!(
        col,
        "rpm" | "fault_param" | "fault_at_s" | "fault_duration_s"
    ) || col.starts_with("spindle.")
}

/// The folded AUC of `fails` against `x` (see the module's text); None without at least one
/// failing and one passing value.
pub fn separation(points: &[(f64, bool)]) -> Option<f64> {
    let fails = points.iter().filter(|p| p.1).count();
    let passes = points.len() - fails;
    if fails == 0 || passes == 0 {
        return None;
    }
    // U: over every (failing, passing) pair, 1 when the failing value is larger, ½ on a tie.
    let mut sorted: Vec<(f64, bool)> = points.to_vec();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut u = 0.0;
    let mut passes_below = 0usize;
    let mut k = 0;
    while k < sorted.len() {
        let mut end = k;
        while end < sorted.len() && sorted[end].0 == sorted[k].0 {
            end += 1;
        }
        let (f, p) =
            sorted[k..end].iter().fold(
                (0usize, 0usize),
                |(f, p), q| if q.1 { (f + 1, p) } else { (f, p + 1) },
            );
        u += f as f64 * (passes_below as f64 + 0.5 * p as f64);
        passes_below += p;
        k = end;
    }
    let auc = u / (fails as f64 * passes as f64);
    Some((2.0 * auc - 1.0).abs())
}

/// A drawn parameter and how much it decides pass or fail.
pub struct Ranked {
    /// The results column.
    pub column: String,
    /// Its [`separation`] (0 when every run passed or every run failed).
    pub influence: f64,
}

/// The drawn parameters with at least two distinct values, by influence (largest first;
/// equal ones in column order).
pub fn ranked(rows: &[Row], columns: &[String]) -> Vec<Ranked> {
    let mut out = Vec::new();
    for col in columns.iter().filter(|c| is_draw(c)) {
        let points: Vec<(f64, bool)> = rows
            .iter()
            .filter_map(|r| {
                let v: f64 = super::cell(r, col).parse().ok()?;
                v.is_finite().then_some((v, !r.pass))
            })
            .collect();
        let first = points.first().map(|p| p.0);
        if points.iter().all(|p| Some(p.0) == first) {
            continue;
        }
        out.push(Ranked {
            column: col.clone(),
            influence: separation(&points).unwrap_or(0.0),
        });
    }
    // A stable sort keeps the column order among equals.
    out.sort_by(|a, b| b.influence.total_cmp(&a.influence));
    out
}

/// Draw `failures.svg`: the runs over the two most influential parameters (passing green,
/// failing red); with one drawn parameter, over it and the run's index. Returns the
/// parameters drawn with their influence, or None (and writes nothing) when the rows have
/// no drawn parameter that varies.
pub fn plot(
    path: &Path,
    rows: &[Row],
    columns: &[String],
) -> anyhow::Result<Option<Vec<(String, f64)>>> {
    let ranked = ranked(rows, columns);
    let Some(first) = ranked.first() else {
        return Ok(None);
    };
    // Both values of each run, by row (a run missing one is left out).
    let value = |r: &Row, col: &str| -> Option<f64> {
        super::cell(r, col)
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
    };
    let (xcol, ycol) = match ranked.get(1) {
        Some(second) => (first.column.as_str(), Some(second.column.as_str())),
        None => (first.column.as_str(), None),
    };
    let point = |r: &Row| -> Option<(f64, f64)> {
        let x = value(r, xcol)?;
        let y = match ycol {
            Some(c) => value(r, c)?,
            None => r.index as f64,
        };
        Some((x, y))
    };
    let (fail, pass): (Vec<&Row>, Vec<&Row>) = rows.iter().partition(|r| !r.pass);
    let xs: Vec<f64> = rows.iter().filter_map(|r| value(r, xcol)).collect();
    let log_x = xs.iter().all(|&x| x > 0.0)
        && xs.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            > 100.0 * xs.iter().copied().fold(f64::INFINITY, f64::min);
    let label = |c: &str, s: f64| format!("{c} (influence {s:.2})");
    let panel = Panel {
        title: format!("{} runs: {} failed", rows.len(), fail.len()),
        x_label: label(xcol, first.influence),
        y_label: match ycol {
            Some(c) => label(c, ranked[1].influence),
            None => "run index".into(),
        },
        series: vec![
            Series::dots("pass", 2, pass.iter().filter_map(|r| point(r)).collect()),
            Series::dots("fail", 1, fail.iter().filter_map(|r| point(r)).collect()),
        ],
        log_x,
        ..Panel::default()
    };
    figure(path, &[panel], 1, (900, 640))?;
    Ok(Some(
        ranked
            .iter()
            .take(2)
            .map(|r| (r.column.clone(), r.influence))
            .collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn separation_is_the_folded_mann_whitney_auc() {
        // Every failing value above every passing one: AUC 1, and below: AUC 0; both fold to 1.
        let above = [(1.0, false), (2.0, false), (3.0, true), (4.0, true)];
        assert_eq!(separation(&above), Some(1.0));
        let below = [(1.0, true), (2.0, false), (3.0, false)];
        assert_eq!(separation(&below), Some(1.0));
        // By hand: fails at 2 and 4, passes at 1, 3, 5. Pairs (fail > pass): 2>1; 4>1, 4>3:
        // U = 3 of 6, AUC ½, separation 0.
        let mixed = [
            (1.0, false),
            (2.0, true),
            (3.0, false),
            (4.0, true),
            (5.0, false),
        ];
        assert_eq!(separation(&mixed), Some(0.0));
        // Ties count ½: fail at 1 and 2, pass at 2 and 3. Pairs: 1 vs 2, 1 vs 3: 0; 2 vs 2:
        // ½; 2 vs 3: 0. U = ½ of 4, AUC 1/8, separation 3/4.
        let ties = [(1.0, true), (2.0, true), (2.0, false), (3.0, false)];
        assert_eq!(separation(&ties), Some(0.75));
        // Undefined without both outcomes.
        assert_eq!(separation(&[(1.0, true), (2.0, true)]), None);
    }

    #[test]
    fn only_draws_that_vary_are_ranked() {
        let row = |i: u64, rpm: &str, d: &str, mass: &str, pass: bool| Row {
            campaign: "c".into(),
            index: i,
            scenario: format!("c-{i}"),
            dir: String::new(),
            path: Default::default(),
            cols: vec![
                ("rpm".into(), rpm.into()),
                ("fault_duration_s".into(), d.into()),
                ("spindle.rotor.mass_kg".into(), mass.into()),
                ("metric.touchdowns".into(), "1".into()),
            ],
            junit: String::new(),
            pass,
            failed: Vec::new(),
            classes: Vec::new(),
            minimal: None,
            wall: 0.0,
        };
        // The duration decides (long ones fail), the speed a little, the mass is constant.
        let rows = vec![
            row(0, "100", "0.001", "10", true),
            row(1, "120", "0.002", "10", true),
            row(2, "90", "0.1", "10", false),
            row(3, "130", "0.2", "10", false),
        ];
        let cols: Vec<String> = rows[0].cols.iter().map(|c| c.0.clone()).collect();
        let r = ranked(&rows, &cols);
        let names: Vec<&str> = r.iter().map(|x| x.column.as_str()).collect();
        assert_eq!(names, ["fault_duration_s", "rpm"]);
        assert_eq!(r[0].influence, 1.0);
        // rpm: fails at 90 and 130, passes at 100 and 120: U = 2 of 4, separation 0.
        assert_eq!(r[1].influence, 0.0);
        let dir = std::env::temp_dir().join(format!("amb-hil-influence-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("failures.svg");
        let drawn = plot(&path, &rows, &cols).unwrap().unwrap();
        assert_eq!(drawn[0].0, "fault_duration_s");
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.contains("fault_duration_s (influence 1.00)"), "{svg}");
        // Two passing and two failing dots, and a dot for each in the legend.
        assert_eq!(svg.matches("<circle").count(), 4 + 2, "{svg}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
