//! `amb-can`: can-utils-like tools for any amb-hil bus (`local:NAME` or `socketcan:IFACE`):
//! dump (as `candump -L`), send (as `cansend`), play (as `canplayer`), decode a log with the
//! catalog, echo frames back (for round-trip measurements), and count a frame's wire bits.

use std::io::{BufReader, Write};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use can_protocol::bus::{Bus, BusItem, BusOptions, BusSpec};
use can_protocol::candump::{format_record, parse_frame, LogReader, LogRecord};
use can_protocol::frame::KernelFrame;
use can_protocol::wire::{frame_bits, Bitrates};
use can_protocol::Catalog;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "amb-can",
    version,
    about = "can-utils-like tools for amb-hil buses (local:NAME, socketcan:IFACE)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print every frame on the bus in candump -L format.
    Dump {
        /// Bus to join.
        bus: BusSpec,
        /// Stop after this many frames.
        #[arg(short = 'n', long)]
        count: Option<u64>,
        /// Stop after this many seconds without a frame.
        #[arg(long, value_parser = can_protocol::shell::positive_seconds)]
        idle_timeout: Option<f64>,
        /// Create this file once joined (lets scripts wait until the dump listens).
        #[arg(long)]
        ready_file: Option<PathBuf>,
        /// Exit 1 when frames were missed (a gap in the log). Either way every gap is a
        /// comment line in the log where it happened (`# missed N frames from node X`) and
        /// a line on stderr.
        #[arg(long)]
        fail_on_loss: bool,
    },
    /// Send frames given in cansend syntax (123#DEADBEEF, 123##1AABB, 12345678#R).
    Send {
        /// Bus to join.
        bus: BusSpec,
        /// Frames.
        #[arg(required = true)]
        frames: Vec<String>,
    },
    /// Send one catalog message by signal name, E2E-protected
    /// (e.g. `amb-can signal local:bench HOST_MODE Command=1`).
    Signal {
        /// Bus to join.
        bus: BusSpec,
        /// Message name in the DBC.
        message: String,
        /// SIGNAL=VALUE pairs in the DBC's physical units; unnamed signals are 0.
        values: Vec<String>,
        /// E2E counter.
        #[arg(long, default_value_t = 0)]
        counter: u8,
        /// DBC file (default: the bench catalog).
        #[arg(long)]
        dbc: Option<PathBuf>,
    },
    /// Replay a candump log onto a bus, keeping its timing unless --fast. On `local:` it waits
    /// for every listener to have room (a slow listener slows the replay, nothing is lost);
    /// on `local-sock:` and SocketCAN a listener's full queue drops frames and play fails.
    Play {
        /// Bus to join.
        bus: BusSpec,
        /// Log file.
        log: PathBuf,
        /// Send back to back, ignoring timestamps.
        #[arg(long)]
        fast: bool,
        /// `local:` only: never wait for listeners, as a CAN node does; one that falls a whole
        /// ring behind loses the oldest frames and reports it (`dump --fail-on-loss`).
        #[arg(long)]
        no_wait: bool,
    },
    /// Decode a candump log with a DBC (default: the bench catalog).
    Decode {
        /// Log file.
        log: PathBuf,
        /// DBC file.
        #[arg(long)]
        dbc: Option<PathBuf>,
    },
    /// Send every received frame straight back (round-trip partner).
    Echo {
        /// Bus to join.
        bus: BusSpec,
        /// Stop after this many frames.
        #[arg(short = 'n', long)]
        count: Option<u64>,
        /// Create this file once joined.
        #[arg(long)]
        ready_file: Option<PathBuf>,
        /// On `local:`, spin this long for the next frame before sleeping (µs; 0: sleep at
        /// once), as plant and controller do in lockstep.
        #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=1_000_000))]
        spin_us: u32,
    },
    /// Exact bits and wire time of a frame (cansend syntax).
    Bits {
        /// Frame.
        frame: String,
        /// Nominal bitrate, bit/s.
        #[arg(long, default_value_t = 1e6, value_parser = bitrate)]
        nominal: f64,
        /// Data-phase bitrate, bit/s.
        #[arg(long, default_value_t = 5e6, value_parser = bitrate)]
        data: f64,
    },
}

/// A bitrate in bit/s: finite and positive (CAN's are 10 kbit/s to 8 Mbit/s and beyond).
fn bitrate(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!(
            "'{s}' is not a bitrate (a positive number of bit/s)"
        )),
    }
}

/// Fail when the transport dropped frames for a peer that did not keep up (its queue was
/// full): the frames were sent, but not every listener got them.
fn delivered(b: &Bus, sent: usize) -> Result<()> {
    let dropped = b.stats().tx_dropped;
    if dropped > 0 {
        bail!(
            "{dropped} frame deliveries of {sent} frames were dropped: a listener's queue was full \
             (it did not keep up; without --fast, play keeps the log's timing)"
        );
    }
    Ok(())
}

fn frame_arg(s: &str) -> Result<can_protocol::CanFrame> {
    match parse_frame(s).map_err(|e| anyhow::anyhow!("frame '{s}': {e}"))? {
        KernelFrame::Data(f) => Ok(f),
        KernelFrame::Error { .. } => bail!("frame '{s}': error frames cannot be sent"),
    }
}

fn touch(p: &Option<PathBuf>) -> Result<()> {
    if let Some(p) = p {
        std::fs::write(p, b"").with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

async fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Dump {
            bus,
            count,
            idle_timeout,
            ready_file,
            fail_on_loss,
        } => dump(bus, count, idle_timeout, ready_file, fail_on_loss).await?,
        Cmd::Send { bus, frames } => {
            let frames = frames
                .iter()
                .map(|s| frame_arg(s))
                .collect::<Result<Vec<_>>>()?;
            let mut b = Bus::open(&bus, BusOptions::default()).await?;
            for f in &frames {
                b.send(f).await?;
            }
            delivered(&b, frames.len())?;
        }
        Cmd::Signal {
            bus,
            message,
            values,
            counter,
            dbc,
        } => signal(bus, message, values, counter, dbc).await?,
        Cmd::Play {
            bus,
            log,
            fast,
            no_wait,
        } => play(bus, log, fast, no_wait).await?,
        Cmd::Decode { log, dbc } => decode(log, dbc)?,
        Cmd::Echo {
            bus,
            count,
            ready_file,
            spin_us,
        } => {
            let opts = BusOptions {
                spin: std::time::Duration::from_micros(u64::from(spin_us)),
                ..BusOptions::default()
            };
            let mut b = Bus::open(&bus, opts).await?;
            touch(&ready_file)?;
            let mut n = 0u64;
            while count.is_none_or(|c| n < c) {
                if let BusItem::Frame(r) = b.recv().await? {
                    b.send(&r.frame).await?;
                    n += 1;
                }
            }
        }
        Cmd::Bits {
            frame,
            nominal,
            data,
        } => {
            let f = frame_arg(&frame)?;
            let b = frame_bits(&f);
            let t = b.duration(Bitrates { nominal, data });
            println!(
                "{}: {} bits ({} stuff), {} at nominal rate, {} at data rate, {:.3} us",
                frame,
                b.total(),
                b.stuff,
                b.nominal,
                b.data,
                t * 1e6
            );
        }
    }
    Ok(())
}

/// `amb-can dump`.
async fn dump(
    bus: BusSpec,
    count: Option<u64>,
    idle_timeout: Option<f64>,
    ready_file: Option<PathBuf>,
    fail_on_loss: bool,
) -> Result<()> {
    let mut b = Bus::open(&bus, BusOptions::default()).await?;
    touch(&ready_file)?;
    let iface = bus.iface_name().to_string();
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut n = 0u64;
    let mut missed = 0u64;
    while count.is_none_or(|c| n < c) {
        let item = match idle_timeout {
            Some(t) => match tokio::time::timeout(Duration::from_secs_f64(t), b.recv()).await {
                Ok(r) => r?,
                Err(_) => break,
            },
            None => b.recv().await?,
        };
        let (ts, frame) = match item {
            BusItem::Frame(r) => (r.timestamp_ns, KernelFrame::Data(r.frame)),
            BusItem::Event(can_protocol::BusEvent::ErrorFrame {
                class,
                data,
                timestamp_ns,
            }) => (timestamp_ns, KernelFrame::Error { class, data }),
            // Events go into the log as comments where they happened, and to stderr.
            BusItem::Event(e) => {
                if let can_protocol::BusEvent::Missed { frames, .. } = e {
                    missed += frames;
                    DUMP_MISSED.store(missed, std::sync::atomic::Ordering::Relaxed);
                }
                eprintln!("amb-can dump: {e}");
                writeln!(out, "# {e}")?;
                out.flush()?;
                continue;
            }
        };
        writeln!(
            out,
            "{}",
            format_record(&LogRecord {
                timestamp_us: ts / 1000,
                iface: iface.clone(),
                frame
            })
        )?;
        out.flush()?;
        n += 1;
    }
    if missed > 0 {
        eprintln!("amb-can dump: missed {missed} frames in all: the record has holes");
        if fail_on_loss {
            bail!("missed {missed} frames (--fail-on-loss)");
        }
    }
    Ok(())
}

/// `amb-can signal`.
async fn signal(
    bus: BusSpec,
    message: String,
    values: Vec<String>,
    counter: u8,
    dbc: Option<PathBuf>,
) -> Result<()> {
    let cat = match &dbc {
        Some(p) => Catalog::from_file(p)?,
        None => Catalog::amb().clone(),
    };
    let mut pairs = Vec::new();
    for v in &values {
        let (name, value) = v
            .split_once('=')
            .with_context(|| format!("'{v}': expected SIGNAL=VALUE"))?;
        let value: f64 = value
            .parse()
            .with_context(|| format!("'{v}': '{value}' is not a number"))?;
        pairs.push((name, value));
    }
    let f = can_protocol::bench::encode_named(&cat, &message, &pairs, counter)?;
    let mut b = Bus::open(&bus, BusOptions::default()).await?;
    b.send(&f).await?;
    println!("{}", can_protocol::candump::format_frame(&f));
    Ok(())
}

/// `amb-can play`.
async fn play(bus: BusSpec, log: PathBuf, fast: bool, no_wait: bool) -> Result<()> {
    let file = std::fs::File::open(&log).with_context(|| format!("opening {}", log.display()))?;
    // Streamed: a log of any length plays in constant memory; a bad line stops the
    // replay there, named.
    let recs = LogReader::new(BufReader::new(file), &log.display().to_string());
    let opts = BusOptions {
        pace_to_readers: !no_wait,
        ..BusOptions::default()
    };
    let mut b = Bus::open(&bus, opts).await?;
    let start = tokio::time::Instant::now();
    let mut t0 = None;
    let mut sent = 0usize;
    for r in recs {
        let r = r?;
        let t0 = *t0.get_or_insert(r.timestamp_us);
        if let KernelFrame::Data(f) = r.frame {
            sent += 1;
            if !fast {
                tokio::time::sleep_until(
                    start + Duration::from_micros(r.timestamp_us.saturating_sub(t0)),
                )
                .await;
            }
            b.send(&f).await?;
        }
    }
    delivered(&b, sent)?;
    Ok(())
}

/// `amb-can decode`.
fn decode(log: PathBuf, dbc: Option<PathBuf>) -> Result<()> {
    let owned;
    let cat = match dbc {
        Some(p) => {
            owned = Catalog::from_file(&p)?;
            &owned
        }
        None => Catalog::amb(),
    };
    let file = std::fs::File::open(&log).with_context(|| format!("opening {}", log.display()))?;
    for r in LogReader::new(BufReader::new(file), &log.display().to_string()) {
        let r = r?;
        let KernelFrame::Data(f) = r.frame else {
            continue;
        };
        let ts = format!(
            "({}.{:06})",
            r.timestamp_us / 1_000_000,
            r.timestamp_us % 1_000_000
        );
        match cat.decode(&f) {
            Ok((m, vals)) => {
                let body: Vec<String> = m
                    .signals
                    .iter()
                    .zip(&vals)
                    .map(|(s, v)| {
                        format!(
                            "{}={}{}",
                            s.name,
                            v,
                            if s.unit.is_empty() {
                                String::new()
                            } else {
                                format!(" {}", s.unit)
                            }
                        )
                    })
                    .collect();
                println!("{ts} {} {}: {}", r.iface, m.name, body.join(", "));
            }
            Err(e) => println!(
                "{ts} {} {}: {e}",
                r.iface,
                can_protocol::candump::format_frame(&f)
            ),
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    // Errors print as one line, status 1, as in every amb-hil binary (see shell::run_main).
    can_protocol::shell::run_main(try_main)
}

/// Frames a dump has missed so far (for its verdict when a signal stops it).
static DUMP_MISSED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

fn try_main() -> Result<()> {
    let cli = Cli::parse();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start runtime")?;
    rt.block_on(async {
        use tokio::signal::unix::{signal, SignalKind};
        let (mut int, mut term) = (
            signal(SignalKind::interrupt()).context("SIGINT handler")?,
            signal(SignalKind::terminate()).context("SIGTERM handler")?,
        );
        // Ctrl-C or SIGTERM ends a command as candump ends: at once, exit status 0, and the
        // bus node left cleanly (its files removed when the command's future is dropped).
        // A dump asked to fail on loss still does when it is stopped.
        let fail_on_loss = matches!(
            cli.cmd,
            Cmd::Dump {
                fail_on_loss: true,
                ..
            }
        );
        let stopped = || {
            let missed = DUMP_MISSED.load(std::sync::atomic::Ordering::Relaxed);
            if fail_on_loss && missed > 0 {
                eprintln!("amb-can dump: missed {missed} frames in all: the record has holes");
                bail!("missed {missed} frames (--fail-on-loss)");
            }
            Ok(())
        };
        tokio::select! {
            r = run(cli) => r,
            _ = int.recv() => stopped(),
            _ = term.recv() => stopped(),
        }
    })
}
