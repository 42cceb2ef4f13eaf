//! What travels: the probe and ack headers, the payload's content (written once per send
//! buffer, then only its checked bytes per message), its CRC-32, the receiver's checks, and
//! the interleaved schedule of the latency part.

use std::collections::{HashMap, HashSet};

use laco_bus::ZeroCopySend;
use laco_bus::isolation::monotonic_ns;

use super::{BenchOptions, Touch};

pub(crate) const SEQ_STOP: u64 = u64::MAX;
pub(crate) const SEQ_READY: u64 = u64::MAX - 1;
/// Ends a sustained stream; its `len` is the number of messages sent.
pub(crate) const SEQ_END: u64 = u64::MAX - 2;

/// [`ProbeHeader::flags`]: the receiver reads every byte (CRC-32) instead of the checked bytes.
pub(crate) const FLAG_TOUCH_ALL: u32 = 1;

/// The byte every payload byte but the checked ones holds (without `write_payload`).
const FILL: u8 = 0xa5;

/// Header of a benchmark payload (a probe: not the runtime's `laco_proto::PayloadHeader`).
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("laco::bench::ProbeHeader/2")]
pub struct ProbeHeader {
    pub seq: u64,
    pub len: u64,
    pub send_ns: u64,
    /// The runtime codec's CRC-32 of the payload when `flags` asks the receiver to check it.
    pub crc: u32,
    /// Bit 0: touch every byte.
    pub flags: u32,
}

/// Header of a benchmark ack or report (the payload is empty).
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("laco::bench::AckHeader/2")]
pub struct AckHeader {
    pub seq: u64,
    /// The receiver's clock once it held (or had read) the payload; for a stream's report,
    /// its last payload.
    pub recv_ns: u64,
    /// Sustained report: payloads received.
    pub received: u64,
    /// Sustained report: sequence numbers skipped (overwritten in the subscriber's buffer).
    pub missed: u64,
    /// The receiver's number.
    pub index: u32,
    /// 1 when every payload's length, checked bytes (and CRC) were right.
    pub ok: u32,
}

/// The byte the checked bytes of message `seq` hold (every byte, with `write_payload`).
pub(crate) fn pattern(seq: u64) -> u8 {
    (seq as u8) ^ 0x5a
}

fn checked_positions(len: usize) -> [usize; 3] {
    [0, len / 2, len.saturating_sub(1)]
}

/// The runtime codec's CRC-32 over `body` (`laco_proto::PayloadHeader::seal`: crc32fast
/// over a fixed header and the body), as an agent checks every V2V payload.
pub(crate) fn payload_crc(body: &[u8]) -> u32 {
    let mut h = laco_proto::PayloadHeader::default();
    h.seal(body);
    h.checksum
}

/// Whether a received payload is message `seq`'s: its length and checked bytes and, with
/// `touch_all`, its CRC-32 over every byte against `crc`.
pub(crate) fn check_payload(payload: &[u8], seq: u64, len: u64, touch_all: bool, crc: u32) -> bool {
    let b = pattern(seq);
    let checked = payload.len() as u64 == len
        && payload.first().is_none_or(|&x| x == b)
        && payload.get(payload.len() / 2).is_none_or(|&x| x == b)
        && payload.last().is_none_or(|&x| x == b);
    checked && (!touch_all || payload_crc(payload) == crc)
}

/// What a receiver does with a message.
pub(crate) enum Taken {
    /// Send this ack (or report) back.
    Ack(AckHeader),
    /// Nothing to answer (a stream's payload).
    Nothing,
    /// The stop message: exit.
    Stop,
}

/// A peer's receiving side, for both parts: acks every latency payload; counts a stream's
/// payloads, skipped sequence numbers and bad ones, and reports at the stream's end.
pub(crate) struct Receiver {
    part: super::PeerPart,
    index: u32,
    last_seq: u64,
    received: u64,
    missed: u64,
    bad: u64,
    last_ns: u64,
}

impl Receiver {
    pub(crate) fn new(part: super::PeerPart, index: usize) -> Self {
        Receiver { part, index: index as u32, last_seq: 0, received: 0, missed: 0, bad: 0, last_ns: 0 }
    }

    /// Checks message `h` with its `payload` (read in place or from the socket).
    pub(crate) fn take(&mut self, h: &ProbeHeader, payload: &[u8]) -> Taken {
        match h.seq {
            SEQ_STOP => Taken::Stop,
            SEQ_END => {
                // `len` is how many the stream sent: a higher sequence number was never sent.
                let bad = self.bad + u64::from(self.last_seq > h.len);
                let a = AckHeader { seq: SEQ_END, recv_ns: self.last_ns, received: self.received, missed: self.missed, index: self.index, ok: (bad == 0) as u32 };
                *self = Receiver::new(self.part, self.index as usize);
                Taken::Ack(a)
            }
            seq => {
                let ok = check_payload(payload, seq, h.len, h.flags & FLAG_TOUCH_ALL != 0, h.crc);
                let now = monotonic_ns();
                if self.part == super::PeerPart::Latency {
                    return Taken::Ack(AckHeader { seq, recv_ns: now, index: self.index, ok: ok as u32, ..AckHeader::default() });
                }
                if seq <= self.last_seq {
                    self.bad += 1;
                } else {
                    self.missed += seq - self.last_seq - 1;
                    self.last_seq = seq;
                }
                self.bad += u64::from(!ok);
                self.received += 1;
                self.last_ns = now;
                Taken::Nothing
            }
        }
    }
}

/// What one send buffer holds, as far as the next message's content depends on it.
#[derive(Default)]
struct Slot {
    /// Bytes from the start known to hold [`FILL`] (but for `marked`).
    filled: usize,
    /// Positions holding an earlier message's checked byte.
    marked: Vec<usize>,
}

/// Writes each message's payload into its send buffer (an iceoryx2 slot, a socket frame):
/// with `write_payload` every byte is `pattern(seq)`; otherwise the buffer holds [`FILL`]
/// (written the first time the buffer is used at this length) but for the three checked
/// bytes, which hold `pattern(seq)`. Either way the content is a function of the length and
/// `pattern(seq)`, so its CRC is [`Crcs`]'s.
pub(crate) struct Producer {
    write_payload: bool,
    slots: HashMap<usize, Slot>,
}

impl Producer {
    pub(crate) fn new(write_payload: bool) -> Self {
        Producer { write_payload, slots: HashMap::new() }
    }

    /// Makes `buf` message `seq`'s payload.
    pub(crate) fn write(&mut self, buf: &mut [u8], seq: u64) {
        let b = pattern(seq);
        if self.write_payload {
            buf.fill(b);
            return;
        }
        let Some(_) = buf.len().checked_sub(1) else { return };
        let slot = self.slots.entry(buf.as_ptr() as usize).or_default();
        if slot.filled < buf.len() {
            buf.fill(FILL);
            slot.filled = buf.len();
            slot.marked.retain(|&p| p >= buf.len());
        } else {
            slot.marked.retain(|&p| {
                let inside = p < buf.len();
                if inside {
                    buf[p] = FILL;
                }
                !inside
            });
        }
        for p in checked_positions(buf.len()) {
            buf[p] = b;
            if !slot.marked.contains(&p) {
                slot.marked.push(p);
            }
        }
    }
}

/// The sender's CRC-32 of every payload content the run sends with touch `all`, computed
/// before anything is measured (on a scratch buffer, not the send buffers), so that sealing
/// costs the timed sender nothing and leaves no payload in its caches.
pub(crate) struct Crcs {
    write_payload: bool,
    table: HashMap<(usize, u8), u32>,
}

impl Crcs {
    /// The CRCs of the latency schedule's touching messages and, with `sustained`, of every
    /// pattern at each sustained size.
    pub(crate) fn prepare(opts: &BenchOptions, plans: &[Plan], sustained: bool) -> Crcs {
        let mut keys: HashSet<(usize, u8)> = HashSet::new();
        for (i, k) in schedule(plans).into_iter().enumerate() {
            if plans[k].touch == Touch::All {
                keys.insert((plans[k].size, pattern(i as u64 + 1)));
            }
        }
        if sustained {
            for &n in &opts.sustained_sizes {
                keys.extend((0..=255u8).map(|b| (n, b)));
            }
        }
        let mut by_len: HashMap<usize, Vec<u8>> = HashMap::new();
        for (n, b) in keys {
            by_len.entry(n).or_default().push(b);
        }
        let mut table = HashMap::new();
        for (n, bs) in by_len {
            let mut scratch = vec![FILL; n];
            for b in bs {
                table.insert((n, b), content_crc(&mut scratch, b, opts.write_payload));
            }
        }
        Crcs { write_payload: opts.write_payload, table }
    }

    /// The CRC-32 of message `seq`'s payload of `len` bytes (computed now if not prepared).
    pub(crate) fn get(&self, len: usize, seq: u64) -> u32 {
        let b = pattern(seq);
        match self.table.get(&(len, b)) {
            Some(&c) => c,
            None => content_crc(&mut vec![FILL; len], b, self.write_payload),
        }
    }
}

/// The CRC of the content [`Producer::write`] gives a buffer of `scratch.len()` (which holds
/// [`FILL`], and does again on return) for checked byte `b`.
fn content_crc(scratch: &mut [u8], b: u8, write_payload: bool) -> u32 {
    if scratch.is_empty() {
        return payload_crc(scratch);
    }
    if write_payload {
        scratch.fill(b);
        let c = payload_crc(scratch);
        scratch.fill(FILL);
        return c;
    }
    let pos = checked_positions(scratch.len());
    for p in pos {
        scratch[p] = b;
    }
    let c = payload_crc(scratch);
    for p in pos {
        scratch[p] = FILL;
    }
    c
}

/// One send buffer per payload size of a latency run's plans (`header` bytes and then the
/// payload), allocated once.
pub(crate) struct Frames(Vec<(usize, Vec<u8>)>);

impl Frames {
    pub(crate) fn new(plans: &[Plan], header: usize) -> Frames {
        let mut out: Vec<(usize, Vec<u8>)> = Vec::new();
        for p in plans {
            if !out.iter().any(|(n, _)| *n == p.size) {
                out.push((p.size, vec![0u8; header + p.size]));
            }
        }
        Frames(out)
    }

    /// The buffer of payload size `size`.
    pub(crate) fn get(&mut self, size: usize) -> Result<&mut Vec<u8>, super::BenchError> {
        self.0.iter_mut().find(|(n, _)| *n == size).map(|(_, f)| f).ok_or_else(|| super::BenchError::Options(format!("no buffer for size {size}")))
    }
}

/// One size and touch's share of a latency measurement.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Plan {
    pub(crate) size: usize,
    pub(crate) touch: Touch,
    pub(crate) warmup: usize,
    pub(crate) iters: usize,
}

/// The order in which a measurement sends its payloads (indexes into `plans`): the plans
/// interleaved, each spread evenly over the whole run, so that a change in the machine's
/// state (the scheduler moving the processes onto one CPU or apart changes the wake-up cost
/// several-fold on this kind of VM) affects every size and touch alike instead of whichever
/// ran at the time. Message `i` of the order has sequence number `i + 1`.
pub(crate) fn schedule(plans: &[Plan]) -> Vec<usize> {
    let totals: Vec<usize> = plans.iter().map(|p| p.warmup + p.iters).collect();
    let rounds = totals.iter().copied().max().unwrap_or(0);
    let mut done = vec![0usize; plans.len()];
    let mut order = Vec::with_capacity(totals.iter().sum());
    for r in 0..rounds {
        for (k, &total) in totals.iter().enumerate() {
            // Bresenham: by the end of round r, plan k has had (r + 1) * total / rounds turns.
            while done[k] < total && done[k] < (r + 1) * total / rounds {
                order.push(k);
                done[k] += 1;
            }
        }
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schedule_interleaves_plans_and_runs_each_exactly_its_count() {
        let plans = [
            Plan { size: 1, touch: Touch::None, warmup: 2, iters: 18 },
            Plan { size: 2, touch: Touch::All, warmup: 1, iters: 4 },
        ];
        let order = schedule(&plans);
        assert_eq!(order.iter().filter(|&&k| k == 0).count(), 20);
        assert_eq!(order.iter().filter(|&&k| k == 1).count(), 5);
        // The rare plan is spread out, not bunched at the start or the end.
        let pos: Vec<usize> = order.iter().enumerate().filter(|(_, k)| **k == 1).map(|(i, _)| i).collect();
        assert!(pos[0] < 6 && *pos.last().unwrap() > order.len() - 6, "{pos:?}");
    }

    #[test]
    fn produced_payloads_pass_the_checks_and_match_the_prepared_crcs() {
        for write_payload in [false, true] {
            let crcs = Crcs { write_payload, table: HashMap::new() };
            let mut p = Producer::new(write_payload);
            // One buffer used at several lengths, as an iceoryx2 slot is: stale checked
            // bytes of a longer or shorter use must not leak into the content.
            let mut buf = vec![0u8; 1000];
            for (seq, len) in [(1u64, 1000usize), (2, 10), (3, 1000), (4, 3), (5, 1), (6, 999), (7, 1000)] {
                p.write(&mut buf[..len], seq);
                let c = crcs.get(len, seq);
                assert!(check_payload(&buf[..len], seq, len as u64, true, c), "len {len} seq {seq}");
                assert!(!check_payload(&buf[..len], seq + 1, len as u64, false, c));
                assert!(!check_payload(&buf[..len], seq, len as u64, true, c ^ 1));
            }
        }
    }

    #[test]
    fn a_flipped_byte_anywhere_fails_the_touching_check_only() {
        let mut p = Producer::new(false);
        let mut buf = vec![0u8; 4096];
        p.write(&mut buf, 9);
        let c = payload_crc(&buf);
        buf[1234] ^= 0xff;
        assert!(check_payload(&buf, 9, 4096, false, c));
        assert!(!check_payload(&buf, 9, 4096, true, c));
    }
}
