//! The invariants of DESIGN §4 and the self-harvesting blind spot of §5 with `synthetic:oft-tiny` (real
//! token layout: 256 primary patches, 56 action slots), on the CPU reference and, with
//! `CLEANGATE_CUDA_TESTS=1`, in bf16 through the captured CUDA graphs (tolerances: `Tol`):
//! - r = 0 gives exactly the dense result for reuse and for delete (bitwise);
//! - reuse with a KV base from a dense pass on the same inputs equals dense on every kept row;
//! - deletion keeps original RoPE positions (a renumbered run differs);
//! - a self-harvested deletion gate scores the deleted patches 0.

mod policy_common;
use policy_common as common;

use cleangate_service::model::kv_base::KvBase;
use cleangate_service::model::llama::LlmPlan;
use cleangate_service::model::policy::Embeddings;
use cleangate_service::model::{OftPolicy, PolicyInput, ViewRef};
use cleangate_service::skip::candidate_rows::start_candidate_rows;
use cleangate_service::skip::plan::{dense_plan, signal_spec, span_for, sparse_plan};
use cleangate_service::skip::serve::{candidate_rows, host_cropped_views, pixel_views};
use cleangate_service::skip::signals::SignalLayers;
use cleangate_service::skip::{kept_count, select_kept, GateFamily, GateInputs, Mechanism, SkipViews};

/// Per-device tolerances: the CPU reference is f32 (exact comparisons hold to rounding); the CUDA graphs are
/// bf16, where a sparse forward's GEMMs over fewer rows and its different column order in attention change
/// the last bits.
struct Tol {
    /// reuse with a same-input base vs dense, on kept rows.
    same_base: f64,
    /// A plan's output rows computed alone past the last attention vs the same rows of the whole plan (the CPU's
    /// GEMM rows are independent of each other: the same bits; cuBLASLt may choose another algorithm for fewer
    /// rows, which moves the last bf16 bits of the last layer).
    trimmed: f64,
}

fn tol(cuda: bool) -> Tol {
    if cuda {
        Tol { same_base: 2e-2, trimmed: 1e-2 }
    } else {
        Tol { same_base: 1e-5, trimmed: 0.0 }
    }
}

fn embed(p: &OftPolicy, t: u64) -> Embeddings {
    let (views, proprio) = common::frame(1, t);
    let refs: Vec<ViewRef<'_>> =
        views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
    p.embed(&PolicyInput { views: &refs, proprio: &proprio, instruction: common::INSTRUCTION }).expect("embed")
}

fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den.max(1e-30)).sqrt()
}

/// Hidden rows of `out` at `positions` (which must all be present).
fn rows(out: &cleangate_service::model::LlmOutput, positions: &[i32]) -> Vec<f32> {
    let h = out.hidden.dims()[1];
    let all = out.hidden.to_vec_f32().unwrap();
    let mut v = Vec::new();
    for p in positions {
        let i = out.positions.binary_search(p).expect("position computed");
        v.extend_from_slice(&all[i * h..(i + 1) * h]);
    }
    v
}

/// Dense pass with signals and the KV base of the primary span.
fn dense_with_products(p: &OftPolicy, emb: &Embeddings) -> (cleangate_service::model::LlmOutput, KvBase) {
    let layers = p.info().layers;
    let span = span_for(&emb.layout, SkipViews::Primary);
    let spec = signal_spec(&emb.layout, span, SignalLayers::defaults_for(layers));
    let mut out = p.llm(emb, &dense_plan(&emb.layout, Some(spec), Some(span)), None).unwrap();
    let base = KvBase::from_rows(span, std::mem::take(&mut out.kv), layers, 0).expect("dense covers S");
    (out, base)
}

fn attention_kept(out: &cleangate_service::model::LlmOutput, k: usize) -> Vec<usize> {
    let sig = out.signals.as_ref().unwrap();
    let inp = GateInputs { signals: sig, pixel: None, prior_guide: None, embeddings: None, patches_per_view: 256 };
    select_kept(&GateFamily::Attention, &inp, k).unwrap()
}

#[test]
fn zero_skip_ratio_is_exactly_dense_for_both_mechanisms() {
    for tp in common::policies() {
        let p = &*tp.p;
        let dev = tp.name;
        let emb = embed(p, 0);
        let span = span_for(&emb.layout, SkipViews::Primary);
        let dense = p.llm(&emb, &LlmPlan::dense(emb.layout.len), None).unwrap();
        let (_, base) = dense_with_products(p, &emb);
        let k = kept_count(0.0, span.len);
        assert_eq!(k, 256);
        let all: Vec<usize> = (0..span.len).collect();
        for (m, from) in [(Mechanism::Reuse, 0), (Mechanism::Reuse, 2), (Mechanism::Delete, 0), (Mechanism::Delete, 3)]
        {
            let plan = sparse_plan(&emb.layout, span, &all, m, from, None, None);
            let out = p.llm(&emb, &plan, Some(&base)).unwrap();
            assert_eq!(out.positions, dense.positions, "{m:?}");
            assert_eq!(
                out.hidden.to_vec_f32().unwrap(),
                dense.hidden.to_vec_f32().unwrap(),
                "{dev}: {m:?} from {from} is not bitwise dense"
            );
        }
    }
}

#[test]
fn reuse_with_a_base_from_the_same_inputs_equals_dense_on_kept_rows() {
    for tp in common::policies() {
        let p = &*tp.p;
        let dev = tp.name;
        let emb = embed(p, 3);
        let span = span_for(&emb.layout, SkipViews::Primary);
        let (dense, base) = dense_with_products(p, &emb);
        for r in [0.5, 0.9, 0.97] {
            let k = kept_count(r, span.len);
            let kept = attention_kept(&dense, k);
            assert_eq!(kept.len(), k);
            for from in [0, 2] {
                let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Reuse, from, None, None);
                let out = p.llm(&emb, &plan, Some(&base)).unwrap();
                assert_eq!(out.positions.len(), emb.layout.len - (span.len - k));
                let e = rel_l2(&rows(&out, &out.positions), &rows(&dense, &out.positions));
                assert!(e < tol(tp.cuda).same_base, "{dev}: r = {r}, s = {from}: kept rows differ from dense by {e:e}");
            }
        }
    }
}

#[test]
fn reuse_with_a_stale_base_differs_from_dense() {
    for tp in common::policies() {
        let p = &*tp.p;
        let dev = tp.name;
        // The base matters: spliced K/V from another frame change every kept row's output.
        let (emb0, emb5) = (embed(p, 0), embed(p, 5));
        let span = span_for(&emb5.layout, SkipViews::Primary);
        let (dense5, base5) = dense_with_products(p, &emb5);
        let (_, base0) = dense_with_products(p, &emb0);
        let kept = attention_kept(&dense5, kept_count(0.9, span.len));
        let plan = sparse_plan(&emb5.layout, span, &kept, Mechanism::Reuse, 0, None, None);
        let err = |base: &KvBase| {
            let out = p.llm(&emb5, &plan, Some(base)).unwrap();
            rel_l2(&rows(&out, &out.positions), &rows(&dense5, &out.positions))
        };
        let (e, e_same) = (err(&base0), err(&base5));
        // bf16 (the tiny model: hidden 64, 4 layers): a same-input base already leaves ~5e-3 of rounding
        // (GEMMs over fewer rows, another column order); the stale base must clearly exceed it.
        let floor = if tp.cuda { 2.0 * e_same } else { 1e-4 };
        assert!(e > floor, "{dev}: a stale base left the output unchanged ({e:e}; same-input base {e_same:e})");
    }
}

#[test]
fn deletion_keeps_original_positions() {
    for tp in common::policies() {
        let p = &*tp.p;
        let dev = tp.name;
        let emb = embed(p, 1);
        let span = span_for(&emb.layout, SkipViews::Primary);
        let kept: Vec<usize> = (0..span.len).step_by(10).collect(); // 26 kept, spread out
        let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Delete, 0, None, None);
        let deleted = p.llm(&emb, &plan, None).unwrap();
        // Same rows, explicitly at their original positions, computed as a plain subset: identical.
        let subset =
            p.llm(&emb, &LlmPlan { rows: deleted.positions.clone(), ..LlmPlan::dense(emb.layout.len) }, None).unwrap();
        assert_eq!(deleted.hidden.to_vec_f32().unwrap(), subset.hidden.to_vec_f32().unwrap(), "{dev}");
        // Renumbered: the same rows packed to positions 0..n. RoPE is relative, so the gap matters.
        let n = deleted.positions.len();
        let h = emb.e.dims()[1];
        let all = emb.e.to_vec_f32().unwrap();
        let mut packed = Vec::with_capacity(n * h);
        for &q in &deleted.positions {
            packed.extend_from_slice(&all[q as usize * h..(q as usize + 1) * h]);
        }
        let e2 = cleangate_kernels::Tensor::from_f32(&[n, h], packed)
            .and_then(|t| t.to_dtype(emb.e.dtype()))
            .and_then(|t| t.to_device(emb.e.device()))
            .unwrap();
        let emb2 = Embeddings { e: e2, ..embed(p, 1) };
        let renumbered = p.llm(&emb2, &LlmPlan::dense(n), None).unwrap();
        let d = rel_l2(&renumbered.hidden.to_vec_f32().unwrap(), &deleted.hidden.to_vec_f32().unwrap());
        assert!(d > 1e-3, "renumbering positions did not change the output ({d:e}): the test cannot see it");
        // The head rows are the same positions as dense.
        let head: Vec<i32> = emb.layout.head_rows.clone().map(|q| q as i32).collect();
        assert!(head.iter().all(|q| deleted.positions.binary_search(q).is_ok()));
    }
}

#[test]
fn self_harvested_deletion_scores_deleted_patches_zero() {
    for tp in common::policies() {
        let p = &*tp.p;
        let dev = tp.name;
        let emb = embed(p, 2);
        let layers = p.info().layers;
        let span = span_for(&emb.layout, SkipViews::Primary);
        let kept: Vec<usize> = (0..span.len).filter(|i| i % 7 == 0).collect();
        let spec = signal_spec(&emb.layout, span, SignalLayers::defaults_for(layers));
        for from in [0, 3] {
            let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Delete, from, Some(spec.clone()), None);
            let out = p.llm(&emb, &plan, None).unwrap();
            let sig = out.signals.unwrap();
            assert!(!sig.from_dense);
            for i in 0..span.len {
                if kept.contains(&i) {
                    assert!(sig.action_attn[i] > 0.0, "{dev}: kept patch {i} scored 0");
                } else if from == 0 {
                    assert_eq!(sig.action_attn[i], 0.0, "{dev}: deleted patch {i} was scored");
                }
            }
            if from == 3 {
                // Layers before p saw every patch: deleted ones keep only that early mass, below the kept ones'.
                let del: f32 = (0..span.len).filter(|i| !kept.contains(i)).map(|i| sig.action_attn[i]).sum::<f32>();
                let dense = dense_with_products(p, &emb).0.signals.unwrap();
                let del_dense: f32 =
                    (0..span.len).filter(|i| !kept.contains(i)).map(|i| dense.action_attn[i]).sum::<f32>();
                assert!(del < del_dense, "deleting from layer 3 did not reduce the deleted patches' score");
            }
        }
        // Under reuse the skipped patches stay visible (their K/V are spliced in): they score > 0.
        let (_, base) = dense_with_products(p, &emb);
        let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Reuse, 0, Some(spec), None);
        let sig = p.llm(&emb, &plan, Some(&base)).unwrap().signals.unwrap();
        assert!((0..span.len).all(|i| sig.action_attn[i] > 0.0));
    }
}

#[test]
fn both_views_span_keeps_52_of_512() {
    for tp in common::policies() {
        let p = &*tp.p;
        let dev = tp.name;
        let emb = embed(p, 0);
        let span = span_for(&emb.layout, SkipViews::All);
        assert_eq!((span.first, span.len), (1, 512));
        assert_eq!(kept_count(0.9, span.len), 52);
        let (dense, _) = dense_with_products(p, &emb);
        let layers = p.info().layers;
        let spec = signal_spec(&emb.layout, span, SignalLayers::defaults_for(layers));
        let sig = p.llm(&emb, &dense_plan(&emb.layout, Some(spec), None), None).unwrap().signals.unwrap();
        let inp = GateInputs { signals: &sig, pixel: None, prior_guide: None, embeddings: None, patches_per_view: 256 };
        let kept = select_kept(&GateFamily::Attention, &inp, 52).unwrap();
        let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Delete, 0, None, None);
        let out = p.llm(&emb, &plan, None).unwrap();
        assert_eq!(out.positions.len(), dense.positions.len() - 460, "{dev}");
    }
}

#[test]
fn changing_the_gate_never_captures_a_new_graph() {
    // DESIGN §6: one capture per (mechanism, kept count); kept indices live in device buffers. On the CPU
    // nothing is ever captured.
    for tp in common::policies() {
        let p = &*tp.p;
        let dev = tp.name;
        let emb = embed(p, 4);
        let span = span_for(&emb.layout, SkipViews::Primary);
        let (_, base) = dense_with_products(p, &emb);
        let k = kept_count(0.9, span.len);
        // Four different kept sets of exactly k patches (ascending).
        let gates: Vec<Vec<usize>> = (0..4).map(|g| (0..k).map(|j| j * 9 + g).collect()).collect();
        assert!(gates.iter().all(|g| g.len() == k && g[k - 1] < span.len));
        for m in [Mechanism::Reuse, Mechanism::Delete] {
            let run = |kept: &[usize]| {
                let plan = sparse_plan(&emb.layout, span, kept, m, 0, None, None);
                p.llm(&emb, &plan, Some(&base)).unwrap().hidden.to_vec_f32().unwrap()
            };
            let first = run(&gates[0]);
            let after_first = p.graph_captures();
            let mut outs = vec![first];
            for g in &gates[1..] {
                outs.push(run(g));
            }
            assert_eq!(p.graph_captures(), after_first, "{dev}: {m:?}: a new gate triggered a capture");
            if tp.cuda {
                assert!(after_first > 0, "{dev}: the sparse serve did not run through a captured graph");
            } else {
                assert_eq!(after_first, 0, "the CPU reference captured a graph");
            }
            // The replays really used the new gates: different kept sets, different outputs.
            assert_ne!(outs[0], outs[1], "{dev}: {m:?}: the replay ignored the new kept indices");
        }
    }
}

#[test]
fn the_pruners_candidate_rows_are_the_spans_projector_rows() {
    // serve_chunk's vla-pruner reads only its candidates' rows (a gather): they must be the span's rows of
    // the projector output, for either span, in the order asked.
    for tp in common::policies() {
        let p = &*tp.p;
        let emb = embed(p, 2);
        let (n, h) = (emb.projector_out.dims()[0], emb.projector_out.dims()[1]);
        let all = emb.projector_out.to_vec_f32().unwrap();
        let v0 = emb.layout.visual().start;
        for views in [SkipViews::Primary, SkipViews::All] {
            let span = span_for(&emb.layout, views);
            let cands = [0usize, 3, 17, span.len - 1];
            let (got, dim) = candidate_rows(&emb, span, &cands).unwrap();
            assert_eq!(dim, h, "{}", tp.name);
            let want: Vec<f32> =
                cands.iter().flat_map(|&c| all[(span.first - v0 + c) * h..][..h].iter().copied()).collect();
            assert!(span.first - v0 + span.len <= n);
            assert_eq!(got, want, "{} {views:?}", tp.name);
            // The deferred serve's fetch (on the side stream with CLEANGATE_PRUNER_SIDE_ROWS=1 on CUDA): the same.
            let (late, dim) = start_candidate_rows(&emb, span, &cands).unwrap().wait().unwrap();
            assert_eq!((late, dim), (want, h), "{} {views:?}: start_candidate_rows", tp.name);
            // A fetch dropped without waiting is harmless.
            drop(start_candidate_rows(&emb, span, &cands).unwrap());
            // A candidate outside the span is a typed error, not a zero row.
            assert!(candidate_rows(&emb, span, &[span.len]).is_err(), "{}", tp.name);
            assert!(start_candidate_rows(&emb, span, &[span.len]).is_err(), "{}", tp.name);
        }
    }
}

#[test]
fn vla_caches_pixel_views_of_another_size_crop_the_embedding_stages_resize() {
    // A robot sending 256 × 256 frames (LIBERO's): the embedding graph resizes each view on the host before the
    // upload (`Embeddings::host_resized`), and the pixel term crops that copy instead of resizing again. Its bytes
    // must be those of resizing and cropping the view afresh, and the embedding stage's own crop (on CUDA with
    // CLEANGATE_GPU_RESIZE=1: of the GPU's resize). On the CPU the op-by-op path keeps its crops in `views`, so the
    // graph's case is built from them: no views, the resizes.
    use cleangate_kernels::image::resize_u8;
    use cleangate_kernels::Tensor;
    for tp in common::policies() {
        let p = &*tp.p;
        let size = p.info().image_size;
        let s = cleangate_client::controller::FrameSource::synthetic(size as u32 + 32, 2, 8).snapshot(1, 3);
        let refs: Vec<ViewRef<'_>> =
            s.views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
        let input = PolicyInput { views: &refs, proprio: &s.proprio, instruction: common::INSTRUCTION };
        let fresh = host_cropped_views(p, &input, refs.len()).unwrap();
        let emb = p.embed_with_taps(&input).expect("embed");
        for (i, v) in emb.views.iter().enumerate() {
            assert_eq!(v.image.to_vec_u8().unwrap(), fresh[i], "{} view {i}: the embedding stage's crop", tp.name);
        }
        let graphed = if tp.cuda {
            // The host's resizes, kept; with CLEANGATE_GPU_RESIZE=1 the views were resized on the GPU (the graph's
            // crop of them is the check above), and the pixel term resizes on the host.
            let emb = p.embed(&input).expect("embed");
            let on_gpu = cleangate_service::model::gpu_vision::gpu_resize();
            assert_eq!(emb.host_resized.len(), refs.len(), "{}", tp.name);
            assert!(emb.host_resized.iter().all(|r| r.is_some() != on_gpu), "{}: GPU resize {on_gpu}", tp.name);
            emb
        } else {
            let resized = (refs.iter())
                .map(|v| {
                    let t = Tensor::from_u8(&[v.height, v.width, 3], v.data.to_vec()).unwrap();
                    Some(resize_u8(&t, size, size).unwrap())
                })
                .collect();
            Embeddings { views: Vec::new(), host_resized: resized, ..emb }
        };
        for views in [1, refs.len()] {
            let used = pixel_views(p, &graphed, &input, views).unwrap();
            assert_eq!(used, fresh[..views], "{} views {views}", tp.name);
        }
    }
}

#[test]
fn vla_caches_host_crop_equals_the_embedding_stages_crop() {
    // serve_chunk's VLA-Cache pixel term crops the views on the host while the GPU runs the vision stage
    // (instead of copying the graph's crop back after it): the two must be the same bytes. On the CPU both are
    // prepare_image; with CLEANGATE_CUDA_TESTS=1 the embedding graph's crop kernel against the host's.
    for tp in common::policies() {
        let p = &*tp.p;
        for t in [0, 5] {
            let (views, proprio) = common::frame(1, t);
            let refs: Vec<ViewRef<'_>> =
                views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
            let input = PolicyInput { views: &refs, proprio: &proprio, instruction: common::INSTRUCTION };
            let emb = p.embed_with_taps(&input).expect("embed");
            let host = host_cropped_views(p, &input, refs.len()).unwrap();
            let used = pixel_views(p, &emb, &input, refs.len()).unwrap();
            assert_eq!(host.len(), emb.views.len(), "{}", tp.name);
            // The primary view alone (`--skip-views primary`): the first view's crop, nothing else.
            let primary = pixel_views(p, &emb, &input, 1).unwrap();
            assert_eq!(primary.len(), 1, "{}", tp.name);
            assert_eq!(primary[0], host[0], "{}", tp.name);
            for (i, (h, v)) in host.iter().zip(&emb.views).enumerate() {
                let graph = v.image.to_vec_u8().unwrap();
                let bad = h.iter().zip(&graph).filter(|(a, b)| a != b).count();
                assert!(h.len() == graph.len() && bad == 0, "{} t {t} view {i}: {bad} bytes differ", tp.name);
                assert_eq!(&used[i], h, "{} t {t} view {i}", tp.name);
            }
        }
    }
}

#[test]
fn a_deferred_pruner_gate_serves_what_choosing_first_serves() {
    // vp+refresh (delete from layer 3, VLA-Pruner, clean products) chooses its kept set while the decoder's first
    // three layers run (on CUDA: a graph of those layers, then the rest over the real rows). The picks and the
    // actions must be those of choosing first and running one plan (on CUDA: the one-graph decoder), bitwise.
    use cleangate_service::skip::gate::{pruner_candidates, select_pruner, GateError};
    use cleangate_service::skip::presets::preset;
    use cleangate_service::skip::serve::{serve_chunk, SkipSession};
    for tp in common::policies() {
        let p = &*tp.p;
        let cfg = preset("vp+refresh").unwrap();
        let (views, proprio) = common::frame(1, 3);
        let refs: Vec<ViewRef<'_>> =
            views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
        let input = PolicyInput { views: &refs, proprio: &proprio, instruction: common::INSTRUCTION };
        let mut st = SkipSession::default();
        serve_chunk(p, &cfg, &mut st, &input).expect("seeding dense serve");
        let attn = st.active.as_ref().unwrap().signals.action_attn.clone();
        for _ in 0..3 {
            st.prior.push(attn.iter().rev().copied().collect()); // a prior unlike the prefill ranking
        }
        // The reference: the gate first, then one sparse plan.
        let emb = p.embed(&input).unwrap();
        let span = span_for(&emb.layout, SkipViews::Primary);
        let k = kept_count(cfg.skip_ratio, span.len);
        let guide = st.prior.guide().unwrap();
        let active = st.active.as_ref().unwrap();
        let inputs = GateInputs {
            signals: &active.signals,
            pixel: None,
            prior_guide: Some(&guide),
            embeddings: None,
            patches_per_view: span.len,
        };
        let cands = pruner_candidates(&inputs, span.len, k).unwrap();
        assert!(cands.len() > k, "{}: the diversity filter must run ({} candidates for {k})", tp.name, cands.len());
        let kept = select_pruner(&inputs, k, |c| {
            candidate_rows(&emb, span, c).map_err(|e| GateError::Embeddings { message: e.to_string() })
        })
        .unwrap();
        // (Untrimmed, as `Llama::forward_deferred` runs it: its layer 2 computes every row while the host picks.)
        let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Delete, 3, None, None)
            .with_outputs(emb.layout.head_rows.clone());
        let out = p.llm(&emb, &trim_before(plan, false), None).unwrap();
        let want = p.head_of(&out, emb.layout.head_rows.clone()).unwrap();
        // The deferred serve.
        let got = serve_chunk(p, &cfg, &mut st, &input).expect("deferred sparse serve");
        assert_eq!(got.kept_tokens, k, "{}", tp.name);
        assert_eq!(got.output.normalized_actions, want, "{}: deferred vs choosing first", tp.name);
        // The decoder's wait for the host (the pick between its two graphs included) is part of the LLM stage;
        // measured only where graphs run, on the GPU's clock.
        match (tp.cuda, got.decoder_wait) {
            (false, w) => assert!(w.is_none(), "{}: a CPU serve has no GPU wait ({w:?})", tp.name),
            (true, Some(w)) => assert!(w <= got.output.timings.llm, "{}: wait {w:?} > llm stage", tp.name),
            (true, None) => assert!(!p.has_embed_graph(), "{}: graphs ran, but no decoder wait was measured", tp.name),
        }
    }
}

/// A forward's collected K/V rows, layer by layer (k then v).
fn kv(o: &cleangate_service::model::LlmOutput) -> Vec<Vec<f32>> {
    o.kv.iter().flat_map(|r| [r.k.to_vec_f32().unwrap(), r.v.to_vec_f32().unwrap()]).collect()
}

/// `plan` with these output rows, whatever `CLEANGATE_TRIM_OUTPUTS` says (`with_outputs` obeys it).
fn outputs(plan: LlmPlan, rows: std::ops::Range<usize>) -> LlmPlan {
    LlmPlan { outputs: Some(rows), ..plan }
}

#[test]
fn only_the_output_rows_are_computed_past_the_last_attention() {
    // `LlmPlan::outputs`: a serve reads the head rows only, a refresh no row at all. Up to the last layer's
    // attention every row is computed (the keys and values, the probes); past it only the output rows. Their
    // hidden rows must be those of the whole plan, and the signals and the KV rows must not move at all.
    for tp in common::policies() {
        let p = &*tp.p;
        let t = tol(tp.cuda);
        let emb = embed(p, 2);
        let layers = p.info().layers;
        let span = span_for(&emb.layout, SkipViews::Primary);
        let spec = signal_spec(&emb.layout, span, SignalLayers::defaults_for(layers));
        let head: Vec<i32> = emb.layout.head_rows.clone().map(|r| r as i32).collect();
        let dense = dense_plan(&emb.layout, Some(spec), Some(span));
        let whole = p.llm(&emb, &dense, None).unwrap();
        let trimmed = p.llm(&emb, &outputs(dense.clone(), emb.layout.head_rows.clone()), None).unwrap();
        assert_eq!(trimmed.positions, head, "{}", tp.name);
        assert_eq!(trimmed.hidden.dims(), &[head.len(), p.info().hidden], "{}", tp.name);
        let e = rel_l2(&rows(&trimmed, &head), &rows(&whole, &head));
        assert!(e <= t.trimmed, "{}: dense head rows differ by rel L2 {e:.3e}", tp.name);
        assert_eq!(trimmed.signals, whole.signals, "{}: the probes must not move", tp.name);
        assert_eq!(kv(&trimmed), kv(&whole), "{}: the KV rows must not move", tp.name);
        // A refresh: no output rows, the same products.
        let none = p.llm(&emb, &outputs(dense, 0..0), None).unwrap();
        assert!(none.positions.is_empty() && none.hidden.dims()[0] == 0, "{}", tp.name);
        assert_eq!(none.signals, whole.signals, "{}", tp.name);
        assert_eq!(kv(&none), kv(&whole), "{}", tp.name);
        // Sparse plans, both mechanisms (the rows left at the last layer are phase 1's).
        let (_, base) = dense_with_products(p, &emb);
        let kept = attention_kept(&whole, kept_count(0.9, span.len));
        for (m, from) in [(Mechanism::Delete, 3), (Mechanism::Reuse, 2)] {
            let plan = sparse_plan(&emb.layout, span, &kept, m, from, None, None);
            let whole = p.llm(&emb, &plan, Some(&base)).unwrap();
            let trimmed = p.llm(&emb, &outputs(plan.clone(), emb.layout.head_rows.clone()), Some(&base)).unwrap();
            assert_eq!(trimmed.positions, head, "{} {m:?}", tp.name);
            let e = rel_l2(&rows(&trimmed, &head), &rows(&whole, &head));
            assert!(e <= t.trimmed, "{} {m:?}: head rows differ by rel L2 {e:.3e}", tp.name);
            // A skipped position cannot be an output row.
            let skipped = plan.skip.as_ref().unwrap().skipped[0] as usize;
            let err = p.llm(&emb, &outputs(plan.clone(), skipped..skipped + 1), Some(&base)).err();
            let msg = err.map(|e| e.to_string()).unwrap_or_default();
            assert!(msg.contains("does not reach the last layer"), "{} {m:?}: {msg}", tp.name);
        }
    }
}

/// `plan` with its skip plan's `trim_before` set, whatever `CLEANGATE_TRIM_BEFORE_SKIP` says (`sparse_plan` obeys it).
fn trim_before(mut plan: LlmPlan, on: bool) -> LlmPlan {
    if let Some(s) = plan.skip.as_mut() {
        s.trim_before = on;
    }
    plan
}

#[test]
fn only_the_kept_rows_go_past_the_attention_of_the_layer_before_the_skip_layer() {
    // `SkipPlan::trim_before`: the skipped rows' keys and values at layer from − 1 feed its attention, and nothing
    // reads their o-projection, MLP or next hidden state. So a trimmed plan's rows, probes and KV rows must be the
    // untrimmed plan's: bitwise on the CPU (its GEMM rows are independent), within a bf16 rounding on CUDA (cuBLASLt
    // may pick another algorithm for fewer rows). Both mechanisms, with and without signals and K/V collection,
    // and from layer 0 (nothing to trim: the same plan).
    for tp in common::policies() {
        let p = &*tp.p;
        let t = tol(tp.cuda);
        let emb = embed(p, 4);
        let layers = p.info().layers;
        let span = span_for(&emb.layout, SkipViews::Primary);
        let (dense, base) = dense_with_products(p, &emb);
        let kept = attention_kept(&dense, kept_count(0.9, span.len));
        let spec = signal_spec(&emb.layout, span, SignalLayers::defaults_for(layers));
        for (m, from) in [(Mechanism::Delete, 3), (Mechanism::Reuse, 2), (Mechanism::Delete, 1), (Mechanism::Reuse, 0)]
        {
            for (signals, collect) in [(None, None), (Some(spec.clone()), Some(span))] {
                let plan = sparse_plan(&emb.layout, span, &kept, m, from, signals.clone(), collect);
                let on = trim_before(plan.clone(), true);
                assert_eq!(on.skip.as_ref().unwrap().trim_layer(layers), from.checked_sub(1), "{m:?} from {from}");
                let whole = p.llm(&emb, &trim_before(plan, false), Some(&base)).unwrap();
                let trimmed = p.llm(&emb, &on, Some(&base)).unwrap();
                let what = format!("{} {m:?} from {from}, signals {}", tp.name, signals.is_some());
                assert_eq!(trimmed.positions, whole.positions, "{what}");
                let e = rel_l2(&rows(&trimmed, &trimmed.positions), &rows(&whole, &whole.positions));
                assert!(e <= t.trimmed, "{what}: rows differ by rel L2 {e:.3e}");
                if tp.cuda {
                    // The probes and K/V of layers ≥ from are computed from the trimmed rows.
                    if let (Some(a), Some(b)) = (trimmed.signals.as_ref(), whole.signals.as_ref()) {
                        let e = rel_l2(&a.action_attn, &b.action_attn);
                        assert!(e <= t.trimmed, "{what}: action attention differs by {e:.3e}");
                    }
                    let e = rel_l2(&kv(&trimmed).concat(), &kv(&whole).concat());
                    assert!(e <= t.trimmed, "{what}: K/V rows differ by {e:.3e}");
                } else {
                    assert_eq!(trimmed.signals, whole.signals, "{what}: the probes moved");
                    assert_eq!(kv(&trimmed), kv(&whole), "{what}: the KV rows moved");
                }
            }
        }
        // A serve's plan trims the head rows too. (The deferred serve of `vp+refresh` runs untrimmed:
        // a_deferred_pruner_gate_serves_what_choosing_first_serves.)
        let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Delete, 3, None, None);
        let head: Vec<i32> = emb.layout.head_rows.clone().map(|r| r as i32).collect();
        let a = p.llm(&emb, &outputs(trim_before(plan.clone(), true), emb.layout.head_rows.clone()), None).unwrap();
        let b = p.llm(&emb, &outputs(trim_before(plan, false), emb.layout.head_rows.clone()), None).unwrap();
        let e = rel_l2(&rows(&a, &head), &rows(&b, &head));
        assert!(e <= t.trimmed, "{}: head rows differ by rel L2 {e:.3e}", tp.name);
    }
}

#[test]
fn choosing_the_decoder_gemms_in_the_graph_keeps_the_serve_and_its_captures() {
    // engine::decoder_tune: on CUDA every shape ends at one of its finalists, the search measured each finalist
    // once, the serve's actions stay within a bf16 rounding (another algorithm sums in another order), and the
    // graphs are captured for the final picks (the next serve captures none). The CPU has nothing to choose.
    use cleangate_service::engine::decoder_tune::tune_decoder_gemms;
    use cleangate_service::skip::config::SkipConfig;
    use cleangate_service::skip::serve::{serve_chunk, SkipSession};
    for tp in common::policies() {
        let p = &*tp.p;
        let dev = tp.name;
        let (views, proprio) = common::frame(1, 2);
        let refs: Vec<ViewRef<'_>> =
            views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
        let input = PolicyInput { views: &refs, proprio: &proprio, instruction: common::INSTRUCTION };
        let cfg = SkipConfig { mechanism: Mechanism::Delete, ..SkipConfig::default() };
        let mut st = SkipSession::default();
        for _ in 0..2 {
            serve_chunk(p, &cfg, &mut st, &input).expect("serve");
        }
        let before = serve_chunk(p, &cfg, &mut st, &input).expect("serve");
        assert!(before.kept_tokens < before.span_len, "{dev}: the serve before the search was not sparse");
        let tuned = tune_decoder_gemms(p, &cfg, &mut st, &input).expect("the search runs");
        if !tp.cuda {
            assert!(tuned.is_none(), "the CPU reference has no captured decoder to tune");
            continue;
        }
        let t = tuned.expect("a captured decoder");
        assert!(!t.gemms.is_empty(), "{dev}: no GEMM shape had two finalists");
        assert_eq!(t.report.times_ms.len(), t.gemms.len());
        for ((f, &pick), row) in t.finalists.iter().zip(&t.report.picks).zip(&t.report.times_ms) {
            assert!(f.len() > 1 && pick < f.len(), "{dev}: {f:?} pick {pick}");
            assert_eq!(row.len(), f.len(), "{dev}: every finalist timed once");
            assert!(row.iter().all(|ms| ms.is_finite() && *ms > 0.0), "{dev}: {row:?}");
        }
        assert!(t.report.tuned_ms <= t.report.baseline_ms, "{dev}: a pick that made the stage slower was kept");
        let captures = p.graph_captures();
        let after = serve_chunk(p, &cfg, &mut st, &input).expect("serve");
        assert_eq!(p.graph_captures(), captures, "{dev}: the serve after the search captured a graph");
        assert_eq!(after.kept_tokens, before.kept_tokens);
        let d = rel_l2(&after.output.normalized_actions, &before.output.normalized_actions);
        assert!(d < 2e-2, "{dev}: actions moved by {d} rel. L2 after the search");
    }
}
