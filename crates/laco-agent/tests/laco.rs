//! LACO in the agent: ILD (realignment W_a, latent steps) and CHSA, on the shipped model (untied
//! embeddings) and on the tied tiny Llama fixture of laco-model.

use laco_agent::laco::ild::{DEFAULT_RIDGE, Realignment, latent_steps};
use laco_model::candle_core::{DType, Tensor};
use laco_model::{ForwardOptions, Model};

fn shipped() -> Model {
    laco_model::vla::builtin().expect("the shipped model is compiled in").lm
}

fn tied_fixture() -> Model {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../laco-model/tests/fixtures");
    for name in ["llama-tiny", "llama3-rope-tiny", "qwen2-tiny"] {
        let m = Model::load(root.join(name)).expect("fixture loads");
        if m.config().tie_word_embeddings {
            return m;
        }
    }
    panic!("no tied fixture");
}

/// A deterministic pseudo-random `[r, c]` matrix of amplitude `amp`.
fn wiggle(r: usize, c: usize, seed: u64, amp: f32, model: &Model) -> Tensor {
    let v: Vec<f32> = (0..r * c).map(|k| amp * ((k as f32 * 0.7548 + seed as f32 * 1.618).sin() * 43758.547).fract()).collect();
    Tensor::from_vec(v, (r, c), model.device()).unwrap()
}

fn rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_dtype(DType::F32).unwrap().to_vec2().unwrap()
}

/// ‖W_out W − W_in‖² + λ‖W‖², the objective W_a minimises.
fn objective(model: &Model, w: &Tensor, ridge: f64) -> f64 {
    let fit = model.lm_head().matmul(w).unwrap().sub(model.input_embeddings()).unwrap();
    let a = fit.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64;
    let b = w.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64;
    a + ridge * b
}

#[test]
fn tied_embeddings_give_the_identity() {
    let m = tied_fixture();
    let r = Realignment::compute(&m, DEFAULT_RIDGE).unwrap();
    let w = rows(&r.w_a);
    for (i, row) in w.iter().enumerate() {
        for (j, &x) in row.iter().enumerate() {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((x - want).abs() < 1e-3, "W_a[{i}][{j}] = {x}");
        }
    }
}

#[test]
fn w_a_is_the_ridge_least_squares_map_for_untied_embeddings() {
    let m = shipped();
    let r = Realignment::compute(&m, DEFAULT_RIDGE).unwrap();
    let d = m.config().hidden_size;
    assert_eq!(r.w_a.dims(), &[d, d]);
    // Untied: not the identity.
    let eye = Tensor::eye(d, DType::F32, m.device()).unwrap();
    let off = r.w_a.sub(&eye).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(off > 0.05, "W_a is close to the identity ({off})");
    // Optimal: any perturbation makes the objective worse.
    let best = objective(&m, &r.w_a, r.ridge);
    for seed in 0..4u64 {
        let noise = wiggle(d, d, seed, 1e-2, &m);
        let worse = objective(&m, &r.w_a.add(&noise).unwrap(), r.ridge);
        assert!(worse > best, "perturbed {worse} <= optimum {best}");
    }
}

#[test]
fn aligned_vectors_have_the_mean_embedding_norm() {
    let m = shipped();
    let r = Realignment::compute(&m, DEFAULT_RIDGE).unwrap();
    let emb = rows(m.input_embeddings());
    let mean = emb.iter().map(|row| row.iter().map(|x| x * x).sum::<f32>().sqrt()).sum::<f32>() / emb.len() as f32;
    assert!((r.target_norm - mean).abs() < 1e-3 * mean.max(1.0));
    let h = wiggle(3, m.config().hidden_size, 9, 1.0, &m);
    for row in rows(&r.align(&h).unwrap()) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - mean).abs() < 1e-3 * mean, "norm {n}, want {mean}");
    }
    // Bad inputs are errors, not panics.
    assert!(r.align(&Tensor::zeros((1, m.config().hidden_size), DType::F32, m.device()).unwrap()).is_err());
    assert!(r.align(&Tensor::zeros((1, 3), DType::F32, m.device()).unwrap()).is_err());
    assert!(Realignment::compute(&m, 0.0).is_err());
}

#[test]
fn latent_steps_extend_the_cache_without_decoding() {
    let m = shipped();
    let r = Realignment::compute(&m, DEFAULT_RIDGE).unwrap();
    let mut cache = m.new_cache();
    let out = m.forward_tokens(&[1, 5, 9, 14], &mut cache, &ForwardOptions::default()).unwrap();
    let last = out.hidden.narrow(0, 3, 1).unwrap();

    let mut none = cache.clone();
    let t0 = latent_steps(&m, &r, &mut none, &last, 0, false).unwrap();
    assert!(t0.hidden.is_none());
    assert_eq!(none.len(), 4, "m = 0 changes nothing");

    let mut c = cache.clone();
    let t = latent_steps(&m, &r, &mut c, &last, 10, true).unwrap();
    assert_eq!(c.len(), 14);
    assert_eq!(c.positions(), (0..14).collect::<Vec<u32>>().as_slice());
    assert_eq!(t.hidden.as_ref().unwrap().dims(), &[10, m.config().hidden_size]);
    assert_eq!(t.attention.len(), 10);
    assert_eq!(t.attention[9].len(), m.num_layers());
    // Each latent step is one forward from the realigned previous state: redo step 1 by hand.
    let mut by_hand = cache.clone();
    let e = r.align(&last).unwrap();
    let step = m.forward_embeds(&e, &mut by_hand, &ForwardOptions::default()).unwrap();
    let first = t.hidden.unwrap().narrow(0, 0, 1).unwrap();
    let diff = step.hidden.sub(&first).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff < 1e-5, "{diff}");
}

#[test]
fn chsa_keeps_the_most_attended_prefill_tokens_in_order() {
    use laco_agent::laco::chsa::{compress, saliency, select};
    let m = shipped();
    let r = Realignment::compute(&m, DEFAULT_RIDGE).unwrap();
    let mut cache = m.new_cache();
    let prompt: Vec<u32> = (1..=20).collect();
    let out = m.forward_tokens(&prompt, &mut cache, &ForwardOptions::default()).unwrap();
    let last = out.hidden.narrow(0, 19, 1).unwrap();
    let trace = latent_steps(&m, &r, &mut cache, &last, 5, true).unwrap();
    let s = saliency(&trace.attention, 20).unwrap();
    assert_eq!(s.len(), 20);
    // S_j by its definition, from the raw maps: mean over steps of the max over layers and heads.
    let mut want = [0f32; 20];
    for step in &trace.attention {
        for (j, w) in want.iter_mut().enumerate() {
            let best = step.iter().map(|a| rows(&a.squeeze(1).unwrap()).iter().map(|h| h[j]).fold(f32::MIN, f32::max)).fold(f32::MIN, f32::max);
            *w += best / trace.attention.len() as f32;
        }
    }
    for (a, b) in s.iter().zip(want) {
        assert!((a - b).abs() < 1e-6);
    }
    let kept = select(&s, 0.3).unwrap();
    assert_eq!(kept.len(), 6, "⌈0.3 · 20⌉");
    assert!(kept.windows(2).all(|w| w[0] < w[1]), "original order");
    let min_kept = kept.iter().map(|&j| s[j]).fold(f32::MAX, f32::min);
    for j in (0..20).filter(|j| !kept.contains(j)) {
        assert!(s[j] <= min_kept, "token {j} dropped but more salient");
    }
    let c = compress(&cache, 20, &kept).unwrap();
    assert_eq!(c.len(), 6 + 5);
    let mut pos: Vec<u32> = kept.iter().map(|&j| j as u32).collect();
    pos.extend(20..25);
    assert_eq!(c.positions(), pos.as_slice(), "salient prefill then the latent trace, positions kept");
    assert_eq!(select(&s, 1.0).unwrap(), (0..20).collect::<Vec<_>>());
    assert!(select(&s, 0.0).is_err() && select(&[f32::NAN], 0.5).is_err());
    // Among candidates only (the observation tokens of a prefix): ⌈0.3 · 10⌉ of 5..15.
    let among = laco_agent::laco::chsa::select_among(&s, 5..15, 0.3).unwrap();
    assert_eq!(among.len(), 3);
    assert!(among.iter().all(|j| (5..15).contains(j)) && among.windows(2).all(|w| w[0] < w[1]));
    let min_among = among.iter().map(|&j| s[j]).fold(f32::MAX, f32::min);
    assert!((5..15).filter(|j| !among.contains(j)).all(|j| s[j] <= min_among));
    assert!(laco_agent::laco::chsa::select_among(&s, 15..25, 0.3).is_err());
    assert!(compress(&cache, 20, &[21]).is_err() && saliency(&[], 3).is_err());
}
