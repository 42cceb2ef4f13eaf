//! The driving model's communication modes, one file each: what a vehicle sends
//! ([`ModelMode::produce`]), how a receiver checks and decodes a body
//! ([`ModelMode::decode`], over the body formats of [`super::codec`]) and what the decoded
//! payloads add to its decision ([`ModelMode::fuse`]). [`super::CommAgent`] owns the model
//! and the tick (the ego prefix, the ego `<act>` step) and asks its mode for the rest.
//!
//! Adding a mode: a variant of [`laco_proto::CommMode`], a file here implementing
//! [`ModelMode`], and its line in [`for_mode`].

mod laco;
mod language;
mod naive_kv;
pub(super) mod noncollab;
mod visual;

use laco_model::candle_core::Device;
use laco_model::vla::VisualTokens;
use laco_proto::payload::PayloadError;
use laco_proto::{CommMode, CommOptions};

use super::codec::{Body, ModelShape, Outgoing, Received};
use super::{CommAgent, Result, Tick};
use crate::laco::fusion::Fusion;

/// One communication mode of the driving model (module docs).
pub trait ModelMode: Send + Sync {
    /// The mode's name on the wire and on the command line.
    fn mode(&self) -> CommMode;

    /// Whether the agent solves ILD's realignment W_a for it (when `opts` asks for latent
    /// steps).
    fn uses_latent_steps(&self) -> bool {
        false
    }

    /// Whether the ego `<act>` step keeps its attention for this mode at `opts`.
    fn ego_attention(&self, _opts: &CommOptions) -> bool {
        false
    }

    /// What this vehicle sends this tick (`None`: nothing).
    fn produce(&self, agent: &CommAgent, tick: &mut Tick) -> Result<Option<Outgoing>>;

    /// Checks a body (its header already verified, its mode the run's) against the
    /// receiver's model and decodes it.
    fn decode(&self, body: &Body, shape: &ModelShape, device: &Device) -> std::result::Result<Received, PayloadError>;

    /// What `received` (sender, payload; not empty) adds to the decision's suffix;
    /// `None`: the mode decides ego-only.
    fn fuse(&self, agent: &CommAgent, tick: &Tick, received: &[(u32, Received)]) -> Result<Option<Suffix>>;
}

/// What received payloads add to the `<act>` query's suffix.
#[derive(Default)]
pub struct Suffix {
    /// `<ctx>` words (language).
    pub context: Vec<u32>,
    /// `<vis>` blocks (visual).
    pub visual: Vec<VisualTokens>,
    /// Foreign KV the query attends to, and where the query then sits (KV modes).
    pub fusion: Option<Fusion>,
}

/// The mode `mode` of the driving model; `None` for one that does not go through the
/// model (`perception` feeds the drivers' late fusion, [`crate::late_fusion`]).
pub fn for_mode(mode: CommMode) -> Option<&'static dyn ModelMode> {
    match mode {
        CommMode::Noncollab => Some(&noncollab::Noncollab),
        CommMode::Language => Some(&language::Language),
        CommMode::Visual => Some(&visual::Visual),
        CommMode::NaiveKv => Some(&naive_kv::NaiveKv),
        CommMode::Laco => Some(&laco::Laco),
        CommMode::Perception => None,
    }
}

/// The error for a decoded payload of another kind than the mode's.
fn not_ours(sender: u32, mode: CommMode) -> laco_model::ModelError {
    laco_model::ModelError::Input(format!("vehicle {sender}'s payload does not belong to a {mode} run"))
}

/// The speaker word of vehicle `sender` (`<unk>` beyond the vocabulary's agent ids).
fn agent_word(agent: &CommAgent, sender: u32) -> u32 {
    agent.vla().vocab().id(&sender.to_string()).unwrap_or(laco_model::vla::special::UNK)
}

/// The received KV caches, refusing any other kind of payload.
fn kv_caches(received: &[(u32, Received)], mode: CommMode) -> Result<Vec<laco_model::KvCache>> {
    received
        .iter()
        .map(|(s, r)| match r {
            Received::Kv(c) => Ok(c.clone()),
            _ => Err(not_ours(*s, mode)),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_model_mode_is_registered_under_its_own_name() {
        for mode in [CommMode::Noncollab, CommMode::Language, CommMode::Visual, CommMode::NaiveKv, CommMode::Laco] {
            assert_eq!(for_mode(mode).map(|m| m.mode()), Some(mode));
            assert!(mode.uses_model() || mode == CommMode::Noncollab);
        }
        assert!(for_mode(CommMode::Perception).is_none(), "late fusion is the drivers'");
    }
}
