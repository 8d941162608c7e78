//! Scenario files: what to run (profile, clock, seed, duration, spindle and controller
//! files), a timeline of events, and checks. Unknown keys and bad values are errors naming
//! the file and line (syntax) or key (values).

use crate::metrics::Metric;
use can_protocol::messages::TelCtl;
use can_protocol::Message as _;
use plant_emulator::faults::Fault;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};

/// Scenario errors (the same file errors as every amb-hil TOML file).
pub type ScenarioError = spindle::SpindleError;

mod check;
mod event;
mod file;
use file::*;

/// The trajectory of the controller a scenario runs (its file or the built-in one, the
/// scenario's profile and settings): what the metrics compare against.
fn controller_trajectory(
    file: Option<&Path>,
    profile: can_protocol::Profile,
    settings: &[spindle::file::Setting],
) -> Result<controller::trajectory::Trajectory, controller::config::ConfigError> {
    controller::config::ControllerConfig::load(file, Some(profile), settings).map(|c| c.trajectory)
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
    /// A real-time scenario whose checks count only on a machine that holds its control rate
    /// (`hil doctor`'s verdict, measured before the run); elsewhere they are report rows that
    /// give the measured reason.
    pub needs_realtime: bool,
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
    /// `[plant] layout`: a foreign drive's frame layout the plant speaks (a layout file,
    /// `plant_emulator::process::load_layout`), relative to the scenario file.
    pub layout: Option<PathBuf>,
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
        let text = spindle::file::read_text(path)?;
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
        let profile = f
            .profile
            .parse()
            .map_err(|e: can_protocol::error::UnknownName| bad("profile", e.to_string()))?;
        let clock = f
            .clock
            .parse()
            .map_err(|e: can_protocol::error::UnknownName| bad("clock", e.to_string()))?;
        if f.needs_realtime && clock != plant_emulator::process::Clock::Realtime {
            return Err(bad(
                "needs_realtime",
                "only a scenario with clock = \"realtime\" can need the real-time clock".into(),
            ));
        }
        if !(f.duration_s.is_finite() && f.duration_s > 0.0 && f.duration_s <= 3600.0) {
            return Err(bad(
                "duration_s",
                format!("must be in (0, 3600] s, got {}", f.duration_s),
            ));
        }
        if let Some(c) = f.plant.compute_time_us {
            // In lockstep TEL_CTL reports it (see run::children): what that signal carries.
            let (lo, hi) = TelCtl::range(TelCtl::COMPUTE_TIME);
            if !(c.is_finite() && (lo.max(0.0)..=hi).contains(&(c * 1e-6))) {
                return Err(bad(
                    "plant.compute_time_us",
                    format!(
                        "must be in [0, {:.2}] µs (what TEL_CTL.ComputeTime carries), got {c}",
                        hi * 1e6
                    ),
                ));
            }
        }
        let controller_settings = spindle::file::flatten_settings(&f.controller_settings);
        let spindle_settings = spindle::file::flatten_settings(&f.spindle_settings);
        spindle::Spindle::load(rel(&f.spindle).as_deref(), &spindle_settings)
            .map_err(|e| bad("spindle_settings", e.to_string()))?;
        let controller_file = rel(&f.controller);
        let trajectory =
            controller_trajectory(controller_file.as_deref(), profile, &controller_settings)
                .map_err(|e| bad("controller_settings", e.to_string()))?;
        let sensitivity = f
            .sensitivity
            .as_ref()
            .map(|sf| sweep_spec(sf, profile, f.duration_s, &bad))
            .transpose()?;
        let mut events: Vec<Event> = f
            .event
            .iter()
            .enumerate()
            .map(|(n, e)| event::event(n, e, f.duration_s, &bad))
            .collect::<Result<_, _>>()?;
        events.sort_by(|a, b| a.at.partial_cmp(&b.at).unwrap_or(std::cmp::Ordering::Equal));
        let checks: Vec<Check> = f
            .check
            .iter()
            .enumerate()
            .map(|(n, c)| check::check(n, c, f.duration_s, &bad))
            .collect::<Result<_, _>>()?;
        if let Some(c) = &f.cut {
            check_cut(c, f.duration_s, &events, &trajectory, &bad)?;
        }
        let layout = rel(&f.plant.layout);
        if let Some(l) = &layout {
            plant_emulator::process::load_layout(l)
                .map_err(|e| bad("plant.layout", format!("{e:#}")))?;
        }
        Ok(Scenario {
            name: path
                .file_stem()
                .map_or("scenario".into(), |s| s.to_string_lossy().into_owned()),
            path: path.to_path_buf(),
            description: f.description,
            profile,
            clock,
            needs_realtime: f.needs_realtime,
            seed: f.seed,
            duration: f.duration_s,
            spindle: rel(&f.spindle),
            controller_spindle: rel(&f.controller_spindle),
            controller: controller_file,
            controller_settings,
            spindle_settings,
            watchdog_periods: f.plant.watchdog_periods,
            layout,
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

    /// The same scenario with every check a report row (those that are one keep their
    /// reason): evaluated and shown with `why`, failing nothing.
    pub fn as_report_rows(&self, why: &str) -> Scenario {
        let mut sc = self.clone();
        for c in &mut sc.checks {
            c.report_only.get_or_insert_with(|| why.to_string());
        }
        sc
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
        .map_err(|e| ScenarioError::Invalid {
            file: self.path.display().to_string(),
            key: "controller_settings".into(),
            message: e.to_string(),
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

    /// The timeline's first kill or restart of the controller: what it does (`kills`,
    /// `restarts`) and when, s.
    pub fn controller_process_event(&self) -> Option<(&'static str, f64)> {
        self.events.iter().find_map(|e| match e.action {
            Action::Kill(Process::Controller) => Some(("kills", e.at)),
            Action::Restart(Process::Controller) => Some(("restarts", e.at)),
            _ => None,
        })
    }
}

/// The `[sensitivity]` sweep, checked against the profile's period and the scenario's
/// `duration` s.
fn sweep_spec(
    sf: &SensitivityFile,
    profile: can_protocol::Profile,
    duration: f64,
    bad: &event::Bad,
) -> Result<plant_emulator::sweep::SweepSpec, ScenarioError> {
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
        .map_err(|e| bad("sensitivity", e.to_string()))?;
    if spec.end() > duration {
        return Err(bad(
            "sensitivity",
            format!(
                "the sweep ends at {:.2} s, after the scenario's duration_s = {}",
                spec.end(),
                duration
            ),
        ));
    }
    Ok(spec)
}

/// The `[cut]` table: a start within the run, a positive feed, and a feed per edge at the
/// first speed event no longer than the chord of the trajectory's windows.
fn check_cut(
    c: &CutFile,
    duration: f64,
    events: &[Event],
    trajectory: &controller::trajectory::Trajectory,
    bad: &event::Bad,
) -> Result<(), ScenarioError> {
    if !(c.start_s.is_finite() && c.start_s >= 0.0 && c.start_s < duration) {
        return Err(bad(
            "cut.start_s",
            format!(
                "must be in [0, duration_s = {}) s, got {}",
                duration, c.start_s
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
    Ok(())
}

#[cfg(test)]
mod tests;
