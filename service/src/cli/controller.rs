//! `cleangate controller` (hidden): the simulated controller of the client library, run as its own
//! process by `cleangate demo`. Same options as the `cleangate-controller` binary.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use cleangate_client::controller::ControllerArgs;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub args: ControllerArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    // iceoryx2 logs only errors unless IOX2_LOG_LEVEL says otherwise (its "no config file" warning is noise).
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))?;
    let report = args.args.run(&stop)?;
    if !report.errors.is_empty() || report.chunks_ok == 0 {
        std::process::exit(1);
    }
    Ok(())
}
