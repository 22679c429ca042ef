//! TMA tensor maps over bf16 tensors in the 128-byte swizzle (the TMA kernels: `acc_gemm`, `attention_flash_tma`,
//! `attention_flash_tmav`): `cuTensorMapEncodeTiled` with zeros outside the tensor.

use std::ffi::c_void;
use std::mem::MaybeUninit;

use cudarc::driver::sys;

use crate::error::{KernelError, Result};

/// An R-dimensional map over bf16 at `ptr`: `dims` innermost first, `strides` the byte strides of dims 1.. (R − 1 of
/// them, multiples of 16), boxes of `boxd` elements (boxd[0] · 2 ≤ 128 bytes, the swizzle span), zeros outside.
pub(crate) fn encode_bf16<const R: usize>(
    ptr: u64,
    dims: [u64; R],
    strides: &[u64],
    boxd: [u32; R],
    during: &'static str,
) -> Result<sys::CUtensorMap> {
    if strides.len() + 1 != R {
        return Err(KernelError::Invalid { op: during, what: format!("{} strides for rank {R}", strides.len()) });
    }
    let mut m = MaybeUninit::<sys::CUtensorMap>::zeroed();
    let elem = [1u32; R];
    // SAFETY: dims, boxd and elem have the rank's length and strides one less (checked); the call writes the map and
    // reads nothing through `ptr` (an address the kernel will read, 16-byte aligned by the callers' checks:
    // `AccGemm::check`, `FlashRaw::validate`). A bad size or stride is the call's error, not undefined behaviour.
    let r = unsafe {
        sys::cuTensorMapEncodeTiled(
            m.as_mut_ptr(),
            sys::CUtensorMapDataType::CU_TENSOR_MAP_DATA_TYPE_BFLOAT16,
            R as u32,
            ptr as *mut c_void,
            dims.as_ptr(),
            strides.as_ptr(),
            boxd.as_ptr(),
            elem.as_ptr(),
            sys::CUtensorMapInterleave::CU_TENSOR_MAP_INTERLEAVE_NONE,
            sys::CUtensorMapSwizzle::CU_TENSOR_MAP_SWIZZLE_128B,
            sys::CUtensorMapL2promotion::CU_TENSOR_MAP_L2_PROMOTION_L2_256B,
            sys::CUtensorMapFloatOOBfill::CU_TENSOR_MAP_FLOAT_OOB_FILL_NONE,
        )
    };
    if r != sys::CUresult::CUDA_SUCCESS {
        return Err(KernelError::Cuda { during, message: format!("{r:?}") });
    }
    // SAFETY: the call succeeded, so it wrote the whole map (it was zeroed before in any case).
    Ok(unsafe { m.assume_init() })
}

/// A 2-D map over a row-major bf16 matrix of `rows` × `cols` at `ptr` whose rows are `ld` elements apart (ld ≥ cols,
/// a multiple of 8): boxes of 64 columns (128 bytes, the swizzle span) × `box_rows` rows.
pub(crate) fn tensor_map_2d(ptr: u64, rows: usize, cols: usize, ld: usize, box_rows: u32) -> Result<sys::CUtensorMap> {
    encode_bf16(ptr, [cols as u64, rows as u64], &[(ld * 2) as u64], [64, box_rows], "cuTensorMapEncodeTiled")
}
