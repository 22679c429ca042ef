//! Tensor-level CUDA entry points: what the op functions (`matmul`, `norm`, `activation`, ...) dispatch to
//! when their input lives on a GPU. Each performs the CPU op's shape checks (same error variants), checks
//! that every argument is on the same device, validates index lists against a host copy (so an out-of-range
//! index is the CPU op's `KernelError::Index`, not a silent zero row), allocates the output and calls the
//! launcher on the backend's serve stream.
//!
//! Output dtypes follow the input activations: f32 in, f32 out (as the CPU reference); bf16 in, bf16 out.
//! `embedding` returns f32 like the CPU op; `embedding_as` picks the output dtype.

use std::sync::Arc;

use half::bf16;

use crate::cuda::blas::{Epilogue, GemmShape, GemmTypes};
use crate::cuda::launch::{self, ptr, ptr_mut, Unary};
use crate::cuda_backend::{CudaBackend, StreamRole};
use crate::dtype::DType;
use crate::error::{fmt_shape, KernelError, Result};
use crate::tensor::{CudaStorage, HostStorage, Storage, Tensor};

/// The backend of a CUDA tensor.
pub(crate) fn backend_of(op: &'static str, t: &Tensor) -> Result<Arc<CudaBackend>> {
    t.device().cuda_backend(op).cloned()
}

/// Fails with `DeviceMismatch` unless every tensor in `others` lives where `first` does.
pub(crate) fn same_device(op: &'static str, first: &Tensor, others: &[&Tensor]) -> Result<()> {
    for t in others {
        if t.device() != first.device() {
            return Err(KernelError::DeviceMismatch { op, a: first.device().name(), b: t.device().name() });
        }
    }
    Ok(())
}

fn float_dtype(op: &'static str, arg: &'static str, t: &Tensor) -> Result<DType> {
    match t.dtype() {
        d @ (DType::F32 | DType::Bf16) => Ok(d),
        other => Err(KernelError::DType { op, arg, expected: "f32 or bf16", found: other }),
    }
}

fn host_i32(op: &'static str, arg: &'static str, t: &Tensor) -> Result<Vec<i32>> {
    match t.to_host_storage()? {
        HostStorage::I32(v) => Ok(v),
        h => Err(KernelError::DType { op, arg, expected: "i32", found: h.dtype() }),
    }
}

fn check_index(op: &'static str, arg: &'static str, idx: &[i32], len: usize) -> Result<()> {
    match idx.iter().find(|&&i| i < 0 || i as usize >= len) {
        Some(&i) => Err(KernelError::Index { op, arg, index: i as i64, len }),
        None => Ok(()),
    }
}

/// `x` converted to `dtype` on its GPU (a copy when the dtype already matches).
pub fn cast(x: &Tensor, dtype: DType) -> Result<Tensor> {
    let b = backend_of("cast", x)?;
    if x.dtype() == dtype {
        return x.to_device(x.device());
    }
    let mut y = Tensor::zeros(x.dims(), dtype, x.device())?;
    launch::cast(&*b.kernels()?, &b.stream, x, &mut y)?;
    Ok(y)
}

// ---------------------------------------------------------------------------------------------------------
// GEMM

/// `y = epilogue(x·Wᵀ + bias)` into `y` (t, n): x (t, k), W (n, k), bias (n).
/// Types: bf16·bf16 → bf16 or f32; f32·f32 → f32 (true f32); f32 x with bf16 W widens W to f32 in a
/// temporary (exact) and runs the f32 GEMM. A bias whose dtype differs from y's is converted first.
pub fn linear_into(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, y: &mut Tensor, epilogue: Epilogue) -> Result<()> {
    const OP: &str = "matmul";
    let (t, k) = x.dims2(OP, "x")?;
    let (n, kw) = w.dims2(OP, "w")?;
    if kw != k {
        return Err(KernelError::Shape { op: OP, arg: "w", expected: format!("[_, {k}]"), found: fmt_shape(w.dims()) });
    }
    if let Some(b) = bias {
        b.expect_dims(OP, "bias", &[n])?;
    }
    y.expect_dims(OP, "y", &[t, n])?;
    if epilogue.has_bias() != bias.is_some() {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("epilogue {epilogue:?} with bias {}", bias.is_some()),
        });
    }
    let mut others = vec![w, &*y];
    if let Some(b) = bias {
        others.push(b);
    }
    same_device(OP, x, &others)?;
    let be = backend_of(OP, x)?;
    let s = &be.stream;
    let (xd, wd, yd) = (float_dtype(OP, "x", x)?, float_dtype(OP, "w", w)?, float_dtype(OP, "y", y)?);
    if t == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        return fill_bias_rows(&be, bias, y, t, n, epilogue);
    }
    // Inputs in the GEMM's A/B type. f32 x with bf16 W keeps x in f32 (the CPU op's contract): W is
    // widened to f32 (exact) in a temporary and the GEMM runs in true f32.
    let w_cast;
    let (wg, types) = match (xd, wd, yd) {
        (DType::Bf16, DType::Bf16, DType::Bf16) => (w, GemmTypes::Bf16),
        (DType::Bf16, DType::Bf16, DType::F32) => (w, GemmTypes::Bf16ToF32),
        (DType::F32, DType::F32, DType::F32) => (w, GemmTypes::F32),
        (DType::F32, DType::Bf16, DType::F32) => {
            w_cast = cast(w, DType::F32)?;
            (&w_cast, GemmTypes::F32)
        }
        (xd, wd, yd) => {
            return Err(KernelError::Invalid {
                op: OP,
                what: format!(
                    "no CUDA GEMM for x {xd} · W {wd} → y {yd}: use bf16 x and W (y bf16 or f32), or f32 x with \
                     f32 or bf16 W (y f32)"
                ),
            })
        }
    };
    let bias_cast;
    let bias = match bias {
        Some(b) if b.dtype() != yd => {
            bias_cast = cast(b, yd)?;
            Some(&bias_cast)
        }
        other => other,
    };
    let blas = be.blas(StreamRole::Serve)?;
    let (xp, wp) = (ptr(x, s)?, ptr(wg, s)?);
    let bp = match bias {
        Some(b) => ptr(b, s)?,
        None => 0,
    };
    let yp = ptr_mut(y, s)?;
    // SAFETY: x (t·k), W (n·k), bias (n) and y (t·n) are live device tensors of the types `types` names
    // (checked above), y is a distinct tensor from the inputs, and the handle's stream is the serve stream
    // on which every tensor of the tensor API is allocated.
    unsafe { blas.linear_raw(types, GemmShape { t, k, n }, epilogue, xp, wp, bp, yp) }
}

/// k = 0: y = epilogue(bias) broadcast over rows, or zeros.
fn fill_bias_rows(
    be: &CudaBackend,
    bias: Option<&Tensor>,
    y: &mut Tensor,
    t: usize,
    n: usize,
    epi: Epilogue,
) -> Result<()> {
    let mut rows = match bias {
        Some(b) => {
            let b2 = b.to_device(b.device())?.reshape(&[1, n])?;
            let idx = Tensor::from_i32(&[t], vec![0; t])?.to_device(y.device())?;
            gather_rows_as(&b2, &idx, y.dtype())?
        }
        None => Tensor::zeros(&[t, n], y.dtype(), y.device())?,
    };
    if matches!(epi, Epilogue::BiasGeluTanh | Epilogue::GeluTanh) {
        // gelu_tanh(0) = 0 and for the bias rows the tanh form is applied on the host (edge case only).
        let v: Vec<f32> = rows.to_vec_f32()?.into_iter().map(gelu_tanh).collect();
        rows = host_to(&v, &[t, n], y.dtype())?.to_device(y.device())?;
    }
    let s = &be.stream;
    let map = |e| KernelError::Cuda { during: "memcpy_dtod", message: format!("{e}") };
    match (y.storage_mut(), rows.storage()) {
        (Storage::Cuda(CudaStorage::F32(dst)), Storage::Cuda(CudaStorage::F32(src))) => {
            s.memcpy_dtod(src, dst).map_err(map)
        }
        (Storage::Cuda(CudaStorage::Bf16(dst)), Storage::Cuda(CudaStorage::Bf16(src))) => {
            s.memcpy_dtod(src, dst).map_err(map)
        }
        _ => Err(KernelError::Invalid { op: "matmul", what: "k = 0 fill: dtype mismatch".into() }),
    }
}

/// tanh-approximate GELU (what cuBLASLt's GELU epilogue computes).
pub fn gelu_tanh(x: f32) -> f32 {
    0.5 * x * (1.0 + (0.797_884_6 * (x + 0.044715 * x * x * x)).tanh())
}

fn host_to(v: &[f32], dims: &[usize], dtype: DType) -> Result<Tensor> {
    match dtype {
        DType::Bf16 => Tensor::from_bf16(dims, v.iter().map(|&x| bf16::from_f32(x)).collect()),
        _ => Tensor::from_f32(dims, v.to_vec()),
    }
}

/// `x·Wᵀ (+ bias)` into y (CPU contract of `matmul::matmul_into`).
pub fn matmul_into(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, y: &mut Tensor) -> Result<()> {
    linear_into(x, w, bias, y, if bias.is_some() { Epilogue::Bias } else { Epilogue::None })
}

/// `x·Wᵀ (+ bias)`, allocating y: f32 for f32 x, bf16 for bf16 x.
pub fn matmul(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    const OP: &str = "matmul";
    let (t, _) = x.dims2(OP, "x")?;
    let (n, _) = w.dims2(OP, "w")?;
    let mut y = Tensor::zeros(&[t, n], float_dtype(OP, "x", x)?, x.device())?;
    matmul_into(x, w, bias, &mut y)?;
    Ok(y)
}

// ---------------------------------------------------------------------------------------------------------
// norms and elementwise

pub fn layernorm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    const OP: &str = "layernorm";
    let (rows, cols) = x.dims2(OP, "x")?;
    w.expect_dims(OP, "weight", &[cols])?;
    b.expect_dims(OP, "bias", &[cols])?;
    same_device(OP, x, &[w, b])?;
    let be = backend_of(OP, x)?;
    let mut y = Tensor::zeros(&[rows, cols], float_dtype(OP, "x", x)?, x.device())?;
    launch::layernorm(&*be.kernels()?, &be.stream, x, w, b, &mut y, eps)?;
    Ok(y)
}

pub fn rmsnorm(x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    const OP: &str = "rmsnorm";
    let (rows, cols) = x.dims2(OP, "x")?;
    w.expect_dims(OP, "weight", &[cols])?;
    same_device(OP, x, &[w])?;
    let be = backend_of(OP, x)?;
    let mut y = Tensor::zeros(&[rows, cols], float_dtype(OP, "x", x)?, x.device())?;
    launch::rmsnorm(&*be.kernels()?, &be.stream, x, w, &mut y, eps)?;
    Ok(y)
}

/// Fused `x += r; y = rmsnorm(x)·w` (see `cuda::fused::add_rmsnorm` for the device-generic form).
pub fn add_rmsnorm(x: &mut Tensor, r: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    const OP: &str = "add_rmsnorm";
    let (rows, cols) = x.dims2(OP, "x")?;
    r.expect_dims(OP, "r", &[rows, cols])?;
    w.expect_dims(OP, "weight", &[cols])?;
    same_device(OP, x, &[r, w])?;
    let be = backend_of(OP, x)?;
    let mut y = Tensor::zeros(&[rows, cols], float_dtype(OP, "x", x)?, x.device())?;
    launch::add_rmsnorm(&*be.kernels()?, &be.stream, x, r, w, &mut y, eps)?;
    Ok(y)
}

pub fn gelu_inplace(x: &mut Tensor) -> Result<()> {
    let be = backend_of("gelu", x)?;
    launch::unary_inplace(&*be.kernels()?, &be.stream, Unary::Gelu, x)
}

pub fn relu_inplace(x: &mut Tensor) -> Result<()> {
    let be = backend_of("relu", x)?;
    launch::unary_inplace(&*be.kernels()?, &be.stream, Unary::Relu, x)
}

fn same_shape(op: &'static str, arg: &'static str, a: &Tensor, b: &Tensor) -> Result<()> {
    if a.dims() != b.dims() {
        return Err(KernelError::Shape { op, arg, expected: fmt_shape(a.dims()), found: fmt_shape(b.dims()) });
    }
    Ok(())
}

pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    const OP: &str = "swiglu";
    same_shape(OP, "up", gate, up)?;
    same_device(OP, gate, &[up])?;
    let be = backend_of(OP, gate)?;
    let mut y = Tensor::zeros(gate.dims(), float_dtype(OP, "gate", gate)?, gate.device())?;
    launch::swiglu(&*be.kernels()?, &be.stream, gate, up, &mut y)?;
    Ok(y)
}

pub fn add_inplace(x: &mut Tensor, r: &Tensor) -> Result<()> {
    const OP: &str = "add";
    same_shape(OP, "r", x, r)?;
    same_device(OP, x, &[r])?;
    let be = backend_of(OP, x)?;
    launch::add_inplace(&*be.kernels()?, &be.stream, x, r)
}

pub fn layerscale_inplace(x: &mut Tensor, gamma: &Tensor) -> Result<()> {
    const OP: &str = "layerscale";
    let (_, cols) = x.dims2(OP, "x")?;
    gamma.expect_dims(OP, "gamma", &[cols])?;
    same_device(OP, x, &[gamma])?;
    let be = backend_of(OP, x)?;
    launch::layerscale_inplace(&*be.kernels()?, &be.stream, x, gamma, cols)
}

// ---------------------------------------------------------------------------------------------------------
// rope, gather/scatter/embedding, image, top-k

pub fn rope_inplace(x: &mut Tensor, pos: &Tensor, heads: usize, theta: f32) -> Result<()> {
    const OP: &str = "rope";
    let (rows, cols) = x.dims2(OP, "x")?;
    if heads == 0 || cols % heads != 0 || cols == 0 || !(cols / heads).is_multiple_of(2) {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("{cols} columns do not split into {heads} heads of even, non-zero size"),
        });
    }
    pos.expect_dims(OP, "pos", &[rows])?;
    same_device(OP, x, &[pos])?;
    if pos.dtype() != DType::I32 {
        return Err(KernelError::DType { op: OP, arg: "pos", expected: "i32", found: pos.dtype() });
    }
    let be = backend_of(OP, x)?;
    let inv =
        Tensor::from_f32(&[cols / heads / 2], crate::rope::inv_freq(cols / heads, theta))?.to_device(x.device())?;
    launch::rope_inplace(&*be.kernels()?, &be.stream, x, pos, &inv, heads)
}

/// `out[j] = x[idx[j]]` with out's dtype `dtype`.
pub fn gather_rows_as(x: &Tensor, idx: &Tensor, dtype: DType) -> Result<Tensor> {
    const OP: &str = "gather_rows";
    let (n, c) = x.dims2(OP, "x")?;
    same_device(OP, x, &[idx])?;
    let ids = host_i32(OP, "idx", idx)?;
    check_index(OP, "idx", &ids, n)?;
    let be = backend_of(OP, x)?;
    let mut out = Tensor::zeros(&[ids.len(), c], dtype, x.device())?;
    launch::gather_rows(&*be.kernels()?, &be.stream, x, idx, &mut out)?;
    Ok(out)
}

pub fn gather_rows(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    gather_rows_as(x, idx, float_dtype("gather_rows", "x", x)?)
}

pub fn scatter_rows(dst: &mut Tensor, src: &Tensor, idx: &Tensor) -> Result<()> {
    const OP: &str = "scatter_rows";
    let (n, c) = dst.dims2(OP, "dst")?;
    same_device(OP, dst, &[src, idx])?;
    let ids = host_i32(OP, "idx", idx)?;
    src.expect_dims(OP, "src", &[ids.len(), c])?;
    check_index(OP, "idx", &ids, n)?;
    let be = backend_of(OP, dst)?;
    launch::scatter_rows(&*be.kernels()?, &be.stream, dst, src, idx)
}

/// Embedding lookup with the output dtype `dtype` (bf16 for the bf16 forward).
pub fn embedding_as(table: &Tensor, ids: &Tensor, dtype: DType) -> Result<Tensor> {
    const OP: &str = "embedding";
    let (vocab, c) = table.dims2(OP, "table")?;
    same_device(OP, table, &[ids])?;
    let v = host_i32(OP, "ids", ids)?;
    check_index(OP, "ids", &v, vocab)?;
    float_dtype(OP, "table", table)?;
    let be = backend_of(OP, table)?;
    let mut out = Tensor::zeros(&[v.len(), c], dtype, table.device())?;
    launch::gather_rows(&*be.kernels()?, &be.stream, table, ids, &mut out)?;
    Ok(out)
}

/// Embedding lookup, f32 out (the CPU op's contract).
pub fn embedding(table: &Tensor, ids: &Tensor) -> Result<Tensor> {
    embedding_as(table, ids, DType::F32)
}

pub fn im2col(img: &Tensor, patch: usize) -> Result<Tensor> {
    const OP: &str = "im2col";
    let (c, h, w) = crate::patch::im2col_dims(img, patch)?;
    let be = backend_of(OP, img)?;
    let mut out =
        Tensor::zeros(&[(h / patch) * (w / patch), c * patch * patch], float_dtype(OP, "img", img)?, img.device())?;
    launch::im2col(&*be.kernels()?, &be.stream, img, patch, &mut out)?;
    Ok(out)
}

/// u8 (H, W, C) → (C, H, W) `(v/255 − mean[c]) / std[c]` in `dtype`. mean/std are host slices.
pub fn normalize_hwc_u8(img: &Tensor, mean: &[f32], std: &[f32], dtype: DType) -> Result<Tensor> {
    const OP: &str = "normalize_hwc_u8";
    let (h, w, c) = match img.dims()[..] {
        [h, w, c] => (h, w, c),
        _ => {
            return Err(KernelError::Shape {
                op: OP,
                arg: "img",
                expected: "[H, W, C]".into(),
                found: format!("{:?}", img.dims()),
            })
        }
    };
    if mean.len() != c || std.len() != c {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("{} means and {} stds for {c} channels", mean.len(), std.len()),
        });
    }
    let be = backend_of(OP, img)?;
    let dev = img.device();
    let (m, sd) =
        (Tensor::from_f32(&[c], mean.to_vec())?.to_device(dev)?, Tensor::from_f32(&[c], std.to_vec())?.to_device(dev)?);
    let mut out = Tensor::zeros(&[c, h, w], dtype, dev)?;
    launch::normalize_hwc_u8(&*be.kernels()?, &be.stream, img, &m, &sd, &mut out)?;
    Ok(out)
}

/// `image::center_crop_tf` on CUDA (the caller checked the image and `area`): the crop_normalize2 kernel with
/// no normalised outputs; equal to the CPU op bit for bit.
pub fn center_crop_tf(img: &Tensor, h: usize, w: usize, area: f32) -> Result<Tensor> {
    const OP: &str = "center_crop_tf";
    let be = backend_of(OP, img)?;
    let dev = img.device();
    let taps = crate::image::center_crop_taps(h, w, area);
    let itab = Tensor::from_i32(&[taps.itab.len()], taps.itab)?.to_device(dev)?;
    let ftab = Tensor::from_f32(&[taps.ftab.len()], taps.ftab)?.to_device(dev)?;
    let mut out = Tensor::zeros(&[h, w, 3], DType::U8, dev)?;
    let s = &be.stream;
    let kernels = be.kernels()?;
    let ops = crate::cuda::raw::RawOps::new(&kernels, s, DType::F32)?;
    let (ip, op, tp, fp) = (ptr(img, s)?, ptr_mut(&mut out, s)?, ptr(&itab, s)?, ptr(&ftab, s)?);
    // SAFETY: img holds h·w·3 u8 (checked by the caller), out h·w·3 u8, itab 2h + 2w i32 and ftab h + w f32
    // (center_crop_taps); the normalised outputs are skipped (null).
    unsafe { ops.crop_normalize2(ip, op, (tp, fp), (0, 0, 0), (0, 0, 0), h, w, 1)? };
    Ok(out)
}

/// `image::resize_u8` on CUDA (the caller checked the image and the sizes): a horizontal and a vertical pass of the
/// resize_axis_u8 kernel over the CPU's tap tables, each skipped where its size does not change; equal to the CPU op
/// bit for bit. The tables go up with the image (a few KB).
pub fn resize_u8(img: &Tensor, (h, w): (usize, usize), (oh, ow): (usize, usize)) -> Result<Tensor> {
    const OP: &str = "resize_u8";
    let be = backend_of(OP, img)?;
    let dev = img.device();
    if (h, w) == (oh, ow) {
        return img.to_device(dev); // an exact copy, as on the CPU
    }
    let s = &be.stream;
    let kernels = be.kernels()?;
    let ops = crate::cuda::raw::RawOps::new(&kernels, s, DType::F32)?;
    let tables = |n_in: usize, n_out: usize| -> Result<[Tensor; 3]> {
        let t = crate::image::resize_taps(n_in, n_out);
        let up = |v: Vec<i32>| Tensor::from_i32(&[v.len()], v)?.to_device(dev);
        Ok([up(t.start)?, up(t.at)?, up(t.k)?])
    };
    let ptrs = |t: &[Tensor; 3]| -> Result<(u64, u64, u64)> { Ok((ptr(&t[0], s)?, ptr(&t[1], s)?, ptr(&t[2], s)?)) };
    let mut out = Tensor::zeros(&[oh, ow, 3], DType::U8, dev)?;
    // Horizontal pass (h, w, 3) → (h, ow, 3), into `out` when the height stays; its tables and `mid` live until the
    // vertical pass is queued, as center_crop_tf's tables do until its launch.
    let (mut src, mut mid, mut h_tabs) = (ptr(img, s)?, None, None);
    if w != ow {
        let tabs = h_tabs.insert(tables(w, ow)?);
        let dst = match h == oh {
            true => ptr_mut(&mut out, s)?,
            false => ptr_mut(mid.insert(Tensor::zeros(&[h, ow, 3], DType::U8, dev)?), s)?,
        };
        // SAFETY: img holds h·w·3 u8 (checked by the caller), dst h·ow·3 u8, the tables resize_taps(w, ow)'s
        // (ow, ow + 1 and at[ow] i32), all on this stream.
        unsafe { ops.resize_axis_u8(src, dst, ptrs(tabs)?, h, w, ow, 3)? };
        src = dst;
    }
    if h != oh {
        let tabs = tables(h, oh)?;
        // SAFETY: src holds h·ow·3 u8 (the horizontal pass's output, or img when the width stays), out oh·ow·3 u8,
        // the tables resize_taps(h, oh)'s.
        unsafe { ops.resize_axis_u8(src, ptr_mut(&mut out, s)?, ptrs(&tabs)?, 1, h, oh, ow * 3)? };
    }
    drop((mid, h_tabs));
    Ok(out)
}

/// The CPU contract of `image::normalize_u8`: u8 (H, W, 3) → f32 (3, H, W), same checks and errors.
pub fn normalize_u8(img: &Tensor, mean: [f32; 3], std: [f32; 3]) -> Result<Tensor> {
    const OP: &str = "normalize_u8";
    if !matches!(img.dims(), [_, _, 3]) {
        return Err(KernelError::Shape {
            op: OP,
            arg: "img",
            expected: "[H, W, 3]".into(),
            found: fmt_shape(img.dims()),
        });
    }
    if img.dtype() != DType::U8 {
        return Err(KernelError::DType { op: OP, arg: "img", expected: "u8", found: img.dtype() });
    }
    if mean.iter().any(|m| !m.is_finite()) || std.iter().any(|s| !s.is_finite() || *s == 0.0) {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("mean {mean:?} / std {std:?} must be finite, std non-zero"),
        });
    }
    normalize_hwc_u8(img, &mean, &std, DType::F32)
}

/// Top-k on the CPU: copies the scores back (f32 or bf16), runs the reference, uploads the kept positions.
pub fn topk(scores: &Tensor, k: usize) -> Result<Tensor> {
    const OP: &str = "topk";
    float_dtype(OP, "scores", scores)?;
    let s = scores.to_vec_f32()?;
    if scores.dims().len() != 1 || k > s.len() {
        return Err(KernelError::Invalid { op: OP, what: format!("k = {k} for scores of shape {:?}", scores.dims()) });
    }
    Tensor::from_i32(&[k], crate::topk::topk_cpu(&s, k))?.to_device(scores.device())
}
