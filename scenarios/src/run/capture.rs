//! What the recorder makes of the bus: the candump log, the decoded tables stamped with
//! simulated time, the Rerun time series, the round trip and the bus load (the tables and the
//! series are shared with `hil observe`).

use super::{RunEnd, Traces};
use crate::evaluate::{ideal_y, DUTY_MSGS, SENSOR_CURRENT_MSGS, SENSOR_POSITION_MSGS};
use crate::metrics;
use crate::record::{LogEvent, Recording, SeriesId, Table};
use crate::scenario::Scenario;
use anyhow::{bail, Context};
use can_protocol::bench::decode_named;
use can_protocol::candump::LogWriter;
use can_protocol::messages::{FdSens, HbCtl, TelCtl, TelPlant};
use can_protocol::values::CtlState;
use can_protocol::Message as _;
use can_protocol::{
    wire, Bus, BusEvent, BusItem, CanFrame, Catalog, MessageDef, ProfileCodec, Received,
};
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

/// The record of one run as it comes in.
pub(super) struct Capture {
    /// Decoded frames per message, stamped with simulated time.
    pub(super) tables: BTreeMap<String, Table>,
    /// The event log.
    pub(super) events: Vec<LogEvent>,
    /// The plant's latest simulated time, s.
    pub(super) sim: f64,
    /// The plant's first telemetry is in.
    pub(super) started: bool,
    /// Frames recorded.
    pub(super) frames: u64,
    /// Frames the recorder missed.
    pub(super) missed: u64,
    /// Control frames (sensor and duty sets): simulated time and wire time, s.
    pub(super) control_frames: Vec<(f64, f64)>,
    /// The Rerun recording.
    pub(super) rec: Recording,
    stamps: SimStamps,
    log: LogWriter<BufWriter<std::fs::File>>,
    log_clock: LogClock,
    rates: can_protocol::wire::Bitrates,
    codec: ProfileCodec,
    /// Send time of the last sensor set not yet answered, ns.
    last_sensor_ns: u64,
    /// The recording's round-trip series.
    round_trip: SeriesId,
    /// Where the bus load was last measured: control frames and simulated time.
    load_mark: (usize, f64),
    last_flush: f64,
    /// What times the flushes, and from when.
    timing: FlushTiming,
    clock0: std::time::Instant,
    /// When the Rerun series were last sent, and bus.log and the recording written through to
    /// disk: seconds on the flushes' clock ([`FlushTiming::now`]).
    last_flush_at: f64,
    last_sync_at: f64,
    last_state: Option<f64>,
}

/// How often the Rerun series go out (wall time): a live viewer is refreshed this often, and
/// in lockstep each series' chunk then holds as many samples as the run made in that time (a
/// chunk's encoding costs the recorder far more than its samples do).
pub(super) const SERIES_FLUSH: std::time::Duration = std::time::Duration::from_millis(100);

/// How often a run's bus.log and recording are written through to disk (wall time): what a
/// SIGKILL of the runner can lose at most.
const DISK_SYNC: std::time::Duration = std::time::Duration::from_millis(500);

/// What times the recorder's flushes: how often the Rerun series go out ([`SERIES_FLUSH`])
/// and the files are written through ([`DISK_SYNC`]).
#[derive(Clone, Copy, Debug)]
pub(super) enum FlushTiming {
    /// A run: the wall clock.
    Wall,
    /// A replay of a run ([`super::replay`]): the run's wall time, its simulated time over the
    /// real-time factor it ran at, so that the recording is cut into the same chunks.
    Replayed {
        /// The run's real-time factor.
        rtf: f64,
    },
}

impl FlushTiming {
    /// Seconds on this clock: since `clock0` of wall time, or the run's wall time at
    /// simulated time `sim`.
    fn now(self, clock0: std::time::Instant, sim: f64) -> f64 {
        match self {
            FlushTiming::Wall => clock0.elapsed().as_secs_f64(),
            FlushTiming::Replayed { rtf } => sim / rtf,
        }
    }
}

/// A run's recording of scenario `sc` into `sink`: the stream and the series' styles.
pub(super) fn run_recording(sc: &Scenario, sink: crate::record::Sink) -> anyhow::Result<Recording> {
    let mut rec = Recording::new(&sc.name, sink)?;
    rec.as_points("error/in_window")?;
    Ok(rec)
}

/// How `bus.log` stamps and names its frames.
#[derive(Clone, Debug)]
pub(super) enum LogClock {
    /// Lockstep: each frame at the simulated time the recorder files it under (the plant's
    /// latest telemetry before it, as in the tables), on an interface named after the
    /// scenario.
    Simulated(String),
    /// Real time: the transport's receive stamps, on the bus's interface name.
    Transport(String),
}

impl Capture {
    /// A capture of scenario `sc` into `out` (`bus.log`, stamped as `log_clock` says) and
    /// `rec`, flushed as `timing` says.
    pub(super) fn new(
        sc: &Scenario,
        log_clock: LogClock,
        timing: FlushTiming,
        out: &Path,
        mut rec: Recording,
    ) -> anyhow::Result<Capture> {
        // 64 KiB a write: 14 MB (the paper run's bus.log) written with os.write from Python
        // took 8.3 ms of CPU in writes of 8 KiB (the default) and 3.8 ms in writes of 64 KiB
        // on the 2-core VM's ext4.
        let log = LogWriter::new(BufWriter::with_capacity(
            64 << 10,
            std::fs::File::create(out.join("bus.log")).context("bus.log")?,
        ));
        Ok(Capture {
            tables: BTreeMap::new(),
            events: Vec::new(),
            sim: 0.0,
            started: false,
            frames: 0,
            missed: 0,
            control_frames: Vec::new(),
            round_trip: rec.series("timing/round_trip_us"),
            rec,
            stamps: SimStamps::default(),
            log,
            log_clock,
            rates: sc.profile.bitrates(),
            codec: ProfileCodec::new(Catalog::amb(), sc.profile)?,
            last_sensor_ns: 0,
            load_mark: (0, 0.0),
            last_flush: 0.0,
            timing,
            clock0: std::time::Instant::now(),
            last_flush_at: 0.0,
            last_sync_at: 0.0,
            last_state: None,
        })
    }

    /// One frame into `bus.log`: at its transport time or at `sim`, the simulated time it is
    /// recorded at (see [`LogClock`]).
    fn log_frame(&mut self, ts_ns: u64, sim: f64, f: &CanFrame) -> std::io::Result<()> {
        match &self.log_clock {
            LogClock::Simulated(name) => {
                let ns = (sim * 1e9).round().max(0.0) as u64;
                self.log.write_frame(ns, name, f)
            }
            LogClock::Transport(iface) => self.log.write_frame(ts_ns, iface, f),
        }
    }

    /// A frame this runner sent (a host command, a heartbeat) into `bus.log`, written when it
    /// is sent: in lockstep at the simulated time it was decided at (the telemetry it answers,
    /// the line right after that telemetry's), so two runs log it alike; in real time at its
    /// send time. Not decoded into the tables, which hold what the other nodes sent.
    pub(super) fn own_frame(&mut self, f: &CanFrame) -> anyhow::Result<()> {
        self.frames += 1;
        let ts = can_protocol::bus::now_ns();
        if let Err(e) = self.log_frame(ts, self.sim, f) {
            bail!("writing bus.log: {e}");
        }
        Ok(())
    }

    /// An event in the log at the current simulated time.
    pub(super) fn log_event(&mut self, text: String, level: &'static str) {
        self.events.push(LogEvent {
            t: self.sim,
            text,
            level,
        });
    }

    /// A bus event: a gap in the record, or anything else the bus reports.
    pub(super) fn bus_event(&mut self, e: BusEvent) {
        match e {
            BusEvent::Missed { frames: n, .. } => {
                self.missed += n;
                self.log_event(format!("recorder missed {n} frames"), "ERROR");
            }
            e => self.log_event(format!("bus event {e:?}"), "WARN"),
        }
    }

    /// One received frame: into `bus.log`, decoded, stamped with the simulated time of the
    /// latest telemetry sent before it, into its table; a control frame counts for the bus
    /// load and the round trip. Returns the decoded message, if the catalog knows it.
    pub(super) fn frame(
        &mut self,
        r: &Received,
    ) -> anyhow::Result<Option<(&'static MessageDef, Vec<f64>)>> {
        self.frames += 1;
        let f = r.frame;
        let decoded = decode_named(Catalog::amb(), &f);
        if let Some(Ok((m, v))) = &decoded {
            if m.name == TelPlant::NAME {
                self.started = true;
                self.sim = v[TelPlant::SIM_TIME.index];
                self.stamps.telemetry(r.timestamp_ns, self.sim);
            }
        }
        let stamp = self.stamps.at(r.timestamp_ns);
        if let Err(e) = self.log_frame(r.timestamp_ns, stamp, &f) {
            bail!("writing bus.log: {e}");
        }
        if self.codec.message_of(&f).is_some() {
            self.control_frames
                .push((stamp, wire::frame_bits(&f).duration(self.rates)));
            if self.codec.is_sensor_frame(&f) {
                self.last_sensor_ns = r.timestamp_ns;
            } else if self.last_sensor_ns > 0 && r.timestamp_ns >= self.last_sensor_ns {
                self.rec.push_to(
                    self.round_trip,
                    self.sim,
                    (r.timestamp_ns - self.last_sensor_ns) as f64 * 1e-3,
                );
                self.last_sensor_ns = 0;
            }
        }
        let Some(Ok((m, v))) = decoded else {
            return Ok(None);
        };
        record_row(&mut self.tables, m, &v, stamp);
        Ok(Some((m, v)))
    }

    /// A controller heartbeat: a change of its state goes into the event log.
    pub(super) fn controller_state(&mut self, m: &MessageDef, v: &[f64]) {
        let st = v[HbCtl::STATE.index];
        let cause = v[HbCtl::CAUSE.index];
        if self.last_state == Some(st) {
            return;
        }
        let label = |sig: &str, x: f64| {
            m.signal(sig)
                .ok()
                .and_then(|s| s.label(x as i64))
                .unwrap_or("?")
                .to_string()
        };
        let level = if CtlState::from_value(st) == Some(CtlState::Fault) {
            "ERROR"
        } else {
            "INFO"
        };
        let text = format!(
            "controller → {} ({})",
            label(HbCtl::STATE.name, st),
            label(HbCtl::CAUSE.name, cause)
        );
        self.log_event(text, level);
        self.last_state = Some(st);
    }

    /// After plant telemetry: the bus load every 50 ms of simulated time and the Rerun series
    /// every [`SERIES_FLUSH`] of wall time.
    pub(super) fn periodic(&mut self, sc: &Scenario) -> anyhow::Result<()> {
        let sim = self.sim;
        if sim - self.load_mark.1 >= 0.05 {
            let wire: f64 = self.control_frames[self.load_mark.0..]
                .iter()
                .map(|(_, d)| d)
                .sum();
            let load = wire / (sim - self.load_mark.1);
            self.rec.push("bus/load_pct", sim, load * 100.0);
            self.load_mark = (self.control_frames.len(), sim);
        }
        let now = self.timing.now(self.clock0, sim);
        let sync_due = now - self.last_sync_at >= DISK_SYNC.as_secs_f64();
        let series_due = now - self.last_flush_at >= SERIES_FLUSH.as_secs_f64();
        if sim > self.last_flush && (sync_due || series_due) {
            feed_recording(&mut self.rec, &self.tables, sc, self.last_flush, sim)?;
            self.rec.flush(&self.events)?;
            self.last_flush = sim;
            self.last_flush_at = self.timing.now(self.clock0, sim);
        }
        // What a SIGKILL of the runner leaves: bus.log and run.rrd on disk up to at most
        // DISK_SYNC ago (whole lines but a last one cut by a kill during a write, whole
        // messages: README, "What survives a kill"); the series were sent just above, so the
        // recording is as far as bus.log.
        if sync_due {
            self.log.flush().context("bus.log")?;
            self.rec.sync()?;
            self.last_sync_at = self.timing.now(self.clock0, sim);
        }
        Ok(())
    }

    /// The end of the run: what is still queued into `bus.log`, the bus's own count of missed
    /// frames, the rest of the series, and the line that says how the run ended.
    pub(super) fn close(
        &mut self,
        host: &mut Bus,
        sc: &Scenario,
        end: &RunEnd,
    ) -> anyhow::Result<()> {
        // Frames held for their causes come within the clocks' margin and the bus's next look
        // at its sockets (1 ms each): wait for them too.
        let until = std::time::Instant::now() + 10 * can_protocol::bus::CAUSAL_MARGIN;
        loop {
            match host.try_recv() {
                Ok(Some(BusItem::Frame(r))) => {
                    self.frames += 1;
                    let stamp = self.stamps.at(r.timestamp_ns);
                    let _ = self.log_frame(r.timestamp_ns, stamp, &r.frame);
                }
                Ok(Some(BusItem::Event(e))) => self.bus_event(e),
                Ok(None) if host.held() && std::time::Instant::now() < until => {
                    std::thread::sleep(std::time::Duration::from_micros(200));
                }
                _ => break,
            }
        }
        self.missed += host.stats().rx_missed;
        self.close_record(sc, end)
    }

    /// The end of the record (of a run or a replay): `bus.log` written out, the rest of the
    /// series, and the line that says how the run ended.
    pub(super) fn close_record(&mut self, sc: &Scenario, end: &RunEnd) -> anyhow::Result<()> {
        self.log.flush().context("bus.log")?;
        feed_recording(
            &mut self.rec,
            &self.tables,
            sc,
            self.last_flush,
            f64::INFINITY,
        )?;
        self.log_event(format!("run ended: {end}"), "INFO");
        Ok(())
    }
}

/// Telemetry frames [`SimStamps`] keeps: a second of simulated time at 4 kHz, far more than a
/// frame can be late (the recorder reads the senders one after the other, and the plant never
/// runs more than twice [`super::PACE`] ahead of what the recorder has seen: an
/// acknowledgement goes out when the plant is within PACE of the last one, and reaches PACE
/// beyond the plant's time then).
const STAMP_HISTORY: usize = 4096;

/// The simulated time of recorded frames: that of the latest plant telemetry *sent* before
/// them. A frame that reaches the recorder after later telemetry frames (its sender's ring was
/// read after the plant's) still gets its own period, so the record is repeatable.
#[derive(Default)]
pub(super) struct SimStamps {
    recent: std::collections::VecDeque<(u64, f64)>,
}

impl SimStamps {
    /// A telemetry frame sent at `ts_ns` for simulated time `sim`.
    pub(super) fn telemetry(&mut self, ts_ns: u64, sim: f64) {
        self.recent.push_back((ts_ns, sim));
        if self.recent.len() > STAMP_HISTORY {
            self.recent.pop_front();
        }
    }

    /// Simulated time of a frame sent at `ts_ns` (the oldest kept if it predates them all).
    pub(super) fn at(&self, ts_ns: u64) -> f64 {
        self.recent
            .iter()
            .rev()
            .find(|(t, _)| *t <= ts_ns)
            .or(self.recent.front())
            .map_or(0.0, |(_, s)| *s)
    }
}

/// Append one decoded frame to its message's table at simulated time `sim`.
pub(super) fn record_row(
    tables: &mut BTreeMap<String, Table>,
    m: &can_protocol::MessageDef,
    v: &[f64],
    sim: f64,
) {
    let push = |tab: &mut Table| {
        tab.t.push(sim);
        for (c, x) in tab.cols.iter_mut().zip(v) {
            c.push(*x);
        }
    };
    // Looked up by reference: the name is copied once, when its table is made.
    match tables.get_mut(&m.name) {
        Some(tab) => push(tab),
        None => {
            let mut tab = Table {
                names: m.signals.iter().map(|s| s.name.clone()).collect(),
                cols: vec![Vec::new(); m.signals.len()],
                ..Table::default()
            };
            push(&mut tab);
            tables.insert(m.name.clone(), tab);
        }
    }
}

/// The rows of a table whose (sorted) times `t` lie in [from, to).
fn rows_in(t: &[f64], from: f64, to: f64) -> std::ops::Range<usize> {
    t.partition_point(|&x| x < from)..t.partition_point(|&x| x < to)
}

/// Time series for Rerun from the decoded tables, samples with t in [from, to).
pub(super) fn feed_recording(
    rec: &mut Recording,
    tables: &BTreeMap<String, Table>,
    sc: &Scenario,
    from: f64,
    to: f64,
) -> anyhow::Result<()> {
    let geom = sc.trajectory.geometry;
    let rows = |t: &[f64]| rows_in(t, from, to);
    // Whether the controller is tracking at time t, for increasing t ≥ `from`: the last
    // controller state at or before t, found by a cursor that only moves forward (from the
    // first state at or after `from`: those before are all at or before t).
    let states = tables.get(TelCtl::NAME).and_then(|c| {
        let s = c.col(TelCtl::CTL_STATE.name)?;
        Some((c.t.as_slice(), s))
    });
    let first_state = states.map_or(0, |(ts, _)| ts.partition_point(|&x| x < from));
    let tracking_at = |cursor: &mut usize, t: f64| {
        let Some((ts, s)) = states else { return false };
        while *cursor < ts.len() && ts[*cursor] <= t {
            *cursor += 1;
        }
        *cursor > 0 && CtlState::from_value(s[*cursor - 1]) == Some(CtlState::Tracking)
    };
    if let Some(p) = tables.get(TelPlant::NAME) {
        let col = |n: &str| p.col(n).unwrap_or(&[]);
        let (ty, y, z, phi, w) = (
            col(TelPlant::TOOL_Y.name),
            col(TelPlant::TRUE_Y.name),
            col(TelPlant::TRUE_Z.name),
            col(TelPlant::SPIN_ANGLE.name),
            col(TelPlant::SPIN_SPEED.name),
        );
        let (cut, front, rear) = (
            col(TelPlant::CUT_FORCE_Y.name),
            col(TelPlant::BEARING_FORCE_YF.name),
            col(TelPlant::BEARING_FORCE_YR.name),
        );
        let [s_true, s_true_z, s_ideal, s_osc_ideal, s_osc_true, s_err, s_win, s_rpm] = [
            "tracking/true",
            "tracking/true_z",
            "tracking/ideal",
            // The same while tracking only: that panel's range frames the oscillation.
            "oscillation/ideal",
            "oscillation/true",
            "error/tool_centre",
            "error/in_window",
            "spin/rpm",
        ]
        .map(|path| rec.series(path));
        let s_forces = rec.series_named("forces/y", &["cut", "bearing front", "bearing rear"])?;
        let mut cursor = first_state;
        for k in rows(&p.t) {
            let t = p.t[k];
            rec.push_to(s_true, t, y[k] * 1e6);
            rec.push_to(s_true_z, t, z[k] * 1e6);
            if tracking_at(&mut cursor, t) {
                let ideal = ideal_y(sc, phi[k]);
                rec.push_to(s_ideal, t, ideal * 1e6);
                rec.push_to(s_osc_ideal, t, ideal * 1e6);
                rec.push_to(s_osc_true, t, y[k] * 1e6);
                let e = (ty[k] - ideal) * 1e6;
                rec.push_to(s_err, t, e);
                if metrics::in_window(phi[k], sc.trajectory.angle_offset, geom.phi_l, geom.edges) {
                    rec.push_to(s_win, t, e);
                }
            }
            rec.push_row(s_forces, t, &[cut[k], front[k], rear[k]]);
            rec.push_to(s_rpm, t, plant_emulator::process::to_rpm(w[k]));
        }
    }
    if let Some(c) = tables.get(TelCtl::NAME) {
        let col = |n: &str| c.col(n).unwrap_or(&[]);
        let (r, est, compute) = (
            col(TelCtl::REF_Y.name),
            col(TelCtl::EST_Y.name),
            col(TelCtl::COMPUTE_TIME.name),
        );
        let refs = [
            TelCtl::CUR_REF1,
            TelCtl::CUR_REF2,
            TelCtl::CUR_REF3,
            TelCtl::CUR_REF4,
            TelCtl::CUR_REF5,
            TelCtl::CUR_REF6,
            TelCtl::CUR_REF7,
            TelCtl::CUR_REF8,
        ]
        .map(|s| col(s.name));
        let [s_ref, s_osc_ref, s_est, s_compute] = [
            "tracking/reference",
            "oscillation/reference",
            "tracking/estimate",
            "timing/compute_us",
        ]
        .map(|path| rec.series(path));
        let s_refs = rec.series_named("currents/reference", &COIL_NAMES.map(|[_, r, _]| r))?;
        let mut cursor = first_state;
        let mut row = [0.0; 8];
        for k in rows(&c.t) {
            let t = c.t[k];
            rec.push_to(s_ref, t, r[k] * 1e6);
            if tracking_at(&mut cursor, t) {
                rec.push_to(s_osc_ref, t, r[k] * 1e6);
            }
            rec.push_to(s_est, t, est[k] * 1e6);
            rec.push_to(s_compute, t, compute[k] * 1e6);
            for (x, col) in row.iter_mut().zip(&refs) {
                *x = col[k];
            }
            rec.push_row(s_refs, t, &row);
        }
    }
    feed_control_frames(rec, tables, from, to)
}

/// The names of each coil's lines, coil 1 to 8: duty, current reference, measured current.
const COIL_NAMES: [[&str; 3]; 8] = {
    macro_rules! coil {
        ($j:literal) => {
            [
                concat!("coil", $j),
                concat!("coil", $j, " reference"),
                concat!("coil", $j, " measured"),
            ]
        };
    }
    [
        coil!(1),
        coil!(2),
        coil!(3),
        coil!(4),
        coil!(5),
        coil!(6),
        coil!(7),
        coil!(8),
    ]
};

/// The control frames' series of [from, to] into the recording: the vertical probes as the
/// controller receives them, the duties and the measured coil currents (named by the profile
/// codec's convention, the same in both profiles' messages: `Duty1`..`Duty8`,
/// `CoilCur1`..`CoilCur8`). Duties and currents go in one series per message, a line per
/// coil it carries (the FD profile's one frame has all eight, the classic profile's two
/// frames four each).
fn feed_control_frames(
    rec: &mut Recording,
    tables: &BTreeMap<String, Table>,
    from: f64,
    to: f64,
) -> anyhow::Result<()> {
    let rows = |t: &[f64]| rows_in(t, from, to);
    // Measured: the vertical probes as the controller receives them.
    for msg in SENSOR_POSITION_MSGS[..2].iter().copied() {
        let Some(s) = tables.get(msg) else { continue };
        for (sig, path) in [
            (FdSens::POS_FRONT_Y.name, "tracking/probe_front_y"),
            (FdSens::POS_REAR_Y.name, "tracking/probe_rear_y"),
        ] {
            let Some(c) = s.col(sig) else { continue };
            let id = rec.series(path);
            for k in rows(&s.t) {
                rec.push_to(id, s.t[k], c[k] * 1e6);
            }
        }
    }
    // (messages, signal prefix, entity path, line name of COIL_NAMES)
    let groups: [(&[&str], &str, &str, usize); 2] = [
        (&DUTY_MSGS, "Duty", "duties", 0),
        (&SENSOR_CURRENT_MSGS, "CoilCur", "currents/measured", 2),
    ];
    for (msgs, prefix, path, name) in groups {
        for msg in msgs {
            let Some(s) = tables.get(*msg) else { continue };
            let coils: Vec<(usize, &[f64])> = (0..8)
                .filter_map(|j| Some((j, s.col(&format!("{prefix}{}", j + 1))?)))
                .collect();
            if coils.is_empty() {
                continue;
            }
            let names: Vec<&str> = coils.iter().map(|(j, _)| COIL_NAMES[*j][name]).collect();
            let id = rec.series_named(&format!("{path}/{}", msg.to_lowercase()), &names)?;
            let mut row = [0.0; 8];
            for k in rows(&s.t) {
                for (x, (_, c)) in row.iter_mut().zip(&coils) {
                    *x = c[k];
                }
                rec.push_row(id, s.t[k], &row[..coils.len()]);
            }
        }
    }
    Ok(())
}

/// Lines of a 2-D view: strips of (x, y) points.
pub(super) type Strips = Vec<Vec<(f32, f32)>>;

/// The path of the edge tips near the bottom (|β − π| ≤ φ_l) in board coordinates while the
/// board feeds: (u in 0.1 mm, height above −R in µm), one strip per pass; and how far the
/// tips have reached into the board by each time, (t s, u m), rising (the surface behind
/// that point is the one the tool leaves).
pub(super) fn edge_path(
    tables: &BTreeMap<String, Table>,
    sc: &Scenario,
    spindle: &spindle::Spindle,
) -> Option<(Strips, Vec<(f64, f64)>)> {
    let (start, feed) = sc.cut?;
    let p = tables.get(TelPlant::NAME)?;
    let board = plant_emulator::workpiece::Board::new(spindle, feed / 60.0, start);
    let edges = plant_emulator::workpiece::Edges::new(&spindle.tool);
    let geom = sc.trajectory.geometry;
    let (ty, tz, phi) = (
        p.col(TelPlant::TOOL_Y.name)?,
        p.col(TelPlant::TOOL_Z.name)?,
        p.col(TelPlant::SPIN_ANGLE.name)?,
    );
    let mut strips: Vec<Vec<(f32, f32)>> = Vec::new();
    let mut reach: Vec<(f64, f64)> = Vec::new();
    let mut open = false;
    for k in 0..p.t.len() {
        let t = p.t[k];
        if t < start {
            continue;
        }
        let mut near = false;
        for e in 0..edges.count() {
            let beta = edges.beta(e, phi[k]).rem_euclid(std::f64::consts::TAU);
            if (beta - std::f64::consts::PI).abs() <= geom.phi_l {
                let (y, z) = edges.tip(e, phi[k], ty[k], tz[k]);
                let u = board.u_of(z, t);
                if u >= 0.0 {
                    if reach.last().is_none_or(|r| u > r.1) {
                        reach.push((t, u));
                    }
                    if !open {
                        strips.push(Vec::new());
                        open = true;
                    }
                    if let Some(s) = strips.last_mut() {
                        s.push(((u * 1e4) as f32, ((y + spindle.tool.radius) * 1e6) as f32));
                    }
                    near = true;
                }
            }
        }
        if !near {
            open = false;
        }
    }
    (!strips.is_empty()).then_some((strips, reach))
}

/// The time series a report draws.
pub(super) fn traces(
    tables: &BTreeMap<String, Table>,
    sc: &Scenario,
    surface: Option<(Vec<f64>, Vec<f64>)>,
    edge_path: Option<Vec<Vec<(f32, f32)>>>,
) -> Traces {
    let mut tr = Traces {
        surface,
        edge_path,
        ..Traces::default()
    };
    if let Some(p) = tables.get(TelPlant::NAME) {
        let col = |n: &str| p.col(n).map(<[f64]>::to_vec).unwrap_or_default();
        tr.t = p.t.clone();
        tr.true_y = col(TelPlant::TRUE_Y.name);
        tr.tool_y = col(TelPlant::TOOL_Y.name);
        tr.spin_angle = col(TelPlant::SPIN_ANGLE.name);
        tr.spin_speed = col(TelPlant::SPIN_SPEED.name);
        tr.ideal_y = tr.spin_angle.iter().map(|&phi| ideal_y(sc, phi)).collect();
    }
    if let Some(c) = tables.get(TelCtl::NAME) {
        tr.t_ctl = c.t.clone();
        tr.ref_y = c
            .col(TelCtl::REF_Y.name)
            .map(<[f64]>::to_vec)
            .unwrap_or_default();
    }
    tr
}
