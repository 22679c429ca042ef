//! The TMA flash kernels (`cuda::attention_flash_tma`; CUDA on an sm_90 card only) against the mma.sync kernel of the
//! same launch, which attention.rs checks against the CPU op: outputs within bf16 rounding (another summation order)
//! and the same NaN row-heads, at the decoder's shapes and at the edges (keys past a tile, GQA, q, k and v read in
//! place from one fused qkv buffer, more key tiles than stages, a KV base of which some rows are named in any order,
//! some not, with invalid entries that name nothing). Elsewhere there is nothing to run.

use super::*;
use crate::cuda::attention_flash::{launch_flash_raw, FlashRaw};
use crate::cuda::attention_flash_tma as tma;
use crate::cuda::launch::{ptr, ptr_mut};
use crate::cuda::raw::RawOps;
use crate::dtype::DType;
use crate::testutil::Rng;
use half::bf16;

struct Case {
    nq: usize,
    nf: usize,
    heads: usize,
    kv_heads: usize,
    /// Base rows named (distinct; with `bad`, two more entries outside the base, which name nothing) of nb_total.
    nb: usize,
    nb_total: usize,
    bad: bool,
    /// Query row 1 has a NaN in head 0: that row-head's output must be NaN, the others not.
    nan_row: bool,
    /// q and k unrotated, RoPE in the TMA kernel (`FlashRaw::rope`) from a table of this many positions (fewer than
    /// the rows: the rest through sincosf); the reference rotates them first with qkv_rope_inplace. None: no RoPE.
    rope: Option<usize>,
}

fn bf16_t(dims: &[usize], v: Vec<f32>, dev: &Device) -> Tensor {
    Tensor::from_bf16(dims, v.into_iter().map(bf16::from_f32).collect()).and_then(|t| t.to_device(dev)).expect("tensor")
}

/// The output (nq, heads·128) as f32 of one launch: the TMA kernel of (warpgroups, key loop), or (None) the mma.sync kernel,
/// which a launch with statistics always gets (`tma::choice` refuses those).
fn run(dev: &Device, c: &Case, kernel: Option<(usize, tma::KeyLoop)>) -> Vec<f32> {
    let Device::Cuda(b) = dev else { unreachable!() };
    let (s, k) = (&b.stream, b.kernels().expect("kernels"));
    let d = 128;
    let (qc, kc) = (c.heads * d, c.kv_heads * d);
    let rows = c.nq.max(c.nf);
    let (q_rs, kv_rs) = FlashRaw::fused_qkv_strides(c.heads, c.kv_heads, d);
    let mut r = Rng::new(91 + c.nq as u64 * 7 + c.nf as u64);
    let mut v = r.vec_normal(rows * q_rs, 1.0);
    if c.nan_row {
        v[q_rs] = f32::NAN;
    }
    let qkv = bf16_t(&[rows, q_rs], v, dev);
    let pos: Vec<i32> = (0..rows as i32).collect();
    let pos = i32_on(&pos, dev);
    // The base: nb_total rows; b_rows names every other one backwards first, then the rest, up to nb.
    let nbt = c.nb_total.max(1);
    let bk = bf16_t(&[nbt, kc], r.vec_normal(nbt * kc, 1.0), dev);
    let bv = bf16_t(&[nbt, kc], r.vec_normal(nbt * kc, 1.0), dev);
    let mut named: Vec<i32> =
        (0..c.nb_total as i32).rev().step_by(2).chain((0..c.nb_total as i32).step_by(2)).collect();
    named.truncate(c.nb);
    if c.bad {
        named.insert(1, -1);
        named.push(c.nb_total as i32 + 3);
    }
    let nb = named.len();
    let brows = i32_on(&if named.is_empty() { vec![0] } else { named }, dev);
    let bpos: Vec<i32> = (0..nb.max(1) as i32).map(|i| rows as i32 + i).collect();
    let bpos = i32_on(&bpos, dev);
    let mut out = Tensor::zeros(&[c.nq, qc], DType::Bf16, dev).expect("out");
    let mut sm = Tensor::zeros(&[c.nq * c.heads], DType::F32, dev).expect("m");
    let mut sl = Tensor::zeros(&[c.nq * c.heads], DType::F32, dev).expect("l");
    let base = ptr(&qkv, s).expect("ptr");
    let fr = FlashRaw {
        nq: c.nq,
        nf: c.nf,
        nb,
        nb_total: if nb > 0 { c.nb_total } else { 0 },
        heads: c.heads,
        kv_heads: c.kv_heads,
        d,
        dp: d,
        qp: base,
        qpos: ptr(&pos, s).expect("ptr"),
        kp: base + (qc * 2) as u64,
        vp: base + ((qc + kc) * 2) as u64,
        kvp: ptr(&pos, s).expect("ptr"),
        bk: if nb > 0 { ptr(&bk, s).expect("ptr") } else { 0 },
        bv: if nb > 0 { ptr(&bv, s).expect("ptr") } else { 0 },
        brows: if nb > 0 { ptr(&brows, s).expect("ptr") } else { 0 },
        bpos: if nb > 0 { ptr(&bpos, s).expect("ptr") } else { 0 },
        batch: 1,
        q_rs,
        kv_rs,
        splits: 1,
        key_groups: Some(false),
        base_distinct: true,
        ..Default::default()
    };
    // RoPE: the reference rotates q and k in place first; the TMA kernel rotates them itself from the table.
    let inv =
        Tensor::from_f32(&[d / 2], crate::rope::inv_freq(d, 10000.0)).and_then(|t| t.to_device(dev)).expect("inv");
    let tab = Tensor::zeros(&[c.rope.unwrap_or(1).max(1) * d], DType::F32, dev).expect("table");
    let (invp, tabp) = (ptr(&inv, s).expect("ptr"), ptr(&tab, s).expect("ptr"));
    let fr = match (c.rope, kernel) {
        (None, _) => fr,
        (Some(_), None) => {
            let ops = RawOps::new(&k, s, DType::Bf16).expect("ops");
            // SAFETY: qkv holds `rows` rows of (heads + 2·kv_heads)·d bf16, pos `rows` i32, inv d/2 f32.
            unsafe {
                ops.qkv_rope_inplace(base, fr.qpos, invp, rows, (c.heads, c.kv_heads, d), (0, 0, 0)).expect("rope")
            };
            fr
        }
        (Some(trows), Some(_)) => {
            let ops = RawOps::new(&k, s, DType::F32).expect("ops");
            // SAFETY: tab holds trows · d/2 pairs, inv d/2 f32.
            unsafe { ops.rope_table(tabp, invp, trows, d / 2).expect("table") };
            FlashRaw { rope: tabp, rope_rows: trows, inv_freq: invp, ..fr }
        }
    };
    let op = ptr_mut(&mut out, s).expect("ptr");
    match kernel {
        // SAFETY: every address above is a live tensor of the sizes FlashRaw documents for these dims, and the
        // shape is one `choice` accepts but for its one-wave rule (speed only).
        Some((wg, lp)) => unsafe { tma::launch(&k, s, &fr, op, wg, lp).expect("tma launch") },
        None => {
            let (mp, lp) = (ptr_mut(&mut sm, s).expect("ptr"), ptr_mut(&mut sl, s).expect("ptr"));
            // SAFETY: as above, with the statistics nq·heads f32 each.
            unsafe { launch_flash_raw(&k, s, &fr, op, mp, lp).expect("flash launch") }
        }
    }
    out.to_vec_f32().expect("to host")
}

/// `got` against the mma.sync kernel's `want`: NaN in the same places, `nans` of them (the NaN query's row-head only),
/// the rest within 5e-3 relative L2 (bf16 rounding, another summation order).
fn assert_matches_reference(got: &[f32], want: &[f32], nans: usize, what: &str) {
    let nan_mismatch = got.iter().zip(want).filter(|(x, y)| x.is_nan() != y.is_nan()).count();
    assert_eq!(nan_mismatch, 0, "{what}: NaN in one output only");
    assert_eq!(got.iter().filter(|x| x.is_nan()).count(), nans, "{what}: the NaN query's row-head only");
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (x, y) in got.iter().zip(want).filter(|(x, _)| !x.is_nan()) {
        num += ((x - y) as f64).powi(2);
        den += (*y as f64).powi(2);
    }
    let rel = (num / den.max(1e-30)).sqrt();
    assert!(rel < 5e-3, "{what}: rel L2 {rel:.2e} against the mma.sync kernel");
}

#[test]
fn tma_flash_matches_the_mma_sync_kernel() {
    let fresh = |nq, nf, heads, kv_heads, nan_row| Case {
        nq,
        nf,
        heads,
        kv_heads,
        nb: 0,
        nb_total: 0,
        bad: false,
        nan_row,
        rope: None,
    };
    let based = |nq, heads, kv_heads, nb, nb_total, bad| Case {
        nq,
        nf: nq,
        heads,
        kv_heads,
        nb,
        nb_total,
        bad,
        nan_row: bad,
        rope: None,
    };
    let roped = |c: Case, rows| Case { rope: Some(rows), ..c };
    let cases = [
        // Delete primary r = 0.9 (every tile resident), the last layer's head rows, both views deleted.
        fresh(375, 375, 32, 32, true),
        fresh(56, 375, 32, 32, false),
        fresh(145, 145, 32, 32, false),
        // GQA with partial tiles; a tiny launch (one tile: the split's second half has none); 8 and 16 key tiles through
        // 6 stages (one and several refill rounds; the split: 3 stages a half, so 4 and 8 tiles a half).
        fresh(70, 130, 4, 2, true),
        fresh(3, 5, 2, 2, false),
        fresh(200, 450, 4, 4, false),
        fresh(130, 1000, 2, 1, true),
        // Reuse primary r = 0.9 (230 of 256 base rows) and both views (460 of 512); a partial base tile with GQA and
        // invalid entries; a base named in full; the dense 605 rows (10 tiles: 5 a half through 3 stages).
        based(375, 32, 32, 230, 256, false),
        based(145, 32, 32, 460, 512, false),
        based(70, 4, 2, 40, 70, true),
        based(20, 2, 2, 100, 100, true),
        fresh(605, 605, 32, 32, true),
        // RoPE in the kernel: delete primary (the table covers every position), both views, GQA with partial tiles
        // and half the positions past the table (sincosf), reuse primary (the base is not rotated).
        roped(fresh(375, 375, 32, 32, true), 605),
        roped(fresh(145, 145, 32, 32, false), 605),
        roped(fresh(130, 130, 4, 2, true), 65),
        roped(based(375, 32, 32, 230, 256, false), 605),
    ];
    for dev in test_devices().into_iter().filter(|d| d.is_cuda()) {
        let Device::Cuda(b) = &dev else { unreachable!() };
        if !tma::loaded(&b.kernels().expect("kernels")) {
            eprintln!("{}: no TMA flash kernels (an sm_90 card only); nothing to compare", dev.name());
            continue;
        }
        for c in &cases {
            let want = run(&dev, c, None);
            for (wg, lp) in tma::VARIANTS {
                let probe = FlashRaw { nq: c.nq, nf: c.nf, nb: c.nb, nb_total: c.nb_total, ..Default::default() };
                if c.rope.is_some() && !tma::fresh_resident(&probe, lp) {
                    continue; // the kernel rotates every fresh tile before its loop: not this variant's launch
                }
                let got = run(&dev, c, Some((wg, lp)));
                let what = format!(
                    "{} rows × {} keys + {} of {} base rows, {}/{} heads, {wg} warpgroups, {lp:?} key loop, RoPE {:?}",
                    c.nq, c.nf, c.nb, c.nb_total, c.heads, c.kv_heads, c.rope
                );
                assert_matches_reference(&got, &want, if c.nan_row { 128 } else { 0 }, &what);
            }
        }
    }
}

/// A ViT launch: `batch` sequences of nq query rows and nf keys, q, k and v read in place from one fused qkv buffer
/// (max(nq, nf) rows a sequence), `heads` / `kv_heads` heads of `d`; `nan`: query row 1 of the last sequence has a NaN
/// in head 0.
struct VitCase {
    batch: usize,
    nq: usize,
    nf: usize,
    heads: usize,
    kv_heads: usize,
    d: usize,
    nan: bool,
}

/// The output (batch · nq, heads·d) as f32 of `c` on the ViTs' TMA kernel of that shape, or (None) on the mma.sync
/// kernel, which a launch with statistics always gets (`attention_flash_tmav::kernel_for` refuses those).
fn run_vit(dev: &Device, c: &VitCase, tma: Option<crate::cuda::attention_flash_tmav::Shape>) -> Vec<f32> {
    use crate::cuda::attention_flash::flash_padded_dim;
    use crate::cuda::attention_flash_tmav as tmav;
    let Device::Cuda(b) = dev else { unreachable!() };
    let (s, k) = (&b.stream, b.kernels().expect("kernels"));
    let (qc, kc) = (c.heads * c.d, c.kv_heads * c.d);
    let rows = c.nq.max(c.nf);
    let (q_rs, kv_rs) = FlashRaw::fused_qkv_strides(c.heads, c.kv_heads, c.d);
    let mut r = Rng::new(17 + c.nq as u64 * 5 + c.nf as u64 + c.d as u64);
    let mut v = r.vec_normal(c.batch * rows * q_rs, 1.0);
    if c.nan {
        v[((c.batch - 1) * rows + 1) * q_rs] = f32::NAN;
    }
    let qkv = bf16_t(&[c.batch * rows, q_rs], v, dev);
    let pos: Vec<i32> = (0..rows as i32).collect();
    let pos = i32_on(&pos, dev);
    let mut out = Tensor::zeros(&[c.batch * c.nq, qc], DType::Bf16, dev).expect("out");
    let mut sm = Tensor::zeros(&[c.batch * c.nq * c.heads], DType::F32, dev).expect("m");
    let mut sl = Tensor::zeros(&[c.batch * c.nq * c.heads], DType::F32, dev).expect("l");
    let base = ptr(&qkv, s).expect("ptr");
    let fr = FlashRaw {
        nq: c.nq,
        nf: c.nf,
        heads: c.heads,
        kv_heads: c.kv_heads,
        d: c.d,
        dp: flash_padded_dim(c.d).expect("a flash dim"),
        qp: base,
        qpos: ptr(&pos, s).expect("ptr"),
        kp: base + (qc * 2) as u64,
        vp: base + ((qc + kc) * 2) as u64,
        kvp: ptr(&pos, s).expect("ptr"),
        batch: c.batch,
        zstride: c.nq * qc,
        zstride_in: rows * q_rs,
        q_rs,
        kv_rs,
        splits: 1,
        key_groups: Some(false),
        ..Default::default()
    };
    let op = ptr_mut(&mut out, s).expect("ptr");
    if let Some(shape) = tma {
        let kern = tmav::kernel_for(&fr, false, shape).expect("a ViT launch");
        // SAFETY: every address above is a live tensor of the sizes FlashRaw documents for these dims (q, k, v: batch ·
        // rows rows of q_rs; out: batch · nq rows of heads·d), and kernel_for accepted the launch.
        unsafe { tmav::launch(&k, s, &fr, op, kern).expect("tmav launch") }
    } else {
        let (mp, lp) = (ptr_mut(&mut sm, s).expect("ptr"), ptr_mut(&mut sl, s).expect("ptr"));
        // SAFETY: as above, with the statistics batch·nq·heads f32 each.
        unsafe { launch_flash_raw(&k, s, &fr, op, mp, lp).expect("flash launch") }
    }
    out.to_vec_f32().expect("to host")
}

/// The ViTs' TMA kernels, every shape (64- and 128-row CTAs, the key split), against the mma.sync kernel: DINOv2's and
/// SigLIP's launches (2 views × 16 heads), one sequence, GQA with query and key counts apart, more key tiles than
/// stages (refills), a tiny launch (the split's second part without a tile), and a NaN query whose row-head alone is
/// NaN.
#[test]
fn tma_vision_flash_matches_the_mma_sync_kernel() {
    use crate::cuda::attention_flash_tmav::{self as tmav, Shape};
    const SHAPES: [Shape; 3] = [Shape::Rows64, Shape::Rows128, Shape::Split];
    let case = |batch, nq, nf, heads, kv_heads, d, nan| VitCase { batch, nq, nf, heads, kv_heads, d, nan };
    let cases = [
        case(2, 261, 261, 16, 16, 64, true),
        case(2, 256, 256, 16, 16, 72, true),
        case(1, 261, 261, 16, 16, 64, false),
        case(2, 70, 130, 4, 2, 72, false),
        case(2, 130, 700, 2, 2, 64, true),
        case(2, 100, 600, 4, 2, 72, true),
        case(1, 3, 5, 2, 2, 72, false),
        case(3, 64, 64, 2, 1, 64, false),
    ];
    for dev in test_devices().into_iter().filter(|d| d.is_cuda()) {
        let Device::Cuda(b) = &dev else { unreachable!() };
        if !tmav::loaded(&b.kernels().expect("kernels")) {
            eprintln!("{}: no TMA flash kernels (an sm_90 card only); nothing to compare", dev.name());
            continue;
        }
        for (c, shape) in cases.iter().flat_map(|c| SHAPES.map(|sh| (c, sh))) {
            let want = run_vit(&dev, c, None);
            let got = run_vit(&dev, c, Some(shape));
            let what = format!(
                "{} × {} rows × {} keys, {}/{} heads, d {}, {shape:?}",
                c.batch, c.nq, c.nf, c.heads, c.kv_heads, c.d
            );
            assert_matches_reference(&got, &want, if c.nan { c.d } else { 0 }, &what);
        }
    }
}
