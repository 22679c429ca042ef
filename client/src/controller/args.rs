//! The simulated controller's command line, shared by the `cleangate-controller` binary and the hidden
//! `cleangate controller` subcommand that `cleangate demo` spawns.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use crate::client::{ClientOptions, WaitMode};
use crate::controller::{ControllerConfig, ControllerReport, FrameSource, FrameSourceError, Pace};
use crate::error::ClientError;

#[derive(clap::Args, Debug, Clone)]
pub struct ControllerArgs {
    /// Service to drive (`cleangate/<policy>/v<N>`).
    #[arg(long, default_value = "cleangate/oft-tiny/v1")]
    pub service: String,
    /// Chunks in all (split evenly over the episodes).
    #[arg(long, default_value_t = 20)]
    pub chunks: u64,
    #[arg(long, default_value_t = 1)]
    pub episodes: u64,
    /// W: how long the robot executes one chunk; sent in every request (DESIGN §7).
    #[arg(long, default_value_t = 400)]
    pub actuation_ms: u64,
    /// realtime: one request per actuation window; asap: back to back.
    #[arg(long, default_value = "realtime")]
    pub pace: Pace,
    /// How the client waits for responses.
    #[arg(long, default_value = "event")]
    pub wait: WaitMode,
    /// Longest wait for one response.
    #[arg(long, default_value_t = 30_000)]
    pub timeout_ms: u64,
    /// Longest wait for the service to appear and become ready (model loading).
    #[arg(long, default_value_t = 120_000)]
    pub ready_timeout_ms: u64,
    /// A folder of PNG frames (`DIR/*.png`, or `DIR/<view>/*.png`) instead of the synthetic scene.
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// Views of the synthetic scene (OFT LIBERO: 2).
    #[arg(long, default_value_t = 2)]
    pub views: usize,
    /// Height and width of the synthetic views.
    #[arg(long, default_value_t = 224)]
    pub size: u32,
    #[arg(long, default_value_t = 8)]
    pub proprio_dim: usize,
    #[arg(long, default_value = super::DEFAULT_INSTRUCTION)]
    pub instruction: String,
    /// Print the report as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON report to this file.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
    #[arg(long)]
    pub verbose: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    #[error(transparent)]
    Frames(#[from] FrameSourceError),
    #[error(transparent)]
    Client(#[from] ClientError),
}

impl ControllerArgs {
    pub fn config(&self) -> ControllerConfig {
        ControllerConfig {
            service: self.service.clone(),
            options: ClientOptions {
                timeout: Duration::from_millis(self.timeout_ms),
                connect_timeout: Duration::from_millis(self.ready_timeout_ms),
                wait: self.wait,
                max_payload_bytes: self.views.max(1) * (self.size as usize).pow(2) * 3,
            },
            chunks: self.chunks,
            episodes: self.episodes,
            actuation: Duration::from_millis(self.actuation_ms),
            pace: self.pace,
            instruction: self.instruction.clone(),
            ready_timeout: Duration::from_millis(self.ready_timeout_ms),
            verbose: self.verbose,
        }
    }

    pub fn source(&self) -> Result<FrameSource, FrameSourceError> {
        match &self.frames {
            Some(dir) => FrameSource::pngs(dir, self.proprio_dim),
            None => Ok(FrameSource::synthetic(self.size, self.views, self.proprio_dim)),
        }
    }

    /// Runs the controller and prints the report (table or JSON) on stdout. Returns the report.
    pub fn run(&self, stop: &AtomicBool) -> Result<ControllerReport, ControllerError> {
        let source = self.source()?;
        let report = crate::controller::run(&self.config(), &source, stop)?;
        let json = report.to_json();
        if self.json {
            println!("{}", serde_json::to_string_pretty(&json).unwrap_or_default());
        } else {
            print!(
                "controller ({}, {} chunks, W = {} ms)\n{}",
                self.service,
                self.chunks,
                self.actuation_ms,
                report.table()
            );
        }
        if let Some(path) = &self.json_out {
            let text = serde_json::to_string_pretty(&json).unwrap_or_default();
            std::fs::write(path, text).map_err(|e| FrameSourceError::Io { path: path.clone(), source: e })?;
        }
        Ok(report)
    }
}
