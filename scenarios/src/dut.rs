//! The device under test of a run: which controller answers the plant. The built-in
//! `controller` of this workspace, any program started from a command template, or a
//! controller that is already on the bus (an ECU, a program started by hand). docs/dut.md is
//! the contract such a controller meets.

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// The placeholders a command template may use, each with what it stands for.
pub const PLACEHOLDERS: [(&str, &str); 11] = [
    ("bus", "the run's bus, e.g. local:hil-123-0-liftoff"),
    ("profile", "the bus profile: fd or classic"),
    (
        "out",
        "a directory for the controller's own files (OUT/dut)",
    ),
    ("clock", "lockstep or realtime"),
    ("period_us", "the control period, µs"),
    ("seed", "the scenario's seed"),
    ("duration", "the simulated duration, s"),
    ("tool_radius_m", "the trajectory's tool radius R, m"),
    (
        "positions",
        "the trajectory's N (cutting positions per revolution)",
    ),
    ("edges", "the tool's edges"),
    (
        "angle_offset_rad",
        "the encoder angle of cutting window 1's start, rad",
    ),
];

/// How long a run waits for a foreign controller's first heartbeat (HB_CTL) by default.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// The device under test.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub enum Dut {
    /// This workspace's `controller`, started with the scenario's files and settings.
    #[default]
    Builtin,
    /// A program started for each run: the template as given and its words.
    Command {
        /// The template as the user wrote it (messages name the controller by it).
        template: String,
        /// Its words, placeholders not yet filled in.
        words: Vec<String>,
    },
    /// A controller already on the bus: the run waits for its heartbeat and starts nothing.
    External,
}

/// A `--dut` value that cannot be used: what is wrong with it.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DutError {
    /// Nothing to start.
    #[error("--dut: empty command (give builtin, external, or a command line)")]
    Empty,
    /// A quote opened and not closed.
    #[error("--dut '{0}': unterminated {1} quote")]
    Unterminated(String, &'static str),
    /// A brace that opens or closes no placeholder.
    #[error("--dut '{0}': unbalanced '{1}' (write {{{{ or }}}} for a literal brace)")]
    Brace(String, char),
    /// A name in braces that is no placeholder.
    #[error("--dut '{template}': unknown placeholder {{{name}}} (known: {known})")]
    Unknown {
        /// The template.
        template: String,
        /// The unknown name.
        name: String,
        /// The known ones.
        known: String,
    },
}

/// The values a run fills a command template with.
#[derive(Clone, Debug)]
pub struct DutContext {
    /// The bus, as a bus string.
    pub bus: String,
    /// `fd` or `classic`.
    pub profile: String,
    /// The controller's own directory.
    pub out: String,
    /// `lockstep` or `realtime`.
    pub clock: String,
    /// The control period, µs.
    pub period_us: String,
    /// The scenario's seed.
    pub seed: String,
    /// The simulated duration, s.
    pub duration: String,
    /// The trajectory's tool radius, m.
    pub tool_radius_m: String,
    /// The trajectory's N.
    pub positions: String,
    /// The tool's edges.
    pub edges: String,
    /// The trajectory's angle offset, rad.
    pub angle_offset_rad: String,
}

impl DutContext {
    fn get(&self, name: &str) -> Option<&str> {
        Some(match name {
            "bus" => &self.bus,
            "profile" => &self.profile,
            "out" => &self.out,
            "clock" => &self.clock,
            "period_us" => &self.period_us,
            "seed" => &self.seed,
            "duration" => &self.duration,
            "tool_radius_m" => &self.tool_radius_m,
            "positions" => &self.positions,
            "edges" => &self.edges,
            "angle_offset_rad" => &self.angle_offset_rad,
            _ => return None,
        })
    }
}

impl Dut {
    /// Whether it is the built-in controller.
    pub fn is_builtin(&self) -> bool {
        matches!(self, Dut::Builtin)
    }

    /// Whether the runner starts (and can kill and restart) the controller's process.
    pub fn started_by_runner(&self) -> bool {
        !matches!(self, Dut::External)
    }

    /// The controller in messages: `controller` (the built-in, as messages always named it),
    /// `controller `CMD`` for a command template, or `external controller`.
    pub fn describe(&self) -> String {
        match self {
            Dut::Builtin => "controller".into(),
            Dut::Command { template, .. } => format!("controller `{template}`"),
            Dut::External => "external controller".into(),
        }
    }

    /// A command template's program can be started: a path to an executable file, or a name
    /// found on `PATH` (checked before any run starts; a placeholder in it cannot be).
    pub fn check_program(&self) -> Result<(), String> {
        let Dut::Command { template, words } = self else {
            return Ok(());
        };
        let prog = &words[0];
        if prog.contains('{') {
            return Err(format!(
                "--dut '{template}': the program '{prog}' holds a placeholder"
            ));
        }
        let runnable = |p: &std::path::Path| {
            use std::os::unix::fs::PermissionsExt;
            p.metadata()
                .is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
        };
        let found = if prog.contains('/') {
            runnable(std::path::Path::new(prog))
        } else {
            std::env::var_os("PATH")
                .is_some_and(|path| std::env::split_paths(&path).any(|d| runnable(&d.join(prog))))
        };
        if found {
            Ok(())
        } else {
            Err(format!(
                "--dut '{template}': no program '{prog}' ({})",
                if prog.contains('/') {
                    "not an executable file"
                } else {
                    "not on PATH"
                }
            ))
        }
    }

    /// A command template's argv for one run (`None` for builtin and external).
    pub fn argv(&self, ctx: &DutContext) -> Option<Vec<String>> {
        let Dut::Command { words, .. } = self else {
            return None;
        };
        Some(words.iter().map(|w| fill(w, ctx)).collect())
    }
}

impl fmt::Display for Dut {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match self {
            Dut::Builtin => f.write_str("builtin"),
            Dut::Command { template, .. } => f.write_str(template),
            Dut::External => f.write_str("external"),
        }
    }
}

impl FromStr for Dut {
    type Err = DutError;
    fn from_str(s: &str) -> Result<Dut, DutError> {
        match s.trim() {
            "builtin" => return Ok(Dut::Builtin),
            "external" => return Ok(Dut::External),
            "" => return Err(DutError::Empty),
            _ => {}
        }
        let words = split_words(s)?;
        if words.is_empty() {
            return Err(DutError::Empty);
        }
        for w in &words {
            check_placeholders(s, w)?;
        }
        Ok(Dut::Command {
            template: s.to_string(),
            words,
        })
    }
}

/// A command line split into words as a POSIX shell splits it, without expansions:
/// whitespace separates, '…' is literal, "…" takes `\"` and `\\`, a backslash outside quotes
/// takes the next character as it is.
fn split_words(s: &str) -> Result<Vec<String>, DutError> {
    let mut words = Vec::new();
    let mut cur: Option<String> = None;
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        match c {
            c if c.is_whitespace() => {
                if let Some(w) = cur.take() {
                    words.push(w);
                }
            }
            '\'' => {
                let w = cur.get_or_insert_with(String::new);
                loop {
                    match chars.next() {
                        Some('\'') => break,
                        Some(c) => w.push(c),
                        None => return Err(DutError::Unterminated(s.into(), "single")),
                    }
                }
            }
            '"' => {
                let w = cur.get_or_insert_with(String::new);
                loop {
                    match chars.next() {
                        Some('"') => break,
                        Some('\\') => match chars.next() {
                            Some(c @ ('"' | '\\')) => w.push(c),
                            Some(c) => {
                                w.push('\\');
                                w.push(c);
                            }
                            None => return Err(DutError::Unterminated(s.into(), "double")),
                        },
                        Some(c) => w.push(c),
                        None => return Err(DutError::Unterminated(s.into(), "double")),
                    }
                }
            }
            '\\' => {
                let w = cur.get_or_insert_with(String::new);
                if let Some(c) = chars.next() {
                    w.push(c);
                }
            }
            c => cur.get_or_insert_with(String::new).push(c),
        }
    }
    if let Some(w) = cur {
        words.push(w);
    }
    Ok(words)
}

/// The pieces of a word: literal text and placeholder names (`{{` and `}}` are literal braces).
fn pieces(word: &str) -> Result<Vec<(bool, String)>, char> {
    let mut out = Vec::new();
    let mut lit = String::new();
    let mut chars = word.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '{' if chars.peek() == Some(&'{') => {
                chars.next();
                lit.push('{');
            }
            '}' if chars.peek() == Some(&'}') => {
                chars.next();
                lit.push('}');
            }
            '{' => {
                let mut name = String::new();
                loop {
                    match chars.next() {
                        Some('}') => break,
                        Some('{') | None => return Err('{'),
                        Some(c) => name.push(c),
                    }
                }
                out.push((false, std::mem::take(&mut lit)));
                out.push((true, name));
            }
            '}' => return Err('}'),
            c => lit.push(c),
        }
    }
    out.push((false, lit));
    Ok(out)
}

fn check_placeholders(template: &str, word: &str) -> Result<(), DutError> {
    let ps = pieces(word).map_err(|c| DutError::Brace(template.into(), c))?;
    for (is_name, name) in ps {
        if is_name && !PLACEHOLDERS.iter().any(|(n, _)| *n == name) {
            return Err(DutError::Unknown {
                template: template.into(),
                name,
                known: PLACEHOLDERS
                    .iter()
                    .map(|(n, _)| format!("{{{n}}}"))
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        }
    }
    Ok(())
}

/// A checked word with its placeholders filled in.
fn fill(word: &str, ctx: &DutContext) -> String {
    pieces(word)
        .unwrap_or_default()
        .into_iter()
        .map(|(is_name, s)| {
            if is_name {
                ctx.get(&s).unwrap_or_default().to_string()
            } else {
                s
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx() -> DutContext {
        DutContext {
            bus: "local:b 1".into(),
            profile: "fd".into(),
            out: "/o/dut".into(),
            clock: "lockstep".into(),
            period_us: "250".into(),
            seed: "7".into(),
            duration: "1.5".into(),
            tool_radius_m: "0.0625".into(),
            positions: "50".into(),
            edges: "2".into(),
            angle_offset_rad: "0".into(),
        }
    }

    #[test]
    fn keywords_and_commands() {
        assert_eq!("builtin".parse::<Dut>(), Ok(Dut::Builtin));
        assert_eq!(" external ".parse::<Dut>(), Ok(Dut::External));
        assert_eq!("".parse::<Dut>(), Err(DutError::Empty));
        assert_eq!("   ".parse::<Dut>(), Err(DutError::Empty));
        let d: Dut = "python3 'my ctl.py' --bus={bus} -p {profile}"
            .parse()
            .unwrap();
        assert_eq!(
            d.argv(&ctx()).unwrap(),
            ["python3", "my ctl.py", "--bus=local:b 1", "-p", "fd"]
        );
        assert_eq!(Dut::Builtin.argv(&ctx()), None);
    }

    #[test]
    fn words_split_as_a_shell_splits_them() {
        // As `sh -c 'printf "<%s>" …'` splits each of these (checked by hand).
        let cases: [(&str, &[&str]); 5] = [
            (r#"a "b c" d"#, &["a", "b c", "d"]),
            (r#"a\ b 'c\d'"#, &["a b", r"c\d"]),
            (r#""x\"y" "p\q""#, &["x\"y", r"p\q"]),
            ("a''b \"\"", &["ab", ""]),
            ("  lead\ttab  ", &["lead", "tab"]),
        ];
        for (s, want) in cases {
            assert_eq!(split_words(s).unwrap(), want, "{s}");
        }
        assert!(matches!(
            "a 'b".parse::<Dut>(),
            Err(DutError::Unterminated(_, "single"))
        ));
        assert!(matches!(
            "a \"b".parse::<Dut>(),
            Err(DutError::Unterminated(_, "double"))
        ));
    }

    #[test]
    fn every_placeholder_is_filled_and_unknown_ones_are_refused() {
        let all: String = PLACEHOLDERS
            .iter()
            .map(|(n, _)| format!("{{{n}}}"))
            .collect::<Vec<_>>()
            .join(",");
        let d: Dut = format!("c {all} {{{{lit}}}}").parse().unwrap();
        assert_eq!(
            d.argv(&ctx()).unwrap(),
            [
                "c",
                "local:b 1,fd,/o/dut,lockstep,250,7,1.5,0.0625,50,2,0",
                "{lit}"
            ]
        );
        match "c {bus} {port}".parse::<Dut>() {
            Err(DutError::Unknown { name, known, .. }) => {
                assert_eq!(name, "port");
                assert!(known.contains("{bus}") && known.contains("{out}"));
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            "c {bus".parse::<Dut>(),
            Err(DutError::Brace(_, '{'))
        ));
        assert!(matches!(
            "c bus}".parse::<Dut>(),
            Err(DutError::Brace(_, '}'))
        ));
    }
}
