//! The L1-regression action head: `MLPResNet` (reference §4).
//! rows (chunk·A, H) → reshape (chunk, A·H) → LayerNorm1 (eps 1e-5) → fc1 → ReLU
//! → blocks: x += ReLU(Linear(LayerNorm(x))) → LayerNorm2 → fc2 → (chunk, A) normalised actions.

use cleangate_kernels::activation::{add_inplace, relu_inplace};
use cleangate_kernels::copy::duplicate;
use cleangate_kernels::{KernelError, Tensor};

use super::arch::HeadArch;
use super::error::LoadError;
use super::weights::{LayerNorm, Linear, Loader};

const HEAD_LN_EPS: f32 = 1e-5;

pub(super) struct ResBlock {
    pub(super) norm: LayerNorm, // ffn.0
    pub(super) fc: Linear,      // ffn.1 (hidden, hidden)
}

pub struct ActionHead {
    pub arch: HeadArch,
    // Read by gpu_head's captured graph too (the same ops on the same weights).
    pub(super) norm1: LayerNorm, // (A·H)
    pub(super) fc1: Linear,      // (hidden, A·H)
    pub(super) blocks: Vec<ResBlock>,
    pub(super) norm2: LayerNorm, // (hidden)
    pub(super) fc2: Linear,      // (A, hidden)
}

impl ActionHead {
    pub fn load(l: &mut Loader<'_>, arch: &HeadArch) -> Result<ActionHead, LoadError> {
        let mut blocks = Vec::with_capacity(arch.blocks);
        let norm1 = l.layernorm("model.layer_norm1", HEAD_LN_EPS)?;
        let fc1 = l.linear("model.fc1", true)?;
        for i in 0..arch.blocks {
            blocks.push(ResBlock {
                norm: l.layernorm(&format!("model.mlp_resnet_blocks.{i}.ffn.0"), HEAD_LN_EPS)?,
                fc: l.linear(&format!("model.mlp_resnet_blocks.{i}.ffn.1"), true)?,
            });
        }
        Ok(ActionHead {
            arch: arch.clone(),
            norm1,
            fc1,
            blocks,
            norm2: l.layernorm("model.layer_norm2", HEAD_LN_EPS)?,
            fc2: l.linear("model.fc2", true)?,
        })
    }

    /// rows (chunk·A, H), chunk-major → normalised actions (chunk, A).
    pub fn forward(&self, rows: &Tensor) -> Result<Tensor, KernelError> {
        let (n, h) = rows.dims2("action_head", "rows")?;
        let a = self.arch.input_rows;
        if a == 0 || n % a != 0 {
            return Err(KernelError::Invalid {
                op: "action_head",
                what: format!("{n} rows do not split into steps of {a}"),
            });
        }
        // Row-major (chunk·A, H) is (chunk, A·H) in memory: a same-device copy, re-labelled.
        let x = duplicate(rows)?.reshape(&[n / a, a * h])?;
        let x = self.norm1.forward(&x)?;
        let mut x = self.fc1.forward(&x)?;
        relu_inplace(&mut x)?;
        for b in &self.blocks {
            let mut y = b.fc.forward(&b.norm.forward(&x)?)?;
            relu_inplace(&mut y)?;
            add_inplace(&mut x, &y)?;
        }
        self.fc2.forward(&self.norm2.forward(&x)?)
    }
}
