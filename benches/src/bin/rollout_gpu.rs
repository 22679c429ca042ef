//! Benchmark in the style of an in-rollout harness (issue 7, DESIGN §6–§7): the engine in-process with its
//! refresh worker (on a GPU: the refresh CUDA stream), two simulated controllers (sessions A and B) each
//! requesting one chunk per actuation window W (default 400 ms, carried in every request). B's request is
//! sent right after A's response, so B's serve runs while A's refresh is on the refresh stream. Episodes of
//! `--episode` chunks; the first `--discard` chunks of each episode (the dense seeding serve) are left out of
//! the serve statistics. One engine per arm, the arms one after another over the same loaded policy; each arm
//! first runs a 4-chunk warm-up episode on a third session (captures, plans), not counted.
//!
//! Per arm: serve p50/p95/p99/max of A (caller clock around `Engine::serve`: receive → actions, IPC
//! excluded): one controller, nothing else on the GPU while it is served (B's refresh ends long before A's
//! next request); the same for B (served while A's refresh runs on the refresh stream, for refresh arms);
//! refresh p50/p95/p99/max (served → refreshed, the worker's histogram), late refreshes (unfinished at the
//! next boundary), overruns (refresh > W) and deadline misses (a serve, plus its refresh for refresh arms,
//! that did not finish within W). Stage p50s (engine clocks) per session.
//!
//!   rollout_gpu [--model synthetic:oft-7b] [--chunks 300] [--window-ms 400] [--episode 50] [--discard 1]
//!               [--arms dense,vc,vp,vc+refresh,vp+refresh] [--device cuda]

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use cleangate_benches::pct_ms;
use cleangate_client::controller::FrameSource;
use cleangate_kernels::{Device, DeviceRequest};
use cleangate_schema::{validate, RequestHeader, RequestKind, ViewShape};
use cleangate_service::engine::{Engine, EngineConfig, LateRefresh, ModelSlot, RefreshStats};
use cleangate_service::model::{LoadOptions, LoadPhase, ModelSource, OftPolicy};
use cleangate_service::skip::presets::preset;

#[derive(Parser)]
struct Args {
    #[arg(long, default_value = "synthetic:oft-7b")]
    model: String,
    /// Serves per arm (split between the two sessions).
    #[arg(long, default_value_t = 300)]
    chunks: usize,
    /// The actuation window W each controller sleeps and each request carries.
    #[arg(long, default_value_t = 400)]
    window_ms: u64,
    /// Chunks per episode (a reset starts the next).
    #[arg(long, default_value_t = 50)]
    episode: u64,
    /// First chunks of each episode left out of the serve statistics.
    #[arg(long, default_value_t = 1)]
    discard: u64,
    /// Presets to run, in order.
    #[arg(long, default_value = "dense,vc,vp,vc+refresh,vp+refresh")]
    arms: String,
    /// Late-refresh policy: stale (default) or wait.
    #[arg(long, default_value = "stale")]
    late: String,
    #[arg(long, default_value = "cuda")]
    device: DeviceRequest,
}

const INSTRUCTION: &str = "pick up the black bowl next to the plate and place it on the cookie box";

fn request(frames: &FrameSource, ep: u64, t: u64, window_us: u32) -> (RequestHeader, Vec<u8>) {
    let s = frames.snapshot(ep, t);
    let mut h =
        RequestHeader { kind: RequestKind::Infer as u32, sequence: t, episode_id: ep, ..RequestHeader::default() };
    let shapes: Vec<ViewShape> = s.views.iter().map(|(hh, w, _)| ViewShape::rgb(*hh, *w)).collect();
    h.set_views(&shapes);
    h.set_proprio(&s.proprio);
    h.set_instruction(INSTRUCTION);
    h.actuation_window_us = window_us;
    (h, s.views.into_iter().flat_map(|(_, _, d)| d).collect())
}

fn ms(us: u64) -> f64 {
    us as f64 / 1e3
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let opened = Device::open(a.device).context("--device")?;
    if let Some(r) = &opened.fallback_reason {
        eprintln!("rollout_gpu: no usable CUDA device ({r}); running on the CPU");
    }
    let device = opened.device;
    let src = ModelSource::parse(&a.model);
    let opts = LoadOptions { device: device.clone(), ..LoadOptions::default() };
    let t = Instant::now();
    let mut last = u64::MAX;
    let policy = OftPolicy::load(&src, &opts, &mut |p| {
        if p.phase == LoadPhase::Tensors && p.total > 0 && p.done * 10 / p.total != last {
            last = p.done * 10 / p.total;
            eprintln!("rollout_gpu: loading {src}: {:>3}% ({:.1} s)", last * 10, t.elapsed().as_secs_f64());
        }
    })
    .with_context(|| format!("loading {src}"))?;
    let policy = std::sync::Arc::new(policy);
    let info = policy.info().clone();
    let frames = FrameSource::synthetic(info.image_size as u32, info.num_views, info.proprio_dim);
    let window = Duration::from_millis(a.window_ms);
    let late = match a.late.as_str() {
        "stale" => LateRefresh::Stale,
        "wait" => LateRefresh::Wait,
        o => anyhow::bail!("--late {o}: use stale or wait"),
    };
    println!(
        "rollout_gpu: {} on {}, W = {} ms, {} serves per arm over 2 sessions, episodes of {} (first {} discarded)",
        info.name, info.device, a.window_ms, a.chunks, a.episode, a.discard
    );
    println!(
        "  {:<11} {:>5} {:>8} {:>8} {:>8} {:>8} | {:>8} {:>8} {:>8} | {:>8} {:>8} {:>8} {:>8} | {:>4} {:>4} {:>4} {:>5}",
        "arm",
        "kept",
        "A p50",
        "p95",
        "p99",
        "max",
        "B p50",
        "p95",
        "p99",
        "ref p50",
        "p95",
        "p99",
        "max",
        "late",
        "over",
        "miss",
        "graph"
    );
    for arm in a.arms.split(',') {
        let skip = preset(arm).map_err(|e| anyhow::anyhow!("{e}"))?;
        let cfg = EngineConfig { skip, late, ..EngineConfig::default() };
        let mut engine = Engine::with_config(ModelSlot::ready(policy.clone()), cfg);
        // Per session (A = 0, B = 1): serve times, and the vision / LLM / head stages.
        let mut serves: [Vec<Duration>; 2] = [Vec::new(), Vec::new()];
        let mut stages: [[Vec<Duration>; 3]; 2] = Default::default();
        let mut kept = 0;
        let mut misses = 0u64;
        let per_session = a.chunks.div_ceil(2) as u64;
        // Warm-up episode on a third session (graph captures, GEMM plans, the refresh stream's first graph),
        // then the worker's statistics start afresh.
        for t in 0..4u64 {
            let (h, payload) = request(&frames, 99, t, window.as_micros() as u32);
            let v = validate(&h, payload.len()).map_err(|e| anyhow::anyhow!("{e}"))?;
            engine.serve(7, &v, &payload).map_err(|e| anyhow::anyhow!("{e}"))?;
            std::thread::sleep(window / 4);
        }
        std::thread::sleep(window);
        {
            let st = engine.refresh_stats();
            let mut st = st.lock().map_err(|_| anyhow::anyhow!("refresh stats poisoned"))?;
            *st = RefreshStats::default();
        }
        let captures_before = policy.graph_captures();
        for i in 0..per_session {
            let tick = Instant::now();
            let (ep, t) = (i / a.episode, i % a.episode);
            for client in 0..2u128 {
                let (h, payload) = request(&frames, 100 + 2 * ep + client as u64, t, window.as_micros() as u32);
                let v = validate(&h, payload.len()).map_err(|e| anyhow::anyhow!("{e}"))?;
                let s0 = Instant::now();
                let served = engine.serve(client, &v, &payload).map_err(|e| anyhow::anyhow!("{e}"))?;
                let took = s0.elapsed();
                if took > window {
                    misses += 1;
                }
                if t >= a.discard {
                    let c = client as usize;
                    serves[c].push(took);
                    for (v, us) in stages[c].iter_mut().zip([served.vision_us, served.llm_us, served.head_us]) {
                        v.push(Duration::from_micros(us as u64));
                    }
                    kept = served.kept_tokens;
                }
            }
            let spent = tick.elapsed();
            if spent < window {
                std::thread::sleep(window - spent);
            }
        }
        // Let the last refreshes land before reading the worker's statistics.
        std::thread::sleep(window);
        let st = engine.refresh_stats();
        let st = st.lock().map_err(|_| anyhow::anyhow!("refresh stats poisoned"))?;
        let has_refresh = st.latency.len() > 0;
        let r = |q: f64| if has_refresh { ms(st.latency.value_at_quantile(q)) } else { f64::NAN };
        let [s_a, s_b] = &serves;
        println!(
            "  {:<11} {:>5} {:>8.2} {:>8.2} {:>8.2} {:>8.2} | {:>8.2} {:>8.2} {:>8.2} | {:>8.2} {:>8.2} {:>8.2} {:>8.2} | {:>4} {:>4} {:>4} {:>5}",
            arm,
            kept,
            pct_ms(s_a, 0.5),
            pct_ms(s_a, 0.95),
            pct_ms(s_a, 0.99),
            pct_ms(s_a, 1.0),
            pct_ms(s_b, 0.5),
            pct_ms(s_b, 0.95),
            pct_ms(s_b, 0.99),
            r(0.5),
            r(0.95),
            r(0.99),
            if has_refresh { ms(st.latency.max()) } else { f64::NAN },
            st.late,
            st.overruns,
            misses + st.overruns,
            policy.graph_captures() - captures_before,
        );
        for (name, [sv, sl, sh]) in ["A", "B"].iter().zip(&stages) {
            println!(
                "  {:<11} {name} ({} serves) stage p50: vision {:.2}, llm {:.2}, head {:.2} (engine clocks)",
                "",
                sv.len(),
                pct_ms(sv, 0.5),
                pct_ms(sl, 0.5),
                pct_ms(sh, 0.5)
            );
        }
    }
    println!(
        "  times in ms; A = one controller alone on the GPU; B = served right after A, while A's refresh runs \
         (refresh arms); graph = new captures in the arm"
    );
    Ok(())
}
