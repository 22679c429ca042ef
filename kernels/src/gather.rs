//! Row gather/scatter by an index list (deletion compaction, splicing kept rows back) and embedding lookup.
//!   gather_rows(x (n, c), idx (m) i32) -> (m, c):  out[j] = x[idx[j]]
//!   scatter_rows(dst (n, c), src (m, c), idx (m)):  dst[idx[j]] = src[j]
//!   embedding(table (vocab, c) f32|bf16, ids (m) i32) -> (m, c) f32

use crate::error::{KernelError, Result};
use crate::tensor::{HostStorage, Tensor};

fn check(op: &'static str, arg: &'static str, idx: &[i32], len: usize) -> Result<()> {
    match idx.iter().find(|&&i| i < 0 || i as usize >= len) {
        Some(&i) => Err(KernelError::Index { op, arg, index: i as i64, len }),
        None => Ok(()),
    }
}

pub fn gather_rows(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    if x.device().is_cuda() {
        return crate::cuda::ops::gather_rows(x, idx);
    }
    const OP: &str = "gather_rows";
    let (n, c) = x.dims2(OP, "x")?;
    let ids = idx.i32s(OP, "idx")?;
    check(OP, "idx", ids, n)?;
    let xs = x.f32s(OP, "x")?;
    let mut out = Vec::with_capacity(ids.len() * c);
    for &i in ids {
        out.extend_from_slice(&xs[i as usize * c..(i as usize + 1) * c]);
    }
    Tensor::from_f32(&[ids.len(), c], out)
}

pub fn scatter_rows(dst: &mut Tensor, src: &Tensor, idx: &Tensor) -> Result<()> {
    if dst.device().is_cuda() {
        return crate::cuda::ops::scatter_rows(dst, src, idx);
    }
    const OP: &str = "scatter_rows";
    let (n, c) = dst.dims2(OP, "dst")?;
    let ids = idx.i32s(OP, "idx")?.to_vec();
    src.expect_dims(OP, "src", &[ids.len(), c])?;
    check(OP, "idx", &ids, n)?;
    let s = src.f32s(OP, "src")?.to_vec();
    let d = dst.f32s_mut(OP, "dst")?;
    for (j, &i) in ids.iter().enumerate() {
        d[i as usize * c..(i as usize + 1) * c].copy_from_slice(&s[j * c..(j + 1) * c]);
    }
    Ok(())
}

pub fn embedding(table: &Tensor, ids: &Tensor) -> Result<Tensor> {
    if table.device().is_cuda() {
        return crate::cuda::ops::embedding(table, ids);
    }
    const OP: &str = "embedding";
    let (vocab, c) = table.dims2(OP, "table")?;
    let ids = ids.i32s(OP, "ids")?;
    check(OP, "ids", ids, vocab)?;
    let mut out = Vec::with_capacity(ids.len() * c);
    match table.host(OP)? {
        HostStorage::F32(t) => {
            for &i in ids {
                out.extend_from_slice(&t[i as usize * c..(i as usize + 1) * c]);
            }
        }
        HostStorage::Bf16(t) => {
            for &i in ids {
                out.extend(t[i as usize * c..(i as usize + 1) * c].iter().map(|v| v.to_f32()));
            }
        }
        h => return Err(KernelError::DType { op: OP, arg: "table", expected: "f32 or bf16", found: h.dtype() }),
    }
    Tensor::from_f32(&[ids.len(), c], out)
}
