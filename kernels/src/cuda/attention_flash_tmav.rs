//! The ViTs' attention on TMA loads and wgmma (`cuda/attention_flash_tma.cu`'s FTV_KERNEL, sm_90a): head_dim 64
//! (DINOv2-L) and 72 (SigLIP-SO400M), bidirectional, both views of a launch in grid z.
//!
//! `launch_flash_raw` (attention_flash.rs) sends a launch here when `kernel_for` accepts it and the kernels are on
//! (`Kernels::tma_vision`: the family loaded on an sm_90 card, unless `CLEANGATE_VISION_TMA=0` or
//! `CLEANGATE_FLASH_TMA=0`). Why: the mma.sync kernels ran the embedding graph's 49 attention launches at ≈ 33
//! TFLOP/s, and leaving them out shortened the vision stage by 0.39 ms (H100, session 29): the loader and the per-tile
//! barrier the decoder's TMA kernels removed in session 30.
//!
//! Shapes: q (batch · nq rows, q_rs apart; sequence z `zstride_in` elements on) with head h at columns h·d..; k and v
//! likewise over nf rows with kv head kh at kh·d..; out (nq, heads·d) packed a sequence, sequence z at `zstride`.
//! Each of q, k and v is read through a 4-D tensor map (head dim, head, row, sequence) whose boxes are 64 dims × 1 ×
//! 64 rows × 1 in the 128-byte swizzle, so what lies past the head dim (72..127 of SigLIP's second box) or past a
//! sequence's rows reads as zeros. Grid (⌈nq / rows⌉, heads, batch), `VisionKernel::threads`, `smem_bytes` of dynamic
//! shared memory.

use std::ffi::c_void;

use cudarc::driver::sys;
use cudarc::driver::sys::CUfunction_attribute;
use cudarc::driver::{CudaStream, LaunchConfig};

use super::attention_flash::{scale_log2, FlashRaw};
use super::pdl::{arg, launch as pdl_launch};
use super::tensor_map::encode_bf16;
use super::Kernels;
use crate::cuda::launch::{drv, ensure};
use crate::error::{KernelError, Result};

/// How a CTA covers its query rows (FTV_KERNEL's NQ, KS).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// One warpgroup of 64 query rows walking every key tile.
    Rows64,
    /// Two warpgroups of 64 rows each (128 rows a CTA) sharing every K/V tile.
    Rows128,
    /// Two warpgroups on the same 64 rows, each walking half of the key tiles, merged at the end.
    Split,
}

/// One entry point: the head dim it serves, its boxes of 64 dims a row, its K/V stages and its shape (FTV_KERNEL's
/// DB, ST, NQ and KS).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VisionKernel {
    pub name: &'static str,
    pub d: usize,
    pub boxes: usize,
    pub stages: usize,
    pub shape: Shape,
}

impl VisionKernel {
    /// Query warpgroups of a CTA (NQ) and key parts (KS).
    pub fn warpgroups(&self) -> (usize, usize) {
        match self.shape {
            Shape::Rows64 => (1, 1),
            Shape::Rows128 => (2, 1),
            Shape::Split => (1, 2),
        }
    }
    /// Query rows of a CTA and its threads.
    pub fn rows(&self) -> usize {
        64 * self.warpgroups().0
    }
    pub fn threads(&self) -> usize {
        let (nq, ks) = self.warpgroups();
        128 * nq * ks
    }
}

const fn vk(name: &'static str, d: usize, boxes: usize, stages: usize, shape: Shape) -> VisionKernel {
    VisionKernel { name, d, boxes, stages, shape }
}

/// The entry points, as FTV_KERNEL declares them (the launcher_agrees test reads the source).
pub const KERNELS: [VisionKernel; 6] = [
    vk("attention_flash_tmav_d64", 64, 1, 5, Shape::Rows64),
    vk("attention_flash_tmav2_d64", 64, 1, 5, Shape::Rows128),
    vk("attention_flash_tmavs_d64", 64, 1, 6, Shape::Split),
    vk("attention_flash_tmav_d72", 72, 2, 4, Shape::Rows64),
    vk("attention_flash_tmav2_d72", 72, 2, 4, Shape::Rows128),
    vk("attention_flash_tmavs_d72", 72, 2, 4, Shape::Split),
];
/// Their names (part of the TMA flash family's functions).
pub const FUNCTIONS: [&str; KERNELS.len()] = {
    let mut names = [""; KERNELS.len()];
    let mut i = 0;
    while i < KERNELS.len() {
        names[i] = KERNELS[i].name;
        i += 1;
    }
    names
};
/// Rows of a TMA box (a warpgroup's query rows, a key tile) and bytes of one box (64 rows × 64 bf16).
const BOX_ROWS: usize = 64;
const BOX_BYTES: usize = 64 * 64 * 2;

/// `CLEANGATE_VISION_TMA`, read once: unset or `1` on with the default shape (`DEFAULT_SHAPE`), `0` off (the vision
/// launches keep the mma.sync kernels; the A/B switch), `64`, `128` or `s` on with that shape; anything else warns
/// and means on.
pub fn wanted() -> bool {
    mode().is_some()
}

/// The shape the launches take (None: the kernels off).
pub fn shape() -> Option<Shape> {
    mode()
}

/// The shape of `CLEANGATE_VISION_TMA` unset: the key split, the fastest in the embedding graph (H100, session 33,
/// s33b: the vision stage p50, the mean over the seven target arms of one process, two rounds: split 2.49 / 2.45 ms,
/// 128-row CTAs 2.52 / 2.51, 64-row CTAs 2.58 / 2.51, the mma.sync kernels 2.54 / 2.59; with the attention left out
/// 2.21).
pub const DEFAULT_SHAPE: Shape = Shape::Split;

fn mode() -> Option<Shape> {
    static MODE: std::sync::OnceLock<Option<Shape>> = std::sync::OnceLock::new();
    *MODE.get_or_init(|| parse_switch(std::env::var("CLEANGATE_VISION_TMA").ok().as_deref()))
}

fn parse_switch(v: Option<&str>) -> Option<Shape> {
    match v.map(str::trim) {
        None | Some("") | Some("1") => Some(DEFAULT_SHAPE),
        Some("0") => None,
        Some("64") => Some(Shape::Rows64),
        Some("128") => Some(Shape::Rows128),
        Some("s") => Some(Shape::Split),
        Some(other) => {
            eprintln!(
                "cleangate: CLEANGATE_VISION_TMA={other} is not 0, 1, 64, 128 or s; the vision TMA kernels stay on"
            );
            Some(DEFAULT_SHAPE)
        }
    }
}

/// Dynamic shared memory of `k`: 1024 bytes of alignment slack, each query warpgroup's Q boxes, the stages' K and V
/// boxes, 1 + 2·stages mbarriers. The split's merge reuses the stages.
pub fn smem_bytes(k: &VisionKernel) -> usize {
    let nq = k.warpgroups().0;
    1024 + nq * k.boxes * BOX_BYTES + k.stages * 2 * k.boxes * BOX_BYTES + 8 * (1 + 2 * k.stages)
}

/// The kernel of shape `shape` for the launch `c`, or None when these kernels do not apply to it: head_dim 64 or 72
/// (at its padded dim), bidirectional, no KV base, unsplit, no statistics wanted (`stats`), no key groups forced, no
/// RoPE, at least one query row and one key.
pub fn kernel_for(c: &FlashRaw, stats: bool, shape: Shape) -> Option<VisionKernel> {
    let applies = c.nb == 0
        && !c.causal
        && c.splits == 1
        && !stats
        && c.key_groups != Some(true)
        && c.rope == 0
        && c.nf > 0
        && c.nq > 0
        && c.batch >= 1;
    if !applies {
        return None;
    }
    KERNELS
        .into_iter()
        .find(|k| k.d == c.d && k.shape == shape && super::attention_flash::flash_padded_dim(k.d) == Some(c.dp))
}

/// A 4-D tensor map over `heads` heads of `d` bf16 at `ptr`: row r of sequence z at (z·zstride + r·rs) elements,
/// head h at h·d on; boxes of 64 dims × 1 head × 64 rows × 1 sequence, zeros outside (past d, past a sequence's rows).
fn heads_map(
    ptr: u64,
    d: usize,
    heads: usize,
    rows: usize,
    rs: usize,
    batch: usize,
    zstride: usize,
) -> Result<sys::CUtensorMap> {
    // One sequence: its stride is never stepped, but must be a valid one (a multiple of 16 bytes).
    let zs = if batch > 1 { zstride } else { rows * rs };
    encode_bf16(
        ptr,
        [d as u64, heads as u64, rows as u64, batch as u64],
        &[(d * 2) as u64, (rs * 2) as u64, (zs * 2) as u64],
        [64, 1, BOX_ROWS as u32, 1],
        "cuTensorMapEncodeTiled (4-D)",
    )
}

/// Queues `kern` for `c` into `op` ((nq, heads·d) bf16 a sequence, `zstride` elements apart).
///
/// # Safety
/// As `launch_flash_raw`: every address in `c` and `op` must be a live device buffer of this context holding the
/// sizes `FlashRaw`'s fields give, valid until the kernel has run on `s`; `kernel_for(c, false)` must have returned
/// `kern`, and `kernels` must hold it.
pub unsafe fn launch(k: &Kernels, s: &CudaStream, c: &FlashRaw, op: u64, kern: VisionKernel) -> Result<()> {
    const OP: &str = "attention_flash_tmav";
    ensure!(op.is_multiple_of(16), OP, "out must be 16-byte aligned (got {op:#x})");
    ensure!(
        c.batch == 1 || (c.zstride * 2).is_multiple_of(16),
        OP,
        "the output's sequence stride must keep 16-byte alignment"
    );
    let f = k.func(kern.name)?;
    let smem = smem_bytes(&kern);
    f.set_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, smem as i32)
        .map_err(drv("cuFuncSetAttribute"))?;
    let d = c.d;
    let tq = heads_map(c.qp, d, c.heads, c.nq, c.q_rs, c.batch, c.zstride_in)?;
    let tk = heads_map(c.kp, d, c.kv_heads, c.nf, c.kv_rs, c.batch, c.zstride_in)?;
    let tv = heads_map(c.vp, d, c.kv_heads, c.nf, c.kv_rs, c.batch, c.zstride_in)?;
    let (nq32, nf32, h32, kvh32) = (c.nq as i32, c.nf as i32, c.heads as i32, c.kv_heads as i32);
    let zs = c.zstride as i64;
    let sc = scale_log2(d);
    let cfg = LaunchConfig {
        grid_dim: (c.nq.div_ceil(kern.rows()) as u32, c.heads as u32, c.batch as u32),
        block_dim: (kern.threads() as u32, 1, 1),
        shared_mem_bytes: smem as u32,
    };
    let mut args: [*mut c_void; 10] =
        [arg(&tq), arg(&tk), arg(&tv), arg(&op), arg(&nq32), arg(&nf32), arg(&h32), arg(&kvh32), arg(&zs), arg(&sc)];
    // SAFETY: the arguments match FTV_KERNEL's parameters (three 128-byte tensor maps by value, out, nq, nf, heads,
    // kv_heads, out_zstride as i64, scale) and live until the call returns; the maps cover exactly the rows, heads and
    // sequences the caller vouches for, and the kernel writes only out's rows < nq of each sequence, d columns a head;
    // its dynamic shared memory is the limit set above.
    unsafe { pdl_launch(s, f, cfg, &mut args, c.pdl) }.map_err(drv("launch attention_flash_tmav"))
}

/// Whether `kernels` hold both entry points.
pub fn loaded(k: &Kernels) -> bool {
    FUNCTIONS.iter().all(|f| k.func(f).is_ok())
}

#[cfg(test)]
mod tests {
    use super::{kernel_for, parse_switch, smem_bytes, FlashRaw, Shape, DEFAULT_SHAPE, KERNELS};

    fn vit(d: usize, dp: usize, n: usize) -> FlashRaw {
        let (q_rs, kv_rs) = FlashRaw::fused_qkv_strides(16, 16, d);
        FlashRaw {
            nq: n,
            nf: n,
            heads: 16,
            kv_heads: 16,
            d,
            dp,
            batch: 2,
            q_rs,
            kv_rs,
            splits: 1,
            ..Default::default()
        }
    }
    fn pick(c: &FlashRaw) -> Option<&'static str> {
        kernel_for(c, false, Shape::Rows64).map(|k| k.name)
    }

    /// The ViTs' launches (DINOv2 2 × 261 rows at d 64, SigLIP 2 × 256 at d 72 padded to 80) take the kernels, in
    /// each shape; the decoder's d 128, causal masks, statistics, bases, splits, forced key groups and RoPE do not.
    #[test]
    fn the_vit_launches_take_the_kernels() {
        assert_eq!(pick(&vit(64, 64, 261)), Some("attention_flash_tmav_d64"));
        assert_eq!(pick(&vit(72, 80, 256)), Some("attention_flash_tmav_d72"));
        let dino = vit(64, 64, 261);
        assert_eq!(kernel_for(&dino, false, Shape::Rows128).map(|k| k.name), Some("attention_flash_tmav2_d64"));
        assert_eq!(kernel_for(&dino, false, Shape::Split).map(|k| k.name), Some("attention_flash_tmavs_d64"));
        let siglip = vit(72, 80, 256);
        assert_eq!(kernel_for(&siglip, false, Shape::Rows128).map(|k| k.name), Some("attention_flash_tmav2_d72"));
        assert_eq!(kernel_for(&siglip, false, Shape::Split).map(|k| k.name), Some("attention_flash_tmavs_d72"));
        assert_eq!(kernel_for(&dino, true, Shape::Rows64), None, "statistics");
        assert_eq!(pick(&vit(128, 128, 375)), None, "d 128");
        assert_eq!(pick(&vit(80, 80, 256)), None, "d 80");
        assert_eq!(pick(&vit(72, 72, 256)), None, "a padded dim that is not flash_padded_dim's");
        let mut c = vit(64, 64, 261);
        c.causal = true;
        assert_eq!(pick(&c), None, "causal");
        let mut c = vit(64, 64, 261);
        c.nb = 3;
        c.nb_total = 3;
        assert_eq!(pick(&c), None, "a base");
        let mut c = vit(64, 64, 261);
        c.splits = 2;
        assert_eq!(pick(&c), None, "split-KV");
        let mut c = vit(64, 64, 261);
        c.key_groups = Some(true);
        assert_eq!(pick(&c), None, "key groups forced");
        let mut c = vit(64, 64, 261);
        c.rope = 8;
        assert_eq!(pick(&c), None, "RoPE");
        let mut c = vit(64, 64, 261);
        c.nf = 0;
        assert_eq!(pick(&c), None, "no keys");
        let mut c = vit(64, 64, 261);
        c.batch = 1;
        assert!(pick(&c).is_some(), "one sequence");
    }

    /// The entry points and their constants are the kernel source's, one for each (head dim, shape), and each fits an
    /// sm_90 block's 227 KB opt-in with a ViT's key tiles resident (the split: each part's).
    #[test]
    fn the_launcher_agrees_with_the_kernel_source() {
        let src = include_str!("../../cuda/attention_flash_tma.cu");
        for k in KERNELS {
            let ksl = k.d.div_ceil(16);
            let (nq, ks) = k.warpgroups();
            let line = format!("FTV_KERNEL({}, {}, {ksl}, {}, {}, {nq}, {ks})", k.name, k.boxes, k.d, k.stages);
            assert!(src.contains(&line), "{line} is not in attention_flash_tma.cu");
            assert!(k.boxes * 64 >= k.d, "{}: the head dim in its boxes", k.name);
            let tiles = if k.d == 64 { 261usize.div_ceil(64) } else { 4 };
            assert!(k.stages / ks >= tiles.div_ceil(ks), "{}: the ViT's key tiles resident", k.name);
            assert!(smem_bytes(&k) <= 227 * 1024, "{}: {}", k.name, smem_bytes(&k));
            assert_eq!(k.threads(), 128 * nq * ks);
            assert_eq!(KERNELS.iter().filter(|o| o.d == k.d && o.shape == k.shape).count(), 1, "{}", k.name);
        }
    }

    #[test]
    fn the_switch_reads_off_on_and_the_shapes() {
        assert_eq!(parse_switch(None), Some(DEFAULT_SHAPE));
        assert_eq!(parse_switch(Some("1")), Some(DEFAULT_SHAPE));
        assert_eq!(parse_switch(Some(" 0 ")), None);
        assert_eq!(parse_switch(Some("64")), Some(Shape::Rows64));
        assert_eq!(parse_switch(Some("128")), Some(Shape::Rows128));
        assert_eq!(parse_switch(Some("s")), Some(Shape::Split));
        assert_eq!(parse_switch(Some("yes")), Some(DEFAULT_SHAPE));
    }
}
