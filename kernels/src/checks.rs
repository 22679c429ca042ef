//! One seeded check per op: build inputs on the host, move them to the device, run the op, bring the result
//! back and compare it with the independent re-derivation in `reference.rs` under a per-device tolerance.
//! The unit tests (case ii of each op) and `cleangate selftest` both run these, so there is one copy.

use half::bf16;

use crate::activation::{add_inplace, gelu_inplace, layerscale_inplace, relu_inplace, swiglu};
use crate::attention::{attention, AttnArgs, AttnProbe, KvBase};
use crate::device::Device;
use crate::error::Result;
use crate::gather::{embedding, gather_rows, scatter_rows};
use crate::image::{center_crop_tf, normalize_u8, resize_u8};
use crate::matmul::matmul;
use crate::norm::{layernorm, rmsnorm};
use crate::patch::patch_embed;
use crate::reference::{self, AttnCase};
use crate::rope::rope_inplace;
use crate::tensor::Tensor;
use crate::testutil::{compare, f32s, Comparison, DevTol, Rng, Tol};
use crate::topk::topk;

/// A named seeded check.
pub struct Check {
    pub name: &'static str,
    pub run: fn(&Device) -> Result<Comparison>,
}

/// Every op's check, in the order `cleangate selftest` prints them.
pub const ALL: &[Check] = &[
    Check { name: "matmul f32 + bias", run: matmul_f32 },
    Check { name: "matmul bf16 weights", run: matmul_bf16 },
    Check { name: "layernorm", run: layernorm_check },
    Check { name: "rmsnorm", run: rmsnorm_check },
    Check { name: "gelu (erf)", run: gelu },
    Check { name: "relu", run: relu },
    Check { name: "swiglu", run: swiglu_check },
    Check { name: "add", run: add },
    Check { name: "layerscale", run: layerscale },
    Check { name: "rope", run: rope },
    Check { name: "attention splice + probe", run: attention_splice },
    Check { name: "attention causal gqa", run: attention_causal },
    Check { name: "gather_rows", run: gather },
    Check { name: "scatter_rows", run: scatter },
    Check { name: "embedding bf16", run: embedding_check },
    Check { name: "patch_embed", run: patch },
    Check { name: "resize_u8", run: resize },
    Check { name: "normalize_u8", run: normalize },
    Check { name: "center_crop_tf", run: center_crop },
    Check { name: "topk", run: topk_check },
];

const F32_TOL: DevTol = DevTol::new(Tol::new(1e-5, 1e-5), Tol::new(2e-3, 2e-3));
const ELEM_TOL: DevTol = DevTol::new(Tol::new(1e-6, 1e-6), Tol::new(1e-5, 1e-5));
const EXACT: DevTol = DevTol::new(Tol::EXACT, Tol::EXACT);
/// Pillow's two-pass fixed-point result vs the f64 2-D filter; the f32 crop vs the f64 one: ±1 level.
const U8_TOL: DevTol = DevTol::new(Tol::new(1.0, 0.0), Tol::new(1.0, 0.0));

fn f32t(dims: &[usize], v: Vec<f32>, dev: &Device) -> Result<Tensor> {
    Tensor::from_f32(dims, v)?.to_device(dev)
}
fn i32t(v: &[i32], dev: &Device) -> Result<Tensor> {
    Tensor::from_i32(&[v.len()], v.to_vec())?.to_device(dev)
}
fn cmp(got: &Tensor, want: &[f64], tol: DevTol, dev: &Device) -> Result<Comparison> {
    Ok(compare(&got.to_vec_f32()?, &f32s(want), tol.for_device(dev)))
}

/// x (t, k), w (n, k), bias (n) with odd sizes so the 8-wide dot has a tail.
fn matmul_inputs(seed: u64) -> (usize, usize, usize, Vec<f32>, Vec<f32>, Vec<f32>) {
    let (t, k, n) = (5, 67, 9);
    let mut r = Rng::new(seed);
    (t, k, n, r.vec_normal(t * k, 1.0), r.vec_normal(n * k, 0.2), r.vec_normal(n, 1.0))
}

pub fn matmul_f32(dev: &Device) -> Result<Comparison> {
    let (t, k, n, x, w, b) = matmul_inputs(11);
    let y =
        matmul(&f32t(&[t, k], x.clone(), dev)?, &f32t(&[n, k], w.clone(), dev)?, Some(&f32t(&[n], b.clone(), dev)?))?;
    cmp(&y, &reference::matmul(&x, &w, Some(&b), t, k, n), F32_TOL, dev)
}

pub fn matmul_bf16(dev: &Device) -> Result<Comparison> {
    let (t, k, n, x, w, _) = matmul_inputs(12);
    let wb: Vec<bf16> = w.iter().map(|&v| bf16::from_f32(v)).collect();
    let w_rounded: Vec<f32> = wb.iter().map(|v| v.to_f32()).collect();
    let y = matmul(&f32t(&[t, k], x.clone(), dev)?, &Tensor::from_bf16(&[n, k], wb)?.to_device(dev)?, None)?;
    cmp(&y, &reference::matmul(&x, &w_rounded, None, t, k, n), F32_TOL, dev)
}

pub fn layernorm_check(dev: &Device) -> Result<Comparison> {
    let (rows, cols) = (6, 37);
    let mut r = Rng::new(13);
    let x: Vec<f32> = r.vec_normal(rows * cols, 3.0).iter().map(|v| v + 2.0).collect();
    let (w, b) = (r.vec_normal(cols, 1.0), r.vec_normal(cols, 1.0));
    let y = layernorm(
        &f32t(&[rows, cols], x.clone(), dev)?,
        &f32t(&[cols], w.clone(), dev)?,
        &f32t(&[cols], b.clone(), dev)?,
        1e-5,
    )?;
    cmp(&y, &reference::layernorm(&x, &w, &b, cols, 1e-5), F32_TOL, dev)
}

pub fn rmsnorm_check(dev: &Device) -> Result<Comparison> {
    let (rows, cols) = (6, 37);
    let mut r = Rng::new(14);
    let (x, w) = (r.vec_normal(rows * cols, 2.0), r.vec_normal(cols, 1.0));
    let y = rmsnorm(&f32t(&[rows, cols], x.clone(), dev)?, &f32t(&[cols], w.clone(), dev)?, 1e-6)?;
    cmp(&y, &reference::rmsnorm(&x, &w, cols, 1e-6), F32_TOL, dev)
}

fn unary(dev: &Device, seed: u64, op: fn(&mut Tensor) -> Result<()>, f: fn(f32) -> f64) -> Result<Comparison> {
    let x = Rng::new(seed).vec_uniform(3 * 101, -6.0, 6.0);
    let mut t = f32t(&[3, 101], x.clone(), dev)?;
    op(&mut t)?;
    cmp(&t, &x.iter().map(|&v| f(v)).collect::<Vec<_>>(), ELEM_TOL, dev)
}

pub fn gelu(dev: &Device) -> Result<Comparison> {
    unary(dev, 15, gelu_inplace, reference::gelu)
}

pub fn relu(dev: &Device) -> Result<Comparison> {
    unary(dev, 16, relu_inplace, reference::relu)
}

pub fn swiglu_check(dev: &Device) -> Result<Comparison> {
    let mut r = Rng::new(17);
    let (g, u) = (r.vec_uniform(4 * 33, -8.0, 8.0), r.vec_normal(4 * 33, 1.0));
    let y = swiglu(&f32t(&[4, 33], g.clone(), dev)?, &f32t(&[4, 33], u.clone(), dev)?)?;
    cmp(&y, &g.iter().zip(&u).map(|(&a, &b)| reference::swiglu(a, b)).collect::<Vec<_>>(), ELEM_TOL, dev)
}

pub fn add(dev: &Device) -> Result<Comparison> {
    let mut r = Rng::new(18);
    let (a, b) = (r.vec_normal(7 * 9, 1.0), r.vec_normal(7 * 9, 1.0));
    let mut x = f32t(&[7, 9], a.clone(), dev)?;
    add_inplace(&mut x, &f32t(&[7, 9], b.clone(), dev)?)?;
    cmp(&x, &a.iter().zip(&b).map(|(&p, &q)| p as f64 + q as f64).collect::<Vec<_>>(), ELEM_TOL, dev)
}

pub fn layerscale(dev: &Device) -> Result<Comparison> {
    let mut r = Rng::new(19);
    let (a, g) = (r.vec_normal(7 * 9, 1.0), r.vec_normal(9, 0.1));
    let mut x = f32t(&[7, 9], a.clone(), dev)?;
    layerscale_inplace(&mut x, &f32t(&[9], g.clone(), dev)?)?;
    let want: Vec<f64> = a.iter().enumerate().map(|(i, &v)| v as f64 * g[i % 9] as f64).collect();
    cmp(&x, &want, ELEM_TOL, dev)
}

/// RoPE inputs: 4 rows at non-contiguous positions, 3 heads of 8.
pub const ROPE_POS: [i32; 4] = [0, 5, 2, 300];

pub fn rope(dev: &Device) -> Result<Comparison> {
    let (heads, d) = (3, 8);
    let x = Rng::new(20).vec_normal(ROPE_POS.len() * heads * d, 1.0);
    let mut t = f32t(&[ROPE_POS.len(), heads * d], x.clone(), dev)?;
    rope_inplace(&mut t, &i32t(&ROPE_POS, dev)?, heads, 10000.0)?;
    // pos·θ^(−2i/d) in f32 vs f64 differs by ~1e-5 rad at pos 300.
    let tol = DevTol::new(Tol::new(1e-4, 1e-5), Tol::new(1e-3, 1e-3));
    cmp(&t, &reference::rope(&x, &ROPE_POS, heads, d, 10000.0), tol, dev)
}

/// A splice case (DESIGN §4): L positions, Keep rows fresh (in shuffled order), Skip positions from a KV
/// base whose buffer has extra rows in another order; queries are a subset of Keep; the probe asks for
/// some query rows over every position plus one that does not exist (position L + 3).
pub fn attn_case(seed: u64, causal: bool, heads: usize, kv_heads: usize, with_base: bool) -> AttnCase {
    let (l, d) = (13usize, 8usize);
    let mut r = Rng::new(seed);
    let mut pos: Vec<i32> = (0..l as i32).collect();
    r.shuffle(&mut pos);
    let n_keep = if with_base { 7 } else { l };
    let (keep, skip) = (pos[..n_keep].to_vec(), pos[n_keep..].to_vec());
    let kc = kv_heads * d;
    let nb_total = skip.len() + 3;
    let mut slots: Vec<i32> = (0..nb_total as i32).collect();
    r.shuffle(&mut slots);
    let nq = 4;
    let mut probe_pos: Vec<i32> = (0..l as i32 + 4).collect();
    r.shuffle(&mut probe_pos);
    AttnCase {
        heads,
        kv_heads,
        d,
        q: r.vec_normal(nq * heads * d, 1.0),
        q_pos: keep[..nq].to_vec(),
        k: r.vec_normal(n_keep * kc, 1.0),
        v: r.vec_normal(n_keep * kc, 1.0),
        kv_pos: keep,
        base_k: r.vec_normal(nb_total * kc, 1.5),
        base_v: r.vec_normal(nb_total * kc, 1.0),
        base_rows: slots[..skip.len()].to_vec(),
        base_pos: skip,
        causal,
        probe_rows: vec![2, 0],
        probe_pos,
    }
}

/// Runs `attention` on `dev` for a case: returns (out (nq, H·d), probe (n_rows, n_cols) if asked for).
pub fn run_attention(c: &AttnCase, dev: &Device) -> Result<(Vec<f32>, Option<Vec<f32>>)> {
    let (nq, nf, kc) = (c.q_pos.len(), c.kv_pos.len(), c.kv_heads * c.d);
    let q = f32t(&[nq, c.heads * c.d], c.q.clone(), dev)?;
    let (k, v) = (f32t(&[nf, kc], c.k.clone(), dev)?, f32t(&[nf, kc], c.v.clone(), dev)?);
    let (q_pos, kv_pos) = (i32t(&c.q_pos, dev)?, i32t(&c.kv_pos, dev)?);
    let nb = c.base_k.len() / kc.max(1);
    let (bk, bv) = (f32t(&[nb, kc], c.base_k.clone(), dev)?, f32t(&[nb, kc], c.base_v.clone(), dev)?);
    let (brows, bpos) = (i32t(&c.base_rows, dev)?, i32t(&c.base_pos, dev)?);
    let (prow, ppos) = (i32t(&c.probe_rows, dev)?, i32t(&c.probe_pos, dev)?);
    let args = AttnArgs {
        q: &q,
        q_pos: &q_pos,
        k: &k,
        v: &v,
        kv_pos: &kv_pos,
        base: (!c.base_pos.is_empty()).then_some(KvBase { k: &bk, v: &bv, rows: &brows, pos: &bpos }),
        heads: c.heads,
        kv_heads: c.kv_heads,
        causal: c.causal,
        probe: (!c.probe_rows.is_empty()).then_some(AttnProbe { query_rows: &prow, key_pos: &ppos }),
    };
    let o = attention(&args)?;
    let probe = match o.probe {
        Some(p) => Some(p.to_vec_f32()?),
        None => None,
    };
    Ok((o.out.to_vec_f32()?, probe))
}

fn attention_vs_dense(c: &AttnCase, dev: &Device) -> Result<Comparison> {
    let (out, probe) = run_attention(c, dev)?;
    let (want_out, want_probe) = reference::attention(c);
    let mut got = out;
    got.extend(probe.unwrap_or_default());
    let mut want = want_out;
    want.extend(want_probe);
    Ok(compare(&got, &f32s(&want), F32_TOL.for_device(dev)))
}

pub fn attention_splice(dev: &Device) -> Result<Comparison> {
    attention_vs_dense(&attn_case(21, false, 4, 2, true), dev)
}

pub fn attention_causal(dev: &Device) -> Result<Comparison> {
    attention_vs_dense(&attn_case(22, true, 4, 1, true), dev)
}

pub fn gather(dev: &Device) -> Result<Comparison> {
    let (n, c) = (9, 5);
    let x = Rng::new(23).vec_normal(n * c, 1.0);
    let idx = [8, 0, 3, 3, 7];
    let y = gather_rows(&f32t(&[n, c], x.clone(), dev)?, &i32t(&idx, dev)?)?;
    let mut want = vec![0.0f64; idx.len() * c];
    for (j, w) in want.iter_mut().enumerate() {
        *w = x[idx[j / c] as usize * c + j % c] as f64;
    }
    cmp(&y, &want, EXACT, dev)
}

pub fn scatter(dev: &Device) -> Result<Comparison> {
    let (n, c) = (9, 5);
    let mut r = Rng::new(24);
    let (d0, src) = (r.vec_normal(n * c, 1.0), r.vec_normal(4 * c, 1.0));
    let idx = [6, 1, 8, 2];
    let mut dst = f32t(&[n, c], d0.clone(), dev)?;
    scatter_rows(&mut dst, &f32t(&[4, c], src.clone(), dev)?, &i32t(&idx, dev)?)?;
    let want: Vec<f64> = (0..n * c)
        .map(|e| match idx.iter().position(|&i| i as usize == e / c) {
            Some(j) => src[j * c + e % c] as f64,
            None => d0[e] as f64,
        })
        .collect();
    cmp(&dst, &want, EXACT, dev)
}

pub fn embedding_check(dev: &Device) -> Result<Comparison> {
    let (vocab, c) = (11, 6);
    let table: Vec<bf16> = Rng::new(25).vec_normal(vocab * c, 1.0).into_iter().map(bf16::from_f32).collect();
    let ids = [10, 0, 4, 4];
    let y = embedding(&Tensor::from_bf16(&[vocab, c], table.clone())?.to_device(dev)?, &i32t(&ids, dev)?)?;
    let want: Vec<f64> = (0..ids.len() * c).map(|e| table[ids[e / c] as usize * c + e % c].to_f64()).collect();
    cmp(&y, &want, EXACT, dev)
}

pub fn patch(dev: &Device) -> Result<Comparison> {
    let (c, h, w, p, o) = (3, 28, 42, 14, 5);
    let mut r = Rng::new(26);
    let (img, wt, b) = (r.vec_normal(c * h * w, 1.0), r.vec_normal(o * c * p * p, 0.05), r.vec_normal(o, 1.0));
    let y = patch_embed(
        &f32t(&[c, h, w], img.clone(), dev)?,
        &f32t(&[o, c * p * p], wt.clone(), dev)?,
        Some(&f32t(&[o], b.clone(), dev)?),
        p,
    )?;
    cmp(&y, &reference::patch_conv(&img, c, h, w, &wt, Some(&b), o, p), F32_TOL, dev)
}

pub fn resize(dev: &Device) -> Result<Comparison> {
    // Downscale, upscale, and one of each axis.
    let (mut got, mut want) = (Vec::new(), Vec::new());
    for (i, &(h, w, oh, ow)) in [(29, 31, 13, 8), (6, 5, 11, 14), (40, 9, 7, 20)].iter().enumerate() {
        let px = Rng::new(27 + i as u64).vec_u8(h * w * 3);
        let y = resize_u8(&Tensor::from_u8(&[h, w, 3], px.clone())?.to_device(dev)?, oh, ow)?;
        got.extend(y.to_vec_f32()?);
        want.extend(f32s(&reference::resize(&px, h, w, oh, ow)));
    }
    Ok(compare(&got, &want, U8_TOL.for_device(dev)))
}

/// The stored bf16-rounded DINOv2 constants (reference/openvla_oft.md §1.1), exact in f32.
#[allow(clippy::excessive_precision)]
pub fn normalize(dev: &Device) -> Result<Comparison> {
    let (h, w) = (5, 7);
    let px = Rng::new(30).vec_u8(h * w * 3);
    let (mean, std) = ([0.484375, 0.455078125, 0.40625], [0.228515625, 0.2236328125, 0.224609375]);
    let y = normalize_u8(&Tensor::from_u8(&[h, w, 3], px.clone())?.to_device(dev)?, mean, std)?;
    let mut want = vec![0.0f64; 3 * h * w];
    for c in 0..3 {
        for yy in 0..h {
            for x in 0..w {
                want[c * h * w + yy * w + x] =
                    (px[(yy * w + x) * 3 + c] as f64 / 255.0 - mean[c] as f64) / std[c] as f64;
            }
        }
    }
    cmp(&y, &want, ELEM_TOL, dev)
}

pub fn center_crop(dev: &Device) -> Result<Comparison> {
    let (h, w) = (23, 17);
    let px = Rng::new(31).vec_u8(h * w * 3);
    let y = center_crop_tf(&Tensor::from_u8(&[h, w, 3], px.clone())?.to_device(dev)?, 0.9)?;
    cmp(&y, &reference::center_crop(&px, h, w, 0.9), U8_TOL, dev)
}

pub fn topk_check(dev: &Device) -> Result<Comparison> {
    // Scores quantised to 8 levels so ties are common, plus NaNs and infinities.
    let mut r = Rng::new(32);
    let mut s: Vec<f32> = (0..64).map(|_| (r.below(8) as f32) - 3.0).collect();
    for (i, v) in [(3, f32::NAN), (17, f32::INFINITY), (40, f32::NEG_INFINITY), (41, f32::NAN)] {
        s[i] = v;
    }
    let st = f32t(&[64], s.clone(), dev)?;
    let mut got = Vec::new();
    let mut want = Vec::new();
    for k in [0, 1, 13, 26, 62, 63, 64] {
        got.extend(topk(&st, k)?.to_vec_f32()?);
        want.extend(reference::topk(&s, k).iter().map(|&p| p as f64));
    }
    Ok(compare(&got, &f32s(&want), EXACT.for_device(dev)))
}
