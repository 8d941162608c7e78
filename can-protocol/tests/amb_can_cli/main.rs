//! Process tests of every `amb-can` subcommand (issue 16): the built binary on `local:` buses,
//! each answer derived independently of the tool — candump -L lines written out by hand from
//! the cansend input, payload bytes worked out from `amb.dbc`'s bit positions and scaling, the
//! E2E CRC computed here bit by bit, wire bits counted by hand from ISO 11898-1's frame layout
//! — and bad input of every kind (non-zero exit, one error line naming the bad thing, no panic).
//!
//! Peers are awaited through their `--ready-file`, never by sleeping; every process runs under
//! a deadline, so a hang fails the test instead of stalling the suite. Each test has its own
//! `XDG_RUNTIME_DIR` and bus name (test tag + pid), so the tests run in parallel.

use std::cell::Cell;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use can_protocol::bus::shm::ShmBus;
use can_protocol::bus::{BusItem, BusOptions};
use can_protocol::frame::{CanFrame, CanId};

mod decode;
mod dump;
mod echo_bits;

// The helpers each section defines, for the others.
#[allow(unused_imports)]
use {decode::*, dump::*, echo_bits::*, play::*, send::*, signal::*};
mod play;
mod send;
mod signal;

/// Longest any one process may take (generous: the tests must hold on a loaded machine).
const DEADLINE: Duration = Duration::from_secs(120);
/// Safety net for listening dumps: they stop after this long without a frame.
const DUMP_IDLE: &str = "60";

fn now_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02X}")).collect()
}

/// CRC-8/SAE-J1850 bit by bit (poly 0x1D, init 0xFF, xor-out 0xFF, MSB first), written here
/// from the published parameters rather than taken from `e2e.rs`.
fn crc8_j1850(bytes: &[u8]) -> u8 {
    let mut c: u8 = 0xFF;
    for &b in bytes {
        c ^= b;
        for _ in 0..8 {
            c = if c & 0x80 != 0 {
                (c << 1) ^ 0x1D
            } else {
                c << 1
            };
        }
    }
    c ^ 0xFF
}

/// Fill byte 0 of a bench payload with its E2E CRC (docs/architecture.md §4.3): over the data id
/// (`0x1000 + CAN id`, low byte first) and every payload byte but byte 0.
fn with_e2e_crc(can_id: u16, mut payload: Vec<u8>) -> Vec<u8> {
    let id = 0x1000 + can_id;
    let mut msg = vec![(id & 0xFF) as u8, (id >> 8) as u8];
    msg.extend_from_slice(&payload[1..]);
    payload[0] = crc8_j1850(&msg);
    payload
}

/// CRC-15/CAN over a bit string (poly 0x4599, init 0), one bit at a time.
fn crc15(bits: &[bool]) -> u16 {
    let mut crc: u16 = 0;
    for &b in bits {
        let top = crc & 0x4000 != 0;
        crc = (crc << 1) & 0x7FFF;
        if top ^ b {
            crc ^= 0x4599;
        }
    }
    crc
}

fn bits_of(text: &str) -> Vec<bool> {
    text.bytes()
        .filter(|c| *c == b'0' || *c == b'1')
        .map(|c| c == b'1')
        .collect()
}

/// A spawned `amb-can`, killed if the test ends before it does.
struct Peer {
    child: Option<Child>,
}

impl Peer {
    fn pid(&self) -> u32 {
        self.child.as_ref().unwrap().id()
    }

    /// Wait for it to exit (within [`DEADLINE`]) and collect its output.
    fn finish(mut self) -> Output {
        collect(self.child.take().unwrap(), "peer")
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        if let Some(c) = &mut self.child {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Wait for a child with piped stdout/stderr to exit, reading both meanwhile; kill it and fail
/// when it outlives [`DEADLINE`].
fn collect(mut child: Child, what: &str) -> Output {
    fn reader(mut r: impl Read + Send + 'static) -> std::thread::JoinHandle<Vec<u8>> {
        std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = r.read_to_end(&mut v);
            v
        })
    }
    let out = reader(child.stdout.take().unwrap());
    let err = reader(child.stderr.take().unwrap());
    let deadline = Instant::now() + DEADLINE;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} did not exit within {DEADLINE:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    Output {
        status,
        stdout: out.join().unwrap(),
        stderr: err.join().unwrap(),
    }
}

/// One test's private world: an `XDG_RUNTIME_DIR` and a bus name of its own.
struct Bench {
    xdg: PathBuf,
    bus: String,
    spec: String,
    files: Cell<u32>,
}

impl Bench {
    fn new(tag: &str) -> Bench {
        Self::on("local", tag)
    }

    /// A bench on the given local transport (`local` or `local-sock`).
    fn on(scheme: &str, tag: &str) -> Bench {
        let pid = std::process::id();
        let xdg = std::env::temp_dir().join(format!("amb-cli-{tag}-{pid}"));
        let _ = std::fs::remove_dir_all(&xdg);
        std::fs::create_dir_all(&xdg).unwrap();
        Bench {
            xdg,
            bus: format!("{tag}-{pid}"),
            spec: format!("{scheme}:{tag}-{pid}"),
            files: Cell::new(0),
        }
    }

    /// `local:NAME` (or `local-sock:NAME`) of this test's bus.
    fn spec(&self) -> &str {
        &self.spec
    }

    fn cmd(&self) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_amb-can"));
        c.env("XDG_RUNTIME_DIR", &self.xdg)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        c
    }

    /// Run `amb-can ARGS` to its end.
    fn run<S: AsRef<std::ffi::OsStr>>(&self, args: &[S]) -> Output {
        let child = self.cmd().args(args).spawn().expect("amb-can binary");
        collect(child, "amb-can")
    }

    /// A fresh path in the test's directory.
    fn path(&self, name: &str) -> PathBuf {
        let n = self.files.get();
        self.files.set(n + 1);
        self.xdg.join(format!("{n}-{name}"))
    }

    fn file(&self, name: &str, text: &str) -> PathBuf {
        let p = self.path(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    /// Start `amb-can SUBCOMMAND BUS ARGS --ready-file F` and return once F exists.
    fn peer(&self, sub: &str, args: &[&str]) -> Peer {
        let ready = self.path("ready");
        let child = self
            .cmd()
            .arg(sub)
            .arg(self.spec())
            .args(args)
            .arg("--ready-file")
            .arg(&ready)
            .spawn()
            .expect("amb-can binary");
        let mut peer = Peer { child: Some(child) };
        let deadline = Instant::now() + DEADLINE;
        while !ready.exists() {
            if let Some(st) = peer.child.as_mut().unwrap().try_wait().unwrap() {
                let out = collect(peer.child.take().unwrap(), sub);
                panic!(
                    "amb-can {sub} exited ({st}) before it was ready: {}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            assert!(Instant::now() < deadline, "amb-can {sub} never got ready");
            std::thread::sleep(Duration::from_millis(2));
        }
        peer
    }

    /// A listening `amb-can dump` that stops after `n` frames.
    fn dump(&self, n: usize) -> Peer {
        self.peer("dump", &["-n", &n.to_string(), "--idle-timeout", DUMP_IDLE])
    }

    /// This test's bus as an in-process node (the `local:` base the children use).
    fn node(&self) -> ShmBus {
        ShmBus::open_in(&self.xdg.join("amb-hil"), &self.bus, BusOptions::default()).unwrap()
    }
}

impl Drop for Bench {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.xdg);
    }
}

/// One line of a dump: `(SECONDS.MICROS) IFACE FRAME`.
#[derive(Debug)]
struct DumpLine {
    ts_us: u64,
    iface: String,
    frame: String,
}

fn dump_lines(out: &Output) -> Vec<DumpLine> {
    assert!(
        out.status.success(),
        "dump failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone())
        .unwrap()
        .lines()
        .map(|l| {
            let (ts, rest) = l
                .strip_prefix('(')
                .and_then(|r| r.split_once(") "))
                .unwrap_or_else(|| panic!("not a candump -L line: {l}"));
            let (s, us) = ts.split_once('.').unwrap();
            assert_eq!(us.len(), 6, "{l}");
            let (iface, frame) = rest.split_once(' ').unwrap();
            assert!(!frame.contains(' '), "{l}");
            DumpLine {
                ts_us: s.parse::<u64>().unwrap() * 1_000_000 + us.parse::<u64>().unwrap(),
                iface: iface.to_string(),
                frame: frame.to_string(),
            }
        })
        .collect()
}

/// The frames of a dump, checked to be on `bus` and stamped within `[from_us, to_us]`.
fn dumped_frames(out: &Output, bus: &str, from_us: u64, to_us: u64) -> Vec<String> {
    dump_lines(out)
        .into_iter()
        .map(|l| {
            assert_eq!(l.iface, bus, "{l:?}");
            assert!(
                (from_us..=to_us).contains(&l.ts_us),
                "{l:?} stamped outside the send window {from_us}..={to_us}"
            );
            l.frame
        })
        .collect()
}

/// A failed run: non-zero status, no panic, and exactly one `error:` line, containing each of
/// `names`. Runtime errors (status 1) print that line only. clap's usage errors (status 2)
/// follow it with clap's hint lines (`Usage: …`, `tip: …`, `For more information …`), and a
/// missing argument is named on the indented line after "the following required arguments
/// were not provided:" — clap's format, accepted here as the error's continuation.
fn assert_error(out: &Output, names: &[&str], what: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{what}: exited 0; stderr {err:?}");
    assert!(!err.contains("panicked"), "{what}: panicked: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    let errors = lines.iter().filter(|l| l.starts_with("error: ")).count();
    assert_eq!(errors, 1, "{what}: one error line, got {err:?}");
    assert!(lines[0].starts_with("error: "), "{what}: {err:?}");
    let code = out.status.code();
    // The message: the error line and, for clap, the indented argument names after it.
    let cont = lines[1..]
        .iter()
        .take_while(|l| code == Some(2) && l.starts_with("  <"))
        .count();
    let message = lines[..=cont].join(" ");
    for n in names {
        assert!(message.contains(n), "{what}: {message:?} should name {n:?}");
    }
    let rest = &lines[1 + cont..];
    match code {
        Some(1) => assert!(rest.is_empty(), "{what}: more than one line: {err:?}"),
        Some(2) => {
            for l in rest {
                let l = l.trim_start();
                assert!(
                    l.starts_with("Usage:")
                        || l.starts_with("tip:")
                        || l.starts_with("For more information"),
                    "{what}: unexpected line {l:?} in {err:?}"
                );
            }
        }
        c => panic!("{what}: exit status {c:?} (1 or 2 expected): {err:?}"),
    }
}

fn stdout_of(out: &Output) -> String {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// SIGSTOP a child of ours and wait until the kernel shows it stopped.
fn stop(pid: u32) {
    // SAFETY: kill(2) on the pid of a child this test spawned and still owns.
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, libc::SIGSTOP) }, 0);
    let deadline = Instant::now() + DEADLINE;
    loop {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
        let state = stat.rsplit_once(") ").unwrap().1.chars().next();
        if state == Some('T') {
            return;
        }
        assert!(Instant::now() < deadline, "{pid} never stopped");
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn resume(pid: u32) {
    // SAFETY: as in `stop`.
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, libc::SIGCONT) }, 0);
}

// ---------------------------------------------------------------------------------------------
// The tool itself

#[test]
fn help_lists_exactly_the_tested_subcommands() {
    // A new subcommand fails here until it has tests in this file.
    let b = Bench::new("help");
    let help = stdout_of(&b.run(&["--help"]));
    let cmds: Vec<&str> = help
        .lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .map(|l| l.split_whitespace().next().unwrap())
        .collect();
    assert_eq!(
        cmds,
        ["dump", "send", "signal", "play", "decode", "echo", "bits", "help"]
    );
    assert_eq!(
        stdout_of(&b.run(&["--version"])).trim(),
        format!("amb-can {}", env!("CARGO_PKG_VERSION"))
    );
    assert_error(&b.run(&["bogus"]), &["bogus"], "unknown subcommand");
    // No subcommand: clap prints the help to stderr, status 2.
    let none = b.run::<&str>(&[]);
    assert_eq!(none.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&none.stderr).contains("Usage: amb-can <COMMAND>"));
}
