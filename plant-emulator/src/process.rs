//! The plant process: joins a bus, runs the physics period by period as the time master
//! (lockstep or real time), sends sensor, status and truth-telemetry frames, applies duty
//! frames at their modeled arrival time, obeys host commands, injects faults, and guards
//! the bridges with a drive-side watchdog.
//!
//! Protocol contract with the controller: after each complete, new, valid sensor set the
//! controller sends exactly one duty set. In lockstep the plant waits for it (or a wall-clock
//! timeout, counted as a missed command); the plant knows when its own fault injection
//! spoiled a sensor set and then does not wait.

use crate::faults::{FaultClass, FaultState};
use crate::plant::Plant;
use anyhow::Context;
use can_protocol::bench::{decode_named, Rejection, SensorSet};
use can_protocol::candump::LogWriter;
use can_protocol::e2e::{E2eReceiver, E2eReceivers, E2eStatus};
use can_protocol::messages::{DrvStatus, HbCtl, HbHost, HbPlant, PlantTiming, TelPlant};
use can_protocol::values::{DriveFault, FaultAction, HostCommand, HostState, PlantState};
use can_protocol::wire;
use can_protocol::{
    AnyMessage, Bus, BusEvent, BusItem, BusOptions, CanFrame, Catalog, DutySet, Message,
    ProfileCodec,
};
use spindle::COILS;
use std::time::Instant;

mod clock;
mod config;
mod frames;
mod report;

pub use config::{
    initial_speed, load_layout, load_plant_file, parse_plant_file, rpm, to_rpm, Clock, CutFile,
    CutSchedule, FaultFile, PlantConfig, PlantFile, ValueError, DEFAULT_WATCHDOG_PERIODS,
    EXAMPLE_TOML, MAX_FEED_M_PER_MIN,
};
use frames::DutyAssembler;
pub use report::{state_digest, write_surface, Rejections, RunReport};

/// The running plant node.
struct Node {
    cfg: PlantConfig,
    bus: Bus,
    iface: String,
    codec: frames::Layout,
    plant: Plant,
    faults: FaultState,
    duty_rx: Vec<E2eReceiver>,
    /// E2E state per host message id.
    host_rx: E2eReceivers,
    assembler: DutyAssembler,
    scratch_sensors: SensorSet,
    /// Duty sets waiting for their arrival time: (time, set).
    pending: Vec<(f64, DutySet)>,
    counters: [u8; 8],
    sensor_counter: u8,
    log: Option<LogWriter<std::io::BufWriter<std::fs::File>>>,
    report: RunReport,
    bridges_latched_off: bool,
    drive_fault: DriveFault,
    /// Coils with an open circuit or a failed bridge (DRV_STATUS.FaultCoilMask).
    fault_coil_mask: u8,
    since_duty: u32,
    ever_duty: bool,
    expect_controller: bool,
    speed_setpoint: f64,
    accel_limit: f64,
    shutdown: bool,
    latency_sum: f64,
    wall_start: Instant,
    last_status: Option<(u8, DriveFault)>,
    /// Raw duty frames received during the current period (before faults).
    raw_duty_frames: usize,
    /// The fault layer dropped or altered a duty frame this period.
    reply_spoiled: bool,
    /// Time of the current period's sensor frames, s.
    period_start: f64,
    /// Wire time of the current period's sensor frames, s.
    sensor_wire: f64,
    /// Wall-clock instant of the current period's start (real time).
    period_wall: Instant,
    /// Simulated time the host has acknowledged (pacing), s.
    host_ack: f64,
    /// Simulated time of the period being run, s: what frames received in it are stamped
    /// with and act at. The physics may already be integrated beyond it (lockstep integrates
    /// ahead while the controller computes; see `Node::lockstep`).
    event_t: f64,
    /// The least wire time of a duty set of the profile, s (`ProfileCodec::duty_wire_min`).
    duty_wire_min: f64,
}

const CNT_STATUS: usize = 0;
const CNT_TIMING: usize = 1;
const CNT_HB: usize = 2;
const CNT_TEL: usize = 3;

impl Node {
    fn log_frame(&mut self, t: f64, f: &CanFrame) {
        if let Some(log) = &mut self.log {
            let ns = (t * 1e9).round() as u64;
            if let Err(e) = log.write_frame(ns, &self.iface, f) {
                tracing::error!("candump log: {e}; logging stops");
                self.log = None;
            }
        }
    }

    /// Log time of an event: virtual time in lockstep, wall time in real time.
    fn log_time(&self, sim: f64) -> f64 {
        match self.cfg.clock {
            Clock::Lockstep => sim,
            Clock::Realtime => can_protocol::bus::now_ns() as f64 * 1e-9,
        }
    }

    /// Send a period's frames in their order as one batch (on `local:` published together,
    /// the controller woken once), and log them.
    async fn send_all(&mut self, frames: &[CanFrame]) -> anyhow::Result<()> {
        let t = self.log_time(self.plant.t);
        self.bus.send_all(frames).await?;
        for f in frames {
            self.log_frame(t, f);
        }
        Ok(())
    }

    fn bump(&mut self, k: usize) -> u8 {
        let c = self.counters[k];
        self.counters[k] = c.wrapping_add(1);
        c
    }

    fn heartbeat_state(&self) -> PlantState {
        if self.shutdown {
            PlantState::Stopping
        } else if self.bridges_latched_off {
            PlantState::BridgesOff
        } else if !self.ever_duty {
            PlantState::WaitingForController
        } else {
            PlantState::Running
        }
    }

    /// Apply faults and host state to the physics inputs for this period.
    fn update_inputs(&mut self) {
        let t = self.plant.t;
        let s = &self.cfg.spindle;
        let d = self.faults.drive_faults(t, s.workpiece.radial_force_ratio);
        let inp = &mut self.plant.inputs;
        for c in 0..COILS {
            inp.bridge_on[c] = !self.bridges_latched_off && !d.bridge_failed[c];
            inp.coil_open[c] = d.coil_open[c];
        }
        inp.dc_link = s.drive.dc_link * d.dc_link_factor;
        inp.extra_force = d.extra_force;
        inp.extra_unbalance = d.extra_unbalance;
        inp.speed_setpoint = self.speed_setpoint;
        inp.accel_limit = self.accel_limit;
        let fault = if self.bridges_latched_off {
            DriveFault::Watchdog
        } else if d.bridge_failed.iter().any(|&b| b) {
            DriveFault::BridgeFailure
        } else if d.coil_open.iter().any(|&b| b) {
            DriveFault::CoilOpen
        } else if d.dc_link_factor < 0.7 {
            DriveFault::DcLinkUndervoltage
        } else {
            DriveFault::None
        };
        self.drive_fault = fault;
        self.fault_coil_mask = (0..COILS)
            .filter(|&c| d.coil_open[c] || d.bridge_failed[c])
            .fold(0u8, |m, c| m | (1 << c));
        if let Some(cut) = self.cfg.cut {
            if self.plant.board.is_none() && t >= cut.start - 1e-12 {
                self.plant.start_cut(cut.feed);
                tracing::info!(t, feed = cut.feed, "board starts feeding");
            }
            if let Some(stop) = cut.stop {
                if t >= stop - 1e-12 && self.plant.board.as_ref().is_some_and(|b| b.feed > 0.0) {
                    self.plant.stop_feed();
                    tracing::info!(t, "feed stops");
                }
            }
        }
    }

    fn bridge_mask(&self) -> u8 {
        self.plant
            .inputs
            .bridge_on
            .iter()
            .enumerate()
            .fold(0u8, |m, (c, &on)| if on { m | (1 << c) } else { m })
    }

    /// Sample, encode, fault and send this period's frames. Returns whether a reply is due.
    async fn send_period(&mut self, k: u64) -> anyhow::Result<bool> {
        let t = self.plant.t;
        // Probe readings before faults (held by a stuck fault when it starts).
        let clean = self.plant.filtered_probes();
        let sf = self.faults.sensor_faults(t, &clean);
        let mut set = self.plant.sample(&sf);
        set.bridge_enable = self.bridge_mask();
        set.drive_fault = self.drive_fault.code();
        let mut frames = Vec::with_capacity(4);
        self.codec.encode_sensors(
            &set,
            self.plant.inputs.dc_link,
            self.sensor_counter,
            &mut frames,
        )?;
        self.sensor_counter = self.sensor_counter.wrapping_add(1);
        let out = self.faults.outgoing(t, frames);
        self.sensor_wire = wire::wire_time(&out.frames, self.cfg.profile.bitrates());
        self.period_start = t;
        // In lockstep, status, heartbeat and telemetry go out before the sensor set: whatever
        // answers the sensor set (the duty set) is then always sent after this period's
        // telemetry, which the recorder stamps it with. In real time the sensor set goes
        // first: on a wire, frames before it would delay it.
        let mut all = Vec::with_capacity(4);
        let period = self.cfg.profile.period();
        let status = (self.bridge_mask(), self.drive_fault);
        // Status 10 times per 100 periods and at every change.
        if k.is_multiple_of(10) || Some(status) != self.last_status {
            self.last_status = Some(status);
            let c = self.bump(CNT_STATUS);
            all.push(
                DrvStatus {
                    bridge_enable: f64::from(status.0),
                    drive_fault: status.1,
                    fault_coil_mask: f64::from(self.fault_coil_mask),
                    dc_link_voltage: self.plant.inputs.dc_link,
                    watchdog_trips: self.report.watchdog_trips as f64,
                }
                .encode(c),
            );
        }
        let every_100ms = (0.1 / period).round().max(1.0) as u64;
        if k.is_multiple_of(every_100ms) {
            let c = self.bump(CNT_HB);
            let state = self.heartbeat_state();
            all.push(
                HbPlant {
                    state,
                    cause: self.drive_fault.value(),
                    uptime: t,
                }
                .encode(c),
            );
            let c = self.bump(CNT_TIMING);
            all.push(
                PlantTiming {
                    jitter_max: self.report.jitter_max_s,
                    overruns: self.report.overruns as f64,
                    missed_commands: self.report.missed_commands as f64,
                }
                .encode(c),
            );
        }
        if self.cfg.telemetry_every > 0 && k.is_multiple_of(u64::from(self.cfg.telemetry_every)) {
            let f = self.plant.forces();
            let x = self.plant.x;
            let (ty, tz) = self.plant.tool_centre();
            let contact = f.contact.iter().any(|&c| c);
            let c = self.bump(CNT_TEL);
            all.push(
                TelPlant {
                    sim_time: t,
                    true_y: x[1],
                    true_z: x[2],
                    true_x: x[0],
                    true_psi: x[3],
                    true_theta: x[4],
                    spin_angle: x[10].rem_euclid(std::f64::consts::TAU),
                    spin_speed: x[11],
                    tool_y: ty,
                    tool_z: tz,
                    cut_force_y: f.cut.fy + self.plant.inputs.extra_force.0,
                    cut_force_z: f.cut.fz + self.plant.inputs.extra_force.1,
                    bearing_force_yf: f.bearing[0],
                    bearing_force_zf: f.bearing[1],
                    bearing_force_yr: f.bearing[2],
                    bearing_force_zr: f.bearing[3],
                    axial_force: f.bearing[4],
                    dc_link_voltage: self.plant.inputs.dc_link,
                    touchdowns: f64::from(self.plant.touchdowns),
                    contact,
                }
                .encode(c),
            );
        }
        let at = match self.cfg.clock {
            Clock::Realtime => 0,
            Clock::Lockstep => all.len(),
        };
        all.splice(at..at, out.frames);
        self.send_all(&all).await?;
        Ok(out.complete)
    }

    /// Handle one received item. Returns true when it was one of the profile's duty frames.
    fn handle(&mut self, item: BusItem, rx_offset: f64) -> bool {
        let r = match item {
            BusItem::Frame(r) => r,
            BusItem::Event(BusEvent::Missed { sender, frames }) => {
                tracing::warn!(sender, frames, "missed frames on the bus");
                return false;
            }
            BusItem::Event(e) => {
                tracing::warn!(?e, "bus event");
                return false;
            }
        };
        let frame = r.frame;
        if self.codec.is_duty_frame(&frame) {
            self.raw_duty_frames += 1;
            let out = self.faults.incoming(self.event_t, frame);
            if out.is_empty() || out.iter().any(|f| *f != frame) {
                // Our own fault injection spoiled this reply: it will not complete.
                self.reply_spoiled = true;
            }
            for f in out {
                self.accept_duty_frame(f, rx_offset);
            }
            return true;
        }
        let id = frame.id();
        match () {
            _ if is_host_command(id) => {
                let t = self.log_time(self.event_t);
                self.log_frame(t, &frame);
                self.host_frame(&frame);
            }
            _ if id == HbHost::def().id => {
                // Read by index, not as a typed HB_HOST: a host whose State this plant does not
                // know (a newer host) still paces it by its Uptime.
                if let Some(Ok((_, v))) = decode_named(Catalog::amb(), &frame) {
                    // Stopping: the host no longer paces.
                    self.host_ack = if HostState::from_value(v[HbHost::STATE.index])
                        == Some(HostState::Stopping)
                    {
                        f64::INFINITY
                    } else {
                        self.host_ack.max(v[HbHost::UPTIME.index])
                    };
                }
            }
            _ if id == HbCtl::def().id && self.report.lockstep_gave_up_s.is_none() => {
                if !self.expect_controller {
                    tracing::info!("controller heartbeat: waiting for duty sets again");
                }
                self.expect_controller = true;
            }
            _ => {}
        }
        false
    }

    fn accept_duty_frame(&mut self, f: CanFrame, rx_offset: f64) {
        let mut duties = self.assembler.set;
        let part = self
            .codec
            .decode_duties(&f, &mut self.scratch_sensors, &mut duties);
        let (k, counter) = match part {
            // A frame without E2E (a foreign drive's) answers the latest sensor set.
            Ok(Some((k, counter))) => (k, counter.unwrap_or(self.sensor_counter.wrapping_sub(1))),
            Ok(None) => return,
            Err(Rejection::BadCrc) => {
                self.report.rejected.bad_crc += 1;
                return;
            }
            Err(Rejection::Malformed(e)) => {
                self.report.rejected.malformed += 1;
                tracing::debug!("malformed duty frame: {e}");
                return;
            }
            Err(Rejection::NotControl) => return,
        };
        // The duty set echoes the counter of the sensor set it answers (docs/dut.md §2): one
        // of the latest sets this plant sent.
        let behind = self.sensor_counter.wrapping_sub(1).wrapping_sub(counter);
        if behind >= report::ECHO_WINDOW {
            self.report.rejected.wrong_echo += 1;
            return;
        }
        match self.duty_rx[k].classify_counter(counter, self.event_t) {
            E2eStatus::Repeated => {
                self.report.rejected.repeated += 1;
                return;
            }
            E2eStatus::Lost(n) => self.report.rejected.lost += u64::from(n),
            E2eStatus::Ok | E2eStatus::BadCrc => {}
        }
        self.assembler.set = duties;
        let t = self.log_time(self.period_start + rx_offset);
        self.log_frame(t, &f);
        let wire = wire::frame_bits(&f).duration(self.cfg.profile.bitrates());
        if let Some(duty_wire) = self.assembler.add(k, counter, wire) {
            let set = self.assembler.set;
            let extra = self.faults.extra_latency(self.event_t);
            let arrival = self.arrival(rx_offset, duty_wire, extra);
            self.latency_sum += arrival - self.period_start;
            self.pending.push((arrival, set));
            self.report.duty_sets += 1;
            self.since_duty = 0;
            if !self.ever_duty {
                tracing::info!("first duty set: controller is running");
            }
            self.ever_duty = true;
            self.expect_controller = self.report.lockstep_gave_up_s.is_none();
        }
    }

    fn host_frame(&mut self, frame: &CanFrame) {
        let cat = Catalog::amb();
        let (Some(index), Some(res)) = (cat.index_of_id(frame.id()), decode_named(cat, frame))
        else {
            return;
        };
        let (m, v) = match res {
            Ok(x) => x,
            Err(Rejection::BadCrc) => {
                self.report.rejected.bad_crc += 1;
                return;
            }
            Err(_) => {
                self.report.rejected.malformed += 1;
                return;
            }
        };
        // E2E first (a repeated frame is one whatever it carries), then the value tables.
        if self.host_rx.classify(m, frame, self.event_t) == E2eStatus::Repeated {
            self.report.rejected.repeated += 1;
            return;
        }
        let msg = match AnyMessage::from_values(index, &v) {
            Ok(msg) => msg,
            // A code outside its value table (command, fault action).
            Err(e) => {
                tracing::warn!("unusable host command: {e}");
                self.report.rejected.bad_command += 1;
                return;
            }
        };
        let t = self.event_t;
        match msg {
            AnyMessage::HostMode(m) => match m.command {
                HostCommand::ResetFault => {
                    // ResetFault: the drive re-arms if the cause is gone.
                    if self.bridges_latched_off {
                        tracing::info!(t, "host reset: bridges re-enabled");
                    }
                    self.bridges_latched_off = false;
                    self.since_duty = 0;
                }
                HostCommand::Shutdown => {
                    tracing::info!(t, "host shutdown");
                    self.shutdown = true;
                }
                _ => {}
            },
            AnyMessage::HostSpeed(s) => {
                self.speed_setpoint = s.speed_setpoint;
                self.accel_limit = s.accel_limit;
                tracing::info!(t, speed = self.speed_setpoint, "speed setpoint");
            }
            AnyMessage::HostFault(f) => {
                let code = f.fault_class as u8;
                let target = f.fault_target as u8;
                let (action, param) = (f.fault_action, f.fault_param);
                match (action, FaultClass::from_code(code)) {
                    (FaultAction::ClearAll, _) => self.faults.clear_all(t),
                    (FaultAction::Inject, Some(c))
                        if target <= c.max_target() && c.check_param(param).is_ok() =>
                    {
                        tracing::info!(t, class = %c, target, param, "fault injected by host");
                        self.faults.inject(c, target, param, t);
                    }
                    (FaultAction::Clear, Some(c)) => self.faults.clear(c, target),
                    _ => {
                        tracing::warn!(code, target, ?action, param, "unusable fault command");
                        self.report.rejected.bad_command += 1;
                    }
                }
            }
            _ => {}
        }
    }

    /// The modelled arrival of a duty set in this period (docs/architecture.md §5): the sensor
    /// frames' wire time, then `rx_offset` (the compute time), the set's own wire time and a
    /// fault's extra latency. Also the lockstep loop's earliest arrival, with the least wire
    /// time and no extra: one expression, so that bound and arrivals round alike.
    fn arrival(&self, rx_offset: f64, duty_wire: f64, extra: f64) -> f64 {
        self.period_start + self.sensor_wire + rx_offset + duty_wire + extra
    }

    /// Integrate to `t_end` (the end of the period, or a point within it), applying duty
    /// sets at their arrival times.
    fn integrate(&mut self, t_end: f64) {
        let apply = !self.bridges_latched_off;
        self.plant.run_period(t_end, &mut self.pending, apply);
    }

    /// Watchdog bookkeeping at the end of a period.
    fn watchdog(&mut self, got_set: bool) {
        if got_set {
            return;
        }
        // Once the lockstep budget is spent the plant no longer waits, but a missing set is
        // still the controller's miss.
        if self.expect_controller || self.report.lockstep_gave_up_s.is_some() {
            self.report.missed_commands += 1;
        }
        if !self.ever_duty {
            return;
        }
        self.since_duty = self.since_duty.saturating_add(1);
        if self.since_duty >= self.cfg.watchdog_periods && !self.bridges_latched_off {
            self.bridges_latched_off = true;
            self.report.watchdog_trips += 1;
            self.plant.inputs.duty = [0.0; COILS];
            tracing::warn!(
                t = self.plant.t,
                periods = self.since_duty,
                "drive watchdog: no valid duty set, bridges off"
            );
        }
        // A controller silent for long is gone: stop waiting for it in lockstep.
        if self.since_duty >= 4 * self.cfg.watchdog_periods.max(25) {
            self.expect_controller = false;
        }
    }
}

/// Run a plant until its duration, a host shutdown or a stop signal.
pub async fn run(cfg: PlantConfig) -> anyhow::Result<RunReport> {
    let opts = BusOptions {
        // Lockstep: the duty set comes back within the controller's compute time.
        spin: match cfg.clock {
            Clock::Lockstep => can_protocol::bus::LOCKSTEP_SPIN,
            Clock::Realtime => std::time::Duration::ZERO,
        },
        ..BusOptions::default()
    };
    let bus = Bus::open(&cfg.bus, opts)
        .await
        .with_context(|| format!("joining {}", cfg.bus))?;
    let codec = match &cfg.layout {
        None => frames::Layout::Amb(ProfileCodec::new(Catalog::amb(), cfg.profile)?),
        Some(l) => {
            frames::Layout::Mapped(Box::new(config::load_layout(l)?), cfg.profile.bitrates())
        }
    };
    let log = match &cfg.candump {
        Some(p) => Some(LogWriter::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        ))),
        None => None,
    };
    let mut plant = Plant::new(&cfg.spindle, cfg.seed);
    plant.inputs.speed_setpoint = cfg.speed;
    if let Some(sw) = &cfg.sweep {
        sw.validate(cfg.profile.period())
            .map_err(|e| anyhow::anyhow!("--sweep {sw}: {e}"))?;
        plant.sweep = Some(crate::sweep::Sweep::new(sw));
    }
    let n_duty = codec.duty_frames();
    let mut node = Node {
        iface: cfg.bus.iface_name().to_string(),
        bus,
        plant,
        faults: FaultState::new(cfg.faults.clone(), cfg.seed),
        duty_rx: (0..n_duty).map(|_| E2eReceiver::new(1.0)).collect(),
        host_rx: E2eReceivers::default(),
        assembler: DutyAssembler::new(n_duty),
        scratch_sensors: SensorSet::default(),
        pending: Vec::new(),
        counters: [0; 8],
        sensor_counter: 0,
        log,
        report: RunReport {
            clock: Some(cfg.clock),
            profile: cfg.profile.name().to_string(),
            ..RunReport::default()
        },
        bridges_latched_off: false,
        drive_fault: DriveFault::None,
        fault_coil_mask: 0,
        since_duty: 0,
        ever_duty: false,
        expect_controller: false,
        speed_setpoint: cfg.speed,
        accel_limit: 0.0,
        shutdown: false,
        latency_sum: 0.0,
        wall_start: Instant::now(),
        last_status: None,
        raw_duty_frames: 0,
        reply_spoiled: false,
        period_start: 0.0,
        sensor_wire: 0.0,
        period_wall: Instant::now(),
        host_ack: 0.0,
        event_t: 0.0,
        duty_wire_min: codec.duty_wire_min(),
        codec,
        cfg,
    };
    node.wait_start().await?;
    node.wall_start = Instant::now();
    let result = match node.cfg.clock {
        Clock::Lockstep => node.lockstep().await,
        Clock::Realtime => node.realtime().await,
    };
    node.finish(result).await
}

/// Whether `id` is a host command the plant obeys: HOST_MODE, HOST_SPEED or HOST_FAULT.
pub(crate) fn is_host_command(id: can_protocol::CanId) -> bool {
    use can_protocol::messages::{HostFault, HostMode, HostSpeed};
    [HostMode::def().id, HostSpeed::def().id, HostFault::def().id].contains(&id)
}
