//! The decoder: RMSNorm, rotary positions, grouped-query attention, SwiGLU MLP, LM head.
//!
//! One sequence at a time (each vehicle runs its own), no batch axis: hidden states are
//! `[T, hidden_size]`, per-head tensors `[heads, T, head_dim]`.
//!
//! # Positions and causality
//! A forward step of `T` inputs uses positions `cache.next_position() .. + T` and appends
//! its keys (after RoPE) and values to the cache. Causality follows cache order, not
//! position values: a new query sees every entry already in the cache plus the new
//! entries up to and including itself. Position values only set rotary phases, so a
//! pruned cache (gaps in its positions) or a re-positioned one keeps working.
//!
//! # Execution paths
//! [`Exec::Differentiable`] (the default) runs RMSNorm, RoPE and the softmax through this
//! crate's kernels with a backward pass (`grad_ops`; written-out ops for a dtype other
//! than f32) so that gradients reach every parameter; [`Exec::Fused`] uses candle's fused
//! CPU kernels (rms_norm, rope, softmax_last_dim), which have no backward pass. Attention
//! itself is always `softmax(QKᵀ/√d + mask) V` over explicit scores, so captured
//! attention weights ([`ForwardOptions::capture_attention`]) are the ones actually used.

use std::collections::HashMap;

use candle_core::{D, DType, Device, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};

use crate::cache::{ForeignKv, KvCache, LayerKv};
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::rope::{Rope, RopeTables};

/// Which kernels the forward pass uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Exec {
    /// Written-out ops with a backward pass everywhere: use for training.
    #[default]
    Differentiable,
    /// candle's fused rms_norm / rope / softmax kernels: inference only (no gradients).
    Fused,
}

/// Per-call options of a forward step.
#[derive(Clone, Copy, Debug, Default)]
pub struct ForwardOptions<'a> {
    /// Collaborator keys/values to attend to at chosen layers (see [`ForeignKv`]).
    pub foreign: Option<&'a ForeignKv>,
    /// Return every layer's attention weights (CHSA, analysis).
    pub capture_attention: bool,
    /// Return the residual stream after every layer.
    pub capture_layer_outputs: bool,
    pub exec: Exec,
}

/// What a batch of training sequences attends to beside itself, per layer (see
/// [`Model::forward_batch_foreign`]).
#[derive(Clone, Debug)]
pub struct BatchForeign {
    /// Foreign K and V `[B·kv_heads, F_l, head_dim]` (rotated), or none at that layer.
    pub per_layer: Vec<Option<LayerKv>>,
    /// Additive attention masks `[B, T, T + F_l]`.
    pub mask: Vec<Tensor>,
}

/// Attention weights of one forward step, per layer `[num_attention_heads, T, S_l]` in f32.
///
/// Columns `0 .. ego_keys` are the ego cache in cache order (entries cached before this
/// step, then this step's own tokens); columns `ego_keys .. ego_keys + foreign_keys[l]`
/// are the foreign tokens injected at layer `l`. Each row sums to 1; masked (future) ego
/// entries are exactly 0.
#[derive(Clone, Debug)]
pub struct AttentionMaps {
    pub per_layer: Vec<Tensor>,
    pub ego_keys: usize,
    pub foreign_keys: Vec<usize>,
}

/// What a forward step returns.
#[derive(Clone, Debug)]
pub struct ForwardOutput {
    /// Final hidden states after the final RMSNorm, `[T, hidden_size]` (the `h` that ILD
    /// feeds back and that the LM head maps to logits).
    pub hidden: Tensor,
    /// The rotary positions this step used.
    pub positions: Vec<u32>,
    /// Present when [`ForwardOptions::capture_attention`] was set.
    pub attention: Option<AttentionMaps>,
    /// Residual stream after each layer (before the final norm), `[T, hidden_size]` each;
    /// present when [`ForwardOptions::capture_layer_outputs`] was set.
    pub layer_outputs: Option<Vec<Tensor>>,
}

/// One element of a mixed input sequence.
#[derive(Clone, Copy, Debug)]
pub enum Input<'a> {
    /// Token ids, embedded through `W_in`.
    Tokens(&'a [u32]),
    /// Ready-made input embeddings `[n, hidden_size]` (observation tokens, latent steps).
    Embeds(&'a Tensor),
}

/// How a parameter is initialised when a model is created rather than loaded.
#[derive(Clone, Copy, Debug)]
pub(crate) enum InitKind {
    Normal,
    One,
    Zero,
    /// The identity matrix (square parameters only).
    Identity,
}

/// Name, shape and initialisation of one parameter, in Hugging Face naming.
#[derive(Clone, Debug)]
pub(crate) struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: InitKind,
}

/// Every parameter the configuration implies, in a fixed order. Lazy, so that a loader
/// checking a file against an absurd config (a billion layers) stops at the first missing
/// tensor instead of listing them all.
pub(crate) fn tensor_specs(cfg: &ModelConfig) -> impl Iterator<Item = TensorSpec> + '_ {
    let spec = |name: String, shape: Vec<usize>, init| TensorSpec { name, shape, init };
    let d = cfg.hidden_size;
    let head = std::iter::once(spec(
        "model.embed_tokens.weight".into(),
        vec![cfg.vocab_size, d],
        InitKind::Normal,
    ));
    let layers = (0..cfg.num_hidden_layers).flat_map(move |i| layer_specs(cfg, i));
    let mut tail = vec![spec("model.norm.weight".into(), vec![d], InitKind::One)];
    if !cfg.tie_word_embeddings {
        tail.push(spec(
            "lm_head.weight".into(),
            vec![cfg.vocab_size, d],
            InitKind::Normal,
        ));
    }
    head.chain(layers).chain(tail)
}

/// The parameters of layer `i`.
fn layer_specs(cfg: &ModelConfig, i: usize) -> Vec<TensorSpec> {
    let d = cfg.hidden_size;
    let q = cfg.num_attention_heads * cfg.head_dim;
    let kv = cfg.num_key_value_heads * cfg.head_dim;
    let m = cfg.intermediate_size;
    let p = format!("model.layers.{i}");
    let mut specs = Vec::with_capacity(16);
    let mut push =
        |name: String, shape: Vec<usize>, init| specs.push(TensorSpec { name, shape, init });
    push(
        format!("{p}.input_layernorm.weight"),
        vec![d],
        InitKind::One,
    );
    for (proj, out, bias) in [
        ("q_proj", q, cfg.qkv_bias),
        ("k_proj", kv, cfg.qkv_bias),
        ("v_proj", kv, cfg.qkv_bias),
    ] {
        push(
            format!("{p}.self_attn.{proj}.weight"),
            vec![out, d],
            InitKind::Normal,
        );
        if bias {
            push(
                format!("{p}.self_attn.{proj}.bias"),
                vec![out],
                InitKind::Zero,
            );
        }
    }
    push(
        format!("{p}.self_attn.o_proj.weight"),
        vec![d, q],
        InitKind::Normal,
    );
    if cfg.o_bias {
        push(
            format!("{p}.self_attn.o_proj.bias"),
            vec![d],
            InitKind::Zero,
        );
    }
    push(
        format!("{p}.post_attention_layernorm.weight"),
        vec![d],
        InitKind::One,
    );
    for (proj, out, inp) in [("gate_proj", m, d), ("up_proj", m, d), ("down_proj", d, m)] {
        push(
            format!("{p}.mlp.{proj}.weight"),
            vec![out, inp],
            InitKind::Normal,
        );
        if cfg.mlp_bias {
            push(format!("{p}.mlp.{proj}.bias"), vec![out], InitKind::Zero);
        }
    }
    specs
}

#[derive(Clone, Debug)]
struct Linear {
    w: Tensor,
    b: Option<Tensor>,
}

impl Linear {
    /// `x [T, in] -> [T, out]`: `x Wᵀ + b`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.matmul(&self.w.t()?)?;
        Ok(match &self.b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        })
    }
}

#[derive(Clone, Debug)]
struct Block {
    input_norm: Tensor,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    post_norm: Tensor,
    gate: Linear,
    up: Linear,
    down: Linear,
}

/// A Llama/Qwen2 decoder on CPU, in f32 (or f16 where loaded so).
#[derive(Clone, Debug)]
pub struct Model {
    cfg: ModelConfig,
    dtype: DType,
    device: Device,
    embed: Tensor,
    blocks: Vec<Block>,
    norm: Tensor,
    lm_head: Tensor,
    rope: Rope,
    /// Every parameter under its Hugging Face name (spec order), for saving.
    params: Vec<(String, Tensor)>,
}

impl Model {
    /// Builds a model from a candle [`VarBuilder`] under the Hugging Face tensor names.
    /// With a [`VarMap`]-backed builder the parameters become trainable variables
    /// (candle's own unseeded initialisation: normal(0, 0.02) weights, unit norms, zero
    /// biases); see [`Model::new_trainable`] for a seeded one.
    pub fn from_var_builder(cfg: ModelConfig, vb: VarBuilder) -> Result<Model> {
        cfg.validate()?;
        let dtype = vb.dtype();
        let device = vb.device().clone();
        let mut get = |s: &TensorSpec| -> Result<Tensor> {
            let init = match s.init {
                InitKind::Normal => Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
                InitKind::One => Init::Const(1.0),
                InitKind::Zero => Init::Const(0.0),
                InitKind::Identity => return Err(ModelError::Input(format!("{}: the backbone has no identity-initialised parameter", s.name))),
            };
            Ok(vb.get_with_hints(s.shape.as_slice(), &s.name, init)?)
        };
        Self::build(cfg, dtype, device, &mut get)
    }

    /// A freshly initialised model whose parameters are variables in the returned
    /// [`VarMap`] (for training): weights normal(0, 0.02) from `seed`, norm gains 1,
    /// biases 0; f32 on CPU. Deterministic for a given `seed`.
    pub fn new_trainable(cfg: ModelConfig, seed: u64) -> Result<(Model, VarMap)> {
        cfg.validate()?;
        let device = Device::Cpu;
        let mut rng = SplitMix64(seed);
        let mut tensors = HashMap::new();
        for s in tensor_specs(&cfg) {
            let n: usize = s.shape.iter().product();
            let t = match s.init {
                InitKind::Normal => {
                    let data: Vec<f32> = (0..n).map(|_| (rng.normal() * 0.02) as f32).collect();
                    Tensor::from_vec(data, s.shape.as_slice(), &device)?
                }
                InitKind::One => Tensor::ones(s.shape.as_slice(), DType::F32, &device)?,
                InitKind::Zero => Tensor::zeros(s.shape.as_slice(), DType::F32, &device)?,
                InitKind::Identity => Tensor::eye(s.shape[0], DType::F32, &device)?,
            };
            tensors.insert(s.name, t);
        }
        Self::trainable_from_tensors(cfg, tensors)
    }

    /// Wraps validated tensors into variables of a new [`VarMap`] and builds on them.
    pub(crate) fn trainable_from_tensors(
        cfg: ModelConfig,
        tensors: HashMap<String, Tensor>,
    ) -> Result<(Model, VarMap)> {
        let varmap = VarMap::new();
        {
            let mut data = varmap
                .data()
                .lock()
                .map_err(|_| ModelError::Input("VarMap lock poisoned".into()))?;
            for (name, t) in tensors {
                data.insert(
                    name,
                    candle_core::Var::from_tensor(&t.to_dtype(DType::F32)?)?,
                );
            }
        }
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let model = Self::from_var_builder(cfg, vb)?;
        Ok((model, varmap))
    }

    /// Builds a model from named tensors (Hugging Face names), checking that each one the
    /// configuration needs is present with the right shape; converts to `dtype`.
    pub fn from_tensors(
        cfg: ModelConfig,
        tensors: &HashMap<String, Tensor>,
        dtype: DType,
    ) -> Result<Model> {
        cfg.validate()?;
        let origin = std::path::PathBuf::from("<tensors>");
        let mut get = |s: &TensorSpec| -> Result<Tensor> {
            let t = tensors
                .get(&s.name)
                .ok_or_else(|| ModelError::MissingTensor {
                    path: origin.clone(),
                    name: s.name.clone(),
                })?;
            if t.dims() != s.shape.as_slice() {
                return Err(ModelError::ShapeMismatch {
                    path: origin.clone(),
                    name: s.name.clone(),
                    expected: s.shape.clone(),
                    found: t.dims().to_vec(),
                });
            }
            Ok(t.to_dtype(dtype)?)
        };
        Self::build(cfg, dtype, Device::Cpu, &mut get)
    }

    pub(crate) fn build(
        cfg: ModelConfig,
        dtype: DType,
        device: Device,
        get: &mut dyn FnMut(&TensorSpec) -> Result<Tensor>,
    ) -> Result<Model> {
        if !matches!(dtype, DType::F32 | DType::F16) {
            return Err(ModelError::Input(format!(
                "model dtype {dtype:?} is not supported on CPU (use F32 or F16)"
            )));
        }
        let mut params = Vec::new();
        for s in tensor_specs(&cfg) {
            let t = get(&s)?;
            params.push((s.name, t));
        }
        let map: HashMap<&str, &Tensor> = params.iter().map(|(n, t)| (n.as_str(), t)).collect();
        let take = |name: &str| -> Result<Tensor> {
            map.get(name)
                .map(|t| (*t).clone())
                .ok_or_else(|| ModelError::Input(format!("internal: parameter `{name}` not built")))
        };
        let opt = |name: &str| map.get(name).map(|t| (*t).clone());
        let linear = |name: &str| -> Result<Linear> {
            Ok(Linear {
                w: take(&format!("{name}.weight"))?,
                b: opt(&format!("{name}.bias")),
            })
        };
        let mut blocks = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            let p = format!("model.layers.{i}");
            blocks.push(Block {
                input_norm: take(&format!("{p}.input_layernorm.weight"))?,
                q: linear(&format!("{p}.self_attn.q_proj"))?,
                k: linear(&format!("{p}.self_attn.k_proj"))?,
                v: linear(&format!("{p}.self_attn.v_proj"))?,
                o: linear(&format!("{p}.self_attn.o_proj"))?,
                post_norm: take(&format!("{p}.post_attention_layernorm.weight"))?,
                gate: linear(&format!("{p}.mlp.gate_proj"))?,
                up: linear(&format!("{p}.mlp.up_proj"))?,
                down: linear(&format!("{p}.mlp.down_proj"))?,
            });
        }
        let embed = take("model.embed_tokens.weight")?;
        let lm_head = if cfg.tie_word_embeddings {
            embed.clone()
        } else {
            take("lm_head.weight")?
        };
        let norm = take("model.norm.weight")?;
        drop(map);
        Ok(Model {
            rope: Rope::new(&cfg),
            cfg,
            dtype,
            device,
            embed,
            blocks,
            norm,
            lm_head,
            params,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The compute dtype (F32, or F16 where loaded so).
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device (CPU).
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Number of transformer layers `L`.
    pub fn num_layers(&self) -> usize {
        self.cfg.num_hidden_layers
    }

    /// The input embedding matrix `W_in`, `[vocab_size, hidden_size]`.
    pub fn input_embeddings(&self) -> &Tensor {
        &self.embed
    }

    /// The LM head `[vocab_size, hidden_size]` (Hugging Face layout: logits = `h · headᵀ`),
    /// i.e. the transpose of the paper's `W_out ∈ R^{d×|V|}`. Same tensor as
    /// [`Model::input_embeddings`] when the embeddings are tied.
    pub fn lm_head(&self) -> &Tensor {
        &self.lm_head
    }

    /// Every parameter under its Hugging Face name (the tied LM head is not repeated).
    pub fn named_parameters(&self) -> &[(String, Tensor)] {
        &self.params
    }

    /// An empty ego cache covering every layer, starting at position 0.
    pub fn new_cache(&self) -> KvCache {
        KvCache::new(0, self.cfg.num_hidden_layers)
    }

    /// Embeds token ids through `W_in`: `[ids.len(), hidden_size]`. Ids must be below
    /// `vocab_size`.
    pub fn embed_tokens(&self, ids: &[u32]) -> Result<Tensor> {
        if let Some(&bad) = ids.iter().find(|&&t| t as usize >= self.cfg.vocab_size) {
            return Err(ModelError::Input(format!(
                "token id {bad} is out of the vocabulary ({} tokens)",
                self.cfg.vocab_size
            )));
        }
        if ids.is_empty() {
            return Err(ModelError::Input("no token ids".into()));
        }
        let idx = Tensor::from_vec(ids.to_vec(), ids.len(), &self.device)?;
        Ok(self.embed.index_select(&idx, 0)?)
    }

    /// Concatenates a mixed sequence (token ids and ready embeddings) into one
    /// `[T, hidden_size]` input, in order.
    pub fn embed_inputs(&self, inputs: &[Input]) -> Result<Tensor> {
        let mut parts = Vec::with_capacity(inputs.len());
        for input in inputs {
            match input {
                Input::Tokens([]) => {}
                Input::Tokens(ids) => parts.push(self.embed_tokens(ids)?),
                Input::Embeds(e) => parts.push(self.check_embeds(e)?),
            }
        }
        if parts.is_empty() {
            return Err(ModelError::Input("empty input sequence".into()));
        }
        Ok(Tensor::cat(&parts, 0)?)
    }

    fn check_embeds(&self, e: &Tensor) -> Result<Tensor> {
        if e.rank() != 2 || e.dims()[1] != self.cfg.hidden_size {
            return Err(ModelError::Input(format!(
                "input embeddings must be [T, {}]; got {:?}",
                self.cfg.hidden_size,
                e.dims()
            )));
        }
        Ok(e.to_dtype(self.dtype)?)
    }

    /// Runs token ids through the model (see [`Model::forward_embeds`]).
    pub fn forward_tokens(
        &self,
        ids: &[u32],
        cache: &mut KvCache,
        opts: &ForwardOptions,
    ) -> Result<ForwardOutput> {
        let e = self.embed_tokens(ids)?;
        self.forward_embeds(&e, cache, opts)
    }

    /// Runs `embeds` (`[T, hidden_size]`, T ≥ 1) through every layer, continuing `cache`.
    ///
    /// This is prefill (an empty cache), a decode step (one token embedding) and an ILD
    /// latent step (`ê = h W_a`) alike. The `T` inputs take positions
    /// `cache.next_position() ..`; their keys (after RoPE) and values are appended to
    /// `cache`, which must be this model's full ego cache (layers `0..L`). Foreign keys and
    /// values in `opts.foreign` are attended to but not cached. On error `cache` is unchanged.
    pub fn forward_embeds(
        &self,
        embeds: &Tensor,
        cache: &mut KvCache,
        opts: &ForwardOptions,
    ) -> Result<ForwardOutput> {
        let x = self.check_embeds(embeds)?;
        let t = x.dims()[0];
        if t == 0 {
            return Err(ModelError::Input("no input positions".into()));
        }
        self.check_cache(cache)?;
        let foreign = match opts.foreign {
            Some(f) => self.check_foreign(f)?,
            None => vec![None; self.cfg.num_hidden_layers],
        };
        let start = cache.next_position();
        let end = u32::try_from(t)
            .ok()
            .and_then(|t| start.checked_add(t))
            .ok_or_else(|| ModelError::Input("positions overflow u32".into()))?;
        let positions: Vec<u32> = (start..end).collect();
        let offsets: Vec<i64> = positions.iter().map(|&p| i64::from(p)).collect();
        let rope = self.rope.tables(&offsets, self.dtype, &self.device)?;
        let past = cache.len();
        let ego_keys = past + t;
        let ego_mask = if t > 1 {
            Some(causal_mask(t, past, &self.device)?)
        } else {
            None
        };

        let mut x = x;
        let mut new_layers = Vec::with_capacity(self.blocks.len());
        let mut attn_maps = opts.capture_attention.then(Vec::new);
        let mut layer_outputs = opts.capture_layer_outputs.then(Vec::new);
        for (l, block) in self.blocks.iter().enumerate() {
            let step = self.block_forward(
                block,
                &x,
                &rope,
                cache.layer(l),
                foreign[l].as_ref(),
                ego_mask.as_ref(),
                opts,
            )?;
            x = step.x;
            new_layers.push(step.kv);
            if let (Some(maps), Some(p)) = (attn_maps.as_mut(), step.probs) {
                maps.push(p);
            }
            if let Some(outs) = layer_outputs.as_mut() {
                outs.push(x.clone());
            }
        }
        let hidden = self.rms_norm(&x, &self.norm, opts.exec)?;
        cache.append_step(new_layers, &positions, end)?;
        Ok(ForwardOutput {
            hidden,
            positions,
            attention: attn_maps.map(|per_layer| AttentionMaps {
                per_layer,
                ego_keys,
                foreign_keys: (0..self.cfg.num_hidden_layers)
                    .map(|l| foreign[l].as_ref().map_or(0, LayerKv::len))
                    .collect(),
            }),
            layer_outputs,
        })
    }

    /// Runs a mixed sequence (see [`Model::embed_inputs`] and [`Model::forward_embeds`]).
    pub fn forward(
        &self,
        inputs: &[Input],
        cache: &mut KvCache,
        opts: &ForwardOptions,
    ) -> Result<ForwardOutput> {
        let e = self.embed_inputs(inputs)?;
        self.forward_embeds(&e, cache, opts)
    }

    /// [`Model::forward_batch`] with per-sample attention masks and foreign keys/values:
    /// the training path of fusion (collaboration-aware training). `foreign.mask[l]`
    /// (additive, `[B, T, T + F_l]`) replaces the causal mask at layer `l`, where `F_l`
    /// foreign tokens (`foreign.per_layer[l]`: K and V `[B·kv_heads, F_l, head_dim]`, already
    /// rotated to their positions, as [`ForeignKv`] holds them) follow the `T` ego keys.
    /// A layer without foreign tokens takes `mask[l]` of `[B, T, T]`.
    pub fn forward_batch_foreign(&self, embeds: &Tensor, foreign: &BatchForeign, exec: Exec) -> Result<Tensor> {
        let (b, t, d) = embeds.dims3()?;
        if d != self.cfg.hidden_size || b == 0 || t == 0 {
            return Err(ModelError::Input(format!("batched input embeddings must be [B > 0, T > 0, {}]; got {:?}", self.cfg.hidden_size, embeds.dims())));
        }
        let layers = self.cfg.num_hidden_layers;
        if foreign.mask.len() != layers || foreign.per_layer.len() != layers {
            return Err(ModelError::Input(format!("batch foreign KV for {} / {} layers, the model has {layers}", foreign.mask.len(), foreign.per_layer.len())));
        }
        let offsets: Vec<i64> = (0..t as i64).collect();
        let rope = self.rope.tables(&offsets, self.dtype, &self.device)?;
        let mut x = embeds.to_dtype(self.dtype)?.reshape((b * t, d))?;
        for (l, block) in self.blocks.iter().enumerate() {
            let f = foreign.per_layer[l].as_ref();
            let keys = t + f.map_or(0, |f| f.len());
            if foreign.mask[l].dims() != [b, t, keys] {
                return Err(ModelError::Input(format!("layer {l}: mask {:?}, expected [{b}, {t}, {keys}]", foreign.mask[l].dims())));
            }
            let mask = foreign.mask[l].unsqueeze(1)?;
            x = self.block_forward_batch(block, &x, b, t, &rope, Some(&mask), f, exec)?;
        }
        let hidden = self.rms_norm(&x, &self.norm, exec)?;
        Ok(hidden.reshape((b, t, d))?)
    }

    /// A batch of independent sequences from empty caches, for training: `embeds` is
    /// `[B, T, hidden_size]`, every sequence at positions `0..T` with causal attention;
    /// returns the final hidden states `[B, T, hidden_size]`. Shorter sequences may be
    /// right-padded with anything: causal attention keeps padding out of the real
    /// positions, whose outputs equal a [`Model::forward_embeds`] of that sequence alone.
    /// No cache is kept and no foreign KV is attended to.
    pub fn forward_batch(&self, embeds: &Tensor, exec: Exec) -> Result<Tensor> {
        if embeds.rank() != 3 || embeds.dims()[2] != self.cfg.hidden_size {
            return Err(ModelError::Input(format!(
                "batched input embeddings must be [B, T, {}]; got {:?}",
                self.cfg.hidden_size,
                embeds.dims()
            )));
        }
        let (b, t, d) = embeds.dims3()?;
        if b == 0 || t == 0 {
            return Err(ModelError::Input("empty batch".into()));
        }
        let offsets: Vec<i64> = (0..t as i64).collect();
        let rope = self.rope.tables(&offsets, self.dtype, &self.device)?;
        let mask = if t > 1 {
            Some(causal_mask(t, 0, &self.device)?)
        } else {
            None
        };
        let mut x = embeds.to_dtype(self.dtype)?.reshape((b * t, d))?;
        for block in &self.blocks {
            x = self.block_forward_batch(block, &x, b, t, &rope, mask.as_ref(), None, exec)?;
        }
        let hidden = self.rms_norm(&x, &self.norm, exec)?;
        Ok(hidden.reshape((b, t, d))?)
    }

    /// Logits `[T, vocab_size]` of final hidden states `[T, hidden_size]`.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        Ok(hidden.matmul(&self.lm_head.t()?)?)
    }

    /// Greedy decoding from a fresh cache (fused kernels): feeds `prompt`, then each chosen
    /// token, and returns the generated tokens (not the prompt). Stops after `max_new`
    /// tokens or right after emitting `stop_token` (which is included).
    pub fn generate_greedy(
        &self,
        prompt: &[u32],
        max_new: usize,
        stop_token: Option<u32>,
    ) -> Result<Vec<u32>> {
        let mut cache = self.new_cache();
        let opts = ForwardOptions {
            exec: Exec::Fused,
            ..Default::default()
        };
        self.generate_greedy_cached(&mut cache, prompt, max_new, stop_token, &opts)
    }

    /// Greedy decoding continuing `cache` (e.g. after ILD, with a collaborator's payload in
    /// `opts.foreign`). `prompt` must be nonempty. Afterwards `cache` holds the prompt and
    /// every generated token but the last, which was never fed back. `max_new == 0` does
    /// nothing.
    pub fn generate_greedy_cached(
        &self,
        cache: &mut KvCache,
        prompt: &[u32],
        max_new: usize,
        stop_token: Option<u32>,
        opts: &ForwardOptions,
    ) -> Result<Vec<u32>> {
        if prompt.is_empty() {
            return Err(ModelError::Input(
                "greedy decoding needs a nonempty prompt".into(),
            ));
        }
        let mut out = Vec::with_capacity(max_new);
        let mut step: Vec<u32> = prompt.to_vec();
        while out.len() < max_new {
            let o = self.forward_tokens(&step, cache, opts)?;
            let last = o.hidden.narrow(0, step.len() - 1, 1)?;
            let logits = self
                .logits(&last)?
                .squeeze(0)?
                .to_dtype(DType::F32)?
                .to_vec1::<f32>()?;
            let tok =
                argmax(&logits).ok_or_else(|| ModelError::Input("logits are all NaN".into()))?;
            out.push(tok);
            if Some(tok) == stop_token {
                break;
            }
            step = vec![tok];
        }
        Ok(out)
    }

    /// Re-rotates `cache`'s keys so that token `i` sits at `new_positions[i]` instead of the
    /// position it was computed at (RoPE rotations compose: `R(new) = R(new − old) R(old)`).
    /// Values are unchanged; `next_position` becomes `max(new_positions) + 1`. Use it to
    /// move a received payload before injection, e.g. to put foreign tokens strictly before
    /// the ego's queries.
    pub fn reposition(&self, cache: &KvCache, new_positions: &[u32]) -> Result<KvCache> {
        if new_positions.len() != cache.len() {
            return Err(ModelError::Cache(format!(
                "{} new positions for a cache of {} tokens",
                new_positions.len(),
                cache.len()
            )));
        }
        if cache.is_empty() {
            return Ok(cache.clone());
        }
        let deltas: Vec<i64> = cache
            .positions()
            .iter()
            .zip(new_positions)
            .map(|(&old, &new)| i64::from(new) - i64::from(old))
            .collect();
        let dtype = cache.dtype().unwrap_or(self.dtype);
        let tables = self.rope.tables(&deltas, dtype, &self.device)?;
        let layers = cache
            .layers()
            .iter()
            .map(|l| {
                if l.k.dims().get(2) != Some(&self.cfg.head_dim) {
                    return Err(ModelError::Cache(format!(
                        "keys {:?} do not have head_dim {}",
                        l.k.dims(),
                        self.cfg.head_dim
                    )));
                }
                LayerKv::new(tables.apply_slow(&l.k)?, l.v.clone())
            })
            .collect::<Result<Vec<_>>>()?;
        let next = new_positions
            .iter()
            .max()
            .map_or(0, |&p| p.saturating_add(1));
        let mut out = KvCache::from_layers(
            cache.first_layer(),
            layers,
            new_positions.to_vec(),
            Some(next),
        )?;
        out.set_next_position(next);
        Ok(out)
    }

    fn check_cache(&self, cache: &KvCache) -> Result<()> {
        if cache.first_layer() != 0 || cache.num_layers() != self.cfg.num_hidden_layers {
            return Err(ModelError::Cache(format!(
                "the ego cache must cover layers 0..{}; this one covers {:?}",
                self.cfg.num_hidden_layers,
                cache.layer_indices()
            )));
        }
        if let Some(l) = cache.layers().first() {
            self.check_kv_layout(l, "ego cache")?;
            if l.k.dtype() != self.dtype {
                return Err(ModelError::Cache(format!(
                    "ego cache is {:?}, the model {:?}",
                    l.k.dtype(),
                    self.dtype
                )));
            }
        }
        Ok(())
    }

    fn check_kv_layout(&self, l: &LayerKv, what: &str) -> Result<()> {
        let d = l.k.dims();
        if d.len() != 3
            || d[0] != self.cfg.num_key_value_heads
            || d[2] != self.cfg.head_dim
            || l.v.dims() != d
        {
            return Err(ModelError::Cache(format!(
                "{what}: K {:?} / V {:?} do not fit [{}, T, {}]",
                d,
                l.v.dims(),
                self.cfg.num_key_value_heads,
                self.cfg.head_dim
            )));
        }
        Ok(())
    }

    /// Validates foreign KV and returns it per layer, converted to the model dtype.
    fn check_foreign(&self, f: &ForeignKv) -> Result<Vec<Option<LayerKv>>> {
        let n = self.cfg.num_hidden_layers;
        if let Some(l) = (n..f.per_layer.len()).find(|&l| f.layer(l).is_some()) {
            return Err(ModelError::Cache(format!(
                "foreign KV at layer {l}, but the model has {n} layers"
            )));
        }
        (0..n)
            .map(|l| match f.layer(l) {
                None => Ok(None),
                Some(kv) => {
                    self.check_kv_layout(kv, &format!("foreign KV at layer {l}"))?;
                    Ok(Some(LayerKv {
                        k: kv.k.to_dtype(self.dtype)?,
                        v: kv.v.to_dtype(self.dtype)?,
                    }))
                }
            })
            .collect()
    }

    fn rms_norm(&self, x: &Tensor, w: &Tensor, exec: Exec) -> Result<Tensor> {
        let eps = self.cfg.rms_norm_eps;
        match exec {
            Exec::Fused => Ok(candle_nn::ops::rms_norm(&x.contiguous()?, w, eps as f32)?),
            Exec::Differentiable if x.dtype() == DType::F32 && w.dtype() == DType::F32 => Ok(crate::grad_ops::rms_norm(x, w, eps as f32)?),
            Exec::Differentiable => {
                let x32 = x.to_dtype(DType::F32)?;
                let var = x32.sqr()?.mean_keepdim(D::Minus1)?;
                let normed = x32.broadcast_div(&(var + eps)?.sqrt()?)?;
                Ok(normed.to_dtype(x.dtype())?.broadcast_mul(w)?)
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn block_forward(
        &self,
        b: &Block,
        x: &Tensor,
        rope: &RopeTables,
        past: Option<&LayerKv>,
        foreign: Option<&LayerKv>,
        ego_mask: Option<&Tensor>,
        opts: &ForwardOptions,
    ) -> Result<BlockStep> {
        let cfg = &self.cfg;
        let t = x.dims()[0];
        let (nh, nkv, hd) = (
            cfg.num_attention_heads,
            cfg.num_key_value_heads,
            cfg.head_dim,
        );
        let h = self.rms_norm(x, &b.input_norm, opts.exec)?;
        let heads = |y: Tensor, n: usize| -> Result<Tensor> {
            Ok(y.reshape((t, n, hd))?.transpose(0, 1)?.contiguous()?)
        };
        let q = heads(b.q.forward(&h)?, nh)?;
        let k = heads(b.k.forward(&h)?, nkv)?;
        let v = heads(b.v.forward(&h)?, nkv)?;
        let (q, k) = match opts.exec {
            Exec::Differentiable => (rope.apply_slow(&q)?, rope.apply_slow(&k)?),
            Exec::Fused => (rope.apply_fused(&q)?, rope.apply_fused(&k)?),
        };
        let (k_ego, v_ego) = match past {
            Some(p) => (Tensor::cat(&[&p.k, &k], 1)?, Tensor::cat(&[&p.v, &v], 1)?),
            None => (k, v),
        };
        let (k_all, v_all, mask) = match foreign {
            Some(f) => {
                let mask = match ego_mask {
                    Some(m) => Some(Tensor::cat(
                        &[m, &Tensor::zeros((t, f.len()), DType::F32, &self.device)?],
                        1,
                    )?),
                    None => None,
                };
                (
                    Tensor::cat(&[&k_ego, &f.k], 1)?,
                    Tensor::cat(&[&v_ego, &f.v], 1)?,
                    mask,
                )
            }
            None => (k_ego.clone(), v_ego.clone(), ego_mask.cloned()),
        };
        let s = k_all.dims()[1];
        let group = nh / nkv;
        // Grouped-query attention without copying K/V: query heads of one KV group are
        // stacked along the row axis ([kv_heads, group·T, head_dim]).
        let qg = q.contiguous()?.reshape((nkv, group * t, hd))?;
        let scores = (qg.matmul(&k_all.t()?)? * (1.0 / (hd as f64).sqrt()))?;
        let mut scores = scores.reshape((nh, t, s))?.to_dtype(DType::F32)?;
        if let Some(m) = &mask {
            scores = scores.broadcast_add(m)?;
        }
        let probs = match opts.exec {
            Exec::Differentiable => softmax_last_dim_diff(&scores)?,
            Exec::Fused => candle_nn::ops::softmax_last_dim(&scores)?,
        };
        let attn = probs
            .to_dtype(self.dtype)?
            .reshape((nkv, group * t, s))?
            .matmul(&v_all.contiguous()?)?
            .reshape((nh, t, hd))?
            .transpose(0, 1)?
            .reshape((t, nh * hd))?;
        let x = (x + b.o.forward(&attn)?)?;
        let h2 = self.rms_norm(&x, &b.post_norm, opts.exec)?;
        let mlp = b
            .down
            .forward(&(b.gate.forward(&h2)?.silu()? * b.up.forward(&h2)?)?)?;
        let x = (x + mlp)?;
        Ok(BlockStep {
            x,
            kv: LayerKv { k: k_ego, v: v_ego },
            probs: opts.capture_attention.then_some(probs),
        })
    }
}

struct BlockStep {
    x: Tensor,
    kv: LayerKv,
    probs: Option<Tensor>,
}

impl Model {
    /// One layer over a flattened batch `x [B·T, d]` (see [`Model::forward_batch`]);
    /// `mask` is `[T, S]` (every sample) or `[B, 1, T, S]` (per sample), `S` = T plus the
    /// foreign tokens of `foreign` (`[B·kv_heads, F, hd]`).
    #[allow(clippy::too_many_arguments)]
    fn block_forward_batch(
        &self,
        blk: &Block,
        x: &Tensor,
        b: usize,
        t: usize,
        rope: &RopeTables,
        mask: Option<&Tensor>,
        foreign: Option<&LayerKv>,
        exec: Exec,
    ) -> Result<Tensor> {
        let cfg = &self.cfg;
        let (nh, nkv, hd) = (
            cfg.num_attention_heads,
            cfg.num_key_value_heads,
            cfg.head_dim,
        );
        let group = nh / nkv;
        let h = self.rms_norm(x, &blk.input_norm, exec)?;
        // [B·T, n·hd] -> [B·n, T, hd]
        let heads = |y: Tensor, n: usize| -> Result<Tensor> {
            Ok(y.reshape((b, t, n, hd))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((b * n, t, hd))?)
        };
        let q = heads(blk.q.forward(&h)?, nh)?;
        let k = heads(blk.k.forward(&h)?, nkv)?;
        let v = heads(blk.v.forward(&h)?, nkv)?;
        let (q, k) = match exec {
            Exec::Differentiable => (rope.apply_slow(&q)?, rope.apply_slow(&k)?),
            Exec::Fused => (rope.apply_fused(&q)?, rope.apply_fused(&k)?),
        };
        let (k, v) = match foreign {
            Some(f) => (Tensor::cat(&[&k, &f.k], 1)?, Tensor::cat(&[&v, &f.v], 1)?),
            None => (k, v),
        };
        let s = k.dims()[1];
        // Query heads of one KV group stacked along the rows: [B·nkv, group·T, hd].
        let qg = q.contiguous()?.reshape((b * nkv, group * t, hd))?;
        let scores = (qg.matmul(&k.t()?)? * (1.0 / (hd as f64).sqrt()))?;
        let mut scores = scores.reshape((b * nh, t, s))?.to_dtype(DType::F32)?;
        match mask {
            Some(m) if m.rank() == 4 => scores = scores.reshape((b, nh, t, s))?.broadcast_add(m)?.reshape((b * nh, t, s))?,
            Some(m) => scores = scores.broadcast_add(m)?,
            None => {}
        }
        let probs = match exec {
            Exec::Differentiable => softmax_last_dim_diff(&scores)?,
            Exec::Fused => candle_nn::ops::softmax_last_dim(&scores)?,
        };
        let attn = probs
            .to_dtype(self.dtype)?
            .reshape((b * nkv, group * t, s))?
            .matmul(&v)?
            .reshape((b, nh, t, hd))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b * t, nh * hd))?;
        let x = (x + blk.o.forward(&attn)?)?;
        let h2 = self.rms_norm(&x, &blk.post_norm, exec)?;
        let mlp = blk
            .down
            .forward(&(blk.gate.forward(&h2)?.silu()? * blk.up.forward(&h2)?)?)?;
        Ok((x + mlp)?)
    }
}

/// Additive mask `[t, past + t]`: new query `i` sees cache entries `0 ..= past + i`.
fn causal_mask(t: usize, past: usize, device: &Device) -> Result<Tensor> {
    let s = past + t;
    let data: Vec<f32> = (0..t)
        .flat_map(|i| (0..s).map(move |j| if j > past + i { f32::NEG_INFINITY } else { 0.0 }))
        .collect();
    Ok(Tensor::from_vec(data, (t, s), device)?)
}

/// Softmax over the last axis with differentiable ops (the max is only a stabiliser, so
/// it is detached).
fn softmax_last_dim_diff(x: &Tensor) -> Result<Tensor> {
    if x.dtype() == DType::F32 {
        return Ok(crate::grad_ops::softmax_last_dim(x)?);
    }
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    let sum = e.sum_keepdim(D::Minus1)?;
    Ok(e.broadcast_div(&sum)?)
}

/// Index of the largest value (the first on ties), ignoring NaN.
fn argmax(v: &[f32]) -> Option<u32> {
    let mut best: Option<(usize, f32)> = None;
    for (i, &x) in v.iter().enumerate() {
        if x.is_nan() {
            continue;
        }
        if best.is_none_or(|(_, b)| x > b) {
            best = Some((i, x));
        }
    }
    best.map(|(i, _)| i as u32)
}

/// The seeded generator of initialisation and sampling (one home: `laco-common`).
pub(crate) use laco_common::rng::SplitMix64;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_and_argmax() {
        let m = causal_mask(2, 1, &Device::Cpu)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(m[0], vec![0.0, 0.0, f32::NEG_INFINITY]);
        assert_eq!(m[1], vec![0.0, 0.0, 0.0]);
        assert_eq!(argmax(&[1.0, f32::NAN, 3.0, 3.0]), Some(2));
        assert_eq!(argmax(&[f32::NAN]), None);
    }

    #[test]
    fn seeded_init_is_reproducible() {
        let cfg = ModelConfig::llama(16, 8, 12, 1, 2, 1);
        let (a, _) = Model::new_trainable(cfg.clone(), 7).unwrap();
        let (b, _) = Model::new_trainable(cfg, 7).unwrap();
        let ea = a
            .input_embeddings()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let eb = b
            .input_embeddings()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(ea, eb);
        let std = (ea.iter().map(|x| x * x).sum::<f32>() / ea.len() as f32).sqrt();
        assert!((0.01..0.03).contains(&std), "{std}");
    }
}
