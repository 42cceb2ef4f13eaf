//! The runtime's messages, named by direction, and the versioned V2V payload format.
//!
//! | service | from → to | header | body |
//! |---|---|---|---|
//! | `sim/obs/<v>` | sim → agent v | [`ObsHeader`] | the observation, encoded by the sender |
//! | `agent/ctrl/<v>` | agent v → sim | [`ControlMsg`] | empty |
//! | `sim/truth` | sim → orchestrator | [`TruthHeader`] | empty |
//! | `orch/deliver/<v>` | orchestrator → agent v | [`PermitHeader`] | empty |
//! | `orch/sim` | orchestrator → sim | [`OrchToSimHeader`] | empty |
//! | `v2v/out/<v>` | agent v → other agents, orchestrator | [`PayloadHeader`] | the payload |
//!
//! The headers are grouped by direction, one module each ([`sim_to_agent`], [`agent_to_sim`],
//! [`sim_to_orch`], [`orch_to_agent`], [`orch_to_sim`]; agent to agent is
//! [`crate::payload`]) and re-exported here. Every header is `#[repr(C)]` with a fixed type
//! name; every field that came from another process is checked by its reader before use.
//!
//! ## The tick protocol
//!
//! A route has three kinds of process, side by side in `laco-runtime`: the orchestrator
//! (`laco run`: `laco_runtime::orchestrator`), the simulator (`laco process simulator`:
//! `laco_runtime::simulator`) and one agent per connected vehicle (`laco process agent`:
//! `laco_runtime::agent`). The services, who creates, publishes and subscribes to each:
//! [`crate::ports`].
//!
//! Start-up:
//! 1. the orchestrator creates every service above, writes the [`Session`](crate::Session)
//!    and spawns the simulator and the agents;
//! 2. each child opens its ports, then announces [`READY_TICK`] (the simulator on
//!    `sim/truth`, agent v on `agent/ctrl/<v>`);
//! 3. once all have, the orchestrator sends `start` on `orch/sim`.
//!
//! Each tick k:
//! 1. the simulator publishes each driving vehicle's observation of tick k (`sim/obs/<v>`)
//!    and the ground truth of tick k (`sim/truth`);
//! 2. on that truth, the orchestrator reads the headers of the payloads sent during tick
//!    k − 1 (`v2v/out/*`), decides each one's fate per receiver with the channel model, and
//!    publishes every driving vehicle's permit of tick k (`orch/deliver/<v>`), empty or not;
//! 3. agent v, holding its observation and permit of tick k, fuses what the permit delivers
//!    (payloads wait in shared memory from their publication until a permit names them),
//!    decides, publishes its own payload of tick k (`v2v/out/<v>`), then its control with
//!    its receive counters (`agent/ctrl/<v>`);
//! 4. the simulator, once it has the control of tick k of every driving vehicle (a vehicle
//!    silent for the communication timeout, or whose agent the orchestrator reports dead on
//!    `orch/sim`, ends its route), steps the world to tick k + 1.
//!
//! End: the simulator publishes a last truth marked `done`, writes its results and exits;
//! agents end with their vehicles; the orchestrator reaps every child and removes the
//! run's shared memory.

use iceoryx2::prelude::ZeroCopySend;

/// The tick value of the start-up handshake: the simulator (on `sim/truth`) and every agent
/// (on `agent/ctrl/<v>`) announce with it that all their ports exist; the orchestrator then
/// tells the simulator to start, so nobody publishes before everyone listens.
pub const READY_TICK: u64 = u64::MAX;

/// Most connected vehicles a run may have (fixed-size arrays in the headers).
pub const MAX_VEHICLES: usize = 32;
/// Most delivery decisions one permit carries.
pub const MAX_PERMITS: usize = 128;
/// Most flipped byte offsets one delivery decision carries.
pub const MAX_FLIPS: usize = 8;

pub mod service {
    //! Service names under a run's prefix.
    pub fn obs(v: u32) -> String {
        format!("laco/sim/obs/{v}")
    }
    pub fn ctrl(v: u32) -> String {
        format!("laco/agent/ctrl/{v}")
    }
    pub const TRUTH: &str = "laco/sim/truth";
    pub const ORCH_TO_SIM: &str = "laco/orch/sim";
    pub fn deliver(v: u32) -> String {
        format!("laco/orch/deliver/{v}")
    }
    pub fn v2v(v: u32) -> String {
        format!("laco/v2v/out/{v}")
    }
}

pub mod sim_to_agent {
    //! The simulator to agent v, on `sim/obs/<v>`.
    use super::*;

    /// An observation for one vehicle and tick.
    #[derive(Debug, Default, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
    #[repr(C)]
    #[type_name("laco::ObsHeader/1")]
    pub struct ObsHeader {
        pub tick: u64,
        pub time_s: f64,
        pub vehicle: u32,
        /// 1 while the vehicle drives its route, 0 once its route has ended.
        pub active: u32,
        pub body_len: u64,
    }
}
pub use sim_to_agent::*;

pub mod agent_to_sim {
    //! Agent v to the simulator (and the orchestrator, for the counters), on `agent/ctrl/<v>`.
    use super::*;

    /// A control decision (CARLA convention: steer in [-1, 1], positive right).
    #[derive(Debug, Default, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
    #[repr(C)]
    #[type_name("laco::ControlMsg/3")]
    pub struct ControlMsg {
        pub tick: u64,
        pub vehicle: u32,
        /// 1 if a V2V payload was published for this tick.
        pub sent_payload: u32,
        pub steer: f64,
        pub throttle: f64,
        pub brake: f64,
        /// Time the agent took to decide, nanoseconds.
        pub decide_ns: u64,
        /// The agent's receive counters, reported with every control so that the orchestrator
        /// has them however the agent ends (the simulator records them).
        pub counts: ReceiveCounts,
        /// What the driver decided before its controller (for recordings).
        pub decision: DecisionMsg,
    }

    /// A driver's decision ([`laco_sim::driver::Decision`]) in fixed-size form.
    #[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
    #[repr(C)]
    #[type_name("laco::DecisionMsg/1")]
    pub struct DecisionMsg {
        /// 1 when the driver said what it decided (the fields below mean something).
        pub known: u32,
        /// 1 when it stops for something at `stop_m`.
        pub stops: u32,
        pub v_des: f64,
        pub stop_m: f64,
        pub lead_mps: f64,
        pub shift_m: f64,
    }

    impl DecisionMsg {
        pub fn new(d: Option<laco_sim::driver::Decision>) -> DecisionMsg {
            match d {
                Some(d) => DecisionMsg { known: 1, stops: u32::from(d.stop_m.is_some()), v_des: d.v_des, stop_m: d.stop_m.unwrap_or(0.0), lead_mps: d.lead_mps, shift_m: d.shift_m },
                None => DecisionMsg::default(),
            }
        }

        /// The decision, if one was sent and every field is finite (it came from another
        /// process).
        pub fn decision(&self) -> Option<laco_sim::driver::Decision> {
            let finite = [self.v_des, self.stop_m, self.lead_mps, self.shift_m].iter().all(|x| x.is_finite());
            (self.known == 1 && finite).then_some(laco_sim::driver::Decision { v_des: self.v_des, stop_m: (self.stops == 1).then_some(self.stop_m), lead_mps: self.lead_mps, shift_m: self.shift_m })
        }
    }

    /// Payloads addressed to one vehicle so far.
    #[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
    #[repr(C)]
    #[type_name("laco::ReceiveCounts/1")]
    pub struct ReceiveCounts {
        /// Checked and fused.
        pub accepted: u64,
        /// Rejected as corrupt.
        pub rejected: u64,
        /// Permitted but missing (never held: its buffer overflowed).
        pub missing: u64,
    }
}
pub use agent_to_sim::*;

pub mod sim_to_orch {
    //! The simulator to the orchestrator, on `sim/truth`.
    use super::*;

    /// One connected vehicle in the ground truth of a tick.
    #[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
    #[repr(C)]
    pub struct TruthEntry {
        pub x: f64,
        pub y: f64,
        pub yaw: f64,
        pub speed: f64,
        /// 1 while driving its route.
        pub active: u32,
        pub _pad: u32,
    }

    /// The ground truth the orchestrator needs: where every connected vehicle is.
    #[derive(Debug, Clone, Copy, ZeroCopySend)]
    #[repr(C)]
    #[type_name("laco::TruthHeader/1")]
    pub struct TruthHeader {
        pub tick: u64,
        pub time_s: f64,
        /// 1 once every vehicle has finished (the run is over).
        pub done: u32,
        pub vehicles: u32,
        pub entries: [TruthEntry; MAX_VEHICLES],
    }

    impl Default for TruthHeader {
        fn default() -> Self {
            Self { tick: 0, time_s: 0.0, done: 0, vehicles: 0, entries: [TruthEntry::default(); MAX_VEHICLES] }
        }
    }
}
pub use sim_to_orch::*;

pub mod orch_to_agent {
    //! The orchestrator to agent v, on `orch/deliver/<v>`.
    use super::*;

    /// What a receiver does with one message.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    #[repr(u32)]
    pub enum PermitKind {
        /// Consume it this tick.
        Deliver = 0,
        /// It will never be delivered (lost, out of range, expired): release it.
        Discard = 1,
        /// Consume it with `flips` bytes flipped (corrupted in transit).
        DeliverFlipped = 2,
        /// Consume only its first `param` bytes (truncated in transit).
        DeliverTruncated = 3,
    }

    impl PermitKind {
        pub fn from_u32(v: u32) -> Option<PermitKind> {
            match v {
                0 => Some(PermitKind::Deliver),
                1 => Some(PermitKind::Discard),
                2 => Some(PermitKind::DeliverFlipped),
                3 => Some(PermitKind::DeliverTruncated),
                _ => None,
            }
        }
    }

    /// The orchestrator's decision on one message for one receiver.
    #[derive(Debug, Default, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
    #[repr(C)]
    pub struct PermitEntry {
        pub sender: u32,
        /// A [`PermitKind`].
        pub kind: u32,
        pub seq: u64,
        /// Truncated length, or the number of flips used.
        pub param: u64,
        /// Simulated delay of the delivery, nanoseconds.
        pub delay_ns: u64,
        pub flips: [u64; MAX_FLIPS],
    }

    /// Which messages a receiver may consume at a tick.
    #[derive(Debug, Clone, Copy, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
    #[repr(C)]
    #[type_name("laco::PermitHeader/1")]
    pub struct PermitHeader {
        pub tick: u64,
        pub vehicle: u32,
        pub count: u32,
        pub entries: [PermitEntry; MAX_PERMITS],
    }

    impl Default for PermitHeader {
        fn default() -> Self {
            Self { tick: 0, vehicle: 0, count: 0, entries: [PermitEntry::default(); MAX_PERMITS] }
        }
    }
}
pub use orch_to_agent::*;

pub mod orch_to_sim {
    //! The orchestrator to the simulator, on `orch/sim`.
    use super::*;

    /// Why the orchestrator ended a vehicle's route.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    #[repr(u32)]
    pub enum VehicleEnd {
        AgentCrashed = 1,
        CommTimeout = 2,
    }

    /// Orchestrator → sim, one of two messages ([`OrchToSimHeader::kind`]): **start** (once every
    /// process is ready), or **vehicles ended** (the vehicles whose agents are gone, with why).
    #[derive(Debug, Clone, Copy, ZeroCopySend)]
    #[repr(C)]
    #[type_name("laco::OrchToSimHeader/1")]
    pub struct OrchToSimHeader {
        /// [`OrchToSimHeader::START`] or [`OrchToSimHeader::VEHICLES_ENDED`].
        pub kind: u32,
        /// Entries of `ended` in use (vehicles ended).
        pub count: u32,
        /// (vehicle, reason as [`VehicleEnd`]) pairs (vehicles ended).
        pub ended: [[u32; 2]; MAX_VEHICLES],
    }

    impl OrchToSimHeader {
        pub const START: u32 = 1;
        pub const VEHICLES_ENDED: u32 = 2;

        /// Every process is ready: start ticking.
        pub fn start() -> Self {
            Self { kind: Self::START, ..Self::default() }
        }

        /// No vehicle yet; [`OrchToSimHeader::push`] adds them.
        pub fn vehicles_ended() -> Self {
            Self { kind: Self::VEHICLES_ENDED, ..Self::default() }
        }

        /// Adds vehicle `v`, ended for `reason` (at most [`MAX_VEHICLES`]; more are dropped).
        pub fn push(&mut self, v: u32, reason: VehicleEnd) {
            if (self.count as usize) < MAX_VEHICLES {
                self.ended[self.count as usize] = [v, reason as u32];
                self.count += 1;
            }
        }

        /// The ended vehicles this message carries (none for a start).
        pub fn ended(&self) -> &[[u32; 2]] {
            if self.kind == Self::VEHICLES_ENDED { &self.ended[..(self.count as usize).min(MAX_VEHICLES)] } else { &[] }
        }
    }

    impl Default for OrchToSimHeader {
        fn default() -> Self {
            Self { kind: 0, count: 0, ended: [[0; 2]; MAX_VEHICLES] }
        }
    }
}
pub use orch_to_sim::*;
