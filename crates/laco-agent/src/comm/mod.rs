//! The model's communication modes inside one agent, tick by tick (`laco run --comm`):
//!
//! 1. [`CommAgent::prefill`]: features of the ego's own observation → the **ego prefix**
//!    prefilled once ([`Vla::prefill_prefix`]: its KV cache, projected observation tokens
//!    and last hidden state). Nothing received changes it, so it is never recomputed
//!    ("latent prefilling").
//! 2. [`CommAgent::decide`]: what arrived is fused and only the suffix runs on top of the
//!    prefix: `<ctx>` text (language), `<vis>` blocks (visual) or foreign KV attended to by
//!    the `<act>` query (naive KV at every layer, LACO at layers `< L_comm` only, see
//!    [`crate::laco::fusion`]). With nothing received (or `noncollab`) the decision is the
//!    ego-only `<act>` step.
//! 3. [`CommAgent::outgoing`]: what this vehicle sends (one file per mode in [`modes`]):
//!    * `language`: the reasoning text decoded after `<desc>` (objects, scene, intent,
//!      action), word ids;
//!    * `visual`: the projected observation tokens of the prefix;
//!    * `naive-kv`: the whole cache after the prefix, the ego's `<act>` step and m ILD
//!      latent steps, every layer;
//!    * `laco`: ILD → CHSA → SSKD (see `modes/laco.rs`).
//!
//!    The ego-only `<act>` step runs once per tick whatever was received (one token on
//!    the prefix's cache); a vehicle that fused something for its own decision runs it in
//!    addition, for its payload.
//!
//! [`codec`] puts these on the wire and checks what comes off it; each mode of [`modes`]
//! says which body format it reads and how it fuses it.

pub mod codec;
pub mod modes;

use std::sync::Arc;

use laco_proto::{CommMode, CommOptions};
use laco_model::candle_core::Tensor;
use laco_model::vla::{Frame, Motion, Prompt, PromptLayout, Vla, special};
use laco_model::{Exec, ForwardOptions, KvCache, ModelError};
use laco_sim::observation::Observation;
use laco_sim::sensors::RigSpec;

use crate::features::{self, EgoMemory};
use crate::laco::{fusion, ild};
use crate::text;
pub use codec::{ModelShape, Outgoing, Received};
use modes::ModelMode;

type Result<T> = std::result::Result<T, ModelError>;

/// The ego-only `<act>` step after the prefix.
#[derive(Clone, Debug)]
struct EgoStep {
    /// `<act>`'s attention per layer `[heads, 1, T + 1]` (when CHSA without latent steps
    /// needs it).
    attention: Option<Vec<Tensor>>,
    motion: Motion,
    /// The prefix's cache with `<act>` appended (T + 1 entries): where ILD continues.
    cache: KvCache,
    /// `<act>`'s final hidden state `[1, d]`, which the driving loss trains: ILD's `h^(0)`.
    hidden: Tensor,
}

/// One tick's prefilled ego state.
#[derive(Clone, Debug)]
pub struct Tick {
    frame: Frame,
    /// The prefix's cache: the paper's `KV_prefill` (T tokens).
    prefix_cache: KvCache,
    prefix: PromptLayout,
    obs_tokens: Tensor,
    ego: Option<EgoStep>,
    /// The instruction's words (a description from a frame of its own needs them).
    instruction: Vec<u32>,
}

impl Tick {
    /// Tokens of the ego prefix.
    pub fn prefix_len(&self) -> usize {
        self.prefix.prefix
    }

    /// Where the observation tokens (patches, then objects) sit in the prefix: CHSA's
    /// candidates.
    pub fn obs_range(&self) -> std::ops::Range<usize> {
        self.prefix.obs.clone()
    }
}

/// The agent's model, mode and memory.
pub struct CommAgent {
    vla: Arc<Vla>,
    rig: RigSpec,
    mode: &'static dyn ModelMode,
    opts: CommOptions,
    realign: Option<ild::Realignment>,
    /// How the latent steps run: fused kernels, or differentiable for training.
    latent_exec: Exec,
    shape: ModelShape,
    l_comm: usize,
    layout: features::Layout,
    memory: EgoMemory,
}

impl CommAgent {
    /// An agent of `mode` (noncollab or a model mode). W_a is solved here, once.
    pub fn new(vla: Arc<Vla>, rig: RigSpec, mode: CommMode, opts: CommOptions) -> Result<CommAgent> {
        opts.check().map_err(|e| ModelError::Input(e.to_string()))?;
        let Some(mode) = modes::for_mode(mode) else {
            return Err(ModelError::Input("perception sharing feeds the rule-based expert, not the model".into()));
        };
        let realign = if mode.uses_latent_steps() && opts.steps() > 0 {
            let r = ild::Realignment::compute(&vla.lm, ild::DEFAULT_RIDGE)?;
            Some(match vla.latent_adapter() {
                Some(a) => r.adapted(a)?,
                None => r,
            })
        } else {
            None
        };
        let shape = ModelShape::of(&vla);
        let l_comm = opts.sskd_depth.layers_of(shape.layers);
        let layout = features::Layout::of(&vla);
        Ok(CommAgent { vla, rig, mode, opts, realign, latent_exec: Exec::Fused, shape, l_comm, layout, memory: EgoMemory::default() })
    }

    /// An ego-only (`noncollab`) agent: nothing to set up, so nothing can fail.
    pub fn ego_only(vla: Arc<Vla>, rig: RigSpec) -> CommAgent {
        let shape = ModelShape::of(&vla);
        let opts = CommOptions::default();
        let l_comm = opts.sskd_depth.layers_of(shape.layers);
        let layout = features::Layout::of(&vla);
        CommAgent { vla, rig, mode: &modes::noncollab::Noncollab, opts, realign: None, latent_exec: Exec::Fused, shape, l_comm, layout, memory: EgoMemory::default() }
    }

    /// This agent with its latent steps in the graph ([`Exec::Differentiable`]), so a loss
    /// on what a receiver decides from its payload trains what the steps depend on (the
    /// latent adapter). For training: slower than the fused kernels.
    pub fn with_latent_gradients(mut self) -> CommAgent {
        self.latent_exec = Exec::Differentiable;
        self
    }

    /// How the latent steps run.
    pub(crate) fn latent_exec(&self) -> Exec {
        self.latent_exec
    }

    pub fn mode(&self) -> CommMode {
        self.mode.mode()
    }

    pub fn options(&self) -> &CommOptions {
        &self.opts
    }

    pub fn shape(&self) -> &ModelShape {
        &self.shape
    }

    /// `L_comm`: the layers LACO sends and fuses.
    pub fn l_comm(&self) -> usize {
        self.l_comm
    }

    pub fn vla(&self) -> &Vla {
        &self.vla
    }

    /// The feature layout the model reads.
    pub fn layout(&self) -> features::Layout {
        self.layout
    }

    /// ILD's realignment W_a, where the mode takes latent steps.
    fn realignment(&self) -> Option<&ild::Realignment> {
        self.realign.as_ref()
    }

    /// Step 1: the ego prefix of `obs` (updates the ego's memory; call once per tick).
    pub fn prefill(&mut self, obs: &Observation) -> Result<Tick> {
        self.memory.update(obs);
        let frame = features::frame(self.layout, obs, &self.rig, &self.memory);
        let inst = self.vla.vocab().encode(text::instruction(obs.command));
        let p = self.vla.prefill_prefix(&frame, &inst)?;
        Ok(Tick { frame, prefix_cache: p.cache, prefix: p.layout, obs_tokens: p.obs_tokens, ego: None, instruction: inst })
    }

    /// Step 1 from a frame and instruction already computed (a recorded training sample):
    /// the ego prefix, without touching the agent's memory.
    pub fn prefill_frame(&self, frame: &Frame, instruction: &[u32]) -> Result<Tick> {
        let p = self.vla.prefill_prefix(frame, instruction)?;
        Ok(Tick { frame: frame.clone(), prefix_cache: p.cache, prefix: p.layout, obs_tokens: p.obs_tokens, ego: None, instruction: instruction.to_vec() })
    }

    fn ego_step(&self, tick: &mut Tick) -> Result<EgoStep> {
        if let Some(e) = &tick.ego {
            return Ok(e.clone());
        }
        let mut cache = tick.prefix_cache.clone();
        let capture = self.mode.ego_attention(&self.opts);
        let opts = ForwardOptions { exec: Exec::Fused, capture_attention: capture, ..Default::default() };
        let p = Prompt { frame: &tick.frame, instruction: &[], context: &[], visual: &[] };
        let (out, _) = self.vla.run_suffix(&p, special::ACT, &mut cache, &tick.prefix, &opts)?;
        let last = out.hidden.dims()[0] - 1;
        let motion = self.vla.motion_at(&out.hidden, last)?;
        let hidden = out.hidden.narrow(0, last, 1)?;
        let step = EgoStep { attention: out.attention.map(|a| a.per_layer), motion, cache, hidden };
        tick.ego = Some(step.clone());
        Ok(step)
    }

    /// Step 2: the decision, fusing `received` (sender, payload) in that order.
    pub fn decide(&self, tick: &mut Tick, received: &[(u32, Received)]) -> Result<Motion> {
        let suffix = if received.is_empty() { None } else { self.mode.fuse(self, tick, received)? };
        let Some(suffix) = suffix else {
            return Ok(self.ego_step(tick)?.motion);
        };
        let mut cache = tick.prefix_cache.clone();
        if let Some(f) = &suffix.fusion {
            // The query after the band of received tokens (see `fusion`).
            cache.set_next_position(f.query_pos);
        }
        let opts = ForwardOptions { exec: Exec::Fused, foreign: suffix.fusion.as_ref().map(|f| &f.foreign), ..Default::default() };
        let p = Prompt { frame: &tick.frame, instruction: &[], context: &suffix.context, visual: &suffix.visual };
        let (out, _) = self.vla.run_suffix(&p, special::ACT, &mut cache, &tick.prefix, &opts)?;
        self.vla.motion_at(&out.hidden, out.hidden.dims()[0] - 1)
    }

    /// The ego-only decision of this tick (what `noncollab` would do).
    pub fn ego_decision(&self, tick: &mut Tick) -> Result<Motion> {
        Ok(self.ego_step(tick)?.motion)
    }

    /// Step 3: what this vehicle sends this tick (`None` for noncollab).
    pub fn outgoing(&self, tick: &mut Tick) -> Result<Option<Outgoing>> {
        self.mode.produce(self, tick)
    }

    /// Checks and decodes a received body against this agent's model (see [`codec`]).
    pub fn decode(&self, header: &laco_proto::payload::PayloadHeader, body: &[u8]) -> std::result::Result<Received, laco_proto::payload::PayloadError> {
        codec::decode(header, body, self.mode.mode(), &self.shape, self.vla.lm.device())
    }
}

/// The fused payload of a collaboration training sample: `view`'s LACO payload as `vla`
/// makes it now (ILD, CHSA and SSKD at `opts`, by [`CommAgent::outgoing`]), fused by
/// [`fusion::fuse`] for a receiver whose prefix has `receiver_prefix` tokens, exactly as
/// at run time. `None` when the payload is empty. With `grad` the latent steps run in the
/// graph ([`CommAgent::with_latent_gradients`]) and the payload stays attached to it, so
/// the receiver's loss reaches the sender's latent adapter; without, it is detached.
pub fn training_payload(vla: &Vla, view: &laco_model::vla::CollabView, opts: &CommOptions, receiver_prefix: usize, grad: bool) -> Result<Option<laco_model::vla::TrainPayload>> {
    let agent = CommAgent::new(Arc::new(vla.clone()), RigSpec::front(), CommMode::Laco, opts.clone())?;
    let agent = if grad { agent.with_latent_gradients() } else { agent };
    let mut tick = agent.prefill_frame(&view.frame, &view.instruction)?;
    let Some(Outgoing::Kv(p)) = agent.outgoing(&mut tick)? else { return Ok(None) };
    let p = if grad { p } else { p.detach() };
    let fused = fusion::fuse_laco(vla, std::slice::from_ref(&p), opts.sskd.then_some(agent.l_comm), receiver_prefix as u32)?;
    if fused.foreign.is_empty() {
        return Ok(None);
    }
    Ok(Some(laco_model::vla::TrainPayload { foreign: fused.foreign, query_pos: fused.query_pos as usize }))
}
