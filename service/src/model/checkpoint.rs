//! An OpenVLA-OFT checkpoint directory as published (reference §5): reads the metadata (config,
//! preprocessor, statistics, tokenizer, safetensors headers, .pt pickles), derives the architecture from
//! the config plus the tensor shapes (depths by counting blocks, head and proprio dims from the .pt files),
//! and serves tensors to the `Loader` as a `WeightSource`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use half::bf16;

use super::arch::{Arch, FileKind, HeadArch, LlmArch, VitArch};
use super::config::{read_json, ImageNorm, OpenVlaConfig, PreprocessorConfig, StatsFile};
use super::error::LoadError;
use super::safetensors_dir::SafetensorsDir;
use super::tokenizer::PromptTokenizer;
use super::torch_pt::TorchPt;
use super::weights::WeightSource;

/// The open checkpoint: metadata parsed, tensors not yet read.
pub struct CheckpointDir {
    pub dir: PathBuf,
    pub arch: Arch,
    pub image_norm: ImageNorm,
    pub stats: StatsFile,
    pub stats_file: PathBuf,
    pub tokenizer: PromptTokenizer,
    st: SafetensorsDir,
    head: TorchPt,
    proprio: TorchPt,
}

/// The `<prefix>--<step>_checkpoint.pt` file with the highest step.
fn find_pt(dir: &Path, prefix: &str) -> Result<PathBuf, LoadError> {
    let rd = std::fs::read_dir(dir).map_err(|e| LoadError::Io {
        file: dir.to_path_buf(),
        what: "checkpoint directory",
        message: e.to_string(),
    })?;
    let mut best: Option<(u64, PathBuf)> = None;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix(&format!("{prefix}--")) else {
            continue;
        };
        let Some(step) = rest.strip_suffix("_checkpoint.pt") else {
            continue;
        };
        let step: u64 = step.parse().unwrap_or(0);
        if best.as_ref().is_none_or(|(s, _)| step >= *s) {
            best = Some((step, e.path()));
        }
    }
    best.map(|b| b.1).ok_or_else(|| LoadError::Io {
        file: dir.join(format!("{prefix}--*_checkpoint.pt")),
        what: "PyTorch side file",
        message: "no such file".into(),
    })
}

/// Number of `<prefix>.<N>.` blocks among `keys` (max N + 1).
fn count_blocks<'a>(keys: impl Iterator<Item = &'a str>, prefix: &str) -> usize {
    let p = format!("{prefix}.");
    let idx: BTreeSet<usize> = keys
        .filter_map(|k| k.strip_prefix(&p))
        .filter_map(|r| r.split('.').next())
        .filter_map(|n| n.parse().ok())
        .collect();
    idx.iter().next_back().map_or(0, |m| m + 1)
}

fn shape_of(pt: &TorchPt, key: &str) -> Result<Vec<usize>, LoadError> {
    pt.shape(key)
        .map(|s| s.to_vec())
        .ok_or_else(|| LoadError::MissingTensor { file: pt.path().to_path_buf(), key: key.to_string() })
}

fn dims2(file: &Path, key: &str, s: &[usize]) -> Result<(usize, usize), LoadError> {
    match s {
        [a, b] => Ok((*a, *b)),
        _ => {
            Err(LoadError::Shape { file: file.to_path_buf(), key: key.into(), expected: vec![0, 0], found: s.to_vec() })
        }
    }
}

impl CheckpointDir {
    pub fn open(dir: &Path) -> Result<CheckpointDir, LoadError> {
        let cfg_path = dir.join("config.json");
        let cfg: OpenVlaConfig = read_json(&cfg_path, "config.json")?;
        let [dspec, sspec] = cfg.backbones(&cfg_path)?;
        let pp_path = dir.join("preprocessor_config.json");
        let image_norm = read_json::<PreprocessorConfig>(&pp_path, "preprocessor_config.json")?.image_norm(&pp_path)?;

        let st = SafetensorsDir::open(dir)?;
        let keys = || st.entries().keys().map(String::as_str);
        let vit = |spec: super::config::BackboneSpec| {
            let mut v = VitArch { spec, depth: 0, has_attn_pool: false, has_final_norm: false };
            let p = v.prefix().to_string();
            v.depth = count_blocks(keys(), &format!("{p}.blocks"));
            v.has_attn_pool = st.entries().contains_key(&format!("{p}.attn_pool.latent"));
            v.has_final_norm = st.entries().contains_key(&format!("{p}.norm.weight"));
            v
        };
        let (dino, siglip) = (vit(dspec), vit(sspec));
        for v in [&dino, &siglip] {
            if v.depth < 2 {
                return Err(LoadError::Inconsistent {
                    message: format!(
                        "{} has {} blocks; the tap after block depth-2 needs at least 2",
                        v.prefix(),
                        v.depth
                    ),
                });
            }
        }
        let fc1 = "projector.fc1.weight";
        let projector_mid = match st.entries().get(fc1) {
            Some(e) => dims2(&st.file_of(fc1), fc1, &e.shape)?.0,
            None => return Err(LoadError::MissingTensor { file: st.file_of(fc1), key: fc1.into() }),
        };
        let t = &cfg.text_config;
        if t.hidden_act != "silu" || t.rope_scaling.is_some() {
            return Err(LoadError::Config {
                file: cfg_path,
                message: format!(
                    "text_config: hidden_act `{}` / rope_scaling {:?} not supported (silu, none)",
                    t.hidden_act, t.rope_scaling
                ),
            });
        }
        let llm = LlmArch {
            hidden: t.hidden_size,
            layers: count_blocks(keys(), "language_model.model.layers"),
            heads: t.num_attention_heads,
            kv_heads: t.num_key_value_heads.unwrap_or(t.num_attention_heads),
            intermediate: t.intermediate_size,
            vocab: t.vocab_size,
            rms_eps: t.rms_norm_eps as f32,
            rope_theta: t.rope_theta as f32,
            bos_id: t.bos_token_id,
            eos_id: t.eos_token_id,
            has_lm_head: st.entries().contains_key("language_model.lm_head.weight"),
        };
        if llm.layers != t.num_hidden_layers {
            return Err(LoadError::Inconsistent {
                message: format!(
                    "config.json says {} LLM layers, the weights hold {}",
                    t.num_hidden_layers, llm.layers
                ),
            });
        }
        if llm.heads == 0
            || !llm.hidden.is_multiple_of(llm.heads)
            || llm.kv_heads == 0
            || !llm.heads.is_multiple_of(llm.kv_heads)
        {
            return Err(LoadError::Config {
                file: cfg_path,
                message: "text_config heads do not divide hidden_size".into(),
            });
        }

        let head = TorchPt::open(&find_pt(dir, "action_head")?)?;
        let proprio = TorchPt::open(&find_pt(dir, "proprio_projector")?)?;
        let (hp, pp) = (head.path().to_path_buf(), proprio.path().to_path_buf());
        let (action_dim, head_hidden) = dims2(&hp, "model.fc2.weight", &shape_of(&head, "model.fc2.weight")?)?;
        let (_, head_in) = dims2(&hp, "model.fc1.weight", &shape_of(&head, "model.fc1.weight")?)?;
        if llm.hidden == 0 || head_in % llm.hidden != 0 || head_in / llm.hidden != action_dim {
            return Err(LoadError::Inconsistent {
                message: format!(
                    "{}: fc1 input {head_in} is not action_dim {action_dim} × LLM hidden {}",
                    hp.display(),
                    llm.hidden
                ),
            });
        }
        let blocks = count_blocks(head.shapes().map(|(k, _)| k), "model.mlp_resnet_blocks");
        let (_, proprio_dim) = dims2(&pp, "fc1.weight", &shape_of(&proprio, "fc1.weight")?)?;
        let arch = Arch {
            dino,
            siglip,
            projector_mid,
            llm,
            head: HeadArch { action_dim, hidden: head_hidden, blocks, input_rows: action_dim },
            proprio_dim,
        };

        let stats_file = dir.join("dataset_statistics.json");
        let stats: StatsFile = read_json(&stats_file, "dataset_statistics.json")?;
        let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), arch.llm.bos_id, arch.llm.eos_id)?;
        Ok(CheckpointDir { dir: dir.to_path_buf(), arch, image_norm, stats, stats_file, tokenizer, st, head, proprio })
    }

    /// Bytes of the tensors the forward will read (for progress).
    pub fn safetensors_bytes(&self) -> u64 {
        self.st.bytes_of(self.st.entries().keys().map(String::as_str))
    }
}

impl WeightSource for CheckpointDir {
    fn take(&mut self, file: FileKind, name: &str, shape: &[usize]) -> Result<Vec<bf16>, LoadError> {
        match file {
            FileKind::Vla => self.st.take(name, shape),
            FileKind::ActionHead => self.head.take(name, shape),
            FileKind::Proprio => self.proprio.take(name, shape),
        }
    }
}
