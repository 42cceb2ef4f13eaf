//! Payload delivery between processes: iceoryx2 (zero-copy slice + event wake-up through a
//! WaitSet, as the runtime uses it) against a Unix domain socket and TCP loopback (both
//! copying: a length prefix and the bytes written, read back into a buffer), and, on request
//! (`--transports ...,zenoh`), Zenoh over TCP loopback ([`zenoh_link`]): the engine a scene
//! split across hosts would use, and what a message costs there.
//!
//! The parent spawns peer processes (the caller says how: [`PeerCommand`]) and measures three
//! parts, each a row kind of the [`BenchReport`] ([`Part`]):
//!
//! - **latency**: for each transport and receiver count ([`BenchOptions::receivers`]: that
//!   many peers, each receiving every message), payloads are sent one at a time, the sizes
//!   (and, with [`TouchChoice::Both`], the two ways of reading) interleaved and each spread
//!   over the whole run. Every peer receives each payload fully, checks it, and answers with
//!   a tiny ack over the same transport; the parent waits for every peer's ack before the
//!   next payload. The first tenth of each plan's messages (2 to 200) are warm-up. One-way
//!   latency is the LAST receiver's `CLOCK_MONOTONIC` once it holds (touch `none`) or has
//!   read (touch `all`) the whole payload minus the parent's `CLOCK_MONOTONIC` taken just
//!   before sending (one clock for all processes of a host, so no RTT/2 guess); the round
//!   trip is the parent's clock from before the send to the last ack's arrival.
//! - **memcpy** (and **crc32**): in the parent, `copy_from_slice` of a buffer of each size,
//!   and the receivers' CRC-32 over one: the memory-copy ceiling a touching receiver is
//!   measured against, and the cost of the check itself.
//! - **sustained**: per transport, for 1 receiver and the largest fan-out, the parent
//!   publishes each of [`BenchOptions::sustained_sizes`] back-to-back for
//!   [`BenchOptions::sustained_secs`] without waiting; the receivers read every byte, and
//!   count by sequence number what they got, so no loss is silent. iceoryx2 uses the
//!   runtime's subscriber buffer ([`runtime_subscriber_buffer`]) with safe overflow: a
//!   receiver that falls behind loses the oldest queued samples (counted as dropped); the
//!   sockets block the writer instead (back-pressure: no drops, a lower rate).
//!
//! Touching: with touch `none` (as before this option existed) the iceoryx2 peer reads only
//! the checked bytes (first, middle, last) in place, and the socket peers read every byte
//! into a buffer (the copy) and check the same bytes. With touch `all` every peer also
//! computes the runtime codec's CRC-32 (`laco_proto::PayloadHeader::seal`, crc32fast) over
//! the whole payload, in place for iceoryx2, and compares it with the one the sender put in
//! the header: the read cannot be optimised away, and a corrupt delivery is an error.
//!
//! Producing the payload is not timed. By default each send buffer (each iceoryx2 sample
//! slot, each socket's send buffer) gets its whole payload written once, and per message
//! only the header and the three checked bytes change; the sender's CRC of each content is
//! computed before any message is sent (on a scratch buffer), so the sender never reads the
//! payload while measuring. With [`BenchOptions::write_payload`] every byte is rewritten
//! before each send, for every transport; the clock still starts after the write, but the
//! delivery then runs with the caches full of the freshly written payload.
//!
//! Percentiles are nearest-rank over the measured iterations.

mod ceiling;
mod payload;
mod process;
mod report;
mod shm;
mod socket;
mod zenoh_link;

use std::ffi::OsString;
use std::io;
use std::path::PathBuf;
use std::time::Duration;

use laco_bus::error::BusError;
use laco_bus::isolation::{Run, RunGuard, RunId, RunNode};

pub use payload::{AckHeader, ProbeHeader};
pub use report::{BenchReport, BenchRow, Part};

use payload::{Crcs, Plan};

/// The sizes the latency part uses unless told otherwise: 1 KiB, 64 KiB, 1 MiB, 8 MiB, 16 MiB.
pub const DEFAULT_SIZES: [usize; 5] = [1 << 10, 64 << 10, 1 << 20, 8 << 20, 16 << 20];
/// The sustained part's sizes unless told otherwise: the runtime's payloads (LACO ~14 KB,
/// visual ~19 KB, naive-kv ~210 KB) and 1 MiB.
pub const DEFAULT_SUSTAINED_SIZES: [usize; 4] = [14_000, 19_000, 210_000, 1 << 20];
/// Receiver counts unless told otherwise: one, and the others of a 4- and an 8-vehicle scene.
pub const DEFAULT_RECEIVERS: [usize; 3] = [1, 3, 7];
/// Most receivers (peer processes) of one measurement.
pub const MAX_RECEIVERS: usize = 16;
/// Seconds of each sustained stream unless told otherwise.
pub const DEFAULT_SUSTAINED_SECS: f64 = 2.0;
/// Longest sustained stream accepted.
pub const MAX_SUSTAINED_SECS: f64 = 600.0;

/// How long a peer or the parent waits for the other side before giving up.
const IDLE_TIMEOUT: Duration = Duration::from_secs(30);
/// Socket read/write timeout: how often a blocked socket call checks for Ctrl-C.
const POLL_SOCKET: Duration = Duration::from_millis(250);

/// Errors of the benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Bus(#[from] BusError),
    /// A benchmark argument (transport, size, list) that cannot be used.
    #[error("{0}")]
    Argument(String),
    #[error("{transport}: {what}")]
    Io {
        transport: Transport,
        what: String,
        #[source]
        source: io::Error,
    },
    #[error("{transport}: {what}")]
    Protocol { transport: Transport, what: String },
    #[error("{transport}: timed out after {secs} s waiting for {what}")]
    Timeout { transport: Transport, what: String, secs: u64 },
    #[error("{transport}: the peer process {what}")]
    Peer { transport: Transport, what: String },
    #[error("interrupted (SIGINT/SIGTERM)")]
    Interrupted,
    #[error("invalid benchmark options: {0}")]
    Options(String),
}

/// The transports compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    Iceoryx2,
    Uds,
    Tcp,
    /// Zenoh 1.x over TCP loopback (measured only when asked for).
    Zenoh,
}

impl Transport {
    /// What `laco bench throughput` measures unless `--transports` says otherwise.
    pub const DEFAULT: [Transport; 3] = [Transport::Iceoryx2, Transport::Uds, Transport::Tcp];
    pub const ALL: [Transport; 4] = [Transport::Iceoryx2, Transport::Uds, Transport::Tcp, Transport::Zenoh];

    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Uds => "uds",
            Transport::Tcp => "tcp",
            Transport::Zenoh => "zenoh",
        }
    }
}

impl std::fmt::Display for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Transport {
    type Err = BenchError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "iceoryx2" => Ok(Transport::Iceoryx2),
            "uds" => Ok(Transport::Uds),
            "tcp" => Ok(Transport::Tcp),
            "zenoh" => Ok(Transport::Zenoh),
            other => Err(BenchError::Argument(format!("unknown transport {other:?} (expected iceoryx2, uds, tcp or zenoh)"))),
        }
    }
}

/// How much of each payload a receiver reads (a row's `touch`, `"none"` or `"all"` in JSON).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Touch {
    /// Only the checked bytes (first, middle, last); a socket receiver still copies every
    /// byte into its buffer.
    None,
    /// Every byte: the CRC-32 over the whole payload, checked against the sender's.
    All,
}

impl Touch {
    pub fn as_str(self) -> &'static str {
        match self {
            Touch::None => "none",
            Touch::All => "all",
        }
    }
}

/// Which [`Touch`] the latency part measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TouchChoice {
    None,
    All,
    /// Every latency row once with each, interleaved in one schedule.
    Both,
}

impl TouchChoice {
    /// The touches measured, in row order.
    pub fn touches(self) -> &'static [Touch] {
        match self {
            TouchChoice::None => &[Touch::None],
            TouchChoice::All => &[Touch::All],
            TouchChoice::Both => &[Touch::None, Touch::All],
        }
    }
}

impl std::str::FromStr for TouchChoice {
    type Err = BenchError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "none" => Ok(TouchChoice::None),
            "all" => Ok(TouchChoice::All),
            "both" => Ok(TouchChoice::Both),
            other => Err(BenchError::Argument(format!("unknown touch {other:?} (expected none, all or both)"))),
        }
    }
}

/// Parses a size such as `1KiB`, `64KiB`, `16MiB`, `14KB` (1000 B), `1MB` (10^6 B), `512B`
/// or `4096` (bytes).
pub fn parse_size(s: &str) -> Result<usize, BenchError> {
    size_of(s).map_err(BenchError::Argument)
}

fn size_of(s: &str) -> Result<usize, String> {
    let t = s.trim();
    let split = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    if num.is_empty() {
        return Err(format!("invalid size {s:?}: expected a number followed by B, KB, KiB, MB or MiB (e.g. 64KiB)"));
    }
    let n: usize = num.parse().map_err(|_| format!("invalid size {s:?}: {num:?} is not a number"))?;
    let mult = match unit.trim() {
        "" | "B" => 1,
        "KB" => 1000,
        "KiB" => 1 << 10,
        "MB" => 1_000_000,
        "MiB" => 1 << 20,
        other => return Err(format!("invalid size {s:?}: unknown unit {other:?} (use B, KB, KiB, MB or MiB)")),
    };
    let bytes = n.checked_mul(mult).ok_or_else(|| format!("invalid size {s:?}: too large"))?;
    if bytes == 0 {
        return Err(format!("invalid size {s:?}: must be at least 1 byte"));
    }
    Ok(bytes)
}

/// Parses a comma-separated list of sizes (see [`parse_size`]).
pub fn parse_sizes(s: &str) -> Result<Vec<usize>, BenchError> {
    let sizes = s.split(',').filter(|p| !p.trim().is_empty()).map(parse_size).collect::<Result<Vec<_>, _>>()?;
    if sizes.is_empty() {
        return Err(BenchError::Argument(format!("invalid sizes {s:?}: no size given")));
    }
    Ok(sizes)
}

/// Parses a comma-separated list of receiver counts, each 1 to [`MAX_RECEIVERS`].
pub fn parse_receivers(s: &str) -> Result<Vec<usize>, BenchError> {
    let mut out = Vec::new();
    for p in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let n: usize = p.parse().map_err(|_| BenchError::Argument(format!("invalid receiver count {p:?}: not a whole number")))?;
        if n == 0 || n > MAX_RECEIVERS {
            return Err(BenchError::Argument(format!("invalid receiver count {p:?}: must be 1 to {MAX_RECEIVERS}")));
        }
        out.push(n);
    }
    if out.is_empty() {
        return Err(BenchError::Argument(format!("invalid receiver counts {s:?}: no count given")));
    }
    Ok(out)
}

/// Parses a duration in seconds: finite, 0 to [`MAX_SUSTAINED_SECS`].
pub fn parse_secs(s: &str) -> Result<f64, BenchError> {
    let v: f64 = s.trim().parse().map_err(|_| BenchError::Argument(format!("invalid seconds {s:?}: not a number")))?;
    if !v.is_finite() || !(0.0..=MAX_SUSTAINED_SECS).contains(&v) {
        return Err(BenchError::Argument(format!("invalid seconds {s:?}: must be 0 to {MAX_SUSTAINED_SECS}")));
    }
    Ok(v)
}

/// `1024` → `1KiB`, `14000` → `14KB`, `1536` → `1536B`.
pub fn format_size(bytes: usize) -> String {
    if bytes >= 1 << 20 && bytes % (1 << 20) == 0 {
        format!("{}MiB", bytes >> 20)
    } else if bytes >= 1 << 10 && bytes % (1 << 10) == 0 {
        format!("{}KiB", bytes >> 10)
    } else if bytes >= 1000 && bytes % 1000 == 0 {
        format!("{}KB", bytes / 1000)
    } else {
        format!("{bytes}B")
    }
}

/// Measured iterations per size and touch when not given: 128 MiB worth, between 50 and
/// 400 (a latency run has transports × receiver counts × touches of them; the default run
/// takes about a minute and a half on a 2-vCPU VM).
pub fn default_iters(size: usize) -> usize {
    ((128usize << 20) / size.max(1)).clamp(50, 400)
}

fn warmup_for(iters: usize) -> usize {
    (iters / 10).clamp(2, 200)
}

/// The iceoryx2 subscriber buffer of the runtime's V2V channels with the default channel
/// (`max_held_payloads + 2`, held = the 2 s expiry in 10 Hz ticks + 2), used by the
/// sustained part.
pub fn runtime_subscriber_buffer() -> usize {
    let channel = laco_runtime::orchestrator::channel::ChannelConfig::default();
    laco_runtime::orchestrator::max_held(&channel, laco_sim::world::Timing::default().tick_s()) + 2
}

/// How to start a peer: `program args... --run-id ID --transport T --part P --index K
/// --receivers N [--connect ADDR]`.
#[derive(Debug, Clone)]
pub struct PeerCommand {
    pub program: PathBuf,
    pub args: Vec<OsString>,
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Latency payload sizes.
    pub sizes: Vec<usize>,
    /// Measured iterations per size and touch; `None` for [`default_iters`].
    pub iters: Option<usize>,
    pub transports: Vec<Transport>,
    /// How the latency part's receivers read the payload.
    pub touch: TouchChoice,
    /// Receiver counts of the latency part; the sustained part uses 1 and the largest.
    pub receivers: Vec<usize>,
    /// Seconds of each sustained stream; 0 skips the sustained part.
    pub sustained_secs: f64,
    pub sustained_sizes: Vec<usize>,
    /// Rewrite every payload byte before each send (every transport), instead of producing
    /// each buffer once and changing only the checked bytes per message. The clock still
    /// starts after the write; what changes is the cache state the delivery runs in (on the
    /// 2-core VM this was written on, writing 8 MiB into any buffer, payload or not, made
    /// the next iceoryx2 send ~40 µs slower: a cost of producing, not of delivering).
    pub write_payload: bool,
    pub peer: PeerCommand,
}

impl BenchOptions {
    /// The defaults, with `peer` to start the peers.
    pub fn new(peer: PeerCommand) -> Self {
        BenchOptions {
            sizes: DEFAULT_SIZES.to_vec(),
            iters: None,
            transports: Transport::DEFAULT.to_vec(),
            touch: TouchChoice::Both,
            receivers: DEFAULT_RECEIVERS.to_vec(),
            sustained_secs: DEFAULT_SUSTAINED_SECS,
            sustained_sizes: DEFAULT_SUSTAINED_SIZES.to_vec(),
            write_payload: false,
            peer,
        }
    }

    /// The options checked, lists without repeats (first occurrence kept).
    fn validated(&self) -> Result<BenchOptions, BenchError> {
        let bad = |m: &str| Err(BenchError::Options(m.to_string()));
        if self.sizes.is_empty() || self.sizes.contains(&0) {
            return bad("--sizes: give at least one size of at least 1 byte");
        }
        if self.iters == Some(0) {
            return bad("--iters must be at least 1");
        }
        if self.transports.is_empty() {
            return bad("--transports: give at least one transport");
        }
        if self.receivers.is_empty() || self.receivers.iter().any(|&r| r == 0 || r > MAX_RECEIVERS) {
            return Err(BenchError::Options(format!("--receivers: give counts of 1 to {MAX_RECEIVERS}")));
        }
        if !self.sustained_secs.is_finite() || !(0.0..=MAX_SUSTAINED_SECS).contains(&self.sustained_secs) {
            return Err(BenchError::Options(format!("--sustained-secs must be 0 to {MAX_SUSTAINED_SECS}")));
        }
        if self.sustained_secs > 0.0 && (self.sustained_sizes.is_empty() || self.sustained_sizes.contains(&0)) {
            return bad("--sustained-sizes: give at least one size of at least 1 byte");
        }
        Ok(BenchOptions {
            sizes: dedup(&self.sizes),
            transports: dedup(&self.transports),
            receivers: dedup(&self.receivers),
            sustained_sizes: dedup(&self.sustained_sizes),
            ..self.clone()
        })
    }

    /// The sustained part's receiver counts: 1 and the largest of [`BenchOptions::receivers`].
    pub fn sustained_receivers(&self) -> Vec<usize> {
        let max = self.receivers.iter().copied().max().unwrap_or(1);
        if max > 1 { vec![1, max] } else { vec![1] }
    }

    /// The latency part's plans: each size with each touch.
    fn plans(&self) -> Vec<Plan> {
        let mut out = Vec::new();
        for &size in &self.sizes {
            let iters = self.iters.unwrap_or_else(|| default_iters(size));
            for &touch in self.touch.touches() {
                out.push(Plan { size, touch, warmup: warmup_for(iters), iters });
            }
        }
        out
    }
}

fn dedup<T: PartialEq + Copy>(v: &[T]) -> Vec<T> {
    let mut out = Vec::new();
    for &x in v {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

/// Runs the benchmark in a fresh run of its own, whose iceoryx2 files are removed at the end
/// however it ends; every peer process is reaped.
pub fn run_bench(opts: &BenchOptions) -> Result<BenchReport, BenchError> {
    let opts = &opts.validated()?;
    let plans = opts.plans();
    let sustained = opts.sustained_secs > 0.0;
    let crcs = Crcs::prepare(opts, &plans, sustained);
    let mut ceiling_sizes = opts.sizes.clone();
    if sustained {
        ceiling_sizes = dedup(&[ceiling_sizes, opts.sustained_sizes.clone()].concat());
    }
    let guard = RunGuard::generate()?;
    let run = guard.run().clone();
    let results = {
        let node = run.node("bench")?;
        // Installs iceoryx2's SIGINT/SIGTERM capture, so Ctrl-C ends the bench through its
        // cleanup instead of killing it with the run's files left behind.
        let _ = node.termination_requested();
        let mut rows = ceiling::rows(&ceiling_sizes, &node)?;
        for &t in &opts.transports {
            for &r in &opts.receivers {
                rows.extend(latency(&node, t, r, opts, &plans, &crcs)?);
            }
        }
        if sustained {
            for &t in &opts.transports {
                for r in opts.sustained_receivers() {
                    rows.extend(sustain(&node, t, r, opts, &crcs)?);
                }
            }
        }
        rows
    };
    let cleanup = guard.cleanup()?;
    if cleanup.alive_nodes > 0 {
        tracing::warn!("benchmark run {} ended with {} live nodes", run.id(), cleanup.alive_nodes);
    }
    let sustained_secs = if sustained { Some(opts.sustained_secs) } else { None };
    Ok(BenchReport::new(results, run.id().to_string(), opts.write_payload, sustained_secs))
}

fn latency(node: &RunNode, t: Transport, r: usize, opts: &BenchOptions, plans: &[Plan], crcs: &Crcs) -> Result<Vec<BenchRow>, BenchError> {
    match t {
        Transport::Iceoryx2 => shm::latency(node, r, opts, plans, crcs),
        Transport::Uds | Transport::Tcp => socket::latency(node, t, r, opts, plans, crcs),
        Transport::Zenoh => zenoh_link::latency(node, r, opts, plans, crcs),
    }
}

fn sustain(node: &RunNode, t: Transport, r: usize, opts: &BenchOptions, crcs: &Crcs) -> Result<Vec<BenchRow>, BenchError> {
    match t {
        Transport::Iceoryx2 => shm::sustained(node, r, opts, crcs),
        Transport::Uds | Transport::Tcp => socket::sustained(node, t, r, opts, crcs),
        Transport::Zenoh => zenoh_link::sustained(node, r, opts, crcs),
    }
}

/// Runs `round_trip(plan, seq)` (which sends message `seq` and returns the one-way and
/// round-trip nanoseconds) in the interleaved order of [`payload::schedule`] and summarises
/// each plan, skipping its warm-up.
fn measure(
    t: Transport,
    receivers: usize,
    plans: &[Plan],
    mut round_trip: impl FnMut(&Plan, u64) -> Result<(u64, u64), BenchError>,
) -> Result<Vec<BenchRow>, BenchError> {
    let mut one_way: Vec<Vec<u64>> = plans.iter().map(|p| Vec::with_capacity(p.iters)).collect();
    let mut rtt: Vec<Vec<u64>> = plans.iter().map(|p| Vec::with_capacity(p.iters)).collect();
    let mut count = vec![0usize; plans.len()];
    for (i, k) in payload::schedule(plans).into_iter().enumerate() {
        let (ow, rt) = round_trip(&plans[k], i as u64 + 1)?;
        count[k] += 1;
        if count[k] > plans[k].warmup {
            one_way[k].push(ow);
            rtt[k].push(rt);
        }
    }
    Ok(plans
        .iter()
        .zip(one_way.into_iter().zip(rtt))
        .map(|(p, (ow, rt))| report::latency_row(t, p.size, receivers, p.touch, p.warmup, ow, rt))
        .collect())
}

/// One message's one-way latency (to the last receiver) and round trip from every
/// receiver's ack; a receiver that got a wrong payload, or acked another message, is an error.
fn judge(t: Transport, size: usize, seq: u64, t0: u64, t1: u64, acks: &[AckHeader]) -> Result<(u64, u64), BenchError> {
    let mut last = t0;
    for a in acks {
        if a.seq != seq {
            return Err(BenchError::Protocol { transport: t, what: format!("ack for {} instead of {seq}", a.seq) });
        }
        if a.ok != 1 {
            let who = if acks.len() > 1 { format!(" {} of {}", a.index + 1, acks.len()) } else { String::new() };
            return Err(BenchError::Protocol { transport: t, what: format!("the peer{who} got a corrupted payload {seq} of {size} bytes") });
        }
        last = last.max(a.recv_ns);
    }
    Ok((last - t0, t1.saturating_sub(t0)))
}

/// A sustained row from the number of messages sent (each to every receiver), the loans
/// refused, the stream's first send and every receiver's report.
fn sustained_row(t: Transport, bytes: usize, sent: u64, refused: Option<u64>, start_ns: u64, reports: &[AckHeader]) -> Result<BenchRow, BenchError> {
    let receivers = reports.len();
    let mut received = 0u64;
    let mut last = start_ns;
    for a in reports {
        let who = if receivers > 1 { format!(" {} of {receivers}", a.index + 1) } else { String::new() };
        if a.ok != 1 {
            return Err(BenchError::Protocol { transport: t, what: format!("the peer{who} got corrupted or out-of-order payloads of {bytes} bytes") });
        }
        if a.received > sent || a.received + a.missed > sent {
            let what = format!("the peer{who} counted {} received and {} skipped of {sent} sent", a.received, a.missed);
            return Err(BenchError::Protocol { transport: t, what });
        }
        received += a.received;
        last = last.max(a.recv_ns);
    }
    let deliveries = sent * receivers as u64;
    let secs = (last - start_ns) as f64 / 1e9;
    let mut row = BenchRow::empty(Part::Sustained, t.as_str(), bytes, receivers, Touch::All);
    row.sent = Some(deliveries);
    row.received = Some(received);
    row.dropped = Some(deliveries - received);
    row.refused = refused.or(Some(0));
    row.msgs_per_s = Some(if secs > 0.0 { received as f64 / secs } else { 0.0 });
    row.set_rate(if secs > 0.0 { (received as f64 * bytes as f64) / secs } else { 0.0 });
    Ok(row)
}

/// Which part a peer serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerPart {
    /// Acks every payload.
    Latency,
    /// Counts a stream and reports at its end.
    Sustained,
}

impl PeerPart {
    pub fn as_str(self) -> &'static str {
        match self {
            PeerPart::Latency => "latency",
            PeerPart::Sustained => "sustained",
        }
    }
}

impl std::str::FromStr for PeerPart {
    type Err = BenchError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "latency" => Ok(PeerPart::Latency),
            "sustained" => Ok(PeerPart::Sustained),
            other => Err(BenchError::Argument(format!("unknown part {other:?} (expected latency or sustained)"))),
        }
    }
}

/// What a peer process is told on its command line.
#[derive(Debug, Clone)]
pub struct PeerArgs {
    pub run_id: RunId,
    pub transport: Transport,
    pub part: PeerPart,
    /// This peer's number among the measurement's receivers, 0-based.
    pub index: usize,
    /// Receivers of the measurement (names the iceoryx2 channels).
    pub receivers: usize,
    /// The Unix socket path, TCP address or Zenoh locator to connect to (all but iceoryx2).
    pub connect: Option<String>,
}

/// A peer's side: joins the parent's run and answers payloads until told to stop.
pub fn run_peer(args: &PeerArgs) -> Result<(), BenchError> {
    if args.receivers == 0 || args.receivers > MAX_RECEIVERS || args.index >= args.receivers {
        return Err(BenchError::Options(format!("peer {} of {} receivers", args.index, args.receivers)));
    }
    let run = Run::new(args.run_id.clone())?;
    let node = run.node(&format!("bench-peer-{}", args.index))?;
    let _ = node.termination_requested();
    match args.transport {
        Transport::Iceoryx2 => shm::peer(&node, args),
        t => {
            let addr = args.connect.as_deref().ok_or_else(|| BenchError::Options(format!("--connect is required for {t}")))?;
            if t == Transport::Zenoh { zenoh_link::peer(&node, args, addr) } else { socket::peer(&node, t, args, addr) }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_units() {
        assert_eq!(parse_size("1KiB").ok(), Some(1024));
        assert_eq!(parse_size("16MiB").ok(), Some(16 << 20));
        assert_eq!(parse_size("512B").ok(), Some(512));
        assert_eq!(parse_size("4096").ok(), Some(4096));
        assert_eq!(parse_size("14KB").ok(), Some(14_000));
        assert_eq!(parse_size("2MB").ok(), Some(2_000_000));
        assert_eq!(parse_sizes("1KiB,64KiB").unwrap(), vec![1024, 65536]);
        for bad in ["", "KiB", "1kb", "1 GiB", "0", "-5", "1.5MiB"] {
            let e = parse_size(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("{bad:?}")), "{e}");
        }
        assert!(parse_sizes("1KiB,abc").unwrap_err().to_string().contains("\"abc\""));
    }

    #[test]
    fn sizes_format() {
        assert_eq!(format_size(1024), "1KiB");
        assert_eq!(format_size(8 << 20), "8MiB");
        assert_eq!(format_size(1000), "1KB");
        assert_eq!(format_size(210_000), "210KB");
        assert_eq!(format_size(1001), "1001B");
    }

    #[test]
    fn receiver_counts_touch_and_seconds_parse_or_say_why_not() {
        assert_eq!(parse_receivers("1,3,7").unwrap(), vec![1, 3, 7]);
        for bad in ["", ",", "0", "17", "x", "-1", "1.5"] {
            assert!(parse_receivers(bad).is_err(), "{bad:?} accepted");
        }
        assert!(parse_receivers("17").unwrap_err().to_string().contains("1 to 16"));
        assert_eq!("both".parse::<TouchChoice>().unwrap().touches(), &[Touch::None, Touch::All]);
        assert!("some".parse::<TouchChoice>().unwrap_err().to_string().contains("\"some\""));
        assert_eq!(parse_secs("0").unwrap(), 0.0);
        assert_eq!(parse_secs("0.3").unwrap(), 0.3);
        for bad in ["-1", "NaN", "inf", "", "lots", "601"] {
            assert!(parse_secs(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn options_are_checked_and_deduplicated() {
        let peer = PeerCommand { program: "laco".into(), args: Vec::new() };
        let o = BenchOptions { sizes: vec![4, 4, 8], receivers: vec![3, 1, 3], ..BenchOptions::new(peer.clone()) };
        let v = o.validated().unwrap();
        assert_eq!((v.sizes.clone(), v.receivers.clone()), (vec![4, 8], vec![3, 1]));
        assert_eq!(v.sustained_receivers(), vec![1, 3]);
        for bad in [
            BenchOptions { receivers: vec![], ..BenchOptions::new(peer.clone()) },
            BenchOptions { receivers: vec![17], ..BenchOptions::new(peer.clone()) },
            BenchOptions { sustained_secs: f64::NAN, ..BenchOptions::new(peer.clone()) },
            BenchOptions { sustained_secs: -1.0, ..BenchOptions::new(peer.clone()) },
            BenchOptions { sizes: vec![], ..BenchOptions::new(peer.clone()) },
            BenchOptions { iters: Some(0), ..BenchOptions::new(peer.clone()) },
        ] {
            assert!(bad.validated().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn the_runtime_buffer_is_the_default_sessions() {
        // 2 s expiry at 10 Hz: 20 ticks + 2 held, + 2.
        assert_eq!(runtime_subscriber_buffer(), 24);
    }
}
