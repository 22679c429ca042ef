//! BOUNDS_Q99 normalisation (reference §2, §4):
//! - proprio: `clip(where(mask, 2·(x − q01)/(q99 − q01 + 1e-8) − 1, x), −1, 1)` (no mask = all dims);
//! - actions: `where(mask, 0.5·(â + 1)·(q99 − q01 + 1e-8) + q01, â)` (LIBERO gripper unmasked).

use super::config::StatBlock;

/// Statistics of one dataset key, checked against the action and proprio sizes.
#[derive(Debug, Clone)]
pub struct Normalizer {
    pub key: String,
    pub action_q01: Vec<f32>,
    pub action_q99: Vec<f32>,
    pub action_mask: Vec<bool>,
    pub proprio_q01: Vec<f32>,
    pub proprio_q99: Vec<f32>,
    pub proprio_mask: Vec<bool>,
}

impl Normalizer {
    /// Builds from the action and proprio blocks; `Err` names the mismatching field.
    pub fn new(
        key: &str,
        action: &StatBlock,
        proprio: Option<&StatBlock>,
        action_dim: usize,
        proprio_dim: usize,
    ) -> Result<Normalizer, String> {
        let check = |name: &str, v: usize, want: usize| {
            if v == want {
                Ok(())
            } else {
                Err(format!("`{key}.{name}` has {v} values, expected {want}"))
            }
        };
        check("action.q01", action.q01.len(), action_dim)?;
        check("action.q99", action.q99.len(), action_dim)?;
        let action_mask = action.mask.clone().unwrap_or_else(|| vec![true; action_dim]);
        check("action.mask", action_mask.len(), action_dim)?;
        let p = proprio.ok_or_else(|| format!("`{key}` has no proprio statistics"))?;
        check("proprio.q01", p.q01.len(), proprio_dim)?;
        check("proprio.q99", p.q99.len(), proprio_dim)?;
        let proprio_mask = p.mask.clone().unwrap_or_else(|| vec![true; proprio_dim]);
        check("proprio.mask", proprio_mask.len(), proprio_dim)?;
        Ok(Normalizer {
            key: key.to_string(),
            action_q01: action.q01.clone(),
            action_q99: action.q99.clone(),
            action_mask,
            proprio_q01: p.q01.clone(),
            proprio_q99: p.q99.clone(),
            proprio_mask,
        })
    }

    /// Raw proprio (P) → normalised, clipped to [−1, 1].
    pub fn proprio(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let (lo, hi) = (self.proprio_q01[i], self.proprio_q99[i]);
                let n = if self.proprio_mask[i] { 2.0 * (v - lo) / (hi - lo + 1e-8) - 1.0 } else { v };
                n.clamp(-1.0, 1.0)
            })
            .collect()
    }

    /// Normalised actions (chunk·A, chunk-major) → un-normalised.
    pub fn unnormalize_actions(&self, a: &[f32]) -> Vec<f32> {
        let dim = self.action_q01.len();
        a.iter()
            .enumerate()
            .map(|(i, &v)| {
                let d = i % dim;
                if self.action_mask[d] {
                    let (lo, hi) = (self.action_q01[d], self.action_q99[d]);
                    0.5 * (v + 1.0) * (hi - lo + 1e-8) + lo
                } else {
                    v
                }
            })
            .collect()
    }
}
