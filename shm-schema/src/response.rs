//! The fixed-size response: status, the action chunk, the products' version and provenance, the
//! server's timings, and for errors the field and a short message. Health answers use the same record.

use iceoryx2::prelude::ZeroCopySend;

use crate::{Field, Status, MAX_ACTION_VALUES, MAX_DETAIL_BYTES, RESPONSE_MAGIC, SCHEMA_VERSION};

/// Where the service is in its life (`Response::health`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HealthState {
    /// Reading or generating weights; `load_permille` says how far.
    Loading = 1,
    /// Weights loaded; running the warm-up forward.
    Warming = 2,
    /// Serving.
    Ready = 3,
    /// Stopping: no new serves.
    ShuttingDown = 4,
    /// The model failed to load; the detail says why.
    Failed = 5,
}

impl HealthState {
    pub fn from_code(code: u32) -> Option<HealthState> {
        match code {
            1 => Some(HealthState::Loading),
            2 => Some(HealthState::Warming),
            3 => Some(HealthState::Ready),
            4 => Some(HealthState::ShuttingDown),
            5 => Some(HealthState::Failed),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            HealthState::Loading => "loading",
            HealthState::Warming => "warming",
            HealthState::Ready => "ready",
            HealthState::ShuttingDown => "shutting_down",
            HealthState::Failed => "failed",
        }
    }
}

/// How the LLM treated the skippable visual tokens (DESIGN §4).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mechanism {
    Dense = 0,
    Reuse = 1,
    Delete = 2,
}

impl Mechanism {
    pub fn from_code(code: u32) -> Option<Mechanism> {
        [Mechanism::Dense, Mechanism::Reuse, Mechanism::Delete].get(code as usize).copied()
    }
    pub fn name(self) -> &'static str {
        match self {
            Mechanism::Dense => "dense",
            Mechanism::Reuse => "reuse",
            Mechanism::Delete => "delete",
        }
    }
}

/// Where the gate's attention signal came from (DESIGN §5); `None` for dense serves.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Provenance {
    None = 0,
    Clean = 1,
    SelfHarvested = 2,
    Anchor = 3,
    Trigger = 4,
}

impl Provenance {
    pub fn from_code(code: u32) -> Option<Provenance> {
        [Provenance::None, Provenance::Clean, Provenance::SelfHarvested, Provenance::Anchor, Provenance::Trigger]
            .get(code as usize)
            .copied()
    }
    pub fn name(self) -> &'static str {
        match self {
            Provenance::None => "none",
            Provenance::Clean => "clean",
            Provenance::SelfHarvested => "self",
            Provenance::Anchor => "anchor",
            Provenance::Trigger => "trigger",
        }
    }
}

/// Server-side timings of one request, in µs (saturating at u32::MAX). Clocks and boundaries:
/// - `queue_us`: controller `send_time_ns` → the engine starts the serve (CLOCK_MONOTONIC, both hosts' view
///   of one clock): time in shared memory plus waiting behind other serves.
/// - `serve_us`: the engine takes the request → the response is handed to iceoryx2 (server clock).
/// - `upload_us`, `vision_us`, `llm_us`, `head_us`: the policy's stages inside the serve.
/// - `refresh_wait_us`: time the serve waited for a late refresh (`--late-refresh wait`; 0 otherwise).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("CleangateServerTimings")]
pub struct ServerTimings {
    pub queue_us: u32,
    pub serve_us: u32,
    pub upload_us: u32,
    pub vision_us: u32,
    pub llm_us: u32,
    pub head_us: u32,
    pub refresh_wait_us: u32,
    pub reserved: u32,
}

/// The response record (2312 bytes, align 8, no implicit padding).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("CleangateResponse")]
pub struct Response {
    pub magic: u32,            // RESPONSE_MAGIC
    pub schema_version: u32,   // SCHEMA_VERSION
    pub status: u32,           // Status
    pub error_field: u32,      // Field (None when Ok)
    pub sequence: u64,         // echo of the request's
    pub episode_id: u64,       // echo of the request's
    pub version: u64,          // gate/KV products' version used by this serve (0: none, dense)
    pub server_recv_ns: u64,   // CLOCK_MONOTONIC when the engine took the request
    pub server_send_ns: u64,   // CLOCK_MONOTONIC just before the response was sent
    pub kind: u32,             // echo of the request's kind
    pub health: u32,           // HealthState
    pub chunk_len: u32,        // 8 for OFT
    pub action_dim: u32,       // 7 for OFT
    pub kept_tokens: u32,      // skippable visual tokens the LLM kept (= skippable_tokens when dense)
    pub skippable_tokens: u32, // |S|: 256 for OFT primary-only
    pub mechanism: u32,        // Mechanism
    pub provenance: u32,       // Provenance
    pub sessions: u32,         // sessions the service holds now
    pub clients: u32,          // clients connected to the service now
    pub load_permille: u32,    // model load progress while Loading, 0..=1000
    pub chunk_index: u32,      // chunks served in this session before this one (0 = first of the episode)
    pub detail_len: u32,
    pub pending: u32, // Infer requests queued or being served when this response was sent
    pub timings: ServerTimings,
    pub actions: [f32; MAX_ACTION_VALUES], // (chunk_len, action_dim) row-major, un-normalised
    pub detail: [u8; MAX_DETAIL_BYTES],    // UTF-8 error message, detail_len bytes
}

impl Default for Response {
    fn default() -> Self {
        Response {
            magic: RESPONSE_MAGIC,
            schema_version: SCHEMA_VERSION,
            status: Status::Ok as u32,
            error_field: Field::None as u32,
            sequence: 0,
            episode_id: 0,
            version: 0,
            server_recv_ns: 0,
            server_send_ns: 0,
            kind: 0,
            health: HealthState::Loading as u32,
            chunk_len: 0,
            action_dim: 0,
            kept_tokens: 0,
            skippable_tokens: 0,
            mechanism: Mechanism::Dense as u32,
            provenance: Provenance::None as u32,
            sessions: 0,
            clients: 0,
            load_permille: 0,
            chunk_index: 0,
            detail_len: 0,
            pending: 0,
            timings: ServerTimings::default(),
            actions: [0.0; MAX_ACTION_VALUES],
            detail: [0; MAX_DETAIL_BYTES],
        }
    }
}

impl Response {
    /// Writes `text` into `detail`, truncated at a UTF-8 boundary.
    pub fn set_detail(&mut self, text: &str) {
        let mut n = text.len().min(MAX_DETAIL_BYTES);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        self.detail[..n].copy_from_slice(&text.as_bytes()[..n]);
        self.detail_len = n as u32;
    }

    /// The error message (lossy if a peer wrote bad UTF-8).
    pub fn detail(&self) -> String {
        let n = (self.detail_len as usize).min(MAX_DETAIL_BYTES);
        String::from_utf8_lossy(&self.detail[..n]).into_owned()
    }

    pub fn status(&self) -> Option<Status> {
        Status::from_code(self.status)
    }

    pub fn health(&self) -> Option<HealthState> {
        HealthState::from_code(self.health)
    }

    /// The used part of `actions`: `chunk_len × action_dim` floats (empty if the counts are out of range).
    pub fn actions(&self) -> &[f32] {
        let n = (self.chunk_len as usize).saturating_mul(self.action_dim as usize);
        if n <= MAX_ACTION_VALUES {
            &self.actions[..n]
        } else {
            &[]
        }
    }
}

const _: () = {
    assert!(core::mem::size_of::<ServerTimings>() == 32);
    assert!(core::mem::align_of::<ServerTimings>() == 4);
    assert!(core::mem::size_of::<Response>() == 2312);
    assert!(core::mem::align_of::<Response>() == 8);
    assert!(core::mem::offset_of!(Response, kind) == 56);
    assert!(core::mem::offset_of!(Response, timings) == 112);
    assert!(core::mem::offset_of!(Response, actions) == 144);
    assert!(core::mem::offset_of!(Response, detail) == 2192);
};
