//! `noncollab`: the model drives alone; nothing is sent, nothing is read.

use laco_model::candle_core::Device;
use laco_proto::CommMode;
use laco_proto::payload::PayloadError;

use super::{Body, CommAgent, ModelMode, ModelShape, Outgoing, Received, Result, Suffix, Tick};

pub struct Noncollab;

impl ModelMode for Noncollab {
    fn mode(&self) -> CommMode {
        CommMode::Noncollab
    }

    fn produce(&self, _agent: &CommAgent, _tick: &mut Tick) -> Result<Option<Outgoing>> {
        Ok(None)
    }

    fn decode(&self, _body: &Body, _shape: &ModelShape, _device: &Device) -> std::result::Result<Received, PayloadError> {
        Err(PayloadError::Content("mode noncollab carries no model payload".into()))
    }

    fn fuse(&self, _agent: &CommAgent, _tick: &Tick, _received: &[(u32, Received)]) -> Result<Option<Suffix>> {
        Ok(None)
    }
}
