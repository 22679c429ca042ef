//! Layout ops that move data without arithmetic: a strided 2-D block copy and what the model builds on it
//! (concatenate / split / slice along rows or columns, device-side clone), plus a device-side dtype cast.
//!
//! The spec is `copy_block_cpu`: `dst[dr + r, dc + c] = src[sr + r, sc + c]` for `r < rows, c < cols`, for
//! every dtype. On CUDA the same copy is one launch of `copy2d_<dtype>` (kernels/cuda/copy.cu). Every op
//! checks shapes, dtypes and devices first and returns a `KernelError` naming the op and the argument; the
//! block must lie inside both tensors. Outputs live on the inputs' device and have their dtype. Nothing
//! here copies to or from the host.
//!
//! `reshape` needs no op (`Tensor::reshape` re-labels a contiguous buffer); a zero block is a fresh
//! `Tensor::zeros` copied into place.

use crate::device::Device;
use crate::dtype::DType;
use crate::error::{fmt_shape, KernelError, Result};
use crate::tensor::{HostStorage, Tensor};

/// A block position or size: (rows, cols).
pub type At = (usize, usize);

fn same_device(op: &'static str, a: &Tensor, b: &Tensor) -> Result<()> {
    if a.device() != b.device() {
        return Err(KernelError::DeviceMismatch { op, a: a.device().name(), b: b.device().name() });
    }
    Ok(())
}

fn copy_slice<T: Copy>(src: &[T], s_cols: usize, dst: &mut [T], d_cols: usize, s_at: At, d_at: At, size: At) {
    for r in 0..size.0 {
        let s0 = (s_at.0 + r) * s_cols + s_at.1;
        let d0 = (d_at.0 + r) * d_cols + d_at.1;
        dst[d0..d0 + size.1].copy_from_slice(&src[s0..s0 + size.1]);
    }
}

/// The CPU reference of `copy_block` on host storage of one dtype (bounds already checked).
pub fn copy_block_cpu(
    src: &HostStorage,
    s_cols: usize,
    dst: &mut HostStorage,
    d_cols: usize,
    s_at: At,
    d_at: At,
    size: At,
) -> Result<()> {
    match (src, dst) {
        (HostStorage::F32(s), HostStorage::F32(d)) => copy_slice(s, s_cols, d, d_cols, s_at, d_at, size),
        (HostStorage::Bf16(s), HostStorage::Bf16(d)) => copy_slice(s, s_cols, d, d_cols, s_at, d_at, size),
        (HostStorage::I32(s), HostStorage::I32(d)) => copy_slice(s, s_cols, d, d_cols, s_at, d_at, size),
        (HostStorage::U8(s), HostStorage::U8(d)) => copy_slice(s, s_cols, d, d_cols, s_at, d_at, size),
        (s, d) => {
            return Err(KernelError::Invalid {
                op: "copy_block",
                what: format!("src is {}, dst is {}", s.dtype(), d.dtype()),
            })
        }
    }
    Ok(())
}

/// `dst[d_at + (r, c)] = src[s_at + (r, c)]` for the block `size`; both 2-D, same dtype and device.
pub fn copy_block(dst: &mut Tensor, d_at: At, src: &Tensor, s_at: At, size: At) -> Result<()> {
    const OP: &str = "copy_block";
    let (sr, sc) = src.dims2(OP, "src")?;
    let (dr, dc) = dst.dims2(OP, "dst")?;
    same_device(OP, dst, src)?;
    if src.dtype() != dst.dtype() {
        return Err(KernelError::DType { op: OP, arg: "src", expected: dst.dtype().name(), found: src.dtype() });
    }
    let fits = |at: At, rows: usize, cols: usize| {
        at.0.checked_add(size.0).is_some_and(|e| e <= rows) && at.1.checked_add(size.1).is_some_and(|e| e <= cols)
    };
    if !fits(s_at, sr, sc) {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("block {size:?} at {s_at:?} is outside src {}", fmt_shape(src.dims())),
        });
    }
    if !fits(d_at, dr, dc) {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("block {size:?} at {d_at:?} is outside dst {}", fmt_shape(dst.dims())),
        });
    }
    if size.0 == 0 || size.1 == 0 {
        return Ok(());
    }
    if dst.device().is_cuda() {
        return cuda::copy2d(dst, dc, d_at, src, sc, s_at, size);
    }
    let s = src.host(OP)?;
    let d = dst.host_mut(OP)?;
    copy_block_cpu(s, sc, d, dc, s_at, d_at, size)
}

/// A copy of `x` on its own device (any shape; no host round trip on CUDA).
pub fn duplicate(x: &Tensor) -> Result<Tensor> {
    const OP: &str = "duplicate";
    let mut y = Tensor::zeros(x.dims(), x.dtype(), x.device())?;
    let n = x.len();
    if n == 0 {
        return Ok(y);
    }
    // Flat: one row of n elements.
    if x.device().is_cuda() {
        cuda::copy2d(&mut y, n, (0, 0), x, n, (0, 0), (1, n))?;
    } else {
        copy_block_cpu(x.host(OP)?, n, y.host_mut(OP)?, n, (0, 0), (0, 0), (1, n))?;
    }
    Ok(y)
}

/// Concatenates (tᵢ, c) blocks along rows → (Σtᵢ, c). At least one part; all of one dtype and device.
pub fn concat_rows(parts: &[&Tensor]) -> Result<Tensor> {
    const OP: &str = "concat_rows";
    let first = parts.first().ok_or_else(|| KernelError::Invalid { op: OP, what: "no parts".into() })?;
    let (_, c) = first.dims2(OP, "parts")?;
    let mut t = 0;
    for p in parts {
        let (pt, pc) = p.dims2(OP, "parts")?;
        if pc != c {
            return Err(KernelError::Shape {
                op: OP,
                arg: "parts",
                expected: format!("[_, {c}]"),
                found: fmt_shape(p.dims()),
            });
        }
        t += pt;
    }
    let mut out = Tensor::zeros(&[t, c], first.dtype(), first.device())?;
    let mut r = 0;
    for p in parts {
        let pt = p.dims()[0];
        copy_block(&mut out, (r, 0), p, (0, 0), (pt, c))?;
        r += pt;
    }
    Ok(out)
}

/// Concatenates (t, wᵢ) blocks along columns → (t, Σwᵢ). At least one part; all of one dtype and device.
pub fn concat_cols(parts: &[&Tensor]) -> Result<Tensor> {
    const OP: &str = "concat_cols";
    let first = parts.first().ok_or_else(|| KernelError::Invalid { op: OP, what: "no parts".into() })?;
    let (t, _) = first.dims2(OP, "parts")?;
    let mut c = 0;
    for p in parts {
        let (pt, w) = p.dims2(OP, "parts")?;
        if pt != t {
            return Err(KernelError::Shape {
                op: OP,
                arg: "parts",
                expected: format!("[{t}, _]"),
                found: fmt_shape(p.dims()),
            });
        }
        c += w;
    }
    let mut out = Tensor::zeros(&[t, c], first.dtype(), first.device())?;
    let mut col = 0;
    for p in parts {
        let w = p.dims()[1];
        copy_block(&mut out, (0, col), p, (0, 0), (t, w))?;
        col += w;
    }
    Ok(out)
}

/// Columns [a, b) of x (t, c) → (t, b − a).
pub fn slice_cols(x: &Tensor, a: usize, b: usize) -> Result<Tensor> {
    const OP: &str = "slice_cols";
    let (t, c) = x.dims2(OP, "x")?;
    if a > b || b > c {
        return Err(KernelError::Invalid { op: OP, what: format!("columns {a}..{b} of a {c}-column tensor") });
    }
    let mut out = Tensor::zeros(&[t, b - a], x.dtype(), x.device())?;
    copy_block(&mut out, (0, 0), x, (0, a), (t, b - a))?;
    Ok(out)
}

/// Rows [a, b) of x (t, c) → (b − a, c).
pub fn slice_rows(x: &Tensor, a: usize, b: usize) -> Result<Tensor> {
    const OP: &str = "slice_rows";
    let (t, c) = x.dims2(OP, "x")?;
    if a > b || b > t {
        return Err(KernelError::Invalid { op: OP, what: format!("rows {a}..{b} of a {t}-row tensor") });
    }
    let mut out = Tensor::zeros(&[b - a, c], x.dtype(), x.device())?;
    copy_block(&mut out, (0, 0), x, (a, 0), (b - a, c))?;
    Ok(out)
}

/// Splits x (t, Σw) into column blocks of widths `widths`: [(t, w₀), (t, w₁), ...] (the ViT qkv split).
pub fn split_cols(x: &Tensor, widths: &[usize]) -> Result<Vec<Tensor>> {
    const OP: &str = "split_cols";
    let (_, c) = x.dims2(OP, "x")?;
    let total: usize = widths.iter().sum();
    if total != c {
        return Err(KernelError::Shape {
            op: OP,
            arg: "x",
            expected: format!("[_, {total}]"),
            found: fmt_shape(x.dims()),
        });
    }
    let mut out = Vec::with_capacity(widths.len());
    let mut start = 0;
    for &w in widths {
        out.push(slice_cols(x, start, start + w)?);
        start += w;
    }
    Ok(out)
}

/// `x` converted to `dtype` on its own device (f32 ⇄ bf16 round to nearest even; a clone when equal).
/// On the CPU also i32/u8 → f32, as `Tensor::to_dtype`.
pub fn cast(x: &Tensor, dtype: DType) -> Result<Tensor> {
    if x.dtype() == dtype {
        return duplicate(x);
    }
    match x.device() {
        Device::Cpu => x.to_dtype(dtype),
        Device::Cuda(_) => crate::cuda::ops::cast(x, dtype),
    }
}

mod cuda {
    use cudarc::driver::{LaunchConfig, PushKernelArg};

    use super::At;
    use crate::cuda::launch::{drv, ptr, ptr_mut};
    use crate::dtype::DType;
    use crate::error::{KernelError, Result};
    use crate::tensor::Tensor;

    fn grid_1d(n: usize) -> LaunchConfig {
        let threads = 256u32;
        let blocks = n.div_ceil(threads as usize).clamp(1, 8192) as u32;
        LaunchConfig { grid_dim: (blocks, 1, 1), block_dim: (threads, 1, 1), shared_mem_bytes: 0 }
    }

    /// One `copy2d_<dtype>` launch on the serve stream. The caller checked dtypes, devices and bounds.
    pub(super) fn copy2d(
        dst: &mut Tensor,
        d_cols: usize,
        d_at: At,
        src: &Tensor,
        s_cols: usize,
        s_at: At,
        size: At,
    ) -> Result<()> {
        const OP: &str = "copy_block";
        let be = crate::cuda::ops::backend_of(OP, dst)?;
        let s = &be.stream;
        let k = be.kernels()?;
        let suffix = match src.dtype() {
            DType::F32 => "f32",
            DType::Bf16 => "bf16",
            DType::I32 => "i32",
            DType::U8 => "u8",
        };
        if dst.dtype() != src.dtype() {
            return Err(KernelError::DType { op: OP, arg: "dst", expected: src.dtype().name(), found: dst.dtype() });
        }
        let f = k.func(&format!("copy2d_{suffix}"))?;
        let n = size.0.checked_mul(size.1).filter(|&n| n <= i64::MAX as usize);
        let Some(n) = n else {
            return Err(KernelError::Invalid { op: OP, what: format!("block {size:?} too large") });
        };
        // Bounds again, in the launcher's own terms (element offsets of the last row's end).
        let last = |at: At, cols: usize, len: usize| (at.0 + size.0 - 1) * cols + at.1 + size.1 <= len;
        if !last(s_at, s_cols, src.len()) || !last(d_at, d_cols, dst.len()) {
            return Err(KernelError::Invalid { op: OP, what: "block outside a buffer".into() });
        }
        let sp = ptr(src, s)?;
        let dp = ptr_mut(dst, s)?;
        let (rows, cols) = (size.0 as i64, size.1 as i64);
        let (ss, so) = (s_cols as i64, (s_at.0 * s_cols + s_at.1) as i64);
        let (ds, dof) = (d_cols as i64, (d_at.0 * d_cols + d_at.1) as i64);
        // SAFETY: src and dst are distinct live device tensors (`&` and `&mut`) of the kernel's dtype; every
        // index the kernel forms, off + r·stride + c with r < rows, c < cols, is below the buffer's length
        // (checked just above).
        unsafe {
            s.launch_builder(f)
                .arg(&sp)
                .arg(&dp)
                .arg(&rows)
                .arg(&cols)
                .arg(&ss)
                .arg(&so)
                .arg(&ds)
                .arg(&dof)
                .launch(grid_1d(n))
        }
        .map_err(drv("launch copy2d"))?;
        Ok(())
    }
}
