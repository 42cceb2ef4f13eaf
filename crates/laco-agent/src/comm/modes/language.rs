//! `language`: the sender's reasoning text (objects, scene, intent, action) decoded after
//! `<desc>`, as word ids; the receiver reads it as `<ctx> <agent> s : words` before `<act>`.

use laco_model::candle_core::Device;
use laco_model::vla::{Prompt, special};
use laco_proto::CommMode;
use laco_proto::payload::PayloadError;

use super::{Body, CommAgent, ModelMode, ModelShape, Outgoing, Received, Result, Suffix, Tick, agent_word, not_ours};
use crate::comm::codec;
use crate::features;

pub struct Language;

impl ModelMode for Language {
    fn mode(&self) -> CommMode {
        CommMode::Language
    }

    fn produce(&self, agent: &CommAgent, tick: &mut Tick) -> Result<Option<Outgoing>> {
        let vla = agent.vla();
        let max_words = agent.options().max_words;
        let marks = features::describe_marks(agent.layout(), &tick.frame);
        let ids = if marks.is_empty() {
            let mut cache = tick.prefix_cache.clone();
            vla.describe_after_prefix(&mut cache, &tick.prefix, &tick.frame, max_words)?
        } else {
            // The description slots are set only where the model describes, so the
            // driving prefix cannot be reused: a prefill of its own.
            let frame = features::describing(&tick.frame, &marks);
            vla.describe_ids(&Prompt { frame: &frame, instruction: &tick.instruction, context: &[], visual: &[] }, max_words)?
        };
        Ok(Some(Outgoing::Text(ids)))
    }

    fn decode(&self, body: &Body, shape: &ModelShape, _device: &Device) -> std::result::Result<Received, PayloadError> {
        codec::decode_text(body, shape)
    }

    fn fuse(&self, agent: &CommAgent, _tick: &Tick, received: &[(u32, Received)]) -> Result<Option<Suffix>> {
        let colon = agent.vla().vocab().id(":").unwrap_or(special::UNK);
        let mut context = Vec::new();
        for (s, r) in received {
            let Received::Text(ids) = r else { return Err(not_ours(*s, self.mode())) };
            context.extend([special::AGENT, agent_word(agent, *s), colon]);
            context.extend(ids);
        }
        Ok(Some(Suffix { context, ..Suffix::default() }))
    }
}
