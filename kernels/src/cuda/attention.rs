//! CUDA attention: the launcher of the simple kernel in `cuda/attention.cu` and its tensor-level entry point.
//!
//! The entry point (`attention`) performs the CPU op's checks (same errors, same order) and validates the
//! index lists against host copies, allocates the output and the probe buffers, and launches:
//!   1. `attn_probe_maps` (when probed): row_of (nq) and probe_cols (n_pc), see the .cu header;
//!   2. `attention_simple_<dtype>`: grid (nq, heads), 128 threads, scores in dynamic shared memory;
//!   3. `attn_probe_reduce`: the head average, heads summed in order.
//! The launcher (`launch_attention`) takes every buffer from the caller and never allocates, so a model can
//! capture it in a graph with fixed buffers.

use cudarc::driver::sys::{CUdevice_attribute, CUfunction_attribute};
use cudarc::driver::{CudaStream, LaunchConfig, PushKernelArg};

use crate::attention::{AttnArgs, AttnOut};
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

/// Which attention kernel computes the outputs. The probe always comes from `attention_simple` (over the
/// probed rows only when the outputs come from the tiled kernel).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttnKernel {
    /// One block per (query row, head); any head_dim. The reference implementation on the GPU.
    Simple,
    /// K/V tiles in shared memory, 16 query rows per block; head_dim a multiple of 32, at most 128
    /// (falls back to `Simple` otherwise).
    Tiled,
}

impl AttnKernel {
    /// The kernel the tensor API uses: `CLEANGATE_ATTN_KERNEL=tiled|simple`, default simple.
    pub fn from_env() -> AttnKernel {
        match std::env::var("CLEANGATE_ATTN_KERNEL").as_deref() {
            Ok("tiled") => AttnKernel::Tiled,
            _ => AttnKernel::Simple,
        }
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
    ensure!(a.heads > 0 && a.kv_heads > 0 && a.heads % a.kv_heads == 0 && qc % a.heads == 0, OP, "heads");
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
        let maps = k.func("attn_probe_maps")?;
        let kvp = ptr(a.kv_pos, s)?;
        let (npr32, nq32, npc32, nf32, nb32) = (n_pr as i32, nq as i32, n_pc as i32, nf as i32, nb as i32);
        let cfg = LaunchConfig { grid_dim: (1, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 };
        // SAFETY: query_rows (n_pr), row_of (nq), key_pos/cols (n_pc), kv_pos (nf), base pos (nb) are live
        // i32 device buffers of those lengths (checked above); the kernel bounds-checks query_rows.
        unsafe {
            s.launch_builder(maps)
                .arg(&qr)
                .arg(&npr32)
                .arg(&nq32)
                .arg(&p_row_of)
                .arg(&kp)
                .arg(&npc32)
                .arg(&kvp)
                .arg(&nf32)
                .arg(&bpos)
                .arg(&nb32)
                .arg(&p_cols)
                .launch(cfg)
        }
        .map_err(drv("launch attn_probe_maps"))?;
    }

    let tiled = kernel == AttnKernel::Tiled && d > 0 && d % 32 == 0 && d <= 128;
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
    // The simple kernel: every row (outputs and probe), or, after the tiled kernel, the probed rows only
    // (row_list = probe.query_rows, out = null).
    let (rows_grid, row_list, out_ptr) = match (tiled, reduce) {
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
        let n = n_pr * n_pc;
        if n > 0 {
            let red = k.func("attn_probe_reduce")?;
            let (npr32, h32, npc32, nq32) = (n_pr as i32, a.heads as i32, n_pc as i32, nq as i32);
            let blocks = n.div_ceil(256).min(4096) as u32;
            let cfg = LaunchConfig { grid_dim: (blocks, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 };
            // SAFETY: scratch (n_pr·heads·n_pc f32), query_rows (n_pr), row_of (nq), out (n_pr·n_pc f32).
            unsafe {
                s.launch_builder(red)
                    .arg(&p_scratch)
                    .arg(&qr)
                    .arg(&p_row_of)
                    .arg(&p_out)
                    .arg(&npr32)
                    .arg(&h32)
                    .arg(&npc32)
                    .arg(&nq32)
                    .launch(cfg)
            }
            .map_err(drv("launch attn_probe_reduce"))?;
        }
    }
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

/// The tensor-level CUDA attention with an explicit output kernel.
pub fn attention_with(a: &AttnArgs<'_>, kernel: AttnKernel) -> Result<AttnOut> {
    let (nq, qc) = a.q.dims2(OP, "q")?;
    let (nf, kc) = a.k.dims2(OP, "k")?;
    if a.heads == 0 || a.kv_heads == 0 || a.heads % a.kv_heads != 0 || qc == 0 || qc % a.heads != 0 {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("q has {qc} columns; heads {} and kv_heads {} do not fit", a.heads, a.kv_heads),
        });
    }
    let d = qc / a.heads;
    if kc != a.kv_heads * d {
        return Err(KernelError::Shape {
            op: OP,
            arg: "k",
            expected: format!("[_, {}]", a.kv_heads * d),
            found: fmt_shape(a.k.dims()),
        });
    }
    a.v.expect_dims(OP, "v", &[nf, kc])?;
    a.q_pos.expect_dims(OP, "q_pos", &[nq])?;
    a.kv_pos.expect_dims(OP, "kv_pos", &[nf])?;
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
