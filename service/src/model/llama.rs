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
use cleangate_kernels::attention::{attention, AttnArgs, AttnProbe, KvBase as AttnBase};
use cleangate_kernels::copy::cast;
use cleangate_kernels::cuda_backend::StreamMark;
use cleangate_kernels::gather::{embedding, gather_rows};
use cleangate_kernels::norm::rmsnorm;
use cleangate_kernels::rope::rope_inplace;
use cleangate_kernels::{DType, KernelError, StreamRole, Tensor};

use super::arch::LlmArch;
use super::error::{InferError, LoadError};
use super::kv_base::{KvBase, KvRows};
use super::layout::TokenLayout;
use super::ops::{i32_on, split_cols};
use super::weights::{Linear, Loader};
use crate::skip::signals::{SignalAccumulator, SignalSpec};
use crate::skip::{GateSignals, Mechanism, SkipSpan};

/// One decoder layer. q/k/v and gate/up are stored stacked (`Loader::stacked_matrix`): one GEMM each.
pub(super) struct Layer {
    pub(super) input_norm: Tensor, // (H)
    pub(super) qkv: Linear,        // ((Hq + 2·Hkv)·d, H): q rows, then k, then v
    pub(super) o: Linear,          // (H, H)
    pub(super) post_norm: Tensor,  // (H)
    pub(super) gate_up: Linear,    // (2·I, H): gate rows, then up
    pub(super) down: Linear,       // (H, I)
}

pub struct Llama {
    pub arch: LlmArch,
    pub(super) embed: Tensor, // (vocab, H) f32|bf16
    pub(super) layers: Vec<Layer>,
    pub(super) norm: Tensor, // (H)
    /// The graph-captured CUDA forward (one runner per stream), `None` on the CPU.
    pub(super) graphs: Option<super::gpu_llm::LlmGraphs>,
}

/// What the decoder computes (DESIGN §4).
///   rows       : positions computed from layer 0 (dense: all of 0..L), strictly ascending.
///   skip       : from layer `from_layer` on, the `skipped` positions (Skip = S \ Keep, ascending, ⊆ rows)
///                carry no hidden state. Reuse: their keys/values come from the KV base. Delete: they are
///                gone (no K/V). Kept rows keep their original RoPE positions either way.
///   signals    : probe the attention and fold it into gate signals (DESIGN §5).
///   collect_kv : record the post-RoPE K/V of every computed position of this span at every layer (a dense
///                pass builds the KV base from them; `--kv accumulated` writes a sparse serve's back).
///   outputs    : the positions whose final hidden state the caller reads (a serve: the head rows; a refresh,
///                whose actions are discarded: none). `None`: every row that reaches the last layer. Only the
///                last layer can be trimmed: every row's keys and values feed the layers after it, so up to the
///                last layer's attention (its K/V, its probes) every row is computed; from there only these
///                rows go through the o-projection, the MLP and the final norm. Nothing else reads the others.
#[derive(Debug, Clone)]
pub struct LlmPlan {
    pub rows: Vec<i32>,
    pub skip: Option<SkipPlan>,
    pub signals: Option<SignalSpec>,
    pub collect_kv: Option<SkipSpan>,
    pub outputs: Option<Range<usize>>,
}

/// The skip part of an `LlmPlan`: from `from_layer` on, the `skipped` positions carry no hidden state.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkipPlan {
    pub mechanism: Mechanism,
    pub from_layer: usize,
    pub skipped: Vec<i32>,
    /// Past the attention of layer `from_layer − 1` (the last one that computes every row) only the kept rows go
    /// on: the skipped rows' keys and values at that layer feed its attention, but their o-projection, MLP and
    /// next hidden state are read by nothing. The kept rows' values are the same; false computes every row to the
    /// skip layer (`trim_before_skip`, an A/B switch; `Llama::forward_deferred` always runs untrimmed).
    pub trim_before: bool,
}

impl SkipPlan {
    /// The layer whose post-attention part runs over the kept rows only (`trim_before`), if any: the one
    /// before the skip layer, when there is one and something is skipped.
    pub fn trim_layer(&self, layers: usize) -> Option<usize> {
        (self.trim_before && self.from_layer > 0 && self.from_layer < layers && !self.skipped.is_empty())
            .then(|| self.from_layer - 1)
    }
}

/// Whether `forward_deferred` can run the layers before the skip layer ahead of the gate: deletion from a layer
/// inside the decoder (> 0), and nothing else whose inputs depend on the kept set (probes, K/V collection).
fn deferrable(plan: &LlmPlan, layers: usize) -> bool {
    matches!(&plan.skip, Some(s) if s.mechanism == Mechanism::Delete && s.from_layer > 0 && s.from_layer < layers
        && !s.skipped.is_empty())
        && plan.signals.is_none()
        && plan.collect_kv.is_none()
}

/// `plan` with its skip plan's positions replaced by `skipped` (the same count, or a `Plan` error).
fn with_skipped(plan: &LlmPlan, skipped: Vec<i32>) -> Result<LlmPlan, InferError> {
    let Some(s) = &plan.skip else {
        return Err(InferError::Plan { message: "a deferred skipped set needs a skip plan".into() });
    };
    if skipped.len() != s.skipped.len() {
        return Err(InferError::Plan {
            message: format!(
                "the deferred skipped set has {} positions where the plan's shape has {}",
                skipped.len(),
                s.skipped.len()
            ),
        });
    }
    Ok(LlmPlan { skip: Some(SkipPlan { skipped, ..s.clone() }), ..plan.clone() })
}

impl LlmPlan {
    /// Every row of an L-token sequence.
    pub fn dense(len: usize) -> LlmPlan {
        LlmPlan { rows: (0..len as i32).collect(), skip: None, signals: None, collect_kv: None, outputs: None }
    }

    /// A dense serve's plan for `layout`: every row, and only the head rows past the last layer's attention.
    pub fn for_head(layout: &TokenLayout) -> LlmPlan {
        LlmPlan::dense(layout.len).with_outputs(layout.head_rows.clone())
    }

    /// This plan with only the final hidden rows at `positions` computed past the last layer's attention (unless
    /// `trim_outputs` is off: then the plan as it is).
    pub fn with_outputs(self, positions: Range<usize>) -> LlmPlan {
        match trim_outputs() {
            true => LlmPlan { outputs: Some(positions), ..self },
            false => self,
        }
    }

    /// The positions of the rows that reach the last layer (ascending).
    fn last_rows(&self) -> Vec<i32> {
        match &self.skip {
            Some(s) => self.rows.iter().copied().filter(|p| s.skipped.binary_search(p).is_err()).collect(),
            None => self.rows.clone(),
        }
    }

    fn check(&self, len: usize, layers: usize) -> Result<(), InferError> {
        let ascending = |v: &[i32], what: &str| -> Result<(), InferError> {
            for w in v.windows(2) {
                if w[0] >= w[1] {
                    return Err(InferError::Plan {
                        message: format!("{what} must be strictly ascending ({} then {})", w[0], w[1]),
                    });
                }
            }
            Ok(())
        };
        ascending(&self.rows, "rows")?;
        if let Some(&r) = self.rows.iter().find(|&&r| r < 0 || r as usize >= len) {
            return Err(InferError::Plan { message: format!("row {r} is outside 0..{len}") });
        }
        if let Some(s) = &self.skip {
            ascending(&s.skipped, "skipped positions")?;
            if s.from_layer >= layers {
                return Err(InferError::Plan {
                    message: format!("skipping from layer {} but the decoder has {layers} layers", s.from_layer),
                });
            }
            if let Some(p) = s.skipped.iter().find(|p| self.rows.binary_search(p).is_err()) {
                return Err(InferError::Plan { message: format!("skipped position {p} is not a computed row") });
            }
        }
        if let Some(out) = &self.outputs {
            let last = self.last_rows();
            if let Some(p) = out.clone().find(|&p| last.binary_search(&(p as i32)).is_err()) {
                return Err(InferError::Plan {
                    message: format!("output position {p} does not reach the last layer (not computed, or skipped)"),
                });
            }
        }
        Ok(())
    }
}

/// The decoder's result.
pub struct LlmOutput {
    /// Positions of the output rows (n), ascending: the plan's `outputs`, else every row that reached the last
    /// layer.
    pub positions: Vec<i32>,
    /// Their final-RMSNorm hidden state (n, H) (with no output rows: (0, H) on the host).
    pub hidden: Tensor,
    /// Gate signals, when the plan asked for them.
    pub signals: Option<GateSignals>,
    /// Post-RoPE K/V of the computed span positions, per layer, when the plan asked for them.
    pub kv: Vec<KvRows>,
}

impl LlmOutput {
    /// The final-norm rows at positions `range` (e.g. the head rows) → (range.len(), H).
    pub fn rows_at(&self, range: Range<usize>) -> Result<Tensor, InferError> {
        let idx = self.row_indices(range)?;
        Ok(gather_rows(&self.hidden, &i32_on(idx, self.hidden.device())?)?)
    }

    /// The row of `hidden` that holds each position of `range`.
    pub fn row_indices(&self, range: Range<usize>) -> Result<Vec<i32>, InferError> {
        range
            .map(|p| match self.positions.binary_search(&(p as i32)) {
                Ok(i) => Ok(i as i32),
                Err(_) => Err(InferError::Plan { message: format!("position {p} was not computed") }),
            })
            .collect()
    }
}

/// Whether `LlmPlan::with_outputs` trims the last layer to the output rows (session 25); `CLEANGATE_TRIM_OUTPUTS=0`
/// (an A/B switch, read once) computes every row to the end, as before. Measured on the H100 (session 26, LLM stage):
/// dense −0.11 ms, the sparse arms 0 to −0.07 (at 56 rows the last layer's GEMMs still read all their weights), a
/// refresh pass −0.25 (no o-projection or MLP at all).
pub fn trim_outputs() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| cleangate_kernels::env_switch::env_switch("CLEANGATE_TRIM_OUTPUTS", true))
}

/// Whether sparse plans trim the layer before their skip layer to the kept rows past its attention
/// (`SkipPlan::trim_before`, session 35); `CLEANGATE_TRIM_BEFORE_SKIP=0` (an A/B switch, read once) computes every
/// row up to the skip layer, as before. What it saves: that layer's o-projection, MLP and norms over the skipped
/// rows (`vc+refresh`: 230 of 605 rows in layer 1; not `vp+refresh`, whose deferred serve runs untrimmed).
pub fn trim_before_skip() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| cleangate_kernels::env_switch::env_switch("CLEANGATE_TRIM_BEFORE_SKIP", true))
}

/// `CLEANGATE_EAGER=1` forces the op-by-op forward on CUDA instead of the captured graphs (to compare them).
pub fn eager_forced() -> bool {
    std::env::var("CLEANGATE_EAGER").is_ok_and(|v| v == "1")
}

/// Indices (into `rows`) of the positions in `want`; positions not in `rows` are left out.
pub(super) fn indices_of(rows: &[i32], want: &[i32]) -> Vec<i32> {
    want.iter().filter_map(|p| rows.binary_search(p).ok().map(|i| i as i32)).collect()
}

impl Llama {
    pub fn load(l: &mut Loader<'_>, arch: &LlmArch) -> Result<Llama, LoadError> {
        let embed = l.matrix("language_model.model.embed_tokens.weight")?;
        let mut layers = Vec::with_capacity(arch.layers);
        for i in 0..arch.layers {
            let p = format!("language_model.model.layers.{i}");
            let names = |parts: &[&str]| parts.iter().map(|n| format!("{p}.{n}.weight")).collect::<Vec<_>>();
            let qkv = l.stacked_matrix(&names(&["self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj"]))?;
            let gate_up = l.stacked_matrix(&names(&["mlp.gate_proj", "mlp.up_proj"]))?;
            layers.push(Layer {
                qkv: Linear { w: qkv, b: None },
                o: l.linear(&format!("{p}.self_attn.o_proj"), false)?,
                gate_up: Linear { w: gate_up, b: None },
                down: l.linear(&format!("{p}.mlp.down_proj"), false)?,
                input_norm: l.vector(&format!("{p}.input_layernorm.weight"))?,
                post_norm: l.vector(&format!("{p}.post_attention_layernorm.weight"))?,
            });
        }
        let norm = l.vector("language_model.model.norm.weight")?;
        let graphs = match l.device() {
            cleangate_kernels::Device::Cuda(b) if l.act_dtype() == DType::Bf16 => {
                Some(super::gpu_llm::LlmGraphs::new(b.clone(), arch))
            }
            _ => None,
        };
        Ok(Llama { arch: arch.clone(), embed, layers, norm, graphs })
    }

    /// Token embeddings: ids (n) → (n, H) on the table's device, in the activation dtype `act`.
    pub fn embed_ids_as(&self, ids: &[i32], act: DType) -> Result<Tensor, KernelError> {
        let e = embedding(&self.embed, &i32_on(ids.to_vec(), self.embed.device())?)?;
        if e.dtype() == act {
            Ok(e)
        } else {
            cast(&e, act)
        }
    }

    /// Token embeddings: ids (n) → (n, H) f32 (on the table's device).
    pub fn embed_ids(&self, ids: &[i32]) -> Result<Tensor, KernelError> {
        self.embed_ids_as(ids, DType::F32)
    }

    /// Runs the decoder over the input embeddings `e` (L, H) for `plan` on the serve stream. `base` must cover
    /// the skipped positions under reuse.
    pub fn forward(&self, e: &Tensor, plan: &LlmPlan, base: Option<&KvBase>) -> Result<LlmOutput, InferError> {
        self.forward_on(e, plan, base, StreamRole::Serve, None)
    }

    /// The last serve's decoder launch marks (`LlmGraphs::take_launch_waits`; none op by op or on the CPU).
    pub fn take_launch_waits(&self) -> Vec<super::gpu_llm::LaunchWait> {
        self.graphs.as_ref().map(|g| g.take_launch_waits()).unwrap_or_default()
    }

    /// Starts copying `base` into the CUDA decoder's staging buffer for a reuse serve about to run
    /// (`LlmGraphs::prestage`, unless `CLEANGATE_PRESTAGE=0`); false where nothing was queued (the CPU, the op-by-op path,
    /// the switch off), and the serve then copies it itself.
    pub fn prestage(&self, base: &KvBase, before: &StreamMark) -> Result<bool, InferError> {
        match &self.graphs {
            Some(g) if !eager_forced() => g.prestage(base, before),
            _ => Ok(false),
        }
    }

    /// `forward` on the stream of `role`: the captured CUDA graphs for bf16 on a GPU (unless
    /// `CLEANGATE_EAGER=1`), else the op-by-op path (the CPU reference, and f32 on CUDA).
    pub fn forward_on(
        &self,
        e: &Tensor,
        plan: &LlmPlan,
        base: Option<&KvBase>,
        role: StreamRole,
        after: Option<&StreamMark>,
    ) -> Result<LlmOutput, InferError> {
        self.check_inputs(e, plan, base)?;
        match &self.graphs {
            Some(g) if e.dtype() == DType::Bf16 && g.supports() && !eager_forced() => {
                g.forward(&self.layers, &self.norm, e, plan, base, (role, after))
            }
            _ => self.forward_eager(e, plan, base),
        }
    }

    /// The decoder for a deletion plan whose skipped set is chosen while its first layers run: `plan` has the
    /// final shape (mechanism, `from_layer`, as many skipped positions as the real set) with placeholder
    /// positions, and `skipped()` returns the real ones (ascending). Layers before `from_layer` compute every row,
    /// so they need no gate: on the CUDA graphs (delete from a layer > 0, no signals, no K/V collection) they are
    /// launched as their own graph first and `skipped` runs while the GPU executes them (the VLA-Pruner's
    /// diversity filter and the rest of the decoder's launch then leave the critical path). Anywhere else
    /// `skipped` runs first and the plan goes through `forward`. A set of another length is a `Plan` error.
    /// The plan runs untrimmed (`SkipPlan::trim_before` off, on every device, so that the outputs do not depend on
    /// where it ran): layer from − 1's MLP over every row is part of what the host's pick hides behind. Cutting
    /// that layer after its attention instead cost more than it saved (H200, session 35's s35c: the decoder's wait
    /// for the pick 0.10–0.31 → 0.63–0.74 ms, vp+refresh's serve p50 +0.2–0.6 ms, for ≈ 0.06 ms of GEMMs).
    pub fn forward_deferred(
        &self,
        e: &Tensor,
        plan: &LlmPlan,
        skipped: impl FnOnce() -> Result<Vec<i32>, InferError>,
    ) -> Result<LlmOutput, InferError> {
        let mut plan = plan.clone();
        if let Some(s) = plan.skip.as_mut() {
            s.trim_before = false;
        }
        let plan = &plan;
        self.check_inputs(e, plan, None)?;
        match &self.graphs {
            Some(g)
                if e.dtype() == DType::Bf16
                    && g.supports()
                    && !eager_forced()
                    && deferrable(plan, self.arch.layers) =>
            {
                let mut skipped = Some(skipped);
                let mut finish = |p: &LlmPlan| -> Result<LlmPlan, InferError> {
                    let f = skipped.take().ok_or(InferError::Plan { message: "deferred gate run twice".into() })?;
                    let real = with_skipped(p, f()?)?;
                    self.check_inputs(e, &real, None)?;
                    Ok(real)
                };
                g.forward_deferred(&self.layers, &self.norm, e, plan, &mut finish)
            }
            _ => self.forward(e, &with_skipped(plan, skipped()?)?, None),
        }
    }

    /// The captured CUDA decoder where forwards run on it (bf16 weights on a GPU, not `CLEANGATE_EAGER=1`).
    pub fn graphs(&self) -> Option<&super::gpu_llm::LlmGraphs> {
        self.graphs.as_ref().filter(|g| g.supports() && !eager_forced())
    }

    /// Number of CUDA graphs the decoder has captured (0 on the CPU).
    pub fn graph_captures(&self) -> usize {
        self.graphs.as_ref().map_or(0, |g| g.captures())
    }

    fn check_inputs(&self, e: &Tensor, plan: &LlmPlan, base: Option<&KvBase>) -> Result<(), InferError> {
        let (len, _) = e.dims2("llm", "embeddings")?;
        let a = &self.arch;
        let dev = e.device();
        if dev != self.norm.device() {
            return Err(InferError::Kernel(KernelError::DeviceMismatch {
                op: "llm",
                a: e.device().name(),
                b: self.norm.device().name(),
            }));
        }
        plan.check(len, a.layers)?;
        if let Some(s) = plan.skip.as_ref().filter(|s| s.mechanism == Mechanism::Reuse && !s.skipped.is_empty()) {
            let b = base.ok_or_else(|| InferError::Plan { message: "reuse needs a KV base".into() })?;
            let span = b.span.positions();
            if let Some(p) = s.skipped.iter().find(|&&p| !span.contains(&(p as usize))) {
                return Err(InferError::Plan {
                    message: format!("skipped position {p} is outside the KV base's span"),
                });
            }
            if b.layers.len() != a.layers {
                return Err(InferError::Plan {
                    message: format!("KV base has {} layers, the decoder {}", b.layers.len(), a.layers),
                });
            }
            if let Some(l0) = b.layers.first() {
                if l0.k.device() != dev {
                    return Err(InferError::Plan {
                        message: format!("the KV base is on {}, the decoder on {}", l0.k.device().name(), dev.name()),
                    });
                }
            }
        }
        Ok(())
    }

    /// The op-by-op decoder (every op through the tensor API). Inputs checked by `check_inputs`.
    pub fn forward_eager(&self, e: &Tensor, plan: &LlmPlan, base: Option<&KvBase>) -> Result<LlmOutput, InferError> {
        self.check_inputs(e, plan, base)?;
        let a = &self.arch;
        let dev = e.device();
        // Reuse: the base's rows for the skipped positions, as attention columns.
        let splice = match (&plan.skip, base) {
            (Some(s), Some(b)) if s.mechanism == Mechanism::Reuse && !s.skipped.is_empty() => {
                let s_idx: Vec<i32> = s.skipped.iter().map(|&p| p - b.span.first as i32).collect();
                Some((b, i32_on(s_idx, dev)?, i32_on(s.skipped.clone(), dev)?))
            }
            _ => None,
        };
        let mut acc = plan.signals.clone().map(|spec| SignalAccumulator::new(spec, a.layers, plan.skip.is_none()));
        let span_pos = match &plan.signals {
            Some(spec) => {
                let p: Vec<i32> = spec.span.positions().map(|p| p as i32).collect();
                Some(i32_on(p, dev)?)
            }
            None => None,
        };
        let mut rows = plan.rows.clone();
        let mut x = gather_rows(e, &i32_on(rows.clone(), dev)?)?; // (n, H): computed rows only
        let mut pos = i32_on(rows.clone(), dev)?;
        let mut kv_rows = Vec::new();
        // The kept ones of `rows` (the skip plan's non-skipped positions), and the layer that gathers them past its
        // attention (`SkipPlan::trim_before`) instead of the skip layer before its norm.
        let kept_of = |rows: &[i32], s: &SkipPlan| -> Vec<i32> {
            rows.iter().copied().filter(|p| s.skipped.binary_search(p).is_err()).collect()
        };
        let trim_at = plan.skip.as_ref().and_then(|s| s.trim_layer(self.layers.len()));
        for (l, layer) in self.layers.iter().enumerate() {
            let gather_at_skip = |s: &&SkipPlan| s.from_layer == l && !s.skipped.is_empty() && trim_at.is_none();
            if let Some(s) = plan.skip.as_ref().filter(gather_at_skip) {
                // From here on the skipped rows carry no hidden state.
                let keep = kept_of(&rows, s);
                let idx = indices_of(&rows, &keep);
                x = gather_rows(&x, &i32_on(idx, dev)?)?;
                rows = keep;
                pos = i32_on(rows.clone(), dev)?;
            }
            let spliced = splice.as_ref().filter(|_| plan.skip.as_ref().is_some_and(|s| l >= s.from_layer));
            let h = rmsnorm(&x, &layer.input_norm, a.rms_eps)?;
            let (qd, kd) = (a.heads * a.head_dim(), a.kv_heads * a.head_dim());
            let mut qkv = split_cols(&layer.qkv.forward(&h)?, &[qd, kd, kd])?.into_iter();
            let (Some(mut q), Some(mut k), Some(v)) = (qkv.next(), qkv.next(), qkv.next()) else {
                return Err(InferError::Plan { message: "qkv split".into() });
            };
            rope_inplace(&mut q, &pos, a.heads, a.rope_theta)?;
            rope_inplace(&mut k, &pos, a.kv_heads, a.rope_theta)?;
            let probe_rows = acc.as_ref().map(|acc| acc.probe_rows(l, &rows)).unwrap_or_default();
            // Only uploaded when this layer probes (no per-layer copy on a plain dense pass).
            let probe_idx = match (&span_pos, probe_rows.is_empty()) {
                (Some(_), false) => Some(i32_on(indices_of(&rows, &probe_rows), dev)?),
                _ => None,
            };
            let att = attention(&AttnArgs {
                q: &q,
                q_pos: &pos,
                k: &k,
                v: &v,
                kv_pos: &pos,
                base: spliced.map(|(b, s_idx, s_pos)| AttnBase {
                    k: &b.layers[l].k,
                    v: &b.layers[l].v,
                    rows: s_idx,
                    pos: s_pos,
                }),
                heads: a.heads,
                kv_heads: a.kv_heads,
                causal: false,
                probe: match (&span_pos, &probe_idx) {
                    (Some(sp), Some(pi)) => Some(AttnProbe { query_rows: pi, key_pos: sp }),
                    _ => None,
                },
            })?;
            if let (Some(acc), Some(p)) = (acc.as_mut(), att.probe.as_ref()) {
                // The probe rows come back to the host (n_rows × |S| f32: small).
                acc.add(l, &probe_rows, &p.to_vec_f32()?);
            }
            if let Some(span) = &plan.collect_kv {
                let r = span.positions();
                let in_span: Vec<i32> = rows.iter().copied().filter(|&p| r.contains(&(p as usize))).collect();
                let idx = i32_on(indices_of(&rows, &in_span), dev)?;
                let s_idx: Vec<i32> = in_span.iter().map(|&p| p - span.first as i32).collect();
                kv_rows.push(KvRows {
                    layer: l,
                    s_idx: Tensor::from_i32(&[s_idx.len()], s_idx)?,
                    k: gather_rows(&k, &idx)?,
                    v: gather_rows(&v, &idx)?,
                });
            }
            let mut att_out = att.out;
            if let Some(s) = plan.skip.as_ref().filter(|_| trim_at == Some(l)) {
                // The layer before the skip layer past its attention: only the kept rows (`SkipPlan::trim_before`).
                let keep = kept_of(&rows, s);
                let idx = i32_on(indices_of(&rows, &keep), dev)?;
                att_out = gather_rows(&att_out, &idx)?;
                x = gather_rows(&x, &idx)?;
                rows = keep;
                pos = i32_on(rows.clone(), dev)?;
            }
            if let Some(out) = plan.outputs.as_ref().filter(|_| l + 1 == self.layers.len()) {
                // The last layer past its attention: only the output rows (`LlmPlan::outputs`).
                let want: Vec<i32> = out.clone().map(|p| p as i32).collect();
                if want.is_empty() {
                    let hidden = Tensor::zeros(&[0, a.hidden], e.dtype(), &cleangate_kernels::Device::Cpu)?;
                    return Ok(LlmOutput { positions: want, hidden, signals: acc.map(|a| a.finish()), kv: kv_rows });
                }
                let idx = i32_on(indices_of(&rows, &want), dev)?;
                att_out = gather_rows(&att_out, &idx)?;
                x = gather_rows(&x, &idx)?;
                rows = want;
            }
            add_inplace(&mut x, &layer.o.forward(&att_out)?)?;
            let h = rmsnorm(&x, &layer.post_norm, a.rms_eps)?;
            let gu = split_cols(&layer.gate_up.forward(&h)?, &[a.intermediate, a.intermediate])?;
            let g = swiglu(&gu[0], &gu[1])?;
            add_inplace(&mut x, &layer.down.forward(&g)?)?;
        }
        let hidden = rmsnorm(&x, &self.norm, a.rms_eps)?;
        Ok(LlmOutput { positions: rows, hidden, signals: acc.map(|a| a.finish()), kv: kv_rows })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn delete_plan(from_layer: usize, skipped: Vec<i32>) -> LlmPlan {
        let skip = SkipPlan { mechanism: Mechanism::Delete, from_layer, skipped, trim_before: true };
        LlmPlan { skip: Some(skip), ..LlmPlan::dense(10) }
    }

    /// The head rows are looked up by position among the rows that reached the last layer (a deletion leaves
    /// gaps); a position that was not computed is an error, not a neighbour's row.
    #[test]
    fn row_indices_find_positions_among_the_computed_rows() {
        let hidden = Tensor::zeros(&[5, 4], cleangate_kernels::DType::F32, &cleangate_kernels::Device::Cpu).unwrap();
        let out = LlmOutput { positions: vec![0, 1, 2, 5, 7], hidden, signals: None, kv: Vec::new() };
        assert_eq!(out.row_indices(1..3).unwrap(), vec![1, 2]);
        assert_eq!(out.row_indices(7..8).unwrap(), vec![4]);
        assert!(out.row_indices(4..6).is_err());
        assert_eq!(out.rows_at(5..6).unwrap().dims(), &[1, 4]);
    }

    #[test]
    fn a_deferred_skipped_set_must_keep_the_placeholders_count() {
        let plan = delete_plan(3, vec![1, 2, 3]);
        let real = with_skipped(&plan, vec![4, 6, 9]).unwrap();
        assert_eq!(real.skip.as_ref().unwrap().skipped, vec![4, 6, 9]);
        assert_eq!(real.skip.unwrap().from_layer, 3);
        let e = with_skipped(&plan, vec![4, 6]).unwrap_err().to_string();
        assert!(e.contains("2 positions where the plan's shape has 3"), "{e}");
        assert!(with_skipped(&LlmPlan::dense(10), vec![]).is_err());
    }

    #[test]
    fn only_an_inner_deletion_without_read_backs_is_deferred() {
        assert!(deferrable(&delete_plan(3, vec![1]), 4));
        assert!(!deferrable(&delete_plan(0, vec![1]), 4), "layer 0: nothing runs before the gate");
        assert!(!deferrable(&delete_plan(4, vec![1]), 4), "past the last layer");
        assert!(!deferrable(&delete_plan(3, vec![]), 4), "nothing skipped");
        let reuse = LlmPlan {
            skip: Some(SkipPlan { mechanism: Mechanism::Reuse, from_layer: 2, skipped: vec![1], trim_before: true }),
            ..LlmPlan::dense(10)
        };
        assert!(!deferrable(&reuse, 4));
        let collect =
            LlmPlan { collect_kv: Some(crate::skip::SkipSpan { first: 1, len: 4 }), ..delete_plan(3, vec![1]) };
        assert!(!deferrable(&collect, 4));
    }
}
