//! Hand-computed cases for the scoring protocol and the summary parser.

use super::*;

const EPS: f64 = 1e-9;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= EPS * b.abs().max(1.0)
}

macro_rules! assert_close {
    ($a:expr, $b:expr) => {{
        let (a, b): (f64, f64) = ($a, $b);
        assert!(close(a, b), "{} = {a}, expected {b}", stringify!($a));
    }};
}

fn summary(route: f64, traversed: f64, dist: f64) -> EpisodeSummary {
    EpisodeSummary {
        route_length_m: route,
        traversed_m: traversed,
        distance_to_target_m: dist,
        infractions: Infractions::default(),
        termination: Termination::Completed,
        outside_route_lanes_pct: 0.0,
        min_speed_ratios: Vec::new(),
    }
}

fn with(kinds: &[(InfractionKind, u32)]) -> Infractions {
    let mut inf = Infractions::default();
    for &(k, n) in kinds {
        inf.set(k, n);
    }
    inf
}

const EXAMPLE: &str = r#"{"route_length_m": 400.0, "traversed_m": 300.0, "distance_to_target_m": 95.0,
    "infractions": {"collision_pedestrian": 1, "red_light": 2}, "termination": "route_deviation"}"#;

fn parse_err(text: &str, source: &str) -> String {
    match parse_summaries(text, source) {
        Ok(v) => panic!("expected an error, parsed {v:?}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn scoring_brief_example() {
    let s = &parse_summaries(EXAMPLE, "ex.json").unwrap()[0];
    assert_eq!(s.termination, Termination::RouteDeviation);
    assert_eq!(s.infractions.count(InfractionKind::RedLight), 2);
    assert_eq!(s.infractions.total(), 3);
    let r = ScoringProtocol::paper().score(s);
    assert_close!(r.rc, 75.0);
    assert_close!(r.is, 0.5 * 0.7 * 0.7);
    assert_close!(r.is, 0.245);
    assert_close!(r.ds, 18.375);
    assert!(!r.success);
}

#[test]
fn scoring_success_gives_full_rc() {
    let r = ScoringProtocol::paper().score(&summary(200.0, 100.0, 5.0));
    assert!(r.success);
    assert_close!(r.rc, 100.0);
    assert_close!(r.is, 1.0);
    assert_close!(r.ds, 100.0);
}

#[test]
fn scoring_success_boundaries_are_strict() {
    let p = ScoringProtocol::paper();
    // Exactly 40 % traversed, close to target: not a success, RC is the plain share.
    let r = p.score(&summary(400.0, 160.0, 1.0));
    assert!(!r.success);
    assert_close!(r.rc, 40.0);
    // Just above 40 %: success.
    assert!(p.score(&summary(400.0, 160.01, 1.0)).success);
    // Exactly 10 m from the target: not a success.
    let r = p.score(&summary(400.0, 300.0, 10.0));
    assert!(!r.success);
    assert_close!(r.rc, 75.0);
    assert!(p.score(&summary(400.0, 300.0, 9.999)).success);
}

#[test]
fn scoring_rc_is_clamped() {
    let p = ScoringProtocol::paper();
    // Overshoot far from the target (not a success): still at most 100.
    let r = p.score(&summary(100.0, 103.0, 50.0));
    assert!(!r.success);
    assert_close!(r.rc, 100.0);
    let r = p.score(&summary(100.0, 0.0, 100.0));
    assert_close!(r.rc, 0.0);
    assert_close!(r.ds, 0.0);
}

#[test]
fn scoring_each_penalty_individually() {
    let p = ScoringProtocol::paper();
    let expected = [
        (InfractionKind::CollisionPedestrian, 0.50),
        (InfractionKind::CollisionVehicle, 0.60),
        (InfractionKind::CollisionStatic, 0.65),
        (InfractionKind::RedLight, 0.70),
        (InfractionKind::StopSign, 0.80),
        (InfractionKind::ScenarioTimeout, 0.70),
        (InfractionKind::YieldEmergency, 0.70),
    ];
    for (kind, pen) in expected {
        assert_close!(p.penalty(kind), pen);
        let mut s = summary(100.0, 50.0, 50.0);
        s.infractions.add(kind);
        let r = p.score(&s);
        assert_close!(r.is, pen);
        assert_close!(r.ds, 50.0 * pen);
        s.infractions.add(kind);
        assert_close!(p.score(&s).is, pen * pen);
    }
}

#[test]
fn scoring_combined_kinds() {
    let p = ScoringProtocol::paper();
    let mut s = summary(100.0, 80.0, 30.0);
    s.infractions = with(&[
        (InfractionKind::CollisionVehicle, 2),
        (InfractionKind::CollisionStatic, 1),
        (InfractionKind::StopSign, 3),
        (InfractionKind::YieldEmergency, 1),
    ]);
    let is = 0.6 * 0.6 * 0.65 * 0.8 * 0.8 * 0.8 * 0.7;
    let r = p.score(&s);
    assert_close!(r.is, is);
    assert_close!(r.rc, 80.0);
    assert_close!(r.ds, 80.0 * is);
    // Lane departure is reported but not penalised by the paper preset.
    s.outside_route_lanes_pct = 40.0;
    assert_close!(p.score(&s).is, is);
}

#[test]
fn scoring_mean_of_products_not_product_of_means() {
    let p = ScoringProtocol::paper();
    let a = summary(100.0, 100.0, 0.0); // RC 100, IS 1
    let mut b = summary(100.0, 20.0, 80.0); // RC 20
    b.infractions.add(InfractionKind::CollisionPedestrian); // IS 0.5
    let scores = p.score_all(&[a, b]);
    let m = mean_scores(&scores);
    assert_close!(m.rc, 60.0);
    assert_close!(m.is, 0.75);
    assert_close!(m.ds, (100.0 + 10.0) / 2.0);
    assert!(!close(m.ds, m.rc * m.is)); // 45 would be the product of means
    assert_eq!(
        mean_scores(&[]),
        MeanScore {
            rc: 0.0,
            is: 0.0,
            ds: 0.0
        }
    );
}

#[test]
fn scoring_leaderboard_outside_lanes_factor() {
    let mut s = summary(100.0, 50.0, 50.0);
    s.infractions.add(InfractionKind::RedLight);
    s.outside_route_lanes_pct = 25.0;
    for preset in [ScoringPreset::Leaderboard1, ScoringPreset::Leaderboard2] {
        let r = ScoringProtocol::preset(preset).score(&s);
        assert_close!(r.is, 0.7 * 0.75);
        assert_close!(r.ds, 50.0 * 0.7 * 0.75);
    }
    assert_close!(ScoringProtocol::paper().score(&s).is, 0.7);
}

#[test]
fn scoring_leaderboard_99_percent_rule() {
    let lb = ScoringProtocol::preset(ScoringPreset::Leaderboard1);
    // 50 % traversed and at the target: a paper success but not a leaderboard one.
    let s = summary(200.0, 100.0, 5.0);
    assert!(ScoringProtocol::paper().score(&s).success);
    let r = lb.score(&s);
    assert!(!r.success);
    assert_close!(r.rc, 50.0);
    // Exactly 99 %: not a success; above: success.
    let r = lb.score(&summary(100.0, 99.0, 1.0));
    assert!(!r.success);
    assert_close!(r.rc, 99.0);
    let r = lb.score(&summary(100.0, 99.5, 1.0));
    assert!(r.success);
    assert_close!(r.rc, 100.0);
    assert!(!lb.score(&summary(100.0, 99.5, 10.0)).success);
}

#[test]
fn scoring_leaderboard2_min_speed_factor() {
    let mut s = summary(100.0, 100.0, 0.0);
    s.min_speed_ratios = vec![0.5, 1.0, 0.0];
    let f = (1.0 - 0.3 * 0.5) * 1.0 * (1.0 - 0.3);
    assert_close!(
        ScoringProtocol::preset(ScoringPreset::Leaderboard2)
            .score(&s)
            .is,
        f
    );
    // Leaderboard 1.0 and the paper ignore minimum-speed events.
    assert_close!(
        ScoringProtocol::preset(ScoringPreset::Leaderboard1)
            .score(&s)
            .is,
        1.0
    );
    assert_close!(ScoringProtocol::paper().score(&s).is, 1.0);
}

#[test]
fn scoring_presets_constants() {
    let p = ScoringProtocol::default();
    assert_eq!(p, ScoringProtocol::paper());
    assert_eq!(p.name, "paper");
    assert_eq!(
        (p.deviation_m, p.blocked_speed_mps, p.blocked_s),
        (50.0, 0.5, 30.0)
    );
    assert_eq!(
        (
            p.comm_timeout_s,
            p.success_min_traversed_frac,
            p.success_max_distance_m
        ),
        (60.0, 0.4, 10.0)
    );
    assert!(!p.penalise_outside_lanes && !p.penalise_min_speed);
    let l1 = ScoringProtocol::preset(ScoringPreset::Leaderboard1);
    assert_eq!(
        (l1.deviation_m, l1.blocked_speed_mps, l1.blocked_s),
        (30.0, 0.1, 180.0)
    );
    assert!(l1.penalise_outside_lanes && !l1.penalise_min_speed);
    assert_eq!(l1.success_min_traversed_frac, 0.99);
    let l2 = ScoringProtocol::preset(ScoringPreset::Leaderboard2);
    assert!(l2.penalise_outside_lanes && l2.penalise_min_speed);
    assert_eq!(l2.name, "leaderboard-2.0");
}

#[test]
fn scoring_route_timeout() {
    let p = ScoringProtocol::paper();
    assert_close!(p.route_timeout_s(100.0), 88.0);
    assert_close!(p.route_timeout_s(0.0), 8.0);
}

#[test]
fn scoring_preset_names_round_trip() {
    for p in ScoringPreset::ALL {
        assert_eq!(p.to_string().parse::<ScoringPreset>().unwrap(), p);
        assert_eq!(ScoringProtocol::preset(p).name, p.name());
    }
    assert_eq!(
        "leaderboard-1.0".parse::<ScoringPreset>().unwrap(),
        ScoringPreset::Leaderboard1
    );
    let err = "leaderboard"
        .parse::<ScoringPreset>()
        .unwrap_err()
        .to_string();
    assert!(err.contains("\"leaderboard\""), "{err}");
    for name in ScoringPreset::NAMES {
        assert!(err.contains(name), "{err}");
    }
    assert_eq!(ScoringPreset::default(), ScoringPreset::Paper);
}

#[test]
fn scoring_protocol_serde_round_trip() {
    let p = ScoringProtocol::preset(ScoringPreset::Leaderboard2);
    let text = serde_json::to_string(&p).unwrap();
    let back: ScoringProtocol = serde_json::from_str(&text).unwrap();
    assert_eq!(back, p);
    let toml_text = toml::to_string(&p).unwrap();
    let back: ScoringProtocol = toml::from_str(&toml_text).unwrap();
    assert_eq!(back, p);
}

#[test]
fn scoring_infractions_serialise_all_keys_in_order() {
    let inf = with(&[(InfractionKind::StopSign, 2)]);
    let text = serde_json::to_string(&inf).unwrap();
    assert_eq!(
        text,
        r#"{"collision_pedestrian":0,"collision_vehicle":0,"collision_static":0,"red_light":0,"stop_sign":2,"scenario_timeout":0,"yield_emergency":0}"#
    );
    let back: Infractions = serde_json::from_str(&text).unwrap();
    assert_eq!(back, inf);
    for kind in InfractionKind::ALL {
        assert_eq!(InfractionKind::from_key(kind.key()), Some(kind));
        assert_eq!(
            serde_json::to_string(&kind).unwrap(),
            format!("\"{}\"", kind.key())
        );
    }
    assert_eq!(inf.iter().count(), 7);
    let collected: Infractions = [InfractionKind::RedLight, InfractionKind::RedLight]
        .into_iter()
        .collect();
    assert_eq!(collected.count(InfractionKind::RedLight), 2);
}

#[test]
fn scoring_infractions_deserialise_errors_name_key() {
    let sub: Infractions = serde_json::from_str(r#"{"red_light": 1}"#).unwrap();
    assert_eq!(sub.total(), 1);
    let integral: Infractions = serde_json::from_str(r#"{"red_light": 2.0}"#).unwrap();
    assert_eq!(integral.count(InfractionKind::RedLight), 2);
    for (text, needle) in [
        (r#"{"red_lite": 1}"#, "red_lite"),
        (r#"{"red_light": -1}"#, "red_light"),
        (r#"{"red_light": 1.5}"#, "red_light"),
        (r#"{"red_light": "1"}"#, "red_light"),
        (r#"{"red_light": null}"#, "red_light"),
        (r#"{"stop_sign": 1, "stop_sign": 2}"#, "stop_sign"),
        (r#"{"stop_sign": 99999999999}"#, "stop_sign"),
    ] {
        let err = serde_json::from_str::<Infractions>(text)
            .unwrap_err()
            .to_string();
        assert!(err.contains(needle), "{text}: {err}");
    }
}

#[test]
fn scoring_summary_serde_round_trip() {
    let mut s = parse_summaries(EXAMPLE, "ex.json").unwrap().remove(0);
    let text = serde_json::to_string(&s).unwrap();
    assert!(!text.contains("min_speed_ratios"));
    assert!(text.contains("\"outside_route_lanes_pct\":0.0"));
    assert_eq!(serde_json::from_str::<EpisodeSummary>(&text).unwrap(), s);
    s.min_speed_ratios = vec![0.25];
    s.termination = Termination::AgentCrashed;
    let text = serde_json::to_string(&s).unwrap();
    assert!(text.contains("\"agent_crashed\""));
    assert_eq!(parse_summaries(&text, "x").unwrap(), vec![s]);
    for t in Termination::ALL {
        assert_eq!(
            serde_json::to_string(&t).unwrap(),
            format!("\"{}\"", t.key())
        );
        assert_eq!(Termination::from_key(t.key()), Some(t));
    }
}

#[test]
fn scoring_validation_errors() {
    let ok = summary(100.0, 50.0, 5.0);
    assert!(ok.validate().is_ok());
    let cases: Vec<(EpisodeSummary, &str)> = vec![
        (summary(0.0, 0.0, 0.0), "route_length_m"),
        (summary(-5.0, 0.0, 0.0), "route_length_m"),
        (summary(f64::INFINITY, 0.0, 0.0), "route_length_m"),
        (summary(f64::NAN, 0.0, 0.0), "route_length_m"),
        (summary(100.0, -1.0, 0.0), "traversed_m"),
        (summary(100.0, f64::NAN, 0.0), "traversed_m"),
        (summary(100.0, 1.0, -0.1), "distance_to_target_m"),
        (
            EpisodeSummary {
                outside_route_lanes_pct: 100.5,
                ..ok.clone()
            },
            "outside_route_lanes_pct",
        ),
        (
            EpisodeSummary {
                outside_route_lanes_pct: -1.0,
                ..ok.clone()
            },
            "outside_route_lanes_pct",
        ),
        (
            EpisodeSummary {
                min_speed_ratios: vec![0.5, 1.5],
                ..ok.clone()
            },
            "min_speed_ratios[1]",
        ),
    ];
    for (s, field) in cases {
        match s.validate() {
            Err(ScoreError::Field { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{s:?}: expected a field error on {field}, got {other:?}"),
        }
    }
    // Scoring invalid input still yields figures in range, never NaN.
    let r = ScoringProtocol::paper().score(&summary(f64::NAN, f64::NAN, f64::NAN));
    assert!(r.rc.is_finite() && r.is.is_finite() && r.ds.is_finite());
}

#[test]
fn scoring_parse_array_and_defaults() {
    let text = format!(
        r#"[{EXAMPLE}, {{"route_length_m": 10, "traversed_m": 10, "distance_to_target_m": 0, "termination": "completed"}}]"#
    );
    let v = parse_summaries(&text, "runs.json").unwrap();
    assert_eq!(v.len(), 2);
    assert_eq!(v[1].infractions, Infractions::default());
    assert_eq!(v[1].outside_route_lanes_pct, 0.0);
    assert!(v[1].min_speed_ratios.is_empty());
    assert!(parse_summaries("[]", "e.json").unwrap().is_empty());
}

#[test]
fn scoring_parse_errors_name_file_index_field() {
    let bad = r#"{"route_length_m": 400, "traversed_m": 300, "distance_to_target_m": 95,
        "infractions": {"red_light": -1}, "termination": "completed"}"#;
    let good = EXAMPLE;
    let text = format!("[{good}, {good}, {bad}]");
    let err = parse_err(&text, "runs.json");
    assert_eq!(
        err,
        r#"runs.json: episode 2: field "infractions.red_light": expected a non-negative integer, got -1"#
    );
    // Single object: no episode index.
    let err = parse_err(bad, "one.json");
    assert_eq!(
        err,
        r#"one.json: field "infractions.red_light": expected a non-negative integer, got -1"#
    );
}

#[test]
fn scoring_parse_errors_per_field() {
    let base = |patch: &str| {
        format!(
            r#"{{"route_length_m": 400, "traversed_m": 300, "distance_to_target_m": 95, "termination": "completed"{patch}}}"#
        )
    };
    let cases = [
        (base(r#", "infractions": {"red_lite": 1}"#), r#"field "infractions.red_lite": unknown infraction kind"#),
        (base(r#", "infractions": {"red_light": 1.5}"#), r#"field "infractions.red_light": expected a non-negative integer, got 1.5"#),
        (base(r#", "infractions": {"red_light": "x"}"#), r#"field "infractions.red_light": expected a non-negative integer, got the string "x""#),
        (base(r#", "infractions": [1]"#), r#"field "infractions": expected an object"#),
        (base(r#", "speed": 3"#), r#"field "speed": unknown field"#),
        (base(r#", "outside_route_lanes_pct": "lots""#), r#"field "outside_route_lanes_pct": expected a number"#),
        (base(r#", "outside_route_lanes_pct": 120"#), r#"field "outside_route_lanes_pct": must be in [0, 100]"#),
        (base(r#", "min_speed_ratios": [0.5, "x"]"#), r#"field "min_speed_ratios[1]": expected a number"#),
        (base(r#", "min_speed_ratios": [0.5, 2]"#), r#"field "min_speed_ratios[1]": must be in [0, 1]"#),
        (base(r#", "min_speed_ratios": 0.5"#), r#"field "min_speed_ratios": expected an array"#),
        (
            r#"{"route_length_m": 400, "traversed_m": "far", "distance_to_target_m": 95, "termination": "completed"}"#.to_owned(),
            r#"field "traversed_m": expected a number, got the string "far""#,
        ),
        (
            r#"{"route_length_m": 400, "traversed_m": -3, "distance_to_target_m": 95, "termination": "completed"}"#.to_owned(),
            r#"field "traversed_m": must be a non-negative finite number, got -3"#,
        ),
        (
            r#"{"route_length_m": 0, "traversed_m": 0, "distance_to_target_m": 95, "termination": "completed"}"#.to_owned(),
            r#"field "route_length_m": must be a positive finite number"#,
        ),
        (
            r#"{"traversed_m": 0, "distance_to_target_m": 95, "termination": "completed"}"#.to_owned(),
            r#"field "route_length_m": missing"#,
        ),
        (
            r#"{"route_length_m": 400, "traversed_m": 300, "distance_to_target_m": 95, "termination": "crashed"}"#.to_owned(),
            r#"field "termination": expected one of "completed", "route_deviation", "blocked", "comm_timeout", "agent_crashed", "route_timeout", got the string "crashed""#,
        ),
        (
            r#"{"route_length_m": 400, "traversed_m": 300, "distance_to_target_m": 95}"#.to_owned(),
            r#"field "termination": missing"#,
        ),
    ];
    for (text, needle) in cases {
        let err = parse_err(&text, "f.json");
        assert!(err.starts_with("f.json: field "), "{err}");
        assert!(
            err.contains(needle),
            "{text}\n  got:    {err}\n  wanted: {needle}"
        );
    }
}

#[test]
fn scoring_parse_errors_shape_and_syntax() {
    let err = parse_err("{\n  \"route_length_m\": 400,\n  oops\n}", "bad.json");
    assert!(
        err.starts_with("bad.json: invalid JSON at line 3, column 3: "),
        "{err}"
    );
    match parse_summaries("[1,", "t.json") {
        Err(ScoreError::Json { file, line, .. }) => {
            assert_eq!(file, "t.json");
            assert_eq!(line, 1);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        parse_err("42", "n.json"),
        "n.json: expected a summary object or an array of summary objects, got 42"
    );
    assert_eq!(
        parse_err(&format!("[{EXAMPLE}, 7]"), "a.json"),
        "a.json: episode 1: expected a summary object, got 7"
    );
    let err = parse_err("", "empty.json");
    assert!(
        err.starts_with("empty.json: invalid JSON at line 1"),
        "{err}"
    );
}

#[test]
fn scoring_parse_never_panics_on_odd_input() {
    let deep = "[".repeat(10_000);
    let inputs = [
        deep.as_str(),
        "null",
        "\"str\"",
        "[[]]",
        "{\"route_length_m\": 1e400}",
        "{\"infractions\": {\"red_light\": 1e30}}",
        "[{}]",
        "\u{feff}{}",
        "{\"route_length_m\": 1, \"traversed_m\": 1, \"distance_to_target_m\": 0, \"termination\": \"completed\", \"infractions\": {\"red_light\": 18446744073709551615}}",
        "{\"route_length_m\": 1, \"traversed_m\": 1, \"distance_to_target_m\": 0, \"termination\": \"completed\", \"infractions\": {\"red_light\": -9223372036854775808}}",
    ];
    for text in inputs {
        assert!(parse_summaries(text, "odd.json").is_err(), "{text:.40}");
    }
    let long = format!(
        r#"{{"route_length_m": 400, "traversed_m": 300, "distance_to_target_m": 95, "termination": "{}"}}"#,
        "é".repeat(100)
    );
    let err = parse_err(&long, "u.json");
    assert!(err.contains("..."), "{err}");
}
