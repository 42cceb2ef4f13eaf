//! End-to-end tests of `laco score`: runs the built binary on temporary files.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

/// A unique temporary directory, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Self {
        static N: AtomicUsize = AtomicUsize::new(0);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir = std::env::temp_dir().join(format!(
            "laco-score-cli-{}-{}-{nanos}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    fn file(&self, name: &str, text: &str) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn laco(args: &[&str], files: &[&Path]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_laco"))
        .arg("score")
        .args(args)
        .args(files)
        .output()
        .unwrap()
}

fn stdout_json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn assert_close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-9, "{a} != {b}");
}

const EXAMPLE: &str = r#"{"route_length_m": 400.0, "traversed_m": 300.0, "distance_to_target_m": 95.0, "infractions": {"collision_pedestrian": 1, "red_light": 2}, "termination": "route_deviation"}"#;
const SUCCESS: &str = r#"{"route_length_m": 200.0, "traversed_m": 100.0, "distance_to_target_m": 5.0, "termination": "completed", "outside_route_lanes_pct": 20.0}"#;

#[test]
fn json_output_numbers() {
    let dir = TempDir::new();
    let a = dir.file("a.json", EXAMPLE);
    let b = dir.file("b.json", &format!("[{SUCCESS}, {EXAMPLE}]"));
    let v = stdout_json(&laco(&["--json"], &[&a, &b]));
    assert_eq!(v["protocol"], "paper");
    let eps = v["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 3);
    // File order, then array order.
    assert_close(num(&eps[0]["rc"]), 75.0);
    assert_close(num(&eps[0]["is"]), 0.245);
    assert_close(num(&eps[0]["ds"]), 18.375);
    assert_eq!(eps[0]["success"], false);
    assert_close(num(&eps[1]["rc"]), 100.0);
    assert_close(num(&eps[1]["is"]), 1.0);
    assert_close(num(&eps[1]["ds"]), 100.0);
    assert_eq!(eps[1]["success"], true);
    assert_eq!(eps[2], eps[0]);
    let mean = &v["mean"];
    assert_close(num(&mean["rc"]), (75.0 + 100.0 + 75.0) / 3.0);
    assert_close(num(&mean["is"]), (0.245 + 1.0 + 0.245) / 3.0);
    assert_close(num(&mean["ds"]), (18.375 + 100.0 + 18.375) / 3.0);
    let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 3, "{keys:?}");
}

#[test]
fn json_output_leaderboard_preset() {
    let dir = TempDir::new();
    let f = dir.file("s.json", SUCCESS);
    // 50 % traversed: no leaderboard success; 20 % outside lanes: IS 0.8.
    let v = stdout_json(&laco(&["--json", "--preset", "leaderboard-1.0"], &[&f]));
    assert_eq!(v["protocol"], "leaderboard-1.0");
    let ep = &v["episodes"][0];
    assert_eq!(ep["success"], false);
    assert_close(num(&ep["rc"]), 50.0);
    assert_close(num(&ep["is"]), 0.8);
    assert_close(num(&ep["ds"]), 40.0);
}

#[test]
fn table_output() {
    let dir = TempDir::new();
    let f = dir.file("runs.json", &format!("[{EXAMPLE}, {SUCCESS}]"));
    let out = laco(&[], &[&f]);
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 5, "{text}");
    assert!(lines[0].contains("paper"), "{text}");
    assert!(
        lines[1].contains("rc") && lines[1].contains("ds") && lines[1].contains("success"),
        "{text}"
    );
    assert!(
        lines[2].contains("runs.json")
            && lines[2].contains("75.000")
            && lines[2].contains("0.2450"),
        "{text}"
    );
    assert!(
        lines[2].contains("18.375") && lines[2].trim_end().ends_with("no"),
        "{text}"
    );
    assert!(
        lines[3].contains("100.000") && lines[3].trim_end().ends_with("yes"),
        "{text}"
    );
    assert!(
        lines[4].starts_with("mean") && lines[4].contains("87.500") && lines[4].contains("1/2"),
        "{text}"
    );
}

/// Runs `laco score --json` on one bad file and returns stderr, checking failure.
fn fails(name: &str, text: &str) -> String {
    let dir = TempDir::new();
    let good = dir.file("good.json", EXAMPLE);
    let bad = dir.file(name, text);
    let out = laco(&["--json"], &[&good, &bad]);
    assert!(!out.status.success(), "{name} should fail");
    assert!(out.stdout.is_empty(), "no partial report on stdout");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.contains(name), "stderr should name {name}: {err}");
    err
}

#[test]
fn bad_files_exit_nonzero_naming_file_and_field() {
    let neg = EXAMPLE.replace(r#""red_light": 2"#, r#""red_light": -1"#);
    let err = fails("neg.json", &format!("[{EXAMPLE}, {EXAMPLE}, {neg}]"));
    assert!(
        err.contains(r#"neg.json: episode 2: field "infractions.red_light": expected a non-negative integer, got -1"#),
        "{err}"
    );

    let err = fails(
        "unknown_kind.json",
        &EXAMPLE.replace("red_light", "red_lite"),
    );
    assert!(err.contains(r#"field "infractions.red_lite""#), "{err}");

    let err = fails(
        "unknown_key.json",
        &EXAMPLE.replace("traversed_m", "travelled_m"),
    );
    assert!(err.contains(r#"field "travelled_m""#), "{err}");

    let err = fails("text.json", &EXAMPLE.replace("300.0", r#""300""#));
    assert!(
        err.contains(r#"field "traversed_m": expected a number"#),
        "{err}"
    );

    let err = fails("term.json", &EXAMPLE.replace("route_deviation", "crashed"));
    assert!(
        err.contains(r#"field "termination""#) && err.contains("crashed"),
        "{err}"
    );

    let err = fails("range.json", &EXAMPLE.replace("400.0", "0"));
    assert!(err.contains(r#"field "route_length_m""#), "{err}");

    let err = fails("syntax.json", "{\n  \"route_length_m\": 400.0,\n}");
    assert!(
        err.contains("syntax.json: invalid JSON at line 3, column 1"),
        "{err}"
    );

    let err = fails("empty.json", "[]");
    assert!(err.contains("no episode summaries"), "{err}");
}

#[test]
fn missing_file_and_bad_preset_fail() {
    let dir = TempDir::new();
    let missing = dir.0.join("nope.json");
    let out = laco(&[], &[&missing]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.json"));

    let f = dir.file("ok.json", EXAMPLE);
    let out = laco(&["--preset", "leaderboard-3.0"], &[&f]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("leaderboard-3.0") && err.contains("leaderboard-2.0"),
        "{err}"
    );

    // At least one FILE is required.
    let out = laco(&["--json"], &[]);
    assert!(!out.status.success());
}
