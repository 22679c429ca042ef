//! top-k with the gate's tie rule: equal scores → the lower position wins; NaN ranks last.

use super::*;
use crate::checks;
use crate::error::KernelError;
use crate::topk::topk;

fn topk_each(s: &[f32], k: usize) -> Vec<Vec<i32>> {
    let mut outs = Vec::new();
    for dev in test_devices() {
        if let Some(t) = on_device(&dev, topk(&f32_on(&[s.len()], s, &dev), k)) {
            outs.push(host(&t).into_iter().map(|v| v as i32).collect());
        }
    }
    outs
}

#[test]
fn topk_by_hand_with_ties() {
    for got in topk_each(&[0.5, 0.9, 0.5, 0.1, 0.9], 3) {
        assert_eq!(got, vec![0, 1, 4], "0.9@1, 0.9@4, then the tie 0.5@0 vs 0.5@2 goes to 0");
    }
    for got in topk_each(&[1.0, 1.0, 1.0, 1.0], 2) {
        assert_eq!(got, vec![0, 1]);
    }
    for got in topk_each(&[-0.0, 0.0], 1) {
        assert_eq!(got, vec![0], "−0 and +0 are equal scores");
    }
}

#[test]
fn topk_seeded_against_repeated_selection() {
    run_check(checks::topk_check);
}

#[test]
fn topk_nan_ranks_last() {
    for got in topk_each(&[f32::NAN, f32::NEG_INFINITY, 0.0], 2) {
        assert_eq!(got, vec![1, 2], "−inf still beats NaN");
    }
    for got in topk_each(&[f32::NAN, f32::NAN, 1.0], 2) {
        assert_eq!(got, vec![0, 2], "then NaNs tie by position");
    }
}

#[test]
fn topk_k0_kn_and_k_too_large() {
    let s = [3.0, 1.0, 2.0];
    for got in topk_each(&s, 0) {
        assert!(got.is_empty());
    }
    for got in topk_each(&s, 3) {
        assert_eq!(got, vec![0, 1, 2]);
    }
    for got in topk_each(&[7.0], 1) {
        assert_eq!(got, vec![0]);
    }
    let t = Tensor::from_f32(&[3], s.to_vec()).unwrap();
    assert!(matches!(topk(&t, 4), Err(KernelError::Invalid { op: "topk", .. })));
    let e = Tensor::from_f32(&[0], vec![]).unwrap();
    assert_eq!(topk(&e, 0).unwrap().dims(), &[0]);
    let m = Tensor::from_f32(&[1, 3], s.to_vec()).unwrap();
    assert!(matches!(topk(&m, 1), Err(KernelError::Invalid { .. })));
    let i = Tensor::from_i32(&[3], vec![1, 2, 3]).unwrap();
    assert!(matches!(topk(&i, 1), Err(KernelError::DType { arg: "scores", .. })));
}
