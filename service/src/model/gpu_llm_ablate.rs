//! `CLEANGATE_DECODER_ABLATE=flash,rope,norm,swiglu,qkv,o,gate_up,down` (any of them, comma-separated): a
//! benchmark-only switch that leaves those launches out of the captured decoder graphs of plans without probed
//! rows (the sparse serves; the dense passes that harvest the gate's signals keep every launch, so the gate still
//! sees real signals). The decoder stage's drop against a run without it is what those launches cost inside the
//! graph, beside their neighbours and overlapped by programmatic dependent launch, where ncu times each kernel
//! alone. The serve's outputs are wrong while it is set, and a warning says so once.
//!
//! `norm` leaves out the two norms of every layer (the final norm stays); `rope` leaves a layer's RoPE in only
//! where it also collects K/V rows; `flash` leaves out only unprobed attention launches.

/// Which launch kinds the decoder graphs of unprobed plans leave out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Ablation {
    pub flash: bool,
    pub rope: bool,
    pub norm: bool,
    pub swiglu: bool,
    pub qkv: bool,
    pub o: bool,
    pub gate_up: bool,
    pub down: bool,
}

impl Ablation {
    /// The comma-separated kinds of `s` ("" or "0": none).
    pub fn parse(s: &str) -> Result<Ablation, String> {
        let mut a = Ablation::default();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty() && *p != "0") {
            let slot = match part {
                "flash" => &mut a.flash,
                "rope" => &mut a.rope,
                "norm" => &mut a.norm,
                "swiglu" => &mut a.swiglu,
                "qkv" => &mut a.qkv,
                "o" => &mut a.o,
                "gate_up" => &mut a.gate_up,
                "down" => &mut a.down,
                other => {
                    return Err(format!(
                        "CLEANGATE_DECODER_ABLATE: unknown launch kind {other:?} (want flash, rope, norm, swiglu, qkv, \
                         o, gate_up, down)"
                    ))
                }
            };
            *slot = true;
        }
        Ok(a)
    }

    pub fn any(&self) -> bool {
        *self != Ablation::default()
    }

    /// `CLEANGATE_DECODER_ABLATE` (read once; a bad value is a warning and ablates nothing).
    pub fn from_env() -> Ablation {
        static A: std::sync::OnceLock<Ablation> = std::sync::OnceLock::new();
        *A.get_or_init(|| {
            let Ok(v) = std::env::var("CLEANGATE_DECODER_ABLATE") else { return Ablation::default() };
            match Ablation::parse(&v) {
                Ok(a) => {
                    if a.any() {
                        eprintln!(
                            "cleangate: warning: CLEANGATE_DECODER_ABLATE={v}: the sparse serves' decoder leaves those \
                             launches out; their outputs are wrong (a timing experiment only)"
                        );
                    }
                    a
                }
                Err(w) => {
                    eprintln!("cleangate: warning: {w}; nothing is left out");
                    Ablation::default()
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::Ablation;

    #[test]
    fn kinds_parse_and_unknown_ones_are_refused() {
        assert_eq!(Ablation::parse("").unwrap(), Ablation::default());
        assert_eq!(Ablation::parse("0").unwrap(), Ablation::default());
        let a = Ablation::parse("flash, swiglu").unwrap();
        assert!(a.flash && a.swiglu && !a.rope && !a.norm && !a.qkv && a.any());
        let all = Ablation::parse("flash,rope,norm,swiglu,qkv,o,gate_up,down").unwrap();
        assert!(all.o && all.gate_up && all.down && all.qkv);
        assert!(Ablation::parse("flash,mlp").unwrap_err().contains("\"mlp\""));
    }
}
