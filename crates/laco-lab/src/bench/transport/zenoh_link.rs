//! Zenoh over TCP loopback, the engine that would carry a scene across hosts
//! (`zenoh` 1.x, reliable, congestion control `Block`).
//!
//! The parent's session listens on a free port of `127.0.0.1`; every receiver's session
//! connects to it and to nothing else (`laco_bus::net`: peer mode, multicast scouting off,
//! only loopback listeners: no traffic leaves loopback). The parent puts each frame (the sockets' header and the payload) on one key,
//! and Zenoh delivers it to every receiver's subscriber; a receiver checks the payload in
//! the buffer Zenoh hands it (a copy only where Zenoh split it into several slices) and
//! puts its ack on its own key. With `Block`, a receiver that falls behind holds the sender
//! back, as the sockets do: nothing is dropped. The sender copies each message's frame
//! into the buffer it hands Zenoh before the clock starts (latency), and within the stream
//! (sustained), since Zenoh takes ownership of what it sends.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use laco_bus::isolation::{RunNode, monotonic_ns};
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

use super::payload::{AckHeader, Crcs, FLAG_TOUCH_ALL, Frames, Plan, ProbeHeader, Producer, Receiver, SEQ_END, SEQ_READY, SEQ_STOP, Taken};
use super::process::Peers;
use super::socket::{ACK_LEN, FRAME_HEADER, get_ack, get_header, put_ack, put_header};
use super::{BenchError, BenchOptions, BenchRow, IDLE_TIMEOUT, POLL_SOCKET, PeerArgs, PeerPart, Touch, Transport};

const T: Transport = Transport::Zenoh;
/// How often the parent repeats its readiness probe until every receiver answered.
const READY_EVERY: Duration = Duration::from_millis(20);

fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> BenchError {
    let what = what.into();
    move |e| BenchError::Protocol { transport: T, what: format!("{what}: {e}") }
}

fn data_key(run: &str) -> String {
    format!("laco/bench/{run}/data")
}

fn ack_key(run: &str, index: &str) -> String {
    format!("laco/bench/{run}/ack/{index}")
}

/// The parent's side of one measurement: its session, the data publisher, the receivers'
/// acks and their processes.
struct Parent {
    _session: zenoh::Session,
    publisher: Publisher<'static>,
    acks: Subscriber<FifoChannelHandler<Sample>>,
    peers: Peers,
    receivers: usize,
}

impl Parent {
    /// Opens the listening session, starts `receivers` peers connecting to it, and waits
    /// until each of them answers a probe, so that no measured message finds a receiver
    /// still joining.
    fn start(node: &RunNode, opts: &BenchOptions, part: PeerPart, receivers: usize) -> Result<Parent, BenchError> {
        let run = node.run().id();
        let (session, locator) = laco_bus::net::listening_session()?;
        let publisher = session
            .declare_publisher(data_key(run.as_str()))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zerr("declaring the publisher"))?;
        let acks = session.declare_subscriber(ack_key(run.as_str(), "*")).wait().map_err(zerr("declaring the ack subscriber"))?;
        let peers = Peers::spawn(opts, run, T, part, receivers, Some(&locator))?;
        let mut parent = Parent { _session: session, publisher, acks, peers, receivers };
        parent.wait_ready(node).map_err(|e| parent.peers.explain(e))?;
        Ok(parent)
    }

    fn wait_ready(&mut self, node: &RunNode) -> Result<(), BenchError> {
        let start = Instant::now();
        let mut ready = HashSet::new();
        let mut frame = [0u8; FRAME_HEADER];
        put_header(&mut frame, &ProbeHeader { seq: SEQ_READY, ..ProbeHeader::default() });
        while ready.len() < self.receivers {
            self.publisher.put(frame.to_vec()).wait().map_err(zerr("sending the readiness probe"))?;
            let next = Instant::now() + READY_EVERY;
            while let Some(wait) = next.checked_duration_since(Instant::now()) {
                match self.acks.recv_timeout(wait) {
                    Ok(Some(s)) => {
                        let a = ack_of(&s)?;
                        if a.seq == SEQ_READY {
                            ready.insert(a.index);
                        }
                    }
                    Ok(None) => break,
                    Err(e) => return Err(BenchError::Protocol { transport: T, what: format!("the ack subscriber closed: {e}") }),
                }
            }
            self.peers.check_alive()?;
            if node.termination_requested() {
                return Err(BenchError::Interrupted);
            }
            if start.elapsed() > IDLE_TIMEOUT {
                return Err(BenchError::Timeout { transport: T, what: format!("{} of {} receivers to join", self.receivers - ready.len(), self.receivers), secs: IDLE_TIMEOUT.as_secs() });
            }
        }
        Ok(())
    }

    fn put(&self, frame: Vec<u8>, what: &str) -> Result<(), BenchError> {
        self.publisher.put(frame).wait().map_err(zerr(format!("sending {what}")))
    }

    /// A payload-less control frame.
    fn control(&self, seq: u64, len: u64) -> Result<(), BenchError> {
        let mut frame = vec![0u8; FRAME_HEADER];
        put_header(&mut frame, &ProbeHeader { seq, len, ..ProbeHeader::default() });
        self.put(frame, "a control message")
    }

    /// One ack (or report) from every receiver, in receiver order; late answers to the
    /// readiness probe are skipped.
    fn read_acks(&mut self, node: &RunNode, out: &mut Vec<AckHeader>) -> Result<(), BenchError> {
        out.clear();
        let mut got: Vec<Option<AckHeader>> = vec![None; self.receivers];
        let mut idle = Instant::now();
        while got.iter().any(Option::is_none) {
            match self.acks.recv_timeout(POLL_SOCKET) {
                Ok(Some(s)) => {
                    let a = ack_of(&s)?;
                    if a.seq == SEQ_READY {
                        continue;
                    }
                    let slot = got
                        .get_mut(a.index as usize)
                        .ok_or_else(|| BenchError::Protocol { transport: T, what: format!("an ack from receiver {} of {}", a.index, self.receivers) })?;
                    if slot.is_some() {
                        return Err(BenchError::Protocol { transport: T, what: format!("two acks from receiver {} for one message", a.index) });
                    }
                    *slot = Some(a);
                    idle = Instant::now();
                }
                Ok(None) => {
                    self.peers.check_alive()?;
                    if node.termination_requested() {
                        return Err(BenchError::Interrupted);
                    }
                    if idle.elapsed() > IDLE_TIMEOUT {
                        return Err(BenchError::Timeout { transport: T, what: "an ack".into(), secs: IDLE_TIMEOUT.as_secs() });
                    }
                }
                Err(e) => return Err(BenchError::Protocol { transport: T, what: format!("the ack subscriber closed: {e}") }),
            }
        }
        out.extend(got.into_iter().flatten());
        Ok(())
    }
}

fn ack_of(s: &Sample) -> Result<AckHeader, BenchError> {
    let bytes = s.payload().to_bytes();
    let buf: &[u8; ACK_LEN] = bytes.as_ref().try_into().map_err(|_| BenchError::Protocol { transport: T, what: format!("an ack of {} bytes instead of {ACK_LEN}", bytes.len()) })?;
    Ok(get_ack(buf))
}

/// The latency part with `receivers` receivers.
pub(crate) fn latency(node: &RunNode, receivers: usize, opts: &BenchOptions, plans: &[Plan], crcs: &Crcs) -> Result<Vec<BenchRow>, BenchError> {
    let mut parent = Parent::start(node, opts, PeerPart::Latency, receivers)?;
    let mut frames = Frames::new(plans, FRAME_HEADER);
    let mut producer = Producer::new(opts.write_payload);
    let mut acks = Vec::with_capacity(receivers);
    let rows = super::measure(T, receivers, plans, |plan, seq| {
        let frame = frames.get(plan.size)?;
        producer.write(&mut frame[FRAME_HEADER..], seq);
        let (crc, flags) = if plan.touch == Touch::All { (crcs.get(plan.size, seq), FLAG_TOUCH_ALL) } else { (0, 0) };
        // Zenoh takes the buffer it sends: the copy is made before the clock starts.
        let mut out = frame.clone();
        let t0 = monotonic_ns();
        put_header(&mut out, &ProbeHeader { seq, len: plan.size as u64, send_ns: t0, crc, flags });
        parent.put(out, "a payload")?;
        parent.read_acks(node, &mut acks)?;
        super::judge(T, plan.size, seq, t0, monotonic_ns(), &acks)
    })
    .map_err(|e| parent.peers.explain(e))?;
    parent.control(SEQ_STOP, 0)?;
    parent.peers.finish()?;
    Ok(rows)
}

/// The sustained part with `receivers` receivers: each size streamed, then reported.
pub(crate) fn sustained(node: &RunNode, receivers: usize, opts: &BenchOptions, crcs: &Crcs) -> Result<Vec<BenchRow>, BenchError> {
    let mut parent = Parent::start(node, opts, PeerPart::Sustained, receivers)?;
    let mut producer = Producer::new(opts.write_payload);
    let mut rows = Vec::new();
    let mut reports = Vec::with_capacity(receivers);
    for &size in &opts.sustained_sizes {
        let mut frame = vec![0u8; FRAME_HEADER + size];
        let mut stream = Stream { frame: &mut frame, producer: &mut producer, crcs };
        // Untimed warm-up, as for the other transports (its report is discarded).
        let warm = stream.run(&mut parent, node, &mut reports, IDLE_TIMEOUT.as_secs_f64(), 64);
        warm.map_err(|e| parent.peers.explain(e))?;
        let measured = stream.run(&mut parent, node, &mut reports, opts.sustained_secs, u64::MAX);
        let (sent, start) = measured.map_err(|e| parent.peers.explain(e))?;
        rows.push(super::sustained_row(T, size, sent, None, start, &reports)?);
    }
    parent.control(SEQ_STOP, 0)?;
    parent.peers.finish()?;
    Ok(rows)
}

/// One size's stream of the sustained part.
struct Stream<'a> {
    frame: &'a mut Vec<u8>,
    producer: &'a mut Producer,
    crcs: &'a Crcs,
}

impl Stream<'_> {
    /// Puts the frame back-to-back for `secs` seconds or `max` messages, whichever comes
    /// first (a put blocks while Zenoh's queue towards a receiver is full), then ends the
    /// stream and reads every receiver's report; returns (sent, the first send's clock).
    fn run(&mut self, parent: &mut Parent, node: &RunNode, reports: &mut Vec<AckHeader>, secs: f64, max: u64) -> Result<(u64, u64), BenchError> {
        let size = self.frame.len() - FRAME_HEADER;
        let deadline = Instant::now() + Duration::from_secs_f64(secs);
        let start = monotonic_ns();
        let mut sent = 0u64;
        while sent < max && Instant::now() < deadline {
            let seq = sent + 1;
            self.producer.write(&mut self.frame[FRAME_HEADER..], seq);
            let h = ProbeHeader { seq, len: size as u64, send_ns: monotonic_ns(), crc: self.crcs.get(size, seq), flags: FLAG_TOUCH_ALL };
            put_header(self.frame, &h);
            parent.put(self.frame.clone(), "a payload")?;
            sent += 1;
        }
        parent.control(SEQ_END, sent)?;
        parent.read_acks(node, reports)?;
        Ok((sent, start))
    }
}

/// A receiver: connects to the parent's locator, checks every frame in the buffer Zenoh
/// delivers, and answers as its part says.
pub(crate) fn peer(node: &RunNode, args: &PeerArgs, connect: &str) -> Result<(), BenchError> {
    if !laco_bus::net::is_loopback(connect) {
        return Err(BenchError::Options(format!("--connect {connect:?}: the zenoh benchmark connects over loopback only (tcp/127.0.0.1:PORT)")));
    }
    let run = node.run().id();
    let session = laco_bus::net::session(&[], &[connect])?;
    let data = session.declare_subscriber(data_key(run.as_str())).wait().map_err(zerr("declaring the payload subscriber"))?;
    let acks = session
        .declare_publisher(ack_key(run.as_str(), &args.index.to_string()))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zerr("declaring the ack publisher"))?;
    let mut rx = Receiver::new(args.part, args.index);
    let mut idle = Instant::now();
    loop {
        let s = match data.recv_timeout(POLL_SOCKET) {
            Ok(Some(s)) => s,
            Ok(None) => {
                if node.termination_requested() {
                    return Err(BenchError::Interrupted);
                }
                if idle.elapsed() > IDLE_TIMEOUT {
                    return Err(BenchError::Timeout { transport: T, what: "a payload".into(), secs: IDLE_TIMEOUT.as_secs() });
                }
                continue;
            }
            Err(e) => return Err(BenchError::Protocol { transport: T, what: format!("the payload subscriber closed: {e}") }),
        };
        idle = Instant::now();
        let bytes = s.payload().to_bytes();
        if bytes.len() < FRAME_HEADER {
            return Err(BenchError::Protocol { transport: T, what: format!("a frame of {} bytes, shorter than its header", bytes.len()) });
        }
        let h = get_header(&bytes[..FRAME_HEADER]);
        let mut ack = [0u8; ACK_LEN];
        if h.seq == SEQ_READY {
            put_ack(&mut ack, &AckHeader { seq: SEQ_READY, index: args.index as u32, ok: 1, ..AckHeader::default() });
            acks.put(ack.to_vec()).wait().map_err(zerr("answering the readiness probe"))?;
            continue;
        }
        match rx.take(&h, &bytes[FRAME_HEADER..]) {
            Taken::Stop => return Ok(()),
            Taken::Nothing => {}
            Taken::Ack(a) => {
                put_ack(&mut ack, &a);
                acks.put(ack.to_vec()).wait().map_err(zerr("sending an ack"))?;
            }
        }
    }
}
