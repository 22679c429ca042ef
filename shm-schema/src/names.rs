//! Service names (with the schema version in them) and the QoS both sides create or open the services with.

use crate::SCHEMA_VERSION;

/// Every cleangate service name starts with this.
pub const SERVICE_PREFIX: &str = "cleangate";

/// Turns a policy name or model path into a service-name segment: the last path component, lowercase
/// ASCII letters, digits, `-`, `_` and `.`; anything else becomes `-`. `synthetic:oft-tiny` → `oft-tiny`.
pub fn policy_slug(model: &str) -> String {
    let base = model.strip_prefix("synthetic:").unwrap_or(model);
    let base = base.trim_end_matches('/');
    let last = base.rsplit('/').next().unwrap_or(base);
    let slug: String = last
        .chars()
        .map(|c| {
            let c = c.to_ascii_lowercase();
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '-'
            }
        })
        .take(64)
        .collect();
    if slug.is_empty() {
        "policy".to_string()
    } else {
        slug
    }
}

/// `cleangate/<policy>/v<SCHEMA_VERSION>`: the request-response service of one policy.
pub fn service_name(policy: &str) -> String {
    format!("{SERVICE_PREFIX}/{}/v{SCHEMA_VERSION}", policy_slug(policy))
}

/// The event service clients notify after sending a request.
pub fn request_wake_name(service: &str) -> String {
    format!("{service}/request-wake")
}

/// The event service the server notifies after sending a response.
pub fn response_wake_name(service: &str) -> String {
    format!("{service}/response-wake")
}

/// QoS of the three services. The server creates them with these values; a client opening them gets
/// at least these (iceoryx2 treats opener QoS as minimum requirements).
pub mod qos {
    /// Controllers connected at once.
    pub const MAX_CLIENTS: usize = 16;
    /// Servers on one service (one serving, one more so a restart can come up before cleanup).
    pub const MAX_SERVERS: usize = 2;
    /// Nodes on the request-response service (clients + servers + tooling).
    pub const MAX_NODES: usize = 24;
    /// Requests one client may have in flight.
    pub const MAX_ACTIVE_REQUESTS_PER_CLIENT: usize = 2;
    /// Responses buffered per client.
    pub const MAX_RESPONSE_BUFFER: usize = 2;
    /// Listeners on a wake-up event service (every event-mode client listens for responses).
    pub const MAX_LISTENERS: usize = 32;
    /// Notifiers on a wake-up event service (every client notifies requests).
    pub const MAX_NOTIFIERS: usize = 32;
    /// Nodes on a wake-up event service.
    pub const MAX_EVENT_NODES: usize = 40;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slug_strips_synthetic_and_paths() {
        assert_eq!(policy_slug("synthetic:oft-tiny"), "oft-tiny");
        assert_eq!(policy_slug("/models/OpenVLA OFT/"), "openvla-oft");
        assert_eq!(service_name("synthetic:oft-tiny"), format!("cleangate/oft-tiny/v{SCHEMA_VERSION}"));
        assert_eq!(policy_slug(""), "policy");
    }
}
