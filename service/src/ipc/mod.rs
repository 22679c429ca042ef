//! The iceoryx2 server: receive → validate → hand to the engine → respond (DESIGN §1 steps 1, 2, 5).
//! `ports` builds the services, `server` runs the loop, `respond` builds the response records.

mod ports;
mod respond;
mod server;

pub use server::{run, ServerConfig, ServerReport};

/// How the server waits for requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitMode {
    /// Sleep in a WaitSet on the request-wake event (default).
    Event,
    /// Busy-poll the server port (one core; lowest latency).
    Spin,
}

impl std::str::FromStr for WaitMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "event" => Ok(WaitMode::Event),
            "spin" => Ok(WaitMode::Spin),
            o => Err(format!("unknown wait mode `{o}`: use event or spin")),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("iceoryx2 {op} failed: {detail}")]
    Ipc { op: &'static str, detail: String },
}
