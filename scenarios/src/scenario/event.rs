//! The timeline of a scenario file: each `[[event]]` checked into an [`Event`], every value
//! it needs present, finite and within what its frame carries.

use super::*;
use plant_emulator::faults::{parse_target, Fault, FaultClass};

/// The error of a key of the file being read.
pub(super) type Bad<'a> = dyn Fn(&str, String) -> ScenarioError + 'a;

/// `event[n]`, checked: its time (within the run of `duration` s) and its action with every
/// value the action needs.
pub(super) fn event(
    n: usize,
    e: &EventFile,
    duration: f64,
    bad: &Bad,
) -> Result<Event, ScenarioError> {
    let key = |k: &str| format!("event[{n}].{k}");
    // An event at or after the end would never be sent: an error, not a silent drop.
    if !(e.at_s.is_finite() && e.at_s >= 0.0 && e.at_s < duration) {
        return Err(bad(
            &key("at_s"),
            format!("must be in [0, duration_s = {duration}) s, got {}", e.at_s),
        ));
    }
    // A value the action needs: present and finite (NaN or ∞ would reach the bus as
    // a value no signal can carry).
    let need = |v: Option<f64>, k: &str| {
        let v = v.ok_or_else(|| bad(&key(k), format!("'{}' needs {k}", e.action)))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(bad(&key(k), format!("must be a finite number, got {v}")))
        }
    };
    let optional = |v: Option<f64>, k: &str, default: f64| match v {
        None => Ok(default),
        Some(v) => need(Some(v), k),
    };
    let process = |e: &EventFile| -> Result<Process, ScenarioError> {
        match e.process.as_deref() {
            Some("controller") => Ok(Process::Controller),
            Some("plant") => Ok(Process::Plant),
            other => Err(bad(
                &key("process"),
                format!("expected \"controller\" or \"plant\", got {other:?}"),
            )),
        }
    };
    let action = match e.action.as_str() {
        "levitate" => Action::Levitate,
        "land" => Action::Land,
        "speed" => speed(e, &key, bad, &need, &optional)?,
        "track_on" => Action::TrackOn {
            compensate: e.compensate.unwrap_or(false),
            start_angle: optional(e.start_angle_deg, "start_angle_deg", 0.0)?.to_radians(),
            ramp_time: optional(e.ramp_time_s, "ramp_time_s", 0.05)?,
        },
        "track_off" => Action::TrackOff,
        "compensation" => Action::Compensation {
            k1: need(e.k1, "k1")?,
            k2: need(e.k2, "k2")?,
            k3: need(e.k3, "k3")?,
        },
        "reset_fault" => Action::ResetFault,
        "fault" => fault(e, &key, bad)?,
        "kill" => Action::Kill(process(e)?),
        "restart" => match process(e)? {
            // The simulation lives in the plant: a new plant would start a new one at
            // t = 0, so a killed plant ends the run instead.
            Process::Plant => {
                return Err(bad(
                    &key("process"),
                    "the plant cannot be restarted (killing it ends the run)".into(),
                ))
            }
            p => Action::Restart(p),
        },
        other => {
            return Err(bad(
                &key("action"),
                format!(
                    "unknown action '{other}' (levitate, land, speed, track_on, track_off, \
                     compensation, reset_fault, fault, kill, restart)"
                ),
            ))
        }
    };
    Ok(Event { at: e.at_s, action })
}

type Need<'a> = dyn Fn(Option<f64>, &str) -> Result<f64, ScenarioError> + 'a;
type Optional<'a> = dyn Fn(Option<f64>, &str, f64) -> Result<f64, ScenarioError> + 'a;

/// A `speed` event: rpm and acceleration limit, within what HOST_SPEED carries.
fn speed(
    e: &EventFile,
    key: &dyn Fn(&str) -> String,
    bad: &Bad,
    need: &Need,
    optional: &Optional,
) -> Result<Action, ScenarioError> {
    // The values go out in HOST_SPEED: they must fit its signals (amb.dbc).
    let fits = |v: f64, k: &str, signal: &str, shown: f64, unit: &str| {
        let range = can_protocol::Catalog::amb()
            .message("HOST_SPEED")
            .and_then(|m| m.signal(signal))
            .map(|g| (g.min, g.max))
            .map_err(|e| bad(&key(k), e.to_string()))?;
        if (range.0..=range.1).contains(&v) {
            Ok(v)
        } else {
            Err(bad(
                &key(k),
                format!(
                    "{shown} is outside what HOST_SPEED.{signal} carries ({:.1} to {:.1} {unit})",
                    range.0 * shown / v,
                    range.1 * shown / v
                ),
            ))
        }
    };
    let rpm = need(e.rpm, "rpm")?;
    let accel = optional(e.accel_rad_s2, "accel_rad_s2", 0.0)?;
    let omega = plant_emulator::process::rpm(rpm);
    Ok(Action::Speed {
        omega: fits(omega, "rpm", "SpeedSetpoint", rpm, "rpm")?,
        accel: if accel == 0.0 {
            0.0
        } else {
            fits(accel, "accel_rad_s2", "AccelLimit", accel, "rad/s²")?
        },
    })
}

/// A `fault` event: class, target, parameter and duration, checked for the class.
fn fault(e: &EventFile, key: &dyn Fn(&str) -> String, bad: &Bad) -> Result<Action, ScenarioError> {
    let class: FaultClass = e
        .class
        .as_deref()
        .ok_or_else(|| bad(&key("class"), "a fault needs a class".into()))?
        .parse()
        .map_err(|m: String| bad(&key("class"), m))?;
    let target = match &e.target {
        None => 0,
        Some(toml::Value::String(s)) => {
            parse_target(class, s).map_err(|m| bad(&key("target"), m))?
        }
        Some(toml::Value::Integer(i)) => {
            parse_target(class, &i.to_string()).map_err(|m| bad(&key("target"), m))?
        }
        Some(v) => return Err(bad(&key("target"), format!("a name or a number, got {v}"))),
    };
    let param = e.param.unwrap_or(0.0);
    class
        .check_param(param)
        .map_err(|m| bad(&key("param"), m))?;
    if let Some(d) = e.duration_s {
        if !(d.is_finite() && d > 0.0) {
            return Err(bad(&key("duration_s"), format!("must be > 0, got {d}")));
        }
    }
    Ok(Action::Fault(Fault {
        class,
        target,
        param,
        start: e.at_s,
        duration: e.duration_s,
    }))
}
