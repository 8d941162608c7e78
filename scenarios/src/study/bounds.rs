//! How many runs a study takes, counted before the first one: ranges that cannot be scanned
//! (a zero or negative step, an empty speed range, no points, no rounds) and studies larger
//! than a stated bound are refused with the reason, instead of allocating without end or
//! running "infeasible" trials.

use super::Param;

/// The most runs a study may take unless `--max-runs` says otherwise.
pub const DEFAULT_MAX_RUNS: u64 = 10_000;

/// A study that cannot run as asked: what and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct StudyBoundError(pub String);

fn refuse(msg: String) -> StudyBoundError {
    StudyBoundError(msg)
}

fn within(runs: f64, max: u64, what: &str) -> Result<u64, StudyBoundError> {
    if runs > max as f64 {
        return Err(refuse(format!(
            "{what}: {runs:.0} runs, more than the bound of {max} (--max-runs)"
        )));
    }
    Ok(runs as u64)
}

/// The runs of a ceiling study over [lo, hi] rpm: the scan every `step` rpm, and with
/// `tol` (bisection) at most log2(step / tol) + 1 more.
pub fn ceiling_runs(
    lo: f64,
    hi: f64,
    step: f64,
    tol: Option<f64>,
    max: u64,
) -> Result<u64, StudyBoundError> {
    for (name, v) in [("--lo", lo), ("--hi", hi), ("--step", step)] {
        if !v.is_finite() {
            return Err(refuse(format!("{name} {v}: must be a finite number")));
        }
    }
    if lo <= 0.0 {
        return Err(refuse(format!(
            "--lo {lo}: the lowest speed must be above 0 rpm"
        )));
    }
    if hi <= lo {
        return Err(refuse(format!(
            "--lo {lo} --hi {hi}: the highest speed must be above the lowest"
        )));
    }
    if step <= 0.0 {
        return Err(refuse(format!("--step {step}: must be above 0 rpm")));
    }
    let scan = ((hi - lo) / step).floor() + 1.0;
    let bisect = match tol {
        None => 0.0,
        Some(t) if !(t.is_finite() && t > 0.0) => {
            return Err(refuse(format!("--tol {t}: must be above 0 rpm")))
        }
        Some(t) => (step / t).log2().ceil().max(0.0) + 1.0,
    };
    within(
        scan + bisect,
        max,
        &format!("speeds {lo}..{hi} every {step} rpm"),
    )
}

/// The runs of a tuning study: the grid search's points^parameters, or the coordinate
/// search's rounds × parameters × points (plus the start), the baseline included.
pub fn tune_runs(
    params: &[Param],
    points: usize,
    rounds: usize,
    grid: bool,
    max: u64,
) -> Result<u64, StudyBoundError> {
    let least = if grid { 2 } else { 3 };
    if points < least {
        return Err(refuse(format!(
            "--points {points}: at least {least} per parameter"
        )));
    }
    if !grid && rounds == 0 {
        return Err(refuse(
            "--rounds 0: the coordinate search needs at least one round".into(),
        ));
    }
    let n = params.len() as f64;
    let runs = if grid {
        (points as f64).powf(n) + 1.0
    } else {
        rounds as f64 * n * points as f64 + 2.0
    };
    within(
        runs,
        max,
        &format!("{} parameters, {points} points", params.len()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ceiling_runs_are_counted_by_hand_and_bad_ranges_refused() {
        // 50..1000 every 25: 39 speeds; bisection from 25 to 2 rpm: ceil(log2 12.5) + 1 = 5.
        assert_eq!(ceiling_runs(50.0, 1000.0, 25.0, Some(2.0), 10_000), Ok(44));
        assert_eq!(ceiling_runs(50.0, 1000.0, 25.0, None, 10_000), Ok(39));
        for (lo, hi, step, want) in [
            (50.0, 1000.0, 0.0, "--step 0"),
            (50.0, 1000.0, -5.0, "--step -5"),
            (300.0, 50.0, 25.0, "--lo 300 --hi 50"),
            (50.0, 1e9, 1e-9, "more than the bound of 10000"),
            (50.0, f64::NAN, 25.0, "--hi NaN"),
        ] {
            let e = ceiling_runs(lo, hi, step, Some(2.0), 10_000).unwrap_err();
            assert!(e.0.contains(want), "{e}");
        }
    }

    #[test]
    fn tune_runs_are_counted_by_hand_and_bad_searches_refused() {
        let p: Vec<Param> = ["a=0:1", "b=0:1", "c=0:1"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        // Grid: 5³ + the baseline; coordinate: 2 rounds × 3 × 5 + start + baseline.
        assert_eq!(tune_runs(&p, 5, 2, true, 10_000), Ok(126));
        assert_eq!(tune_runs(&p, 5, 2, false, 10_000), Ok(32));
        let e = tune_runs(&p, 100_000, 2, true, 10_000).unwrap_err();
        assert!(e.0.contains("more than the bound"), "{e}");
        assert!(tune_runs(&p, 0, 2, true, 10_000)
            .unwrap_err()
            .0
            .contains("--points 0"));
        assert!(tune_runs(&p, 5, 0, false, 10_000)
            .unwrap_err()
            .0
            .contains("--rounds 0"));
    }
}
