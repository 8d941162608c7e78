//! The host side of a lockstep run: the timeline's commands, sent in the period they belong
//! to, and the acknowledgements (HB_HOST.Uptime) that pace the plant.

use super::children::Children;
use crate::record::LogEvent;
use crate::scenario::{Action, Event, Process, Scenario};
use can_protocol::messages::{HbHost, HostComp, HostCut, HostMode, HostSpeed};
use can_protocol::values::{HostCommand, HostState};
use can_protocol::{AnyMessage, Bus, CanFrame, Message};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// How the runner paces a lockstep plant: the host acknowledges this much simulated time
/// ahead (HB_HOST.Uptime), but never past the hold point of the next timeline event. The
/// recorder may lag the plant by up to twice this much (see `next_ack`): 50 ms let the paper scenario run 1.7× faster
/// than 5 ms (9.1× against 5.4× real time, `local:`, 2 cores, before the recorder read in
/// batches), with the same metrics; 200 ms cut the plant's wait for acknowledgements from
/// 1.3–2.7 µs to 0.3–0.6 µs a period (paper scenario, 2026-12-23), the recorder's 1 ms naps
/// no longer holding it. It stays well inside the simulated second the recorder's stamps
/// keep (`capture::STAMP_HISTORY`).
pub const PACE: f64 = 0.2;

/// Resolution of HB_HOST.Uptime, s.
const UPTIME_LSB: f64 = 0.001;

/// Where a lockstep plant is held for a timeline event at `at`: the acknowledgement (on the
/// Uptime grid, below the event's period start) and the start of the last period the plant
/// runs under it. The runner sends the event's commands once that period's telemetry is in:
/// the plant then waits for the next acknowledgement, so every command reaches the
/// controller after that period's sensor set and before the next one — the same period in
/// every run (at most 1 ms before the first period starting at or after `at`), which makes
/// lockstep runs repeatable.
pub fn hold_point(at: f64, period: f64) -> (f64, f64) {
    let k_event = (at / period - 1e-6).ceil().max(0.0);
    let ack = ((k_event * period - 0.5 * period) / UPTIME_LSB).floor() * UPTIME_LSB;
    let last = (ack / period + 1e-6).floor() * period;
    (ack, last)
}

/// The next acknowledgement: PACE beyond the last one and beyond the plant's time `sim`,
/// never past `limit` (the next event's hold point).
fn next_ack(ack: f64, sim: f64, limit: f64) -> f64 {
    (ack + PACE).max(sim + PACE).min(limit)
}

/// The timeline and the pacing of one run.
pub(super) struct Pacer {
    timeline: Vec<Event>,
    period: f64,
    /// The first event not yet sent.
    next_event: usize,
    /// The simulated time acknowledged last, s.
    ack: f64,
    hb_counter: u8,
    /// When the last heartbeat was sent.
    idle_since: Instant,
    /// A restarted controller is not on the bus yet: the plant is held.
    restarting: bool,
    /// E2E counters of the host commands.
    counters: BTreeMap<&'static str, u8>,
    /// The bus loses no frame and the plant announces itself (lockstep on `local:`): the first
    /// acknowledgement answers the plant's HB_PLANT and none is repeated on a wall-clock
    /// interval, so two runs send the same heartbeats.
    lossless: bool,
    /// The frames sent since [`Pacer::take_sent`] last took them, for `bus.log`.
    sent: Vec<CanFrame>,
}

impl Pacer {
    /// The pacing of `sc` with the plant's spindle: the plant may run the first interval (up
    /// to the first event's hold point).
    pub(super) fn new(sc: &Scenario, plant: &spindle::Spindle, lossless: bool) -> Pacer {
        let mut p = Pacer {
            timeline: sc.timeline(plant),
            period: sc.profile.period(),
            next_event: 0,
            ack: 0.0,
            hb_counter: 0,
            idle_since: Instant::now(),
            restarting: false,
            counters: BTreeMap::new(),
            lossless,
            sent: Vec::new(),
        };
        p.ack = PACE.min(p.hold_ack(0)).max(0.0);
        p
    }

    /// Where the plant is held, when the acknowledgement sent is the hold of the next event:
    /// the start of the last period the plant runs under it (the telemetry that fires the
    /// event). `None` when the plant is not held.
    fn held_at(&self) -> Option<f64> {
        let e = self.timeline.get(self.next_event)?;
        let (ack, last) = hold_point(e.at, self.period);
        (!self.restarting && (self.ack - ack).abs() < 1e-9).then_some(last)
    }

    /// On a bus that may lose frames: where the plant is held (see [`Pacer::held_at`]) when
    /// the runner's latest telemetry, of simulated time `sim`, is short of it by at most four
    /// periods, i.e. the telemetry that fires the event may have been lost. `None` on a
    /// lossless bus.
    pub(super) fn lost_hold(&self, sim: f64) -> Option<f64> {
        let last = self.held_at().filter(|_| !self.lossless)?;
        (sim + 1e-7 < last && last - sim <= 4.0 * self.period).then_some(last)
    }

    /// The acknowledgement that holds the plant for event `k` (∞ past the last event).
    fn hold_ack(&self, k: usize) -> f64 {
        self.timeline
            .get(k)
            .map_or(f64::INFINITY, |e| hold_point(e.at, self.period).0)
    }

    fn heartbeat(&mut self, state: HostState, uptime: f64) -> anyhow::Result<CanFrame> {
        let f = HbHost {
            state,
            cause: 0.0,
            uptime,
        }
        .encode_checked(self.hb_counter)?;
        self.hb_counter = self.hb_counter.wrapping_add(1);
        Ok(f)
    }

    /// The frames sent since the last call, in their order.
    pub(super) fn take_sent(&mut self) -> std::vec::Drain<'_, CanFrame> {
        self.sent.drain(..)
    }

    /// Send the acknowledged time now.
    async fn send_ack(&mut self, host: &mut Bus) -> anyhow::Result<()> {
        let f = self.heartbeat(HostState::Running, self.ack)?;
        host.send(&f).await?;
        self.sent.push(f);
        self.idle_since = Instant::now();
        Ok(())
    }

    /// The heartbeat with the acknowledged time, when none went out for a while: every 5 ms
    /// until the plant has `started`, then every 50 ms — on a bus that can lose a frame. On a
    /// lossless one the acknowledgements that telemetry and the plant's announcement bring are
    /// all there is.
    pub(super) async fn keep_alive(&mut self, host: &mut Bus, started: bool) -> anyhow::Result<()> {
        if self.lossless {
            return Ok(());
        }
        let since = self.idle_since.elapsed();
        if (!started && since > Duration::from_millis(5)) || since > Duration::from_millis(50) {
            self.send_ack(host).await?;
        }
        Ok(())
    }

    /// The plant waits for its controller and host (HB_PLANT WaitingForController): on a
    /// lossless bus, the acknowledgement that starts it.
    pub(super) async fn plant_waiting(&mut self, host: &mut Bus) -> anyhow::Result<()> {
        if self.lossless {
            self.send_ack(host).await?;
        }
        Ok(())
    }

    /// A controller heartbeat: a restarted controller is on the bus, let the plant run on.
    pub(super) async fn controller_heartbeat(
        &mut self,
        host: &mut Bus,
        sim: f64,
    ) -> anyhow::Result<()> {
        let limit = self.hold_ack(self.next_event);
        if self.restarting && limit > self.ack + 1e-9 {
            self.ack = next_ack(self.ack, sim, limit);
            self.send_ack(host).await?;
        }
        self.restarting = false;
        Ok(())
    }

    /// Plant telemetry of simulated time `sim`: the events whose hold point it has reached,
    /// then the next acknowledgement when the plant is within PACE of the last one.
    pub(super) async fn telemetry(
        &mut self,
        host: &mut Bus,
        kids: &mut Children,
        events: &mut Vec<LogEvent>,
        sim: f64,
    ) -> anyhow::Result<()> {
        while self.next_event < self.timeline.len()
            && sim + 1e-7 >= hold_point(self.timeline[self.next_event].at, self.period).1
        {
            let e = self.timeline[self.next_event].clone();
            self.next_event += 1;
            if matches!(e.action, Action::Restart(Process::Controller)) {
                // Hold the plant until the new process is on the bus (its first heartbeat),
                // or how far it runs meanwhile depends on the machine.
                self.restarting = true;
            }
            let cmd = do_event(&e.action, e.at, host, kids, &mut self.counters, events).await?;
            self.sent.extend(cmd);
        }
        let limit = self.hold_ack(self.next_event);
        if !self.restarting && sim + PACE >= self.ack - 1e-9 && limit > self.ack + 1e-9 {
            self.ack = next_ack(self.ack, sim, limit);
            self.send_ack(host).await?;
        }
        Ok(())
    }

    /// Release the plant's pacing at the end of the run (best effort: the run is over).
    pub(super) async fn release(&mut self, host: &mut Bus) {
        if let Ok(f) = self.heartbeat(HostState::Stopping, f64::MAX.min(4e6)) {
            if host.send(&f).await.is_ok() {
                self.sent.push(f);
            }
        }
    }
}

/// The host command of an action (none for the actions the runner carries out itself).
fn host_command(action: &Action) -> Option<AnyMessage> {
    let mode = |command: HostCommand| {
        Some(AnyMessage::HostMode(HostMode {
            command,
            lag_compensation: false,
            start_angle: 0.0,
            ramp_time: 0.0,
        }))
    };
    match *action {
        Action::Levitate => mode(HostCommand::Levitate),
        Action::Land => mode(HostCommand::Land),
        Action::TrackOff => mode(HostCommand::TrackOff),
        Action::ResetFault => mode(HostCommand::ResetFault),
        Action::TrackOn {
            compensate,
            start_angle,
            ramp_time,
        } => Some(AnyMessage::HostMode(HostMode {
            command: HostCommand::TrackOn,
            lag_compensation: compensate,
            start_angle,
            ramp_time,
        })),
        Action::Speed { omega, accel } => Some(AnyMessage::HostSpeed(HostSpeed {
            speed_setpoint: omega,
            accel_limit: accel,
        })),
        Action::Compensation { k1, k2, k3 } => Some(AnyMessage::HostComp(HostComp { k1, k2, k3 })),
        Action::Cut {
            feed,
            depth,
            approach,
        } => Some(AnyMessage::HostCut(HostCut {
            feed_rate: feed,
            depth_of_cut: depth,
            approach,
        })),
        Action::Fault(_) | Action::Kill(_) | Action::Restart(_) => None,
    }
}

/// The event log's line for an action.
fn describe(action: &Action) -> String {
    match action {
        Action::Levitate => "levitate".into(),
        Action::Land => "land".into(),
        Action::TrackOn { compensate, .. } => format!(
            "tracking on (lag compensation {})",
            if *compensate { "on" } else { "off" }
        ),
        Action::TrackOff => "tracking off".into(),
        Action::ResetFault => "reset fault".into(),
        Action::Speed { omega, .. } => {
            format!("speed {:.0} rpm", plant_emulator::process::to_rpm(*omega))
        }
        Action::Compensation { k1, k2, k3 } => format!("compensation k1 {k1} k2 {k2} k3 {k3}"),
        Action::Fault(f) => format!(
            "fault {} target {} param {}{}",
            f.class,
            f.target,
            f.param,
            f.duration.map_or(String::new(), |d| format!(" for {d} s"))
        ),
        Action::Kill(p) => format!("killed {p:?}"),
        Action::Restart(p) => format!("restarted {p:?}"),
        Action::Cut { feed, depth, .. } => format!(
            "cut announced: feed {:.3} m/min, depth {:.0} µm",
            feed * 60.0,
            depth * 1e6
        ),
    }
}

/// Carry out one timeline event at `at`: its host command on the bus (returned), or the
/// process action.
async fn do_event(
    action: &Action,
    at: f64,
    host: &mut Bus,
    kids: &mut Children,
    counters: &mut BTreeMap<&'static str, u8>,
    events: &mut Vec<LogEvent>,
) -> anyhow::Result<Option<CanFrame>> {
    match action {
        Action::Kill(p) => kids.kill(*p),
        Action::Restart(p) => kids.spawn(*p)?,
        _ => {}
    }
    let mut sent = None;
    if let Some(msg) = host_command(action) {
        let c = counters.entry(msg.name()).or_insert(0);
        let f = msg.encode_checked(*c)?;
        *c = c.wrapping_add(1);
        host.send(&f).await?;
        sent = Some(f);
    }
    let level = if matches!(action, Action::Fault(_) | Action::Kill(_)) {
        "WARN"
    } else {
        "INFO"
    };
    events.push(LogEvent {
        t: at,
        text: describe(action),
        level,
    });
    Ok(sent)
}

#[cfg(test)]
mod tests {
    use super::{hold_point, Pacer, PACE};

    #[test]
    fn the_plant_is_held_where_the_acknowledgement_is_the_next_event_s_hold() {
        let file =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("catalog/paper_compensated.toml");
        let sc = crate::scenario::Scenario::from_file(&file).unwrap();
        let mut p = Pacer::new(&sc, &sc.plant_spindle().unwrap(), false);
        let first = p.timeline[0].at;
        let (ack, last) = hold_point(first, p.period);
        // The first event comes within PACE: the first acknowledgement is its hold.
        assert!(ack < PACE, "{first}");
        assert_eq!(p.held_at(), Some(last));
        // Telemetry a period short of it on a lossy bus: possibly lost. Far short of it, or on
        // a lossless bus: not.
        assert_eq!(p.lost_hold(last - p.period), Some(last));
        assert_eq!(p.lost_hold(last - 5.0 * p.period), None);
        assert_eq!(p.lost_hold(last), None);
        p.lossless = true;
        assert_eq!(p.lost_hold(last - p.period), None);
        p.lossless = false;
        // Short of the hold, or waiting for a restarted controller: not held there.
        p.ack = ack - 1e-3;
        assert_eq!(p.held_at(), None);
        p.ack = ack;
        p.restarting = true;
        assert_eq!(p.held_at(), None);
        // Past the last event nothing holds the plant.
        p.restarting = false;
        p.next_event = p.timeline.len();
        assert_eq!(p.held_at(), None);
    }

    #[test]
    fn the_plant_is_held_just_before_the_events_period() {
        for period in [250e-6, 1e-3] {
            for at in [0.0, 0.02, 0.35, 0.1234, 1.0, 2.000_1] {
                let (ack, last) = hold_point(at, period);
                // On the Uptime grid (1 ms).
                assert!((ack * 1e3 - (ack * 1e3).round()).abs() < 1e-9, "{ack}");
                // The plant runs periods starting at or before ack; the last of them starts
                // before the event and at most 1 ms plus a period before it.
                assert!(last <= ack + 1e-12);
                // Commands land at the start of period last + T: not after the event's period
                // (the first starting at or after `at`), at most 1 ms (+ T/2) before it.
                let event_period = (at / period - 1e-6).ceil().max(0.0) * period;
                let lands = last + period;
                assert!(lands <= event_period + 1e-12, "{at}: {lands}");
                if at >= 2e-3 {
                    assert!(
                        event_period - lands <= 1e-3 + 0.5 * period + 1e-12,
                        "{at}: {lands}"
                    );
                }
            }
        }
    }
}
