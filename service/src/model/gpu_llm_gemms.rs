//! The GEMM shapes one captured decoder runs, for choosing their cuBLASLt algorithms by timing the whole
//! decoder (`engine::decoder_tune`) rather than each GEMM alone.
//!
//! Why: timed alone after an L2 flush, the 375-row down-projection's two best candidates came within 1–3 % of each
//! other, so the pick flipped between processes, and the decoder stage of a primary-only deletion serve moved by
//! ≈ 0.15 ms with it (H100, session 28: 8.31–8.42 ms against 8.49–8.62). Timing them as graphs of 8 back-to-back
//! launches did not separate them either (session 29). Inside the decoder each GEMM follows the previous layer's
//! norm, RoPE and attention kernels, and only the whole sequence ranks them by what a serve pays.
//!
//! Per layer l of a decoder over (n0 rows before the skip layer, n1 from it; the last layer's post-attention part
//! at `out` rows where only those are read, and with `trim` layer from − 1's at n1), H hidden, qd = Hq·d, kd = Hkv·d, I intermediate:
//!   qkv    (rows(l), H) · ((qd + 2kd), H)ᵀ           Epilogue::None
//!   o      (post(l), qd) · (H, qd)ᵀ                   Accumulate (None with `resid_split`)
//!   gate/up (post(l), H) · (2I, H)ᵀ                   None
//!   down   (post(l), I) · (H, I)ᵀ                     Accumulate (None with `resid_split`)

use cleangate_kernels::cuda::blas::{Epilogue, GemmShape};

use super::arch::LlmArch;

/// One GEMM shape of a captured decoder and how many of its layers run it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecoderGemm {
    pub shape: GemmShape,
    pub epilogue: Epilogue,
    pub layers: usize,
}

/// The row counts of one decoder shape: n0 rows for layers 0..from, n1 from there on, and past the last layer's
/// attention `out` rows (`None`: all n1; `Some(0)`: nothing, a refresh pass).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecoderRows {
    pub n0: usize,
    pub n1: usize,
    pub from: usize,
    pub out: Option<usize>,
    /// Layer from − 1's post-attention part runs at n1 rows (`SkipPlan::trim_before`).
    pub trim: bool,
}

/// The distinct GEMM shapes of a decoder of `arch` over `rows`, each with its layer count, in the order a layer
/// runs them (qkv, o, gate/up, down; earlier layers first), keeping those that `min_layers` or more layers run:
/// a shape that one layer runs moves the decoder's time too little to be ranked by timing the whole of it.
pub fn decoder_gemms(arch: &LlmArch, rows: DecoderRows, resid_split: bool, min_layers: usize) -> Vec<DecoderGemm> {
    let (h, d) = (arch.hidden, arch.head_dim());
    let (qd, kd, inter) = (arch.heads * d, arch.kv_heads * d, arch.intermediate);
    let add = if resid_split { Epilogue::None } else { Epilogue::Accumulate };
    let mut out: Vec<DecoderGemm> = Vec::new();
    let mut push = |t: usize, k: usize, n: usize, epilogue: Epilogue| {
        let shape = GemmShape { t, k, n };
        match out.iter_mut().find(|g| g.shape == shape && g.epilogue == epilogue) {
            Some(g) => g.layers += 1,
            None => out.push(DecoderGemm { shape, epilogue, layers: 1 }),
        }
    };
    for l in 0..arch.layers {
        let n = if l < rows.from { rows.n0 } else { rows.n1 };
        let post = match rows.out {
            Some(m) if l + 1 == arch.layers => m,
            _ if rows.trim && l + 1 == rows.from => rows.n1,
            _ => n,
        };
        if n > 0 {
            push(n, h, qd + 2 * kd, Epilogue::None);
        }
        if post > 0 {
            push(post, qd, h, add);
            push(post, h, 2 * inter, Epilogue::None);
            push(post, inter, h, add);
        }
    }
    out.retain(|g| g.layers >= min_layers.max(1));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The OpenVLA-OFT decoder (`synthetic:oft-7b`'s, the published shapes).
    fn oft() -> LlmArch {
        crate::model::synthetic::preset("oft-7b").expect("the oft-7b preset").arch.llm
    }

    fn shapes(g: &[DecoderGemm]) -> Vec<(usize, usize, usize, Epilogue, usize)> {
        g.iter().map(|g| (g.shape.t, g.shape.k, g.shape.n, g.epilogue, g.layers)).collect()
    }

    #[test]
    fn a_deletion_from_layer_0_with_trimmed_outputs_runs_four_shapes_on_its_kept_rows() {
        // Delete primary at r = 0.9: 375 rows in every layer, the last layer's MLP at the 56 head rows.
        let g = decoder_gemms(&oft(), DecoderRows { n0: 375, n1: 375, from: 0, out: Some(56), trim: false }, false, 2);
        use Epilogue::{Accumulate as A, None as N};
        assert_eq!(
            shapes(&g),
            vec![
                (375, 4096, 12288, N, 32),
                (375, 4096, 4096, A, 31),
                (375, 4096, 22016, N, 31),
                (375, 11008, 4096, A, 31)
            ]
        );
        // With one layer allowed the last layer's 56-row shapes come too, after the others.
        let all =
            decoder_gemms(&oft(), DecoderRows { n0: 375, n1: 375, from: 0, out: Some(56), trim: false }, false, 1);
        assert_eq!(all.len(), 7);
        assert_eq!(all.iter().map(|g| g.layers).sum::<usize>(), 32 * 4);
        assert_eq!((all[4].shape.t, all[4].layers), (56, 1));
    }

    #[test]
    fn a_deletion_from_an_inner_layer_has_both_row_counts_and_resid_split_drops_the_epilogue() {
        let g = decoder_gemms(&oft(), DecoderRows { n0: 605, n1: 375, from: 3, out: None, trim: false }, true, 2);
        let t: Vec<(usize, usize)> = g.iter().map(|g| (g.shape.t, g.layers)).collect();
        assert_eq!(t, vec![(605, 3), (605, 3), (605, 3), (605, 3), (375, 29), (375, 29), (375, 29), (375, 29)]);
        assert!(g.iter().all(|g| g.epilogue == Epilogue::None), "resid_split: every GEMM writes its own output");
        // Trimmed: layer 2's o-projection and MLP run at the kept rows (so those shapes come before the 375-row
        // qkv, which layer 3 runs first), its qkv still at all of them.
        let g = decoder_gemms(&oft(), DecoderRows { n0: 605, n1: 375, from: 3, out: None, trim: true }, true, 2);
        let t: Vec<(usize, usize, usize)> = g.iter().map(|g| (g.shape.t, g.shape.n, g.layers)).collect();
        let want = [(605, 12288, 3), (605, 4096, 2), (605, 22016, 2), (605, 4096, 2)];
        let want_kept = [(375, 4096, 30), (375, 22016, 30), (375, 4096, 30), (375, 12288, 29)];
        assert_eq!(t, want.into_iter().chain(want_kept).collect::<Vec<_>>());
    }

    #[test]
    fn a_refresh_pass_runs_no_gemm_past_the_last_attention() {
        let g = decoder_gemms(&oft(), DecoderRows { n0: 605, n1: 605, from: 32, out: Some(0), trim: false }, false, 1);
        assert_eq!(shapes(&g)[0], (605, 4096, 12288, Epilogue::None, 32));
        assert!(g[1..].iter().all(|g| g.layers == 31), "{g:?}");
    }
}
