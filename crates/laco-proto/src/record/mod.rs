//! Episode recordings (`laco run --record DIR`): one MCAP file per route,
//! `DIR/<route>.mcap`, for Foxglove and `laco render` ([`mcap`]). While the route runs the
//! processes write it as JSON lines into `DIR/<route>/`, which the orchestrator turns into
//! the MCAP file once the route is scored and then removes (`--record-jsonl` keeps it; a
//! route that fails before its score keeps it too):
//!
//! * `session.json`: the session the processes ran (map, route, episode, seed, mode): with
//!   it, the simulator's deterministic world can be rebuilt.
//! * `ticks.jsonl`: one [`TickRecord`] per line and tick, written by the simulator: time,
//!   every connected vehicle's pose, speed, whether it drives, what its sensor detects
//!   (per class, and the nearest), its driver's decision, its agent's receive counters and
//!   the control it applied; and the other road users near them (class, pose, size,
//!   whether it is a scenario's hazard).
//! * `v2v.jsonl`: one [`V2vRecord`] per line and (message, receiver), written by the
//!   orchestrator: when it was sent, its size, what the channel did with it and when it
//!   became readable.
//!
//! `laco render` replays the session with the recorded controls (checking every pose
//! against the record) and draws frames with the V2V deliveries of each tick, from the
//! MCAP file or such a folder.

pub mod mcap;

use std::io::{BufRead, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use laco_sim::actors::{ActorClass, ActorRef, Control};
use laco_sim::driver::Decision;
use laco_sim::error::FileError;
use laco_sim::world::World;

pub const SESSION: &str = "session.json";
pub const TICKS: &str = "ticks.jsonl";
pub const V2V: &str = "v2v.jsonl";

/// One connected vehicle at one tick.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CavRecord {
    pub id: u32,
    pub pose: [f64; 3],
    pub speed: f64,
    pub active: bool,
    /// Objects its sensor detects: vehicles, pedestrians, cyclists.
    pub detected: [u32; 3],
    /// Distance to the nearest detected road user, m.
    pub nearest_m: Option<f64>,
    /// How many of the detected objects are a scenario's hazard actors (the walker behind the
    /// kiosk, the red-light runner): a tick where V1 has some and V0 none is a moment only
    /// the collaborator can warn about. Absent in older recordings.
    #[serde(default)]
    pub hazards: u32,
    /// The control applied after this tick's observation (`None` once inactive).
    pub control: Option<[f64; 3]>,
    /// Length and width, m. Absent in older recordings.
    #[serde(default)]
    pub size: Option<[f64; 2]>,
    /// What its driver decided this tick, before the controller (`None` once inactive, or
    /// where the driver cannot say). Absent in older recordings.
    #[serde(default)]
    pub decision: Option<Decision>,
    /// Its agent's receive counters so far (`None` once inactive). Absent in older
    /// recordings.
    #[serde(default)]
    pub comm: Option<CommRecord>,
}

/// Payloads addressed to one vehicle so far, as its agent counted them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CommRecord {
    /// Checked and fused.
    pub accepted: u64,
    /// Rejected as corrupt.
    pub rejected: u64,
    /// Permitted but never held (its buffer overflowed).
    pub missing: u64,
}

/// What an agent sent with its control of a tick, besides the control.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AgentReport {
    pub decision: Option<Decision>,
    pub comm: CommRecord,
}

/// Colour of connected vehicle `i`, in frames and in the MCAP scene.
pub fn cav_color(i: usize) -> (u8, u8, u8) {
    const C: [(u8, u8, u8); 6] = [(255, 140, 0), (40, 200, 60), (160, 80, 220), (0, 170, 170), (230, 60, 60), (200, 200, 0)];
    C[i % C.len()]
}

/// Road users this far from a connected vehicle are recorded (m): the scene a viewer
/// around the vehicles shows (`laco render`'s default view spans 120 m).
pub const OBJECT_RADIUS_M: f64 = 80.0;

/// A road user other than the connected vehicles at one tick (within [`OBJECT_RADIUS_M`]
/// of one).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectRecord {
    /// `vehicle<i>` (background, parked and scenario vehicles), `walker<i>` or `static<i>`.
    pub id: String,
    /// `vehicle`, `pedestrian`, `cyclist` or `static`.
    pub class: String,
    pub pose: [f64; 3],
    /// Length and width, m.
    pub size: [f64; 2],
    /// One of a scenario's hazard actors.
    pub hazard: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TickRecord {
    pub tick: u64,
    pub time_s: f64,
    pub cavs: Vec<CavRecord>,
    /// Every other road user within [`OBJECT_RADIUS_M`] of a connected vehicle. Absent in
    /// older recordings.
    #[serde(default)]
    pub objects: Vec<ObjectRecord>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct V2vRecord {
    /// Tick it was sent in.
    pub tick: u64,
    pub sender: u32,
    pub receiver: u32,
    pub seq: u64,
    pub bytes: u64,
    /// deliver, out_of_range, lost, expired.
    pub fate: String,
    /// First tick the receiver may read it (deliveries only).
    pub at_tick: Option<u64>,
    pub latency_ms: f64,
}

/// A tick's record from the world (before it steps), the controls about to be applied
/// and what the agents reported with them.
pub fn tick_record(world: &World, detections: &[Vec<laco_sim::actors::ObjectState>], controls: &[Control], reports: &[AgentReport]) -> TickRecord {
    let cavs = world
        .cavs
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let p = c.state.pose;
            let dets = detections.get(i).map(Vec::as_slice).unwrap_or(&[]);
            let count = |k: ActorClass| dets.iter().filter(|o| o.class == k).count() as u32;
            let nearest_m = dets.iter().map(|o| (o.pos() - p.pos()).norm()).min_by(f64::total_cmp);
            let hazards = dets.iter().filter(|o| world.scenarios.iter().any(|s| s.actors.contains(&o.id))).count() as u32;
            CavRecord {
                id: i as u32,
                pose: [p.x, p.y, p.yaw],
                speed: c.state.speed,
                active: c.active(),
                detected: [count(ActorClass::Vehicle), count(ActorClass::Pedestrian), count(ActorClass::Cyclist)],
                nearest_m,
                hazards,
                control: c.active().then(|| controls.get(i).map(|c| [c.steer, c.throttle, c.brake])).flatten(),
                size: Some([c.params.length, c.params.width]),
                decision: c.active().then(|| reports.get(i).and_then(|r| r.decision)).flatten(),
                comm: c.active().then(|| reports.get(i).map(|r| r.comm)).flatten(),
            }
        })
        .collect();
    let near = |o: &laco_sim::actors::ObjectState| world.cavs.iter().any(|c| (o.pos() - c.state.pose.pos()).norm() <= OBJECT_RADIUS_M);
    // Centimetres and milliradians: what a viewer shows, at a tenth of the file size.
    let round = |v: f64, q: f64| (v * q).round() / q;
    let objects = world
        .objects()
        .iter()
        .filter(|o| near(o))
        .filter_map(|o| {
            let id = match o.id {
                ActorRef::Cav(_) => return None,
                ActorRef::Vehicle(k) => format!("vehicle{k}"),
                ActorRef::Walker(k) => format!("walker{k}"),
                ActorRef::Static(k) => format!("static{k}"),
            };
            let class = match o.class {
                ActorClass::Vehicle => "vehicle",
                ActorClass::Pedestrian => "pedestrian",
                ActorClass::Cyclist => "cyclist",
                ActorClass::Static => "static",
            };
            let hazard = world.scenarios.iter().any(|s| s.actors.contains(&o.id));
            Some(ObjectRecord { id, class: class.into(), pose: [round(o.pose.x, 100.0), round(o.pose.y, 100.0), round(o.pose.yaw, 1000.0)], size: o.size, hazard })
        })
        .collect();
    TickRecord { tick: world.tick, time_s: world.time, cavs, objects }
}

/// Appends JSON lines to a file.
pub struct LineWriter {
    out: std::io::BufWriter<std::fs::File>,
    path: std::path::PathBuf,
}

impl LineWriter {
    pub fn create(path: &Path) -> Result<LineWriter, FileError> {
        let f = std::fs::File::create(path).map_err(|e| FileError::new(path, format!("cannot create: {e}")))?;
        Ok(LineWriter { out: std::io::BufWriter::new(f), path: path.to_path_buf() })
    }

    pub fn write<T: Serialize>(&mut self, v: &T) -> Result<(), FileError> {
        let line = serde_json::to_string(v).map_err(|e| FileError::new(&self.path, e.to_string()))?;
        writeln!(self.out, "{line}").map_err(|e| FileError::new(&self.path, e.to_string()))
    }

    pub fn finish(mut self) -> Result<(), FileError> {
        self.out.flush().map_err(|e| FileError::new(&self.path, e.to_string()))
    }
}

/// Reads a JSON-lines file; a bad line is an error naming the file and line.
pub fn read_lines<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<T>, FileError> {
    let f = std::fs::File::open(path).map_err(|e| FileError::new(path, format!("cannot open: {e}")))?;
    let at = |i: usize, message: String| FileError { path: path.to_path_buf(), line: Some(i + 1), message };
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|e| at(i, e.to_string()))?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(serde_json::from_str(&line).map_err(|e| at(i, e.to_string()))?);
    }
    Ok(out)
}
