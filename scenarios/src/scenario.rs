//! Scenario files: what to run (profile, clock, seed, duration, spindle and controller
//! files), a timeline of events, and checks. Unknown keys and bad values are errors naming
//! the file and line (syntax) or key (values).

use crate::metrics::Metric;
use plant_emulator::faults::{parse_target, Fault, FaultClass};
use serde::Deserialize;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};

/// Scenario errors (the same file errors as every amb-hil TOML file).
pub type ScenarioError = spindle::SpindleError;

mod file;
use file::*;

/// The trajectory of the controller a scenario runs (its file or the built-in one, the
/// scenario's profile and settings): what the metrics compare against.
fn controller_trajectory(
    file: Option<&Path>,
    profile: can_protocol::Profile,
    settings: &[spindle::file::Setting],
) -> Result<controller::trajectory::Trajectory, String> {
    controller::config::ControllerConfig::load(file, Some(profile), settings)
        .map(|c| c.trajectory)
        .map_err(|e| e.to_string())
}

/// A process the runner starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Process {
    /// `controller`.
    Controller,
    /// `plant-emulator`.
    Plant,
}

/// What happens at an event.
#[derive(Clone, Debug, PartialEq)]
pub enum Action {
    /// HOST_MODE Levitate.
    Levitate,
    /// HOST_MODE Land.
    Land,
    /// HOST_SPEED to rpm (rad/s here) with an acceleration limit.
    Speed {
        /// rad/s.
        omega: f64,
        /// rad/s² (0: the motor's).
        accel: f64,
    },
    /// HOST_MODE TrackOn.
    TrackOn {
        /// Lag compensation on.
        compensate: bool,
        /// rad.
        start_angle: f64,
        /// s.
        ramp_time: f64,
    },
    /// HOST_MODE TrackOff.
    TrackOff,
    /// HOST_COMP.
    Compensation {
        /// k1.
        k1: f64,
        /// k2.
        k2: f64,
        /// k3.
        k3: f64,
    },
    /// HOST_MODE ResetFault (to controller and plant).
    ResetFault,
    /// A plant fault (scheduled in the plant: deterministic).
    Fault(Fault),
    /// Kill a process (SIGKILL).
    Kill(Process),
    /// Start a killed process again.
    Restart(Process),
    /// HOST_CUT: the machine tells the controller of the cut (from `[cut]`, unless
    /// `announce = false`).
    Cut {
        /// Board feed velocity, m/s.
        feed: f64,
        /// Depth of cut, m.
        depth: f64,
        /// Feed to go before the board meets the tip circle, m.
        approach: f64,
    },
}

/// One timeline event.
#[derive(Clone, Debug, PartialEq)]
pub struct Event {
    /// Simulated time, s.
    pub at: f64,
    /// Action.
    pub action: Action,
}

/// One check: a metric over a time window against bounds — or, with a reference, its
/// difference from (or ratio to) another metric or the same metric over another window.
#[derive(Clone, Debug, PartialEq)]
pub struct Check {
    /// Metric.
    pub metric: Metric,
    /// The probe of a per-probe metric (index into `spindle::file::PROBE_NAMES`).
    pub probe: Option<usize>,
    /// What the value is compared with, if anything: the bounds then apply to the
    /// difference or the ratio.
    pub reference: Option<Reference>,
    /// A row of the report, not a requirement: why (a known weakness, a measured limit).
    /// Evaluated and shown, it never fails the run, so an improvement never fails CI.
    pub report_only: Option<String>,
    /// Window start, s.
    pub from: f64,
    /// Window end, s.
    pub to: f64,
    /// Lower bound.
    pub min: Option<f64>,
    /// Upper bound.
    pub max: Option<f64>,
    /// Exact value.
    pub equals: Option<f64>,
}

/// The other side of a relative check: a metric (the check's own by default) over a window
/// (the check's own by default).
#[derive(Clone, Debug, PartialEq)]
pub struct Reference {
    /// Metric.
    pub metric: Metric,
    /// Window start, s.
    pub from: f64,
    /// Window end, s.
    pub to: f64,
    /// How the check's value is set against the reference's.
    pub compare: Compare,
}

/// How a relative check sets its value against its reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compare {
    /// value − reference.
    Difference,
    /// value / reference.
    Ratio,
}

impl Compare {
    /// The checked quantity.
    pub fn apply(self, value: f64, reference: f64) -> f64 {
        match self {
            Compare::Difference => value - reference,
            Compare::Ratio => value / reference,
        }
    }
}

/// A loaded scenario.
#[derive(Clone, Debug)]
pub struct Scenario {
    /// File it came from.
    pub path: PathBuf,
    /// Name (file stem).
    pub name: String,
    /// One line.
    pub description: String,
    /// Bus profile.
    pub profile: can_protocol::Profile,
    /// Clock ("lockstep" or "realtime").
    pub clock: plant_emulator::process::Clock,
    /// Seed.
    pub seed: u64,
    /// Simulated duration, s.
    pub duration: f64,
    /// Plant spindle file.
    pub spindle: Option<PathBuf>,
    /// Controller nominal spindle file.
    pub controller_spindle: Option<PathBuf>,
    /// Controller configuration file.
    pub controller: Option<PathBuf>,
    /// Settings on top of the controller's configuration (`[controller_settings]`).
    pub controller_settings: Vec<spindle::file::Setting>,
    /// Settings on top of the plant's spindle file (`[spindle_settings]`).
    pub spindle_settings: Vec<spindle::file::Setting>,
    /// Plant watchdog periods.
    pub watchdog_periods: Option<u32>,
    /// Plant modeled compute time, µs.
    pub compute_time_us: Option<f64>,
    /// Cut: (start s, feed m/min).
    pub cut: Option<(f64, f64)>,
    /// Tell the controller of the cut (HOST_CUT at its start).
    pub announce_cut: bool,
    /// Stepped-sine sensitivity measurement (ISO 14839-3) the plant plays.
    pub sensitivity: Option<plant_emulator::sweep::SweepSpec>,
    /// The controller's trajectory (geometry, shape, offset) the metrics compare against.
    pub trajectory: controller::trajectory::Trajectory,
    /// Events by time.
    pub events: Vec<Event>,
    /// Checks.
    pub checks: Vec<Check>,
}

impl Scenario {
    /// Read a scenario file.
    pub fn from_file(path: &Path) -> Result<Scenario, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
            file: path.display().to_string(),
            source: e,
        })?;
        Scenario::from_toml_str(&text, path)
    }

    /// Parse scenario text; `path` names it and anchors relative paths.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Scenario, ScenarioError> {
        let file = path.display().to_string();
        let f: File = spindle::file::parse_toml(text, &file)?;
        let bad = |key: &str, message: String| ScenarioError::Invalid {
            file: file.clone(),
            key: key.to_string(),
            message,
        };
        let dir = path.parent().unwrap_or(Path::new("."));
        let rel = |p: &Option<PathBuf>| p.as_ref().map(|p| dir.join(p));
        let profile = f.profile.parse().map_err(|e: String| bad("profile", e))?;
        let clock = f.clock.parse().map_err(|e: String| bad("clock", e))?;
        if !(f.duration_s.is_finite() && f.duration_s > 0.0 && f.duration_s <= 3600.0) {
            return Err(bad(
                "duration_s",
                format!("must be in (0, 3600] s, got {}", f.duration_s),
            ));
        }
        let controller_settings = spindle::file::flatten_settings(&f.controller_settings);
        let spindle_settings = spindle::file::flatten_settings(&f.spindle_settings);
        spindle::Spindle::load(rel(&f.spindle).as_deref(), &spindle_settings)
            .map_err(|e| bad("spindle_settings", e.to_string()))?;
        let controller_file = rel(&f.controller);
        let trajectory =
            controller_trajectory(controller_file.as_deref(), profile, &controller_settings)
                .map_err(|e| bad("controller_settings", e))?;
        let sensitivity = match &f.sensitivity {
            Some(sf) => {
                let probes = sf
                    .probes
                    .iter()
                    .map(|n| {
                        spindle::file::PROBE_NAMES
                            .iter()
                            .position(|p| p == n)
                            .ok_or_else(|| {
                                bad(
                                    "sensitivity.probes",
                                    format!(
                                        "unknown probe '{n}' (one of {})",
                                        spindle::file::PROBE_NAMES.join(", ")
                                    ),
                                )
                            })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                let spec = plant_emulator::sweep::SweepSpec {
                    probes,
                    amplitude: sf.amplitude_um * 1e-6,
                    f_min: sf.f_min_hz,
                    f_max: sf.f_max_hz,
                    points: sf.points,
                    start: sf.start_s,
                };
                spec.validate(profile.period())
                    .map_err(|e| bad("sensitivity", e))?;
                if spec.end() > f.duration_s {
                    return Err(bad(
                        "sensitivity",
                        format!(
                            "the sweep ends at {:.2} s, after the scenario's duration_s = {}",
                            spec.end(),
                            f.duration_s
                        ),
                    ));
                }
                Some(spec)
            }
            None => None,
        };
        let mut events = Vec::new();
        for (n, e) in f.event.iter().enumerate() {
            let key = |k: &str| format!("event[{n}].{k}");
            if !(e.at_s.is_finite() && e.at_s >= 0.0) {
                return Err(bad(&key("at_s"), format!("must be ≥ 0, got {}", e.at_s)));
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
                "speed" => {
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
                    Action::Speed {
                        omega: fits(omega, "rpm", "SpeedSetpoint", rpm, "rpm")?,
                        accel: if accel == 0.0 {
                            0.0
                        } else {
                            fits(accel, "accel_rad_s2", "AccelLimit", accel, "rad/s²")?
                        },
                    }
                }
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
                "fault" => {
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
                        Some(toml::Value::Integer(i)) => parse_target(class, &i.to_string())
                            .map_err(|m| bad(&key("target"), m))?,
                        Some(v) => {
                            return Err(bad(&key("target"), format!("a name or a number, got {v}")))
                        }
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
                    Action::Fault(Fault {
                        class,
                        target,
                        param,
                        start: e.at_s,
                        duration: e.duration_s,
                    })
                }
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
            events.push(Event { at: e.at_s, action });
        }
        events.sort_by(|a, b| a.at.partial_cmp(&b.at).unwrap_or(std::cmp::Ordering::Equal));
        let mut checks = Vec::new();
        for (n, c) in f.check.iter().enumerate() {
            let key = |k: &str| format!("check[{n}].{k}");
            let metric: Metric = c.metric.parse().map_err(|e| bad(&key("metric"), e))?;
            let probe = match (&c.probe, metric.needs_probe()) {
                (Some(p), true) => Some(
                    spindle::file::PROBE_NAMES
                        .iter()
                        .position(|n| n == p)
                        .ok_or_else(|| {
                            bad(
                                &key("probe"),
                                format!(
                                    "unknown probe '{p}' (one of: {})",
                                    spindle::file::PROBE_NAMES.join(", ")
                                ),
                            )
                        })?,
                ),
                (None, true) => {
                    return Err(bad(&key("probe"), format!("{metric} needs a probe")));
                }
                (Some(_), false) => {
                    return Err(bad(
                        &key("probe"),
                        format!("{metric} is not a per-probe metric"),
                    ));
                }
                (None, false) => None,
            };
            if c.min.is_none() && c.max.is_none() && c.equals.is_none() {
                return Err(bad(&key("max"), "a check needs min, max or equals".into()));
            }
            let from = c.from_s.unwrap_or(0.0);
            let to = c.to_s.unwrap_or(f.duration_s);
            if from >= to || from.is_nan() || to.is_nan() {
                return Err(bad(&key("to_s"), format!("window [{from}, {to}] is empty")));
            }
            let reference = match &c.reference {
                None => None,
                Some(r) => {
                    let rkey = |k: &str| key(&format!("reference.{k}"));
                    let rm = match &r.metric {
                        Some(m) => m.parse().map_err(|e| bad(&rkey("metric"), e))?,
                        None => metric,
                    };
                    if rm.needs_probe() != metric.needs_probe() {
                        return Err(bad(
                            &rkey("metric"),
                            "a per-probe metric is compared only with another per-probe metric \
                             (of the same probe)"
                                .into(),
                        ));
                    }
                    let (rf, rt) = (r.from_s.unwrap_or(from), r.to_s.unwrap_or(to));
                    if rf >= rt || rf.is_nan() || rt.is_nan() {
                        return Err(bad(&rkey("to_s"), format!("window [{rf}, {rt}] is empty")));
                    }
                    let compare = match r.compare.as_deref() {
                        None | Some("difference") => Compare::Difference,
                        Some("ratio") => Compare::Ratio,
                        Some(o) => {
                            return Err(bad(
                                &rkey("compare"),
                                format!("unknown comparison '{o}' (difference, ratio)"),
                            ))
                        }
                    };
                    if rm == metric && (rf, rt) == (from, to) {
                        return Err(bad(
                            &key("reference"),
                            "the reference is the check itself (give another metric or window)"
                                .into(),
                        ));
                    }
                    Some(Reference {
                        metric: rm,
                        from: rf,
                        to: rt,
                        compare,
                    })
                }
            };
            for (k, v) in [("min", c.min), ("max", c.max), ("equals", c.equals)] {
                if v.is_some_and(|v| !v.is_finite()) {
                    return Err(bad(&key(k), "bound is not a finite number".into()));
                }
            }
            if c.report_only
                .as_deref()
                .is_some_and(|r| r.trim().is_empty())
            {
                return Err(bad(&key("report_only"), "give the reason".into()));
            }
            checks.push(Check {
                metric,
                probe,
                reference,
                report_only: c.report_only.clone(),
                from,
                to,
                min: c.min,
                max: c.max,
                equals: c.equals,
            });
        }
        if let Some(c) = &f.cut {
            if !(c.start_s.is_finite() && c.start_s >= 0.0 && c.start_s < f.duration_s) {
                return Err(bad(
                    "cut.start_s",
                    format!(
                        "must be in [0, duration_s = {}) s, got {}",
                        f.duration_s, c.start_s
                    ),
                ));
            }
            if !(c.feed_m_per_min.is_finite() && c.feed_m_per_min > 0.0) {
                return Err(bad(
                    "cut.feed_m_per_min",
                    format!("must be > 0, got {}", c.feed_m_per_min),
                ));
            }
            // f_z = v_f / (edges · n) at the first speed: beyond the chord L of the trajectory's
            // windows the edges cannot finish the surface between them.
            let first_speed = events.iter().find_map(|e| match e.action {
                Action::Speed { omega, .. } if omega > 0.0 => Some(omega),
                _ => None,
            });
            if let Some(omega) = first_speed {
                let g = trajectory.geometry;
                let f_z = c.feed_m_per_min / 60.0 / (f64::from(g.edges) * omega / TAU);
                if f_z > 1.001 * g.chord() {
                    return Err(bad(
                        "cut.feed_m_per_min",
                        format!(
                            "the feed per edge f_z = {:.3} mm at the first speed exceeds the \
                             chord L = {:.3} mm of the windows (R, N, edges): the surface between \
                             the windows would stay uncut",
                            f_z * 1e3,
                            g.chord() * 1e3
                        ),
                    ));
                }
            }
        }
        Ok(Scenario {
            name: path
                .file_stem()
                .map_or("scenario".into(), |s| s.to_string_lossy().into_owned()),
            path: path.to_path_buf(),
            description: f.description,
            profile,
            clock,
            seed: f.seed,
            duration: f.duration_s,
            spindle: rel(&f.spindle),
            controller_spindle: rel(&f.controller_spindle),
            controller: controller_file,
            controller_settings,
            spindle_settings,
            watchdog_periods: f.plant.watchdog_periods,
            compute_time_us: f.plant.compute_time_us,
            announce_cut: f.cut.as_ref().is_none_or(|c| c.announce),
            cut: f.cut.map(|c| (c.start_s, c.feed_m_per_min)),
            sensitivity,
            trajectory,
            events,
            checks,
        })
    }

    /// The plant's (true) spindle: the scenario's file or the nominal one, with the
    /// scenario's spindle settings.
    pub fn plant_spindle(&self) -> Result<spindle::Spindle, ScenarioError> {
        spindle::Spindle::load(self.spindle.as_deref(), &self.spindle_settings)
    }

    /// This scenario with more controller settings on top of its own (later ones win); the
    /// trajectory the metrics compare against follows them.
    pub fn with_settings(
        &self,
        extra: &[spindle::file::Setting],
    ) -> Result<Scenario, ScenarioError> {
        let mut sc = self.clone();
        sc.controller_settings.extend(extra.iter().cloned());
        sc.trajectory = controller_trajectory(
            sc.controller.as_deref(),
            sc.profile,
            &sc.controller_settings,
        )
        .map_err(|message| ScenarioError::Invalid {
            file: self.path.display().to_string(),
            key: "controller_settings".into(),
            message,
        })?;
        Ok(sc)
    }

    /// This scenario at another spin speed: every speed event goes to `rpm` and the feed
    /// scales with it (same feed per edge), the board meeting the tool at the same time.
    pub fn at_speed(&self, rpm: f64) -> Result<Scenario, ScenarioError> {
        let bad = |message: String| ScenarioError::Invalid {
            file: self.path.display().to_string(),
            key: "event.rpm".into(),
            message,
        };
        if !(rpm.is_finite() && rpm > 0.0) {
            return Err(bad(format!("speed must be > 0 rpm, got {rpm}")));
        }
        let omega = plant_emulator::process::rpm(rpm);
        let mut sc = self.clone();
        let mut base = None;
        for e in &mut sc.events {
            if let Action::Speed { omega: w, .. } = &mut e.action {
                base.get_or_insert(*w);
                *w = omega;
            }
        }
        let Some(base) = base.filter(|w| *w > 0.0) else {
            return Err(bad("the scenario has no speed event to change".into()));
        };
        if let Some((start, feed)) = sc.cut {
            let ratio = omega / base;
            let spindle = self.plant_spindle()?;
            let board = plant_emulator::workpiece::Board::new(&spindle, feed / 60.0, start);
            // Keep the moment of first contact: the feed start moves by the shorter approach.
            let contact = board.first_contact();
            let approach = (contact - start) / ratio;
            sc.cut = Some(((contact - approach).max(0.0), feed * ratio));
        }
        sc.name = format!("{}-{rpm:.0}rpm", self.name);
        Ok(sc)
    }

    /// The runner's timeline: the scenario's events and, with a `[cut]` that is announced,
    /// HOST_CUT at its start with the feed, the plant spindle's depth of cut (the machine's
    /// setting, as an operator would enter it) and the runner's approach distance.
    pub fn timeline(&self, plant: &spindle::Spindle) -> Vec<Event> {
        let mut events = self.events.clone();
        if let (Some((start, feed)), true) = (self.cut, self.announce_cut) {
            let at = events.partition_point(|e| e.at <= start);
            events.insert(
                at,
                Event {
                    at: start,
                    action: Action::Cut {
                        feed: feed / 60.0,
                        depth: plant.workpiece.depth_of_cut,
                        approach: spindle::workpiece::APPROACH,
                    },
                },
            );
        }
        events
    }

    /// The same scenario without its fault events (nothing injected; checks unchanged).
    pub fn without_faults(mut self) -> Scenario {
        self.events
            .retain(|e| !matches!(e.action, Action::Fault(_)));
        self
    }

    /// Plant faults of the timeline: the plant schedules them itself (given on its command
    /// line), so they act in the same period in every run.
    pub fn plant_faults(&self) -> Vec<Fault> {
        self.events
            .iter()
            .filter_map(|e| match &e.action {
                Action::Fault(f) => Some(*f),
                _ => None,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests;
