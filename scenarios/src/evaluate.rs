//! From a recorded run to numbers: the value of every metric over a time window, from the
//! decoded bus tables, the plant's and controller's reports and the generated surface, and
//! checks against their bounds.

use crate::metrics::{self, Metric};
use crate::record::Table;
use crate::scenario::{Check, Scenario};
use can_protocol::messages::{
    ClDutyA, ClDutyB, ClSensCurA, ClSensCurB, ClSensPosA, ClSensPosB, FdDuty, FdSens, HbCtl,
    TelCtl, TelPlant,
};
use can_protocol::Message as _;
use can_protocol::{Catalog, DutySet, ProfileCodec, SensorSet};
use std::collections::BTreeMap;
use std::path::Path;

/// One point of a measured sensitivity function.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SensitivityPoint {
    /// Probe name.
    pub probe: String,
    /// Frequency, Hz.
    pub freq_hz: f64,
    /// |G_s|.
    pub magnitude: f64,
    /// Step start (simulated), s.
    pub at_s: f64,
}

/// The finished part of the generated surface for a time window, board positions u (m):
/// those the tool centre passed, by more than one chord L, during the window (and 1 mm in
/// from the board's edge). None without a cut or when the window finished nothing.
pub fn finished_region(
    sc: &Scenario,
    spindle: &spindle::Spindle,
    from: f64,
    to: f64,
) -> Option<(f64, f64)> {
    let (start, feed) = sc.cut?;
    let board = plant_emulator::workpiece::Board::new(spindle, feed / 60.0, start);
    let u0 = board.u_of(0.0, from.max(start)).max(0.0) + 1e-3;
    let u1 = board.u_of(0.0, to) - sc.trajectory.geometry.chord();
    (u1 > u0).then_some((u0, u1))
}

/// Messages that carry the probe positions, the coil currents, the duties (either profile).
pub(crate) const SENSOR_POSITION_MSGS: [&str; 3] =
    [FdSens::NAME, ClSensPosA::NAME, ClSensPosB::NAME];
pub(crate) const SENSOR_CURRENT_MSGS: [&str; 3] =
    [FdSens::NAME, ClSensCurA::NAME, ClSensCurB::NAME];
pub(crate) const DUTY_MSGS: [&str; 3] = [FdDuty::NAME, ClDutyA::NAME, ClDutyB::NAME];

/// A recorded signal, from whichever of `msgs` carries it: (t, values).
pub(crate) fn signal<'a>(
    tables: &'a BTreeMap<String, Table>,
    msgs: &[&str],
    sig: &str,
) -> Option<(&'a [f64], &'a [f64])> {
    msgs.iter()
        .filter_map(|m| tables.get(*m))
        .find_map(|t| t.col(sig).map(|c| (&t.t[..], c)))
}

/// The probe signal the controller receives (sensor frames), per probe: (t, value m).
pub(crate) fn probe_signal(
    tables: &BTreeMap<String, Table>,
    probe: usize,
) -> Option<(&[f64], &[f64])> {
    let sig = [
        FdSens::POS_FRONT_Y.name,
        FdSens::POS_FRONT_Z.name,
        FdSens::POS_REAR_Y.name,
        FdSens::POS_REAR_Z.name,
        FdSens::POS_AXIAL.name,
    ][probe];
    signal(tables, &SENSOR_POSITION_MSGS, sig)
}

/// The sensitivity function measured by the stepped sine: per step, the fundamental of
/// the controller's probe input over the measuring part against the excitation amplitude.
pub(crate) fn sensitivity_curve(
    tables: &BTreeMap<String, Table>,
    sw: &plant_emulator::sweep::SweepSpec,
) -> Vec<SensitivityPoint> {
    let mut out = Vec::new();
    for st in sw.steps() {
        let Some((t, v)) = probe_signal(tables, st.probe) else {
            continue;
        };
        let r = t.partition_point(|&x| x < st.measure)..t.partition_point(|&x| x < st.end);
        let tt: Vec<f64> = t[r.clone()].iter().map(|x| x - st.start).collect();
        out.push(SensitivityPoint {
            probe: spindle::file::PROBE_NAMES[st.probe].to_string(),
            freq_hz: st.freq,
            magnitude: metrics::sensitivity_magnitude(&tt, &v[r], st.freq, sw.amplitude),
            at_s: st.start,
        });
    }
    out
}

/// The ideal (uncompensated, full amplitude) trajectory at spin angle φ.
pub(crate) fn ideal_y(sc: &Scenario, phi: f64) -> f64 {
    sc.trajectory.ideal(phi).0
}

pub(crate) fn read_surface(p: &Path) -> Option<(Vec<f64>, Vec<f64>)> {
    let text = std::fs::read_to_string(p).ok()?;
    let mut u = Vec::new();
    let mut h = Vec::new();
    for line in text.lines().skip(1) {
        let (a, b) = line.split_once(',')?;
        u.push(a.parse().ok()?);
        h.push(b.parse().ok()?);
    }
    Some((u, h))
}

/// Everything a run left behind that metrics are computed from.
pub(crate) struct RunData<'a> {
    /// The scenario run.
    pub sc: &'a Scenario,
    /// The plant's spindle (its geometry places the probes).
    pub spindle: &'a spindle::Spindle,
    /// Decoded frames by message name, stamped with simulated time.
    pub tables: &'a BTreeMap<String, Table>,
    /// The generated surface (u m, height m).
    pub surface: Option<&'a (Vec<f64>, Vec<f64>)>,
    /// The plant's report (`plant.json`), Null if absent.
    pub plant: &'a serde_json::Value,
    /// The controller's report (`controller.json`), Null if absent.
    pub controller: &'a serde_json::Value,
    /// The measured sensitivity function.
    pub sensitivity: &'a [SensitivityPoint],
    /// Frames the recorder missed.
    pub missed: u64,
    /// The control frames (sensor and duty): simulated time and exact wire time, s (the
    /// bits of each frame counted once, when it was recorded).
    pub control_frames: &'a [(f64, f64)],
    /// The controller is not the built-in one: what it does not report makes a check not
    /// applicable instead of failed.
    pub foreign: bool,
}

impl RunData<'_> {
    /// Every metric that needs no probe over [0, to]: the run-wide table of metrics.json.
    pub fn run_wide(&self, to: f64) -> BTreeMap<String, f64> {
        Metric::ALL
            .iter()
            .filter(|m| !m.needs_probe())
            .map(|&m| (m.name().to_string(), self.value(m, None, 0.0, to)))
            .collect()
    }

    /// A check's value (relative to its reference if it has one) against its bounds.
    pub fn check(&self, c: &Check) -> CheckResult {
        if let Some(why) = self.not_applicable(c) {
            let mut r = evaluate(c, f64::NAN);
            r.pass = false;
            r.not_applicable = Some(why);
            return r;
        }
        let value = self.value(c.metric, c.probe, c.from, c.to);
        let (value, reference) = match &c.reference {
            None => (value, None),
            Some(r) => {
                let v = self.value(r.metric, c.probe, r.from, r.to);
                let op = match r.compare {
                    crate::scenario::Compare::Difference => "minus",
                    crate::scenario::Compare::Ratio => "over",
                };
                (
                    r.compare.apply(value, v),
                    Some(format!("{op} {}[{}, {}] = {v:.4}", r.metric, r.from, r.to)),
                )
            }
        };
        let mut r = evaluate(c, value);
        r.reference = reference;
        r
    }

    /// Why a check cannot be made with this run's controller, when it cannot: a foreign
    /// controller whose report lacks what the check's metric (or its reference's) needs.
    fn not_applicable(&self, c: &Check) -> Option<String> {
        if !self.foreign {
            return None;
        }
        let metrics = std::iter::once(c.metric).chain(c.reference.as_ref().map(|r| r.metric));
        for m in metrics {
            if let Some(k) = m
                .controller_report_keys()
                .iter()
                .find(|k| self.controller.get(**k).is_none())
            {
                return Some(if self.controller.is_null() {
                    format!(
                        "{m} needs the controller's report (controller.json), and it wrote none"
                    )
                } else {
                    format!("{m} needs \"{k}\" in the controller's report, and it has none")
                });
            }
        }
        None
    }

    /// The probe's readings as the controller received them (sensor frames) in [from, to],
    /// each paired with the true rotor displacement at the probe's plane in the plant
    /// telemetry of the same period: (reading, truth), m. A sensor frame leaves at its
    /// period's start, before that period's telemetry, so it is stamped with the previous
    /// period's time (see `SimStamps`): its period's row is the first one after its stamp.
    fn probe_pairs(&self, probe: usize, from: f64, to: f64) -> Option<Vec<(f64, f64)>> {
        let (t, v) = probe_signal(self.tables, probe)?;
        let p = self.tables.get(TelPlant::NAME)?;
        let cols: Vec<&[f64]> = [
            TelPlant::TRUE_X.name,
            TelPlant::TRUE_Y.name,
            TelPlant::TRUE_Z.name,
            TelPlant::TRUE_PSI.name,
            TelPlant::TRUE_THETA.name,
        ]
        .iter()
        .map(|n| p.col(n))
        .collect::<Option<_>>()?;
        let layout = &self.spindle.layout;
        let plane = [
            layout.front_sensor,
            layout.front_sensor,
            layout.rear_sensor,
            layout.rear_sensor,
        ];
        let pairs: Vec<(f64, f64)> = (t.partition_point(|&x| x < from)
            ..t.partition_point(|&x| x <= to))
            .filter_map(|k| {
                let row = p.t.partition_point(|&x| x <= t[k]);
                if row >= p.t.len() {
                    return None;
                }
                let pose = spindle::Pose {
                    x: cols[0][row],
                    y: cols[1][row],
                    z: cols[2][row],
                    psi: cols[3][row],
                    theta: cols[4][row],
                };
                let truth = match probe {
                    4 => pose.x,
                    k => {
                        let (y, z) = pose.at(plane[k]);
                        if k % 2 == 0 {
                            y
                        } else {
                            z
                        }
                    }
                };
                Some((v[k], truth))
            })
            .collect();
        (!pairs.is_empty()).then_some(pairs)
    }

    /// The value of `metric` (of `probe`, for a per-probe one) over [from, to]; NaN when
    /// the run has no data for it.
    pub fn value(&self, metric: Metric, probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let plant = self.tables.get(TelPlant::NAME);
        let rows = |t: &Table| rows_in(t, from, to);
        let num = |k: &str| self.plant[k].as_f64().unwrap_or(nan);
        let fault = |k: &str| self.plant["faults"][k].as_f64().unwrap_or(nan);
        // What both receivers rejected: the controller's counters and the plant's.
        let rejected = |k: &str| {
            self.controller[k].as_f64().unwrap_or(nan)
                + self.plant["rejected"][k].as_f64().unwrap_or(nan)
        };
        match metric {
            Metric::LagUs
            | Metric::LagDeg
            | Metric::OvershootPct
            | Metric::WindowErrorRmsUm
            | Metric::WindowErrorMaxUm
            | Metric::OutsideErrorRmsUm => self.tracking(metric, probe, from, to),
            Metric::HoverErrorRmsUm | Metric::PeakDisplacementUm => {
                self.hover(metric, probe, from, to)
            }
            Metric::SurfacePvUm | Metric::SurfaceWavelengthMm => {
                self.surface(metric, probe, from, to)
            }
            Metric::BearingForceAcRmsN => self.bearing_force_ac(metric, probe, from, to),
            Metric::DutyPeakPct | Metric::DutySaturatedPct => self.duty(metric, probe, from, to),
            Metric::CoilCurrentAcRmsA | Metric::CopperLossW | Metric::CurrentPeakA => {
                self.coil_current(metric, probe, from, to)
            }
            Metric::RunoutIdErrorPct => self.runout_id(metric, probe, from, to),
            Metric::LearnedRevolutions => self.controller["learned_revolutions"]
                .as_f64()
                .unwrap_or(nan),
            Metric::SensitivityPeak | Metric::SensitivityPeakDb | Metric::SensitivityZone => {
                self.sensitivity(metric, probe, from, to)
            }
            Metric::Touchdowns => self.touchdown_count(metric, probe, from, to),
            Metric::WatchdogTrips => num("watchdog_trips"),
            Metric::LockstepTimeouts => num("lockstep_timeouts"),
            Metric::LockstepGaveUpS => num("lockstep_gave_up_s"),
            Metric::RejectedWrongEcho => {
                self.plant["rejected"]["wrong_echo"].as_f64().unwrap_or(nan)
            }
            Metric::MissedCommands => num("missed_commands"),
            Metric::DutySets => num("duty_sets"),
            Metric::LatencyMeanUs => num("latency_mean_s") * 1e6,
            Metric::MissedFrames => self.missed as f64,
            Metric::BusLoadPct | Metric::BusLoadModelErrorPct => {
                self.bus_load(metric, probe, from, to)
            }
            Metric::DetectTimeMs => self.detect_time(metric, probe, from, to),
            Metric::FinalState => self
                .tables
                .get(TelCtl::NAME)
                .and_then(|c| c.at(TelCtl::CTL_STATE.name, to))
                .or_else(|| {
                    self.tables
                        .get(HbCtl::NAME)
                        .and_then(|h| h.at(HbCtl::STATE.name, to))
                })
                .unwrap_or(nan),
            Metric::SpinSpeedRpm => {
                let Some(p) = plant else { return nan };
                let w = &p.col(TelPlant::SPIN_SPEED.name).unwrap_or(&[])[rows(p)];
                if w.is_empty() {
                    return nan;
                }
                plant_emulator::process::to_rpm(w.iter().sum::<f64>() / w.len() as f64)
            }
            Metric::NetBearingForce1xN => self.net_bearing_force1x_n(metric, probe, from, to),
            Metric::CutForcePeakN => {
                let Some(p) = plant else { return nan };
                let (Some(y), Some(z)) = (
                    p.col(TelPlant::CUT_FORCE_Y.name),
                    p.col(TelPlant::CUT_FORCE_Z.name),
                ) else {
                    return nan;
                };
                let f: Vec<f64> = rows(p).map(|k| y[k].hypot(z[k])).collect();
                metrics::max_abs(&f)
            }
            Metric::ProbeErrorMeanUm
            | Metric::ProbeErrorRmsUm
            | Metric::ProbeReadingPeakUm
            | Metric::ProbeTrueMeanUm
            | Metric::ProbeTruePeakUm => self.probe_error(metric, probe, from, to),
            Metric::FramesCorrupted => fault("corrupted"),
            Metric::FramesDropped => fault("dropped_tx") + fault("dropped_rx"),
            Metric::FramesDuplicated => fault("duplicated"),
            Metric::SetsStale => fault("stale"),
            Metric::DutySetsDelayed => fault("delayed"),
            Metric::AddedLatencyMeanUs => fault("delay_total_s") / fault("delayed") * 1e6,
            Metric::EncoderCountsMissed => fault("encoder_counts_missed"),
            Metric::RejectedBadCrc => rejected("bad_crc"),
            Metric::RejectedRepeated => rejected("repeated"),
            Metric::FramesLost => rejected("lost"),
            Metric::SensorTimeouts => self.controller["sensor_timeouts"].as_f64().unwrap_or(nan),
            Metric::ControllerLatencyP99Us => {
                self.controller["latency_p99_s"].as_f64().unwrap_or(nan) * 1e6
            }
            Metric::ControllerLatencyMaxUs => {
                self.controller["latency_max_s"].as_f64().unwrap_or(nan) * 1e6
            }
            Metric::ControllerCyclesOverPeriod => self.controller["latency_over_period"]
                .as_f64()
                .unwrap_or(nan),
        }
    }
}

impl RunData<'_> {
    /// LagUs, LagDeg, OvershootPct, WindowErrorRmsUm, WindowErrorMaxUm, OutsideErrorRmsUm (see [`Metric`]).
    fn tracking(&self, metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let plant = self.tables.get(TelPlant::NAME);
        let rows = |t: &Table| rows_in(t, from, to);
        let geom = self.sc.trajectory.geometry;
        let Some(p) = plant else { return nan };
        let (t, y, ty, phi, w) = (
            &p.t,
            p.col(TelPlant::TRUE_Y.name).unwrap_or(&[]),
            p.col(TelPlant::TOOL_Y.name).unwrap_or(&[]),
            p.col(TelPlant::SPIN_ANGLE.name).unwrap_or(&[]),
            p.col(TelPlant::SPIN_SPEED.name).unwrap_or(&[]),
        );
        let r = rows(p);
        if r.is_empty() {
            return nan;
        }
        let ideal: Vec<f64> = r.clone().map(|k| ideal_y(self.sc, phi[k])).collect();
        let tt = &t[r.clone()];
        let yy = &y[r.clone()];
        let omega = w[r.clone()].iter().sum::<f64>() / r.len() as f64;
        let osc = geom.n() * omega;
        match metric {
            Metric::LagUs => metrics::lag(tt, &ideal, yy, osc) * 1e6,
            Metric::LagDeg => (metrics::lag(tt, &ideal, yy, osc) * omega).to_degrees(),
            Metric::OvershootPct => metrics::overshoot(&ideal, yy, geom.amplitude()),
            _ => {
                let want_in = metric != Metric::OutsideErrorRmsUm;
                let e: Vec<f64> = r
                    .clone()
                    .zip(&ideal)
                    .filter(|(k, _)| {
                        metrics::in_window(
                            phi[*k],
                            self.sc.trajectory.angle_offset,
                            geom.phi_l,
                            geom.edges,
                        ) == want_in
                    })
                    .map(|(k, id)| ty[k] - id)
                    .collect();
                1e6 * if metric == Metric::WindowErrorMaxUm {
                    metrics::max_abs(&e)
                } else {
                    metrics::rms(&e)
                }
            }
        }
    }

    /// HoverErrorRmsUm, PeakDisplacementUm (see [`Metric`]).
    fn hover(&self, metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let plant = self.tables.get(TelPlant::NAME);
        let rows = |t: &Table| rows_in(t, from, to);
        let Some(p) = plant else { return nan };
        let (y, z) = (
            p.col(TelPlant::TRUE_Y.name).unwrap_or(&[]),
            p.col(TelPlant::TRUE_Z.name).unwrap_or(&[]),
        );
        let r: Vec<f64> = rows(p)
            .map(|k| (y[k] * y[k] + z[k] * z[k]).sqrt())
            .collect();
        1e6 * if metric == Metric::PeakDisplacementUm {
            rows(p)
                .map(|k| y[k].abs().max(z[k].abs()))
                .fold(nan, |m, v| if m.is_nan() { v } else { m.max(v) })
        } else {
            metrics::rms(&r)
        }
    }

    /// SurfacePvUm, SurfaceWavelengthMm (see [`Metric`]).
    fn surface(&self, metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let Some((u, h)) = self.surface else {
            return nan;
        };
        let Some((u0, u1)) = finished_region(self.sc, self.spindle, from, to) else {
            return nan;
        };
        let sel: Vec<usize> = (0..h.len()).filter(|&k| u[k] >= u0 && u[k] <= u1).collect();
        let uu: Vec<f64> = sel.iter().map(|&k| u[k]).collect();
        let hh: Vec<f64> = sel.iter().map(|&k| h[k]).collect();
        let (pv, wl) = metrics::surface_waviness(&uu, &hh);
        if metric == Metric::SurfacePvUm {
            pv * 1e6
        } else {
            wl * 1e3
        }
    }

    /// BearingForceAcRmsN (see [`Metric`]).
    fn bearing_force_ac(&self, _metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let plant = self.tables.get(TelPlant::NAME);
        let rows = |t: &Table| rows_in(t, from, to);
        let Some(p) = plant else { return nan };
        let r = rows(p);
        let cols: Vec<&[f64]> = [
            TelPlant::BEARING_FORCE_YF.name,
            TelPlant::BEARING_FORCE_ZF.name,
            TelPlant::BEARING_FORCE_YR.name,
            TelPlant::BEARING_FORCE_ZR.name,
        ]
        .iter()
        .map(|n| p.col(n).map_or(&[][..], |c| &c[r.clone()]))
        .collect();
        metrics::ac_rms(&cols)
    }

    /// DutyPeakPct, DutySaturatedPct (see [`Metric`]).
    fn duty(&self, metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let window = |(t, v): (&[f64], &'_ [f64])| {
            v[t.partition_point(|&x| x < from)..t.partition_point(|&x| x <= to)].to_vec()
        };
        let duties: Vec<f64> = (1..=8)
            .flat_map(|j| {
                signal(self.tables, &DUTY_MSGS, &format!("Duty{j}"))
                    .map(window)
                    .unwrap_or_default()
            })
            .collect();
        if duties.is_empty() {
            return nan;
        }
        if metric == Metric::DutyPeakPct {
            100.0 * metrics::max_abs(&duties)
        } else {
            100.0 * duties.iter().filter(|d| d.abs() >= 0.999).count() as f64 / duties.len() as f64
        }
    }

    /// CoilCurrentAcRmsA, CopperLossW, CurrentPeakA (see [`Metric`]).
    fn coil_current(&self, metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let currents: Vec<&[f64]> = (1..=8)
            .map(|j| {
                signal(self.tables, &SENSOR_CURRENT_MSGS, &format!("CoilCur{j}"))
                    .map_or(&[][..], |(t, v)| {
                        &v[t.partition_point(|&x| x < from)..t.partition_point(|&x| x <= to)]
                    })
            })
            .collect();
        if metric == Metric::CoilCurrentAcRmsA {
            return metrics::ac_rms(&currents[..6]);
        }
        if metric == Metric::CurrentPeakA {
            return currents
                .iter()
                .map(|i| metrics::max_abs(i))
                .fold(nan, |m, v| if m.is_nan() { v } else { m.max(v) });
        }
        currents
            .iter()
            .enumerate()
            .map(|(j, i)| {
                let r = if j < 6 {
                    self.spindle.radial.resistance
                } else {
                    self.spindle.axial.resistance
                };
                r * metrics::rms(i).powi(2)
            })
            .sum()
    }

    /// RunoutIdErrorPct (see [`Metric`]).
    fn runout_id(&self, _metric: Metric, _probe: Option<usize>, _from: f64, _to: f64) -> f64 {
        let nan = f64::NAN;
        let Some(terms) = self.controller["runout"].as_array() else {
            return nan;
        };
        let probe = |name: &str| spindle::file::PROBE_NAMES.iter().position(|p| *p == name);
        let identified: Vec<(usize, u32, f64, f64)> = terms
            .iter()
            .filter_map(|t| {
                Some((
                    probe(t["probe"].as_str()?)?,
                    t["harmonic"].as_u64()? as u32,
                    t["amplitude_um"].as_f64()? * 1e-6,
                    t["phase_deg"].as_f64()?.to_radians(),
                ))
            })
            .collect();
        if identified.is_empty() {
            return nan;
        }
        let truth: Vec<(usize, u32, f64, f64)> = self
            .spindle
            .sensors
            .runout
            .iter()
            .filter(|r| r.probe < 4)
            .map(|r| (r.probe, r.harmonic, r.amplitude, r.phase))
            .collect();
        metrics::harmonic_set_error(&truth, &identified)
    }

    /// SensitivityPeak, SensitivityPeakDb, SensitivityZone (see [`Metric`]).
    fn sensitivity(&self, metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let peak = self
            .sensitivity
            .iter()
            .filter(|p| p.at_s >= from && p.at_s <= to)
            .map(|p| p.magnitude)
            .fold(nan, |m, v| if m.is_nan() { v } else { m.max(v) });
        match metric {
            Metric::SensitivityPeak => peak,
            Metric::SensitivityPeakDb => 20.0 * peak.log10(),
            _ => metrics::iso14839_zone(peak),
        }
    }

    /// Touchdowns (see [`Metric`]).
    fn touchdown_count(&self, _metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let plant = self.tables.get(TelPlant::NAME);
        let Some(p) = plant else { return nan };
        let a = if from <= 0.0 {
            0.0
        } else {
            p.at(TelPlant::TOUCHDOWNS.name, from).unwrap_or(0.0)
        };
        p.at(TelPlant::TOUCHDOWNS.name, to).unwrap_or(nan) - a
    }

    /// BusLoadPct, BusLoadModelErrorPct (see [`Metric`]).
    fn bus_load(&self, metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let (n, wire) = self
            .control_frames
            .iter()
            .filter(|(t, _)| *t >= from && *t <= to)
            .fold((0usize, 0.0), |(n, w), (_, d)| (n + 1, w + d));
        if n == 0 {
            return nan;
        }
        let measured = wire / (to - from);
        if metric == Metric::BusLoadPct {
            return measured * 100.0;
        }
        let Ok(codec) = ProfileCodec::new(Catalog::amb(), self.sc.profile) else {
            return nan;
        };
        let model = codec
            .control_load(&SensorSet::hovering(), &DutySet::default())
            .unwrap_or(nan);
        (measured - model) / model * 100.0
    }

    /// DetectTimeMs (see [`Metric`]).
    fn detect_time(&self, _metric: Metric, _probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let Some(h) = self.tables.get(HbCtl::NAME) else {
            return nan;
        };
        let st = h.col(HbCtl::STATE.name).unwrap_or(&[]);
        // The state just before the window. The recorder stamps a frame with the
        // last plant time it saw, and a reaction in the fault's own period can reach
        // it before that period's telemetry: allow one millisecond of skew.
        let skew = 1e-3;
        let before = h.at(HbCtl::STATE.name, from - skew);
        let first = h.t.partition_point(|&x| x < from - skew);
        let last = h.t.partition_point(|&x| x <= to);
        for (t, s) in h.t[first..last].iter().zip(&st[first..last]) {
            if Some(*s) != before {
                return ((t - from) * 1e3).max(0.0);
            }
        }
        nan
    }

    /// NetBearingForce1xN (see [`Metric`]).
    fn net_bearing_force1x_n(
        &self,
        _metric: Metric,
        _probe: Option<usize>,
        from: f64,
        to: f64,
    ) -> f64 {
        let nan = f64::NAN;
        let plant = self.tables.get(TelPlant::NAME);
        let rows = |t: &Table| rows_in(t, from, to);
        let Some(p) = plant else { return nan };
        let r = rows(p);
        let (Some(w), false) = (p.col(TelPlant::SPIN_SPEED.name), r.is_empty()) else {
            return nan;
        };
        let omega = w[r.clone()].iter().sum::<f64>() / r.len() as f64;
        let amplitude = |a: &str, b: &str| match (p.col(a), p.col(b)) {
            (Some(a), Some(b)) => {
                let sum: Vec<f64> = r.clone().map(|k| a[k] + b[k]).collect();
                metrics::fundamental(&p.t[r.clone()], &sum, omega).0
            }
            _ => nan,
        };
        0.5 * (amplitude(
            TelPlant::BEARING_FORCE_YF.name,
            TelPlant::BEARING_FORCE_YR.name,
        ) + amplitude(
            TelPlant::BEARING_FORCE_ZF.name,
            TelPlant::BEARING_FORCE_ZR.name,
        ))
    }

    /// ProbeErrorMeanUm, ProbeErrorRmsUm, ProbeReadingPeakUm, ProbeTrueMeanUm, ProbeTruePeakUm (see [`Metric`]).
    fn probe_error(&self, metric: Metric, probe: Option<usize>, from: f64, to: f64) -> f64 {
        let nan = f64::NAN;
        let Some(k) = probe else { return nan };
        let Some(pairs) = self.probe_pairs(k, from, to) else {
            return nan;
        };
        let (reading, truth): (Vec<f64>, Vec<f64>) = pairs.into_iter().unzip();
        let error: Vec<f64> = reading.iter().zip(&truth).map(|(r, t)| r - t).collect();
        let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
        1e6 * match metric {
            Metric::ProbeErrorMeanUm => mean(&error),
            Metric::ProbeErrorRmsUm => metrics::ac_rms(&[&error]),
            Metric::ProbeReadingPeakUm => metrics::max_abs(&reading),
            Metric::ProbeTrueMeanUm => mean(&truth),
            _ => metrics::max_abs(&truth),
        }
    }
}

/// The rows of a table whose time lies in [from, to].
fn rows_in(t: &Table, from: f64, to: f64) -> std::ops::Range<usize> {
    t.t.partition_point(|&x| x < from)..t.t.partition_point(|&x| x <= to)
}

/// A value against a check's bounds (a non-finite value fails).
fn evaluate(c: &Check, value: f64) -> CheckResult {
    let mut pass = value.is_finite();
    let mut bound = Vec::new();
    if let Some(m) = c.min {
        pass &= value >= m;
        bound.push(format!("≥ {m}"));
    }
    if let Some(m) = c.max {
        pass &= value <= m;
        bound.push(format!("≤ {m}"));
    }
    if let Some(e) = c.equals {
        pass &= (value - e).abs() < 1e-9;
        bound.push(format!("= {e}"));
    }
    CheckResult {
        metric: c.metric,
        probe: c.probe.map(|k| spindle::file::PROBE_NAMES[k]),
        reference: None,
        report_only: c.report_only.clone(),
        not_applicable: None,
        from_s: c.from,
        to_s: c.to,
        value,
        bound: bound.join(", "),
        pass,
    }
}

mod result;
pub use result::{label, verdict, CheckResult};

#[cfg(test)]
mod tests;
