//! The action head on CUDA in bf16 as one captured graph per chunk count: what `ActionHead::forward` computes
//! op by op, on the same kernels, GEMM plans and weights, so the actions are the same bits.
//!
//! Why: op by op the head is ≈ 15 tensor-API calls (an allocation and a launch each, two cuBLASLt GEMM calls, the
//! head rows' index upload and gather) for ≈ 0.1 ms of GPU work (fc1's 4096 × 28672 weights); the serve's head
//! stage measured 0.27 ms (H100) to 0.36–0.43 ms (H200), most of it host time with the GPU idle. Here a serve
//! writes the head rows' indices into the workspace, gathers those rows out of the decoder's output (one
//! launch outside the graph: that tensor's address changes every serve) and replays the graph:
//!   x (chunk, A·H) → LayerNorm1 → fc1 + bias → ReLU → per block: h += ReLU(fc(LayerNorm(h)) + bias)
//!   → LayerNorm2 → fc2 + bias → out (chunk, A)
//! then one copy of the chunk·A actions to the host.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use cleangate_kernels::cuda::blas::{Epilogue, GemmShape, GemmTypes};
use cleangate_kernels::cuda::launch::ptr;
use cleangate_kernels::cuda::raw::RawOps;
use cleangate_kernels::cuda_backend::CudaBackend;
use cleangate_kernels::{DType, Device, KernelError, StreamRole, Tensor};
use parking_lot::Mutex;

use super::error::InferError;
use super::gpu_graph::{Buf, Graph};
use super::head::ActionHead;
use super::weights::{LayerNorm, Linear};

/// `CLEANGATE_HEAD_GRAPH=0` runs the head op by op on CUDA too (a benchmark switch: the same bits, for A/B runs
/// of the head stage in one binary).
pub fn head_graph_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("CLEANGATE_HEAD_GRAPH").map_or(true, |v| v != "0"))
}

/// The head's buffers for one chunk count (m = chunk·A head rows of H; `hidden` the head's width).
struct Workspace {
    chunk: usize,
    idx: Buf, // m i32: the head rows' row indices in the decoder output
    x: Buf,   // m × H = (chunk, A·H) bf16: the gathered rows
    xn: Buf,  // (chunk, A·H): LayerNorm1(x)
    h: Buf,   // (chunk, hidden): the residual stream
    t: Buf,   // (chunk, hidden): a norm's output
    u: Buf,   // (chunk, hidden): a block's ReLU(fc(·))
    out: Buf, // (chunk, A): normalised actions
}

struct Runner {
    ws: Workspace,
    graph: Option<Graph>,
}

/// The graph-captured action head of one loaded policy (bf16 on CUDA, serve stream).
pub struct HeadGraphs {
    backend: Arc<CudaBackend>,
    runner: Mutex<Option<Runner>>,
    captures: AtomicUsize,
}

impl HeadGraphs {
    pub fn new(backend: Arc<CudaBackend>) -> HeadGraphs {
        HeadGraphs { backend, runner: Mutex::new(None), captures: AtomicUsize::new(0) }
    }

    pub fn captures(&self) -> usize {
        self.captures.load(Ordering::Relaxed)
    }

    /// Whether the graph computes what `head.forward` does on rows of width `h`: bf16 weights and biases (the
    /// GEMM epilogue reads the bias in D's type), f32 LayerNorm weights, fc1 over A·H columns.
    pub fn supports(head: &ActionHead, h: usize) -> bool {
        let lin_ok = |l: &Linear| l.w.dtype() == DType::Bf16 && l.b.as_ref().is_none_or(|b| b.dtype() == DType::Bf16);
        let norm_ok = |l: &LayerNorm| l.w.dtype() == DType::F32 && l.b.dtype() == DType::F32;
        let wide = head.arch.input_rows * h;
        lin_ok(&head.fc1)
            && lin_ok(&head.fc2)
            && norm_ok(&head.norm1)
            && norm_ok(&head.norm2)
            && head.blocks.iter().all(|b| lin_ok(&b.fc) && norm_ok(&b.norm))
            && head.fc1.w.dims() == [head.arch.hidden, wide]
            && head.fc2.w.dims() == [head.arch.action_dim, head.arch.hidden]
    }

    /// Normalised actions (chunk·A, chunk-major) of the rows `idx` (chunk·A indices into `hidden`, (n, H) bf16
    /// on this backend, written on the serve stream) through `head`.
    pub fn forward(&self, head: &ActionHead, hidden: &Tensor, idx: &[i32]) -> Result<Vec<f32>, InferError> {
        let (n, h) = hidden.dims2("action_head", "rows")?;
        let a = head.arch.input_rows;
        if a == 0 || idx.is_empty() || !idx.len().is_multiple_of(a) {
            return Err(KernelError::Invalid {
                op: "action_head",
                what: format!("{} rows do not split into steps of {a}", idx.len()),
            }
            .into());
        }
        if let Some(&bad) = idx.iter().find(|&&i| i < 0 || i as usize >= n) {
            return Err(KernelError::Invalid { op: "action_head", what: format!("row {bad} of {n}") }.into());
        }
        if hidden.dtype() != DType::Bf16 || !HeadGraphs::supports(head, h) {
            return Err(KernelError::Invalid {
                op: "action_head",
                what: format!("{} rows of {h} for a head the bf16 graph does not cover", hidden.dtype()),
            }
            .into());
        }
        let chunk = idx.len() / a;
        let dev = hidden.device().clone();
        let s = self.backend.stream.clone();
        let mut slot = self.runner.lock();
        if slot.as_ref().is_none_or(|r| r.ws.chunk != chunk) {
            *slot = Some(Runner { ws: Workspace::new(&dev, head, chunk, h)?, graph: None });
        }
        let Some(runner) = slot.as_mut() else {
            return Err(InferError::Plan { message: "head runner missing".into() });
        };
        let ws = &runner.ws;
        ws.idx.write_i32(&s, idx)?;
        let kernels = self.backend.kernels()?;
        let ops = RawOps::new(&kernels, &s, DType::Bf16)?;
        // SAFETY: hidden is (n, h) bf16 on this device; every index is in 0..n (checked); x holds m·h.
        unsafe { ops.gather_rows(ptr(hidden, &s)?, ws.idx.p, ws.x.p, idx.len(), n, h)? };
        if runner.graph.is_none() {
            let g = Graph::capture_after_eager_pass(&s, false, || self.record(head, ws, h))?;
            self.captures.fetch_add(1, Ordering::Relaxed);
            runner.graph = Some(g);
        }
        if let Some(g) = &runner.graph {
            g.launch()?;
        }
        Ok(ws.out.read_bf16(&s, 0, chunk * head.arch.action_dim)?)
    }

    fn record(&self, head: &ActionHead, ws: &Workspace, h: usize) -> Result<(), KernelError> {
        let s = self.backend.stream.clone();
        let kernels = self.backend.kernels()?;
        let blas = self.backend.blas(StreamRole::Serve)?;
        // The first launch opens the capture; every later one of ours follows a kernel (PDL, `cuda::pdl`).
        let first = RawOps::new(&kernels, &s, DType::Bf16)?;
        let ops = first.with_pdl(self.backend.pdl(cleangate_kernels::cuda::pdl::PdlStage::Head));
        let rows = ws.chunk;
        let wide = head.arch.input_rows * h;
        let hid = head.arch.hidden;
        let norm = |o: &RawOps<'_>, x: u64, l: &LayerNorm, y: u64, cols: usize| -> Result<(), KernelError> {
            // SAFETY: x and y hold rows·cols bf16 (workspace ranges); w and b are (cols) f32 weights.
            unsafe { o.layernorm(x, ptr(&l.w, &s)?, ptr(&l.b, &s)?, y, rows, cols, l.eps) }
        };
        let lin = |x: u64, l: &Linear, y: u64| -> Result<(), KernelError> {
            let (n, k) = l.w.dims2("head graph", "weight")?;
            let (epi, b) = match &l.b {
                Some(b) => (Epilogue::Bias, ptr(b, &s)?),
                None => (Epilogue::None, 0),
            };
            // SAFETY: x holds rows·k bf16, W is (n, k) bf16, the bias n bf16, y holds rows·n (workspace ranges).
            unsafe { blas.linear_raw(GemmTypes::Bf16, GemmShape { t: rows, k, n }, epi, x, ptr(&l.w, &s)?, b, y) }
        };
        norm(&first, ws.x.p, &head.norm1, ws.xn.p, wide)?;
        lin(ws.xn.p, &head.fc1, ws.h.p)?;
        // SAFETY (relu, add): h, u hold rows·hid bf16.
        unsafe { ops.relu(ws.h.p, rows * hid)? };
        for b in &head.blocks {
            norm(&ops, ws.h.p, &b.norm, ws.t.p, hid)?;
            lin(ws.t.p, &b.fc, ws.u.p)?;
            unsafe {
                ops.relu(ws.u.p, rows * hid)?;
                ops.add_inplace(ws.h.p, ws.u.p, rows * hid)?;
            }
        }
        norm(&ops, ws.h.p, &head.norm2, ws.t.p, hid)?;
        lin(ws.t.p, &head.fc2, ws.out.p)
    }
}

impl Workspace {
    fn new(dev: &Device, head: &ActionHead, chunk: usize, h: usize) -> Result<Workspace, KernelError> {
        let role = StreamRole::Serve;
        let bf = |n: usize| Buf::new(dev, role, DType::Bf16, n);
        let (a, hid) = (head.arch.input_rows, head.arch.hidden);
        Ok(Workspace {
            chunk,
            idx: Buf::new(dev, role, DType::I32, chunk * a)?,
            x: bf(chunk * a * h)?,
            xn: bf(chunk * a * h)?,
            h: bf(chunk * hid)?,
            t: bf(chunk * hid)?,
            u: bf(chunk * hid)?,
            out: bf(chunk * head.arch.action_dim)?,
        })
    }
}
