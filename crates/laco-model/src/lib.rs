//! The LACO runtime's language-model backbone: a decoder-only Llama-family transformer
//! (Llama, Qwen2) on candle, CPU, f32 (f16 optional).
//!
//! What LACO (paper Sec. 4) needs from it, and where it is:
//! * **ILD** (latent reasoning): [`Model::forward_embeds`] runs any input embeddings
//!   (observation tokens, `ê = h W_a` latent steps) continuing a [`KvCache`];
//!   [`ForwardOutput::hidden`] is the final-norm hidden state `h`;
//!   [`Model::input_embeddings`] and [`Model::lm_head`] give `W_in` and `W_out`.
//! * **CHSA** (saliency): [`ForwardOptions::capture_attention`] returns the written-out
//!   attention weights per layer and head ([`AttentionMaps`]); [`KvCache::select_tokens`]
//!   keeps the Top-K tokens, [`KvCache::concat`] forms `[KV_salient ‖ KV_latent]`.
//! * **SSKD** (shallow layers only): [`KvCache::layer_range`].
//! * **Asymmetric fusion**: [`ForeignKv`] injects received K/V at chosen layers only, fully
//!   visible to ego queries, keys keeping the rotary phase they were computed with (see
//!   [`ForeignKv`] for the position decision and [`Model::reposition`] to change it).
//! * Decoding: [`Model::generate_greedy`].
//!
//! Checkpoints are Hugging Face folders (`config.json` + `model.safetensors`, standard
//! tensor names) read by [`Model::load`] and written by [`Model::save`]; a model can also
//! be built on a candle `VarMap` for training ([`Model::new_trainable`],
//! [`Model::from_var_builder`]). The default forward path is differentiable end to end.

mod cache;
mod config;
mod error;
mod grad_ops;
mod io;
mod model;
mod rope;
pub mod vla;

use std::path::Path;

pub use cache::{ForeignKv, KvCache, LayerKv};
pub use config::{Architecture, ModelConfig, RopeScaling};
pub use error::{ModelError, Result};
pub use io::LoadOptions;
pub use model::{AttentionMaps, BatchForeign, Exec, ForwardOptions, ForwardOutput, Input, Model};

/// Re-exported so that callers use the same candle version as this crate.
pub use candle_core;
pub use candle_nn;

/// Loads the model in `model_dir`, runs `tokens` from an empty cache, and returns
/// `{"logits": [[f32; vocab]; tokens.len()]}`: the logits at every position (what
/// `laco model logits --json` prints). Non-finite values become `null`.
pub fn logits_json(model_dir: &Path, tokens: &[u32]) -> Result<serde_json::Value> {
    let model = Model::load(model_dir)?;
    let mut cache = model.new_cache();
    let opts = ForwardOptions {
        exec: Exec::Fused,
        ..Default::default()
    };
    let out = model.forward_tokens(tokens, &mut cache, &opts)?;
    let logits = model
        .logits(&out.hidden)?
        .to_dtype(candle_core::DType::F32)?
        .to_vec2::<f32>()?;
    let rows: Vec<serde_json::Value> = logits
        .into_iter()
        .map(|row| row.into_iter().map(json_f32).collect())
        .collect();
    Ok(serde_json::json!({ "logits": rows }))
}

/// An f32 as the shortest decimal that reads back to it (`0.1`, not `0.10000000149011612`).
fn json_f32(x: f32) -> serde_json::Value {
    if !x.is_finite() {
        return serde_json::Value::Null;
    }
    format!("{x}")
        .parse::<f64>()
        .ok()
        .and_then(serde_json::Number::from_f64)
        .map_or(serde_json::Value::Null, serde_json::Value::Number)
}
