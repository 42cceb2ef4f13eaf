//! A route's recording as one MCAP file (`DIR/<route>.mcap`), which Foxglove opens without
//! plugins: every channel is JSON with a JSON Schema, and the poses use Foxglove's own
//! schema names, so its 3D, plot and raw-message panels read them.
//!
//! | topic | schema | one message per |
//! |---|---|---|
//! | `/scene` | `foxglove.SceneUpdate` | the map once (lanes, stop lines, crosswalks, buildings); then per tick every vehicle and road user as a box coloured by class (scenario hazards red, connected vehicles in their colours), each connected vehicle's sensor coverage (one fan per camera, in its colour) and a line from sender to receiver for every V2V message readable at that tick, coloured by its fate |
//! | `/tf` | `foxglove.FrameTransforms` | tick: every vehicle's frame `cav<id>` in `map` |
//! | `/cav<id>/pose` | `foxglove.PoseInFrame` | tick: the vehicle's pose in `map` |
//! | `/cav<id>/state` | `laco.CavState` | tick: speed, driving, detections, applied control |
//! | `/cav<id>/decision` | `laco.Decision` | tick it drives, where its driver says: desired speed, stop distance, followed speed, lateral shift |
//! | `/cav<id>/comm` | `laco.CommCounters` | tick it drives: payloads its agent accepted, rejected as corrupt, and found missing so far |
//! | `/v2v` | `laco.V2vEvent` | message and receiver, at its send tick: size, fate, readable tick, latency |
//! | `/score` | `laco.RouteScore` | once, at the last tick: the route's result |
//!
//! The session every process ran is attached as `session.json` (and the route's name and
//! mode are the file's `laco` metadata). Log times are simulation time (tick × tick
//! length) in nanoseconds, so a replay in Foxglove runs at the simulation's pace.

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use serde::Serialize;
use serde_json::{Value, json};

use laco_sim::error::FileError;

use super::{CavRecord, SESSION, TICKS, TickRecord, V2V, V2vRecord, read_lines};
use crate::session::Session;

/// The topics of a route's MCAP file for `vehicles` connected vehicles, in file order.
pub fn topics(vehicles: usize) -> Vec<String> {
    let mut t = vec!["/scene".to_string(), "/tf".to_string()];
    for v in 0..vehicles {
        t.push(format!("/cav{v}/pose"));
        t.push(format!("/cav{v}/state"));
        t.push(format!("/cav{v}/decision"));
        t.push(format!("/cav{v}/comm"));
    }
    t.extend(["/v2v".to_string(), "/score".to_string()]);
    t
}

/// Writes the recording in `dir` (`session.json`, `ticks.jsonl`, `v2v.jsonl`) and the
/// route's `score` to `out`. A recording that cannot be read is named by file and line.
pub fn write_route(dir: &Path, score: &impl Serialize, out: &Path) -> Result<(), FileError> {
    let session_path = dir.join(SESSION);
    let session_text = std::fs::read_to_string(&session_path).map_err(|e| FileError::new(&session_path, format!("cannot read: {e}")))?;
    let session = Session::parse(&session_text, &session_path).map_err(|e| FileError::new(&session_path, e.to_string()))?;
    let ticks: Vec<TickRecord> = read_lines(&dir.join(TICKS))?;
    let v2v: Vec<V2vRecord> = read_lines(&dir.join(V2V))?;
    let score = serde_json::to_value(score).map_err(|e| FileError::new(out, format!("the route's score: {e}")))?;
    let file = std::fs::File::create(out).map_err(|e| FileError::new(out, format!("cannot create: {e}")))?;
    let fail = |e: ::mcap::McapError| FileError::new(out, e.to_string());
    let mut w = RouteWriter::new(BufWriter::new(file), session.episode.vehicles).map_err(fail)?;
    let tick_s = session.episode.timing.tick_s();
    let ns = |tick: u64| (tick as f64 * tick_s * 1e9).round() as u64;
    let map = session.load_map().map_err(|e| FileError::new(&session_path, format!("its map: {e}")))?;
    let m = map_message(&map);
    w.put(&m.topic, m.log_time, &m.body).map_err(fail)?;
    // The messages each tick shows: deliveries when they become readable, the others when sent.
    let mut shown: BTreeMap<u64, Vec<&V2vRecord>> = BTreeMap::new();
    for m in &v2v {
        shown.entry(m.at_tick.unwrap_or(m.tick)).or_default().push(m);
    }
    for t in &ticks {
        let messages = shown.get(&t.tick).map_or(&[][..], Vec::as_slice);
        for m in tick_messages(t, messages, &session.episode.rig, ns(t.tick)) {
            w.put(&m.topic, m.log_time, &m.body).map_err(fail)?;
        }
    }
    for m in &v2v {
        let m = v2v_message(m, ns(m.tick));
        w.put(&m.topic, m.log_time, &m.body).map_err(fail)?;
    }
    w.put("/score", ns(ticks.last().map_or(0, |t| t.tick)), &score).map_err(fail)?;
    let meta = BTreeMap::from([
        ("route".to_string(), session.route.name.clone()),
        ("comm".to_string(), session.comm.name().to_string()),
        ("seed".to_string(), session.episode.seed.to_string()),
        ("run_id".to_string(), session.run_id.clone()),
    ]);
    w.out.write_metadata(&::mcap::records::Metadata { name: "laco".into(), metadata: meta }).map_err(fail)?;
    w.out
        .attach(&::mcap::Attachment { log_time: 0, create_time: 0, name: SESSION.into(), media_type: "application/json".into(), data: session_text.into_bytes().into() })
        .map_err(fail)?;
    w.out.finish().map_err(fail)?;
    Ok(())
}

/// A route's recording as read back from its MCAP file.
#[derive(Clone, Debug)]
pub struct Recording {
    pub session: Session,
    /// Per tick every connected vehicle (from `/cav<id>/pose` and `/cav<id>/state`); the
    /// other road users are not read back.
    pub ticks: Vec<TickRecord>,
    pub v2v: Vec<V2vRecord>,
}

/// Reads what `laco render` replays from a route's MCAP file: the attached session, every
/// vehicle's pose and state per tick, the V2V events. A file that is not such a recording
/// is named with what is missing or malformed.
pub fn read_route(path: &Path) -> Result<Recording, FileError> {
    let bytes = std::fs::read(path).map_err(|e| FileError::new(path, format!("cannot read: {e}")))?;
    let bad = |m: String| FileError::new(path, m);
    let summary = ::mcap::Summary::read(&bytes).map_err(|e| bad(e.to_string()))?.ok_or_else(|| bad("no MCAP summary (not written to the end?)".into()))?;
    let index = summary.attachment_indexes.iter().find(|a| a.name == SESSION).ok_or_else(|| bad(format!("no {SESSION} attached: not a laco recording")))?;
    let attached = ::mcap::read::attachment(&bytes, index).map_err(|e| bad(e.to_string()))?;
    let text = std::str::from_utf8(&attached.data).map_err(|e| bad(format!("the attached {SESSION}: {e}")))?;
    let session = Session::parse(text, path).map_err(|e| bad(format!("the attached {SESSION}: {e}")))?;
    let tick_s = session.episode.timing.tick_s();
    let mut ticks: BTreeMap<u64, BTreeMap<u32, CavRecord>> = BTreeMap::new();
    let mut v2v = Vec::new();
    for m in ::mcap::MessageStream::new(&bytes).map_err(|e| bad(e.to_string()))? {
        let m = m.map_err(|e| bad(e.to_string()))?;
        let topic = m.channel.topic.as_str();
        let at = |e: String| bad(format!("{topic}, message {}: {e}", m.sequence));
        let body: Value = serde_json::from_slice(&m.data).map_err(|e| at(e.to_string()))?;
        if topic == "/v2v" {
            v2v.push(serde_json::from_value::<V2vRecord>(body).map_err(|e| at(e.to_string()))?);
            continue;
        }
        let Some((id, kind)) = topic.strip_prefix("/cav").and_then(|r| r.split_once('/')) else { continue };
        let id: u32 = id.parse().map_err(|_| at("not a vehicle's topic".into()))?;
        // Log times are ticks of simulation time.
        let tick = (m.log_time as f64 / (tick_s * 1e9)).round() as u64;
        let c = ticks.entry(tick).or_default().entry(id).or_insert_with(|| blank(id));
        match kind {
            "pose" => {
                let p = &body["pose"];
                let (x, y) = (p["position"]["x"].as_f64(), p["position"]["y"].as_f64());
                let (z, w) = (p["orientation"]["z"].as_f64(), p["orientation"]["w"].as_f64());
                let (Some(x), Some(y), Some(z), Some(w)) = (x, y, z, w) else { return Err(at("a pose without position or orientation".into())) };
                c.pose = [x, y, 2.0 * z.atan2(w)];
            }
            "state" => state_into(c, &body).map_err(at)?,
            "decision" => c.decision = Some(serde_json::from_value(body).map_err(|e| at(e.to_string()))?),
            "comm" => c.comm = Some(serde_json::from_value(body).map_err(|e| at(e.to_string()))?),
            _ => {}
        }
    }
    let ticks = ticks.into_iter().map(|(tick, cavs)| TickRecord { tick, time_s: tick as f64 * tick_s, cavs: cavs.into_values().collect(), objects: Vec::new() }).collect();
    Ok(Recording { session, ticks, v2v })
}

fn blank(id: u32) -> CavRecord {
    CavRecord { id, pose: [0.0; 3], speed: 0.0, active: false, detected: [0; 3], nearest_m: None, hazards: 0, control: None, size: None, decision: None, comm: None }
}

/// A `/cav<id>/state` message into `c`.
fn state_into(c: &mut CavRecord, body: &Value) -> Result<(), String> {
    let num = |k: &str| body[k].as_f64().ok_or_else(|| format!("no `{k}`"));
    c.speed = num("speed")?;
    c.active = body["active"].as_bool().ok_or("no `active`")?;
    let d = &body["detected"];
    let count = |k: &str| d[k].as_u64().map(|n| n as u32).ok_or_else(|| format!("no `detected.{k}`"));
    c.detected = [count("vehicles")?, count("pedestrians")?, count("cyclists")?];
    c.nearest_m = body["nearest_m"].as_f64();
    c.hazards = body["hazards"].as_u64().unwrap_or(0) as u32;
    c.control = match &body["control"] {
        Value::Null => None,
        k => match (k["steer"].as_f64(), k["throttle"].as_f64(), k["brake"].as_f64()) {
            (Some(steer), Some(throttle), Some(brake)) => Some([steer, throttle, brake]),
            _ => return Err("a control without steer, throttle or brake".into()),
        },
    };
    c.size = serde_json::from_value(body["size"].clone()).unwrap_or(None);
    Ok(())
}

/// The channels of one file and a sequence number per channel.
struct RouteWriter<W: Write + Seek> {
    out: ::mcap::Writer<W>,
    channels: BTreeMap<String, u16>,
    counts: BTreeMap<String, u64>,
}

impl<W: Write + Seek> RouteWriter<W> {
    fn new(out: W, vehicles: usize) -> ::mcap::McapResult<Self> {
        let mut out = ::mcap::Writer::new(out)?;
        let mut schemas = BTreeMap::new();
        let mut ids = BTreeMap::new();
        for c in channels(vehicles) {
            let schema = match schemas.get(c.schema_name) {
                Some(&id) => id,
                None => {
                    let id = out.add_schema(c.schema_name, "jsonschema", c.schema.as_bytes())?;
                    schemas.insert(c.schema_name, id);
                    id
                }
            };
            ids.insert(c.topic.clone(), out.add_channel(schema, &c.topic, "json", &BTreeMap::new())?);
        }
        Ok(RouteWriter { out, channels: ids, counts: BTreeMap::new() })
    }

    /// One message on `topic` (a topic the file does not have is skipped).
    fn put(&mut self, topic: &str, log_time: u64, msg: &Value) -> ::mcap::McapResult<()> {
        let Some(&channel_id) = self.channels.get(topic) else { return Ok(()) };
        let n = self.counts.entry(topic.to_string()).or_insert(0);
        let header = ::mcap::records::MessageHeader { channel_id, sequence: *n as u32, log_time, publish_time: log_time };
        *n += 1;
        self.out.write_to_known_channel(&header, msg.to_string().as_bytes())
    }
}

fn timestamp(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn position(c: &CavRecord) -> Value {
    json!({"x": c.pose[0], "y": c.pose[1], "z": 0.0})
}

/// The yaw as a quaternion about the z axis.
fn orientation(c: &CavRecord) -> Value {
    let h = c.pose[2] / 2.0;
    json!({"x": 0.0, "y": 0.0, "z": h.sin(), "w": h.cos()})
}

/// One message of a route's recording, in the MCAP file or live: its topic, its log time
/// (simulation time, ns) and its JSON body.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    pub topic: String,
    pub log_time: u64,
    pub body: Value,
}

impl Message {
    fn new(topic: impl Into<String>, log_time: u64, body: Value) -> Message {
        Message { topic: topic.into(), log_time, body }
    }
}

/// One channel of a route's recording: its topic and its schema (a JSON Schema, as text).
#[derive(Clone, Debug)]
pub struct Channel {
    pub topic: String,
    pub schema_name: &'static str,
    pub schema: String,
}

/// The channels of a route with `vehicles` connected vehicles, in [`topics`] order.
pub fn channels(vehicles: usize) -> Vec<Channel> {
    let schemas = schemas_json();
    topics(vehicles)
        .into_iter()
        .map(|topic| {
            let schema_name = match topic.as_str() {
                "/scene" => "foxglove.SceneUpdate",
                "/tf" => "foxglove.FrameTransforms",
                "/v2v" => "laco.V2vEvent",
                "/score" => "laco.RouteScore",
                t if t.ends_with("/pose") => "foxglove.PoseInFrame",
                t if t.ends_with("/decision") => "laco.Decision",
                t if t.ends_with("/comm") => "laco.CommCounters",
                _ => "laco.CavState",
            };
            let schema = schemas.iter().find(|(n, _)| *n == schema_name).map(|(_, v)| v.to_string()).unwrap_or_default();
            Channel { topic, schema_name, schema }
        })
        .collect()
}

/// The map as the first `/scene` message (kept by the viewer: lifetime 0).
pub fn map_message(map: &laco_sim::map::Map) -> Message {
    Message::new("/scene", 0, scene::map_update(map))
}

/// A V2V event on `/v2v` at `ns` (its send tick).
pub fn v2v_message(m: &V2vRecord, ns: u64) -> Message {
    Message::new("/v2v", ns, serde_json::to_value(m).unwrap_or(Value::Null))
}

/// The messages of one tick at `ns`: the scene (with `shown`, the V2V messages readable at
/// this tick, and each vehicle's coverage by `rig`), the frames, and per connected vehicle
/// its pose, state, decision and receive counters (the last two where recorded).
pub fn tick_messages(t: &TickRecord, shown: &[&V2vRecord], rig: &laco_sim::sensors::RigSpec, ns: u64) -> Vec<Message> {
    let stamp = timestamp(ns);
    let mut out = vec![Message::new("/scene", ns, scene::tick_update(t, shown, rig, ns))];
    let transforms: Vec<Value> = t
        .cavs
        .iter()
        .map(|c| json!({"timestamp": stamp, "parent_frame_id": "map", "child_frame_id": format!("cav{}", c.id), "translation": position(c), "rotation": orientation(c)}))
        .collect();
    out.push(Message::new("/tf", ns, json!({ "transforms": transforms })));
    for c in &t.cavs {
        out.push(Message::new(format!("/cav{}/pose", c.id), ns, json!({"timestamp": stamp, "frame_id": "map", "pose": {"position": position(c), "orientation": orientation(c)}})));
        let state = json!({
            "tick": t.tick, "time_s": t.time_s, "speed": c.speed, "active": c.active,
            "detected": {"vehicles": c.detected[0], "pedestrians": c.detected[1], "cyclists": c.detected[2]},
            "nearest_m": c.nearest_m, "hazards": c.hazards, "size": c.size,
            "control": c.control.map(|[steer, throttle, brake]| json!({"steer": steer, "throttle": throttle, "brake": brake})),
        });
        out.push(Message::new(format!("/cav{}/state", c.id), ns, state));
        if let Some(d) = &c.decision {
            out.push(Message::new(format!("/cav{}/decision", c.id), ns, serde_json::to_value(d).unwrap_or(Value::Null)));
        }
        if let Some(k) = &c.comm {
            out.push(Message::new(format!("/cav{}/comm", c.id), ns, serde_json::to_value(k).unwrap_or(Value::Null)));
        }
    }
    out
}

/// Each schema's name and its JSON Schema.
fn schemas_json() -> Vec<(&'static str, Value)> {
    let num = json!({"type": "number"});
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}}});
    let vec3 = json!({"type": "object", "properties": {"x": num, "y": num, "z": num}});
    let quat = json!({"type": "object", "properties": {"x": num, "y": num, "z": num, "w": num}});
    let transform = json!({"type": "object", "properties": {
        "timestamp": time, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": vec3, "rotation": quat}});
    let color = json!({"type": "object", "properties": {"r": num, "g": num, "b": num, "a": num}});
    let pose = json!({"type": "object", "properties": {"position": vec3, "orientation": quat}});
    let cube = json!({"type": "object", "properties": {"pose": pose, "size": vec3, "color": color}});
    let line = json!({"type": "object", "properties": {
        "type": {"type": "integer", "description": "0 line strip, 1 line loop, 2 line list"}, "pose": pose, "thickness": num,
        "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": vec3}, "color": color,
        "colors": {"type": "array", "items": color}, "indices": {"type": "array", "items": {"type": "integer"}}}});
    let entity = json!({"type": "object", "properties": {
        "timestamp": time, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": time,
        "frame_locked": {"type": "boolean"}, "metadata": {"type": "array"}, "arrows": {"type": "array"},
        "cubes": {"type": "array", "items": cube}, "spheres": {"type": "array"}, "cylinders": {"type": "array"},
        "lines": {"type": "array", "items": line}, "triangles": {"type": "array"}, "texts": {"type": "array"}, "models": {"type": "array"}}});
    vec![
        ("foxglove.SceneUpdate", json!({"title": "foxglove.SceneUpdate", "type": "object", "properties": {
            "deletions": {"type": "array"}, "entities": {"type": "array", "items": entity}}})),
        ("foxglove.FrameTransforms", json!({"title": "foxglove.FrameTransforms", "type": "object", "properties": {"transforms": {"type": "array", "items": transform}}})),
        ("foxglove.PoseInFrame", json!({"title": "foxglove.PoseInFrame", "type": "object", "properties": {
            "timestamp": time, "frame_id": {"type": "string"},
            "pose": {"type": "object", "properties": {"position": vec3, "orientation": quat}}}})),
        ("laco.CavState", json!({"title": "laco.CavState", "description": "A connected vehicle at one tick", "type": "object", "properties": {
            "tick": {"type": "integer"}, "time_s": num, "speed": {"type": "number", "description": "m/s"},
            "active": {"type": "boolean", "description": "still driving"},
            "detected": {"type": "object", "properties": {"vehicles": {"type": "integer"}, "pedestrians": {"type": "integer"}, "cyclists": {"type": "integer"}}},
            "nearest_m": {"type": ["number", "null"], "description": "distance to the nearest detected road user, m"},
            "hazards": {"type": "integer", "description": "detected actors of a scenario's hazard"},
            "control": {"type": ["object", "null"], "properties": {"steer": num, "throttle": num, "brake": num}},
            "size": {"type": ["array", "null"], "items": num, "description": "length and width, m"}}})),
        ("laco.Decision", json!({"title": "laco.Decision", "description": "What a driver decided at one tick, before its controller", "type": "object", "properties": {
            "v_des": {"type": "number", "description": "desired free speed, m/s"},
            "stop_m": {"type": ["number", "null"], "description": "where the front must come to rest, m ahead; null: nothing to stop for"},
            "lead_mps": {"type": "number", "description": "speed of what is followed, m/s"},
            "shift_m": {"type": "number", "description": "lateral shift of the pursuit point, left positive, m"}}})),
        ("laco.CommCounters", json!({"title": "laco.CommCounters", "description": "Payloads addressed to one vehicle so far, as its agent counted them", "type": "object", "properties": {
            "accepted": {"type": "integer", "description": "checked and fused"},
            "rejected": {"type": "integer", "description": "rejected as corrupt"},
            "missing": {"type": "integer", "description": "permitted but never held (its buffer overflowed)"}}})),
        ("laco.V2vEvent", json!({"title": "laco.V2vEvent", "description": "One V2V message at one receiver", "type": "object", "properties": {
            "tick": {"type": "integer", "description": "tick it was sent in"}, "sender": {"type": "integer"}, "receiver": {"type": "integer"},
            "seq": {"type": "integer"}, "bytes": {"type": "integer"},
            "fate": {"type": "string", "enum": ["deliver", "out_of_range", "lost", "expired"]},
            "at_tick": {"type": ["integer", "null"], "description": "first tick the receiver may read it"},
            "latency_ms": num}})),
        ("laco.RouteScore", json!({"title": "laco.RouteScore", "description": "The route's result: every vehicle's score", "type": "object"})),
    ]
}

/// The `/scene` channel's entities (`foxglove.SceneUpdate`).
mod scene {
    use serde_json::{Value, json};

    use super::super::{TickRecord, V2vRecord};
    use laco_sim::map::Map;
    use laco_sim::sensors::RigSpec;

    /// How thick a stop line is drawn, m.
    pub(crate) const STOP_LINE_M: f64 = 0.4;

    fn rgba(r: f64, g: f64, b: f64, a: f64) -> Value {
        json!({"r": r, "g": g, "b": b, "a": a})
    }

    fn at(x: f64, y: f64, z: f64, yaw: f64) -> Value {
        json!({"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": (yaw / 2.0).sin(), "w": (yaw / 2.0).cos()}})
    }

    fn cube(x: f64, y: f64, yaw: f64, size: [f64; 3], color: Value) -> Value {
        json!({"pose": at(x, y, size[2] / 2.0, yaw), "size": {"x": size[0], "y": size[1], "z": size[2]}, "color": color})
    }

    fn line(points: &[[f64; 2]], z: f64, thickness: f64, color: Value) -> Value {
        let points: Vec<Value> = points.iter().map(|p| json!({"x": p[0], "y": p[1], "z": z})).collect();
        json!({"type": 0, "pose": at(0.0, 0.0, 0.0, 0.0), "thickness": thickness, "scale_invariant": false, "points": points, "color": color, "colors": [], "indices": []})
    }

    fn entity(id: &str, ns: u64, cubes: Vec<Value>, lines: Vec<Value>) -> Value {
        json!({
            "timestamp": super::timestamp(ns), "frame_id": "map", "id": id, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false,
            "metadata": [], "arrows": [], "cubes": cubes, "spheres": [], "cylinders": [], "lines": lines, "triangles": [], "texts": [], "models": [],
        })
    }

    /// The map, sent once and kept (lifetime 0): lane centre lines, stop lines (across the
    /// end of every lane that enters a junction), crosswalk outlines, buildings as 6 m
    /// blocks.
    pub(super) fn map_update(map: &Map) -> Value {
        let lanes: Vec<Value> = map.lanes.iter().map(|l| line(&l.path.points().iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(), 0.02, 0.15, rgba(0.55, 0.55, 0.55, 1.0))).collect();
        let stop_lines = map.lanes.iter().filter(|l| l.approach.is_some()).map(|l| {
            let across = l.heading().map_or(0.0, |h| h.yaw()) + std::f64::consts::FRAC_PI_2;
            let (e, half) = (l.path.end(), 0.5 * map.lane_width);
            let (dx, dy) = (half * across.cos(), half * across.sin());
            line(&[[e.x - dx, e.y - dy], [e.x + dx, e.y + dy]], 0.04, STOP_LINE_M, rgba(0.95, 0.95, 0.95, 1.0))
        });
        let outline = |r: &laco_sim::geom::Rect| [[r.min[0], r.min[1]], [r.max[0], r.min[1]], [r.max[0], r.max[1]], [r.min[0], r.max[1]], [r.min[0], r.min[1]]];
        let crosswalks = map.crosswalks.iter().map(|c| line(&outline(&c.area), 0.03, 0.3, rgba(0.95, 0.95, 0.95, 1.0)));
        let buildings: Vec<Value> = map
            .buildings
            .iter()
            .map(|b| cube(0.5 * (b.min[0] + b.max[0]), 0.5 * (b.min[1] + b.max[1]), 0.0, [b.max[0] - b.min[0], b.max[1] - b.min[1], 6.0], rgba(0.45, 0.42, 0.38, 1.0)))
            .collect();
        json!({"deletions": [], "entities": [entity("map", 0, buildings, lanes.into_iter().chain(stop_lines).chain(crosswalks).collect())]})
    }

    /// Each camera's field of view from a vehicle at `pose` as a closed outline: the sensor
    /// origin, then the arc at the camera's range.
    fn coverage(pose: [f64; 3], rig: &RigSpec) -> Vec<Vec<[f64; 2]>> {
        let (x, y, yaw) = (pose[0], pose[1], pose[2]);
        let o = [x + rig.mount_forward_m * yaw.cos(), y + rig.mount_forward_m * yaw.sin()];
        rig.cameras
            .iter()
            .map(|cam| {
                let (mid, half) = (yaw + cam.yaw_deg.to_radians(), cam.fov_deg.to_radians() / 2.0);
                let mut pts = vec![o];
                const STEPS: usize = 16;
                for k in 0..=STEPS {
                    let a = mid - half + 2.0 * half * k as f64 / STEPS as f64;
                    pts.push([o[0] + cam.range_m * a.cos(), o[1] + cam.range_m * a.sin()]);
                }
                pts.push(o);
                pts
            })
            .collect()
    }

    /// The colour of connected vehicle `i`, as `laco render` draws it.
    fn cav_rgb(i: usize) -> (f64, f64, f64) {
        let (r, g, b) = super::super::cav_color(i);
        (f64::from(r) / 255.0, f64::from(g) / 255.0, f64::from(b) / 255.0)
    }

    /// One tick: every road user and connected vehicle, replacing the last tick's entity,
    /// and `messages`, the V2V messages this tick shows.
    pub(super) fn tick_update(t: &TickRecord, messages: &[&V2vRecord], rig: &RigSpec, ns: u64) -> Value {
        let mut cubes = Vec::new();
        for o in &t.objects {
            let color = if o.hazard {
                rgba(0.9, 0.1, 0.1, 1.0)
            } else {
                match o.class.as_str() {
                    "pedestrian" => rgba(0.9, 0.0, 0.8, 1.0),
                    "cyclist" => rgba(0.0, 0.85, 0.9, 1.0),
                    "static" => rgba(0.5, 0.5, 0.5, 1.0),
                    _ => rgba(0.16, 0.35, 0.86, 1.0),
                }
            };
            let height = if o.class == "vehicle" { 1.5 } else { 1.7 };
            cubes.push(cube(o.pose[0], o.pose[1], o.pose[2], [o.size[0].max(0.3), o.size[1].max(0.3), height], color));
        }
        for c in &t.cavs {
            let (r, g, b) = cav_rgb(c.id as usize);
            let [l, w] = c.size.unwrap_or([4.6, 1.9]);
            cubes.push(cube(c.pose[0], c.pose[1], c.pose[2], [l, w, 1.5], rgba(r, g, b, if c.active { 1.0 } else { 0.35 })));
        }
        let pos = |id: u32| t.cavs.iter().find(|c| c.id == id).map(|c| [c.pose[0], c.pose[1]]);
        let mut lines = Vec::new();
        for c in t.cavs.iter().filter(|c| c.active) {
            let (r, g, b) = cav_rgb(c.id as usize);
            for fan in coverage(c.pose, rig) {
                lines.push(line(&fan, 0.05, 0.08, rgba(r, g, b, 0.5)));
            }
        }
        for m in messages {
            let color = match m.fate.as_str() {
                "deliver" => rgba(0.1, 0.8, 0.2, 1.0),
                "lost" => rgba(0.9, 0.1, 0.1, 1.0),
                "expired" => rgba(0.95, 0.6, 0.0, 1.0),
                _ => rgba(0.6, 0.6, 0.6, 1.0),
            };
            if let (Some(a), Some(b)) = (pos(m.sender), pos(m.receiver)) {
                lines.push(line(&[a, b], 2.0, 0.25, color));
            }
        }
        json!({"deletions": [], "entities": [entity("road users", ns, cubes, lines)]})
    }
}
