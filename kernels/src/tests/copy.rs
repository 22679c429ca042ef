//! copy_block and the layout ops built on it (concat/split/slice of rows and columns, duplicate, cast).
//! Every dtype the model moves (f32, bf16, i32, u8); bad blocks, shapes and dtypes are typed errors.

use half::bf16;

use super::*;
use crate::copy::{cast, concat_cols, concat_rows, copy_block, duplicate, slice_cols, slice_rows, split_cols};
use crate::dtype::DType;
use crate::error::KernelError;
use crate::testutil::Rng;

#[test]
fn copy_block_by_hand() {
    for dev in test_devices() {
        let src = f32_on(&[3, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0], &dev);
        let mut dst = f32_on(&[3, 4], &[0.0; 12], &dev);
        if on_device(&dev, copy_block(&mut dst, (1, 2), &src, (0, 1), (2, 2))).is_some() {
            assert_eq!(host(&dst), vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 3.0, 0.0, 0.0, 5.0, 6.0]);
        }
    }
}

#[test]
fn concat_and_split_round_trip_seeded() {
    let mut rng = Rng::new(7);
    for dev in test_devices() {
        let (t, w) = (5, [3usize, 1, 4]);
        let vals: Vec<Vec<f32>> = w.iter().map(|&wi| rng.vec_normal(t * wi, 1.0)).collect();
        let parts: Vec<Tensor> = w.iter().zip(&vals).map(|(&wi, v)| f32_on(&[t, wi], v, &dev)).collect();
        let refs: Vec<&Tensor> = parts.iter().collect();
        let Some(cat) = on_device(&dev, concat_cols(&refs)) else { continue };
        assert_eq!(cat.dims(), &[t, 8]);
        let c = host(&cat);
        for r in 0..t {
            assert_eq!(&c[r * 8..r * 8 + 3], &vals[0][r * 3..r * 3 + 3]);
            assert_eq!(c[r * 8 + 3], vals[1][r]);
            assert_eq!(&c[r * 8 + 4..r * 8 + 8], &vals[2][r * 4..r * 4 + 4]);
        }
        let back = split_cols(&cat, &w).unwrap();
        for (b, v) in back.iter().zip(&vals) {
            assert_eq!(&host(b), v);
        }
        let rows = concat_rows(&[&parts[0], &parts[0]]).unwrap();
        assert_eq!(rows.dims(), &[2 * t, 3]);
        assert_eq!(host(&slice_rows(&rows, t, 2 * t).unwrap()), vals[0]);
        assert_eq!(host(&slice_cols(&cat, 3, 4).unwrap()), vals[1]);
    }
}

#[test]
fn every_dtype_and_duplicate() {
    for dev in test_devices() {
        let b = Tensor::from_bf16(&[2, 2], [1.5f32, -2.0, 3.25, 0.0].map(bf16::from_f32).to_vec())
            .and_then(|t| t.to_device(&dev))
            .unwrap();
        let i = Tensor::from_i32(&[2, 2], vec![1, -2, 3, i32::MAX]).and_then(|t| t.to_device(&dev)).unwrap();
        let u = Tensor::from_u8(&[2, 2, 1], vec![0, 7, 200, 255]).and_then(|t| t.to_device(&dev)).unwrap();
        let Some(bc) = on_device(&dev, concat_rows(&[&b, &b])) else { continue };
        assert_eq!(bc.dtype(), DType::Bf16);
        assert_eq!(host(&bc), vec![1.5, -2.0, 3.25, 0.0, 1.5, -2.0, 3.25, 0.0]);
        let ic = concat_cols(&[&i, &i]).unwrap();
        assert_eq!(
            ic.to_host_storage().unwrap(),
            crate::HostStorage::I32(vec![1, -2, 1, -2, 3, i32::MAX, 3, i32::MAX])
        );
        let ud = duplicate(&u).unwrap();
        assert_eq!(ud.dims(), &[2, 2, 1]);
        assert_eq!(ud.to_host_storage().unwrap(), crate::HostStorage::U8(vec![0, 7, 200, 255]));
        let id = duplicate(&i).unwrap();
        assert_eq!(id.to_host_storage().unwrap(), i.to_host_storage().unwrap());
        // cast on the device: f32 → bf16 rounds to nearest even, bf16 → f32 is exact.
        let f = f32_on(&[3], &[1.0, 1.0 + 1.0 / 256.0, f32::NAN], &dev);
        let fb = cast(&f, DType::Bf16).unwrap();
        assert_eq!(fb.dtype(), DType::Bf16);
        let back = host(&cast(&fb, DType::F32).unwrap());
        assert_eq!(&back[..2], &[1.0, 1.0]);
        assert!(back[2].is_nan());
        assert_eq!(host(&cast(&f, DType::F32).unwrap())[..2], [1.0, 1.0 + 1.0 / 256.0]);
    }
}

#[test]
fn edges_empty_and_errors() {
    for dev in test_devices() {
        let x = f32_on(&[2, 3], &[0.0; 6], &dev);
        // empty results are fine
        let Some(e) = on_device(&dev, slice_rows(&x, 1, 1)) else { continue };
        assert_eq!(e.dims(), &[0, 3]);
        assert_eq!(slice_cols(&x, 3, 3).unwrap().dims(), &[2, 0]);
        assert_eq!(duplicate(&f32_on(&[0, 4], &[], &dev)).unwrap().dims(), &[0, 4]);
        // out-of-range blocks
        assert!(matches!(slice_rows(&x, 1, 3), Err(KernelError::Invalid { op: "slice_rows", .. })));
        assert!(matches!(slice_cols(&x, 2, 1), Err(KernelError::Invalid { op: "slice_cols", .. })));
        let mut d = f32_on(&[2, 2], &[0.0; 4], &dev);
        assert!(matches!(copy_block(&mut d, (1, 1), &x, (0, 0), (2, 1)), Err(KernelError::Invalid { .. })));
        assert!(matches!(copy_block(&mut d, (0, 0), &x, (0, 2), (1, 2)), Err(KernelError::Invalid { .. })));
        assert!(matches!(copy_block(&mut d, (usize::MAX, 0), &x, (0, 0), (1, 1)), Err(KernelError::Invalid { .. })));
        assert_eq!(host(&d), vec![0.0; 4], "a rejected copy writes nothing");
        // shapes and dtypes
        let y = f32_on(&[3, 2], &[0.0; 6], &dev);
        assert!(matches!(concat_rows(&[&x, &y]), Err(KernelError::Shape { op: "concat_rows", .. })));
        assert!(matches!(concat_cols(&[&x, &y]), Err(KernelError::Shape { op: "concat_cols", .. })));
        assert!(matches!(split_cols(&x, &[1, 1]), Err(KernelError::Shape { op: "split_cols", .. })));
        assert!(matches!(concat_rows(&[]), Err(KernelError::Invalid { .. })));
        let xb = cast(&x, DType::Bf16).unwrap();
        assert!(matches!(concat_rows(&[&x, &xb]), Err(KernelError::DType { op: "copy_block", .. })));
        let v = f32_on(&[6], &[0.0; 6], &dev);
        assert!(matches!(slice_rows(&v, 0, 1), Err(KernelError::Shape { .. })));
    }
    if std::env::var("CLEANGATE_CUDA_TESTS").is_ok_and(|v| v == "1") {
        let devs = test_devices();
        let (c, g) = (&devs[0], &devs[1]);
        let a = f32_on(&[1, 1], &[1.0], c);
        let b = f32_on(&[1, 1], &[1.0], g);
        assert!(matches!(concat_rows(&[&a, &b]), Err(KernelError::DeviceMismatch { .. })));
    }
}
