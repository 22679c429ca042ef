//! The graph-captured CUDA forward (bf16) against the op-by-op CUDA forward (the tensor API, itself checked
//! against the CPU reference by tests/parity.rs) on `synthetic:oft-tiny`: embeddings, and the decoder for
//! dense (with gate signals and the K/V collection), reuse with a spliced base, and delete from layers 0
//! and 2 with self-harvested signals. Runs with `CLEANGATE_CUDA_TESTS=1` only (there is no graph on the CPU).

mod policy_common;
use policy_common as common;

use cleangate_service::model::kv_base::KvBase;
use cleangate_service::model::policy::Embeddings;
use cleangate_service::model::{LlmOutput, LlmPlan, OftPolicy, PolicyInput, ViewRef};
use cleangate_service::skip::plan::{dense_plan, signal_spec, span_for, sparse_plan};
use cleangate_service::skip::signals::{SignalLayers, SignalSpec};
use cleangate_service::skip::{kept_count, Mechanism, SkipSpan, SkipViews};

/// bf16 rounding differs between the two paths only through GEMM algorithm choice and the attention's
/// summation order: relative L2 well under the 3e-2 the CPU parity allows.
const TOL: f64 = 1e-2;

fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den.max(1e-30)).sqrt()
}

fn input_embed(p: &OftPolicy, t: u64, eager: bool) -> Embeddings {
    let (views, proprio) = common::frame(2, t);
    let refs: Vec<ViewRef<'_>> =
        views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
    let input = PolicyInput { views: &refs, proprio: &proprio, instruction: common::INSTRUCTION };
    if eager {
        p.embed_eager(&input).unwrap()
    } else {
        p.embed_with_taps(&input).unwrap()
    }
}

fn cuda() -> Option<common::TestPolicy> {
    common::policies().into_iter().find(|t| t.cuda)
}

fn compare(what: &str, g: &LlmOutput, e: &LlmOutput) {
    assert_eq!(g.positions, e.positions, "{what}: positions");
    let d = rel_l2(&g.hidden.to_vec_f32().unwrap(), &e.hidden.to_vec_f32().unwrap());
    assert!(d < TOL, "{what}: hidden differs by {d:e}");
    match (&g.signals, &e.signals) {
        (Some(a), Some(b)) => {
            for (name, x, y) in [
                ("action", &a.action_attn, &b.action_attn),
                ("text", &a.text_attn, &b.text_attn),
                ("prefill", &a.prefill, &b.prefill),
            ] {
                let d = rel_l2(x, y);
                assert!(d < TOL, "{what}: {name} signal differs by {d:e}");
                // Exact zeros (deleted patches) must stay exact.
                for (i, (u, v)) in x.iter().zip(y).enumerate() {
                    assert_eq!(*u == 0.0, *v == 0.0, "{what}: {name}[{i}] zero in one path only ({u} vs {v})");
                }
            }
        }
        (None, None) => {}
        _ => panic!("{what}: signals in one path only"),
    }
    assert_eq!(g.kv.len(), e.kv.len(), "{what}: K/V layers");
    for (a, b) in g.kv.iter().zip(&e.kv) {
        assert_eq!(a.s_idx.to_vec_f32().unwrap(), b.s_idx.to_vec_f32().unwrap(), "{what}: K/V rows");
        let d = rel_l2(&a.k.to_vec_f32().unwrap(), &b.k.to_vec_f32().unwrap());
        assert!(d < TOL, "{what}: layer {} K differs by {d:e}", a.layer);
        let d = rel_l2(&a.v.to_vec_f32().unwrap(), &b.v.to_vec_f32().unwrap());
        assert!(d < TOL, "{what}: layer {} V differs by {d:e}", a.layer);
    }
}

#[test]
fn embedding_graph_matches_the_op_by_op_embedding() {
    let Some(tp) = cuda() else { return };
    let p = &*tp.p;
    let (g, e) = (input_embed(p, 1, false), input_embed(p, 1, true));
    for (what, a, b) in [
        ("E", &g.e, &e.e),
        ("projector", &g.projector_out, &e.projector_out),
        ("proprio", &g.proprio_token, &e.proprio_token),
        ("dino view 1", &g.dino_features[1], &e.dino_features[1]),
        ("siglip view 0", &g.siglip_features[0], &e.siglip_features[0]),
        ("pixels", &g.views[1].pixels_siglip, &e.views[1].pixels_siglip),
    ] {
        assert_eq!(a.dims(), b.dims(), "{what}: shape");
        let d = rel_l2(&a.to_vec_f32().unwrap(), &b.to_vec_f32().unwrap());
        assert!(d < TOL, "{what} differs by {d:e}");
    }
    assert!(p.graph_captures() > 0);
    // The serve path's embedding (`embed`: no per-view taps copied out) is the same replay: the same E, bit for
    // bit, and none of the taps.
    let (views, proprio) = common::frame(2, 1);
    let refs: Vec<ViewRef<'_>> =
        views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
    let lean = p.embed(&PolicyInput { views: &refs, proprio: &proprio, instruction: common::INSTRUCTION }).unwrap();
    assert_eq!(lean.e.to_vec_f32().unwrap(), g.e.to_vec_f32().unwrap(), "E without the taps");
    assert_eq!(lean.projector_out.to_vec_f32().unwrap(), g.projector_out.to_vec_f32().unwrap());
    assert!(lean.views.is_empty() && lean.dino_features.is_empty() && lean.siglip_features.is_empty());
}

/// The two ViTs as one zero-padded pair (`gpu_vit_pair`: batched GEMMs over both backbones, the narrower one's
/// widths and heads padded with zeros) give the op-by-op embedding, as the forked branches do; then back.
#[test]
fn paired_vision_graph_matches_the_op_by_op_embedding() {
    let Some(tp) = cuda() else { return };
    let p = &*tp.p;
    let was = input_embed(p, 2, false);
    assert!(p.set_paired_vision(true));
    let captures = p.graph_captures();
    let (g, e) = (input_embed(p, 2, false), input_embed(p, 2, true));
    assert!(p.paired_vision_in_use(), "the tiny policy's ViTs (widths 32 and 48) pad to one shape");
    assert!(p.graph_captures() > captures, "the pair is a graph of its own");
    for (what, a, b) in [
        ("E", &g.e, &e.e),
        ("projector", &g.projector_out, &e.projector_out),
        ("dino view 0", &g.dino_features[0], &e.dino_features[0]),
        ("dino view 1", &g.dino_features[1], &e.dino_features[1]),
        ("siglip view 0", &g.siglip_features[0], &e.siglip_features[0]),
        ("siglip view 1", &g.siglip_features[1], &e.siglip_features[1]),
    ] {
        assert_eq!(a.dims(), b.dims(), "{what}: shape");
        let d = rel_l2(&a.to_vec_f32().unwrap(), &b.to_vec_f32().unwrap());
        assert!(d < TOL, "paired {what} differs by {d:e}");
    }
    assert!(p.set_paired_vision(false));
    let back = input_embed(p, 2, false);
    assert!(!p.paired_vision_in_use());
    // The forked graph again (bit for bit when the tests run one at a time, as the GPU scripts run them; within
    // TOL when another test changes GEMM picks of this shared policy meanwhile).
    let d = rel_l2(&back.e.to_vec_f32().unwrap(), &was.e.to_vec_f32().unwrap());
    assert!(d < TOL, "the forked graph again differs by {d:e}");
}

/// The in-graph choice of the ViT GEMMs' algorithms (`tune_vision_gemms`, `oft_serve_gpu --tune-vision`): every
/// pick it can make still gives the op-by-op embedding, the search leaves one pick per shape, and the graph is
/// captured again after a choice.
#[test]
fn vision_gemm_picks_keep_the_embedding() {
    let Some(tp) = cuda() else { return };
    let p = &*tp.p;
    let (views, proprio) = common::frame(2, 3);
    let refs: Vec<ViewRef<'_>> =
        views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
    let input = PolicyInput { views: &refs, proprio: &proprio, instruction: common::INSTRUCTION };
    let (gemms, rep) = p.tune_vision_gemms(&input, 2).unwrap().expect("the bf16 CUDA policy has an embedding graph");
    assert!(gemms.len() >= 10, "two backbones' patch and block GEMMs: {gemms:?}");
    assert_eq!(rep.picks.len(), gemms.len());
    assert!(rep.times_ms.iter().all(|t| !t.is_empty()), "every shape has at least the heuristic's pick");
    let want = p.embed_eager(&input).unwrap();
    // The last candidate of every shape at once (the farthest from the heuristic's choice).
    let last: Vec<usize> = rep.times_ms.iter().map(|t| t.len() - 1).collect();
    let captures = p.graph_captures();
    p.set_vision_gemm_picks(&gemms, &last).unwrap();
    let got = p.embed_with_taps(&input).unwrap();
    assert!(p.graph_captures() > captures, "a choice captures the embedding graph again");
    for (what, a, b) in [("E", &got.e, &want.e), ("siglip view 1", &got.siglip_features[1], &want.siglip_features[1])] {
        let d = rel_l2(&a.to_vec_f32().unwrap(), &b.to_vec_f32().unwrap());
        assert!(d < TOL, "{what} with the last candidates differs by {d:e}");
    }
    p.set_vision_gemm_picks(&gemms, &vec![0; gemms.len()]).unwrap();
}

/// The captured action head gives the op-by-op head's actions bit for bit (same kernels, GEMM plans and
/// weights), for the dense decoder's head rows and for a deletion's (whose rows sit elsewhere in the output),
/// and replays its one graph for every serve.
#[test]
fn head_graph_matches_the_op_by_op_head() {
    let Some(tp) = cuda() else { return };
    let p = &*tp.p;
    let (emb, span, _, _) = primary_dense_setup(p, 5);
    let dense = p.llm(&emb, &LlmPlan::dense(emb.layout.len), None).unwrap();
    let kept: Vec<usize> = (0..span.len).filter(|i| i % 7 == 0).take(kept_count(0.9, span.len)).collect();
    let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Delete, 0, None, None);
    let sparse = p.llm(&emb, &plan, None).unwrap();
    let rows = emb.layout.head_rows.clone();
    let mut captures = None;
    for (what, out) in [("dense", &dense), ("delete", &sparse), ("dense again", &dense)] {
        let eager = p.head(&out.rows_at(rows.clone()).unwrap()).unwrap();
        let graph = p.head_of(out, rows.clone()).unwrap();
        assert_eq!(graph.len(), p.info().chunk_len * p.info().action_dim, "{what}: action count");
        assert!(graph.iter().all(|v| v.is_finite()), "{what}: non-finite actions");
        assert_eq!(graph, eager, "{what}: graph head vs op by op");
        let now = p.graph_captures();
        assert_eq!(*captures.get_or_insert(now), now, "{what}: the head graph was captured again");
    }
    // A position the decoder did not compute is a typed error, not a zero row.
    let deleted = emb.layout.views[0].start + (0..span.len).find(|i| !kept.contains(i)).unwrap();
    assert!(p.head_of(&sparse, deleted..deleted + 1).is_err());
}

/// The warm-up check (`check_head_graph`) finds the captured head in agreement with the op-by-op head and
/// leaves it on; on the CPU (no graph) there is nothing to check. Every policy the tests load.
#[test]
fn warm_up_head_check_agrees() {
    for tp in common::policies() {
        let p = &*tp.p;
        let (views, proprio) = common::frame(2, 11);
        let refs: Vec<ViewRef<'_>> =
            views.iter().map(|(h, w, d)| ViewRef { height: *h as usize, width: *w as usize, data: d }).collect();
        let input = PolicyInput { views: &refs, proprio: &proprio, instruction: common::INSTRUCTION };
        assert_eq!(p.check_head_graph(&input).unwrap(), None, "cuda {}", tp.cuda);
        if tp.cuda {
            // Still on: the next head goes through the graph (no new capture for the same chunk count).
            let before = p.graph_captures();
            let emb = p.embed(&input).unwrap();
            let out = p.llm(&emb, &LlmPlan::dense(emb.layout.len), None).unwrap();
            let rows = emb.layout.head_rows.clone();
            assert_eq!(p.head_of(&out, rows.clone()).unwrap(), p.head(&out.rows_at(rows).unwrap()).unwrap());
            assert_eq!(p.graph_captures(), before);
        }
    }
}

/// Frame `t`'s embeddings, the primary view's span, its signal spec and the dense plan with signals and K/V.
fn primary_dense_setup(p: &OftPolicy, t: u64) -> (Embeddings, SkipSpan, SignalSpec, LlmPlan) {
    let emb = input_embed(p, t, false);
    let span = span_for(&emb.layout, SkipViews::Primary);
    let spec = signal_spec(&emb.layout, span, SignalLayers::defaults_for(p.info().layers));
    let dense = dense_plan(&emb.layout, Some(spec.clone()), Some(span));
    (emb, span, spec, dense)
}

#[test]
fn decoder_graphs_match_the_op_by_op_decoder() {
    let Some(tp) = cuda() else { return };
    let p = &*tp.p;
    let (emb, span, spec, dense) = primary_dense_setup(p, 3);
    let layers = p.info().layers;
    let g = p.llm(&emb, &dense, None).unwrap();
    let e = p.llm_eager(&emb, &dense, None).unwrap();
    compare("dense + signals + K/V", &g, &e);
    let mut g = g;
    let base = KvBase::from_rows(span, std::mem::take(&mut g.kv), layers, 0).expect("dense covers S");
    let kept: Vec<usize> = (0..span.len).filter(|i| i % 9 == 0).take(kept_count(0.9, span.len)).collect();
    for (m, from) in [(Mechanism::Reuse, 0), (Mechanism::Reuse, 2), (Mechanism::Delete, 0), (Mechanism::Delete, 2)] {
        let plan = sparse_plan(&emb.layout, span, &kept, m, from, Some(spec.clone()), Some(span));
        let g = p.llm(&emb, &plan, Some(&base)).unwrap();
        let e = p.llm_eager(&emb, &plan, Some(&base)).unwrap();
        compare(&format!("{m:?} from {from}"), &g, &e);
    }
    // Both views' span (512 patches): a larger workspace, rebuilt on the fly.
    let all = span_for(&emb.layout, SkipViews::All);
    let spec = signal_spec(&emb.layout, all, SignalLayers::defaults_for(layers));
    let plan = dense_plan(&emb.layout, Some(spec), Some(all));
    compare("dense, both views", &p.llm(&emb, &plan, None).unwrap(), &p.llm_eager(&emb, &plan, None).unwrap());
}

/// The reuse KV base's staging (`gpu_kv_stage`): a serve whose base did not change copies nothing and gives the
/// same bits; a prestaged copy (on its own stream, waited for by the replay) gives the same bits as the serve's
/// own copy; a prestage of another base before a serve of the first is overridden by that serve's copy; and a
/// base changed in place (`apply`) is copied again: its new rows, spliced by a second kept set, must be what the
/// decoder reads (the op-by-op decoder reads the base directly).
#[test]
fn staged_kv_base_is_the_base_the_serve_names() {
    use cleangate_kernels::StreamRole;
    let Some(tp) = cuda() else { return };
    let p = &*tp.p;
    let layers = p.info().layers;
    let (emb, span, _, dense) = primary_dense_setup(p, 7);
    let mut d = p.llm(&emb, &dense, None).unwrap();
    let mut a = KvBase::from_rows(span, std::mem::take(&mut d.kv), layers, 7).expect("dense covers S");
    let (emb8, _, _, dense8) = primary_dense_setup(p, 8);
    let mut d8 = p.llm(&emb8, &dense8, None).unwrap();
    let b = KvBase::from_rows(span, std::mem::take(&mut d8.kv), layers, 8).expect("dense covers S");
    assert_ne!(a.contents_id(), b.contents_id());
    let kept: Vec<usize> = (0..span.len).filter(|i| i % 9 == 0).take(kept_count(0.9, span.len)).collect();
    let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Reuse, 0, None, None);
    let bits = |o: &LlmOutput| o.hidden.to_vec_f32().unwrap().iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    let first = bits(&p.llm(&emb, &plan, Some(&a)).unwrap());
    assert_eq!(bits(&p.llm(&emb, &plan, Some(&a)).unwrap()), first, "the unchanged base, not copied again");
    compare("after base b", &p.llm(&emb, &plan, Some(&b)).unwrap(), &p.llm_eager(&emb, &plan, Some(&b)).unwrap());
    let mark = || p.device().mark(StreamRole::Serve).unwrap().expect("a CUDA mark");
    assert!(p.prestage_kv(&a, &mark()).unwrap(), "the workspace exists and is wide enough");
    assert_eq!(bits(&p.llm(&emb, &plan, Some(&a)).unwrap()), first, "the prestaged base");
    assert!(p.prestage_kv(&b, &mark()).unwrap());
    assert_eq!(bits(&p.llm(&emb, &plan, Some(&a)).unwrap()), first, "a prestage of b, then a serve of a");
    // `apply` with frame 8's K/V of the first kept set; a second, disjoint kept set then splices those rows.
    let kept2: Vec<usize> = (0..span.len).filter(|i| i % 9 == 4).take(kept_count(0.9, span.len)).collect();
    let plan2 = sparse_plan(&emb.layout, span, &kept2, Mechanism::Reuse, 0, None, None);
    let collect = sparse_plan(&emb8.layout, span, &kept, Mechanism::Reuse, 0, None, Some(span));
    let rows = p.llm(&emb8, &collect, Some(&a)).unwrap().kv;
    let stale = bits(&p.llm(&emb, &plan2, Some(&a)).unwrap()); // stages a's contents before the apply
    let before = a.contents_id();
    a.apply(&rows).unwrap();
    assert_ne!(a.contents_id(), before, "new contents, new id");
    let after = p.llm(&emb, &plan2, Some(&a)).unwrap();
    assert_ne!(bits(&after), stale, "the decoder read the staged rows from before the apply");
    compare("after apply", &after, &p.llm_eager(&emb, &plan2, Some(&a)).unwrap());
}

/// The refresh stream's decoder is captured as layer segments (replayed one after another, each starting from
/// the workspace state the previous one left): it must equal the op-by-op decoder too, for the dense pass a
/// refresh runs and for a plan that switches rows inside a segment (delete from 2) or between segments.
#[test]
fn segmented_refresh_decoder_matches_the_op_by_op_decoder() {
    use cleangate_kernels::StreamRole;
    let Some(tp) = cuda() else { return };
    let p = &*tp.p;
    let (emb, span, spec, dense) = primary_dense_setup(p, 5);
    let r = p.llm_on(&emb, &dense, None, StreamRole::Refresh).unwrap();
    compare("refresh stream, dense + signals + K/V", &r, &p.llm_eager(&emb, &dense, None).unwrap());
    let kept: Vec<usize> = (0..span.len).filter(|i| i % 7 == 0).take(kept_count(0.9, span.len)).collect();
    for from in [1, 2] {
        let plan = sparse_plan(&emb.layout, span, &kept, Mechanism::Delete, from, Some(spec.clone()), None);
        let r = p.llm_on(&emb, &plan, None, StreamRole::Refresh).unwrap();
        compare(&format!("refresh stream, delete from {from}"), &r, &p.llm_eager(&emb, &plan, None).unwrap());
    }
}
