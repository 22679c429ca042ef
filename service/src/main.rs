//! `cleangate`: the command-line entry point. Each subcommand lives in its own file under `cli/`.

use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser)]
#[command(
    name = "cleangate",
    version,
    about = "Serve VLA robot policies with visual-token skipping and an off-path dense refresh"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run every op's check on the available devices and print a table.
    Selftest(cli::selftest::Args),
    /// Print a model's architecture, parameter counts per part and token layout.
    Inspect(cli::inspect::Args),
    /// Run one query from image files and print the actions as JSON.
    Infer(cli::infer::Args),
    /// Serve a policy over iceoryx2 shared memory to controller processes.
    Serve(cli::serve::Args),
    /// Start the service on synthetic:oft-tiny and a simulated controller process; print the latency table.
    Demo(cli::demo::Args),
    /// Print the wire layout (`--json`: every field's offset, size and type).
    Schema(cli::schema::Args),
    /// The simulated controller (spawned by `demo`).
    #[command(hide = true)]
    Controller(cli::controller::Args),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Selftest(a) => cli::selftest::run(a),
        Command::Inspect(a) => cli::inspect::run(a),
        Command::Infer(a) => cli::infer::run(a),
        Command::Serve(a) => cli::serve::run(a),
        Command::Demo(a) => cli::demo::run(a),
        Command::Schema(a) => cli::schema::run(a),
        Command::Controller(a) => cli::controller::run(a),
    }
}
