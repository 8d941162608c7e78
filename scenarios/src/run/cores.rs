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
//! One placed run at a time on the machine: a run places its processes only while it holds an
//! exclusive `flock` on [`claim_path`] (every user's runs share it: crowding is the machine's);
//! a second run started meanwhile (another terminal, another user, a test beside it) is left to
//! the scheduler, as it would crowd the first run's cores.

use can_protocol::rt;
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
/// up (at two looks in a row). The kernel reports the cores' time and each process's apart, in
/// clock ticks (`USER_HZ`, 100 a second), so a placed run alone here reads from −15 to +20 % at
/// a look of 200 ms (three paper runs of 30 s simulated); one busy process beside it takes
/// 88–91 %.
const FOREIGN_LIMIT: f64 = 0.4;

/// The claim's file: `AMB_HIL_PLACED_LOCK` when set (the tests give each placed run its own),
/// else `amb-hil-placed.lock` in `/dev/shm` (or the temporary directory), the same for every
/// user of the machine.
fn claim_path() -> std::path::PathBuf {
    if let Some(p) = std::env::var_os("AMB_HIL_PLACED_LOCK").filter(|p| !p.is_empty()) {
        return p.into();
    }
    let dir = std::path::Path::new("/dev/shm");
    let dir = if dir.is_dir() {
        dir.to_path_buf()
    } else {
        std::env::temp_dir()
    };
    dir.join("amb-hil-placed.lock")
}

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
    /// The claim ([`claim_path`]), locked while this run is placed.
    _claim: std::fs::File,
    /// What the looks at the cores found so far.
    watch: Watch,
}

impl Layout {
    /// The layout of a run whose processes may use exactly two cores, set up on the calling
    /// thread (the recorder's): it is put on the shared core now, before the recording and the
    /// children start, so that the recording's threads and the children inherit that core.
    /// `None` on any other number of cores (with one there is nothing to place, with three or
    /// more each process has a core of its own), while another run is placed, when the
    /// cores cannot be watched (`/proc/stat`), or when the system refuses.
    pub(super) fn take() -> Option<Layout> {
        let before = rt::allowed_core_list();
        let &[plant, shared] = before.as_slice() else {
            return None;
        };
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        if Look::take(&before, &[]).is_none() || hz <= 0.0 {
            tracing::warn!("the run's processes are left to the scheduler: /proc/stat says nothing of cores {plant} and {shared}");
            return None;
        }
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
            watch: Watch {
                hz,
                last: None,
                crowded: 0,
            },
        })
    }

    /// Look at the two cores (`pids`: every process of the run, the runner's own included):
    /// the share of a core that other processes took since the last look, once it has been
    /// over [`FOREIGN_LIMIT`] at two looks in a row (then the layout should be given up). The
    /// first look, and one after a process started or ended, only sets the next one's start.
    pub(super) fn watch(&mut self, pids: &[u32]) -> Option<f64> {
        let now = Look::take(&[self.plant, self.shared], pids)?;
        self.watch.judge(now)
    }

    /// Give the layout up: every process of the run (`pids`) may run on both cores again.
    pub(super) fn give_up(&self, pids: &[u32]) {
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

    /// Put a child just started (on the shared core, as it inherits the recorder's) where it
    /// belongs: the plant on its own core, a controller (started again by the timeline) on
    /// the plant's while a batch is recorded.
    pub(super) fn place_child(&self, pid: u32, plant: bool) -> std::io::Result<()> {
        if plant || self.in_batch {
            rt::set_process_affinity(pid, &[self.plant])?;
        }
        Ok(())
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

/// The looks at a layout's cores so far.
struct Watch {
    /// Clock ticks per second of `/proc`'s CPU times.
    hz: f64,
    /// The last look.
    last: Option<Look>,
    /// Looks in a row that found other processes over [`FOREIGN_LIMIT`].
    crowded: u32,
}

impl Watch {
    /// Take a look in: the share of a core that other processes took since the last one, once
    /// it has been over [`FOREIGN_LIMIT`] at two looks in a row.
    fn judge(&mut self, now: Look) -> Option<f64> {
        let last = self.last.replace(now.clone());
        let Some(share) = last.and_then(|last| now.foreign_since(&last, self.hz)) else {
            self.crowded = 0;
            return None;
        };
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
    /// Read the cores' and the processes' ticks now; `None` when `/proc/stat` says nothing of
    /// a core.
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

    /// The share of a core that other processes took between `last` and this look: the
    /// cores' busy ticks less ours, over the ticks that passed (`hz` a second). `None` when a
    /// process started or ended between the two (its ticks would count on one side only).
    fn foreign_since(&self, last: &Look, hz: f64) -> Option<f64> {
        if !last
            .ours
            .iter()
            .map(|o| o.0)
            .eq(self.ours.iter().map(|o| o.0))
        {
            return None;
        }
        let ticks = (self.at - last.at).as_secs_f64() * hz;
        let ours: u64 = self
            .ours
            .iter()
            .zip(&last.ours)
            .map(|(n, l)| n.1.saturating_sub(l.1))
            .sum();
        let foreign = self.busy.saturating_sub(last.busy) as f64 - ours as f64;
        Some(foreign / ticks.max(1.0))
    }
}

/// The exclusive lock on [`claim_path`], unless another run holds it. The kernel drops it with
/// its holder, even one killed by SIGKILL. The file is made readable by every user (a lock
/// needs no more), and a symbolic link in its place is not followed.
fn claim() -> Option<std::fs::File> {
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    let path = claim_path();
    let left = |why: String| {
        tracing::warn!(
            "the run's processes are left to the scheduler: the claim on the cores, {}: {why}",
            path.display()
        );
        None
    };
    let f = match std::fs::OpenOptions::new()
        .read(true)
        .create(true)
        .truncate(false)
        .write(true)
        .custom_flags(libc::O_NOFOLLOW)
        .mode(0o644)
        .open(&path)
        .or_else(|_| {
            // Another user's file: readable is enough for a lock.
            std::fs::OpenOptions::new()
                .read(true)
                .custom_flags(libc::O_NOFOLLOW)
                .open(&path)
        }) {
        Ok(f) => f,
        Err(e) => return left(e.to_string()),
    };
    match f.metadata() {
        Ok(md) if !md.is_file() => return left("not a regular file".into()),
        Ok(md) if md.permissions().mode() & 0o044 != 0o044 => {
            let _ = f.set_permissions(std::fs::Permissions::from_mode(0o644));
        }
        Ok(_) => {}
        Err(e) => return left(e.to_string()),
    }
    match super::claim::lock_exclusive(&f) {
        Ok(true) => Some(f),
        Ok(false) => {
            tracing::info!(
                "another run's processes are placed on this machine's cores ({} is locked): \
                 this run's are left to the scheduler",
                path.display()
            );
            None
        }
        Err(e) => left(e.to_string()),
    }
}

impl Drop for Layout {
    fn drop(&mut self) {
        let _ = rt::set_affinity(self.tid, &self.before);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A look `ms` after `t0`: the two cores' busy ticks and each process's.
    fn look(t0: std::time::Instant, ms: u64, busy: u64, ours: &[(u32, u64)]) -> Look {
        Look {
            at: t0 + Duration::from_millis(ms),
            busy,
            ours: ours.to_vec(),
        }
    }

    #[test]
    fn the_watch_gives_up_at_the_second_crowded_look_in_a_row() {
        let t0 = std::time::Instant::now();
        let mut w = Watch {
            hz: 100.0,
            last: None,
            crowded: 0,
        };
        // 200 ms at 100 ticks a second: 20 ticks pass on each core. The first look only starts.
        assert_eq!(w.judge(look(t0, 0, 1000, &[(1, 100), (2, 50)])), None);
        // The cores busy 30 ticks, ours 24 of them: others 6 ticks = 30 % of a core.
        assert_eq!(w.judge(look(t0, 200, 1030, &[(1, 116), (2, 58)])), None);
        assert_eq!(w.crowded, 0);
        // Others 10 of 20 ticks: 50 %, once (not yet), then again (give up, with the share).
        assert_eq!(w.judge(look(t0, 400, 1060, &[(1, 130), (2, 64)])), None);
        assert_eq!(w.crowded, 1);
        let share = w.judge(look(t0, 600, 1090, &[(1, 144), (2, 70)])).unwrap();
        assert!((share - 0.5).abs() < 1e-9, "{share}");
        // Counting afresh (as a new layout would): a crowded look, then one under the limit,
        // and the count starts again.
        w.crowded = 0;
        assert_eq!(w.judge(look(t0, 800, 1120, &[(1, 158), (2, 76)])), None);
        assert_eq!(w.judge(look(t0, 1000, 1140, &[(1, 176), (2, 78)])), None);
        assert_eq!(w.crowded, 0);
        // Ours above the cores' count (the kernel's ticks are sampled): a negative share, not
        // crowded.
        assert_eq!(w.judge(look(t0, 1200, 1150, &[(1, 190), (2, 80)])), None);
        assert_eq!(w.crowded, 0);
        // A process gone between two looks (its ticks vanish from ours): that look only
        // starts the next window, however busy the cores.
        assert_eq!(w.judge(look(t0, 1400, 1190, &[(1, 204)])), None);
        assert_eq!(w.judge(look(t0, 1600, 1230, &[(1, 210)])), None);
        assert_eq!(w.crowded, 1);
    }
}
