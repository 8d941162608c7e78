//! Shrinking a failing run to a minimal reproducer.

use super::*;
use std::collections::BTreeMap;

/// What shrinking moves a run towards.
#[derive(Clone, Debug, Default)]
pub struct ShrinkContext {
    /// The base's first speed, rpm.
    pub base_rpm: Option<f64>,
    /// Nominal spindle values by key.
    pub nominal: BTreeMap<String, f64>,
    /// The base's events that shrinking may drop, by index: all but its `levitate`s. Every
    /// answer to a fault is the answer of a levitated rotor; on a rotor at rest the
    /// supervisor's fault rules are off by design, so dropping the lift-off would make an
    /// invariant about that answer fail for a reason that is not the run's.
    pub droppable_events: Vec<usize>,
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

/// Shrink a failing run: greedy passes that each try to drop a fault, drop a base event
/// (of `ctx.droppable_events`),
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
    loop {
        let before = cur.clone();
        for k in (0..cur.faults.len()).rev() {
            let mut cand = cur.clone();
            cand.faults.remove(k);
            attempt(cand, &mut cur)?;
        }
        for &k in &ctx.droppable_events {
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
        shrink_faults(&mut cur, ctx, &mut attempt)?;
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
        shrink_spindle(&mut cur, ctx, &mut attempt)?;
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

/// Bisect a number from `value` (fails) towards `target` (assumed not to): `steps`
/// halvings, each kept when it still fails; candidates are rounded by `round` (short
/// numbers in the reproducer, and a search that stops once rounding repeats a value).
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

/// Each fault's duration down towards one period and its parameter towards the benign value.
fn shrink_faults(
    cur: &mut RunSpec,
    ctx: &ShrinkContext,
    attempt: &mut dyn FnMut(RunSpec, &mut RunSpec) -> anyhow::Result<bool>,
) -> anyhow::Result<()> {
    for k in 0..cur.faults.len() {
        if let Some(d) = cur.faults[k].duration {
            let p = ctx.period.max(1e-6);
            if d > p {
                let set = move |s: &mut RunSpec, v: f64| s.faults[k].duration = Some(v);
                bisect(3, (p, d), sig2, &set, cur, attempt)?;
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
                cur,
                attempt,
            )?;
        }
    }
    Ok(())
}

/// Each spindle setting dropped, or else moved towards its nominal value.
fn shrink_spindle(
    cur: &mut RunSpec,
    ctx: &ShrinkContext,
    attempt: &mut dyn FnMut(RunSpec, &mut RunSpec) -> anyhow::Result<bool>,
) -> anyhow::Result<()> {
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
        if !attempt(cand, cur)? {
            if let Some(&nominal) = ctx.nominal.get(&key) {
                let v = cur.spindle[k].1;
                let set = move |s: &mut RunSpec, x: f64| s.spindle[k].1 = x;
                bisect(2, (nominal, v), sig3, &set, cur, attempt)?;
            }
        }
    }
    Ok(())
}
