//! What every amb-hil process shell shares: logging to stderr and a clean stop on
//! SIGINT/SIGTERM (checked between periods, so logs and reports are always complete).

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Install SIGINT and SIGTERM handlers that request a clean stop.
pub fn install_stop_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe; the signal
    // set is initialised before use.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        // A runner starts its children with both blocked (so a stop during their start is
        // not lost to the default action): now they can be taken.
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
    }
}

/// True once a stop was requested (by a signal or [`request_stop`]).
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Request a stop from inside the process.
pub fn request_stop() {
    STOP.store(true, Ordering::SeqCst);
}

/// Log with `tracing` to stderr; `RUST_LOG` filters (default `info`).
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Run a binary's body and turn its error into the process's exit: `error: {err:#}` (the
/// anyhow context chain on one line) on stderr and status 1. Use as
/// `fn main() -> ExitCode { shell::run_main(try_main) }` instead of `fn main() -> Result`: that
/// prints the error's `Debug` form, which appends the captured backtrace whenever
/// `RUST_BACKTRACE` is set — twenty frames of noise for a user error such as a missing file.
/// Backtraces stay for bugs: a panic still prints one.
pub fn run_main(body: impl FnOnce() -> anyhow::Result<()>) -> std::process::ExitCode {
    quiet_broken_pipe();
    match body() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// A closed standard output (`hil list | head -1`) ends the program quietly with the status a
/// shell shows for a C tool killed by SIGPIPE (141), instead of a panic and a backtrace. Rust
/// ignores SIGPIPE so that a write to a dead socket is an error, not death; `println!` then
/// panics on the broken pipe, and this hook turns exactly that panic into the exit. (Child
/// processes die with the runner: `PR_SET_PDEATHSIG`, docs/architecture.md §7.2.)
fn quiet_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let msg = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.starts_with("failed printing to stdout") && msg.contains("Broken pipe") {
            std::process::exit(141);
        }
        default(info);
    }));
}

/// Cases per property of the fuzz harnesses (the `proptest` properties of can-protocol and the
/// loaders): `PROPTEST_CASES` (the README's long run sets 10⁶), else 10⁴. Prints the count on
/// stderr, so a run with `--nocapture` shows how many cases each property ran.
pub fn fuzz_cases() -> u32 {
    let n = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000);
    eprintln!("fuzz: {n} cases per property");
    n
}

/// A timeout in seconds: finite, positive and no longer than a year (what a `Duration` holds
/// comfortably).
pub fn positive_seconds(s: &str) -> Result<f64, crate::error::BadValue> {
    seconds_in(s, 0.0, false, 3.2e7)
}

/// A number of seconds in `(lo, hi]` (`lo_closed`: `[lo, hi]`).
pub fn seconds_in(
    s: &str,
    lo: f64,
    lo_closed: bool,
    hi: f64,
) -> Result<f64, crate::error::BadValue> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (v > lo || (lo_closed && v == lo)) && v <= hi => Ok(v),
        _ => Err(crate::error::BadValue::new(
            "seconds",
            s,
            format!(
                "not a number in {}{lo}, {hi}]",
                if lo_closed { "[" } else { "(" }
            ),
        )),
    }
}
