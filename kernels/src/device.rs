//! The `Device` a tensor lives on: the CPU reference or one CUDA GPU.
//!
//! Probing CUDA never panics or aborts: cudarc's lazy loader panics when `libcuda.so` is missing, so we check
//! `is_culib_present()` first and wrap the first real driver call in `catch_unwind` with a silent panic hook
//! (../shared/reference/cudarc.md §2).

use std::sync::Arc;

use crate::cuda_backend::CudaBackend;
use crate::error::{KernelError, Result};

/// Where tensors live and ops run.
#[derive(Clone)]
pub enum Device {
    /// The CPU reference: plain loops, threads over rows.
    Cpu,
    /// One CUDA GPU with its streams, modules and BLAS handles.
    Cuda(Arc<CudaBackend>),
}

impl std::fmt::Debug for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

impl PartialEq for Device {
    fn eq(&self, other: &Self) -> bool {
        match (self, other) {
            (Device::Cpu, Device::Cpu) => true,
            (Device::Cuda(a), Device::Cuda(b)) => Arc::ptr_eq(a, b),
            _ => false,
        }
    }
}

/// What `--device` asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceRequest {
    /// CUDA when a GPU is usable, else the CPU (the caller prints the reason).
    Auto,
    Cpu,
    Cuda,
}

impl std::str::FromStr for DeviceRequest {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(DeviceRequest::Auto),
            "cpu" => Ok(DeviceRequest::Cpu),
            "cuda" | "gpu" => Ok(DeviceRequest::Cuda),
            other => Err(format!("unknown device `{other}`: use auto, cpu or cuda")),
        }
    }
}

/// The device that was opened, and if `auto` fell back to the CPU, why.
pub struct Opened {
    pub device: Device,
    pub fallback_reason: Option<String>,
}

impl Device {
    /// Opens CUDA device `ordinal`. Returns `CudaUnavailable` with the reason when there is no driver, no GPU,
    /// or the driver failed; never panics.
    pub fn cuda(ordinal: usize) -> Result<Device> {
        Ok(Device::Cuda(Arc::new(CudaBackend::open(ordinal)?)))
    }

    /// Resolves a `--device` request. `Cuda` fails if CUDA is unusable; `Auto` falls back to the CPU and says why.
    pub fn open(request: DeviceRequest) -> Result<Opened> {
        match request {
            DeviceRequest::Cpu => Ok(Opened { device: Device::Cpu, fallback_reason: None }),
            DeviceRequest::Cuda => Ok(Opened { device: Device::cuda(0)?, fallback_reason: None }),
            DeviceRequest::Auto => match Device::cuda(0) {
                Ok(device) => Ok(Opened { device, fallback_reason: None }),
                Err(e) => Ok(Opened { device: Device::Cpu, fallback_reason: Some(e.to_string()) }),
            },
        }
    }

    pub fn is_cpu(&self) -> bool {
        matches!(self, Device::Cpu)
    }

    pub fn is_cuda(&self) -> bool {
        matches!(self, Device::Cuda(_))
    }

    /// A human-readable name: `cpu` or `cuda:0 (NVIDIA H100 80GB HBM3, sm_90)`.
    pub fn name(&self) -> String {
        match self {
            Device::Cpu => "cpu".to_string(),
            Device::Cuda(b) => b.describe(),
        }
    }

    /// Waits until all work queued on this device's streams is done (no-op on the CPU).
    pub fn synchronize(&self) -> Result<()> {
        match self {
            Device::Cpu => Ok(()),
            Device::Cuda(b) => b.synchronize(),
        }
    }

    /// A mark of the work queued on the stream of `role` so far (`None` on the CPU, where work is done when
    /// the call returns).
    pub fn mark(&self, role: crate::StreamRole) -> Result<Option<crate::cuda_backend::StreamMark>> {
        match self {
            Device::Cpu => Ok(None),
            Device::Cuda(b) => b.mark(role).map(Some),
        }
    }

    /// A timing mark on the stream of `role` (`CudaBackend::timing_mark`; `None` on the CPU, whose host clock
    /// is the stage clock).
    pub fn timing_mark(&self, role: crate::StreamRole) -> Result<Option<crate::cuda_backend::StreamMark>> {
        match self {
            Device::Cpu => Ok(None),
            Device::Cuda(b) => b.timing_mark(role).map(Some),
        }
    }

    /// Marks a serve in progress while the guard lives (`None` on the CPU, which has no refresh stream).
    pub fn serve_guard(&self) -> Option<crate::serve_activity::ServeGuard> {
        match self {
            Device::Cpu => None,
            Device::Cuda(b) => Some(b.serving.guard()),
        }
    }

    pub fn cuda_backend(&self, op: &'static str) -> Result<&Arc<CudaBackend>> {
        match self {
            Device::Cuda(b) => Ok(b),
            Device::Cpu => Err(KernelError::Unsupported { op, device: "cpu".into() }),
        }
    }
}
