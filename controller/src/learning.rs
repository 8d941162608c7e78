//! Learning compensation of the periodic error over the encoder angle (the paper's outlook
//! §5: "Fourier analysis … for a further reduction of the tracking error"), in two parts:
//!
//! 1. **Runout identification** (hover, constant speed, before tracking). Probe-target
//!    runout r(φ) is in the measurement, not in the motion. The extended-state observers
//!    follow the measurement y = x + r, and their known input is the acceleration of the
//!    *measured* currents at the *estimated* pose, so in periodic steady state their
//!    disturbance estimate is d̂ = r̈ − K r (+ true disturbances), K = ∂a/∂q the negative
//!    stiffness of the bearings at the operating point. Per harmonic k of the rotation,
//!    D_k = −((kΩ)² I + K) R_k, so R_k = −((kΩ)² I + K)⁻¹ D_k. Hover has no periodic force
//!    but the unbalance (m e Ω², 0.01 N at 100 rpm against K r ≈ 1 N), so the identified
//!    series is runout, which the estimator then subtracts from every measurement: the
//!    controller regulates the rotor, not the target's shape.
//! 2. **Repetitive learning** of the tool-plane error (tracking, every revolution). The
//!    error of the runout-free tool-plane y against the ideal trajectory is expanded in the
//!    harmonics kΩ up to a frequency limit; each revolution the correction series moves by
//!    `gain` times the error series (c ← (1 − leak) c + γ E) and is subtracted from the
//!    reference with its exact angle derivatives (velocity ω c′, acceleration ω² c″). With
//!    the flatness feedforward the reference-to-position response is ≈ 1 below the limit,
//!    so the iteration converges (|1 − γ T| < 1 wherever the phase of T is within ±90°).
//!    This learns what repeats with the rotation: the cutting force of each pass, the
//!    trajectory's residual lag and overshoot.
//!
//! With `separate_runout = false` step 1 is skipped and step 2 learns the *measured*
//! error, so the runout is written into the motion (and the surface): the comparison case.

use nalgebra::{Matrix4, Vector4};
use std::f64::consts::TAU;

/// Learning configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LearningConfig {
    /// Learn the tracking error into the reference (false: only the runout identification,
    /// for the harmonic prefilter).
    pub learn: bool,
    /// Identify the runout (orders 1..=`runout_orders`) and subtract it.
    pub separate_runout: bool,
    /// Highest runout order identified.
    pub runout_orders: u32,
    /// Revolutions averaged for the identification.
    pub runout_revolutions: u32,
    /// Largest credible runout amplitude at a probe, m: an identification above it is
    /// rejected (a periodic *force* in hover, e.g. a large unbalance at speed, looks like
    /// runout to the identification) and nothing is subtracted.
    pub max_runout: f64,
    /// Highest frequency learned, Hz (harmonics kΩ ≤ this).
    pub max_frequency: f64,
    /// Learning gain per revolution.
    pub gain: f64,
    /// Leak per revolution (robustness against what does not repeat).
    pub leak: f64,
}

impl Default for LearningConfig {
    /// The defaults of `[learning]` in controller/controller.toml.
    fn default() -> Self {
        LearningConfig {
            learn: true,
            separate_runout: true,
            runout_orders: 4,
            runout_revolutions: 2,
            max_runout: 20e-6,
            max_frequency: 250.0,
            gain: 0.5,
            leak: 0.0,
        }
    }
}

/// The angle increment from the `last` sample to `phi` (wrap-aware, in [−π, π); 0 for the
/// first sample), and `phi` kept as the last one: the weight of a sample in a
/// [`FourierAccumulator`] over whole revolutions.
pub(crate) fn angle_step(last: &mut Option<f64>, phi: f64) -> f64 {
    let d = match *last {
        Some(p) => (phi - p + TAU / 2.0).rem_euclid(TAU) - TAU / 2.0,
        None => 0.0,
    };
    *last = Some(phi);
    d
}

/// A real Fourier series in the angle: Σ a_k cos kφ + b_k sin kφ, k = 1..=n.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Fourier {
    /// Cosine coefficients (index k − 1).
    pub a: Vec<f64>,
    /// Sine coefficients.
    pub b: Vec<f64>,
}

impl Fourier {
    /// A zero series of `n` orders.
    pub fn zeros(n: usize) -> Fourier {
        Fourier {
            a: vec![0.0; n],
            b: vec![0.0; n],
        }
    }

    /// Number of orders.
    pub fn orders(&self) -> usize {
        self.a.len()
    }

    /// Value and first and second derivative with respect to φ.
    #[inline]
    pub fn eval(&self, phi: f64) -> (f64, f64, f64) {
        let (s1, c1) = phi.sin_cos();
        let (mut s, mut c) = (s1, c1);
        let (mut y, mut dy, mut ddy) = (0.0, 0.0, 0.0);
        for (k, (a, b)) in self.a.iter().zip(&self.b).enumerate() {
            let kf = (k + 1) as f64;
            let v = a * c + b * s;
            y += v;
            dy += kf * (b * c - a * s);
            ddy -= kf * kf * v;
            // cos/sin of (k+2)φ by the angle-addition recurrence.
            let cn = c * c1 - s * s1;
            s = s * c1 + c * s1;
            c = cn;
        }
        (y, dy, ddy)
    }
}

/// Accumulates the Fourier coefficients of a signal over whole revolutions of the angle.
#[derive(Clone, Debug, PartialEq)]
pub struct FourierAccumulator {
    sum: Fourier,
    angle: f64,
}

impl FourierAccumulator {
    /// For `n` orders.
    pub fn new(n: usize) -> FourierAccumulator {
        FourierAccumulator {
            sum: Fourier::zeros(n),
            angle: 0.0,
        }
    }

    /// Add sample x at angle φ covering the angle increment dφ.
    #[inline]
    pub fn add(&mut self, phi: f64, dphi: f64, x: f64) {
        let (s1, c1) = phi.sin_cos();
        let (mut s, mut c) = (s1, c1);
        let w = x * dphi;
        for (a, b) in self.sum.a.iter_mut().zip(self.sum.b.iter_mut()) {
            *a += w * c;
            *b += w * s;
            let cn = c * c1 - s * s1;
            s = s * c1 + c * s1;
            c = cn;
        }
        self.angle += dphi;
    }

    /// Number of orders accumulated.
    pub fn orders(&self) -> usize {
        self.sum.orders()
    }

    /// Angle covered, rad.
    pub fn angle(&self) -> f64 {
        self.angle
    }

    /// The coefficients (a_k = (1/π)∫x cos kφ dφ per revolution) and a fresh start.
    pub fn take(&mut self) -> Fourier {
        let n = self.sum.orders();
        let scale = if self.angle > 0.0 {
            2.0 / self.angle
        } else {
            0.0
        };
        let mut f = std::mem::replace(&mut self.sum, Fourier::zeros(n));
        for v in f.a.iter_mut().chain(f.b.iter_mut()) {
            *v *= scale;
        }
        self.angle = 0.0;
        f
    }
}

/// Identified runout of the four radial flat outputs (y, z, ψ, θ).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Runout {
    /// One series per axis (y, z, ψ, θ), m or rad.
    pub axes: [Fourier; 4],
}

impl Runout {
    /// Runout of the axes at angle φ.
    #[inline]
    pub fn at(&self, phi: f64) -> [f64; 4] {
        std::array::from_fn(|k| self.axes[k].eval(phi).0)
    }

    /// From the disturbance-estimate series of the axes, the spin speed Ω and the stiffness
    /// matrix K = ∂a/∂q (rows and columns y, z, ψ, θ): R_k = −((kΩ)² I + K)⁻¹ D_k.
    pub fn from_disturbance(d: &[Fourier; 4], omega: f64, k: &Matrix4<f64>) -> Option<Runout> {
        let n = d[0].orders();
        let mut r: [Fourier; 4] = std::array::from_fn(|_| Fourier::zeros(n));
        for order in 0..n {
            let w2 = (omega * (order + 1) as f64).powi(2);
            let m = Matrix4::identity() * w2 + k;
            let inv = m.try_inverse()?;
            let da = Vector4::from_fn(|i, _| d[i].a[order]);
            let db = Vector4::from_fn(|i, _| d[i].b[order]);
            let (ra, rb) = (-(inv * da), -(inv * db));
            for i in 0..4 {
                r[i].a[order] = ra[i];
                r[i].b[order] = rb[i];
            }
        }
        Some(Runout { axes: r })
    }
}

/// Where the learner is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Waiting for hover at a constant speed.
    Waiting,
    /// Identifying the runout.
    Identifying,
    /// Runout known (or not separated); learning whenever tracking.
    Ready,
}

/// The learning compensator.
#[derive(Clone, Debug)]
pub struct Learner {
    /// Configuration.
    pub config: LearningConfig,
    /// Phase.
    pub phase: Phase,
    /// The identified runout (empty until identified, or when not separated).
    pub runout: Runout,
    /// The largest probe amplitude of a rejected runout identification, m (None: accepted
    /// or not identified).
    pub runout_rejected: Option<f64>,
    /// The learned correction of the y reference (subtracted), m.
    pub correction: Fourier,
    /// Revolutions learned.
    pub revolutions: u32,
    ident: [FourierAccumulator; 4],
    ident_currents: [f64; 8],
    ident_samples: u64,
    ident_omega: f64,
    error: FourierAccumulator,
    last_phi: Option<f64>,
    settle: f64,
    /// T̂⁻¹ per order of the rotation (order, phasor), where the loop's response is known.
    inverse: Vec<(u32, (f64, f64))>,
}

impl Learner {
    /// A learner; the learned orders follow from the frequency limit at the speed in use
    /// (fixed when learning starts).
    pub fn new(config: LearningConfig) -> Learner {
        let r = config.runout_orders.max(1) as usize;
        Learner {
            config,
            phase: if config.separate_runout {
                Phase::Waiting
            } else {
                Phase::Ready
            },
            runout: Runout::default(),
            runout_rejected: None,
            correction: Fourier::default(),
            revolutions: 0,
            ident: std::array::from_fn(|_| FourierAccumulator::new(r)),
            ident_currents: [0.0; 8],
            ident_samples: 0,
            ident_omega: 0.0,
            error: FourierAccumulator::new(0),
            last_phi: None,
            settle: 0.0,
            inverse: Vec::new(),
        }
    }

    /// Angle increment since the last call (wrap-aware).
    fn dphi(&mut self, phi: f64) -> f64 {
        angle_step(&mut self.last_phi, phi)
    }

    /// One hover sample for the identification: spin angle and speed, the observers'
    /// disturbance estimates (y, z, ψ, θ) and the measured currents. Returns true when the
    /// identification wants the stiffness matrix (it has averaged enough revolutions).
    pub fn hover_sample(
        &mut self,
        period: f64,
        phi: f64,
        omega: f64,
        disturbance: &[f64; 4],
        currents: &[f64; 8],
    ) -> bool {
        let dphi = self.dphi(phi);
        match self.phase {
            Phase::Waiting => {
                // 0.2 s of constant speed (> 1 rad/s, within 0.5 %) first.
                let steady = omega > 1.0 && (omega - self.ident_omega).abs() < 5e-3 * omega;
                if steady {
                    self.settle += period;
                } else {
                    self.settle = 0.0;
                    self.ident_omega = omega;
                }
                if self.settle > 0.2 {
                    self.phase = Phase::Identifying;
                    self.ident_samples = 0;
                    self.ident_currents = [0.0; 8];
                }
                false
            }
            Phase::Identifying => {
                for (acc, d) in self.ident.iter_mut().zip(disturbance) {
                    acc.add(phi, dphi, *d);
                }
                for (m, i) in self.ident_currents.iter_mut().zip(currents) {
                    *m += i;
                }
                self.ident_samples += 1;
                self.ident[0].angle() >= TAU * f64::from(self.config.runout_revolutions.max(1))
            }
            Phase::Ready => false,
        }
    }

    /// Mean measured currents over the identification (the operating point of K).
    pub fn mean_currents(&self) -> [f64; 8] {
        let n = self.ident_samples.max(1) as f64;
        self.ident_currents.map(|i| i / n)
    }

    /// Finish the identification with the stiffness matrix K (y, z, ψ, θ) and the probe
    /// geometry (flat outputs → probe values): an identified runout larger than
    /// `max_runout` at any probe is rejected.
    pub fn finish_identification(
        &mut self,
        k: &Matrix4<f64>,
        probes_of: impl Fn(&[f64; 4]) -> [f64; 4],
    ) {
        let d: [Fourier; 4] = std::array::from_fn(|i| self.ident[i].take());
        if let Some(r) = Runout::from_disturbance(&d, self.ident_omega, k) {
            let largest = (0..r.axes[0].orders())
                .flat_map(|o| {
                    let a = probes_of(&std::array::from_fn(|i| r.axes[i].a[o]));
                    let b = probes_of(&std::array::from_fn(|i| r.axes[i].b[o]));
                    (0..4).map(move |p| a[p].hypot(b[p]))
                })
                .fold(0.0, f64::max);
            if largest <= self.config.max_runout {
                self.runout = r;
            } else {
                self.runout_rejected = Some(largest);
            }
        }
        self.phase = Phase::Ready;
    }

    /// The loop's identified response per order of the rotation (from the harmonic
    /// prefilter, [`crate::prefilter::Response`]): the learner then moves those orders by
    /// `gain` × T̂⁻¹ × the error (phase-corrected) instead of `gain` × the error.
    pub fn set_response(&mut self, response: &[crate::prefilter::Response]) {
        self.inverse = response
            .iter()
            .filter(|r| r.corrected)
            .map(|r| {
                let g = 1.0 / r.gain;
                (r.order, (g * r.phase.cos(), -g * r.phase.sin()))
            })
            .collect();
    }

    /// One tracking sample at full amplitude: angle, speed and the error of the tool-plane
    /// y against the ideal trajectory (runout-free when separated). Once per revolution the
    /// correction learns; returns true then.
    pub fn tracking_sample(&mut self, phi: f64, omega: f64, error: f64) -> bool {
        let dphi = self.dphi(phi);
        if self.phase != Phase::Ready || !self.config.learn {
            return false;
        }
        if self.error.sum.orders() == 0 {
            // The orders up to the frequency limit at this speed.
            let n = ((self.config.max_frequency * TAU / omega.max(1e-3)).floor() as usize)
                .clamp(1, 400);
            self.error = FourierAccumulator::new(n);
            self.correction = Fourier::zeros(n);
        }
        self.error.add(phi, dphi, error);
        if self.error.angle() >= TAU {
            let mut e = self.error.take();
            // Phase correction: E ← T̂⁻¹ E on the orders with an identified response (the
            // phasor of a cos kφ + b sin kφ is a − jb).
            for &(order, inv) in &self.inverse {
                let k = order as usize - 1;
                if k < e.orders() {
                    let c = crate::prefilter::mul(crate::prefilter::phasor(e.a[k], e.b[k]), inv);
                    (e.a[k], e.b[k]) = (c.0, -c.1);
                }
            }
            let (g, l) = (self.config.gain, self.config.leak);
            for (c, e) in self
                .correction
                .a
                .iter_mut()
                .zip(&e.a)
                .chain(self.correction.b.iter_mut().zip(&e.b))
            {
                *c = (1.0 - l) * *c + g * e;
            }
            self.revolutions += 1;
            return true;
        }
        false
    }

    /// A break in the tracking samples (not tracking at full amplitude, or waiting for the
    /// prefilter): the revolution under way is dropped, and the next sample starts a new one
    /// (its angle step is not taken from a sample revolutions old).
    pub fn interrupt(&mut self) {
        self.last_phi = None;
        if self.error.orders() > 0 {
            self.error = FourierAccumulator::new(self.error.orders());
        }
    }

    /// Forget the learned correction (tracking stopped); the runout stays.
    pub fn reset_learning(&mut self) {
        self.error = FourierAccumulator::new(0);
        self.correction = Fourier::default();
        self.revolutions = 0;
        self.last_phi = None;
        self.inverse.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accumulator_recovers_the_coefficients_and_eval_its_derivatives() {
        // x = 3 cos φ − 2 sin 2φ + 0.5 cos 5φ + 7 (the mean is not an order).
        let x = |p: f64| 3.0 * p.cos() - 2.0 * (2.0 * p).sin() + 0.5 * (5.0 * p).cos() + 7.0;
        let mut acc = FourierAccumulator::new(6);
        let n = 4000;
        let d = 2.0 * TAU / n as f64;
        for k in 0..n {
            let p = 0.3 + k as f64 * d;
            acc.add(p, d, x(p));
        }
        let f = acc.take();
        let want_a = [3.0, 0.0, 0.0, 0.0, 0.5, 0.0];
        let want_b = [0.0, -2.0, 0.0, 0.0, 0.0, 0.0];
        for k in 0..6 {
            assert!((f.a[k] - want_a[k]).abs() < 1e-9, "a{} {}", k + 1, f.a[k]);
            assert!((f.b[k] - want_b[k]).abs() < 1e-9, "b{} {}", k + 1, f.b[k]);
        }
        // eval and its derivatives against the closed form and finite differences.
        for p in [0.0, 0.7, 2.9, 5.5] {
            let (y, dy, ddy) = f.eval(p);
            assert!((y - (x(p) - 7.0)).abs() < 1e-9);
            let h = 1e-5;
            assert!((dy - (f.eval(p + h).0 - f.eval(p - h).0) / (2.0 * h)).abs() < 1e-6);
            assert!((ddy - (f.eval(p + h).1 - f.eval(p - h).1) / (2.0 * h)).abs() < 1e-5);
        }
    }

    #[test]
    fn an_implausible_runout_is_rejected_and_a_plausible_one_kept() {
        // Hover identification of a 1 × disturbance D_1 = −(Ω² + k) R_1 on y only, K = k I:
        // R_1 = 5 µm is kept, 50 µm (a force in hover, not runout) rejected against the 20 µm
        // bound, reported with its size. Probes read y directly (the identity geometry).
        let (omega, k) = (10.47, 3.1e4);
        for (r1, kept) in [(5e-6, true), (50e-6, false)] {
            let mut l = Learner::new(LearningConfig {
                runout_orders: 1,
                runout_revolutions: 1,
                ..LearningConfig::default()
            });
            l.phase = Phase::Identifying;
            l.ident_omega = omega;
            let d1 = -(omega * omega + k) * r1;
            let n = 4000;
            let dphi = TAU / n as f64;
            for i in 0..=n {
                let phi = i as f64 * dphi;
                l.hover_sample(
                    250e-6,
                    phi,
                    omega,
                    &[d1 * phi.cos(), 0.0, 0.0, 0.0],
                    &[0.0; 8],
                );
            }
            l.finish_identification(&(Matrix4::identity() * k), |q| *q);
            assert_eq!(l.phase, Phase::Ready);
            let got = l.runout.axes[0].a.first().copied().unwrap_or(0.0);
            if kept {
                assert!((got - r1).abs() < 1e-3 * r1, "{got}");
                assert_eq!(l.runout_rejected, None);
            } else {
                assert_eq!(l.runout.axes[0].orders(), 0, "nothing subtracted");
                let rej = l.runout_rejected.expect("rejected");
                assert!((rej - r1).abs() < 1e-3 * r1, "{rej}");
            }
        }
    }

    #[test]
    fn runout_from_the_disturbance_inverts_the_harmonic_relation() {
        // Forward: D_k = −((kΩ)² I + K) R_k for a known R and a coupled K.
        let omega = 10.47;
        let k = Matrix4::new(
            3.1e4, 0.0, 0.0, 2.0e3, //
            0.0, 3.1e4, -2.0e3, 0.0, //
            0.0, -1.5e4, 6.0e4, 0.0, //
            1.5e4, 0.0, 0.0, 6.0e4,
        );
        let mut r: [Fourier; 4] = std::array::from_fn(|_| Fourier::zeros(3));
        r[0].a[0] = 2e-6;
        r[0].b[1] = -0.8e-6;
        r[1].a[0] = 1e-6;
        r[3].b[2] = 4e-6;
        let mut d: [Fourier; 4] = std::array::from_fn(|_| Fourier::zeros(3));
        for o in 0..3 {
            let m = Matrix4::identity() * (omega * (o + 1) as f64).powi(2) + k;
            let ra = Vector4::from_fn(|i, _| r[i].a[o]);
            let rb = Vector4::from_fn(|i, _| r[i].b[o]);
            let (da, db) = (-(m * ra), -(m * rb));
            for i in 0..4 {
                d[i].a[o] = da[i];
                d[i].b[o] = db[i];
            }
        }
        let got = Runout::from_disturbance(&d, omega, &k).unwrap();
        for (g, r) in got.axes.iter().zip(&r) {
            for o in 0..3 {
                assert!((g.a[o] - r.a[o]).abs() < 1e-15);
                assert!((g.b[o] - r.b[o]).abs() < 1e-15);
            }
        }
    }

    #[test]
    fn learning_converges_on_a_unit_plant_and_stops_at_the_limit() {
        // Plant: y = ref − correction (T = 1); the error to learn is a periodic e0(φ)
        // with orders 2 and 40; at Ω = 10 rad/s and a 30 Hz limit only orders ≤ 18 are
        // learned, so order 40 stays.
        let cfg = LearningConfig {
            learn: true,
            separate_runout: false,
            runout_orders: 4,
            runout_revolutions: 2,
            max_runout: 20e-6,
            max_frequency: 30.0,
            gain: 0.5,
            leak: 0.0,
        };
        let mut l = Learner::new(cfg);
        let e0 = |p: f64| 3e-6 * (2.0 * p).cos() + 1e-6 * (40.0 * p).sin();
        let (omega, dt) = (10.0, 250e-6);
        let mut phi: f64 = 0.0;
        for _ in 0..(12.0 * TAU / omega / dt) as usize {
            let c = if l.correction.orders() > 0 {
                l.correction.eval(phi).0
            } else {
                0.0
            };
            let e = e0(phi) - c;
            l.tracking_sample(phi.rem_euclid(TAU), omega, e);
            phi += omega * dt;
        }
        assert!(l.revolutions >= 11);
        assert_eq!(l.correction.orders(), 18);
        // Order 2 learned to (1 − γ)^11 of 3 µm; order 40 untouched.
        assert!(
            (l.correction.a[1] - 3e-6).abs() < 3e-6 * 0.5f64.powi(10),
            "{}",
            l.correction.a[1]
        );
        assert!(l
            .correction
            .a
            .iter()
            .chain(&l.correction.b)
            .skip(2)
            .all(|c| c.abs() < 5e-8));
    }

    #[test]
    fn phase_corrected_learning_inverts_a_known_response() {
        // Plant: at order 50 the loop answers a correction c with T c, T = 0.8∠70° (a lead);
        // the error to learn there is 2 µm cos 50φ. With T̂ = T set, gain 1 learns it in one
        // revolution; the scalar learner with the same gain does not converge there (|1 − T| = 1.04).
        let t = (0.8, 70f64.to_radians());
        let respond = |c: &Fourier, p: f64| {
            // T applied to the order-50 component of c.
            let (a, b) = (c.a[49], c.b[49]);
            t.0 * (a * (50.0 * p + t.1).cos() + b * (50.0 * p + t.1).sin())
        };
        let run = |with_response: bool| {
            let cfg = LearningConfig {
                learn: true,
                separate_runout: false,
                gain: 1.0,
                max_frequency: 100.0,
                ..LearningConfig::default()
            };
            let mut l = Learner::new(cfg);
            if with_response {
                l.set_response(&[crate::prefilter::Response {
                    order: 50,
                    frequency: 83.3,
                    gain: t.0,
                    phase: t.1,
                    corrected: true,
                }]);
            }
            let (omega, dt) = (10.47, 250e-6);
            let mut phi: f64 = 0.0;
            let mut residual = 0.0;
            while l.revolutions < 2 {
                let e = 2e-6 * (50.0 * phi).cos()
                    - if l.correction.orders() > 49 {
                        respond(&l.correction, phi)
                    } else {
                        0.0
                    };
                if l.revolutions == 1 {
                    residual = f64::max(residual, e.abs());
                }
                l.tracking_sample(phi.rem_euclid(TAU), omega, e);
                phi += omega * dt;
            }
            residual
        };
        let (corrected, scalar) = (run(true), run(false));
        assert!(corrected < 0.05e-6, "phase-corrected: {corrected}");
        assert!(scalar > 1.5e-6, "scalar: {scalar}");
    }
}
