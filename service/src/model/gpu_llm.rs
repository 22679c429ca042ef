//! The decoder on CUDA in bf16 as captured graphs (DESIGN §6 "CUDA graphs"): one graph per plan shape
//! (`Key`: rows before/after the skip layer, the skip layer, spliced base rows, probed rows per layer, K/V
//! collection), one runner (workspace + graphs + cuBLASLt handle) per stream, so the serve stream and the
//! refresh stream run concurrently without sharing scratch (DESIGN §6: scratch activations are per stream).
//!
//! Per layer (n rows, H hidden, qd = Hq·d, kd = Hkv·d, I intermediate):
//!   h = rmsnorm(x)
//!   qkv (n, qd+2kd) = h·Wqkvᵀ → qkv_rope_inplace (RoPE on q and k in the qkv rows, + the K/V collection
//!   rows); the flash kernel and the probe read q, k and v from there with the qkv row stride
//!   att = flash(q, k, v [+ base columns]) [+ probe rows] → x += att·Woᵀ (in the GEMM) → h = rmsnorm(x)
//!   gu (n, 2I) = h·Wguᵀ → g = swiglu_cat(gu) → x += g·Wdownᵀ (in the GEMM)
//! The residual adds are the GEMMs' accumulate epilogue (beta = 1 into x): each norm then reads one tensor
//! (measured in session 3 as add_rmsnorm: 20 MB of traffic per call, 64 calls per dense pass).
//! `CLEANGATE_RESID_SPLIT=1` (`resid_split`, a benchmark switch) goes back to a separate summand for the o- and
//! down-projections, added by the next norm (add_rmsnorm).
//! At the skip layer p the kept rows are gathered (x1 = x0[keep]); from there on the rows, their positions and
//! the K/V destinations are phase 1's. Semantics are those of `Llama::forward` (the op-by-op path), which the CUDA
//! tests compare this against; the one difference is rounding: the op path rounds the GEMM output to bf16
//! before the add, the epilogue adds in f32 and rounds once.
//!
//! The refresh stream's decoder is captured as `REFRESH_SEGMENTS` graphs of consecutive layers, launched one
//! after another by the refresh worker, which holds the next one back while a serve is in progress: kernels
//! cannot be preempted, and a serve queued behind a whole dense pass (≈ 15 ms of SM-filling GEMMs, stream
//! priorities notwithstanding) took twice as long (benches/RESULTS.md, session 3).
//!
//! Inputs written before each replay (so gates and positions change without a capture): pos0/pos1, keep,
//! base rows/positions, probe rows, K/V destinations, the embeddings E (copied in), and the reuse KV base
//! (staged: copied layer by layer into a fixed buffer, because the active/shadow bases move; `gpu_kv_stage`).

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use super::ablate::Ablation;
use super::gpu_llm_gemms::{decoder_gemms, DecoderGemm, DecoderRows};
use cleangate_kernels::cuda::attention_flash::{
    flash_padded_dim, flash_part_cap, launch_flash_probe_raw, launch_flash_raw, splits_unless_tma, tma_kernel_for,
};
use cleangate_kernels::cuda::attention_flash::{rope_fuse_wanted, takes_rope, FlashProbeRaw, FlashRaw};
use cleangate_kernels::cuda::blas::{Epilogue, GemmShape, GemmTypes};
use cleangate_kernels::cuda::launch::{drv, ptr};
use cleangate_kernels::cuda::raw::RawOps;
use cleangate_kernels::cuda_backend::{CudaBackend, StreamMark};
use cleangate_kernels::{DType, Device, KernelError, StreamRole, Tensor};
use cudarc::driver::CudaStream;
use parking_lot::Mutex;

use super::arch::LlmArch;
use super::error::InferError;
use super::gpu_graph::{copy_d2d, tensor_from, Buf, Graph};
use super::gpu_kv_stage::{stage, Staged};
use super::kv_base::{KvBase, KvRows};
use super::llama::{indices_of, Layer, LlmOutput, LlmPlan};
use crate::skip::signals::SignalAccumulator;
use crate::skip::Mechanism;

/// The shape a graph was captured for.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct Key {
    /// Rows of E.
    len: usize,
    /// Rows computed before / from the skip layer (n1 = n0 without a skip).
    n0: usize,
    n1: usize,
    /// The skip layer (`layers` without a skip).
    from: usize,
    /// Base rows spliced from `from` on (reuse), 0 otherwise.
    nb: usize,
    /// Probed rows per layer (empty: no probe) and the probed key columns (|S|).
    probe: Vec<usize>,
    n_pc: usize,
    /// K/V collection over a span of this many rows (0: none).
    collect: usize,
    /// Rows of the KV base (|S|) when splicing.
    base_rows: usize,
    /// A deferred gate's serve (`forward_deferred`): the layer the second of two graphs starts at (= `from`;
    /// the first computes every row, so it runs while the host chooses the kept set); 0 otherwise.
    split: usize,
    /// Output rows past the last layer's attention (`LlmPlan::outputs`); `None`: all n1.
    out: Option<usize>,
    /// Layer from − 1 goes on with the n1 kept rows past its attention (`SkipPlan::trim_before`): the gather
    /// of phase 1's rows moves there from the skip layer. Never in a deferred serve (`split` > 0).
    trim: bool,
}

/// Host-side inputs of one run, derived from the plan.
struct Inputs {
    key: Key,
    pos0: Vec<i32>,
    pos1: Vec<i32>,
    keep: Vec<i32>,
    base_rows: Vec<i32>,
    base_pos: Vec<i32>,
    /// Per layer: probed positions and their indices into that layer's rows.
    probe_pos: Vec<Vec<i32>>,
    probe_idx: Vec<Vec<i32>>,
    key_pos: Vec<i32>,
    kv_dst0: Vec<i32>,
    kv_dst1: Vec<i32>,
    /// Positions of the output rows and their indices into phase 1's rows (empty without `outputs`).
    out_pos: Vec<i32>,
    out_idx: Vec<i32>,
}

/// Workspace sizes: rows, span rows (K/V collection, base staging, probe columns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Cap {
    rows: usize,
    span: usize,
}

/// One index input of a run: up to `elems` i32 at element `off` of the workspace's input arena (`Workspace::inputs`),
/// at address `p`.
#[derive(Debug, Clone, Copy)]
struct Slot {
    p: u64,
    off: usize,
    elems: usize,
}

impl Slot {
    /// The address of element `i`.
    fn at(&self, i: usize) -> u64 {
        debug_assert!(i <= self.elems);
        self.p + (i * std::mem::size_of::<i32>()) as u64
    }

    /// Elements a slot starts on a multiple of: 16 bytes, as separate allocations were (a kernel that loads its
    /// indices four at a time needs no more than that).
    const ALIGN: usize = 4;

    /// Slots of these sizes in an i32 arena at address `base` (itself 16-byte aligned, as device allocations
    /// are), in order, each at the next multiple of `ALIGN` elements.
    fn layout<const N: usize>(base: u64, sizes: [usize; N]) -> [Slot; N] {
        let mut off = 0;
        sizes.map(|elems| {
            let slot = Slot { p: base + (off * std::mem::size_of::<i32>()) as u64, off, elems };
            off = (off + elems).next_multiple_of(Self::ALIGN);
            slot
        })
    }

    /// The elements an arena of these slots needs (`layout`'s padding included).
    fn arena_len<const N: usize>(sizes: [usize; N]) -> usize {
        Self::layout(0, sizes).last().map_or(0, |s| s.off + s.elems)
    }

    /// The host image of an arena holding each part's values at the start of its slot, up to the end of the last
    /// non-empty part (the rest of the arena is left as it is: nothing this run reads lies there). A part longer
    /// than its slot is a `Plan` error.
    fn image(parts: &[(&Slot, &[i32])]) -> Result<Vec<i32>, InferError> {
        let end = parts.iter().filter(|(_, v)| !v.is_empty()).map(|(slot, v)| slot.off + v.len()).max().unwrap_or(0);
        let mut host = vec![0i32; end];
        for (slot, v) in parts {
            if v.len() > slot.elems {
                return Err(InferError::Plan {
                    message: format!("{} decoder input indices for a workspace slot of {}", v.len(), slot.elems),
                });
            }
            if !v.is_empty() {
                host[slot.off..slot.off + v.len()].copy_from_slice(v);
            }
        }
        Ok(host)
    }
}

struct Workspace {
    cap: Cap,
    e: Buf,
    x0: Buf,
    x1: Buf,
    h: Buf,
    /// With `resid_split`: the o-projection's or down-projection's output before it is added into x.
    resid: Buf,
    qkv: Buf,
    att: Buf,
    gu: Buf,
    g: Buf,
    hidden: Buf,
    inv_freq: Buf,
    /// (cos, sin) f32 pairs of positions 0..cap.rows × head_dim / 2 (`RawOps::rope_table`): the RoPE the TMA flash
    /// kernels apply themselves under `CLEANGATE_ROPE_FUSE=1` (`FlashRaw::rope`; measured slower, session 31).
    rope_tab: Buf,
    /// The run's index inputs below, one i32 buffer, so that `write_inputs` makes one copy a run: each further
    /// driver call costs several µs of host time on these hosts (session 24), and ten of them (42 with a probe a
    /// layer) came between the vision stage's end and the decoder's launch.
    inputs: Buf,
    pos0: Slot,
    pos1: Slot,
    keep: Slot,
    out_idx: Slot,
    base_rows: Slot,
    base_pos: Slot,
    kv_dst0: Slot,
    kv_dst1: Slot,
    key_pos: Slot,
    probe_rows: Slot, // Σ_l n_pr(l) ≤ layers × cap.rows: the probed rows' indices, layer after layer
    row_of: Buf,
    cols: Buf,
    stat_m: Buf,
    stat_l: Buf,
    part: Buf, // flash_part_cap(rows, heads, d) f32: split-KV partials (small: only tiny launches split)
    scratch: Buf,
    probe_out: Buf, // Σ_l n_pr(l) × span
    kv_k: Buf,      // layers × span × kd
    kv_v: Buf,
    stage_k: Buf, // layers × span × kd
    stage_v: Buf,
    /// The last layer's output rows (`Key::out`): their indices into the layer's rows (`out_idx` above), their
    /// attention rows (rows × qd) and their residual stream (rows × hd).
    out_att: Buf,
    out_x: Buf,
}

impl Workspace {
    /// `resid_split`: whether `resid` is used (else it is one element).
    fn new(dev: &Device, role: StreamRole, a: &LlmArch, cap: Cap, resid_split: bool) -> Result<Workspace, KernelError> {
        let (hd, d) = (a.hidden, a.head_dim());
        let (qd, kd) = (a.heads * d, a.kv_heads * d);
        let (r, sp, l) = (cap.rows, cap.span, a.layers);
        let bf = |n: usize| Buf::new(dev, role, DType::Bf16, n);
        let i32b = |n: usize| Buf::new(dev, role, DType::I32, n);
        let f32b = |n: usize| Buf::new(dev, role, DType::F32, n);
        let inv_freq = f32b(d / 2)?;
        let b = dev.cuda_backend("llm workspace")?;
        inv_freq.write_bits(b.stream_of(role), 0, &cleangate_kernels::rope::inv_freq(d, a.rope_theta))?;
        // One element when the switch is off: nothing reads it then.
        let fuse = rope_fuse_wanted();
        let rope_tab = f32b(if fuse { r * d } else { 1 })?;
        if fuse {
            let kernels = b.kernels()?;
            let ops = RawOps::new(&kernels, b.stream_of(role), DType::F32)?;
            // SAFETY: rope_tab holds r · d/2 (cos, sin) pairs and inv_freq d/2 f32, both just allocated here.
            unsafe { ops.rope_table(rope_tab.p, inv_freq.p, r, d / 2)? };
        }
        // The input arena's slots, in the order of how often a run fills them (its one copy ends after the last
        // one filled): pos0, pos1, keep, out_idx, base_rows, base_pos, kv_dst0, kv_dst1, key_pos, probe_rows.
        let sizes = [r, r, r, r, sp, sp, r, r, sp, l * r];
        let inputs = i32b(Slot::arena_len(sizes))?;
        let [pos0, pos1, keep, out_idx, base_rows, base_pos, kv_dst0, kv_dst1, key_pos, probe_rows] =
            Slot::layout(inputs.p, sizes);
        Ok(Workspace {
            cap,
            e: bf(r * hd)?,
            x0: bf(r * hd)?,
            x1: bf(r * hd)?,
            h: bf(r * hd)?,
            resid: bf(if resid_split { r * hd } else { 1 })?,
            qkv: bf(r * (qd + 2 * kd))?,
            att: bf(r * qd)?,
            gu: bf(r * 2 * a.intermediate)?,
            g: bf(r * a.intermediate)?,
            hidden: bf(r * hd)?,
            inv_freq,
            rope_tab,
            inputs,
            pos0,
            pos1,
            keep,
            out_idx,
            base_rows,
            base_pos,
            kv_dst0,
            kv_dst1,
            key_pos,
            probe_rows,
            row_of: i32b(r)?,
            cols: i32b(sp)?,
            stat_m: f32b(r * a.heads)?,
            stat_l: f32b(r * a.heads)?,
            part: f32b(flash_part_cap(r, a.heads, d))?,
            scratch: f32b(r * a.heads * sp)?,
            probe_out: f32b(l * r * sp)?,
            kv_k: bf(l * sp * kd)?,
            kv_v: bf(l * sp * kd)?,
            stage_k: bf(l * sp * kd)?,
            stage_v: bf(l * sp * kd)?,
            out_att: bf(r * qd)?,
            out_x: bf(r * hd)?,
        })
    }
}

struct Runner {
    ws: Workspace,
    /// Per key, the decoder as consecutive layer segments (one on the serve stream; `REFRESH_SEGMENTS` on
    /// the refresh stream).
    graphs: HashMap<Key, Vec<Graph>>,
    /// The KV base in `ws.stage_k` / `stage_v` (`gpu_kv_stage`).
    staged: Option<Staged>,
}

/// The refresh pass is captured as this many graphs of consecutive layers; between two, the refresh worker
/// waits while a serve is in progress (`CudaBackend::yield_to_serves`), so a serve shares the GPU with at most
/// one segment of a dense pass instead of all of it.
const REFRESH_SEGMENTS: usize = 4;
/// Longest a refresh segment is held back for serves (a steady stream of serves delays, never starves, it).
const REFRESH_YIELD_MAX: std::time::Duration = std::time::Duration::from_millis(25);

/// `CLEANGATE_RESID_SPLIT`: whether the o- and down-projections write their output to a buffer of their own and
/// the next norm adds it into x (norm.cu's add_rmsnorm, the op-by-op path's rounding), instead of accumulating into
/// x in the GEMM (`Epilogue::Accumulate`). Why it exists: on the H100 cuBLASLt's accumulating kernels for those two
/// shapes ran at ≈ 500 TFLOP/s at 375 rows where the QKV and gate/up GEMMs ran at ≈ 735 (session 22's profile: o
/// 24.9 µs, down 67.2 µs a layer). The plain GEMMs were no faster (s22c: LLM +0.13 to +0.24 ms), so it is off; it
/// stays as the form in which those two GEMMs' algorithms can be tuned (an accumulating GEMM cannot be timed
/// without adding into x).
fn resid_split() -> bool {
    cleangate_kernels::env_switch::env_switch("CLEANGATE_RESID_SPLIT", false)
}

/// Layer ranges of the `segments` graphs of a decoder of `layers` layers.
fn segment_ranges(layers: usize, segments: usize) -> Vec<std::ops::Range<usize>> {
    let segs = segments.clamp(1, layers.max(1));
    (0..segs).map(|i| i * layers / segs..(i + 1) * layers / segs).collect()
}

/// Writes a run's host-side inputs into the workspace (stream-ordered before the replays that read them): one
/// host buffer laid out as the input arena, up to the end of the last slot this run fills, in one copy. The
/// probing layers' row indices go layer after layer (`record` finds layer l's after the counts of the layers
/// before it).
fn write_inputs(ws: &Workspace, s: &cudarc::driver::CudaStream, inp: &Inputs) -> Result<(), InferError> {
    // The flash launches vouch for distinct base rows (FlashRaw::base_distinct): LlmPlan::check's ascending rule.
    debug_assert!(inp.base_rows.windows(2).all(|w| w[0] < w[1]), "base rows not strictly ascending");
    let probe = inp.probe_idx.concat();
    debug_assert_eq!(probe.len(), inp.key.probe.iter().sum::<usize>(), "probe rows against the key's counts");
    let parts: [(&Slot, &[i32]); 10] = [
        (&ws.pos0, &inp.pos0),
        (&ws.pos1, &inp.pos1),
        (&ws.keep, &inp.keep),
        (&ws.out_idx, &inp.out_idx),
        (&ws.base_rows, &inp.base_rows),
        (&ws.base_pos, &inp.base_pos),
        (&ws.kv_dst0, &inp.kv_dst0),
        (&ws.kv_dst1, &inp.kv_dst1),
        (&ws.key_pos, &inp.key_pos),
        (&ws.probe_rows, &probe),
    ];
    ws.inputs.write_i32(s, &Slot::image(&parts)?)?;
    Ok(())
}

/// A deferred gate's second step (`forward_deferred`): the placeholder plan in, the real one (same shape) out.
type FinishPlan<'a> = &'a mut dyn FnMut(&LlmPlan) -> Result<LlmPlan, InferError>;

/// The graph-captured decoder of one loaded `Llama` (bf16 on CUDA).
pub struct LlmGraphs {
    backend: Arc<CudaBackend>,
    arch: LlmArch,
    serve: Mutex<Option<Runner>>,
    refresh: Mutex<Option<Runner>>,
    captures: AtomicUsize,
    /// The o- and down-projections write their own output and the next norm adds it into x (`resid_split`),
    /// instead of accumulating into x in the GEMM.
    resid_split: bool,
    /// `prestage`'s copy stream.
    prestage: Mutex<Option<Arc<CudaStream>>>,
    /// The row counts of the last forward on the serve stream (`serve_gemms`).
    last_serve: Mutex<Option<DecoderRows>>,
    /// The last serve-stream forward's launch marks (`take_launch_waits`).
    launch_waits: Mutex<Vec<LaunchWait>>,
}

/// Where the serve stream may have idled for the host before one of a decoder's graphs: `ready` passed when the
/// stream had run out of earlier work (None: the caller's mark before the decoder, the vision stage's end), `queued`
/// right before the graph's launch (after its input copies). `queued − ready` is the GPU time the decoder's start
/// waited for the host (the gate selection, a deferred pick, the launch's own host work), plus those copies.
pub struct LaunchWait {
    pub ready: Option<StreamMark>,
    pub queued: StreamMark,
}

impl LlmGraphs {
    pub fn new(backend: Arc<CudaBackend>, arch: &LlmArch) -> LlmGraphs {
        LlmGraphs {
            backend,
            arch: arch.clone(),
            serve: Mutex::new(None),
            refresh: Mutex::new(None),
            captures: AtomicUsize::new(0),
            resid_split: resid_split(),
            prestage: Mutex::new(None),
            last_serve: Mutex::new(None),
            launch_waits: Mutex::new(Vec::new()),
        }
    }

    /// The launch marks of the last serve-stream forward (then cleared).
    pub fn take_launch_waits(&self) -> Vec<LaunchWait> {
        std::mem::take(&mut *self.launch_waits.lock())
    }

    /// The GEMM shapes of the last serve-stream forward that `min_layers` or more layers run (`gpu_llm_gemms`;
    /// empty before the first one).
    pub fn serve_gemms(&self, min_layers: usize) -> Vec<DecoderGemm> {
        match *self.last_serve.lock() {
            Some(rows) => decoder_gemms(&self.arch, rows, self.resid_split, min_layers),
            None => Vec::new(),
        }
    }

    /// `Blas::finalists` of `g` on the serve stream's cuBLASLt handle: the current pick first.
    pub fn finalists(&self, g: &DecoderGemm, window: f32, max: usize) -> Result<Vec<usize>, KernelError> {
        let blas = self.backend.blas(StreamRole::Serve)?;
        Ok(blas.finalists(GemmTypes::Bf16, g.shape, g.epilogue, 1, window, max))
    }

    /// Makes candidate `rank` the algorithm of `g` on the serve stream's handle and, where that changes it, drops
    /// the serve stream's captured decoder graphs (they hold the old algorithm), so that the next serve captures
    /// again. The step of the decoder's in-graph choice (`engine::decoder_tune`). The refresh stream has a handle
    /// and graphs of its own, which this leaves alone.
    pub fn choose(&self, g: &DecoderGemm, rank: usize) -> Result<(), KernelError> {
        let blas = self.backend.blas(StreamRole::Serve)?;
        if blas.pick(GemmTypes::Bf16, g.shape, g.epilogue, 1) == Some(rank) {
            return Ok(());
        }
        blas.choose(GemmTypes::Bf16, g.shape, g.epilogue, 1, rank);
        if let Some(r) = self.serve.lock().as_mut() {
            r.graphs.clear();
        }
        Ok(())
    }

    /// Graphs captured so far over both streams (a gate change must never add one: DESIGN §6).
    pub fn captures(&self) -> usize {
        self.captures.load(Ordering::Relaxed)
    }

    /// Queues the copy of `base` into the serve workspace's staging buffer on the prestage stream
    /// (`gpu_kv_stage`; `serve_chunk` calls it unless `CLEANGATE_PRESTAGE=0`), for a reuse serve whose vision
    /// stage is queued: the copy runs beside it, after `before` (a serve-stream mark taken before the vision
    /// stage: the serves that read the buffer, and the dense pass or accumulate scatter that wrote the base), and
    /// the serve's decoder replay waits for it instead of copying. Whether the buffer now holds (or will hold)
    /// `base`. False, and nothing queued, before the first serve built the workspace, or where the buffer is
    /// narrower than the base (the serve rebuilds it and copies).
    pub fn prestage(&self, base: &KvBase, before: &StreamMark) -> Result<bool, InferError> {
        let mut slot = self.serve.lock();
        let Some(runner) = slot.as_mut() else { return Ok(false) };
        if runner.ws.cap.span < base.span.len {
            return Ok(false);
        }
        if runner.staged.as_ref().is_some_and(|st| st.id == base.contents_id()) {
            return Ok(true);
        }
        let cs = self.prestage_stream()?;
        // An earlier prestaged copy is before this one on `cs` itself.
        before.wait_on(&cs)?;
        let kd = self.arch.kv_heads * self.arch.head_dim();
        let ws = &runner.ws;
        stage(&mut runner.staged, &cs, (&ws.stage_k, &ws.stage_v), ws.cap.span, kd, base, true)?;
        Ok(true)
    }

    /// The stream `prestage` copies on, created on first use.
    fn prestage_stream(&self) -> Result<Arc<CudaStream>, InferError> {
        let mut slot = self.prestage.lock();
        if let Some(s) = slot.as_ref() {
            return Ok(s.clone());
        }
        let s = self.backend.ctx.new_stream().map_err(drv("cuStreamCreate (prestage)"))?;
        *slot = Some(s.clone());
        Ok(s)
    }

    /// Whether this runner can compute `plan` (the flash kernel supports the head dim).
    pub fn supports(&self) -> bool {
        flash_padded_dim(self.arch.head_dim()).is_some()
            && self.backend.kernels().map(|k| k.func("attention_flash_bf16_d128").is_ok()).unwrap_or(false)
    }

    fn inputs(&self, len: usize, plan: &LlmPlan, acc: Option<&SignalAccumulator>, base: Option<&KvBase>) -> Inputs {
        let layers = self.arch.layers;
        let pos0 = plan.rows.clone();
        let (from, pos1, keep) = match &plan.skip {
            Some(s) if !s.skipped.is_empty() => {
                let kept: Vec<i32> = pos0.iter().copied().filter(|p| s.skipped.binary_search(p).is_err()).collect();
                let keep = indices_of(&pos0, &kept);
                (s.from_layer, kept, keep)
            }
            _ => (layers, pos0.clone(), Vec::new()),
        };
        let (base_rows, base_pos, base_len) = match (&plan.skip, base) {
            (Some(s), Some(b)) if s.mechanism == Mechanism::Reuse && !s.skipped.is_empty() => {
                (s.skipped.iter().map(|&p| p - b.span.first as i32).collect(), s.skipped.clone(), b.span.len)
            }
            _ => (Vec::new(), Vec::new(), 0),
        };
        let (mut probe, mut probe_pos, mut probe_idx, mut key_pos) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        if let Some(acc) = acc {
            key_pos = acc.spec().span.positions().map(|p| p as i32).collect();
            for l in 0..layers {
                let rows = if l < from { &pos0 } else { &pos1 };
                let pr = acc.probe_rows(l, rows);
                probe.push(pr.len());
                probe_idx.push(indices_of(rows, &pr));
                probe_pos.push(pr);
            }
        }
        let (collect, kv_dst0, kv_dst1) = match &plan.collect_kv {
            Some(span) => {
                let r = span.positions();
                let dst = |rows: &[i32]| -> Vec<i32> {
                    rows.iter().map(|&p| if r.contains(&(p as usize)) { p - span.first as i32 } else { -1 }).collect()
                };
                (span.len, dst(&pos0), dst(&pos1))
            }
            None => (0, Vec::new(), Vec::new()),
        };
        let out_pos: Vec<i32> = plan.outputs.clone().map(|r| r.map(|p| p as i32).collect()).unwrap_or_default();
        let out_idx = indices_of(&pos1, &out_pos);
        let key = Key {
            len,
            n0: pos0.len(),
            n1: pos1.len(),
            from,
            nb: base_rows.len(),
            probe,
            n_pc: key_pos.len(),
            collect,
            base_rows: base_len,
            split: 0,
            out: plan.outputs.as_ref().map(|_| out_pos.len()),
            trim: plan.skip.as_ref().and_then(|s| s.trim_layer(layers)).is_some(),
        };
        Inputs {
            key,
            pos0,
            pos1,
            keep,
            base_rows,
            base_pos,
            probe_pos,
            probe_idx,
            key_pos,
            kv_dst0,
            kv_dst1,
            out_pos,
            out_idx,
        }
    }

    /// The decoder over `e` (len, H) bf16 for `plan` (already checked by `Llama::forward`) on `role`'s stream.
    pub(super) fn forward(
        &self,
        layers: &[Layer],
        final_norm: &Tensor,
        e: &Tensor,
        plan: &LlmPlan,
        base: Option<&KvBase>,
        (role, after): (StreamRole, Option<&StreamMark>),
    ) -> Result<LlmOutput, InferError> {
        self.run(layers, final_norm, e, plan, base, (role, after), None)
    }

    /// `Llama::forward_deferred` on the serve stream: `plan` is a deletion from layer `from` > 0 with placeholder
    /// positions (checked deferrable by the caller); layers 0..from go out as one graph, then `finish(plan)`
    /// returns the real plan (same shape) while the GPU runs them, and layers from.. follow as a second graph
    /// with the real kept rows written into the workspace in between (stream-ordered after the first graph,
    /// which reads none of them).
    pub(super) fn forward_deferred(
        &self,
        layers: &[Layer],
        final_norm: &Tensor,
        e: &Tensor,
        plan: &LlmPlan,
        finish: &mut dyn FnMut(&LlmPlan) -> Result<LlmPlan, InferError>,
    ) -> Result<LlmOutput, InferError> {
        self.run(layers, final_norm, e, plan, None, (StreamRole::Serve, None), Some(finish))
    }

    /// `forward`, and with `finish` `forward_deferred`'s two-graph serve.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        layers: &[Layer],
        final_norm: &Tensor,
        e: &Tensor,
        plan: &LlmPlan,
        base: Option<&KvBase>,
        (role, after): (StreamRole, Option<&StreamMark>),
        mut finish: Option<FinishPlan<'_>>,
    ) -> Result<LlmOutput, InferError> {
        let a = &self.arch;
        let (len, _) = e.dims2("llm", "embeddings")?;
        let mut acc = plan.signals.clone().map(|spec| SignalAccumulator::new(spec, a.layers, plan.skip.is_none()));
        let mut inp = self.inputs(len, plan, acc.as_ref(), base);
        if finish.is_some() {
            if inp.key.from == 0 || inp.key.from >= a.layers || acc.is_some() || inp.key.collect > 0 {
                return Err(InferError::Plan {
                    message: "a deferred gate needs a deletion from an inner layer".into(),
                });
            }
            if inp.key.trim {
                // `Llama::forward_deferred` passes untrimmed plans: layer from − 1 runs before the kept set exists.
                return Err(InferError::Plan {
                    message: "a deferred gate's plan cannot trim the layer before it".into(),
                });
            }
            inp.key.split = inp.key.from;
        }
        let dev = e.device().clone();
        let s = self.backend.stream_of(role).clone();
        if role == StreamRole::Serve {
            let k = &inp.key;
            *self.last_serve.lock() = Some(DecoderRows { n0: k.n0, n1: k.n1, from: k.from, out: k.out, trim: k.trim });
        }
        let span_need = inp.key.n_pc.max(inp.key.collect).max(inp.key.base_rows);
        let mut slot = match role {
            StreamRole::Serve => self.serve.lock(),
            StreamRole::Refresh => self.refresh.lock(),
        };
        let fits = |r: &Runner| r.ws.cap.rows >= len && r.ws.cap.span >= span_need;
        if !slot.as_ref().is_some_and(fits) {
            // (Re)build the workspace for the larger shape; graphs bake addresses, so they go with it. Its buffers
            // are freed in the order of this stream, so first after a prestaged copy into them.
            if let Some(st) = slot.as_ref().and_then(|r| r.staged.as_ref()) {
                st.settle(&s)?;
            }
            let old = slot.take().map(|r| r.ws.cap);
            let cap = Cap { rows: len.max(old.map_or(0, |c| c.rows)), span: span_need.max(old.map_or(0, |c| c.span)) };
            *slot = Some(Runner {
                ws: Workspace::new(&dev, role, a, cap, self.resid_split)?,
                graphs: HashMap::new(),
                staged: None,
            });
        }
        let Some(runner) = slot.as_mut() else {
            return Err(InferError::Plan { message: "llm runner missing".into() });
        };
        let ws = &runner.ws;
        let kd = a.kv_heads * a.head_dim();
        // Inputs into the workspace (stream-ordered before the replay).
        write_inputs(ws, &s, &inp)?;
        if role == StreamRole::Refresh {
            // DESIGN §6 step 2: the refresh waits `served(t)` (the serve that wrote E, marked once its work was
            // queued), not the serve stream's tail, which may hold another session's serve by now. Without a
            // mark (a caller that never served): everything queued on the serve stream so far.
            match after {
                Some(m) => self.backend.wait_mark(StreamRole::Refresh, m)?,
                None => s.join(&self.backend.stream).map_err(drv("cuStreamWaitEvent"))?,
            }
        }
        let eb = len * a.hidden * 2;
        // SAFETY: e holds len·H bf16 (checked by the caller's dims and the dtype test in Llama::forward); the
        // workspace's e holds cap.rows ≥ len rows. E was produced on the serve stream: the refresh stream waits
        // on it above; the caller keeps E alive until this returns (which synchronises the refresh stream).
        unsafe { copy_d2d(&s, ws.e.p, ptr(e, &s)?, eb)? };
        if inp.key.nb > 0 {
            let b = base.ok_or_else(|| InferError::Plan { message: "reuse needs a KV base".into() })?;
            if let Some(st) = &runner.staged {
                // A prestaged copy goes first: this base's, or an unfinished one into the same buffer.
                st.settle(&s)?;
            }
            // Copied only when the buffer holds other contents (an unchanged base is there already).
            if runner.staged.as_ref().map(|st| st.id) != Some(b.contents_id()) {
                stage(&mut runner.staged, &s, (&ws.stage_k, &ws.stage_v), ws.cap.span, kd, b, false)?;
            }
        }
        if !runner.graphs.contains_key(&inp.key) {
            let ranges = match (role, inp.key.split) {
                (StreamRole::Refresh, _) => segment_ranges(layers.len(), REFRESH_SEGMENTS),
                (_, 0) => segment_ranges(layers.len(), 1),
                (_, split) => vec![0..split, split..layers.len()],
            };
            // (A deferred serve's second segment is captured over the placeholder rows; its replay below runs
            // over the real ones, and every segment recomputes its rows from the state the previous one left.)
            let mut graphs = Vec::with_capacity(ranges.len());
            for range in ranges {
                let record = || self.record(layers, final_norm, &runner.ws, &inp.key, role, range.clone());
                graphs.push(Graph::capture_after_eager_pass(&s, false, record)?);
            }
            self.captures.fetch_add(1, Ordering::Relaxed);
            runner.graphs.insert(inp.key.clone(), graphs);
        }
        let ws = &runner.ws;
        let key = inp.key.clone();
        // Two timing marks a graph of a serve (a few µs of host time): where the decoder waited for the host.
        let timed = role == StreamRole::Serve;
        let mut waits = Vec::new();
        let mut ready = None;
        let n_graphs = runner.graphs[&key].len();
        for (i, g) in runner.graphs[&key].iter().enumerate() {
            if i == 1 {
                if let Some(finish) = finish.as_mut() {
                    // The first segment is queued: choose the kept set now, then its rows into the workspace.
                    let real = finish(plan)?;
                    let mut real_inp = self.inputs(len, &real, None, None);
                    real_inp.key.split = key.split;
                    if real_inp.key != key {
                        return Err(InferError::Plan {
                            message: "the deferred plan's shape differs from the placeholder's".into(),
                        });
                    }
                    write_inputs(ws, &s, &real_inp)?;
                    inp = real_inp;
                }
            }
            if role == StreamRole::Refresh {
                // Hold the segment back while a serve runs (after the previous segment has finished, so at most
                // one segment is ever queued when a serve arrives).
                if i > 0 {
                    s.synchronize().map_err(drv("synchronize (refresh segment)"))?;
                }
                self.backend.serving.yield_to_serves(REFRESH_YIELD_MAX);
            }
            if timed {
                if let Ok(queued) = self.backend.timing_mark(role) {
                    waits.push(LaunchWait { ready: ready.take(), queued });
                }
            }
            g.launch()?;
            if timed && i + 1 < n_graphs {
                ready = self.backend.timing_mark(role).ok();
            }
        }
        if timed {
            *self.launch_waits.lock() = waits;
        }

        // Outputs.
        let (n_out, positions) = match inp.key.out {
            Some(m) => (m, std::mem::take(&mut inp.out_pos)),
            None => (inp.key.n1, inp.pos1.clone()),
        };
        let hidden = match n_out {
            // No output rows (a refresh): nothing past the last layer's attention ran.
            0 => Tensor::zeros(&[0, a.hidden], DType::Bf16, &Device::Cpu)?,
            _ => tensor_from(&dev, role, DType::Bf16, ws.hidden.p, n_out, a.hidden)?,
        };
        if let Some(acc) = acc.as_mut() {
            let total: usize = inp.key.probe.iter().sum::<usize>() * inp.key.n_pc;
            let all = ws.probe_out.read_f32(&s, 0, total)?;
            let mut off = 0;
            for (l, rows) in inp.probe_pos.iter().enumerate() {
                let n = rows.len() * inp.key.n_pc;
                if n > 0 {
                    acc.add(l, rows, &all[off..off + n]);
                }
                off += n;
            }
        }
        let mut kv = Vec::new();
        if let Some(span) = &plan.collect_kv {
            // Per layer, the span rows this forward computed: all of S (a dense pass: the layer's collection
            // buffer is copied out whole) or the kept ones (a sparse serve under `--kv accumulated`: gathered).
            let r = span.positions();
            let per_layer: Vec<Vec<i32>> = (0..a.layers)
                .map(|l| {
                    let rows = if l < inp.key.from { &inp.pos0 } else { &inp.pos1 };
                    rows.iter().filter(|&&p| r.contains(&(p as usize))).map(|&p| p - span.first as i32).collect()
                })
                .collect();
            let full =
                |s_idx: &[i32]| s_idx.len() == span.len && s_idx.iter().enumerate().all(|(i, &v)| v as usize == i);
            // One index buffer for every gathered layer (no allocation or synchronisation per layer).
            let gathered: Vec<i32> = per_layer.iter().filter(|v| !full(v)).flatten().copied().collect();
            let idx = Buf::new(&dev, role, DType::I32, gathered.len())?;
            idx.write_i32(&s, &gathered)?;
            let kernels = self.backend.kernels()?;
            let ops = RawOps::new(&kernels, &s, DType::Bf16)?;
            let mut off = 0;
            for (l, s_idx) in per_layer.into_iter().enumerate() {
                let at = l * ws.cap.span * kd;
                let (k, v) = if full(&s_idx) {
                    (
                        tensor_from(&dev, role, DType::Bf16, ws.kv_k.at(at), span.len, kd)?,
                        tensor_from(&dev, role, DType::Bf16, ws.kv_v.at(at), span.len, kd)?,
                    )
                } else {
                    let m = s_idx.len();
                    let k = Tensor::zeros_on(&[m, kd], DType::Bf16, &dev, role)?;
                    let v = Tensor::zeros_on(&[m, kd], DType::Bf16, &dev, role)?;
                    // SAFETY: kv_k/kv_v layer l hold |S| rows of kd; the m indices at `off` are < |S|; k, v hold
                    // m rows. The index buffer lives until the stream passes these kernels (it is dropped at
                    // the end of this function: its free is ordered on the same stream).
                    unsafe {
                        ops.gather_rows(ws.kv_k.at(at), idx.at(off), ptr(&k, &s)?, m, span.len, kd)?;
                        ops.gather_rows(ws.kv_v.at(at), idx.at(off), ptr(&v, &s)?, m, span.len, kd)?;
                    }
                    off += m;
                    (k, v)
                };
                // s_idx stays on the host: KvBase::from_rows reads it there, `apply` uploads it.
                kv.push(KvRows { layer: l, s_idx: Tensor::from_i32(&[s_idx.len()], s_idx)?, k, v });
            }
        }
        if role == StreamRole::Refresh {
            // The refresh caller drops its inputs after this returns: finish on the refresh stream first.
            s.synchronize().map_err(drv("synchronize"))?;
        }
        Ok(LlmOutput { positions, hidden, signals: acc.map(|a| a.finish()), kv })
    }

    /// Queues layers `range` of the decoder for `key` on `role`'s stream (called inside a capture): the
    /// gather of E's rows before layer 0, the final residual and RMSNorm after the last layer. Segments are
    /// replayed in order over the same workspace, so each one starts from the state the previous one left.
    fn record(
        &self,
        layers: &[Layer],
        final_norm: &Tensor,
        ws: &Workspace,
        key: &Key,
        role: StreamRole,
        range: std::ops::Range<usize>,
    ) -> Result<(), KernelError> {
        let a = &self.arch;
        let s = self.backend.stream_of(role).clone();
        let kernels = self.backend.kernels()?;
        let blas = self.backend.blas(role)?;
        let ops = RawOps::new(&kernels, &s, DType::Bf16)?;
        // Programmatic dependent launches (`cuda::pdl`) for every launch of ours that follows a kernel: all but
        // the segment's first, which opens the capture.
        let pdl = self.backend.pdl(cleangate_kernels::cuda::pdl::PdlStage::Decoder);
        let mut opened = false;
        let mut next_ops = || {
            let o = ops.with_pdl(pdl && opened);
            opened = true;
            o
        };
        let (hd, d) = (a.hidden, a.head_dim());
        let (qd, kd, inter) = (a.heads * d, a.kv_heads * d, a.intermediate);
        // A timing experiment's left-out launches (`ablate`), never in a plan that probes rows.
        let none = Ablation::default();
        let ab = if key.probe.is_empty() { Ablation::decoder() } else { &none };
        let dp = flash_padded_dim(d).ok_or(KernelError::Invalid { op: "llm graph", what: format!("head_dim {d}") })?;
        // y (t, n) = x · wᵀ (Epilogue::None) or y += x · wᵀ (Epilogue::Accumulate: the residual add).
        let gemm = |x: u64, w: &Tensor, y: u64, t: usize, epi: Epilogue| -> Result<(), KernelError> {
            let (n, k) = w.dims2("llm graph", "weight")?;
            // SAFETY: x holds t·k bf16 (a workspace range), w is the (n, k) bf16 weight, y holds t·n bf16 and
            // does not overlap x or w (with Accumulate y is read and written in place: C = D).
            unsafe { blas.linear_raw(GemmTypes::Bf16, GemmShape { t, k, n }, epi, x, ptr(w, &s)?, 0, y) }
        };
        let eps = a.rms_eps;
        // x += y·wᵀ for n rows: in the GEMM (accumulate), or, `defer`red (`resid_split`), into ws.resid for the
        // next norm to add. Whether a summand is now pending.
        let project = |y: u64, w: &Tensor, x: u64, n: usize, defer: bool| -> Result<bool, KernelError> {
            match defer {
                true => gemm(y, w, ws.resid.p, n, Epilogue::None)?,
                false => gemm(y, w, x, n, Epilogue::Accumulate)?,
            }
            Ok(defer)
        };
        // out = rmsnorm(x)·w for n rows, the pending summand added into x first when there is one.
        // SAFETY: as below; ws.resid holds n·hd bf16 whenever a summand is pending (`resid_split`).
        let norm = |ops: RawOps, pending: bool, x: u64, w: u64, out: u64, n: usize| -> Result<(), KernelError> {
            unsafe {
                match pending {
                    true => ops.add_rmsnorm(x, ws.resid.p, w, out, n, hd, eps),
                    false => ops.rmsnorm(x, w, out, n, hd, eps),
                }
            }
        };
        // x0 = E's computed rows (dense: all of them, in order).
        // SAFETY (all raw calls below): every address is a workspace buffer sized by `Workspace::new` for
        // cap.rows ≥ len ≥ n0 ≥ n1 rows and cap.span ≥ every span count, or a weight of the shape its Layer
        // documents; inputs and outputs of one call are distinct buffers unless the op is documented in place.
        if range.start == 0 {
            unsafe {
                next_ops().gather_rows(ws.e.p, ws.pos0.p, ws.x0.p, key.n0, key.len, hd)?;
            }
        }
        // The state at the segment's first layer: phase 1's rows once the skip layer's gather lies before it (at
        // the skip layer, or with `trim` inside the layer before it).
        let phase1 = key.from < range.start || (key.trim && key.from == range.start);
        // The layer that goes on with the kept rows past its attention (`Key::trim`).
        let trim_at = key.trim.then(|| key.from - 1);
        let mut cur = if phase1 { &ws.x1 } else { &ws.x0 };
        let (mut n, mut pos, mut dst) =
            if phase1 { (key.n1, ws.pos1.p, ws.kv_dst1.p) } else { (key.n0, ws.pos0.p, ws.kv_dst0.p) };
        // Rows probed before this segment's first layer: where its first probe's row indices (in ws.probe_rows) and
        // its output (n_pc columns a row, in ws.probe_out) start.
        let mut probed: usize = key.probe.iter().take(range.start).sum::<usize>();
        // With `resid_split`: ws.resid holds the last down-projection's output, not yet added into x. Never
        // across a skip layer's gather or a segment's end (those layers' down-projections accumulate).
        let mut pending = false;
        for (l, layer) in layers.iter().enumerate().take(range.end).skip(range.start) {
            let w_in = ptr(&layer.input_norm, &s)?;
            unsafe {
                if l == key.from && !key.trim {
                    next_ops().gather_rows(ws.x0.p, ws.keep.p, ws.x1.p, key.n1, key.n0, hd)?;
                    cur = &ws.x1;
                    (n, pos, dst) = (key.n1, ws.pos1.p, ws.kv_dst1.p);
                }
            }
            if !ab.has("norm") {
                norm(next_ops(), pending, cur.p, w_in, ws.h.p, n)?;
            }
            // From here on in this layer every launch of ours follows a kernel.
            let ops = ops.with_pdl(pdl);
            if !ab.has("qkv") {
                gemm(ws.h.p, &layer.qkv.w, ws.qkv.p, n, Epilogue::None)?;
            }
            let collect = if key.collect > 0 {
                let at = l * ws.cap.span * kd;
                (dst, ws.kv_k.at(at), ws.kv_v.at(at))
            } else {
                (0, 0, 0)
            };
            let n_pr = key.probe.get(l).copied().unwrap_or(0);
            let spliced = key.nb > 0 && l >= key.from;
            let at = l * ws.cap.span * kd;
            // q, k and v are the column blocks of the qkv rows (rotated in place above).
            let (q_rs, kv_rs) = FlashRaw::fused_qkv_strides(a.heads, a.kv_heads, d);
            let unsplit = FlashRaw {
                nq: n,
                nf: n,
                nb: if spliced { key.nb } else { 0 },
                nb_total: if spliced { key.base_rows } else { 0 },
                heads: a.heads,
                kv_heads: a.kv_heads,
                d,
                dp,
                causal: false,
                qp: ws.qkv.p,
                qpos: pos,
                kp: ws.qkv.at(qd),
                vp: ws.qkv.at(qd + kd),
                kvp: pos,
                bk: if spliced { ws.stage_k.at(at) } else { 0 },
                bv: if spliced { ws.stage_v.at(at) } else { 0 },
                brows: if spliced { ws.base_rows.p } else { 0 },
                bpos: if spliced { ws.base_pos.p } else { 0 },
                batch: 1,
                zstride: 0,
                zstride_in: 0,
                q_rs,
                kv_rs,
                splits: 1,
                part: ws.part.p,
                pdl,
                key_groups: None,
                // The skipped positions are strictly ascending (`LlmPlan::check`), so the base rows are distinct.
                base_distinct: true,
                rope: 0,
                rope_rows: 0,
                inv_freq: 0,
            };
            // Split-KV when the query rows alone would leave SMs idle, unless the TMA kernels take the launch unsplit
            // (`splits_unless_tma`; a probed layer's launch keeps the rule: its kernel is the mma.sync probe).
            let tma = n_pr == 0 && tma_kernel_for(&kernels, &s, &unsplit, ws.att.p, false)?.is_some();
            let fr = FlashRaw { splits: splits_unless_tma(tma, n, a.heads, n + unsplit.nb), ..unsplit };
            // RoPE inside the attention kernel (`CLEANGATE_ROPE_FUSE=1`) where nothing else reads the rotated q and k
            // (no probe, no K/V collection) and a TMA kernel takes the launch; else qkv_rope_inplace rotates them here.
            let roped = FlashRaw { rope: ws.rope_tab.p, rope_rows: ws.cap.rows, inv_freq: ws.inv_freq.p, ..fr };
            let fused = rope_fuse_wanted()
                && key.collect == 0
                && n_pr == 0
                && !ab.has("flash")
                && takes_rope(&kernels, &s, &roped, ws.att.p)?;
            let fr = if fused { roped } else { fr };
            let rope_left_out = ab.has("rope") && key.collect == 0;
            if !(fused || rope_left_out) {
                unsafe { ops.qkv_rope_inplace(ws.qkv.p, pos, ws.inv_freq.p, n, (a.heads, a.kv_heads, d), collect)? };
            }
            unsafe {
                if n_pr > 0 {
                    let pr = FlashProbeRaw {
                        query_rows: ws.probe_rows.at(probed),
                        n_pr,
                        key_pos: ws.key_pos.p,
                        n_pc: key.n_pc,
                        row_of: ws.row_of.p,
                        cols: ws.cols.p,
                        stat_m: ws.stat_m.p,
                        stat_l: ws.stat_l.p,
                        scratch: ws.scratch.p,
                        out: ws.probe_out.at(probed * key.n_pc),
                    };
                    probed += n_pr;
                    launch_flash_probe_raw(&kernels, &s, &fr, ws.att.p, &pr)?;
                } else if !ab.has("flash") {
                    launch_flash_raw(&kernels, &s, &fr, ws.att.p, 0, 0)?;
                }
            }
            let mut att = ws.att.p;
            if trim_at == Some(l) {
                // Past the attention of the layer before the skip layer only the kept rows go on (`Key::trim`):
                // their attention rows and residual stream gathered into phase 1's buffers (the gather the skip
                // layer would otherwise make: the keep indices into phase 0's n0 rows).
                unsafe {
                    ops.gather_rows(ws.att.p, ws.keep.p, ws.out_att.p, key.n1, key.n0, qd)?;
                    ops.gather_rows(ws.x0.p, ws.keep.p, ws.x1.p, key.n1, key.n0, hd)?;
                }
                (att, cur, n, pos, dst) = (ws.out_att.p, &ws.x1, key.n1, ws.pos1.p, ws.kv_dst1.p);
            }
            if let Some(m) = key.out.filter(|_| l + 1 == layers.len()) {
                // Past the last layer's attention only the output rows are read (`LlmPlan::outputs`): gather
                // their attention rows and residual stream, and go on with m rows. None (a refresh): stop here.
                if m == 0 {
                    return Ok(());
                }
                unsafe {
                    ops.gather_rows(ws.att.p, ws.out_idx.p, ws.out_att.p, m, n, qd)?;
                    ops.gather_rows(cur.p, ws.out_idx.p, ws.out_x.p, m, n, hd)?;
                }
                (att, cur, n) = (ws.out_att.p, &ws.out_x, m);
            }
            let o_pending = !ab.has("o") && project(att, &layer.o.w, cur.p, n, self.resid_split)?;
            if !ab.has("norm") {
                norm(ops, o_pending, cur.p, ptr(&layer.post_norm, &s)?, ws.h.p, n)?;
            }
            if !ab.has("gate_up") {
                gemm(ws.h.p, &layer.gate_up.w, ws.gu.p, n, Epilogue::None)?;
            }
            if !ab.has("swiglu") {
                unsafe { ops.swiglu_cat(ws.gu.p, ws.g.p, n, inter)? };
            }
            // Deferred to the next norm when that norm is in this capture and no gather comes first.
            let next_in_capture = (l + 1 < range.end && l + 1 != key.from) || l + 1 == layers.len();
            pending = !ab.has("down") && project(ws.g.p, &layer.down.w, cur.p, n, self.resid_split && next_in_capture)?;
        }
        if range.end == layers.len() {
            norm(next_ops(), pending, cur.p, ptr(final_norm, &s)?, ws.hidden.p, n)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::{segment_ranges, Slot};

    #[test]
    fn the_input_arena_holds_each_part_in_its_own_slot_and_is_copied_up_to_the_last_one_filled() {
        let [a, b, c, d] = Slot::layout(1024, [3, 2, 4, 5]);
        assert_eq!([a.off, b.off, c.off, d.off], [0, 4, 8, 12], "each slot 16-byte aligned");
        assert_eq!(Slot::arena_len([3, 2, 4, 5]), 17);
        assert_eq!((c.p, c.at(1)), (1024 + 8 * 4, 1024 + 9 * 4), "i32 addresses");
        assert!([&a, &b, &c, &d].iter().all(|s| s.p % 16 == 0));
        // b left empty, d not filled: the image ends after c's values; a's tail, b and the padding are zeros.
        let img = Slot::image(&[(&a, &[7, 8]), (&b, &[]), (&c, &[1, 2, 3]), (&d, &[])]).unwrap();
        assert_eq!(img, vec![7, 8, 0, 0, 0, 0, 0, 0, 1, 2, 3]);
        assert!(Slot::image(&[(&a, &[]), (&b, &[])]).unwrap().is_empty(), "nothing to copy");
        let e = Slot::image(&[(&b, &[1, 2, 3])]).unwrap_err().to_string();
        assert!(e.contains("3 decoder input indices for a workspace slot of 2"), "{e}");
    }

    #[test]
    fn segments_cover_every_layer_once_in_order() {
        for layers in [1usize, 4, 5, 31, 32] {
            for segments in [1usize, 3, 4, 40] {
                let r = segment_ranges(layers, segments);
                assert_eq!(r.len(), segments.min(layers), "{layers} layers, {segments} segments");
                assert_eq!(r.first().map(|x| x.start), Some(0));
                assert_eq!(r.last().map(|x| x.end), Some(layers));
                assert!(r.windows(2).all(|w| w[0].end == w[1].start), "{r:?}");
                assert!(r.iter().all(|x| !x.is_empty()), "{r:?}");
            }
        }
        assert_eq!(segment_ranges(32, 4), vec![0..8, 8..16, 16..24, 24..32]);
    }
}
