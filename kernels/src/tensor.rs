//! `Tensor`: a row-major, contiguous buffer with a shape, on the CPU or on a CUDA GPU.
//!
//! Host tensors own a `Vec`; CUDA tensors own a `CudaSlice`. Ops take tensors and check shapes and dtypes
//! before they touch data; every failure is a `KernelError` naming the op and the argument.

use cudarc::driver::CudaSlice;
use half::bf16;

use crate::device::Device;
use crate::dtype::DType;
use crate::error::{fmt_shape, KernelError, Result};

/// Host-side storage.
#[derive(Debug, Clone, PartialEq)]
pub enum HostStorage {
    F32(Vec<f32>),
    Bf16(Vec<bf16>),
    I32(Vec<i32>),
    U8(Vec<u8>),
}

/// Device-side storage (allocated on the backend's stream).
pub enum CudaStorage {
    F32(CudaSlice<f32>),
    Bf16(CudaSlice<bf16>),
    I32(CudaSlice<i32>),
    U8(CudaSlice<u8>),
}

pub enum Storage {
    Host(HostStorage),
    Cuda(CudaStorage),
}

/// A contiguous row-major tensor.
pub struct Tensor {
    dims: Vec<usize>,
    storage: Storage,
    device: Device,
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor({}, {:?}, {})", self.dtype(), self.dims, self.device.name())
    }
}

fn numel(dims: &[usize]) -> usize {
    dims.iter().product()
}

impl HostStorage {
    pub fn len(&self) -> usize {
        match self {
            HostStorage::F32(v) => v.len(),
            HostStorage::Bf16(v) => v.len(),
            HostStorage::I32(v) => v.len(),
            HostStorage::U8(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn dtype(&self) -> DType {
        match self {
            HostStorage::F32(_) => DType::F32,
            HostStorage::Bf16(_) => DType::Bf16,
            HostStorage::I32(_) => DType::I32,
            HostStorage::U8(_) => DType::U8,
        }
    }
}

fn cuda_err(during: &'static str) -> impl Fn(cudarc::driver::DriverError) -> KernelError {
    move |e| KernelError::Cuda { during, message: e.to_string() }
}

impl Tensor {
    /// Wraps host data; fails if `data.len()` is not the product of `dims`.
    pub fn from_host(dims: &[usize], data: HostStorage) -> Result<Tensor> {
        if data.len() != numel(dims) {
            return Err(KernelError::Shape {
                op: "Tensor::from_host",
                arg: "data",
                expected: format!("{} elements for {}", numel(dims), fmt_shape(dims)),
                found: format!("{} elements", data.len()),
            });
        }
        Ok(Tensor { dims: dims.to_vec(), storage: Storage::Host(data), device: Device::Cpu })
    }
    pub fn from_f32(dims: &[usize], data: Vec<f32>) -> Result<Tensor> {
        Tensor::from_host(dims, HostStorage::F32(data))
    }
    pub fn from_bf16(dims: &[usize], data: Vec<bf16>) -> Result<Tensor> {
        Tensor::from_host(dims, HostStorage::Bf16(data))
    }
    pub fn from_i32(dims: &[usize], data: Vec<i32>) -> Result<Tensor> {
        Tensor::from_host(dims, HostStorage::I32(data))
    }
    pub fn from_u8(dims: &[usize], data: Vec<u8>) -> Result<Tensor> {
        Tensor::from_host(dims, HostStorage::U8(data))
    }

    /// A zero-filled tensor on `device`.
    pub fn zeros(dims: &[usize], dtype: DType, device: &Device) -> Result<Tensor> {
        if device.is_cuda() {
            return Tensor::zeros_on(dims, dtype, device, crate::StreamRole::Serve);
        }
        let n = numel(dims);
        let host = match dtype {
            DType::F32 => HostStorage::F32(vec![0.0; n]),
            DType::Bf16 => HostStorage::Bf16(vec![bf16::ZERO; n]),
            DType::I32 => HostStorage::I32(vec![0; n]),
            DType::U8 => HostStorage::U8(vec![0; n]),
        };
        Tensor::from_host(dims, host)
    }

    /// A zero-filled tensor on `device` allocated on the stream of `role` (stream-ordered: usable at once by
    /// work queued on that stream). Work on the refresh stream allocates its outputs here so the pool never
    /// hands it memory the serve stream may still be using.
    pub fn zeros_on(dims: &[usize], dtype: DType, device: &Device, role: crate::StreamRole) -> Result<Tensor> {
        // SAFETY: zeroed memory may be read at once.
        unsafe { Tensor::alloc_on(dims, dtype, device, role, true) }
    }

    /// Like `zeros_on` without the fill: on CUDA the memory holds whatever it held (on the CPU, zeros).
    ///
    /// # Safety
    /// Every element must be written (on the stream of `role`, or after it) before any is read: for a tensor that
    /// a copy fills whole, the zero fill is a memset kernel on the stream for nothing.
    pub unsafe fn uninit_on(dims: &[usize], dtype: DType, device: &Device, role: crate::StreamRole) -> Result<Tensor> {
        // SAFETY: the caller's contract.
        unsafe { Tensor::alloc_on(dims, dtype, device, role, false) }
    }

    /// `zeros_on` (`zeroed`) or `uninit_on`.
    ///
    /// # Safety
    /// Without `zeroed`, as `uninit_on`.
    unsafe fn alloc_on(
        dims: &[usize],
        dtype: DType,
        device: &Device,
        role: crate::StreamRole,
        zeroed: bool,
    ) -> Result<Tensor> {
        use cudarc::driver::{CudaStream, DeviceRepr, DriverError, ValidAsZeroBits};
        let Device::Cuda(b) = device else {
            return Tensor::zeros(dims, dtype, device);
        };
        let s = b.stream_of(role);
        let e = cuda_err(if zeroed { "alloc_zeros" } else { "alloc" });
        // The driver refuses 0-byte allocations: an empty tensor holds one unused element (every launcher
        // returns before touching an empty tensor; `to_host_storage` never reads it).
        let n = numel(dims).max(1);
        fn slice<T: DeviceRepr + ValidAsZeroBits>(
            s: &std::sync::Arc<CudaStream>,
            n: usize,
            zeroed: bool,
        ) -> std::result::Result<CudaSlice<T>, DriverError> {
            if zeroed {
                s.alloc_zeros::<T>(n)
            } else {
                // SAFETY: `alloc_on`'s caller writes every element before reading any.
                unsafe { s.alloc::<T>(n) }
            }
        }
        let storage = match dtype {
            DType::F32 => CudaStorage::F32(slice(s, n, zeroed).map_err(e)?),
            DType::Bf16 => CudaStorage::Bf16(slice(s, n, zeroed).map_err(e)?),
            DType::I32 => CudaStorage::I32(slice(s, n, zeroed).map_err(e)?),
            DType::U8 => CudaStorage::U8(slice(s, n, zeroed).map_err(e)?),
        };
        Ok(Tensor { dims: dims.to_vec(), storage: Storage::Cuda(storage), device: device.clone() })
    }

    pub fn dims(&self) -> &[usize] {
        &self.dims
    }
    /// Number of elements.
    pub fn len(&self) -> usize {
        numel(&self.dims)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn device(&self) -> &Device {
        &self.device
    }
    pub fn storage(&self) -> &Storage {
        &self.storage
    }
    pub fn storage_mut(&mut self) -> &mut Storage {
        &mut self.storage
    }
    pub fn dtype(&self) -> DType {
        match &self.storage {
            Storage::Host(h) => h.dtype(),
            Storage::Cuda(CudaStorage::F32(_)) => DType::F32,
            Storage::Cuda(CudaStorage::Bf16(_)) => DType::Bf16,
            Storage::Cuda(CudaStorage::I32(_)) => DType::I32,
            Storage::Cuda(CudaStorage::U8(_)) => DType::U8,
        }
    }

    /// Same data, new shape with the same number of elements.
    pub fn reshape(mut self, dims: &[usize]) -> Result<Tensor> {
        if numel(dims) != self.len() {
            return Err(KernelError::Shape {
                op: "Tensor::reshape",
                arg: "dims",
                expected: format!("{} elements", self.len()),
                found: fmt_shape(dims),
            });
        }
        self.dims = dims.to_vec();
        Ok(self)
    }

    /// Copies this tensor to `device` (host → GPU, GPU → host, or a clone on the same side).
    pub fn to_device(&self, device: &Device) -> Result<Tensor> {
        if self.is_empty() && device.is_cuda() {
            return Tensor::zeros(&self.dims, self.dtype(), device);
        }
        match device {
            Device::Cpu => Tensor::from_host(&self.dims, self.to_host_storage()?),
            Device::Cuda(b) => {
                let s = &b.stream;
                let e = cuda_err("clone_htod");
                // A host tensor uploads from its own storage (the checkpoint loader's path: a host copy first
                // was one more pass over every weight, ≈ 15 GB for OFT-7B); a device one goes through the host.
                let copied;
                let host = match &self.storage {
                    Storage::Host(h) => h,
                    Storage::Cuda(_) => {
                        copied = self.to_host_storage()?;
                        &copied
                    }
                };
                let storage = match host {
                    HostStorage::F32(v) => CudaStorage::F32(s.clone_htod(v).map_err(e)?),
                    HostStorage::Bf16(v) => CudaStorage::Bf16(s.clone_htod(v).map_err(e)?),
                    HostStorage::I32(v) => CudaStorage::I32(s.clone_htod(v).map_err(e)?),
                    HostStorage::U8(v) => CudaStorage::U8(s.clone_htod(v).map_err(e)?),
                };
                Ok(Tensor { dims: self.dims.clone(), storage: Storage::Cuda(storage), device: device.clone() })
            }
        }
    }

    /// A host copy of the data (waits for the device).
    pub fn to_host_storage(&self) -> Result<HostStorage> {
        match &self.storage {
            Storage::Host(h) => Ok(h.clone()),
            Storage::Cuda(_) if self.is_empty() => Ok(match self.dtype() {
                DType::F32 => HostStorage::F32(Vec::new()),
                DType::Bf16 => HostStorage::Bf16(Vec::new()),
                DType::I32 => HostStorage::I32(Vec::new()),
                DType::U8 => HostStorage::U8(Vec::new()),
            }),
            Storage::Cuda(c) => {
                let b = self.device.cuda_backend("to_host")?;
                let s = &b.stream;
                let e = cuda_err("clone_dtoh");
                Ok(match c {
                    CudaStorage::F32(d) => HostStorage::F32(s.clone_dtoh(d).map_err(e)?),
                    CudaStorage::Bf16(d) => HostStorage::Bf16(s.clone_dtoh(d).map_err(e)?),
                    CudaStorage::I32(d) => HostStorage::I32(s.clone_dtoh(d).map_err(e)?),
                    CudaStorage::U8(d) => HostStorage::U8(s.clone_dtoh(d).map_err(e)?),
                })
            }
        }
    }

    /// The bytes of a u8 tensor on the host (copied back from a device; waits for it).
    pub fn to_vec_u8(&self) -> Result<Vec<u8>> {
        match self.to_host_storage()? {
            HostStorage::U8(v) => Ok(v),
            other => Err(KernelError::DType { op: "to_vec_u8", arg: "tensor", expected: "u8", found: other.dtype() }),
        }
    }

    /// The values as f32 on the host, converting bf16/i32/u8 (for comparisons and printing).
    pub fn to_vec_f32(&self) -> Result<Vec<f32>> {
        Ok(match self.to_host_storage()? {
            HostStorage::F32(v) => v,
            HostStorage::Bf16(v) => v.iter().map(|x| x.to_f32()).collect(),
            HostStorage::I32(v) => v.iter().map(|&x| x as f32).collect(),
            HostStorage::U8(v) => v.iter().map(|&x| x as f32).collect(),
        })
    }

    /// Converts the element type (host tensors only; f32 ⇄ bf16 rounds to nearest even).
    pub fn to_dtype(&self, dtype: DType) -> Result<Tensor> {
        if self.dtype() == dtype {
            return self.to_device(&self.device.clone());
        }
        let host = self.to_host_storage()?;
        let out = match (host, dtype) {
            (HostStorage::F32(v), DType::Bf16) => HostStorage::Bf16(v.iter().map(|&x| bf16::from_f32(x)).collect()),
            (HostStorage::Bf16(v), DType::F32) => HostStorage::F32(v.iter().map(|x| x.to_f32()).collect()),
            (HostStorage::I32(v), DType::F32) => HostStorage::F32(v.iter().map(|&x| x as f32).collect()),
            (HostStorage::U8(v), DType::F32) => HostStorage::F32(v.iter().map(|&x| x as f32).collect()),
            (h, d) => {
                return Err(KernelError::Invalid {
                    op: "Tensor::to_dtype",
                    what: format!("no conversion from {} to {d}", h.dtype()),
                })
            }
        };
        Tensor::from_host(&self.dims, out)?.to_device(&self.device.clone())
    }

    // ---- typed host views; each fails with a DType or Unsupported error naming `op`/`arg` ----

    pub fn host(&self, op: &'static str) -> Result<&HostStorage> {
        match &self.storage {
            Storage::Host(h) => Ok(h),
            Storage::Cuda(_) => Err(KernelError::Unsupported { op, device: self.device.name() }),
        }
    }
    pub fn host_mut(&mut self, op: &'static str) -> Result<&mut HostStorage> {
        let name = self.device.name();
        match &mut self.storage {
            Storage::Host(h) => Ok(h),
            Storage::Cuda(_) => Err(KernelError::Unsupported { op, device: name }),
        }
    }
    pub fn f32s(&self, op: &'static str, arg: &'static str) -> Result<&[f32]> {
        match self.host(op)? {
            HostStorage::F32(v) => Ok(v),
            h => Err(KernelError::DType { op, arg, expected: "f32", found: h.dtype() }),
        }
    }
    pub fn f32s_mut(&mut self, op: &'static str, arg: &'static str) -> Result<&mut [f32]> {
        match self.host_mut(op)? {
            HostStorage::F32(v) => Ok(v),
            h => Err(KernelError::DType { op, arg, expected: "f32", found: h.dtype() }),
        }
    }
    pub fn i32s(&self, op: &'static str, arg: &'static str) -> Result<&[i32]> {
        match self.host(op)? {
            HostStorage::I32(v) => Ok(v),
            h => Err(KernelError::DType { op, arg, expected: "i32", found: h.dtype() }),
        }
    }
    pub fn u8s(&self, op: &'static str, arg: &'static str) -> Result<&[u8]> {
        match self.host(op)? {
            HostStorage::U8(v) => Ok(v),
            h => Err(KernelError::DType { op, arg, expected: "u8", found: h.dtype() }),
        }
    }

    /// Checks this tensor's shape; `want` uses `usize::MAX` for "any".
    pub fn expect_dims(&self, op: &'static str, arg: &'static str, want: &[usize]) -> Result<()> {
        let ok = want.len() == self.dims.len() && want.iter().zip(&self.dims).all(|(&w, &d)| w == usize::MAX || w == d);
        if ok {
            Ok(())
        } else {
            let expected = want
                .iter()
                .map(|&w| if w == usize::MAX { "_".to_string() } else { w.to_string() })
                .collect::<Vec<_>>()
                .join(", ");
            Err(KernelError::Shape { op, arg, expected: format!("[{expected}]"), found: fmt_shape(&self.dims) })
        }
    }

    /// Checks a 2-D shape and returns (rows, cols).
    pub fn dims2(&self, op: &'static str, arg: &'static str) -> Result<(usize, usize)> {
        match self.dims[..] {
            [r, c] => Ok((r, c)),
            _ => Err(KernelError::Shape { op, arg, expected: "[rows, cols]".into(), found: fmt_shape(&self.dims) }),
        }
    }
}

/// Marker for "any size" in `expect_dims`.
pub const ANY: usize = usize::MAX;
