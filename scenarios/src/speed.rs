//! `hil bench`: how fast a lockstep run goes here, against the same machine's in-process
//! figure, measured in one go so that the ratio means something on a noisy machine.
//!
//! Three ways of running the same physics and controller, each `runs` times, median taken:
//! - the in-process loop (`inprocess-loop`: plant and controller library joined through real
//!   frames, no bus, no recorder) for the scenario's simulated time;
//! - the scenario on `local:` (shared-memory rings, three processes, full recording);
//! - the scenario on `local-sock:` (Unix sockets, the transport before the rings);
//!
//! and the recording alone: each `local:` run's `bus.log` replayed through a recorder
//! ([`crate::run::replay`]), no plant, controller or bus, its series flushed at the run's
//! pace. Its line's real-time factor is the recorder's throughput alone, and its CPU time per
//! simulated second (in brackets: while the frames go through, which a run's loop spends
//! too) estimates what recording takes from plant and controller on two cores.
//!
//! The real-time factor of a run is the one in its metrics.json (simulated time over the
//! wall time of the run loop: process start and the writing of the recording excluded); the
//! end-to-end wall time of each run is printed next to it, and the CPU time each run cost per
//! simulated second: the runner's (this process: recorder, Rerun's threads) and its children's
//! (plant and controller, or the in-process loop). CPU time is far less noisy than wall time on
//! a shared machine, and on 2 cores it says which process bounds the lockstep. Each way's
//! line ends with the steal time during its runs: on a virtual machine the share of the CPU
//! time the host gave to others while this one waited (from `/proc/stat`), which slows every
//! way at once and swings within minutes.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use can_protocol::BusSpec;

use crate::run::{bin_dir, run, RunOptions};
use crate::scenario::Scenario;

/// One way of running, measured.
#[derive(Clone, Debug)]
pub struct Way {
    /// What ran.
    pub name: String,
    /// Real-time factor of each run.
    pub factors: Vec<f64>,
    /// End-to-end wall time of each run, s.
    pub walls: Vec<f64>,
    /// CPU time of this process (the runner) per simulated second, of each run.
    pub own_cpu: Vec<f64>,
    /// CPU time of the run's child processes per simulated second, of each run.
    pub child_cpu: Vec<f64>,
    /// CPU time of the runner's run loop alone per simulated second (recording as the run
    /// goes; not the start of the processes, nor the outputs written after), of each run.
    pub loop_cpu: Vec<f64>,
    /// Steal time during each run, as a share of all CPU time (`None` where the kernel does
    /// not say).
    pub steal: Vec<Option<f64>>,
    /// Whether this way runs plant and controller, so that its real-time factor compares
    /// with the in-process loop's (the replay only records).
    pub simulates: bool,
}

/// The first eight times of a `/proc/stat` CPU line (`cpu` or `cpuN`), in clock ticks: user
/// nice system idle iowait irq softirq steal (guest time is counted in user already).
fn stat_line(line: &str) -> Option<(&str, [u64; 8])> {
    let mut fields = line.split_whitespace();
    let name = fields.next()?;
    let mut v = [0u64; 8];
    for x in &mut v {
        *x = fields.next()?.parse().ok()?;
    }
    Some((name, v))
}

/// The aggregate CPU times of `/proc/stat`'s first line, in clock ticks: (steal, all).
fn cpu_ticks(stat: &str) -> Option<(u64, u64)> {
    match stat_line(stat.lines().next()?)? {
        ("cpu", v) => Some((v[7], v.iter().sum())),
        _ => None,
    }
}

/// The time the given cores ran tasks (user, nice and system: not interrupts, idle or steal)
/// in `/proc/stat`, in clock ticks; `None` when a core's line is missing.
pub(crate) fn busy_ticks(stat: &str, cores: &[usize]) -> Option<u64> {
    let mut sum = 0;
    for &c in cores {
        let name = format!("cpu{c}");
        let v = stat
            .lines()
            .filter_map(stat_line)
            .find(|(n, _)| *n == name)?
            .1;
        sum += v[0] + v[1] + v[2];
    }
    Some(sum)
}

/// The CPU time process `pid` (all its threads) has used, user and system, in clock ticks
/// (`/proc/PID/stat` fields 14 and 15; `None` once it is gone).
pub(crate) fn process_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The name in brackets may hold spaces and brackets: the fields follow the last ')'.
    let rest = stat.rsplit_once(')')?.1;
    let mut f = rest.split_whitespace().skip(11);
    let user: u64 = f.next()?.parse().ok()?;
    let system: u64 = f.next()?.parse().ok()?;
    Some(user + system)
}

/// This machine's CPU ticks now ([`cpu_ticks`] of `/proc/stat`).
fn ticks_now() -> Option<(u64, u64)> {
    cpu_ticks(&std::fs::read_to_string("/proc/stat").ok()?)
}

/// The steal time between two readings of [`ticks_now`], as a share of all CPU time.
fn steal_between(before: Option<(u64, u64)>, after: Option<(u64, u64)>) -> Option<f64> {
    let ((s0, t0), (s1, t1)) = (before?, after?);
    let all = t1.checked_sub(t0).filter(|&d| d > 0)?;
    Some(s1.saturating_sub(s0) as f64 / all as f64)
}

/// CPU time used so far, s: by this process (all its threads) and by its children that
/// have been waited for.
pub(crate) fn cpu_times() -> (f64, f64) {
    let get = |who| {
        // SAFETY: getrusage writes one plain struct it is given.
        let mut u: libc::rusage = unsafe { std::mem::zeroed() };
        if unsafe { libc::getrusage(who, &mut u) } != 0 {
            return f64::NAN;
        }
        let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        s(u.ru_utime) + s(u.ru_stime)
    };
    (get(libc::RUSAGE_SELF), get(libc::RUSAGE_CHILDREN))
}

impl Way {
    /// Median real-time factor.
    pub fn median(&self) -> f64 {
        median(&self.factors)
    }

    /// The CPU time spent since `before` ([`cpu_times`]) per simulated second, of `sim` s.
    fn cpu_since(&mut self, before: (f64, f64), sim: f64) {
        let now = cpu_times();
        self.own_cpu.push((now.0 - before.0) / sim);
        self.child_cpu.push((now.1 - before.1) / sim);
    }

    /// The steal time since `before` ([`ticks_now`]).
    fn steal_since(&mut self, before: Option<(u64, u64)>) {
        self.steal.push(steal_between(before, ticks_now()));
    }
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    }
}

/// The in-process loop for `seconds` of simulated time: its real-time factor.
fn in_process(seconds: f64) -> anyhow::Result<f64> {
    let exe: PathBuf = bin_dir().join("inprocess-loop");
    let out = std::process::Command::new(&exe)
        .args(["--seconds", &seconds.to_string()])
        .output()
        .with_context(|| format!("starting {}", exe.display()))?;
    if !out.status.success() {
        anyhow::bail!(
            "{} failed ({}): {}",
            exe.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)
        .with_context(|| format!("{}: not the JSON it prints", exe.display()))?;
    v["real_time_factor"]
        .as_f64()
        .context("inprocess-loop: no real_time_factor")
}

/// Measure `sc` `runs` times each way, runs interleaved (in-process, `local:`, `local-sock:`,
/// the `local:` run's recording replayed, then again) so that a change of the machine's load
/// hits every way alike. A scenario on the real-time clock has no replay (its log is stamped
/// in wall time).
pub fn bench(
    rt: &tokio::runtime::Runtime,
    sc: &Scenario,
    runs: usize,
    out: &Path,
) -> anyhow::Result<Vec<Way>> {
    let mut ways: Vec<Way> = [
        ("in-process loop", true),
        ("local: (shared memory)", true),
        ("local-sock: (Unix sockets)", true),
        ("recorder alone (replay)", false),
    ]
    .iter()
    .map(|&(n, simulates)| Way {
        name: n.to_string(),
        factors: vec![],
        walls: vec![],
        own_cpu: vec![],
        child_cpu: vec![],
        loop_cpu: vec![],
        steal: vec![],
        simulates,
    })
    .collect();
    let lockstep = sc.clock == plant_emulator::process::Clock::Lockstep;
    for i in 0..runs {
        let t = Instant::now();
        let cpu = cpu_times();
        let ticks = ticks_now();
        let f = in_process(sc.duration)?;
        ways[0].steal_since(ticks);
        ways[0].factors.push(f);
        ways[0].walls.push(t.elapsed().as_secs_f64());
        ways[0].cpu_since(cpu, sc.duration);
        // The local: run's bus.log and real-time factor, for the replay.
        let mut local = None;
        for (k, scheme) in [(1, "local"), (2, "local-sock")] {
            let name = format!("bench-{}-{scheme}-{i}", std::process::id());
            let bus: BusSpec = format!("{scheme}:{name}")
                .parse()
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let opts = RunOptions {
                bus: Some(bus),
                clock: None,
                out: out.join(format!("{scheme}-{i}")),
                spawn: false,
                connect: None,
                progress: false,
                // As `hil run` places a lone run (only `local:` is placed).
                pin_cores: true,
                dut: crate::dut::Dut::Builtin,
                dut_timeout: crate::dut::DEFAULT_TIMEOUT,
            };
            let t = Instant::now();
            let cpu = cpu_times();
            let ticks = ticks_now();
            let o = rt.block_on(run(sc, &opts))?;
            ways[k].steal_since(ticks);
            if !o.pass {
                anyhow::bail!(
                    "{} on {scheme}: the run failed ({:?}); a benchmark of a failing run means \
                     nothing",
                    sc.name,
                    o.end
                );
            }
            ways[k].factors.push(o.real_time_factor);
            ways[k].walls.push(t.elapsed().as_secs_f64());
            ways[k].cpu_since(cpu, o.sim_time_s);
            ways[k].loop_cpu.push(o.loop_cpu_s / o.sim_time_s);
            if k == 1 {
                local = Some((opts.out.join("bus.log"), o.real_time_factor));
            }
        }
        // The local: run's recording work again, alone: its bus.log through a recorder
        // flushed at the run's pace (a lockstep run's log only: stamped in simulated time).
        if let Some((log, rtf)) = local.filter(|_| lockstep) {
            let ticks = ticks_now();
            let r = crate::run::replay(sc, &log, &out.join(format!("replay-{i}")), rtf)?;
            ways[3].steal_since(ticks);
            ways[3].factors.push(r.sim_s / r.loop_wall_s.max(1e-9));
            ways[3].walls.push(r.loop_wall_s);
            ways[3].own_cpu.push(r.cpu_s / r.sim_s);
            ways[3].loop_cpu.push(r.loop_cpu_s / r.sim_s);
            ways[3].child_cpu.push(0.0);
        }
        if can_protocol::shell::stop_requested() {
            anyhow::bail!("interrupted");
        }
    }
    Ok(ways)
}

/// The table `hil bench` prints.
pub fn table(sc: &Scenario, ways: &[Way]) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{}: {:.2} s simulated, {} runs each (median real-time factor; all runs; end-to-end \
         wall s; median CPU s per simulated s: runner (its run loop) + children; steal time, \
         all runs)",
        sc.name,
        sc.duration,
        ways.first().map_or(0, |w| w.factors.len())
    );
    let base = ways.first().map_or(f64::NAN, Way::median);
    for w in ways.iter().filter(|w| !w.factors.is_empty()) {
        let all: Vec<String> = w.factors.iter().map(|f| format!("{f:.1}")).collect();
        let walls: Vec<String> = w.walls.iter().map(|f| format!("{f:.2}")).collect();
        let steal: Vec<String> = w
            .steal
            .iter()
            .map(|x| x.map_or("?".to_string(), |x| format!("{:.0}", 100.0 * x)))
            .collect();
        let ratio = if w.simulates {
            format!("{:.2} of in-process", w.median() / base)
        } else {
            "recording only".to_string()
        };
        let _ = writeln!(
            s,
            "  {:<28} {:>7.1}×  ({ratio})  [{}]  [{}]  cpu {:.3} ({}) + {:.3}  steal [{}] %",
            w.name,
            w.median(),
            all.join(" "),
            walls.join(" "),
            median(&w.own_cpu),
            if w.loop_cpu.is_empty() {
                "-".to_string()
            } else {
                format!("{:.3}", median(&w.loop_cpu))
            },
            median(&w.child_cpu),
            steal.join(" ")
        );
    }
    if let (Some(new), Some(old)) = (ways.get(1), ways.get(2)) {
        let _ = writeln!(
            s,
            "  local: / local-sock: = {:.2}",
            new.median() / old.median()
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steal_is_the_eighth_field_of_the_cpu_line_over_their_sum() {
        // Two readings by hand: 960 ticks pass in all, 50 of them stolen.
        let a = "cpu  100 0 50 800 10 0 5 20 0 0\ncpu0 50 0 25 400 5 0 2 10 0 0\n";
        let b = "cpu  400 0 150 1300 10 0 15 70 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n";
        assert_eq!(cpu_ticks(a), Some((20, 985)));
        assert_eq!(cpu_ticks(b), Some((70, 1945)));
        let st = steal_between(cpu_ticks(a), cpu_ticks(b)).unwrap();
        assert!((st - 50.0 / 960.0).abs() < 1e-12, "{st}");
        // No aggregate line, a short one, or no time between the two: not known.
        assert_eq!(cpu_ticks("cpu0 1 2 3 4 5 6 7 8\n"), None);
        assert_eq!(cpu_ticks("cpu 1 2 3\n"), None);
        assert_eq!(steal_between(cpu_ticks(a), cpu_ticks(a)), None);
        assert_eq!(steal_between(None, cpu_ticks(a)), None);
    }

    #[test]
    fn busy_ticks_of_some_cores_and_a_process_s_ticks() {
        // user + nice + system of the cores asked for, by hand: cpu0 50+0+25, cpu2 7+1+2.
        let s = "cpu  100 0 50 800 10 0 5 20 0 0\ncpu0 50 0 25 400 5 3 2 10 0 0\n\
                 cpu1 40 0 20 300 5 0 2 10 0 0\ncpu2 7 1 2 100 0 9 9 0 0 0\n";
        assert_eq!(busy_ticks(s, &[0]), Some(75));
        assert_eq!(busy_ticks(s, &[0, 2]), Some(85));
        assert_eq!(busy_ticks(s, &[3]), None);
        // This process's ticks against getrusage's CPU time (an independent count), after
        // 200 ms of work: the same within a few ticks.
        let t = std::time::Instant::now();
        let mut x = 0u64;
        while t.elapsed() < std::time::Duration::from_millis(200) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let ticks = process_ticks(std::process::id()).unwrap() as f64;
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        let own = cpu_times().0 * hz;
        assert!((ticks - own).abs() <= 3.0, "{ticks} ticks, getrusage {own}");
        assert_eq!(process_ticks(u32::MAX), None);
    }

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
    }
}
