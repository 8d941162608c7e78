//! The transition table of the module documentation, row by row.

use super::*;

// ----- The table -----

type Sc = (State, Cause);

struct Row {
    name: &'static str,
    setup: fn() -> Bench,
    trigger: fn(&mut Bench),
    /// Transitions announced by the trigger, in order.
    announced: &'static [Sc],
    /// Transitions announced afterwards with nominal sensor sets, over a lift-off or
    /// landing ramp and a little more.
    then: &'static [Sc],
}

const HOST_LANDING: &[Sc] = &[(S::Landing, C::HostCommand)];
const LANDED: &[Sc] = &[(S::Idle, C::LandingDone)];
const HOVER: &[Sc] = &[(S::Hover, C::LiftOffDone)];
const IMPLAUSIBLE: &[Sc] = &[(S::Landing, C::Implausible)];
const FAULT_IMPLAUSIBLE: &[Sc] = &[(S::Fault, C::Implausible)];
const LIMIT: &[Sc] = &[(S::Landing, C::LimitExceeded)];
const FAULT_LIMIT: &[Sc] = &[(S::Fault, C::LimitExceeded)];
const DRIVE_LANDING: &[Sc] = &[(S::Landing, C::DriveFault)];
const FAULT_DRIVE: &[Sc] = &[(S::Fault, C::DriveFault)];
const FAULT_TIMEOUT: &[Sc] = &[(S::Fault, C::SensorTimeout)];
const FAULT_E2E: &[Sc] = &[(S::Fault, C::E2eError)];
const NONE: &[Sc] = &[];

fn row(
    name: &'static str,
    setup: fn() -> Bench,
    trigger: fn(&mut Bench),
    announced: &'static [Sc],
    then: &'static [Sc],
) -> Row {
    Row {
        name,
        setup,
        trigger,
        announced,
        then,
    }
}

fn rows() -> Vec<Row> {
    vec![
        // Host commands.
        row(
            "Idle + Levitate",
            idle,
            levitate,
            &[(S::LiftOff, C::HostCommand)],
            HOVER,
        ),
        row("LiftOff + Levitate", lift_off, levitate, NONE, HOVER),
        row("Hover + Levitate", hover, levitate, NONE, NONE),
        row("Tracking + Levitate", tracking, levitate, NONE, NONE),
        row("Landing + Levitate", landing, levitate, NONE, LANDED),
        row("Fault + Levitate", fault, levitate, NONE, NONE),
        row("LiftOff + Land", lift_off, land, HOST_LANDING, LANDED),
        row("Hover + Land", hover, land, HOST_LANDING, LANDED),
        row("Tracking + Land", tracking, land, HOST_LANDING, LANDED),
        row("Idle + Land", idle, land, NONE, NONE),
        row("Fault + Land", fault, land, NONE, NONE),
        row(
            "LiftOff + Shutdown",
            lift_off,
            shutdown,
            HOST_LANDING,
            LANDED,
        ),
        row("Hover + Shutdown", hover, shutdown, HOST_LANDING, LANDED),
        row(
            "Tracking + Shutdown",
            tracking,
            shutdown,
            HOST_LANDING,
            LANDED,
        ),
        row("Idle + Shutdown", idle, shutdown, NONE, NONE),
        row("Fault + Shutdown", fault, shutdown, NONE, NONE),
        row(
            "Hover + TrackOn",
            hover,
            track_on,
            &[(S::Tracking, C::HostCommand)],
            NONE,
        ),
        row("Idle + TrackOn", idle, track_on, NONE, NONE),
        row(
            "LiftOff + TrackOn (not remembered)",
            lift_off,
            track_on,
            HOVER,
            NONE,
        ),
        row("Landing + TrackOn", landing, track_on, LANDED, NONE),
        row("Fault + TrackOn", fault, track_on, NONE, NONE),
        row(
            "Tracking + TrackOff",
            tracking,
            track_off,
            &[(S::Hover, C::HostCommand)],
            NONE,
        ),
        row("Hover + TrackOff", hover, track_off, NONE, NONE),
        row(
            "Fault + ResetFault",
            fault,
            reset_fault,
            &[(S::Idle, C::HostCommand)],
            NONE,
        ),
        row("Idle + ResetFault", idle, reset_fault, NONE, NONE),
        row("Hover + ResetFault", hover, reset_fault, NONE, NONE),
        row(
            "fault Landing + ResetFault",
            fault_landing,
            reset_fault,
            NONE,
            FAULT_IMPLAUSIBLE,
        ),
        // Sensor watchdog.
        row("LiftOff + timeout", lift_off, timeout, FAULT_TIMEOUT, NONE),
        row("Hover + timeout", hover, timeout, FAULT_TIMEOUT, NONE),
        row("Tracking + timeout", tracking, timeout, FAULT_TIMEOUT, NONE),
        row("Landing + timeout", landing, timeout, FAULT_TIMEOUT, NONE),
        row("Idle + timeout", idle, timeout, NONE, NONE),
        row("Fault + timeout", fault, timeout, NONE, NONE),
        // Unusable sets.
        row("LiftOff + 9 bad sets", lift_off, bad_sets, FAULT_E2E, NONE),
        row("Hover + 9 bad sets", hover, bad_sets, FAULT_E2E, NONE),
        row("Tracking + 9 bad sets", tracking, bad_sets, FAULT_E2E, NONE),
        row("Landing + 9 bad sets", landing, bad_sets, FAULT_E2E, NONE),
        row("Idle + 20 bad sets", idle, many_bad_sets, NONE, NONE),
        row("Fault + 20 bad sets", fault, many_bad_sets, NONE, NONE),
        // Drive status.
        row("LiftOff + watchdog", lift_off, watchdog, FAULT_DRIVE, NONE),
        row("Hover + watchdog", hover, watchdog, FAULT_DRIVE, NONE),
        row("Tracking + watchdog", tracking, watchdog, FAULT_DRIVE, NONE),
        row("Landing + watchdog", landing, watchdog, FAULT_DRIVE, NONE),
        row("Idle + watchdog", idle, watchdog, NONE, NONE),
        row(
            "LiftOff + overcurrent",
            lift_off,
            overcurrent,
            DRIVE_LANDING,
            FAULT_DRIVE,
        ),
        row(
            "Hover + overcurrent",
            hover,
            overcurrent,
            DRIVE_LANDING,
            FAULT_DRIVE,
        ),
        row(
            "Tracking + overcurrent",
            tracking,
            overcurrent,
            DRIVE_LANDING,
            FAULT_DRIVE,
        ),
        row(
            "Landing + overcurrent",
            landing,
            overcurrent,
            DRIVE_LANDING,
            FAULT_DRIVE,
        ),
        row(
            "fault Landing + overcurrent",
            fault_landing,
            overcurrent,
            NONE,
            FAULT_IMPLAUSIBLE,
        ),
        row("Idle + overcurrent", idle, overcurrent, NONE, NONE),
        // Probe plausibility.
        row(
            "LiftOff + out of range",
            lift_off,
            out_of_range,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Hover + out of range",
            hover,
            out_of_range,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + out of range",
            tracking,
            out_of_range,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Landing + out of range",
            landing,
            out_of_range,
            NONE,
            LANDED,
        ),
        row("Idle + out of range", idle, out_of_range, NONE, NONE),
        row(
            "Hover + innovation",
            hover,
            jump,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + innovation",
            tracking,
            jump,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row("LiftOff + innovation", lift_off, jump, NONE, HOVER),
        row(
            "Hover + stuck probe",
            hover,
            stuck,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + stuck probe",
            tracking,
            stuck,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row("LiftOff + stuck probe", lift_off, stuck, NONE, HOVER),
        row(
            "Hover + SensValid clear",
            hover,
            invalid,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + SensValid clear",
            tracking,
            invalid,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row("LiftOff + SensValid clear", lift_off, invalid, NONE, HOVER),
        // Current plausibility.
        row(
            "Hover + coil open",
            hover,
            coil_open,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        row(
            "Tracking + coil open",
            tracking,
            coil_open,
            IMPLAUSIBLE,
            FAULT_IMPLAUSIBLE,
        ),
        // Limits.
        row("Hover + y error", hover, drift_y, LIMIT, FAULT_LIMIT),
        row("Hover + z error", hover, drift_z, LIMIT, FAULT_LIMIT),
        row("Tracking + y error", tracking, drift_y, LIMIT, FAULT_LIMIT),
        row(
            "LiftOff, rotor stays down",
            lift_off,
            stays_down,
            LIMIT,
            FAULT_LIMIT,
        ),
        // Ramp ends.
        row("LiftOff ramp end", lift_off, ramp_end, HOVER, NONE),
        row("host Landing ramp end", landing, ramp_end, LANDED, NONE),
        row(
            "fault Landing ramp end",
            fault_landing,
            ramp_end,
            FAULT_IMPLAUSIBLE,
            NONE,
        ),
    ]
}

#[test]
fn transition_table() {
    let mut failures = Vec::new();
    for r in rows() {
        let mut b = (r.setup)();
        let before = b.sc();
        let n0 = b.ctl.transitions.len();
        (r.trigger)(&mut b);
        let announced = b.ctl.transitions[n0..].to_vec();
        let now = r.announced.last().copied().unwrap_or(before);
        if announced != r.announced || b.sc() != now {
            failures.push(format!(
                "{}: announced {announced:?}, now {:?}; expected {:?}, now {now:?}",
                r.name,
                b.sc(),
                r.announced
            ));
            continue;
        }
        // Afterwards, with nominal sets and the rotor free again.
        b.offset = [0.0; 5];
        b.follow = true;
        b.currents = Currents::Hover;
        let n1 = b.ctl.transitions.len();
        b.run(b.periods(LIFT_TIME.max(LAND_TIME)) + 20);
        let then = b.ctl.transitions[n1..].to_vec();
        let end = r.then.last().copied().unwrap_or(now);
        if then != r.then || b.sc() != end {
            failures.push(format!(
                "{} (afterwards): announced {then:?}, now {:?}; expected {:?}, now {end:?}",
                r.name,
                b.sc(),
                r.then
            ));
        }
    }
    assert!(failures.is_empty(), "\n{}", failures.join("\n"));
}
