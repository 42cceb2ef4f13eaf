//! What a run writes with `--out DIR`: the run's JSON report, its full configuration, and
//! one `results.json` per vehicle in the layout of the CARLA leaderboard's results files
//! (`_checkpoint.records[]` with `scores.score_route` / `score_penalty` / `score_composed`,
//! `infractions` as lists of descriptions, `meta`, and a `global_record` of the means).

use std::path::Path;

use serde_json::{Value, json};

use crate::error::RunError;
use crate::orchestrator::{RunOptions, RunReport};

fn status(t: laco_sim::scoring::Termination) -> &'static str {
    use laco_sim::scoring::Termination::*;
    match t {
        Completed => "Completed",
        RouteDeviation => "Failed - Agent deviated from the route",
        Blocked => "Failed - Agent got blocked",
        CommTimeout => "Failed - Agent took too long to set up",
        AgentCrashed => "Failed - Agent crashed",
        RouteTimeout => "Failed - Simulation timed out",
    }
}

fn leaderboard_key(kind: laco_sim::scoring::InfractionKind) -> &'static str {
    use laco_sim::scoring::InfractionKind::*;
    match kind {
        CollisionPedestrian => "collisions_pedestrian",
        CollisionVehicle => "collisions_vehicle",
        CollisionStatic => "collisions_layout",
        RedLight => "red_light",
        StopSign => "stop_infraction",
        ScenarioTimeout => "scenario_timeouts",
        YieldEmergency => "yield_emergency_vehicle_infractions",
    }
}

/// The leaderboard-style results of vehicle `id`.
pub fn leaderboard_results(report: &RunReport, id: u32) -> Value {
    let mut records = Vec::new();
    let (mut ds, mut rc, mut is, mut k) = (0.0, 0.0, 0.0, 0.0);
    for (index, route) in report.routes.iter().enumerate() {
        let Some(v) = route.vehicles.iter().find(|v| v.result.id == id) else { continue };
        let r = &v.result;
        let mut infractions = serde_json::Map::new();
        for kind in laco_sim::scoring::InfractionKind::ALL {
            let events: Vec<Value> = r
                .events
                .iter()
                .filter(|e| e.kind == kind)
                .map(|e| json!(format!("{} at t={:.1}s, (x={:.1}, y={:.1})", kind.key(), e.time_s, e.position[0], e.position[1])))
                .collect();
            infractions.insert(leaderboard_key(kind).into(), Value::Array(events));
        }
        infractions.insert("outside_route_lanes".into(), json!([format!("{:.2} % of the distance", r.outside_route_lanes_pct)]));
        records.push(json!({
            "route_id": route.route,
            "index": index,
            "status": status(r.termination),
            "infractions": infractions,
            "scores": {"score_route": r.rc, "score_penalty": r.is, "score_composed": r.ds},
            "meta": {"route_length": r.route_length_m, "duration_game": r.duration_s, "duration_system": route.wall_s},
            "comm": v.comm,
        }));
        ds += r.ds;
        rc += r.rc;
        is += r.is;
        k += 1.0;
    }
    let k = if k > 0.0 { k } else { 1.0 };
    json!({
        "_checkpoint": {
            "global_record": {
                "index": -1,
                "route_id": -1,
                "status": "Finished",
                "scores": {"score_composed": ds / k, "score_route": rc / k, "score_penalty": is / k},
            },
            "progress": [records.len(), records.len()],
            "records": records,
        },
        "entry_status": "Finished",
        "eligible": true,
        "values": [format!("{:.3}", ds / k), format!("{:.3}", rc / k), format!("{:.3}", is / k)],
        "labels": ["Avg. driving score", "Avg. route completion", "Avg. infraction penalty"],
        "vehicle": format!("V{id}"),
    })
}

/// Writes the report, the configuration and every vehicle's leaderboard results under `dir`.
pub fn write_out(dir: &Path, report: &RunReport, opts: &RunOptions) -> Result<(), RunError> {
    let io = |what: &Path, e: std::io::Error| RunError::Io { what: what.display().to_string(), source: e };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let write = |name: &str, v: &Value| -> Result<(), RunError> {
        let p = dir.join(name);
        let text = serde_json::to_string_pretty(v).map_err(|e| RunError::Setup(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| io(&p, e))
    };
    write("run.json", &serde_json::to_value(report).map_err(|e| RunError::Setup(e.to_string()))?)?;
    write("config.json", &serde_json::to_value(opts).map_err(|e| RunError::Setup(e.to_string()))?)?;
    for id in 0..opts.episode.vehicles as u32 {
        let sub = dir.join(format!("V{id}"));
        std::fs::create_dir_all(&sub).map_err(|e| io(&sub, e))?;
        let p = sub.join("results.json");
        let text = serde_json::to_string_pretty(&leaderboard_results(report, id)).map_err(|e| RunError::Setup(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| io(&p, e))?;
    }
    Ok(())
}
