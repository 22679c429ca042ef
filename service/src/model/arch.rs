//! The architecture of one OFT policy as numbers (dims and depths), and its tensor manifest: every tensor
//! the checkpoint holds, with its shape, the part it belongs to and whether the forward uses it.
//!
//! The manifest is the one source of truth for (a) the shapes the loader expects, (b) the synthetic
//! presets' random weights, and (c) parameter counts, which are computed from it without allocating.

use super::config::{BackboneKind, BackboneSpec};

/// One ViT (`featurizer` = DINOv2 or `fused_featurizer` = SigLIP).
#[derive(Debug, Clone, PartialEq)]
pub struct VitArch {
    pub spec: BackboneSpec,
    pub depth: usize,         // blocks in the checkpoint (24 / 27); the tap is after block depth-2
    pub has_attn_pool: bool,  // SigLIP MAP head present (unused)
    pub has_final_norm: bool, // `norm.*` present (unused)
}

impl VitArch {
    pub fn grid(&self) -> usize {
        self.spec.img_size / self.spec.patch_size // 16
    }
    pub fn patches(&self) -> usize {
        self.grid() * self.grid() // 256
    }
    /// Blocks the forward runs: 0..=depth-2.
    pub fn used_blocks(&self) -> usize {
        self.depth.saturating_sub(1)
    }
    pub fn prefix(&self) -> &'static str {
        match self.spec.name {
            BackboneKind::Dinov2 => "vision_backbone.featurizer",
            BackboneKind::Siglip => "vision_backbone.fused_featurizer",
        }
    }
}

/// The Llama decoder.
#[derive(Debug, Clone, PartialEq)]
pub struct LlmArch {
    pub hidden: usize,       // 4096
    pub layers: usize,       // 32
    pub heads: usize,        // 32
    pub kv_heads: usize,     // 32
    pub intermediate: usize, // 11008
    pub vocab: usize,        // 32064
    pub rms_eps: f32,        // 1e-6
    pub rope_theta: f32,     // 10000
    pub bos_id: u32,         // 1
    pub eos_id: u32,         // 2
    pub has_lm_head: bool,   // lm_head present (unused)
}

impl LlmArch {
    pub fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }
}

/// The L1-regression MLPResNet action head.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadArch {
    pub action_dim: usize, // 7 (fc2 out)
    pub hidden: usize,     // 4096 (fc1 out)
    pub blocks: usize,     // 2
    pub input_rows: usize, // rows concatenated per chunk step = action_dim
}

/// The whole policy.
#[derive(Debug, Clone, PartialEq)]
pub struct Arch {
    pub dino: VitArch,
    pub siglip: VitArch,
    pub projector_mid: usize, // projector fc1 out (8704 = 4 * 2176)
    pub llm: LlmArch,
    pub head: HeadArch,
    pub proprio_dim: usize, // 8
}

impl Arch {
    pub fn vision_dim(&self) -> usize {
        self.dino.spec.embed_dim + self.siglip.spec.embed_dim // 2176
    }
}

/// Which part of the policy a tensor belongs to (for parameter counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Dino,
    Siglip,
    Projector,
    Llm,
    ActionHead,
    Proprio,
}

/// Which file a tensor lives in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    Vla,
    ActionHead,
    Proprio,
}

/// One tensor of the checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub part: Part,
    pub file: FileKind,
    /// False for tensors the forward skips (last ViT block, final norms, MAP head, lm_head).
    pub used: bool,
}

impl TensorSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

struct Builder {
    out: Vec<TensorSpec>,
    part: Part,
    file: FileKind,
    used: bool,
}

impl Builder {
    fn t(&mut self, name: String, shape: &[usize]) {
        self.out.push(TensorSpec { name, shape: shape.to_vec(), part: self.part, file: self.file, used: self.used });
    }
    fn linear(&mut self, name: &str, out: usize, inp: usize, bias: bool) {
        self.t(format!("{name}.weight"), &[out, inp]);
        if bias {
            self.t(format!("{name}.bias"), &[out]);
        }
    }
    fn layernorm(&mut self, name: &str, d: usize) {
        self.t(format!("{name}.weight"), &[d]);
        self.t(format!("{name}.bias"), &[d]);
    }
}

fn vit_tensors(b: &mut Builder, v: &VitArch) {
    let (p, d, s) = (v.prefix(), v.spec.embed_dim, &v.spec);
    b.used = true;
    if s.num_prefix_tokens > 0 {
        b.t(format!("{p}.cls_token"), &[1, 1, d]);
        if s.num_prefix_tokens > 1 {
            b.t(format!("{p}.reg_token"), &[1, s.num_prefix_tokens - 1, d]);
        }
    }
    b.t(format!("{p}.pos_embed"), &[1, v.patches(), d]);
    b.t(format!("{p}.patch_embed.proj.weight"), &[d, 3, s.patch_size, s.patch_size]);
    b.t(format!("{p}.patch_embed.proj.bias"), &[d]);
    for i in 0..v.depth {
        b.used = i + 1 < v.depth;
        let q = format!("{p}.blocks.{i}");
        b.layernorm(&format!("{q}.norm1"), d);
        b.linear(&format!("{q}.attn.qkv"), 3 * d, d, true);
        b.linear(&format!("{q}.attn.proj"), d, d, true);
        if s.layerscale {
            b.t(format!("{q}.ls1.scale_factor"), &[d]);
        }
        b.layernorm(&format!("{q}.norm2"), d);
        b.linear(&format!("{q}.mlp.fc1"), s.mlp_hidden, d, true);
        b.linear(&format!("{q}.mlp.fc2"), d, s.mlp_hidden, true);
        if s.layerscale {
            b.t(format!("{q}.ls2.scale_factor"), &[d]);
        }
    }
    b.used = false;
    if v.has_final_norm {
        b.layernorm(&format!("{p}.norm"), d);
    }
    if v.has_attn_pool {
        let a = format!("{p}.attn_pool");
        b.t(format!("{a}.latent"), &[1, 1, d]);
        b.linear(&format!("{a}.q"), d, d, true);
        b.linear(&format!("{a}.kv"), 2 * d, d, true);
        b.linear(&format!("{a}.proj"), d, d, true);
        b.layernorm(&format!("{a}.norm"), d);
        b.linear(&format!("{a}.mlp.fc1"), s.mlp_hidden, d, true);
        b.linear(&format!("{a}.mlp.fc2"), d, s.mlp_hidden, true);
    }
}

/// Every tensor of the checkpoint, in a stable order (VLA safetensors, then action head, then proprio).
pub fn manifest(a: &Arch) -> Vec<TensorSpec> {
    let mut b = Builder { out: Vec::new(), part: Part::Dino, file: FileKind::Vla, used: true };
    vit_tensors(&mut b, &a.dino);
    b.part = Part::Siglip;
    vit_tensors(&mut b, &a.siglip);

    b.part = Part::Projector;
    b.used = true;
    b.linear("projector.fc1", a.projector_mid, a.vision_dim(), true);
    b.linear("projector.fc2", a.llm.hidden, a.projector_mid, true);
    b.linear("projector.fc3", a.llm.hidden, a.llm.hidden, true);

    b.part = Part::Llm;
    let l = &a.llm;
    let kv = l.kv_heads * l.head_dim();
    b.t("language_model.model.embed_tokens.weight".into(), &[l.vocab, l.hidden]);
    for i in 0..l.layers {
        let p = format!("language_model.model.layers.{i}");
        b.linear(&format!("{p}.self_attn.q_proj"), l.hidden, l.hidden, false);
        b.linear(&format!("{p}.self_attn.k_proj"), kv, l.hidden, false);
        b.linear(&format!("{p}.self_attn.v_proj"), kv, l.hidden, false);
        b.linear(&format!("{p}.self_attn.o_proj"), l.hidden, l.hidden, false);
        b.linear(&format!("{p}.mlp.gate_proj"), l.intermediate, l.hidden, false);
        b.linear(&format!("{p}.mlp.up_proj"), l.intermediate, l.hidden, false);
        b.linear(&format!("{p}.mlp.down_proj"), l.hidden, l.intermediate, false);
        b.t(format!("{p}.input_layernorm.weight"), &[l.hidden]);
        b.t(format!("{p}.post_attention_layernorm.weight"), &[l.hidden]);
    }
    b.t("language_model.model.norm.weight".into(), &[l.hidden]);
    if l.has_lm_head {
        b.used = false;
        b.t("language_model.lm_head.weight".into(), &[l.vocab, l.hidden]);
        b.used = true;
    }

    b.part = Part::ActionHead;
    b.file = FileKind::ActionHead;
    let h = &a.head;
    let hin = h.input_rows * l.hidden;
    b.layernorm("model.layer_norm1", hin);
    b.linear("model.fc1", h.hidden, hin, true);
    for i in 0..h.blocks {
        b.layernorm(&format!("model.mlp_resnet_blocks.{i}.ffn.0"), h.hidden);
        b.linear(&format!("model.mlp_resnet_blocks.{i}.ffn.1"), h.hidden, h.hidden, true);
    }
    b.layernorm("model.layer_norm2", h.hidden);
    b.linear("model.fc2", h.action_dim, h.hidden, true);

    b.part = Part::Proprio;
    b.file = FileKind::Proprio;
    b.linear("fc1", l.hidden, a.proprio_dim, true);
    b.linear("fc2", l.hidden, l.hidden, true);
    b.out
}

/// Parameter counts per part (all tensors in the files, used or not) and what the forward keeps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ParamCounts {
    pub dino: usize,
    pub siglip: usize,
    pub projector: usize,
    pub llm: usize,
    pub action_head: usize,
    pub proprio: usize,
    /// Parameters the forward keeps in memory (all parts).
    pub used: usize,
}

impl ParamCounts {
    /// The VLA safetensors total (vision + projector + LLM).
    pub fn vla(&self) -> usize {
        self.dino + self.siglip + self.projector + self.llm
    }
    pub fn total(&self) -> usize {
        self.vla() + self.action_head + self.proprio
    }
}

/// Counts parameters from the manifest's shapes (nothing is allocated).
pub fn count_params(a: &Arch) -> ParamCounts {
    let mut c = ParamCounts::default();
    for t in manifest(a) {
        let n = t.numel();
        if t.used {
            c.used += n;
        }
        match t.part {
            Part::Dino => c.dino += n,
            Part::Siglip => c.siglip += n,
            Part::Projector => c.projector += n,
            Part::Llm => c.llm += n,
            Part::ActionHead => c.action_head += n,
            Part::Proprio => c.proprio += n,
        }
    }
    c
}
