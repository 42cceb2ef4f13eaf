//! Per-tick decisions of a driving model beside the experts', on one route of a suite: what
//! the model decides, what the sensor expert decides on the same sensor frame (and the same
//! shared detections), and what the privileged expert decides, with the expert's reason.
//! The model drives; the experts only decide. Lines are printed every `--every` ticks, and
//! every second tick where the model and the sensor expert disagree on stopping or a
//! scripted hazard is within 30 m (ground truth, shown for reading only); infractions are
//! printed as they happen. `lead` is the stop point behind the lead the features give
//! (`features::lead`, or `features::tracked_lead` for a `laco-world-v9` model: its gap less
//! the standstill distance), `-` where they find none.
//!
//! ```sh
//! cargo run --release -p laco-lab --example trace -- --model DIR --route r03 --seed 3 [--share-perception] [--suite quick] [--every 50]
//! ```
//!
//! `--suite generated:N:SEED` takes the routes `laco run --suite generated:N:SEED` drives
//! (named `gen0` …). `--route` takes a comma-separated list, or `all`. At the end a table
//! sums, per reason the sensor expert gives, how often the model agrees with it on
//! stopping, how far its stop point lies beyond the expert's where the expert stops within
//! 6 m, and how much faster its desired speed is, with a row `(cautious)` for the ticks
//! where the expert slows down for caution whatever binds it (laco-sim's
//! `PlanTrace::cautious`), two lines on whether the features hold the lead the expert stops
//! behind (by the v6-v8 rule and by the v9 one, whatever the model's layout), one on
//! whether they hold the kerb walker the expert slows for (v10's rule, likewise), and a
//! line on where the model stands still while the expert
//! would drive off (spells of 2 s or more, by what the expert had stopped for just before:
//! a light that turned green, a served stop sign, a lead that left); `--summary` prints
//! only that table.
//!
//! ```sh
//! cargo run --release -p laco-lab --example trace -- --model DIR --suite generated:20:77 --seed 11 --route all --summary
//! ```

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::sync::Arc;

use laco_lab::dataset::motion_label;
use laco_agent::drive::{ModelDriver, control_for};
use laco_model::vla::Motion;
use laco_sim::actors::vehicle::Control;
use laco_sim::driver::{Driver, DriverInput};
use laco_sim::episode::{EpisodeConfig, build_world};
use laco_sim::expert::{DriverKind, Expert};
use laco_sim::map::Map;
use laco_sim::suite::{RouteEntry, Suite};

struct Args {
    model: Option<String>,
    suite: String,
    route: String,
    seed: u64,
    share: bool,
    every: u64,
    summary: bool,
}

const USAGE: &str = "usage: trace [--model DIR] --route NAME[,NAME…]|all [--suite quick|generated:N:SEED] [--seed N] [--share-perception] [--every TICKS] [--summary]";

fn parse(mut it: impl Iterator<Item = String>) -> Result<Args, String> {
    let mut a = Args { model: None, suite: "quick".into(), route: String::new(), seed: 0, share: false, every: 50, summary: false };
    while let Some(flag) = it.next() {
        let mut value = |name: &str| it.next().ok_or_else(|| format!("{name} needs a value"));
        match flag.as_str() {
            "--model" => a.model = Some(value("--model")?),
            "--suite" => a.suite = value("--suite")?,
            "--route" => a.route = value("--route")?,
            "--seed" => a.seed = value("--seed")?.parse().map_err(|e| format!("--seed: {e}"))?,
            "--every" => a.every = value("--every")?.parse::<u64>().map_err(|e| format!("--every: {e}"))?.max(1),
            "--share-perception" => a.share = true,
            "--summary" => a.summary = true,
            other => return Err(format!("unknown argument `{other}`")),
        }
    }
    if a.route.is_empty() {
        return Err("--route is required".into());
    }
    Ok(a)
}

fn fmt(m: &Motion) -> String {
    format!("v{:4.1} s{:>5} l{:4.1}", m.v_des, m.stop_m.map_or("-".into(), |s| format!("{s:.1}")), m.lead_mps)
}

/// Per reason of the sensor expert: how the model's decisions compare with its.
#[derive(Default)]
struct Tally {
    ticks: usize,
    /// Both stop, or neither.
    stop_agree: usize,
    /// Ticks where the expert stops within [`NEAR_M`], and the model stops too.
    near: usize,
    near_stop: usize,
    /// Sum of (model − expert) stop point over `near_stop`.
    near_err: f64,
    /// Sum of (model − expert) desired speed.
    v_err: f64,
}

/// A stop point this close counts as "at the line".
const NEAR_M: f32 = 6.0;

/// Whether the features' lead ([`laco_agent::features::lead`]) and the sensor expert's stop
/// behind a leader say the same, at stop points within [`NEAR_M`]: the model can only copy
/// a lead its inputs hold.
#[derive(Default)]
struct LeadCheck {
    /// Ticks where the expert stops behind a leader within `NEAR_M`.
    expert: usize,
    /// Of those, where the features' stop point behind their lead is within 2 m of it (both
    /// clamped at 0, as the label and the root field are).
    matched: usize,
    /// Of the others: the features hold no lead, their stop point is nearer, farther.
    none: usize,
    nearer: usize,
    farther: usize,
    /// Ticks where the features' stop point behind their lead is within `NEAR_M`.
    features: usize,
    /// Of those, where the expert stops within `NEAR_M` for any reason.
    expert_stops: usize,
}

impl LeadCheck {
    fn add(&mut self, features: Option<f64>, expert: &Motion, reason: &str) {
        let e = expert.stop_m.filter(|&e| e < NEAR_M);
        if let Some(e) = e.filter(|_| reason == "leader") {
            self.expert += 1;
            match features.map(|f| f.max(0.0) - f64::from(e)) {
                None => self.none += 1,
                Some(d) if d.abs() < 2.0 => self.matched += 1,
                Some(d) if d < 0.0 => self.nearer += 1,
                Some(_) => self.farther += 1,
            }
        }
        if features.is_some_and(|f| f < f64::from(NEAR_M)) {
            self.features += 1;
            self.expert_stops += usize::from(e.is_some());
        }
    }
}

/// Whether the v10 kerb cap ([`laco_agent::features::kerb_walker`]) holds the speed the
/// sensor expert slows to for a walker at the kerb.
#[derive(Default)]
struct KerbCheck {
    /// Ticks where the expert's reason is `kerb`.
    expert: usize,
    /// Of those, where the features hold a kerb walker, and where its cap is within 0.5
    /// m/s of the expert's desired speed.
    seen: usize,
    matched: usize,
    /// Ticks where the features hold a kerb walker.
    features: usize,
    /// Of those, where the expert's desired speed is at most the cap + 0.5 m/s.
    expert_slow: usize,
}

impl KerbCheck {
    fn add(&mut self, cap: Option<f64>, expert: &Motion, reason: &str) {
        let v = f64::from(expert.v_des);
        if reason == "kerb" {
            self.expert += 1;
            self.seen += usize::from(cap.is_some());
            self.matched += usize::from(cap.is_some_and(|c| (c - v).abs() <= 0.5));
        }
        if let Some(c) = cap {
            self.features += 1;
            self.expert_slow += usize::from(v <= c + 0.5);
        }
    }
}

/// Shorter spells of standing where the expert would go are not counted (a start's reaction).
const SPELL_S: f64 = 2.0;

/// Standing still while the sensor expert would go: spells of at least [`SPELL_S`], by the
/// expert's reason on the tick before each spell began (what the ego had stopped for).
#[derive(Default)]
struct Standing {
    /// Per vehicle: the spell under way (its start, the reason before it) and the
    /// expert's reason on the vehicle's previous tick.
    open: Vec<(Option<(f64, String)>, String)>,
    /// Per reason: seconds and spells.
    after: BTreeMap<String, (f64, usize)>,
}

impl Standing {
    fn tick(&mut self, vehicle: usize, t: f64, stands: bool, reason: &str) {
        if self.open.len() <= vehicle {
            self.open.resize(vehicle + 1, (None, String::new()));
        }
        let (spell, before) = &mut self.open[vehicle];
        match (stands, spell.take()) {
            (true, None) => *spell = Some((t, before.clone())),
            (true, open) => *spell = open,
            (false, Some((t0, why))) => Self::close(&mut self.after, t - t0, why),
            (false, None) => {}
        }
        *before = reason.to_string();
    }

    /// Closes the spells still open at the end of a route at `t`.
    fn end_route(&mut self, t: f64) {
        for (spell, _) in self.open.drain(..) {
            if let Some((t0, why)) = spell {
                Self::close(&mut self.after, t - t0, why);
            }
        }
    }

    fn close(after: &mut BTreeMap<String, (f64, usize)>, secs: f64, why: String) {
        if secs >= SPELL_S {
            let e = after.entry(why).or_default();
            e.0 += secs;
            e.1 += 1;
        }
    }
}

impl Tally {
    fn add(&mut self, model: &Motion, expert: &Motion) {
        self.ticks += 1;
        // The expert "stops" as its label reads: a stop point within the head's horizon.
        let expert_stops = expert.stop_m.is_some_and(|e| e < laco_model::vla::STOP_HORIZON_M);
        self.stop_agree += usize::from(model.stop_m.is_some() == expert_stops);
        self.v_err += f64::from(model.v_des - expert.v_des);
        if let Some(e) = expert.stop_m.filter(|&e| e < NEAR_M) {
            self.near += 1;
            if let Some(m) = model.stop_m {
                self.near_stop += 1;
                self.near_err += f64::from(m - e);
            }
        }
    }
}

fn run(a: Args) -> Result<(), String> {
    let map = Arc::new(Map::default_map().map_err(|e| format!("map: {e}"))?);
    let routes = match a.suite.strip_prefix("generated:").map(|rest| rest.split_once(':').map(|(n, seed)| (n.parse::<usize>(), seed.parse::<u64>()))) {
        Some(Some((Ok(n), Ok(seed)))) => laco_lab::dataset::random_routes(&map, n, seed),
        Some(_) => return Err(format!("suite {}: expected generated:N:SEED", a.suite)),
        None => Suite::load(&a.suite, &map).map_err(|e| format!("suite {}: {e}", a.suite))?.routes,
    };
    let chosen: Vec<&RouteEntry> = if a.route == "all" {
        routes.iter().collect()
    } else {
        a.route.split(',').map(|name| routes.iter().find(|r| r.name == name).ok_or_else(|| format!("suite {} has no route {name}", a.suite))).collect::<Result<_, _>>()?
    };
    let vla = Arc::new(laco_agent::drive::load_model(a.model.as_deref().map(std::path::Path::new)).map_err(|e| e.to_string())?);
    let mut tally: BTreeMap<String, Tally> = BTreeMap::new();
    let mut infractions: BTreeMap<String, usize> = BTreeMap::new();
    let mut standing = Standing::default();
    let mut leads = [LeadCheck::default(), LeadCheck::default()];
    let mut kerb = KerbCheck::default();
    for entry in chosen {
        if chosen_many(&a) && !a.summary {
            println!("# route {}", entry.name);
        }
        trace_route(&a, map.clone(), entry, &vla, &mut tally, &mut infractions, &mut standing, &mut leads, &mut kerb)?;
    }
    println!("sensor expert's reason | ticks | stop agrees | stops < {NEAR_M} m: model stops, its point beyond the expert's (m) | desired speed, model − expert (m/s)");
    for (why, t) in &tally {
        let near = if t.near_stop > 0 { format!("{:.2}", t.near_err / t.near_stop as f64) } else { "-".into() };
        println!("{why:>13} | {:5} | {:5.1} % | {:4} of {:4}, {near:>6} | {:+.2}", t.ticks, 100.0 * t.stop_agree as f64 / t.ticks as f64, t.near_stop, t.near, t.v_err / t.ticks as f64);
    }
    println!("infractions: {}", infractions.iter().map(|(k, n)| format!("{k} {n}")).collect::<Vec<_>>().join(", "));
    let (secs, spells) = standing.after.values().fold((0.0, 0), |(s, n), &(a, b)| (s + a, n + b));
    let after: Vec<String> = standing.after.iter().map(|(why, (s, n))| format!("{why} {s:.1} s ({n})")).collect();
    let pct = |a: usize, b: usize| if b > 0 { format!("{:.1} %", 100.0 * a as f64 / b as f64) } else { "-".into() };
    for (rule, leads) in ["v6-v8 (features::lead)", "v9 (features::tracked_lead)"].iter().zip(&leads) {
        println!(
            "lead in the features, {rule}: where the expert stops behind a leader within {NEAR_M} m, the features' stop point is within 2 m of its at {} of {} ticks (of the others: no lead {}, nearer {}, farther {}); where the features' is within {NEAR_M} m, the expert stops within {NEAR_M} m at {} of {}",
            pct(leads.matched, leads.expert),
            leads.expert,
            leads.none,
            leads.nearer,
            leads.farther,
            pct(leads.expert_stops, leads.features),
            leads.features
        );
    }
    println!(
        "kerb walker in the features, v10 (features::kerb_walker): where the expert slows for a walker at the kerb, the features hold one at {} of {} ticks, their cap within 0.5 m/s of the expert's desired speed at {}; where they hold one, the expert's desired speed is at most the cap + 0.5 m/s at {} of {}",
        pct(kerb.seen, kerb.expert),
        kerb.expert,
        pct(kerb.matched, kerb.expert),
        pct(kerb.expert_slow, kerb.features),
        kerb.features
    );
    println!("standing while the sensor expert would go, spells of {SPELL_S} s or more: {secs:.1} s in {spells}; by the expert's reason before: {}", after.join(", "));
    Ok(())
}

fn chosen_many(a: &Args) -> bool {
    a.route == "all" || a.route.contains(',')
}

/// Drives `entry` with the model, printing its decisions beside the experts' and adding
/// them to `tally` (by the sensor expert's reason), its infractions to `infractions` and
/// where it stands while the expert would go to `standing`.
fn trace_route(
    a: &Args,
    map: Arc<Map>,
    entry: &RouteEntry,
    vla: &Arc<laco_model::vla::Vla>,
    tally: &mut BTreeMap<String, Tally>,
    infractions: &mut BTreeMap<String, usize>,
    standing: &mut Standing,
    leads: &mut [LeadCheck; 2],
    kerb: &mut KerbCheck,
) -> Result<(), String> {
    let cfg = EpisodeConfig { driver: DriverKind::Sensor, seed: a.seed, share_perception: a.share, ..EpisodeConfig::default() };
    let mut world = build_world(map, entry, &cfg).map_err(|e| format!("route {}: {e}", entry.name))?;
    let map = world.map.clone();
    let n = world.cavs.len();
    let mut models: Vec<ModelDriver> = (0..n).map(|_| ModelDriver::new(vla.clone(), cfg.rig.clone())).collect();
    let mut sensor: Vec<Expert> = (0..n).map(|_| Expert::new(DriverKind::Sensor)).collect();
    let mut privileged: Vec<Expert> = (0..n).map(|_| Expert::new(DriverKind::Privileged)).collect();
    let mut controls = vec![Control::STOP; n];
    // What each vehicle remembers, for the v9 lead (the model driver keeps its own).
    let mut memories = vec![laco_agent::features::EgoMemory::default(); n];
    let layout = laco_agent::features::Layout::of(vla);
    let max_ticks = world.cavs.iter().map(|c| c.criteria.route_timeout_s()).fold(0.0, f64::max) / cfg.timing.tick_s() + 10.0;
    let mut events_seen = vec![0usize; n];
    while !world.done() && (world.tick as f64) < max_ticks {
        let obs: Vec<_> = (0..n).map(|i| world.observe(i, &cfg.rig)).collect();
        let nav: Vec<_> = (0..n).map(|i| world.observe_nav(i)).collect();
        for i in 0..n {
            if !world.cavs[i].active() {
                controls[i] = Control::STOP;
                continue;
            }
            let shared: Vec<_> = if a.share {
                obs.iter().enumerate().filter(|&(j, _)| j != i && world.cavs[j].active()).flat_map(|(_, o)| o.sensor.detections.iter().copied()).collect()
            } else {
                Vec::new()
            };
            let m = models[i].decide_with_shared(&obs[i], &shared).map_err(|e| format!("route {} vehicle {i} at tick {}: {e}", entry.name, world.tick))?;
            let route = &world.cavs[i].route;
            sensor[i].drive(&DriverInput { obs: &obs[i], map: &map, route, truth: None, shared: &shared });
            privileged[i].drive(&DriverInput { obs: &nav[i], map: &map, route, truth: Some(world.objects()), shared: &[] });
            let (s, p) = (motion_label(&sensor[i].trace), motion_label(&privileged[i].trace));
            tally.entry(sensor[i].reason().to_string()).or_default().add(&m, &s);
            if sensor[i].trace.cautious {
                tally.entry("(cautious)".into()).or_default().add(&m, &s);
            }
            controls[i] = control_for(&obs[i], &m);
            let stands = laco_lab::dataset::drives_off(obs[i].speed, f64::from(s.acc)) && controls[i].throttle == 0.0;
            standing.tick(i, world.time, stands, sensor[i].reason());
            memories[i].update(&obs[i]);
            let stop_behind = |l: laco_agent::features::Lead| l.gap_m - l.standstill_m;
            let by_rule = [laco_agent::features::lead(&obs[i]).map(stop_behind), laco_agent::features::tracked_lead(&obs[i], &memories[i]).map(stop_behind)];
            for (check, lead) in leads.iter_mut().zip(by_rule) {
                check.add(lead, &s, sensor[i].reason());
            }
            // The kerb walker from what the ego remembers of its own detections and this
            // tick's shared ones, as training's late-fusion frames have it (the sensor
            // expert also remembers the shared ones, so with --share-perception the two
            // differ once a collaborator has lost sight of a walker).
            let mut known = obs[i].clone();
            known.sensor.detections.extend(shared.iter().copied());
            kerb.add(laco_agent::features::kerb_walker(&known, &memories[i]).map(|k| k.cap_mps), &s, sensor[i].reason());
            // The lead of the model's own layout (the v6-v8 rule for layouts without one).
            let feature_lead = by_rule[usize::from(layout.lead_tracked)];
            let me = obs[i].pose.pos();
            let hazard = world.objects().iter().filter(|o| o.threat.is_some()).map(|o| (o.pose.pos() - me).norm()).fold(f64::INFINITY, f64::min);
            let notable = (m.stop_m.is_some() != s.stop_m.is_some() || hazard < 30.0) && world.tick % 2 == 0;
            if !a.summary && (world.tick % a.every == 0 || notable) {
                let lead = feature_lead.map_or("-".into(), |l| format!("{l:.1}"));
                println!(
                    "t{:5.1} V{i} speed {:4.1} hazard {:5.1} m lead {lead:>5} | model {} | sensor {} [{}] | privileged {} [{}]",
                    world.time,
                    obs[i].speed,
                    hazard,
                    fmt(&m),
                    fmt(&s),
                    sensor[i].reason(),
                    fmt(&p),
                    privileged[i].reason()
                );
            }
        }
        world.step(&controls);
        for (i, c) in world.cavs.iter().enumerate() {
            for e in &c.criteria.events[events_seen[i]..] {
                *infractions.entry(format!("{:?}", e.kind)).or_default() += 1;
                if !a.summary {
                    println!("  infraction V{i} at t{:.1}: {:?} (other: {:?})", e.time_s, e.kind, e.other);
                }
            }
            events_seen[i] = c.criteria.events.len();
        }
    }
    standing.end_route(world.time);
    Ok(())
}

fn main() -> ExitCode {
    match parse(std::env::args().skip(1)).and_then(run) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("trace: {e}\n{USAGE}");
            ExitCode::FAILURE
        }
    }
}
