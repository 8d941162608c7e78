//! Rigid rotor, magnets, coils, bridges, backup bearings, spin motor and cutting forces:
//! the equations of motion and their fixed-step integration. Plain functions over plain
//! data, no I/O and no clock.
//!
//! State (20): pose q = (x, y, z, ψ, θ), its rate v, spin angle φ and speed ω, eight coil
//! currents. Equations of motion (paper §3.3, docs/architecture.md §6; signs derived below):
//!
//! ```text
//! m ẍ = F_x                       m ÿ = F_y − m g          m z̈ = F_z
//! J2 ψ̈ = T_ψ − J1 ω θ̇            J2 θ̈ = T_θ + J1 ω ψ̇      J1 ω̇ = T_motor + T_contact + T_cut
//! ```
//!
//! with T_ψ = Σ −(a − x) F_z(a), T_θ = Σ (a − x) F_y(a) for forces applied at stator plane a.
//! The gyroscopic terms follow from d/dt of the angular momentum J2 (ψ̇, θ̇) + J1 ω (θ̇, −ψ̇)
//! (y, z components) with the axis direction (1, θ, −ψ); the paper prints −J1 φ̇ ψ̇ in the
//! θ equation, which would make the gyroscopic coupling do work (the energy test below
//! fails with it); the sign here is the conservative one.
//!
//! Coils: λ(i, g) from `spindle::Magnets::flux` (all eight at once: `Magnets::all`),
//! dλ/dt = u − R i, so
//! di/dt = (u − R i − ∂λ/∂g · ġ) / (∂λ/∂i): the motion-induced voltage is included.

use crate::workpiece::{CutForce, Edges};
use spindle::{Magnets, Pose, Spindle, COILS, G};

/// Number of state variables.
pub const NX: usize = 20;
const I0: usize = 12;

/// Regularisation speed of the contact friction, m/s.
const FRICTION_SLIP: f64 = 1e-3;

/// Inputs held constant over one integration substep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Inputs {
    /// Bridge duty cycles in [−1, 1].
    pub duty: [f64; COILS],
    /// Bridge switching (false: all transistors off, current freewheels into the DC link).
    pub bridge_on: [bool; COILS],
    /// Coil open circuit (current forced to zero).
    pub coil_open: [bool; COILS],
    /// DC-link voltage, V.
    pub dc_link: f64,
    /// Spin speed setpoint, rad/s.
    pub speed_setpoint: f64,
    /// Spin acceleration limit requested by the host, rad/s² (0: the motor's own).
    pub accel_limit: f64,
    /// Extra force on the tool (y, z), N (a knot in the wood).
    pub extra_force: (f64, f64),
    /// Extra unbalance at the tool plane, kg m.
    pub extra_unbalance: f64,
    /// Cutting force on the tool and torque on the spin, held over a substep (the plant
    /// evaluates it from the board at the start of each substep).
    pub cut: CutForce,
}

impl Inputs {
    /// Bridges on with zero duty, nominal DC link, spindle at rest.
    pub fn idle(s: &Spindle) -> Inputs {
        Inputs {
            duty: [0.0; COILS],
            bridge_on: [true; COILS],
            coil_open: [false; COILS],
            dc_link: s.drive.dc_link,
            speed_setpoint: 0.0,
            accel_limit: 0.0,
            extra_force: (0.0, 0.0),
            extra_unbalance: 0.0,
            cut: CutForce::default(),
        }
    }
}

/// Generalised forces on the rotor (F_x, F_y, F_z, T_ψ, T_θ) and the torque on the spin,
/// summed over one evaluation.
#[derive(Clone, Copy, Debug, Default)]
struct Wrench {
    x: f64,
    y: f64,
    z: f64,
    psi: f64,
    theta: f64,
    spin: f64,
}

/// Forces of the last derivative evaluation (for telemetry and tests).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Forces {
    /// Magnet forces (attractive magnitudes), N.
    pub magnet: [f64; COILS],
    /// Bearing forces F_yf, F_zf, F_yr, F_zr, F_x (sum of each bearing's magnets), N.
    pub bearing: [f64; 5],
    /// Cutting force and torque.
    pub cut: CutForce,
    /// Backup-bearing contact: front, rear, axial.
    pub contact: [bool; 3],
    /// Normal contact force: front, rear, axial, N.
    pub contact_force: [f64; 3],
}

/// The model: parameters in the form the derivative uses.
#[derive(Clone, Debug)]
pub struct Model {
    /// The spindle description (true machine).
    pub spindle: Spindle,
    /// Magnets.
    pub magnets: Magnets,
    /// Tool edges.
    pub edges: Edges,
    m: f64,
    j1: f64,
    j2: f64,
    r_coil: [f64; COILS],
    backup_planes: [f64; 2],
    /// The probes' target runout as [`Runout::at`] evaluates it: made from
    /// `spindle.sensors.runout` by [`Model::new`] (like `magnets`, not updated if that field
    /// is changed afterwards).
    runout: Vec<Runout>,
}

/// One harmonic of a probe's target runout, a cos(h φ + p), kept as (probe, h, a cos p,
/// a sin p): a cos(h φ + p) = (a cos p) cos h φ − (a sin p) sin h φ, where cos h φ and sin h φ
/// come from one sin_cos of φ for all harmonics (the plant evaluates this every substep).
#[derive(Clone, Debug)]
struct Runout {
    probe: usize,
    harmonic: u32,
    a_cos_p: f64,
    a_sin_p: f64,
}

impl Runout {
    /// The displacement a cos(h φ + p), m, from (sin φ, cos φ).
    #[inline]
    fn at(&self, (s1, c1): (f64, f64)) -> f64 {
        let (sh, ch) = rotate_n((s1, c1), self.harmonic);
        self.a_cos_p * ch - self.a_sin_p * sh
    }
}

/// (sin n φ, cos n φ) from (sin φ, cos φ): the rotation by φ applied n times, by squaring
/// (log₂ n complex products instead of n; the relative error still grows about as n times
/// that of sin φ, which working from sin_cos φ cannot avoid: 1e-16 at n = 2, 1e-13 at
/// n = 4096).
#[inline]
fn rotate_n((s1, c1): (f64, f64), mut n: u32) -> (f64, f64) {
    let (mut s, mut c) = (0.0, 1.0);
    let (mut bs, mut bc) = (s1, c1);
    while n > 0 {
        if n & 1 == 1 {
            (s, c) = (s * bc + c * bs, c * bc - s * bs);
        }
        (bs, bc) = (2.0 * bs * bc, bc * bc - bs * bs);
        n >>= 1;
    }
    (s, c)
}

impl Model {
    /// The model of a spindle.
    pub fn new(s: &Spindle) -> Model {
        let mut r_coil = [s.radial.resistance; COILS];
        r_coil[6] = s.axial.resistance;
        r_coil[7] = s.axial.resistance;
        Model {
            spindle: s.clone(),
            magnets: s.magnets(),
            edges: Edges::new(&s.tool),
            m: s.rotor.mass,
            j1: s.rotor.spin_inertia,
            j2: s.rotor.transverse_inertia,
            r_coil,
            backup_planes: [s.layout.front_backup, s.layout.rear_backup],
            runout: s
                .sensors
                .runout
                .iter()
                .map(|r| Runout {
                    probe: r.probe,
                    harmonic: r.harmonic,
                    a_cos_p: r.amplitude * r.phase.cos(),
                    a_sin_p: r.amplitude * r.phase.sin(),
                })
                .collect(),
        }
    }

    /// Each probe's target runout at spin angle `phi` (rad), added to `v` (front y, front z,
    /// rear y, rear z, axial), m.
    #[inline]
    pub fn add_runout(&self, phi: f64, v: &mut [f64]) {
        if self.runout.is_empty() {
            return;
        }
        let sc = phi.sin_cos();
        for r in &self.runout {
            v[r.probe] += r.at(sc);
        }
    }

    /// State of a rotor resting on the backup bearings (static contact equilibrium), at
    /// rest, no current.
    pub fn resting(&self) -> [f64; NX] {
        let b = &self.spindle.backup;
        let mut x = [0.0; NX];
        x[1] = -b.radial_clearance - self.m * G / (2.0 * b.stiffness);
        x
    }

    /// Pose of a state.
    #[inline]
    pub fn pose(x: &[f64; NX]) -> Pose {
        Pose {
            x: x[0],
            y: x[1],
            z: x[2],
            psi: x[3],
            theta: x[4],
        }
    }

    /// Pose rates of a state (as a Pose of velocities).
    #[inline]
    pub fn rates(x: &[f64; NX]) -> Pose {
        Pose {
            x: x[5],
            y: x[6],
            z: x[7],
            psi: x[8],
            theta: x[9],
        }
    }

    /// Radial velocity (ẏ, ż) of the rotor axis at stator plane a.
    #[inline]
    fn plane_velocity(p: &Pose, v: &Pose, a: f64) -> (f64, f64) {
        let r = a - p.x;
        (
            v.y + r * v.theta - v.x * p.theta,
            v.z - r * v.psi + v.x * p.psi,
        )
    }

    /// Bridge output voltage for coil `c` with current `i`.
    #[inline]
    fn bridge_voltage(&self, c: usize, i: f64, inp: &Inputs) -> f64 {
        let d = &self.spindle.drive;
        if !inp.bridge_on[c] {
            // Freewheeling through the diodes against the DC link until the current is zero.
            return if i > 1e-9 {
                -inp.dc_link
            } else if i < -1e-9 {
                inp.dc_link
            } else {
                0.0
            };
        }
        let mut u = inp.duty[c].clamp(-1.0, 1.0) * inp.dc_link;
        if d.dead_time > 0.0 && i != 0.0 {
            // Each of the two switching edges per PWM period loses the dead time against
            // the current's direction.
            u -= i.signum() * 2.0 * d.dead_time * d.pwm_frequency * inp.dc_link;
        }
        u
    }

    /// Time derivative of the state; fills `f` with this evaluation's forces.
    #[inline]
    pub fn derivative(&self, _t: f64, x: &[f64; NX], inp: &Inputs, f: &mut Forces) -> [f64; NX] {
        let s = &self.spindle;
        let p = Self::pose(x);
        let v = Self::rates(x);
        let omega = x[11];
        let phi = x[10];
        let mut dx = [0.0; NX];
        dx[..5].copy_from_slice(&x[5..10]);
        dx[10] = omega;

        // The eight magnets: currents, gaps (kept off zero), the gaps' rates.
        let i: [f64; COILS] = std::array::from_fn(|c| x[I0 + c]);
        let mut g = self.magnets.gaps(&p);
        for g in &mut g {
            *g = g.max(1e-6);
        }
        let mut gdot = [0.0; COILS];
        // Generalised forces on the rotor: F_x, F_y, F_z, T_ψ, T_θ.
        let mut w = Wrench::default();
        let mag = self.magnets.all(&i, &g);

        // Radial magnets.
        for (j, &a) in self.magnets.planes.iter().enumerate() {
            let r = a - p.x;
            let (vyj, vzj) = Self::plane_velocity(&p, &v, a);
            let (mut byj, mut bzj) = (0.0, 0.0);
            for (k, &(ny, nz)) in self.magnets.normals.iter().enumerate() {
                let c = 3 * j + k;
                let force = mag[c].force;
                f.magnet[c] = force;
                byj += force * ny;
                bzj += force * nz;
                gdot[c] = -(ny * vyj + nz * vzj);
            }
            f.bearing[2 * j] = byj;
            f.bearing[2 * j + 1] = bzj;
            w.y += byj;
            w.z += bzj;
            w.psi -= r * bzj;
            w.theta += r * byj;
        }
        // Axial magnets: 7 pulls towards +x (gap s − x), 8 towards −x (gap s + x).
        let mut bx = 0.0;
        for (c, sign) in [(6usize, 1.0), (7usize, -1.0)] {
            let force = mag[c].force;
            f.magnet[c] = force;
            bx += sign * force;
            gdot[c] = -sign * v.x;
        }
        f.bearing[4] = bx;
        w.x += bx;
        self.coil_rates(&i, &gdot, &mag, inp, &mut dx[I0..I0 + COILS]);

        // Backup bearings (radial, at two planes, and axial).
        self.backup_contacts(&p, &v, omega, f, &mut w);

        // Cutting force at the tool plane.
        let at = s.layout.tool;
        let rt = at - p.x;
        f.cut = inp.cut;
        let (ey, ez) = inp.extra_force;
        let (cfy, cfz) = (f.cut.fy + ey, f.cut.fz + ez);
        w.y += cfy;
        w.z += cfz;
        w.psi -= rt * cfz;
        w.theta += rt * cfy;
        w.spin += f.cut.torque;

        // Unbalance: centrifugal force m e ω² along the unbalance's direction (cos β, sin β).
        let u = &s.unbalance;
        for (me, ax, ph) in [
            (u.mass_eccentricity, u.x, u.phase),
            (inp.extra_unbalance, at, 0.0),
        ] {
            if me > 0.0 {
                let (sb, cb) = (phi + ph).sin_cos();
                let fc = me * omega * omega;
                let r = ax - p.x;
                w.y += fc * cb;
                w.z += fc * sb;
                w.psi -= r * fc * sb;
                w.theta += r * fc * cb;
            }
        }

        // Spin motor: speed loop with an acceleration limit.
        let motor = s
            .motor
            .acceleration(inp.speed_setpoint, inp.accel_limit, omega);

        dx[5] = w.x / self.m;
        dx[6] = w.y / self.m - G;
        dx[7] = w.z / self.m;
        let (gpsi, gtheta) = if s.model.gyroscopic {
            (-self.j1 * omega * v.theta, self.j1 * omega * v.psi)
        } else {
            (0.0, 0.0)
        };
        dx[8] = (w.psi + gpsi) / self.j2;
        dx[9] = (w.theta + gtheta) / self.j2;
        dx[11] = motor + w.spin / self.j1;
        dx
    }

    /// The backup bearings' contact forces (radial at two planes, axial) into `f` and `w`:
    /// penalty normal force with damping, friction against the spinning surface.
    #[inline]
    fn backup_contacts(&self, p: &Pose, v: &Pose, omega: f64, f: &mut Forces, w: &mut Wrench) {
        let s = &self.spindle;
        let b = &s.backup;
        for (j, &a) in self.backup_planes.iter().enumerate() {
            let (yj, zj) = p.at(a);
            let rr = (yj * yj + zj * zj).sqrt();
            let pen = rr - b.radial_clearance;
            f.contact[j] = pen > 0.0;
            f.contact_force[j] = 0.0;
            if pen > 0.0 {
                let (ny, nz) = (yj / rr, zj / rr);
                let (vyj, vzj) = Self::plane_velocity(p, v, a);
                let vn = vyj * ny + vzj * nz;
                let normal = (b.stiffness * pen + b.damping * vn).max(0.0);
                f.contact_force[j] = normal;
                // Tangent t = (−n_z, n_y): slip of the rotor surface along it.
                let vt = -vyj * nz + vzj * ny;
                let slip = vt + omega * s.rotor.radius;
                let ft = -b.friction * normal * (slip / FRICTION_SLIP).tanh();
                let cy = -normal * ny - ft * nz;
                let cz = -normal * nz + ft * ny;
                let r = a - p.x;
                w.y += cy;
                w.z += cz;
                w.psi -= r * cz;
                w.theta += r * cy;
                w.spin += ft * s.rotor.radius;
            }
        }
        let pen_x = p.x.abs() - b.axial_clearance;
        f.contact[2] = pen_x > 0.0;
        f.contact_force[2] = 0.0;
        if pen_x > 0.0 {
            let normal = (b.stiffness * pen_x + b.damping * v.x * p.x.signum()).max(0.0);
            f.contact_force[2] = normal;
            w.x -= p.x.signum() * normal;
        }
    }

    /// The coils' current rates di/dt = (u − R i − ∂λ/∂g ġ) / (∂λ/∂i) into `di`, from their
    /// currents `i`, the gaps' rates `gdot` and the magnets' flux `mag`. The eight divisions
    /// go in a pass of their own, independent of each other, so that they overlap.
    #[inline]
    fn coil_rates(
        &self,
        i: &[f64; COILS],
        gdot: &[f64; COILS],
        mag: &[spindle::MagnetState; COILS],
        inp: &Inputs,
        di: &mut [f64],
    ) {
        let mut num = [0.0; COILS];
        for (c, n) in num.iter_mut().enumerate() {
            let u = self.bridge_voltage(c, i[c], inp);
            *n = u - self.r_coil[c] * i[c] - mag[c].dldg * gdot[c];
        }
        let mut rate = [0.0; COILS];
        for ((r, n), m) in rate.iter_mut().zip(&num).zip(mag) {
            *r = n / m.dldi;
        }
        let limit = self.spindle.drive.current_limit;
        for (c, (d, r)) in di.iter_mut().zip(rate).enumerate() {
            // An open coil carries nothing; the drive's cycle-by-cycle current limit: the
            // bridge stops driving the current further once it reaches the limit.
            let held =
                inp.coil_open[c] || (inp.bridge_on[c] && i[c].abs() >= limit && r * i[c] > 0.0);
            *d = if held { 0.0 } else { r };
        }
    }

    /// Total energy of a state: kinetic, gravitational, magnetic (∫ i dλ) and the backup
    /// bearings' contact springs, J. Constant when no energy enters or leaves (R = 0,
    /// u = 0, no damping, no friction, no motor torque).
    pub fn energy(&self, x: &[f64; NX]) -> f64 {
        let s = &self.spindle;
        let v = Self::rates(x);
        let p = Self::pose(x);
        let kin = 0.5 * self.m * (v.x * v.x + v.y * v.y + v.z * v.z)
            + 0.5 * self.j2 * (v.psi * v.psi + v.theta * v.theta)
            + 0.5 * self.j1 * x[11] * x[11];
        let grav = self.m * G * p.y;
        let gaps = self.magnets.gaps(&p);
        let mut mag = 0.0;
        for (c, &g) in gaps.iter().enumerate() {
            let kind = Magnets::kind(c);
            let i = x[I0 + c];
            // ∫ i dλ = i λ − co-energy; for the linear law both are ½ L i².
            let (lam, _, _) = self.magnets.flux(kind, i, g);
            let n = 256;
            let h = i / n as f64;
            let coenergy: f64 = (0..n)
                .map(|k| {
                    let a = k as f64 * h;
                    (self.magnets.flux(kind, a, g).0
                        + 4.0 * self.magnets.flux(kind, a + 0.5 * h, g).0
                        + self.magnets.flux(kind, a + h, g).0)
                        * h
                        / 6.0
                })
                .sum();
            mag += i * lam - coenergy;
        }
        let b = &s.backup;
        let mut spring = 0.0;
        for &a in &self.backup_planes {
            let (yj, zj) = p.at(a);
            let pen = (yj * yj + zj * zj).sqrt() - b.radial_clearance;
            if pen > 0.0 {
                spring += 0.5 * b.stiffness * pen * pen;
            }
        }
        let pen_x = p.x.abs() - b.axial_clearance;
        if pen_x > 0.0 {
            spring += 0.5 * b.stiffness * pen_x * pen_x;
        }
        kin + grav + mag + spring
    }
}

/// One classical Runge–Kutta step of size h.
#[inline]
pub fn rk4_step(model: &Model, t: f64, x: &mut [f64; NX], h: f64, inp: &Inputs, f: &mut Forces) {
    let k1 = model.derivative(t, x, inp, f);
    let mut y = *x;
    for n in 0..NX {
        y[n] = x[n] + 0.5 * h * k1[n];
    }
    let k2 = model.derivative(t + 0.5 * h, &y, inp, f);
    for n in 0..NX {
        y[n] = x[n] + 0.5 * h * k2[n];
    }
    let k3 = model.derivative(t + 0.5 * h, &y, inp, f);
    for n in 0..NX {
        y[n] = x[n] + h * k3[n];
    }
    let k4 = model.derivative(t + h, &y, inp, f);
    for n in 0..NX {
        x[n] += h / 6.0 * (k1[n] + 2.0 * (k2[n] + k3[n]) + k4[n]);
    }
}

impl Model {
    /// Contact at the front and rear backup bearings and the axial one, from the pose alone.
    pub fn contacts(&self, x: &[f64; NX]) -> [bool; 3] {
        let p = Self::pose(x);
        let c = self.spindle.backup.radial_clearance;
        let radial = |a: f64| {
            let (y, z) = p.at(a);
            y * y + z * z > c * c
        };
        [
            radial(self.backup_planes[0]),
            radial(self.backup_planes[1]),
            p.x.abs() > self.spindle.backup.axial_clearance,
        ]
    }
}

/// Index of coil `c`'s current in the state.
#[inline]
pub fn current_index(c: usize) -> usize {
    I0 + c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_by_squaring_is_sin_and_cos_of_the_multiple_angle() {
        for &phi in &[
            0.0,
            0.3,
            -1.7,
            2.0 * std::f64::consts::PI,
            123.456,
            1.0e4 + 0.1,
        ] {
            for n in 0..=12u32 {
                let (s, c) = rotate_n(f64::sin_cos(phi), n);
                let a = f64::from(n) * phi;
                // The reference's own argument is rounded to an ulp of n φ.
                let tol = 1e-13 * a.abs().max(1.0);
                assert!(
                    (s - a.sin()).abs() <= tol,
                    "sin {n}·{phi}: {s} vs {}",
                    a.sin()
                );
                assert!(
                    (c - a.cos()).abs() <= tol,
                    "cos {n}·{phi}: {c} vs {}",
                    a.cos()
                );
            }
        }
    }

    #[test]
    fn runout_is_the_sum_of_the_configured_harmonics() {
        let s = Spindle::nominal();
        assert!(!s.sensors.runout.is_empty());
        let m = Model::new(&s);
        for k in 0..200 {
            let phi = 0.37 * f64::from(k);
            let mut got = [0.0; 5];
            m.add_runout(phi, &mut got);
            let mut want = [0.0; 5];
            for r in &s.sensors.runout {
                want[r.probe] += r.amplitude * (f64::from(r.harmonic) * phi + r.phase).cos();
            }
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() <= 1e-12 * 1e-6, "φ {phi}: {g} vs {w}");
            }
        }
    }
}
