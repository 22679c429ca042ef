//! When each controller's next request is due. A robot controller asks once per actuation window, so its
//! requests come at a steady period. A thread that sleeps between requests pays a wake-up when one comes
//! (≈ 0.15 ms per sleeping thread on the H100 hosts, session 24: two of them, the IPC thread and the engine
//! thread, lay between a request and its serve). Knowing when the next request is due, such a thread sleeps until
//! just before it and polls through a short window around it (`PollWindow`): the wake-ups leave the request's path
//! for one core during the window (2 × `GUARD_MIN` at least: ≈ 1 % of a core at a 400 ms window). Where the
//! arrivals are irregular there is no window, and the thread sleeps as before.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use super::ClientKey;

/// Arrivals a client must have sent, at a steady period, before a window is forecast for it.
const MIN_SEEN: u32 = 4;
/// Periods outside this range get no window: back to back (the thread seldom sleeps then), or too slow for a
/// forecast to be worth a poll.
const MIN_PERIOD: Duration = Duration::from_millis(5);
const MAX_PERIOD: Duration = Duration::from_secs(5);
/// Half-width of a window: three mean deviations of the period, within these bounds.
const GUARD_MIN: Duration = Duration::from_millis(2);
const GUARD_MAX: Duration = Duration::from_millis(20);
/// A period is steady while its mean deviation stays below this fraction of it.
const STEADY: f64 = 0.125;
/// Weight of the newest interval in the running means.
const EMA: f64 = 0.25;
/// At most this many clients are tracked (the least recently heard-from one is dropped for a new one).
const MAX_CLIENTS: usize = 64;

/// Poll from `start` until `end` (then sleep again).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PollWindow {
    pub start: Instant,
    pub end: Instant,
}

#[derive(Debug, Clone, Copy)]
struct Track {
    last: Instant,
    /// Running means of the interval between two requests and of its absolute deviation (seconds).
    period: f64,
    dev: f64,
    seen: u32,
}

/// Per client, the period of its requests and when the next one is due.
#[derive(Debug, Default)]
pub struct ArrivalForecast {
    clients: HashMap<ClientKey, Track>,
}

impl ArrivalForecast {
    pub fn new() -> ArrivalForecast {
        ArrivalForecast::default()
    }

    /// A request of `client` arrived at `at`.
    pub fn observe(&mut self, client: ClientKey, at: Instant) {
        if !self.clients.contains_key(&client) && self.clients.len() >= MAX_CLIENTS {
            if let Some(oldest) = self.clients.iter().min_by_key(|(_, t)| t.last).map(|(k, _)| *k) {
                self.clients.remove(&oldest);
            }
        }
        let t = self.clients.entry(client).or_insert(Track { last: at, period: 0.0, dev: 0.0, seen: 0 });
        if t.seen > 0 {
            let dt = at.saturating_duration_since(t.last).as_secs_f64();
            if t.seen == 1 {
                t.period = dt;
            } else {
                t.dev += EMA * ((dt - t.period).abs() - t.dev);
                t.period += EMA * (dt - t.period);
            }
        }
        t.seen = t.seen.saturating_add(1);
        t.last = at;
    }

    /// Keeps only the clients `alive` says are still there.
    pub fn retain(&mut self, alive: impl Fn(ClientKey) -> bool) {
        self.clients.retain(|k, _| alive(*k));
    }

    /// The earliest window, among the clients with a steady period, that has not ended by `now`.
    pub fn window(&self, now: Instant) -> Option<PollWindow> {
        self.clients
            .values()
            .filter_map(|t| {
                let period = Duration::try_from_secs_f64(t.period).ok()?;
                let steady =
                    t.seen >= MIN_SEEN && (MIN_PERIOD..=MAX_PERIOD).contains(&period) && t.dev <= STEADY * t.period;
                if !steady {
                    return None;
                }
                let guard = Duration::try_from_secs_f64(3.0 * t.dev).ok()?.clamp(GUARD_MIN, GUARD_MAX);
                let due = t.last + period;
                let w = PollWindow { start: due.checked_sub(guard).unwrap_or(due), end: due + guard };
                (w.end > now).then_some(w)
            })
            .min_by_key(|w| w.start)
    }
}

/// What a thread that would sleep until the next request should do at `now`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Waiting {
    /// Poll: a request is due within the window.
    Poll,
    /// Sleep at most this long (then ask again): the next window starts then.
    SleepFor(Duration),
    /// Sleep until woken: no request is forecast.
    Sleep,
}

impl ArrivalForecast {
    /// `window` as a decision for a thread about to wait at `now`.
    pub fn waiting(&self, now: Instant) -> Waiting {
        match self.window(now) {
            Some(w) if w.start <= now => Waiting::Poll,
            Some(w) => Waiting::SleepFor(w.start - now),
            None => Waiting::Sleep,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    /// A controller at a steady 400 ms gets a window around its next request once it has sent `MIN_SEEN`; the
    /// window ends, and the thread sleeps again, when that request does not come.
    #[test]
    fn a_steady_controller_gets_a_window_around_its_next_request() {
        let t0 = Instant::now();
        let mut f = ArrivalForecast::new();
        for i in 0..MIN_SEEN as u64 - 1 {
            f.observe(7, t0 + ms(400 * i));
            assert_eq!(f.window(t0 + ms(400 * i)), None, "after {} requests", i + 1);
        }
        let last = t0 + ms(400 * (MIN_SEEN as u64 - 1));
        f.observe(7, last);
        let w = f.window(last).expect("a window");
        assert_eq!(w.start, last + ms(400) - GUARD_MIN);
        assert_eq!(w.end, last + ms(400) + GUARD_MIN);
        assert_eq!(f.waiting(last + ms(10)), Waiting::SleepFor(ms(388)));
        assert_eq!(f.waiting(last + ms(399)), Waiting::Poll);
        assert_eq!(f.waiting(last + ms(403)), Waiting::Sleep, "the window has passed");
        f.retain(|c| c != 7);
        assert_eq!(f.window(last), None, "a client gone has no window");
    }

    /// Irregular arrivals, or a period outside the forecast's range, give no window.
    #[test]
    fn irregular_or_back_to_back_requests_get_none() {
        let t0 = Instant::now();
        let mut irregular = ArrivalForecast::new();
        let mut at = t0;
        for (i, gap) in [400u64, 150, 700, 90, 500, 300, 800].into_iter().enumerate() {
            at += ms(gap);
            irregular.observe(1, at);
            assert!(i < 2 || irregular.window(at).is_none(), "request {i}");
        }
        let mut asap = ArrivalForecast::new();
        for i in 0..10 {
            asap.observe(2, t0 + ms(i));
        }
        assert_eq!(asap.window(t0 + ms(9)), None, "1 ms apart");
    }

    /// Two controllers: the earlier of their next windows; a jittery one widens its own window, up to `GUARD_MAX`.
    #[test]
    fn the_earliest_window_of_several_controllers_is_taken() {
        let t0 = Instant::now();
        let mut f = ArrivalForecast::new();
        for i in 0..6u64 {
            f.observe(1, t0 + ms(400 * i));
            f.observe(2, t0 + ms(200 + 400 * i + if i % 2 == 0 { 0 } else { 20 }));
            // ± 10 ms of jitter
        }
        let now = t0 + ms(2000) + ms(1);
        let w = f.window(now).expect("a window");
        // Controller 1 (last at 2000, due at 2400) comes before controller 2 (last at 2220, due ≈ 2630).
        assert_eq!(w.start, t0 + ms(2400) - GUARD_MIN);
        let after = t0 + ms(2403);
        let w2 = f.window(after).expect("controller 2's window");
        let half = (w2.end - w2.start) / 2;
        assert!(half > GUARD_MIN && half <= GUARD_MAX, "{half:?}");
    }

    /// The table of clients stays bounded; the least recently heard-from is dropped.
    #[test]
    fn at_most_max_clients_are_tracked() {
        let t0 = Instant::now();
        let mut f = ArrivalForecast::new();
        for c in 0..(MAX_CLIENTS as u128 + 10) {
            f.observe(c, t0 + ms(c as u64));
        }
        assert_eq!(f.clients.len(), MAX_CLIENTS);
        assert!(!f.clients.contains_key(&0) && f.clients.contains_key(&(MAX_CLIENTS as u128 + 9)));
    }
}
