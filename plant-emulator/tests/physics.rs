//! Validation of the plant physics, each against an independent answer: an analytic
//! formula, a hand calculation, an energy argument or a convergence study.

use plant_emulator::model::{current_index, rk4_step, Forces, Inputs, Model, NX};
use plant_emulator::{Plant, SensorFaults};
use spindle::{Kind, Spindle, G};

fn nominal() -> Spindle {
    Spindle::nominal()
}

/// The hovering state: rotor centred, currents of the analytic equilibrium.
fn hovering(s: &Spindle) -> ([f64; NX], [f64; 8]) {
    let m = s.magnets();
    let g0 = s.radial.air_gap;
    let i1 = m.current_for_force(Kind::Radial, s.radial.bias_force + s.weight() / 2.0, g0);
    let i2 = m.current_for_force(Kind::Radial, s.radial.bias_force, g0);
    let ia = m.current_for_force(Kind::Axial, s.axial.bias_force, s.axial.air_gap);
    let i = [i1, i2, i2, i1, i2, i2, ia, ia];
    let mut x = [0.0; NX];
    for (c, v) in i.iter().enumerate() {
        x[current_index(c)] = *v;
    }
    (x, i)
}

#[test]
fn coil_step_response_is_the_rl_curve() {
    // Rotor held (huge mass) at rest on the backup bearing; step of duty d on axial coil 7
    // at gap s: i(t) = (d U/R)(1 − exp(−t R/L)), L = 2μ/s.
    let mut s = nominal();
    s.rotor.mass = 1e12;
    s.rotor.transverse_inertia = 1e12;
    let mut p = Plant::new(&s, 1);
    p.set_state([0.0; NX]);
    p.inputs.duty[6] = 0.05;
    let (r, l) = (s.axial.resistance, 2.0 * s.axial.mu / s.axial.air_gap);
    let i_inf = 0.05 * s.drive.dc_link / r;
    for k in 1..=40 {
        p.advance(1e-3);
        let t = k as f64 * 1e-3;
        let analytic = i_inf * (1.0 - (-t * r / l).exp());
        let i = p.currents()[6];
        assert!(
            (i - analytic).abs() < 1e-7 * i_inf,
            "t = {t}: {i} A vs analytic {analytic} A"
        );
    }
    // The other coils stayed at zero.
    assert_eq!(p.currents()[0], 0.0);
}

#[test]
fn hovering_currents_hold_the_rotor() {
    // With the analytic equilibrium currents (i1 = s√((F0 + mg/2)/μ) = 2.19 A, i2 = i3 =
    // s√(F0/μ) = 1.18 A) the rotor at the centre has zero acceleration in every axis.
    let s = nominal();
    let model = Model::new(&s);
    let (x, i) = hovering(&s);
    assert!(
        (i[0] - 2.19).abs() < 0.005 && (i[1] - 1.18).abs() < 0.005,
        "{i:?}"
    );
    let mut f = Forces::default();
    let inp = Inputs::idle(&s);
    let dx = model.derivative(0.0, &x, &inp, &mut f);
    for (k, a) in dx[5..10].iter().enumerate() {
        assert!(a.abs() < 1e-9, "acceleration {k}: {a}");
    }
    // The bearing forces carry half the weight each.
    assert!((f.bearing[0] - s.weight() / 2.0).abs() < 1e-9);
    assert!((f.bearing[2] - s.weight() / 2.0).abs() < 1e-9);
}

#[test]
fn negative_stiffness_and_unstable_pole() {
    // Hand calculation (currents held): per bearing k = 2F1/s + 2·(2F2/s)·cos²(120°)
    // = (2/s)(F1 + F2/2) with F1 = F0 + mg/2, F2 = F0: 3.16e5 N/m; translational pole
    // √(2k/m) = 251 rad/s ≈ 40 Hz.
    let s = nominal();
    let model = Model::new(&s);
    let (x0, _) = hovering(&s);
    let f1 = s.radial.bias_force + s.weight() / 2.0;
    let f2 = s.radial.bias_force;
    let k_hand = 2.0 / s.radial.air_gap * (f1 + f2 / 2.0);
    assert!((k_hand - 3.16e5).abs() < 0.01e5, "{k_hand}");
    let mut f = Forces::default();
    let inp = Inputs::idle(&s);
    let dy = 1e-9;
    let mut xp = x0;
    xp[1] += dy;
    let mut xm = x0;
    xm[1] -= dy;
    let ap = model.derivative(0.0, &xp, &inp, &mut f)[6];
    let am = model.derivative(0.0, &xm, &inp, &mut f)[6];
    let k_model = (ap - am) / (2.0 * dy) * s.rotor.mass / 2.0;
    assert!(
        (k_model - k_hand).abs() / k_hand < 1e-4,
        "{k_model} vs {k_hand}"
    );
    let pole_hz = (2.0 * k_hand / s.rotor.mass).sqrt() / std::f64::consts::TAU;
    let pole_model = ((ap - am) / (2.0 * dy)).sqrt() / std::f64::consts::TAU;
    assert!((pole_hz - 40.0).abs() < 0.1, "{pole_hz}");
    assert!((pole_model - pole_hz).abs() < 0.01, "{pole_model}");
}

#[test]
fn free_fall_onto_the_backup_bearing() {
    // From the centre with no current the rotor falls h = clearance in √(2h/g).
    let s = nominal();
    let mut p = Plant::new(&s, 1);
    p.set_state([0.0; NX]);
    p.substep = 5e-6;
    let t_hand = (2.0 * s.backup.radial_clearance / G).sqrt();
    let mut t_hit = None;
    for _ in 0..4000 {
        p.advance(5e-6);
        if p.model.contacts(&p.x)[0] {
            t_hit = Some(p.t);
            break;
        }
    }
    let t_hit = t_hit.expect("the rotor reached the backup bearing");
    assert!((t_hand - 7.14e-3).abs() < 0.01e-3);
    assert!((t_hit - t_hand).abs() <= 5e-6, "{t_hit} vs {t_hand}");
    // Landing from a fall is a touchdown.
    for _ in 0..200 {
        p.advance(1e-4);
    }
    assert_eq!(p.touchdowns, 1, "bounces of one landing are one touchdown");
}

#[test]
fn energy_is_conserved_without_dissipation() {
    // R → 0, u = 0 (flux linkages constant), no contact damping, no friction: kinetic +
    // gravitational + magnetic + contact-spring energy is constant, with the gyroscopic
    // terms on and the rotor spinning (they must do no work).
    let mut s = nominal();
    s.radial.resistance = 1e-300;
    s.axial.resistance = 1e-300;
    s.backup.damping = 0.0;
    s.backup.friction = 0.0;
    let mut p = Plant::new(&s, 1);
    let (mut x, _) = hovering(&s);
    // Scale currents down so the rotor falls and bounces, tilted, moving, spinning.
    for c in 0..8 {
        x[current_index(c)] *= 0.8;
    }
    x[1] = 0.1e-3;
    x[6] = 0.02;
    x[7] = -0.03;
    x[8] = 0.05;
    x[9] = -0.04;
    x[11] = 600.0;
    p.set_state(x);
    p.inputs.speed_setpoint = 600.0;
    p.substep = 2e-6;
    let e0 = p.model.energy(&p.x);
    let kinetic_scale = 0.5 * s.rotor.mass * 0.03f64.powi(2);
    let mut worst: f64 = 0.0;
    let mut contacts = 0;
    for _ in 0..200 {
        p.advance(1e-3);
        let e = p.model.energy(&p.x) - e0;
        worst = worst.max(e.abs());
        if p.model.contacts(&p.x).iter().any(|&c| c) {
            contacts += 1;
        }
    }
    assert!(
        p.touchdowns > 0 || contacts > 0,
        "the test must exercise the contact"
    );
    eprintln!("worst energy drift {worst:.3e} J of {kinetic_scale:.3e} J kinetic, {contacts} ms in contact");
    // Drift below 1e-4 of the translational kinetic energy (RK4 at 2 µs; the contact
    // onsets, where the force's derivative jumps, are the limiting part).
    assert!(
        worst < 1e-4 * kinetic_scale,
        "energy drift {worst} J, scale {kinetic_scale} J"
    );
}

/// Integrate `seconds` with substep h from `x0` with constant inputs; return the state.
fn run(model: &Model, x0: [f64; NX], inp: &Inputs, h: f64, seconds: f64) -> [f64; NX] {
    let mut x = x0;
    let n = (seconds / h).round() as usize;
    let mut f = Forces::default();
    for k in 0..n {
        rk4_step(model, k as f64 * h, &mut x, h, inp, &mut f);
    }
    x
}

#[test]
fn convergence_study_chooses_the_substep() {
    // Smooth case: from hover, a duty step drives the currents and the (open-loop unstable)
    // rotor moves for 5 ms, free of the backup bearing; contact case: free fall onto the backup bearing and bounce. Errors
    // against a 0.39 µs reference; RK4 must show its 4th order in the smooth case, and the
    // chosen default substep (25 µs) must keep the position error below half the probe
    // resolution (what no measurement can see) in both, and currents within 10 µA.
    let s = nominal();
    let model = Model::new(&s);
    let (xh, _) = hovering(&s);
    let mut inp = Inputs::idle(&s);
    inp.duty = [0.05, 0.02, 0.03, 0.04, 0.02, 0.01, 0.0, 0.0];
    let smooth = |h: f64| run(&model, xh, &inp, h, 0.005);
    let mut xf = [0.0; NX];
    xf[7] = 0.005;
    let idle = Inputs::idle(&s);
    let contact = |h: f64| run(&model, xf, &idle, h, 0.02);
    let reference = (smooth(0.390625e-6), contact(0.390625e-6));
    let err = |x: &[f64; NX], r: &[f64; NX]| {
        let pos = (0..5).map(|k| (x[k] - r[k]).abs()).fold(0.0, f64::max);
        let cur = (12..20).map(|k| (x[k] - r[k]).abs()).fold(0.0, f64::max);
        (pos, cur)
    };
    let hs = [100e-6, 50e-6, 25e-6, 12.5e-6];
    let mut smooth_err = Vec::new();
    let mut contact_err = Vec::new();
    for &h in &hs {
        smooth_err.push(err(&smooth(h), &reference.0));
        contact_err.push(err(&contact(h), &reference.1));
    }
    eprintln!("substep   smooth pos/cur err     contact pos/cur err");
    for (k, h) in hs.iter().enumerate() {
        eprintln!(
            "{:7.1} µs  {:9.3e} m {:9.3e} A   {:9.3e} m {:9.3e} A",
            h * 1e6,
            smooth_err[k].0,
            smooth_err[k].1,
            contact_err[k].0,
            contact_err[k].1
        );
    }
    // Order in the smooth case between 50 and 25 µs: ≥ 3.5 (4 for RK4).
    let order = (smooth_err[1].0 / smooth_err[2].0).log2();
    assert!(order > 3.5, "observed order {order}");
    let chosen = 2; // 25 µs = plant::DEFAULT_SUBSTEP
    assert_eq!(hs[chosen], plant_emulator::plant::DEFAULT_SUBSTEP);
    let half_lsb = s.sensors.resolution / 2.0;
    assert!(smooth_err[chosen].0 < half_lsb && smooth_err[chosen].1 < 1e-5);
    assert!(
        contact_err[chosen].0 < half_lsb,
        "{:?}",
        contact_err[chosen]
    );
    // A step twice as long would not do for contact.
    assert!(contact_err[1].0 > half_lsb);
    // And the error keeps falling below it (the study is resolved, not at round-off).
    assert!(contact_err[3].0 < contact_err[chosen].0);
}

#[test]
fn probe_noise_and_quantisation() {
    // Stationary rotor: probe readings scatter with √(σ² + q²/12) and sit on the 0.1 µm grid.
    let s = nominal();
    let mut p = Plant::new(&s, 3);
    let n = 20_000;
    let mut sum = 0.0;
    let mut sum2 = 0.0;
    let faults = SensorFaults::default();
    for _ in 0..n {
        let set = p.sample(&faults);
        let v = set.positions[4]; // axial: no runout
        let steps = v / s.sensors.resolution;
        assert!((steps - steps.round()).abs() < 1e-6);
        sum += v;
        sum2 += v * v;
    }
    let mean = sum / n as f64;
    let sd = (sum2 / n as f64 - mean * mean).sqrt();
    let expect = (s.sensors.noise_rms.powi(2) + s.sensors.resolution.powi(2) / 12.0).sqrt();
    assert!((sd - expect).abs() / expect < 0.03, "{sd} vs {expect}");
}

#[test]
fn runout_and_encoder_follow_the_spin() {
    // Spinning rotor at rest radially: the front-y probe shows the configured harmonics;
    // the encoder counts 16384 per revolution with one index pulse per revolution.
    let mut s = nominal();
    s.sensors.noise_rms = 0.0;
    s.sensors.resolution = 1e-12;
    let mut p = Plant::new(&s, 1);
    p.set_state([0.0; NX]);
    p.x[11] = 100.0;
    p.inputs.speed_setpoint = 100.0;
    let faults = SensorFaults::default();
    let mut indices = 0;
    let mut last = p.sample(&faults).encoder_count;
    for _ in 0..2000 {
        // Keep the rotor from falling far: the probes then see the runout on top of a
        // displacement of at most ½ g (100 µs)² = 0.05 µm, which is subtracted.
        p.x[1] = 0.0;
        p.x[6] = 0.0;
        p.advance(100e-6);
        let set = p.sample(&faults);
        let phi = p.x[10];
        let y_front = Model::pose(&p.x).at(s.layout.front_sensor).0;
        let runout: f64 = s
            .sensors
            .runout
            .iter()
            .filter(|r| r.probe == 0)
            .map(|r| r.amplitude * (f64::from(r.harmonic) * phi + r.phase).cos())
            .sum();
        let expect = y_front + runout;
        // The 20 kHz probe filter lags by ≈ 8 µs (< 0.01 µm here).
        assert!(
            (set.positions[0] - expect).abs() < 0.02e-6,
            "{} vs {expect}",
            set.positions[0]
        );
        let enc = (phi / std::f64::consts::TAU * 16384.0).floor() as i64;
        assert_eq!(i64::from(set.encoder_count), enc.rem_euclid(16384));
        if set.encoder_index {
            indices += 1;
        }
        // 100 rad/s · 100 µs / 2π · 16384 = 26.08 counts per sample.
        let step = (i64::from(set.encoder_count) - i64::from(last)).rem_euclid(16384);
        assert!((26..=27).contains(&step), "{step}");
        last = set.encoder_count;
    }
    // 0.2 s at 100 rad/s = 3.18 revolutions: three index pulses.
    assert_eq!(indices, 3);
}
