//! The KV base (DESIGN §4, §6): post-RoPE keys and values of the skippable span S at every decoder layer.
//! A reuse serve splices them in as attention columns for the skipped positions. Written by a dense pass
//! (the refresh, or a dense serve); under `--kv accumulated` each sparse serve also writes the rows it
//! computed back into it in place.
//!
//! Shapes: per layer K and V (|S|, Hkv·d) f32 on the CPU, the activation dtype on CUDA (the tensors live
//! where the forward that produced them ran). Row i stands for position `span.first + i`.
//! Memory: layers × |S| × 2 × Hkv·d × 4 B on the CPU (OFT-7B primary: 32 × 256 × 2 × 4096 × 4 = 268 MB;
//! bf16 on the GPU halves it).

use cleangate_kernels::gather::scatter_rows;
use cleangate_kernels::{KernelError, Tensor};

use crate::skip::SkipSpan;

/// K/V of one layer for all of S.
pub struct LayerKv {
    pub k: Tensor, // (|S|, Hkv·d)
    pub v: Tensor, // (|S|, Hkv·d)
}

/// K/V rows a forward computed for some positions of S at one layer.
pub struct KvRows {
    pub layer: usize,
    pub s_idx: Tensor, // (m) i32 on the host: indices into S (built there; `apply` uploads them)
    pub k: Tensor,     // (m, Hkv·d)
    pub v: Tensor,     // (m, Hkv·d)
}

pub struct KvBase {
    pub span: SkipSpan,
    /// Written only by `from_rows` and `apply`, which give the base a new `contents_id`.
    pub layers: Vec<LayerKv>,
    /// The chunk whose frame produced this base (the version a response reports).
    pub version: u64,
    /// Unique in the process for these contents (a new base, or `apply`): what the CUDA decoder's staging
    /// buffer remembers holding (`gpu_llm`), where a version alone repeats across sessions.
    contents_id: u64,
}

/// The next `KvBase::contents_id`.
fn next_contents_id() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

impl KvBase {
    /// Builds a complete base from the rows of a forward that computed every position of S at every layer.
    /// Returns `None` if some layer did not cover all of S (a sparse forward).
    pub fn from_rows(span: SkipSpan, rows: Vec<KvRows>, layers: usize, version: u64) -> Option<KvBase> {
        let mut out: Vec<Option<LayerKv>> = (0..layers).map(|_| None).collect();
        for r in rows {
            let idx = match r.s_idx.to_host_storage().ok()? {
                cleangate_kernels::HostStorage::I32(v) => v,
                _ => return None,
            };
            let full = idx.len() == span.len && idx.iter().enumerate().all(|(i, &s)| s as usize == i);
            if !full || r.layer >= layers {
                return None;
            }
            out[r.layer] = Some(LayerKv { k: r.k, v: r.v });
        }
        let layers: Option<Vec<LayerKv>> = out.into_iter().collect();
        Some(KvBase { span, layers: layers?, version, contents_id: next_contents_id() })
    }

    /// Unique in the process for this base's current contents.
    pub fn contents_id(&self) -> u64 {
        self.contents_id
    }

    /// Gives the base new contents as far as the CUDA decoder's staging buffer can tell (a new `contents_id`, the
    /// same values), so the next reuse serve copies it in again. What a refresh's swap-in costs a serve, for a
    /// benchmark whose products never change (`oft_serve_gpu --sweep --restage`).
    pub fn renew(&mut self) {
        self.contents_id = next_contents_id();
    }

    /// Writes computed rows into the base in place (`--kv accumulated`).
    pub fn apply(&mut self, rows: &[KvRows]) -> Result<(), KernelError> {
        // New contents from the first write on (also when a later row fails: some were written).
        self.contents_id = next_contents_id();
        for r in rows {
            let Some(l) = self.layers.get_mut(r.layer) else {
                return Err(KernelError::Invalid {
                    op: "kv_base.apply",
                    what: format!("layer {} out of range", r.layer),
                });
            };
            let idx = r.s_idx.to_device(l.k.device())?;
            scatter_rows(&mut l.k, &r.k, &idx)?;
            scatter_rows(&mut l.v, &r.v, &idx)?;
        }
        Ok(())
    }

    /// Bytes held (K and V of every layer).
    pub fn bytes(&self) -> usize {
        self.layers.iter().map(|l| (l.k.len() + l.v.len()) * l.k.dtype().size_bytes()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::{KvBase, KvRows};
    use crate::skip::SkipSpan;
    use cleangate_kernels::Tensor;

    fn base() -> KvBase {
        let span = SkipSpan { first: 1, len: 2 };
        let rows = (0..2)
            .map(|layer| KvRows {
                layer,
                s_idx: Tensor::from_i32(&[2], vec![0, 1]).unwrap(),
                k: Tensor::from_f32(&[2, 4], vec![layer as f32; 8]).unwrap(),
                v: Tensor::from_f32(&[2, 4], vec![-(layer as f32); 8]).unwrap(),
            })
            .collect();
        KvBase::from_rows(span, rows, 2, 7).expect("every layer covers S")
    }

    /// `renew` says "new contents" to the staging buffer (a new id, unique against other bases) and changes
    /// nothing else: the values, the version and the span stay.
    #[test]
    fn renew_gives_new_contents_and_keeps_the_values() {
        let (mut a, b) = (base(), base());
        let before = a.contents_id();
        assert_ne!(before, b.contents_id());
        a.renew();
        assert_ne!(a.contents_id(), before);
        assert_ne!(a.contents_id(), b.contents_id());
        assert_eq!((a.version, a.span.first, a.span.len, a.bytes()), (7, 1, 2, b.bytes()));
        for (l, lk) in a.layers.iter().enumerate() {
            assert_eq!(lk.k.to_vec_f32().unwrap(), vec![l as f32; 8]);
            assert_eq!(lk.v.to_vec_f32().unwrap(), vec![-(l as f32); 8]);
        }
    }
}
