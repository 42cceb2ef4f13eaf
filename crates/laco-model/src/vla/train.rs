//! Training the VLA: multi-task batches (driving, scene description, driving with a text
//! context), a written-out AdamW whose state is saved with the weights (so a run resumes
//! exactly where it stopped), and a cosine learning-rate schedule.
//!
//! Everything goes through the differentiable path ([`crate::Exec::Differentiable`]):
//! candle's fused softmax / rms_norm / rope have no backward pass, so that path uses this
//! crate's own (`grad_ops`).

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
    /// Late fusion: motion from the ego's frame with its collaborators' detections merged
    /// into its object tokens ([`Sample::shared_frame`]), labelled by what the vehicles
    /// observe together ([`Sample::shared_motion`]).
    DriveShared,
    /// Motion from the ego's own frame and a collaborator's KV payload of the previous tick
    /// ([`Sample::collab`]), produced by the model being trained and fused as at run time
    /// ([`PayloadFn`]), labelled by [`Sample::shared_motion`].
    DriveWithPayload,
}

impl Task {
    /// The tasks every dataset can train.
    pub const ALL: [Task; 3] = [Task::Drive, Task::Describe, Task::DriveWithContext];
    /// The collaboration tasks (samples recorded with a collaborator).
    pub const COLLAB: [Task; 2] = [Task::DriveShared, Task::DriveWithPayload];

    /// Whether a sample can train this task.
    pub fn accepts(self, s: &Sample) -> bool {
        match self {
            Task::Drive | Task::Describe => true,
            Task::DriveWithContext => !s.context.is_empty(),
            Task::DriveShared => s.shared_frame.is_some() && s.shared_motion.is_some(),
            Task::DriveWithPayload => s.collab.is_some() && s.shared_motion.is_some(),
        }
    }

    /// Whether this task's loss reaches the parameter `name`: descriptions end in the LM
    /// head and never read the motion head, driving the other way round.
    pub fn reaches(self, name: &str) -> bool {
        if selects(super::LATENT_ADAPTER, name) || selects(super::FOREIGN_ADAPTER, name) {
            // Only latent steps read it, and only payloads carry them.
            return self == Task::DriveWithPayload;
        }
        match self {
            Task::Describe => !selects("vla.motion_head", name),
            _ => !selects("lm_head", name),
        }
    }
}

/// A collaborator's view of the previous tick: what its payload is made from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CollabView {
    pub sender: u32,
    pub frame: Frame,
    pub instruction: Vec<u32>,
}

/// A collaborator's payload fused for one training sample: what the ego's `<act>` query
/// attends to beside its own prefix, and the query's position after the band of received
/// tokens (see laco-agent's `laco::fusion`). Its tensors may carry gradients back to what
/// made them (the sender's latent steps, `laco train --payload-grad`); detach them
/// otherwise.
#[derive(Clone, Debug)]
pub struct TrainPayload {
    pub foreign: crate::cache::ForeignKv,
    pub query_pos: usize,
}

/// Produces the fused payload of a [`Task::DriveWithPayload`] sample with the model as it
/// is now, given the sample and its prefix length (`None`: nothing to fuse).
pub type PayloadFn<'a> = dyn Fn(&Vla, &Sample, usize) -> Result<Option<TrainPayload>> + 'a;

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
    /// The frame with the collaborators' detections (of the previous tick) merged into the
    /// object tokens, when they add anything.
    #[serde(default)]
    pub shared_frame: Option<Frame>,
    /// The label given what the ego and its collaborators observe together.
    #[serde(default)]
    pub shared_motion: Option<Motion>,
    /// A collaborator's view of the previous tick.
    #[serde(default)]
    pub collab: Option<CollabView>,
    /// The decision of the same sensor expert as [`Sample::shared_motion`] on the ego's
    /// sensor alone: where the two differ, collaboration changes what to do.
    #[serde(default)]
    pub alone_motion: Option<Motion>,
    /// Which of the labels slow down for caution (laco-sim's `PlanTrace::cautious`).
    #[serde(default)]
    pub caution: Caution,
    /// Floats of [`Sample::frame`]'s observation rows that a describing prompt sets to 1
    /// (the feature layout's description slots; empty where it has none): describe batches
    /// read the frame with them set, every other task without.
    #[serde(default)]
    pub describe_marks: Vec<u32>,
}

/// Which of a sample's labels lower the desired speed for caution (a walker at the kerb,
/// a hazard the privileged expert anticipates): one flag per label source.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Caution {
    /// [`Sample::motion`].
    pub privileged: bool,
    /// [`Sample::alone_motion`].
    pub alone: bool,
    /// [`Sample::shared_motion`].
    pub shared: bool,
}

/// Which of a sample's decisions labels a task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Source {
    Privileged,
    Alone,
    Shared,
}

/// A batch: samples, the task they train and which labels drive it.
pub struct Batch<'a> {
    pub samples: Vec<&'a Sample>,
    pub task: Task,
    pub labels: Labels,
}

/// Which decisions label the driving tasks. The collaboration tasks always take the sensor
/// expert given the collaborators' detections ([`Sample::shared_motion`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Labels {
    /// Driving alone and with a text context: the privileged expert ([`Sample::motion`]).
    #[default]
    Privileged,
    /// Labels that depend only on what the vehicles observe ([`TrainConfig::sensor_labels`]):
    /// driving alone takes the sensor expert on the ego's own sensor
    /// ([`Sample::alone_motion`]), driving with another vehicle's description the sensor
    /// expert given what the vehicles see together; the privileged expert where neither
    /// was recorded.
    Observable,
}

impl Sample {
    /// The frame `task` reads.
    fn frame_for(&self, task: Task) -> &Frame {
        match (task, &self.shared_frame) {
            (Task::DriveShared, Some(f)) => f,
            _ => &self.frame,
        }
    }

    /// Whether what the collaborators share changes the decision: the shared and the
    /// ego-alone labels differ in stopping, in desired speed by more than 1.5 m/s or in
    /// acceleration by more than 1 m/s².
    pub fn collaboration_matters(&self) -> bool {
        match (self.shared_motion, self.alone_motion) {
            (Some(a), Some(b)) => a.stop_m.is_some() != b.stop_m.is_some() || (a.v_des - b.v_des).abs() > 1.5 || (a.acc - b.acc).abs() > 1.0,
            _ => false,
        }
    }

    /// Which decision labels `task` under `labels` (the privileged expert's where the
    /// chosen one was not recorded).
    fn source_for(&self, task: Task, labels: Labels) -> Source {
        let (shared, alone) = (self.shared_motion.is_some(), self.alone_motion.is_some());
        match (task, labels) {
            (Task::DriveShared | Task::DriveWithPayload, _) if shared => Source::Shared,
            (Task::DriveWithContext, Labels::Observable) if shared => Source::Shared,
            (Task::DriveWithContext | Task::Drive, Labels::Observable) if alone => Source::Alone,
            _ => Source::Privileged,
        }
    }

    /// The motion label of `task` under `labels`.
    fn motion_for(&self, task: Task, labels: Labels) -> Motion {
        let label = match self.source_for(task, labels) {
            Source::Shared => self.shared_motion,
            Source::Alone => self.alone_motion,
            Source::Privileged => None,
        };
        label.unwrap_or(self.motion)
    }

    /// Whether the label of `task` under `labels` slows down for caution.
    pub fn cautious_for(&self, task: Task, labels: Labels) -> bool {
        match self.source_for(task, labels) {
            Source::Shared => self.caution.shared,
            Source::Alone => self.caution.alone,
            Source::Privileged => self.caution.privileged,
        }
    }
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
    /// The loss of one batch (differentiable) and its parts (no payload tasks).
    pub fn batch_loss(&self, batch: &Batch) -> Result<(Tensor, LossParts)> {
        self.batch_loss_with(batch, &|_: &Vla, _: &Sample, _: usize| Ok(None))
    }

    /// [`Vla::batch_loss`], with `payloads` producing the fused payloads of a
    /// [`Task::DriveWithPayload`] batch.
    pub fn batch_loss_with(&self, batch: &Batch, payloads: &PayloadFn) -> Result<(Tensor, LossParts)> {
        self.batch_loss_impl(batch, payloads, None)
    }

    /// The decisions a driving batch's training forward makes, one per sample (what the
    /// loss compares with the labels): a check that training sees what run time sees.
    pub fn batch_motions(&self, batch: &Batch, payloads: &PayloadFn) -> Result<Vec<Motion>> {
        if batch.task == Task::Describe {
            return Err(ModelError::Input("a description batch makes no decisions".into()));
        }
        let mut raw = None;
        self.batch_loss_impl(batch, payloads, Some(&mut raw))?;
        let raw = raw.ok_or_else(|| ModelError::Input("no decisions".into()))?.to_vec2::<f32>()?;
        Ok(raw.iter().map(|r| Motion::from_raw(r)).collect())
    }

    fn batch_loss_impl(&self, batch: &Batch, payloads: &PayloadFn, raw_out: Option<&mut Option<Tensor>>) -> Result<(Tensor, LossParts)> {
        let n = batch.samples.len();
        if n == 0 {
            return Err(ModelError::Input("empty batch".into()));
        }
        let task = batch.task;
        self.check_batch(batch)?;
        let (obs, state, route) = self.project_batch(batch)?;
        let (seqs, tails, fused) = self.sequences(batch, &obs, &state, &route, payloads)?;
        let (x, t_max) = pad_and_stack(&seqs, self.hidden_size())?;
        let hidden = if task == Task::DriveWithPayload {
            let foreign = self.batch_foreign(&fused, &tails, t_max)?;
            self.lm.forward_batch_foreign(&x, &foreign, Exec::Differentiable)?
        } else {
            self.lm.forward_batch(&x, Exec::Differentiable)?
        };
        let hidden = hidden.reshape((n * t_max, self.hidden_size()))?;
        if task == Task::Describe {
            return self.description_loss(batch, &hidden, &tails, t_max);
        }
        self.decision_loss(batch, &hidden, &tails, t_max, raw_out)
    }

    /// Every sample holds what its batch's task needs, in this model's widths.
    fn check_batch(&self, batch: &Batch) -> Result<()> {
        let task = batch.task;
        // (A driving-with-context sample without a context just drives.)
        if let Some(s) = batch.samples.iter().find(|s| task != Task::DriveWithContext && !task.accepts(s)) {
            return Err(ModelError::Input(format!("a {task:?} batch holds a sample without what the task needs ({} context words, shared frame {}, collaborator {})", s.context.len(), s.shared_frame.is_some(), s.collab.is_some())));
        }
        for s in &batch.samples {
            self.check_frame(s.frame_for(task))?;
            let len = s.frame_for(task).obs.len();
            if let Some(m) = s.describe_marks.iter().find(|&&m| m as usize >= len) {
                return Err(ModelError::Input(format!("a sample's description mark {m} lies outside its {len} observation floats")));
            }
        }
        Ok(())
    }

    /// Every sample's observation, state and route features projected at once (a
    /// description batch with its description slots marked).
    fn project_batch(&self, batch: &Batch) -> Result<(Tensor, Tensor, Tensor)> {
        let dev = Device::Cpu;
        let c = self.config();
        let task = batch.task;
        let describe = task == Task::Describe;
        let cat_rows = |get: &dyn Fn(&Sample) -> &[f32], width: usize| -> Result<Tensor> {
            let data: Vec<f32> = batch.samples.iter().flat_map(|s| get(s).iter().copied()).collect();
            let rows = data.len() / width;
            Ok(Tensor::from_vec(data, (rows, width), &dev)?)
        };
        let mut obs_rows: Vec<f32> = batch.samples.iter().flat_map(|s| s.frame_for(task).obs.iter().copied()).collect();
        if describe {
            let mut at = 0;
            for s in &batch.samples {
                for &m in &s.describe_marks {
                    obs_rows[at + m as usize] = 1.0;
                }
                at += s.frame_for(task).obs.len();
            }
        }
        let n_rows = obs_rows.len() / c.obs_dim;
        let obs = self.obs_proj.forward(&Tensor::from_vec(obs_rows, (n_rows, c.obs_dim), &dev)?)?;
        let state = self.state_proj.forward(&cat_rows(&|s| &s.frame_for(task).state, c.state_dim)?)?;
        let route = self.route_proj.forward(&cat_rows(&|s| &s.frame_for(task).route, c.route_dim)?)?;
        Ok((obs, state, route))
    }

    /// Each sample's embedded sequence (prompt, description words or a payload's band of
    /// placeholder rows), the row of its tail token, and a payload batch's fused payloads.
    #[allow(clippy::type_complexity)]
    fn sequences(&self, batch: &Batch, obs: &Tensor, state: &Tensor, route: &Tensor, payloads: &PayloadFn) -> Result<(Vec<Tensor>, Vec<usize>, Vec<Option<(TrainPayload, std::ops::Range<usize>)>>)> {
        let dev = Device::Cpu;
        let n = batch.samples.len();
        let task = batch.task;
        let with_context = task == Task::DriveWithContext;
        let describe = task == Task::Describe;
        let tail = if describe { special::DESC } else { special::ACT };
        let mut seqs = Vec::with_capacity(n);
        let mut tails = Vec::with_capacity(n);
        // Per sample of a payload batch: its fused payload and where its band of
        // placeholder rows (which no query attends to) lies.
        let mut fused: Vec<Option<(TrainPayload, std::ops::Range<usize>)>> = Vec::with_capacity(n);
        let (mut oi, mut ri) = (0usize, 0usize);
        for (i, s) in batch.samples.iter().enumerate() {
            let f = s.frame_for(task);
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
            let mut tail_at = layout.tail;
            if task == Task::DriveWithPayload {
                let p = payloads(self, s, layout.prefix)?;
                let band = match &p {
                    Some(p) if p.query_pos < layout.prefix => return Err(ModelError::Input(format!("payload query position {} inside the prefix of {}", p.query_pos, layout.prefix))),
                    Some(p) => layout.prefix..p.query_pos,
                    None => layout.prefix..layout.prefix,
                };
                if !band.is_empty() {
                    // The prefix, one placeholder row per received position, then `<act>`.
                    let d = self.hidden_size();
                    e = Tensor::cat(&[&e.narrow(0, 0, layout.prefix)?, &Tensor::zeros((band.len(), d), DType::F32, &dev)?, &e.narrow(0, layout.tail, 1)?], 0)?;
                    tail_at = band.end;
                }
                fused.push(p.map(|p| (p, band)));
            }
            tails.push(tail_at);
            seqs.push(e);
        }
        Ok((seqs, tails, fused))
    }

    /// The description loss: cross-entropy of the words after `<desc>` (and `<eos>`).
    fn description_loss(&self, batch: &Batch, hidden: &Tensor, tails: &[usize], t_max: usize) -> Result<(Tensor, LossParts)> {
        let dev = Device::Cpu;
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
        Ok((loss, LossParts { total: v, motion: 0.0, text: v }))
    }

    /// The decision loss at each sample's `<act>` row against the task's labels (the raw
    /// decisions go to `raw_out` when asked for).
    fn decision_loss(&self, batch: &Batch, hidden: &Tensor, tails: &[usize], t_max: usize, raw_out: Option<&mut Option<Tensor>>) -> Result<(Tensor, LossParts)> {
        let dev = Device::Cpu;
        let n = batch.samples.len();
        let task = batch.task;
        let idx = Tensor::from_vec(tails.iter().enumerate().map(|(i, &t)| (i * t_max + t) as u32).collect::<Vec<_>>(), n, &dev)?;
        let raw = self.motion_raw(&hidden.index_select(&idx, 0)?)?; // [n, MOTION_OUT]
        if let Some(out) = raw_out {
            *out = Some(raw.detach());
        }
        let tg: Vec<f32> = batch.samples.iter().flat_map(|s| s.motion_for(task, batch.labels).targets()).collect();
        let tg = Tensor::from_vec(tg, (n, MOTION_OUT), &dev)?;
        let loss = motion_loss(&raw, &tg)?;
        let v = loss.to_scalar::<f32>()?;
        Ok((loss, LossParts { total: v, motion: v, text: 0.0 }))
    }
}

/// Sequences padded with zero rows to the longest and stacked `[n, t_max, d]`.
fn pad_and_stack(seqs: &[Tensor], d: usize) -> Result<(Tensor, usize)> {
    let dev = Device::Cpu;
    let t_max = seqs.iter().map(|e| e.dims()[0]).max().unwrap_or(1);
    let padded = seqs
        .iter()
        .map(|e| {
            let t = e.dims()[0];
            if t == t_max { Ok(e.clone()) } else { Ok(Tensor::cat(&[e, &Tensor::zeros((t_max - t, d), DType::F32, &dev)?], 0)?) }
        })
        .collect::<Result<Vec<_>>>()?;
    let x = Tensor::stack(&padded, 0)?;
    Ok((x, t_max))
}

impl Vla {
    /// The per-layer foreign K/V and masks of a payload batch: sample i's `<act>` row (at
    /// `tails[i]`) sees its prefix, itself and its own payload's tokens at the layers the
    /// payload covers; every row sees causally what came before it except the band's
    /// placeholder rows; padding of foreign tokens is masked.
    fn batch_foreign(&self, fused: &[Option<(TrainPayload, std::ops::Range<usize>)>], tails: &[usize], t: usize) -> Result<crate::model::BatchForeign> {
        let lc = self.lm.config();
        let (layers, nkv, hd) = (lc.num_hidden_layers, lc.num_key_value_heads, lc.head_dim);
        let b = fused.len();
        let dev = Device::Cpu;
        let mut per_layer = Vec::with_capacity(layers);
        let mut masks: Vec<Tensor> = Vec::with_capacity(layers);
        // Layers that receive the same tokens share one mask (a payload covers layers 0..L).
        let mut last: Option<(Vec<usize>, Tensor)> = None;
        for l in 0..layers {
            let counts: Vec<usize> = fused.iter().map(|f| f.as_ref().map_or(0, |(p, _)| p.foreign.tokens_at(l))).collect();
            let f_max = counts.iter().copied().max().unwrap_or(0);
            if let Some((c, m)) = &last
                && *c == counts
            {
                masks.push(m.clone());
            } else {
                let m = self.payload_mask(fused, tails, t, &counts, f_max)?;
                last = Some((counts.clone(), m.clone()));
                masks.push(m);
            }
            if f_max == 0 {
                per_layer.push(None);
                continue;
            }
            let pad = |x: Option<&Tensor>, n: usize| -> Result<Tensor> {
                let zeros = || Tensor::zeros((nkv, f_max - n, hd), DType::F32, &dev);
                Ok(match x {
                    // Not detached: a payload made with gradients ([`TrainPayload`])
                    // trains what made it.
                    Some(x) if n == f_max => x.to_dtype(DType::F32)?,
                    Some(x) => Tensor::cat(&[&x.to_dtype(DType::F32)?, &zeros()?], 1)?,
                    None => Tensor::zeros((nkv, f_max, hd), DType::F32, &dev)?,
                })
            };
            let (mut ks, mut vs) = (Vec::with_capacity(b), Vec::with_capacity(b));
            for (i, f) in fused.iter().enumerate() {
                let kv = f.as_ref().and_then(|(p, _)| p.foreign.layer(l));
                ks.push(pad(kv.map(|kv| &kv.k), counts[i])?);
                vs.push(pad(kv.map(|kv| &kv.v), counts[i])?);
            }
            let k = Tensor::stack(&ks, 0)?.reshape((b * nkv, f_max, hd))?;
            let v = Tensor::stack(&vs, 0)?.reshape((b * nkv, f_max, hd))?;
            per_layer.push(Some(crate::cache::LayerKv::new(k, v)?));
        }
        Ok(crate::model::BatchForeign { per_layer, mask: masks })
    }

    /// The additive mask `[B, T, T + f_max]` of one layer of a payload batch whose sample
    /// i receives `counts[i]` foreign tokens (see [`Vla::batch_foreign`]).
    fn payload_mask(&self, fused: &[Option<(TrainPayload, std::ops::Range<usize>)>], tails: &[usize], t: usize, counts: &[usize], f_max: usize) -> Result<Tensor> {
        let b = fused.len();
        let mut mask = vec![0f32; b * t * (t + f_max)];
        for (i, f) in fused.iter().enumerate() {
            let band = f.as_ref().map_or(0..0, |(_, band)| band.clone());
            for r in 0..t {
                for c in 0..t + f_max {
                    let open = if c < t { c <= r && !band.contains(&c) } else { r == tails[i] && c - t < counts[i] };
                    if !open {
                        mask[(i * t + r) * (t + f_max) + c] = f32::NEG_INFINITY;
                    }
                }
            }
        }
        Ok(Tensor::from_vec(mask, (b, t, t + f_max), &Device::Cpu)?)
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
    /// Per variable, where it trains (`u8`, 1: trained) when only part of it does.
    masks: Vec<Option<Tensor>>,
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
        let masks = vec![None; vars.len()];
        Ok(AdamW { vars, masks, m, v: v2, steps: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay, clip_norm: 1.0 })
    }

    /// [`AdamW::new`], with the variables named in `masks` trained only where their mask
    /// (`u8`, their shape) is 1: elsewhere the gradient counts as 0 and the value stays
    /// bit-identical, weight decay included.
    pub fn masked(varmap: &VarMap, weight_decay: f64, masks: &[(String, Tensor)]) -> Result<AdamW> {
        let mut opt = AdamW::new(varmap, weight_decay)?;
        for (name, mask) in masks {
            let i = opt.vars.iter().position(|(n, _)| n == name).ok_or_else(|| ModelError::Input(format!("a training mask for `{name}`, which is not trained")))?;
            if mask.dims() != opt.vars[i].1.as_tensor().dims() {
                return Err(ModelError::ShapeMismatch { path: "<training mask>".into(), name: name.clone(), expected: opt.vars[i].1.as_tensor().dims().to_vec(), found: mask.dims().to_vec() });
            }
            opt.masks[i] = Some(mask.to_dtype(DType::U8)?);
        }
        Ok(opt)
    }

    /// How many elements of the parameters it updates (a masked variable counts where its
    /// mask is 1).
    pub fn trained_elements(&self) -> Result<usize> {
        let mut n = 0;
        for ((_, var), mask) in self.vars.iter().zip(&self.masks) {
            n += match mask {
                Some(m) => m.to_dtype(DType::U32)?.sum_all()?.to_scalar::<u32>()? as usize,
                None => var.as_tensor().elem_count(),
            };
        }
        Ok(n)
    }

    /// One update from the gradients of `loss`; returns the gradient norm before clipping.
    /// Parameters the loss does not reach (the LM head in a driving batch) are left as they
    /// are, moments included, as PyTorch does for a parameter without a gradient. A loss
    /// that reaches none of them is refused: the step would train nothing.
    pub fn backward_step(&mut self, loss: &Tensor, lr: f64) -> Result<f32> {
        let grads = loss.backward()?;
        if !self.vars.iter().any(|(_, v)| grads.get(v.as_tensor()).is_some()) {
            let names: Vec<&str> = self.vars.iter().map(|(n, _)| n.as_str()).collect();
            return Err(ModelError::Input(format!("the loss reaches none of the trained parameters ({})", names.join(", "))));
        }
        let mut sq = 0.0f64;
        let mut gs = Vec::with_capacity(self.vars.len());
        for ((_, var), mask) in self.vars.iter().zip(&self.masks) {
            let g = match (grads.get(var.as_tensor()), mask) {
                (Some(g), Some(mask)) => Some(mask.where_cond(g, &g.zeros_like()?)?),
                (g, _) => g.cloned(),
            };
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
            let next = (decayed - (update * lr)?)?;
            match &self.masks[i] {
                Some(mask) => var.set(&mask.where_cond(&next, w)?)?,
                None => var.set(&next)?,
            }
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

/// Whether the parameter name `only` selects `name`: the name itself or a dotted group above
/// it (`lm_head` selects `lm_head.weight`, `model.layers.5` every parameter of layer 5).
pub fn selects(only: &str, name: &str) -> bool {
    name == only || name.strip_prefix(only).is_some_and(|rest| rest.starts_with('.'))
}

/// One entry of [`TrainConfig::train_only`]: a parameter name or dotted group, or some rows
/// or columns of one matrix, `NAME[rows=SPANS]` / `NAME[cols=SPANS]`, where SPANS joins
/// indices and half-open ranges with `+` (`model.embed_tokens.weight[rows=10+13..583]`,
/// `vla.obs_proj.fc1.weight[cols=139..145]`).
#[derive(Clone, Debug, PartialEq)]
pub struct TrainedPart {
    pub name: String,
    /// `None`: every element; `Some((axis, indices))`: rows (axis 0) or columns (axis 1).
    pub slice: Option<(usize, Vec<usize>)>,
}

impl TrainedPart {
    /// Parses one entry; the error names it and what is wrong.
    pub fn parse(text: &str) -> Result<TrainedPart> {
        let bad = |why: &str| ModelError::Input(format!("train only `{text}`: {why}"));
        let Some((name, rest)) = text.split_once('[') else {
            if text.is_empty() {
                return Err(bad("empty name"));
            }
            return Ok(TrainedPart { name: text.to_string(), slice: None });
        };
        let inner = rest.strip_suffix(']').ok_or_else(|| bad("a slice ends with `]`"))?;
        let (axis, spans) = match inner.split_once('=') {
            Some(("rows", s)) => (0, s),
            Some(("cols", s)) => (1, s),
            _ => return Err(bad("a slice is [rows=SPANS] or [cols=SPANS]")),
        };
        let mut indices = Vec::new();
        for span in spans.split('+') {
            let num = |t: &str| t.trim().parse::<usize>().map_err(|_| bad(&format!("`{t}` is not an index")));
            match span.split_once("..") {
                Some((a, b)) => {
                    let (a, b) = (num(a)?, num(b)?);
                    if a >= b {
                        return Err(bad(&format!("the range {a}..{b} is empty")));
                    }
                    indices.extend(a..b);
                }
                None => indices.push(num(span)?),
            }
        }
        indices.sort_unstable();
        indices.dedup();
        Ok(TrainedPart { name: name.to_string(), slice: Some((axis, indices)) })
    }

    /// Whether this part touches the parameter `name` (a slice names one parameter exactly).
    pub fn selects(&self, name: &str) -> bool {
        if self.slice.is_some() { self.name == name } else { selects(&self.name, name) }
    }
}

/// The indices a batch of `task` draws from (empty: every sample, uniformly): driving
/// with a context needs a context; driving tasks repeat lane-change samples
/// [`TrainConfig::shift_repeat`] times and cautious ones [`TrainConfig::caution_repeat`]
/// times, collaboration tasks the samples where collaboration matters
/// [`TrainConfig::collab_repeat`] times (the factors multiply).
fn batch_pool(data: &[Sample], task: Task, config: &TrainConfig) -> Vec<usize> {
    let driving = task != Task::Describe;
    let (repeat, caution_repeat) = if driving { (config.shift_repeat.max(1), config.caution_repeat.max(1)) } else { (1, 1) };
    let selective = !matches!(task, Task::Drive | Task::Describe);
    if repeat == 1 && caution_repeat == 1 && !selective {
        return Vec::new();
    }
    let labels = config.labels();
    let collab_repeat = config.collab_repeat;
    let collab = Task::COLLAB.contains(&task);
    let mut pool = Vec::with_capacity(data.len());
    for (i, s) in data.iter().enumerate() {
        if !task.accepts(s) {
            continue;
        }
        // Lane-change samples are the privileged label's, under either labelling.
        let mut n = if s.motion_for(task, Labels::Privileged).shift_m.abs() > SHIFT_SAMPLE_M { repeat } else { 1 };
        if s.cautious_for(task, labels) {
            n *= caution_repeat;
        }
        if collab && s.collaboration_matters() {
            n *= collab_repeat.max(1);
        }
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
    /// Relative frequency (beside `mix`) of the collaboration tasks: late fusion
    /// ([`Task::DriveShared`]) and a collaborator's KV payload ([`Task::DriveWithPayload`]).
    #[serde(default)]
    pub collab_mix: [f64; 2],
    /// Collaboration batches draw a sample where collaboration changes the decision
    /// ([`Sample::collaboration_matters`]) this many times as often as the others.
    #[serde(default = "one")]
    pub collab_repeat: usize,
    /// Driving batches draw a sample whose label slows down for caution
    /// ([`Sample::caution`], the label the batch trains on) this many times as often as the
    /// others; 1: no reweighting. Without it the desired speed ignores a walker at the kerb.
    #[serde(default = "one")]
    pub caution_repeat: usize,
    /// Label ego-only driving batches with the sensor expert on the ego's own sensor
    /// ([`Sample::alone_motion`], where recorded) instead of the privileged expert, and
    /// driving with a text context with the sensor expert given the shared detections
    /// ([`Sample::shared_motion`]): labels that depend only on what the vehicles observe,
    /// like the collaboration tasks' labels.
    #[serde(default)]
    pub sensor_labels: bool,
    /// Train only these parts ([`TrainedPart`]: names, dotted groups, rows or columns of a
    /// matrix); the rest of the model is frozen. Empty: every parameter. `["lm_head"]` with describe-only batches
    /// teaches descriptions while every driving output stays bit-identical (the LM head is
    /// read by descriptions alone when the embeddings are not tied).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub train_only: Vec<String>,
}

/// A driving label whose lateral shift exceeds this (metres) counts as a lane change.
pub const SHIFT_SAMPLE_M: f32 = 0.5;

fn one() -> usize {
    1
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig { steps: 3000, batch: 24, lr: 1e-3, warmup_steps: 100, final_lr_frac: 0.05, weight_decay: 0.01, seed: 0, mix: [0.45, 0.35, 0.2], shift_repeat: 1, collab_mix: [0.0, 0.0], collab_repeat: 1, caution_repeat: 1, sensor_labels: false, train_only: Vec::new() }
    }
}

impl TrainConfig {
    /// The labels of the driving tasks.
    pub fn labels(&self) -> Labels {
        if self.sensor_labels { Labels::Observable } else { Labels::Privileged }
    }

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

/// The losses on held-out samples at one step (the loss plot's dots). A task without
/// samples of its kind reads 0.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ValidationRecord {
    pub step: usize,
    pub drive: f32,
    pub describe: f32,
    pub drive_with_context: f32,
    /// Late fusion and LACO payload tasks (0 without collaboration samples).
    pub drive_shared: f32,
    pub drive_with_payload: f32,
}

#[derive(Serialize, Deserialize)]
struct TrainerState {
    step: usize,
    rng: u64,
    config: TrainConfig,
    history: Vec<StepRecord>,
    /// Absent from checkpoints written before validations were kept.
    #[serde(default)]
    validation: Vec<ValidationRecord>,
}

/// What a checkpoint holds of a run's course: the per-step records and the validations.
#[derive(Deserialize)]
pub struct TrainingHistory {
    pub history: Vec<StepRecord>,
    #[serde(default)]
    pub validation: Vec<ValidationRecord>,
}

impl TrainingHistory {
    /// Reads `dir/trainer.json` of a checkpoint written by [`Trainer::save_checkpoint`]
    /// (the model and optimiser files are not read).
    pub fn read(dir: &Path) -> Result<TrainingHistory> {
        read_state(dir)
    }
}

/// `dir/trainer.json` of a checkpoint as `T` (an error names the file and the field).
fn read_state<T: serde::de::DeserializeOwned>(dir: &Path) -> Result<T> {
    let path = dir.join(STATE);
    let text = std::fs::read_to_string(&path).map_err(|error| ModelError::Io { path: path.clone(), error })?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    serde_path_to_error::deserialize(de).map_err(|e| ModelError::Json { path: path.clone(), field: e.path().to_string(), message: e.inner().to_string() })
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
    /// The validations the caller recorded (`laco train` adds one per checkpoint); kept
    /// in the checkpoint, so a resumed run's loss plot still has the earlier ones.
    pub validation: Vec<ValidationRecord>,
}

const STATE: &str = "trainer.json";
const OPTIMIZER: &str = "optimizer.safetensors";
const MODEL_DIR: &str = "model";

impl Trainer {
    /// With [`TrainConfig::train_only`], the other parameters become constants
    /// ([`Vla::trainable_only`]), so a backward pass stops at them. Refuses a `config` with
    /// a task (of share above 0) whose loss reaches none of the parameters it trains.
    pub fn new(vla: Vla, varmap: VarMap, config: TrainConfig) -> Result<Trainer> {
        let (vla, varmap, masks) = if config.train_only.is_empty() { (vla, varmap, Vec::new()) } else { vla.trainable_only(&config.train_only)? };
        let opt = AdamW::masked(&varmap, config.weight_decay, &masks)?;
        let shares = [config.mix[0], config.mix[1], config.mix[2], config.collab_mix[0], config.collab_mix[1]];
        let tasks = [Task::Drive, Task::Describe, Task::DriveWithContext, Task::DriveShared, Task::DriveWithPayload];
        if let Some((task, _)) = tasks.iter().zip(shares).find(|(t, w)| *w > 0.0 && !opt.vars.iter().any(|(n, _)| t.reaches(n))) {
            return Err(ModelError::Input(format!("{task:?} batches (share above 0) would train none of the parameters trained ({}): give that task a share of 0", config.train_only.join(", "))));
        }
        let rng = SplitMix64(config.seed ^ 0x7261_696E);
        Ok(Trainer { vla, varmap, opt, config, rng, step: 0, history: Vec::new(), validation: Vec::new() })
    }

    /// Picks this step's task and samples (seeded), then takes one optimiser step.
    pub fn train_step(&mut self, data: &[Sample]) -> Result<StepRecord> {
        self.train_step_with(data, &|_: &Vla, _: &Sample, _: usize| Ok(None))
    }

    /// [`Trainer::train_step`] with `payloads` making the payloads of
    /// [`Task::DriveWithPayload`] batches (see [`PayloadFn`]).
    pub fn train_step_with(&mut self, data: &[Sample], payloads: &PayloadFn) -> Result<StepRecord> {
        if data.is_empty() {
            return Err(ModelError::Input("no training samples".into()));
        }
        let weights = [self.config.mix[0], self.config.mix[1], self.config.mix[2], self.config.collab_mix[0], self.config.collab_mix[1]];
        let tasks = [Task::Drive, Task::Describe, Task::DriveWithContext, Task::DriveShared, Task::DriveWithPayload];
        let total: f64 = weights.iter().sum::<f64>().max(1e-9);
        let mut u = self.rng.uniform() * total;
        // (The last task with any weight takes what rounding leaves past the others.)
        let mut task = tasks.iter().zip(weights).rev().find(|(_, w)| *w > 0.0).map_or(Task::Drive, |(t, _)| *t);
        for (w, t) in weights.iter().zip(tasks) {
            if u < *w {
                task = t;
                break;
            }
            u -= w;
        }
        if !data.iter().any(|s| task.accepts(s)) {
            task = Task::Drive;
        }
        let pool = batch_pool(data, task, &self.config);
        let samples: Vec<&Sample> = (0..self.config.batch.max(1))
            .map(|_| {
                let r = self.rng.next_u64() as usize;
                if pool.is_empty() { &data[r % data.len()] } else { &data[pool[r % pool.len()]] }
            })
            .collect();
        let (loss, parts) = self.vla.batch_loss_with(&Batch { samples, task, labels: self.config.labels() }, payloads)?;
        if !parts.total.is_finite() {
            return Err(ModelError::Input(format!("loss became {} at step {}", parts.total, self.step)));
        }
        let lr = self.config.lr_at(self.step);
        let grad_norm = self.opt.backward_step(&loss, lr).map_err(|e| match e {
            ModelError::Input(m) => ModelError::Input(format!("step {} ({task:?} batch): {m}", self.step)),
            e => e,
        })?;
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
        let state = TrainerState { step: self.step, rng: self.rng.0, config: self.config.clone(), history: self.history.clone(), validation: self.validation.clone() };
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
        let mut state: TrainerState = read_state(dir)?;
        if let Some(s) = steps {
            state.config.steps = s;
        }
        let (vla, varmap) = Vla::load_trainable(dir.join(MODEL_DIR))?;
        let (vla, varmap, masks) = if state.config.train_only.is_empty() { (vla, varmap, Vec::new()) } else { vla.trainable_only(&state.config.train_only)? };
        let mut opt = AdamW::masked(&varmap, state.config.weight_decay, &masks)?;
        opt.load_state(&dir.join(OPTIMIZER))?;
        opt.steps = state.step as u64;
        Ok(Trainer { vla, varmap, opt, config: state.config, rng: SplitMix64(state.rng), step: state.step, history: state.history, validation: state.validation })
    }

    /// How many parameter elements the optimiser updates ([`TrainConfig::train_only`]).
    pub fn trained_elements(&self) -> Result<usize> {
        self.opt.trained_elements()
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
            ..Sample::default()
        }
    }

    /// [`batch_pool`] with these repeats and privileged labels.
    fn pool(data: &[Sample], task: Task, shift_repeat: usize, collab_repeat: usize) -> Vec<usize> {
        batch_pool(data, task, &TrainConfig { shift_repeat, collab_repeat, ..TrainConfig::default() })
    }

    #[test]
    fn cautious_samples_are_repeated_by_the_label_the_batch_trains_on() {
        let mut data = vec![sample(0.0, true), sample(0.0, true), sample(-2.5, true)];
        data[1].caution.privileged = true;
        data[2].caution.privileged = true;
        // Sample 0's sensor label is cautious, its privileged one is not.
        data[0].alone_motion = Some(data[0].motion);
        data[0].caution.alone = true;
        let config = |labels: bool| TrainConfig { shift_repeat: 3, caution_repeat: 2, sensor_labels: labels, ..TrainConfig::default() };
        assert_eq!(batch_pool(&data, Task::Drive, &config(false)), vec![0, 1, 1, 2, 2, 2, 2, 2, 2], "the factors multiply");
        assert_eq!(batch_pool(&data, Task::Drive, &config(true)), vec![0, 0, 1, 1, 2, 2, 2, 2, 2, 2]);
        assert!(batch_pool(&data, Task::Describe, &config(false)).is_empty(), "descriptions are not reweighted");
        assert!(batch_pool(&data, Task::Drive, &TrainConfig { caution_repeat: 2, ..TrainConfig::default() }).len() == 5);
    }

    #[test]
    fn lane_change_samples_are_repeated_in_driving_batches_only() {
        let data = vec![sample(0.0, true), sample(-2.5, false), sample(0.4, true), sample(3.0, true)];
        // Uniform draws: no pool, except that a context is required.
        assert!(pool(&data, Task::Drive, 1, 1).is_empty());
        assert_eq!(pool(&data, Task::DriveWithContext, 1, 1), vec![0, 2, 3]);
        // Samples shifting by more than SHIFT_SAMPLE_M (1 and 3; not 0.4 m) come `repeat` times.
        assert_eq!(pool(&data, Task::Drive, 3, 1), vec![0, 1, 1, 1, 2, 3, 3, 3]);
        assert_eq!(pool(&data, Task::DriveWithContext, 3, 1), vec![0, 2, 3, 3, 3]);
        // Descriptions are not reweighted.
        assert!(pool(&data, Task::Describe, 3, 1).is_empty());
    }

    #[test]
    fn collaboration_tasks_draw_the_samples_recorded_with_a_collaborator() {
        let mut data = vec![sample(0.0, false), sample(-2.5, false), sample(0.0, false)];
        let stop = Motion { v_des: 0.0, stop_m: Some(3.0), ..Motion::default() };
        data[1].shared_frame = Some(data[1].frame.clone());
        data[1].shared_motion = Some(stop);
        data[2].collab = Some(CollabView { sender: 1, frame: data[2].frame.clone(), instruction: vec![1] });
        data[2].shared_motion = Some(stop);
        assert_eq!(pool(&data, Task::DriveShared, 1, 1), vec![1]);
        assert_eq!(pool(&data, Task::DriveShared, 3, 1), vec![1], "its shared label (not its ego label) decides: no lane change");
        assert_eq!(pool(&data, Task::DriveWithPayload, 1, 1), vec![2]);
        // They read the shared frame and label; the ego-only tasks never do.
        assert_eq!(data[1].motion_for(Task::DriveShared, Labels::Privileged), stop);
        assert_eq!(data[1].motion_for(Task::Drive, Labels::Privileged), data[1].motion);
        assert!(!Task::DriveWithPayload.accepts(&data[1]) && !Task::DriveShared.accepts(&data[2]));
    }

    #[test]
    fn observable_labels_replace_the_privileged_expert_where_recorded() {
        let mut s = sample(0.0, false);
        let (alone, shared) = (Motion { v_des: 4.0, ..Motion::default() }, Motion { v_des: 0.0, stop_m: Some(3.0), ..Motion::default() });
        let label = |s: &Sample, t: Task| s.motion_for(t, Labels::Observable);
        assert_eq!((label(&s, Task::Drive), label(&s, Task::DriveWithContext)), (s.motion, s.motion), "nothing recorded: the privileged label");
        s.alone_motion = Some(alone);
        assert_eq!((label(&s, Task::Drive), label(&s, Task::DriveWithContext)), (alone, alone));
        s.shared_motion = Some(shared);
        assert_eq!((label(&s, Task::Drive), label(&s, Task::DriveWithContext), label(&s, Task::DriveShared)), (alone, shared, shared));
        for t in [Task::Drive, Task::DriveWithContext] {
            assert_eq!(s.motion_for(t, Labels::Privileged), s.motion, "{t:?}");
        }
        assert_eq!(TrainConfig { sensor_labels: true, ..TrainConfig::default() }.labels(), Labels::Observable);
    }
}
