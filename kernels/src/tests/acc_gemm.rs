//! Our accumulating GEMM (`cuda::acc_gemm`, sm_90a only): `y += x · Wᵀ` against an f64 host reference, for every
//! tile width at 1 to 8 splits and every operand-sharing (multicast) cluster shape, on shapes with ragged edges. Rows of x past t and of W past n hold NaN and y has a
//! canary tail: the TMA must read neither, the epilogue must write nothing past t·n. Runs on a CUDA device of
//! `test_devices()` whose kernels include the family (an sm_90 card with `CLEANGATE_OWN_GEMM=1`, as the GPU scripts
//! run the kernels tests); there is nothing to run on the CPU, whose accumulating GEMM is the matmul reference.

use crate::cuda::acc_gemm::{self, AccGemm, WIDTHS};
use crate::device::Device;
use crate::testutil::{test_devices, Rng};
use cudarc::driver::DevicePtr;
use half::bf16;

fn bits(v: &[f32]) -> Vec<u16> {
    v.iter().map(|&x| bf16::from_f32(x).to_bits()).collect()
}

#[test]
fn own_gemm_accumulates_like_the_f64_reference_at_every_width_split_and_sharing() {
    for dev in test_devices() {
        let Device::Cuda(b) = &dev else { continue };
        let k = b.kernels().expect("kernels");
        if !k.acc_gemm {
            // On an sm_90 card the family must build unless switched off; elsewhere there is nothing to test.
            assert!(
                !(b.cc == (9, 0) && acc_gemm::wanted()),
                "{}: acc_gemm's sm_90a family did not load: {:?}",
                dev.name(),
                k.optional_errors
            );
            eprintln!("note: acc_gemm's sm_90a family is not built for {}; skipped", dev.name());
            continue;
        }
        let s = &b.stream;
        let mut rng = Rng::new(61);
        const CANARY: usize = 1024;
        for (t, n, kd) in [(1usize, 64usize, 8usize), (100, 300, 200), (129, 450, 1000), (56, 520, 4096)] {
            let x: Vec<f32> = rng.vec_normal(t * kd, 1.0).iter().map(|&v| bf16::from_f32(v).to_f32()).collect();
            let w: Vec<f32> =
                rng.vec_normal(n * kd, 1.0 / (kd as f32).sqrt()).iter().map(|&v| bf16::from_f32(v).to_f32()).collect();
            let y0: Vec<f32> = rng.vec_normal(t * n, 1.0).iter().map(|&v| bf16::from_f32(v).to_f32()).collect();
            // NaN rows after x's t rows and W's n rows (a whole tile's worth), a canary after y.
            let pad = |v: &[f32], extra: usize| -> Vec<u16> {
                let mut b = bits(v);
                b.extend(std::iter::repeat_n(bf16::NAN.to_bits(), extra));
                b
            };
            let xd = s.clone_htod(&pad(&x, 256 * kd)).expect("x");
            let wd = s.clone_htod(&pad(&w, 256 * kd)).expect("w");
            let mut want = vec![0f32; t * n];
            for r in 0..t {
                for c in 0..n {
                    let dot: f64 = (0..kd).map(|i| x[r * kd + i] as f64 * w[c * kd + i] as f64).sum();
                    want[r * n + c] = bf16::from_f64(y0[r * n + c] as f64 + dot).to_f32();
                }
            }
            // Every width at 1..=8 splits, and every operand-sharing shape at 1 and 2 splits (where the cluster
            // fits 8 CTAs), padded grids included.
            let mut configs = Vec::new();
            for bn in WIDTHS {
                let shared = acc_gemm::SHARES
                    .iter()
                    .flat_map(|&(share_x, share_w)| [1, 2].map(|splits| AccGemm { bn, splits, share_x, share_w }));
                for g in (1..=acc_gemm::MAX_SPLITS).map(|s| AccGemm::split(bn, s)).chain(shared) {
                    if !configs.contains(&g) {
                        configs.push(g);
                    }
                }
            }
            for g in configs {
                {
                    if g.splits as usize > kd.div_ceil(64) || g.check(t, n, kd, [0; 3]).is_err() {
                        continue;
                    }
                    let mut yb = bits(&y0);
                    yb.extend(std::iter::repeat_n(0x7fc1u16, CANARY));
                    let yd = s.clone_htod(&yb).expect("y");
                    let (xp, wp, yp) = (xd.device_ptr(s).0, wd.device_ptr(s).0, yd.device_ptr(s).0);
                    // SAFETY: x holds ≥ t·k, W ≥ n·k and y ≥ t·n bf16 (plus padding), separate allocations.
                    unsafe { acc_gemm::launch(&k, s, g, xp, wp, yp, t, n, kd) }.expect("launch");
                    let got: Vec<u16> = s.clone_dtoh(&yd).expect("y back");
                    assert!(got[t * n..].iter().all(|&v| v == 0x7fc1), "{t}x{n}x{kd} {}: wrote past y", g.describe());
                    let (mut num, mut den, mut worst) = (0f64, 0f64, 0f32);
                    for (i, (&gb, &wv)) in got[..t * n].iter().zip(&want).enumerate() {
                        let gv = bf16::from_bits(gb).to_f32();
                        assert!(gv.is_finite(), "{t}x{n}x{kd} {}: y[{i}] = {gv}", g.describe());
                        num += ((gv - wv) as f64).powi(2);
                        den += (wv as f64).powi(2);
                        worst = worst.max((gv - wv).abs() / wv.abs().max(1.0));
                    }
                    let rel = (num / den).sqrt();
                    // One bf16 unit (2^-8 relative) where the f32 sums round across a boundary; a wrong layout,
                    // tile edge or split gives O(1).
                    assert!(
                        rel < 4e-3 && worst < 1.6e-2,
                        "{t}x{n}x{kd} {}: rel L2 {rel:e}, worst {worst}",
                        g.describe()
                    );
                }
            }
        }
    }
}
