//! `inprocess-loop`: plant physics and controller library in one process, joined through real
//! frames ([`amb_tests::Loop`]), run for a given simulated time the way the paper scenario
//! runs (lift-off, hover at 100 rpm, compensated tracking) — the baseline `hil bench` sets
//! the process runs against. Prints one JSON object: simulated and wall time, real-time
//! factor.

use std::time::Instant;

use amb_tests::Loop;
use can_protocol::Profile;
use controller::Command;

fn main() -> std::process::ExitCode {
    let mut args = std::env::args().skip(1);
    let mut seconds = 6.8;
    let mut profile = Profile::Fd;
    while let Some(a) = args.next() {
        let v = args.next();
        let parsed = match (a.as_str(), v.as_deref()) {
            ("--seconds", Some(v)) => v
                .parse::<f64>()
                .ok()
                .filter(|s| s.is_finite() && *s > 1.0 && *s <= 3600.0)
                .map(|s| seconds = s),
            ("--profile", Some(v)) => v.parse::<Profile>().ok().map(|p| profile = p),
            _ => None,
        };
        if parsed.is_none() {
            eprintln!(
                "inprocess-loop: bad argument '{a}' (usage: inprocess-loop [--seconds S in \
                 (1, 3600]] [--profile fd|classic])"
            );
            return std::process::ExitCode::from(2);
        }
    }
    let t0 = Instant::now();
    let mut l = Loop::new(profile, 1);
    l.ctl.command(Command::Levitate);
    l.plant.inputs.speed_setpoint = plant_emulator::process::rpm(100.0);
    l.run(1.0);
    l.ctl.command(Command::TrackOn {
        compensate: true,
        start_angle: 0.0,
        ramp_time: 0.05,
    });
    l.run(seconds - 1.0);
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "{{\"sim_time_s\": {seconds}, \"wall_time_s\": {wall}, \"real_time_factor\": {}}}",
        seconds / wall
    );
    std::process::ExitCode::SUCCESS
}
