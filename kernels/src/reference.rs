//! Independent re-derivations of every op, written differently from the CPU references on purpose (f64,
//! naive loops, a dense position-indexed attention matrix, complex-number RoPE, a direct convolution, a
//! non-separable 2-D resize filter). `checks.rs` compares the ops against these; the unit tests and
//! `cleangate selftest` share that one copy. Plain slices in, f64 out; no error handling (callers build
//! consistent inputs).

/// y (t, n) = x (t, k) · w (n, k)ᵀ + bias (n): triple loop in f64.
pub fn matmul(x: &[f32], w: &[f32], bias: Option<&[f32]>, t: usize, k: usize, n: usize) -> Vec<f64> {
    let mut y = vec![0.0f64; t * n];
    for i in 0..t {
        for o in 0..n {
            let mut s = bias.map_or(0.0, |b| b[o] as f64);
            for j in 0..k {
                s += x[i * k + j] as f64 * w[o * k + j] as f64;
            }
            y[i * n + o] = s;
        }
    }
    y
}

/// LayerNorm per row via E[x²] − E[x]² in f64.
pub fn layernorm(x: &[f32], w: &[f32], b: &[f32], cols: usize, eps: f64) -> Vec<f64> {
    let mut y = vec![0.0f64; x.len()];
    for (yr, xr) in y.chunks_mut(cols).zip(x.chunks(cols)) {
        let n = cols as f64;
        let (s1, s2) = xr.iter().fold((0.0, 0.0), |(a, b), &v| (a + v as f64, b + (v as f64) * (v as f64)));
        let mean = s1 / n;
        let var = (s2 / n - mean * mean).max(0.0);
        for c in 0..cols {
            yr[c] = (xr[c] as f64 - mean) / (var + eps).sqrt() * w[c] as f64 + b[c] as f64;
        }
    }
    y
}

/// RMSNorm per row in f64: x / √(mean(x²) + eps) · w.
pub fn rmsnorm(x: &[f32], w: &[f32], cols: usize, eps: f64) -> Vec<f64> {
    let mut y = vec![0.0f64; x.len()];
    for (yr, xr) in y.chunks_mut(cols).zip(x.chunks(cols)) {
        let ms = xr.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / cols as f64;
        for c in 0..cols {
            yr[c] = xr[c] as f64 / (ms + eps).sqrt() * w[c] as f64;
        }
    }
    y
}

/// GELU as x·Φ(x) with Φ(x) = erfc(−x/√2)/2, in f64.
pub fn gelu(x: f32) -> f64 {
    let x = x as f64;
    x * 0.5 * libm::erfc(-x / std::f64::consts::SQRT_2)
}

pub fn relu(x: f32) -> f64 {
    if x.is_nan() {
        f64::NAN
    } else {
        (x as f64).max(0.0)
    }
}

/// silu(g)·u with σ written through tanh: σ(g) = (1 + tanh(g/2))/2.
pub fn swiglu(g: f32, u: f32) -> f64 {
    let g = g as f64;
    g * 0.5 * (1.0 + (g / 2.0).tanh()) * u as f64
}

/// RoPE as a complex rotation: for head h and i < d/2, z = x[i] + i·x[i + d/2] is multiplied by
/// e^{i·pos·θ^(−2i/d)}; the real part goes to i, the imaginary part to i + d/2. Angles in f64.
pub fn rope(x: &[f32], pos: &[i32], heads: usize, d: usize, theta: f64) -> Vec<f64> {
    let half = d / 2;
    let mut y = vec![0.0f64; x.len()];
    for (r, &p) in pos.iter().enumerate() {
        for h in 0..heads {
            let base = r * heads * d + h * d;
            for i in 0..half {
                let ang = p as f64 * theta.powf(-(2.0 * i as f64) / d as f64);
                let (re, im) = (x[base + i] as f64, x[base + i + half] as f64);
                let (wr, wi) = (ang.cos(), ang.sin());
                y[base + i] = re * wr - im * wi;
                y[base + i + half] = re * wi + im * wr;
            }
        }
    }
    y
}

/// Inputs of an attention case as plain vectors (shapes as in attention.rs; positions ≥ 0 and unique
/// across fresh and base columns).
#[derive(Clone, Debug, Default)]
pub struct AttnCase {
    pub heads: usize,
    pub kv_heads: usize,
    pub d: usize,
    pub q: Vec<f32>,
    pub q_pos: Vec<i32>,
    pub k: Vec<f32>,
    pub v: Vec<f32>,
    pub kv_pos: Vec<i32>,
    pub base_k: Vec<f32>,
    pub base_v: Vec<f32>,
    pub base_rows: Vec<i32>,
    pub base_pos: Vec<i32>,
    pub causal: bool,
    pub probe_rows: Vec<i32>,
    pub probe_pos: Vec<i32>,
}

/// Dense attention over the whole position axis: K and V are laid out by sequence position (fresh rows and
/// the selected base rows), a boolean mask says which positions exist and are visible, and each
/// (query, head) does an explicit softmax over that dense row in f64. Returns (out (nq, H·d), probe
/// (n_rows, n_cols)) where probe = head-averaged probabilities at the probed positions (0 if absent).
pub fn attention(c: &AttnCase) -> (Vec<f64>, Vec<f64>) {
    let (hq, d) = (c.heads, c.d);
    let kc = c.kv_heads * d;
    let all_pos = c.kv_pos.iter().chain(&c.base_pos).chain(&c.q_pos).chain(&c.probe_pos);
    let npos = all_pos.map(|&p| p as usize + 1).max().unwrap_or(0);
    let mut kfull = vec![0.0f64; npos * kc];
    let mut vfull = vec![0.0f64; npos * kc];
    let mut present = vec![false; npos];
    let mut put = |p: usize, kr: &[f32], vr: &[f32]| {
        present[p] = true;
        for j in 0..kc {
            kfull[p * kc + j] = kr[j] as f64;
            vfull[p * kc + j] = vr[j] as f64;
        }
    };
    for (j, &p) in c.kv_pos.iter().enumerate() {
        put(p as usize, &c.k[j * kc..(j + 1) * kc], &c.v[j * kc..(j + 1) * kc]);
    }
    for (&r, &p) in c.base_rows.iter().zip(&c.base_pos) {
        let r = r as usize;
        put(p as usize, &c.base_k[r * kc..(r + 1) * kc], &c.base_v[r * kc..(r + 1) * kc]);
    }
    let nq = c.q_pos.len();
    let mut out = vec![0.0f64; nq * hq * d];
    let mut probs = vec![0.0f64; nq * npos]; // head-averaged, dense (nq, npos)
    for i in 0..nq {
        for h in 0..hq {
            let kvh = h * c.kv_heads / hq; // GQA: query head h reads kv head ⌊h·Hkv/H⌋
            let qv: Vec<f64> = (0..d).map(|e| c.q[i * hq * d + h * d + e] as f64).collect();
            let mask: Vec<bool> = (0..npos).map(|p| present[p] && (!c.causal || p as i32 <= c.q_pos[i])).collect();
            let scores: Vec<f64> = (0..npos)
                .map(|p| {
                    let dot: f64 = (0..d).map(|e| qv[e] * kfull[p * kc + kvh * d + e]).sum();
                    dot / (d as f64).sqrt()
                })
                .collect();
            if !mask.iter().any(|&m| m) {
                continue;
            }
            let m = (0..npos).filter(|&p| mask[p]).map(|p| scores[p]).fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = (0..npos).map(|p| if mask[p] { (scores[p] - m).exp() } else { 0.0 }).collect();
            let z: f64 = e.iter().sum();
            for p in 0..npos {
                let pr = e[p] / z;
                probs[i * npos + p] += pr / hq as f64;
                for j in 0..d {
                    out[i * hq * d + h * d + j] += pr * vfull[p * kc + kvh * d + j];
                }
            }
        }
    }
    let mut probe = Vec::with_capacity(c.probe_rows.len() * c.probe_pos.len());
    for &r in &c.probe_rows {
        for &p in &c.probe_pos {
            probe.push(probs[r as usize * npos + p as usize]);
        }
    }
    (out, probe)
}

/// Direct convolution with kernel = stride = p: img (C, H, W), w (O, C, p, p), b (O) → (np, O), patches in
/// raster order.
#[allow(clippy::too_many_arguments)]
pub fn patch_conv(
    img: &[f32],
    c: usize,
    h: usize,
    w: usize,
    wt: &[f32],
    b: Option<&[f32]>,
    o: usize,
    p: usize,
) -> Vec<f64> {
    let (gh, gw) = (h / p, w / p);
    let mut y = vec![0.0f64; gh * gw * o];
    for py in 0..gh {
        for px in 0..gw {
            for oc in 0..o {
                let mut s = b.map_or(0.0, |b| b[oc] as f64);
                for ch in 0..c {
                    for ky in 0..p {
                        for kx in 0..p {
                            let wv = wt[((oc * c + ch) * p + ky) * p + kx] as f64;
                            s += wv * img[(ch * h + py * p + ky) * w + px * p + kx] as f64;
                        }
                    }
                }
                y[(py * gw + px) * o + oc] = s;
            }
        }
    }
    y
}

/// Triangle-filter weights of output index `o` over every input index (no windowing), normalised to 1.
fn tri_weights(n_in: usize, n_out: usize, o: usize) -> Vec<f64> {
    let scale = n_in as f64 / n_out as f64;
    let fs = scale.max(1.0);
    let center = (o as f64 + 0.5) * scale;
    let w: Vec<f64> = (0..n_in).map(|i| (1.0 - ((i as f64 + 0.5 - center) / fs).abs()).max(0.0)).collect();
    let s: f64 = w.iter().sum();
    w.into_iter().map(|v| v / s).collect()
}

/// Antialiased bilinear resize as one non-separable 2-D weighted sum per output pixel, in f64, rounded
/// to nearest. It differs from Pillow's two-pass fixed-point result by at most 1 per channel.
pub fn resize(img: &[u8], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f64> {
    let mut y = vec![0.0f64; oh * ow * 3];
    let wy: Vec<Vec<f64>> = (0..oh).map(|o| tri_weights(h, oh, o)).collect();
    let wx: Vec<Vec<f64>> = (0..ow).map(|o| tri_weights(w, ow, o)).collect();
    for oy in 0..oh {
        for ox in 0..ow {
            for c in 0..3 {
                let mut s = 0.0;
                for iy in 0..h {
                    for ix in 0..w {
                        s += wy[oy][iy] * wx[ox][ix] * img[(iy * w + ix) * 3 + c] as f64;
                    }
                }
                y[(oy * ow + ox) * 3 + c] = s.round().clamp(0.0, 255.0);
            }
        }
    }
    y
}

/// TF's centre crop in f64: the sample point in = y1·(H−1) + y·(y2−y1)·(H−1)/(H−1), the bilinear value as
/// the weighted sum of the four neighbours, then trunc(clip(v, 0, 1)·255.5).
pub fn center_crop(img: &[u8], h: usize, w: usize, area: f64) -> Vec<f64> {
    let y1 = (1.0 - area.sqrt()) / 2.0;
    let y2 = 1.0 - y1;
    let coord = |i: usize, n: usize| -> f64 {
        if n > 1 {
            y1 * (n - 1) as f64 + i as f64 * (y2 - y1)
        } else {
            0.0
        }
    };
    let mut y = vec![0.0f64; h * w * 3];
    for oy in 0..h {
        let sy = coord(oy, h);
        let (t, ly) = (sy.floor() as usize, sy - sy.floor());
        let b = (t + 1).min(h - 1);
        for ox in 0..w {
            let sx = coord(ox, w);
            let (l, lx) = (sx.floor() as usize, sx - sx.floor());
            let r = (l + 1).min(w - 1);
            for c in 0..3 {
                let f = |yy: usize, xx: usize| img[(yy * w + xx) * 3 + c] as f64 / 255.0;
                let v = (1.0 - ly) * (1.0 - lx) * f(t, l)
                    + (1.0 - ly) * lx * f(t, r)
                    + ly * (1.0 - lx) * f(b, l)
                    + ly * lx * f(b, r);
                y[(oy * w + ox) * 3 + c] = (v.clamp(0.0, 1.0) * 255.5).trunc().min(255.0);
            }
        }
    }
    y
}

/// Top-k by repeated selection: k times, scan for the best remaining position (higher score wins, a NaN
/// loses to every number, equal scores go to the lower position). Returns the positions ascending.
#[allow(clippy::needless_range_loop)]
pub fn topk(scores: &[f32], k: usize) -> Vec<i32> {
    let mut taken = vec![false; scores.len()];
    let better = |a: usize, b: usize| -> bool {
        // is position a strictly better than position b?
        let (x, y) = (scores[a], scores[b]);
        match (x.is_nan(), y.is_nan()) {
            (true, true) => a < b,
            (true, false) => false,
            (false, true) => true,
            (false, false) => x > y || (x == y && a < b),
        }
    };
    let mut kept = Vec::with_capacity(k);
    for _ in 0..k {
        let mut best: Option<usize> = None;
        for i in 0..scores.len() {
            if !taken[i] && best.is_none_or(|b| better(i, b)) {
                best = Some(i);
            }
        }
        if let Some(b) = best {
            taken[b] = true;
            kept.push(b as i32);
        }
    }
    kept.sort();
    kept
}
