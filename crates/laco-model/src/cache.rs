//! KV caches: the ego vehicle's own per-layer keys and values ([`KvCache`]) and keys and
//! values received from a collaborator ([`ForeignKv`]).
//!
//! In LACO terms, a cache built by prefill plus latent steps is `KV_prefill ∪ KV_latent`
//! (ILD); [`KvCache::select_tokens`] keeps the Top-K salient tokens in their original order
//! (CHSA, `KV_salient`), [`KvCache::concat`] forms `[KV_salient ‖ KV_latent]`,
//! [`KvCache::layer_range`] keeps the first `L_comm` layers (SSKD), and
//! [`ForeignKv::from_cache`] places the received payload `P` at those layers for the
//! receiver's asymmetric fusion.
//!
//! # Positions
//! Keys are stored **after** RoPE, at the absolute position each token was computed at;
//! [`KvCache::positions`] records those positions token by token. Selecting or
//! concatenating tokens never re-rotates anything: a key keeps the phase it was computed
//! with. [`KvCache::next_position`] is where the next forward step starts; it only grows
//! (pruning tokens leaves a gap rather than renumbering). [`crate::Model::reposition`]
//! re-rotates keys explicitly when a caller wants other positions.
//!
//! Tensors are `[num_key_value_heads, T, head_dim]` per layer, in the model dtype, and stay
//! attached to the autograd graph (call [`KvCache::detach`] to cut it).

use std::ops::Range;

use candle_core::{DType, Tensor};

use crate::error::{ModelError, Result};

/// Keys and values of one layer, each `[num_key_value_heads, T, head_dim]`; keys after RoPE.
#[derive(Clone, Debug)]
pub struct LayerKv {
    pub k: Tensor,
    pub v: Tensor,
}

impl LayerKv {
    /// Pairs `k` and `v`, checking they are rank 3 and the same shape.
    pub fn new(k: Tensor, v: Tensor) -> Result<Self> {
        if k.rank() != 3 || k.dims() != v.dims() {
            return Err(ModelError::Cache(format!(
                "K and V must both be [kv_heads, T, head_dim]; got K {:?}, V {:?}",
                k.dims(),
                v.dims()
            )));
        }
        Ok(LayerKv { k, v })
    }

    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.k.dims().get(1).copied().unwrap_or(0)
    }

    /// Whether this layer holds no token.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn heads_and_dim(&self) -> (usize, usize) {
        let d = self.k.dims();
        (
            d.first().copied().unwrap_or(0),
            d.get(2).copied().unwrap_or(0),
        )
    }
}

/// A per-layer KV cache covering layers `first_layer .. first_layer + num_layers`.
///
/// Either empty (no token: no tensors held) or holding the same `T` tokens at every layer.
#[derive(Clone, Debug)]
pub struct KvCache {
    first_layer: usize,
    num_layers: usize,
    /// Empty, or exactly `num_layers` entries.
    layers: Vec<LayerKv>,
    positions: Vec<u32>,
    next_position: u32,
}

impl KvCache {
    /// An empty cache for layers `first_layer .. first_layer + num_layers`, starting at position 0.
    pub fn new(first_layer: usize, num_layers: usize) -> Self {
        KvCache {
            first_layer,
            num_layers,
            layers: Vec::new(),
            positions: Vec::new(),
            next_position: 0,
        }
    }

    /// Builds a cache from its parts (e.g. a payload received over the channel).
    /// `layers` must all be `[kv_heads, T, head_dim]` with the same dims and dtype and
    /// `T == positions.len()`; `next_position` defaults to `max(positions) + 1`.
    pub fn from_layers(
        first_layer: usize,
        layers: Vec<LayerKv>,
        positions: Vec<u32>,
        next_position: Option<u32>,
    ) -> Result<Self> {
        let num_layers = layers.len();
        if num_layers == 0 {
            return Err(ModelError::Cache("a cache needs at least one layer".into()));
        }
        let dims = layers[0].k.dims().to_vec();
        let dtype = layers[0].k.dtype();
        for (i, l) in layers.iter().enumerate() {
            if l.k.dims() != dims.as_slice() || l.v.dims() != dims.as_slice() {
                return Err(ModelError::Cache(format!(
                    "layer {} has K {:?} / V {:?}, layer {first_layer} has {dims:?}",
                    first_layer + i,
                    l.k.dims(),
                    l.v.dims()
                )));
            }
            if l.k.dtype() != dtype || l.v.dtype() != dtype {
                return Err(ModelError::Cache(format!(
                    "layer {} mixes dtypes",
                    first_layer + i
                )));
            }
        }
        if dims.len() != 3 || dims[1] != positions.len() {
            return Err(ModelError::Cache(format!(
                "tensors {dims:?} do not match {} positions",
                positions.len()
            )));
        }
        let max_next = positions.iter().max().map_or(0, |&p| p.saturating_add(1));
        let next_position = next_position.unwrap_or(max_next).max(max_next);
        let layers = if positions.is_empty() {
            Vec::new()
        } else {
            layers
        };
        Ok(KvCache {
            first_layer,
            num_layers,
            layers,
            positions,
            next_position,
        })
    }

    /// Number of cached tokens.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether no token is cached.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The first (absolute) layer index this cache covers.
    pub fn first_layer(&self) -> usize {
        self.first_layer
    }

    /// How many consecutive layers this cache covers.
    pub fn num_layers(&self) -> usize {
        self.num_layers
    }

    /// The absolute layer indices covered.
    pub fn layer_indices(&self) -> Range<usize> {
        self.first_layer..self.first_layer + self.num_layers
    }

    /// The absolute rotary position each cached token's key was computed at.
    pub fn positions(&self) -> &[u32] {
        &self.positions
    }

    /// The position the next forward step will use for its first token.
    pub fn next_position(&self) -> u32 {
        self.next_position
    }

    /// Moves where the next forward step starts (e.g. to leave room, or to align with a
    /// collaborator's sequence). Positions already cached are untouched.
    pub fn set_next_position(&mut self, position: u32) {
        self.next_position = position;
    }

    /// Keys and values at absolute layer `layer`; `None` when the cache is empty or does
    /// not cover that layer.
    pub fn layer(&self, layer: usize) -> Option<&LayerKv> {
        layer
            .checked_sub(self.first_layer)
            .and_then(|i| self.layers.get(i))
    }

    /// All layers in order (empty when no token is cached).
    pub fn layers(&self) -> &[LayerKv] {
        &self.layers
    }

    /// The dtype of the tensors, if any are held.
    pub fn dtype(&self) -> Option<DType> {
        self.layers.first().map(|l| l.k.dtype())
    }

    /// Number of scalars held (K and V, all layers): the payload size before encoding.
    pub fn num_elements(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.k.elem_count() + l.v.elem_count())
            .sum()
    }

    /// Bytes of tensor data held at the current dtype.
    pub fn size_bytes(&self) -> usize {
        self.dtype()
            .map_or(0, |d| self.num_elements() * d.size_in_bytes())
    }

    /// Keeps the tokens at `indices` (into this cache, in the order given; CHSA passes the
    /// Top-K indices sorted ascending). Positions travel with the tokens; `next_position`
    /// is kept. Differentiable (index_select).
    pub fn select_tokens(&self, indices: &[usize]) -> Result<KvCache> {
        if let Some(&bad) = indices.iter().find(|&&i| i >= self.len()) {
            return Err(ModelError::Cache(format!(
                "token index {bad} out of range for a cache of {} tokens",
                self.len()
            )));
        }
        let mut out = KvCache {
            layers: Vec::new(),
            positions: indices.iter().map(|&i| self.positions[i]).collect(),
            ..self.clone()
        };
        if indices.is_empty() {
            return Ok(out);
        }
        let idx: Vec<u32> = indices.iter().map(|&i| i as u32).collect();
        let device = self.layers[0].k.device().clone();
        let idx = Tensor::from_vec(idx, indices.len(), &device)?;
        out.layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(LayerKv {
                    k: l.k.index_select(&idx, 1)?,
                    v: l.v.index_select(&idx, 1)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(out)
    }

    /// Keeps the contiguous tokens `start .. start + len`.
    pub fn narrow_tokens(&self, start: usize, len: usize) -> Result<KvCache> {
        let end = start
            .checked_add(len)
            .filter(|&e| e <= self.len())
            .ok_or_else(|| {
                ModelError::Cache(format!(
                    "tokens {start}..{start}+{len} out of range for a cache of {} tokens",
                    self.len()
                ))
            })?;
        let mut out = KvCache {
            layers: Vec::new(),
            positions: self.positions[start..end].to_vec(),
            ..self.clone()
        };
        if len > 0 {
            out.layers = self
                .layers
                .iter()
                .map(|l| {
                    Ok(LayerKv {
                        k: l.k.narrow(1, start, len)?,
                        v: l.v.narrow(1, start, len)?,
                    })
                })
                .collect::<Result<_>>()?;
        }
        Ok(out)
    }

    /// Keeps the absolute layers `layers` (SSKD: `0..L_comm`). Must lie within this cache.
    pub fn layer_range(&self, layers: Range<usize>) -> Result<KvCache> {
        let covered = self.layer_indices();
        if layers.start < covered.start || layers.end > covered.end || layers.start >= layers.end {
            return Err(ModelError::Cache(format!(
                "layers {layers:?} are not a nonempty part of the cached layers {covered:?}"
            )));
        }
        let lo = layers.start - self.first_layer;
        let hi = layers.end - self.first_layer;
        Ok(KvCache {
            first_layer: layers.start,
            num_layers: layers.end - layers.start,
            layers: if self.layers.is_empty() {
                Vec::new()
            } else {
                self.layers[lo..hi].to_vec()
            },
            positions: self.positions.clone(),
            next_position: self.next_position,
        })
    }

    /// `[self ‖ other]` along the token axis (e.g. `[KV_salient ‖ KV_latent]`). Both must
    /// cover the same layers with the same head layout and dtype. Positions are appended
    /// as they are; `next_position` is the larger of the two.
    pub fn concat(&self, other: &KvCache) -> Result<KvCache> {
        let mut out = self.clone();
        out.extend(other)?;
        Ok(out)
    }

    /// Appends `other`'s tokens in place (see [`KvCache::concat`]).
    pub fn extend(&mut self, other: &KvCache) -> Result<()> {
        if self.layer_indices() != other.layer_indices() {
            return Err(ModelError::Cache(format!(
                "cannot join caches over layers {:?} and {:?}",
                self.layer_indices(),
                other.layer_indices()
            )));
        }
        self.next_position = self.next_position.max(other.next_position);
        if other.is_empty() {
            return Ok(());
        }
        if self.is_empty() {
            self.layers = other.layers.clone();
            self.positions = other.positions.clone();
            return Ok(());
        }
        if self.layers[0].heads_and_dim() != other.layers[0].heads_and_dim()
            || self.dtype() != other.dtype()
        {
            return Err(ModelError::Cache(format!(
                "cannot join caches of K {:?} {:?} and K {:?} {:?}",
                self.layers[0].k.dims(),
                self.dtype(),
                other.layers[0].k.dims(),
                other.dtype()
            )));
        }
        let joined = self
            .layers
            .iter()
            .zip(&other.layers)
            .map(|(a, b)| {
                Ok(LayerKv {
                    k: Tensor::cat(&[&a.k, &b.k], 1)?,
                    v: Tensor::cat(&[&a.v, &b.v], 1)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        self.layers = joined;
        self.positions.extend_from_slice(&other.positions);
        Ok(())
    }

    /// The same cache at another dtype (e.g. f16 for transmission, back to f32 on receipt).
    pub fn to_dtype(&self, dtype: DType) -> Result<KvCache> {
        let mut out = self.clone();
        out.layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(LayerKv {
                    k: l.k.to_dtype(dtype)?,
                    v: l.v.to_dtype(dtype)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(out)
    }

    /// The same values cut from the autograd graph.
    pub fn detach(&self) -> KvCache {
        let mut out = self.clone();
        out.layers = self
            .layers
            .iter()
            .map(|l| LayerKv {
                k: l.k.detach(),
                v: l.v.detach(),
            })
            .collect();
        out
    }

    /// Records one forward step: `joined` holds, per covered layer, the previous entries
    /// followed by the step's new ones (the attention already concatenated them).
    pub(crate) fn append_step(
        &mut self,
        joined: Vec<LayerKv>,
        positions: &[u32],
        next_position: u32,
    ) -> Result<()> {
        if joined.len() != self.num_layers {
            return Err(ModelError::Cache(format!(
                "step produced {} layers for a cache of {}",
                joined.len(),
                self.num_layers
            )));
        }
        self.layers = joined;
        self.positions.extend_from_slice(positions);
        self.next_position = next_position;
        Ok(())
    }
}

/// Keys and values received from a collaborator, injected at chosen layers only.
///
/// `per_layer[l]` (absolute layer index) holds `[num_key_value_heads, F_l, head_dim]` keys
/// and values, or `None` for no injection; layers past the end of the vector get none.
/// During attention at layer `l`, ego queries attend to `[ego cache ‖ foreign]`: the paper's
/// `KV_fused = [KV_ego ‖ P]` for `l ≤ L_comm`, the ego cache alone for deeper layers.
///
/// # Masking and positions
/// * Foreign tokens are fully visible to every ego query (no causal mask), and are never
///   written into the ego [`KvCache`]: pass the same `ForeignKv` to every later step that
///   should see it.
/// * Foreign keys keep the rotary phase they were computed with at the sender (its
///   absolute positions). Since RoPE scores depend only on `query position − key
///   position`, an ego query at position `m` sees a foreign token computed at sender
///   position `n` as if it sat at position `n` of the ego's own sequence. With the same
///   prompt layout on both vehicles, a collaborator's observation token `j` thus lands at
///   the same relative distance as the ego's own token `j`: the two are positionally
///   indistinguishable and differ only in content. A foreign token whose position is at or
///   beyond the ego query's would appear "in the future", which a causally trained model
///   never saw; [`crate::Model::reposition`] re-rotates a payload to other positions when
///   that matters.
/// * An empty `ForeignKv` (or entries with zero tokens) changes nothing, bit for bit.
#[derive(Clone, Debug, Default)]
pub struct ForeignKv {
    pub per_layer: Vec<Option<LayerKv>>,
}

impl ForeignKv {
    /// No injection anywhere.
    pub fn none() -> Self {
        ForeignKv::default()
    }

    /// Places `cache`'s layers at the absolute layers it covers (e.g. a received
    /// `P = KV_CHSA^(1:L_comm)`); an empty cache injects nothing.
    pub fn from_cache(cache: &KvCache) -> Self {
        let mut per_layer = vec![None; cache.first_layer() + cache.num_layers()];
        for (i, l) in cache.layers().iter().enumerate() {
            per_layer[cache.first_layer() + i] = Some(l.clone());
        }
        ForeignKv { per_layer }
    }

    /// Adds `other`'s tokens after this one's at each layer (several collaborators).
    pub fn merge(&mut self, other: &ForeignKv) -> Result<()> {
        if other.per_layer.len() > self.per_layer.len() {
            self.per_layer.resize(other.per_layer.len(), None);
        }
        for (mine, theirs) in self.per_layer.iter_mut().zip(&other.per_layer) {
            let Some(theirs) = theirs.as_ref().filter(|t| !t.is_empty()) else {
                continue;
            };
            *mine = Some(match mine.take().filter(|m| !m.is_empty()) {
                None => theirs.clone(),
                Some(m) => LayerKv::new(
                    Tensor::cat(&[&m.k, &theirs.k], 1)?,
                    Tensor::cat(&[&m.v, &theirs.v], 1)?,
                )?,
            });
        }
        Ok(())
    }

    /// The foreign keys/values at absolute layer `layer`, if any with at least one token.
    pub fn layer(&self, layer: usize) -> Option<&LayerKv> {
        self.per_layer
            .get(layer)
            .and_then(|l| l.as_ref())
            .filter(|l| !l.is_empty())
    }

    /// Whether no layer receives any token.
    pub fn is_empty(&self) -> bool {
        (0..self.per_layer.len()).all(|l| self.layer(l).is_none())
    }

    /// Foreign tokens injected at `layer` (0 when none).
    pub fn tokens_at(&self, layer: usize) -> usize {
        self.layer(layer).map_or(0, LayerKv::len)
    }
}
