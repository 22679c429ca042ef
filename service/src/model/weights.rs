//! Building layer weights from a `WeightSource` (a checkpoint directory or a synthetic generator), using the
//! manifest for the expected shapes. Matrices (Linear weights, embeddings, patch kernels) are kept as
//! `WeightDType` (f32 or bf16); vectors (biases, norms, LayerScale, tokens, pos_embed) are always f32.
//! Every source hands out bf16 values: the weights the reference really computes with.

use std::collections::HashMap;

use cleangate_kernels::{matmul::matmul, norm::layernorm, DType, Device, KernelError, Tensor};
use half::bf16;

use super::arch::{FileKind, TensorSpec};
use super::error::LoadError;

/// How weight matrices are kept on the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightDType {
    /// bf16 values widened to f32 (more memory, same numbers).
    F32,
    /// bf16 as stored.
    Bf16,
}

impl std::str::FromStr for WeightDType {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(WeightDType::F32),
            "bf16" => Ok(WeightDType::Bf16),
            o => Err(format!("unknown dtype `{o}`: use f32 or bf16")),
        }
    }
}

/// Load phases reported through the progress callback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoadPhase {
    /// Reading config, statistics, tokenizer and file headers.
    Metadata,
    /// Copying (or generating) tensors; `done`/`total` are bytes.
    Tensors,
    /// Everything is in memory.
    Ready,
}

/// One progress report: `done` of `total` bytes in `phase`, the tensor being read.
#[derive(Debug, Clone)]
pub struct LoadProgress {
    pub phase: LoadPhase,
    pub done: u64,
    pub total: u64,
    pub tensor: String,
}

/// Where tensors come from. `take` returns the bf16 values after checking the shape; `take_into` writes them
/// into `out` (exactly the shape's element count), by default through `take` and one copy.
pub trait WeightSource {
    fn take(&mut self, file: FileKind, name: &str, shape: &[usize]) -> Result<Vec<bf16>, LoadError>;

    fn take_into(&mut self, file: FileKind, name: &str, shape: &[usize], out: &mut [bf16]) -> Result<(), LoadError> {
        let v = self.take(file, name, shape)?;
        check_place(name, v.len(), out)?;
        out.copy_from_slice(&v);
        Ok(())
    }
}

/// `take_into`'s contract: the place holds exactly the tensor's `n` values.
pub(crate) fn check_place(name: &str, n: usize, out: &[bf16]) -> Result<(), LoadError> {
    if n == out.len() {
        return Ok(());
    }
    Err(LoadError::Inconsistent { message: format!("`{name}` has {n} values, its place {}", out.len()) })
}

/// Hands out layer weights, reporting progress in bytes (2 per element).
pub struct Loader<'a> {
    src: &'a mut dyn WeightSource,
    dtype: WeightDType,
    specs: HashMap<String, TensorSpec>,
    done: u64,
    total: u64,
    progress: &'a mut dyn FnMut(LoadProgress),
    /// Where tensors go (uploaded once, as each is read) and the activation dtype there.
    device: Device,
    act: DType,
}

impl<'a> Loader<'a> {
    pub fn new(
        src: &'a mut dyn WeightSource,
        dtype: WeightDType,
        manifest: Vec<TensorSpec>,
        progress: &'a mut dyn FnMut(LoadProgress),
    ) -> Loader<'a> {
        let total = manifest.iter().filter(|t| t.used).map(|t| 2 * t.numel() as u64).sum();
        let specs = manifest.into_iter().map(|t| (t.name.clone(), t)).collect();
        Loader { src, dtype, specs, done: 0, total, progress, device: Device::Cpu, act: DType::F32 }
    }

    /// Puts every tensor on `device` as it is read. On CUDA, matrices are kept in the activation dtype `act`
    /// (bf16: bf16 GEMMs; f32: true f32 GEMMs), `vector`s stay f32 (norm weights, LayerScale: the CUDA norm
    /// and LayerScale kernels take f32 weights with bf16 activations) and `act_vector`s (biases, position
    /// embeddings, prefix tokens: added to activations) are in `act`. On the CPU nothing changes: matrices
    /// as `WeightDType`, vectors f32 (`act` must be f32 there).
    pub fn on_device(mut self, device: &Device, act: DType) -> Loader<'a> {
        self.device = device.clone();
        self.act = if device.is_cuda() { act } else { DType::F32 };
        self
    }

    fn place(&self, t: Tensor, dtype: DType) -> Result<Tensor, LoadError> {
        if self.device.is_cpu() {
            return Ok(t);
        }
        let t = if t.dtype() == dtype { t } else { t.to_dtype(dtype)? };
        Ok(t.to_device(&self.device)?)
    }

    fn spec(&self, name: &str) -> Result<(FileKind, Vec<usize>), LoadError> {
        let spec = self
            .specs
            .get(name)
            .ok_or_else(|| LoadError::Inconsistent { message: format!("tensor `{name}` is not in the manifest") })?;
        Ok((spec.file, spec.shape.clone()))
    }

    fn report(&mut self, name: &str, elements: usize) {
        self.done += 2 * elements as u64;
        (self.progress)(LoadProgress {
            phase: LoadPhase::Tensors,
            done: self.done,
            total: self.total,
            tensor: name.to_string(),
        });
    }

    fn raw(&mut self, name: &str) -> Result<(Vec<bf16>, Vec<usize>), LoadError> {
        let (file, shape) = self.spec(name)?;
        let v = self.src.take(file, name, &shape)?;
        self.report(name, v.len());
        Ok((v, shape))
    }

    /// A matrix, flattened to 2-D as (shape[0], rest): Linear (out, in), embeddings, patch kernels.
    pub fn matrix(&mut self, name: &str) -> Result<Tensor, LoadError> {
        let (v, shape) = self.raw(name)?;
        let rows = shape.first().copied().unwrap_or(1);
        let cols = v.len().checked_div(rows).unwrap_or(0);
        self.place_matrix(rows, cols, v)
    }

    /// A (rows, cols) matrix of bf16 values where matrices live: the activation dtype on CUDA, `WeightDType`
    /// on the CPU.
    fn place_matrix(&self, rows: usize, cols: usize, v: Vec<bf16>) -> Result<Tensor, LoadError> {
        if self.device.is_cuda() {
            let t = Tensor::from_bf16(&[rows, cols], v)?;
            return self.place(t, self.act);
        }
        Ok(match self.dtype {
            WeightDType::Bf16 => Tensor::from_bf16(&[rows, cols], v)?,
            WeightDType::F32 => Tensor::from_f32(&[rows, cols], v.iter().map(|x| x.to_f32()).collect())?,
        })
    }

    /// A vector (any shape flattened to 1-D), f32 (also on CUDA: norm weights, LayerScale gammas).
    pub fn vector(&mut self, name: &str) -> Result<Tensor, LoadError> {
        let (v, _) = self.raw(name)?;
        let t = Tensor::from_f32(&[v.len()], v.iter().map(|x| x.to_f32()).collect())?;
        self.place(t, DType::F32)
    }

    /// A vector that is added to activations (biases, position embeddings, prefix tokens): f32 on the CPU,
    /// the activation dtype on CUDA.
    pub fn act_vector(&mut self, name: &str) -> Result<Tensor, LoadError> {
        let (v, _) = self.raw(name)?;
        let t = Tensor::from_f32(&[v.len()], v.iter().map(|x| x.to_f32()).collect())?;
        self.place(t, self.act)
    }

    /// Where tensors are placed.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The activation dtype tensors are computed in (f32 on the CPU).
    pub fn act_dtype(&self) -> DType {
        self.act
    }

    /// Several (out_i, in) matrices stacked along rows into one (Σ out_i, in) matrix, concatenated on the
    /// host before the one upload: the fused QKV and gate/up projections (one GEMM instead of three or two;
    /// each output column is the same dot product as in the separate GEMMs).
    pub fn stacked_matrix(&mut self, names: &[String]) -> Result<Tensor, LoadError> {
        // Each part is read straight into its rows of one buffer sized from the manifest (appending them
        // copied every part once more, and growing the buffer re-copied the parts already there).
        let mut parts = Vec::with_capacity(names.len());
        let mut cols = None;
        for name in names {
            let (file, shape) = self.spec(name)?;
            let n: usize = shape.iter().product();
            let r = shape.first().copied().unwrap_or(1);
            let c = n.checked_div(r).unwrap_or(0);
            if *cols.get_or_insert(c) != c {
                return Err(LoadError::Inconsistent {
                    message: format!("`{name}` has {c} columns, the matrices stacked with it {}", cols.unwrap_or(0)),
                });
            }
            parts.push((name, file, shape, n, r));
        }
        let total: usize = parts.iter().map(|p| p.3).sum();
        let mut all: Vec<bf16> = bytemuck::zeroed_vec(total);
        let (mut at, mut rows) = (0, 0);
        for (name, file, shape, n, r) in parts {
            self.src.take_into(file, name, &shape, &mut all[at..at + n])?;
            self.report(name, n);
            at += n;
            rows += r;
        }
        self.place_matrix(rows, cols.unwrap_or(0), all)
    }

    pub fn linear(&mut self, name: &str, bias: bool) -> Result<Linear, LoadError> {
        let w = self.matrix(&format!("{name}.weight"))?;
        let b = if bias { Some(self.act_vector(&format!("{name}.bias"))?) } else { None };
        Ok(Linear { w, b })
    }

    pub fn layernorm(&mut self, name: &str, eps: f32) -> Result<LayerNorm, LoadError> {
        Ok(LayerNorm { w: self.vector(&format!("{name}.weight"))?, b: self.vector(&format!("{name}.bias"))?, eps })
    }

    pub fn finish(self) {
        (self.progress)(LoadProgress {
            phase: LoadPhase::Ready,
            done: self.done,
            total: self.total,
            tensor: String::new(),
        });
    }
}

/// `y = x·Wᵀ + b`. w (out, in) f32|bf16, b (out) f32.
pub struct Linear {
    pub w: Tensor,
    pub b: Option<Tensor>,
}

impl Linear {
    /// x (t, in) → (t, out)
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, KernelError> {
        matmul(x, &self.w, self.b.as_ref())
    }
    pub fn out_dim(&self) -> usize {
        self.w.dims()[0]
    }
}

/// PyTorch `nn.LayerNorm` over the last dim.
pub struct LayerNorm {
    pub w: Tensor,
    pub b: Tensor,
    pub eps: f32,
}

impl LayerNorm {
    /// x (t, d) → (t, d)
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, KernelError> {
        layernorm(x, &self.w, &self.b, self.eps)
    }
}
