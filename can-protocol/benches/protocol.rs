//! Benchmarks: codec of each profile's sensor set, E2E check, wire-bit count, a bus.log line, and the
//! round trip between two processes on `local:` (sleeping or spinning) and on `local-sock:`
//! (with p50/p99 printed).

// criterion_group! expands to an undocumented `pub fn`.
#![allow(missing_docs)]

use std::hint::black_box;
use std::time::{Duration, Instant};

use can_protocol::bus::{Bus, BusItem, BusOptions, BusSpec};
use can_protocol::frame::{CanFrame, CanId};
use can_protocol::{e2e, wire, Catalog, DutySet, Message, Profile, ProfileCodec, SensorSet};
use criterion::{criterion_group, criterion_main, Criterion};

fn codec(c: &mut Criterion) {
    for p in [Profile::Classic, Profile::Fd] {
        let codec = ProfileCodec::new(Catalog::amb(), p).unwrap();
        let s = SensorSet::hovering();
        let mut frames = Vec::with_capacity(8);
        c.bench_function(&format!("sensor set encode+decode ({})", p.name()), |b| {
            b.iter(|| {
                frames.clear();
                codec.encode_sensors(black_box(&s), 5, &mut frames).unwrap();
                let (mut out, mut d) = (SensorSet::default(), DutySet::default());
                for f in &frames {
                    codec.decode(f, &mut out, &mut d).unwrap();
                }
                black_box(out)
            })
        });
    }
    let m = Catalog::amb().message("FD_SENS").unwrap();
    let mut f = m.empty_frame();
    e2e::protect(m, &mut f, 3);
    c.bench_function("E2E verify (FD_SENS, 32 B)", |b| {
        b.iter(|| black_box(e2e::verify(m, black_box(&f))))
    });
    c.bench_function("wire bits (FD_SENS, 32 B)", |b| {
        b.iter(|| black_box(wire::frame_bits(black_box(&f))))
    });
    // The two telemetry frames sent every lockstep period, each on its sender's critical path.
    telemetry_encode::<can_protocol::messages::TelPlant>(c);
    telemetry_encode::<can_protocol::messages::TelCtl>(c);
    // One bus.log line of a 64-byte FD frame (the telemetry's), stamped as lockstep logs
    // are (simulated seconds, a few digits): the recorder writes four lines a lockstep
    // period, beside plant and controller on the same two cores.
    let tel = CanFrame::fd(CanId::Standard(0x300), &[0xA5; 64], true).unwrap();
    let mut log = can_protocol::candump::LogWriter::new(std::io::sink());
    c.bench_function("bus.log line (FD, 64 B)", |b| {
        b.iter(|| log.write_frame(black_box(1_234_567_890), "paper_compensated", &tel))
    });
}

/// Encoding message `M` (typed, E2E-protected), 64 messages in turn whose values are spread
/// over each signal's range (a value table's first code): a run's values change every
/// period, so the rounding's branches see no repeating pattern.
fn telemetry_encode<M: Message>(c: &mut Criterion) {
    let m = M::def();
    let mut seed = 0x2545_f491_4f6c_dd1d_u64;
    const N: usize = 64;
    let msgs: Vec<M> = (0..N)
        .map(|_| {
            let values: Vec<f64> = m
                .signals
                .iter()
                .map(|s| match s.values.first() {
                    Some(&(code, _)) => code as f64,
                    None => {
                        // xorshift64: a uniform fraction of the range.
                        seed ^= seed << 13;
                        seed ^= seed >> 7;
                        seed ^= seed << 17;
                        let u = (seed >> 11) as f64 / (1u64 << 53) as f64;
                        s.min * (1.0 - u) + s.max * u
                    }
                })
                .collect();
            M::from_values(&values).unwrap()
        })
        .collect();
    let mut k = 0;
    c.bench_function(
        &format!(
            "{} encode ({} signals, varied values)",
            m.name,
            m.signals.len()
        ),
        |b| {
            b.iter(|| {
                k = (k + 1) % N;
                black_box(black_box(&msgs[k]).encode(7))
            })
        },
    );
}

/// Round trip between this process and an `amb-can echo` on `spec`'s transport, both sides
/// spinning `spin_us` before they sleep (0: sleep at once, woken by the transport).
fn round_trip_on(c: &mut Criterion, scheme: &str, spin_us: u32) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let name = format!("bench-rt-{}-{scheme}-{spin_us}", std::process::id());
    let spec: BusSpec = format!("{scheme}:{name}").parse().unwrap();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_amb-can"))
        .args(["echo", &spec.to_string(), "--spin-us", &spin_us.to_string()])
        .spawn()
        .expect("amb-can");
    let opts = BusOptions {
        spin: Duration::from_micros(u64::from(spin_us)),
        ..BusOptions::default()
    };
    let mut bus = rt.block_on(Bus::open(&spec, opts)).unwrap();
    let frame = CanFrame::fd(CanId::Standard(0x120), &[0x5A; 32], true).unwrap();
    let one = |bus: &mut Bus| -> Option<Duration> {
        rt.block_on(async {
            let t = Instant::now();
            bus.send(&frame).await.unwrap();
            loop {
                match tokio::time::timeout(Duration::from_millis(100), bus.recv()).await {
                    Ok(Ok(BusItem::Frame(_))) => return Some(t.elapsed()),
                    Ok(_) => {}
                    Err(_) => return None,
                }
            }
        })
    };
    // Until the echo has joined and answers.
    let mut answered = 0;
    for _ in 0..10_000 {
        if one(&mut bus).is_some() {
            answered += 1;
            if answered == 100 {
                break;
            }
        }
    }
    assert_eq!(answered, 100, "the echo on {spec} never answered");
    let mut samples = Vec::new();
    let label = format!("{scheme}: round trip, 2 processes, spin {spin_us} us (FD 32 B)");
    c.bench_function(&label, |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                let d = one(&mut bus).expect("echo answers");
                samples.push(d);
                total += d;
            }
            total
        })
    });
    samples.sort();
    if !samples.is_empty() {
        let q = |p: f64| samples[((samples.len() - 1) as f64 * p) as usize].as_secs_f64() * 1e6;
        println!(
            "{label}: over {} samples: p50 {:.1} us, p99 {:.1} us, max {:.1} us",
            samples.len(),
            q(0.5),
            q(0.99),
            q(1.0)
        );
    }
    // A clean stop (SIGTERM): the echo removes its node files, and this process, the last
    // node, then the bus directory (a SIGKILLed echo left one per bench run).
    // SAFETY: kill(2) on the pid of our own child.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let end = Instant::now() + Duration::from_secs(5);
    while child.try_wait().ok().flatten().is_none() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = child.kill();
    let _ = child.wait();
    drop(bus);
}

fn round_trip(c: &mut Criterion) {
    round_trip_on(c, "local", 0);
    round_trip_on(
        c,
        "local",
        can_protocol::bus::LOCKSTEP_SPIN.as_micros() as u32,
    );
    round_trip_on(c, "local-sock", 0);
}

criterion_group!(benches, codec, round_trip);
criterion_main!(benches);
