//! Host timestamps of the steps before the embedding graph's launch (`CLEANGATE_UPLOAD_TRACE=1`, a diagnostic of
//! session 24): the upload stage measured 0.14–0.35 ms of GPU time on the H100 for ≈ 0.3 MB of views, and this says
//! which host step the serve stream waits for. Off: one relaxed load per step.

use std::sync::OnceLock;
use std::time::{Duration, Instant};

use parking_lot::Mutex;

fn on() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| cleangate_kernels::env_switch::env_switch("CLEANGATE_UPLOAD_TRACE", false))
}

struct Trace {
    open: Option<(Instant, Vec<(&'static str, Instant)>)>,
    /// Per step name: the time since the step before, one sample a serve.
    steps: Vec<(&'static str, Vec<Duration>)>,
}

static TRACE: Mutex<Trace> = Mutex::new(Trace { open: None, steps: Vec::new() });

/// A serve starts (its stage clock's first boundary).
pub fn begin() {
    if on() {
        TRACE.lock().open = Some((Instant::now(), Vec::new()));
    }
}

/// The step `name` is done.
pub fn mark(name: &'static str) {
    if on() {
        if let Some((_, v)) = TRACE.lock().open.as_mut() {
            v.push((name, Instant::now()));
        }
    }
}

/// The upload stage ends: the steps' durations are added to the samples.
pub fn end() {
    if !on() {
        return;
    }
    let mut t = TRACE.lock();
    let Some((start, marks)) = t.open.take() else { return };
    let mut prev = start;
    for (name, at) in marks {
        let d = at - prev;
        prev = at;
        match t.steps.iter_mut().find(|(n, _)| *n == name) {
            Some((_, v)) => v.push(d),
            None => t.steps.push((name, vec![d])),
        }
    }
}

/// One line: each step's median host time in µs (empty when the trace is off or saw nothing); clears the samples.
pub fn report() -> String {
    let mut t = TRACE.lock();
    let line = (t.steps.iter_mut())
        .map(|(n, v)| {
            v.sort();
            format!("{n} {:.1}", v[v.len() / 2].as_secs_f64() * 1e6)
        })
        .collect::<Vec<_>>()
        .join(", ");
    t.steps.clear();
    line
}
