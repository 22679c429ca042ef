//! Split-KV flash attention (CUDA only: `FlashRaw::splits`, attn_flash_combine) against the same launch with
//! one block per query tile: the outputs agree to bf16 rounding (another summation order), the NaN and zero
//! row-heads and the statistics' special values (l = −1: nothing visible; NaN) are the same, and the probe
//! statistics describe the same softmax (l·2^m equal). On the CPU there is nothing to run.

use super::*;
use crate::cuda::attention_flash::{flash_kernel_for_launch, flash_part_len, launch_flash_raw, FlashRaw, MAX_SPLITS};
use crate::cuda::launch::{ptr, ptr_mut};
use crate::dtype::DType;
use crate::testutil::Rng;
use half::bf16;

struct Case {
    nq: usize,
    nb: usize,
    heads: usize,
    d: usize,
    causal: bool,
    /// Row 0 sees nothing (causal, position below every key); row 1's query has a NaN in head 0.
    special: bool,
}

fn bf16_on(dims: &[usize], v: Vec<f32>, dev: &Device) -> Tensor {
    let b: Vec<bf16> = v.into_iter().map(bf16::from_f32).collect();
    Tensor::from_bf16(dims, b).and_then(|t| t.to_device(dev)).expect("test tensor")
}

/// (out as f32, stat m, stat l) of one launch with `splits` and `key_groups` (FlashRaw's).
fn run(dev: &Device, c: &Case, splits: usize, seed: u64, key_groups: Option<bool>) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Device::Cuda(b) = dev else { unreachable!() };
    let (s, k) = (&b.stream, b.kernels().expect("kernels"));
    let mut r = Rng::new(seed);
    let (qc, n) = (c.heads * c.d, c.nq);
    let mut qv = r.vec_normal(n * qc, 1.0);
    if c.special {
        qv[qc] = f32::NAN;
    }
    let q = bf16_on(&[n, qc], qv, dev);
    let kk = bf16_on(&[n, qc], r.vec_normal(n * qc, 1.0), dev);
    let v = bf16_on(&[n, qc], r.vec_normal(n * qc, 1.0), dev);
    let nbt = c.nb.max(1);
    let bk = bf16_on(&[nbt, qc], r.vec_normal(nbt * qc, 1.0), dev);
    let bv = bf16_on(&[nbt, qc], r.vec_normal(nbt * qc, 1.0), dev);
    let mut qpos: Vec<i32> = (0..n as i32).map(|i| 2 * i).collect();
    if c.special {
        qpos[0] = -100;
    }
    let kpos: Vec<i32> = (0..n as i32).map(|i| 2 * i).collect();
    let brows: Vec<i32> = (0..c.nb as i32).rev().collect();
    let bpos: Vec<i32> = (0..c.nb as i32).map(|i| 2 * i + 1).collect();
    let (qp, kp) = (i32_on(&qpos, dev), i32_on(&kpos, dev));
    let (br, bp) = (
        i32_on(&brows.iter().chain([0].iter()).copied().collect::<Vec<_>>(), dev),
        i32_on(&bpos.iter().chain([0].iter()).copied().collect::<Vec<_>>(), dev),
    );
    let mut out = Tensor::zeros(&[n, qc], DType::Bf16, dev).expect("out");
    let mut sm = Tensor::zeros(&[n * c.heads], DType::F32, dev).expect("m");
    let mut sl = Tensor::zeros(&[n * c.heads], DType::F32, dev).expect("l");
    let mut part = Tensor::zeros(&[flash_part_len(MAX_SPLITS, n, c.heads, c.d)], DType::F32, dev).expect("part");
    let p = |t: &Tensor| ptr(t, s).expect("ptr");
    let (q_rs, kv_rs) = FlashRaw::dense_strides(c.heads, c.heads, c.d);
    let fr = FlashRaw {
        nq: n,
        nf: n,
        nb: c.nb,
        nb_total: nbt,
        heads: c.heads,
        kv_heads: c.heads,
        d: c.d,
        dp: c.d.div_ceil(16) * 16,
        causal: c.causal,
        qp: p(&q),
        qpos: p(&qp),
        kp: p(&kk),
        vp: p(&v),
        kvp: p(&kp),
        bk: if c.nb > 0 { p(&bk) } else { 0 },
        bv: if c.nb > 0 { p(&bv) } else { 0 },
        brows: if c.nb > 0 { p(&br) } else { 0 },
        bpos: if c.nb > 0 { p(&bp) } else { 0 },
        batch: 1,
        zstride: 0,
        zstride_in: 0,
        q_rs,
        kv_rs,
        splits,
        part: ptr_mut(&mut part, s).expect("ptr"),
        pdl: false,
        key_groups,
        base_distinct: false,
        ..Default::default()
    };
    let kern = flash_kernel_for_launch(&k, s, &fr).expect("kernel choice");
    assert_eq!(kern.groups > 1, key_groups == Some(true), "{}: key groups asked {key_groups:?}", kern.name);
    let (op, mp, lp) =
        (ptr_mut(&mut out, s).expect("ptr"), ptr_mut(&mut sm, s).expect("ptr"), ptr_mut(&mut sl, s).expect("ptr"));
    // SAFETY: every address above is a live tensor of the sizes FlashRaw documents for these dims.
    unsafe { launch_flash_raw(&k, s, &fr, op, mp, lp).expect("flash launch") };
    (out.to_vec_f32().unwrap(), sm.to_vec_f32().unwrap(), sl.to_vec_f32().unwrap())
}

#[test]
fn split_kv_matches_one_block_per_query_tile() {
    let cases = [
        Case { nq: 145, nb: 460, heads: 4, d: 128, causal: false, special: false },
        Case { nq: 375, nb: 230, heads: 2, d: 128, causal: false, special: true },
        Case { nq: 200, nb: 0, heads: 3, d: 64, causal: true, special: true },
        Case { nq: 70, nb: 17, heads: 2, d: 72, causal: true, special: false },
    ];
    for dev in test_devices().into_iter().filter(|d| d.is_cuda()) {
        for (ci, c) in cases.iter().enumerate() {
            let one = run(&dev, c, 1, 40 + ci as u64, Some(false));
            for splits in 2..=MAX_SPLITS {
                let split = run(&dev, c, splits, 40 + ci as u64, Some(false));
                assert_close(
                    &format!("case {ci} ({} rows + {} base, d {}), {splits} splits", c.nq, c.nb, c.d),
                    &split,
                    &one,
                );
            }
        }
    }
}

/// (out as f32, stat m, stat l) of a ViT-style launch: `views` sequences of `n` tokens in grid z, q, k and v read
/// in place from one fused (views·n, 3·heads·d) qkv buffer, out packed per view, with `splits`.
fn run_views(
    dev: &Device,
    views: usize,
    n: usize,
    heads: usize,
    d: usize,
    splits: usize,
    key_groups: Option<bool>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Device::Cuda(b) = dev else { unreachable!() };
    let (s, k) = (&b.stream, b.kernels().expect("kernels"));
    let mut r = Rng::new(77);
    let qc = heads * d;
    let qkv = bf16_on(&[views * n, 3 * qc], r.vec_normal(views * n * 3 * qc, 1.0), dev);
    let pos: Vec<i32> = (0..n as i32).collect();
    let pos = i32_on(&pos, dev);
    let mut out = Tensor::zeros(&[views * n, qc], DType::Bf16, dev).expect("out");
    let mut sm = Tensor::zeros(&[views * n * heads], DType::F32, dev).expect("m");
    let mut sl = Tensor::zeros(&[views * n * heads], DType::F32, dev).expect("l");
    let mut part = Tensor::zeros(&[views * flash_part_len(splits, n, heads, d)], DType::F32, dev).expect("part");
    let base = ptr(&qkv, s).expect("ptr");
    let (q_rs, kv_rs) = FlashRaw::fused_qkv_strides(heads, heads, d);
    let fr = FlashRaw {
        nq: n,
        nf: n,
        nb: 0,
        nb_total: 0,
        heads,
        kv_heads: heads,
        d,
        dp: d.div_ceil(16) * 16,
        causal: false,
        qp: base,
        qpos: ptr(&pos, s).expect("ptr"),
        kp: base + (qc * 2) as u64,
        vp: base + (2 * qc * 2) as u64,
        kvp: ptr(&pos, s).expect("ptr"),
        bk: 0,
        bv: 0,
        brows: 0,
        bpos: 0,
        batch: views,
        zstride: n * qc,
        zstride_in: n * 3 * qc,
        q_rs,
        kv_rs,
        splits,
        part: if splits > 1 { ptr_mut(&mut part, s).expect("ptr") } else { 0 },
        pdl: false,
        key_groups,
        base_distinct: false,
        ..Default::default()
    };
    let kern = flash_kernel_for_launch(&k, s, &fr).expect("kernel choice");
    assert_eq!(kern.groups > 1, key_groups == Some(true), "{}: key groups asked {key_groups:?}", kern.name);
    let (op, mp, lp) =
        (ptr_mut(&mut out, s).expect("ptr"), ptr_mut(&mut sm, s).expect("ptr"), ptr_mut(&mut sl, s).expect("ptr"));
    // SAFETY: every address above is a live tensor of the sizes FlashRaw documents for these dims (part holds
    // `views` sequences' partials).
    unsafe { launch_flash_raw(&k, s, &fr, op, mp, lp).expect("flash launch") };
    (out.to_vec_f32().unwrap(), sm.to_vec_f32().unwrap(), sl.to_vec_f32().unwrap())
}

#[test]
fn split_kv_over_several_sequences_matches_one_block_per_query_tile() {
    // The ViTs' launch (both views in grid z, fused qkv strides): each view's partials and combine stay its own.
    for dev in test_devices().into_iter().filter(|d| d.is_cuda()) {
        for (n, heads, d) in [(261usize, 16usize, 64usize), (256, 16, 72)] {
            let (o1, m1, l1) = run_views(&dev, 2, n, heads, d, 1, Some(false));
            for splits in 2..=MAX_SPLITS {
                let (o, m, l) = run_views(&dev, 2, n, heads, d, splits, Some(false));
                let what = format!("2 views × {n} tokens, d {d}, {splits} splits");
                let (mut num, mut den) = (0.0f64, 0.0f64);
                for (x, y) in o.iter().zip(&o1) {
                    num += ((x - y) as f64).powi(2);
                    den += (*y as f64).powi(2);
                }
                let rel = (num / den.max(1e-30)).sqrt();
                assert!(rel < 5e-3, "{what}: rel L2 {rel:e} against one block per tile");
                // Per view too: a mixed-up z would leave one view's rows wrong and the other's right.
                let half = o.len() / 2;
                for v in 0..2 {
                    let (mut nv, mut dv) = (0.0f64, 0.0f64);
                    for (x, y) in o[v * half..(v + 1) * half].iter().zip(&o1[v * half..(v + 1) * half]) {
                        nv += ((x - y) as f64).powi(2);
                        dv += (*y as f64).powi(2);
                    }
                    assert!((nv / dv.max(1e-30)).sqrt() < 5e-3, "{what}: view {v}");
                }
                for i in 0..m.len() {
                    let a = l[i] as f64 * (m[i] as f64 - m1[i] as f64).exp2();
                    assert!((a - l1[i] as f64).abs() <= 1e-3 * l1[i] as f64, "{what}: l·2^m at {i}: {a} vs {}", l1[i]);
                }
            }
        }
    }
}

/// `a` against `b` (the launch with one block per query tile and one key group): NaN where it is NaN, rel L2 < 5e-3, the statistics' special values
/// (l = −1, NaN, m = −inf) the same and l·2^m equal to 1e-3 elsewhere.
fn assert_close(what: &str, a: &(Vec<f32>, Vec<f32>, Vec<f32>), b: &(Vec<f32>, Vec<f32>, Vec<f32>)) {
    let ((o, m, l), (o1, m1, l1)) = (a, b);
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (i, (x, y)) in o.iter().zip(o1).enumerate() {
        assert_eq!(x.is_nan(), y.is_nan(), "{what}: out[{i}] {x} vs {y}");
        if !x.is_nan() {
            num += ((x - y) as f64).powi(2);
            den += (*y as f64).powi(2);
        }
    }
    let rel = (num / den.max(1e-30)).sqrt();
    assert!(rel < 5e-3, "{what}: rel L2 {rel:e} against one block per query tile");
    for i in 0..m.len() {
        let kind = |m: f32, l: f32| (l < 0.0, l.is_nan(), m == f32::NEG_INFINITY);
        assert_eq!(
            kind(m[i], l[i]),
            kind(m1[i], l1[i]),
            "{what}: stats[{i}] ({}, {}) vs ({}, {})",
            m[i],
            l[i],
            m1[i],
            l1[i]
        );
        if l1[i] > 0.0 && m1[i].is_finite() {
            let x = l[i] as f64 * (m[i] as f64 - m1[i] as f64).exp2();
            assert!((x - l1[i] as f64).abs() <= 1e-3 * l1[i] as f64, "{what}: l·2^m at {i}: {x} vs {}", l1[i]);
        }
    }
}

/// The key-group kernels (two groups of warps, each half the key tiles, merged in shared memory) against the
/// one-group launch, at the OpenVLA-OFT decoder's sparse shapes (32 heads, so that the launcher takes the
/// 6-warp groups at 375 rows and the 4-warp ones at 145) and with the special rows.
#[test]
fn key_groups_match_one_group() {
    let cases = [
        Case { nq: 375, nb: 0, heads: 32, d: 128, causal: false, special: true },
        Case { nq: 375, nb: 230, heads: 32, d: 128, causal: false, special: false },
        Case { nq: 145, nb: 460, heads: 32, d: 128, causal: false, special: true },
        Case { nq: 200, nb: 0, heads: 3, d: 64, causal: true, special: true },
        Case { nq: 70, nb: 17, heads: 2, d: 72, causal: true, special: false },
        Case { nq: 40, nb: 0, heads: 2, d: 128, causal: false, special: false },
    ];
    for dev in test_devices().into_iter().filter(|d| d.is_cuda()) {
        for (ci, c) in cases.iter().enumerate() {
            let one = run(&dev, c, 1, 60 + ci as u64, Some(false));
            let two = run(&dev, c, 1, 60 + ci as u64, Some(true));
            assert_close(&format!("case {ci} ({} rows + {} base, d {}), key groups", c.nq, c.nb, c.d), &two, &one);
        }
    }
}

/// The same for the ViTs' launch: both views in grid z, q, k and v in place in the fused qkv rows.
#[test]
fn key_groups_over_several_sequences_match_one_group() {
    for dev in test_devices().into_iter().filter(|d| d.is_cuda()) {
        for (n, heads, d) in [(261usize, 16usize, 64usize), (256, 16, 72)] {
            let one = run_views(&dev, 2, n, heads, d, 1, Some(false));
            let two = run_views(&dev, 2, n, heads, d, 1, Some(true));
            assert_close(&format!("2 views × {n} tokens, d {d}, key groups"), &two, &one);
        }
    }
}
