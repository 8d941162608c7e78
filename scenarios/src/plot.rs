//! Line charts as SVG (plotters, SVG backend only: no fonts or bitmaps needed), for the
//! validation report.

use anyhow::anyhow;
use plotters::prelude::*;
use std::path::Path;

/// Colours of the series, in order (Tableau 10).
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// One data series.
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Colour.
    pub color: RGBColor,
    /// Points (x, y).
    pub points: Vec<(f64, f64)>,
    /// Draw dots instead of a line.
    pub dots: bool,
}

impl Series {
    /// A line.
    pub fn line(name: &str, color: usize, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            color: PALETTE[color % PALETTE.len()],
            points,
            dots: false,
        }
    }

    /// Dots.
    pub fn dots(name: &str, color: usize, points: Vec<(f64, f64)>) -> Series {
        Series {
            dots: true,
            ..Series::line(name, color, points)
        }
    }
}

/// One chart of a figure.
#[derive(Clone, Debug, Default)]
pub struct Panel {
    /// Title.
    pub title: String,
    /// x axis label.
    pub x_label: String,
    /// y axis label.
    pub y_label: String,
    /// Series.
    pub series: Vec<Series>,
    /// x range (None: from the data).
    pub x: Option<(f64, f64)>,
    /// y range (None: from the data, 5 % margin).
    pub y: Option<(f64, f64)>,
    /// Logarithmic x axis (the data stay linear).
    pub log_x: bool,
    /// Horizontal reference lines (value, legend text).
    pub hlines: Vec<(f64, String)>,
}

fn range(v: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in v.filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 1.0, hi + 1.0);
    }
    let m = (hi - lo) * pad;
    (lo - m, hi + m)
}

/// Draw panels on a grid of `cols` columns into an SVG file of `size` pixels.
pub fn figure(path: &Path, panels: &[Panel], cols: usize, size: (u32, u32)) -> anyhow::Result<()> {
    let err = |e: &dyn std::fmt::Display| anyhow!("{}: {e}", path.display());
    let root = SVGBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols);
    let areas = root.split_evenly((rows, cols));
    for (p, area) in panels.iter().zip(areas.iter()) {
        let tx = |x: f64| if p.log_x { x.max(1e-300).log10() } else { x };
        let (x0, x1) = match p.x {
            Some((a, b)) => (tx(a), tx(b)),
            None => range(
                p.series
                    .iter()
                    .flat_map(|s| s.points.iter().map(|q| tx(q.0))),
                0.0,
            ),
        };
        let (y0, y1) = p.y.unwrap_or_else(|| {
            range(
                p.series
                    .iter()
                    .flat_map(|s| s.points.iter().map(|q| q.1))
                    .chain(p.hlines.iter().map(|h| h.0)),
                0.05,
            )
        });
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, ("sans-serif", 17))
            .margin(10)
            .x_label_area_size(38)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| err(&e))?;
        let log = p.log_x;
        let fmt_x = move |v: &f64| {
            if log {
                let f = 10f64.powf(*v);
                if f >= 100.0 {
                    format!("{f:.0}")
                } else {
                    format!("{f:.3}")
                        .trim_end_matches('0')
                        .trim_end_matches('.')
                        .to_string()
                }
            } else {
                // Grid values are sums of steps: 0.21000000000000002 is labelled 0.21.
                format!("{}", (v * 1e9).round() / 1e9)
            }
        };
        chart
            .configure_mesh()
            .x_desc(&p.x_label)
            .y_desc(&p.y_label)
            .x_label_formatter(&fmt_x)
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|e| err(&e))?;
        for (k, (v, name)) in p.hlines.iter().enumerate() {
            let c = RGBColor(120, 120, 120).mix(0.7);
            let pts = vec![(x0, *v), (x1, *v)];
            let a = chart
                .draw_series(LineSeries::new(pts, c.stroke_width(1)))
                .map_err(|e| err(&e))?;
            if !name.is_empty() {
                a.label(name.clone()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], RGBColor(120, 120, 120))
                });
            }
            let _ = k;
        }
        for s in &p.series {
            let color = s.color;
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .filter(|q| q.0.is_finite() && q.1.is_finite())
                .map(|q| (tx(q.0), q.1))
                .collect();
            let anno = if s.dots {
                chart
                    .draw_series(pts.iter().map(|&q| Circle::new(q, 3, color.filled())))
                    .map_err(|e| err(&e))?
            } else {
                chart
                    .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                    .map_err(|e| err(&e))?
            };
            if !s.name.is_empty() {
                let dots = s.dots;
                anno.label(s.name.clone()).legend(move |(x, y)| {
                    // A dot series' legend mark is a dot, a line's a line.
                    let (r, line) = if dots {
                        (3, color.mix(0.0))
                    } else {
                        (0, color.mix(1.0))
                    };
                    EmptyElement::at((x, y))
                        + Circle::new((9, 0), r, color.filled())
                        + PathElement::new(vec![(0, 0), (18, 0)], line.stroke_width(2))
                });
            }
        }
        if p.series.iter().any(|s| !s.name.is_empty()) || p.hlines.iter().any(|h| !h.1.is_empty()) {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.4))
                .label_font(("sans-serif", 13))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| err(&e))?;
        }
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_an_svg_with_the_series() {
        let dir = std::env::temp_dir().join(format!("amb-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.svg");
        let panel = Panel {
            title: "t".into(),
            x_label: "f, Hz".into(),
            y_label: "|G|".into(),
            series: vec![Series::line(
                "curve",
                0,
                (1..50)
                    .map(|k| (f64::from(k) * 10.0, 1.0 / f64::from(k)))
                    .collect(),
            )],
            log_x: true,
            hlines: vec![(0.5, "limit".into())],
            ..Panel::default()
        };
        figure(&p, &[panel.clone(), panel], 2, (800, 300)).unwrap();
        let svg = std::fs::read_to_string(&p).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("curve") && svg.contains("limit"));
        assert!(svg.contains("<polyline"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
