//! `laco bench suite` on the smoke suite: every row and column, finite values, the files,
//! and a rerun that resumes from the finished runs instead of repeating them.

use std::process::Command;
use std::time::Instant;

use serde_json::Value;

fn suite(exp: &str, out: &std::path::Path) -> Value {
    let o = Command::new(env!("CARGO_BIN_EXE_laco"))
        .args(["bench", "suite", "--experiment", exp, "--suite", "smoke", "--seeds", "1", "--json", "--out"])
        .arg(out)
        .output()
        .expect("laco runs");
    assert!(o.status.success(), "{exp}: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("JSON")
}

fn check_rows(v: &Value, labels: &[&str]) {
    check_rows_with(v, labels, &vec![2; labels.len()]);
}

/// Every row in order, with `vehicles[i]` vehicles scored in row i, and every column finite.
fn check_rows_with(v: &Value, labels: &[&str], vehicles: &[usize]) {
    let rows = v["rows"].as_array().unwrap();
    let got: Vec<&str> = rows.iter().map(|r| r["label"].as_str().unwrap()).collect();
    assert_eq!(got, labels);
    for (r, &n) in rows.iter().zip(vehicles) {
        assert_eq!(r["seeds"], 1, "{r}");
        for k in ["vehicle_ds", "vehicle_rc"] {
            let per = r[k].as_array().unwrap();
            assert_eq!(per.len(), n, "{k}: {r}");
            assert!(per.iter().all(|s| s["mean"].as_f64().is_some_and(|m| (0.0..=100.0).contains(&m))), "{k}: {r}");
        }
        for k in ["ds", "rc", "latency_ms", "payload_kb", "traffic_kb_per_tick", "wall_ms_per_tick"] {
            let m = r[k]["mean"].as_f64().unwrap_or_else(|| panic!("{k} missing: {r}"));
            assert!(m.is_finite() && m >= 0.0, "{k} = {m}");
        }
        assert!(r["command"].as_str().unwrap().starts_with("laco run --suite smoke --seed K"));
    }
}

#[test]
fn main_experiment_has_every_paradigm() {
    let dir = tempfile::tempdir().unwrap();
    let v = suite("main", dir.path());
    check_rows(&v, &["noncollab", "language", "visual", "naive-kv", "laco", "late fusion (model)", "late fusion (sensor expert)", "noncollab (ego-only model)", "laco (ego-only model)"]);
    let rows = v["rows"].as_array().unwrap();
    // The training-free rows drive the ego-only model, written out beside the runs.
    let ego = dir.path().join("models").join("ego-only");
    for r in &rows[7..] {
        assert!(r["command"].as_str().unwrap().ends_with(&format!("--model {}", ego.display())), "{r}");
    }
    assert!(ego.join("config.json").is_file() && ego.join("model.safetensors").is_file());
    let kb = |i: usize| rows[i]["payload_kb"]["mean"].as_f64().unwrap();
    assert_eq!(kb(0), 0.0, "noncollab sends nothing");
    assert!(kb(4) < kb(2) && kb(2) < kb(3), "laco < visual < naive-kv in size");
    let md = std::fs::read_to_string(dir.path().join("main.md")).unwrap();
    assert!(md.contains("| laco |") && md.contains("V1 DS"));
}

#[test]
fn depth_sweep_draws_its_curve_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let first = suite("depth", dir.path());
    check_rows(&first, &["laco", "laco"]);
    let xs: Vec<f64> = first["rows"].as_array().unwrap().iter().map(|r| r["x"].as_f64().unwrap()).collect();
    assert_eq!(xs, [5.0, 100.0]);
    let kb: Vec<f64> = first["rows"].as_array().unwrap().iter().map(|r| r["payload_kb"]["mean"].as_f64().unwrap()).collect();
    assert!(kb[1] > 4.0 * kb[0], "all layers carry more than one: {kb:?}");
    let png = std::fs::read(dir.path().join("depth.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert_eq!(std::fs::read_dir(dir.path().join("runs")).unwrap().count(), 2);
    // A rerun finds both runs done.
    let t = Instant::now();
    let again = suite("depth", dir.path());
    assert!(t.elapsed().as_secs_f64() < 5.0, "resumed runs are not repeated");
    assert_eq!(first["rows"], again["rows"]);
    // Every run names the model that drove it; a run kept from another model is redone.
    let model = first["model"].as_str().unwrap().to_string();
    assert!(model.len() == 16 && model.chars().all(|c| c.is_ascii_hexdigit()), "{model}");
    assert!(first["runs"].as_array().unwrap().iter().all(|r| r["model"] == model.as_str()));
    let mut files: Vec<_> = std::fs::read_dir(dir.path().join("runs")).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    let stale = &files[0];
    let mut run: Value = serde_json::from_str(&std::fs::read_to_string(stale).unwrap()).unwrap();
    run["model"] = "0123456789abcdef".into();
    run["ds"] = 123.0.into();
    std::fs::write(stale, serde_json::to_string(&run).unwrap()).unwrap();
    let untouched = std::fs::read_to_string(&files[1]).unwrap();
    let redone = suite("depth", dir.path());
    let scores = |v: &Value| v["rows"].as_array().unwrap().iter().map(|r| (r["ds"]["mean"].as_f64().unwrap(), r["rc"]["mean"].as_f64().unwrap())).collect::<Vec<_>>();
    assert_eq!(scores(&first), scores(&redone), "the stale run is replaced, not averaged in");
    let run: Value = serde_json::from_str(&std::fs::read_to_string(stale).unwrap()).unwrap();
    assert_eq!(run["model"], model.as_str());
    assert_eq!(std::fs::read_to_string(&files[1]).unwrap(), untouched);
}

#[test]
fn bad_suite_arguments_are_named() {
    for (args, needle) in [(vec!["--experiment", "tables"], "--experiment"), (vec!["--experiment", "main", "--seeds", "0"], "--seeds"), (vec!["--experiment", "main", "--jobs", "0"], "--jobs")] {
        let o = Command::new(env!("CARGO_BIN_EXE_laco")).args(["bench", "suite"]).args(&args).output().unwrap();
        assert!(!o.status.success());
        assert!(String::from_utf8_lossy(&o.stderr).contains(needle), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    }
}

#[test]
fn attention_study_reports_every_layer() {
    let dir = tempfile::tempdir().unwrap();
    let v = suite("attention", dir.path());
    let s = &v["studies"][0];
    let layers = s["layers"].as_u64().unwrap() as usize;
    assert_eq!(layers, 6);
    for k in ["entropy_ego", "entropy_full_fusion", "foreign_share_full", "foreign_share_sskd"] {
        let a = s[k].as_array().unwrap();
        assert_eq!(a.len(), layers, "{k}");
        assert!(a.iter().all(|x| x.as_f64().unwrap().is_finite() && x.as_f64().unwrap() >= 0.0), "{k}: {a:?}");
    }
    let l_comm = s["l_comm"].as_u64().unwrap() as usize;
    // SSKD: nothing received is attended to at or beyond L_comm; full depth attends everywhere.
    for l in 0..layers {
        let sskd = s["foreign_share_sskd"][l].as_f64().unwrap();
        let full = s["foreign_share_full"][l].as_f64().unwrap();
        assert!(if l < l_comm { sskd > 0.0 } else { sskd == 0.0 }, "layer {l}: {sskd}");
        assert!(full > 0.0 && full < 100.0, "layer {l}: {full}");
    }
    let top = s["top_share"].as_array().unwrap();
    assert_eq!(top.len(), 100);
    let y = |k: usize| top[k][1].as_f64().unwrap();
    assert!((y(99) - 100.0).abs() < 1e-6 && (0..99).all(|k| y(k) <= y(k + 1) + 1e-9), "a cumulative share");
    has_files(dir.path(), &["attention.md", "attention.json", "attention-sparsity.png", "attention-entropy.png"]);
}

#[test]
fn speed_compares_every_mode_with_language_and_visual() {
    let dir = tempfile::tempdir().unwrap();
    let v = suite("speed", dir.path());
    let rows = v["rows"].as_array().unwrap();
    let modes: Vec<&str> = rows.iter().map(|r| r["mode"].as_str().unwrap()).collect();
    assert_eq!(modes, ["noncollab", "language", "visual", "naive-kv", "laco"]);
    for r in rows {
        for k in ["tick_ms", "comm_ms", "payload_kb", "speedup_vs_language", "speedup_vs_visual"] {
            let m = r[k]["mean"].as_f64().unwrap();
            assert!(m.is_finite() && m >= 0.0, "{k}: {r}");
        }
    }
    assert!((rows[1]["speedup_vs_language"]["mean"].as_f64().unwrap() - 1.0).abs() < 1e-9);
    // Per seed, the latency ratio comes with the language text's length it follows.
    let seed = &v["per_seed"][0];
    assert!(seed["language_words"].as_f64().unwrap() >= 5.0 && seed["latent_steps"].as_u64() == Some(10), "{seed}");
    let md = std::fs::read_to_string(dir.path().join("speed.md")).unwrap();
    assert!(md.contains("per seed: ") && md.contains(" words)"), "{md}");
}

/// Every file of `names` exists in `dir`.
fn has_files(dir: &std::path::Path, names: &[&str]) {
    for f in names {
        assert!(dir.join(f).exists(), "{f}");
    }
}

/// The sweep's x values and mean payload sizes (KB), row by row.
fn xs_and_kb(v: &Value) -> (Vec<f64>, Vec<f64>) {
    let rows = v["rows"].as_array().unwrap();
    (rows.iter().map(|r| r["x"].as_f64().unwrap()).collect(), rows.iter().map(|r| r["payload_kb"]["mean"].as_f64().unwrap()).collect())
}

#[test]
fn ablation_has_every_row_of_table_2() {
    let dir = tempfile::tempdir().unwrap();
    let v = suite("ablation", dir.path());
    let labels = ["none (ILD x, CHSA x, SSKD x)", "SSKD only (ILD x, CHSA x)", "ILD + CHSA (SSKD x)", "ILD + SSKD (CHSA x, full)", "LACO (ILD + CHSA + SSKD)"];
    check_rows(&v, &labels);
    let kb: Vec<f64> = v["rows"].as_array().unwrap().iter().map(|r| r["payload_kb"]["mean"].as_f64().unwrap()).collect();
    // SSKD cuts layers and CHSA cuts tokens: the full method sends the least, nothing cut the most.
    assert!(kb[4] < kb[3] && kb[4] < kb[2] && kb[1] < kb[0] && kb.iter().all(|&k| k <= kb[0]), "{kb:?}");
    assert!(std::fs::read_to_string(dir.path().join("ablation.md")).unwrap().contains("| LACO (ILD + CHSA + SSKD) |"));
}

#[test]
fn ratio_sweep_keeps_more_tokens_at_higher_retention() {
    let dir = tempfile::tempdir().unwrap();
    let v = suite("ratio", dir.path());
    check_rows(&v, &["laco", "laco"]);
    let (xs, kb) = xs_and_kb(&v);
    assert_eq!(xs, [10.0, 100.0]);
    assert!(kb[1] > 2.0 * kb[0], "all tokens weigh more than a tenth: {kb:?}");
    let png = std::fs::read(dir.path().join("ratio.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // --replot draws the same figure again from ratio.json alone, running nothing.
    std::fs::remove_file(dir.path().join("ratio.png")).unwrap();
    std::fs::remove_dir_all(dir.path().join("runs")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_laco")).args(["bench", "suite", "--experiment", "ratio", "--suite", "smoke", "--replot", "--out"]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(std::fs::read(dir.path().join("ratio.png")).unwrap(), png);
    assert!(!dir.path().join("runs").exists(), "nothing was run");
    std::fs::write(dir.path().join("ratio.json"), "{}").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_laco")).args(["bench", "suite", "--experiment", "ratio", "--replot", "--out"]).arg(dir.path()).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("ratio.json"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn latent_step_sweep_sends_latent_tokens() {
    let dir = tempfile::tempdir().unwrap();
    let v = suite("latent-steps", dir.path());
    check_rows(&v, &["laco", "laco"]);
    let (xs, kb) = xs_and_kb(&v);
    assert_eq!(xs, [0.0, 10.0]);
    assert!(kb[1] > kb[0], "ten latent steps add ten tokens: {kb:?}");
    assert_eq!(&std::fs::read(dir.path().join("latent-steps.png")).unwrap()[1..4], b"PNG");
}

#[test]
fn channel_sweep_covers_every_mode_and_impairment() {
    let dir = tempfile::tempdir().unwrap();
    let v = suite("channel", dir.path());
    let mut labels = Vec::new();
    for m in ["language", "visual", "naive-kv", "laco"] {
        for k in ["drop", "latency ms", "bandwidth Mbit/s"] {
            labels.push(format!("{m} / {k}"));
        }
    }
    check_rows(&v, &labels.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(xs_and_kb(&v).0, [0.9, 1000.0, 1.0].repeat(4));
    has_files(dir.path(), &["channel.md", "channel-drop.png", "channel-latency.png", "channel-bandwidth.png"]);
}

#[test]
fn scale_sweep_scores_every_vehicle() {
    let dir = tempfile::tempdir().unwrap();
    let v = suite("scale", dir.path());
    check_rows_with(&v, &["noncollab", "noncollab", "laco", "laco"], &[2, 4, 2, 4]);
    let (xs, _) = xs_and_kb(&v);
    assert_eq!(xs, [2.0, 4.0, 2.0, 4.0]);
    let traffic: Vec<f64> = v["rows"].as_array().unwrap().iter().map(|r| r["traffic_kb_per_tick"]["mean"].as_f64().unwrap()).collect();
    assert!(traffic[0] == 0.0 && traffic[3] > traffic[2] && traffic[2] > 0.0, "four senders send more than two: {traffic:?}");
}
