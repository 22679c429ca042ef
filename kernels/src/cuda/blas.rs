//! cuBLASLt GEMMs for the linear layer `y = x·Wᵀ (+ bias)` in row-major, through cudarc's result layer.
//!
//! Row-major recipe (cuBLASLt is column-major): a row-major (t, k) x is a column-major (k, t) matrix, and a
//! row-major (n, k) W is a column-major (k, n) matrix. So y (t, n) row-major = column-major (n, t)
//! D = op(A)·B with A = W (k × n, ld k, transposed), B = x (k × t, ld k), D = y (n × t, ld n), m = n.
//! The bias (n) is a per-row vector of D: `CUBLASLT_EPILOGUE_BIAS`.
//!
//! Types (`GemmTypes`): bf16 × bf16 → bf16, bf16 × bf16 → f32, and f32 × f32 → f32 in true f32
//! (`CUBLAS_COMPUTE_32F`, no TF32). Accumulation and alpha/beta are f32 throughout. The bias has D's type.
//!
//! Per shape (types, t, k, n, epilogue, pointer alignments) the matmul descriptor, the three layouts and the
//! algorithm are cached, so an eager call costs one attribute write (the bias pointer) and the launch.
//! Algorithm choice: the heuristic's first pick, unless `CLEANGATE_GEMM_TUNE=1` (or the output is at most
//! `ALWAYS_TUNE_N` wide): then its top `TUNE_CANDIDATES` are timed once on the call's x and W (on a private
//! tuning stream, after the handle's stream has drained; each candidate 1 + `TUNE_REPS` runs, each timed alone
//! between CUDA events after an L2 flush, writing a scratch output), and the fastest is kept if it beats the
//! first pick by `TUNE_MARGIN` and its product matches the first pick's. The accumulating GEMMs (the decoder's o-
//! and down-projections) are always timed that way, over a wider set (`gemm_candidates`: split-K copies and the
//! enumerated algorithms), unless `CLEANGATE_ACC_GEMM_SEARCH=0` (`wide_search_default`). Never during a stream
//! capture (the captured forwards run one eager pass before capturing, which tunes every shape).
//! `CLEANGATE_GEMM_TUNE` is off by default: on the H100 (session 2) tuning with back-to-back runs (weights hot in
//! L2, which the real forward never has) made the dense serve 0.3 ms slower than the heuristic's picks; the L2
//! flush fixed the ranking, but the other GEMMs' picks still gained nothing (session 22). The workspace (32 MiB
//! on sm_90+, else 4 MiB) belongs to the handle, which belongs to one stream:
//! cuBLASLt never allocates during a call, so a captured graph stays valid.
//!
//! The GELU epilogue is cuBLASLt's GELU, which is the tanh approximation (SigLIP's `gelu_pytorch_tanh`),
//! not the exact-erf GELU of `activation::gelu_inplace`: use `Epilogue::BiasGeluTanh` where the model asks
//! for the tanh form, or where the output is bf16 and the difference (at most 4.7e-4 absolute, 1–2e-4 relative
//! L2 over a tensor) is a tenth of its rounding (the bf16 embedding graph: service `gpu_vision::fused_gelu`). `cuda_check` compares it against both.

use std::collections::HashMap;
use std::ffi::c_void;
use std::mem::size_of;
use std::sync::Arc;

use cudarc::cublaslt::result as lt;
use cudarc::cublaslt::sys;
use cudarc::driver::{CudaSlice, CudaStream, DevicePtr};
use parking_lot::Mutex;

use super::acc_gemm::{self, AccGemm};
use super::{gemm_candidates, Kernels};
use crate::error::{KernelError, Result};

/// The fused epilogue applied to D.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Epilogue {
    None,
    /// `+ y` (beta = 1, C = D = y, in place): the residual add of a decoder layer in the GEMM that produces
    /// its summand, so the next norm reads one tensor instead of two. One rounding (f32 sum → D) instead of
    /// the two of a separate GEMM and add. Tuned like the others (`CLEANGATE_GEMM_TUNE`, or the wide search
    /// `CLEANGATE_ACC_GEMM_SEARCH`): the timing runs write a scratch output, never y.
    Accumulate,
    /// `+ bias[n]`
    Bias,
    /// `gelu_tanh(D + bias[n])`
    BiasGeluTanh,
    /// `gelu_tanh(D)`
    GeluTanh,
}

impl Epilogue {
    pub fn has_bias(self) -> bool {
        matches!(self, Epilogue::Bias | Epilogue::BiasGeluTanh)
    }
    /// beta of D = alpha·op(A)·B + beta·C (C = D).
    fn beta(self) -> f32 {
        if self == Epilogue::Accumulate {
            1.0
        } else {
            0.0
        }
    }
    fn raw(self) -> sys::cublasLtEpilogue_t {
        match self {
            Epilogue::None | Epilogue::Accumulate => sys::cublasLtEpilogue_t::CUBLASLT_EPILOGUE_DEFAULT,
            Epilogue::Bias => sys::cublasLtEpilogue_t::CUBLASLT_EPILOGUE_BIAS,
            Epilogue::BiasGeluTanh => sys::cublasLtEpilogue_t::CUBLASLT_EPILOGUE_GELU_BIAS,
            Epilogue::GeluTanh => sys::cublasLtEpilogue_t::CUBLASLT_EPILOGUE_GELU,
        }
    }
}

/// (A = W, B = x) element type → (D = y, bias) element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GemmTypes {
    /// bf16 × bf16 → bf16 (the serve path).
    Bf16,
    /// bf16 × bf16 → f32 (logits, the action head, or f32 activations against bf16 weights).
    Bf16ToF32,
    /// f32 × f32 → f32, no TF32 (`--dtype f32`).
    F32,
}

impl GemmTypes {
    fn ab(self) -> sys::cudaDataType {
        match self {
            GemmTypes::Bf16 | GemmTypes::Bf16ToF32 => sys::cudaDataType_t::CUDA_R_16BF,
            GemmTypes::F32 => sys::cudaDataType_t::CUDA_R_32F,
        }
    }
    fn d(self) -> sys::cudaDataType {
        match self {
            GemmTypes::Bf16 => sys::cudaDataType_t::CUDA_R_16BF,
            GemmTypes::Bf16ToF32 | GemmTypes::F32 => sys::cudaDataType_t::CUDA_R_32F,
        }
    }
    /// Bytes of one A/B element and one D element.
    pub fn sizes(self) -> (usize, usize) {
        match self {
            GemmTypes::Bf16 => (2, 2),
            GemmTypes::Bf16ToF32 => (2, 4),
            GemmTypes::F32 => (4, 4),
        }
    }
}

/// The shape of one linear layer call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct GemmShape {
    /// Rows of x (tokens).
    pub t: usize,
    /// Inner dimension (x columns, W columns).
    pub k: usize,
    /// Output features (W rows, y columns).
    pub n: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct PlanKey {
    types: GemmTypes,
    shape: GemmShape,
    epilogue: Epilogue,
    /// min(256, alignment) of the x, W, y and bias pointers: the heuristic's algorithm assumes them.
    align: [u32; 4],
    /// `CUBLASLT_MATMUL_DESC_SM_COUNT_TARGET` (0: the device's SM count): the SMs the heuristic chooses the
    /// algorithm (tile, split) for, for a GEMM that shares the GPU with another stream's work.
    sm_target: u32,
    batch: GemmBatch,
}

impl PlanKey {
    /// Whether this plan is one of (types, shape, epilogue, batch count), whatever its alignments and SM target.
    fn is(&self, types: GemmTypes, shape: GemmShape, epilogue: Epilogue, batch: u32) -> bool {
        self.types == types && self.shape == shape && self.epilogue == epilogue && self.batch.count == batch
    }
}

/// A strided batch of same-shape GEMMs in one cuBLASLt call: problem i reads x + i·x, W + i·w and bias + i·bias
/// and writes y + i·y (strides in elements). `count` 1 is the plain GEMM (strides ignored). What two models'
/// same-position layers become once their widths are padded to one shape: the two ViT backbones of the
/// embedding graph in `gpu_vit_pair` (an A/B switch: on the H200 the batch of two cost what the two GEMMs cost
/// back to back, so it lost to the forked branches; benches/RESULTS.md, session 15).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct GemmBatch {
    pub count: u32,
    pub x: u64,
    pub w: u64,
    pub y: u64,
    pub bias: u64,
}

impl GemmBatch {
    pub const ONE: GemmBatch = GemmBatch { count: 1, x: 0, w: 0, y: 0, bias: 0 };
}

/// Algorithms the heuristic is asked for (and timed) per shape. Asking for 32 instead of 8 changed nothing
/// measurable: on the H100 (session 5) cuBLASLt returned at most 8 for every OFT shape.
const TUNE_CANDIDATES: usize = 32;
/// Output widths up to this are always tuned (a few microseconds, once per shape): the heuristic's pick for the
/// action head's last layer (8 × 4096 → 7) took 0.0513 ms on the H100 where its sixth candidate took 0.0110
/// (session 5), and nothing that narrow is large enough for the timing to cost anything.
const ALWAYS_TUNE_N: usize = 16;
/// Timed runs per candidate (after one warm-up run).
const TUNE_REPS: usize = 5;

/// Cached descriptor, layouts and algorithm for one `PlanKey`.
struct Plan {
    desc: sys::cublasLtMatmulDesc_t,
    a: sys::cublasLtMatrixLayout_t,
    b: sys::cublasLtMatrixLayout_t,
    d: sys::cublasLtMatrixLayout_t,
    algo: sys::cublasLtMatmulAlgo_t,
    /// The heuristic's candidates (best first); `algo` is one of them.
    candidates: Vec<sys::cublasLtMatmulAlgo_t>,
    /// How many of `candidates` (the first ones) are the heuristic's own; the rest `gemm_candidates::widen` added.
    heuristic_count: usize,
    /// Whether the candidates were timed (or there was nothing to choose).
    tuned: bool,
    /// The rank of `algo` in `candidates` (0: the heuristic's first pick).
    pick: usize,
    /// (mean ms alone, rank) of every candidate the L2-flushed timing ran, fastest first (empty where the shape
    /// was not timed): where `finalists` starts from.
    alone: Vec<(f32, usize)>,
    /// Our own kernel instead of cuBLASLt (`acc_gemm`), where the timing found one of its configurations faster
    /// than the fastest cuBLASLt candidate by `TUNE_MARGIN`, with the same product within `PICK_TOLERANCE`.
    own: Option<AccGemm>,
}

impl Drop for Plan {
    fn drop(&mut self) {
        // SAFETY: each handle was created once by `Plan::new` and is destroyed once here.
        unsafe {
            let _ = lt::destroy_matrix_layout(self.a);
            let _ = lt::destroy_matrix_layout(self.b);
            let _ = lt::destroy_matrix_layout(self.d);
            let _ = lt::destroy_matmul_desc(self.desc);
        }
    }
}

fn blas_err(during: &'static str) -> impl Fn(lt::CublasError) -> KernelError {
    move |e| KernelError::Cuda { during, message: format!("{e:?}") }
}

/// A D buffer's little-endian bytes (bf16 or f32, as `types` says) as f32.
fn decode(bytes: &[u8], types: GemmTypes) -> Vec<f32> {
    match types.sizes().1 {
        2 => bytes.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        _ => bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
    }
}

/// ‖got − want‖₂ / ‖want‖₂ (NaN where either holds a NaN; 0 where they are equal).
fn rel_l2(got: &[f32], want: &[f32]) -> f32 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (&g, &w) in got.iter().zip(want) {
        num += ((g - w) as f64).powi(2);
        den += (w as f64).powi(2);
    }
    if num == 0.0 {
        return 0.0;
    }
    (num.sqrt() / den.sqrt()) as f32
}

fn align_of(ptr: u64) -> u32 {
    if ptr == 0 {
        256
    } else {
        (1u64 << ptr.trailing_zeros().min(8)) as u32
    }
}

/// What the timing of one shape's candidates found (`tune_records`): the heuristic's first pick against the
/// fastest, each the mean of `TUNE_REPS` L2-flushed runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TuneRecord {
    pub types: GemmTypes,
    pub shape: GemmShape,
    pub epilogue: Epilogue,
    /// Candidates timed (the heuristic's, up to `TUNE_CANDIDATES`).
    pub candidates: usize,
    /// How many of them are the heuristic's own (the first ones; the rest the wide search added). A `best_rank`
    /// below this is one of the heuristic's own candidates.
    pub heuristic_candidates: usize,
    pub heuristic_ms: f32,
    pub best_ms: f32,
    /// The chosen candidate's rank in the candidate list (0: the heuristic's first pick; beyond the heuristic's
    /// own candidates with the wide search, `gemm_candidates::widen`).
    pub best_rank: usize,
    /// (cuBLASLt algorithm id, tile id, split-K count, cluster shape id) of the chosen candidate.
    pub best_algo: (i64, i64, i64, i64),
    /// Our kernel's configurations timed for this shape (`acc_gemm::candidates`; accumulating bf16 GEMMs on an
    /// sm_90 card with the kernel loaded), and the fastest of them (µs) with its configuration.
    pub own_candidates: usize,
    pub own_best: Option<(f32, AccGemm)>,
    /// Whether the shape runs our kernel (`own_best`, faster than `best_ms` by `TUNE_MARGIN`, same product).
    pub own_chosen: bool,
    /// Normwise relative difference of the fastest candidate's product from the heuristic's first pick's, on the
    /// same inputs (0 where the first pick is the fastest). Above `PICK_TOLERANCE` the first pick is kept.
    pub pick_diff: f32,
    /// Finalists timed in a graph (`graph_finalists_default`; 0 where there was no second stage), the alone-timed
    /// pick's and the chosen one's ms a launch there, and the chosen one's rank before that stage.
    pub graph_finalists: usize,
    pub graph_ms: Option<(f32, f32)>,
    pub alone_rank: usize,
}

/// A faster candidate replaces the heuristic's first pick only if its product is this close to it (normwise
/// relative): another summation order (split-K, other tiles) moves a bf16 product by ≈ 1e-3; a candidate that
/// cuBLASLt accepts but computes wrongly would not be caught by timing.
const PICK_TOLERANCE: f32 = 1e-2;

/// A candidate replaces the heuristic's first pick only if it is this much faster (fraction of the first pick's
/// time). Timing one GEMM alone has ≈ 1 % noise, and a pick that wins by less alone did not win in the graph: at
/// 145 rows the wide search's split-K down-projection won by 0.4 % alone, and both views' decoder stage came out
/// 0.0–0.1 ms slower (s23a / s23b).
const TUNE_MARGIN: f32 = 0.02;

/// Every tuning so far, in the order it happened (all handles of the process).
static TUNE_LOG: Mutex<Vec<TuneRecord>> = Mutex::new(Vec::new());

/// The tuning records of this process (empty unless `CLEANGATE_GEMM_TUNE=1`).
pub fn tune_records() -> Vec<TuneRecord> {
    TUNE_LOG.lock().clone()
}

/// `CLEANGATE_GEMM_TUNE=1` turns the per-shape algorithm timing on (read once).
pub fn tuning_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| crate::env_switch::env_switch("CLEANGATE_GEMM_TUNE", false))
}

/// The wide search of the accumulating GEMMs (`Epilogue::Accumulate`: the decoder's o- and down-projections),
/// on by default; `CLEANGATE_ACC_GEMM_SEARCH=0` turns it off (read once). Each such shape gets the wide candidate
/// set (`gemm_candidates::widen`) and is timed like `CLEANGATE_GEMM_TUNE`'s shapes, on a scratch output so that
/// nothing is added into the residual stream; ≈ 0.15 s a shape on the H100, at the shape's first eager pass.
/// Measured on the H100 (session 23, s23a / s23b, search on / off in one call): the down-projection at 375 rows
/// 74.6 → 61.7 µs alone (split 2 ways), decoder stage −0.17 to −0.23 ms on the primary-only sparse serves, vc+refresh
/// in rollout −0.24 / −0.26 ms; dense and both views unchanged within noise.
pub fn wide_search_default() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| crate::env_switch::env_switch("CLEANGATE_ACC_GEMM_SEARCH", true))
}

/// `CLEANGATE_ACC_GEMM_GRAPH=1`: the accumulating GEMMs' finalists are timed again, each as a CUDA graph of
/// back-to-back launches over rotated copies of W, and the graph-fastest is kept (`Blas::tune`'s second stage; read
/// once). With `CLEANGATE_GEMM_TUNE=1` as well, every other timed GEMM whose W is that large gets the stage too. Off by
/// default: measured in session 29 (H100, s28d, on / off alternated twice) it moved no arm's LLM stage beyond ±0.05 ms.
/// Why it was built (H100, session 28, the sweeps' tuning lines): at 375 rows the
/// down-projection's unsplit tile-28 candidate and its split-2 tile-32 one time within 1 % alone (0.0601 / 0.0605
/// ms), so the pick flips between processes; the processes that picked the unsplit one ran delete primary's LLM
/// stage at 8.49–8.62 ms, the split-2 ones at 8.31–8.42.
pub fn graph_finalists_default() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| crate::env_switch::env_switch("CLEANGATE_ACC_GEMM_GRAPH", false))
}

/// `CLEANGATE_VISION_GEMM_WIDE=1` (an A/B switch, session 32; read once): the untimed GEMMs of at least
/// `VISION_WIDE_ROWS` rows with a bias or GELU epilogue (the ViT branches' and the projector's) get the 1×1-cluster
/// copies of the heuristic's candidates as well (`gemm_candidates::Widening::Unclustered`). Their pick stays the
/// heuristic's first; the in-graph vision search (`OftPolicy::tune_vision_gemms`, on by default) times the others.
/// Why: the heuristic's ViT picks are 2×1 to 2×4 clusters (session 22's profile), and a cluster's CTAs must be
/// co-scheduled in one GPC while the other backbone's kernels hold SMs; the decoder's 1×1 copies won alone
/// (session 26).
pub fn vision_widening(epilogue: Epilogue, shape: GemmShape) -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let on = *ON.get_or_init(|| crate::env_switch::env_switch("CLEANGATE_VISION_GEMM_WIDE", false));
    on && shape.t >= VISION_WIDE_ROWS
        && matches!(epilogue, Epilogue::Bias | Epilogue::BiasGeluTanh | Epilogue::GeluTanh)
}
/// The ViTs' GEMMs have 2 views × 256–261 rows; the head's (8 rows) and the proprio MLP's (1) stay as they are.
const VISION_WIDE_ROWS: usize = 256;

/// Finalists: the alone-timed candidates within this fraction of the fastest, at most `GRAPH_FINALISTS` of them.
const GRAPH_WINDOW: f32 = 0.05;
const GRAPH_FINALISTS: usize = 4;
/// Launches a finalist's graph holds (W rotated over copies that overflow the L2), and timed replays of it.
const GRAPH_LAUNCHES: usize = 8;
const GRAPH_REPLAYS: usize = 9;
/// A finalist replaces the alone-timed pick only if its graph runs this much faster (fraction).
const GRAPH_MARGIN: f32 = 0.01;

/// How far the accumulating GEMMs' timing widens the heuristic's candidates (`gemm_candidates::Widening`):
/// `CLEANGATE_ACC_GEMM_WIDE` = `0` the heuristic's own (8 on the H100), `cluster` (the default) with their other
/// cluster shapes, `1` / `all` with split-K copies and the enumerated algorithms (read once; a bad value is reported
/// on stderr and the default kept). H100 (sessions 24 and 26): every winner under `all` was among the heuristic's 8,
/// and `0` gave the same LLM stage; `cluster`'s 1×1 copies won at 375 rows (o-projection 31.5 → 29.2 µs), the
/// primary-only arms' LLM stage −0.06 to −0.10 ms, and the dense warm-up took 0.2 s against `all`'s 0.7.
pub fn widening_default() -> gemm_candidates::Widening {
    static HOW: std::sync::OnceLock<gemm_candidates::Widening> = std::sync::OnceLock::new();
    *HOW.get_or_init(|| {
        let v = std::env::var("CLEANGATE_ACC_GEMM_WIDE").ok();
        gemm_candidates::Widening::parse(v.as_deref()).unwrap_or_else(|e| {
            eprintln!("cleangate: {e}; using the default (cluster)");
            gemm_candidates::Widening::Clusters
        })
    })
}

impl Plan {
    /// # Safety
    /// `handle` must be a live cuBLASLt handle.
    /// `widening`: how far `gemm_candidates::widen` widens the heuristic's candidates (None: the heuristic's own).
    unsafe fn new(
        handle: sys::cublasLtHandle_t,
        key: &PlanKey,
        workspace_bytes: usize,
        widening: Option<gemm_candidates::Widening>,
    ) -> Result<Plan> {
        let GemmShape { t, k, n } = key.shape;
        let (t, k, n) = (t as u64, k as u64, n as u64);
        let desc =
            lt::create_matmul_desc(sys::cublasComputeType_t::CUBLAS_COMPUTE_32F, sys::cudaDataType_t::CUDA_R_32F)
                .map_err(blas_err("cublasLtMatmulDescCreate"))?;
        // Build the plan progressively so Drop cleans up whatever was created if a later step fails.
        let mut plan = Plan {
            desc,
            a: std::ptr::null_mut(),
            b: std::ptr::null_mut(),
            d: std::ptr::null_mut(),
            algo: sys::cublasLtMatmulAlgo_t { data: [0; 8] },
            candidates: Vec::new(),
            heuristic_count: 0,
            tuned: false,
            pick: 0,
            alone: Vec::new(),
            own: None,
        };
        let set = |attr: sys::cublasLtMatmulDescAttributes_t, v: *const c_void, sz: usize| {
            lt::set_matmul_desc_attribute(desc, attr, v, sz).map_err(blas_err("cublasLtMatmulDescSetAttribute"))
        };
        let op_t = cudarc::cublas::sys::cublasOperation_t::CUBLAS_OP_T;
        let op_n = cudarc::cublas::sys::cublasOperation_t::CUBLAS_OP_N;
        set(
            sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_TRANSA,
            &op_t as *const _ as *const c_void,
            size_of::<cudarc::cublas::sys::cublasOperation_t>(),
        )?;
        set(
            sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_TRANSB,
            &op_n as *const _ as *const c_void,
            size_of::<cudarc::cublas::sys::cublasOperation_t>(),
        )?;
        let epi = key.epilogue.raw();
        set(
            sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_EPILOGUE,
            &epi as *const _ as *const c_void,
            size_of::<sys::cublasLtEpilogue_t>(),
        )?;
        if key.sm_target > 0 {
            let sms = key.sm_target as i32;
            set(
                sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_SM_COUNT_TARGET,
                &sms as *const i32 as *const c_void,
                size_of::<i32>(),
            )?;
        }
        plan.a =
            lt::create_matrix_layout(key.types.ab(), k, n, k as i64).map_err(blas_err("cublasLtMatrixLayoutCreate"))?;
        plan.b =
            lt::create_matrix_layout(key.types.ab(), k, t, k as i64).map_err(blas_err("cublasLtMatrixLayoutCreate"))?;
        plan.d =
            lt::create_matrix_layout(key.types.d(), n, t, n as i64).map_err(blas_err("cublasLtMatrixLayoutCreate"))?;
        let b = key.batch;
        if b.count > 1 {
            let count = b.count as i32;
            for (layout, stride) in [(plan.a, b.w), (plan.b, b.x), (plan.d, b.y)] {
                let stride = stride as i64;
                lt::set_matrix_layout_attribute(
                    layout,
                    sys::cublasLtMatrixLayoutAttribute_t::CUBLASLT_MATRIX_LAYOUT_BATCH_COUNT,
                    &count as *const i32 as *const c_void,
                    size_of::<i32>(),
                )
                .map_err(blas_err("cublasLtMatrixLayoutSetAttribute(batch count)"))?;
                lt::set_matrix_layout_attribute(
                    layout,
                    sys::cublasLtMatrixLayoutAttribute_t::CUBLASLT_MATRIX_LAYOUT_STRIDED_BATCH_OFFSET,
                    &stride as *const i64 as *const c_void,
                    size_of::<i64>(),
                )
                .map_err(blas_err("cublasLtMatrixLayoutSetAttribute(batch stride)"))?;
            }
            if key.epilogue.has_bias() {
                let stride = b.bias as i64;
                set(
                    sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_BIAS_BATCH_STRIDE,
                    &stride as *const i64 as *const c_void,
                    size_of::<i64>(),
                )?;
            }
        }

        let pref = lt::create_matmul_pref().map_err(blas_err("cublasLtMatmulPreferenceCreate"))?;
        let heur = (|| {
            let setp = |attr: sys::cublasLtMatmulPreferenceAttributes_t, v: *const c_void, sz: usize| {
                lt::set_matmul_pref_attribute(pref, attr, v, sz)
                    .map_err(blas_err("cublasLtMatmulPreferenceSetAttribute"))
            };
            let ws = workspace_bytes as u64;
            setp(
                sys::cublasLtMatmulPreferenceAttributes_t::CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES,
                &ws as *const _ as *const c_void,
                size_of::<u64>(),
            )?;
            let attrs = [
                sys::cublasLtMatmulPreferenceAttributes_t::CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_B_BYTES, // x
                sys::cublasLtMatmulPreferenceAttributes_t::CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_A_BYTES, // W
                sys::cublasLtMatmulPreferenceAttributes_t::CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_D_BYTES, // y
            ];
            for (attr, &al) in attrs.iter().zip(&key.align[..3]) {
                setp(*attr, &al as *const u32 as *const c_void, size_of::<u32>())?;
            }
            setp(
                sys::cublasLtMatmulPreferenceAttributes_t::CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_C_BYTES,
                &key.align[2] as *const u32 as *const c_void,
                size_of::<u32>(),
            )?;
            let mut results: [sys::cublasLtMatmulHeuristicResult_t; TUNE_CANDIDATES] = std::mem::zeroed();
            let mut count = 0i32;
            sys::cublasLtMatmulAlgoGetHeuristic(
                handle,
                desc,
                plan.a,
                plan.b,
                plan.d,
                plan.d,
                pref,
                TUNE_CANDIDATES as i32,
                results.as_mut_ptr(),
                &mut count,
            )
            .result()
            .map_err(blas_err("cublasLtMatmulAlgoGetHeuristic"))?;
            let ok: Vec<sys::cublasLtMatmulAlgo_t> = results[..count.clamp(0, TUNE_CANDIDATES as i32) as usize]
                .iter()
                .filter(|r| r.state == sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS && r.workspaceSize <= workspace_bytes)
                .map(|r| r.algo)
                .collect();
            if ok.is_empty() {
                return Err(KernelError::Cuda {
                    during: "cublasLtMatmulAlgoGetHeuristic",
                    message: format!("no algorithm for {:?}", key.shape),
                });
            }
            Ok(ok)
        })();
        let _ = lt::destroy_matmul_pref(pref);
        plan.candidates = heur?;
        plan.heuristic_count = plan.candidates.len();
        if let Some(how) = widening.filter(|&h| h != gemm_candidates::Widening::None) {
            let problem = gemm_candidates::Problem {
                handle,
                desc: plan.desc,
                a: plan.a,
                b: plan.b,
                d: plan.d,
                ab: key.types.ab(),
                cd: key.types.d(),
                workspace_bytes,
            };
            plan.candidates = gemm_candidates::widen(&problem, &plan.candidates, how);
        }
        plan.algo = plan.candidates[0];
        plan.tuned = plan.candidates.len() < 2;
        Ok(plan)
    }
}

/// What `Blas::tune` chose for a plan: the algorithm and its rank, our kernel's configuration where it won, and
/// the alone timings (fastest first) `Blas::finalists` reads.
struct Tuned {
    algo: sys::cublasLtMatmulAlgo_t,
    rank: usize,
    own: Option<AccGemm>,
    alone: Vec<(f32, usize)>,
}

/// `Blas::finalists`' choice: `pick`, then the ranks of `alone` ((ms, rank), fastest first) within `window` (a
/// fraction) of the fastest, or with no timing (`alone` empty) ranks 0..`untimed` in order; `pick` once, at most
/// `max` ranks in all.
fn finalist_ranks(pick: usize, alone: &[(f32, usize)], untimed: usize, window: f32, max: usize) -> Vec<usize> {
    let mut out = vec![pick];
    let others: Vec<usize> = match alone.first() {
        Some(&(fastest, _)) => alone.iter().filter(|a| a.0 <= fastest * (1.0 + window)).map(|a| a.1).collect(),
        None => (0..untimed).collect(),
    };
    out.extend(others.into_iter().filter(|&r| r != pick));
    out.truncate(max.max(1));
    out
}

struct Inner {
    handle: sys::cublasLtHandle_t,
    plans: HashMap<PlanKey, Plan>,
}

// SAFETY: the raw cuBLASLt handles are only used while holding the Mutex around `Inner`.
unsafe impl Send for Inner {}

impl Drop for Inner {
    fn drop(&mut self) {
        self.plans.clear();
        // SAFETY: created once in Blas::new, destroyed once here after its plans.
        unsafe {
            let _ = lt::destroy_handle(self.handle);
        }
    }
}

/// A cuBLASLt handle bound to one stream, its workspace, and the per-shape plan cache.
pub struct Blas {
    stream: Arc<CudaStream>,
    /// Where candidate algorithms are timed (never captured).
    tune_stream: Arc<CudaStream>,
    workspace: CudaSlice<u8>,
    /// Twice the L2 size, zeroed before each timed tuning run (allocated on the first tuning).
    flush: Mutex<Option<CudaSlice<u8>>>,
    /// Where tuning runs write their product (grown to the largest tuned output): the call's own y is never
    /// touched, so an accumulating GEMM can be timed too.
    scratch: Mutex<Option<CudaSlice<u8>>>,
    /// Whether accumulating GEMMs planned from now on get the wide candidate set and are timed
    /// (`wide_search_default`, `set_wide_search`).
    wide: std::sync::atomic::AtomicBool,
    /// The kernels with our accumulating GEMM (`attach_own_gemm`): its configurations join the accumulating
    /// GEMMs' timing.
    own: std::sync::OnceLock<Arc<Kernels>>,
    inner: Mutex<Inner>,
}

impl Blas {
    /// Probes cuBLASLt (never panics when it is missing), creates the handle and allocates the workspace.
    pub fn new(stream: Arc<CudaStream>) -> Result<Blas> {
        // SAFETY: is_culib_present only dlopens candidate names and drops the handle.
        if !unsafe { sys::is_culib_present() } {
            return Err(KernelError::CudaUnavailable {
                reason: "libcublasLt.so could not be loaded (install the CUDA toolkit's cuBLAS, or add its lib dir \
                         to LD_LIBRARY_PATH)"
                    .into(),
            });
        }
        let major = stream
            .context()
            .attribute(cudarc::driver::sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MAJOR)
            .map_err(|e| KernelError::Cuda { during: "cuDeviceGetAttribute", message: e.to_string() })?;
        let bytes = if major >= 9 { 32 << 20 } else { 4 << 20 };
        let workspace = stream
            .alloc_zeros::<u8>(bytes)
            .map_err(|e| KernelError::Cuda { during: "cuBLASLt workspace alloc", message: e.to_string() })?;
        let handle = lt::create_handle().map_err(blas_err("cublasLtCreate"))?;
        let tune_stream = stream
            .context()
            .new_stream()
            .map_err(|e| KernelError::Cuda { during: "cuStreamCreate (GEMM tuning)", message: e.to_string() })?;
        Ok(Blas {
            stream,
            tune_stream,
            workspace,
            flush: Mutex::new(None),
            scratch: Mutex::new(None),
            wide: std::sync::atomic::AtomicBool::new(wide_search_default()),
            own: std::sync::OnceLock::new(),
            inner: Mutex::new(Inner { handle, plans: HashMap::new() }),
        })
    }

    pub fn stream(&self) -> &Arc<CudaStream> {
        &self.stream
    }

    /// Lets the accumulating bf16 GEMMs planned from now on time our kernel (`acc_gemm`) against cuBLASLt's
    /// candidates and run it where it wins; `kernels` must have it loaded (`Kernels::acc_gemm`), else nothing
    /// changes. Once per handle: a later call keeps the first kernels.
    pub fn attach_own_gemm(&self, kernels: Arc<Kernels>) {
        if kernels.acc_gemm {
            let _ = self.own.set(kernels);
        }
    }

    /// Turns the wide search of accumulating GEMMs on or off for shapes planned from now on (the environment's
    /// `CLEANGATE_ACC_GEMM_SEARCH` sets the start value); plans already cached keep their candidates.
    pub fn set_wide_search(&self, on: bool) {
        self.wide.store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Number of cached plans (shapes seen so far).
    pub fn cached_plans(&self) -> usize {
        self.inner.lock().plans.len()
    }

    /// One line per cached plan, sorted: types, shape, epilogue, batch count, the pointer alignments and SM target
    /// it was planned for, and the algorithm in use (its rank among the candidates, cuBLASLt's algorithm and tile
    /// ids). For a benchmark that compares two processes' plans (`oft_serve_gpu --plans`).
    pub fn plan_report(&self) -> Vec<String> {
        use gemm_candidates::config;
        use sys::cublasLtMatmulAlgoConfigAttributes_t as Cfg;
        let inner = self.inner.lock();
        let mut lines: Vec<String> = inner
            .plans
            .iter()
            .map(|(k, p)| {
                let rank = p.candidates.iter().position(|c| *c == p.algo).map_or(-1, |r| r as i64);
                format!(
                    "{:?} {:>4} x {:>5} x {:>5} {:?} batch {} align {:?} sms {} | rank {rank} of {} algo {} tile {} splitk {}",
                    k.types,
                    k.shape.t,
                    k.shape.k,
                    k.shape.n,
                    k.epilogue,
                    k.batch.count,
                    k.align,
                    k.sm_target,
                    p.candidates.len(),
                    config(&p.algo, Cfg::CUBLASLT_ALGO_CONFIG_ID),
                    config(&p.algo, Cfg::CUBLASLT_ALGO_CONFIG_TILE_ID),
                    config(&p.algo, Cfg::CUBLASLT_ALGO_CONFIG_SPLITK_NUM),
                )
            })
            .collect();
        lines.sort();
        lines
    }

    /// The heuristic's candidate count for the cached plans of (types, shape, epilogue, batch count), whatever
    /// their pointer alignments or SM target (0 where none is cached yet).
    pub fn candidate_count(&self, types: GemmTypes, shape: GemmShape, epilogue: Epilogue, batch: u32) -> usize {
        let inner = self.inner.lock();
        let plans = inner.plans.iter().filter(|(k, _)| k.is(types, shape, epilogue, batch));
        plans.map(|(_, p)| p.candidates.len()).max().unwrap_or(0)
    }

    /// (cuBLASLt algorithm id, tile id, split-K count, cluster shape id) of each candidate of the first cached plan
    /// of (types, shape, epilogue, batch count), in rank order (empty where none is cached).
    pub fn candidate_algos(
        &self,
        types: GemmTypes,
        shape: GemmShape,
        epilogue: Epilogue,
        batch: u32,
    ) -> Vec<(i64, i64, i64, i64)> {
        let inner = self.inner.lock();
        let plan = inner.plans.iter().find(|(k, _)| k.is(types, shape, epilogue, batch));
        plan.map(|(_, p)| p.candidates.iter().map(gemm_candidates::describe).collect()).unwrap_or_default()
    }

    /// Makes the heuristic's candidate `rank` (clamped to the last) the algorithm of every cached plan of
    /// (types, shape, epilogue, batch count), and marks it chosen (no tuning run replaces it). For a benchmark
    /// that picks algorithms by timing the real sequence of GEMMs (a whole captured graph), which timing one
    /// GEMM alone does not rank the same way. Returns how many plans changed. Graphs captured before keep
    /// the algorithm they were captured with: capture again after a choice.
    pub fn choose(&self, types: GemmTypes, shape: GemmShape, epilogue: Epilogue, batch: u32, rank: usize) -> usize {
        let mut inner = self.inner.lock();
        let mut changed = 0;
        for (k, p) in inner.plans.iter_mut() {
            if k.is(types, shape, epilogue, batch) {
                p.pick = rank.min(p.candidates.len() - 1);
                p.algo = p.candidates[p.pick];
                p.tuned = true;
                changed += 1;
            }
        }
        changed
    }

    /// The current pick's rank (0: the heuristic's first) of the first cached plan of (types, shape, epilogue, batch
    /// count); None where none is cached.
    pub fn pick(&self, types: GemmTypes, shape: GemmShape, epilogue: Epilogue, batch: u32) -> Option<usize> {
        let inner = self.inner.lock();
        inner.plans.iter().find(|(k, _)| k.is(types, shape, epilogue, batch)).map(|(_, p)| p.pick)
    }

    /// The candidates worth timing in the real sequence of GEMMs for (types, shape, epilogue, batch count), as
    /// ranks for `choose`: the current pick first, then (`finalist_ranks`) the others within `window` of the
    /// fastest alone-timed candidate, fastest first, or where the shape was never timed the heuristic's own
    /// candidates in its order; at most `max` in all. Empty where no plan is cached, or where a plan runs our own
    /// kernel (`acc_gemm`: there is no cuBLASLt pick to move). For the decoder's in-graph choice
    /// (`service::engine::decoder_tune`), which times each finalist as the whole captured decoder.
    pub fn finalists(
        &self,
        types: GemmTypes,
        shape: GemmShape,
        epilogue: Epilogue,
        batch: u32,
        window: f32,
        max: usize,
    ) -> Vec<usize> {
        let inner = self.inner.lock();
        let plans: Vec<&Plan> =
            inner.plans.iter().filter(|(k, _)| k.is(types, shape, epilogue, batch)).map(|(_, p)| p).collect();
        match plans.first() {
            Some(p) if plans.iter().all(|q| q.own.is_none()) => {
                finalist_ranks(p.pick, &p.alone, p.heuristic_count.min(p.candidates.len()), window, max)
            }
            _ => Vec::new(),
        }
    }

    /// One `cublasLtMatmul` of `plan` with `algo` on `stream`: D = y = x·Wᵀ + β·y (C = D; β from `epilogue`).
    ///
    /// # Safety
    /// As `linear_raw` for x, w, y; ws is this handle's workspace.
    unsafe fn enqueue(
        &self,
        handle: sys::cublasLtHandle_t,
        plan: &Plan,
        epilogue: Epilogue,
        algo: &sys::cublasLtMatmulAlgo_t,
        (x, w, y, ws): (u64, u64, u64, u64),
        stream: &CudaStream,
    ) -> std::result::Result<(), lt::CublasError> {
        let (alpha, beta) = (1.0f32, epilogue.beta());
        lt::matmul(
            handle,
            plan.desc,
            &alpha as *const f32 as *const c_void,
            &beta as *const f32 as *const c_void,
            w as *const c_void,
            plan.a,
            x as *const c_void,
            plan.b,
            y as *const c_void,
            plan.d,
            y as *mut c_void,
            plan.d,
            algo,
            ws as *mut c_void,
            self.workspace.len(),
            stream.cu_stream() as *mut _,
        )
    }

    /// The buffer in `slot`, (re)allocated zeroed on the tuning stream when missing or shorter than `bytes` (the
    /// shorter one freed first).
    fn at_least<'s>(
        &self,
        slot: &'s mut Option<CudaSlice<u8>>,
        bytes: usize,
        during: &'static str,
    ) -> Result<&'s mut CudaSlice<u8>> {
        if slot.as_ref().is_none_or(|b| b.len() < bytes) {
            *slot = None;
            let buf = self
                .tune_stream
                .alloc_zeros::<u8>(bytes)
                .map_err(|e| KernelError::Cuda { during, message: e.to_string() })?;
            *slot = Some(buf);
        }
        slot.as_mut().ok_or_else(|| KernelError::Cuda { during, message: "no buffer".into() })
    }

    fn capturing(&self) -> bool {
        !matches!(
            self.stream.capture_status(),
            Ok(cudarc::driver::sys::CUstreamCaptureStatus::CU_STREAM_CAPTURE_STATUS_NONE)
        )
    }

    /// Times every candidate of `plan` on the tuning stream with the call's x and W, writing a scratch output
    /// (zeroed first, so an accumulating GEMM adds into zeros, never into the caller's y), and returns the fastest.
    /// Drains the handle's stream first, so x and W are complete. Before every timed run the L2 is flushed (a
    /// memset of twice its size): in a forward each layer's weights arrive from HBM, never from L2, and
    /// back-to-back timing of one weight matrix (which fits the 50 MB L2 of an H100) ranks algorithms by the wrong
    /// cost. A fastest candidate other than the first pick must reproduce the first pick's product within
    /// `PICK_TOLERANCE`, else the first pick is kept. With `own` (our accumulating GEMM's kernels, for a shape it
    /// can run) its configurations are timed the same way after cuBLASLt's, and the fastest is returned as well
    /// if it beats cuBLASLt's pick by `TUNE_MARGIN` and reproduces the first pick's product.
    ///
    /// # Safety
    /// As `linear_raw`; the stream must not be capturing.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tune(
        &self,
        handle: sys::cublasLtHandle_t,
        key: &PlanKey,
        plan: &Plan,
        x: u64,
        w: u64,
        ws: u64,
        own: Option<&Kernels>,
    ) -> Result<Tuned> {
        use cudarc::driver::sys::CUevent_flags;
        let drv = |during: &'static str| {
            move |e: cudarc::driver::DriverError| KernelError::Cuda { during, message: e.to_string() }
        };
        self.stream.synchronize().map_err(drv("stream synchronize (GEMM tuning)"))?;
        let ctx = self.stream.context();
        let l2 = ctx
            .attribute(cudarc::driver::sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_L2_CACHE_SIZE)
            .map_err(drv("cuDeviceGetAttribute (L2 size)"))?;
        let mut flush = self.flush.lock();
        let flush = self.at_least(&mut flush, 2 * (l2.max(1 << 20) as usize), "L2 flush buffer alloc")?;
        // The output's extent: the last problem of a batch starts (count − 1) strides in.
        let GemmShape { t, n, k } = key.shape;
        let d_bytes = key.types.sizes().1;
        let out_bytes = ((key.batch.count.max(1) as usize - 1) * key.batch.y as usize + t * n) * d_bytes;
        let mut scratch = self.scratch.lock();
        let scratch = self.at_least(&mut scratch, out_bytes, "GEMM tuning output alloc")?;
        let y = {
            let (p, _guard) = scratch.device_ptr(&self.tune_stream);
            p
        };
        let start = ctx.new_event(Some(CUevent_flags::CU_EVENT_DEFAULT)).map_err(drv("cuEventCreate"))?;
        let stop = ctx.new_event(Some(CUevent_flags::CU_EVENT_DEFAULT)).map_err(drv("cuEventCreate"))?;
        let run = |algo: &sys::cublasLtMatmulAlgo_t| {
            self.enqueue(handle, plan, key.epilogue, algo, (x, w, y, ws), &self.tune_stream)
        };
        // The mean ms of `TUNE_REPS` runs of `launch`, each after an L2 flush; None if a run failed.
        let mut mean_ms = |launch: &dyn Fn() -> bool| -> Result<Option<f32>> {
            let mut total = 0.0f32;
            let mut ok = true;
            for _ in 0..TUNE_REPS {
                self.tune_stream.memset_zeros(&mut *flush).map_err(drv("cuMemsetD8Async (L2 flush)"))?;
                start.record(&self.tune_stream).map_err(drv("cuEventRecord"))?;
                ok &= launch();
                stop.record(&self.tune_stream).map_err(drv("cuEventRecord"))?;
                total += start.elapsed_ms(&stop).map_err(drv("cuEventElapsedTime"))?;
            }
            Ok(ok.then_some(total / TUNE_REPS as f32))
        };
        // (mean ms, algorithm, rank) of the fastest candidate; `first`: the heuristic's first pick's mean ms.
        let mut best = (f32::INFINITY, plan.candidates[0], 0usize);
        let mut first = f32::NAN;
        // (mean ms, rank) of every candidate that ran, for the graph stage.
        let mut alone: Vec<(f32, usize)> = Vec::new();
        for (rank, algo) in plan.candidates.iter().enumerate() {
            if run(algo).is_err() {
                continue; // a candidate the library refuses at run time is simply not chosen
            }
            let Some(ms) = mean_ms(&|| run(algo).is_ok())? else { continue };
            alone.push((ms, rank));
            if rank == 0 {
                first = ms;
            }
            if ms < best.0 {
                best = (ms, *algo, rank);
            }
        }
        // Each product from zeros, so an accumulating GEMM's two runs are comparable.
        let mut product = |launch: &dyn Fn() -> Result<()>| -> Result<Vec<f32>> {
            self.tune_stream.memset_zeros(&mut *scratch).map_err(drv("cuMemsetD8Async (GEMM tuning output)"))?;
            launch()?;
            let bytes = self.tune_stream.clone_dtoh(&*scratch).map_err(drv("cuMemcpyDtoH (GEMM tuning check)"))?;
            Ok(decode(&bytes[..out_bytes], key.types))
        };
        let cublas = |algo: sys::cublasLtMatmulAlgo_t| {
            move || run(&algo).map_err(blas_err("cublasLtMatmul (GEMM tuning check)"))
        };
        let mut pick_diff = 0.0f32;
        // A pick other than the first must be `TUNE_MARGIN` faster and compute the first's product. (Where the
        // first pick failed to run there is nothing to compare with: the fastest stands, as before.)
        let mut first_product: Option<Vec<f32>> = None;
        if best.2 != 0 && first.is_finite() {
            let faster = best.0 < first * (1.0 - TUNE_MARGIN);
            if faster {
                let want = product(&cublas(plan.candidates[0]))?;
                let got = product(&cublas(best.1))?;
                pick_diff = rel_l2(&got, &want);
                first_product = Some(want);
            }
            if !faster || pick_diff.is_nan() || pick_diff > PICK_TOLERANCE {
                best = (first, plan.candidates[0], 0);
            }
        }
        // Fastest first: what the graph stage and `Blas::finalists` read.
        alone.sort_by(|a, b| a.0.total_cmp(&b.0));
        // The graph stage: the finalists (the pick and the candidates within `GRAPH_WINDOW` of the fastest alone)
        // each as a graph of back-to-back launches over rotated copies of W, the way a forward runs them.
        let alone_rank = best.2;
        let mut graph_ms = None;
        let mut finalists = Vec::new();
        // Only where W overflows the L2 in a few copies (≥ a quarter of it: the decoder's o and down weights, ≥ 32
        // MB); smaller weights would need many copies and their GEMMs are short in any case.
        let w_bytes = n * k * key.types.sizes().0;
        let big = w_bytes >= (l2.max(1 << 20) as usize) / 4;
        // Any epilogue: the accumulating GEMMs are always timed; the others (QKV, gate/up, the head's fc1) only
        // with `CLEANGATE_GEMM_TUNE=1`, and then get this stage as well.
        if key.batch.count <= 1 && big && graph_finalists_default() {
            finalists = finalist_ranks(best.2, &alone, 0, GRAPH_WINDOW, GRAPH_FINALISTS);
        }
        if finalists.len() > 1 {
            let copies = (2 * l2.max(1 << 20) as usize).div_ceil(w_bytes).max(2);
            let wcopies = self
                .tune_stream
                .alloc_zeros::<u8>(copies * w_bytes)
                .map_err(drv("GEMM graph tuning: W copies alloc"))?;
            let wc = {
                let (p, _g) = wcopies.device_ptr(&self.tune_stream);
                p
            };
            for c in 0..copies {
                cudarc::driver::result::memcpy_dtod_async(
                    wc + (c * w_bytes) as u64,
                    w,
                    w_bytes,
                    self.tune_stream.cu_stream(),
                )
                .map_err(drv("GEMM graph tuning: W copy"))?;
            }
            let mut times = Vec::new();
            for &rank in &finalists {
                let algo = plan.candidates[rank];
                let launch = |i: usize| {
                    self.enqueue(
                        handle,
                        plan,
                        key.epilogue,
                        &algo,
                        (x, wc + ((i % copies) * w_bytes) as u64, y, ws),
                        &self.tune_stream,
                    )
                };
                // The median of the replays. A finalist that will not run or capture is left out; the stage never
                // fails the GEMM.
                let timed = super::graph_time::replay_ms(
                    &self.tune_stream,
                    &start,
                    &stop,
                    GRAPH_LAUNCHES,
                    1,
                    GRAPH_REPLAYS,
                    &mut |i| launch(i).is_ok(),
                );
                if let Ok(Some(t)) = timed {
                    times.push((t[t.len() / 2] as f32, rank));
                }
            }
            drop(wcopies);
            let pick = times.iter().find(|t| t.1 == best.2).map(|t| t.0);
            let fastest = times.iter().copied().min_by(|a, b| a.0.total_cmp(&b.0));
            if let (Some(p), Some((fms, frank))) = (pick, fastest) {
                graph_ms = Some((p, p));
                if frank != best.2 && fms < p * (1.0 - GRAPH_MARGIN) {
                    // Its product must match the first pick's as any other pick's must.
                    let want = match first_product.take() {
                        Some(v) => v,
                        None => product(&cublas(plan.candidates[0]))?,
                    };
                    let got = product(&cublas(plan.candidates[frank]))?;
                    let diff = rel_l2(&got, &want);
                    first_product = Some(want);
                    if frank == 0 || diff <= PICK_TOLERANCE {
                        let ms = alone.iter().find(|a| a.1 == frank).map_or(f32::NAN, |a| a.0);
                        best = (ms, plan.candidates[frank], frank);
                        pick_diff = if frank == 0 { 0.0 } else { diff };
                        graph_ms = Some((p, fms));
                    }
                }
            }
        }
        // Our kernel's configurations, timed as the candidates above (an L2 flush before each run).
        let mut own_best: Option<(f32, AccGemm)> = None;
        let mut own_count = 0;
        let mut own_chosen = None;
        if let Some(kern) = own {
            let sms = match key.sm_target {
                0 => ctx
                    .attribute(cudarc::driver::sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)
                    .map_err(drv("cuDeviceGetAttribute (SM count)"))? as u32,
                n => n,
            };
            let configs = acc_gemm::candidates(t, n, k, sms);
            own_count = configs.len();
            for g in configs {
                let launch = || acc_gemm::launch(kern, &self.tune_stream, g, x, w, y, t, n, k);
                if launch().is_err() {
                    continue;
                }
                let Some(ms) = mean_ms(&|| launch().is_ok())? else { continue };
                if own_best.is_none_or(|(b, _)| ms < b) {
                    own_best = Some((ms, g));
                }
            }
            if let Some((ms, g)) = own_best {
                if ms < best.0 * (1.0 - TUNE_MARGIN) {
                    let want = match first_product.take() {
                        Some(v) => v,
                        None => product(&cublas(plan.candidates[0]))?,
                    };
                    let got = product(&|| acc_gemm::launch(kern, &self.tune_stream, g, x, w, y, t, n, k))?;
                    let diff = rel_l2(&got, &want);
                    if diff <= PICK_TOLERANCE {
                        own_chosen = Some(g);
                        pick_diff = diff;
                    }
                }
            }
        }
        self.tune_stream.synchronize().map_err(drv("stream synchronize (GEMM tuning)"))?;
        TUNE_LOG.lock().push(TuneRecord {
            types: key.types,
            shape: key.shape,
            epilogue: key.epilogue,
            candidates: plan.candidates.len(),
            heuristic_candidates: plan.heuristic_count,
            heuristic_ms: first,
            best_ms: best.0,
            best_rank: best.2,
            best_algo: gemm_candidates::describe(&best.1),
            pick_diff,
            graph_finalists: finalists.len(),
            graph_ms,
            alone_rank,
            own_candidates: own_count,
            own_best,
            own_chosen: own_chosen.is_some(),
        });
        Ok(Tuned { algo: best.1, rank: best.2, own: own_chosen, alone })
    }

    /// `y (t, n) = x (t, k) · W (n, k)ᵀ (+ bias (n))` (`Epilogue::Accumulate`: `y += x · Wᵀ`), queued on
    /// this handle's stream.
    ///
    /// # Safety
    /// `x`, `w`, `y` (and `bias` when the epilogue has one) must be device pointers of this context, valid
    /// until the GEMM has run on this handle's stream, holding t·k, n·k, t·n (and n) elements of the types
    /// `types` names; `y` must not overlap the inputs. t, k, n > 0.
    pub unsafe fn linear_raw(
        &self,
        types: GemmTypes,
        shape: GemmShape,
        epilogue: Epilogue,
        x: u64,
        w: u64,
        bias: u64,
        y: u64,
    ) -> Result<()> {
        self.linear_raw_on(types, shape, epilogue, (x, w, bias, y), 0)
    }

    /// `linear_raw` with the algorithm chosen for `sm_target` SMs (0: all of them; see
    /// `PlanKey::sm_target`): for a GEMM that shares the GPU with another branch of a graph.
    ///
    /// # Safety
    /// As `linear_raw`, for (x, w, bias, y).
    pub unsafe fn linear_raw_on(
        &self,
        types: GemmTypes,
        shape: GemmShape,
        epilogue: Epilogue,
        xwby: (u64, u64, u64, u64),
        sm_target: u32,
    ) -> Result<()> {
        self.linear_batched_raw_on(types, shape, epilogue, xwby, GemmBatch::ONE, sm_target)
    }

    /// `batch.count` GEMMs of one shape in one call (`GemmBatch`): problem i is `linear_raw` on x + i·batch.x,
    /// W + i·batch.w, bias + i·batch.bias, y + i·batch.y.
    ///
    /// # Safety
    /// As `linear_raw` for every problem of the batch; the problems' outputs must not overlap their inputs or
    /// each other.
    pub unsafe fn linear_batched_raw_on(
        &self,
        types: GemmTypes,
        shape: GemmShape,
        epilogue: Epilogue,
        (x, w, bias, y): (u64, u64, u64, u64),
        batch: GemmBatch,
        sm_target: u32,
    ) -> Result<()> {
        if batch.count == 0 {
            return Err(KernelError::Invalid { op: "gemm", what: "a batch of 0 GEMMs".into() });
        }
        let batch = if batch.count == 1 { GemmBatch::ONE } else { batch };
        if shape.t == 0 || shape.k == 0 || shape.n == 0 {
            return Err(KernelError::Invalid { op: "gemm", what: format!("empty GEMM {shape:?} reached cuBLASLt") });
        }
        if epilogue.has_bias() != (bias != 0) {
            return Err(KernelError::Invalid {
                op: "gemm",
                what: format!("epilogue {epilogue:?} with bias pointer {bias:#x}"),
            });
        }
        // A batched problem i starts at ptr + i·stride: its alignment is the lesser of the two.
        let (ab, db) = types.sizes();
        let at = |p: u64, stride: u64, bytes: usize| {
            let a = align_of(p);
            if batch.count > 1 && stride > 0 {
                a.min(align_of(stride * bytes as u64))
            } else {
                a
            }
        };
        let align = [at(x, batch.x, ab), at(w, batch.w, ab), at(y, batch.y, db), at(bias, batch.bias, db)];
        let key = PlanKey { types, shape, epilogue, align, sm_target, batch };
        let wide = epilogue == Epilogue::Accumulate && self.wide.load(std::sync::atomic::Ordering::Relaxed);
        // Our kernel joins the timing of accumulating bf16 GEMMs it can run (one problem, aligned pointers).
        let own = self.own.get().filter(|_| {
            epilogue == Epilogue::Accumulate
                && types == GemmTypes::Bf16
                && batch.count == 1
                && acc_gemm::supports(shape.t, shape.n, shape.k, [x, w, y])
        });
        let mut inner = self.inner.lock();
        let handle = inner.handle;
        if let std::collections::hash_map::Entry::Vacant(e) = inner.plans.entry(key) {
            let widening = if wide {
                Some(widening_default())
            } else if vision_widening(epilogue, shape) {
                Some(gemm_candidates::Widening::Unclustered)
            } else {
                None
            };
            let mut plan = Plan::new(handle, &key, self.workspace.len(), widening)?;
            // One cuBLASLt candidate needs no timing, but our kernel still has to be timed against it.
            plan.tuned &= own.is_none();
            e.insert(plan);
        }
        let plan = inner
            .plans
            .get(&key)
            .ok_or_else(|| KernelError::Cuda { during: "cuBLASLt plan cache", message: "plan vanished".into() })?;
        if epilogue.has_bias() {
            lt::set_matmul_desc_attribute(
                plan.desc,
                sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_BIAS_POINTER,
                &bias as *const u64 as *const c_void,
                size_of::<u64>(),
            )
            .map_err(blas_err("cublasLtMatmulDescSetAttribute(bias)"))?;
        }
        let (ws, _ws_guard) = self.workspace.device_ptr(&self.stream);
        let timed = wide || shape.n <= ALWAYS_TUNE_N || tuning_enabled() || own.is_some();
        if !plan.tuned && timed && !self.capturing() {
            let tuned = self.tune(handle, &key, plan, x, w, ws, own.map(|k| &**k))?;
            if let Some(p) = inner.plans.get_mut(&key) {
                p.algo = tuned.algo;
                p.pick = tuned.rank;
                p.own = tuned.own;
                p.alone = tuned.alone;
                p.tuned = true;
            }
        }
        let Some(plan) = inner.plans.get(&key) else {
            return Err(KernelError::Cuda { during: "cuBLASLt plan cache", message: "plan vanished".into() });
        };
        if let (Some(g), Some(kern)) = (plan.own, own) {
            let GemmShape { t, n, k } = shape;
            return acc_gemm::launch(kern, &self.stream, g, x, w, y, t, n, k);
        }
        self.enqueue(handle, plan, epilogue, &plan.algo, (x, w, y, ws), &self.stream)
            .map_err(blas_err("cublasLtMatmul"))
    }
}

#[cfg(test)]
mod tests {
    use super::{decode, finalist_ranks, rel_l2, GemmTypes};

    #[test]
    fn finalists_start_at_the_pick_and_keep_the_window_fastest_first() {
        let alone = [(1.00, 5), (1.02, 0), (1.04, 9), (1.20, 3)];
        assert_eq!(finalist_ranks(0, &alone, 8, 0.05, 6), vec![0, 5, 9], "pick first, once; 3 is outside 5 %");
        assert_eq!(finalist_ranks(3, &alone, 8, 0.05, 6), vec![3, 5, 0, 9], "a pick outside the window stays first");
        assert_eq!(finalist_ranks(0, &alone, 8, 0.05, 2), vec![0, 5], "at most max");
        assert_eq!(finalist_ranks(2, &[], 4, 0.05, 6), vec![2, 0, 1, 3], "untimed: the heuristic's order");
        assert_eq!(finalist_ranks(0, &[], 1, 0.05, 0), vec![0], "the pick alone is always there");
    }

    #[test]
    fn a_pick_is_compared_normwise_and_a_nan_never_passes() {
        assert_eq!(rel_l2(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
        assert!((rel_l2(&[3.0, 4.5], &[3.0, 4.0]) - 0.1).abs() < 1e-7);
        assert!(rel_l2(&[f32::NAN, 1.0], &[1.0, 1.0]).is_nan());
        assert!(!(rel_l2(&[1.0], &[f32::NAN]) <= super::PICK_TOLERANCE));
        let b: Vec<u8> =
            [half::bf16::from_f32(1.5), half::bf16::from_f32(-2.0)].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(decode(&b, GemmTypes::Bf16), vec![1.5, -2.0]);
        assert_eq!(decode(&0.25f32.to_le_bytes(), GemmTypes::F32), vec![0.25]);
    }
}
