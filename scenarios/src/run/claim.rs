//! What a run claims before it starts anything: its bus (a fresh private `local:` name, or
//! the user's, refused when another run's nodes are on it), its output directory (locked), and
//! the buses that killed runners left behind.

use super::RunOptions;
use crate::scenario::Scenario;
use anyhow::Context;
use can_protocol::messages::{HbCtl, HbPlant};
use can_protocol::{Bus, BusItem, BusSpec, Message as _};
use std::path::Path;
use std::time::{Duration, Instant};

/// The bus of a run without `--bus`: `hil-<pid>-<n>-<scenario>` (the n-th run of this runner process), private to it.
/// The scenario name comes from a file name ("my liftoff.toml", "lift:off.toml"), so every
/// character a bus name does not accept becomes '-', and the name is cut to `max` bytes (the
/// longest that fits a socket path, `local::max_name_len`). The pid and the run's number in
/// this process are never cut: runs of two runners, or two runs of one runner on its threads
/// (`-j`, studies whose trials share a scenario name), must not share a bus (a too long base
/// directory then fails at the join, naming the socket path).
fn run_bus_name(scenario: &str, pid: u32, run: u32, max: usize) -> String {
    let mut name = format!("hil-{pid}-{run}-");
    let keep = max.max(name.len());
    name.push_str(&safe_name(scenario));
    // Only ASCII left: a byte length is a char boundary.
    name.truncate(keep);
    name
}

/// A scenario's name with every character a bus name (and a candump interface field) cannot
/// hold replaced by `-`: "my lift:off" → "my-lift-off".
pub(super) fn safe_name(scenario: &str) -> String {
    scenario
        .chars()
        .map(|c| {
            if c.is_ascii() && can_protocol::bus::name_byte_ok(c as u8) {
                c
            } else {
                '-'
            }
        })
        .collect()
}

/// Remove the buses of runner processes that no longer exist (`hil-<pid>-…` with no process
/// `pid`): a SIGKILLed runner's children die with it (PR_SET_PDEATHSIG) and none can remove
/// its files, so the next run does (README, "What survives a kill").
pub(super) fn sweep_killed_runs() {
    let dead_owner = |name: &str| {
        name.strip_prefix("hil-")
            .and_then(|r| r.split('-').next())
            .and_then(|pid| pid.parse::<u32>().ok())
            .is_some_and(|pid| {
                pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists()
            })
    };
    can_protocol::bus::local::sweep_dead_buses(&can_protocol::bus::local::base_dir(), dead_owner);
}

/// How long a run on a named `local:` bus listens for another run's plant or controller
/// before starting its own: both send a heartbeat at least every 100 ms.
const FOREIGN_WAIT: Duration = Duration::from_millis(250);

/// A `--bus local:NAME` that another run's plant or controller is on (a second `hil run` on
/// the same bus, or a process left over) would mix two simulations on one bus: listen for
/// their heartbeats before starting anything, and refuse the bus if one is there. Passive
/// listeners (`amb-can dump`) are welcome, and so is a controller when the run's controller
/// is one already on the bus (`controller_expected`: `--dut external`).
pub(super) async fn refuse_another_run(
    host: &mut Bus,
    bus: &BusSpec,
    controller_expected: bool,
) -> anyhow::Result<()> {
    let end = Instant::now() + FOREIGN_WAIT;
    while Instant::now() < end {
        match host.try_recv()? {
            Some(BusItem::Frame(r)) => {
                let id = r.frame.id();
                let who = if id == HbPlant::def().id {
                    Some(("plant", HbPlant::NAME))
                } else if id == HbCtl::def().id && !controller_expected {
                    Some(("controller", HbCtl::NAME))
                } else {
                    None
                };
                // Any E2E-valid heartbeat counts, whatever its codes (another run's newer ones).
                let valid =
                    can_protocol::bench::decode_named(can_protocol::Catalog::amb(), &r.frame)
                        .is_some_and(|d| d.is_ok());
                if let (Some((who, name)), true) = (who, valid) {
                    anyhow::bail!(
                        "{bus}: another run's {who} is on this bus ({name} heard); give another \
                         --bus or none (each run then gets a private one)"
                    );
                }
            }
            Some(BusItem::Event(_)) => {}
            None => tokio::time::sleep(Duration::from_millis(5)).await,
        }
    }
    Ok(())
}

/// Hold the output directory for this run: an exclusive `flock` on `DIR/.hil-run.lock`, so
/// a second run into the same directory stops at once with an error instead of interleaving
/// its recording with this one's (two `run.rrd` writers left a corrupt file). The kernel
/// drops the lock when the holder exits, even by SIGKILL: a stale lock file never blocks a
/// later run. The file stays (removing it would race a run that just opened it).
pub(super) fn lock_out(out: &Path) -> anyhow::Result<std::fs::File> {
    let path = out.join(".hil-run.lock");
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("creating {}", path.display()))?;
    if !lock_exclusive(&f).with_context(|| format!("locking {}", path.display()))? {
        anyhow::bail!(
            "{}: another run is writing into this directory (its lock {} is held); give another --out",
            out.display(),
            path.display()
        );
    }
    Ok(f)
}

/// An exclusive `flock` on `f`, without waiting: `Ok(false)` when another holder has it. The
/// kernel drops it with its holder, even one killed by SIGKILL.
pub(super) fn lock_exclusive(f: &std::fs::File) -> std::io::Result<bool> {
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor the caller owns; no memory is passed.
    if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

/// The bus of a run: `--bus`, or a fresh `local:` name private to this runner.
pub(super) fn run_bus(sc: &Scenario, opts: &RunOptions) -> anyhow::Result<BusSpec> {
    match &opts.bus {
        Some(b) => Ok(b.clone()),
        None => {
            /// Runs started by this process so far.
            static RUNS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
            let run = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            let max = can_protocol::bus::local::max_name_len(&can_protocol::bus::local::base_dir());
            format!(
                "local:{}",
                run_bus_name(&sc.name, std::process::id(), run, max)
            )
            .parse()
            .map_err(|e| anyhow::anyhow!("{e}"))
        }
    }
}

#[cfg(test)]
mod bus_name_tests {
    use super::run_bus_name;
    use can_protocol::bus::local::{base_dir, max_name_len};
    use can_protocol::BusSpec;

    #[test]
    fn every_scenario_file_name_gives_a_valid_bus_name() {
        let long = "x".repeat(200);
        let max = max_name_len(&base_dir());
        assert_eq!(
            run_bus_name("my liftoff", 42, 1, max),
            "hil-42-1-my-liftoff"
        );
        assert_eq!(run_bus_name("lift:off", 42, 1, max), "hil-42-1-lift-off");
        assert_eq!(
            run_bus_name("lévitation", 42, 7, max),
            "hil-42-7-l-vitation"
        );
        // Two runs of one process with one scenario name: two buses.
        assert_ne!(
            run_bus_name("spin", 42, 1, max),
            run_bus_name("spin", 42, 2, max)
        );
        // 4194304: the ceiling of pid_max on 64-bit Linux, as many digits as a pid can have.
        for pid in [1, 42, 4_194_304] {
            for sc in ["my liftoff", "lift:off", long.as_str(), "", "../x", "a/b"] {
                for m in [max, 30] {
                    let name = run_bus_name(sc, pid, u32::MAX, m);
                    assert!(name.len() <= m, "{name}: over {m}");
                    assert!(
                        name.starts_with(&format!("hil-{pid}-{}-", u32::MAX)),
                        "{name}"
                    );
                    let spec: BusSpec = format!("local:{name}").parse().unwrap();
                    assert_eq!(spec, BusSpec::Local(name));
                }
            }
        }
        assert_eq!(run_bus_name(&long, 42, 1, max).len(), max);
    }
}
