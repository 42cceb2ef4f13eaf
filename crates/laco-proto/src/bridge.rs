//! What crosses between hosts when a run is split across iceoryx2 domains
//! (`laco run --hosts`): one frame per iceoryx2 sample, the sample's `#[repr(C)]` header
//! as its bytes (every header is `bytemuck::Pod`: no padding, any bytes a valid value)
//! and its body after it.
//!
//! | byte | field |
//! |---|---|
//! | 0 | kind: 0 link probe, 1 observation, 2 control, 3 permit, 4 V2V payload, 5 session |
//! | 1..5 | the vehicle (probe and session: the host), little-endian `u32` |
//! | 5.. | the header ([`ObsHeader`], [`ControlMsg`], [`PermitHeader`], [`PayloadHeader`]; none for a probe or a session) |
//! | then | the body (observations and payloads; the session's JSON; empty otherwise) |
//!
//! Frames travel on one Zenoh key per direction and host, so each direction keeps the
//! order in which its bridge sent them (`laco_runtime::bridge`).

use bytemuck::Pod;

use crate::payload::PayloadHeader;
use crate::wire::{ControlMsg, ObsHeader, PermitHeader};

/// One frame, borrowed from the bytes it was read from (or to be written). A frame lives
/// for one send or receive, so a permit's 10 KB header stays inline rather than boxed.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Copy, Debug)]
pub enum Frame<'a> {
    /// A bridge asking (host k) or answering (the hub) whether the link is up.
    Probe { host: u32 },
    Obs { vehicle: u32, header: ObsHeader, body: &'a [u8] },
    Ctrl { vehicle: u32, header: ControlMsg },
    Permit { vehicle: u32, header: PermitHeader },
    Payload { sender: u32, header: PayloadHeader, body: &'a [u8] },
    /// The hub's answer to host k's probe: the route's session, as JSON (a host that joins
    /// from another machine runs its agents from it).
    Session { host: u32, json: &'a [u8] },
}

/// Why bytes are not a frame.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("a bridge frame of {len} bytes is shorter than its 5-byte prefix")]
    Short { len: usize },
    #[error("a bridge frame of kind {kind} (known: 0 to 5)")]
    UnknownKind { kind: u8 },
    #[error("a bridge frame of kind {kind} has {len} bytes after its prefix; its header takes {header}")]
    Truncated { kind: &'static str, len: usize, header: usize },
    #[error("a bridge frame of kind {kind} carries {extra} bytes after its header, which has no body")]
    Trailing { kind: &'static str, extra: usize },
}

const PREFIX: usize = 5;

fn put<H: Pod>(kind: u8, id: u32, header: &H, body: &[u8]) -> Vec<u8> {
    let h = bytemuck::bytes_of(header);
    let mut out = Vec::with_capacity(PREFIX + h.len() + body.len());
    out.push(kind);
    out.extend_from_slice(&id.to_le_bytes());
    out.extend_from_slice(h);
    out.extend_from_slice(body);
    out
}

/// The header at the start of `rest` (copied: Zenoh's buffers need not be aligned) and
/// what follows it.
fn take<'a, H: Pod>(kind: &'static str, rest: &'a [u8]) -> Result<(H, &'a [u8]), FrameError> {
    let n = std::mem::size_of::<H>();
    if rest.len() < n {
        return Err(FrameError::Truncated { kind, len: rest.len(), header: n });
    }
    Ok((bytemuck::pod_read_unaligned(&rest[..n]), &rest[n..]))
}

fn no_body(kind: &'static str, rest: &[u8]) -> Result<(), FrameError> {
    if rest.is_empty() { Ok(()) } else { Err(FrameError::Trailing { kind, extra: rest.len() }) }
}

impl<'a> Frame<'a> {
    /// The frame's bytes.
    pub fn encode(&self) -> Vec<u8> {
        match self {
            Frame::Probe { host } => put(0, *host, &(), &[]),
            Frame::Obs { vehicle, header, body } => put(1, *vehicle, header, body),
            Frame::Ctrl { vehicle, header } => put(2, *vehicle, header, &[]),
            Frame::Permit { vehicle, header } => put(3, *vehicle, header, &[]),
            Frame::Payload { sender, header, body } => put(4, *sender, header, body),
            Frame::Session { host, json } => put(5, *host, &(), json),
        }
    }

    /// Reads a frame, checking its kind and lengths (the headers' fields are checked by
    /// whoever reads them, as for samples from this host).
    pub fn decode(bytes: &'a [u8]) -> Result<Frame<'a>, FrameError> {
        if bytes.len() < PREFIX {
            return Err(FrameError::Short { len: bytes.len() });
        }
        let id = u32::from_le_bytes([bytes[1], bytes[2], bytes[3], bytes[4]]);
        let rest = &bytes[PREFIX..];
        Ok(match bytes[0] {
            0 => {
                no_body("probe", rest)?;
                Frame::Probe { host: id }
            }
            1 => {
                let (header, body) = take("observation", rest)?;
                Frame::Obs { vehicle: id, header, body }
            }
            2 => {
                let (header, body) = take("control", rest)?;
                no_body("control", body)?;
                Frame::Ctrl { vehicle: id, header }
            }
            3 => {
                let (header, body) = take("permit", rest)?;
                no_body("permit", body)?;
                Frame::Permit { vehicle: id, header }
            }
            4 => {
                let (header, body) = take("payload", rest)?;
                Frame::Payload { sender: id, header, body }
            }
            5 => Frame::Session { host: id, json: rest },
            kind => return Err(FrameError::UnknownKind { kind }),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_reads_back_as_written() {
        let obs = ObsHeader { tick: 7, time_s: 0.35, vehicle: 1, active: 1, body_len: 3 };
        let mut permit = PermitHeader { tick: 7, vehicle: 1, count: 1, ..bytemuck::Zeroable::zeroed() };
        permit.entries[0].seq = 42;
        let ctrl = ControlMsg { tick: 7, vehicle: 1, steer: -0.25, ..ControlMsg::default() };
        let payload = PayloadHeader { sender: 0, tick: 6, seq: 5, body_len: 4, ..PayloadHeader::default() };
        let frames = [
            Frame::Probe { host: 2 }.encode(),
            Frame::Obs { vehicle: 1, header: obs, body: b"abc" }.encode(),
            Frame::Ctrl { vehicle: 1, header: ctrl }.encode(),
            Frame::Permit { vehicle: 1, header: permit }.encode(),
            Frame::Payload { sender: 0, header: payload, body: b"wxyz" }.encode(),
            Frame::Session { host: 1, json: b"{}" }.encode(),
        ];
        // Zenoh's buffers need not be aligned: read every frame at an odd offset.
        let shifted: Vec<Vec<u8>> = frames.iter().map(|f| [&[0u8][..], f].concat()).collect();
        let read: Vec<Frame> = shifted.iter().map(|f| Frame::decode(&f[1..]).unwrap()).collect();
        assert!(matches!(read[0], Frame::Probe { host: 2 }));
        assert!(matches!(read[1], Frame::Obs { vehicle: 1, header, body: b"abc" } if header.tick == 7 && header.time_s == 0.35));
        assert!(matches!(read[2], Frame::Ctrl { vehicle: 1, header } if header.steer == -0.25));
        assert!(matches!(read[3], Frame::Permit { vehicle: 1, header } if header.count == 1 && header.entries[0].seq == 42));
        assert!(matches!(read[4], Frame::Payload { sender: 0, header, body: b"wxyz" } if header == payload));
        assert!(matches!(read[5], Frame::Session { host: 1, json: b"{}" }));
    }

    #[test]
    fn malformed_frames_are_named() {
        assert_eq!(Frame::decode(&[1, 0]).unwrap_err(), FrameError::Short { len: 2 });
        assert_eq!(Frame::decode(&[9, 0, 0, 0, 0]).unwrap_err(), FrameError::UnknownKind { kind: 9 });
        assert_eq!(Frame::decode(&[9, 0, 0, 0, 0]).unwrap_err().to_string(), "a bridge frame of kind 9 (known: 0 to 5)");
        let e = Frame::decode(&[2, 0, 0, 0, 0, 1, 2]).unwrap_err();
        assert_eq!(e.to_string(), format!("a bridge frame of kind control has 2 bytes after its prefix; its header takes {}", std::mem::size_of::<ControlMsg>()));
        let mut permit = Frame::Permit { vehicle: 0, header: bytemuck::Zeroable::zeroed() }.encode();
        permit.push(0);
        assert_eq!(Frame::decode(&permit).unwrap_err(), FrameError::Trailing { kind: "permit", extra: 1 });
        assert_eq!(Frame::decode(&[0, 1, 0, 0, 0, 5]).unwrap_err(), FrameError::Trailing { kind: "probe", extra: 1 });
    }
}
