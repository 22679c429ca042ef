//! Gate families (DESIGN §5): which k patches of the skippable span S are kept. Every family ends in the
//! rule "keep the top k by score; ties to the lower position" (`cleangate_kernels::topk::topk_cpu`).
//!   attention : top-k of action-attn (the paper's pure-attention gate).
//!   vla-cache : the pixel-static set (cos ≥ 0.996, the 150 most similar per camera) minus the
//!               text-attn top-100 per camera is "reusable"; every other patch ranks above every
//!               reusable one, and inside each group text-attn orders them (baselines.md §1).
//!   vla-pruner: top-k of prefill ∪ top-k of the smoothed action prior; if the union exceeds k, greedy
//!               max–min diversity on the projector outputs picks k (baselines.md §2).
//! Indices returned are into S (0..|S|), ascending.

use cleangate_kernels::topk::topk_cpu;

use super::pruner::max_min_diversity;
use super::signals::GateSignals;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VlaCacheParams {
    pub static_threshold: f32,
    pub static_top: usize,
    pub task_top: usize,
}

impl Default for VlaCacheParams {
    fn default() -> Self {
        VlaCacheParams { static_threshold: 0.996, static_top: 150, task_top: 100 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GateFamily {
    Attention,
    VlaCache(VlaCacheParams),
    VlaPruner,
}

impl GateFamily {
    pub fn name(&self) -> &'static str {
        match self {
            GateFamily::Attention => "attention",
            GateFamily::VlaCache(_) => "vla-cache",
            GateFamily::VlaPruner => "vla-pruner",
        }
    }
}

impl std::str::FromStr for GateFamily {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "attention" => Ok(GateFamily::Attention),
            "vla-cache" => Ok(GateFamily::VlaCache(VlaCacheParams::default())),
            "vla-pruner" => Ok(GateFamily::VlaPruner),
            o => Err(format!("unknown gate `{o}`: use attention, vla-cache or vla-pruner")),
        }
    }
}

/// Everything a family may read.
pub struct GateInputs<'a> {
    pub signals: &'a GateSignals,
    /// Per-patch cosine of the current frame against the previous one (|S|); `None` on the first frame.
    pub pixel: Option<&'a [f32]>,
    /// VLA-Pruner's smoothed action prior (|S|); `None` until its history is full.
    pub prior_guide: Option<&'a [f32]>,
    /// Projector outputs of the S rows, (|S|, dim) row-major, for the diversity filter.
    pub embeddings: Option<(&'a [f32], usize)>,
    pub patches_per_view: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GateError {
    #[error("gate {family}: signal `{signal}` has {found} entries, expected {expected}")]
    SignalLength { family: &'static str, signal: &'static str, expected: usize, found: usize },
    #[error("gate vla-pruner needs the projector outputs of the skippable patches for its diversity filter")]
    MissingEmbeddings,
    #[error("gate vla-pruner could not read its candidates' projector outputs: {message}")]
    Embeddings { message: String },
}

fn check(family: &'static str, signal: &'static str, v: &[f32], n: usize) -> Result<(), GateError> {
    if v.len() != n {
        return Err(GateError::SignalLength { family, signal, expected: n, found: v.len() });
    }
    Ok(())
}

/// `topk_cpu`'s indices as usize.
fn as_usize(v: Vec<i32>) -> Vec<usize> {
    v.into_iter().map(|i| i as usize).collect()
}

/// Indices into S of the k kept patches, ascending.
pub fn select_kept(family: &GateFamily, inp: &GateInputs<'_>, k: usize) -> Result<Vec<usize>, GateError> {
    let n = inp.signals.action_attn.len();
    let k = k.min(n);
    match family {
        GateFamily::Attention => {
            check("attention", "action-attn", &inp.signals.action_attn, n)?;
            Ok(as_usize(topk_cpu(&inp.signals.action_attn, k)))
        }
        GateFamily::VlaCache(p) => {
            let text = &inp.signals.text_attn;
            check("vla-cache", "text-attn", text, n)?;
            let reusable = vla_cache_reusable(p, text, inp.pixel, inp.patches_per_view, n)?;
            let score: Vec<f32> = text.iter().zip(&reusable).map(|(&t, &r)| if r { t } else { t + 2.0 }).collect();
            Ok(as_usize(topk_cpu(&score, k)))
        }
        GateFamily::VlaPruner => select_pruner(inp, k, |cands| {
            let (emb, dim) = inp.embeddings.ok_or(GateError::MissingEmbeddings)?;
            if emb.len() < n * dim {
                let message = format!("{} values for {n} patches of {dim}", emb.len());
                return Err(GateError::Embeddings { message });
            }
            Ok((cands.iter().flat_map(|&c| emb[c * dim..(c + 1) * dim].iter().copied()).collect(), dim))
        }),
    }
}

/// VLA-Pruner's candidates: the prefill top-k ∪ (once its history is full) the smoothed action prior's top-k,
/// ascending.
pub fn pruner_candidates(inp: &GateInputs<'_>, n: usize, k: usize) -> Result<Vec<usize>, GateError> {
    check("vla-pruner", "prefill", &inp.signals.prefill, n)?;
    let mut union = as_usize(topk_cpu(&inp.signals.prefill, k));
    if let Some(g) = inp.prior_guide {
        check("vla-pruner", "action prior", g, n)?;
        union.extend(as_usize(topk_cpu(g, k)));
        union.sort_unstable();
        union.dedup();
    }
    Ok(union)
}

/// The `vla-pruner` family with the projector outputs read for its candidates only (`inp.embeddings` is not
/// consulted): `rows_of(c)` returns the rows of the candidate patches `c` (indices into S, ascending; at most
/// 2k of them), |c| × dim row-major, and dim. A GPU serve gathers those rows instead of copying all |S| back
/// (serve.rs). The same picks as over the full rows: the diversity filter reads only candidates' rows, and
/// its ties go to the lower candidate, which the ascending order keeps.
pub fn select_pruner(
    inp: &GateInputs<'_>,
    k: usize,
    rows_of: impl FnOnce(&[usize]) -> Result<(Vec<f32>, usize), GateError>,
) -> Result<Vec<usize>, GateError> {
    let n = inp.signals.action_attn.len();
    let k = k.min(n);
    let cands = pruner_candidates(inp, n, k)?;
    if cands.len() <= k {
        return Ok(cands);
    }
    let (rows, dim) = rows_of(&cands)?;
    pruner_pick(&cands, &rows, dim, k)
}

/// VLA-Pruner's last step: the max–min diversity filter over the candidates `cands` (more than `k`), whose
/// projector rows are `rows` (|cands| × dim, in the candidates' order). Returns k patches of S, ascending.
pub fn pruner_pick(cands: &[usize], rows: &[f32], dim: usize, k: usize) -> Result<Vec<usize>, GateError> {
    if dim == 0 || rows.len() != cands.len() * dim {
        let message = format!("{} values for {} candidates of {dim}", rows.len(), cands.len());
        return Err(GateError::Embeddings { message });
    }
    let local: Vec<usize> = (0..cands.len()).collect();
    Ok(max_min_diversity(rows, dim, &local, k).into_iter().map(|i| cands[i]).collect())
}

/// VLA-Cache's reusable set over S, per camera: static (cos ≥ threshold, the `static_top` most similar)
/// minus the `task_top` highest text-attn patches.
pub fn vla_cache_reusable(
    p: &VlaCacheParams,
    text: &[f32],
    pixel: Option<&[f32]>,
    per_view: usize,
    n: usize,
) -> Result<Vec<bool>, GateError> {
    let mut reusable = vec![false; n];
    let Some(pix) = pixel else { return Ok(reusable) };
    check("vla-cache", "pixel", pix, n)?;
    let per_view = per_view.max(1);
    for v0 in (0..n).step_by(per_view) {
        let v1 = (v0 + per_view).min(n);
        let mut stat: Vec<usize> = (v0..v1).filter(|&i| pix[i] >= p.static_threshold).collect();
        // most similar first; ties to the lower position
        stat.sort_by(|&a, &b| pix[b].partial_cmp(&pix[a]).unwrap_or(std::cmp::Ordering::Equal).then(a.cmp(&b)));
        stat.truncate(p.static_top);
        let task = topk_cpu(&text[v0..v1], p.task_top.min(v1 - v0));
        let mut is_task = vec![false; v1 - v0];
        for t in task {
            is_task[t as usize] = true;
        }
        for i in stat {
            if !is_task[i - v0] {
                reusable[i] = true;
            }
        }
    }
    Ok(reusable)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sig(action: Vec<f32>, text: Vec<f32>, prefill: Vec<f32>) -> GateSignals {
        GateSignals { action_attn: action, text_attn: text, prefill, from_dense: true }
    }

    #[test]
    fn attention_gate_keeps_the_top_k_with_ties_to_lower_positions() {
        let s = sig(vec![0.1, 0.5, 0.5, 0.2, 0.5], vec![0.0; 5], vec![0.0; 5]);
        let inp = GateInputs { signals: &s, pixel: None, prior_guide: None, embeddings: None, patches_per_view: 5 };
        assert_eq!(select_kept(&GateFamily::Attention, &inp, 2).unwrap(), vec![1, 2]);
        assert_eq!(select_kept(&GateFamily::Attention, &inp, 4).unwrap(), vec![1, 2, 3, 4]);
    }

    #[test]
    fn vla_cache_keeps_moving_and_task_relevant_patches_before_reusable_ones() {
        // 6 patches. Static: 0,1,2,3 (cos ≥ 0.996); moving: 4,5. Task-relevant (top-1 text): 2.
        let p = VlaCacheParams { static_threshold: 0.996, static_top: 150, task_top: 1 };
        let s = sig(vec![0.0; 6], vec![0.1, 0.2, 0.9, 0.3, 0.0, 0.05], vec![0.0; 6]);
        let pix = [1.0, 0.999, 1.0, 0.997, 0.5, 0.2];
        let inp =
            GateInputs { signals: &s, pixel: Some(&pix), prior_guide: None, embeddings: None, patches_per_view: 6 };
        let fam = GateFamily::VlaCache(p);
        // reusable = {0,1,3}; non-reusable {2,4,5} rank first, by text-attn: 2 (0.9), 5 (0.05), 4 (0.0)
        assert_eq!(select_kept(&fam, &inp, 3).unwrap(), vec![2, 4, 5]);
        assert_eq!(select_kept(&fam, &inp, 2).unwrap(), vec![2, 5]);
        // k = 4 takes the best reusable one next: 3 (0.3)
        assert_eq!(select_kept(&fam, &inp, 4).unwrap(), vec![2, 3, 4, 5]);
    }

    #[test]
    fn vla_pruner_unions_prefill_and_prior_then_diversifies() {
        // prefill top-2: {0,1}; prior top-2: {3,4}; union of 4 > k = 2 → diversity on embeddings.
        let s = sig(vec![0.0; 5], vec![0.0; 5], vec![0.9, 0.8, 0.1, 0.0, 0.0]);
        let prior = [0.0, 0.0, 0.1, 0.7, 0.9];
        // rows 0 and 1 identical, 3 identical to 0, 4 orthogonal: the most spread pair is one of {0,1,3} with 4.
        let emb = [1.0, 0.0, 1.0, 0.0, 0.5, 0.5, 1.0, 0.0, 0.0, 1.0];
        let inp = GateInputs {
            signals: &s,
            pixel: None,
            prior_guide: Some(&prior),
            embeddings: Some((&emb, 2)),
            patches_per_view: 5,
        };
        let kept = select_kept(&GateFamily::VlaPruner, &inp, 2).unwrap();
        assert_eq!(kept.len(), 2);
        assert!(kept.contains(&4), "{kept:?}");
        assert!(kept[0] == 0, "ties go to the lower position: {kept:?}");
        // without the prior, the union is the prefill top-k itself
        let inp2 = GateInputs { prior_guide: None, ..inp };
        assert_eq!(select_kept(&GateFamily::VlaPruner, &inp2, 2).unwrap(), vec![0, 1]);
    }

    #[test]
    fn vla_pruner_reads_only_its_candidates_rows_and_picks_as_over_all_rows() {
        // 12 patches of dim 3; prefill top-3 {0, 1, 2}, prior top-3 {7, 9, 11}: 6 candidates for k = 3.
        let n = 12;
        let mut prefill = vec![0.0f32; n];
        prefill[..3].copy_from_slice(&[0.9, 0.8, 0.7]);
        let mut prior = vec![0.0f32; n];
        for (i, v) in [(7, 0.5), (9, 0.6), (11, 0.4)] {
            prior[i] = v;
        }
        let s = sig(vec![0.0; n], vec![0.0; n], prefill);
        let emb: Vec<f32> = (0..n * 3).map(|i| ((i * 7919) % 23) as f32 - 11.0).collect();
        let inp = GateInputs {
            signals: &s,
            pixel: None,
            prior_guide: Some(&prior),
            embeddings: Some((&emb, 3)),
            patches_per_view: n,
        };
        let full = select_kept(&GateFamily::VlaPruner, &inp, 3).unwrap();
        let mut asked = Vec::new();
        let picked = select_pruner(&inp, 3, |c| {
            asked = c.to_vec();
            Ok((c.iter().flat_map(|&i| emb[i * 3..i * 3 + 3].iter().copied()).collect(), 3))
        })
        .unwrap();
        assert_eq!(asked, vec![0, 1, 2, 7, 9, 11]);
        assert_eq!(picked, full);
        assert_eq!(picked.len(), 3);
        // Rows of the wrong size are a typed error, not a panic.
        let short = select_pruner(&inp, 3, |_| Ok((vec![0.0; 5], 3)));
        assert!(matches!(short, Err(GateError::Embeddings { .. })), "{short:?}");
    }

    #[test]
    fn wrong_signal_length_is_a_typed_error() {
        let s = sig(vec![0.0; 3], vec![0.0; 2], vec![0.0; 3]);
        let inp = GateInputs { signals: &s, pixel: None, prior_guide: None, embeddings: None, patches_per_view: 3 };
        assert!(matches!(
            select_kept(&GateFamily::VlaCache(VlaCacheParams::default()), &inp, 1),
            Err(GateError::SignalLength { .. })
        ));
    }
}
