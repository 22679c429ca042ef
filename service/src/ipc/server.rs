//! The server loop (the IPC thread). Each turn: receive everything waiting (answering Health, invalid and
//! unservable requests at once, queueing valid Infer requests), collect the engine thread's finished
//! serve and respond, hand the oldest queued request to the engine thread, do the housekeeping
//! (dead-node cleanup, session reclaim, the status line), then sleep in the WaitSet (event mode; clients
//! and the engine thread wake it) or spin. On stop: queued and newly arriving requests are answered
//! `ShuttingDown`; the serve in progress finishes and is answered. Dropping the ports and node removes
//! the shared memory.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cleangate_schema::{
    monotonic_ns, request_wake_name, validate, Field, HealthState, RequestKind, ServerTimings, Status,
};
use iceoryx2::prelude::*;

use super::ports::{Active, ServerPorts};
use super::respond::{self, Common};
use super::{IpcError, WaitMode};
use crate::engine::arrival::{ArrivalForecast, Waiting};
use crate::engine::{Engine, EngineWorker, PayloadRef};
use crate::metrics::Metrics;

#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub service_name: String,
    pub wait: WaitMode,
    /// The periodic status line; None = quiet.
    pub status_interval: Option<Duration>,
    /// How often dead nodes are reaped and sessions of departed clients dropped.
    pub cleanup_interval: Duration,
    /// Longest WaitSet sleep (bounds the reaction to Ctrl-C and the housekeeping).
    pub poll_interval: Duration,
    /// Queued Infer requests beyond this are answered `Overloaded`.
    pub max_queue: usize,
}

impl ServerConfig {
    pub fn new(service_name: &str, wait: WaitMode) -> ServerConfig {
        ServerConfig {
            service_name: service_name.to_string(),
            wait,
            status_interval: Some(Duration::from_secs(10)),
            cleanup_interval: Duration::from_millis(500),
            poll_interval: Duration::from_millis(100),
            max_queue: 16,
        }
    }
}

/// Counters of one run.
#[derive(Debug, Default, Clone)]
pub struct ServerReport {
    pub received: u64,
    pub served: u64,
    pub rejected: u64,
    /// Queued requests whose client left before the serve (not served, nobody to answer).
    pub dropped_disconnected: u64,
    pub reclaimed_sessions: u64,
    pub dead_nodes_cleaned: u64,
}

struct Queued {
    active: Active,
}

/// The request the engine thread is serving; its sample stays alive here until the result is back.
struct InFlight {
    active: Active,
    start: Instant,
    start_ns: u64,
    queue_us: u32,
}

struct Loop<'a> {
    cfg: &'a ServerConfig,
    ports: &'a ServerPorts,
    worker: &'a EngineWorker,
    metrics: &'a mut Metrics,
    queue: VecDeque<Queued>,
    in_flight: Option<InFlight>,
    report: ServerReport,
    shutting_down: bool,
    /// When each controller's next request is due (event mode polls through that window).
    forecast: ArrivalForecast,
}

/// Runs the server until `stop` is set. The model may still be loading: Health and `NotReady` are
/// answered meanwhile.
pub fn run(
    cfg: &ServerConfig,
    engine: Engine,
    metrics: &mut Metrics,
    stop: &AtomicBool,
) -> Result<ServerReport, IpcError> {
    let ports = ServerPorts::create(&cfg.service_name, cfg.wait)?;
    let worker = EngineWorker::spawn(engine, request_wake_name(&cfg.service_name), cfg.wait == WaitMode::Spin)
        .map_err(|e| IpcError::Ipc { op: "engine thread", detail: e.to_string() })?;
    let waitset = match cfg.wait {
        WaitMode::Spin => None,
        WaitMode::Event => Some(
            WaitSetBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(|e| IpcError::Ipc { op: "waitset", detail: format!("{e:?}") })?,
        ),
    };
    let _guard = match (&waitset, &ports.request_listener) {
        (Some(ws), Some(l)) => Some(
            ws.attach_notification(l).map_err(|e| IpcError::Ipc { op: "waitset attach", detail: format!("{e:?}") })?,
        ),
        _ => None,
    };
    eprintln!(
        "cleangate: serving `{}` ({} wait)",
        cfg.service_name,
        if cfg.wait == WaitMode::Event { "event" } else { "spin" }
    );
    let mut lp = Loop {
        cfg,
        ports: &ports,
        worker: &worker,
        metrics,
        queue: VecDeque::new(),
        in_flight: None,
        report: ServerReport::default(),
        shutting_down: false,
        forecast: ArrivalForecast::new(),
    };
    let mut last_cleanup = Instant::now();
    let mut last_status = Instant::now();

    while !stop.load(Ordering::Relaxed) {
        let received = lp.receive_all();
        let finished = lp.collect_done();
        let dispatched = lp.dispatch_next();
        if last_cleanup.elapsed() >= cfg.cleanup_interval {
            lp.housekeeping();
            last_cleanup = Instant::now();
        }
        if let Some(every) = cfg.status_interval {
            if last_status.elapsed() >= every {
                let state = lp.common().health.name();
                let line = lp.metrics.status_line(worker.sessions(), ports.clients(), state);
                eprintln!("{line}");
                last_status = Instant::now();
            }
        }
        if received || finished || dispatched {
            continue;
        }
        match (&waitset, &ports.request_listener) {
            // A serve in flight on a GPU: its result comes within milliseconds while the serving thread mostly waits
            // on the device, so the IPC thread polls for it instead of sleeping, which saves waking a sleeping thread
            // (≈ 0.15 ms on the H100 hosts, session 24) before every response. The engine thread's notification of
            // that result stays pending in the listener, which the next wait below drains.
            (Some(_), Some(_)) if lp.in_flight.is_some() && lp.serves_on_gpu() => std::thread::yield_now(),
            (Some(ws), Some(l)) => {
                // Between requests: sleep, except through the window in which a controller's next request is
                // due (`engine::arrival`), where the thread polls too, so that request is taken without a wake-up.
                // Not while a serve runs on the CPU: there a polling thread takes a core from the serve (the tiny
                // policy's demo on a 2-core machine: serve p50 69 → 110 ms when it did).
                let waiting = match lp.in_flight {
                    Some(_) => Waiting::Sleep,
                    None => lp.forecast.waiting(Instant::now()),
                };
                let timeout = match waiting {
                    Waiting::Poll => {
                        std::thread::yield_now();
                        continue;
                    }
                    Waiting::SleepFor(d) => d.min(cfg.poll_interval),
                    Waiting::Sleep => cfg.poll_interval,
                };
                // Level-triggered: drain the listener or the WaitSet returns at once, forever.
                let _ = ws.wait_and_process_once_with_timeout(
                    |_| {
                        let _ = l.try_wait(|_| {});
                        CallbackProgression::Continue
                    },
                    timeout,
                );
            }
            _ => std::hint::spin_loop(),
        }
    }

    // Shutdown: nothing new is served; everything queued or arriving now gets `ShuttingDown`.
    lp.shutting_down = true;
    while let Some(q) = lp.queue.pop_front() {
        lp.reject(&q.active, Status::ShuttingDown, Field::None, "the service is shutting down");
    }
    lp.receive_all();
    while lp.in_flight.is_some() {
        if !lp.collect_done() {
            std::thread::sleep(Duration::from_millis(1));
        }
        lp.receive_all();
    }
    let report = ServerReport { reclaimed_sessions: worker.reclaimed() as u64, ..lp.report.clone() };
    drop(lp);
    drop(worker); // joins the engine thread before any request it might read is released
    eprintln!(
        "cleangate: stopped `{}` ({} received, {} served, {} rejected)",
        cfg.service_name, report.received, report.served, report.rejected
    );
    Ok(report)
}

fn us(d: Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

impl Loop<'_> {
    /// Whether the loaded policy serves on a GPU (its serves leave the host's cores mostly idle).
    fn serves_on_gpu(&self) -> bool {
        self.worker.slot().policy().is_some_and(|p| p.device().is_cuda())
    }

    fn common(&self) -> Common {
        let slot = self.worker.slot();
        Common {
            health: if self.shutting_down { HealthState::ShuttingDown } else { slot.state() },
            sessions: self.worker.sessions() as u32,
            clients: self.ports.clients() as u32,
            load_permille: slot.permille(),
            pending: (self.queue.len() + self.in_flight.is_some() as usize) as u32,
        }
    }

    fn reject(&mut self, active: &Active, status: Status, field: Field, detail: &str) {
        let r = respond::error(active.user_header(), &self.common(), status, field, detail);
        respond::send(self.ports, active, r);
        self.metrics.record_error(status);
        self.report.rejected += 1;
    }

    /// Takes every waiting request; returns whether there was any.
    fn receive_all(&mut self) -> bool {
        let mut any = false;
        loop {
            match self.ports.server.receive() {
                Ok(Some(active)) => {
                    any = true;
                    self.report.received += 1;
                    self.admit(active);
                }
                Ok(None) => return any,
                Err(e) => {
                    eprintln!("cleangate: receive failed: {e:?}");
                    return any;
                }
            }
        }
    }

    /// Answers at once what needs no serve; queues the rest.
    fn admit(&mut self, active: Active) {
        let header = *active.user_header();
        let validated = validate(&header, active.payload().len()).map(|v| v.kind);
        match validated {
            Err(e) => self.reject(&active, e.status(), e.field(), &e.to_string()),
            Ok(RequestKind::Health) => {
                let common = self.common();
                let mut r = respond::skeleton(&header, &common);
                if common.health == HealthState::Failed {
                    r.set_detail(&self.worker.slot().error().unwrap_or_default());
                }
                respond::send(self.ports, &active, r);
            }
            Ok(RequestKind::Infer) => {
                self.forecast.observe(active.origin().value(), Instant::now());
                self.metrics.record_round_trip(header.prev_round_trip_us);
                let state = self.worker.slot().state();
                if self.shutting_down {
                    self.reject(&active, Status::ShuttingDown, Field::None, "the service is shutting down");
                } else if state == HealthState::Failed {
                    let detail =
                        format!("the model failed to load: {}", self.worker.slot().error().unwrap_or_default());
                    self.reject(&active, Status::LoadFailed, Field::None, &detail);
                } else if state != HealthState::Ready {
                    let detail = format!("the model is {} ({}%)", state.name(), self.worker.slot().permille() / 10);
                    self.reject(&active, Status::NotReady, Field::None, &detail);
                } else if self.queue.len() >= self.cfg.max_queue {
                    let detail = format!("{} requests queued", self.queue.len());
                    self.reject(&active, Status::Overloaded, Field::None, &detail);
                } else {
                    self.queue.push_back(Queued { active });
                }
            }
        }
    }

    /// Hands the oldest queued request to the engine thread if it is idle; returns whether it did.
    fn dispatch_next(&mut self) -> bool {
        if self.in_flight.is_some() {
            return false;
        }
        while let Some(q) = self.queue.pop_front() {
            let active = q.active;
            if !active.is_connected() {
                self.report.dropped_disconnected += 1;
                continue;
            }
            let start = Instant::now();
            let start_ns = monotonic_ns();
            let sent = active.user_header().send_time_ns;
            let queue_us =
                if sent > 0 && sent <= start_ns { ((start_ns - sent) / 1000).min(u32::MAX as u64) as u32 } else { 0 };
            // SAFETY: `active` (which owns the sample) moves into `self.in_flight` below and is dropped only
            // after the engine thread's `Done` for this job was received (or the thread is gone).
            let payload = unsafe { PayloadRef::new(active.payload()) };
            if !self.worker.serve(active.origin().value(), active.user_header(), payload) {
                self.reject(&active, Status::InternalError, Field::None, "the engine thread is gone");
                continue;
            }
            self.in_flight = Some(InFlight { active, start, start_ns, queue_us });
            return true;
        }
        false
    }

    /// Responds to the serve in flight if the engine thread finished it; returns whether it did.
    fn collect_done(&mut self) -> bool {
        if self.in_flight.is_none() {
            return false;
        }
        let done = match self.worker.try_done() {
            Ok(Some(done)) => Ok(done),
            Ok(None) => return false,
            Err(()) => Err(()),
        };
        let Some(f) = self.in_flight.take() else {
            return false;
        };
        let served = match done {
            Ok(d) => d.result,
            Err(()) => {
                self.reject(&f.active, Status::InternalError, Field::None, "the engine thread died");
                return true;
            }
        };
        match served {
            Ok(s) => {
                let mut timings = ServerTimings {
                    queue_us: f.queue_us,
                    serve_us: 0,
                    upload_us: s.upload_us,
                    vision_us: s.vision_us,
                    llm_us: s.llm_us,
                    head_us: s.head_us,
                    refresh_wait_us: 0,
                    reserved: 0,
                };
                let common = self.common();
                timings.serve_us = us(f.start.elapsed());
                let mut r = respond::served(f.active.user_header(), &common, &s, timings);
                r.server_recv_ns = f.start_ns;
                respond::send(self.ports, &f.active, r);
                self.metrics.record_serve(&timings, s.kept_tokens);
                self.report.served += 1;
            }
            Err(e) => {
                let detail = e.to_string();
                self.reject(&f.active, e.status(), e.field(), &detail);
            }
        }
        true
    }

    /// Reaps dead nodes (crashed controllers) and drops the sessions of clients no longer connected.
    fn housekeeping(&mut self) {
        let cleaned = self.ports.node.try_cleanup_dead_nodes();
        self.report.dead_nodes_cleaned += cleaned.cleanups;
        self.worker.reclaim(self.ports.connected_clients());
    }
}
