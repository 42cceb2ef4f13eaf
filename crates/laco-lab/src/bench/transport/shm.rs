//! iceoryx2, as the runtime uses it: one publisher loans a slice in shared memory, writes
//! the payload in place and sends it to every subscriber (one per receiver), each woken
//! through a WaitSet; the receivers answer on one ack channel with a publisher each.

use std::time::{Duration, Instant};

use laco_bus::error::{BusError, IpcOp};
use laco_bus::isolation::{RunNode, monotonic_ns};
use laco_bus::shm::{SliceChannel, SliceChannelConfig, SlicePublisher, SliceSubscriber, WaitOutcome, Waiter};

use super::payload::{AckHeader, Crcs, FLAG_TOUCH_ALL, Plan, ProbeHeader, Producer, Receiver, SEQ_END, SEQ_READY, SEQ_STOP, Taken};
use super::process::Peers;
use super::{BenchError, BenchOptions, BenchRow, IDLE_TIMEOUT, PeerArgs, PeerPart, Touch, Transport, runtime_subscriber_buffer};

const T: Transport = Transport::Iceoryx2;

/// The payload and ack channels of a part with `receivers` receivers.
fn names(part: PeerPart, receivers: usize) -> (String, String) {
    (format!("bench/{}/{receivers}/payload", part.as_str()), format!("bench/{}/{receivers}/ack", part.as_str()))
}

/// The payload channel: every receiver subscribed with a buffer of `buffer` samples, safe
/// overflow as in the runtime, one loan; preallocated: `receivers × (buffer + borrowed) + 1`
/// samples of `max` bytes. The ack channel: a publisher per receiver, room for two acks each.
fn configs(max: usize, receivers: usize, buffer: usize, borrowed: usize) -> (SliceChannelConfig, SliceChannelConfig) {
    let payload = SliceChannelConfig {
        max_slice_len: max.max(1),
        subscriber_buffer: buffer,
        subscriber_max_borrowed: borrowed,
        max_publishers: 1,
        max_subscribers: receivers,
        history: 0,
        publisher_max_loans: 1,
        safe_overflow: true,
        max_nodes: receivers + 2,
    };
    let ack = SliceChannelConfig {
        max_slice_len: 8,
        subscriber_buffer: 2 * receivers + 4,
        subscriber_max_borrowed: 1,
        max_publishers: receivers,
        max_subscribers: 1,
        ..payload.clone()
    };
    (payload, ack)
}

/// The parent's ack subscriber with its waiter.
struct Acks<'a> {
    sub: &'a SliceSubscriber<AckHeader>,
    waiter: &'a Waiter,
    receivers: usize,
}

impl Acks<'_> {
    /// Waits for every receiver's ack (or report) of `seq`, in receiver order.
    fn collect(&self, seq: u64, peers: &mut Peers) -> Result<Vec<AckHeader>, BenchError> {
        let mut got: Vec<Option<AckHeader>> = vec![None; self.receivers];
        let mut have = 0;
        let start = Instant::now();
        loop {
            self.sub.drain(|s| {
                let h = *s.header();
                if h.seq == seq {
                    if let Some(slot @ None) = got.get_mut(h.index as usize) {
                        *slot = Some(h);
                        have += 1;
                    }
                }
            })?;
            if have == self.receivers {
                return Ok(got.into_iter().flatten().collect());
            }
            let left = IDLE_TIMEOUT.saturating_sub(start.elapsed());
            if left.is_zero() {
                let what = if seq == SEQ_READY { "the peers to start".to_string() } else { format!("the acks of payload {seq}") };
                return Err(BenchError::Timeout { transport: T, what, secs: IDLE_TIMEOUT.as_secs() });
            }
            match self.waiter.wait(left.min(Duration::from_secs(1)))? {
                WaitOutcome::Ready => {}
                WaitOutcome::TimedOut => peers.check_alive()?,
                WaitOutcome::Interrupted => return Err(BenchError::Interrupted),
            }
        }
    }
}

/// Sends a payload-less control message (stop, a stream's end).
fn control(publisher: &SlicePublisher<ProbeHeader>, seq: u64, len: u64) -> Result<(), BenchError> {
    let mut l = publisher.loan(0)?;
    *l.header_mut() = ProbeHeader { seq, len, ..ProbeHeader::default() };
    l.send()?;
    Ok(())
}

/// The latency part with `receivers` receivers.
pub(crate) fn latency(node: &RunNode, receivers: usize, opts: &BenchOptions, plans: &[Plan], crcs: &Crcs) -> Result<Vec<BenchRow>, BenchError> {
    let max = plans.iter().map(|p| p.size).max().unwrap_or(1);
    let (pcfg, acfg) = configs(max, receivers, 1, 1);
    let (pname, aname) = names(PeerPart::Latency, receivers);
    let payload = SliceChannel::<ProbeHeader>::create(node, &pname, &pcfg)?;
    let ack = SliceChannel::<AckHeader>::create(node, &aname, &acfg)?;
    let publisher = payload.publisher()?;
    let sub = ack.subscriber()?;
    let waiter = Waiter::new(node)?;
    let _attached = waiter.attach(&sub)?;
    let acks = Acks { sub: &sub, waiter: &waiter, receivers };
    let mut peers = Peers::spawn(opts, node.run().id(), T, PeerPart::Latency, receivers, None)?;
    acks.collect(SEQ_READY, &mut peers)?;
    let mut producer = Producer::new(opts.write_payload);
    let rows = super::measure(T, receivers, plans, |plan, seq| {
        let mut loan = publisher.loan(plan.size)?;
        // Producing the payload: written in place, before the clock starts.
        producer.write(loan.payload_mut(), seq);
        let (crc, flags) = if plan.touch == Touch::All { (crcs.get(plan.size, seq), FLAG_TOUCH_ALL) } else { (0, 0) };
        let t0 = monotonic_ns();
        *loan.header_mut() = ProbeHeader { seq, len: plan.size as u64, send_ns: t0, crc, flags };
        loan.send()?;
        let got = acks.collect(seq, &mut peers)?;
        super::judge(T, plan.size, seq, t0, monotonic_ns(), &got)
    })
    .map_err(|e| peers.explain(e))?;
    control(&publisher, SEQ_STOP, 0)?;
    peers.finish()?;
    Ok(rows)
}

/// The sustained part with `receivers` receivers: each size streamed, then reported.
pub(crate) fn sustained(node: &RunNode, receivers: usize, opts: &BenchOptions, crcs: &Crcs) -> Result<Vec<BenchRow>, BenchError> {
    let max = opts.sustained_sizes.iter().copied().max().unwrap_or(1);
    // The runtime's buffer; a receiver holds one sample at a time (and one being dropped).
    let (pcfg, acfg) = configs(max, receivers, runtime_subscriber_buffer(), 2);
    let (pname, aname) = names(PeerPart::Sustained, receivers);
    let payload = SliceChannel::<ProbeHeader>::create(node, &pname, &pcfg)?;
    let ack = SliceChannel::<AckHeader>::create(node, &aname, &acfg)?;
    let publisher = payload.publisher()?;
    let sub = ack.subscriber()?;
    let waiter = Waiter::new(node)?;
    let _attached = waiter.attach(&sub)?;
    let acks = Acks { sub: &sub, waiter: &waiter, receivers };
    let mut peers = Peers::spawn(opts, node.run().id(), T, PeerPart::Sustained, receivers, None)?;
    acks.collect(SEQ_READY, &mut peers)?;
    let mut producer = Producer::new(opts.write_payload);
    let mut rows = Vec::new();
    // Untimed warm-up per size: enough messages for the sender to have written every
    // preallocated slot once (its report is discarded).
    let warmup = 2 * pcfg.samples_per_publisher() as u64;
    for &size in &opts.sustained_sizes {
        let mut run = |secs: f64, max: u64, peers: &mut Peers| -> Result<(u64, u64, u64, Vec<AckHeader>), BenchError> {
            let (sent, refused, start) = stream(node, &publisher, &mut producer, crcs, size, (secs, max), peers)?;
            control(&publisher, SEQ_END, sent)?;
            Ok((sent, refused, start, acks.collect(SEQ_END, peers)?))
        };
        run(IDLE_TIMEOUT.as_secs_f64(), warmup, &mut peers).map_err(|e| peers.explain(e))?;
        let (sent, refused, start, reports) = run(opts.sustained_secs, u64::MAX, &mut peers).map_err(|e| peers.explain(e))?;
        rows.push(super::sustained_row(T, size, sent, Some(refused), start, &reports)?);
    }
    control(&publisher, SEQ_STOP, 0)?;
    peers.finish()?;
    Ok(rows)
}

/// Publishes payloads of `size` back-to-back for `until.0` seconds or `until.1` messages,
/// whichever comes first; returns (sent, loans refused, the first send's clock). A full
/// subscriber buffer overwrites its oldest sample (the receivers see the gap); a refused
/// loan is counted and retried.
fn stream(
    node: &RunNode,
    publisher: &SlicePublisher<ProbeHeader>,
    producer: &mut Producer,
    crcs: &Crcs,
    size: usize,
    until: (f64, u64),
    peers: &mut Peers,
) -> Result<(u64, u64, u64), BenchError> {
    let deadline = Instant::now() + Duration::from_secs_f64(until.0);
    let start = monotonic_ns();
    let (mut sent, mut refused) = (0u64, 0u64);
    for i in 0u64.. {
        if sent >= until.1 || Instant::now() >= deadline {
            break;
        }
        if i % 1024 == 1023 {
            if node.termination_requested() {
                return Err(BenchError::Interrupted);
            }
            peers.check_alive()?;
        }
        let mut loan = match publisher.loan(size) {
            Ok(l) => l,
            Err(BusError::Ipc { op: IpcOp::Loan, .. }) => {
                refused += 1;
                std::thread::yield_now();
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let seq = sent + 1;
        producer.write(loan.payload_mut(), seq);
        *loan.header_mut() = ProbeHeader { seq, len: size as u64, send_ns: monotonic_ns(), crc: crcs.get(size, seq), flags: FLAG_TOUCH_ALL };
        loan.send()?;
        sent += 1;
    }
    Ok((sent, refused, start))
}

/// A receiver: checks every payload in place and answers as its part says.
pub(crate) fn peer(node: &RunNode, args: &PeerArgs) -> Result<(), BenchError> {
    let (pname, aname) = names(args.part, args.receivers);
    let payload = SliceChannel::<ProbeHeader>::open(node, &pname)?;
    let ack = SliceChannel::<AckHeader>::open(node, &aname)?;
    let samples = payload.subscriber()?;
    let acks = ack.publisher()?;
    let waiter = Waiter::new(node)?;
    let _attached = waiter.attach(&samples)?;
    let send = |a: AckHeader| -> Result<(), BenchError> {
        let mut l = acks.loan(0)?;
        *l.header_mut() = a;
        l.send()?;
        Ok(())
    };
    send(AckHeader { seq: SEQ_READY, index: args.index as u32, ok: 1, ..AckHeader::default() })?;
    let mut rx = Receiver::new(args.part, args.index);
    let mut pending: Vec<AckHeader> = Vec::with_capacity(4);
    loop {
        let mut stop = false;
        samples.drain(|s| match rx.take(s.header(), s.payload()) {
            Taken::Ack(a) => pending.push(a),
            Taken::Nothing => {}
            Taken::Stop => stop = true,
        })?;
        for a in pending.drain(..) {
            send(a)?;
        }
        if stop {
            return Ok(());
        }
        match waiter.wait(IDLE_TIMEOUT)? {
            WaitOutcome::Ready => {}
            WaitOutcome::TimedOut => {
                return Err(BenchError::Timeout { transport: T, what: "the next payload".into(), secs: IDLE_TIMEOUT.as_secs() });
            }
            WaitOutcome::Interrupted => return Err(BenchError::Interrupted),
        }
    }
}
