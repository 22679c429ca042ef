//! Unit tests of the op set, one file per op family. Every op has (i) a tiny hand-computed case, (ii) the
//! seeded check of `checks.rs` against the independent re-derivation, (iii) edge cases (non-finite input,
//! odd sizes, length 1, empty, bad shapes/dtypes/indices with the exact error variant). Each body runs on
//! every device of `testutil::test_devices()`.

use crate::device::Device;
use crate::error::Result;
use crate::tensor::Tensor;
use crate::testutil::{on_device, test_devices, Comparison};

mod acc_gemm;
mod activation;
mod attention;
mod copy;
mod flash_split;
mod flash_tma;
mod gather;
mod image;
mod matmul;
mod norm;
mod patch;
mod rope;
mod topk;

/// Runs a seeded check from `checks.rs` on every device and asserts it passes.
#[track_caller]
fn run_check(check: fn(&Device) -> Result<Comparison>) {
    for dev in test_devices() {
        if let Some(c) = on_device(&dev, check(&dev)) {
            assert!(c.ok(), "{}: {}", dev.name(), c.report());
        }
    }
}

/// Host f32 tensor moved to `dev`.
fn f32_on(dims: &[usize], v: &[f32], dev: &Device) -> Tensor {
    Tensor::from_f32(dims, v.to_vec()).and_then(|t| t.to_device(dev)).expect("test tensor")
}

/// Host i32 vector tensor moved to `dev`.
fn i32_on(v: &[i32], dev: &Device) -> Tensor {
    Tensor::from_i32(&[v.len()], v.to_vec()).and_then(|t| t.to_device(dev)).expect("test tensor")
}

/// The per-device tolerance of hand-computed cases: (abs, rel) on the CPU, looser on CUDA.
fn hand_tol(dev: &Device) -> (f32, f32) {
    if dev.is_cpu() {
        (1e-6, 1e-6)
    } else {
        (1e-4, 1e-4)
    }
}

/// Brings a result to the host as f32.
fn host(t: &Tensor) -> Vec<f32> {
    t.to_vec_f32().expect("to host")
}
