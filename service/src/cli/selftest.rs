//! `cleangate selftest`: runs every op's seeded check (kernels `checks::ALL`, against the independent
//! re-derivations) on the available devices and prints one table row per (op, device). Exits non-zero if a
//! check FAILs or errors; `unsupported` (no kernel on that device yet) is shown but is not a failure.
//!
//!   cleangate selftest                  # auto: the CPU always, plus cuda:0 if it opens
//!   cleangate selftest --device cpu     # only the CPU reference
//!   cleangate selftest --device cuda    # only cuda:0; fails if CUDA cannot be opened

use anyhow::Context;
use cleangate_kernels::selftest::{run_selftest, SelftestRow, SelftestStatus};
use cleangate_kernels::{Device, DeviceRequest, KernelError};

#[derive(clap::Args)]
pub struct Args {
    /// Which devices to check: auto (CPU, plus CUDA when it opens), cpu, or cuda.
    #[arg(long, default_value = "auto")]
    pub device: DeviceRequest,
}

/// The devices a request stands for. `auto` prints one line when it falls back to the CPU only.
fn open_devices(request: DeviceRequest) -> anyhow::Result<Vec<Device>> {
    Ok(match request {
        DeviceRequest::Cpu => vec![Device::Cpu],
        DeviceRequest::Cuda => vec![Device::cuda(0).context("--device cuda")?],
        DeviceRequest::Auto => match Device::cuda(0) {
            Ok(d) => vec![Device::Cpu, d],
            Err(e) => {
                let reason = match e {
                    KernelError::CudaUnavailable { reason } => reason,
                    other => other.to_string(),
                };
                println!("CUDA is unavailable ({reason}); checking the CPU only.");
                vec![Device::Cpu]
            }
        },
    })
}

fn fmt_err(e: Option<f32>) -> String {
    match e {
        Some(0.0) => "0".into(),
        Some(v) => format!("{v:.2e}"),
        None => "-".into(),
    }
}

/// Prints the table: op, device, status, max abs error, time.
fn print_table(rows: &[SelftestRow]) {
    let w_op = rows.iter().map(|r| r.op.len()).max().unwrap_or(2).max(2);
    let w_dev = rows.iter().map(|r| r.device.len()).max().unwrap_or(6).max(6);
    println!("{:<w_op$}  {:<w_dev$}  {:<11}  {:>12}  {:>10}", "op", "device", "status", "max abs err", "time");
    println!("{}", "-".repeat(w_op + w_dev + 11 + 12 + 10 + 8));
    for r in rows {
        let time = format!("{:.2} ms", r.time.as_secs_f64() * 1e3);
        println!(
            "{:<w_op$}  {:<w_dev$}  {:<11}  {:>12}  {:>10}",
            r.op,
            r.device,
            r.status.word(),
            fmt_err(r.max_abs_err),
            time
        );
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let devices = open_devices(args.device)?;
    let rows = run_selftest(&devices);
    print_table(&rows);

    let failed: Vec<&SelftestRow> = rows.iter().filter(|r| r.status.is_failure()).collect();
    for r in &failed {
        match &r.status {
            SelftestStatus::Fail { report } => println!("\nFAIL {} on {}: {report}", r.op, r.device),
            SelftestStatus::Error { message } => println!("\nERROR {} on {}: {message}", r.op, r.device),
            _ => {}
        }
    }
    let count = |s: fn(&SelftestStatus) -> bool| rows.iter().filter(|r| s(&r.status)).count();
    let passed = count(|s| *s == SelftestStatus::Pass);
    let unsupported = count(|s| *s == SelftestStatus::Unsupported);
    println!(
        "\n{} checks: {passed} pass, {} fail, {unsupported} unsupported on this device (not a failure)",
        rows.len(),
        failed.len()
    );
    if !failed.is_empty() {
        anyhow::bail!("{} of {} selftest checks failed", failed.len(), rows.len());
    }
    Ok(())
}
