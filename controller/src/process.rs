//! The controller process: event-driven on sensor sets (no clock of its own beyond the
//! sensor watchdog). One duty set per complete, new, valid sensor set; telemetry and state
//! frames; host commands. Sensor and duty frames go through the configured mapping, so the
//! same process drives the emulator (`amb.dbc`) or real drives (their DBC).

use crate::config::ControllerConfig;
use crate::cycle::{Command, Controller, Input, State};
use crate::trajectory::LagCompensation;
use anyhow::Context;
use can_protocol::bench::{decode_named, Rejection};
use can_protocol::e2e::{E2eReceivers, E2eStatus};
use can_protocol::mapping::{MappedCodec, Received};
use can_protocol::messages::{
    HbCtl, HbPlant, HostComp, HostCut, HostMode, HostSpeed, HostTraj, TelCtl,
};
use can_protocol::values::{HostCommand, PlantState};
use can_protocol::{
    AnyMessage, Bus, BusEvent, BusItem, BusOptions, CanFrame, Catalog, DutySet, Message,
};
use std::time::Instant;

/// What a controller run did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ControllerReport {
    /// Complete sensor sets answered.
    pub cycles: u64,
    /// Control periods that ended without a complete, valid sensor set (each predicted
    /// through once; counted by the sets' E2E counters, not by bad frames).
    pub bad_sets: u64,
    /// Frames rejected: malformed.
    pub malformed: u64,
    /// Frames rejected: bad CRC.
    pub bad_crc: u64,
    /// Frames rejected: repeated counter.
    pub repeated: u64,
    /// Sensor frames lost (E2E counter gaps).
    pub lost: u64,
    /// Host commands that could not be used.
    pub bad_commands: u64,
    /// Sensor watchdog expiries.
    pub sensor_timeouts: u64,
    /// Compute time per cycle (frame in → duties out), p50, s.
    pub compute_p50_s: f64,
    /// p99, s.
    pub compute_p99_s: f64,
    /// Maximum, s.
    pub compute_max_s: f64,
    /// Latency per cycle from the sensor set's last frame in (its kernel receive timestamp on
    /// SocketCAN, its send time on `local:`) to the duty set out, p50, s.
    pub latency_p50_s: f64,
    /// p99, s.
    pub latency_p99_s: f64,
    /// Maximum, s.
    pub latency_max_s: f64,
    /// Cycles whose latency exceeded the control period (the drive waits for the duty set
    /// within its period).
    pub latency_over_period: u64,
    /// State transitions (state, cause) in order.
    pub transitions: Vec<(String, String)>,
    /// Final state.
    pub state: String,
    /// Why the run ended.
    pub end: String,
    /// Probe-target runout identified by the learning compensation, per probe and order.
    pub runout: Vec<RunoutTerm>,
    /// Revolutions the learning compensation learned in its last tracking phase.
    pub learned_revolutions: u32,
    /// The largest probe amplitude of a runout identification that was rejected as not
    /// credible, µm (None: accepted or none made).
    pub runout_rejected_um: Option<f64>,
    /// Revolutions the harmonic prefilter identified in its last tracking phase.
    pub prefilter_revolutions: u32,
    /// The loop response the prefilter identified last, per harmonic of the trajectory.
    pub prefilter: Vec<PrefilterTerm>,
    /// The frequency limit of the prefilter's last revolution, Hz (lower while the bridges
    /// saturate).
    pub prefilter_limit_hz: f64,
    /// The share of the prefilter's last revolution's duty samples at their limit, %.
    pub prefilter_saturated_pct: f64,
}

/// One harmonic of the loop's reference-to-tool response as the prefilter identified it.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct PrefilterTerm {
    /// Order of the rotation.
    pub order: u32,
    /// Frequency, Hz.
    pub frequency_hz: f64,
    /// |T̂|.
    pub gain: f64,
    /// arg T̂ as a time, µs (positive: the tool lags the reference).
    pub lag_us: f64,
    /// Whether the prefilter corrects this harmonic.
    pub corrected: bool,
}

/// One identified runout harmonic of a probe, in the spindle file's convention
/// r = A cos(kφ + phase).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct RunoutTerm {
    /// Probe name (front_y, front_z, rear_y, rear_z).
    pub probe: String,
    /// Order k.
    pub harmonic: u32,
    /// Amplitude, µm.
    pub amplitude_um: f64,
    /// Phase, degrees.
    pub phase_deg: f64,
}

/// The identified runout in probe terms (empty when none was identified).
pub fn runout_terms(ctl: &Controller) -> Vec<RunoutTerm> {
    let Some(l) = &ctl.learner else {
        return Vec::new();
    };
    let r = &l.runout;
    let n = r.axes[0].orders();
    let mut out = Vec::new();
    for k in 0..n {
        let a = ctl
            .estimator()
            .probes_of(&std::array::from_fn(|i| r.axes[i].a[k]));
        let b = ctl
            .estimator()
            .probes_of(&std::array::from_fn(|i| r.axes[i].b[k]));
        for p in 0..4 {
            // a cos kφ + b sin kφ = A cos(kφ + p) with A cos p = a, −A sin p = b.
            out.push(RunoutTerm {
                probe: spindle::file::PROBE_NAMES[p].to_string(),
                harmonic: k as u32 + 1,
                amplitude_um: a[p].hypot(b[p]) * 1e6,
                phase_deg: (-b[p]).atan2(a[p]).to_degrees(),
            });
        }
    }
    out
}

/// The controller node: its bus, codec and control law, and what it reports.
struct Node {
    bus: Bus,
    codec: MappedCodec,
    ctl: Controller,
    report: ControllerReport,
    /// E2E counters: duty sets (without a sensor counter to echo), HB_CTL, TEL_CTL.
    counters: [u8; 3],
    host_rx: E2eReceivers,
    /// Compute time of the answered cycles, s (constant memory however long the run).
    compute: can_protocol::rt::Histogram,
    /// Sensor set in → duty set out of the answered cycles, s.
    latency: can_protocol::rt::Histogram,
    started: Instant,
    period: f64,
    /// What TEL_CTL reports as compute time in place of the measured one, s.
    telemetry_compute_time: Option<f64>,
    /// Since when a host command's transition waits for the next cycle to be announced.
    unannounced: Option<Instant>,
    dc_nominal: f64,
    sensor_timeout: std::time::Duration,
    /// The frames besides the sensor set that the controller acts on.
    wanted: Vec<can_protocol::CanId>,
    /// The plant announced its end (HB_PLANT Stopping): no sensor set is expected any more.
    plant_stopped: bool,
}

/// How long a host command's transition waits for the next cycle's batch before it is
/// announced on its own (wall time: a cycle comes within a period while sensor sets come).
const ANNOUNCE_WAIT: std::time::Duration = std::time::Duration::from_millis(100);

/// Run the controller until a host shutdown (after landing) or a stop signal.
pub async fn run(
    cfg: ControllerConfig,
    report_path: Option<std::path::PathBuf>,
) -> anyhow::Result<ControllerReport> {
    let mut node = Node::new(cfg).await?;
    let first = node.heartbeat();
    node.bus.send(&first).await?;
    // The bus is waited on in slices, so that a stop signal is seen within one slice however
    // long the sensor timeout is (lockstep runs set the longest).
    const STOP_POLL: std::time::Duration = std::time::Duration::from_millis(50);
    let mut last_item = std::time::Instant::now();
    let end: String = loop {
        if can_protocol::shell::stop_requested() {
            break "stop signal".into();
        }
        if node.ctl.finished() {
            break "host shutdown".into();
        }
        // A host command's transition goes with the next cycle; without one within
        // ANNOUNCE_WAIT (sensor sets broken, the plant gone) it is announced on its own.
        if node
            .unannounced
            .is_some_and(|t| t.elapsed() >= ANNOUNCE_WAIT)
        {
            node.announce().await?;
        }
        let left = node.sensor_timeout.saturating_sub(last_item.elapsed());
        let slice = match node.unannounced {
            Some(t) => STOP_POLL.min(ANNOUNCE_WAIT.saturating_sub(t.elapsed())),
            None => STOP_POLL,
        };
        let item = match tokio::time::timeout(left.min(slice), node.bus.recv()).await {
            Err(_) if last_item.elapsed() >= node.sensor_timeout => {
                node.sensor_watchdog().await?;
                last_item = std::time::Instant::now();
                continue;
            }
            Err(_) => continue,
            Ok(r) => r?,
        };
        last_item = std::time::Instant::now();
        match item {
            BusItem::Frame(r) => node.frame(r.frame, r.timestamp_ns).await?,
            BusItem::Event(BusEvent::Missed { sender, frames }) => {
                tracing::warn!(sender, frames, "missed frames");
            }
            BusItem::Event(e) => tracing::warn!(?e, "bus event"),
        }
    };
    node.finish(end, report_path).await
}

impl Node {
    /// Join the bus with the configured mapping and build the control law.
    async fn new(cfg: ControllerConfig) -> anyhow::Result<Node> {
        let amb = Catalog::amb();
        let catalog = match &cfg.dbc {
            Some(p) => Catalog::from_file(p)?,
            None => amb.clone(),
        };
        let mapping = cfg
            .mapping
            .clone()
            .unwrap_or_else(|| MappedCodec::builtin(cfg.profile));
        let codec = MappedCodec::new(&catalog, &mapping).map_err(|e| anyhow::anyhow!("{e}"))?;
        let opts = BusOptions {
            spin: cfg.bus_spin,
            ..BusOptions::default()
        };
        let bus = Bus::open(&cfg.bus, opts)
            .await
            .with_context(|| format!("joining {}", cfg.bus))?;
        let mut ctl = Controller::new(&cfg.spindle, cfg.tuning, cfg.limits, cfg.trajectory.clone());
        if let Some(f) = cfg.prefilter {
            ctl.enable_prefilter(f);
        }
        if let Some(l) = cfg.learning {
            ctl.enable_learning(l);
        }
        ctl.cut_feedforward = cfg.cut_feedforward;
        let wanted = vec![
            HbPlant::def().id,
            HostMode::def().id,
            HostTraj::def().id,
            HostComp::def().id,
            HostCut::def().id,
            HostSpeed::def().id,
        ];
        Ok(Node {
            bus,
            codec,
            ctl,
            report: ControllerReport::default(),
            counters: [0; 3],
            host_rx: E2eReceivers::default(),
            compute: can_protocol::rt::Histogram::new(cfg.tuning.period),
            latency: can_protocol::rt::Histogram::new(cfg.tuning.period),
            started: Instant::now(),
            period: cfg.tuning.period,
            telemetry_compute_time: cfg.telemetry_compute_time,
            unannounced: None,
            dc_nominal: cfg.spindle.drive.dc_link,
            sensor_timeout: cfg.sensor_timeout,
            wanted,
            plant_stopped: false,
        })
    }

    /// HB_CTL: state, cause and the controller's uptime in cycles.
    fn heartbeat(&mut self) -> CanFrame {
        let c = &mut self.counters[1];
        let f = HbCtl {
            state: self.ctl.state(),
            cause: self.ctl.cause(),
            uptime: self.ctl.cycles as f64 * self.period,
        }
        .encode(*c);
        *c = c.wrapping_add(1);
        f
    }

    /// Send a heartbeat if the state changed since the last one (the transitions are logged
    /// and reported).
    async fn announce(&mut self) -> anyhow::Result<()> {
        if let Some(f) = self.take_transitions() {
            self.bus.send(&f).await?;
        }
        Ok(())
    }

    /// The transitions since the last heartbeat, logged and reported, and the heartbeat that
    /// announces them (none without a transition).
    fn take_transitions(&mut self) -> Option<CanFrame> {
        self.unannounced = None;
        if self.ctl.transitions.is_empty() {
            return None;
        }
        let list: Vec<_> = self.ctl.transitions.drain(..).collect();
        for (s, c) in list {
            tracing::info!(state = ?s, cause = ?c, "transition");
            self.report.transitions.push((s.to_string(), c.to_string()));
        }
        Some(self.heartbeat())
    }

    /// No sensor set within the timeout. After the plant announced its end the silence is
    /// expected: nothing is counted and the state stays (how long the controller then lives
    /// until it is stopped depends on the machine, so counting it made the report of two
    /// identical runs differ).
    async fn sensor_watchdog(&mut self) -> anyhow::Result<()> {
        if self.plant_stopped {
            return self.announce().await;
        }
        if !matches!(self.ctl.state(), State::Idle | State::Fault) {
            tracing::warn!(
                "no sensor set for {:?}: sensor watchdog",
                self.sensor_timeout
            );
            self.report.sensor_timeouts += 1;
        }
        self.ctl.sensor_timeout();
        self.announce().await
    }

    /// Keep the estimator running over a set that could not be used (no duties are sent: the
    /// protocol answers only complete, valid sets).
    fn propagate(&mut self) {
        let _ = self.ctl.step(&Input {
            sensors: *self.codec.sensors(),
            fresh: false,
            dc_link: self.codec.dc_link().unwrap_or(self.dc_nominal),
        });
    }

    /// One received frame: a sensor frame through the codec (a complete set runs a cycle),
    /// anything else to [`Node::other_frame`].
    async fn frame(&mut self, frame: CanFrame, rx_ns: u64) -> anyhow::Result<()> {
        let t_in = Instant::now();
        let now = self.started.elapsed().as_secs_f64();
        let r = self.codec.receive(&frame, now);
        match r {
            Received::Ignored => self.other_frame(&frame, now).await?,
            Received::Stored => {}
            Received::Malformed => self.report.malformed += 1,
            Received::BadCrc => self.report.bad_crc += 1,
            Received::Repeated => self.report.repeated += 1,
            Received::Incomplete | Received::Complete => {}
        }
        // Once per period that ended without a usable set (not per bad frame: a burst of
        // corrupted copies beside every genuine set is no lost period), predict through it.
        for _ in 0..self.codec.take_missed_periods() {
            self.report.bad_sets += 1;
            self.propagate();
        }
        if r == Received::Complete {
            self.cycle(t_in, rx_ns).await?;
        }
        Ok(())
    }

    /// A complete sensor set: one control cycle, its duty set, its telemetry, and every 0.1 s
    /// a heartbeat.
    async fn cycle(&mut self, t_in: Instant, rx_ns: u64) -> anyhow::Result<()> {
        let out = self.ctl.step(&Input {
            sensors: *self.codec.sensors(),
            fresh: true,
            dc_link: self.codec.dc_link().unwrap_or(self.dc_nominal),
        });
        self.report.cycles += 1;
        let mut frames = Vec::with_capacity(5);
        // A state change of this cycle is announced before the duty set (the transitions are
        // logged and reported).
        if let Some(hb) = self.take_transitions() {
            frames.push(hb);
        }
        // The duty set echoes the sensor set's counter where it has one.
        let counter = self.codec.last_counter().unwrap_or(self.counters[0]);
        self.codec
            .encode_duties(&DutySet { duties: out.duties }, counter, &mut frames);
        self.counters[0] = self.counters[0].wrapping_add(1);
        // The cycle's frames go out as one batch: the duty set, then its telemetry and every
        // 0.1 s a heartbeat. The plant starts its next period on the duty set, so a frame sent
        // after it would race that period's telemetry, and the recorder would file it one
        // period late in some runs (fault_sensor_stuck's detection time: 9.75 or 10 ms). The
        // compute time is the cycle's up to the batch; the latency ends when it is out.
        let dt = t_in.elapsed().as_secs_f64();
        let reported = self.telemetry_compute_time.unwrap_or(dt);
        frames.push(telemetry(&out, self.ctl.state(), reported).encode(self.counters[2]));
        self.counters[2] = self.counters[2].wrapping_add(1);
        if self
            .report
            .cycles
            .is_multiple_of(((0.1 / self.period).round() as u64).max(1))
        {
            frames.push(self.heartbeat());
        }
        self.bus.send_all(&frames).await?;
        self.compute.add(dt);
        self.latency
            .add(can_protocol::bus::now_ns().saturating_sub(rx_ns) as f64 * 1e-9);
        Ok(())
    }

    /// Not a sensor frame: heartbeats and host commands (always in amb.dbc). Anything else
    /// (the plant's telemetry, other nodes' frames) is not decoded at all.
    async fn other_frame(&mut self, frame: &CanFrame, now: f64) -> anyhow::Result<()> {
        if !self.wanted.contains(&frame.id()) {
            return Ok(());
        }
        let cat = Catalog::amb();
        let (Some(index), Some(res)) = (cat.index_of_id(frame.id()), decode_named(cat, frame))
        else {
            return Ok(());
        };
        let (m, v) = match res {
            Ok(x) => x,
            Err(Rejection::BadCrc) => {
                self.report.bad_crc += 1;
                return Ok(());
            }
            Err(_) => {
                self.report.malformed += 1;
                return Ok(());
            }
        };
        // A host command: E2E first (a repeated frame is one whatever it carries), then the
        // value tables; a heartbeat with a code this controller does not know is ignored.
        let host = frame.id() != HbPlant::def().id;
        if host && self.host_rx.classify(m, frame, now) == E2eStatus::Repeated {
            self.report.repeated += 1;
            return Ok(());
        }
        let msg = match AnyMessage::from_values(index, &v) {
            Ok(msg) => msg,
            Err(e) => {
                if host {
                    self.report.bad_commands += 1;
                    tracing::warn!(message = %m.name, "unusable host command: {e}");
                }
                return Ok(());
            }
        };
        match msg {
            AnyMessage::HbPlant(HbPlant {
                state: PlantState::Stopping,
                ..
            }) => {
                self.plant_stopped = true;
            }
            // Answer a waiting plant so it knows the controller is here.
            AnyMessage::HbPlant(HbPlant {
                state: PlantState::WaitingForController,
                ..
            }) => {
                let f = self.heartbeat();
                self.bus.send(&f).await?;
            }
            AnyMessage::HbPlant(_) => {}
            _ => match host_command(&msg) {
                Some(cmd) => {
                    tracing::info!(?cmd, "host command");
                    // Its transition is announced with the next cycle's duty set (within a
                    // period while sensor sets come; else by the sensor watchdog): sent now, it
                    // would race the plant's next period, and two lockstep runs would differ.
                    self.ctl.command(cmd);
                    if !self.ctl.transitions.is_empty() && self.unannounced.is_none() {
                        self.unannounced = Some(Instant::now());
                    }
                }
                None => {
                    let nop = matches!(
                        msg,
                        AnyMessage::HostMode(HostMode {
                            command: HostCommand::Nop,
                            ..
                        })
                    );
                    if !nop {
                        self.report.bad_commands += 1;
                        tracing::warn!(message = %m.name, "unusable host command");
                    }
                }
            },
        }
        Ok(())
    }

    /// The end of the run: the report completed and written, a last heartbeat.
    async fn finish(
        mut self,
        end: String,
        report_path: Option<std::path::PathBuf>,
    ) -> anyhow::Result<ControllerReport> {
        self.report.lost = self.codec.lost;
        fill_report(&mut self.report, &self.ctl, &self.compute);
        let lat = self.latency.latency();
        self.report.latency_p50_s = lat.p50;
        self.report.latency_p99_s = lat.p99;
        self.report.latency_max_s = lat.max;
        self.report.latency_over_period = lat.over_period;
        self.report.end = end;
        // Transitions not announced yet are reported (the last heartbeat carries the state).
        let _ = self.take_transitions();
        let last = self.heartbeat();
        let _ = self.bus.send(&last).await;
        if let Some(p) = report_path {
            std::fs::write(&p, serde_json::to_string_pretty(&self.report)?)
                .with_context(|| format!("writing {}", p.display()))?;
        }
        Ok(self.report)
    }
}

/// TEL_CTL: estimate, reference, forces, current references, state, compute time, z
/// reference, predicted cutting force.
fn telemetry(out: &crate::cycle::Output, state: State, dt: f64) -> TelCtl {
    let e = &out.estimate;
    let (f, c) = (&out.forces, &out.current_ref);
    TelCtl {
        est_y: e.pose.y,
        est_z: e.pose.z,
        est_x: e.pose.x,
        est_psi: e.pose.psi,
        est_theta: e.pose.theta,
        ref_y: out.ref_y.y,
        ref_y_acc: out.ref_y.a,
        force_yf: f[0],
        force_zf: f[1],
        force_yr: f[2],
        force_zr: f[3],
        force_x: f[4],
        cur_ref1: c[0],
        cur_ref2: c[1],
        cur_ref3: c[2],
        cur_ref4: c[3],
        cur_ref5: c[4],
        cur_ref6: c[5],
        cur_ref7: c[6],
        cur_ref8: c[7],
        ctl_state: state,
        compute_time: dt,
        ref_z: out.ref_z,
        cut_force_y: out.cut_force.0,
        cut_force_z: out.cut_force.1,
    }
}

/// The report's figures of the control law at the end: compute-time quantiles, state, runout,
/// learning and the prefilter's identification.
fn fill_report(
    report: &mut ControllerReport,
    ctl: &Controller,
    compute: &can_protocol::rt::Histogram,
) {
    let c = compute.latency();
    report.compute_p50_s = c.p50;
    report.compute_p99_s = c.p99;
    report.compute_max_s = c.max;
    report.state = ctl.state().to_string();
    report.runout = runout_terms(ctl);
    report.learned_revolutions = ctl.learner.as_ref().map_or(0, |l| l.revolutions);
    report.runout_rejected_um = ctl
        .learner
        .as_ref()
        .and_then(|l| l.runout_rejected)
        .map(|r| r * 1e6);
    if let Some(f) = &ctl.prefilter {
        report.prefilter_revolutions = f.revolutions;
        report.prefilter_limit_hz = f.limit;
        report.prefilter_saturated_pct = 100.0 * f.saturated_share;
        report.prefilter = f
            .response
            .iter()
            .map(|r| PrefilterTerm {
                order: r.order,
                frequency_hz: r.frequency,
                gain: r.gain,
                lag_us: -r.phase / (std::f64::consts::TAU * r.frequency) * 1e6,
                corrected: r.corrected,
            })
            .collect();
    }
}

/// A host frame's command, if usable.
fn host_command(msg: &AnyMessage) -> Option<Command> {
    match *msg {
        AnyMessage::HostMode(m) => Some(match m.command {
            HostCommand::Levitate => Command::Levitate,
            HostCommand::Land => Command::Land,
            HostCommand::TrackOn => Command::TrackOn {
                compensate: m.lag_compensation,
                start_angle: m.start_angle,
                ramp_time: m.ramp_time,
            },
            HostCommand::TrackOff => Command::TrackOff,
            HostCommand::ResetFault => Command::ResetFault,
            HostCommand::Shutdown => Command::Shutdown,
            HostCommand::Nop => return None,
        }),
        AnyMessage::HostTraj(t) => {
            let (positions, edges) = (t.positions as u32, t.edges as u32);
            crate::trajectory::Geometry::from_positions(t.tool_radius, positions, edges).ok()?;
            Some(Command::Trajectory {
                radius: t.tool_radius,
                positions,
                edges,
                angle_offset: t.angle_offset,
            })
        }
        AnyMessage::HostComp(c) => Some(Command::Compensation(LagCompensation {
            k1: c.k1,
            k2: c.k2,
            k3: c.k3,
        })),
        AnyMessage::HostSpeed(HostSpeed {
            speed_setpoint: setpoint,
            accel_limit,
        }) => (setpoint.is_finite() && accel_limit.is_finite() && accel_limit >= 0.0).then_some(
            Command::Speed {
                setpoint,
                accel_limit,
            },
        ),
        AnyMessage::HostCut(c) => {
            let plan = crate::cutting::CutPlan {
                feed: c.feed_rate,
                depth: c.depth_of_cut,
                approach: c.approach,
            };
            // Feed 0 ends the cut whatever the other values; otherwise all must be usable.
            (plan.feed == 0.0 || plan.validate(f64::INFINITY).is_ok()).then_some(Command::Cut(plan))
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_speed_is_the_drive_command_and_bad_values_are_refused() {
        // amb.dbc HOST_SPEED: SpeedSetpoint rad/s, AccelLimit rad/s².
        let frame = |speed_setpoint: f64, accel_limit: f64| {
            AnyMessage::HostSpeed(HostSpeed {
                speed_setpoint,
                accel_limit,
            })
        };
        assert_eq!(
            host_command(&frame(10.472, 50.0)),
            Some(Command::Speed {
                setpoint: 10.472,
                accel_limit: 50.0
            })
        );
        assert_eq!(host_command(&frame(f64::NAN, 0.0)), None);
        assert_eq!(host_command(&frame(10.0, -1.0)), None);
    }
}
