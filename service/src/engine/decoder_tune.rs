//! The decoder's cuBLASLt algorithms chosen by timing the whole captured decoder of a serve shape, one GEMM shape
//! at a time (`cleangate_kernels::algo_search::coordinate_descent`), as the vision stage's are
//! (`OftPolicy::tune_vision_gemms`).
//!
//! Why: each GEMM's candidates are first timed alone after an L2 flush (`Blas::tune`). At the sparse serves'
//! row counts the best two of them often come within 1–3 % of each other there, so the pick flips between
//! processes, and the decoder stage flips with it: H100, session 28, delete primary r = 0.9 at 8.31–8.42 ms with
//! the 375-row down-projection split 2 ways, 8.49–8.62 with it unsplit. Timing the finalists as graphs of 8
//! launches (`CLEANGATE_ACC_GEMM_GRAPH=1`) did not separate them (session 29). Here each finalist is timed as
//! the decoder stage of real sparse serves, with the previous layer's kernels around it. Measured on the H100
//! (session 29): no gain either, so it is off (`decoder_tune_default`).
//!
//! The finalists of a shape (`Blas::finalists`): the current pick, then the candidates within `WINDOW` of the
//! alone-fastest (or, for a shape never timed alone, the heuristic's own in order), at most `FINALISTS`. A
//! finalist replaces the pick only if the decoder stage gets `MARGIN` faster. Each measurement is one untimed
//! serve (it captures the graph again after a change) and then the median decoder stage (GPU events) of `RUNS`
//! serves of the same kept count. The session's products are not refreshed in between: the gate, and so the
//! kept set, stay as they are.

use std::time::{Duration, Instant};

use cleangate_kernels::algo_search::{coordinate_descent, TuneReport};

use crate::model::gpu_llm_gemms::DecoderGemm;
use crate::model::{InferError, OftPolicy, PolicyInput};
use crate::skip::serve::{serve_chunk, SkipSession};
use crate::skip::SkipConfig;

/// Finalists: the alone-timed candidates within this fraction of the fastest, at most `FINALISTS` a shape.
pub const WINDOW: f32 = 0.08;
pub const FINALISTS: usize = 4;
/// Serves timed per measurement, and the decoder-stage gain a finalist needs to replace the pick.
pub const RUNS: usize = 5;
pub const MARGIN: f64 = 0.005;
/// A shape that fewer layers run moves the stage too little to rank (the last layer's trimmed rows).
const MIN_LAYERS: usize = 2;

/// What the search did: the shapes it ranked, each one's finalists (ranks; the starting pick first), the search's
/// report (decoder stage ms with the starting picks and the chosen ones), and how long it took.
#[derive(Debug, Clone)]
pub struct DecoderTune {
    pub gemms: Vec<DecoderGemm>,
    pub finalists: Vec<Vec<usize>>,
    pub report: TuneReport,
    pub took: Duration,
}

impl DecoderTune {
    /// The rank each shape ends at.
    pub fn chosen(&self) -> Vec<usize> {
        self.finalists.iter().zip(&self.report.picks).map(|(f, &p)| f[p]).collect()
    }

    /// One line: the stage before and after, how many shapes moved, and each moved shape's ranks.
    pub fn summary(&self) -> String {
        let moved: Vec<String> = self
            .gemms
            .iter()
            .zip(self.finalists.iter().zip(&self.report.picks))
            .filter(|(_, (_, &p))| p != 0)
            .map(|(g, (f, &p))| format!("{}×{}×{} rank {} → {}", g.shape.t, g.shape.k, g.shape.n, f[0], f[p]))
            .collect();
        format!(
            "decoder stage {:.3} → {:.3} ms ({} of {} GEMM shapes moved{}{}; {:.1} s)",
            self.report.baseline_ms,
            self.report.tuned_ms,
            moved.len(),
            self.gemms.len(),
            if moved.is_empty() { "" } else { ": " },
            moved.join(", "),
            self.took.as_secs_f64()
        )
    }
}

/// `CLEANGATE_DECODER_TUNE=1` runs the search at the skip mode's warm-up (and per arm in `oft_serve_gpu --sweep` and
/// `rollout_gpu`). Off: on the H100 (session 29, s29a, on / off alternated twice) no arm's sweep LLM stage moved
/// beyond ±0.05 ms, and with serves back to back its own stage times vary ≈ 3 % between processes, more than the
/// margin, so what it moves is noise.
pub fn decoder_tune_default() -> bool {
    cleangate_kernels::env_switch::env_switch("CLEANGATE_DECODER_TUNE", false)
}

/// Chooses the algorithms of the GEMM shapes the serves of `cfg` run on `input`, continuing `state` (a session
/// past its dense first chunk, so that its serves are the configuration's steady ones), and leaves the choice in
/// place with its graphs captured. None where the decoder is not the captured CUDA one. After an error the
/// starting picks are put back.
pub fn tune_decoder_gemms(
    policy: &OftPolicy,
    cfg: &SkipConfig,
    state: &mut SkipSession,
    input: &PolicyInput<'_>,
) -> Result<Option<DecoderTune>, InferError> {
    let Some(graphs) = policy.decoder_graphs() else { return Ok(None) };
    let t0 = Instant::now();
    // The shape to rank: the kept count of the next serve (its GEMMs are those of the last serve-stream forward).
    let kept = serve_chunk(policy, cfg, state, input)?.kept_tokens;
    let all = graphs.serve_gemms(MIN_LAYERS);
    let mut gemms = Vec::new();
    let mut finalists = Vec::new();
    for g in all {
        let f = graphs.finalists(&g, WINDOW, FINALISTS)?;
        if f.len() > 1 {
            gemms.push(g);
            finalists.push(f);
        }
    }
    let counts: Vec<usize> = finalists.iter().map(|f| f.len()).collect();
    let mut measure = || -> Result<f64, InferError> {
        serve_chunk(policy, cfg, state, input)?; // captures again after a change
        let mut t = Vec::with_capacity(RUNS);
        // Serves of another kept count (an anchor's dense one) are not counted; at most 3× as many are tried.
        for _ in 0..3 * RUNS {
            let out = serve_chunk(policy, cfg, state, input)?;
            if out.kept_tokens == kept {
                t.push(out.output.timings.llm.as_secs_f64() * 1e3);
            }
            if t.len() == RUNS {
                break;
            }
        }
        if t.is_empty() {
            return Err(InferError::Plan { message: "decoder tuning: no serve of the tuned shape".into() });
        }
        t.sort_by(|a, b| a.total_cmp(b));
        Ok(t[t.len() / 2])
    };
    let mut set = |i: usize, r: usize| -> Result<(), InferError> { Ok(graphs.choose(&gemms[i], finalists[i][r])?) };
    let result = coordinate_descent(&counts, MARGIN, 1, &mut set, &mut measure);
    match result {
        Ok(report) => {
            // The last choice may have dropped the graphs: capture them now, not at the first real serve.
            serve_chunk(policy, cfg, state, input)?;
            Ok(Some(DecoderTune { gemms, finalists, report, took: t0.elapsed() }))
        }
        Err(e) => {
            for (g, f) in gemms.iter().zip(&finalists) {
                let _ = graphs.choose(g, f[0]);
            }
            Err(e)
        }
    }
}
