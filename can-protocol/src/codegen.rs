//! The generator of [`crate::messages`]: one struct per message of `amb.dbc`, a typed field
//! per signal (the [`crate::values`] enum where the signal has a value table, `bool` for a
//! one-bit flag, `f64` in the signal's SI unit otherwise; the E2E signals are the codec's), and
//! [`crate::messages::AnyMessage`] over all of them.
//!
//! The generated file is kept in the repository rather than written by a build script: no
//! build dependency and no second compile of the DBC parser on a cold build, the code is
//! readable where it is used, and the test `generated_messages_match_amb_dbc` fails when the
//! file and `amb.dbc` differ (`AMB_CODEGEN=write cargo test -p can-protocol --lib codegen`
//! rewrites it).

use std::fmt::Write;

use crate::dbc::{Catalog, MessageDef, SignalDef, SignalKind, E2E_COUNTER_SIGNAL, E2E_CRC_SIGNAL};
use crate::values;

/// `HB_CTL` → `HbCtl`.
fn type_name(message: &str) -> String {
    message
        .split('_')
        .map(|w| {
            let mut c = w.chars();
            match c.next() {
                Some(f) => f.to_ascii_uppercase().to_string() + &c.as_str().to_ascii_lowercase(),
                None => String::new(),
            }
        })
        .collect()
}

/// `RefYAcc` → `ref_y_acc`, `ForceYF` → `force_yf`, `DcLinkVoltage` → `dc_link_voltage`.
fn field_name(signal: &str) -> String {
    let c: Vec<char> = signal.chars().collect();
    let mut out = String::new();
    for (i, &ch) in c.iter().enumerate() {
        if ch == '_' {
            out.push('_');
            continue;
        }
        if ch.is_ascii_uppercase() && i > 0 {
            let prev = c[i - 1];
            let next_lower = c.get(i + 1).is_some_and(|n| n.is_ascii_lowercase());
            if prev.is_ascii_lowercase()
                || prev.is_ascii_digit()
                || (prev.is_ascii_uppercase() && next_lower)
            {
                out.push('_');
            }
        }
        out.push(ch.to_ascii_lowercase());
    }
    out.replace("__", "_")
}

/// How a signal is typed in its struct.
enum Field {
    /// A value-table enum of [`crate::values`].
    Table(&'static str),
    /// A one-bit flag.
    Flag,
    /// A physical value in the signal's unit.
    Value,
}

fn field_of(s: &SignalDef) -> Field {
    if let Some(e) = values::enum_for(&s.values) {
        return Field::Table(e);
    }
    if s.size == 1 && s.kind == SignalKind::Unsigned && s.factor == 1.0 && s.offset == 0.0 {
        Field::Flag
    } else {
        Field::Value
    }
}

fn is_e2e(s: &SignalDef) -> bool {
    s.name == E2E_CRC_SIGNAL || s.name == E2E_COUNTER_SIGNAL
}

/// A doc comment's text on one line (DBC comments may hold quotes or newlines).
fn doc(text: &str) -> String {
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

fn message(out: &mut String, index: usize, m: &MessageDef) {
    let ty = type_name(&m.name);
    let from = m.transmitter.as_deref().unwrap_or("any node");
    let _ = writeln!(
        out,
        "/// `{}` (id {}, {} bytes{}, sent by {from}){}",
        m.name,
        m.id,
        m.len,
        if m.fd { ", CAN FD" } else { "" },
        if m.comment.is_empty() {
            ".".to_string()
        } else {
            format!(": {}", doc(&m.comment))
        }
    );
    let _ = writeln!(out, "#[derive(Clone, Copy, Debug, PartialEq)]");
    let _ = writeln!(out, "pub struct {ty} {{");
    for s in m.signals.iter().filter(|s| !is_e2e(s)) {
        let unit = if s.unit.is_empty() {
            String::new()
        } else {
            format!(" ({})", s.unit)
        };
        let comment = if s.comment.is_empty() {
            String::new()
        } else {
            format!(": {}", doc(&s.comment))
        };
        let _ = writeln!(out, "    /// `{}`{unit}{comment}", s.name);
        let t = match field_of(s) {
            Field::Table(e) => e.to_string(),
            Field::Flag => "bool".to_string(),
            Field::Value => "f64".to_string(),
        };
        let _ = writeln!(out, "    pub {}: {t},", field_name(&s.name));
    }
    let _ = writeln!(out, "}}\n");
    let _ = writeln!(out, "impl {ty} {{");
    for (i, s) in m.signals.iter().enumerate().filter(|(_, s)| !is_e2e(s)) {
        let _ = writeln!(
            out,
            "    /// The signal `{}`: its index in the message's signals (and decoded values).",
            s.name
        );
        let _ = writeln!(
            out,
            "    pub const {}: Signal = Signal {{ index: {i}, name: \"{}\" }};",
            field_name(&s.name).to_ascii_uppercase(),
            s.name
        );
    }
    let _ = writeln!(out, "}}\n");
    let _ = writeln!(out, "impl Message for {ty} {{");
    let _ = writeln!(out, "    const INDEX: usize = {index};");
    let _ = writeln!(out, "    const NAME: &'static str = \"{}\";\n", m.name);
    let _ = writeln!(
        out,
        "    fn values(&self) -> impl Iterator<Item = (usize, f64)> {{"
    );
    let vals: Vec<String> = m
        .signals
        .iter()
        .enumerate()
        .filter(|(_, s)| !is_e2e(s))
        .map(|(i, s)| {
            let f = field_name(&s.name);
            match field_of(s) {
                Field::Table(_) => format!("({i}, self.{f}.value())"),
                Field::Flag => format!("({i}, f64::from(u8::from(self.{f})))"),
                Field::Value => format!("({i}, self.{f})"),
            }
        })
        .collect();
    let _ = writeln!(out, "        [{}].into_iter()", vals.join(", "));
    let _ = writeln!(out, "    }}\n");
    let _ = writeln!(
        out,
        "    fn from_values(v: &[f64]) -> Result<Self, CodecError> {{"
    );
    let _ = writeln!(out, "        Ok({ty} {{");
    for (i, s) in m.signals.iter().enumerate().filter(|(_, s)| !is_e2e(s)) {
        let f = field_name(&s.name);
        let e = match field_of(s) {
            Field::Table(e) => format!("table::<{e}>(Self::NAME, \"{}\", v[{i}])?", s.name),
            Field::Flag => format!("v[{i}] != 0.0"),
            Field::Value => format!("v[{i}]"),
        };
        let _ = writeln!(out, "            {f}: {e},");
    }
    let _ = writeln!(out, "        }})");
    let _ = writeln!(out, "    }}");
    let _ = writeln!(out, "}}\n");
}

/// The text of `messages.rs` for `cat` (rustfmt-clean).
pub fn generate(cat: &Catalog) -> String {
    let mut out = String::new();
    out.push_str(
        "//! Typed messages of `amb.dbc`. GENERATED by `codegen.rs` from the DBC: do not edit\n\
         //! (`AMB_CODEGEN=write cargo test -p can-protocol --lib codegen` rewrites it).\n\n\
         use crate::error::CodecError;\n\
         use crate::typed::{table, Message, Signal};\n\
         use crate::values::{CtlCause, CtlState, DriveFault, FaultAction, HostCommand, HostState, PlantState};\n\n",
    );
    for (i, m) in cat.messages().iter().enumerate() {
        message(&mut out, i, m);
    }
    out.push_str("/// Any message of `amb.dbc`, decoded.\n");
    out.push_str("#[derive(Clone, Copy, Debug, PartialEq)]\npub enum AnyMessage {\n");
    for m in cat.messages() {
        let ty = type_name(&m.name);
        let _ = writeln!(out, "    /// `{}`.\n    {ty}({ty}),", m.name);
    }
    out.push_str("}\n\nimpl AnyMessage {\n");
    out.push_str(
        "    /// The message at `index` of the catalog from its decoded values (DBC order).\n\
         \x20   pub fn from_values(index: usize, v: &[f64]) -> Result<AnyMessage, CodecError> {\n\
         \x20       Ok(match index {\n",
    );
    for (i, m) in cat.messages().iter().enumerate() {
        let ty = type_name(&m.name);
        let _ = writeln!(
            out,
            "            {i} => AnyMessage::{ty}({ty}::from_values(v)?),"
        );
    }
    out.push_str(
        "            _ => return Err(CodecError::UnknownMessage(format!(\"#{index}\"))),\n\
         \x20       })\n    }\n",
    );
    for (what, doc, ret, call) in [
        ("name", "The DBC's name of the message.", "&'static str", None),
        (
            "encode",
            "Encode, protected with `counter`, saturating (see [`Message::encode`]).",
            "crate::frame::CanFrame",
            Some("m.encode(counter)"),
        ),
        (
            "encode_checked",
            "Encode, protected with `counter`; a value outside its signal's range is an error (see [`Message::encode_checked`]).",
            "Result<crate::frame::CanFrame, CodecError>",
            Some("m.encode_checked(counter)"),
        ),
    ] {
        let args = if call.is_some() { ", counter: u8" } else { "" };
        let _ = writeln!(out, "\n    /// {doc}\n    pub fn {what}(&self{args}) -> {ret} {{\n        match self {{");
        for m in cat.messages() {
            let ty = type_name(&m.name);
            let body = call.unwrap_or("");
            let _ = if call.is_some() {
                writeln!(out, "            AnyMessage::{ty}(m) => {body},")
            } else {
                writeln!(out, "            AnyMessage::{ty}(_) => {ty}::NAME,")
            };
        }
        out.push_str("        }\n    }\n");
    }
    out.push_str("}\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names() {
        assert_eq!(type_name("HB_CTL"), "HbCtl");
        assert_eq!(type_name("CL_SENS_POS_A"), "ClSensPosA");
        assert_eq!(field_name("RefYAcc"), "ref_y_acc");
        assert_eq!(field_name("ForceYF"), "force_yf");
        assert_eq!(field_name("DcLinkVoltage"), "dc_link_voltage");
        assert_eq!(field_name("K1"), "k1");
        assert_eq!(field_name("PosFrontY"), "pos_front_y");
    }

    /// `messages.rs` is what the generator makes of `amb.dbc` today.
    #[test]
    fn generated_messages_match_amb_dbc() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/src/messages.rs");
        let want = generate(Catalog::amb());
        if std::env::var("AMB_CODEGEN").as_deref() == Ok("write") {
            std::fs::write(path, &want).unwrap();
            let st = std::process::Command::new("rustfmt")
                .args(["--edition", "2021", path])
                .status()
                .unwrap();
            assert!(st.success());
        }
        let have = std::fs::read_to_string(path).unwrap();
        // Compared after rustfmt's line breaking is taken out of both.
        let squash = |s: &str| {
            s.split_whitespace()
                .collect::<String>()
                .replace(",)", ")")
                .replace(",}", "}")
                .replace(",]", "]")
        };
        assert!(
            squash(&have) == squash(&want),
            "src/messages.rs is stale against amb.dbc: AMB_CODEGEN=write cargo test -p can-protocol --lib codegen"
        );
    }
}
