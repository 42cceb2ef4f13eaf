//! CHSA, Cross-Head Saliency Aggregation (paper Sec. 4.3): which prefill tokens the latent
//! trace relied on. For prefill token j,
//!
//! `S_j = mean over latent steps t of ( max over layers l and heads h of A_t^{l,h}[j] )`,
//!
//! where `A_t^{l,h}` is the attention of latent step t's query in layer l, head h. The top
//! ⌈ρ·T⌉ prefill tokens are kept in their original order, and the payload cache is
//! `[KV_salient ‖ KV_latent]`.

use laco_model::candle_core::{DType, Tensor};
use laco_model::{KvCache, ModelError};

type Result<T> = std::result::Result<T, ModelError>;

/// Saliency of each of the first `prefill` cache entries, from the attention of the latent
/// steps (per step, per layer `[heads, 1, keys]`, keys ≥ `prefill`, as
/// [`super::ild::LatentTrace::attention`] holds it).
pub fn saliency(attention: &[Vec<Tensor>], prefill: usize) -> Result<Vec<f32>> {
    if attention.is_empty() {
        return Err(ModelError::Input("CHSA needs at least one latent step's attention".into()));
    }
    // Per step: the maps of every layer stacked along the head axis, then the max over
    // layers and heads at once; then the mean over steps (few tensor ops per step: this
    // runs inside the payload's generation time).
    let mut per_step = Vec::with_capacity(attention.len());
    for (t, layers) in attention.iter().enumerate() {
        if layers.is_empty() {
            return Err(ModelError::Input(format!("latent step {t} has no layers")));
        }
        let mut parts = Vec::with_capacity(layers.len());
        for (l, a) in layers.iter().enumerate() {
            let dims = a.dims();
            if dims.len() != 3 || dims[1] != 1 || dims[2] < prefill {
                return Err(ModelError::Input(format!("latent step {t}, layer {l}: attention of shape {dims:?} does not cover {prefill} prefill keys with one query")));
            }
            parts.push(a.narrow(2, 0, prefill)?.squeeze(1)?.to_dtype(DType::F32)?);
        }
        per_step.push(Tensor::cat(&parts, 0)?.max(0)?);
    }
    let s = Tensor::stack(&per_step, 0)?.mean(0)?;
    Ok(s.to_vec1()?)
}

/// The indices of the ⌈ratio·T⌉ most salient tokens (at least one when T > 0), ascending
/// (the original order). Ties go to the earlier token. `ratio` in (0, 1].
pub fn select(saliency: &[f32], ratio: f64) -> Result<Vec<usize>> {
    if !(ratio > 0.0 && ratio <= 1.0) {
        return Err(ModelError::Input(format!("CHSA ratio must be in (0, 1], got {ratio}")));
    }
    if let Some(j) = saliency.iter().position(|s| !s.is_finite()) {
        return Err(ModelError::Input(format!("saliency of token {j} is not finite")));
    }
    let t = saliency.len();
    let keep = ((ratio * t as f64).ceil() as usize).clamp(usize::from(t > 0), t);
    let mut order: Vec<usize> = (0..t).collect();
    order.sort_by(|&a, &b| saliency[b].total_cmp(&saliency[a]).then(a.cmp(&b)));
    let mut kept = order[..keep].to_vec();
    kept.sort_unstable();
    Ok(kept)
}

/// [`select`] restricted to the candidates `among` (e.g. the prefix's observation tokens):
/// the ⌈ratio·|among|⌉ most salient of them, as indices into `saliency`, ascending.
pub fn select_among(saliency: &[f32], among: std::ops::Range<usize>, ratio: f64) -> Result<Vec<usize>> {
    if among.end > saliency.len() {
        return Err(ModelError::Input(format!("candidates {among:?} outside the {} scored tokens", saliency.len())));
    }
    Ok(select(&saliency[among.clone()], ratio)?.into_iter().map(|j| j + among.start).collect())
}

/// `[KV_salient ‖ KV_latent]`: the kept prefill entries of `cache` (its first `prefill`
/// entries are the prefill) followed by every entry after the prefill (the latent trace),
/// with their original positions.
pub fn compress(cache: &KvCache, prefill: usize, kept: &[usize]) -> Result<KvCache> {
    if prefill > cache.len() {
        return Err(ModelError::Input(format!("prefill of {prefill} entries, but the cache holds {}", cache.len())));
    }
    if let Some(&bad) = kept.iter().find(|&&j| j >= prefill) {
        return Err(ModelError::Input(format!("kept token {bad} is not in the prefill of {prefill}")));
    }
    let indices: Vec<usize> = kept.iter().copied().chain(prefill..cache.len()).collect();
    cache.select_tokens(&indices)
}
