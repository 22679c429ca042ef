//! `run_selftest`: every op's seeded check (`checks::ALL`) on each device, one row per (op, device), for
//! `cleangate selftest`. A CUDA op that is not written yet reports `Unsupported`, which is shown but is
//! not a failure.

use std::time::{Duration, Instant};

use crate::checks;
use crate::device::Device;
use crate::error::KernelError;

/// The outcome of one check.
#[derive(Debug, Clone, PartialEq)]
pub enum SelftestStatus {
    Pass,
    /// The op ran but differs from the re-derivation; the report lists the first mismatches.
    Fail {
        report: String,
    },
    /// The op has no kernel on this device yet.
    Unsupported,
    /// The op returned an error other than `Unsupported` (counts as a failure).
    Error {
        message: String,
    },
}

impl SelftestStatus {
    pub fn is_failure(&self) -> bool {
        matches!(self, SelftestStatus::Fail { .. } | SelftestStatus::Error { .. })
    }
    /// A short word for the table: `pass`, `FAIL`, `unsupported`, `ERROR`.
    pub fn word(&self) -> &'static str {
        match self {
            SelftestStatus::Pass => "pass",
            SelftestStatus::Fail { .. } => "FAIL",
            SelftestStatus::Unsupported => "unsupported",
            SelftestStatus::Error { .. } => "ERROR",
        }
    }
}

/// One row of the selftest table.
#[derive(Debug, Clone)]
pub struct SelftestRow {
    pub op: &'static str,
    pub device: String,
    pub status: SelftestStatus,
    /// Max |got − want| against the re-derivation (None when the op did not run).
    pub max_abs_err: Option<f32>,
    /// Wall time of the check (input upload, op, download, comparison).
    pub time: Duration,
}

/// Runs every check on every device, in `checks::ALL` order, devices inner.
pub fn run_selftest(devices: &[Device]) -> Vec<SelftestRow> {
    let mut rows = Vec::with_capacity(checks::ALL.len() * devices.len());
    for c in checks::ALL {
        for dev in devices {
            let t0 = Instant::now();
            let r = (c.run)(dev);
            let _ = dev.synchronize();
            let time = t0.elapsed();
            let (status, max_abs_err) = match r {
                Ok(cmp) if cmp.ok() => (SelftestStatus::Pass, Some(cmp.max_abs_err)),
                Ok(cmp) => (SelftestStatus::Fail { report: cmp.report() }, Some(cmp.max_abs_err)),
                Err(KernelError::Unsupported { .. }) => (SelftestStatus::Unsupported, None),
                Err(e) => (SelftestStatus::Error { message: e.to_string() }, None),
            };
            rows.push(SelftestRow { op: c.name, device: dev.name(), status, max_abs_err, time });
        }
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_check_passes_on_the_cpu() {
        let rows = run_selftest(&[Device::Cpu]);
        assert_eq!(rows.len(), checks::ALL.len());
        for r in &rows {
            assert_eq!(r.status, SelftestStatus::Pass, "{} on {}", r.op, r.device);
        }
    }
}
