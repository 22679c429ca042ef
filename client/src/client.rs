//! `Client`: one controller's connection to a cleangate service. Connect, build a frame in the loaned
//! sample (`frame`), send it and wait for the action chunk (`infer`), or ask `health`. Every wait has a
//! deadline: a dead server gives `Timeout` or `ServiceGone`, never a hang.

use std::time::{Duration, Instant};

use cleangate_schema::{
    monotonic_ns, qos, request_wake_name, response_wake_name, Field, RequestHeader, RequestKind, Response, Status,
    ViewShape, RESPONSE_MAGIC, SCHEMA_VERSION,
};
use iceoryx2::node::NodeBuilder;
use iceoryx2::port::client::Client as IoxClient;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;

use crate::chunk::{ActionChunk, Health};
use crate::error::ClientError;
use crate::frame::Frame;

type Service = PortFactory<ipc::Service, [u8], RequestHeader, Response, ()>;
type Port = IoxClient<ipc::Service, [u8], RequestHeader, Response, ()>;
type Pending = iceoryx2::pending_response::PendingResponse<ipc::Service, [u8], RequestHeader, Response, ()>;

/// How the client waits for its response (the shared `cleangate_schema::WaitMode`).
pub use cleangate_schema::WaitMode;

/// Connection options.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// Longest wait for one response.
    pub timeout: Duration,
    /// Longest wait for the service and a server to appear in `connect`.
    pub connect_timeout: Duration,
    pub wait: WaitMode,
    /// The payload size the client's shared memory is sized for (grows on demand).
    pub max_payload_bytes: usize,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            timeout: Duration::from_secs(10),
            connect_timeout: Duration::from_secs(10),
            wait: WaitMode::Event,
            max_payload_bytes: 2 * 224 * 224 * 3,
        }
    }
}

pub struct Client {
    // Field order = drop order: ports before the service, the service before the node.
    port: Port,
    notifier: Notifier<ipc::Service>,
    listener: Option<Listener<ipc::Service>>,
    service: Service,
    node: Node<ipc::Service>,
    service_name: String,
    options: ClientOptions,
    next_sequence: u64,
    last_round_trip_us: u32,
}

impl Client {
    /// Opens `service` (e.g. `cleangate/oft-tiny/v1`) and waits, up to `connect_timeout`, for a server on it.
    pub fn connect(service_name: &str, options: ClientOptions) -> Result<Client, ClientError> {
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| ClientError::ipc("node", e))?;
        let name: ServiceName = service_name.try_into().map_err(|e| ClientError::ipc("service name", e))?;
        let start = Instant::now();
        let not_found = || ClientError::NotFound {
            service: service_name.to_string(),
            waited_ms: start.elapsed().as_millis() as u64,
        };
        let service = loop {
            let opened = node
                .service_builder(&name)
                .request_response::<[u8], Response>()
                .request_user_header::<RequestHeader>()
                .open();
            match opened {
                Ok(s) => break s,
                Err(_) if start.elapsed() < options.connect_timeout => std::thread::sleep(Duration::from_millis(20)),
                Err(_) => return Err(not_found()),
            }
        };
        while service.dynamic_config().number_of_servers() == 0 {
            if start.elapsed() >= options.connect_timeout {
                return Err(not_found());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let port = service
            .client_builder()
            .initial_max_slice_len(options.max_payload_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| ClientError::ipc("client port", e))?;
        let notifier = wake_service(&node, &request_wake_name(service_name))?
            .notifier_builder()
            .create()
            .map_err(|e| ClientError::ipc("notifier", e))?;
        let listener = match options.wait {
            WaitMode::Spin => None,
            WaitMode::Event => Some(
                wake_service(&node, &response_wake_name(service_name))?
                    .listener_builder()
                    .create()
                    .map_err(|e| ClientError::ipc("listener", e))?,
            ),
        };
        Ok(Client {
            port,
            notifier,
            listener,
            service,
            node,
            service_name: service_name.to_string(),
            options,
            next_sequence: 1,
            last_round_trip_us: 0,
        })
    }

    /// Drops this connection and connects again to the same service (after `ServiceGone`).
    pub fn reconnect(self) -> Result<Client, ClientError> {
        let (name, options) = (self.service_name.clone(), self.options.clone());
        drop(self);
        Client::connect(&name, options)
    }

    pub fn service_name(&self) -> &str {
        &self.service_name
    }

    pub fn options(&self) -> &ClientOptions {
        &self.options
    }

    /// Loans a request sized for `views` and returns the builder that writes into it in place.
    pub fn frame(&self, views: &[ViewShape]) -> Result<Frame, ClientError> {
        let total: usize = views.iter().map(|v| v.bytes()).sum();
        let request = self.port.loan_slice_uninit(total).map_err(|e| ClientError::ipc("loan", e))?;
        Frame::new(request, views)
    }

    /// Sends `frame` and waits for its action chunk. Error statuses become `ClientError::Rejected`.
    pub fn infer(&mut self, frame: Frame) -> Result<ActionChunk, ClientError> {
        let sequence = self.take_sequence();
        let request = frame.finish(sequence, self.last_round_trip_us)?;
        let t0 = Instant::now();
        let response = self.send_and_wait(request.send(), sequence)?;
        let round_trip = t0.elapsed();
        self.last_round_trip_us = round_trip.as_micros().min(u32::MAX as u128) as u32;
        check_status(&response)?;
        Ok(ActionChunk { response, round_trip })
    }

    /// Asks the server's state (loading, warming, ready, ...). Answered even while the model loads.
    pub fn health(&mut self) -> Result<Health, ClientError> {
        let header = RequestHeader { kind: RequestKind::Health as u32, ..RequestHeader::default() };
        let response = self.send_raw(&header, &[])?;
        check_status(&response)?;
        Health::from_response(&response)
    }

    /// Sends `header` and `payload` exactly as given (only `sequence` and `send_time_ns` are set) and
    /// returns whatever the server answers, error statuses included. For tests and tools.
    pub fn send_raw(&mut self, header: &RequestHeader, payload: &[u8]) -> Result<Response, ClientError> {
        let sequence = self.take_sequence();
        let mut request = self.port.loan_slice_uninit(payload.len()).map_err(|e| ClientError::ipc("loan", e))?;
        *request.user_header_mut() = *header;
        request.user_header_mut().sequence = sequence;
        let request = request.write_from_slice(payload);
        let mut request = request;
        request.user_header_mut().send_time_ns = monotonic_ns();
        self.send_and_wait(request.send(), sequence)
    }

    fn take_sequence(&mut self) -> u64 {
        let s = self.next_sequence;
        self.next_sequence += 1;
        s
    }

    fn send_and_wait(
        &mut self,
        sent: Result<Pending, iceoryx2::port::client::RequestSendError>,
        sequence: u64,
    ) -> Result<Response, ClientError> {
        if let Some(l) = &self.listener {
            // Drop wake-ups meant for earlier responses or other clients.
            let _ = l.try_wait(|_| {});
        }
        let pending = sent.map_err(|e| ClientError::ipc("send", e))?;
        // A notify error only costs latency (the server also polls on an interval); ignore it.
        let _ = self.notifier.notify();
        let deadline = Instant::now() + self.options.timeout;
        loop {
            match pending.receive() {
                Ok(Some(response)) => {
                    let r: Response = *response.payload();
                    if r.sequence != sequence {
                        return Err(ClientError::BadResponse(format!(
                            "sequence {} for request {sequence}",
                            r.sequence
                        )));
                    }
                    return Ok(r);
                }
                Ok(None) => {}
                Err(e) => return Err(ClientError::ipc("receive", e)),
            }
            if !pending.is_connected() && !pending.has_response() {
                return Err(ClientError::ServiceGone { reason: "the server dropped the request" });
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(self.diagnose_timeout());
            }
            match &self.listener {
                Some(l) => {
                    let slice = (deadline - now).min(Duration::from_millis(50));
                    let _ = l.timed_wait(|_| {}, slice);
                }
                None => std::hint::spin_loop(),
            }
        }
    }

    /// After a timeout: reap dead nodes, then tell `ServiceGone` (no server left) from `Timeout` (busy).
    fn diagnose_timeout(&self) -> ClientError {
        let _ = self.node.try_cleanup_dead_nodes();
        if self.service.dynamic_config().number_of_servers() == 0 {
            ClientError::ServiceGone { reason: "no server on the service after dead-node cleanup" }
        } else {
            ClientError::Timeout { timeout_ms: self.options.timeout.as_millis() as u64 }
        }
    }
}

fn wake_service(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, ClientError> {
    let name: ServiceName = name.try_into().map_err(|e| ClientError::ipc("event name", e))?;
    node.service_builder(&name)
        .event()
        .max_listeners(qos::MAX_LISTENERS)
        .max_notifiers(qos::MAX_NOTIFIERS)
        .max_nodes(qos::MAX_EVENT_NODES)
        .open_or_create()
        .map_err(|e| ClientError::ipc("event service", e))
}

/// Checks magic and version, and turns an error status into `Rejected`.
fn check_status(r: &Response) -> Result<(), ClientError> {
    if r.magic != RESPONSE_MAGIC || r.schema_version != SCHEMA_VERSION {
        return Err(ClientError::BadResponse(format!(
            "magic {:#x} version {} (expected {RESPONSE_MAGIC:#x} v{SCHEMA_VERSION})",
            r.magic, r.schema_version
        )));
    }
    match Status::from_code(r.status) {
        Some(Status::Ok) => Ok(()),
        Some(status) => Err(ClientError::Rejected {
            status,
            field: Field::from_code(r.error_field).unwrap_or(Field::None),
            detail: r.detail(),
        }),
        None => Err(ClientError::BadResponse(format!("unknown status {}", r.status))),
    }
}
