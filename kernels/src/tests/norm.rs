//! layernorm and rmsnorm. The hand cases use a large eps so that dropping it changes the answer.

use super::*;
use crate::checks;
use crate::error::KernelError;
use crate::norm::{layernorm, rmsnorm};
use crate::testutil::assert_close;

#[test]
fn layernorm_by_hand_eps_matters() {
    // x = [1, −1]: mean 0, var 1; eps = 1 → 1/√2. w = [2, 1], b = [0.5, 0]: y = [0.5 + √2, −1/√2].
    // Without eps the result would be [2.5, −1].
    for dev in test_devices() {
        let (abs, rel) = hand_tol(&dev);
        let x = f32_on(&[1, 2], &[1.0, -1.0], &dev);
        let (w, b) = (f32_on(&[2], &[2.0, 1.0], &dev), f32_on(&[2], &[0.5, 0.0], &dev));
        if let Some(y) = on_device(&dev, layernorm(&x, &w, &b, 1.0)) {
            assert_close(&host(&y), &[0.5 + std::f32::consts::SQRT_2, -std::f32::consts::FRAC_1_SQRT_2], abs, rel);
        }
    }
}

#[test]
fn layernorm_seeded_against_f64() {
    run_check(checks::layernorm_check);
}

#[test]
fn layernorm_edges_constant_row_nan_and_empty() {
    // A constant row has variance 0: with eps the output is exactly the bias (0/0 = NaN without eps).
    let x = Tensor::from_f32(&[2, 3], vec![3.0, 3.0, 3.0, 1.0, f32::NAN, 2.0]).unwrap();
    let w = Tensor::from_f32(&[3], vec![1.0, 2.0, 3.0]).unwrap();
    let b = Tensor::from_f32(&[3], vec![0.1, 0.2, 0.3]).unwrap();
    let y = host(&layernorm(&x, &w, &b, 1e-5).unwrap());
    assert_eq!(&y[..3], &[0.1, 0.2, 0.3]);
    assert!(y[3..].iter().all(|v| v.is_nan()), "a NaN poisons its row: {y:?}");
    // One column: x − mean = 0 → bias.
    let one = layernorm(
        &Tensor::from_f32(&[1, 1], vec![5.0]).unwrap(),
        &Tensor::from_f32(&[1], vec![4.0]).unwrap(),
        &Tensor::from_f32(&[1], vec![-1.0]).unwrap(),
        1e-5,
    )
    .unwrap();
    assert_eq!(host(&one), vec![-1.0]);
    // (2, 0) does not panic.
    let e = Tensor::from_f32(&[2, 0], vec![]).unwrap();
    let z = Tensor::from_f32(&[0], vec![]).unwrap();
    assert_eq!(layernorm(&e, &z, &z, 1e-5).unwrap().dims(), &[2, 0]);
    assert!(matches!(
        layernorm(&x, &b, &Tensor::from_f32(&[2], vec![0.0; 2]).unwrap(), 1e-5),
        Err(KernelError::Shape { arg: "bias", .. })
    ));
    assert!(matches!(layernorm(&x, &z, &b, 1e-5), Err(KernelError::Shape { arg: "weight", .. })));
}

#[test]
fn rmsnorm_by_hand_eps_matters() {
    // x = [1, 1], eps = 3: 1/√(1 + 3) = 0.5 → y = w·0.5 (1 without eps). x = [3, 4], eps 0: 1/√12.5.
    for dev in test_devices() {
        let (abs, rel) = hand_tol(&dev);
        let w = f32_on(&[2], &[2.0, -4.0], &dev);
        if let Some(y) = on_device(&dev, rmsnorm(&f32_on(&[1, 2], &[1.0, 1.0], &dev), &w, 3.0)) {
            assert_close(&host(&y), &[1.0, -2.0], abs, rel);
        }
        let r = 1.0 / 12.5f32.sqrt();
        if let Some(y) = on_device(&dev, rmsnorm(&f32_on(&[1, 2], &[3.0, 4.0], &dev), &w, 0.0)) {
            assert_close(&host(&y), &[6.0 * r, -16.0 * r], abs, rel);
        }
    }
}

#[test]
fn rmsnorm_seeded_against_f64() {
    run_check(checks::rmsnorm_check);
}

#[test]
fn rmsnorm_edges_zero_row_inf_and_empty() {
    // A zero row: 0·rsqrt(0 + eps) = 0 (0·inf = NaN if eps were dropped).
    let x = Tensor::from_f32(&[2, 2], vec![0.0, 0.0, f32::INFINITY, 1.0]).unwrap();
    let w = Tensor::from_f32(&[2], vec![1.0, 1.0]).unwrap();
    let y = host(&rmsnorm(&x, &w, 1e-6).unwrap());
    assert_eq!(&y[..2], &[0.0, 0.0]);
    assert!(y[2].is_nan(), "inf/inf is NaN: {y:?}");
    let e = Tensor::from_f32(&[3, 0], vec![]).unwrap();
    assert_eq!(rmsnorm(&e, &Tensor::from_f32(&[0], vec![]).unwrap(), 1e-6).unwrap().dims(), &[3, 0]);
    assert!(matches!(
        rmsnorm(&x, &Tensor::from_f32(&[3], vec![0.0; 3]).unwrap(), 1e-6),
        Err(KernelError::Shape { op: "rmsnorm", arg: "weight", .. })
    ));
    let xi = Tensor::from_i32(&[1, 2], vec![1, 2]).unwrap();
    assert!(matches!(rmsnorm(&xi, &w, 1e-6), Err(KernelError::DType { arg: "x", .. })));
}
