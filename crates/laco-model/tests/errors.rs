//! Bad model folders and bad inputs give typed errors naming the file and the tensor or
//! field, never a panic.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use common::fixture;
use laco_model::candle_core::{DType, Device, Tensor};
use laco_model::{ForwardOptions, Model, ModelError, logits_json};

/// A writable copy of a fixture.
fn copy_fixture(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let dst = dir.path().join(name);
    std::fs::create_dir(&dst).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(fixture(name).join(f), dst.join(f)).unwrap();
    }
    (dir, dst)
}

fn tensors(dir: &Path) -> HashMap<String, Tensor> {
    laco_model::candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap()
}

fn write_tensors(dir: &Path, t: &HashMap<String, Tensor>) {
    laco_model::candle_core::safetensors::save(t, dir.join("model.safetensors")).unwrap();
}

fn edit_config(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn missing_tensor() {
    let (_tmp, dir) = copy_fixture("qwen2-tiny");
    let mut t = tensors(&dir);
    t.remove("model.layers.1.self_attn.k_proj.bias");
    write_tensors(&dir, &t);
    let e = Model::load(&dir).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(e, ModelError::MissingTensor { ref name, .. } if name == "model.layers.1.self_attn.k_proj.bias"),
        "{msg}"
    );
    assert!(msg.contains("model.safetensors"), "{msg}");

    // Untied models need lm_head.weight; tied ones ignore it.
    let (_tmp, dir) = copy_fixture("llama-tiny");
    let mut t = tensors(&dir);
    t.remove("lm_head.weight");
    write_tensors(&dir, &t);
    assert!(
        Model::load(&dir)
            .unwrap_err()
            .to_string()
            .contains("lm_head.weight")
    );
    edit_config(&dir, |v| v["tie_word_embeddings"] = true.into());
    assert!(Model::load(&dir).is_ok());
}

#[test]
fn wrong_shape() {
    let (_tmp, dir) = copy_fixture("llama-tiny");
    let mut t = tensors(&dir);
    t.insert(
        "model.layers.0.mlp.up_proj.weight".into(),
        Tensor::zeros((47, 32), DType::F32, &Device::Cpu).unwrap(),
    );
    write_tensors(&dir, &t);
    let e = Model::load(&dir).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(e, ModelError::ShapeMismatch { ref name, ref expected, ref found, .. }
            if name == "model.layers.0.mlp.up_proj.weight" && expected == &[48, 32] && found == &[47, 32]),
        "{msg}"
    );

    // A config that disagrees with the weights is caught the same way.
    let (_tmp, dir) = copy_fixture("llama-tiny");
    edit_config(&dir, |v| v["num_key_value_heads"] = 4.into());
    let msg = Model::load(&dir).unwrap_err().to_string();
    assert!(
        msg.contains("k_proj.weight") && msg.contains("[32, 32]"),
        "{msg}"
    );
}

#[test]
fn absurd_config_against_a_small_file_fails_fast() {
    let (_tmp, dir) = copy_fixture("llama-tiny");
    edit_config(&dir, |v| v["num_hidden_layers"] = 1_000_000_000u64.into());
    let t = std::time::Instant::now();
    let e = Model::load(&dir).unwrap_err();
    assert!(
        matches!(e, ModelError::MissingTensor { ref name, .. } if name.starts_with("model.layers.2.")),
        "{e}"
    );
    assert!(t.elapsed().as_secs() < 5);
}

#[test]
fn unsupported_dtype() {
    let (_tmp, dir) = copy_fixture("llama-tiny");
    let mut t = tensors(&dir);
    t.insert(
        "model.norm.weight".into(),
        Tensor::zeros(32, DType::I64, &Device::Cpu).unwrap(),
    );
    write_tensors(&dir, &t);
    let e = Model::load(&dir).unwrap_err();
    assert!(
        matches!(e, ModelError::UnsupportedDtype { ref name, .. } if name == "model.norm.weight"),
        "{e}"
    );

    // Half-precision storage is converted.
    let (_tmp, dir) = copy_fixture("llama-tiny");
    let t: HashMap<String, Tensor> = tensors(&dir)
        .into_iter()
        .map(|(n, t)| (n, t.to_dtype(DType::BF16).unwrap()))
        .collect();
    write_tensors(&dir, &t);
    assert_eq!(Model::load(&dir).unwrap().dtype(), DType::F32);
}

#[test]
fn unknown_model_type_and_bad_config() {
    let (_tmp, dir) = copy_fixture("llama-tiny");
    edit_config(&dir, |v| v["model_type"] = "gpt2".into());
    let e = Model::load(&dir).unwrap_err();
    assert!(
        matches!(e, ModelError::UnsupportedArchitecture { ref model_type, .. } if model_type == "gpt2"),
        "{e}"
    );
    assert!(e.to_string().contains("config.json"));

    edit_config(&dir, |v| {
        v["model_type"] = "llama".into();
        v["rope_parameters"] =
            serde_json::json!({"rope_type": "yarn", "rope_theta": 10000.0, "factor": 4.0});
    });
    let e = Model::load(&dir).unwrap_err();
    assert!(
        matches!(e, ModelError::UnsupportedRope { ref rope_type, .. } if rope_type == "yarn"),
        "{e}"
    );

    edit_config(&dir, |v| {
        v["rope_parameters"] = serde_json::json!({"rope_type": "default", "rope_theta": 10000.0});
        v["hidden_size"] = serde_json::json!(-3);
    });
    let e = Model::load(&dir).unwrap_err();
    assert!(
        matches!(e, ModelError::Json { ref field, .. } if field == "hidden_size"),
        "{e}"
    );

    let p = dir.join("config.json");
    let text = std::fs::read_to_string(fixture("llama-tiny").join("config.json")).unwrap();
    for cut in [0, 1, text.len() / 2, text.len() - 2] {
        std::fs::write(&p, &text[..cut]).unwrap();
        let e = Model::load(&dir).unwrap_err();
        assert!(matches!(e, ModelError::Json { .. }), "cut {cut}: {e}");
        assert!(e.to_string().contains("config.json"));
    }
    std::fs::write(&p, "[1, 2]").unwrap();
    assert!(matches!(
        Model::load(&dir).unwrap_err(),
        ModelError::Json { .. }
    ));
    std::fs::remove_file(&p).unwrap();
    let e = Model::load(&dir).unwrap_err();
    assert!(
        matches!(e, ModelError::Io { .. }) && e.to_string().contains("config.json"),
        "{e}"
    );
    assert!(logits_json(&dir, &[1]).is_err());
    assert!(Model::load("/nonexistent/model").is_err());
}

#[test]
fn garbage_safetensors_never_panic() {
    let (_tmp, dir) = copy_fixture("qwen2-tiny");
    let p = dir.join("model.safetensors");
    let good = std::fs::read(&p).unwrap();
    let header = 8 + u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let check = |bytes: &[u8], what: &str| {
        std::fs::write(&p, bytes).unwrap();
        match std::panic::catch_unwind(|| Model::load(&dir)) {
            Ok(Ok(_)) => panic!("{what}: garbage accepted"),
            Ok(Err(e)) => {
                assert!(e.to_string().contains("model.safetensors"), "{what}: {e}");
            }
            Err(_) => panic!("{what}: panicked"),
        }
    };
    // Truncations: inside the length prefix, the header, and the data.
    let mut cuts: Vec<usize> = (0..header.min(64)).collect();
    cuts.extend(
        (0..40)
            .map(|i| header - 1 - i * (header / 40).max(1))
            .filter(|&c| c > 64),
    );
    cuts.extend((1..60).map(|i| header + i * (good.len() - header) / 60));
    cuts.push(good.len() - 1);
    for c in cuts {
        check(&good[..c], &format!("truncated to {c}"));
    }
    // Pure garbage, and a huge declared header.
    check(b"definitely not safetensors", "text");
    check(&[0xff; 64], "0xff");
    let mut huge = good.clone();
    huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    check(&huge, "huge header length");
    // Byte flips in the header (seeded); a flip may leave a valid file (e.g. in a digit of
    // an unused field), so only "no panic" is required of each.
    let mut s = 0x2545_f491_4f6c_dd1du64;
    for _ in 0..300 {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let mut b = good.clone();
        let at = 8 + (s as usize) % (header - 8);
        b[at] = (s >> 32) as u8;
        std::fs::write(&p, &b).unwrap();
        let r = std::panic::catch_unwind(|| Model::load(&dir));
        assert!(r.is_ok(), "flip at {at} panicked");
    }
    // Data offsets pointing past the end.
    let text = String::from_utf8_lossy(&good[8..header]).to_string();
    let bad = text.replacen("\"data_offsets\":[0,", "\"data_offsets\":[999999999,", 1);
    assert_ne!(bad, text);
    let mut b = Vec::new();
    b.extend_from_slice(&(bad.len() as u64).to_le_bytes());
    b.extend_from_slice(bad.as_bytes());
    b.extend_from_slice(&good[header..]);
    check(&b, "offsets past the end");
    std::fs::remove_file(&p).unwrap();
    let e = Model::load(&dir).unwrap_err();
    assert!(
        matches!(e, ModelError::Io { .. }) && e.to_string().contains("model.safetensors"),
        "{e}"
    );
}

#[test]
fn sharded_checkpoints_load_and_bad_indexes_fail_cleanly() {
    let (_tmp, dir) = copy_fixture("llama-tiny");
    let all = tensors(&dir);
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    let (a, b): (HashMap<_, _>, HashMap<_, _>) = all
        .clone()
        .into_iter()
        .partition(|(n, _)| n.contains("layers.0"));
    laco_model::candle_core::safetensors::save(&a, dir.join("model-00001-of-00002.safetensors"))
        .unwrap();
    laco_model::candle_core::safetensors::save(&b, dir.join("model-00002-of-00002.safetensors"))
        .unwrap();
    let mut map = serde_json::Map::new();
    for n in a.keys() {
        map.insert(n.clone(), "model-00001-of-00002.safetensors".into());
    }
    for n in b.keys() {
        map.insert(n.clone(), "model-00002-of-00002.safetensors".into());
    }
    let index = dir.join("model.safetensors.index.json");
    std::fs::write(
        &index,
        serde_json::json!({"metadata": {}, "weight_map": map}).to_string(),
    )
    .unwrap();
    let sharded = Model::load(&dir).unwrap();
    let single = Model::load(fixture("llama-tiny")).unwrap();
    let run = |m: &Model| {
        let mut c = m.new_cache();
        m.forward_tokens(&[1, 2, 3], &mut c, &ForwardOptions::default())
            .unwrap()
            .hidden
    };
    assert!(common::bit_identical(&run(&sharded), &run(&single)));

    map.remove("model.norm.weight");
    std::fs::write(&index, serde_json::json!({"weight_map": map}).to_string()).unwrap();
    let e = Model::load(&dir).unwrap_err();
    assert!(
        matches!(e, ModelError::MissingTensor { ref name, .. } if name == "model.norm.weight"),
        "{e}"
    );
    map.insert(
        "model.norm.weight".into(),
        "../elsewhere.safetensors".into(),
    );
    std::fs::write(&index, serde_json::json!({"weight_map": map}).to_string()).unwrap();
    assert!(
        Model::load(&dir)
            .unwrap_err()
            .to_string()
            .contains("weight_map")
    );
    std::fs::write(&index, "{").unwrap();
    assert!(matches!(
        Model::load(&dir).unwrap_err(),
        ModelError::Json { .. }
    ));
}

#[test]
fn bad_inputs() {
    let model = Model::load(fixture("llama-tiny")).unwrap();
    let mut cache = model.new_cache();
    let o = ForwardOptions::default();
    assert!(matches!(
        model.forward_tokens(&[64], &mut cache, &o),
        Err(ModelError::Input(_))
    ));
    assert!(model.forward_tokens(&[], &mut cache, &o).is_err());
    let wrong = Tensor::zeros((3, 31), DType::F32, &Device::Cpu).unwrap();
    assert!(model.forward_embeds(&wrong, &mut cache, &o).is_err());
    let empty = Tensor::zeros((0, 32), DType::F32, &Device::Cpu).unwrap();
    assert!(model.forward_embeds(&empty, &mut cache, &o).is_err());
    let rank3 = Tensor::zeros((1, 2, 32), DType::F32, &Device::Cpu).unwrap();
    assert!(model.forward_embeds(&rank3, &mut cache, &o).is_err());
    assert!(cache.is_empty());
    cache.set_next_position(u32::MAX);
    assert!(
        model.forward_tokens(&[1, 2], &mut cache, &o).is_err(),
        "position overflow"
    );
    // A cache of another model.
    let other = Model::load(fixture("qwen2-tiny")).unwrap();
    let mut qc = other.new_cache();
    other.forward_tokens(&[1, 2], &mut qc, &o).unwrap();
    assert!(matches!(
        model.forward_tokens(&[1], &mut qc, &o),
        Err(ModelError::Cache(_))
    ));
}
