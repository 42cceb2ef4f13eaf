//! The versioned V2V payload format shared by every communication mode.
//!
//! A payload is a `#[repr(C)]` [`PayloadHeader`] (the iceoryx2 user header) followed by a
//! body written straight into the loaned sample. The header carries what the orchestrator
//! needs without touching the body (sender, tick, sequence, pose, size, generation time) and
//! what a receiver needs to check the body against its own model before building anything
//! from it (mode, dtype, layer / head / head-dim / token counts, position base, length,
//! checksum). A payload that fails any check is rejected and counted, never trusted.

use iceoryx2::prelude::ZeroCopySend;

use crate::mode::CommMode;

/// `LACO` in little-endian byte order.
pub const MAGIC: u32 = u32::from_le_bytes(*b"LACO");
pub const VERSION: u16 = 1;

/// Element type of the body.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u16)]
pub enum DType {
    /// Mode-specific records.
    Bytes = 0,
    F32 = 1,
    F16 = 2,
    U32 = 3,
}

impl DType {
    pub fn from_u16(v: u16) -> Option<DType> {
        [DType::Bytes, DType::F32, DType::F16, DType::U32].into_iter().find(|d| *d as u16 == v)
    }
    pub fn size(self) -> usize {
        match self {
            DType::Bytes => 1,
            DType::F16 => 2,
            DType::F32 | DType::U32 => 4,
        }
    }
}

/// The header of every V2V payload.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("laco::PayloadHeader/1")]
pub struct PayloadHeader {
    pub magic: u32,
    pub version: u16,
    /// A [`CommMode`].
    pub mode: u16,
    pub sender: u32,
    /// A [`DType`].
    pub dtype: u16,
    pub _pad0: u16,
    /// Tick during which the payload was produced.
    pub tick: u64,
    /// Sender-local sequence number, one per payload.
    pub seq: u64,
    /// Sender pose (x, y, yaw) in the world frame when it produced the payload.
    pub pose: [f64; 3],
    /// KV payloads: layers carried, starting at `first_layer`.
    pub layers: u16,
    pub first_layer: u16,
    pub kv_heads: u16,
    pub head_dim: u16,
    /// Tokens (or records) carried.
    pub tokens: u32,
    /// Position of the first carried token in the sender's sequence (rotary phase base).
    pub pos_base: u32,
    pub body_len: u64,
    /// CRC-32 of the header fields (this one and `sent_ns` excluded) and the body.
    pub checksum: u32,
    pub _pad1: u32,
    /// Time from starting to generate the payload to publishing it, nanoseconds.
    pub generation_ns: u64,
    /// Monotonic clock at publication (not covered by the checksum).
    pub sent_ns: u64,
}

/// Why a payload was rejected.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PayloadError {
    #[error("bad magic {0:#010x}")]
    Magic(u32),
    #[error("unsupported version {0} (this build reads {VERSION})")]
    Version(u16),
    #[error("unknown mode {0}")]
    Mode(u16),
    #[error("unknown dtype {0}")]
    DType(u16),
    #[error("body is {got} bytes, header says {expected}")]
    Length { expected: u64, got: u64 },
    #[error("checksum mismatch (header {expected:#010x}, computed {got:#010x})")]
    Checksum { expected: u32, got: u32 },
    #[error("{0}")]
    Content(String),
}

impl PayloadHeader {
    /// A header for `mode` from `sender`; counts default to zero.
    pub fn new(mode: CommMode, sender: u32, tick: u64, seq: u64, pose: [f64; 3], dtype: DType) -> Self {
        Self { magic: MAGIC, version: VERSION, mode: mode as u16, sender, dtype: dtype as u16, tick, seq, pose, ..Self::default() }
    }

    pub fn mode(&self) -> Option<CommMode> {
        CommMode::from_u16(self.mode)
    }

    fn digest(&self, body: &[u8]) -> u32 {
        let mut h = crc32fast::Hasher::new();
        for v in [self.magic, self.sender, self.tokens, self.pos_base] {
            h.update(&v.to_le_bytes());
        }
        for v in [self.version, self.mode, self.dtype, self.layers, self.first_layer, self.kv_heads, self.head_dim] {
            h.update(&v.to_le_bytes());
        }
        for v in [self.tick, self.seq, self.body_len, self.generation_ns] {
            h.update(&v.to_le_bytes());
        }
        for v in self.pose {
            h.update(&v.to_le_bytes());
        }
        h.update(body);
        h.finalize()
    }

    /// Sets the body length and checksum once the body is written.
    pub fn seal(&mut self, body: &[u8]) {
        self.body_len = body.len() as u64;
        self.checksum = self.digest(body);
    }

    /// Checks the header's own fields and the body against it.
    pub fn verify(&self, body: &[u8]) -> Result<CommMode, PayloadError> {
        if self.magic != MAGIC {
            return Err(PayloadError::Magic(self.magic));
        }
        if self.version != VERSION {
            return Err(PayloadError::Version(self.version));
        }
        let mode = self.mode().ok_or(PayloadError::Mode(self.mode))?;
        DType::from_u16(self.dtype).ok_or(PayloadError::DType(self.dtype))?;
        if self.body_len != body.len() as u64 {
            return Err(PayloadError::Length { expected: self.body_len, got: body.len() as u64 });
        }
        let got = self.digest(body);
        if got != self.checksum {
            return Err(PayloadError::Checksum { expected: self.checksum, got });
        }
        if !self.pose.iter().all(|v| v.is_finite()) {
            return Err(PayloadError::Content("sender pose is not finite".into()));
        }
        Ok(mode)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_payload_verifies_and_any_change_is_caught() {
        let body: Vec<u8> = (0..1000u32).map(|i| (i * 7) as u8).collect();
        let mut h = PayloadHeader::new(CommMode::Perception, 3, 42, 7, [1.0, 2.0, 0.5], DType::Bytes);
        h.tokens = 12;
        h.seal(&body);
        assert_eq!(h.verify(&body), Ok(CommMode::Perception));
        let mut flipped = body.clone();
        flipped[500] ^= 0xff;
        assert!(matches!(h.verify(&flipped), Err(PayloadError::Checksum { .. })));
        assert!(matches!(h.verify(&body[..999]), Err(PayloadError::Length { .. })));
        let mut h2 = h;
        h2.tick = 43;
        assert!(matches!(h2.verify(&body), Err(PayloadError::Checksum { .. })));
        let mut h3 = h;
        h3.magic = 0;
        assert_eq!(h3.verify(&body), Err(PayloadError::Magic(0)));
        let mut h4 = h;
        h4.mode = 99;
        assert_eq!(h4.verify(&body), Err(PayloadError::Mode(99)));
        // The publication time is outside the checksum.
        let mut h5 = h;
        h5.sent_ns = 123;
        assert!(h5.verify(&body).is_ok());
    }
}
