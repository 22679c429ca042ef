//! 14×14 patch embedding = im2col + matmul (a Conv2d with kernel = stride = p, as in timm's PatchEmbed).
//!   img (C, H, W) f32  ->  cols (np, C·p·p), np = (H/p)·(W/p) in raster order (row·(W/p) + col);
//!   each row ordered (c, ky, kx), matching the flattened Conv2d weight (out, C, p, p).

use crate::error::{KernelError, Result};
use crate::matmul::matmul;
use crate::tensor::Tensor;

/// Checks an im2col input, (C, H, W) with H and W multiples of `patch`, for every implementation.
pub(crate) fn im2col_dims(img: &Tensor, patch: usize) -> Result<(usize, usize, usize)> {
    const OP: &str = "im2col";
    let (c, h, w) = match img.dims()[..] {
        [c, h, w] => (c, h, w),
        _ => {
            return Err(KernelError::Shape {
                op: OP,
                arg: "img",
                expected: "[C, H, W]".into(),
                found: format!("{:?}", img.dims()),
            })
        }
    };
    if patch == 0 || h % patch != 0 || w % patch != 0 {
        return Err(KernelError::Invalid { op: OP, what: format!("patch {patch} does not divide the {h}x{w} image") });
    }
    Ok((c, h, w))
}

pub fn im2col(img: &Tensor, patch: usize) -> Result<Tensor> {
    if img.device().is_cuda() {
        return crate::cuda::ops::im2col(img, patch);
    }
    const OP: &str = "im2col";
    let (c, h, w) = im2col_dims(img, patch)?;
    let x = img.f32s(OP, "img")?;
    let (gh, gw) = (h / patch, w / patch);
    let row = c * patch * patch;
    let mut out = vec![0.0f32; gh * gw * row];
    for py in 0..gh {
        for px in 0..gw {
            let o = &mut out[(py * gw + px) * row..(py * gw + px + 1) * row];
            let mut j = 0;
            for ch in 0..c {
                for ky in 0..patch {
                    let src = ch * h * w + (py * patch + ky) * w + px * patch;
                    o[j..j + patch].copy_from_slice(&x[src..src + patch]);
                    j += patch;
                }
            }
        }
    }
    Tensor::from_f32(&[gh * gw, row], out)
}

/// Patch embedding: `im2col(img) · Wᵀ + b`, W (out, C·p·p) (the Conv2d weight flattened), b (out).
pub fn patch_embed(img: &Tensor, w: &Tensor, b: Option<&Tensor>, patch: usize) -> Result<Tensor> {
    let cols = im2col(img, patch)?;
    matmul(&cols, w, b)
}
