//! ILD, Implicit Latent Decoding (paper Sec. 4.2): instead of decoding tokens, the last
//! hidden state is fed back as the next input embedding for `m` latent steps, extending
//! the KV cache with a latent trace that collaborators receive.
//!
//! A hidden state lives in the LM head's space, not the input-embedding space, so it is
//! first realigned by `W_a`, the ridge-regularised least-squares map from the one to the
//! other (LatentMAS; ../shared/docs/reference-facts.md):
//!
//! `W_a = argmin_W ‖W_out W − W_in‖² + λ‖W‖² = (W_outᵀ W_out + λ I)⁻¹ W_outᵀ W_in`
//!
//! with `W_out` and `W_in` both `[|V|, d]` (the LM head in Hugging Face layout and the
//! input embedding matrix), so `W_a` is `d × d`. A realigned vector `h W_a` is rescaled to
//! the mean row norm of `W_in`, so latent inputs have the magnitude of real token
//! embeddings. With tied embeddings `W_a` is the identity up to the ridge term; the
//! driving model unties them so the map means something.
//!
//! `W_a` is solved once per model in f64 with nalgebra (Cholesky of the SPD Gram matrix)
//! and kept as an f32 tensor by the caller (one [`Realignment`] per loaded model).

use laco_model::candle_core::{DType, Tensor};
use laco_model::{Exec, ForwardOptions, KvCache, Model, ModelError};
use nalgebra::DMatrix;

/// The ridge term λ of LatentMAS.
pub const DEFAULT_RIDGE: f64 = 1e-5;

type Result<T> = std::result::Result<T, ModelError>;

/// `W_a` and the norm realigned vectors are scaled to.
#[derive(Clone, Debug)]
pub struct Realignment {
    /// `[d, d]`, f32, on the model's device.
    pub w_a: Tensor,
    /// Mean L2 norm of the input embedding rows.
    pub target_norm: f32,
    /// The ridge term it was solved with.
    pub ridge: f64,
}

fn matrix(t: &Tensor, what: &str) -> Result<DMatrix<f64>> {
    let dims = t.dims();
    if dims.len() != 2 {
        return Err(ModelError::Input(format!("{what}: expected a matrix, got shape {dims:?}")));
    }
    let (rows, cols) = (dims[0], dims[1]);
    let v: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(ModelError::Input(format!("{what}: element {i} is not finite")));
    }
    Ok(DMatrix::from_row_iterator(rows, cols, v.into_iter().map(f64::from)))
}

/// `argmin_W ‖W_out W − W_in‖² + λ‖W‖² = (W_outᵀW_out + λI)⁻¹ W_outᵀ W_in` (rows are
/// vocabulary entries), by a Cholesky solve; `None` if the system is not positive definite.
pub fn ridge_map(w_out: &DMatrix<f64>, w_in: &DMatrix<f64>, ridge: f64) -> Option<DMatrix<f64>> {
    let d = w_out.ncols();
    let gram = w_out.transpose() * w_out + DMatrix::<f64>::identity(d, d) * ridge;
    let rhs = w_out.transpose() * w_in;
    Some(gram.cholesky()?.solve(&rhs))
}

impl Realignment {
    /// Solves `W_a` for `model` with ridge term `ridge` (> 0; [`DEFAULT_RIDGE`] as in
    /// LatentMAS).
    pub fn compute(model: &Model, ridge: f64) -> Result<Realignment> {
        if !(ridge > 0.0 && ridge.is_finite()) {
            return Err(ModelError::Input(format!("ridge term must be positive and finite, got {ridge}")));
        }
        let w_out = matrix(model.lm_head(), "LM head")?;
        let w_in = matrix(model.input_embeddings(), "input embeddings")?;
        if w_out.shape() != w_in.shape() {
            return Err(ModelError::Input(format!("LM head {:?} and input embeddings {:?} differ in shape", w_out.shape(), w_in.shape())));
        }
        let d = w_in.ncols();
        let w_a = ridge_map(&w_out, &w_in, ridge).ok_or_else(|| ModelError::Input("W_outᵀ W_out + λI is not positive definite".into()))?;
        let target_norm = (0..w_in.nrows()).map(|r| w_in.row(r).norm()).sum::<f64>() / w_in.nrows().max(1) as f64;
        let data: Vec<f32> = (0..d).flat_map(|r| (0..d).map(move |c| (r, c))).map(|(r, c)| w_a[(r, c)] as f32).collect();
        let w_a = Tensor::from_vec(data, (d, d), model.device())?;
        Ok(Realignment { w_a, target_norm: target_norm as f32, ridge })
    }

    /// This realignment followed by the learnt map `adapter` (`[d, d]`, the model's
    /// [`laco_model::vla::Vla::latent_adapter`]): `W_a A`, so a latent input is
    /// `h W_a A` rescaled. Computed in the graph, so a gradient reaches `A`.
    pub fn adapted(self, adapter: &Tensor) -> Result<Realignment> {
        let d = self.w_a.dims()[0];
        if adapter.dims() != [d, d] {
            return Err(ModelError::Input(format!("latent adapter of shape {:?}, W_a is [{d}, {d}]", adapter.dims())));
        }
        let w_a = self.w_a.matmul(&adapter.to_dtype(DType::F32)?)?;
        Ok(Realignment { w_a, ..self })
    }

    /// Realigns hidden states `[T, d]` (after the final norm) into input embeddings
    /// `[T, d]`: `h W_a`, each row rescaled to [`Realignment::target_norm`].
    pub fn align(&self, hidden: &Tensor) -> Result<Tensor> {
        let d = self.w_a.dims()[0];
        let dims = hidden.dims();
        if dims.len() != 2 || dims[1] != d {
            return Err(ModelError::Input(format!("hidden states must be [T, {d}], got {dims:?}")));
        }
        let e = hidden.to_dtype(DType::F32)?.matmul(&self.w_a)?;
        let norms = e.sqr()?.sum_keepdim(1)?.sqrt()?;
        let n: Vec<f32> = norms.flatten_all()?.to_vec1()?;
        if let Some(i) = n.iter().position(|x| !x.is_finite() || *x <= 0.0) {
            return Err(ModelError::Input(format!("hidden state {i} realigns to a zero or non-finite vector")));
        }
        Ok(e.broadcast_div(&norms)?.affine(f64::from(self.target_norm), 0.0)?)
    }
}

/// What the latent steps produced.
#[derive(Clone, Debug)]
pub struct LatentTrace {
    /// Hidden state after the final norm of every latent step, `[m, d]` (none when m = 0).
    pub hidden: Option<Tensor>,
    /// Attention of every latent step (when asked for): per step, per layer
    /// `[heads, 1, keys]` over the ego cache at that step.
    pub attention: Vec<Vec<Tensor>>,
    /// The hidden state the next step (or the decision) continues from, `[1, d]`.
    pub last: Tensor,
}

/// Runs `m` latent steps after a prefill whose last hidden state is `last` (`[1, d]`):
/// each realigns the current hidden state and feeds it as the next input embedding,
/// appending one position to `cache`. No token is decoded. With `capture_attention` the
/// attention of each step is kept (CHSA scores prefill tokens with it).
pub fn latent_steps(model: &Model, realign: &Realignment, cache: &mut KvCache, last: &Tensor, m: usize, capture_attention: bool) -> Result<LatentTrace> {
    latent_steps_with(model, realign, cache, last, m, capture_attention, Exec::Fused)
}

/// [`latent_steps`] run by `exec`: [`Exec::Differentiable`] keeps the steps in the graph,
/// so the receiver's loss trains what they depend on (training); [`Exec::Fused`] is
/// inference.
pub fn latent_steps_with(model: &Model, realign: &Realignment, cache: &mut KvCache, last: &Tensor, m: usize, capture_attention: bool, exec: Exec) -> Result<LatentTrace> {
    let mut current = last.clone();
    let mut hidden = Vec::with_capacity(m);
    let mut attention = Vec::new();
    let opts = ForwardOptions { capture_attention, exec, ..ForwardOptions::default() };
    for _ in 0..m {
        let e = realign.align(&current)?.to_dtype(model.dtype())?;
        let out = model.forward_embeds(&e, cache, &opts)?;
        if let Some(a) = out.attention {
            attention.push(a.per_layer);
        }
        current = out.hidden.to_dtype(DType::F32)?;
        hidden.push(current.clone());
    }
    let hidden = if hidden.is_empty() { None } else { Some(Tensor::cat(&hidden, 0)?) };
    Ok(LatentTrace { hidden, attention, last: current })
}
