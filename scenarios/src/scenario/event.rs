//! The timeline of a scenario file: each `[[event]]` checked into an [`Event`], every value
//! it needs present, finite and within what its frame carries.

use super::*;
use can_protocol::messages::{HostComp, HostMode, HostSpeed};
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
        "track_on" => {
            // An angle is taken modulo a turn; the ramp must fit HOST_MODE.RampTime.
            let deg = optional(e.start_angle_deg, "start_angle_deg", 0.0)?.rem_euclid(360.0);
            let ramp = optional(e.ramp_time_s, "ramp_time_s", 0.05)?;
            Action::TrackOn {
                compensate: e.compensate.unwrap_or(false),
                start_angle: carried(
                    HostMode::NAME,
                    HostMode::START_ANGLE.name,
                    deg.to_radians(),
                    &key("start_angle_deg"),
                    (deg, "°"),
                    bad,
                )?,
                ramp_time: carried(
                    HostMode::NAME,
                    HostMode::RAMP_TIME.name,
                    ramp,
                    &key("ramp_time_s"),
                    (ramp, "s"),
                    bad,
                )?,
            }
        }
        "track_off" => Action::TrackOff,
        "compensation" => {
            // The gains go out in HOST_COMP.
            let gain = |v: Option<f64>, k: &str, signal: &str| -> Result<f64, ScenarioError> {
                let v = need(v, k)?;
                carried(HostComp::NAME, signal, v, &key(k), (v, ""), bad)
            };
            Action::Compensation {
                k1: gain(e.k1, "k1", HostComp::K1.name)?,
                k2: gain(e.k2, "k2", HostComp::K2.name)?,
                k3: gain(e.k3, "k3", HostComp::K3.name)?,
            }
        }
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

/// `v` if the frame `msg`'s `signal` carries it (its range in amb.dbc), else an error at
/// `key` that shows the value as the file gave it (`shown` in `unit`, scaled alike).
fn carried(
    msg: &str,
    signal: &str,
    v: f64,
    key: &str,
    (shown, unit): (f64, &str),
    bad: &Bad,
) -> Result<f64, ScenarioError> {
    let range = can_protocol::Catalog::amb()
        .signal_range(msg, signal)
        .map_err(|e| bad(key, e.to_string()))?;
    if (range.0..=range.1).contains(&v) {
        return Ok(v);
    }
    // The file's unit: the range scaled by the same factor as the value (1 when v is 0).
    let scale = if v == 0.0 { 1.0 } else { shown / v };
    Err(bad(
        key,
        format!(
            "{shown} is outside what {msg}.{signal} carries ({:.3} to {:.3} {unit})",
            range.0 * scale,
            range.1 * scale
        ),
    ))
}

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
        carried(HostSpeed::NAME, signal, v, &key(k), (shown, unit), bad)
    };
    let rpm = need(e.rpm, "rpm")?;
    let accel = optional(e.accel_rad_s2, "accel_rad_s2", 0.0)?;
    let omega = plant_emulator::process::rpm(rpm);
    Ok(Action::Speed {
        omega: fits(omega, "rpm", HostSpeed::SPEED_SETPOINT.name, rpm, "rpm")?,
        accel: if accel == 0.0 {
            0.0
        } else {
            fits(
                accel,
                "accel_rad_s2",
                HostSpeed::ACCEL_LIMIT.name,
                accel,
                "rad/s²",
            )?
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
        .map_err(|m: can_protocol::error::UnknownName| bad(&key("class"), m.to_string()))?;
    let target = match &e.target {
        None => 0,
        Some(toml::Value::String(s)) => {
            parse_target(class, s).map_err(|m| bad(&key("target"), m.to_string()))?
        }
        Some(toml::Value::Integer(i)) => {
            parse_target(class, &i.to_string()).map_err(|m| bad(&key("target"), m.to_string()))?
        }
        Some(v) => return Err(bad(&key("target"), format!("a name or a number, got {v}"))),
    };
    let param = e.param.unwrap_or(0.0);
    class
        .check_param(param)
        .map_err(|m| bad(&key("param"), m.to_string()))?;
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
