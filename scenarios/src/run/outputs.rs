//! A run's reports for people and CI: the JUnit XML and the one-screen summary.

use super::RunOutcome;
use std::io::Write;

/// Every file a run writes into its output directory (and its controller's report there).
const OUTPUTS: [&str; 9] = [
    "metrics.json",
    "junit.xml",
    "plant.json",
    "controller.json",
    "dut/controller.json",
    "sensitivity.csv",
    "surface.csv",
    "bus.log",
    "run.rrd",
];

/// Remove what an earlier run left in `out`: nothing of it may pass for this run's (a plant
/// never started would otherwise leave the last run's `plant.json` to be judged).
pub(super) fn remove_earlier(out: &std::path::Path) {
    for f in OUTPUTS {
        let _ = std::fs::remove_file(out.join(f));
    }
}

/// Write a whole output file, naming it in the error.
pub(super) fn write_file(path: &std::path::Path, text: &str) -> anyhow::Result<()> {
    use anyhow::Context as _;
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Text escaped for an XML attribute or element (JUnit files).
pub fn xml(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// JUnit XML of one run: one test case per check, plus one for the run itself.
pub fn junit(o: &RunOutcome) -> String {
    let mut out = String::new();
    let skipped_run = matches!(o.end, super::RunEnd::Skipped(_));
    let failures = o.checks.iter().filter(|c| !c.counts()).count()
        + usize::from(!o.end.planned() && !skipped_run);
    out.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    out.push_str(&format!(
        "<testsuite name=\"{}\" tests=\"{}\" failures=\"{}\" time=\"{:.3}\">\n",
        xml(&o.scenario),
        o.checks.len() + 1,
        failures,
        o.wall_time_s
    ));
    out.push_str(&format!(
        "  <testcase classname=\"{}\" name=\"run completes\">",
        xml(&o.scenario)
    ));
    if skipped_run {
        out.push_str(&format!(
            "<skipped message=\"{}\"/>",
            xml(&o.end.to_string())
        ));
    } else if !o.end.planned() {
        out.push_str(&format!(
            "<failure message=\"{}\"/>",
            xml(&o.end.to_string())
        ));
    }
    out.push_str("</testcase>\n");
    for c in &o.checks {
        out.push_str(&format!(
            "  <testcase classname=\"{}\" name=\"{} in [{}, {}] s {}\">",
            xml(&o.scenario),
            xml(c.metric.name()),
            c.from_s,
            c.to_s,
            xml(&c.bound)
        ));
        if let Some(why) = &c.not_applicable {
            out.push_str(&format!(
                "<skipped message=\"not applicable: {}\"/></testcase>\n",
                xml(why)
            ));
            continue;
        }
        match (&c.report_only, c.pass) {
            // A report row is no requirement: shown as skipped with its reason and value.
            (Some(why), _) => out.push_str(&format!(
                "<skipped message=\"report row ({}): value {}, bound {}\"/>",
                xml(why),
                c.value,
                if c.pass { "held" } else { "not held" }
            )),
            (None, false) => out.push_str(&format!(
                "<failure message=\"value {} not {}\"/>",
                c.value,
                xml(&c.bound)
            )),
            (None, true) => {}
        }
        out.push_str("</testcase>\n");
    }
    out.push_str("</testsuite>\n");
    out
}

/// The one-screen summary.
pub fn summary(o: &RunOutcome, w: &mut impl Write) -> std::io::Result<()> {
    writeln!(w, "{} — {}", o.scenario, o.description)?;
    if let super::RunEnd::Skipped(why) = &o.end {
        return writeln!(w, "  not run: {why}\n  => SKIPPED");
    }
    writeln!(
        w,
        "  {:.2} s simulated in {:.2} s ({:.1}× real time), {} frames on {}, end: {}",
        o.sim_time_s, o.wall_time_s, o.real_time_factor, o.frames, o.bus, o.end
    )?;
    if let Some(c) = &o.cores {
        writeln!(w, "  placed: {c}")?;
    }
    if o.dut != "builtin" && o.metrics.get("duty_sets").is_some_and(|n| n.is_finite()) {
        // A foreign controller's timing as the plant saw it (docs/dut.md).
        let m = |k: &str| o.metrics.get(k).copied().unwrap_or(f64::NAN);
        let latency = match m("duty_sets") {
            n if n > 0.0 => format!("latency mean {:.1} µs", m("latency_mean_us")),
            _ => "no latency (no duty set)".into(),
        };
        writeln!(
            w,
            "  dut: {}; {} duty sets applied, {} periods without one, {latency}",
            o.dut,
            m("duty_sets"),
            m("missed_commands"),
        )?;
        let (timeouts, gave_up, wrong) = (
            m("lockstep_timeouts"),
            m("lockstep_gave_up_s"),
            m("rejected_wrong_echo"),
        );
        if timeouts > 0.0 {
            writeln!(
                w,
                "  dut: {timeouts} periods not answered within the plant's lockstep wait{}",
                if gave_up.is_finite() {
                    format!(
                        "; the plant stopped waiting for it at t = {gave_up:.4} s (budget spent)"
                    )
                } else {
                    String::new()
                }
            )?;
        }
        if wrong > 0.0 {
            writeln!(
                w,
                "  dut: {wrong} duty frames rejected: their counter echoes none of the plant's \
                 latest 16 sensor sets (a wrong counter, or an answer over 16 periods late)"
            )?;
        }
    }
    for c in &o.checks {
        writeln!(
            w,
            "  {} {:<26} [{:>5.2}, {:>5.2}] s  {:>12.4}  {}",
            c.verdict(),
            c.metric,
            c.from_s,
            c.to_s,
            c.value,
            c.bound
        )?;
    }
    // Checks not counted because the machine could not run the scenario as asked: why, once.
    let mut skipped: Vec<&str> = o
        .checks
        .iter()
        .filter_map(|c| c.report_only.as_deref())
        .filter(|r| r.starts_with("skipped:"))
        .collect();
    skipped.dedup();
    for why in skipped {
        writeln!(w, "  (not counted, {why})")?;
    }
    let na: Vec<&str> = o
        .checks
        .iter()
        .filter_map(|c| c.not_applicable.as_deref())
        .collect();
    if !na.is_empty() {
        writeln!(
            w,
            "  ({} checks not applicable to this controller)",
            na.len()
        )?;
    }
    let verdict = match (&o.end, o.pass) {
        (super::RunEnd::Skipped(_), _) => "SKIPPED",
        (_, true) => "PASS",
        (_, false) => "FAIL",
    };
    writeln!(w, "  => {verdict}")
}
