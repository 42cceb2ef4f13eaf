//! The driving VLA: the Llama-family backbone ([`Model`]) with an observation encoder in
//! front and a motion head behind, plus a word-level vocabulary for scene descriptions.
//!
//! # Input sequence
//! ```text
//! <bos> <obs> o_1 … o_N <state> s <route> r_1 … r_M <inst> words…      (the ego prefix)
//!       [<vis> <agent> k v_1 … v_n]* [<ctx> words…] <act>   (driving: the motion head reads <act>'s final hidden state)
//!                                                    <desc> words… <eos>   (description: decoded by the LM head)
//! ```
//! The **ego prefix** depends only on the ego's own observation and instruction; what
//! collaboration adds (visual blocks, text context) and the tail come after it, so an
//! agent prefills the prefix once per tick ([`Vla::prefill_prefix`]) and runs only the
//! suffix per decision or description ("latent prefilling": the observation tokens are
//! never recomputed after fusion).
//! `o_i`, `s`, `r_j` are projections of float features ([`Frame`]) by small MLPs (the
//! "projector" of a VLM); `<vis>` blocks are another vehicle's already projected
//! observation tokens (visual baseline); `<ctx>` carries text from other vehicles
//! (language baseline). Everything else is an ordinary token through `W_in`.
//!
//! What the float features mean is the producer's business (`laco-agent` computes them
//! from the simulator's observation, in the world frame, see its `features` module); the
//! config records the layout's name and widths, and a frame of other widths is refused.
//!
//! # Output
//! [`Motion`]: desired speed, where to stop (if anywhere) and behind what speed, a lateral
//! shift of the pursuit point and the acceleration, all from one MLP on `<act>`'s hidden
//! state; a controller turns it into pedals and steering.
//!
//! # Files
//! One Hugging Face folder: `config.json` holds the backbone's usual fields plus a
//! `laco_vla` object ([`VlaConfig`]); `model.safetensors` holds the backbone's tensors under
//! the standard names plus `vla.*` for the encoder and head. [`Model::load`] reads the same
//! folder as a plain language model (extra tensors and keys are ignored).

mod train;
mod vocab;

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::cache::{ForeignKv, KvCache};
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::io::{read_named_tensors, weights_from_bytes};
use crate::model::{Exec, ForwardOptions, ForwardOutput, InitKind, Model, TensorSpec, tensor_specs};

pub use train::{AdamW, Batch, CollabView, Labels, LossParts, PayloadFn, SHIFT_SAMPLE_M, Sample, StepRecord, Task, TrainConfig, TrainPayload, TrainedPart, Trainer, TrainingHistory, ValidationRecord};
pub use vocab::{SPECIALS, Vocab, special};

/// Width of the motion head's output (see [`Motion`]).
pub const MOTION_OUT: usize = 6;

/// What the VLA adds to a backbone config (`config.json` → `laco_vla`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlaConfig {
    /// Format version of this object.
    pub format: u32,
    /// Name of the feature layout the encoder was trained on (e.g. `laco-world-v1`).
    pub features: String,
    /// Floats per observation token, state token and route token.
    pub obs_dim: usize,
    pub state_dim: usize,
    pub route_dim: usize,
    /// The non-special words of the vocabulary, in id order after [`SPECIALS`].
    pub vocab: Vec<String>,
    /// Whether the model holds `vla.latent_adapter` (`[d, d]`), a learnt map after ILD's
    /// closed-form realignment `W_a` that only latent steps use (see
    /// [`Vla::latent_adapter`]); absent from the file when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub latent_adapter: bool,
    /// Whether the model holds `vla.foreign_adapter` (`[layers, 2, kv_heads, head_dim,
    /// head_dim]`), learnt maps a receiver applies to a LACO payload's keys and values
    /// before it attends to them (see [`Vla::adapt_foreign`]); absent when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub foreign_adapter: bool,
}

impl VlaConfig {
    /// 2: the stop distance is regressed as sqrt(stop_m / 40 m) (1 regressed it linearly).
    pub const FORMAT: u32 = 2;

    fn check(&self, path: &Path, lm: &ModelConfig) -> Result<()> {
        let bad = |field: &str, reason: String| ModelError::Config {
            path: path.to_path_buf(),
            field: format!("laco_vla.{field}"),
            reason,
        };
        if self.format != Self::FORMAT {
            return Err(bad("format", format!("version {} is not supported (this build reads {})", self.format, Self::FORMAT)));
        }
        for (f, v) in [("obs_dim", self.obs_dim), ("state_dim", self.state_dim), ("route_dim", self.route_dim)] {
            if v == 0 || v > 65_536 {
                return Err(bad(f, format!("{v} is not a usable width (1 to 65536)")));
            }
        }
        let vocab = Vocab::new(&self.vocab).map_err(|e| bad("vocab", e.to_string()))?;
        if vocab.len() != lm.vocab_size {
            return Err(bad(
                "vocab",
                format!("{} specials + {} words = {} tokens, but vocab_size is {}", SPECIALS.len(), vocab.words().len(), vocab.len(), lm.vocab_size),
            ));
        }
        Ok(())
    }
}

/// One observation as float features: `n_obs` tokens of `obs_dim`, one state token, `n_route`
/// route tokens, row-major.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub obs: Vec<f32>,
    pub n_obs: usize,
    pub state: Vec<f32>,
    pub route: Vec<f32>,
    pub n_route: usize,
}

/// The decided motion (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Motion {
    /// Desired free speed, m/s.
    pub v_des: f32,
    /// Where the front must come to rest, metres ahead; `None`: nothing to stop for.
    pub stop_m: Option<f32>,
    /// Speed of what is followed, m/s (meaningful with `stop_m`).
    pub lead_mps: f32,
    /// Lateral shift of the pursuit point, left positive, m.
    pub shift_m: f32,
    /// Acceleration, m/s².
    pub acc: f32,
}

/// Scales of the motion head's outputs: `[v_des, stop logit, stop_m, lead, shift, acc]`.
const SCALE: [f32; MOTION_OUT] = [10.0, 1.0, 40.0, 10.0, 3.5, 4.0];
/// Beyond this a stop is no constraint (the label reads `None`).
pub const STOP_HORIZON_M: f32 = 40.0;

impl Motion {
    /// The head's raw outputs → motion.
    pub fn from_raw(raw: &[f32]) -> Motion {
        let g = |i: usize| raw.get(i).copied().unwrap_or(0.0) * SCALE[i];
        let stop = raw.get(1).copied().unwrap_or(-10.0) > 0.0;
        // The stop distance is regressed as sqrt(stop_m / 40 m), so a metre matters more
        // near the line than far from it.
        let stop_root = raw.get(2).copied().unwrap_or(0.0).clamp(0.0, 1.0);
        Motion {
            v_des: g(0).max(0.0),
            stop_m: stop.then(|| (stop_root * stop_root * SCALE[2]).clamp(0.0, STOP_HORIZON_M)),
            lead_mps: g(3).max(0.0),
            shift_m: g(4),
            acc: g(5),
        }
    }

    /// Regression targets `[v_des, stop flag (0/1), sqrt(stop_m / 40), lead, shift, acc]`,
    /// normalised.
    pub fn targets(&self) -> [f32; MOTION_OUT] {
        let stop = self.stop_m.filter(|&m| m < STOP_HORIZON_M);
        [
            self.v_des / SCALE[0],
            if stop.is_some() { 1.0 } else { 0.0 },
            (stop.unwrap_or(STOP_HORIZON_M).max(0.0) / SCALE[2]).sqrt(),
            if stop.is_some() { self.lead_mps / SCALE[3] } else { 0.0 },
            self.shift_m / SCALE[4],
            self.acc / SCALE[5],
        ]
    }
}

/// Another vehicle's projected observation tokens, for the visual baseline.
#[derive(Clone, Debug)]
pub struct VisualTokens {
    /// The word naming the sender (e.g. its index as a number word).
    pub agent_word: u32,
    /// `[n, hidden_size]`.
    pub tokens: Tensor,
}

/// What goes into one decision or description.
#[derive(Clone, Copy, Debug)]
pub struct Prompt<'a> {
    pub frame: &'a Frame,
    pub instruction: &'a [u32],
    /// Text from other vehicles (already tagged by the caller), placed after `<ctx>`; empty: none.
    pub context: &'a [u32],
    pub visual: &'a [VisualTokens],
}

/// Where each part of a prompt sits in the sequence.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PromptLayout {
    pub obs: Range<usize>,
    pub state: usize,
    pub route: Range<usize>,
    /// Each received visual block's tokens.
    pub visual: Vec<Range<usize>>,
    pub instruction: Range<usize>,
    /// Length of the ego prefix (everything up to and including the instruction).
    pub prefix: usize,
    pub context: Range<usize>,
    /// `<act>` or `<desc>`: the last position.
    pub tail: usize,
    pub len: usize,
}

/// The ego prefix of one tick, prefilled ([`Vla::prefill_prefix`]).
#[derive(Clone, Debug)]
pub struct PrefilledPrefix {
    /// The prefix's KV cache (`layout.prefix` tokens).
    pub cache: KvCache,
    /// The projected observation tokens `[n_obs, d]` (the visual baseline's payload).
    pub obs_tokens: Tensor,
    /// Where each part sits (`tail`/`len` unset).
    pub layout: PromptLayout,
    /// The final hidden state (after the final norm) of the prefix's last token, `[1, d]`:
    /// the paper's `h^(0)`, where ILD's latent steps start.
    pub last_hidden: Tensor,
}

/// Embedding pieces in order, with the running length.
#[derive(Default)]
struct Seq {
    parts: Vec<Tensor>,
    len: usize,
}

impl Seq {
    fn push(&mut self, t: Tensor) -> Range<usize> {
        let n = t.dims()[0];
        self.parts.push(t);
        self.len += n;
        self.len - n..self.len
    }
}

/// Linear → SiLU → Linear.
#[derive(Clone, Debug)]
struct Mlp {
    w1: Tensor,
    b1: Tensor,
    w2: Tensor,
    b2: Tensor,
}

impl Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = x.matmul(&self.w1.t()?)?.broadcast_add(&self.b1)?.silu()?;
        Ok(h.matmul(&self.w2.t()?)?.broadcast_add(&self.b2)?)
    }
}

/// The parameters of the encoder and head, `(name, shape, init)`.
fn vla_specs(vc: &VlaConfig, lm: &ModelConfig) -> Vec<(String, Vec<usize>, InitKind, f64)> {
    let d = lm.hidden_size;
    let mut out = Vec::new();
    let mut mlp = |name: &str, inp: usize, outp: usize, last_std: f64| {
        out.push((format!("vla.{name}.fc1.weight"), vec![d, inp], InitKind::Normal, 1.0 / (inp as f64).sqrt()));
        out.push((format!("vla.{name}.fc1.bias"), vec![d], InitKind::Zero, 0.0));
        out.push((format!("vla.{name}.fc2.weight"), vec![outp, d], InitKind::Normal, last_std));
        out.push((format!("vla.{name}.fc2.bias"), vec![outp], InitKind::Zero, 0.0));
    };
    mlp("obs_proj", vc.obs_dim, d, 0.02);
    mlp("state_proj", vc.state_dim, d, 0.02);
    mlp("route_proj", vc.route_dim, d, 0.02);
    mlp("motion_head", d, MOTION_OUT, 0.02);
    if vc.latent_adapter {
        out.push((LATENT_ADAPTER.to_string(), vec![d, d], InitKind::Identity, 0.0));
    }
    if vc.foreign_adapter {
        out.push((FOREIGN_ADAPTER.to_string(), foreign_adapter_shape(lm), InitKind::Identity, 0.0));
    }
    out
}

/// The name of the foreign adapter's parameter (see [`Vla::adapt_foreign`]).
pub const FOREIGN_ADAPTER: &str = "vla.foreign_adapter";

fn foreign_adapter_shape(lm: &ModelConfig) -> Vec<usize> {
    vec![lm.num_hidden_layers, 2, lm.num_key_value_heads, lm.head_dim, lm.head_dim]
}

/// Identity matrices over the last two axes of `shape` (square there).
fn identity(shape: &[usize]) -> Result<Tensor> {
    let n = *shape.last().unwrap_or(&0);
    let count: usize = shape[..shape.len().saturating_sub(2)].iter().product();
    let eye = Tensor::eye(n, DType::F32, &Device::Cpu)?;
    Ok(eye.unsqueeze(0)?.repeat((count, 1, 1))?.reshape(shape)?)
}

/// The name of the latent adapter's parameter (see [`Vla::latent_adapter`]).
pub const LATENT_ADAPTER: &str = "vla.latent_adapter";

/// The driving VLA (see the module docs).
#[derive(Clone, Debug)]
pub struct Vla {
    pub lm: Model,
    cfg: VlaConfig,
    vocab: Vocab,
    obs_proj: Mlp,
    state_proj: Mlp,
    route_proj: Mlp,
    head: Mlp,
    latent_adapter: Option<Tensor>,
    foreign_adapter: Option<Tensor>,
    /// The `vla.*` parameters under their names, for saving.
    params: Vec<(String, Tensor)>,
}

const CONFIG: &str = "config.json";
const WEIGHTS: &str = "model.safetensors";

impl Vla {
    fn build(lm: Model, cfg: VlaConfig, tensors: &HashMap<String, Tensor>) -> Result<Vla> {
        let vocab = Vocab::new(&cfg.vocab)?;
        let mut params = Vec::new();
        for (name, shape, _, _) in vla_specs(&cfg, lm.config()) {
            let t = tensors.get(&name).ok_or_else(|| ModelError::MissingTensor { path: PathBuf::from("<vla>"), name: name.clone() })?;
            if t.dims() != shape.as_slice() {
                return Err(ModelError::ShapeMismatch { path: PathBuf::from("<vla>"), name, expected: shape, found: t.dims().to_vec() });
            }
            params.push((name, t.clone()));
        }
        let get = |n: &str| -> Result<Tensor> {
            params.iter().find(|(k, _)| k == n).map(|(_, t)| t.clone()).ok_or_else(|| ModelError::MissingTensor { path: PathBuf::from("<vla>"), name: n.to_string() })
        };
        let mlp = |n: &str| -> Result<Mlp> {
            Ok(Mlp {
                w1: get(&format!("vla.{n}.fc1.weight"))?,
                b1: get(&format!("vla.{n}.fc1.bias"))?,
                w2: get(&format!("vla.{n}.fc2.weight"))?,
                b2: get(&format!("vla.{n}.fc2.bias"))?,
            })
        };
        Ok(Vla {
            obs_proj: mlp("obs_proj")?,
            state_proj: mlp("state_proj")?,
            route_proj: mlp("route_proj")?,
            head: mlp("motion_head")?,
            latent_adapter: if cfg.latent_adapter { Some(get(LATENT_ADAPTER)?) } else { None },
            foreign_adapter: if cfg.foreign_adapter { Some(get(FOREIGN_ADAPTER)?) } else { None },
            lm,
            cfg,
            vocab,
            params,
        })
    }

    /// A freshly initialised, trainable VLA (f32): the backbone from `lm_cfg` (its
    /// `vocab_size` is set from the vocabulary) and the encoder/head, all seeded by `seed`.
    pub fn new_trainable(mut lm_cfg: ModelConfig, cfg: VlaConfig, seed: u64) -> Result<(Vla, VarMap)> {
        let vocab = Vocab::new(&cfg.vocab)?;
        lm_cfg.vocab_size = vocab.len();
        lm_cfg.bos_token_id = Some(special::BOS);
        lm_cfg.eos_token_ids = vec![special::EOS];
        cfg.check(Path::new("<new>"), &lm_cfg)?;
        let (lm, varmap) = Model::new_trainable(lm_cfg, seed)?;
        let mut rng = crate::model::SplitMix64(seed ^ 0x5A5A_1234_9876_ABCD);
        let mut tensors = HashMap::new();
        {
            let mut data = varmap.data().lock().map_err(|_| ModelError::Input("VarMap lock poisoned".into()))?;
            for (name, shape, init, std) in vla_specs(&cfg, lm.config()) {
                let n: usize = shape.iter().product();
                let t = match init {
                    InitKind::Normal => Tensor::from_vec((0..n).map(|_| (rng.normal() * std) as f32).collect::<Vec<f32>>(), shape.as_slice(), &Device::Cpu)?,
                    InitKind::One => Tensor::ones(shape.as_slice(), DType::F32, &Device::Cpu)?,
                    InitKind::Zero => Tensor::zeros(shape.as_slice(), DType::F32, &Device::Cpu)?,
                    InitKind::Identity => identity(&shape)?,
                };
                let var = candle_core::Var::from_tensor(&t)?;
                tensors.insert(name.clone(), var.as_tensor().clone());
                data.insert(name, var);
            }
        }
        Ok((Vla::build(lm, cfg, &tensors)?, varmap))
    }

    /// Loads a VLA folder (f32).
    pub fn load(dir: impl AsRef<Path>) -> Result<Vla> {
        let dir = dir.as_ref();
        let cfg_path = dir.join(CONFIG);
        let text = std::fs::read_to_string(&cfg_path).map_err(|error| ModelError::Io { path: cfg_path.clone(), error })?;
        let (lm_cfg, vc) = parse_config(&text, &cfg_path)?;
        let specs = all_specs(&lm_cfg, &vc);
        let tensors = read_named_tensors(dir, specs.into_iter(), DType::F32)?;
        Self::from_parts(lm_cfg, vc, tensors)
    }

    /// A VLA from the bytes of its two files (the model compiled into the binary).
    pub fn from_bytes(config_json: &str, safetensors: &[u8], origin: &str) -> Result<Vla> {
        let cfg_path = PathBuf::from(format!("{origin}/{CONFIG}"));
        let (lm_cfg, vc) = parse_config(config_json, &cfg_path)?;
        let specs = all_specs(&lm_cfg, &vc);
        let tensors = weights_from_bytes(PathBuf::from(format!("{origin}/{WEIGHTS}")), safetensors.to_vec(), specs.into_iter(), DType::F32)?;
        Self::from_parts(lm_cfg, vc, tensors)
    }

    /// Loads a VLA folder as trainable variables (to resume or fine-tune).
    pub fn load_trainable(dir: impl AsRef<Path>) -> Result<(Vla, VarMap)> {
        let vla = Self::load(dir)?;
        Self::trainable(vla.lm.config().clone(), vla.cfg.clone(), vla.named_parameters())
    }

    /// A trainable copy of this model that reads `obs_dim` floats per observation token and
    /// `state_dim` in the state token, in the feature layout `features`: the layout this
    /// model reads with fields appended to those tokens. The input weights of the appended
    /// fields start at 0, so until training moves them the copy decides exactly as this
    /// model does on the fields they share.
    pub fn widen(&self, features: &str, obs_dim: usize, state_dim: usize) -> Result<(Vla, VarMap)> {
        let (old_obs, old_state) = (self.cfg.obs_dim, self.cfg.state_dim);
        if obs_dim < old_obs || state_dim < old_state || (obs_dim, state_dim) == (old_obs, old_state) {
            return Err(ModelError::Input(format!(
                "widening to {obs_dim} floats per observation token and {state_dim} in the state token: the model reads {old_obs} and {old_state}, and widening must add fields"
            )));
        }
        let cfg = VlaConfig { features: features.to_string(), obs_dim, state_dim, ..self.cfg.clone() };
        let mut params = self.named_parameters();
        for (name, t) in params.iter_mut() {
            let extra = match name.as_str() {
                "vla.obs_proj.fc1.weight" => obs_dim - old_obs,
                "vla.state_proj.fc1.weight" => state_dim - old_state,
                _ => 0,
            };
            if extra > 0 {
                let zeros = Tensor::zeros((t.dims()[0], extra), t.dtype(), t.device())?;
                *t = Tensor::cat(&[&*t, &zeros], 1).map_err(|e| ModelError::Input(format!("widening {name}: {e}")))?;
            }
        }
        Self::trainable(self.lm.config().clone(), cfg, params)
    }

    /// A trainable copy of this model with a latent adapter ([`Vla::latent_adapter`]) at
    /// the identity, so until training moves it the copy decides, and sends, exactly as
    /// this model does. Refused when the model already has one.
    pub fn with_latent_adapter(&self) -> Result<(Vla, VarMap)> {
        if self.cfg.latent_adapter {
            return Err(ModelError::Input("the model already has a latent adapter".into()));
        }
        let d = self.lm.config().hidden_size;
        self.with_identity_param(VlaConfig { latent_adapter: true, ..self.cfg.clone() }, LATENT_ADAPTER, &[d, d])
    }

    /// A trainable copy of this model with a foreign adapter ([`Vla::adapt_foreign`]) at
    /// the identity, so until training moves it the copy fuses exactly as this model does.
    /// Refused when the model already has one.
    pub fn with_foreign_adapter(&self) -> Result<(Vla, VarMap)> {
        if self.cfg.foreign_adapter {
            return Err(ModelError::Input("the model already has a foreign adapter".into()));
        }
        let shape = foreign_adapter_shape(self.lm.config());
        self.with_identity_param(VlaConfig { foreign_adapter: true, ..self.cfg.clone() }, FOREIGN_ADAPTER, &shape)
    }

    /// A trainable copy of this model under `cfg` with one more parameter, `name`, of
    /// identity matrices of `shape`.
    fn with_identity_param(&self, cfg: VlaConfig, name: &str, shape: &[usize]) -> Result<(Vla, VarMap)> {
        let mut params = self.named_parameters();
        params.push((name.to_string(), identity(shape)?));
        Self::trainable(self.lm.config().clone(), cfg, params)
    }

    /// A received payload's keys and values as this model reads them: with a foreign
    /// adapter, each fused layer's keys and values of each KV head go through that layer's
    /// learnt map (`K A_k`, `V A_v`) before the ego attends to them; without, unchanged.
    /// Only fused tokens pass through it, so ego-only driving never depends on it.
    pub fn adapt_foreign(&self, f: &crate::cache::ForeignKv) -> Result<crate::cache::ForeignKv> {
        let Some(a) = &self.foreign_adapter else { return Ok(f.clone()) };
        let mut per_layer = Vec::with_capacity(f.per_layer.len());
        for (l, kv) in f.per_layer.iter().enumerate() {
            per_layer.push(match kv {
                Some(kv) if !kv.is_empty() && l < a.dims()[0] => {
                    let m = a.get(l)?.to_dtype(kv.k.dtype())?;
                    Some(crate::cache::LayerKv::new(kv.k.matmul(&m.get(0)?)?, kv.v.matmul(&m.get(1)?)?)?)
                }
                other => other.clone(),
            });
        }
        Ok(crate::cache::ForeignKv { per_layer })
    }

    /// ILD's learnt map after the realignment `W_a`, `[d, d]` (`h W_a A`, then rescaled):
    /// only latent steps read it, so ego-only driving never depends on it. `None`: the
    /// model has none and ILD is the paper's training-free `W_a` alone.
    pub fn latent_adapter(&self) -> Option<&Tensor> {
        self.latent_adapter.as_ref()
    }

    /// A copy of this model whose parameters that `only` touches ([`TrainedPart`]) are
    /// fresh variables, the ones the returned map holds, and whose other parameters are
    /// constants, so a backward pass stops at them; with, for each variable trained only in
    /// some rows or columns, its mask (`u8`, 1 where it trains) for [`AdamW::masked`]. An
    /// entry that touches nothing, or a slice outside its matrix, is refused, naming it.
    pub fn trainable_only(&self, only: &[String]) -> Result<(Vla, VarMap, Vec<(String, Tensor)>)> {
        let params = self.named_parameters();
        let parts = only.iter().map(|o| TrainedPart::parse(o)).collect::<Result<Vec<_>>>()?;
        for (text, part) in only.iter().zip(&parts) {
            let Some((_, t)) = params.iter().find(|(k, _)| part.selects(k)) else {
                let mut groups: Vec<&str> = params.iter().map(|(k, _)| k.split('.').next().unwrap_or(k)).collect();
                groups.sort_unstable();
                groups.dedup();
                return Err(ModelError::Input(format!("train only `{text}`: the model has no parameter of that name or under it (its parameters start with {})", groups.join(", "))));
            };
            if let Some((axis, idx)) = &part.slice {
                let what = if *axis == 0 { "rows" } else { "columns" };
                match (t.dims().get(*axis), idx.last()) {
                    (Some(&n), Some(&last)) if t.rank() == 2 && last < n => {}
                    _ => return Err(ModelError::Input(format!("train only `{text}`: {} {what} of a parameter of shape {:?} hold no index {}", part.name, t.dims(), idx.last().copied().unwrap_or(0)))),
                }
            }
        }
        let mut masks = Vec::new();
        for (name, t) in &params {
            let touching: Vec<&TrainedPart> = parts.iter().filter(|p| p.selects(name)).collect();
            if !touching.is_empty() && touching.iter().all(|p| p.slice.is_some()) {
                let dims = t.dims().to_vec();
                let mut mask = vec![0u8; dims.iter().product()];
                for (axis, idx) in touching.iter().filter_map(|p| p.slice.as_ref()) {
                    for &i in idx {
                        if *axis == 0 {
                            mask[i * dims[1]..(i + 1) * dims[1]].fill(1);
                        } else {
                            (0..dims[0]).for_each(|r| mask[r * dims[1] + i] = 1);
                        }
                    }
                }
                masks.push((name.clone(), Tensor::from_vec(mask, dims.as_slice(), &Device::Cpu)?));
            }
        }
        let (vla, varmap) = Self::with_variables(self.lm.config().clone(), self.cfg.clone(), params, |name| parts.iter().any(|p| p.selects(name)))?;
        Ok((vla, varmap, masks))
    }

    /// A VLA whose parameters are fresh variables holding `params`' values.
    fn trainable(lm_cfg: ModelConfig, cfg: VlaConfig, params: Vec<(String, Tensor)>) -> Result<(Vla, VarMap)> {
        Self::with_variables(lm_cfg, cfg, params, |_| true)
    }

    /// A VLA holding `params`' values: those `trains` names as fresh variables (copies; the
    /// returned map holds them), the others as constants.
    fn with_variables(lm_cfg: ModelConfig, cfg: VlaConfig, params: Vec<(String, Tensor)>, trains: impl Fn(&str) -> bool) -> Result<(Vla, VarMap)> {
        let varmap = VarMap::new();
        let mut tensors = HashMap::new();
        {
            let mut data = varmap.data().lock().map_err(|_| ModelError::Input("VarMap lock poisoned".into()))?;
            for (name, t) in params {
                if trains(&name) {
                    // (A variable given to `Var::from_tensor` would be shared, not copied.)
                    let var = candle_core::Var::from_tensor(&t.detach())?;
                    tensors.insert(name.clone(), var.as_tensor().clone());
                    data.insert(name, var);
                } else {
                    tensors.insert(name, t.detach());
                }
            }
        }
        let vla = Self::from_parts(lm_cfg, cfg, tensors)?;
        Ok((vla, varmap))
    }

    fn from_parts(lm_cfg: ModelConfig, vc: VlaConfig, tensors: HashMap<String, Tensor>) -> Result<Vla> {
        let lm = Model::from_tensors(lm_cfg, &tensors, DType::F32)?;
        Vla::build(lm, vc, &tensors)
    }

    /// Every parameter (backbone under Hugging Face names, then `vla.*`).
    pub fn named_parameters(&self) -> Vec<(String, Tensor)> {
        self.lm.named_parameters().iter().cloned().chain(self.params.iter().cloned()).collect()
    }

    /// The model's identity: two CRC-32s (hex), one of its configuration (backbone and
    /// encoder, as [`Vla::save`] writes them) and one of every parameter's f32 values in
    /// name order. The same model gives the same fingerprint however it was loaded (folder,
    /// bytes, built-in); changing one weight or one config field changes it. Results that
    /// depend on the model record it, so they are not mixed across models.
    pub fn fingerprint(&self) -> Result<String> {
        let mut json = self.lm.config().to_hf_json();
        json["laco_vla"] = serde_json::to_value(&self.cfg).map_err(|e| ModelError::Input(format!("fingerprint of the config: {e}")))?;
        let cfg = crc32fast::hash(json.to_string().as_bytes());
        let mut params = self.named_parameters();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let mut h = crc32fast::Hasher::new();
        for (name, t) in &params {
            h.update(name.as_bytes());
            h.update(&(t.dims().len() as u32).to_le_bytes());
            for &d in t.dims() {
                h.update(&(d as u64).to_le_bytes());
            }
            let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            h.update(&bytes);
        }
        Ok(format!("{cfg:08x}{:08x}", h.finalize()))
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.named_parameters().iter().map(|(_, t)| t.elem_count()).sum()
    }

    /// Writes `dir/config.json` and `dir/model.safetensors` (creating `dir`).
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|error| ModelError::Io { path: dir.to_path_buf(), error })?;
        let cfg_path = dir.join(CONFIG);
        let mut json = self.lm.config().to_hf_json();
        json["laco_vla"] = serde_json::to_value(&self.cfg).map_err(|e| ModelError::Json { path: cfg_path.clone(), field: "laco_vla".into(), message: e.to_string() })?;
        let text = serde_json::to_string_pretty(&json).map_err(|e| ModelError::Json { path: cfg_path.clone(), field: ".".into(), message: e.to_string() })?;
        std::fs::write(&cfg_path, text + "\n").map_err(|error| ModelError::Io { path: cfg_path.clone(), error })?;
        crate::io::write_safetensors(&dir.join(WEIGHTS), &self.named_parameters())
    }

    pub fn config(&self) -> &VlaConfig {
        &self.cfg
    }

    pub fn vocab(&self) -> &Vocab {
        &self.vocab
    }

    pub fn hidden_size(&self) -> usize {
        self.lm.config().hidden_size
    }

    /// Checks a frame against the encoder's widths.
    pub fn check_frame(&self, f: &Frame) -> Result<()> {
        let c = &self.cfg;
        let bad = |what: &str, got: usize, want: usize| Err(ModelError::Input(format!("frame: {what} has {got} floats, expected {want}")));
        if f.n_obs == 0 || f.n_route == 0 {
            return Err(ModelError::Input(format!("frame: needs observation and route tokens (got {} and {})", f.n_obs, f.n_route)));
        }
        if f.obs.len() != f.n_obs * c.obs_dim {
            return bad("obs", f.obs.len(), f.n_obs * c.obs_dim);
        }
        if f.state.len() != c.state_dim {
            return bad("state", f.state.len(), c.state_dim);
        }
        if f.route.len() != f.n_route * c.route_dim {
            return bad("route", f.route.len(), f.n_route * c.route_dim);
        }
        if let Some(i) = f.obs.iter().chain(&f.state).chain(&f.route).position(|x| !x.is_finite()) {
            return Err(ModelError::Input(format!("frame: feature {i} is not finite")));
        }
        Ok(())
    }

    /// Projected observation tokens `[n_obs, d]` (what the visual baseline sends).
    pub fn encode_obs(&self, f: &Frame) -> Result<Tensor> {
        self.check_frame(f)?;
        let x = Tensor::from_vec(f.obs.clone(), (f.n_obs, self.cfg.obs_dim), self.lm.device())?;
        self.obs_proj.forward(&x)
    }

    /// The embedded prompt `[T, d]` ending in `tail` (`<act>` or `<desc>`), and its layout.
    pub fn embed_prompt(&self, p: &Prompt, tail: u32) -> Result<(Tensor, PromptLayout)> {
        let (obs, state, route) = self.project(p.frame)?;
        self.assemble(&obs, &state, &route, p, tail)
    }

    /// The frame's projected observation, state and route tokens.
    fn project(&self, f: &Frame) -> Result<(Tensor, Tensor, Tensor)> {
        self.check_frame(f)?;
        let dev = self.lm.device();
        let obs = self.obs_proj.forward(&Tensor::from_vec(f.obs.clone(), (f.n_obs, self.cfg.obs_dim), dev)?)?;
        let state = self.state_proj.forward(&Tensor::from_vec(f.state.clone(), (1, self.cfg.state_dim), dev)?)?;
        let route = self.route_proj.forward(&Tensor::from_vec(f.route.clone(), (f.n_route, self.cfg.route_dim), dev)?)?;
        Ok((obs, state, route))
    }

    /// Puts projected parts and prompt text in sequence order.
    pub(crate) fn assemble(&self, obs: &Tensor, state: &Tensor, route: &Tensor, p: &Prompt, tail: u32) -> Result<(Tensor, PromptLayout)> {
        let mut seq = Seq::default();
        let mut layout = self.assemble_prefix(&mut seq, obs, state, route, p.instruction)?;
        self.assemble_suffix(&mut seq, &mut layout, p, tail)?;
        Ok((Tensor::cat(&seq.parts, 0)?, layout))
    }

    /// The ego prefix: `<bos> <obs> obs… <state> s <route> route… <inst> instruction…`.
    fn assemble_prefix(&self, seq: &mut Seq, obs: &Tensor, state: &Tensor, route: &Tensor, instruction: &[u32]) -> Result<PromptLayout> {
        let tok = |ids: &[u32]| self.lm.embed_tokens(ids);
        let mut layout = PromptLayout::default();
        seq.push(tok(&[special::BOS, special::OBS])?);
        layout.obs = seq.push(obs.clone());
        seq.push(tok(&[special::STATE])?);
        layout.state = seq.push(state.clone()).start;
        seq.push(tok(&[special::ROUTE])?);
        layout.route = seq.push(route.clone());
        seq.push(tok(&[special::INST])?);
        layout.instruction = if instruction.is_empty() { seq.len..seq.len } else { seq.push(tok(instruction)?) };
        layout.prefix = seq.len;
        Ok(layout)
    }

    /// What follows the prefix: `[<vis> <agent> k tokens…]* [<ctx> context…] tail`.
    fn assemble_suffix(&self, seq: &mut Seq, layout: &mut PromptLayout, p: &Prompt, tail: u32) -> Result<()> {
        let d = self.hidden_size();
        let tok = |ids: &[u32]| self.lm.embed_tokens(ids);
        for v in p.visual {
            if v.tokens.rank() != 2 || v.tokens.dims()[1] != d || v.tokens.dims()[0] == 0 {
                return Err(ModelError::Input(format!("visual tokens must be [n > 0, {d}]; got {:?}", v.tokens.dims())));
            }
            seq.push(tok(&[special::VIS, special::AGENT, v.agent_word])?);
            layout.visual.push(seq.push(v.tokens.to_dtype(DType::F32)?));
        }
        layout.context = if p.context.is_empty() {
            seq.len..seq.len
        } else {
            seq.push(tok(&[special::CTX])?);
            seq.push(tok(p.context)?)
        };
        layout.tail = seq.push(tok(&[tail])?).start;
        layout.len = seq.len;
        Ok(())
    }

    /// Prefills the ego prefix of `frame` and `instruction` into a fresh cache: the part of
    /// every prompt of this tick that collaboration does not change.
    pub fn prefill_prefix(&self, frame: &Frame, instruction: &[u32]) -> Result<PrefilledPrefix> {
        let (obs, state, route) = self.project(frame)?;
        let mut seq = Seq::default();
        let layout = self.assemble_prefix(&mut seq, &obs, &state, &route, instruction)?;
        let mut cache = self.lm.new_cache();
        let opts = ForwardOptions { exec: Exec::Fused, ..Default::default() };
        let out = self.lm.forward_embeds(&Tensor::cat(&seq.parts, 0)?, &mut cache, &opts)?;
        let last_hidden = out.hidden.narrow(0, layout.prefix - 1, 1)?;
        Ok(PrefilledPrefix { cache, obs_tokens: obs, layout, last_hidden })
    }

    /// Runs the suffix of `p` (its visual blocks, context and `tail`) after a prefilled
    /// prefix: `cache` (the prefix's, extended in place by the suffix) and `prefix` (its
    /// layout). Returns the suffix's forward output and the full layout; the tail's hidden
    /// state is the output's last row. `p.frame` and `p.instruction` are not read again.
    pub fn run_suffix(&self, p: &Prompt, tail: u32, cache: &mut KvCache, prefix: &PromptLayout, opts: &ForwardOptions) -> Result<(ForwardOutput, PromptLayout)> {
        if cache.len() != prefix.prefix {
            return Err(ModelError::Input(format!("the cache holds {} tokens, the prefix {}", cache.len(), prefix.prefix)));
        }
        let mut seq = Seq { parts: Vec::new(), len: prefix.prefix };
        let mut layout = prefix.clone();
        layout.visual.clear();
        self.assemble_suffix(&mut seq, &mut layout, p, tail)?;
        let out = self.lm.forward_embeds(&Tensor::cat(&seq.parts, 0)?, cache, opts)?;
        Ok((out, layout))
    }

    /// The motion head on hidden states `[n, d]` → raw outputs `[n, MOTION_OUT]`.
    pub fn motion_raw(&self, hidden: &Tensor) -> Result<Tensor> {
        self.head.forward(hidden)
    }

    /// Prefills a decision prompt into `cache` (fused kernels unless `opts` says otherwise)
    /// and returns the forward output and layout; the decision is [`Vla::motion_at`] of
    /// the output's last row.
    pub fn prefill(&self, p: &Prompt, cache: &mut KvCache, opts: &ForwardOptions) -> Result<(ForwardOutput, PromptLayout)> {
        let (e, layout) = self.embed_prompt(p, special::ACT)?;
        let out = self.lm.forward_embeds(&e, cache, opts)?;
        Ok((out, layout))
    }

    /// The motion read from row `row` of final hidden states.
    pub fn motion_at(&self, hidden: &Tensor, row: usize) -> Result<Motion> {
        let h = hidden.narrow(0, row, 1)?;
        let raw = self.motion_raw(&h)?.squeeze(0)?.to_vec1::<f32>()?;
        Ok(Motion::from_raw(&raw))
    }

    /// One driving decision from a fresh cache (ego only, or with foreign KV).
    pub fn decide(&self, p: &Prompt, foreign: Option<&ForeignKv>) -> Result<Motion> {
        let mut cache = self.lm.new_cache();
        let opts = ForwardOptions { exec: Exec::Fused, foreign, ..Default::default() };
        let (out, layout) = self.prefill(p, &mut cache, &opts)?;
        self.motion_at(&out.hidden, layout.tail)
    }

    /// Describes the scene by greedy decoding after `<desc>` (at most `max_words`), as ids
    /// (without `<eos>`).
    pub fn describe_ids(&self, p: &Prompt, max_words: usize) -> Result<Vec<u32>> {
        let (e, layout) = self.embed_prompt(p, special::DESC)?;
        let mut cache = self.lm.new_cache();
        let opts = ForwardOptions { exec: Exec::Fused, ..Default::default() };
        let out = self.lm.forward_embeds(&e, &mut cache, &opts)?;
        self.decode_description(&out.hidden.narrow(0, layout.tail, 1)?, &mut cache, max_words)
    }

    /// [`Vla::describe_ids`] after a prefilled ego prefix (see [`Vla::prefill_prefix`]):
    /// `cache` is extended by `<desc>` and the generated words.
    pub fn describe_after_prefix(&self, cache: &mut KvCache, prefix: &PromptLayout, frame: &Frame, max_words: usize) -> Result<Vec<u32>> {
        let opts = ForwardOptions { exec: Exec::Fused, ..Default::default() };
        let p = Prompt { frame, instruction: &[], context: &[], visual: &[] };
        let (out, _) = self.run_suffix(&p, special::DESC, cache, prefix, &opts)?;
        let last = out.hidden.dims()[0] - 1;
        self.decode_description(&out.hidden.narrow(0, last, 1)?, cache, max_words)
    }

    /// Greedy words from the `<desc>` hidden state `[1, d]` on, continuing `cache`.
    fn decode_description(&self, desc_hidden: &Tensor, cache: &mut KvCache, max_words: usize) -> Result<Vec<u32>> {
        let opts = ForwardOptions { exec: Exec::Fused, ..Default::default() };
        let logits = self.lm.logits(desc_hidden)?.squeeze(0)?.to_vec1::<f32>()?;
        let first = argmax(&logits);
        if first == special::EOS || max_words == 0 {
            return Ok(Vec::new());
        }
        let mut ids = vec![first];
        if max_words > 1 {
            ids.extend(self.lm.generate_greedy_cached(cache, &[first], max_words - 1, Some(special::EOS), &opts)?);
        }
        if ids.last() == Some(&special::EOS) {
            ids.pop();
        }
        Ok(ids)
    }

    /// [`Vla::describe_ids`] as text.
    pub fn describe(&self, p: &Prompt, max_words: usize) -> Result<String> {
        Ok(self.vocab.decode(&self.describe_ids(p, max_words)?))
    }
}

/// The shipped driving model, compiled into the binary (`crates/laco-model/weights/`,
/// trained by `laco train`; see the README for the command).
pub fn builtin() -> Result<Vla> {
    #[cfg(laco_builtin_model)]
    {
        static MODEL: std::sync::OnceLock<std::result::Result<Vla, String>> = std::sync::OnceLock::new();
        MODEL
            .get_or_init(|| {
                Vla::from_bytes(include_str!("../../weights/config.json"), include_bytes!("../../weights/model.safetensors"), "<built-in model>")
                    .map_err(|e| e.to_string())
            })
            .clone()
            .map_err(ModelError::Input)
    }
    #[cfg(not(laco_builtin_model))]
    {
        Err(ModelError::Input("this build has no built-in driving model (crates/laco-model/weights/ was empty when it was compiled); give --model DIR".into()))
    }
}

/// Whether this build carries the shipped model.
pub const HAS_BUILTIN: bool = cfg!(laco_builtin_model);

/// The configuration and weights of the ego-only model compiled into the binary
/// (`crates/laco-model/weights/ego-only/`): a model trained ego-centrically only, which
/// never saw a collaborator's payload, for the experiments' training-free rows (write
/// them into a folder and load it as any `--model DIR`). `None` in a build without it.
pub fn ego_only_files() -> Option<(&'static str, &'static [u8])> {
    #[cfg(laco_ego_only_model)]
    {
        Some((include_str!("../../weights/ego-only/config.json"), include_bytes!("../../weights/ego-only/model.safetensors")))
    }
    #[cfg(not(laco_ego_only_model))]
    {
        None
    }
}

fn argmax(v: &[f32]) -> u32 {
    let mut best = (0usize, f32::NEG_INFINITY);
    for (i, &x) in v.iter().enumerate() {
        if x > best.1 {
            best = (i, x);
        }
    }
    best.0 as u32
}

fn parse_config(text: &str, path: &Path) -> Result<(ModelConfig, VlaConfig)> {
    let lm = ModelConfig::from_json_str(text, path)?;
    let doc: serde_json::Value = serde_json::from_str(text).map_err(|e| ModelError::Json { path: path.to_path_buf(), field: ".".into(), message: e.to_string() })?;
    let Some(raw) = doc.get("laco_vla") else {
        return Err(ModelError::Config {
            path: path.to_path_buf(),
            field: "laco_vla".into(),
            reason: "missing: this is a plain language model, not a LACO driving model".into(),
        });
    };
    let vc: VlaConfig = serde_path_to_error::deserialize(raw.clone()).map_err(|e| ModelError::Json {
        path: path.to_path_buf(),
        field: format!("laco_vla.{}", e.path()),
        message: e.inner().to_string(),
    })?;
    vc.check(path, &lm)?;
    Ok((lm, vc))
}

fn all_specs(lm: &ModelConfig, vc: &VlaConfig) -> Vec<TensorSpec> {
    tensor_specs(lm)
        .chain(vla_specs(vc, lm).into_iter().map(|(name, shape, init, _)| TensorSpec { name, shape, init }))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motion_targets_and_raw_agree() {
        let m = Motion { v_des: 7.0, stop_m: Some(12.0), lead_mps: 2.0, shift_m: -1.0, acc: -2.0 };
        let t = m.targets();
        let mut raw = t;
        raw[1] = 3.0; // a confident "stop" logit
        let back = Motion::from_raw(&raw);
        assert!((back.v_des - 7.0).abs() < 1e-5 && (back.stop_m.unwrap() - 12.0).abs() < 1e-4);
        assert!((back.shift_m + 1.0).abs() < 1e-5 && (back.acc + 2.0).abs() < 1e-5);
        let free = Motion { stop_m: Some(55.0), ..m }.targets();
        assert_eq!(free[1], 0.0, "a stop beyond the horizon is no stop");
    }

    #[test]
    fn a_widened_model_decides_as_before_whatever_the_new_fields_hold() {
        let vla = builtin().unwrap();
        let c = vla.config().clone();
        let (wide, varmap) = vla.widen("wider", c.obs_dim + 3, c.state_dim + 2).unwrap();
        assert_eq!((wide.config().features.as_str(), wide.config().obs_dim, wide.config().state_dim), ("wider", c.obs_dim + 3, c.state_dim + 2));
        assert!(varmap.all_vars().len() == vla.named_parameters().len(), "every parameter trainable");
        let mut rng = crate::model::SplitMix64(7);
        let mut floats = |n: usize| (0..n).map(|_| rng.normal() as f32).collect::<Vec<f32>>();
        let n_obs = 5;
        let frame = Frame { obs: floats(n_obs * c.obs_dim), n_obs, state: floats(c.state_dim), route: floats(3 * c.route_dim), n_route: 3 };
        let extra = floats(n_obs * 3);
        let wide_obs: Vec<f32> = frame.obs.chunks(c.obs_dim).zip(extra.chunks(3)).flat_map(|(a, b)| a.iter().chain(b).copied()).collect();
        let wide_state: Vec<f32> = frame.state.iter().copied().chain(floats(2)).collect();
        let wide_frame = Frame { obs: wide_obs, state: wide_state, ..frame.clone() };
        let inst = [special::UNK];
        let prompt = |f| Prompt { frame: f, instruction: &inst, context: &[], visual: &[] };
        // (Equal up to the summation order of the input projection's matrix product.)
        let (a, b) = (vla.decide(&prompt(&frame), None).unwrap(), wide.decide(&prompt(&wide_frame), None).unwrap());
        let (ta, tb) = (a.targets(), b.targets());
        assert!(ta.iter().zip(&tb).all(|(x, y)| (x - y).abs() < 1e-4), "{a:?} vs {b:?}");
        assert!(wide.decide(&prompt(&frame), None).is_err(), "the narrow frame is refused");
        assert!(vla.widen("same", c.obs_dim, c.state_dim).is_err(), "widening must add fields");
        assert!(vla.widen("narrower", c.obs_dim + 1, c.state_dim - 1).is_err(), "and remove none");
    }
}
