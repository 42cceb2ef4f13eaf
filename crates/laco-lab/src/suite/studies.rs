//! The two experiments measured in process, on scenes of the suite's routes, rather than
//! by closed-loop runs: `speed` (each mode's per-tick cost, Fig. 5) and `attention` (the
//! paper's motivation study).

use std::path::Path;
use std::sync::Arc;

use laco_model::vla::Vla;
use laco_sim::map::Map;
use laco_sim::observation::Observation;

use super::Result;
use crate::analysis::AttentionStudy;
use super::report::{pm, stat};

/// Where a study's scenes come from and where its figures go.
pub struct Study<'a> {
    pub suite: &'a str,
    /// Seeds 0 .. seeds.
    pub seeds: u64,
    pub out: &'a Path,
}

/// Both vehicles' observations of the same tick: every 5th tick of every route of `suite`
/// (at most `per_route` per route), driven by the privileged expert with world seed `seed`.
pub fn scene_pairs(map: &Arc<Map>, suite: &str, seed: u64, per_route: usize) -> Result<Vec<(Observation, Observation)>> {
    let suite = laco_sim::suite::Suite::load(suite, map)?;
    let cfg = crate::dataset::CollectConfig { every: 5, ..Default::default() };
    let mut out = Vec::new();
    for r in &suite.routes {
        let scenes = crate::eval::scenes(map.clone(), r, seed, &cfg)?;
        let mine = crate::eval::tick_pairs(&scenes);
        let step = (mine.len() / per_route.max(1)).max(1);
        out.extend(mine.into_iter().step_by(step).take(per_route));
    }
    Ok(out)
}

/// `speed`: `laco bench comm` per seed (scenes of that seed), p50s averaged over seeds.
pub fn speed(vla: &Arc<Vla>, map: &Arc<Map>, a: &Study) -> Result<(serde_json::Value, String)> {
    use std::fmt::Write;
    let opts = laco_proto::CommOptions::default();
    let mut per_seed = Vec::new();
    for seed in 0..a.seeds {
        let pairs = scene_pairs(map, a.suite, seed, 4)?;
        per_seed.push(crate::bench::agent::bench_comm(vla, &pairs, &laco_sim::sensors::RigSpec::front(), 40, &opts)?);
    }
    let modes: Vec<laco_proto::CommMode> = per_seed[0].modes.iter().map(|m| m.mode).collect();
    let tick = |seed: usize, m: laco_proto::CommMode| per_seed[seed].modes.iter().find(|x| x.mode == m).map_or(0.0, |x| x.tick_ms.p50);
    let mut rows = Vec::new();
    let mut md = format!("### `speed` on the {} suite, {} seed(s): per-tick cost of one vehicle (its decision with the payload fused plus generating its own), p50 ms; speed-up = language (or visual) / mode\n\n| mode | tick ms | comm latency ms | payload KB | speed-up vs language | speed-up vs visual |\n|---|---|---|---|---|---|\n", a.suite, a.seeds);
    for &m in &modes {
        let ns = per_seed.len();
        let t: Vec<f64> = (0..ns).map(|s| tick(s, m)).collect();
        let c: Vec<f64> = (0..ns).map(|s| per_seed[s].modes.iter().find(|x| x.mode == m).map_or(0.0, |x| x.comm_ms.p50)).collect();
        let kb: Vec<f64> = (0..ns).map(|s| per_seed[s].modes.iter().find(|x| x.mode == m).map_or(0.0, |x| x.payload_bytes.p50 / 1e3)).collect();
        let vs_l: Vec<f64> = (0..ns).map(|s| tick(s, laco_proto::CommMode::Language) / tick(s, m).max(1e-9)).collect();
        let vs_v: Vec<f64> = (0..ns).map(|s| tick(s, laco_proto::CommMode::Visual) / tick(s, m).max(1e-9)).collect();
        let (t, c, kb, vs_l, vs_v) = (stat(&t), stat(&c), stat(&kb), stat(&vs_l), stat(&vs_v));
        let _ = writeln!(md, "| {} | {} | {} | {} | {} | {} |", m.name(), pm(&t, 2), pm(&c, 2), pm(&kb, 2), pm(&vs_l, 2), pm(&vs_v, 2));
        rows.push(serde_json::json!({"mode": m, "tick_ms": t, "comm_ms": c, "payload_kb": kb, "speedup_vs_language": vs_l, "speedup_vs_visual": vs_v}));
    }
    let per_seed_ratio: Vec<String> = per_seed.iter().map(|b| format!("{:.2}x ({:.1} words)", b.language_over_laco, b.language_words)).collect();
    let _ = writeln!(
        md,
        "\nCommunication latency, language over LACO (p50), per seed: {}, for {} latent steps per LACO message; it follows the language text's mean length over the latent steps.",
        per_seed_ratio.join(", "),
        per_seed.first().map_or(0, |b| b.latent_steps)
    );
    Ok((serde_json::json!({"experiment": "speed", "suite": a.suite, "seeds": a.seeds, "model": vla.fingerprint()?, "rows": rows, "per_seed": per_seed}), md))
}

/// `attention`: the motivation study per seed, averaged over seeds (± std); its two figures
/// go to `a.out`.
pub fn attention(vla: &Arc<Vla>, map: &Arc<Map>, a: &Study) -> Result<(serde_json::Value, String)> {
    use std::fmt::Write;
    let opts = laco_proto::CommOptions::default();
    let mut studies = Vec::new();
    for seed in 0..a.seeds {
        let pairs = scene_pairs(map, a.suite, seed, 4)?;
        studies.push(crate::analysis::attention_study(vla, &pairs, &laco_sim::sensors::RigSpec::front(), &opts)?);
    }
    let over = |f: &dyn Fn(&crate::analysis::AttentionStudy) -> f64| stat(&studies.iter().map(f).collect::<Vec<_>>());
    let layers = studies[0].layers;
    let mut md = format!(
        "### `attention` on the {} suite, {} seed(s), {} scenes each: the decision query's attention\n\nObservation 1: the top 10 % of observation tokens take {} % of the attention mass on observation tokens, the top 30 % {} %.\n\n| layer | entropy e^(l), ego only | entropy, full-depth fusion | attention on collaborator, full depth % | attention on collaborator, SSKD (L_comm = {}) % |\n|---|---|---|---|---|\n",
        a.suite,
        a.seeds,
        studies[0].scenes,
        pm(&over(&|s| s.top_share[9].1), 1),
        pm(&over(&|s| s.top_share[29].1), 1),
        studies[0].l_comm
    );
    for l in 0..layers {
        let _ = writeln!(md, "| {l} | {} | {} | {} | {} |", pm(&over(&|s| s.entropy_ego[l]), 3), pm(&over(&|s| s.entropy_full_fusion[l]), 3), pm(&over(&|s| s.foreign_share_full[l]), 2), pm(&over(&|s| s.foreign_share_sskd[l]), 2));
    }
    attention_figures(&studies, a.out)?;
    Ok((serde_json::json!({"experiment": "attention", "suite": a.suite, "seeds": a.seeds, "model": vla.fingerprint()?, "studies": studies}), md))
}


/// The attention study's two figures (`attention-sparsity.png`, `attention-entropy.png`)
/// from its per-seed studies, the means over seeds; into `out`.
pub fn attention_figures(studies: &[AttentionStudy], out: &Path) -> Result<()> {
    let Some(first) = studies.first() else { return Ok(()) };
    let layers = first.layers;
    if let Some(k) = studies.iter().position(|s| s.top_share.len() < 100 || s.entropy_ego.len() < layers || s.entropy_full_fusion.len() < layers) {
        return Err(super::ExperimentError::Input(format!("attention study {k}: fewer than 100 shares or {layers} layers of entropy")));
    }
    let over = |f: &dyn Fn(&AttentionStudy) -> f64| stat(&studies.iter().map(f).collect::<Vec<_>>());
    let curve: Vec<(f64, f64)> = (0..100).map(|k| ((k + 1) as f64, over(&|s| s.top_share[k].1).mean)).collect();
    let series = [crate::plot::Series { label: "attention mass share (%)", rgb: (31, 119, 180), points: curve, dots: false, spread: Vec::new() }];
    crate::plot::curve_png(&out.join("attention-sparsity.png"), "attention: top x % of observation tokens", "observation tokens kept (top x, %)", "attention mass (%)", &series, &[])?;
    let per_layer = |f: &dyn Fn(&AttentionStudy, usize) -> f64| (0..layers).map(|l| (l as f64, over(&|s| f(s, l)).mean)).collect::<Vec<_>>();
    let series = [
        crate::plot::Series { label: "ego only", rgb: (31, 119, 180), points: per_layer(&|s, l| s.entropy_ego[l]), dots: false, spread: Vec::new() },
        crate::plot::Series { label: "full-depth fusion", rgb: (214, 39, 40), points: per_layer(&|s, l| s.entropy_full_fusion[l]), dots: false, spread: Vec::new() },
    ];
    let layer_ticks: Vec<f64> = (0..layers).map(|l| l as f64).collect();
    crate::plot::curve_png(&out.join("attention-entropy.png"), "attention entropy per layer", "layer", "entropy (nats)", &series, &layer_ticks)?;
    Ok(())
}
