//! The cutting trajectory of the paper (§2 eqs. 3–5, §3.1, §3.6) synchronised to the spin
//! angle, with the lag compensation of §4 and an amplitude ramp.
//!
//! Within one oscillation period 2φ_l (angle measured from the start of cutting window 1):
//!
//! ```text
//! 0 ≤ p < φ_l:     y = R [cos(φ_l/2 − p) − cos(φ_l/2)]            (eq. 4)
//! φ_l ≤ p < 2φ_l:  y = −R [cos(3φ_l/2 − p) − cos(φ_l/2)]          (eq. 5)
//! ```
//!
//! with ẏ = ω dy/dp and ÿ = ω² d²y/dp² at constant ω (§3.6: ẏ = ωR sin(φ_l/2 − p),
//! ÿ = −ω²R cos(φ_l/2 − p) in the first half). Lag compensation (§4): the reference is
//! blended towards its value at the future angle φ_f = φ + k1·T_a·ω:
//! y_new = y + k2 (y_f − y), ÿ_new = ÿ + k3 (ÿ_f − ÿ) (ẏ blended with k2 like y).
//!
//! Beyond the paper, two more [`Shape`]s keep the same arc inside the cutting windows (so the
//! edge path stays straight there) and change only what happens outside them:
//! - [`Shape::Smooth`]: the return half of each period is the quintic that matches position,
//!   velocity and acceleration at both ends, so the acceleration is continuous (C2) where
//!   eqs. 4–5 jump by 2ω²R twice a period;
//! - [`Shape::Windowed`]: the arc only in each edge's own window (one per edge and
//!   revolution), quintic transitions from and to rest around it, and the rotor held still
//!   for the rest of the revolution (also C2).

use crate::learning::Fourier;
use crate::prefilter::Harmonics;
use std::f64::consts::{PI, TAU};

/// Cutting geometry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geometry {
    /// Tool radius R, m.
    pub radius: f64,
    /// Linearised rotation sector φ_l, rad.
    pub phi_l: f64,
    /// Number of cutting edges.
    pub edges: u32,
}

/// Errors in a trajectory definition.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    /// A value out of range.
    #[error("trajectory: {0}")]
    Invalid(String),
}

impl Geometry {
    /// From R, the ratio N (oscillations per revolution) and the number of edges; N must be
    /// a multiple of the number of edges so every edge meets the same phase of the
    /// oscillation.
    pub fn from_positions(radius: f64, n: u32, edges: u32) -> Result<Geometry, TrajectoryError> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(TrajectoryError::Invalid(format!(
                "tool radius must be > 0, got {radius}"
            )));
        }
        if n == 0 || edges == 0 {
            return Err(TrajectoryError::Invalid(
                "N and the number of edges must be ≥ 1".into(),
            ));
        }
        if !n.is_multiple_of(edges) {
            return Err(TrajectoryError::Invalid(format!(
                "N = {n} is not a multiple of the number of edges ({edges}): the edges would \
                 meet different phases of the oscillation"
            )));
        }
        Ok(Geometry {
            radius,
            phi_l: TAU / (2.0 * f64::from(n)),
            edges,
        })
    }

    /// Oscillations per revolution N = π/φ_l.
    pub fn n(&self) -> f64 {
        PI / self.phi_l
    }

    /// Chord L = 2R sin(φ_l/2) (the feed per edge that leaves a flat surface), m.
    pub fn chord(&self) -> f64 {
        2.0 * self.radius * (self.phi_l / 2.0).sin()
    }

    /// Amplitude Δ = R (1 − cos(φ_l/2)) (eq. 3), m.
    pub fn amplitude(&self) -> f64 {
        self.radius * (1.0 - (self.phi_l / 2.0).cos())
    }

    /// Oscillation frequency at spin speed ω, Hz (N per revolution).
    pub fn frequency(&self, omega: f64) -> f64 {
        self.n() * omega / TAU
    }

    /// Peak reference acceleration ω²R, m/s².
    pub fn peak_acceleration(&self, omega: f64) -> f64 {
        omega * omega * self.radius
    }

    /// Feed for f_z = L with all edges at spin speed ω, m/s.
    pub fn flat_feed(&self, omega: f64) -> f64 {
        self.chord() * f64::from(self.edges) * omega / TAU
    }

    /// The arc of eq. 4 continued to any p: y(p), dy/dp, d²y/dp².
    #[inline]
    pub fn arc(&self, p: f64) -> (f64, f64, f64) {
        let r = self.radius;
        let h = self.phi_l / 2.0;
        let a = h - p;
        (r * (a.cos() - h.cos()), r * a.sin(), -r * a.cos())
    }

    /// y(p), dy/dp, d²y/dp² of `shape` at angle p from the start of window 1.
    #[inline]
    pub fn shape_of(&self, shape: Shape, p: f64) -> (f64, f64, f64) {
        let l = self.phi_l;
        match shape {
            Shape::Paper => self.shape(p),
            Shape::Smooth => {
                let q = p.rem_euclid(2.0 * l);
                if q < l {
                    self.arc(q)
                } else {
                    quintic(q - l, l, self.arc(l), self.arc(0.0))
                }
            }
            Shape::Windowed { transition } => {
                let pitch = TAU / f64::from(self.edges);
                let w = transition.clamp(1e-6, 0.5 * (pitch - l));
                let q = p.rem_euclid(pitch);
                if q < l {
                    self.arc(q)
                } else if q < l + w {
                    quintic(q - l, w, self.arc(l), (0.0, 0.0, 0.0))
                } else if q >= pitch - w {
                    quintic(q - (pitch - w), w, (0.0, 0.0, 0.0), self.arc(0.0))
                } else {
                    (0.0, 0.0, 0.0)
                }
            }
        }
    }

    /// Shape y(p), dy/dp, d²y/dp² at angle p from the start of window 1 (eqs. 4–5).
    #[inline]
    pub fn shape(&self, p: f64) -> (f64, f64, f64) {
        let r = self.radius;
        let h = self.phi_l / 2.0;
        let p = p.rem_euclid(2.0 * self.phi_l);
        if p < self.phi_l {
            let a = h - p;
            (r * (a.cos() - h.cos()), r * a.sin(), -r * a.cos())
        } else {
            let a = 3.0 * h - p;
            (-r * (a.cos() - h.cos()), -r * a.sin(), r * a.cos())
        }
    }
}

/// What the reference does outside the cutting windows (inside them it is always the arc of
/// eq. 4).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// Eqs. 4–5: N oscillations per revolution, the return half the mirrored arc (C1).
    Paper,
    /// N oscillations per revolution, the return half a quintic (C2).
    Smooth,
    /// The arc only in each edge's window; quintic transitions of this angle (rad) before and
    /// after it; at rest elsewhere (C2).
    Windowed {
        /// Transition angle, rad.
        transition: f64,
    },
}

impl Shape {
    /// Parse the configuration's name: `paper`, `smooth` or `windowed` (with the transition
    /// angle, rad, for the latter).
    pub fn from_name(name: &str, transition: f64) -> Result<Shape, TrajectoryError> {
        match name {
            "paper" => Ok(Shape::Paper),
            "smooth" => Ok(Shape::Smooth),
            "windowed" => Ok(Shape::Windowed { transition }),
            other => Err(TrajectoryError::Invalid(format!(
                "unknown shape '{other}' (paper, smooth, windowed)"
            ))),
        }
    }

    /// The configuration's name.
    pub fn name(&self) -> &'static str {
        match self {
            Shape::Paper => "paper",
            Shape::Smooth => "smooth",
            Shape::Windowed { .. } => "windowed",
        }
    }
}

/// Position, first and second derivative of the quintic on [0, w] that starts at
/// `a` = (y, y', y'') and ends at `b`, at s ∈ [0, w] (derivatives with respect to s).
#[inline]
pub fn quintic(s: f64, w: f64, a: (f64, f64, f64), b: (f64, f64, f64)) -> (f64, f64, f64) {
    // y = a0 + a1 s + a2 s²/2 + c3 s³ + c4 s⁴ + c5 s⁵ with the end conditions solved in
    // closed form (the standard quintic Hermite basis).
    let (y0, v0, p0) = a;
    let (y1, v1, p1) = b;
    let w2 = w * w;
    let dy = y1 - y0 - v0 * w - 0.5 * p0 * w2;
    let dv = v1 - v0 - p0 * w;
    let dp = p1 - p0;
    let c3 = (10.0 * dy - 4.0 * dv * w + 0.5 * dp * w2) / (w2 * w);
    let c4 = (-15.0 * dy + 7.0 * dv * w - dp * w2) / (w2 * w2);
    let c5 = (6.0 * dy - 3.0 * dv * w + 0.5 * dp * w2) / (w2 * w2 * w);
    let y = y0 + s * (v0 + s * (0.5 * p0 + s * (c3 + s * (c4 + s * c5))));
    let v = v0 + s * (p0 + s * (3.0 * c3 + s * (4.0 * c4 + s * 5.0 * c5)));
    let p = p0 + s * (6.0 * c3 + s * (12.0 * c4 + s * 20.0 * c5));
    (y, v, p)
}

/// Lag compensation gains of §4.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LagCompensation {
    /// Lead of the future angle in sampling periods (φ_f = φ + k1 T_a ω).
    pub k1: f64,
    /// Blend of the position (and velocity) reference towards the future one.
    pub k2: f64,
    /// Blend of the acceleration reference towards the future one.
    pub k3: f64,
}

/// How the reference makes up for the delay between a demanded acceleration and the force
/// that produces it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Lead {
    /// §4 of the paper: the reference blended towards its value at φ + k1 T_a ω, position
    /// and velocity with k2, acceleration with k3 ([`LagCompensation`]); the gains hold at
    /// the operating point they were tuned for.
    Paper,
    /// The inverse of the controller's own loop model. From a demanded acceleration to the
    /// force that acts, the loop is a delay θ (sensor frames, compute and duty frames, then
    /// one period over which the current loop's model feed-forward moves the current to its
    /// new reference: θ = loop delay + T_a). With the imposed error dynamics
    /// a = a_ff + a1 (v_r − v) + a0 (y_r − y), a1 = λ1 + λ2, a0 = λ1 λ2, the rotor obeys
    /// s²Y = e^{−sθ} [A_ff + (a1 s + a0)(Y_r − Y)]. Choosing A_ff = e^{sθ} s² Y_r (the ideal
    /// acceleration θ ahead) with y_r, v_r unshifted gives
    /// (s² + e^{−sθ}(a1 s + a0))(Y − Y_r) = 0: Y = Y_r at every frequency once the stable
    /// error dynamics have decayed, so at any speed, N, number of edges and radius, with
    /// nothing to tune (the paper's k1 = θ/T_a, k2 = 0, k3 = 1).
    Model {
        /// The force path's delay θ, s.
        delay: f64,
    },
}

/// Reference of one axis: position, velocity, acceleration.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Reference {
    /// Position, m.
    pub y: f64,
    /// Velocity, m/s.
    pub v: f64,
    /// Acceleration, m/s².
    pub a: f64,
}

/// The running trajectory generator.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Geometry.
    pub geometry: Geometry,
    /// Angle of the start of cutting window 1 relative to the encoder zero, rad.
    pub angle_offset: f64,
    /// Shape outside the cutting windows.
    pub shape: Shape,
    /// Lag compensation gains of the paper's method (used when `compensate` with
    /// [`Lead::Paper`]).
    pub comp: LagCompensation,
    /// How the reference is led when `compensate`.
    pub lead: Lead,
    /// Use the lag compensation.
    pub compensate: bool,
    /// Sampling period T_a, s.
    pub period: f64,
    /// Ramp time of the amplitude in and out, s.
    pub ramp_time: f64,
    /// Current amplitude factor in [0, 1].
    pub scale: f64,
    /// Target amplitude factor (1 while tracking, 0 when stopping).
    pub target: f64,
    /// The harmonic prefilter's correction, subtracted from the ideal reference before the
    /// lead (so it passes through the same loop as the reference it corrects; see
    /// [`crate::prefilter`]).
    pub prefilter: Harmonics,
    /// The learning compensation's correction (a series in the spin angle), subtracted in
    /// [`Trajectory::reference`] (see [`crate::learning`]).
    pub learned: Fourier,
}

impl Trajectory {
    /// A trajectory, amplitude at zero.
    pub fn new(geometry: Geometry, angle_offset: f64, period: f64) -> Trajectory {
        Trajectory {
            geometry,
            angle_offset,
            shape: Shape::Paper,
            comp: LagCompensation::default(),
            lead: Lead::Paper,
            compensate: false,
            period,
            ramp_time: 0.05,
            scale: 0.0,
            target: 0.0,
            prefilter: Harmonics::default(),
            learned: Fourier::default(),
        }
    }

    /// The order m of the rotation at which the shape repeats (its fundamental): N for the
    /// shapes that oscillate N times a revolution, the number of edges for the windowed one.
    pub fn fundamental_order(&self) -> u32 {
        match self.shape {
            Shape::Paper | Shape::Smooth => self.geometry.n().round() as u32,
            Shape::Windowed { .. } => self.geometry.edges,
        }
    }

    /// The trajectory angle p (from the start of window 1) at spin angle φ, in [0, 2π).
    #[inline]
    pub fn phase(&self, phi: f64) -> f64 {
        (phi - self.angle_offset).rem_euclid(TAU)
    }

    /// The ideal y(φ), dy/dφ, d²y/dφ² of this trajectory's shape at spin angle φ.
    #[inline]
    pub fn ideal(&self, phi: f64) -> (f64, f64, f64) {
        self.geometry.shape_of(self.shape, phi - self.angle_offset)
    }

    /// Reference at spin angle φ and speed ω without ramp or lead: the ideal one minus the
    /// prefilter's correction.
    #[inline]
    pub fn raw(&self, phi: f64, omega: f64) -> Reference {
        let (y, dy, ddy) = self.ideal(phi);
        let (c, dc, ddc) = self.prefilter.eval(phi - self.angle_offset);
        Reference {
            y: y - c,
            v: omega * (dy - dc),
            a: omega * omega * (ddy - ddc),
        }
    }

    /// Reference at φ, ω with lag compensation (if on) and the amplitude factor.
    #[inline]
    pub fn reference(&self, phi: f64, omega: f64) -> Reference {
        let mut r = self.raw(phi, omega);
        if self.compensate {
            match self.lead {
                Lead::Paper => {
                    let c = self.comp;
                    let f = self.raw(phi + c.k1 * self.period * omega, omega);
                    r.y += c.k2 * (f.y - r.y);
                    r.v += c.k2 * (f.v - r.v);
                    r.a += c.k3 * (f.a - r.a);
                }
                Lead::Model { delay } => r.a = self.raw(phi + delay * omega, omega).a,
            }
        }
        // The learner's correction: through the model lead like the reference it corrects (its
        // acceleration θ ahead, so the prefilter's identified response holds for it); with the
        // paper's blend or without compensation it is subtracted as it is (the blend's
        // response at the learned orders is not identified, and the learner assumes ≈ 1).
        if self.learned.orders() > 0 {
            let lead = match self.lead {
                Lead::Model { delay } if self.compensate => delay,
                _ => 0.0,
            };
            let (l, dl, _) = self.learned.eval(phi);
            let ddl = self.learned.eval(phi + lead * omega).2;
            r.y -= l;
            r.v -= omega * dl;
            r.a -= omega * omega * ddl;
        }
        // The amplitude factor follows a smooth (raised-cosine) ramp.
        let s = smooth_step(self.scale);
        Reference {
            y: s * r.y,
            v: s * r.v,
            a: s * r.a,
        }
    }

    /// Advance the amplitude ramp by one period.
    pub fn step_ramp(&mut self) {
        let step = if self.ramp_time > 0.0 {
            self.period / self.ramp_time
        } else {
            1.0
        };
        if self.scale < self.target {
            self.scale = (self.scale + step).min(self.target);
        } else if self.scale > self.target {
            self.scale = (self.scale - step).max(self.target);
        }
    }

    /// True when the amplitude is fully ramped out.
    pub fn idle(&self) -> bool {
        self.scale == 0.0 && self.target == 0.0
    }
}

/// C1 smooth step on [0, 1]: ½ (1 − cos πs).
#[inline]
pub fn smooth_step(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    0.5 * (1.0 - (PI * s).cos())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> Geometry {
        Geometry::from_positions(0.0625, 50, 2).unwrap()
    }

    #[test]
    fn the_papers_numbers() {
        let g = paper();
        assert!((g.phi_l.to_degrees() - 3.6).abs() < 1e-12);
        assert!((g.chord() - 3.93e-3).abs() < 0.005e-3, "{}", g.chord());
        assert!(
            (g.amplitude() - 30.84e-6).abs() < 0.005e-6,
            "{}",
            g.amplitude()
        );
        let omega = 100.0 / 60.0 * TAU;
        assert!((g.frequency(omega) - 83.33).abs() < 0.01);
        assert!((TAU * g.frequency(omega) - 523.6).abs() < 0.05);
        assert!((g.peak_acceleration(omega) - 6.85).abs() < 0.01);
        assert!((g.flat_feed(omega) * 60.0 - 0.785).abs() < 0.001);
        assert!(Geometry::from_positions(0.0625, 51, 2).is_err());
    }

    #[test]
    fn edge_path_is_flat_in_the_windows() {
        // Tip of edge k at angle β: y_tip = y_c + R cos β with β = π at the window centre
        // (docs/architecture.md §6 axes): flat at −R cos(φ_l/2) to < 1 nm across both windows.
        let g = paper();
        let t = Trajectory::new(g, 0.0, 250e-6);
        let omega = 10.47;
        let flat = -g.radius * (g.phi_l / 2.0).cos();
        for edge in 0..2 {
            for n in 0..=1000 {
                let p = g.phi_l * f64::from(n) / 1000.0 + f64::from(edge) * PI;
                let r = t.raw(p, omega);
                let beta = PI + (p - f64::from(edge) * PI) - g.phi_l / 2.0;
                let tip = r.y + g.radius * beta.cos();
                assert!(
                    (tip - flat).abs() < 1e-9,
                    "edge {edge} p {p}: {tip} vs {flat}"
                );
            }
        }
    }

    #[test]
    fn the_model_lead_advances_only_the_acceleration_by_the_delay() {
        // Lead::Model: y and ẏ are the ideal ones at φ, ÿ the ideal one at φ + ω θ (the
        // inverse of a pure delay θ in the force path, derivation at Lead::Model).
        let g = paper();
        let mut t = Trajectory::new(g, 0.0, 250e-6);
        t.scale = 1.0;
        t.target = 1.0;
        t.compensate = true;
        let theta = 455e-6;
        t.lead = Lead::Model { delay: theta };
        let omega = 10.47;
        for n in 0..50 {
            let phi = 0.01 * f64::from(n);
            let r = t.reference(phi, omega);
            let now = t.raw(phi, omega);
            let ahead = t.raw(phi + omega * theta, omega);
            assert_eq!((r.y, r.v), (now.y, now.v));
            assert_eq!(r.a, ahead.a);
        }
        // Equivalent to the paper's form with k1 = θ/T_a, k2 = 0, k3 = 1.
        let mut p = t.clone();
        p.lead = Lead::Paper;
        p.comp = LagCompensation {
            k1: theta / 250e-6,
            k2: 0.0,
            k3: 1.0,
        };
        let (a, b) = (t.reference(0.3, omega), p.reference(0.3, omega));
        assert!((a.a - b.a).abs() < 1e-9 && a.y == b.y);
    }

    #[test]
    fn quintic_meets_its_end_conditions() {
        let (a, b, w) = ((1.0, -2.0, 3.0), (-0.5, 0.7, -4.0), 0.3);
        let s0 = quintic(0.0, w, a, b);
        let s1 = quintic(w, w, a, b);
        for (x, y) in [
            (s0.0, a.0),
            (s0.1, a.1),
            (s0.2, a.2),
            (s1.0, b.0),
            (s1.1, b.1),
            (s1.2, b.2),
        ] {
            assert!((x - y).abs() < 1e-9, "{x} vs {y}");
        }
        // Derivatives by finite differences inside.
        let d = 1e-6;
        for k in 1..10 {
            let s = w * f64::from(k) / 10.0;
            let (p, m, c) = (
                quintic(s + d, w, a, b),
                quintic(s - d, w, a, b),
                quintic(s, w, a, b),
            );
            assert!(((p.0 - m.0) / (2.0 * d) - c.1).abs() < 1e-6);
            assert!(((p.1 - m.1) / (2.0 * d) - c.2).abs() < 1e-5);
        }
    }

    /// Position, velocity and acceleration jumps of a shape over one revolution, and the
    /// lowest edge tip relative to the flat surface within ±20° of the bottom.
    fn continuity(shape: Shape) -> ([f64; 3], f64) {
        let g = paper();
        let mut jumps = [0.0f64; 3];
        let d = 1e-9;
        for k in 0..20000 {
            let p = TAU * f64::from(k) / 20000.0;
            let (a, b) = (g.shape_of(shape, p - d), g.shape_of(shape, p + d));
            jumps[0] = jumps[0].max((a.0 - b.0).abs());
            jumps[1] = jumps[1].max((a.1 - b.1).abs());
            jumps[2] = jumps[2].max((a.2 - b.2).abs());
        }
        // Tip of edge 0: y + R cos β, β = π + p − φ_l/2 (see edge_path_is_flat_in_the_windows).
        let flat = -g.radius * (g.phi_l / 2.0).cos();
        let mut low = f64::INFINITY;
        for k in -20000..=20000 {
            let p = 20f64.to_radians() * f64::from(k) / 20000.0;
            let beta = PI + p - g.phi_l / 2.0;
            low = low.min(g.shape_of(shape, p).0 + g.radius * beta.cos() - flat);
        }
        (jumps, low)
    }

    #[test]
    fn smooth_and_windowed_are_c2_with_the_same_flat_edge_path() {
        let g = paper();
        let r = g.radius;
        // Paper: C1, the acceleration jumps by 2R cos(φ_l/2) (per unit angle²).
        let (j, low) = continuity(Shape::Paper);
        assert!(j[0] < 1e-10 && j[1] < 1e-8, "{j:?}");
        assert!(
            (j[2] - 2.0 * r * (g.phi_l / 2.0).cos()).abs() < 1e-6,
            "{j:?}"
        );
        assert!(low > -1e-9, "{low}");
        for shape in [
            Shape::Smooth,
            Shape::Windowed {
                transition: g.phi_l,
            },
            Shape::Windowed {
                transition: 3.0 * g.phi_l,
            },
        ] {
            let (j, low) = continuity(shape);
            assert!(
                j[0] < 1e-10 && j[1] < 1e-8 && j[2] < 1e-6,
                "{shape:?}: {j:?}"
            );
            // The tip never dips below the flat surface near the bottom.
            assert!(low > -1e-9, "{shape:?}: {low}");
            // Inside the windows: the arc exactly.
            for e in 0..2 {
                for n in 0..=100 {
                    let p = g.phi_l * f64::from(n) / 100.0 * 0.999 + f64::from(e) * PI;
                    let (a, b) = (g.shape_of(shape, p), g.arc(p - f64::from(e) * PI));
                    assert!((a.0 - b.0).abs() < 1e-15 && (a.2 - b.2).abs() < 1e-12);
                }
            }
        }
        // Windowed: at rest away from the windows.
        let w = Shape::Windowed {
            transition: g.phi_l,
        };
        assert_eq!(g.shape_of(w, PI / 2.0), (0.0, 0.0, 0.0));
        assert!(Shape::from_name("windowed", 0.1).is_ok() && Shape::from_name("x", 0.0).is_err());
    }

    #[test]
    fn derivatives_match_finite_differences_and_the_paper() {
        let g = paper();
        let t = Trajectory::new(g, 0.3, 250e-6);
        let omega = 10.47;
        let dt = 1e-7;
        for k in 0..200 {
            let phi = 0.3 + f64::from(k) * 0.00091;
            let r = t.raw(phi, omega);
            // Skip the kinks at the half-period boundaries (ÿ switches sign there).
            let p = (phi - 0.3).rem_euclid(2.0 * g.phi_l);
            if (p - g.phi_l).abs() < 1e-4 || p < 1e-4 || 2.0 * g.phi_l - p < 1e-4 {
                continue;
            }
            let ahead = t.raw(phi + omega * dt, omega);
            let behind = t.raw(phi - omega * dt, omega);
            let v = (ahead.y - behind.y) / (2.0 * dt);
            let a = (ahead.y - 2.0 * r.y + behind.y) / (dt * dt);
            assert!((v - r.v).abs() < 1e-6, "{v} {}", r.v);
            assert!(
                (a - r.a).abs() < 1e-2 * omega * omega * g.radius,
                "{a} {}",
                r.a
            );
            if p < g.phi_l {
                // §3.6 as printed.
                assert!((r.v - omega * g.radius * (g.phi_l / 2.0 - p).sin()).abs() < 1e-12);
                assert!((r.a + omega * omega * g.radius * (g.phi_l / 2.0 - p).cos()).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn compensation_leads_and_ramp_scales() {
        let g = paper();
        let mut t = Trajectory::new(g, 0.0, 250e-6);
        let omega = 10.47;
        t.compensate = true;
        t.comp = LagCompensation {
            k1: 2.0,
            k2: 1.0,
            k3: 1.0,
        };
        t.scale = 1.0;
        t.target = 1.0;
        let phi = 0.01;
        let lead = t.raw(phi + 2.0 * 250e-6 * omega, omega);
        let r = t.reference(phi, omega);
        assert!((r.y - lead.y).abs() < 1e-15 && (r.a - lead.a).abs() < 1e-12);
        t.scale = 0.5;
        assert!((t.reference(phi, omega).y - 0.5 * lead.y).abs() < 1e-15);
        t.target = 0.0;
        t.ramp_time = 0.001;
        for _ in 0..4 {
            t.step_ramp();
        }
        assert!(t.idle());
    }
}
