//! One configuration for every arm of the study (DESIGN §4, §5): mechanism, gate family, provenance, KV
//! provenance, skip ratio, skippable views, and the layer skipping starts at. `--mechanism dense` ignores
//! the rest. The named presets of the study live in `presets.rs`.

use super::gate::GateFamily;
use super::provenance::{KvProvenance, Provenance};
use super::signals::SignalLayers;
use super::{kept_count, Mechanism, SkipViews};

#[derive(Debug, Clone, PartialEq)]
pub struct SkipConfig {
    pub mechanism: Mechanism,
    pub gate: GateFamily,
    pub provenance: Provenance,
    pub kv: KvProvenance,
    /// r ∈ [0, 0.99]: k = ⌈(1 − r)·|S|⌉ patches of S are kept.
    pub skip_ratio: f64,
    pub views: SkipViews,
    /// Reuse: layers < s compute every row (`--shallow-recompute s`, VLA-Cache uses 2).
    pub shallow_recompute: usize,
    /// Delete: rows are removed before layer p (`--prune-layer p`, VLA-Pruner uses 3).
    pub prune_layer: usize,
    /// Layers of the attention signals; `None` = the published defaults clamped to the model's depth.
    pub signal_layers: Option<SignalLayers>,
}

impl Default for SkipConfig {
    fn default() -> Self {
        SkipConfig {
            mechanism: Mechanism::Dense,
            gate: GateFamily::Attention,
            provenance: Provenance::Clean,
            kv: KvProvenance::Fresh,
            skip_ratio: 0.9,
            views: SkipViews::Primary,
            shallow_recompute: 0,
            prune_layer: 0,
            signal_layers: None,
        }
    }
}

impl SkipConfig {
    /// The layer at which the mechanism starts skipping.
    pub fn from_layer(&self) -> usize {
        match self.mechanism {
            Mechanism::Reuse => self.shallow_recompute,
            Mechanism::Delete => self.prune_layer,
            Mechanism::Dense => 0,
        }
    }

    /// Kept patches of S for a span of `span_len` patches (all of them when dense).
    pub fn kept(&self, span_len: usize) -> usize {
        match self.mechanism {
            Mechanism::Dense => span_len,
            _ => kept_count(self.skip_ratio, span_len),
        }
    }

    pub fn signal_layers(&self, n_layers: usize) -> SignalLayers {
        self.signal_layers.clone().unwrap_or_else(|| SignalLayers::defaults_for(n_layers))
    }

    /// Checks the config against a decoder of `n_layers` layers.
    pub fn validate(&self, n_layers: usize) -> Result<(), String> {
        if !(0.0..=0.99).contains(&self.skip_ratio) {
            return Err(format!("skip ratio {} is outside [0, 0.99]", self.skip_ratio));
        }
        if self.mechanism != Mechanism::Dense && self.from_layer() >= n_layers {
            return Err(format!(
                "{} starts at layer {} but the decoder has {n_layers} layers (use a smaller --shallow-recompute / --prune-layer)",
                self.mechanism.name(),
                self.from_layer()
            ));
        }
        let l = self.signal_layers(n_layers);
        if l.text >= n_layers
            || l.prefill >= n_layers
            || l.action.as_ref().is_some_and(|v| v.iter().any(|&x| x >= n_layers))
        {
            return Err(format!("a signal layer is outside the decoder's {n_layers} layers"));
        }
        Ok(())
    }

    /// A one-line description for logs and the demo table.
    pub fn describe(&self) -> String {
        match self.mechanism {
            Mechanism::Dense => "dense".into(),
            m => format!(
                "{} r={} views={} gate={} provenance={} kv={} from_layer={}",
                m.name(),
                self.skip_ratio,
                self.views.name(),
                self.gate.name(),
                self.provenance.name(),
                self.kv.name(),
                self.from_layer()
            ),
        }
    }
}
