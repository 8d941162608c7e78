//! Where a lockstep run's three processes run on a machine of two cores ([`Layout`]).
//!
//! Plant and controller hand each period to each other, and the recorder takes every frame.
//! Left to the scheduler, three busy processes on two cores keep two of them on one core most of
//! the time: the pair then hands over by a context switch (1.5–2.8 µs here) instead of across
//! cores (under 0.1 µs), and the recorder's work lands on whichever of them shares its core.
//!
//! The layout places them instead: the plant on one core, the controller and the recorder on
//! the other. The recorder sleeps between batches ([`BATCH_GAP`]); while it sleeps the pair has
//! a core each. When it wakes to a batch, the controller joins the plant's core until the batch
//! is recorded: the pair alternates there, and the recorder works through the batch on a core
//! of its own, without yielding to anybody. docs/architecture.md §5 and the README ("How fast
//! lockstep runs here") have the figures.
//!
//! A placed process cannot move away from a busy core, and a spinning one that yields hands
//! its core to any other busy process for a whole scheduler slice: with one `yes` beside it,
//! a placed paper run went at 0.1–0.2× real time where the scheduler's layout kept 6–10×. So
//! the runner watches the two cores ([`Layout::watch`]): when other processes take more than
//! [`FOREIGN_LIMIT`] of a core over two looks in a row, it gives the layout up for the rest
//! of the run and leaves every process to the scheduler again.
//!
//! One placed run at a time per user: a run places its processes only while it holds an
//! exclusive `flock` on `placed.lock` in the local buses' directory; a second run started
//! meanwhile (another terminal, a test beside it) is left to the scheduler, as it would crowd
//! the first run's cores.

use can_protocol::rt;
use std::os::fd::AsRawFd;
use std::time::Duration;

/// How long the recorder sleeps once it has recorded everything, under a [`Layout`]. It must
/// stay well under the wall time of the runner's pace (the plant runs at most 200 ms of
/// simulated time ahead of the runner: 10 ms of wall time at 20× real time), or the plant waits.
/// The paper scenario, 8 interleaved rounds on the 2-core VM (2026-12-24): 1 ms median 17.4×,
/// 2 ms 18.1×, 4 ms 17.5× (the scheduler's layout 15.05× in the same rounds).
pub(super) const BATCH_GAP: Duration = Duration::from_millis(2);

/// How often the runner looks at what runs on the two cores besides the run.
pub(super) const WATCH_EVERY: Duration = Duration::from_millis(200);

/// The share of one core that other processes may take over a look before the layout is given
/// up (at two looks in a row). The kernel counts the cores' time in ticks of 10 ms, each
/// process's apart, so a placed run alone here reads from −15 to +20 % at a look of 200 ms
/// (three paper runs of 30 s simulated); one busy process beside it takes 88–91 %.
const FOREIGN_LIMIT: f64 = 0.4;

/// The cores of a lockstep run's processes on a machine of two (see the module's text).
pub(super) struct Layout {
    /// The plant's core.
    plant: usize,
    /// The controller's and the recorder's core.
    shared: usize,
    /// The recorder's thread, and the cores it had before (given back when the run ends: the
    /// thread runs the next scenario of a catalog).
    tid: libc::pid_t,
    before: Vec<usize>,
    /// The controller is on the plant's core (a batch is being recorded).
    in_batch: bool,
    /// `placed.lock`, locked while this run is placed (closed last: see Drop).
    _claim: std::fs::File,
    /// The last look at the cores: when, their busy ticks, and each of our processes' ticks.
    last_look: Option<Look>,
    /// Looks in a row that found other processes over [`FOREIGN_LIMIT`].
    crowded: u32,
}

impl Layout {
    /// The layout of a run whose processes may use exactly two cores, set up on the calling
    /// thread (the recorder's): it is put on the shared core now, before the recording and the
    /// children start, so that the recording's threads and the children inherit that core.
    /// `None` on any other number of cores (with one there is nothing to place, with three or
    /// more each process has a core of its own), while another run of this user is placed,
    /// or when the system refuses.
    pub(super) fn take() -> Option<Layout> {
        let before = rt::allowed_core_list();
        let &[plant, shared] = before.as_slice() else {
            return None;
        };
        let claim = claim()?;
        if let Err(e) = rt::set_affinity(0, &[shared]) {
            tracing::warn!("the run's processes are left to the scheduler: core {shared}: {e}");
            return None;
        }
        Some(Layout {
            plant,
            shared,
            tid: rt::thread_id(),
            before,
            in_batch: false,
            _claim: claim,
            last_look: None,
            crowded: 0,
        })
    }

    /// Look at the two cores (`pids`: every process of the run, the runner's own included):
    /// the share of a core that other processes took since the last look, once it has been
    /// over [`FOREIGN_LIMIT`] at two looks in a row (then the layout should be given up). The
    /// first look, and one after a process started or ended, only sets the next one's start.
    pub(super) fn watch(&mut self, pids: &[u32]) -> Option<f64> {
        let now = Look::take(&[self.plant, self.shared], pids)?;
        let last = self.last_look.replace(now.clone())?;
        let same = last
            .ours
            .iter()
            .map(|o| o.0)
            .eq(now.ours.iter().map(|o| o.0));
        if !same {
            self.crowded = 0;
            return None;
        }
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        let ticks = (now.at - last.at).as_secs_f64() * hz;
        let ours: u64 = now
            .ours
            .iter()
            .zip(&last.ours)
            .map(|(n, l)| n.1.saturating_sub(l.1))
            .sum();
        let foreign = now.busy.saturating_sub(last.busy) as f64 - ours as f64;
        let share = foreign / ticks.max(1.0);
        tracing::debug!(
            "other processes on the run's cores: {:.0} % of a core",
            100.0 * share
        );
        self.crowded = if share > FOREIGN_LIMIT {
            self.crowded + 1
        } else {
            0
        };
        (self.crowded >= 2).then_some(share)
    }

    /// Give the layout up: every process of the run (`pids`) may run on both cores again.
    pub(super) fn give_up(&mut self, pids: &[u32]) {
        for &p in pids {
            let _ = rt::set_process_affinity(p, &self.before);
        }
    }

    /// The layout in words, for `metrics.json` and the summary.
    pub(super) fn describe(&self) -> String {
        format!(
            "plant on core {}, controller and recorder on core {} (the controller on core {} \
             while the recorder works through a batch)",
            self.plant, self.shared, self.plant
        )
    }

    /// Put the plant, just started (on the shared core, like every child), on its own.
    pub(super) fn place_plant(&self, pid: u32) {
        if let Err(e) = rt::set_process_affinity(pid, &[self.plant]) {
            tracing::warn!("the plant stays on core {}: {e}", self.shared);
        }
    }

    /// A batch begins: the controller (process `pid`) joins the plant's core.
    pub(super) fn batch_begins(&mut self, controller: Option<u32>) {
        if !self.in_batch {
            self.in_batch = true;
            Self::move_to(controller, self.plant);
        }
    }

    /// The batch is recorded: the controller goes back to the shared core.
    pub(super) fn batch_ends(&mut self, controller: Option<u32>) {
        if self.in_batch {
            self.in_batch = false;
            Self::move_to(controller, self.shared);
        }
    }

    fn move_to(pid: Option<u32>, core: usize) {
        if let Some(pid) = pid {
            // A controller that exited (the timeline killed it) has no threads to move: not
            // an error.
            let _ = rt::set_process_affinity(pid, &[core]);
        }
    }
}

/// What [`Layout::watch`] reads at a look.
#[derive(Clone)]
struct Look {
    at: std::time::Instant,
    /// The two cores' busy ticks (`speed::busy_ticks`).
    busy: u64,
    /// Each of our processes that is still there, with its ticks (`speed::process_ticks`).
    ours: Vec<(u32, u64)>,
}

impl Look {
    fn take(cores: &[usize], pids: &[u32]) -> Option<Look> {
        let at = std::time::Instant::now();
        let stat = std::fs::read_to_string("/proc/stat").ok()?;
        let busy = crate::speed::busy_ticks(&stat, cores)?;
        let ours = pids
            .iter()
            .filter_map(|&p| crate::speed::process_ticks(p).map(|t| (p, t)))
            .collect();
        Some(Look { at, busy, ours })
    }
}

/// The exclusive lock on `placed.lock`, unless another run holds it. The kernel drops it with
/// its holder, even one killed by SIGKILL.
fn claim() -> Option<std::fs::File> {
    let path = can_protocol::bus::local::base_dir().join("placed.lock");
    let f = match std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
    {
        Ok(f) => f,
        Err(e) => {
            tracing::warn!(
                "the run's processes are left to the scheduler: {}: {e}",
                path.display()
            );
            return None;
        }
    };
    // SAFETY: flock on a descriptor this function owns; no memory is passed.
    (unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0).then_some(f)
}

impl Drop for Layout {
    fn drop(&mut self) {
        let _ = rt::set_affinity(self.tid, &self.before);
    }
}
