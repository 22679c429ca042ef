//! Small tensor helpers the model files share (column split/concat, row ranges, index lists). They run as
//! kernel ops (`cleangate_kernels::copy`) on the tensors' own device, so the same model code serves the CPU
//! reference and CUDA; index lists are built on the host and uploaded as i32 tensors.

use cleangate_kernels::{copy, Device, KernelError, Tensor};

/// Splits x (t, Σw) into column blocks of widths `w`: [(t, w0), (t, w1), ...].
pub fn split_cols(x: &Tensor, widths: &[usize]) -> Result<Vec<Tensor>, KernelError> {
    copy::split_cols(x, widths)
}

/// Concatenates (t, wi) blocks along columns → (t, Σwi). No parts: an empty (0, 0) f32 host tensor.
pub fn concat_cols(parts: &[&Tensor]) -> Result<Tensor, KernelError> {
    if parts.is_empty() {
        return Tensor::from_f32(&[0, 0], Vec::new());
    }
    copy::concat_cols(parts)
}

/// Concatenates (ti, c) blocks along rows → (Σti, c). No parts: an empty (0, 0) f32 host tensor.
pub fn concat_rows(parts: &[&Tensor]) -> Result<Tensor, KernelError> {
    if parts.is_empty() {
        return Tensor::from_f32(&[0, 0], Vec::new());
    }
    copy::concat_rows(parts)
}

/// Rows [a, b) of x (t, c) → (b − a, c).
pub fn rows(x: &Tensor, a: usize, b: usize) -> Result<Tensor, KernelError> {
    copy::slice_rows(x, a, b)
}

/// Positions 0..n as an (n) i32 tensor on the CPU.
pub fn arange(n: usize) -> Result<Tensor, KernelError> {
    Tensor::from_i32(&[n], (0..n as i32).collect())
}

/// An (n) i32 index list on `device` (no copy on the CPU).
pub fn i32_on(v: Vec<i32>, device: &Device) -> Result<Tensor, KernelError> {
    let t = Tensor::from_i32(&[v.len()], v)?;
    if device.is_cpu() {
        Ok(t)
    } else {
        t.to_device(device)
    }
}
