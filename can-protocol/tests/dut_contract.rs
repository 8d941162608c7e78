//! docs/dut.md, the contract of a foreign controller, checked against amb.dbc: every row of
//! its frame tables names a message of the catalog with its id, length and sender, and each
//! profile's table lists exactly that profile's control frames (the ones a DUT must read and
//! write) plus the frames every profile shares.

use can_protocol::Catalog;
use std::collections::BTreeSet;

/// The rows of the table after `<!-- frames:NAME -->`: (message, id, bytes, sender, DUT).
fn table(doc: &str, name: &str) -> Vec<[String; 5]> {
    let marker = format!("<!-- frames:{name} -->");
    let at = doc
        .find(&marker)
        .unwrap_or_else(|| panic!("docs/dut.md has no {marker}"));
    doc[at + marker.len()..]
        .lines()
        .skip_while(|l| l.trim().is_empty())
        .take_while(|l| l.starts_with('|'))
        .skip(2) // header and rule
        .map(|l| {
            let cells: Vec<String> = l
                .trim()
                .trim_matches('|')
                .split('|')
                .map(|c| c.trim().to_string())
                .collect();
            assert_eq!(cells.len(), 5, "docs/dut.md {name}: row {l}");
            [
                cells[0].clone(),
                cells[1].clone(),
                cells[2].clone(),
                cells[3].clone(),
                cells[4].clone(),
            ]
        })
        .collect()
}

fn doc() -> String {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/dut.md");
    std::fs::read_to_string(p).expect("docs/dut.md")
}

#[test]
fn every_frame_row_of_the_contract_is_the_catalogs() {
    let cat = Catalog::amb();
    let doc = doc();
    for name in ["fd", "classic", "common"] {
        let rows = table(&doc, name);
        assert!(!rows.is_empty(), "{name}: empty table");
        for [msg, id, bytes, sender, dut] in rows {
            let m = cat
                .message(&msg)
                .unwrap_or_else(|e| panic!("docs/dut.md {name}: {msg}: {e}"));
            assert_eq!(
                id,
                format!("0x{:03X}", m.id.raw()),
                "docs/dut.md {name}: {msg} id"
            );
            assert_eq!(bytes, m.len.to_string(), "docs/dut.md {name}: {msg} bytes");
            assert_eq!(
                Some(sender.as_str()),
                m.transmitter.as_deref(),
                "docs/dut.md {name}: {msg} sender"
            );
            // What the DUT does follows from who sends it: it writes the controller's frames
            // and reads the others'.
            let want = if sender == "CTL" { "write" } else { "read" };
            assert!(
                dut == format!("{want}s") || dut == format!("may {want}"),
                "docs/dut.md {name}: {msg}: '{dut}' for a frame {sender} sends"
            );
        }
    }
}

#[test]
fn each_profile_table_lists_exactly_its_control_frames_as_required() {
    let cat = Catalog::amb();
    let doc = doc();
    for profile in ["fd", "classic"] {
        let rows = table(&doc, profile);
        let required: BTreeSet<String> = rows
            .iter()
            .filter(|r| r[4] == "reads" || r[4] == "writes")
            .map(|r| r[0].clone())
            .collect();
        let control: BTreeSet<String> = cat
            .profile_messages(profile)
            .map(|m| m.name.clone())
            .collect();
        assert_eq!(
            required, control,
            "docs/dut.md {profile}: the frames a DUT must read and write"
        );
    }
    // The heartbeats a DUT must exchange and the mode command it must obey are required in
    // the common table.
    let common = table(&doc, "common");
    for (msg, dut) in [
        ("HB_CTL", "writes"),
        ("HB_PLANT", "reads"),
        ("HOST_MODE", "reads"),
    ] {
        assert!(
            common.iter().any(|r| r[0] == msg && r[4] == dut),
            "docs/dut.md common: {msg} must be '{dut}'"
        );
    }
}
