//! matmul `y = x·Wᵀ (+ bias)`: f32 and bf16 weights, with and without bias.

use half::bf16;

use super::*;
use crate::checks;
use crate::error::KernelError;
use crate::matmul::{matmul, matmul_into};
use crate::testutil::assert_close;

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
