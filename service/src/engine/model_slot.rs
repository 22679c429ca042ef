//! `ModelSlot`: the policy being loaded on a background thread, and the health state the IPC server
//! reports meanwhile (loading with progress → warming → ready, or failed with the load error).

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use cleangate_schema::HealthState;

use super::warm_skip::{warm_up_skip_logged, SkipWarmUp};
use crate::model::{LoadOptions, LoadPhase, ModelSource, OftPolicy, PolicyInput, ViewRef};

pub struct ModelSlot {
    state: AtomicU32,    // HealthState code
    permille: AtomicU32, // load progress 0..=1000
    policy: OnceLock<Arc<OftPolicy>>,
    error: Mutex<Option<String>>,
}

/// What the loader thread warms before the health state says "ready": the dense path for each prompt length of
/// `instructions` (none: `DEFAULT_WARM_INSTRUCTION`), then the skip mode, if any (`SkipWarmUp`, which carries the
/// same prompts).
#[derive(Debug, Clone, Default)]
pub struct WarmUpPlan {
    pub instructions: Vec<String>,
    pub skip: Option<SkipWarmUp>,
}

impl ModelSlot {
    fn new() -> ModelSlot {
        ModelSlot {
            state: AtomicU32::new(HealthState::Loading as u32),
            permille: AtomicU32::new(0),
            policy: OnceLock::new(),
            error: Mutex::new(None),
        }
    }

    pub fn state(&self) -> HealthState {
        HealthState::from_code(self.state.load(Ordering::Acquire)).unwrap_or(HealthState::Failed)
    }

    pub fn permille(&self) -> u32 {
        self.permille.load(Ordering::Relaxed)
    }

    /// The policy once Ready.
    pub fn policy(&self) -> Option<&Arc<OftPolicy>> {
        if self.state() == HealthState::Ready {
            self.policy.get()
        } else {
            None
        }
    }

    /// The load error once Failed.
    pub fn error(&self) -> Option<String> {
        self.error.lock().ok().and_then(|e| e.clone())
    }

    fn fail(&self, message: String) {
        if let Ok(mut e) = self.error.lock() {
            *e = Some(message);
        }
        self.state.store(HealthState::Failed as u32, Ordering::Release);
    }

    /// A slot that already holds `policy` (Ready); for callers that loaded it themselves.
    pub fn ready(policy: Arc<OftPolicy>) -> Arc<ModelSlot> {
        let slot = ModelSlot::new();
        let _ = slot.policy.set(policy);
        slot.permille.store(1000, Ordering::Relaxed);
        slot.state.store(HealthState::Ready as u32, Ordering::Release);
        Arc::new(slot)
    }

    /// Starts loading `source` on a new thread (progress on stderr), then the warm-up on black frames: one dense
    /// forward, and on a GPU a few chunks of `skip`'s mode (`warm_skip`); returns at once. `delay` postpones the
    /// load (a test hook for the Loading state).
    pub fn spawn_load(source: ModelSource, options: LoadOptions, warm: WarmUpPlan, delay: Duration) -> Arc<ModelSlot> {
        let slot = Arc::new(ModelSlot::new());
        let worker = Arc::clone(&slot);
        let spawned = std::thread::Builder::new().name("cleangate-load".into()).spawn(move || {
            std::thread::sleep(delay);
            load_and_warm(&worker, &source, &options, &warm);
        });
        if let Err(e) = spawned {
            slot.fail(format!("cannot start the loader thread: {e}"));
        }
        slot
    }
}

fn load_and_warm(slot: &ModelSlot, source: &ModelSource, options: &LoadOptions, warm: &WarmUpPlan) {
    let start = Instant::now();
    let mut last_tenth = u64::MAX;
    let mut progress = |p: crate::model::LoadProgress| {
        let permille = match p.phase {
            LoadPhase::Metadata => 0,
            LoadPhase::Tensors if p.total > 0 => (p.done.saturating_mul(1000) / p.total).min(999),
            LoadPhase::Tensors => 0,
            LoadPhase::Ready => 1000,
        };
        slot.permille.store(permille as u32, Ordering::Relaxed);
        if permille / 100 != last_tenth {
            last_tenth = permille / 100;
            eprintln!("cleangate: loading {source}: {}% ({:.1} s)", permille / 10, start.elapsed().as_secs_f64());
        }
    };
    let policy = match OftPolicy::load(source, options, &mut progress) {
        Ok(p) => Arc::new(p),
        Err(e) => {
            eprintln!("cleangate: loading {source} failed: {e}");
            slot.fail(e.to_string());
            return;
        }
    };
    slot.permille.store(1000, Ordering::Relaxed);
    slot.state.store(HealthState::Warming as u32, Ordering::Release);
    let t = Instant::now();
    if let Err(e) = warm_up_for(&policy, &warm.instructions) {
        eprintln!("cleangate: warm-up forward failed: {e}");
        slot.fail(format!("warm-up forward failed: {e}"));
        return;
    }
    if let Some(w) = &warm.skip {
        warm_up_skip_logged(&policy, w);
    }
    eprintln!(
        "cleangate: {} ready on {} (load {:.1} s, warm-up {:.0} ms)",
        policy.info().name,
        policy.info().device,
        start.elapsed().as_secs_f64() - t.elapsed().as_secs_f64(),
        t.elapsed().as_secs_f64() * 1e3
    );
    let _ = slot.policy.set(policy);
    slot.state.store(HealthState::Ready as u32, Ordering::Release);
}

/// The service's warm-up, also run by the benchmarks so that they time what the service serves. One forward on
/// black frames and zero proprio: checks the model runs and pages its weights in; then the head graph's warm-up
/// check (`OftPolicy::check_head_graph`) and, unless `CLEANGATE_VISION_TUNE=0`, the in-graph choice of the ViT
/// GEMMs' algorithms. Progress and results go to stderr, one line each.
pub fn warm_up(policy: &OftPolicy) -> Result<(), crate::model::InferError> {
    warm_up_for(policy, &[])
}

/// `warm_up` for the prompts in `instructions` (none: `DEFAULT_WARM_INSTRUCTION`). A prompt's token count fixes
/// the sequence length L, and each L has its own captured graphs and GEMM plans, so a serve of an L the warm-up
/// did not see captures and times them itself. The first prompt gets the whole warm-up, each further one a forward.
pub fn warm_up_for(policy: &OftPolicy, instructions: &[String]) -> Result<(), crate::model::InferError> {
    for (i, instruction) in warm_instructions(policy, instructions, true).iter().enumerate() {
        if i == 0 {
            with_black_input(policy, instruction, |input| warm_up_on(policy, input))?;
        } else {
            with_black_input(policy, instruction, |input| policy.infer(input).map(|_| ()))?;
        }
    }
    Ok(())
}

/// The prompt the warm-ups use when the service is given none (`--warm-instruction`): the simulated controller's
/// default instruction, so that `cleangate demo` serves only warmed shapes.
pub const DEFAULT_WARM_INSTRUCTION: &str = cleangate_client::controller::DEFAULT_INSTRUCTION;

/// The prompts to warm: of `instructions`, the first of each sequence length (the same L has the same graphs and
/// plans) among those this policy accepts, or the default prompt when none is left. A rejected one (too long, say)
/// is left out, with a warning on stderr where `warn`: a session sending it gets the typed error at its request.
pub(super) fn warm_instructions(policy: &OftPolicy, instructions: &[String], warn: bool) -> Vec<String> {
    let mut lens = Vec::new();
    let mut ok = Vec::new();
    for w in instructions {
        match policy.layout_for(w) {
            Ok((_, layout)) if !lens.contains(&layout.len) => {
                lens.push(layout.len);
                ok.push(w.clone());
            }
            Ok(_) => {}
            Err(e) if warn => eprintln!("cleangate: warning: --warm-instruction {w:?} is not warmed: {e}"),
            Err(_) => {}
        }
    }
    if ok.is_empty() {
        ok.push(DEFAULT_WARM_INSTRUCTION.to_string());
    }
    ok
}

/// `f` on the warm-up's input for `instruction`: every view a black frame at the model's image size, zero proprio.
pub(super) fn with_black_input<R>(policy: &OftPolicy, instruction: &str, f: impl FnOnce(&PolicyInput<'_>) -> R) -> R {
    let info = policy.info();
    let s = info.image_size;
    let black = vec![0u8; s * s * 3];
    let views: Vec<ViewRef<'_>> = (0..info.num_views).map(|_| ViewRef { height: s, width: s, data: &black }).collect();
    let proprio = vec![0.0f32; info.proprio_dim];
    f(&PolicyInput { views: &views, proprio: &proprio, instruction })
}

fn warm_up_on(policy: &OftPolicy, input: &PolicyInput<'_>) -> Result<(), crate::model::InferError> {
    let tuned_before = cleangate_kernels::cuda::blas::tune_records().len();
    let t = Instant::now();
    policy.infer(input)?;
    report_decoder_gemm_search(tuned_before, t.elapsed());
    // The captured head against the op-by-op head on this input (CUDA only; a second forward, ≈ 15 ms).
    if let Some(warning) = policy.check_head_graph(input)? {
        eprintln!("cleangate: warning: {warning}");
    }
    if vision_tune_at_warm_up() && policy.has_embed_graph() {
        eprintln!(
            "cleangate: choosing the vision GEMMs' algorithms in the graph (a few seconds; CLEANGATE_VISION_TUNE=0 skips it)…"
        );
        let t = Instant::now();
        match policy.tune_vision_gemms(input, 10) {
            Ok(Some((gemms, rep))) => {
                let changed = rep.picks.iter().filter(|&&r| r != 0).count();
                eprintln!(
                    "cleangate: vision stage {:.3} → {:.3} ms ({changed} of {} GEMM shapes off the heuristic's pick; {:.1} s)",
                    rep.baseline_ms,
                    rep.tuned_ms,
                    gemms.len(),
                    t.elapsed().as_secs_f64()
                );
            }
            Ok(None) => {}
            // A speed-up, not a condition of serving: the model ran above, with the heuristic's picks.
            Err(e) => eprintln!(
                "cleangate: warning: the vision GEMM search failed ({e}); serving with cuBLASLt's first picks \
                 (CLEANGATE_VISION_TUNE=0 skips the search)"
            ),
        }
    }
    Ok(())
}

/// One line on what the first forward's GEMM timing chose (CUDA only: nothing is timed on the CPU): the wide search
/// of the decoder's accumulating o- and down-projections (`cleangate_kernels::cuda::blas::wide_search_default`).
/// A sparse serve's shapes are timed at their own first forward, which this line does not cover.
fn report_decoder_gemm_search(from: usize, took: std::time::Duration) {
    use cleangate_kernels::cuda::blas::{tune_records, Epilogue};
    let all = tune_records();
    let recs: Vec<_> = all.get(from..).unwrap_or(&[]).iter().filter(|r| r.epilogue == Epilogue::Accumulate).collect();
    if recs.is_empty() {
        return;
    }
    let moved = recs.iter().filter(|r| r.best_rank != 0).count();
    let (first, best): (f32, f32) = recs.iter().fold((0.0, 0.0), |(a, b), r| (a + r.heuristic_ms, b + r.best_ms));
    eprintln!(
        "cleangate: decoder o/down GEMMs: {} shapes timed, {moved} off cuBLASLt's first pick \
         (one run of each timed alone: {first:.3} → {best:.3} ms; first forward {:.1} s; CLEANGATE_ACC_GEMM_SEARCH=0 skips it)",
        recs.len(),
        took.as_secs_f64()
    );
}

/// On by default since session 19; `CLEANGATE_VISION_TUNE=0` turns it off. The warm-up picks the embedding graph's
/// ViT GEMM algorithms by timing the whole stage (`OftPolicy::tune_vision_gemms`: 4.6 s on OFT-7B on the H100),
/// instead of taking cuBLASLt's first pick for each. Measured on the H100 (session 19, `oft_serve_gpu
/// --tune-vision 3`, heuristic and tuned picks alternated three rounds in one process): vision p50 −0.09 to −0.11
/// ms, serve p50 −0.10 ms every round.
pub fn vision_tune_at_warm_up() -> bool {
    cleangate_kernels::env_switch::env_switch("CLEANGATE_VISION_TUNE", true)
}
