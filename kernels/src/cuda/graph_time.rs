//! Timing a sequence of launches as one CUDA graph: `launches` calls of `record(i)` captured on a stream, the graph
//! replayed `warmups` times, then `replays` times between two events. The per-launch times come back sorted
//! (ms, one entry a replay). Used where a kernel's cost alone (after an L2 flush) ranks candidates differently
//! from back-to-back launches with fresh weights, as a forward runs them: `Blas::tune`'s graph stage and the
//! acc_gemm example.

use cudarc::driver::sys::{CUgraphInstantiate_flags, CUstreamCaptureMode};
use std::sync::Arc;

use cudarc::driver::{CudaEvent, CudaStream};

use crate::error::{KernelError, Result};

fn drv(during: &'static str) -> impl Fn(cudarc::driver::DriverError) -> KernelError {
    move |e| KernelError::Cuda { during, message: e.to_string() }
}

/// Captures `launches` calls of `record(i)` (false: that launch failed) on `s`, replays the graph `warmups` times,
/// then times `replays` replays with `start` / `stop`. Ok(None) if a launch failed or the capture gave no graph; the
/// capture is always ended, so `s` stays usable. The stream is drained first (its earlier work must not be in the
/// first replay).
pub fn replay_ms(
    s: &Arc<CudaStream>,
    start: &CudaEvent,
    stop: &CudaEvent,
    launches: usize,
    warmups: usize,
    replays: usize,
    record: &mut dyn FnMut(usize) -> bool,
) -> Result<Option<Vec<f64>>> {
    s.synchronize().map_err(drv("stream synchronize (graph timing)"))?;
    s.begin_capture(CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL)
        .map_err(drv("cuStreamBeginCapture (graph timing)"))?;
    let ok = (0..launches).all(&mut *record);
    let graph = s.end_capture(CUgraphInstantiate_flags(0)).map_err(drv("cuStreamEndCapture (graph timing)"))?;
    let Some(graph) = graph.filter(|_| ok) else { return Ok(None) };
    for _ in 0..warmups {
        graph.launch().map_err(drv("cuGraphLaunch (graph timing)"))?;
    }
    let mut t = Vec::with_capacity(replays);
    for _ in 0..replays.max(1) {
        start.record(s).map_err(drv("cuEventRecord"))?;
        graph.launch().map_err(drv("cuGraphLaunch (graph timing)"))?;
        stop.record(s).map_err(drv("cuEventRecord"))?;
        t.push(start.elapsed_ms(stop).map_err(drv("cuEventElapsedTime"))? as f64 / launches.max(1) as f64);
    }
    t.sort_by(|a, b| a.total_cmp(b));
    Ok(Some(t))
}
