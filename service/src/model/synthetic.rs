//! `synthetic:<preset>` model sources: the OFT architecture with chosen dims and depths and seeded random
//! weights, no files. `oft-7b` has the published dims; `oft-tiny` has small widths and depths but the real
//! token layout (224×224 views, 14-px patches, 256 patches per view, 56 action slots, chunk 8 × 7 dims,
//! proprio 8), so every mode runs on the same spans as the 7B model.
//!
//! Weights: uniform, deterministic per (preset seed, tensor name, element block), rounded to bf16 like a
//! real checkpoint. Linear/embedding/patch matrices ±1/√fan_in, norm weights 1±0.1, biases ±0.02,
//! LayerScale 0.05..0.15, tokens and pos_embed ±0.02.

use half::bf16;
use rayon::prelude::*;

use super::arch::{Arch, FileKind, HeadArch, LlmArch, VitArch};
use super::config::{published_backbones, BackboneKind, BackboneSpec, DatasetStats, ImageNorm, StatBlock, StatsFile};
use super::error::LoadError;
use super::weights::{check_place, WeightSource};

/// Everything a preset defines besides the weights.
pub struct Preset {
    pub name: String,
    pub arch: Arch,
    pub image_norm: ImageNorm,
    pub stats: StatsFile,
    pub seed: u64,
}

fn vit(spec: BackboneSpec, depth: usize) -> VitArch {
    let siglip = spec.name == BackboneKind::Siglip;
    VitArch { spec, depth, has_attn_pool: siglip, has_final_norm: true }
}

fn stats(action_dim: usize, proprio_dim: usize) -> StatsFile {
    let q = |n: usize, lo: f32, hi: f32| StatBlock {
        q01: (0..n).map(|i| lo - 0.1 * i as f32).collect(),
        q99: (0..n).map(|i| hi + 0.1 * i as f32).collect(),
        mask: None,
    };
    let mut action = q(action_dim, -0.9, 0.9);
    action.mask = Some((0..action_dim).map(|i| i + 1 < action_dim).collect()); // gripper passes through
    let mut m = StatsFile::new();
    m.insert("libero_spatial_no_noops".into(), DatasetStats { action, proprio: Some(q(proprio_dim, -1.0, 1.0)) });
    m
}

/// The preset called `name` ("oft-7b" or "oft-tiny").
pub fn preset(name: &str) -> Result<Preset, LoadError> {
    let arch = match name {
        "oft-7b" => {
            let [d, s] = published_backbones();
            Arch {
                dino: vit(d, 24),
                siglip: vit(s, 27),
                projector_mid: 8704,
                llm: LlmArch {
                    hidden: 4096,
                    layers: 32,
                    heads: 32,
                    kv_heads: 32,
                    intermediate: 11008,
                    vocab: 32064,
                    rms_eps: 1e-6,
                    rope_theta: 10000.0,
                    bos_id: 1,
                    eos_id: 2,
                    has_lm_head: true,
                },
                head: HeadArch { action_dim: 7, hidden: 4096, blocks: 2, input_rows: 7 },
                proprio_dim: 8,
            }
        }
        "oft-tiny" => {
            let d = BackboneSpec {
                name: BackboneKind::Dinov2,
                embed_dim: 32,
                num_heads: 2,
                mlp_hidden: 128,
                num_prefix_tokens: 5,
                layerscale: true,
                patch_size: 14,
                img_size: 224,
            };
            let s = BackboneSpec {
                name: BackboneKind::Siglip,
                embed_dim: 48,
                num_heads: 2,
                mlp_hidden: 192,
                num_prefix_tokens: 0,
                layerscale: false,
                patch_size: 14,
                img_size: 224,
            };
            Arch {
                dino: vit(d, 4),
                siglip: vit(s, 4),
                projector_mid: 320,
                llm: LlmArch {
                    hidden: 64,
                    layers: 4,
                    heads: 4,
                    kv_heads: 4,
                    intermediate: 128,
                    vocab: 1024,
                    rms_eps: 1e-6,
                    rope_theta: 10000.0,
                    bos_id: 1,
                    eos_id: 2,
                    has_lm_head: true,
                },
                head: HeadArch { action_dim: 7, hidden: 64, blocks: 2, input_rows: 7 },
                proprio_dim: 8,
            }
        }
        other => return Err(LoadError::UnknownPreset(other.to_string())),
    };
    let seed = match name {
        "oft-7b" => 0x7b7b_0f7b,
        _ => 0x0071_1e57,
    };
    let stats = stats(arch.head.action_dim, arch.proprio_dim);
    Ok(Preset { name: name.to_string(), arch, image_norm: ImageNorm::published(), stats, seed })
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// (centre, half-width) of the uniform distribution for a tensor.
fn distribution(name: &str, shape: &[usize]) -> (f32, f32) {
    let vector = shape.len() == 1;
    if vector && name.ends_with("weight") && (name.contains("norm") || name.contains("ffn.0")) {
        (1.0, 0.1)
    } else if name.ends_with("bias") {
        (0.0, 0.02)
    } else if name.ends_with("scale_factor") {
        (0.1, 0.05)
    } else if name.contains("cls_token")
        || name.contains("reg_token")
        || name.contains("pos_embed")
        || name.contains("latent")
    {
        (0.0, 0.02)
    } else {
        let fan_in: usize = shape.iter().skip(1).product();
        (0.0, 1.0 / (fan_in.max(1) as f32).sqrt())
    }
}

/// Seeded random weights for a preset.
pub struct SyntheticSource {
    pub seed: u64,
}

const BLOCK: usize = 1 << 16;

impl SyntheticSource {
    /// Tensor `name`'s values into `out`, block by block in parallel (block b: the chain from its own seed).
    fn fill(&self, name: &str, shape: &[usize], out: &mut [bf16]) {
        let (c, w) = distribution(name, shape);
        let base = splitmix(self.seed ^ fnv1a(name));
        out.par_chunks_mut(BLOCK).enumerate().for_each(|(b, chunk)| {
            let mut s = splitmix(base ^ (b as u64).wrapping_mul(0xA24B_AED4_963E_E407));
            for v in chunk.iter_mut() {
                s = splitmix(s);
                let u = (s >> 40) as f32 / (1u64 << 24) as f32; // [0, 1)
                *v = bf16::from_f32(c + w * (2.0 * u - 1.0));
            }
        });
    }
}

impl WeightSource for SyntheticSource {
    fn take(&mut self, _file: FileKind, name: &str, shape: &[usize]) -> Result<Vec<bf16>, LoadError> {
        // Zeroed pages from the allocator (no serial fill of the whole tensor first): the parallel fill is
        // each page's first touch.
        let mut out: Vec<bf16> = bytemuck::zeroed_vec(shape.iter().product());
        self.fill(name, shape, &mut out);
        Ok(out)
    }

    fn take_into(&mut self, _file: FileKind, name: &str, shape: &[usize], out: &mut [bf16]) -> Result<(), LoadError> {
        check_place(name, shape.iter().product(), out)?;
        self.fill(name, shape, out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::model::{LoadOptions, ModelSource, OftPolicy, PolicyInput, ViewRef, WeightDType};

    fn tiny(dtype: WeightDType) -> OftPolicy {
        let opts = LoadOptions { dtype, ..LoadOptions::default() };
        OftPolicy::load(&ModelSource::Synthetic("oft-tiny".into()), &opts, &mut |_| {}).expect("oft-tiny")
    }

    #[test]
    fn oft_tiny_runs_with_the_real_layout_and_is_deterministic() {
        let p = tiny(WeightDType::Bf16);
        let info = p.info();
        assert_eq!((info.chunk_len, info.action_dim, info.proprio_dim, info.patches_per_view), (8, 7, 8, 256));
        let img: Vec<u8> = (0..224 * 224 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let v = ViewRef { height: 224, width: 224, data: &img };
        let proprio = [0.1f32; 8];
        let input = PolicyInput { views: &[v, v], proprio: &proprio, instruction: "pick up the black bowl" };
        let a = p.infer(&input).expect("infer");
        assert_eq!(a.actions.len(), 56);
        assert!(a.actions.iter().all(|x| x.is_finite()));
        let (_, layout) = p.layout_for(input.instruction).expect("layout");
        assert_eq!(layout.len, 571 + a.prompt_tokens);
        let b = tiny(WeightDType::F32).infer(&input).expect("infer f32");
        assert_eq!(a.normalized_actions, b.normalized_actions, "same seed, same bf16 values, same numbers");
    }

    /// In place (the stacked QKV / gate-up parts) gives the same values as a tensor of its own, and a wrong
    /// place is an error, not a partial write.
    #[test]
    fn take_into_equals_take() {
        use super::*;
        use crate::model::arch::FileKind;
        let mut src = SyntheticSource { seed: 3 };
        let (a, b) = (("l.q_proj.weight", [300, 64]), ("l.k_proj.weight", [1100, 64]));
        let mut all = vec![bf16::ZERO; (300 + 1100) * 64];
        let (lo, hi) = all.split_at_mut(300 * 64);
        src.take_into(FileKind::Vla, a.0, &a.1, lo).expect("a");
        src.take_into(FileKind::Vla, b.0, &b.1, hi).expect("b");
        let mut want = src.take(FileKind::Vla, a.0, &a.1).expect("a");
        want.extend(src.take(FileKind::Vla, b.0, &b.1).expect("b"));
        assert_eq!(all, want);
        let mut short = vec![bf16::ZERO; 10];
        assert!(src.take_into(FileKind::Vla, a.0, &a.1, &mut short).is_err());
    }

    #[test]
    fn unknown_preset_is_an_error() {
        let r = OftPolicy::load(&ModelSource::Synthetic("oft-13b".into()), &LoadOptions::default(), &mut |_| {});
        assert!(matches!(r, Err(crate::model::LoadError::UnknownPreset(_))));
    }
}
