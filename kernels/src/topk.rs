//! Top-k selection with the gate's tie rule (DESIGN §5): keep the k highest scores; among equal scores the
//! lower position wins. NaN ranks below every number (a broken score never displaces a real one).
//! Returns the kept positions sorted ascending, as i32.

use crate::error::{KernelError, Result};
use crate::tensor::Tensor;

/// CPU reference on a plain slice.
pub fn topk_cpu(scores: &[f32], k: usize) -> Vec<i32> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| {
        let (x, y) = (scores[a], scores[b]);
        let key = |v: f32| if v.is_nan() { f32::NEG_INFINITY } else { v };
        // Descending score; NaN after -inf; then ascending position.
        key(y)
            .partial_cmp(&key(x))
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(x.is_nan().cmp(&y.is_nan()))
            .then(a.cmp(&b))
    });
    let mut kept: Vec<i32> = order[..k].iter().map(|&i| i as i32).collect();
    kept.sort_unstable();
    kept
}

/// Top-k of a (n) f32 score tensor; fails if k > n.
pub fn topk(scores: &Tensor, k: usize) -> Result<Tensor> {
    if scores.device().is_cuda() {
        return crate::cuda::ops::topk(scores, k);
    }
    const OP: &str = "topk";
    let s = scores.f32s(OP, "scores")?;
    if scores.dims().len() != 1 || k > s.len() {
        return Err(KernelError::Invalid { op: OP, what: format!("k = {k} for scores of shape {:?}", scores.dims()) });
    }
    let kept = topk_cpu(s, k);
    Tensor::from_i32(&[k], kept)
}
