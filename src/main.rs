//! `laco`: one binary for every process and tool of the LACO runtime.

mod cmd;
mod inputs;
mod output;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "laco", version, about = "Latent communication for collaborative driving: simulator, runtime, model, benchmarks")]
struct Cli {
    /// Threads one model computation may use (candle's CPU kernels; sets RAYON_NUM_THREADS,
    /// which the agent processes of `laco run` inherit). Default: RAYON_NUM_THREADS if set,
    /// else the cores this process may run on. With many vehicles on few cores,
    /// `--threads 1` keeps the agent processes from competing for the same cores.
    #[arg(long, global = true, value_name = "N", value_parser = clap::value_parser!(u16).range(1..=1024))]
    threads: Option<u16>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run connected vehicles as separate processes over iceoryx2 with a V2V channel, and score them.
    Run(cmd::run::RunArgs),
    /// Run a route suite in one process with expert drivers and score every vehicle.
    Sim(cmd::sim::SimArgs),
    /// One process of a route: the simulator or a vehicle's agent (`laco run` starts them).
    #[command(subcommand)]
    Process(cmd::process::ProcessCommand),
    /// This machine as one host of a run split across machines (`laco run --hosts FILE`):
    /// runs the agents placed on it, route after route.
    Host(cmd::host::HostArgs),
    /// Score episode summaries with the paper's protocol (or a CARLA preset).
    Score(cmd::score::ScoreArgs),
    /// Collect expert demonstrations and train the driving model.
    Train(cmd::train::TrainArgs),
    /// Inspect a model checkpoint (logits).
    #[command(subcommand)]
    Model(cmd::model::ModelCommand),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
    /// Draw a recorded route (`laco run --record`) as PNG frames or an animated GIF.
    Render(cmd::render::RenderArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    set_compute_threads(cli.threads);
    keep_freed_memory();
    init_logging();
    let result = match cli.command {
        Command::Run(args) => cmd::run::run(args),
        Command::Sim(args) => cmd::sim::run(args),
        Command::Process(cmd) => cmd::process::run(cmd),
        Command::Host(args) => cmd::host::run(args),
        Command::Score(args) => cmd::score::run(args),
        Command::Train(args) => cmd::train::run(args),
        Command::Model(cmd) => cmd::model::run(cmd),
        Command::Bench(cmd) => cmd::bench::run(cmd),
        Command::Render(args) => cmd::render::run(args),
    };
    match result {
        Ok(code) => code,
        // The reader of our output went away (`laco sim | head`): not an error of ours.
        Err(err) if is_broken_pipe(&err) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn is_broken_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|e| e.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe))
}

/// Fixes how many threads candle's CPU kernels use. candle reads RAYON_NUM_THREADS at every
/// matrix product and, when it is unset, counts the physical cores from /proc/cpuinfo each
/// time; for the shipped model's small products that parse cost more than the product
/// (`laco bench model`, decode step p50: 2.1–2.4 ms unset, 0.9 ms with it set to the same 2
/// threads), so it is always set here, to the cores this process may use.
fn set_compute_threads(threads: Option<u16>) {
    let n = match threads {
        Some(n) => usize::from(n),
        None if std::env::var_os("RAYON_NUM_THREADS").is_some() => return,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    // SAFETY: called first thing in main, before this process starts any thread, so no
    // other thread can be reading the environment.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
}

/// Keeps freed memory in the process for the next allocation. Training allocates and frees
/// tensors of a few MB at every op of every step (attention scores, their gradients); with
/// glibc's defaults those come from `mmap` and go back with `munmap`, and every step
/// faults the pages in and zeroes them again. Serving allocations up to 32 MiB from the heap
/// and never trimming it made `laco train`'s description steps about 25 % faster with
/// bit-identical weights (docs/collaboration-log.md, 2026-12-23). A hint only: where the
/// C library refuses it, nothing changes.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// Log lines on stderr, filtered by RUST_LOG (default: warnings and errors).
fn init_logging() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .try_init();
}
