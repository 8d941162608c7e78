//! Compute per control cycle of the controller (estimate → supervisor → tracking →
//! allocation → inverse force law → current loop), on real inputs: sensor sets recorded
//! from the closed loop with the emulated spindle (hovering, and tracking the paper's
//! operating point). The controller is deterministic, so replaying the recorded inputs into
//! a snapshot taken before them reproduces the same closed-loop cycles. p50/p99 from
//! individually timed cycles; criterion's statistics for the mean. Goal: p99 ≤ 3 µs.

// criterion_group! expands to an undocumented `pub fn`.
#![allow(missing_docs)]

use amb_tests::Loop;
use can_protocol::mapping::{MappedCodec, Received};
use can_protocol::{Catalog, DutySet, Profile, ProfileCodec};
use controller::{Command, Controller, Input};
use criterion::{black_box, criterion_group, criterion_main, Criterion};
use std::time::Instant;

/// (controller snapshot, the inputs it then saw); `prefilter`: with the harmonic prefilter
/// (the FD default: recorded while it identifies, or with its correction in place when
/// learning too); `learn`: with the learning compensation (runout identified in hover, then
/// learning while tracking); `cut`: cutting at f_z = L with the cutting-force feed-forward
/// (HOST_CUT to the controller, the board to the plant).
fn record(track: bool, prefilter: bool, learn: bool, cut: bool) -> (Controller, Vec<Input>) {
    let mut l = Loop::new(Profile::Fd, 1);
    if prefilter {
        l.ctl
            .enable_prefilter(controller::prefilter::PrefilterConfig::default());
    }
    if learn {
        l.ctl
            .enable_learning(controller::learning::LearningConfig::default());
    }
    l.ctl.command(Command::Levitate);
    l.plant.inputs.speed_setpoint = plant_emulator::process::rpm(100.0);
    l.run(if learn { 2.2 } else { 1.5 });
    if track {
        l.ctl.command(Command::TrackOn {
            compensate: true,
            start_angle: 0.0,
            ramp_time: 0.05,
        });
        // With the prefilter and learning: past the prefilter's three revolutions (1.8 s at
        // 100 rpm after the ramp), so that its correction is in place and the learner learns.
        l.run(if prefilter && learn { 3.0 } else { 0.8 });
    }
    if cut {
        let feed = 0.785 / 60.0;
        l.plant.start_cut(feed);
        l.ctl.command(Command::Cut(controller::cutting::CutPlan {
            feed,
            depth: l.plant.model.spindle.workpiece.depth_of_cut,
            approach: spindle::workpiece::APPROACH,
        }));
        // Into the board: 1 mm of approach at 13 mm/s, then a few passes.
        l.run(0.3);
    }
    let snapshot = l.ctl.clone();
    let mut inputs = Vec::new();
    l.recorder = Some(Vec::new());
    l.run(1.0);
    inputs.extend(l.recorder.take().unwrap());
    (snapshot, inputs)
}

fn percentiles(name: &str, snap: &Controller, inputs: &[Input]) {
    let mut t = Vec::with_capacity(inputs.len() * 20);
    for _ in 0..20 {
        let mut c = snap.clone();
        for i in inputs {
            let t0 = Instant::now();
            black_box(c.step(black_box(i)));
            t.push(t0.elapsed().as_nanos() as f64 * 1e-3);
        }
        assert_eq!(
            format!("{:?}", c.state()),
            if name.starts_with("tracking") {
                "Tracking"
            } else {
                "Hover"
            }
        );
    }
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let q = |p: f64| t[((t.len() as f64) * p) as usize];
    println!(
        "controller cycle, {name}: {} cycles timed one by one: p50 {:.2} µs, p99 {:.2} µs, max {:.1} µs",
        t.len(),
        q(0.5),
        q(0.99),
        t[t.len() - 1]
    );
}

fn bench(cr: &mut Criterion) {
    let (hover, hin) = record(false, false, false, false);
    let (track, tin) = record(true, false, false, false);
    let (ident, iin) = record(true, true, false, false);
    let (learn, lin) = record(true, true, true, false);
    let (cut, cin) = record(true, true, true, true);
    percentiles("hover", &hover, &hin);
    percentiles("tracking", &track, &tin);
    percentiles("tracking, the prefilter identifying", &ident, &iin);
    percentiles(
        "tracking with the prefilter's correction and learning (150 harmonics)",
        &learn,
        &lin,
    );
    percentiles(
        "tracking, prefilter, learning and cutting-force feed-forward (every part on)",
        &cut,
        &cin,
    );
    let mut c = track.clone();
    let mut k = 0;
    cr.bench_function("controller cycle (tracking, FD)", |b| {
        b.iter(|| {
            if k == tin.len() {
                k = 0;
                c = track.clone();
            }
            let o = c.step(black_box(&tin[k]));
            k += 1;
            black_box(o)
        })
    });
    // What the process does per sensor frame: decode via the mapping, cycle, encode duties.
    let cat = Catalog::amb();
    let pc = ProfileCodec::new(cat, Profile::Fd).unwrap();
    let mut mapped = MappedCodec::new(cat, &MappedCodec::builtin(Profile::Fd)).unwrap();
    let mut frames = Vec::new();
    let mut out = Vec::new();
    let mut c = track.clone();
    let mut k = 0;
    let mut counter = 0u8;
    cr.bench_function(
        "controller sensor frame → duty frame (FD, mapping codec)",
        |b| {
            b.iter(|| {
                if k == tin.len() {
                    k = 0;
                    c = track.clone();
                }
                counter = counter.wrapping_add(1);
                frames.clear();
                pc.encode_sensors(&tin[k].sensors, counter, &mut frames)
                    .unwrap();
                let mut fresh = false;
                for f in &frames {
                    fresh |= mapped.receive(f, 0.0) == Received::Complete;
                }
                let o = c.step(&Input {
                    sensors: *mapped.sensors(),
                    fresh,
                    dc_link: 48.0,
                });
                k += 1;
                out.clear();
                mapped.encode_duties(&DutySet { duties: o.duties }, counter, &mut out);
                black_box(&out);
            })
        },
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
