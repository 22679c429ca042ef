//! VLA-Pruner's pieces (../shared/reference/baselines.md §2): the temporally smoothed action prior and the
//! greedy max–min diversity filter (MMDP, as in DivPrune).
//!
//! Action prior: a history of the last `window` (3) action-attn vectors; guide = Σ wᵢ·histᵢ / Σ wᵢ. The
//! paper decays toward the past (newest weight 1, then γ, γ², γ = 0.8). The released code applies the
//! weights in the opposite order (newest 0.64); `PriorOrder::AsReleased` reproduces that.
//! Until the history is full the prior is not used (the released code serves those queries dense).

use std::collections::VecDeque;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PriorOrder {
    /// Newest entry weighted 1, older ones γ, γ², ...
    DecayTowardPast,
    /// The released code's order: newest γ^(n−1), oldest 1.
    AsReleased,
}

#[derive(Debug, Clone)]
pub struct ActionPrior {
    window: usize,
    gamma: f32,
    order: PriorOrder,
    hist: VecDeque<Vec<f32>>,
}

impl ActionPrior {
    pub fn new(window: usize, gamma: f32, order: PriorOrder) -> ActionPrior {
        ActionPrior { window: window.max(1), gamma, order, hist: VecDeque::new() }
    }

    /// The published settings: window 3, γ = 0.8, decay toward the past.
    pub fn published() -> ActionPrior {
        ActionPrior::new(3, 0.8, PriorOrder::DecayTowardPast)
    }

    pub fn push(&mut self, action_attn: Vec<f32>) {
        if self.hist.len() == self.window {
            self.hist.pop_front();
        }
        self.hist.push_back(action_attn);
    }

    pub fn is_full(&self) -> bool {
        self.hist.len() == self.window
    }

    pub fn clear(&mut self) {
        self.hist.clear();
    }

    /// The smoothed guide, or `None` until the history is full.
    pub fn guide(&self) -> Option<Vec<f32>> {
        if !self.is_full() {
            return None;
        }
        let n = self.hist.len();
        let len = self.hist[0].len();
        let mut out = vec![0.0f32; len];
        let mut wsum = 0.0f32;
        // age 0 = newest
        for (age, h) in self.hist.iter().rev().enumerate() {
            let w = match self.order {
                PriorOrder::DecayTowardPast => self.gamma.powi(age as i32),
                PriorOrder::AsReleased => self.gamma.powi((n - 1 - age) as i32),
            };
            wsum += w;
            for (o, v) in out.iter_mut().zip(h) {
                *o += w * v;
            }
        }
        out.iter_mut().for_each(|o| *o /= wsum);
        Some(out)
    }
}

/// Cosine distances 1 − cos(a, b) between the rows `rows` of `emb` (n × n, symmetric, 0 on the diagonal).
/// Norms once per row (f64); each dot product is `matmul::dot_f32`'s arithmetic (8 lane sums in f32, then their
/// sum and the tail in order), so the result is the same on every host. One thread, four rows b against row a at
/// a time (a's chunk loaded once for four products), with AVX where the host has it (no FMA: the same roundings):
/// the serve waits for this between the vision stage and the decoder's next launch. The rayon pool it used to
/// run on cost more than the work once its threads had slept through the robot's idle window (2-core host, 52
/// candidates × 4096: 0.53 ms back to back, 0.98 ms after 200 ms idle).
fn cos_distances(emb: &[f32], dim: usize, rows: &[usize]) -> Vec<Vec<f32>> {
    let row = |i: usize| &emb[i * dim..(i + 1) * dim];
    let norms: Vec<f64> =
        rows.iter().map(|&i| row(i).iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt()).collect();
    let n = rows.len();
    let mut d = vec![vec![0.0f32; n]; n];
    let mut put = |a: usize, b: usize, ab: f32| {
        let v = (1.0 - ab as f64 / (norms[a] * norms[b] + 1e-12)) as f32;
        d[a][b] = v;
        d[b][a] = v;
    };
    for a in 0..n {
        let x = row(rows[a]);
        let mut b = a + 1;
        while b + 4 <= n {
            let ys = [row(rows[b]), row(rows[b + 1]), row(rows[b + 2]), row(rows[b + 3])];
            let dots = dot4(x, ys);
            for (j, v) in dots.into_iter().enumerate() {
                put(a, b + j, v);
            }
            b += 4;
        }
        for (b, &rb) in rows.iter().enumerate().skip(b) {
            put(a, b, cleangate_kernels::matmul::dot_f32(x, row(rb)));
        }
    }
    d
}

/// `dot_f32(x, y)` for four y at once: the same lane sums, so the same bits.
fn dot4(x: &[f32], ys: [&[f32]; 4]) -> [f32; 4] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") && ys.iter().all(|y| y.len() == x.len()) {
        // SAFETY: the host has AVX (checked), and every y is as long as x (checked).
        return unsafe { dot4_avx(x, ys) };
    }
    ys.map(|y| cleangate_kernels::matmul::dot_f32(x, y))
}

/// Lane l of accumulator j holds Σ x[c + l]·y_j[c + l] over the 8-column chunks c in order (one multiply, one
/// add: no FMA), as `dot_f32`'s `acc[l]`; then its lanes are summed in order and the tail added, as there. x's
/// chunk is loaded once for the four products (2-core host, 52 × 4096: 0.22 ms against 0.23–0.43 for the pairs
/// one at a time; the plain loop does not keep four 8-lane sums in registers).
///
/// # Safety
/// The host must have AVX, and every `ys[j]` must hold `x.len()` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn dot4_avx(x: &[f32], ys: [&[f32]; 4]) -> [f32; 4] {
    use std::arch::x86_64::{_mm256_add_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_setzero_ps, _mm256_storeu_ps};
    let m = x.len() / 8 * 8;
    let z = _mm256_setzero_ps();
    let mut acc = [z; 4];
    let (px, py) = (x.as_ptr(), ys.map(|y| y.as_ptr()));
    for c in (0..m).step_by(8) {
        // SAFETY: c + 8 ≤ m ≤ len of x and of every y.
        unsafe {
            let xv = _mm256_loadu_ps(px.add(c));
            for j in 0..4 {
                acc[j] = _mm256_add_ps(acc[j], _mm256_mul_ps(xv, _mm256_loadu_ps(py[j].add(c))));
            }
        }
    }
    let mut out = [0.0f32; 4];
    for j in 0..4 {
        let mut lanes = [0.0f32; 8];
        // SAFETY: lanes holds 8 f32.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc[j]) };
        let mut s = lanes.iter().sum::<f32>();
        for (a, b) in x[m..].iter().zip(&ys[j][m..]) {
            s += a * b;
        }
        out[j] = s;
    }
    out
}

/// Greedy max–min diversity: from `candidates` (indices into `emb` rows), pick `k`.
/// First pick: the candidate whose nearest other candidate is farthest (argmax of the second-smallest
/// distance in its column, the smallest being itself); then repeatedly the candidate farthest from the
/// picked set (argmax of min distance). Ties go to the lower index. Returns the picks sorted ascending.
pub fn max_min_diversity(emb: &[f32], dim: usize, candidates: &[usize], k: usize) -> Vec<usize> {
    let n = candidates.len();
    if k >= n {
        let mut all = candidates.to_vec();
        all.sort_unstable();
        return all;
    }
    if k == 0 {
        return Vec::new();
    }
    let d = cos_distances(emb, dim, candidates);
    let better = |v: f32, best: f32, j: usize, bj: usize| v > best || (v == best && candidates[j] < candidates[bj]);
    // First pick.
    let mut first = 0;
    let mut first_v = f32::NEG_INFINITY;
    for j in 0..n {
        let nearest = (0..n).filter(|&i| i != j).map(|i| d[i][j]).fold(f32::INFINITY, f32::min);
        if better(nearest, first_v, j, first) {
            first = j;
            first_v = nearest;
        }
    }
    let mut picked = vec![first];
    let mut min_d: Vec<f32> = (0..n).map(|j| d[first][j]).collect();
    let mut taken = vec![false; n];
    taken[first] = true;
    while picked.len() < k {
        let mut best = usize::MAX;
        let mut best_v = f32::NEG_INFINITY;
        for j in 0..n {
            if !taken[j] && (best == usize::MAX || better(min_d[j], best_v, j, best)) {
                best = j;
                best_v = min_d[j];
            }
        }
        taken[best] = true;
        picked.push(best);
        for j in 0..n {
            min_d[j] = min_d[j].min(d[best][j]);
        }
    }
    let mut out: Vec<usize> = picked.into_iter().map(|i| candidates[i]).collect();
    out.sort_unstable();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prior_waits_for_a_full_history_and_weights_recent_more() {
        let mut p = ActionPrior::published();
        p.push(vec![1.0, 0.0]);
        p.push(vec![1.0, 0.0]);
        assert!(p.guide().is_none());
        p.push(vec![0.0, 1.0]); // newest
        let g = p.guide().unwrap();
        // weights newest 1, then 0.8, 0.64: [ (0.8+0.64)/2.44, 1/2.44 ]
        assert!((g[1] - 1.0 / 2.44).abs() < 1e-6 && (g[0] - 1.44 / 2.44).abs() < 1e-6);
        let mut r = ActionPrior::new(3, 0.8, PriorOrder::AsReleased);
        for v in [vec![1.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]] {
            r.push(v);
        }
        let g = r.guide().unwrap();
        assert!((g[1] - 0.64 / 2.44).abs() < 1e-6);
    }

    #[test]
    fn blocked_distances_equal_the_pairwise_formula() {
        // Every entry, from the blocked upper triangle (37 rows: a tail of 1 to 3 after the blocks of four; 300
        // columns: a tail after the 8-lane chunks), mirrored, against the formula for that pair alone.
        let (n, dim) = (37usize, 300usize);
        let emb: Vec<f32> = (0..(n + 3) * dim).map(|i| (((i * 2654435761) % 2003) as f32 / 1001.0) - 1.0).collect();
        let rows: Vec<usize> = (0..n).map(|i| (i * 7 + 2) % (n + 3)).collect();
        let d = cos_distances(&emb, dim, &rows);
        let row = |i: usize| &emb[i * dim..(i + 1) * dim];
        let norm = |i: usize| row(i).iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt();
        for a in 0..n {
            assert_eq!(d[a][a], 0.0);
            for b in 0..n {
                if a != b {
                    let (lo, hi) = (a.min(b), a.max(b));
                    let ab = cleangate_kernels::matmul::dot_f32(row(rows[lo]), row(rows[hi])) as f64;
                    let want = (1.0 - ab / (norm(rows[lo]) * norm(rows[hi]) + 1e-12)) as f32;
                    assert_eq!(d[a][b], want, "({a}, {b})");
                }
            }
        }
    }

    #[test]
    fn diversity_prefers_spread_out_rows() {
        // Rows 0,1,2 nearly identical, row 3 orthogonal, row 4 opposite-ish.
        let emb = [1.0, 0.0, 1.0, 0.01, 1.0, 0.02, 0.0, 1.0, -1.0, 0.1];
        let picks = max_min_diversity(&emb, 2, &[0, 1, 2, 3, 4], 3);
        assert!(picks.contains(&3) && picks.contains(&4));
        assert_eq!(picks.len(), 3);
        assert_eq!(max_min_diversity(&emb, 2, &[4, 2], 5), vec![2, 4]);
    }
}
