//! Building and sending responses: one function per outcome (served, error, health), all through
//! `send`, which stamps the common fields, writes the record into the loaned response and wakes clients.

use cleangate_schema::{
    monotonic_ns, Field, HealthState, RequestHeader, Response, ServerTimings, Status, RESPONSE_MAGIC, SCHEMA_VERSION,
};

use super::ports::{Active, ServerPorts};
use crate::engine::Served;

/// The fields every response carries, echoed from the request or describing the service.
pub struct Common {
    pub health: HealthState,
    pub sessions: u32,
    pub clients: u32,
    pub load_permille: u32,
    pub pending: u32,
}

/// A response skeleton that echoes `header` (only the fields a broken header can still be trusted with).
pub fn skeleton(header: &RequestHeader, common: &Common) -> Response {
    Response {
        magic: RESPONSE_MAGIC,
        schema_version: SCHEMA_VERSION,
        sequence: header.sequence,
        episode_id: header.episode_id,
        kind: header.kind,
        health: common.health as u32,
        sessions: common.sessions,
        clients: common.clients,
        load_permille: common.load_permille,
        pending: common.pending,
        ..Response::default()
    }
}

pub fn error(header: &RequestHeader, common: &Common, status: Status, field: Field, detail: &str) -> Response {
    let mut r = skeleton(header, common);
    r.status = status as u32;
    r.error_field = field as u32;
    r.set_detail(detail);
    r
}

pub fn served(header: &RequestHeader, common: &Common, s: &Served, timings: ServerTimings) -> Response {
    let mut r = skeleton(header, common);
    r.status = Status::Ok as u32;
    r.chunk_len = s.chunk_len;
    r.action_dim = s.action_dim;
    let n = s.actions.len().min(r.actions.len());
    r.actions[..n].copy_from_slice(&s.actions[..n]);
    r.version = s.version;
    r.kept_tokens = s.kept_tokens;
    r.skippable_tokens = s.skippable_tokens;
    r.mechanism = s.mechanism as u32;
    r.provenance = s.provenance as u32;
    r.chunk_index = s.chunk_index;
    r.timings = timings;
    r
}

/// Sends `response` for `active` and wakes event-mode clients. Returns false if iceoryx2 refused (the
/// client is gone); the request is released either way when `active` drops.
pub fn send(ports: &ServerPorts, active: &Active, mut response: Response) -> bool {
    let loaned = match active.loan_uninit() {
        Ok(l) => l,
        Err(_) => return false,
    };
    response.server_send_ns = monotonic_ns();
    let ok = loaned.write_payload(response).send().is_ok();
    // A failed wake-up costs latency only (clients wait in slices); ignore it.
    let _ = ports.response_notifier.notify();
    ok
}
