//! cuda_check: every op on random inputs on the CPU reference and on CUDA, in f32 and bf16; prints the max
//! abs / rel error and the relative L2 error per op and exits non-zero on a mismatch. Also reports the NVRTC
//! compile and cache-hit times, checks a CUDA-graph capture of a cuBLASLt GEMM + a kernel, and with
//! `--bench` times the OFT LLM GEMM shapes (M = 605) in bf16 through `cuda::Blas`.
//!
//!   cargo build --release -p cleangate-kernels --examples
//!   target/release/examples/cuda_check [--bench | --flash-variants]   (on a GPU machine; exits 2 without CUDA)
//!
//! bf16 cases round the random inputs to bf16 first, so the CPU reference (f32 math) and the GPU (bf16
//! storage, f32 math) see the same numbers; the remaining error is the output rounding and summation order.
//! Pass: no element beyond abs_frac·max|ref| + rel·|ref| and ‖got − ref‖/‖ref‖ ≤ l2; NaN only where ref is NaN.

use std::process::ExitCode;
use std::time::Instant;

use cleangate_kernels::attention::{attention, AttnArgs, AttnProbe, KvBase};
use cleangate_kernels::cuda::attention::{self as cuda_attention, AttnKernel};
use cleangate_kernels::cuda::blas::{Epilogue, GemmShape, GemmTypes};
use cleangate_kernels::cuda::launch::{ptr, ptr_mut};
use cleangate_kernels::cuda::nvrtc_cache::Compiler;
use cleangate_kernels::cuda::{family_source, ops as cuda_ops, FAMILIES};
use cleangate_kernels::cuda_backend::StreamRole;
use cleangate_kernels::{activation, gather, image, matmul, norm, patch, rope, topk};
use cleangate_kernels::{DType, Device, Result, Tensor};
use half::bf16;

// ---------------------------------------------------------------------------------------------------------
// inputs

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
    fn normal(&mut self) -> f32 {
        let (u1, u2) = ((self.unit() as f64).max(1e-12), self.unit() as f64);
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }
    fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.normal() * scale).collect()
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn idx(&mut self, m: usize, n: usize) -> Vec<i32> {
        (0..m).map(|_| self.below(n) as i32).collect()
    }
}

/// A float input on `dev`: for bf16 the values are rounded to bf16 first; the CPU always gets f32.
fn mk(dev: &Device, dt: DType, dims: &[usize], v: &[f32]) -> Result<Tensor> {
    let host = if dt == DType::Bf16 {
        if dev.is_cpu() {
            Tensor::from_f32(dims, v.iter().map(|&x| bf16::from_f32(x).to_f32()).collect())?
        } else {
            Tensor::from_bf16(dims, v.iter().map(|&x| bf16::from_f32(x)).collect())?
        }
    } else {
        Tensor::from_f32(dims, v.to_vec())?
    };
    host.to_device(dev)
}

fn mk_i32(dev: &Device, v: Vec<i32>) -> Result<Tensor> {
    Tensor::from_i32(&[v.len()], v)?.to_device(dev)
}

// ---------------------------------------------------------------------------------------------------------
// comparison

#[derive(Clone, Copy)]
struct Tol {
    abs_frac: f32,
    rel: f32,
    l2: f64,
}
const F32_TOL: Tol = Tol { abs_frac: 2e-5, rel: 2e-4, l2: 2e-5 };
const BF16_TOL: Tol = Tol { abs_frac: 1e-2, rel: 2e-2, l2: 1e-2 };

struct Stat {
    max_abs: f32,
    max_rel: f32,
    rel_l2: f64,
    bad: usize,
    /// The first few mismatches: (flat index, got, want).
    first_bad: Vec<(usize, f32, f32)>,
}

fn compare(got: &[f32], want: &[f32], tol: Tol) -> Stat {
    let mut st = Stat { max_abs: 0.0, max_rel: 0.0, rel_l2: 0.0, bad: 0, first_bad: Vec::new() };
    if got.len() != want.len() {
        st.bad = usize::MAX;
        return st;
    }
    let scale = want.iter().filter(|v| v.is_finite()).fold(0.0f32, |m, v| m.max(v.abs())).max(1e-30);
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let ok = if w.is_nan() || g.is_nan() {
            w.is_nan() && g.is_nan()
        } else if w.is_infinite() || g.is_infinite() {
            g == w
        } else {
            let e = (g - w).abs();
            st.max_abs = st.max_abs.max(e);
            st.max_rel = st.max_rel.max(e / w.abs().max(1e-3 * scale));
            num += (e as f64) * (e as f64);
            den += (w as f64) * (w as f64);
            e <= tol.abs_frac * scale + tol.rel * w.abs()
        };
        if !ok {
            st.bad += 1;
            if st.first_bad.len() < 5 {
                st.first_bad.push((i, g, w));
            }
        }
    }
    st.rel_l2 = if den > 0.0 { (num / den).sqrt() } else { num.sqrt() };
    st
}

struct Report {
    failures: usize,
    rows: Vec<String>,
}

impl Report {
    fn line(&mut self, name: &str, dt: &str, what: &str, st: &Stat, tol: Tol) {
        let pass = st.bad == 0 && st.rel_l2 <= tol.l2;
        if !pass {
            self.failures += 1;
        }
        let mut s = format!(
            "{:<26} {:<9} {:<6} max_abs {:>9.2e}  max_rel {:>9.2e}  rel_l2 {:>9.2e}  {}",
            name,
            dt,
            what,
            st.max_abs,
            st.max_rel,
            st.rel_l2,
            if pass { "ok" } else { "MISMATCH" }
        );
        if !st.first_bad.is_empty() {
            let first: Vec<String> =
                st.first_bad.iter().map(|(i, g, w)| format!("[{i}] got {g:e} want {w:e}")).collect();
            s.push_str(&format!("  ({} bad; first {})", st.bad, first.join(", ")));
        }
        println!("{s}");
        self.rows.push(s);
    }
    fn error(&mut self, name: &str, dt: &str, e: &dyn std::fmt::Display) {
        self.failures += 1;
        let s = format!("{name:<26} {dt:<9} ERROR {e}");
        println!("{s}");
        self.rows.push(s);
    }
}

type OpFn<'a> = dyn Fn(&Device, DType, &mut Rng) -> Result<Vec<Tensor>> + 'a;

/// Runs `f` on the CPU (f32 math on the dtype-rounded inputs) and on `gpu` with `dt`, same seed, and
/// compares every output. `tag` names the dtype combination in the report.
fn case(rep: &mut Report, gpu: &Device, name: &str, dt: DType, tag: &str, f: &OpFn<'_>) {
    let tol = if dt == DType::Bf16 { BF16_TOL } else { F32_TOL };
    let want = f(&Device::Cpu, dt, &mut Rng(0xC1EA_0000 ^ name.len() as u64));
    let got = f(gpu, dt, &mut Rng(0xC1EA_0000 ^ name.len() as u64));
    match (want, got) {
        (Ok(w), Ok(g)) => {
            for (i, (w, g)) in w.iter().zip(&g).enumerate() {
                match (w.to_vec_f32(), g.to_vec_f32()) {
                    (Ok(wv), Ok(gv)) => rep.line(name, tag, &format!("out{i}"), &compare(&gv, &wv, tol), tol),
                    (Err(e), _) | (_, Err(e)) => rep.error(name, tag, &e),
                }
            }
        }
        (Err(e), _) => rep.error(name, tag, &format!("cpu: {e}")),
        (_, Err(e)) => rep.error(name, tag, &format!("cuda: {e}")),
    }
}

// ---------------------------------------------------------------------------------------------------------
// the op cases

fn attention_case(
    dev: &Device,
    dt: DType,
    r: &mut Rng,
    (nq, nf, heads, kv_heads, d): (usize, usize, usize, usize, usize),
    causal: bool,
    base_rows: Option<(usize, usize)>,
    probe: Option<(usize, usize)>,
    kernel: AttnKernel,
) -> Result<Vec<Tensor>> {
    let q = mk(dev, dt, &[nq, heads * d], &r.vec(nq * heads * d, 1.0))?;
    let k = mk(dev, dt, &[nf, kv_heads * d], &r.vec(nf * kv_heads * d, 1.0))?;
    let v = mk(dev, dt, &[nf, kv_heads * d], &r.vec(nf * kv_heads * d, 1.0))?;
    // Positions: fresh rows at shuffled even positions, base rows at odd positions (no collisions).
    let mut kvp: Vec<i32> = (0..nf as i32).map(|i| 2 * i).collect();
    for i in (1..kvp.len()).rev() {
        let j = r.below(i + 1);
        kvp.swap(i, j);
    }
    let qpos: Vec<i32> = (0..nq).map(|i| kvp[i % nf]).collect();
    let (q_pos, kv_pos) = (mk_i32(dev, qpos)?, mk_i32(dev, kvp)?);
    let base_t = match base_rows {
        Some((total, nb)) => {
            let bk = mk(dev, dt, &[total, kv_heads * d], &r.vec(total * kv_heads * d, 1.0))?;
            let bv = mk(dev, dt, &[total, kv_heads * d], &r.vec(total * kv_heads * d, 1.0))?;
            let rows = mk_i32(dev, r.idx(nb, total))?;
            let pos = mk_i32(dev, (0..nb as i32).map(|i| 2 * i + 1).collect())?;
            Some((bk, bv, rows, pos))
        }
        None => None,
    };
    let probe_t = match probe {
        Some((n_pr, n_pc)) => {
            let mut qr = r.idx(n_pr, nq);
            if n_pr > 1 {
                qr[n_pr - 1] = qr[0]; // a duplicate query row
            }
            let mut kp: Vec<i32> = (0..n_pc).map(|_| r.below(2 * nf + 8) as i32).collect();
            kp[0] = -7; // a position with no column
            Some((mk_i32(dev, qr)?, mk_i32(dev, kp)?))
        }
        None => None,
    };
    let a = AttnArgs {
        q: &q,
        q_pos: &q_pos,
        k: &k,
        v: &v,
        kv_pos: &kv_pos,
        base: base_t.as_ref().map(|(k, v, rows, pos)| KvBase { k, v, rows, pos }),
        heads,
        kv_heads,
        causal,
        probe: probe_t.as_ref().map(|(query_rows, key_pos)| AttnProbe { query_rows, key_pos }),
    };
    if let (Device::Cuda(b), AttnKernel::Flash, DType::Bf16) = (dev, kernel, dt) {
        let kern = b.kernels()?;
        let got = cuda_attention::resolve_kernel(&kern, &a, &b.stream, kernel);
        if got != AttnKernel::Flash {
            return Err(cleangate_kernels::KernelError::Invalid {
                op: "cuda_check",
                what: format!(
                    "the flash kernel was asked for but {got:?} would run (d {d}; family errors: {:?})",
                    kern.optional_errors
                ),
            });
        }
    }
    let o = if dev.is_cpu() { attention(&a)? } else { cuda_attention::attention_with(&a, kernel)? };
    let mut outs = vec![o.out];
    outs.extend(o.probe);
    Ok(outs)
}

fn run_cases(rep: &mut Report, gpu: &Device) {
    let both = [(DType::F32, "f32"), (DType::Bf16, "bf16")];
    for (dt, tag) in both {
        case(rep, gpu, "matmul+bias", dt, tag, &|dev, dt, r| {
            let x = mk(dev, dt, &[77, 1031], &r.vec(77 * 1031, 1.0))?;
            let w = mk(dev, dt, &[515, 1031], &r.vec(515 * 1031, 0.03))?;
            let b = mk(dev, dt, &[515], &r.vec(515, 1.0))?;
            Ok(vec![matmul::matmul(&x, &w, Some(&b))?])
        });
        case(rep, gpu, "matmul(no bias,t=1)", dt, tag, &|dev, dt, r| {
            let x = mk(dev, dt, &[1, 4096], &r.vec(4096, 1.0))?;
            let w = mk(dev, dt, &[129, 4096], &r.vec(129 * 4096, 0.02))?;
            Ok(vec![matmul::matmul(&x, &w, None)?])
        });
        case(rep, gpu, "layernorm", dt, tag, &|dev, dt, r| {
            let x = mk(dev, dt, &[33, 1031], &r.vec(33 * 1031, 2.0).iter().map(|v| v + 0.5).collect::<Vec<_>>())?;
            let w = mk(dev, dt, &[1031], &r.vec(1031, 1.0))?;
            let b = mk(dev, dt, &[1031], &r.vec(1031, 1.0))?;
            Ok(vec![norm::layernorm(&x, &w, &b, 1e-6)?])
        });
        case(rep, gpu, "rmsnorm", dt, tag, &|dev, dt, r| {
            let x = mk(dev, dt, &[33, 4096], &r.vec(33 * 4096, 1.0))?;
            let w = mk(dev, dt, &[4096], &r.vec(4096, 1.0))?;
            Ok(vec![norm::rmsnorm(&x, &w, 1e-5)?])
        });
        case(rep, gpu, "add_rmsnorm(fused)", dt, tag, &|dev, dt, r| {
            let mut x = mk(dev, dt, &[19, 4096], &r.vec(19 * 4096, 1.0))?;
            let res = mk(dev, dt, &[19, 4096], &r.vec(19 * 4096, 1.0))?;
            let w = mk(dev, dt, &[4096], &r.vec(4096, 1.0))?;
            let y = cleangate_kernels::cuda::add_rmsnorm(&mut x, &res, &w, 1e-5)?;
            Ok(vec![y, x])
        });
        case(rep, gpu, "gelu(erf)", dt, tag, &|dev, dt, r| {
            let mut v = r.vec(10_007, 3.0);
            v[..4].copy_from_slice(&[f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0]);
            let mut x = mk(dev, dt, &[10_007], &v)?;
            activation::gelu_inplace(&mut x)?;
            Ok(vec![x])
        });
        case(rep, gpu, "relu", dt, tag, &|dev, dt, r| {
            let mut v = r.vec(10_007, 3.0);
            v[..4].copy_from_slice(&[f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0]);
            let mut x = mk(dev, dt, &[10_007], &v)?;
            activation::relu_inplace(&mut x)?;
            Ok(vec![x])
        });
        case(rep, gpu, "swiglu", dt, tag, &|dev, dt, r| {
            let g = mk(dev, dt, &[13, 1101], &r.vec(13 * 1101, 3.0))?;
            let u = mk(dev, dt, &[13, 1101], &r.vec(13 * 1101, 1.0))?;
            Ok(vec![activation::swiglu(&g, &u)?])
        });
        case(rep, gpu, "add", dt, tag, &|dev, dt, r| {
            let mut x = mk(dev, dt, &[7, 999], &r.vec(7 * 999, 1.0))?;
            let y = mk(dev, dt, &[7, 999], &r.vec(7 * 999, 1.0))?;
            activation::add_inplace(&mut x, &y)?;
            Ok(vec![x])
        });
        case(rep, gpu, "layerscale", dt, tag, &|dev, dt, r| {
            let mut x = mk(dev, dt, &[9, 1024], &r.vec(9 * 1024, 1.0))?;
            let g = mk(dev, dt, &[1024], &r.vec(1024, 0.1))?;
            activation::layerscale_inplace(&mut x, &g)?;
            Ok(vec![x])
        });
        case(rep, gpu, "rope(pos up to 700)", dt, tag, &|dev, dt, r| {
            let mut x = mk(dev, dt, &[29, 4 * 128], &r.vec(29 * 512, 1.0))?;
            let pos = mk_i32(dev, r.idx(29, 700))?;
            rope::rope_inplace(&mut x, &pos, 4, 10_000.0)?;
            Ok(vec![x])
        });
        case(rep, gpu, "gather_rows", dt, tag, &|dev, dt, r| {
            let x = mk(dev, dt, &[50, 333], &r.vec(50 * 333, 1.0))?;
            let idx = mk_i32(dev, r.idx(71, 50))?;
            Ok(vec![gather::gather_rows(&x, &idx)?])
        });
        case(rep, gpu, "scatter_rows(dups)", dt, tag, &|dev, dt, r| {
            let mut d = mk(dev, dt, &[40, 257], &r.vec(40 * 257, 1.0))?;
            let s = mk(dev, dt, &[30, 257], &r.vec(30 * 257, 1.0))?;
            let idx = mk_i32(dev, r.idx(30, 40))?; // 30 draws from 40: duplicates likely
            gather::scatter_rows(&mut d, &s, &idx)?;
            Ok(vec![d])
        });
        case(rep, gpu, "embedding(f32 out)", dt, tag, &|dev, dt, r| {
            let t = mk(dev, dt, &[1000, 256], &r.vec(1000 * 256, 1.0))?;
            let ids = mk_i32(dev, r.idx(37, 1000))?;
            Ok(vec![gather::embedding(&t, &ids)?])
        });
        case(rep, gpu, "im2col+patch_embed", dt, tag, &|dev, dt, r| {
            let img = mk(dev, dt, &[3, 28, 42], &r.vec(3 * 28 * 42, 1.0))?;
            let w = mk(dev, dt, &[64, 3 * 14 * 14], &r.vec(64 * 588, 0.05))?;
            let b = mk(dev, dt, &[64], &r.vec(64, 1.0))?;
            Ok(vec![patch::im2col(&img, 14)?, patch::patch_embed(&img, &w, Some(&b), 14)?])
        });
        case(rep, gpu, "normalize_u8", dt, tag, &|dev, dt, r| {
            let px: Vec<u8> = (0..17 * 23 * 3).map(|_| (r.next() >> 56) as u8).collect();
            let img = Tensor::from_u8(&[17, 23, 3], px)?.to_device(dev)?;
            let (m, s) = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]);
            if dev.is_cpu() {
                let out = image::normalize_u8(&img, m, s)?;
                // The CPU reference is f32; round like the GPU's single store for the bf16 case.
                if dt == DType::Bf16 {
                    return Ok(vec![Tensor::from_f32(
                        out.dims(),
                        out.to_vec_f32()?.iter().map(|&v| bf16::from_f32(v).to_f32()).collect(),
                    )?]);
                }
                return Ok(vec![out]);
            }
            Ok(vec![cuda_ops::normalize_hwc_u8(&img, &m, &s, dt)?])
        });
        case(rep, gpu, "topk(ties)", dt, tag, &|dev, dt, r| {
            let v: Vec<f32> = (0..256).map(|_| (r.below(40) as f32) * 0.25).collect();
            let s = mk(dev, dt, &[256], &v)?;
            Ok(vec![topk::topk(&s, 26)?])
        });
        for (kern, kname) in [(AttnKernel::Simple, "simple"), (AttnKernel::Tiled, "tiled")] {
            let nm = |base: &str| format!("attn[{kname}] {base}");
            case(rep, gpu, &nm("bidir 61x8h d64"), dt, tag, &|dev, dt, r| {
                attention_case(dev, dt, r, (61, 61, 8, 8, 64), false, None, None, kern)
            });
            case(rep, gpu, &nm("causal gqa+base+probe"), dt, tag, &|dev, dt, r| {
                attention_case(dev, dt, r, (37, 40, 8, 2, 64), true, Some((100, 30)), Some((9, 50)), kern)
            });
            case(rep, gpu, &nm("d80 (tiled falls back)"), dt, tag, &|dev, dt, r| {
                attention_case(dev, dt, r, (20, 23, 4, 4, 80), true, Some((10, 5)), Some((3, 7)), kern)
            });
            case(rep, gpu, &nm("OFT 605x32h d128+probe"), dt, tag, &|dev, dt, r| {
                attention_case(dev, dt, r, (605, 605, 32, 32, 128), false, None, Some((56, 256)), kern)
            });
            case(rep, gpu, &nm("reuse 375+230 base"), dt, tag, &|dev, dt, r| {
                attention_case(dev, dt, r, (375, 375, 32, 32, 128), false, Some((256, 230)), Some((56, 256)), kern)
            });
        }
    }
    flash_cases(rep, gpu);
    case(rep, gpu, "rmsnorm(0 rows)+gelu(empty)", DType::F32, "f32", &|dev, dt, r| {
        let x = mk(dev, dt, &[0, 64], &[])?;
        let w = mk(dev, dt, &[64], &r.vec(64, 1.0))?;
        let mut e = mk(dev, dt, &[0], &[])?;
        activation::gelu_inplace(&mut e)?;
        Ok(vec![norm::rmsnorm(&x, &w, 1e-5)?, e])
    });
    // bf16 activations with f32 weights, and f32 activations with bf16 weights (the CPU op's mixed case).
    case(rep, gpu, "rmsnorm", DType::Bf16, "bf16/wf32", &|dev, dt, r| {
        let x = mk(dev, dt, &[33, 4096], &r.vec(33 * 4096, 1.0))?;
        let w = mk(dev, DType::F32, &[4096], &r.vec(4096, 1.0))?;
        Ok(vec![norm::rmsnorm(&x, &w, 1e-5)?])
    });
    case(rep, gpu, "layernorm", DType::Bf16, "bf16/wf32", &|dev, dt, r| {
        let x = mk(dev, dt, &[33, 1024], &r.vec(33 * 1024, 1.0))?;
        let w = mk(dev, DType::F32, &[1024], &r.vec(1024, 1.0))?;
        let b = mk(dev, DType::F32, &[1024], &r.vec(1024, 1.0))?;
        Ok(vec![norm::layernorm(&x, &w, &b, 1e-6)?])
    });
    case(rep, gpu, "matmul x f32·W bf16", DType::F32, "f32/wbf16", &|dev, _dt, r| {
        // x stays f32 (not bf16-exact): the CPU op widens W; so must the GPU.
        let x = mk(dev, DType::F32, &[45, 768], &r.vec(45 * 768, 1.0))?;
        let wv = r.vec(300 * 768, 0.04);
        let w = Tensor::from_bf16(&[300, 768], wv.iter().map(|&v| bf16::from_f32(v)).collect())?.to_device(dev)?;
        let b = mk(dev, DType::F32, &[300], &r.vec(300, 1.0))?;
        Ok(vec![matmul::matmul(&x, &w, Some(&b))?])
    });
}

/// The flash kernel (bf16 only) against the CPU op: odd lengths, every compiled head dim, causal, GQA, subset
/// query rows with a KV-base splice (the reuse shapes), and the probe.
fn flash_cases(rep: &mut Report, gpu: &Device) {
    let fl = AttnKernel::Flash;
    // (name, (nq, nf, heads, kv_heads, d), causal, base (total, nb), probe (rows, cols))
    type Shape = (usize, usize, usize, usize, usize);
    let cases: &[(&str, Shape, bool, Option<(usize, usize)>, Option<(usize, usize)>)] = &[
        ("L1 d128", (1, 1, 4, 4, 128), false, None, None),
        ("L17 d128+probe", (17, 17, 4, 4, 128), false, None, Some((5, 20))),
        ("L17 causal d64", (17, 17, 4, 2, 64), true, None, None),
        ("dinov2 261x16h d64", (261, 261, 16, 16, 64), false, None, None),
        ("siglip 256x16h d72", (256, 256, 16, 16, 72), false, None, None),
        ("tiny 37x4h d16", (37, 37, 4, 4, 16), false, None, Some((7, 40))),
        ("tiny 37x3h d24", (37, 37, 3, 3, 24), true, Some((20, 9)), Some((7, 40))),
        ("d32 causal base", (45, 50, 4, 4, 32), true, Some((30, 11)), Some((6, 30))),
        ("d80 causal base", (20, 23, 4, 4, 80), true, Some((10, 5)), Some((3, 7))),
        ("OFT 605x32h d128", (605, 605, 32, 32, 128), false, None, None),
        ("OFT 605 +probe 56x256", (605, 605, 32, 32, 128), false, None, Some((56, 256))),
        ("OFT 605 causal", (605, 605, 32, 32, 128), true, None, Some((56, 256))),
        ("reuse 375+230 base", (375, 375, 32, 32, 128), false, Some((256, 230)), Some((56, 256))),
        ("reuse 145+460 base", (145, 145, 32, 32, 128), false, Some((512, 460)), Some((56, 256))),
        ("gqa 1000x8h/2 d128 causal", (1000, 1000, 8, 2, 128), true, Some((64, 40)), Some((90, 300))),
        ("L1000 bidir d64", (1000, 1000, 8, 8, 64), false, None, None),
    ];
    for &(name, shape, causal, base, probe) in cases {
        case(rep, gpu, &format!("attn[flash] {name}"), DType::Bf16, "bf16", &|dev, dt, r| {
            attention_case(dev, dt, r, shape, causal, base, probe, fl)
        });
    }
}

// ---------------------------------------------------------------------------------------------------------
// NVRTC timings, graph capture, GEMM epilogue and benchmark

fn nvrtc_timings(gpu: &Device) -> Result<()> {
    let Device::Cuda(b) = gpu else { return Ok(()) };
    let c = Compiler::new(b.cc)?;
    println!(
        "nvrtc {}.{}  arch {}  image {:?}  include {:?}  cache {:?}",
        c.nvrtc_version.0, c.nvrtc_version.1, c.arch, c.kind, c.include_dir, c.cache_dir
    );
    let (mut cold, mut warm) = (0.0, 0.0);
    for f in FAMILIES {
        let src = family_source(f);
        let (_, s1) = c.image(f.name, &src, true)?; // NVRTC compile (and cache write)
        let (_, s2) = c.image(f.name, &src, false)?; // cache hit
        println!(
            "  {:<12} compile {:>8.1} ms   cache hit {:>6.2} ms (from cache: {})   {} bytes",
            f.name, s1.ms, s2.ms, s2.from_cache, s1.bytes
        );
        cold += s1.ms;
        warm += s2.ms;
    }
    let t = Instant::now();
    let k = b.kernels()?;
    println!(
        "  total: compile {cold:.1} ms (serial), cache read {warm:.2} ms; backend kernels() (cache + module load) {:.1} ms",
        t.elapsed().as_secs_f64() * 1e3
    );
    for s in &k.stats {
        if !s.from_cache {
            println!("  note: {} was not read from the cache at load", s.family);
        }
    }
    for (family, e) in &k.optional_errors {
        println!("  OPTIONAL FAMILY FAILED: {family}: {e}");
    }
    Ok(())
}

fn gelu_epilogue_and_graph(rep: &mut Report, gpu: &Device) -> Result<()> {
    let Device::Cuda(b) = gpu else { return Ok(()) };
    let mut r = Rng(42);
    let (t, k, n) = (64usize, 1024usize, 384usize);
    let (xv, wv, bv) = (r.vec(t * k, 1.0), r.vec(n * k, 0.03), r.vec(n, 1.0));
    let rb = |v: &[f32]| v.iter().map(|&x| bf16::from_f32(x).to_f32()).collect::<Vec<_>>();
    let (xr, wr, br) = (rb(&xv), rb(&wv), rb(&bv));
    let lin = matmul::matmul(
        &Tensor::from_f32(&[t, k], xr)?,
        &Tensor::from_f32(&[n, k], wr)?,
        Some(&Tensor::from_f32(&[n], br)?),
    )?
    .to_vec_f32()?;
    let want_tanh: Vec<f32> = lin.iter().map(|&v| cuda_ops::gelu_tanh(v)).collect();
    let want_erf: Vec<f32> = lin.iter().map(|&v| activation::gelu_erf_scalar(v)).collect();
    let x = mk(gpu, DType::Bf16, &[t, k], &xv)?;
    let w = mk(gpu, DType::Bf16, &[n, k], &wv)?;
    let bias = mk(gpu, DType::Bf16, &[n], &bv)?;
    let mut y = Tensor::zeros(&[t, n], DType::Bf16, gpu)?;
    cuda_ops::linear_into(&x, &w, Some(&bias), &mut y, Epilogue::BiasGeluTanh)?;
    let got = y.to_vec_f32()?;
    rep.line("gemm epilogue GELU", "bf16", "tanh", &compare(&got, &want_tanh, BF16_TOL), BF16_TOL);
    let e = compare(&got, &want_erf, BF16_TOL);
    println!("  (same output vs exact-erf GELU: max_abs {:.2e}, rel_l2 {:.2e}; informational)", e.max_abs, e.rel_l2);

    // Graph capture: GEMM (cuBLASLt, user workspace) + rmsnorm kernel on the serve stream, replayed twice.
    let s = &b.stream;
    let blas = b.blas(StreamRole::Serve)?;
    let kern = b.kernels()?;
    let nw = mk(gpu, DType::Bf16, &[n], &r.vec(n, 1.0))?;
    let mut y2 = Tensor::zeros(&[t, n], DType::Bf16, gpu)?;
    let mut z = Tensor::zeros(&[t, n], DType::Bf16, gpu)?;
    let (xp, wp, bp, yp) = (ptr(&x, s)?, ptr(&w, s)?, ptr(&bias, s)?, ptr_mut(&mut y2, s)?);
    let shape = GemmShape { t, k, n };
    // Warm the plan cache outside the capture (the heuristic query is host-side, but keep capture minimal).
    // SAFETY: x, w, bias, y2 are live bf16 device tensors of t·k, n·k, n, t·n elements.
    unsafe { blas.linear_raw(GemmTypes::Bf16, shape, Epilogue::Bias, xp, wp, bp, yp) }?;
    cleangate_kernels::cuda::launch::rmsnorm(&kern, s, &y2, &nw, &mut z, 1e-5)?;
    let want = z.to_vec_f32()?;
    let mut z2 = Tensor::zeros(&[t, n], DType::Bf16, gpu)?;
    let drv = |e: cudarc::driver::DriverError| cleangate_kernels::KernelError::Cuda {
        during: "graph",
        message: e.to_string(),
    };
    s.begin_capture(cudarc::driver::sys::CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL).map_err(drv)?;
    // SAFETY: as above; nothing is allocated or copied inside the capture.
    let cap = unsafe { blas.linear_raw(GemmTypes::Bf16, shape, Epilogue::Bias, xp, wp, bp, yp) }
        .and_then(|_| cleangate_kernels::cuda::launch::rmsnorm(&kern, s, &y2, &nw, &mut z2, 1e-5));
    let graph = s.end_capture(cudarc::driver::sys::CUgraphInstantiate_flags(0)).map_err(drv)?;
    cap?;
    let Some(graph) = graph else {
        rep.error("graph capture", "bf16", &"end_capture returned no graph");
        return Ok(());
    };
    graph.launch().map_err(drv)?;
    graph.launch().map_err(drv)?;
    s.synchronize().map_err(drv)?;
    let got = z2.to_vec_f32()?;
    rep.line(
        "graph(cuBLASLt+rmsnorm)",
        "bf16",
        "replay",
        &compare(&got, &want, Tol { abs_frac: 0.0, rel: 0.0, l2: 0.0 }),
        Tol { abs_frac: 0.0, rel: 0.0, l2: 0.0 },
    );
    Ok(())
}

fn gemm_bench(gpu: &Device) -> Result<Vec<String>> {
    let Device::Cuda(b) = gpu else {
        return Ok(vec![]);
    };
    let s = &b.stream;
    let blas = b.blas(StreamRole::Serve)?;
    let drv = |e: cudarc::driver::DriverError| cleangate_kernels::KernelError::Cuda {
        during: "bench",
        message: e.to_string(),
    };
    let ev = |flags| b.ctx.new_event(Some(flags)).map_err(drv);
    let t = 605usize;
    let mut rows = Vec::new();
    let mut r = Rng(7);
    for (k, n, types, label) in [
        (4096usize, 4096usize, GemmTypes::Bf16, "bf16 q/o-proj"),
        (4096, 12288, GemmTypes::Bf16, "bf16 qkv fused"),
        (4096, 22016, GemmTypes::Bf16, "bf16 gate+up fused"),
        (11008, 4096, GemmTypes::Bf16, "bf16 down-proj"),
        (4096, 4096, GemmTypes::F32, "f32 (no TF32) q/o"),
    ] {
        let dt = if types == GemmTypes::F32 { DType::F32 } else { DType::Bf16 };
        let wbytes = n * k * dt.size_bytes();
        let copies = (160usize << 20).div_ceil(wbytes).clamp(1, 4); // rotate W so it is not L2-resident
        let x = mk(gpu, dt, &[t, k], &r.vec(t * k, 1.0))?;
        let wsrc = r.vec(n * k, 0.02);
        let ws: Vec<Tensor> = (0..copies).map(|_| mk(gpu, dt, &[n, k], &wsrc)).collect::<Result<_>>()?;
        let mut y = Tensor::zeros(&[t, n], dt, gpu)?;
        let xp = ptr(&x, s)?;
        let wps: Vec<u64> = ws.iter().map(|w| ptr(w, s)).collect::<Result<_>>()?;
        let yp = ptr_mut(&mut y, s)?;
        let shape = GemmShape { t, k, n };
        let t_plan = Instant::now();
        // SAFETY: x (t·k), each W (n·k), y (t·n) are live device tensors of `dt`.
        unsafe { blas.linear_raw(types, shape, Epilogue::None, xp, wps[0], 0, yp) }?;
        let first_ms = t_plan.elapsed().as_secs_f64() * 1e3;
        let t_cached = Instant::now();
        unsafe { blas.linear_raw(types, shape, Epilogue::None, xp, wps[0], 0, yp) }?;
        let cached_us = t_cached.elapsed().as_secs_f64() * 1e6;
        for i in 0..10 {
            unsafe { blas.linear_raw(types, shape, Epilogue::None, xp, wps[i % copies], 0, yp) }?;
        }
        let iters = 50;
        let (e0, e1) = (
            ev(cudarc::driver::sys::CUevent_flags::CU_EVENT_DEFAULT)?,
            ev(cudarc::driver::sys::CUevent_flags::CU_EVENT_DEFAULT)?,
        );
        let mut times = Vec::with_capacity(iters);
        for i in 0..iters {
            e0.record(s).map_err(drv)?;
            unsafe { blas.linear_raw(types, shape, Epilogue::None, xp, wps[i % copies], 0, yp) }?;
            e1.record(s).map_err(drv)?;
            times.push(e0.elapsed_ms(&e1).map_err(drv)? as f64);
        }
        times.sort_by(|a, b| a.total_cmp(b));
        let med = times[iters / 2];
        let tflops = 2.0 * (t * k * n) as f64 / (med * 1e-3) / 1e12;
        let row = format!(
            "gemm {label:<20} M={t} K={k:<5} N={n:<5}  median {med:>7.4} ms  min {:>7.4} ms  {tflops:>6.1} TFLOP/s  (W x{copies}; first call {first_ms:.2} ms, cached host {cached_us:.1} us)",
            times[0]
        );
        println!("{row}");
        rows.push(row);
    }
    Ok(rows)
}

/// Random bf16 inputs of one bidirectional attention benchmark shape: nq query rows (also the fresh K/V rows,
/// positions 0..nq) and nb KV-base rows at positions nq..nq+nb (one placeholder row when nb = 0).
struct BenchAttn {
    q: Tensor,
    k: Tensor,
    v: Tensor,
    pos: Tensor,
    bk: Tensor,
    bv: Tensor,
    brows: Tensor,
    bpos: Tensor,
    nb: usize,
}

impl BenchAttn {
    fn new(gpu: &Device, r: &mut Rng, nq: usize, nb: usize, h: usize, d: usize) -> Result<BenchAttn> {
        Ok(BenchAttn {
            q: mk(gpu, DType::Bf16, &[nq, h * d], &r.vec(nq * h * d, 1.0))?,
            k: mk(gpu, DType::Bf16, &[nq, h * d], &r.vec(nq * h * d, 1.0))?,
            v: mk(gpu, DType::Bf16, &[nq, h * d], &r.vec(nq * h * d, 1.0))?,
            pos: mk_i32(gpu, (0..nq as i32).collect())?,
            bk: mk(gpu, DType::Bf16, &[nb.max(1), h * d], &r.vec(nb.max(1) * h * d, 1.0))?,
            bv: mk(gpu, DType::Bf16, &[nb.max(1), h * d], &r.vec(nb.max(1) * h * d, 1.0))?,
            brows: mk_i32(gpu, (0..nb as i32).collect())?,
            bpos: mk_i32(gpu, (nq as i32..(nq + nb) as i32).collect())?,
            nb,
        })
    }

    fn args(&self, heads: usize) -> AttnArgs<'_> {
        AttnArgs {
            q: &self.q,
            q_pos: &self.pos,
            k: &self.k,
            v: &self.v,
            kv_pos: &self.pos,
            base: (self.nb > 0).then_some(KvBase { k: &self.bk, v: &self.bv, rows: &self.brows, pos: &self.bpos }),
            heads,
            kv_heads: heads,
            causal: false,
            probe: None,
        }
    }
}

/// (median, min) in ms of 50 CUDA-event-timed calls of `f` on `b`'s stream, after 5 warm-up calls.
fn event_times(
    b: &cleangate_kernels::cuda_backend::CudaBackend,
    f: &mut dyn FnMut() -> Result<()>,
) -> Result<(f64, f64)> {
    let drv = |e: cudarc::driver::DriverError| cleangate_kernels::KernelError::Cuda {
        during: "event timing",
        message: e.to_string(),
    };
    let flags = cudarc::driver::sys::CUevent_flags::CU_EVENT_DEFAULT;
    let (e0, e1) = (b.ctx.new_event(Some(flags)).map_err(drv)?, b.ctx.new_event(Some(flags)).map_err(drv)?);
    for _ in 0..5 {
        f()?;
    }
    let mut times = Vec::new();
    for _ in 0..50 {
        e0.record(&b.stream).map_err(drv)?;
        f()?;
        e1.record(&b.stream).map_err(drv)?;
        times.push(e0.elapsed_ms(&e1).map_err(drv)? as f64);
    }
    times.sort_by(|x, y| x.total_cmp(y));
    Ok((times[25], times[0]))
}

/// Times the attention kernels on the OFT shape (605 rows, 32 heads, d 128, bidirectional), bf16, no probe
/// (simple, tiled, flash), then flash with the probe and on the reuse shapes. Median of 50 event-timed
/// launches after 5 warm-up launches.
fn attn_bench(gpu: &Device) -> Result<Vec<String>> {
    let Device::Cuda(b) = gpu else { return Ok(vec![]) };
    let s = &b.stream;
    let kern = b.kernels()?;
    let time = |f: &mut dyn FnMut() -> Result<()>| event_times(b, f);
    let mut r = Rng(99);
    let (h, d) = (32usize, 128usize);
    let mut rows = Vec::new();
    // (label, nq = fresh rows, base rows, probe)
    for (label, nq, nb, probe) in [
        ("605x605", 605usize, 0usize, false),
        ("605x605+probe", 605, 0, true),
        ("375+230 base", 375, 230, false),
        ("145+460 base", 145, 460, false),
    ] {
        let t = BenchAttn::new(gpu, &mut r, nq, nb, h, d)?;
        let a = t.args(h);
        let ncols = nq + nb;
        let flop = 4.0 * (nq * ncols * h * d) as f64;
        let mut out = Tensor::zeros(&[nq, h * d], DType::Bf16, gpu)?;
        let kernels: &[(AttnKernel, &str)] = if label == "605x605" {
            &[(AttnKernel::Simple, "simple"), (AttnKernel::Tiled, "tiled"), (AttnKernel::Flash, "flash")]
        } else {
            &[(AttnKernel::Flash, "flash")]
        };
        for &(kernel, name) in kernels {
            let resolved = cuda_attention::resolve_kernel(&kern, &a, s, kernel);
            let (med, min) = if probe {
                let (n_pr, n_pc) = (56usize, 256usize);
                let qr = mk_i32(gpu, (0..n_pr as i32).map(|i| 549 + i).collect())?;
                let kp = mk_i32(gpu, (0..n_pc as i32).map(|i| 1 + i).collect())?;
                let mut row_of = Tensor::zeros(&[nq], DType::I32, gpu)?;
                let mut cols = Tensor::zeros(&[n_pc], DType::I32, gpu)?;
                let mut sm = Tensor::zeros(&[nq * h], DType::F32, gpu)?;
                let mut sl = Tensor::zeros(&[nq * h], DType::F32, gpu)?;
                let mut scratch = Tensor::zeros(&[n_pr * h * n_pc], DType::F32, gpu)?;
                let mut pout = Tensor::zeros(&[n_pr, n_pc], DType::F32, gpu)?;
                time(&mut || {
                    let bufs = cleangate_kernels::cuda::attention_flash::FlashProbeBufs {
                        query_rows: &qr,
                        key_pos: &kp,
                        row_of: &mut row_of,
                        cols: &mut cols,
                        stat_m: &mut sm,
                        stat_l: &mut sl,
                        scratch: &mut scratch,
                        out: &mut pout,
                    };
                    cleangate_kernels::cuda::attention_flash::launch_attention_flash(&kern, s, &a, &mut out, Some(bufs))
                })?
            } else {
                time(&mut || cuda_attention::launch_attention(&kern, s, &a, &mut out, None, kernel))?
            };
            let row = format!(
                "attention {name:<6} bf16 {label:<14} 32h d128 (ran {resolved:?}): median {:.4} ms  min {:.4} ms  \
                 ({:.1} TFLOP/s; x32 layers = {:.2} ms)",
                med,
                min,
                flop / (med * 1e-3) / 1e12,
                32.0 * med
            );
            println!("{row}");
            rows.push(row);
        }
    }
    Ok(rows)
}

/// The flash kernel's configurations (`FLASH_VARIANTS`, plus the exported default) on the shapes a serve
/// launches: the LLM dense (605 rows), reuse splices (375 + 230, 145 + 460 base columns) and the two ViTs'
/// attention (2 views as 2 × 16 heads: DINOv2 261 rows d 64, SigLIP 256 rows d 72). Each mma.sync
/// configuration's output must equal v1's bitwise (same arithmetic in the same order), a wgmma one's
/// (`FlashKernel::is_wgmma`: another accumulation unit) be within 5e-3 relative L2 of it; then median of 50
/// event-timed launches. Also prints each kernel's registers, local (spill) bytes and resident blocks per SM.
/// A configuration whose family did not load (the wgmma kernels off sm_90) is listed as not loaded.
fn flash_variant_bench(gpu: &Device) -> Result<(Vec<String>, usize)> {
    use cleangate_kernels::cuda::attention_flash::{
        flash_kernel_for, flash_kernel_for_launch, flash_part_len, launch_flash_raw, set_flash_variant, tma_kernel_for,
        tma_vision_kernel_for, FlashRaw, FLASH_VARIANTS,
    };
    use cleangate_kernels::cuda::attention_flash_tma as tma;
    use cudarc::driver::sys::CUfunction_attribute;
    let Device::Cuda(b) = gpu else { return Ok((vec![], 0)) };
    let s = &b.stream;
    let kern = b.kernels()?;
    let drv = |e: cudarc::driver::DriverError| cleangate_kernels::KernelError::Cuda {
        during: "flash variant bench",
        message: e.to_string(),
    };
    let mut rows = Vec::new();
    let mut failures = 0;
    for (family, e) in &kern.optional_errors {
        let first = e.lines().take(12).collect::<Vec<_>>().join("\n    ");
        println!("OPTIONAL FAMILY FAILED: {family}: {first}");
    }
    // v1 first: the reference every other configuration must equal bitwise. CLEANGATE_FLASH_TABLE=short: v1, the
    // launcher's default and the TMA rows only (a quick look at the TMA kernels).
    let short = std::env::var("CLEANGATE_FLASH_TABLE").is_ok_and(|v| v.trim() == "short");
    let mut configs: Vec<Option<&str>> =
        FLASH_VARIANTS.iter().map(|&(n, _, _)| Some(n)).filter(|n| !short || *n == Some("v1")).collect();
    configs.push(None);
    let sms = b
        .ctx
        .attribute(cudarc::driver::sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)
        .map_err(drv)? as usize;
    let mut r = Rng(7);
    // (label, nq, base rows, heads, d)
    for (label, nq, nb, h, d) in [
        ("llm 605", 605usize, 0usize, 32usize, 128usize),
        ("llm 375+230", 375, 230, 32, 128),
        ("llm 375", 375, 0, 32, 128),
        ("llm 145+460", 145, 460, 32, 128),
        ("llm 145", 145, 0, 32, 128),
        ("dino 2x261 d64", 261, 0, 32, 64),
        ("siglip 2x256 d72", 256, 0, 32, 72),
    ] {
        let t = BenchAttn::new(gpu, &mut r, nq, nb, h, d)?;
        let (q, k, v, pos, bk, bv, brows, bpos) = (&t.q, &t.k, &t.v, &t.pos, &t.bk, &t.bv, &t.brows, &t.bpos);
        let a = t.args(h);
        let flop = 4.0 * (nq * (nq + nb) * h * d) as f64;
        // The raw launch of this shape (`splits` > 1: into `part`); also what names the default's kernel.
        let raw = |splits: usize, part: u64, key_groups: Option<bool>| -> Result<FlashRaw> {
            let (q_rs, kv_rs) = FlashRaw::dense_strides(h, h, d);
            Ok(FlashRaw {
                nq,
                nf: nq,
                nb,
                nb_total: nb,
                heads: h,
                kv_heads: h,
                d,
                dp: d.div_ceil(16) * 16,
                causal: false,
                qp: ptr(q, s)?,
                qpos: ptr(pos, s)?,
                kp: ptr(k, s)?,
                vp: ptr(v, s)?,
                kvp: ptr(pos, s)?,
                bk: if nb > 0 { ptr(bk, s)? } else { 0 },
                bv: if nb > 0 { ptr(bv, s)? } else { 0 },
                brows: if nb > 0 { ptr(brows, s)? } else { 0 },
                bpos: if nb > 0 { ptr(bpos, s)? } else { 0 },
                batch: 1,
                zstride: 0,
                zstride_in: 0,
                q_rs,
                kv_rs,
                splits,
                part,
                pdl: false,
                key_groups,
                base_distinct: true, // BenchAttn's base rows are 0..nb
                ..Default::default()
            })
        };
        let mut reference: Option<Vec<u32>> = None;
        for &name in &configs {
            set_flash_variant(name)?;
            let dp = d.div_ceil(16) * 16;
            // What the launches below run: the selected variant, or the launcher's pick for the shape (since
            // session 16 a key-group kernel where one suits it, which sums in another order than v1).
            let fk = match name {
                Some(_) => flash_kernel_for(dp, nq, h, sms, kern.wgmma_flash),
                None => flash_kernel_for_launch(&kern, s, &raw(1, 0, None)?)?,
            };
            if kern.func(&fk.name).is_err() {
                let row = format!("flash {:<8} {label:<17} not loaded ({})", name.unwrap_or("default"), fk.name);
                println!("{row}");
                rows.push(row);
                continue;
            }
            let mut out = Tensor::zeros(&[nq, h * d], DType::Bf16, gpu)?;
            cuda_attention::launch_attention(&kern, s, &a, &mut out, None, AttnKernel::Flash)?;
            let got = out.to_vec_f32()?;
            let bits: Vec<u32> = got.iter().map(|x| x.to_bits()).collect();
            // A selected variant or the default (Kernels::wgmma_flash on an sm_90 card) may be a wgmma kernel, and the
            // default a key-group one: both are held to the tolerance, not to v1's bits. So is a default launch the
            // TMA kernels take (attention_flash_tma::choice; the split sums in another order, and so does the base).
            // launch_attention's own FlashRaw does not vouch for distinct base rows, so a base launch stays off them.
            let fr = FlashRaw { base_distinct: false, ..raw(1, 0, None)? };
            let tma_pick = tma_kernel_for(&kern, s, &fr, ptr(&out, s)?, false)?;
            // The ViTs' shapes on the vision TMA kernels (attention_flash_tmav), likewise held to the tolerance.
            let vis_pick = tma_vision_kernel_for(&kern, &fr, ptr(&out, s)?, false);
            let exact = tma_pick.is_none() && vis_pick.is_none() && !fk.is_wgmma() && fk.groups <= 1;
            let (same, verdict) = match &reference {
                None => {
                    reference = Some(bits);
                    (true, "= v1 bitwise".to_string())
                }
                Some(rf) if exact => {
                    let same = *rf == bits;
                    (same, if same { "= v1 bitwise" } else { "DIFFERS from v1" }.to_string())
                }
                Some(rf) => {
                    let (rel, nan) = rel_l2_to(&got, Some(rf));
                    let ok = nan == 0 && rel < 5e-3;
                    let bitwise = *rf == bits;
                    (
                        ok,
                        format!(
                            "rel L2 {rel:.1e} vs v1{}{} {}",
                            if bitwise { " (bitwise)" } else { "" },
                            if nan > 0 { format!(", {nan} NaN mismatches") } else { String::new() },
                            if ok { "ok" } else { "MISMATCH" }
                        ),
                    )
                }
            };
            let (med, min) = event_times(b, &mut || {
                cuda_attention::launch_attention(&kern, s, &a, &mut out, None, AttnKernel::Flash)
            })?;
            // After the launches above, which set the function's dynamic shared-memory limit.
            let f = kern.func(&fk.name)?;
            let regs = f.num_regs().map_err(drv)?;
            let local = f.get_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_LOCAL_SIZE_BYTES).map_err(drv)?;
            let occ = f
                .occupancy_max_active_blocks_per_multiprocessor(fk.threads() as u32, fk.smem_bytes(dp), None)
                .map_err(drv)?;
            if !same {
                failures += 1;
            }
            let row = format!(
                "flash {:<8} {label:<17} median {:.4} ms  min {:.4} ms  {:6.1} TFLOP/s | {} | {}",
                name.unwrap_or("default"),
                med,
                min,
                flop / (med * 1e-3) / 1e12,
                match (tma_pick, vis_pick) {
                    // The mma.sync kernel's attributes say nothing about what ran.
                    (Some((wg, lp)), _) => format!("TMA: {}", tma::function(wg, lp)),
                    (None, Some(vk)) => format!("TMA: {}", vk.name),
                    (None, None) => format!(
                        "{regs} regs, {local} B local, {occ} blocks/SM of {} warps × {} m-tiles ({})",
                        fk.warps, fk.m_tiles, fk.name
                    ),
                },
                verdict
            );
            println!("{row}");
            rows.push(row);
        }
        // Split-KV with 2, 3 and 4 splits (flash_splits picks 1 for these shapes), default kernel, raw launch.
        set_flash_variant(None)?;
        // Then the key-group kernel the launcher would take for the shape (forced: `FlashRaw::key_groups`).
        let split_rows: &[(usize, Option<bool>)] =
            if short { &[] } else { &[(2, None), (3, None), (4, None), (1, Some(true))] };
        for &(splits, key_groups) in split_rows {
            let mut out = Tensor::zeros(&[nq, h * d], DType::Bf16, gpu)?;
            let mut part = Tensor::zeros(&[flash_part_len(splits, nq, h, d)], DType::F32, gpu)?;
            let fr = raw(splits, if splits > 1 { ptr_mut(&mut part, s)? } else { 0 }, key_groups)?;
            let op = ptr_mut(&mut out, s)?;
            // SAFETY: the tensors above have the sizes FlashRaw documents for these dims.
            let launch = || unsafe { launch_flash_raw(&kern, s, &fr, op, 0, 0) };
            launch()?;
            let (rel, _) = rel_l2_to(&out.to_vec_f32()?, reference.as_deref());
            let (med, min) = event_times(b, &mut || launch())?;
            if rel >= 5e-3 {
                failures += 1;
            }
            // The launched kernel's registers and local memory (a key-group block of 12 warps has ≤ 168 registers).
            let fk = flash_kernel_for_launch(&kern, s, &fr)?;
            let f = kern.func(&fk.name)?;
            let regs = f.num_regs().map_err(drv)?;
            let local = f.get_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_LOCAL_SIZE_BYTES).map_err(drv)?;
            let row = format!(
                "flash {:<8} {label:<17} median {:.4} ms  min {:.4} ms  {:6.1} TFLOP/s | {} | rel L2 {rel:.1e} vs v1 {} | {} ({regs} regs, {local} B local)",
                if key_groups.is_some() { "groups".to_string() } else { format!("split{splits}") },
                med,
                min,
                flop / (med * 1e-3) / 1e12,
                if key_groups.is_some() { "combine in shared memory" } else { "+ combine" },
                if rel < 5e-3 { "ok" } else { "MISMATCH" },
                fk.name
            );
            println!("{row}");
            rows.push(row);
        }
        // The TMA kernels (attention_flash_tma: d 128; the base, whose rows BenchAttn names in full, read as whole
        // tiles), each warpgroup count whatever the launcher's `choice` would take, raw launch.
        if d == 128 && tma::loaded(&kern) {
            for (wg, lp) in tma::VARIANTS {
                let mut out = Tensor::zeros(&[nq, h * d], DType::Bf16, gpu)?;
                let fr = raw(1, 0, None)?;
                let op = ptr_mut(&mut out, s)?;
                // SAFETY: the tensors above have the sizes FlashRaw documents; the shape is one `choice` accepts
                // but for its one-wave rule, which only concerns speed.
                let launch = || unsafe { tma::launch(&kern, s, &fr, op, wg, lp) };
                launch()?;
                let (rel, nan) = rel_l2_to(&out.to_vec_f32()?, reference.as_deref());
                let (med, min) = event_times(b, &mut || launch())?;
                let ok = rel < 5e-3 && nan == 0;
                if !ok {
                    failures += 1;
                }
                let f = kern.func(tma::function(wg, lp))?;
                let regs = f.num_regs().map_err(drv)?;
                let local = f.get_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_LOCAL_SIZE_BYTES).map_err(drv)?;
                let row = format!(
                    "flash tma{wg}{:<4} {label:<17} median {:.4} ms  min {:.4} ms  {:6.1} TFLOP/s | {} CTAs of {} threads | rel L2 {rel:.1e} vs v1{} {} | {} ({regs} regs, {local} B local)",
                    match lp {
                        tma::KeyLoop::Plain => "",
                        tma::KeyLoop::Pipelined => "p",
                        tma::KeyLoop::Split => "s",
                    },
                    med,
                    min,
                    flop / (med * 1e-3) / 1e12,
                    nq.div_ceil(64 * wg) * h,
                    tma::threads(wg, lp),
                    if nan > 0 { format!(", {nan} NaN mismatches") } else { String::new() },
                    if ok { "ok" } else { "MISMATCH" },
                    tma::function(wg, lp)
                );
                println!("{row}");
                rows.push(row);
            }
        }
    }
    set_flash_variant(None)?;
    Ok((rows, failures))
}

/// The relative L2 distance of `got` from the reference bits `want` (f32 bit patterns) over the elements where neither
/// is NaN, and how many elements are NaN in one only; no reference: (0, 0).
fn rel_l2_to(got: &[f32], want: Option<&[u32]>) -> (f64, usize) {
    let Some(want) = want else { return (0.0, 0) };
    let (mut num, mut den, mut nan) = (0.0f64, 0.0f64, 0usize);
    for (x, y) in got.iter().zip(want.iter().map(|b| f32::from_bits(*b))) {
        if x.is_nan() != y.is_nan() {
            nan += 1;
        } else if !x.is_nan() {
            num += ((x - y) as f64).powi(2);
            den += (y as f64).powi(2);
        }
    }
    ((num / den.max(1e-30)).sqrt(), nan)
}

fn main() -> ExitCode {
    let bench = std::env::args().any(|a| a == "--bench");
    // --flash-variants: only the flash configurations' equality check and timings.
    let variants_only = std::env::args().any(|a| a == "--flash-variants");
    if bench || variants_only {
        // The flash kernel's benchmark configurations are compiled only when asked.
        std::env::set_var("CLEANGATE_FLASH_VARIANTS", "1");
    }
    let gpu = match Device::cuda(0) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("cuda_check: {e}");
            return ExitCode::from(2);
        }
    };
    println!("device: {}", gpu.name());
    if variants_only {
        // The attention timings too (flash with the gate probe among them).
        if let Err(e) = attn_bench(&gpu) {
            println!("attn bench: {e}");
        }
        return match flash_variant_bench(&gpu) {
            Ok((_, 0)) => ExitCode::SUCCESS,
            Ok((_, n)) => {
                println!("{n} configurations differ from v1");
                ExitCode::FAILURE
            }
            Err(e) => {
                println!("flash variants: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let mut rep = Report { failures: 0, rows: Vec::new() };
    if let Err(e) = nvrtc_timings(&gpu) {
        rep.error("nvrtc", "-", &e);
    }
    let t = Instant::now();
    run_cases(&mut rep, &gpu);
    println!("op cases took {:.1} s", t.elapsed().as_secs_f64());
    if let Err(e) = gelu_epilogue_and_graph(&mut rep, &gpu) {
        rep.error("epilogue/graph", "bf16", &e);
    }
    let mut bench_rows = Vec::new();
    if bench {
        match gemm_bench(&gpu) {
            Ok(r) => bench_rows = r,
            Err(e) => rep.error("gemm bench", "-", &e),
        }
        match attn_bench(&gpu) {
            Ok(r) => bench_rows.extend(r),
            Err(e) => rep.error("attn bench", "-", &e),
        }
        match flash_variant_bench(&gpu) {
            Ok((r, fails)) => {
                bench_rows.extend(r);
                rep.failures += fails;
            }
            Err(e) => rep.error("flash variants", "bf16", &e),
        }
    }
    println!("\n==== summary ({}) ====", gpu.name());
    for r in rep.rows.iter().filter(|r| !r.contains(" ok")) {
        println!("{r}");
    }
    for r in &bench_rows {
        println!("{r}");
    }
    println!("{} checks, {} failures", rep.rows.len(), rep.failures);
    if rep.failures == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}
