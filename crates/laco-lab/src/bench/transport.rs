//! Payload delivery between two processes: iceoryx2 (zero-copy slice + event wake-up
//! through a WaitSet, as the runtime uses it) against a Unix domain socket and TCP loopback
//! (both copying: a length prefix and the bytes written, read back into a buffer).
//!
//! The parent spawns a peer process per transport (the caller says how: [`PeerCommand`])
//! and sends it payloads one at a time, the sizes interleaved and each spread over the whole
//! run; the peer receives each fully, checks it, and answers with a tiny ack over
//! the same transport. The first tenth of each size's messages (2 to 200) are warm-up.
//!
//! What is measured, per payload:
//! - **one-way latency**: the peer's `CLOCK_MONOTONIC` once it holds the whole payload minus
//!   the parent's `CLOCK_MONOTONIC` taken just before sending (one clock for all processes
//!   of a host, so no RTT/2 guess).
//! - **round trip**: parent's clock from before the send to the ack's arrival.
//! - `mib_per_s` = payload bytes / p50 one-way latency.
//!
//! Producing the payload is not timed. By default each send buffer (each iceoryx2 sample
//! slot, each socket's send buffer) gets its whole payload written once, and per message
//! only the header and the three checked bytes (first, middle, last) change. With
//! [`BenchOptions::write_payload`] every byte is rewritten before each send, for every
//! transport; the clock still starts after the write, but the delivery then runs with the
//! caches full of the freshly written payload. The iceoryx2 peer reads the payload in place
//! (the checked bytes); the socket peers read every byte into a buffer and check the same
//! bytes.
//!
//! Percentiles are nearest-rank over the measured iterations.

use std::ffi::OsString;
use std::io::{self, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use laco_bus::shm::{SliceChannel, SliceChannelConfig, Waiter, WaitOutcome};
use laco_bus::error::BusError;
use laco_bus::isolation::{Run, RunGuard, RunId, RunNode, monotonic_ns};
use laco_bus::ZeroCopySend;

/// The sizes the benchmark uses unless told otherwise: 1 KiB, 64 KiB, 1 MiB, 8 MiB, 16 MiB.
pub const DEFAULT_SIZES: [usize; 5] = [1 << 10, 64 << 10, 1 << 20, 8 << 20, 16 << 20];

/// How long a peer or the parent waits for the other side before giving up.
const IDLE_TIMEOUT: Duration = Duration::from_secs(30);
/// Socket read/write timeout: how often a blocked socket call checks for Ctrl-C.
const POLL_SOCKET: Duration = Duration::from_millis(250);

const SEQ_STOP: u64 = u64::MAX;
const SEQ_READY: u64 = u64::MAX - 1;

const PAYLOAD_CHANNEL: &str = "bench/payload";
const ACK_CHANNEL: &str = "bench/ack";

/// Errors of the benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Bus(#[from] BusError),
    /// A benchmark argument (transport, size) that cannot be used.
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
}

impl Transport {
    pub const ALL: [Transport; 3] = [Transport::Iceoryx2, Transport::Uds, Transport::Tcp];

    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Uds => "uds",
            Transport::Tcp => "tcp",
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
            other => Err(BenchError::Argument(format!("unknown transport {other:?} (expected iceoryx2, uds or tcp)"))),
        }
    }
}

/// Parses a size such as `1KiB`, `64KiB`, `16MiB`, `512B` or `4096` (bytes).
pub fn parse_size(s: &str) -> Result<usize, BenchError> {
    size_of(s).map_err(BenchError::Argument)
}

fn size_of(s: &str) -> Result<usize, String> {
    let t = s.trim();
    let split = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    if num.is_empty() {
        return Err(format!("invalid size {s:?}: expected a number followed by B, KiB or MiB (e.g. 64KiB)"));
    }
    let n: usize = num.parse().map_err(|_| format!("invalid size {s:?}: {num:?} is not a number"))?;
    let mult = match unit.trim() {
        "" | "B" => 1,
        "KiB" => 1 << 10,
        "MiB" => 1 << 20,
        other => return Err(format!("invalid size {s:?}: unknown unit {other:?} (use B, KiB or MiB)")),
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

/// `1024` → `1KiB`, `1536` → `1536B`.
pub fn format_size(bytes: usize) -> String {
    if bytes >= 1 << 20 && bytes % (1 << 20) == 0 {
        format!("{}MiB", bytes >> 20)
    } else if bytes >= 1 << 10 && bytes % (1 << 10) == 0 {
        format!("{}KiB", bytes >> 10)
    } else {
        format!("{bytes}B")
    }
}

/// Measured iterations per size when not given: 512 MiB worth, between 100 and 2000.
pub fn default_iters(size: usize) -> usize {
    ((512usize << 20) / size.max(1)).clamp(100, 2000)
}

fn warmup_for(iters: usize) -> usize {
    (iters / 10).clamp(2, 200)
}

/// How to start the peer: `program args... --run-id ID --transport T [--connect ADDR]`.
#[derive(Debug, Clone)]
pub struct PeerCommand {
    pub program: PathBuf,
    pub args: Vec<OsString>,
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub sizes: Vec<usize>,
    /// Measured iterations per size; `None` for [`default_iters`].
    pub iters: Option<usize>,
    pub transports: Vec<Transport>,
    /// Rewrite every payload byte before each send (both transports), instead of producing
    /// each buffer once and changing only the checked bytes per message. The clock still
    /// starts after the write; what changes is the cache state the delivery runs in (on the
    /// 2-core VM this was written on, writing 8 MiB into any buffer, payload or not, made
    /// the next iceoryx2 send ~40 µs slower: a cost of producing, not of delivering).
    pub write_payload: bool,
    pub peer: PeerCommand,
}

impl BenchOptions {
    pub fn new(peer: PeerCommand) -> Self {
        BenchOptions { sizes: DEFAULT_SIZES.to_vec(), iters: None, transports: Transport::ALL.to_vec(), write_payload: false, peer }
    }
}

/// One transport at one size.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchResult {
    pub transport: Transport,
    pub bytes: usize,
    pub iters: usize,
    pub warmup: usize,
    /// One-way latency (shared monotonic clock), median, µs.
    pub p50_us: f64,
    /// One-way latency, 99th percentile, µs.
    pub p99_us: f64,
    /// Round trip (payload + ack), median, µs.
    pub rtt_p50_us: f64,
    /// Payload bytes / p50 one-way latency.
    pub mib_per_s: f64,
}

/// Every result, with what the numbers mean.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    pub results: Vec<BenchResult>,
    pub run_id: String,
    /// "once": each send buffer's payload is produced once, per message only the checked
    /// bytes change; "every_message": every byte is rewritten before each send.
    pub payload_write: &'static str,
    pub latency: &'static str,
    pub throughput: &'static str,
}

const LATENCY_DOC: &str = "one-way: receiver's CLOCK_MONOTONIC once it holds the whole payload minus sender's CLOCK_MONOTONIC just before sending (payload production not timed); sizes interleaved";
const THROUGHPUT_DOC: &str = "bytes / p50 one-way latency";

impl BenchReport {
    fn find(&self, t: Transport, bytes: usize) -> Option<&BenchResult> {
        self.results.iter().find(|r| r.transport == t && r.bytes == bytes)
    }

    /// A readable table, with the acceptance ratios where the sizes allow.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<9} {:>8} {:>6} {:>11} {:>11} {:>11} {:>11}\n",
            "transport", "size", "iters", "p50 µs", "p99 µs", "rtt p50 µs", "MiB/s"
        );
        for r in &self.results {
            s += &format!(
                "{:<9} {:>8} {:>6} {:>11.1} {:>11.1} {:>11.1} {:>11.0}\n",
                r.transport.as_str(),
                format_size(r.bytes),
                r.iters,
                r.p50_us,
                r.p99_us,
                r.rtt_p50_us,
                r.mib_per_s
            );
        }
        s += &format!("latency: {LATENCY_DOC}\nMiB/s: {THROUGHPUT_DOC}\npayload written: {}\n", self.payload_write);
        // Per size: iceoryx2 against its own smallest size, and the sockets against iceoryx2.
        let ice: Vec<&BenchResult> = self.results.iter().filter(|r| r.transport == Transport::Iceoryx2).collect();
        if let Some(base) = ice.iter().min_by_key(|r| r.bytes) {
            for r in &ice {
                let mut line = format!("at {}: iceoryx2 p50 {:.2}x its {} p50", format_size(r.bytes), r.p50_us / base.p50_us.max(1e-9), format_size(base.bytes));
                for t in [Transport::Uds, Transport::Tcp] {
                    if let Some(o) = self.find(t, r.bytes) {
                        line += &format!("; {t} p50 {:.1}x iceoryx2's", o.p50_us / r.p50_us.max(1e-9));
                    }
                }
                s += &line;
                s.push('\n');
            }
        }
        s
    }
}

/// Runs the benchmark in a fresh run of its own, whose iceoryx2 files are removed at the end
/// however it ends; every peer process is reaped.
pub fn run_bench(opts: &BenchOptions) -> Result<BenchReport, BenchError> {
    if opts.sizes.is_empty() {
        return Err(BenchError::Options("no sizes".into()));
    }
    if opts.iters == Some(0) {
        return Err(BenchError::Options("--iters must be at least 1".into()));
    }
    let mut sizes = Vec::new();
    for &n in &opts.sizes {
        if !sizes.contains(&n) {
            sizes.push(n);
        }
    }
    let opts = &BenchOptions { sizes, ..opts.clone() };
    let guard = RunGuard::generate()?;
    let run = guard.run().clone();
    let results = {
        let node = run.node("bench")?;
        // Installs iceoryx2's SIGINT/SIGTERM capture, so Ctrl-C ends the bench through its
        // cleanup instead of killing it with the run's files left behind.
        let _ = node.termination_requested();
        let mut results = Vec::new();
        for &t in &opts.transports {
            let r = match t {
                Transport::Iceoryx2 => parent_iceoryx2(&node, opts)?,
                Transport::Uds | Transport::Tcp => parent_socket(&node, t, opts)?,
            };
            results.extend(r);
        }
        results
    };
    let report = guard.cleanup()?;
    if report.alive_nodes > 0 {
        tracing::warn!("benchmark run {} ended with {} live nodes", run.id(), report.alive_nodes);
    }
    let payload_write = if opts.write_payload { "every_message" } else { "once" };
    Ok(BenchReport { results, run_id: run.id().to_string(), payload_write, latency: LATENCY_DOC, throughput: THROUGHPUT_DOC })
}

/// Header of a benchmark payload (a probe: not the runtime's `laco_proto::PayloadHeader`).
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("laco::bench::ProbeHeader/1")]
pub struct ProbeHeader {
    pub seq: u64,
    pub len: u64,
    pub send_ns: u64,
}

/// Header of a benchmark ack (the ack's payload is empty).
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("laco::bench::AckHeader/1")]
pub struct AckHeader {
    pub seq: u64,
    pub one_way_ns: u64,
    /// 1 when the payload's length and checked bytes were right.
    pub ok: u64,
}

/// A spawned peer, killed and reaped when dropped unless it exited on its own.
struct PeerProcess {
    child: Option<Child>,
    transport: Transport,
}

impl PeerProcess {
    fn spawn(opts: &BenchOptions, run: &RunId, t: Transport, connect: Option<&str>) -> Result<PeerProcess, BenchError> {
        let mut cmd = Command::new(&opts.peer.program);
        cmd.args(&opts.peer.args).arg("--run-id").arg(run.as_str()).arg("--transport").arg(t.as_str());
        if let Some(c) = connect {
            cmd.arg("--connect").arg(c);
        }
        cmd.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::inherit());
        let child = cmd.spawn().map_err(|source| BenchError::Io {
            transport: t,
            what: format!("starting the peer {}", opts.peer.program.display()),
            source,
        })?;
        Ok(PeerProcess { child: Some(child), transport: t })
    }

    /// Err if the peer has exited (it should not have, yet).
    fn check_alive(&mut self) -> Result<(), BenchError> {
        let exited = match self.child.as_mut() {
            Some(c) => c.try_wait().ok().flatten(),
            None => None,
        };
        match exited {
            Some(status) => {
                self.child = None;
                Err(BenchError::Peer { transport: self.transport, what: format!("exited early ({status})") })
            }
            None => Ok(()),
        }
    }

    /// `err`, or the peer's exit if it died (which is then the real cause).
    fn explain(&mut self, err: BenchError) -> BenchError {
        if let Some(c) = self.child.as_mut() {
            // A peer that just died may take a moment to be reapable.
            for _ in 0..50 {
                if let Ok(Some(status)) = c.try_wait() {
                    self.child = None;
                    return BenchError::Peer { transport: self.transport, what: format!("exited early ({status}): {err}") };
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        err
    }

    /// Waits for the peer to exit by itself (after the stop message) and checks its status.
    fn finish(mut self) -> Result<(), BenchError> {
        let t = self.transport;
        let Some(mut c) = self.child.take() else { return Ok(()) };
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            match c.try_wait() {
                Ok(Some(status)) if status.success() => return Ok(()),
                Ok(Some(status)) => return Err(BenchError::Peer { transport: t, what: format!("failed ({status})") }),
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(2)),
                Ok(None) => {
                    let _ = c.kill();
                    let _ = c.wait();
                    return Err(BenchError::Peer { transport: t, what: "did not exit after the stop message".into() });
                }
                Err(source) => {
                    let _ = c.kill();
                    let _ = c.wait();
                    return Err(BenchError::Io { transport: t, what: "waiting for the peer".into(), source });
                }
            }
        }
    }
}

impl Drop for PeerProcess {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn percentile(sorted: &[u64], p: f64) -> u64 {
    laco_common::stats::nearest_rank(sorted, p / 100.0).unwrap_or(0)
}

fn summarise(t: Transport, bytes: usize, warmup: usize, mut one_way: Vec<u64>, mut rtt: Vec<u64>) -> BenchResult {
    one_way.sort_unstable();
    rtt.sort_unstable();
    let p50 = percentile(&one_way, 50.0) as f64 / 1e3;
    let p99 = percentile(&one_way, 99.0) as f64 / 1e3;
    let rtt50 = percentile(&rtt, 50.0) as f64 / 1e3;
    let mib_per_s = if p50 > 0.0 { (bytes as f64 / (1 << 20) as f64) / (p50 * 1e-6) } else { 0.0 };
    BenchResult { transport: t, bytes, iters: one_way.len(), warmup, p50_us: p50, p99_us: p99, rtt_p50_us: rtt50, mib_per_s }
}

/// The byte the payload of `seq` is filled with.
fn pattern(seq: u64) -> u8 {
    (seq as u8) ^ 0x5a
}

fn check_payload(payload: &[u8], seq: u64, len: u64) -> bool {
    let b = pattern(seq);
    payload.len() as u64 == len
        && payload.first().is_none_or(|&x| x == b)
        && payload.get(payload.len() / 2).is_none_or(|&x| x == b)
        && payload.last().is_none_or(|&x| x == b)
}

/// One size's share of a transport's measurements.
pub(crate) struct Plan {
    size: usize,
    warmup: usize,
    iters: usize,
}

fn plans(opts: &BenchOptions) -> Vec<Plan> {
    opts.sizes
        .iter()
        .map(|&size| {
            let iters = opts.iters.unwrap_or_else(|| default_iters(size));
            Plan { size, warmup: warmup_for(iters), iters }
        })
        .collect()
}

/// The order in which a transport sends its payloads: the sizes interleaved, each spread
/// evenly over the whole run, so that a change in the machine's state (the scheduler moving
/// the two processes onto one CPU or apart changes the wake-up cost several-fold on this
/// kind of VM) affects every size alike instead of whichever size ran at the time.
pub(crate) fn schedule(plans: &[Plan]) -> Vec<usize> {
    let totals: Vec<usize> = plans.iter().map(|p| p.warmup + p.iters).collect();
    let rounds = totals.iter().copied().max().unwrap_or(0);
    let mut done = vec![0usize; plans.len()];
    let mut order = Vec::with_capacity(totals.iter().sum());
    for r in 0..rounds {
        for (k, &total) in totals.iter().enumerate() {
            // Bresenham: by the end of round r, size k has had (r + 1) * total / rounds turns.
            while done[k] < total && done[k] < (r + 1) * total / rounds {
                order.push(k);
                done[k] += 1;
            }
        }
    }
    order
}

/// Runs `round_trip(size, seq)` (which returns the one-way and round-trip nanoseconds) in
/// the interleaved order and summarises each size.
fn measure(
    t: Transport,
    opts: &BenchOptions,
    mut round_trip: impl FnMut(usize, u64) -> Result<(u64, u64), BenchError>,
) -> Result<Vec<BenchResult>, BenchError> {
    let plans = plans(opts);
    let mut one_way: Vec<Vec<u64>> = plans.iter().map(|p| Vec::with_capacity(p.iters)).collect();
    let mut rtt: Vec<Vec<u64>> = plans.iter().map(|p| Vec::with_capacity(p.iters)).collect();
    let mut count = vec![0usize; plans.len()];
    for (seq, k) in schedule(&plans).into_iter().enumerate() {
        let (ow, rt) = round_trip(plans[k].size, seq as u64 + 1)?;
        count[k] += 1;
        if count[k] > plans[k].warmup {
            one_way[k].push(ow);
            rtt[k].push(rt);
        }
    }
    Ok(plans
        .iter()
        .zip(one_way.into_iter().zip(rtt))
        .map(|(p, (ow, rt))| summarise(t, p.size, p.warmup, ow, rt))
        .collect())
}

/// Writes the payload of message `seq` into `buf`: every byte with `write_payload` (or the
/// first time this buffer is used at this length), else just the checked bytes.
fn produce(buf: &mut [u8], seq: u64, full: bool) {
    let b = pattern(seq);
    if full {
        buf.fill(b);
    } else if let Some(last) = buf.len().checked_sub(1) {
        buf[0] = b;
        buf[buf.len() / 2] = b;
        buf[last] = b;
    }
}

// ---------------------------------------------------------------- iceoryx2

fn iceoryx2_configs(max: usize) -> (SliceChannelConfig, SliceChannelConfig) {
    // One payload in flight: one subscriber, a buffer of one and one borrowed sample, one
    // loan: 3 samples of the largest size preallocated.
    let payload = SliceChannelConfig {
        max_slice_len: max,
        subscriber_buffer: 1,
        subscriber_max_borrowed: 1,
        max_publishers: 1,
        max_subscribers: 1,
        history: 0,
        publisher_max_loans: 1,
        safe_overflow: true,
        max_nodes: 4,
    };
    let ack = SliceChannelConfig { max_slice_len: 8, subscriber_buffer: 4, ..payload.clone() };
    (payload, ack)
}

fn parent_iceoryx2(node: &RunNode, opts: &BenchOptions) -> Result<Vec<BenchResult>, BenchError> {
    let t = Transport::Iceoryx2;
    let max = opts.sizes.iter().copied().max().unwrap_or(1);
    let (pcfg, acfg) = iceoryx2_configs(max);
    let payload = SliceChannel::<ProbeHeader>::create(node, PAYLOAD_CHANNEL, &pcfg)?;
    let ack = SliceChannel::<AckHeader>::create(node, ACK_CHANNEL, &acfg)?;
    let publisher = payload.publisher()?;
    let acks = ack.subscriber()?;
    let waiter = Waiter::new(node)?;
    let _attached = waiter.attach(&acks)?;
    let mut peer = PeerProcess::spawn(opts, node.run().id(), t, None)?;

    let wait_ack = |seq: u64, peer: &mut PeerProcess| -> Result<AckHeader, BenchError> {
        let start = Instant::now();
        loop {
            let mut got = None;
            acks.drain(|s| {
                if s.header().seq == seq {
                    got = Some(*s.header());
                }
            })?;
            if let Some(a) = got {
                return Ok(a);
            }
            let left = IDLE_TIMEOUT.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(BenchError::Timeout { transport: t, what: format!("the ack of payload {seq}"), secs: IDLE_TIMEOUT.as_secs() });
            }
            match waiter.wait(left.min(Duration::from_secs(1)))? {
                WaitOutcome::Ready => {}
                WaitOutcome::TimedOut => peer.check_alive()?,
                WaitOutcome::Interrupted => return Err(BenchError::Interrupted),
            }
        }
    };

    wait_ack(SEQ_READY, &mut peer)?;
    // How much of each sample slot (by address) already holds a payload.
    let mut filled: std::collections::HashMap<usize, usize> = std::collections::HashMap::new();
    let results = measure(t, opts, |size, seq| {
        let mut loan = publisher.loan(size)?;
        // Producing the payload: written in place, before the clock starts.
        let payload = loan.payload_mut();
        let have = filled.entry(payload.as_ptr() as usize).or_insert(0);
        produce(payload, seq, opts.write_payload || *have < size);
        *have = (*have).max(size);
        let t0 = monotonic_ns();
        *loan.header_mut() = ProbeHeader { seq, len: size as u64, send_ns: t0 };
        loan.send()?;
        let a = wait_ack(seq, &mut peer)?;
        let t1 = monotonic_ns();
        if a.ok != 1 {
            return Err(BenchError::Protocol { transport: t, what: format!("the peer got a corrupted payload {seq} of {size} bytes") });
        }
        Ok((a.one_way_ns, t1.saturating_sub(t0)))
    })?;
    let mut stop = publisher.loan(0)?;
    *stop.header_mut() = ProbeHeader { seq: SEQ_STOP, len: 0, send_ns: 0 };
    stop.send()?;
    peer.finish()?;
    Ok(results)
}

fn peer_iceoryx2(node: &RunNode) -> Result<(), BenchError> {
    let t = Transport::Iceoryx2;
    let payload = SliceChannel::<ProbeHeader>::open(node, PAYLOAD_CHANNEL)?;
    let ack = SliceChannel::<AckHeader>::open(node, ACK_CHANNEL)?;
    let samples = payload.subscriber()?;
    let acks = ack.publisher()?;
    let waiter = Waiter::new(node)?;
    let _attached = waiter.attach(&samples)?;
    acks.loan(0).and_then(|mut l| {
        *l.header_mut() = AckHeader { seq: SEQ_READY, one_way_ns: 0, ok: 1 };
        l.send()
    })?;
    let mut pending: Vec<AckHeader> = Vec::with_capacity(4);
    loop {
        let mut stop = false;
        samples.drain(|s| {
            let h = *s.header();
            if h.seq == SEQ_STOP {
                stop = true;
                return;
            }
            // Read in place: the checked bytes touch the start, middle and end of the slice.
            let ok = check_payload(s.payload(), h.seq, h.len);
            let now = monotonic_ns();
            pending.push(AckHeader { seq: h.seq, one_way_ns: now.saturating_sub(h.send_ns), ok: ok as u64 });
        })?;
        for a in pending.drain(..) {
            let mut l = acks.loan(0)?;
            *l.header_mut() = a;
            l.send()?;
        }
        if stop {
            return Ok(());
        }
        match waiter.wait(IDLE_TIMEOUT)? {
            WaitOutcome::Ready => {}
            WaitOutcome::TimedOut => {
                return Err(BenchError::Timeout { transport: t, what: "the next payload".into(), secs: IDLE_TIMEOUT.as_secs() });
            }
            WaitOutcome::Interrupted => return Err(BenchError::Interrupted),
        }
    }
}

// ---------------------------------------------------------------- sockets

const FRAME_HEADER: usize = 24; // seq, len, send_ns (u64 little endian)
const ACK_LEN: usize = 16; // seq, one_way_ns

fn io_err(t: Transport, what: impl Into<String>) -> impl FnOnce(io::Error) -> BenchError {
    let what = what.into();
    move |source| match source.kind() {
        // Not kept as an io::Error: a broken pipe in the chain reads as "stdout went away"
        // to the CLI, which would then exit quietly with success.
        io::ErrorKind::BrokenPipe | io::ErrorKind::ConnectionReset => {
            BenchError::Protocol { transport: t, what: format!("the other side closed the connection while {what} ({source})") }
        }
        _ => BenchError::Io { transport: t, what, source },
    }
}

/// Moves exactly `len` bytes with `step(offset)` (one read or write from `offset` on),
/// waking every [`POLL_SOCKET`] to check for Ctrl-C and the idle timeout (partial
/// transfers are kept, unlike `read_exact` with a timeout). `verb` is "reading" or
/// "writing", for errors.
fn transfer_full(
    len: usize,
    mut step: impl FnMut(usize) -> io::Result<usize>,
    t: Transport,
    node: &RunNode,
    verb: &str,
    what: &str,
) -> Result<(), BenchError> {
    let mut off = 0;
    let mut idle = Instant::now();
    while off < len {
        match step(off) {
            Ok(0) => return Err(BenchError::Protocol { transport: t, what: format!("connection closed while {verb} {what}") }),
            Ok(n) => {
                off += n;
                idle = Instant::now();
            }
            Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted) => {
                if node.termination_requested() {
                    return Err(BenchError::Interrupted);
                }
                if idle.elapsed() > IDLE_TIMEOUT {
                    return Err(BenchError::Timeout { transport: t, what: what.to_string(), secs: IDLE_TIMEOUT.as_secs() });
                }
            }
            Err(e) => return Err(io_err(t, format!("{verb} {what}"))(e)),
        }
    }
    Ok(())
}

/// Reads exactly `buf.len()` bytes (see [`transfer_full`]).
fn read_full(s: &mut impl Read, buf: &mut [u8], t: Transport, node: &RunNode, what: &str) -> Result<(), BenchError> {
    let len = buf.len();
    transfer_full(len, |off| s.read(&mut buf[off..]), t, node, "reading", what)
}

/// Writes all of `buf` (see [`transfer_full`]).
fn write_full(s: &mut impl Write, buf: &[u8], t: Transport, node: &RunNode, what: &str) -> Result<(), BenchError> {
    transfer_full(buf.len(), |off| s.write(&buf[off..]), t, node, "writing", what)
}

fn put_u64(buf: &mut [u8], at: usize, v: u64) {
    buf[at..at + 8].copy_from_slice(&v.to_le_bytes());
}

fn get_u64(buf: &[u8], at: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&buf[at..at + 8]);
    u64::from_le_bytes(b)
}

/// A connected stream of either kind.
enum Stream {
    Unix(UnixStream),
    Tcp(TcpStream),
}

impl Stream {
    fn setup(&self, t: Transport) -> Result<(), BenchError> {
        let res = match self {
            Stream::Unix(s) => s
                .set_nonblocking(false)
                .and_then(|_| s.set_read_timeout(Some(POLL_SOCKET)))
                .and_then(|_| s.set_write_timeout(Some(POLL_SOCKET))),
            Stream::Tcp(s) => s
                .set_nonblocking(false)
                .and_then(|_| s.set_nodelay(true))
                .and_then(|_| s.set_read_timeout(Some(POLL_SOCKET)))
                .and_then(|_| s.set_write_timeout(Some(POLL_SOCKET))),
        };
        res.map_err(io_err(t, "configuring the socket"))
    }
}

impl Read for Stream {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self {
            Stream::Unix(s) => s.read(buf),
            Stream::Tcp(s) => s.read(buf),
        }
    }
}

impl Write for Stream {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match self {
            Stream::Unix(s) => s.write(buf),
            Stream::Tcp(s) => s.write(buf),
        }
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// Removes the Unix socket's file when dropped.
struct SocketFile(PathBuf);

impl Drop for SocketFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn accept(listener: &dyn Fn() -> io::Result<Stream>, peer: &mut PeerProcess, t: Transport, node: &RunNode) -> Result<Stream, BenchError> {
    let start = Instant::now();
    loop {
        match listener() {
            Ok(s) => return Ok(s),
            Err(e) if e.kind() == io::ErrorKind::WouldBlock || e.kind() == io::ErrorKind::Interrupted => {
                peer.check_alive()?;
                if node.termination_requested() {
                    return Err(BenchError::Interrupted);
                }
                if start.elapsed() > IDLE_TIMEOUT {
                    return Err(BenchError::Timeout { transport: t, what: "the peer to connect".into(), secs: IDLE_TIMEOUT.as_secs() });
                }
                // Not the measured path: the peer is still starting.
                std::thread::sleep(Duration::from_millis(2));
            }
            Err(e) => return Err(io_err(t, "accepting the peer's connection")(e)),
        }
    }
}

fn parent_socket(node: &RunNode, t: Transport, opts: &BenchOptions) -> Result<Vec<BenchResult>, BenchError> {
    let run = node.run().id();
    let (mut stream, mut peer, _file) = match t {
        Transport::Uds => {
            let path = std::env::temp_dir().join(format!("{}uds", run.prefix()));
            let _ = std::fs::remove_file(&path);
            let l = UnixListener::bind(&path).map_err(io_err(t, format!("binding {}", path.display())))?;
            let file = SocketFile(path.clone());
            l.set_nonblocking(true).map_err(io_err(t, "configuring the listener"))?;
            let mut peer = PeerProcess::spawn(opts, run, t, Some(&path.to_string_lossy()))?;
            let s = accept(&|| l.accept().map(|(s, _)| Stream::Unix(s)), &mut peer, t, node)?;
            (s, peer, Some(file))
        }
        Transport::Tcp | Transport::Iceoryx2 => {
            let l = TcpListener::bind("127.0.0.1:0").map_err(io_err(t, "binding 127.0.0.1:0"))?;
            let addr = l.local_addr().map_err(io_err(t, "reading the listener's address"))?;
            l.set_nonblocking(true).map_err(io_err(t, "configuring the listener"))?;
            let mut peer = PeerProcess::spawn(opts, run, t, Some(&addr.to_string()))?;
            let s = accept(&|| l.accept().map(|(s, _)| Stream::Tcp(s)), &mut peer, t, node)?;
            (s, peer, None)
        }
    };
    stream.setup(t)?;

    let mut ack = [0u8; ACK_LEN];
    // One send buffer per size, its payload produced once up front (or before every send
    // with `write_payload`).
    let mut frames: Vec<(usize, Vec<u8>)> = opts.sizes.iter().map(|&n| (n, vec![0u8; FRAME_HEADER + n])).collect();
    for (_, f) in frames.iter_mut() {
        produce(&mut f[FRAME_HEADER..], 0, true);
    }
    let results = measure(t, opts, |size, seq| {
        let frame = frames
            .iter_mut()
            .find(|(n, _)| *n == size)
            .map(|(_, f)| f)
            .ok_or_else(|| BenchError::Options(format!("no buffer for size {size}")))?;
        produce(&mut frame[FRAME_HEADER..], seq, opts.write_payload);
        put_u64(frame, 0, seq);
        put_u64(frame, 8, size as u64);
        let t0 = monotonic_ns();
        put_u64(frame, 16, t0);
        write_full(&mut stream, frame, t, node, "a payload")?;
        read_full(&mut stream, &mut ack, t, node, "an ack")?;
        let t1 = monotonic_ns();
        if get_u64(&ack, 0) != seq {
            return Err(BenchError::Protocol { transport: t, what: format!("ack for {} instead of {seq}", get_u64(&ack, 0)) });
        }
        let ow = get_u64(&ack, 8);
        if ow == u64::MAX {
            return Err(BenchError::Protocol { transport: t, what: format!("the peer got a corrupted payload {seq} of {size} bytes") });
        }
        Ok((ow, t1.saturating_sub(t0)))
    })
    .map_err(|e| peer.explain(e))?;
    let mut stop = [0u8; FRAME_HEADER];
    put_u64(&mut stop, 0, SEQ_STOP);
    put_u64(&mut stop, 8, u64::MAX);
    write_full(&mut stream, &stop, t, node, "the stop message")?;
    peer.finish()?;
    Ok(results)
}

fn peer_socket(node: &RunNode, t: Transport, connect: &str) -> Result<(), BenchError> {
    let mut stream = match t {
        Transport::Uds => Stream::Unix(UnixStream::connect(connect).map_err(io_err(t, format!("connecting to {connect}")))?),
        _ => Stream::Tcp(TcpStream::connect(connect).map_err(io_err(t, format!("connecting to {connect}")))?),
    };
    stream.setup(t)?;
    let mut head = [0u8; FRAME_HEADER];
    let mut buf: Vec<u8> = Vec::new();
    let mut ack = [0u8; ACK_LEN];
    loop {
        read_full(&mut stream, &mut head, t, node, "a payload header")?;
        let seq = get_u64(&head, 0);
        let len = get_u64(&head, 8);
        if seq == SEQ_STOP && len == u64::MAX {
            return Ok(());
        }
        let len = usize::try_from(len).map_err(|_| BenchError::Protocol { transport: t, what: format!("payload length {len} too large") })?;
        if buf.len() < len {
            buf.resize(len, 0);
        }
        read_full(&mut stream, &mut buf[..len], t, node, "a payload")?;
        let ok = check_payload(&buf[..len], seq, len as u64);
        let now = monotonic_ns();
        put_u64(&mut ack, 0, seq);
        put_u64(&mut ack, 8, if ok { now.saturating_sub(get_u64(&head, 16)) } else { u64::MAX });
        write_full(&mut stream, &ack, t, node, "an ack")?;
    }
}

/// What the peer process is told on its command line.
#[derive(Debug, Clone)]
pub struct PeerArgs {
    pub run_id: RunId,
    pub transport: Transport,
    /// The Unix socket path or TCP address to connect to (socket transports).
    pub connect: Option<String>,
}

/// The peer's side: joins the parent's run and answers payloads until told to stop.
pub fn run_peer(args: &PeerArgs) -> Result<(), BenchError> {
    let run = Run::new(args.run_id.clone())?;
    let node = run.node("bench-peer")?;
    let _ = node.termination_requested();
    match args.transport {
        Transport::Iceoryx2 => peer_iceoryx2(&node),
        t => {
            let addr = args.connect.as_deref().ok_or_else(|| BenchError::Options(format!("--connect is required for {t}")))?;
            peer_socket(&node, t, addr)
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
        assert_eq!(format_size(1000), "1000B");
    }

    #[test]
    fn the_schedule_interleaves_sizes_and_runs_each_exactly_its_count() {
        let plans = [Plan { size: 1, warmup: 2, iters: 18 }, Plan { size: 2, warmup: 1, iters: 4 }];
        let order = schedule(&plans);
        assert_eq!(order.iter().filter(|&&k| k == 0).count(), 20);
        assert_eq!(order.iter().filter(|&&k| k == 1).count(), 5);
        // The rare size is spread out, not bunched at the start or the end.
        let pos: Vec<usize> = order.iter().enumerate().filter(|(_, k)| **k == 1).map(|(i, _)| i).collect();
        assert!(pos[0] < 6 && *pos.last().unwrap() > order.len() - 6, "{pos:?}");
    }

    #[test]
    fn produced_payloads_pass_the_check() {
        for len in [1usize, 2, 3, 1000] {
            let mut b = vec![0u8; len];
            produce(&mut b, 0, true);
            produce(&mut b, 7, false);
            assert!(check_payload(&b, 7, len as u64), "len {len}");
            assert!(!check_payload(&b, 8, len as u64));
        }
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<u64> = (1..=100).collect();
        assert_eq!(percentile(&v, 50.0), 50);
        assert_eq!(percentile(&v, 99.0), 99);
        assert_eq!(percentile(&[7], 99.0), 7);
    }
}
