//! `hil report`: run the validation scenarios of the catalog, draw the paper's figures and
//! the studies beyond it (SVG), and write `docs/validation.md`. Every number in the report
//! is the value of a check of a catalog scenario (or of a `hil ceiling` study over one), so
//! the catalog run in CI keeps the report's claims true.

use crate::run::{run, RunOptions, RunOutcome};
use crate::scenario::Scenario;
use crate::study::{ceiling, CeilingResult, StudyOptions};
use anyhow::Context;
use controller::trajectory::Geometry;
use std::collections::BTreeMap;
use std::f64::consts::TAU;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The catalog scenarios the report runs.
pub const REPORT_SCENARIOS: &[&str] = &[
    "cut_hover",
    "paper_uncompensated",
    "paper_compensated",
    "paper_kc_plus30",
    "paper_kc_minus30",
    "oracle_paper_192v",
    "paper_smooth",
    "paper_windowed",
    "paper_learning",
    "paper_learning_naive",
    "tune_fd",
    "tune_classic",
    "tune_classic_robust",
    "sensitivity_fd",
    "sensitivity_classic",
    "ceiling_fd",
    "ceiling_classic",
    "grid_fd_100rpm_6e_r80_n48_set_speed_feed",
];

/// The paper-point scenarios' windows (`paper_compensated` and its variants), s: tracking
/// only (the revolution after the prefilter's identification), the surface, the window error in
/// the cut.
const TRACK: f64 = 4.4;
const TRACK_END: f64 = 5.0;
const CUT: f64 = 5.2;
const CUT_ERR: f64 = 5.3;

/// Speed-ceiling studies: (label, base scenario, extra controller settings).
const CEILINGS: &[(&str, &str, &[&str])] = &[
    ("FD, paper trajectory", "ceiling_fd", &[]),
    (
        "FD, C2 trajectory",
        "ceiling_fd",
        &["trajectory.shape=smooth", "tuning.fd.k3=0.75"],
    ),
    ("classic, paper trajectory", "ceiling_classic", &[]),
    (
        "classic, C2 trajectory",
        "ceiling_classic",
        &["trajectory.shape=smooth"],
    ),
];

/// The grid studies of the report: (label, profile, methods).
const GRIDS: &[(&str, can_protocol::Profile, &[crate::grid::Method])] = {
    use crate::grid::Method::*;
    &[
        (
            "FD (4 kHz CAN FD)",
            can_protocol::Profile::Fd,
            &[Conventional, Paper, Model, Prefilter, Learning],
        ),
        (
            "classic (1 kHz CAN)",
            can_protocol::Profile::Classic,
            &[Conventional, Paper, Prefilter, Learning],
        ),
    ]
};

/// Speed range of the ceiling studies: (lowest, highest, scan step, bisection tolerance), rpm.
pub const CEILING_RANGE: (f64, f64, f64, f64) = (50.0, 300.0, 25.0, 2.0);

/// Where the report reads and writes.
#[derive(Clone, Debug)]
pub struct ReportOptions {
    /// Catalog directory.
    pub catalog: PathBuf,
    /// The Markdown file (figures go to `figures/` beside it).
    pub doc: PathBuf,
    /// Directory for the runs' outputs.
    pub runs: PathBuf,
}

struct Runs {
    map: BTreeMap<String, (Scenario, RunOutcome)>,
}

impl Runs {
    fn get(&self, name: &str) -> anyhow::Result<&(Scenario, RunOutcome)> {
        self.map
            .get(name)
            .with_context(|| format!("the report needs scenario {name}"))
    }

    /// The value of the check of `metric` starting at `from` s in scenario `name` (the
    /// report states nothing that is not checked).
    fn check(&self, name: &str, metric: &str, from: f64) -> anyhow::Result<f64> {
        let (_, o) = self.get(name)?;
        o.checks
            .iter()
            .find(|c| c.metric.name() == metric && (c.from_s - from).abs() < 1e-9)
            .map(|c| c.value)
            .with_context(|| format!("scenario {name} has no check of {metric} from {from} s"))
    }
}

fn fmt(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "—".into()
    }
}

/// Run the report: scenarios, ceiling studies, figures, Markdown. Returns whether every
/// check passed.
pub fn report(rt: &tokio::runtime::Runtime, opts: &ReportOptions) -> anyhow::Result<bool> {
    let figures = opts.doc.parent().unwrap_or(Path::new(".")).join("figures");
    std::fs::create_dir_all(&figures).with_context(|| format!("{}", figures.display()))?;
    let mut runs = Runs {
        map: BTreeMap::new(),
    };
    let mut all_pass = true;
    for name in REPORT_SCENARIOS {
        let path = opts.catalog.join(format!("{name}.toml"));
        let sc = Scenario::from_file(&path)?;
        let ro = RunOptions {
            bus: None,
            clock: None,
            out: opts.runs.join(name),
            spawn: false,
            connect: None,
            progress: false,
            // One at a time (the studies after them go several at a time, unplaced).
            pin_cores: true,
            dut: crate::dut::Dut::Builtin,
            dut_timeout: crate::dut::DEFAULT_TIMEOUT,
        };
        let o = rt
            .block_on(run(&sc, &ro))
            .with_context(|| format!("scenario {name}"))?;
        eprintln!(
            "report: {name}: {} ({:.1} s wall)",
            if o.pass { "pass" } else { "FAIL" },
            o.wall_time_s
        );
        all_pass &= o.pass;
        runs.map.insert(name.to_string(), (sc, o));
    }
    let mut ceilings: Vec<(&str, CeilingResult)> = Vec::new();
    for (label, base, settings) in CEILINGS {
        let (sc, _) = runs.get(base)?;
        let set = settings
            .iter()
            .map(|s| {
                s.parse::<spindle::file::Setting>()
                    .map_err(anyhow::Error::from)
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let sc = sc.with_settings(&set)?;
        let so = StudyOptions {
            out: opts.runs.join(format!(
                "ceiling-{}",
                label.replace([',', ' '], "_").replace("__", "_")
            )),
            keep: false,
            dut: crate::dut::Dut::Builtin,
        };
        let r = ceiling(rt, &sc, CEILING_RANGE, &so)?;
        eprintln!(
            "report: ceiling {label}: {}",
            r.rpm.map_or("none".into(), |v| format!("{v:.0} rpm"))
        );
        ceilings.push((label, r));
    }
    let mut grids: Vec<GridTable> = Vec::new();
    for (label, profile, methods) in GRIDS {
        let opts = crate::grid::GridOptions {
            profile: *profile,
            methods: methods.to_vec(),
            out: opts.runs.join(format!("grid-{}", profile.name())),
            jobs: crate::shard::default_jobs(),
            keep: false,
        };
        let cells = crate::grid::study(&opts)?;
        eprintln!(
            "report: grid {label}: {} of {} cells meet issue 11's targets",
            cells.iter().filter(|c| c.meets_targets()).count(),
            cells.len()
        );
        grids.push((label, cells, methods.to_vec()));
    }
    draw(&runs, &ceilings, &figures)?;
    let md = markdown(&runs, &ceilings, &grids, all_pass)?;
    std::fs::write(&opts.doc, md).with_context(|| format!("{}", opts.doc.display()))?;
    Ok(all_pass)
}

/// The paper's geometry (R = 62.5 mm, N = 50, two edges) and its speed (100 rpm).
fn paper_geometry() -> (Geometry, f64) {
    let g = Geometry::from_positions(0.0625, 50, 2).expect("the paper's geometry is valid");
    (g, 100.0 / 60.0 * TAU)
}

fn um(v: f64) -> f64 {
    v * 1e6
}

/// Index of the first cutting-window start at or after `t0` in a run's traces.
fn window_start(sc: &Scenario, o: &RunOutcome, t0: f64) -> Option<usize> {
    let tr = &o.traces;
    let g = sc.trajectory.geometry;
    let inw = |k: usize| {
        crate::metrics::in_window(
            tr.spin_angle[k],
            sc.trajectory.angle_offset,
            g.phi_l,
            g.edges,
        )
    };
    (1..tr.t.len()).find(|&k| tr.t[k] >= t0 && inw(k) && !inw(k - 1))
}

/// (t in ms from t_ref, series) of a run over [from, to] s.
fn time_series(o: &RunOutcome, from: f64, to: f64, t_ref: f64, v: &[f64]) -> Vec<(f64, f64)> {
    o.traces
        .t
        .iter()
        .zip(v)
        .filter(|(t, _)| **t >= from && **t <= to)
        .map(|(t, y)| ((t - t_ref) * 1e3, um(*y)))
        .collect()
}

mod figures;
use figures::draw;

/// A grid study's table for the report: label, cells, methods.
type GridTable = (
    &'static str,
    Vec<crate::grid::Cell>,
    Vec<crate::grid::Method>,
);

mod markdown;
use markdown::markdown;
