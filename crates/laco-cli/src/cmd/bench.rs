//! `laco bench ...`: benchmarks that print the numbers README quotes.

use std::process::ExitCode;

use anyhow::{Result, bail};


#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Headless simulator ticks per second (default density, 2 CAVs with front cameras).
    Sim(SimBenchArgs),
}

#[derive(clap::Args, Debug)]
pub struct SimBenchArgs {
    /// Ticks to run.
    #[arg(long, default_value_t = 3000)]
    pub ticks: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print {"ticks_per_s": ..} and details as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
        BenchCommand::Sim(a) => {
            if a.ticks == 0 {
                bail!("--ticks must be at least 1");
            }
            let map = super::sim::load_map(None)?;
            let r = laco_sim::bench::bench_sim(map, a.ticks, a.seed).map_err(anyhow::Error::msg)?;
            let text = if a.json {
                serde_json::to_string_pretty(&r)? + "\n"
            } else {
                format!(
                    "{:.0} ticks/s ({} ticks in {:.2} s; {:.0}x real time; {} CAVs x {} rays, {} vehicles, {} walkers, {} physics steps per tick; one thread)\n",
                    r.ticks_per_s, r.ticks, r.seconds, r.realtime_factor, r.vehicles, r.rays_per_tick / r.vehicles.max(1), r.background_vehicles, r.walkers, r.physics_steps_per_tick
                )
            };
            super::sim::emit(&text)
        }
    }
}
