//! Logits and greedy decoding against the Hugging Face transformers reference
//! (fixtures made by scripts/make_model_fixtures.py).

mod common;

use common::{FIXTURES, expected, fixture};
use laco_model::candle_core::{DType, Tensor};
use laco_model::{Exec, ForwardOptions, LoadOptions, Model, logits_json};

fn max_err(got: &[Vec<f32>], want: &[Vec<f32>]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .flat_map(|(g, w)| {
            assert_eq!(g.len(), w.len());
            g.iter().zip(w).map(|(a, b)| (a - b).abs())
        })
        .fold(0.0, f32::max)
}

fn logits(model: &Model, tokens: &[u32], exec: Exec) -> Vec<Vec<f32>> {
    let mut cache = model.new_cache();
    let opts = ForwardOptions {
        exec,
        ..Default::default()
    };
    let out = model.forward_tokens(tokens, &mut cache, &opts).unwrap();
    model
        .logits(&out.hidden)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap()
}

#[test]
fn logits_match_transformers() {
    for name in FIXTURES {
        let model = Model::load(fixture(name)).unwrap();
        let exp = expected(name);
        for exec in [Exec::Differentiable, Exec::Fused] {
            let err = max_err(&logits(&model, &exp.tokens, exec), &exp.logits);
            println!("{name} {exec:?}: max |logit - reference| = {err:.3e}");
            assert!(err < 1e-4, "{name} {exec:?}: max abs error {err}");
        }
    }
}

#[test]
fn greedy_decoding_matches_transformers() {
    for name in FIXTURES {
        let model = Model::load(fixture(name)).unwrap();
        let exp = expected(name);
        let got = model
            .generate_greedy(&exp.greedy_prompt, exp.greedy_max_new, None)
            .unwrap();
        assert_eq!(got, exp.greedy_generated, "{name}");
        // A stop token ends decoding right after it is emitted.
        let stop = exp.greedy_generated[2];
        let first = exp
            .greedy_generated
            .iter()
            .position(|&t| t == stop)
            .unwrap();
        let got = model
            .generate_greedy(&exp.greedy_prompt, exp.greedy_max_new, Some(stop))
            .unwrap();
        assert_eq!(got, exp.greedy_generated[..=first], "{name}");
        assert!(
            model
                .generate_greedy(&exp.greedy_prompt, 0, None)
                .unwrap()
                .is_empty()
        );
    }
}

#[test]
fn logits_json_matches_transformers() {
    let exp = expected("llama-tiny");
    let v = logits_json(&fixture("llama-tiny"), &exp.tokens).unwrap();
    let rows: Vec<Vec<f32>> = v["logits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect()
        })
        .collect();
    assert!(max_err(&rows, &exp.logits) < 1e-4);
    assert!(logits_json(&fixture("llama-tiny"), &[]).is_err());
    assert!(
        logits_json(&fixture("llama-tiny"), &[64])
            .unwrap_err()
            .to_string()
            .contains("64")
    );
}

#[test]
fn f16_compute_stays_close_to_f32() {
    for name in FIXTURES {
        let m16 = Model::load_with(fixture(name), &LoadOptions { dtype: DType::F16 }).unwrap();
        assert_eq!(m16.dtype(), DType::F16);
        let exp = expected(name);
        for exec in [Exec::Differentiable, Exec::Fused] {
            let err = max_err(&logits(&m16, &exp.tokens, exec), &exp.logits);
            println!("{name} f16 {exec:?}: max |logit - reference| = {err:.3e}");
            assert!(err < 0.1, "{name} f16 {exec:?}: {err}");
        }
    }
    assert!(Model::load_with(fixture("llama-tiny"), &LoadOptions { dtype: DType::BF16 }).is_err());
}

#[test]
fn weight_matrices_are_exposed() {
    let llama = Model::load(fixture("llama-tiny")).unwrap();
    assert_eq!(llama.input_embeddings().dims(), &[64, 32]);
    assert_eq!(llama.lm_head().dims(), &[64, 32]);
    assert!(!common::bit_identical(
        llama.input_embeddings(),
        llama.lm_head()
    ));
    let qwen = Model::load(fixture("qwen2-tiny")).unwrap();
    assert!(
        common::bit_identical(qwen.input_embeddings(), qwen.lm_head()),
        "tied head"
    );
    // logits = h · lm_headᵀ
    let h = Tensor::ones((1, 32), DType::F32, llama.device()).unwrap();
    let l = llama.logits(&h).unwrap();
    let manual = llama.lm_head().sum(1).unwrap().unsqueeze(0).unwrap();
    assert!(common::max_abs_diff(&l, &manual) < 1e-5);
}
