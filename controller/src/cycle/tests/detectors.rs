//! The fault detectors and their thresholds.

use super::*;

// ----- Fault detectors -----

#[test]
fn e2e_fault_on_the_ninth_unusable_set_in_a_row() {
    let mut b = hover();
    for _ in 0..MAX_BAD_SETS {
        b.step_with(|i| i.fresh = false);
    }
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
    // A usable set starts the count again.
    b.step();
    for _ in 0..MAX_BAD_SETS {
        b.step_with(|i| i.fresh = false);
    }
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
    b.step_with(|i| i.fresh = false);
    assert_eq!(b.sc(), (S::Fault, C::E2eError));
    // Duties zero at once.
    assert_eq!(b.step_with(|i| i.fresh = false).duties, [0.0; COILS]);
}

#[test]
fn drive_faults() {
    let base = hover();
    // Bridges (all or one) switched off by the watchdog: no controlled landing possible.
    for mask in [0x00, 0xFE, 0x7F] {
        let mut b = base.clone();
        let code = drive_fault("Watchdog");
        b.step_with(|i| {
            i.sensors.bridge_enable = mask;
            i.sensors.drive_fault = code;
        });
        assert_eq!(b.sc(), (S::Fault, C::DriveFault), "mask {mask:#x}");
        assert_eq!(b.step().duties, [0.0; COILS]);
    }
    // Any other fault: controlled landing (the code standing), then Fault.
    for name in [
        "Overcurrent",
        "DcLinkUndervoltage",
        "CoilOpen",
        "BridgeFailure",
    ] {
        let mut b = base.clone();
        let code = drive_fault(name);
        assert!(code > 1, "{name}");
        b.step_with(|i| i.sensors.drive_fault = code);
        assert_eq!(b.sc(), (S::Landing, C::DriveFault), "{name}");
        let n0 = b.ctl.transitions.len();
        for _ in 0..b.periods(LAND_TIME) + 2 {
            b.step_with(|i| i.sensors.drive_fault = code);
        }
        assert_eq!(b.sc(), (S::Fault, C::DriveFault), "{name}");
        assert_eq!(
            b.ctl.transitions[n0..],
            [(S::Fault, C::DriveFault)],
            "{name}"
        );
    }
    // Bridges partly off without a fault code: no drive fault.
    let mut b = base.clone();
    for _ in 0..100 {
        b.step_with(|i| i.sensors.bridge_enable = 0x0F);
    }
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
}

#[test]
fn probe_range_threshold_is_99_9_percent() {
    // In LiftOff only the range is checked (no innovation), so the threshold shows alone.
    let base = lift_off();
    for k in 0..5 {
        for sign in [1.0, -1.0] {
            let mut b = base.clone();
            b.step_with(|i| i.sensors.positions[k] = sign * 0.998 * PROBE_RANGE);
            assert_eq!(b.sc(), (S::LiftOff, C::HostCommand), "probe {k}, {sign}");
            let mut b = base.clone();
            b.step_with(|i| i.sensors.positions[k] = sign * RANGE_FRACTION * PROBE_RANGE);
            assert_eq!(b.sc(), (S::Landing, C::Implausible), "probe {k}, {sign}");
        }
    }
}

#[test]
fn innovation_threshold_is_60_um() {
    let base = hover();
    for k in 0..5 {
        for sign in [1.0, -1.0] {
            let mut b = base.clone();
            b.step_with(|i| i.sensors.positions[k] += sign * (INNOVATION_LIMIT - 10e-6));
            assert_eq!(b.sc(), (S::Hover, C::LiftOffDone), "probe {k}, {sign}");
            let mut b = base.clone();
            b.step_with(|i| i.sensors.positions[k] += sign * (INNOVATION_LIMIT + 10e-6));
            assert_eq!(b.sc(), (S::Landing, C::Implausible), "probe {k}, {sign}");
        }
    }
}

/// Hover, probe `k` frozen from the next reading on; the reading (1 = the first of the
/// identical ones) on which the controller lands, if within 100.
fn stuck_detected_at(base: &Bench, k: usize) -> Option<u32> {
    let mut b = base.clone();
    let mut v = None;
    (1..=100).find(|_| {
        b.step_with(|i| i.sensors.positions[k] = *v.get_or_insert(i.sensors.positions[k]));
        b.sc() != (S::Hover, C::LiftOffDone)
    })
}

#[test]
fn stuck_probe_is_not_flagged_before_40_identical_readings() {
    let base = hover();
    for k in 0..5 {
        let n = stuck_detected_at(&base, k);
        assert!(
            matches!(n, Some(n) if n >= STUCK_SAMPLES),
            "probe {k}: landed on identical reading {n:?}"
        );
        // Exactness: stuck_probe_is_flagged_on_the_40th_identical_reading.
        assert!(n <= Some(STUCK_SAMPLES + 1), "probe {k}: {n:?}");
    }
    // Two values alternating: noise-free, but not stuck.
    let mut b = base.clone();
    for j in 0..200 {
        b.step_with(|i| i.sensors.positions[1] = if j % 2 == 0 { 0.1e-6 } else { -0.1e-6 });
    }
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
}

#[test]
fn stuck_probe_is_flagged_on_the_40th_identical_reading() {
    let base = hover();
    for k in 0..5 {
        assert_eq!(
            stuck_detected_at(&base, k),
            Some(STUCK_SAMPLES),
            "probe {k}"
        );
    }
}

#[test]
fn current_mismatch_lands_on_the_201st_fresh_set() {
    let mut base = hover();
    // The references then stay at the hover currents whatever the measured currents do
    // (with the feed-forward the disturbance observer would pull them towards the
    // measurement in this bench, whose rotor ignores the currents).
    base.ctl.limits.disturbance_feedforward = false;
    base.run(100);
    for c in 0..COILS {
        // 0.1 A inside the limit: never.
        let mut b = base.clone();
        let h = b.hover[c];
        for _ in 0..2 * MISMATCH_PERIODS {
            b.step_with(|i| i.sensors.currents[c] = h + MISMATCH_A - 0.1);
        }
        assert_eq!(b.sc(), (S::Hover, C::LiftOffDone), "coil {}", c + 1);
        // 0.1 A beyond it: on the 201st fresh set.
        let mut b = base.clone();
        let bad = |b: &mut Bench| {
            b.step_with(|i| i.sensors.currents[c] = h + MISMATCH_A + 0.1);
        };
        for _ in 0..MISMATCH_PERIODS {
            bad(&mut b);
        }
        assert_eq!(b.sc(), (S::Hover, C::LiftOffDone), "coil {}", c + 1);
        bad(&mut b);
        assert_eq!(b.sc(), (S::Landing, C::Implausible), "coil {}", c + 1);
    }
}

#[test]
fn error_limit_is_150_um() {
    for (name, setup, axis) in [
        ("hover y", hover as fn() -> Bench, 1),
        ("hover z", hover, 2),
        ("tracking y", tracking, 1),
    ] {
        let mut b = setup();
        let from = b.sc();
        let mut n = 0;
        loop {
            n += 1;
            assert!(n < 1000, "{name}: no landing");
            b.offset[axis] += 1e-6;
            let o = b.step();
            let e = (o.ref_y.y - o.estimate.pose.y)
                .abs()
                .max((o.ref_z - o.estimate.pose.z).abs());
            // Lands on the first period with an error beyond the limit, not before.
            assert_eq!(b.sc() != from, e > ERROR_LIMIT, "{name}: error {e}");
            if b.sc() != from {
                break;
            }
        }
        assert_eq!(b.sc(), (S::Landing, C::LimitExceeded), "{name}");
    }
}

// ----- Shutdown and reset -----

#[test]
fn shutdown_finishes_once_down() {
    let mut b = hover();
    b.cmd(Command::Shutdown);
    assert_eq!(b.sc(), (S::Landing, C::HostCommand));
    while b.ctl.state() == S::Landing {
        assert!(!b.ctl.finished());
        b.step();
    }
    assert_eq!(b.sc(), (S::Idle, C::LandingDone));
    assert!(b.ctl.finished());
    for setup in [idle as fn() -> Bench, fault] {
        let mut b = setup();
        let n0 = b.ctl.transitions.len();
        b.cmd(Command::Shutdown);
        assert!(b.ctl.finished());
        assert_eq!(b.ctl.transitions.len(), n0);
    }
}

/// Lift off a rotor tilted by 20 µrad in θ and return the estimated θ in hover.
fn hover_tilt(b: &mut Bench) -> f64 {
    b.offset[4] = 20e-6;
    b.run(100);
    b.cmd(Command::Levitate);
    b.run_until_change(2 * b.periods(LIFT_TIME));
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
    b.run(200);
    b.last.estimate.pose.theta
}

#[test]
fn reset_fault_clears_the_replaced_probe() {
    // Front y out of range in hover: landing with front y replaced by rear y, Fault.
    let mut b = hover();
    out_of_range(&mut b);
    b.run_until_change(2 * b.periods(LAND_TIME));
    assert_eq!(b.sc(), (S::Fault, C::Implausible));
    b.cmd(Command::ResetFault);
    assert_eq!(b.sc(), (S::Idle, C::HostCommand));
    // After the reset every probe counts again: the tilt is seen.
    let theta = hover_tilt(&mut b);
    assert!((theta - 20e-6).abs() < 5e-6, "θ {theta}");
}

// ----- Bugs -----

#[test]
fn host_land_during_a_fault_landing_keeps_the_fault() {
    let mut ends = Vec::new();
    for c in [Command::Land, Command::Shutdown] {
        let mut b = fault_landing();
        b.cmd(c);
        b.run(b.periods(LAND_TIME) + 10);
        ends.push((c, b.sc()));
    }
    assert!(
        ends.iter().all(|e| e.1 == (S::Fault, C::Implausible)),
        "{ends:?}"
    );
}

#[test]
fn probe_out_of_range_outside_a_fault_does_not_degrade_a_later_levitation() {
    let mut b = idle();
    out_of_range(&mut b);
    b.run(100);
    assert_eq!(b.sc(), (S::Idle, C::Startup));
    let idle = hover_tilt(&mut b);
    let mut b = landing();
    out_of_range(&mut b);
    b.run_until_change(2 * b.periods(LAND_TIME));
    assert_eq!(b.sc(), (S::Idle, C::LandingDone));
    let landed = hover_tilt(&mut b);
    // Both see the true 20 µrad.
    assert!(
        [idle, landed].iter().all(|t| (t - 20e-6).abs() < 5e-6),
        "θ after Idle {idle}, after a host landing {landed}"
    );
}
