//! Benchmark in the style of an in-rollout harness (issue 7, DESIGN §6–§7): the engine in-process with its
//! refresh worker (on a GPU: the refresh CUDA stream) and two simulated controllers (sessions A and B), each
//! requesting one chunk per actuation window W (default 400 ms, carried in every request). Episodes of
//! `--episode` chunks; the first `--discard` chunks of each episode (the dense seeding serve) are left out of
//! the serve statistics. One engine per arm, the arms one after another over the same loaded policy; each arm
//! first runs a 4-chunk warm-up episode on a third session (captures, plans), not counted. Two phases per arm:
//!
//! 1. The rollout (`--chunks` serves, half per session): B's window starts `--offset-ms` (default W/2) after
//!    A's, as two controllers with their own clocks would, so each serve and each refresh has the GPU to
//!    itself — what one robot per robot PC sees, at half the wall time of one controller alone. Serve
//!    p50/p95/p99/max per session (caller clock around `Engine::serve`: receive → actions, IPC excluded),
//!    refresh p50/p95/p99/max (served → refreshed, the worker's histogram), late refreshes (unfinished at the
//!    next boundary), overruns (refresh > W) and deadline misses (a serve that did not finish within W, or an
//!    overrun). Stage p50s (engine clocks) per session.
//! 2. Contention (`--contention-chunks` serves, refresh arms only): B's request is sent right after A's
//!    response, so B's serve runs while A's refresh is on the refresh stream (and A's refresh yields to it):
//!    B's serve p50/p95/p99 and the refresh latency under contention.
//!
//!   rollout_gpu [--model synthetic:oft-7b] [--chunks 300] [--contention-chunks 100] [--window-ms 400]
//!               [--offset-ms W/2] [--episode 50] [--discard 1] [--arms dense,vc,vp,vc+refresh,vp+refresh]
//!               [--device cuda] [--frame-size 224]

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
#[command(about = "In-rollout benchmark of the refresh engine: per arm (preset), two simulated controllers whose \
             actuation windows start --offset-ms apart (each serve and refresh alone on the GPU), then, for \
             refresh arms, a contention phase with B sent right after A's response. Prints serve p50/p95/p99/max \
             per controller, refresh p50/p95/p99/max, late refreshes, overruns and deadline misses.")]
struct Args {
    /// The policy: a checkpoint directory or `synthetic:<preset>` (oft-7b, oft-tiny, …).
    #[arg(long, default_value = "synthetic:oft-7b")]
    model: String,
    /// Serves per arm in the rollout phase (split between the two sessions).
    #[arg(long, default_value_t = 300)]
    chunks: usize,
    /// Serves per refresh arm in the contention phase (B right after A; 0: no such phase).
    #[arg(long, default_value_t = 100)]
    contention_chunks: usize,
    /// Start of B's window after A's in the rollout phase (default W/2).
    #[arg(long)]
    offset_ms: Option<u64>,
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
    /// cuda, cpu or auto (cuda when there is a GPU).
    #[arg(long, default_value = "cuda")]
    device: DeviceRequest,
    /// Height and width of the controllers' views (default: the model's, 224). Another size is resized by the
    /// service: on the host, or on the GPU with CLEANGATE_GPU_RESIZE=1; the upload stage shows the difference.
    #[arg(long)]
    frame_size: Option<u32>,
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
    // The service's warm-up (the ViT GEMMs' in-graph choice among it), so that the arms run what it serves.
    cleangate_service::engine::warm_up(&policy).context("the service's warm-up")?;
    let policy = std::sync::Arc::new(policy);
    let info = policy.info().clone();
    let size = a.frame_size.unwrap_or(info.image_size as u32);
    let frames = FrameSource::synthetic(size, info.num_views, info.proprio_dim);
    let window = Duration::from_millis(a.window_ms);
    let late = match a.late.as_str() {
        "stale" => LateRefresh::Stale,
        "wait" => LateRefresh::Wait,
        o => anyhow::bail!("--late {o}: use stale or wait"),
    };
    let offset = Duration::from_millis(a.offset_ms.unwrap_or(a.window_ms / 2));
    anyhow::ensure!(offset < window, "--offset-ms must be below --window-ms");
    println!(
        "rollout_gpu: {} on {}, W = {} ms, {} serves per arm over 2 sessions (B's window {} ms after A's), \
         episodes of {} (first {} discarded); then {} contention serves per refresh arm (B right after A)",
        info.name,
        info.device,
        a.window_ms,
        a.chunks,
        offset.as_millis(),
        a.episode,
        a.discard,
        a.contention_chunks
    );
    println!("  {:<11} {:>5} {} {:>5}", "arm", "kept", PhaseResult::header(), "graph");
    let mut contention_rows = Vec::new();
    for arm in a.arms.split(',') {
        let skip = preset(arm).map_err(|e| anyhow::anyhow!("{e}"))?;
        // CLEANGATE_DECODER_TUNE=1: the service's skip warm-up, whose last step chooses the arm's decoder GEMMs in its
        // own graph (`engine::decoder_tune`); its line goes to stderr.
        if cleangate_service::engine::decoder_tune::decoder_tune_default() {
            let w = cleangate_service::engine::SkipWarmUp {
                skip: skip.clone(),
                refresh_off_path: true,
                instructions: Vec::new(),
            };
            cleangate_service::engine::warm_up_skip(&policy, &w).map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        let cfg = EngineConfig { skip, late, ..EngineConfig::default() };
        let mut engine = Engine::with_config(ModelSlot::ready(policy.clone()), cfg);
        // Warm-up episode on a third session (graph captures, GEMM plans, the refresh stream's first graph).
        for t in 0..4u64 {
            let (h, payload) = request(&frames, 99, t, window.as_micros() as u32);
            let v = validate(&h, payload.len()).map_err(|e| anyhow::anyhow!("{e}"))?;
            engine.serve(7, &v, &payload).map_err(|e| anyhow::anyhow!("{e}"))?;
            std::thread::sleep(window / 4);
        }
        std::thread::sleep(window);
        let captures_before = policy.graph_captures();
        let run = Phase { frames: &frames, window, episode: a.episode, discard: a.discard };
        let p = run.run(&mut engine, a.chunks.div_ceil(2) as u64, offset, 100)?;
        println!("  {arm:<11} {:>5} {} {:>5}", p.kept, p.columns(), policy.graph_captures() - captures_before);
        for (name, [su, sv, sl, sh, sg, sw]) in ["A", "B"].iter().zip(&p.stages) {
            println!(
                "  {:<11} {name} ({} serves) stage p50: upload {:.3}, vision {:.2}, llm {:.2} (decoder wait {:.3}), head {:.2} (engine clocks), gate host {:.3}",
                "",
                sv.len(),
                pct_ms(su, 0.5),
                pct_ms(sv, 0.5),
                pct_ms(sl, 0.5),
                pct_ms(sw, 0.5),
                pct_ms(sh, 0.5),
                pct_ms(sg, 0.5)
            );
        }
        let trace = cleangate_service::model::upload_trace::report();
        if !trace.is_empty() {
            println!("  {:<11} upload trace (host µs a step, median): {trace}", "");
        }
        if p.refreshes > 0 && a.contention_chunks > 0 {
            let c = run.run(&mut engine, a.contention_chunks.div_ceil(2) as u64, Duration::ZERO, 1000)?;
            contention_rows.push(format!("  {arm:<11} {}", c.columns()));
        }
    }
    println!(
        "  times in ms; A and B = two controllers whose windows start --offset-ms apart (each serve and refresh \
         alone on the GPU); graph = new captures in the arm"
    );
    if !contention_rows.is_empty() {
        println!(
            "  contention (B sent right after A's response: B's serve runs while A's refresh is on the refresh stream)"
        );
        println!("  {:<11} {}", "arm", PhaseResult::header());
        for row in contention_rows {
            println!("{row}");
        }
    }
    Ok(())
}

/// One phase of an arm: `windows` actuation windows, A's request at each window's start and B's `offset`
/// later (zero: right after A's response). Episode ids ep_base + 2·episode (A) and + 1 (B).
struct Phase<'a> {
    frames: &'a FrameSource,
    window: Duration,
    episode: u64,
    discard: u64,
}

struct PhaseResult {
    /// Per session (A = 0, B = 1): serve times, and the upload / vision / LLM / head stages and the gate's host
    /// time.
    serves: [Vec<Duration>; 2],
    stages: [[Vec<Duration>; 6]; 2],
    kept: u32,
    /// Serves longer than W.
    misses: u64,
    /// Refresh p50/p95/p99/max in ms (NaN without refreshes).
    refresh_q: [f64; 4],
    refreshes: u64,
    late: u64,
    overruns: u64,
}

impl PhaseResult {
    /// The column names of `columns`.
    fn header() -> String {
        format!(
            "{:>8} {:>8} {:>8} {:>8} | {:>8} {:>8} {:>8} | {:>8} {:>8} {:>8} {:>8} | {:>4} {:>4} {:>4}",
            "A p50", "p95", "p99", "max", "B p50", "p95", "p99", "ref p50", "p95", "p99", "max", "late", "over", "miss"
        )
    }

    /// A's serve p50/p95/p99/max, B's p50/p95/p99, refresh p50/p95/p99/max (ms), late, overruns, misses.
    fn columns(&self) -> String {
        let ([a, b], r) = (&self.serves, &self.refresh_q);
        format!(
            "{:>8.2} {:>8.2} {:>8.2} {:>8.2} | {:>8.2} {:>8.2} {:>8.2} | {:>8} {:>8} {:>8} {:>8} | {:>4} {:>4} {:>4}",
            pct_ms(a, 0.5),
            pct_ms(a, 0.95),
            pct_ms(a, 0.99),
            pct_ms(a, 1.0),
            pct_ms(b, 0.5),
            pct_ms(b, 0.95),
            pct_ms(b, 0.99),
            refresh_cell(r[0]),
            refresh_cell(r[1]),
            refresh_cell(r[2]),
            refresh_cell(r[3]),
            self.late,
            self.overruns,
            self.misses + self.overruns
        )
    }
}

/// A refresh column's cell: the time in ms, or "–" for an arm that ran no refresh (its quantiles are NaN).
fn refresh_cell(ms: f64) -> String {
    if ms.is_nan() {
        "–".to_string()
    } else {
        format!("{ms:.2}")
    }
}

impl Phase<'_> {
    fn run(&self, engine: &mut Engine, windows: u64, offset: Duration, ep_base: u64) -> anyhow::Result<PhaseResult> {
        // The worker's statistics start afresh with the phase.
        {
            let st = engine.refresh_stats();
            let mut st = st.lock().map_err(|_| anyhow::anyhow!("refresh stats poisoned"))?;
            *st = RefreshStats::default();
        }
        let mut serves: [Vec<Duration>; 2] = [Vec::new(), Vec::new()];
        let mut stages: [[Vec<Duration>; 6]; 2] = Default::default();
        let (mut kept, mut misses) = (0, 0u64);
        let wus = self.window.as_micros() as u32;
        for i in 0..windows {
            let tick = Instant::now();
            let (ep, t) = (i / self.episode, i % self.episode);
            for client in 0..2u128 {
                if client == 1 && offset > Duration::ZERO {
                    let spent = tick.elapsed();
                    if spent < offset {
                        std::thread::sleep(offset - spent);
                    }
                }
                let (h, payload) = request(self.frames, ep_base + 2 * ep + client as u64, t, wus);
                let v = validate(&h, payload.len()).map_err(|e| anyhow::anyhow!("{e}"))?;
                let s0 = Instant::now();
                let served = engine.serve(client, &v, &payload).map_err(|e| anyhow::anyhow!("{e}"))?;
                let took = s0.elapsed();
                if took > self.window {
                    misses += 1;
                }
                if t >= self.discard {
                    let c = client as usize;
                    serves[c].push(took);
                    for (v, us) in stages[c].iter_mut().zip([
                        served.upload_us,
                        served.vision_us,
                        served.llm_us,
                        served.head_us,
                        served.gate_us,
                        served.decoder_wait_us,
                    ]) {
                        v.push(Duration::from_micros(us as u64));
                    }
                    kept = served.kept_tokens;
                }
            }
            let spent = tick.elapsed();
            if spent < self.window {
                std::thread::sleep(self.window - spent);
            }
        }
        // Let the last refreshes land before reading the worker's statistics.
        std::thread::sleep(self.window);
        let st = engine.refresh_stats();
        let st = st.lock().map_err(|_| anyhow::anyhow!("refresh stats poisoned"))?;
        let n = st.latency.len();
        let q = |p: f64| if n > 0 { ms(st.latency.value_at_quantile(p)) } else { f64::NAN };
        let refresh_q = [q(0.5), q(0.95), q(0.99), if n > 0 { ms(st.latency.max()) } else { f64::NAN }];
        Ok(PhaseResult { serves, stages, kept, misses, refresh_q, refreshes: n, late: st.late, overruns: st.overruns })
    }
}
