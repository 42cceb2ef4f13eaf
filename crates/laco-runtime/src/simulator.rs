//! The simulator process of a run (`laco process simulator`): steps the world in lock-step
//! with the agents.
//!
//! Each tick k: publish every driving vehicle's observation and the ground truth of tick
//! k; wait for the controls of tick k from every driving vehicle (a vehicle whose agent
//! sends nothing within the communication timeout, or whose agent the orchestrator
//! reports dead, ends its route); step the physics to k + 1. When every route has ended it
//! publishes a last truth marked done and writes the results.

use std::path::Path;
use std::time::{Duration, Instant};

use laco_proto::ports::SimulatorEnds;
use laco_proto::record::{AgentReport, CommRecord};
use laco_proto::wire::{MAX_VEHICLES, ObsHeader, OrchToSimHeader, READY_TICK, TruthEntry, TruthHeader, VehicleEnd};
use laco_bus::{Run, RunId, Waiter, WaitOutcome};
use laco_sim::actors::{Control, ObjectState};
use laco_sim::episode::{build_world, result_of};
use laco_sim::scoring::Termination;
use laco_sim::sensors::RigSpec;
use laco_sim::world::World;
use laco_proto::Session;

use crate::error::RunError;

/// The start-up handshake: announce our ports, wait for the orchestrator's go.
fn handshake(ports: &SimulatorEnds, waiter: &Waiter) -> Result<(), RunError> {
    ports.truth_pub.publish(TruthHeader { tick: READY_TICK, ..TruthHeader::default() }, &[])?;
    let start = Instant::now();
    loop {
        let mut go = false;
        ports.end_sub.drain(|s| go |= s.header().kind == OrchToSimHeader::START)?;
        if go {
            return Ok(());
        }
        if start.elapsed() > Duration::from_secs(120) {
            return Err(RunError::Setup("the orchestrator never said start".into()));
        }
        if waiter.wait(Duration::from_millis(200))? == WaitOutcome::Interrupted {
            return Err(RunError::Interrupted);
        }
    }
}

/// Every vehicle's observation of this tick (empty for a vehicle whose route has ended),
/// then the ground truth. Keeps each vehicle's detections in `detections` when recording.
fn publish_tick(world: &World, ports: &SimulatorEnds, rig: &RigSpec, detections: &mut [Vec<ObjectState>], recording: bool) -> Result<(), RunError> {
    let mut buf = Vec::new();
    for (v, publisher) in ports.obs_pubs.iter().enumerate() {
        let active = world.cavs[v].active();
        buf.clear();
        detections[v].clear();
        if active {
            let obs = world.observe(v, rig);
            if recording {
                detections[v] = obs.sensor.detections.clone();
            }
            buf = postcard::to_stdvec(&obs).map_err(|e| RunError::Setup(format!("encoding an observation: {e}")))?;
        }
        let header = ObsHeader { tick: world.tick, time_s: world.time, vehicle: v as u32, active: active as u32, body_len: buf.len() as u64 };
        publisher.publish(header, &buf)?;
    }
    let n = world.cavs.len();
    let mut truth = TruthHeader { tick: world.tick, time_s: world.time, done: world.done() as u32, vehicles: n as u32, ..TruthHeader::default() };
    for (v, c) in world.cavs.iter().enumerate() {
        let p = c.state.pose;
        truth.entries[v] = TruthEntry { x: p.x, y: p.y, yaw: p.yaw, speed: c.state.speed, active: c.active() as u32, _pad: 0 };
    }
    ports.truth_pub.publish(truth, &[])?;
    Ok(())
}

/// The controls of this tick from every driving vehicle, into `controls`. A vehicle the
/// orchestrator reports dead, or whose agent sends nothing within `timeout`, ends its route.
fn collect_controls(world: &mut World, ports: &SimulatorEnds, waiter: &Waiter, timeout: Duration, controls: &mut [Control], reports: &mut [AgentReport]) -> Result<(), RunError> {
    let n = world.cavs.len();
    let tick = world.tick;
    let mut pending: Vec<usize> = (0..n).filter(|&v| world.cavs[v].active()).collect();
    let start = Instant::now();
    while !pending.is_empty() {
        for (v, sub) in ports.ctrl_subs.iter().enumerate() {
            sub.drain(|s| {
                let c = *s.header();
                if c.tick == tick && c.vehicle as usize == v {
                    controls[v] = Control { steer: c.steer, throttle: c.throttle, brake: c.brake }.sanitized();
                    let k = c.counts;
                    reports[v] = AgentReport { decision: c.decision.decision(), comm: CommRecord { accepted: k.accepted, rejected: k.rejected, missing: k.missing } };
                    pending.retain(|&p| p != v);
                }
            })?;
        }
        let mut ended = Vec::new();
        ports.end_sub.drain(|s| {
            for [v, reason] in s.header().ended() {
                ended.push((*v as usize, *reason));
            }
        })?;
        for (v, reason) in ended {
            if v < n {
                let t = if reason == VehicleEnd::CommTimeout as u32 { Termination::CommTimeout } else { Termination::AgentCrashed };
                world.end_vehicle(v, t);
                pending.retain(|&p| p != v);
            }
        }
        if pending.is_empty() {
            break;
        }
        let left = timeout.saturating_sub(start.elapsed());
        if left.is_zero() {
            for &v in &pending {
                tracing::warn!(vehicle = v, tick, "no control within {:.1} s: communication timeout", timeout.as_secs_f64());
                world.end_vehicle(v, Termination::CommTimeout);
            }
            break;
        }
        if waiter.wait(left.min(Duration::from_millis(200)))? == WaitOutcome::Interrupted {
            return Err(RunError::Interrupted);
        }
    }
    Ok(())
}

/// Runs the simulator side of session `session_path` in run `run_id`: setup (the world,
/// the ports), the handshake, the tick loop (publish, collect controls, record, step),
/// then the results.
pub fn serve(session_path: &Path, run_id: &str) -> Result<(), RunError> {
    let session = Session::load(session_path)?;
    let map = session.load_map()?;
    let mut world = build_world(map, &session.route, &session.episode).map_err(|e| RunError::Setup(e.to_string()))?;
    let n = world.cavs.len();
    if n > MAX_VEHICLES {
        return Err(RunError::Setup(format!("{n} vehicles, at most {MAX_VEHICLES}")));
    }
    let run = Run::new(RunId::parse(run_id)?)?;
    let node = run.node("sim")?;
    let ports = SimulatorEnds::open(&node, n)?;
    let waiter = Waiter::new(&node)?;
    let _attached: Vec<_> = ports.ctrl_subs.iter().map(|s| waiter.attach(s)).collect::<Result<_, _>>()?;
    let _end_attached = waiter.attach(&ports.end_sub)?;
    let timeout = Duration::from_secs_f64(session.comm_timeout_s.max(0.1));
    handshake(&ports, &waiter)?;
    let rig = session.episode.rig.clone();
    let mut controls = vec![Control::STOP; n];
    let mut reports = vec![AgentReport::default(); n];
    let mut recorder = match &session.record {
        Some(dir) => Some(laco_proto::record::LineWriter::create(&dir.join(laco_proto::record::TICKS))?),
        None => None,
    };
    let mut detections: Vec<Vec<ObjectState>> = vec![Vec::new(); n];
    loop {
        publish_tick(&world, &ports, &rig, &mut detections, recorder.is_some())?;
        if world.done() {
            break;
        }
        collect_controls(&mut world, &ports, &waiter, timeout, &mut controls, &mut reports)?;
        if let Some(r) = recorder.as_mut() {
            r.write(&laco_proto::record::tick_record(&world, &detections, &controls, &reports))?;
        }
        world.step(&controls);
    }
    if let Some(r) = recorder {
        r.finish()?;
    }
    let result = result_of(&world, &session.route, &session.episode.protocol);
    let text = serde_json::to_string_pretty(&result).map_err(|e| RunError::Setup(e.to_string()))?;
    std::fs::write(&session.results, text).map_err(|e| RunError::Setup(format!("{}: {e}", session.results.display())))?;
    Ok(())
}
