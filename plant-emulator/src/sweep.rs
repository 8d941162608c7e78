//! A stepped-sine excitation added to probe signals, for measuring the sensitivity function
//! of each loop as ISO 14839-3 prescribes: the excitation enters at the sensor output, the
//! controller sees sensor + excitation, and G_s = (sensor + excitation) / excitation.
//!
//! The schedule is defined once here: the plant adds it, the runner analyses the same
//! steps. For each probe in turn and each frequency (log-spaced), a step holds
//! A sin(2π f (t − start)) for a settling part (≥ 2 cycles, ≥ 20 ms) and a measuring part
//! of whole cycles (≥ 5 cycles, ≥ 50 ms).

use std::f64::consts::TAU;

/// What to sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct SweepSpec {
    /// Probe indices (0 front y, 1 front z, 2 rear y, 3 rear z, 4 axial), one after the other.
    pub probes: Vec<usize>,
    /// Amplitude, m.
    pub amplitude: f64,
    /// Lowest frequency, Hz.
    pub f_min: f64,
    /// Highest frequency, Hz.
    pub f_max: f64,
    /// Frequencies per probe (log-spaced).
    pub points: u32,
    /// Start of the first step, s.
    pub start: f64,
}

/// One step of the schedule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// Probe index.
    pub probe: usize,
    /// Frequency, Hz.
    pub freq: f64,
    /// Excitation on, s.
    pub start: f64,
    /// Settled: the measuring part begins, s.
    pub measure: f64,
    /// Excitation off, s.
    pub end: f64,
}

impl SweepSpec {
    /// Check the ranges against the sampling period (the highest frequency must stay below
    /// the Nyquist frequency).
    pub fn validate(&self, period: f64) -> Result<(), SweepError> {
        if self.probes.is_empty() || self.probes.iter().any(|&p| p > 4) {
            return Err(SweepError::Probes);
        }
        if !(self.amplitude.is_finite() && self.amplitude > 0.0) {
            return Err(SweepError::Amplitude(self.amplitude));
        }
        let nyquist = 0.5 / period;
        if !(self.f_min > 0.0 && self.f_min < self.f_max && self.f_max < nyquist) {
            return Err(SweepError::Frequencies {
                f_min: self.f_min,
                f_max: self.f_max,
                nyquist,
            });
        }
        if self.points < 2 || self.points > 1000 {
            return Err(SweepError::Points(self.points));
        }
        if !(self.start.is_finite() && self.start >= 0.0) {
            return Err(SweepError::Start(self.start));
        }
        Ok(())
    }

    /// The frequencies, Hz (log-spaced, both ends included).
    pub fn frequencies(&self) -> Vec<f64> {
        let n = self.points.max(2);
        let r = (self.f_max / self.f_min).ln();
        (0..n)
            .map(|k| self.f_min * (r * f64::from(k) / f64::from(n - 1)).exp())
            .collect()
    }

    /// The schedule.
    pub fn steps(&self) -> Vec<Step> {
        let mut t = self.start;
        let mut out = Vec::new();
        for &probe in &self.probes {
            for f in self.frequencies() {
                let settle = (2.0 / f).max(0.02);
                let cycles = (5.0f64).max((0.05 * f).ceil());
                let measure = t + settle;
                let end = measure + cycles / f;
                out.push(Step {
                    probe,
                    freq: f,
                    start: t,
                    measure,
                    end,
                });
                t = end;
            }
        }
        out
    }

    /// When the last step ends, s.
    pub fn end(&self) -> f64 {
        self.steps().last().map_or(self.start, |s| s.end)
    }
}

/// The running excitation: the schedule and a cursor.
#[derive(Clone, Debug, PartialEq)]
pub struct Sweep {
    /// Amplitude, m.
    pub amplitude: f64,
    /// Steps.
    pub steps: Vec<Step>,
    next: usize,
}

impl Sweep {
    /// From a spec.
    pub fn new(spec: &SweepSpec) -> Sweep {
        Sweep {
            amplitude: spec.amplitude,
            steps: spec.steps(),
            next: 0,
        }
    }

    /// Excitation of each probe at time t (times non-decreasing), m.
    pub fn values(&mut self, t: f64) -> [f64; 5] {
        let mut v = [0.0; 5];
        while self.next < self.steps.len() && t >= self.steps[self.next].end {
            self.next += 1;
        }
        if let Some(s) = self.steps.get(self.next) {
            if t >= s.start {
                v[s.probe] = excitation(self.amplitude, s, t);
            }
        }
        v
    }
}

/// The excitation of a step at time t: A sin(2π f (t − start)).
#[inline]
pub fn excitation(amplitude: f64, s: &Step, t: f64) -> f64 {
    amplitude * (TAU * s.freq * (t - s.start)).sin()
}

impl std::fmt::Display for SweepSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names: Vec<&str> = self
            .probes
            .iter()
            .map(|&p| spindle::file::PROBE_NAMES[p])
            .collect();
        write!(
            f,
            "{}:{}:{}:{}:{}@{}",
            names.join("+"),
            self.amplitude * 1e6,
            self.f_min,
            self.f_max,
            self.points,
            self.start
        )
    }
}

/// A sweep that does not read or cannot be run (figures in SI units, amplitude in m).
#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum SweepError {
    /// Not `PROBE[+PROBE…]:AMPLITUDE_UM:F_MIN_HZ:F_MAX_HZ:POINTS@START_S`.
    #[error("sweep '{0}': expected PROBE[+PROBE…]:AMPLITUDE_UM:F_MIN_HZ:F_MAX_HZ:POINTS@START_S")]
    Syntax(String),
    /// A probe name that is none of the spindle's probes.
    #[error("sweep '{spec}': unknown probe '{probe}' (one of {})", spindle::file::PROBE_NAMES.join(", "))]
    UnknownProbe {
        /// The sweep as given.
        spec: String,
        /// The name that is no probe.
        probe: String,
    },
    /// A field that is not a number (or, for the points, not a count).
    #[error("sweep '{spec}': '{value}' is not a {what}")]
    NotANumber {
        /// The sweep as given.
        spec: String,
        /// The field as given.
        value: String,
        /// "number" or "count".
        what: &'static str,
    },
    /// No probe, or a probe index beyond the five.
    #[error("sweep: give one or more probes")]
    Probes,
    /// An amplitude that is not above 0, m.
    #[error("sweep: amplitude must be > 0, got {0}")]
    Amplitude(f64),
    /// Frequencies not in 0 < f_min < f_max < Nyquist, Hz.
    #[error("sweep: need 0 < f_min < f_max < {nyquist} Hz (Nyquist), got {f_min} .. {f_max} Hz")]
    Frequencies {
        /// Lowest frequency, Hz.
        f_min: f64,
        /// Highest frequency, Hz.
        f_max: f64,
        /// Half the sampling rate, Hz.
        nyquist: f64,
    },
    /// A number of points outside 2..=1000.
    #[error("sweep: points must be in 2..=1000, got {0}")]
    Points(u32),
    /// A start before 0, s.
    #[error("sweep: start must be ≥ 0, got {0}")]
    Start(f64),
}

impl std::str::FromStr for SweepSpec {
    type Err = SweepError;
    /// `PROBE[+PROBE…]:AMPLITUDE_UM:F_MIN_HZ:F_MAX_HZ:POINTS@START_S`, e.g.
    /// `front_y+rear_y:2:10:1500:24@0.5`.
    fn from_str(s: &str) -> Result<SweepSpec, SweepError> {
        let (body, start) = s
            .split_once('@')
            .ok_or_else(|| SweepError::Syntax(s.into()))?;
        let parts: Vec<&str> = body.split(':').collect();
        if parts.len() != 5 {
            return Err(SweepError::Syntax(s.into()));
        }
        let probes = parts[0]
            .split('+')
            .map(|n| {
                spindle::file::PROBE_NAMES
                    .iter()
                    .position(|p| *p == n.trim())
                    .ok_or_else(|| SweepError::UnknownProbe {
                        spec: s.into(),
                        probe: n.into(),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let not = |v: &str, what| SweepError::NotANumber {
            spec: s.into(),
            value: v.into(),
            what,
        };
        let num = |v: &str| v.trim().parse::<f64>().map_err(|_| not(v, "number"));
        Ok(SweepSpec {
            probes,
            amplitude: num(parts[1])? * 1e-6,
            f_min: num(parts[2])?,
            f_max: num(parts[3])?,
            points: parts[4]
                .trim()
                .parse()
                .map_err(|_| not(parts[4], "count"))?,
            start: num(start)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_round_trips_and_schedules_whole_cycles() {
        let s: SweepSpec = "front_y+rear_z:2:10:1500:5@0.5".parse().unwrap();
        assert_eq!(s.probes, vec![0, 3]);
        assert!((s.amplitude - 2e-6).abs() < 1e-18);
        assert_eq!(s.to_string().parse::<SweepSpec>().unwrap(), s);
        assert!(s.validate(250e-6).is_ok());
        assert!(s
            .validate(1e-3)
            .unwrap_err()
            .to_string()
            .contains("Nyquist"));
        let f = s.frequencies();
        assert!((f[0] - 10.0).abs() < 1e-9 && (f[4] - 1500.0).abs() < 1e-9);
        // Geometric spacing.
        assert!((f[1] / f[0] - f[2] / f[1]).abs() < 1e-9);
        let steps = s.steps();
        assert_eq!(steps.len(), 10);
        for w in steps.windows(2) {
            assert!((w[0].end - w[1].start).abs() < 1e-12);
        }
        for st in &steps {
            let cycles = (st.end - st.measure) * st.freq;
            assert!((cycles - cycles.round()).abs() < 1e-9 && cycles >= 5.0 - 1e-9);
            assert!(st.measure - st.start >= 2.0 / st.freq - 1e-12);
        }
        let mut sw = Sweep::new(&s);
        assert_eq!(sw.values(0.4), [0.0; 5]);
        let st = steps[0];
        let t = st.start + 0.25 / st.freq;
        assert!((sw.values(t)[0] - 2e-6).abs() < 1e-12);
        assert!("front_x:2:10:100:5@0"
            .parse::<SweepSpec>()
            .unwrap_err()
            .to_string()
            .contains("front_x"));
        assert!("front_y:2:10:100@0".parse::<SweepSpec>().is_err());
    }
}
