//! `laco`: one binary for every process and tool of the LACO runtime.

mod cmd;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "laco", version, about = "Latent communication for collaborative driving: simulator, runtime, model, benchmarks")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a route suite in one process with expert drivers and score every vehicle.
    Sim(cmd::sim::SimArgs),
    /// Score episode summaries with the paper's protocol (or a CARLA preset).
    Score(cmd::score::ScoreArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(args) => cmd::sim::run(args),
        Command::Score(args) => cmd::score::run(args),
        Command::Bench(cmd) => cmd::bench::run(cmd),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
