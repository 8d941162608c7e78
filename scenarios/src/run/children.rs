//! The runner's children: the `controller` and `plant-emulator` processes, how they are
//! started (argv from the scenario), killed, restarted and reaped.

use super::cores::Layout;
use crate::scenario::{Process, Scenario};
use anyhow::{bail, Context};
use can_protocol::BusSpec;
use plant_emulator::process::Clock;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Directory of the workspace binaries: next to the running executable, or `AMB_BIN_DIR`.
pub fn bin_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("AMB_BIN_DIR") {
        return PathBuf::from(d);
    }
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."))
}

/// The controller and plant processes of one run, by [`Process`].
pub(super) struct Children {
    args: [Vec<String>; 2],
    procs: [Option<Child>; 2],
    logs: [PathBuf; 2],
    killed: [bool; 2],
    /// Where the children run, when the run places them ([`Children::place`]).
    layout: Option<Layout>,
    /// How they were placed, in words (`metrics.json`'s `cores`): kept when the layout is
    /// let go (given up, or at the end of the run).
    placed_as: Option<String>,
}

impl Children {
    /// The children's names in messages, by [`Children::idx`].
    const NAMES: [&'static str; 2] = ["controller", "plant"];

    fn idx(p: Process) -> usize {
        match p {
            Process::Controller => 0,
            Process::Plant => 1,
        }
    }
    pub(super) fn spawn(&mut self, p: Process) -> anyhow::Result<()> {
        let k = Self::idx(p);
        let exe = bin_dir().join(if k == 0 {
            "controller"
        } else {
            "plant-emulator"
        });
        if !exe.exists() {
            bail!(
                "{} not found (build the workspace binaries: cargo build --bins)",
                exe.display()
            );
        }
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.logs[k])
            .with_context(|| format!("{}", self.logs[k].display()))?;
        let mut cmd = Command::new(&exe);
        cmd.args(&self.args[k])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log);
        // Children die with the runner, even a SIGKILLed one (no Drop runs then): orphans
        // would live on and a later run on the same bus would take them in. The kernel sends
        // the signal when the thread that forked exits; `run` is driven on the caller's
        // thread, which outlives its children (Drop kills them first). Our pid is taken
        // before the fork: if the runner died before prctl took effect, the child has been
        // reparented and nothing would ever signal it, so it exits at once.
        let parent = std::process::id() as libc::pid_t;
        // SAFETY: the closure runs in the forked child before exec, where only
        // async-signal-safe calls are allowed: prctl(2), getppid(2), _exit(2) and
        // pthread_sigmask(3) are plain system calls (sigemptyset/sigaddset only write the set
        // on the stack), and `last_os_error` only reads errno (no allocation, no lock).
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                // SIGINT and SIGTERM stay pending (the mask survives exec) until the child
                // has its handlers (`shell::install_stop_handlers` unblocks them): a stop
                // that comes while it starts ends it cleanly, with its report, instead of by
                // the signal's default action.
                let mut set: libc::sigset_t = std::mem::zeroed();
                libc::sigemptyset(&mut set);
                libc::sigaddset(&mut set, libc::SIGINT);
                libc::sigaddset(&mut set, libc::SIGTERM);
                if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd
            .spawn()
            .with_context(|| format!("starting {}", exe.display()))?;
        let pid = child.id();
        self.procs[k] = Some(child);
        self.killed[k] = false;
        if let Some(l) = &self.layout {
            if let Err(e) = l.place_child(pid, p == Process::Plant) {
                self.give_up(&format!(
                    "at its start: placing the {} failed: {e}",
                    Self::NAMES[k]
                ));
            }
        }
        Ok(())
    }
    pub(super) fn kill(&mut self, p: Process) {
        let k = Self::idx(p);
        if let Some(c) = &mut self.procs[k] {
            let _ = c.kill();
            let _ = c.wait();
        }
        self.procs[k] = None;
        self.killed[k] = true;
    }
    pub(super) fn terminate(&mut self, p: Process) -> Option<std::process::ExitStatus> {
        let k = Self::idx(p);
        let c = self.procs[k].as_mut()?;
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
        }
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            if let Ok(Some(s)) = c.try_wait() {
                return Some(s);
            }
            if Instant::now() > deadline {
                let _ = c.kill();
                return c.wait().ok();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    /// The process id of a child that was started (it may have exited since).
    fn pid(&self, p: Process) -> Option<u32> {
        self.procs[Self::idx(p)].as_ref().map(|c| c.id())
    }

    /// Place the children from now on (before they start: they inherit the recorder's core,
    /// and the plant is moved to its own as it starts).
    pub(super) fn place(&mut self, layout: Layout) {
        self.placed_as = Some(layout.describe());
        self.layout = Some(layout);
    }

    /// The run's processes are done with: let the layout go (the recorder's thread gets its
    /// cores back, and the claim is free for the next run), keeping its description.
    pub(super) fn unplace(&mut self) {
        self.layout = None;
    }

    /// Whether the children are placed.
    pub(super) fn placed(&self) -> bool {
        self.layout.is_some()
    }

    /// Where the children ran, in words (`None` when the scheduler placed them).
    pub(super) fn cores(&self) -> Option<String> {
        self.placed_as.clone()
    }

    /// Every process of the run: the runner's own and the children started.
    fn run_pids(&self) -> Vec<u32> {
        let mut pids = vec![std::process::id()];
        pids.extend(self.procs.iter().flatten().map(Child::id));
        pids
    }

    /// Give the layout up for the rest of the run, saying why (at what simulated time): every
    /// process of the run may use both cores again.
    fn give_up(&mut self, why: &str) {
        let pids = self.run_pids();
        if let Some(l) = self.layout.take() {
            l.give_up(&pids);
            let text = format!("{}; given up {why}", l.describe());
            tracing::warn!("{text}");
            self.placed_as = Some(text);
        }
    }

    /// Under a layout, look at what else runs on its cores (every [`super::cores::WATCH_EVERY`]);
    /// when other processes crowd them, give the layout up for the rest of the run (at
    /// simulated time `sim`, s): every process may run on both cores again.
    pub(super) fn watch_layout(&mut self, sim: f64) {
        let pids = self.run_pids();
        let Some(l) = &mut self.layout else {
            return;
        };
        if let Some(share) = l.watch(&pids) {
            self.give_up(&format!(
                "at t = {sim:.3} s, other processes taking {:.0} % of a core: left to the \
                 scheduler from then on",
                100.0 * share
            ));
        }
    }

    /// The recorder starts a batch: under a layout the controller joins the plant's core.
    pub(super) fn batch_begins(&mut self) {
        let pid = self.pid(Process::Controller);
        if let Some(l) = &mut self.layout {
            l.batch_begins(pid);
        }
    }

    /// The recorder has recorded everything: under a layout the controller goes back.
    pub(super) fn batch_ends(&mut self) {
        let pid = self.pid(Process::Controller);
        if let Some(l) = &mut self.layout {
            l.batch_ends(pid);
        }
    }

    /// Whether the timeline killed `p` (and has not restarted it).
    pub(super) fn killed(&self, p: Process) -> bool {
        self.killed[Self::idx(p)]
    }

    /// Whether `p` has exited (its status stays for [`Children::died`]: a reaped child's
    /// `try_wait` keeps answering it).
    pub(super) fn has_exited(&mut self, p: Process) -> bool {
        self.procs[Self::idx(p)]
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(Some(_))))
    }

    /// A child that exited on its own (not killed by the timeline): its status.
    pub(super) fn died(&mut self, p: Process) -> Option<std::process::ExitStatus> {
        let k = Self::idx(p);
        let c = self.procs[k].as_mut()?;
        match c.try_wait() {
            Ok(Some(s)) => {
                self.procs[k] = None;
                Some(s)
            }
            _ => None,
        }
    }
}

impl Children {
    /// The controller's sensor timeout in lockstep runs, ms: its configuration's upper bound.
    const LOCKSTEP_SENSOR_TIMEOUT_MS: u32 = 60_000;

    /// The two children of a run of `sc` on `bus` writing into `out` (not started yet): their
    /// command lines from the scenario, their stderr logs emptied.
    pub(super) fn for_run(sc: &Scenario, bus: &BusSpec, out: &Path, clock: Clock) -> Children {
        let profile = sc.profile.name().to_string();
        let mut ctl_args = vec![
            "--bus".into(),
            bus.to_string(),
            "--profile".into(),
            profile.clone(),
        ];
        if let Some(c) = &sc.controller {
            ctl_args.extend(["--config".into(), c.display().to_string()]);
        }
        if clock == Clock::Lockstep {
            // The sensor watchdog counts wall time. In lockstep the plant cannot run ahead of
            // the controller, so a sensor set is never late in simulated time, and a silence
            // of 200 ms wall is the machine starving a process (a loaded CI host: 31 of 81
            // failures of a 500-run campaign were that), not the drive. A dead plant ends the
            // run by itself. So lockstep runs give the watchdog the longest timeout the
            // controller takes (a scenario's own setting below still wins); real time keeps
            // the configured one.
            ctl_args.extend([
                "--set".into(),
                format!("bus.sensor_timeout_ms={}", Self::LOCKSTEP_SENSOR_TIMEOUT_MS),
            ]);
        }
        for s in &sc.controller_settings {
            ctl_args.extend(["--set".into(), s.to_string()]);
        }
        if let Some(s) = &sc.controller_spindle {
            ctl_args.extend(["--spindle".into(), s.display().to_string()]);
        }
        ctl_args.extend([
            "--report".into(),
            out.join("controller.json").display().to_string(),
        ]);
        if clock == Clock::Lockstep {
            // TEL_CTL reports the compute time the plant models (lockstep logs are identical
            // from run to run; the measured figures stay in controller.json).
            let modelled = sc
                .compute_time_us
                .unwrap_or(can_protocol::bench::NOMINAL_COMPUTE_TIME * 1e6);
            ctl_args.extend([
                "--bus-spin-us".into(),
                can_protocol::bus::LOCKSTEP_SPIN.as_micros().to_string(),
                "--telemetry-compute-time-us".into(),
                modelled.to_string(),
            ]);
        }
        let mut plant_args: Vec<String> = vec![
            "--bus".into(),
            bus.to_string(),
            "--profile".into(),
            profile,
            "--clock".into(),
            match clock {
                Clock::Lockstep => "lockstep".into(),
                Clock::Realtime => "realtime".into(),
            },
            "--seed".into(),
            sc.seed.to_string(),
            "--duration".into(),
            sc.duration.to_string(),
            "--report".into(),
            out.join("plant.json").display().to_string(),
            "--wait-host".into(),
        ];
        if clock == Clock::Lockstep {
            plant_args.push("--pace-host".into());
        }
        if let Some(sw) = &sc.sensitivity {
            plant_args.extend(["--sweep".into(), sw.to_string()]);
        }
        if let Some(s) = &sc.spindle {
            plant_args.extend(["--spindle".into(), s.display().to_string()]);
        }
        for s in &sc.spindle_settings {
            plant_args.extend(["--spindle-set".into(), s.to_string()]);
        }
        if let Some(n) = sc.watchdog_periods {
            plant_args.extend(["--watchdog-periods".into(), n.to_string()]);
        }
        if let Some(c) = sc.compute_time_us {
            plant_args.extend(["--compute-time-us".into(), c.to_string()]);
        }
        if let Some((start, feed)) = sc.cut {
            plant_args.extend([
                "--cut-at".into(),
                start.to_string(),
                "--feed-m-per-min".into(),
                feed.to_string(),
                "--surface-out".into(),
                out.join("surface.csv").display().to_string(),
            ]);
        }
        for f in sc.plant_faults() {
            plant_args.extend(["--fault".into(), f.to_string()]);
        }
        let _ = std::fs::remove_file(out.join("surface.csv"));
        let kids = Children {
            args: [ctl_args, plant_args],
            procs: [None, None],
            logs: [
                out.join("controller.stderr.log"),
                out.join("plant.stderr.log"),
            ],
            killed: [false, false],
            layout: None,
            placed_as: None,
        };
        for l in &kids.logs {
            let _ = std::fs::remove_file(l);
        }
        kids
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for c in self.procs.iter_mut().flatten() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// How a run ends when one of its children failed: the child, its status and its log.
pub(super) fn exited(child: &str, status: std::process::ExitStatus) -> String {
    format!("{child} exited with {status} ({child}.stderr.log)")
}
