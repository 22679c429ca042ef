//! What a successful request returns: `ActionChunk` (the actions plus the server's metadata and the
//! measured round trip) and `Health` (the service's state).

use std::time::Duration;

use cleangate_schema::{HealthState, Mechanism, Provenance, Response, ServerTimings};

use crate::error::ClientError;

/// One served action chunk. `round_trip` = `send()` → response in hand (client clock, `Instant`).
#[derive(Debug, Clone, Copy)]
pub struct ActionChunk {
    pub response: Response,
    pub round_trip: Duration,
}

impl ActionChunk {
    /// (chunk_len, action_dim) row-major, un-normalised.
    pub fn actions(&self) -> &[f32] {
        self.response.actions()
    }
    pub fn chunk_len(&self) -> usize {
        self.response.chunk_len as usize
    }
    pub fn action_dim(&self) -> usize {
        self.response.action_dim as usize
    }
    /// Version of the gate/KV products the serve used (0: none, dense).
    pub fn version(&self) -> u64 {
        self.response.version
    }
    pub fn kept_tokens(&self) -> u32 {
        self.response.kept_tokens
    }
    pub fn mechanism(&self) -> Option<Mechanism> {
        Mechanism::from_code(self.response.mechanism)
    }
    pub fn provenance(&self) -> Option<Provenance> {
        Provenance::from_code(self.response.provenance)
    }
    pub fn timings(&self) -> ServerTimings {
        self.response.timings
    }
}

/// The service's answer to `health()`.
#[derive(Debug, Clone)]
pub struct Health {
    pub state: HealthState,
    /// Load progress while `Loading`, 0..=1000.
    pub load_permille: u32,
    pub sessions: u32,
    pub clients: u32,
    /// Infer requests queued or being served at the server when it answered.
    pub pending: u32,
    /// The load error when `Failed`; empty otherwise.
    pub detail: String,
}

impl Health {
    pub(crate) fn from_response(r: &Response) -> Result<Health, ClientError> {
        let state = r.health().ok_or_else(|| ClientError::BadResponse(format!("unknown health state {}", r.health)))?;
        Ok(Health {
            state,
            load_permille: r.load_permille,
            sessions: r.sessions,
            clients: r.clients,
            pending: r.pending,
            detail: r.detail(),
        })
    }
}
