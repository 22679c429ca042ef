//! Serde mirrors of the checkpoint's JSON files: `config.json` (OpenVLA format), `preprocessor_config.json`
//! and `dataset_statistics.json`, with the defaults the reference supplies in one place.
//!
//! `text_config` is a DIFF against transformers' `LlamaConfig()` defaults (reference §9): every field absent
//! from the file takes the LlamaConfig default below (rms_norm_eps 1e-6, rope_theta 10000, silu, ...).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::error::LoadError;

/// `config.json` of an OpenVLA / OpenVLA-OFT checkpoint (fields the forward needs; others are ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct OpenVlaConfig {
    pub vision_backbone_id: String, // "dinosiglip-vit-so-224px"
    #[serde(default)]
    pub llm_backbone_id: Option<String>, // "llama2-7b-pure"
    #[serde(default)]
    pub arch_specifier: Option<String>, // "no-align+fused-gelu-mlp"
    #[serde(default)]
    pub image_sizes: Option<Vec<usize>>, // [224, 224]
    #[serde(default)]
    pub text_config: TextConfig,
    /// Project extension: explicit backbone dims (tiny fixture, synthetic presets).
    #[serde(default)]
    pub cleangate_vision_backbones: Option<Vec<BackboneSpec>>,
}

/// The Llama part, with LlamaConfig defaults for every absent key.
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct TextConfig {
    pub vocab_size: usize,                       // 32064 for OpenVLA (32000 + <PAD>, padded to 64)
    pub hidden_size: usize,                      // 4096
    pub intermediate_size: usize,                // 11008
    pub num_hidden_layers: usize,                // 32
    pub num_attention_heads: usize,              // 32
    pub num_key_value_heads: Option<usize>,      // None = num_attention_heads
    pub hidden_act: String,                      // "silu"
    pub rms_norm_eps: f64,                       // 1e-6 (LlamaConfig default, not Llama-2's 1e-5)
    pub rope_theta: f64,                         // 10000
    pub max_position_embeddings: usize,          // 2048
    pub tie_word_embeddings: bool,               // false
    pub bos_token_id: u32,                       // 1
    pub eos_token_id: u32,                       // 2
    pub rope_scaling: Option<serde_json::Value>, // None
}

impl Default for TextConfig {
    fn default() -> Self {
        TextConfig {
            vocab_size: 32000,
            hidden_size: 4096,
            intermediate_size: 11008,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: None,
            hidden_act: "silu".into(),
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            max_position_embeddings: 2048,
            tie_word_embeddings: false,
            bos_token_id: 1,
            eos_token_id: 2,
            rope_scaling: None,
        }
    }
}

/// Which backbone a spec describes (index 0 = `featurizer` = DINOv2, index 1 = `fused_featurizer` = SigLIP).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackboneKind {
    Dinov2,
    Siglip,
}

/// One ViT's dims (`cleangate_vision_backbones` entry, or the published dims).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct BackboneSpec {
    pub name: BackboneKind,
    pub embed_dim: usize,         // 1024 (DINOv2 ViT-L) / 1152 (SigLIP SO400M)
    pub num_heads: usize,         // 16 / 16
    pub mlp_hidden: usize,        // 4096 / 4304
    pub num_prefix_tokens: usize, // 5 (cls + 4 reg) / 0
    pub layerscale: bool,         // true / false
    #[serde(default = "default_patch")]
    pub patch_size: usize, // 14
    #[serde(default = "default_img")]
    pub img_size: usize, // 224
}

fn default_patch() -> usize {
    14
}
fn default_img() -> usize {
    224
}

/// The published backbones of `dinosiglip-vit-so-224px` (reference §1).
pub fn published_backbones() -> [BackboneSpec; 2] {
    [
        BackboneSpec {
            name: BackboneKind::Dinov2,
            embed_dim: 1024,
            num_heads: 16,
            mlp_hidden: 4096,
            num_prefix_tokens: 5,
            layerscale: true,
            patch_size: 14,
            img_size: 224,
        },
        BackboneSpec {
            name: BackboneKind::Siglip,
            embed_dim: 1152,
            num_heads: 16,
            mlp_hidden: 4304,
            num_prefix_tokens: 0,
            layerscale: false,
            patch_size: 14,
            img_size: 224,
        },
    ]
}

impl OpenVlaConfig {
    /// The two backbones [DINOv2, SigLIP]: the extension when present, else the published dims by id.
    pub fn backbones(&self, file: &Path) -> Result<[BackboneSpec; 2], LoadError> {
        if let Some(list) = &self.cleangate_vision_backbones {
            let find = |k: BackboneKind| list.iter().find(|b| b.name == k).cloned();
            return match (find(BackboneKind::Dinov2), find(BackboneKind::Siglip), list.len()) {
                (Some(d), Some(s), 2) => Ok([d, s]),
                _ => Err(LoadError::Config {
                    file: file.to_path_buf(),
                    message: "cleangate_vision_backbones must list exactly one `dinov2` and one `siglip`".into(),
                }),
            };
        }
        match self.vision_backbone_id.as_str() {
            "dinosiglip-vit-so-224px" => Ok(published_backbones()),
            id => Err(LoadError::UnknownBackbone { file: file.to_path_buf(), id: id.to_string() }),
        }
    }
}

/// `preprocessor_config.json` (PrismaticImageProcessor).
#[derive(Debug, Clone, Deserialize)]
pub struct PreprocessorConfig {
    #[serde(default)]
    pub means: Option<Vec<[f32; 3]>>,
    #[serde(default)]
    pub stds: Option<Vec<[f32; 3]>>,
    /// The bf16-rounded constants the reference really uses (reference §9).
    #[serde(default)]
    pub tvf_normalize_params: Option<Vec<TvfNormalize>>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct TvfNormalize {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// Per-backbone normalisation constants [DINOv2, SigLIP].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageNorm {
    pub mean: [[f32; 3]; 2],
    pub std: [[f32; 3]; 2],
}

impl ImageNorm {
    /// The bf16-rounded values the OpenVLA family stores in `tvf_normalize_params` (exact in f32).
    #[allow(clippy::excessive_precision)]
    pub fn published() -> ImageNorm {
        ImageNorm {
            mean: [[0.484375, 0.455078125, 0.40625], [0.5, 0.5, 0.5]],
            std: [[0.228515625, 0.2236328125, 0.224609375], [0.5, 0.5, 0.5]],
        }
    }
}

impl PreprocessorConfig {
    /// `tvf_normalize_params` when present, else `means`/`stds`.
    pub fn image_norm(&self, file: &Path) -> Result<ImageNorm, LoadError> {
        let bad = |m: &str| LoadError::Config { file: file.to_path_buf(), message: m.to_string() };
        if let Some(p) = &self.tvf_normalize_params {
            if p.len() != 2 {
                return Err(bad("tvf_normalize_params must have 2 entries (DINOv2, SigLIP)"));
            }
            return Ok(ImageNorm { mean: [p[0].mean, p[1].mean], std: [p[0].std, p[1].std] });
        }
        match (&self.means, &self.stds) {
            (Some(m), Some(s)) if m.len() == 2 && s.len() == 2 => {
                Ok(ImageNorm { mean: [m[0], m[1]], std: [s[0], s[1]] })
            }
            _ => Err(bad("needs tvf_normalize_params or two means and stds")),
        }
    }
}

/// One statistics block (`action` or `proprio`) of `dataset_statistics.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct StatBlock {
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

/// One dataset's statistics.
#[derive(Debug, Clone, Deserialize)]
pub struct DatasetStats {
    pub action: StatBlock,
    #[serde(default)]
    pub proprio: Option<StatBlock>,
}

/// `dataset_statistics.json`: dataset key → statistics.
pub type StatsFile = BTreeMap<String, DatasetStats>;

/// Picks the un-normalisation key as the reference does: the given key, else `<key>_no_noops`; with no key,
/// the only dataset (several → error naming them).
pub fn choose_unnorm_key(stats: &StatsFile, key: Option<&str>, file: &Path) -> Result<String, LoadError> {
    let available = || stats.keys().cloned().collect::<Vec<_>>();
    match key {
        Some(k) if stats.contains_key(k) => Ok(k.to_string()),
        Some(k) if stats.contains_key(&format!("{k}_no_noops")) => Ok(format!("{k}_no_noops")),
        Some(k) => {
            Err(LoadError::UnknownStatsKey { file: file.to_path_buf(), key: k.to_string(), available: available() })
        }
        None if stats.len() == 1 => Ok(available().remove(0)),
        None => Err(LoadError::AmbiguousStatsKey { file: file.to_path_buf(), available: available() }),
    }
}

/// Chunk length of the key's platform (LIBERO 8, ALOHA 25, Bridge 5).
pub fn chunk_len_for_key(key: &str) -> Option<usize> {
    let k = key.to_ascii_lowercase();
    if k.contains("libero") {
        Some(8)
    } else if k.contains("aloha") {
        Some(25)
    } else if k.contains("bridge") {
        Some(5)
    } else {
        None
    }
}

/// Reads and parses one JSON file into `T`.
pub fn read_json<T: serde::de::DeserializeOwned>(file: &Path, what: &'static str) -> Result<T, LoadError> {
    let text = std::fs::read_to_string(file).map_err(|e| LoadError::Io {
        file: file.to_path_buf(),
        what,
        message: e.to_string(),
    })?;
    serde_json::from_str(&text).map_err(|e| LoadError::Json { file: file.to_path_buf(), message: e.to_string() })
}

/// `dir/name` as a `PathBuf`.
pub fn join(dir: &Path, name: &str) -> PathBuf {
    dir.join(name)
}
