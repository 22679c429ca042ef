//! Fused ops that have no single CPU reference function: each is defined by the composition of reference
//! ops it replaces, which is what the CPU path runs and what the CUDA kernel must match.

use crate::error::Result;
use crate::tensor::Tensor;

/// Residual add + RMSNorm: `x += r`, then returns `rmsnorm(x, w, eps)`. On CUDA one kernel does both and
/// normalises the stored (rounded) sum, so the result equals the unfused pair bit for bit up to summation
/// order.
pub fn add_rmsnorm(x: &mut Tensor, r: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    if x.device().is_cuda() {
        return crate::cuda::ops::add_rmsnorm(x, r, w, eps);
    }
    crate::activation::add_inplace(x, r)?;
    crate::norm::rmsnorm(x, w, eps)
}
