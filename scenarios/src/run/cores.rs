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
        })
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
