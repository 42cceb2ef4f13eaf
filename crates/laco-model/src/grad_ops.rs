//! Fused CPU kernels with a backward pass, for training: softmax over the last axis,
//! RMSNorm and the rotary embedding.
//!
//! candle's own fused kernels (`candle_nn::ops::{softmax_last_dim, rms_norm}`,
//! `candle_nn::rotary_emb::rope`) have no backward pass, and writing them out as tensor
//! ops costs five to seven passes over the tensor forward and more backward, each
//! allocating a result and a zeroed gradient (`laco train`'s description steps spent
//! about 40 % of their time there). Each op here is one pass forward and one pass
//! backward, over contiguous f32 rows split between candle's threads. Rows are
//! independent and each row is summed in a fixed order, so the result does not depend
//! on the thread count (deterministic training stays byte-identical).

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

type CResult<T> = candle_core::Result<T>;

/// `layout`'s contiguous f32 elements of `storage`, or an error naming `op`.
fn rows<'a>(op: &str, storage: &'a CpuStorage, layout: &Layout) -> CResult<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        return Err(candle_core::Error::Msg(format!("{op}: only f32 tensors (got {:?})", storage.dtype())));
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => Err(candle_core::Error::Msg(format!("{op}: the input is not contiguous"))),
    }
}

/// The length of `layout`'s last axis, or an error naming `op`.
fn last_dim(op: &str, layout: &Layout) -> CResult<usize> {
    match layout.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => Err(candle_core::Error::Msg(format!("{op}: needs a non-empty last axis (shape {:?})", layout.dims()))),
    }
}

/// Refuses two inputs of `op` that must have the same number of elements and do not.
fn same_len(op: &str, a: &[f32], la: &Layout, b: &[f32], lb: &Layout) -> CResult<()> {
    if a.len() != b.len() {
        return Err(candle_core::Error::Msg(format!("{op}: shapes {:?} and {:?}", la.dims(), lb.dims())));
    }
    Ok(())
}

/// Rows per parallel task: large enough that a task outweighs its scheduling.
fn chunk_rows(d: usize) -> usize {
    (16_384 / d).max(1)
}

/// Softmax over the last axis of `x` (any rank, f32), with a backward pass.
pub fn softmax_last_dim(x: &Tensor) -> CResult<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = rows(self.name(), s, l)?;
        let d = last_dim(self.name(), l)?;
        let mut y = vec![0f32; x.len()];
        let c = chunk_rows(d) * d;
        y.par_chunks_mut(c).zip(x.par_chunks(c)).for_each(|(y, x)| {
            for (y, x) in y.chunks_mut(d).zip(x.chunks(d)) {
                let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0f32;
                for (y, &x) in y.iter_mut().zip(x) {
                    *y = (x - max).exp();
                    sum += *y;
                }
                let inv = 1.0 / sum;
                y.iter_mut().for_each(|y| *y *= inv);
            }
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> CResult<Option<Tensor>> {
        Ok(Some(y.contiguous()?.apply_op2_no_bwd(&g.contiguous()?, &SoftmaxGrad)?))
    }
}

/// `dx = y ⊙ (g − Σ g ⊙ y)` per row.
struct SoftmaxGrad;

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "softmax-last-dim-grad"
    }

    fn cpu_fwd(&self, sy: &CpuStorage, ly: &Layout, sg: &CpuStorage, lg: &Layout) -> CResult<(CpuStorage, Shape)> {
        let (y, g) = (rows(self.name(), sy, ly)?, rows(self.name(), sg, lg)?);
        let d = last_dim(self.name(), ly)?;
        same_len(self.name(), y, ly, g, lg)?;
        let mut dx = vec![0f32; y.len()];
        let c = chunk_rows(d) * d;
        dx.par_chunks_mut(c).zip(y.par_chunks(c).zip(g.par_chunks(c))).for_each(|(dx, (y, g))| {
            for ((dx, y), g) in dx.chunks_mut(d).zip(y.chunks(d)).zip(g.chunks(d)) {
                let dot: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
                for ((dx, &y), &g) in dx.iter_mut().zip(y).zip(g) {
                    *dx = y * (g - dot);
                }
            }
        });
        Ok((CpuStorage::F32(dx), ly.shape().clone()))
    }
}

/// RMSNorm of `x`'s last axis (f32), scaled by `w` (`[d]`): `x / √(mean(x²) + eps) ⊙ w`,
/// with a backward pass for both.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> CResult<Tensor> {
    x.contiguous()?.apply_op2(&w.contiguous()?, RmsNorm { eps })
}

/// `1 / √(mean(x²) + eps)` of one row.
fn inv_rms(x: &[f32], eps: f32) -> f32 {
    let ms = x.iter().map(|x| x * x).sum::<f32>() / x.len() as f32;
    1.0 / (ms + eps).sqrt()
}

/// The norm's weights, checked against the rows' width.
fn norm_weights<'a>(op: &str, s: &'a CpuStorage, l: &Layout, d: usize) -> CResult<&'a [f32]> {
    let w = rows(op, s, l)?;
    if w.len() != d {
        return Err(candle_core::Error::Msg(format!("{op}: {} weights for rows of {d}", w.len())));
    }
    Ok(w)
}

struct RmsNorm {
    eps: f32,
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "rms-norm"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sw: &CpuStorage, lw: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = rows(self.name(), sx, lx)?;
        let d = last_dim(self.name(), lx)?;
        let w = norm_weights(self.name(), sw, lw, d)?;
        let mut y = vec![0f32; x.len()];
        let c = chunk_rows(d) * d;
        y.par_chunks_mut(c).zip(x.par_chunks(c)).for_each(|(y, x)| {
            for (y, x) in y.chunks_mut(d).zip(x.chunks(d)) {
                let r = inv_rms(x, self.eps);
                for ((y, &x), &w) in y.iter_mut().zip(x).zip(w) {
                    *y = x * r * w;
                }
            }
        });
        Ok((CpuStorage::F32(y), lx.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _y: &Tensor, g: &Tensor) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = x.apply_op3_no_bwd(w, &g, &RmsNormGradX { eps: self.eps })?;
        let dw = x.apply_op2_no_bwd(&g, &RmsNormGradW { eps: self.eps })?;
        Ok((Some(dx), Some(dw)))
    }
}

/// `dx = r (g ⊙ w) − x r³ mean(g ⊙ w ⊙ x)` per row, `r = 1 / √(mean(x²) + eps)`.
struct RmsNormGradX {
    eps: f32,
}

impl CustomOp3 for RmsNormGradX {
    fn name(&self) -> &'static str {
        "rms-norm-grad-x"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sw: &CpuStorage, lw: &Layout, sg: &CpuStorage, lg: &Layout) -> CResult<(CpuStorage, Shape)> {
        let (x, g) = (rows(self.name(), sx, lx)?, rows(self.name(), sg, lg)?);
        let d = last_dim(self.name(), lx)?;
        let w = norm_weights(self.name(), sw, lw, d)?;
        same_len(self.name(), x, lx, g, lg)?;
        let mut dx = vec![0f32; x.len()];
        let c = chunk_rows(d) * d;
        dx.par_chunks_mut(c).zip(x.par_chunks(c).zip(g.par_chunks(c))).for_each(|(dx, (x, g))| {
            for ((dx, x), g) in dx.chunks_mut(d).zip(x.chunks(d)).zip(g.chunks(d)) {
                let r = inv_rms(x, self.eps);
                let mean_gwx = x.iter().zip(g).zip(w).map(|((x, g), w)| g * w * x).sum::<f32>() / d as f32;
                let k = r * r * r * mean_gwx;
                for (((dx, &x), &g), &w) in dx.iter_mut().zip(x).zip(g).zip(w) {
                    *dx = r * g * w - x * k;
                }
            }
        });
        Ok((CpuStorage::F32(dx), lx.shape().clone()))
    }
}

/// `dw = Σ_rows g ⊙ x r`: summed row by row in order (one thread), so it is deterministic.
struct RmsNormGradW {
    eps: f32,
}

impl CustomOp2 for RmsNormGradW {
    fn name(&self) -> &'static str {
        "rms-norm-grad-w"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sg: &CpuStorage, lg: &Layout) -> CResult<(CpuStorage, Shape)> {
        let (x, g) = (rows(self.name(), sx, lx)?, rows(self.name(), sg, lg)?);
        let d = last_dim(self.name(), lx)?;
        same_len(self.name(), x, lx, g, lg)?;
        let mut dw = vec![0f32; d];
        for (x, g) in x.chunks(d).zip(g.chunks(d)) {
            let r = inv_rms(x, self.eps);
            for ((dw, &x), &g) in dw.iter_mut().zip(x).zip(g) {
                *dw += g * x * r;
            }
        }
        Ok((CpuStorage::F32(dw), Shape::from(d)))
    }
}

/// Rotates `x` (`[n, T, head_dim]`, f32) by the rotary tables `cos`, `sin` (`[T,
/// head_dim / 2]`): `[x1, x2] → [x1 cos − x2 sin, x2 cos + x1 sin]`, with a backward pass
/// for `x` (the tables are constants).
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> CResult<Tensor> {
    x.contiguous()?.apply_op3(&cos.contiguous()?, &sin.contiguous()?, Rope { inverse: false })
}

/// The rotation, or its inverse (the backward pass: rotating by −θ).
struct Rope {
    inverse: bool,
}

impl CustomOp3 for Rope {
    fn name(&self) -> &'static str {
        "rope"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sc: &CpuStorage, lc: &Layout, ss: &CpuStorage, ls: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = rows(self.name(), sx, lx)?;
        let (cos, sin) = (rows(self.name(), sc, lc)?, rows(self.name(), ss, ls)?);
        let dims = lx.dims();
        let (t, hd) = match dims {
            [_, t, hd] if hd % 2 == 0 => (*t, *hd),
            _ => return Err(candle_core::Error::Msg(format!("{}: needs [n, T, even head_dim], got {dims:?}", self.name()))),
        };
        let half = hd / 2;
        if cos.len() != t * half || sin.len() != t * half {
            return Err(candle_core::Error::Msg(format!("{}: tables of {} and {} for T = {t}, head_dim {hd}", self.name(), cos.len(), sin.len())));
        }
        let sign = if self.inverse { -1.0 } else { 1.0 };
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(t * hd).zip(x.par_chunks(t * hd)).for_each(|(y, x)| {
            for (p, (y, x)) in y.chunks_mut(hd).zip(x.chunks(hd)).enumerate() {
                let (c, s) = (&cos[p * half..(p + 1) * half], &sin[p * half..(p + 1) * half]);
                for i in 0..half {
                    let (x1, x2, s) = (x[i], x[i + half], sign * s[i]);
                    y[i] = x1 * c[i] - x2 * s;
                    y[i + half] = x2 * c[i] + x1 * s;
                }
            }
        });
        Ok((CpuStorage::F32(y), lx.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, cos: &Tensor, sin: &Tensor, _y: &Tensor, g: &Tensor) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dx = g.contiguous()?.apply_op3_no_bwd(cos, sin, &Rope { inverse: !self.inverse })?;
        Ok((Some(dx), None, None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, DType, Device, Var};

    fn random(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = laco_common::rng::SplitMix64(seed);
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n).map(|_| (rng.uniform() * 4.0 - 2.0) as f32).collect();
        Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// The value and the gradient of `Σ f(x) ⊙ probe` by `fused` and by `written`.
    fn compare(x: &Tensor, fused: impl Fn(&Tensor) -> Tensor, written: impl Fn(&Tensor) -> Tensor) -> (f32, f32) {
        let run = |f: &dyn Fn(&Tensor) -> Tensor| {
            let v = Var::from_tensor(x).unwrap();
            let y = f(v.as_tensor());
            let loss = (&y * &random(y.dims(), 99)).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            (y, grads.get(v.as_tensor()).unwrap().clone())
        };
        let ((y1, g1), (y2, g2)) = (run(&fused), run(&written));
        (max_diff(&y1, &y2), max_diff(&g1, &g2))
    }

    #[test]
    fn softmax_and_its_gradient_match_the_written_out_ops() {
        let x = random(&[3, 5, 17], 1);
        let written = |x: &Tensor| {
            let e = x.broadcast_sub(&x.max_keepdim(D::Minus1).unwrap().detach()).unwrap().exp().unwrap();
            e.broadcast_div(&e.sum_keepdim(D::Minus1).unwrap()).unwrap()
        };
        let (dy, dg) = compare(&x, |x| softmax_last_dim(x).unwrap(), written);
        assert!(dy < 1e-6 && dg < 1e-6, "value {dy}, gradient {dg}");
    }

    #[test]
    fn rms_norm_and_its_gradients_match_the_written_out_ops() {
        let x = random(&[7, 16], 2);
        let w = random(&[16], 3);
        let written = |x: &Tensor, w: &Tensor| {
            let var = x.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
            x.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap()).unwrap().broadcast_mul(w).unwrap()
        };
        let (dy, dgx) = compare(&x, |x| rms_norm(x, &w, 1e-5).unwrap(), |x| written(x, &w));
        assert!(dy < 1e-5 && dgx < 1e-4, "value {dy}, gradient of x {dgx}");
        // And the weights' gradient.
        let (_, dgw) = compare(&w, |w| rms_norm(&x, w, 1e-5).unwrap(), |w| written(&x, w));
        assert!(dgw < 1e-4, "gradient of w {dgw}");
    }

    #[test]
    fn rope_and_its_gradient_match_the_written_out_ops() {
        let x = random(&[2, 6, 8], 4);
        let angles = random(&[6, 4], 5);
        let (cos, sin) = (angles.cos().unwrap(), angles.sin().unwrap());
        let written = |x: &Tensor| {
            let (x1, x2) = (x.narrow(2, 0, 4).unwrap(), x.narrow(2, 4, 4).unwrap());
            let rotated = Tensor::cat(&[&x2.neg().unwrap(), &x1], 2).unwrap();
            let full = |t: &Tensor| Tensor::cat(&[t, t], 1).unwrap().unsqueeze(0).unwrap();
            (x.broadcast_mul(&full(&cos)).unwrap() + rotated.broadcast_mul(&full(&sin)).unwrap()).unwrap()
        };
        let (dy, dg) = compare(&x, |x| rope(x, &cos, &sin).unwrap(), written);
        assert!(dy < 1e-6 && dg < 1e-6, "value {dy}, gradient {dg}");
    }

    #[test]
    fn inputs_the_kernels_cannot_take_are_refused_by_name() {
        let x = Tensor::zeros((2, 3), DType::F64, &Device::Cpu).unwrap();
        assert!(softmax_last_dim(&x).unwrap_err().to_string().contains("only f32"));
        let w = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
        let x = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(rms_norm(&x, &w, 1e-5).unwrap_err().to_string().contains("4 weights for rows of 3"));
        let t = Tensor::zeros((3, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(rope(&Tensor::zeros((1, 3, 5), DType::F32, &Device::Cpu).unwrap(), &t, &t).unwrap_err().to_string().contains("even head_dim"));
    }
}
