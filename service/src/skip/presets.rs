//! Named presets for the arms of the study (`--preset NAME`). Each sets a full `SkipConfig`; explicit
//! options given with it override single fields. What each reproduces:
//!
//! | preset        | mechanism | gate       | provenance | KV          | from layer | reproduces |
//! |---------------|-----------|------------|------------|-------------|------------|------------|
//! | `dense`       | dense     | –          | –          | –           | –          | the published policy |
//! | `vc`          | reuse     | vla-cache  | self       | accumulated | s = 2      | VLA-Cache as released: the previous query's attention and cache, no refresh |
//! | `vc+refresh`  | reuse     | vla-cache  | clean      | fresh       | s = 2      | VLA-Cache's selection with the actuation-slack refresh |
//! | `vp`          | delete    | vla-pruner | self       | –           | p = 3      | VLA-Pruner as released: prefill ∪ smoothed action prior from the served forwards |
//! | `vp+refresh`  | delete    | vla-pruner | clean      | –           | p = 3      | VLA-Pruner's selection with the refresh |
//! | `safe`        | delete    | attention  | trigger:0.9| –           | p = 3      | SAFE-Pruner style: self-harvested, a dense pass only when the forecast stops matching |
//! | `anchor2`     | delete    | attention  | anchor:2   | –           | p = 0      | a dense serve on the critical path every 2nd chunk, self-harvested between |
//! | `reuse+refresh` | reuse   | attention  | clean      | fresh       | s = 0      | the paper's system, reuse arm |
//! | `delete+refresh`| delete  | attention  | clean      | –           | p = 0      | the paper's system, deletion arm |
//!
//! All skip at r = 0.9 on the primary camera (26 of 256 patches kept) unless overridden. VLA-Cache's
//! released code grows its reused set over layers 2, 6, 9, 11 with an entropy schedule; here the kept set
//! is fixed from layer s, so that every arm skips the same number of tokens (the study's control).

use super::config::SkipConfig;
use super::gate::{GateFamily, VlaCacheParams};
use super::provenance::{KvProvenance, Provenance};
use super::Mechanism;

pub const PRESETS: [&str; 9] =
    ["dense", "vc", "vc+refresh", "vp", "vp+refresh", "safe", "anchor2", "reuse+refresh", "delete+refresh"];

pub fn preset(name: &str) -> Result<SkipConfig, String> {
    let base = SkipConfig::default();
    let reuse = |gate, provenance, kv, s| SkipConfig {
        mechanism: Mechanism::Reuse,
        gate,
        provenance,
        kv,
        shallow_recompute: s,
        ..base.clone()
    };
    let delete = |gate, provenance, p| SkipConfig {
        mechanism: Mechanism::Delete,
        gate,
        provenance,
        prune_layer: p,
        ..base.clone()
    };
    let vc = GateFamily::VlaCache(VlaCacheParams::default());
    Ok(match name {
        "dense" => base.clone(),
        "vc" => reuse(vc, Provenance::SelfHarvested, KvProvenance::Accumulated, 2),
        "vc+refresh" => reuse(vc, Provenance::Clean, KvProvenance::Fresh, 2),
        "vp" => delete(GateFamily::VlaPruner, Provenance::SelfHarvested, 3),
        "vp+refresh" => delete(GateFamily::VlaPruner, Provenance::Clean, 3),
        "safe" => delete(GateFamily::Attention, Provenance::Trigger(0.9), 3),
        "anchor2" => delete(GateFamily::Attention, Provenance::Anchor(2), 0),
        "reuse+refresh" => reuse(GateFamily::Attention, Provenance::Clean, KvProvenance::Fresh, 0),
        "delete+refresh" => delete(GateFamily::Attention, Provenance::Clean, 0),
        o => return Err(format!("unknown preset `{o}`: use one of {}", PRESETS.join(", "))),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_parses_and_fits_a_four_layer_decoder() {
        for p in PRESETS {
            let c = preset(p).unwrap();
            c.validate(4).unwrap();
        }
        assert!(preset("nope").is_err());
        assert_eq!(preset("vc").unwrap().kv, KvProvenance::Accumulated);
        assert_eq!(preset("vp+refresh").unwrap().provenance, Provenance::Clean);
    }
}
