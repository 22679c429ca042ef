//! cleangate-kernels: the `Device` (CPU or CUDA), device buffers (`Tensor`) and the op set the OpenVLA-OFT
//! forward needs.
//!
//! Each op has a CPU reference written as plain loops: that is the spec. The CUDA kernels (in `cuda/*.cu`,
//! compiled by NVRTC at start-up) are correct when they match it. Every op checks shapes and dtypes and
//! returns a `KernelError` naming the op and the argument; nothing here panics on bad input.

pub mod activation;
pub mod attention;
pub mod cuda_backend;
pub mod device;
pub mod dtype;
pub mod error;
pub mod gather;
pub mod matmul;
pub mod norm;
pub mod patch;
pub mod rope;
pub mod tensor;
pub mod topk;

pub use device::{Device, DeviceRequest, Opened};
pub use dtype::DType;
pub use error::{KernelError, Result};
pub use tensor::{HostStorage, Tensor, ANY};
