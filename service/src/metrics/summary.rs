//! `Summary`: p50/p95/p99/max/count of one histogram (µs), the shape of every latency entry in the JSON.
//! One definition, shared with the controller's report.

pub use cleangate_client::latency::{latency_histogram, Summary};
