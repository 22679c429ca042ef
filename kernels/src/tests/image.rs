//! Tests of `image.rs`: hand-computed pixels, Pillow/TensorFlow goldens (kernels/golden/image_golden.rs), the
//! seeded checks against the independent re-derivations, and shape/dtype/edge cases. Each body runs on every
//! device of `test_devices()`.

use crate::checks;
use crate::error::{KernelError, Result};
use crate::image::*;
use crate::tensor::Tensor;
use crate::testutil::{on_device, test_devices, Rng};

mod golden {
    include!("../../golden/image_golden.rs");
}

fn fnv1a64(b: &[u8]) -> u64 {
    b.iter().fold(0xCBF2_9CE4_8422_2325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x100_0000_01B3))
}

fn u8s_of(v: Vec<f32>) -> Vec<u8> {
    v.into_iter().map(|x| x as u8).collect()
}

fn img(h: usize, w: usize, px: Vec<u8>) -> Tensor {
    Tensor::from_u8(&[h, w, 3], px).expect("test image")
}

/// Runs `op` on every device and returns the host bytes per device (devices where it is unsupported skipped).
fn run_u8(t: &Tensor, op: impl Fn(&Tensor) -> Result<Tensor>) -> Vec<(String, Vec<u8>, Vec<usize>)> {
    let mut outs = Vec::new();
    for dev in test_devices() {
        let x = t.to_device(&dev).expect("to_device");
        if let Some(y) = on_device(&dev, op(&x)) {
            outs.push((dev.name(), u8s_of(y.to_vec_f32().expect("to host")), y.dims().to_vec()));
        }
    }
    outs
}

#[test]
fn resize_same_size_is_an_exact_copy() {
    let px = Rng::new(3).vec_u8(5 * 7 * 3);
    for (dev, out, dims) in run_u8(&img(5, 7, px.clone()), |x| resize_u8(x, 5, 7)) {
        assert_eq!(dims, vec![5, 7, 3], "{dev}");
        assert_eq!(out, px, "{dev}");
    }
}

#[test]
fn resize_2x2_to_1x1_by_hand() {
    // Horizontal pass first into u8: row 0 (0+10)/2 = 5, row 1 (20+31)/2 = 25.5 → 26 (round half up);
    // then vertical (5+26)/2 = 15.5 → 16. A float-intermediate resize would give round(15.25) = 15.
    let px = vec![0, 1, 2, 10, 1, 2, 20, 1, 2, 31, 1, 2];
    for (dev, out, _) in run_u8(&img(2, 2, px), |x| resize_u8(x, 1, 1)) {
        assert_eq!(out, vec![16, 1, 2], "{dev}");
    }
}

#[test]
fn resize_of_a_constant_image_stays_constant() {
    let px: Vec<u8> = (0..37 * 23).flat_map(|_| [10u8, 200, 77]).collect();
    for (oh, ow) in [(11, 7), (224, 224), (1, 1), (37, 5), (50, 23)] {
        for (dev, out, _) in run_u8(&img(37, 23, px.clone()), |x| resize_u8(x, oh, ow)) {
            let want: Vec<u8> = (0..oh * ow).flat_map(|_| [10u8, 200, 77]).collect();
            assert_eq!(out, want, "{dev} {oh}x{ow}");
        }
    }
}

#[test]
fn resize_matches_pillow_bilinear_to_the_bit() {
    for g in golden::RESIZE {
        let px = Rng::new(g.seed).vec_u8(g.h * g.w * 3);
        for (dev, out, dims) in run_u8(&img(g.h, g.w, px), |x| resize_u8(x, g.oh, g.ow)) {
            assert_eq!(dims, vec![g.oh, g.ow, 3]);
            if !g.out.is_empty() {
                let bad: Vec<_> = out.iter().zip(g.out).enumerate().filter(|(_, (a, b))| a != b).take(5).collect();
                assert!(
                    bad.is_empty(),
                    "{dev} {}x{}→{}x{}: first (index, (got, pillow)) {bad:?}",
                    g.h,
                    g.w,
                    g.oh,
                    g.ow
                );
            }
            assert_eq!(
                fnv1a64(&out),
                g.fnv,
                "{dev} {}x{}→{}x{}: output hash differs from Pillow's",
                g.h,
                g.w,
                g.oh,
                g.ow
            );
        }
    }
}

#[test]
fn resize_seeded_against_the_direct_2d_filter() {
    for dev in test_devices() {
        if let Some(c) = on_device(&dev, checks::resize(&dev)) {
            assert!(c.ok(), "{}: {}", dev.name(), c.report());
        }
    }
}

#[test]
fn resize_rejects_bad_shapes_dtypes_and_sizes() {
    let gray = Tensor::from_u8(&[4, 4], vec![0; 16]).unwrap();
    assert!(matches!(resize_u8(&gray, 2, 2), Err(KernelError::Shape { op: "resize_u8", .. })));
    let rgba = Tensor::from_u8(&[2, 2, 4], vec![0; 16]).unwrap();
    assert!(matches!(resize_u8(&rgba, 2, 2), Err(KernelError::Shape { .. })));
    let f = Tensor::from_f32(&[2, 2, 3], vec![0.0; 12]).unwrap();
    assert!(matches!(resize_u8(&f, 2, 2), Err(KernelError::DType { arg: "img", .. })));
    let ok = img(2, 2, vec![0; 12]);
    assert!(matches!(resize_u8(&ok, 0, 2), Err(KernelError::Invalid { .. })));
    let empty = img(0, 3, vec![]);
    assert!(matches!(resize_u8(&empty, 2, 2), Err(KernelError::Invalid { .. })));
}

#[test]
fn normalize_by_hand_is_chw() {
    // 1×2 image: pixel (0,0) = (255, 0, 51), pixel (0,1) = (0, 255, 102).
    let t = img(1, 2, vec![255, 0, 51, 0, 255, 102]);
    for dev in test_devices() {
        let x = t.to_device(&dev).unwrap();
        if let Some(y) = on_device(&dev, normalize_u8(&x, [0.5, 0.5, 0.2], [0.5, 0.25, 0.1])) {
            assert_eq!(y.dims(), &[3, 1, 2]);
            let want = [1.0, -1.0, -2.0, 2.0, 0.0, 2.0]; // (c0: x0, x1), (c1: ...), (c2: 0.2−0.2, 0.4−0.2)
            crate::testutil::assert_close(&y.to_vec_f32().unwrap(), &want, 1e-6, 1e-6);
        }
    }
}

#[test]
fn normalize_seeded_against_the_direct_formula() {
    for dev in test_devices() {
        if let Some(c) = on_device(&dev, checks::normalize(&dev)) {
            assert!(c.ok(), "{}: {}", dev.name(), c.report());
        }
    }
}

#[test]
fn normalize_edges_1x1_and_bad_parameters() {
    let t = img(1, 1, vec![0, 128, 255]);
    let y = normalize_u8(&t, [0.0; 3], [1.0; 3]).unwrap();
    crate::testutil::assert_close(&y.to_vec_f32().unwrap(), &[0.0, 128.0 / 255.0, 1.0], 0.0, 0.0);
    assert!(matches!(normalize_u8(&t, [0.0; 3], [1.0, 0.0, 1.0]), Err(KernelError::Invalid { .. })));
    assert!(matches!(normalize_u8(&t, [f32::NAN, 0.0, 0.0], [1.0; 3]), Err(KernelError::Invalid { .. })));
    let bad = Tensor::from_u8(&[1, 3], vec![0; 3]).unwrap();
    assert!(matches!(normalize_u8(&bad, [0.0; 3], [1.0; 3]), Err(KernelError::Shape { .. })));
    let empty = img(0, 0, vec![]);
    assert_eq!(normalize_u8(&empty, [0.0; 3], [1.0; 3]).unwrap().dims(), &[3, 0, 0]);
}

#[test]
fn center_crop_box_for_area_0_9() {
    let [y1, x1, y2, x2] = tf_center_box(0.9);
    assert_eq!((y1, x1), (0.025658369, 0.025658369));
    assert_eq!((y2, x2), (0.97434163, 0.97434163));
    assert_eq!(y2, 1.0 - y1);
}

#[test]
fn center_crop_corners_and_centre_by_hand() {
    // Channel 0 = column index, channel 1 = row index, channel 2 = 100. Bilinear on a ramp returns the sample
    // coordinate, so out = trunc(in·255.5/255) with in_0 = 0.0256584·223 = 5.722, in_111 = 5.722 + 111·0.948683
    // = 111.026, in_223 = 217.278; the constant 100 gives trunc(100·255.5/255) = 100.
    let px: Vec<u8> = (0..224 * 224).flat_map(|i| [(i % 224) as u8, (i / 224) as u8, 100]).collect();
    for (dev, out, dims) in run_u8(&img(224, 224, px), |x| center_crop_tf(x, 0.9)) {
        assert_eq!(dims, vec![224, 224, 3]);
        let at = |y: usize, x: usize| [out[(y * 224 + x) * 3], out[(y * 224 + x) * 3 + 1], out[(y * 224 + x) * 3 + 2]];
        assert_eq!(at(0, 0), [5, 5, 100], "{dev}");
        assert_eq!(at(0, 223), [217, 5, 100], "{dev}");
        assert_eq!(at(223, 0), [5, 217, 100], "{dev}");
        assert_eq!(at(223, 223), [217, 217, 100], "{dev}");
        assert_eq!(at(111, 111), [111, 111, 100], "{dev}");
    }
}

#[test]
fn center_crop_matches_tensorflow_to_the_bit() {
    for g in golden::CROP {
        let px = Rng::new(g.seed).vec_u8(g.h * g.w * 3);
        for (dev, out, _) in run_u8(&img(g.h, g.w, px), |x| center_crop_tf(x, g.area)) {
            if !g.out.is_empty() {
                let bad: Vec<_> = out.iter().zip(g.out).enumerate().filter(|(_, (a, b))| a != b).take(5).collect();
                assert!(bad.is_empty(), "{dev} {}x{} area {}: first (index, (got, tf)) {bad:?}", g.h, g.w, g.area);
            }
            assert_eq!(fnv1a64(&out), g.fnv, "{dev} {}x{} area {}: hash differs from TensorFlow's", g.h, g.w, g.area);
        }
    }
}

#[test]
fn center_crop_seeded_against_the_f64_formula() {
    for dev in test_devices() {
        if let Some(c) = on_device(&dev, checks::center_crop(&dev)) {
            assert!(c.ok(), "{}: {}", dev.name(), c.report());
        }
    }
}

#[test]
fn center_crop_edges() {
    // A white image stays white (255·(1/255) rounds to 1 in f32, ×255.5 saturates to 255); area 1 is the identity.
    let white = img(3, 5, vec![255; 45]);
    assert_eq!(center_crop_tf(&white, 0.9).unwrap().to_vec_f32().unwrap(), vec![255.0; 45]);
    let px = Rng::new(5).vec_u8(3 * 5 * 3);
    let id = center_crop_tf(&img(3, 5, px.clone()), 1.0).unwrap();
    assert_eq!(u8s_of(id.to_vec_f32().unwrap()), px);
    // 1×1: crop size 1 samples the box centre, which is the only pixel.
    assert_eq!(u8s_of(center_crop_tf(&img(1, 1, vec![7, 8, 9]), 0.9).unwrap().to_vec_f32().unwrap()), vec![7, 8, 9]);
    for bad in [0.0, -0.5, 1.5, f32::NAN] {
        assert!(matches!(center_crop_tf(&white, bad), Err(KernelError::Invalid { op: "center_crop_tf", .. })));
    }
    let f = Tensor::from_f32(&[3, 5, 3], vec![0.0; 45]).unwrap();
    assert!(matches!(center_crop_tf(&f, 0.9), Err(KernelError::DType { .. })));
}
