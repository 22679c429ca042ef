//! cleangate-client: the controller side of cleangate. `Client` connects to a service
//! (`cleangate/<policy>/v<N>`), builds frames straight into the loaned shared-memory sample, and gets
//! action chunks back with a timeout and typed errors. `controller` is the simulated controller used by
//! the `cleangate-controller` binary and by `cleangate demo`.
//!
//! ```no_run
//! use cleangate_client::{Client, ClientOptions};
//! use cleangate_schema::ViewShape;
//! # fn main() -> Result<(), cleangate_client::ClientError> {
//! let mut client = Client::connect("cleangate/oft-tiny/v1", ClientOptions::default())?;
//! let mut frame = client.frame(&[ViewShape::rgb(224, 224), ViewShape::rgb(224, 224)])?;
//! let (primary, wrist) = (vec![0u8; 224 * 224 * 3], vec![0u8; 224 * 224 * 3]);
//! frame.write_view(0, &primary)?.write_view(1, &wrist)?;
//! frame.proprio(&[0.0; 8])?.instruction("pick up the bowl")?;
//! frame.episode(1, true);
//! let chunk = client.infer(frame)?;
//! println!("{:?}", chunk.actions());
//! # Ok(()) }
//! ```

mod chunk;
mod client;
pub mod controller;
mod error;
mod frame;
pub mod latency;

pub use chunk::{ActionChunk, Health};
pub use client::{Client, ClientOptions, WaitMode};
pub use error::ClientError;
pub use frame::Frame;
