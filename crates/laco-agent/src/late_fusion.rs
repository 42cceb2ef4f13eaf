//! Late fusion (perception sharing): the payload body is the list of objects the sender's
//! sensor detects, and the receiving driver treats them as if it had detected them.
//! A non-VLA reference for the communication modes.
//!
//! Body layout: records of [`RECORD_BYTES`] little-endian bytes, one per object:
//!
//! | bytes | field |
//! |---|---|
//! | 0 | actor kind (1 CAV, 2 vehicle, 3 walker) |
//! | 1 | class (0 vehicle, 1 pedestrian, 2 cyclist) |
//! | 2 | flags (bit 0: hazard lights; bit 1: waiting at a stop line) |
//! | 3 | distance from the nearest carriageway, decimetres, 0..=250 ([`ObjectState::kerb_m`]; 255: none, vehicles) |
//! | 4..8 | actor index (u32) |
//! | 8..16, 16..24 | x, y (f64, world frame) |
//! | 24..28 | yaw (f32) |
//! | 28..32, 32..36 | velocity x, y (f32) |
//! | 36..40, 40..44 | length, width (f32) |
//! | 44..48 | lane (u32, `u32::MAX` for none) |
//! | 48..52 | arc length on the lane (f32) |
//! | 52..56 | waiting since, seconds (f32; used when flag bit 1 is set) |
//!
//! Positions are in the world frame, so they mean the same thing to every receiver.
//!
//! A receiver turns what arrived into its own object list with [`merge`]: itself dropped
//! (a collaborator detects the receiver too), duplicates merged (its own detection of an
//! object wins over a collaborator's, the first collaborator's over later ones), nearest
//! first from the receiver. The rule-based expert tracks that list; the driving model
//! (`laco run --comm perception --driver model`) reads it as its own object tokens, so
//! every field a token measures from the ego (distance, rank) is computed by the receiver.

use laco_proto::CommMode;
use laco_proto::payload::{DType, PayloadHeader};
use laco_sim::actors::{ActorClass, ActorRef, ObjectState};
use laco_sim::geom::Pose2;

pub const RECORD_BYTES: usize = 56;
/// Byte 3 of a record for an object with no kerb distance.
const NO_KERB: u8 = 255;

/// Why a late-fusion body was rejected.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("body of {0} bytes is not a whole number of {RECORD_BYTES}-byte records")]
    Length(usize),
    #[error("header says {header} records, body holds {body}")]
    Count { header: u32, body: usize },
    #[error("record {index}: {what}")]
    Record { index: usize, what: String },
}

/// Bytes needed for `n` records.
pub fn body_len(n: usize) -> usize {
    n * RECORD_BYTES
}

/// Writes the records of `objects` into `out` (exactly `body_len(objects.len())` bytes).
pub fn encode(objects: &[ObjectState], out: &mut [u8]) {
    for (o, rec) in objects.iter().zip(out.chunks_exact_mut(RECORD_BYTES)) {
        let (kind, index) = match o.id {
            ActorRef::Cav(i) => (1u8, i),
            ActorRef::Vehicle(i) => (2, i),
            ActorRef::Walker(i) => (3, i),
            ActorRef::Static(i) => (4, i),
        };
        let class = match o.class {
            ActorClass::Vehicle => 0u8,
            ActorClass::Pedestrian => 1,
            ActorClass::Cyclist => 2,
            ActorClass::Static => 3,
        };
        let flags = (o.hazard_lights as u8) | ((o.waiting_since.is_some() as u8) << 1);
        rec[0] = kind;
        rec[1] = class;
        rec[2] = flags;
        rec[3] = o.kerb_m.map_or(NO_KERB, |d| (d.clamp(0.0, laco_sim::actors::KERB_RANGE_M) * 10.0).round() as u8);
        rec[4..8].copy_from_slice(&index.to_le_bytes());
        rec[8..16].copy_from_slice(&o.pose.x.to_le_bytes());
        rec[16..24].copy_from_slice(&o.pose.y.to_le_bytes());
        rec[24..28].copy_from_slice(&(o.pose.yaw as f32).to_le_bytes());
        rec[28..32].copy_from_slice(&(o.velocity[0] as f32).to_le_bytes());
        rec[32..36].copy_from_slice(&(o.velocity[1] as f32).to_le_bytes());
        rec[36..40].copy_from_slice(&(o.size[0] as f32).to_le_bytes());
        rec[40..44].copy_from_slice(&(o.size[1] as f32).to_le_bytes());
        let (lane, s) = o.lane.map_or((u32::MAX, 0.0), |(l, s)| (l as u32, s as f32));
        rec[44..48].copy_from_slice(&lane.to_le_bytes());
        rec[48..52].copy_from_slice(&s.to_le_bytes());
        rec[52..56].copy_from_slice(&(o.waiting_since.unwrap_or(0.0) as f32).to_le_bytes());
    }
}

/// The receiver `me` at `ego`'s object list: its `own` detections and the `shared` ones of
/// its collaborators, without itself, each object once (own first, then in `shared`'s
/// order), nearest first from `ego` (ties: own before shared, then the order above).
pub fn merge(own: &[ObjectState], shared: &[ObjectState], me: ActorRef, ego: laco_sim::geom::Vec2) -> Vec<ObjectState> {
    let mut seen = std::collections::BTreeSet::new();
    let mut out: Vec<ObjectState> = own.iter().chain(shared).filter(|o| o.id != me && seen.insert(o.id)).copied().collect();
    // A stable sort keeps "own before shared" among equal distances.
    out.sort_by(|a, b| (a.pos() - ego).norm().total_cmp(&(b.pos() - ego).norm()));
    out
}

/// A header for a late-fusion payload of `n` records.
pub fn header(sender: u32, tick: u64, seq: u64, pose: &Pose2, n: usize) -> PayloadHeader {
    let mut h = PayloadHeader::new(CommMode::Perception, sender, tick, seq, [pose.x, pose.y, pose.yaw], DType::Bytes);
    h.tokens = n as u32;
    h
}

fn f32_at(b: &[u8], i: usize) -> f32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[i..i + 4]);
    f32::from_le_bytes(a)
}
fn f64_at(b: &[u8], i: usize) -> f64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[i..i + 8]);
    f64::from_le_bytes(a)
}
fn u32_at(b: &[u8], i: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[i..i + 4]);
    u32::from_le_bytes(a)
}

/// Decodes and checks every record; `lanes` is the receiver's lane count (lane ids must exist).
pub fn decode(header: &PayloadHeader, body: &[u8], lanes: usize) -> Result<Vec<ObjectState>, DecodeError> {
    if body.len() % RECORD_BYTES != 0 {
        return Err(DecodeError::Length(body.len()));
    }
    let n = body.len() / RECORD_BYTES;
    if header.tokens as usize != n {
        return Err(DecodeError::Count { header: header.tokens, body: n });
    }
    let mut out = Vec::with_capacity(n);
    for (index, rec) in body.chunks_exact(RECORD_BYTES).enumerate() {
        let bad = |what: &str| DecodeError::Record { index, what: what.to_string() };
        let idx = u32_at(rec, 4);
        let id = match rec[0] {
            1 => ActorRef::Cav(idx),
            2 => ActorRef::Vehicle(idx),
            3 => ActorRef::Walker(idx),
            4 => ActorRef::Static(idx),
            k => return Err(bad(&format!("unknown actor kind {k}"))),
        };
        let class = match rec[1] {
            0 => ActorClass::Vehicle,
            1 => ActorClass::Pedestrian,
            2 => ActorClass::Cyclist,
            3 => ActorClass::Static,
            c => return Err(bad(&format!("unknown class {c}"))),
        };
        if rec[2] & !0b11 != 0 {
            return Err(bad("reserved bits set"));
        }
        let kerb_m = match rec[3] {
            NO_KERB => None,
            d if d <= 250 => Some(d as f64 / 10.0),
            d => return Err(bad(&format!("kerb distance {d} dm is past 250"))),
        };
        let (x, y) = (f64_at(rec, 8), f64_at(rec, 16));
        let floats = [f32_at(rec, 24), f32_at(rec, 28), f32_at(rec, 32), f32_at(rec, 36), f32_at(rec, 40), f32_at(rec, 48), f32_at(rec, 52)];
        if !(x.is_finite() && y.is_finite() && floats.iter().all(|v| v.is_finite())) {
            return Err(bad("non-finite value"));
        }
        let (len, wid) = (floats[3] as f64, floats[4] as f64);
        if !(len > 0.0 && len < 30.0 && wid > 0.0 && wid < 10.0) {
            return Err(bad("implausible size"));
        }
        if x.abs() > 1e5 || y.abs() > 1e5 || floats[1].abs() > 100.0 || floats[2].abs() > 100.0 {
            return Err(bad("position or velocity out of bounds"));
        }
        let lane_id = u32_at(rec, 44);
        let lane = match lane_id {
            u32::MAX => None,
            l if (l as usize) < lanes => Some((l as usize, floats[5] as f64)),
            l => return Err(bad(&format!("lane {l} does not exist"))),
        };
        out.push(ObjectState {
            id,
            class,
            pose: Pose2::new(x, y, floats[0] as f64),
            velocity: [floats[1] as f64, floats[2] as f64],
            size: [len, wid],
            lane,
            intent: None,
            hazard_lights: rec[2] & 1 != 0,
            waiting_since: (rec[2] & 2 != 0).then_some(floats[6] as f64),
            threat: None,
            kerb_m,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Vec<ObjectState> {
        vec![
            ObjectState {
                id: ActorRef::Walker(4),
                class: ActorClass::Pedestrian,
                pose: Pose2::new(10.5, -3.25, 1.0),
                velocity: [0.5, -1.0],
                size: [0.6, 0.6],
                lane: None,
                intent: Some(7),
                hazard_lights: false,
                waiting_since: None,
                threat: Some([1.0, 2.0]),
                kerb_m: Some(1.3),
            },
            ObjectState {
                id: ActorRef::Vehicle(9),
                class: ActorClass::Vehicle,
                pose: Pose2::new(-50.0, 12.0, -0.5),
                velocity: [3.0, 0.0],
                size: [4.6, 2.0],
                lane: Some((12, 33.5)),
                intent: None,
                hazard_lights: true,
                waiting_since: Some(4.5),
                threat: None,
                kerb_m: None,
            },
        ]
    }

    #[test]
    fn records_round_trip_without_ground_truth_fields() {
        let objs = sample();
        let mut body = vec![0u8; body_len(objs.len())];
        encode(&objs, &mut body);
        let mut h = header(1, 5, 9, &Pose2::default(), objs.len());
        h.seal(&body);
        let back = decode(&h, &body, 100).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[0].id, ActorRef::Walker(4));
        assert!((back[0].pose.x - 10.5).abs() < 1e-12);
        assert_eq!(back[0].intent, None, "intent is not observable");
        assert_eq!(back[0].threat, None, "ground truth is never sent");
        assert_eq!(back[1].lane, Some((12, 33.5)));
        assert!(back[1].hazard_lights);
        assert_eq!(back[1].waiting_since, Some(4.5));
        assert_eq!((back[0].kerb_m, back[1].kerb_m), (Some(1.3), None), "the kerb distance travels, to the decimetre");
    }

    #[test]
    fn bad_records_are_rejected() {
        let objs = sample();
        let mut body = vec![0u8; body_len(objs.len())];
        encode(&objs, &mut body);
        let h = header(1, 5, 9, &Pose2::default(), objs.len());
        assert!(matches!(decode(&h, &body[..100], 100), Err(DecodeError::Length(100))));
        assert!(matches!(decode(&h, &body, 10), Err(DecodeError::Record { index: 1, .. })), "lane 12 unknown to a 10-lane map");
        let mut b = body.clone();
        b[8..16].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(matches!(decode(&h, &b, 100), Err(DecodeError::Record { index: 0, .. })));
        let mut b = body.clone();
        b[0] = 9;
        assert!(decode(&h, &b, 100).is_err());
        let mut b = body.clone();
        b[3] = 251;
        assert!(matches!(decode(&h, &b, 100), Err(DecodeError::Record { index: 0, .. })), "a kerb distance past 25 m");
        let mut h2 = h;
        h2.tokens = 3;
        assert!(matches!(decode(&h2, &body, 100), Err(DecodeError::Count { .. })));
    }

    fn at(id: ActorRef, x: f64, y: f64) -> ObjectState {
        ObjectState { id, pose: Pose2::new(x, y, 0.0), ..sample()[1] }
    }

    #[test]
    fn merge_drops_the_receiver_and_merges_duplicates_nearest_first() {
        use laco_sim::geom::Vec2;
        let me = ActorRef::Cav(0);
        let own = [at(ActorRef::Vehicle(1), 30.0, 0.0), at(ActorRef::Walker(2), 10.0, 0.0)];
        // Collaborator 1 sees the receiver, the same vehicle 1 (slightly elsewhere: its
        // own measurement), and a walker hidden from the receiver.
        let from_1 = [at(me, 0.0, 0.0), at(ActorRef::Vehicle(1), 30.5, 0.2), at(ActorRef::Walker(7), 20.0, 5.0)];
        // Collaborator 2 sees walker 7 too, and collaborator 1 itself.
        let from_2 = [at(ActorRef::Walker(7), 20.2, 5.1), at(ActorRef::Cav(1), 50.0, 0.0)];
        let shared: Vec<ObjectState> = from_1.iter().chain(&from_2).copied().collect();
        let merged = merge(&own, &shared, me, Vec2::new(0.0, 0.0));
        let ids: Vec<ActorRef> = merged.iter().map(|o| o.id).collect();
        assert_eq!(ids, [ActorRef::Walker(2), ActorRef::Walker(7), ActorRef::Vehicle(1), ActorRef::Cav(1)], "nearest first, self dropped, each once");
        assert_eq!(merged[2].pose.x, 30.0, "the receiver's own detection of a shared object wins");
        assert_eq!(merged[1].pose.x, 20.0, "the first collaborator's detection wins over a later one");
        // Seen from elsewhere, the order follows the receiver.
        let far = merge(&own, &shared, me, Vec2::new(60.0, 0.0));
        assert_eq!(far[0].id, ActorRef::Cav(1));
        assert!(merge(&[], &[at(me, 1.0, 1.0)], me, Vec2::zeros()).is_empty());
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut state = 0x1234_5678_9abc_def0u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..20_000 {
            let n = (next() % 4) as usize;
            let len = if next() % 3 == 0 { (next() % 300) as usize } else { body_len(n) };
            let body: Vec<u8> = (0..len).map(|_| next() as u8).collect();
            let mut h = header(0, 0, 0, &Pose2::default(), n);
            h.tokens = (next() % 5) as u32;
            let _ = decode(&h, &body, 200);
        }
    }
}
