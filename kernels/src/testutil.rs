//! Test support shared by the unit tests and `cleangate selftest`: a seeded RNG (splitmix64), tolerance
//! comparison that reports the first mismatching pairs and the max error, and the list of devices a test
//! body runs on (`test_devices`).
//!
//! One test body per op, run for each device: inputs are built on the host, moved with `to_device`, the op
//! runs there, and the result comes back with `to_vec_f32`. `CLEANGATE_CUDA_TESTS=1` adds `cuda:0`; if that
//! is set and CUDA cannot be opened, `test_devices` panics with the reason (a test run must not silently
//! skip the GPU it was asked to test).

use crate::device::Device;
use crate::error::{KernelError, Result};

/// splitmix64: tiny, seeded, good enough for test inputs. Same seed, same stream, on every machine.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1) with 24 random bits (exactly representable in f32).
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = (self.unit() as f64).max(1e-12);
        let u2 = self.unit() as f64;
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }
    /// Uniform integer in [0, n); n must be > 0.
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    pub fn vec_normal(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.normal() * scale).collect()
    }
    pub fn vec_uniform(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
    pub fn vec_u8(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| (self.next_u64() >> 56) as u8).collect()
    }
    /// Fisher–Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

/// `|got − want| ≤ abs + rel·|want|` per element.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tol {
    pub abs: f32,
    pub rel: f32,
}

impl Tol {
    pub const EXACT: Tol = Tol { abs: 0.0, rel: 0.0 };
    pub const fn new(abs: f32, rel: f32) -> Tol {
        Tol { abs, rel }
    }
}

/// A tolerance per device: tighter for the CPU reference, looser for CUDA kernels.
#[derive(Debug, Clone, Copy)]
pub struct DevTol {
    pub cpu: Tol,
    pub cuda: Tol,
}

impl DevTol {
    pub const fn new(cpu: Tol, cuda: Tol) -> DevTol {
        DevTol { cpu, cuda }
    }
    pub fn for_device(&self, dev: &Device) -> Tol {
        if dev.is_cpu() {
            self.cpu
        } else {
            self.cuda
        }
    }
}

/// The result of comparing two vectors.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// Largest |got − want| over elements where both are finite (NaN/inf mismatches count as infinite).
    pub max_abs_err: f32,
    pub n_bad: usize,
    pub len_mismatch: Option<(usize, usize)>,
    /// The first few failing (index, got, want).
    pub first_bad: Vec<(usize, f32, f32)>,
    pub tol: Tol,
}

impl Comparison {
    pub fn ok(&self) -> bool {
        self.n_bad == 0 && self.len_mismatch.is_none()
    }
    /// A multi-line report: max error, count, and the first mismatching pairs.
    pub fn report(&self) -> String {
        if let Some((g, w)) = self.len_mismatch {
            return format!("length mismatch: got {g} values, want {w}");
        }
        let mut s = format!(
            "{} of the values differ beyond abs {:e} + rel {:e}; max abs error {:e}",
            self.n_bad, self.tol.abs, self.tol.rel, self.max_abs_err
        );
        for (i, g, w) in &self.first_bad {
            s.push_str(&format!("\n  [{i}] got {g:e}, want {w:e}"));
        }
        s
    }
}

/// Compares element-wise. NaN matches NaN and an infinity matches the same infinity; anything else
/// non-finite is a mismatch with infinite error.
pub fn compare(got: &[f32], want: &[f32], tol: Tol) -> Comparison {
    let mut c = Comparison { max_abs_err: 0.0, n_bad: 0, len_mismatch: None, first_bad: Vec::new(), tol };
    if got.len() != want.len() {
        c.len_mismatch = Some((got.len(), want.len()));
        c.max_abs_err = f32::INFINITY;
        return c;
    }
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let (err, bad) = if g.is_nan() || w.is_nan() {
            if g.is_nan() && w.is_nan() {
                (0.0, false)
            } else {
                (f32::INFINITY, true)
            }
        } else if g.is_infinite() || w.is_infinite() {
            if g == w {
                (0.0, false)
            } else {
                (f32::INFINITY, true)
            }
        } else {
            let e = (g - w).abs();
            (e, e > tol.abs + tol.rel * w.abs())
        };
        c.max_abs_err = c.max_abs_err.max(err);
        if bad {
            c.n_bad += 1;
            if c.first_bad.len() < 6 {
                c.first_bad.push((i, g, w));
            }
        }
    }
    c
}

/// Panics with the first few mismatching pairs and the max error when `got` and `want` differ.
#[track_caller]
pub fn assert_close(got: &[f32], want: &[f32], abs: f32, rel: f32) {
    let c = compare(got, want, Tol::new(abs, rel));
    assert!(c.ok(), "assert_close failed: {}", c.report());
}

/// Widens a f64 reference to f32 for comparison.
pub fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// The devices every test body runs on: the CPU always, plus `cuda:0` when `CLEANGATE_CUDA_TESTS=1`.
/// Panics (with the reason) if CUDA was asked for and cannot be opened.
pub fn test_devices() -> Vec<Device> {
    let mut devs = vec![Device::Cpu];
    if std::env::var("CLEANGATE_CUDA_TESTS").is_ok_and(|v| v == "1") {
        match Device::cuda(0) {
            Ok(d) => devs.push(d),
            Err(e) => panic!("CLEANGATE_CUDA_TESTS=1 but CUDA cannot be opened: {e}"),
        }
    }
    devs
}

/// Unwraps an op's result inside a device-generic test body. `Unsupported` on a non-CPU device means the
/// CUDA kernel is not written yet: prints a note and returns `None` so the body skips that device. On the
/// CPU, or for any other error, it panics with the error.
#[track_caller]
pub fn on_device<T>(dev: &Device, r: Result<T>) -> Option<T> {
    match r {
        Ok(v) => Some(v),
        Err(KernelError::Unsupported { op, device }) if !dev.is_cpu() => {
            eprintln!("note: {op} is not implemented on {device} yet; skipped there");
            None
        }
        Err(e) => panic!("op failed on {}: {e}", dev.name()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_is_seeded_and_spread() {
        let (mut a, mut b) = (Rng::new(7), Rng::new(7));
        let va: Vec<u64> = (0..4).map(|_| a.next_u64()).collect();
        let vb: Vec<u64> = (0..4).map(|_| b.next_u64()).collect();
        assert_eq!(va, vb);
        let mut r = Rng::new(1);
        let xs = r.vec_normal(4000, 1.0);
        let mean = xs.iter().sum::<f32>() / 4000.0;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / 4000.0;
        assert!(mean.abs() < 0.1 && (var - 1.0).abs() < 0.1, "mean {mean} var {var}");
    }

    #[test]
    fn compare_reports_mismatches_and_nan_rules() {
        let c = compare(&[1.0, 2.0, f32::NAN], &[1.0, 2.5, f32::NAN], Tol::new(0.1, 0.0));
        assert!(!c.ok());
        assert_eq!(c.n_bad, 1);
        assert_eq!(c.first_bad[0].0, 1);
        assert!((c.max_abs_err - 0.5).abs() < 1e-6);
        assert!(c.report().contains("[1] got"));
        assert!(!compare(&[f32::NAN], &[1.0], Tol::new(1.0, 1.0)).ok());
        assert!(!compare(&[1.0], &[1.0, 2.0], Tol::new(1.0, 1.0)).ok());
        assert!(compare(&[f32::INFINITY], &[f32::INFINITY], Tol::EXACT).ok());
    }
}
