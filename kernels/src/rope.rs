//! Rotary position embedding, rotate-half (non-interleaved) convention, as in HF Llama:
//! for each head and i < d/2, with f = pos · θ^(−2i/d):
//!   x'[i]       = x[i]·cos f − x[i+d/2]·sin f
//!   x'[i + d/2] = x[i+d/2]·cos f + x[i]·sin f
//! x is (rows, heads·d); `pos` gives one position id per row (arbitrary: after deletion they are not
//! contiguous, and a row keeps its original position).

use rayon::prelude::*;

use crate::error::{KernelError, Result};
use crate::tensor::Tensor;

/// inv_freq[i] = 1 / θ^(2i/d), computed in f32 like the reference (`base ** (arange(0, d, 2) / d)`).
pub fn inv_freq(head_dim: usize, theta: f32) -> Vec<f32> {
    (0..head_dim / 2).map(|i| 1.0 / theta.powf((2 * i) as f32 / head_dim as f32)).collect()
}

pub fn rope_cpu(x: &mut [f32], pos: &[i32], heads: usize, head_dim: usize, theta: f32) {
    let half = head_dim / 2;
    let inv = inv_freq(head_dim, theta);
    x.par_chunks_mut(heads * head_dim).zip(pos.par_iter()).for_each(|(row, &p)| {
        for h in 0..heads {
            let v = &mut row[h * head_dim..(h + 1) * head_dim];
            for i in 0..half {
                let f = p as f32 * inv[i];
                let (s, c) = f.sin_cos();
                let (a, b) = (v[i], v[i + half]);
                v[i] = a * c - b * s;
                v[i + half] = b * c + a * s;
            }
        }
    });
}

/// Applies RoPE in place to x (rows, heads·head_dim) with positions `pos` (rows) i32.
pub fn rope_inplace(x: &mut Tensor, pos: &Tensor, heads: usize, theta: f32) -> Result<()> {
    if x.device().is_cuda() {
        return crate::cuda::ops::rope_inplace(x, pos, heads, theta);
    }
    const OP: &str = "rope";
    let (rows, cols) = x.dims2(OP, "x")?;
    if heads == 0 || cols % heads != 0 || cols == 0 || !(cols / heads).is_multiple_of(2) {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("{cols} columns do not split into {heads} heads of even, non-zero size"),
        });
    }
    pos.expect_dims(OP, "pos", &[rows])?;
    let p = pos.i32s(OP, "pos")?;
    rope_cpu(x.f32s_mut(OP, "x")?, p, heads, cols / heads, theta);
    Ok(())
}
