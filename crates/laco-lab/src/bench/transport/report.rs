//! The benchmark's rows, their JSON, and the text table with the ratios that matter.

use std::fmt::Write as _;

use super::{Touch, Transport, format_size, runtime_subscriber_buffer};

/// Which part of the benchmark a row belongs to (`part` in JSON).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Part {
    /// One message at a time, one-way latency to the last receiver.
    Latency,
    /// `copy_from_slice` in the parent: the memory-copy ceiling.
    Memcpy,
    /// The receivers' CRC-32 over a buffer in the parent: what the check itself costs.
    Crc32,
    /// A back-to-back stream: rate, and what the receivers got.
    Sustained,
}

/// One row. Every row has every field; those that do not apply to its part are null.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchRow {
    pub part: Part,
    /// `iceoryx2`, `uds` or `tcp`; `memcpy` or `crc32` for the ceilings.
    pub transport: &'static str,
    /// Payload (or copied buffer) bytes.
    pub bytes: usize,
    /// Receiver processes, each getting every message (1 for the ceilings).
    pub receivers: usize,
    /// How much the receivers read: `"none"` (the checked bytes) or `"all"` (every byte).
    pub touch: Touch,
    /// Latency: measured messages per plan; ceilings: timed samples.
    pub iters: Option<usize>,
    /// Latency: messages sent before the measured ones.
    pub warmup: Option<usize>,
    /// Latency: one-way to the last receiver; ceilings: one copy (or CRC). µs, median.
    pub p50_us: Option<f64>,
    /// As `p50_us`, 99th percentile.
    pub p99_us: Option<f64>,
    /// Latency: payload to every receiver and every ack back, median, µs.
    pub rtt_p50_us: Option<f64>,
    /// Latency and ceilings: bytes / p50. Sustained: bytes read per second, all receivers
    /// together. GiB/s.
    pub gib_per_s: Option<f64>,
    /// `gib_per_s` in MiB/s.
    pub mib_per_s: Option<f64>,
    /// Sustained: messages received per second, all receivers together.
    pub msgs_per_s: Option<f64>,
    /// Sustained: deliveries sent (messages published × receivers).
    pub sent: Option<u64>,
    /// Sustained: deliveries received, summed over the receivers (counted by them).
    pub received: Option<u64>,
    /// Sustained: `sent - received`, the messages receivers lost (iceoryx2: overwritten in
    /// a full subscriber buffer, seen as gaps in the sequence numbers).
    pub dropped: Option<u64>,
    /// Sustained: loans the iceoryx2 publisher was refused (not sent, not in `sent`).
    pub refused: Option<u64>,
}

impl BenchRow {
    /// A row of `part` with every measured field null.
    pub(crate) fn empty(part: Part, transport: &'static str, bytes: usize, receivers: usize, touch: Touch) -> BenchRow {
        BenchRow {
            part,
            transport,
            bytes,
            receivers,
            touch,
            iters: None,
            warmup: None,
            p50_us: None,
            p99_us: None,
            rtt_p50_us: None,
            gib_per_s: None,
            mib_per_s: None,
            msgs_per_s: None,
            sent: None,
            received: None,
            dropped: None,
            refused: None,
        }
    }

    /// Sets `gib_per_s` and `mib_per_s` from bytes per second.
    pub(crate) fn set_rate(&mut self, bytes_per_s: f64) {
        self.gib_per_s = Some(bytes_per_s / (1u64 << 30) as f64);
        self.mib_per_s = Some(bytes_per_s / (1u64 << 20) as f64);
    }
}

pub(crate) fn percentile(sorted: &[u64], p: f64) -> u64 {
    laco_common::stats::nearest_rank(sorted, p / 100.0).unwrap_or(0)
}

/// A latency row from the one-way and round-trip nanoseconds of one plan.
pub(crate) fn latency_row(t: Transport, bytes: usize, receivers: usize, touch: Touch, warmup: usize, mut one_way: Vec<u64>, mut rtt: Vec<u64>) -> BenchRow {
    one_way.sort_unstable();
    rtt.sort_unstable();
    let p50 = percentile(&one_way, 50.0) as f64 / 1e3;
    let mut row = BenchRow::empty(Part::Latency, t.as_str(), bytes, receivers, touch);
    row.iters = Some(one_way.len());
    row.warmup = Some(warmup);
    row.p50_us = Some(p50);
    row.p99_us = Some(percentile(&one_way, 99.0) as f64 / 1e3);
    row.rtt_p50_us = Some(percentile(&rtt, 50.0) as f64 / 1e3);
    row.set_rate(if p50 > 0.0 { bytes as f64 / (p50 * 1e-6) } else { 0.0 });
    row
}

const LATENCY_DOC: &str = "one-way: the last receiver's CLOCK_MONOTONIC once it holds (touch none) or has read (touch all) the whole payload minus the sender's CLOCK_MONOTONIC just before sending (payload production not timed); sizes and touches interleaved; the sender waits for every receiver's ack before the next message; GiB/s = bytes / p50";
const TOUCH_DOC: &str = "none: the receiver reads the first, middle and last byte (sockets still copy every byte into its buffer); all: it also computes the runtime codec's CRC-32 over every byte and checks it against the sender's";
const CEILING_DOC: &str = "in the parent process: memcpy = copy_from_slice between two buffers of the size, crc32 = the receivers' CRC-32 over one; p50/p99 per operation, GiB/s = bytes / p50";

fn sustained_doc(secs: f64) -> String {
    format!(
        "each size streamed back-to-back for {secs} s without waiting for acks, the receivers checking every byte (CRC-32) and every sequence number; sent/received/dropped count deliveries (messages x receivers), msgs/s and GiB/s are what all receivers together received per second, from the first send to the last receipt; iceoryx2: subscriber buffer {} (the runtime's), safe overflow (a full buffer loses its oldest sample: dropped); sockets: blocking writes (back-pressure: no drops, a lower rate)",
        runtime_subscriber_buffer()
    )
}

/// Every row, with what the numbers mean.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    pub results: Vec<BenchRow>,
    pub run_id: String,
    /// "once": each send buffer's payload is produced once, per message only the checked
    /// bytes change; "every_message": every byte is rewritten before each send.
    pub payload_write: &'static str,
    pub latency: &'static str,
    pub touch: &'static str,
    pub ceilings: &'static str,
    /// Null when the sustained part was skipped.
    pub sustained: Option<String>,
}

impl BenchReport {
    pub(crate) fn new(results: Vec<BenchRow>, run_id: String, write_payload: bool, sustained_secs: Option<f64>) -> BenchReport {
        BenchReport {
            results,
            run_id,
            payload_write: if write_payload { "every_message" } else { "once" },
            latency: LATENCY_DOC,
            touch: TOUCH_DOC,
            ceilings: CEILING_DOC,
            sustained: sustained_secs.map(sustained_doc),
        }
    }

    fn rows(&self, part: Part) -> impl Iterator<Item = &BenchRow> {
        self.results.iter().filter(move |r| r.part == part)
    }

    fn find(&self, part: Part, transport: &str, bytes: usize, receivers: usize, touch: Touch) -> Option<&BenchRow> {
        self.rows(part).find(|r| r.transport == transport && r.bytes == bytes && r.receivers == receivers && r.touch == touch)
    }

    /// A readable table per part, then the ratios that matter where the rows allow.
    pub fn table(&self) -> String {
        let f = |v: Option<f64>, prec: usize| v.map_or_else(|| "-".to_string(), |x| format!("{x:.prec$}"));
        let mut s = String::from("latency: one message at a time, one-way to the last receiver\n");
        let _ = writeln!(s, "{:<9} {:>8} {:>4} {:>5} {:>6} {:>10} {:>10} {:>11} {:>8}", "transport", "size", "recv", "touch", "iters", "p50 µs", "p99 µs", "rtt p50 µs", "GiB/s");
        for r in self.rows(Part::Latency) {
            let iters = r.iters.map_or_else(|| "-".into(), |n| n.to_string());
            let _ = writeln!(
                s,
                "{:<9} {:>8} {:>4} {:>5} {:>6} {:>10} {:>10} {:>11} {:>8}",
                r.transport,
                format_size(r.bytes),
                r.receivers,
                r.touch.as_str(),
                iters,
                f(r.p50_us, 1),
                f(r.p99_us, 1),
                f(r.rtt_p50_us, 1),
                f(r.gib_per_s, 3)
            );
        }
        let _ = writeln!(s, "latency: {LATENCY_DOC}\ntouch: {TOUCH_DOC}\npayload written: {}", self.payload_write);
        s += "\nceilings: memory copy and CRC-32 in the parent process\n";
        let _ = writeln!(s, "{:<9} {:>8} {:>6} {:>10} {:>10} {:>8}", "what", "size", "iters", "p50 µs", "p99 µs", "GiB/s");
        for r in self.rows(Part::Memcpy).chain(self.rows(Part::Crc32)) {
            let iters = r.iters.map_or_else(|| "-".into(), |n| n.to_string());
            let _ = writeln!(s, "{:<9} {:>8} {:>6} {:>10} {:>10} {:>8}", r.transport, format_size(r.bytes), iters, f(r.p50_us, 2), f(r.p99_us, 2), f(r.gib_per_s, 2));
        }
        if let Some(doc) = &self.sustained {
            s += "\nsustained: back-to-back streams, every byte read\n";
            let _ = writeln!(s, "{:<9} {:>8} {:>4} {:>10} {:>8} {:>9} {:>9} {:>9} {:>7}", "transport", "size", "recv", "msgs/s", "GiB/s", "sent", "received", "dropped", "refused");
            let n = |v: Option<u64>| v.map_or_else(|| "-".to_string(), |x| x.to_string());
            for r in self.rows(Part::Sustained) {
                let _ = writeln!(
                    s,
                    "{:<9} {:>8} {:>4} {:>10} {:>8} {:>9} {:>9} {:>9} {:>7}",
                    r.transport,
                    format_size(r.bytes),
                    r.receivers,
                    f(r.msgs_per_s, 0),
                    f(r.gib_per_s, 3),
                    n(r.sent),
                    n(r.received),
                    n(r.dropped),
                    n(r.refused)
                );
            }
            let _ = writeln!(s, "sustained: {doc}");
        }
        s += &self.ratios();
        s
    }

    /// `name: 1KiB 1.2x, 64KiB 3.4x` over the latency sizes where both p50s exist.
    fn ratio_line(&self, name: &str, num: impl Fn(usize) -> Option<f64>, den: impl Fn(usize) -> Option<f64>) -> Option<String> {
        let sizes = super::dedup(&self.rows(Part::Latency).map(|r| r.bytes).collect::<Vec<_>>());
        let parts: Vec<String> = sizes
            .iter()
            .filter_map(|&n| Some(format!("{} {:.2}x", format_size(n), num(n)? / den(n)?.max(1e-9))))
            .collect();
        (!parts.is_empty()).then(|| format!("{name}: {}\n", parts.join(", ")))
    }

    /// The ratios README quotes, each over every size the rows have.
    fn ratios(&self) -> String {
        let p50 = |t: &'static str, r: usize, touch: Touch| move |n: usize| self.find(Part::Latency, t, n, r, touch).and_then(|x| x.p50_us);
        let mut s = String::from("\nratios (p50):\n");
        let counts: Vec<usize> = self.rows(Part::Latency).map(|r| r.receivers).collect();
        let (lo, hi) = (counts.iter().copied().min().unwrap_or(1), counts.iter().copied().max().unwrap_or(1));
        let ice = Transport::Iceoryx2.as_str();
        let name = format!("iceoryx2 reading every byte / reading the checked bytes, {lo} receiver(s)");
        s += &self.ratio_line(&name, p50(ice, lo, Touch::All), p50(ice, lo, Touch::None)).unwrap_or_default();
        for t in [Transport::Uds, Transport::Tcp, Transport::Zenoh] {
            for touch in [Touch::All, Touch::None] {
                let name = format!("{t} / iceoryx2, touch {}, {lo} receiver(s)", touch.as_str());
                s += &self.ratio_line(&name, p50(t.as_str(), lo, touch), p50(ice, lo, touch)).unwrap_or_default();
            }
        }
        // What Zenoh (the engine between hosts) adds over a bare TCP connection.
        for touch in [Touch::All, Touch::None] {
            let name = format!("zenoh / tcp, touch {}, {lo} receiver(s)", touch.as_str());
            s += &self.ratio_line(&name, p50(Transport::Zenoh.as_str(), lo, touch), p50(Transport::Tcp.as_str(), lo, touch)).unwrap_or_default();
        }
        if hi > lo {
            for t in Transport::ALL {
                for touch in [Touch::None, Touch::All] {
                    let name = format!("{t} {hi} receivers / {lo}, touch {}", touch.as_str());
                    s += &self.ratio_line(&name, p50(t.as_str(), hi, touch), p50(t.as_str(), lo, touch)).unwrap_or_default();
                }
            }
        }
        s + &self.ceiling_ratios(lo)
    }

    /// Per size: the memcpy ceiling against the best touching transport (fewest receivers).
    fn ceiling_ratios(&self, receivers: usize) -> String {
        let mut s = String::new();
        for m in self.rows(Part::Memcpy) {
            let best = self
                .rows(Part::Latency)
                .filter(|r| r.bytes == m.bytes && r.receivers == receivers && r.touch == Touch::All)
                .filter_map(|r| Some((r.transport, r.gib_per_s?)))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let (Some((t, g)), Some(mg)) = (best, m.gib_per_s) else { continue };
            let crc = self.find(Part::Crc32, "crc32", m.bytes, 1, Touch::All).and_then(|r| r.gib_per_s);
            let crc = crc.map_or_else(String::new, |c| format!(", crc32 alone {c:.2} GiB/s"));
            let _ = writeln!(
                s,
                "at {}: memcpy {mg:.2} GiB/s{crc}; best touching delivery {t} {g:.3} GiB/s (memcpy / it: {:.2}x)",
                format_size(m.bytes),
                mg / g.max(1e-12)
            );
        }
        s
    }
}
