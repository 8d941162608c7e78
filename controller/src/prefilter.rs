//! Harmonic prefilter: the loop's reference-to-tool response identified per harmonic of the
//! trajectory and inverted (issue 11 item 1; the paper's outlook §5: "Fourier analysis … a
//! systematic method" for the lag and the overshoot).
//!
//! The trajectory y_d(p) repeats with the angle p (from the start of window 1) at a period
//! 2π/m: m = N for the shapes that oscillate N times a revolution, m = the number of edges for
//! the windowed one. Its harmonics are the orders k·m of the rotation, k = 1, 2, …. Whatever
//! the loop does to a reference (estimator, imposed dynamics, lead, current loop, bus delays,
//! the bridges' voltage limit), in periodic steady state each harmonic of the tool-plane
//! position is the reference's harmonic times a complex response T_k:
//! Y_k = T_k (Y_d,k − C_k), where C_k is the correction the trajectory subtracts.
//!
//! Identification, one revolution of tracking at full amplitude without cutting: the
//! controller's own tool-plane estimate and the ideal reference are expanded over that
//! revolution (orders k·m only, so the per-revolution runout and unbalance at the low orders
//! are orthogonal to it and drop out), T̂_k = Y_k / (Y_d,k − C_k), and the correction becomes
//! C_k = Y_d,k (1 − 1/T̂_k): then T_k (Y_d,k − C_k) = Y_d,k wherever T̂_k = T_k. Each further
//! identified revolution repeats this with the correction in place (a Newton step on the
//! describing function where the bridges saturate). After `revolutions` the correction is
//! frozen: it is a prefilter, not a learner, and does not follow the cutting force.
//!
//! Nothing here is tuned per operating point: the response is measured at the operating
//! point the machine runs. A harmonic is corrected only where its identified response is
//! credible (see [`PrefilterConfig`]); elsewhere the reference is left as it is.

use crate::learning::{Fourier, FourierAccumulator};
use std::f64::consts::TAU;

/// Lowest order of the rotation identified: orders 1..4 carry the probe-target runout and
/// the unbalance (docs/architecture.md §6), which are not the loop's response.
pub const MIN_ORDER: u32 = 5;

/// Prefilter configuration (`[prefilter]` in controller.toml).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PrefilterConfig {
    /// Revolutions identified (each one updates the correction), then frozen.
    pub revolutions: u32,
    /// Highest frequency corrected, Hz, while the bridges stay linear …
    pub max_frequency: f64,
    /// … and while more than `saturation_share` of the identified duty samples are at their limit,
    /// Hz: the harmonics far above the fundamental are then not the linear response the
    /// inverse assumes (measured: correcting them up to 1.5 kHz at the paper point, whose
    /// acceleration steps saturate 1 % of the duties, cost 16 µs of lag).
    pub saturated_frequency: f64,
    /// Share of the duty samples at their limit (all coils, the definition of the runner's
    /// `duty_saturated_pct`) above which `saturated_frequency` applies.
    pub saturation_share: f64,
    /// A harmonic is corrected only when its amplitude in the ideal reference is at least
    /// this share of the largest one (below it the identified ratio is mostly noise).
    pub min_share: f64,
    /// A harmonic is corrected only when 1/max_gain ≤ |T̂_k| ≤ max_gain …
    pub max_gain: f64,
    /// … and |arg T̂_k| ≤ this, rad.
    pub max_phase: f64,
}

impl Default for PrefilterConfig {
    /// The defaults of `[prefilter]` in controller/controller.toml.
    fn default() -> Self {
        PrefilterConfig {
            revolutions: 3,
            max_frequency: 1500.0,
            saturated_frequency: 400.0,
            saturation_share: 0.005,
            min_share: 0.001,
            max_gain: 2.0,
            max_phase: 60f64.to_radians(),
        }
    }
}

/// A correction in the orders k·m of the rotation: a Fourier series in ψ = m p.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Harmonics {
    /// The trajectory's fundamental order m (0: no correction).
    pub step: u32,
    /// The series in ψ = m p, m.
    pub series: Fourier,
}

impl Harmonics {
    /// Value and first and second derivative with respect to p.
    #[inline]
    pub fn eval(&self, p: f64) -> (f64, f64, f64) {
        if self.step == 0 || self.series.orders() == 0 {
            return (0.0, 0.0, 0.0);
        }
        let m = f64::from(self.step);
        let (c, dc, ddc) = self.series.eval(m * p);
        (c, m * dc, m * m * ddc)
    }
}

/// One identified harmonic: order of the rotation, response T̂ and whether it is corrected.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Response {
    /// Order of the rotation (k·m).
    pub order: u32,
    /// Frequency at the identification speed, Hz.
    pub frequency: f64,
    /// |T̂|.
    pub gain: f64,
    /// arg T̂, rad (positive: the tool leads the reference).
    pub phase: f64,
    /// Whether this harmonic is corrected.
    pub corrected: bool,
}

/// The identification and its frozen correction.
#[derive(Clone, Debug)]
pub struct Prefilter {
    /// Configuration.
    pub config: PrefilterConfig,
    /// The correction the trajectory subtracts.
    pub correction: Harmonics,
    /// Revolutions identified so far.
    pub revolutions: u32,
    /// The response identified in the last revolution.
    pub response: Vec<Response>,
    /// The frequency limit that revolution used, Hz (`max_frequency` or, the bridges
    /// saturating, `saturated_frequency`).
    pub limit: f64,
    /// The share of that revolution's duty samples at their limit.
    pub saturated_share: f64,
    cycles: u32,
    saturated: u32,
    ideal: FourierAccumulator,
    output: FourierAccumulator,
    last_p: Option<f64>,
}

/// x = a cos kψ + b sin kψ as the phasor a − jb (x = Re{X e^{jkψ}}).
#[inline]
pub(crate) fn phasor(a: f64, b: f64) -> (f64, f64) {
    (a, -b)
}

/// The complex product x·y of (re, im) pairs.
#[inline]
pub(crate) fn mul(x: (f64, f64), y: (f64, f64)) -> (f64, f64) {
    (x.0 * y.0 - x.1 * y.1, x.0 * y.1 + x.1 * y.0)
}

#[inline]
fn div(x: (f64, f64), y: (f64, f64)) -> Option<(f64, f64)> {
    let d = y.0 * y.0 + y.1 * y.1;
    (d > 0.0).then(|| ((x.0 * y.0 + x.1 * y.1) / d, (x.1 * y.0 - x.0 * y.1) / d))
}

impl Prefilter {
    /// A prefilter with nothing identified yet.
    pub fn new(config: PrefilterConfig) -> Prefilter {
        Prefilter {
            config,
            correction: Harmonics::default(),
            revolutions: 0,
            response: Vec::new(),
            limit: config.max_frequency,
            saturated_share: 0.0,
            cycles: 0,
            saturated: 0,
            ideal: FourierAccumulator::new(0),
            output: FourierAccumulator::new(0),
            last_p: None,
        }
    }

    /// True once the correction is frozen.
    pub fn done(&self) -> bool {
        self.revolutions >= self.config.revolutions
    }

    /// A break in the samples (not tracking at full amplitude, or a cut announced): the
    /// revolution under way is dropped; the next sample starts a new one.
    pub fn interrupt(&mut self) {
        self.last_p = None;
        (self.cycles, self.saturated) = (0, 0);
        if self.ideal.orders() > 0 {
            let n = self.ideal.orders();
            self.ideal = FourierAccumulator::new(n);
            self.output = FourierAccumulator::new(n);
        }
    }

    /// Forget everything (a new tracking phase: the speed or the geometry may differ).
    pub fn reset(&mut self) {
        *self = Prefilter::new(self.config);
    }

    /// One sample of tracking at full amplitude without cutting: the trajectory angle p (from
    /// the start of window 1), the speed ω, the trajectory's fundamental order m, the ideal
    /// reference y_d(p), the tool-plane position the probes measure, and how many of the
    /// last cycle's duties were at their limit (of `spindle::COILS`). Returns true when a revolution completed and the
    /// correction changed.
    pub fn sample(
        &mut self,
        p: f64,
        omega: f64,
        step: u32,
        ideal: f64,
        tool: f64,
        saturated: u32,
    ) -> bool {
        if self.done() || step == 0 {
            return false;
        }
        let dp = crate::learning::angle_step(&mut self.last_p, p);
        let m = f64::from(step);
        if self.ideal.orders() == 0 {
            let orders = ((self.config.max_frequency * TAU / omega.max(1e-3) / m).floor() as usize)
                .clamp(1, 400);
            self.ideal = FourierAccumulator::new(orders);
            self.output = FourierAccumulator::new(orders);
            self.correction = Harmonics {
                step,
                series: Fourier::zeros(orders),
            };
        }
        self.cycles += spindle::COILS as u32;
        self.saturated += saturated;
        self.ideal.add(m * p, m * dp, ideal);
        self.output.add(m * p, m * dp, tool);
        // One revolution of p is m periods of ψ.
        if self.ideal.angle() < m * TAU {
            return false;
        }
        let (yd, y) = (self.ideal.take(), self.output.take());
        let share = f64::from(self.saturated) / f64::from(self.cycles.max(1));
        self.saturated_share = share;
        self.limit = if share > self.config.saturation_share {
            self.config.saturated_frequency
        } else {
            self.config.max_frequency
        };
        (self.cycles, self.saturated) = (0, 0);
        self.update(&yd, &y, omega, step);
        self.revolutions += 1;
        true
    }

    /// The identification of one revolution: T̂_k and the new correction.
    fn update(&mut self, yd: &Fourier, y: &Fourier, omega: f64, step: u32) {
        let c = &mut self.correction.series;
        let largest = (0..yd.orders())
            .map(|k| yd.a[k].hypot(yd.b[k]))
            .fold(0.0, f64::max);
        self.response.clear();
        for k in 0..yd.orders() {
            let order = (k as u32 + 1) * step;
            let d = phasor(yd.a[k], yd.b[k]);
            let applied = (d.0 - c.a[k], d.1 + c.b[k]);
            let out = phasor(y.a[k], y.b[k]);
            let Some(t) = div(out, applied) else {
                continue;
            };
            let (gain, phase) = (t.0.hypot(t.1), t.1.atan2(t.0));
            let frequency = f64::from(order) * omega / TAU;
            let credible = order >= MIN_ORDER
                && frequency <= self.limit
                && d.0.hypot(d.1) >= self.config.min_share * largest
                && gain <= self.config.max_gain
                && gain * self.config.max_gain >= 1.0
                && phase.abs() <= self.config.max_phase;
            // C = Y_d (1 − 1/T̂) where credible; elsewhere no correction (so the flag and the
            // correction agree, also when a harmonic stops being credible).
            let cc = if credible {
                let inv = div((1.0, 0.0), t).unwrap_or((1.0, 0.0));
                mul(d, (1.0 - inv.0, -inv.1))
            } else {
                (0.0, 0.0)
            };
            c.a[k] = cc.0;
            c.b[k] = -cc.1;
            self.response.push(Response {
                order,
                frequency,
                gain,
                phase,
                corrected: credible,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A linear loop with a known response per harmonic, fed by the trajectory minus the
    /// correction: the identification must find it and the corrected output must equal the
    /// ideal.
    #[test]
    fn the_prefilter_inverts_a_known_response_in_one_revolution() {
        let (omega, dt, m) = (10.47, 250e-6, 50u32);
        // Ideal: harmonics 1 and 3 of ψ = m p (what the paper's shape has).
        let yd = |p: f64| {
            let psi = f64::from(m) * p;
            15e-6 * psi.cos() + 0.6e-6 * (3.0 * psi).sin()
        };
        // The loop: harmonic 1 gain 0.88, lead 3.5°; harmonic 3 gain 1.1, lag 10°.
        let t = [
            (0.88, 3.5f64.to_radians()),
            (1.0, 0.0),
            (1.1, -10f64.to_radians()),
        ];
        let out = |p: f64, c: &Harmonics| {
            let psi = f64::from(m) * p;
            let mut y = 0.0;
            for (k, (g, ph)) in t.iter().enumerate() {
                let kk = (k + 1) as f64;
                // Component of (y_d − c) at harmonic k, shifted by the response.
                let (ca, cb) = if c.series.orders() > k {
                    (c.series.a[k], c.series.b[k])
                } else {
                    (0.0, 0.0)
                };
                let (a, b) = match k {
                    0 => (15e-6 - ca, -cb),
                    2 => (-ca, 0.6e-6 - cb),
                    _ => (-ca, -cb),
                };
                y += g * (a * (kk * psi + ph).cos() + b * (kk * psi + ph).sin());
            }
            y
        };
        let mut f = Prefilter::new(PrefilterConfig::default());
        let mut p: f64 = 0.2;
        let mut revs = 0;
        while !f.done() {
            let y = out(p, &f.correction);
            if f.sample(p.rem_euclid(TAU), omega, m, yd(p), y, 0) {
                revs += 1;
                if revs == 1 {
                    let at = |order: u32| {
                        *f.response
                            .iter()
                            .find(|r| r.order == order)
                            .unwrap_or_else(|| panic!("order {order} not identified"))
                    };
                    let (h1, h3) = (at(50), at(150));
                    assert!((h1.gain - 0.88).abs() < 1e-3, "{h1:?}");
                    assert!((h1.phase - 3.5f64.to_radians()).abs() < 1e-3, "{h1:?}");
                    assert!((h3.gain - 1.1).abs() < 1e-2 && h3.corrected, "{h3:?}");
                    // Harmonic 2 is absent from the reference: not corrected, if identified.
                    assert!(f.response.iter().all(|r| r.order != 100 || !r.corrected));
                }
            }
            p += omega * dt;
        }
        assert_eq!(revs, PrefilterConfig::default().revolutions);
        // With the correction in place the output is the ideal to the accumulation's
        // discretisation (250 µs steps over one revolution).
        let worst = (0..1000)
            .map(|i| {
                let p = TAU * f64::from(i) / 1000.0;
                (out(p, &f.correction) - yd(p)).abs()
            })
            .fold(0.0, f64::max);
        assert!(worst < 0.05e-6, "{worst}");
        // Frozen after the configured revolutions.
        assert!(f.done());
        assert!(!f.sample(0.1, omega, m, 0.0, 0.0, 0));
    }

    #[test]
    fn harmonics_eval_scales_the_derivatives_by_the_order() {
        let mut s = Fourier::zeros(2);
        s.a[0] = 1.0;
        s.b[1] = 0.5;
        let h = Harmonics { step: 4, series: s };
        let p = 0.3;
        let (y, dy, ddy) = h.eval(p);
        let e = 1e-6;
        assert!((y - ((4.0 * p).cos() + 0.5 * (8.0 * p).sin())).abs() < 1e-12);
        assert!((dy - (h.eval(p + e).0 - h.eval(p - e).0) / (2.0 * e)).abs() < 1e-5);
        assert!((ddy - (h.eval(p + e).1 - h.eval(p - e).1) / (2.0 * e)).abs() < 1e-4);
        assert_eq!(Harmonics::default().eval(p), (0.0, 0.0, 0.0));
    }
}
