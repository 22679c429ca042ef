//! cleangate-service: the OpenVLA-OFT policy (model), token skipping (skip), the engine (sessions, streams,
//! refresh), the iceoryx2 server (ipc), metrics, and the CLI's building blocks.
pub mod engine;
pub mod ipc;
pub mod metrics;
pub mod model;
pub mod skip;
