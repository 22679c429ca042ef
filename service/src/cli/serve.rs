//! `cleangate serve`: the IPC server on one policy. The server answers at once (Health, `NotReady`)
//! while the model loads on a background thread; Ctrl-C stops accepting, answers what is queued with
//! `ShuttingDown`, finishes the serve in progress, flushes the metrics and removes the shared memory.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use cleangate_kernels::{Device, DeviceRequest};
use cleangate_schema::service_name;
use cleangate_service::engine::{Engine, ModelSlot, RefreshMode, SkipWarmUp, WarmUpPlan};
use cleangate_service::ipc::{self, ServerConfig, ServerReport, WaitMode};
use cleangate_service::metrics::{Metrics, RunInfo};
use cleangate_service::model::{LoadOptions, ModelSource, WeightDType};

/// Options shared by `serve` and `demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct ServeOpts {
    /// A checkpoint directory or `synthetic:NAME` (oft-tiny, oft-7b).
    #[arg(long, default_value = "synthetic:oft-tiny")]
    pub model: String,
    /// auto | cpu | cuda.
    #[arg(long, default_value = "auto")]
    pub device: DeviceRequest,
    /// event: sleep between requests, except through a few ms around the time a steady controller's next
    /// request is due and while a serve runs (then the threads poll, so no sleeping thread is woken on the
    /// request's path; ≈ 1 % of a core at a 400 ms window); spin: busy-poll always (two cores: the IPC thread and
    /// the engine thread).
    #[arg(long, default_value = "event")]
    pub wait: WaitMode,
    /// Write the metrics JSON (DESIGN §7 keys) here at shutdown.
    #[arg(long)]
    pub metrics_out: Option<PathBuf>,
    /// Seconds between status lines; 0 = quiet.
    #[arg(long, default_value_t = 10)]
    pub status_interval_s: u64,
    /// Default actuation window W when a request carries 0.
    #[arg(long, default_value_t = 400)]
    pub actuation_ms: u64,
    /// Service name; default `cleangate/<policy>/v<schema>`.
    #[arg(long)]
    pub service_name: Option<String>,
    /// Precision: bf16 | f32 (CPU: weight storage, f32 activations; CUDA: weights and activations).
    #[arg(long, default_value = "bf16")]
    pub dtype: WeightDType,
    /// Queued requests beyond this are answered `Overloaded`.
    #[arg(long, default_value_t = 16)]
    pub max_queue: usize,
    /// A task prompt to warm the serve path for before "ready" (repeatable). A prompt's token count fixes the
    /// sequence length, and each length has its own CUDA graphs and GEMM timings: the first serve of a length no
    /// warm-up covered pays them on the critical path (≈ 0.3–0.7 s on an H100). Default: the simulated
    /// controller's instruction.
    #[arg(long, value_name = "TEXT")]
    pub warm_instruction: Vec<String>,
    #[command(flatten)]
    pub skip: super::skip_args::SkipArgs,
    /// Test hook: wait this long before loading (to observe the Loading state).
    #[arg(long, default_value_t = 0, hide = true)]
    pub load_delay_ms: u64,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub opts: ServeOpts,
}

impl ServeOpts {
    pub fn service(&self) -> String {
        self.service_name.clone().unwrap_or_else(|| service_name(&self.model))
    }

    /// Opens the device the policy runs on. `auto` without a usable GPU falls back to the CPU with one line;
    /// `cuda` without one is an error (the caller exits with it).
    fn open_device(&self) -> anyhow::Result<Device> {
        let opened = Device::open(self.device).map_err(|e| anyhow::anyhow!("--device cuda: {e}"))?;
        if let Some(reason) = opened.fallback_reason {
            eprintln!("cleangate: no usable CUDA device ({reason}); serving on the CPU");
        } else if opened.device.is_cuda() {
            eprintln!("cleangate: serving on {}", opened.device.name());
        }
        Ok(opened.device)
    }
}

/// Loads the model in the background and runs the server until `stop`; writes `--metrics-out`.
pub fn run_server(opts: &ServeOpts, stop: &AtomicBool) -> anyhow::Result<(Metrics, ServerReport)> {
    let dev = opts.open_device()?;
    let device = dev.name();
    let source = ModelSource::parse(&opts.model);
    let load = LoadOptions {
        dtype: opts.dtype,
        cuda_dtype: super::infer::cuda_dtype(opts.dtype),
        device: dev,
        ..LoadOptions::default()
    };
    let engine_cfg = opts.skip.engine_config(opts.actuation_ms).map_err(anyhow::Error::msg)?;
    let skip = engine_cfg.skip.clone();
    // The warm-up runs a few chunks of this mode on the streams the engine will use (GPU only).
    let warm = WarmUpPlan {
        instructions: opts.warm_instruction.clone(),
        skip: Some(SkipWarmUp {
            skip: skip.clone(),
            refresh_off_path: engine_cfg.refresh == RefreshMode::OffPath,
            instructions: opts.warm_instruction.clone(),
        }),
    };
    let slot = ModelSlot::spawn_load(source, load, warm, Duration::from_millis(opts.load_delay_ms));
    eprintln!("cleangate: mode {}", skip.describe());
    let engine = Engine::with_config(Arc::clone(&slot), engine_cfg);
    let mut metrics = Metrics::with_refresh(engine.refresh_stats());
    let mut cfg = ServerConfig::new(&opts.service(), opts.wait);
    cfg.status_interval = (opts.status_interval_s > 0).then(|| Duration::from_secs(opts.status_interval_s));
    cfg.max_queue = opts.max_queue.max(1);
    let report = ipc::run(&cfg, engine, &mut metrics, stop)?;
    if let Some(path) = &opts.metrics_out {
        let info = RunInfo {
            policy: slot.policy().map(|p| p.info().name.clone()).unwrap_or_else(|| opts.model.clone()),
            device,
            preset: opts.skip.preset_name(),
            mechanism: skip.mechanism.name().into(),
            provenance: if skip.mechanism == cleangate_service::skip::Mechanism::Dense {
                "none".into()
            } else {
                skip.provenance.name()
            },
            skip_ratio: if skip.mechanism == cleangate_service::skip::Mechanism::Dense { 0.0 } else { skip.skip_ratio },
            skip_views: skip.views.name().into(),
            kept_tokens: slot
                .policy()
                .map(|p| skip.kept(p.info().patches_per_view * skip.views.views()) as u32)
                .unwrap_or(0),
        };
        let text = serde_json::to_string_pretty(&metrics.to_json(&info))?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("cleangate: metrics written to {}", path.display());
    }
    Ok((metrics, report))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    // iceoryx2 logs only errors unless IOX2_LOG_LEVEL says otherwise (its "no config file" warning is noise).
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed)).context("installing the Ctrl-C handler")?;
    let (metrics, _) = run_server(&args.opts, &stop)?;
    eprint!("{}", metrics.table());
    Ok(())
}
