//! `cleangate-controller`: a simulated robot controller driving a running `cleangate serve`. Prints the
//! latency table (or JSON) at the end; exit status 1 if any chunk failed. Ctrl-C stops after the
//! current chunk and still prints the table.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::Parser;
use cleangate_client::controller::ControllerArgs;

#[derive(Parser)]
#[command(name = "cleangate-controller", about = "Simulated controller for a cleangate service")]
struct Cli {
    #[command(flatten)]
    args: ControllerArgs,
}

fn main() -> anyhow::Result<()> {
    // iceoryx2 logs only errors unless IOX2_LOG_LEVEL says otherwise (its "no config file" warning is noise).
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))?;
    let report = cli.args.run(&stop)?;
    if !report.errors.is_empty() || report.chunks_ok == 0 {
        std::process::exit(1);
    }
    Ok(())
}
