//! The driving VLA: gradients reach every parameter in every task, batched training
//! equals single decisions, files round-trip, training resumes exactly, and bad frames
//! are refused with a message.

use laco_model::candle_core::Tensor;
use laco_model::vla::{Batch, Frame, Motion, Prompt, Sample, Task, TrainConfig, Trainer, Vla, VlaConfig};
use laco_model::{ModelConfig, ModelError};

const OBS: usize = 5;
const STATE: usize = 4;
const ROUTE: usize = 3;

fn config() -> (ModelConfig, VlaConfig) {
    let lm = ModelConfig::llama(0, 32, 48, 2, 4, 2);
    let words = ["vehicle", "pedestrian", "ahead", "left", "right", "stop", "go", "slow", "1", "2"];
    let vc = VlaConfig { format: VlaConfig::FORMAT, features: "test-v1".into(), obs_dim: OBS, state_dim: STATE, route_dim: ROUTE, vocab: words.iter().map(|s| s.to_string()).collect(), latent_adapter: false, foreign_adapter: false };
    (lm, vc)
}

/// A sample whose labels depend on its features (so there is something to learn).
fn sample(k: usize, n_obs: usize) -> Sample {
    let x = |i: usize| ((i * 7919 + k * 104_729) % 1000) as f32 / 500.0 - 1.0;
    let obs: Vec<f32> = (0..n_obs * OBS).map(x).collect();
    let near = obs[0] > 0.0;
    Sample {
        frame: Frame { obs, n_obs, state: (0..STATE).map(|i| x(i + 100)).collect(), route: (0..4 * ROUTE).map(|i| x(i + 200)).collect(), n_route: 4 },
        instruction: vec![13 + (k % 3) as u32],
        context: if k % 2 == 0 { vec![9, 21, 14] } else { vec![] },
        description: if near { vec![13, 15, 18] } else { vec![14, 16] },
        motion: Motion { v_des: if near { 2.0 } else { 8.0 }, stop_m: near.then_some(6.0), lead_mps: 0.0, shift_m: 0.2, acc: if near { -2.0 } else { 0.5 } },
        ..Sample::default()
    }
}

fn prompt(s: &Sample, with_context: bool) -> Prompt<'_> {
    Prompt { frame: &s.frame, instruction: &s.instruction, context: if with_context { &s.context } else { &[] }, visual: &[] }
}

#[test]
fn every_parameter_gets_a_gradient_from_the_tasks() {
    let (lm, vc) = config();
    let (vla, varmap) = Vla::new_trainable(lm, vc, 3).unwrap();
    let data: Vec<Sample> = (0..4).map(|k| sample(k, 3 + k % 2)).collect();
    let mut total: Option<Tensor> = None;
    for task in Task::ALL {
        let (loss, parts) = vla.batch_loss(&Batch { samples: data.iter().collect(), task, labels: Default::default() }).unwrap();
        assert!(parts.total.is_finite() && parts.total > 0.0, "{task:?}: {parts:?}");
        total = Some(match total { Some(t) => (t + loss).unwrap(), None => loss });
    }
    let grads = total.unwrap().backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    assert_eq!(vars.len(), vla.named_parameters().len());
    for (name, var) in vars.iter() {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(norm > 0.0 && norm.is_finite(), "gradient of {name} is {norm}");
    }
}

#[test]
fn description_marks_are_read_by_describe_batches_only() {
    let (lm, vc) = config();
    let (vla, _) = Vla::new_trainable(lm, vc, 3).unwrap();
    let plain: Vec<Sample> = (0..3).map(|k| sample(k, 3)).collect();
    let marked: Vec<Sample> = plain.iter().map(|s| Sample { describe_marks: vec![(OBS + 1) as u32, (2 * OBS + 2) as u32], ..s.clone() }).collect();
    let loss = |data: &[Sample], task: Task| vla.batch_loss(&Batch { samples: data.iter().collect(), task, labels: Default::default() }).map(|(_, parts)| parts.total);
    assert_ne!(loss(&plain, Task::Describe).unwrap(), loss(&marked, Task::Describe).unwrap(), "describing reads the marks");
    for task in [Task::Drive, Task::DriveWithContext] {
        assert_eq!(loss(&plain, task).unwrap(), loss(&marked, task).unwrap(), "{task:?} does not");
    }
    let outside = vec![Sample { describe_marks: vec![(3 * OBS) as u32], ..plain[0].clone() }];
    let err = loss(&outside, Task::Describe).unwrap_err().to_string();
    assert!(err.contains("description mark 15 lies outside its 15 observation floats"), "{err}");
}

#[test]
fn the_batched_path_decides_like_a_single_prefill() {
    let (lm, vc) = config();
    let (vla, _) = Vla::new_trainable(lm, vc, 4).unwrap();
    let s = sample(1, 3);
    // A batch of one: the motion head's raw output at <act> vs a decision.
    let single = vla.decide(&prompt(&s, false), None).unwrap();
    let (e, layout) = vla.embed_prompt(&prompt(&s, false), laco_model::vla::special::ACT).unwrap();
    let h = vla.lm.forward_batch(&e.unsqueeze(0).unwrap(), laco_model::Exec::Differentiable).unwrap().squeeze(0).unwrap();
    let batched = vla.motion_at(&h, layout.tail).unwrap();
    assert!((single.v_des - batched.v_des).abs() < 1e-4 && (single.acc - batched.acc).abs() < 1e-4, "{single:?} vs {batched:?}");
    // <bos> <obs> o×3 <state> s <route> r×4 <inst> w <act>
    assert_eq!(layout.len, 2 + 3 + 2 + 1 + 4 + 1 + 1 + 1);
    assert_eq!(layout.obs, 2..5);
}

#[test]
fn training_lowers_the_loss_and_resumes_exactly() {
    let (lm, vc) = config();
    let data: Vec<Sample> = (0..64).map(|k| sample(k, 3)).collect();
    let cfg = TrainConfig { steps: 80, batch: 8, lr: 3e-3, warmup_steps: 5, seed: 1, ..TrainConfig::default() };
    let (vla, varmap) = Vla::new_trainable(lm.clone(), vc.clone(), 5).unwrap();
    let mut a = Trainer::new(vla, varmap, cfg.clone()).unwrap();
    for _ in 0..80 {
        a.train_step(&data).unwrap();
    }
    let mean = |t: &Trainer, task: Task, r: std::ops::Range<usize>| {
        let v: Vec<f32> = t.history[r].iter().filter(|h| h.task == task).map(|h| h.loss.total).collect();
        v.iter().sum::<f32>() / v.len().max(1) as f32
    };
    for task in [Task::Drive, Task::Describe] {
        let (first, last) = (mean(&a, task, 0..20), mean(&a, task, 60..80));
        println!("{task:?}: {first} -> {last}");
        assert!(last < 0.7 * first, "{task:?}: loss {first} -> {last}");
    }

    // Resume: 6 steps, checkpoint, 6 more == resume from the checkpoint, 6 more.
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    let (vla, varmap) = Vla::new_trainable(lm, vc, 6).unwrap();
    let mut b = Trainer::new(vla, varmap, cfg).unwrap();
    for _ in 0..6 {
        b.train_step(&data).unwrap();
    }
    b.save_checkpoint(&ck).unwrap();
    for _ in 0..6 {
        b.train_step(&data).unwrap();
    }
    let mut c = Trainer::resume(&ck, None).unwrap();
    assert_eq!(c.step, 6);
    for _ in 0..6 {
        c.train_step(&data).unwrap();
    }
    for ((n1, t1), (n2, t2)) in b.vla.named_parameters().iter().zip(c.vla.named_parameters()) {
        assert_eq!(n1, &n2);
        let d = (t1 - &t2).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0, "{n1} differs after resuming");
    }
    assert_eq!(b.history, c.history);
}

#[test]
fn save_load_and_bytes_give_the_same_decisions() {
    let (lm, vc) = config();
    let (vla, _) = Vla::new_trainable(lm, vc, 7).unwrap();
    let dir = tempfile::tempdir().unwrap();
    vla.save(dir.path()).unwrap();
    let loaded = Vla::load(dir.path()).unwrap();
    let cfg = std::fs::read_to_string(dir.path().join("config.json")).unwrap();
    let bytes = std::fs::read(dir.path().join("model.safetensors")).unwrap();
    let from_bytes = Vla::from_bytes(&cfg, &bytes, "<test>").unwrap();
    let s = sample(2, 4);
    let want = vla.decide(&prompt(&s, true), None).unwrap();
    assert_eq!(loaded.decide(&prompt(&s, true), None).unwrap(), want);
    assert_eq!(from_bytes.decide(&prompt(&s, true), None).unwrap(), want);
    assert_eq!(loaded.describe_ids(&prompt(&s, false), 5).unwrap(), vla.describe_ids(&prompt(&s, false), 5).unwrap());
    // The same folder reads as a plain language model too.
    let plain = laco_model::Model::load(dir.path()).unwrap();
    assert_eq!(plain.config().vocab_size, loaded.vocab().len());
}

#[test]
fn a_latent_adapter_starts_at_the_identity_and_round_trips() {
    let (lm, vc) = config();
    let (vla, _) = Vla::new_trainable(lm, vc, 7).unwrap();
    let dir = tempfile::tempdir().unwrap();
    vla.save(dir.path()).unwrap();
    let cfg = std::fs::read_to_string(dir.path().join("config.json")).unwrap();
    assert!(!cfg.contains("latent_adapter"), "a model without an adapter writes no field, so its fingerprint stays");
    assert!(vla.latent_adapter().is_none());
    let (adapted, varmap) = vla.with_latent_adapter().unwrap();
    let a = adapted.latent_adapter().expect("the copy has an adapter");
    assert_eq!(a.to_vec2::<f32>().unwrap(), Tensor::eye(32, laco_model::candle_core::DType::F32, &laco_model::candle_core::Device::Cpu).unwrap().to_vec2::<f32>().unwrap());
    assert!(varmap.data().lock().unwrap().contains_key(laco_model::vla::LATENT_ADAPTER), "the adapter is a variable");
    assert!(adapted.with_latent_adapter().is_err(), "a second adapter is refused");
    let s = sample(2, 4);
    assert_eq!(adapted.decide(&prompt(&s, true), None).unwrap(), vla.decide(&prompt(&s, true), None).unwrap(), "no decision reads the adapter");
    adapted.save(dir.path()).unwrap();
    let loaded = Vla::load(dir.path()).unwrap();
    assert_eq!(loaded.latent_adapter().unwrap().to_vec2::<f32>().unwrap(), a.to_vec2::<f32>().unwrap());
    assert_ne!(loaded.fingerprint().unwrap(), vla.fingerprint().unwrap());
    // A foreign adapter beside it: identity maps per layer and KV head, kept by a round trip.
    let (both, _) = loaded.with_foreign_adapter().unwrap();
    assert!(both.with_foreign_adapter().is_err());
    let dir2 = tempfile::tempdir().unwrap();
    both.save(dir2.path()).unwrap();
    let both = Vla::load(dir2.path()).unwrap();
    assert!(both.latent_adapter().is_some());
    let kv = laco_model::LayerKv::new(Tensor::rand(0f32, 1.0, (2, 3, 8), &laco_model::candle_core::Device::Cpu).unwrap(), Tensor::rand(0f32, 1.0, (2, 3, 8), &laco_model::candle_core::Device::Cpu).unwrap()).unwrap();
    let f = laco_model::ForeignKv { per_layer: vec![Some(kv.clone()), None] };
    let g = both.adapt_foreign(&f).unwrap();
    let diff = (&g.per_layer[0].as_ref().unwrap().v - &kv.v).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff < 1e-6 && g.per_layer[1].is_none(), "identity maps change nothing");
}

#[test]
fn the_fingerprint_names_the_model_however_it_was_loaded() {
    let (lm, vc) = config();
    let (vla, _) = Vla::new_trainable(lm.clone(), vc.clone(), 7).unwrap();
    let dir = tempfile::tempdir().unwrap();
    vla.save(dir.path()).unwrap();
    let cfg = std::fs::read_to_string(dir.path().join("config.json")).unwrap();
    let bytes = std::fs::read(dir.path().join("model.safetensors")).unwrap();
    let id = vla.fingerprint().unwrap();
    assert_eq!(id.len(), 16);
    assert_eq!(Vla::load(dir.path()).unwrap().fingerprint().unwrap(), id);
    assert_eq!(Vla::from_bytes(&cfg, &bytes, "<test>").unwrap().fingerprint().unwrap(), id);
    // Another seed (other weights), and the same weights under another config field.
    let (other, _) = Vla::new_trainable(lm.clone(), vc.clone(), 8).unwrap();
    assert_ne!(other.fingerprint().unwrap()[8..], id[8..]);
    assert_eq!(other.fingerprint().unwrap()[..8], id[..8], "same config");
    let renamed = Vla::from_bytes(&cfg.replace("test-v1", "test-v2"), &bytes, "<test>").unwrap();
    assert_ne!(renamed.fingerprint().unwrap()[..8], id[..8]);
    assert_eq!(renamed.fingerprint().unwrap()[8..], id[8..], "same weights");
    // One weight changed by one ulp.
    let mut tensors: Vec<(String, Tensor)> = vla.named_parameters();
    let (name, t) = tensors[0].clone();
    let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[0] = f32::from_bits(v[0].to_bits() + 1);
    tensors[0] = (name, Tensor::from_vec(v, t.dims(), t.device()).unwrap());
    let nudged = tempfile::tempdir().unwrap();
    std::fs::write(nudged.path().join("config.json"), &cfg).unwrap();
    let tensors: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
    laco_model::candle_core::safetensors::save(&tensors, nudged.path().join("model.safetensors")).unwrap();
    assert_ne!(Vla::load(nudged.path()).unwrap().fingerprint().unwrap(), id);
}

#[test]
fn bad_frames_and_configs_are_named() {
    let (lm, vc) = config();
    let (vla, _) = Vla::new_trainable(lm, vc, 8).unwrap();
    let mut s = sample(0, 3);
    s.frame.state.pop();
    let e = vla.decide(&prompt(&s, false), None).unwrap_err();
    assert!(matches!(e, ModelError::Input(_)) && e.to_string().contains("state has 3 floats, expected 4"), "{e}");
    let mut s = sample(0, 3);
    s.frame.obs[4] = f32::NAN;
    assert!(vla.decide(&prompt(&s, false), None).unwrap_err().to_string().contains("not finite"));

    let dir = tempfile::tempdir().unwrap();
    vla.save(dir.path()).unwrap();
    let path = dir.path().join("config.json");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    doc["laco_vla"]["obs_dim"] = serde_json::json!("wide");
    std::fs::write(&path, doc.to_string()).unwrap();
    let e = Vla::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("laco_vla.obs_dim"), "{e}");
    doc["laco_vla"]["obs_dim"] = serde_json::json!(6);
    std::fs::write(&path, doc.to_string()).unwrap();
    let e = Vla::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("vla.obs_proj.fc1.weight") && e.contains("shape"), "{e}");
    doc.as_object_mut().unwrap().remove("laco_vla");
    std::fs::write(&path, doc.to_string()).unwrap();
    let e = Vla::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("laco_vla") && e.contains("plain language model"), "{e}");
}

#[test]
fn training_only_the_lm_head_on_descriptions_leaves_every_other_parameter_as_it_was() {
    let (lm, vc) = config();
    let data: Vec<Sample> = (0..16).map(|k| sample(k, 3)).collect();
    let (vla, varmap) = Vla::new_trainable(lm.clone(), vc.clone(), 7).unwrap();
    let before = vla.named_parameters();
    let cfg = TrainConfig { steps: 6, batch: 4, lr: 1e-2, warmup_steps: 1, mix: [0.0, 1.0, 0.0], train_only: vec!["lm_head".into()], ..TrainConfig::default() };
    let mut t = Trainer::new(vla, varmap, cfg.clone()).unwrap();
    for _ in 0..6 {
        assert_eq!(t.train_step(&data).unwrap().task, Task::Describe);
    }
    for ((name, a), (_, b)) in before.iter().zip(t.vla.named_parameters()) {
        let d = (a - &b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        if name == "lm_head.weight" {
            assert!(d > 0.0, "the LM head did not train");
        } else {
            assert_eq!(d, 0.0, "{name} moved although frozen");
        }
    }

    // A task that cannot reach what is trained, and a name that selects nothing, are refused.
    let refuse = |cfg: TrainConfig| {
        let (vla, varmap) = Vla::new_trainable(lm.clone(), vc.clone(), 7).unwrap();
        Trainer::new(vla, varmap, cfg).err().expect("refused").to_string()
    };
    let err = refuse(TrainConfig { mix: [0.5, 0.5, 0.0], ..cfg.clone() });
    assert!(err.contains("Drive batches") && err.contains("lm_head"), "{err}");
    let err = refuse(TrainConfig { train_only: vec!["lm_head.weight".into(), "model.layer".into()], ..cfg.clone() });
    assert!(err.contains("`model.layer`") && err.contains("lm_head, model, vla"), "{err}");
    let err = refuse(TrainConfig { train_only: vec!["vla.obs_proj.fc1.weight[cols=4..9]".into()], ..cfg.clone() });
    assert!(err.contains("columns of a parameter of shape [32, 5] hold no index 8"), "{err}");
    for (bad, why) in [("lm_head[rows=3..3]", "the range 3..3 is empty"), ("lm_head[3]", "a slice is [rows=SPANS] or [cols=SPANS]"), ("lm_head[rows=x]", "`x` is not an index"), ("lm_head[rows=1", "a slice ends with `]`")] {
        let err = refuse(TrainConfig { train_only: vec![bad.into()], ..cfg.clone() });
        assert!(err.contains(&format!("train only `{bad}`: {why}")), "{err}");
    }

    // Rows and columns of a matrix: only those elements move, the rest of it stays bit-identical.
    let (vla, varmap) = Vla::new_trainable(lm.clone(), vc.clone(), 7).unwrap();
    let before = vla.named_parameters();
    let sliced = vec!["model.embed_tokens.weight[rows=13+15..18]".to_string(), "vla.obs_proj.fc1.weight[cols=4]".to_string(), "lm_head".to_string()];
    let mut t = Trainer::new(vla, varmap, TrainConfig { train_only: sliced, ..cfg.clone() }).unwrap();
    assert_eq!(t.trained_elements().unwrap(), 4 * 32 + 32 + 23 * 32);
    for _ in 0..4 {
        t.train_step(&data).unwrap();
    }
    for ((name, a), (_, b)) in before.iter().zip(t.vla.named_parameters()) {
        let moved = (a - &b).unwrap().abs().unwrap().ne(0f32).unwrap();
        let (rows, cols) = (a.dims()[0], a.dims().get(1).copied().unwrap_or(1));
        let moved: Vec<u8> = moved.flatten_all().unwrap().to_vec1().unwrap();
        for (i, m) in moved.iter().enumerate() {
            let (r, c) = (i / cols, i % cols);
            let may = match name.as_str() {
                "model.embed_tokens.weight" => [13, 15, 16, 17].contains(&r),
                "vla.obs_proj.fc1.weight" => c == 4,
                "lm_head.weight" => true,
                _ => false,
            };
            assert!(*m == 0 || may, "{name}[{r}, {c}] of {rows}x{cols} moved");
        }
        if ["model.embed_tokens.weight", "vla.obs_proj.fc1.weight"].contains(&name.as_str()) {
            assert!(moved.iter().any(|m| *m == 1), "{name} did not train");
        }
    }

    // A dotted group selects every parameter under it, and only those.
    let (vla, varmap) = Vla::new_trainable(lm, vc, 7).unwrap();
    let before = vla.named_parameters();
    let mut t = Trainer::new(vla, varmap, TrainConfig { mix: [1.0, 0.0, 0.0], train_only: vec!["model.layers.1".into()], ..cfg }).unwrap();
    t.train_step(&data).unwrap();
    for ((name, a), (_, b)) in before.iter().zip(t.vla.named_parameters()) {
        let d = (a - &b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d > 0.0, name.starts_with("model.layers.1."), "{name}: moved by {d}");
    }
}
