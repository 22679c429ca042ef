//! gather_rows, scatter_rows, embedding. A bad index is `KernelError::Index` naming the index.

use half::bf16;

use super::*;
use crate::checks;
use crate::error::KernelError;
use crate::gather::{embedding, gather_rows, scatter_rows};

#[test]
fn gather_by_hand() {
    for dev in test_devices() {
        let x = f32_on(&[3, 2], &[0.0, 1.0, 10.0, 11.0, 20.0, 21.0], &dev);
        if let Some(y) = on_device(&dev, gather_rows(&x, &i32_on(&[2, 0, 2], &dev))) {
            assert_eq!(y.dims(), &[3, 2]);
            assert_eq!(host(&y), vec![20.0, 21.0, 0.0, 1.0, 20.0, 21.0]);
        }
    }
}

#[test]
fn gather_seeded() {
    run_check(checks::gather);
}

#[test]
fn gather_edges_bad_index_and_empty() {
    let x = Tensor::from_f32(&[3, 2], vec![f32::NAN; 6]).unwrap();
    for bad in [3, -1] {
        let e = gather_rows(&x, &Tensor::from_i32(&[2], vec![0, bad]).unwrap());
        assert_eq!(e.unwrap_err(), KernelError::Index { op: "gather_rows", arg: "idx", index: bad as i64, len: 3 });
    }
    let y = gather_rows(&x, &Tensor::from_i32(&[0], vec![]).unwrap()).unwrap();
    assert_eq!(y.dims(), &[0, 2]);
    assert!(host(&gather_rows(&x, &Tensor::from_i32(&[1], vec![1]).unwrap()).unwrap()).iter().all(|v| v.is_nan()));
    assert!(matches!(
        gather_rows(&x, &Tensor::from_f32(&[1], vec![0.0]).unwrap()),
        Err(KernelError::DType { arg: "idx", .. })
    ));
}

#[test]
fn scatter_by_hand() {
    for dev in test_devices() {
        let mut d = f32_on(&[3, 2], &[0.0; 6], &dev);
        let s = f32_on(&[2, 2], &[1.0, 2.0, 3.0, 4.0], &dev);
        if on_device(&dev, scatter_rows(&mut d, &s, &i32_on(&[2, 0], &dev))).is_some() {
            assert_eq!(host(&d), vec![3.0, 4.0, 0.0, 0.0, 1.0, 2.0]);
        }
    }
}

#[test]
fn scatter_seeded() {
    run_check(checks::scatter);
}

#[test]
fn scatter_edges_bad_index_shape_and_gather_round_trip() {
    let mut d = Tensor::from_f32(&[3, 2], vec![0.0; 6]).unwrap();
    let s = Tensor::from_f32(&[1, 2], vec![1.0, 2.0]).unwrap();
    let e = scatter_rows(&mut d, &s, &Tensor::from_i32(&[1], vec![7]).unwrap());
    assert_eq!(e.unwrap_err(), KernelError::Index { op: "scatter_rows", arg: "idx", index: 7, len: 3 });
    assert_eq!(host(&d), vec![0.0; 6], "a rejected scatter writes nothing");
    let e = scatter_rows(&mut d, &s, &Tensor::from_i32(&[2], vec![0, 1]).unwrap());
    assert!(matches!(e, Err(KernelError::Shape { arg: "src", .. })));
    // scatter(gather(x, idx), idx) into zeros restores exactly the gathered rows (deletion compaction and back).
    let x = Tensor::from_f32(&[4, 1], vec![5.0, 6.0, 7.0, 8.0]).unwrap();
    let idx = Tensor::from_i32(&[2], vec![3, 1]).unwrap();
    let mut z = Tensor::from_f32(&[4, 1], vec![0.0; 4]).unwrap();
    scatter_rows(&mut z, &gather_rows(&x, &idx).unwrap(), &idx).unwrap();
    assert_eq!(host(&z), vec![0.0, 6.0, 0.0, 8.0]);
}

#[test]
fn embedding_by_hand_f32() {
    for dev in test_devices() {
        let t = f32_on(&[3, 2], &[0.0, 0.5, 1.0, 1.5, 2.0, 2.5], &dev);
        if let Some(y) = on_device(&dev, embedding(&t, &i32_on(&[1, 1, 0], &dev))) {
            assert_eq!(host(&y), vec![1.0, 1.5, 1.0, 1.5, 0.0, 0.5]);
        }
    }
}

#[test]
fn embedding_bf16_seeded() {
    run_check(checks::embedding_check);
}

#[test]
fn embedding_edges_bad_id_and_dtype() {
    let t = Tensor::from_bf16(&[2, 2], vec![bf16::ONE; 4]).unwrap();
    let e = embedding(&t, &Tensor::from_i32(&[1], vec![2]).unwrap());
    assert_eq!(e.unwrap_err(), KernelError::Index { op: "embedding", arg: "ids", index: 2, len: 2 });
    let e = embedding(&t, &Tensor::from_i32(&[1], vec![i32::MIN]).unwrap());
    assert!(matches!(e, Err(KernelError::Index { index, .. }) if index == i32::MIN as i64));
    let ti = Tensor::from_i32(&[2, 2], vec![0; 4]).unwrap();
    assert!(matches!(
        embedding(&ti, &Tensor::from_i32(&[1], vec![0]).unwrap()),
        Err(KernelError::DType { arg: "table", .. })
    ));
    assert_eq!(embedding(&t, &Tensor::from_i32(&[0], vec![]).unwrap()).unwrap().dims(), &[0, 2]);
}
