//! `ClientError`: everything a controller can get back instead of an action chunk.

use cleangate_schema::{Field, Status};

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No service of that name (or no server on it) appeared within the connect timeout.
    #[error("service `{service}` has no server (waited {waited_ms} ms): is `cleangate serve` running?")]
    NotFound { service: String, waited_ms: u64 },
    /// The server is alive but did not answer within the request timeout.
    #[error("no response within {timeout_ms} ms (the server is alive but busy)")]
    Timeout { timeout_ms: u64 },
    /// The server died or left while the request was pending; reconnect.
    #[error("the server is gone: {reason}")]
    ServiceGone { reason: &'static str },
    /// The server answered with an error status naming the field.
    #[error("rejected with {status} (field `{field}`): {detail}")]
    Rejected { status: Status, field: Field, detail: String },
    /// The response does not fit this client (magic, version, sequence or codes).
    #[error("malformed response: {0}")]
    BadResponse(String),
    /// The frame was built wrong (caught before sending).
    #[error("frame: {0}")]
    Frame(String),
    /// An iceoryx2 call failed.
    #[error("iceoryx2 {op} failed: {detail}")]
    Ipc { op: &'static str, detail: String },
}

impl ClientError {
    pub(crate) fn ipc(op: &'static str, e: impl std::fmt::Debug) -> ClientError {
        ClientError::Ipc { op, detail: format!("{e:?}") }
    }

    /// The status a `Rejected` carries, for callers that branch on it.
    pub fn status(&self) -> Option<Status> {
        match self {
            ClientError::Rejected { status, .. } => Some(*status),
            _ => None,
        }
    }
}
