//! The CUDA side of a `Device`: context, the serve stream, and the safe probe that opens it.
//!
//! Event tracking is turned off right after the context is created (graph capture needs it off; we order
//! streams with explicit events: ../shared/reference/cudarc.md §4).

use std::panic::{self, AssertUnwindSafe};
use std::sync::Arc;

use cudarc::driver::{CudaContext, CudaStream};

use crate::error::{KernelError, Result};

/// One opened CUDA GPU.
pub struct CudaBackend {
    pub ctx: Arc<CudaContext>,
    /// The stream ops run on unless a caller passes another one.
    pub stream: Arc<CudaStream>,
    pub ordinal: usize,
    pub name: String,
    /// Compute capability, (9, 0) on H100.
    pub cc: (i32, i32),
}

/// Runs `f` with the default panic hook swapped for a silent one, so a cudarc loader panic does not print.
fn quietly<T>(f: impl FnOnce() -> T) -> std::thread::Result<T> {
    let hook = panic::take_hook();
    panic::set_hook(Box::new(|_| {}));
    let r = panic::catch_unwind(AssertUnwindSafe(f));
    panic::set_hook(hook);
    r
}

impl CudaBackend {
    /// Opens GPU `ordinal`, or says why not. Never panics, also under `panic = "abort"` when no driver exists.
    pub fn open(ordinal: usize) -> Result<CudaBackend> {
        // SAFETY: is_culib_present only dlopens candidate names and drops the handle.
        if !unsafe { cudarc::driver::sys::is_culib_present() } {
            return Err(KernelError::CudaUnavailable {
                reason: "libcuda.so could not be loaded (no NVIDIA driver on this machine); run with --device cpu"
                    .into(),
            });
        }
        let opened = quietly(|| -> std::result::Result<CudaBackend, String> {
            let ctx = CudaContext::new(ordinal).map_err(|e| format!("CUDA driver error: {e}"))?;
            // SAFETY: called before any stream or buffer exists on this context.
            unsafe { ctx.disable_event_tracking() };
            let name = ctx.name().map_err(|e| format!("cuDeviceGetName: {e}"))?;
            let cc = ctx.compute_capability().map_err(|e| format!("compute capability: {e}"))?;
            let stream = ctx.new_stream().map_err(|e| format!("cuStreamCreate: {e}"))?;
            Ok(CudaBackend { ctx, stream, ordinal, name, cc })
        });
        match opened {
            Ok(Ok(b)) => Ok(b),
            Ok(Err(reason)) => Err(KernelError::CudaUnavailable { reason }),
            Err(_) => Err(KernelError::CudaUnavailable {
                reason: "the CUDA driver library loaded but failed during initialisation (missing symbol?)".into(),
            }),
        }
    }

    pub fn describe(&self) -> String {
        format!("cuda:{} ({}, sm_{}{})", self.ordinal, self.name, self.cc.0, self.cc.1)
    }

    pub fn synchronize(&self) -> Result<()> {
        self.stream.synchronize().map_err(|e| KernelError::Cuda { during: "stream synchronize", message: e.to_string() })
    }
}
