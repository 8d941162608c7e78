//! The simulated machine over time: integration in fixed substeps, sensors (probes with
//! runout, filter, noise, quantisation, range; current sensors; encoder), the workpiece,
//! touchdown counting. No I/O and no clock: the process drives it period by period.

use crate::model::{current_index, rk4_step, Forces, Inputs, Model, NX};
use crate::rng::Rng;
use crate::workpiece::{Board, CutForce};
use can_protocol::bench::{DutySet, SensorSet, PROBES};
use spindle::{Spindle, COILS};
use std::f64::consts::TAU;

/// Default largest integration substep, s (from the convergence study in the tests).
pub const DEFAULT_SUBSTEP: f64 = 25e-6;

/// Free flight that separates two touchdowns, s.
pub const TOUCHDOWN_GAP: f64 = 0.05;

/// Sensor faults in force at a sample (set by the fault layer).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SensorFaults {
    /// Probe output frozen at a value, m.
    pub stuck: [Option<f64>; PROBES],
    /// Probe dead: its driver output sits at the negative rail (out of range).
    pub dead: [bool; PROBES],
    /// Extra white noise, m rms.
    pub extra_noise: [f64; PROBES],
    /// Offset, m.
    pub offset: [f64; PROBES],
    /// Probe saturates at ± this value, m.
    pub saturate: [Option<f64>; PROBES],
    /// Probability that an encoder count is missed.
    pub encoder_miss: f64,
}

/// The plant: model, state, sensors and workpiece.
#[derive(Clone, Debug)]
pub struct Plant {
    /// The model (true spindle).
    pub model: Model,
    /// State.
    pub x: [f64; NX],
    /// Simulated time, s.
    pub t: f64,
    /// The board being cut, if any.
    pub board: Option<Board>,
    /// Inputs in force.
    pub inputs: Inputs,
    /// Largest substep, s.
    pub substep: f64,
    /// Touchdowns counted: contact onsets after free flight from the start of the run (set
    /// by [`Plant::set_state`]) or after at least [`TOUCHDOWN_GAP`] without contact (the
    /// bounces of one landing, or the first instants of a lift-off, are one contact).
    pub touchdowns: u32,
    /// Stepped-sine excitation added to the probe signals (ISO 14839-3 sensitivity).
    pub sweep: Option<crate::sweep::Sweep>,
    filt: [f64; PROBES],
    rng: Rng,
    in_contact: bool,
    last_contact_end: Option<f64>,
    enc_lost: i64,
    enc_missed: u64,
    enc_prev: i64,
    tips: Vec<(f64, f64)>,
}

impl Plant {
    /// A plant of spindle `s` with the rotor resting on its backup bearings; `seed` drives
    /// every random draw (noise, faults).
    pub fn new(s: &Spindle, seed: u64) -> Plant {
        let model = Model::new(s);
        let x = model.resting();
        let mut p = Plant {
            inputs: Inputs::idle(s),
            x,
            t: 0.0,
            board: None,
            substep: DEFAULT_SUBSTEP,
            touchdowns: 0,
            sweep: None,
            filt: [0.0; PROBES],
            rng: Rng::new(seed),
            in_contact: true,
            last_contact_end: Some(0.0),
            enc_lost: 0,
            enc_missed: 0,
            enc_prev: 0,
            tips: vec![(0.0, 0.0); s.tool.edges as usize],
            model,
        };
        p.filt = p.probe_targets();
        p.enc_prev = p.encoder_total();
        p
    }

    /// Replace the state (tests, scenarios starting mid-air): sensor filters and the encoder
    /// restart from it.
    pub fn set_state(&mut self, x: [f64; NX]) {
        self.x = x;
        self.filt = self.probe_targets();
        self.enc_prev = self.encoder_total();
        self.in_contact = self.model.contacts(&self.x).iter().any(|&c| c);
        self.last_contact_end = self.in_contact.then_some(self.t);
    }

    /// Start feeding a board under the tool at `feed` m/s from now.
    pub fn start_cut(&mut self, feed: f64) {
        let board = Board::new(&self.model.spindle, feed, self.t);
        self.board = Some(board);
        let mut tips = std::mem::take(&mut self.tips);
        self.tip_positions_into(&mut tips);
        self.tips = tips;
    }

    /// Stop cutting (the board is kept for its surface).
    pub fn stop_feed(&mut self) {
        if let Some(b) = &mut self.board {
            // Freeze the board where it is: its u of the tool centre stays.
            b.u0 += b.feed * (self.t - b.t0);
            b.t0 = self.t;
            b.feed = 0.0;
        }
    }

    /// Tip positions (u on the board, y) of every edge now, into `out`.
    fn tip_positions_into(&self, out: &mut [(f64, f64)]) {
        let Some(b) = &self.board else {
            return;
        };
        let p = Model::pose(&self.x);
        let (yc, zc) = p.at(self.model.spindle.layout.tool);
        let r = self.model.edges.radius();
        for (o, (s, c)) in out.iter_mut().zip(self.model.edges.directions(self.x[10])) {
            *o = (b.u_of(zc + r * s, self.t), yc + r * c);
        }
    }

    /// True probe displacements (before filter and noise) including runout and bias, m.
    fn probe_targets(&self) -> [f64; PROBES] {
        let s = &self.model.spindle;
        let p = Model::pose(&self.x);
        let (yf, zf) = p.at(s.layout.front_sensor);
        let (yr, zr) = p.at(s.layout.rear_sensor);
        let mut v = [yf, zf, yr, zr, p.x];
        self.model.add_runout(self.x[10], &mut v);
        for (k, b) in s.sensors.bias.iter().enumerate() {
            v[k] += b;
        }
        v
    }

    fn encoder_total(&self) -> i64 {
        (self.x[10] / TAU * f64::from(self.model.spindle.sensors.encoder_counts)).floor() as i64
    }

    /// Integrate `dt` seconds with the inputs in force, in equal substeps no longer than
    /// `self.substep`.
    pub fn advance(&mut self, dt: f64) {
        if dt <= 0.0 {
            return;
        }
        let n = (dt / self.substep - 1e-9).ceil().max(1.0) as usize;
        let h = dt / n as f64;
        let tau = 1.0 / (TAU * self.model.spindle.sensors.bandwidth);
        let a = 1.0 - (-h / tau).exp();
        let mut f = Forces::default();
        for _ in 0..n {
            let before = self.x;
            self.inputs.cut = self.cut_force();
            rk4_step(&self.model, self.t, &mut self.x, h, &self.inputs, &mut f);
            self.t += h;
            for c in 0..COILS {
                let k = current_index(c);
                if self.inputs.coil_open[c] {
                    self.x[k] = 0.0;
                } else if !self.inputs.bridge_on[c] && before[k] * self.x[k] < 0.0 {
                    // Freewheeling stops at zero current: the diodes block.
                    self.x[k] = 0.0;
                }
            }
            let target = self.probe_targets();
            for (f, t) in self.filt.iter_mut().zip(target) {
                *f += a * (t - *f);
            }
            if self.board.is_some() {
                let mut now = [(0.0, 0.0); 15];
                let n = self.tips.len();
                self.tip_positions_into(&mut now[..n]);
                if let Some(b) = &mut self.board {
                    for (p0, p1) in self.tips.iter().zip(&now[..n]) {
                        b.carve(*p0, *p1);
                    }
                }
                self.tips.copy_from_slice(&now[..n]);
            }
            let contact = self.model.contacts(&self.x).iter().any(|&c| c);
            if contact && !self.in_contact {
                match self.last_contact_end {
                    Some(end) if self.t - end < TOUCHDOWN_GAP => {}
                    _ => self.touchdowns += 1,
                }
            }
            if !contact && self.in_contact {
                self.last_contact_end = Some(self.t);
            }
            self.in_contact = contact;
        }
    }

    /// Integrate to `t_end`, applying each duty set of `arrivals` (time, set) that arrives
    /// by then at its time (if `apply`; the drive ignores them with its bridges off); those
    /// are removed, later ones stay. `t` ends exactly at `t_end`.
    pub fn run_period(&mut self, t_end: f64, arrivals: &mut Vec<(f64, DutySet)>, apply: bool) {
        arrivals.sort_by(|a, b| a.0.total_cmp(&b.0));
        let due = arrivals.partition_point(|a| a.0 <= t_end);
        for (ta, set) in arrivals.drain(..due) {
            self.advance(ta - self.t);
            if apply {
                self.inputs.duty = set.duties;
            }
        }
        self.advance(t_end - self.t);
        // Hold exact period boundaries despite rounding.
        self.t = t_end;
    }

    /// Sample every sensor at the current time.
    pub fn sample(&mut self, faults: &SensorFaults) -> SensorSet {
        let excitation = match self.sweep.as_mut() {
            Some(sw) => sw.values(self.t),
            None => [0.0; PROBES],
        };
        let s = &self.model.spindle;
        let sens = &s.sensors;
        let mut out = SensorSet {
            valid: true,
            ..SensorSet::default()
        };
        for (k, ex) in excitation.iter().enumerate() {
            let mut v = self.filt[k] + faults.offset[k] + ex;
            let noise = (sens.noise_rms.powi(2) + faults.extra_noise[k].powi(2)).sqrt();
            if noise > 0.0 {
                v += noise * self.rng.normal();
            }
            if let Some(held) = faults.stuck[k] {
                v = held;
            }
            if faults.dead[k] {
                v = -sens.range * 1.05;
            }
            if let Some(sat) = faults.saturate[k] {
                v = v.clamp(-sat, sat);
            }
            if v.abs() > sens.range {
                out.valid = false;
                v = v.clamp(-sens.range, sens.range);
            }
            out.positions[k] = (v / sens.resolution).round() * sens.resolution;
        }
        // Encoder: counts since the last sample, some possibly missed.
        let total = self.encoder_total();
        let passed = total - self.enc_prev;
        if faults.encoder_miss > 0.0 {
            for _ in 0..passed.unsigned_abs().min(1_000_000) {
                if self.rng.chance(faults.encoder_miss) {
                    self.enc_lost += passed.signum();
                    self.enc_missed += 1;
                }
            }
        }
        let n = i64::from(sens.encoder_counts);
        out.encoder_index = total.div_euclid(n) != self.enc_prev.div_euclid(n);
        self.enc_prev = total;
        out.encoder_count = (total - self.enc_lost).rem_euclid(n) as u16;
        // Currents (with the PWM ripple at an asynchronous sampling instant if modelled).
        let d = &s.drive;
        for c in 0..COILS {
            let mut i = self.x[current_index(c)];
            if sens.current_noise_rms > 0.0 {
                i += sens.current_noise_rms * self.rng.normal();
            }
            if d.ripple && self.inputs.bridge_on[c] && !self.inputs.coil_open[c] {
                let duty = self.inputs.duty[c].clamp(-1.0, 1.0);
                let kind = spindle::Magnets::kind(c);
                let g = self.model.magnets.gaps(&Model::pose(&self.x))[c];
                let l = self.model.magnets.inductance(kind, g);
                let ripple_pp =
                    self.inputs.dc_link * (1.0 - duty * duty) / (2.0 * l * d.pwm_frequency);
                // Triangle wave at a uniformly random phase.
                let ph = self.rng.uniform();
                let tri = if ph < 0.5 {
                    4.0 * ph - 1.0
                } else {
                    3.0 - 4.0 * ph
                };
                i += 0.5 * ripple_pp * tri;
            }
            out.currents[c] = i;
        }
        out
    }

    /// Cutting force of the board on the tool at the current state (zero without a board).
    pub fn cut_force(&self) -> CutForce {
        match &self.board {
            None => CutForce::default(),
            Some(b) => {
                let (yt, zt) = self.tool_centre();
                b.force(&self.model.edges, self.t, self.x[10], self.x[11], yt, zt)
            }
        }
    }

    /// Encoder counts the encoder-missing-counts fault swallowed so far.
    pub fn encoder_counts_missed(&self) -> u64 {
        self.enc_missed
    }

    /// Current probe readings after the probe filter, before noise and faults, m.
    pub fn filtered_probes(&self) -> [f64; PROBES] {
        self.filt
    }

    /// Forces at the current state and inputs.
    pub fn forces(&self) -> Forces {
        let mut f = Forces::default();
        let mut inp = self.inputs;
        inp.cut = self.cut_force();
        self.model.derivative(self.t, &self.x, &inp, &mut f);
        f
    }

    /// True tool-centre position (y, z), m.
    pub fn tool_centre(&self) -> (f64, f64) {
        Model::pose(&self.x).at(self.model.spindle.layout.tool)
    }

    /// Coil currents, A.
    pub fn currents(&self) -> [f64; COILS] {
        let mut i = [0.0; COILS];
        for (c, v) in i.iter_mut().enumerate() {
            *v = self.x[current_index(c)];
        }
        i
    }
}
