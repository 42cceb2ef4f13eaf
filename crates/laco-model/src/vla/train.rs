//! Training the VLA: multi-task batches (driving, scene description, driving with a text
//! context), a written-out AdamW whose state is saved with the weights (so a run resumes
//! exactly where it stopped), and a cosine learning-rate schedule.
//!
//! Everything goes through the differentiable path ([`crate::Exec::Differentiable`]):
//! candle's fused softmax / rms_norm / rope have no backward pass.

use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::{Frame, MOTION_OUT, Motion, Prompt, Vla, special};
use crate::error::{ModelError, Result};
use crate::model::{Exec, SplitMix64};

/// What a batch trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// Motion from the ego's own observation.
    Drive,
    /// Scene description (language modelling on the template text).
    Describe,
    /// Motion with a text context from another vehicle.
    DriveWithContext,
}

impl Task {
    pub const ALL: [Task; 3] = [Task::Drive, Task::Describe, Task::DriveWithContext];
}

/// One recorded moment: the ego's features, its prompt text and the labels.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub frame: Frame,
    pub instruction: Vec<u32>,
    /// Tagged text from another vehicle (empty: not usable for [`Task::DriveWithContext`]).
    pub context: Vec<u32>,
    /// The templated description (without `<eos>`).
    pub description: Vec<u32>,
    pub motion: Motion,
}

/// A batch: samples and the task they train.
pub struct Batch<'a> {
    pub samples: Vec<&'a Sample>,
    pub task: Task,
}

/// The parts of one batch's loss.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossParts {
    pub total: f32,
    /// Motion loss (driving tasks), else 0.
    pub motion: f32,
    /// Mean token cross-entropy (description), else 0.
    pub text: f32,
}

/// Weights of the motion outputs `[v_des, stop flag, stop_m, lead, shift, acc]`.
const MOTION_WEIGHTS: [f32; MOTION_OUT] = [1.0, 0.5, 2.0, 0.5, 2.0, 0.5];

impl Vla {
    /// The loss of one batch (differentiable) and its parts.
    pub fn batch_loss(&self, batch: &Batch) -> Result<(Tensor, LossParts)> {
        let n = batch.samples.len();
        if n == 0 {
            return Err(ModelError::Input("empty batch".into()));
        }
        let dev = Device::Cpu;
        let c = self.config();
        for s in &batch.samples {
            self.check_frame(&s.frame)?;
        }
        // Project every sample's features at once.
        let cat_rows = |get: &dyn Fn(&Sample) -> &[f32], width: usize| -> Result<Tensor> {
            let data: Vec<f32> = batch.samples.iter().flat_map(|s| get(s).iter().copied()).collect();
            let rows = data.len() / width;
            Ok(Tensor::from_vec(data, (rows, width), &dev)?)
        };
        let obs = self.obs_proj.forward(&cat_rows(&|s| &s.frame.obs, c.obs_dim)?)?;
        let state = self.state_proj.forward(&cat_rows(&|s| &s.frame.state, c.state_dim)?)?;
        let route = self.route_proj.forward(&cat_rows(&|s| &s.frame.route, c.route_dim)?)?;

        let with_context = batch.task == Task::DriveWithContext;
        let describe = batch.task == Task::Describe;
        let tail = if describe { special::DESC } else { special::ACT };
        let mut seqs = Vec::with_capacity(n);
        let mut tails = Vec::with_capacity(n);
        let (mut oi, mut ri) = (0usize, 0usize);
        for (i, s) in batch.samples.iter().enumerate() {
            let f = &s.frame;
            let prompt = Prompt {
                frame: f,
                instruction: &s.instruction,
                context: if with_context { &s.context } else { &[] },
                visual: &[],
            };
            let (mut e, layout) = self.assemble(&obs.narrow(0, oi, f.n_obs)?, &state.narrow(0, i, 1)?, &route.narrow(0, ri, f.n_route)?, &prompt, tail)?;
            oi += f.n_obs;
            ri += f.n_route;
            if describe && !s.description.is_empty() {
                e = Tensor::cat(&[&e, &self.lm.embed_tokens(&s.description)?], 0)?;
            }
            tails.push(layout.tail);
            seqs.push(e);
        }
        let t_max = seqs.iter().map(|e| e.dims()[0]).max().unwrap_or(1);
        let d = self.hidden_size();
        let padded = seqs
            .iter()
            .map(|e| {
                let t = e.dims()[0];
                if t == t_max { Ok(e.clone()) } else { Ok(Tensor::cat(&[e, &Tensor::zeros((t_max - t, d), DType::F32, &dev)?], 0)?) }
            })
            .collect::<Result<Vec<_>>>()?;
        let x = Tensor::stack(&padded, 0)?;
        let hidden = self.lm.forward_batch(&x, Exec::Differentiable)?.reshape((n * t_max, d))?;

        if describe {
            let mut rows = Vec::new();
            let mut targets = Vec::new();
            for (i, s) in batch.samples.iter().enumerate() {
                let words = s.description.iter().copied().chain(std::iter::once(special::EOS));
                for (k, w) in words.enumerate() {
                    rows.push((i * t_max + tails[i] + k) as u32);
                    targets.push(w);
                }
            }
            let idx = Tensor::from_vec(rows, targets.len(), &dev)?;
            let logits = self.lm.logits(&hidden.index_select(&idx, 0)?)?;
            let tgt = Tensor::from_vec(targets.clone(), targets.len(), &dev)?;
            let loss = candle_nn::loss::cross_entropy(&logits, &tgt)?;
            let v = loss.to_scalar::<f32>()?;
            return Ok((loss, LossParts { total: v, motion: 0.0, text: v }));
        }

        let idx = Tensor::from_vec(tails.iter().enumerate().map(|(i, &t)| (i * t_max + t) as u32).collect::<Vec<_>>(), n, &dev)?;
        let raw = self.motion_raw(&hidden.index_select(&idx, 0)?)?; // [n, MOTION_OUT]
        let tg: Vec<f32> = batch.samples.iter().flat_map(|s| s.motion.targets()).collect();
        let tg = Tensor::from_vec(tg, (n, MOTION_OUT), &dev)?;
        let loss = motion_loss(&raw, &tg)?;
        let v = loss.to_scalar::<f32>()?;
        Ok((loss, LossParts { total: v, motion: v, text: 0.0 }))
    }
}

/// Squared errors on the regression outputs (stop distance and lead speed only where there
/// is a stop), logistic loss on the stop flag; weighted by [`MOTION_WEIGHTS`].
fn motion_loss(raw: &Tensor, tg: &Tensor) -> Result<Tensor> {
    let n = raw.dims()[0] as f64;
    let col = |t: &Tensor, i: usize| t.narrow(1, i, 1);
    let flag = col(tg, 1)?;
    let mut total: Option<Tensor> = None;
    let mut add = |t: Tensor, w: f32| -> Result<()> {
        let t = (t * w as f64)?;
        total = Some(match total.take() {
            Some(acc) => (acc + t)?,
            None => t,
        });
        Ok(())
    };
    for i in [0usize, 4, 5] {
        add((col(raw, i)? - col(tg, i)?)?.sqr()?.sum_all()?, MOTION_WEIGHTS[i])?;
    }
    for i in [2usize, 3] {
        add(((col(raw, i)? - col(tg, i)?)?.sqr()? * &flag)?.sum_all()?, MOTION_WEIGHTS[i])?;
    }
    // log(1 + e^x) - y x, written stably: max(x, 0) - x y + log(1 + e^-|x|).
    let x = col(raw, 1)?;
    let bce = ((x.relu()? - (&x * &flag)?)? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    add(bce.sum_all()?, MOTION_WEIGHTS[1])?;
    Ok((total.ok_or_else(|| ModelError::Input("no loss terms".into()))? / n)?)
}

/// AdamW with decoupled weight decay (not on 1-D parameters: norms and biases) and
/// global gradient-norm clipping. Its moments are tensors it can save and restore.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub steps: u64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub clip_norm: f64,
}

impl AdamW {
    /// Over every variable of `varmap`, sorted by name (a stable order for saving).
    pub fn new(varmap: &VarMap, weight_decay: f64) -> Result<AdamW> {
        let data = varmap.data().lock().map_err(|_| ModelError::Input("VarMap lock poisoned".into()))?;
        let mut vars: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |v: &Var| Tensor::zeros(v.as_tensor().shape(), DType::F32, &Device::Cpu);
        let m = vars.iter().map(|(_, v)| zeros(v)).collect::<candle_core::Result<Vec<_>>>()?;
        let v2 = vars.iter().map(|(_, v)| zeros(v)).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(AdamW { vars, m, v: v2, steps: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay, clip_norm: 1.0 })
    }

    /// One update from the gradients of `loss`; returns the gradient norm before clipping.
    /// Parameters the loss does not reach (the LM head in a driving batch) are left as they
    /// are, moments included, as PyTorch does for a parameter without a gradient.
    pub fn backward_step(&mut self, loss: &Tensor, lr: f64) -> Result<f32> {
        let grads = loss.backward()?;
        let mut sq = 0.0f64;
        let mut gs = Vec::with_capacity(self.vars.len());
        for (_, var) in &self.vars {
            let g = grads.get(var.as_tensor()).cloned();
            if let Some(g) = &g {
                sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
            gs.push(g);
        }
        let norm = sq.sqrt();
        let scale = if norm > self.clip_norm { self.clip_norm / norm } else { 1.0 };
        self.steps += 1;
        let t = self.steps as i32;
        let (b1, b2) = (self.beta1, self.beta2);
        let bc1 = 1.0 - b1.powi(t);
        let bc2 = 1.0 - b2.powi(t);
        for (i, ((_, var), g)) in self.vars.iter().zip(gs).enumerate() {
            let Some(g) = g else { continue };
            let g = (g * scale)?;
            self.m[i] = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            self.v[i] = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let update = ((&self.m[i] / bc1)? / ((&self.v[i] / bc2)?.sqrt()? + self.eps)?)?;
            let w = var.as_tensor();
            let decayed = if w.rank() >= 2 && self.weight_decay > 0.0 { (w * (1.0 - lr * self.weight_decay))? } else { w.clone() };
            var.set(&(decayed - (update * lr)?)?)?;
        }
        Ok(norm as f32)
    }

    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.vars.len());
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.push((format!("m.{name}"), self.m[i].clone()));
            out.push((format!("v.{name}"), self.v[i].clone()));
        }
        out
    }

    fn load_state(&mut self, path: &Path) -> Result<()> {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| ModelError::Safetensors { path: path.to_path_buf(), message: e.to_string() })?;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{name}");
                let t = tensors.get(&key).ok_or_else(|| ModelError::MissingTensor { path: path.to_path_buf(), name: key.clone() })?;
                if t.dims() != var.as_tensor().dims() {
                    return Err(ModelError::ShapeMismatch { path: path.to_path_buf(), name: key, expected: var.as_tensor().dims().to_vec(), found: t.dims().to_vec() });
                }
                *slot = t.to_dtype(DType::F32)?;
            }
        }
        Ok(())
    }
}

/// The indices a batch of `task` draws from (empty: every sample, uniformly): driving
/// with a context needs a context; driving tasks repeat lane-change samples
/// `shift_repeat` times ([`TrainConfig::shift_repeat`]).
fn batch_pool(data: &[Sample], task: Task, shift_repeat: usize) -> Vec<usize> {
    let repeat = if task == Task::Describe { 1 } else { shift_repeat.max(1) };
    let needs_ctx = task == Task::DriveWithContext;
    if repeat == 1 && !needs_ctx {
        return Vec::new();
    }
    let mut pool = Vec::with_capacity(data.len());
    for (i, s) in data.iter().enumerate() {
        if needs_ctx && s.context.is_empty() {
            continue;
        }
        let n = if s.motion.shift_m.abs() > SHIFT_SAMPLE_M { repeat } else { 1 };
        pool.extend(std::iter::repeat_n(i, n));
    }
    pool
}

/// How to train.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub warmup_steps: usize,
    /// The learning rate decays (cosine) to this fraction of `lr`.
    pub final_lr_frac: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// Relative frequency of the tasks: drive, describe, drive with context.
    pub mix: [f64; 3],
    /// Driving batches draw a sample whose label shifts the path sideways (a lane change to
    /// pass, |shift_m| > [`SHIFT_SAMPLE_M`]) this many times as often as the others; 1: no
    /// reweighting. Such samples are rare, so without it the shift output stays near 0.
    #[serde(default = "one")]
    pub shift_repeat: usize,
}

/// A driving label whose lateral shift exceeds this (metres) counts as a lane change.
pub const SHIFT_SAMPLE_M: f32 = 0.5;

fn one() -> usize {
    1
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig { steps: 3000, batch: 24, lr: 1e-3, warmup_steps: 100, final_lr_frac: 0.05, weight_decay: 0.01, seed: 0, mix: [0.45, 0.35, 0.2], shift_repeat: 1 }
    }
}

impl TrainConfig {
    /// The learning rate at `step` (0-based).
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = (self.steps.saturating_sub(self.warmup_steps)).max(1) as f64;
        let u = ((step - self.warmup_steps) as f64 / span).min(1.0);
        let floor = self.lr * self.final_lr_frac;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * u).cos())
    }
}

/// One step's record (the loss curve).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub step: usize,
    pub task: Task,
    pub loss: LossParts,
    pub lr: f64,
    pub grad_norm: f32,
}

#[derive(Serialize, Deserialize)]
struct TrainerState {
    step: usize,
    rng: u64,
    config: TrainConfig,
    history: Vec<StepRecord>,
}

/// A training run: the model, its optimiser, the schedule and the history.
pub struct Trainer {
    pub vla: Vla,
    varmap: VarMap,
    opt: AdamW,
    pub config: TrainConfig,
    rng: SplitMix64,
    pub step: usize,
    pub history: Vec<StepRecord>,
}

const STATE: &str = "trainer.json";
const OPTIMIZER: &str = "optimizer.safetensors";
const MODEL_DIR: &str = "model";

impl Trainer {
    pub fn new(vla: Vla, varmap: VarMap, config: TrainConfig) -> Result<Trainer> {
        let opt = AdamW::new(&varmap, config.weight_decay)?;
        let rng = SplitMix64(config.seed ^ 0x7261_696E);
        Ok(Trainer { vla, varmap, opt, config, rng, step: 0, history: Vec::new() })
    }

    /// Picks this step's task and samples (seeded), then takes one optimiser step.
    pub fn train_step(&mut self, data: &[Sample]) -> Result<StepRecord> {
        if data.is_empty() {
            return Err(ModelError::Input("no training samples".into()));
        }
        let mix = self.config.mix;
        let total: f64 = mix.iter().sum::<f64>().max(1e-9);
        let u = self.rng.uniform() * total;
        let mut task = if u < mix[0] { Task::Drive } else if u < mix[0] + mix[1] { Task::Describe } else { Task::DriveWithContext };
        if task == Task::DriveWithContext && !data.iter().any(|s| !s.context.is_empty()) {
            task = Task::Drive;
        }
        let pool = batch_pool(data, task, self.config.shift_repeat);
        let samples: Vec<&Sample> = (0..self.config.batch.max(1))
            .map(|_| {
                let r = self.rng.next_u64() as usize;
                if pool.is_empty() { &data[r % data.len()] } else { &data[pool[r % pool.len()]] }
            })
            .collect();
        let (loss, parts) = self.vla.batch_loss(&Batch { samples, task })?;
        if !parts.total.is_finite() {
            return Err(ModelError::Input(format!("loss became {} at step {}", parts.total, self.step)));
        }
        let lr = self.config.lr_at(self.step);
        let grad_norm = self.opt.backward_step(&loss, lr)?;
        let rec = StepRecord { step: self.step, task, loss: parts, lr, grad_norm };
        self.history.push(rec);
        self.step += 1;
        Ok(rec)
    }

    /// Writes the model (`dir/model/`), the optimiser's moments and the trainer state.
    /// Written to a temporary folder first and then moved, so an interrupted save leaves
    /// the previous checkpoint intact.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<()> {
        let io = |path: &Path| { let p = path.to_path_buf(); move |error| ModelError::Io { path: p, error } };
        let tmp = dir.with_extension("partial");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        self.vla.save(tmp.join(MODEL_DIR))?;
        crate::io::write_safetensors(&tmp.join(OPTIMIZER), &self.opt.state_tensors())?;
        let state = TrainerState { step: self.step, rng: self.rng.0, config: self.config.clone(), history: self.history.clone() };
        let path = tmp.join(STATE);
        let text = serde_json::to_string(&state).map_err(|e| ModelError::Json { path: path.clone(), field: ".".into(), message: e.to_string() })?;
        std::fs::write(&path, text).map_err(io(&path))?;
        // Swap in the new checkpoint; the old one is removed only once the new one is in place.
        let old = dir.with_extension("old");
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        if dir.exists() {
            std::fs::rename(dir, &old).map_err(io(dir))?;
        }
        std::fs::rename(&tmp, dir).map_err(io(dir))?;
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        Ok(())
    }

    /// Resumes a checkpoint written by [`Trainer::save_checkpoint`]; `steps` may extend the run.
    pub fn resume(dir: &Path, steps: Option<usize>) -> Result<Trainer> {
        let path = dir.join(STATE);
        let text = std::fs::read_to_string(&path).map_err(|error| ModelError::Io { path: path.clone(), error })?;
        let de = &mut serde_json::Deserializer::from_str(&text);
        let mut state: TrainerState = serde_path_to_error::deserialize(de).map_err(|e| ModelError::Json { path: path.clone(), field: e.path().to_string(), message: e.inner().to_string() })?;
        if let Some(s) = steps {
            state.config.steps = s;
        }
        let (vla, varmap) = Vla::load_trainable(dir.join(MODEL_DIR))?;
        let mut opt = AdamW::new(&varmap, state.config.weight_decay)?;
        opt.load_state(&dir.join(OPTIMIZER))?;
        opt.steps = state.step as u64;
        Ok(Trainer { vla, varmap, opt, config: state.config, rng: SplitMix64(state.rng), step: state.step, history: state.history })
    }

    /// The variables being trained.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(shift_m: f32, context: bool) -> Sample {
        Sample {
            frame: Frame { obs: vec![0.0; 4], n_obs: 1, state: vec![0.0; 2], route: vec![0.0; 2], n_route: 1 },
            instruction: vec![1],
            context: if context { vec![2] } else { Vec::new() },
            description: vec![3],
            motion: Motion { v_des: 5.0, stop_m: None, lead_mps: 0.0, shift_m, acc: 0.0 },
        }
    }

    #[test]
    fn lane_change_samples_are_repeated_in_driving_batches_only() {
        let data = vec![sample(0.0, true), sample(-2.5, false), sample(0.4, true), sample(3.0, true)];
        // Uniform draws: no pool, except that a context is required.
        assert!(batch_pool(&data, Task::Drive, 1).is_empty());
        assert_eq!(batch_pool(&data, Task::DriveWithContext, 1), vec![0, 2, 3]);
        // Samples shifting by more than SHIFT_SAMPLE_M (1 and 3; not 0.4 m) come `repeat` times.
        assert_eq!(batch_pool(&data, Task::Drive, 3), vec![0, 1, 1, 1, 2, 3, 3, 3]);
        assert_eq!(batch_pool(&data, Task::DriveWithContext, 3), vec![0, 2, 3, 3, 3]);
        // Descriptions are not reweighted.
        assert!(batch_pool(&data, Task::Describe, 3).is_empty());
    }
}
