//! Running a campaign: the runs of this shard, in parallel, each checked and a failing one
//! shrunk, merged into one table.

use super::*;
use crate::run::RunOutcome;
use crate::shard::{self, Shard};
use anyhow::Context;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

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
    /// The device under test of every run.
    pub dut: crate::dut::Dut,
}

fn run_rendered(
    r: &Rendered,
    dir: &Path,
    keep: bool,
    dut: &crate::dut::Dut,
) -> anyhow::Result<RunOutcome> {
    crate::study::run_trial(&crate::study::trial_runtime()?, &r.scenario, dir, keep, dut)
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
    let outcome = run_rendered(r, &dir, opts.keep, &opts.dut);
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
                let still = match run_rendered(&cr, &cdir, false, &opts.dut) {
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
