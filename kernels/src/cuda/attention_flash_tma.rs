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

use super::attention_flash::{scale_log2, FlashRaw};
use super::pdl::{arg, launch as pdl_launch};
use super::tensor_map::tensor_map_2d;
use super::Kernels;
use crate::cuda::launch::{drv, ensure};
use crate::error::{KernelError, Result};

/// The entry points (attention_flash_tma.cu's FT_KERNEL lines), in `VARIANTS`' order.
pub const TMA_FLASH_FUNCTIONS: &[&str] = &[
    "attention_flash_tma2_d128",
    "attention_flash_tma1_d128",
    "attention_flash_tma2p_d128",
    "attention_flash_tma1p_d128",
    "attention_flash_tma2s_d128",
    "attention_flash_tma1s_d128",
];
/// How a CTA's warpgroups walk the key tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyLoop {
    /// Each warpgroup every tile: S, its softmax, then P·V, one after another.
    Plain,
    /// FlashAttention-3's overlap inside a warpgroup: tile t's S issued with t − 1's P·V (a benchmark configuration:
    /// ptxas serialised its wgmma through session 30).
    Pipelined,
    /// Twice the warpgroups for the same query rows, each half walking half of the tiles through 3 stages of its own,
    /// their results merged in shared memory at the end: half the chain a warpgroup, twice the warpgroups an SM.
    Split,
}
/// Every (query warpgroups, key loop) the family has, in `TMA_FLASH_FUNCTIONS`' order.
pub const VARIANTS: [(usize, KeyLoop); 6] = [
    (2, KeyLoop::Plain),
    (1, KeyLoop::Plain),
    (2, KeyLoop::Pipelined),
    (1, KeyLoop::Pipelined),
    (2, KeyLoop::Split),
    (1, KeyLoop::Split),
];
/// K/V stages in shared memory (FT_KERNEL's ST): a launch of at most 6 key tiles (384 keys) loads them all at once
/// (the split: 3 a half, 2 × 192 keys).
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

/// The key loop `CLEANGATE_FLASH_TMA` forces on every launch: `plain` (session 30's kernels: no split), `p` the
/// pipelined loop, `s` the split (benchmark configurations); None (unset, `1`): `choice` picks by its cost model.
pub fn forced_loop() -> Option<KeyLoop> {
    match mode() {
        Mode::Plain => Some(KeyLoop::Plain),
        Mode::Pipelined => Some(KeyLoop::Pipelined),
        Mode::Split => Some(KeyLoop::Split),
        Mode::Auto | Mode::Off => None,
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Off,
    Auto,
    Plain,
    Pipelined,
    Split,
}

/// `CLEANGATE_FLASH_TMA`, read once: unset or `1` on (`choice` picks), `0` off, `plain`, `p`, `s` one key loop for
/// every launch; anything else warns and means on.
fn mode() -> Mode {
    static MODE: std::sync::OnceLock<Mode> = std::sync::OnceLock::new();
    *MODE.get_or_init(|| parse_mode(std::env::var("CLEANGATE_FLASH_TMA").ok().as_deref()))
}

fn parse_mode(v: Option<&str>) -> Mode {
    match v.map(str::trim) {
        None | Some("") | Some("1") => Mode::Auto,
        Some("0") => Mode::Off,
        Some("plain") => Mode::Plain,
        Some("p") => Mode::Pipelined,
        Some("s") => Mode::Split,
        Some(other) => {
            eprintln!(
                "cleangate: CLEANGATE_FLASH_TMA={other} is not 0, 1, plain, p or s; the TMA flash kernels stay on"
            );
            Mode::Auto
        }
    }
}

/// Dynamic shared memory of the kernels with `warpgroups` of query rows (either key loop): 1024 bytes of alignment
/// slack, each query warpgroup's Q (64 × 128 bf16), the stages (K and V tiles of 64 × 128) and 1 + 2·STAGES mbarriers.
/// The split's merge reuses the stages (68 floats a thread of its second half: 34 KB a query warpgroup).
pub fn smem_bytes(warpgroups: usize) -> usize {
    1024 + warpgroups * WG_ROWS * HEAD_DIM * 2 + STAGES * 2 * TILE_KEYS * HEAD_DIM * 2 + 8 * (1 + 2 * STAGES)
}

/// The kernel's entry point for `warpgroups` (1 or 2) of query rows and the key loop `lp`.
pub fn function(warpgroups: usize, lp: KeyLoop) -> &'static str {
    let i = VARIANTS.iter().position(|&v| v == (warpgroups, lp)).unwrap_or(usize::from(warpgroups != 2));
    TMA_FLASH_FUNCTIONS[i]
}

/// Threads of a CTA: 128 a warpgroup, twice the query warpgroups with the split.
pub fn threads(warpgroups: usize, lp: KeyLoop) -> usize {
    128 * warpgroups * if lp == KeyLoop::Split { 2 } else { 1 }
}

/// Key tiles of the launch `c`: its fresh keys', then (with a base) the whole base's.
fn tiles(c: &FlashRaw) -> usize {
    c.nf.div_ceil(TILE_KEYS) + if c.nb > 0 { c.nb_total.div_ceil(TILE_KEYS) } else { 0 }
}

/// The cost model `choice` ranks the kernels by, in key tiles one after another on the busiest SM: waves of CTAs
/// (every kernel holds one CTA an SM) times the tiles a warpgroup walks, which the split halves for one more tile's
/// worth of merge. Fitted to the flash table on the H100 (s31a, median ms):
///
/// | shape | tma2 | tma1 | tma1s | model (tma2 / tma1 / tma1s) |
/// |---|---|---|---|---|
/// | 605 | 0.0368 | 0.0423 | **0.0332** | 20 / 30 / 18 |
/// | 375 + 230 base | **0.0231** | 0.0330 | 0.0271 | 10 / 20 / 12 |
/// | 375 | **0.0169** | 0.0215 | 0.0203 | 6 / 12 / 8 |
/// | 145 + 460 base | 0.0236 | 0.0203 | **0.0173** | 11 / 11 / 7 |
/// | 145 | 0.0141 | **0.0116** | 0.0121 | 3 / 3 / 3 (ties: fewer padded rows, then this order) |
fn cost(c: &FlashRaw, warpgroups: usize, lp: KeyLoop, sms: usize) -> usize {
    let ctas = c.nq.div_ceil(WG_ROWS * warpgroups) * c.heads;
    let chain = match lp {
        KeyLoop::Split => tiles(c).div_ceil(2) + 1,
        KeyLoop::Plain | KeyLoop::Pipelined => tiles(c),
    };
    ctas.div_ceil(sms.max(1)) * chain
}

/// The split needs a tile for each half: with fewer, `lp` Split becomes Plain.
pub fn loop_for(c: &FlashRaw, lp: KeyLoop) -> KeyLoop {
    if lp == KeyLoop::Split && tiles(c) < 2 {
        KeyLoop::Plain
    } else {
        lp
    }
}

/// The kernel of the launch `c` (query warpgroups of a CTA, key loop), or None when these kernels do not apply to it:
/// head_dim 128, bidirectional, one sequence, unsplit, no statistics wanted (`stats`), no key groups forced, at least
/// one fresh key, and a base (if any) of distinct rows, at most `MAX_BASE_ROWS`, whose unnamed rows add at most one
/// key tile. `forced`: the key loop every launch takes (`forced_loop`), with session 30's warpgroup rule (of the sizes
/// that make one wave on `sms` SMs, the one that pads the fewest query rows, ties to 128-row CTAs; else 128 rows).
/// Otherwise the lowest `cost` of tma2, tma1 and tma1s, ties to fewer padded query rows and then that order (tma2s,
/// at 128 registers a thread, spills and lost at every shape in s31a; the pipelined loop lost at 375 rows).
pub fn choice(c: &FlashRaw, stats: bool, sms: usize, forced: Option<KeyLoop>) -> Option<(usize, KeyLoop)> {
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
    let rope_ok = c.rope == 0 || (c.nq == c.nf && c.qpos != 0 && c.qpos == c.kvp && c.inv_freq != 0);
    if !applies || !rope_ok {
        return None;
    }
    let padded = |w: usize| c.nq.div_ceil(WG_ROWS * w) * WG_ROWS * w;
    if let Some(lp) = forced {
        let one_wave = [2, 1]
            .into_iter()
            .filter(|&w| c.nq.div_ceil(WG_ROWS * w) * c.heads <= sms)
            .min_by_key(|&w| (padded(w), std::cmp::Reverse(w)));
        let lp = loop_for(c, lp);
        return (c.rope == 0 || fresh_resident(c, lp)).then_some((one_wave.unwrap_or(2), lp));
    }
    [(2, KeyLoop::Plain), (1, KeyLoop::Plain), (1, KeyLoop::Split)]
        .into_iter()
        .filter(|&(_, lp)| loop_for(c, lp) == lp && (c.rope == 0 || fresh_resident(c, lp)))
        .enumerate()
        .min_by_key(|&(i, (w, lp))| (cost(c, w, lp, sms), padded(w), i))
        .map(|(_, v)| v)
}

/// Whether every fresh key tile of `c` is in its part's first round of stages under `lp` (the kernel rotates them
/// all before its key loop, so none may wait for a refill): at most `STAGES` fresh tiles, the split at most
/// `STAGES / 2` in each half (part 0 takes the first ⌈tiles / 2⌉ tiles).
pub fn fresh_resident(c: &FlashRaw, lp: KeyLoop) -> bool {
    let fresh = c.nf.div_ceil(TILE_KEYS);
    match lp {
        KeyLoop::Split => {
            let per = tiles(c).div_ceil(2);
            fresh.min(per) <= STAGES / 2 && fresh.saturating_sub(per) <= STAGES / 2
        }
        KeyLoop::Plain | KeyLoop::Pipelined => fresh <= STAGES,
    }
}

/// Queues the kernel of `warpgroups` and key loop `lp` for `c` into `out` (nq, heads·128) bf16.
///
/// # Safety
/// As `launch_flash_raw`: every address in `c` and `op` must be a live device buffer of this context holding the
/// sizes `FlashRaw`'s fields give, valid until the kernel has run on `s`; `choice(c, false, _)` must have accepted
/// `c`, and `kernels` must hold the family (`TMA_FLASH_FUNCTIONS`).
pub unsafe fn launch(k: &Kernels, s: &CudaStream, c: &FlashRaw, op: u64, warpgroups: usize, lp: KeyLoop) -> Result<()> {
    // O leaves as 16-byte chunks of its rows (the epilogue through shared memory).
    ensure!(op.is_multiple_of(16), "attention_flash_tma", "out must be 16-byte aligned (got {op:#x})");
    let f = k.func(function(warpgroups, lp))?;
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
        block_dim: (threads(warpgroups, lp) as u32, 1, 1),
        shared_mem_bytes: smem as u32,
    };
    // RoPE in the kernel (`FlashRaw::rope`): the fresh rows' positions, the table and its rows, inv_freq.
    let (rpos, rtab, rrows, inv) =
        if c.rope != 0 { (c.qpos, c.rope, c.rope_rows as i32, c.inv_freq) } else { (0u64, 0u64, 0i32, 0u64) };
    let mut args: [*mut c_void; 18] = [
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
        arg(&rpos),
        arg(&rtab),
        arg(&rrows),
        arg(&inv),
    ];
    // SAFETY: the arguments match FT_KERNEL's parameters (five 128-byte tensor maps by value, b_rows, out, nq, nf, nb,
    // nb_total, heads, kv_heads, scale, rpos, rtab, rtab_rows, inv_freq) and live until the call returns; with RoPE,
    // rpos holds nf i32, rtab rope_rows × 64 (cos, sin) pairs and inv_freq 64 f32 (FlashRaw::rope's contract); the maps cover exactly the rows and columns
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
    use super::{
        choice, fresh_resident, function, loop_for, parse_mode, smem_bytes, threads, FlashRaw, KeyLoop, Mode,
        MAX_BASE_ROWS, STAGES, TMA_FLASH_FUNCTIONS, VARIANTS,
    };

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

    /// Session 30's warpgroup rule (every forced key loop): `choice`'s warpgroups with the plain loop forced.
    fn wg(c: &FlashRaw) -> Option<usize> {
        choice(c, false, 132, Some(KeyLoop::Plain)).map(|(w, _)| w)
    }
    fn auto(c: &FlashRaw) -> Option<(usize, KeyLoop)> {
        choice(c, false, 132, None)
    }

    /// The decoder's unprobed launches on a 132-SM card, by the cost model: 375 rows in 128-row CTAs (96), the reuse
    /// base's 375 + 230 too; 145 rows in 64-row ones (96 CTAs, 192 rows against 256); the split where the chain is
    /// long: the dense 605 rows (320 CTAs of 5 + 1 tiles against 160 of 10), both views' reuse (145 + 460: 11
    /// tiles), the last layer's 56 head rows (32 CTAs), 256 rows of 605 keys (128 CTAs, one wave).
    #[test]
    fn the_cost_model_picks_for_the_oft_shapes() {
        use KeyLoop::{Plain, Split};
        assert_eq!(auto(&raw(375, 375)), Some((2, Plain)));
        assert_eq!(auto(&raw(145, 145)), Some((1, Plain)));
        assert_eq!(auto(&raw(605, 605)), Some((1, Split)));
        assert_eq!(auto(&raw(56, 375)), Some((1, Split)));
        assert_eq!(auto(&raw(256, 605)), Some((1, Split)));
        assert_eq!(auto(&raw(56, 60)), Some((1, Plain)), "one tile: nothing to split");
        let mut c = raw(375, 375);
        c.nb = 230;
        c.nb_total = 256;
        c.base_distinct = true;
        assert_eq!(auto(&c), Some((2, Plain)), "reuse primary");
        c.nq = 145;
        c.nf = 145;
        c.nb = 460;
        c.nb_total = 512;
        assert_eq!(auto(&c), Some((1, Split)), "reuse all");
        // r = 0.97: 16 kept patches + 93 other rows over 496 of the base's 512 (what `flash_splits` would split 4 ways).
        c.nq = 109;
        c.nf = 109;
        c.nb = 496;
        assert_eq!(auto(&c), Some((1, Split)), "reuse all r = 0.97");
        // Every forced loop keeps session 30's warpgroups, the split only where there are two tiles.
        assert_eq!(choice(&raw(605, 605), false, 132, Some(KeyLoop::Split)), Some((2, Split)));
        assert_eq!(choice(&raw(375, 375), false, 132, Some(KeyLoop::Pipelined)), Some((2, KeyLoop::Pipelined)));
        assert_eq!(choice(&raw(56, 60), false, 132, Some(KeyLoop::Split)), Some((1, Plain)));
    }

    /// Session 30's rule (the forced loops): 375 rows in 128-row CTAs (96; 64-row ones would be 192), 145 rows in
    /// 64-row ones (96 CTAs, 192 rows against 256), the last layer's 56 head rows likewise, the dense 605 rows in
    /// 128-row ones (160 CTAs: neither size makes one wave).
    #[test]
    fn warpgroups_for_the_oft_shapes() {
        assert_eq!(wg(&raw(375, 375)), Some(2));
        assert_eq!(wg(&raw(145, 145)), Some(1));
        assert_eq!(wg(&raw(56, 375)), Some(1));
        assert_eq!(wg(&raw(256, 605)), Some(2));
        assert_eq!(wg(&raw(605, 605)), Some(2), "two waves: still faster than w5 (s30b)");
        // `heads` heads of `nq` query rows against `nf` keys.
        let at = |heads: usize, nq: usize, nf: usize| FlashRaw { heads, kv_heads: heads, ..raw(nq, nf) };
        // 64 heads: 150 rows are 2 × 64 = 128 CTAs of 128 rows; 300 rows 192 of 128 or 320 of 64, neither one wave;
        // 16 heads at 600 rows: 80 of 128 rows.
        assert_eq!(wg(&at(64, 150, 150)), Some(2));
        assert_eq!(wg(&at(64, 300, 150)), Some(2));
        assert_eq!(wg(&at(16, 600, 600)), Some(2));
        // 40 heads at 200 rows: 80 CTAs of 128.
        assert_eq!(wg(&at(40, 200, 600)), Some(2));
        // 70 heads at 130 rows: 140 CTAs of 128, 210 of 64 — neither one wave, so 128.
        assert_eq!(wg(&at(70, 130, 600)), Some(2));
        // 100 heads at 64 rows: 100 CTAs either way, the 64-row ones pad nothing; at 128 rows the tie goes to 128.
        assert_eq!(wg(&at(100, 64, 600)), Some(1));
        assert_eq!(wg(&at(60, 128, 600)), Some(2));
    }

    /// What the kernels leave to the mma.sync ones.
    #[test]
    fn other_launches_keep_the_mma_sync_kernels() {
        let ok = raw(375, 375);
        assert_eq!(choice(&ok, true, 132, None), None, "the probe's statistics");
        let mut c = ok;
        c.nb = 230;
        c.nb_total = 256;
        assert_eq!(auto(&c), None, "a KV base whose rows may repeat");
        c.base_distinct = true;
        assert_eq!(wg(&c), Some(2), "230 distinct rows of 256: 4 tiles either way");
        c.nb = 128;
        assert_eq!(auto(&c), None, "128 of 256: 4 tiles where the gather has 2");
        c.nb = 160;
        assert_eq!(wg(&c), Some(2), "160 of 256: one tile more");
        c.nb = 460;
        c.nb_total = 512;
        c.nq = 145;
        assert_eq!(wg(&c), Some(1), "both views' reuse");
        c.nb_total = MAX_BASE_ROWS + 64;
        c.nb = MAX_BASE_ROWS;
        assert_eq!(auto(&c), None, "past the bitmap");
        let mut c = ok;
        c.causal = true;
        assert_eq!(auto(&c), None, "causal");
        let mut c = ok;
        c.d = 64;
        c.dp = 64;
        assert_eq!(auto(&c), None, "d 64");
        let mut c = ok;
        c.batch = 2;
        assert_eq!(auto(&c), None, "two views");
        let mut c = ok;
        c.splits = 2;
        assert_eq!(auto(&c), None, "split-KV");
        let mut c = ok;
        c.key_groups = Some(true);
        assert_eq!(auto(&c), None, "key groups forced");
        let mut c = ok;
        c.nf = 0;
        assert_eq!(auto(&c), None, "no keys");
    }

    /// The constants the launcher sizes launches by are the kernel source's: the bitmap's rows, the stages, and
    /// every entry point with its warpgroups and loop (a change in one place only fails here, not on a card).
    #[test]
    fn the_launcher_agrees_with_the_kernel_source() {
        let src = include_str!("../../cuda/attention_flash_tma.cu");
        assert!(src.contains(&format!("#define FT_MAX_BASE {MAX_BASE_ROWS}\n")), "FT_MAX_BASE");
        for (wg, lp) in VARIANTS {
            let ks = if lp == KeyLoop::Split { 2 } else { 1 };
            let line = format!("FT_KERNEL({}, {wg}, {ks}, {STAGES}, {})", function(wg, lp), lp == KeyLoop::Pipelined);
            assert!(src.contains(&line), "{line} is not in attention_flash_tma.cu");
            assert_eq!(threads(wg, lp), 128 * wg * ks);
        }
        assert_eq!(TMA_FLASH_FUNCTIONS.len(), VARIANTS.len());
        let mut names: Vec<_> = VARIANTS.iter().map(|&(wg, lp)| function(wg, lp)).collect();
        names.dedup();
        assert_eq!(names.len(), VARIANTS.len(), "one entry point a variant");
    }

    /// The switch's values, and what an unknown one means.
    #[test]
    fn the_switch_reads_off_on_and_the_forced_loops() {
        assert_eq!(parse_mode(None), Mode::Auto);
        assert_eq!(parse_mode(Some("1")), Mode::Auto);
        assert_eq!(parse_mode(Some("plain")), Mode::Plain);
        assert_eq!(parse_mode(Some(" 0 ")), Mode::Off);
        assert_eq!(parse_mode(Some("p")), Mode::Pipelined);
        assert_eq!(parse_mode(Some("s")), Mode::Split);
        assert_eq!(parse_mode(Some("yes")), Mode::Auto);
    }

    /// RoPE in the kernel: only where q and k are the same fresh rows at the same positions, and every fresh tile is
    /// resident in the chosen kernel (the dense 605 rows: 10 tiles, none).
    #[test]
    fn rope_in_the_kernel_wants_resident_fresh_tiles() {
        let roped =
            |nq: usize, nf: usize| FlashRaw { rope: 1, rope_rows: 605, inv_freq: 1, qpos: 8, kvp: 8, ..raw(nq, nf) };
        assert_eq!(auto(&roped(375, 375)), Some((2, KeyLoop::Plain)));
        assert_eq!(auto(&roped(145, 145)), Some((1, KeyLoop::Plain)));
        assert_eq!(auto(&roped(605, 605)), None, "10 fresh tiles");
        assert_eq!(auto(&roped(56, 375)), None, "q rows are not the key rows");
        let mut c = roped(375, 375);
        c.kvp = 16;
        assert_eq!(auto(&c), None, "other key positions");
        c.kvp = 8;
        c.inv_freq = 0;
        assert_eq!(auto(&c), None, "no inv_freq");
        // Both views' reuse: 3 fresh tiles + 8 base tiles; the split's first half holds the 3 fresh ones in its stages.
        let mut c = roped(145, 145);
        c.nb = 460;
        c.nb_total = 512;
        c.base_distinct = true;
        assert_eq!(auto(&c), Some((1, KeyLoop::Split)));
        assert!(fresh_resident(&raw(384, 384), KeyLoop::Plain) && !fresh_resident(&raw(385, 385), KeyLoop::Plain));
        assert!(fresh_resident(&raw(384, 384), KeyLoop::Split), "3 + 3");
        assert!(!fresh_resident(&raw(448, 448), KeyLoop::Split), "4 + 3");
        assert_eq!(choice(&roped(605, 605), false, 132, Some(KeyLoop::Split)), None);
    }

    /// The split needs a tile for each half; the other loops take any launch.
    #[test]
    fn the_split_wants_two_tiles() {
        assert_eq!(loop_for(&raw(375, 375), KeyLoop::Split), KeyLoop::Split);
        assert_eq!(loop_for(&raw(56, 64), KeyLoop::Split), KeyLoop::Plain);
        assert_eq!(loop_for(&raw(56, 65), KeyLoop::Split), KeyLoop::Split);
        let mut c = raw(20, 20);
        c.nb = 30;
        c.nb_total = 40;
        assert_eq!(loop_for(&c, KeyLoop::Split), KeyLoop::Split, "a fresh tile and a base tile");
        assert_eq!(loop_for(&raw(56, 30), KeyLoop::Pipelined), KeyLoop::Pipelined);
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
