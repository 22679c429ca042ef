//! Errors of the kernels crate: small, `Clone` enums that say which op, which argument and both shapes.

use crate::dtype::DType;

/// Everything an op or a device call can fail with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KernelError {
    /// An argument had the wrong shape. `expected` and `found` are written like `[605, 4096]`.
    #[error("{op}: argument `{arg}` has shape {found}, expected {expected}")]
    Shape { op: &'static str, arg: &'static str, expected: String, found: String },
    /// An argument had the wrong element type.
    #[error("{op}: argument `{arg}` has dtype {found:?}, expected {expected}")]
    DType { op: &'static str, arg: &'static str, expected: &'static str, found: DType },
    /// A numeric parameter was out of range (k larger than n, a patch size that does not divide the image, ...).
    #[error("{op}: {what}")]
    Invalid { op: &'static str, what: String },
    /// An index list pointed outside the tensor it indexes.
    #[error("{op}: index {index} in `{arg}` is out of range for {len} rows")]
    Index { op: &'static str, arg: &'static str, index: i64, len: usize },
    /// Tensors of one op live on different devices.
    #[error("{op}: arguments live on different devices ({a} and {b})")]
    DeviceMismatch { op: &'static str, a: String, b: String },
    /// CUDA was asked for but cannot be used here. `reason` says why and what to do.
    #[error("CUDA is not available: {reason}")]
    CudaUnavailable { reason: String },
    /// The CUDA driver, NVRTC or cuBLAS returned an error.
    #[error("CUDA error in {during}: {message}")]
    Cuda { during: &'static str, message: String },
    /// The op exists only as a CPU reference so far.
    #[error("{op} is not implemented on {device}")]
    Unsupported { op: &'static str, device: String },
}

pub type Result<T> = std::result::Result<T, KernelError>;

/// Formats a shape the way error messages show it: `[605, 4096]`.
pub fn fmt_shape(dims: &[usize]) -> String {
    format!("{dims:?}")
}
