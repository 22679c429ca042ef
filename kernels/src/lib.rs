//! cleangate-kernels: the `Device` (CPU or CUDA), device buffers (`Tensor`) and the op set the OpenVLA-OFT
//! forward needs.
//!
//! Each op has a CPU reference written as plain loops: that is the spec. The CUDA kernels (in `cuda/*.cu`,
//! compiled by NVRTC at start-up) are correct when they match it. Every op checks shapes and dtypes and
//! returns a `KernelError` naming the op and the argument; nothing here panics on bad input.
//!
//! `reference.rs` re-derives every op independently (f64, naive loops); `checks.rs` runs one seeded
//! comparison per op on a device; the unit tests and `selftest::run_selftest` (behind `cleangate selftest`)
//! share those checks. `testutil.rs` holds the seeded RNG, `assert_close` and `test_devices`.

pub mod activation;
pub mod algo_search;
pub mod attention;
pub mod checks;
pub mod copy;
pub mod cuda;
pub mod cuda_backend;
pub mod device;
pub mod dtype;
pub mod env_switch;
pub mod error;
pub mod gather;
pub mod image;
pub mod matmul;
pub mod norm;
pub mod patch;
#[doc(hidden)]
pub mod reference;
pub mod rope;
pub mod selftest;
pub mod serve_activity;
pub mod stream_priority;
pub mod tensor;
#[doc(hidden)]
pub mod testutil;
pub mod topk;

#[cfg(test)]
mod tests;

pub use cuda_backend::StreamRole;
pub use device::{Device, DeviceRequest, Opened};
pub use dtype::DType;
pub use error::{KernelError, Result};
pub use tensor::{HostStorage, Tensor, ANY};
