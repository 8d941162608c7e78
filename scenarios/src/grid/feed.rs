//! The feed of a grid point: f_z = L at the speed the spindle drive holds in the cut, from a
//! spin-only model of the nominal spindle against the plant's cutting model.

use super::{surface_length, Point, SURFACE_AFTER_TOUCH};

/// Where a point's feed gives a feed per edge of L.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeedAt {
    /// At the mean speed the spindle drive holds in the checked stretch of the cut (the grid).
    Cut,
    /// At the set speed (the drive sags in the cut, so the feed per edge there is larger).
    Set,
}

/// The points the catalog also runs at the set speed's feed, to show what the drive's sag
/// does to the surface.
pub const SET_SPEED_FEED: &[Point] = &[Point::new(100.0, 6, 80.0, 48)];

/// Feed for f_z = L in the cut, m/min: at the mean speed the nominal spindle's drive holds
/// against the cutting torque ([`cut_point`]), as a machinist sets the feed per edge at the
/// loaded spindle speed.
pub fn feed_m_per_min(p: &Point) -> anyhow::Result<f64> {
    Ok(feed(p, FeedAt::Cut)?.0 * 60.0)
}

/// The feed of a point, m/s, and the mean speed the drive holds over the checked stretch of
/// the cut at that feed, rad/s. Memoised per point and `at`: a scenario's text asks for it
/// several times, and each answer is one or more spin simulations.
pub fn feed(p: &Point, at: FeedAt) -> anyhow::Result<(f64, f64)> {
    type Memo = Vec<((Point, FeedAt), (f64, f64))>;
    static CACHE: std::sync::Mutex<Memo> = std::sync::Mutex::new(Vec::new());
    let key = (*p, at);
    let cached = |c: &Memo| c.iter().find(|(k, _)| *k == key).map(|&(_, v)| v);
    if let Some(v) = cached(&CACHE.lock().unwrap_or_else(|e| e.into_inner())) {
        return Ok(v);
    }
    let v = match at {
        FeedAt::Cut => cut_point(p)?,
        FeedAt::Set => {
            let v = p.geometry()?.flat_feed(p.omega());
            (v, cut_speed(p, v)?)
        }
    };
    CACHE
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push((key, v));
    Ok(v)
}

/// The feed for f_z = L in the cut, m/s, and the mean speed in the cut at that feed, rad/s
/// (uncached: [`feed`] keeps the answers).
///
/// At the set speed's feed the feed per edge in the cut is L ω_set/ω_cut: about 1.15 L at six
/// edges and R 80 mm, whose drive sags 13 %, and the flats no longer meet (the catalog's
/// `grid_fd_100rpm_6e_r80_n48_set_speed_feed`). Solved as the fixed point
/// ω = ω_cut(feed(ω)); each step shrinks the error by about the sag's share of ω.
pub fn cut_point(p: &Point) -> anyhow::Result<(f64, f64)> {
    let g = p.geometry()?;
    let set = p.omega();
    let mut omega = set;
    let mut converged = false;
    for _ in 0..12 {
        let next = cut_speed(p, g.flat_feed(omega))?;
        converged = (next - omega).abs() < 1e-6 * set;
        omega = next;
        if converged {
            break;
        }
    }
    anyhow::ensure!(
        converged && omega >= 0.5 * set,
        "grid point {}: no steady cutting speed (the drive holds {:.1} rpm of {} rpm)",
        p.name(),
        omega * 60.0 / std::f64::consts::TAU,
        p.rpm
    );
    Ok((g.flat_feed(omega), omega))
}

/// Mean spin speed over the checked stretch of the cut (the timeline's surface window, from
/// [`SURFACE_AFTER_TOUCH`] after the edges first touch the board) of the nominal spindle with
/// the point's tool at a constant `feed` (m/s), rad/s: the drive's speed loop
/// (`spindle::Motor::acceleration`) against the board's braking torque (`Board::force`, the
/// plant's cutting model), the tool centre on the ideal trajectory (eqs. 4–5 at the true
/// angle) and the board carved as the plant carves it (explicit Euler steps of 25 µs where the
/// plant integrates the whole rotor).
pub fn cut_speed(p: &Point, feed: f64) -> anyhow::Result<f64> {
    use spindle::workpiece::{Board, Edges};
    let g = p.geometry()?;
    let mut s = spindle::Spindle::nominal();
    s.tool.radius = g.radius;
    s.tool.edges = p.edges;
    s.tool.edge_offset = g.phi_l / 2.0;
    let edges = Edges::new(&s.tool);
    let mut board = Board::new(&s, feed, 0.0);
    let set = p.omega();
    anyhow::ensure!(
        set.is_finite() && set > 0.0 && feed.is_finite() && feed > 0.0,
        "grid point {}: speed and feed must be > 0 (feed {feed} m/s)",
        p.name()
    );
    let h = 25e-6;
    let start = board.first_contact() + SURFACE_AFTER_TOUCH;
    let end = start + surface_length(p);
    let (mut t, mut phi, mut omega) = (0.0, 0.0, set);
    let tips = |board: &Board, t: f64, phi: f64| {
        let yc = g.shape(phi).0;
        let r = edges.radius();
        let mut out = [(0.0, 0.0); 16];
        for (o, (sn, c)) in out.iter_mut().zip(edges.directions(phi)) {
            *o = (board.u_of(r * sn, t), yc + r * c);
        }
        out
    };
    let mut before = tips(&board, t, phi);
    let (mut sum, mut n) = (0.0, 0u64);
    while t < end {
        let cut = board.force(&edges, t, phi, omega, g.shape(phi).0, 0.0);
        let accel = s.motor.acceleration(set, 0.0, omega) + cut.torque / s.rotor.spin_inertia;
        phi += omega * h;
        omega += accel * h;
        t += h;
        let now = tips(&board, t, phi);
        for (a, b) in before.iter().zip(&now).take(edges.count()) {
            board.carve(*a, *b);
        }
        before = now;
        if t >= start {
            sum += omega;
            n += 1;
        }
    }
    Ok(sum / n.max(1) as f64)
}
