//! The actuation-slack refresh on the CPU (DESIGN §6): a dedicated worker thread runs, after each sparse
//! serve, one dense decoder pass over that serve's embeddings E_t and writes the session's **shadow**
//! products (clean gate signals, and under reuse the KV base); the action output is discarded. At the
//! next request (the chunk boundary) the engine thread swaps them in.
//!
//! Rules (each is a test): the worker never writes active products (it only fills the shadow slot); a
//! serve never reads the shadow; only the engine thread swaps, between serves. Products are built whole
//! and stored under the slot's lock in one step, so a half-written shadow is never visible; every product
//! carries the chunk version it came from, and responses report it.
//! A newer refresh request for the same session supersedes an older one that has not started (the
//! worker skips it); a reset bumps the session's generation and the worker drops results of the old one.
//! On CUDA the same roles are a refresh stream and events (the CUDA issue).

use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;

use crate::model::kv_base::KvBase;
use crate::model::policy::{Embeddings, OftPolicy};
use crate::skip::serve::{refresh_products, Products};
use crate::skip::SkipConfig;

/// What a serve does when the previous chunk's refresh has not finished (`--late-refresh`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LateRefresh {
    /// Serve with the current active products and count a late refresh (default).
    Stale,
    /// Wait for the refresh; the wait counts in serve latency.
    Wait,
}

impl std::str::FromStr for LateRefresh {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "stale" => Ok(LateRefresh::Stale),
            "wait" => Ok(LateRefresh::Wait),
            o => Err(format!("unknown late-refresh policy `{o}`: use stale or wait")),
        }
    }
}

#[derive(Default)]
struct ShadowState {
    generation: u64,
    /// The newest version asked for in this generation.
    requested: Option<u64>,
    /// The newest finished products of this generation, not yet swapped in.
    done: Option<Products>,
    /// The newest version finished in this generation (swapped in or not).
    completed: Option<u64>,
}

/// One session's shadow: written by the worker, taken by the engine thread at the chunk boundary.
#[derive(Default)]
pub struct ShadowSlot {
    state: Mutex<ShadowState>,
    finished: Condvar,
}

fn lock(m: &Mutex<ShadowState>) -> MutexGuard<'_, ShadowState> {
    // A poisoned lock only means a worker panicked mid-store; the state itself is plain data.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl ShadowSlot {
    /// Starts a new generation (episode reset): pending and finished refreshes of the old one are dropped.
    pub fn reset(&self) -> u64 {
        let mut s = lock(&self.state);
        s.generation += 1;
        s.requested = None;
        s.done = None;
        s.completed = None;
        s.generation
    }

    fn request(&self, version: u64) -> u64 {
        let mut s = lock(&self.state);
        s.requested = Some(version);
        s.generation
    }

    /// Whether refresh `version` (or a newer one) has finished.
    pub fn is_finished(&self, version: u64) -> bool {
        lock(&self.state).completed.is_some_and(|c| c >= version)
    }

    /// Waits up to `timeout` for refresh `version`; returns whether it finished.
    pub fn wait_finished(&self, version: u64, timeout: Duration) -> bool {
        let s = lock(&self.state);
        let (s, _) = self
            .finished
            .wait_timeout_while(s, timeout, |s| s.completed.is_none_or(|c| c < version))
            .unwrap_or_else(|p| p.into_inner());
        s.completed.is_some_and(|c| c >= version)
    }

    /// Takes the finished products, if any (engine thread, at the chunk boundary).
    pub fn take(&self) -> Option<Products> {
        lock(&self.state).done.take()
    }
}

/// Refresh latency and deadline accounting (DESIGN §7), shared with the server's metrics.
pub struct RefreshStats {
    /// served(t) → refreshed(t), µs.
    pub latency: Histogram<u64>,
    /// Time serves waited for a refresh (`--late-refresh wait`), µs.
    pub swap_wait: Histogram<u64>,
    pub finished: u64,
    /// Refreshes longer than the request's actuation window W.
    pub overruns: u64,
    /// Serves that found the previous chunk's refresh unfinished.
    pub late: u64,
    /// Jobs skipped because a newer one for the same session was queued, or the session was reset.
    pub superseded: u64,
    pub failed: u64,
    /// KV bases the engine thread retired at a chunk boundary and the worker released (`RefreshWorker::retire`).
    pub retired: u64,
}

impl Default for RefreshStats {
    fn default() -> Self {
        let h = cleangate_client::latency::latency_histogram;
        RefreshStats {
            latency: h(),
            swap_wait: h(),
            finished: 0,
            overruns: 0,
            late: 0,
            superseded: 0,
            failed: 0,
            retired: 0,
        }
    }
}

/// What the engine thread sends the worker.
enum Msg {
    Refresh(Job),
    /// A KV base no session holds any more, to free here rather than on the serve path.
    Retire(KvBase),
}

struct Job {
    slot: Arc<ShadowSlot>,
    generation: u64,
    version: u64,
    emb: Embeddings,
    policy: Arc<OftPolicy>,
    served_at: Instant,
    window: Duration,
}

/// Test and benchmark knob: an extra delay before each refresh stores its result: `delay` plus a
/// uniform [0, jitter] (deterministic sequence). Used to stress the swap protocol under random timing and
/// to make a refresh late on purpose. Zero in production.
#[derive(Debug, Clone, Copy, Default)]
pub struct RefreshOptions {
    pub delay: Duration,
    pub jitter: Duration,
}

pub struct RefreshWorker {
    jobs: Option<Sender<Msg>>,
    stats: Arc<Mutex<RefreshStats>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RefreshWorker {
    pub fn spawn(cfg: SkipConfig, opts: RefreshOptions) -> std::io::Result<RefreshWorker> {
        let (tx, rx) = channel::<Msg>();
        let stats = Arc::new(Mutex::new(RefreshStats::default()));
        let st = Arc::clone(&stats);
        let thread = std::thread::Builder::new()
            .name("cleangate-refresh".into())
            .spawn(move || worker_loop(rx, cfg, opts, &st))?;
        Ok(RefreshWorker { jobs: Some(tx), stats, thread: Some(thread) })
    }

    pub fn stats(&self) -> Arc<Mutex<RefreshStats>> {
        Arc::clone(&self.stats)
    }

    /// Queues the refresh of chunk `version` of the session owning `slot`. Returns false if the worker is gone.
    pub fn enqueue(
        &self,
        slot: &Arc<ShadowSlot>,
        version: u64,
        emb: Embeddings,
        policy: Arc<OftPolicy>,
        window: Duration,
    ) -> bool {
        let generation = slot.request(version);
        let job = Job { slot: Arc::clone(slot), generation, version, emb, policy, served_at: Instant::now(), window };
        self.jobs.as_ref().is_some_and(|j| j.send(Msg::Refresh(job)).is_ok())
    }

    /// Hands the worker a KV base the engine thread no longer needs, to free there: on CUDA a base is
    /// 2 × layers device buffers (64 on OFT-7B), each freed with its own driver call, and at a chunk boundary
    /// that host time would delay the serve's first launch. Any GPU work that read the base was ordered
    /// before its release on its stream already, as when the engine thread dropped it. With the worker gone
    /// the base is dropped here.
    pub fn retire(&self, base: KvBase) {
        if let Some(j) = &self.jobs {
            // A worker that has gone hands the base back in the error, which drops it here.
            let _ = j.send(Msg::Retire(base));
        }
    }

    pub fn count_late(&self) {
        self.stats.lock().unwrap_or_else(|p| p.into_inner()).late += 1;
    }

    pub fn record_wait(&self, waited: Duration) {
        let us = waited.as_micros().clamp(1, u64::MAX as u128) as u64;
        self.stats.lock().unwrap_or_else(|p| p.into_inner()).swap_wait.saturating_record(us);
    }
}

impl Drop for RefreshWorker {
    fn drop(&mut self) {
        self.jobs.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// splitmix64: the jitter's deterministic random sequence.
fn next(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn worker_loop(rx: Receiver<Msg>, cfg: SkipConfig, opts: RefreshOptions, stats: &Mutex<RefreshStats>) {
    let mut rng = 0x5eed_u64;
    let bump = |f: &dyn Fn(&mut RefreshStats)| f(&mut stats.lock().unwrap_or_else(|p| p.into_inner()));
    while let Ok(msg) = rx.recv() {
        let job = match msg {
            Msg::Refresh(job) => job,
            Msg::Retire(base) => {
                drop(base);
                bump(&|s| s.retired += 1);
                continue;
            }
        };
        let current = {
            let s = lock(&job.slot.state);
            s.generation == job.generation && s.requested == Some(job.version)
        };
        if !current {
            bump(&|s| s.superseded += 1);
            continue;
        }
        let result = refresh_products(&job.policy, &cfg, &job.emb, job.version, cleangate_kernels::StreamRole::Refresh);
        drop(job.emb); // the action output and E_t are not needed any more
        if !opts.jitter.is_zero() || !opts.delay.is_zero() {
            let j = next(&mut rng) % (opts.jitter.as_micros() as u64 + 1);
            std::thread::sleep(opts.delay + Duration::from_micros(j));
        }
        match result {
            Ok(products) => {
                let latency = job.served_at.elapsed();
                let (stored, replaced) = {
                    let mut s = lock(&job.slot.state);
                    if s.generation == job.generation && s.completed.is_none_or(|c| c < job.version) {
                        let replaced = s.done.replace(products); // whole products, stored in one step
                        s.completed = Some(job.version);
                        (true, replaced)
                    } else {
                        (false, Some(products))
                    }
                };
                // Products never swapped in (or not stored) are freed here, outside the slot's lock, which
                // the engine thread takes at the chunk boundary.
                drop(replaced);
                job.slot.finished.notify_all();
                let us = latency.as_micros().clamp(1, u64::MAX as u128) as u64;
                bump(&|s| {
                    if stored {
                        s.finished += 1;
                        s.latency.saturating_record(us);
                        if latency > job.window {
                            s.overruns += 1;
                        }
                    } else {
                        s.superseded += 1;
                    }
                });
            }
            Err(e) => {
                eprintln!("cleangate: refresh of chunk {} failed: {e}", job.version);
                bump(&|s| s.failed += 1);
            }
        }
    }
}
