//! The warm-up of the configured skip mode: a few chunks of a private session on black frames, through the same
//! calls a real session makes (`serve_chunk`, and the refresh pass where the mode asks for one, on the stream it
//! will use), so that the first real sparse serve finds its graphs captured and its GEMMs timed.
//!
//! Why: on a GPU a shape's first forward captures its decoder graphs and times its accumulating GEMMs (the wide
//! search, ≈ 0.15 s a shape on the H100; `cleangate_kernels::cuda::blas::wide_search_default`). The dense warm-up
//! (`warm_up`) covers only the dense shapes, so the first sparse serve after start-up, and the first refresh, paid
//! ≈ 0.3 s more each. Here that happens while the health state still says "warming".
//!
//! Nothing of the private session survives: its products and KV bases are dropped at the end, and the KV staging
//! buffer tells bases apart by a process-unique contents id, so a real session's first base is copied in. CPU:
//! not run (nothing is captured or timed there, and a 7B forward on the CPU is slow).

use std::time::Instant;

use cleangate_kernels::StreamRole;

use super::decoder_tune::{decoder_tune_default, tune_decoder_gemms};
use super::model_slot::{warm_instructions, with_black_input};
use crate::model::{InferError, OftPolicy, PolicyInput};
use crate::skip::serve::{install_refresh, refresh_products, serve_chunk, SkipSession};
use crate::skip::{Mechanism, SkipConfig};

/// What to warm: the engine's skip configuration, and whether its refreshes run on the refresh stream (the
/// off-path worker) or on the serve stream.
#[derive(Debug, Clone)]
pub struct SkipWarmUp {
    pub skip: SkipConfig,
    pub refresh_off_path: bool,
    /// The prompts to warm (each prompt length has its own graphs; none: `DEFAULT_WARM_INSTRUCTION`).
    pub instructions: Vec<String>,
}

/// Chunks of the private session: chunk 0 is dense in every mode; 1 is the first sparse one (after the refresh
/// of 0 where the mode refreshes); 2 reads a base that has been through one sparse chunk (`--kv accumulated`).
const CHUNKS: u64 = 3;

/// Runs the private session (`CHUNKS` chunks on black frames, each refresh run to completion on its stream) once
/// per prompt length of `w.instructions` and returns how many of its chunks were sparse. A dense configuration runs
/// nothing.
pub fn warm_up_skip(policy: &OftPolicy, w: &SkipWarmUp) -> Result<usize, InferError> {
    if w.skip.mechanism == Mechanism::Dense {
        return Ok(0);
    }
    let mut sparse = 0;
    // Quietly: the dense warm-up before this one has said which prompts it left out.
    for instruction in warm_instructions(policy, &w.instructions, false) {
        sparse += with_black_input(policy, &instruction, |input| run_private_session(policy, w, input))?;
    }
    Ok(sparse)
}

fn run_private_session(policy: &OftPolicy, w: &SkipWarmUp, input: &PolicyInput<'_>) -> Result<usize, InferError> {
    let role = if w.refresh_off_path { StreamRole::Refresh } else { StreamRole::Serve };
    let mut state = SkipSession::default();
    let mut sparse = 0;
    for _ in 0..CHUNKS {
        let t = state.chunk_index;
        let out = serve_chunk(policy, &w.skip, &mut state, input)?;
        sparse += usize::from(out.kept_tokens < out.span_len);
        if out.wants_refresh {
            let fresh = refresh_products(policy, &w.skip, &out.embeddings, t, role)?;
            drop(install_refresh(&w.skip, &mut state, fresh));
        }
    }
    // The decoder's GEMM algorithms chosen in the serve's own graph (`CLEANGATE_DECODER_TUNE=1`). A speed-up, not
    // a condition of serving: a failure leaves the alone-timed picks.
    if decoder_tune_default() {
        match tune_decoder_gemms(policy, &w.skip, &mut state, input) {
            Ok(Some(t)) => eprintln!("cleangate: {}", t.summary()),
            Ok(None) => {}
            Err(e) => eprintln!(
                "cleangate: warning: the decoder GEMM search failed ({e}); serving with the GEMMs' alone-timed picks"
            ),
        }
    }
    Ok(sparse)
}

/// `warm_up_skip` on a GPU unless `CLEANGATE_WARM_SKIP=0`, with one line before and one after on stderr. A
/// failure is a warning: the model served the dense warm-up, and a real sparse serve does the same work again (and
/// reports its own error).
pub fn warm_up_skip_logged(policy: &OftPolicy, w: &SkipWarmUp) {
    if w.skip.mechanism == Mechanism::Dense || !policy.device().is_cuda() {
        return;
    }
    // A configuration that does not fit the model is reported by the engine, at every request; nothing to warm.
    if w.skip.validate(policy.info().layers).is_err() {
        return;
    }
    if !cleangate_kernels::env_switch::env_switch("CLEANGATE_WARM_SKIP", true) {
        eprintln!(
            "cleangate: CLEANGATE_WARM_SKIP=0: the skip mode is not warmed; its first sparse serve captures and times"
        );
        return;
    }
    eprintln!("cleangate: warming the {} serve path (captures its graphs, times its GEMMs)…", w.skip.describe());
    let t = Instant::now();
    match warm_up_skip(policy, w) {
        Ok(sparse) => eprintln!(
            "cleangate: skip mode warmed: {CHUNKS} chunks a prompt length ({sparse} sparse in all) in {:.2} s",
            t.elapsed().as_secs_f64()
        ),
        Err(e) => eprintln!(
            "cleangate: warning: warming the skip mode failed ({e}); its first sparse serve will capture and time \
             instead"
        ),
    }
}
