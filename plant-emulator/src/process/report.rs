//! What a plant run reports (`--report`, the exit line) and the surface it cut.

use crate::faults::FaultCounts;
use crate::plant::Plant;
use anyhow::{bail, Context};
use std::io::Write;
use std::path::Path;

use super::Clock;

/// Frames the plant rejected, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Rejections {
    /// Wrong length or format for a known id.
    pub malformed: u64,
    /// CRC mismatch.
    pub bad_crc: u64,
    /// Repeated E2E counter (stale or duplicated).
    pub repeated: u64,
    /// Duty frames lost in transit (E2E counter gaps).
    pub lost: u64,
    /// Host frames with unusable content (unknown command, bad fault).
    pub bad_command: u64,
    /// Duty frames whose E2E counter echoes none of the recent sensor sets' counters
    /// (the latest 16): not an answer to anything this plant sent.
    pub wrong_echo: u64,
}

/// How many of the latest sensor sets a duty set may answer: its counter must echo one of
/// them (a late answer in real time echoes an earlier set than the latest; a counter
/// outside this window answers nothing the plant sent).
pub const ECHO_WINDOW: u8 = 16;

/// What a run did, for the exit report and `--report`.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RunReport {
    /// Clock.
    pub clock: Option<Clock>,
    /// Profile name.
    pub profile: String,
    /// Periods run.
    pub cycles: u64,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Wall time, s.
    pub wall_time_s: f64,
    /// Simulated over wall time.
    pub real_time_factor: f64,
    /// Periods in which no valid duty set arrived while the controller was expected.
    pub missed_commands: u64,
    /// Duty sets applied.
    pub duty_sets: u64,
    /// Drive watchdog trips.
    pub watchdog_trips: u64,
    /// Rejected frames.
    pub rejected: Rejections,
    /// What the fault layer did.
    pub faults: FaultCounts,
    /// Touchdowns on the backup bearings.
    pub touchdowns: u32,
    /// Largest period-start jitter, s (real time).
    pub jitter_max_s: f64,
    /// 99th percentile of the period-start jitter, s (real time).
    pub jitter_p99_s: f64,
    /// Periods that overran their deadline (real time).
    pub overruns: u64,
    /// Mean modeled command latency (sensor frame start → duty applied), s.
    pub latency_mean_s: f64,
    /// Bus counters.
    pub bus: can_protocol::bus::BusStats,
    /// Lockstep periods integrated up to the earliest arrival of their duty set while the
    /// controller computed it.
    pub integrated_ahead: u64,
    /// Lockstep periods with a reply due whose integration waited for it (the bridges
    /// latched, one more missed set would trip the watchdog, or `--integrate-after-reply`).
    pub integrated_after_reply: u64,
    /// Lockstep periods whose duty set did not come within the lockstep timeout.
    pub lockstep_timeouts: u64,
    /// Simulated time at which the lockstep wait budget ran out and the plant stopped
    /// waiting for the controller's duty sets, s (`--lockstep-budget-ms`).
    pub lockstep_gave_up_s: Option<f64>,
    /// Duty sets whose modelled arrival fell before the part of the period already integrated
    /// (applied there instead; 0 unless the earliest-arrival bound is wrong).
    pub arrivals_before_integrated: u64,
    /// FNV-1a 64 (hex) of the bits of the final state: time, the 20 state variables, the
    /// probe filters and the duties in force. Two runs that simulated the same give the same
    /// digest; one bit of difference anywhere in the trajectory almost always shows in it.
    pub state_digest: String,
    /// Why the run ended.
    pub end: String,
}

/// The digest of a plant's final state ([`RunReport::state_digest`]).
pub fn state_digest(plant: &Plant) -> String {
    let mut bytes = Vec::with_capacity(8 * 34);
    let words = std::iter::once(plant.t)
        .chain(plant.x)
        .chain(plant.filtered_probes())
        .chain(plant.inputs.duty);
    for w in words {
        bytes.extend_from_slice(&w.to_bits().to_le_bytes());
    }
    format!("{:016x}", can_protocol::hash::fnv1a64(&bytes))
}

/// Write the generated surface as CSV (u_m,height_m) over the board.
pub fn write_surface(plant: &Plant, path: &Path) -> anyhow::Result<()> {
    let Some(b) = &plant.board else {
        bail!(
            "no surface to write to {}: the run had no cutting",
            path.display()
        );
    };
    let mut out = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    writeln!(out, "u_m,height_m")?;
    for (u, h) in b.profile(0.0, b.length()) {
        writeln!(out, "{u:.7},{h:.10}")?;
    }
    out.flush()?;
    Ok(())
}
