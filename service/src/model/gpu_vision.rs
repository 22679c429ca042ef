//! The embedding stage on CUDA in bf16 as one captured graph per token layout (`Key`: L and the prompt
//! length): both views' u8 images → per-backbone normalisation → DINOv2 and SigLIP with the views batched
//! (GEMMs over views·tokens rows, attention per view) → feature concat → projector straight into E's visual
//! rows; proprio projector into its row; token embeddings gathered into the BOS / prompt / stop rows; the
//! action slots zeroed. What `OftPolicy::embed` computes op by op, with these fusions:
//!   qkv GEMM + bias → flash attention reading q, k, v in place (row stride 3D: no split kernel, no RoPE in
//!   a ViT); proj GEMM + bias → residual_layernorm
//!   (x += ls1 ⊙ o, h = norm2(x)); fc1 GEMM + bias + GELU (cuBLASLt's tanh-GELU epilogue, `fused_gelu`; the
//!   projector's GELUs too); fc2 → residual_layernorm with the next block's norm1.
//!
//! The two backbones are independent until the concat: the capture forks SigLIP onto the backend's `side`
//! stream (its own cuBLASLt handle and scratch buffers) and joins it back before the projector, so a replay
//! runs DINOv2 and SigLIP at once (their GEMMs are 522 and 512 rows: one backbone alone leaves most SMs idle).
//!
//! Per replay the host writes: the u8 views at the model's size (a resize, when the view is another size,
//! stays on the host), the normalised proprio (bf16 bits), the token ids. The graph starts with one kernel
//! for both views: the TF centre crop (bit-exact with the CPU op) and both backbones' normalisation. The
//! outputs the gates and tests read (cropped u8 views, pixels, features, projector rows, proprio token) are
//! copied out of the workspace into tensors.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use cleangate_kernels::cuda::attention_flash::{
    flash_padded_dim, flash_part_len, launch_flash_raw, split_count_from_env, FlashRaw, FLASH_COLS,
};
use cleangate_kernels::cuda::blas::{Epilogue, GemmShape, GemmTypes};
use cleangate_kernels::cuda::launch::{drv, ptr};
use cleangate_kernels::cuda::raw::RawOps;
use cleangate_kernels::cuda::Blas;
use cleangate_kernels::cuda_backend::CudaBackend;
use cleangate_kernels::{DType, Device, KernelError, StreamRole, Tensor};
use half::bf16;
use parking_lot::Mutex;
use std::collections::HashMap;

use super::config::ImageNorm;
use super::error::InferError;
use super::gpu_graph::{copy_d2d, tensor_from, Buf, Graph};
use super::gpu_vit_pair::{strided_tensor, PairBufs, PairShape};
use super::layout::TokenLayout;
use super::projector::{ProprioProjector, VisionProjector};
use super::vit::Vit;
use super::weights::Linear;

/// A GEMM queued on one branch's stream: (x, W, bias, y, rows, GELU after it).
type GemmFn<'a> = dyn Fn(u64, &Tensor, Option<&Tensor>, u64, usize, bool) -> Result<(), KernelError> + 'a;

/// Whether the MLP GELUs of this bf16 graph are cuBLASLt's tanh-GELU epilogue (default) rather than a separate
/// exact-erf kernel after the GEMM (`CLEANGATE_EXACT_GELU=1`). The models ask for exact GELU; the two differ by
/// at most 4.7e-4 in absolute value (at x ≈ −2.7, where the output is ≈ −0.009), which over an activation
/// tensor is 1–2e-4 relative L2 (normal inputs of std 1–3), a tenth of one bf16 rounding (≈ 1.1e-3) and far
/// inside the 3e-2 bf16 parity bound; the f32 path never takes this graph and keeps the exact kernel. One
/// kernel launch (and a pass over the views·tokens × mlp activations) less per ViT block and per projector
/// GELU: 53 launches a serve.
pub fn fused_gelu() -> bool {
    std::env::var("CLEANGATE_EXACT_GELU").map_or(true, |v| v != "1")
}

/// One GEMM shape of the embedding graph's ViT branches and the branch whose cuBLASLt handle runs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VisionGemm {
    /// SigLIP's branch (the side stream's handle) rather than DINOv2's (the serve stream's).
    pub side: bool,
    pub shape: GemmShape,
    pub epilogue: Epilogue,
}

/// The weights the embedding graph reads.
pub struct EmbedParts<'a> {
    pub dino: &'a Vit,
    pub siglip: &'a Vit,
    pub projector: &'a VisionProjector,
    pub proprio: &'a ProprioProjector,
    /// Token embedding table (vocab, H) bf16.
    pub table: &'a Tensor,
    pub image_norm: &'a ImageNorm,
    /// The TF centre crop with this area before the normalisation (None: the views as they are).
    pub center_crop: Option<f32>,
}

/// Where one view's u8 (S, S, 3) bytes are.
#[derive(Clone, Copy)]
pub enum ViewBytes<'a> {
    /// On the host: copied into the workspace with the upload.
    Host(&'a [u8]),
    /// On the GPU (resized there from a view of another size: `gpu_resize`), on the serve stream: copied device to
    /// device.
    Device(&'a Tensor),
}

/// `CLEANGATE_GPU_RESIZE=1`: a view of another size than the model's goes up as it came and is resized on the GPU
/// (`image::resize_u8` on CUDA, the CPU's bits) before the embedding graph, instead of on the host before the upload
/// (DESIGN §1 step 4). Off by default until a card has run its tests (session 37 wrote it without one); the benchmarks
/// send 224 frames, so it changes none of their numbers.
pub fn gpu_resize() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| cleangate_kernels::env_switch::env_switch("CLEANGATE_GPU_RESIZE", false))
}

/// One serve's host inputs to the embedding graph.
#[derive(Clone, Copy)]
pub struct EmbedInput<'a> {
    /// The preprocessed u8 views (S, S, 3).
    pub images: &'a [ViewBytes<'a>],
    /// The normalised proprio.
    pub proprio: &'a [f32],
    /// BOS + the N prompt tokens.
    pub ids: &'a [i32],
    /// The </s> id.
    pub stop: i32,
}

/// What one replay produced (tensors on the GPU, copies of workspace ranges).
pub struct GpuEmbed {
    pub e: Tensor,
    /// Per view: the u8 (S, S, 3) image the backbones saw (after the crop), on the GPU.
    pub images: Vec<Tensor>,
    /// Per view: DINOv2 and SigLIP pixels (3, S, S).
    pub pixels: Vec<(Tensor, Tensor)>,
    pub dino: Vec<Tensor>,
    pub siglip: Vec<Tensor>,
    pub projector_out: Tensor,
    pub proprio_token: Tensor,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Key {
    len: usize,
    text: usize,
    /// Both ViTs as one padded pair (`gpu_vit_pair`) rather than two forked branches.
    paired: bool,
}

/// One backbone's buffers, scratch included (each backbone runs on its own stream).
struct VitBufs {
    pix: Buf,     // views × 3·S·S
    patches: Buf, // views·np × D
    x: Buf,       // views·n × D
    mean: Buf,    // 3 f32
    std: Buf,
    cols: Buf, // views·np × patch_ld(3·p·p): the im2col rows, zero-padded
    /// The patch embedding's weight (D, patch_ld(3·p·p)) bf16: the checkpoint's (D, 3·p·p) with zero columns after.
    patch_w: Tensor,
    h: Buf,   // views·n × D
    qkv: Buf, // views·n × 3D: q | k | v column blocks, read in place by the flash kernel
    att: Buf, // views·n × D (and tmp)
    tmp: Buf,
    m: Buf, // views·n × mlp
    /// views · flash_part_len(splits, n, heads, d) f32: the split-KV partials when `vision_splits` > 1.
    part: Buf,
}

/// `CLEANGATE_VISION_SPLITS=N` (1..=MAX_SPLITS; a benchmark switch, session 12): the ViTs' attention splits
/// each query tile's key tiles among N blocks (at most half a tile count each: 2 for 256 / 261 tokens in 64-key
/// tiles) plus one combine launch a layer. Why: a ViT attention launch (2 views × 16 heads × 261 tokens) runs
/// ≈ 17 µs on the H100 for 0.56 GFLOP — 96–160 blocks, each walking 4–5 key tiles in sequence, latency-bound —
/// and split, each block walks 2–3. Measured on the H200 (session 12): slower — a launch alone 0.0167 →
/// 0.0253 ms (DINOv2) and 0.0170 → 0.0283 (SigLIP) with the combine, dense vision stage 3.02 → 3.40 ms — so the
/// default stays 1: the 128–160 unsplit blocks already fill the SMs, and the partials' f32 traffic and the
/// extra launch cost more than the shorter chains save.
pub fn vision_splits() -> usize {
    static SPLITS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *SPLITS.get_or_init(|| {
        split_count_from_env("CLEANGATE_VISION_SPLITS", 1, "the vision attention runs unsplit").unwrap_or(1)
    })
}

/// `CLEANGATE_VISION_SM_TARGET=N` or `=S,D` (a benchmark switch, session 13; unset or 0: off): the GEMMs of the
/// ViT branches (not the projector's: it runs alone after the join) take the cuBLASLt algorithm chosen for N SMs
/// (`CUBLASLT_MATMUL_DESC_SM_COUNT_TARGET`) instead of the whole GPU; `S,D` gives SigLIP's branch S and DINOv2's
/// D. Why: the two backbones' chains, ≈ 1.5 and 1.8 ms of kernels alone, take 3.0 ms side by side (session 7's
/// per-kernel profile against the stage), as if they barely overlapped; a GEMM sized for the whole GPU holds the
/// SMs the other branch's kernels wait for. Returns (SigLIP, DINOv2).
pub fn vision_sm_target() -> (u32, u32) {
    static SMS: std::sync::OnceLock<(u32, u32)> = std::sync::OnceLock::new();
    *SMS.get_or_init(|| {
        let Ok(v) = std::env::var("CLEANGATE_VISION_SM_TARGET") else { return (0, 0) };
        parse_sm_target(&v).unwrap_or_else(|| {
            eprintln!(
                "cleangate: CLEANGATE_VISION_SM_TARGET={v:?} is neither N nor S,D (SM counts); the vision GEMMs target \
                 all SMs"
            );
            (0, 0)
        })
    })
}

/// "N" → (N, N), "S,D" → (S, D); anything else None.
fn parse_sm_target(v: &str) -> Option<(u32, u32)> {
    let parts: Vec<Option<u32>> = v.split(',').map(|p| p.trim().parse::<u32>().ok()).collect();
    match parts.as_slice() {
        [Some(n)] => Some((*n, *n)),
        [Some(s), Some(d)] => Some((*s, *d)),
        _ => None,
    }
}

/// `CLEANGATE_VISION_SERIAL=1` (a benchmark switch, session 13): both backbones on the serve stream, one after
/// the other, no fork — the same kernels and results; against the forked default it measures how much the two
/// branches overlap.
pub fn vision_serial() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("CLEANGATE_VISION_SERIAL").is_ok_and(|v| v == "1"))
}

/// Whether the embedding graph records E's rows that no view feeds (proprio, BOS, prompt, stop, action slots) on the
/// serve stream before the branches' join (session 26; `EmbedGraphs::record`), where that stream waits for the
/// longer SigLIP branch, rather than after the projector, on the critical path. `CLEANGATE_EMBED_ROWS_EARLY=0` (an
/// A/B switch, read once) keeps the old order. Same kernels and the same bits either way. Predicted on the H100: the
/// vision stage ≈ 0.03–0.04 ms shorter (session 22's profile: ≈ 40 µs of kernels, 6 launches); measured (session 27,
/// s27a): −0.007 ms, within run-to-run noise (the kernels take a few µs each in the graph, not their ncu times).
pub fn embed_rows_early() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| cleangate_kernels::env_switch::env_switch("CLEANGATE_EMBED_ROWS_EARLY", true))
}

/// `CLEANGATE_VISION_PAIRED=1` (an A/B switch, session 15; `EmbedGraphs::set_paired` sets it per policy): the
/// two backbones run as one zero-padded pair, each block's GEMMs one strided-batch call over both
/// (`gpu_vit_pair`), instead of two forked branches. Same results up to the GEMMs' summation order. Measured
/// slower on the H200 (vision 2.95 → 3.37 ms), so off.
pub fn vision_paired() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("CLEANGATE_VISION_PAIRED").is_ok_and(|v| v == "1"))
}

/// `CLEANGATE_VISION_GROUPS=1` (an A/B switch, session 16): the ViTs' attention launches follow the key-group
/// rule (`attention_flash::flash_group_kernel_for`) like the decoder's; otherwise they keep one group. Why off:
/// with the key-group kernels in them the vision stage measured 2.96 → 3.02 ms on the H200 (session 16, one
/// process each way; the head stage, which has no attention, was 0.02 ms apart too). A key-group block's 76–92 KB
/// of shared memory and 8–10 warps run beside the other backbone's GEMM CTAs. Returns `FlashRaw::key_groups`.
pub fn vision_key_groups() -> Option<bool> {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let on = *ON.get_or_init(|| std::env::var("CLEANGATE_VISION_GROUPS").is_ok_and(|v| v == "1"));
    if on {
        None
    } else {
        Some(false)
    }
}

/// The splits of a ViT attention launch over `n` tokens: `vision_splits`, with at least 2 key tiles a split.
fn vit_splits(n: usize) -> usize {
    vision_splits().min(n.div_ceil(FLASH_COLS) / 2).max(1)
}

struct Workspace {
    views: usize,
    len_cap: usize,
    img: Buf,  // views × S·S·3 u8: the views as written by the host
    crop: Buf, // views × S·S·3 u8: after the centre crop
    /// The crop's taps (image::center_crop_taps): 2S + 2S i32 and S + S f32; None without a crop.
    taps: Option<(Buf, Buf)>,
    dino: VitBufs,
    siglip: VitBufs,
    positions: Buf, // 0..n i32
    fused: Buf,     // views·np × (Dd + Ds)
    p1: Buf,        // views·np × mid
    p2: Buf,        // views·np × H
    /// The serve's small host inputs in one buffer, so that one copy writes them all (each pageable copy costs
    /// the host several µs before the vision stage can start): `len_cap` token ids, the stop id at `len_cap`, the
    /// proprio (bf16 pairs) from `proprio_at` (16-byte aligned for the GEMM that reads it). I32 elements.
    inputs: Buf,
    proprio_at: usize,
    proprio_h: Buf,
    e: Buf,
}

/// Where the proprio starts in `Workspace::inputs` (I32 elements): at the first 16-byte boundary after the
/// `len_cap` token ids and the stop id.
fn proprio_at(len_cap: usize) -> usize {
    (len_cap + 1).div_ceil(4) * 4
}

fn vit_dims(v: &Vit) -> (usize, usize, usize, usize) {
    let s = &v.arch.spec;
    (s.embed_dim, s.num_prefix_tokens, v.arch.patches(), s.mlp_hidden)
}

/// The row length of the patch GEMM's operands: 3·p·p (588 for p = 14) rounded up to 8 elements, so that a row is a
/// multiple of 16 bytes. cuBLASLt's sm_90 kernels need that; at 1176-byte rows it ran an sm_80 CUTLASS kernel,
/// 16.4 µs a backbone at the start of each branch (H100, session 22's profile). The padding is zeros in both operands.
fn patch_ld(cpp: usize) -> usize {
    cpp.next_multiple_of(8)
}

impl Workspace {
    fn new(
        dev: &Device,
        p: &EmbedParts<'_>,
        views: usize,
        len_cap: usize,
        hidden: usize,
    ) -> Result<Workspace, KernelError> {
        let role = StreamRole::Serve;
        let b = dev.cuda_backend("embed workspace")?;
        let s = b.stream_of(role);
        let bf = |n: usize| Buf::new(dev, role, DType::Bf16, n);
        let size = p.dino.arch.spec.img_size;
        let px = 3 * size * size;
        let (dd, dpre, np, dmlp) = vit_dims(p.dino);
        let (sd, spre, _, smlp) = vit_dims(p.siglip);
        let nmax = np + dpre.max(spre);
        let patch = p.dino.arch.spec.patch_size;
        let kernels = b.kernels()?;
        let ops = RawOps::new(&kernels, s, DType::Bf16)?;
        let cpp = 3 * patch * patch;
        let kp = patch_ld(cpp);
        let vit = |d: usize, pre: usize, mlp: usize, which: usize| -> Result<VitBufs, KernelError> {
            let w = if which == 0 { &p.dino.patch_w } else { &p.siglip.patch_w };
            if w.dims() != [d, cpp] || w.dtype() != DType::Bf16 {
                return Err(KernelError::Invalid {
                    op: "embed workspace",
                    what: format!("patch weight {:?} {} (expected [{d}, {cpp}] bf16)", w.dims(), w.dtype()),
                });
            }
            let patch_w = Tensor::zeros_on(&[d, kp], DType::Bf16, dev, role)?;
            // SAFETY: w is (d, cpp) bf16 and patch_w (d, kp ≥ cpp), both on this device; the copy is queued on the
            // serve stream after patch_w's zero fill.
            unsafe { ops.copy2d(ptr(w, s)?, cpp, ptr(&patch_w, s)?, kp, d, cpp)? };
            let mean = Buf::new(dev, role, DType::F32, 3)?;
            let std = Buf::new(dev, role, DType::F32, 3)?;
            mean.write_bits(s, 0, &p.image_norm.mean[which])?;
            std.write_bits(s, 0, &p.image_norm.std[which])?;
            let rows = views * (np + pre);
            let spec = if which == 0 { &p.dino.arch.spec } else { &p.siglip.arch.spec };
            let splits = vit_splits(np + pre);
            let part_len = if splits > 1 {
                views * flash_part_len(splits, np + pre, spec.num_heads, d / spec.num_heads.max(1))
            } else {
                1
            };
            Ok(VitBufs {
                pix: bf(views * px)?,
                patches: bf(views * np * d)?,
                x: bf(rows * d)?,
                mean,
                std,
                cols: bf(views * np * kp)?,
                patch_w,
                h: bf(rows * d)?,
                qkv: bf(rows * 3 * d)?,
                att: bf(rows * d)?,
                tmp: bf(rows * d)?,
                m: bf(rows * mlp)?,
                part: Buf::new(dev, role, DType::F32, part_len)?,
            })
        };
        let positions = Buf::new(dev, role, DType::I32, nmax)?;
        positions.write_i32(s, &(0..nmax as i32).collect::<Vec<_>>())?;
        let taps = match p.center_crop {
            Some(area) => {
                let t = cleangate_kernels::image::center_crop_taps(size, size, area);
                let (i, f) =
                    (Buf::new(dev, role, DType::I32, t.itab.len())?, Buf::new(dev, role, DType::F32, t.ftab.len())?);
                i.write_i32(s, &t.itab)?;
                f.write_bits(s, 0, &t.ftab)?;
                Some((i, f))
            }
            None => None,
        };
        let mid = p.projector.fc1.out_dim();
        let prop_in = p.proprio.fc1.w.dims()[1];
        Ok(Workspace {
            views,
            len_cap,
            img: Buf::new(dev, role, DType::U8, views * px)?,
            crop: Buf::new(dev, role, DType::U8, views * px)?,
            taps,
            dino: vit(dd, dpre, dmlp, 0)?,
            siglip: vit(sd, spre, smlp, 1)?,
            positions,
            fused: bf(views * np * (dd + sd))?,
            p1: bf(views * np * mid)?,
            p2: bf(views * np * hidden)?,
            inputs: Buf::new(dev, role, DType::I32, proprio_at(len_cap) + prop_in.div_ceil(2))?,
            proprio_at: proprio_at(len_cap),
            proprio_h: bf(hidden)?,
            e: bf(len_cap * hidden)?,
        })
    }
}

struct Runner {
    ws: Workspace,
    graphs: HashMap<Key, Graph>,
    /// The padded pair's buffers and stacked weights, made by the first paired capture.
    pair: Option<PairBufs>,
}

/// The graph-captured embedding stage of one loaded policy (bf16 on CUDA, serve stream).
pub struct EmbedGraphs {
    backend: Arc<CudaBackend>,
    hidden: usize,
    runner: Mutex<Option<Runner>>,
    captures: AtomicUsize,
    /// Whether serves take the paired ViTs (`vision_paired`, `set_paired`).
    paired: AtomicBool,
    /// Said once: why the pair could not be used for this policy.
    pair_refused: AtomicBool,
}

impl EmbedGraphs {
    pub fn new(backend: Arc<CudaBackend>, hidden: usize) -> EmbedGraphs {
        EmbedGraphs {
            backend,
            hidden,
            runner: Mutex::new(None),
            captures: AtomicUsize::new(0),
            paired: AtomicBool::new(vision_paired()),
            pair_refused: AtomicBool::new(false),
        }
    }

    /// Serves from now on run the two ViTs as one padded pair (`on`) or as two forked branches; each layout
    /// has its own graph (captured on first use). For A/B runs in one process and the tests.
    pub fn set_paired(&self, on: bool) {
        self.paired.store(on, Ordering::Relaxed);
    }

    pub fn paired(&self) -> bool {
        self.paired.load(Ordering::Relaxed)
    }

    /// Whether serves run the pair now: asked for, and its buffers made (not refused for this policy's shapes).
    pub fn pair_in_use(&self) -> bool {
        self.paired() && self.runner.lock().as_ref().is_some_and(|r| r.pair.is_some())
    }

    /// The GEMM shapes of the two ViT branches as `record` queues them (forked layout): DINOv2's on the serve
    /// stream's cuBLASLt handle, SigLIP's on the side stream's; patch embedding and the blocks' four, each once.
    pub fn vision_gemms(&self, p: &EmbedParts<'_>, views: usize) -> Vec<VisionGemm> {
        let fuse = fused_gelu();
        let mut out: Vec<VisionGemm> = Vec::new();
        for (side, vit) in [(false, p.dino), (true, p.siglip)] {
            let (_, pre, np, _) = vit_dims(vit);
            let rows = views * (np + pre);
            let mut add_nk = |(n, k): (usize, usize), bias: bool, t: usize, gelu: bool| {
                let epilogue = match (bias, gelu && fuse) {
                    (true, false) => Epilogue::Bias,
                    (true, true) => Epilogue::BiasGeluTanh,
                    (false, false) => Epilogue::None,
                    (false, true) => Epilogue::GeluTanh,
                };
                let g = VisionGemm { side, shape: GemmShape { t, k, n }, epilogue };
                if !out.contains(&g) {
                    out.push(g);
                }
            };
            let dims = |w: &Tensor| (w.dims()[0], w.dims().get(1).copied().unwrap_or(0));
            // The patch GEMM runs on the padded rows (`patch_ld`).
            let (pn, pk) = dims(&vit.patch_w);
            add_nk((pn, patch_ld(pk)), true, views * np, false);
            for b in &vit.blocks {
                add_nk(dims(&b.qkv.w), b.qkv.b.is_some(), rows, false);
                add_nk(dims(&b.proj.w), b.proj.b.is_some(), rows, false);
                add_nk(dims(&b.fc1.w), b.fc1.b.is_some(), rows, true);
                add_nk(dims(&b.fc2.w), b.fc2.b.is_some(), rows, false);
            }
        }
        out
    }

    fn handle(&self, g: &VisionGemm) -> Result<Arc<Blas>, KernelError> {
        if g.side {
            self.backend.side_blas()
        } else {
            self.backend.blas(StreamRole::Serve)
        }
    }

    /// The cuBLASLt heuristic's candidates for `g` (0 until a serve has planned it).
    pub fn candidates(&self, g: &VisionGemm) -> Result<usize, KernelError> {
        Ok(self.handle(g)?.candidate_count(GemmTypes::Bf16, g.shape, g.epilogue, 1))
    }

    /// Makes candidate `rank` the algorithm of `g` and drops the captured embedding graphs (they hold the old
    /// algorithm), so that the next serve captures again with it. The vision-stage tuning's step
    /// (`OftPolicy::tune_vision_gemms`).
    pub fn choose(&self, g: &VisionGemm, rank: usize) -> Result<(), KernelError> {
        // SM target 0: the plans `record` makes unless CLEANGATE_VISION_SM_TARGET is set; `choose` covers both.
        self.handle(g)?.choose(GemmTypes::Bf16, g.shape, g.epilogue, 1, rank);
        if let Some(r) = self.runner.lock().as_mut() {
            r.graphs.clear();
        }
        Ok(())
    }

    /// Whether the flash kernel covers both backbones' head dims.
    pub fn supports(&self, p: &EmbedParts<'_>) -> bool {
        let ok = |v: &Vit| {
            let s = &v.arch.spec;
            s.num_heads > 0
                && s.embed_dim.is_multiple_of(s.num_heads)
                && flash_padded_dim(s.embed_dim / s.num_heads).is_some()
        };
        let loaded = self.backend.kernels().map(|k| k.func("attention_flash_bf16_d128").is_ok()).unwrap_or(false);
        loaded && ok(p.dino) && ok(p.siglip) && p.dino.arch.patches() == p.siglip.arch.patches()
    }

    pub fn captures(&self) -> usize {
        self.captures.load(Ordering::Relaxed)
    }

    /// Runs the embedding stage on `input`. `uploaded` is called once the host's copies are queued, before the
    /// graph's launch (the serve's upload stage ends there); `taps`: also copy out the per-view taps.
    pub fn embed(
        &self,
        p: &EmbedParts<'_>,
        input: &EmbedInput<'_>,
        layout: &TokenLayout,
        uploaded: &mut dyn FnMut(),
        taps: bool,
    ) -> Result<GpuEmbed, InferError> {
        let EmbedInput { images, proprio, ids, stop } = *input;
        let dev = p.table.device().clone();
        let s = self.backend.stream.clone();
        let views = images.len();
        let mut slot = self.runner.lock();
        if !slot.as_ref().is_some_and(|r| r.ws.views == views && r.ws.len_cap >= layout.len) {
            let cap = layout.len.max(slot.as_ref().map_or(0, |r| r.ws.len_cap));
            *slot = Some(Runner {
                ws: Workspace::new(&dev, p, views, cap, self.hidden)?,
                graphs: HashMap::new(),
                pair: None,
            });
        }
        let Some(runner) = slot.as_mut() else {
            return Err(InferError::Plan { message: "embed runner missing".into() });
        };
        super::upload_trace::mark("runner");
        let size = p.dino.arch.spec.img_size;
        let px = 3 * size * size;
        for (v, img) in images.iter().enumerate() {
            let wrong = |what: String| Err(InferError::View { index: v, message: what });
            match img {
                ViewBytes::Host(b) if b.len() != px => return wrong(format!("{} bytes, expected {px}", b.len())),
                // From pageable memory: the driver stages it (s24a: a page-locked staging buffer of our own measured
                // 0.05–0.2 ms slower in the upload stage).
                ViewBytes::Host(b) => runner.ws.img.write_bits(&s, v * px, b)?,
                ViewBytes::Device(t) if t.dtype() != DType::U8 || !t.device().is_cuda() || t.len() != px => {
                    return wrong(format!(
                        "a {} view tensor of {} on {}, expected {px} u8",
                        t.dtype(),
                        t.len(),
                        t.device().name()
                    ))
                }
                // SAFETY: t holds px u8 on this device (checked above), the workspace's img views · px; t was written
                // on the serve stream, this copy is queued after it, and the caller keeps t until this returns.
                ViewBytes::Device(t) => unsafe { copy_d2d(&s, runner.ws.img.at(v * px), ptr(t, &s)?, px)? },
            }
        }
        super::upload_trace::mark("views_htod");
        let ws = &runner.ws;
        if ids.len() > ws.len_cap {
            return Err(InferError::Plan { message: format!("{} token ids for {} rows", ids.len(), ws.len_cap) });
        }
        let mut small = vec![0i32; ws.proprio_at + proprio.len().div_ceil(2)];
        small[..ids.len()].copy_from_slice(ids);
        small[ws.len_cap] = stop;
        for (i, &x) in proprio.iter().enumerate() {
            // Two bf16 an i32 element, the lower address (low half) first.
            let w = &mut small[ws.proprio_at + i / 2];
            *w |= (u32::from(bf16::from_f32(x).to_bits()) << (16 * (i % 2))) as i32;
        }
        ws.inputs.write_i32(&s, &small)?;
        super::upload_trace::mark("small_htod");
        let paired = self.paired() && self.make_pair(p, runner, &dev)?;
        let key = Key { len: layout.len, text: ids.len(), paired };
        if !runner.graphs.contains_key(&key) {
            // The two backbones' branches run at their streams' priorities (CLEANGATE_BRANCH_PRIORITY).
            let node_priority = self.backend.priorities.node_priority;
            let pair = if paired { runner.pair.as_ref() } else { None };
            let g = Graph::capture_after_eager_pass(&s, node_priority, || {
                self.record(p, &runner.ws, pair, layout, ids.len())
            })?;
            self.captures.fetch_add(1, Ordering::Relaxed);
            runner.graphs.insert(key, g);
        }
        super::upload_trace::mark("graph_key");
        uploaded(); // the views' copy is queued (the upload stage ends here)
        runner.graphs[&key].launch()?;
        let ws = &runner.ws;
        let h = self.hidden;
        let role = StreamRole::Serve;
        let copy = |src: u64, rows: usize, cols: usize| tensor_from(&dev, role, DType::Bf16, src, rows, cols);
        let (dd, dpre, np, _) = vit_dims(p.dino);
        let (sd, spre, _, _) = vit_dims(p.siglip);
        // The per-view taps (cropped images, pixels, backbone features) are copies the serve path never reads
        // (10 copies for 2 views, each a node on the serve stream before the decoder): only when asked.
        let tap_views = if taps { views } else { 0 };
        let images = (0..tap_views)
            .map(|v| tensor_from(&dev, role, DType::U8, ws.crop.at(v * px), size * size, 3)?.reshape(&[size, size, 3]))
            .collect::<Result<Vec<_>, _>>()?;
        let mut out = GpuEmbed {
            e: copy(ws.e.p, layout.len, h)?,
            images,
            pixels: Vec::new(),
            dino: Vec::new(),
            siglip: Vec::new(),
            projector_out: copy(ws.e.at(h), views * np, h)?,
            proprio_token: copy(ws.e.at(layout.proprio * h), 1, h)?,
        };
        // The paired layout's features need a strided copy (a kernel); the forked one's are contiguous.
        let pair = runner.pair.as_ref().filter(|_| paired);
        let kernels = if pair.is_some() && taps { Some(self.backend.kernels()?) } else { None };
        let ops = match &kernels {
            Some(k) => Some(RawOps::new(k, &s, DType::Bf16)?),
            None => None,
        };
        for v in 0..tap_views {
            let pd = copy(ws.dino.pix.at(v * px), 3, size * size)?.reshape(&[3, size, size])?;
            let ps = copy(ws.siglip.pix.at(v * px), 3, size * size)?.reshape(&[3, size, size])?;
            out.pixels.push((pd, ps));
            match (pair, &ops) {
                // The pair's x: backbone b's rows `width` apart from b·rows·width on.
                (Some(pair), Some(ops)) => {
                    let w = pair.shape.width;
                    let feat = |b: usize, pre: usize, d: usize| {
                        let n = np + pre;
                        strided_tensor(&dev, ops, pair.x_at(b) + (2 * (v * n + pre) * w) as u64, (np, d, w))
                    };
                    out.dino.push(feat(0, dpre, dd)?);
                    out.siglip.push(feat(1, spre, sd)?);
                }
                _ => {
                    out.dino.push(copy(ws.dino.x.at((v * (np + dpre) + dpre) * dd), np, dd)?);
                    out.siglip.push(copy(ws.siglip.x.at((v * (np + spre) + spre) * sd), np, sd)?);
                }
            }
        }
        Ok(out)
    }

    /// Makes the runner's pair buffers on first use; false (said once on stderr) where the two backbones
    /// cannot be padded to one shape, and the serves keep the forked branches.
    fn make_pair(&self, p: &EmbedParts<'_>, runner: &mut Runner, dev: &Device) -> Result<bool, KernelError> {
        if runner.pair.as_ref().is_some_and(|pb| pb.shape.views == runner.ws.views) {
            return Ok(true);
        }
        match PairShape::new(p.dino, p.siglip, runner.ws.views) {
            Ok(shape) => {
                let kernels = self.backend.kernels()?;
                let ops = RawOps::new(&kernels, &self.backend.stream, DType::Bf16)?;
                runner.pair = Some(PairBufs::new(dev, &ops, p.dino, p.siglip, shape)?);
                Ok(true)
            }
            Err(why) => {
                if !self.pair_refused.swap(true, Ordering::Relaxed) {
                    eprintln!("cleangate: the two vision backbones cannot run as one padded pair ({why}); they run as two branches");
                }
                Ok(false)
            }
        }
    }

    fn record(
        &self,
        p: &EmbedParts<'_>,
        ws: &Workspace,
        pair: Option<&PairBufs>,
        layout: &TokenLayout,
        text: usize,
    ) -> Result<(), KernelError> {
        let s = self.backend.stream.clone();
        let side = self.backend.side.clone();
        let kernels = self.backend.kernels()?;
        let blas = self.backend.blas(StreamRole::Serve)?;
        let side_blas = self.backend.side_blas()?;
        let ops = RawOps::new(&kernels, &s, DType::Bf16)?;
        let side_ops = RawOps::new(&kernels, &side, DType::Bf16)?;
        let fuse = fused_gelu();
        let (siglip_sms, dino_sms) = vision_sm_target();
        // gelu: the GELU that follows this GEMM, as its epilogue (`fused_gelu`) or as the exact kernel after it.
        // sms: the SM count the algorithm is chosen for (0: all; the branches' GEMMs take `vision_sm_target`).
        let gemm_on = |blas: &Blas,
                       ops: &RawOps<'_>,
                       x: u64,
                       w: &Tensor,
                       bias: Option<&Tensor>,
                       y: u64,
                       t: usize,
                       gelu: bool,
                       sms: u32| {
            let (n, k) = w.dims2("embed graph", "weight")?;
            let (epi, b) = match (bias, gelu && fuse) {
                (Some(b), false) => (Epilogue::Bias, ptr(b, blas.stream())?),
                (Some(b), true) => (Epilogue::BiasGeluTanh, ptr(b, blas.stream())?),
                (None, false) => (Epilogue::None, 0),
                (None, true) => (Epilogue::GeluTanh, 0),
            };
            // SAFETY: x holds t·k bf16 (a workspace range), W is (n, k) bf16, the bias n bf16, y holds t·n.
            unsafe {
                let w = ptr(w, blas.stream())?;
                blas.linear_raw_on(GemmTypes::Bf16, GemmShape { t, k, n }, epi, (x, w, b, y), sms)?;
                if gelu && !fuse {
                    ops.gelu(y, t * n)?;
                }
            }
            Ok(())
        };
        let gemm = |x: u64, w: &Tensor, bias: Option<&Tensor>, y: u64, t: usize, gelu: bool| {
            gemm_on(&blas, &ops, x, w, bias, y, t, gelu, dino_sms)
        };
        let side_gemm = |x: u64, w: &Tensor, bias: Option<&Tensor>, y: u64, t: usize, gelu: bool| {
            gemm_on(&side_blas, &side_ops, x, w, bias, y, t, gelu, siglip_sms)
        };
        // The projector and proprio GEMMs run after the join, alone: the whole GPU.
        let lin = |x: u64, l: &Linear, y: u64, t: usize, gelu: bool| {
            gemm_on(&blas, &ops, x, &l.w, l.b.as_ref(), y, t, gelu, 0)
        };
        let views = ws.views;
        let size = p.dino.arch.spec.img_size;
        let np = p.dino.arch.patches();
        let (dd, _, _, _) = vit_dims(p.dino);
        let (sd, _, _, _) = vit_dims(p.siglip);
        let fw = dd + sd;
        let h = self.hidden;
        // E's rows that no view feeds: the proprio token (fc1 GELU fc2 of the uploaded proprio), the BOS, prompt and
        // stop rows (token embeddings) and the zero action slots. By default (`embed_rows_early`) on the serve stream
        // after the DINOv2 branch and before the join, where that stream would wait for the longer SigLIP branch
        // (session 22's profile: ≈ 40 µs of kernels, on the critical path after the projector). Nothing in either
        // branch touches E. With the paired backbones (one chain after the join) they go after the projector.
        let early = embed_rows_early() && pair.is_none();
        let rows_without_views = || -> Result<(), KernelError> {
            lin(ws.inputs.at(ws.proprio_at), &p.proprio.fc1, ws.proprio_h.p, 1, true)?;
            lin(ws.proprio_h.p, &p.proprio.fc2, ws.e.at(layout.proprio * h), 1, false)?;
            let vocab = p.table.dims()[0];
            let table = ptr(p.table, &s)?;
            // SAFETY: workspace ranges sized by `Workspace::new` (len_cap ≥ layout.len rows of E, the inputs'
            // ids), the (vocab, h) table.
            unsafe {
                ops.gather_rows(table, ws.inputs.p, ws.e.at(layout.bos * h), 1, vocab, h)?;
                ops.gather_rows(table, ws.inputs.at(1), ws.e.at(layout.prompt.start * h), text - 1, vocab, h)?;
                ops.gather_rows(table, ws.inputs.at(ws.len_cap), ws.e.at(layout.stop * h), 1, vocab, h)?;
                let a = &layout.action_slots;
                ops.zero(ws.e.at(a.start * h), a.len() * h * 2)?;
            }
            Ok(())
        };
        // SAFETY (all raw calls): addresses are workspace ranges sized by `Workspace::new` for these dims
        // (views, patches, widths, len_cap ≥ layout.len) or weights of the shapes their structs document.
        // Both views: crop (or copy) and both backbones' pixels, one kernel. Then fork: SigLIP on the side
        // stream after everything queued so far; DINOv2 on the serve stream; the projector after the join.
        unsafe {
            let taps = ws.taps.as_ref().map_or((0, 0), |(i, f)| (i.p, f.p));
            let (d, sg) = (&ws.dino, &ws.siglip);
            ops.crop_normalize2(
                ws.img.p,
                ws.crop.p,
                taps,
                (d.mean.p, d.std.p, d.pix.p),
                (sg.mean.p, sg.std.p, sg.pix.p),
                size,
                size,
                views,
            )?;
        }
        let serial = vision_serial() && pair.is_none();
        if !serial {
            side.join(&s).map_err(drv("cuStreamWaitEvent (fork)"))?;
        }
        if let Some(pair) = pair {
            // Each backbone's patch embedding and first LayerNorm on its own branch, then the blocks of both as
            // one chain of batched GEMMs (`gpu_vit_pair`), then both backbones' tokens into the concat.
            unsafe {
                let branches: [(usize, &VitBufs, &Vit, &RawOps<'_>, &GemmFn<'_>); 2] =
                    [(0, &ws.dino, p.dino, &ops, &gemm), (1, &ws.siglip, p.siglip, &side_ops, &side_gemm)];
                for (b, vb, vit, o, g) in branches {
                    self.record_patches(o, g, vit, vb, views)?;
                    pair.prologue(o, vit, b, vb.patches.p)?;
                }
                s.join(&side).map_err(drv("cuStreamWaitEvent (join)"))?;
                pair.blocks(&blas, (&ops, &side_ops), (p.dino, p.siglip), ws.positions.p, fuse)?;
                let w = pair.shape.width;
                for (b, vit, col) in [(0, p.dino, 0), (1, p.siglip, dd)] {
                    let (d, pre, _, _) = vit_dims(vit);
                    for v in 0..views {
                        let src = pair.x_at(b) + (2 * (v * (np + pre) + pre) * w) as u64;
                        ops.copy2d(src, w, ws.fused.at(v * np * fw + col), fw, np, d)?;
                    }
                }
            }
        } else {
            unsafe {
                let (sops, sgemm): (&RawOps<'_>, &GemmFn<'_>) =
                    if serial { (&ops, &gemm) } else { (&side_ops, &side_gemm) };
                let branches: [(&VitBufs, &Vit, usize, &RawOps<'_>, &GemmFn<'_>); 2] =
                    [(&ws.dino, p.dino, 0usize, &ops, &gemm), (&ws.siglip, p.siglip, dd, sops, sgemm)];
                for (vb, vit, col, ops, gemm) in branches {
                    self.record_vit(ops, gemm, vit, vb, (views, ws.positions.p))?;
                    let (d, pre, _, _) = vit_dims(vit);
                    for v in 0..views {
                        ops.copy2d(vb.x.at((v * (np + pre) + pre) * d), d, ws.fused.at(v * np * fw + col), fw, np, d)?;
                    }
                }
            }
            if early {
                rows_without_views()?;
            }
            if !serial {
                s.join(&side).map_err(drv("cuStreamWaitEvent (join)"))?;
            }
        }
        // Projector: fc1 GELU fc2 GELU fc3 → E rows 1..1+views·np.
        let rows = views * np;
        lin(ws.fused.p, &p.projector.fc1, ws.p1.p, rows, true)?;
        lin(ws.p1.p, &p.projector.fc2, ws.p2.p, rows, true)?;
        lin(ws.p2.p, &p.projector.fc3, ws.e.at(layout.views[0].start * h), rows, false)?;
        if !early {
            rows_without_views()?;
        }
        Ok(())
    }

    /// One backbone's patch embedding over all views on `ops`' stream: pixels vb.pix → im2col → GEMM + bias
    /// → vb.patches (views·np, D).
    unsafe fn record_patches(
        &self,
        ops: &RawOps<'_>,
        gemm: &GemmFn<'_>,
        vit: &Vit,
        vb: &VitBufs,
        views: usize,
    ) -> Result<(), KernelError> {
        let spec = &vit.arch.spec;
        let (size, patch) = (spec.img_size, spec.patch_size);
        let np = vit.arch.patches();
        let kp = patch_ld(3 * patch * patch);
        for v in 0..views {
            ops.im2col(vb.pix.at(v * 3 * size * size), vb.cols.at(v * np * kp), (3, size, size), patch, kp)?;
        }
        gemm(vb.cols.p, &vb.patch_w, Some(&vit.patch_b), vb.patches.p, views * np, false)
    }

    /// One backbone over all views on `ops`' stream: pixels vb.pix → tokens vb.x after block depth−2.
    unsafe fn record_vit(
        &self,
        ops: &RawOps<'_>,
        gemm: &GemmFn<'_>,
        vit: &Vit,
        vb: &VitBufs,
        (views, positions): (usize, u64),
    ) -> Result<(), KernelError> {
        let s = ops.s;
        let spec = &vit.arch.spec;
        let (d, pre, np, _) = vit_dims(vit);
        let n = np + pre;
        let rows = views * n;
        let hd = d / spec.num_heads;
        let dp =
            flash_padded_dim(hd).ok_or(KernelError::Invalid { op: "embed graph", what: format!("head dim {hd}") })?;
        // VitBufs::part was sized for this count.
        let splits = vit_splits(n);
        // Programmatic dependent launches (`cuda::pdl`) for ours after the patch GEMM: each follows a kernel on
        // this branch's stream (the im2cols come first: the branch's opening launch).
        let pdl = self.backend.pdl(cleangate_kernels::cuda::pdl::PdlStage::Vision);
        let pops = ops.with_pdl(pdl);
        self.record_patches(ops, gemm, vit, vb, views)?;
        let prefix = match &vit.prefix {
            Some(t) => ptr(t, s)?,
            None => 0,
        };
        pops.vit_assemble(vb.patches.p, ptr(&vit.pos, s)?, prefix, vb.x.p, views, pre, np, (d, d))?;
        let Some(first) = vit.blocks.first() else { return Ok(()) };
        pops.layernorm(vb.x.p, ptr(&first.norm1.w, s)?, ptr(&first.norm1.b, s)?, vb.h.p, rows, d, first.norm1.eps)?;
        let opt = |t: &Option<Tensor>| -> Result<u64, KernelError> {
            match t {
                Some(t) => ptr(t, s),
                None => Ok(0),
            }
        };
        // A timing experiment's left-out launches (`ablate`, `CLEANGATE_VISION_ABLATE`); none by default.
        let ab = super::ablate::Ablation::vision();
        for (i, b) in vit.blocks.iter().enumerate() {
            if !ab.has("qkv") {
                gemm(vb.h.p, &b.qkv.w, b.qkv.b.as_ref(), vb.qkv.p, rows, false)?;
            }
            // Both views in one launch (grid z), each attending within its own n tokens; q, k and v are read
            // in place from the qkv GEMM's output (row stride 3D; no RoPE in a ViT, so no split kernel).
            let (q_rs, kv_rs) = FlashRaw::fused_qkv_strides(spec.num_heads, spec.num_heads, hd);
            let fr = FlashRaw {
                nq: n,
                nf: n,
                nb: 0,
                nb_total: 0,
                heads: spec.num_heads,
                kv_heads: spec.num_heads,
                d: hd,
                dp,
                causal: false,
                qp: vb.qkv.p,
                qpos: positions,
                kp: vb.qkv.at(d),
                vp: vb.qkv.at(2 * d),
                kvp: positions,
                bk: 0,
                bv: 0,
                brows: 0,
                bpos: 0,
                batch: views,
                zstride: n * d,
                zstride_in: n * 3 * d,
                q_rs,
                kv_rs,
                splits,
                part: if splits > 1 { vb.part.p } else { 0 },
                pdl,
                // One key group unless CLEANGATE_VISION_GROUPS=1 (`vision_key_groups`: measured slower here).
                key_groups: vision_key_groups(),
                base_distinct: false,
                rope: 0,
                rope_rows: 0,
                inv_freq: 0,
            };
            if !ab.has("flash") {
                launch_flash_raw(ops.k, s, &fr, vb.att.p, 0, 0)?;
            }
            if !ab.has("proj") {
                gemm(vb.att.p, &b.proj.w, b.proj.b.as_ref(), vb.tmp.p, rows, false)?;
            }
            let (w2, b2) = (ptr(&b.norm2.w, s)?, ptr(&b.norm2.b, s)?);
            if !ab.has("norm") {
                pops.residual_layernorm(vb.x.p, vb.tmp.p, opt(&b.ls1)?, w2, b2, vb.h.p, rows, d, b.norm2.eps)?;
            }
            if !ab.has("fc1") {
                gemm(vb.h.p, &b.fc1.w, b.fc1.b.as_ref(), vb.m.p, rows, true)?;
            }
            if !ab.has("fc2") {
                gemm(vb.m.p, &b.fc2.w, b.fc2.b.as_ref(), vb.tmp.p, rows, false)?;
            }
            match vit.blocks.get(i + 1) {
                _ if ab.has("norm") => {}
                Some(nb) => {
                    let (w1, b1) = (ptr(&nb.norm1.w, s)?, ptr(&nb.norm1.b, s)?);
                    pops.residual_layernorm(vb.x.p, vb.tmp.p, opt(&b.ls2)?, w1, b1, vb.h.p, rows, d, nb.norm1.eps)?
                }
                None => pops.residual_layernorm(vb.x.p, vb.tmp.p, opt(&b.ls2)?, 0, 0, 0, rows, d, 0.0)?,
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::parse_sm_target;

    #[test]
    fn sm_target_is_one_count_or_two() {
        assert_eq!(parse_sm_target("66"), Some((66, 66)));
        assert_eq!(parse_sm_target("76, 56"), Some((76, 56)));
        assert_eq!(parse_sm_target("0"), Some((0, 0)));
        for bad in ["", "x", "1,2,3", "66,", "-4"] {
            assert_eq!(parse_sm_target(bad), None, "{bad:?}");
        }
    }
}
