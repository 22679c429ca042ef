//! Linear layer `y = x·Wᵀ (+ bias)`: x (t, in) f32, W (out, in) f32 or bf16 (PyTorch's [out, in] layout),
//! bias (out) f32, y (t, out) f32. Accumulation is f32.
//!
//! CPU reference: one dot product per (row, output), threads over rows of x. The dot keeps 8 partial sums
//! so it vectorises; that is a different summation order from a naive loop (within f32 rounding).

use half::bf16;
use rayon::prelude::*;

use crate::error::{fmt_shape, KernelError, Result};
use crate::tensor::{HostStorage, Tensor};

const OP: &str = "matmul";

/// Weights the CPU reference reads directly: f32, or bf16 widened per element.
pub enum WeightRef<'a> {
    F32(&'a [f32]),
    Bf16(&'a [bf16]),
}

/// f32 dot product with 8 independent partial sums (vectorises; a different order from a naive loop).
#[inline]
pub fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ac, ar) = a.split_at(a.len() / 8 * 8);
    let (bc, br) = b.split_at(ac.len());
    for (x, y) in ac.chunks_exact(8).zip(bc.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = acc.iter().sum::<f32>();
    for (x, y) in ar.iter().zip(br) {
        s += x * y;
    }
    s
}

#[inline]
fn dot_bf16(a: &[f32], b: &[bf16]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ac, ar) = a.split_at(a.len() / 8 * 8);
    let (bc, br) = b.split_at(ac.len());
    for (x, y) in ac.chunks_exact(8).zip(bc.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += x[l] * y[l].to_f32();
        }
    }
    let mut s = acc.iter().sum::<f32>();
    for (x, y) in ar.iter().zip(br) {
        s += x * y.to_f32();
    }
    s
}

/// CPU reference. x: (t, k), w: (n, k), bias: (n), y: (t, n).
pub fn matmul_cpu(x: &[f32], w: WeightRef<'_>, bias: Option<&[f32]>, t: usize, k: usize, n: usize, y: &mut [f32]) {
    debug_assert_eq!(x.len(), t * k);
    debug_assert_eq!(y.len(), t * n);
    if t == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // x has no columns, so x·Wᵀ is 0 and y is the bias broadcast (par_chunks of an empty x yields no rows).
        for yr in y.chunks_mut(n) {
            for (o, v) in yr.iter_mut().enumerate() {
                *v = bias.map_or(0.0, |b| b[o]);
            }
        }
        return;
    }
    y.par_chunks_mut(n).zip(x.par_chunks(k.max(1))).for_each(|(yr, xr)| {
        for o in 0..n {
            let d = match &w {
                WeightRef::F32(w) => dot_f32(xr, &w[o * k..(o + 1) * k]),
                WeightRef::Bf16(w) => dot_bf16(xr, &w[o * k..(o + 1) * k]),
            };
            yr[o] = d + bias.map_or(0.0, |b| b[o]);
        }
    });
}

/// `y = x·Wᵀ (+ bias)` into a preallocated `y` of shape (t, out).
pub fn matmul_into(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, y: &mut Tensor) -> Result<()> {
    if x.device().is_cuda() {
        return crate::cuda::ops::matmul_into(x, w, bias, y);
    }
    let (t, k) = x.dims2(OP, "x")?;
    let (n, kw) = w.dims2(OP, "w")?;
    if kw != k {
        return Err(KernelError::Shape { op: OP, arg: "w", expected: format!("[_, {k}]"), found: fmt_shape(w.dims()) });
    }
    if let Some(b) = bias {
        b.expect_dims(OP, "bias", &[n])?;
    }
    y.expect_dims(OP, "y", &[t, n])?;
    let xs = x.f32s(OP, "x")?;
    let bs = match bias {
        Some(b) => Some(b.f32s(OP, "bias")?),
        None => None,
    };
    let wr = match w.host(OP)? {
        HostStorage::F32(v) => WeightRef::F32(v),
        HostStorage::Bf16(v) => WeightRef::Bf16(v),
        h => return Err(KernelError::DType { op: OP, arg: "w", expected: "f32 or bf16", found: h.dtype() }),
    };
    // Copy the slices out before borrowing y mutably (x, w, bias are distinct tensors from y).
    let ys = y.f32s_mut(OP, "y")?;
    matmul_cpu(xs, wr, bs, t, k, n, ys);
    Ok(())
}

/// `x·Wᵀ (+ bias)`, allocating the output.
pub fn matmul(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    if x.device().is_cuda() {
        return crate::cuda::ops::matmul(x, w, bias);
    }
    let (t, _) = x.dims2(OP, "x")?;
    let (n, _) = w.dims2(OP, "w")?;
    let mut y = Tensor::zeros(&[t, n], crate::DType::F32, x.device())?;
    matmul_into(x, w, bias, &mut y)?;
    Ok(y)
}
