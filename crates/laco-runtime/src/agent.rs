//! The agent process of one vehicle (`laco process agent --vehicle i`).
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
use laco_proto::ports::AgentEnds;
use laco_proto::wire::{ControlMsg, DecisionMsg, MAX_FLIPS, MAX_PERMITS, PermitHeader, PermitKind, READY_TICK};
use laco_bus::{Run, RunId, SliceSample, WaitOutcome, Waiter, monotonic_ns};
use laco_sim::actors::ObjectState;
use laco_sim::actors::Control;
use laco_sim::driver::{Decision, Driver, DriverInput};
use laco_sim::expert::{DriverKind, Expert};
use laco_sim::map::Map;
use laco_sim::observation::Observation;
use laco_sim::route::Route;
use laco_proto::Session;

use laco_agent::comm::{CommAgent, Received, Tick, codec};
use laco_agent::late_fusion;

use crate::error::RunError;

/// A checked payload, ready to fuse.
enum Fused {
    Objects(Vec<ObjectState>),
    Model(u32, Received),
}

/// What the agent counted about the payloads addressed to it (reported with every control).
pub use laco_proto::wire::ReceiveCounts;

/// How long an agent waits for its simulator before giving up.
const SIM_SILENCE: Duration = Duration::from_secs(120);

/// Who decides in this agent, and its side of the run's communication mode: it checks
/// and decodes what a permit delivers, decides, and sends its own payload.
/// [`Driving`]: a [`Driver`] (the sensor expert, or the model ego only through
/// [`laco_agent::drive::ModelDriver`]) that sends and fuses detections (late fusion,
/// [`late_fusion`]); [`Modelled`]: the driving model in one of its communication modes
/// (a [`CommAgent`]; one file per mode in [`laco_agent::comm::modes`]).
trait Brain {
    /// Decodes a delivered body (checksum verified, mode the run's).
    fn check(&self, mode: CommMode, lanes: usize, sender: u32, header: &PayloadHeader, body: &[u8]) -> Result<Fused, String>;
    /// The tick's control from the observation and what was delivered, and the decision
    /// behind it when the driver can say. A model that fails brakes.
    fn decide(&mut self, o: &Observation, map: &Map, route: &Route, delivered: &Delivered, vehicle: u32) -> (Control, Option<Decision>);
    /// This vehicle's own payload of the tick, written straight into shared memory;
    /// whether one was sent.
    fn publish(&mut self, publisher: &laco_bus::SlicePublisher<PayloadHeader>, o: &Observation, vehicle: u32, seq: u64, mode: CommMode, decide_ns: u64) -> Result<bool, RunError>;
}

/// A driver that shares and fuses detections (late fusion).
struct Driving(Box<dyn Driver>);

/// The driving model in one of its communication modes, with the tick's state from which
/// its own payload is made.
struct Modelled {
    agent: CommAgent,
    tick: Option<Tick>,
}

fn load_vla(session: &Session) -> Result<std::sync::Arc<laco_model::vla::Vla>, RunError> {
    let vla = laco_agent::drive::load_model(session.model.as_deref()).map_err(|e| RunError::Setup(e.to_string()))?;
    Ok(std::sync::Arc::new(vla))
}

/// The brain the session asks for.
fn make_brain(session: &Session, mode: CommMode) -> Result<Box<dyn Brain>, RunError> {
    let model_mode = mode.uses_model();
    match session.episode.driver {
        DriverKind::Sensor if model_mode => Err(RunError::Setup(format!("--comm {mode} exchanges the driving model's payloads; the sensor expert cannot use them"))),
        DriverKind::Sensor => Ok(Box::new(Driving(Box::new(Expert::new(DriverKind::Sensor))))),
        DriverKind::Model if model_mode => {
            let opts = session.options()?;
            let agent = CommAgent::new(load_vla(session)?, session.episode.rig.clone(), mode, opts).map_err(|e| RunError::Setup(e.to_string()))?;
            Ok(Box::new(Modelled { agent, tick: None }))
        }
        DriverKind::Model => Ok(Box::new(Driving(Box::new(laco_agent::drive::ModelDriver::new(load_vla(session)?, session.episode.rig.clone()))))),
        DriverKind::Privileged => Err(RunError::Setup("an agent cannot drive privileged: it sees only its own sensor".into())),
    }
}

/// What has arrived and waits for the tick it belongs to.
#[derive(Default)]
struct Inbox {
    obs: Option<Observation>,
    permit: Option<PermitHeader>,
    /// V2V payloads, held in place in shared memory until a permit delivers or discards them.
    held: BTreeMap<(u32, u64), SliceSample<PayloadHeader>>,
}

/// What one pass over the ports found.
enum Arrival {
    /// The observation and the permit of the same tick: decide.
    Tick(Observation, PermitHeader),
    /// The simulator says this vehicle's route has ended.
    Ended,
    /// Not both yet.
    Waiting,
}

impl Inbox {
    /// Takes everything that arrived: the observation, the permit, and every payload (held).
    fn take(&mut self, ports: &AgentEnds, vehicle: u32) -> Result<Arrival, RunError> {
        let mut ended = false;
        let mut bad_obs = None;
        let obs = &mut self.obs;
        ports.obs_sub.drain(|s| {
            let h = *s.header();
            if h.active == 0 {
                ended = true;
            } else if h.vehicle == vehicle && h.body_len as usize == s.payload().len() {
                match postcard::from_bytes::<Observation>(s.payload()) {
                    Ok(o) => *obs = Some(o),
                    Err(e) => bad_obs = Some(format!("tick {}: undecodable observation: {e}", h.tick)),
                }
            }
        })?;
        if let Some(e) = bad_obs {
            return Err(RunError::Setup(e));
        }
        if ended {
            return Ok(Arrival::Ended);
        }
        ports.permit_sub.drain(|s| self.permit = Some(*s.header()))?;
        for (_, sub) in &ports.v2v_subs {
            sub.drain(|s| {
                let h = s.header();
                self.held.insert((h.sender, h.seq), s);
            })?;
        }
        let ready = matches!((&self.obs, &self.permit), (Some(o), Some(p)) if o.tick == p.tick);
        match (ready, self.obs.take(), self.permit.take()) {
            (true, Some(o), Some(p)) => Ok(Arrival::Tick(o, p)),
            (_, o, p) => {
                (self.obs, self.permit) = (o, p);
                Ok(Arrival::Waiting)
            }
        }
    }
}

/// What the permitted payloads of a tick gave, checked: detections (late fusion) or the
/// model's received payloads.
#[derive(Default)]
struct Delivered {
    shared: Vec<ObjectState>,
    received: Vec<(u32, Received)>,
}

/// The body a permit entry delivers: as sent, with bytes flipped, or truncated (the
/// channel's damage); `None` for a discard.
fn delivered_body<'s>(e: &laco_proto::wire::PermitEntry, sample: &'s SliceSample<PayloadHeader>) -> Option<std::borrow::Cow<'s, [u8]>> {
    match PermitKind::from_u32(e.kind) {
        Some(PermitKind::Deliver) => Some(std::borrow::Cow::Borrowed(sample.payload())),
        Some(PermitKind::DeliverFlipped) => {
            let mut b = sample.payload().to_vec();
            for &at in e.flips.iter().take((e.param as usize).min(MAX_FLIPS)) {
                if let Some(x) = b.get_mut(at as usize) {
                    *x ^= 0xff;
                }
            }
            Some(std::borrow::Cow::Owned(b))
        }
        Some(PermitKind::DeliverTruncated) => Some(std::borrow::Cow::Borrowed(&sample.payload()[..(e.param as usize).min(sample.len())])),
        Some(PermitKind::Discard) | None => None,
    }
}

/// Checks a delivered payload against the run's mode and this agent's brain, and decodes it.
fn check_payload(brain: &dyn Brain, mode: CommMode, lanes: usize, sender: u32, header: &PayloadHeader, body: &[u8]) -> Result<Fused, String> {
    let m = header.verify(body).map_err(|e| e.to_string())?;
    if m != mode {
        return Err(format!("mode {m} payload in a {mode} run"));
    }
    brain.check(m, lanes, sender, header, body)
}

/// Takes the payloads `permit` delivers out of the held ones, checks and decodes them
/// (counting accepted, rejected and missing ones).
fn fuse_permitted(permit: &PermitHeader, inbox: &mut Inbox, brain: &dyn Brain, mode: CommMode, lanes: usize, vehicle: u32, counts: &mut ReceiveCounts) -> Delivered {
    let mut out = Delivered::default();
    for e in permit.entries.iter().take((permit.count as usize).min(MAX_PERMITS)) {
        let Some(sample) = inbox.held.remove(&(e.sender, e.seq)) else {
            if e.kind != PermitKind::Discard as u32 {
                counts.missing += 1;
            }
            continue;
        };
        let Some(body) = delivered_body(e, &sample) else { continue };
        match check_payload(brain, mode, lanes, e.sender, sample.header(), &body) {
            Ok(Fused::Objects(objects)) => {
                counts.accepted += 1;
                out.shared.extend(objects);
            }
            Ok(Fused::Model(s, r)) => {
                counts.accepted += 1;
                out.received.push((s, r));
            }
            Err(why) => {
                counts.rejected += 1;
                tracing::debug!(vehicle, sender = e.sender, seq = e.seq, "payload rejected: {why}");
            }
        }
    }
    out
}

impl Brain for Driving {
    fn check(&self, mode: CommMode, lanes: usize, _sender: u32, header: &PayloadHeader, body: &[u8]) -> Result<Fused, String> {
        match mode {
            CommMode::Perception => late_fusion::decode(header, body, lanes).map(Fused::Objects).map_err(|e| e.to_string()),
            m => Err(format!("mode {m} payloads have no use here")),
        }
    }

    fn decide(&mut self, o: &Observation, map: &Map, route: &Route, delivered: &Delivered, _vehicle: u32) -> (Control, Option<Decision>) {
        let control = self.0.drive(&DriverInput { obs: o, map, route, truth: None, shared: &delivered.shared });
        (control, self.0.decision())
    }

    fn publish(&mut self, publisher: &laco_bus::SlicePublisher<PayloadHeader>, o: &Observation, vehicle: u32, seq: u64, _mode: CommMode, decide_ns: u64) -> Result<bool, RunError> {
        let gen_start = monotonic_ns();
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
        Ok(true)
    }
}

impl Brain for Modelled {
    fn check(&self, _mode: CommMode, _lanes: usize, sender: u32, header: &PayloadHeader, body: &[u8]) -> Result<Fused, String> {
        self.agent.decode(header, body).map(|r| Fused::Model(sender, r)).map_err(|e| e.to_string())
    }

    fn decide(&mut self, o: &Observation, _map: &Map, _route: &Route, delivered: &Delivered, vehicle: u32) -> (Control, Option<Decision>) {
        let agent = &mut self.agent;
        let mut tick = None;
        let decided = agent.prefill(o).and_then(|mut t| {
            let m = agent.decide(&mut t, &delivered.received)?;
            tick = Some(t);
            Ok(m)
        });
        self.tick = tick;
        match decided {
            Ok(m) => (laco_agent::drive::control_for(o, &m), Some(laco_agent::drive::decision_of(&m))),
            Err(e) => {
                tracing::error!(vehicle, tick = o.tick, "driving model failed, braking: {e}");
                (Control::STOP, None)
            }
        }
    }

    fn publish(&mut self, publisher: &laco_bus::SlicePublisher<PayloadHeader>, o: &Observation, vehicle: u32, seq: u64, mode: CommMode, _decide_ns: u64) -> Result<bool, RunError> {
        let Some(t) = self.tick.as_mut() else { return Ok(false) };
        let agent = &self.agent;
        let gen_start = monotonic_ns();
        let pose = [o.pose.x, o.pose.y, o.pose.yaw];
        let made = agent.outgoing(t).map_err(|e| e.to_string()).and_then(|out| match out {
            Some(out) => codec::header_for(&out, mode, agent.options().kv_dtype, vehicle, o.tick, seq, pose).map(|(h, len)| Some((out, h, len))).map_err(|e| e.to_string()),
            None => Ok(None),
        });
        let (out, mut h, len) = match made {
            Ok(Some(made)) => made,
            Ok(None) => return Ok(false),
            Err(e) => {
                tracing::error!(vehicle, tick = o.tick, "payload not generated: {e}");
                return Ok(false);
            }
        };
        if len > publisher.max_slice_len() {
            tracing::warn!(vehicle, tick = o.tick, "payload of {len} bytes exceeds --max-payload-bytes {}; not sent", publisher.max_slice_len());
            return Ok(false);
        }
        let mut loan = publisher.loan(len)?;
        if let Err(e) = codec::encode(&out, &h, loan.payload_mut()) {
            tracing::error!(vehicle, tick = o.tick, "payload not encoded: {e}");
            return Ok(false);
        }
        h.generation_ns = monotonic_ns().saturating_sub(gen_start);
        h.seal(loan.payload_mut());
        h.sent_ns = monotonic_ns();
        *loan.header_mut() = h;
        loan.send()?;
        Ok(true)
    }
}

/// Runs vehicle `vehicle` of session `session_path` in run `run_id` until its route ends:
/// setup (session, map, ports, brain), the handshake, then per tick: take what arrived,
/// fuse what the permit delivers, decide, publish the own payload, publish the control.
pub fn run_agent(session_path: &Path, run_id: &str, vehicle: u32) -> Result<ReceiveCounts, RunError> {
    let session = Session::load(session_path)?;
    let mode = session.comm;
    let map = session.driving_map()?;
    let routes = session.routes(&map)?;
    let n = routes.len() as u32;
    let route = routes.get(vehicle as usize).cloned().ok_or_else(|| RunError::Setup(format!("vehicle {vehicle}: the session has {n} vehicles")))?;
    let run = Run::new(RunId::parse(run_id)?)?;
    let node = run.node(&format!("agent{vehicle}"))?;
    let ports = AgentEnds::open(&node, vehicle, n, mode != CommMode::Noncollab)?;
    let waiter = Waiter::new(&node)?;
    let _a = waiter.attach(&ports.obs_sub)?;
    let _b = waiter.attach(&ports.permit_sub)?;

    // Every port exists: say so (the simulator starts once everyone has).
    ports.ctrl_pub.publish(ControlMsg { tick: READY_TICK, vehicle, ..ControlMsg::default() }, &[])?;

    let mut brain = make_brain(&session, mode)?;
    let mut counts = ReceiveCounts::default();
    let mut inbox = Inbox::default();
    let mut seq = 0u64;
    let mut last_heard = Instant::now();
    loop {
        let (o, p) = match inbox.take(&ports, vehicle)? {
            Arrival::Ended => return Ok(counts),
            Arrival::Tick(o, p) => (o, p),
            Arrival::Waiting => {
                match waiter.wait(Duration::from_millis(500))? {
                    WaitOutcome::Interrupted => return Err(RunError::Interrupted),
                    WaitOutcome::TimedOut if last_heard.elapsed() > SIM_SILENCE => {
                        return Err(RunError::Setup("no observation from the simulator for 120 s".into()));
                    }
                    WaitOutcome::TimedOut => {}
                    WaitOutcome::Ready => last_heard = Instant::now(),
                }
                continue;
            }
        };
        last_heard = Instant::now();
        let t0 = Instant::now();
        let delivered = fuse_permitted(&p, &mut inbox, brain.as_ref(), mode, map.lanes.len(), vehicle, &mut counts);
        // Anything held past the channel's expiry will never be permitted.
        inbox.held.retain(|_, s| s.header().tick + session.max_held_payloads as u64 >= o.tick);
        let (control, decision) = brain.decide(&o, &map, &route, &delivered, vehicle);
        let decide_ns = t0.elapsed().as_nanos() as u64;
        let sent = match &ports.v2v_pub {
            Some(publisher) => brain.publish(publisher, &o, vehicle, seq, mode, decide_ns)?,
            None => false,
        };
        if sent {
            seq += 1;
        }
        let msg = ControlMsg {
            tick: o.tick,
            vehicle,
            sent_payload: sent as u32,
            steer: control.steer,
            throttle: control.throttle,
            brake: control.brake,
            decide_ns,
            counts,
            decision: DecisionMsg::new(decision),
        };
        ports.ctrl_pub.publish(msg, &[])?;
    }
}
