//! vit_gemms: would one strided-batch GEMM over both ViT backbones (DINOv2 zero-padded to SigLIP's widths)
//! beat today's two branches on two streams? Benchmark only; the embedding graph is unchanged by it.
//!
//! Why (benches/gpu/CUDA_NOTES.md, "The vision stage"): the stage is two chains of small GEMMs (M = 512 / 522,
//! K = 1024–4304) at 150–420 TFLOP/s; forked they take 3.0 ms against 3.5 one after the other, so they
//! overlap badly. Zero-padding DINOv2-L (d 1024, MLP 4096, 522 rows) to SigLIP-so400m's shape (d 1152, MLP
//! 4304) makes each same-position GEMM pair one problem shape, so one batch-2 launch (twice the tiles, one
//! chain) could replace two concurrent ones. Padding is exact (zero weights and biases keep the padded
//! columns 0 through LayerNorm with zero γ/β, GELU(0) = 0), but costs ≈ +25 % of DINOv2's FLOPs.
//!
//! Prints, per GEMM kind (qkv, proj, fc1 + GELU, fc2; weights rotated over the layers so that they come from
//! HBM as in a forward): each backbone alone, both one after the other, both forked onto two streams, and
//! the padded batch; then the whole GEMM chain (SigLIP 26 blocks, DINOv2 23) as CUDA graphs: serial, forked
//! (today's shape of the stage, without its attention and LayerNorm kernels) and batched (23 batch-2 blocks and
//! SigLIP's last 3 alone). Median / p95 of 50 event-timed runs after 5 warm-up runs. Also checks the
//! batched GEMM against the two separate ones on layer 0 (relative L2 of the true columns).
//!
//!   cargo build --release -p cleangate-kernels --example vit_gemms
//!   target/release/examples/vit_gemms [--tune]   (GPU machine; exits 2 without CUDA)
//!
//! `--tune` then picks the forked chains' cuBLASLt algorithms by timing the whole captured graph
//! (`tune_in_graph`).

use std::process::ExitCode;
use std::sync::Arc;

use cleangate_kernels::algo_search::coordinate_descent;
use cleangate_kernels::cuda::blas::{Blas, Epilogue, GemmBatch, GemmShape, GemmTypes};
use cleangate_kernels::cuda_backend::{CudaBackend, StreamRole};
use cleangate_kernels::{Device, KernelError, Result};
use cudarc::driver::sys::{CUevent_flags, CUgraphInstantiate_flags, CUstreamCaptureMode};
use cudarc::driver::CudaStream;

#[path = "support/buf.rs"]
mod buf;
use buf::{drv, rel_l2, Buf};

/// One backbone's GEMM widths: rows (views · tokens), model width, MLP width, blocks.
#[derive(Clone, Copy)]
struct Dims {
    rows: usize,
    d: usize,
    mlp: usize,
    blocks: usize,
}

const SIGLIP: Dims = Dims { rows: 512, d: 1152, mlp: 4304, blocks: 26 };
const DINO: Dims = Dims { rows: 522, d: 1024, mlp: 4096, blocks: 23 };
/// The padded shape both take in the batch: SigLIP's widths, DINOv2's rows.
const PAD: Dims = Dims { rows: 522, d: 1152, mlp: 4304, blocks: 23 };

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Qkv,
    Proj,
    Fc1,
    Fc2,
}
const KINDS: [Kind; 4] = [Kind::Qkv, Kind::Proj, Kind::Fc1, Kind::Fc2];

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Qkv => "qkv",
            Kind::Proj => "proj",
            Kind::Fc1 => "fc1+gelu",
            Kind::Fc2 => "fc2",
        }
    }
    /// (k, n) of this kind at `d`.
    fn kn(self, d: Dims) -> (usize, usize) {
        match self {
            Kind::Qkv => (d.d, 3 * d.d),
            Kind::Proj => (d.d, d.d),
            Kind::Fc1 => (d.d, d.mlp),
            Kind::Fc2 => (d.mlp, d.d),
        }
    }
    fn epilogue(self) -> Epilogue {
        if self == Kind::Fc1 {
            Epilogue::BiasGeluTanh
        } else {
            Epilogue::Bias
        }
    }
}

/// Fills `dst` with copies of the random block `src` (device to device).
fn fill(s: &Arc<CudaStream>, dst: &Buf, elems: usize, src: &Buf, block: usize) -> Result<()> {
    let mut at = 0;
    while at < elems {
        let n = block.min(elems - at);
        dst.copy_at(s, at, src, n)?;
        at += n;
    }
    Ok(())
}

/// Weights of one kind for `layers` layers (padded or not), and its biases, laid out so that batch problem
/// b of layer l is at (l·batch + b)·stride.
struct KindWeights {
    w: Buf,
    bias: Buf,
    k: usize,
    n: usize,
}

impl KindWeights {
    fn new(s: &Arc<CudaStream>, kind: Kind, d: Dims, copies: usize, rnd: &Buf, block: usize) -> Result<KindWeights> {
        let (k, n) = kind.kn(d);
        let w = Buf::new(s, copies * k * n)?;
        fill(s, &w, copies * k * n, rnd, block)?;
        let bias = Buf::new(s, copies * n)?;
        fill(s, &bias, copies * n, rnd, block)?;
        Ok(KindWeights { w, bias, k, n })
    }
    fn w(&self, i: usize) -> u64 {
        self.w.at(i * self.k * self.n)
    }
    fn b(&self, i: usize) -> u64 {
        self.bias.at(i * self.n)
    }
}

/// One backbone's (or the padded pair's) weights for every kind, and activations.
struct Net {
    dims: Dims,
    batch: usize,
    kinds: Vec<KindWeights>,
    /// Per kind: input (rows·k per problem) and output (rows·n per problem).
    x: Vec<Buf>,
    y: Vec<Buf>,
}

impl Net {
    fn new(s: &Arc<CudaStream>, dims: Dims, batch: usize, layers: usize, rnd: &Buf, block: usize) -> Result<Net> {
        let mut kinds = Vec::new();
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for kind in KINDS {
            let kw = KindWeights::new(s, kind, dims, layers * batch, rnd, block)?;
            let xb = Buf::new(s, batch * dims.rows * kw.k)?;
            fill(s, &xb, batch * dims.rows * kw.k, rnd, block)?;
            y.push(Buf::new(s, batch * dims.rows * kw.n)?);
            x.push(xb);
            kinds.push(kw);
        }
        Ok(Net { dims, batch, kinds, x, y })
    }

    /// Layer `layer`'s GEMM of `kind` on `blas`' stream (all `batch` problems in one call).
    fn gemm(&self, blas: &Blas, kind: Kind, layer: usize) -> Result<()> {
        let i = KINDS.iter().position(|&k| k == kind).unwrap_or(0);
        let kw = &self.kinds[i];
        let (k, n, t) = (kw.k, kw.n, self.dims.rows);
        let first = layer * self.batch;
        let batch = GemmBatch {
            count: self.batch as u32,
            x: (t * k) as u64,
            w: (k * n) as u64,
            y: (t * n) as u64,
            bias: n as u64,
        };
        // SAFETY: x holds batch·t·k, y batch·t·n, the weights (layers·batch)·n·k and the biases (layers·batch)·n
        // bf16 elements; outputs and inputs are separate allocations.
        unsafe {
            blas.linear_batched_raw_on(
                GemmTypes::Bf16,
                GemmShape { t, k, n },
                kind.epilogue(),
                (self.x[i].p, kw.w(first), kw.b(first), self.y[i].p),
                batch,
                0,
            )
        }
    }

    /// The (unbatched) GEMM shape of `kind`.
    fn shape(&self, kind: Kind) -> GemmShape {
        let (k, n) = kind.kn(self.dims);
        GemmShape { t: self.dims.rows, k, n }
    }

    /// Every GEMM of `blocks` blocks, in block order.
    fn chain(&self, blas: &Blas, blocks: std::ops::Range<usize>, layers: usize) -> Result<()> {
        for l in blocks {
            for kind in KINDS {
                self.gemm(blas, kind, l % layers)?;
            }
        }
        Ok(())
    }
}

/// (median, p95) ms of 50 event-timed runs of `f` on `s` after 5 warm-up runs.
fn time(b: &CudaBackend, s: &Arc<CudaStream>, f: &mut dyn FnMut(usize) -> Result<()>) -> Result<(f64, f64)> {
    let ev = || b.ctx.new_event(Some(CUevent_flags::CU_EVENT_DEFAULT)).map_err(drv("cuEventCreate"));
    let (e0, e1) = (ev()?, ev()?);
    for i in 0..5 {
        f(i)?;
    }
    let mut t = Vec::new();
    for i in 0..50 {
        e0.record(s).map_err(drv("cuEventRecord"))?;
        f(5 + i)?;
        e1.record(s).map_err(drv("cuEventRecord"))?;
        t.push(e0.elapsed_ms(&e1).map_err(drv("cuEventElapsedTime"))? as f64);
    }
    t.sort_by(|a, b| a.total_cmp(b));
    Ok((t[25], t[47]))
}

fn capture(
    s: &Arc<CudaStream>,
    node_priority: bool,
    record: &dyn Fn() -> Result<()>,
) -> Result<cudarc::driver::CudaGraph> {
    record()?;
    s.synchronize().map_err(drv("synchronize"))?;
    s.begin_capture(CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL).map_err(drv("cuStreamBeginCapture"))?;
    let rec = record();
    let flags = if node_priority {
        CUgraphInstantiate_flags::CUDA_GRAPH_INSTANTIATE_FLAG_USE_NODE_PRIORITY
    } else {
        CUgraphInstantiate_flags(0)
    };
    let g = s.end_capture(flags).map_err(drv("cuStreamEndCapture"));
    rec?;
    g?.ok_or(KernelError::Cuda { during: "cuStreamEndCapture", message: "no graph".into() })
}

/// Layer 0 of `kind`: the padded batch's two problems against SigLIP and DINOv2 alone on the same numbers.
fn check(b: &CudaBackend, blas: &Blas, kind: Kind) -> Result<(f64, f64)> {
    let s = &b.stream;
    let mut rng = 0x9e3779b97f4a7c15u64;
    let mut rnd = |n: usize, scale: f32| -> Vec<f32> {
        (0..n)
            .map(|_| {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                ((rng >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * scale
            })
            .collect()
    };
    let (pk, pn) = kind.kn(PAD);
    let mut results = Vec::new();
    let mut bx = vec![0f32; 2 * PAD.rows * pk];
    let mut bw = vec![0f32; 2 * pk * pn];
    let mut bb = vec![0f32; 2 * pn];
    let mut singles = Vec::new();
    for (p, dims) in [SIGLIP, DINO].into_iter().enumerate() {
        let (k, n) = kind.kn(dims);
        let (x, w, bias) = (rnd(dims.rows * k, 1.0), rnd(n * k, 0.03), rnd(n, 0.5));
        for r in 0..dims.rows {
            bx[p * PAD.rows * pk + r * pk..][..k].copy_from_slice(&x[r * k..][..k]);
        }
        for r in 0..n {
            bw[p * pk * pn + r * pk..][..k].copy_from_slice(&w[r * k..][..k]);
        }
        bb[p * pn..][..n].copy_from_slice(&bias);
        let (mut xd, mut wd, mut bd, yd) =
            (Buf::new(s, x.len())?, Buf::new(s, w.len())?, Buf::new(s, n)?, Buf::new(s, dims.rows * n)?);
        xd.upload(s, &x)?;
        wd.upload(s, &w)?;
        bd.upload(s, &bias)?;
        // SAFETY: x (rows·k), w (n·k), bias (n), y (rows·n) bf16, separate allocations.
        unsafe {
            blas.linear_raw(GemmTypes::Bf16, GemmShape { t: dims.rows, k, n }, kind.epilogue(), xd.p, wd.p, bd.p, yd.p)?
        };
        singles.push((yd.read(s)?, dims, n));
    }
    let (mut xd, mut wd, mut bd, yd) =
        (Buf::new(s, bx.len())?, Buf::new(s, bw.len())?, Buf::new(s, bb.len())?, Buf::new(s, 2 * PAD.rows * pn)?);
    xd.upload(s, &bx)?;
    wd.upload(s, &bw)?;
    bd.upload(s, &bb)?;
    let batch = GemmBatch {
        count: 2,
        x: (PAD.rows * pk) as u64,
        w: (pk * pn) as u64,
        y: (PAD.rows * pn) as u64,
        bias: pn as u64,
    };
    // SAFETY: two problems of PAD.rows·pk, pn·pk, pn, PAD.rows·pn bf16 each, separate allocations.
    unsafe {
        blas.linear_batched_raw_on(
            GemmTypes::Bf16,
            GemmShape { t: PAD.rows, k: pk, n: pn },
            kind.epilogue(),
            (xd.p, wd.p, bd.p, yd.p),
            batch,
            0,
        )?
    };
    let got = yd.read(s)?;
    for (p, (want, dims, n)) in singles.iter().enumerate() {
        let mut mine = Vec::with_capacity(dims.rows * n);
        let mut pad_max = 0f32;
        for r in 0..PAD.rows {
            let row = &got[p * PAD.rows * pn + r * pn..][..pn];
            if r < dims.rows {
                mine.extend_from_slice(&row[..*n]);
                pad_max = row[*n..].iter().fold(pad_max, |m, v| m.max(v.abs()));
            }
        }
        if pad_max != 0.0 {
            return Err(KernelError::Invalid {
                op: "vit_gemms",
                what: format!("{}: padded columns not zero ({pad_max})", kind.name()),
            });
        }
        results.push(rel_l2(&mine, want));
    }
    Ok((results[0], results[1]))
}

fn run(b: &CudaBackend) -> Result<bool> {
    let s = &b.stream;
    let side = &b.side;
    let blas = b.blas(StreamRole::Serve)?;
    let side_blas = b.side_blas()?;
    println!("device: {}", b.name);
    let mut ok = true;
    for kind in KINDS {
        let (es, ed) = check(b, &blas, kind)?;
        let pass = es < 1e-2 && ed < 1e-2;
        ok &= pass;
        println!(
            "check {:<9} batched vs alone: SigLIP rel L2 {es:.2e}, DINOv2 {ed:.2e}, padded columns 0  {}",
            kind.name(),
            if pass { "ok" } else { "FAIL" }
        );
    }
    // Random weights (HBM-resident: each backbone's layers rotate through distinct copies).
    let block = 8 << 20;
    let mut rnd = Buf::new(s, block)?;
    let mut r = 1u64;
    let v: Vec<f32> = (0..block)
        .map(|_| {
            r = r.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((r >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.06
        })
        .collect();
    rnd.upload(s, &v)?;
    let sig = Net::new(s, SIGLIP, 1, SIGLIP.blocks, &rnd, block)?;
    let dino = Net::new(s, DINO, 1, DINO.blocks, &rnd, block)?;
    let pad = Net::new(s, PAD, 2, PAD.blocks, &rnd, block)?;
    let sig_tail = Net::new(s, Dims { rows: PAD.rows, ..SIGLIP }, 1, SIGLIP.blocks - DINO.blocks, &rnd, block)?;
    s.synchronize().map_err(drv("synchronize"))?;
    let gf = |kind: Kind, d: Dims, batch: usize| {
        let (k, n) = kind.kn(d);
        2.0 * (batch * d.rows * k * n) as f64 / 1e9
    };
    println!(
        "\n{:<9} {:>14} {:>14} {:>14} {:>14} {:>14}   ms median / p95 (GFLOP S + D = useful work)",
        "GEMM", "SigLIP alone", "DINOv2 alone", "both serial", "both forked", "padded batch"
    );
    for kind in KINDS {
        let fmt = |(m, p): (f64, f64)| format!("{m:.4}/{p:.4}");
        let alone_s = time(b, s, &mut |i| sig.gemm(&blas, kind, i % SIGLIP.blocks))?;
        let alone_d = time(b, s, &mut |i| dino.gemm(&blas, kind, i % DINO.blocks))?;
        let serial = time(b, s, &mut |i| {
            sig.gemm(&blas, kind, i % SIGLIP.blocks)?;
            dino.gemm(&blas, kind, i % DINO.blocks)
        })?;
        let forked = time(b, s, &mut |i| {
            side.join(s).map_err(drv("fork"))?;
            sig.gemm(&side_blas, kind, i % SIGLIP.blocks)?;
            dino.gemm(&blas, kind, i % DINO.blocks)?;
            s.join(side).map_err(drv("join"))
        })?;
        let batched = time(b, s, &mut |i| pad.gemm(&blas, kind, i % PAD.blocks))?;
        println!(
            "{:<9} {:>14} {:>14} {:>14} {:>14} {:>14}   ({:.2} + {:.2} GFLOP; batched {:.0} TFLOP/s useful)",
            kind.name(),
            fmt(alone_s),
            fmt(alone_d),
            fmt(serial),
            fmt(forked),
            fmt(batched),
            gf(kind, SIGLIP, 1),
            gf(kind, DINO, 1),
            (gf(kind, SIGLIP, 1) + gf(kind, DINO, 1)) / batched.0
        );
    }
    // The GEMM chains as graphs.
    let np = b.priorities.node_priority;
    let serial = capture(s, np, &|| {
        sig.chain(&blas, 0..SIGLIP.blocks, SIGLIP.blocks)?;
        dino.chain(&blas, 0..DINO.blocks, DINO.blocks)
    })?;
    let forked = capture(s, np, &|| {
        side.join(s).map_err(drv("fork"))?;
        sig.chain(&side_blas, 0..SIGLIP.blocks, SIGLIP.blocks)?;
        dino.chain(&blas, 0..DINO.blocks, DINO.blocks)?;
        s.join(side).map_err(drv("join"))
    })?;
    let batched = capture(s, np, &|| {
        pad.chain(&blas, 0..PAD.blocks, PAD.blocks)?;
        sig_tail.chain(&blas, 0..SIGLIP.blocks - DINO.blocks, SIGLIP.blocks - DINO.blocks)
    })?;
    let useful: f64 = KINDS.iter().map(|&k| gf(k, SIGLIP, 1) * 26.0 + gf(k, DINO, 1) * 23.0).sum();
    println!("\nGEMM chains as CUDA graphs ({useful:.0} GFLOP of useful work; ms median / p95):");
    for (name, g) in
        [("serial (both on one stream)", &serial), ("forked (today's stage)", &forked), ("padded batch", &batched)]
    {
        let (m, p) = time(b, s, &mut |_| g.launch().map_err(drv("cuGraphLaunch")))?;
        println!("  {name:<28} {m:.3} / {p:.3}   ({:.0} TFLOP/s useful)", useful / m);
    }
    if std::env::args().any(|a| a == "--tune") {
        let forked = || {
            capture(s, np, &|| {
                side.join(s).map_err(drv("fork"))?;
                sig.chain(&side_blas, 0..SIGLIP.blocks, SIGLIP.blocks)?;
                dino.chain(&blas, 0..DINO.blocks, DINO.blocks)?;
                s.join(side).map_err(drv("join"))
            })
        };
        tune_in_graph(b, &forked, [(&*side_blas, &sig, "SigLIP"), (&*blas, &dino, "DINOv2")])?;
    }
    Ok(ok)
}

/// `--tune`: the forked GEMM chains' algorithms chosen by timing the whole captured graph, one shape at a time
/// (`algo_search::coordinate_descent` over the 8 shapes, two passes; a candidate replaces the current pick only
/// if the graph's median is ≥ 0.5 % shorter), then heuristic and tuned picks alternated three times.
fn tune_in_graph(
    b: &CudaBackend,
    capture_forked: &dyn Fn() -> Result<cudarc::driver::CudaGraph>,
    nets: [(&Blas, &Net, &str); 2],
) -> Result<()> {
    let s = &b.stream;
    // Item i: shape `KINDS[i % 4]` of `nets[i / 4]`.
    let items: Vec<(&Blas, &Net, &str, Kind)> =
        nets.iter().flat_map(|&(h, net, name)| KINDS.map(|kind| (h, net, name, kind))).collect();
    let mut set = |i: usize, rank: usize| -> Result<()> {
        let (h, net, _, kind) = items[i];
        h.choose(GemmTypes::Bf16, net.shape(kind), kind.epilogue(), 1, rank);
        Ok(())
    };
    let mut measure = || -> Result<f64> {
        let g = capture_forked()?;
        Ok(time(b, s, &mut |_| g.launch().map_err(drv("cuGraphLaunch")))?.0)
    };
    let counts: Vec<usize> = items
        .iter()
        .map(|&(h, net, _, kind)| h.candidate_count(GemmTypes::Bf16, net.shape(kind), kind.epilogue(), 1))
        .collect();
    let rep = coordinate_descent(&counts, 0.005, 2, &mut set, &mut measure)?;
    println!("\nIn-graph tuning of the forked chains (heuristic picks: {:.3} ms):", rep.baseline_ms);
    for (row, times) in rep.times_ms.iter().enumerate() {
        let (_, _, name, kind) = items[row % items.len()];
        let t: Vec<String> = times.iter().map(|t| format!("{t:.3}")).collect();
        println!(
            "  pass {} {name:<6} {:<9} {} candidates: [{}]",
            row / items.len(),
            kind.name(),
            times.len(),
            t.join(" ")
        );
    }
    println!("  tuned {:.3} ms, picks {:?}", rep.tuned_ms, rep.picks);
    println!("  alternating (ms, median of 50 replays): heuristic / tuned");
    for _ in 0..3 {
        for i in 0..items.len() {
            set(i, 0)?;
        }
        let h = measure()?;
        for (i, &r) in rep.picks.iter().enumerate() {
            set(i, r)?;
        }
        let t = measure()?;
        println!("    {h:.3} / {t:.3}");
    }
    Ok(())
}

fn main() -> ExitCode {
    let gpu = match Device::cuda(0) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("vit_gemms: {e}");
            return ExitCode::from(2);
        }
    };
    let Device::Cuda(b) = &gpu else { return ExitCode::from(2) };
    match run(b) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => {
            println!("a batched GEMM differs from the separate ones");
            ExitCode::FAILURE
        }
        Err(e) => {
            println!("vit_gemms: {e}");
            ExitCode::FAILURE
        }
    }
}
