//! The launcher of the flash-style tensor-core attention in `cuda/attention_flash.cu` (bf16 only).
//!
//! `launch_flash` queues one of the exported configurations `FLASH_CONFIGS` (4, 5 or 8 warps of 16 query
//! rows each; `flash_kernel_for` picks by shape) at DP = head_dim rounded up to 16 (one of
//! `FLASH_HEAD_DIMS`; grid (⌈nq/rows⌉, heads, sequences) for `FlashKernel::rows` = 16·warps·m-tiles query
//! rows per block, 32·warps threads, `flash_smem_bytes` of dynamic shared memory; a benchmark may force
//! another configuration: `FLASH_VARIANTS`, some of whose warps own two m-tiles)
//! and optionally saves the row-head softmax statistics (m, l). `launch_attention_flash` adds the probe:
//! `attn_probe_maps` (attention.cu), the flash kernel with statistics, `attn_flash_probe_bf16` (recomputes
//! QKᵀ for the probed rows × probed columns only) and `attn_probe_reduce` (attention.cu, the head average).
//! Like `launch_attention`, nothing here allocates or copies to the host, so both can be graph-captured.
//!
//! Requirements (checked; `KernelError::Invalid` otherwise, see `flash_supported` for a non-failing test):
//! bf16 q/k/v (and base k/v), head_dim a multiple of 8 with its 16-rounding in `FLASH_HEAD_DIMS`, q/k/v/base
//! device addresses 16-byte aligned (cp.async), heads ≤ 65535. Base row indices are bounds-checked in the
//! kernel (an invalid row is no column), but the tensor API validates them first, as the CPU op does.

use std::sync::atomic::{AtomicUsize, Ordering};

use cudarc::driver::sys::{CUdevice_attribute, CUfunction_attribute};
use cudarc::driver::{CudaStream, LaunchConfig};

use crate::cuda::pdl::{arg, launch};

use crate::attention::AttnArgs;
use crate::cuda::attention::{launch_probe_maps, launch_probe_reduce};
use crate::cuda::launch::{drv, ensure, ptr, ptr_mut};
use crate::cuda::Kernels;
use crate::dtype::DType;
use crate::error::{KernelError, Result};
use crate::tensor::Tensor;

const OP: &str = "attention_flash";
/// Warps per block of the exported kernels (FL_NW); each warp owns 16 query rows.
pub const FLASH_WARPS: usize = 4;
/// Key columns per shared-memory tile (FL_BN).
pub const FLASH_COLS: usize = 64;
/// The benchmark configurations in `cuda/attention_flash_variants.cu`: (name, warps per block, m-tiles of 16
/// query rows per warp), for head dims 64, 80 and 128. Selected by `CLEANGATE_FLASH=<name>` (read once) or `set_flash_variant`; compiled
/// only when asked (`flash_variants_wanted`), so a normal start builds the exported kernels alone. The
/// `g` configurations are the wgmma kernels (`cuda/attention_flash_hopper.cu`, sm_90a only: `is_wgmma_variant`).
/// g4s (V's descriptor offsets swapped) is compiled but left out: it is the flash emulator's check that the
/// layout reading matters, and on an H100 it reads past the tile (CUDA_ERROR_ILLEGAL_ADDRESS, session 9),
/// which ends the process's context and with it the rest of the table.
pub const FLASH_VARIANTS: [(&str, usize, usize); 17] = [
    ("v1", 4, 1),
    ("v2", 4, 1),
    ("v3", 8, 1),
    ("v4", 5, 1),
    ("v5", 5, 2),
    ("v6", 4, 2),
    ("v7", 3, 2),
    ("v8", 5, 1),
    ("v9", 5, 1),
    ("v8s", 5, 1),
    ("p8", 5, 1),
    ("p4", 4, 1),
    ("g4", 4, 1),
    ("g4b", 4, 1),
    ("g8", 8, 1),
    ("g4p", 4, 1),
    ("g8p", 8, 1),
];

/// Whether a configuration of `FLASH_VARIANTS` is a pipelined kernel (FL_PIPE: three K/V buffers in shared
/// memory, `flash_smem_bytes_bufs`): the mma.sync `p…` ones and the wgmma `g…p` ones.
/// `name` is the configuration's (`g8p`) or a kernel's after `attention_flash_` (`g8p_bf16_d128`).
pub fn is_pipelined_variant(name: &str) -> bool {
    let config = name.split('_').next().unwrap_or(name);
    config.starts_with('p') || (config.starts_with('g') && config.ends_with('p'))
}

/// Whether a configuration of `FLASH_VARIANTS` is a wgmma kernel (family `attention_flash_hopper`, loaded
/// only on sm_90 cards; another accumulation unit than mma.sync, so equal to v1 only up to rounding).
pub fn is_wgmma_variant(name: &str) -> bool {
    name.starts_with('g')
}
const VARIANT_DIMS: [usize; 3] = [64, 80, 128];
/// `SELECTED` before the environment was read; `NONE` for the exported kernels.
const UNREAD: usize = usize::MAX;
const NONE: usize = usize::MAX - 1;
static SELECTED: AtomicUsize = AtomicUsize::new(UNREAD);

fn variant_index(name: &str) -> Option<usize> {
    FLASH_VARIANTS.iter().position(|(n, _, _)| *n == name)
}

/// The selected benchmark configuration (an index into `FLASH_VARIANTS`), if any. An unknown name in
/// `CLEANGATE_FLASH` is reported once on stderr and ignored.
pub fn flash_variant() -> Option<usize> {
    let mut v = SELECTED.load(Ordering::Relaxed);
    if v == UNREAD {
        v = match std::env::var("CLEANGATE_FLASH").ok().filter(|s| !s.is_empty() && s != "default") {
            None => NONE,
            Some(name) => variant_index(&name).unwrap_or_else(|| {
                let names: Vec<&str> = FLASH_VARIANTS.iter().map(|(n, _, _)| *n).collect();
                eprintln!("CLEANGATE_FLASH={name} is not a flash configuration ({names:?}); using the default kernels");
                NONE
            }),
        };
        SELECTED.store(v, Ordering::Relaxed);
    }
    (v < FLASH_VARIANTS.len()).then_some(v)
}

/// Selects a benchmark configuration by name for the launches that follow (None: the exported kernels).
pub fn set_flash_variant(name: Option<&str>) -> Result<()> {
    let v = match name {
        None => NONE,
        Some(n) => variant_index(n).ok_or_else(|| KernelError::Invalid {
            op: OP,
            what: format!("no flash configuration named {n} (have {FLASH_VARIANTS:?})"),
        })?,
    };
    SELECTED.store(v, Ordering::Relaxed);
    Ok(())
}

/// Whether `Kernels::load` also compiles the benchmark configurations: `CLEANGATE_FLASH_VARIANTS=1`, or
/// `CLEANGATE_FLASH` names one.
pub fn flash_variants_wanted() -> bool {
    std::env::var("CLEANGATE_FLASH_VARIANTS").is_ok_and(|v| v == "1") || flash_variant().is_some()
}

/// The wgmma configurations a launch picks from on an sm_90 card (family `attention_flash_hopper` loaded:
/// `Kernels::wgmma_flash`), for the padded dims 64, 80 and 128: (kernel name prefix, warps per block), in the
/// order `flash_kernel_for` breaks its last ties. g4b runs 3 blocks per SM, g8 1.
pub const WGMMA_CONFIGS: [(&str, usize); 2] = [("attention_flash_g8", 8), ("attention_flash_g4b", 4)];

/// Whether the wgmma flash kernels are used where the card has them without `CLEANGATE_WGMMA` set. Off until
/// they have passed the CUDA tests and measured faster on an H100 (benches/RESULTS.md, session 8).
pub const WGMMA_BY_DEFAULT: bool = false;

/// Whether the wgmma flash kernels may be used where the card has them: `CLEANGATE_WGMMA=1` asks for them,
/// `=0` keeps the mma.sync kernels (an A/B in one build, or a driver that misbehaves with the sm_90a family);
/// unset, `WGMMA_BY_DEFAULT`. Any other value warns once and keeps the default (`env_switch`); read once per process.
pub fn wgmma_wanted() -> bool {
    static W: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *W.get_or_init(|| crate::env_switch::env_switch("CLEANGATE_WGMMA", WGMMA_BY_DEFAULT))
}

/// The exported configurations: (kernel name prefix, warps per block, padded dims compiled), in the order
/// `flash_kernel_for` breaks its last ties. Each warp owns 16 query rows; the 4-warp kernels run 3 blocks per
/// SM, the 5-warp 2, the 8-warp 1.
pub const FLASH_CONFIGS: [(&str, usize, &[usize]); 3] = [
    ("attention_flash_w8", 8, &[64, 128]),
    ("attention_flash", FLASH_WARPS, &FLASH_HEAD_DIMS),
    ("attention_flash_w5", 5, &[64, 80, 128]),
];

/// Below this many resident warps an SM's time is one block's latency, not its share of the work: a
/// launch that leaves fewer warps per SM costs as much as one that leaves this many.
const SATURATING_WARPS: usize = 8;

/// One flash kernel: its name, warps per key group and m-tiles (16 query rows each) per warp, and its key
/// groups (1, or 2 for the `GROUP_CONFIGS` kernels: the block is `groups` × `warps` warps).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FlashKernel {
    pub name: String,
    pub warps: usize,
    pub m_tiles: usize,
    pub groups: usize,
}

impl FlashKernel {
    fn new(name: String, warps: usize, m_tiles: usize) -> FlashKernel {
        FlashKernel { name, warps, m_tiles, groups: 1 }
    }
    /// Query rows per block.
    pub fn rows(&self) -> usize {
        16 * self.warps * self.m_tiles
    }
    /// Threads per block: 32 per warp of every key group.
    pub fn threads(&self) -> usize {
        32 * self.warps * self.groups
    }
    /// Whether this is one of the wgmma kernels (`attention_flash_<g…>_bf16_d<DP>`: `is_wgmma_variant`).
    pub fn is_wgmma(&self) -> bool {
        self.name.strip_prefix("attention_flash_").is_some_and(is_wgmma_variant)
    }
    /// Whether this is one of the pipelined kernels (`is_pipelined_variant`).
    pub fn is_pipelined(&self) -> bool {
        self.name.strip_prefix("attention_flash_").is_some_and(is_pipelined_variant)
    }
    /// Dynamic shared memory of one block at padded dim `dp` (`flash_smem_bytes_bufs`).
    pub fn smem_bytes(&self, dp: usize) -> usize {
        self.groups * flash_smem_bytes_bufs(dp, self.warps, self.m_tiles, if self.is_pipelined() { 3 } else { 2 })
    }
}

/// The key-group kernels (attention_flash.cu: ATTN_FLASH_KERNEL_KG, two groups of `warps` warps, each walking
/// half the key tiles, merged in shared memory): (kernel name prefix, warps per group), fewest warps first,
/// compiled at the padded dims `GROUP_DIMS`.
pub const GROUP_CONFIGS: [(&str, usize); 3] =
    [("attention_flash_k2", 4), ("attention_flash_k2w5", 5), ("attention_flash_k2w6", 6)];
pub const GROUP_DIMS: [usize; 3] = [64, 80, 128];
/// Key groups per block of the `GROUP_CONFIGS` kernels (attention_flash.cu: KG).
pub const KEY_GROUPS: usize = 2;
/// The fewest key tiles a launch needs before `flash_group_kernel_for` takes a group kernel (each group then
/// walks ≥ 2 of them).
const GROUP_MIN_TILES: usize = 4;

/// Whether the key-group kernels may be used: `CLEANGATE_FLASH_GROUPS=1` asks for them, `=0` keeps the one-group
/// kernels; unset, `GROUPS_BY_DEFAULT`. Read once.
pub fn groups_wanted() -> bool {
    static WANTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *WANTED.get_or_init(|| crate::env_switch::env_switch("CLEANGATE_FLASH_GROUPS", GROUPS_BY_DEFAULT))
}

/// Whether the key-group kernels are used where a shape suits them without `CLEANGATE_FLASH_GROUPS` set. On since
/// session 16 (H200, issue 6's sweep, one process each way): the decoder stage of every arm that takes them
/// −0.05 to −0.13 ms at 375 rows (delete / reuse primary, both refresh presets) and −0.39 ms at 145 + 460 (reuse
/// of both views); unchanged where none qualifies (dense, deletion of both views). The graph-captured ViTs keep
/// one group (the service's `gpu_vision::vision_key_groups`, Some(false) unless `CLEANGATE_VISION_GROUPS=1`):
/// beside the other backbone's GEMMs their key-group blocks made the vision stage ≈ 0.05 ms slower.
pub const GROUPS_BY_DEFAULT: bool = true;

/// The key-group kernel for `nq` query rows × `seqs` row-heads over `ncols` key columns at padded dim `dp` on
/// `sms` SMs, if the shape suits one: ≥ `GROUP_MIN_TILES` key tiles, and the fewest warps per group whose
/// blocks all fit one to an SM (⌈nq / 16·warps⌉ · seqs ≤ sms: a launch of ≤ 1 block an SM runs its key tiles
/// one after another on a few warps, which two groups halve). `forced` (a test, a benchmark) skips both
/// conditions: the first configuration whose blocks fit, else the 4-warp one.
pub fn flash_group_kernel_for(
    dp: usize,
    nq: usize,
    seqs: usize,
    ncols: usize,
    sms: usize,
    forced: bool,
) -> Option<FlashKernel> {
    if !GROUP_DIMS.contains(&dp) || nq == 0 {
        return None;
    }
    let fits = |warps: usize| nq.div_ceil(16 * warps) * seqs <= sms;
    let pick = GROUP_CONFIGS.iter().find(|(_, w)| fits(*w));
    let (prefix, warps) = match pick {
        Some(&c) if forced || ncols.div_ceil(FLASH_COLS) >= GROUP_MIN_TILES => c,
        None if forced => GROUP_CONFIGS[0],
        _ => return None,
    };
    Some(FlashKernel { name: format!("{prefix}_bf16_d{dp}"), warps, m_tiles: 1, groups: KEY_GROUPS })
}

/// The kernel for `nq` query rows × `seqs` (heads · batch) row-heads at padded
/// dim `dp` on a GPU with `sms` SMs, under the current selection; `wgmma`: the card has the wgmma kernels
/// (`Kernels::wgmma_flash`), which then serve dims 64, 80 and 128 by the same rule over `WGMMA_CONFIGS`.
/// Without a selected configuration the exported one whose blocks leave the fewest warps on the busiest SM, ⌈blocks / sms⌉ · warps, counted no
/// lower than `SATURATING_WARPS`; ties go to fewer query tiles (each tile loads every K/V tile once), then
/// to the earlier entry of `FLASH_CONFIGS` (8, 4, 5 warps). Measured on the H100 (session 5, configurations v2 / v3 / v4 =
/// 4 / 8 / 5 warps, ms): 605 rows 0.0509 / 0.0619 / 0.0486 (12 / 16 / 10 warps on the busiest SM); 375 + 230
/// base 0.0492 / 0.0411 / 0.0507; 145 + 460 0.0495 / 0.0450 / 0.0474 (a tie at 8, 2 tiles for 8 and 5
/// warps: the 8-warp kernel is faster); DINOv2 2 × 261 0.0181 / 0.0171 / 0.0175; SigLIP 2 × 256 (DP 80)
/// 0.0161 / 0.0165 / 0.0173 (4 tiles for 4 and 5 warps: the 4-warp kernel).
pub fn flash_kernel_for(dp: usize, nq: usize, seqs: usize, sms: usize, wgmma: bool) -> FlashKernel {
    if let Some(i) = flash_variant().filter(|_| VARIANT_DIMS.contains(&dp)) {
        let (name, warps, mt) = FLASH_VARIANTS[i];
        return FlashKernel::new(format!("attention_flash_{name}_bf16_d{dp}"), warps, mt);
    }
    let configs: Vec<(&str, usize)> = if wgmma && VARIANT_DIMS.contains(&dp) {
        WGMMA_CONFIGS.to_vec()
    } else {
        FLASH_CONFIGS.iter().filter(|(_, _, dims)| dims.contains(&dp)).map(|&(p, w, _)| (p, w)).collect()
    };
    let best = configs
        .into_iter()
        .enumerate()
        .map(|(order, (prefix, warps))| {
            let tiles = nq.div_ceil(16 * warps);
            let per_sm = (tiles * seqs).div_ceil(sms.max(1)) * warps;
            ((per_sm.max(SATURATING_WARPS), tiles, order), (prefix, warps))
        })
        .min_by_key(|(cost, _)| *cost);
    match best {
        Some((_, (prefix, warps))) => FlashKernel::new(format!("{prefix}_bf16_d{dp}"), warps, 1),
        None => FlashKernel::new(format!("attention_flash_bf16_d{dp}"), FLASH_WARPS, 1),
    }
}

/// The most dynamic shared memory one block may opt in to on the stream's device, in bytes.
fn smem_optin(s: &CudaStream) -> Result<usize> {
    Ok(s.context()
        .attribute(CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MAX_SHARED_MEMORY_PER_BLOCK_OPTIN)
        .map_err(drv("cuDeviceGetAttribute"))? as usize)
}

/// The SM count of the stream's device.
fn sm_count(s: &CudaStream) -> Result<usize> {
    Ok(s.context()
        .attribute(CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)
        .map_err(drv("cuDeviceGetAttribute"))? as usize)
}
/// The padded head dims with a compiled kernel (`attention_flash_bf16_d<DP>`).
pub const FLASH_HEAD_DIMS: [usize; 5] = [16, 32, 64, 80, 128];
/// Probed rows per block of `attn_flash_probe_bf16` (FLP_ROWS) and its largest head dim (FLP_DMAX).
const PROBE_ROWS: usize = 8;
/// Probed columns per block (FLP_COLS) and threads per block of the probe kernel.
const PROBE_COLS: usize = 64;
const PROBE_THREADS: u32 = 256;
/// The most blocks a query tile's key tiles are split among.
pub const MAX_SPLITS: usize = 4;
/// Below this many blocks (half an H100/H200's 132 SMs) a launch splits its key tiles.
const SPLIT_BELOW_BLOCKS: usize = 66;
/// The blocks a split launch aims for (132 SMs × 2).
const SPLIT_TARGET_BLOCKS: usize = 264;

/// Split-KV count for nq query rows × heads over ncols key columns: 1 unless the launch would occupy fewer
/// than half the SMs; then enough splits for ≈ 2 blocks per SM, at most `MAX_SPLITS`, ≥ 2 key tiles each.
/// Measured (H200, session 4): splitting the OFT sparse shapes costs more than it gains — 375 rows + 230
/// base (192 blocks) 0.046 → 0.068 ms with 2 splits, 145 + 460 (96 blocks) 0.045 → 0.049 ms with 3 (the
/// f32 partials and the combine) — so the OFT shapes of ≥ 96 blocks run unsplit. Below that (≤ 128 rows at
/// 32 heads: both views at r ≥ 0.94) this rule splits; the decoder asks `splits_unless_tma` instead.
///
/// `CLEANGATE_FLASH_SPLITS=N` (a benchmark switch, session 11) splits every launch of the decoder N ways
/// (at most `MAX_SPLITS`, ≥ 2 key tiles a split), to measure split-KV in whole serves.
pub fn flash_splits(nq: usize, heads: usize, ncols: usize) -> usize {
    let blocks = nq.div_ceil(16 * FLASH_WARPS) * heads;
    let tiles = ncols.div_ceil(FLASH_COLS);
    if let Some(n) = forced_splits() {
        return n.min(tiles / 2).max(1);
    }
    if blocks == 0 || blocks >= SPLIT_BELOW_BLOCKS {
        return 1;
    }
    SPLIT_TARGET_BLOCKS.div_ceil(blocks).min(MAX_SPLITS).min(tiles / 2).max(1)
}

/// The key splits of a decoder launch whose unsplit form the TMA kernels take (`tma_unsplit`) or not: none where
/// they do, else `flash_splits`. The TMA kernels split a launch's key tiles inside one CTA (tma1s) with no partials
/// in global memory and no combine launch, and `flash_splits` does not know them: reuse of both views at r = 0.97
/// (109 query rows, 4 splits over 109 + 496 keys) ran the mma.sync split-KV kernel, and its LLM stage was 0.25–0.36
/// ms above r = 0.9's (145 rows, unsplit on the TMA kernels) on the H100 and the H200 (sessions 33–35), where
/// delete at r = 0.97 is 0.2–0.3 ms below r = 0.9. A forced count (`CLEANGATE_FLASH_SPLITS`, the mma.sync kernels'
/// benchmark switch) still splits.
pub fn splits_unless_tma(tma_unsplit: bool, nq: usize, heads: usize, ncols: usize) -> usize {
    if tma_unsplit && forced_splits().is_none() {
        1
    } else {
        flash_splits(nq, heads, ncols)
    }
}

/// f32 elements a workspace needs for the split-KV partials of any launch with at most `rows` query rows:
/// only launches under `SPLIT_BELOW_BLOCKS` blocks split (at least 1, so the buffer can always be allocated).
pub fn flash_part_cap(rows: usize, heads: usize, d: usize) -> usize {
    if forced_splits().is_some() {
        return flash_part_len(MAX_SPLITS, rows, heads, d).max(1);
    }
    let max_rows = rows.min((SPLIT_BELOW_BLOCKS - 1) / heads.max(1) * 16 * FLASH_WARPS);
    flash_part_len(MAX_SPLITS, max_rows, heads, d).max(1)
}

/// `CLEANGATE_FLASH_SPLITS` (2..=MAX_SPLITS), read once; anything else leaves `flash_splits`' rule.
fn forced_splits() -> Option<usize> {
    static FORCED: std::sync::OnceLock<Option<usize>> = std::sync::OnceLock::new();
    *FORCED.get_or_init(|| split_count_from_env("CLEANGATE_FLASH_SPLITS", 2, "using the default split rule"))
}

/// A split-count benchmark switch: the environment variable `var` as `min..=MAX_SPLITS`; unset is None, and
/// anything else is None after a warning ending in `otherwise` (a mistyped switch never stops a serve).
pub fn split_count_from_env(var: &str, min: usize, otherwise: &str) -> Option<usize> {
    let v = std::env::var(var).ok()?;
    match v.trim().parse::<usize>() {
        Ok(n) if (min..=MAX_SPLITS).contains(&n) => Some(n),
        _ => {
            eprintln!("{var}={v} is not {min}..={MAX_SPLITS}; {otherwise}");
            None
        }
    }
}

/// f32 elements of the split-KV partials: O (splits·nq·heads·d), then m and l (splits·nq·heads each).
pub fn flash_part_len(splits: usize, nq: usize, heads: usize, d: usize) -> usize {
    splits * nq * heads * d + 2 * splits * nq * heads
}
const PROBE_DMAX: usize = 128;

/// The compiled padded head dim for head_dim `d`, if any.
pub fn flash_padded_dim(d: usize) -> Option<usize> {
    if d == 0 || !d.is_multiple_of(8) {
        return None;
    }
    let dp = d.div_ceil(16) * 16;
    FLASH_HEAD_DIMS.contains(&dp).then_some(dp)
}

/// Dynamic shared memory of one block of `warps` warps with `m_tiles` m-tiles each: 2 K + 2 V tiles of
/// 64 × (DP + 8) bf16, 2 × 64 positions and 2 × 64 column flags (i32); with one m-tile the Q tile (16 rows per
/// warp) aliases the second K and V buffers (so such a block has at most 8 warps), with more it has its own
/// 16·warps·m_tiles × (DP + 8) bf16 (DP 128: 160 rows 114 176 bytes, 128 rows 105 472).
pub fn flash_smem_bytes(dp: usize, warps: usize, m_tiles: usize) -> usize {
    flash_smem_bytes_bufs(dp, warps, m_tiles, 2)
}

/// `flash_smem_bytes` with `bufs` K/V buffers (3: the pipelined kernels, FL_PIPE; Q aliases the last one).
pub fn flash_smem_bytes_bufs(dp: usize, warps: usize, m_tiles: usize, bufs: usize) -> usize {
    const _: () = assert!(16 * FLASH_WARPS <= 2 * FLASH_COLS);
    let q_own = if m_tiles > 1 { 16 * warps * m_tiles * (dp + 8) * 2 } else { 0 };
    2 * bufs * FLASH_COLS * (dp + 8) * 2 + q_own + 2 * bufs * FLASH_COLS * 4
}

fn aligned(t: &Tensor, s: &CudaStream) -> bool {
    ptr(t, s).map(|p| p % 16 == 0).unwrap_or(false)
}

/// Whether the flash kernel can compute `a` (its family loaded, dtypes, head dim, alignment); the dispatch
/// falls back to the SIMT kernels otherwise.
pub fn flash_supported(k: &Kernels, a: &AttnArgs<'_>, s: &CudaStream) -> bool {
    let (Ok((_, qc)), Ok((_, kc))) = (a.q.dims2(OP, "q"), a.k.dims2(OP, "k")) else {
        return false;
    };
    if a.heads == 0 || a.kv_heads == 0 || !a.heads.is_multiple_of(a.kv_heads) || qc % a.heads != 0 || a.heads > 65535 {
        return false;
    }
    let d = qc / a.heads;
    let Some(dp) = flash_padded_dim(d) else {
        return false;
    };
    if kc != a.kv_heads * d || k.func(&format!("attention_flash_bf16_d{dp}")).is_err() {
        return false;
    }
    let bf = |t: &Tensor| t.dtype() == DType::Bf16;
    let mut ok = bf(a.q) && bf(a.k) && bf(a.v) && aligned(a.q, s) && aligned(a.k, s) && aligned(a.v, s);
    if let Some(b) = &a.base {
        ok = ok && bf(b.k) && bf(b.v) && aligned(b.k, s) && aligned(b.v, s);
    }
    ok
}

/// Caller-owned row-head statistics of the flash kernel: (nq · heads) f32 each.
pub struct FlashStats<'a> {
    pub m: &'a mut Tensor,
    pub l: &'a mut Tensor,
}

/// One flash attention call as raw device addresses and sizes (what the kernels take). `common` builds it from
/// tensors; the graph-captured forwards build it from their workspace (sub-ranges of larger buffers).
/// Zero base addresses with nb = 0 mean no KV base.
/// `Default`: every count and address 0, no flags (the tests fill in what they use).
#[derive(Debug, Clone, Copy, Default)]
pub struct FlashRaw {
    /// Query rows, fresh key rows, spliced base rows, rows of the whole base.
    pub nq: usize,
    pub nf: usize,
    pub nb: usize,
    pub nb_total: usize,
    pub heads: usize,
    pub kv_heads: usize,
    /// head_dim and its padded kernel dim.
    pub d: usize,
    pub dp: usize,
    pub causal: bool,
    /// q (nq, heads·d), q_pos (nq) i32, k/v (nf, kv_heads·d), kv_pos (nf) i32.
    pub qp: u64,
    pub qpos: u64,
    pub kp: u64,
    pub vp: u64,
    pub kvp: u64,
    /// base k/v (nb_total, kv_heads·d), base rows/pos (nb) i32.
    pub bk: u64,
    pub bv: u64,
    pub brows: u64,
    pub bpos: u64,
    /// Independent sequences in one launch (grid z) whose out starts `zstride` and whose q/k/v start
    /// `zstride_in` elements apart (the ViT's views; positions and base are shared). 1, 0, 0 otherwise.
    pub batch: usize,
    pub zstride: usize,
    pub zstride_in: usize,
    /// Row strides in elements of q and of the fresh k/v: heads·d and kv_heads·d for separate tensors
    /// (`FlashRaw::dense_strides`); 3·heads·d when q, k and v are the column blocks of one fused qkv GEMM
    /// output (the ViTs: qp = qkv, kp = qkv + D, vp = qkv + 2D, no split kernel). Out and the base k/v are
    /// always packed (heads·d, kv_heads·d).
    pub q_rs: usize,
    pub kv_rs: usize,
    /// Split-KV: the key tiles are shared out among `splits` blocks per query tile, each leaving its partial
    /// result in `part` (`batch` · `flash_part_len` f32: sequence z's after z − 1's), and
    /// `attn_flash_combine` merges them into out and the stats.
    /// 1 and 0: one block walks all key tiles (`flash_splits` picks the count for a shape).
    pub splits: usize,
    pub part: u64,
    /// Launch the attention kernel (and a split launch's combine after it) as programmatic dependent launches
    /// (`cuda::pdl`): only where the operation queued just before on the stream is a kernel.
    pub pdl: bool,
    /// Key groups (`GROUP_CONFIGS`; unsplit launches only): None, the launcher's rule (`groups_wanted` and
    /// `flash_group_kernel_for`); Some(true), a group kernel whatever the shape (tests, benchmarks);
    /// Some(false), never.
    pub key_groups: Option<bool>,
    /// The caller vouches that the nb base rows `brows` names are distinct (the decoder's skipped rows, sorted).
    /// Lets the TMA kernels (`attention_flash_tma`) read the whole base and mask the rows not named, which names the
    /// same set only without repeats; false keeps base launches on the mma.sync kernels, which gather.
    pub base_distinct: bool,
    /// Nonzero: q and k come unrotated, and the kernel applies RoPE to them itself, at the positions `qpos` (which must
    /// be `kvp`: the same fresh rows, nq = nf) from this table of (cos, sin) f32 pairs, `rope_rows` positions ×
    /// head_dim / 2 (`RawOps::rope_table`), or from `inv_freq` (head_dim / 2 f32) past its rows. Only the TMA kernels
    /// can (`takes_rope`); `launch_flash_raw` refuses a launch with it that they do not take.
    pub rope: u64,
    pub rope_rows: usize,
    pub inv_freq: u64,
}

/// `CLEANGATE_ROPE_FUSE=1`: the decoder's unprobed, uncollected layers leave RoPE to the TMA flash kernels where they
/// take the launch (`takes_rope`) instead of running qkv_rope_inplace (read once). A benchmark configuration, off:
/// measured slower (H100, session 31: the sparse decoder stage +0.40 to +0.51 ms, ≈ 16 µs a layer more than
/// qkv_rope_inplace + the kernel; its rotation before the key loop is ≈ 16 tasks a thread, each a position load and then
/// 8 table loads, one task after another).
pub fn rope_fuse_wanted() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("CLEANGATE_ROPE_FUSE").is_ok_and(|v| v.trim() == "1"))
}

/// Whether `launch_flash_raw` would run `c` with `c.rope` set, i.e. on a TMA kernel that rotates q and k itself (the
/// kernels on, no benchmark variant selected, `attention_flash_tma::choice` accepting the launch with its fresh tiles
/// resident, `op` 16-byte aligned). The decoder asks before it decides to skip qkv_rope_inplace.
pub fn takes_rope(k: &Kernels, s: &CudaStream, c: &FlashRaw, op: u64) -> Result<bool> {
    Ok(c.rope != 0 && tma_kernel_for(k, s, c, op, false)?.is_some())
}

/// The TMA kernel `launch_flash_raw` runs `c` on with its output at `op` (query warpgroups, key loop; `stats`: the
/// launch wants the statistics), or None: the kernels off or not loaded, a benchmark variant selected, `op` not
/// 16-byte aligned (they store O in 16-byte chunks; every workspace buffer is aligned), or `choice` refusing the launch.
pub fn tma_kernel_for(
    k: &Kernels,
    s: &CudaStream,
    c: &FlashRaw,
    op: u64,
    stats: bool,
) -> Result<Option<(usize, super::attention_flash_tma::KeyLoop)>> {
    if !k.tma_flash || flash_variant().is_some() || !op.is_multiple_of(16) {
        return Ok(None);
    }
    let forced = super::attention_flash_tma::forced_loop();
    Ok(super::attention_flash_tma::choice(c, stats, sm_count(s)?, forced))
}

/// The ViTs' TMA kernel `launch_flash_raw` runs `c` on with its output at `op` (`stats`: the launch wants the
/// statistics), or None: the kernels off or not loaded, a benchmark variant selected, `op` not 16-byte aligned, or
/// `attention_flash_tmav::kernel_for` refusing the launch.
pub fn tma_vision_kernel_for(
    k: &Kernels,
    c: &FlashRaw,
    op: u64,
    stats: bool,
) -> Option<super::attention_flash_tmav::VisionKernel> {
    if !k.tma_vision || flash_variant().is_some() || !op.is_multiple_of(16) {
        return None;
    }
    super::attention_flash_tmav::kernel_for(c, stats, super::attention_flash_tmav::shape()?)
}

impl FlashRaw {
    /// The packed row strides (heads·d, kv_heads·d) of separate q and k/v tensors.
    pub fn dense_strides(heads: usize, kv_heads: usize, d: usize) -> (usize, usize) {
        (heads * d, kv_heads * d)
    }

    /// The row strides of q, k and v read in place from one fused qkv GEMM output ((heads + 2·kv_heads)·d
    /// each; q, k, v at columns 0, heads·d, (heads + kv_heads)·d).
    pub fn fused_qkv_strides(heads: usize, kv_heads: usize, d: usize) -> (usize, usize) {
        let row = (heads + 2 * kv_heads) * d;
        (row, row)
    }

    /// Checks what the kernels assume of the sizes and addresses (d, alignment, grid limits).
    pub fn validate(&self) -> Result<()> {
        ensure!(self.heads > 0 && self.kv_heads > 0 && self.heads.is_multiple_of(self.kv_heads), OP, "heads");
        ensure!(self.heads <= 65535, OP, "{} heads exceed the grid limit", self.heads);
        ensure!(flash_padded_dim(self.d) == Some(self.dp), OP, "head_dim {} has no d{} kernel", self.d, self.dp);
        ensure!(self.nq <= i32::MAX as usize && self.nf + self.nb <= i32::MAX as usize, OP, "too many rows");
        ensure!(self.nb_total <= i32::MAX as usize, OP, "base too large");
        ensure!(
            self.qp.is_multiple_of(16)
                && self.kp.is_multiple_of(16)
                && self.vp.is_multiple_of(16)
                && self.bk.is_multiple_of(16)
                && self.bv.is_multiple_of(16),
            OP,
            "q/k/v/base device addresses must be 16-byte aligned"
        );
        ensure!(self.nb == 0 || (self.bk != 0 && self.bv != 0 && self.brows != 0 && self.bpos != 0), OP, "base");
        ensure!(self.batch >= 1 && self.batch <= 65535, OP, "batch {}", self.batch);
        ensure!(
            self.batch == 1 || ((self.zstride * 2).is_multiple_of(16) && (self.zstride_in * 2).is_multiple_of(16)),
            OP,
            "batch strides must keep 16-byte alignment"
        );
        ensure!(
            self.q_rs >= self.heads * self.d && self.kv_rs >= self.kv_heads * self.d,
            OP,
            "row strides {} / {} below heads·d {} / kv_heads·d {}",
            self.q_rs,
            self.kv_rs,
            self.heads * self.d,
            self.kv_heads * self.d
        );
        ensure!(
            self.q_rs.is_multiple_of(8) && self.kv_rs.is_multiple_of(8),
            OP,
            "row strides must keep 16-byte alignment"
        );
        ensure!(self.q_rs <= i32::MAX as usize && self.kv_rs <= i32::MAX as usize, OP, "row strides too large");
        ensure!((1..=MAX_SPLITS).contains(&self.splits), OP, "{} splits (1..={MAX_SPLITS})", self.splits);
        ensure!(self.splits == 1 || self.part != 0, OP, "split-KV needs `part`");
        ensure!(self.splits == 1 || self.key_groups != Some(true), OP, "key groups run unsplit launches only");
        Ok(())
    }
}

type Common = FlashRaw;

fn common(a: &AttnArgs<'_>, s: &CudaStream) -> Result<Common> {
    let (nq, qc) = a.q.dims2(OP, "q")?;
    let (nf, kc) = a.k.dims2(OP, "k")?;
    ensure!(a.heads > 0 && a.kv_heads > 0 && a.heads.is_multiple_of(a.kv_heads) && qc % a.heads == 0, OP, "heads");
    ensure!(a.heads <= 65535, OP, "{} heads exceed the grid limit", a.heads);
    let d = qc / a.heads;
    let Some(dp) = flash_padded_dim(d) else {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!(
                "head_dim {d} has no flash kernel (supported: multiples of 8 rounding to {FLASH_HEAD_DIMS:?})"
            ),
        });
    };
    ensure!(kc == a.kv_heads * d && a.v.dims() == a.k.dims(), OP, "k/v shapes");
    let (q_rs, kv_rs) = FlashRaw::dense_strides(a.heads, a.kv_heads, d);
    ensure!(
        a.q.dtype() == DType::Bf16 && a.k.dtype() == DType::Bf16 && a.v.dtype() == DType::Bf16,
        OP,
        "q, k, v must be bf16"
    );
    ensure!(a.q_pos.len() == nq && a.kv_pos.len() == nf, OP, "position lengths");
    ensure!(a.q_pos.dtype() == DType::I32 && a.kv_pos.dtype() == DType::I32, OP, "positions must be i32");
    ensure!(nq <= i32::MAX as usize && nf <= i32::MAX as usize, OP, "too many rows");
    let (qp, qpos, kp, vp, kvp) = (ptr(a.q, s)?, ptr(a.q_pos, s)?, ptr(a.k, s)?, ptr(a.v, s)?, ptr(a.kv_pos, s)?);
    ensure!(qp % 16 == 0 && kp % 16 == 0 && vp % 16 == 0, OP, "q/k/v device addresses must be 16-byte aligned");
    let (mut bk, mut bv, mut brows, mut bpos, mut nb, mut nb_total) = (0u64, 0u64, 0u64, 0u64, 0usize, 0usize);
    if let Some(b) = &a.base {
        let (nbt, bc) = b.k.dims2(OP, "base.k")?;
        ensure!(bc == kc && b.v.dims() == b.k.dims(), OP, "base k/v shapes");
        ensure!(b.k.dtype() == DType::Bf16 && b.v.dtype() == DType::Bf16, OP, "base k/v must be bf16");
        ensure!(
            b.rows.dtype() == DType::I32 && b.pos.dtype() == DType::I32 && b.rows.len() == b.pos.len(),
            OP,
            "base rows/pos"
        );
        ensure!(nbt <= i32::MAX as usize, OP, "base too large");
        (bk, bv, brows, bpos) = (ptr(b.k, s)?, ptr(b.v, s)?, ptr(b.rows, s)?, ptr(b.pos, s)?);
        ensure!(bk % 16 == 0 && bv % 16 == 0, OP, "base k/v device addresses must be 16-byte aligned");
        nb = b.rows.len();
        nb_total = nbt;
    }
    ensure!(nf + nb <= i32::MAX as usize, OP, "too many key columns");
    Ok(Common {
        nq,
        nf,
        nb,
        nb_total,
        heads: a.heads,
        kv_heads: a.kv_heads,
        d,
        dp,
        causal: a.causal,
        qp,
        qpos,
        kp,
        vp,
        kvp,
        bk,
        bv,
        brows,
        bpos,
        batch: 1,
        zstride: 0,
        zstride_in: 0,
        q_rs,
        kv_rs,
        splits: 1,
        part: 0,
        pdl: false,
        key_groups: None,
        base_distinct: false,
        rope: 0,
        rope_rows: 0,
        inv_freq: 0,
    })
}

/// log2(e) / √d: the kernels score in the log2 domain (the TMA kernels too).
pub(crate) fn scale_log2(d: usize) -> f32 {
    std::f32::consts::LOG2_E / (d as f32).sqrt()
}

/// Queues the flash attention of `a` into `out` (nq, heads·d) bf16, saving the row-head statistics into
/// `stats` when given. `a.probe` is ignored.
pub fn launch_flash(
    k: &Kernels,
    s: &CudaStream,
    a: &AttnArgs<'_>,
    out: &mut Tensor,
    stats: Option<FlashStats<'_>>,
) -> Result<()> {
    let c = common(a, s)?;
    let qc = a.heads * c.d;
    ensure!(out.dims() == [c.nq, qc] && out.dtype() == DType::Bf16, OP, "out must be [{}, {qc}] bf16", c.nq);
    let (mut sm, mut sl) = (0u64, 0u64);
    if let Some(st) = stats {
        let n = c.nq * a.heads;
        ensure!(
            st.m.len() == n && st.l.len() == n && st.m.dtype() == DType::F32 && st.l.dtype() == DType::F32,
            OP,
            "stats must be {n} f32 each"
        );
        sm = ptr_mut(st.m, s)?;
        sl = ptr_mut(st.l, s)?;
    }
    let op = ptr_mut(out, s)?;
    // SAFETY: `common` checked every tensor's size, dtype and alignment; out and the stats are checked above.
    unsafe { launch_flash_raw(k, s, &c, op, sm, sl) }
}

/// The kernel `launch_flash_raw` queues for `c`: `flash_kernel_for`'s choice, with a split launch's blocks
/// (query tiles × splits) counted as its row-heads, and only among the mma.sync kernels (the wgmma kernels'
/// split path is untested on hardware). Until session 11 split launches kept the 4-warp kernel.
pub fn flash_kernel_for_launch(k: &Kernels, s: &CudaStream, c: &FlashRaw) -> Result<FlashKernel> {
    let sms = sm_count(s)?;
    Ok(if c.splits > 1 {
        let kern = flash_kernel_for(c.dp, c.nq, c.heads * c.batch * c.splits, sms, false);
        if kern.is_wgmma() {
            // A selected wgmma configuration (CLEANGATE_FLASH): its split path was never run on a card.
            FlashKernel::new(format!("attention_flash_bf16_d{}", c.dp), FLASH_WARPS, 1)
        } else {
            kern
        }
    } else {
        let seqs = c.heads * c.batch;
        let want = c.key_groups.unwrap_or_else(|| groups_wanted() && flash_variant().is_none());
        let forced = c.key_groups == Some(true);
        let group = want.then(|| flash_group_kernel_for(c.dp, c.nq, seqs, c.nf + c.nb, sms, forced)).flatten();
        // By the rule, only where the block's shared memory fits this card (d 128: 141 KB, more than an sm_86 /
        // sm_89 card's 99 KB opt-in); a forced pick is launched as asked, and the launch reports a misfit.
        match group.filter(|g| forced || g.smem_bytes(c.dp) <= smem_optin(s).unwrap_or(0)) {
            Some(g) => g,
            None => flash_kernel_for(c.dp, c.nq, seqs, sms, k.wgmma_flash),
        }
    })
}

/// Queues `attention_flash_bf16_d<DP>` for `c` into `out` (nq, heads·d) bf16, with the row-head statistics
/// into `sm`/`sl` (nq·heads f32 each) unless they are 0.
///
/// # Safety
/// Every address in `c` and `out`/`sm`/`sl` must be a live device buffer of this context holding the sizes
/// `FlashRaw`'s field docs give, valid until the kernel has run on `s`.
pub unsafe fn launch_flash_raw(k: &Kernels, s: &CudaStream, c: &FlashRaw, op: u64, sm: u64, sl: u64) -> Result<()> {
    c.validate()?;
    if c.nq == 0 {
        return Ok(());
    }
    // The TMA kernels take the launches they accept (fresh rows at d 128, no statistics: the decoder's unprobed
    // layers) when switched on; a selected benchmark configuration (CLEANGATE_FLASH) keeps its own kernels.
    if let Some((wg, lp)) = tma_kernel_for(k, s, c, op, sm != 0 || sl != 0)? {
        // SAFETY: the caller's contract is launch_flash_raw's, which is the TMA launcher's; `choice` accepted c.
        return unsafe { super::attention_flash_tma::launch(k, s, c, op, wg, lp) };
    }
    // The ViTs' launches (head dims 64 and 72, the views in grid z) likewise.
    if let Some(kern) = tma_vision_kernel_for(k, c, op, sm != 0 || sl != 0) {
        // SAFETY: as above; `kernel_for` accepted c.
        return unsafe { super::attention_flash_tmav::launch(k, s, c, op, kern) };
    }
    ensure!(c.rope == 0, OP, "RoPE in the kernel (FlashRaw::rope) needs a launch the TMA kernels take (takes_rope)");
    let kern = flash_kernel_for_launch(k, s, c)?;
    let f = k.func(&kern.name)?;
    let smem = kern.smem_bytes(c.dp);
    if smem > 48 * 1024 {
        let optin = smem_optin(s)?;
        ensure!(smem <= optin, OP, "the d{} kernel needs {smem} bytes of shared memory; this GPU allows {optin}", c.dp);
        f.set_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, smem as i32)
            .map_err(drv("cuFuncSetAttribute"))?;
    }
    let cfg = LaunchConfig {
        grid_dim: ((c.nq.div_ceil(kern.rows()) * c.splits) as u32, c.heads as u32, c.batch as u32),
        block_dim: (kern.threads() as u32, 1, 1),
        shared_mem_bytes: smem as u32,
    };
    let (nq32, nf32, nb32, nbt32) = (c.nq as i32, c.nf as i32, c.nb as i32, c.nb_total as i32);
    let (h32, kvh32, d32, causal) = (c.heads as i32, c.kv_heads as i32, c.d as i32, c.causal as i32);
    let sc = scale_log2(c.d);
    let (zs, zi) = (c.zstride as i64, c.zstride_in as i64);
    let (qrs32, kvrs32) = (c.q_rs as i32, c.kv_rs as i32);
    let splits32 = c.splits as i32;
    let part = if c.splits > 1 { c.part } else { 0 };
    // Split-KV: the kernel writes the partials; the combine writes out and the stats.
    let (kop, ksm, ksl) = if c.splits > 1 { (0u64, 0u64, 0u64) } else { (op, sm, sl) };
    // SAFETY: q (nq·heads·d), k/v (nf·kv_heads·d), base k/v (nb_total·kv_heads·d), rows/pos (nb), positions
    // (nq, nf), out (nq·heads·d) and stats (nq·heads, or null) are live device buffers of these sizes and
    // dtypes (the caller's contract); q/k/v/base addresses are 16-byte aligned and d % 8 == 0 (validated), so
    // every 16-byte cp.async source is aligned; the kernel bounds-checks query rows, key columns and base row
    // indices and uses exactly flash_smem_bytes(DP, warps, m-tiles) of dynamic shared memory, within the
    // limit set above.
    unsafe {
        launch(
            s,
            f,
            cfg,
            &mut [
                arg(&c.qp),
                arg(&c.qpos),
                arg(&c.kp),
                arg(&c.vp),
                arg(&c.kvp),
                arg(&c.bk),
                arg(&c.bv),
                arg(&c.brows),
                arg(&c.bpos),
                arg(&kop),
                arg(&ksm),
                arg(&ksl),
                arg(&nq32),
                arg(&nf32),
                arg(&nb32),
                arg(&nbt32),
                arg(&h32),
                arg(&kvh32),
                arg(&d32),
                arg(&causal),
                arg(&sc),
                arg(&zs),
                arg(&zi),
                arg(&qrs32),
                arg(&kvrs32),
                arg(&splits32),
                arg(&part),
            ],
            c.pdl,
        )
    }
    .map_err(drv("launch attention_flash"))?;
    if c.splits > 1 {
        let f = k.func("attn_flash_combine")?;
        let warps = c.nq * c.heads;
        let cfg = LaunchConfig {
            grid_dim: (warps.div_ceil(4) as u32, c.batch as u32, 1),
            block_dim: (128, 1, 1),
            shared_mem_bytes: 0,
        };
        // SAFETY: part holds batch · flash_part_len(splits, nq, heads, d) f32 written by the launch above on this
        // stream; out (batch sequences zstride apart, nq·heads·d bf16 each) and the stats (batch·nq·heads f32 or
        // null) are the caller's buffers.
        unsafe {
            launch(
                s,
                f,
                cfg,
                &mut [
                    arg(&c.part),
                    arg(&splits32),
                    arg(&op),
                    arg(&sm),
                    arg(&sl),
                    arg(&nq32),
                    arg(&h32),
                    arg(&d32),
                    arg(&zs),
                ],
                c.pdl,
            )
        }
        .map_err(drv("launch attn_flash_combine"))?;
    }
    Ok(())
}

/// Caller-owned probe buffers for `launch_attention_flash`.
pub struct FlashProbeBufs<'a> {
    /// (n_pr) i32: indices into the query rows.
    pub query_rows: &'a Tensor,
    /// (n_pc) i32: key positions.
    pub key_pos: &'a Tensor,
    /// (nq) i32 scratch.
    pub row_of: &'a mut Tensor,
    /// (n_pc) i32 scratch.
    pub cols: &'a mut Tensor,
    /// (nq · heads) f32 scratch each: the flash kernel's row-head statistics.
    pub stat_m: &'a mut Tensor,
    pub stat_l: &'a mut Tensor,
    /// (n_pr · heads · n_pc) f32 scratch.
    pub scratch: &'a mut Tensor,
    /// (n_pr, n_pc) f32 result.
    pub out: &'a mut Tensor,
}

/// The flash attention of `a` into `out`, and the head-averaged probe into `probe.out` when given.
pub fn launch_attention_flash(
    k: &Kernels,
    s: &CudaStream,
    a: &AttnArgs<'_>,
    out: &mut Tensor,
    probe: Option<FlashProbeBufs<'_>>,
) -> Result<()> {
    let Some(p) = probe else {
        return launch_flash(k, s, a, out, None);
    };
    let c = common(a, s)?;
    ensure!(c.d <= PROBE_DMAX, OP, "the probe kernel takes head_dim ≤ {PROBE_DMAX}");
    let (n_pr, n_pc) = (p.query_rows.len(), p.key_pos.len());
    ensure!(p.query_rows.dtype() == DType::I32 && p.key_pos.dtype() == DType::I32, OP, "probe indices must be i32");
    ensure!(p.row_of.len() == c.nq && p.row_of.dtype() == DType::I32, OP, "probe row_of must be {} i32", c.nq);
    ensure!(p.cols.len() == n_pc && p.cols.dtype() == DType::I32, OP, "probe cols must be {n_pc} i32");
    ensure!(p.scratch.len() == n_pr * a.heads * n_pc && p.scratch.dtype() == DType::F32, OP, "probe scratch size");
    ensure!(p.out.dims() == [n_pr, n_pc] && p.out.dtype() == DType::F32, OP, "probe out must be [{n_pr}, {n_pc}] f32");
    ensure!(n_pr <= i32::MAX as usize && n_pc <= i32::MAX as usize, OP, "probe too large");
    let ensure_out = out.dims() == [c.nq, a.heads * c.d] && out.dtype() == DType::Bf16;
    ensure!(ensure_out, OP, "out must be [{}, {}] bf16", c.nq, a.heads * c.d);
    let n = c.nq * a.heads;
    ensure!(p.stat_m.len() == n && p.stat_l.len() == n, OP, "stats must be {n} f32 each");
    let raw = FlashProbeRaw {
        query_rows: ptr(p.query_rows, s)?,
        n_pr,
        key_pos: ptr(p.key_pos, s)?,
        n_pc,
        row_of: ptr_mut(p.row_of, s)?,
        cols: ptr_mut(p.cols, s)?,
        stat_m: ptr_mut(p.stat_m, s)?,
        stat_l: ptr_mut(p.stat_l, s)?,
        scratch: ptr_mut(p.scratch, s)?,
        out: ptr_mut(p.out, s)?,
    };
    let op = ptr_mut(out, s)?;
    // SAFETY: every buffer was checked above and in `common`.
    unsafe { launch_flash_probe_raw(k, s, &c, op, &raw) }
}

/// The probe of one flash call as raw addresses: query_rows (n_pr) and key_pos (n_pc) i32 inputs, row_of (nq)
/// and cols (n_pc) i32 scratch, stat_m/stat_l (nq·heads) f32 scratch, scratch (n_pr·heads·n_pc) f32 and the
/// result out (n_pr, n_pc) f32.
#[derive(Debug, Clone, Copy)]
pub struct FlashProbeRaw {
    pub query_rows: u64,
    pub n_pr: usize,
    pub key_pos: u64,
    pub n_pc: usize,
    pub row_of: u64,
    pub cols: u64,
    pub stat_m: u64,
    pub stat_l: u64,
    pub scratch: u64,
    pub out: u64,
}

/// The flash attention of `c` into `op` plus the head-averaged probe of `p`: attn_probe_maps, the flash
/// kernel with statistics, attn_flash_probe_bf16, attn_probe_reduce.
///
/// # Safety
/// As `launch_flash_raw`, and every address of `p` must hold the sizes its doc gives.
pub unsafe fn launch_flash_probe_raw(
    k: &Kernels,
    s: &CudaStream,
    c: &FlashRaw,
    op: u64,
    p: &FlashProbeRaw,
) -> Result<()> {
    c.validate()?;
    ensure!(c.batch == 1, OP, "the probe takes one sequence");
    ensure!(c.d <= PROBE_DMAX, OP, "the probe kernel takes head_dim ≤ {PROBE_DMAX}");
    let (n_pr, n_pc) = (p.n_pr, p.n_pc);
    ensure!(n_pr <= i32::MAX as usize && n_pc <= i32::MAX as usize, OP, "probe too large");
    let (qr, cols, row_of, scratch, pout, sm, sl) =
        (p.query_rows, p.cols, p.row_of, p.scratch, p.out, p.stat_m, p.stat_l);
    launch_probe_maps(k, s, qr, n_pr, c.nq, row_of, p.key_pos, n_pc, c.kvp, c.nf, c.bpos, c.nb, cols)?;
    launch_flash_raw(k, s, c, op, sm, sl)?;
    if n_pr > 0 && n_pc > 0 {
        let f = k.func("attn_flash_probe_bf16")?;
        ensure!(n_pc.div_ceil(PROBE_COLS) <= 65535, OP, "{n_pc} probe columns exceed the grid");
        let cfg = LaunchConfig {
            grid_dim: (n_pr.div_ceil(PROBE_ROWS) as u32, c.heads as u32, n_pc.div_ceil(PROBE_COLS) as u32),
            block_dim: (PROBE_THREADS, 1, 1),
            shared_mem_bytes: 0,
        };
        let (nq32, npr32, npc32, nf32, nb32, nbt32) =
            (c.nq as i32, n_pr as i32, n_pc as i32, c.nf as i32, c.nb as i32, c.nb_total as i32);
        let (h32, kvh32, d32, causal) = (c.heads as i32, c.kv_heads as i32, c.d as i32, c.causal as i32);
        let sc = scale_log2(c.d);
        let (qrs32, kvrs32) = (c.q_rs as i32, c.kv_rs as i32);
        // SAFETY: the caller's contract (query_rows n_pr, cols n_pc written by attn_probe_maps before this
        // launch on the same stream, stats nq·heads written by the flash kernel, scratch n_pr·heads·n_pc); the
        // kernel bounds-checks query rows, columns and base rows; d ≤ 128 fits its static shared arrays.
        unsafe {
            launch(
                s,
                f,
                cfg,
                &mut [
                    arg(&c.qp),
                    arg(&c.qpos),
                    arg(&c.kp),
                    arg(&c.kvp),
                    arg(&c.bk),
                    arg(&c.brows),
                    arg(&c.bpos),
                    arg(&qr),
                    arg(&cols),
                    arg(&sm),
                    arg(&sl),
                    arg(&scratch),
                    arg(&nq32),
                    arg(&npr32),
                    arg(&npc32),
                    arg(&nf32),
                    arg(&nb32),
                    arg(&nbt32),
                    arg(&h32),
                    arg(&kvh32),
                    arg(&d32),
                    arg(&causal),
                    arg(&sc),
                    arg(&qrs32),
                    arg(&kvrs32),
                ],
                c.pdl,
            )
        }
        .map_err(drv("launch attn_flash_probe"))?;
    }
    launch_probe_reduce(k, s, scratch, qr, row_of, pout, n_pr, c.heads, n_pc, c.nq)
}

#[cfg(test)]
mod tests {
    use super::{
        flash_group_kernel_for, flash_kernel_for, flash_smem_bytes, flash_splits, is_pipelined_variant,
        is_wgmma_variant, splits_unless_tma, FlashKernel, FLASH_COLS, FLASH_CONFIGS, FLASH_VARIANTS, GROUP_CONFIGS,
        GROUP_DIMS, KEY_GROUPS, VARIANT_DIMS,
    };
    use crate::cuda::{FLASH_FUNCTIONS, FLASH_VARIANTS_FAMILY, HOPPER_FLASH_FAMILY};

    /// The decoder's launches at 32 heads: ≥ 96 blocks (145 rows and up) never split; 109 rows over 605 keys (reuse
    /// of both views at r = 0.97) split 4 ways by the mma.sync rule, not at all where the TMA kernels take them.
    #[test]
    fn the_decoder_splits_only_what_the_tma_kernels_do_not_take() {
        assert_eq!(flash_splits(145, 32, 605), 1);
        assert_eq!(flash_splits(375, 32, 605), 1);
        assert_eq!(flash_splits(109, 32, 605), 4);
        assert_eq!(flash_splits(109, 32, 109), 1, "two key tiles: nothing to split");
        assert_eq!(splits_unless_tma(false, 109, 32, 605), 4);
        assert_eq!(splits_unless_tma(true, 109, 32, 605), 1);
        assert_eq!(splits_unless_tma(true, 375, 32, 605), 1);
        assert_eq!(splits_unless_tma(false, 145, 32, 605), 1);
    }

    /// Every kernel the launcher can name is in its family's function list (what NVRTC looks up) and is
    /// defined in that family's source: a configuration added in one place only fails here, not on a GPU.
    #[test]
    fn every_launchable_flash_kernel_is_listed_and_defined() {
        let defined = |src: &str, name: &str| {
            src.contains(&format!("ATTN_FLASH_KERNEL({name},"))
                || src.contains(&format!("ATTN_FLASH_KERNEL_MT({name},"))
                || src.contains(&format!("ATTN_FLASH_KERNEL_X({name},"))
                || src.contains(&format!("ATTN_FLASH_KERNEL_WG({name},"))
                || src.contains(&format!("ATTN_FLASH_KERNEL_XW({name},"))
                || src.contains(&format!("ATTN_FLASH_KERNEL_KG({name},"))
                || src.contains(&format!("void {name}("))
        };
        let main_src = include_str!("../../cuda/attention_flash.cu");
        for (prefix, _, dims) in FLASH_CONFIGS {
            for dp in dims {
                let name = format!("{prefix}_bf16_d{dp}");
                assert!(FLASH_FUNCTIONS.contains(&name.as_str()), "{name} is not in FLASH_FUNCTIONS");
                let by_macro = prefix == "attention_flash" && main_src.contains(&format!("ATTN_FLASH({dp})"));
                assert!(by_macro || defined(main_src, &name), "{name} is not defined in attention_flash.cu");
            }
        }
        for (v, _, _) in FLASH_VARIANTS {
            for dp in VARIANT_DIMS {
                let name = format!("attention_flash_{v}_bf16_d{dp}");
                let fam = if is_wgmma_variant(v) { &HOPPER_FLASH_FAMILY } else { &FLASH_VARIANTS_FAMILY };
                assert!(fam.functions.contains(&name.as_str()), "{name} is not in family {}", fam.name);
                assert!(defined(fam.src, &name), "{name} is not defined in {}'s source", fam.name);
            }
        }
        // The key-group kernels, with the warps and groups their definitions give (the launcher sizes the block
        // and shared memory from GROUP_CONFIGS and KEY_GROUPS).
        for (prefix, warps) in GROUP_CONFIGS {
            for dp in GROUP_DIMS {
                let name = format!("{prefix}_bf16_d{dp}");
                assert!(FLASH_FUNCTIONS.contains(&name.as_str()), "{name} is not in FLASH_FUNCTIONS");
                let def = format!("ATTN_FLASH_KERNEL_KG({name}, {dp}, {warps}, {KEY_GROUPS})");
                assert!(main_src.contains(&def), "{def} is not in attention_flash.cu");
            }
        }
    }

    /// The key-group kernel each OpenVLA-OFT launch would get on a 132-SM card (`flash_group_kernel_for`; the
    /// decoder's launches take it, the graph-captured ViTs opt out): one block an SM, the fewest warps that fit.
    #[test]
    fn key_group_choice_for_the_oft_shapes() {
        let pick =
            |dp, nq, seqs, ncols| flash_group_kernel_for(dp, nq, seqs, ncols, 132, false).map(|k| (k.name, k.warps));
        // SigLIP, 2 views × 16 heads × 256 rows: 4 query tiles of 64 → 128 blocks; 4 key tiles, 2 a group.
        assert_eq!(pick(80, 256, 32, 256), Some(("attention_flash_k2_bf16_d80".into(), 4)));
        // DINOv2, 261 rows: tiles of 64 would make 160 blocks; of 80, 128.
        assert_eq!(pick(64, 261, 32, 261), Some(("attention_flash_k2w5_bf16_d64".into(), 5)));
        // Primary-only r = 0.9: 375 rows need tiles of 96 (128 blocks), with or without the 230 base columns.
        assert_eq!(pick(128, 375, 32, 375), Some(("attention_flash_k2w6_bf16_d128".into(), 6)));
        assert_eq!(pick(128, 375, 32, 605), Some(("attention_flash_k2w6_bf16_d128".into(), 6)));
        // Both views with the base (145 + 460 columns): 3 tiles of 64 → 96 blocks, 10 key tiles.
        assert_eq!(pick(128, 145, 32, 605), Some(("attention_flash_k2_bf16_d128".into(), 4)));
        // Deletion of both views (3 key tiles) and the dense 605 rows (no size fits one block an SM): none.
        assert_eq!(pick(128, 145, 32, 145), None);
        assert_eq!(pick(128, 605, 32, 605), None);
        // A dim without group kernels; a forced pick where nothing fits.
        assert_eq!(pick(32, 256, 32, 256), None);
        let forced = flash_group_kernel_for(128, 605, 32, 605, 132, true).expect("forced");
        assert_eq!((forced.warps, forced.groups, forced.threads()), (4, 2, 256));
        assert_eq!(forced.smem_bytes(128), 2 * flash_smem_bytes(128, 4, 1));
        // Two d128 groups of 6 warps still fit an sm_90 SM (228 KB, one block).
        assert!(flash_group_kernel_for(128, 375, 32, 375, 132, false).unwrap().smem_bytes(128) <= 227 * 1024);
    }

    /// The pipelined configurations (FL_PIPE) lay out three K/V buffers (attention_flash.cu: NBUF), the others
    /// two; two p8 blocks still fit an sm_90 SM (228 KB), which is what their MINB of 2 asks for.
    #[test]
    fn pipelined_variants_take_three_buffers() {
        let k = |v: &str, w| FlashKernel::new(format!("attention_flash_{v}_bf16_d128"), w, 1);
        let (p8, v8) = (k("p8", 5), k("v8", 5));
        assert!(p8.is_pipelined() && !v8.is_pipelined() && !k("g4b", 4).is_pipelined());
        assert!(k("g8p", 8).is_pipelined() && k("g4p", 4).is_pipelined() && k("g8p", 8).is_wgmma());
        let tile = FLASH_COLS * (128 + 8) * 2;
        assert_eq!(v8.smem_bytes(128), 4 * tile + 4 * FLASH_COLS * 4);
        assert_eq!(v8.smem_bytes(128), flash_smem_bytes(128, 5, 1));
        assert_eq!(p8.smem_bytes(128), 6 * tile + 6 * FLASH_COLS * 4);
        assert!(2 * p8.smem_bytes(128) <= 228 * 1024);
        // The launcher sizes shared memory by the name; the kernel lays it out by FL_PIPE in its definition.
        for (v, _, _) in FLASH_VARIANTS {
            for dp in VARIANT_DIMS {
                let name = format!("attention_flash_{v}_bf16_d{dp},");
                let fam = if is_wgmma_variant(v) { &HOPPER_FLASH_FAMILY } else { &FLASH_VARIANTS_FAMILY };
                let line = fam.src.lines().find(|l| l.contains(&name)).unwrap_or_else(|| panic!("{name} undefined"));
                assert_eq!(is_pipelined_variant(v), line.contains("FL_PIPE"), "{v} d{dp}: {line}");
            }
        }
    }

    /// The configuration each OpenVLA-OFT launch gets on a 132-SM H100/H200 (no CLEANGATE_FLASH in tests).
    #[test]
    fn kernel_choice_for_the_oft_shapes() {
        let pick = |dp, nq, seqs| {
            let k = flash_kernel_for(dp, nq, seqs, 132, false);
            (k.name, k.warps)
        };
        // Dense LLM, 605 rows × 32 heads: 5 warps (10 per SM) beat 4 (12 on the busiest SM) and 8 (16).
        assert_eq!(pick(128, 605, 32), ("attention_flash_w5_bf16_d128".into(), 5));
        // Primary-only r = 0.9 (375 fresh rows): one 8-warp block per SM (3 tiles, where 4 warps need 6).
        assert_eq!(pick(128, 375, 32), ("attention_flash_w8_bf16_d128".into(), 8));
        // Both views (145 rows): 2 tiles of 80 or of 128, one block per SM either way: the 8 warps
        // (measured 0.0450 vs 0.0474 ms on the H100).
        assert_eq!(pick(128, 145, 32), ("attention_flash_w8_bf16_d128".into(), 8));
        // DINOv2, 2 views × 16 heads × 261 rows: 8 warps (3 tiles instead of 5 at the same warps per SM).
        assert_eq!(pick(64, 261, 32), ("attention_flash_w8_bf16_d64".into(), 8));
        // SigLIP (d 72 → 80), 256 rows: 4 tiles either way, so the 4-warp kernel (no idle fifth warp).
        assert_eq!(pick(80, 256, 32), ("attention_flash_bf16_d80".into(), 4));
        // A dim with only the 4-warp kernel; a one-row launch (one tile whatever the size: the 8 warps).
        assert_eq!(pick(16, 605, 32).1, 4);
        assert_eq!(pick(128, 1, 1).1, 8);
    }

    /// The same shapes on an sm_90 card with the wgmma kernels (`WGMMA_CONFIGS`).
    #[test]
    fn wgmma_kernel_choice_for_the_oft_shapes() {
        let pick = |dp, nq, seqs| flash_kernel_for(dp, nq, seqs, 132, true).name;
        // Dense LLM: 10 tiles of 64 × 32 heads = 320 blocks of 4 warps, ≤ 3 per SM (12 warps), where 128-row
        // tiles put 2 blocks of 8 warps (16) on the busiest SM.
        assert_eq!(pick(128, 605, 32), "attention_flash_g4b_bf16_d128");
        // 375 and 145 rows, DINOv2, SigLIP: the same warps per SM either way, so the fewer query tiles.
        assert_eq!(pick(128, 375, 32), "attention_flash_g8_bf16_d128");
        assert_eq!(pick(128, 145, 32), "attention_flash_g8_bf16_d128");
        assert_eq!(pick(64, 261, 32), "attention_flash_g8_bf16_d64");
        assert_eq!(pick(80, 256, 32), "attention_flash_g8_bf16_d80");
        // Dims without a wgmma kernel keep the mma.sync ones.
        assert_eq!(pick(16, 605, 32), "attention_flash_bf16_d16");
        assert_eq!(pick(32, 100, 2), "attention_flash_bf16_d32");
    }
}
