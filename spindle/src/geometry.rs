//! Magnet geometry, gaps, force law (eq. 7), its inverse, and coil inductance.
//!
//! Coil numbering (also the DBC's `Duty1..8` / `CoilCur1..8`): 1–3 front radial bearing
//! (α = 0°, 120°, 240°), 4–6 rear radial bearing, 7 axial magnet pulling towards +x,
//! 8 axial magnet pulling towards −x. In code the index is 0-based.

use crate::Spindle;

/// Number of radial magnets (3 per bearing).
pub const RADIAL_MAGNETS: usize = 6;
/// Number of coils (6 radial + 2 axial).
pub const COILS: usize = 8;

/// Which bearing a magnet belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bearing {
    /// Front radial bearing.
    Front,
    /// Rear radial bearing.
    Rear,
    /// Axial bearing.
    Axial,
}

/// Radial or axial magnet constants.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Magnets of the radial bearings.
    Radial,
    /// Magnets of the axial bearing.
    Axial,
}

/// Rotor pose: axial x, radial y, z (m) and tilts ψ, θ (rad).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    /// Axial position, m.
    pub x: f64,
    /// Vertical position, m.
    pub y: f64,
    /// Horizontal position, m.
    pub z: f64,
    /// Tilt ψ (z(a) = z − a ψ), rad.
    pub psi: f64,
    /// Tilt θ (y(a) = y + a θ), rad.
    pub theta: f64,
}

impl Pose {
    /// This pose moved on by `rate` (the pose's time derivative) over `dt` seconds.
    #[inline]
    pub fn advanced(&self, rate: &Pose, dt: f64) -> Pose {
        Pose {
            x: self.x + rate.x * dt,
            y: self.y + rate.y * dt,
            z: self.z + rate.z * dt,
            psi: self.psi + rate.psi * dt,
            theta: self.theta + rate.theta * dt,
        }
    }

    /// Radial displacement (y, z) of the rotor axis where it crosses the stator plane at
    /// axial position `a` (from the centred rotor's centre of mass).
    #[inline]
    pub fn at(&self, a: f64) -> (f64, f64) {
        let r = a - self.x;
        (self.y + r * self.theta, self.z - r * self.psi)
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Constants {
    mu: f64,
    gap: f64,
    leakage: f64,
    saturation: Option<f64>,
}

impl Constants {
    /// The unsaturated laws at current `i` and reciprocal gap `r` = 1/g: force μ i² r²
    /// (eq. 7) and, of λ = (2μ r + L_leak) i, ∂λ/∂i and ∂λ/∂g. Taking 1/g as given lets one
    /// division serve force and flux, and eight of them go in one pass ([`Magnets::all`]).
    #[inline]
    fn linear(&self, i: f64, r: f64) -> MagnetState {
        let l = 2.0 * self.mu * r;
        MagnetState {
            force: self.mu * i * i * (r * r),
            lambda: l * i + self.leakage * i,
            dldi: l + self.leakage,
            dldg: -l * i * r,
        }
    }
}

/// One magnet's force and flux linkage at a current and gap (see [`Magnets::force`],
/// [`Magnets::flux`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MagnetState {
    /// Attractive force, N.
    pub force: f64,
    /// Flux linkage λ, Wb.
    pub lambda: f64,
    /// ∂λ/∂i (differential inductance), H.
    pub dldi: f64,
    /// ∂λ/∂g, Wb/m.
    pub dldg: f64,
}

/// All magnets of one spindle.
#[derive(Clone, Debug, PartialEq)]
pub struct Magnets {
    radial: Constants,
    axial: Constants,
    /// Pull directions (n_y, n_z) of magnets 1–3 of a radial bearing.
    pub normals: [(f64, f64); 3],
    /// Axial position of the front and rear radial bearing, m.
    pub planes: [f64; 2],
}

impl Magnets {
    /// The magnets of a spindle description.
    pub fn new(s: &Spindle) -> Magnets {
        let c = |m: &crate::MagnetSpec| Constants {
            mu: m.mu,
            gap: m.air_gap,
            leakage: m.leakage_inductance,
            saturation: m.saturation_current,
        };
        let n = |a: f64| (a.cos(), -a.sin());
        Magnets {
            radial: c(&s.radial),
            axial: c(&s.axial),
            normals: [
                n(s.magnet_angles[0]),
                n(s.magnet_angles[1]),
                n(s.magnet_angles[2]),
            ],
            planes: [s.layout.front_bearing, s.layout.rear_bearing],
        }
    }

    fn k(&self, kind: Kind) -> &Constants {
        match kind {
            Kind::Radial => &self.radial,
            Kind::Axial => &self.axial,
        }
    }

    /// Kind of coil `c` (0-based).
    #[inline]
    pub fn kind(c: usize) -> Kind {
        if c < RADIAL_MAGNETS {
            Kind::Radial
        } else {
            Kind::Axial
        }
    }

    /// Bearing of coil `c` (0-based).
    pub fn bearing(c: usize) -> Bearing {
        match c {
            0..=2 => Bearing::Front,
            3..=5 => Bearing::Rear,
            _ => Bearing::Axial,
        }
    }

    /// Nominal air gap of a kind, m.
    pub fn nominal_gap(&self, kind: Kind) -> f64 {
        self.k(kind).gap
    }

    /// Force constant μ of a kind, N m²/A².
    pub fn mu(&self, kind: Kind) -> f64 {
        self.k(kind).mu
    }

    /// Air gaps of all eight magnets at a pose, m (g_k = s − n_k·(y(a), z(a)); axial
    /// magnet 7 pulls towards +x, so its gap is s − x; magnet 8 the opposite).
    #[inline]
    pub fn gaps(&self, p: &Pose) -> [f64; COILS] {
        let mut g = [0.0; COILS];
        for (j, &a) in self.planes.iter().enumerate() {
            let (yj, zj) = p.at(a);
            for (k, &(ny, nz)) in self.normals.iter().enumerate() {
                g[3 * j + k] = self.radial.gap - (ny * yj + nz * zj);
            }
        }
        g[6] = self.axial.gap - p.x;
        g[7] = self.axial.gap + p.x;
        g
    }

    /// Force magnitude (attractive, ≥ 0) of a magnet of `kind` with current `i` at gap `g`:
    /// μ i²/g² (eq. 7), or the saturating law derived from the same co-energy when a
    /// saturation current is configured.
    #[inline]
    pub fn force(&self, kind: Kind, i: f64, g: f64) -> f64 {
        let k = self.k(kind);
        match k.saturation {
            None => k.linear(i, 1.0 / g).force,
            Some(isat) => {
                // λ(i, g) = (2μ i_sat/s) tanh(u), u = i s/(i_sat g) (flux density limited);
                // co-energy W' = 2μ (i_sat/s)² g ln cosh u; F = −∂W'/∂g
                // = 2μ (i_sat/s)² (u tanh u − ln cosh u) → μ i²/g² for small u.
                let a = isat / k.gap;
                let u = i / (a * g);
                2.0 * k.mu * a * a * (u * u.tanh() - ln_cosh(u))
            }
        }
    }

    /// Current that makes force `f` (≥ 0) at gap `g` with the unsaturated law (eq. 7
    /// inverted): i = g √(F/μ). Negative requests give 0.
    #[inline]
    pub fn current_for_force(&self, kind: Kind, f: f64, g: f64) -> f64 {
        g * (f.max(0.0) / self.k(kind).mu).sqrt()
    }

    /// Inductance L(g) = 2μ/g + L_leak at small current, H.
    pub fn inductance(&self, kind: Kind, g: f64) -> f64 {
        // ∂λ/∂i of `Constants::linear`, but with 2μ/g divided directly: the controller's
        // current-loop gains are set from it, and 2μ·(1/g) rounds differently.
        let k = self.k(kind);
        2.0 * k.mu / g + k.leakage
    }

    /// Flux linkage λ(i, g) and its partial derivatives ∂λ/∂i (differential inductance)
    /// and ∂λ/∂g, for the coil equation dλ/dt = u − R i.
    #[inline]
    pub fn flux(&self, kind: Kind, i: f64, g: f64) -> (f64, f64, f64) {
        let k = self.k(kind);
        match k.saturation {
            None => {
                let m = k.linear(i, 1.0 / g);
                (m.lambda, m.dldi, m.dldg)
            }
            Some(isat) => {
                let a = isat / k.gap;
                let u = i / (a * g);
                let t = u.tanh();
                let sech2 = 1.0 - t * t;
                let lam = 2.0 * k.mu * a * t + k.leakage * i;
                let dldi = 2.0 * k.mu / g * sech2 + k.leakage;
                let dldg = -2.0 * k.mu * i / (g * g) * sech2;
                (lam, dldi, dldg)
            }
        }
    }

    /// All eight magnets at currents `i` (A) and gaps `g` (m): the values of
    /// [`Magnets::force`] and [`Magnets::flux`], bit for bit. Without saturation the eight
    /// reciprocal gaps are taken in one pass first: eight divisions that depend on nothing
    /// but the gaps, so they overlap in the divider instead of each waiting in its coil's
    /// chain (scalar `divsd` on the x86-64 baseline; the plant evaluates this four times a
    /// substep).
    #[inline]
    pub fn all(&self, i: &[f64; COILS], g: &[f64; COILS]) -> [MagnetState; COILS] {
        let mut out = [MagnetState::default(); COILS];
        if self.radial.saturation.is_none() && self.axial.saturation.is_none() {
            let mut r = [0.0; COILS];
            for (r, g) in r.iter_mut().zip(g) {
                *r = 1.0 / g;
            }
            for (c, o) in out.iter_mut().enumerate() {
                *o = self.k(Self::kind(c)).linear(i[c], r[c]);
            }
        } else {
            for (c, o) in out.iter_mut().enumerate() {
                let kind = Self::kind(c);
                let (lambda, dldi, dldg) = self.flux(kind, i[c], g[c]);
                *o = MagnetState {
                    force: self.force(kind, i[c], g[c]),
                    lambda,
                    dldi,
                    dldg,
                };
            }
        }
        out
    }

    /// Radial bearing forces (F_y, F_z) of one bearing from its three magnet forces:
    /// Σ F_k n_k (with α = 0/120/240°: F_y = F1 − (F2+F3)/2, F_z = (√3/2)(F3 − F2)).
    #[inline]
    pub fn bearing_force(&self, f: &[f64]) -> (f64, f64) {
        let mut fy = 0.0;
        let mut fz = 0.0;
        for (k, &(ny, nz)) in self.normals.iter().enumerate() {
            fy += f[k] * ny;
            fz += f[k] * nz;
        }
        (fy, fz)
    }
}

/// ln cosh u without overflow.
#[inline]
fn ln_cosh(u: f64) -> f64 {
    let a = u.abs();
    a + (-2.0 * a).exp().ln_1p() - std::f64::consts::LN_2
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nominal() -> (Spindle, Magnets) {
        let s = Spindle::nominal();
        let m = s.magnets();
        (s, m)
    }

    #[test]
    fn normals_give_the_design_resolution() {
        let (_, m) = nominal();
        let f = [7.0, 3.0, 5.0];
        let (fy, fz) = m.bearing_force(&f);
        assert!((fy - (7.0 - 4.0)).abs() < 1e-12);
        assert!((fz - 3f64.sqrt() / 2.0 * (5.0 - 3.0)).abs() < 1e-12);
    }

    #[test]
    fn gaps_at_centre_and_moved_up() {
        let (_, m) = nominal();
        let g = m.gaps(&Pose::default());
        assert!(g.iter().all(|&g| (g - 0.5e-3).abs() < 1e-15));
        // Up by 0.1 mm: magnet 1 gap 0.4 mm, magnets 2, 3 open by 0.05 mm.
        let g = m.gaps(&Pose {
            y: 0.1e-3,
            ..Pose::default()
        });
        assert!((g[0] - 0.4e-3).abs() < 1e-15 && (g[1] - 0.55e-3).abs() < 1e-15);
        // Tilt θ lifts the front (+a) and lowers the rear.
        let g = m.gaps(&Pose {
            theta: 1e-3,
            ..Pose::default()
        });
        assert!((g[0] - 0.3e-3).abs() < 1e-12 && (g[3] - 0.7e-3).abs() < 1e-12);
    }

    #[test]
    fn all_eight_at_once_are_force_and_flux_bit_for_bit() {
        let (mut s, _) = nominal();
        let mut rng = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 11) as f64 / (1u64 << 53) as f64
        };
        for sat in [None, Some(3.0)] {
            s.radial.saturation_current = sat;
            s.axial.saturation_current = sat;
            s.radial.leakage_inductance = 1e-3;
            let m = s.magnets();
            for _ in 0..1000 {
                let i: [f64; COILS] = std::array::from_fn(|_| 10.0 * next() - 5.0);
                let g: [f64; COILS] = std::array::from_fn(|_| 1e-6 + 1e-3 * next());
                for (c, got) in m.all(&i, &g).iter().enumerate() {
                    let kind = Magnets::kind(c);
                    let (lambda, dldi, dldg) = m.flux(kind, i[c], g[c]);
                    let want = MagnetState {
                        force: m.force(kind, i[c], g[c]),
                        lambda,
                        dldi,
                        dldg,
                    };
                    assert_eq!(*got, want, "coil {c} at {} A, {} m", i[c], g[c]);
                }
            }
        }
    }

    #[test]
    fn inverse_force_law_round_trips() {
        let (_, m) = nominal();
        for &g in &[0.3e-3, 0.5e-3, 0.7e-3] {
            for &f in &[0.0, 1.0, 20.0, 69.05, 300.0] {
                let i = m.current_for_force(Kind::Radial, f, g);
                let back = m.force(Kind::Radial, i, g);
                assert!((back - f).abs() <= 1e-9 * f.max(1.0), "{f} {g} {back}");
            }
        }
    }

    #[test]
    fn hovering_currents_match_design() {
        // Magnet 1 carries F_0 + mg/2, magnets 2 and 3 F_0 (allocation with F_z = 0).
        let (s, m) = nominal();
        let i1 = m.current_for_force(Kind::Radial, s.radial.bias_force + s.weight() / 2.0, 0.5e-3);
        let i2 = m.current_for_force(Kind::Radial, s.radial.bias_force, 0.5e-3);
        assert!((i1 - 2.19).abs() < 0.005, "{i1}");
        assert!((i2 - 1.18).abs() < 0.005, "{i2}");
    }

    #[test]
    fn force_is_minus_derivative_of_coenergy() {
        // Independent check of force/inductance consistency: numerically integrate λ di to
        // get the co-energy, differentiate in g, compare with the force law (both laws).
        let (mut s, _) = nominal();
        for sat in [None, Some(3.0)] {
            s.radial.saturation_current = sat;
            s.radial.leakage_inductance = if sat.is_some() { 1e-3 } else { 0.0 };
            let m = s.magnets();
            let coenergy = |i: f64, g: f64| {
                let n = 4000;
                let h = i / n as f64;
                (0..n)
                    .map(|k| {
                        let a = k as f64 * h;
                        let b = a + h;
                        let mid = 0.5 * (a + b);
                        // Simpson on each cell.
                        (m.flux(Kind::Radial, a, g).0
                            + 4.0 * m.flux(Kind::Radial, mid, g).0
                            + m.flux(Kind::Radial, b, g).0)
                            * h
                            / 6.0
                    })
                    .sum::<f64>()
            };
            for &(i, g) in &[(2.0, 0.5e-3), (4.5, 0.35e-3)] {
                let dg = 1e-8;
                let f_num = -(coenergy(i, g + dg) - coenergy(i, g - dg)) / (2.0 * dg);
                let f = m.force(Kind::Radial, i, g);
                assert!((f - f_num).abs() / f < 1e-5, "sat {sat:?}: {f} vs {f_num}");
                // ∂λ/∂i and ∂λ/∂g against central differences.
                let (_, dldi, dldg) = m.flux(Kind::Radial, i, g);
                let di = 1e-6;
                let n_i = (m.flux(Kind::Radial, i + di, g).0 - m.flux(Kind::Radial, i - di, g).0)
                    / (2.0 * di);
                let n_g = (m.flux(Kind::Radial, i, g + dg).0 - m.flux(Kind::Radial, i, g - dg).0)
                    / (2.0 * dg);
                assert!((dldi - n_i).abs() / n_i < 1e-6);
                assert!((dldg - n_g).abs() / n_g.abs() < 1e-5);
            }
        }
    }
}
