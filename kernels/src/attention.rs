//! Multi-head attention with two key/value sources and an optional attention-mass probe.
//!
//! Shapes (d = head_dim, H = heads, Hkv = kv_heads, H % Hkv == 0):
//!   q        (nq, H·d)    post-RoPE queries of the rows being computed (a subset of positions)
//!   q_pos    (nq) i32     their sequence positions
//!   k, v     (nf, Hkv·d)  fresh keys/values (post-RoPE keys) at positions kv_pos (nf) i32
//!   base     optional KV base: k, v (nb_total, Hkv·d), `rows` (nb) i32 indices into the base buffer and
//!            `pos` (nb) i32 the sequence positions those rows stand for. This is the splice of DESIGN §4:
//!            a reuse serve attends over fresh K/V at Keep positions and the base's K/V at Skip positions.
//!   out      (nq, H·d)
//! The columns a query attends to are the fresh rows followed by the selected base rows. Bidirectional:
//! every column; causal: the columns whose position ≤ the query's position. Scale 1/√d, softmax in f32.
//! A query with no visible column gets a zero output. Non-finite inputs propagate: a NaN score makes that
//! (row, head) NaN, as PyTorch's softmax does; masking never hides it.
//!
//! The probe returns, for chosen query rows (indices into q) and chosen key positions, the softmax
//! probability averaged over heads: (n_rows, n_cols) f32. A key position with no column (a deleted token)
//! gets 0; a query row listed twice gets two identical probe rows. This is the raw material of the gate
//! signals (DESIGN §5).

use std::collections::HashMap;

use rayon::prelude::*;

use crate::error::{fmt_shape, KernelError, Result};
use crate::tensor::Tensor;

/// The KV base supplying extra columns.
pub struct KvBase<'a> {
    pub k: &'a Tensor,
    pub v: &'a Tensor,
    pub rows: &'a Tensor,
    pub pos: &'a Tensor,
}

/// Which attention probabilities to return.
pub struct AttnProbe<'a> {
    /// (n_rows) i32: indices into the query rows.
    pub query_rows: &'a Tensor,
    /// (n_cols) i32: sequence positions of the keys.
    pub key_pos: &'a Tensor,
}

pub struct AttnArgs<'a> {
    pub q: &'a Tensor,
    pub q_pos: &'a Tensor,
    pub k: &'a Tensor,
    pub v: &'a Tensor,
    pub kv_pos: &'a Tensor,
    pub base: Option<KvBase<'a>>,
    pub heads: usize,
    pub kv_heads: usize,
    pub causal: bool,
    pub probe: Option<AttnProbe<'a>>,
}

pub struct AttnOut {
    /// (nq, H·d)
    pub out: Tensor,
    /// (n_rows, n_cols) head-averaged probabilities, when a probe was asked for.
    pub probe: Option<Tensor>,
}

const OP: &str = "attention";

fn check_index(arg: &'static str, idx: &[i32], len: usize) -> Result<()> {
    for &i in idx {
        if i < 0 || i as usize >= len {
            return Err(KernelError::Index { op: OP, arg, index: i as i64, len });
        }
    }
    Ok(())
}

/// The shapes every attention implementation needs, checked once for all of them (CPU and CUDA).
pub(crate) struct AttnDims {
    pub nq: usize,
    pub nf: usize,
    pub qc: usize,
    pub kc: usize,
    pub d: usize,
}

/// Checks q/k/v/positions against heads and kv_heads; the errors name the argument and both shapes.
pub(crate) fn check_dims(a: &AttnArgs<'_>) -> Result<AttnDims> {
    let (nq, qc) = a.q.dims2(OP, "q")?;
    let (nf, kc) = a.k.dims2(OP, "k")?;
    if a.heads == 0 || a.kv_heads == 0 || !a.heads.is_multiple_of(a.kv_heads) || qc == 0 || qc % a.heads != 0 {
        return Err(KernelError::Invalid {
            op: OP,
            what: format!("q has {qc} columns; heads {} and kv_heads {} do not fit", a.heads, a.kv_heads),
        });
    }
    let d = qc / a.heads;
    if kc != a.kv_heads * d {
        return Err(KernelError::Shape {
            op: OP,
            arg: "k",
            expected: format!("[_, {}]", a.kv_heads * d),
            found: fmt_shape(a.k.dims()),
        });
    }
    a.v.expect_dims(OP, "v", &[nf, kc])?;
    a.q_pos.expect_dims(OP, "q_pos", &[nq])?;
    a.kv_pos.expect_dims(OP, "kv_pos", &[nf])?;
    Ok(AttnDims { nq, nf, qc, kc, d })
}

pub fn attention(a: &AttnArgs<'_>) -> Result<AttnOut> {
    if a.q.device().is_cuda() {
        return crate::cuda::attention::attention(a);
    }
    let AttnDims { nq, nf, qc, kc, d } = check_dims(a)?;
    let q = a.q.f32s(OP, "q")?;
    let k = a.k.f32s(OP, "k")?;
    let v = a.v.f32s(OP, "v")?;
    let q_pos = a.q_pos.i32s(OP, "q_pos")?;

    // Columns: (key row slice, value row slice, position).
    let mut col_k: Vec<&[f32]> = Vec::with_capacity(nf);
    let mut col_v: Vec<&[f32]> = Vec::with_capacity(nf);
    let mut col_pos: Vec<i32> = a.kv_pos.i32s(OP, "kv_pos")?.to_vec();
    for j in 0..nf {
        col_k.push(&k[j * kc..(j + 1) * kc]);
        col_v.push(&v[j * kc..(j + 1) * kc]);
    }
    if let Some(b) = &a.base {
        let (nb_total, bc) = b.k.dims2(OP, "base.k")?;
        if bc != kc {
            return Err(KernelError::Shape {
                op: OP,
                arg: "base.k",
                expected: format!("[_, {kc}]"),
                found: fmt_shape(b.k.dims()),
            });
        }
        b.v.expect_dims(OP, "base.v", &[nb_total, kc])?;
        let rows = b.rows.i32s(OP, "base.rows")?;
        b.pos.expect_dims(OP, "base.pos", &[rows.len()])?;
        check_index("base.rows", rows, nb_total)?;
        let (bk, bv) = (b.k.f32s(OP, "base.k")?, b.v.f32s(OP, "base.v")?);
        for (&r, &p) in rows.iter().zip(b.pos.i32s(OP, "base.pos")?) {
            let r = r as usize;
            col_k.push(&bk[r * kc..(r + 1) * kc]);
            col_v.push(&bv[r * kc..(r + 1) * kc]);
            col_pos.push(p);
        }
    }
    let ncols = col_pos.len();

    // Probe bookkeeping: which query rows are probed, and which column each probed position maps to.
    // `probed[i]`: query row i appears in probe.query_rows (possibly more than once).
    let (probed, probe_list, probe_cols) = match &a.probe {
        Some(p) => {
            let rows = p.query_rows.i32s(OP, "probe.query_rows")?;
            check_index("probe.query_rows", rows, nq)?;
            let mut probed = vec![false; nq];
            for &r in rows {
                probed[r as usize] = true;
            }
            let mut first: HashMap<i32, usize> = HashMap::new();
            for (c, &p) in col_pos.iter().enumerate() {
                first.entry(p).or_insert(c);
            }
            let cols: Vec<Option<usize>> =
                p.key_pos.i32s(OP, "probe.key_pos")?.iter().map(|p| first.get(p).copied()).collect();
            (probed, rows.iter().map(|&r| r as usize).collect::<Vec<_>>(), cols)
        }
        None => (vec![false; nq], Vec::new(), Vec::new()),
    };
    let n_pr = probe_list.len();
    let n_pc = probe_cols.len();

    let scale = 1.0 / (d as f32).sqrt();
    let group = a.heads / a.kv_heads;
    // Per query row: output row and (if probed) its head-averaged probe row.
    let rows: Vec<(Vec<f32>, Option<Vec<f32>>)> = (0..nq)
        .into_par_iter()
        .map(|i| {
            let mut out = vec![0.0f32; qc];
            let mut probe = probed[i].then(|| vec![0.0f32; n_pc]);
            let mut s = vec![0.0f32; ncols];
            // Visibility is kept apart from the scores, so a genuine −inf or NaN score is not mistaken for a
            // masked column: non-finite inputs propagate (NaN out) instead of turning into a zero row.
            let vis: Vec<bool> = col_pos.iter().map(|&p| !(a.causal && p > q_pos[i])).collect();
            if !vis.iter().any(|&v| v) {
                return (out, probe); // nothing visible: zero output, zero probe
            }
            for h in 0..a.heads {
                let kh = h / group;
                let qh = &q[i * qc + h * d..i * qc + (h + 1) * d];
                let mut m = f32::NEG_INFINITY;
                for c in 0..ncols {
                    if !vis[c] {
                        continue;
                    }
                    let kr = &col_k[c][kh * d..(kh + 1) * d];
                    let dot = crate::matmul::dot_f32(qh, kr);
                    s[c] = dot * scale;
                    if !m.is_nan() && (s[c].is_nan() || s[c] > m) {
                        m = s[c]; // NaN-propagating max
                    }
                }
                let mut z = 0.0f32;
                for (x, &vc) in s.iter_mut().zip(&vis) {
                    *x = if vc { (*x - m).exp() } else { 0.0 };
                    z += *x;
                }
                let o = &mut out[h * d..(h + 1) * d];
                for c in 0..ncols {
                    let p = s[c] / z;
                    s[c] = p;
                    if p != 0.0 {
                        let vr = &col_v[c][kh * d..(kh + 1) * d];
                        for (oo, vv) in o.iter_mut().zip(vr) {
                            *oo += p * vv;
                        }
                    }
                }
                if let Some(pr) = probe.as_mut() {
                    for (j, col) in probe_cols.iter().enumerate() {
                        if let Some(c) = col {
                            pr[j] += s[*c] / a.heads as f32;
                        }
                    }
                }
            }
            (out, probe)
        })
        .collect();

    let mut out = Vec::with_capacity(nq * qc);
    let mut probe = vec![0.0f32; n_pr * n_pc];
    for (o, _) in &rows {
        out.extend_from_slice(o);
    }
    for (r, &qi) in probe_list.iter().enumerate() {
        if let Some(p) = &rows[qi].1 {
            probe[r * n_pc..(r + 1) * n_pc].copy_from_slice(p);
        }
    }
    Ok(AttnOut {
        out: Tensor::from_f32(&[nq, qc], out)?,
        probe: if a.probe.is_some() { Some(Tensor::from_f32(&[n_pr, n_pc], probe)?) } else { None },
    })
}
