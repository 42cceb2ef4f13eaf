//! `naive-kv`: the whole cache after the prefix, the ego's `<act>` step and the ILD latent
//! steps, every layer; the receiver's `<act>` query attends to it at every layer.

use laco_model::candle_core::Device;
use laco_proto::CommMode;
use laco_proto::payload::PayloadError;

use super::{Body, CommAgent, ModelMode, ModelShape, Outgoing, Received, Result, Suffix, Tick, kv_caches};
use crate::comm::codec;
use crate::laco::{fusion, ild};

pub struct NaiveKv;

impl ModelMode for NaiveKv {
    fn mode(&self) -> CommMode {
        CommMode::NaiveKv
    }

    fn uses_latent_steps(&self) -> bool {
        true
    }

    fn produce(&self, agent: &CommAgent, tick: &mut Tick) -> Result<Option<Outgoing>> {
        let ego = agent.ego_step(tick)?;
        let mut cache = ego.cache;
        if let Some(r) = agent.realignment() {
            ild::latent_steps_with(&agent.vla().lm, r, &mut cache, &ego.hidden, agent.options().steps(), false, agent.latent_exec())?;
        }
        Ok(Some(Outgoing::Kv(cache)))
    }

    fn decode(&self, body: &Body, shape: &ModelShape, device: &Device) -> std::result::Result<Received, PayloadError> {
        codec::decode_kv(body, shape, device)
    }

    fn fuse(&self, agent: &CommAgent, tick: &Tick, received: &[(u32, Received)]) -> Result<Option<Suffix>> {
        let caches = kv_caches(received, self.mode())?;
        let fusion = fusion::fuse(&agent.vla().lm, &caches, None, tick.prefix.prefix as u32)?;
        Ok(Some(Suffix { fusion: Some(fusion), ..Suffix::default() }))
    }
}
