//! The priorities of the backend's three streams (DESIGN §6: serve above refresh), and which branch of a
//! forked serve graph runs first (`CLEANGATE_BRANCH_PRIORITY`).
//!
//! The embedding graph forks SigLIP onto the `side` stream and keeps DINOv2 on the serve stream; the two chains
//! (≈ 180 and ≈ 160 short kernels) share the SMs. At equal priority the block scheduler interleaves them, so
//! the longer chain finishes late. With one branch a level above the other, its waiting blocks go first and
//! the other branch fills the SMs it leaves. A captured kernel node copies its stream's priority, and a graph
//! instantiated with `CUDA_GRAPH_INSTANTIATE_FLAG_USE_NODE_PRIORITY` runs each node at that priority instead of
//! the launch stream's (`StreamPriorities::node_priority`). The refresh stream stays at the least priority
//! whatever the choice.

use crate::error::{KernelError, Result};

/// Which branch of a forked serve graph gets the higher priority. Default `Side` since session 12: on an H200
/// (two processes each, 20 ms apart) the vision stage took 2.973 / 2.968 ms with it against 3.012 / 3.031 at
/// equal priority, serve p50 15.40 / 15.42 against 15.45 / 15.49 (benches/RESULTS.md; predicted −0.2 to −0.4
/// ms: the chains overlap less than that bet assumed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BranchPriority {
    /// Both branches at the serve priority (the graph runs at its launch stream's priority).
    Equal,
    /// The side branch (SigLIP in the embedding graph) one level above the serve stream's.
    #[default]
    Side,
    /// The serve stream's branch (DINOv2) one level above the side stream's.
    Main,
}

impl BranchPriority {
    /// `CLEANGATE_BRANCH_PRIORITY`: `equal`, `side` (or unset) or `main`.
    pub fn from_env() -> Result<BranchPriority> {
        match std::env::var("CLEANGATE_BRANCH_PRIORITY") {
            Err(_) => Ok(BranchPriority::default()),
            Ok(v) => BranchPriority::parse(&v),
        }
    }

    pub fn parse(v: &str) -> Result<BranchPriority> {
        match v.trim() {
            "equal" => Ok(BranchPriority::Equal),
            "" | "side" => Ok(BranchPriority::Side),
            "main" => Ok(BranchPriority::Main),
            other => Err(KernelError::Invalid {
                op: "stream priorities",
                what: format!("CLEANGATE_BRANCH_PRIORITY must be equal, side or main (got {other:?})"),
            }),
        }
    }
}

/// Stream priorities (CUDA's convention: numerically lower runs first).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamPriorities {
    pub serve: i32,
    pub side: i32,
    pub refresh: i32,
    /// Whether forked serve graphs must be instantiated with per-node priorities (the branches differ).
    pub node_priority: bool,
}

impl StreamPriorities {
    /// The priorities for `mode` within `range` = `cuCtxGetStreamPriorityRange`'s (least, greatest), (0, −5) on
    /// an H100. The lower branch takes the level below the greatest, and only when that level is still above
    /// the refresh stream's (at least three levels); otherwise every serve stream gets the greatest.
    pub fn new(range: (i32, i32), mode: BranchPriority) -> StreamPriorities {
        let (least, greatest) = range;
        let second = greatest + 1;
        let (serve, side) = match mode {
            BranchPriority::Side if second < least => (second, greatest),
            BranchPriority::Main if second < least => (greatest, second),
            _ => (greatest, greatest),
        };
        StreamPriorities { serve, side, refresh: least, node_priority: serve != side }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refresh_stays_least_and_below_every_serve_stream() {
        for mode in [BranchPriority::Equal, BranchPriority::Side, BranchPriority::Main] {
            let p = StreamPriorities::new((0, -5), mode);
            assert_eq!(p.refresh, 0);
            assert!(p.serve < p.refresh && p.side < p.refresh, "{mode:?}: {p:?}");
        }
    }

    #[test]
    fn the_chosen_branch_runs_one_level_above_the_other() {
        let side = StreamPriorities::new((0, -5), BranchPriority::Side);
        assert_eq!((side.serve, side.side, side.node_priority), (-4, -5, true));
        let main = StreamPriorities::new((0, -5), BranchPriority::Main);
        assert_eq!((main.serve, main.side, main.node_priority), (-5, -4, true));
        let equal = StreamPriorities::new((0, -5), BranchPriority::Equal);
        assert_eq!((equal.serve, equal.side, equal.node_priority), (-5, -5, false));
    }

    #[test]
    fn two_levels_leave_both_branches_at_the_greatest() {
        // A second level would be the refresh stream's own: the serve work must stay above it.
        let p = StreamPriorities::new((0, -1), BranchPriority::Side);
        assert_eq!((p.serve, p.side, p.refresh, p.node_priority), (-1, -1, 0, false));
        let flat = StreamPriorities::new((0, 0), BranchPriority::Main);
        assert_eq!((flat.serve, flat.side, flat.node_priority), (0, 0, false));
    }

    #[test]
    fn parse_names_the_accepted_values() {
        assert_eq!(BranchPriority::parse("side").unwrap(), BranchPriority::Side);
        assert_eq!(BranchPriority::parse(" main ").unwrap(), BranchPriority::Main);
        assert_eq!(BranchPriority::parse("").unwrap(), BranchPriority::default());
        assert_eq!(BranchPriority::parse("equal").unwrap(), BranchPriority::Equal);
        let e = BranchPriority::parse("siglip").unwrap_err().to_string();
        assert!(e.contains("equal, side or main"), "{e}");
    }
}
