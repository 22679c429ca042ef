//! The VLA-Pruner gate's candidate rows: the projector outputs of its candidate patches (≤ 2k of the span), as f32
//! rows on the host, which is all its diversity filter reads.
//!
//! `candidate_rows` gathers them on the embeddings' stream and waits. `start_candidate_rows` is for the deferred
//! serve (`serve::serve_pruner_deferred`). On CUDA (unless `CLEANGATE_PRUNER_SIDE_ROWS=0`) it queues the index upload,
//! the gather and the copy on the backend's `side` stream, behind everything queued on the serve stream so far
//! (the embedding stage). The decoder's first layers then go onto the serve stream before the rows are back,
//! instead of after a device-to-host round trip. Why: vp+refresh's LLM stage measured 8.86 ms against 8.49 for
//! deletion from the same layer with the attention gate (H200, session 14), and its first graph was queued only
//! once these rows had come back. The rows are the same bits either way (the same gather kernel over the same
//! tensor). Measured (H200, session 15; tests/skip_mechanisms.rs passed both ways): vp+refresh's LLM stage 8.89 →
//! 8.53 ms and its serve p50 12.15 → 11.80 (two processes each way, alternating); the default since.

use std::sync::Arc;

use cleangate_kernels::cuda::launch::ptr;
use cleangate_kernels::cuda::raw::RawOps;
use cleangate_kernels::cuda_backend::CudaBackend;
use cleangate_kernels::gather::gather_rows;
use cleangate_kernels::{DType, Device, KernelError, StreamRole, Tensor};

use crate::model::gpu_graph::Buf;
use crate::model::policy::Embeddings;

use super::SkipSpan;

/// Whether the deferred VLA-Pruner serve fetches its rows on the side stream: yes unless
/// `CLEANGATE_PRUNER_SIDE_ROWS=0` (the A/B switch: the rows then come back on the serve stream first).
pub fn side_rows_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("CLEANGATE_PRUNER_SIDE_ROWS").map_or(true, |v| v != "0"))
}

/// The rows of `cands` (indices into the span) in the projector output `emb.projector_out` (visual rows, H).
fn row_indices(emb: &Embeddings, span: SkipSpan, cands: &[usize]) -> Result<(Vec<i32>, usize, usize), KernelError> {
    let (n, h) = emb.projector_out.dims2("candidate_rows", "projector_out")?;
    let s0 = span.first.checked_sub(emb.layout.visual().start).ok_or_else(|| KernelError::Invalid {
        op: "candidate_rows",
        what: format!("span starts at {} before the visual rows", span.first),
    })?;
    if let Some(&bad) = cands.iter().find(|&&c| c >= span.len || s0 + c >= n) {
        return Err(KernelError::Invalid {
            op: "candidate_rows",
            what: format!("candidate {bad} outside the span of {} (projector rows {n})", span.len),
        });
    }
    Ok((cands.iter().map(|&c| (s0 + c) as i32).collect(), n, h))
}

/// The projector outputs of the patches `cands` of `span` (indices into S), as f32 rows with their width: a gather
/// on the embeddings' device, then one copy back.
pub fn candidate_rows(emb: &Embeddings, span: SkipSpan, cands: &[usize]) -> Result<(Vec<f32>, usize), KernelError> {
    let (idx, _, h) = row_indices(emb, span, cands)?;
    let idx = Tensor::from_i32(&[idx.len()], idx)?.to_device(emb.projector_out.device())?;
    Ok((gather_rows(&emb.projector_out, &idx)?.to_vec_f32()?, h))
}

/// Candidate rows on their way to the host (`start_candidate_rows`); `wait` returns what `candidate_rows` would.
pub struct PendingRows {
    inner: Pending,
}

enum Pending {
    Ready(Vec<f32>, usize),
    Side(SideGather),
}

/// A gather queued on the side stream: its buffers stay alive (and a drop without `wait` synchronises that stream)
/// until the copy back has run.
struct SideGather {
    backend: Arc<CudaBackend>,
    idx: Buf,
    out: Buf,
    m: usize,
    h: usize,
    waited: bool,
}

impl Drop for SideGather {
    fn drop(&mut self) {
        if !self.waited {
            // The buffers are freed on the serve stream: the side stream's gather and copy must be done first.
            let _ = self.backend.side.synchronize();
        }
    }
}

/// Starts fetching the rows of `cands`. On CUDA with bf16 embeddings (unless `CLEANGATE_PRUNER_SIDE_ROWS=0`), the work
/// is queued on the side stream behind the serve stream's queue, and the call returns without waiting. Otherwise
/// it is `candidate_rows`, done before the call returns.
pub fn start_candidate_rows(emb: &Embeddings, span: SkipSpan, cands: &[usize]) -> Result<PendingRows, KernelError> {
    let t = &emb.projector_out;
    let dev = t.device().clone();
    let b = match &dev {
        Device::Cuda(b) if t.dtype() == DType::Bf16 && side_rows_enabled() => b.clone(),
        _ => {
            let (rows, h) = candidate_rows(emb, span, cands)?;
            return Ok(PendingRows { inner: Pending::Ready(rows, h) });
        }
    };
    let (idx, n, h) = row_indices(emb, span, cands)?;
    let m = idx.len();
    // Allocated (and zeroed) on the serve stream, like the projector output: the mark below covers both.
    let idx_buf = Buf::new(&dev, StreamRole::Serve, DType::I32, m)?;
    let out = Buf::new(&dev, StreamRole::Serve, DType::Bf16, m * h)?;
    let mark = b.mark(StreamRole::Serve)?;
    b.side_wait_mark(&mark)?;
    let side = b.side.clone();
    let gather = SideGather { backend: b.clone(), idx: idx_buf, out, m, h, waited: false };
    gather.idx.write_i32(&side, &idx)?;
    let kernels = b.kernels()?;
    let ops = RawOps::new(&kernels, &side, DType::Bf16)?;
    // SAFETY: projector_out is (n, h) bf16 on this device and outlives the gather (the caller holds `emb` until
    // `wait`, and a drop without it synchronises the side stream); every index is in 0..n (checked); out holds m·h.
    unsafe { ops.gather_rows(ptr(t, &side)?, gather.idx.p, gather.out.p, m, n, h)? };
    Ok(PendingRows { inner: Pending::Side(gather) })
}

impl PendingRows {
    /// The rows (m·H f32, the order of `cands`) and H; waits for the side stream's copy where there is one.
    pub fn wait(self) -> Result<(Vec<f32>, usize), KernelError> {
        match self.inner {
            Pending::Ready(rows, h) => Ok((rows, h)),
            Pending::Side(mut g) => {
                let rows = g.out.read_bf16(&g.backend.side, 0, g.m * g.h)?;
                g.waited = true;
                Ok((rows, g.h))
            }
        }
    }
}
