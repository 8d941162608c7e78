//! Real-time setup of a process's period thread, shared by the plant, the controller and
//! `hil doctor`: `SCHED_FIFO` (what `cyclictest -p` uses), locked memory, a fixed core; and a
//! cyclictest-style measurement of this machine's wake-up latency at a period.

use std::time::Duration;

use thiserror::Error;

/// Why a real-time setting could not be made.
#[derive(Debug, Error)]
pub enum RtError {
    /// A priority outside 1..=99.
    #[error("real-time priority must be 1..=99, got {0}")]
    Priority(i32),
    /// `sched_setscheduler` refused (no CAP_SYS_NICE, or RLIMIT_RTPRIO below the priority).
    #[error(
        "SCHED_FIFO {prio}: {err} (needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least {prio})"
    )]
    Fifo {
        /// The priority asked for.
        prio: i32,
        /// The system's answer.
        err: std::io::Error,
    },
    /// `sched_setaffinity` refused (a core this process may not use, or none such).
    #[error("--cpu {cpu}: {err} (this process may use cores {})", allowed_cores())]
    Affinity {
        /// The core asked for.
        cpu: usize,
        /// The system's answer.
        err: std::io::Error,
    },
    /// `mlockall` refused (RLIMIT_MEMLOCK too small and no CAP_IPC_LOCK).
    #[error("locking memory: {0} (raise RLIMIT_MEMLOCK, e.g. ulimit -l unlimited)")]
    Memlock(std::io::Error),
}

/// The real-time options of a process's command line (plant, controller), flattened into its
/// `clap` parser; [`RtArgs::apply`] makes them on the period thread.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct RtArgs {
    /// Run the period thread SCHED_FIFO at this priority (1-99) with memory locked (needs
    /// CAP_SYS_NICE or an RLIMIT_RTPRIO that high; what cyclictest -p uses).
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=99))]
    pub rt_priority: Option<i32>,
    /// Run the period thread on this core only (what cyclictest -a uses; isolate it with
    /// isolcpus= for the best figures).
    #[arg(long)]
    pub cpu: Option<usize>,
}

impl RtArgs {
    /// Whether any option is set.
    pub fn any(&self) -> bool {
        self.rt_priority.is_some() || self.cpu.is_some()
    }

    /// Make the settings on the calling thread: the core first, then `SCHED_FIFO`, then
    /// locked memory. A core or priority that cannot be had is an error; memory that cannot
    /// be locked (RLIMIT_MEMLOCK) is a warning, as it always was for the plant: the loop runs,
    /// and may page-fault.
    pub fn apply(&self) -> Result<(), RtError> {
        if let Some(c) = self.cpu {
            pin(c)?;
        }
        if let Some(p) = self.rt_priority {
            fifo(p)?;
            if let Err(e) = lock_memory() {
                tracing::warn!("{e}");
            }
        }
        Ok(())
    }
}

/// Make the calling thread `SCHED_FIFO` at `prio` (1..=99).
pub fn fifo(prio: i32) -> Result<(), RtError> {
    if !(1..=99).contains(&prio) {
        return Err(RtError::Priority(prio));
    }
    let param = libc::sched_param {
        sched_priority: prio,
    };
    // SAFETY: a plain syscall on the calling thread with a valid parameter struct.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(RtError::Fifo {
            prio,
            err: std::io::Error::last_os_error(),
        });
    }
    Ok(())
}

/// Back to the normal time-sharing policy (after a trial of [`fifo`]).
pub fn normal() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: as in `fifo`; SCHED_OTHER with priority 0 is always permitted.
    unsafe {
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
    }
}

/// Lock the process's memory, now and future (no page fault in the period loop).
pub fn lock_memory() -> Result<(), RtError> {
    // SAFETY: a plain syscall with valid flags.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(RtError::Memlock(std::io::Error::last_os_error()));
    }
    Ok(())
}

/// Undo [`lock_memory`].
pub fn unlock_memory() {
    // SAFETY: a plain syscall.
    unsafe {
        libc::munlockall();
    }
}

/// Run the calling thread on core `cpu` only.
pub fn pin(cpu: usize) -> Result<(), RtError> {
    set_affinity(0, &[cpu]).map_err(|err| RtError::Affinity { cpu, err })
}

/// Let thread `tid` (0: the calling thread) run on `cores` only (`sched_setaffinity`).
pub fn set_affinity(tid: libc::pid_t, cores: &[usize]) -> std::io::Result<()> {
    if cores.is_empty() || cores.iter().any(|&c| c >= libc::CPU_SETSIZE as usize) {
        return Err(std::io::Error::from_raw_os_error(libc::EINVAL));
    }
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes inside it (cores checked).
    let ok = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cores {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if ok != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Let every thread of process `pid` run on `cores` only (its threads are listed in
/// `/proc/PID/task`; threads it starts later inherit their starter's cores).
pub fn set_process_affinity(pid: u32, cores: &[usize]) -> std::io::Result<()> {
    for e in std::fs::read_dir(format!("/proc/{pid}/task"))? {
        let tid = e?.file_name().to_str().and_then(|s| s.parse().ok());
        match tid {
            // A thread that ended since the listing is not an error.
            Some(tid) => match set_affinity(tid, cores) {
                Err(e) if e.raw_os_error() == Some(libc::ESRCH) => {}
                r => r?,
            },
            None => return Err(std::io::Error::from(std::io::ErrorKind::InvalidData)),
        }
    }
    Ok(())
}

/// The calling thread's thread id (`gettid`).
pub fn thread_id() -> libc::pid_t {
    // SAFETY: a plain syscall without arguments.
    unsafe { libc::gettid() }
}

/// The cores the calling thread may run on (`sched_getaffinity`), in order; empty when the
/// system does not say.
pub fn allowed_core_list() -> Vec<usize> {
    // SAFETY: a zeroed cpu_set_t filled by sched_getaffinity; CPU_ISSET reads inside it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}

/// The cores the calling thread may run on (`sched_getaffinity`), as `0-1` / `0,2,3`.
pub fn allowed_cores() -> String {
    let cores = allowed_core_list();
    if cores.is_empty() {
        return "unknown".into();
    }
    let contiguous = cores.windows(2).all(|w| w[1] == w[0] + 1);
    match (cores.first(), cores.last()) {
        (Some(a), Some(b)) if contiguous && a != b => format!("{a}-{b}"),
        _ => cores
            .iter()
            .map(|c| c.to_string())
            .collect::<Vec<_>>()
            .join(","),
    }
}

/// The highest `SCHED_FIFO` priority this process may take without privileges
/// (`RLIMIT_RTPRIO`), or `None` when the limit is unlimited.
pub fn rtprio_limit() -> Option<u64> {
    limit(libc::RLIMIT_RTPRIO)
}

/// How many bytes this process may lock (`RLIMIT_MEMLOCK`), or `None` when unlimited.
pub fn memlock_limit() -> Option<u64> {
    limit(libc::RLIMIT_MEMLOCK)
}

fn limit(resource: libc::__rlimit_resource_t) -> Option<u64> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit into a valid struct.
    if unsafe { libc::getrlimit(resource, &mut r) } != 0 || r.rlim_cur == libc::RLIM_INFINITY {
        return None;
    }
    Some(r.rlim_cur)
}

/// Wake-up latencies measured at one period: how late each absolute-time sleep ended.
#[derive(Clone, Debug, PartialEq)]
pub struct Latency {
    /// The period slept to, s.
    pub period: f64,
    /// Wake-ups measured.
    pub samples: usize,
    /// Median lateness, s.
    pub p50: f64,
    /// 99th-percentile lateness, s.
    pub p99: f64,
    /// Largest lateness, s.
    pub max: f64,
    /// Samples later than a whole period.
    pub over_period: u64,
}

/// Measure wake-up latency as `cyclictest -i` does: sleep to `start + k·period` with
/// `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` for `total`, and take how late each
/// wake-up was. The calling thread's policy (set with [`fifo`] or not) is what is measured. A
/// stop request ([`crate::shell::stop_requested`]) ends it early.
pub fn wakeup_latency(period: Duration, total: Duration) -> Latency {
    let n = (total.as_secs_f64() / period.as_secs_f64()).ceil().max(1.0) as usize;
    let now = || {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime into a valid struct.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as i128 * 1_000_000_000 + ts.tv_nsec as i128
    };
    let step = period.as_nanos() as i128;
    let mut next = now() + step;
    let mut late = Vec::with_capacity(n.min(1 << 20));
    for _ in 0..n {
        // A stop (Ctrl-C) ends the measurement with what it has.
        if crate::shell::stop_requested() {
            break;
        }
        let ts = libc::timespec {
            tv_sec: (next / 1_000_000_000) as libc::time_t,
            tv_nsec: (next % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: an absolute sleep on a valid timespec; an interruption only shortens it,
        // and the lateness below is then ≤ 0, taken as 0.
        unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        late.push(((now() - next).max(0)) as f64 * 1e-9);
        next += step;
    }
    summarise(period.as_secs_f64(), late)
}

/// The nearest rank (1-based) of quantile `p` among `n` > 0 sorted values.
fn nearest_rank(p: f64, n: u64) -> u64 {
    ((p * n as f64).ceil() as u64).clamp(1, n)
}

/// The figures of a set of latenesses or durations (nearest-rank quantiles) against `period`.
pub fn summarise(period: f64, mut late: Vec<f64>) -> Latency {
    late.sort_by(f64::total_cmp);
    let q = |p: f64| {
        if late.is_empty() {
            return 0.0;
        }
        late[nearest_rank(p, late.len() as u64) as usize - 1]
    };
    Latency {
        period,
        samples: late.len(),
        p50: q(0.5),
        p99: q(0.99),
        max: late.last().copied().unwrap_or(0.0),
        over_period: late.iter().filter(|&&l| l > period).count() as u64,
    }
}

/// Durations or latenesses counted in logarithmic bins 1 % wide (100 ns to 100 s), for runs of
/// any length in constant memory (a controller at 4 kHz answers 14 million sets an hour): the
/// quantiles are the upper edge of the bin of the nearest-rank sample, so at most 1 % above
/// [`summarise`]'s, and the maximum and the count over the period are exact.
#[derive(Clone, Debug)]
pub struct Histogram {
    period: f64,
    counts: Vec<u64>,
    n: u64,
    max: f64,
    over: u64,
}

const HIST_LO: f64 = 1e-7;
const HIST_RATIO: f64 = 1.01;
/// Bins from 100 ns to 100 s at 1 % (and one below 100 ns).
const HIST_BINS: usize = 2084;

impl Histogram {
    /// Empty, against `period` (for the count over it).
    pub fn new(period: f64) -> Histogram {
        Histogram {
            period,
            counts: vec![0; HIST_BINS],
            n: 0,
            max: 0.0,
            over: 0,
        }
    }

    /// Count one value, s (negative and NaN count as 0).
    pub fn add(&mut self, x: f64) {
        let x = if x > 0.0 { x } else { 0.0 };
        self.n += 1;
        self.max = self.max.max(x);
        self.over += u64::from(x > self.period);
        let b = if x <= HIST_LO {
            0
        } else {
            (((x / HIST_LO).ln() / HIST_RATIO.ln()).floor() as usize).min(HIST_BINS - 2) + 1
        };
        self.counts[b] += 1;
    }

    /// The figures so far.
    pub fn latency(&self) -> Latency {
        let q = |p: f64| {
            if self.n == 0 {
                return 0.0;
            }
            let rank = nearest_rank(p, self.n);
            let mut seen = 0;
            for (b, &c) in self.counts.iter().enumerate() {
                seen += c;
                if seen >= rank {
                    // The bin's upper edge, never above the largest value seen.
                    return (HIST_LO * HIST_RATIO.powi(b as i32)).min(self.max);
                }
            }
            self.max
        };
        Latency {
            period: self.period,
            samples: self.n as usize,
            p50: q(0.5),
            p99: q(0.99),
            max: self.max,
            over_period: self.over,
        }
    }
}

/// Whether a loop at `lat.period` holds on this machine, and why not: the wake-up must come
/// within half a period 99 % of the time (the plant's period starts there and the controller's
/// answer must fit the rest), and never so late that the drive's watchdog, which trips after
/// `watchdog_periods` periods without a duty set, sees one period missing beyond the normal
/// one (max < (watchdog − 1) periods).
pub fn holds(lat: &Latency, watchdog_periods: u32) -> Result<(), CannotHold> {
    let budget = f64::from(watchdog_periods.saturating_sub(1)) * lat.period;
    if lat.p99 > lat.period / 2.0 {
        return Err(CannotHold::P99 {
            p99: lat.p99,
            period: lat.period,
        });
    }
    if lat.max >= budget {
        return Err(CannotHold::Max {
            max: lat.max,
            budget,
            watchdog_periods,
        });
    }
    Ok(())
}

/// Why a control rate does not hold on this machine (see [`holds`]); figures in s.
#[derive(Clone, Copy, Debug, Error, PartialEq)]
pub enum CannotHold {
    /// The wake-up's 99th percentile is beyond half the period.
    #[error("p99 wake-up {:.0} µs > half the period ({:.0} µs)", .p99 * 1e6, .period / 2.0 * 1e6)]
    P99 {
        /// The 99th percentile of the wake-up latency, s.
        p99: f64,
        /// The control period, s.
        period: f64,
    },
    /// The latest wake-up reaches the periods that the drive watchdog allows beyond the
    /// normal one.
    #[error(
        "max wake-up {:.0} µs ≥ {} periods ({:.0} µs) before the drive watchdog ({watchdog_periods} periods) trips",
        .max * 1e6, .watchdog_periods.saturating_sub(1), .budget * 1e6
    )]
    Max {
        /// The latest wake-up, s.
        max: f64,
        /// (watchdog − 1) periods, s.
        budget: f64,
        /// Periods without a duty set before the drive's watchdog trips.
        watchdog_periods: u32,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The kernel's own list of a task's cores (`Cpus_allowed_list` in its status file,
    /// "0-1,4"), expanded.
    fn kernel_list(status: &str) -> Vec<usize> {
        let text = std::fs::read_to_string(status).unwrap();
        let list = text
            .lines()
            .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
            .unwrap()
            .trim();
        list.split(',')
            .flat_map(|r| {
                let (a, b) = r.split_once('-').unwrap_or((r, r));
                a.parse::<usize>().unwrap()..=b.parse::<usize>().unwrap()
            })
            .collect()
    }

    #[test]
    fn affinity_as_the_kernel_reports_it() {
        let cores = allowed_core_list();
        assert!(!cores.is_empty());
        assert_eq!(cores, kernel_list("/proc/thread-self/status"));
        // Every thread of a child goes to the first core; the caller keeps its own cores.
        let mut child = std::process::Command::new("sleep")
            .arg("5")
            .spawn()
            .unwrap();
        set_process_affinity(child.id(), &cores[..1]).unwrap();
        let pid = child.id();
        for e in std::fs::read_dir(format!("/proc/{pid}/task")).unwrap() {
            let tid = e.unwrap().file_name();
            let got = kernel_list(&format!(
                "/proc/{pid}/task/{}/status",
                tid.to_str().unwrap()
            ));
            assert_eq!(got, cores[..1]);
        }
        assert_eq!(allowed_core_list(), cores);
        child.kill().unwrap();
        child.wait().unwrap();
        // A process that cannot exist (above the kernel's largest pid: one that is gone might
        // be taken again by then), and a core that does not exist, are errors.
        let pid_max: u32 = std::fs::read_to_string("/proc/sys/kernel/pid_max")
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        assert!(set_process_affinity(pid_max + 1, &cores[..1]).is_err());
        assert!(set_affinity(0, &[libc::CPU_SETSIZE as usize]).is_err());
        assert!(set_affinity(0, &[]).is_err());
        assert_eq!(allowed_core_list(), cores);
    }

    #[test]
    fn nearest_rank_quantiles() {
        // 1..=100 µs: p50 is the 50th value, p99 the 99th, max the 100th.
        let l = summarise(250e-6, (1..=100).rev().map(|k| k as f64 * 1e-6).collect());
        assert_eq!(l.samples, 100);
        assert!((l.p50 - 50e-6).abs() < 1e-15);
        assert!((l.p99 - 99e-6).abs() < 1e-15);
        assert!((l.max - 100e-6).abs() < 1e-15);
        let over = summarise(95.5e-6, (1..=100).map(|k| k as f64 * 1e-6).collect());
        assert_eq!(over.over_period, 5, "96..=100 µs are over a 95.5 µs period");
        let one = summarise(1e-3, vec![7e-6]);
        assert_eq!((one.p50, one.p99, one.max), (7e-6, 7e-6, 7e-6));
        assert_eq!(summarise(1e-3, vec![]).samples, 0);
    }

    #[test]
    fn the_histogram_is_within_a_percent_of_the_exact_quantiles() {
        // 10 000 values spread over four decades, and the exact figures of the same sample.
        let xs: Vec<f64> = (0..10_000)
            .map(|k| 1e-6 * 10f64.powf(4.0 * ((k * 7919) % 10_000) as f64 / 10_000.0))
            .collect();
        let mut h = Histogram::new(250e-6);
        for &x in &xs {
            h.add(x);
        }
        let (got, exact) = (h.latency(), summarise(250e-6, xs));
        assert_eq!(got.samples, exact.samples);
        assert_eq!(got.max, exact.max);
        assert_eq!(got.over_period, exact.over_period);
        for (g, e) in [(got.p50, exact.p50), (got.p99, exact.p99)] {
            assert!(g >= e && g <= e * 1.01 + 1e-12, "{g} against {e}");
        }
        let mut one = Histogram::new(1.0);
        one.add(-1.0);
        one.add(f64::NAN);
        assert_eq!(one.latency().max, 0.0);
        assert_eq!(Histogram::new(1.0).latency().samples, 0);
    }

    #[test]
    fn a_rate_holds_within_half_a_period_and_short_of_the_watchdog() {
        let lat = |p99: f64, max: f64| Latency {
            period: 250e-6,
            samples: 1000,
            p50: 0.0,
            p99,
            max,
            over_period: 0,
        };
        // 4-period watchdog at 250 µs: max must stay below 3 periods = 750 µs.
        assert!(holds(&lat(100e-6, 700e-6), 4).is_ok());
        assert!(holds(&lat(125e-6, 749e-6), 4).is_ok());
        let e = holds(&lat(126e-6, 300e-6), 4).unwrap_err().to_string();
        assert!(
            e.contains("p99 wake-up 126 µs > half the period (125 µs)"),
            "{e}"
        );
        let e = holds(&lat(100e-6, 750e-6), 4).unwrap_err().to_string();
        assert!(e.contains("≥ 3 periods (750 µs)"), "{e}");
    }

    #[test]
    fn measures_the_asked_number_of_wakeups() {
        // The figures themselves depend on the machine; their count and order do not.
        let l = wakeup_latency(Duration::from_millis(1), Duration::from_millis(20));
        assert_eq!(l.samples, 20);
        assert!(0.0 <= l.p50 && l.p50 <= l.p99 && l.p99 <= l.max);
    }

    #[test]
    fn bad_settings_are_named() {
        assert!(matches!(fifo(0), Err(RtError::Priority(0))));
        assert!(matches!(fifo(100), Err(RtError::Priority(100))));
        let e = pin(1 << 20).unwrap_err().to_string();
        assert!(e.starts_with("--cpu 1048576:"), "{e}");
        assert!(e.contains("this process may use cores"), "{e}");
    }
}
