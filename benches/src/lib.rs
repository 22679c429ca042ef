//! Helpers the benchmark binaries share: percentiles of wall-clock samples, the stage report line, and the
//! deterministic test view.

use std::time::Duration;

/// The `p` quantile (0..=1, nearest rank) of `samples` in ms; NaN when there are none.
pub fn pct_ms(samples: &[Duration], p: f64) -> f64 {
    let mut v = samples.to_vec();
    v.sort();
    if v.is_empty() {
        return f64::NAN;
    }
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i.min(v.len() - 1)].as_secs_f64() * 1e3
}

/// Prints `  name p50 … p95 … p99 … max …` (ms) and returns p50.
pub fn report(name: &str, v: &[Duration]) -> f64 {
    let p50 = pct_ms(v, 0.5);
    println!(
        "  {name:<11} p50 {:>9.3} ms  p95 {:>9.3} ms  p99 {:>9.3} ms  max {:>9.3} ms",
        p50,
        pct_ms(v, 0.95),
        pct_ms(v, 0.99),
        pct_ms(v, 1.0)
    );
    p50
}

/// A deterministic textured view (gradient + checker) of h × w, RGB u8.
pub fn view(h: usize, w: usize, seed: u8) -> Vec<u8> {
    let mut d = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            let c = if (x / 7 + y / 7) % 2 == 0 { 40 } else { 0 };
            d.push((x * 255 / w) as u8 ^ seed);
            // Wraps past 255 (the texture the benchmarks have always used; release builds wrapped silently).
            d.push(((y * 255 / h) as u8).wrapping_add(c));
            d.push(((x + y) % 256) as u8);
        }
    }
    d
}
