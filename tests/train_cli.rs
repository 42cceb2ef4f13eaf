//! `laco train` end to end on a tiny model: expert rollouts are collected, the loss falls,
//! the outputs are written, a run resumes from its checkpoint, and the trained folder drives.

use std::path::Path;
use std::process::Command;

fn laco(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_laco")).args(args).output().expect("run laco")
}

fn history(dir: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("checkpoint/trainer.json")).expect("trainer state");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["history"].as_array().unwrap().clone()
}

fn mean_loss(h: &[serde_json::Value], task: &str, first: bool, n: usize) -> f64 {
    let v: Vec<f64> = h.iter().filter(|r| r["task"] == task).map(|r| r["loss"]["total"].as_f64().unwrap()).collect();
    assert!(v.len() >= 2 * n, "{task}: only {} steps", v.len());
    let part = if first { &v[..n] } else { &v[v.len() - n..] };
    part.iter().sum::<f64>() / n as f64
}

const TINY: [&str; 24] = [
    "--routes", "3", "--overtake-routes", "1", "--shift-repeat", "1", "--suite-routes", "false", "--seeds", "1", "--batch", "6", "--lr", "5e-3", "--hidden", "32", "--layers", "2", "--heads", "2", "--kv-heads", "1", "--mlp", "64",
];

#[test]
fn a_tiny_model_trains_resumes_and_drives() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = out.to_str().unwrap();
    let mut args = vec!["train", "--out", o, "--steps", "150", "--checkpoint-every", "75", "--max-ticks", "200", "--traffic", "10", "--dagger-at", "100"];
    args.extend(TINY);
    let r = laco(&args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    for f in ["model/config.json", "model/model.safetensors", "loss.png", "train.json", "checkpoint/trainer.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("model/config.json")).unwrap()).unwrap();
    assert_eq!((config["laco_vla"]["features"].as_str(), config["laco_vla"]["obs_dim"].as_u64()), (Some("laco-world-v4"), Some(137)), "a new model reads the v4 layout: {}", config["laco_vla"]);
    let h = history(&out);
    assert_eq!(h.len(), 150);
    let (first, last) = (mean_loss(&h, "describe", true, 8), mean_loss(&h, "describe", false, 8));
    assert!(last < 0.8 * first, "description loss {first:.3} -> {last:.3}");
    let (first, last) = (mean_loss(&h, "drive", true, 15), mean_loss(&h, "drive", false, 15));
    assert!(last < first, "driving loss {first:.3} -> {last:.3}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("train.json")).unwrap()).unwrap();
    assert!(report["samples_train"].as_u64().unwrap() > 100);
    let rounds = report["dagger_rounds"].as_array().expect("dagger_rounds");
    assert_eq!(rounds.len(), 1, "one DAgger round: {rounds:?}");
    assert_eq!(rounds[0][0], 100);
    assert!(rounds[0][1].as_u64().unwrap() > 50, "the model's own drives were recorded: {rounds:?}");
    let time = &report["time"];
    let steps_timed = |t: &serde_json::Value| t["steps"].as_array().expect("time.steps").iter().map(|x| x["steps"].as_u64().unwrap()).sum::<u64>();
    assert_eq!(steps_timed(time), 150, "every step is timed under its task: {time}");
    assert_eq!(time["dagger_s"].as_array().map(Vec::len), Some(1), "{time}");

    // Resume to 170 steps: the history continues.
    let mut args = vec!["train", "--out", o, "--steps", "170", "--resume", "--max-ticks", "200", "--traffic", "10", "--dagger-at", "100"];
    args.extend(TINY);
    let r = laco(&args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(String::from_utf8_lossy(&r.stderr).contains("resuming at step 150"));
    let h2 = history(&out);
    assert_eq!(h2.len(), 170);
    assert_eq!(&h2[..150], &h[..], "resuming keeps the history");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("train.json")).unwrap()).unwrap();
    assert_eq!((report["time"]["from_step"].as_u64(), steps_timed(&report["time"])), (Some(150), 20), "the resumed part is timed");
    // The checkpoint keeps every validation, those before the resume too (steps 75, 150, 170).
    let state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint/trainer.json")).unwrap()).unwrap();
    let steps: Vec<u64> = state["validation"].as_array().expect("validation").iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [75, 150, 170]);
    assert_eq!(state["validation"][2]["drive"], report["final_validation"]["drive"], "the last validation is the final one");

    // `laco model loss-plot` redraws the curves from the checkpoint alone.
    let png = tmp.path().join("again.png");
    let r = laco(&["model", "loss-plot", "--checkpoint", out.join("checkpoint").to_str().unwrap(), "--out", png.to_str().unwrap()]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(String::from_utf8_lossy(&r.stderr).contains("170 steps, 3 validations"), "{}", String::from_utf8_lossy(&r.stderr));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(bytes, std::fs::read(out.join("loss.png")).unwrap(), "the same figure as the run's own loss.png");

    // The trained folder loads and drives a route (badly: it trained for seconds).
    let model = out.join("model");
    let r = laco(&["sim", "--suite", "smoke", "--driver", "model", "--model", model.to_str().unwrap(), "--json"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(v["driver"], "model");
}

#[test]
fn bad_training_arguments_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path().join("x");
    let o = o.to_str().unwrap();
    for (args, needle) in [
        (vec!["train", "--out", o, "--steps", "0"], "--steps"),
        (vec!["train", "--out", o, "--noise", "2"], "--noise"),
        (vec!["train", "--out", o, "--shift-repeat", "0"], "--shift-repeat"),
        (vec!["train", "--out", o, "--dagger-at", "0"], "--dagger-at"),
        (vec!["train", "--out", o, "--dagger-at", "x"], "--dagger-at"),
        (vec!["train", "--out", o, "--mix", "0.5,0.5"], "--mix"),
        (vec!["train", "--out", o, "--mix", "1,-1,1"], "--mix"),
        (vec!["train", "--out", o, "--mix", "0,0,0"], "--mix"),
        (vec!["train", "--out", o, "--mix", "a,b,c"], "--mix"),
        (vec!["train", "--out", o, "--features", "laco-world-v99"], "laco-world-v99"),
        (vec!["train", "--out", o, "--dagger-comm", "noncollab,language"], "not language"),
        (vec!["train", "--out", o, "--dagger-comm", "lacoo"], "lacoo"),
        (vec!["train", "--out", o, "--payload-grad"], "--payload-grad"),
        (vec!["train", "--out", o, "--payload-grad", "--collab-mix", "1,0"], "--payload-grad"),
        (vec!["train", "--out", o, "--latent-adapter"], "--init"),
        (vec!["train", "--out", o, "--resume", "--routes", "1", "--seeds", "1", "--max-ticks", "20", "--suite-routes", "false"], "no checkpoint"),
    ] {
        let r = laco(&args);
        assert!(!r.status.success());
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(err.contains(needle) && !err.contains("panicked"), "{err}");
    }
    // A checkpoint that is missing or not a trainer state is named with its file and field.
    let bad = tmp.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    let png = tmp.path().join("p.png");
    let (b, p) = (bad.to_str().unwrap(), png.to_str().unwrap());
    for (text, needle) in [(None, "trainer.json"), (Some("{\"history\": [{\"step\": \"x\"}]}"), "history[0].step"), (Some("{\"history\": []}"), "no training steps")] {
        if let Some(t) = text {
            std::fs::write(bad.join("trainer.json"), t).unwrap();
        }
        let r = laco(&["model", "loss-plot", "--checkpoint", b, "--out", p]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success() && err.contains(needle) && err.contains("--checkpoint") && !err.contains("panicked"), "{err}");
        assert!(!png.exists());
    }
}

#[test]
fn fine_tuning_keeps_the_models_feature_layout() {
    // The ego-only model reads the v3 layout (6 object tokens); fine-tuning it collects its
    // samples in that layout, whatever a new model would get.
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ft");
    let weights = concat!(env!("CARGO_MANIFEST_DIR"), "/crates/laco-model/weights/ego-only");
    let args = ["train", "--out", out.to_str().unwrap(), "--init", weights, "--steps", "3", "--no-dagger", "--max-ticks", "40", "--traffic", "5", "--routes", "2", "--overtake-routes", "0", "--suite-routes", "false", "--seeds", "1", "--batch", "4"];
    let r = laco(&args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("model/config.json")).unwrap()).unwrap();
    assert_eq!((config["laco_vla"]["features"].as_str(), config["laco_vla"]["obs_dim"].as_u64()), (Some("laco-world-v3"), Some(144)), "{}", config["laco_vla"]);
}

#[test]
fn fine_tuning_widens_a_model_only_to_a_layout_that_extends_its_own() {
    let tmp = tempfile::tempdir().unwrap();
    let short = ["--steps", "3", "--no-dagger", "--max-ticks", "40", "--traffic", "5", "--routes", "2", "--overtake-routes", "0", "--suite-routes", "false", "--seeds", "1", "--batch", "4"];
    let features = |dir: &Path| {
        let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("model/config.json")).unwrap()).unwrap();
        let v = &config["laco_vla"];
        (v["features"].as_str().map(String::from), v["obs_dim"].as_u64(), v["state_dim"].as_u64())
    };
    // A tiny v4 model, widened to v6: the kerb fields are appended to the observation
    // tokens, the lead to the state token.
    let v4 = tmp.path().join("v4");
    let mut args = vec!["train", "--out", v4.to_str().unwrap(), "--hidden", "32", "--layers", "1", "--heads", "2", "--kv-heads", "1", "--mlp", "64"];
    args.extend(short);
    let r = laco(&args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert_eq!(features(&v4), (Some("laco-world-v4".into()), Some(137), Some(52)));
    let v5 = tmp.path().join("v5");
    let init = v4.join("model");
    let mut args = vec!["train", "--out", v5.to_str().unwrap(), "--init", init.to_str().unwrap(), "--features", "laco-world-v6"];
    args.extend(short);
    let r = laco(&args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(String::from_utf8_lossy(&r.stderr).contains("widening its features from laco-world-v4 to laco-world-v6"));
    assert_eq!(features(&v5), (Some("laco-world-v6".into()), Some(139), Some(55)));
    // The ego-only v3 model cannot become v5: v5 is not v3 with fields appended.
    let weights = concat!(env!("CARGO_MANIFEST_DIR"), "/crates/laco-model/weights/ego-only");
    let refused = tmp.path().join("no");
    let mut args = vec!["train", "--out", refused.to_str().unwrap(), "--init", weights, "--features", "laco-world-v5"];
    args.extend(short);
    let r = laco(&args);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("laco-world-v3") && err.contains("does not extend"), "{err}");
}

#[test]
fn training_only_what_descriptions_read_leaves_the_driving_weights_as_they_were() {
    let tmp = tempfile::tempdir().unwrap();
    let short = ["--steps", "3", "--no-dagger", "--max-ticks", "40", "--traffic", "5", "--routes", "2", "--overtake-routes", "0", "--suite-routes", "false", "--seeds", "1", "--batch", "4"];
    let weights = concat!(env!("CARGO_MANIFEST_DIR"), "/crates/laco-model/weights/ego-only");
    let out = tmp.path().join("desc");
    let mut args = vec!["train", "--out", out.to_str().unwrap(), "--init", weights, "--train-only", "describe", "--mix", "0,1,0"];
    args.extend(short);
    let r = laco(&args);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{err}");
    // The ego-only model's layout (v3) has no description slots: the LM head and the
    // embeddings of words no instruction holds.
    assert!(err.contains("parameters (lm_head, model.embed_tokens.weight[rows="), "{err}");
    let (before, after) = (laco_model::vla::Vla::load(weights).unwrap(), laco_model::vla::Vla::load(out.join("model")).unwrap());
    let vocab = before.vocab();
    let driving: Vec<u32> = "follow the lane turn left at junction go straight right".split(' ').map(|w| vocab.id(w).unwrap()).collect();
    for ((name, a), (_, b)) in before.named_parameters().iter().zip(after.named_parameters()) {
        let moved: Vec<u8> = (a - &b).unwrap().abs().unwrap().ne(0f32).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        match name.as_str() {
            "lm_head.weight" => assert!(moved.contains(&1), "the LM head did not train"),
            "model.embed_tokens.weight" => {
                let d = a.dims()[1];
                for id in driving.iter().chain(&[laco_model::vla::special::BOS, laco_model::vla::special::ACT, laco_model::vla::special::OBS]) {
                    assert!(moved[*id as usize * d..(*id as usize + 1) * d].iter().all(|m| *m == 0), "the embedding of {id}, which driving reads, moved");
                }
                assert!(moved.contains(&1), "no description word's embedding trained");
            }
            _ => assert!(!moved.contains(&1), "{name} moved"),
        }
    }
    // Driving batches would train none of it: refused before any rollout.
    let no = tmp.path().join("no");
    let mut args = vec!["train", "--out", no.to_str().unwrap(), "--init", weights, "--train-only", "describe"];
    args.extend(short);
    let r = laco(&args);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("--train-only describe trains what descriptions alone read") && !err.contains("episodes recorded"), "{err}");
}

#[test]
fn a_latent_adapter_trained_through_payloads_moves_nothing_else() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = concat!(env!("CARGO_MANIFEST_DIR"), "/crates/laco-model/weights/ego-only");
    let out = tmp.path().join("adapter");
    let args = [
        "train", "--out", out.to_str().unwrap(), "--init", weights, "--latent-adapter", "--payload-grad", "--train-only", "vla.latent_adapter", "--mix", "0,0,0", "--collab-mix", "0,1", "--collab-depths", "1",
        "--steps", "2", "--no-dagger", "--max-ticks", "60", "--traffic", "5", "--routes", "2", "--overtake-routes", "0", "--suite-routes", "false", "--seeds", "1", "--batch", "4",
    ];
    let r = laco(&args);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{err}");
    assert!(err.contains("adding a latent adapter at the identity") && err.contains("parameters (vla.latent_adapter)"), "{err}");
    let (before, after) = (laco_model::vla::Vla::load(weights).unwrap(), laco_model::vla::Vla::load(out.join("model")).unwrap());
    let a = after.latent_adapter().expect("the trained model keeps its adapter");
    let d = a.dims()[0];
    let eye = laco_model::candle_core::Tensor::eye(d, laco_model::candle_core::DType::F32, &laco_model::candle_core::Device::Cpu).unwrap();
    let off: f32 = (a - &eye).unwrap().abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
    assert!(off > 0.0, "the receivers' loss moved the adapter");
    let mut rest = after.named_parameters();
    rest.retain(|(n, _)| n != laco_model::vla::LATENT_ADAPTER);
    assert_eq!(rest.len(), before.named_parameters().len());
    for ((name, x), (_, y)) in before.named_parameters().iter().zip(&rest) {
        let moved: f32 = (x - y).unwrap().abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert_eq!(moved, 0.0, "{name} moved");
    }
}
