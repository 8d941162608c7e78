//! Codes and configuration, the timing of the ramps, and tracking.

use super::*;

// ----- Codes and configuration -----

#[test]
fn state_and_cause_codes_are_the_dbcs() {
    let states = [
        S::Init,
        S::Idle,
        S::LiftOff,
        S::Hover,
        S::Tracking,
        S::Landing,
        S::Fault,
    ];
    for (id, signal) in [(0x702, "State"), (0x310, "CtlState")] {
        let table = value_table(id, signal);
        assert_eq!(table.len(), states.len(), "{signal}");
        for s in states {
            assert_eq!(
                s as u8,
                code(id, signal, &format!("{s:?}")),
                "{signal} {s:?}"
            );
        }
    }
    let causes = [
        (C::None, "None"),
        (C::HostCommand, "HostCommand"),
        (C::LiftOffDone, "LiftOffDone"),
        (C::LandingDone, "LandingDone"),
        (C::SensorTimeout, "SensorTimeout"),
        (C::E2eError, "E2EError"),
        (C::Implausible, "Implausible"),
        (C::LimitExceeded, "LimitExceeded"),
        (C::DriveFault, "DriveFault"),
        (C::Startup, "Startup"),
    ];
    assert_eq!(value_table(0x702, "Cause").len(), causes.len());
    for (c, name) in causes {
        assert_eq!(c as u8, code(0x702, "Cause", name), "{name}");
    }
    // The drive's codes mean the same in both frames that carry them.
    assert_eq!(
        value_table(0x120, "DriveFault"),
        value_table(0x180, "DriveFault")
    );
}

#[test]
fn design_limits_are_the_configured_ones() {
    let cfg = ControllerConfig::default_config();
    let l = cfg.limits;
    assert_eq!(l.max_bad_sets, MAX_BAD_SETS);
    assert_eq!(l.stuck_samples, STUCK_SAMPLES);
    assert_eq!(l.current_mismatch, MISMATCH_A);
    assert_eq!(l.current_mismatch_periods, MISMATCH_PERIODS);
    assert!((l.error_limit - ERROR_LIMIT).abs() < 1e-12);
    assert!((l.innovation_limit - INNOVATION_LIMIT).abs() < 1e-12);
    assert_eq!(l.lift_time, LIFT_TIME);
    assert_eq!(l.land_time, LAND_TIME);
    assert_eq!(cfg.spindle.sensors.range, PROBE_RANGE);
    assert_eq!(cfg.trajectory.ramp_time, TRACK_RAMP);
    assert_eq!(cfg.sensor_timeout, std::time::Duration::from_millis(200));
    // The bench's hover currents are §9's: 2.19 A on magnet 1, 1.18 A on the others.
    let h = hover_currents(&cfg.spindle);
    for (k, want) in [2.19, 1.18, 1.18, 2.19, 1.18, 1.18, 1.18, 1.18]
        .into_iter()
        .enumerate()
    {
        assert!((h[k] - want).abs() < 0.01, "coil {}: {}", k + 1, h[k]);
    }
}

#[test]
fn starts_idle_after_startup() {
    let b = Bench::new();
    assert_eq!(b.sc(), (S::Idle, C::Startup));
    assert_eq!(b.ctl.transitions, vec![(S::Idle, C::Startup)]);
    assert!(!b.ctl.finished());
}

// ----- Timing of the ramps -----

#[test]
fn lift_off_reaches_hover_at_the_ramp_end() {
    let mut b = idle();
    b.cmd(Command::Levitate);
    let n = b.run_until_change(2 * b.periods(LIFT_TIME));
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
    let e = b.last.estimate.pose;
    assert!(e.y.abs() < 10e-6 && e.z.abs() < 10e-6, "{e:?}");
    // The ramp ends after lift_time / T periods (1200); the summed ramp time reaches
    // lift_time one period late (see ramps_end_on_their_last_period).
    let want = b.periods(LIFT_TIME);
    assert!(
        matches!(n, Some(k) if (want..=want + 1).contains(&k)),
        "{n:?}"
    );
}

#[test]
fn lift_off_that_converges_late_still_reaches_hover() {
    let mut b = idle();
    b.cmd(Command::Levitate);
    // Held on the backup bearing for 0.4 s of the 0.5 s allowed past the ramp, then free.
    b.follow = false;
    b.currents = Currents::FollowRef;
    b.run(b.periods(LIFT_TIME + 0.4));
    assert_eq!(b.sc(), (S::LiftOff, C::HostCommand));
    b.follow = true;
    let n = b.run_until_change(b.periods(0.1) - 1);
    assert!(n.is_some());
    assert_eq!(b.sc(), (S::Hover, C::LiftOffDone));
}

#[test]
fn lift_off_that_does_not_converge_lands_half_a_second_after_the_ramp_end() {
    let mut b = idle();
    b.cmd(Command::Levitate);
    b.follow = false;
    b.currents = Currents::FollowRef;
    let n = b.run_until_change(2 * b.periods(LIFT_TIME + CONVERGE_GRACE));
    assert_eq!(b.sc(), (S::Landing, C::LimitExceeded));
    // The first period that ends more than 0.5 s after the ramp end.
    assert_eq!(n, Some(b.periods(LIFT_TIME + CONVERGE_GRACE) + 1));
    b.run_until_change(2 * b.periods(LAND_TIME));
    assert_eq!(b.sc(), (S::Fault, C::LimitExceeded));
}

#[test]
fn landing_ends_at_the_end_of_its_ramp() {
    for (name, fault, end) in [
        ("host", false, (S::Idle, C::LandingDone)),
        ("fault", true, (S::Fault, C::Implausible)),
    ] {
        let mut b = hover();
        // The period that starts the landing is its first.
        let n = if fault {
            invalid(&mut b);
            b.run_until_change(2 * b.periods(LAND_TIME)).map(|k| k + 1)
        } else {
            land(&mut b);
            b.run_until_change(2 * b.periods(LAND_TIME))
        };
        assert_eq!(b.sc(), end, "{name}");
        // On the backup bearing: zero duties from now on.
        assert_eq!(b.step().duties, [0.0; COILS], "{name}");
        let want = b.periods(LAND_TIME);
        assert!(
            matches!(n, Some(k) if (want..=want + 1).contains(&k)),
            "{name}: {n:?}"
        );
    }
}

#[test]
fn ramps_end_on_their_last_period() {
    let mut b = idle();
    b.cmd(Command::Levitate);
    let n = b.run_until_change(2 * b.periods(LIFT_TIME));
    assert_eq!(n, Some(b.periods(LIFT_TIME)), "lift-off");
    b.run(100);
    land(&mut b);
    let n = b.run_until_change(2 * b.periods(LAND_TIME));
    assert_eq!(n, Some(b.periods(LAND_TIME)), "landing");
}

// ----- Tracking -----

/// The angle went past `start` (in [0, 2π)) from `prev` to `now` (a small forward step).
fn passes(prev: f64, now: f64, start: f64) -> bool {
    let step = (now - prev).rem_euclid(TAU);
    let to_start = (start - prev).rem_euclid(TAU);
    to_start > 0.0 && to_start <= step
}

#[test]
fn tracking_starts_where_the_angle_passes_the_start_angle() {
    let base = hover();
    for start in [0.5, 3.0, TAU - 0.01, 0.0, -1.0, TAU + 1.0] {
        let mut b = base.clone();
        let s = f64::rem_euclid(start, TAU);
        b.track_on(start);
        let mut prev = b.angle();
        let mut n = 0;
        while b.ctl.state() == S::Hover {
            n += 1;
            assert!(
                n <= b.revolution() + 1,
                "start {start}: not tracking after a revolution"
            );
            b.step();
            let now = b.angle();
            // Tracking from the first sample at or past the start angle, not before.
            assert_eq!(
                b.ctl.state() == S::Tracking,
                passes(prev, now, s),
                "start {start}: {prev} → {now}"
            );
            prev = now;
        }
        assert_eq!(b.sc(), (S::Tracking, C::HostCommand), "start {start}");
        // Amplitude ramps in from zero.
        assert!(b.ctl.trajectory.scale > 0.0 && b.ctl.trajectory.scale < 0.1);
    }
}

#[test]
fn tracking_returns_to_hover_only_after_the_ramp_out() {
    let mut b = tracking();
    b.cmd(Command::TrackOff);
    let mut n = 0;
    while b.ctl.state() == S::Tracking {
        n += 1;
        assert!(n <= 2 * b.periods(TRACK_RAMP), "still tracking");
        let scale = b.ctl.trajectory.scale;
        b.step();
        if b.ctl.state() == S::Hover {
            // The amplitude was already zero when the supervisor decided.
            assert_eq!(scale, 0.0);
        }
    }
    assert_eq!(b.sc(), (S::Hover, C::HostCommand));
    // The ramp-out lasts ramp_time / T periods; the supervisor sees its end on the next.
    let want = b.periods(TRACK_RAMP);
    assert!((want..=want + 1).contains(&n), "{n}");
    // TrackOn during the ramp-out resumes tracking without a transition.
    let mut b = tracking();
    b.cmd(Command::TrackOff);
    b.run(10);
    let n0 = b.ctl.transitions.len();
    b.track_on(0.0);
    b.run(b.periods(TRACK_RAMP) + 10);
    assert_eq!(b.ctl.transitions.len(), n0);
    assert_eq!(b.ctl.trajectory.scale, 1.0);
}
