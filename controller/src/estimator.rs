//! State estimation from the probes, the coil currents and the encoder.
//!
//! The four radial probes sit in two planes (not the bearing planes); their readings give
//! the flat outputs at the centre of mass by the axis geometry y(a) = y + a θ,
//! z(a) = z − a ψ. Each flat output and the axial position then goes through a model-based
//! observer (extended state: position, velocity, disturbance acceleration) driven by the
//! acceleration that the *measured* coil currents produce through the force law and the
//! rigid model — not a numerical derivative of noisy probes. The spin angle and speed come
//! from a second-order tracking loop on the encoder count, which also re-aligns the count
//! at the index pulse (missing counts).

use crate::rigid::RigidModel;
use nalgebra::{Matrix3, RowVector3, Vector3};
use spindle::{Kind, Magnets, Pose, Spindle};
use std::f64::consts::TAU;

/// Extended-state observer of one axis: x = (position, velocity, disturbance).
#[derive(Clone, Debug, PartialEq)]
pub struct AxisObserver {
    a: Matrix3<f64>,
    b: Vector3<f64>,
    l: Vector3<f64>,
    /// The estimate (position, velocity, disturbance acceleration).
    pub x: Vector3<f64>,
}

impl AxisObserver {
    /// An observer for period `t` whose estimation error decays with a triple pole at
    /// s = −ω_o (z = e^{−ω_o t}).
    pub fn new(t: f64, omega_o: f64) -> AxisObserver {
        let a = Matrix3::new(1.0, t, 0.5 * t * t, 0.0, 1.0, t, 0.0, 0.0, 1.0);
        let b = Vector3::new(0.5 * t * t, t, 0.0);
        let c = RowVector3::new(1.0, 0.0, 0.0);
        let p = (-omega_o * t).exp();
        // Error dynamics e⁺ = (I − L C) A e = (A − L (C A)) e: place the poles of the pair
        // (A, C A) by Ackermann's formula, L = φ(A) O⁻¹ e3, φ(z) = (z − p)³.
        let ca = c * a;
        let o = Matrix3::from_rows(&[ca, ca * a, ca * a * a]);
        let i = Matrix3::identity();
        let phi = (a - i * p) * (a - i * p) * (a - i * p);
        let oinv = o.try_inverse().unwrap_or_else(Matrix3::zeros);
        let l = phi * oinv * Vector3::new(0.0, 0.0, 1.0);
        AxisObserver {
            a,
            b,
            l,
            x: Vector3::zeros(),
        }
    }

    /// The observer gain L.
    pub fn gain(&self) -> Vector3<f64> {
        self.l
    }

    /// The error-dynamics matrix (I − L C) A.
    pub fn error_matrix(&self) -> Matrix3<f64> {
        let c = RowVector3::new(1.0, 0.0, 0.0);
        (Matrix3::identity() - self.l * c) * self.a
    }

    /// Start at a measured position, at rest.
    pub fn reset(&mut self, position: f64) {
        self.x = Vector3::new(position, 0.0, 0.0);
    }

    /// One period: predict with the known acceleration `u` of the last period, correct
    /// with the new measurement.
    #[inline]
    pub fn update(&mut self, measurement: f64, u: f64) {
        let pred = self.a * self.x + self.b * u;
        let innov = measurement - pred[0];
        self.x = pred + self.l * innov;
    }

    /// One period without a measurement: prediction only.
    #[inline]
    pub fn predict(&mut self, u: f64) {
        self.x = self.a * self.x + self.b * u;
    }

    /// Position estimate.
    pub fn position(&self) -> f64 {
        self.x[0]
    }

    /// Velocity estimate.
    pub fn velocity(&self) -> f64 {
        self.x[1]
    }

    /// Disturbance acceleration estimate.
    pub fn disturbance(&self) -> f64 {
        self.x[2]
    }
}

/// Spin angle tracking loop on the encoder.
#[derive(Clone, Debug, PartialEq)]
pub struct AngleTracker {
    counts: f64,
    t: f64,
    kp: f64,
    ki: f64,
    /// Estimated angle (unwrapped), rad.
    pub phi: f64,
    /// Estimated speed, rad/s.
    pub omega: f64,
    offset: i64,
    started: bool,
    /// Count corrections made at index pulses.
    pub index_corrections: u64,
    /// Known spin acceleration over the coming period (the predicted cutting torque over the
    /// spin inertia), rad/s²: the loop's model input, so that a braking pass does not leave
    /// the angle lagging by α/ω_n².
    pub known_accel: f64,
}

impl AngleTracker {
    /// A tracking loop of bandwidth `omega_n` (rad/s, ζ = 1) for `counts` per revolution.
    pub fn new(counts: u32, t: f64, omega_n: f64) -> AngleTracker {
        let wt = omega_n * t;
        AngleTracker {
            counts: f64::from(counts),
            t,
            kp: 2.0 * wt,
            ki: wt * wt,
            phi: 0.0,
            omega: 0.0,
            offset: 0,
            started: false,
            index_corrections: 0,
            known_accel: 0.0,
        }
    }

    /// One period with the encoder's count (mod counts) and index flag.
    pub fn update(&mut self, count: u16, index: bool) {
        let n = self.counts as i64;
        if index {
            // The index passed during the last period: the corrected count must lie between
            // 0 and the counts of one period. Otherwise counts were missed: re-align.
            let per_period = (self.omega.abs() * self.t / TAU * self.counts).ceil() as i64 + 2;
            let c = (i64::from(count) + self.offset).rem_euclid(n);
            let signed = if c > n / 2 { c - n } else { c };
            if !(-2..=per_period).contains(&signed) {
                self.offset -= signed - per_period / 2;
                self.index_corrections += 1;
            }
        }
        let c = (i64::from(count) + self.offset).rem_euclid(n) as f64;
        // The count is the angle rounded down to whole counts: the angle lies anywhere in
        // the count's interval, half a count above its start on average (taking the start
        // would delay the trajectory by half a count: 18 µs at 100 rpm, 16384 counts).
        let measured = (c + 0.5) / self.counts * TAU;
        if !self.started {
            self.phi = measured;
            self.started = true;
            return;
        }
        let a = self.known_accel;
        let pred = self.phi + self.omega * self.t + 0.5 * a * self.t * self.t;
        let e = wrap(measured - pred);
        self.phi = pred + self.kp * e;
        self.omega += a * self.t + self.ki * e / self.t;
    }

    /// The angle modulo 2π.
    pub fn angle(&self) -> f64 {
        self.phi.rem_euclid(TAU)
    }
}

/// Wrap an angle to (−π, π].
#[inline]
pub fn wrap(a: f64) -> f64 {
    let w = a.rem_euclid(TAU);
    if w > std::f64::consts::PI {
        w - TAU
    } else {
        w
    }
}

/// Observer bandwidths.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObserverTuning {
    /// Triple pole of the position observers, rad/s.
    pub position_pole: f64,
    /// Bandwidth of the angle tracking loop, rad/s.
    pub angle_bandwidth: f64,
}

/// Everything the controller knows about the rotor at one sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Estimate {
    /// Pose estimate.
    pub pose: Pose,
    /// Rates of the pose.
    pub rate: Pose,
    /// Disturbance accelerations (x, y, z, ψ, θ).
    pub disturbance: [f64; 5],
    /// Spin angle (unwrapped), rad.
    pub phi: f64,
    /// Spin speed, rad/s.
    pub omega: f64,
}

/// The complete estimator.
#[derive(Clone, Debug)]
pub struct Estimator {
    /// Observers: x, y, z, ψ, θ.
    pub axes: [AxisObserver; 5],
    /// Spin.
    pub angle: AngleTracker,
    model: RigidModel,
    magnets: Magnets,
    mass: f64,
    a_front: f64,
    a_rear: f64,
    started: bool,
    /// Probe-target runout subtracted from every measurement (y, z, ψ, θ); empty: none.
    pub runout: crate::learning::Runout,
    /// Accelerations (x, y, z, ψ, θ) of known forces other than the magnets' over the last
    /// period (the predicted cutting force), added to the observers' input so that their
    /// disturbance estimate holds only what no model explains.
    pub known: [f64; 5],
    /// Accelerations of the currents measured at the previous sample (None: none yet).
    prev_u: Option<[f64; 5]>,
}

impl Estimator {
    /// An estimator for a nominal spindle at period `t`.
    pub fn new(s: &Spindle, t: f64, tuning: ObserverTuning) -> Estimator {
        let ax = || AxisObserver::new(t, tuning.position_pole);
        Estimator {
            axes: [ax(), ax(), ax(), ax(), ax()],
            angle: AngleTracker::new(s.sensors.encoder_counts, t, tuning.angle_bandwidth),
            model: RigidModel::new(s),
            magnets: s.magnets(),
            mass: s.rotor.mass,
            a_front: s.layout.front_sensor,
            a_rear: s.layout.rear_sensor,
            started: false,
            runout: crate::learning::Runout::default(),
            known: [0.0; 5],
            prev_u: None,
        }
    }

    /// Flat outputs (x, y, z, ψ, θ) from the five probes by the axis geometry.
    #[inline]
    pub fn geometry(&self, probes: &[f64; 5], x: f64) -> [f64; 5] {
        let (af, ar) = (self.a_front - x, self.a_rear - x);
        let [yf, zf, yr, zr, xa] = *probes;
        let theta = (yf - yr) / (af - ar);
        let y = yf - af * theta;
        let psi = -(zf - zr) / (af - ar);
        let z = zf + af * psi;
        [xa, y, z, psi, theta]
    }

    /// Flat outputs (x, y, z, ψ, θ) measured by the probes at axial position x, the identified
    /// runout at the current spin angle subtracted.
    #[inline]
    pub fn measured(&self, probes: &[f64; 5], x: f64) -> [f64; 5] {
        let mut meas = self.geometry(probes, x);
        let r = self.runout.at(self.angle.phi);
        for k in 0..4 {
            meas[k + 1] -= r[k];
        }
        meas
    }

    /// Accelerations (x, y, z, ψ, θ) the measured currents produce at a pose (gravity
    /// included): the observers' known input.
    #[inline]
    pub fn accelerations(&self, currents: &[f64; 8], pose: &Pose) -> [f64; 5] {
        let gaps = self.magnets.gaps(pose);
        let mut f = [0.0; 8];
        for c in 0..8 {
            let kind = if c < 6 { Kind::Radial } else { Kind::Axial };
            f[c] = self.magnets.force(kind, currents[c], gaps[c].max(1e-6));
        }
        let (fyf, fzf) = self.magnets.bearing_force(&f[0..3]);
        let (fyr, fzr) = self.magnets.bearing_force(&f[3..6]);
        let a = self.model.forward(&[fyf, fzf, fyr, fzr]);
        [(f[6] - f[7]) / self.mass, a[0], a[1], a[2], a[3]]
    }

    /// The stiffness matrix K = ∂a/∂q of the radial flat outputs (y, z, ψ, θ) at the
    /// centred pose with the given currents (central differences of [`Self::accelerations`]).
    pub fn stiffness(&self, currents: &[f64; 8]) -> nalgebra::Matrix4<f64> {
        let h = [1e-6, 1e-6, 1e-5, 1e-5];
        let at = |j: usize, d: f64| {
            let mut q = [0.0; 5];
            q[j + 1] = d;
            self.accelerations(
                currents,
                &Pose {
                    x: q[0],
                    y: q[1],
                    z: q[2],
                    psi: q[3],
                    theta: q[4],
                },
            )
        };
        nalgebra::Matrix4::from_fn(|i, j| (at(j, h[j])[i + 1] - at(j, -h[j])[i + 1]) / (2.0 * h[j]))
    }

    /// Probe (front y, front z, rear y, rear z) values of flat outputs (y, z, ψ, θ) at x = 0:
    /// the inverse of the probe geometry.
    pub fn probes_of(&self, q: &[f64; 4]) -> [f64; 4] {
        let [y, z, psi, theta] = *q;
        [
            y + self.a_front * theta,
            z - self.a_front * psi,
            y + self.a_rear * theta,
            z - self.a_rear * psi,
        ]
    }

    /// Current pose estimate.
    pub fn pose(&self) -> Pose {
        Pose {
            x: self.axes[0].position(),
            y: self.axes[1].position(),
            z: self.axes[2].position(),
            psi: self.axes[3].position(),
            theta: self.axes[4].position(),
        }
    }

    /// One sample: probes (m), coil currents (A), encoder.
    pub fn update(
        &mut self,
        probes: &[f64; 5],
        currents: &[f64; 8],
        count: u16,
        index: bool,
    ) -> Estimate {
        self.angle.update(count, index);
        let x_prev = if self.started {
            self.axes[0].position()
        } else {
            probes[4]
        };
        let meas = self.measured(probes, x_prev);
        if !self.started {
            for (o, m) in self.axes.iter_mut().zip(meas) {
                o.reset(m);
            }
            self.started = true;
        } else {
            // The currents are sampled with the probes, at the end of the period the
            // observers predict over; the current ramps between samples, so the period's
            // mean acceleration is that of the mean of both ends (the end alone would lead
            // the motion by half a period, and the disturbance estimate absorb the lead).
            let now = self.accelerations(currents, &self.pose());
            let before = self.prev_u.unwrap_or(now);
            self.prev_u = Some(now);
            for k in 0..5 {
                let u = 0.5 * (before[k] + now[k]);
                self.axes[k].update(meas[k], u + self.known[k]);
            }
        }
        self.estimate()
    }

    /// One period without a sample: every observer predicts with the acceleration that
    /// `currents` produce at the estimated pose, plus the known inputs.
    pub fn predict(&mut self, currents: &[f64; 8]) -> Estimate {
        let u = self.accelerations(currents, &self.pose());
        for ((o, uk), kk) in self.axes.iter_mut().zip(u).zip(self.known) {
            o.predict(uk + kk);
        }
        self.estimate()
    }

    /// The estimate now.
    pub fn estimate(&self) -> Estimate {
        let v = |k: usize| self.axes[k].velocity();
        Estimate {
            pose: self.pose(),
            rate: Pose {
                x: v(0),
                y: v(1),
                z: v(2),
                psi: v(3),
                theta: v(4),
            },
            disturbance: std::array::from_fn(|k| self.axes[k].disturbance()),
            phi: self.angle.phi,
            omega: self.angle.omega,
        }
    }

    /// Forget the state (restart from the next measurement).
    pub fn reset(&mut self) {
        self.started = false;
        self.prev_u = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observer_has_the_placed_poles() {
        let t = 250e-6;
        let w = 2500.0;
        let o = AxisObserver::new(t, w);
        let m = o.error_matrix();
        let p = (-w * t).exp();
        // det(zI − M) = (z − p)³ at several z (an independent check of the placement).
        for z in [0.0, 0.3, 1.0, -0.7, 2.0] {
            let d = (Matrix3::identity() * z - m).determinant();
            assert!(
                (d - (z - p).powi(3)).abs() < 1e-9,
                "z {z}: {d} vs {}",
                (z - p).powi(3)
            );
        }
    }

    #[test]
    fn observer_noise_reduction_matches_the_lyapunov_prediction() {
        // True motion: a 83 Hz sine of 30 µm with its exact acceleration as known input;
        // measurement noise 0.2 µm rms. The steady-state error covariance solves
        // P = M P Mᵀ + σ² L Lᵀ (M = (I − LC)A); the simulated error must match its
        // position entry and be well below the raw noise.
        let t = 250e-6;
        let mut o = AxisObserver::new(t, TAU * 150.0);
        let sigma = 0.2e-6;
        let m = o.error_matrix();
        let l = o.gain();
        let mut p = Matrix3::zeros();
        for _ in 0..20000 {
            p = m * p * m.transpose() + l * l.transpose() * sigma * sigma;
        }
        let predicted = p[(0, 0)].sqrt();
        let mut rng: u64 = 12345;
        let mut gauss = || {
            // Box–Muller from a 64-bit LCG (independent of the plant's generator).
            let mut u = || {
                rng = rng
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((rng >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (a, b) = (u(), u());
            (-2.0 * a.ln()).sqrt() * (TAU * b).cos()
        };
        // Truth: the observer's own discrete model driven by a 83 Hz, 6.85 m/s² acceleration
        // (so the error is the noise's alone and the Lyapunov answer is exact).
        let w = TAU * 83.3;
        let (a, b) = (o.a, o.b);
        let mut truth = Vector3::new(0.0, 0.0, 0.0);
        o.reset(0.0);
        let (mut s2, mut v2, mut n) = (0.0, 0.0, 0);
        for k in 1..200_000 {
            let u = 6.85 * (w * k as f64 * t).sin();
            truth = a * truth + b * u;
            o.update(truth[0] + sigma * gauss(), u);
            if k > 2000 {
                let e = o.position() - truth[0];
                s2 += e * e;
                v2 += (o.velocity() - truth[1]).powi(2);
                n += 1;
            }
        }
        let rms = (s2 / n as f64).sqrt();
        let v_rms = (v2 / n as f64).sqrt();
        assert!(
            (v_rms / p[(1, 1)].sqrt() - 1.0).abs() < 0.05,
            "velocity {v_rms}"
        );
        // Monte-Carlo standard error of an rms over ~10⁵ correlated samples: a few per cent.
        assert!(
            (rms / predicted - 1.0).abs() < 0.05,
            "rms {rms} vs {predicted}"
        );
        // Position: below the raw noise; velocity: far below the noise of a numerical
        // derivative of the probe (√2 σ / T = 1.1 mm/s).
        assert!(predicted < 0.7 * sigma, "{predicted}");
        let v_pred = p[(1, 1)].sqrt();
        let v_raw = 2f64.sqrt() * sigma / t;
        assert!(v_pred < 0.2 * v_raw, "{v_pred} vs {v_raw}");
        eprintln!("observer at 150 Hz: error {rms:.3e} m rms, predicted {predicted:.3e}, raw noise {sigma:.1e}; velocity {v_pred:.3e} m/s vs raw derivative {v_raw:.3e}");
    }

    #[test]
    fn geometry_recovers_the_centre_of_mass() {
        let s = Spindle::nominal();
        let e = Estimator::new(
            &s,
            250e-6,
            ObserverTuning {
                position_pole: 2500.0,
                angle_bandwidth: 200.0,
            },
        );
        let pose = Pose {
            x: 0.0,
            y: 12e-6,
            z: -7e-6,
            psi: 3e-5,
            theta: -2e-5,
        };
        let (yf, zf) = pose.at(s.layout.front_sensor);
        let (yr, zr) = pose.at(s.layout.rear_sensor);
        let g = e.geometry(&[yf, zf, yr, zr, 0.0], 0.0);
        for (a, b) in g.iter().zip([0.0, pose.y, pose.z, pose.psi, pose.theta]) {
            assert!((a - b).abs() < 1e-15);
        }
    }

    #[test]
    fn angle_tracker_follows_and_fixes_missing_counts() {
        let t = 250e-6;
        let mut a = AngleTracker::new(16384, t, 200.0);
        let omega = 10.47;
        let mut lost = 0i64;
        let mut prev_total = 0i64;
        for k in 0..40000 {
            let phi = omega * k as f64 * t;
            let total = (phi / TAU * 16384.0).floor() as i64;
            // 30 counts go missing at 1 s.
            if k == 4000 {
                lost += 30;
            }
            let index = total.div_euclid(16384) != prev_total.div_euclid(16384);
            prev_total = total;
            a.update((total - lost).rem_euclid(16384) as u16, index);
            if k > 8000 && k > 4000 + (TAU / omega / t) as usize + 400 {
                assert!(wrap(a.phi - phi).abs() < 2e-3, "k {k}: {} vs {phi}", a.phi);
                assert!((a.omega - omega).abs() < 0.05 * omega, "{}", a.omega);
            }
        }
        assert!(a.index_corrections >= 1);
    }

    #[test]
    fn angle_tracker_is_centred_in_the_count_and_follows_a_known_deceleration() {
        // The encoder reports floor(φ / count): the mean angle of a count is half a count
        // above its start, so at constant speed the tracker's mean error must be well under
        // half a count (it was half a count before the centring). Under a constant braking
        // α the type-2 loop alone lags by α/ω_n² (its steady-state error for a ramp of
        // speed); told α as its known acceleration it must not.
        let t = 250e-6;
        let omega_n = TAU * 20.0;
        let count = TAU / 16384.0;
        let run = |alpha: f64, known: bool| {
            let mut a = AngleTracker::new(16384, t, omega_n);
            let (mut sum, mut n) = (0.0, 0);
            for k in 0..8000 {
                let tk = k as f64 * t;
                // Accelerate only from 0.5 s: the loop has locked by then.
                let ta = (tk - 0.5).max(0.0);
                let phi = 10.47 * tk + 0.5 * alpha * ta * ta;
                a.known_accel = if known && tk >= 0.5 { alpha } else { 0.0 };
                let total = (phi / TAU * 16384.0).floor() as i64;
                a.update(total.rem_euclid(16384) as u16, false);
                if tk > 1.5 {
                    sum += wrap(a.phi - phi);
                    n += 1;
                }
            }
            sum / f64::from(n)
        };
        let steady = run(0.0, false);
        assert!(
            steady.abs() < 0.1 * count,
            "mean error {steady} rad, a count is {count}"
        );
        let alpha = -100.0;
        let lag = run(alpha, false);
        // The estimate runs ahead of a braking angle (it keeps the old speed): φ̂ − φ = −α/ω_n².
        let expect = -alpha / (omega_n * omega_n);
        assert!(
            (lag - expect).abs() < 0.1 * expect.abs(),
            "lag {lag} rad vs α/ω_n² = {expect}"
        );
        let told = run(alpha, true);
        assert!(told.abs() < 0.01 * expect.abs(), "told: {told} rad");
    }
}
