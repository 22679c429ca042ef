//! Latency bookkeeping shared by the controller and the service: an hdrhistogram in µs (1 µs .. 1 h, 3
//! significant digits) and `Summary`, its p50/p95/p99/max/count — the shape of every latency entry in the
//! metrics JSON (DESIGN §7).

use hdrhistogram::Histogram;
use serde::Serialize;

/// p50/p95/p99/max/count of one histogram, in µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Summary {
    pub p50: u64,
    pub p95: u64,
    pub p99: u64,
    pub max: u64,
    pub count: u64,
}

impl Summary {
    pub fn of(h: &Histogram<u64>) -> Summary {
        if h.is_empty() {
            return Summary::default();
        }
        Summary {
            p50: h.value_at_quantile(0.50),
            p95: h.value_at_quantile(0.95),
            p99: h.value_at_quantile(0.99),
            max: h.max(),
            count: h.len(),
        }
    }
}

/// A latency histogram in µs, 1 µs .. 1 h. The bounds are constants, so creation cannot fail.
pub fn latency_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 3_600_000_000, 3).expect("constant histogram bounds")
}
