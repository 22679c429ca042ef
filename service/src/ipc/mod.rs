//! The iceoryx2 server: receive → validate → hand to the engine → respond (DESIGN §1 steps 1, 2, 5).
//! `ports` builds the services, `server` runs the loop, `respond` builds the response records.

mod ports;
mod respond;
mod server;

pub use server::{run, ServerConfig, ServerReport};

/// How the server waits for requests (the shared `cleangate_schema::WaitMode`).
pub use cleangate_schema::WaitMode;

#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("iceoryx2 {op} failed: {detail}")]
    Ipc { op: &'static str, detail: String },
}
