//! More cuBLASLt algorithms for one GEMM than the heuristic offers: split-K copies of its picks, and the
//! library's enumerated algorithms (`cublasLtMatmulAlgoGetIds`) over their tile sizes and split counts. Every one
//! is validated by `cublasLtMatmulAlgoCheck` for the plan's descriptor and layouts and must fit the workspace.
//!
//! Why: the decoder's o- and down-projections (N = 4096, K = 4096 / 11008, 145–605 rows) ran at ≈ 505 TFLOP/s on
//! the H100 where QKV and gate/up ran at ≈ 735 (session 22's profile), and none of the heuristic's own candidates
//! was faster timed alone. At 375 rows its 96 × 128 tile makes 128 CTAs, one wave, each walking all of K; at 145
//! rows 64 CTAs, half the SMs. Splitting K, or another tile, changes that count. Used by `Blas` for the
//! accumulating GEMMs (on unless `CLEANGATE_ACC_GEMM_SEARCH=0`); which candidate wins is measured, never assumed.
//! Found on the H100 (session 23): the down-projection at 349–426 rows split 2 ways (≈ 10–17 % faster alone);
//! no enumerated algorithm won anywhere, and the same search over QKV and gate/up found nothing at ≥ 349 rows.
//! Session 24 (s24a): every winner of 21 shapes was one of the heuristic's own 8 (its list holds split-K
//! candidates too). `Widening` chooses the list: the heuristic's alone, with cluster-shape copies (which the wide
//! search never varied; the default since session 26, where on the H100 the 1×1 copies of the heuristic's 2×1
//! picks won at 375 rows), or the wide search.

use std::ffi::c_void;
use std::mem::size_of;

use cudarc::cublaslt::sys;

use sys::cublasLtMatmulAlgoCapAttributes_t as Cap;
use sys::cublasLtMatmulAlgoConfigAttributes_t as Cfg;

/// Split counts tried on each base algorithm (1 is the algorithm as it is).
pub const SPLITS: [u32; 3] = [2, 3, 4];
/// Heuristic picks that get split-K copies.
const SPLIT_BASES: usize = 4;
/// At most this many candidates per plan in all (timing each costs ≈ 6 runs of the GEMM).
pub const MAX_CANDIDATES: usize = 160;

/// The descriptor and layouts a candidate is checked against: D = op(A)·B + β·C with C = D.
pub struct Problem {
    pub handle: sys::cublasLtHandle_t,
    pub desc: sys::cublasLtMatmulDesc_t,
    pub a: sys::cublasLtMatrixLayout_t,
    pub b: sys::cublasLtMatrixLayout_t,
    pub d: sys::cublasLtMatrixLayout_t,
    /// A/B element type and C/D element type.
    pub ab: sys::cudaDataType,
    pub cd: sys::cudaDataType,
    pub workspace_bytes: usize,
}

/// A configuration attribute of `algo` (-1 where cuBLASLt does not say). The attributes are u32 or u16
/// (the cluster and inner shape ids); the size the library reports decides which.
pub fn config(algo: &sys::cublasLtMatmulAlgo_t, attr: Cfg) -> i64 {
    let (mut v, mut written) = (0u64, 0usize);
    // SAFETY: `algo` is an initialised algorithm; the size query writes only `written`, and the read writes at
    // most the 8 bytes of `v` (little-endian: a u16 or u32 lands in its low bytes).
    unsafe {
        sys::cublasLtMatmulAlgoConfigGetAttribute(algo, attr, std::ptr::null_mut(), 0, &mut written);
        if written == 0 || written > size_of::<u64>() {
            return -1;
        }
        let st = sys::cublasLtMatmulAlgoConfigGetAttribute(
            algo,
            attr,
            &mut v as *mut u64 as *mut c_void,
            written,
            &mut written,
        );
        if st == sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS {
            v as i64
        } else {
            -1
        }
    }
}

/// (algorithm id, tile id, split count, cluster shape id) of `algo`, for reports.
pub fn describe(algo: &sys::cublasLtMatmulAlgo_t) -> (i64, i64, i64, i64) {
    (
        config(algo, Cfg::CUBLASLT_ALGO_CONFIG_ID),
        config(algo, Cfg::CUBLASLT_ALGO_CONFIG_TILE_ID),
        config(algo, Cfg::CUBLASLT_ALGO_CONFIG_SPLITK_NUM),
        config(algo, Cfg::CUBLASLT_ALGO_CONFIG_CLUSTER_SHAPE_ID),
    )
}

fn set_u32(algo: &mut sys::cublasLtMatmulAlgo_t, attr: Cfg, v: u32) -> bool {
    // SAFETY: `algo` is an initialised algorithm; the attributes written here are u32.
    unsafe {
        sys::cublasLtMatmulAlgoConfigSetAttribute(algo, attr, &v as *const u32 as *const c_void, size_of::<u32>())
            == sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS
    }
}

/// Sets a u16 attribute (the cluster shape id), or a u32 one where the library takes that size instead.
fn set_small(algo: &mut sys::cublasLtMatmulAlgo_t, attr: Cfg, v: u16) -> bool {
    // SAFETY: as `set_u32`; the library checks the size against the attribute's type and refuses a wrong one.
    let as_u16 = unsafe {
        sys::cublasLtMatmulAlgoConfigSetAttribute(algo, attr, &v as *const u16 as *const c_void, size_of::<u16>())
            == sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS
    };
    as_u16 || set_u32(algo, attr, v as u32)
}

/// Whether `algo` runs this problem within the workspace (cuBLASLt's own check).
fn accepted(p: &Problem, algo: &sys::cublasLtMatmulAlgo_t) -> bool {
    // SAFETY: the handle, descriptor and layouts are live (the plan owns them); result is written by the call.
    unsafe {
        let mut r: sys::cublasLtMatmulHeuristicResult_t = std::mem::zeroed();
        sys::cublasLtMatmulAlgoCheck(p.handle, p.desc, p.a, p.b, p.d, p.d, algo, &mut r)
            == sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS
            && r.state == sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS
            && r.workspaceSize <= p.workspace_bytes
    }
}

/// `algo` split `s` ways, the partial sums reduced in f32 in the workspace (the reduction applies α and β, so an
/// accumulating GEMM adds its C once).
fn split(algo: &sys::cublasLtMatmulAlgo_t, s: u32) -> Option<sys::cublasLtMatmulAlgo_t> {
    let mut a = *algo;
    let scheme = sys::cublasLtReductionScheme_t::CUBLASLT_REDUCTION_SCHEME_COMPUTE_TYPE as u32;
    (set_u32(&mut a, Cfg::CUBLASLT_ALGO_CONFIG_SPLITK_NUM, s)
        && set_u32(&mut a, Cfg::CUBLASLT_ALGO_CONFIG_REDUCTION_SCHEME, if s > 1 { scheme } else { 0 }))
    .then_some(a)
}

/// A u32 array capability of `algo` (empty where there is none).
fn cap_list(algo: &sys::cublasLtMatmulAlgo_t, attr: Cap) -> Vec<u32> {
    let mut written = 0usize;
    // SAFETY: a size query (null buffer, size 0) and then a read into a buffer of the size it reported.
    unsafe {
        if sys::cublasLtMatmulAlgoCapGetAttribute(algo, attr, std::ptr::null_mut(), 0, &mut written)
            != sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS
            || written == 0
        {
            return Vec::new();
        }
        let mut v = vec![0u32; written / size_of::<u32>()];
        let st = sys::cublasLtMatmulAlgoCapGetAttribute(
            algo,
            attr,
            v.as_mut_ptr() as *mut c_void,
            v.len() * size_of::<u32>(),
            &mut written,
        );
        if st == sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS {
            v
        } else {
            Vec::new()
        }
    }
}

fn cap_i32(algo: &sys::cublasLtMatmulAlgo_t, attr: Cap) -> i32 {
    let (mut v, mut written) = (0i32, 0usize);
    // SAFETY: the capabilities read here are i32 (cuBLASLt's documentation).
    unsafe {
        sys::cublasLtMatmulAlgoCapGetAttribute(
            algo,
            attr,
            &mut v as *mut i32 as *mut c_void,
            size_of::<i32>(),
            &mut written,
        );
    }
    v
}

/// The library's enumerated algorithms for the problem's types: per algorithm id each tile size it lists, with
/// the library's stage count (or, where it refuses that, the first stage count it accepts), unsplit and split
/// `SPLITS` ways where the algorithm supports split-K. At most `room` of them.
fn enumerated(p: &Problem, room: usize) -> Vec<sys::cublasLtMatmulAlgo_t> {
    let compute = sys::cublasComputeType_t::CUBLAS_COMPUTE_32F;
    let scale = sys::cudaDataType_t::CUDA_R_32F;
    let mut ids = [0i32; 128];
    let mut count = 0i32;
    // SAFETY: `ids` holds the 128 entries the call may write.
    let st = unsafe {
        sys::cublasLtMatmulAlgoGetIds(
            p.handle,
            compute,
            scale,
            p.ab,
            p.ab,
            p.cd,
            p.cd,
            128,
            ids.as_mut_ptr(),
            &mut count,
        )
    };
    if st != sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS {
        return Vec::new();
    }
    let mut out = Vec::new();
    for &id in &ids[..count.clamp(0, 128) as usize] {
        // SAFETY: algo is written by the call.
        let mut algo: sys::cublasLtMatmulAlgo_t = unsafe { std::mem::zeroed() };
        let st =
            unsafe { sys::cublasLtMatmulAlgoInit(p.handle, compute, scale, p.ab, p.ab, p.cd, p.cd, id, &mut algo) };
        if st != sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS {
            continue;
        }
        let mut tiles = cap_list(&algo, Cap::CUBLASLT_ALGO_CAP_TILE_IDS);
        if tiles.is_empty() {
            tiles.push(0); // CUBLASLT_MATMUL_TILE_UNDEFINED: the algorithm's own
        }
        let stages = cap_list(&algo, Cap::CUBLASLT_ALGO_CAP_STAGES_IDS);
        let splits_ok = cap_i32(&algo, Cap::CUBLASLT_ALGO_CAP_SPLITK_SUPPORT) != 0;
        for &tile in &tiles {
            let mut a = algo;
            if !set_u32(&mut a, Cfg::CUBLASLT_ALGO_CONFIG_TILE_ID, tile) {
                continue;
            }
            // Stage count 0 (undefined) lets the library choose; otherwise the first listed that it accepts.
            let staged = std::iter::once(0u32).chain(stages.iter().copied()).find_map(|s| {
                let mut b = a;
                (set_u32(&mut b, Cfg::CUBLASLT_ALGO_CONFIG_STAGES_ID, s) && accepted(p, &b)).then_some(b)
            });
            let Some(base) = staged else { continue };
            out.push(base);
            if splits_ok {
                out.extend(SPLITS.iter().filter_map(|&s| split(&base, s)).filter(|c| accepted(p, c)));
            }
            if out.len() >= room {
                out.truncate(room);
                return out;
            }
        }
    }
    out
}

/// Cluster shapes tried on each heuristic candidate (`cublasLtClusterShape_t`: 1×1, 2×1, 1×2, 4×1, 1×4, 2×2).
/// Why (session 25's bet): CTAs of a cluster that share a weight tile could load it once (TMA multicast). What the
/// H100 showed (session 26): the heuristic's picks are 2×1 / 1×2 clusters, and their 1×1 copies are the winners
/// (the 375-row o-projection 31.5 → 29.2 µs alone).
const CLUSTERS: [u16; 6] = [2, 3, 5, 4, 8, 6];
/// cuBLASLt's cluster shape id of a 1 × 1 cluster (`CUBLASLT_CLUSTER_SHAPE_1x1x1`).
const ONE_BY_ONE: u16 = 2;

/// Copies of the heuristic's candidates with each other cluster shape of `shapes` (ids) that cuBLASLt accepts for
/// this problem (an algorithm whose kernels take no cluster refuses them all).
fn clustered(p: &Problem, heuristic: &[sys::cublasLtMatmulAlgo_t], shapes: &[u16]) -> Vec<sys::cublasLtMatmulAlgo_t> {
    let mut out = Vec::new();
    for base in heuristic {
        let own = config(base, Cfg::CUBLASLT_ALGO_CONFIG_CLUSTER_SHAPE_ID);
        for &c in shapes.iter().filter(|&&c| c as i64 != own) {
            let mut a = *base;
            if set_small(&mut a, Cfg::CUBLASLT_ALGO_CONFIG_CLUSTER_SHAPE_ID, c) && accepted(p, &a) {
                out.push(a);
            }
        }
    }
    out
}

/// How far the accumulating GEMMs' candidate list goes past the heuristic's own (`CLEANGATE_ACC_GEMM_WIDE`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Widening {
    /// The heuristic's candidates alone (`0`): session 24 (s24a) found every winner of `All` among them.
    None,
    /// Plus their other cluster shapes (`cluster`, the default since session 26: on the H100 its 1×1 copies won at
    /// 375 rows, LLM stage −0.06 to −0.10 ms on the primary-only arms, warm-up 0.2 s against `all`'s 0.7).
    Clusters,
    /// Plus split-K copies and the enumerated algorithms (`1` or `all`: session 23's wide search).
    All,
    /// Plus their 1×1-cluster copies only (cluster shape id 2): the ViT branches' candidates under
    /// `CLEANGATE_VISION_GEMM_WIDE=1` (`blas::vision_widening`), for the in-graph vision search.
    Unclustered,
}

impl Widening {
    /// The switch's value → the widening; anything else is an error naming the values.
    pub fn parse(v: Option<&str>) -> Result<Widening, String> {
        match v.map(str::trim) {
            None | Some("") | Some("cluster") => Ok(Widening::Clusters),
            Some("1") | Some("all") => Ok(Widening::All),
            Some("0") | Some("none") => Ok(Widening::None),
            Some(o) => Err(format!("CLEANGATE_ACC_GEMM_WIDE={o}: expected 0 (none), cluster (the default) or 1 (all)")),
        }
    }
}

/// `heuristic` (its order kept, first), then with `Clusters` its cluster-shape copies, with `All` split-K copies
/// of its first picks and the enumerated algorithms; each accepted by cuBLASLt for this problem, without repeats,
/// at most `MAX_CANDIDATES` in all.
pub fn widen(p: &Problem, heuristic: &[sys::cublasLtMatmulAlgo_t], how: Widening) -> Vec<sys::cublasLtMatmulAlgo_t> {
    let mut out: Vec<sys::cublasLtMatmulAlgo_t> = heuristic.to_vec();
    let push = |out: &mut Vec<sys::cublasLtMatmulAlgo_t>, a: sys::cublasLtMatmulAlgo_t| {
        if out.len() < MAX_CANDIDATES && !out.contains(&a) {
            out.push(a);
        }
    };
    match how {
        Widening::None => {}
        Widening::Clusters | Widening::Unclustered => {
            let shapes: &[u16] = if how == Widening::Clusters { &CLUSTERS } else { &[ONE_BY_ONE] };
            for c in clustered(p, heuristic, shapes) {
                push(&mut out, c);
            }
        }
        Widening::All => {
            for base in heuristic.iter().take(SPLIT_BASES) {
                for &s in &SPLITS {
                    if let Some(c) = split(base, s).filter(|c| accepted(p, c)) {
                        push(&mut out, c);
                    }
                }
            }
            let room = MAX_CANDIDATES.saturating_sub(out.len());
            for c in enumerated(p, room) {
                push(&mut out, c);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::Widening;

    #[test]
    fn the_widening_switch_takes_its_three_values_and_names_them_otherwise() {
        assert_eq!(Widening::parse(None), Ok(Widening::Clusters));
        assert_eq!(Widening::parse(Some("cluster")), Ok(Widening::Clusters));
        assert_eq!(Widening::parse(Some("0")), Ok(Widening::None));
        assert_eq!(Widening::parse(Some("all")), Ok(Widening::All));
        assert_eq!(Widening::parse(Some("1")), Ok(Widening::All));
        let e = Widening::parse(Some("wide")).unwrap_err();
        assert!(e.contains("CLEANGATE_ACC_GEMM_WIDE=wide") && e.contains("cluster"), "{e}");
    }
}
