//! The CUDA decoder's staging of the reuse KV base. The captured graphs read the base from a fixed buffer of
//! the serve workspace (layers × cap.span × kd bf16 for K and for V), because the active and shadow bases move.
//! So a reuse serve copies the base in first: 32 layers × 2 × |S| × 4096 × 2 B = 134 MB for the primary view's
//! 256 columns and 268 MB for both views. That copy runs on the serve stream between the vision stage and the
//! decoder, on the critical path.
//!
//! Two things take it off that path:
//! - The staging buffer remembers which contents it holds (`KvBase::contents_id`), so a serve whose base did not
//!   change copies nothing.
//! - `prestage` issues the copy on a stream of its own when a serve starts, so it runs beside the vision stage
//!   (the default since session 20; `CLEANGATE_PRESTAGE=0` copies on the serve stream). The decoder's replay waits
//!   for it on the GPU.
//!
//! Ordering. `prestage`'s copy waits for everything queued on the serve stream before it: earlier serves that
//! read the buffer, and the dense pass or accumulate scatter that wrote the base. A later write into the buffer
//! on the serve stream, or the buffer's release, waits for the copy (`Staged::settle`).

use std::sync::Arc;

use cleangate_kernels::cuda::launch::{drv, ptr};
use cleangate_kernels::DType;
use cudarc::driver::{CudaEvent, CudaStream};

use super::error::InferError;
use super::gpu_graph::{copy_d2d, Buf};
use super::kv_base::KvBase;

/// What a workspace's staging buffer holds.
pub(super) struct Staged {
    /// `KvBase::contents_id` of the base copied in.
    pub id: u64,
    /// Recorded after the copy when it ran on the prestage stream; None when it ran on the serve stream.
    pub ready: Option<CudaEvent>,
}

impl Staged {
    /// Makes `s` wait (on the GPU) for this copy, if it ran on another stream.
    pub fn settle(&self, s: &CudaStream) -> Result<(), InferError> {
        if let Some(ev) = &self.ready {
            s.wait(ev).map_err(drv("cuStreamWaitEvent"))?;
        }
        Ok(())
    }
}

/// Whether serves stage their KV base on a stream of their own while the vision stage runs (on unless
/// `CLEANGATE_PRESTAGE=0`). Measured on an H100 (session 20, s20a.sh, vc+refresh in rollout, 150 chunks, off and on
/// alternated twice): serve p50 12.86 / 12.83 → 12.63 / 12.62 ms, LLM stage 9.66 → 9.35 (the copy no longer sits
/// between vision and decoder), vision +0.06 (the copy shares the memory pipes with it).
pub fn prestage_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| cleangate_kernels::env_switch::env_switch("CLEANGATE_PRESTAGE", true))
}

/// Queues on `s` the copy of `base` into the staging buffers (`copy_base`) and records it in `staged`: with
/// the event the serve stream must wait for when `s` is not the serve stream (`on_side`). `staged` says
/// nothing while the copy is being queued, should a layer's copy fail half way.
pub(super) fn stage(
    staged: &mut Option<Staged>,
    s: &Arc<CudaStream>,
    bufs: (&Buf, &Buf),
    span_cap: usize,
    kd: usize,
    base: &KvBase,
    on_side: bool,
) -> Result<(), InferError> {
    *staged = None;
    copy_base(s, bufs, span_cap, kd, base)?;
    let ready = match on_side {
        true => Some(s.record_event(None).map_err(drv("cuEventRecord"))?),
        false => None,
    };
    *staged = Some(Staged { id: base.contents_id(), ready });
    Ok(())
}

/// Queues on `s` the copy of every layer of `base` into the staging buffers `(stage_k, stage_v)`, whose layer
/// l starts at l·`span_cap`·`kd` elements. `span_cap` must be ≥ |S|.
fn copy_base(
    s: &Arc<CudaStream>,
    (stage_k, stage_v): (&Buf, &Buf),
    span_cap: usize,
    kd: usize,
    base: &KvBase,
) -> Result<(), InferError> {
    if base.span.len > span_cap {
        return Err(InferError::Plan {
            message: format!("KV base of {} columns for a staging buffer of {span_cap}", base.span.len),
        });
    }
    let lb = base.span.len * kd * 2;
    for (l, lk) in base.layers.iter().enumerate() {
        if lk.k.dtype() != DType::Bf16 || lk.k.len() != base.span.len * kd || lk.v.len() != lk.k.len() {
            return Err(InferError::Plan { message: format!("KV base layer {l} is not bf16 (|S|, kd)") });
        }
        // SAFETY: each base layer holds |S|·kd bf16 (checked); the staging buffers hold layers·span_cap·kd with
        // span_cap ≥ |S| (checked).
        unsafe {
            copy_d2d(s, stage_k.at(l * span_cap * kd), ptr(&lk.k, s)?, lb)?;
            copy_d2d(s, stage_v.at(l * span_cap * kd), ptr(&lk.v, s)?, lb)?;
        }
    }
    Ok(())
}
