//! Our own accumulating GEMM, `y (t, n) += x (t, k) · W (n, k)ᵀ` in bf16 with f32 sums (cuda/gemm_hopper.cu,
//! sm_90a only): TMA loads, wgmma, and the K range split over the CTAs of one cluster, summed through distributed
//! shared memory. It exists for the decoder's o- and down-projections at 56–375 rows, where cuBLASLt's largest
//! tile that still fills the card (96 × 128) reads too many operand bytes a FLOP (benches/gpu/CUDA_NOTES.md, "Why
//! the o and down GEMMs are slow").
//!
//! A configuration is a tile width `bn` (features; the tile is always 128 rows of x), a split count `splits` and
//! two operand-sharing extents: `share_x` feature tiles of one cluster get x's boxes by TMA multicast, `share_w` row
//! tiles W's. Cluster (splits, share_x, share_w), at most 8 CTAs; grid (splits, ⌈n / bn⌉, ⌈t / 128⌉), the last two
//! padded to whole clusters. Rows of x past t and rows of W past n are read as zeros by the TMA and never written,
//! so any t ≥ 1 and n ≥ 1 work; k must be a multiple of 8 (the tensor maps' row stride is a multiple of 16 bytes)
//! and the pointers 16-byte aligned. Measured (sessions 27–28, H100): every configuration is slower than
//! cuBLASLt's pick at the decoder's shapes (CUDA_NOTES "Our accumulating GEMM").
//!
//! Rounding: each output element is `bf16(y + Σ_s partial_s)`, the partials f32 sums over their k-ranges in
//! wgmma's order; cuBLASLt rounds `y + x·Wᵀ` once too, with another summation order, so the two agree to the f32
//! rounding of the sum, and the bf16 result to one unit in the last place where that crosses a rounding boundary.

use std::ffi::c_void;

use cudarc::driver::sys;
use cudarc::driver::CudaStream;

use crate::cuda::tensor_map::tensor_map_2d;
use crate::cuda::Kernels;
use crate::error::{KernelError, Result};

/// Rows of x per tile (two consumer warpgroups of 64).
pub const TILE_ROWS: usize = 128;
/// The tile widths (features) there is a kernel for.
pub const WIDTHS: [u32; 4] = [96, 128, 192, 256];
/// The largest cluster every sm_90 card launches (the portable limit).
pub const MAX_SPLITS: u32 = 8;

/// One configuration of the kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AccGemm {
    /// Tile width in features: one of `WIDTHS`.
    pub bn: u32,
    /// K split: the cluster's extent along x, 1..=`MAX_SPLITS`.
    pub splits: u32,
    /// Feature tiles a cluster holds (its y extent), sharing x's boxes by TMA multicast: 1, 2 or 4.
    pub share_x: u32,
    /// Row tiles a cluster holds (z extent), sharing W's boxes: 1..=4, dividing `bn` into multiples of 8 rows.
    pub share_w: u32,
}

impl AccGemm {
    /// `bn` wide, split `splits` ways, no operand shared.
    pub const fn split(bn: u32, splits: u32) -> AccGemm {
        AccGemm { bn, splits, share_x: 1, share_w: 1 }
    }

    /// The cluster's CTA count.
    pub fn cluster_size(self) -> u32 {
        self.splits * self.share_x * self.share_w
    }

    /// The kernel's entry point in gemm_hopper.cu.
    pub fn function(self) -> Option<&'static str> {
        match self.bn {
            96 => Some("gemm_acc_hopper_n96"),
            128 => Some("gemm_acc_hopper_n128"),
            192 => Some("gemm_acc_hopper_n192"),
            256 => Some("gemm_acc_hopper_n256"),
            _ => None,
        }
    }

    /// Pipeline stages the kernel was built with (its `HG_ACC_KERNEL` line, `HG_ST<bn>`): `knobs().stages`.
    pub fn stages(self) -> u32 {
        let st = knobs().stages;
        match self.bn {
            96 => st[0],
            128 => st[1],
            192 => st[2],
            _ => st[3],
        }
    }

    /// Dynamic shared memory: the stages (x's 128 × 64 and W's bn × 64 bf16 tiles), 1024 bytes to align them for
    /// the 128-byte swizzle, and two 8-byte barriers a stage.
    pub fn smem_bytes(self) -> u32 {
        let st = self.stages();
        st * (TILE_ROWS as u32 * 64 * 2 + self.bn * 64 * 2) + 1024 + 16 * st
    }

    /// (splits, feature tiles, row tiles), the tiles padded to whole clusters (a padded tile reads zeros and
    /// writes nothing).
    pub fn grid(self, t: usize, n: usize) -> (u32, u32, u32) {
        let pad = |tiles: usize, by: u32| (tiles.div_ceil(by as usize) * by as usize) as u32;
        (self.splits, pad(n.div_ceil(self.bn as usize), self.share_x), pad(t.div_ceil(TILE_ROWS), self.share_w))
    }

    /// CTAs of a launch over (t, n).
    pub fn ctas(self, t: usize, n: usize) -> u32 {
        let (a, b, c) = self.grid(t, n);
        a * b * c
    }

    /// For the tuning lines: "own 128x192 s2", "own 128x128 s1 mx2", "own 128x192 s1 mx2w3".
    pub fn describe(self) -> String {
        let mut d = format!("own {TILE_ROWS}x{} s{}", self.bn, self.splits);
        if self.share_x > 1 || self.share_w > 1 {
            d.push_str(" m");
            if self.share_x > 1 {
                d.push_str(&format!("x{}", self.share_x));
            }
            if self.share_w > 1 {
                d.push_str(&format!("w{}", self.share_w));
            }
        }
        d
    }

    /// Whether this configuration can run (t, n, k) on these pointers; the error names what is wrong.
    pub fn check(self, t: usize, n: usize, k: usize, ptrs: [u64; 3]) -> Result<()> {
        let bad = |what: String| Err(KernelError::Invalid { op: "acc_gemm", what });
        if self.function().is_none() {
            return bad(format!("tile width {} (there are kernels for {WIDTHS:?})", self.bn));
        }
        if self.splits == 0 || self.splits > MAX_SPLITS {
            return bad(format!("{} splits (1..={MAX_SPLITS})", self.splits));
        }
        if ![1, 2, 4].contains(&self.share_x) {
            return bad(format!("x shared by {} feature tiles (1, 2 or 4)", self.share_x));
        }
        if self.share_w == 0
            || self.share_w > 4
            || !self.bn.is_multiple_of(self.share_w)
            || !(self.bn / self.share_w).is_multiple_of(8)
        {
            return bad(format!(
                "W shared by {} row tiles ({}-wide tiles split into multiples of 8 rows)",
                self.share_w, self.bn
            ));
        }
        if self.cluster_size() > MAX_SPLITS {
            return bad(format!("a cluster of {} CTAs (at most {MAX_SPLITS})", self.cluster_size()));
        }
        if t == 0 || n == 0 || k == 0 {
            return bad(format!("empty GEMM t {t} n {n} k {k}"));
        }
        if !k.is_multiple_of(8) {
            return bad(format!("k {k} is not a multiple of 8 (the TMA row stride must be 16-byte aligned)"));
        }
        let (_, gy, gz) = self.grid(t, n);
        if t > i32::MAX as usize || n > i32::MAX as usize || k > i32::MAX as usize || gy > 65535 {
            return bad(format!("t {t} n {n} k {k} out of the kernel's range"));
        }
        if gz > 65535 {
            return bad(format!("t {t}: too many row tiles"));
        }
        if let Some(p) = ptrs.iter().find(|&&p| p % 16 != 0) {
            return bad(format!("pointer {p:#x} is not 16-byte aligned"));
        }
        Ok(())
    }
}

/// Whether the kernel can run (t, n, k) on these pointers at all (every configuration shares these limits; the
/// split count only has to stay within the k-tiles, which `candidates` sees to).
pub fn supports(t: usize, n: usize, k: usize, ptrs: [u64; 3]) -> bool {
    AccGemm::split(WIDTHS[0], 1).check(t, n, k, ptrs).is_ok()
}

/// The operand-sharing shapes (share_x, share_w) the candidates try: none, x across 2 feature tiles (cuBLASLt's
/// 2 × 1 clusters), W across 2 or 3 row tiles, and both.
pub const SHARES: [(u32, u32); 6] = [(1, 1), (2, 1), (1, 2), (1, 3), (2, 2), (2, 3)];

/// The configurations worth timing for (t, n, k) on a card of `sms` SMs: for each width, the split counts whose
/// CTAs fit one wave and fill at least half of it (more splits than k-tiles are left out). Ordered by width, then
/// splits.
pub fn candidates(t: usize, n: usize, k: usize, sms: u32) -> Vec<AccGemm> {
    let kts = k.div_ceil(64) as u32;
    let mut out = Vec::new();
    for bn in WIDTHS {
        for (share_x, share_w) in SHARES {
            for splits in 1..=MAX_SPLITS.min(kts) {
                let g = AccGemm { bn, splits, share_x, share_w };
                if g.check(t, n, k, [0; 3]).is_err() {
                    continue;
                }
                // Sharing pays only where a cluster's tiles are mostly real ones: at most one padded tile a side
                // (375 rows: 3 row tiles shared by 2 → 4; 56 rows: 1 row tile is never shared).
                let (_, gy, gz) = g.grid(t, n);
                let (ny, nz) = (n.div_ceil(bn as usize) as u32, t.div_ceil(TILE_ROWS) as u32);
                if gy - ny > 1 || gz - nz > 1 || (share_w > 1 && nz < 2) || (share_x > 1 && ny < 2) {
                    continue;
                }
                let c = g.ctas(t, n);
                if c <= sms && 2 * c >= sms {
                    out.push(g);
                }
            }
        }
    }
    out
}

/// The kernel's compile-time knobs (gemm_hopper.cu's `HG_*` macros), for benchmark runs that try variants of one
/// binary: `CLEANGATE_ACC_GEMM_KNOBS="pf=16,pfx=1,st128=7"`. Unset, the defaults below; a knob that does not parse
/// is reported once on stderr and left at its default.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Knobs {
    /// `HG_PF`: how many k-tiles ahead of its shared-memory load the producer asks the L2 for W's next box
    /// (`cp.async.bulk.prefetch.tensor`); 0 = none. Only distances past the stage count add anything.
    pub prefetch: u32,
    /// `HG_PFX`: prefetch x's boxes as well as W's.
    pub prefetch_x: bool,
    /// `HG_ST96`, `HG_ST128`, `HG_ST192`, `HG_ST256`: pipeline stages of each width (each ≤ what fits 227 KB).
    pub stages: [u32; 4],
}

impl Default for Knobs {
    fn default() -> Knobs {
        Knobs { prefetch: 0, prefetch_x: false, stages: [8, 6, 5, 4] }
    }
}

impl Knobs {
    /// Parses "name=value,…" (names pf, pfx, st96, st128, st192, st256); errors name the bad item.
    pub fn parse(spec: &str) -> std::result::Result<Knobs, String> {
        let mut k = Knobs::default();
        for item in spec.split(',').map(str::trim).filter(|i| !i.is_empty()) {
            let (name, value) = item.split_once('=').ok_or(format!("{item:?} is not name=value"))?;
            let v: u32 = value.trim().parse().map_err(|_| format!("{item:?}: {value:?} is not a count"))?;
            let stage_limit = |bn: u32| (232_448 - 1024) / (16 + TILE_ROWS as u32 * 128 + bn * 128);
            match name.trim() {
                "pf" => k.prefetch = v,
                "pfx" => k.prefetch_x = v != 0,
                "st96" | "st128" | "st192" | "st256" => {
                    let (i, bn) = match name.trim() {
                        "st96" => (0, 96),
                        "st128" => (1, 128),
                        "st192" => (2, 192),
                        _ => (3, 256),
                    };
                    // The split-K partials (128 × bn f32) live in the stages, and shared memory caps them.
                    let min = (TILE_ROWS as u32 * bn * 4).div_ceil(TILE_ROWS as u32 * 128 + bn * 128);
                    if v < min.max(2) || v > stage_limit(bn) {
                        return Err(format!("{item:?}: width {bn} takes {}..={} stages", min.max(2), stage_limit(bn)));
                    }
                    k.stages[i] = v;
                }
                other => return Err(format!("unknown knob {other:?} (pf, pfx, st96, st128, st192, st256)")),
            }
        }
        Ok(k)
    }

    /// The `#define` lines gemm_hopper.cu is compiled with.
    pub fn defines(&self) -> String {
        format!(
            "#define HG_PF {}\n#define HG_PFX {}\n#define HG_ST96 {}\n#define HG_ST128 {}\n#define HG_ST192 {}\n#define HG_ST256 {}\n",
            self.prefetch,
            self.prefetch_x as u32,
            self.stages[0],
            self.stages[1],
            self.stages[2],
            self.stages[3]
        )
    }
}

/// This process's knobs (`CLEANGATE_ACC_GEMM_KNOBS`, read once).
pub fn knobs() -> Knobs {
    static K: std::sync::OnceLock<Knobs> = std::sync::OnceLock::new();
    *K.get_or_init(|| match std::env::var("CLEANGATE_ACC_GEMM_KNOBS") {
        Err(_) => Knobs::default(),
        Ok(spec) => Knobs::parse(&spec).unwrap_or_else(|e| {
            eprintln!("cleangate: CLEANGATE_ACC_GEMM_KNOBS ignored: {e}");
            Knobs::default()
        }),
    })
}

/// Queues `y (t, n) += x (t, k) · W (n, k)ᵀ` with configuration `g` on `s`.
///
/// # Safety
/// `x`, `w`, `y` must be device pointers of `s`'s context holding t·k, n·k and t·n bf16 elements, valid until
/// the kernel has run; `y` must not overlap `x` or `w`. `kernels` must have the sm_90a GEMM family loaded
/// (`Kernels::acc_gemm`).
#[allow(clippy::too_many_arguments)]
pub unsafe fn launch(
    kernels: &Kernels,
    s: &CudaStream,
    g: AccGemm,
    x: u64,
    w: u64,
    y: u64,
    t: usize,
    n: usize,
    k: usize,
) -> Result<()> {
    g.check(t, n, k, [x, w, y])?;
    let name = g.function().unwrap_or("gemm_acc_hopper_n192");
    let f = kernels.func(name)?;
    let smem = g.smem_bytes();
    let cuda = |during: &'static str| {
        move |e: cudarc::driver::DriverError| KernelError::Cuda { during, message: e.to_string() }
    };
    f.set_attribute(sys::CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, smem as i32)
        .map_err(cuda("cuFuncSetAttribute(max dynamic shared memory)"))?;
    // Each CTA loads its share of the boxes its cluster multicasts.
    let ta = tensor_map_2d(x, t, k, k, TILE_ROWS as u32 / g.share_x)?;
    let tb = tensor_map_2d(w, n, k, k, g.bn / g.share_w)?;
    let (t32, n32, k32, ld32) = (t as i32, n as i32, k as i32, n as i32);
    let yp = y;
    let mut args: [*mut c_void; 7] = [
        &ta as *const _ as *mut c_void,
        &tb as *const _ as *mut c_void,
        &yp as *const _ as *mut c_void,
        &t32 as *const _ as *mut c_void,
        &n32 as *const _ as *mut c_void,
        &k32 as *const _ as *mut c_void,
        &ld32 as *const _ as *mut c_void,
    ];
    let (gx, gy, gz) = g.grid(t, n);
    s.context().bind_to_thread().map_err(cuda("bind context"))?;
    // SAFETY: a zeroed attribute is a valid value of the C struct (id 0, an all-zero union); both fields are set.
    let mut attr: sys::CUlaunchAttribute = std::mem::zeroed();
    attr.id = sys::CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_CLUSTER_DIMENSION;
    attr.value.clusterDim.x = g.splits;
    attr.value.clusterDim.y = g.share_x;
    attr.value.clusterDim.z = g.share_w;
    let c = sys::CUlaunchConfig {
        gridDimX: gx,
        gridDimY: gy,
        gridDimZ: gz,
        blockDimX: 384,
        blockDimY: 1,
        blockDimZ: 1,
        sharedMemBytes: smem,
        hStream: s.cu_stream(),
        attrs: &mut attr,
        numAttrs: 1,
    };
    // SAFETY: the arguments match HG_ACC_KERNEL's parameters (two 128-byte tensor maps by value, y, t, n, k, ldy)
    // and live until the call returns (the driver copies them); the caller vouches for the pointers.
    sys::cuLaunchKernelEx(&c, f.cu_function(), args.as_mut_ptr(), std::ptr::null_mut())
        .result()
        .map_err(cuda("cuLaunchKernelEx(acc_gemm)"))
}

/// `CLEANGATE_OWN_GEMM=1` builds the kernel's family on sm_90 cards and lets the accumulating GEMMs' timing pick it
/// (`Blas::attach_own_gemm`); unset or anything else leaves it out (not even compiled). Off by default: on the H100
/// and H200 (session 27, s27c / s27d) every configuration was slower than cuBLASLt's pick at every decoder shape
/// (375-row o-projection 35.3 against 19.4–21.5 µs), so the tuning never chose it and the serves were unchanged.
pub fn wanted() -> bool {
    std::env::var("CLEANGATE_OWN_GEMM").is_ok_and(|v| v.trim() == "1")
}

#[cfg(test)]
mod tests {
    use super::{candidates, AccGemm, MAX_SPLITS};

    #[test]
    fn the_candidates_fill_one_wave_at_the_decoder_shapes() {
        // 375 rows, N 4096: 3 row tiles; 128 wide → 32 feature tiles (96 CTAs, split 1 only), 192 → 22 (66, so
        // split 2 → 132), 256 → 16 (48: split 2 → 96).
        let c = candidates(375, 4096, 4096, 132);
        assert!(c.contains(&AccGemm::split(192, 2)), "{c:?}");
        assert!(c.contains(&AccGemm::split(128, 1)), "{c:?}");
        assert!(c.iter().all(|g| g.ctas(375, 4096) <= 132 && 2 * g.ctas(375, 4096) >= 132), "{c:?}");
        // 56 rows: one row tile; 192 wide → 22 CTAs a split, so up to 6 splits.
        let c = candidates(56, 4096, 11008, 132);
        assert!(c.contains(&AccGemm::split(192, 6)), "{c:?}");
        assert!(!c.contains(&AccGemm::split(192, 2)), "{c:?}");
        // Never more splits than k-tiles or than a portable cluster.
        let c = candidates(1, 256, 128, 132);
        assert!(c.iter().all(|g| g.splits <= 2), "{c:?}");
        assert!(candidates(605, 4096, 11008, 132).iter().all(|g| g.splits <= MAX_SPLITS));
    }

    #[test]
    fn the_candidates_share_operands_only_over_real_tiles() {
        let c = candidates(375, 4096, 4096, 132);
        // x shared by two 128-wide feature tiles (96 CTAs); W by 3 row tiles of a 192-wide tile (66, 64 rows each);
        // W by 2 row tiles over 3 real and 1 padded (128 CTAs).
        for g in [
            AccGemm { bn: 128, splits: 1, share_x: 2, share_w: 1 },
            AccGemm { bn: 192, splits: 1, share_x: 1, share_w: 3 },
        ] {
            assert!(c.contains(&g), "{g:?} not in {c:?}");
        }
        assert!(c.contains(&AccGemm { bn: 128, splits: 1, share_x: 1, share_w: 2 }), "{c:?}");
        assert_eq!(AccGemm { bn: 128, splits: 1, share_x: 1, share_w: 2 }.grid(375, 4096), (1, 32, 4));
        // 128 rows / 3 is no whole number of 8-row groups; 56 rows (one row tile) shares no W.
        assert!(!c.iter().any(|g| g.bn == 128 && g.share_w == 3), "{c:?}");
        assert!(candidates(56, 4096, 11008, 132).iter().all(|g| g.share_w == 1));
        assert!(c.iter().all(|g| g.cluster_size() <= MAX_SPLITS));
        let e = AccGemm { bn: 128, splits: 1, share_x: 3, share_w: 1 }.check(1, 1, 8, [0; 3]).unwrap_err().to_string();
        assert!(e.contains("x shared by 3"), "{e}");
        let e = AccGemm { bn: 128, splits: 4, share_x: 2, share_w: 2 }.check(1, 1, 8, [0; 3]).unwrap_err().to_string();
        assert!(e.contains("cluster of 16"), "{e}");
    }

    #[test]
    fn bad_configurations_and_shapes_are_refused_by_name() {
        let g = AccGemm::split(192, 2);
        assert!(g.check(375, 4096, 4096, [0, 256, 512]).is_ok());
        let e = g.check(375, 4096, 4100, [0, 256, 512]).unwrap_err().to_string();
        assert!(e.contains("multiple of 8"), "{e}");
        let e = g.check(375, 4096, 4096, [0, 8, 512]).unwrap_err().to_string();
        assert!(e.contains("16-byte"), "{e}");
        let e = AccGemm::split(100, 1).check(1, 1, 8, [0; 3]).unwrap_err().to_string();
        assert!(e.contains("tile width 100"), "{e}");
        let e = AccGemm::split(128, 9).check(1, 1, 8, [0; 3]).unwrap_err().to_string();
        assert!(e.contains("9 splits"), "{e}");
        assert!(g.check(0, 4096, 4096, [0; 3]).is_err());
    }

    #[test]
    fn knobs_parse_and_refuse_by_name() {
        use super::Knobs;
        assert_eq!(Knobs::parse("").unwrap(), Knobs::default());
        let k = Knobs::parse("pf=16, pfx=1,st128=7").unwrap();
        assert_eq!((k.prefetch, k.prefetch_x, k.stages), (16, true, [8, 7, 5, 4]));
        assert!(k.defines().contains("#define HG_ST128 7\n") && k.defines().contains("#define HG_PF 16\n"));
        assert!(Knobs::parse("st128=8").unwrap_err().contains("2..=7"));
        assert!(Knobs::parse("st256=5").unwrap_err().contains("..=4"));
        assert!(Knobs::parse("st256=1").is_err());
        assert!(Knobs::parse("warp=2").unwrap_err().contains("unknown knob"));
        assert!(Knobs::parse("pf").unwrap_err().contains("name=value"));
        // Every stage count the parser accepts fits the block.
        for st in 2..=7 {
            let spec = format!("st128={st}");
            let k = Knobs::parse(&spec).unwrap();
            assert!(k.stages[1] * (128 * 128 * 2) + 1024 + 16 * k.stages[1] <= 232_448);
        }
    }

    #[test]
    fn the_shared_memory_fits_an_sm90_block() {
        for bn in super::WIDTHS {
            let g = AccGemm::split(bn, 1);
            // 227 KB opt-in per block on sm_90; the split-K partials (128 × bn f32) must fit the stages.
            assert!(g.smem_bytes() <= 232_448, "{bn}: {}", g.smem_bytes());
            assert!(128 * bn * 4 <= g.stages() * (128 * 64 * 2 + bn * 64 * 2), "{bn}");
        }
    }
}
