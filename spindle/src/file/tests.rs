use super::*;

fn with(replace: &str, by: &str) -> Result<Spindle, SpindleError> {
    assert!(NOMINAL_TOML.contains(replace), "{replace}");
    Spindle::from_toml_str(&NOMINAL_TOML.replacen(replace, by, 1), "test.toml")
}

#[test]
fn settings_replace_add_and_name_bad_keys() {
    #[derive(serde::Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    struct T {
        a: f64,
        b: B,
    }
    #[derive(serde::Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    struct B {
        shape: String,
        n: Option<u32>,
    }
    let text = "a = 1.0\n[b]\nshape = \"paper\"\n";
    let set: Vec<Setting> = ["b.shape=windowed", "b.n = 3", "a=2.5"]
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    let t: T = parse_toml_with(text, "t.toml", &set).unwrap();
    assert_eq!((t.a, t.b.shape.as_str(), t.b.n), (2.5, "windowed", Some(3)));
    assert_eq!(set[0].to_string(), "b.shape=\"windowed\"");
    let e = parse_toml_with::<T>(text, "t.toml", &["b.colour=1".parse().unwrap()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("t.toml") && e.contains("colour"), "{e}");
    let e = parse_toml_with::<T>(text, "t.toml", &["a.x=1".parse().unwrap()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("`a.x`") && e.contains("not a table"), "{e}");
    assert!("noequals".parse::<Setting>().is_err());
    assert!("a..b=1".parse::<Setting>().is_err());
    let table: toml::Table = toml::from_str("[x.y]\nz = 1\n[w]\nv = \"s\"").unwrap();
    let flat: Vec<String> = flatten_settings(&table)
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(flat, ["w.v=\"s\"", "x.y.z=1"]);
}

#[test]
fn negative_mass_names_file_and_key() {
    let e = with("mass_kg = 10.0", "mass_kg = -1.0")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("test.toml") && e.contains("rotor.mass_kg"),
        "{e}"
    );
}

#[test]
fn magnets_that_do_not_surround_the_rotor_are_rejected() {
    // Three at one angle, and all on the upper half (gaps 90°, 90°, 180°): some radial
    // direction cannot be pushed to by attraction alone.
    for angles in [
        "[0.0, 0.0, 0.0]",
        "[0.0, 90.0, 270.0]",
        "[0.0, 90.0, 180.0]",
    ] {
        let e = with(
            "magnet_angles_deg = [0.0, 120.0, 240.0]",
            &format!("magnet_angles_deg = {angles}"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("radial_bearing.magnet_angles_deg") && e.contains("surround"),
            "{angles}: {e}"
        );
    }
    // Not symmetric, but around the rotor: accepted.
    assert!(with(
        "magnet_angles_deg = [0.0, 120.0, 240.0]",
        "magnet_angles_deg = [0.0, 100.0, 230.0]"
    )
    .is_ok());
}

#[test]
fn gap_not_larger_than_backup_clearance_is_rejected() {
    let e = with("radial_clearance_mm = 0.25", "radial_clearance_mm = 0.5")
        .unwrap_err()
        .to_string();
    assert!(e.contains("backup_bearing.radial_clearance_mm"), "{e}");
}

#[test]
fn unknown_key_and_wrong_type_give_line() {
    let e = with("mass_kg = 10.0", "mass_kg = 10.0\nmas_kg = 3")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("test.toml") && e.contains("line 10") && e.contains("mas_kg"),
        "{e}"
    );
    let e = with("edges = 2", "edges = \"two\"")
        .unwrap_err()
        .to_string();
    assert!(e.contains("line") && e.contains("test.toml"), "{e}");
}

#[test]
fn unknown_probe_and_bad_layout() {
    let e = with("probe = \"rear_z\"", "probe = \"rear_q\"")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("sensors.runout[5].probe") && e.contains("rear_q"),
        "{e}"
    );
    let e = with("tool_x_m = 0.30", "tool_x_m = 0.40")
        .unwrap_err()
        .to_string();
    assert!(e.contains("layout.tool_x_m") && e.contains("beyond"), "{e}");
    let e = with("front_sensor_x_m = 0.22", "front_sensor_x_m = -0.22")
        .unwrap_err()
        .to_string();
    assert!(e.contains("layout.front_sensor_x_m"), "{e}");
}

#[test]
fn missing_file_is_an_error_naming_it() {
    let e = Spindle::from_file(Path::new("/nonexistent/spindle.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/spindle.toml"), "{e}");
}
