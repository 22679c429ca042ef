//! gelu (exact erf), relu, swiglu, residual add, layerscale.

use super::*;
use crate::activation::{add_inplace, gelu_inplace, layerscale_inplace, relu_inplace, swiglu};
use crate::checks;
use crate::error::KernelError;
use crate::testutil::assert_close;

/// Applies an in-place op on every device and returns the host results.
fn inplace_each(x: &[f32], op: fn(&mut Tensor) -> Result<()>) -> Vec<(Device, Vec<f32>)> {
    let mut outs = Vec::new();
    for dev in test_devices() {
        let mut t = f32_on(&[1, x.len()], x, &dev);
        if on_device(&dev, op(&mut t)).is_some() {
            outs.push((dev, host(&t)));
        }
    }
    outs
}

#[test]
fn gelu_known_values() {
    // Φ-based exact values; the tanh approximation gives gelu(1) = 0.841192 and fails this.
    for (dev, y) in inplace_each(&[1.0, -1.0, 0.0, 3.0, -3.0, 0.5], gelu_inplace) {
        let (abs, rel) = hand_tol(&dev);
        assert_close(&y, &[0.8413447, -0.1586553, 0.0, 2.9959502, -0.0040496886, 0.34573123], abs, rel);
    }
}

#[test]
fn gelu_seeded_against_erfc() {
    run_check(checks::gelu);
}

#[test]
fn gelu_non_finite() {
    for (_, y) in inplace_each(&[f32::NAN, f32::INFINITY, -30.0], gelu_inplace) {
        assert!(y[0].is_nan());
        assert_eq!(y[1], f32::INFINITY);
        assert_eq!(y[2], 0.0);
    }
}

#[test]
fn relu_by_hand() {
    for (_, y) in inplace_each(&[-1.0, 0.0, 2.5, -0.0, 1e-30], relu_inplace) {
        assert_eq!(y, vec![0.0, 0.0, 2.5, 0.0, 1e-30]);
    }
}

#[test]
fn relu_seeded() {
    run_check(checks::relu);
}

#[test]
fn relu_non_finite_propagates_nan() {
    for (_, y) in inplace_each(&[f32::NAN, f32::NEG_INFINITY, f32::INFINITY], relu_inplace) {
        assert!(y[0].is_nan());
        assert_eq!(&y[1..], &[0.0, f32::INFINITY]);
    }
    // Wrong dtype is typed.
    let mut t = Tensor::from_i32(&[2], vec![1, -1]).unwrap();
    assert!(matches!(relu_inplace(&mut t), Err(KernelError::DType { op: "relu", .. })));
}

#[test]
fn swiglu_by_hand() {
    // silu(1) = 1·σ(1) = 0.7310586, silu(−1) = −0.26894142.
    for dev in test_devices() {
        let (abs, rel) = hand_tol(&dev);
        let g = f32_on(&[1, 3], &[1.0, 0.0, -1.0], &dev);
        let u = f32_on(&[1, 3], &[2.0, 5.0, 1.0], &dev);
        if let Some(y) = on_device(&dev, swiglu(&g, &u)) {
            assert_close(&host(&y), &[1.4621172, 0.0, -0.26894142], abs, rel);
        }
    }
}

#[test]
fn swiglu_seeded_against_tanh_sigmoid() {
    run_check(checks::swiglu_check);
}

#[test]
fn swiglu_edges() {
    let g = Tensor::from_f32(&[1, 3], vec![-100.0, f32::NAN, 100.0]).unwrap();
    let u = Tensor::from_f32(&[1, 3], vec![3.0, 1.0, 0.5]).unwrap();
    let y = host(&swiglu(&g, &u).unwrap());
    assert_eq!(y[0], 0.0, "a very negative gate gives 0, not NaN");
    assert!(y[1].is_nan());
    assert_eq!(y[2], 50.0);
    let bad = Tensor::from_f32(&[3, 1], vec![0.0; 3]).unwrap();
    assert!(matches!(swiglu(&g, &bad), Err(KernelError::Shape { op: "swiglu", arg: "up", .. })));
}

#[test]
fn add_by_hand() {
    for dev in test_devices() {
        let mut x = f32_on(&[2, 2], &[1.0, 2.0, 3.0, 4.0], &dev);
        let r = f32_on(&[2, 2], &[0.5, -2.0, 0.0, 10.0], &dev);
        if on_device(&dev, add_inplace(&mut x, &r)).is_some() {
            assert_eq!(host(&x), vec![1.5, 0.0, 3.0, 14.0]);
        }
    }
}

#[test]
fn add_seeded() {
    run_check(checks::add);
}

#[test]
fn add_edges() {
    let mut x = Tensor::from_f32(&[1, 2], vec![f32::INFINITY, 1.0]).unwrap();
    add_inplace(&mut x, &Tensor::from_f32(&[1, 2], vec![f32::NEG_INFINITY, 2.0]).unwrap()).unwrap();
    let y = host(&x);
    assert!(y[0].is_nan());
    assert_eq!(y[1], 3.0);
    let r = Tensor::from_f32(&[2, 1], vec![0.0; 2]).unwrap();
    assert!(matches!(add_inplace(&mut x, &r), Err(KernelError::Shape { op: "add", .. })));
    let mut e = Tensor::from_f32(&[0, 4], vec![]).unwrap();
    add_inplace(&mut e, &Tensor::from_f32(&[0, 4], vec![]).unwrap()).unwrap();
}

#[test]
fn layerscale_by_hand() {
    for dev in test_devices() {
        let mut x = f32_on(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &dev);
        let g = f32_on(&[3], &[0.5, -1.0, 0.0], &dev);
        if on_device(&dev, layerscale_inplace(&mut x, &g)).is_some() {
            assert_eq!(host(&x), vec![0.5, -2.0, 0.0, 2.0, -5.0, 0.0]);
        }
    }
}

#[test]
fn layerscale_seeded() {
    run_check(checks::layerscale);
}

#[test]
fn layerscale_edges() {
    let mut x = Tensor::from_f32(&[1, 1], vec![f32::NAN]).unwrap();
    layerscale_inplace(&mut x, &Tensor::from_f32(&[1], vec![2.0]).unwrap()).unwrap();
    assert!(host(&x)[0].is_nan());
    assert!(matches!(
        layerscale_inplace(&mut x, &Tensor::from_f32(&[2], vec![1.0; 2]).unwrap()),
        Err(KernelError::Shape { op: "layerscale", arg: "gamma", .. })
    ));
    let mut x3 = Tensor::from_f32(&[1, 1, 1], vec![1.0]).unwrap();
    assert!(matches!(
        layerscale_inplace(&mut x3, &Tensor::from_f32(&[1], vec![1.0]).unwrap()),
        Err(KernelError::Shape { arg: "x", .. })
    ));
}
