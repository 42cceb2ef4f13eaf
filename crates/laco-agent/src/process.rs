//! The agent process of one vehicle (`laco agent --vehicle i`).
//!
//! Each tick k it waits for its observation and its delivery permit of tick k, takes the
//! V2V payloads the permit delivers (held in place in shared memory until then), checks
//! and fuses them, decides, publishes its own payload (if its mode sends one) and then
//! its control. A payload that fails any check is rejected and counted; it never reaches
//! the driver.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use laco_proto::CommMode;
use laco_proto::payload::PayloadHeader;
use laco_proto::wire::{ControlMsg, MAX_FLIPS, MAX_PERMITS, ObsHeader, PermitHeader, PermitKind, READY_TICK, service};
use laco_bus::{Run, RunId, SliceChannel, SliceSample, WaitOutcome, Waiter, monotonic_ns};
use laco_sim::actors::ObjectState;
use laco_sim::actors::Control;
use laco_sim::driver::{Driver, DriverInput};
use laco_sim::expert::{DriverKind, Expert};
use laco_sim::observation::Observation;
use laco_proto::Session;

use crate::comm::{CommAgent, Received, codec};
use crate::late_fusion;

/// A checked payload, ready to fuse.
enum Fused {
    Objects(Vec<ObjectState>),
    Model(u32, Received),
}

/// Errors that stop an agent.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Bus(#[from] laco_bus::BusError),
    /// The session, or a value of the protocol, cannot be used.
    #[error(transparent)]
    Protocol(#[from] laco_proto::ProtoError),
    #[error("interrupted")]
    Interrupted,
}

/// What the agent counted about the payloads addressed to it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReceiveCounts {
    pub accepted: u64,
    pub rejected_corrupt: u64,
    /// Permitted but not held (its buffer overflowed, or it never arrived): counted as lost.
    pub missing: u64,
}

/// How long an agent waits for its simulator before giving up.
const SIM_SILENCE: Duration = Duration::from_secs(120);

/// Who decides in this agent: a [`Driver`] (the sensor expert, or the model ego only
/// through [`crate::drive::ModelDriver`]) or, in the model's communication modes, a
/// [`CommAgent`] that fuses received payloads and produces its own.
enum Brain {
    Driver(Box<dyn Driver>),
    Model(Box<CommAgent>),
}

fn load_vla(session: &Session) -> Result<std::sync::Arc<laco_model::vla::Vla>, AgentError> {
    let vla = match &session.model {
        Some(dir) => laco_model::vla::Vla::load(dir).map_err(|e| AgentError::Setup(format!("model {}: {e}", dir.display())))?,
        None => laco_model::vla::builtin().map_err(|e| AgentError::Setup(e.to_string()))?,
    };
    crate::drive::check_model(&vla).map_err(|e| AgentError::Setup(e.to_string()))?;
    Ok(std::sync::Arc::new(vla))
}

/// The brain the session asks for.
fn make_brain(session: &Session, mode: CommMode) -> Result<Brain, AgentError> {
    let model_mode = mode.uses_model();
    match session.episode.driver {
        DriverKind::Sensor if model_mode => Err(AgentError::Setup(format!("--comm {mode} exchanges the driving model's payloads; the sensor expert cannot use them"))),
        DriverKind::Sensor => Ok(Brain::Driver(Box::new(Expert::new(DriverKind::Sensor)))),
        DriverKind::Model if model_mode => {
            let opts = session.options()?;
            let agent = CommAgent::new(load_vla(session)?, session.episode.rig.clone(), mode, opts).map_err(|e| AgentError::Setup(e.to_string()))?;
            Ok(Brain::Model(Box::new(agent)))
        }
        DriverKind::Model => Ok(Brain::Driver(Box::new(crate::drive::ModelDriver::new(load_vla(session)?, session.episode.rig.clone())))),
        DriverKind::Privileged => Err(AgentError::Setup("an agent cannot drive privileged: it sees only its own sensor".into())),
    }
}

/// Runs vehicle `vehicle` of session `session_path` in run `run_id` until its route ends.
pub fn run_agent(session_path: &Path, run_id: &str, vehicle: u32) -> Result<ReceiveCounts, AgentError> {
    let session = Session::load(session_path)?;
    let mode = session.comm;
    let map = session.driving_map()?;
    let routes = session.routes(&map)?;
    let n = routes.len() as u32;
    let route = routes.get(vehicle as usize).cloned().ok_or_else(|| AgentError::Setup(format!("vehicle {vehicle}: the session has {n} vehicles")))?;
    let run = Run::new(RunId::parse(run_id)?)?;
    let node = run.node(&format!("agent{vehicle}"))?;
    let obs_sub = SliceChannel::<ObsHeader>::open(&node, &service::obs(vehicle))?.subscriber()?;
    let permit_sub = SliceChannel::<PermitHeader>::open(&node, &service::deliver(vehicle))?.subscriber()?;
    let ctrl_pub = SliceChannel::<ControlMsg>::open(&node, &service::ctrl(vehicle))?.publisher()?;
    let sends = mode != CommMode::Noncollab;
    let v2v_pub = if sends { Some(SliceChannel::<PayloadHeader>::open(&node, &service::v2v(vehicle))?.publisher()?) } else { None };
    let v2v_sub: Vec<(u32, _)> = if sends {
        (0..n)
            .filter(|&s| s != vehicle)
            .map(|s| Ok((s, SliceChannel::<PayloadHeader>::open(&node, &service::v2v(s))?.subscriber()?)))
            .collect::<Result<_, AgentError>>()?
    } else {
        Vec::new()
    };
    let waiter = Waiter::new(&node)?;
    let _a = waiter.attach(&obs_sub)?;
    let _b = waiter.attach(&permit_sub)?;

    // Every port exists: say so (the simulator starts once everyone has).
    ctrl_pub.publish(ControlMsg { tick: READY_TICK, vehicle, ..ControlMsg::default() }, &[])?;

    let mut brain = make_brain(&session, mode)?;
    let mut counts = ReceiveCounts::default();
    let mut held: BTreeMap<(u32, u64), SliceSample<PayloadHeader>> = BTreeMap::new();
    let mut seq = 0u64;
    let mut obs: Option<Observation> = None;
    let mut permit: Option<PermitHeader> = None;
    let mut last_heard = Instant::now();
    loop {
        // Take what arrived.
        let mut ended = false;
        let mut bad_obs = None;
        obs_sub.drain(|s| {
            let h = *s.header();
            if h.active == 0 {
                ended = true;
            } else if h.vehicle == vehicle && h.body_len as usize == s.payload().len() {
                match postcard::from_bytes::<Observation>(s.payload()) {
                    Ok(o) => obs = Some(o),
                    Err(e) => bad_obs = Some(format!("tick {}: undecodable observation: {e}", h.tick)),
                }
            }
        })?;
        if let Some(e) = bad_obs {
            return Err(AgentError::Setup(e));
        }
        if ended {
            return Ok(counts);
        }
        permit_sub.drain(|s| permit = Some(*s.header()))?;
        for (_, sub) in &v2v_sub {
            sub.drain(|s| {
                let h = s.header();
                held.insert((h.sender, h.seq), s);
            })?;
        }
        let ready = match (&obs, &permit) {
            (Some(o), Some(p)) => o.tick == p.tick,
            _ => false,
        };
        if !ready {
            match waiter.wait(Duration::from_millis(500))? {
                WaitOutcome::Interrupted => return Err(AgentError::Interrupted),
                WaitOutcome::TimedOut if last_heard.elapsed() > SIM_SILENCE => {
                    return Err(AgentError::Setup("no observation from the simulator for 120 s".into()));
                }
                WaitOutcome::TimedOut => {}
                WaitOutcome::Ready => last_heard = Instant::now(),
            }
            continue;
        }
        let (Some(o), Some(p)) = (obs.take(), permit.take()) else { continue };
        last_heard = Instant::now();
        let t0 = Instant::now();

        // Fuse what the permit delivers.
        let mut shared: Vec<ObjectState> = Vec::new();
        let mut received: Vec<(u32, Received)> = Vec::new();
        for e in p.entries.iter().take((p.count as usize).min(MAX_PERMITS)) {
            let Some(sample) = held.remove(&(e.sender, e.seq)) else {
                if e.kind != PermitKind::Discard as u32 {
                    counts.missing += 1;
                }
                continue;
            };
            let kind = PermitKind::from_u32(e.kind);
            let damaged;
            let body: &[u8] = match kind {
                Some(PermitKind::Deliver) => sample.payload(),
                Some(PermitKind::DeliverFlipped) => {
                    let mut b = sample.payload().to_vec();
                    for &at in e.flips.iter().take((e.param as usize).min(MAX_FLIPS)) {
                        if let Some(x) = b.get_mut(at as usize) {
                            *x ^= 0xff;
                        }
                    }
                    damaged = b;
                    &damaged
                }
                Some(PermitKind::DeliverTruncated) => &sample.payload()[..(e.param as usize).min(sample.len())],
                Some(PermitKind::Discard) | None => continue,
            };
            let header = *sample.header();
            let checked = header.verify(body).map_err(|e| e.to_string()).and_then(|m| match (&brain, m) {
                (_, m) if m != mode => Err(format!("mode {m} payload in a {mode} run")),
                (Brain::Driver(_), CommMode::Perception) => late_fusion::decode(&header, body, map.lanes.len()).map(Fused::Objects).map_err(|e| e.to_string()),
                (Brain::Model(agent), _) => agent.decode(&header, body).map(|r| Fused::Model(e.sender, r)).map_err(|e| e.to_string()),
                (Brain::Driver(_), m) => Err(format!("mode {m} payloads have no use here")),
            });
            match checked {
                Ok(f) => {
                    counts.accepted += 1;
                    match f {
                        Fused::Objects(objects) => shared.extend(objects),
                        Fused::Model(s, r) => received.push((s, r)),
                    }
                }
                Err(why) => {
                    counts.rejected_corrupt += 1;
                    tracing::debug!(vehicle, sender = e.sender, seq = e.seq, "payload rejected: {why}");
                }
            }
        }
        // Anything held past the channel's expiry will never be permitted.
        held.retain(|_, s| s.header().tick + session.max_held_payloads as u64 >= o.tick);

        let mut tick = None;
        let control = match &mut brain {
            Brain::Driver(driver) => driver.drive(&DriverInput { obs: &o, map: &map, route: &route, truth: None, shared: &shared }),
            Brain::Model(agent) => match agent.prefill(&o).and_then(|mut t| {
                let m = agent.decide(&mut t, &received)?;
                tick = Some(t);
                Ok(m)
            }) {
                Ok(m) => crate::drive::control_for(&o, &m),
                Err(e) => {
                    tracing::error!(vehicle, tick = o.tick, "driving model failed, braking: {e}");
                    Control::STOP
                }
            },
        };
        let decide_ns = t0.elapsed().as_nanos() as u64;

        // Our own payload, written straight into shared memory.
        let mut sent = false;
        if let Some(publisher) = &v2v_pub {
            let gen_start = monotonic_ns();
            match (&brain, tick.as_mut()) {
                (Brain::Driver(_), _) => {
                    let dets = &o.sensor.detections;
                    let len = late_fusion::body_len(dets.len()).min(publisher.max_slice_len());
                    let keep = len / late_fusion::RECORD_BYTES;
                    let mut loan = publisher.loan(late_fusion::body_len(keep))?;
                    late_fusion::encode(&dets[..keep], loan.payload_mut());
                    let mut h = late_fusion::header(vehicle, o.tick, seq, &o.pose, keep);
                    h.generation_ns = monotonic_ns().saturating_sub(gen_start) + decide_ns;
                    h.seal(loan.payload_mut());
                    h.sent_ns = monotonic_ns();
                    *loan.header_mut() = h;
                    loan.send()?;
                    sent = true;
                }
                (Brain::Model(agent), Some(t)) => {
                    let pose = [o.pose.x, o.pose.y, o.pose.yaw];
                    let made = agent.outgoing(t).map_err(|e| e.to_string()).and_then(|out| match out {
                        Some(out) => codec::header_for(&out, mode, agent.options().kv_dtype, vehicle, o.tick, seq, pose).map(|(h, len)| Some((out, h, len))).map_err(|e| e.to_string()),
                        None => Ok(None),
                    });
                    match made {
                        Ok(Some((_, _, len))) if len > publisher.max_slice_len() => {
                            tracing::warn!(vehicle, tick = o.tick, "payload of {len} bytes exceeds --max-payload-bytes {}; not sent", publisher.max_slice_len());
                        }
                        Ok(Some((out, mut h, len))) => {
                            let mut loan = publisher.loan(len)?;
                            match codec::encode(&out, &h, loan.payload_mut()) {
                                Ok(()) => {
                                    h.generation_ns = monotonic_ns().saturating_sub(gen_start);
                                    h.seal(loan.payload_mut());
                                    h.sent_ns = monotonic_ns();
                                    *loan.header_mut() = h;
                                    loan.send()?;
                                    sent = true;
                                }
                                Err(e) => tracing::error!(vehicle, tick = o.tick, "payload not encoded: {e}"),
                            }
                        }
                        Ok(None) => {}
                        Err(e) => tracing::error!(vehicle, tick = o.tick, "payload not generated: {e}"),
                    }
                }
                (Brain::Model(_), None) => {}
            }
            if sent {
                seq += 1;
            }
        }
        let msg = ControlMsg {
            tick: o.tick,
            vehicle,
            sent_payload: sent as u32,
            steer: control.steer,
            throttle: control.throttle,
            brake: control.brake,
            decide_ns,
            accepted: counts.accepted,
            rejected: counts.rejected_corrupt,
            missing: counts.missing,
        };
        ctrl_pub.publish(msg, &[])?;
    }
}
