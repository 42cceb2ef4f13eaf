//! `laco bench model` and `laco bench comm`: how long the driving model takes per call and
//! what each communication mode costs per decision, on real observations.

use std::time::Instant;

use std::sync::Arc;

use laco_proto::CommMode;
use laco_model::vla::{Prompt, Vla, special};
use laco_model::{Exec, ForwardOptions};
use laco_sim::observation::Observation;
use laco_sim::sensors::RigSpec;
use serde::Serialize;

use laco_agent::comm::{CommAgent, Outgoing, codec};
use laco_proto::CommOptions;
use laco_agent::drive::control_for;
use crate::eval::Scene;
use laco_agent::features;
use laco_agent::text;

/// Median and 90th percentile of one kind of call, milliseconds.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Timing {
    pub p50_ms: f64,
    pub p90_ms: f64,
}

fn timing(v: Vec<f64>) -> Timing {
    let [p50_ms, p90_ms] = laco_common::stats::quantiles(&v, [0.5, 0.9]);
    Timing { p50_ms, p90_ms }
}

/// The numbers of one benchmark run.
#[derive(Clone, Debug, Serialize)]
pub struct ModelBench {
    pub calls: usize,
    /// Mean prompt length (tokens) of a decision.
    pub prompt_tokens: f64,
    pub parameters: usize,
    /// Observation → features.
    pub features: Timing,
    /// The decision prompt through the backbone (prefill, fused kernels).
    pub prefill: Timing,
    /// One whole decision: features, prefill, motion head and controller.
    pub decision: Timing,
    /// One greedy decoding step with the cache (the language baseline's unit of work).
    pub decode_step: Timing,
}

/// Times `iters` calls of each kind over `scenes` (cycled).
pub fn bench_model(vla: &Vla, scenes: &[Scene], rig: &RigSpec, iters: usize) -> Result<ModelBench, laco_model::ModelError> {
    if scenes.is_empty() {
        return Err(laco_model::ModelError::Input("no scenes to benchmark on".into()));
    }
    let opts = ForwardOptions { exec: Exec::Fused, ..Default::default() };
    let (mut feat, mut pre, mut dec, mut step) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut tokens = 0usize;
    // One untimed warm-up call.
    for k in 0..=iters {
        let s = &scenes[k % scenes.len()];
        let t0 = Instant::now();
        let frame = features::frame(features::Layout::of(vla), &s.obs, rig, &s.memory);
        let inst = vla.vocab().encode(text::instruction(s.obs.command));
        let t1 = Instant::now();
        let prompt = Prompt { frame: &frame, instruction: &inst, context: &[], visual: &[] };
        let mut cache = vla.lm.new_cache();
        let (out, layout) = vla.prefill(&prompt, &mut cache, &opts)?;
        let t2 = Instant::now();
        let motion = vla.motion_at(&out.hidden, layout.tail)?;
        let _control = control_for(&s.obs, &motion);
        let t3 = Instant::now();
        let d0 = Instant::now();
        vla.lm.forward_tokens(&[special::DESC], &mut cache, &opts)?;
        let d1 = Instant::now();
        if k > 0 {
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            feat.push(ms(t0, t1));
            pre.push(ms(t1, t2));
            dec.push(ms(t0, t3));
            step.push(ms(d0, d1));
            tokens += layout.len;
        }
    }
    Ok(ModelBench {
        calls: iters,
        prompt_tokens: tokens as f64 / iters.max(1) as f64,
        parameters: vla.parameter_count(),
        features: timing(feat),
        prefill: timing(pre),
        decision: timing(dec),
        decode_step: timing(step),
    })
}

/// Median and 95th percentile, milliseconds (or bytes).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct P50P95 {
    pub p50: f64,
    pub p95: f64,
}

fn p50_p95(v: Vec<f64>) -> P50P95 {
    let [p50, p95] = laco_common::stats::quantiles(&v, [0.5, 0.95]);
    P50P95 { p50, p95 }
}

/// One mode's costs.
#[derive(Clone, Debug, Serialize)]
pub struct ModeBench {
    pub mode: CommMode,
    /// Communication latency without the channel: the sender's payload generation (after
    /// its prefill, which it needs for its own decision anyway) and encoding into the
    /// payload buffer, plus the receiver's checks and decoding, ms.
    pub comm_ms: P50P95,
    /// The receiver's decision with the payload fused: its prefix prefill, the fusion and
    /// the decision step, ms.
    pub decision_ms: P50P95,
    /// Per tick and vehicle: its own decision plus generating its payload, ms (what the
    /// paper's speed-up figure compares).
    pub tick_ms: P50P95,
    pub payload_bytes: P50P95,
}

/// `laco bench comm`'s numbers.
#[derive(Clone, Debug, Serialize)]
pub struct CommBench {
    pub calls: usize,
    pub options: CommOptions,
    pub modes: Vec<ModeBench>,
    /// p50 communication latency of language over LACO.
    pub language_over_laco: f64,
    /// Words per language message, mean over the timed calls. A latent step costs about
    /// what decoding a word costs, so `language_over_laco` follows this over
    /// `latent_steps`: it is lower on scenes with less to describe.
    pub language_words: f64,
    /// LACO's latent steps per message (ILD's m; 0 without ILD).
    pub latent_steps: usize,
}

/// Times every mode on `pairs` of two vehicles' observations of the same tick (cycled),
/// the modes interleaved call by call so machine noise hits them alike.
pub fn bench_comm(vla: &Arc<Vla>, pairs: &[(Observation, Observation)], rig: &RigSpec, iters: usize, opts: &CommOptions) -> Result<CommBench, laco_model::ModelError> {
    if pairs.is_empty() {
        return Err(laco_model::ModelError::Input("no scenes to benchmark on".into()));
    }
    let modes = [CommMode::Noncollab, CommMode::Language, CommMode::Visual, CommMode::NaiveKv, CommMode::Laco];
    let mut agents = Vec::new();
    for m in modes {
        agents.push((CommAgent::new(vla.clone(), rig.clone(), m, opts.clone())?, CommAgent::new(vla.clone(), rig.clone(), m, opts.clone())?));
    }
    let mut samples: Vec<[Vec<f64>; 4]> = vec![Default::default(); modes.len()];
    let mut words = Vec::new();
    let ms = |a: Instant| a.elapsed().as_secs_f64() * 1e3;
    for k in 0..=iters {
        let (a, b) = &pairs[k % pairs.len()];
        for (i, (rx, tx)) in agents.iter_mut().enumerate() {
            let mode = modes[i];
            // The sender: prefill (untimed here), then its payload.
            let mut tb = tx.prefill(b)?;
            let g0 = Instant::now();
            let out = tx.outgoing(&mut tb)?;
            let encoded = match &out {
                Some(o) => {
                    let (mut h, len) = codec::header_for(o, mode, opts.kv_dtype, 1, k as u64, k as u64, [b.pose.x, b.pose.y, b.pose.yaw]).map_err(|e| laco_model::ModelError::Input(e.to_string()))?;
                    let mut body = vec![0u8; len];
                    codec::encode(o, &h, &mut body).map_err(|e| laco_model::ModelError::Input(e.to_string()))?;
                    h.seal(&body);
                    Some((h, body))
                }
                None => None,
            };
            let gen_ms = ms(g0);
            // The receiver: prefill, checks and decoding, fusion and decision.
            let t0 = Instant::now();
            let mut ta = rx.prefill(a)?;
            let d0 = Instant::now();
            let received = match &encoded {
                Some((h, body)) => {
                    h.verify(body).map_err(|e| laco_model::ModelError::Input(e.to_string()))?;
                    vec![(1, rx.decode(h, body).map_err(|e| laco_model::ModelError::Input(e.to_string()))?)]
                }
                None => Vec::new(),
            };
            let decode_ms = ms(d0);
            let motion = rx.decide(&mut ta, &received)?;
            let _control = control_for(a, &motion);
            let decision_ms = ms(t0);
            // The receiver's own payload of this tick (what its tick costs in this mode).
            let o0 = Instant::now();
            rx.outgoing(&mut ta)?;
            let own_ms = ms(o0);
            if k > 0 {
                if let Some(Outgoing::Text(ids)) = &out {
                    words.push(ids.len() as f64);
                }
                let s = &mut samples[i];
                s[0].push(if encoded.is_some() { gen_ms + decode_ms } else { 0.0 });
                s[1].push(decision_ms);
                s[2].push(decision_ms - decode_ms + own_ms);
                s[3].push(encoded.as_ref().map_or(0.0, |(_, b)| b.len() as f64));
            }
        }
    }
    let modes: Vec<ModeBench> = modes
        .iter()
        .zip(samples)
        .map(|(&mode, [c, d, t, b])| ModeBench { mode, comm_ms: p50_p95(c), decision_ms: p50_p95(d), tick_ms: p50_p95(t), payload_bytes: p50_p95(b) })
        .collect();
    let get = |m: CommMode| modes.iter().find(|x| x.mode == m).map_or(0.0, |x| x.comm_ms.p50);
    let language_over_laco = get(CommMode::Language) / get(CommMode::Laco).max(1e-9);
    let language_words = words.iter().sum::<f64>() / words.len().max(1) as f64;
    Ok(CommBench { calls: iters, options: opts.clone(), modes, language_over_laco, language_words, latent_steps: opts.steps() })
}
