//! What the graph-captured CUDA forwards (`gpu_llm`, `gpu_vision`) share: device buffers with a fixed address
//! (`Buf`), stream-ordered copies into and out of them, and CUDA-graph capture (`Graph`).
//!
//! Why graphs: the bf16 OFT-7B forward is ~700 kernel launches and GEMMs; launched one by one from the host
//! the GPU idles between them (DESIGN §10). A forward is captured once per shape (the graph key) into a graph
//! whose nodes bake in the buffers' addresses; a replay is one launch. Everything that changes between serves
//! (row positions, kept indices, token ids, the KV base) is written into the buffers before the replay, so a
//! changing gate never forces a new capture.

use std::sync::Arc;

use cleangate_kernels::cuda::launch::{drv, ptr};
use cleangate_kernels::{DType, Device, KernelError, StreamRole, Tensor};
use cudarc::driver::sys::{CUgraphInstantiate_flags, CUstreamCaptureMode};
use cudarc::driver::{result, CudaGraph, CudaStream};

/// A device buffer owned by a forward's workspace, with its address cached (it never moves).
pub struct Buf {
    _t: Tensor,
    pub p: u64,
    pub elems: usize,
    pub dtype: DType,
}

impl Buf {
    /// `elems` zeroed elements of `dtype` on `dev`, allocated on the stream of `role`.
    pub fn new(dev: &Device, role: StreamRole, dtype: DType, elems: usize) -> Result<Buf, KernelError> {
        let t = Tensor::zeros_on(&[elems.max(1)], dtype, dev, role)?;
        let b = dev.cuda_backend("workspace")?;
        let p = ptr(&t, b.stream_of(role))?;
        Ok(Buf { _t: t, p, elems, dtype })
    }

    /// The address of element `i`.
    pub fn at(&self, i: usize) -> u64 {
        debug_assert!(i <= self.elems);
        self.p + (i * self.dtype.size_bytes()) as u64
    }

    /// Copies `v` (i32) to the start of the buffer, queued on `s` (the host slice is staged before return).
    pub fn write_i32(&self, s: &CudaStream, v: &[i32]) -> Result<(), KernelError> {
        if v.len() > self.elems || self.dtype != DType::I32 {
            return Err(KernelError::Invalid {
                op: "workspace",
                what: format!("{} i32 into a buffer of {} {}", v.len(), self.elems, self.dtype),
            });
        }
        if v.is_empty() {
            return Ok(());
        }
        // SAFETY: the buffer holds ≥ v.len() i32 (checked); a pageable source is staged before the call returns.
        unsafe { result::memcpy_htod_async(self.p, v, s.cu_stream()) }.map_err(drv("cuMemcpyHtoDAsync"))
    }

    /// Copies `v` (raw element bits of the buffer's dtype) to element offset `at`.
    pub fn write_bits<T: Copy>(&self, s: &CudaStream, at: usize, v: &[T]) -> Result<(), KernelError> {
        if std::mem::size_of_val(v) + at * self.dtype.size_bytes() > self.elems * self.dtype.size_bytes() {
            return Err(KernelError::Invalid { op: "workspace", what: "write past the end of a buffer".into() });
        }
        if v.is_empty() {
            return Ok(());
        }
        // SAFETY: bounds checked above; a pageable source is staged before the call returns.
        unsafe { result::memcpy_htod_async(self.at(at), v, s.cu_stream()) }.map_err(drv("cuMemcpyHtoDAsync"))
    }

    /// Reads `n` f32 from element offset `at` (waits for the stream).
    pub fn read_f32(&self, s: &CudaStream, at: usize, n: usize) -> Result<Vec<f32>, KernelError> {
        self.read_elems(s, DType::F32, at, n, 0.0f32)
    }

    /// Reads `n` bf16 from element offset `at` as f32 (exact; waits for the stream).
    pub fn read_bf16(&self, s: &CudaStream, at: usize, n: usize) -> Result<Vec<f32>, KernelError> {
        Ok(self.read_elems(s, DType::Bf16, at, n, half::bf16::ZERO)?.into_iter().map(f32::from).collect())
    }

    /// `n` elements of the buffer's dtype (`want`, whose host type is T) from offset `at`, after the stream.
    fn read_elems<T: Copy>(
        &self,
        s: &CudaStream,
        want: DType,
        at: usize,
        n: usize,
        zero: T,
    ) -> Result<Vec<T>, KernelError> {
        if self.dtype != want || at + n > self.elems {
            return Err(KernelError::Invalid { op: "workspace", what: "read past the end of a buffer".into() });
        }
        let mut out = vec![zero; n];
        if n > 0 {
            // SAFETY: bounds and dtype checked (T is `want`'s host type); the stream is synchronised before
            // `out` is read.
            unsafe { result::memcpy_dtoh_async(&mut out, self.at(at), s.cu_stream()) }
                .map_err(drv("cuMemcpyDtoHAsync"))?;
        }
        s.synchronize().map_err(drv("stream synchronize"))?;
        Ok(out)
    }
}

/// Device-to-device copy of `bytes` bytes, queued on `s`.
///
/// # Safety
/// Both ranges must be live device memory of the stream's context, not overlapping.
pub unsafe fn copy_d2d(s: &CudaStream, dst: u64, src: u64, bytes: usize) -> Result<(), KernelError> {
    if bytes == 0 {
        return Ok(());
    }
    result::memcpy_dtod_async(dst, src, bytes, s.cu_stream()).map_err(drv("cuMemcpyDtoDAsync"))
}

/// A new tensor (rows, cols) of `dtype` holding a copy of `src` (rows·cols elements), allocated on `role`'s
/// stream and written there.
pub fn tensor_from(
    dev: &Device,
    role: StreamRole,
    dtype: DType,
    src: u64,
    rows: usize,
    cols: usize,
) -> Result<Tensor, KernelError> {
    // SAFETY: the copy below, queued on the same stream, writes all rows·cols elements before anything can read
    // them (no zero fill: one memset kernel less per output on the serve path).
    let t = unsafe { Tensor::uninit_on(&[rows, cols], dtype, dev, role)? };
    let b = dev.cuda_backend("workspace")?;
    let s = b.stream_of(role);
    // SAFETY: t was just allocated with rows·cols elements; src is a workspace range of that size.
    unsafe { copy_d2d(s, ptr(&t, s)?, src, rows * cols * dtype.size_bytes())? };
    Ok(t)
}

/// One instantiated CUDA graph.
pub struct Graph(CudaGraph);

// SAFETY: a CUgraphExec may be launched from any thread with the context current (cudarc binds it in
// `launch`); the forwards only touch a Graph under their runner's Mutex, never from two threads at once.
unsafe impl Send for Graph {}

impl Graph {
    /// Captures the work `record` queues on `s` (thread-local capture mode, so other threads' CUDA calls are
    /// unaffected) and instantiates it. A failing `record` ends the capture before returning its error.
    /// `node_priority`: each kernel runs at the priority of the stream it was captured on (a forked graph whose
    /// branches' streams differ: `StreamPriorities::node_priority`), not at the launch stream's.
    pub fn capture(
        s: &Arc<CudaStream>,
        node_priority: bool,
        record: impl FnOnce() -> Result<(), KernelError>,
    ) -> Result<Graph, KernelError> {
        s.begin_capture(CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL)
            .map_err(drv("cuStreamBeginCapture"))?;
        let recorded = record();
        let flags = if node_priority {
            CUgraphInstantiate_flags::CUDA_GRAPH_INSTANTIATE_FLAG_USE_NODE_PRIORITY
        } else {
            CUgraphInstantiate_flags(0)
        };
        let ended = s.end_capture(flags);
        recorded?;
        match ended.map_err(drv("cuStreamEndCapture / cuGraphInstantiate"))? {
            Some(g) => {
                g.upload().map_err(drv("cuGraphUpload"))?;
                Ok(Graph(g))
            }
            None => Err(KernelError::Cuda { during: "cuStreamEndCapture", message: "no graph was captured".into() }),
        }
    }

    /// `record` once eagerly (it creates the GEMM plans of the shape outside any capture, and leaves the
    /// workspace as a replay would), a synchronisation, then `capture` of a second call.
    pub fn capture_after_eager_pass(
        s: &Arc<CudaStream>,
        node_priority: bool,
        record: impl Fn() -> Result<(), KernelError>,
    ) -> Result<Graph, KernelError> {
        record()?;
        s.synchronize().map_err(drv("stream synchronize"))?;
        Graph::capture(s, node_priority, record)
    }

    /// Replays the graph on its capturing stream.
    pub fn launch(&self) -> Result<(), KernelError> {
        self.0.launch().map_err(drv("cuGraphLaunch"))
    }
}
