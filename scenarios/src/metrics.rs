//! The metrics of docs/architecture.md §7, each defined once, as plain functions of samples.

use std::f64::consts::{PI, TAU};

/// Declares [`Metric`]: one variant per metric, with its name in scenario files and its
/// meaning (units in the name) — the one place both are written.
macro_rules! metrics {
    ($($variant:ident = $name:literal: $meaning:literal,)*) => {
        /// Every metric a check can name.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub enum Metric {
            $(#[doc = $meaning] $variant,)*
        }

        impl Metric {
            /// All metrics, in the order of the reports.
            pub const ALL: &'static [Metric] = &[$(Metric::$variant),*];

            /// The name scenario files and reports use (`lag_us`, …).
            pub fn name(self) -> &'static str {
                match self {
                    $(Metric::$variant => $name,)*
                }
            }

            /// What it measures, with its unit.
            pub fn meaning(self) -> &'static str {
                match self {
                    $(Metric::$variant => $meaning,)*
                }
            }
        }
    };
}

metrics! {
    LagUs = "lag_us": "delay of the true rotor y behind the ideal trajectory: phase of the oscillation's fundamental, µs",
    LagDeg = "lag_deg": "the same delay as an angle of rotation, degrees",
    OvershootPct = "overshoot_pct": "peak of the true y beyond the ideal trajectory's peak, % of Δ",
    WindowErrorRmsUm = "window_error_rms_um": "true tool-centre y minus the ideal trajectory inside the cutting windows, rms, µm",
    WindowErrorMaxUm = "window_error_max_um": "the same, largest magnitude, µm",
    OutsideErrorRmsUm = "outside_error_rms_um": "the same outside the cutting windows, rms, µm",
    HoverErrorRmsUm = "hover_error_rms_um": "true rotor y and z about the centre, rms, µm",
    PeakDisplacementUm = "peak_displacement_um": "largest |true y| or |true z| in the window, µm",
    SurfacePvUm = "surface_pv_um": "peak-to-valley waviness of the generated surface, µm",
    SurfaceWavelengthMm = "surface_wavelength_mm": "dominant wavelength of the generated surface, mm",
    BearingForceAcRmsN = "bearing_force_ac_rms_n": "the four radial bearing forces about their window means, rms, in quadrature, N",
    CoilCurrentAcRmsA = "coil_current_ac_rms_a": "measured radial coil currents (coils 1–6) about their window means, rms, in quadrature, A",
    CopperLossW = "copper_loss_w": "mean copper loss Σ R i² of the eight coils (measured currents), W",
    DutyPeakPct = "duty_peak_pct": "largest |duty| of the eight bridges as the plant received it, % of full voltage",
    DutySaturatedPct = "duty_saturated_pct": "duty samples at the bridge's full voltage (|duty| ≥ 99.9 %), % of all",
    CurrentPeakA = "current_peak_a": "largest measured coil current, A (the drive limits it at current_limit_a)",
    RunoutIdErrorPct = "runout_id_error_pct": "identified probe-target runout (controller) against the plant's true runout, orders identified: |R̂ − R| / |R| over all probes and orders, %",
    LearnedRevolutions = "learned_revolutions": "revolutions the learning compensation learned in its last tracking phase",
    SensitivityPeak = "sensitivity_peak": "ISO 14839-3: largest sensitivity |G_s| = |(sensor + excitation) / excitation| over the swept probes and frequencies",
    SensitivityPeakDb = "sensitivity_peak_db": "the same in dB (20 log10)",
    SensitivityZone = "sensitivity_zone": "ISO 14839-3 zone of the peak: 1 A (< 3), 2 B (< 4), 3 C (< 5), 4 D",
    Touchdowns = "touchdowns": "touchdowns on the backup bearings during the window",
    WatchdogTrips = "watchdog_trips": "drive watchdog trips during the run",
    MissedFrames = "missed_frames": "frames the recorder missed (a record with holes fails completeness)",
    BusLoadPct = "bus_load_pct": "measured load of the control frames (exact wire bits of every recorded frame), %",
    BusLoadModelErrorPct = "bus_load_model_error_pct": "measured control-frame load minus the wire model's prediction, % of the prediction",
    LatencyMeanUs = "latency_mean_us": "modeled loop latency sensor frame → duty applied (plant), mean, µs",
    DetectTimeMs = "detect_time_ms": "from the window start (the fault) to the controller's first state change, ms",
    FinalState = "final_state": "controller state at the window end (1 Idle, 3 Hover, 4 Tracking, 5 Landing, 6 Fault)",
    MissedCommands = "missed_commands": "plant periods without a valid duty set while the controller was expected",
    DutySets = "duty_sets": "duty sets the plant applied",
    SpinSpeedRpm = "spin_speed_rpm": "true spin speed, mean over the window, rpm",
    NetBearingForce1xN = "net_bearing_force_1x_n": "amplitude of the net bearing force (front plus rear) at the spin frequency, mean of y and z, N: a force F rotating with the rotor gives F",
    CutForcePeakN = "cut_force_peak_n": "largest magnitude of the force on the tool in the plant telemetry (the cutting force plus a knot or load fault), N",
    ProbeErrorMeanUm = "probe_error_mean_um": "the probe's reading as the controller receives it minus the true rotor displacement at the probe's plane (plant telemetry), mean, µm (needs `probe`)",
    ProbeErrorRmsUm = "probe_error_rms_um": "the same difference about its window mean, rms, µm (needs `probe`)",
    ProbeReadingPeakUm = "probe_reading_peak_um": "largest |reading| of the probe as the controller receives it, µm (needs `probe`)",
    ProbeTrueMeanUm = "probe_true_mean_um": "true rotor displacement at the probe's plane (plant telemetry), mean, µm (needs `probe`)",
    ProbeTruePeakUm = "probe_true_peak_um": "largest |true rotor displacement| at the probe's plane, µm (needs `probe`)",
    FramesCorrupted = "frames_corrupted": "frames the plant's fault layer corrupted during the run (both directions)",
    FramesDropped = "frames_dropped": "frames the plant's fault layer dropped during the run (both directions)",
    FramesDuplicated = "frames_duplicated": "frames the plant's fault layer sent twice during the run (both directions)",
    SetsStale = "sets_stale": "sensor sets or duty frames the plant's fault layer replaced by the previous one during the run",
    DutySetsDelayed = "duty_sets_delayed": "duty sets the plant's fault layer delayed during the run",
    AddedLatencyMeanUs = "added_latency_mean_us": "extra latency the plant's fault layer added to the delayed duty sets, mean, µs",
    EncoderCountsMissed = "encoder_counts_missed": "encoder counts the plant's fault layer dropped during the run",
    RejectedBadCrc = "rejected_bad_crc": "frames both receivers (controller and plant) rejected for a bad E2E CRC during the run",
    RejectedRepeated = "rejected_repeated": "frames both receivers rejected for a repeated E2E counter during the run",
    FramesLost = "frames_lost": "frames both receivers counted as lost (E2E counter gaps) during the run",
    SensorTimeouts = "sensor_timeouts": "expiries of the controller's sensor watchdog during the run (wall clock: in lockstep the count follows the machine's load)",
    ControllerLatencyP99Us = "controller_latency_p99_us": "the controller's latency from a sensor set's last frame in (its bus stamp) to the duty set out, p99 over the run, µs (wall clock: a real-time figure)",
    ControllerLatencyMaxUs = "controller_latency_max_us": "the same, largest, µs",
    ControllerCyclesOverPeriod = "controller_cycles_over_period": "cycles whose sensor-in to duty-out latency exceeded one control period",
    LockstepTimeouts = "lockstep_timeouts": "lockstep periods whose duty set did not come within the plant's wait (a controller that skipped or stalled)",
    LockstepGaveUpS = "lockstep_gave_up_s": "simulated time at which the plant stopped waiting for a foreign controller that spent its lockstep budget, s (NaN: it never did)",
    RejectedWrongEcho = "rejected_wrong_echo": "duty frames the plant rejected because their E2E counter echoes none of its latest 16 sensor sets",
}

impl Metric {
    /// Whether the metric is a wall-clock figure by definition (the processes' real-time
    /// latencies): it differs between two runs of the same lockstep scenario, and a
    /// comparison of runs leaves it out.
    pub fn wall_clock(self) -> bool {
        matches!(
            self,
            Metric::ControllerLatencyP99Us
                | Metric::ControllerLatencyMaxUs
                | Metric::ControllerCyclesOverPeriod
        )
    }

    /// The keys of the controller's own report (`controller.json`) the metric is computed
    /// from: a controller that writes no such report cannot be checked on it (docs/dut.md).
    /// Every other metric comes from the bus record, the plant's report and the surface.
    pub fn controller_report_keys(self) -> &'static [&'static str] {
        match self {
            Metric::RunoutIdErrorPct => &["runout"],
            Metric::LearnedRevolutions => &["learned_revolutions"],
            Metric::RejectedBadCrc => &["bad_crc"],
            Metric::RejectedRepeated => &["repeated"],
            Metric::FramesLost => &["lost"],
            Metric::SensorTimeouts => &["sensor_timeouts"],
            Metric::ControllerLatencyP99Us => &["latency_p99_s"],
            Metric::ControllerLatencyMaxUs => &["latency_max_s"],
            Metric::ControllerCyclesOverPeriod => &["latency_over_period"],
            _ => &[],
        }
    }

    /// Whether the metric is about one probe (a check must then name it: `probe = "front_y"`).
    pub fn needs_probe(self) -> bool {
        matches!(
            self,
            Metric::ProbeErrorMeanUm
                | Metric::ProbeErrorRmsUm
                | Metric::ProbeReadingPeakUm
                | Metric::ProbeTrueMeanUm
                | Metric::ProbeTruePeakUm
        )
    }
}

impl std::fmt::Display for Metric {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Metric {
    type Err = can_protocol::error::UnknownName;
    fn from_str(s: &str) -> Result<Metric, Self::Err> {
        Metric::ALL
            .iter()
            .copied()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                can_protocol::error::UnknownName::new(
                    "metric",
                    s,
                    Metric::ALL.iter().map(|m| m.name()),
                )
            })
    }
}

impl serde::Serialize for Metric {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

/// Least-squares fit x ≈ c + a cos(ωt) + b sin(ωt): returns (amplitude, phase) with
/// x ≈ c + A cos(ωt − φ).
pub fn fundamental(t: &[f64], x: &[f64], omega: f64) -> (f64, f64) {
    // Normal equations of the 3-parameter fit.
    let mut m = [[0.0; 3]; 3];
    let mut r = [0.0; 3];
    for (&tk, &xk) in t.iter().zip(x) {
        let v = [1.0, (omega * tk).cos(), (omega * tk).sin()];
        for (i, row) in m.iter_mut().enumerate() {
            r[i] += v[i] * xk;
            for (mij, vj) in row.iter_mut().zip(&v) {
                *mij += v[i] * vj;
            }
        }
    }
    let s = solve3(m, r).unwrap_or([0.0; 3]);
    let (a, b) = (s[1], s[2]);
    ((a * a + b * b).sqrt(), b.atan2(a))
}

// Gauss–Jordan with partial pivoting reads clearest with indices.
#[allow(clippy::needless_range_loop)]
fn solve3(mut m: [[f64; 3]; 3], mut r: [f64; 3]) -> Option<[f64; 3]> {
    for c in 0..3 {
        let p = (c..3).max_by(|&i, &j| m[i][c].abs().total_cmp(&m[j][c].abs()))?;
        if m[p][c].abs() < 1e-300 {
            return None;
        }
        m.swap(c, p);
        r.swap(c, p);
        for i in 0..3 {
            if i != c {
                let f = m[i][c] / m[c][c];
                for j in 0..3 {
                    m[i][j] -= f * m[c][j];
                }
                r[i] -= f * r[c];
            }
        }
    }
    Some([r[0] / m[0][0], r[1] / m[1][1], r[2] / m[2][2]])
}

/// Delay of `actual` behind `reference` at angular frequency ω (phase of the fundamental),
/// s, in (−T/2, T/2].
pub fn lag(t: &[f64], reference: &[f64], actual: &[f64], omega: f64) -> f64 {
    let (_, pr) = fundamental(t, reference, omega);
    let (_, pa) = fundamental(t, actual, omega);
    let mut d = pa - pr;
    while d > PI {
        d -= TAU;
    }
    while d <= -PI {
        d += TAU;
    }
    d / omega
}

/// Overshoot of `actual` beyond `reference` at both extremes, % of `amplitude`.
pub fn overshoot(reference: &[f64], actual: &[f64], amplitude: f64) -> f64 {
    let max = |v: &[f64]| v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let min = |v: &[f64]| v.iter().cloned().fold(f64::INFINITY, f64::min);
    let up = max(actual) - max(reference);
    let down = min(reference) - min(actual);
    100.0 * up.max(down) / amplitude
}

/// Root mean square.
pub fn rms(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
}

/// Fluctuation of several signals: the rms of each about its own mean, in quadrature
/// (√Σ var); NaN when a signal is empty.
pub fn ac_rms(signals: &[&[f64]]) -> f64 {
    let mut sum = 0.0;
    for x in signals {
        if x.is_empty() {
            return f64::NAN;
        }
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        sum += x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    }
    sum.sqrt()
}

/// Relative error of an identified set of harmonics against the true one, %: both given as
/// (probe, order, amplitude, phase rad) of A cos(kφ + phase); compared as complex
/// amplitudes A e^{i phase} over every probe and the orders 1..=max(identified order).
pub fn harmonic_set_error(
    truth: &[(usize, u32, f64, f64)],
    identified: &[(usize, u32, f64, f64)],
) -> f64 {
    let orders = identified.iter().map(|t| t.1).max().unwrap_or(0);
    let probes = truth
        .iter()
        .chain(identified)
        .map(|t| t.0 + 1)
        .max()
        .unwrap_or(0);
    let sum = |set: &[(usize, u32, f64, f64)], p: usize, k: u32| {
        set.iter()
            .filter(|t| t.0 == p && t.1 == k)
            .fold((0.0, 0.0), |(re, im), t| {
                (re + t.2 * t.3.cos(), im + t.2 * t.3.sin())
            })
    };
    let (mut err, mut norm) = (0.0, 0.0);
    for p in 0..probes {
        for k in 1..=orders {
            let (tr, ti) = sum(truth, p, k);
            let (ir, ii) = sum(identified, p, k);
            err += (ir - tr).powi(2) + (ii - ti).powi(2);
            norm += tr * tr + ti * ti;
        }
    }
    if norm == 0.0 {
        return f64::NAN;
    }
    100.0 * (err / norm).sqrt()
}

/// Magnitude of the sensitivity at one stepped-sine frequency: the fundamental of the
/// controller's input v(t) (sensor + excitation) over the measuring part, divided by the
/// excitation amplitude. `t` in seconds since the step started.
pub fn sensitivity_magnitude(t: &[f64], v: &[f64], freq: f64, amplitude: f64) -> f64 {
    if t.len() < 4 || amplitude <= 0.0 {
        return f64::NAN;
    }
    fundamental(t, v, TAU * freq).0 / amplitude
}

/// ISO 14839-3 zone of a peak sensitivity (as commonly cited from the standard: A below 3
/// (9.5 dB), B below 4 (12 dB), C below 5 (14 dB), D above): 1 to 4.
pub fn iso14839_zone(peak: f64) -> f64 {
    if !peak.is_finite() {
        f64::NAN
    } else if peak < 3.0 {
        1.0
    } else if peak < 4.0 {
        2.0
    } else if peak < 5.0 {
        3.0
    } else {
        4.0
    }
}

/// Largest magnitude.
pub fn max_abs(x: &[f64]) -> f64 {
    x.iter().fold(
        f64::NAN,
        |m, v| if m.is_nan() { v.abs() } else { m.max(v.abs()) },
    )
}

/// True when spin angle φ lies in a cutting window: [offset + k·2π/edges,
/// offset + k·2π/edges + φ_l).
pub fn in_window(phi: f64, offset: f64, phi_l: f64, edges: u32) -> bool {
    let pitch = TAU / f64::from(edges);
    (phi - offset).rem_euclid(pitch) < phi_l
}

/// Peak-to-valley waviness and dominant wavelength (from the mean crossings) of a surface
/// profile h(u); (NaN, NaN) for fewer than two points.
pub fn surface_waviness(u: &[f64], h: &[f64]) -> (f64, f64) {
    if h.len() < 2 {
        return (f64::NAN, f64::NAN);
    }
    let hi = h.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let lo = h.iter().cloned().fold(f64::INFINITY, f64::min);
    let mean = h.iter().sum::<f64>() / h.len() as f64;
    let mut crossings = Vec::new();
    for k in 1..h.len() {
        let (a, b) = (h[k - 1] - mean, h[k] - mean);
        if a < 0.0 && b >= 0.0 {
            // Upward crossing, interpolated.
            crossings.push(u[k - 1] + (u[k] - u[k - 1]) * (-a) / (b - a));
        }
    }
    let wavelength = if crossings.len() >= 2 {
        (crossings[crossings.len() - 1] - crossings[0]) / (crossings.len() - 1) as f64
    } else {
        f64::NAN
    };
    (hi - lo, wavelength)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn harmonic_set_error_compares_complex_amplitudes() {
        let truth = [(0, 1, 2.0, 0.5), (2, 3, 0.5, 0.1), (1, 7, 9.0, 0.0)];
        // Exact (an order above the identified ones is not compared).
        let same = [(0, 1, 2.0, 0.5 + TAU), (2, 3, 0.5, 0.1)];
        assert!(harmonic_set_error(&truth, &same) < 1e-12);
        // 10 % amplitude error on the first term only: |0.2| / √(4 + 0.25).
        let off = [(0, 1, 2.2, 0.5), (2, 3, 0.5, 0.1)];
        let want = 100.0 * 0.2 / (4.25f64).sqrt();
        assert!((harmonic_set_error(&truth, &off) - want).abs() < 1e-9);
        // Nothing identified against a true term: 100 %.
        let none = [(0, 1, 0.0, 0.0), (2, 3, 0.0, 0.0)];
        assert!((harmonic_set_error(&truth, &none) - 100.0).abs() < 1e-9);
    }

    #[test]
    fn stepped_sine_recovers_the_sensitivity_of_a_known_loop() {
        // Discrete loop: plant x_{k+1} = a x_k + b u_k, controller u_k = −c (x_k + e_k)
        // acting on the excited measurement v = x + e. Then v = S e with
        // S(z) = (z − a) / (z − a + b c), evaluated at z = e^{jωT}.
        let (a, b, c, dt) = (1.02, 0.5, 1.6, 1e-3);
        for f in [5.0f64, 40.0, 120.0, 300.0] {
            let amp = 1e-6;
            let (mut x, mut ts, mut vs) = (0.0, Vec::new(), Vec::new());
            let n_settle = (0.3 / dt) as usize;
            let n = n_settle + (((0.5 * f).ceil() / f) / dt).round() as usize;
            for k in 0..n {
                let t = k as f64 * dt;
                let e = amp * (TAU * f * t).sin();
                let v = x + e;
                if k >= n_settle {
                    ts.push(t);
                    vs.push(v);
                }
                x = a * x + b * (-c * v);
            }
            let got = sensitivity_magnitude(&ts, &vs, f, amp);
            let w = TAU * f * dt;
            let (zr, zi) = (w.cos(), w.sin());
            let num = ((zr - a).powi(2) + zi * zi).sqrt();
            let den = ((zr - a + b * c).powi(2) + zi * zi).sqrt();
            let want = num / den;
            assert!(
                (got - want).abs() < 1e-6 * want.max(1.0),
                "{f} Hz: {got} vs {want}"
            );
        }
        assert_eq!(iso14839_zone(2.9), 1.0);
        assert_eq!(iso14839_zone(3.5), 2.0);
        assert_eq!(iso14839_zone(4.5), 3.0);
        assert_eq!(iso14839_zone(5.5), 4.0);
    }

    #[test]
    fn ac_rms_of_sines_and_offsets() {
        // A sin + offset has rms A/√2 about its mean; two in quadrature: √(A²/2 + B²/2).
        let n = 10000;
        let a: Vec<f64> = (0..n)
            .map(|k| 5.0 + 3.0 * (TAU * k as f64 / 100.0).sin())
            .collect();
        let b: Vec<f64> = (0..n)
            .map(|k| -2.0 + 4.0 * (TAU * k as f64 / 50.0).cos())
            .collect();
        assert!((ac_rms(&[&a]) - 3.0 / 2f64.sqrt()).abs() < 1e-9);
        assert!((ac_rms(&[&a, &b]) - (4.5f64 + 8.0).sqrt()).abs() < 1e-9);
        assert!(ac_rms(&[&a, &[]]).is_nan());
    }

    fn grid(n: usize, dt: f64) -> Vec<f64> {
        (0..n).map(|k| k as f64 * dt).collect()
    }

    #[test]
    fn a_delayed_sine_gives_its_delay() {
        let w = TAU * 83.3;
        let t = grid(8000, 250e-6);
        for delay in [0.0, 120e-6, 400e-6, -300e-6] {
            let r: Vec<f64> = t.iter().map(|&x| 30e-6 * (w * x).sin()).collect();
            let a: Vec<f64> = t
                .iter()
                .map(|&x| 5e-7 + 28e-6 * (w * (x - delay)).sin())
                .collect();
            let d = lag(&t, &r, &a, w);
            assert!((d - delay).abs() < 1e-9, "{delay}: {d}");
        }
        let (amp, _) = fundamental(
            &t,
            &t.iter()
                .map(|&x| 2.0 + 3.0 * (w * x + 0.3).cos())
                .collect::<Vec<_>>(),
            w,
        );
        assert!((amp - 3.0).abs() < 1e-9);
    }

    #[test]
    fn a_known_overshoot() {
        let t = grid(1000, 1e-4);
        let r: Vec<f64> = t.iter().map(|&x| 30e-6 * (100.0 * x).sin()).collect();
        let a: Vec<f64> = r.iter().map(|v| v * 1.2).collect();
        assert!((overshoot(&r, &a, 30e-6) - 20.0).abs() < 0.01);
        assert!((overshoot(&r, &r, 30e-6)).abs() < 1e-9);
    }

    #[test]
    fn a_known_surface() {
        // Scallops of 30.8 µm depth every 3.93 mm: PV and wavelength come back.
        let u = grid(20_000, 1e-6);
        let l = 3.93e-3;
        let h: Vec<f64> = u
            .iter()
            .map(|&x| {
                let p = (x / l).fract() - 0.5;
                30.8e-6 * 4.0 * p * p // parabola between cusps, 0 .. 30.8 µm
            })
            .collect();
        let (pv, wl) = surface_waviness(&u, &h);
        assert!((pv - 30.8e-6).abs() < 0.05e-6, "{pv}");
        assert!((wl - l).abs() < 1e-6, "{wl}");
    }

    #[test]
    fn windows_and_basic_statistics() {
        let phi_l = 3.6f64.to_radians();
        assert!(in_window(0.01, 0.0, phi_l, 2));
        assert!(!in_window(0.07, 0.0, phi_l, 2));
        assert!(in_window(PI + 0.01, 0.0, phi_l, 2));
        assert!((rms(&[3.0, -4.0]) - (12.5f64).sqrt()).abs() < 1e-12);
        assert_eq!(max_abs(&[1.0, -7.0, 3.0]), 7.0);
    }
}
