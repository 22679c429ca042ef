//! One ViT for both backbones (timm `VisionTransformer` as OpenVLA builds them, reference §1):
//! patch embed (Conv2d k=s=14 as im2col + matmul) → + pos_embed (patches only: DINOv2 `no_embed_class`;
//! SigLIP has no prefix, so the same) → prepend prefix tokens (cls, then registers) → pre-norm blocks
//! `x += ls1(attn(norm1 x)); x += ls2(mlp(norm2 x))` (LayerScale only where the checkpoint has it, exact
//! GELU, LayerNorm eps 1e-6) → output after block depth−2, no final norm, prefix dropped.

use cleangate_kernels::activation::{add_inplace, gelu_inplace, layerscale_inplace};
use cleangate_kernels::attention::{attention, AttnArgs};
use cleangate_kernels::patch::patch_embed;
use cleangate_kernels::{KernelError, Tensor};

use super::arch::VitArch;
use super::error::LoadError;
use super::ops::{concat_rows, i32_on, rows, split_cols};
use super::weights::{LayerNorm, Linear, Loader};

const VIT_LN_EPS: f32 = 1e-6;

pub(super) struct Block {
    pub(super) norm1: LayerNorm,
    pub(super) qkv: Linear,         // (3D, D): q | k | v, heads contiguous
    pub(super) proj: Linear,        // (D, D)
    pub(super) ls1: Option<Tensor>, // (D)
    pub(super) norm2: LayerNorm,
    pub(super) fc1: Linear, // (mlp, D)
    pub(super) fc2: Linear, // (D, mlp)
    pub(super) ls2: Option<Tensor>,
}

pub struct Vit {
    pub arch: VitArch,
    pub(super) patch_w: Tensor,        // (D, 3·p·p)
    pub(super) patch_b: Tensor,        // (D)
    pub(super) pos: Tensor,            // (256, D)
    pub(super) prefix: Option<Tensor>, // (num_prefix, D): cls then registers
    pub(super) blocks: Vec<Block>,     // blocks 0..=depth-2
}

impl Vit {
    pub fn load(l: &mut Loader<'_>, arch: &VitArch) -> Result<Vit, LoadError> {
        let p = arch.prefix();
        let d = arch.spec.embed_dim;
        let prefix = if arch.spec.num_prefix_tokens > 0 {
            let cls = l.act_vector(&format!("{p}.cls_token"))?.reshape(&[1, d])?;
            if arch.spec.num_prefix_tokens > 1 {
                let reg = l.act_vector(&format!("{p}.reg_token"))?.reshape(&[arch.spec.num_prefix_tokens - 1, d])?;
                Some(concat_rows(&[&cls, &reg])?)
            } else {
                Some(cls)
            }
        } else {
            None
        };
        let pos = l.act_vector(&format!("{p}.pos_embed"))?.reshape(&[arch.patches(), d])?;
        let patch_w = l.matrix(&format!("{p}.patch_embed.proj.weight"))?;
        let patch_b = l.act_vector(&format!("{p}.patch_embed.proj.bias"))?;
        let mut blocks = Vec::with_capacity(arch.used_blocks());
        for i in 0..arch.used_blocks() {
            let q = format!("{p}.blocks.{i}");
            let ls = arch.spec.layerscale;
            blocks.push(Block {
                norm1: l.layernorm(&format!("{q}.norm1"), VIT_LN_EPS)?,
                qkv: l.linear(&format!("{q}.attn.qkv"), true)?,
                proj: l.linear(&format!("{q}.attn.proj"), true)?,
                ls1: if ls { Some(l.vector(&format!("{q}.ls1.scale_factor"))?) } else { None },
                norm2: l.layernorm(&format!("{q}.norm2"), VIT_LN_EPS)?,
                fc1: l.linear(&format!("{q}.mlp.fc1"), true)?,
                fc2: l.linear(&format!("{q}.mlp.fc2"), true)?,
                ls2: if ls { Some(l.vector(&format!("{q}.ls2.scale_factor"))?) } else { None },
            });
        }
        Ok(Vit { arch: arch.clone(), patch_w, patch_b, pos, prefix, blocks })
    }

    /// pixels (3, 224, 224) normalised (f32 on the CPU; the activation dtype on CUDA) → features (256, D)
    /// after block depth−2, on the pixels' device.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor, KernelError> {
        let mut x = patch_embed(pixels, &self.patch_w, Some(&self.patch_b), self.arch.spec.patch_size)?; // (256, D)
        add_inplace(&mut x, &self.pos)?;
        let np = self.prefix.as_ref().map_or(0, |p| p.dims()[0]);
        if let Some(p) = &self.prefix {
            x = concat_rows(&[p, &x])?; // (np + 256, D)
        }
        let n = x.dims()[0];
        let pos = i32_on((0..n as i32).collect(), x.device())?;
        let d = self.arch.spec.embed_dim;
        for b in &self.blocks {
            let h = b.norm1.forward(&x)?;
            let qkv = b.qkv.forward(&h)?; // (n, 3D)
            let parts = split_cols(&qkv, &[d, d, d])?;
            let a = attention(&AttnArgs {
                q: &parts[0],
                q_pos: &pos,
                k: &parts[1],
                v: &parts[2],
                kv_pos: &pos,
                base: None,
                heads: self.arch.spec.num_heads,
                kv_heads: self.arch.spec.num_heads,
                causal: false,
                probe: None,
            })?;
            let mut o = b.proj.forward(&a.out)?;
            if let Some(g) = &b.ls1 {
                layerscale_inplace(&mut o, g)?;
            }
            add_inplace(&mut x, &o)?;
            let h = b.norm2.forward(&x)?;
            let mut m = b.fc1.forward(&h)?;
            gelu_inplace(&mut m)?;
            let mut o = b.fc2.forward(&m)?;
            if let Some(g) = &b.ls2 {
                layerscale_inplace(&mut o, g)?;
            }
            add_inplace(&mut x, &o)?;
        }
        rows(&x, np, n)
    }
}
