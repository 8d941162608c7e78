//! The operating grid (issue 11 item 4): one scenario per grid point and compensation method,
//! all on one timeline that suits every speed, and the study `hil grid` that runs them and
//! tables lag, overshoot, window error and surface per point and method.
//!
//! The timeline, in revolutions T = 60/rpm of the point's speed: spin up at 0.1 s; the runout
//! is identified in hover over two revolutions once the speed is constant (≈ 0.6 s + 2T);
//! tracking is switched on, reaches full amplitude within one revolution and the ramp; the
//! harmonic prefilter identifies the loop over three revolutions; one revolution of tracking only
//! is checked (lag, overshoot, window error); then the board arrives (1 mm of approach) and the
//! surface is checked over max(1.6 s, 2T) of cutting. With learning, the tracking window comes
//! three learned revolutions later and the surface two more revolutions into the cut.
//!
//! The catalog's `grid_*` scenarios are this module's output for the default method
//! ([`catalog_text`]); a test holds them equal, so the timeline is defined here only.

use crate::metrics::Metric;
use crate::run::RunOutcome;
use crate::scenario::Scenario;
use anyhow::Context;
use can_protocol::Profile;
use controller::trajectory::Geometry;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

mod feed;
pub use feed::{cut_point, cut_speed, feed, feed_m_per_min, FeedAt, SET_SPEED_FEED};

/// One operating point: speed and tool, f_z = L, nominal spindle otherwise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    /// Spin speed, rpm.
    pub rpm: f64,
    /// Cutting edges.
    pub edges: u32,
    /// Tool radius R, mm.
    pub radius_mm: f64,
    /// Oscillations per revolution N (a multiple of the edges).
    pub positions: u32,
}

/// The grid of issue 11: speeds 60–200 rpm at the paper's tool; 3, 4 and 6 edges; R 30 and
/// 80 mm; six edges at R 80; 80 rpm at R 80.
pub const GRID: &[Point] = &[
    Point::new(60.0, 2, 62.5, 50),
    Point::new(80.0, 2, 62.5, 50),
    Point::new(100.0, 2, 62.5, 50),
    Point::new(150.0, 2, 62.5, 50),
    Point::new(200.0, 2, 62.5, 50),
    Point::new(100.0, 3, 62.5, 48),
    Point::new(100.0, 4, 62.5, 48),
    Point::new(100.0, 6, 62.5, 48),
    Point::new(100.0, 2, 30.0, 50),
    Point::new(100.0, 2, 80.0, 50),
    Point::new(100.0, 6, 80.0, 48),
    Point::new(80.0, 2, 80.0, 50),
];

impl Point {
    /// A point.
    pub const fn new(rpm: f64, edges: u32, radius_mm: f64, positions: u32) -> Point {
        Point {
            rpm,
            edges,
            radius_mm,
            positions,
        }
    }

    /// Short name, e.g. `100rpm_2e_r62.5_n50`.
    pub fn name(&self) -> String {
        format!(
            "{}rpm_{}e_r{}_n{}",
            self.rpm, self.edges, self.radius_mm, self.positions
        )
    }

    /// The point's geometry (checks R > 0 and that N is a multiple of the edges).
    pub fn geometry(&self) -> anyhow::Result<Geometry> {
        Geometry::from_positions(self.radius_mm * 1e-3, self.positions, self.edges)
            .map_err(|e| anyhow::anyhow!("grid point {}: {e}", self.name()))
    }

    /// Spin speed, rad/s.
    pub fn omega(&self) -> f64 {
        self.rpm / 60.0 * std::f64::consts::TAU
    }

    /// One revolution, s.
    pub fn revolution(&self) -> f64 {
        60.0 / self.rpm
    }
}

/// How the reference is compensated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// No lag compensation (a conventional spindle following the raw reference).
    Conventional,
    /// The paper's k1–k3 (§4), with the profile's tuned gains.
    Paper,
    /// The loop-model lead alone.
    Model,
    /// The harmonic prefilter on top of the profile's lead (the FD default).
    Prefilter,
    /// The profile's defaults plus the learning compensation.
    Learning,
}

impl Method {
    /// Every method, in the table's order.
    pub const ALL: &'static [Method] = &[
        Method::Conventional,
        Method::Paper,
        Method::Model,
        Method::Prefilter,
        Method::Learning,
    ];

    /// Name in file names and tables.
    pub fn name(self) -> &'static str {
        match self {
            Method::Conventional => "conventional",
            Method::Paper => "paper",
            Method::Model => "model",
            Method::Prefilter => "prefilter",
            Method::Learning => "learning",
        }
    }

    /// The controller settings of the method on a profile (TOML tables).
    fn settings(self, profile: Profile) -> String {
        let p = profile.name();
        match self {
            Method::Conventional => {
                format!("[controller_settings.tuning.{p}]\nprefilter = false\n")
            }
            Method::Paper => format!(
                "[controller_settings.tuning.{p}]\ncompensation = \"paper\"\nprefilter = false\n"
            ),
            Method::Model => format!(
                "[controller_settings.tuning.{p}]\ncompensation = \"model\"\nprefilter = false\n"
            ),
            Method::Prefilter => format!("[controller_settings.tuning.{p}]\nprefilter = true\n"),
            Method::Learning => "[controller_settings.learning]\nenabled = true\n".into(),
        }
    }
}

impl std::str::FromStr for Method {
    type Err = can_protocol::error::UnknownName;
    fn from_str(s: &str) -> Result<Method, Self::Err> {
        Method::ALL
            .iter()
            .copied()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                can_protocol::error::UnknownName::new(
                    "method",
                    s,
                    Method::ALL.iter().map(|m| m.name()),
                )
            })
    }
}

/// The point's timeline for a method, s.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Timeline {
    /// `track_on` event.
    pub track_on: f64,
    /// The checked revolution of tracking only.
    pub tracking: (f64, f64),
    /// `[cut] start_s` (the board 1 mm before the tip circle).
    pub cut_start: f64,
    /// The edges first touch the board.
    pub touch: f64,
    /// The checked stretch of cutting.
    pub surface: (f64, f64),
}

/// When the `speed` event is sent, s.
pub const SPEED_AT: f64 = 0.1;

/// When the nominal spindle's speed is constant to the learner's 0.5 % after the `speed`
/// event at [`SPEED_AT`]: the drive accelerates at its limit until it is within a_max τ of the
/// set speed, then closes the rest exponentially with τ (`[motor]` of spindle/nominal.toml).
pub fn speed_constant(p: &Point) -> f64 {
    let m = spindle::Spindle::nominal().motor;
    let (w, tau, amax) = (p.omega(), m.speed_time_constant, m.max_acceleration);
    let limited = (w - amax * tau).max(0.0) / amax;
    let left = w.min(amax * tau);
    SPEED_AT + limited + tau * (left / (0.005 * w)).max(1.0).ln()
}

/// The surface is checked from this long after the edges first touch the board, s (without
/// learning; with it two revolutions later).
pub const SURFACE_AFTER_TOUCH: f64 = 0.1;

/// How long the surface is checked: max(1.6 s, two revolutions).
pub fn surface_length(p: &Point) -> f64 {
    f64::max(1.6, 2.0 * p.revolution())
}

/// The timeline (see the module documentation) at the grid's feed.
pub fn timeline(p: &Point, method: Method) -> anyhow::Result<Timeline> {
    timeline_at(p, method, FeedAt::Cut)
}

/// The timeline with the feed given by `at` (the approach of 1 mm takes its time).
pub fn timeline_at(p: &Point, method: Method, at: FeedAt) -> anyhow::Result<Timeline> {
    let t = p.revolution();
    let learning = method == Method::Learning;
    let runout_revs = f64::from(controller::learning::LearningConfig::default().runout_revolutions);
    let prefilter_revs = f64::from(controller::prefilter::PrefilterConfig::default().revolutions);
    // Runout: the learner's 0.2 s of constant speed, then its revolutions (+ 50 ms margin).
    let runout_done = speed_constant(p) + 0.2 + runout_revs * t;
    let track_on = runout_done + 0.05;
    // The start angle is met within a revolution; the 50 ms ramp; the prefilter's revolutions.
    let identified = track_on + t + 0.05 + prefilter_revs * t;
    let w0 = identified + 0.02 + if learning { 3.0 * t } else { 0.0 };
    let tracking = (w0, w0 + t);
    let touch = tracking.1 + 0.1;
    let cut_start = touch - 1e-3 / feed(p, at)?.0;
    let s0 = touch + SURFACE_AFTER_TOUCH + if learning { 2.0 * t } else { 0.0 };
    Ok(Timeline {
        track_on,
        tracking,
        cut_start,
        touch,
        surface: (s0, s0 + surface_length(p)),
    })
}

/// Issue 11's targets: lag within ±20 µs, overshoot ≤ 5 % of Δ, the window error within a
/// third of the 10 µm feel threshold, and the surface below it.
const LAG_US: f64 = 20.0;
const OVERSHOOT_PCT: f64 = 5.0;
const WINDOW_UM: f64 = 10.0 / 3.0;
const SURFACE_UM: f64 = 10.0;
/// The speed in the cut is checked within this share of [`cut_point`]'s, so the feed per edge is
/// L to this share (the plant, which carves with the true path and integrates the whole rotor,
/// measured within 0.25 % of the model at every grid point when this was written).
const CUT_SPEED_SHARE: f64 = 0.005;

/// Where the default method does not reach a target at a point of the catalog: the measured
/// cause, written as the report row's reason (the check is then a report row, not a failure).
fn known_limit(profile: Profile, p: &Point, metric: Metric) -> Option<&'static str> {
    let key = (profile, p.rpm as u32, p.edges, p.radius_mm, metric);
    LIMITS
        .iter()
        .find(|(k, _)| *k == key)
        .map(|(_, reason)| *reason)
}

type LimitKey = (Profile, u32, u32, f64, Metric);

/// The measured limits of the default method (see [`known_limit`]); the numbers are the
/// catalog runs' and the experiments named in docs/validation.md.
const LIMITS: &[(LimitKey, &str)] = &[
    (
        (Profile::Fd, 150, 2, 62.5, Metric::OvershootPct),
        "target of issue 11, not reached: measured 15.7 %; cause: the bridges saturate in 3.1 % of the \
         duties (eqs. 4-5's acceleration steps, 2.25 times the paper point's): above the FD speed \
         ceiling (docs/validation.md)",
    ),
    (
        (Profile::Fd, 150, 2, 62.5, Metric::WindowErrorRmsUm),
        "not reached: measured 3.7 um rms; cause: the bridges saturate in 3.1 % of the duties, above \
         the FD speed ceiling",
    ),
    (
        (Profile::Fd, 200, 2, 62.5, Metric::OvershootPct),
        "target of issue 11, not reached: measured 59 %; cause: the bridges saturate in 7.3 % of the \
         duties, far above the FD speed ceiling",
    ),
    (
        (Profile::Fd, 200, 2, 62.5, Metric::WindowErrorRmsUm),
        "not reached: measured 17.1 um rms; cause: the bridges saturate in 7.3 % of the duties, far \
         above the FD speed ceiling",
    ),
];

fn check(
    s: &mut String,
    metric: Metric,
    (from, to): (f64, f64),
    bound: &str,
    comment: &str,
    report_only: Option<&str>,
) {
    let _ = writeln!(s, "\n# {comment}");
    let _ = writeln!(
        s,
        "[[check]]\nmetric = \"{}\"\nfrom_s = {from:.4}\nto_s = {to:.4}\n{bound}",
        metric.name()
    );
    if let Some(r) = report_only {
        let _ = writeln!(s, "report_only = \"{}\"", r.replace('"', "'"));
    }
}

/// The scenario text of a point and method. `catalog`: issue 11's targets are checks (except
/// the known limits, report rows with their cause); otherwise (the study) every target is a
/// report row and only touching down fails.
pub fn scenario_text(
    profile: Profile,
    p: &Point,
    method: Method,
    catalog: bool,
) -> anyhow::Result<String> {
    scenario_text_at(profile, p, method, catalog, FeedAt::Cut)
}

/// [`scenario_text`] with the feed given by `at`.
pub fn scenario_text_at(
    profile: Profile,
    p: &Point,
    method: Method,
    catalog: bool,
    at: FeedAt,
) -> anyhow::Result<String> {
    let g = p.geometry()?;
    let tl = timeline_at(p, method, at)?;
    let (feed, omega_cut) = feed(p, at)?;
    let (feed, cut_rpm) = (feed * 60.0, omega_cut * 60.0 / std::f64::consts::TAU);
    let (feed_note, where_l) = match at {
        FeedAt::Cut => (
            "f_z = L",
            format!("{cut_rpm:.2} rpm, the speed the drive holds in the cut"),
        ),
        FeedAt::Set => (
            "the feed for f_z = L at the set speed (the drive sags: f_z > L in the cut)",
            format!(
                "{} rpm, the set speed (the drive holds {cut_rpm:.2} rpm in the cut)",
                p.rpm
            ),
        ),
    };
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Generated by `hil grid` (scenarios/src/grid.rs): edit the generator, not this file.\n\
         description = \"Operating grid (issue 11): {} rpm, {} edges, R = {} mm, N = {}, {feed_note}, {} {}, no per-point tuning\"\n\
         profile = \"{}\"\nduration_s = {:.4}\n",
        p.rpm,
        p.edges,
        p.radius_mm,
        p.positions,
        profile.name().to_uppercase(),
        method.name(),
        profile.name(),
        tl.surface.1
    );
    let _ = writeln!(
        s,
        "# The tool of this point, for the plant (its true spindle) and the controller's trajectory.\n\
         [spindle_settings.tool]\nradius_mm = {}\nedges = {}\n\
         edge_offset_deg = {:.6}      # edge 1 down at the middle of window 1 (φ_l/2)\n\n\
         [controller_settings.trajectory]\ntool_radius_mm = {}\npositions = {}\nedges = {}\n",
        p.radius_mm,
        p.edges,
        (g.phi_l / 2.0).to_degrees(),
        p.radius_mm,
        p.positions,
        p.edges
    );
    let settings = method.settings(profile);
    let _ = writeln!(s, "{settings}");
    let _ = writeln!(
        s,
        "[cut]\nstart_s = {:.4}              # the edges first touch the board at {:.4} s (1 mm of approach)\n\
         feed_m_per_min = {:.5}       # f_z = L = {:.3} mm with {} edges at {where_l}\n",
        tl.cut_start,
        tl.touch,
        feed,
        g.chord() * 1e3,
        p.edges,
    );
    let _ = writeln!(
        s,
        "[[event]]\nat_s = 0.02\naction = \"levitate\"\n\n\
         [[event]]\nat_s = {SPEED_AT}\naction = \"speed\"\nrpm = {}\n\n\
         [[event]]\nat_s = {:.4}\naction = \"track_on\"\ncompensate = {}\nstart_angle_deg = 180.0\nramp_time_s = 0.05",
        p.rpm,
        tl.track_on,
        method != Method::Conventional
    );
    let _ = writeln!(
        s,
        "\n# No backup-bearing contact (radial clearance 0.25 mm, docs/architecture.md §9).\n\
         [[check]]\nmetric = \"touchdowns\"\nequals = 0"
    );
    targets(&mut s, profile, p, &tl, catalog, at, cut_rpm)?;
    Ok(s)
}

/// The checks of a grid scenario: no touchdown is checked by the caller; here issue 11's
/// targets (lag, overshoot, window error, surface), the speed in the cut and the evidence rows.
/// `catalog`: targets are checks except the known limits; otherwise every target is a row.
fn targets(
    s: &mut String,
    profile: Profile,
    p: &Point,
    tl: &Timeline,
    catalog: bool,
    at: FeedAt,
    cut_rpm: f64,
) -> anyhow::Result<()> {
    let g = p.geometry()?;
    let row = |m: Metric| -> Option<&'static str> {
        if catalog && at == FeedAt::Set && m == Metric::SurfacePvUm {
            Some(
                "the surface at the set speed's feed, for comparison with the grid's: the drive \
                 sags in the cut, the feed per edge grows to L ω_set/ω_cut and the flats no longer \
                 meet",
            )
        } else if catalog {
            known_limit(profile, p, m)
        } else {
            Some("grid study: issue 11's target, measured")
        }
    };
    // ẏ at the window edges: ω dy/dp at p = 0 (= ω R sin(φ_l/2) = ωL/2).
    let dy = p.omega() * g.arc(0.0).1;
    check(
        s,
        Metric::LagUs,
        tl.tracking,
        &format!("min = {:.1}\nmax = {:.1}", -LAG_US, LAG_US),
        &format!(
            "Issue 11's lag target, ±20 µs, over one revolution of tracking only (a lag τ shifts the \
             path by ẏτ, most at the window edges where ẏ = ωL/2 = {:.2} mm/s).",
            dy * 1e3
        ),
        row(Metric::LagUs),
    );
    check(
        s,
        Metric::OvershootPct,
        tl.tracking,
        &format!("max = {OVERSHOOT_PCT:.1}"),
        &format!(
            "Issue 11's overshoot target, 5 % of Δ = {:.2} µm.",
            g.amplitude() * 1e6
        ),
        row(Metric::OvershootPct),
    );
    check(
        s,
        Metric::WindowErrorRmsUm,
        tl.tracking,
        &format!("max = {WINDOW_UM:.2}"),
        "Tracking only: the window error within a third of the 10 µm feel threshold (the \
         windows' p-v is about three times their rms).",
        row(Metric::WindowErrorRmsUm),
    );
    let surface_target = p.rpm <= 150.0;
    check(
        s,
        Metric::SurfacePvUm,
        tl.surface,
        &format!("max = {SURFACE_UM:.1}"),
        if surface_target {
            "Cutting: below the 10 µm a hand can feel (issue 11's target up to 150 rpm)."
        } else {
            "Cutting: the 10 µm a hand can feel (issue 11 sets no target above 150 rpm: a report row)."
        },
        if surface_target {
            row(Metric::SurfacePvUm)
        } else {
            Some("above 150 rpm issue 11 sets no surface target")
        },
    );
    // The speed in the cut (held: it makes the feed per edge L), then evidence for the causes
    // of a miss: the window error in the cut, the bridges' saturation while tracking.
    check(
        s,
        Metric::SpinSpeedRpm,
        tl.surface,
        &format!(
            "min = {:.2}\nmax = {:.2}",
            (1.0 - CUT_SPEED_SHARE) * cut_rpm,
            (1.0 + CUT_SPEED_SHARE) * cut_rpm
        ),
        &format!(
            "The speed in the cut within {:.1} % of the {cut_rpm:.2} rpm the nominal drive holds against the \
             cutting torque (grid::cut_speed), so the feed per edge is L to {:.1} %.",
            CUT_SPEED_SHARE * 100.0,
            CUT_SPEED_SHARE * 100.0
        ),
        row(Metric::SpinSpeedRpm),
    );
    check(
        s,
        Metric::WindowErrorRmsUm,
        tl.surface,
        &format!("max = {WINDOW_UM:.2}"),
        "Report row: the window error in the cut.",
        Some("evidence: the window error in the cut"),
    );
    check(
        s,
        Metric::DutySaturatedPct,
        tl.tracking,
        "max = 1.0",
        "Report row: duties at the bridges' limit while tracking (above about 1 % the overshoot is the bridges').",
        Some("evidence: the bridges' saturation while tracking"),
    );
    Ok(())
}

/// The catalog file name of a point's default-method scenario.
pub fn catalog_name(profile: Profile, p: &Point) -> String {
    format!("grid_{}_{}", profile.name(), p.name())
}

/// The catalog scenario of a point: the profile's default method with the targets as checks.
pub fn catalog_text(profile: Profile, p: &Point) -> anyhow::Result<String> {
    catalog_text_at(profile, p, FeedAt::Cut)
}

/// [`catalog_text`] with the feed given by `at`.
pub fn catalog_text_at(profile: Profile, p: &Point, at: FeedAt) -> anyhow::Result<String> {
    let method = match profile {
        Profile::Fd => Method::Prefilter,
        Profile::Classic => Method::Paper,
    };
    scenario_text_at(profile, p, method, true, at)
}

/// Every generated catalog scenario of a profile: (file stem, text). The grid's points, then
/// [`SET_SPEED_FEED`] at the set speed's feed.
pub fn catalog(profile: Profile) -> anyhow::Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    for p in GRID {
        out.push((catalog_name(profile, p), catalog_text(profile, p)?));
    }
    for p in SET_SPEED_FEED {
        out.push((
            format!("{}_set_speed_feed", catalog_name(profile, p)),
            catalog_text_at(profile, p, FeedAt::Set)?,
        ));
    }
    Ok(out)
}

/// One measured cell of the grid table.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    /// Point.
    pub point: Point,
    /// Method.
    pub method: Method,
    /// Touched down (then the other values mean nothing).
    pub touchdown: bool,
    /// Lag, µs; overshoot, %; window error tracking only, µm; surface p-v, µm; window error in
    /// the cut, µm; speed in the cut, rpm; duties saturated while tracking, %.
    pub values: [f64; 7],
}

const CELL_METRICS: [(Metric, bool); 7] = [
    (Metric::LagUs, false),
    (Metric::OvershootPct, false),
    (Metric::WindowErrorRmsUm, false),
    (Metric::SurfacePvUm, true),
    (Metric::WindowErrorRmsUm, true),
    (Metric::SpinSpeedRpm, true),
    (Metric::DutySaturatedPct, false),
];

impl Cell {
    /// Surface p-v in the cut, µm.
    pub fn surface_pv_um(&self) -> f64 {
        self.values[3]
    }

    /// Mean spin speed in the cut, rpm.
    pub fn cut_spin_speed_rpm(&self) -> f64 {
        self.values[5]
    }

    /// The cell of a finished run (its checks carry the values).
    pub fn of(point: Point, method: Method, o: &RunOutcome) -> anyhow::Result<Cell> {
        let tl = timeline(&point, method)?;
        let value = |m: Metric, cut: bool| {
            let from = if cut { tl.surface.0 } else { tl.tracking.0 };
            o.checks
                .iter()
                .find(|c| c.metric == m && (c.from_s - from).abs() < 1e-3)
                .map_or(f64::NAN, |c| c.value)
        };
        let touchdown = o
            .checks
            .iter()
            .any(|c| c.metric == Metric::Touchdowns && !c.pass);
        Ok(Cell {
            point,
            method,
            touchdown,
            values: CELL_METRICS.map(|(m, cut)| value(m, cut)),
        })
    }

    /// Whether lag, overshoot and (up to 150 rpm) surface meet issue 11's targets.
    pub fn meets_targets(&self) -> bool {
        let [lag, over, _, surface, ..] = self.values;
        !self.touchdown
            && lag.abs() <= LAG_US
            && over <= OVERSHOOT_PCT
            && (self.point.rpm > 150.0 || surface < SURFACE_UM)
    }

    /// "lag / overshoot / window error / **surface**" for the table.
    pub fn text(&self) -> String {
        if self.touchdown {
            return "touchdown".into();
        }
        let [lag, over, win, surface, ..] = self.values;
        // −0.4 µs is shown as 0, not "-0".
        let lag = if lag.abs() < 0.5 { 0.0 } else { lag };
        let mark = |ok: bool| if ok { "" } else { "✗" };
        format!(
            "{lag:.0}{} µs / {over:.1}{} % / {win:.2} µm / **{surface:.1}**{} µm",
            mark(lag.abs() <= LAG_US),
            mark(over <= OVERSHOOT_PCT),
            mark(self.point.rpm > 150.0 || surface < SURFACE_UM)
        )
    }
}

/// The grid table in markdown: one row per point, one column per method.
pub fn markdown(cells: &[Cell], methods: &[Method]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| point (rpm, edges, R mm, N) | {} |",
        methods
            .iter()
            .map(|m| m.name())
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(s, "|---|{}", "---|".repeat(methods.len()));
    let mut points: Vec<Point> = Vec::new();
    for c in cells {
        if !points.contains(&c.point) {
            points.push(c.point);
        }
    }
    for p in points {
        let row: Vec<String> = methods
            .iter()
            .map(|m| {
                cells
                    .iter()
                    .find(|c| c.point == p && c.method == *m)
                    .map_or("—".into(), Cell::text)
            })
            .collect();
        let _ = writeln!(
            s,
            "| {} rpm, {}, {}, {} | {} |",
            p.rpm,
            p.edges,
            p.radius_mm,
            p.positions,
            row.join(" | ")
        );
    }
    s
}

/// The grid table as CSV (one line per run).
pub fn csv(cells: &[Cell]) -> String {
    let mut s = String::from(
        "rpm,edges,radius_mm,positions,method,touchdown,lag_us,overshoot_pct,window_error_rms_um,\
         surface_pv_um,cut_window_error_rms_um,cut_spin_speed_rpm,duty_saturated_pct,meets_targets\n",
    );
    for c in cells {
        let p = c.point;
        let v: Vec<String> = c.values.iter().map(|v| format!("{v:.4}")).collect();
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{}",
            p.rpm,
            p.edges,
            p.radius_mm,
            p.positions,
            c.method.name(),
            c.touchdown,
            v.join(","),
            c.meets_targets()
        );
    }
    s
}

/// Options of a grid study.
#[derive(Clone, Debug)]
pub struct GridOptions {
    /// Bus profile.
    pub profile: Profile,
    /// Methods (columns).
    pub methods: Vec<Method>,
    /// Output directory: one run directory and scenario file per cell, grid.csv, grid.md.
    pub out: PathBuf,
    /// Parallel runs.
    pub jobs: usize,
    /// Keep each run's recording and bus log.
    pub keep: bool,
}

/// Run the grid: every point of [`GRID`] with every method; writes the scenario files, the
/// runs, grid.csv and grid.md into the output directory and returns the cells.
pub fn study(opts: &GridOptions) -> anyhow::Result<Vec<Cell>> {
    for (k, m) in opts.methods.iter().enumerate() {
        if opts.methods[..k].contains(m) {
            anyhow::bail!(
                "method {} given twice (each method is one column and one run per point)",
                m.name()
            );
        }
    }
    if opts.methods.is_empty() {
        anyhow::bail!("no method given");
    }
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    // Every scenario first: a bad one fails before anything runs.
    let mut runs = Vec::new();
    for p in GRID {
        for &m in &opts.methods {
            let name = format!("{}_{}_{}", opts.profile.name(), p.name(), m.name());
            let path = opts.out.join(format!("{name}.toml"));
            let text = scenario_text(opts.profile, p, m, false)?;
            std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
            let sc = Scenario::from_toml_str(&text, &path)?;
            runs.push((*p, m, sc, opts.out.join(&name)));
        }
    }
    let done = std::sync::atomic::AtomicUsize::new(0);
    let results = crate::shard::parallel(
        opts.jobs,
        &runs,
        can_protocol::shell::stop_requested,
        |(p, m, sc, dir)| -> anyhow::Result<Cell> {
            let o = run_one(sc, dir, opts.keep)?;
            let cell = Cell::of(*p, *m, &o)?;
            let n = done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
            println!("[{n}/{}] {}: {}", runs.len(), sc.name, cell.text());
            Ok(cell)
        },
    );
    // An interrupted study writes no table: the runs cut short would show values of windows
    // they never reached.
    if can_protocol::shell::stop_requested() {
        let finished = results.iter().filter(|r| r.is_some()).count();
        anyhow::bail!(
            "interrupted: {finished} of {} runs had started; no table written",
            runs.len()
        );
    }
    let mut cells = Vec::new();
    for r in results {
        match r {
            Some(c) => cells.push(c?),
            None => anyhow::bail!("interrupted"),
        }
    }
    std::fs::write(opts.out.join("grid.csv"), csv(&cells))?;
    std::fs::write(opts.out.join("grid.md"), markdown(&cells, &opts.methods))?;
    Ok(cells)
}

fn run_one(sc: &Scenario, out: &Path, keep: bool) -> anyhow::Result<RunOutcome> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    crate::study::run_trial(&rt, sc, out, keep, &crate::dut::Dut::Builtin)
}

#[cfg(test)]
mod tests;
