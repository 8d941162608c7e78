//! What a user sees in the Rerun viewer, against the real thing: `hil run --connect` streams a
//! run to a `rerun --serve-grpc` server (pip's `rerun` CLI, which serves without a window, as
//! a live viewer would receive it), and the stream holds the blueprint — one quantity family
//! per panel, a tracking view while tracking — and the data under those panels, the surface
//! logged as it is cut (`rerun rrd print -vvv` of what the server saved). Without the `rerun`
//! CLI the test prints a loud SKIPPED line (.ci/run installs it).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::root;

/// `rerun rrd print -vvv FILE` (every chunk with its rows), or None without the CLI.
fn rrd_print(file: &Path) -> Option<String> {
    let o = Command::new("rerun")
        .args(["rrd", "print", "-vvv"])
        .arg(file)
        .output()
        .ok()?;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    Some(String::from_utf8_lossy(&o.stdout).into_owned())
}

#[test]
fn a_run_streamed_to_a_rerun_server_holds_the_blueprint_and_the_panels_data() {
    if Command::new("rerun").arg("--version").output().is_err() {
        common::skip(
            "a_run_streamed_to_a_rerun_server_holds_the_blueprint_and_the_panels_data",
            "the rerun CLI (pip rerun-sdk==0.36.3) is not installed",
        );
        return;
    }
    let dir = common::tmp("viewer", "stream");
    std::fs::create_dir_all(&dir).unwrap();
    // A free port: bound, read, released.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let saved = dir.join("served.rrd");
    let mut server = Command::new("rerun")
        .args(["--serve-grpc", "--port", &port.to_string(), "--save"])
        .arg(&saved)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            Instant::now() < deadline,
            "rerun --serve-grpc never listened"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let o = Command::new(env!("CARGO_BIN_EXE_hil"))
        .current_dir(root())
        .args([
            "run",
            "scenarios/catalog/paper_compensated.toml",
            "--connect",
            &url,
            "--out",
        ])
        .arg(dir.join("run"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!dir.join("run/run.rrd").exists(), "streamed, not written");
    // The server writes what it received; stop it and read the file.
    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(server.id() as i32, libc::SIGINT);
    }
    let _ = server.wait();
    let Some(text) = rrd_print(&saved) else {
        return;
    };
    // The blueprint: every panel by its title, on its origin (one row of a ViewBlueprint).
    for (title, origin) in [
        (
            "y over the run: ideal, reference, true, estimate, probes (µm)",
            "tracking",
        ),
        (
            "y while tracking: ideal, reference, true (µm)",
            "oscillation",
        ),
        ("controller compute and round trip (µs)", "timing"),
        ("bus load (%)", "bus"),
        ("spin speed (rpm)", "spin"),
        (
            "surface as it is cut (orange) and edge tips (blue): x 0.1 mm, height µm",
            "surface",
        ),
    ] {
        assert!(
            text.lines()
                .any(|l| l.contains(&format!("[{title}]")) && l.contains(&format!("[/{origin}]"))),
            "no panel '{title}' on /{origin} in the stream"
        );
    }
    // The data under them, one family per origin: bus load and spin speed out of the timing
    // panel.
    for entity in [
        "/oscillation/true",
        "/oscillation/reference",
        "/bus/load_pct",
        "/spin/rpm",
        "/timing/compute_us",
    ] {
        assert!(text.contains(entity), "no {entity} in the stream");
    }
    for gone in ["/timing/bus_load_pct", "/timing/spin_rpm"] {
        assert!(!text.contains(gone), "{gone} is still in the timing panel");
    }
    // The surface as it is cut: logged at many times, not once at the end.
    let rows: usize = text
        .lines()
        .filter(|l| l.contains("- /surface/generated"))
        .filter_map(|l| {
            l.split(" with ")
                .nth(1)?
                .split(' ')
                .next()?
                .parse::<usize>()
                .ok()
        })
        .sum();
    assert!(rows >= 50, "surface/generated logged {rows} times");
    let _ = std::fs::remove_dir_all(&dir);
}
