//! matmul `y = x·Wᵀ (+ bias)`: f32 and bf16 weights, with and without bias.

use half::bf16;

use super::*;
use crate::checks;
use crate::error::KernelError;
use crate::matmul::{matmul, matmul_into};
use crate::testutil::assert_close;

/// `v` rounded to bf16 and back: the values a bf16 tensor of them holds, for the CPU reference.
fn bf16_rounded(v: Vec<f32>) -> Vec<f32> {
    v.into_iter().map(|x| bf16::from_f32(x).to_f32()).collect()
}

/// A bf16 tensor of `v` (dims) on `dev`.
fn bf16_on(dims: &[usize], v: &[f32], dev: &Device) -> Tensor {
    Tensor::from_f32(dims, v.to_vec())
        .and_then(|h| h.to_dtype(crate::DType::Bf16))
        .and_then(|h| h.to_device(dev))
        .expect("tensor")
}

#[test]
fn matmul_by_hand_with_and_without_bias() {
    // x (2, 2), W (3, 2): y = x·Wᵀ = [[1, 2, 3], [3, 4, 7]]; + bias [10, 20, 30].
    for dev in test_devices() {
        let (abs, rel) = hand_tol(&dev);
        let x = f32_on(&[2, 2], &[1.0, 2.0, 3.0, 4.0], &dev);
        let w = f32_on(&[3, 2], &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0], &dev);
        let b = f32_on(&[3], &[10.0, 20.0, 30.0], &dev);
        if let Some(y) = on_device(&dev, matmul(&x, &w, None)) {
            assert_eq!(y.dims(), &[2, 3]);
            assert_close(&host(&y), &[1.0, 2.0, 3.0, 3.0, 4.0, 7.0], abs, rel);
        }
        if let Some(y) = on_device(&dev, matmul(&x, &w, Some(&b))) {
            assert_close(&host(&y), &[11.0, 22.0, 33.0, 13.0, 24.0, 37.0], abs, rel);
        }
    }
}

#[test]
fn matmul_bf16_weights_by_hand() {
    // 0.3 is not a bf16: it rounds to 0.30078125, so y = 2·0.30078125 − 1·2 = −1.3984375 exactly.
    for dev in test_devices() {
        let x = f32_on(&[1, 2], &[2.0, -1.0], &dev);
        let w = Tensor::from_bf16(&[1, 2], vec![bf16::from_f32(0.3), bf16::from_f32(2.0)])
            .unwrap()
            .to_device(&dev)
            .unwrap();
        if let Some(y) = on_device(&dev, matmul(&x, &w, None)) {
            assert_close(&host(&y), &[-1.3984375], hand_tol(&dev).0, 0.0);
        }
    }
}

#[test]
fn matmul_f32_bias_seeded_against_naive_f64() {
    run_check(checks::matmul_f32);
}

#[test]
fn matmul_bf16_seeded_against_naive_f64() {
    run_check(checks::matmul_bf16);
}

#[test]
fn matmul_edges_k0_1x1_and_nan() {
    // k = 0: x·Wᵀ is empty-sum 0, so y is the bias (this left y unwritten before the fix).
    let x = Tensor::from_f32(&[2, 0], vec![]).unwrap();
    let w = Tensor::from_f32(&[3, 0], vec![]).unwrap();
    let b = Tensor::from_f32(&[3], vec![1.0, 2.0, 3.0]).unwrap();
    assert_eq!(host(&matmul(&x, &w, Some(&b)).unwrap()), vec![1.0, 2.0, 3.0, 1.0, 2.0, 3.0]);
    let mut y = Tensor::from_f32(&[2, 3], vec![9.0; 6]).unwrap();
    matmul_into(&x, &w, None, &mut y).unwrap();
    assert_eq!(host(&y), vec![0.0; 6]);
    // 1×1×1.
    let one =
        matmul(&Tensor::from_f32(&[1, 1], vec![3.0]).unwrap(), &Tensor::from_f32(&[1, 1], vec![-2.0]).unwrap(), None)
            .unwrap();
    assert_eq!(host(&one), vec![-6.0]);
    // NaN in row 0 of x poisons row 0 only; inf·0 is NaN too.
    let x = Tensor::from_f32(&[2, 9], [vec![f32::NAN], vec![1.0; 17]].concat()).unwrap();
    let w = Tensor::from_f32(&[2, 9], vec![0.5; 18]).unwrap();
    let y = host(&matmul(&x, &w, None).unwrap());
    assert!(y[0].is_nan() && y[1].is_nan());
    assert_eq!(&y[2..], &[4.5, 4.5]);
    // t = 0 gives an empty (0, n).
    let e = matmul(&Tensor::from_f32(&[0, 9], vec![]).unwrap(), &w, None).unwrap();
    assert_eq!(e.dims(), &[0, 2]);
}

#[test]
fn matmul_rejects_bad_shapes_and_dtypes() {
    let x = Tensor::from_f32(&[2, 3], vec![0.0; 6]).unwrap();
    let w = Tensor::from_f32(&[4, 2], vec![0.0; 8]).unwrap();
    assert!(matches!(matmul(&x, &w, None), Err(KernelError::Shape { op: "matmul", arg: "w", .. })));
    let w = Tensor::from_f32(&[4, 3], vec![0.0; 12]).unwrap();
    let b = Tensor::from_f32(&[3], vec![0.0; 3]).unwrap();
    assert!(matches!(matmul(&x, &w, Some(&b)), Err(KernelError::Shape { arg: "bias", .. })));
    let wi = Tensor::from_i32(&[4, 3], vec![0; 12]).unwrap();
    assert!(matches!(matmul(&x, &wi, None), Err(KernelError::DType { arg: "w", .. })));
    let xb = Tensor::from_bf16(&[2, 3], vec![bf16::ZERO; 6]).unwrap();
    assert!(matches!(matmul(&xb, &w, None), Err(KernelError::DType { arg: "x", .. })));
    let x3 = Tensor::from_f32(&[1, 2, 3], vec![0.0; 6]).unwrap();
    assert!(matches!(matmul(&x3, &w, None), Err(KernelError::Shape { arg: "x", .. })));
    let mut y = Tensor::from_f32(&[2, 5], vec![0.0; 10]).unwrap();
    assert!(matches!(matmul_into(&x, &w, None, &mut y), Err(KernelError::Shape { arg: "y", .. })));
}

#[test]
fn a_strided_batch_of_gemms_is_each_problem_alone() {
    // Two problems (bias + tanh-GELU, the ViT fc1 epilogue) in one cuBLASLt call against the CPU matmul of
    // each, and a batch of 0 refused. cuBLASLt only: the CPU device has no batched entry point.
    use crate::cuda::blas::{Epilogue, GemmBatch, GemmShape, GemmTypes};
    use crate::cuda::launch::ptr;
    use crate::cuda::ops::gelu_tanh;
    use crate::testutil::Rng;
    for dev in test_devices() {
        let Device::Cuda(b) = &dev else { continue };
        let blas = b.blas(crate::StreamRole::Serve).expect("blas");
        let (t, k, n) = (37usize, 72usize, 40usize);
        let mut r = Rng::new(11);
        let (xv, wv, bv) = (
            bf16_rounded(r.vec_normal(2 * t * k, 1.0)),
            bf16_rounded(r.vec_normal(2 * n * k, 0.1)),
            bf16_rounded(r.vec_normal(2 * n, 0.5)),
        );
        let on = |dims: &[usize], v: &[f32]| bf16_on(dims, v, &dev);
        let (x, w, bias) = (on(&[2 * t, k], &xv), on(&[2 * n, k], &wv), on(&[2 * n], &bv));
        let y = Tensor::zeros(&[2 * t, n], crate::DType::Bf16, &dev).expect("y");
        let s = &b.stream;
        let p = |t: &Tensor| ptr(t, s).expect("ptr");
        let batch = GemmBatch { count: 2, x: (t * k) as u64, w: (n * k) as u64, y: (t * n) as u64, bias: n as u64 };
        let shape = GemmShape { t, k, n };
        // SAFETY: x, w, bias, y hold 2·t·k, 2·n·k, 2·n, 2·t·n bf16 elements; y is its own allocation.
        unsafe {
            blas.linear_batched_raw_on(
                GemmTypes::Bf16,
                shape,
                Epilogue::BiasGeluTanh,
                (p(&x), p(&w), p(&bias), p(&y)),
                batch,
                0,
            )
        }
        .expect("batched gemm");
        let got = host(&y);
        for i in 0..2 {
            let xi = Tensor::from_f32(&[t, k], xv[i * t * k..][..t * k].to_vec()).unwrap();
            let wi = Tensor::from_f32(&[n, k], wv[i * n * k..][..n * k].to_vec()).unwrap();
            let bi = Tensor::from_f32(&[n], bv[i * n..][..n].to_vec()).unwrap();
            let want: Vec<f32> = host(&matmul(&xi, &wi, Some(&bi)).unwrap()).into_iter().map(gelu_tanh).collect();
            assert_close(&got[i * t * n..][..t * n], &want, 2e-2, 1e-2);
        }
        let none = GemmBatch { count: 0, ..batch };
        // SAFETY: refused before anything is queued.
        let e = unsafe {
            blas.linear_batched_raw_on(
                GemmTypes::Bf16,
                shape,
                Epilogue::BiasGeluTanh,
                (p(&x), p(&w), p(&bias), p(&y)),
                none,
                0,
            )
        };
        assert!(matches!(e, Err(KernelError::Invalid { op: "gemm", .. })), "{e:?}");
    }
}

#[test]
fn every_heuristic_candidate_chosen_computes_the_same_product() {
    // `Blas::choose` swaps a cached plan's algorithm (the in-graph tuning of benches: vit_gemms --tune): each of
    // the heuristic's candidates gives the CPU product, and a shape never seen has no candidates to choose.
    use crate::cuda::blas::{Epilogue, GemmShape, GemmTypes};
    use crate::cuda::launch::ptr;
    use crate::testutil::Rng;
    for dev in test_devices() {
        let Device::Cuda(b) = &dev else { continue };
        let blas = b.blas(crate::StreamRole::Serve).expect("blas");
        let (t, k, n) = (45usize, 96usize, 72usize);
        let mut r = Rng::new(5);
        let (xv, wv) = (bf16_rounded(r.vec_normal(t * k, 1.0)), bf16_rounded(r.vec_normal(n * k, 0.1)));
        let on = |dims: &[usize], v: &[f32]| bf16_on(dims, v, &dev);
        let (x, w) = (on(&[t, k], &xv), on(&[n, k], &wv));
        let y = Tensor::zeros(&[t, n], crate::DType::Bf16, &dev).expect("y");
        let s = &b.stream;
        let p = |t: &Tensor| ptr(t, s).expect("ptr");
        let shape = GemmShape { t, k, n };
        let want = host(
            &matmul(
                &Tensor::from_f32(&[t, k], xv.clone()).unwrap(),
                &Tensor::from_f32(&[n, k], wv.clone()).unwrap(),
                None,
            )
            .unwrap(),
        );
        let unseen = GemmShape { t: 3, k: 5, n: 7 };
        assert_eq!(blas.candidate_count(GemmTypes::Bf16, unseen, Epilogue::None, 1), 0);
        assert_eq!(blas.choose(GemmTypes::Bf16, unseen, Epilogue::None, 1, 0), 0);
        // SAFETY: x (t·k), w (n·k), y (t·n) bf16, separate allocations.
        unsafe { blas.linear_raw(GemmTypes::Bf16, shape, Epilogue::None, p(&x), p(&w), 0, p(&y)) }.expect("gemm");
        let count = blas.candidate_count(GemmTypes::Bf16, shape, Epilogue::None, 1);
        assert!(count >= 1);
        for rank in 0..count {
            assert!(blas.choose(GemmTypes::Bf16, shape, Epilogue::None, 1, rank) >= 1);
            // SAFETY: as above.
            unsafe { blas.linear_raw(GemmTypes::Bf16, shape, Epilogue::None, p(&x), p(&w), 0, p(&y)) }.expect("gemm");
            assert_close(&host(&y), &want, 2e-2, 1e-2);
        }
        blas.choose(GemmTypes::Bf16, shape, Epilogue::None, 1, 0);
    }
}

/// An accumulating GEMM's inputs on `dev` and its expected result: bf16-rounded x (t, k) ~ N(0, 1), W (n, k) ~
/// N(0, w_sd²), y0 (t, n) ~ N(0, 1), and y0 + x·Wᵀ by the CPU matmul. Returns (x, W, y0, want).
fn accumulate_case(
    dev: &Device,
    (t, k, n): (usize, usize, usize),
    seed: u64,
    w_sd: f32,
) -> (Tensor, Tensor, Vec<f32>, Vec<f32>) {
    let mut r = crate::testutil::Rng::new(seed);
    let (xv, wv, y0) = (
        bf16_rounded(r.vec_normal(t * k, 1.0)),
        bf16_rounded(r.vec_normal(n * k, w_sd)),
        bf16_rounded(r.vec_normal(t * n, 1.0)),
    );
    let product = host(
        &matmul(&Tensor::from_f32(&[t, k], xv.clone()).unwrap(), &Tensor::from_f32(&[n, k], wv.clone()).unwrap(), None)
            .unwrap(),
    );
    let want: Vec<f32> = product.iter().zip(&y0).map(|(p, y)| p + y).collect();
    (bf16_on(&[t, k], &xv, dev), bf16_on(&[n, k], &wv, dev), y0, want)
}

#[test]
fn the_wide_search_of_an_accumulating_gemm_never_touches_y_and_every_candidate_adds_the_product() {
    // The wide search (`CLEANGATE_ACC_GEMM_SEARCH`, here `set_wide_search`): an accumulating GEMM is timed over the heuristic's
    // candidates, split-K copies and the enumerated algorithms, on a scratch output. y must come out as
    // y0 + x·Wᵀ exactly once, and every candidate, chosen, must compute that sum.
    use crate::cuda::blas::{tune_records, Epilogue, GemmShape, GemmTypes};
    use crate::cuda::launch::ptr;
    for dev in test_devices() {
        let Device::Cuda(b) = &dev else { continue };
        let blas = b.blas(crate::StreamRole::Serve).expect("blas");
        // Deep enough that splitting K is worth offering (16 k-steps of 64 and more).
        let (t, k, n) = (37usize, 1536usize, 192usize);
        let (x, w, y0, want) = accumulate_case(&dev, (t, k, n), 11, 0.05);
        let on = |dims: &[usize], v: &[f32]| bf16_on(dims, v, &dev);
        let s = &b.stream;
        let shape = GemmShape { t, k, n };
        let records_before = tune_records().len();
        blas.set_wide_search(true);
        let y = on(&[t, n], &y0);
        // SAFETY: x (t·k), w (n·k), y (t·n) bf16, separate allocations; y is read and written in place.
        let run = |y: &Tensor| unsafe {
            blas.linear_raw(GemmTypes::Bf16, shape, Epilogue::Accumulate, ptr(&x, s)?, ptr(&w, s)?, 0, ptr(y, s)?)
        };
        run(&y).expect("accumulating gemm (tuned)");
        blas.set_wide_search(crate::cuda::blas::wide_search_default());
        assert_close(&host(&y), &want, 2e-2, 2e-2);
        let record = tune_records()[records_before..]
            .iter()
            .find(|r| r.shape == shape && r.epilogue == Epilogue::Accumulate)
            .copied()
            .expect("the wide search timed the accumulating shape");
        assert!(record.pick_diff <= 1e-2, "{record:?}");
        let algos = blas.candidate_algos(GemmTypes::Bf16, shape, Epilogue::Accumulate, 1);
        assert_eq!(algos.len(), record.candidates);
        // Under `all` the split-K copies are there; under `cluster` (the default) or `0` not.
        if crate::cuda::blas::widening_default() == crate::cuda::gemm_candidates::Widening::All {
            assert!(algos.iter().any(|a| a.2 > 1), "no split-K candidate was accepted: {algos:?}");
        }
        assert!(record.candidates >= record.heuristic_candidates, "{record:?}");
        eprintln!("wide search: {} candidates, pick {:?} (rank {})", algos.len(), record.best_algo, record.best_rank);
        for rank in 0..algos.len() {
            assert!(blas.choose(GemmTypes::Bf16, shape, Epilogue::Accumulate, 1, rank) >= 1);
            let y = on(&[t, n], &y0);
            run(&y).expect("accumulating gemm");
            let got = host(&y);
            let bad = got.iter().zip(&want).filter(|(g, w)| (*g - *w).abs() > 2e-2 + 2e-2 * w.abs()).count();
            assert_eq!(bad, 0, "candidate {rank} {:?}: {bad} of {} elements off", algos[rank], got.len());
        }
        blas.choose(GemmTypes::Bf16, shape, Epilogue::Accumulate, 1, record.best_rank);
    }
}

#[test]
fn the_graph_stage_of_a_big_accumulating_gemm_adds_the_product_once_and_leaves_the_stream_usable() {
    // A W past a quarter of the L2 (4096 × 4096 bf16, 32 MB): with `CLEANGATE_ACC_GEMM_GRAPH=1` the accumulating
    // GEMM's finalists are timed again as graphs over rotated copies of W (`blas::graph_finalists_default`), on the
    // tuning stream, writing the scratch output; without it, the same sum by the single-run ranking. y must come out as y0 + x·Wᵀ once, the record must say what the stage did, and the handle must run
    // the same GEMM again (no capture left open on its streams).
    use crate::cuda::blas::{graph_finalists_default, tune_records, Epilogue, GemmShape, GemmTypes};
    use crate::cuda::launch::ptr;
    for dev in test_devices() {
        let Device::Cuda(b) = &dev else { continue };
        let blas = b.blas(crate::StreamRole::Serve).expect("blas");
        let (t, k, n) = (16usize, 4096usize, 4096usize);
        let (x, w, y0, want) = accumulate_case(&dev, (t, k, n), 12, 1.0 / 64.0);
        let on = |dims: &[usize], v: &[f32]| bf16_on(dims, v, &dev);
        let s = &b.stream;
        let shape = GemmShape { t, k, n };
        let records_before = tune_records().len();
        blas.set_wide_search(true);
        // SAFETY: x (t·k), w (n·k), y (t·n) bf16, separate allocations; y is read and written in place.
        let run = |y: &Tensor| unsafe {
            blas.linear_raw(GemmTypes::Bf16, shape, Epilogue::Accumulate, ptr(&x, s)?, ptr(&w, s)?, 0, ptr(y, s)?)
        };
        let y = on(&[t, n], &y0);
        run(&y).expect("accumulating gemm (tuned, graph stage)");
        assert_close(&host(&y), &want, 2e-2, 2e-2);
        let again = on(&[t, n], &y0);
        run(&again).expect("accumulating gemm (cached plan)");
        assert_close(&host(&again), &want, 2e-2, 2e-2);
        blas.set_wide_search(crate::cuda::blas::wide_search_default());
        let record = tune_records()[records_before..]
            .iter()
            .find(|r| r.shape == shape && r.epilogue == Epilogue::Accumulate)
            .copied()
            .expect("the accumulating shape was timed");
        assert!(record.pick_diff <= 1e-2, "{record:?}");
        if graph_finalists_default() {
            assert!(record.graph_finalists >= 1, "the graph stage never looked at this shape: {record:?}");
        }
        if let Some((alone, chosen)) = record.graph_ms {
            assert!(alone > 0.0 && chosen > 0.0 && chosen <= alone, "{record:?}");
            assert!(record.graph_finalists >= 2, "{record:?}");
        }
        eprintln!(
            "graph stage: {} finalists, alone rank {}, chosen rank {}, {:?} ms a launch",
            record.graph_finalists, record.alone_rank, record.best_rank, record.graph_ms
        );
    }
}
