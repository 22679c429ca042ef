//! The token layout of one OFT forward (DESIGN §3, reference §3.1), for N prompt tokens after BOS:
//!
//! | positions            | content                               |
//! |----------------------|---------------------------------------|
//! | 0                    | BOS                                   |
//! | 1 .. 257             | primary-camera patches (raster)       |
//! | 257 .. 513           | wrist-camera patches                  |
//! | 513                  | proprio token                         |
//! | 514 .. 514+N         | prompt tokens (last one = "▁")        |
//! | 514+N .. 570+N       | action slots (zero input embeddings)  |
//! | 570+N = L−1          | `</s>`                                |
//!
//! The head reads the final-norm rows [513+N, 569+N): the last prompt token plus slots 0..54 (the
//! reference's deliberate off-by-one). Ranges are half-open.

use std::ops::Range;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenLayout {
    pub len: usize,                 // L = 571 + N (LIBERO)
    pub bos: usize,                 // 0
    pub views: Vec<Range<usize>>,   // [1..257, 257..513]
    pub proprio: usize,             // 513
    pub prompt: Range<usize>,       // 514..514+N
    pub action_slots: Range<usize>, // 514+N..570+N
    pub stop: usize,                // 570+N
    pub head_rows: Range<usize>,    // 513+N..569+N
}

impl TokenLayout {
    /// `patches` per view, `views` views, `prompt_tokens` = N, `action_slots` = chunk · action_dim.
    pub fn new(views: usize, patches: usize, prompt_tokens: usize, action_slots: usize) -> TokenLayout {
        let v: Vec<Range<usize>> = (0..views).map(|i| 1 + i * patches..1 + (i + 1) * patches).collect();
        let proprio = 1 + views * patches;
        let prompt = proprio + 1..proprio + 1 + prompt_tokens;
        let action_slots_r = prompt.end..prompt.end + action_slots;
        let stop = action_slots_r.end;
        let head_rows = prompt.end - 1..prompt.end - 1 + action_slots;
        TokenLayout { len: stop + 1, bos: 0, views: v, proprio, prompt, action_slots: action_slots_r, stop, head_rows }
    }

    /// The visual span V (all views' patches).
    pub fn visual(&self) -> Range<usize> {
        let start = self.views.first().map_or(1, |r| r.start);
        let end = self.views.last().map_or(1, |r| r.end);
        start..end
    }

    pub fn prompt_tokens(&self) -> usize {
        self.prompt.len()
    }

    /// A table for `inspect`.
    pub fn describe(&self) -> String {
        let mut s = String::new();
        let r = |r: &Range<usize>| format!("{}..{} ({})", r.start, r.end, r.len());
        s.push_str(&format!("  {:<22} {}\n", "BOS", self.bos));
        for (i, v) in self.views.iter().enumerate() {
            let name = if i == 0 {
                "primary patches".to_string()
            } else if i == 1 {
                "wrist patches".into()
            } else {
                format!("view {i} patches")
            };
            s.push_str(&format!("  {:<22} {}\n", name, r(v)));
        }
        s.push_str(&format!("  {:<22} {}\n", "proprio", self.proprio));
        s.push_str(&format!("  {:<22} {}\n", "prompt (N)", r(&self.prompt)));
        s.push_str(&format!("  {:<22} {}\n", "action slots", r(&self.action_slots)));
        s.push_str(&format!("  {:<22} {}\n", "</s>", self.stop));
        s.push_str(&format!("  {:<22} {}\n", "head rows", r(&self.head_rows)));
        s.push_str(&format!("  {:<22} {}\n", "L", self.len));
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libero_layout_matches_design() {
        let l = TokenLayout::new(2, 256, 34, 56);
        assert_eq!(l.views, vec![1..257, 257..513]);
        assert_eq!(l.proprio, 513);
        assert_eq!(l.prompt, 514..548);
        assert_eq!(l.action_slots, 548..604);
        assert_eq!(l.stop, 604);
        assert_eq!(l.len, 605);
        assert_eq!(l.head_rows, 547..603);
    }
}
