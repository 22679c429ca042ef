//! The CUDA side of a `Device`: context, the serve and refresh streams, the loaded kernels and one cuBLASLt
//! handle per stream, and the safe probe that opens it all.
//!
//! Event tracking is turned off right after the context is created (graph capture needs it off; we order
//! streams with explicit events: ../shared/reference/cudarc.md §4). With it off, the `SyncOnDrop` guards that
//! cudarc returns with raw device pointers do nothing, which the launchers rely on.
//!
//! Streams (DESIGN §6): `stream` is the serve stream, created with the device's greatest priority; `refresh`
//! is the refresh stream, at the least priority. Ops called through the tensor API run on `stream`. `side` is a
//! second stream at the serve priority for independent branches of a serve graph (the two vision backbones):
//! a capture forks onto it and joins back, so a replay runs both branches at once. `CLEANGATE_BRANCH_PRIORITY`
//! puts one of the two a level below the greatest (`stream_priority.rs`).
//! Kernels (NVRTC, disk-cached) and cuBLASLt handles are created on first use, or up front by `warm_up`.

use std::panic::{self, AssertUnwindSafe};
use std::sync::Arc;

use cudarc::driver::{CudaContext, CudaStream};
use parking_lot::Mutex;

use crate::cuda::{Blas, Kernels};
use crate::error::{KernelError, Result};
use crate::serve_activity::ServeActivity;
use crate::stream_priority::{BranchPriority, StreamPriorities};

/// Which of the backend's streams an operation is queued on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamRole {
    /// The critical path: highest priority.
    Serve,
    /// The dense refresh pass of DESIGN §6: lowest priority.
    Refresh,
}

/// One opened CUDA GPU.
pub struct CudaBackend {
    pub ctx: Arc<CudaContext>,
    /// The serve stream (greatest priority). Ops run here unless a caller passes another stream.
    pub stream: Arc<CudaStream>,
    /// The refresh stream (least priority).
    pub refresh: Arc<CudaStream>,
    /// A second serve-priority stream for the independent branch of a serve graph (forked from and joined back
    /// to `stream` inside the capture).
    pub side: Arc<CudaStream>,
    pub ordinal: usize,
    pub name: String,
    /// Compute capability, (9, 0) on H100.
    pub cc: (i32, i32),
    /// `cuCtxGetStreamPriorityRange`: (least, greatest); (0, -5) on H100.
    pub priority_range: (i32, i32),
    /// The streams' priorities (`CLEANGATE_BRANCH_PRIORITY`; `stream_priority.rs`).
    pub priorities: StreamPriorities,
    kernels: Mutex<Option<Arc<Kernels>>>,
    serve_blas: Mutex<Option<Arc<Blas>>>,
    refresh_blas: Mutex<Option<Arc<Blas>>>,
    side_blas: Mutex<Option<Arc<Blas>>>,
    /// Serves in progress: the refresh pass yields to them between its segments.
    pub serving: ServeActivity,
}

/// An event recorded on one of the backend's streams: "everything queued there up to this point" (DESIGN §6's
/// `served(t)`). Another stream can wait on it without waiting for what was queued after it.
pub struct StreamMark {
    event: cudarc::driver::CudaEvent,
}

/// `s` waits (on the GPU, the host does not block) until `mark` has passed.
fn wait_on(s: &CudaStream, mark: &StreamMark) -> Result<()> {
    s.wait(&mark.event).map_err(|e| KernelError::Cuda { during: "cuStreamWaitEvent", message: e.to_string() })
}

impl StreamMark {
    /// Makes `s` wait (on the GPU, the host does not block) until this mark has passed: for a stream the
    /// backend does not own (the decoder's prestage copies).
    pub fn wait_on(&self, s: &CudaStream) -> Result<()> {
        wait_on(s, self)
    }

    /// GPU time from `earlier` to this mark in ms (both from `timing_mark`) where both have passed already (the
    /// caller synchronised with their stream after them): one driver call instead of three. An error (say, a mark
    /// not passed yet) where they have not.
    pub fn ms_since_passed(&self, earlier: &StreamMark) -> Result<f32> {
        // SAFETY: both events are live (owned by the marks) and were recorded in the same context.
        unsafe { cudarc::driver::result::event::elapsed(earlier.event.cu_event(), self.event.cu_event()) }
            .map_err(|e| KernelError::Cuda { during: "cuEventElapsedTime", message: e.to_string() })
    }
}

/// Keeps freed memory in the device's default pool instead of returning it to the driver at every
/// synchronisation (the default release threshold is 0), so the tensor API's stream-ordered allocations
/// (`cuMemAllocAsync`) are pool hits after the first request; and keeps the serve stream's allocations from
/// waiting on the refresh stream (no internal reuse dependencies).
fn keep_pool_memory(ctx: &CudaContext) -> std::result::Result<(), cudarc::driver::DriverError> {
    use cudarc::driver::sys;
    let mut pool: sys::CUmemoryPool = std::ptr::null_mut();
    let mut threshold: u64 = u64::MAX;
    // SAFETY: the context is current on this thread (bound by the caller); both out-pointers are valid locals.
    unsafe {
        sys::cuDeviceGetDefaultMemPool(&mut pool, ctx.cu_device()).result()?;
        sys::cuMemPoolSetAttribute(
            pool,
            sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RELEASE_THRESHOLD,
            &mut threshold as *mut u64 as *mut std::ffi::c_void,
        )
        .result()?;
        // Never let an allocation on the serve stream reuse a block the refresh stream freed by making the
        // serve stream wait for the refresh stream's pending work (the pool's default); already-completed frees
        // are still reused (opportunistic reuse stays on). Not yet measured: see benches/RESULTS.md.
        // Best effort: a driver that refuses it only loses the optimisation.
        let mut no: i32 = 0;
        let _ = sys::cuMemPoolSetAttribute(
            pool,
            sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_REUSE_ALLOW_INTERNAL_DEPENDENCIES,
            &mut no as *mut i32 as *mut std::ffi::c_void,
        );
        Ok(())
    }
}

/// The handle in `slot`, created for `stream` on first use. With `CLEANGATE_OWN_GEMM=1` a new handle gets our
/// accumulating GEMM (`kernels`, called then only), which its tuning times against cuBLASLt's candidates.
fn blas_in(
    slot: &Mutex<Option<Arc<Blas>>>,
    stream: &Arc<CudaStream>,
    kernels: impl FnOnce() -> Result<Arc<Kernels>>,
) -> Result<Arc<Blas>> {
    let mut slot = slot.lock();
    if let Some(b) = slot.as_ref() {
        return Ok(b.clone());
    }
    let b = Arc::new(Blas::new(stream.clone())?);
    if crate::cuda::acc_gemm::wanted() {
        b.attach_own_gemm(kernels()?);
    }
    *slot = Some(b.clone());
    Ok(b)
}

/// Runs `f` with the default panic hook swapped for a silent one, so a cudarc loader panic does not print.
fn quietly<T>(f: impl FnOnce() -> T) -> std::thread::Result<T> {
    let hook = panic::take_hook();
    panic::set_hook(Box::new(|_| {}));
    let r = panic::catch_unwind(AssertUnwindSafe(f));
    panic::set_hook(hook);
    r
}

struct Opened {
    ctx: Arc<CudaContext>,
    stream: Arc<CudaStream>,
    refresh: Arc<CudaStream>,
    side: Arc<CudaStream>,
    name: String,
    cc: (i32, i32),
    priority_range: (i32, i32),
    priorities: StreamPriorities,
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
        let opened = quietly(|| -> std::result::Result<Opened, String> {
            let ctx = CudaContext::new(ordinal).map_err(|e| format!("CUDA driver error: {e}"))?;
            // SAFETY: called before any stream or buffer exists on this context.
            unsafe { ctx.disable_event_tracking() };
            let name = ctx.name().map_err(|e| format!("cuDeviceGetName: {e}"))?;
            let cc = ctx.compute_capability().map_err(|e| format!("compute capability: {e}"))?;
            ctx.bind_to_thread().map_err(|e| format!("cuCtxSetCurrent: {e}"))?;
            let priority_range = cudarc::driver::result::stream::get_priority_range()
                .map_err(|e| format!("cuCtxGetStreamPriorityRange: {e}"))?;
            // A mistyped benchmark switch must not move the serve to the CPU: say so and run the default.
            let mode = BranchPriority::from_env().unwrap_or_else(|e| {
                let d = BranchPriority::default();
                eprintln!("{e}; running the default ({d:?})");
                d
            });
            let priorities = StreamPriorities::new(priority_range, mode);
            keep_pool_memory(&ctx).map_err(|e| format!("cuMemPoolSetAttribute: {e}"))?;
            let new_stream = |prio: i32, what: &str| {
                ctx.new_stream_with_priority(prio).map_err(|e| format!("cuStreamCreate ({what}): {e}"))
            };
            let stream = new_stream(priorities.serve, "serve")?;
            let refresh = new_stream(priorities.refresh, "refresh")?;
            let side = new_stream(priorities.side, "side")?;
            Ok(Opened { ctx, stream, refresh, side, name, cc, priority_range, priorities })
        });
        match opened {
            Ok(Ok(o)) => Ok(CudaBackend {
                ctx: o.ctx,
                stream: o.stream,
                refresh: o.refresh,
                side: o.side,
                ordinal,
                name: o.name,
                cc: o.cc,
                priority_range: o.priority_range,
                priorities: o.priorities,
                kernels: Mutex::new(None),
                serve_blas: Mutex::new(None),
                refresh_blas: Mutex::new(None),
                side_blas: Mutex::new(None),
                serving: ServeActivity::new(),
            }),
            Ok(Err(reason)) => Err(KernelError::CudaUnavailable { reason }),
            Err(_) => Err(KernelError::CudaUnavailable {
                reason: "the CUDA driver library loaded but failed during initialisation (missing symbol?)".into(),
            }),
        }
    }

    pub fn describe(&self) -> String {
        format!("cuda:{} ({}, sm_{}{})", self.ordinal, self.name, self.cc.0, self.cc.1)
    }

    /// Whether the graph recorders of `stage` launch our kernels as programmatic dependent launches (`cuda::pdl`:
    /// asked for by `CLEANGATE_PDL`, on an sm_90+ card whose kernels were built for sm_90+, where `cg_grid_wait` is
    /// compiled in; an older target compiles it out, and a PDL launch would then race the kernel before it).
    pub fn pdl(&self, stage: crate::cuda::pdl::PdlStage) -> bool {
        crate::cuda::pdl::pdl_enabled(self.cc, stage)
            && self.kernels().is_ok_and(|k| k.compiler.arch_number().is_some_and(|a| a >= 90))
    }

    pub fn synchronize(&self) -> Result<()> {
        self.stream
            .synchronize()
            .map_err(|e| KernelError::Cuda { during: "stream synchronize", message: e.to_string() })?;
        self.refresh
            .synchronize()
            .map_err(|e| KernelError::Cuda { during: "stream synchronize", message: e.to_string() })
    }

    /// The stream of `role`.
    pub fn stream_of(&self, role: StreamRole) -> &Arc<CudaStream> {
        match role {
            StreamRole::Serve => &self.stream,
            StreamRole::Refresh => &self.refresh,
        }
    }

    /// Records a mark on the stream of `role` (the work queued there so far).
    pub fn mark(&self, role: StreamRole) -> Result<StreamMark> {
        self.record(role, None)
    }

    /// A mark that also keeps the GPU time at which it passed (`StreamMark::ms_since_passed`): the stage clocks of a
    /// serve, which the host cannot read without synchronising between stages.
    pub fn timing_mark(&self, role: StreamRole) -> Result<StreamMark> {
        self.record(role, Some(cudarc::driver::sys::CUevent_flags::CU_EVENT_DEFAULT))
    }

    /// A new event recorded on the stream of `role` (flags None: no timing, cudarc's default).
    fn record(&self, role: StreamRole, flags: Option<cudarc::driver::sys::CUevent_flags>) -> Result<StreamMark> {
        let event = self
            .stream_of(role)
            .record_event(flags)
            .map_err(|e| KernelError::Cuda { during: "cuEventRecord", message: e.to_string() })?;
        Ok(StreamMark { event })
    }

    /// Makes the stream of `role` wait (on the GPU, the host does not block) until `mark` has passed.
    pub fn wait_mark(&self, role: StreamRole, mark: &StreamMark) -> Result<()> {
        wait_on(self.stream_of(role), mark)
    }

    /// Makes the `side` stream wait (on the GPU) until `mark` has passed.
    pub fn side_wait_mark(&self, mark: &StreamMark) -> Result<()> {
        wait_on(&self.side, mark)
    }

    /// The kernels, compiled (or read from the disk cache) and loaded on first use.
    pub fn kernels(&self) -> Result<Arc<Kernels>> {
        let mut slot = self.kernels.lock();
        if let Some(k) = slot.as_ref() {
            return Ok(k.clone());
        }
        let k = Arc::new(Kernels::load(&self.ctx, self.cc)?);
        *slot = Some(k.clone());
        Ok(k)
    }

    /// The cuBLASLt handle (with its own workspace) bound to the stream of `role`, created on first use.
    pub fn blas(&self, role: StreamRole) -> Result<Arc<Blas>> {
        let slot = match role {
            StreamRole::Serve => &self.serve_blas,
            StreamRole::Refresh => &self.refresh_blas,
        };
        blas_in(slot, self.stream_of(role), || self.kernels())
    }

    /// The cuBLASLt handle bound to `side` (its own workspace: two branches never share one), on first use.
    pub fn side_blas(&self) -> Result<Arc<Blas>> {
        blas_in(&self.side_blas, &self.side, || self.kernels())
    }

    /// Start-up work done once, off the first request: compile/load the kernels and create both BLAS handles.
    pub fn warm_up(&self) -> Result<()> {
        self.kernels()?;
        self.blas(StreamRole::Serve)?;
        self.blas(StreamRole::Refresh)?;
        self.side_blas()?;
        Ok(())
    }
}
