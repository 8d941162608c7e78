//! Cutting-force feed-forward: the controller keeps its own model of the board, cut by the
//! edge tips on their *planned* path, and predicts the force of each pass from it.
//!
//! The machine announces the cut (`HOST_CUT`: feed velocity, depth of cut, feed still to go
//! before the board meets the tip circle). From then on the controller advances a board of
//! its nominal spindle file's workpiece (specific cutting force k_c, width b, radial force
//! ratio) by its own clock (control periods counted) and carves it with the tips of the
//! tool centre it plans (hold position plus the ideal trajectory, no lag compensation).
//! The chip thickness under each tip then gives the force F_t = k_c b h, F_r = ratio·|F_t|
//! exactly as the plant's model does ([`spindle::workpiece`]: one model, two spindle files —
//! the plant cuts with its true spindle and true rotor path, the controller with its nominal
//! one and its plan). Nothing of the plant's state is read: only the announcement and the
//! controller's own estimate of the spin angle.
//!
//! The predicted force enters twice: as a feed-forward of the demanded accelerations,
//! evaluated at the time the demanded force will act (the force path's delay ahead), and as
//! a known input of the observers, so that their disturbance estimate holds only what the
//! model missed (a wrong k_c leaves a residual that the disturbance feedback removes as
//! before, instead of being compensated twice).

use spindle::workpiece::{Board, CutForce, Edges};
use spindle::Spindle;

/// What the machine announced of a cut (`HOST_CUT`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CutPlan {
    /// Board feed velocity v_f, m/s (0: no cut).
    pub feed: f64,
    /// Depth of cut at the centred tool, m.
    pub depth: f64,
    /// Feed still to go before the board's leading edge meets the tip circle, m.
    pub approach: f64,
}

impl CutPlan {
    /// Check the announced values against the tool: finite, feed and depth ≥ 0, depth below
    /// the tool radius, approach ≥ 0.
    pub fn validate(&self, tool_radius: f64) -> Result<(), CutPlanError> {
        let CutPlan {
            feed,
            depth,
            approach,
        } = *self;
        if !(feed.is_finite() && feed >= 0.0) {
            return Err(CutPlanError::Feed(feed));
        }
        if !(depth.is_finite() && depth > 0.0 && depth < tool_radius) {
            return Err(CutPlanError::Depth { depth, tool_radius });
        }
        if !(approach.is_finite() && approach >= 0.0) {
            return Err(CutPlanError::Approach(approach));
        }
        Ok(())
    }
}

/// An announced cut the controller cannot plan for (values in m and m/s).
#[derive(Clone, Copy, Debug, thiserror::Error, PartialEq)]
pub enum CutPlanError {
    /// A feed below 0 or not finite, m/s.
    #[error("feed must be ≥ 0 m/s, got {0}")]
    Feed(f64),
    /// A depth of cut not inside the tool's radius, m.
    #[error("depth of cut must be in (0, {tool_radius}) m, got {depth}")]
    Depth {
        /// The announced depth, m.
        depth: f64,
        /// The tool's radius, m.
        tool_radius: f64,
    },
    /// An approach below 0 or not finite, m.
    #[error("approach must be ≥ 0 m, got {0}")]
    Approach(f64),
}

/// The controller's board and its force prediction.
#[derive(Clone, Debug)]
pub struct CutModel {
    board: Board,
    edges: Edges,
    /// Time since the announcement on the controller's own clock, s.
    t: f64,
    /// Last tip position (board u, height y) of each edge; None before the first step.
    prev: Option<Vec<(f64, f64)>>,
    mass: f64,
    transverse_inertia: f64,
    spin_inertia: f64,
    tool: f64,
}

impl CutModel {
    /// A board of the nominal spindle's workpiece with the announced depth, fed from now.
    pub fn new(nominal: &Spindle, plan: CutPlan) -> CutModel {
        let mut s = nominal.clone();
        s.workpiece.depth_of_cut = plan.depth;
        CutModel {
            board: Board::approaching(&s, plan.feed, 0.0, plan.approach),
            edges: Edges::new(&s.tool),
            t: 0.0,
            prev: None,
            mass: s.rotor.mass,
            transverse_inertia: s.rotor.transverse_inertia,
            spin_inertia: s.rotor.spin_inertia,
            tool: s.layout.tool,
        }
    }

    /// Time since the announcement, s.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Cut the board with the tips of tool centre (y, z) at spin angle φ, `dt` after the
    /// previous call (the tips move on straight segments between calls: at 164 µm of tip
    /// travel per period at 100 rpm the chord departs from the arc by 0.05 µm).
    pub fn advance(&mut self, dt: f64, phi: f64, y: f64, z: f64) {
        if self.prev.is_some() {
            self.t += dt;
        }
        let t = self.t;
        let tips: Vec<(f64, f64)> = (0..self.edges.count())
            .map(|k| {
                let (ty, tz) = self.edges.tip(k, phi, y, z);
                (self.board.u_of(tz, t), ty)
            })
            .collect();
        if let Some(prev) = &self.prev {
            for (a, b) in prev.iter().zip(&tips) {
                self.board.carve(*a, *b);
            }
        }
        self.prev = Some(tips);
    }

    /// Predicted cutting force `ahead` seconds from now, with the tool centre at (y, z), the
    /// spin angle φ and speed ω expected then, on the board as cut so far.
    pub fn force(&self, ahead: f64, phi: f64, omega: f64, y: f64, z: f64) -> CutForce {
        self.board
            .force(&self.edges, self.t + ahead, phi, omega, y, z)
    }

    /// Spin acceleration that the cutting torque causes, rad/s² (the drive's speed loop is
    /// [`spindle::Motor::acceleration`]).
    pub fn spin_acceleration(&self, f: &CutForce) -> f64 {
        f.torque / self.spin_inertia
    }

    /// Accelerations of the flat outputs (x, y, z, ψ, θ) that a force on the tool causes
    /// (the plant's equations of motion at the tool plane: m ÿ = F_y, m z̈ = F_z,
    /// J2 ψ̈ = −a F_z, J2 θ̈ = a F_y with the tool's lever a).
    pub fn accelerations(&self, f: &CutForce) -> [f64; 5] {
        let a = self.tool;
        [
            0.0,
            f.fy / self.mass,
            f.fz / self.mass,
            -a * f.fz / self.transverse_inertia,
            a * f.fy / self.transverse_inertia,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    #[test]
    fn announced_values_are_checked() {
        let ok = CutPlan {
            feed: 0.013,
            depth: 2e-4,
            approach: 1e-3,
        };
        assert!(ok.validate(0.0625).is_ok());
        for bad in [
            CutPlan { feed: -1.0, ..ok },
            CutPlan {
                feed: f64::NAN,
                ..ok
            },
            CutPlan { depth: 0.0, ..ok },
            CutPlan { depth: 0.07, ..ok },
            CutPlan {
                approach: f64::INFINITY,
                ..ok
            },
        ] {
            assert!(bad.validate(0.0625).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_centred_tool_cuts_the_chip_of_two_circles() {
        // A tool held at the centre at 100 rpm, two edges, f_z = L. In the circular-path
        // approximation each edge's path is the circle of radius R one feed per edge f_z
        // behind the next; the chip under the tip (vertical, as the model measures it) grows
        // from the cusp until the previous edge's circle meets the board's top, at
        // u = e − f_z with e = √(R² − (R − d)²), and from there it is the top minus the tip:
        // h_max = (d − R) + √(R² − (e − f_z)²). The tangential force there is k_c b h_max.
        // (The tool moves 2 % of the tip speed, so the true paths are trochoids: 3 % slack.)
        let s = Spindle::nominal();
        let plan = CutPlan {
            feed: 0.785 / 60.0,
            depth: s.workpiece.depth_of_cut,
            approach: 0.0,
        };
        let mut m = CutModel::new(&s, plan);
        let omega = TAU * 100.0 / 60.0;
        // Fine steps: the chip's peak is sharp (the tip passes it in 0.3 ms), a control
        // period's sampling would miss it by up to 5 %.
        let dt = 20e-6;
        let mut peak: f64 = 0.0;
        for k in 0..(1.5 / dt) as usize {
            let phi = omega * k as f64 * dt;
            m.advance(dt, phi, 0.0, 0.0);
            // Only after the first passes (the board's leading edge is entered by then).
            if m.time() > 1.0 {
                let f = m.force(0.0, phi, omega, 0.0, 0.0);
                peak = peak.max(f.torque.abs() / s.tool.radius);
            }
        }
        let r = s.tool.radius;
        let d = plan.depth;
        let f_z = 2.0 * r * (TAU / 200.0).sin(); // L = 2R sin(φ_l/2), φ_l = 2π/(2N)
        let e = (r * r - (r - d).powi(2)).sqrt();
        let h_max = (d - r) + (r * r - (e - f_z).powi(2)).sqrt();
        let expect = s.workpiece.specific_cutting_force * s.workpiece.width * h_max;
        assert!(
            (peak - expect).abs() / expect < 0.03,
            "peak tangential force {peak} N, k_c b h_max = {expect} N"
        );
    }

    #[test]
    fn tool_forces_map_to_the_rigid_body_accelerations() {
        let s = Spindle::nominal();
        let m = CutModel::new(
            &s,
            CutPlan {
                feed: 0.0,
                depth: 1e-4,
                approach: 0.0,
            },
        );
        let f = CutForce {
            fy: 10.0,
            fz: -4.0,
            torque: 0.0,
        };
        let a = m.accelerations(&f);
        let (mass, j2, lever) = (s.rotor.mass, s.rotor.transverse_inertia, s.layout.tool);
        assert_eq!(a[0], 0.0);
        assert!((a[1] - 10.0 / mass).abs() < 1e-12);
        assert!((a[2] + 4.0 / mass).abs() < 1e-12);
        assert!((a[3] - lever * 4.0 / j2).abs() < 1e-12);
        assert!((a[4] - lever * 10.0 / j2).abs() < 1e-12);
    }
}
