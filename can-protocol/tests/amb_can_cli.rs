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

// ---------------------------------------------------------------------------------------------
// dump

/// A path as a command-line argument (test paths are UTF-8).
fn arg(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn dump_stops_after_n_frames_or_when_idle() {
    let b = Bench::new("dumpn");
    let dump = b.dump(2);
    let t0 = now_us();
    let sent = b.run(&["send", b.spec(), "123#01", "123#02", "123#03"]);
    assert!(sent.status.success(), "{sent:?}");
    let t1 = now_us();
    // -n 2: the first two frames, then it exits by itself (status 0).
    assert_eq!(
        dumped_frames(&dump.finish(), &b.bus, t0, t1),
        ["123#01", "123#02"]
    );

    // --idle-timeout on a quiet bus: no output, status 0.
    let quiet = b.peer("dump", &["--idle-timeout", "0.2"]).finish();
    assert!(quiet.status.success(), "{quiet:?}");
    assert!(
        quiet.stdout.is_empty() && quiet.stderr.is_empty(),
        "{quiet:?}"
    );
}

#[test]
fn dump_rejects_bad_input() {
    let b = Bench::new("dumpbad");
    for (bus, names) in [
        ("tcp:x", &["tcp:x", "unknown transport"][..]),
        ("vcan0", &["vcan0"][..]),
        ("local:a/b", &["local:a/b"][..]),
        ("local:", &["local:"][..]),
        // A SocketCAN interface that does not exist: a runtime error naming it (the reason
        // depends on the host: no such device, or no CAN support at all).
        ("socketcan:ambnosuch0", &["socketcan:ambnosuch0"][..]),
    ] {
        assert_error(&b.run(&["dump", bus, "--idle-timeout", "1"]), names, bus);
    }
    let missing = b.xdg.join("no-such-dir").join("ready");
    assert_error(
        &b.run(&[
            "dump",
            b.spec(),
            "--idle-timeout",
            "1",
            "--ready-file",
            arg(&missing),
        ]),
        &[arg(&missing)],
        "ready file in a missing directory",
    );
    assert_error(
        &b.run(&["dump", b.spec(), "--idle-timeout", "soon"]),
        &["soon", "--idle-timeout"],
        "idle timeout not a number",
    );
    assert_error(
        &b.run(&["dump", b.spec(), "-n", "x3"]),
        &["x3"],
        "bad count",
    );
}

#[test]
fn dump_rejects_a_bad_idle_timeout_without_panicking() {
    let b = Bench::new("dumpidle");
    for t in ["--idle-timeout=-1", "--idle-timeout=nan"] {
        assert_error(&b.run(&["dump", b.spec(), t]), &["idle"], t);
    }
}

// ---------------------------------------------------------------------------------------------
// send

#[test]
fn send_prints_on_a_dump_as_candump_l_lines() {
    // cansend syntax (can-utils cansend.c usage text): `<can_id>#{data}`, `<can_id>#R{len}`,
    // `<can_id>##<flags>{data}`; the id has 3 (SFF) or 8 (EFF) hex digits — 8 digits mean a
    // 29-bit id even when the value is small; data is hex, optionally with '.' between bytes;
    // the FD flags digit is canfd_frame.flags (BRS 1, ESI 2). The first seven inputs are
    // cansend's own usage examples. candump -L prints the id as %03X / %08X, the data as
    // upper-case hex without separators, a remote frame as R plus its length digit when
    // non-zero, and an FD frame as `##` plus the flags digit: the kernel (Linux ≥ 6.0) sets
    // CANFD_FDF (4) on every FD frame it delivers, so `##1` comes out as `##5`
    // (docs/architecture.md §3.3).
    let seq64: Vec<u8> = (0..64).collect();
    let cases: Vec<(String, String)> = [
        ("5A1#11.2233.44556677.88", "5A1#1122334455667788"),
        ("123#DEADBEEF", "123#DEADBEEF"),
        ("5AA#", "5AA#"),
        ("123##1", "123##5"),
        ("213##311", "213##711"),
        ("1F334455#1122334455667788", "1F334455#1122334455667788"),
        ("123#R", "123#R"),
        ("1f334455#deadbeef", "1F334455#DEADBEEF"),
        ("00000123#", "00000123#"),
        ("00000123#R3", "00000123#R3"),
        ("7FF#R8", "7FF#R8"),
        ("000#00", "000#00"),
        ("123##0AABB", "123##4AABB"),
        ("1FFFFFFF##2", "1FFFFFFF##6"),
    ]
    .iter()
    .map(|(a, b)| (a.to_string(), b.to_string()))
    .chain([
        (
            format!("120##1{}", "AA".repeat(32)),
            format!("120##5{}", "AA".repeat(32)),
        ),
        (
            format!("7FF##1{}", hex(&seq64).to_lowercase()),
            format!("7FF##5{}", hex(&seq64)),
        ),
    ])
    .collect();
    let b = Bench::new("send");
    let dump = b.dump(cases.len() + 2);
    let t0 = now_us();
    // All but two in one call (sent in order), then one call per frame.
    let (many, single) = cases.split_at(cases.len() - 2);
    let mut args = vec!["send", b.spec()];
    args.extend(many.iter().map(|(i, _)| i.as_str()));
    assert!(b.run(&args).status.success());
    for (i, _) in single {
        assert!(b.run(&["send", b.spec(), i]).status.success());
    }
    // Two frames of the same id in one call keep their order too.
    assert!(b
        .run(&["send", b.spec(), "321#01", "321#02"])
        .status
        .success());
    let t1 = now_us();
    let got = dumped_frames(&dump.finish(), &b.bus, t0, t1);
    let mut want: Vec<&str> = cases.iter().map(|(_, o)| o.as_str()).collect();
    want.extend(["321#01", "321#02"]);
    assert_eq!(got, want);
}

#[test]
fn send_rejects_bad_frames_and_sends_nothing() {
    let b = Bench::new("sendbad");
    let dump = b.dump(1);
    for (frame, names) in [
        ("12#00", &["'12#00'", "2 digits"][..]),
        ("1234#00", &["'1234#00'", "4 digits"][..]),
        ("123#0", &["'123#0'", "odd number"][..]),
        ("123#GG", &["'123#GG'", "GG"][..]),
        ("800#00", &["'800#00'", "0x800"][..]),
        ("20000000#00", &["'20000000#00'"][..]),
        (
            "123#001122334455667788",
            &["'123#001122334455667788'", "9 bytes"][..],
        ),
        ("123##9AA", &["'123##9AA'", "flags"][..]),
        ("123##", &["'123##'", "flags"][..]),
        ("123#R9", &["'123#R9'"][..]),
        ("123", &["'123'", "'#'"][..]),
        ("XYZ#00", &["'XYZ#00'", "XYZ"][..]),
        (
            "20000080#0000000000000000",
            &["error frames cannot be sent"][..],
        ),
    ] {
        // A good frame first: nothing at all may be sent when any frame is bad.
        assert_error(&b.run(&["send", b.spec(), "111#11", frame]), names, frame);
    }
    assert_error(&b.run(&["send", "tcp:x", "123#00"]), &["tcp:x"], "bad bus");
    assert_error(&b.run(&["send", b.spec()]), &["<FRAMES>"], "no frame");
    // The dump's first frame is the one sent after all the bad calls: none of them sent
    // anything (frames of earlier processes would be queued before it).
    let t0 = now_us();
    assert!(b.run(&["send", b.spec(), "7FF#01"]).status.success());
    assert_eq!(
        dumped_frames(&dump.finish(), &b.bus, t0, now_us()),
        ["7FF#01"]
    );
}

/// Frames that overflow a stalled listener of `local-sock:`: the transport drops them
/// (docs/architecture.md §3.1a: "a full connection loses the frame and counts tx_dropped").
/// On `local:` only the reader can know (see `dump_reports_frames_lost_a_whole_ring_behind`).
const OVERFLOW: usize = 30_000;

#[test]
fn send_does_not_exit_0_silently_when_frames_are_lost() {
    let b = Bench::on("local-sock", "sendloss");
    let dump = b.peer("dump", &["--idle-timeout", "3"]);
    stop(dump.pid());
    let frames: Vec<String> = (0..OVERFLOW)
        .map(|i| format!("{:03X}#{:04X}", i % 0x800, i))
        .collect();
    let mut args = vec!["send", b.spec()];
    args.extend(frames.iter().map(String::as_str));
    let sent = b.run(&args);
    resume(dump.pid());
    let got = dump_lines(&dump.finish()).len();
    assert!(
        got < OVERFLOW,
        "precondition: the stopped dump's connection overflows ({got} of {OVERFLOW} arrived)"
    );
    assert!(
        !sent.status.success() || !sent.stderr.is_empty(),
        "send: {got} of {OVERFLOW} frames arrived, yet it exited {} with empty stderr",
        sent.status
    );
}

// ---------------------------------------------------------------------------------------------
// signal

/// The test DBC of a foreign device: no E2E signals, a Motorola (big-endian) signal with an
/// offset, and a signed Intel one.
const FOREIGN_DBC: &str = r#"VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 291 TEST_MSG: 4 A
 SG_ Temp : 7|12@0+ (0.5,-40) [-40|2007.5] "degC" B
 SG_ Level : 16|8@1- (0.25,10) [-22|41.75] "%" B
"#;

/// Bench payloads worked out by hand from amb.dbc (Intel byte order: a signal at start bit
/// s with n bits takes bits s..s+n of the little-endian payload; raw = value / factor,
/// two's complement for signed signals), byte 1 the E2E counter, byte 0 the CRC.
fn host_mode_payload() -> Vec<u8> {
    // HOST_MODE (0x050) Command=1 (16|8) LagCompensation=1 (24|1)
    // StartAngle=1.2345 rad (32|16, 0.0001: raw 12345 = 0x3039) RampTime=0.25 s (48|16,
    // 0.001: raw 250 = 0x00FA), counter 5.
    with_e2e_crc(0x050, vec![0, 0x05, 0x01, 0x01, 0x39, 0x30, 0xFA, 0x00])
}

fn host_speed_payload() -> Vec<u8> {
    // HOST_SPEED (0x051) SpeedSetpoint=-10.47 rad/s (16|24 signed, 0.001: raw -10470 =
    // 0xFFD71A in 24 bits) AccelLimit=100 rad/s^2 (40|24, 0.01: raw 10000 = 0x002710),
    // counter 255.
    with_e2e_crc(0x051, vec![0, 0xFF, 0x1A, 0xD7, 0xFF, 0x10, 0x27, 0x00])
}

fn cl_duty_a_payload() -> Vec<u8> {
    // CL_DUTY_A (0x0A0), 12-bit signed duties, 0.0005: Duty1=0.5 (16|12: raw 1000 = 0x3E8),
    // Duty2=-0.25 (28|12: raw -500 = 0xE0C), Duty3=1 (40|12: raw 2000 = 0x7D0), Duty4=-1
    // (52|12: raw -2000 = 0x830). Byte 2 = E8, byte 3 = C (Duty2's low nibble) << 4 | 3,
    // byte 4 = E0, byte 5 = D0, byte 6 = 0 << 4 | 7, byte 7 = 83. Counter 200.
    with_e2e_crc(0x0A0, vec![0, 200, 0xE8, 0xC3, 0xE0, 0xD0, 0x07, 0x83])
}

fn fd_duty_payload() -> Vec<u8> {
    // FD_DUTY (0x0B0, 20 bytes, CAN FD with BRS), 16-bit signed duties, 0.00005:
    // Duty1=-0.5 (16|16: raw -10000 = 0xD8F0), Duty8=0.25 (128|16: raw 5000 = 0x1388),
    // the others 0; counter 9.
    let mut p = vec![0u8; 20];
    p[1] = 9;
    p[2..4].copy_from_slice(&[0xF0, 0xD8]);
    p[16..18].copy_from_slice(&[0x88, 0x13]);
    with_e2e_crc(0x0B0, p)
}

#[test]
fn the_e2e_crc_of_this_file_matches_the_published_check_values() {
    // CRC-8/SAE-J1850: check value of "123456789" 0x4B (RevEng catalogue); AUTOSAR SWS CRC
    // Library test vectors.
    assert_eq!(crc8_j1850(b"123456789"), 0x4B);
    assert_eq!(crc8_j1850(&[0x00, 0x00, 0x00, 0x00]), 0x59);
    assert_eq!(crc8_j1850(&[0xF2, 0x01, 0x83]), 0x37);
    assert_eq!(crc8_j1850(&[0xFF, 0xFF, 0xFF, 0xFF]), 0x74);
    // CRC-15/CAN: check value 0x059E.
    let ascii: String = b"123456789".iter().map(|c| format!("{c:08b}")).collect();
    assert_eq!(crc15(&bits_of(&ascii)), 0x059E);
}

#[test]
fn signal_encodes_by_the_dbc_layout_with_e2e() {
    let b = Bench::new("signal");
    let dbc = b.file("foreign.dbc", FOREIGN_DBC);
    let cases: Vec<(Vec<&str>, String)> = vec![
        (
            vec![
                "HOST_MODE",
                "Command=1",
                "LagCompensation=1",
                "StartAngle=1.2345",
                "RampTime=0.25",
                "--counter",
                "5",
            ],
            format!("050#{}", hex(&host_mode_payload())),
        ),
        (
            vec![
                "HOST_SPEED",
                "SpeedSetpoint=-10.47",
                "AccelLimit=100",
                "--counter",
                "255",
            ],
            format!("051#{}", hex(&host_speed_payload())),
        ),
        (
            vec![
                "CL_DUTY_A",
                "Duty1=0.5",
                "Duty2=-0.25",
                "Duty3=1",
                "Duty4=-1",
                "--counter",
                "200",
            ],
            format!("0A0#{}", hex(&cl_duty_a_payload())),
        ),
        (
            vec!["FD_DUTY", "Duty1=-0.5", "Duty8=0.25", "--counter", "9"],
            format!("0B0##5{}", hex(&fd_duty_payload())),
        ),
        // No values: every signal 0, counter 0 — only the CRC is not zero.
        (
            vec!["HOST_MODE"],
            format!("050#{}", hex(&with_e2e_crc(0x050, vec![0; 8]))),
        ),
        // A foreign DBC without E2E signals: nothing filled in. Temp=210 degC is raw
        // (210 + 40) / 0.5 = 500 = 0x1F4, Motorola from bit 7: byte 0 = 1F, byte 1 = 4_;
        // Level=8 % is raw (8 - 10) / 0.25 = -8 = 0xF8 in byte 2.
        (
            vec!["TEST_MSG", "Temp=210", "Level=8", "--dbc", arg(&dbc)],
            "123#1F40F800".to_string(),
        ),
    ];
    let dump = b.dump(cases.len());
    let t0 = now_us();
    for (args, want) in &cases {
        let mut a = vec!["signal", b.spec()];
        a.extend(args);
        // signal prints the frame it sent.
        assert_eq!(stdout_of(&b.run(&a)).trim_end(), want, "{args:?}");
    }
    let got = dumped_frames(&dump.finish(), &b.bus, t0, now_us());
    let want: Vec<&str> = cases.iter().map(|(_, w)| w.as_str()).collect();
    assert_eq!(got, want);
}

#[test]
fn signal_rejects_bad_input() {
    let b = Bench::new("signalbad");
    let bad_dbc = b.file("bad.dbc", "VERSION \"\"\nBO_ 1 X: 8 Y\n garbage here\n");
    let missing = b.xdg.join("missing.dbc");
    let s = b.spec();
    for (args, names) in [
        (vec!["signal", s, "NO_SUCH"], vec!["NO_SUCH"]),
        (
            vec!["signal", s, "HOST_MODE", "Bogus=1"],
            vec!["Bogus", "HOST_MODE"],
        ),
        (vec!["signal", s, "HOST_MODE", "Command=abc"], vec!["abc"]),
        (
            vec!["signal", s, "HOST_MODE", "Command"],
            vec!["'Command'", "SIGNAL=VALUE"],
        ),
        (
            vec!["signal", s, "HOST_MODE", "Command=7"],
            vec!["Command", "7"],
        ),
        (
            vec!["signal", s, "HOST_MODE", "Command=nan"],
            vec!["Command", "NaN"],
        ),
        (
            vec!["signal", s, "HOST_MODE", "--counter", "256"],
            vec!["256", "--counter"],
        ),
        (
            vec!["signal", s, "HOST_MODE", "--dbc", arg(&missing)],
            vec![arg(&missing)],
        ),
        (
            vec!["signal", s, "HOST_MODE", "--dbc", arg(&bad_dbc)],
            vec![arg(&bad_dbc)],
        ),
        (vec!["signal", "tcp:x", "HOST_MODE"], vec!["tcp:x"]),
        (vec!["signal", s], vec!["<MESSAGE>"]),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}

// ---------------------------------------------------------------------------------------------
// play

#[test]
fn play_delivers_every_frame_in_order_keeping_its_timing() {
    let b = Bench::new("play");
    // Offsets from the first frame, µs, and frames; the error frame is not replayed.
    let log = [
        (0, "123#DEADBEEF"),
        (50_000, "1F334455#1122334455667788"),
        (100_000, "20000080#0000000000000000"),
        (120_000, "213##711"),
        (150_000, "7FF#R8"),
        (200_000, "00000123#"),
        (300_000, &*format!("120##5{}", "AA".repeat(32))),
        (300_000, "5AA#00"),
    ];
    let base = 1_700_000_000_000_000u64;
    let text: String = log
        .iter()
        .map(|(dt, f)| {
            let t = base + dt;
            format!("({}.{:06}) vcan0 {f}\n", t / 1_000_000, t % 1_000_000)
        })
        .collect();
    let file = b.file("run.log", &text);
    let want: Vec<(u64, &str)> = log
        .iter()
        .filter(|(_, f)| !f.starts_with("20000080"))
        .map(|(dt, f)| (*dt, *f))
        .collect();
    let dump = b.dump(want.len());
    let t0 = now_us();
    let started = Instant::now();
    let out = b.run(&["play", b.spec(), arg(&file)]);
    let took = started.elapsed();
    assert!(out.status.success() && out.stderr.is_empty(), "{out:?}");
    let lines = dump_lines(&dump.finish());
    let got: Vec<&str> = lines.iter().map(|l| l.frame.as_str()).collect();
    assert_eq!(got, want.iter().map(|(_, f)| *f).collect::<Vec<_>>());
    // Timing kept: no frame leaves before its offset from the start (the transport stamps
    // each frame with its send time; 1 ms allowed for wall against monotonic clock).
    for (l, (dt, _)) in lines.iter().zip(&want) {
        assert!(l.ts_us + 1000 >= t0 + dt, "{l:?} sent before +{dt} µs");
        assert_eq!(l.iface, b.bus);
    }
    assert!(took >= Duration::from_millis(300), "{took:?}");
}

#[test]
fn play_fast_delivers_every_frame_in_order_back_to_back() {
    let b = Bench::new("playfast");
    // 60 frames of all kinds a minute apart: an hour of log.
    let frames: Vec<String> = (0..60u32)
        .map(|i| match i % 3 {
            0 => format!("{:03X}#{:02X}{:02X}", 0x100 + i, i, 255 - i),
            1 => format!("{:08X}#{:02X}", 0x1000_0000 + i, i),
            _ => format!("{:03X}##5{}", 0x200 + i, hex(&[i as u8; 12])),
        })
        .collect();
    let text: String = frames
        .iter()
        .enumerate()
        .map(|(i, f)| format!("({}.000000) can0 {f}\n", 1_700_000_000 + 60 * i))
        .collect();
    let file = b.file("hour.log", &text);
    let dump = b.dump(frames.len());
    let t0 = now_us();
    let out = b.run(&["play", b.spec(), arg(&file), "--fast"]);
    assert!(out.status.success() && out.stderr.is_empty(), "{out:?}");
    let t1 = now_us();
    // Everything within the play call (an hour of timestamps ignored).
    assert_eq!(dumped_frames(&dump.finish(), &b.bus, t0, t1), frames);
    assert!(t1 - t0 < 600_000_000);
}

#[test]
fn play_rejects_bad_input() {
    let b = Bench::new("playbad");
    let missing = b.xdg.join("missing.log");
    let bad = b.file(
        "bad.log",
        "(1.000000) vcan0 123#00\n(1.000001) vcan0 12#00\n",
    );
    let bad_name = format!("{}:2", arg(&bad));
    let s = b.spec();
    for (args, names) in [
        (vec!["play", s, arg(&missing)], vec![arg(&missing)]),
        (vec!["play", s, arg(&bad)], vec![bad_name.as_str(), "12"]),
        (vec!["play", "tcp:x", arg(&bad)], vec!["tcp:x"]),
        (vec!["play", s], vec!["<LOG>"]),
        // Not a log, and endless: refused at its first line, not read into memory.
        (
            vec!["play", s, "/dev/zero"],
            vec!["/dev/zero:1", "longer than"],
        ),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}

/// A candump log of `n` frames (frame i: id i mod 0x800, data i as 8 hex digits).
fn numbered_log(b: &Bench, n: usize) -> PathBuf {
    let text: String = (0..n)
        .map(|i| format!("(1.{i:06}) can0 {:03X}#{:08X}\n", i % 0x800, i))
        .collect();
    b.file("big.log", &text)
}

/// `play --fast PLAY_ARGS` a numbered log of `n` frames while a listening dump is stopped;
/// the dump is resumed after the play. Both outputs.
fn play_past_a_stopped_dump(
    b: &Bench,
    n: usize,
    play_args: &[&str],
    dump_args: &[&str],
) -> (Output, Output) {
    let file = numbered_log(b, n);
    let mut args = vec!["--idle-timeout", "3"];
    args.extend(dump_args);
    let dump = b.peer("dump", &args);
    stop(dump.pid());
    let mut play = vec!["play", b.spec(), arg(&file), "--fast"];
    play.extend(play_args);
    let played = b.run(&play);
    resume(dump.pid());
    (played, dump.finish())
}

#[test]
fn play_waits_for_a_stopped_dump_on_local_and_loses_nothing() {
    // A listener stopped for 2 s while a log of more than a ring plays: on `local:` play waits
    // for it (back-pressure), and every frame arrives in order. Without the wait the play ends
    // within the 2 s and the dump finds only the newest ring of frames.
    let n = can_protocol::bus::shm::RING_SLOTS as usize + 4321;
    let b = Bench::new("playwait");
    let file = numbered_log(&b, n);
    let dump = b.peer("dump", &["--idle-timeout", "3", "--fail-on-loss"]);
    stop(dump.pid());
    let mut play = b
        .cmd()
        .args(["play", b.spec(), arg(&file), "--fast"])
        .spawn()
        .expect("amb-can binary");
    let deadline = Instant::now() + Duration::from_secs(2);
    while Instant::now() < deadline && play.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(10));
    }
    resume(dump.pid());
    // The dump's output is read while play finishes: a full pipe would stop the dump again.
    let dumped = std::thread::spawn(move || dump.finish());
    let played = collect(play, "play");
    assert!(played.status.success(), "{played:?}");
    let out = dumped.join().unwrap();
    let lines = dump_lines(&out);
    assert_eq!(lines.len(), n, "every frame arrived, none lost");
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l.frame, format!("{:03X}#{:08X}", i % 0x800, i), "in order");
    }
}

#[test]
fn play_does_not_exit_0_silently_when_frames_are_lost() {
    // A listening dump that cannot keep up (here: stopped while the log plays; a running
    // dump that writes to a file also lost 12 % of a 100000-frame --fast play on the
    // development machine, silently).
    let b = Bench::on("local-sock", "playloss");
    let (played, dumped) = play_past_a_stopped_dump(&b, OVERFLOW, &[], &[]);
    let got = dump_lines(&dumped).len();
    assert!(
        got < OVERFLOW,
        "precondition: the stopped dump's connection overflows ({got} of {OVERFLOW} arrived)"
    );
    assert!(
        !played.status.success() || !played.stderr.is_empty(),
        "play --fast: {got} of {OVERFLOW} frames arrived, yet it exited {} with empty stderr",
        played.status
    );
}

// ---------------------------------------------------------------------------------------------
// decode

#[test]
fn dump_reports_frames_lost_a_whole_ring_behind() {
    // On `local:` a writer that does not wait (`play --no-wait`, every node but a player)
    // never learns of a slow reader: the reader that fell a whole ring behind must say so
    // itself, with the exact count, in the log where the gap is (a `#` comment line, which
    // canplayer and our reader skip) and on stderr, and fail when asked to.
    let ring = can_protocol::bus::shm::RING_SLOTS as usize;
    let n = ring + 4321;
    let b = Bench::new("ringloss");
    let (played, out) = play_past_a_stopped_dump(&b, n, &["--no-wait"], &["--fail-on-loss"]);
    assert!(played.status.success(), "{played:?}");
    assert!(
        !out.status.success(),
        "the dump has holes and --fail-on-loss"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("missed {} frames", n - ring)),
        "{err}"
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    let gap = lines.next().unwrap();
    assert!(
        gap.starts_with(&format!("# missed {} frames from node ", n - ring)),
        "{gap}"
    );
    assert_eq!(
        lines.clone().count(),
        ring,
        "the newest ring of frames is kept"
    );
    assert!(
        lines
            .next()
            .unwrap()
            .ends_with(&format!("#{:08X}", n - ring)),
        "the oldest kept frame follows the gap"
    );
    // The log with its comment reads back, frames only.
    let back = can_protocol::candump::read_log(text.as_bytes(), "dump").unwrap();
    assert_eq!(back.len(), ring);
    // Without --fail-on-loss the same gap is reported and the dump exits 0.
    let b = Bench::new("ringloss0");
    let (_, out) = play_past_a_stopped_dump(&b, n, &["--no-wait"], &[]);
    assert!(out.status.success(), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("# missed "));
}

/// `NAME: Sig=v unit, …` of one decoded line, as (signal, value, unit).
fn decoded(body: &str) -> (String, Vec<(String, f64, String)>) {
    let (name, sigs) = body.split_once(": ").unwrap();
    let sigs = sigs
        .split(", ")
        .map(|s| {
            let (n, v) = s.split_once('=').unwrap();
            let (v, u) = v.split_once(' ').unwrap_or((v, ""));
            (n.to_string(), v.parse().unwrap(), u.to_string())
        })
        .collect();
    (name.to_string(), sigs)
}

fn assert_decoded(line: &str, ts: &str, msg: &str, want: &[(&str, f64, &str)]) {
    let body = line
        .strip_prefix(&format!("{ts} bench "))
        .unwrap_or_else(|| panic!("{line}"));
    let (name, got) = decoded(body);
    assert_eq!(name, msg, "{line}");
    assert_eq!(got.len(), want.len(), "{line}");
    for ((gn, gv, gu), (wn, wv, wu)) in got.iter().zip(want) {
        assert_eq!((gn.as_str(), gu.as_str()), (*wn, *wu), "{line}");
        assert!(
            (gv - wv).abs() <= 1e-9 * wv.abs().max(1.0),
            "{line}: {gn} = {gv}, want {wv}"
        );
    }
}

#[test]
fn decode_prints_signal_values_by_the_dbc_scaling() {
    let b = Bench::new("decode");
    let mode = host_mode_payload();
    let speed = host_speed_payload();
    let duty = cl_duty_a_payload();
    let fd = fd_duty_payload();
    let log = format!(
        "(1700000000.000001) bench 050#{}\n\
         (1700000000.000250) bench 051#{}\n\
         (1700000000.001000) bench 0A0#{}\n\
         (1700000000.002000) bench 0B0##5{}\n\
         (1700000000.003000) bench 7FF#00\n\
         (1700000000.004000) bench 20000080#0000000000000000\n\
         \n\
         (1700000000.005000) bench 050#0001\n",
        hex(&mode),
        hex(&speed),
        hex(&duty),
        hex(&fd)
    );
    let file = b.file("run.log", &log);
    let text = stdout_of(&b.run(&["decode", arg(&file)]));
    let lines: Vec<&str> = text.lines().collect();
    // One line per data frame; the error frame and the blank line print nothing.
    assert_eq!(lines.len(), 6, "{text}");
    // The values are raw × factor from the payloads above.
    assert_decoded(
        lines[0],
        "(1700000000.000001)",
        "HOST_MODE",
        &[
            ("E2E_CRC", f64::from(mode[0]), ""),
            ("E2E_Counter", 5.0, ""),
            ("Command", 1.0, ""),
            ("LagCompensation", 1.0, ""),
            ("StartAngle", 1.2345, "rad"),
            ("RampTime", 0.25, "s"),
        ],
    );
    assert_decoded(
        lines[1],
        "(1700000000.000250)",
        "HOST_SPEED",
        &[
            ("E2E_CRC", f64::from(speed[0]), ""),
            ("E2E_Counter", 255.0, ""),
            ("SpeedSetpoint", -10.47, "rad/s"),
            ("AccelLimit", 100.0, "rad/s^2"),
        ],
    );
    assert_decoded(
        lines[2],
        "(1700000000.001000)",
        "CL_DUTY_A",
        &[
            ("E2E_CRC", f64::from(duty[0]), ""),
            ("E2E_Counter", 200.0, ""),
            ("Duty1", 0.5, ""),
            ("Duty2", -0.25, ""),
            ("Duty3", 1.0, ""),
            ("Duty4", -1.0, ""),
        ],
    );
    let mut fd_want = vec![
        ("E2E_CRC", f64::from(fd[0]), ""),
        ("E2E_Counter", 9.0, ""),
        ("Duty1", -0.5, ""),
    ];
    for n in ["Duty2", "Duty3", "Duty4", "Duty5", "Duty6", "Duty7"] {
        fd_want.push((n, 0.0, ""));
    }
    fd_want.push(("Duty8", 0.25, ""));
    assert_decoded(lines[3], "(1700000000.002000)", "FD_DUTY", &fd_want);
    // Frames the catalog cannot decode are listed with the reason.
    assert!(
        lines[4].starts_with("(1700000000.003000) bench 7FF#00: ") && lines[4].contains("unknown"),
        "{}",
        lines[4]
    );
    assert!(
        lines[5].starts_with("(1700000000.005000) bench 050#0001: HOST_MODE")
            && lines[5].contains("2 bytes"),
        "{}",
        lines[5]
    );
}

#[test]
fn decode_with_a_foreign_dbc() {
    let b = Bench::new("decodedbc");
    let dbc = b.file("foreign.dbc", FOREIGN_DBC);
    // Temp: Motorola, 12 bits from bit 7 = byte 0 and the high nibble of byte 1, value
    // raw × 0.5 − 40; Level: byte 2 signed, raw × 0.25 + 10.
    let log = "(1.000000) bench 123#1F40F800\n\
               (1.000001) bench 123#00000000\n\
               (1.000002) bench 123#FFF07F00\n\
               (1.000003) bench 123#000F80FF\n";
    let file = b.file("foreign.log", log);
    let text = stdout_of(&b.run(&["decode", arg(&file), "--dbc", arg(&dbc)]));
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    let want = [
        (500.0 * 0.5 - 40.0, -8.0 * 0.25 + 10.0), // 210 degC, 8 %
        (-40.0, 10.0),
        (4095.0 * 0.5 - 40.0, 127.0 * 0.25 + 10.0), // 2007.5, 41.75
        (-40.0, -128.0 * 0.25 + 10.0),              // byte 1's low nibble is not Temp's; -22
    ];
    for (i, (l, (t, lv))) in lines.iter().zip(want).enumerate() {
        assert_decoded(
            l,
            &format!("(1.00000{i})"),
            "TEST_MSG",
            &[("Temp", t, "degC"), ("Level", lv, "%")],
        );
    }
}

#[test]
fn decode_rejects_bad_input() {
    let b = Bench::new("decodebad");
    let missing = b.xdg.join("missing.log");
    let good = b.file("good.log", "(1.000000) bench 123#00\n");
    let bad = b.file(
        "bad.log",
        "(1.000000) bench 123#00\n(1.000001) bench 123#0\n",
    );
    let bad_ts = b.file("badts.log", "(1.01) bench 123#00\n");
    let missing_dbc = b.xdg.join("missing.dbc");
    let bad_dbc = b.file("bad.dbc", "VERSION \"\"\nBO_ 1 X: 8 Y\n garbage here\n");
    let bad_at = format!("{}:2", arg(&bad));
    let bad_ts_at = format!("{}:1", arg(&bad_ts));
    let bad_dbc_at = format!("{}:3", arg(&bad_dbc));
    for (args, names) in [
        (vec!["decode", arg(&missing)], vec![arg(&missing)]),
        (vec!["decode", arg(&bad)], vec![bad_at.as_str(), "odd"]),
        (
            vec!["decode", arg(&bad_ts)],
            vec![bad_ts_at.as_str(), "1.01"],
        ),
        (
            vec!["decode", arg(&good), "--dbc", arg(&missing_dbc)],
            vec![arg(&missing_dbc)],
        ),
        (
            vec!["decode", arg(&good), "--dbc", arg(&bad_dbc)],
            vec![bad_dbc_at.as_str()],
        ),
        (vec!["decode"], vec!["<LOG>"]),
        // Not a log, and endless: refused at its first line, not read into memory.
        (
            vec!["decode", "/dev/zero"],
            vec!["/dev/zero:1", "longer than"],
        ),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}

// ---------------------------------------------------------------------------------------------
// echo

/// The next frame a node receives, within [`DEADLINE`].
async fn next(n: &mut ShmBus) -> Result<CanFrame, tokio::time::error::Elapsed> {
    tokio::time::timeout(DEADLINE, async {
        loop {
            if let BusItem::Frame(r) = n.recv().await.unwrap() {
                return r.frame;
            }
        }
    })
    .await
}

#[test]
fn echo_sends_every_frame_back_onto_the_bus() {
    // `echo` joins the bus and sends each frame it receives straight back — to every node on
    // the bus, as any send does — and stops after -n frames. The test's nodes join before
    // echo, so its join-time scan finds them.
    let b = Bench::new("echo");
    let frames = [
        CanFrame::classic(CanId::Standard(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap(),
        CanFrame::fd(CanId::Extended(0x1F33_4455), &[0x5A; 64], true).unwrap(),
        CanFrame::remote(CanId::Standard(0x7FF), 3).unwrap(),
    ];
    let rt = rt();
    let (mut a, mut c) = rt.block_on(async { (b.node(), b.node()) });
    let echo = b.peer("echo", &["-n", &frames.len().to_string()]);
    rt.block_on(async {
        assert_eq!(a.peer_count(), 2, "c and echo");
        for f in &frames {
            a.send(f).unwrap();
        }
        // The sender gets its frames back, in order.
        for f in &frames {
            assert_eq!(&next(&mut a).await.expect("echoed frame"), f);
        }
        // A bystander sees each twice: the original and echo's copy.
        let mut seen = Vec::new();
        for _ in 0..2 * frames.len() {
            seen.push(format!("{:?}", next(&mut c).await.expect("frame")));
        }
        seen.sort();
        let mut want: Vec<String> = frames
            .iter()
            .flat_map(|f| [format!("{f:?}"), format!("{f:?}")])
            .collect();
        want.sort();
        assert_eq!(seen, want);
    });
    let out = echo.finish();
    assert!(
        out.status.success() && out.stdout.is_empty() && out.stderr.is_empty(),
        "{out:?}"
    );
    // It stopped after -n 3 and sent nothing else.
    rt.block_on(async {
        assert!(a.try_recv().unwrap().is_none());
        assert!(c.try_recv().unwrap().is_none());
    });
}

#[test]
fn echo_rejects_bad_input() {
    let b = Bench::new("echobad");
    let missing = b.xdg.join("no-such-dir").join("ready");
    for (args, names) in [
        (vec!["echo", "tcp:x"], vec!["tcp:x"]),
        (vec!["echo", "local:../up"], vec!["local:../up"]),
        (
            vec!["echo", b.spec(), "--ready-file", arg(&missing)],
            vec![arg(&missing)],
        ),
        (vec!["echo", b.spec(), "-n", "many"], vec!["many"]),
        (vec!["echo"], vec!["<BUS>"]),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}

// ---------------------------------------------------------------------------------------------
// bits

/// Total bits, stuff bits, bits at the nominal rate, bits at the data rate, µs on the wire.
type BitCount = (u32, u32, u32, u32, f64);

/// `FRAME: T bits (S stuff), N at nominal rate, D at data rate, X us` → (T, S, N, D, X).
fn bits_line(frame: &str, out: &Output) -> BitCount {
    let text = stdout_of(out);
    let rest = text
        .trim_end()
        .strip_prefix(&format!("{frame}: "))
        .unwrap_or_else(|| panic!("{text}"));
    let nums: Vec<f64> = rest
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    assert_eq!(nums.len(), 5, "{text}");
    assert!(rest.ends_with(" us"), "{text}");
    (
        nums[0] as u32,
        nums[1] as u32,
        nums[2] as u32,
        nums[3] as u32,
        nums[4],
    )
}

#[test]
fn bits_match_hand_counts() {
    // ISO 11898-1:2015 frame layout. Classic: SOF, ID (11; extended: 11, SRR, IDE, 18), RTR,
    // IDE/r1, r0, DLC (4), data, CRC-15 — stuffed: a complementary bit after five equal bits
    // (stuff bits count toward the next run) — then CRC delimiter, ACK slot, ACK delimiter,
    // EOF (7) and the 3-bit intermission: 13 bits. Stuff bits are in [ ] below.
    // FD: SOF, ID, RRS, IDE, FDF, res, BRS (SOF..BRS at the nominal rate), ESI, DLC, data
    // (stuffed, at the data rate with BRS), then the CRC field at the data rate: stuff count
    // (4) and CRC-17 (≤ 16 bytes) or CRC-21 with a fixed stuff bit before it and after every
    // 4 bits (6 / 7), and the CRC delimiter; ACK, ACK delimiter, EOF, intermission (12) at
    // the nominal rate. The fixed stuff bit opening the CRC field stands in for a dynamic one
    // due after the last data (or DLC) bit.
    let b = Bench::new("bits");

    // 000#: 19 zeros SOF..DLC and CRC-15 of zeros = 0: 34 zeros, a stuff bit after each 5th
    //   00000[1]00000[1]00000[1]00000[1]00000[1]00000[1]0000  → 34 + 6 + 13 = 53.
    let zeros = "0".repeat(19);
    assert_eq!(crc15(&bits_of(&zeros)), 0);
    // 555#55: SOF 0 | ID 101 0101 0101 | RTR IDE r0 000 | DLC 0001 | 0101 0101 | CRC 0x7897
    //   0 10101010101 000 00[1]01 01010101 1111[0]000 1001 0111  → 42 + 2 + 13 = 57.
    assert_eq!(crc15(&bits_of("0 10101010101 000 0001 01010101")), 0x7897);
    // 00000000#: SOF + ID-A 12 zeros, SRR IDE 11, ID-B 18 zeros + RTR r1 r0 + DLC 0000 = 25
    //   zeros, CRC-15 0x4610 = 100 0110 0001 0000:
    //   00000[1]00000[1]00 11 00000[1]00000[1]00000[1]00000[1]00000[1] 100011000010000
    //   → 54 + 7 + 13 = 74.
    assert_eq!(
        crc15(&bits_of(&format!("{}11{}", "0".repeat(12), "0".repeat(25)))),
        0x4610
    );
    // 000##1 (FD, BRS, empty): SOF..IDE 14 zeros 00000[1]00000[1]0000, FDF 1, res 0, BRS 1 →
    //   19 bits at the nominal rate; ESI + DLC 00000 (its stuff bit is the CRC field's fixed
    //   one); CRC field 4 + 17 + 6 + delimiter = 28: data phase 5 + 28 = 33; nominal
    //   19 + 12 = 31; stuff 2 + 6 = 8; 31 µs + 33 / 5 Mbit/s = 37.6 µs.
    // 000##4 (FD, no BRS): 14 zeros as above, FDF 1, then res BRS ESI DLC 00 = five zeros
    //   [1], DLC 00: 3 dynamic stuff bits; 22 + 3 + 28 + 12 = 65, all nominal; stuff 9.
    // 120##1 + 32 × AA: SOF + ID 001 0010 0000: 0 001 001 00000[1], RRS IDE 00, FDF res BRS
    //   101: 18 nominal bits; ESI 0, DLC 1101 (32 bytes), 1010… data: no stuffing; CRC-21
    //   field 4 + 21 + 7 + 1 = 33; data phase 1 + 4 + 256 + 33 = 294; nominal 18 + 12 = 30;
    //   total 324, stuff 1 + 7 = 8; 30 µs + 294 / 5 Mbit/s = 88.8 µs (2 Mbit/s: 177 µs).
    let aa = format!("120##1{}", "AA".repeat(32));
    let cases: Vec<(&str, Vec<&str>, BitCount)> = vec![
        ("000#", vec![], (53, 6, 53, 0, 53.0)),
        ("000#", vec!["--nominal", "500000"], (53, 6, 53, 0, 106.0)),
        ("555#55", vec![], (57, 2, 57, 0, 57.0)),
        ("00000000#", vec![], (74, 7, 74, 0, 74.0)),
        ("000##1", vec![], (64, 8, 31, 33, 37.6)),
        ("000##1", vec!["--data", "2e6"], (64, 8, 31, 33, 47.5)),
        ("000##4", vec![], (65, 9, 65, 0, 65.0)),
        (&aa, vec![], (324, 8, 30, 294, 88.8)),
        (&aa, vec!["--data", "2000000"], (324, 8, 30, 294, 177.0)),
    ];
    for (frame, opts, want) in cases {
        let mut args = vec!["bits", frame];
        args.extend(opts.iter());
        let got = bits_line(frame, &b.run(&args));
        assert_eq!(
            (got.0, got.1, got.2, got.3),
            (want.0, want.1, want.2, want.3),
            "{args:?}"
        );
        assert!((got.4 - want.4).abs() < 1e-9, "{args:?}: {} us", got.4);
        assert_eq!(got.0, got.2 + got.3, "{args:?}");
    }
}

#[test]
fn bits_rejects_bad_input() {
    let b = Bench::new("bitsbad");
    for (args, names) in [
        (vec!["bits", "12#00"], vec!["'12#00'"]),
        (vec!["bits", "123#GG"], vec!["'123#GG'"]),
        (vec!["bits", "123##1AABBCCDDEEFF001122"], vec!["9 bytes"]),
        (
            vec!["bits", "20000080#0000000000000000"],
            vec!["error frames"],
        ),
        (vec!["bits", "123#00", "--nominal", "fast"], vec!["fast"]),
        (vec!["bits"], vec!["<FRAME>"]),
    ] {
        assert_error(&b.run(&args), &names, &args.join(" "));
    }
}

#[test]
fn bits_rejects_bitrates_that_are_not_positive() {
    let b = Bench::new("bitsrate");
    for rate in ["--nominal=0", "--data=0", "--nominal=-1e6", "--nominal=nan"] {
        let out = b.run(&["bits", "000#", rate]);
        let name = rate.split('=').next().unwrap();
        assert_error(&out, &[name], rate);
    }
}
