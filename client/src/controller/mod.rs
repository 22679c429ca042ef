//! The simulated controller: connects, waits until the service is ready, then runs episodes of chunks.
//! Each chunk: capture the cameras (synthetic moving arm or PNG frames) into local buffers, copy them
//! into the loaned sample, infer, "execute" the chunk for the actuation window (realtime pace), repeat.
//! `cleangate-controller` and `cleangate demo` both run this.

pub mod args;
pub mod frames;
pub mod report;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cleangate_schema::{HealthState, ViewShape};

use crate::client::{Client, ClientOptions};
use crate::error::ClientError;
pub use args::{ControllerArgs, ControllerError};
pub use frames::{FrameSource, FrameSourceError, Snapshot};
pub use report::{ControllerReport, Summary};

/// How fast the controller sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// One request per actuation window, like a robot executing each chunk.
    Realtime,
    /// The next request as soon as the previous answer is in (load testing).
    Asap,
}

impl std::str::FromStr for Pace {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "realtime" => Ok(Pace::Realtime),
            "asap" => Ok(Pace::Asap),
            o => Err(format!("unknown pace `{o}`: use realtime or asap")),
        }
    }
}

/// The simulated controller's instruction unless `--instruction` says otherwise (the service warms this prompt's
/// sequence length when it is given none of its own: `--warm-instruction`).
pub const DEFAULT_INSTRUCTION: &str = "put the red cube in the basket";

pub struct ControllerConfig {
    pub service: String,
    pub options: ClientOptions,
    /// Chunks in all, split evenly over the episodes.
    pub chunks: u64,
    pub episodes: u64,
    /// W: how long the robot executes one chunk (sent in every request).
    pub actuation: Duration,
    pub pace: Pace,
    pub instruction: String,
    /// Longest wait for the service to become ready (model loading).
    pub ready_timeout: Duration,
    /// Print a line per episode to stderr.
    pub verbose: bool,
}

/// Runs the controller until `chunks` are done or `stop` is set. Rejections and timeouts are counted
/// in the report and the run goes on; `ServiceGone` triggers a reconnect.
pub fn run(cfg: &ControllerConfig, source: &FrameSource, stop: &AtomicBool) -> Result<ControllerReport, ClientError> {
    let mut client = Client::connect(&cfg.service, cfg.options.clone())?;
    wait_ready(&mut client, cfg.ready_timeout, stop)?;
    let mut report = ControllerReport::default();
    let episodes = cfg.episodes.max(1);
    let per_episode = cfg.chunks.div_ceil(episodes).max(1);
    let mut done = 0u64;
    'episodes: for episode in 1..=episodes {
        for t in 0..per_episode {
            if done >= cfg.chunks || stop.load(Ordering::Relaxed) {
                break 'episodes;
            }
            let started = Instant::now();
            let snap = source.snapshot(episode, t);
            match step(&mut client, cfg, &snap, episode, t == 0) {
                Ok(chunk) => report.record(&chunk),
                Err(e @ ClientError::ServiceGone { .. }) => {
                    report.record_error(&e);
                    eprintln!("controller: {e}; reconnecting");
                    client = reconnect(cfg, stop)?;
                    report.reconnects += 1;
                }
                Err(e) => {
                    report.record_error(&e);
                    if cfg.verbose {
                        eprintln!("controller: chunk {t} of episode {episode}: {e}");
                    }
                }
            }
            done += 1;
            if cfg.pace == Pace::Realtime {
                let left = cfg.actuation.saturating_sub(started.elapsed());
                sleep_unless_stopped(left, stop);
            }
        }
        if cfg.verbose {
            eprintln!("controller: episode {episode} done ({} chunks ok so far)", report.chunks_ok);
        }
    }
    Ok(report)
}

/// One chunk: frame into the loaned sample, infer.
fn step(
    client: &mut Client,
    cfg: &ControllerConfig,
    snap: &Snapshot,
    episode: u64,
    reset: bool,
) -> Result<crate::chunk::ActionChunk, ClientError> {
    let shapes: Vec<ViewShape> = snap.views.iter().map(|(h, w, _)| ViewShape::rgb(*h, *w)).collect();
    let mut frame = client.frame(&shapes)?;
    for (i, (_, _, bytes)) in snap.views.iter().enumerate() {
        frame.write_view(i, bytes)?;
    }
    frame.proprio(&snap.proprio)?.instruction(&cfg.instruction)?;
    frame.episode(episode, reset).actuation_window(cfg.actuation);
    client.infer(frame)
}

/// Polls `health()` until Ready; prints load progress to stderr.
pub fn wait_ready(client: &mut Client, timeout: Duration, stop: &AtomicBool) -> Result<(), ClientError> {
    let start = Instant::now();
    let mut last = None;
    loop {
        let h = client.health()?;
        match h.state {
            HealthState::Ready => return Ok(()),
            HealthState::Failed => {
                return Err(ClientError::Rejected {
                    status: cleangate_schema::Status::LoadFailed,
                    field: cleangate_schema::Field::None,
                    detail: h.detail,
                })
            }
            HealthState::ShuttingDown => {
                return Err(ClientError::ServiceGone { reason: "the service is shutting down" })
            }
            s => {
                if last != Some((s, h.load_permille / 100)) {
                    eprintln!("controller: service {} ({}%)", s.name(), h.load_permille / 10);
                    last = Some((s, h.load_permille / 100));
                }
            }
        }
        if start.elapsed() > timeout || stop.load(Ordering::Relaxed) {
            return Err(ClientError::Timeout { timeout_ms: timeout.as_millis() as u64 });
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn reconnect(cfg: &ControllerConfig, stop: &AtomicBool) -> Result<Client, ClientError> {
    let mut client = Client::connect(&cfg.service, cfg.options.clone())?;
    wait_ready(&mut client, cfg.ready_timeout, stop)?;
    Ok(client)
}

fn sleep_unless_stopped(d: Duration, stop: &AtomicBool) {
    let end = Instant::now() + d;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now >= end {
            return;
        }
        std::thread::sleep((end - now).min(Duration::from_millis(20)));
    }
}
