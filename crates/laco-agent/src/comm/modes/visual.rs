//! `visual`: the projected observation tokens of the sender's prefix; the receiver reads
//! each sender's as a `<vis> <agent> s` block before `<act>`.

use laco_model::candle_core::Device;
use laco_model::vla::VisualTokens;
use laco_proto::CommMode;
use laco_proto::payload::PayloadError;

use super::{Body, CommAgent, ModelMode, ModelShape, Outgoing, Received, Result, Suffix, Tick, agent_word, not_ours};
use crate::comm::codec;

pub struct Visual;

impl ModelMode for Visual {
    fn mode(&self) -> CommMode {
        CommMode::Visual
    }

    fn produce(&self, _agent: &CommAgent, tick: &mut Tick) -> Result<Option<Outgoing>> {
        Ok(Some(Outgoing::Visual(tick.obs_tokens.clone())))
    }

    fn decode(&self, body: &Body, shape: &ModelShape, device: &Device) -> std::result::Result<Received, PayloadError> {
        codec::decode_visual(body, shape, device)
    }

    fn fuse(&self, agent: &CommAgent, _tick: &Tick, received: &[(u32, Received)]) -> Result<Option<Suffix>> {
        let mut visual = Vec::new();
        for (s, r) in received {
            let Received::Visual(t) = r else { return Err(not_ours(*s, self.mode())) };
            visual.push(VisualTokens { agent_word: agent_word(agent, *s), tokens: t.clone() });
        }
        Ok(Some(Suffix { visual, ..Suffix::default() }))
    }
}
