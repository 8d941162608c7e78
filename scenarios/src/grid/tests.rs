use super::*;

#[test]
fn the_timeline_leaves_each_phase_its_revolutions() {
    let m = spindle::Spindle::nominal().motor;
    for p in GRID {
        // The speed, integrated from rest with the drive's law (an independent answer to
        // the closed form): within 0.5 % of the set speed by speed_constant().
        let (mut w, mut t, dt) = (0.0, SPEED_AT, 1e-5);
        while (p.omega() - w).abs() > 0.005 * p.omega() {
            w += m.acceleration(p.omega(), 0.0, w) * dt;
            t += dt;
        }
        let tc = speed_constant(p);
        assert!((t - tc).abs() < 5e-3, "{p:?}: {t} vs {tc}");
        for &me in Method::ALL {
            let rev = p.revolution();
            let tl = timeline(p, me).unwrap();
            let sc = Scenario::from_toml_str(
                &scenario_text(Profile::Fd, p, me, false).unwrap(),
                Path::new("x.toml"),
            )
            .unwrap();
            // Hover at constant speed for the learner's 0.2 s and two revolutions before
            // tracking is switched on.
            assert!(tl.track_on >= t + 0.2 + 2.0 * rev, "{p:?}");
            // Start angle (≤ 1 revolution), ramp, three identified revolutions before the
            // checked one.
            assert!(tl.tracking.0 >= tl.track_on + 4.0 * rev + 0.05, "{p:?}");
            // The cut is announced after the prefilter's revolutions (it freezes then), the
            // board touches after the checked revolution, and the surface window ends with
            // the run.
            let (start, feed) = sc.cut.unwrap();
            assert!(
                start > tl.tracking.0 && tl.touch > tl.tracking.1,
                "{p:?} {me:?}"
            );
            assert!((tl.surface.1 - sc.duration).abs() < 1e-3);
            // 1 mm of approach at the feed for f_z = L at the speed in the cut: L =
            // 2R sin(π/2N) per edge, the speed the drive holds against the cut at that feed
            // (below the set speed: the drive is proportional).
            let chord = 2.0
                * p.radius_mm
                * 1e-3
                * (std::f64::consts::PI / (2.0 * f64::from(p.positions))).sin();
            let (v, _) = super::feed(p, FeedAt::Cut).unwrap();
            let w = cut_speed(p, v).unwrap();
            assert!(w < p.omega(), "{p:?}");
            let per_edge = v * std::f64::consts::TAU / (w * f64::from(p.edges));
            assert!(
                (per_edge - chord).abs() < 1e-5 * chord,
                "{p:?}: {per_edge} vs {chord}"
            );
            // (the file prints the feed to 1e-5 m/min: half of that is the rounding)
            assert!((feed - 60.0 * v).abs() <= 0.5e-5 + 1e-12, "{p:?}: {feed}");
            // (start_s is printed to 0.1 ms: half of that, at the feed)
            assert!(((tl.touch - start) * v - 1e-3).abs() <= 0.5e-4 * v + 1e-9);
        }
    }
    // The paper point's feed at the set speed: f_z = L = 3.93 mm, two edges, 100 rpm →
    // 0.785 m/min (the paper's number); in the cut the drive holds about 97 rpm (the plant
    // measures 97.1 in grid_fd_100rpm_2e_r62.5_n50), so the feed is a few % lower.
    let p = Point::new(100.0, 2, 62.5, 50);
    let g = p.geometry().unwrap();
    assert!((g.flat_feed(p.omega()) * 60.0 - 0.785).abs() < 0.001);
    let f = feed_m_per_min(&p).unwrap();
    assert!(f < 0.785 && f > 0.95 * 0.785, "{f}");
}

#[test]
fn every_generated_scenario_loads_and_the_catalog_holds_the_generators_output() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("catalog");
    for p in GRID {
        for &m in Method::ALL {
            for profile in [Profile::Fd, Profile::Classic] {
                let text = scenario_text(profile, p, m, false).unwrap();
                let sc = Scenario::from_toml_str(&text, &dir.join("x.toml")).unwrap();
                assert_eq!(sc.profile, profile);
            }
        }
    }
    for (name, text) in catalog(Profile::Fd).unwrap() {
        let path = dir.join(format!("{name}.toml"));
        let on_disk = std::fs::read_to_string(&path).unwrap_or_else(|e| {
            panic!(
                "{}: {e} (write it with `hil grid --write-catalog`)",
                path.display()
            )
        });
        assert_eq!(
            on_disk,
            text,
            "{} differs from the generator: `hil grid --write-catalog scenarios/catalog`",
            path.display()
        );
    }
}

#[test]
fn methods_parse_and_bad_points_are_refused() {
    assert_eq!("prefilter".parse::<Method>(), Ok(Method::Prefilter));
    assert_eq!("magic".parse::<Method>().unwrap_err().got, "magic");
    assert!(Point::new(100.0, 3, 62.5, 50).geometry().is_err());
    assert!(Point::new(100.0, 2, -1.0, 50).geometry().is_err());
}
