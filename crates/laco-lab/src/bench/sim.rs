//! Headless speed of the world: ticks per second at the default density with
//! two connected vehicles capturing their sensors every tick (`laco bench sim`).

use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use laco_sim::actors::Control;
use laco_sim::episode::{EpisodeConfig, build_world};
use laco_sim::expert::{DriverInput, DriverKind, Expert};
use laco_sim::map::Map;
use laco_sim::sensors::RigSpec;
use laco_sim::suite::Suite;

#[derive(Clone, Debug, Serialize)]
pub struct SimBench {
    /// Ticks per second of world stepping plus sensor capture (the drivers' own time excluded).
    pub ticks_per_s: f64,
    pub ticks: u64,
    pub seconds: f64,
    /// Simulated seconds per wall second.
    pub realtime_factor: f64,
    pub vehicles: usize,
    pub rig: String,
    pub rays_per_tick: usize,
    pub background_vehicles: usize,
    pub walkers: usize,
    pub physics_steps_per_tick: u32,
}

/// Steps the quick suite's routes (restarting when a route ends) for `ticks` ticks.
pub fn bench_sim(map: Arc<Map>, ticks: u64, seed: u64) -> Result<SimBench, laco_sim::episode::EpisodeError> {
    let suite = Suite::load("quick", &map)?;
    let cfg = EpisodeConfig { driver: DriverKind::Sensor, rig: RigSpec::front(), vehicles: 2, seed, ..EpisodeConfig::default() };
    let mut timed = 0.0;
    let mut done = 0u64;
    let mut route = 0usize;
    let mut walkers = 0;
    let mut vehicles = 0;
    while done < ticks {
        let entry = &suite.routes[route % suite.routes.len()];
        let mut world = build_world(map.clone(), entry, &cfg)?;
        let map = world.map.clone();
        walkers = world.walkers.len();
        vehicles = world.vehicles.len();
        let mut experts: Vec<Expert> = (0..world.cavs.len()).map(|_| Expert::new(DriverKind::Sensor)).collect();
        let mut controls = vec![Control::STOP; world.cavs.len()];
        while done < ticks && !world.done() {
            let t0 = Instant::now();
            let obs: Vec<_> = (0..world.cavs.len()).map(|i| world.observe(i, &cfg.rig)).collect();
            timed += t0.elapsed().as_secs_f64();
            for (i, e) in experts.iter_mut().enumerate() {
                let input = DriverInput { obs: &obs[i], map: &map, route: &world.cavs[i].route, truth: None, shared: &[] };
                controls[i] = if world.cavs[i].active() { e.drive(&input) } else { Control::STOP };
            }
            let t0 = Instant::now();
            world.step(&controls);
            timed += t0.elapsed().as_secs_f64();
            done += 1;
        }
        route += 1;
    }
    let tick_s = cfg.timing.tick_s();
    Ok(SimBench {
        ticks_per_s: done as f64 / timed.max(1e-9),
        ticks: done,
        seconds: timed,
        realtime_factor: done as f64 * tick_s / timed.max(1e-9),
        vehicles: cfg.vehicles,
        rig: cfg.rig.name.clone(),
        rays_per_tick: cfg.rig.total_rays() * cfg.vehicles,
        background_vehicles: vehicles,
        walkers,
        physics_steps_per_tick: cfg.timing.steps_per_tick,
    })
}
