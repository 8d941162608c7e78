//! The two clocks of the plant node: waiting for the start, the lockstep and the real-time
//! period loops, and the end of the run.

use anyhow::Context;
use can_protocol::values::PlantState;
use can_protocol::BusItem;
use std::time::{Duration, Instant};

use super::*;

impl Node {
    /// Before the first period: heartbeats while waiting for the controller (and host).
    pub(super) async fn wait_start(&mut self) -> anyhow::Result<()> {
        let deadline = Instant::now() + self.cfg.wait_controller;
        let mut host_seen = !self.cfg.wait_host;
        // The announcement is repeated for nodes that join later. A pacing host (the runner,
        // in lockstep) starts the plant after its controller and answers the first at once, so
        // a repeat would only make two runs' logs differ: it waits a second for the answers.
        let repeat = if self.cfg.pace_host {
            Duration::from_secs(1)
        } else {
            Duration::from_millis(100)
        };
        let mut last_hb = Instant::now() - repeat;
        while Instant::now() < deadline && !can_protocol::shell::stop_requested() {
            if self.expect_controller && host_seen {
                return Ok(());
            }
            if last_hb.elapsed() >= repeat {
                last_hb = Instant::now();
                let c = self.bump(CNT_HB);
                let f = HbPlant {
                    state: PlantState::WaitingForController,
                    cause: 0.0,
                    uptime: 0.0,
                }
                .encode(c);
                self.bus.send(&f).await?;
            }
            match tokio::time::timeout(Duration::from_millis(20), self.bus.recv()).await {
                Ok(Ok(BusItem::Frame(r))) => {
                    let id = r.frame.id();
                    if id == HbCtl::def().id {
                        self.expect_controller = true;
                    } else if id == HbHost::def().id {
                        host_seen = true;
                    } else if super::is_host_command(id) {
                        self.host_frame(&r.frame);
                    }
                }
                Ok(Ok(_)) | Err(_) => {}
                Ok(Err(e)) => return Err(e.into()),
            }
        }
        if !self.expect_controller {
            tracing::warn!(
                "no controller heartbeat within {:?}: running without waiting for duty sets",
                self.cfg.wait_controller
            );
        }
        Ok(())
    }

    /// A lockstep wait timed out: take its time from the budget; once the budget is spent,
    /// stop waiting for the controller for the rest of the run (no heartbeat brings it back).
    fn spend_lockstep_budget(&mut self) {
        let Some(b) = self.cfg.lockstep_budget else {
            return;
        };
        let spent = self.cfg.lockstep_timeout * self.report.lockstep_timeouts as u32;
        if spent >= b && self.report.lockstep_gave_up_s.is_none() {
            tracing::warn!(
                t = self.plant.t,
                timeouts = self.report.lockstep_timeouts,
                "lockstep wait budget of {b:?} spent on missing duty sets: running on \
                 without waiting for the controller"
            );
            self.report.lockstep_gave_up_s = Some(self.plant.t);
            self.expect_controller = false;
        }
    }

    fn done(&self, k: u64) -> Option<&'static str> {
        if can_protocol::shell::stop_requested() {
            return Some("stop signal");
        }
        if self.shutdown {
            return Some("host shutdown");
        }
        if let Some(d) = self.cfg.duration {
            if k as f64 * self.cfg.profile.period() >= d - 1e-9 {
                return Some("duration reached");
            }
        }
        None
    }

    /// Pacing: wait until the host has acknowledged time `t`.
    async fn wait_for_host(&mut self, t: f64) -> anyhow::Result<()> {
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.host_ack < t - 1e-9 && !can_protocol::shell::stop_requested() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                tracing::warn!(t, "host stopped acknowledging for 30 s: pacing off");
                self.cfg.pace_host = false;
                return Ok(());
            }
            match tokio::time::timeout(left.min(Duration::from_millis(100)), self.bus.recv()).await
            {
                Ok(item) => {
                    self.handle(item?, self.cfg.compute_time);
                }
                Err(_) => continue,
            }
        }
        Ok(())
    }

    /// Whether integrating this period up to the earliest arrival of its duty set before
    /// that set is in gives what integrating it afterwards gives. Only frames handled while
    /// waiting could make a difference, and of what they do, only two things act on the
    /// physics from the period's start rather than from a later period or the set's arrival:
    /// the watchdog (a missing set latches the bridges off and zeroes the duties from the
    /// period's start) and a host reset (it re-enables applying duty sets). Neither can act
    /// when the bridges are on and one missing set would not trip the watchdog.
    fn ahead_is_exact(&self) -> bool {
        !self.bridges_latched_off
            && (!self.ever_duty || self.since_duty.saturating_add(1) < self.cfg.watchdog_periods)
    }

    /// The lockstep period loop. Period k's integration runs in two parts, split at
    /// `t_first`, the earliest simulated time its duty set can arrive (sensor frames' wire
    /// time, modelled compute time, the least wire time of a duty set; a fault's extra latency
    /// only delays it): the duty set in force until then is known when the sensor set goes
    /// out, so the plant integrates that part while the controller computes, and the rest
    /// once the set is in. Frames received meanwhile act at the period's start
    /// (`event_t`), as if nothing had been integrated yet.
    pub(super) async fn lockstep(&mut self) -> anyhow::Result<&'static str> {
        let period = self.cfg.profile.period();
        let mut k: u64 = 0;
        loop {
            if let Some(why) = self.done(k) {
                return Ok(why);
            }
            self.event_t = self.plant.t;
            if self.cfg.pace_host {
                self.wait_for_host(k as f64 * period).await?;
            }
            self.update_inputs();
            let reply_due = self.send_period(k).await?;
            self.raw_duty_frames = 0;
            self.reply_spoiled = false;
            let sets_before = self.report.duty_sets;
            let n_duty = self.codec.duty_frames();
            let wait = reply_due && self.expect_controller;
            let t_end = (k + 1) as f64 * period;
            // 1 ns below the bound: a set arriving at the bound itself would otherwise be
            // applied before the last (rounding-sized) step of the first part in one order and
            // after it in the other.
            let t_first =
                (self.arrival(self.cfg.compute_time, self.duty_wire_min, 0.0) - 1e-9).min(t_end);
            let ahead = wait && self.cfg.integrate_ahead && self.ahead_is_exact();
            if ahead {
                self.integrate(t_first);
                self.report.integrated_ahead += 1;
            } else if wait {
                self.report.integrated_after_reply += 1;
            }
            let deadline = Instant::now() + self.cfg.lockstep_timeout;
            // Wait for the reply if one is due (until a valid set completes, or the fault
            // layer spoiled all of it, or the timeout), then drain what is already there.
            loop {
                let waiting = wait
                    && self.report.duty_sets == sets_before
                    && !(self.reply_spoiled && self.raw_duty_frames >= n_duty);
                let item = if waiting {
                    let left = deadline.saturating_duration_since(Instant::now());
                    match tokio::time::timeout(left, self.bus.recv()).await {
                        Ok(r) => Some(r?),
                        Err(_) => None,
                    }
                } else {
                    self.bus.try_recv()?
                };
                let Some(item) = item else {
                    if waiting {
                        tracing::debug!(k, "lockstep timeout waiting for the duty set");
                        self.report.lockstep_timeouts += 1;
                        self.spend_lockstep_budget();
                        if self.bridges_latched_off {
                            // The watchdog already tripped and the controller is still
                            // silent: stop waiting for it (its heartbeat brings it back).
                            tracing::info!(k, "controller silent after the watchdog: running on");
                            self.expect_controller = false;
                        }
                    }
                    break;
                };
                // Arrival offset in lockstep: the modeled compute time.
                self.handle(item, self.cfg.compute_time);
                if can_protocol::shell::stop_requested() {
                    break;
                }
            }
            let got = self.report.duty_sets > sets_before;
            self.watchdog(got);
            k += 1;
            if !ahead {
                self.integrate(t_first);
            }
            let early = self.pending.iter().filter(|(t, _)| *t < t_first).count();
            if early > 0 {
                tracing::error!(k, early, "duty set arriving before its earliest arrival");
                self.report.arrivals_before_integrated += early as u64;
            }
            self.integrate(t_end);
            self.report.cycles = k;
        }
    }

    pub(super) async fn realtime(&mut self) -> anyhow::Result<&'static str> {
        let period = self.cfg.profile.period();
        let period_d = Duration::from_secs_f64(period);
        let start = Instant::now();
        // Constant memory however long the run (4 kHz: 14 million periods an hour).
        let mut jitters = can_protocol::rt::Histogram::new(period);
        let mut k: u64 = 0;
        loop {
            if let Some(why) = self.done(k) {
                // The same quantiles as the controller's latencies and `hil doctor`.
                self.report.jitter_p99_s = jitters.latency().p99;
                return Ok(why);
            }
            let ideal = start + period_d * (k as u32);
            let now = Instant::now();
            let jitter = now.saturating_duration_since(ideal).as_secs_f64();
            jitters.add(jitter);
            self.report.jitter_max_s = self.report.jitter_max_s.max(jitter);
            self.period_wall = now;
            self.event_t = self.plant.t;
            self.update_inputs();
            self.send_period(k).await?;
            self.raw_duty_frames = 0;
            self.reply_spoiled = false;
            let sets_before = self.report.duty_sets;
            let next = ideal + period_d;
            // Spin for the duty set, sleep once it is in, spin the last 100 µs.
            loop {
                let now = Instant::now();
                if now >= next {
                    break;
                }
                match self.bus.try_recv()? {
                    Some(item) => {
                        let offset = self.period_wall.elapsed().as_secs_f64();
                        self.handle(item, offset);
                    }
                    None => {
                        let left = next - now;
                        let settled = self.report.duty_sets > sets_before || self.reply_spoiled;
                        if settled && left > Duration::from_micros(150) {
                            std::thread::sleep(left - Duration::from_micros(100));
                        } else {
                            tokio::task::yield_now().await;
                        }
                    }
                }
            }
            let got = self.report.duty_sets > sets_before;
            self.watchdog(got);
            k += 1;
            self.integrate(k as f64 * period);
            self.report.cycles = k;
            if Instant::now() > next + period_d {
                self.report.overruns += 1;
            }
        }
    }

    pub(super) async fn finish(
        mut self,
        result: anyhow::Result<&'static str>,
    ) -> anyhow::Result<RunReport> {
        let end = match &result {
            Ok(why) => why.to_string(),
            Err(e) => format!("error: {e:#}"),
        };
        // Tell the bus we are stopping (best effort).
        self.shutdown = true;
        let c = self.bump(CNT_HB);
        let hb = HbPlant {
            state: PlantState::Stopping,
            cause: 0.0,
            uptime: self.plant.t,
        }
        .encode(c);
        let _ = self.bus.send(&hb).await;
        self.log_frame(self.log_time(self.plant.t), &hb);
        if let Some(log) = &mut self.log {
            log.flush().context("flushing the candump log")?;
        }
        let wall = self.wall_start.elapsed().as_secs_f64();
        let r = &mut self.report;
        r.sim_time_s = self.plant.t;
        r.wall_time_s = wall;
        r.real_time_factor = if wall > 0.0 { self.plant.t / wall } else { 0.0 };
        r.faults = self.faults.counts;
        r.faults.encoder_counts_missed = self.plant.encoder_counts_missed();
        r.touchdowns = self.plant.touchdowns;
        r.latency_mean_s = if r.duty_sets > 0 {
            self.latency_sum / r.duty_sets as f64
        } else {
            0.0
        };
        r.bus = self.bus.stats();
        r.state_digest = state_digest(&self.plant);
        r.end = end;
        // The report first: it is what a run interrupted before its cut still has to give.
        if let Some(p) = &self.cfg.report {
            std::fs::write(p, serde_json::to_string_pretty(&self.report)?)
                .with_context(|| format!("writing {}", p.display()))?;
        }
        if let Some(p) = &self.cfg.surface_out {
            if self.plant.board.is_some() {
                write_surface(&self.plant, p)?;
            } else {
                // Stopped before the cut began: there is no surface, which is not a failure
                // of the plant (the runner's surface checks report the missing surface).
                eprintln!(
                    "plant-emulator: no surface written to {}: the run ended ({}) before the cut began",
                    p.display(),
                    self.report.end
                );
            }
        }
        result?;
        Ok(self.report)
    }
}
