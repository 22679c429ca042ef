//! The OpenVLA-OFT policy on the CPU reference or a CUDA device (`LoadOptions::device`): checkpoint loading (config, sharded safetensors, PyTorch
//! `.pt` side files, statistics, tokenizer), synthetic presets, and the forward in stages
//! (`embed` → `llm` → `head`). Spec: ../shared/reference/openvla_oft.md; layout: DESIGN §3.
//!
//! The serving API is `OftPolicy::{load, info, infer}` with the types below.

pub mod ablate;
pub mod arch;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod gpu_graph;
pub mod gpu_head;
pub mod gpu_kv_stage;
pub mod gpu_llm;
pub mod gpu_llm_gemms;
pub mod gpu_vision;
pub mod gpu_vit_pair;
pub mod head;
pub mod kv_base;
pub mod layout;
pub mod llama;
pub mod normalize;
pub mod ops;
pub mod pickle;
pub mod policy;
pub mod preprocess;
pub mod projector;
pub mod safetensors_dir;
pub mod stage_clock;
pub mod synthetic;
pub mod tokenizer;
pub mod torch_pt;
pub mod upload_trace;
pub mod vit;
pub mod weights;

use std::path::PathBuf;
use std::time::Duration;

use cleangate_kernels::{DType, Device};

pub use arch::{count_params, Arch, ParamCounts};
pub use error::{InferError, LoadError};
pub use kv_base::{KvBase, KvRows, LayerKv};
pub use layout::TokenLayout;
pub use llama::{LlmOutput, LlmPlan, SkipPlan};
pub use policy::{Embeddings, OftPolicy, PolicyInfo};
pub use weights::{LoadPhase, LoadProgress, WeightDType};

/// Where a policy comes from: a checkpoint directory or a `synthetic:NAME` preset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    Dir(PathBuf),
    Synthetic(String),
}

impl ModelSource {
    /// `"synthetic:NAME"` → `Synthetic(NAME)`; anything else is a directory path.
    pub fn parse(s: &str) -> ModelSource {
        match s.strip_prefix("synthetic:") {
            Some(name) => ModelSource::Synthetic(name.to_string()),
            None => ModelSource::Dir(PathBuf::from(s)),
        }
    }
}

impl std::fmt::Display for ModelSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelSource::Dir(p) => write!(f, "{}", p.display()),
            ModelSource::Synthetic(n) => write!(f, "synthetic:{n}"),
        }
    }
}

/// How to load.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// How weight matrices are kept on the CPU.
    pub dtype: WeightDType,
    /// Where the forward runs: the CPU reference (default) or a CUDA device. Weights are uploaded once, at
    /// load.
    pub device: Device,
    /// The activation dtype on CUDA: bf16 (default; bf16 weight matrices and GEMMs with f32 accumulation)
    /// or f32 (f32 weights, true f32 GEMMs, no TF32). The CPU reference always computes in f32.
    pub cuda_dtype: DType,
    /// The 0.9-area centre crop; None = the checkpoint default (on for OFT checkpoints).
    pub center_crop: Option<bool>,
    /// Dataset statistics key; None = the only one (several → error).
    pub unnorm_key: Option<String>,
    /// Chunk length; None = from the key's platform (libero 8, aloha 25, bridge 5).
    pub chunk_len: Option<usize>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            dtype: WeightDType::Bf16,
            device: Device::Cpu,
            cuda_dtype: DType::Bf16,
            center_crop: None,
            unnorm_key: None,
            chunk_len: None,
        }
    }
}

/// One camera view: HWC RGB u8, `height·width·3` bytes, read in place.
#[derive(Debug, Clone, Copy)]
pub struct ViewRef<'a> {
    pub height: usize,
    pub width: usize,
    pub data: &'a [u8],
}

/// One query: views (primary first, then wrist), raw proprio, the instruction.
#[derive(Debug, Clone, Copy)]
pub struct PolicyInput<'a> {
    pub views: &'a [ViewRef<'a>],
    pub proprio: &'a [f32],
    pub instruction: &'a str,
}

/// Per-stage wall time of one query.
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimings {
    /// The camera views' copy to the device: from the serve's start until the vision stage can begin (on a GPU,
    /// the GPU time the serve stream waits for the host's checks and the copy; 0 where the views are read in
    /// place).
    pub upload: Duration,
    /// Preprocessing, vision encoders, projectors, embeddings.
    pub vision: Duration,
    /// The decoder.
    pub llm: Duration,
    /// Action head and un-normalisation.
    pub head: Duration,
}

/// One query's result.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// chunk·dim, chunk-major, un-normalised.
    pub actions: Vec<f32>,
    /// chunk·dim, as the head produced them.
    pub normalized_actions: Vec<f32>,
    /// BOS, prompt tokens, "▁" (1 + N ids).
    pub input_ids: Vec<i32>,
    /// N.
    pub prompt_tokens: usize,
    pub timings: StageTimings,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn _assert_send_sync<T: Send + Sync>() {}

    #[test]
    fn policy_is_send_sync() {
        _assert_send_sync::<OftPolicy>();
    }

    #[test]
    fn source_parse() {
        assert_eq!(ModelSource::parse("synthetic:oft-tiny"), ModelSource::Synthetic("oft-tiny".into()));
        assert_eq!(ModelSource::parse("/a/b"), ModelSource::Dir("/a/b".into()));
    }
}
