//! Timing experiments that leave kinds of launches out of a captured graph, so that a stage's drop against a run
//! without them is what those launches cost inside the graph (beside their neighbours, overlapped by
//! programmatic dependent launch), where ncu times each kernel alone. The outputs are wrong while one is set, and
//! a warning says so once.
//!
//! - `CLEANGATE_DECODER_ABLATE=` any of `DECODER_KINDS`, comma-separated: the decoder graphs of plans without
//!   probed rows (the sparse serves; the dense passes that harvest the gate's signals keep every launch, so the
//!   gate still sees real signals). `norm` is both norms of every layer (the final norm stays); `rope` stays where
//!   its launch also collects K/V rows; `flash` is the unprobed attention launches.
//! - `CLEANGATE_VISION_ABLATE=` any of `VISION_KINDS`: every ViT block of the embedding graph. `norm` is the
//!   residual + LayerNorm launches after attention and after the MLP.

/// The decoder's launch kinds.
pub const DECODER_KINDS: [&str; 8] = ["flash", "rope", "norm", "swiglu", "qkv", "o", "gate_up", "down"];
/// A ViT block's launch kinds.
pub const VISION_KINDS: [&str; 6] = ["flash", "norm", "qkv", "proj", "fc1", "fc2"];

/// The kinds of launch a graph leaves out (a set of names from one kind list).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Ablation(Vec<&'static str>);

impl Ablation {
    /// The comma-separated kinds of `value` ("" or "0": none), each one of `kinds`; `var` names the setting.
    pub fn parse(var: &str, value: &str, kinds: &[&'static str]) -> Result<Ablation, String> {
        let mut out = Vec::new();
        for part in value.split(',').map(str::trim).filter(|p| !p.is_empty() && *p != "0") {
            match kinds.iter().find(|k| **k == part) {
                Some(k) if !out.contains(k) => out.push(*k),
                Some(_) => {}
                None => return Err(format!("{var}: unknown launch kind {part:?} (want any of {})", kinds.join(", "))),
            }
        }
        Ok(Ablation(out))
    }

    /// Whether launches of `kind` are left out.
    pub fn has(&self, kind: &str) -> bool {
        self.0.contains(&kind)
    }

    pub fn any(&self) -> bool {
        !self.0.is_empty()
    }

    /// `var` from the environment, over `kinds`: a bad value is a warning and leaves nothing out.
    fn from_env(var: &str, kinds: &[&'static str], stage: &str) -> Ablation {
        let Ok(v) = std::env::var(var) else { return Ablation::default() };
        match Ablation::parse(var, &v, kinds) {
            Ok(a) => {
                if a.any() {
                    eprintln!(
                        "cleangate: warning: {var}={v}: the {stage} leaves those launches out; its outputs are wrong \
                         (a timing experiment only)"
                    );
                }
                a
            }
            Err(w) => {
                eprintln!("cleangate: warning: {w}; nothing is left out");
                Ablation::default()
            }
        }
    }

    /// `CLEANGATE_DECODER_ABLATE` (read once).
    pub fn decoder() -> &'static Ablation {
        static A: std::sync::OnceLock<Ablation> = std::sync::OnceLock::new();
        A.get_or_init(|| Ablation::from_env("CLEANGATE_DECODER_ABLATE", &DECODER_KINDS, "sparse serves' decoder"))
    }

    /// `CLEANGATE_VISION_ABLATE` (read once).
    pub fn vision() -> &'static Ablation {
        static A: std::sync::OnceLock<Ablation> = std::sync::OnceLock::new();
        A.get_or_init(|| Ablation::from_env("CLEANGATE_VISION_ABLATE", &VISION_KINDS, "embedding graph's ViTs"))
    }
}

#[cfg(test)]
mod tests {
    use super::{Ablation, DECODER_KINDS, VISION_KINDS};

    #[test]
    fn kinds_parse_against_their_list_and_unknown_ones_are_refused() {
        let none = Ablation::parse("X", "", &DECODER_KINDS).unwrap();
        assert!(!none.any() && !none.has("flash"));
        assert!(!Ablation::parse("X", "0", &DECODER_KINDS).unwrap().any());
        let a = Ablation::parse("X", "flash, swiglu,flash", &DECODER_KINDS).unwrap();
        assert!(a.has("flash") && a.has("swiglu") && !a.has("rope") && a.any());
        assert_eq!(
            a,
            Ablation::parse("X", "swiglu,flash", &DECODER_KINDS)
                .map(|mut b| {
                    b.0.reverse();
                    b
                })
                .unwrap()
        );
        let e = Ablation::parse("CLEANGATE_VISION_ABLATE", "fc1,swiglu", &VISION_KINDS).unwrap_err();
        assert!(e.contains("\"swiglu\"") && e.contains("CLEANGATE_VISION_ABLATE"), "{e}");
        assert!(Ablation::parse("X", "fc1,fc2,proj,qkv,norm,flash", &VISION_KINDS).unwrap().has("fc2"));
    }
}
