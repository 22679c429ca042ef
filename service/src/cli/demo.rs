//! `cleangate demo`: the main job. Starts the service in this process on `synthetic:oft-tiny` (or
//! `--model`), spawns a simulated controller *process* (this binary's hidden `controller` subcommand),
//! runs the chunks, prints the controller's and the server's latency tables, exits 0 if every chunk was
//! served. Ctrl-C stops both cleanly.

use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use cleangate_schema::{policy_slug, SCHEMA_VERSION};

use super::serve::{run_server, ServeOpts};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub serve: ServeOpts,
    /// Chunks the controller requests.
    #[arg(long, default_value_t = 20)]
    pub chunks: u64,
    #[arg(long, default_value_t = 2)]
    pub episodes: u64,
    /// realtime: one request per actuation window (`--actuation-ms`); asap: back to back.
    #[arg(long, default_value = "realtime")]
    pub pace: String,
    /// How the controller waits for responses: event | spin.
    #[arg(long, default_value = "event")]
    pub client_wait: String,
    /// Height and width of the simulated controller's camera views. The policy takes 224 × 224; the service
    /// resizes views of any other size on the host first (LIBERO renders 256 × 256): its cost shows in the upload
    /// stage on CUDA, in the vision stage on the CPU.
    #[arg(long, default_value_t = 224)]
    pub frame_size: u32,
    /// A folder of PNG frames (`DIR/*.png`, or `DIR/<view>/*.png`) for the controller to send instead of its
    /// synthetic scene.
    #[arg(long, value_name = "DIR")]
    pub frames: Option<std::path::PathBuf>,
}

pub fn run(mut args: Args) -> anyhow::Result<()> {
    // iceoryx2 logs only errors unless IOX2_LOG_LEVEL says otherwise (its "no config file" warning is noise).
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed)).context("installing the Ctrl-C handler")?;
    if args.serve.service_name.is_none() {
        // A name of its own, so a demo never joins (or disturbs) a `cleangate serve` already running.
        let slug = policy_slug(&args.serve.model);
        args.serve.service_name = Some(format!("cleangate/{slug}-demo-{}/v{SCHEMA_VERSION}", std::process::id()));
    }
    let service = args.serve.service();
    // The controller below sends its default prompt: warm that one too, whatever else `--warm-instruction` names.
    let prompt = cleangate_client::controller::DEFAULT_INSTRUCTION;
    if !args.serve.warm_instruction.is_empty() && !args.serve.warm_instruction.iter().any(|w| w == prompt) {
        args.serve.warm_instruction.push(prompt.to_string());
    }

    let server_stop = Arc::new(AtomicBool::new(false));
    let opts = args.serve.clone();
    let ss = Arc::clone(&server_stop);
    let server = std::thread::Builder::new()
        .name("cleangate-server".into())
        .spawn(move || run_server(&opts, &ss))
        .context("starting the server thread")?;

    let report_path = std::env::temp_dir().join(format!("cleangate-demo-{}.json", std::process::id()));
    let exe = std::env::current_exe().context("locating this executable")?;
    let mut child = Command::new(exe)
        .args(["controller", "--service", &service])
        .args(["--chunks", &args.chunks.to_string(), "--episodes", &args.episodes.to_string()])
        .args(["--actuation-ms", &args.serve.actuation_ms.to_string(), "--pace", &args.pace])
        .args(["--wait", &args.client_wait])
        .args(["--size", &args.frame_size.to_string()])
        .args(args.frames.iter().flat_map(|d| [std::ffi::OsStr::new("--frames"), d.as_os_str()]))
        .arg("--json-out")
        .arg(&report_path)
        .spawn()
        .context("spawning the controller process")?;

    // Wait for the controller; on Ctrl-C it stops by itself (same process group), we just keep waiting.
    let mut forwarded = false;
    let status = loop {
        if let Some(st) = child.try_wait().context("waiting for the controller")? {
            break st;
        }
        if stop.load(Ordering::Relaxed) && !forwarded {
            // A terminal's Ctrl-C reaches the whole process group; a `kill -INT` of this pid does not,
            // so pass it on: the controller stops after its current chunk and prints its table.
            eprintln!("cleangate: interrupted: stopping the controller, then the service");
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
            forwarded = true;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    server_stop.store(true, Ordering::Relaxed);
    let served = server.join().map_err(|_| anyhow::anyhow!("the server thread panicked"))??;
    let (metrics, report) = served;
    print!(
        "\nserver ({service}; queue/serve/stages measured by the service, round_trip reported by the controller)\n{}",
        metrics.table()
    );
    println!(
        "requests {} served {} rejected {} sessions reclaimed {}",
        report.received, report.served, report.rejected, report.reclaimed_sessions
    );
    let _ = std::fs::remove_file(&report_path);
    if !status.success() {
        bail!("the controller exited with {status}");
    }
    if stop.load(Ordering::Relaxed) {
        eprintln!("cleangate: interrupted");
    }
    Ok(())
}
