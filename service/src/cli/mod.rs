//! One file per subcommand: its `Args` (clap) and its `run`.

pub mod controller;
pub mod demo;
pub mod infer;
pub mod inspect;
pub mod schema;
pub mod selftest;
pub mod serve;
pub mod skip_args;
