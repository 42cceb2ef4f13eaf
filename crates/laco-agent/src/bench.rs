//! `laco bench model`: how long the driving model takes per call, on real observations.

use std::time::Instant;

use laco_model::vla::{Prompt, Vla, special};
use laco_model::{Exec, ForwardOptions};
use laco_sim::sensors::RigSpec;
use serde::Serialize;

use crate::drive::control_for;
use crate::eval::Scene;
use crate::features;
use crate::text;

/// Median and 90th percentile of one kind of call, milliseconds.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Timing {
    pub p50_ms: f64,
    pub p90_ms: f64,
}

fn timing(mut v: Vec<f64>) -> Timing {
    if v.is_empty() {
        return Timing::default();
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Timing { p50_ms: at(0.5), p90_ms: at(0.9) }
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
        let frame = features::frame(&s.obs, rig, &s.memory);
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
