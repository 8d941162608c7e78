use super::*;

#[test]
fn amb_catalog_compiles_with_expected_shape() {
    let c = Catalog::amb();
    assert_eq!(c.messages().len(), 21);
    let s = c.message("FD_SENS").unwrap();
    assert!(s.fd);
    assert_eq!(s.len, 32);
    assert!(s.e2e.is_some());
    assert!(
        c.messages().iter().all(|m| m.e2e.is_some()),
        "every bench frame is protected"
    );
    assert_eq!(c.profile_messages("classic").count(), 6);
    assert_eq!(c.profile_messages("fd").count(), 2);
    // The displacement LSB the issue requires.
    for m in c.messages() {
        for sg in &m.signals {
            if sg.name.starts_with("Pos") && sg.unit == "m" {
                assert!(sg.resolution() <= 0.1e-6 + 1e-15, "{}.{}", m.name, sg.name);
            }
        }
    }
}

/// Hand-worked Intel and Motorola layouts (values checked against the DBC bit numbering
/// described in Vector's DBC specification, independent of this code).
#[test]
fn intel_and_motorola_hand_examples() {
    let dbc = r#"VERSION ""
NS_ :
BS_:
BU_: A
BO_ 100 T: 8 A
 SG_ intel12 : 4|12@1+ (1,0) [0|4095] "" A
 SG_ moto12 : 23|12@0+ (1,0) [0|4095] "" A
 SG_ moto_s : 39|8@0- (0.5,-1) [0|0] "" A
"#;
    let c = Catalog::from_dbc_str(dbc, "t.dbc").unwrap();
    let m = c.message("T").unwrap();
    let mut f = m.empty_frame();
    m.signals[0]
        .encode(f.data_mut(), f64::from(0xABC), "T")
        .unwrap();
    // Intel: start bit 4 → low nibble of value in the high nibble of byte 0.
    assert_eq!(&f.data()[0..2], &[0xC0, 0xAB]);
    m.signals[1]
        .encode(f.data_mut(), f64::from(0x123), "T")
        .unwrap();
    // Motorola: MSB at bit 23 (byte 2, bit 7) → byte 2 = 0x12, high nibble of byte 3 = 0x3.
    assert_eq!(&f.data()[2..4], &[0x12, 0x30]);
    m.signals[2].encode(f.data_mut(), -2.0, "T").unwrap();
    // (-2 - -1)/0.5 = -2 → 0xFE in byte 4.
    assert_eq!(f.data()[4], 0xFE);
    assert_eq!(m.signals[2].decode(f.data()), -2.0);
    assert_eq!(m.signals[1].decode(f.data()), f64::from(0x123));
    assert_eq!(m.signals[0].decode(f.data()), f64::from(0xABC));
}

#[test]
fn out_of_range_is_a_typed_error_naming_signal() {
    let m = Catalog::amb().message("FD_DUTY").unwrap();
    let mut f = m.empty_frame();
    let s = m.signal("Duty3").unwrap();
    let e = s.encode(f.data_mut(), 1.5, &m.name).unwrap_err();
    assert!(e.to_string().contains("FD_DUTY.Duty3"), "{e}");
    assert!(s.encode(f.data_mut(), f64::NAN, &m.name).is_err());
    assert!(s.encode(f.data_mut(), 1.0, &m.name).is_ok());
}

/// Above 53 bits 2^n − 1 is no float: the largest encodable raw value is the float just below
/// 2^n (2^60 − 2^7 for 60 bits), and 2^n itself is out of range. (It used to pass the check
/// and encode as 0, or as −2^59 for the signed signal.)
#[test]
fn wide_integer_signals_encode_their_largest_value_and_refuse_the_power_of_two() {
    let dbc = r#"VERSION ""
NS_ :
BS_:
BU_: A
BO_ 1 M: 16 A
 SG_ u : 0|60@1+ (1,0) [0|0] "" A
 SG_ s : 64|60@1- (1,0) [0|0] "" A
BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";
BA_DEF_DEF_ "VFrameFormat" "StandardCAN";
BA_ "VFrameFormat" BO_ 1 14;
"#;
    let cat = Catalog::from_dbc_str(dbc, "wide.dbc").unwrap();
    let m = cat.message("M").unwrap();
    let (u, s) = (&m.signals[0], &m.signals[1]);
    let top_u = ((1u64 << 60) - (1 << 7)) as f64;
    let top_s = ((1u64 << 59) - (1 << 6)) as f64;
    assert_eq!((u.max, s.max, s.min), (top_u, top_s, -(2f64.powi(59))));
    let mut f = m.empty_frame();
    u.encode(f.data_mut(), top_u, &m.name).unwrap();
    s.encode(f.data_mut(), top_s, &m.name).unwrap();
    assert_eq!(u.raw_bits(f.data()), (1u64 << 60) - (1 << 7));
    assert_eq!(m.decode(&f).unwrap(), vec![top_u, top_s]);
    s.encode(f.data_mut(), -(2f64.powi(59)), &m.name).unwrap();
    assert_eq!(s.decode(f.data()), -(2f64.powi(59)));
    // One past the largest value: beyond the bits, refused.
    assert!(u.encode(f.data_mut(), 2f64.powi(60), &m.name).is_err());
    assert!(s.encode(f.data_mut(), 2f64.powi(59), &m.name).is_err());
}

#[test]
fn wrong_length_and_unknown_id_are_errors() {
    let c = Catalog::amb();
    let f = CanFrame::classic(CanId::Standard(0x100), &[0; 4]).unwrap();
    assert!(matches!(c.decode(&f), Err(CodecError::WrongLength { .. })));
    let g = CanFrame::classic(CanId::Standard(0x7FF), &[0; 8]).unwrap();
    assert!(matches!(c.decode(&g), Err(CodecError::UnknownId(_))));
    let h = CanFrame::classic(CanId::Standard(0x120), &[0; 8]).unwrap();
    assert!(matches!(c.decode(&h), Err(CodecError::WrongFormat { .. })));
}

#[test]
fn malformed_dbc_names_the_line() {
    let bad = "VERSION \"\"\nNS_ :\nBS_:\nBU_: A\nBO_ 100 T: 8 A\n SG_ x : 0|8@1+ (1,0) [0|255] \"\" A\n SG_ y : 0|8@9+ (1,0) [0|255] \"\" A\n";
    let e = Catalog::from_dbc_str(bad, "bad.dbc").unwrap_err();
    assert_eq!(e.source_name, "bad.dbc");
    assert_eq!(e.line, Some(7), "{e}");

    let overlap = "VERSION \"\"\nNS_ :\nBS_:\nBU_: A\nBO_ 100 T: 8 A\n SG_ x : 0|8@1+ (1,0) [0|255] \"\" A\n SG_ y : 4|8@1+ (1,0) [0|255] \"\" A\n";
    let e = Catalog::from_dbc_str(overlap, "o.dbc").unwrap_err();
    assert_eq!(e.line, Some(7), "{e}");
    assert!(e.message.contains("T.y"), "{e}");

    let beyond = "VERSION \"\"\nNS_ :\nBS_:\nBU_: A\nBO_ 100 T: 2 A\n SG_ x : 8|16@1+ (1,0) [0|255] \"\" A\n";
    let e = Catalog::from_dbc_str(beyond, "b.dbc").unwrap_err();
    assert_eq!(e.line, Some(6), "{e}");
}

#[test]
fn round_half_away_is_f64_round_to_the_bit() {
    let mut xs = vec![
        0.0,
        -0.0,
        0.5,
        -0.5,
        1.5,
        -1.5,
        2.5,
        -2.5,
        0.49999999999999994,
        -0.49999999999999994,
        4_503_599_627_370_495.5,
        -4_503_599_627_370_495.5,
        4_503_599_627_370_496.0,
        9_007_199_254_740_993.0,
        1e300,
        -1e300,
        f64::MIN_POSITIVE,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    // And 200 000 values over 30 decades, both signs, from a fixed xorshift sequence.
    let mut r = 0x2545_F491_4F6C_DD1Du64;
    for _ in 0..200_000 {
        r ^= r << 13;
        r ^= r >> 7;
        r ^= r << 17;
        let m = (r >> 11) as f64 / (1u64 << 53) as f64;
        let e = ((r & 0x3F) as i32) - 15;
        let s = if r & 0x40 == 0 { 1.0 } else { -1.0 };
        xs.push(s * m * 10f64.powi(e));
    }
    for x in xs {
        assert_eq!(round_half_away(x).to_bits(), x.round().to_bits(), "{x:e}");
    }
    assert!(round_half_away(f64::NAN).is_nan());
}
