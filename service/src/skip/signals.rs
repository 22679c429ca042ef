//! Gate signals (DESIGN §5): per-patch scores over the skippable span S, collected from the attention
//! probes of a forward.
//!   action-attn : mass from the 56 action-slot query rows to each patch, averaged over heads, over those
//!                 rows, and over a set of layers (default: all).
//!   text-attn(ℓ): mass from the prompt rows to each patch at layer ℓ (VLA-Cache: ℓ = 15).
//!   prefill(ℓ)  : mass from every computed row to each patch at layer ℓ (VLA-Pruner: ℓ = 2).
//! A dense forward emits them for every patch. A sparse forward emits exactly what it computed: under
//! delete a removed patch has no key column and scores 0 — the blind spot the paper studies.

use std::ops::Range;

use super::SkipSpan;

/// Which layers feed each signal.
#[derive(Debug, Clone, PartialEq)]
pub struct SignalLayers {
    /// Layers averaged for action-attn; `None` = all layers.
    pub action: Option<Vec<usize>>,
    /// Layer of text-attn.
    pub text: usize,
    /// Layer of prefill.
    pub prefill: usize,
}

impl SignalLayers {
    /// The published defaults (text 15, prefill 2), clamped to the model's depth.
    pub fn defaults_for(n_layers: usize) -> SignalLayers {
        let last = n_layers.saturating_sub(1);
        SignalLayers { action: None, text: 15.min(last), prefill: 2.min(last) }
    }
}

/// Signals over S (each `len == span.len`), with where they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct GateSignals {
    pub action_attn: Vec<f32>,
    pub text_attn: Vec<f32>,
    pub prefill: Vec<f32>,
    /// True if the forward that emitted them skipped nothing.
    pub from_dense: bool,
}

impl GateSignals {
    pub fn zeros(n: usize, from_dense: bool) -> GateSignals {
        GateSignals { action_attn: vec![0.0; n], text_attn: vec![0.0; n], prefill: vec![0.0; n], from_dense }
    }
}

/// What a forward must probe and how to fold the probes into `GateSignals`.
#[derive(Debug, Clone)]
pub struct SignalSpec {
    pub span: SkipSpan,
    /// Positions of the action-slot rows.
    pub action_rows: Range<usize>,
    /// Positions of the prompt rows.
    pub prompt_rows: Range<usize>,
    pub layers: SignalLayers,
}

/// Folds per-layer probe matrices into signals. The forward asks `probe_rows(layer, computed)` which query
/// positions to probe at that layer (key positions are always the span), runs attention with that probe,
/// and hands the (rows, |S|) head-averaged matrix to `add`.
pub struct SignalAccumulator {
    spec: SignalSpec,
    n_layers: usize,
    action_sum: Vec<f64>,
    action_layers_seen: usize,
    sig: GateSignals,
}

impl SignalAccumulator {
    pub fn new(spec: SignalSpec, n_layers: usize, from_dense: bool) -> SignalAccumulator {
        let n = spec.span.len;
        SignalAccumulator {
            spec,
            n_layers,
            action_sum: vec![0.0; n],
            action_layers_seen: 0,
            sig: GateSignals::zeros(n, from_dense),
        }
    }

    pub fn spec(&self) -> &SignalSpec {
        &self.spec
    }

    fn action_layer(&self, layer: usize) -> bool {
        match &self.spec.layers.action {
            None => layer < self.n_layers,
            Some(v) => v.contains(&layer),
        }
    }

    /// The query positions to probe at `layer`, given the positions this layer computes (ascending or not).
    /// Empty = no probe needed at this layer.
    pub fn probe_rows(&self, layer: usize, computed: &[i32]) -> Vec<i32> {
        let wanted = |p: i32| {
            let p = p as usize;
            (self.action_layer(layer) && self.spec.action_rows.contains(&p))
                || (layer == self.spec.layers.text && self.spec.prompt_rows.contains(&p))
                || layer == self.spec.layers.prefill
        };
        computed.iter().copied().filter(|&p| wanted(p)).collect()
    }

    /// Adds layer `layer`'s probe: `rows` are the probed query positions (as returned by `probe_rows`),
    /// `probe` is (rows.len(), |S|) row-major, columns in span order.
    pub fn add(&mut self, layer: usize, rows: &[i32], probe: &[f32]) {
        let n = self.spec.span.len;
        debug_assert_eq!(probe.len(), rows.len() * n);
        let mean_over = |sel: &dyn Fn(usize) -> bool| -> Option<Vec<f64>> {
            let mut acc = vec![0.0f64; n];
            let mut count = 0usize;
            for (i, &p) in rows.iter().enumerate() {
                if sel(p as usize) {
                    count += 1;
                    for (a, v) in acc.iter_mut().zip(&probe[i * n..(i + 1) * n]) {
                        *a += *v as f64;
                    }
                }
            }
            (count > 0).then(|| acc.into_iter().map(|a| a / count as f64).collect())
        };
        if self.action_layer(layer) {
            let ar = self.spec.action_rows.clone();
            if let Some(m) = mean_over(&|p| ar.contains(&p)) {
                for (s, v) in self.action_sum.iter_mut().zip(m) {
                    *s += v;
                }
                self.action_layers_seen += 1;
            }
        }
        if layer == self.spec.layers.text {
            let pr = self.spec.prompt_rows.clone();
            if let Some(m) = mean_over(&|p| pr.contains(&p)) {
                self.sig.text_attn = m.into_iter().map(|v| v as f32).collect();
            }
        }
        if layer == self.spec.layers.prefill {
            if let Some(m) = mean_over(&|_| true) {
                self.sig.prefill = m.into_iter().map(|v| v as f32).collect();
            }
        }
    }

    pub fn finish(mut self) -> GateSignals {
        if self.action_layers_seen > 0 {
            let d = self.action_layers_seen as f64;
            self.sig.action_attn = self.action_sum.iter().map(|s| (s / d) as f32).collect();
        }
        self.sig
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skip::{SkipSpan, SkipViews};

    fn spec() -> SignalSpec {
        SignalSpec {
            span: SkipSpan::new(SkipViews::Primary, 1, 4),
            action_rows: 10..12,
            prompt_rows: 6..8,
            layers: SignalLayers { action: None, text: 1, prefill: 0 },
        }
    }

    #[test]
    fn probes_only_the_rows_each_layer_needs() {
        let acc = SignalAccumulator::new(spec(), 2, true);
        let computed: Vec<i32> = (0..13).collect();
        // layer 0: prefill (all rows)
        assert_eq!(acc.probe_rows(0, &computed).len(), 13);
        // layer 1: action rows + prompt rows
        assert_eq!(acc.probe_rows(1, &computed), vec![6, 7, 10, 11]);
    }

    #[test]
    fn folds_means_over_rows_and_layers() {
        let mut acc = SignalAccumulator::new(spec(), 2, true);
        // layer 1 probe rows 6,7,10,11 over 4 patches
        let rows = [6, 7, 10, 11];
        let probe = [
            0.1, 0.2, 0.3, 0.4, // 6
            0.3, 0.2, 0.1, 0.0, // 7
            1.0, 0.0, 0.0, 0.0, // 10
            0.0, 1.0, 0.0, 0.0, // 11
        ];
        acc.add(1, &rows, &probe);
        let s = acc.finish();
        assert_eq!(s.text_attn, vec![0.2, 0.2, 0.2, 0.2]);
        assert_eq!(s.action_attn, vec![0.5, 0.5, 0.0, 0.0]);
    }
}
