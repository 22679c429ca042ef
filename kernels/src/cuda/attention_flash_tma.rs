//! The TMA flash kernels (`cuda/attention_flash_tma.cu`, sm_90a): the decoder's bidirectional attention over its fresh
//! rows and, under reuse, its KV base at head_dim 128, with every K/V tile queued by one thread as TMA boxes and both
//! products as wgmma.
//!
//! `launch_flash_raw` (attention_flash.rs) sends a launch here when `choice` accepts it and the kernels are on
//! (`Kernels::tma_flash`: the family loaded on an sm_90 card, unless `CLEANGATE_FLASH_TMA=0`); every other launch (a causal
//! mask, the probe's statistics, split-KV, the ViTs' batched views, other head dims, a base whose rows may repeat or
//! that is mostly unnamed rows) keeps the mma.sync kernels.
//!
//! The KV base: the TMA cannot gather rows, so the kernel reads all nb_total rows of the base in whole tiles and
//! masks those `brows` does not name (a bitmap each CTA builds). Attention is bidirectional, so that is the gather's
//! key set whenever the named rows are distinct (`FlashRaw::base_distinct`), at the cost of the unnamed rows' tiles:
//! `choice` takes a base only where they add at most one tile (primary-only reuse at r = 0.9 names 230 of 256 rows:
//! 4 tiles either way).
//!
//! Shapes: q (nq, q_rs) with head h at columns h·128.., k and v (nf, kv_rs) with kv head kh at kh·128.., out
//! (nq, heads·128) packed; each is read through a 2-D tensor map (boxes of 64 columns × 64 rows, 128-byte swizzle,
//! zeros past the edges). Grid (⌈nq / (64·warpgroups)⌉, heads), 128 threads a warpgroup, `smem_bytes` of dynamic
//! shared memory.

use std::ffi::c_void;

use cudarc::driver::sys::CUfunction_attribute;
use cudarc::driver::{CudaStream, LaunchConfig};

use super::acc_gemm::tensor_map_2d;
use super::attention_flash::{scale_log2, FlashRaw};
use super::pdl::{arg, launch as pdl_launch};
use super::Kernels;
use crate::cuda::launch::drv;
use crate::error::Result;

/// The entry points (attention_flash_tma.cu's FT_KERNEL lines): 2 and 1 warpgroups, d 128, then the same with the
/// pipelined key loop (`function`).
pub const TMA_FLASH_FUNCTIONS: &[&str] = &[
    "attention_flash_tma2_d128",
    "attention_flash_tma1_d128",
    "attention_flash_tma2p_d128",
    "attention_flash_tma1p_d128",
];
/// K/V stages in shared memory (FT_KERNEL's ST): a launch of at most 6 key tiles (384 keys) loads them all at once.
pub const STAGES: usize = 6;
/// The most base rows a launch may have (the kernel's bitmap, FT_MAX_BASE).
pub const MAX_BASE_ROWS: usize = 4096;
/// Query rows of one warpgroup; keys of one tile.
const WG_ROWS: usize = 64;
const TILE_KEYS: usize = 64;
const HEAD_DIM: usize = 128;

/// Whether the launches `choice` accepts go to these kernels: yes unless `CLEANGATE_FLASH_TMA=0` (the A/B switch;
/// on by default since session 30: the sweep's LLM stage −0.15 to −0.53 ms on the H100, s30c).
pub fn wanted() -> bool {
    mode() != Mode::Off
}

/// Whether they take the pipelined key loop (`CLEANGATE_FLASH_TMA=p`; a benchmark configuration).
pub fn pipelined() -> bool {
    mode() == Mode::Pipelined
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Off,
    On,
    Pipelined,
}

/// `CLEANGATE_FLASH_TMA`, read once: unset or `1` on, `0` off, `p` pipelined; anything else warns and means on.
fn mode() -> Mode {
    static MODE: std::sync::OnceLock<Mode> = std::sync::OnceLock::new();
    *MODE.get_or_init(|| parse_mode(std::env::var("CLEANGATE_FLASH_TMA").ok().as_deref()))
}

fn parse_mode(v: Option<&str>) -> Mode {
    match v.map(str::trim) {
        None | Some("") | Some("1") => Mode::On,
        Some("0") => Mode::Off,
        Some("p") => Mode::Pipelined,
        Some(other) => {
            eprintln!("cleangate: CLEANGATE_FLASH_TMA={other} is not 0, 1 or p; the TMA flash kernels stay on");
            Mode::On
        }
    }
}

/// Dynamic shared memory of the `warpgroups` kernel: 1024 bytes of alignment slack, each warpgroup's Q (64 × 128
/// bf16), the stages (K and V tiles of 64 × 128) and 1 + 2·STAGES mbarriers.
pub fn smem_bytes(warpgroups: usize) -> usize {
    1024 + warpgroups * WG_ROWS * HEAD_DIM * 2 + STAGES * 2 * TILE_KEYS * HEAD_DIM * 2 + 8 * (1 + 2 * STAGES)
}

/// The kernel's entry point for `warpgroups` (1 or 2), with the pipelined key loop or without.
pub fn function(warpgroups: usize, pipelined: bool) -> &'static str {
    TMA_FLASH_FUNCTIONS[usize::from(warpgroups != 2) + 2 * usize::from(pipelined)]
}

/// How many warpgroups a CTA of the launch `c` gets, or None when these kernels do not apply to it: head_dim 128,
/// bidirectional, one sequence, unsplit, no statistics wanted (`stats`), no key groups forced, at least one fresh
/// key, and a base (if any) of distinct rows, at most `MAX_BASE_ROWS`, whose unnamed rows add at most one key tile.
/// Either kernel's shared memory allows one CTA an SM: of the sizes that make one wave on `sms` SMs, the one that
/// pads the fewest query rows (145 rows: three 64-row CTAs a head, not two of 128), ties to the 128-row CTAs (two
/// warpgroups share each K/V tile); where neither makes one wave, the 128-row CTAs (605 rows: 160 CTAs, measured
/// faster than the mma.sync kernel there all the same, s30b).
pub fn choice(c: &FlashRaw, stats: bool, sms: usize) -> Option<usize> {
    let base_ok = c.nb == 0
        || (c.base_distinct
            && c.nb_total <= MAX_BASE_ROWS
            && c.nb_total.div_ceil(TILE_KEYS) <= c.nb.div_ceil(TILE_KEYS) + 1);
    let applies = c.d == HEAD_DIM
        && c.dp == HEAD_DIM
        && base_ok
        && !c.causal
        && c.batch == 1
        && c.splits == 1
        && !stats
        && c.key_groups != Some(true)
        && c.nf > 0
        && c.nq > 0;
    if !applies {
        return None;
    }
    let one_wave = [2, 1]
        .into_iter()
        .filter(|&w| c.nq.div_ceil(WG_ROWS * w) * c.heads <= sms)
        .min_by_key(|&w| (c.nq.div_ceil(WG_ROWS * w) * WG_ROWS * w, std::cmp::Reverse(w)));
    Some(one_wave.unwrap_or(2))
}

/// Queues the `warpgroups` kernel (`pipelined` or not) for `c` into `out` (nq, heads·128) bf16.
///
/// # Safety
/// As `launch_flash_raw`: every address in `c` and `op` must be a live device buffer of this context holding the
/// sizes `FlashRaw`'s fields give, valid until the kernel has run on `s`; `choice(c, false, _)` must have accepted
/// `c`, and `kernels` must hold the family (`TMA_FLASH_FUNCTIONS`).
pub unsafe fn launch(
    k: &Kernels,
    s: &CudaStream,
    c: &FlashRaw,
    op: u64,
    warpgroups: usize,
    pipelined: bool,
) -> Result<()> {
    let f = k.func(function(warpgroups, pipelined))?;
    let smem = smem_bytes(warpgroups);
    f.set_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, smem as i32)
        .map_err(drv("cuFuncSetAttribute"))?;
    // q's columns are its heads (the fused qkv row goes on past them, which the row stride skips); k and v likewise.
    let tq = tensor_map_2d(c.qp, c.nq, c.heads * HEAD_DIM, c.q_rs, WG_ROWS as u32)?;
    let tk = tensor_map_2d(c.kp, c.nf, c.kv_heads * HEAD_DIM, c.kv_rs, TILE_KEYS as u32)?;
    let tv = tensor_map_2d(c.vp, c.nf, c.kv_heads * HEAD_DIM, c.kv_rs, TILE_KEYS as u32)?;
    // The base's rows are packed (kv_heads·128 apart); no base: the fresh maps stand in, never read.
    let kc = c.kv_heads * HEAD_DIM;
    let (tbk, tbv, brows, nb_total) = if c.nb > 0 {
        let bk = tensor_map_2d(c.bk, c.nb_total, kc, kc, TILE_KEYS as u32)?;
        (bk, tensor_map_2d(c.bv, c.nb_total, kc, kc, TILE_KEYS as u32)?, c.brows, c.nb_total)
    } else {
        (tk, tv, 0u64, 0)
    };
    let (nq32, nf32, h32, kvh32) = (c.nq as i32, c.nf as i32, c.heads as i32, c.kv_heads as i32);
    let (nb32, nbt32) = (c.nb as i32, nb_total as i32);
    let sc = scale_log2(HEAD_DIM);
    let cfg = LaunchConfig {
        grid_dim: (c.nq.div_ceil(WG_ROWS * warpgroups) as u32, c.heads as u32, 1),
        block_dim: (128 * warpgroups as u32, 1, 1),
        shared_mem_bytes: smem as u32,
    };
    let mut args: [*mut c_void; 14] = [
        arg(&tq),
        arg(&tk),
        arg(&tv),
        arg(&tbk),
        arg(&tbv),
        arg(&brows),
        arg(&op),
        arg(&nq32),
        arg(&nf32),
        arg(&nb32),
        arg(&nbt32),
        arg(&h32),
        arg(&kvh32),
        arg(&sc),
    ];
    // SAFETY: the arguments match FT_KERNEL's parameters (five 128-byte tensor maps by value, b_rows, out, nq, nf, nb,
    // nb_total, heads, kv_heads, scale) and live until the call returns; the maps cover exactly the rows and columns
    // the caller vouches for, b_rows holds nb i32 when nb_total > 0 (each bounds-checked), and the kernel writes only
    // out's rows < nq; its dynamic shared memory is the limit set above.
    unsafe { pdl_launch(s, f, cfg, &mut args, c.pdl) }.map_err(drv("launch attention_flash_tma"))
}

/// Whether `kernels` hold the family (an sm_90 card whose sm_90a build succeeded).
pub fn loaded(k: &Kernels) -> bool {
    TMA_FLASH_FUNCTIONS.iter().all(|f| k.func(f).is_ok())
}

#[cfg(test)]
mod tests {
    use super::{choice, function, parse_mode, smem_bytes, Mode, MAX_BASE_ROWS, STAGES, TMA_FLASH_FUNCTIONS};
    use crate::cuda::attention_flash::FlashRaw;

    fn raw(nq: usize, nf: usize) -> FlashRaw {
        let (q_rs, kv_rs) = FlashRaw::fused_qkv_strides(32, 32, 128);
        FlashRaw {
            nq,
            nf,
            heads: 32,
            kv_heads: 32,
            d: 128,
            dp: 128,
            batch: 1,
            q_rs,
            kv_rs,
            splits: 1,
            ..Default::default()
        }
    }

    /// The decoder's unprobed launches on a 132-SM card: 375 rows in 128-row CTAs (96; 64-row ones would be 192),
    /// 145 rows in 64-row ones (96 CTAs, 192 rows against 256), the last layer's 56 head rows likewise, the dense 605
    /// rows in 128-row ones (160 CTAs: neither size makes one wave).
    #[test]
    fn warpgroups_for_the_oft_shapes() {
        assert_eq!(choice(&raw(375, 375), false, 132), Some(2));
        assert_eq!(choice(&raw(145, 145), false, 132), Some(1));
        assert_eq!(choice(&raw(56, 375), false, 132), Some(1));
        assert_eq!(choice(&raw(256, 605), false, 132), Some(2));
        assert_eq!(choice(&raw(605, 605), false, 132), Some(2), "two waves: still faster than w5 (s30b)");
        // 64 heads: 150 rows are 2 × 64 = 128 CTAs of 128 rows; 300 rows 192 of 128 or 320 of 64, neither one wave;
        // 16 heads at 600 rows: 80 of 128 rows.
        let mut r = raw(150, 150);
        r.heads = 64;
        r.kv_heads = 64;
        assert_eq!(choice(&r, false, 132), Some(2));
        r.nq = 300;
        assert_eq!(choice(&r, false, 132), Some(2));
        let mut r = raw(600, 600);
        r.heads = 16;
        r.kv_heads = 16;
        assert_eq!(choice(&r, false, 132), Some(2));
        // 4 heads of 2000 rows: 64 CTAs of 128; 20 heads of 400 rows: 80 of 128.
        r.heads = 40;
        r.kv_heads = 40;
        r.nq = 200;
        assert_eq!(choice(&r, false, 132), Some(2));
        // 70 heads at 130 rows: 140 CTAs of 128, 210 of 64 — neither one wave, so 128.
        r.heads = 70;
        r.kv_heads = 70;
        r.nq = 130;
        assert_eq!(choice(&r, false, 132), Some(2));
        // 100 heads at 64 rows: 100 CTAs either way, the 64-row ones pad nothing; at 128 rows the tie goes to 128.
        r.heads = 100;
        r.kv_heads = 100;
        r.nq = 64;
        assert_eq!(choice(&r, false, 132), Some(1));
        r.nq = 128;
        r.heads = 60;
        r.kv_heads = 60;
        assert_eq!(choice(&r, false, 132), Some(2));
    }

    /// What the kernels leave to the mma.sync ones.
    #[test]
    fn other_launches_keep_the_mma_sync_kernels() {
        let ok = raw(375, 375);
        assert_eq!(choice(&ok, true, 132), None, "the probe's statistics");
        let mut c = ok;
        c.nb = 230;
        c.nb_total = 256;
        assert_eq!(choice(&c, false, 132), None, "a KV base whose rows may repeat");
        c.base_distinct = true;
        assert_eq!(choice(&c, false, 132), Some(2), "230 distinct rows of 256: 4 tiles either way");
        c.nb = 128;
        assert_eq!(choice(&c, false, 132), None, "128 of 256: 4 tiles where the gather has 2");
        c.nb = 160;
        assert_eq!(choice(&c, false, 132), Some(2), "160 of 256: one tile more");
        c.nb = 460;
        c.nb_total = 512;
        c.nq = 145;
        assert_eq!(choice(&c, false, 132), Some(1), "both views' reuse");
        c.nb_total = MAX_BASE_ROWS + 64;
        c.nb = MAX_BASE_ROWS;
        assert_eq!(choice(&c, false, 132), None, "past the bitmap");
        let mut c = ok;
        c.causal = true;
        assert_eq!(choice(&c, false, 132), None, "causal");
        let mut c = ok;
        c.d = 64;
        c.dp = 64;
        assert_eq!(choice(&c, false, 132), None, "d 64");
        let mut c = ok;
        c.batch = 2;
        assert_eq!(choice(&c, false, 132), None, "two views");
        let mut c = ok;
        c.splits = 2;
        assert_eq!(choice(&c, false, 132), None, "split-KV");
        let mut c = ok;
        c.key_groups = Some(true);
        assert_eq!(choice(&c, false, 132), None, "key groups forced");
        let mut c = ok;
        c.nf = 0;
        assert_eq!(choice(&c, false, 132), None, "no keys");
    }

    /// The constants the launcher sizes launches by are the kernel source's: the bitmap's rows, the stages, and
    /// every entry point with its warpgroups and loop (a change in one place only fails here, not on a card).
    #[test]
    fn the_launcher_agrees_with_the_kernel_source() {
        let src = include_str!("../../cuda/attention_flash_tma.cu");
        assert!(src.contains(&format!("#define FT_MAX_BASE {MAX_BASE_ROWS}\n")), "FT_MAX_BASE");
        for (wg, pipe) in [(2usize, false), (1, false), (2, true), (1, true)] {
            let line = format!("FT_KERNEL({}, {wg}, {STAGES}, {pipe})", function(wg, pipe));
            assert!(src.contains(&line), "{line} is not in attention_flash_tma.cu");
        }
        assert_eq!(TMA_FLASH_FUNCTIONS.len(), 4);
    }

    /// The switch's values, and what an unknown one means.
    #[test]
    fn the_switch_reads_off_on_and_pipelined() {
        assert_eq!(parse_mode(None), Mode::On);
        assert_eq!(parse_mode(Some("1")), Mode::On);
        assert_eq!(parse_mode(Some(" 0 ")), Mode::Off);
        assert_eq!(parse_mode(Some("p")), Mode::Pipelined);
        assert_eq!(parse_mode(Some("yes")), Mode::On);
    }

    /// Both kernels fit an sm_90 block's 227 KB opt-in, with every stage of a 384-key launch resident.
    #[test]
    fn the_shared_memory_fits_an_sm90_block() {
        // With the kernel's static bitmap of MAX_BASE_ROWS bits.
        assert!(smem_bytes(2) + MAX_BASE_ROWS / 8 <= 227 * 1024, "{}", smem_bytes(2));
        assert!(smem_bytes(1) < smem_bytes(2));
        assert_eq!(STAGES * 64, 384);
    }
}
