//! The controller's latency record: hdrhistograms (µs) of its round trip and of the server timings each
//! response carries, error counts by kind, and the table / JSON it prints at the end.

use std::collections::BTreeMap;

use hdrhistogram::Histogram;
use serde_json::{json, Value};

use crate::chunk::ActionChunk;
use crate::error::ClientError;

use crate::latency::latency_histogram as hist;
pub use crate::latency::Summary;

fn record(h: &mut Histogram<u64>, us: u64) {
    h.saturating_record(us.max(1));
}

/// Rows of the table, in print order: (name, what it measures).
pub const ROWS: [(&str, &str); 7] = [
    ("round_trip", "client: send() -> response in hand"),
    ("queue", "server: controller send -> serve start"),
    ("serve", "server: serve start -> response sent"),
    ("upload", "serve stage: views -> device"),
    ("vision", "serve stage: preprocess + encoders + projector"),
    ("llm", "serve stage: language model"),
    ("head", "serve stage: action head + un-normalise"),
];

pub struct ControllerReport {
    hists: [Histogram<u64>; 7],
    pub chunks_ok: u64,
    pub errors: BTreeMap<String, u64>,
    pub reconnects: u64,
    pub kept_tokens: u32,
    pub skippable_tokens: u32,
    pub mechanism: String,
    pub provenance: String,
    pub last_version: u64,
    pub chunk_shape: (u32, u32),
}

impl Default for ControllerReport {
    fn default() -> Self {
        ControllerReport {
            hists: std::array::from_fn(|_| hist()),
            chunks_ok: 0,
            errors: BTreeMap::new(),
            reconnects: 0,
            kept_tokens: 0,
            skippable_tokens: 0,
            mechanism: "dense".into(),
            provenance: "none".into(),
            last_version: 0,
            chunk_shape: (0, 0),
        }
    }
}

impl ControllerReport {
    pub fn record(&mut self, chunk: &ActionChunk) {
        let t = chunk.timings();
        let values = [
            chunk.round_trip.as_micros() as u64,
            t.queue_us as u64,
            t.serve_us as u64,
            t.upload_us as u64,
            t.vision_us as u64,
            t.llm_us as u64,
            t.head_us as u64,
        ];
        for (h, v) in self.hists.iter_mut().zip(values) {
            record(h, v);
        }
        self.chunks_ok += 1;
        self.kept_tokens = chunk.kept_tokens();
        self.skippable_tokens = chunk.response.skippable_tokens;
        self.mechanism = chunk.mechanism().map(|m| m.name()).unwrap_or("?").into();
        self.provenance = chunk.provenance().map(|p| p.name()).unwrap_or("?").into();
        self.last_version = chunk.version();
        self.chunk_shape = (chunk.response.chunk_len, chunk.response.action_dim);
    }

    pub fn record_error(&mut self, e: &ClientError) {
        let key = match e {
            ClientError::Rejected { status, .. } => status.name().to_string(),
            ClientError::Timeout { .. } => "timeout".into(),
            ClientError::ServiceGone { .. } => "service_gone".into(),
            ClientError::NotFound { .. } => "not_found".into(),
            ClientError::BadResponse(_) => "bad_response".into(),
            ClientError::Frame(_) => "frame".into(),
            ClientError::Ipc { .. } => "ipc".into(),
        };
        *self.errors.entry(key).or_default() += 1;
    }

    pub fn summary(&self, row: usize) -> Summary {
        Summary::of(&self.hists[row])
    }

    /// The latency table (µs) with one line per row of `ROWS`.
    pub fn table(&self) -> String {
        let mut s =
            format!("{:<11} {:>9} {:>9} {:>9} {:>9} {:>7}  {}\n", "us", "p50", "p95", "p99", "max", "n", "boundary");
        for (i, (name, what)) in ROWS.iter().enumerate() {
            let m = self.summary(i);
            s +=
                &format!("{:<11} {:>9} {:>9} {:>9} {:>9} {:>7}  {}\n", name, m.p50, m.p95, m.p99, m.max, m.count, what);
        }
        s += &format!(
            "chunks ok {}  errors {:?}  reconnects {}  chunk {}x{}  mechanism {}  provenance {}  kept {}/{}  version {}\n",
            self.chunks_ok,
            self.errors,
            self.reconnects,
            self.chunk_shape.0,
            self.chunk_shape.1,
            self.mechanism,
            self.provenance,
            self.kept_tokens,
            self.skippable_tokens,
            self.last_version
        );
        s
    }

    pub fn to_json(&self) -> Value {
        let mut lat = serde_json::Map::new();
        for (i, (name, _)) in ROWS.iter().enumerate() {
            lat.insert(format!("{name}_us"), json!(self.summary(i)));
        }
        json!({
            "chunks_ok": self.chunks_ok,
            "errors": self.errors,
            "reconnects": self.reconnects,
            "mechanism": self.mechanism,
            "provenance": self.provenance,
            "kept_tokens": self.kept_tokens,
            "skippable_tokens": self.skippable_tokens,
            "last_version": self.last_version,
            "latency": Value::Object(lat),
        })
    }
}
