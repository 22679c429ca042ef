//! The mode options shared by `serve` and `demo`: one configuration surface for every arm of the study
//! (DESIGN §4–§6). `--preset` sets all of them; each explicit option then overrides one field.

use std::time::Duration;

use cleangate_service::engine::{EngineConfig, LateRefresh, RefreshMode, RefreshOptions};
use cleangate_service::skip::presets::{preset, PRESETS};
use cleangate_service::skip::{
    parse_skip_ratio, GateFamily, KvProvenance, Mechanism, Provenance, SkipConfig, SkipViews,
};

#[derive(clap::Args, Debug, Clone)]
pub struct SkipArgs {
    /// A named arm: dense, vc, vc+refresh, vp, vp+refresh, safe, anchor2, reuse+refresh, delete+refresh
    /// (README: "Presets"). Options below override single fields of it.
    #[arg(long)]
    pub preset: Option<String>,
    /// dense: every layer computes every row; reuse: skipped patches' K/V come from the KV base;
    /// delete: skipped patches are removed. [default: dense]
    #[arg(long)]
    pub mechanism: Option<Mechanism>,
    /// Which patches are kept: attention (action-attn top-k), vla-cache, vla-pruner. [default: attention]
    #[arg(long)]
    pub gate: Option<GateFamily>,
    /// Where the gate's attention signals come from: clean (the dense refresh over the previous frame),
    /// self (the previous sparse serve), anchor:N (a dense serve every N chunks), trigger:γ (a dense pass
    /// when the forecast's consistency falls below γ). [default: clean]
    #[arg(long)]
    pub provenance: Option<Provenance>,
    /// Under reuse, the KV base: fresh (from the latest dense pass) or accumulated (each serve writes its
    /// computed rows back). [default: fresh]
    #[arg(long)]
    pub kv: Option<KvProvenance>,
    /// Fraction r of the skippable patches skipped; k = ceil((1-r)·|S|) are kept. [default: 0.9]
    #[arg(long, value_parser = parse_skip_ratio)]
    pub skip_ratio: Option<f64>,
    /// Skippable patches: primary (the primary camera's 256, the published protocol) or all (both cameras).
    /// [default: primary]
    #[arg(long)]
    pub skip_views: Option<SkipViews>,
    /// Reuse: layers below s compute every row (VLA-Cache uses 2). [default: 0]
    #[arg(long)]
    pub shallow_recompute: Option<usize>,
    /// Delete: patches are removed before layer p (VLA-Pruner uses 3). [default: 0]
    #[arg(long)]
    pub prune_layer: Option<usize>,
    /// At a chunk boundary whose refresh has not finished: stale (serve with the current products and count
    /// a late refresh) or wait (wait for it; the wait counts in serve latency).
    #[arg(long, default_value = "stale")]
    pub late_refresh: LateRefresh,
    /// Where the dense refresh pass runs: off-path (refresh worker, during actuation) or on-path (right after
    /// the serve, a baseline that puts its cost on the critical path).
    #[arg(long, default_value = "off-path")]
    pub refresh: RefreshMode,
    /// Stress knob: a random extra delay of up to this many ms before each refresh result is stored.
    #[arg(long, default_value_t = 0, hide = true)]
    pub refresh_jitter_ms: u64,
}

impl SkipArgs {
    /// The preset's name for the metrics header: the preset, or "custom" / "dense".
    pub fn preset_name(&self) -> String {
        match (&self.preset, self.mechanism) {
            (Some(p), _) => p.clone(),
            (None, None) | (None, Some(Mechanism::Dense)) => "dense".into(),
            _ => "custom".into(),
        }
    }

    pub fn skip_config(&self) -> Result<SkipConfig, String> {
        let mut c = match &self.preset {
            Some(p) => preset(p).map_err(|e| format!("{e} (presets: {})", PRESETS.join(", ")))?,
            None => SkipConfig::default(),
        };
        if let Some(m) = self.mechanism {
            c.mechanism = m;
        }
        if let Some(g) = self.gate {
            c.gate = g;
        }
        if let Some(p) = self.provenance {
            c.provenance = p;
        }
        if let Some(k) = self.kv {
            c.kv = k;
        }
        if let Some(r) = self.skip_ratio {
            c.skip_ratio = r;
        }
        if let Some(v) = self.skip_views {
            c.views = v;
        }
        if let Some(s) = self.shallow_recompute {
            c.shallow_recompute = s;
        }
        if let Some(p) = self.prune_layer {
            c.prune_layer = p;
        }
        Ok(c)
    }

    pub fn engine_config(&self, actuation_ms: u64) -> Result<EngineConfig, String> {
        Ok(EngineConfig {
            skip: self.skip_config()?,
            late: self.late_refresh,
            refresh: self.refresh,
            refresh_options: RefreshOptions {
                delay: Duration::ZERO,
                jitter: Duration::from_millis(self.refresh_jitter_ms),
            },
            default_window: Duration::from_millis(actuation_ms.max(1)),
            ..EngineConfig::default()
        })
    }
}
