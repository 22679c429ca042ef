//! `cleangate`: the command-line entry point. Each subcommand lives in its own file under `cli/`.

use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser)]
#[command(name = "cleangate", version, about = "Serve VLA robot policies with visual-token skipping and an off-path dense refresh")]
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
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Selftest(a) => cli::selftest::run(a),
        Command::Inspect(a) => cli::inspect::run(a),
        Command::Infer(a) => cli::infer::run(a),
    }
}
