//! Evaluating the driving model's language: does a generated scene description name the
//! objects the template would mention?
//!
//! For each scene the template mentions up to [`text::MAX_OBJECTS`] road users per
//! [`text::mentioned`]; the model's description names a class `k` times. Per class the
//! recall is Σ min(named, mentioned) / Σ mentioned over all scenes.

use std::sync::Arc;

use laco_model::vla::{Prompt, Vla};
use laco_sim::map::Map;
use laco_sim::observation::Observation;
use laco_sim::suite::RouteEntry;
use serde::Serialize;

use crate::dataset::{self, CollectConfig};
use laco_agent::features::{self, EgoMemory};
use laco_agent::text;

/// A moment seen by one vehicle, with what the template says of it.
#[derive(Clone, Debug)]
pub struct Scene {
    pub route: String,
    pub vehicle: usize,
    pub obs: Observation,
    pub memory: EgoMemory,
    pub template: String,
}

/// Both vehicles' observations of the same tick, `(vehicle 0, vehicle 1)`, in the order of
/// `scenes` (as [`scenes`] returns them): the receiver and the sender `laco bench comm`
/// times.
pub fn tick_pairs(scenes: &[Scene]) -> Vec<(Observation, Observation)> {
    scenes
        .windows(2)
        .filter(|w| w[0].obs.tick == w[1].obs.tick && w[0].vehicle == 0 && w[1].vehicle == 1)
        .map(|w| (w[0].obs.clone(), w[1].obs.clone()))
        .collect()
}

/// Scenes of the privileged expert's drive (no perturbation) every `cfg.every` ticks.
pub fn scenes(map: Arc<Map>, entry: &RouteEntry, seed: u64, cfg: &CollectConfig) -> Result<Vec<Scene>, laco_sim::episode::EpisodeError> {
    let mut out = Vec::new();
    let cfg = CollectConfig { noise_share: 0.0, ..cfg.clone() };
    dataset::rollout(map, entry, seed, &cfg, None, &mut |views| {
        for v in views {
            out.push(Scene {
                route: entry.name.clone(),
                vehicle: v.vehicle,
                obs: v.obs.clone(),
                memory: v.memory.clone(),
                template: text::describe(cfg.layout, v.obs, v.memory, v.reason),
            });
        }
    })?;
    Ok(out)
}

/// Recall of one class.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ClassRecall {
    pub class: String,
    /// Objects of the class the templates mention.
    pub mentioned: usize,
    /// Of those, how many the generated descriptions name.
    pub named: usize,
}

impl ClassRecall {
    pub fn recall(&self) -> f64 {
        if self.mentioned == 0 { 1.0 } else { self.named as f64 / self.mentioned as f64 }
    }
}

/// The model's description of a scene.
pub fn generate(vla: &Vla, scene: &Scene, rig: &laco_sim::sensors::RigSpec) -> Result<String, laco_model::ModelError> {
    let layout = features::Layout::of(vla);
    let frame = features::frame(layout, &scene.obs, rig, &scene.memory);
    let frame = features::describing(&frame, &features::describe_marks(layout, &frame));
    let inst = vla.vocab().encode(text::instruction(scene.obs.command));
    vla.describe(&Prompt { frame: &frame, instruction: &inst, context: &[], visual: &[] }, laco_proto::CommOptions::default().max_words)
}

/// Counts one scene into `acc` (one entry per class of [`text::CLASS_WORDS`]), with the
/// objects its template in `layout` mentions.
pub fn count(acc: &mut [ClassRecall], scene: &Scene, layout: features::Layout, generated: &str) {
    for (k, class) in text::CLASS_WORDS.iter().enumerate() {
        let mentioned = text::mentioned(layout, &scene.obs, &scene.memory).iter().filter(|o| text::class_word(o.class) == Some(class)).count();
        let named = generated.split_whitespace().filter(|w| w == class).count();
        acc[k].class = class.to_string();
        acc[k].mentioned += mentioned;
        acc[k].named += named.min(mentioned);
    }
}

/// Per-class recall of the model's descriptions over `scenes`.
pub fn description_recall(vla: &Vla, scenes: &[Scene], rig: &laco_sim::sensors::RigSpec) -> Result<Vec<ClassRecall>, laco_model::ModelError> {
    let mut acc = vec![ClassRecall::default(); text::CLASS_WORDS.len()];
    for s in scenes {
        let g = generate(vla, s, rig)?;
        count(&mut acc, s, features::Layout::of(vla), &g);
    }
    Ok(acc)
}
