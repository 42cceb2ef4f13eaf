//! `laco sim` and `laco bench sim` as a user runs them.

use std::path::PathBuf;

mod common;
use common::laco;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("laco-sim-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

fn run_json(args: &[&str]) -> serde_json::Value {
    let out = laco().args(args).output().expect("laco runs");
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

#[test]
fn two_runs_with_the_same_seed_print_identical_json() {
    let args = ["sim", "--suite", "smoke", "--driver", "sensor", "--seed", "11", "--json"];
    let a = laco().args(args).output().expect("runs");
    let b = laco().args(args).output().expect("runs");
    assert!(a.status.success() && b.status.success());
    assert_eq!(a.stdout, b.stdout);
}

#[test]
fn json_has_routes_means_and_per_vehicle_figures() {
    let v = run_json(&["sim", "--suite", "smoke", "--json"]);
    let routes = v["routes"].as_array().expect("routes");
    assert_eq!(routes.len(), 1);
    let r = &routes[0];
    assert!(r["route"].is_string() && r["hidden_hazard"].is_boolean());
    let vehicles = r["vehicles"].as_array().expect("vehicles");
    assert_eq!(vehicles.len(), 2);
    for (k, veh) in vehicles.iter().enumerate() {
        assert_eq!(veh["id"].as_u64(), Some(k as u64));
        for f in ["ds", "rc", "is"] {
            let x = veh[f].as_f64().expect(f);
            assert!(x.is_finite() && x >= 0.0);
        }
        assert!(veh["success"].is_boolean());
        assert!(veh["termination"].is_string());
        assert_eq!(veh["infractions"].as_object().expect("infractions").len(), 7);
    }
    for f in ["ds", "rc", "is"] {
        assert!(v["mean"][f].as_f64().is_some());
    }
    let per = v["per_vehicle"].as_array().expect("per_vehicle");
    assert_eq!(per.len(), 2);
    assert_eq!(per[1]["id"].as_u64(), Some(1));
}

#[test]
fn render_writes_png_frames() {
    let dir = scratch("render");
    let out = laco()
        .args(["sim", "--suite", "smoke", "--render"])
        .arg(&dir)
        .args(["--render-every", "100"])
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let pngs: Vec<_> = std::fs::read_dir(&dir).expect("dir").flatten().filter(|e| e.path().extension().is_some_and(|x| x == "png")).collect();
    assert!(pngs.len() >= 2, "{} frames", pngs.len());
    let bytes = std::fs::read(pngs[0].path()).expect("png");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_scenario_file_names_file_line_and_field() {
    let dir = scratch("bad");
    let f = dir.join("bad.toml");
    std::fs::write(
        &f,
        "name = \"bad\"\n[[route]]\nname = \"x\"\nstart = { junction = [1, 1], arm = \"south\", distance_m = 50.0 }\nturns = [\"sideways\"]\nend_m = 40.0\n",
    )
    .expect("write");
    let out = laco().args(["sim", "--scenario"]).arg(&f).output().expect("runs");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml:5:"), "{err}");
    assert!(err.contains("route[0].turns[0]"), "{err}");

    std::fs::write(
        &f,
        "name = \"bad\"\n[[route]]\nname = \"x\"\nstart = { junction = [1, 1], arm = \"south\", distance_m = 500.0 }\nturns = [\"left\"]\nend_m = 40.0\n",
    )
    .expect("write");
    let out = laco().args(["sim", "--scenario"]).arg(&f).output().expect("runs");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml:4:") && err.contains("route[0].start.distance_m"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_sim_reports_ticks_per_second() {
    let v = run_json(&["bench", "sim", "--ticks", "200", "--json"]);
    let tps = v["ticks_per_s"].as_f64().expect("ticks_per_s");
    assert!(tps > 0.0);
    assert_eq!(v["vehicles"].as_u64(), Some(2));
}
