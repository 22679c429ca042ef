//! From a token layout and a gate's kept set to the decoder plan (DESIGN §3, §4): the skippable span S,
//! the signal probes a forward must carry, and the sparse `LlmPlan`.

use crate::model::layout::TokenLayout;
use crate::model::llama::{trim_before_skip, LlmPlan, SkipPlan};

use super::signals::{SignalLayers, SignalSpec};
use super::{Mechanism, SkipSpan, SkipViews};

/// S for this layout: the primary view's patches, or both views'.
pub fn span_for(layout: &TokenLayout, views: SkipViews) -> SkipSpan {
    let first = layout.views.first().map_or(1, |r| r.start);
    let per_view = layout.views.first().map_or(0, |r| r.len());
    SkipSpan { first, len: per_view * views.views().min(layout.views.len()) }
}

/// The probes that give the gate signals over S: action-slot rows, prompt rows, all rows at the prefill layer.
pub fn signal_spec(layout: &TokenLayout, span: SkipSpan, layers: SignalLayers) -> SignalSpec {
    SignalSpec { span, action_rows: layout.action_slots.clone(), prompt_rows: layout.prompt.clone(), layers }
}

/// A dense plan that also emits the signals and (optionally) the KV base of S: what a refresh or a
/// seeding dense serve runs.
pub fn dense_plan(layout: &TokenLayout, signals: Option<SignalSpec>, collect_kv: Option<SkipSpan>) -> LlmPlan {
    LlmPlan { signals, collect_kv, ..LlmPlan::dense(layout.len) }
}

/// The sparse plan: every row is computed up to `from_layer`; from there the patches of S not in `kept`
/// (indices into S) are skipped with `mechanism`.
pub fn sparse_plan(
    layout: &TokenLayout,
    span: SkipSpan,
    kept: &[usize],
    mechanism: Mechanism,
    from_layer: usize,
    signals: Option<SignalSpec>,
    collect_kv: Option<SkipSpan>,
) -> LlmPlan {
    let mut is_kept = vec![false; span.len];
    for &i in kept {
        if i < span.len {
            is_kept[i] = true;
        }
    }
    let skipped: Vec<i32> = (0..span.len).filter(|&i| !is_kept[i]).map(|i| (span.first + i) as i32).collect();
    LlmPlan {
        skip: Some(SkipPlan { mechanism, from_layer, skipped, trim_before: trim_before_skip() }),
        signals,
        collect_kv,
        ..LlmPlan::dense(layout.len)
    }
}
