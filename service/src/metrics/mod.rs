//! Serving metrics (DESIGN §7): hdrhistograms in µs, error counts by status, the periodic one-line
//! summary and the `--metrics-out` JSON with the stable keys.
//!
//! Clocks and boundaries:
//! - `queue`: controller `send_time_ns` → the engine starts the serve; `CLOCK_MONOTONIC` on both sides
//!   (one host, one clock). Time in the shared-memory queue plus waiting behind other serves.
//! - `serve`: the engine takes the request → the response is handed to iceoryx2 (server, `Instant`).
//! - `upload`, `vision`, `llm`, `head`: the policy's stages inside the serve. On a GPU they are the serve
//!   stream's GPU time between timing events (`model::stage_clock`): `upload` from the serve's start until the
//!   views' copy to the device is queued (the time the GPU waits for the host), `vision` until the embeddings
//!   are done, `llm` until the decoder's rows are; `head` is the rest of the serve's `Instant` time. On the CPU
//!   they are `Instant` intervals, and `upload` is ≈ 0: the model reads the views in place from the
//!   shared-memory sample.
//! - `round_trip`: the controller's `send()` → response in hand, reported by the controller in its next
//!   request (`prev_round_trip_us`), so the last request of each controller is not counted.
//! - `refresh`: served(t) → refreshed(t): from the moment the refresh of chunk t is queued (right after
//!   serve t) to the moment its products are stored in the shadow slot (refresh worker, `Instant`).
//!   `refresh_overruns` counts refreshes longer than that request's actuation window W; `late_refreshes`
//!   counts chunk boundaries at which the previous chunk's refresh had not finished; `swap_wait` is the
//!   time a `--late-refresh wait` serve waited for it (included in `serve`).

mod summary;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use cleangate_schema::{ServerTimings, Status};
use hdrhistogram::Histogram;
use serde_json::{json, Value};

pub use summary::Summary;

use crate::engine::RefreshStats;

/// Names of the histograms, in `Metrics::hists` order.
const NAMES: [&str; 8] = ["serve", "queue", "round_trip", "refresh", "upload", "vision", "llm", "head"];
const SERVE: usize = 0;
const QUEUE: usize = 1;
const ROUND_TRIP: usize = 2;
const UPLOAD: usize = 4;

/// What the JSON header says about the run (DESIGN §7 keys).
#[derive(Debug, Clone)]
pub struct RunInfo {
    pub policy: String,
    pub device: String,
    pub preset: String,
    pub mechanism: String,
    pub provenance: String,
    pub skip_ratio: f64,
    pub skip_views: String,
    pub kept_tokens: u32,
}

pub struct Metrics {
    hists: [Histogram<u64>; 8],
    /// Histograms since the last status line (for the periodic summary).
    window: [Histogram<u64>; 2],
    errors: BTreeMap<&'static str, u64>,
    pub chunks: u64,
    pub late_refreshes: u64,
    pub refresh_overruns: u64,
    pub kept_tokens: u32,
    /// The refresh worker's latency and deadline counters, when there is one.
    refresh: Option<Arc<Mutex<RefreshStats>>>,
}

fn hist() -> Histogram<u64> {
    summary::latency_histogram()
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            hists: std::array::from_fn(|_| hist()),
            window: std::array::from_fn(|_| hist()),
            errors: Status::ALL.iter().filter(|s| **s != Status::Ok).map(|s| (s.name(), 0)).collect(),
            chunks: 0,
            late_refreshes: 0,
            refresh_overruns: 0,
            kept_tokens: 0,
            refresh: None,
        }
    }
}

impl Metrics {
    /// Metrics that also report the refresh worker's counters.
    pub fn with_refresh(stats: Arc<Mutex<RefreshStats>>) -> Metrics {
        Metrics { refresh: Some(stats), ..Metrics::default() }
    }

    /// (refresh latency, swap wait, late, overruns, finished) from the refresh worker.
    fn refresh_view(&self) -> (Summary, Summary, u64, u64, u64) {
        match &self.refresh {
            Some(r) => {
                let r = r.lock().unwrap_or_else(|p| p.into_inner());
                (Summary::of(&r.latency), Summary::of(&r.swap_wait), r.late, r.overruns, r.finished)
            }
            None => (Summary::default(), Summary::default(), self.late_refreshes, self.refresh_overruns, 0),
        }
    }

    /// One successful serve.
    pub fn record_serve(&mut self, t: &ServerTimings, kept_tokens: u32) {
        let values = [t.serve_us, t.queue_us, t.upload_us, t.vision_us, t.llm_us, t.head_us];
        let slots = [SERVE, QUEUE, UPLOAD, UPLOAD + 1, UPLOAD + 2, UPLOAD + 3];
        for (slot, v) in slots.into_iter().zip(values) {
            self.hists[slot].saturating_record(v.max(1) as u64);
        }
        self.window[0].saturating_record(t.serve_us.max(1) as u64);
        self.window[1].saturating_record(t.queue_us.max(1) as u64);
        self.chunks += 1;
        self.kept_tokens = kept_tokens;
    }

    /// A controller's reported round trip of its previous request.
    pub fn record_round_trip(&mut self, us: u32) {
        if us > 0 {
            self.hists[ROUND_TRIP].saturating_record(us as u64);
        }
    }

    /// A request answered with an error status.
    pub fn record_error(&mut self, status: Status) {
        if status != Status::Ok {
            *self.errors.entry(status.name()).or_default() += 1;
        }
    }

    pub fn errors_total(&self) -> u64 {
        self.errors.values().sum()
    }

    pub fn summary(&self, name: &str) -> Summary {
        if name == "refresh" && self.refresh.is_some() {
            return self.refresh_view().0;
        }
        if name == "swap_wait" {
            return self.refresh_view().1;
        }
        NAMES.iter().position(|n| *n == name).map(|i| Summary::of(&self.hists[i])).unwrap_or_default()
    }

    /// The periodic line (resets the window): chunks, serve and queue p50/p99 over the window, errors.
    pub fn status_line(&mut self, sessions: usize, clients: usize, state: &str) -> String {
        let (s, q) = (Summary::of(&self.window[0]), Summary::of(&self.window[1]));
        let mut line = format!(
            "cleangate: {state} sessions {sessions} clients {clients} chunks {} (+{}) serve p50 {:.1} p99 {:.1} ms queue p50 {:.1} p99 {:.1} ms errors {}",
            self.chunks,
            s.count,
            s.p50 as f64 / 1e3,
            s.p99 as f64 / 1e3,
            q.p50 as f64 / 1e3,
            q.p99 as f64 / 1e3,
            self.errors_total()
        );
        if self.refresh.is_some() {
            let (r, _, late, over, done) = self.refresh_view();
            line += &format!(
                " refresh {done} p50 {:.1} p99 {:.1} ms late {late} overruns {over}",
                r.p50 as f64 / 1e3,
                r.p99 as f64 / 1e3
            );
        }
        self.window.iter_mut().for_each(|h| h.reset());
        line
    }

    /// The shutdown table: p50/p95/p99/max per histogram.
    pub fn table(&self) -> String {
        let mut s = format!("{:<11} {:>9} {:>9} {:>9} {:>9} {:>7}\n", "server us", "p50", "p95", "p99", "max", "n");
        let names: Vec<&str> = NAMES.iter().copied().chain(self.refresh.is_some().then_some("swap_wait")).collect();
        for name in names {
            let m = self.summary(name);
            s += &format!("{:<11} {:>9} {:>9} {:>9} {:>9} {:>7}\n", name, m.p50, m.p95, m.p99, m.max, m.count);
        }
        let errors: Vec<String> =
            self.errors.iter().filter(|(_, n)| **n > 0).map(|(k, n)| format!("{k}={n}")).collect();
        let (_, _, late, over, done) = self.refresh_view();
        s += &format!(
            "chunks {}  refreshes {done}  late {late}  overruns {over}  errors [{}]\n",
            self.chunks,
            errors.join(" ")
        );
        s
    }

    /// The `--metrics-out` document with exactly the stable keys of DESIGN §7 (times in µs).
    pub fn to_json(&self, info: &RunInfo) -> Value {
        let h = |name: &str| json!(self.summary(name));
        json!({
            "policy": info.policy,
            "device": info.device,
            "preset": info.preset,
            "mechanism": info.mechanism,
            "provenance": info.provenance,
            "skip_ratio": info.skip_ratio,
            "skip_views": info.skip_views,
            "kept_tokens": if self.kept_tokens > 0 { self.kept_tokens } else { info.kept_tokens },
            "chunks": self.chunks,
            "serve_us": h("serve"),
            "queue_us": h("queue"),
            "round_trip_us": h("round_trip"),
            "refresh_us": h("refresh"),
            "stages_us": { "upload": h("upload"), "vision": h("vision"), "llm": h("llm"), "head": h("head") },
            "late_refreshes": self.refresh_view().2,
            "refresh_overruns": self.refresh_view().3,
            "errors": self.errors,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_has_the_stable_keys() {
        let mut m = Metrics::default();
        m.record_serve(
            &ServerTimings {
                serve_us: 1000,
                queue_us: 50,
                vision_us: 400,
                llm_us: 500,
                head_us: 90,
                ..Default::default()
            },
            512,
        );
        m.record_error(Status::BadMagic);
        m.record_round_trip(1200);
        let info = RunInfo {
            policy: "synthetic:oft-tiny".into(),
            device: "cpu".into(),
            preset: "dense".into(),
            mechanism: "dense".into(),
            provenance: "none".into(),
            skip_ratio: 0.0,
            skip_views: "primary".into(),
            kept_tokens: 0,
        };
        let j = m.to_json(&info);
        let keys: Vec<&str> = j.as_object().expect("object").keys().map(|k| k.as_str()).collect();
        for k in [
            "policy",
            "device",
            "preset",
            "mechanism",
            "provenance",
            "skip_ratio",
            "skip_views",
            "kept_tokens",
            "chunks",
            "serve_us",
            "queue_us",
            "round_trip_us",
            "refresh_us",
            "stages_us",
            "late_refreshes",
            "refresh_overruns",
            "errors",
        ] {
            assert!(keys.contains(&k), "missing {k}");
        }
        assert_eq!(keys.len(), 17);
        assert_eq!(j["serve_us"]["count"], 1);
        assert_eq!(j["errors"]["bad_magic"], 1);
        assert_eq!(j["stages_us"]["llm"]["p50"].as_u64().map(|v| (499..=501).contains(&v)), Some(true));
        assert_eq!(j["round_trip_us"]["count"], 1);
    }
}
