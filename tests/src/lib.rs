//! End-to-end helpers: an in-process loop of the plant physics and the controller library
//! joined through real frames (encode → decode in both directions) with the modeled
//! arrival time of docs/architecture.md §5, for fast closed-loop tests.

use can_protocol::mapping::{MappedCodec, Received};
use can_protocol::wire;
use can_protocol::{Catalog, DutySet, Profile, ProfileCodec, SensorSet};
use controller::{Controller, ControllerConfig, Input, Output};
use plant_emulator::{Plant, SensorFaults};

/// A workspace binary next to the running test's executable (`cargo test --workspace
/// --all-targets` builds every binary); a clear failure when it was not built.
pub fn bin(name: &str) -> std::path::PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target directory");
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} not built: run `cargo test --workspace --all-targets` (it builds every binary)",
        p.display()
    );
    p
}

/// Plant and controller in one process, frames in between.
pub struct Loop {
    /// The plant.
    pub plant: Plant,
    /// The controller.
    pub ctl: Controller,
    codec: ProfileCodec,
    mapped: MappedCodec,
    profile: Profile,
    counter: u8,
    /// Modeled compute time, s.
    pub compute_time: f64,
    /// Last controller output.
    pub last: Output,
    /// When set, every controller input is appended here.
    pub recorder: Option<Vec<Input>>,
}

impl Loop {
    /// Nominal plant and the default controller for a profile.
    pub fn new(profile: Profile, seed: u64) -> Loop {
        let cfg = ControllerConfig::default_for(Some(profile));
        let ctl = Controller::new(&cfg.spindle, cfg.tuning, cfg.limits, cfg.trajectory.clone());
        let cat = Catalog::amb();
        Loop {
            plant: Plant::new(&spindle::Spindle::nominal(), seed),
            ctl,
            codec: ProfileCodec::new(cat, profile).unwrap(),
            mapped: MappedCodec::new(cat, &MappedCodec::builtin(profile)).unwrap(),
            profile,
            counter: 0,
            compute_time: 20e-6,
            last: Output::default(),
            recorder: None,
        }
    }

    /// One control period.
    pub fn step(&mut self) {
        let period = self.profile.period();
        let mut set: SensorSet = self.plant.sample(&SensorFaults::default());
        set.bridge_enable = 0xFF;
        let mut frames = Vec::new();
        self.codec
            .encode_sensors(&set, self.counter, &mut frames)
            .unwrap();
        let sensor_wire = wire::wire_time(&frames, self.profile.bitrates());
        let mut fresh = false;
        for f in &frames {
            if self.mapped.receive(f, self.plant.t) == Received::Complete {
                fresh = true;
            }
        }
        let input = Input {
            sensors: *self.mapped.sensors(),
            fresh,
            dc_link: self.plant.inputs.dc_link,
        };
        if let Some(r) = &mut self.recorder {
            r.push(input);
        }
        let out = self.ctl.step(&input);
        self.last = out;
        let mut dframes = Vec::new();
        self.mapped
            .encode_duties(&DutySet { duties: out.duties }, self.counter, &mut dframes);
        self.counter = self.counter.wrapping_add(1);
        let mut d = DutySet::default();
        let mut s = SensorSet::default();
        for f in &dframes {
            self.codec.decode(f, &mut s, &mut d).unwrap();
        }
        let delay =
            sensor_wire + self.compute_time + wire::wire_time(&dframes, self.profile.bitrates());
        let t0 = self.plant.t;
        let mut arrival = vec![(t0 + delay.min(period), d)];
        self.plant.run_period(t0 + period, &mut arrival, true);
    }

    /// Run for `seconds`.
    pub fn run(&mut self, seconds: f64) {
        let n = (seconds / self.profile.period()).round() as usize;
        for _ in 0..n {
            self.step();
        }
    }
}
