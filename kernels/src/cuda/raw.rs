//! Raw-address launchers for the graph-captured forwards (service `model::gpu_*`): the same kernels as
//! `launch` (plus `fused.cu`), taking device addresses and sizes instead of tensors, so a forward can work on
//! sub-ranges of its preallocated workspace (one view's rows, the rows of phase 1 of a skip plan).
//!
//! Nothing here allocates, copies to or from the host or synchronises: every call can be captured in a CUDA
//! graph. Element types: activations are `RawOps::dt` (f32 or bf16); norm weights, LayerScale gammas and
//! LayerNorm biases are f32 (what the loader keeps on CUDA); matmul biases, position embeddings and prefix
//! tokens are in the activation dtype.
//!
//! # Safety (all methods)
//! Every address must be a live device buffer of the backend's context holding the number of elements the
//! method's doc gives, valid until the kernel has run on `s`; outputs must not overlap inputs unless the doc
//! says in place.

use cudarc::driver::CudaStream;

use crate::cuda::launch::{drv, ensure, grid_1d, grid_rows, rms_grid_rows, rope_grid_rows, vec_grid_rows};
use crate::cuda::pdl::{arg, launch};
use crate::cuda::Kernels;
use crate::dtype::DType;
use crate::error::{KernelError, Result};

/// Launch context: the kernels, the stream, the activation dtype, and whether the launches are programmatic
/// dependent ones (`pdl`, see `cuda::pdl`: only for launches that follow a kernel on `s`).
#[derive(Clone, Copy)]
pub struct RawOps<'a> {
    pub k: &'a Kernels,
    pub s: &'a CudaStream,
    pub dt: DType,
    pub pdl: bool,
}

// The launchers' shared safety contract is the module's `# Safety` section above, not one section a method.
#[allow(clippy::missing_safety_doc)]
impl<'a> RawOps<'a> {
    pub fn new(k: &'a Kernels, s: &'a CudaStream, dt: DType) -> Result<RawOps<'a>> {
        match dt {
            DType::F32 | DType::Bf16 => Ok(RawOps { k, s, dt, pdl: false }),
            other => {
                Err(KernelError::DType { op: "raw ops", arg: "activations", expected: "f32 or bf16", found: other })
            }
        }
    }

    /// The same context with programmatic dependent launch on or off (`cuda::pdl`). Only for a run of launches
    /// each of which follows a kernel on this stream (not the first node of a capture, nor a launch after a
    /// copy, memset or event wait).
    pub fn with_pdl(self, pdl: bool) -> RawOps<'a> {
        RawOps { pdl, ..self }
    }

    fn sfx(&self) -> &'static str {
        if self.dt == DType::Bf16 {
            "bf16"
        } else {
            "f32"
        }
    }

    /// Suffix of the norm kernels with f32 weights.
    fn wf32(&self) -> &'static str {
        if self.dt == DType::Bf16 {
            "bf16_wf32"
        } else {
            "f32"
        }
    }

    fn rows_ok(op: &'static str, rows: usize, cols: usize) -> Result<()> {
        ensure!(rows <= i32::MAX as usize && cols <= i32::MAX as usize, op, "{rows}×{cols} too large");
        Ok(())
    }

    /// y (rows, cols) = rmsnorm(x)·w.
    pub unsafe fn rmsnorm(&self, x: u64, w: u64, y: u64, rows: usize, cols: usize, eps: f32) -> Result<()> {
        Self::rows_ok("rmsnorm", rows, cols)?;
        if rows == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("rmsnorm_{}", self.wf32()))?;
        let c = cols as i32;
        launch(self.s, f, rms_grid_rows(rows, cols), &mut [arg(&x), arg(&w), arg(&y), arg(&c), arg(&eps)], self.pdl)
            .map_err(drv("launch rmsnorm"))?;
        Ok(())
    }

    /// x += r (stored, rounded), then y (rows, cols) = rmsnorm(x)·w: norm.cu's add_rmsnorm (the tensor API's
    /// `add_rmsnorm` kernel and grid: the same bits). y must not alias x or r.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn add_rmsnorm(&self, x: u64, r: u64, w: u64, y: u64, rows: usize, cols: usize, eps: f32) -> Result<()> {
        Self::rows_ok("add_rmsnorm", rows, cols)?;
        if rows == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("add_rmsnorm_{}", self.wf32()))?;
        let c = cols as i32;
        launch(
            self.s,
            f,
            rms_grid_rows(rows, cols),
            &mut [arg(&x), arg(&r), arg(&w), arg(&y), arg(&c), arg(&eps)],
            self.pdl,
        )
        .map_err(drv("launch add_rmsnorm"))?;
        Ok(())
    }

    /// y = layernorm(x)·w + b; x, y (rows, cols), w, b (cols) f32.
    pub unsafe fn layernorm(&self, x: u64, w: u64, b: u64, y: u64, rows: usize, cols: usize, eps: f32) -> Result<()> {
        self.layernorm_ld(x, w, b, y, (rows, cols, cols), eps)
    }

    /// `layernorm` with x's and y's rows `ld` ≥ cols elements apart (columns from cols on untouched).
    pub unsafe fn layernorm_ld(
        &self,
        x: u64,
        w: u64,
        b: u64,
        y: u64,
        (rows, cols, ld): (usize, usize, usize),
        eps: f32,
    ) -> Result<()> {
        Self::rows_ok("layernorm", rows, ld)?;
        ensure!(ld >= cols, "layernorm", "row stride {ld} below the {cols} columns");
        if rows == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("layernorm_{}", self.wf32()))?;
        let (c, l) = (cols as i32, ld as i32);
        launch(
            self.s,
            f,
            grid_rows(rows, cols),
            &mut [arg(&x), arg(&w), arg(&b), arg(&y), arg(&c), arg(&l), arg(&eps)],
            self.pdl,
        )
        .map_err(drv("launch layernorm"))?;
        Ok(())
    }

    /// x += g ⊙ r (g = 0: plain residual) in place; then, unless y = 0, y = layernorm(x)·w + b.
    /// x, r, y (rows, cols); g, w, b (cols) f32.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn residual_layernorm(
        &self,
        x: u64,
        r: u64,
        g: u64,
        w: u64,
        b: u64,
        y: u64,
        rows: usize,
        cols: usize,
        eps: f32,
    ) -> Result<()> {
        self.residual_layernorm_ld(x, r, g, (w, b, y), (rows, cols, cols), eps)
    }

    /// `residual_layernorm` with x's, r's and y's rows `ld` ≥ cols elements apart (columns from cols on
    /// untouched): a narrower backbone's rows in the zero-padded batch of both ViTs.
    pub unsafe fn residual_layernorm_ld(
        &self,
        x: u64,
        r: u64,
        g: u64,
        (w, b, y): (u64, u64, u64),
        (rows, cols, ld): (usize, usize, usize),
        eps: f32,
    ) -> Result<()> {
        Self::rows_ok("residual_layernorm", rows, ld)?;
        ensure!(ld >= cols, "residual_layernorm", "row stride {ld} below the {cols} columns");
        ensure!(y == 0 || (w != 0 && b != 0), "residual_layernorm", "a layernorm output needs w and b");
        if rows == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("residual_layernorm_{}", self.sfx()))?;
        let (c, l) = (cols as i32, ld as i32);
        launch(
            self.s,
            f,
            vec_grid_rows(rows, cols),
            &mut [arg(&x), arg(&r), arg(&g), arg(&w), arg(&b), arg(&y), arg(&c), arg(&l), arg(&eps)],
            self.pdl,
        )
        .map_err(drv("launch residual_layernorm"))?;
        Ok(())
    }

    /// RoPE on the q and k heads of qkv (rows, (hq + 2·hkv)·d) in place at `pos` (rows i32) with `inv_freq`
    /// (d/2 f32); v stays where it is. `kv_dst` (rows i32, or 0): row r's post-RoPE k and v also go to row
    /// kv_dst[r] of kc/vc (−1 = not collected). Afterwards q, k and v are the column blocks 0, hq·d and
    /// (hq + hkv)·d of qkv, each with row stride (hq + 2·hkv)·d.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn qkv_rope_inplace(
        &self,
        qkv: u64,
        pos: u64,
        inv_freq: u64,
        rows: usize,
        (hq, hkv, d): (usize, usize, usize),
        (kv_dst, kc, vc): (u64, u64, u64),
    ) -> Result<()> {
        const OP: &str = "qkv_rope_inplace";
        Self::rows_ok(OP, rows, (hq + 2 * hkv) * d)?;
        ensure!(d % 2 == 0 && hq > 0 && hkv > 0, OP, "head_dim {d} must be even, heads non-zero");
        ensure!(pos != 0 && inv_freq != 0, OP, "RoPE needs positions and inv_freq");
        ensure!(kv_dst == 0 || (kc != 0 && vc != 0), OP, "a K/V collection needs kc and vc");
        if rows == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("qkv_rope_inplace_{}", self.sfx()))?;
        let (hq32, hkv32, d32) = (hq as i32, hkv as i32, d as i32);
        launch(
            self.s,
            f,
            rope_grid_rows(rows, (hq + hkv) * d),
            &mut [
                arg(&qkv),
                arg(&pos),
                arg(&inv_freq),
                arg(&hq32),
                arg(&hkv32),
                arg(&d32),
                arg(&kv_dst),
                arg(&kc),
                arg(&vc),
            ],
            self.pdl,
        )
        .map_err(drv("launch qkv_rope_inplace"))?;
        Ok(())
    }

    /// tab (rows × half (cos, sin) f32 pairs) = the RoPE angles p · inv_freq[i] of positions p < rows, with the rope
    /// kernels' sincosf (the same bits): what the TMA flash kernels rotate q and k with (`FlashRaw::rope`).
    pub unsafe fn rope_table(&self, tab: u64, inv_freq: u64, rows: usize, half: usize) -> Result<()> {
        const OP: &str = "rope_table";
        ensure!(tab != 0 && inv_freq != 0, OP, "needs the table and inv_freq");
        ensure!(rows <= i32::MAX as usize && half <= i32::MAX as usize, OP, "{rows} × {half} entries");
        let n = rows * half;
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func("rope_table_f32")?;
        let (r32, h32) = (rows as i32, half as i32);
        launch(self.s, f, grid_1d(n), &mut [arg(&tab), arg(&inv_freq), arg(&r32), arg(&h32)], self.pdl)
            .map_err(drv("launch rope_table_f32"))?;
        Ok(())
    }

    /// gu (rows, 2·inter) = [gate | up] → y (rows, inter) = silu(gate)·up.
    pub unsafe fn swiglu_cat(&self, gu: u64, y: u64, rows: usize, inter: usize) -> Result<()> {
        Self::rows_ok("swiglu_cat", rows, 2 * inter)?;
        let n = rows * inter;
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("swiglu_cat_{}", self.sfx()))?;
        let (r64, i32_) = (rows as i64, inter as i32);
        // the 8-wide path: one chunk per thread (the loop covers the rest)
        launch(self.s, f, grid_1d(n.div_ceil(8)), &mut [arg(&gu), arg(&y), arg(&r64), arg(&i32_)], self.pdl)
            .map_err(drv("launch swiglu_cat"))?;
        Ok(())
    }

    /// Exact-erf GELU in place over n elements.
    pub unsafe fn gelu(&self, x: u64, n: usize) -> Result<()> {
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("gelu_{}", self.sfx()))?;
        let n64 = n as i64;
        // The 8-wide path: one chunk per thread (the grid-stride loop covers the rest).
        launch(self.s, f, grid_1d(n.div_ceil(8)), &mut [arg(&x), arg(&x), arg(&n64)], self.pdl)
            .map_err(drv("launch gelu"))?;
        Ok(())
    }

    /// ReLU in place over n elements (the tensor API's `relu_inplace` kernel and grid: the same bits).
    pub unsafe fn relu(&self, x: u64, n: usize) -> Result<()> {
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("relu_{}", self.sfx()))?;
        let n64 = n as i64;
        launch(self.s, f, grid_1d(n), &mut [arg(&x), arg(&x), arg(&n64)], self.pdl).map_err(drv("launch relu"))?;
        Ok(())
    }

    /// x += r over n elements in place (the tensor API's `add_inplace` kernel and grid: the same bits).
    pub unsafe fn add_inplace(&self, x: u64, r: u64, n: usize) -> Result<()> {
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("add_{}", self.sfx()))?;
        let n64 = n as i64;
        launch(self.s, f, grid_1d(n), &mut [arg(&x), arg(&r), arg(&x), arg(&n64)], self.pdl)
            .map_err(drv("launch add"))?;
        Ok(())
    }

    /// out[j] = x[idx[j]] for j < m; x (n, c) and out (m, c) in the activation dtype, idx (m) i32
    /// (an index outside 0..n gives a zero row).
    pub unsafe fn gather_rows(&self, x: u64, idx: u64, out: u64, m: usize, n: usize, c: usize) -> Result<()> {
        Self::rows_ok("gather_rows", m.max(n), c)?;
        if m == 0 || c == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("gather_rows_{0}_{0}", self.sfx()))?;
        let (n32, c32) = (n as i32, c as i32);
        launch(self.s, f, grid_rows(m, c), &mut [arg(&x), arg(&idx), arg(&out), arg(&n32), arg(&c32)], self.pdl)
            .map_err(drv("launch gather_rows"))?;
        Ok(())
    }

    /// The ViT tokens of `views` views: x (views·(npre + np), dim; rows `ld` ≥ dim elements apart, columns
    /// from dim on untouched) from patches (views·np, dim), pos (np, dim) and prefix (npre, dim; 0 when
    /// npre = 0).
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn vit_assemble(
        &self,
        patches: u64,
        pos: u64,
        prefix: u64,
        x: u64,
        views: usize,
        npre: usize,
        np: usize,
        (dim, ld): (usize, usize),
    ) -> Result<()> {
        let rows = views * (npre + np);
        Self::rows_ok("vit_assemble", rows, ld)?;
        ensure!(npre == 0 || prefix != 0, "vit_assemble", "prefix tokens need a prefix buffer");
        ensure!(ld >= dim, "vit_assemble", "row stride {ld} below the {dim} columns");
        if rows == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("vit_assemble_{}", self.sfx()))?;
        let (a, b, c, l) = (npre as i32, np as i32, dim as i32, ld as i32);
        launch(
            self.s,
            f,
            grid_rows(rows, dim),
            &mut [arg(&patches), arg(&pos), arg(&prefix), arg(&x), arg(&a), arg(&b), arg(&c), arg(&l)],
            self.pdl,
        )
        .map_err(drv("launch vit_assemble"))?;
        Ok(())
    }

    /// im2col: img (c, h, w) → out ((h/p)·(w/p) rows of `ld` ≥ c·p·p elements: the c·p·p patch values, then zeros).
    pub unsafe fn im2col(
        &self,
        img: u64,
        out: u64,
        (c, h, w): (usize, usize, usize),
        p: usize,
        ld: usize,
    ) -> Result<()> {
        ensure!(
            p > 0 && h.is_multiple_of(p) && w.is_multiple_of(p) && c * h * w <= i32::MAX as usize,
            "im2col",
            "patch {p}"
        );
        ensure!(
            ld >= c * p * p && ld <= i32::MAX as usize,
            "im2col",
            "row stride {ld} below the {} columns",
            c * p * p
        );
        let n = (h / p) * (w / p) * ld;
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("im2col_{}", self.sfx()))?;
        let (c32, h32, w32, p32, ld32) = (c as i32, h as i32, w as i32, p as i32, ld as i32);
        launch(
            self.s,
            f,
            grid_1d(n),
            &mut [arg(&img), arg(&out), arg(&c32), arg(&h32), arg(&w32), arg(&p32), arg(&ld32)],
            self.pdl,
        )
        .map_err(drv("launch im2col"))?;
        Ok(())
    }

    /// u8 (h, w, c) → out (c, h, w) `(v/255 − mean[c]) / std[c]`; mean, std (c) f32.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn normalize_hwc_u8(
        &self,
        img: u64,
        mean: u64,
        std: u64,
        out: u64,
        c: usize,
        h: usize,
        w: usize,
    ) -> Result<()> {
        ensure!(c * h * w <= i32::MAX as usize, "normalize_hwc_u8", "image too large");
        let n = c * h * w;
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("normalize_hwc_u8_{}", self.sfx()))?;
        let (c32, h32, w32) = (c as i32, h as i32, w as i32);
        launch(
            self.s,
            f,
            grid_1d(n),
            &mut [arg(&img), arg(&mean), arg(&std), arg(&out), arg(&c32), arg(&h32), arg(&w32)],
            self.pdl,
        )
        .map_err(drv("launch normalize_hwc_u8"))?;
        Ok(())
    }

    /// `views` u8 (h, w, 3) images → crop (views, h, w, 3) u8, the TF centre crop through the taps `itab`
    /// (2h + 2w i32) / `ftab` (h + w f32) of `image::center_crop_taps` (a copy when `itab` is 0), and both
    /// backbones' normalisations out_a / out_b (views, 3, h, w) in the activation dtype with mean/std (3) f32
    /// each (an output whose address is 0 is skipped).
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn crop_normalize2(
        &self,
        img: u64,
        crop: u64,
        taps: (u64, u64),
        norm_a: (u64, u64, u64),
        norm_b: (u64, u64, u64),
        h: usize,
        w: usize,
        views: usize,
    ) -> Result<()> {
        ensure!(views * h * w * 3 <= i32::MAX as usize, "crop_normalize2", "images too large");
        let n = views * h * w;
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("crop_normalize2_u8_{}", self.sfx()))?;
        let inv255 = (1.0f64 / 255.0) as f32;
        let (h32, w32, v32) = (h as i32, w as i32, views as i32);
        launch(
            self.s,
            f,
            grid_1d(n),
            &mut [
                arg(&img),
                arg(&crop),
                arg(&taps.0),
                arg(&taps.1),
                arg(&inv255),
                arg(&norm_a.0),
                arg(&norm_a.1),
                arg(&norm_a.2),
                arg(&norm_b.0),
                arg(&norm_b.1),
                arg(&norm_b.2),
                arg(&h32),
                arg(&w32),
                arg(&v32),
            ],
            self.pdl,
        )
        .map_err(drv("launch crop_normalize2"))?;
        Ok(())
    }

    /// One pass of `image::resize_u8` on u8 `img` viewed as (outer, n_in, inner) → `out` (outer, n_out, inner),
    /// through the taps (start n_out, at n_out + 1, k at[n_out]) i32 of `image::resize_taps(n_in, n_out)`.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn resize_axis_u8(
        &self,
        img: u64,
        out: u64,
        taps: (u64, u64, u64),
        outer: usize,
        n_in: usize,
        n_out: usize,
        inner: usize,
    ) -> Result<()> {
        ensure!(outer * n_in.max(n_out) * inner <= i32::MAX as usize, "resize_axis_u8", "image too large");
        let n = outer * n_out * inner;
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func("resize_axis_u8")?;
        let (o32, i32_, n32, in32) = (outer as i32, n_in as i32, n_out as i32, inner as i32);
        launch(
            self.s,
            f,
            grid_1d(n),
            &mut [
                arg(&img),
                arg(&out),
                arg(&taps.0),
                arg(&taps.1),
                arg(&taps.2),
                arg(&o32),
                arg(&i32_),
                arg(&n32),
                arg(&in32),
            ],
            self.pdl,
        )
        .map_err(drv("launch resize_axis_u8"))?;
        Ok(())
    }

    /// dst[r·dst_stride + c] = src[r·src_stride + c] for r < rows, c < cols (elements of the activation dtype).
    pub unsafe fn copy2d(
        &self,
        src: u64,
        src_stride: usize,
        dst: u64,
        dst_stride: usize,
        rows: usize,
        cols: usize,
    ) -> Result<()> {
        let n = rows * cols;
        if n == 0 {
            return Ok(());
        }
        let f = self.k.func(&format!("copy2d_{}", self.sfx()))?;
        let (r, c, ss, ds, zero) = (rows as i64, cols as i64, src_stride as i64, dst_stride as i64, 0i64);
        launch(
            self.s,
            f,
            grid_1d(n),
            &mut [arg(&src), arg(&dst), arg(&r), arg(&c), arg(&ss), arg(&zero), arg(&ds), arg(&zero)],
            self.pdl,
        )
        .map_err(drv("launch copy2d"))?;
        Ok(())
    }

    /// Zero `bytes` bytes at `dst` (a memset node when captured).
    pub unsafe fn zero(&self, dst: u64, bytes: usize) -> Result<()> {
        if bytes == 0 {
            return Ok(());
        }
        cudarc::driver::result::memset_d8_async(dst, 0, bytes, self.s.cu_stream()).map_err(drv("cuMemsetD8Async"))
    }

    /// Bytes of one activation element.
    pub fn elem(&self) -> usize {
        self.dt.size_bytes()
    }
}
