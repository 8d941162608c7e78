//! The plant speaking a foreign drive's frame layout (`--layout`): drive B of
//! `plant-emulator/examples/drive-b/layout.toml`, its frames checked byte by byte against a
//! hand encoding of drive-b.dbc (Motorola byte order, µm, mA, percent, no E2E), and its
//! mapping the same as the controller's for that drive.

use can_protocol::mapping::{MappedCodec, Received};
use can_protocol::{CanFrame, CanId, DutySet, SensorSet};
use std::path::PathBuf;

fn example(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn layout() -> MappedCodec {
    plant_emulator::process::load_layout(&example("examples/drive-b/layout.toml")).unwrap()
}

#[test]
fn the_drive_side_sends_drive_bs_frames_as_its_dbc_lays_them_out() {
    let m = layout();
    let mut s = SensorSet::hovering();
    s.positions = [12.3e-6, -4.5e-6, 0.0, 100.0e-6, -0.1e-6];
    s.currents = [2.19, 1.18, 1.18, -0.5, 0.0, 0.0, 0.0, 0.0];
    s.encoder_count = 4321;
    s.encoder_index = true;
    s.valid = true;
    s.bridge_enable = 0xFF;
    s.drive_fault = 0;
    let mut out = Vec::new();
    m.encode_sensors(&s, 48.0, 7, &mut out);
    let ids: Vec<u32> = out.iter().map(|f| f.id().raw()).collect();
    // DRV_POS, DRV_AUX, DRV_CUR_A, then the trigger DRV_CUR_B last.
    assert_eq!(ids, [0x210, 0x211, 0x212, 0x213]);
    // By hand from drive-b.dbc: FrontY 7|16@0- (0.1 µm) = 123 → 00 7B; FrontZ −45 → FF D3;
    // RearY 0; RearZ 1000 → 03 E8 (Motorola: the most significant byte first).
    assert_eq!(
        out[0].data(),
        [0x00, 0x7B, 0xFF, 0xD3, 0x00, 0x00, 0x03, 0xE8]
    );
    // Axial −1 → FF FF; Encoder 23|16 = 4321 → 10 E1; Index bit 32 and ProbesOk bit 33 in
    // byte 4 (bits 0 and 1) = 03; Enable 47|8 → FF; Fault 0; Link 63|8 (0.25 V) 192 → C0.
    assert_eq!(
        out[1].data(),
        [0xFF, 0xFF, 0x10, 0xE1, 0x03, 0xFF, 0x00, 0xC0]
    );
    // I1 2190 mA → 08 8E; I2, I3 1180 → 04 9C; I4 −500 → FE 0C.
    assert_eq!(
        out[2].data(),
        [0x08, 0x8E, 0x04, 0x9C, 0x04, 0x9C, 0xFE, 0x0C]
    );
    // The controller's side of the same mapping (its example file's [mapping] over drive B's
    // DBC) reads back what the drive's side wrote.
    let text =
        std::fs::read_to_string(example("../controller/examples/drive-b/drive-b.toml")).unwrap();
    let table = text.parse::<toml::Table>().unwrap()["mapping"].clone();
    let mapping: can_protocol::mapping::MappingFile = table.try_into().unwrap();
    let cat =
        can_protocol::Catalog::from_file(&example("../controller/examples/drive-b/drive-b.dbc"))
            .unwrap();
    let mut rx = MappedCodec::new(&cat, &mapping).unwrap();
    let last = out.iter().map(|f| rx.receive(f, 0.0)).last().unwrap();
    assert_eq!(last, Received::Complete);
    let got = rx.sensors();
    for k in 0..5 {
        assert!(
            (got.positions[k] - s.positions[k]).abs() < 0.051e-6,
            "probe {k}"
        );
    }
    assert_eq!(got.encoder_count, 4321);
}

#[test]
fn the_drive_side_takes_drive_bs_duty_frames() {
    let m = layout();
    // CTL_PWM_A by hand: Pwm1 12.34 % = 1234 → 04 D2; Pwm2 −100 % = −10000 → D8 F0;
    // Pwm3 0; Pwm4 0.01 % → 00 01.
    let f = CanFrame::classic(
        CanId::standard(0x220).unwrap(),
        &[0x04, 0xD2, 0xD8, 0xF0, 0x00, 0x00, 0x00, 0x01],
    )
    .unwrap();
    let mut d = DutySet::default();
    let (k, counter) = m.decode_duties(&f, &mut d).unwrap();
    assert_eq!((k, counter), (0, None), "the first duty message, no E2E");
    let want = [0.1234, -1.0, 0.0, 0.0001];
    for (j, w) in want.iter().enumerate() {
        assert!((d.duties[j] - w).abs() < 1e-12, "duty{}", j + 1);
    }
    assert_eq!(m.duty_frames(), 2);
    // A frame of the wrong length is refused, not taken.
    let short = CanFrame::classic(CanId::standard(0x220).unwrap(), &[0; 4]).unwrap();
    assert!(m.decode_duties(&short, &mut d).is_err());
}

#[test]
fn the_plants_and_the_controllers_drive_b_mappings_are_one() {
    // The drive's side and the controller's side describe the same drive: the mapping tables
    // of the two example files must not drift apart.
    let table = |rel: &str| -> toml::Value {
        let text = std::fs::read_to_string(example(rel)).unwrap();
        text.parse::<toml::Table>().unwrap()["mapping"].clone()
    };
    assert_eq!(
        table("examples/drive-b/layout.toml"),
        table("../controller/examples/drive-b/drive-b.toml")
    );
}
