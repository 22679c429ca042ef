//! acc_gemm: does our accumulating GEMM (`cuda::acc_gemm`, gemm_hopper.cu) compute `y += x · Wᵀ` as cuBLASLt
//! does, and is it faster at the decoder's o- and down-projection shapes? Benchmark and check only; nothing in the
//! service uses it from this program.
//!
//! 1. Check: every configuration worth timing (`acc_gemm::candidates`) and a few more (each width at 1, 2, 3, 4, 6
//!    and 8 splits where k allows) against cuBLASLt's accumulating GEMM on the same random inputs, over shapes with
//!    ragged edges (t, n not multiples of the tile; k not a multiple of 64), and against an f64 host reference on
//!    the small shapes. Relative L2 of the bf16 results; a configuration fails above 5e-3 (a wrong layout or
//!    split gives O(1)).
//! 2. Time: the o-projection (n = k = 4096) and the down-projection (n = 4096, k = 11008) at 56, 145, 375 and 605
//!    rows, with the weights rotated over copies that do not fit the L2 (as in a forward, where every layer's weights
//!    come from HBM): cuBLASLt's accumulating GEMM as the service picks it (its timed search, `Blas::linear_raw`),
//!    then each candidate of ours. Each timing is a CUDA graph of 20 launches, replayed 30 times after 3 warm-up
//!    replays: median and p95 µs a launch.
//!
//!   cargo build --release -p cleangate-kernels --example acc_gemm
//!   target/release/examples/acc_gemm          (GPU machine, sm_90; exits 2 without CUDA, 3 without the kernels)
//!   target/release/examples/acc_gemm --only 375,4096,4096,128,1[,2,1]   (3 launches of cuBLASLt's pick and of
//!                                               that configuration, x / W shared by 2 / 1 tiles, for a profiler)
//!   target/release/examples/acc_gemm --time-only --rows 145,375   (part 2 alone, at those row counts)
//!   CLEANGATE_ACC_GEMM_KNOBS=pf=24,st128=7 …    (a variant of the kernel: `acc_gemm::Knobs`)

use std::process::ExitCode;
use std::sync::Arc;

use cleangate_kernels::cuda::acc_gemm::{self, AccGemm, WIDTHS};
use cleangate_kernels::cuda::blas::{Blas, Epilogue, GemmShape, GemmTypes};
use cleangate_kernels::cuda::{graph_time, Kernels};
use cleangate_kernels::cuda_backend::CudaBackend;
use cleangate_kernels::testutil::Rng;
use cleangate_kernels::{Device, KernelError, Result};
use cudarc::driver::sys::CUevent_flags;
use cudarc::driver::CudaStream;
use half::bf16;

#[path = "support/buf.rs"]
mod buf;
use buf::{drv, rel_l2, Buf};

fn bf16_round(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| bf16::from_f32(x).to_f32()).collect()
}

/// Every configuration the check runs at (t, n, k): the candidates and each width at 1, 2, 3, 4, 6, 8 splits.
fn check_configs(t: usize, n: usize, k: usize, sms: u32) -> Vec<AccGemm> {
    let mut v = acc_gemm::candidates(t, n, k, sms);
    for bn in WIDTHS {
        for splits in [1, 2, 3, 4, 6, 8] {
            let g = AccGemm::split(bn, splits);
            if splits as usize <= k.div_ceil(64) && !v.contains(&g) {
                v.push(g);
            }
        }
        for (share_x, share_w) in acc_gemm::SHARES {
            let g = AccGemm { bn, splits: 1, share_x, share_w };
            if g.check(t, n, k, [0; 3]).is_ok() && !v.contains(&g) {
                v.push(g);
            }
        }
    }
    v
}

/// Part 1; returns the number of failed configurations.
fn check(b: &CudaBackend, k: &Kernels, blas: &Blas, sms: u32) -> Result<usize> {
    let s = &b.stream;
    let mut fails = 0;
    let mut rng = Rng::new(27);
    let shapes = [
        (1, 200, 64),
        (100, 300, 200),
        (130, 450, 1000),
        (56, 4096, 4096),
        (145, 4096, 11008),
        (375, 4096, 4096),
        (605, 4096, 11008),
    ];
    println!("---- check against cuBLASLt (rel L2 of y; host f64 reference where t·n·k ≤ 2^27)");
    for (t, n, kd) in shapes {
        let x = bf16_round(&rng.vec_normal(t * kd, 1.0));
        let w = bf16_round(&rng.vec_normal(n * kd, 1.0 / (kd as f32).sqrt()));
        let y0 = bf16_round(&rng.vec_normal(t * n, 1.0));
        let (mut xd, mut wd, mut y0d) = (Buf::new(s, x.len())?, Buf::new(s, w.len())?, Buf::new(s, y0.len())?);
        xd.upload(s, &x)?;
        wd.upload(s, &w)?;
        y0d.upload(s, &y0)?;
        let yref = Buf::new(s, t * n)?;
        yref.copy_from(s, &y0d, t * n)?;
        // SAFETY: x (t·k), w (n·k), y (t·n) bf16, separate allocations.
        unsafe {
            blas.linear_raw(GemmTypes::Bf16, GemmShape { t, k: kd, n }, Epilogue::Accumulate, xd.p, wd.p, 0, yref.p)?
        };
        let want = yref.read(s)?;
        let host: Option<Vec<f32>> = (t * n * kd <= 1 << 27).then(|| {
            let mut out = vec![0f32; t * n];
            for r in 0..t {
                for c in 0..n {
                    let mut acc = y0[r * n + c] as f64;
                    for i in 0..kd {
                        acc += x[r * kd + i] as f64 * w[c * kd + i] as f64;
                    }
                    out[r * n + c] = bf16::from_f64(acc).to_f32();
                }
            }
            out
        });
        let mut line = format!("  {t:4} x {n:5} x {kd:5}  cuBLASLt");
        if let Some(h) = &host {
            line += &format!(" vs host {:.1e}", rel_l2(&want, h));
        }
        println!("{line}");
        let ydev = Buf::new(s, t * n)?;
        for g in check_configs(t, n, kd, sms) {
            ydev.copy_from(s, &y0d, t * n)?;
            // SAFETY: as above; ydev holds t·n bf16.
            let r = unsafe { acc_gemm::launch(k, s, g, xd.p, wd.p, ydev.p, t, n, kd) };
            let r = r.and_then(|_| b.synchronize());
            let got = match r {
                Ok(()) => ydev.read(s)?,
                Err(e) => {
                    println!("    {:18} FAILED to run: {e}", g.describe());
                    fails += 1;
                    continue;
                }
            };
            let e = rel_l2(&got, &want);
            let eh = host.as_ref().map(|h| rel_l2(&got, h));
            let ok = e <= 5e-3 && eh.is_none_or(|v| v <= 5e-3);
            if !ok {
                fails += 1;
            }
            let hs = eh.map(|v| format!(" host {v:.1e}")).unwrap_or_default();
            println!("    {:18} {e:.1e}{hs}{}", g.describe(), if ok { "" } else { "  FAIL" });
        }
    }
    Ok(fails)
}

/// (median, p95) µs a launch of `record` (20 launches captured in one graph, 3 warm-up and 30 timed replays). The launches run once
/// eagerly first: cuBLASLt's pick is timed at a shape's first call, which must not happen during the capture.
fn time_graph(b: &CudaBackend, s: &Arc<CudaStream>, record: &mut dyn FnMut(usize) -> Result<()>) -> Result<(f64, f64)> {
    const PER: usize = 20;
    for i in 0..PER {
        record(i)?;
    }
    let ev = || b.ctx.new_event(Some(CUevent_flags::CU_EVENT_DEFAULT)).map_err(drv("cuEventCreate"));
    let (e0, e1) = (ev()?, ev()?);
    let mut err = Ok(());
    let t = graph_time::replay_ms(s, &e0, &e1, PER, 3, 30, &mut |i| {
        err = record(i);
        err.is_ok()
    })?;
    err?;
    let t = t.ok_or(KernelError::Cuda { during: "cuStreamEndCapture", message: "no graph".into() })?;
    Ok((t[15] * 1000.0, t[28] * 1000.0))
}

/// Part 2.
fn time(b: &CudaBackend, k: &Kernels, blas: &Blas, sms: u32, rows: &[usize]) -> Result<()> {
    let s = &b.stream;
    let mut rng = Rng::new(7);
    println!(
        "---- time (µs a launch: median / p95; weights rotated over copies larger than the L2; knobs {:?})",
        acc_gemm::knobs()
    );
    for (name, n, kd) in [("o", 4096usize, 4096usize), ("down", 4096, 11008)] {
        let copies = (400usize << 20).div_ceil(2 * n * kd).max(2);
        let w = Buf::new(s, copies * n * kd)?;
        {
            let block = bf16_round(&rng.vec_normal(n * kd, 1.0 / (kd as f32).sqrt()));
            let mut one = Buf::new(s, n * kd)?;
            one.upload(s, &block)?;
            for c in 0..copies {
                w.copy_at(s, c * n * kd, &one, n * kd)?;
            }
        }
        for &t in rows {
            let mut xd = Buf::new(s, t * kd)?;
            xd.upload(s, &bf16_round(&rng.vec_normal(t * kd, 1.0)))?;
            let y = Buf::new(s, t * n)?;
            let wp = |i: usize| w.p + (2 * (i % copies) * n * kd) as u64;
            let flop = 2.0 * (t * n * kd) as f64;
            let (cm, cp) = time_graph(b, s, &mut |i| {
                // SAFETY: x (t·k), w copy (n·k), y (t·n) bf16, separate allocations.
                unsafe {
                    blas.linear_raw(
                        GemmTypes::Bf16,
                        GemmShape { t, k: kd, n },
                        Epilogue::Accumulate,
                        xd.p,
                        wp(i),
                        0,
                        y.p,
                    )
                }
            })?;
            // Which cuBLASLt candidate the timing picked for this shape (its graph time differs by pick: s28b / s28c saw
            // the 375-row o-projection at ≈ 20.5 or ≈ 26 µs, process by process).
            let pick = cleangate_kernels::cuda::blas::tune_records()
                .into_iter()
                .rev()
                .find(|r| r.shape == GemmShape { t, k: kd, n } && r.epilogue == Epilogue::Accumulate)
                .map(|r| {
                    format!(
                        "  pick rank {} {:?}, {:.4} ms alone, graph stage {:?}",
                        r.best_rank, r.best_algo, r.best_ms, r.graph_ms
                    )
                })
                .unwrap_or_default();
            println!(
                "  {name:4} t {t:3}  cuBLASLt          {cm:7.2} / {cp:7.2}  {:5.0} TFLOP/s{pick}",
                flop / cm * 1e-6
            );
            let mut best: Option<(f64, AccGemm)> = None;
            for g in acc_gemm::candidates(t, n, kd, sms) {
                // SAFETY: as above.
                let r = time_graph(b, s, &mut |i| unsafe { acc_gemm::launch(k, s, g, xd.p, wp(i), y.p, t, n, kd) });
                match r {
                    Ok((m, p)) => {
                        println!(
                            "  {name:4} t {t:3}  {:16} {m:7.2} / {p:7.2}  {:5.0} TFLOP/s  ({} CTAs)",
                            g.describe(),
                            flop / m * 1e-6,
                            g.ctas(t, n)
                        );
                        if best.is_none_or(|(bm, _)| m < bm) {
                            best = Some((m, g));
                        }
                    }
                    Err(e) => println!("  {name:4} t {t:3}  {:16} failed: {e}", g.describe()),
                }
            }
            if let Some((m, g)) = best {
                println!("  {name:4} t {t:3}  best {}: {m:.2} µs against {cm:.2} ({:+.2})", g.describe(), m - cm);
            }
        }
    }
    Ok(())
}

fn only(b: &CudaBackend, k: &Kernels, blas: &Blas, spec: &str) -> Result<bool> {
    let v: Vec<usize> = spec.split(',').filter_map(|x| x.trim().parse().ok()).collect();
    let (t, n, kd, bn, splits, sx, sw) = match v[..] {
        [t, n, kd, bn, splits] => (t, n, kd, bn, splits, 1, 1),
        [t, n, kd, bn, splits, sx, sw] => (t, n, kd, bn, splits, sx, sw),
        _ => {
            return Err(KernelError::Invalid {
                op: "acc_gemm --only",
                what: format!("{spec:?}: want T,N,K,BN,S[,SX,SW]"),
            })
        }
    };
    let s = &b.stream;
    let mut rng = Rng::new(5);
    let mut xd = Buf::new(s, t * kd)?;
    xd.upload(s, &bf16_round(&rng.vec_normal(t * kd, 1.0)))?;
    let mut wd = Buf::new(s, n * kd)?;
    wd.upload(s, &bf16_round(&rng.vec_normal(n * kd, 1.0 / (kd as f32).sqrt())))?;
    let y = Buf::new(s, t * n)?;
    let g = AccGemm { bn: bn as u32, splits: splits as u32, share_x: sx as u32, share_w: sw as u32 };
    // `blas` has no kernel of ours attached, so with CLEANGATE_ACC_GEMM_SEARCH=0 no tuning run launches anything
    // but the six GEMMs.
    for _ in 0..3 {
        // SAFETY: x (t·k), w (n·k), y (t·n) bf16, separate allocations.
        unsafe {
            blas.linear_raw(GemmTypes::Bf16, GemmShape { t, k: kd, n }, Epilogue::Accumulate, xd.p, wd.p, 0, y.p)?
        };
    }
    for _ in 0..3 {
        // SAFETY: as above.
        unsafe { acc_gemm::launch(k, s, g, xd.p, wd.p, y.p, t, n, kd)? };
    }
    b.synchronize()?;
    println!("ran cuBLASLt and {} at {t} x {n} x {kd}, 3 launches each", g.describe());
    Ok(true)
}

fn run(b: &CudaBackend) -> Result<bool> {
    let k = b.kernels()?;
    if !k.acc_gemm {
        println!("acc_gemm: the sm_90a GEMM family is not loaded: {:?}", k.optional_errors);
        return Ok(false);
    }
    // cuBLASLt alone, as the service runs it without our kernel (its timed search, no `attach_own_gemm`): the
    // backend's handles would let the tuning pick ours, and the baseline would no longer be cuBLASLt's.
    let blas = Blas::new(b.stream.clone())?;
    let sms = b
        .ctx
        .attribute(cudarc::driver::sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)
        .map_err(drv("attribute"))? as u32;
    println!("acc_gemm on {} ({sms} SMs)", b.describe());
    // `--only T,N,K,BN,S`: cuBLASLt's accumulating GEMM and then ours, 3 launches each at that shape and
    // configuration, and nothing else (for a profiler: ncu -k regex:'gemm_acc_hopper|nvjet').
    if let Some(spec) = std::env::args().skip_while(|a| a != "--only").nth(1) {
        return only(b, &k, &blas, &spec);
    }
    let arg = |name: &str| std::env::args().skip_while(|a| a != name).nth(1);
    let rows: Vec<usize> = match arg("--rows") {
        None => vec![56, 145, 375, 605],
        Some(list) => {
            list.split(',').map(|r| r.trim().parse::<usize>()).collect::<std::result::Result<_, _>>().map_err(|_| {
                KernelError::Invalid { op: "acc_gemm --rows", what: format!("{list:?}: want a list of row counts") }
            })?
        }
    };
    let fails = if std::env::args().any(|a| a == "--time-only") {
        0
    } else {
        let f = check(b, &k, &blas, sms)?;
        println!("check: {f} failed configuration(s)");
        f
    };
    if std::env::args().any(|a| a == "--check-only") {
        return Ok(fails == 0);
    }
    time(b, &k, &blas, sms, &rows)?;
    Ok(fails == 0)
}

fn main() -> ExitCode {
    // The family is built only when asked for (`acc_gemm::wanted`); this program exists to run it. Set before any
    // thread starts.
    std::env::set_var("CLEANGATE_OWN_GEMM", "1");
    let gpu = match Device::cuda(0) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("acc_gemm: {e}");
            return ExitCode::from(2);
        }
    };
    let Device::Cuda(b) = &gpu else { return ExitCode::from(2) };
    match run(b) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(3),
        Err(e) => {
            println!("acc_gemm: {e}");
            ExitCode::FAILURE
        }
    }
}
