//! Gate and KV provenance (DESIGN §5): where the attention signals and the KV base of the next serve come
//! from, and the per-chunk decision that follows from it.
//!   clean      : signals from the dense refresh pass over the previous frame (the actuation-slack refresh).
//!   self       : signals from the served sparse forward of the previous chunk (blind to what it skipped).
//!   anchor:N   : a dense serve on the critical path every N chunks, `self` in between.
//!   trigger:γ  : SAFE-Pruner style: `self`, plus a dense pass only when the consistency between the
//!                forecast saliency and the saliency observed in the current sparse forward falls below γ.
//! KV provenance under reuse: `fresh` (the base comes from the most recent dense pass: the refresh, or a
//! dense serve) or `accumulated` (each sparse serve also writes its kept rows into the base in place).
//! The first chunk of an episode is always served dense and seeds the signals and the base.

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Provenance {
    Clean,
    SelfHarvested,
    Anchor(u32),
    Trigger(f32),
}

impl Provenance {
    pub fn name(&self) -> String {
        match self {
            Provenance::Clean => "clean".into(),
            Provenance::SelfHarvested => "self".into(),
            Provenance::Anchor(n) => format!("anchor:{n}"),
            Provenance::Trigger(g) => format!("trigger:{g}"),
        }
    }
    /// Wire code (schema response field).
    pub fn code(&self) -> u8 {
        match self {
            Provenance::Clean => 1,
            Provenance::SelfHarvested => 2,
            Provenance::Anchor(_) => 3,
            Provenance::Trigger(_) => 4,
        }
    }
}

impl std::str::FromStr for Provenance {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "clean" => return Ok(Provenance::Clean),
            "self" => return Ok(Provenance::SelfHarvested),
            _ => {}
        }
        if let Some(n) = s.strip_prefix("anchor:") {
            let n: u32 = n.parse().map_err(|_| format!("anchor:N needs a whole number, got `{n}`"))?;
            if n == 0 {
                return Err("anchor:N needs N ≥ 1".into());
            }
            return Ok(Provenance::Anchor(n));
        }
        if let Some(g) = s.strip_prefix("trigger:") {
            let g: f32 = g.parse().map_err(|_| format!("trigger:γ needs a number, got `{g}`"))?;
            if !(-1.0..=1.0).contains(&g) {
                return Err(format!("trigger:γ needs γ in [-1, 1], got {g}"));
            }
            return Ok(Provenance::Trigger(g));
        }
        Err(format!("unknown provenance `{s}`: use clean, self, anchor:N or trigger:γ"))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KvProvenance {
    Fresh,
    Accumulated,
}

impl std::str::FromStr for KvProvenance {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fresh" => Ok(KvProvenance::Fresh),
            "accumulated" => Ok(KvProvenance::Accumulated),
            o => Err(format!("unknown KV provenance `{o}`: use fresh or accumulated")),
        }
    }
}

impl KvProvenance {
    pub fn name(self) -> &'static str {
        match self {
            KvProvenance::Fresh => "fresh",
            KvProvenance::Accumulated => "accumulated",
        }
    }
}

/// How one chunk is served.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServeKind {
    /// Dense on the critical path (episode start, anchors, mechanism dense); it seeds signals and base.
    Dense,
    /// Sparse with the active gate (and base, under reuse).
    Sparse,
}

/// Serve kind for chunk `index` (0 = first of the episode).
pub fn serve_kind(p: &Provenance, index: u64) -> ServeKind {
    match p {
        _ if index == 0 => ServeKind::Dense,
        Provenance::Anchor(n) if index.is_multiple_of(*n as u64) => ServeKind::Dense,
        _ => ServeKind::Sparse,
    }
}

/// Whether a dense refresh pass over this chunk's embeddings runs after a sparse serve.
/// `consistency` is the trigger score of this serve (only read for `trigger:γ`).
pub fn wants_refresh(p: &Provenance, kv: KvProvenance, reuse: bool, kind: ServeKind, consistency: Option<f32>) -> bool {
    if kind == ServeKind::Dense {
        return false; // the dense serve already produced clean products
    }
    match p {
        Provenance::Clean => true,
        // `self` gate with a fresh base under reuse: the refresh runs for the KV base only.
        Provenance::SelfHarvested => reuse && kv == KvProvenance::Fresh,
        Provenance::Anchor(_) => false,
        Provenance::Trigger(g) => consistency.is_some_and(|c| c < *g),
    }
}

/// SAFE-Pruner-style consistency: cosine similarity between the forecast saliency (the signal the gate used)
/// and the saliency observed in the current sparse forward, over the surviving (kept) patches only.
/// 1 = the forecast still describes what the model attends to. Returns 1 when either side is all zero.
pub fn consistency(forecast: &[f32], observed: &[f32], kept: &[usize]) -> f32 {
    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    for &i in kept {
        let (a, b) = (forecast[i] as f64, observed[i] as f64);
        ab += a * b;
        aa += a * a;
        bb += b * b;
    }
    if aa == 0.0 || bb == 0.0 {
        return 1.0;
    }
    (ab / (aa.sqrt() * bb.sqrt())) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_provenance() {
        assert_eq!("clean".parse::<Provenance>().unwrap(), Provenance::Clean);
        assert_eq!("self".parse::<Provenance>().unwrap(), Provenance::SelfHarvested);
        assert_eq!("anchor:2".parse::<Provenance>().unwrap(), Provenance::Anchor(2));
        assert_eq!("trigger:0.8".parse::<Provenance>().unwrap(), Provenance::Trigger(0.8));
        assert!("anchor:0".parse::<Provenance>().is_err());
        assert!("trigger:x".parse::<Provenance>().is_err());
        assert!("dirty".parse::<Provenance>().is_err());
    }

    #[test]
    fn first_chunk_and_anchors_are_dense() {
        assert_eq!(serve_kind(&Provenance::Clean, 0), ServeKind::Dense);
        assert_eq!(serve_kind(&Provenance::Clean, 1), ServeKind::Sparse);
        let a = Provenance::Anchor(2);
        let kinds: Vec<_> = (0..5).map(|i| serve_kind(&a, i)).collect();
        use ServeKind::*;
        assert_eq!(kinds, vec![Dense, Sparse, Dense, Sparse, Dense]);
    }

    #[test]
    fn refresh_rules_of_the_2x2() {
        use KvProvenance::*;
        let s = ServeKind::Sparse;
        assert!(wants_refresh(&Provenance::Clean, Accumulated, true, s, None));
        assert!(wants_refresh(&Provenance::SelfHarvested, Fresh, true, s, None));
        assert!(!wants_refresh(&Provenance::SelfHarvested, Accumulated, true, s, None));
        assert!(!wants_refresh(&Provenance::SelfHarvested, Fresh, false, s, None));
        assert!(!wants_refresh(&Provenance::Clean, Fresh, true, ServeKind::Dense, None));
        assert!(wants_refresh(&Provenance::Trigger(0.9), Fresh, false, s, Some(0.5)));
        assert!(!wants_refresh(&Provenance::Trigger(0.9), Fresh, false, s, Some(0.95)));
    }

    #[test]
    fn consistency_is_cosine_over_kept_patches() {
        let f = [1.0, 0.0, 5.0];
        let o = [2.0, 9.0, 0.0];
        assert!((consistency(&f, &o, &[0]) - 1.0).abs() < 1e-6);
        assert!(consistency(&f, &o, &[0, 1, 2]) < 0.2);
    }
}
