//! `WaitMode`: how either end of the service waits for the other — asleep on the wake-up event the sender
//! notifies after each send (default, low CPU) or busy-polling its port (one core, lowest latency).

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitMode {
    /// Sleep on the wake-up event (a WaitSet on the server, a listener on the client).
    Event,
    /// Busy-poll the port.
    Spin,
}

impl std::str::FromStr for WaitMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "event" => Ok(WaitMode::Event),
            "spin" => Ok(WaitMode::Spin),
            o => Err(format!("unknown wait mode `{o}`: use event or spin")),
        }
    }
}
