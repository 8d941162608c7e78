//! Tests of scenario files: parsing, errors with their location, cuts and speeds.

mod general {
    use super::super::*;

    const OK: &str = r#"
description = "x"
duration_s = 1.0
[[event]]
at_s = 0.1
action = "levitate"
[[event]]
at_s = 0.5
action = "fault"
class = "sensor_stuck"
target = "front_y"
duration_s = 0.1
[[check]]
metric = "touchdowns"
equals = 0
"#;

    #[test]
    fn parses_and_rejects_with_location() {
        let s = Scenario::from_toml_str(OK, Path::new("dir/x.toml")).unwrap();
        assert_eq!(s.events.len(), 2);
        assert_eq!(s.plant_faults().len(), 1);
        assert_eq!(s.checks[0].to, 1.0);
        let e = Scenario::from_toml_str(
            &OK.replace("action = \"levitate\"", "action = \"levitat\""),
            Path::new("x.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("x.toml") && e.contains("event[0].action") && e.contains("levitat"),
            "{e}"
        );
        let e = Scenario::from_toml_str(
            &OK.replace("duration_s = 1.0", "duration_s = 1.0\ncolour = 3"),
            Path::new("x.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("line 4") && e.contains("colour"), "{e}");
        let e = Scenario::from_toml_str(
            &OK.replace("metric = \"touchdowns\"", "metric = \"touchdown\""),
            Path::new("x.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("check[0].metric"), "{e}");
        // The new check keys are checked at load, each naming its key.
        let check = "[[check]]\nmetric = \"touchdowns\"\nequals = 0";
        for (bad, key) in [
            ("metric = \"probe_error_mean_um\"\nmax = 1", "check[0].probe"),
            ("metric = \"probe_error_mean_um\"\nprobe = \"rear_q\"\nmax = 1", "check[0].probe"),
            ("metric = \"touchdowns\"\nprobe = \"rear_y\"\nmax = 1", "check[0].probe"),
            ("metric = \"touchdowns\"\nmax = nan", "check[0].max"),
            ("metric = \"touchdowns\"\nmax = 1\nreport_only = \" \"", "check[0].report_only"),
            ("metric = \"touchdowns\"\nmax = 1\nreference = {}", "check[0].reference"),
            (
                "metric = \"touchdowns\"\nmax = 1\nreference = { compare = \"quotient\", from_s = 0.5 }",
                "check[0].reference.compare",
            ),
            (
                "metric = \"touchdowns\"\nmax = 1\nreference = { metric = \"probe_true_mean_um\" }",
                "check[0].reference.metric",
            ),
        ] {
            let text = OK.replace(check, &format!("[[check]]\n{bad}"));
            assert_ne!(text, OK);
            let e = Scenario::from_toml_str(&text, Path::new("x.toml"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{bad}: {e}");
        }
        let e = Scenario::from_toml_str(
            &OK.replace(
                "[[check]]",
                "[[event]]\nat_s = 0.5\naction = \"restart\"\nprocess = \"plant\"\n[[check]]",
            ),
            Path::new("x.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(".process") && e.contains("cannot be restarted"),
            "{e}"
        );
        let e = Scenario::from_toml_str(
            &OK.replace("target = \"front_y\"", "target = \"coil3\""),
            Path::new("x.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("event[1].target"), "{e}");
    }
}

mod cut_tests {
    use super::super::*;

    /// A cut at f_z = L, 100 rpm, two edges (also the speed tests' scenario).
    pub(super) const CUT: &str = r#"
description = "x"
duration_s = 3.0
[cut]
start_s = 1.0
feed_m_per_min = 0.785
[[event]]
at_s = 0.1
action = "speed"
rpm = 100.0
"#;

    fn error(text: &str) -> String {
        Scenario::from_toml_str(text, Path::new("c.toml"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn a_compute_time_must_fit_tel_ctl() {
        // TEL_CTL.ComputeTime: 16 bits of 0.01 µs (amb.dbc), so at most 655.35 µs.
        let with = |c: &str| {
            format!("description = \"x\"\nduration_s = 0.1\n[plant]\ncompute_time_us = {c}\n")
        };
        assert!(Scenario::from_toml_str(&with("655"), Path::new("c.toml")).is_ok());
        for bad in ["656", "-1", "nan"] {
            let e = error(&with(bad));
            assert!(
                e.contains("c.toml") && e.contains("plant.compute_time_us") && e.contains("655.35"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn cut_and_event_values_are_checked_at_load() {
        assert!(Scenario::from_toml_str(CUT, Path::new("c.toml")).is_ok());
        for (from, to, key) in [
            (
                "feed_m_per_min = 0.785",
                "feed_m_per_min = -5",
                "cut.feed_m_per_min",
            ),
            (
                "feed_m_per_min = 0.785",
                "feed_m_per_min = nan",
                "cut.feed_m_per_min",
            ),
            (
                "feed_m_per_min = 0.785",
                "feed_m_per_min = 1e308",
                "cut.feed_m_per_min",
            ),
            ("start_s = 1.0", "start_s = 3.5", "cut.start_s"),
            ("rpm = 100.0", "rpm = nan", "event[0].rpm"),
            // An event at or after the end would never be sent.
            ("at_s = 0.1", "at_s = 3.0", "event[0].at_s"),
            ("at_s = 0.1", "at_s = 7.5", "event[0].at_s"),
        ] {
            let e = error(&CUT.replace(from, to));
            assert!(e.contains("c.toml") && e.contains(key), "{to}: {e}");
        }
        // Values beyond what their host frame carries (amb.dbc): HOST_COMP's gains ±32.767,
        // HOST_MODE's ramp 0..65.535 s.
        for (event, key) in [
            (
                "action = \"compensation\"\nk1 = 40.0\nk2 = 0.0\nk3 = 1.0",
                "event[1].k1",
            ),
            (
                "action = \"compensation\"\nk1 = 2.5\nk2 = 0.0\nk3 = -33.0",
                "event[1].k3",
            ),
            (
                "action = \"track_on\"\nramp_time_s = -0.1",
                "event[1].ramp_time_s",
            ),
            (
                "action = \"track_on\"\nramp_time_s = 100.0",
                "event[1].ramp_time_s",
            ),
        ] {
            let e = error(&format!("{CUT}[[event]]\nat_s = 0.5\n{event}\n"));
            assert!(e.contains(key) && e.contains("carries"), "{event}: {e}");
        }
        // An angle past a turn is the same angle.
        let sc = Scenario::from_toml_str(
            &format!(
                "{CUT}[[event]]\nat_s = 0.5\naction = \"track_on\"\nstart_angle_deg = 450.0\n"
            ),
            Path::new("c.toml"),
        )
        .unwrap();
        assert!(sc.events.iter().any(|e| matches!(e.action,
            Action::TrackOn { start_angle, .. } if (start_angle - std::f64::consts::FRAC_PI_2).abs() < 1e-12)));
        // f_z = L at 100 rpm with two edges is 0.785 m/min; 1 % more is beyond the chord.
        let e = error(&CUT.replace("0.785", "0.7933"));
        assert!(e.contains("chord"), "{e}");
    }
}

mod speed_tests {
    use super::super::*;

    #[test]
    fn at_speed_scales_speed_and_feed_and_keeps_the_first_contact() {
        let sc = Scenario::from_toml_str(super::cut_tests::CUT, Path::new("x.toml")).unwrap();
        let fast = sc.at_speed(250.0).unwrap();
        let omega = |s: &Scenario| match s.events[0].action {
            Action::Speed { omega, .. } => omega,
            _ => unreachable!(),
        };
        assert!((omega(&fast) - 250.0 / 60.0 * std::f64::consts::TAU).abs() < 1e-12);
        let (s0, f0) = sc.cut.unwrap();
        let (s1, f1) = fast.cut.unwrap();
        // Same feed per edge: feed ∝ speed.
        assert!((f1 / f0 - 2.5).abs() < 1e-12);
        // The board meets the tool at the same time.
        let sp = spindle::Spindle::nominal();
        let c0 = plant_emulator::workpiece::Board::new(&sp, f0 / 60.0, s0).first_contact();
        let c1 = plant_emulator::workpiece::Board::new(&sp, f1 / 60.0, s1).first_contact();
        assert!((c0 - c1).abs() < 1e-9, "{c0} vs {c1}");
        assert!(sc.at_speed(-1.0).is_err());
        let still = Scenario::from_toml_str(
            "description = \"x\"\nduration_s = 1.0\n",
            Path::new("x.toml"),
        )
        .unwrap();
        assert!(still
            .at_speed(100.0)
            .unwrap_err()
            .to_string()
            .contains("no speed event"));
    }
}

mod realtime {
    use super::super::*;

    #[test]
    fn needs_realtime_only_with_the_realtime_clock_and_its_checks_can_become_rows() {
        let text = |clock: &str| {
            format!(
                "description = \"x\"\nclock = \"{clock}\"\nneeds_realtime = true\nduration_s = 0.1\n\
                 [[check]]\nmetric = \"touchdowns\"\nequals = 0\n\
                 [[check]]\nmetric = \"watchdog_trips\"\nequals = 0\nreport_only = \"known\"\n"
            )
        };
        let e = Scenario::from_toml_str(&text("lockstep"), Path::new("rt.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("rt.toml") && e.contains("needs_realtime"), "{e}");
        let sc = Scenario::from_toml_str(&text("realtime"), Path::new("rt.toml")).unwrap();
        assert!(sc.needs_realtime);
        let rows = sc.as_report_rows("skipped: slow machine");
        assert_eq!(
            rows.checks[0].report_only.as_deref(),
            Some("skipped: slow machine")
        );
        assert_eq!(
            rows.checks[1].report_only.as_deref(),
            Some("known"),
            "its own reason kept"
        );
        assert_eq!(
            sc.checks[0].report_only, None,
            "the scenario itself unchanged"
        );
    }

    #[test]
    fn checks_that_could_pass_on_no_data_or_no_value_are_refused_at_load() {
        // A window the 1 s run never reaches, one before its start, a reference window past
        // its end, min above max, and a final state no controller has.
        let cases = [
            ("metric = \"touchdowns\"\nfrom_s = 5.0\nto_s = 6.0\nequals = 0", "to_s", "not inside the run's [0, 1] s"),
            ("metric = \"touchdowns\"\nfrom_s = -1.0\nto_s = 0.5\nequals = 0", "from_s", "not inside"),
            ("metric = \"hover_error_rms_um\"\nmin = 10.0\nmax = 5.0", "max", "min 10 is above max 5"),
            ("metric = \"final_state\"\nequals = 99.5", "equals", "no controller state"),
            ("metric = \"final_state\"\nequals = 7", "equals", "no controller state"),
            (
                "metric = \"hover_error_rms_um\"\nfrom_s = 0.5\nmax = 2.0\nreference = { metric = \"hover_error_rms_um\", from_s = 0.5, to_s = 9.0 }",
                "to_s",
                "not inside",
            ),
        ];
        for (check, key, want) in cases {
            let text = format!("description = \"x\"\nduration_s = 1.0\n[[check]]\n{check}\n");
            let e = Scenario::from_toml_str(&text, Path::new("w.toml"))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("w.toml") && e.contains(key) && e.contains(want),
                "{check}: {e}"
            );
        }
        // The whole run, and a state a controller has, load.
        let text = "description = \"x\"\nduration_s = 1.0\n[[check]]\nmetric = \"final_state\"\nfrom_s = 0.9\nto_s = 1.0\nequals = 3\n";
        assert!(Scenario::from_toml_str(text, Path::new("w.toml")).is_ok());
    }
}
