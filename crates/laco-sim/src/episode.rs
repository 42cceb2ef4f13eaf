//! Running routes in one process with expert drivers (`laco sim`), and the
//! result types shared with the multi-process runtime.

use std::sync::Arc;

use serde::Serialize;

use crate::actors::Control;
use crate::driver::{Driver, DriverFactory, DriverInput};
use crate::expert::DriverKind;
use crate::map::Map;
use crate::scoring::{Infractions, MeanScore, RouteScore, ScoringProtocol, Termination, mean_scores};
use crate::sensors::RigSpec;
use crate::suite::{RouteEntry, Suite};
use crate::world::{Density, Timing, World, WorldSetup};

/// How to run an episode (also what a multi-process run hands to its processes).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct EpisodeConfig {
    pub driver: DriverKind,
    pub rig: RigSpec,
    pub vehicles: usize,
    pub seed: u64,
    pub density: Density,
    pub timing: Timing,
    pub protocol: ScoringProtocol,
    /// Sensor drivers also receive the other vehicles' detections of the same tick
    /// (ideal perception sharing, no channel): an in-process reference for late fusion.
    #[serde(default)]
    pub share_perception: bool,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self {
            driver: DriverKind::Privileged,
            rig: RigSpec::front(),
            vehicles: 2,
            seed: 0,
            density: Density::default(),
            timing: Timing::default(),
            protocol: ScoringProtocol::default(),
            share_perception: false,
        }
    }
}

/// One vehicle's result on one route.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct VehicleResult {
    pub id: u32,
    pub ds: f64,
    pub rc: f64,
    pub is: f64,
    pub success: bool,
    pub termination: Termination,
    pub infractions: Infractions,
    pub outside_route_lanes_pct: f64,
    pub route_length_m: f64,
    pub duration_s: f64,
    /// Every infraction with its time, place and the actor involved.
    pub events: Vec<crate::criteria::InfractionEvent>,
}

/// One route's result.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct RouteResult {
    pub route: String,
    pub hidden_hazard: bool,
    pub vehicles: Vec<VehicleResult>,
    /// Whether and when each scenario's hazard started.
    pub scenarios: Vec<crate::scenario::ScenarioOutcome>,
}

/// Means per vehicle id (the paper's V0 / V1 columns).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct VehicleMean {
    pub id: u32,
    pub ds: f64,
    pub rc: f64,
    pub is: f64,
}

/// A suite's results.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SuiteResult {
    pub suite: String,
    pub driver: DriverKind,
    pub seed: u64,
    pub vehicles: usize,
    pub routes: Vec<RouteResult>,
    pub mean: MeanScore,
    pub per_vehicle: Vec<VehicleMean>,
}

impl SuiteResult {
    pub fn new(suite: &str, cfg: &EpisodeConfig, routes: Vec<RouteResult>) -> Self {
        let all: Vec<RouteScore> = routes.iter().flat_map(|r| r.vehicles.iter().map(score_of)).collect();
        let mut per_vehicle = Vec::new();
        for id in 0..cfg.vehicles as u32 {
            let scores: Vec<RouteScore> =
                routes.iter().flat_map(|r| r.vehicles.iter().filter(|v| v.id == id).map(score_of)).collect();
            let m = mean_scores(&scores);
            per_vehicle.push(VehicleMean { id, ds: m.ds, rc: m.rc, is: m.is });
        }
        Self {
            suite: suite.to_string(),
            driver: cfg.driver,
            seed: cfg.seed,
            vehicles: cfg.vehicles,
            mean: mean_scores(&all),
            per_vehicle,
            routes,
        }
    }

    /// Mean over the vehicles of the routes selected by `hidden`.
    pub fn mean_where(&self, hidden: bool) -> MeanScore {
        let s: Vec<RouteScore> = self
            .routes
            .iter()
            .filter(|r| r.hidden_hazard == hidden)
            .flat_map(|r| r.vehicles.iter().map(score_of))
            .collect();
        mean_scores(&s)
    }
}

fn score_of(v: &VehicleResult) -> RouteScore {
    RouteScore { rc: v.rc, is: v.is, ds: v.ds, success: v.success }
}

/// Errors of running an episode.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("route `{route}`: {message}")]
    Setup { route: String, message: String },
    #[error(transparent)]
    Suite(#[from] crate::suite::SuiteError),
}

/// The world seed of a route: the run seed mixed with the route's name, so a route gets the
/// same world whether it runs alone or in any suite.
pub fn route_seed(seed: u64, route: &str) -> u64 {
    let name = laco_common::hash::fnv1a_bytes(route.as_bytes());
    seed.wrapping_mul(1_000_003) ^ name
}

/// Builds the world of a route for `cfg.vehicles` connected vehicles.
pub fn build_world(map: Arc<Map>, entry: &RouteEntry, cfg: &EpisodeConfig) -> Result<World, EpisodeError> {
    let err = |message: String| EpisodeError::Setup { route: entry.name.clone(), message };
    let routes = Suite::plan_vehicles(&map, entry, cfg.vehicles).map_err(|e| err(e.to_string()))?;
    let setup = WorldSetup {
        routes,
        scenarios: entry.scenarios.clone(),
        density: cfg.density,
        timing: cfg.timing,
        seed: route_seed(cfg.seed, &entry.name),
        protocol: cfg.protocol.clone(),
    };
    World::new(map, setup).map_err(|e| err(e.to_string()))
}

/// Called after every tick (rendering, recording).
pub trait TickObserver {
    fn on_tick(&mut self, world: &World, drivers: &[Box<dyn Driver>]);
}

impl TickObserver for () {
    fn on_tick(&mut self, _: &World, _: &[Box<dyn Driver>]) {}
}

/// Runs one route in this process until every vehicle has finished, each driven by what
/// `drivers` makes for it (privileged drivers get the ground truth, the others their sensor
/// frame). The multi-process run of a route is `laco_runtime::orchestrator::run_route`.
pub fn simulate_route(
    map: Arc<Map>,
    entry: &RouteEntry,
    cfg: &EpisodeConfig,
    drivers: &DriverFactory,
    observer: &mut dyn TickObserver,
) -> Result<RouteResult, EpisodeError> {
    let mut world = build_world(map, entry, cfg)?;
    // Scenarios may retime signals: the world's copy of the map is the one to drive by.
    let map = world.map.clone();
    let mut experts: Vec<Box<dyn Driver>> = (0..world.cavs.len())
        .map(drivers)
        .collect::<Result<_, _>>()
        .map_err(|e| EpisodeError::Setup { route: entry.name.clone(), message: e.to_string() })?;
    let max_ticks = world.cavs.iter().map(|c| c.criteria.route_timeout_s()).fold(0.0, f64::max) / cfg.timing.tick_s() + 10.0;
    let mut controls = vec![Control::STOP; world.cavs.len()];
    while !world.done() && (world.tick as f64) < max_ticks {
        let obs: Vec<_> = (0..world.cavs.len())
            .map(|i| if cfg.driver.privileged() { world.observe_nav(i) } else { world.observe(i, &cfg.rig) })
            .collect();
        for (i, expert) in experts.iter_mut().enumerate() {
            if !world.cavs[i].active() {
                controls[i] = Control::STOP;
                continue;
            }
            let truth = cfg.driver.privileged().then(|| world.objects());
            let shared: Vec<_> = if cfg.share_perception {
                obs.iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i && world.cavs[j].active())
                    .flat_map(|(_, o)| o.sensor.detections.iter().copied())
                    .collect()
            } else {
                Vec::new()
            };
            let input = DriverInput { obs: &obs[i], map: &map, route: &world.cavs[i].route, truth, shared: &shared };
            controls[i] = expert.drive(&input);
        }
        world.step(&controls);
        observer.on_tick(&world, &experts);
    }
    Ok(result_of(&world, entry, &cfg.protocol))
}

/// Scores every vehicle of a finished world.
pub fn result_of(world: &World, entry: &RouteEntry, protocol: &ScoringProtocol) -> RouteResult {
    let vehicles = world
        .cavs
        .iter()
        .map(|c| {
            let summary = c.summary();
            let sc = protocol.score(&summary);
            VehicleResult {
                id: c.id,
                ds: sc.ds,
                rc: sc.rc,
                is: sc.is,
                success: sc.success,
                termination: summary.termination,
                infractions: summary.infractions,
                outside_route_lanes_pct: summary.outside_route_lanes_pct,
                route_length_m: summary.route_length_m,
                duration_s: c.criteria.end_time.unwrap_or(world.time),
                events: c.criteria.events.clone(),
            }
        })
        .collect();
    let scenarios = world.scenarios.iter().map(|s| s.outcome()).collect();
    RouteResult { route: entry.name.clone(), hidden_hazard: entry.hidden_hazard(), vehicles, scenarios }
}

/// Runs a suite's routes on up to `jobs` threads; results come back in suite order.
pub fn simulate_suite(
    map: Arc<Map>,
    suite: &Suite,
    cfg: &EpisodeConfig,
    drivers: &DriverFactory,
    jobs: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<SuiteResult, EpisodeError> {
    let n = suite.routes.len();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<Result<RouteResult, EpisodeError>>>> = (0..n).map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..jobs.clamp(1, n.max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    if i >= n {
                        break;
                    }
                    let r = simulate_route(map.clone(), &suite.routes[i], cfg, drivers, &mut ());
                    if let Ok(mut slot) = results[i].lock() {
                        *slot = Some(r);
                    }
                    let d = done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
                    progress(d, n);
                }
            });
        }
    });
    let mut routes = Vec::with_capacity(n);
    for (i, slot) in results.into_iter().enumerate() {
        let r = slot.into_inner().ok().flatten().unwrap_or_else(|| {
            Err(EpisodeError::Setup { route: suite.routes[i].name.clone(), message: "worker thread failed".into() })
        })?;
        routes.push(r);
    }
    Ok(SuiteResult::new(&suite.name, cfg, routes))
}
