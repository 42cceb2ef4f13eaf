//! The copying transports: a Unix domain socket and TCP loopback, one connection per
//! receiver. The sender writes each frame (header + payload) to every connection in turn;
//! each receiver reads it into its buffer and acks (latency) or counts it (sustained).

use std::io::{self, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use laco_bus::isolation::{RunNode, monotonic_ns};

use super::payload::{AckHeader, Crcs, FLAG_TOUCH_ALL, Frames, Plan, ProbeHeader, Producer, Receiver, SEQ_END, SEQ_STOP, Taken};
use super::process::Peers;
use super::{BenchError, BenchOptions, BenchRow, IDLE_TIMEOUT, POLL_SOCKET, PeerArgs, PeerPart, Touch, Transport};

/// seq, len, send_ns (u64), crc, flags (u32), little endian.
pub(super) const FRAME_HEADER: usize = 32;
/// seq, recv_ns, received, missed (u64), index, ok (u32), little endian.
pub(super) const ACK_LEN: usize = 40;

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

fn put_u32(buf: &mut [u8], at: usize, v: u32) {
    buf[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

fn get_u32(buf: &[u8], at: usize) -> u32 {
    let mut b = [0u8; 4];
    b.copy_from_slice(&buf[at..at + 4]);
    u32::from_le_bytes(b)
}

pub(super) fn put_header(buf: &mut [u8], h: &ProbeHeader) {
    put_u64(buf, 0, h.seq);
    put_u64(buf, 8, h.len);
    put_u64(buf, 16, h.send_ns);
    put_u32(buf, 24, h.crc);
    put_u32(buf, 28, h.flags);
}

pub(super) fn get_header(buf: &[u8]) -> ProbeHeader {
    ProbeHeader { seq: get_u64(buf, 0), len: get_u64(buf, 8), send_ns: get_u64(buf, 16), crc: get_u32(buf, 24), flags: get_u32(buf, 28) }
}

pub(super) fn put_ack(buf: &mut [u8; ACK_LEN], a: &AckHeader) {
    put_u64(buf, 0, a.seq);
    put_u64(buf, 8, a.recv_ns);
    put_u64(buf, 16, a.received);
    put_u64(buf, 24, a.missed);
    put_u32(buf, 32, a.index);
    put_u32(buf, 36, a.ok);
}

pub(super) fn get_ack(buf: &[u8; ACK_LEN]) -> AckHeader {
    AckHeader { seq: get_u64(buf, 0), recv_ns: get_u64(buf, 8), received: get_u64(buf, 16), missed: get_u64(buf, 24), index: get_u32(buf, 32), ok: get_u32(buf, 36) }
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

/// Accepts `n` connections from `listener` (non-blocking), watching the peers.
fn accept(listener: &dyn Fn() -> io::Result<Stream>, n: usize, peers: &mut Peers, t: Transport, node: &RunNode) -> Result<Vec<Stream>, BenchError> {
    let start = Instant::now();
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        match listener() {
            Ok(s) => {
                s.setup(t)?;
                out.push(s);
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock || e.kind() == io::ErrorKind::Interrupted => {
                peers.check_alive()?;
                if node.termination_requested() {
                    return Err(BenchError::Interrupted);
                }
                if start.elapsed() > IDLE_TIMEOUT {
                    return Err(BenchError::Timeout { transport: t, what: "the peers to connect".into(), secs: IDLE_TIMEOUT.as_secs() });
                }
                // Not the measured path: the peers are still starting.
                std::thread::sleep(Duration::from_millis(2));
            }
            Err(e) => return Err(io_err(t, "accepting a peer's connection")(e)),
        }
    }
    Ok(out)
}

/// Connections to `receivers` freshly started peers of `part`, in accept order.
struct Connected {
    streams: Vec<Stream>,
    peers: Peers,
    _file: Option<SocketFile>,
}

fn connect(node: &RunNode, t: Transport, opts: &BenchOptions, part: PeerPart, receivers: usize) -> Result<Connected, BenchError> {
    let run = node.run().id();
    if t == Transport::Uds {
        let path = std::env::temp_dir().join(format!("{}uds", run.prefix()));
        let _ = std::fs::remove_file(&path);
        let l = UnixListener::bind(&path).map_err(io_err(t, format!("binding {}", path.display())))?;
        let file = SocketFile(path.clone());
        l.set_nonblocking(true).map_err(io_err(t, "configuring the listener"))?;
        let mut peers = Peers::spawn(opts, run, t, part, receivers, Some(&path.to_string_lossy()))?;
        let streams = accept(&|| l.accept().map(|(s, _)| Stream::Unix(s)), receivers, &mut peers, t, node)?;
        return Ok(Connected { streams, peers, _file: Some(file) });
    }
    let l = TcpListener::bind("127.0.0.1:0").map_err(io_err(t, "binding 127.0.0.1:0"))?;
    let addr = l.local_addr().map_err(io_err(t, "reading the listener's address"))?;
    l.set_nonblocking(true).map_err(io_err(t, "configuring the listener"))?;
    let mut peers = Peers::spawn(opts, run, t, part, receivers, Some(&addr.to_string()))?;
    let streams = accept(&|| l.accept().map(|(s, _)| Stream::Tcp(s)), receivers, &mut peers, t, node)?;
    Ok(Connected { streams, peers, _file: None })
}

/// Sends a payload-less control frame to every receiver.
fn control(streams: &mut [Stream], seq: u64, len: u64, t: Transport, node: &RunNode) -> Result<(), BenchError> {
    let mut frame = [0u8; FRAME_HEADER];
    put_header(&mut frame, &ProbeHeader { seq, len, ..ProbeHeader::default() });
    for s in streams.iter_mut() {
        write_full(s, &frame, t, node, "a control message")?;
    }
    Ok(())
}

/// Reads one ack (or report) from every receiver, in connection order.
fn read_acks(streams: &mut [Stream], t: Transport, node: &RunNode, out: &mut Vec<AckHeader>) -> Result<(), BenchError> {
    let mut buf = [0u8; ACK_LEN];
    out.clear();
    for s in streams.iter_mut() {
        read_full(s, &mut buf, t, node, "an ack")?;
        out.push(get_ack(&buf));
    }
    Ok(())
}

/// The latency part with `receivers` receivers.
pub(crate) fn latency(node: &RunNode, t: Transport, receivers: usize, opts: &BenchOptions, plans: &[Plan], crcs: &Crcs) -> Result<Vec<BenchRow>, BenchError> {
    let Connected { mut streams, mut peers, _file } = connect(node, t, opts, PeerPart::Latency, receivers)?;
    // One send buffer per size, its payload produced once up front (or before every send
    // with `write_payload`).
    let mut frames = Frames::new(plans, FRAME_HEADER);
    let mut producer = Producer::new(opts.write_payload);
    let mut acks = Vec::with_capacity(receivers);
    let rows = super::measure(t, receivers, plans, |plan, seq| {
        let frame = frames.get(plan.size)?;
        producer.write(&mut frame[FRAME_HEADER..], seq);
        let (crc, flags) = if plan.touch == Touch::All { (crcs.get(plan.size, seq), FLAG_TOUCH_ALL) } else { (0, 0) };
        let t0 = monotonic_ns();
        put_header(frame, &ProbeHeader { seq, len: plan.size as u64, send_ns: t0, crc, flags });
        for s in streams.iter_mut() {
            write_full(s, frame, t, node, "a payload")?;
        }
        read_acks(&mut streams, t, node, &mut acks)?;
        super::judge(t, plan.size, seq, t0, monotonic_ns(), &acks)
    })
    .map_err(|e| peers.explain(e))?;
    control(&mut streams, SEQ_STOP, 0, t, node)?;
    peers.finish()?;
    Ok(rows)
}

/// The sustained part with `receivers` receivers: each size streamed, then reported.
pub(crate) fn sustained(node: &RunNode, t: Transport, receivers: usize, opts: &BenchOptions, crcs: &Crcs) -> Result<Vec<BenchRow>, BenchError> {
    let Connected { mut streams, mut peers, _file } = connect(node, t, opts, PeerPart::Sustained, receivers)?;
    let mut producer = Producer::new(opts.write_payload);
    let mut rows = Vec::new();
    let mut reports = Vec::with_capacity(receivers);
    for &size in &opts.sustained_sizes {
        let mut frame = vec![0u8; FRAME_HEADER + size];
        let mut run = |secs: f64, max: u64| -> Result<(u64, u64), BenchError> {
            let (sent, start) = stream(node, t, &mut streams, &mut frame, &mut producer, crcs, (secs, max))?;
            control(&mut streams, SEQ_END, sent, t, node)?;
            read_acks(&mut streams, t, node, &mut reports)?;
            Ok((sent, start))
        };
        // Untimed warm-up, as for iceoryx2 (its report is discarded).
        run(IDLE_TIMEOUT.as_secs_f64(), 64).map_err(|e| peers.explain(e))?;
        let (sent, start) = run(opts.sustained_secs, u64::MAX).map_err(|e| peers.explain(e))?;
        rows.push(super::sustained_row(t, size, sent, None, start, &reports)?);
    }
    control(&mut streams, SEQ_STOP, 0, t, node)?;
    peers.finish()?;
    Ok(rows)
}

/// Writes `frame`'s payload to every receiver back-to-back for `until.0` seconds or
/// `until.1` messages, whichever comes first (a write blocks while a receiver's socket
/// buffer is full); returns (sent, the first send's clock).
fn stream(node: &RunNode, t: Transport, streams: &mut [Stream], frame: &mut [u8], producer: &mut Producer, crcs: &Crcs, until: (f64, u64)) -> Result<(u64, u64), BenchError> {
    let size = frame.len() - FRAME_HEADER;
    let deadline = Instant::now() + Duration::from_secs_f64(until.0);
    let start = monotonic_ns();
    let mut sent = 0u64;
    while sent < until.1 && Instant::now() < deadline {
        let seq = sent + 1;
        producer.write(&mut frame[FRAME_HEADER..], seq);
        let h = ProbeHeader { seq, len: size as u64, send_ns: monotonic_ns(), crc: crcs.get(size, seq), flags: FLAG_TOUCH_ALL };
        put_header(frame, &h);
        for s in streams.iter_mut() {
            write_full(s, frame, t, node, "a payload")?;
        }
        sent += 1;
    }
    Ok((sent, start))
}

/// A receiver: reads every frame into its buffer, checks it and answers as its part says.
pub(crate) fn peer(node: &RunNode, t: Transport, args: &PeerArgs, connect: &str) -> Result<(), BenchError> {
    let mut stream = match t {
        Transport::Uds => Stream::Unix(UnixStream::connect(connect).map_err(io_err(t, format!("connecting to {connect}")))?),
        _ => Stream::Tcp(TcpStream::connect(connect).map_err(io_err(t, format!("connecting to {connect}")))?),
    };
    stream.setup(t)?;
    let mut head = [0u8; FRAME_HEADER];
    let mut buf: Vec<u8> = Vec::new();
    let mut ack = [0u8; ACK_LEN];
    let mut rx = Receiver::new(args.part, args.index);
    loop {
        read_full(&mut stream, &mut head, t, node, "a payload header")?;
        let h = get_header(&head);
        // Control messages carry no payload (a stream's end has the count sent in `len`).
        let len = if h.seq == SEQ_STOP || h.seq == SEQ_END { 0 } else { h.len };
        let len = usize::try_from(len).map_err(|_| BenchError::Protocol { transport: t, what: format!("payload length {len} too large") })?;
        if buf.len() < len {
            buf.resize(len, 0);
        }
        read_full(&mut stream, &mut buf[..len], t, node, "a payload")?;
        match rx.take(&h, &buf[..len]) {
            Taken::Stop => return Ok(()),
            Taken::Nothing => {}
            Taken::Ack(a) => {
                put_ack(&mut ack, &a);
                write_full(&mut stream, &ack, t, node, "an ack")?;
            }
        }
    }
}
