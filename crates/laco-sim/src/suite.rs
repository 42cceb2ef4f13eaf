//! Route suites (`config/routes/*.toml`): routes with their scenarios and the
//! layout of the connected vehicles.
//!
//! A suite file either lists routes (`[[route]]`) or picks a subset of another
//! suite (`subset_of = "full"`, `routes = [...]`). A scenario file given with
//! `--scenario` has the same form (usually with one route).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::{ConfigDoc, ConfigError};
use crate::map::Map;
use crate::route::{Route, RouteSpec, RouteStart};
use crate::scenario::ScenarioSpec;

/// Suites built into the binary: (name, file text).
pub const BUILTIN: [(&str, &str); 3] = [
    ("full", include_str!("../../../config/routes/full.toml")),
    ("quick", include_str!("../../../config/routes/quick.toml")),
    ("smoke", include_str!("../../../config/routes/smoke.toml")),
];

/// Spacing between connected vehicles that share a lane (the benchmark's 12 m).
pub const SPACING_M: f64 = 12.0;

/// How the connected vehicles beyond V0 are placed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// V1 12 m ahead of V0 in its lane sharing V0's later route; further vehicles
    /// alternate behind and ahead, then in the neighbouring lane.
    #[default]
    SameLaneAhead,
    /// V1 comes the other way into V0's first junction, in the kerb lane.
    Oncoming,
    /// V1 comes into V0's first junction from the cross street on V0's left (inner lane).
    CrossStreet,
    /// V1 comes into V0's first junction from the cross street on V0's right (kerb lane).
    CrossStreetRight,
}

/// A connected vehicle with a route of its own.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleEntry {
    pub index: usize,
    pub start: RouteStart,
    pub turns: Vec<crate::map::Turn>,
    pub end_m: f64,
}

/// A route of a suite.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteEntry {
    pub name: String,
    pub start: RouteStart,
    pub turns: Vec<crate::map::Turn>,
    pub end_m: f64,
    #[serde(default)]
    pub layout: Layout,
    /// Whether a hazard on this route is hidden from a vehicle it threatens but visible to
    /// another; defaults to whether any scenario is of a hiding kind.
    #[serde(default)]
    pub hidden_hazard: Option<bool>,
    #[serde(default, rename = "scenario")]
    pub scenarios: Vec<ScenarioSpec>,
    /// Vehicles with their own routes (overrides the layout for these indices).
    #[serde(default, rename = "vehicle")]
    pub vehicles: Vec<VehicleEntry>,
    /// Free text: what the route tests.
    #[serde(default)]
    pub note: String,
}

impl RouteEntry {
    pub fn spec(&self) -> RouteSpec {
        RouteSpec { start: self.start.clone(), turns: self.turns.clone(), end_m: self.end_m }
    }

    pub fn hidden_hazard(&self) -> bool {
        self.hidden_hazard.unwrap_or_else(|| self.scenarios.iter().any(|s| s.hides_hazard()))
    }

    /// The route spec of connected vehicle `k` under this route's layout.
    pub fn vehicle_spec(&self, map: &Map, k: usize) -> Result<RouteSpec, SuiteError> {
        self.spec_of(map, k).map_err(SuiteError::Plan)
    }

    fn spec_of(&self, map: &Map, k: usize) -> Result<RouteSpec, String> {
        if let Some(v) = self.vehicles.iter().find(|v| v.index == k) {
            return Ok(RouteSpec { start: v.start.clone(), turns: v.turns.clone(), end_m: v.end_m });
        }
        let base = self.spec();
        if k == 0 {
            return Ok(base);
        }
        match self.layout {
            Layout::SameLaneAhead => same_lane_slot(map, &base, k),
            Layout::Oncoming | Layout::CrossStreet | Layout::CrossStreetRight if k == 1 => {
                let node = map.junction_at(base.start.junction).ok_or("start junction is not on the map")?;
                let heading = base.start.arm.opposite();
                let arm = match self.layout {
                    Layout::Oncoming => heading,
                    Layout::CrossStreet => heading.left(),
                    _ => heading.right(),
                };
                let Some(road) = node.arms[arm.index()] else {
                    return Err(format!("layout {:?} needs a {:?} arm at the first junction", self.layout, arm));
                };
                let mut start = base.start.clone();
                start.arm = arm;
                // Oncoming and from the right: the kerb lane; from the left: the inner lane
                // (the cross-street hazards use the other one).
                start.lane = if self.layout == Layout::CrossStreet { 0 } else { map.roads[road].lanes_per_dir - 1 };
                // Straight on where the junction allows it, else the turn away from V0's path.
                let straight = map.approach_lane(node.id, arm, start.lane).is_some_and(|l| {
                    map.lanes[l].next.iter().any(|&c| map.lanes[c].turn() == Some(crate::map::Turn::Straight))
                });
                let turn = if straight {
                    crate::map::Turn::Straight
                } else if self.layout == Layout::CrossStreetRight {
                    crate::map::Turn::Right
                } else {
                    crate::map::Turn::Left
                };
                Ok(RouteSpec { start, turns: vec![turn], end_m: base.end_m })
            }
            // Further vehicles of these layouts line up behind V0.
            Layout::Oncoming | Layout::CrossStreet | Layout::CrossStreetRight => same_lane_slot(map, &base, k),
        }
    }
}

/// Slot k ≥ 1 of the same-lane layout: +12, −12, +24, −24, ... m along V0's lane, then the
/// neighbouring lanes; when the 12 m slots run out, gaps are filled down to 8 m spacing.
fn same_lane_slot(map: &Map, base: &RouteSpec, k: usize) -> Result<RouteSpec, String> {
    let node = map.junction_at(base.start.junction).ok_or("start junction is not on the map")?;
    let road = node.arms[base.start.arm.index()].ok_or("start arm has no road")?;
    let lanes = map.roads[road].lanes_per_dir;
    let len = map.approach_lane(node.id, base.start.arm, 0).map_or(0.0, |l| map.lanes[l].path.len());
    // At least 20 m before the stop line (room to change lanes) and on the road.
    let fits = |ahead: f64| {
        let d = base.start.distance_m - ahead;
        (20.0..=len - 3.0).contains(&d)
    };
    let mut taken: Vec<(usize, f64)> = vec![(base.start.lane, 0.0)];
    for spacing in [SPACING_M, 8.0] {
        for shift in 0..lanes {
            let lane = (base.start.lane + shift) % lanes;
            let mut offsets = vec![0.0];
            for m in 1..=12 {
                offsets.push(m as f64 * spacing);
                offsets.push(-(m as f64) * spacing);
            }
            for ahead in offsets {
                let clear = taken.iter().all(|&(l, a)| l != lane || (a - ahead).abs() >= 7.5);
                if clear && fits(ahead) {
                    taken.push((lane, ahead));
                }
            }
        }
    }
    let &(lane, ahead) = taken
        .get(k)
        .ok_or_else(|| format!("no room for vehicle {k} on the start road; give it a [[route.vehicle]] entry"))?;
    let mut start = base.start.clone();
    start.lane = lane;
    start.distance_m = base.start.distance_m - ahead;
    Ok(RouteSpec { start, turns: base.turns.clone(), end_m: base.end_m })
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SuiteFile {
    name: String,
    #[serde(default)]
    description: String,
    #[serde(default)]
    subset_of: Option<String>,
    #[serde(default)]
    routes: Vec<String>,
    #[serde(default, rename = "route")]
    route: Vec<RouteEntry>,
}

/// A loaded suite.
#[derive(Clone, Debug)]
pub struct Suite {
    pub name: String,
    pub description: String,
    pub routes: Vec<RouteEntry>,
}

/// Errors of suite loading.
#[derive(Debug, thiserror::Error)]
pub enum SuiteError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("unknown suite `{0}` (built in: full, quick, smoke; or give a .toml file)")]
    Unknown(String),
    /// A route whose connected vehicles cannot be placed or planned on the map.
    #[error("{0}")]
    Plan(String),
}

impl Suite {
    /// A built-in suite by name, or a suite file by path.
    pub fn load(name_or_path: &str, map: &Map) -> Result<Suite, SuiteError> {
        if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            let doc = ConfigDoc::from_text(format!("config/routes/{name_or_path}.toml"), *text);
            return Self::from_doc(&doc, map);
        }
        let p = Path::new(name_or_path);
        if p.extension().is_some_and(|e| e == "toml") || p.exists() {
            return Self::from_doc(&ConfigDoc::read(p)?, map);
        }
        Err(SuiteError::Unknown(name_or_path.to_string()))
    }

    pub fn from_doc(doc: &ConfigDoc, map: &Map) -> Result<Suite, SuiteError> {
        let file: SuiteFile = doc.parse()?;
        let routes = match &file.subset_of {
            Some(parent) => {
                if !file.route.is_empty() {
                    return Err(doc.error("route", "a subset suite lists route names in `routes`, not [[route]] tables").into());
                }
                let text = BUILTIN
                    .iter()
                    .find(|(n, _)| n == parent)
                    .map(|(_, t)| *t)
                    .ok_or_else(|| doc.error("subset_of", format!("unknown suite `{parent}`")))?;
                let parent_doc = ConfigDoc::from_text(format!("config/routes/{parent}.toml"), text);
                let parent = Self::from_doc(&parent_doc, map)?;
                let mut out = Vec::new();
                for (k, name) in file.routes.iter().enumerate() {
                    let r = parent
                        .routes
                        .iter()
                        .find(|r| &r.name == name)
                        .ok_or_else(|| doc.error(format!("routes[{k}]"), format!("no route `{name}` in suite `{}`", parent.name)))?;
                    out.push(r.clone());
                }
                out
            }
            None => {
                if !file.routes.is_empty() {
                    return Err(doc.error("routes", "`routes` lists names only together with `subset_of`").into());
                }
                file.route
            }
        };
        if routes.is_empty() {
            return Err(doc.error("", "the suite has no routes").into());
        }
        let suite = Suite { name: file.name, description: file.description, routes };
        suite.validate(doc, map, file.subset_of.is_some())?;
        Ok(suite)
    }

    /// Plans every route of every default vehicle, so errors show before anything runs.
    fn validate(&self, doc: &ConfigDoc, map: &Map, subset: bool) -> Result<(), ConfigError> {
        for (k, r) in self.routes.iter().enumerate() {
            let field = |f: &str| if subset { format!("routes[{k}]") } else { format!("route[{k}].{f}") };
            if self.routes[..k].iter().any(|o| o.name == r.name) {
                return Err(doc.error(field("name"), format!("duplicate route name `{}`", r.name)));
            }
            Route::plan(map, &r.spec()).map_err(|e| doc.error(field(&e.field), e.message))?;
            for (j, v) in r.vehicles.iter().enumerate() {
                let spec = RouteSpec { start: v.start.clone(), turns: v.turns.clone(), end_m: v.end_m };
                Route::plan(map, &spec).map_err(|e| doc.error(field(&format!("vehicle[{j}].{}", e.field)), e.message))?;
            }
        }
        Ok(())
    }

    /// Plans the routes of `n` connected vehicles on route `r`.
    pub fn plan_vehicles(map: &Map, r: &RouteEntry, n: usize) -> Result<Vec<Route>, SuiteError> {
        (0..n)
            .map(|k| {
                let spec = r.vehicle_spec(map, k)?;
                Route::plan(map, &spec).map_err(|e| SuiteError::Plan(format!("vehicle {k}: {}: {}", e.field, e.message)))
            })
            .collect()
    }
}
