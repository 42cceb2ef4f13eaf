//! The paper's motivation study on this model (`laco bench suite --experiment attention`):
//!
//! * **Observation 1** (structured sparsity): for the ego's decision query `<act>`, the
//!   attention to its observation tokens averaged over layers and heads, sorted; the share
//!   of the attention mass (among observation tokens) the top x % of them capture.
//! * **Observation 2** (Eq. 1): the layer-wise attention entropy of the decision query,
//!   `e^(l) = −(1/H) Σ_h Σ_j α_{h,j} log(α_{h,j} + ε)`, ego only and under full-depth fusion
//!   of a collaborator's LACO payload.
//! * **Identity confusion**: per layer, the share of the decision query's attention that
//!   goes to the collaborator's tokens under full-depth fusion and under SSKD.

use std::sync::Arc;

use laco_proto::CommMode;
use laco_model::candle_core::{DType, Tensor};
use laco_model::vla::{Prompt, Vla, special};
use laco_model::{Exec, ForwardOptions, ModelError};
use laco_sim::observation::Observation;
use laco_sim::sensors::RigSpec;
use serde::Serialize;

use laco_agent::comm::{CommAgent, Outgoing};
use laco_proto::CommOptions;
use laco_agent::features::{self, EgoMemory};
use laco_agent::laco::fusion;
use laco_agent::text;

type Result<T> = std::result::Result<T, ModelError>;

const EPS: f32 = 1e-12;

#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct AttentionStudy {
    pub scenes: usize,
    pub layers: usize,
    pub l_comm: usize,
    /// (share of observation tokens %, share of their attention mass %), x = 1 … 100.
    pub top_share: Vec<(f64, f64)>,
    /// e^(l) per layer, ego only.
    pub entropy_ego: Vec<f64>,
    /// e^(l) per layer with a collaborator's payload fused at every layer.
    pub entropy_full_fusion: Vec<f64>,
    /// Share of the decision query's attention on collaborator tokens per layer, %.
    pub foreign_share_full: Vec<f64>,
    pub foreign_share_sskd: Vec<f64>,
}

/// The decision query's attention: per layer and head the weights over the keys, the
/// observation tokens' range, the ego key count, and the foreign key count per layer.
type ActAttention = (Vec<Vec<Vec<f32>>>, std::ops::Range<usize>, usize, Vec<usize>);

/// Per layer `[heads, keys]` attention of the `<act>` query after the ego prefix, with `foreign`.
fn act_attention(vla: &Vla, obs: &Observation, rig: &RigSpec, fused: Option<&fusion::Fusion>) -> Result<ActAttention> {
    let mut mem = EgoMemory::default();
    mem.update(obs);
    let frame = features::frame(features::Layout::of(vla), obs, rig, &mem);
    let inst = vla.vocab().encode(text::instruction(obs.command));
    let pre = vla.prefill_prefix(&frame, &inst)?;
    let (mut cache, prefix) = (pre.cache, pre.layout);
    if let Some(f) = fused {
        cache.set_next_position(f.query_pos);
    }
    let opts = ForwardOptions { exec: Exec::Fused, foreign: fused.map(|f| &f.foreign), capture_attention: true, ..Default::default() };
    let p = Prompt { frame: &frame, instruction: &[], context: &[], visual: &[] };
    let (out, _) = vla.run_suffix(&p, special::ACT, &mut cache, &prefix, &opts)?;
    let maps = out.attention.ok_or_else(|| ModelError::Input("no attention captured".into()))?;
    let per_layer = maps
        .per_layer
        .iter()
        .map(|a| a.squeeze(1).and_then(|t| t.to_dtype(DType::F32)).and_then(|t: Tensor| t.to_vec2::<f32>()))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Ok((per_layer, prefix.obs.clone(), maps.ego_keys, maps.foreign_keys))
}

fn entropy(layer: &[Vec<f32>]) -> f64 {
    let h = layer.len().max(1) as f64;
    layer.iter().map(|row| -row.iter().map(|&a| (a * (a + EPS).ln()) as f64).sum::<f64>()).sum::<f64>() / h
}

/// The study over `pairs` (ego, collaborator) of one tick each.
pub fn attention_study(vla: &Arc<Vla>, pairs: &[(Observation, Observation)], rig: &RigSpec, opts: &CommOptions) -> Result<AttentionStudy> {
    if pairs.is_empty() {
        return Err(ModelError::Input("no scenes to study".into()));
    }
    let layers = vla.lm.num_layers();
    let full_opts = CommOptions { sskd: false, ..opts.clone() };
    let mut sender = CommAgent::new(vla.clone(), rig.clone(), CommMode::Laco, full_opts)?;
    let l_comm = opts.sskd_depth.layers_of(layers);
    let mut top = vec![0f64; 100];
    let (mut ent_ego, mut ent_full) = (vec![0f64; layers], vec![0f64; layers]);
    let (mut fs_full, mut fs_sskd) = (vec![0f64; layers], vec![0f64; layers]);
    for (a, b) in pairs {
        // Observation 1 and ego entropy.
        let (att, obs_range, _, _) = act_attention(vla, a, rig, None)?;
        let mut per_token: Vec<f64> = obs_range.clone().map(|j| att.iter().map(|l| l.iter().map(|h| h[j] as f64).sum::<f64>() / l.len() as f64).sum::<f64>() / layers as f64).collect();
        per_token.sort_by(|x, y| y.total_cmp(x));
        let total: f64 = per_token.iter().sum::<f64>().max(1e-30);
        for (k, t) in top.iter_mut().enumerate() {
            let n = (((k + 1) as f64 / 100.0) * per_token.len() as f64).ceil() as usize;
            *t += per_token[..n.min(per_token.len())].iter().sum::<f64>() / total * 100.0;
        }
        for (l, e) in ent_ego.iter_mut().enumerate() {
            *e += entropy(&att[l]);
        }
        // The collaborator's payload, every layer.
        let mut tb = sender.prefill(b)?;
        let Some(Outgoing::Kv(p)) = sender.outgoing(&mut tb)? else {
            return Err(ModelError::Input("LACO sends a KV payload".into()));
        };
        let mut ego_only = CommAgent::new(vla.clone(), rig.clone(), CommMode::Noncollab, opts.clone())?;
        let q = ego_only.prefill(a)?.prefix_len() as u32;
        for (depth, share) in [(None, &mut fs_full), (Some(l_comm), &mut fs_sskd)] {
            let fused = fusion::fuse(&vla.lm, std::slice::from_ref(&p), depth, q)?;
            let (att, _, ego_keys, foreign_keys) = act_attention(vla, a, rig, Some(&fused))?;
            for l in 0..layers {
                let mass: f64 = att[l].iter().map(|h| h[ego_keys..ego_keys + foreign_keys[l]].iter().map(|&x| x as f64).sum::<f64>()).sum::<f64>() / att[l].len() as f64;
                share[l] += mass * 100.0;
                if depth.is_none() {
                    ent_full[l] += entropy(&att[l]);
                }
            }
        }
    }
    let n = pairs.len() as f64;
    let avg = |v: Vec<f64>| v.into_iter().map(|x| x / n).collect::<Vec<_>>();
    Ok(AttentionStudy {
        scenes: pairs.len(),
        layers,
        l_comm,
        top_share: avg(top).into_iter().enumerate().map(|(k, y)| ((k + 1) as f64, y)).collect(),
        entropy_ego: avg(ent_ego),
        entropy_full_fusion: avg(ent_full),
        foreign_share_full: avg(fs_full),
        foreign_share_sskd: avg(fs_sskd),
    })
}
