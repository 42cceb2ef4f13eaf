//! `laco sim`: run a route suite in one process with expert drivers and score it.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use laco_sim::episode::{EpisodeConfig, RouteResult, SuiteResult, TickObserver, simulate_route, simulate_suite};
use laco_sim::expert::DriverKind;
use laco_lab::render::{self, View};
use laco_sim::scoring::{ScoringPreset, ScoringProtocol};
use laco_sim::sensors::RigSpec;
use laco_sim::world::World;

use crate::inputs::{load_map, load_suite, load_vla};
use crate::output::{Progress, emit};

/// Arguments of `laco sim`.
#[derive(clap::Args, Debug)]
pub struct SimArgs {
    /// Route suite: full, quick, smoke, a suite .toml file, or generated:N:SEED (N routes
    /// of the training routes' generator).
    #[arg(long, default_value = "quick", conflicts_with = "scenario")]
    pub suite: String,
    /// A scenario file (a suite file, usually with one route).
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Driver: privileged (expert on ground truth), sensor (expert on its own sensor rig)
    /// or model (the driving model on its own sensor rig).
    #[arg(long, default_value = "privileged")]
    pub driver: DriverKind,
    /// The driving model's folder (config.json + model.safetensors) for --driver model
    /// (default: the model built into the binary).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Connected vehicles per route.
    #[arg(long, default_value_t = 2)]
    pub vehicles: usize,
    /// Seed of traffic, walkers and scenarios.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Sensor rig of the sensor driver: front, surround6, lidar360.
    #[arg(long, default_value = "front")]
    pub rig: String,
    /// Map file (default: the built-in town, config/maps/town05.toml).
    #[arg(long, value_name = "FILE")]
    pub map: Option<PathBuf>,
    /// Scoring protocol: paper, leaderboard-1.0, leaderboard-2.0.
    #[arg(long, default_value = "paper")]
    pub preset: ScoringPreset,
    /// Print the results as one JSON document.
    #[arg(long)]
    pub json: bool,
    /// Write top-down PNG frames into DIR (routes then run one after another).
    #[arg(long, value_name = "DIR")]
    pub render: Option<PathBuf>,
    /// With --render: a frame every N ticks (and at every infraction and at the end).
    #[arg(long, default_value_t = 50, value_name = "N")]
    pub render_every: u64,
    /// Routes run in parallel (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Only these routes of the suite (comma-separated names).
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub route: Vec<String>,
    /// Background vehicles.
    #[arg(long, default_value_t = 60)]
    pub traffic_vehicles: usize,
    /// Background pedestrians.
    #[arg(long, default_value_t = 60)]
    pub traffic_pedestrians: usize,
    /// Background cyclists.
    #[arg(long, default_value_t = 60)]
    pub traffic_cyclists: usize,
    /// Share of pedestrians and cyclists that jaywalk and cross on red.
    #[arg(long, default_value_t = 0.5)]
    pub rule_breakers: f64,
    /// Sensor and model drivers also get the other vehicles' detections of the same tick
    /// (ideal perception sharing in one process; `laco run` does it over a real channel).
    #[arg(long)]
    pub share_perception: bool,
}

pub fn run(args: SimArgs) -> Result<ExitCode> {
    if args.vehicles == 0 || args.vehicles > 32 {
        bail!("--vehicles must be 1 to 32, got {}", args.vehicles);
    }
    let rig = RigSpec::named(&args.rig)
        .with_context(|| format!("--rig: unknown rig `{}` (expected one of {})", args.rig, RigSpec::NAMES.join(", ")))?;
    let map = load_map(args.map.as_ref())?;
    let source = match &args.scenario {
        Some(p) => p.display().to_string(),
        None => args.suite.clone(),
    };
    let mut suite = load_suite(&source, &map)?;
    if !args.route.is_empty() {
        for name in &args.route {
            if !suite.routes.iter().any(|r| &r.name == name) {
                bail!("--route: suite `{}` has no route `{name}`", suite.name);
            }
        }
        suite.routes.retain(|r| args.route.contains(&r.name));
    }
    if !(0.0..=1.0).contains(&args.rule_breakers) {
        bail!("--rule-breakers must be a share in [0, 1], got {}", args.rule_breakers);
    }
    let cfg = EpisodeConfig {
        driver: args.driver,
        rig,
        vehicles: args.vehicles,
        seed: args.seed,
        protocol: ScoringProtocol::preset(args.preset),
        share_perception: args.share_perception,
        density: laco_sim::world::Density {
            vehicles: args.traffic_vehicles,
            pedestrians: args.traffic_pedestrians,
            cyclists: args.traffic_cyclists,
            rule_breaker_share: args.rule_breakers,
        },
        ..EpisodeConfig::default()
    };
    let model = match args.driver {
        DriverKind::Model => Some(std::sync::Arc::new(load_vla(args.model.as_deref())?)),
        _ => None,
    };
    let experts = laco_sim::expert::experts(args.driver);
    let model_drivers = model.map(|m| laco_agent::drive::model_drivers(m, cfg.rig.clone()));
    let drivers: &laco_sim::driver::DriverFactory = match &model_drivers {
        Some(f) => f,
        None => &experts,
    };
    let result = match &args.render {
        Some(dir) => {
            std::fs::create_dir_all(dir).with_context(|| format!("--render: cannot create {}", dir.display()))?;
            let mut routes = Vec::new();
            for r in &suite.routes {
                let mut obs = Renderer { dir: dir.clone(), route: r.name.clone(), every: args.render_every.max(1), rig: cfg.rig.clone(), events: 0, error: None };
                routes.push(simulate_route(map.clone(), r, &cfg, drivers, &mut obs)?);
                if let Some(e) = obs.error {
                    bail!("--render: {e}");
                }
            }
            SuiteResult::new(&suite.name, &cfg, routes)
        }
        None => {
            let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let progress = Progress::new(suite.routes.len() as u64, "routes");
            let r = simulate_suite(map.clone(), &suite, &cfg, drivers, jobs, &|done, total| progress.set(done as u64, total as u64))?;
            progress.finish();
            r
        }
    };
    let text = if args.json { serde_json::to_string_pretty(&result)? + "\n" } else { table(&result) };
    emit(&text)
}

fn infractions_text(v: &laco_sim::episode::VehicleResult) -> String {
    let parts: Vec<String> = v.infractions.iter().filter(|(_, n)| *n > 0).map(|(k, n)| format!("{}={n}", k.key())).collect();
    if parts.is_empty() { "-".into() } else { parts.join(",") }
}

/// The human-readable results table.
pub fn table(r: &SuiteResult) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let _ = writeln!(o, "suite {}  driver {:?}  seed {}  vehicles {}", r.suite, r.driver, r.seed, r.vehicles);
    let _ = writeln!(o, "{:<8} {:<6} {:>3} {:>7} {:>7} {:>6}  {:<16} infractions", "route", "hidden", "V", "DS", "RC", "IS", "termination");
    for route in &r.routes {
        route_rows(&mut o, route);
    }
    let _ = writeln!(o, "mean (all vehicles, all routes): DS {:.2}  RC {:.2}  IS {:.3}", r.mean.ds, r.mean.rc, r.mean.is);
    for v in &r.per_vehicle {
        let _ = writeln!(o, "  V{}: DS {:.2}  RC {:.2}  IS {:.3}", v.id, v.ds, v.rc, v.is);
    }
    if r.routes.iter().any(|x| x.hidden_hazard) {
        let h = r.mean_where(true);
        let _ = writeln!(o, "  routes with hidden hazards: DS {:.2}  RC {:.2}  IS {:.3}", h.ds, h.rc, h.is);
    }
    if r.routes.iter().any(|x| !x.hidden_hazard) {
        let h = r.mean_where(false);
        let _ = writeln!(o, "  other routes:               DS {:.2}  RC {:.2}  IS {:.3}", h.ds, h.rc, h.is);
    }
    o
}

fn route_rows(o: &mut String, route: &RouteResult) {
    use std::fmt::Write;
    for sc in &route.scenarios {
        let when = sc.triggered_at_s.map_or("not triggered".to_string(), |t| format!("triggered at {t:.1} s"));
        let _ = writeln!(o, "{:<8} scenario {} (V{}): {when}", route.route, sc.kind, sc.vehicle);
    }
    for v in &route.vehicles {
        let _ = writeln!(
            o,
            "{:<8} {:<6} {:>3} {:>7.2} {:>7.2} {:>6.3}  {:<16} {}",
            route.route,
            if route.hidden_hazard { "yes" } else { "no" },
            format!("V{}", v.id),
            v.ds,
            v.rc,
            v.is,
            v.termination.key(),
            infractions_text(v)
        );
        for e in &v.events {
            let _ = writeln!(
                o,
                "{:>18} t={:>6.1}s {} at ({:.1}, {:.1}){}",
                "",
                e.time_s,
                e.kind.key(),
                e.position[0],
                e.position[1],
                e.other.map(|o| format!(" with {o:?}")).unwrap_or_default()
            );
        }
    }
}

/// Writes frames while a route runs.
struct Renderer {
    dir: PathBuf,
    route: String,
    every: u64,
    rig: RigSpec,
    events: usize,
    error: Option<String>,
}

impl TickObserver for Renderer {
    fn on_tick(&mut self, world: &World, _drivers: &[Box<dyn laco_sim::driver::Driver>]) {
        if self.error.is_some() {
            return;
        }
        let events: usize = world.cavs.iter().map(|c| c.criteria.events.len()).sum();
        let new_event = events > self.events;
        self.events = events;
        if !(world.tick % self.every == 0 || new_event || world.done()) {
            return;
        }
        let frames: Vec<_> = (0..world.cavs.len())
            .map(|i| world.cavs[i].active().then(|| world.observe(i, &self.rig).sensor))
            .collect();
        let Some(pix) = render::frame(world, &frames, View::around_cavs(world, 120.0, 6.0)) else { return };
        let path = self.dir.join(format!("{}_t{:05}.png", self.route, world.tick));
        if let Err(e) = render::save(&pix, &path) {
            self.error = Some(e.to_string());
        }
    }
}
