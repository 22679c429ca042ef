//! Per-op kernel launchers. Each takes the loaded `Kernels`, the stream to queue on, and device tensors;
//! checks the preconditions the kernel relies on (device, dtypes, element counts) and returns
//! `KernelError::Invalid` instead of launching when one fails; then launches with a `// SAFETY:` note.
//!
//! Launchers never allocate and never copy to or from the host, so they can be captured in a CUDA graph
//! (the graph bakes in the tensors' device addresses and the by-value scalars).
//!
//! Pointers are passed as raw `u64` device addresses: the backend disables cudarc's event tracking, so the
//! `SyncOnDrop` guards that come with them are no-ops, and all buffers of one op live on the same context.
//! Lifetime: a tensor dropped right after a launch frees its memory with `cuMemFreeAsync` on its allocating
//! stream, i.e. after the kernel when both are the serve stream (the tensor API's case). Work queued on
//! another stream must keep its tensors alive until an event after the kernel.

use cudarc::driver::{CudaStream, DevicePtr, DevicePtrMut, LaunchConfig, PushKernelArg};

use crate::cuda::Kernels;
use crate::dtype::DType;
use crate::error::{KernelError, Result};
use crate::tensor::{CudaStorage, Storage, Tensor};

/// Returns `KernelError::Invalid { op, what }` unless `cond` holds.
macro_rules! ensure {
    ($cond:expr, $op:expr, $($fmt:tt)+) => {
        if !$cond {
            return Err(KernelError::Invalid { op: $op, what: format!($($fmt)+) });
        }
    };
}
pub(crate) use ensure;

/// Maps a driver error to `KernelError::Cuda` naming what was being done.
pub fn drv(during: &'static str) -> impl Fn(cudarc::driver::DriverError) -> KernelError {
    move |e| KernelError::Cuda { during, message: e.to_string() }
}

/// The device address of a CUDA tensor (see the module doc for why the guard may be dropped).
pub fn ptr(t: &Tensor, stream: &CudaStream) -> Result<u64> {
    match t.storage() {
        Storage::Cuda(c) => Ok(match c {
            CudaStorage::F32(s) => s.device_ptr(stream).0,
            CudaStorage::Bf16(s) => s.device_ptr(stream).0,
            CudaStorage::I32(s) => s.device_ptr(stream).0,
            CudaStorage::U8(s) => s.device_ptr(stream).0,
        }),
        Storage::Host(_) => Err(KernelError::Invalid { op: "cuda launch", what: format!("{t:?} is not on a GPU") }),
    }
}

/// The device address of a CUDA tensor the kernel writes.
pub fn ptr_mut(t: &mut Tensor, stream: &CudaStream) -> Result<u64> {
    let name = format!("{t:?}");
    match t.storage_mut() {
        Storage::Cuda(c) => Ok(match c {
            CudaStorage::F32(s) => s.device_ptr_mut(stream).0,
            CudaStorage::Bf16(s) => s.device_ptr_mut(stream).0,
            CudaStorage::I32(s) => s.device_ptr_mut(stream).0,
            CudaStorage::U8(s) => s.device_ptr_mut(stream).0,
        }),
        Storage::Host(_) => Err(KernelError::Invalid { op: "cuda launch", what: format!("{name} is not on a GPU") }),
    }
}

/// Kernel-name suffix of an activation dtype.
pub fn act_suffix(op: &'static str, dt: DType) -> Result<&'static str> {
    match dt {
        DType::F32 => Ok("f32"),
        DType::Bf16 => Ok("bf16"),
        other => Err(KernelError::DType { op, arg: "x", expected: "f32 or bf16", found: other }),
    }
}

/// Kernel-name suffix for (activation, weight) dtypes: f32/f32, bf16/bf16, bf16/f32.
pub fn act_w_suffix(op: &'static str, act: DType, w: DType) -> Result<&'static str> {
    match (act, w) {
        (DType::F32, DType::F32) => Ok("f32"),
        (DType::Bf16, DType::Bf16) => Ok("bf16"),
        (DType::Bf16, DType::F32) => Ok("bf16_wf32"),
        (DType::F32, other) => Err(KernelError::DType { op, arg: "weight", expected: "f32", found: other }),
        (DType::Bf16, other) => Err(KernelError::DType { op, arg: "weight", expected: "f32 or bf16", found: other }),
        (other, _) => Err(KernelError::DType { op, arg: "x", expected: "f32 or bf16", found: other }),
    }
}

/// Grid-stride elementwise launch shape.
pub(crate) fn grid_1d(n: usize) -> LaunchConfig {
    let threads = 256u32;
    let blocks = n.div_ceil(threads as usize).clamp(1, 8192) as u32;
    LaunchConfig { grid_dim: (blocks, 1, 1), block_dim: (threads, 1, 1), shared_mem_bytes: 0 }
}

/// One block per row of `cols` elements: 32..1024 threads, about 4 elements per thread.
pub(crate) fn grid_rows(rows: usize, cols: usize) -> LaunchConfig {
    let threads = (cols.div_ceil(4).div_ceil(32) * 32).clamp(32, 1024) as u32;
    LaunchConfig { grid_dim: (rows as u32, 1, 1), block_dim: (threads, 1, 1), shared_mem_bytes: 0 }
}

/// One block per row, about one 8-element chunk per thread: residual_layernorm's 8-wide vector path
/// (kernels/cuda/common.cuh). RMSNorm and add_rmsnorm take `rms_grid_rows`, qkv_rope_inplace `rope_grid_rows`.
pub(crate) fn vec_grid_rows(rows: usize, cols: usize) -> LaunchConfig {
    grid_rows(rows, cols.div_ceil(2))
}

/// qkv_rope_inplace's rows: `ROPE_TASKS` = 2 tasks (8 dims of a q or k head and their rotation partners)
/// per thread, so a block is (hq + hkv)·d / 32 threads (256 for OFT's 64 heads of 128) and one wave holds
/// 605 rows (one task a thread was 512-thread blocks, two waves). kernels/cuda/fused.cu's `ROPE_TASKS`
/// must match: the kernel loads that many tasks up front and loops over the rest, so any block computes
/// the same values.
pub(crate) const ROPE_TASKS: usize = 2;
pub(crate) fn rope_grid_rows(rows: usize, heads_dims: usize) -> LaunchConfig {
    grid_rows(rows, heads_dims.div_ceil(4 * ROPE_TASKS))
}

/// RMSNorm's rows: `rms_chunks()` 8-element chunks per thread, so that a block is 1/c of `vec_grid_rows`'s
/// and one wave holds the LLM's rows. Why: at 4096 columns one chunk a thread is 512-thread blocks, of which
/// an H100 holds ≈ 3–4 per SM (threads and registers), so 605 rows took two waves of a latency-bound kernel
/// (≈ 6 µs a launch, 65 launches a dense serve); with 4 chunks a block is 128 threads and 605 rows fit in
/// one wave, each thread's four loads in flight at once. The kernel (norm.cu) walks its chunks with the
/// block's stride, so any count computes the same values.
pub(crate) fn rms_grid_rows(rows: usize, cols: usize) -> LaunchConfig {
    grid_rows(rows, cols.div_ceil(2 * rms_chunks()))
}

/// 8-element chunks per RMSNorm thread: `CLEANGATE_RMSNORM_CHUNKS` (1, 2, 4 or 8; read once; 1 is the
/// one-chunk blocks of `vec_grid_rows`), else `RMS_CHUNKS`.
pub fn rms_chunks() -> usize {
    static C: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *C.get_or_init(|| {
        std::env::var("CLEANGATE_RMSNORM_CHUNKS")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|c| [1, 2, 4, 8].contains(c))
            .unwrap_or(RMS_CHUNKS)
    })
}

/// The default of `rms_chunks`. Against 1 on an H100 (benches/RESULTS.md, session 9, `s9b.sh`): the LLM stage
/// 13.12 / 13.41 ms with 4, 13.29–13.34 with 1, no difference the run could resolve (±0.15 ms between processes).
pub const RMS_CHUNKS: usize = 4;

fn fname(op: &str, suffix: &str) -> String {
    format!("{op}_{suffix}")
}

fn ensure_rows(op: &'static str, rows: usize) -> Result<()> {
    ensure!(rows <= i32::MAX as usize, op, "{rows} rows exceed the grid limit");
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// elementwise

/// The unary ops of elementwise.cu.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unary {
    /// Exact-erf GELU.
    Gelu,
    Relu,
}

/// `x = f(x)` in place.
pub fn unary_inplace(k: &Kernels, s: &CudaStream, op: Unary, x: &mut Tensor) -> Result<()> {
    let name = match op {
        Unary::Gelu => "gelu",
        Unary::Relu => "relu",
    };
    let f = k.func(&fname(name, act_suffix("unary", x.dtype())?))?;
    let n = x.len();
    if n == 0 {
        return Ok(());
    }
    let xp = ptr_mut(x, s)?;
    let n64 = n as i64;
    // SAFETY: x is a live device tensor of n elements of the kernel's dtype; the kernel reads and writes
    // indices < n only (in place: the same pointer for input and output).
    unsafe { s.launch_builder(f).arg(&xp).arg(&xp).arg(&n64).launch(grid_1d(n)) }.map_err(drv("launch unary"))?;
    Ok(())
}

/// `y = silu(gate) · up`.
pub fn swiglu(k: &Kernels, s: &CudaStream, gate: &Tensor, up: &Tensor, y: &mut Tensor) -> Result<()> {
    const OP: &str = "swiglu";
    ensure!(gate.dtype() == up.dtype() && gate.dtype() == y.dtype(), OP, "dtypes differ");
    ensure!(gate.len() == up.len() && gate.len() == y.len(), OP, "lengths differ");
    let f = k.func(&fname(OP, act_suffix(OP, gate.dtype())?))?;
    let n = gate.len();
    if n == 0 {
        return Ok(());
    }
    let (gp, up_, yp) = (ptr(gate, s)?, ptr(up, s)?, ptr_mut(y, s)?);
    let n64 = n as i64;
    // SAFETY: three device buffers of n elements of the same dtype, checked above.
    unsafe { s.launch_builder(f).arg(&gp).arg(&up_).arg(&yp).arg(&n64).launch(grid_1d(n)) }
        .map_err(drv("launch swiglu"))?;
    Ok(())
}

/// `x += r` in place.
pub fn add_inplace(k: &Kernels, s: &CudaStream, x: &mut Tensor, r: &Tensor) -> Result<()> {
    const OP: &str = "add";
    ensure!(x.dtype() == r.dtype(), OP, "dtypes differ ({} and {})", x.dtype(), r.dtype());
    ensure!(x.len() == r.len(), OP, "lengths differ");
    let f = k.func(&fname(OP, act_suffix(OP, x.dtype())?))?;
    let n = x.len();
    if n == 0 {
        return Ok(());
    }
    let rp = ptr(r, s)?;
    let xp = ptr_mut(x, s)?;
    let n64 = n as i64;
    // SAFETY: x and r hold n elements of the same dtype; y = x (in place).
    unsafe { s.launch_builder(f).arg(&xp).arg(&rp).arg(&xp).arg(&n64).launch(grid_1d(n)) }
        .map_err(drv("launch add"))?;
    Ok(())
}

/// `x[r, c] *= gamma[c]` in place; x is (rows, cols).
pub fn layerscale_inplace(k: &Kernels, s: &CudaStream, x: &mut Tensor, gamma: &Tensor, cols: usize) -> Result<()> {
    const OP: &str = "layerscale";
    ensure!(
        gamma.len() == cols && (cols == 0 || x.len().is_multiple_of(cols)),
        OP,
        "gamma has {} values for {cols} columns",
        gamma.len()
    );
    let f = k.func(&fname(OP, act_w_suffix(OP, x.dtype(), gamma.dtype())?))?;
    let n = x.len();
    if n == 0 {
        return Ok(());
    }
    let gp = ptr(gamma, s)?;
    let xp = ptr_mut(x, s)?;
    let (n64, c64) = (n as i64, cols as i64);
    // SAFETY: x holds n = rows·cols elements, gamma holds cols > 0 (n > 0 and n % cols == 0).
    unsafe { s.launch_builder(f).arg(&xp).arg(&gp).arg(&xp).arg(&n64).arg(&c64).launch(grid_1d(n)) }
        .map_err(drv("launch layerscale"))?;
    Ok(())
}

/// `y = x` converted f32 ⇄ bf16 (round to nearest even).
pub fn cast(k: &Kernels, s: &CudaStream, x: &Tensor, y: &mut Tensor) -> Result<()> {
    const OP: &str = "cast";
    ensure!(x.len() == y.len(), OP, "lengths differ");
    let name = match (x.dtype(), y.dtype()) {
        (DType::F32, DType::Bf16) => "cast_f32_bf16",
        (DType::Bf16, DType::F32) => "cast_bf16_f32",
        (a, b) => return Err(KernelError::Invalid { op: OP, what: format!("no cast kernel from {a} to {b}") }),
    };
    let f = k.func(name)?;
    let n = x.len();
    if n == 0 {
        return Ok(());
    }
    let (xp, yp) = (ptr(x, s)?, ptr_mut(y, s)?);
    let n64 = n as i64;
    // SAFETY: x and y hold n elements of the kernel's source and destination dtypes.
    unsafe { s.launch_builder(f).arg(&xp).arg(&yp).arg(&n64).launch(grid_1d(n)) }.map_err(drv("launch cast"))?;
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// norms

fn row_dims(op: &'static str, x: &Tensor) -> Result<(usize, usize)> {
    let (rows, cols) = x.dims2(op, "x")?;
    ensure_rows(op, rows)?;
    ensure!(cols <= i32::MAX as usize, op, "{cols} columns");
    Ok((rows, cols))
}

/// `y = rmsnorm(x) · w`; x, y (rows, cols), w (cols).
pub fn rmsnorm(k: &Kernels, s: &CudaStream, x: &Tensor, w: &Tensor, y: &mut Tensor, eps: f32) -> Result<()> {
    const OP: &str = "rmsnorm";
    let (rows, cols) = row_dims(OP, x)?;
    ensure!(w.len() == cols && y.dims() == x.dims() && y.dtype() == x.dtype(), OP, "weight/output shapes");
    let f = k.func(&fname(OP, act_w_suffix(OP, x.dtype(), w.dtype())?))?;
    if rows == 0 || cols == 0 {
        return Ok(());
    }
    let (xp, wp, yp) = (ptr(x, s)?, ptr(w, s)?, ptr_mut(y, s)?);
    let c32 = cols as i32;
    // SAFETY: x, y are rows×cols of the activation dtype and w has cols elements of the weight dtype;
    // one block per row reads/writes only its row.
    unsafe { s.launch_builder(f).arg(&xp).arg(&wp).arg(&yp).arg(&c32).arg(&eps).launch(rms_grid_rows(rows, cols)) }
        .map_err(drv("launch rmsnorm"))?;
    Ok(())
}

/// Fused residual add + RMSNorm: `x += r` (stored), then `y = rmsnorm(x) · w`.
pub fn add_rmsnorm(
    k: &Kernels,
    s: &CudaStream,
    x: &mut Tensor,
    r: &Tensor,
    w: &Tensor,
    y: &mut Tensor,
    eps: f32,
) -> Result<()> {
    const OP: &str = "add_rmsnorm";
    let (rows, cols) = row_dims(OP, x)?;
    ensure!(r.dims() == x.dims() && r.dtype() == x.dtype(), OP, "residual shape/dtype");
    ensure!(w.len() == cols && y.dims() == x.dims() && y.dtype() == x.dtype(), OP, "weight/output shapes");
    let f = k.func(&fname(OP, act_w_suffix(OP, x.dtype(), w.dtype())?))?;
    if rows == 0 || cols == 0 {
        return Ok(());
    }
    let (rp, wp) = (ptr(r, s)?, ptr(w, s)?);
    let (xp, yp) = (ptr_mut(x, s)?, ptr_mut(y, s)?);
    let c32 = cols as i32;
    // SAFETY: x, r, y are rows×cols (distinct tensors, so y does not alias x), w has cols elements.
    unsafe {
        s.launch_builder(f).arg(&xp).arg(&rp).arg(&wp).arg(&yp).arg(&c32).arg(&eps).launch(rms_grid_rows(rows, cols))
    }
    .map_err(drv("launch add_rmsnorm"))?;
    Ok(())
}

/// `y = layernorm(x) · w + b`.
pub fn layernorm(
    k: &Kernels,
    s: &CudaStream,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    y: &mut Tensor,
    eps: f32,
) -> Result<()> {
    const OP: &str = "layernorm";
    let (rows, cols) = row_dims(OP, x)?;
    ensure!(w.len() == cols && b.len() == cols && w.dtype() == b.dtype(), OP, "weight/bias shapes or dtypes");
    ensure!(y.dims() == x.dims() && y.dtype() == x.dtype(), OP, "output shape");
    let f = k.func(&fname(OP, act_w_suffix(OP, x.dtype(), w.dtype())?))?;
    if rows == 0 || cols == 0 {
        return Ok(());
    }
    let (xp, wp, bp, yp) = (ptr(x, s)?, ptr(w, s)?, ptr(b, s)?, ptr_mut(y, s)?);
    let c32 = cols as i32;
    // SAFETY: x, y are rows×cols (row stride cols); w, b have cols elements of the weight dtype.
    unsafe {
        s.launch_builder(f)
            .arg(&xp)
            .arg(&wp)
            .arg(&bp)
            .arg(&yp)
            .arg(&c32)
            .arg(&c32)
            .arg(&eps)
            .launch(grid_rows(rows, cols))
    }
    .map_err(drv("launch layernorm"))?;
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// rope, gather/scatter, image

/// RoPE in place on x (rows, heads·head_dim) with positions `pos` (rows) i32 and `inv_freq` (head_dim/2) f32.
pub fn rope_inplace(
    k: &Kernels,
    s: &CudaStream,
    x: &mut Tensor,
    pos: &Tensor,
    inv_freq: &Tensor,
    heads: usize,
) -> Result<()> {
    const OP: &str = "rope";
    let (rows, cols) = row_dims(OP, x)?;
    ensure!(heads > 0 && cols % heads == 0 && (cols / heads).is_multiple_of(2), OP, "{cols} columns, {heads} heads");
    let head_dim = cols / heads;
    ensure!(pos.len() == rows && pos.dtype() == DType::I32, OP, "pos must be {rows} i32");
    ensure!(
        inv_freq.len() == head_dim / 2 && inv_freq.dtype() == DType::F32,
        OP,
        "inv_freq must be {} f32",
        head_dim / 2
    );
    let f = k.func(&fname(OP, act_suffix(OP, x.dtype())?))?;
    if rows == 0 || cols == 0 {
        return Ok(());
    }
    let (pp, ip) = (ptr(pos, s)?, ptr(inv_freq, s)?);
    let xp = ptr_mut(x, s)?;
    let (h32, d32) = (heads as i32, head_dim as i32);
    // SAFETY: x is rows×(heads·head_dim), pos has rows i32, inv_freq has head_dim/2 f32.
    unsafe { s.launch_builder(f).arg(&xp).arg(&pp).arg(&ip).arg(&h32).arg(&d32).launch(grid_rows(rows, cols / 2)) }
        .map_err(drv("launch rope"))?;
    Ok(())
}

/// `out[j] = x[idx[j]]`, converting the dtype if `out`'s differs (f32 ⇄ bf16). Indices out of range give
/// zero rows (callers validate them first; see `ops`).
pub fn gather_rows(k: &Kernels, s: &CudaStream, x: &Tensor, idx: &Tensor, out: &mut Tensor) -> Result<()> {
    const OP: &str = "gather_rows";
    let (n, c) = x.dims2(OP, "x")?;
    let m = idx.len();
    ensure!(idx.dtype() == DType::I32, OP, "idx must be i32");
    ensure!(out.dims() == [m, c], OP, "out must be [{m}, {c}], is {:?}", out.dims());
    ensure!(n <= i32::MAX as usize && c <= i32::MAX as usize, OP, "x too large");
    ensure_rows(OP, m)?;
    let name = format!("gather_rows_{}_{}", act_suffix(OP, x.dtype())?, act_suffix(OP, out.dtype())?);
    let f = k.func(&name)?;
    if m == 0 || c == 0 {
        return Ok(());
    }
    let (xp, ip, op) = (ptr(x, s)?, ptr(idx, s)?, ptr_mut(out, s)?);
    let (n32, c32) = (n as i32, c as i32);
    // SAFETY: x is n×c, idx has m i32 (bounds-checked in the kernel), out is m×c.
    unsafe { s.launch_builder(f).arg(&xp).arg(&ip).arg(&op).arg(&n32).arg(&c32).launch(grid_rows(m, c)) }
        .map_err(drv("launch gather_rows"))?;
    Ok(())
}

/// `dst[idx[j]] = src[j]`; with repeated indices the last j wins.
pub fn scatter_rows(k: &Kernels, s: &CudaStream, dst: &mut Tensor, src: &Tensor, idx: &Tensor) -> Result<()> {
    const OP: &str = "scatter_rows";
    let (n, c) = dst.dims2(OP, "dst")?;
    let m = idx.len();
    ensure!(idx.dtype() == DType::I32, OP, "idx must be i32");
    ensure!(src.dims() == [m, c] && src.dtype() == dst.dtype(), OP, "src must be [{m}, {c}] of dst's dtype");
    ensure!(n <= i32::MAX as usize && c <= i32::MAX as usize, OP, "dst too large");
    ensure_rows(OP, m)?;
    let f = k.func(&fname(OP, act_suffix(OP, dst.dtype())?))?;
    if m == 0 || c == 0 {
        return Ok(());
    }
    let (sp, ip) = (ptr(src, s)?, ptr(idx, s)?);
    let dp = ptr_mut(dst, s)?;
    let (m32, n32, c32) = (m as i32, n as i32, c as i32);
    // SAFETY: dst is n×c, src is m×c, idx has m i32 (bounds-checked in the kernel).
    unsafe { s.launch_builder(f).arg(&dp).arg(&sp).arg(&ip).arg(&m32).arg(&n32).arg(&c32).launch(grid_rows(m, c)) }
        .map_err(drv("launch scatter_rows"))?;
    Ok(())
}

/// im2col: img (C, H, W) → out (np, C·p·p).
pub fn im2col(k: &Kernels, s: &CudaStream, img: &Tensor, patch: usize, out: &mut Tensor) -> Result<()> {
    const OP: &str = "im2col";
    let (c, h, w) = match img.dims()[..] {
        [c, h, w] => (c, h, w),
        _ => return Err(KernelError::Invalid { op: OP, what: format!("img is {:?}", img.dims()) }),
    };
    ensure!(patch > 0 && h % patch == 0 && w % patch == 0, OP, "patch {patch} for {h}x{w}");
    let np = (h / patch) * (w / patch);
    ensure!(out.dims() == [np, c * patch * patch] && out.dtype() == img.dtype(), OP, "out shape {:?}", out.dims());
    ensure!(img.len() <= i32::MAX as usize, OP, "image too large");
    let f = k.func(&fname(OP, act_suffix(OP, img.dtype())?))?;
    let n = out.len();
    if n == 0 {
        return Ok(());
    }
    let (ip, op) = (ptr(img, s)?, ptr_mut(out, s)?);
    let (c32, h32, w32, p32) = (c as i32, h as i32, w as i32, patch as i32);
    // Packed rows: the row stride is the row length.
    let ld32 = (c * patch * patch) as i32;
    // SAFETY: img is C×H×W, out is np×(C·p·p); every index the kernel forms is within both.
    unsafe {
        s.launch_builder(f).arg(&ip).arg(&op).arg(&c32).arg(&h32).arg(&w32).arg(&p32).arg(&ld32).launch(grid_1d(n))
    }
    .map_err(drv("launch im2col"))?;
    Ok(())
}

/// u8 HWC → CHW, `(v/255 − mean[c]) / std[c]`; out (C, H, W) f32 or bf16.
pub fn normalize_hwc_u8(
    k: &Kernels,
    s: &CudaStream,
    img: &Tensor,
    mean: &Tensor,
    std: &Tensor,
    out: &mut Tensor,
) -> Result<()> {
    const OP: &str = "normalize_hwc_u8";
    let (h, w, c) = match img.dims()[..] {
        [h, w, c] => (h, w, c),
        _ => return Err(KernelError::Invalid { op: OP, what: format!("img is {:?}", img.dims()) }),
    };
    ensure!(img.dtype() == DType::U8, OP, "img must be u8");
    ensure!(
        mean.len() == c && std.len() == c && mean.dtype() == DType::F32 && std.dtype() == DType::F32,
        OP,
        "mean/std must be {c} f32"
    );
    ensure!(out.dims() == [c, h, w], OP, "out must be [{c}, {h}, {w}]");
    ensure!(img.len() <= i32::MAX as usize, OP, "image too large");
    let f = k.func(&fname(OP, act_suffix(OP, out.dtype())?))?;
    let n = out.len();
    if n == 0 {
        return Ok(());
    }
    let (ip, mp, sp, op) = (ptr(img, s)?, ptr(mean, s)?, ptr(std, s)?, ptr_mut(out, s)?);
    let (c32, h32, w32) = (c as i32, h as i32, w as i32);
    // SAFETY: img is H×W×C u8, mean/std have C f32, out is C×H×W.
    unsafe { s.launch_builder(f).arg(&ip).arg(&mp).arg(&sp).arg(&op).arg(&c32).arg(&h32).arg(&w32).launch(grid_1d(n)) }
        .map_err(drv("launch normalize_hwc_u8"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The OFT rows' blocks: RoPE over 32 + 32 heads of 128 in 256-thread blocks whose threads each take
    /// at most `ROPE_TASKS` tasks (all loaded before the barrier), RMSNorm over 4096 columns in 128-thread
    /// blocks whose chunks all fit the kernel's register cache (norm.cu's RMS_RC = RMS_CHUNKS = 4); both
    /// one wave of 605 rows on an H100 (132 SMs × 2048 threads).
    #[test]
    fn row_blocks_for_the_oft_shapes() {
        let rope = rope_grid_rows(605, 64 * 128);
        assert_eq!((rope.grid_dim.0, rope.block_dim.0), (605, 256));
        let tasks = 64 * 128 / 16; // 8 dims of a head and their partners each
        assert!(tasks <= ROPE_TASKS * rope.block_dim.0 as usize);
        assert!(605 <= 132 * (2048 / rope.block_dim.0 as usize));
        if std::env::var("CLEANGATE_RMSNORM_CHUNKS").is_err() {
            let rms = rms_grid_rows(605, 4096);
            assert_eq!(rms.block_dim.0, 128);
            assert!(4096 <= rms.block_dim.0 as usize * 8 * RMS_CHUNKS);
        }
        // Few heads: never under one warp.
        assert_eq!(rope_grid_rows(3, 6 * 16).block_dim.0, 32);
    }
}
