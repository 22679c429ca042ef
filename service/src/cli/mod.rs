//! One file per subcommand: its `Args` (clap) and its `run`.

pub mod infer;
pub mod inspect;
pub mod selftest;
