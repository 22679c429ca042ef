//! Elementwise ops on f32 tensors: exact-erf GELU, ReLU, the SiLU-gated product (SwiGLU), residual add and
//! LayerScale. The in-place forms (`*_inplace`) are what the forward uses; they keep the shape.

use rayon::prelude::*;

use crate::error::{fmt_shape, KernelError, Result};
use crate::tensor::Tensor;

/// Exact GELU: `0.5·x·(1 + erf(x/√2))` (PyTorch `nn.GELU()`, not the tanh approximation).
#[inline]
pub fn gelu_erf_scalar(x: f32) -> f32 {
    0.5 * x * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// SiLU: `x·σ(x)`.
#[inline]
pub fn silu_scalar(x: f32) -> f32 {
    x / (1.0 + (-x).exp())
}

fn map_inplace(op: &'static str, x: &mut Tensor, f: impl Fn(f32) -> f32 + Sync) -> Result<()> {
    x.f32s_mut(op, "x")?.par_iter_mut().for_each(|v| *v = f(*v));
    Ok(())
}

pub fn gelu_inplace(x: &mut Tensor) -> Result<()> {
    if x.device().is_cuda() {
        return crate::cuda::ops::gelu_inplace(x);
    }
    map_inplace("gelu", x, gelu_erf_scalar)
}

pub fn relu_inplace(x: &mut Tensor) -> Result<()> {
    if x.device().is_cuda() {
        return crate::cuda::ops::relu_inplace(x);
    }
    // NaN passes through (as torch's relu does); everything else not above 0 becomes 0.
    map_inplace("relu", x, |v| if v > 0.0 || v.is_nan() { v } else { 0.0 })
}

fn same_shape(op: &'static str, arg: &'static str, a: &Tensor, b: &Tensor) -> Result<()> {
    if a.dims() != b.dims() {
        return Err(KernelError::Shape { op, arg, expected: fmt_shape(a.dims()), found: fmt_shape(b.dims()) });
    }
    Ok(())
}

/// SwiGLU product `silu(gate) · up`, both (rows, m).
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if gate.device().is_cuda() {
        return crate::cuda::ops::swiglu(gate, up);
    }
    const OP: &str = "swiglu";
    same_shape(OP, "up", gate, up)?;
    let (g, u) = (gate.f32s(OP, "gate")?, up.f32s(OP, "up")?);
    let out: Vec<f32> = g.par_iter().zip(u.par_iter()).map(|(&g, &u)| silu_scalar(g) * u).collect();
    Tensor::from_f32(gate.dims(), out)
}

/// Residual add `x += r`.
pub fn add_inplace(x: &mut Tensor, r: &Tensor) -> Result<()> {
    if x.device().is_cuda() {
        return crate::cuda::ops::add_inplace(x, r);
    }
    const OP: &str = "add";
    same_shape(OP, "r", x, r)?;
    let rs = r.f32s(OP, "r")?;
    x.f32s_mut(OP, "x")?.par_iter_mut().zip(rs.par_iter()).for_each(|(a, b)| *a += b);
    Ok(())
}

/// LayerScale `x[r, c] *= gamma[c]` (DINOv2 `ls1`/`ls2`).
pub fn layerscale_inplace(x: &mut Tensor, gamma: &Tensor) -> Result<()> {
    if x.device().is_cuda() {
        return crate::cuda::ops::layerscale_inplace(x, gamma);
    }
    const OP: &str = "layerscale";
    let (_, cols) = x.dims2(OP, "x")?;
    gamma.expect_dims(OP, "gamma", &[cols])?;
    let g = gamma.f32s(OP, "gamma")?;
    x.f32s_mut(OP, "x")?.par_chunks_mut(cols.max(1)).for_each(|row| {
        for (v, s) in row.iter_mut().zip(g) {
            *v *= s;
        }
    });
    Ok(())
}
