//! `laco train`: collect expert demonstrations in the simulator and train the driving VLA.
//!
//! Writes into `--out`: `checkpoint/` (model, optimiser moments, trainer state; `--resume`
//! continues from it), `model/` (the trained model: config.json + model.safetensors),
//! `loss.png`, and `train.json` (the command's settings, dataset counts, losses, timings).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use laco_lab::dataset::{self, CollectConfig};
use laco_agent::{features, text};
use laco_model::ModelConfig;
use laco_model::vla::{Batch, SHIFT_SAMPLE_M, Sample, Task, TrainConfig, Trainer, Vla, VlaConfig, Vocab};
use laco_sim::sensors::RigSpec;
use laco_sim::map::Map;
use laco_sim::suite::{RouteEntry, Suite};
use std::sync::Arc;
use serde::Serialize;

use crate::inputs::load_map;
use crate::output::Progress;
use laco_lab::plot;

/// Arguments of `laco train`.
#[derive(clap::Args, Debug, Clone, Serialize)]
pub struct TrainArgs {
    /// Output folder (created).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Continue the run in --out from its checkpoint (same data settings).
    #[arg(long)]
    pub resume: bool,
    /// Procedurally generated training routes.
    #[arg(long, default_value_t = 160)]
    pub routes: usize,
    /// Extra generated routes, each with a broken-down vehicle to pass (kerb and inner
    /// lane alternating), on top of --routes.
    #[arg(long, default_value_t = 40)]
    pub overtake_routes: usize,
    /// Driving batches draw samples whose label changes lanes (|shift| > 0.5 m) this many
    /// times as often as the others (1: uniform).
    #[arg(long, default_value_t = 3)]
    pub shift_repeat: usize,
    /// Driving batches draw samples whose label slows down for caution (a walker standing
    /// at the kerb ahead, a hazard the privileged expert anticipates) this many times as
    /// often as the others (1: uniform); multiplies with --shift-repeat.
    #[arg(long, default_value_t = 1)]
    pub caution_repeat: usize,
    /// Also train on the full suite's routes that are not in the quick suite.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub suite_routes: bool,
    /// Seeds per route (1000, 1001, ...; the evaluation seeds 0-99 are not used).
    #[arg(long, default_value_t = 2)]
    pub seeds: u64,
    /// Record every n-th tick.
    #[arg(long, default_value_t = 2)]
    pub every: u64,
    /// Share of the time the executed control is perturbed.
    #[arg(long, default_value_t = 0.25)]
    pub noise: f64,
    /// Share of the drive-offs in the expert's rollouts (the ego stands, the expert
    /// accelerates) at which the ego is held still for 1–6 s more, so that the data show
    /// the expert driving off after standing longer than it would (a model that keeps
    /// standing once it stood reaches those states). 0: none.
    #[arg(long, default_value_t = 0.0)]
    pub stall_share: f64,
    /// Optimiser steps.
    #[arg(long, default_value_t = 3000)]
    pub steps: usize,
    #[arg(long, default_value_t = 24)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Seed of initialisation, route generation and batch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Relative frequency of the tasks: drive, describe, drive with a text context.
    #[arg(long, value_delimiter = ',', value_name = "DRIVE,DESCRIBE,CONTEXT", default_value = "0.45,0.35,0.2")]
    pub mix: Vec<f64>,
    /// Backbone: hidden size, layers, attention heads, KV heads, MLP width.
    #[arg(long, default_value_t = 128)]
    pub hidden: usize,
    #[arg(long, default_value_t = 6)]
    pub layers: usize,
    #[arg(long, default_value_t = 4)]
    pub heads: usize,
    #[arg(long, default_value_t = 2)]
    pub kv_heads: usize,
    #[arg(long, default_value_t = 384)]
    pub mlp: usize,
    /// DAgger: at these steps the model so far drives the training routes (one new seed) while
    /// the expert labels what it sees, and those samples join the training set. A resumed
    /// run re-collects the rounds it has passed with the model it resumes from.
    #[arg(long, value_delimiter = ',', value_name = "STEPS", default_value = "1000,2000")]
    pub dagger_at: Vec<usize>,
    /// How the model drives in DAgger rounds: `noncollab` (ego only) or `laco` (every
    /// vehicle sends and fuses LACO payloads, as `laco run --comm laco`), or both
    /// (`noncollab,laco`: each route and seed takes one by a hash), so the rounds also show
    /// the expert's labels in the states a payload-fed model reaches.
    #[arg(long, value_delimiter = ',', value_name = "MODES", default_values_t = [laco_proto::CommMode::Noncollab], value_parser = parse_dagger_comm)]
    pub dagger_comm: Vec<laco_proto::CommMode>,
    /// No DAgger rounds (only the noise-injected expert rollouts).
    #[arg(long, conflicts_with = "dagger_at")]
    pub no_dagger: bool,
    /// Save a checkpoint every N steps.
    #[arg(long, default_value_t = 250)]
    pub checkpoint_every: usize,
    /// Threads for data collection (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Ticks per episode at most (0: until the route ends).
    #[arg(long, default_value_t = 0)]
    pub max_ticks: u64,
    /// Background traffic per class (vehicles, pedestrians, cyclists each).
    #[arg(long, default_value_t = 60)]
    pub traffic: usize,
    /// Start from this trained model's weights (a folder with config.json and
    /// model.safetensors, e.g. crates/laco-model/weights) instead of a fresh initialisation:
    /// fine-tuning. Its features and backbone are kept (--hidden etc. are ignored).
    #[arg(long, value_name = "DIR", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Feature layout of a new model (default `laco-world-v4`: 12 object tokens, world
    /// frame only; `laco-world-v3`: the shipped model's 6, with distance and rank;
    /// `laco-world-v5`: v4 and where walkers stand against the carriageway; `laco-world-v6`:
    /// v5 and the lead in the state token; `laco-world-v7`: v6 and the stop lines' and the
    /// lead's distances on the stop head's √ scale; `laco-world-v8`: v7 with a line's
    /// field only where it binds; `laco-world-v9`: v8 with the sensor expert's lead, from
    /// what the ego remembers, obstacles included; `laco-world-v10`: v9 and the sensor
    /// expert's speed cap for passing a walker at the kerb ahead; `laco-world-v11`: v10
    /// with object tokens for what the ego remembers too; `laco-world-v12`: v11 with
    /// description slots, set only where the model describes). A resumed model keeps its
    /// own; so does a fine-tuned one, unless this names a layout that extends it (v4 → v5
    /// … v10, v5 → v6 … v10, v6 → v7 or v8, v9 → v10, v11 → v12): the model is then
    /// widened, the new fields' input weights starting at 0.
    #[arg(long, value_name = "NAME", value_parser = parse_layout)]
    pub features: Option<features::Layout>,
    /// Relative frequency, beside --mix, of the collaboration tasks: late fusion (the
    /// collaborators' detections in the ego's object tokens) and a collaborator's LACO
    /// payload of the previous tick, made by the model being trained; both labelled by a
    /// sensor expert given the collaborators' detections. 0,0: ego-only training.
    #[arg(long, value_delimiter = ',', value_name = "SHARED,PAYLOAD", default_value = "0,0")]
    pub collab_mix: Vec<f64>,
    /// SSKD depths (layers) the payloads of collaboration batches are cut to, one per
    /// sample, drawn evenly.
    #[arg(long, value_delimiter = ',', value_name = "LAYERS", default_value = "1,2,3,6")]
    pub collab_depths: Vec<usize>,
    /// ILD latent steps m the payloads of collaboration batches are made with, one per
    /// sample, drawn evenly (apart from the depth). A model trained with one m reads
    /// payloads of that m only (`laco run --latent-steps`; docs/collaboration-log.md);
    /// several make it read any of them.
    #[arg(long, value_delimiter = ',', value_name = "M", default_value = "10")]
    pub collab_latent_steps: Vec<usize>,
    /// Collaboration batches draw a sample where the collaborators' detections change the
    /// sensor expert's decision this many times as often as the others.
    #[arg(long, default_value_t = 4)]
    pub collab_repeat: usize,
    /// Label ego-only driving with a sensor expert on the ego's own sensor, and driving with
    /// a text context with the sensor expert given the shared detections, instead of the
    /// privileged expert (needs --collab-mix, whose rollouts record both).
    #[arg(long)]
    pub sensor_labels: bool,
    /// Train only these parts and freeze the rest: a comma list of parameter names or dotted
    /// groups (`lm_head`, `model.layers.5`, `vla.motion_head`), rows or columns of one matrix
    /// (`NAME[rows=SPANS]`, `NAME[cols=SPANS]`, SPANS as `3+10..20`), or `describe`: what
    /// descriptions read and no driving frame does (the LM head, the input weights of the
    /// description slots no driving field shares, the embeddings of words no instruction
    /// holds). With --init DIR
    /// --train-only describe --mix 0,1,0 --collab-mix 0,0 a model learns to describe while
    /// it drives as before: bit-identically in every mode but language, whose receivers
    /// read description words. A task with a share above 0 that trains none of them is
    /// refused.
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub train_only: Vec<String>,
    /// Give the --init model a latent adapter: a learnt `[d, d]` map after ILD's
    /// closed-form W_a, starting at the identity, that only latent steps read. With
    /// --payload-grad --train-only vla.latent_adapter a model learns what to send while it
    /// drives alone bit-identically.
    #[arg(long, requires = "init")]
    pub latent_adapter: bool,
    /// Give the --init model a foreign adapter: learnt maps, starting at the identity, on
    /// the keys and values of a received LACO payload at each fused layer, before the
    /// receiver attends to them. With --train-only vla.foreign_adapter --mix 0,0,0
    /// --collab-mix 0,1 a model learns to read payloads while it drives alone
    /// bit-identically (no --payload-grad needed).
    #[arg(long, requires = "init")]
    pub foreign_adapter: bool,
    /// Payload batches keep the sender's latent steps in the graph, so the receiver's
    /// driving loss trains what the sender's latent steps depend on (needs a payload share
    /// in --collab-mix).
    #[arg(long)]
    pub payload_grad: bool,
}

#[derive(Serialize)]
struct TrainReport<'a> {
    command: &'a TrainArgs,
    samples_train: usize,
    samples_validation: usize,
    routes_train: usize,
    routes_validation: usize,
    skipped: &'a [String],
    collect_s: f64,
    train_s: f64,
    parameters: usize,
    /// (step, samples added) per DAgger round.
    dagger_rounds: Vec<(usize, usize)>,
    final_validation: Validation,
    /// Where `train_s` went (this process's part of the run, from `time.from_step`).
    time: TimeReport,
}

/// Where the training time goes: optimiser steps per task, DAgger rounds, validation
/// and checkpoints (wall-clock seconds; `train_s` is their sum plus bookkeeping).
#[derive(Serialize, Default)]
struct TimeReport {
    /// The step this process started at (0, or the step a `--resume` continued from).
    from_step: usize,
    steps: Vec<TaskTime>,
    /// Seconds per DAgger round, in order.
    dagger_s: Vec<f64>,
    /// Validation, checkpoints and the loss plot.
    validation_s: f64,
}

/// The optimiser steps of one task.
#[derive(Serialize)]
struct TaskTime {
    task: Task,
    steps: usize,
    seconds: f64,
    seconds_per_step: f64,
    samples_per_s: f64,
}

impl TimeReport {
    fn add_step(&mut self, task: Task, seconds: f64) {
        match self.steps.iter_mut().find(|t| t.task == task) {
            Some(t) => {
                t.steps += 1;
                t.seconds += seconds;
            }
            None => self.steps.push(TaskTime { task, steps: 1, seconds, seconds_per_step: 0.0, samples_per_s: 0.0 }),
        }
    }

    /// Fills in the rates, once the run is over.
    fn finish(&mut self, batch: usize) {
        for t in &mut self.steps {
            t.seconds_per_step = t.seconds / t.steps.max(1) as f64;
            t.samples_per_s = (t.steps * batch) as f64 / t.seconds.max(1e-9);
        }
    }
}

/// Losses on held-out routes.
type Validation = laco_model::vla::ValidationRecord;

/// The payloads of collaboration batches: each sample's collaborator view turned into its
/// LACO payload by the model as it is, through the run-time code
/// ([`laco_agent::comm::training_payload`]), made with one of `steps` latent steps and cut
/// to one of `depths` (picked by a hash of the sample, so a resumed run picks the same);
/// with `grad` attached to the sender's latent steps (`--payload-grad`).
fn payload_maker(depths: Vec<usize>, steps: Vec<usize>, grad: bool) -> impl Fn(&Vla, &Sample, usize) -> laco_model::Result<Option<laco_model::vla::TrainPayload>> {
    move |vla, s, prefix| {
        let Some(view) = &s.collab else { return Ok(None) };
        let opts = payload_options(s, view, &depths, &steps, vla.lm.num_layers());
        laco_agent::comm::training_payload(vla, view, &opts, prefix, grad)
    }
}

/// The LACO options of sample `s`'s payload: its depth and its latent steps, each picked
/// from its list by a hash of the sample (the depth as before there were latent steps to
/// pick, so one m gives the payloads of earlier runs).
fn payload_options(s: &Sample, view: &laco_model::vla::CollabView, depths: &[usize], steps: &[usize], layers: usize) -> laco_proto::CommOptions {
    let h = laco_common::hash::fnv1a(s.frame.state.iter().chain(&view.frame.state).map(|x| u64::from(x.to_bits())));
    let depth = depths[(h % depths.len() as u64) as usize].min(layers);
    let latent_steps = steps[((h / depths.len() as u64) % steps.len() as u64) as usize];
    laco_proto::CommOptions { sskd_depth: laco_proto::Depth::Layers(depth), latent_steps, ..Default::default() }
}

/// Validation losses at `step`, against the labels the driving tasks train on.
fn validate(vla: &Vla, data: &[Sample], step: usize, labels: laco_model::vla::Labels, payloads: &laco_model::vla::PayloadFn) -> Result<Validation> {
    let n = data.len().min(96);
    if n == 0 {
        return Ok(Validation { step, ..Validation::default() });
    }
    // An even spread over the held-out samples.
    let pick: Vec<&Sample> = (0..n).map(|k| &data[k * data.len() / n]).collect();
    let mut v = Validation { step, ..Validation::default() };
    for task in Task::ALL.into_iter().chain(Task::COLLAB) {
        let mut sum = 0.0;
        let mut count = 0;
        for chunk in pick.chunks(32) {
            let samples: Vec<&Sample> = chunk.iter().copied().filter(|s| task.accepts(s)).collect();
            if samples.is_empty() {
                continue;
            }
            let (_, parts) = vla.batch_loss_with(&Batch { samples, task, labels }, payloads)?;
            sum += parts.total;
            count += 1;
        }
        let mean = if count > 0 { sum / count as f32 } else { 0.0 };
        match task {
            Task::Drive => v.drive = mean,
            Task::Describe => v.describe = mean,
            Task::DriveWithContext => v.drive_with_context = mean,
            Task::DriveShared => v.drive_shared = mean,
            Task::DriveWithPayload => v.drive_with_payload = mean,
        }
    }
    Ok(v)
}

pub fn run(args: TrainArgs) -> Result<ExitCode> {
    check_args(&args)?;
    let collab = args.collab_mix.iter().any(|m| *m > 0.0);
    let payloads = payload_maker(args.collab_depths.clone(), args.collab_latent_steps.clone(), args.payload_grad);
    let dagger_at = dagger_steps(&args)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out: cannot create {}", args.out.display()))?;
    let ck = args.out.join("checkpoint");
    if args.resume && !ck.join("trainer.json").exists() {
        bail!("--resume: no checkpoint in {}", ck.display());
    }
    let map = load_map(None)?;
    let vocab = Vocab::new(&text::vocabulary())?;
    let (routes, val_routes) = training_routes(&map, &args)?;
    let mut trainer = make_trainer(&args, &vocab, &ck)?;
    let collected = collect_samples(&args, &trainer, &map, &vocab, &routes, &val_routes, collab)?;
    let mut data = Data { train: collected.train, skipped: collected.skipped };
    let val = collected.val;
    let cfg = collected.cfg;
    let collect_s = collected.collect_s;
    let parameters = trainer.vla.parameter_count();
    let t1 = Instant::now();
    let (dagger_rounds, time) = train_loop(&args, &mut trainer, &mut data, &val, &cfg, &map, &vocab, &routes, &dagger_at, &ck, &payloads, collab)?;
    let train_s = t1.elapsed().as_secs_f64();
    let (train, skipped) = (data.train, data.skipped);
    let model_dir = args.out.join("model");
    trainer.vla.save(&model_dir)?;
    let final_validation = validate(&trainer.vla, &val, trainer.step, trainer.config.labels(), &payloads)?;
    let report = TrainReport {
        command: &args,
        samples_train: train.len(),
        samples_validation: val.len(),
        routes_train: routes.len(),
        routes_validation: val_routes.len(),
        skipped: &skipped,
        collect_s,
        train_s,
        parameters,
        dagger_rounds,
        final_validation,
        time,
    };
    std::fs::write(args.out.join("train.json"), serde_json::to_string_pretty(&report)? + "\n")?;
    eprintln!(
        "trained in {train_s:.0} s; validation drive {:.4} describe {:.4} drive-with-context {:.4} drive-shared {:.4} drive-with-payload {:.4}; model in {}",
        final_validation.drive,
        final_validation.describe,
        final_validation.drive_with_context,
        final_validation.drive_shared,
        final_validation.drive_with_payload,
        model_dir.display()
    );
    let t = &report.time;
    let steps: Vec<String> = t.steps.iter().map(|x| format!("{:?} {} steps {:.2} s/step ({:.0} samples/s)", x.task, x.steps, x.seconds_per_step, x.samples_per_s)).collect();
    eprintln!("time: {}; DAgger {:.0?} s; validation and checkpoints {:.0} s", steps.join(", "), t.dagger_s, t.validation_s);
    Ok(ExitCode::SUCCESS)
}


/// Rollout threads: `--jobs`, or every core this process may use.
fn jobs(args: &TrainArgs) -> usize {
    args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The checks of `laco train`'s arguments that clap cannot make.
fn check_args(args: &TrainArgs) -> Result<()> {
    if args.mix.len() != 3 || args.mix.iter().any(|m| !m.is_finite() || *m < 0.0) {
        bail!("--mix: give three shares, drive,describe,context, each at least 0 (got {:?})", args.mix);
    }
    if args.mix.iter().chain(&args.collab_mix).sum::<f64>() <= 0.0 {
        bail!("--mix and --collab-mix: every share is 0, so no task would train (got --mix {:?} --collab-mix {:?})", args.mix, args.collab_mix);
    }
    if args.steps == 0 || args.batch == 0 || args.shift_repeat == 0 || args.caution_repeat == 0 {
        bail!("--steps, --batch, --shift-repeat and --caution-repeat must be at least 1");
    }
    if !(0.0..0.9).contains(&args.noise) {
        bail!("--noise must be a share in [0, 0.9), got {}", args.noise);
    }
    if !(0.0..=1.0).contains(&args.stall_share) {
        bail!("--stall-share must be a share in [0, 1], got {}", args.stall_share);
    }
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    if args.collab_mix.len() != 2 || args.collab_mix.iter().any(|m| !m.is_finite() || *m < 0.0) {
        bail!("--collab-mix: give two shares, shared,payload, each at least 0 (got {:?})", args.collab_mix);
    }
    if args.collab_depths.is_empty() || args.collab_depths.contains(&0) {
        bail!("--collab-depths: give one or more layer counts, each at least 1 (got {:?})", args.collab_depths);
    }
    if args.collab_latent_steps.is_empty() || args.collab_latent_steps.iter().any(|&m| m == 0 || m > 256) {
        bail!("--collab-latent-steps: give one or more latent step counts, each 1 to 256 (got {:?})", args.collab_latent_steps);
    }
    let collab = args.collab_mix.iter().any(|m| *m > 0.0);
    if args.train_only.iter().any(|p| p == "describe") && (args.mix[0] > 0.0 || args.mix[2] > 0.0 || collab) {
        bail!("--train-only describe trains what descriptions alone read, so driving batches would train none of it: give --mix 0,SHARE,0 and --collab-mix 0,0 (got --mix {:?} --collab-mix {:?})", args.mix, args.collab_mix);
    }
    if args.payload_grad && args.collab_mix[1] <= 0.0 {
        bail!("--payload-grad trains through the payloads of payload batches: give --collab-mix a payload share above 0 (got {:?})", args.collab_mix);
    }
    if args.sensor_labels && !collab {
        bail!("--sensor-labels: the sensor expert's labels are recorded by collaboration rollouts; give --collab-mix too");
    }
    Ok(())
}

/// The steps at which DAgger rounds run (sorted, unique, before the last step).
fn dagger_steps(args: &TrainArgs) -> Result<Vec<usize>> {
    let mut dagger_at: Vec<usize> = if args.no_dagger { Vec::new() } else { args.dagger_at.clone() };
    if dagger_at.contains(&0) {
        bail!("--dagger-at: a round needs a model that has trained, so step 0 is not allowed");
    }
    dagger_at.sort_unstable();
    dagger_at.dedup();
    if dagger_at.iter().any(|&a| a >= args.steps) {
        eprintln!("DAgger rounds at step {} or later do not happen (--steps {})", args.steps, args.steps);
        dagger_at.retain(|&a| a < args.steps);
    }
    Ok(dagger_at)
}

/// The training routes (generated ones, overtaking ones, optionally the full suite's routes
/// outside the quick suite) and the validation routes (the last 8 % of the generated ones).
fn training_routes(map: &Map, args: &TrainArgs) -> Result<(Vec<RouteEntry>, Vec<RouteEntry>)> {
    // Routes: generated ones (the last 8 % held out for validation) and suite routes.
    let mut routes = dataset::random_routes(&map, args.routes, args.seed);
    let n_val = (routes.len() / 12).max(usize::from(routes.len() >= 2));
    let val_routes = routes.split_off(routes.len() - n_val);
    routes.extend(dataset::overtake_routes(&map, args.overtake_routes, args.seed));
    if args.suite_routes {
        let full = Suite::load("full", &map)?;
        let quick = Suite::load("quick", &map)?;
        routes.extend(full.routes.into_iter().filter(|r| !quick.routes.iter().any(|q| q.name == r.name)));
    }
    if routes.is_empty() {
        bail!("no training routes (--routes {} gave none the map accepts)", args.routes);
    }
    Ok((routes, val_routes))
}

/// The trainer: resumed from the checkpoint, fine-tuning (`--init`, possibly widened to a
/// layout that extends the model's), or a new model.
fn make_trainer(args: &TrainArgs, vocab: &Vocab, ck: &std::path::Path) -> Result<Trainer> {
    let tcfg = TrainConfig {
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        warmup_steps: (args.steps / 20).clamp(1, 200),
        seed: args.seed,
        mix: [args.mix[0], args.mix[1], args.mix[2]],
        shift_repeat: args.shift_repeat,
        caution_repeat: args.caution_repeat,
        collab_mix: [args.collab_mix[0], args.collab_mix[1]],
        collab_repeat: args.collab_repeat.max(1),
        sensor_labels: args.sensor_labels,
        ..TrainConfig::default()
    };
    let trainer = if args.resume && ck.join("trainer.json").exists() {
        let t = Trainer::resume(&ck, Some(args.steps)).with_context(|| format!("--resume: {}", ck.display()))?;
        eprintln!("resuming at step {} of {}", t.step, t.config.steps);
        t
    } else if let Some(dir) = &args.init {
        let (vla, varmap) = Vla::load_trainable(dir).with_context(|| format!("--init {}", dir.display()))?;
        laco_agent::drive::check_model(&vla).map_err(|e| anyhow::anyhow!("--init {}: {e}", dir.display()))?;
        eprintln!("fine-tuning {} (fingerprint {})", dir.display(), vla.fingerprint()?);
        let (vla, varmap) = if args.latent_adapter {
            eprintln!("adding a latent adapter at the identity");
            vla.with_latent_adapter().with_context(|| format!("--init {} --latent-adapter", dir.display()))?
        } else {
            (vla, varmap)
        };
        let (vla, varmap) = if args.foreign_adapter {
            eprintln!("adding a foreign adapter at the identity");
            vla.with_foreign_adapter().with_context(|| format!("--init {} --foreign-adapter", dir.display()))?
        } else {
            (vla, varmap)
        };
        let own = features::Layout::of(&vla);
        match args.features.filter(|&l| l != own) {
            None => {
                let train_only = trained_parts(&args.train_only, &vla)?;
                Trainer::new(vla, varmap, TrainConfig { train_only, ..tcfg }).context("--train-only, --mix, --collab-mix")?
            }
            Some(wider) if wider.extends(own) => {
                eprintln!(
                    "widening its features from {} to {} ({} to {} floats per observation token, {} to {} in the state token)",
                    own.name,
                    wider.name,
                    own.obs_dim(),
                    wider.obs_dim(),
                    own.state_dim(),
                    wider.state_dim()
                );
                let (vla, varmap) = vla.widen(wider.name, wider.obs_dim(), wider.state_dim()).with_context(|| format!("--init {} --features {}", dir.display(), wider.name))?;
                let train_only = trained_parts(&args.train_only, &vla)?;
                Trainer::new(vla, varmap, TrainConfig { train_only, ..tcfg }).context("--train-only, --mix, --collab-mix")?
            }
            Some(other) => bail!("--features {}: the model in {} reads {}, and {} does not extend it (only appended fields can be learnt on top of a trained model)", other.name, dir.display(), own.name, other.name),
        }
    } else {
        let new_layout = args.features.unwrap_or(features::Layout::TRAIN);
        let mut lm = ModelConfig::llama(0, args.hidden, args.mlp, args.layers, args.heads, args.kv_heads);
        lm.max_position_embeddings = 512;
        let vc = VlaConfig {
            format: VlaConfig::FORMAT,
            features: new_layout.name.into(),
            obs_dim: new_layout.obs_dim(),
            state_dim: new_layout.state_dim(),
            route_dim: features::ROUTE_DIM,
            vocab: vocab.words().to_vec(),
            latent_adapter: false,
            foreign_adapter: false,
        };
        let (vla, varmap) = Vla::new_trainable(lm, vc, args.seed).context("model configuration")?;
        let train_only = trained_parts(&args.train_only, &vla)?;
        Trainer::new(vla, varmap, TrainConfig { train_only, ..tcfg }).context("--train-only, --mix, --collab-mix")?
    };
    Ok(trainer)
}

/// What the expert's rollouts gave: training and validation samples, the problems met, the
/// collection's configuration and time.
struct Collected {
    train: Vec<Sample>,
    val: Vec<Sample>,
    skipped: Vec<String>,
    cfg: CollectConfig,
    collect_s: f64,
}

/// The training data as it grows (DAgger rounds add to it) and the problems met.
struct Data {
    train: Vec<Sample>,
    skipped: Vec<String>,
}

/// Rolls the expert out on the training and validation routes and reports what the samples hold.
fn collect_samples(args: &TrainArgs, trainer: &Trainer, map: &Arc<Map>, vocab: &Vocab, routes: &[RouteEntry], val_routes: &[RouteEntry], collab: bool) -> Result<Collected> {
    // The samples' frames are in the layout of the model they train.
    let layout = features::Layout::of(&trainer.vla);
    let cfg = CollectConfig {
        seeds: (1000..1000 + args.seeds).collect(),
        every: args.every.max(1),
        noise_share: args.noise,
        stall_share: args.stall_share,
        dagger_comm: args.dagger_comm.clone(),
        rig: RigSpec::front(),
        vehicles: 2,
        density: laco_sim::world::Density { vehicles: args.traffic, pedestrians: args.traffic, cyclists: args.traffic, ..Default::default() },
        max_ticks: args.max_ticks,
        collab,
        layout,
    };
    let jobs = jobs(args);
    let t0 = Instant::now();
    let episodes = (routes.len() + val_routes.len()) as u64 * args.seeds;
    let progress = Progress::new(episodes, "episodes recorded");
    let (train, mut skipped) = dataset::collect(map.clone(), routes, &cfg, vocab, None, jobs, &|d, _| progress.set(d as u64, episodes));
    let offset = routes.len() as u64 * args.seeds;
    let (val, skipped_val) = dataset::collect(map.clone(), val_routes, &CollectConfig { noise_share: 0.0, stall_share: 0.0, ..cfg.clone() }, vocab, None, jobs, &|d, _| progress.set(offset + d as u64, episodes));
    progress.finish();
    skipped.extend(skipped_val);
    let collect_s = t0.elapsed().as_secs_f64();
    for s in &skipped {
        tracing::warn!("skipped {s}");
    }
    eprintln!("collected {} training samples ({} routes) and {} validation samples ({} routes) in {collect_s:.0} s", train.len(), routes.len(), val.len(), val_routes.len());
    if train.is_empty() {
        bail!("the expert rollouts gave no samples");
    }
    let lane_changes = |d: &[Sample]| d.iter().filter(|s| s.motion.shift_m.abs() > SHIFT_SAMPLE_M).count();
    eprintln!("{} training samples change lanes (|shift| > {SHIFT_SAMPLE_M} m; drawn {}x as often in driving batches)", lane_changes(&train), args.shift_repeat);
    let labels = trainer.config.labels();
    let cautious = train.iter().filter(|s| s.cautious_for(Task::Drive, labels)).count();
    eprintln!("{cautious} training samples slow down for caution under the driving labels (drawn {}x as often in driving batches)", trainer.config.caution_repeat);

    if collab {
        let count = |t: Task| train.iter().filter(|s| t.accepts(s)).count();
        eprintln!(
            "collaboration samples: {} with the collaborators' detections in the object tokens, {} with a collaborator's view; collaboration changes the decision in {} (drawn {}x as often)",
            count(Task::DriveShared),
            count(Task::DriveWithPayload),
            train.iter().filter(|s| s.collaboration_matters()).count(),
            args.collab_repeat
        );
    }
    let parameters = trainer.vla.parameter_count();
    let trained = trainer.trained_elements()?;
    if trained == parameters {
        eprintln!("training {parameters} parameters for {} steps of {} samples", trainer.config.steps, trainer.config.batch);
    } else {
        eprintln!("training {trained} of {parameters} parameters ({}) for {} steps of {} samples", trainer.config.train_only.join(", "), trainer.config.steps, trainer.config.batch);
    }
    Ok(Collected { train, val, skipped, cfg, collect_s })
}

/// The training steps, with DAgger rounds at their steps, and validation, checkpoint and
/// loss plot every `--checkpoint-every` steps and at the end.
#[allow(clippy::too_many_arguments)]
fn train_loop(
    args: &TrainArgs,
    trainer: &mut Trainer,
    data: &mut Data,
    val: &[Sample],
    cfg: &CollectConfig,
    map: &Arc<Map>,
    vocab: &Vocab,
    routes: &[RouteEntry],
    dagger_at: &[usize],
    ck: &std::path::Path,
    payloads: &laco_model::vla::PayloadFn,
    collab: bool,
) -> Result<(Vec<(usize, usize)>, TimeReport)> {
    let mut dagger_done = 0usize;
    let mut dagger_rounds: Vec<(usize, usize)> = Vec::new();
    let mut time = TimeReport { from_step: trainer.step, ..TimeReport::default() };
    let bar = Progress::new(trainer.config.steps as u64, "steps");
    while trainer.step < trainer.config.steps {
        if let Some(&at) = dagger_at.iter().filter(|&&a| a <= trainer.step).nth(dagger_done) {
            dagger_done += 1;
            let t_dagger = Instant::now();
            let policy = std::sync::Arc::new(trainer.vla.clone());
            let dcfg = CollectConfig { seeds: vec![2000 + dagger_done as u64], noise_share: 0.0, stall_share: 0.0, ..cfg.clone() };
            let n_ep = routes.len() as u64;
            let p = Progress::new(n_ep, "DAgger episodes");
            let (more, problems) = dataset::collect(map.clone(), routes, &dcfg, vocab, Some(&policy), jobs(args), &|d, _| p.set(d as u64, n_ep));
            p.finish();
            data.skipped.extend(problems);
            eprintln!("DAgger round {dagger_done} (step {at}): {} samples from the model's own drives", more.len());
            dagger_rounds.push((trainer.step, more.len()));
            data.train.extend(more);
            time.dagger_s.push(t_dagger.elapsed().as_secs_f64());
        }
        let t_step = Instant::now();
        let rec = trainer.train_step_with(&data.train, payloads)?;
        time.add_step(rec.task, t_step.elapsed().as_secs_f64());
        bar.set(trainer.step as u64, trainer.config.steps as u64);
        if trainer.step % 10 == 0 {
            let recent = &trainer.history[trainer.history.len().saturating_sub(30)..];
            let mean = |t: Task| {
                let v: Vec<f32> = recent.iter().filter(|h| h.task == t).map(|h| h.loss.total).collect();
                v.iter().sum::<f32>() / v.len().max(1) as f32
            };
            let collab = if collab { format!(" shared {:.3} payload {:.3}", mean(Task::DriveShared), mean(Task::DriveWithPayload)) } else { String::new() };
            bar.message(format!("drive {:.3} text {:.3}{collab} lr {:.1e}", mean(Task::Drive), mean(Task::Describe), rec.lr));
        }
        let last = trainer.step == trainer.config.steps;
        if trainer.step % args.checkpoint_every.max(1) == 0 || last {
            let t_val = Instant::now();
            let v = validate(&trainer.vla, val, trainer.step, trainer.config.labels(), payloads)?;
            tracing::info!(?v, "validation");
            trainer.validation.push(v);
            trainer.save_checkpoint(ck)?;
            loss_plot(&args.out.join("loss.png"), &trainer.history, &trainer.validation)?;
            time.validation_s += t_val.elapsed().as_secs_f64();
        }
    }
    bar.finish();
    time.finish(trainer.config.batch);
    Ok((dagger_rounds, time))
}

/// Draws a run's loss curves (per task, smoothed to about 150 points) and its validation
/// losses as dots into the PNG `path`: `laco train`'s `loss.png`, and `laco model
/// loss-plot` from a checkpoint.
pub(crate) fn loss_plot(path: &std::path::Path, history: &[laco_model::vla::StepRecord], vals: &[Validation]) -> Result<()> {
    let curve = |task: Task| -> Vec<(f64, f64)> {
        let pts: Vec<(f64, f64)> = history.iter().filter(|h| h.task == task).map(|h| (h.step as f64, h.loss.total as f64)).collect();
        plot::smooth(&pts, (pts.len() / 150).max(1))
    };
    let series = [
        plot::Series { label: "drive (train)", rgb: (31, 119, 180), points: curve(Task::Drive), dots: false, spread: Vec::new() },
        plot::Series { label: "describe (train)", rgb: (214, 39, 40), points: curve(Task::Describe), dots: false, spread: Vec::new() },
        plot::Series { label: "context drive (train)", rgb: (44, 160, 44), points: curve(Task::DriveWithContext), dots: false, spread: Vec::new() },
        plot::Series { label: "late fusion drive (train)", rgb: (148, 103, 189), points: curve(Task::DriveShared), dots: false, spread: Vec::new() },
        plot::Series { label: "payload drive (train)", rgb: (255, 127, 14), points: curve(Task::DriveWithPayload), dots: false, spread: Vec::new() },
        plot::Series { label: "drive (val)", rgb: (23, 60, 120), points: vals.iter().map(|v| (v.step as f64, v.drive as f64)).collect(), dots: true, spread: Vec::new() },
        plot::Series { label: "describe (val)", rgb: (140, 20, 20), points: vals.iter().map(|v| (v.step as f64, v.describe as f64)).collect(), dots: true, spread: Vec::new() },
        plot::Series { label: "context drive (val)", rgb: (20, 100, 20), points: vals.iter().map(|v| (v.step as f64, v.drive_with_context as f64)).collect(), dots: true, spread: Vec::new() },
        plot::Series { label: "late fusion drive (val)", rgb: (90, 60, 130), points: vals.iter().map(|v| (v.step as f64, v.drive_shared as f64)).collect(), dots: true, spread: Vec::new() },
        plot::Series { label: "payload drive (val)", rgb: (170, 80, 0), points: vals.iter().map(|v| (v.step as f64, v.drive_with_payload as f64)).collect(), dots: true, spread: Vec::new() },
    ];
    plot::loss_png(path, "laco train: loss", "training step", "loss (motion or description, per batch)", &series).map_err(anyhow::Error::msg)
}

/// `--train-only` with the preset `describe` expanded for `vla` (see [`TrainArgs::train_only`]).
fn trained_parts(names: &[String], vla: &Vla) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for name in names {
        if name != "describe" {
            out.push(name.clone());
            continue;
        }
        out.push("lm_head".into());
        let layout = features::Layout::of(vla);
        let slots = layout.describe_only_floats();
        if !slots.is_empty() {
            out.push(format!("vla.obs_proj.fc1.weight[cols={}..{}]", slots.start, slots.end));
        }
        use laco_sim::observation::Command;
        let driving: Vec<&str> = [Command::Follow, Command::Left, Command::Straight, Command::Right].into_iter().flat_map(|c| text::instruction(c).split_whitespace()).collect();
        let mut rows: Vec<u32> = vla.vocab().words().iter().filter(|w| !driving.contains(&w.as_str())).filter_map(|w| vla.vocab().id(w)).collect();
        rows.push(laco_model::vla::special::DESC);
        rows.sort_unstable();
        rows.dedup();
        if rows.is_empty() {
            bail!("--train-only describe: every word of {} is read by driving", vla.config().features);
        }
        // Consecutive ids as half-open ranges.
        let mut spans: Vec<String> = Vec::new();
        let mut start = 0;
        for i in 1..=rows.len() {
            if i == rows.len() || rows[i] != rows[i - 1] + 1 {
                spans.push(if i - start == 1 { rows[start].to_string() } else { format!("{}..{}", rows[start], rows[i - 1] + 1) });
                start = i;
            }
        }
        out.push(format!("model.embed_tokens.weight[rows={}]", spans.join("+")));
    }
    Ok(out)
}

fn parse_dagger_comm(name: &str) -> Result<laco_proto::CommMode, String> {
    let mode: laco_proto::CommMode = name.parse().map_err(|e: laco_proto::ProtoError| e.to_string())?;
    if !dataset::DAGGER_COMM.contains(&mode) {
        let known: Vec<String> = dataset::DAGGER_COMM.iter().map(|m| m.to_string()).collect();
        return Err(format!("the model drives DAgger rounds in {} only, not {mode}", known.join(" or ")));
    }
    Ok(mode)
}

fn parse_layout(name: &str) -> Result<features::Layout, String> {
    features::Layout::named(name).ok_or_else(|| {
        let known: Vec<&str> = features::Layout::ALL.iter().map(|l| l.name).collect();
        format!("unknown feature layout `{name}` (known: {})", known.join(", "))
    })
}

#[cfg(test)]
mod tests {
    use clap::{CommandFactory, Parser};

    #[derive(Parser)]
    struct Line {
        #[command(flatten)]
        args: super::TrainArgs,
    }

    #[test]
    fn payloads_draw_their_latent_steps_and_keep_the_depth_one_m_gives() {
        use laco_model::vla::{CollabView, Frame, Sample};
        let mut drawn = std::collections::BTreeSet::new();
        for k in 0..64 {
            let s = Sample { frame: Frame { state: vec![k as f32, 1.0], ..Frame::default() }, ..Sample::default() };
            let view = CollabView { frame: Frame { state: vec![2.0 * k as f32], ..Frame::default() }, ..CollabView::default() };
            let one = super::payload_options(&s, &view, &[1, 2, 3, 6], &[10], 6);
            assert_eq!(one.latent_steps, laco_proto::CommOptions::default().latent_steps, "one m: the payloads of earlier runs");
            let several = super::payload_options(&s, &view, &[1, 2, 3, 6], &[5, 10, 20], 6);
            assert_eq!(several.sskd_depth, one.sskd_depth, "the depth a sample gets does not depend on the list of m");
            drawn.insert(several.latent_steps);
        }
        assert_eq!(drawn, [5, 10, 20].into_iter().collect(), "every m is drawn");
        let e = Line::try_parse_from(["train", "--out", "x", "--collab-latent-steps", "0,10"]).map(|l| super::check_args(&l.args).map_err(|e| e.to_string()));
        assert!(matches!(&e, Ok(Err(m)) if m.contains("--collab-latent-steps")), "{e:?}");
    }

    #[test]
    fn comma_list_defaults_read_in_help_as_they_parse() {
        // clap prints a list default given as values space-separated ("1000 2000"), which
        // the parser refuses; given as one comma-separated string, it prints what parses.
        let a = Line::try_parse_from(["train", "--out", "x"]).unwrap().args;
        assert_eq!(a.mix, laco_model::vla::TrainConfig::default().mix.to_vec());
        assert_eq!((a.dagger_at, a.collab_mix, a.collab_depths), (vec![1000, 2000], vec![0.0, 0.0], vec![1, 2, 3, 6]));
        let help = Line::command().render_long_help().to_string();
        for d in ["[default: 0.45,0.35,0.2]", "[default: 1000,2000]", "[default: 0,0]", "[default: 1,2,3,6]"] {
            assert!(help.contains(d), "{d} not in the help");
        }
        let again = Line::try_parse_from(["train", "--out", "x", "--dagger-at", "1000,2000", "--mix", "0.45,0.35,0.2"]).unwrap().args;
        assert_eq!((again.dagger_at, again.mix), (vec![1000, 2000], laco_model::vla::TrainConfig::default().mix.to_vec()));
    }
}
