//! The two ViT backbones of the embedding graph as one zero-padded pair (`CLEANGATE_VISION_PAIRED=1`, or
//! `EmbedGraphs::set_paired`): each block's four GEMMs become one strided-batch cuBLASLt call over both
//! backbones (`GemmBatch` count 2) instead of two under-filled calls on two streams, and the per-backbone
//! kernels between them (attention, residual + LayerNorm) run side by side as two branches of the graph.
//!
//! Why: the vision stage is two chains of small GEMMs (M = 2 views × 256 / 261 tokens, K = 1024–4304) at
//! 150–420 TFLOP/s; forked they take 3.0 ms against 3.5 one after the other (benches/gpu/CUDA_NOTES.md,
//! "The vision stage"). One batch-2 GEMM has twice the tiles of either, in one chain.
//!
//! Measured (H200, session 15): slower. The dense serve's vision stage 2.95 ms forked against 3.37 paired
//! (`oft_serve_gpu --vision-ab 3`, one process, every round), and the GEMM chains alone 1.76 forked against 1.99
//! batched (`kernels/examples/vit_gemms.rs`): the batch does not lift the tiles' efficiency, and the padding adds
//! ≈ 25 % of DINOv2's FLOPs. Off by default; kept as the A/B switch that measured it.
//!
//! Padding (exact): the narrower backbone (DINOv2-L: d 1024, MLP 4096) takes the wider one's widths (SigLIP:
//! d 1152, MLP 4304) and the rows of the taller (views·261). Its weights are copied into zero-filled stacked
//! matrices at their top-left: q, k and v each at the start of their third of the qkv rows, so its heads stay
//! contiguous and the padded columns are extra heads of the same head dim (1152 / 64 = 18 heads, two of them
//! all zero: q·k = 0, so their output is the mean of v = 0). Zero weight rows and zero bias give exactly 0
//! in every padded output column (GELU(0) = 0), and LayerNorm runs over the true width with the rows a padded
//! width apart (`residual_layernorm_ld`), leaving the padded columns 0. The taller backbone's extra rows are
//! never read by attention or LayerNorm (each runs over its own views·n rows). So each backbone computes what
//! it computes alone, up to the GEMM algorithm's summation order.
//!
//! Buffers: problem b (0 = DINOv2, 1 = SigLIP) of x, h, att, tmp starts b·R·D elements in (R the padded rows,
//! D the padded width), of qkv b·R·3D, of m b·R·MLP. Weights per kind: block l's problem b at (2l + b)·n·k,
//! blocks past a backbone's depth left zero (the deeper one's tail runs as a batch of 1).

use cleangate_kernels::cuda::attention_flash::{flash_padded_dim, launch_flash_raw, FlashRaw};
use cleangate_kernels::cuda::blas::{Blas, Epilogue, GemmBatch, GemmShape, GemmTypes};
use cleangate_kernels::cuda::launch::{drv, ptr};
use cleangate_kernels::cuda::raw::RawOps;
use cleangate_kernels::{DType, Device, KernelError, StreamRole, Tensor};

use super::gpu_graph::Buf;
use super::vit::Vit;
use super::weights::Linear;

/// The GEMMs of a block, in order (a kind's discriminant is its index in `KINDS` and in `PairBufs::w`); (k, n)
/// at the padded widths: `PairShape::kn`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Qkv,
    Proj,
    Fc1,
    Fc2,
}
const KINDS: [Kind; 4] = [Kind::Qkv, Kind::Proj, Kind::Fc1, Kind::Fc2];

/// The padded pair's sizes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PairShape {
    pub views: usize,
    /// Per backbone: tokens a view (prefix + patches), width, MLP width, head dim, blocks.
    pub n: [usize; 2],
    pub d: [usize; 2],
    pub mlp: [usize; 2],
    pub hd: [usize; 2],
    pub depth: [usize; 2],
    /// Padded rows (views · the larger n), width and MLP width.
    pub rows: usize,
    pub width: usize,
    pub mlp_width: usize,
}

impl PairShape {
    /// The pair of `dino` and `siglip` over `views` views, or why it cannot be padded to one shape (a head
    /// dim that does not divide the padded width, one without a flash kernel, a backbone without blocks).
    pub fn new(dino: &Vit, siglip: &Vit, views: usize) -> Result<PairShape, String> {
        let vits = [dino, siglip];
        let spec = |b: usize| &vits[b].arch.spec;
        let n = [0, 1].map(|b| spec(b).num_prefix_tokens + vits[b].arch.patches());
        let d = [0, 1].map(|b| spec(b).embed_dim);
        let mlp = [0, 1].map(|b| spec(b).mlp_hidden);
        let depth = [0, 1].map(|b| vits[b].blocks.len());
        let width = d[0].max(d[1]);
        let mut hd = [0; 2];
        for b in 0..2 {
            let heads = spec(b).num_heads;
            if heads == 0 || d[b] % heads != 0 {
                return Err(format!("backbone {b}: width {} over {heads} heads", d[b]));
            }
            hd[b] = d[b] / heads;
            if width % hd[b] != 0 || flash_padded_dim(hd[b]).is_none() {
                return Err(format!("backbone {b}: head dim {} does not tile the padded width {width}", hd[b]));
            }
            if depth[b] == 0 {
                return Err(format!("backbone {b} has no blocks"));
            }
        }
        if width % 8 != 0 {
            return Err(format!("padded width {width} is not a multiple of 8"));
        }
        Ok(PairShape {
            views,
            n,
            d,
            mlp,
            hd,
            depth,
            rows: views * n[0].max(n[1]),
            width,
            mlp_width: mlp[0].max(mlp[1]),
        })
    }

    fn kn(&self, kind: Kind) -> (usize, usize) {
        let (d, m) = (self.width, self.mlp_width);
        match kind {
            Kind::Qkv => (d, 3 * d),
            Kind::Proj => (d, d),
            Kind::Fc1 => (d, m),
            Kind::Fc2 => (m, d),
        }
    }

    fn max_depth(&self) -> usize {
        self.depth[0].max(self.depth[1])
    }
}

/// The pair's activations and stacked weights (serve stream; zero-filled, so the padding is 0).
pub struct PairBufs {
    pub shape: PairShape,
    pub x: Buf,
    h: Buf,
    qkv: Buf,
    att: Buf,
    tmp: Buf,
    m: Buf,
    /// Per kind (`KINDS` order): weights (blocks · 2 · n · k) and biases (blocks · 2 · n).
    w: Vec<(Buf, Buf)>,
}

fn block_linear(v: &Vit, l: usize, kind: Kind) -> &Linear {
    let b = &v.blocks[l];
    match kind {
        Kind::Qkv => &b.qkv,
        Kind::Proj => &b.proj,
        Kind::Fc1 => &b.fc1,
        Kind::Fc2 => &b.fc2,
    }
}

impl PairBufs {
    /// Allocates the pair's buffers and copies both backbones' block weights into the stacked, padded
    /// matrices (queued on the serve stream: ≈ 1.4 GB for OFT-7B's ViTs, once per workspace).
    pub fn new(
        dev: &Device,
        ops: &RawOps<'_>,
        dino: &Vit,
        siglip: &Vit,
        shape: PairShape,
    ) -> Result<PairBufs, KernelError> {
        let role = StreamRole::Serve;
        let bf = |n: usize| Buf::new(dev, role, DType::Bf16, n);
        let (r, d, m) = (shape.rows, shape.width, shape.mlp_width);
        let blocks = shape.max_depth();
        let mut w = Vec::new();
        for kind in KINDS {
            let (k, n) = shape.kn(kind);
            let (wb, bb) = (bf(blocks * 2 * n * k)?, bf(blocks * 2 * n)?);
            for (b, vit) in [dino, siglip].into_iter().enumerate() {
                let (db, mb) = (shape.d[b], shape.mlp[b]);
                // (rows, cols) of the backbone's own matrix; qkv is three (db, db) segments.
                let (segs, rows, cols) = match kind {
                    Kind::Qkv => (3, db, db),
                    Kind::Proj => (1, db, db),
                    Kind::Fc1 => (1, mb, db),
                    Kind::Fc2 => (1, db, mb),
                };
                let seg_n = n / segs; // the padded rows of one segment
                for l in 0..vit.blocks.len() {
                    let lin = block_linear(vit, l, kind);
                    let (wn, wk) = lin.w.dims2("paired vision", "weight")?;
                    if (wn, wk) != (segs * rows, cols) {
                        return Err(KernelError::Invalid {
                            op: "paired vision",
                            what: format!(
                                "backbone {b} block {l} {kind:?}: weight {wn}×{wk}, expected {}×{cols}",
                                segs * rows
                            ),
                        });
                    }
                    let at = (2 * l + b) * n;
                    let src = ptr(&lin.w, ops.s)?;
                    for s in 0..segs {
                        // SAFETY: the source segment is rows × cols of a (segs·rows, cols) bf16 weight; the
                        // destination rows seg_n·s .. + rows of problem (l, b) lie inside wb (n × k each).
                        unsafe {
                            ops.copy2d(
                                src + (2 * s * rows * cols) as u64,
                                cols,
                                wb.at((at + s * seg_n) * k),
                                k,
                                rows,
                                cols,
                            )?
                        };
                    }
                    if let Some(bias) = &lin.b {
                        let bp = ptr(bias, ops.s)?;
                        for s in 0..segs {
                            // SAFETY: `rows` bias elements per segment into problem (l, b)'s n-element bias.
                            unsafe {
                                ops.copy2d(bp + (2 * s * rows) as u64, rows, bb.at(at + s * seg_n), rows, 1, rows)?
                            };
                        }
                    }
                }
            }
            w.push((wb, bb));
        }
        Ok(PairBufs {
            x: bf(2 * r * d)?,
            h: bf(2 * r * d)?,
            qkv: bf(2 * r * 3 * d)?,
            att: bf(2 * r * d)?,
            tmp: bf(2 * r * d)?,
            m: bf(2 * r * m)?,
            w,
            shape,
        })
    }

    /// Problem b's first element in x, h, att or tmp.
    pub fn x_at(&self, b: usize) -> u64 {
        self.x.at(b * self.shape.rows * self.shape.width)
    }
    fn rd(&self, buf: &Buf, b: usize) -> u64 {
        buf.at(b * self.shape.rows * self.shape.width)
    }

    /// Problem b's first prologue step: its assembled tokens go to x (rows `width` apart) and norm1 of its
    /// first block to h. `patches` is the backbone's own patch-embedding output (views·np, d_b).
    ///
    /// # Safety
    /// `patches` holds views·np × d_b bf16 (np = n_b − prefix); the backbone is problem b of this pair.
    pub unsafe fn prologue(&self, ops: &RawOps<'_>, vit: &Vit, b: usize, patches: u64) -> Result<(), KernelError> {
        let s = ops.s;
        let sh = &self.shape;
        let (db, pre) = (sh.d[b], vit.arch.spec.num_prefix_tokens);
        let np = sh.n[b] - pre;
        let prefix = match &vit.prefix {
            Some(t) => ptr(t, s)?,
            None => 0,
        };
        ops.vit_assemble(patches, ptr(&vit.pos, s)?, prefix, self.x_at(b), sh.views, pre, np, (db, sh.width))?;
        let n1 = &vit.blocks[0].norm1;
        ops.layernorm_ld(
            self.x_at(b),
            ptr(&n1.w, s)?,
            ptr(&n1.b, s)?,
            self.rd(&self.h, b),
            (sh.views * sh.n[b], db, sh.width),
            n1.eps,
        )
    }

    /// Every block of both backbones on `ops`' stream (`side_ops`' stream takes SigLIP's attention and
    /// LayerNorms where both backbones have the block); `gelu`: the GELU after fc1 is the GEMM's epilogue (else
    /// the exact kernel after it).
    ///
    /// # Safety
    /// The prologue of every backbone has been queued on `ops`' stream (or joined into it).
    pub unsafe fn blocks(
        &self,
        blas: &Blas,
        (ops, side_ops): (&RawOps<'_>, &RawOps<'_>),
        (dino, siglip): (&Vit, &Vit),
        positions: u64,
        gelu_epilogue: bool,
    ) -> Result<(), KernelError> {
        let sh = &self.shape;
        let vits = [dino, siglip];
        let (s, side) = (ops.s, side_ops.s);
        for l in 0..sh.max_depth() {
            let active: Vec<usize> = (0..2).filter(|&b| l < sh.depth[b]).collect();
            let both = active.len() == 2;
            let gemm = |kind: Kind, x: &Buf, y: &Buf, x_cols: usize, y_cols: usize| -> Result<(), KernelError> {
                let (k, n) = sh.kn(kind);
                let (wb, bb) = &self.w[kind as usize];
                let first = active[0];
                let epi = if kind == Kind::Fc1 && gelu_epilogue { Epilogue::BiasGeluTanh } else { Epilogue::Bias };
                let t = sh.rows;
                let batch = GemmBatch {
                    count: active.len() as u32,
                    x: (t * x_cols) as u64,
                    w: (n * k) as u64,
                    y: (t * y_cols) as u64,
                    bias: n as u64,
                };
                let at = 2 * l + first;
                blas.linear_batched_raw_on(
                    GemmTypes::Bf16,
                    GemmShape { t, k, n },
                    epi,
                    (x.at(first * t * x_cols), wb.at(at * n * k), bb.at(at * n), y.at(first * t * y_cols)),
                    batch,
                    0,
                )?;
                if kind == Kind::Fc1 && !gelu_epilogue {
                    ops.gelu(y.at(first * t * y_cols), active.len() * t * y_cols)?;
                }
                Ok(())
            };
            // The per-backbone kernels of `active`: SigLIP's on the side stream when both run.
            let branches = |f: &dyn Fn(&RawOps<'_>, usize) -> Result<(), KernelError>| -> Result<(), KernelError> {
                if both {
                    side.join(s).map_err(drv("cuStreamWaitEvent (fork)"))?;
                    f(side_ops, 1)?;
                    f(ops, 0)?;
                    s.join(side).map_err(drv("cuStreamWaitEvent (join)"))
                } else {
                    f(ops, active[0])
                }
            };
            let (w, m) = (sh.width, sh.mlp_width);
            gemm(Kind::Qkv, &self.h, &self.qkv, w, 3 * w)?;
            branches(&|o, b| self.attention(o, b, positions))?;
            gemm(Kind::Proj, &self.att, &self.tmp, w, w)?;
            branches(&|o, b| {
                let blk = &vits[b].blocks[l];
                self.residual_norm(o, b, blk.ls1.as_ref(), Some(&blk.norm2))
            })?;
            gemm(Kind::Fc1, &self.h, &self.m, w, m)?;
            gemm(Kind::Fc2, &self.m, &self.tmp, m, w)?;
            branches(&|o, b| {
                let blk = &vits[b].blocks[l];
                self.residual_norm(o, b, blk.ls2.as_ref(), vits[b].blocks.get(l + 1).map(|nb| &nb.norm1))
            })?;
        }
        Ok(())
    }

    /// Problem b's attention over each of its views (its padded heads: the zero ones give zero columns).
    unsafe fn attention(&self, ops: &RawOps<'_>, b: usize, positions: u64) -> Result<(), KernelError> {
        let sh = &self.shape;
        let (w, n, hd) = (sh.width, sh.n[b], sh.hd[b]);
        let heads = w / hd;
        let dp =
            flash_padded_dim(hd).ok_or(KernelError::Invalid { op: "paired vision", what: format!("head dim {hd}") })?;
        let (q_rs, kv_rs) = FlashRaw::fused_qkv_strides(heads, heads, hd);
        let qkv = self.qkv.at(b * sh.rows * 3 * w);
        let fr = FlashRaw {
            nq: n,
            nf: n,
            nb: 0,
            nb_total: 0,
            heads,
            kv_heads: heads,
            d: hd,
            dp,
            causal: false,
            qp: qkv,
            qpos: positions,
            kp: qkv + (2 * w) as u64,
            vp: qkv + (4 * w) as u64,
            kvp: positions,
            bk: 0,
            bv: 0,
            brows: 0,
            bpos: 0,
            batch: sh.views,
            zstride: n * w,
            zstride_in: n * 3 * w,
            q_rs,
            kv_rs,
            splits: 1,
            part: 0,
            pdl: false,
            // As the forked ViTs (gpu_vision.rs: `vision_key_groups`).
            key_groups: super::gpu_vision::vision_key_groups(),
            base_distinct: false,
            rope: 0,
            rope_rows: 0,
            inv_freq: 0,
        };
        launch_flash_raw(ops.k, ops.s, &fr, self.rd(&self.att, b), 0, 0)
    }

    /// Problem b's x += ls ⊙ tmp, then h = norm(x) (none after the last block).
    unsafe fn residual_norm(
        &self,
        ops: &RawOps<'_>,
        b: usize,
        ls: Option<&Tensor>,
        norm: Option<&super::weights::LayerNorm>,
    ) -> Result<(), KernelError> {
        let s = ops.s;
        let sh = &self.shape;
        let g = match ls {
            Some(t) => ptr(t, s)?,
            None => 0,
        };
        let (wp, bp, y, eps) = match norm {
            Some(n) => (ptr(&n.w, s)?, ptr(&n.b, s)?, self.rd(&self.h, b), n.eps),
            None => (0, 0, 0, 0.0),
        };
        ops.residual_layernorm_ld(
            self.x_at(b),
            self.rd(&self.tmp, b),
            g,
            (wp, bp, y),
            (sh.views * sh.n[b], sh.d[b], sh.width),
            eps,
        )
    }
}

/// A fresh (rows, cols) tensor from `rows` rows of `cols` elements `ld` apart at `src` (a strided copy on
/// `ops`' stream, the serve stream).
pub fn strided_tensor(
    dev: &Device,
    ops: &RawOps<'_>,
    src: u64,
    (rows, cols, ld): (usize, usize, usize),
) -> Result<Tensor, KernelError> {
    // SAFETY: every element is written by the copy queued next on the same stream before anything reads it.
    let t = unsafe { Tensor::uninit_on(&[rows, cols], DType::Bf16, dev, StreamRole::Serve)? };
    // SAFETY: t holds rows·cols bf16; src holds rows rows of ld ≥ cols elements.
    unsafe { ops.copy2d(src, ld, ptr(&t, ops.s)?, cols, rows, cols)? };
    Ok(t)
}
