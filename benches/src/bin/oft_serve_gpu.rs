//! Benchmark: the dense OpenVLA-OFT serve on a CUDA device (default `synthetic:oft-7b`, bf16 weights and
//! activations): 2 views (224×224), a 34-token prompt. Loads (weights uploaded once), warms up, then N timed
//! runs of embed (preprocessing + both ViTs + projectors + E) → LLM (dense) → action head + un-normalise.
//! The device is synchronised before every clock read, so each stage's time is its finished GPU work.
//! Prints p50/p95/p99 of vision, llm, head and total, and achieved TFLOP/s (8.85 TFLOP per query, DESIGN
//! §10) against the measured bf16 GEMM ceiling (778 TFLOP/s).
//!
//! `serve` is the same query end to end without the stage synchronisations (what a request costs, IPC
//! excluded). `--sweep` adds DESIGN §10's sparse table in the same run: `serve_chunk` (the engine's serve
//! path: embed, gate selection, sparse decoder, head) for reuse and delete at r ∈ {0.5, 0.7, 0.9, 0.97},
//! primary-only and both views, attention gate with clean provenance (products seeded by a dense serve,
//! not timed), with the dense serve as the baseline; also the `vc+refresh` and `vp+refresh` presets and
//! delete from layer 3 with the attention gate. Per arm: serve p50/p95/p99, the stage p50s by the engine's
//! clock (vision, LLM, head) and the gate selection's host time.
//!
//!   oft_serve_gpu [--runs 50] [--warmup 5] [--dtype bf16|f32] [--model synthetic:oft-7b] [--device cuda]
//!                 [--sweep [--arm NAME]...] [--gap-ms 0]

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use cleangate_benches::{pct_ms, report, view};
use cleangate_kernels::{DType, Device, DeviceRequest};
use cleangate_service::model::{LlmPlan, LoadOptions, LoadPhase, ModelSource, OftPolicy, PolicyInput, ViewRef};

/// FLOP of one dense OFT-7B query (2 views, N = 34): DESIGN §10.
const QUERY_TFLOP: f64 = 8.85;
/// Measured cuBLASLt bf16 GEMM ceiling on the H100 (DESIGN §10).
const CEILING_TFLOPS: f64 = 778.0;
/// The benchmark's prompt: 34 tokens after BOS with the synthetic tokenizer (checked at start).
const PROMPT_TOKENS: usize = 34;

#[derive(Parser)]
#[command(about = "Dense OpenVLA-OFT serve benchmark (2 views, 34 prompt tokens, IPC excluded): p50/p95/p99/max of \
             the vision, LLM and head stages and the whole serve, achieved TFLOP/s; with --sweep also the sparse \
             serves (reuse/delete × skip ratio × views) in the same run.")]
struct Args {
    /// Timed serves (after the warm-up).
    #[arg(long, default_value_t = 50)]
    runs: usize,
    /// Untimed serves first (graph captures, GEMM plans, caches).
    #[arg(long, default_value_t = 5)]
    warmup: usize,
    /// Weights and activations on CUDA: bf16 (bf16 GEMMs, f32 accumulation) or f32 (true f32).
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// Model source (a synthetic preset or a checkpoint directory).
    #[arg(long, default_value = "synthetic:oft-7b")]
    model: String,
    /// cuda (default; fails without a GPU), auto or cpu.
    #[arg(long, default_value = "cuda")]
    device: DeviceRequest,
    /// The dataset whose action statistics un-normalise the actions (default: the checkpoint's only one).
    #[arg(long)]
    unnorm_key: Option<String>,
    /// Also time sparse serves (reuse/delete × r × views) against dense in the same run.
    #[arg(long)]
    sweep: bool,
    /// Idle milliseconds before each timed serve (0: back to back). A robot asks once per actuation window, so
    /// its GPU idles between serves, where back-to-back serves hold it under sustained load (clocks, power).
    /// The idle time is not part of any timing.
    #[arg(long, default_value_t = 0)]
    gap_ms: u64,
    /// With --sweep: before every timed serve of a reuse arm, give its KV base new contents (`KvBase::renew`), as
    /// a refresh's swap-in does at each chunk boundary of a rollout, so the decoder restages it every serve (its
    /// 64 copies, 134 MB for the primary view, beside the vision stage: `gpu_kv_stage`). Without it the base seeded
    /// once stays in the staging buffer and no serve copies it.
    #[arg(long)]
    restage: bool,
    /// With --sweep: only the arms named (repeatable; the names the table prints, e.g. "delete primary
    /// r=0.9" or "dense"), e.g. to profile one sparse serve (benches/gpu/profile.sh, PROFILE_ARGS).
    #[arg(long = "arm", value_name = "NAME")]
    arms: Vec<String>,
    /// After the dense table: ROUNDS rounds of the dense serve alternating the embedding graph's two ViT
    /// layouts in this process, forked branches then the padded pair (`OftPolicy::set_paired_vision`), `--runs`
    /// serves each; vision and serve p50 per round. The pair's first replay captures outside the timing.
    #[arg(long, value_name = "ROUNDS", default_value_t = 0)]
    vision_ab: usize,
    /// After the dense table: choose the ViT branches' cuBLASLt algorithms by timing the whole embedding stage
    /// (one GEMM shape at a time, `--runs` embeds a candidate), print what each candidate measured, then ROUNDS
    /// rounds of the dense serve alternating the heuristic's picks and the tuned ones. Seconds of GPU time.
    #[arg(long, value_name = "ROUNDS", default_value_t = 0)]
    tune_vision: usize,
    /// Skip the service's warm-up (`engine::warm_up`: one forward on black frames with its own instruction,
    /// the head graph check, the vision GEMM search), which every other run does first so that it times what
    /// the service serves. An A/B switch for what that history changes.
    #[arg(long)]
    no_service_warm_up: bool,
    /// At the end, print the serve stream's cached GEMM plans (shape, pointer alignments, the algorithm in use),
    /// one line each, to compare two processes.
    #[arg(long)]
    plans: bool,
}

/// An instruction of exactly `n` prompt tokens (after BOS) for this policy's tokenizer, if one is found.
fn instruction_of(policy: &OftPolicy, n: usize) -> anyhow::Result<String> {
    let words = ["put", "the", "black", "bowl", "on", "plate", "pick", "up", "red", "mug", "and", "place", "it"];
    let mut s = String::new();
    for i in 0..4 * n {
        if i > 0 {
            s.push(' ');
        }
        s.push_str(words[i % words.len()]);
        let (_, layout) = policy.layout_for(&s)?;
        if layout.prompt_tokens() == n {
            return Ok(s);
        }
        if layout.prompt_tokens() > n {
            break;
        }
    }
    anyhow::bail!("no instruction of exactly {n} prompt tokens found")
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    // Checked before the minutes of loading: an --arm without --sweep, or one the sweep does not have.
    anyhow::ensure!(a.arms.is_empty() || a.sweep, "--arm selects sweep arms: it needs --sweep");
    let arms = sweep_arms(&a.arms)?;
    let act = match a.dtype.as_str() {
        "bf16" => DType::Bf16,
        "f32" => DType::F32,
        o => anyhow::bail!("--dtype {o}: use bf16 or f32"),
    };
    let opened = Device::open(a.device).context("--device")?;
    if let Some(r) = &opened.fallback_reason {
        eprintln!("oft_serve_gpu: no usable CUDA device ({r}); running on the CPU");
    }
    let device = opened.device;
    let src = ModelSource::parse(&a.model);
    let opts = LoadOptions {
        dtype: if act == DType::F32 {
            cleangate_service::model::WeightDType::F32
        } else {
            cleangate_service::model::WeightDType::Bf16
        },
        device: device.clone(),
        cuda_dtype: act,
        unnorm_key: a.unnorm_key.clone(),
        ..LoadOptions::default()
    };
    let t = Instant::now();
    let mut last_tenth = u64::MAX;
    let policy = OftPolicy::load(&src, &opts, &mut |p| {
        if p.phase == LoadPhase::Tensors && p.total > 0 {
            let tenth = p.done * 10 / p.total;
            if tenth != last_tenth {
                eprintln!(
                    "oft_serve_gpu: loading {src}: {:>3}% of {:.2} GB ({:.1} s)",
                    tenth * 10,
                    p.total as f64 / 1e9,
                    t.elapsed().as_secs_f64()
                );
                last_tenth = tenth;
            }
        }
    })
    .with_context(|| format!("loading {src} on {}", device.name()))?;
    device.synchronize()?;
    let load = t.elapsed();
    // What the service does before it reports ready (the ViT GEMMs' in-graph choice among it), so that the
    // numbers below are the service's.
    if !a.no_service_warm_up {
        cleangate_service::engine::warm_up(&policy).context("the service's warm-up")?;
    }
    let info = policy.info().clone();
    let instruction = instruction_of(&policy, PROMPT_TOKENS)?;
    let (p, wv) = (view(224, 224, 0), view(224, 224, 0x5a));
    let views = [ViewRef { height: 224, width: 224, data: &p }, ViewRef { height: 224, width: 224, data: &wv }];
    let proprio: Vec<f32> = (0..info.proprio_dim).map(|i| 0.1 * i as f32 - 0.3).collect();
    let input = PolicyInput { views: &views, proprio: &proprio, instruction: &instruction };

    let run = || -> anyhow::Result<[Duration; 3]> {
        device.synchronize()?;
        let t0 = Instant::now();
        let emb = policy.embed(&input)?;
        device.synchronize()?;
        let t1 = Instant::now();
        let out = policy.llm(&emb, &LlmPlan::for_head(&emb.layout), None)?;
        device.synchronize()?;
        let t2 = Instant::now();
        // The head rows' gather, the head, the actions' copy back (synchronises).
        let na = policy.head_of(&out, emb.layout.head_rows.clone())?;
        let actions = policy.unnormalize(&na);
        device.synchronize()?;
        let t3 = Instant::now();
        anyhow::ensure!(actions.iter().all(|v| v.is_finite()), "non-finite actions: {actions:?}");
        Ok([t1 - t0, t2 - t1, t3 - t2])
    };
    let tw = Instant::now();
    for _ in 0..a.warmup {
        run()?;
    }
    let warm = tw.elapsed();
    // The service's warm-up check of the captured head (it switches a disagreeing graph off, loudly).
    match policy.check_head_graph(&input)? {
        Some(w) => eprintln!("oft_serve_gpu: warning: {w}"),
        None => println!("  warm-up check of the head graph: agrees (or no graph on this device)"),
    }
    let gap = Duration::from_millis(a.gap_ms);
    let (mut vis, mut llm, mut head, mut total) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..a.runs.max(1) {
        std::thread::sleep(gap);
        let [v, l, h] = run()?;
        vis.push(v);
        llm.push(l);
        head.push(h);
        total.push(v + l + h);
    }
    // The host part of preprocessing alone (part of `vision`): the checks and, for views of another size, the
    // resize; the TF centre crop too where it runs on the host (the CPU and the op-by-op path; the bf16
    // graph crops on the GPU since session 4).
    let host_crop = info.center_crop && !(policy.device().is_cuda() && policy.activations() == DType::Bf16);
    let mut prep = Vec::new();
    for _ in 0..a.runs.max(1) {
        let t0 = Instant::now();
        for (i, v) in views.iter().enumerate() {
            cleangate_service::model::preprocess::prepare_image(i, v, info.image_size, host_crop)?;
        }
        prep.push(t0.elapsed());
    }
    // End to end, no stage synchronisation: the head's action copy is the one wait.
    let mut serve = Vec::new();
    for _ in 0..a.runs.max(1) {
        std::thread::sleep(gap);
        let t0 = Instant::now();
        let emb = policy.embed(&input)?;
        let out = policy.llm(&emb, &LlmPlan::for_head(&emb.layout), None)?;
        let na = policy.head_of(&out, emb.layout.head_rows.clone())?;
        let _ = policy.unnormalize(&na);
        serve.push(t0.elapsed());
    }
    let (_, layout) = policy.layout_for(&instruction)?;
    println!(
        "oft_serve_gpu: {} on {} ({} activations, weights {:?})",
        info.name, info.device, info.activations, info.dtype
    );
    println!(
        "  L = {} tokens (N = {}), 2 views, chunk {} × {}, load {:.1} s, {} warm-up ({:.1} s), {} runs, {} ms apart",
        layout.len,
        layout.prompt_tokens(),
        info.chunk_len,
        info.action_dim,
        load.as_secs_f64(),
        a.warmup,
        warm.as_secs_f64(),
        a.runs.max(1),
        a.gap_ms
    );
    report("vision", &vis);
    report("(host prep)", &prep);
    report("llm", &llm);
    report("head", &head);
    report("total", &total);
    let p50 = report("serve", &serve);
    println!("  CUDA graphs captured: {}", policy.graph_captures());
    if a.vision_ab > 0 {
        vision_ab(&policy, &input, a.runs.max(1), gap, a.vision_ab)?;
    }
    if a.tune_vision > 0 {
        tune_vision(&policy, &input, a.runs.max(1), gap, a.tune_vision)?;
    }
    let tuned = print_tuning(0);
    if a.sweep {
        sweep(&policy, &input, a.runs.max(1), a.warmup, gap, a.restage, arms)?;
        print_tuning(tuned);
    }
    if a.plans {
        if let cleangate_kernels::Device::Cuda(b) = policy.device() {
            let lines = b.blas(cleangate_kernels::cuda_backend::StreamRole::Serve)?.plan_report();
            println!("  GEMM plans of the serve stream ({}):", lines.len());
            for l in lines {
                println!("    plan {l}");
            }
        }
    }
    let a7b = info.hidden == 4096 && info.layers == 32 && layout.len == 605;
    if !a7b {
        println!("  (no TFLOP/s: the {QUERY_TFLOP} TFLOP/query figure is for the OFT-7B shape, L = 605)");
        return Ok(());
    }
    let tflops = QUERY_TFLOP / (p50 / 1e3);
    println!(
        "  achieved {tflops:.1} TFLOP/s at p50 ({QUERY_TFLOP} TFLOP/query) = {:.1}% of the {CEILING_TFLOPS} TFLOP/s GEMM \
         ceiling (floor ≈ {:.1} ms)",
        100.0 * tflops / CEILING_TFLOPS,
        QUERY_TFLOP / CEILING_TFLOPS * 1e3
    );
    Ok(())
}

/// `--vision-ab`: the dense serve with the forked ViT branches and with the padded pair, alternating in one
/// process; per round the vision stage (embed, synchronised) and the whole serve.
fn vision_ab(
    policy: &OftPolicy,
    input: &PolicyInput<'_>,
    runs: usize,
    gap: Duration,
    rounds: usize,
) -> anyhow::Result<()> {
    let paired_default = cleangate_service::model::gpu_vision::vision_paired();
    anyhow::ensure!(
        policy.set_paired_vision(paired_default),
        "--vision-ab needs the CUDA bf16 embedding graph (this run has none: --device or --dtype)"
    );
    println!(
        "  vision A/B (dense serve, {runs} runs a round, {} ms apart; forked then paired, {rounds} rounds):",
        gap.as_millis()
    );
    ab_rounds(policy, input, runs, gap, rounds, ["forked", "paired"], &mut |paired| {
        policy.set_paired_vision(paired);
        if paired {
            policy.embed(input)?;
            if !policy.paired_vision_in_use() {
                println!("  (the pair was refused for this model: stderr says why)");
            }
        }
        Ok(())
    })?;
    policy.set_paired_vision(paired_default);
    Ok(())
}

/// `--tune-vision`: the ViT branches' GEMM algorithms chosen by timing the whole embedding stage
/// (`OftPolicy::tune_vision_gemms`), then the dense serve with the heuristic's picks and the tuned ones
/// alternating in this process. The picks are left as the service's warm-up leaves them: this search's (the
/// default), or the heuristic's with `CLEANGATE_VISION_TUNE=0`.
fn tune_vision(
    policy: &OftPolicy,
    input: &PolicyInput<'_>,
    runs: usize,
    gap: Duration,
    rounds: usize,
) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let Some((gemms, rep)) = policy.tune_vision_gemms(input, runs)? else {
        println!("  (no embedding graph on this device: nothing to tune)");
        return Ok(());
    };
    println!(
        "  vision GEMM tuning in the graph ({:.1} s; median of {runs} embeds a candidate; a pick must win by 0.5 %): \
         stage {:.3} → {:.3} ms",
        t0.elapsed().as_secs_f64(),
        rep.baseline_ms,
        rep.tuned_ms
    );
    for ((g, times), pick) in gemms.iter().zip(&rep.times_ms).zip(&rep.picks) {
        let row: Vec<String> = times.iter().map(|t| format!("{t:.3}")).collect();
        println!(
            "    {:<7} {:>4} × {:>4} × {:>4} {:<12?} pick {pick}  [{}]",
            if g.side { "SigLIP" } else { "DINOv2" },
            g.shape.t,
            g.shape.k,
            g.shape.n,
            g.epilogue,
            row.join(" ")
        );
    }
    let zeros = vec![0; gemms.len()];
    ab_rounds(policy, input, runs, gap, rounds, ["heuristic", "tuned"], &mut |tuned| {
        policy.set_vision_gemm_picks(&gemms, if tuned { &rep.picks } else { &zeros })?;
        Ok(())
    })?;
    let keep = if cleangate_service::engine::vision_tune_at_warm_up() { &rep.picks } else { &zeros };
    policy.set_vision_gemm_picks(&gemms, keep)?;
    Ok(())
}

/// `rounds` rounds of two arms, `set(false)` then `set(true)` before each; per arm `runs` dense serves `gap`
/// apart after one untimed serve (captures): vision stage (embed, synchronised) and serve p50 / p95 / p99.
fn ab_rounds(
    policy: &OftPolicy,
    input: &PolicyInput<'_>,
    runs: usize,
    gap: Duration,
    rounds: usize,
    labels: [&str; 2],
    set: &mut dyn FnMut(bool) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let device = policy.device().clone();
    println!(
        "  {:<10} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "arm", "vision p50", "vision p95", "serve p50", "serve p95", "serve p99"
    );
    println!("  (serve here includes one synchronisation after the embedding, in both arms)");
    for _ in 0..rounds {
        for (arm, label) in labels.iter().enumerate() {
            set(arm == 1)?;
            policy.embed(input)?;
            let (mut vis, mut serve) = (Vec::new(), Vec::new());
            for _ in 0..runs {
                std::thread::sleep(gap);
                device.synchronize()?;
                let t0 = Instant::now();
                let emb = policy.embed(input)?;
                device.synchronize()?;
                vis.push(t0.elapsed());
                let out = policy.llm(&emb, &LlmPlan::for_head(&emb.layout), None)?;
                let na = policy.head_of(&out, emb.layout.head_rows.clone())?;
                let _ = policy.unnormalize(&na);
                serve.push(t0.elapsed());
            }
            println!(
                "  {:<10} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>10.3}",
                label,
                pct_ms(&vis, 0.5),
                pct_ms(&vis, 0.95),
                pct_ms(&serve, 0.5),
                pct_ms(&serve, 0.95),
                pct_ms(&serve, 0.99)
            );
        }
    }
    Ok(())
}

/// Per GEMM shape timed so far (all with `CLEANGATE_GEMM_TUNE=1`, else the always-tuned narrow ones), from
/// record `from` on: the heuristic's first pick against the fastest candidate (L2-flushed runs). Called after
/// the warm-up and again after the sweep for the shapes its sparse serves added. Returns the record count.
fn print_tuning(from: usize) -> usize {
    use cleangate_kernels::cuda::blas::tune_records;
    let all = tune_records();
    let recs = all.get(from..).unwrap_or(&[]);
    if recs.is_empty() {
        return all.len();
    }
    let (mut first, mut best) = (0.0f32, 0.0f32);
    println!(
        "  GEMM tuning (L2 flushed, {} shapes): t × k × n, epilogue, candidates (the heuristic's own), heuristic ms, \
         best ms (rank; algo id, tile id, split-K, cluster id; product's rel. L2 from the heuristic's)",
        recs.len()
    );
    for r in recs {
        println!(
            "    {:>4} × {:>5} × {:>5}  {:<10?} {:>3} ({:>2})  {:>9.4}  {:>9.4} ({}; {} {} {} {}; {:.1e})",
            r.shape.t,
            r.shape.k,
            r.shape.n,
            r.epilogue,
            r.candidates,
            r.heuristic_candidates,
            r.heuristic_ms,
            r.best_ms,
            r.best_rank,
            r.best_algo.0,
            r.best_algo.1,
            r.best_algo.2,
            r.best_algo.3,
            r.pick_diff
        );
        // The graph stage (`blas::graph_finalists_default`): the alone pick's and the chosen one's ms a launch.
        if let Some((alone, chosen)) = r.graph_ms {
            println!(
                "           graph: {} finalists, rank {} {:.4} ms a launch{}",
                r.graph_finalists,
                r.alone_rank,
                alone,
                if r.alone_rank != r.best_rank {
                    format!(" -> rank {} {chosen:.4} ms (chosen)", r.best_rank)
                } else {
                    String::new()
                }
            );
        }
        // Our accumulating GEMM's fastest configuration where it was timed (`acc_gemm`), and whether it runs.
        if let Some((ms, g)) = r.own_best {
            println!(
                "           own: {} configurations, best {} {:.4} ms{}",
                r.own_candidates,
                g.describe(),
                ms,
                if r.own_chosen { " (chosen)" } else { "" }
            );
        }
        first += r.heuristic_ms;
        best += if r.own_chosen { r.own_best.map_or(r.best_ms, |(ms, _)| ms) } else { r.best_ms };
    }
    println!("    sum over shapes (once each): heuristic {first:.3} ms, tuned {best:.3} ms");
    all.len()
}

/// The sweep's arms, dense first: (the name its table prints, the configuration); `only` (the `--arm` names)
/// keeps those, and a name that is none of them is an error listing the names.
fn sweep_arms(only: &[String]) -> anyhow::Result<Vec<(String, cleangate_service::skip::config::SkipConfig)>> {
    use cleangate_service::skip::config::SkipConfig;
    use cleangate_service::skip::{Mechanism, SkipViews};
    let mut arms = vec![("dense".to_string(), SkipConfig::default())];
    // Two of issue 7's presets, to place the gate's own cost against the plain attention-gate rows.
    for name in ["vc+refresh", "vp+refresh"] {
        let cfg = cleangate_service::skip::presets::preset(name).map_err(anyhow::Error::msg)?;
        arms.push((format!("{name} r=0.9"), cfg));
    }
    // vp+refresh's mechanism and layer with the attention gate: the pruner's gate cost is the difference.
    let p3 = SkipConfig { mechanism: Mechanism::Delete, prune_layer: 3, ..SkipConfig::default() };
    arms.push(("delete primary r=0.9 p=3".to_string(), p3));
    for views in [SkipViews::Primary, SkipViews::All] {
        for m in [Mechanism::Reuse, Mechanism::Delete] {
            for r in [0.5, 0.7, 0.9, 0.97] {
                let cfg = SkipConfig { mechanism: m, skip_ratio: r, views, ..SkipConfig::default() };
                arms.push((format!("{m:?} {views:?} r={r}").to_lowercase(), cfg));
            }
        }
    }
    if !only.is_empty() {
        let unknown: Vec<&String> = only.iter().filter(|n| !arms.iter().any(|(a, _)| a == *n)).collect();
        anyhow::ensure!(
            unknown.is_empty(),
            "unknown --arm {unknown:?}: the arms are {:?}",
            arms.iter().map(|(a, _)| a.as_str()).collect::<Vec<_>>()
        );
        arms.retain(|(a, _)| only.contains(a));
    }
    Ok(arms)
}

/// The sparse-serve table: p50/p95/p99 of `serve_chunk` per arm (`sweep_arms`).
fn sweep(
    policy: &OftPolicy,
    input: &PolicyInput<'_>,
    runs: usize,
    warmup: usize,
    gap: Duration,
    restage: bool,
    arms: Vec<(String, cleangate_service::skip::config::SkipConfig)>,
) -> anyhow::Result<()> {
    use cleangate_service::skip::serve::{serve_chunk, SkipSession};
    println!(
        "  sparse serves (serve_chunk, clean products, the attention gate unless the arm names a preset; {runs} runs each; \
         stage p50s by the engine's clock; gate = host time of the gate selection; wait = GPU time the decoder waited \
         for the host, within llm; {}):",
        if restage { "reuse bases restaged every serve (--restage)" } else { "each reuse base staged once" }
    );
    println!(
        "  {:<24} {:>6} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "arm", "kept", "p50 ms", "p95 ms", "p99 ms", "upload", "vision", "llm", "head", "gate", "wait"
    );
    for (name, cfg) in arms {
        let mut st = SkipSession::default();
        let first = serve_chunk(policy, &cfg, &mut st, input)?; // dense: seeds the products (untimed)
        let mut kept = first.kept_tokens;
        // VLA-Pruner reads its smoothed action prior only once the history is full (3 installs), and the sweep
        // never refreshes: fill it with the seeded signals so the arm runs its diversity filter, as in a rollout.
        if let Some(a) = st.active.as_ref() {
            let attn = a.signals.action_attn.clone();
            while !st.prior.is_full() {
                st.prior.push(attn.clone());
            }
        }
        for _ in 0..warmup {
            kept = serve_chunk(policy, &cfg, &mut st, input)?.kept_tokens;
        }
        // CLEANGATE_DECODER_TUNE=1: this arm's decoder GEMMs chosen in its own graph first (`engine::decoder_tune`).
        if cleangate_service::engine::decoder_tune::decoder_tune_default() {
            if let Some(t) = cleangate_service::engine::decoder_tune::tune_decoder_gemms(policy, &cfg, &mut st, input)?
            {
                println!("  {name}: {}", t.summary());
            }
        }
        let mut v = Vec::with_capacity(runs);
        // Per stage, so that a sparse row's gap to its FLOP floor can be placed (vision, decoder or head).
        let (mut up, mut vis, mut llm, mut head, mut gate, mut wait) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..runs {
            std::thread::sleep(gap);
            if restage {
                if let Some(base) = st.active.as_mut().and_then(|a| a.kv.as_mut()) {
                    base.renew();
                }
            }
            let t = Instant::now();
            let out = serve_chunk(policy, &cfg, &mut st, input)?;
            v.push(t.elapsed());
            kept = out.kept_tokens;
            let tm = &out.output.timings;
            up.push(tm.upload);
            vis.push(tm.vision);
            llm.push(tm.llm);
            head.push(tm.head);
            gate.push(out.gate_time);
            wait.push(out.decoder_wait.unwrap_or_default());
        }
        for s in [&mut v, &mut up, &mut vis, &mut llm, &mut head, &mut gate, &mut wait] {
            s.sort();
        }
        println!(
            "  {name:<24} {kept:>6} {:>9.3} {:>9.3} {:>9.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3}",
            pct_ms(&v, 0.5),
            pct_ms(&v, 0.95),
            pct_ms(&v, 0.99),
            pct_ms(&up, 0.5),
            pct_ms(&vis, 0.5),
            pct_ms(&llm, 0.5),
            pct_ms(&head, 0.5),
            pct_ms(&gate, 0.5),
            pct_ms(&wait, 0.5)
        );
    }
    println!("  CUDA graphs captured after the sweep: {}", policy.graph_captures());
    let trace = cleangate_service::model::upload_trace::report();
    if !trace.is_empty() {
        println!("  upload trace (CLEANGATE_UPLOAD_TRACE=1; host µs a step, median over the sweep): {trace}");
    }
    Ok(())
}
