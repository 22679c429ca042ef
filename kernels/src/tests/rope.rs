//! RoPE (rotate-half, θ) with an arbitrary position per row. The hand case fails if the halves are swapped
//! (rotation direction flipped) or if rotate-half is replaced by interleaved pairs; the seeded case uses
//! non-contiguous positions [0, 5, 2, 300] and fails if positions are renumbered.

use super::*;
use crate::checks;
use crate::error::KernelError;
use crate::rope::rope_inplace;
use crate::testutil::assert_close;

fn rope_on(dev: &Device, x: &[f32], pos: &[i32], heads: usize) -> Option<Vec<f32>> {
    let mut t = f32_on(&[pos.len(), x.len() / pos.len()], x, dev);
    on_device(dev, rope_inplace(&mut t, &i32_on(pos, dev), heads, 10000.0)).map(|_| host(&t))
}

#[test]
fn rope_by_hand_rotate_half() {
    // d = 4, θ = 10⁴: inv_freq = [1, 0.01]. Pairs are (x0, x2) at angle pos·1 and (x1, x3) at pos·0.01:
    //   x0' = x0 cos a − x2 sin a,  x2' = x2 cos a + x0 sin a   (a = 1 at pos 1)
    //   x1' = x1 cos b − x3 sin b,  x3' = x3 cos b + x1 sin b   (b = 0.01)
    let (c1, s1, cb, sb) = (1f32.cos(), 1f32.sin(), 0.01f32.cos(), 0.01f32.sin());
    let want = [1.0 * c1 - 3.0 * s1, 2.0 * cb - 4.0 * sb, 3.0 * c1 + 1.0 * s1, 4.0 * cb + 2.0 * sb];
    // What the two classic mistakes would give, to show the assertion separates them:
    let swapped = [1.0 * c1 + 3.0 * s1, 2.0 * cb + 4.0 * sb, 3.0 * c1 - 1.0 * s1, 4.0 * cb - 2.0 * sb];
    let interleaved = [1.0 * c1 - 2.0 * s1, 2.0 * c1 + 1.0 * s1, 3.0 * cb - 4.0 * sb, 4.0 * cb + 3.0 * sb];
    for dev in test_devices() {
        let (abs, rel) = hand_tol(&dev);
        if let Some(y) = rope_on(&dev, &[1.0, 2.0, 3.0, 4.0], &[1], 1) {
            assert_close(&y, &want, abs, rel);
            assert!(y.iter().zip(swapped).any(|(a, b)| (a - b).abs() > 0.1));
            assert!(y.iter().zip(interleaved).any(|(a, b)| (a - b).abs() > 0.1));
        }
    }
}

#[test]
fn rope_seeded_against_complex_rotation_at_positions_0_5_2_300() {
    run_check(checks::rope);
}

#[test]
fn rope_uses_the_given_positions_not_row_numbers() {
    // Same rows at [0, 5, 2, 300] and at the renumbered [0, 1, 2, 3]: rows 0 and 2 agree, rows 1 and 3 do not.
    let x: Vec<f32> = (0..4 * 8).map(|i| (i as f32 * 0.37).sin()).collect();
    for dev in test_devices() {
        let (Some(a), Some(b)) = (rope_on(&dev, &x, &checks::ROPE_POS, 1), rope_on(&dev, &x, &[0, 1, 2, 3], 1)) else {
            continue;
        };
        let row_diff = |r: usize| (0..8).map(|j| (a[r * 8 + j] - b[r * 8 + j]).abs()).fold(0.0f32, f32::max);
        assert!(row_diff(0) == 0.0 && row_diff(2) == 0.0);
        assert!(row_diff(1) > 1e-2 && row_diff(3) > 1e-2, "rows 1, 3: {} {}", row_diff(1), row_diff(3));
        // Position 0 is the identity.
        assert_eq!(&a[..8], &x[..8]);
    }
}

#[test]
fn rope_scores_depend_only_on_relative_position() {
    // ⟨rope(q, m), rope(k, n)⟩ is a function of m − n: (7, 3) and (104, 100) give the same score.
    let q: Vec<f32> = (0..16).map(|i| (i as f32 * 0.7).cos()).collect();
    let k: Vec<f32> = (0..16).map(|i| (i as f32 * 1.3).sin()).collect();
    for dev in test_devices() {
        let qk = [q.clone(), k.clone()].concat();
        let (Some(a), Some(b)) = (rope_on(&dev, &qk, &[7, 3], 1), rope_on(&dev, &qk, &[104, 100], 1)) else {
            continue;
        };
        let dot = |v: &[f32]| (0..16).map(|j| v[j] * v[16 + j]).sum::<f32>();
        assert!((dot(&a) - dot(&b)).abs() < 1e-4, "{} vs {}", dot(&a), dot(&b));
    }
}

#[test]
fn rope_edges_nan_stays_in_its_pair_and_bad_args_are_typed() {
    // Two heads of 4; NaN at head 1, i = 0 touches only (x[4], x[6]).
    let mut x = vec![0.5f32; 8];
    x[4] = f32::NAN;
    let y = rope_on(&Device::Cpu, &x, &[9], 2).unwrap();
    let nan: Vec<usize> = (0..8).filter(|&i| y[i].is_nan()).collect();
    assert_eq!(nan, vec![4, 6]);
    // A single row of one head of 2 at position 0.
    assert_eq!(rope_on(&Device::Cpu, &[3.0, -1.0], &[0], 1).unwrap(), vec![3.0, -1.0]);
    let mut t = Tensor::from_f32(&[1, 6], vec![0.0; 6]).unwrap();
    let p = Tensor::from_i32(&[1], vec![0]).unwrap();
    assert!(matches!(rope_inplace(&mut t, &p, 2, 1e4), Err(KernelError::Invalid { op: "rope", .. })), "odd head_dim 3");
    assert!(matches!(rope_inplace(&mut t, &p, 0, 1e4), Err(KernelError::Invalid { .. })));
    let mut e = Tensor::from_f32(&[1, 0], vec![]).unwrap();
    assert!(matches!(rope_inplace(&mut e, &p, 1, 1e4), Err(KernelError::Invalid { .. })), "zero-width heads");
    let mut t = Tensor::from_f32(&[2, 4], vec![0.0; 8]).unwrap();
    assert!(matches!(rope_inplace(&mut t, &p, 1, 1e4), Err(KernelError::Shape { arg: "pos", .. })));
    let pf = Tensor::from_f32(&[2], vec![0.0; 2]).unwrap();
    assert!(matches!(rope_inplace(&mut t, &pf, 1, 1e4), Err(KernelError::DType { arg: "pos", .. })));
}
