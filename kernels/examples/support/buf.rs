//! Device buffers for the GPU benchmark examples (vit_gemms, acc_gemm): a bf16 buffer with its address, host
//! round trips, device copies, and the normwise relative L2 difference the examples report. Included with
//! `#[path = "support/buf.rs"] mod buf;`; each example uses part of it.
#![allow(dead_code)]

use std::sync::Arc;

use cleangate_kernels::{KernelError, Result};
use cudarc::driver::{CudaSlice, CudaStream, DevicePtr};
use half::bf16;

pub fn drv(during: &'static str) -> impl Fn(cudarc::driver::DriverError) -> KernelError {
    move |e| KernelError::Cuda { during, message: e.to_string() }
}

/// A bf16 device buffer and its address.
pub struct Buf {
    pub mem: CudaSlice<u16>,
    pub p: u64,
}

impl Buf {
    pub fn new(s: &Arc<CudaStream>, elems: usize) -> Result<Buf> {
        let mem = s.alloc_zeros::<u16>(elems.max(1)).map_err(drv("alloc"))?;
        let p = mem.device_ptr(s).0;
        Ok(Buf { mem, p })
    }
    /// The address of element i.
    pub fn at(&self, i: usize) -> u64 {
        self.p + 2 * i as u64
    }
    pub fn upload(&mut self, s: &Arc<CudaStream>, v: &[f32]) -> Result<()> {
        let bits: Vec<u16> = v.iter().map(|&x| bf16::from_f32(x).to_bits()).collect();
        s.memcpy_htod(&bits, &mut self.mem).map_err(drv("upload"))
    }
    pub fn read(&self, s: &Arc<CudaStream>) -> Result<Vec<f32>> {
        let bits = s.clone_dtoh(&self.mem).map_err(drv("download"))?;
        Ok(bits.into_iter().map(|b| bf16::from_bits(b).to_f32()).collect())
    }
    /// The first `elems` elements of `src` into this buffer's first `elems`, queued on `s`.
    pub fn copy_from(&self, s: &Arc<CudaStream>, src: &Buf, elems: usize) -> Result<()> {
        self.copy_at(s, 0, src, elems)
    }
    /// `src`'s first `elems` elements into this buffer from element `at` on, queued on `s`.
    pub fn copy_at(&self, s: &Arc<CudaStream>, at: usize, src: &Buf, elems: usize) -> Result<()> {
        if src.mem.len() < elems || self.mem.len() < at + elems {
            return Err(KernelError::Invalid { op: "Buf::copy_at", what: format!("{elems} elements at {at}") });
        }
        // SAFETY: both ranges were just checked to lie inside their allocations.
        unsafe { cudarc::driver::result::memcpy_dtod_async(self.at(at), src.p, 2 * elems, s.cu_stream()) }
            .map_err(drv("memcpy dtod"))
    }
}

/// Normwise relative difference ‖got − want‖ / ‖want‖ (NaN if any difference is NaN).
pub fn rel_l2(got: &[f32], want: &[f32]) -> f64 {
    let (mut num, mut den) = (0f64, 0f64);
    for (g, w) in got.iter().zip(want) {
        num += ((g - w) as f64).powi(2);
        den += (*w as f64).powi(2);
    }
    (num / den.max(1e-30)).sqrt()
}
