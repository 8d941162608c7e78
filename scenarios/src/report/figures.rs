//! The report's figures (SVG, `crate::plot`): one function per figure, each from the runs'
//! recorded traces.

use super::*;
use crate::plot::{figure, Panel, Series};
use crate::study::CeilingResult;
use anyhow::{bail, Context};
use controller::trajectory::{Shape, Trajectory};
use std::collections::BTreeMap;
use std::f64::consts::TAU;
use std::path::Path;

/// Every figure of the report into `dir`.
pub(super) fn draw(
    runs: &Runs,
    ceilings: &[(&str, CeilingResult)],
    dir: &Path,
) -> anyhow::Result<()> {
    fig4_trajectory(dir)?;
    figs9_11_windows(runs, dir)?;
    fig12_edge_path(runs, dir)?;
    fig13_period(runs, dir)?;
    fig14_revolutions(runs, dir)?;
    surfaces(runs, dir)?;
    sensitivity(runs, dir)?;
    ceiling_figure(ceilings, dir)?;
    Ok(())
}

/// Fig. 4: the trajectory, computed by the controller's code.
fn fig4_trajectory(dir: &Path) -> anyhow::Result<()> {
    // Fig. 4: the trajectory, computed by the controller's code.
    let (g, omega) = paper_geometry();
    let angles: Vec<f64> = (0..=1200)
        .map(|k| -7.2 + 21.6 * f64::from(k) / 1200.0)
        .collect();
    let mut t = Trajectory::new(g, 0.0, 250e-6);
    let mut shape_series = Vec::new();
    for (k, (name, shape)) in [
        ("paper (eqs. 4–5, C1)", Shape::Paper),
        ("smooth (C2 return half)", Shape::Smooth),
        (
            "windowed (C2, still outside)",
            Shape::Windowed {
                transition: g.phi_l,
            },
        ),
    ]
    .into_iter()
    .enumerate()
    {
        t.shape = shape;
        shape_series.push(Series::line(
            name,
            k,
            angles
                .iter()
                .map(|&a| (a, um(t.raw(a.to_radians(), omega).y)))
                .collect(),
        ));
    }
    t.shape = Shape::Paper;
    let d = g.amplitude();
    let (vmax, amax) = (
        omega * g.radius * (g.phi_l / 2.0).sin(),
        omega * omega * g.radius,
    );
    let scaled = |f: &dyn Fn(f64) -> f64| -> Vec<(f64, f64)> {
        angles.iter().map(|&a| (a, f(a.to_radians()))).collect()
    };
    figure(
        &dir.join("fig04_trajectory.svg"),
        &[
            Panel {
                title: "Fig. 4: reference y, velocity and acceleration (scaled to Δ), 100 rpm"
                    .into(),
                x_label: "spin angle from the start of window 1, °".into(),
                y_label: "µm".into(),
                series: vec![
                    Series::line("y", 0, scaled(&|p| um(t.raw(p, omega).y))),
                    Series::line(
                        "ẏ · Δ / max ẏ",
                        1,
                        scaled(&|p| um(t.raw(p, omega).v / vmax * d)),
                    ),
                    Series::line(
                        "ÿ · Δ / ω²R",
                        2,
                        scaled(&|p| um(t.raw(p, omega).a / amax * d)),
                    ),
                ],
                ..Panel::default()
            },
            Panel {
                title: "Beyond: the same arcs in the windows, other returns".into(),
                x_label: "spin angle from the start of window 1, °".into(),
                y_label: "y, µm".into(),
                series: shape_series,
                ..Panel::default()
            },
        ],
        2,
        (1400, 460),
    )?;

    Ok(())
}

/// Figs. 9 and 11: desired against actual y around a cutting window.
fn figs9_11_windows(runs: &Runs, dir: &Path) -> anyhow::Result<()> {
    // Figs. 9 and 11: desired vs actual y around a cutting window (tracking only).
    for (file, name, title) in [
        (
            "fig09_uncompensated.svg",
            "paper_uncompensated",
            "Fig. 9: without lag compensation",
        ),
        (
            "fig11_compensated.svg",
            "paper_compensated",
            "Fig. 11: with the FD defaults (model lead and harmonic prefilter)",
        ),
    ] {
        let (sc, o) = runs.get(name)?;
        let t0 = if name == "paper_compensated" {
            TRACK + 0.2
        } else {
            1.0
        };
        let k =
            window_start(sc, o, t0).with_context(|| format!("no cutting window after {t0} s"))?;
        let tw = o.traces.t[k];
        let (a, b) = (tw - 0.015, tw + 0.025);
        figure(
            &dir.join(file),
            &[Panel {
                title: format!("{title} — {name}; a cutting window starts at 0 ms"),
                x_label: "time from the window start, ms".into(),
                y_label: "y, µm".into(),
                series: vec![
                    Series::line(
                        "desired (eqs. 4–5)",
                        7,
                        time_series(o, a, b, tw, &o.traces.ideal_y),
                    ),
                    Series::line(
                        "actual (true tool centre)",
                        1,
                        time_series(o, a, b, tw, &o.traces.tool_y),
                    ),
                ],
                ..Panel::default()
            }],
            1,
            (1000, 420),
        )?;
    }

    Ok(())
}

/// Fig. 12: the edge path near the bottom, in board coordinates.
fn fig12_edge_path(runs: &Runs, dir: &Path) -> anyhow::Result<()> {
    let (g, _) = paper_geometry();
    // Fig. 12: the edge path near the bottom, in board coordinates.
    let flat = um(g.amplitude());
    let mut panels = Vec::new();
    for (k, (name, title)) in [
        ("cut_hover", "held at the centre (conventional)"),
        ("paper_uncompensated", "paper, uncompensated"),
        ("paper_compensated", "paper, compensated"),
        ("paper_learning", "compensated + learning"),
    ]
    .into_iter()
    .enumerate()
    {
        let (_, o) = runs.get(name)?;
        let strips = o.traces.edge_path.clone().unwrap_or_default();
        let last: Vec<&Vec<(f32, f32)>> = strips.iter().rev().take(6).collect();
        let u0 = last
            .iter()
            .flat_map(|s| s.iter().map(|p| f64::from(p.0)))
            .fold(f64::INFINITY, f64::min);
        let mut series = Vec::new();
        for (j, s) in last.iter().rev().enumerate() {
            series.push(Series::line(
                if j == 0 {
                    "edge tip, last six passes"
                } else {
                    ""
                },
                k,
                s.iter()
                    .map(|p| ((f64::from(p.0) - u0) * 0.1, f64::from(p.1)))
                    .collect(),
            ));
        }
        panels.push(Panel {
            title: format!("Fig. 12 — {title} ({name})"),
            x_label: "board position, mm".into(),
            y_label: "height above the circle's bottom, µm".into(),
            series,
            y: Some((-5.0, 80.0)),
            hlines: vec![(flat, "flat surface (Δ)".into())],
            ..Panel::default()
        });
    }
    figure(&dir.join("fig12_edge_path.svg"), &panels, 2, (1400, 820))?;

    Ok(())
}

/// Fig. 13: the error within one oscillation period.
fn fig13_period(runs: &Runs, dir: &Path) -> anyhow::Result<()> {
    let (g, _) = paper_geometry();
    // Fig. 13: the error within one oscillation period, without and with compensation.
    let mut series = Vec::new();
    for (k, (name, label)) in [
        ("paper_uncompensated", "without compensation"),
        ("paper_compensated", "with compensation"),
    ]
    .into_iter()
    .enumerate()
    {
        let (sc, o) = runs.get(name)?;
        let tr = &o.traces;
        let (a, b) = if name == "paper_compensated" {
            (TRACK, TRACK_END)
        } else {
            (0.6, 1.5)
        };
        let pts = (0..tr.t.len())
            .filter(|&i| tr.t[i] >= a && tr.t[i] <= b)
            .map(|i| {
                let p = (tr.spin_angle[i] - sc.trajectory.angle_offset)
                    .rem_euclid(2.0 * g.phi_l)
                    .to_degrees();
                (p, um(tr.tool_y[i] - tr.ideal_y[i]))
            })
            .collect();
        series.push(Series::dots(label, k + 1, pts));
    }
    figure(
        &dir.join("fig13_period_error.svg"),
        &[Panel {
            title: "Fig. 13: tracking error over the oscillation period (tracking only: uncompensated 0.6–1.5 s, compensated 4.4–5.0 s); the window is 0–3.6°".into(),
            x_label: "angle within the period 2φ_l, °".into(),
            y_label: "true tool y − desired, µm".into(),
            series,
            hlines: vec![(0.0, String::new())],
            ..Panel::default()
        }],
        1,
        (1000, 440),
    )?;

    Ok(())
}

/// Fig. 14: the error over whole revolutions.
fn fig14_revolutions(runs: &Runs, dir: &Path) -> anyhow::Result<()> {
    // Fig. 14: the error over whole revolutions.
    let mut panels = Vec::new();
    for (name, from, to, title) in [
        (
            "paper_compensated",
            TRACK,
            CUT + 1.6,
            "FD defaults (cut from 5.1 s)",
        ),
        (
            "paper_learning",
            7.8,
            9.6,
            "compensated + learning, in the cut",
        ),
    ] {
        let (_, o) = runs.get(name)?;
        let tr = &o.traces;
        let mut series = Vec::new();
        let mut rev = 0;
        let mut pts = Vec::new();
        let mut last = f64::NAN;
        for i in 0..tr.t.len() {
            if tr.t[i] < from || tr.t[i] > to {
                continue;
            }
            let a = tr.spin_angle[i].rem_euclid(TAU);
            if a < last && !pts.is_empty() {
                series.push(Series::line(
                    &format!("revolution {}", rev + 1),
                    rev,
                    std::mem::take(&mut pts),
                ));
                rev += 1;
            }
            last = a;
            pts.push((a.to_degrees(), um(tr.tool_y[i] - tr.ideal_y[i])));
        }
        if !pts.is_empty() {
            series.push(Series::line(&format!("revolution {}", rev + 1), rev, pts));
        }
        panels.push(Panel {
            title: format!("Fig. 14: error over revolutions — {title} ({name})"),
            x_label: "spin angle, °".into(),
            y_label: "true tool y − desired, µm".into(),
            series,
            x: Some((0.0, 360.0)),
            ..Panel::default()
        });
    }
    figure(&dir.join("fig14_revolutions.svg"), &panels, 1, (1200, 820))?;

    Ok(())
}

/// The generated surfaces.
fn surfaces(runs: &Runs, dir: &Path) -> anyhow::Result<()> {
    // Surfaces.
    let mut series = Vec::new();
    for (k, name) in [
        "cut_hover",
        "paper_uncompensated",
        "paper_compensated",
        "paper_learning",
    ]
    .into_iter()
    .enumerate()
    {
        let (sc, o) = runs.get(name)?;
        let Some((u, h)) = &o.traces.surface else {
            bail!("{name} produced no surface");
        };
        let check = sc
            .checks
            .iter()
            .find(|c| c.metric == crate::metrics::Metric::SurfacePvUm)
            .context("a surface check")?;
        let (u0, u1) =
            crate::evaluate::finished_region(sc, &sc.plant_spindle()?, check.from, check.to)
                .with_context(|| format!("{name}: no finished surface in its check window"))?;
        let pts = u
            .iter()
            .zip(h)
            .filter(|(x, _)| **x >= u0 && **x <= u1)
            .step_by(4)
            .map(|(x, y)| ((x - u0) * 1e3, um(y + sc.trajectory.geometry.radius)))
            .collect();
        series.push(Series::line(name, k, pts));
    }
    figure(
        &dir.join("surfaces.svg"),
        &[Panel {
            title: "Generated surfaces (the finished part of each scenario's surface window)"
                .into(),
            x_label: "board position from the window's start, mm".into(),
            y_label: "height above the circle's bottom, µm".into(),
            series,
            ..Panel::default()
        }],
        1,
        (1100, 440),
    )?;

    Ok(())
}

/// ISO 14839-3 sensitivity.
fn sensitivity(runs: &Runs, dir: &Path) -> anyhow::Result<()> {
    // ISO 14839-3 sensitivity.
    let mut panels = Vec::new();
    for name in ["sensitivity_fd", "sensitivity_classic"] {
        let (_, o) = runs.get(name)?;
        let mut by_probe: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
        for p in &o.sensitivity {
            by_probe
                .entry(&p.probe)
                .or_default()
                .push((p.freq_hz, p.magnitude));
        }
        panels.push(Panel {
            title: format!("ISO 14839-3 sensitivity — {name}"),
            x_label: "frequency, Hz".into(),
            y_label: "|G_s|".into(),
            series: by_probe
                .into_iter()
                .enumerate()
                .map(|(k, (p, pts))| Series::line(p, k, pts))
                .collect(),
            log_x: true,
            y: Some((0.0, 7.5)),
            hlines: vec![
                (3.0, "zone A/B (3)".into()),
                (4.0, "B/C (4)".into()),
                (5.0, "C/D (5)".into()),
            ],
            ..Panel::default()
        });
    }
    figure(&dir.join("sensitivity.svg"), &panels, 2, (1400, 460))?;

    Ok(())
}

/// The speed ceilings.
fn ceiling_figure(ceilings: &[(&str, CeilingResult)], dir: &Path) -> anyhow::Result<()> {
    // Speed ceilings.
    let metric_vs_rpm = |r: &CeilingResult, metric: &str| -> Vec<(f64, f64)> {
        let mut v: Vec<(f64, f64)> = r
            .tried
            .iter()
            .filter_map(|t| {
                t.values
                    .iter()
                    .find(|(m, _)| m == metric)
                    .map(|(_, v)| (t.rpm, v.min(60.0)))
            })
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        v
    };
    let mk = |metric: &str| -> Vec<Series> {
        ceilings
            .iter()
            .enumerate()
            .map(|(k, (label, r))| Series::line(label, k, metric_vs_rpm(r, metric)))
            .collect()
    };
    figure(
        &dir.join("speed_ceiling.svg"),
        &[
            Panel {
                title: "Speed ceiling: cutting-window error against speed (clipped at 60 µm)"
                    .into(),
                x_label: "spin speed, rpm".into(),
                y_label: "window error rms, µm".into(),
                series: mk("window_error_rms_um"),
                hlines: vec![(10.0, "bound (10 µm)".into())],
                y: Some((0.0, 40.0)),
                ..Panel::default()
            },
            Panel {
                title: "… and the voltage: time at full duty".into(),
                x_label: "spin speed, rpm".into(),
                y_label: "duty saturated, % of samples".into(),
                series: mk("duty_saturated_pct"),
                hlines: vec![(1.0, "bound (1 %)".into())],
                y: Some((0.0, 12.0)),
                ..Panel::default()
            },
        ],
        2,
        (1400, 460),
    )?;
    Ok(())
}
