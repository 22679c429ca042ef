//! Token skipping: the mechanisms (reuse, delete), the skippable span, the gate signals and families, and
//! gate provenance. Exact semantics: DESIGN §4 and §5; the baselines' selection rules:
//! ../shared/reference/baselines.md.
//!
//! This module holds the selection maths only (pure functions over score vectors); the forward that
//! computes kept rows lives in `model::llama`, the scheduling of dense passes in `engine`.

pub mod candidate_rows;
pub mod config;
pub mod gate;
pub mod pixel;
pub mod plan;
pub mod presets;
pub mod provenance;
pub mod pruner;
pub mod serve;
pub mod signals;

pub use config::SkipConfig;
pub use gate::{select_kept, GateFamily, GateInputs};
pub use provenance::{KvProvenance, Provenance};
pub use signals::{GateSignals, SignalLayers};

/// How skipped visual tokens are treated in the LLM (DESIGN §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mechanism {
    /// Every layer computes all rows.
    Dense,
    /// KV splicing: skipped rows carry no hidden state; their keys/values come from the KV base.
    Reuse,
    /// Deletion: skipped rows are removed from layer p on; no K/V exists for them.
    Delete,
}

impl Mechanism {
    pub fn name(self) -> &'static str {
        match self {
            Mechanism::Dense => "dense",
            Mechanism::Reuse => "reuse",
            Mechanism::Delete => "delete",
        }
    }
    /// Wire code (schema response field).
    pub fn code(self) -> u8 {
        match self {
            Mechanism::Dense => 0,
            Mechanism::Reuse => 1,
            Mechanism::Delete => 2,
        }
    }
}

impl std::str::FromStr for Mechanism {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "dense" => Ok(Mechanism::Dense),
            "reuse" => Ok(Mechanism::Reuse),
            "delete" => Ok(Mechanism::Delete),
            o => Err(format!("unknown mechanism `{o}`: use dense, reuse or delete")),
        }
    }
}

/// Which camera patches may be skipped (`--skip-views`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SkipViews {
    /// The 256 primary-camera patches (positions 1..=256): the published protocol.
    Primary,
    /// Both cameras (positions 1..=512).
    All,
}

impl std::str::FromStr for SkipViews {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "primary" => Ok(SkipViews::Primary),
            "all" => Ok(SkipViews::All),
            o => Err(format!("unknown skip views `{o}`: use primary or all")),
        }
    }
}

impl SkipViews {
    pub fn name(self) -> &'static str {
        match self {
            SkipViews::Primary => "primary",
            SkipViews::All => "all",
        }
    }
    /// Number of views whose patches are skippable.
    pub fn views(self) -> usize {
        match self {
            SkipViews::Primary => 1,
            SkipViews::All => 2,
        }
    }
}

/// The skippable span S as sequence positions: `first..first + len`, patches in raster order, views back to
/// back (primary first). `patches_per_view` is 256 for OFT; `first` is 1 (after BOS).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SkipSpan {
    pub first: usize,
    pub len: usize,
}

impl SkipSpan {
    pub fn new(views: SkipViews, first_patch_pos: usize, patches_per_view: usize) -> SkipSpan {
        SkipSpan { first: first_patch_pos, len: views.views() * patches_per_view }
    }
    pub fn positions(&self) -> std::ops::Range<usize> {
        self.first..self.first + self.len
    }
}

/// k = ⌈(1 − r)·|S|⌉ kept patches of S for skip ratio r ∈ [0, 0.99] (r = 0.9 on 256 keeps 26).
/// The small slack absorbs binary rounding of r (0.3·256 = 76.8000…01 must give 77, 0.25·256 = 64 exactly).
pub fn kept_count(skip_ratio: f64, span_len: usize) -> usize {
    let x = (1.0 - skip_ratio) * span_len as f64;
    let k = (x - 1e-9).ceil().max(0.0) as usize;
    k.min(span_len)
}

/// Parses and checks a skip ratio (`--skip-ratio`).
pub fn parse_skip_ratio(s: &str) -> Result<f64, String> {
    let r: f64 = s.parse().map_err(|_| format!("skip ratio `{s}` is not a number"))?;
    if !(0.0..=0.99).contains(&r) {
        return Err(format!("skip ratio {r} is outside [0, 0.99]"));
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_count_matches_the_published_protocol() {
        assert_eq!(kept_count(0.9, 256), 26);
        assert_eq!(kept_count(0.0, 256), 256);
        assert_eq!(kept_count(0.5, 256), 128);
        assert_eq!(kept_count(0.7, 256), 77);
        assert_eq!(kept_count(0.97, 256), 8);
        assert_eq!(kept_count(0.99, 256), 3);
        assert_eq!(kept_count(0.75, 256), 64);
        assert_eq!(kept_count(0.9, 512), 52);
    }

    #[test]
    fn skip_ratio_is_range_checked() {
        assert!(parse_skip_ratio("0.9").is_ok());
        assert!(parse_skip_ratio("1.0").is_err());
        assert!(parse_skip_ratio("-0.1").is_err());
        assert!(parse_skip_ratio("x").is_err());
    }

    #[test]
    fn span_positions() {
        assert_eq!(SkipSpan::new(SkipViews::Primary, 1, 256).positions(), 1..257);
        assert_eq!(SkipSpan::new(SkipViews::All, 1, 256).positions(), 1..513);
    }
}
