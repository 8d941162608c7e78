//! `hil doctor`: what this machine can do for the bench — its wake-up latency at each
//! profile's control period (measured as `cyclictest -i` does), whether SocketCAN, SCHED_FIFO
//! and locked memory are there, and which control rates the real-time clock can hold here.

use std::fmt::Write;
use std::time::Duration;

use can_protocol::rt::{self, CannotHold, Latency};
use can_protocol::Profile;
use plant_emulator::process::{Clock, DEFAULT_WATCHDOG_PERIODS};

use crate::scenario::Scenario;

/// The SCHED_FIFO priority `hil doctor` tries (cyclictest's usual `-p 80`).
pub const TRIAL_PRIORITY: i32 = 80;

/// The wake-up latency of one profile's period, under the normal policy and (where permitted)
/// under SCHED_FIFO.
#[derive(Debug)]
pub struct RateCheck {
    /// The profile whose period was measured.
    pub profile: Profile,
    /// Normal (time-sharing) policy.
    pub normal: Latency,
    /// SCHED_FIFO at [`TRIAL_PRIORITY`], or why it could not be taken (`None`: not tried).
    pub fifo: Result<Latency, Option<rt::RtError>>,
}

impl RateCheck {
    /// Whether the real-time clock holds this rate here under the normal policy — what `hil
    /// run --clock realtime` runs its plant and controller with — for a drive watchdog of
    /// `watchdog_periods` (see [`rt::holds`]).
    pub fn verdict(&self, watchdog_periods: u32) -> Result<(), CannotHold> {
        rt::holds(&self.normal, watchdog_periods)
    }

    /// The same under SCHED_FIFO (the processes' `--rt-priority`); `None` when it could not
    /// be measured.
    pub fn fifo_verdict(&self, watchdog_periods: u32) -> Option<Result<(), CannotHold>> {
        self.fifo
            .as_ref()
            .ok()
            .map(|l| rt::holds(l, watchdog_periods))
    }
}

/// Measure one profile's period for `each` under the normal policy only (what a real-time
/// `hil run` uses: the check before such a run).
pub fn check_rate_normal(profile: Profile, each: Duration) -> RateCheck {
    let period = Duration::from_secs_f64(profile.period());
    RateCheck {
        profile,
        normal: std::thread::spawn(move || rt::wakeup_latency(period, each))
            .join()
            .expect("latency thread"),
        fifo: Err(None),
    }
}

/// Measure one profile's period for `each` under both policies. The measurement runs on its
/// own thread, so the caller's policy is never changed.
pub fn check_rate(profile: Profile, each: Duration) -> RateCheck {
    let period = Duration::from_secs_f64(profile.period());
    let normal = std::thread::spawn(move || rt::wakeup_latency(period, each))
        .join()
        .expect("latency thread");
    let fifo = std::thread::spawn(move || {
        rt::fifo(TRIAL_PRIORITY).map_err(Some)?;
        let l = rt::wakeup_latency(period, each);
        rt::normal();
        Ok(l)
    })
    .join()
    .expect("latency thread");
    RateCheck {
        profile,
        normal,
        fifo,
    }
}

/// The CAN network interfaces of this machine (`/sys/class/net/*/type` = 280, ARPHRD_CAN) and
/// whether each is up.
pub fn can_interfaces() -> Vec<(String, bool)> {
    let Ok(rd) = std::fs::read_dir("/sys/class/net") else {
        return Vec::new();
    };
    let mut v: Vec<(String, bool)> = rd
        .filter_map(|e| e.ok())
        .filter(|e| std::fs::read_to_string(e.path().join("type")).is_ok_and(|t| t.trim() == "280"))
        .map(|e| {
            let up = std::fs::read_to_string(e.path().join("flags"))
                .ok()
                .and_then(|f| u32::from_str_radix(f.trim().trim_start_matches("0x"), 16).ok())
                .is_some_and(|f| f & 1 != 0);
            (e.file_name().to_string_lossy().into_owned(), up)
        })
        .collect();
    v.sort();
    v
}

/// Whether this kernel opens raw CAN sockets (the `can` and `can-raw` modules).
pub fn can_sockets() -> std::io::Result<()> {
    // SAFETY: socket(2) with constant arguments; the descriptor is closed at once.
    let fd = unsafe { libc::socket(libc::PF_CAN, libc::SOCK_RAW, libc::CAN_RAW) };
    if fd < 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: closing the descriptor just opened.
    unsafe { libc::close(fd) };
    Ok(())
}

fn us(s: f64) -> String {
    if s >= 1e-3 {
        format!("{:.2} ms", s * 1e3)
    } else {
        format!("{:.0} µs", s * 1e6)
    }
}

fn limit(v: Option<u64>) -> String {
    v.map_or("unlimited".into(), |b| b.to_string())
}

/// The whole check, as text: `each` of measurement per profile and policy.
pub fn report(each: Duration) -> String {
    let mut o = String::new();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    let preempt_rt = std::fs::read_to_string("/sys/kernel/realtime").is_ok_and(|s| s.trim() == "1");
    let _ = writeln!(
        o,
        "machine: {cores} cores, Linux {}{}",
        kernel.trim(),
        if preempt_rt { " (PREEMPT_RT)" } else { "" }
    );
    let _ = writeln!(
        o,
        "\nwake-up latency (clock_nanosleep to each period, {:.1} s per line, as cyclictest -i):",
        each.as_secs_f64()
    );
    let _ = writeln!(
        o,
        "  {:<22} {:<16} {:>8} {:>9} {:>9} {:>9}",
        "rate", "policy", "samples", "p50", "p99", "max"
    );
    let checks: Vec<RateCheck> = [Profile::Fd, Profile::Classic]
        .into_iter()
        .map(|p| check_rate(p, each))
        .collect();
    for c in &checks {
        let rate = format!("{} ({:.0} µs)", c.profile.name(), c.profile.period() * 1e6);
        let line = |o: &mut String, policy: &str, l: &Latency| {
            let _ = writeln!(
                o,
                "  {rate:<22} {policy:<16} {:>8} {:>9} {:>9} {:>9}",
                l.samples,
                us(l.p50),
                us(l.p99),
                us(l.max)
            );
        };
        line(&mut o, "normal", &c.normal);
        match &c.fifo {
            Ok(l) => line(&mut o, &format!("SCHED_FIFO {TRIAL_PRIORITY}"), l),
            Err(e) => {
                let why = e
                    .as_ref()
                    .map_or("not measured".to_string(), |e| e.to_string());
                let _ = writeln!(
                    o,
                    "  {rate:<22} SCHED_FIFO {TRIAL_PRIORITY:<5} not permitted: {why}"
                );
            }
        }
    }
    let _ = writeln!(o, "\npermissions:");
    let _ = writeln!(
        o,
        "  SCHED_FIFO: {} (RLIMIT_RTPRIO {})",
        match &checks[0].fifo {
            Ok(_) => format!("permitted (priority {TRIAL_PRIORITY} taken)"),
            Err(_) => format!(
                "priority {TRIAL_PRIORITY} not permitted (CAP_SYS_NICE, or an RLIMIT_RTPRIO that \
                 high; --rt-priority up to RLIMIT_RTPRIO still works)"
            ),
        },
        limit(rt::rtprio_limit())
    );
    // Tried, not inferred: the limit, the capability and the process's size all decide it.
    let locked = rt::lock_memory();
    rt::unlock_memory();
    let _ = writeln!(
        o,
        "  locked memory: RLIMIT_MEMLOCK {}; mlockall of this process: {}",
        limit(rt::memlock_limit()),
        match locked {
            Ok(()) => "permitted".to_string(),
            Err(e) => format!("refused ({e}): --rt-priority then runs unlocked, with a warning"),
        }
    );
    let ifaces = can_interfaces();
    let _ = writeln!(
        o,
        "  SocketCAN: raw sockets {}; interfaces: {}",
        match can_sockets() {
            Ok(()) => "available".to_string(),
            Err(e) => format!("not available ({e}: modprobe can-raw)"),
        },
        if ifaces.is_empty() {
            "none (modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)".into()
        } else {
            ifaces
                .iter()
                .map(|(n, up)| format!("{n} ({})", if *up { "up" } else { "down" }))
                .collect::<Vec<_>>()
                .join(", ")
        }
    );
    let _ = writeln!(
        o,
        "\nthe real-time clock here (p99 within half a period, max short of the default {DEFAULT_WATCHDOG_PERIODS}-period drive watchdog):"
    );
    let say = |v: Option<Result<(), CannotHold>>| match v {
        Some(Ok(())) => "holds".to_string(),
        Some(Err(why)) => format!("cannot hold: {why}"),
        None => "unknown (not permitted here)".to_string(),
    };
    for c in &checks {
        let _ = writeln!(
            o,
            "  {:<8} {:>5.0} Hz: normal policy (hil run --clock realtime) {}; SCHED_FIFO {TRIAL_PRIORITY} (--rt-priority) {}",
            c.profile.name(),
            c.profile.rate_hz(),
            say(Some(c.verdict(DEFAULT_WATCHDOG_PERIODS))),
            say(c.fifo_verdict(DEFAULT_WATCHDOG_PERIODS))
        );
    }
    o
}

/// `hil doctor --seconds`: long enough for a p99 of a few hundred wake-ups, short enough to
/// be a check (at most 10 min).
pub fn parse_seconds(s: &str) -> Result<f64, can_protocol::error::BadValue> {
    can_protocol::shell::seconds_in(s, 0.05, true, 600.0)
}

/// Before real-time runs: half a second of `hil doctor`'s measurement at each profile's
/// period they use, and a warning for a rate this machine cannot hold (the run still starts:
/// its jitter figures are what the user asked for).
pub fn warn_if_cannot_hold(scenarios: &[Scenario], clock: Option<Clock>) {
    // Each profile with the tightest drive watchdog among its runs.
    let mut need: std::collections::BTreeMap<&str, (can_protocol::Profile, u32)> =
        std::collections::BTreeMap::new();
    for s in scenarios {
        // (a scenario that needs the real-time clock measures the machine itself)
        if clock.unwrap_or(s.clock) == Clock::Realtime && !s.needs_realtime {
            let w = s.watchdog_periods.unwrap_or(DEFAULT_WATCHDOG_PERIODS);
            let e = need.entry(s.profile.name()).or_insert((s.profile, w));
            e.1 = e.1.min(w);
        }
    }
    for (p, watchdog) in need.into_values() {
        let c = check_rate_normal(p, std::time::Duration::from_millis(500));
        if let Err(why) = c.verdict(watchdog) {
            eprintln!(
                "warning: this machine cannot hold the {} profile's {:.0} Hz in real time: {why} \
                 (expect drive watchdog trips; `hil doctor` for the whole check)",
                p.name(),
                p.rate_hz()
            );
        }
    }
}
