//! The engine thread: owns the `Engine` (sessions, the policy) and runs serves off the IPC thread, so
//! the IPC thread keeps answering Health, bad input, `Overloaded` and `ShuttingDown` while a serve runs.
//! The views stay in the shared-memory sample: the job carries a pointer to the payload, and the IPC
//! thread keeps the request (and so the sample) alive until the result comes back. After each result the
//! thread notifies the request-wake event, so a server sleeping in its WaitSet wakes up at once.

use std::collections::HashSet;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::Arc;
use std::time::Instant;

use cleangate_schema::{validate, RequestHeader};
use iceoryx2::node::NodeBuilder;
use iceoryx2::prelude::*;

use super::arrival::{ArrivalForecast, Waiting};
use super::{ClientKey, Engine, ModelSlot, ServeError, Served};

/// A view of a request payload that lives in shared memory owned by the IPC thread.
pub struct PayloadRef {
    ptr: *const u8,
    len: usize,
}

// SAFETY: the pointee is a read-only shared-memory sample that the IPC thread keeps alive (it holds the
// ActiveRequest) until the engine thread has sent back the result of the job that carries this pointer;
// nobody writes the sample meanwhile (the client gave it up on send).
unsafe impl Send for PayloadRef {}

impl PayloadRef {
    /// # Safety
    /// `bytes` must stay alive and unmodified until the job's `Done` has been received.
    pub unsafe fn new(bytes: &[u8]) -> PayloadRef {
        PayloadRef { ptr: bytes.as_ptr(), len: bytes.len() }
    }
}

enum Job {
    Serve {
        client: ClientKey,
        header: Box<RequestHeader>,
        payload: PayloadRef,
    },
    /// Drop the sessions of clients not in the set.
    Reclaim(HashSet<ClientKey>),
}

/// The result of one serve.
pub struct Done {
    pub result: Result<Served, ServeError>,
}

pub struct EngineWorker {
    jobs: Option<Sender<Job>>,
    done: Receiver<Done>,
    sessions: Arc<AtomicUsize>,
    reclaimed: Arc<AtomicUsize>,
    slot: Arc<ModelSlot>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl EngineWorker {
    /// Starts the engine thread; `wake_service` is the event service it notifies after each result. `spin`: the
    /// thread busy-polls for jobs instead of sleeping on the channel (`--wait spin`: a second core, and no wake-up
    /// of a sleeping thread between the IPC thread's hand-off and the serve's start).
    pub fn spawn(engine: Engine, wake_service: String, spin: bool) -> std::io::Result<EngineWorker> {
        let (jobs_tx, jobs_rx) = channel::<Job>();
        let (done_tx, done_rx) = channel::<Done>();
        let sessions = Arc::new(AtomicUsize::new(0));
        let reclaimed = Arc::new(AtomicUsize::new(0));
        let slot = Arc::clone(&engine.slot);
        let (s, r) = (Arc::clone(&sessions), Arc::clone(&reclaimed));
        let thread = std::thread::Builder::new()
            .name("cleangate-engine".into())
            .spawn(move || engine_loop(engine, jobs_rx, done_tx, &wake_service, &s, &r, spin))?;
        Ok(EngineWorker { jobs: Some(jobs_tx), done: done_rx, sessions, reclaimed, slot, thread: Some(thread) })
    }

    pub fn slot(&self) -> &ModelSlot {
        &self.slot
    }

    pub fn sessions(&self) -> usize {
        self.sessions.load(Ordering::Relaxed)
    }

    pub fn reclaimed(&self) -> usize {
        self.reclaimed.load(Ordering::Relaxed)
    }

    /// Queues one serve. Returns false if the engine thread is gone.
    pub fn serve(&self, client: ClientKey, header: &RequestHeader, payload: PayloadRef) -> bool {
        let job = Job::Serve { client, header: Box::new(*header), payload };
        self.jobs.as_ref().is_some_and(|j| j.send(job).is_ok())
    }

    pub fn reclaim(&self, alive: HashSet<ClientKey>) {
        if let Some(j) = &self.jobs {
            let _ = j.send(Job::Reclaim(alive));
        }
    }

    /// The result of the serve in flight, if it is done. `Err` if the engine thread died.
    pub fn try_done(&self) -> Result<Option<Done>, ()> {
        match self.done.try_recv() {
            Ok(d) => Ok(Some(d)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => Err(()),
        }
    }
}

impl Drop for EngineWorker {
    fn drop(&mut self) {
        self.jobs.take(); // closes the channel: the thread ends after its current job
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn engine_loop(
    mut engine: Engine,
    jobs: Receiver<Job>,
    done: Sender<Done>,
    wake_service: &str,
    sessions: &AtomicUsize,
    reclaimed: &AtomicUsize,
    spin: bool,
) {
    let notifier = wake_notifier(wake_service);
    if notifier.is_none() {
        eprintln!("cleangate: engine thread cannot notify `{wake_service}`; the server will poll");
    }
    let mut forecast = ArrivalForecast::new();
    while let Some(job) = next_job(&jobs, spin, &forecast) {
        match job {
            Job::Serve { client, header, payload } => {
                forecast.observe(client, Instant::now());
                // SAFETY: see `PayloadRef`: the IPC thread keeps the sample alive until it has our `Done`.
                let bytes = unsafe { std::slice::from_raw_parts(payload.ptr, payload.len) };
                let result = match validate(&header, bytes.len()) {
                    Ok(v) => engine.serve(client, &v, bytes),
                    Err(e) => Err(ServeError::Invalid(e)),
                };
                sessions.store(engine.sessions().len(), Ordering::Relaxed);
                if done.send(Done { result }).is_err() {
                    return;
                }
                if let Some(n) = &notifier {
                    let _ = n.notify();
                }
            }
            Job::Reclaim(alive) => {
                forecast.retain(|k| alive.contains(&k));
                let n = engine.reclaim(&|k| alive.contains(&k));
                reclaimed.fetch_add(n, Ordering::Relaxed);
                sessions.store(engine.sessions().len(), Ordering::Relaxed);
            }
        }
    }
}

/// The next job, `None` once the IPC side has gone. Spinning, the thread polls the channel (a closed channel
/// still ends the loop). Sleeping, it sleeps on the channel, except through the window in which `forecast` expects a
/// controller's next request: there it polls (yielding the core), so that request's serve starts without waking a
/// sleeping thread (`arrival`).
fn next_job(jobs: &Receiver<Job>, spin: bool, forecast: &ArrivalForecast) -> Option<Job> {
    loop {
        let waiting = if spin { Waiting::Poll } else { forecast.waiting(Instant::now()) };
        match waiting {
            Waiting::Sleep => return jobs.recv().ok(),
            Waiting::SleepFor(d) => match jobs.recv_timeout(d) {
                Ok(job) => return Some(job),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return None,
            },
            Waiting::Poll => match jobs.try_recv() {
                Ok(job) => return Some(job),
                Err(TryRecvError::Empty) if spin => std::hint::spin_loop(),
                Err(TryRecvError::Empty) => std::thread::yield_now(),
                Err(TryRecvError::Disconnected) => return None,
            },
        }
    }
}

/// A notifier on the server's request-wake event, on a node of this thread's own (ports are !Send).
/// Field order = drop order: the port, then the service, then the node.
struct WakeNotifier {
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    _event: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    _node: Node<ipc::Service>,
}

impl WakeNotifier {
    fn notify(&self) -> bool {
        self.notifier.notify().is_ok()
    }
}

fn wake_notifier(service: &str) -> Option<WakeNotifier> {
    let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().ok()?;
    let name: ServiceName = service.try_into().ok()?;
    let event = node
        .service_builder(&name)
        .event()
        .max_listeners(cleangate_schema::qos::MAX_LISTENERS)
        .max_notifiers(cleangate_schema::qos::MAX_NOTIFIERS)
        .max_nodes(cleangate_schema::qos::MAX_EVENT_NODES)
        .open_or_create()
        .ok()?;
    let notifier = event.notifier_builder().create().ok()?;
    Some(WakeNotifier { notifier, _event: event, _node: node })
}

#[cfg(test)]
mod tests {
    use super::{next_job, ArrivalForecast, Job};
    use std::collections::HashSet;
    use std::sync::mpsc::channel;

    /// Sleeping or spinning, the engine thread takes every job in order and stops once the IPC side has gone.
    #[test]
    fn the_job_loop_takes_jobs_in_order_and_ends_with_the_channel() {
        for spin in [false, true] {
            let (tx, rx) = channel::<Job>();
            let sender = std::thread::spawn(move || {
                for n in 1..=3usize {
                    std::thread::sleep(std::time::Duration::from_millis(5));
                    tx.send(Job::Reclaim((0..n as u128).collect::<HashSet<_>>())).unwrap();
                }
            });
            let mut sizes = Vec::new();
            while let Some(job) = next_job(&rx, spin, &ArrivalForecast::new()) {
                match job {
                    Job::Reclaim(alive) => sizes.push(alive.len()),
                    Job::Serve { .. } => panic!("no serve was sent"),
                }
            }
            sender.join().unwrap();
            assert_eq!(sizes, vec![1, 2, 3], "spin {spin}");
        }
    }

    /// Sleeping with a forecast (a controller at a steady 20 ms): the thread sleeps until each window and polls
    /// through it; every job still arrives, in order, early or late, and a closed channel still ends the loop.
    #[test]
    fn a_forecast_window_takes_every_job_in_order() {
        let (tx, rx) = channel::<Job>();
        let sender = std::thread::spawn(move || {
            for n in 1..=12usize {
                // Steady for 8 jobs, then one early and one late (outside the windows), then steady again.
                let gap = match n {
                    9 => 12,
                    10 => 35,
                    _ => 20,
                };
                std::thread::sleep(std::time::Duration::from_millis(gap));
                tx.send(Job::Reclaim((0..n as u128).collect::<HashSet<_>>())).unwrap();
            }
        });
        let mut forecast = ArrivalForecast::new();
        let mut sizes = Vec::new();
        while let Some(job) = next_job(&rx, false, &forecast) {
            forecast.observe(1, std::time::Instant::now());
            match job {
                Job::Reclaim(alive) => sizes.push(alive.len()),
                Job::Serve { .. } => panic!("no serve was sent"),
            }
        }
        sender.join().unwrap();
        assert_eq!(sizes, (1..=12).collect::<Vec<_>>());
    }
}
