//! Errors of the model: `LoadError` (reading a checkpoint or building a synthetic preset) and `InferError`
//! (one query). Every variant names what went wrong: the file, the tensor key, both shapes or dtypes, or
//! the input field. Nothing a file or a caller controls panics.

use std::path::PathBuf;

use cleangate_kernels::KernelError;

/// Loading a policy failed.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// A required file is absent (or unreadable).
    #[error("{file}: cannot read {what}: {message}")]
    Io { file: PathBuf, what: &'static str, message: String },
    /// A JSON file does not parse or lacks a field.
    #[error("{file}: invalid JSON: {message}")]
    Json { file: PathBuf, message: String },
    /// The config is readable but describes something this loader cannot build.
    #[error("{file}: {message}")]
    Config { file: PathBuf, message: String },
    /// `vision_backbone_id` is not a known id and config.json has no `cleangate_vision_backbones`.
    #[error("{file}: unknown vision_backbone_id `{id}` (known: dinosiglip-vit-so-224px; or describe the backbones in `cleangate_vision_backbones`)")]
    UnknownBackbone { file: PathBuf, id: String },
    /// The safetensors index names a shard that is not in the directory.
    #[error("{index}: shard {shard} (holding `{key}`) is missing")]
    MissingShard { index: PathBuf, shard: PathBuf, key: String },
    /// A tensor the forward needs is not in the checkpoint.
    #[error("{file}: tensor `{key}` is missing")]
    MissingTensor { file: PathBuf, key: String },
    /// A tensor has another shape than the config implies.
    #[error("{file}: tensor `{key}` has shape {found:?}, expected {expected:?}")]
    Shape { file: PathBuf, key: String, expected: Vec<usize>, found: Vec<usize> },
    /// A tensor has an element type this loader does not read.
    #[error("{file}: tensor `{key}` has dtype {found}, expected {expected}")]
    DType { file: PathBuf, key: String, expected: &'static str, found: String },
    /// A safetensors shard is corrupt or truncated.
    #[error("{file}: corrupt safetensors file: {message}")]
    Safetensors { file: PathBuf, message: String },
    /// A PyTorch `torch.save` file is corrupt, truncated or uses something this reader does not handle.
    #[error("{file}: cannot read PyTorch checkpoint: {message}")]
    TorchPt { file: PathBuf, message: String },
    /// The requested un-normalisation key is not in the dataset statistics.
    #[error("{file}: un-normalisation key `{key}` not found (available: {available:?})")]
    UnknownStatsKey { file: PathBuf, key: String, available: Vec<String> },
    /// Several datasets are in the statistics and none was chosen.
    #[error("{file}: the statistics hold several datasets {available:?}; choose one with --unnorm-key")]
    AmbiguousStatsKey { file: PathBuf, available: Vec<String> },
    /// The chunk length cannot be read off the un-normalisation key's platform.
    #[error("cannot tell the chunk length from un-normalisation key `{key}` (libero → 8, aloha → 25, bridge → 5); pass chunk_len")]
    ChunkLen { key: String },
    /// The checkpoint's parts disagree with each other (e.g. head width vs LLM width).
    #[error("inconsistent checkpoint: {message}")]
    Inconsistent { message: String },
    /// `tokenizer.json` cannot be used.
    #[error("{file}: tokenizer: {message}")]
    Tokenizer { file: PathBuf, message: String },
    /// `synthetic:NAME` with an unknown NAME.
    #[error("unknown synthetic preset `{0}` (known: oft-7b, oft-tiny)")]
    UnknownPreset(String),
    /// A kernel op failed while building weights.
    #[error(transparent)]
    Kernel(#[from] KernelError),
}

/// One query failed. Bad input is reported with the field it concerns.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error("views: expected {expected} views, got {found}")]
    ViewCount { expected: usize, found: usize },
    #[error("views[{index}]: {message}")]
    View { index: usize, message: String },
    #[error("proprio: expected {expected} values, got {found}")]
    ProprioLen { expected: usize, found: usize },
    #[error("proprio[{index}]: value {value} is not finite")]
    ProprioNonFinite { index: usize, value: f32 },
    #[error("instruction: {message}")]
    Instruction { message: String },
    #[error("plan: {message}")]
    Plan { message: String },
    #[error(transparent)]
    Kernel(#[from] KernelError),
}
