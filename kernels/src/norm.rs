//! Normalisations over the last dimension of (rows, cols) f32 tensors.
//!
//! - layernorm: `(x − mean) / sqrt(var + eps) · w + b`, biased variance (PyTorch `nn.LayerNorm`).
//! - rmsnorm (Llama convention): statistics in f32, `x · rsqrt(mean(x²) + eps)`, then the weight is applied
//!   after normalisation (in bf16 on the GPU; in f32 here the order makes no difference).

use rayon::prelude::*;

use crate::error::Result;
use crate::tensor::Tensor;

pub fn layernorm_cpu(x: &[f32], w: &[f32], b: &[f32], cols: usize, eps: f32, y: &mut [f32]) {
    if cols == 0 {
        return; // (rows, 0): nothing to normalise (and par_chunks(0) would panic)
    }
    y.par_chunks_mut(cols).zip(x.par_chunks(cols)).for_each(|(yr, xr)| {
        let n = cols as f32;
        let mean = xr.iter().sum::<f32>() / n;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + eps).sqrt();
        for c in 0..cols {
            yr[c] = (xr[c] - mean) * inv * w[c] + b[c];
        }
    });
}

pub fn rmsnorm_cpu(x: &[f32], w: &[f32], cols: usize, eps: f32, y: &mut [f32]) {
    if cols == 0 {
        return;
    }
    y.par_chunks_mut(cols).zip(x.par_chunks(cols)).for_each(|(yr, xr)| {
        let ms = xr.iter().map(|v| v * v).sum::<f32>() / cols as f32;
        let inv = 1.0 / (ms + eps).sqrt();
        for c in 0..cols {
            yr[c] = w[c] * (xr[c] * inv);
        }
    });
}

/// LayerNorm of x (rows, cols) with weight and bias (cols).
pub fn layernorm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    if x.device().is_cuda() {
        return crate::cuda::ops::layernorm(x, w, b, eps);
    }
    const OP: &str = "layernorm";
    let (rows, cols) = x.dims2(OP, "x")?;
    w.expect_dims(OP, "weight", &[cols])?;
    b.expect_dims(OP, "bias", &[cols])?;
    let mut y = Tensor::zeros(&[rows, cols], crate::DType::F32, x.device())?;
    let (xs, ws, bs) = (x.f32s(OP, "x")?, w.f32s(OP, "weight")?, b.f32s(OP, "bias")?);
    layernorm_cpu(xs, ws, bs, cols, eps, y.f32s_mut(OP, "y")?);
    Ok(y)
}

/// RMSNorm of x (rows, cols) with weight (cols).
pub fn rmsnorm(x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    if x.device().is_cuda() {
        return crate::cuda::ops::rmsnorm(x, w, eps);
    }
    const OP: &str = "rmsnorm";
    let (rows, cols) = x.dims2(OP, "x")?;
    w.expect_dims(OP, "weight", &[cols])?;
    let mut y = Tensor::zeros(&[rows, cols], crate::DType::F32, x.device())?;
    rmsnorm_cpu(x.f32s(OP, "x")?, w.f32s(OP, "weight")?, cols, eps, y.f32s_mut(OP, "y")?);
    Ok(y)
}
