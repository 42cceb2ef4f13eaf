//! The simulator process of a run (`laco sim --serve`): steps the world in lock-step
//! with the agents.
//!
//! Each tick k: publish every driving vehicle's observation and the ground truth of tick
//! k; wait for the controls of tick k from every driving vehicle (a vehicle whose agent
//! sends nothing within the communication timeout, or whose agent the orchestrator
//! reports dead, ends its route); step the physics to k + 1. When every route has ended it
//! publishes a last truth marked done and writes the results.

use std::path::Path;
use std::time::{Duration, Instant};

use laco_proto::wire::{ControlMsg, MAX_VEHICLES, ObsHeader, READY_TICK, TruthEntry, TruthHeader, VehicleEnd, VehicleEndHeader, service};
use laco_bus::{Run, RunId, SliceChannel, Waiter, WaitOutcome};
use laco_sim::actors::Control;
use laco_sim::episode::{build_world, result_of};
use laco_sim::scoring::Termination;
use laco_proto::Session;

use crate::error::RunError;

/// Runs the simulator side of session `session_path` in run `run_id`.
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
    let obs_pub: Vec<_> = (0..n)
        .map(|v| SliceChannel::<ObsHeader>::open(&node, &service::obs(v as u32))?.publisher())
        .collect::<Result<_, _>>()?;
    let ctrl_channels: Vec<_> =
        (0..n).map(|v| SliceChannel::<ControlMsg>::open(&node, &service::ctrl(v as u32))).collect::<Result<_, _>>()?;
    let ctrl_sub: Vec<_> = ctrl_channels.iter().map(|c| c.subscriber()).collect::<Result<_, _>>()?;
    let truth_pub = SliceChannel::<TruthHeader>::open(&node, service::TRUTH)?.publisher()?;
    let end_sub = SliceChannel::<VehicleEndHeader>::open(&node, service::ORCH_TO_SIM)?.subscriber()?;
    let waiter = Waiter::new(&node)?;
    let _attached: Vec<_> = ctrl_sub.iter().map(|s| waiter.attach(s)).collect::<Result<_, _>>()?;
    let _end_attached = waiter.attach(&end_sub)?;
    let timeout = Duration::from_secs_f64(session.comm_timeout_s.max(0.1));
    // Start-up handshake: announce our ports, wait for the orchestrator's go.
    truth_pub.publish(TruthHeader { tick: READY_TICK, ..TruthHeader::default() }, &[])?;
    let start = Instant::now();
    let mut go = false;
    while !go {
        end_sub.drain(|s| go |= s.header().start == 1)?;
        if go {
            break;
        }
        if start.elapsed() > Duration::from_secs(120) {
            return Err(RunError::Setup("the orchestrator never said start".into()));
        }
        if waiter.wait(Duration::from_millis(200))? == WaitOutcome::Interrupted {
            return Err(RunError::Interrupted);
        }
    }
    let rig = session.episode.rig.clone();
    let mut controls = vec![Control::STOP; n];
    let mut buf = Vec::new();
    let mut recorder = match &session.record {
        Some(dir) => Some(laco_sim::record::LineWriter::create(&dir.join(laco_sim::record::TICKS))?),
        None => None,
    };
    let mut detections: Vec<Vec<laco_sim::actors::ObjectState>> = vec![Vec::new(); n];
    loop {
        // Observations and truth of this tick.
        for (v, publisher) in obs_pub.iter().enumerate() {
            let active = world.cavs[v].active();
            buf.clear();
            detections[v].clear();
            if active {
                let obs = world.observe(v, &rig);
                if recorder.is_some() {
                    detections[v] = obs.sensor.detections.clone();
                }
                buf = postcard::to_stdvec(&obs).map_err(|e| RunError::Setup(format!("encoding an observation: {e}")))?;
            }
            let header = ObsHeader { tick: world.tick, time_s: world.time, vehicle: v as u32, active: active as u32, body_len: buf.len() as u64 };
            publisher.publish(header, &buf)?;
        }
        let mut truth = TruthHeader { tick: world.tick, time_s: world.time, done: world.done() as u32, vehicles: n as u32, ..TruthHeader::default() };
        for (v, c) in world.cavs.iter().enumerate() {
            let p = c.state.pose;
            truth.entries[v] = TruthEntry { x: p.x, y: p.y, yaw: p.yaw, speed: c.state.speed, active: c.active() as u32, _pad: 0 };
        }
        truth_pub.publish(truth, &[])?;
        if world.done() {
            break;
        }
        // Controls of this tick from every driving vehicle.
        let tick = world.tick;
        let mut pending: Vec<usize> = (0..n).filter(|&v| world.cavs[v].active()).collect();
        let start = Instant::now();
        while !pending.is_empty() {
            for (v, sub) in ctrl_sub.iter().enumerate() {
                sub.drain(|s| {
                    let c = *s.header();
                    if c.tick == tick && c.vehicle as usize == v {
                        controls[v] = Control { steer: c.steer, throttle: c.throttle, brake: c.brake }.sanitized();
                        pending.retain(|&p| p != v);
                    }
                })?;
            }
            let mut ended = Vec::new();
            end_sub.drain(|s| {
                let h = s.header();
                for [v, reason] in h.ended.iter().take((h.count as usize).min(MAX_VEHICLES)) {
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
        if let Some(r) = recorder.as_mut() {
            r.write(&laco_sim::record::tick_record(&world, &detections, &controls))?;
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
