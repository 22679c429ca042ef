//! The Llama decoder as OFT runs it (reference §3): full bidirectional attention (no causal mask), RoPE
//! (rotate-half, θ from the config) at each row's original position, RMSNorm (eps from the config),
//! SiLU-gated MLP, no biases, no lm_head.
//!
//! The layer loop is built around the set of rows being computed (`LlmPlan::rows`, original positions,
//! ascending) with the hidden state kept only for those rows; attention gets `q_pos`/`kv_pos`. Dense =
//! every row. The skip mechanisms (reuse: a KV base for the skipped positions; delete: rows dropped from
//! some layer on) slot into this same loop.

use std::ops::Range;

use cleangate_kernels::activation::{add_inplace, swiglu};
use cleangate_kernels::attention::{attention, AttnArgs};
use cleangate_kernels::gather::{embedding, gather_rows};
use cleangate_kernels::norm::rmsnorm;
use cleangate_kernels::rope::rope_inplace;
use cleangate_kernels::{KernelError, Tensor};

use super::arch::LlmArch;
use super::error::{InferError, LoadError};
use super::weights::{Linear, Loader};

struct Layer {
    input_norm: Tensor, // (H)
    q: Linear,          // (H, H)
    k: Linear,          // (Hkv·d, H)
    v: Linear,          // (Hkv·d, H)
    o: Linear,          // (H, H)
    post_norm: Tensor,  // (H)
    gate: Linear,       // (I, H)
    up: Linear,         // (I, H)
    down: Linear,       // (H, I)
}

pub struct Llama {
    pub arch: LlmArch,
    embed: Tensor, // (vocab, H) f32|bf16
    layers: Vec<Layer>,
    norm: Tensor, // (H)
}

/// Which rows the decoder computes: original positions, strictly ascending, within 0..L.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LlmPlan {
    pub rows: Vec<i32>,
}

impl LlmPlan {
    /// Every row of an L-token sequence.
    pub fn dense(len: usize) -> LlmPlan {
        LlmPlan {
            rows: (0..len as i32).collect(),
        }
    }

    fn check(&self, len: usize) -> Result<(), InferError> {
        for w in self.rows.windows(2) {
            if w[0] >= w[1] {
                return Err(InferError::Plan {
                    message: format!("rows must be strictly ascending ({} then {})", w[0], w[1]),
                });
            }
        }
        if let Some(&r) = self.rows.iter().find(|&&r| r < 0 || r as usize >= len) {
            return Err(InferError::Plan {
                message: format!("row {r} is outside 0..{len}"),
            });
        }
        Ok(())
    }
}

/// The decoder's result: the final-RMSNorm hidden state of the computed rows.
pub struct LlmOutput {
    pub positions: Vec<i32>, // (n)
    pub hidden: Tensor,      // (n, H)
}

impl LlmOutput {
    /// The final-norm rows at positions `range` (e.g. the head rows) → (range.len(), H).
    pub fn rows_at(&self, range: Range<usize>) -> Result<Tensor, InferError> {
        let mut idx = Vec::with_capacity(range.len());
        for p in range {
            match self.positions.binary_search(&(p as i32)) {
                Ok(i) => idx.push(i as i32),
                Err(_) => {
                    return Err(InferError::Plan {
                        message: format!("position {p} was not computed"),
                    })
                }
            }
        }
        let n = idx.len();
        Ok(gather_rows(&self.hidden, &Tensor::from_i32(&[n], idx)?)?)
    }
}

impl Llama {
    pub fn load(l: &mut Loader<'_>, arch: &LlmArch) -> Result<Llama, LoadError> {
        let embed = l.matrix("language_model.model.embed_tokens.weight")?;
        let mut layers = Vec::with_capacity(arch.layers);
        for i in 0..arch.layers {
            let p = format!("language_model.model.layers.{i}");
            layers.push(Layer {
                q: l.linear(&format!("{p}.self_attn.q_proj"), false)?,
                k: l.linear(&format!("{p}.self_attn.k_proj"), false)?,
                v: l.linear(&format!("{p}.self_attn.v_proj"), false)?,
                o: l.linear(&format!("{p}.self_attn.o_proj"), false)?,
                gate: l.linear(&format!("{p}.mlp.gate_proj"), false)?,
                up: l.linear(&format!("{p}.mlp.up_proj"), false)?,
                down: l.linear(&format!("{p}.mlp.down_proj"), false)?,
                input_norm: l.vector(&format!("{p}.input_layernorm.weight"))?,
                post_norm: l.vector(&format!("{p}.post_attention_layernorm.weight"))?,
            });
        }
        let norm = l.vector("language_model.model.norm.weight")?;
        Ok(Llama {
            arch: arch.clone(),
            embed,
            layers,
            norm,
        })
    }

    /// Token embeddings: ids (n) → (n, H).
    pub fn embed_ids(&self, ids: &[i32]) -> Result<Tensor, KernelError> {
        embedding(&self.embed, &Tensor::from_i32(&[ids.len()], ids.to_vec())?)
    }

    /// Runs the decoder over the input embeddings `e` (L, H) for the rows of `plan`.
    pub fn forward(&self, e: &Tensor, plan: &LlmPlan) -> Result<LlmOutput, InferError> {
        let (len, _) = e.dims2("llm", "embeddings")?;
        plan.check(len)?;
        let n = plan.rows.len();
        let pos = Tensor::from_i32(&[n], plan.rows.clone())?;
        let mut x = gather_rows(e, &pos)?; // (n, H): hidden state of the computed rows only
        let a = &self.arch;
        for layer in &self.layers {
            let h = rmsnorm(&x, &layer.input_norm, a.rms_eps)?;
            let mut q = layer.q.forward(&h)?;
            let mut k = layer.k.forward(&h)?;
            let v = layer.v.forward(&h)?;
            rope_inplace(&mut q, &pos, a.heads, a.rope_theta)?;
            rope_inplace(&mut k, &pos, a.kv_heads, a.rope_theta)?;
            let att = attention(&AttnArgs {
                q: &q,
                q_pos: &pos,
                k: &k,
                v: &v,
                kv_pos: &pos,
                base: None,
                heads: a.heads,
                kv_heads: a.kv_heads,
                causal: false,
                probe: None,
            })?;
            add_inplace(&mut x, &layer.o.forward(&att.out)?)?;
            let h = rmsnorm(&x, &layer.post_norm, a.rms_eps)?;
            let g = swiglu(&layer.gate.forward(&h)?, &layer.up.forward(&h)?)?;
            add_inplace(&mut x, &layer.down.forward(&g)?)?;
        }
        let hidden = rmsnorm(&x, &self.norm, a.rms_eps)?;
        Ok(LlmOutput {
            positions: plan.rows.clone(),
            hidden,
        })
    }
}
