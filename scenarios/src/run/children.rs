//! The runner's children: the `controller` and `plant-emulator` processes, how they are
//! started (argv from the scenario), killed, restarted and reaped.

use super::cores::Layout;
use crate::dut::{Dut, DutContext};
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
    /// The children's command lines: for the controller, its program and arguments (empty
    /// when the controller is already on the bus, `--dut external`); for the plant, its
    /// arguments.
    args: [Vec<String>; 2],
    /// Whether the controller is a foreign program (`--dut CMD`): started in a process group
    /// of its own, whose every process is signalled, and without the built-in's signal mask.
    foreign: bool,
    /// The controller in messages (`Dut::describe`).
    ctl_name: String,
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
        if k == 0 && self.args[0].is_empty() {
            // `--dut external`: the controller is on the bus already; nothing to start.
            return Ok(());
        }
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.logs[k])
            .with_context(|| format!("{}", self.logs[k].display()))?;
        let foreign = k == 0 && self.foreign;
        let mut cmd = if foreign {
            // A foreign program's own output is its log too (print debugging), and it may
            // start processes of its own: they share its group, which is signalled whole.
            let mut cmd = Command::new(&self.args[0][0]);
            cmd.args(&self.args[0][1..])
                .stdout(log.try_clone().context("controller.stderr.log")?)
                .env("AMB_HIL_LIB_DIR", bin_dir())
                .process_group(0);
            cmd
        } else {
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
            let mut cmd = Command::new(&exe);
            cmd.args(&self.args[k]).stdout(Stdio::null());
            cmd
        };
        cmd.stdin(Stdio::null()).stderr(log);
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
                // A foreign program may never unblock them: it keeps the default dispositions.
                if foreign {
                    return Ok(());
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
        let child = cmd.spawn().with_context(|| {
            format!(
                "starting the {}: {}",
                Self::NAMES[k],
                cmd.get_program().to_string_lossy()
            )
        })?;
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
        let group = self.group(k);
        // `procs[k]` is Some only while its process is not reaped: its pid is still its own.
        if let Some(mut c) = self.procs[k].take() {
            signal(&c, group, libc::SIGKILL);
            let _ = c.wait();
        }
        self.killed[k] = true;
    }
    pub(super) fn terminate(&mut self, p: Process) -> Option<std::process::ExitStatus> {
        let k = Self::idx(p);
        let group = self.group(k);
        signal(self.procs[k].as_ref()?, group, libc::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            if let Some(s) = self.reap(k) {
                return Some(s);
            }
            if Instant::now() > deadline {
                let mut c = self.procs[k].take()?;
                signal(&c, group, libc::SIGKILL);
                return c.wait().ok();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Reap child `k` if it has exited, and return its status. A group it led is SIGKILLed
    /// first, while its pid still names it (what a foreign program started dies with it).
    fn reap(&mut self, k: usize) -> Option<std::process::ExitStatus> {
        let group = self.group(k);
        let c = self.procs[k].as_ref()?;
        if !exited_unreaped(c) {
            return None;
        }
        if group {
            signal(c, true, libc::SIGKILL);
        }
        let mut c = self.procs[k].take()?;
        c.wait().ok()
    }

    /// The controller in messages: the built-in one or the foreign program.
    pub(super) fn controller_name(&self) -> String {
        self.ctl_name.clone()
    }

    /// Whether child `k` leads a process group of its own (a foreign controller).
    fn group(&self, k: usize) -> bool {
        k == 0 && self.foreign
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

    /// Whether `p` has exited (not reaped: [`Children::died`] reaps it).
    pub(super) fn has_exited(&mut self, p: Process) -> bool {
        self.procs[Self::idx(p)]
            .as_ref()
            .is_some_and(exited_unreaped)
    }

    /// A child that exited on its own (not killed by the timeline): its status.
    pub(super) fn died(&mut self, p: Process) -> Option<std::process::ExitStatus> {
        self.reap(Self::idx(p))
    }
}

impl Children {
    /// The controller's sensor timeout in lockstep runs, ms: its configuration's upper bound.
    const LOCKSTEP_SENSOR_TIMEOUT_MS: u32 = 60_000;

    /// The two children of a run of `sc` on `bus` writing into `out` (not started yet): their
    /// command lines from the scenario and the device under test, their stderr logs emptied.
    pub(super) fn for_run(
        sc: &Scenario,
        bus: &BusSpec,
        out: &Path,
        clock: Clock,
        dut: &Dut,
        dut_timeout: Duration,
    ) -> anyhow::Result<Children> {
        let ctl_args = match dut {
            Dut::Builtin => Self::builtin_args(sc, bus, out, clock),
            Dut::External => Vec::new(),
            Dut::Command { .. } => {
                let dir = dut_dir(out);
                std::fs::create_dir_all(&dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
                let abs = std::path::absolute(&dir).unwrap_or(dir);
                // The trajectory the checks judge: what the built-in is configured with for
                // this scenario (the runner never sends HOST_TRAJ).
                let g = sc.trajectory.geometry;
                let ctx = DutContext {
                    bus: bus.to_string(),
                    profile: sc.profile.name().to_string(),
                    out: abs.display().to_string(),
                    clock: clock_name(clock).into(),
                    period_us: format!("{}", (sc.profile.period() * 1e6).round()),
                    seed: sc.seed.to_string(),
                    duration: sc.duration.to_string(),
                    tool_radius_m: g.radius.to_string(),
                    positions: format!("{}", g.n().round()),
                    edges: g.edges.to_string(),
                    angle_offset_rad: sc.trajectory.angle_offset.to_string(),
                };
                dut.argv(&ctx).unwrap_or_default()
            }
        };
        let mut plant_args = Self::plant_args(sc, bus, out, clock);
        if *dut == Dut::External {
            // The plant asks the controller on the bus to answer for as long as the run waits.
            plant_args.extend([
                "--wait-controller".into(),
                dut_timeout.as_secs_f64().to_string(),
            ]);
        }
        if !dut.is_builtin() && clock == Clock::Lockstep {
            plant_args.extend([
                "--lockstep-budget-ms".into(),
                FOREIGN_LOCKSTEP_BUDGET.as_millis().to_string(),
            ]);
        }
        let kids = Children {
            args: [ctl_args, plant_args],
            foreign: matches!(dut, Dut::Command { .. }),
            ctl_name: dut.describe(),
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
        Ok(kids)
    }

    /// The built-in controller's command line for a run of `sc`.
    fn builtin_args(sc: &Scenario, bus: &BusSpec, out: &Path, clock: Clock) -> Vec<String> {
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
        ctl_args
    }

    /// The plant's command line for a run of `sc`.
    fn plant_args(sc: &Scenario, bus: &BusSpec, out: &Path, clock: Clock) -> Vec<String> {
        let mut plant_args: Vec<String> = vec![
            "--bus".into(),
            bus.to_string(),
            "--profile".into(),
            sc.profile.name().to_string(),
            "--clock".into(),
            clock_name(clock).into(),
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
        if let Some(l) = &sc.layout {
            plant_args.extend(["--layout".into(), l.display().to_string()]);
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
        plant_args
    }
}

/// How long, in all, a lockstep plant waits for a foreign controller's missing duty sets
/// before it runs on without waiting (each missing set costs the plant's lockstep timeout):
/// a controller that skips periods cannot stall the run past this.
pub const FOREIGN_LOCKSTEP_BUDGET: Duration = Duration::from_secs(5);

/// The directory of a foreign controller's own files in a run's output directory (`{out}`).
pub fn dut_dir(out: &Path) -> PathBuf {
    out.join("dut")
}

/// A clock as the command lines name it.
fn clock_name(clock: Clock) -> &'static str {
    match clock {
        Clock::Lockstep => "lockstep",
        Clock::Realtime => "realtime",
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        let foreign = self.foreign;
        for (k, c) in self.procs.iter_mut().enumerate() {
            if let Some(mut c) = c.take() {
                signal(&c, k == 0 && foreign, libc::SIGKILL);
                let _ = c.wait();
            }
        }
    }
}

/// Whether a child has exited, without reaping it (`waitid` with `WNOWAIT`): its pid, and
/// the group it leads, stay its own until it is reaped.
fn exited_unreaped(c: &Child) -> bool {
    // SAFETY: waitid(2) on our own child into a zeroed siginfo_t we own; WNOWAIT leaves it
    // waitable, WNOHANG returns at once (si_pid 0 when it has not exited).
    unsafe {
        let mut info: libc::siginfo_t = std::mem::zeroed();
        let r = libc::waitid(
            libc::P_PID,
            c.id() as libc::id_t,
            &mut info,
            libc::WEXITED | libc::WNOHANG | libc::WNOWAIT,
        );
        r == 0 && info.si_pid() != 0
    }
}

/// Send `sig` to a child, or to its whole process group when it leads one (a group outlives
/// its leader: the signal still reaches what it started). Only for a child not reaped yet
/// (`Children::procs` holds no other): a reaped child's pid may be another process's.
fn signal(c: &Child, group: bool, sig: libc::c_int) {
    let pid = c.id() as libc::pid_t;
    // SAFETY: kill(2) on our own child's pid, or on the group it leads (setpgid at its start).
    unsafe {
        libc::kill(if group { -pid } else { pid }, sig);
    }
}

/// How a run ends when one of its children failed: the child (`who`, named as messages name
/// it), its status and its log.
pub(super) fn exited(who: &str, p: Process, status: std::process::ExitStatus) -> String {
    let log = Children::NAMES[Children::idx(p)];
    format!("{who} exited with {status} ({log}.stderr.log)")
}
