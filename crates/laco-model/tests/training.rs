//! Training through the model: every parameter gets a gradient, a few optimiser steps
//! lower the loss, and a trained model saves and reloads exactly.

mod common;

use common::{bit_identical, fixture, max_abs_diff};
use laco_model::candle_core::{DType, Device, Tensor};
use laco_model::candle_nn::{self, Optimizer, VarBuilder, VarMap};
use laco_model::{Exec, ForwardOptions, Model, ModelConfig, RopeScaling};

const SEQ: [u32; 10] = [3, 17, 4, 9, 30, 2, 11, 25, 8, 1];

fn lm_loss(model: &Model, seq: &[u32]) -> Tensor {
    let mut cache = model.new_cache();
    let out = model
        .forward_tokens(
            &seq[..seq.len() - 1],
            &mut cache,
            &ForwardOptions::default(),
        )
        .unwrap();
    let logits = model.logits(&out.hidden).unwrap();
    let target = Tensor::from_vec(seq[1..].to_vec(), seq.len() - 1, &Device::Cpu).unwrap();
    candle_nn::loss::cross_entropy(&logits, &target).unwrap()
}

fn configs() -> Vec<ModelConfig> {
    let mut llama = ModelConfig::llama(32, 16, 24, 3, 4, 2);
    llama.qkv_bias = true;
    llama.o_bias = true;
    llama.mlp_bias = true;
    llama.rope_scaling = RopeScaling::Linear { factor: 2.0 };
    let qwen = ModelConfig::qwen2(32, 16, 24, 3, 4, 1);
    vec![llama, qwen]
}

fn assert_all_grads_nonzero(varmap: &VarMap, loss: &Tensor, what: &str) {
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    assert!(!vars.is_empty());
    for (name, var) in vars.iter() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{what}: no gradient for {name}"));
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            norm > 0.0 && norm.is_finite(),
            "{what}: gradient of {name} is {norm}"
        );
    }
}

#[test]
fn every_parameter_gets_a_gradient() {
    for cfg in configs() {
        let (model, varmap) = Model::new_trainable(cfg.clone(), 5).unwrap();
        let n_params = model.named_parameters().len();
        assert_eq!(varmap.all_vars().len(), n_params);
        let loss = lm_loss(&model, &SEQ);
        assert_all_grads_nonzero(&varmap, &loss, &format!("{:?}", cfg.architecture));
    }
}

#[test]
fn gradients_flow_through_the_cache_and_latent_steps() {
    // ILD-style: prefill, then latent steps fed back through a trainable projection W_a;
    // a loss on the last latent step only still reaches every parameter and W_a.
    for cfg in configs() {
        let (model, varmap) = Model::new_trainable(cfg.clone(), 6).unwrap();
        let d = cfg.hidden_size;
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let w_a = vb
            .get_with_hints(
                (d, d),
                "w_a",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.3,
                },
            )
            .unwrap();
        let mut cache = model.new_cache();
        let opts = ForwardOptions::default();
        let mut h = model
            .forward_tokens(&SEQ[..6], &mut cache, &opts)
            .unwrap()
            .hidden;
        for _ in 0..2 {
            let last = h.narrow(0, h.dims()[0] - 1, 1).unwrap();
            h = model
                .forward_embeds(&last.matmul(&w_a).unwrap(), &mut cache, &opts)
                .unwrap()
                .hidden;
        }
        let logits = model.logits(&h).unwrap();
        let target = Tensor::from_vec(vec![7u32], 1, &Device::Cpu).unwrap();
        let loss = candle_nn::loss::cross_entropy(&logits, &target).unwrap();
        assert_all_grads_nonzero(&varmap, &loss, "latent steps");
    }
}

#[test]
fn fused_path_is_inference_only() {
    // Documented limitation of candle's fused kernels: gradients do not get through.
    let (model, varmap) = Model::new_trainable(configs().remove(1), 5).unwrap();
    let mut cache = model.new_cache();
    let opts = ForwardOptions {
        exec: Exec::Fused,
        ..Default::default()
    };
    let out = model.forward_tokens(&SEQ, &mut cache, &opts).unwrap();
    let loss = model
        .logits(&out.hidden)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    let embed = &vars["model.embed_tokens.weight"];
    let reached = grads.get(embed.as_tensor()).map(|g| {
        g.abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    });
    // The tied head still receives a gradient directly; the input side does not.
    let q = &vars["model.layers.0.self_attn.q_proj.weight"];
    assert!(grads.get(q.as_tensor()).is_none());
    assert!(reached.is_some());
}

#[test]
fn training_lowers_the_loss_and_saves_exactly() {
    let cfg = configs().remove(0);
    let (model, varmap) = Model::new_trainable(cfg, 9).unwrap();
    let mut opt = candle_nn::AdamW::new_lr(varmap.all_vars(), 1e-2).unwrap();
    let first = lm_loss(&model, &SEQ).to_scalar::<f32>().unwrap();
    for _ in 0..30 {
        let loss = lm_loss(&model, &SEQ);
        opt.backward_step(&loss).unwrap();
    }
    let last = lm_loss(&model, &SEQ).to_scalar::<f32>().unwrap();
    assert!(last < 0.5 * first, "loss {first} -> {last}");

    // The model saw the optimiser's updates (its tensors are the variables), and a
    // save/load round trip reproduces it bit for bit.
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let loaded = Model::load(dir.path()).unwrap();
    assert_eq!(loaded.config(), model.config());
    let run = |m: &Model| {
        let mut c = m.new_cache();
        m.forward_tokens(&SEQ, &mut c, &ForwardOptions::default())
            .unwrap()
            .hidden
    };
    assert!(bit_identical(&run(&model), &run(&loaded)));
    let (retrain, vm) = Model::load_trainable(dir.path()).unwrap();
    assert_eq!(vm.all_vars().len(), model.named_parameters().len());
    assert!(bit_identical(&run(&model), &run(&retrain)));
}

#[test]
fn save_round_trips_the_reference_checkpoints() {
    for name in ["llama-tiny", "qwen2-tiny", "llama3-rope-tiny"] {
        let model = Model::load(fixture(name)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        model.save(dir.path()).unwrap();
        let loaded = Model::load(dir.path()).unwrap();
        assert_eq!(loaded.config(), model.config(), "{name}");
        let names: Vec<_> = laco_model::candle_core::safetensors::load(
            dir.path().join("model.safetensors"),
            &Device::Cpu,
        )
        .unwrap()
        .into_keys()
        .collect();
        assert_eq!(
            names.contains(&"lm_head.weight".to_string()),
            !model.config().tie_word_embeddings
        );
        let mut c1 = model.new_cache();
        let mut c2 = loaded.new_cache();
        let a = model
            .forward_tokens(&[1, 2, 3], &mut c1, &ForwardOptions::default())
            .unwrap();
        let b = loaded
            .forward_tokens(&[1, 2, 3], &mut c2, &ForwardOptions::default())
            .unwrap();
        assert!(bit_identical(&a.hidden, &b.hidden), "{name}");
        assert_eq!(max_abs_diff(&a.hidden, &b.hidden), 0.0);
    }
}

#[test]
fn from_var_builder_accepts_any_backend() {
    let cfg = configs().remove(1);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = Model::from_var_builder(cfg.clone(), vb).unwrap();
    assert_eq!(varmap.all_vars().len(), model.named_parameters().len());
    // Rebuild from the same tensors through a plain tensor-backed builder.
    let tensors: std::collections::HashMap<String, Tensor> = model
        .named_parameters()
        .iter()
        .map(|(n, t)| (n.clone(), t.detach()))
        .collect();
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    let again = Model::from_var_builder(cfg, vb).unwrap();
    let run = |m: &Model| {
        let mut c = m.new_cache();
        m.forward_tokens(&SEQ, &mut c, &ForwardOptions::default())
            .unwrap()
            .hidden
    };
    assert!(bit_identical(&run(&model), &run(&again)));
}

#[test]
fn a_batch_equals_its_sequences_run_alone() {
    // Two sequences of different length, the shorter right-padded with garbage.
    for cfg in configs() {
        let (model, varmap) = Model::new_trainable(cfg.clone(), 9).unwrap();
        let d = cfg.hidden_size;
        let a = model.embed_tokens(&SEQ).unwrap();
        let b_short = model.embed_tokens(&SEQ[2..8]).unwrap();
        let pad = Tensor::full(3.0f32, (4, d), &Device::Cpu).unwrap();
        let b = Tensor::cat(&[&b_short, &pad], 0).unwrap();
        let batch = Tensor::stack(&[&a, &b], 0).unwrap();
        for exec in [Exec::Differentiable, Exec::Fused] {
            let out = model.forward_batch(&batch, exec).unwrap();
            assert_eq!(out.dims(), &[2, SEQ.len(), d]);
            let opts = ForwardOptions { exec, ..Default::default() };
            let alone_a = model.forward_embeds(&a, &mut model.new_cache(), &opts).unwrap().hidden;
            let alone_b = model.forward_embeds(&b_short, &mut model.new_cache(), &opts).unwrap().hidden;
            let got_a = out.get(0).unwrap();
            let got_b = out.get(1).unwrap().narrow(0, 0, 6).unwrap();
            assert!(max_abs_diff(&got_a, &alone_a) < 1e-5, "{:?} {exec:?}", cfg.architecture);
            assert!(max_abs_diff(&got_b, &alone_b) < 1e-5, "{:?} {exec:?}", cfg.architecture);
        }
        // And it trains: every parameter gets a gradient through the batched path.
        let out = model.forward_batch(&batch, Exec::Differentiable).unwrap();
        let logits = model.logits(&out.reshape((2 * SEQ.len(), d)).unwrap()).unwrap();
        let target: Vec<u32> = SEQ.iter().chain(SEQ.iter()).map(|&t| (t + 1) % 32).collect();
        let target = Tensor::from_vec(target, 2 * SEQ.len(), &Device::Cpu).unwrap();
        let loss = candle_nn::loss::cross_entropy(&logits, &target).unwrap();
        assert_all_grads_nonzero(&varmap, &loss, "batched");
    }
}
