//! One candidate per item, chosen by timing the whole sequence the items run in: coordinate descent.
//!
//! Why: a GEMM of the vision stage shares the SMs with the other ViT branch, so timing its cuBLASLt candidates
//! alone (session 9, after an L2 flush) ranked them by the wrong cost, and those picks did not help inside the
//! graph. Here a candidate is kept only if the whole captured stage gets shorter. Used by
//! `OftPolicy::tune_vision_gemms` (service; `oft_serve_gpu --tune-vision`, `CLEANGATE_VISION_TUNE=1`) and by
//! `kernels/examples/vit_gemms.rs --tune` (the GEMM chains alone).
//!
//! The search: one item at a time, every candidate of that item with the others held at their current picks,
//! the fastest kept if it beats the current time by more than a margin (timing noise must not flip picks);
//! `passes` passes over the items.

/// What the search measured: per item and pass the sequence's time with each candidate, and the picks.
#[derive(Debug, Clone, PartialEq)]
pub struct TuneReport {
    /// With every item at candidate 0 (the heuristic's first pick).
    pub baseline_ms: f64,
    /// With `picks`, as last measured.
    pub tuned_ms: f64,
    pub picks: Vec<usize>,
    /// One row per (pass, item), pass-major: the time with each candidate of the item (the current pick's
    /// entry is the current time then).
    pub times_ms: Vec<Vec<f64>>,
}

/// Coordinate descent over items with `counts[i]` candidates each: `set(i, r)` makes candidate r item i's pick,
/// `measure()` times the sequence with the picks as set. Every item starts at candidate 0. A candidate replaces
/// the current pick only if its time is below `(1 − margin)` × the current time. Leaves every item set to its
/// pick; the first error of `set` or `measure` is returned as it is.
pub fn coordinate_descent<E>(
    counts: &[usize],
    margin: f64,
    passes: usize,
    set: &mut dyn FnMut(usize, usize) -> Result<(), E>,
    measure: &mut dyn FnMut() -> Result<f64, E>,
) -> Result<TuneReport, E> {
    for i in 0..counts.len() {
        set(i, 0)?;
    }
    let baseline = measure()?;
    let mut current = baseline;
    let mut picks = vec![0usize; counts.len()];
    let mut times = Vec::with_capacity(passes * counts.len());
    for _ in 0..passes {
        for (i, &count) in counts.iter().enumerate() {
            let mut row = Vec::with_capacity(count);
            for r in 0..count {
                if r == picks[i] {
                    row.push(current);
                    continue;
                }
                set(i, r)?;
                let t = measure()?;
                row.push(t);
                if t < current * (1.0 - margin) {
                    current = t;
                    picks[i] = r;
                }
            }
            set(i, picks[i])?;
            times.push(row);
        }
    }
    Ok(TuneReport { baseline_ms: baseline, tuned_ms: current, picks, times_ms: times })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::KernelError;

    /// A stage whose time is a sum of per-item costs per candidate, plus a fixed part.
    fn run(costs: &[Vec<f64>], margin: f64, noise: &dyn Fn(usize) -> f64) -> (TuneReport, Vec<usize>) {
        let counts: Vec<usize> = costs.iter().map(|c| c.len()).collect();
        let state = std::cell::RefCell::new(vec![usize::MAX; costs.len()]);
        let calls = std::cell::Cell::new(0usize);
        let report = coordinate_descent::<KernelError>(
            &counts,
            margin,
            1,
            &mut |i, r| {
                assert!(r < counts[i], "candidate {r} of item {i} out of range");
                state.borrow_mut()[i] = r;
                Ok(())
            },
            &mut || {
                let s = state.borrow();
                assert!(s.iter().all(|&r| r != usize::MAX), "measured before every item was set");
                calls.set(calls.get() + 1);
                Ok(1.0 + s.iter().enumerate().map(|(i, &r)| costs[i][r]).sum::<f64>() + noise(calls.get()))
            },
        )
        .unwrap();
        let left = state.borrow().clone();
        (report, left)
    }

    #[test]
    fn it_finds_the_fastest_candidate_of_each_independent_item() {
        let costs = vec![vec![0.3, 0.1, 0.2], vec![0.2, 0.25], vec![0.5]];
        let (r, left) = run(&costs, 0.005, &|_| 0.0);
        assert_eq!(r.picks, vec![1, 0, 0]);
        assert_eq!(left, r.picks, "every item is left at its pick");
        assert!((r.baseline_ms - 2.0).abs() < 1e-12);
        assert!((r.tuned_ms - 1.8).abs() < 1e-12);
        // One measurement per candidate that is not the current pick, plus the baseline.
        assert_eq!(r.times_ms.iter().map(|t| t.len()).collect::<Vec<_>>(), vec![3, 2, 1]);
        assert!((r.times_ms[0][1] - 1.8).abs() < 1e-12);
    }

    #[test]
    fn gains_inside_the_margin_do_not_change_a_pick() {
        // Candidate 1 is 0.2 % faster: below the 0.5 % margin, so noise of that size never flips a pick.
        let costs = vec![vec![0.0, -0.004], vec![0.0, 0.0]];
        let (r, _) = run(&costs, 0.005, &|_| 0.0);
        assert_eq!(r.picks, vec![0, 0]);
        assert_eq!(r.tuned_ms, r.baseline_ms);
        let (r, _) = run(&costs, 0.0, &|_| 0.0);
        assert_eq!(r.picks, vec![1, 0], "with no margin the faster candidate is kept");
    }

    #[test]
    fn a_failing_step_is_returned() {
        let e = coordinate_descent(
            &[2],
            0.0,
            1,
            &mut |_, r| {
                if r == 1 {
                    Err(KernelError::Invalid { op: "tune", what: "candidate refused".into() })
                } else {
                    Ok(())
                }
            },
            &mut || Ok(1.0),
        );
        assert!(matches!(e, Err(KernelError::Invalid { op: "tune", .. })));
    }
}
