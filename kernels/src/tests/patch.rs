//! im2col and patch_embed (a Conv2d with kernel = stride = p).

use super::*;
use crate::checks;
use crate::error::KernelError;
use crate::patch::{im2col, patch_embed};
use crate::testutil::assert_close;

#[test]
fn im2col_by_hand_orders_channel_then_row_then_column() {
    // C = 2, 2×4 image, p = 2 → 2 patches of 8: (c0 rows 0..2, cols 0..2), then channel 1.
    let c0 = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
    let img: Vec<f32> = c0.iter().copied().chain(c0.iter().map(|v| v * 10.0)).collect();
    for dev in test_devices() {
        if let Some(y) = on_device(&dev, im2col(&f32_on(&[2, 2, 4], &img, &dev), 2)) {
            assert_eq!(y.dims(), &[2, 8]);
            #[rustfmt::skip]
            let want = [1.0, 2.0, 5.0, 6.0, 10.0, 20.0, 50.0, 60.0,
                        3.0, 4.0, 7.0, 8.0, 30.0, 40.0, 70.0, 80.0];
            assert_eq!(host(&y), want);
        }
    }
}

#[test]
fn patch_embed_seeded_against_direct_conv() {
    run_check(checks::patch);
}

#[test]
fn patch_embed_edges() {
    // p = 1 is a per-pixel linear map; one patch covering the image is a full dot product.
    let img = Tensor::from_f32(&[1, 1, 3], vec![1.0, 2.0, 3.0]).unwrap();
    let w = Tensor::from_f32(&[2, 1], vec![2.0, -1.0]).unwrap();
    assert_eq!(host(&patch_embed(&img, &w, None, 1).unwrap()), vec![2.0, -1.0, 4.0, -2.0, 6.0, -3.0]);
    let sq = Tensor::from_f32(&[1, 2, 2], vec![1.0, 2.0, 3.0, f32::NAN]).unwrap();
    let w4 = Tensor::from_f32(&[1, 4], vec![1.0; 4]).unwrap();
    assert!(host(&patch_embed(&sq, &w4, None, 2).unwrap())[0].is_nan());
    let sq = Tensor::from_f32(&[1, 2, 2], vec![1.0, 2.0, 3.0, 4.0]).unwrap();
    let b = Tensor::from_f32(&[1], vec![0.5]).unwrap();
    assert_close(&host(&patch_embed(&sq, &w4, Some(&b), 2).unwrap()), &[10.5], 0.0, 0.0);
    let odd = Tensor::from_f32(&[3, 28, 30], vec![0.0; 3 * 28 * 30]).unwrap();
    assert!(matches!(im2col(&odd, 14), Err(KernelError::Invalid { op: "im2col", .. })));
    assert!(matches!(im2col(&sq, 0), Err(KernelError::Invalid { .. })));
    let flat = Tensor::from_f32(&[4], vec![0.0; 4]).unwrap();
    assert!(matches!(im2col(&flat, 2), Err(KernelError::Shape { arg: "img", .. })));
    let w_bad = Tensor::from_f32(&[1, 3], vec![0.0; 3]).unwrap();
    assert!(matches!(patch_embed(&sq, &w_bad, None, 2), Err(KernelError::Shape { op: "matmul", arg: "w", .. })));
}
