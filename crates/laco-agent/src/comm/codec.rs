//! The bodies of the model's payloads, written straight into the loaned iceoryx2 sample and
//! checked field by field against the receiver's own model before any tensor is built.
//!
//! Every body follows a [`PayloadHeader`] (laco-bus) whose counts describe it exactly:
//!
//! | mode | dtype | header counts | body (little endian) |
//! |---|---|---|---|
//! | `naive-kv`, `laco` | f32 / f16 | `layers` (from `first_layer` = 0), `kv_heads`, `head_dim`, `tokens`, `pos_base` = first position | `tokens` × u32 positions, then per layer K then V, each `[kv_heads, tokens, head_dim]` |
//! | `visual` | f32 / f16 | `tokens`, `head_dim` = hidden size | `[tokens, hidden]` projected observation tokens |
//! | `language` | u32 | `tokens` | word ids of the sender's reasoning text |
//!
//! A receiver accepts a body only if the mode is the run's, the dtype fits the mode, the
//! counts match its model (layers within its depth, its KV heads and head dim, its hidden
//! size, word ids of ordinary words of its vocabulary), the length is exactly what the
//! counts give, positions are increasing and below the model's context, and every float is
//! finite. Anything else is a [`PayloadError`]: counted by the agent, never a panic, never
//! a tensor.

use laco_proto::CommMode;
use laco_proto::payload::{DType as WireType, PayloadError, PayloadHeader};
use laco_model::candle_core::{DType, Device, Tensor};
use laco_model::vla::{SPECIALS, Vla};
use laco_model::{KvCache, LayerKv};

use laco_proto::WireDType;

/// Most tokens a KV or visual payload may carry.
pub const MAX_TOKENS: usize = 8192;
/// Most words a text payload may carry.
pub const MAX_WORDS: usize = 1024;

/// What a receiver needs to know of its own model to check a payload.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ModelShape {
    pub layers: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub hidden: usize,
    pub vocab: usize,
    pub max_positions: usize,
}

impl ModelShape {
    pub fn of(vla: &Vla) -> ModelShape {
        let c = vla.lm.config();
        ModelShape {
            layers: c.num_hidden_layers,
            kv_heads: c.num_key_value_heads,
            head_dim: c.head_dim,
            hidden: c.hidden_size,
            vocab: c.vocab_size,
            max_positions: c.max_position_embeddings,
        }
    }
}

/// A checked, decoded payload.
#[derive(Clone, Debug)]
pub enum Received {
    /// `naive-kv` / `laco`: the sender's cache, from layer 0, at the sender's positions.
    Kv(KvCache),
    /// `visual`: projected observation tokens `[n, hidden]` (f32).
    Visual(Tensor),
    /// `language`: word ids.
    Text(Vec<u32>),
}

/// What a sender puts on the wire (before encoding).
#[derive(Clone, Debug)]
pub enum Outgoing {
    Kv(KvCache),
    Visual(Tensor),
    Text(Vec<u32>),
}

fn wire_type(d: WireDType) -> WireType {
    match d {
        WireDType::F32 => WireType::F32,
        WireDType::F16 => WireType::F16,
    }
}

fn err(msg: impl Into<String>) -> PayloadError {
    PayloadError::Content(msg.into())
}

fn model_err(e: laco_model::ModelError) -> PayloadError {
    err(e.to_string())
}

/// Bytes of a KV body; `None` if the counts overflow.
pub fn kv_body_len(tokens: usize, layers: usize, kv_heads: usize, head_dim: usize, elem: usize) -> Option<usize> {
    let per = kv_heads.checked_mul(tokens)?.checked_mul(head_dim)?.checked_mul(elem)?;
    tokens.checked_mul(4)?.checked_add(per.checked_mul(2)?.checked_mul(layers)?)
}

/// The header and body size of `out` sent in `mode`, floats as `dtype`.
pub fn header_for(out: &Outgoing, mode: CommMode, dtype: WireDType, sender: u32, tick: u64, seq: u64, pose: [f64; 3]) -> Result<(PayloadHeader, usize), PayloadError> {
    match out {
        Outgoing::Kv(c) => {
            let first = c.layer(c.first_layer()).ok_or_else(|| err("an empty KV cache is not sent"))?;
            let (heads, dim) = (first.k.dims()[0], first.k.dims()[2]);
            let mut h = PayloadHeader::new(mode, sender, tick, seq, pose, wire_type(dtype));
            h.layers = u16::try_from(c.num_layers()).map_err(|_| err("too many layers"))?;
            h.first_layer = u16::try_from(c.first_layer()).map_err(|_| err("layer index too large"))?;
            h.kv_heads = u16::try_from(heads).map_err(|_| err("too many KV heads"))?;
            h.head_dim = u16::try_from(dim).map_err(|_| err("head dim too large"))?;
            h.tokens = c.len() as u32;
            h.pos_base = c.positions().first().copied().unwrap_or(0);
            let len = kv_body_len(c.len(), c.num_layers(), heads, dim, wire_type(dtype).size()).ok_or_else(|| err("payload too large"))?;
            Ok((h, len))
        }
        Outgoing::Visual(t) => {
            let (n, d) = t.dims2().map_err(|e| err(e.to_string()))?;
            let mut h = PayloadHeader::new(mode, sender, tick, seq, pose, wire_type(dtype));
            h.tokens = n as u32;
            h.head_dim = u16::try_from(d).map_err(|_| err("hidden size too large"))?;
            Ok((h, n * d * wire_type(dtype).size()))
        }
        Outgoing::Text(ids) => {
            let mut h = PayloadHeader::new(mode, sender, tick, seq, pose, WireType::U32);
            h.tokens = ids.len() as u32;
            Ok((h, ids.len() * 4))
        }
    }
}

/// Writes `floats` of `t` into `out` as `dtype`; returns the bytes written.
fn put_floats(t: &Tensor, dtype: WireType, out: &mut [u8]) -> Result<usize, PayloadError> {
    let mut at = 0;
    match dtype {
        WireType::F16 => {
            let v: Vec<half::f16> = t.to_dtype(DType::F16).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1()).map_err(|e| err(e.to_string()))?;
            let dst = out.get_mut(..v.len() * 2).ok_or_else(|| err("body buffer too small"))?;
            for (c, x) in dst.chunks_exact_mut(2).zip(&v) {
                c.copy_from_slice(&x.to_le_bytes());
            }
            at += v.len() * 2;
        }
        _ => {
            let v: Vec<f32> = t.to_dtype(DType::F32).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1()).map_err(|e| err(e.to_string()))?;
            let dst = out.get_mut(..v.len() * 4).ok_or_else(|| err("body buffer too small"))?;
            for (c, x) in dst.chunks_exact_mut(4).zip(&v) {
                c.copy_from_slice(&x.to_le_bytes());
            }
            at += v.len() * 4;
        }
    }
    Ok(at)
}

/// Writes the body of `out` into `body` (exactly the size [`header_for`] gave).
pub fn encode(out: &Outgoing, header: &PayloadHeader, body: &mut [u8]) -> Result<(), PayloadError> {
    let dtype = WireType::from_u16(header.dtype).ok_or(PayloadError::DType(header.dtype))?;
    let mut at = 0;
    match out {
        Outgoing::Kv(c) => {
            for &p in c.positions() {
                body.get_mut(at..at + 4).ok_or_else(|| err("body buffer too small"))?.copy_from_slice(&p.to_le_bytes());
                at += 4;
            }
            for l in c.layers() {
                at += put_floats(&l.k, dtype, &mut body[at..])?;
                at += put_floats(&l.v, dtype, &mut body[at..])?;
            }
        }
        Outgoing::Visual(t) => at += put_floats(t, dtype, body)?,
        Outgoing::Text(ids) => {
            for &id in ids {
                body.get_mut(at..at + 4).ok_or_else(|| err("body buffer too small"))?.copy_from_slice(&id.to_le_bytes());
                at += 4;
            }
        }
    }
    if at != body.len() {
        return Err(err(format!("wrote {at} of {} body bytes", body.len())));
    }
    Ok(())
}

/// Reads `n` floats of `dtype` from `bytes` (exactly `n` × size), refusing non-finite ones.
fn get_floats(bytes: &[u8], dtype: WireType, what: &str) -> Result<Vec<f32>, PayloadError> {
    let v: Vec<f32> = match dtype {
        WireType::F32 => bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        WireType::F16 => bytes.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        other => return Err(err(format!("{what}: dtype {other:?} is not a float type"))),
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(err(format!("{what}: value {i} is not finite")));
    }
    Ok(v)
}

/// A body whose header has been read: its mode is the run's, its dtype known and its
/// length the header's. A mode's [`super::modes::ModelMode::decode`] checks the rest.
pub struct Body<'a> {
    pub header: &'a PayloadHeader,
    pub bytes: &'a [u8],
    pub dtype: WireType,
    /// The header's token (or word) count.
    pub tokens: usize,
}

impl Body<'_> {
    /// Refuses a body whose length is not the `expected` one its counts give.
    fn expect_len(&self, expected: Option<usize>) -> Result<(), PayloadError> {
        match expected {
            Some(e) if e == self.bytes.len() => Ok(()),
            Some(e) => Err(PayloadError::Length { expected: e as u64, got: self.bytes.len() as u64 }),
            None => Err(err("counts overflow")),
        }
    }
}

/// Checks `body` (already verified against `header`'s length and checksum by
/// [`PayloadHeader::verify`]) against the receiver's model and decodes it: the header here,
/// the rest by the run's mode ([`super::modes`]).
pub fn decode(header: &PayloadHeader, body: &[u8], expect: CommMode, shape: &ModelShape, device: &Device) -> Result<Received, PayloadError> {
    let mode = header.mode().ok_or(PayloadError::Mode(header.mode))?;
    if mode != expect {
        return Err(err(format!("a {mode} payload in a {expect} run")));
    }
    let dtype = WireType::from_u16(header.dtype).ok_or(PayloadError::DType(header.dtype))?;
    if header.body_len != body.len() as u64 {
        return Err(PayloadError::Length { expected: header.body_len, got: body.len() as u64 });
    }
    let kind = super::modes::for_mode(mode).ok_or_else(|| err(format!("mode {mode} carries no model payload")))?;
    kind.decode(&Body { header, bytes: body, dtype, tokens: header.tokens as usize }, shape, device)
}

/// A KV body (`naive-kv`, `laco`): from layer 0, the model's KV heads and head dim, at
/// most its depth, strictly increasing positions inside its context, finite floats.
pub fn decode_kv(b: &Body, shape: &ModelShape, device: &Device) -> Result<Received, PayloadError> {
    let (header, body, dtype, tokens) = (b.header, b.bytes, b.dtype, b.tokens);
    if !matches!(dtype, WireType::F32 | WireType::F16) {
        return Err(err(format!("KV payload in dtype {dtype:?}")));
    }
    let (layers, heads, dim) = (header.layers as usize, header.kv_heads as usize, header.head_dim as usize);
    if header.first_layer != 0 {
        return Err(err(format!("KV payload starts at layer {}, not 0", header.first_layer)));
    }
    if layers == 0 || layers > shape.layers {
        return Err(err(format!("KV payload of {layers} layers for a model of {}", shape.layers)));
    }
    if heads != shape.kv_heads || dim != shape.head_dim {
        return Err(err(format!("KV payload of {heads} heads × {dim} dims, the model has {} × {}", shape.kv_heads, shape.head_dim)));
    }
    if tokens == 0 || tokens > MAX_TOKENS {
        return Err(err(format!("KV payload of {tokens} tokens (1 to {MAX_TOKENS})")));
    }
    b.expect_len(kv_body_len(tokens, layers, heads, dim, dtype.size()))?;
    let positions: Vec<u32> = body[..tokens * 4].chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    if positions[0] != header.pos_base {
        return Err(err(format!("first position {} but pos_base {}", positions[0], header.pos_base)));
    }
    if positions.windows(2).any(|w| w[1] <= w[0]) {
        return Err(err("positions are not strictly increasing"));
    }
    if positions[tokens - 1] as usize >= shape.max_positions {
        return Err(err(format!("position {} beyond the model's context of {}", positions[tokens - 1], shape.max_positions)));
    }
    let per = heads * tokens * dim * dtype.size();
    let mut at = tokens * 4;
    let mut out = Vec::with_capacity(layers);
    let mut tensor = |what: String| -> Result<Tensor, PayloadError> {
        let v = get_floats(&body[at..at + per], dtype, &what)?;
        at += per;
        Tensor::from_vec(v, (heads, tokens, dim), device).map_err(|e| err(e.to_string()))
    };
    for l in 0..layers {
        let k = tensor(format!("layer {l} K"))?;
        let v = tensor(format!("layer {l} V"))?;
        out.push(LayerKv::new(k, v).map_err(model_err)?);
    }
    Ok(Received::Kv(KvCache::from_layers(0, out, positions, None).map_err(model_err)?))
}

/// A visual body: tokens of the model's hidden width, finite floats.
pub fn decode_visual(b: &Body, shape: &ModelShape, device: &Device) -> Result<Received, PayloadError> {
    let (dtype, tokens) = (b.dtype, b.tokens);
    if !matches!(dtype, WireType::F32 | WireType::F16) {
        return Err(err(format!("visual payload in dtype {dtype:?}")));
    }
    if b.header.head_dim as usize != shape.hidden {
        return Err(err(format!("visual tokens of width {}, the model's is {}", b.header.head_dim, shape.hidden)));
    }
    if tokens == 0 || tokens > MAX_TOKENS {
        return Err(err(format!("visual payload of {tokens} tokens (1 to {MAX_TOKENS})")));
    }
    b.expect_len(tokens.checked_mul(shape.hidden).and_then(|n| n.checked_mul(dtype.size())))?;
    let v = get_floats(b.bytes, dtype, "visual tokens")?;
    Ok(Received::Visual(Tensor::from_vec(v, (tokens, shape.hidden), device).map_err(|e| err(e.to_string()))?))
}

/// A text body: ordinary words of the model's vocabulary, at most [`MAX_WORDS`].
pub fn decode_text(b: &Body, shape: &ModelShape) -> Result<Received, PayloadError> {
    let (dtype, tokens) = (b.dtype, b.tokens);
    if dtype != WireType::U32 {
        return Err(err(format!("text payload in dtype {dtype:?}")));
    }
    if tokens > MAX_WORDS {
        return Err(err(format!("text payload of {tokens} words (at most {MAX_WORDS})")));
    }
    b.expect_len(tokens.checked_mul(4))?;
    let ids: Vec<u32> = b.bytes.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    if let Some(&bad) = ids.iter().find(|&&id| (id as usize) < SPECIALS.len() || id as usize >= shape.vocab) {
        return Err(err(format!("word id {bad} is not an ordinary word of the vocabulary")));
    }
    Ok(Received::Text(ids))
}
