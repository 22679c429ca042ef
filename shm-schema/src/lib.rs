//! cleangate-schema: the wire types between a controller and the cleangate service (iceoryx2
//! request-response), their limits, status codes, validation and service names.
//!
//! # The protocol
//!
//! One iceoryx2 request-response service per policy, named [`service_name`] =
//! `cleangate/<policy>/v<SCHEMA_VERSION>`, with
//! - request user header [`RequestHeader`] (type name `CleangateRequestHeader`),
//! - request payload `[u8]` (type name `u8`, dynamic): the camera views,
//! - response payload [`Response`] (type name `CleangateResponse`, fixed size), no response header.
//!
//! Two event services carry wake-ups so that neither side has to spin: a client notifies
//! [`request_wake_name`] after each send (the server sleeps in a WaitSet on it), and the server notifies
//! [`response_wake_name`] after each response (clients that wait in event mode listen on it).
//!
//! # Payload rules (checked by [`validate`])
//! - `magic` = [`REQUEST_MAGIC`], `schema_version` = [`SCHEMA_VERSION`]; `kind` is a [`RequestKind`] code.
//! - Infer: `1 ≤ view_count ≤ MAX_VIEWS`; each used `views[i]` has `1 ≤ height, width ≤ MAX_VIEW_DIM` and
//!   `channels = 3`; unused entries are ignored.
//! - The payload is the views back to back in header order, each `height × width × 3` bytes of RGB u8 in
//!   HWC order (row-major, no row padding). Its length must equal the sum exactly.
//! - `proprio_len ≤ MAX_PROPRIO` and every used `proprio[i]` is finite.
//! - `instruction_len ≤ MAX_INSTRUCTION_BYTES` and `instruction[..instruction_len]` is UTF-8 (no NUL needed).
//! - `send_time_ns` is the controller's `CLOCK_MONOTONIC` ([`monotonic_ns`]) just before send; the server
//!   measures queue wait from it (same host, same clock).
//! - `actuation_window_us` = W, the time until the controller's next request; 0 means "server default".
//! - `prev_round_trip_us`: the controller's round trip of its previous request, so the server's metrics
//!   hold the client-side latency too (0 = not measured).
//! - Health requests need only magic, version and kind; their payload and other fields are ignored.
//! - A client sends at most [`qos::MAX_ACTIVE_REQUESTS_PER_CLIENT`] requests before it has their answers.
//!
//! Every request gets exactly one [`Response`]: `status = Ok` with the action chunk, or an error
//! [`Status`] with the offending [`Field`] and a short UTF-8 message in `detail`.
//!
//! All multi-byte fields are native-endian (the service and its clients share one host), `#[repr(C)]`
//! with no implicit padding; [`layout_json`] prints every offset for clients in other languages.

mod clock;
mod layout;
mod names;
mod request;
mod response;
mod status;
mod validate;
mod wait;

pub use clock::monotonic_ns;
pub use layout::layout_json;
pub use names::{policy_slug, qos, request_wake_name, response_wake_name, service_name, SERVICE_PREFIX};
pub use request::{RequestHeader, RequestKind, ViewShape, REQUEST_FLAG_RESET};
pub use response::{HealthState, Mechanism, Provenance, Response, ServerTimings};
pub use status::{Field, Status};
pub use validate::{validate, RequestError, SplitViews, ValidatedRequest};
pub use wait::WaitMode;

/// Bumped on any change to a wire type; part of the service name, so old and new never meet.
pub const SCHEMA_VERSION: u32 = 1;
/// `"CGRQ"` little-endian: first field of every request.
pub const REQUEST_MAGIC: u32 = u32::from_le_bytes(*b"CGRQ");
/// `"CGRS"` little-endian: first field of every response.
pub const RESPONSE_MAGIC: u32 = u32::from_le_bytes(*b"CGRS");

/// Most camera views per request (OpenVLA-OFT LIBERO uses 2: primary + wrist).
pub const MAX_VIEWS: usize = 4;
/// Largest height or width of one view, in pixels.
pub const MAX_VIEW_DIM: u32 = 1024;
/// Channels per pixel: RGB.
pub const VIEW_CHANNELS: u32 = 3;
/// Most proprio floats (OFT LIBERO uses 8).
pub const MAX_PROPRIO: usize = 32;
/// Most instruction bytes (UTF-8).
pub const MAX_INSTRUCTION_BYTES: usize = 512;
/// Most actions per chunk (OFT uses 8).
pub const MAX_CHUNK_LEN: usize = 64;
/// Most floats per action (OFT uses 7).
pub const MAX_ACTION_DIM: usize = 32;
/// Most floats in one chunk: `chunk_len × action_dim ≤ MAX_ACTION_VALUES`.
pub const MAX_ACTION_VALUES: usize = 512;
/// Bytes of the error message in a response.
pub const MAX_DETAIL_BYTES: usize = 120;

/// Bytes of one view of the given shape (RGB u8).
pub const fn view_bytes(height: u32, width: u32) -> usize {
    height as usize * width as usize * VIEW_CHANNELS as usize
}
