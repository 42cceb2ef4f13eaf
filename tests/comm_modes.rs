//! `laco run --comm M` for every mode of the driving model, with 2 and 4 vehicles: each run
//! completes, every vehicle is scored, sends payloads of its mode's size and receives the
//! others' with a measured communication latency, the options are recorded, and nothing
//! stays in /dev/shm. Bad options are named before anything starts.

use serde_json::Value;

mod common;
use common::{laco, run_json};

fn shm_leftovers(run_id: &str) -> Vec<String> {
    let prefix = format!("{run_id}.");
    std::fs::read_dir("/dev/shm")
        .map(|rd| rd.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with(&prefix)).collect())
        .unwrap_or_default()
}

/// Runs `mode` with 2 and 4 vehicles on route r09 and checks the results.
fn mode_runs(mode: &str, extra: &[&str], bytes: std::ops::Range<f64>) {
    for n in ["2", "4"] {
        let mut args = vec!["--scenario", "r09", "--vehicles", n, "--comm", mode, "--range-m", "100000"];
        args.extend_from_slice(extra);
        let v = run_json(&args);
        assert_eq!(v["comm"], mode);
        assert!(v["comm_options"].is_object(), "options recorded: {}", v["comm_options"]);
        let per = v["per_vehicle"].as_array().expect("per-vehicle results");
        assert_eq!(per.len(), n.parse::<usize>().unwrap());
        for p in per {
            let f = |k: &str| p[k].as_f64().unwrap_or_else(|| panic!("{mode} ×{n}: {k} missing in {p}"));
            assert!((0.0..=100.0).contains(&f("ds")) && (0.0..=100.0).contains(&f("rc")), "{p}");
            assert!(f("sent") > 0.0 && f("delivered") > 0.0, "{mode} ×{n}: no traffic: {p}");
            assert!(bytes.contains(&f("mean_payload_bytes")), "{mode} ×{n}: payload {} bytes, expected {bytes:?}", f("mean_payload_bytes"));
            // (A mean can lie above the p95: one stalled message among hundreds of
            // sub-millisecond ones, on a loaded machine, moves the mean but not the p95.)
            assert!(f("mean_latency_ms") > 0.0 && f("p95_latency_ms") > 0.0, "{p}");
        }
        for r in v["routes"].as_array().unwrap() {
            for veh in r["vehicles"].as_array().unwrap() {
                assert_eq!(veh["comm"]["rejected_corrupt"], 0, "{mode}: a clean channel rejects nothing");
            }
            let id = r["run_id"].as_str().unwrap();
            assert!(shm_leftovers(id).is_empty(), "left in /dev/shm: {:?}", shm_leftovers(id));
        }
    }
}

#[test]
fn language_runs_with_two_and_four_vehicles() {
    // Word ids, 4 bytes each: a reasoning text of a few dozen words.
    mode_runs("language", &[], 20.0..2000.0);
}

#[test]
fn visual_runs_with_two_and_four_vehicles() {
    // 44 projected tokens (32 patches, 12 object tokens) × 128 floats × 4 bytes.
    mode_runs("visual", &[], 22_527.0..22_529.0);
}

#[test]
fn naive_kv_runs_with_two_and_four_vehicles() {
    mode_runs("naive-kv", &[], 150_000.0..250_000.0);
}

#[test]
fn laco_runs_with_two_and_four_vehicles() {
    // Smaller than the visual payload.
    mode_runs("laco", &[], 10_000.0..22_528.0);
}

#[test]
fn laco_in_f16_with_ablation_switches_runs() {
    let v = run_json(&["--scenario", "r09", "--comm", "laco", "--kv-dtype", "f16", "--no-ild", "--sskd-depth", "2", "--chsa-ratio", "0.5"]);
    let o = &v["comm_options"];
    assert_eq!((o["kv_dtype"].as_str(), o["ild"].as_bool(), o["chsa_ratio"].as_f64()), (Some("f16"), Some(false), Some(0.5)));
    for p in v["per_vehicle"].as_array().unwrap() {
        // ⌈0.5 · 44⌉ = 22 of the 44 observation tokens, no latent tokens, 2 layers × K and
        // V × 2 heads × 32 dims × 2 bytes, plus 4 bytes of position per token: 11.4 KB.
        let b = p["mean_payload_bytes"].as_f64().unwrap();
        assert!((10_500.0..12_500.0).contains(&b), "{b}");
    }
}

#[test]
fn bad_communication_options_are_named_before_anything_starts() {
    for (args, needle) in [
        (vec!["--comm", "laco", "--chsa-ratio", "0"], "--chsa-ratio"),
        (vec!["--comm", "laco", "--chsa-ratio", "1.5"], "--chsa-ratio"),
        (vec!["--comm", "laco", "--sskd-depth", "0"], "SSKD depth"),
        (vec!["--comm", "laco", "--sskd-depth", "deep"], "SSKD depth"),
        (vec!["--comm", "laco", "--kv-dtype", "f8"], "f32 or f16"),
        (vec!["--comm", "laco", "--latent-steps", "9999"], "--latent-steps"),
        (vec!["--comm", "visual", "--driver", "sensor"], "--driver sensor"),
        (vec!["--comm", "telepathy"], "naive-kv"),
    ] {
        let out = laco().arg("run").args(&args).output().unwrap();
        assert!(!out.status.success(), "{args:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: `{needle}` not in: {err}");
    }
}

#[test]
fn bench_comm_times_every_mode() {
    let out = laco().args(["bench", "comm", "--iters", "3", "--json"]).output().expect("laco runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let modes = v["modes"].as_array().unwrap();
    let names: Vec<&str> = modes.iter().map(|m| m["mode"].as_str().unwrap()).collect();
    assert_eq!(names, ["noncollab", "language", "visual", "naive-kv", "laco"]);
    for m in modes {
        for k in ["comm_ms", "decision_ms", "tick_ms", "payload_bytes"] {
            let (p50, p95) = (m[k]["p50"].as_f64().unwrap(), m[k]["p95"].as_f64().unwrap());
            assert!(p50.is_finite() && p50 >= 0.0 && p95 >= p50, "{}: {k} {p50} {p95}", m["mode"]);
        }
        let sends = m["mode"] != "noncollab";
        assert_eq!(m["payload_bytes"]["p50"].as_f64().unwrap() > 0.0, sends, "{}", m["mode"]);
        assert!(m["decision_ms"]["p50"].as_f64().unwrap() > 0.0);
    }
    assert!(v["language_over_laco"].as_f64().unwrap() > 0.0);
    // The language text has its four headed parts (objects, scene, intent, action); LACO runs its default m.
    assert!(v["language_words"].as_f64().unwrap() >= 5.0, "{}", v["language_words"]);
    assert_eq!(v["latent_steps"].as_u64(), Some(10));
    let out = laco().args(["bench", "comm", "--iters", "0"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--iters"));
}
