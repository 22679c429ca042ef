//! CUDA attention: the launcher of the simple kernel in `cuda/attention.cu` and its tensor-level entry point.
//!
//! The entry point (`attention`) performs the CPU op's checks (same errors, same order) and validates the
//! index lists against host copies, allocates the output and the probe buffers, and launches:
//!   1. `attn_probe_maps` (when probed): row_of (nq) and probe_cols (n_pc), see the .cu header;
//!   2. `attention_simple_<dtype>`: grid (nq, heads), 128 threads, scores in dynamic shared memory;
//!   3. `attn_probe_reduce`: the head average, heads summed in order.
//!
//! With `AttnKernel::Tiled` or `Flash` (see `resolve_kernel`) the outputs come from `attention_tiled_<dtype>`
//! or the tensor-core `attention_flash_bf16_d<DP>` (`attention_flash.rs`), and the simple kernel runs over the
//! probed rows only. The tensor API's flash path takes the probe from the flash probe kernel instead.
//!
//! The launcher (`launch_attention`) takes every buffer from the caller and never allocates, so a model can
//! capture it in a graph with fixed buffers.

use cudarc::driver::sys::{CUdevice_attribute, CUfunction_attribute};
use cudarc::driver::{CudaStream, LaunchConfig, PushKernelArg};

use crate::attention::{AttnArgs, AttnOut};
use crate::cuda::attention_flash;
use crate::cuda::launch::{act_suffix, drv, ensure, ptr, ptr_mut};
use crate::cuda::ops::{backend_of, same_device};
use crate::cuda::Kernels;
use crate::dtype::DType;
use crate::error::{fmt_shape, KernelError, Result};
use crate::tensor::Tensor;

const OP: &str = "attention";
const THREADS: u32 = 128;
/// Query rows per block of `attention_tiled` (TQ in attention.cu).
const TILED_ROWS: usize = 16;
/// Key columns per shared-memory tile of `attention_tiled` (TK in attention.cu).
const TILED_COLS: usize = 32;

/// Which attention kernel computes the outputs. The probe comes from `attention_simple` (over the probed
/// rows only when the outputs come from another kernel), except on the tensor API's flash path, which uses
/// the flash probe kernel (`attention_flash::launch_attention_flash`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttnKernel {
    /// One block per (query row, head); any head_dim. The reference implementation on the GPU.
    Simple,
    /// K/V tiles in shared memory, 16 query rows per block; head_dim a multiple of 32, at most 128
    /// (falls back to `Simple` otherwise).
    Tiled,
    /// The tensor-core flash kernel (attention_flash.cu): bf16 only, head_dim a multiple of 8 rounding up to
    /// one of `attention_flash::FLASH_HEAD_DIMS`; falls back to `Tiled` (then `Simple`) otherwise.
    Flash,
    /// `Flash` where it applies (bf16, supported head_dim), else `Simple`.
    Auto,
}

impl AttnKernel {
    /// The kernel the tensor API uses: `CLEANGATE_ATTN_KERNEL=simple|tiled|flash`, default `Auto`.
    pub fn from_env() -> AttnKernel {
        match std::env::var("CLEANGATE_ATTN_KERNEL").as_deref() {
            Ok("tiled") => AttnKernel::Tiled,
            Ok("simple") => AttnKernel::Simple,
            Ok("flash") => AttnKernel::Flash,
            _ => AttnKernel::Auto,
        }
    }
}

/// The kernel that actually computes the outputs of `a` when `kernel` is asked for: Flash, Tiled or Simple.
pub fn resolve_kernel(k: &Kernels, a: &AttnArgs<'_>, s: &CudaStream, kernel: AttnKernel) -> AttnKernel {
    let d = a.q.dims().get(1).copied().unwrap_or(0) / a.heads.max(1);
    let tiled_ok = d > 0 && d.is_multiple_of(32) && d <= 128;
    match kernel {
        AttnKernel::Flash | AttnKernel::Auto if attention_flash::flash_supported(k, a, s) => AttnKernel::Flash,
        AttnKernel::Flash | AttnKernel::Tiled if tiled_ok => AttnKernel::Tiled,
        _ => AttnKernel::Simple,
    }
}

/// Caller-owned probe buffers for `launch_attention`.
pub struct ProbeBufs<'a> {
    /// (n_pr) i32: indices into the query rows.
    pub query_rows: &'a Tensor,
    /// (n_pc) i32: key positions.
    pub key_pos: &'a Tensor,
    /// (nq) i32 scratch.
    pub row_of: &'a mut Tensor,
    /// (n_pc) i32 scratch.
    pub cols: &'a mut Tensor,
    /// (n_pr · heads · n_pc) f32 scratch.
    pub scratch: &'a mut Tensor,
    /// (n_pr, n_pc) f32 result.
    pub out: &'a mut Tensor,
}

/// Dynamic shared memory of one block: reduction slots, the query head, one score per column.
fn smem_bytes(d: usize, ncols: usize) -> usize {
    (32 + d + ncols) * 4
}

/// Queues the attention of `a` (q/k/v/base on the GPU, already validated) into `out` (nq, heads·d), and the
/// probe when `probe` is given. `a.probe` is ignored: the probe's tensors come in `probe`.
pub fn launch_attention(
    k: &Kernels,
    s: &CudaStream,
    a: &AttnArgs<'_>,
    out: &mut Tensor,
    probe: Option<ProbeBufs<'_>>,
    kernel: AttnKernel,
) -> Result<()> {
    let (nq, qc) = a.q.dims2(OP, "q")?;
    let (nf, kc) = a.k.dims2(OP, "k")?;
    ensure!(a.heads > 0 && a.kv_heads > 0 && a.heads.is_multiple_of(a.kv_heads) && qc % a.heads == 0, OP, "heads");
    let d = qc / a.heads;
    ensure!(kc == a.kv_heads * d && a.v.dims() == a.k.dims(), OP, "k/v shapes");
    ensure!(out.dims() == [nq, qc] && out.dtype() == a.q.dtype(), OP, "out must be [{nq}, {qc}] {}", a.q.dtype());
    let dt = a.q.dtype();
    ensure!(a.k.dtype() == dt && a.v.dtype() == dt, OP, "q, k, v dtypes differ");
    ensure!(a.q_pos.len() == nq && a.kv_pos.len() == nf, OP, "position lengths");
    ensure!(a.q_pos.dtype() == DType::I32 && a.kv_pos.dtype() == DType::I32, OP, "positions must be i32");
    let (mut bk, mut bv, mut brows, mut bpos, mut nb, mut nb_total) = (0u64, 0u64, 0u64, 0u64, 0usize, 0usize);
    if let Some(b) = &a.base {
        let (nbt, bc) = b.k.dims2(OP, "base.k")?;
        ensure!(bc == kc && b.v.dims() == b.k.dims(), OP, "base k/v shapes");
        ensure!(b.k.dtype() == dt && b.v.dtype() == dt, OP, "base dtype");
        ensure!(
            b.rows.dtype() == DType::I32 && b.pos.dtype() == DType::I32 && b.rows.len() == b.pos.len(),
            OP,
            "base rows/pos"
        );
        (bk, bv, brows, bpos) = (ptr(b.k, s)?, ptr(b.v, s)?, ptr(b.rows, s)?, ptr(b.pos, s)?);
        nb = b.rows.len();
        nb_total = nbt;
    }
    let ncols = nf + nb;
    ensure!(nq <= i32::MAX as usize && a.heads <= 65535, OP, "grid too large");
    let smem = smem_bytes(d, ncols);
    let f = k.func(&format!("attention_simple_{}", act_suffix(OP, dt)?))?;
    if smem > 48 * 1024 {
        let optin = s
            .context()
            .attribute(CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MAX_SHARED_MEMORY_PER_BLOCK_OPTIN)
            .map_err(drv("cuDeviceGetAttribute"))? as usize;
        ensure!(
            smem <= optin,
            OP,
            "{ncols} key columns need {smem} bytes of shared memory per block; this GPU allows {optin}"
        );
        f.set_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, smem as i32)
            .map_err(drv("cuFuncSetAttribute"))?;
    }

    let (mut p_row_of, mut p_cols, mut p_scratch, mut n_pc, mut n_pr) = (0u64, 0u64, 0u64, 0usize, 0usize);
    let mut reduce: Option<(u64, u64)> = None;
    if let Some(p) = probe {
        n_pr = p.query_rows.len();
        n_pc = p.key_pos.len();
        ensure!(p.query_rows.dtype() == DType::I32 && p.key_pos.dtype() == DType::I32, OP, "probe indices must be i32");
        ensure!(p.row_of.len() == nq && p.row_of.dtype() == DType::I32, OP, "probe row_of must be {nq} i32");
        ensure!(p.cols.len() == n_pc && p.cols.dtype() == DType::I32, OP, "probe cols must be {n_pc} i32");
        ensure!(p.scratch.len() == n_pr * a.heads * n_pc && p.scratch.dtype() == DType::F32, OP, "probe scratch size");
        ensure!(
            p.out.dims() == [n_pr, n_pc] && p.out.dtype() == DType::F32,
            OP,
            "probe out must be [{n_pr}, {n_pc}] f32"
        );
        let (qr, kp) = (ptr(p.query_rows, s)?, ptr(p.key_pos, s)?);
        p_row_of = ptr_mut(p.row_of, s)?;
        p_cols = ptr_mut(p.cols, s)?;
        p_scratch = ptr_mut(p.scratch, s)?;
        let p_out = ptr_mut(p.out, s)?;
        reduce = Some((qr, p_out));
        let kvp = ptr(a.kv_pos, s)?;
        launch_probe_maps(k, s, qr, n_pr, nq, p_row_of, kp, n_pc, kvp, nf, bpos, nb, p_cols)?;
    }

    let chosen = resolve_kernel(k, a, s, kernel);
    if chosen == AttnKernel::Flash {
        attention_flash::launch_flash(k, s, a, out, None)?;
    }
    let tiled = chosen == AttnKernel::Tiled;
    let (qp, qpos, kp, vp, kvp) = (ptr(a.q, s)?, ptr(a.q_pos, s)?, ptr(a.k, s)?, ptr(a.v, s)?, ptr(a.kv_pos, s)?);
    let op = ptr_mut(out, s)?;
    let (nq32, nf32, nb32, nbt32) = (nq as i32, nf as i32, nb as i32, nb_total as i32);
    let (h32, kvh32, d32, causal, npc32) = (a.heads as i32, a.kv_heads as i32, d as i32, a.causal as i32, n_pc as i32);
    let scale = 1.0f32 / (d as f32).sqrt();
    if tiled && nq > 0 {
        let ft = k.func(&format!("attention_tiled_{}", act_suffix(OP, dt)?))?;
        let smem_t = (TILED_ROWS * d + TILED_COLS * (d + 1) + TILED_COLS * d + 2 * TILED_COLS) * 4;
        let cfg = LaunchConfig {
            grid_dim: (nq.div_ceil(TILED_ROWS) as u32, a.heads as u32, 1),
            block_dim: (THREADS, 1, 1),
            shared_mem_bytes: smem_t as u32,
        };
        // SAFETY: as for the simple kernel below; the tiled kernel bounds-checks query rows (nq) and key
        // columns (nf + nb) and stages TILED_ROWS·d + TILED_COLS·(2d + 1) floats + 2·TILED_COLS ints of
        // shared memory, which is smem_t (< 48 KiB for d ≤ 128).
        unsafe {
            s.launch_builder(ft)
                .arg(&qp)
                .arg(&qpos)
                .arg(&kp)
                .arg(&vp)
                .arg(&kvp)
                .arg(&bk)
                .arg(&bv)
                .arg(&brows)
                .arg(&bpos)
                .arg(&op)
                .arg(&nq32)
                .arg(&nf32)
                .arg(&nb32)
                .arg(&nbt32)
                .arg(&h32)
                .arg(&kvh32)
                .arg(&d32)
                .arg(&causal)
                .arg(&scale)
                .launch(cfg)
        }
        .map_err(drv("launch attention_tiled"))?;
    }
    // The simple kernel: every row (outputs and probe), or, after the tiled or flash kernel, the probed rows
    // only (row_list = probe.query_rows, out = null).
    let (rows_grid, row_list, out_ptr) = match (chosen != AttnKernel::Simple, reduce) {
        (false, _) => (nq, 0u64, op),
        (true, Some((qr, _))) => (n_pr, qr, 0u64),
        (true, None) => (0, 0, 0),
    };
    if rows_grid > 0 {
        let cfg = LaunchConfig {
            grid_dim: (rows_grid as u32, a.heads as u32, 1),
            block_dim: (THREADS, 1, 1),
            shared_mem_bytes: smem as u32,
        };
        // SAFETY: every pointer is a live device buffer of the size checked above (or 0 where the kernel
        // tests for null / nb = 0); base row indices are bounds-checked in the kernel; row_list entries are
        // validated query rows (< nq); the dynamic shared memory is exactly what the kernel indexes
        // (32 + d + ncols floats) and within the opt-in limit.
        unsafe {
            s.launch_builder(f)
                .arg(&qp)
                .arg(&qpos)
                .arg(&kp)
                .arg(&vp)
                .arg(&kvp)
                .arg(&bk)
                .arg(&bv)
                .arg(&brows)
                .arg(&bpos)
                .arg(&out_ptr)
                .arg(&p_row_of)
                .arg(&p_cols)
                .arg(&p_scratch)
                .arg(&nf32)
                .arg(&nb32)
                .arg(&nbt32)
                .arg(&h32)
                .arg(&kvh32)
                .arg(&d32)
                .arg(&causal)
                .arg(&npc32)
                .arg(&scale)
                .arg(&row_list)
                .launch(cfg)
        }
        .map_err(drv("launch attention_simple"))?;
    }

    if let Some((qr, p_out)) = reduce {
        launch_probe_reduce(k, s, p_scratch, qr, p_row_of, p_out, n_pr, a.heads, n_pc, nq)?;
    }
    Ok(())
}

/// Queues `attn_probe_maps`: row_of (nq) and cols (n_pc) from query_rows (n_pr), key_pos (n_pc), kv_pos (nf)
/// and the base positions (nb). Arguments are device addresses of i32 buffers of those lengths.
#[allow(clippy::too_many_arguments)]
pub(crate) fn launch_probe_maps(
    k: &Kernels,
    s: &CudaStream,
    query_rows: u64,
    n_pr: usize,
    nq: usize,
    row_of: u64,
    key_pos: u64,
    n_pc: usize,
    kv_pos: u64,
    nf: usize,
    b_pos: u64,
    nb: usize,
    cols: u64,
) -> Result<()> {
    let maps = k.func("attn_probe_maps")?;
    let (npr32, nq32, npc32, nf32, nb32) = (n_pr as i32, nq as i32, n_pc as i32, nf as i32, nb as i32);
    // One warp per probe column (8 per block) and one thread per query row (256 per block).
    let blocks = n_pc.div_ceil(8).max(nq.div_ceil(256)).clamp(1, 4096) as u32;
    let cfg = LaunchConfig { grid_dim: (blocks, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 };
    // SAFETY: query_rows (n_pr), row_of (nq), key_pos/cols (n_pc), kv_pos (nf), base pos (nb) are live
    // i32 device buffers of those lengths (checked by the callers); the kernel bounds-checks query_rows.
    unsafe {
        s.launch_builder(maps)
            .arg(&query_rows)
            .arg(&npr32)
            .arg(&nq32)
            .arg(&row_of)
            .arg(&key_pos)
            .arg(&npc32)
            .arg(&kv_pos)
            .arg(&nf32)
            .arg(&b_pos)
            .arg(&nb32)
            .arg(&cols)
            .launch(cfg)
    }
    .map_err(drv("launch attn_probe_maps"))?;
    Ok(())
}

/// Queues `attn_probe_reduce`: out (n_pr, n_pc) = the head average of scratch (n_pr·heads·n_pc f32).
#[allow(clippy::too_many_arguments)]
pub(crate) fn launch_probe_reduce(
    k: &Kernels,
    s: &CudaStream,
    scratch: u64,
    query_rows: u64,
    row_of: u64,
    out: u64,
    n_pr: usize,
    heads: usize,
    n_pc: usize,
    nq: usize,
) -> Result<()> {
    let n = n_pr * n_pc;
    if n == 0 {
        return Ok(());
    }
    let red = k.func("attn_probe_reduce")?;
    let (npr32, h32, npc32, nq32) = (n_pr as i32, heads as i32, n_pc as i32, nq as i32);
    let blocks = n.div_ceil(256).min(4096) as u32;
    let cfg = LaunchConfig { grid_dim: (blocks, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 };
    // SAFETY: scratch (n_pr·heads·n_pc f32), query_rows (n_pr), row_of (nq), out (n_pr·n_pc f32), checked
    // by the callers.
    unsafe {
        s.launch_builder(red)
            .arg(&scratch)
            .arg(&query_rows)
            .arg(&row_of)
            .arg(&out)
            .arg(&npr32)
            .arg(&h32)
            .arg(&npc32)
            .arg(&nq32)
            .launch(cfg)
    }
    .map_err(drv("launch attn_probe_reduce"))?;
    Ok(())
}

fn host_i32(t: &Tensor, op: &'static str, arg: &'static str) -> Result<Vec<i32>> {
    match t.to_host_storage()? {
        crate::tensor::HostStorage::I32(v) => Ok(v),
        h => Err(KernelError::DType { op, arg, expected: "i32", found: h.dtype() }),
    }
}

fn check_index(arg: &'static str, idx: &[i32], len: usize) -> Result<()> {
    match idx.iter().find(|&&i| i < 0 || i as usize >= len) {
        Some(&i) => Err(KernelError::Index { op: OP, arg, index: i as i64, len }),
        None => Ok(()),
    }
}

fn expect_dtype(t: &Tensor, arg: &'static str, want: DType) -> Result<()> {
    if t.dtype() == want {
        Ok(())
    } else {
        Err(KernelError::DType { op: OP, arg, expected: want.name(), found: t.dtype() })
    }
}

/// The tensor-level CUDA attention (same contract as `crate::attention::attention`), with the kernel of
/// `AttnKernel::from_env()`.
pub fn attention(a: &AttnArgs<'_>) -> Result<AttnOut> {
    attention_with(a, AttnKernel::from_env())
}

/// The tensor-level CUDA attention with an explicit output kernel. On the flash path (see `resolve_kernel`)
/// the probe comes from the flash probe kernel, elsewhere from `attention_simple` over the probed rows.
pub fn attention_with(a: &AttnArgs<'_>, kernel: AttnKernel) -> Result<AttnOut> {
    let crate::attention::AttnDims { nq, qc, kc, .. } = crate::attention::check_dims(a)?;
    let dt = a.q.dtype();
    if dt != DType::F32 && dt != DType::Bf16 {
        return Err(KernelError::DType { op: OP, arg: "q", expected: "f32 or bf16", found: dt });
    }
    expect_dtype(a.k, "k", dt)?;
    expect_dtype(a.v, "v", dt)?;
    expect_dtype(a.q_pos, "q_pos", DType::I32)?;
    expect_dtype(a.kv_pos, "kv_pos", DType::I32)?;
    let mut tensors: Vec<&Tensor> = vec![a.k, a.v, a.q_pos, a.kv_pos];
    if let Some(b) = &a.base {
        let (nb_total, bc) = b.k.dims2(OP, "base.k")?;
        if bc != kc {
            return Err(KernelError::Shape {
                op: OP,
                arg: "base.k",
                expected: format!("[_, {kc}]"),
                found: fmt_shape(b.k.dims()),
            });
        }
        b.v.expect_dims(OP, "base.v", &[nb_total, kc])?;
        expect_dtype(b.rows, "base.rows", DType::I32)?;
        b.pos.expect_dims(OP, "base.pos", &[b.rows.len()])?;
        expect_dtype(b.k, "base.k", dt)?;
        expect_dtype(b.v, "base.v", dt)?;
        expect_dtype(b.pos, "base.pos", DType::I32)?;
        tensors.extend([b.k, b.v, b.rows, b.pos]);
        same_device(OP, a.q, &tensors)?;
        check_index("base.rows", &host_i32(b.rows, OP, "base.rows")?, nb_total)?;
    }
    if let Some(p) = &a.probe {
        expect_dtype(p.query_rows, "probe.query_rows", DType::I32)?;
        expect_dtype(p.key_pos, "probe.key_pos", DType::I32)?;
        tensors.extend([p.query_rows, p.key_pos]);
        same_device(OP, a.q, &tensors)?;
        check_index("probe.query_rows", &host_i32(p.query_rows, OP, "probe.query_rows")?, nq)?;
    }
    same_device(OP, a.q, &tensors)?;
    let b = backend_of(OP, a.q)?;
    let kernels = b.kernels()?;
    let dev = a.q.device();
    let mut out = Tensor::zeros(&[nq, qc], dt, dev)?;
    let probe_out = match &a.probe {
        None => {
            launch_attention(&kernels, &b.stream, a, &mut out, None, kernel)?;
            None
        }
        Some(p) => {
            let (n_pr, n_pc) = (p.query_rows.len(), p.key_pos.len());
            let mut row_of = Tensor::zeros(&[nq], DType::I32, dev)?;
            let mut cols = Tensor::zeros(&[n_pc], DType::I32, dev)?;
            let mut scratch = Tensor::zeros(&[n_pr * a.heads * n_pc], DType::F32, dev)?;
            let mut pout = Tensor::zeros(&[n_pr, n_pc], DType::F32, dev)?;
            if resolve_kernel(&kernels, a, &b.stream, kernel) == AttnKernel::Flash {
                // The flash path: row statistics from the main kernel, QKᵀ recomputed for the probed rows only.
                let mut stat_m = Tensor::zeros(&[nq * a.heads], DType::F32, dev)?;
                let mut stat_l = Tensor::zeros(&[nq * a.heads], DType::F32, dev)?;
                let bufs = attention_flash::FlashProbeBufs {
                    query_rows: p.query_rows,
                    key_pos: p.key_pos,
                    row_of: &mut row_of,
                    cols: &mut cols,
                    stat_m: &mut stat_m,
                    stat_l: &mut stat_l,
                    scratch: &mut scratch,
                    out: &mut pout,
                };
                attention_flash::launch_attention_flash(&kernels, &b.stream, a, &mut out, Some(bufs))?;
                return Ok(AttnOut { out, probe: Some(pout) });
            }
            let bufs = ProbeBufs {
                query_rows: p.query_rows,
                key_pos: p.key_pos,
                row_of: &mut row_of,
                cols: &mut cols,
                scratch: &mut scratch,
                out: &mut pout,
            };
            launch_attention(&kernels, &b.stream, a, &mut out, Some(bufs), kernel)?;
            Some(pout)
        }
    };
    Ok(AttnOut { out, probe: probe_out })
}
