//! Rotary position embeddings (RoPE), in the non-interleaved "rotate half" layout of
//! Hugging Face Llama/Qwen2: dimension `i` of the first half pairs with `i + head_dim/2`.
//!
//! Angles are computed on demand for any positions (no table, no length limit), as
//! `position (f32) * inv_freq (f32)` like the reference implementation, so positions
//! may be arbitrary, non-contiguous or shifted (see [`crate::Model::reposition`]).

use candle_core::{DType, Device, Tensor};

use crate::config::{ModelConfig, RopeScaling};
use crate::error::Result;

/// The inverse frequencies of one head (`head_dim / 2` values), with scaling applied.
#[derive(Clone, Debug)]
pub(crate) struct Rope {
    inv_freq: Vec<f32>,
}

/// cos/sin for a set of positions, in the model dtype: `[T, head_dim / 2]` for the fused
/// kernel and duplicated to `[1, T, head_dim]` for the written-out rotation.
pub(crate) struct RopeTables {
    cos: Tensor,
    sin: Tensor,
    cos_full: Tensor,
    sin_full: Tensor,
}

impl Rope {
    pub fn new(cfg: &ModelConfig) -> Self {
        let dim = cfg.head_dim;
        let base = cfg.rope_theta;
        let mut inv_freq: Vec<f64> = (0..dim / 2)
            .map(|i| 1.0 / base.powf((2 * i) as f64 / dim as f64))
            .collect();
        match &cfg.rope_scaling {
            RopeScaling::Default => {}
            RopeScaling::Linear { factor } => inv_freq.iter_mut().for_each(|f| *f /= factor),
            RopeScaling::Llama3 {
                factor,
                low_freq_factor,
                high_freq_factor,
                original_max_position_embeddings,
            } => {
                let old_ctx = *original_max_position_embeddings as f64;
                let low_freq_wavelen = old_ctx / low_freq_factor;
                let high_freq_wavelen = old_ctx / high_freq_factor;
                for f in inv_freq.iter_mut() {
                    let wavelen = 2.0 * std::f64::consts::PI / *f;
                    if wavelen < high_freq_wavelen {
                        // high frequencies: unchanged
                    } else if wavelen > low_freq_wavelen {
                        *f /= factor;
                    } else {
                        let smooth = (old_ctx / wavelen - low_freq_factor)
                            / (high_freq_factor - low_freq_factor);
                        *f = (1.0 - smooth) * *f / factor + smooth * *f;
                    }
                }
            }
        }
        Rope {
            inv_freq: inv_freq.into_iter().map(|f| f as f32).collect(),
        }
    }

    /// cos/sin of `offsets[t] * inv_freq` for signed offsets (absolute positions, or the
    /// shift applied by a re-rotation).
    pub fn tables(&self, offsets: &[i64], dtype: DType, device: &Device) -> Result<RopeTables> {
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(offsets.len() * half);
        let mut sin = Vec::with_capacity(offsets.len() * half);
        for &p in offsets {
            let p = p as f32;
            for &f in &self.inv_freq {
                let angle = (p * f) as f64;
                cos.push(angle.cos() as f32);
                sin.push(angle.sin() as f32);
            }
        }
        let shape = (offsets.len(), half);
        let cos = Tensor::from_vec(cos, shape, device)?.to_dtype(dtype)?;
        let sin = Tensor::from_vec(sin, shape, device)?.to_dtype(dtype)?;
        Ok(RopeTables {
            cos_full: Tensor::cat(&[&cos, &cos], 1)?.unsqueeze(0)?,
            sin_full: Tensor::cat(&[&sin, &sin], 1)?.unsqueeze(0)?,
            cos,
            sin,
        })
    }
}

impl RopeTables {
    /// Rotates `x` (`[heads, T, head_dim]`) with a backward pass:
    /// `x * cos + rotate_half(x) * sin`, `rotate_half([a, b]) = [-b, a]` (one kernel for
    /// f32, written-out ops otherwise).
    pub fn apply_slow(&self, x: &Tensor) -> Result<Tensor> {
        if x.dtype() == DType::F32 && x.rank() == 3 {
            return Ok(crate::grad_ops::rope(x, &self.cos, &self.sin)?);
        }
        let half = self.cos.dim(1)?;
        let x1 = x.narrow(2, 0, half)?;
        let x2 = x.narrow(2, half, half)?;
        let rotated = Tensor::cat(&[&x2.neg()?, &x1], 2)?;
        Ok((x.broadcast_mul(&self.cos_full)? + rotated.broadcast_mul(&self.sin_full)?)?)
    }

    /// The same rotation through candle's fused kernel (no backward pass; inference only).
    pub fn apply_fused(&self, x: &Tensor) -> Result<Tensor> {
        let x4 = x.contiguous()?.unsqueeze(0)?;
        Ok(candle_nn::rotary_emb::rope(&x4, &self.cos, &self.sin)?.squeeze(0)?)
    }
}
