//! The run's channels, written once: which services a route has, how each is sized, and
//! which ends each process holds.
//!
//! | service | created by | published by | subscribed by | capacity |
//! |---|---|---|---|---|
//! | `sim/obs/<v>` | orchestrator | simulator | agent v | 4 MiB, 1 subscriber |
//! | `agent/ctrl/<v>` | orchestrator | agent v | simulator, orchestrator (counters) | header only, buffer 4 |
//! | `orch/deliver/<v>` | orchestrator | orchestrator | agent v | header only, buffer 4 |
//! | `v2v/out/<v>` (modes that send) | orchestrator | agent v | every other agent, orchestrator (headers) | the session's `max_payload_bytes`, buffer `max_held_payloads + 2` |
//! | `sim/truth` | orchestrator | simulator | orchestrator | header only, buffer 4 |
//! | `orch/sim` | orchestrator | orchestrator | simulator | header only, buffer 4 |
//!
//! The orchestrator creates every service ([`OrchestratorEnds::create`]) before it spawns a
//! child and keeps them until the route is over; the simulator ([`SimulatorEnds::open`])
//! and each agent ([`AgentEnds::open`]) open the ends the table gives them, with the
//! creator's capacities. What travels on each service, and when, is [`crate::wire`]'s.
//!
//! ## A run split across hosts
//!
//! With `laco run --hosts`, each host is an iceoryx2 domain of its own (its own prefix) and
//! [`Session::placement`] says on which host each vehicle's agent runs. The orchestrator,
//! the simulator and host 0's agents share domain 0, which has every service above. A
//! bridge process per host joins its domain to the others over Zenoh
//! ([`BridgeEnds`]):
//! - host 0's bridge, the hub, opens in domain 0 the agent's ends of every vehicle placed
//!   elsewhere ([`BridgeEnds::open_hub`]);
//! - host k's bridge creates, in domain k, the services its own agents open: `sim/obs/<v>`,
//!   `agent/ctrl/<v>` and `orch/deliver/<v>` of its vehicles, and every `v2v/out/<u>`
//!   ([`BridgeEnds::create_host`]); it publishes what comes from the hub and takes out what
//!   its agents publish.

use laco_bus::{BusError, RunNode, SliceChannel, SliceChannelConfig, SlicePublisher, SliceSubscriber};

use crate::wire::{ControlMsg, ObsHeader, PermitHeader, TruthHeader, OrchToSimHeader, service};
use crate::{CommMode, PayloadHeader, Session};

/// Largest encoded observation.
pub const MAX_OBSERVATION_BYTES: usize = 4 << 20;

/// What a route's channels are sized for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sizing {
    /// Connected vehicles, one agent each.
    pub vehicles: usize,
    /// Whether the mode sends V2V payloads (every mode but `noncollab`).
    pub sends: bool,
    /// Largest V2V payload.
    pub max_payload_bytes: usize,
    /// Most payloads a receiver may have waiting for a permit at once.
    pub held: usize,
}

impl Sizing {
    /// The sizes a session fixes.
    pub fn of(session: &Session) -> Sizing {
        Sizing {
            vehicles: session.episode.vehicles,
            sends: session.comm != CommMode::Noncollab,
            max_payload_bytes: session.max_payload_bytes,
            held: session.max_held_payloads,
        }
    }
}

fn header_only(subscribers: usize) -> SliceChannelConfig {
    SliceChannelConfig { max_slice_len: 1, max_subscribers: subscribers, subscriber_buffer: 4, ..SliceChannelConfig::default() }
}

fn observations() -> SliceChannelConfig {
    SliceChannelConfig { max_slice_len: MAX_OBSERVATION_BYTES, max_subscribers: 1, ..SliceChannelConfig::default() }
}

fn payloads(s: &Sizing) -> SliceChannelConfig {
    SliceChannelConfig {
        max_slice_len: s.max_payload_bytes,
        max_subscribers: s.vehicles.max(2),
        subscriber_buffer: s.held + 2,
        subscriber_max_borrowed: s.held + 2,
        ..SliceChannelConfig::default()
    }
}

/// The orchestrator's ends: every service of the route (kept alive here), the subscribers
/// and publishers it uses itself.
pub struct OrchestratorEnds {
    _services: Services,
    /// Agent v's controls, for the receive counters they carry.
    pub ctrl_subs: Vec<SliceSubscriber<ControlMsg>>,
    /// Agent v's permits.
    pub permit_pubs: Vec<SlicePublisher<PermitHeader>>,
    /// (sender, its V2V service's subscriber): the orchestrator reads every payload's header.
    pub v2v_subs: Vec<(u32, SliceSubscriber<PayloadHeader>)>,
    /// The simulator's ground truth.
    pub truth_sub: SliceSubscriber<TruthHeader>,
    /// Start and vehicles ended, to the simulator.
    pub to_sim_pub: SlicePublisher<OrchToSimHeader>,
}

/// Every service of a route, held by its creator.
struct Services {
    _obs: Vec<SliceChannel<ObsHeader>>,
    _ctrl: Vec<SliceChannel<ControlMsg>>,
    _permits: Vec<SliceChannel<PermitHeader>>,
    _v2v: Vec<SliceChannel<PayloadHeader>>,
    _truth: SliceChannel<TruthHeader>,
    _to_sim: SliceChannel<OrchToSimHeader>,
}

impl OrchestratorEnds {
    /// Creates every service of the route, sized by `s`.
    pub fn create(node: &RunNode, s: &Sizing) -> Result<OrchestratorEnds, BusError> {
        let (mut obs, mut ctrl, mut ctrl_subs, mut permits, mut permit_pubs, mut v2v, mut v2v_subs) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for v in 0..s.vehicles as u32 {
            obs.push(SliceChannel::<ObsHeader>::create(node, &service::obs(v), &observations())?);
            let c = SliceChannel::<ControlMsg>::create(node, &service::ctrl(v), &header_only(2))?;
            ctrl_subs.push(c.subscriber()?);
            ctrl.push(c);
            let p = SliceChannel::<PermitHeader>::create(node, &service::deliver(v), &header_only(1))?;
            permit_pubs.push(p.publisher()?);
            permits.push(p);
            if s.sends {
                let ch = SliceChannel::<PayloadHeader>::create(node, &service::v2v(v), &payloads(s))?;
                v2v_subs.push((v, ch.subscriber()?));
                v2v.push(ch);
            }
        }
        let truth = SliceChannel::<TruthHeader>::create(node, service::TRUTH, &header_only(1))?;
        let truth_sub = truth.subscriber()?;
        let to_sim = SliceChannel::<OrchToSimHeader>::create(node, service::ORCH_TO_SIM, &header_only(1))?;
        let to_sim_pub = to_sim.publisher()?;
        let services = Services { _obs: obs, _ctrl: ctrl, _permits: permits, _v2v: v2v, _truth: truth, _to_sim: to_sim };
        Ok(OrchestratorEnds { _services: services, ctrl_subs, permit_pubs, v2v_subs, truth_sub, to_sim_pub })
    }
}

/// The simulator's ends.
pub struct SimulatorEnds {
    /// Vehicle v's observations.
    pub obs_pubs: Vec<SlicePublisher<ObsHeader>>,
    _ctrl: Vec<SliceChannel<ControlMsg>>,
    /// Agent v's controls.
    pub ctrl_subs: Vec<SliceSubscriber<ControlMsg>>,
    /// The ground truth, to the orchestrator.
    pub truth_pub: SlicePublisher<TruthHeader>,
    /// Start and vehicles ended, from the orchestrator.
    pub end_sub: SliceSubscriber<OrchToSimHeader>,
}

impl SimulatorEnds {
    /// Opens the simulator's ends of a route of `vehicles` vehicles.
    pub fn open(node: &RunNode, vehicles: usize) -> Result<SimulatorEnds, BusError> {
        let obs_pubs: Vec<_> = (0..vehicles).map(|v| SliceChannel::<ObsHeader>::open(node, &service::obs(v as u32))?.publisher()).collect::<Result<_, _>>()?;
        let ctrl: Vec<_> = (0..vehicles).map(|v| SliceChannel::<ControlMsg>::open(node, &service::ctrl(v as u32))).collect::<Result<_, _>>()?;
        let ctrl_subs: Vec<_> = ctrl.iter().map(|c| c.subscriber()).collect::<Result<_, _>>()?;
        let truth_pub = SliceChannel::<TruthHeader>::open(node, service::TRUTH)?.publisher()?;
        let end_sub = SliceChannel::<OrchToSimHeader>::open(node, service::ORCH_TO_SIM)?.subscriber()?;
        Ok(SimulatorEnds { obs_pubs, _ctrl: ctrl, ctrl_subs, truth_pub, end_sub })
    }
}

/// Agent v's ends.
pub struct AgentEnds {
    /// Its observations.
    pub obs_sub: SliceSubscriber<ObsHeader>,
    /// Its permits.
    pub permit_sub: SliceSubscriber<PermitHeader>,
    /// Its controls.
    pub ctrl_pub: SlicePublisher<ControlMsg>,
    /// Its V2V service (when the mode sends).
    pub v2v_pub: Option<SlicePublisher<PayloadHeader>>,
    /// Every other vehicle's V2V service, by sender (when the mode sends).
    pub v2v_subs: Vec<(u32, SliceSubscriber<PayloadHeader>)>,
}

impl AgentEnds {
    /// Opens vehicle `vehicle`'s ends of a route of `vehicles` vehicles.
    pub fn open(node: &RunNode, vehicle: u32, vehicles: u32, sends: bool) -> Result<AgentEnds, BusError> {
        let obs_sub = SliceChannel::<ObsHeader>::open(node, &service::obs(vehicle))?.subscriber()?;
        let permit_sub = SliceChannel::<PermitHeader>::open(node, &service::deliver(vehicle))?.subscriber()?;
        let ctrl_pub = SliceChannel::<ControlMsg>::open(node, &service::ctrl(vehicle))?.publisher()?;
        let v2v_pub = if sends { Some(SliceChannel::<PayloadHeader>::open(node, &service::v2v(vehicle))?.publisher()?) } else { None };
        let v2v_subs = if sends {
            (0..vehicles)
                .filter(|&s| s != vehicle)
                .map(|s| Ok((s, SliceChannel::<PayloadHeader>::open(node, &service::v2v(s))?.subscriber()?)))
                .collect::<Result<_, BusError>>()?
        } else {
            Vec::new()
        };
        Ok(AgentEnds { obs_sub, permit_sub, ctrl_pub, v2v_pub, v2v_subs })
    }
}

/// A bridge's ends in its domain (`laco_runtime::bridge`): the subscribers whose samples it
/// sends to the other hosts, and the publishers on which it republishes theirs. Each list
/// pairs a vehicle with its port.
pub struct BridgeEnds {
    /// The services a host's bridge created (none for the hub, which opens domain 0's).
    _created: Created,
    pub obs_subs: Vec<(u32, SliceSubscriber<ObsHeader>)>,
    pub obs_pubs: Vec<(u32, SlicePublisher<ObsHeader>)>,
    pub ctrl_subs: Vec<(u32, SliceSubscriber<ControlMsg>)>,
    pub ctrl_pubs: Vec<(u32, SlicePublisher<ControlMsg>)>,
    pub permit_subs: Vec<(u32, SliceSubscriber<PermitHeader>)>,
    pub permit_pubs: Vec<(u32, SlicePublisher<PermitHeader>)>,
    /// Payloads published in this domain (by its own agents), by sender.
    pub v2v_subs: Vec<(u32, SliceSubscriber<PayloadHeader>)>,
    /// Payloads of senders placed elsewhere, republished here, by sender.
    pub v2v_pubs: Vec<(u32, SlicePublisher<PayloadHeader>)>,
}

/// The services a host's bridge created, kept until it exits.
#[derive(Default)]
struct Created {
    _obs: Vec<SliceChannel<ObsHeader>>,
    _ctrl: Vec<SliceChannel<ControlMsg>>,
    _permits: Vec<SliceChannel<PermitHeader>>,
    _v2v: Vec<SliceChannel<PayloadHeader>>,
}

impl BridgeEnds {
    fn empty() -> BridgeEnds {
        BridgeEnds {
            _created: Created::default(),
            obs_subs: Vec::new(),
            obs_pubs: Vec::new(),
            ctrl_subs: Vec::new(),
            ctrl_pubs: Vec::new(),
            permit_subs: Vec::new(),
            permit_pubs: Vec::new(),
            v2v_subs: Vec::new(),
            v2v_pubs: Vec::new(),
        }
    }

    /// The hub's ends in domain 0 (which the orchestrator created): for every vehicle placed
    /// on another host, the ends its agent would hold (observations and permits to send
    /// out, controls and payloads to publish); the payloads of host 0's own agents.
    pub fn open_hub(node: &RunNode, placement: &[u32], sends: bool) -> Result<BridgeEnds, BusError> {
        let mut e = BridgeEnds::empty();
        for (v, &host) in placement.iter().enumerate() {
            let v = v as u32;
            if host != 0 {
                e.obs_subs.push((v, SliceChannel::<ObsHeader>::open(node, &service::obs(v))?.subscriber()?));
                e.permit_subs.push((v, SliceChannel::<PermitHeader>::open(node, &service::deliver(v))?.subscriber()?));
                e.ctrl_pubs.push((v, SliceChannel::<ControlMsg>::open(node, &service::ctrl(v))?.publisher()?));
            }
            if sends {
                let ch = SliceChannel::<PayloadHeader>::open(node, &service::v2v(v))?;
                if host == 0 {
                    e.v2v_subs.push((v, ch.subscriber()?));
                } else {
                    e.v2v_pubs.push((v, ch.publisher()?));
                }
            }
        }
        Ok(e)
    }

    /// Host `host`'s ends, creating its domain's services (sized by `s` as domain 0's are):
    /// observations and permits to publish and controls to take out for its own vehicles;
    /// every vehicle's payload service, taken out for its own vehicles and republished for
    /// the others.
    pub fn create_host(node: &RunNode, host: u32, placement: &[u32], s: &Sizing) -> Result<BridgeEnds, BusError> {
        let mut e = BridgeEnds::empty();
        for (v, &at) in placement.iter().enumerate() {
            let v = v as u32;
            if at == host {
                let obs = SliceChannel::<ObsHeader>::create(node, &service::obs(v), &observations())?;
                e.obs_pubs.push((v, obs.publisher()?));
                let ctrl = SliceChannel::<ControlMsg>::create(node, &service::ctrl(v), &header_only(1))?;
                e.ctrl_subs.push((v, ctrl.subscriber()?));
                let permits = SliceChannel::<PermitHeader>::create(node, &service::deliver(v), &header_only(1))?;
                e.permit_pubs.push((v, permits.publisher()?));
                e._created._obs.push(obs);
                e._created._ctrl.push(ctrl);
                e._created._permits.push(permits);
            }
            if s.sends {
                let ch = SliceChannel::<PayloadHeader>::create(node, &service::v2v(v), &payloads(s))?;
                if at == host {
                    e.v2v_subs.push((v, ch.subscriber()?));
                } else {
                    e.v2v_pubs.push((v, ch.publisher()?));
                }
                e._created._v2v.push(ch);
            }
        }
        Ok(e)
    }
}
