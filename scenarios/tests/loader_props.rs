//! Fuzzing the TOML loaders (issue 13): the scenario file, the spindle file, the controller
//! configuration and the plant file, each corrupted as a careless or hostile user would — one byte changed, or one
//! number replaced by a value no unit allows — load or fail with an error that names the file,
//! and never panic. 10⁴ cases per property in CI; `PROPTEST_CASES=1000000` for the README's
//! long run.

use proptest::prelude::*;
use std::path::Path;

/// The paper scenario, as the catalog has it.
const SCENARIO: &str = include_str!("../catalog/paper_compensated.toml");

/// Byte offsets of the numbers of `text` (a digit not inside a word): where a value is
/// replaced.
fn number_starts(text: &str) -> Vec<usize> {
    let b = text.as_bytes();
    (0..b.len())
        .filter(|&i| {
            b[i].is_ascii_digit()
                && (i == 0
                    || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'.' || b[i - 1] == b'_'))
        })
        .collect()
}

/// `text` with the number starting at `at` replaced by `with`.
fn replace_number(text: &str, at: usize, with: &str) -> String {
    let b = text.as_bytes();
    let mut end = at;
    while end < b.len() && (b[end].is_ascii_alphanumeric() || b[end] == b'.' || b[end] == b'_') {
        end += 1;
    }
    format!("{}{with}{}", &text[..at], &text[end..])
}

/// `text` with the byte at `pos` replaced by the printable `b` (lossy where it splits a
/// multi-byte character, as a corrupted file would be read).
fn mutate_byte(text: &str, pos: usize, b: u8) -> String {
    let mut t = text.as_bytes().to_vec();
    let pos = pos % t.len();
    t[pos] = b;
    String::from_utf8_lossy(&t).into_owned()
}

/// Values that no key of these files accepts everywhere.
const BAD_NUMBERS: &[&str] = &["nan", "inf", "-inf", "-1", "0", "1e308", "-1e308", "1e-320"];

/// Load a scenario; its error, if any, must name the file.
fn scenario(text: &str) -> Result<(), TestCaseError> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("catalog/fuzzed.toml");
    if let Err(e) = scenarios::scenario::Scenario::from_toml_str(text, &path) {
        prop_assert!(e.to_string().contains("fuzzed.toml"), "{e}");
    }
    Ok(())
}

/// Load a spindle file; its error, if any, must name the file.
fn spindle_file(text: &str) -> Result<(), TestCaseError> {
    if let Err(e) = spindle::Spindle::from_toml_str(text, "fuzzed-spindle.toml") {
        prop_assert!(e.to_string().contains("fuzzed-spindle.toml"), "{e}");
    }
    Ok(())
}

/// Load a controller configuration; its error, if any, must name the file.
fn controller_file(text: &str) -> Result<(), TestCaseError> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    if let Err(e) =
        controller::config::ControllerConfig::parse(text, "fuzzed-controller.toml", dir, None, &[])
    {
        prop_assert!(e.to_string().contains("fuzzed-controller.toml"), "{e}");
    }
    Ok(())
}

/// Load a plant file; its error, if any, must name the file (or the spindle file it names,
/// when a changed byte uncommented that key).
fn plant_file(text: &str) -> Result<(), TestCaseError> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzzed-plant.toml");
    let bus = "local:fuzz".parse().unwrap();
    if let Err(e) = plant_emulator::process::parse_plant_file(text, &path, bus) {
        let e = format!("{e:#}");
        prop_assert!(
            e.contains("fuzzed-plant.toml") || e.contains("spindle.toml"),
            "{e}"
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: can_protocol::shell::fuzz_cases(), ..ProptestConfig::default() })]

    /// One byte of the example plant file changed.
    #[test]
    fn a_plant_file_with_a_changed_byte_loads_or_names_the_file(pos in any::<usize>(), b in 32u8..127) {
        plant_file(&mutate_byte(plant_emulator::process::EXAMPLE_TOML, pos, b))?;
    }

    /// One number of the example plant file replaced by an impossible value.
    #[test]
    fn a_plant_file_with_an_impossible_number_loads_or_names_the_file(k in any::<prop::sample::Index>(), v in prop::sample::select(BAD_NUMBERS)) {
        let text = plant_emulator::process::EXAMPLE_TOML;
        let at = number_starts(text);
        plant_file(&replace_number(text, at[k.index(at.len())], v))?;
    }

    /// One byte of the paper scenario changed.
    #[test]
    fn a_scenario_with_a_changed_byte_loads_or_names_the_file(pos in any::<usize>(), b in 32u8..127) {
        scenario(&mutate_byte(SCENARIO, pos, b))?;
    }

    /// One number of the paper scenario replaced by a value no unit allows everywhere.
    #[test]
    fn a_scenario_with_an_impossible_number_loads_or_names_the_file(k in any::<prop::sample::Index>(), v in prop::sample::select(BAD_NUMBERS)) {
        let at = number_starts(SCENARIO);
        scenario(&replace_number(SCENARIO, at[k.index(at.len())], v))?;
    }

    /// One byte of the nominal spindle file changed.
    #[test]
    fn a_spindle_file_with_a_changed_byte_loads_or_names_the_file(pos in any::<usize>(), b in 32u8..127) {
        spindle_file(&mutate_byte(spindle::NOMINAL_TOML, pos, b))?;
    }

    /// One number of the nominal spindle file replaced by an impossible value.
    #[test]
    fn a_spindle_file_with_an_impossible_number_loads_or_names_the_file(k in any::<prop::sample::Index>(), v in prop::sample::select(BAD_NUMBERS)) {
        let at = number_starts(spindle::NOMINAL_TOML);
        spindle_file(&replace_number(spindle::NOMINAL_TOML, at[k.index(at.len())], v))?;
    }

    /// One byte of the default controller configuration changed.
    #[test]
    fn a_controller_file_with_a_changed_byte_loads_or_names_the_file(pos in any::<usize>(), b in 32u8..127) {
        controller_file(&mutate_byte(controller::config::DEFAULT_TOML, pos, b))?;
    }

    /// One number of the default controller configuration replaced by an impossible value.
    #[test]
    fn a_controller_file_with_an_impossible_number_loads_or_names_the_file(k in any::<prop::sample::Index>(), v in prop::sample::select(BAD_NUMBERS)) {
        let text = controller::config::DEFAULT_TOML;
        let at = number_starts(text);
        controller_file(&replace_number(text, at[k.index(at.len())], v))?;
    }
}
