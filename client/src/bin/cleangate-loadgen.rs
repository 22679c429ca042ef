//! `cleangate-loadgen`: N simulated controllers at once (one thread and one iceoryx2 client each, each
//! in its own episode), back to back or at the actuation rate; prints each controller's round trip and
//! the service's serve/queue percentiles as the controllers saw them.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::Parser;
use cleangate_client::controller::{self, ControllerArgs};

#[derive(Parser)]
#[command(name = "cleangate-loadgen", about = "Several simulated controllers against one cleangate service")]
struct Cli {
    /// Controllers running at once.
    #[arg(long, default_value_t = 4)]
    controllers: usize,
    #[command(flatten)]
    args: ControllerArgs,
}

fn main() -> anyhow::Result<()> {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))?;
    let handles: Vec<_> = (0..cli.controllers.max(1))
        .map(|i| {
            let (args, stop) = (cli.args.clone(), Arc::clone(&stop));
            std::thread::spawn(move || -> anyhow::Result<controller::ControllerReport> {
                let source = args.source()?;
                controller::run(&args.config(), &source, &stop).map_err(|e| anyhow::anyhow!("controller {i}: {e}"))
            })
        })
        .collect();
    println!(
        "{:<4} {:>7} {:>7} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "ctl", "ok", "errors", "rtt p50", "rtt p99", "serve p50", "queue p50", "queue p99"
    );
    let mut failed = false;
    for (i, h) in handles.into_iter().enumerate() {
        let r = h.join().map_err(|_| anyhow::anyhow!("controller {i} panicked"))??;
        let (rtt, serve, queue) = (r.summary(0), r.summary(2), r.summary(1));
        let errors: u64 = r.errors.values().sum();
        failed |= errors > 0 || r.chunks_ok == 0;
        println!(
            "{:<4} {:>7} {:>7} {:>10} {:>10} {:>10} {:>10} {:>10}",
            i, r.chunks_ok, errors, rtt.p50, rtt.p99, serve.p50, queue.p50, queue.p99
        );
    }
    println!("(µs; rtt = client send() -> response; serve and queue as reported by the service)");
    if failed {
        std::process::exit(1);
    }
    Ok(())
}
