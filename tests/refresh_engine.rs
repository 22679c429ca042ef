//! The actuation-slack refresh engine on the CPU (DESIGN §6), driven through `Engine::serve` with the
//! real `synthetic:oft-tiny` policy and the real refresh worker:
//! - under randomised refresh timing and request spacing, no serve ever reads a half-written shadow:
//!   gate and KV base always carry the same version, versions never go back, and a swapped-in product
//!   equals a fresh dense pass over the frame of the chunk it claims;
//! - in `stale` mode a serve issued while a refresh is in flight does not wait for it, the late refresh
//!   is counted, and that serve uses the previous version; the next boundary after it finishes swaps it in;
//! - in `wait` mode the serve waits and uses the new version;
//! - an episode reset clears the session (dense again, version 0, the old refresh is never swapped in).

mod policy_common;
use policy_common as common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use cleangate_kernels::StreamRole;
use cleangate_schema::{validate, RequestHeader, RequestKind, ViewShape, REQUEST_FLAG_RESET};
use cleangate_service::engine::{Engine, EngineConfig, LateRefresh, ModelSlot, RefreshOptions, Served};
use cleangate_service::model::OftPolicy;
use cleangate_service::skip::presets::preset;
use cleangate_service::skip::serve::refresh_products;

struct Req {
    header: RequestHeader,
    payload: Vec<u8>,
}

fn request(ep: u64, t: u64, reset: bool) -> Req {
    let (views, proprio) = common::frame(ep, t);
    let mut h =
        RequestHeader { kind: RequestKind::Infer as u32, sequence: t, episode_id: ep, ..RequestHeader::default() };
    if reset {
        h.flags |= REQUEST_FLAG_RESET;
    }
    let shapes: Vec<ViewShape> = views.iter().map(|(hh, w, _)| ViewShape::rgb(*hh, *w)).collect();
    h.set_views(&shapes);
    h.set_proprio(&proprio);
    h.set_instruction(common::INSTRUCTION);
    h.actuation_window_us = 400_000;
    let payload = views.into_iter().flat_map(|(_, _, d)| d).collect();
    Req { header: h, payload }
}

fn serve(engine: &mut Engine, client: u128, r: &Req) -> Served {
    let v = validate(&r.header, r.payload.len()).expect("valid request");
    engine.serve(client, &v, &r.payload).expect("served")
}

/// Chunk `t`'s embeddings, computed directly from the same request bytes the engine sees.
fn embed_frame(p: &OftPolicy, ep: u64, t: u64) -> cleangate_service::model::policy::Embeddings {
    let r = request(ep, t, false);
    let v = validate(&r.header, r.payload.len()).unwrap();
    let views: Vec<_> = v
        .split_views(&r.payload)
        .map(|(sh, d)| cleangate_service::model::ViewRef {
            height: sh.height as usize,
            width: sh.width as usize,
            data: d,
        })
        .collect();
    let input = cleangate_service::model::PolicyInput { views: &views, proprio: v.proprio, instruction: v.instruction };
    p.embed(&input).unwrap()
}

fn engine(p: &Arc<OftPolicy>, preset_name: &str, late: LateRefresh, opts: RefreshOptions) -> Engine {
    let cfg =
        EngineConfig { skip: preset(preset_name).unwrap(), late, refresh_options: opts, ..EngineConfig::default() };
    Engine::with_config(ModelSlot::ready(Arc::clone(p)), cfg)
}

/// splitmix64 for the request spacing.
fn rand(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[test]
fn no_serve_reads_a_half_written_shadow_under_random_timing() {
    for tp in common::policies() {
        let opts = RefreshOptions { delay: Duration::ZERO, jitter: Duration::from_millis(120) };
        let mut e = engine(&tp.p, "reuse+refresh", LateRefresh::Stale, opts);
        let mut rng = 7u64;
        let mut last = [0u64; 2];
        let mut seen_swap = [false; 2];
        for t in 0..24u64 {
            for c in 0..2u128 {
                let s = serve(&mut e, c, &request(10 + c as u64, t, false));
                assert_eq!(s.episode_chunk, t);
                if t == 0 {
                    assert_eq!((s.version, s.kept_tokens), (0, 256), "the first chunk is dense");
                    continue;
                }
                assert_eq!(s.kept_tokens, 26);
                // Gate and base come from the same refresh: one version, never torn.
                assert_eq!(
                    s.kv_version,
                    Some(s.version),
                    "chunk {t}: gate v{} with base {:?}",
                    s.version,
                    s.kv_version
                );
                assert!(s.version < t, "chunk {t} read products of its own or a later frame ({})", s.version);
                assert!(s.version >= last[c as usize], "version went back: {} after {}", s.version, last[c as usize]);
                seen_swap[c as usize] |= s.version > 0;
                last[c as usize] = s.version;
            }
            std::thread::sleep(Duration::from_millis(rand(&mut rng) % 60));
        }
        // The spacing above is shorter than most refreshes (jitter up to 120 ms), so most serves find theirs
        // unfinished and a session may see no swap at all (s23a: one did, over 23 chunks). A pause longer than
        // the worker needs for the two sessions' newest jobs (each a dense pass plus ≤ 120 ms of jitter; the
        // CPU's slowest refresh above took ≈ 0.4 s including its wait in the queue), then one more chunk each:
        // it must swap in the newest finished products, untorn.
        std::thread::sleep(Duration::from_millis(1500));
        for c in 0..2u128 {
            let s = serve(&mut e, c, &request(10 + c as u64, 24, false));
            assert_eq!(
                s.kv_version,
                Some(s.version),
                "after the pause: gate v{} with base {:?}",
                s.version,
                s.kv_version
            );
            assert!(s.version > last[c as usize] && s.version < 24, "session {c}: v{} after the pause", s.version);
            seen_swap[c as usize] = true;
        }
        let st = e.refresh_stats();
        let st = st.lock().unwrap();
        // What the worker did, for a failure to explain itself (slow refreshes show as superseded jobs).
        let what = format!(
            "{}: swaps seen {seen_swap:?}, refreshes finished {}, superseded {}, failed {}, late {}, latency p50 {} µs \
             max {} µs, GEMM shapes tuned {}",
            tp.name,
            st.finished,
            st.superseded,
            st.failed,
            st.late,
            st.latency.value_at_quantile(0.5),
            st.latency.max(),
            cleangate_kernels::cuda::blas::tune_records().len()
        );
        assert!(seen_swap.iter().all(|&s| s), "no refresh was ever swapped in ({what})");
        assert!(st.finished > 0 && st.failed == 0, "{what}");
        eprintln!("{what}");
    }
}

#[test]
fn swapped_in_products_equal_a_dense_pass_over_their_frame() {
    for tp in common::policies() {
        let mut e = engine(&tp.p, "delete+refresh", LateRefresh::Wait, RefreshOptions::default());
        let cfg = preset("delete+refresh").unwrap();
        for t in 0..4 {
            serve(&mut e, 1, &request(3, t, false));
        }
        // After chunk 3 the session's active products are the refresh of chunk 2 (wait mode swaps each boundary).
        let s = serve(&mut e, 1, &request(3, 4, false));
        assert_eq!(s.version, 3);
        // The products the next serve reads must be exactly a dense pass over chunk 3's frame.
        let (version, active) = e.active_signals(1).expect("session has products");
        assert_eq!(version, 3);
        let emb = embed_frame(&tp.p, 3, 3);
        let fresh = refresh_products(&tp.p, &cfg, &emb, 3, StreamRole::Refresh).unwrap();
        assert_eq!(active, fresh.signals, "the swapped-in gate is not the dense pass over its frame");
        assert!(active.from_dense && active.action_attn.iter().all(|&x| x > 0.0));
        // and not the dense pass over a neighbouring frame
        let emb2 = embed_frame(&tp.p, 3, 2);
        assert_ne!(active, refresh_products(&tp.p, &cfg, &emb2, 2, StreamRole::Refresh).unwrap().signals);
    }
}

#[test]
fn stale_mode_does_not_wait_counts_the_late_refresh_and_uses_the_previous_version() {
    for tp in common::policies() {
        let delay = Duration::from_millis(1500);
        let mut e =
            engine(&tp.p, "reuse+refresh", LateRefresh::Stale, RefreshOptions { delay, jitter: Duration::ZERO });
        serve(&mut e, 1, &request(5, 0, false)); // dense, seeds v0
        let s1 = serve(&mut e, 1, &request(5, 1, false)); // sparse on v0, queues refresh(1)
        assert_eq!(s1.version, 0);
        let t = Instant::now();
        let s2 = serve(&mut e, 1, &request(5, 2, false)); // refresh(1) is still in flight
        let took = t.elapsed();
        assert!(s2.late_refresh, "the boundary did not see the refresh as late");
        assert_eq!(s2.version, 0, "a late refresh must leave the previous version in place");
        assert!(took < delay, "the stale serve waited for the refresh ({took:?})");
        assert_eq!(e.refresh_stats().lock().unwrap().late, 1);
        // Once refresh(1) (or the newer refresh(2)) has finished, the next boundary swaps it in.
        std::thread::sleep(delay * 2 + Duration::from_millis(500));
        let s3 = serve(&mut e, 1, &request(5, 3, false));
        assert!(s3.version >= 1 && !s3.late_refresh, "{} {}", s3.version, s3.late_refresh);
    }
}

#[test]
fn wait_mode_waits_and_uses_the_new_version() {
    for tp in common::policies() {
        let delay = Duration::from_millis(600);
        let mut e = engine(&tp.p, "vp+refresh", LateRefresh::Wait, RefreshOptions { delay, jitter: Duration::ZERO });
        serve(&mut e, 1, &request(6, 0, false));
        serve(&mut e, 1, &request(6, 1, false));
        let s2 = serve(&mut e, 1, &request(6, 2, false));
        assert_eq!(s2.version, 1);
        assert!(!s2.late_refresh);
        assert!(s2.swap_wait_us > 100_000, "waited only {} µs", s2.swap_wait_us);
        assert_eq!(e.refresh_stats().lock().unwrap().late, 0);
    }
}

#[test]
fn reset_clears_the_session() {
    for tp in common::policies() {
        let delay = Duration::from_millis(800);
        let mut e = engine(&tp.p, "reuse+refresh", LateRefresh::Wait, RefreshOptions { delay, jitter: Duration::ZERO });
        for t in 0..3 {
            serve(&mut e, 1, &request(8, t, false));
        }
        // chunk 2 queued refresh(2); reset before it lands.
        let s = serve(&mut e, 1, &request(8, 3, true));
        assert_eq!((s.episode_chunk, s.version, s.kept_tokens), (0, 0, 256), "reset must restart dense at chunk 0");
        std::thread::sleep(delay + Duration::from_millis(300));
        let s = serve(&mut e, 1, &request(8, 4, false));
        assert_eq!(s.episode_chunk, 1);
        assert_eq!(s.version, 0, "a refresh from before the reset was swapped in");
        // A new episode id also starts afresh, and another client's session is untouched.
        let other = serve(&mut e, 2, &request(9, 0, false));
        assert_eq!(other.episode_chunk, 0);
        let s = serve(&mut e, 1, &request(11, 0, false));
        assert_eq!(s.episode_chunk, 0);
    }
}

#[test]
fn retired_kv_bases_are_freed_by_the_refresh_worker() {
    // Under reuse each swapped-in refresh replaces the active KV base; the engine thread hands the old one to the
    // worker instead of freeing its buffers before the serve's first launch.
    for tp in common::policies() {
        let mut e = engine(&tp.p, "reuse+refresh", LateRefresh::Wait, RefreshOptions::default());
        let chunks = 6u64;
        for t in 0..chunks {
            let s = serve(&mut e, 1, &request(12, t, false));
            if t >= 2 {
                assert_eq!(s.version, t - 1, "wait mode swaps in the previous chunk's refresh");
            }
        }
        // Boundaries 2..chunks each retired the base they replaced (chunk 0's dense base, then each refresh's).
        let want = chunks - 2;
        let t0 = Instant::now();
        loop {
            let retired = e.refresh_stats().lock().unwrap().retired;
            if retired >= want {
                assert_eq!(retired, want, "more bases retired than boundaries that replaced one");
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "the worker freed {retired} of {want} retired bases");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

#[test]
fn the_skip_warm_up_captures_what_a_sessions_first_sparse_serves_need_and_leaves_them_nothing_else() {
    // The service's warm-up runs a private session of its skip mode (`warm_up_skip`) so that the first real sparse
    // serve captures no graph and times no GEMM on the serve path. At r = 0.75, a kept count no other test of this
    // binary uses, so the shapes are new here: on CUDA the session that follows must add no capture. On both
    // devices it must see only its own products: chunk 0 dense, then in wait mode each chunk the refresh of the one
    // before, never a version of the warm-up's session.
    use cleangate_service::engine::{warm_up_skip, SkipWarmUp};
    for tp in common::policies() {
        for name in ["vc+refresh", "vp+refresh"] {
            let mut skip = preset(name).unwrap();
            skip.skip_ratio = 0.75;
            // The prompt the session below sends: each prompt length has graphs of its own.
            let w = SkipWarmUp {
                skip: skip.clone(),
                refresh_off_path: true,
                instructions: vec![common::INSTRUCTION.into()],
            };
            let sparse = warm_up_skip(&tp.p, &w).unwrap();
            assert!(sparse >= 1, "{} {name}: the warm-up served no sparse chunk", tp.name);
            let captures = tp.p.graph_captures();
            let cfg = EngineConfig { skip: skip.clone(), late: LateRefresh::Wait, ..EngineConfig::default() };
            let mut e = Engine::with_config(ModelSlot::ready(Arc::clone(&tp.p)), cfg);
            let kept = skip.kept(256) as u32;
            for t in 0..4u64 {
                let s = serve(&mut e, 7, &request(21, t, false));
                let want = if t == 0 { (0, 256) } else { (t - 1, kept) };
                assert_eq!((s.version, s.kept_tokens), want, "{} {name}: chunk {t}", tp.name);
            }
            if tp.cuda {
                assert_eq!(tp.p.graph_captures(), captures, "{name}: a serve after the warm-up captured a graph");
            }
        }
    }
}

#[test]
fn a_warm_up_prompt_the_policy_rejects_is_left_out_not_fatal() {
    // `--warm-instruction` with a prompt over the length limit: the warm-up leaves it out (with a warning) and warms
    // the others, or the default prompt when none is left, instead of failing the service's start.
    use cleangate_service::engine::warm_up_for;
    let long = "x".repeat(cleangate_service::model::tokenizer::MAX_INSTRUCTION_CHARS + 1);
    for tp in common::policies() {
        assert!(tp.p.layout_for(&long).is_err(), "{}: the long prompt is rejected at requests", tp.name);
        warm_up_for(&tp.p, &[long.clone(), common::INSTRUCTION.to_string()]).expect("the valid prompt is warmed");
        warm_up_for(&tp.p, &[long.clone()]).expect("the default prompt is warmed");
    }
}
