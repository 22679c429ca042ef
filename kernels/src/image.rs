//! Image preprocessing on u8 HWC RGB frames: antialiased bilinear resize (PIL's algorithm, to the bit),
//! per-channel normalisation into the CHW f32 layout the patch embedding reads, and TensorFlow's
//! `crop_and_resize` centre crop used by the OpenVLA-OFT LIBERO eval (reference/openvla_oft.md §1.1).
//!
//!   resize_u8(img u8 (H, W, 3), out_h, out_w)            -> u8 (out_h, out_w, 3)   (CPU and CUDA, the same bits)
//!   normalize_u8(img u8 (H, W, 3), mean [3], std [3])     -> f32 (3, H, W)
//!   center_crop_tf(img u8 (H, W, 3), area)                -> u8 (H, W, 3)
//!
//! Golden values from Pillow and TensorFlow live in `kernels/golden/image_golden.rs`, made by
//! `kernels/golden/make_image_golden.py`.

use rayon::prelude::*;

use crate::dtype::DType;
use crate::error::{fmt_shape, KernelError, Result};
use crate::tensor::Tensor;

/// Checks a u8 (H, W, 3) image on any device and returns (H, W).
fn hwc3_dims(op: &'static str, img: &Tensor) -> Result<(usize, usize)> {
    let (h, w) = match img.dims()[..] {
        [h, w, 3] => (h, w),
        _ => {
            return Err(KernelError::Shape {
                op,
                arg: "img",
                expected: "[H, W, 3]".into(),
                found: fmt_shape(img.dims()),
            })
        }
    };
    if img.dtype() != DType::U8 {
        return Err(KernelError::DType { op, arg: "img", expected: "u8", found: img.dtype() });
    }
    Ok((h, w))
}

/// Checks a u8 (H, W, 3) host image and returns (H, W) and its bytes.
fn hwc3<'a>(op: &'static str, img: &'a Tensor) -> Result<(usize, usize, &'a [u8])> {
    let (h, w) = hwc3_dims(op, img)?;
    Ok((h, w, img.u8s(op, "img")?))
}

// ---------------------------------------------------------------------------------------------------------
// resize: Pillow's `ImagingResample` with the BILINEAR (triangle) filter, 8-bit path.

/// Fixed-point bits of Pillow's 8-bit resampler (`PRECISION_BITS = 32 − 8 − 2`).
const PRECISION_BITS: u32 = 22;

/// The taps of every output sample along one axis, flat: sample i reads inputs `start[i]..start[i] + len(i)`
/// with the fixed-point weights `k[at[i]..at[i + 1]]`.
struct AxisTaps {
    start: Vec<usize>,
    at: Vec<usize>,
    k: Vec<i32>,
}

impl AxisTaps {
    /// Sample i's first input index and weights.
    #[inline]
    fn of(&self, i: usize) -> (usize, &[i32]) {
        (self.start[i], &self.k[self.at[i]..self.at[i + 1]])
    }
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for the triangle filter (support 1):
///   scale = in/out, fs = max(scale, 1), support = fs, center = (i + 0.5)·scale,
///   taps x ∈ [trunc(center − support + 0.5), trunc(center + support + 0.5)) ∩ [0, in),
///   w(x) = max(0, 1 − |(x − center + 0.5)/fs|), normalised to sum 1 (f64), then round(w·2²²) to integers.
/// When downscaling (scale > 1) the triangle is stretched by the scale factor: that is the antialiasing.
/// The weights are ≥ 0 and sum to 2²² ± taps/2, so an accumulator of 2²¹ + 255 · Σk stays below 2³¹: Pillow's
/// own `int` accumulators, and ours, are exact.
fn precompute_taps(in_size: usize, out_size: usize) -> AxisTaps {
    let scale = in_size as f64 / out_size as f64;
    let fs = scale.max(1.0);
    let support = fs;
    let one = (1u64 << PRECISION_BITS) as f64;
    let mut taps = AxisTaps { start: Vec::with_capacity(out_size), at: vec![0], k: Vec::new() };
    let mut w = Vec::new();
    for i in 0..out_size {
        let center = (i as f64 + 0.5) * scale;
        // `as i64` truncates toward zero like C's (int) cast.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64).max(xmin as i64) as usize;
        w.clear();
        w.extend((xmin..xmax).map(|x| {
            let t = ((x as f64 - center + 0.5) / fs).abs();
            if t < 1.0 {
                1.0 - t
            } else {
                0.0
            }
        }));
        let ww: f64 = w.iter().sum();
        taps.k.extend(w.iter().map(|&v| {
            let v = if ww != 0.0 { v / ww } else { v };
            if v < 0.0 {
                (-0.5 + v * one) as i32
            } else {
                (0.5 + v * one) as i32
            }
        }));
        taps.start.push(xmin);
        taps.at.push(taps.k.len());
    }
    taps
}

/// The taps of one resize axis as flat i32 tables for the CUDA pass (cuda/image.cu resize_axis_u8): output
/// sample i reads inputs `start[i]..` with the weights `k[at[i]..at[i + 1]]` (`at` has n_out + 1 entries).
pub struct ResizeTaps {
    pub start: Vec<i32>,
    pub at: Vec<i32>,
    pub k: Vec<i32>,
}

/// `ResizeTaps` of the axis `n_in` → `n_out` (both ≥ 1): the CPU resize's own weights.
pub fn resize_taps(n_in: usize, n_out: usize) -> ResizeTaps {
    let t = precompute_taps(n_in, n_out);
    ResizeTaps {
        start: t.start.iter().map(|&v| v as i32).collect(),
        at: t.at.iter().map(|&v| v as i32).collect(),
        k: t.k,
    }
}

/// Pillow's `clip8`: fixed-point accumulator → u8 (255 from 2³⁰ up, 0 at or below 0, else acc >> 22), written
/// as a clamp so that the passes' loops have no branch.
#[inline]
fn clip8(acc: i32) -> u8 {
    (acc.clamp(0, (1i32 << PRECISION_BITS << 8) - 1) >> PRECISION_BITS) as u8
}

/// Resizes a u8 (H, W, 3) RGB image to (out_h, out_w, 3): bilinear, antialiased when downscaling, exactly
/// as Pillow's `Image.resize((out_w, out_h), Image.BILINEAR)` on an RGB image (horizontal pass first into
/// a u8 intermediate, then vertical; integer accumulation with 22 fractional bits, round half up). A pass
/// whose size does not change is skipped, so the same size is an exact copy.
///
/// Rows in parallel (rayon). The vertical pass adds whole input rows into a row of i32 accumulators, so it reads
/// memory in order and the compiler can vectorise it; the taps are flat tables.
pub fn resize_u8(img: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    const OP: &str = "resize_u8";
    let (h, w) = hwc3_dims(OP, img)?;
    if h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        return Err(KernelError::Invalid { op: OP, what: format!("cannot resize a {h}x{w} image to {out_h}x{out_w}") });
    }
    if img.device().is_cuda() {
        return crate::cuda::ops::resize_u8(img, (h, w), (out_h, out_w));
    }
    let (_, _, src) = hwc3(OP, img)?;
    let half = 1i32 << (PRECISION_BITS - 1);
    // Horizontal pass: (h, w, 3) -> (h, out_w, 3).
    let horiz: Vec<u8> = if out_w == w {
        src.to_vec()
    } else {
        let taps = precompute_taps(w, out_w);
        let mut tmp = vec![0u8; h * out_w * 3];
        tmp.par_chunks_exact_mut(out_w * 3).zip(src.par_chunks_exact(w * 3)).for_each(|(orow, irow)| {
            for (ox, o) in orow.chunks_exact_mut(3).enumerate() {
                let (start, k) = taps.of(ox);
                let px = &irow[start * 3..(start + k.len()) * 3];
                let (mut r, mut g, mut b) = (half, half, half);
                for (p, &kj) in px.chunks_exact(3).zip(k) {
                    r += p[0] as i32 * kj;
                    g += p[1] as i32 * kj;
                    b += p[2] as i32 * kj;
                }
                o[0] = clip8(r);
                o[1] = clip8(g);
                o[2] = clip8(b);
            }
        });
        tmp
    };
    // Vertical pass: (h, out_w, 3) -> (out_h, out_w, 3), a row of accumulators per output row.
    let out: Vec<u8> = if out_h == h {
        horiz
    } else {
        let taps = precompute_taps(h, out_h);
        let row = out_w * 3;
        let mut out = vec![0u8; out_h * row];
        out.par_chunks_exact_mut(row).enumerate().for_each_init(
            || vec![0i32; row],
            |acc, (y, orow)| {
                let (start, k) = taps.of(y);
                acc.fill(half);
                for (j, &kj) in k.iter().enumerate() {
                    let irow = &horiz[(start + j) * row..][..row];
                    for (a, &p) in acc.iter_mut().zip(irow) {
                        *a += p as i32 * kj;
                    }
                }
                for (o, &a) in orow.iter_mut().zip(acc.iter()) {
                    *o = clip8(a);
                }
            },
        );
        out
    };
    Tensor::from_u8(&[out_h, out_w, 3], out)
}

// ---------------------------------------------------------------------------------------------------------
// normalize

/// `out[c, y, x] = (img[y, x, c] / 255 − mean[c]) / std[c]` in f32, exactly torchvision's
/// `normalize(to_tensor(img), mean, std)`: u8 (H, W, 3) HWC → f32 (3, H, W) CHW. NaN/inf cannot come from
/// u8 input; a non-finite or zero `std` or a non-finite `mean` is rejected.
pub fn normalize_u8(img: &Tensor, mean: [f32; 3], std: [f32; 3]) -> Result<Tensor> {
    if img.device().is_cuda() {
        return crate::cuda::ops::normalize_u8(img, mean, std);
    }
    const OP: &str = "normalize_u8";
    let (h, w, src) = hwc3(OP, img)?;
    if mean.iter().any(|m| !m.is_finite()) || std.iter().any(|s| !s.is_finite() || *s == 0.0) {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("mean {mean:?} / std {std:?} must be finite, std non-zero"),
        });
    }
    let plane = h * w;
    let mut out = vec![0.0f32; 3 * plane];
    // One chunk per (channel, image row): (3·H) chunks of W.
    out.par_chunks_mut(w.max(1)).enumerate().for_each(|(ci, orow)| {
        let (c, y) = (ci / h.max(1), ci % h.max(1));
        for (x, o) in orow.iter_mut().enumerate() {
            *o = (src[(y * w + x) * 3 + c] as f32 / 255.0 - mean[c]) / std[c];
        }
    });
    Tensor::from_f32(&[3, h, w], out)
}

// ---------------------------------------------------------------------------------------------------------
// center crop, TensorFlow's way

/// The centred box TensorFlow builds for `area`, computed in f32 as the OFT eval does:
/// side = clip(√area, 0, 1), y1 = x1 = (1 − side)/2, y2 = x2 = y1 + side (= 1 − y1 for area 0.9).
/// Returns [y1, x1, y2, x2] in normalised coordinates.
pub fn tf_center_box(area: f32) -> [f32; 4] {
    let side = area.sqrt().clamp(0.0, 1.0);
    let off = (1.0 - side) / 2.0;
    [off, off, off + side, off + side]
}

/// TensorFlow's sample coordinate along one axis (`crop_and_resize_op.cc`), all in f32:
///   scale = (b2 − b1)·(size − 1)/(crop − 1)                     (crop > 1)
///   in(i) = b1·(size − 1) + i·scale                              (crop > 1)
///   in(i) = 0.5·(b1 + b2)·(size − 1)                             (crop = 1)
/// Returns, per output index, None when in(i) falls outside [0, size − 1] (TF extrapolates with 0), or
/// (floor index, ceil index, lerp = in − floor).
fn tf_axis(b1: f32, b2: f32, size: usize, crop: usize) -> Vec<Option<(usize, usize, f32)>> {
    let last = (size - 1) as f32;
    let scale = if crop > 1 { (b2 - b1) * last / (crop - 1) as f32 } else { 0.0 };
    (0..crop)
        .map(|i| {
            let v = if crop > 1 { b1 * last + i as f32 * scale } else { (0.5 * (b1 + b2) as f64 * last as f64) as f32 };
            if !(0.0..=last).contains(&v) {
                return None;
            }
            let lo = v.floor();
            Some((lo as usize, v.ceil() as usize, v - lo))
        })
        .collect()
}

/// The per-axis samples of `center_crop_tf` on an (h, w) image as flat tables for the CUDA kernel
/// (cuda/image.cu crop_normalize2): `itab` = [t (h), b (h), l (w), r (w)] with −1 where the sample falls
/// outside the image, `ftab` = [ly (h), lx (w)].
pub struct CropTaps {
    pub itab: Vec<i32>,
    pub ftab: Vec<f32>,
}

/// `CropTaps` of the centre crop with `area` (in (0, 1]) on an (h, w) image, h, w ≥ 1.
pub fn center_crop_taps(h: usize, w: usize, area: f32) -> CropTaps {
    let [y1, x1, y2, x2] = tf_center_box(area);
    let (ys, xs) = (tf_axis(y1, y2, h, h), tf_axis(x1, x2, w, w));
    let idx = |a: &[Option<(usize, usize, f32)>], hi: bool| -> Vec<i32> {
        a.iter().map(|t| t.map_or(-1, |(lo, up, _)| if hi { up as i32 } else { lo as i32 })).collect()
    };
    let lerp =
        |a: &[Option<(usize, usize, f32)>]| -> Vec<f32> { a.iter().map(|t| t.map_or(0.0, |(_, _, l)| l)).collect() };
    let mut itab = idx(&ys, false);
    itab.extend(idx(&ys, true));
    itab.extend(idx(&xs, false));
    itab.extend(idx(&xs, true));
    let mut ftab = lerp(&ys);
    ftab.extend(lerp(&xs));
    CropTaps { itab, ftab }
}

/// Reproduces the OFT LIBERO eval's centre crop on a u8 (H, W, 3) image (output the same size):
///
/// 1. f = u8 · (1/255) in f32 (`tf.image.convert_image_dtype`);
/// 2. `tf.image.crop_and_resize(f, box, crop = (H, W), method = "bilinear")` with box = `tf_center_box(area)`
///    = [y1, x1, y2, x2], y1 = x1 = (1 − √area)/2, y2 = x2 = y1 + √area; per output row y (crop height H > 1),
///    in f32 and in TF's operation order (a sample outside [0, H − 1] would take TF's extrapolation value 0;
///    a box inside [0, 1] never does):
/// 3. clip to [0, 1], then `convert_image_dtype(..., uint8, saturate=True)`: trunc(clamp(v·255.5, 0, 255)).
///
/// ```text
/// in_y   = y1·(H − 1) + y·[(y2 − y1)·(H − 1)/(H − 1)]      (crop height 1: in_y = 0.5·(y1 + y2)·(H − 1))
/// t = floor(in_y), b = ceil(in_y), ly = in_y − t          (same for x: l, r, lx)
/// top    = f[t, l] + (f[t, r] − f[t, l])·lx
/// bottom = f[b, l] + (f[b, r] − f[b, l])·lx
/// out    = top + (bottom − top)·ly
/// ```
///
/// `area` must be in (0, 1]; 1 is an identity.
pub fn center_crop_tf(img: &Tensor, area: f32) -> Result<Tensor> {
    const OP: &str = "center_crop_tf";
    if !(area > 0.0 && area <= 1.0) {
        return Err(KernelError::Invalid { op: OP, what: format!("area {area} must be in (0, 1]") });
    }
    if img.device().is_cuda() {
        let (h, w) = hwc3_dims(OP, img)?;
        if h == 0 || w == 0 {
            return Err(KernelError::Invalid { op: OP, what: format!("cannot crop a {h}x{w} image") });
        }
        return crate::cuda::ops::center_crop_tf(img, h, w, area);
    }
    let (h, w, src) = hwc3(OP, img)?;
    if h == 0 || w == 0 {
        return Err(KernelError::Invalid { op: OP, what: format!("cannot crop a {h}x{w} image") });
    }
    let [y1, x1, y2, x2] = tf_center_box(area);
    let (ys, xs) = (tf_axis(y1, y2, h, h), tf_axis(x1, x2, w, w));
    Tensor::from_u8(&[h, w, 3], crop_rows(src, w, &ys, &xs))
}

/// The CPU crop's arithmetic, one thread and separable: each source row a sample reads is lerped along x once
/// (`top` and `bottom` of the formula above are those rows' lerps), then each output row lerps two of them
/// along y. The same f32 operations in the same order as the per-pixel formula, so the same bits. It runs on
/// the serve path (VLA-Cache's pixel term crops the views while the vision graph runs), where a thread pool's
/// wake-up after the robot's idle window cost more than the work (2-core host: 0.86 ms a 224 view hot against
/// 1.53 ms after 200 ms idle; this form ≈ 0.1 ms).
fn crop_rows(src: &[u8], w: usize, ys: &[Option<(usize, usize, f32)>], xs: &[Option<(usize, usize, f32)>]) -> Vec<u8> {
    let inv255 = (1.0f64 / 255.0) as f32;
    let lut: Vec<f32> = (0..=255u8).map(|v| v as f32 * inv255).collect();
    let h = ys.len();
    // Per output column: the two source offsets (pixel · 3) and the weight; None columns stay 0.
    let cols: Vec<Option<(usize, usize, f32)>> = xs.iter().map(|t| t.map(|(l, r, lx)| (l * 3, r * 3, lx))).collect();
    let lerp_x = |y: usize, row: &mut [f32]| {
        let s = &src[y * w * 3..(y + 1) * w * 3];
        for (x, c) in cols.iter().enumerate() {
            let o = &mut row[x * 3..x * 3 + 3];
            match c {
                Some((l, r, lx)) => {
                    for k in 0..3 {
                        let (a, b) = (lut[s[l + k] as usize], lut[s[r + k] as usize]);
                        o[k] = a + (b - a) * lx;
                    }
                }
                None => o.fill(0.0),
            }
        }
    };
    // Two cached lerped rows (t and b of the current output row; consecutive output rows share them).
    let mut cache: [(usize, Vec<f32>); 2] = [(usize::MAX, vec![0.0; w * 3]), (usize::MAX, vec![0.0; w * 3])];
    let mut out = vec![0u8; h * w * 3];
    for (orow, sy) in out.chunks_exact_mut(w * 3).zip(ys) {
        let Some((t, b, ly)) = *sy else { continue }; // no sample: 0 (TF's extrapolation value)
        for want in [t, b] {
            if cache[0].0 != want && cache[1].0 != want {
                // Replace the row the current output row does not read.
                let slot = if cache[0].0 == t || cache[0].0 == b { 1 } else { 0 };
                lerp_x(want, &mut cache[slot].1);
                cache[slot].0 = want;
            }
        }
        let row = |y: usize| if cache[0].0 == y { &cache[0].1 } else { &cache[1].1 };
        let (top, bottom) = (row(t), row(b));
        for ((o, &tv), &bv) in orow.iter_mut().zip(top).zip(bottom) {
            let v = (tv + (bv - tv) * ly).clamp(0.0, 1.0);
            // In [0, 255] and finite (the samples are u8 / 255), so truncating through i32 is `as u8`'s
            // truncation, and it vectorises.
            *o = (v * 255.5).clamp(0.0, 255.0) as i32 as u8;
        }
    }
    out
}
