//! attention: bidirectional and causal, queries a subset of positions, fresh K/V plus KV-base columns (the
//! splice of DESIGN §4), GQA, and the head-averaged probe (DESIGN §5).

use super::*;
use crate::attention::{attention, AttnArgs};
use crate::checks::{self, attn_case, run_attention};
use crate::error::KernelError;
use crate::reference::AttnCase;
use crate::testutil::{assert_close, Rng};

/// The hand case: d = 1, one head. Fresh key 0 (value 10) at position 0; the base buffer holds a decoy in
/// row 0 and key ln 3 (value 20) in row 1, which stands for position 1. Query 1 at position 2.
fn hand_case(causal: bool, q_pos: i32) -> AttnCase {
    AttnCase {
        heads: 1,
        kv_heads: 1,
        d: 1,
        q: vec![1.0],
        q_pos: vec![q_pos],
        k: vec![0.0],
        v: vec![10.0],
        kv_pos: vec![0],
        base_k: vec![5.0, 3f32.ln()],
        base_v: vec![-100.0, 20.0],
        base_rows: vec![1],
        base_pos: vec![1],
        causal,
        probe_rows: vec![0],
        probe_pos: vec![0, 1, 2],
    }
}

#[test]
fn attention_by_hand_base_columns_matter() {
    // Scores 0 and ln 3 → p = [1/4, 3/4] → out = 2.5 + 15 = 17.5. Ignoring the base gives 10; reading base
    // row 0 instead of row 1 gives ≈ −99. The probe: [1/4, 3/4, 0] (position 2 has no key: deleted → 0).
    for dev in test_devices() {
        let (abs, rel) = hand_tol(&dev);
        if let Some((out, probe)) = on_device(&dev, run_attention(&hand_case(false, 2), &dev)) {
            assert_close(&out, &[17.5], abs * 10.0, rel);
            assert_close(&probe.unwrap(), &[0.25, 0.75, 0.0], abs, rel);
        }
    }
}

#[test]
fn attention_causal_by_hand() {
    // Causal at position 0 sees only the fresh key (out 10); at position 1 it sees both (17.5).
    for dev in test_devices() {
        let (abs, rel) = hand_tol(&dev);
        if let Some((out, probe)) = on_device(&dev, run_attention(&hand_case(true, 0), &dev)) {
            assert_close(&out, &[10.0], abs * 10.0, rel);
            assert_close(&probe.unwrap(), &[1.0, 0.0, 0.0], abs, rel);
        }
        if let Some((out, _)) = on_device(&dev, run_attention(&hand_case(true, 1), &dev)) {
            assert_close(&out, &[17.5], abs * 10.0, rel);
        }
    }
}

#[test]
fn attention_splice_seeded_against_dense_masked_softmax() {
    run_check(checks::attention_splice);
}

#[test]
fn attention_causal_gqa_seeded_against_dense_masked_softmax() {
    run_check(checks::attention_causal);
}

#[test]
fn splice_with_a_base_from_the_same_inputs_equals_dense() {
    // DESIGN §4 invariant: fresh K/V at Keep + base K/V at Skip (base computed densely on the same inputs)
    // gives the dense output for every Keep query row. Fails if base columns are ignored or misindexed.
    let (l, heads, kvh, d) = (11usize, 2, 2, 4);
    let kc = kvh * d;
    let mut r = Rng::new(40);
    let (kall, vall) = (r.vec_normal(l * kc, 1.0), r.vec_normal(l * kc, 1.0));
    let rows_of =
        |m: &[f32], ps: &[i32]| -> Vec<f32> { ps.iter().flat_map(|&p| m[p as usize * kc..][..kc].to_vec()).collect() };
    let keep = vec![0, 3, 4, 8, 10];
    let skip = vec![1, 2, 5, 6, 7, 9];
    let q_pos = vec![4, 0, 10];
    let q = r.vec_normal(q_pos.len() * heads * d, 1.0);
    let all: Vec<i32> = (0..l as i32).collect();
    let dense = AttnCase {
        heads,
        kv_heads: kvh,
        d,
        q: q.clone(),
        q_pos: q_pos.clone(),
        k: kall.clone(),
        v: vall.clone(),
        kv_pos: all,
        ..Default::default()
    };
    // The base buffer holds every position's K/V in reversed order; base_rows maps each skip position to it.
    let rev: Vec<i32> = (0..l as i32).rev().collect();
    let splice = AttnCase {
        k: rows_of(&kall, &keep),
        v: rows_of(&vall, &keep),
        kv_pos: keep,
        base_k: rows_of(&kall, &rev),
        base_v: rows_of(&vall, &rev),
        base_rows: skip.iter().map(|&p| l as i32 - 1 - p).collect(),
        base_pos: skip,
        ..dense.clone()
    };
    for dev in test_devices() {
        let (Some((a, _)), Some((b, _))) =
            (on_device(&dev, run_attention(&dense, &dev)), on_device(&dev, run_attention(&splice, &dev)))
        else {
            continue;
        };
        assert_close(&b, &a, 1e-6, 1e-5);
        let no_base =
            AttnCase { base_k: vec![], base_v: vec![], base_rows: vec![], base_pos: vec![], ..splice.clone() };
        let (c, _) = run_attention(&no_base, &Device::Cpu).unwrap();
        assert!(c.iter().zip(&a).any(|(x, y)| (x - y).abs() > 1e-2), "dropping the base must change the output");
    }
}

#[test]
fn gqa_equals_explicitly_repeated_kv_heads() {
    // kv_heads = 2 for 4 query heads is the same as 4 kv heads where head h holds kv head ⌊h/2⌋.
    let c = attn_case(41, false, 4, 2, true);
    let d = c.d;
    let expand = |m: &[f32]| -> Vec<f32> {
        m.chunks(2 * d).flat_map(|row| [&row[..d], &row[..d], &row[d..], &row[d..]].concat()).collect()
    };
    let e = AttnCase {
        kv_heads: 4,
        k: expand(&c.k),
        v: expand(&c.v),
        base_k: expand(&c.base_k),
        base_v: expand(&c.base_v),
        ..c.clone()
    };
    for dev in test_devices() {
        let (Some(a), Some(b)) = (on_device(&dev, run_attention(&c, &dev)), on_device(&dev, run_attention(&e, &dev)))
        else {
            continue;
        };
        assert_close(&a.0, &b.0, 1e-6, 1e-6);
        assert_close(&a.1.unwrap(), &b.1.unwrap(), 1e-7, 1e-6);
    }
}

#[test]
fn probe_mass_sums_to_one_and_deleted_positions_score_zero() {
    // attn_case probes positions 0..13 (all present) and 13..17 (no key anywhere).
    for causal in [false, true] {
        let c = attn_case(42, causal, 4, 2, true);
        for dev in test_devices() {
            let Some((_, probe)) = on_device(&dev, run_attention(&c, &dev)) else { continue };
            let probe = probe.unwrap();
            let n = c.probe_pos.len();
            for row in probe.chunks(n) {
                let total: f32 = row.iter().sum();
                assert!((total - 1.0).abs() < 1e-5, "causal {causal}: mass {total}");
                for (j, &p) in c.probe_pos.iter().enumerate() {
                    if p >= 13 {
                        assert_eq!(row[j], 0.0, "deleted position {p}");
                    }
                }
            }
        }
    }
}

#[test]
fn attention_edges_nothing_visible_single_key_nan_and_duplicate_probe_rows() {
    // Causal query at position 0 with keys only at 1 and 2: nothing visible → zero output and probe.
    let mut c = AttnCase {
        heads: 1,
        kv_heads: 1,
        d: 2,
        q: vec![1.0, 1.0],
        q_pos: vec![0],
        k: vec![1.0; 4],
        v: vec![3.0; 4],
        kv_pos: vec![1, 2],
        causal: true,
        probe_rows: vec![0],
        probe_pos: vec![1, 2],
        ..Default::default()
    };
    let (out, probe) = run_attention(&c, &Device::Cpu).unwrap();
    assert_eq!((out, probe.unwrap()), (vec![0.0, 0.0], vec![0.0, 0.0]));
    // A single key: p = 1, the output is its value.
    c = AttnCase { q_pos: vec![5], k: vec![0.3, -2.0], v: vec![7.0, -1.5], kv_pos: vec![5], probe_pos: vec![5], ..c };
    let (out, probe) = run_attention(&c, &Device::Cpu).unwrap();
    assert_eq!((out, probe.unwrap()), (vec![7.0, -1.5], vec![1.0]));
    // NaN in head 0 of query row 0 makes that (row, head) NaN, not zero (it was silently zeroed before the
    // fix); head 1 and the other rows stay finite; duplicate probe rows agree.
    let mut c = attn_case(43, false, 2, 1, true);
    c.q[0] = f32::NAN;
    c.probe_rows = vec![1, 1, 0];
    let (out, probe) = run_attention(&c, &Device::Cpu).unwrap();
    let d = c.d;
    assert!(out[..d].iter().all(|v| v.is_nan()), "row 0 head 0: {:?}", &out[..d]);
    assert!(out[d..].iter().all(|v| v.is_finite()));
    let probe = probe.unwrap();
    let n = c.probe_pos.len();
    assert_eq!(probe[..n], probe[n..2 * n]);
    assert!((probe[..n].iter().sum::<f32>() - 1.0).abs() < 1e-5);
}

#[test]
fn attention_rejects_bad_indices_and_shapes() {
    let mut c = hand_case(false, 2);
    c.base_rows = vec![2];
    assert_eq!(
        run_attention(&c, &Device::Cpu).unwrap_err(),
        KernelError::Index { op: "attention", arg: "base.rows", index: 2, len: 2 }
    );
    let mut c = hand_case(false, 2);
    c.probe_rows = vec![-1];
    assert!(matches!(
        run_attention(&c, &Device::Cpu),
        Err(KernelError::Index { arg: "probe.query_rows", index: -1, .. })
    ));
    let c = attn_case(44, false, 4, 2, false);
    let bad_heads = AttnCase { heads: 3, ..c.clone() };
    assert!(matches!(
        run_attention(&bad_heads, &Device::Cpu),
        Err(KernelError::Invalid { .. }) | Err(KernelError::Shape { .. })
    ));
    let q = Tensor::from_f32(&[1, 8], vec![0.0; 8]).unwrap();
    let k = Tensor::from_f32(&[2, 6], vec![0.0; 12]).unwrap();
    let p1 = Tensor::from_i32(&[1], vec![0]).unwrap();
    let p2 = Tensor::from_i32(&[2], vec![0, 1]).unwrap();
    let args = |k: &'_ Tensor, kv_pos: &'_ Tensor, kv_heads| -> std::result::Result<(), KernelError> {
        attention(&AttnArgs {
            q: &q,
            q_pos: &p1,
            k,
            v: k,
            kv_pos,
            base: None,
            heads: 2,
            kv_heads,
            causal: false,
            probe: None,
        })
        .map(|_| ())
    };
    assert!(matches!(args(&k, &p2, 1), Err(KernelError::Shape { arg: "k", .. })));
    let k4 = Tensor::from_f32(&[2, 4], vec![0.0; 8]).unwrap();
    assert!(matches!(args(&k4, &p1, 1), Err(KernelError::Shape { arg: "kv_pos", .. })));
    assert!(matches!(args(&k4, &p2, 0), Err(KernelError::Invalid { .. })));
    assert!(args(&k4, &p2, 1).is_ok());
}
