//! Serves in progress on one device, as seen by its refresh worker (DESIGN §6: the refresh runs in the
//! actuation slack). A serve holds a `ServeGuard` from its embedding to its actions on the host; the refresh
//! worker calls `yield_to_serves` before each segment of its dense pass. A kernel cannot be preempted once
//! its blocks run on the SMs and stream priority only orders waiting blocks, so holding the next segment back
//! is what keeps a serve from queueing behind a whole dense pass.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The count of serves in progress (cheap to clone: one shared counter).
#[derive(Debug, Clone, Default)]
pub struct ServeActivity(Arc<AtomicUsize>);

/// Marks one serve in progress from creation to drop.
#[derive(Debug)]
pub struct ServeGuard(Arc<AtomicUsize>);

impl Drop for ServeGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl ServeActivity {
    pub fn new() -> ServeActivity {
        ServeActivity::default()
    }

    /// A serve starts; it ends when the guard is dropped.
    pub fn guard(&self) -> ServeGuard {
        self.0.fetch_add(1, Ordering::AcqRel);
        ServeGuard(Arc::clone(&self.0))
    }

    /// Serves in progress now.
    pub fn in_progress(&self) -> usize {
        self.0.load(Ordering::Acquire)
    }

    /// Blocks the calling thread while a serve is in progress, for at most `max` (a steady stream of serves
    /// delays a refresh but never starves it). Returns the time waited (0 when none was in progress).
    pub fn yield_to_serves(&self, max: Duration) -> Duration {
        let t = Instant::now();
        while self.in_progress() > 0 && t.elapsed() < max {
            std::thread::sleep(Duration::from_micros(100));
        }
        t.elapsed()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guards_count_serves_in_progress() {
        let a = ServeActivity::new();
        assert_eq!(a.in_progress(), 0);
        let g1 = a.guard();
        let g2 = a.clone().guard();
        assert_eq!(a.in_progress(), 2);
        drop(g1);
        assert_eq!(a.in_progress(), 1);
        drop(g2);
        assert_eq!(a.in_progress(), 0);
    }

    #[test]
    fn yield_returns_at_once_when_idle() {
        let a = ServeActivity::new();
        assert!(a.yield_to_serves(Duration::from_secs(5)) < Duration::from_secs(1));
    }

    #[test]
    fn yield_waits_for_the_serve_to_end() {
        let a = ServeActivity::new();
        let g = a.guard();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(60));
            drop(g);
        });
        let waited = a.yield_to_serves(Duration::from_secs(10));
        t.join().unwrap();
        assert!(waited >= Duration::from_millis(50), "returned after {waited:?} with a serve in progress");
        assert!(waited < Duration::from_secs(5), "kept waiting {waited:?} after the serve ended");
        assert_eq!(a.in_progress(), 0);
    }

    #[test]
    fn yield_gives_up_after_max() {
        let a = ServeActivity::new();
        let _g = a.guard(); // a serve that never ends
        let waited = a.yield_to_serves(Duration::from_millis(30));
        assert!(waited >= Duration::from_millis(30), "gave up early: {waited:?}");
        assert!(waited < Duration::from_secs(5), "did not give up: {waited:?}");
    }
}
