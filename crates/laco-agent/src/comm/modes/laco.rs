//! `laco`, the paper's method: ILD (m latent steps through W_a, starting from the hidden
//! state of the ego's `<act>` step, which the driving loss trains: the paper's `h^(0)`,
//! Sec. 4.2) → CHSA (the top ⌈ρ·N_obs⌉ of the N_obs observation tokens, patches and
//! objects, by the latent queries' attention: `[KV_salient ‖ KV_latent]`) → SSKD (layers
//! `0 .. L_comm`). `--no-ild`: no latent steps, CHSA scores the ego `<act>` query's
//! attention instead; `--no-chsa`: every prefix token; `--no-sskd`: every layer. The
//! receiver fuses the payload asymmetrically at its first `L_comm` layers
//! ([`crate::laco::fusion`]).

use laco_model::ModelError;
use laco_model::candle_core::Device;
use laco_proto::payload::PayloadError;
use laco_proto::{CommMode, CommOptions};

use super::{Body, CommAgent, ModelMode, ModelShape, Outgoing, Received, Result, Suffix, Tick, kv_caches};
use crate::comm::codec;
use crate::laco::{chsa, fusion, ild, sskd};

pub struct Laco;

impl ModelMode for Laco {
    fn mode(&self) -> CommMode {
        CommMode::Laco
    }

    fn uses_latent_steps(&self) -> bool {
        true
    }

    fn ego_attention(&self, opts: &CommOptions) -> bool {
        opts.chsa && opts.steps() == 0
    }

    fn produce(&self, agent: &CommAgent, tick: &mut Tick) -> Result<Option<Outgoing>> {
        let opts = agent.options();
        // ILD continues the ego's `<act>` step (prefix, `<act>`, then the latent steps).
        let ego = agent.ego_step(tick)?;
        let t = tick.prefix_cache.len();
        let mut cache = ego.cache;
        let m = opts.steps();
        let trace = match agent.realignment() {
            Some(r) if m > 0 => Some(ild::latent_steps_with(&agent.vla().lm, r, &mut cache, &ego.hidden, m, opts.chsa, agent.latent_exec())?),
            _ => None,
        };
        // CHSA picks among the observation tokens (patches and objects), as the paper's
        // visual tokens; --no-chsa sends the whole prefix.
        let kept: Vec<usize> = if opts.chsa {
            let saliency = match (&trace, &ego.attention) {
                (Some(tr), _) => chsa::saliency(&tr.attention, t)?,
                (None, Some(a)) => chsa::saliency(std::slice::from_ref(a), t)?,
                (None, None) => return Err(ModelError::Input("CHSA without latent steps needs the <act> step's attention".into())),
            };
            chsa::select_among(&saliency, tick.prefix.obs.clone(), opts.chsa_ratio)?
        } else {
            (0..t).collect()
        };
        // The payload: [KV_salient ‖ KV_latent] (the ego's `<act>` entry stays home: its
        // layer-0 key is the same in every scene).
        let p = chsa::compress(&cache, t + 1, &kept)?;
        let p = if opts.sskd { sskd::distill(&p, agent.l_comm())? } else { p };
        Ok(Some(Outgoing::Kv(p)))
    }

    fn decode(&self, body: &Body, shape: &ModelShape, device: &Device) -> std::result::Result<Received, PayloadError> {
        codec::decode_kv(body, shape, device)
    }

    fn fuse(&self, agent: &CommAgent, tick: &Tick, received: &[(u32, Received)]) -> Result<Option<Suffix>> {
        let caches = kv_caches(received, self.mode())?;
        let depth = agent.options().sskd.then_some(agent.l_comm());
        let fusion = fusion::fuse_laco(agent.vla(), &caches, depth, tick.prefix.prefix as u32)?;
        Ok(Some(Suffix { fusion: Some(fusion), ..Suffix::default() }))
    }
}
