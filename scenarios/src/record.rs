//! What the runner keeps of a run: every decoded frame as columns per message (simulated
//! time), the bus log, events; and the Rerun recording written from it in columnar chunks
//! while the run goes on (so an interrupted or failed run is readable to its end).

use re_sdk::blueprint::{
    Blueprint, Horizontal, Spatial2DView, TextLogView, TimeSeriesView, Vertical,
};
use re_sdk::log::TimeColumn;
use re_sdk::{RecordingStream, RecordingStreamBuilder};
use re_sdk_types::{archetypes, components};
use std::collections::BTreeMap;

/// One message's decoded values over time.
#[derive(Clone, Debug, Default)]
pub struct Table {
    /// Simulated time of each row, s.
    pub t: Vec<f64>,
    /// Signal names.
    pub names: Vec<String>,
    /// Values per signal (same length as `t`).
    pub cols: Vec<Vec<f64>>,
}

impl Table {
    /// Column by signal name.
    pub fn col(&self, name: &str) -> Option<&[f64]> {
        self.names
            .iter()
            .position(|n| n == name)
            .map(|k| self.cols[k].as_slice())
    }

    /// Value of a signal at or before time t (last sample ≤ t).
    pub fn at(&self, name: &str, t: f64) -> Option<f64> {
        let c = self.col(name)?;
        let k = self.t.partition_point(|&x| x <= t);
        (k > 0).then(|| c[k - 1])
    }
}

/// A text event of the run.
#[derive(Clone, Debug)]
pub struct LogEvent {
    /// Simulated time, s.
    pub t: f64,
    /// Text.
    pub text: String,
    /// Rerun level ("INFO", "WARN", "ERROR").
    pub level: &'static str,
}

/// A time series for Rerun, not yet sent: times and, row after row, `width` values each
/// (one line per value in the viewer).
struct Series {
    t: Vec<f64>,
    v: Vec<f64>,
    width: usize,
}

/// A time series of a [`Recording`], found once by its entity path ([`Recording::series`]):
/// a sample pushed to it costs no look-up and no allocation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SeriesId(usize);

/// The Rerun side of a run.
pub struct Recording {
    rec: RecordingStream,
    /// The series in the order they were first named, with their entity paths.
    series: Vec<(String, Series)>,
    /// Where each entity path is in `series`.
    by_path: BTreeMap<String, SeriesId>,
    logs_sent: usize,
    /// The simulated time of the last text event sent, s.
    last_event_t: f64,
}

/// The layout a user sees on opening a run, one quantity family (one unit) per panel: y
/// tracking over the whole run and, framed on the oscillation, while tracking; the
/// cutting-window error; the surface as it is cut with the edge path; currents; duties;
/// forces; controller timing; bus load; spin speed; events.
pub fn blueprint() -> Blueprint {
    Blueprint::new(Vertical::new([
        Horizontal::new([
            TimeSeriesView::new("y over the run: ideal, reference, true, estimate, probes (µm)")
                .with_origin("tracking")
                .into(),
            TimeSeriesView::new("y while tracking: ideal, reference, true (µm)")
                .with_origin("oscillation")
                .into(),
            TimeSeriesView::new("tool-centre error in the cutting windows (µm)")
                .with_origin("error")
                .into(),
        ])
        .into(),
        Horizontal::new([
            Spatial2DView::new(
                "surface as it is cut (orange) and edge tips (blue): x 0.1 mm, height µm",
            )
            .with_origin("surface")
            .into(),
            TimeSeriesView::new("coil currents: measured and reference (A)")
                .with_origin("currents")
                .into(),
            TimeSeriesView::new("bridge duties")
                .with_origin("duties")
                .into(),
        ])
        .into(),
        Horizontal::new([
            TimeSeriesView::new("forces (N)")
                .with_origin("forces")
                .into(),
            TimeSeriesView::new("controller compute and round trip (µs)")
                .with_origin("timing")
                .into(),
            TimeSeriesView::new("bus load (%)")
                .with_origin("bus")
                .into(),
            TimeSeriesView::new("spin speed (rpm)")
                .with_origin("spin")
                .into(),
            TextLogView::new("states, commands and faults")
                .with_origin("events")
                .into(),
        ])
        .into(),
    ]))
}

/// Events with the times they are logged at: in time order, and never before `last` (the
/// time of the last one sent, updated).
fn in_time_order<'a>(events: &'a [LogEvent], last: &mut f64) -> Vec<(&'a LogEvent, f64)> {
    let mut v: Vec<&LogEvent> = events.iter().collect();
    v.sort_by(|a, b| a.t.total_cmp(&b.t));
    v.into_iter()
        .map(|e| {
            *last = last.max(e.t);
            (e, *last)
        })
        .collect()
}

/// Where a run's recording goes.
#[derive(Clone, Debug)]
pub enum Sink<'a> {
    /// An `.rrd` file.
    File(&'a std::path::Path),
    /// A viewer spawned for the run (needs a display).
    Spawn,
    /// A running viewer or `rerun --serve-grpc` at this gRPC URL
    /// (`rerun+http://HOST:PORT/proxy`).
    Connect(String),
}

/// The default gRPC URL of a local Rerun viewer or server.
pub const DEFAULT_CONNECT: &str = "rerun+http://127.0.0.1:9876/proxy";

/// Whether something listens at a `rerun+http://HOST:PORT/...` URL (a TCP connect, 2 s at
/// most): the error names the URL and what to start.
fn check_endpoint(url: &str) -> anyhow::Result<()> {
    use std::net::ToSocketAddrs;
    let hostport = url
        .split_once("://")
        .map(|(_, rest)| rest.split('/').next().unwrap_or(""))
        .filter(|h| !h.is_empty())
        .ok_or_else(|| anyhow::anyhow!("--connect {url}: expected rerun+http://HOST:PORT/proxy"))?;
    let addrs: Vec<_> = hostport
        .to_socket_addrs()
        .map_err(|e| anyhow::anyhow!("--connect {url}: {e}"))?
        .collect();
    for a in &addrs {
        if std::net::TcpStream::connect_timeout(a, std::time::Duration::from_secs(2)).is_ok() {
            return Ok(());
        }
    }
    anyhow::bail!(
        "--connect {url}: nothing listens there; start a viewer (`rerun`) or a server \
         (`rerun --serve-grpc`) first"
    )
}

impl Recording {
    /// A recording written to its [`Sink`].
    pub fn new(name: &str, sink: Sink) -> anyhow::Result<Recording> {
        let builder = RecordingStreamBuilder::new("amb-hil")
            .recording_name(name)
            .with_blueprint(blueprint());
        let rec = match sink {
            Sink::File(p) => builder.save(p)?,
            Sink::Connect(url) => {
                // The SDK would buffer for an endpoint that is not there and wait for it at
                // the end: say so before anything starts.
                check_endpoint(&url)?;
                builder.connect_grpc_opts(url)?
            }
            Sink::Spawn => {
                // A viewer that cannot open a window exits at once, and the stream would then
                // wait for it forever: say so before anything starts.
                let display = ["DISPLAY", "WAYLAND_DISPLAY"]
                    .iter()
                    .any(|v| std::env::var_os(v).is_some_and(|d| !d.is_empty()));
                if !display {
                    anyhow::bail!(
                        "--spawn opens the Rerun viewer, which needs a display (DISPLAY or \
                         WAYLAND_DISPLAY is not set); without one, record to run.rrd (drop \
                         --spawn), stream to a viewer or server elsewhere (--connect URL), or \
                         open the file later with `rerun run.rrd`"
                    );
                }
                builder.spawn()?
            }
        };
        Ok(Recording {
            rec,
            series: Vec::new(),
            by_path: BTreeMap::new(),
            logs_sent: 0,
            last_event_t: 0.0,
        })
    }

    /// The series at entity path `path`, added if it is new (one value a row; a path named
    /// with [`Recording::series_named`] has its own width, and single samples pushed to it
    /// are left out).
    pub fn series(&mut self, path: &str) -> SeriesId {
        let id = self.series_of(path, 1);
        debug_assert_eq!(
            self.series[id.0].1.width, 1,
            "series {path} has several lines"
        );
        id
    }

    /// The series at entity path `path` with `width` values a row, added if it is new.
    fn series_of(&mut self, path: &str, width: usize) -> SeriesId {
        if let Some(id) = self.by_path.get(path) {
            return *id;
        }
        let id = SeriesId(self.series.len());
        self.series.push((
            path.to_string(),
            Series {
                t: Vec::new(),
                v: Vec::new(),
                width,
            },
        ));
        self.by_path.insert(path.to_string(), id);
        id
    }

    /// A series at entity path `path` whose rows hold one value per name (one line each in
    /// the viewer, named so): samples taken together share one time and one row, which costs
    /// the recording far less than a series per value.
    pub fn series_named(&mut self, path: &str, names: &[&str]) -> anyhow::Result<SeriesId> {
        let known = self.by_path.contains_key(path);
        let id = self.series_of(path, names.len());
        let width = self.series[id.0].1.width;
        if width != names.len() {
            anyhow::bail!(
                "recording: series {path} has {width} lines, not {} ({})",
                names.len(),
                names.join(", ")
            );
        }
        if !known {
            self.rec.log_static(
                path,
                &archetypes::SeriesLines::new().with_names(names.iter().copied()),
            )?;
        }
        Ok(id)
    }

    /// Add one sample to a series (a value that is not finite is left out).
    pub fn push_to(&mut self, id: SeriesId, t: f64, v: f64) {
        self.push_row(id, t, &[v]);
    }

    /// Add one row to a series: one value per line of it (a row with a value that is not
    /// finite, or of another width than the series', is left out).
    pub fn push_row(&mut self, id: SeriesId, t: f64, row: &[f64]) {
        let s = &mut self.series[id.0].1;
        if row.len() != s.width || !row.iter().all(|v| v.is_finite()) {
            return;
        }
        s.t.push(t);
        s.v.extend_from_slice(row);
    }

    /// Add one sample to the series at entity path `path`.
    pub fn push(&mut self, path: &str, t: f64, v: f64) {
        let id = self.series(path);
        self.push_to(id, t, v);
    }

    /// Send what was added since the last flush, one columnar chunk per series, and new
    /// text events.
    pub fn flush(&mut self, events: &[LogEvent]) -> anyhow::Result<()> {
        for (path, s) in &mut self.series {
            if s.t.is_empty() {
                continue;
            }
            let times = TimeColumn::new_duration_secs("sim_time", s.t.iter().copied());
            self.rec.send_columns(
                path.as_str(),
                [times],
                archetypes::Scalars::new(s.v.iter().copied())
                    .columns(std::iter::repeat_n(s.width, s.t.len()))?,
            )?;
            // Sent is gone from here: the memory is reused for the next samples.
            s.t.clear();
            s.v.clear();
        }
        // The new events in time order (a timeline event is logged at its scheduled time,
        // which may lie a little ahead of the recorder's events of the same batch), and never
        // before one already sent: Rerun takes a timeline that steps back as out of order.
        let new = &events[self.logs_sent.min(events.len())..];
        for (e, t) in in_time_order(new, &mut self.last_event_t) {
            self.rec.set_duration_secs("sim_time", t);
            self.rec.log(
                "events",
                &archetypes::TextLog::new(e.text.as_str()).with_level(e.level),
            )?;
        }
        self.logs_sent = events.len();
        Ok(())
    }

    /// Show a series as points (no lines between samples), e.g. samples inside windows.
    pub fn as_points(&mut self, path: &str) -> anyhow::Result<()> {
        self.rec
            .log_static(path, &archetypes::SeriesPoints::new())?;
        Ok(())
    }

    /// A 2-D line (x, y) from simulated time `t` on (until the next one logged at `path`).
    pub fn line_at(
        &mut self,
        path: &str,
        t: f64,
        strips: Vec<Vec<(f32, f32)>>,
        color: [u8; 3],
    ) -> anyhow::Result<()> {
        self.rec.set_duration_secs("sim_time", t);
        self.rec.log(
            path,
            &archetypes::LineStrips2D::new(strips)
                .with_colors([components::Color::from_rgb(color[0], color[1], color[2])]),
        )?;
        Ok(())
    }

    /// A static 2-D line (x, y) shown at every time.
    pub fn static_line(
        &mut self,
        path: &str,
        strips: Vec<Vec<(f32, f32)>>,
        color: [u8; 3],
    ) -> anyhow::Result<()> {
        self.rec.log_static(
            path,
            &archetypes::LineStrips2D::new(strips)
                .with_colors([components::Color::from_rgb(color[0], color[1], color[2])]),
        )?;
        Ok(())
    }

    /// Write what was sent so far through to the file (a run killed later leaves it readable
    /// up to here).
    pub fn sync(&self) -> anyhow::Result<()> {
        self.rec.flush_blocking()?;
        Ok(())
    }

    /// Flush to disk and close.
    pub fn finish(self) -> anyhow::Result<()> {
        self.rec.flush_blocking()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_are_logged_in_time_order_and_never_step_back() {
        let ev = |t: f64, text: &str| LogEvent {
            t,
            text: text.into(),
            level: "INFO",
        };
        // A timeline event scheduled at 0.6 s was logged; then a batch where the recorder's
        // state change at 0.5995 s comes after another timeline event at 0.61 s.
        let mut last = 0.6;
        let batch = [
            ev(0.61, "fault"),
            ev(0.5995, "controller Fault"),
            ev(0.7, "land"),
        ];
        let got: Vec<(&str, f64)> = in_time_order(&batch, &mut last)
            .into_iter()
            .map(|(e, t)| (e.text.as_str(), t))
            .collect();
        assert_eq!(
            got,
            [("controller Fault", 0.6), ("fault", 0.61), ("land", 0.7)]
        );
        assert_eq!(last, 0.7);
    }
}
