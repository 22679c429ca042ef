//! One chunk through a skipping policy (DESIGN §1 step 4, §5): embed → choose dense or sparse from the
//! provenance → gate picks the kept patches from the active products → decoder (reuse | delete) → head.
//! Afterwards the session's products are updated as the provenance says: `self` takes the sparse
//! forward's own signals, `accumulated` writes the computed K/V rows back into the base, a dense serve
//! seeds both. Whether a dense refresh pass should follow is returned (`wants_refresh`); the engine runs it
//! (on the serve path, or off it on the refresh worker) with `refresh_products`.

use cleangate_kernels::StreamRole;

use crate::model::gpu_kv_stage::prestage_enabled;
use crate::model::kv_base::KvBase;
use crate::model::llama::LlmPlan;
use crate::model::policy::{Embeddings, OftPolicy};
use crate::model::preprocess::{center_crop_view, prepare_image};
use crate::model::stage_clock::StageClock;
use crate::model::{InferError, PolicyInput, PolicyOutput};

pub use super::candidate_rows::candidate_rows;
use super::candidate_rows::start_candidate_rows;
use super::config::SkipConfig;
use super::gate::{pruner_candidates, pruner_pick, select_kept, select_pruner, GateError, GateFamily, GateInputs};
use super::pixel::patch_cosine;
use super::plan::{dense_plan, signal_spec, span_for, sparse_plan};
use super::provenance::{consistency, serve_kind, wants_refresh, KvProvenance, Provenance, ServeKind};
use super::pruner::ActionPrior;
use super::signals::GateSignals;
use super::{Mechanism, SkipSpan};

/// What the next serve reads: a gate signal and (under reuse) a KV base, with the chunk they came from.
pub struct Products {
    pub signals: GateSignals,
    pub kv: Option<KvBase>,
    /// The chunk index whose frame produced them.
    pub version: u64,
}

/// Per-session skipping state (one controller, one episode). Reset clears it.
pub struct SkipSession {
    /// Index of the next chunk in this episode (0 = first).
    pub chunk_index: u64,
    pub active: Option<Products>,
    pub prior: ActionPrior,
    /// The previous chunk's preprocessed 224×224 views (for the pixel signal).
    pub prev_views: Option<Vec<Vec<u8>>>,
}

impl Default for SkipSession {
    fn default() -> Self {
        SkipSession { chunk_index: 0, active: None, prior: ActionPrior::published(), prev_views: None }
    }
}

impl SkipSession {
    pub fn reset(&mut self) {
        *self = SkipSession::default();
    }

    /// Installs new products (a swap, a dense serve, or the self-harvested update) and feeds the
    /// VLA-Pruner action prior with their action-attn.
    pub fn install(&mut self, p: Products) {
        self.prior.push(p.signals.action_attn.clone());
        self.active = Some(p);
    }
}

/// The result of one chunk.
pub struct ChunkOutput {
    pub output: PolicyOutput,
    pub kind: ServeKind,
    /// Patches of S the decoder kept (|S| when dense).
    pub kept_tokens: usize,
    pub span_len: usize,
    /// Version of the products this serve read (its own chunk index when it was dense).
    pub version: u64,
    /// Whether a dense refresh pass over `embeddings` should follow.
    pub wants_refresh: bool,
    /// SAFE-Pruner consistency of this serve (trigger provenance only).
    pub consistency: Option<f32>,
    /// Version of the KV base the serve read (sparse reuse only).
    pub kv_version: Option<u64>,
    /// Host time of the gate selection (zero when dense): on a GPU the part of it that waits for the vision
    /// stage (the VLA-Pruner's candidate rows) leaves the GPU idle until the decoder's launch.
    pub gate_time: std::time::Duration,
    /// GPU time the decoder's graphs waited for the host (`StageClock::decoder_wait`; part of the LLM stage).
    pub decoder_wait: Option<std::time::Duration>,
    /// This chunk's embeddings (the refresh pass reuses them: the vision encoders always run dense).
    pub embeddings: Embeddings,
}

fn needs_signals_from_serve(p: &Provenance) -> bool {
    !matches!(p, Provenance::Clean)
}

/// The dense pass over `emb` that yields fresh products (the refresh of DESIGN §6 step 2): signals for every
/// patch and, under reuse, the KV base of S. `role`: the stream it runs on (the off-path refresh worker passes
/// `StreamRole::Refresh`; the serve path `Serve`).
pub fn refresh_products(
    policy: &OftPolicy,
    cfg: &SkipConfig,
    emb: &Embeddings,
    version: u64,
    role: StreamRole,
) -> Result<Products, InferError> {
    let layers = policy.info().layers;
    let span = span_for(&emb.layout, cfg.views);
    let spec = signal_spec(&emb.layout, span, cfg.signal_layers(layers));
    let collect = (cfg.mechanism == Mechanism::Reuse).then_some(span);
    // Its actions are discarded: nothing past the last layer's attention is computed (`LlmPlan::outputs`).
    let plan = dense_plan(&emb.layout, Some(spec), collect).with_outputs(0..0);
    let out = policy.llm_on(emb, &plan, None, role)?;
    let signals = out.signals.unwrap_or_else(|| GateSignals::zeros(span.len, true));
    let kv = match collect {
        Some(span) => Some(
            KvBase::from_rows(span, out.kv, layers, version)
                .ok_or_else(|| InferError::Plan { message: "the refresh pass did not cover the whole span".into() })?,
        ),
        None => None,
    };
    Ok(Products { signals, kv, version })
}

/// The pixel term: per patch of S, the cosine of the current views (`cur`, u8 S×S×3 each: S's views, as
/// `pixel_views` makes them) against the previous chunk's.
fn pixel_signal(cur: &[Vec<u8>], prev: Option<&Vec<Vec<u8>>>, size: usize, patch: usize) -> Option<Vec<f32>> {
    let prev = prev.filter(|p| p.len() >= cur.len())?;
    let mut out = Vec::new();
    for (c, p) in cur.iter().zip(prev) {
        out.extend(patch_cosine(c, p, size, size, patch)?);
    }
    Some(out)
}

/// The first `views` views after preprocessing, u8 S×S×3 each, cropped on the host (`prepare_image`): resize and
/// TF centre crop as the embedding stage does them.
pub fn host_cropped_views(
    policy: &OftPolicy,
    input: &PolicyInput<'_>,
    views: usize,
) -> Result<Vec<Vec<u8>>, InferError> {
    let info = policy.info();
    (input.views.iter().take(views).enumerate())
        .map(|(i, v)| Ok(prepare_image(i, v, info.image_size, info.center_crop)?.to_vec_u8()?))
        .collect()
}

/// The cropped u8 views VLA-Cache's pixel term compares (S×S×3 each): the first `views`, those S covers (the
/// primary view alone under `--skip-views primary`; the other one's crop would be host time for nothing). On the
/// CPU, the embeddings' own. On a GPU the crop runs inside the embedding graph, and copying it back waits for the
/// whole vision stage (≈ 2.5 ms for OFT-7B), so the pixel term, the gate and the decoder's launch would follow it
/// with the GPU idle; the host crop is the same op bit for bit (the CPU and CUDA crops both reproduce
/// TensorFlow's golden hash, kernels' image tests; tests/skip_mechanisms.rs compares it with the graph's), made
/// while the vision graph runs. That host work must end before the vision stage does, or the decoder's launch
/// waits for it: one thread, no pool to wake after the robot's idle window.
pub fn pixel_views(
    policy: &OftPolicy,
    emb: &Embeddings,
    input: &PolicyInput<'_>,
    views: usize,
) -> Result<Vec<Vec<u8>>, InferError> {
    // The embedding graph leaves its views untapped (`OftPolicy::embed`): then the host crops them.
    if !emb.views.is_empty() && emb.views.iter().all(|v| v.image.device().is_cpu()) {
        return emb.views.iter().take(views).map(|v| Ok(v.image.to_vec_u8()?)).collect();
    }
    // A view of another size resized on the host before the upload: crop that copy, not a second resize (the same
    // bytes: `prepare_image` is this resize and this crop); any other view as `host_cropped_views` makes it.
    let info = policy.info();
    (input.views.iter().take(views).enumerate())
        .map(|(i, v)| {
            Ok(match emb.host_resized.get(i) {
                Some(Some(r)) if info.center_crop => center_crop_view(i, r)?.to_vec_u8()?,
                Some(Some(r)) => r.to_vec_u8()?,
                _ => prepare_image(i, v, info.image_size, info.center_crop)?.to_vec_u8()?,
            })
        })
        .collect()
}

fn gate_err(e: GateError) -> InferError {
    InferError::Plan { message: e.to_string() }
}

/// The deferred VLA-Pruner serve (a deletion from layer p > 0, no signals read back): the candidates and the
/// fetch of their projector rows first (the rows wait for the vision stage; `start_candidate_rows`), then the
/// decoder with a placeholder kept set of the same size, whose layers before p compute every row and go to the
/// GPU as their own graph while the rows come back and `pruner_pick`'s diversity filter chooses the real set
/// (`OftPolicy::llm_deferred`). The same picks and the same decoder output as choosing first
/// (tests/skip_mechanisms.rs). Returns the output, the kept patches and the gate's host time (candidates, rows,
/// filter).
fn serve_pruner_deferred(
    policy: &OftPolicy,
    cfg: &SkipConfig,
    emb: &Embeddings,
    span: SkipSpan,
    inputs: &GateInputs<'_>,
    k: usize,
) -> Result<(crate::model::LlmOutput, Vec<usize>, std::time::Duration), InferError> {
    let t0 = std::time::Instant::now();
    let n = inputs.signals.action_attn.len();
    let k = k.min(n);
    let cands = pruner_candidates(inputs, n, k).map_err(gate_err)?;
    let plan_for = |kept: &[usize]| {
        sparse_plan(&emb.layout, span, kept, cfg.mechanism, cfg.from_layer(), None, None)
            .with_outputs(emb.layout.head_rows.clone())
    };
    let skipped_for = |kept: &[usize]| plan_for(kept).skip.map(|s| s.skipped).unwrap_or_default();
    let placeholder: Vec<usize> = (0..k).collect();
    if cands.len() <= k {
        // Nothing to filter: the candidates are the kept set. Still the deferred pair of graphs, so that a serve
        // with nothing to filter (the skip warm-up's black frames, whose two top-k sets coincide) captures what the
        // filtering serves replay.
        let skipped = skipped_for(&cands);
        let out = policy.llm_deferred(emb, &plan_for(&placeholder), || Ok(skipped))?;
        return Ok((out, cands, t0.elapsed()));
    }
    // On CUDA (unless `CLEANGATE_PRUNER_SIDE_ROWS=0`) the rows come back on the side stream while the first graph is
    // queued; otherwise they are on the host already.
    let mut pending = Some(start_candidate_rows(emb, span, &cands)?);
    let mut gate_time = t0.elapsed();
    let mut kept = Vec::new();
    let out = policy.llm_deferred(emb, &plan_for(&placeholder), || {
        let t1 = std::time::Instant::now();
        let rows = pending.take().ok_or_else(|| InferError::Plan { message: "candidate rows taken twice".into() })?;
        let (rows, dim) = rows.wait()?;
        kept = pruner_pick(&cands, &rows, dim, k).map_err(gate_err)?;
        gate_time += t1.elapsed();
        Ok(skipped_for(&kept))
    })?;
    Ok((out, kept, gate_time))
}

/// Serves one chunk with `cfg` and updates `state`. `version` of the returned chunk says which products
/// were read.
pub fn serve_chunk(
    policy: &OftPolicy,
    cfg: &SkipConfig,
    state: &mut SkipSession,
    input: &PolicyInput<'_>,
) -> Result<ChunkOutput, InferError> {
    let info = policy.info();
    // While this lives, a refresh pass on the refresh stream holds its next segment back (DESIGN §6: the
    // refresh runs in the actuation slack, never on the critical path).
    let _serving = policy.device().serve_guard();
    let mut clock = StageClock::start(policy.device());
    let index = state.chunk_index;
    let kind = match (cfg.mechanism, &state.active) {
        (Mechanism::Dense, _) | (_, None) => ServeKind::Dense,
        _ => serve_kind(&cfg.provenance, index),
    };
    // The base a reuse serve splices: its copy into the decoder's staging buffer is queued once the vision
    // stage is (the copy's 64 calls must not hold that launch back), after what the serve stream held before it.
    let prestage = match (state.active.as_ref().and_then(|a| a.kv.as_ref()), kind, cfg.mechanism) {
        (Some(kv), ServeKind::Sparse, Mechanism::Reuse) if prestage_enabled() => {
            policy.device().mark(StreamRole::Serve)?.map(|before| (kv, before)) // no mark on the CPU
        }
        _ => None,
    };
    crate::model::upload_trace::mark("serve_setup");
    let emb = policy.embed_marked(input, &mut || clock.uploaded())?;
    clock.embedded();
    if let Some((kv, before)) = &prestage {
        policy.prestage_kv(kv, before)?;
    }
    let span = span_for(&emb.layout, cfg.views);
    let layers = info.layers;
    let patch = (info.image_size as f64 / (info.patches_per_view as f64).sqrt()).round() as usize;
    // The pixel term feeds only the VLA-Cache gate (256 patch cosines a view of S, on the host): its views are
    // made once per serve, for this serve and the next one's, while the GPU runs the vision stage.
    let span_views = span.len / info.patches_per_view.max(1);
    let cur_views = match cfg.gate {
        GateFamily::VlaCache(_) => Some(pixel_views(policy, &emb, input, span_views)?),
        _ => None,
    };
    let pixel = match (kind, &cur_views) {
        (ServeKind::Sparse, Some(cur)) => pixel_signal(cur, state.prev_views.as_ref(), info.image_size, patch),
        _ => None,
    };
    let mut kv_version = None;
    let mut gate_time = std::time::Duration::ZERO;
    // The head reads only these rows of the decoder's output: the last layer computes no others past its
    // attention (`LlmPlan::outputs`; H100, session 26: the dense decoder −0.11 ms, the sparse ones 0 to −0.07).
    let head_rows = emb.layout.head_rows.clone();
    let (out, kept_tokens, version, consistency_score) = match kind {
        ServeKind::Dense if cfg.mechanism == Mechanism::Dense => {
            let out = policy.llm(&emb, &LlmPlan::for_head(&emb.layout), None)?;
            (out, span.len, index, None)
        }
        ServeKind::Dense => {
            // Seeds (or, for anchors, re-seeds) the signals and the base on the critical path.
            let spec = signal_spec(&emb.layout, span, cfg.signal_layers(layers));
            let collect = (cfg.mechanism == Mechanism::Reuse).then_some(span);
            let plan = dense_plan(&emb.layout, Some(spec), collect).with_outputs(head_rows);
            let mut out = policy.llm(&emb, &plan, None)?;
            let signals = out.signals.take().unwrap_or_else(|| GateSignals::zeros(span.len, true));
            let kv = match collect {
                Some(s) => KvBase::from_rows(s, std::mem::take(&mut out.kv), layers, index),
                None => None,
            };
            state.install(Products { signals, kv, version: index });
            (out, span.len, index, None)
        }
        ServeKind::Sparse => {
            let k = cfg.kept(span.len);
            let Some(active) = state.active.as_ref() else {
                return Err(InferError::Plan { message: "sparse serve without active products".into() });
            };
            let guide = state.prior.guide();
            let inputs = GateInputs {
                signals: &active.signals,
                pixel: pixel.as_deref(),
                prior_guide: guide.as_deref().filter(|_| matches!(cfg.gate, GateFamily::VlaPruner)),
                embeddings: None,
                patches_per_view: info.patches_per_view,
            };
            let want_signals = needs_signals_from_serve(&cfg.provenance);
            let accumulate = cfg.mechanism == Mechanism::Reuse && cfg.kv == KvProvenance::Accumulated;
            // A pruned VLA-Pruner serve whose first layers compute every row (`vp+refresh`: delete from layer 3,
            // nothing read back) chooses its kept set while those layers run: its candidates' rows wait for the
            // vision stage, and the diversity filter and the decoder's launch after them would idle the GPU.
            let deferred = matches!(cfg.gate, GateFamily::VlaPruner)
                && cfg.mechanism == Mechanism::Delete
                && cfg.from_layer() > 0
                && !want_signals;
            let (mut out, kept) = if deferred {
                let (out, kept, t) = serve_pruner_deferred(policy, cfg, &emb, span, &inputs, k)?;
                gate_time = t;
                (out, kept)
            } else {
                let gate_t0 = std::time::Instant::now();
                let kept = match cfg.gate {
                    // Only the VLA-Pruner diversity filter reads visual embeddings, on the host, and only its
                    // candidates' rows (≤ 2k of |S|): on a GPU a gather of those rows comes back, where the span's
                    // 256 × 4096 (≈ 1 ms of copy and conversion between the vision stage and the decoder) did.
                    GateFamily::VlaPruner => select_pruner(&inputs, k, |cands| {
                        candidate_rows(&emb, span, cands).map_err(|e| GateError::Embeddings { message: e.to_string() })
                    }),
                    _ => select_kept(&cfg.gate, &inputs, k),
                }
                .map_err(gate_err)?;
                gate_time = gate_t0.elapsed();
                let spec = want_signals.then(|| signal_spec(&emb.layout, span, cfg.signal_layers(layers)));
                let plan = sparse_plan(
                    &emb.layout,
                    span,
                    &kept,
                    cfg.mechanism,
                    cfg.from_layer(),
                    spec,
                    accumulate.then_some(span),
                )
                .with_outputs(head_rows);
                if cfg.mechanism == Mechanism::Reuse {
                    kv_version = active.kv.as_ref().map(|b| b.version);
                }
                (policy.llm(&emb, &plan, active.kv.as_ref())?, kept)
            };
            let version = active.version;
            let consistency_score = match (&cfg.provenance, out.signals.as_ref()) {
                (Provenance::Trigger(_), Some(obs)) => Some(consistency(&active.signals.prefill, &obs.prefill, &kept)),
                _ => None,
            };
            if accumulate {
                if let Some(base) = state.active.as_mut().and_then(|a| a.kv.as_mut()) {
                    base.apply(&out.kv)?;
                }
            }
            if want_signals {
                if let (Some(sig), Some(active)) = (out.signals.take(), state.active.take()) {
                    // The self-harvested gate: the next serve reads what this sparse forward saw.
                    state.install(Products { signals: sig, kv: active.kv, version: index });
                }
            }
            (out, kept.len(), version, consistency_score)
        }
    };
    clock.decoded();
    let normalized_actions = policy.head_of(&out, emb.layout.head_rows.clone())?;
    let actions = policy.unnormalize(&normalized_actions);
    let decoder_wait = clock.decoder_wait(&policy.take_decoder_launch_waits());
    let timings = clock.finish();
    let wants = cfg.mechanism != Mechanism::Dense
        && wants_refresh(&cfg.provenance, cfg.kv, cfg.mechanism == Mechanism::Reuse, kind, consistency_score);
    let mut emb = emb;
    if wants {
        emb.served = policy.device().mark(StreamRole::Serve)?; // served(t): the refresh over emb waits on this
    }
    state.prev_views = cur_views;
    state.chunk_index += 1;
    Ok(ChunkOutput {
        output: PolicyOutput {
            actions,
            normalized_actions,
            input_ids: emb.input_ids.clone(),
            prompt_tokens: emb.layout.prompt_tokens(),
            timings,
        },
        kind,
        kept_tokens,
        span_len: span.len,
        version,
        wants_refresh: wants,
        consistency: consistency_score,
        kv_version,
        gate_time,
        decoder_wait,
        embeddings: emb,
    })
}

/// Installs refresh products into the session (on the serve path in this form; the refresh engine swaps
/// them in at the chunk boundary). Under accumulated KV the refresh provides signals only, and the base
/// keeps accumulating.
///
/// Returns the KV base the session no longer holds (the previous active one, or under accumulated KV the
/// refresh's own), for the caller to release off the serve path: on CUDA a base is 64 device buffers, and
/// freeing them costs host time before the next serve's first launch (`Engine::serve` hands it to the
/// refresh worker).
#[must_use = "the retired base is freed where it is dropped; drop it off the serve path"]
pub fn install_refresh(cfg: &SkipConfig, state: &mut SkipSession, fresh: Products) -> Option<KvBase> {
    let keep_base = cfg.mechanism == Mechanism::Reuse && cfg.kv == KvProvenance::Accumulated;
    let keep_gate = matches!(cfg.provenance, Provenance::SelfHarvested);
    let (prev_signals, prev_kv) = match state.active.take() {
        Some(p) => (Some(p.signals), p.kv),
        None => (None, None),
    };
    let (kv, retired) = match (keep_base, prev_kv) {
        (true, Some(prev)) => (Some(prev), fresh.kv),
        (_, prev) => (fresh.kv, prev),
    };
    match (keep_gate, prev_signals) {
        // `self` gate with a fresh base: the refresh contributes the base only.
        (true, Some(signals)) => state.active = Some(Products { signals, kv, version: fresh.version }),
        _ => state.install(Products { signals: fresh.signals, kv, version: fresh.version }),
    }
    retired
}
