//! Benchmark: one `synthetic:oft-tiny` forward on the CPU reference (the real OFT token layout, tiny
//! widths). Warm-up, then N timed runs; prints p50/p95/p99 per stage (vision = preprocessing + ViTs +
//! projectors + embeddings, llm, head) and in total, and the CPU it ran on.
//!
//!   cargo run --release -p cleangate-benches --bin oft_tiny_cpu -- [--runs 30] [--warmup 3] [--dtype bf16|f32]

use anyhow::Context;
use clap::Parser;
use cleangate_benches::{report, view};
use cleangate_service::model::{LoadOptions, ModelSource, OftPolicy, PolicyInput, ViewRef, WeightDType};

#[derive(Parser)]
struct Args {
    #[arg(long, default_value_t = 30)]
    runs: usize,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    #[arg(long, default_value = "bf16")]
    dtype: WeightDType,
    /// Model source (another synthetic preset or a checkpoint directory).
    #[arg(long, default_value = "synthetic:oft-tiny")]
    model: String,
    #[arg(long)]
    unnorm_key: Option<String>,
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let src = ModelSource::parse(&a.model);
    let opts = LoadOptions {
        dtype: a.dtype,
        center_crop: None,
        unnorm_key: a.unnorm_key.clone(),
        chunk_len: None,
        ..LoadOptions::default()
    };
    let t = std::time::Instant::now();
    let policy = OftPolicy::load(&src, &opts, &mut |_| {}).with_context(|| format!("loading {src}"))?;
    let load = t.elapsed();
    let (p, wv) = (view(224, 224, 0), view(224, 224, 0x5a));
    let views = [ViewRef { height: 224, width: 224, data: &p }, ViewRef { height: 224, width: 224, data: &wv }];
    let proprio: Vec<f32> = (0..policy.info().proprio_dim).map(|i| 0.1 * i as f32 - 0.3).collect();
    let input = PolicyInput { views: &views, proprio: &proprio, instruction: "put the black bowl on the plate" };
    for _ in 0..a.warmup {
        policy.infer(&input)?;
    }
    let (mut vis, mut llm, mut head, mut total) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut last = None;
    for _ in 0..a.runs.max(1) {
        let o = policy.infer(&input)?;
        vis.push(o.timings.vision);
        llm.push(o.timings.llm);
        head.push(o.timings.head);
        total.push(o.timings.vision + o.timings.llm + o.timings.head);
        last = Some(o);
    }
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let info = policy.info();
    println!(
        "oft_tiny_cpu: {} on the CPU reference ({}, {threads} threads), weights {:?}",
        info.name,
        cpu_name(),
        info.dtype
    );
    if let Some(o) = &last {
        let (_, layout) = policy.layout_for(input.instruction)?;
        println!(
            "  L = {} tokens (N = {}), chunk {} × {}, load {:.1} ms, {} runs after {} warm-up",
            layout.len,
            o.prompt_tokens,
            info.chunk_len,
            info.action_dim,
            load.as_secs_f64() * 1e3,
            a.runs.max(1),
            a.warmup
        );
    }
    report("vision", &vis);
    report("llm", &llm);
    report("head", &head);
    report("total", &total);
    Ok(())
}
