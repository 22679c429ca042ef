//! The server's iceoryx2 side: its node (signal handling off: the CLI owns Ctrl-C), the request-response
//! service of the policy, and the two wake-up event services (crate doc of cleangate-schema).

use cleangate_schema::{qos, request_wake_name, response_wake_name, RequestHeader, Response};
use iceoryx2::node::NodeBuilder;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;

use super::{IpcError, WaitMode};

pub type RrService = PortFactory<ipc::Service, [u8], RequestHeader, Response, ()>;
pub type RrServer = Server<ipc::Service, [u8], RequestHeader, Response, ()>;
pub type Active = iceoryx2::active_request::ActiveRequest<ipc::Service, [u8], RequestHeader, Response, ()>;

/// Field order = drop order: ports, then services, then the node (which removes what it owns).
pub struct ServerPorts {
    pub server: RrServer,
    pub response_notifier: Notifier<ipc::Service>,
    /// Only in event mode: clients' request wake-ups.
    pub request_listener: Option<Listener<ipc::Service>>,
    pub service: RrService,
    pub node: Node<ipc::Service>,
}

fn ipc(op: &'static str) -> impl FnOnce(String) -> IpcError {
    move |detail| IpcError::Ipc { op, detail }
}

impl ServerPorts {
    pub fn create(service_name: &str, wait: WaitMode) -> Result<ServerPorts, IpcError> {
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| ipc("node")(format!("{e:?}")))?;
        let name: ServiceName = service_name.try_into().map_err(|e| ipc("service name")(format!("{e:?}")))?;
        let service = node
            .service_builder(&name)
            .request_response::<[u8], Response>()
            .request_user_header::<RequestHeader>()
            .max_clients(qos::MAX_CLIENTS)
            .max_servers(qos::MAX_SERVERS)
            .max_nodes(qos::MAX_NODES)
            .max_active_requests_per_client(qos::MAX_ACTIVE_REQUESTS_PER_CLIENT)
            .max_response_buffer_size(qos::MAX_RESPONSE_BUFFER)
            .open_or_create()
            .map_err(|e| ipc("request-response service")(format!("{e:?}")))?;
        let server = service
            .server_builder()
            .max_loaned_responses_per_request(1)
            .create()
            .map_err(|e| ipc("server port")(format!("{e:?}")))?;
        let response_notifier = wake(&node, &response_wake_name(service_name))?
            .notifier_builder()
            .create()
            .map_err(|e| ipc("notifier")(format!("{e:?}")))?;
        let request_listener = match wait {
            WaitMode::Spin => None,
            WaitMode::Event => Some(
                wake(&node, &request_wake_name(service_name))?
                    .listener_builder()
                    .create()
                    .map_err(|e| ipc("listener")(format!("{e:?}")))?,
            ),
        };
        Ok(ServerPorts { server, response_notifier, request_listener, service, node })
    }

    /// Clients connected to the service now.
    pub fn clients(&self) -> usize {
        self.service.dynamic_config().number_of_clients()
    }

    /// Whether a client id is still connected (for reclaiming sessions).
    pub fn connected_clients(&self) -> std::collections::HashSet<u128> {
        let mut alive = std::collections::HashSet::new();
        self.service.dynamic_config().list_clients(|c| {
            alive.insert(c.client_id.value());
            CallbackProgression::Continue
        });
        alive
    }
}

fn wake(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, IpcError> {
    let name: ServiceName = name.try_into().map_err(|e| ipc("event name")(format!("{e:?}")))?;
    node.service_builder(&name)
        .event()
        .max_listeners(qos::MAX_LISTENERS)
        .max_notifiers(qos::MAX_NOTIFIERS)
        .max_nodes(qos::MAX_EVENT_NODES)
        .open_or_create()
        .map_err(|e| ipc("event service")(format!("{e:?}")))
}
