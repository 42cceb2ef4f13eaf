//! The bridge of one host of a run split across hosts (`laco process bridge --host k`,
//! `laco run --hosts`): it joins its host's iceoryx2 domain to the others over Zenoh.
//!
//! The hosts form a star around host 0, the orchestrator's, whose bridge (the hub) listens
//! at the session's [`Session::hub`]; host k's bridge connects to it. Each bridge holds its
//! domain's [`BridgeEnds`] and, per pass:
//! 1. publishes in its domain what the other side sent (observations and permits for its
//!    own agents, controls and payloads for domain 0, payloads of the other hosts' agents);
//!    the hub also passes each payload from host j on to every other host k ≠ j;
//! 2. sends out the payloads its domain's agents published (the hub: to every other host;
//!    host k: to the hub);
//! 3. sends out the observations of vehicles placed elsewhere (the hub);
//! 4. sends out permits (the hub) and controls (host k), after taking its domain's payloads
//!    once more: a permit names payloads the orchestrator has read, and a control follows
//!    its agent's payload of the tick, so those payloads are already queued here and go
//!    first. Frames travel on one Zenoh key per direction and host, in order, so a
//!    receiver has every payload its permit names, and the orchestrator every payload of a
//!    tick before that tick's truth: the split run decides exactly as one host does.
//!
//! The orchestrator, the simulator and the channel model stay in domain 0, the one
//! authority over what is delivered; a bridge only carries samples
//! ([`laco_proto::bridge`]). It runs until it is stopped (SIGTERM, SIGINT) or killed; a
//! bridge that dies leaves its host's vehicles without observations, and the simulator
//! ends them with a communication timeout.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use std::sync::mpsc;

use laco_bus::{Run, RunGuard, RunId, SlicePublisher, WaitOutcome, Waiter, Wakeup, WakeupListener, net};
use laco_proto::bridge::Frame;
use laco_proto::ports::{BridgeEnds, Sizing};
use laco_proto::{CommMode, Session};
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

use crate::error::RunError;

/// How often host k's bridge probes the hub until it answers.
const PROBE_EVERY: Duration = Duration::from_millis(20);
/// How long host k's bridge waits for the hub's answer.
const LINK_TIMEOUT: Duration = Duration::from_secs(60);
/// How long a pass that moved nothing sleeps at most. It wakes as soon as a port of its
/// domain or the link has something (the link's thread rings the bridge's wake-up).
const IDLE_WAIT: Duration = Duration::from_millis(50);

/// The file a bridge writes once it is linked and its ports exist, beside the session.
pub fn ready_file(session_path: &Path, host: u32) -> PathBuf {
    session_path.with_file_name(format!("bridge{host}.ready"))
}

/// The Zenoh key of frames from the hub to host `k`. (A hub serves one route at a time,
/// on its own endpoint, so the keys need not name the run.)
fn to_host(k: u32) -> String {
    format!("laco/bridge/to/{k}")
}

/// The Zenoh key of frames from host `k` to the hub (`*`: from any host).
fn from_host(k: &str) -> String {
    format!("laco/bridge/from/{k}")
}

/// A bridge's Zenoh side: its session, a publisher per host it sends to (the hub: every
/// other host; host k: the hub), the frames for it and the wake-up its thread rings.
struct Link {
    host: u32,
    _session: zenoh::Session,
    out: Vec<(u32, Publisher<'static>)>,
    /// Frames for this host, from the link's thread ([`listen`]); an error ends the bridge.
    inbox: mpsc::Receiver<Result<Vec<u8>, String>>,
    woken: WakeupListener,
}

/// One bridge: its host, where every vehicle runs, its domain's ends and its link.
struct Bridge {
    host: u32,
    hosts: u32,
    placement: Vec<u32>,
    ends: BridgeEnds,
    link: Link,
    /// The hub: the session, sent to every host that probes. Host k: its vehicles that
    /// the simulator has ended (an observation marked inactive passed through).
    session_json: Vec<u8>,
    ended: std::cell::RefCell<Vec<u32>>,
}

/// The link's thread: hands every frame Zenoh delivers for this host to the bridge and
/// rings the bridge's wake-up `wake` (an iceoryx2 event of its domain), so a bridge asleep
/// on its domain's ports wakes for the other side too.
fn listen(run: Run, host: u32, wake: String, frames: Subscriber<FifoChannelHandler<Sample>>, to_bridge: mpsc::Sender<Result<Vec<u8>, String>>) {
    let ring = run.node(&format!("bridge{host}-link")).and_then(|node| Wakeup::open_or_create(&node, &wake)?.notifier().map(|n| (node, n)));
    let (_node, ring) = match ring {
        Ok(r) => r,
        Err(e) => {
            let _ = to_bridge.send(Err(format!("the link's wake-up: {e}")));
            return;
        }
    };
    loop {
        let item = frames.recv().map(|s| s.payload().to_bytes().into_owned()).map_err(|e| format!("the link closed: {e}"));
        let last = item.is_err();
        if to_bridge.send(item).is_err() || ring.notify().is_err() || last {
            return;
        }
    }
}

fn zerr(host: u32, what: &str) -> impl FnOnce(zenoh::Error) -> RunError + '_ {
    move |e| RunError::Setup(format!("bridge of host {host}: {what}: {e}"))
}

/// The port of `vehicle` in `ports`, or an error naming the frame that asked for it.
fn port<'p, P>(ports: &'p [(u32, P)], vehicle: u32, host: u32, what: &str) -> Result<&'p P, RunError> {
    ports
        .iter()
        .find(|(v, _)| *v == vehicle)
        .map(|(_, p)| p)
        .ok_or_else(|| RunError::Setup(format!("bridge of host {host}: a {what} frame for vehicle {vehicle}, which has no {what} service on this host")))
}

fn republish<H: laco_bus::SliceHeader>(p: &SlicePublisher<H>, header: H, body: &[u8]) -> Result<(), RunError> {
    p.publish(header, body)?;
    Ok(())
}

impl Link {
    /// Opens host `host`'s side of the link in its domain `run`: the hub listens at `hub`,
    /// host k connects to it.
    fn open(run: &Run, node: &laco_bus::RunNode, host: u32, hosts: u32, hub: &str) -> Result<Link, RunError> {
        let zs = if host == 0 { net::session(&[hub], &[])? } else { net::session(&[], &[hub])? };
        let block = |key: String| zs.declare_publisher(key).congestion_control(CongestionControl::Block).wait().map_err(zerr(host, "declaring a publisher"));
        let (out, inbox_key) = if host == 0 {
            ((1..hosts).map(|k| Ok((k, block(to_host(k))?))).collect::<Result<Vec<_>, RunError>>()?, from_host("*"))
        } else {
            (vec![(0, block(from_host(&host.to_string()))?)], to_host(host))
        };
        let frames = zs.declare_subscriber(inbox_key).wait().map_err(zerr(host, "declaring the subscriber"))?;
        // The wake-up exists before the link's thread rings it.
        let wake_name = format!("laco/bridge/{host}/link");
        let woken = Wakeup::open_or_create(node, &wake_name)?.listener()?;
        let (to_bridge, inbox) = mpsc::channel();
        let link_run = run.clone();
        std::thread::Builder::new()
            .name("bridge-link".into())
            .spawn(move || listen(link_run, host, wake_name, frames, to_bridge))
            .map_err(|e| RunError::Io { what: format!("bridge of host {host}: starting the link's thread"), source: e })?;
        Ok(Link { host, _session: zs, out, inbox, woken })
    }

    /// Sends `frame` to host `k`.
    fn send(&self, k: u32, frame: &[u8]) -> Result<(), RunError> {
        let Some((_, p)) = self.out.iter().find(|(h, _)| *h == k) else {
            return Err(RunError::Setup(format!("bridge of host {}: no link to host {k}", self.host)));
        };
        p.put(frame.to_vec()).wait().map_err(|e| RunError::Setup(format!("bridge of host {}: sending to host {k}: {e}", self.host)))
    }

    /// Host k: probes the hub until it answers with the route's session (its JSON), so
    /// nothing is sent before the link is up; gives up after `timeout`.
    fn probe_hub(&self, node: &laco_bus::RunNode, hub: &str, timeout: Duration) -> Result<Vec<u8>, RunError> {
        let since = Instant::now();
        let probe = Frame::Probe { host: self.host }.encode();
        loop {
            self.send(0, &probe)?;
            match self.inbox.recv_timeout(PROBE_EVERY) {
                Ok(Ok(bytes)) => {
                    if let Ok(Frame::Session { json, .. }) = Frame::decode(&bytes) {
                        return Ok(json.to_vec());
                    }
                }
                Ok(Err(e)) => return Err(RunError::Setup(format!("bridge of host {}: {e}", self.host))),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => return Err(RunError::Setup(format!("bridge of host {}: the link's thread ended", self.host))),
            }
            if node.termination_requested() {
                return Err(RunError::Interrupted);
            }
            if since.elapsed() > timeout {
                return Err(RunError::Setup(format!("bridge of host {}: no answer from the hub at {hub} within {} s", self.host, timeout.as_secs())));
            }
        }
    }
}

impl Link {
    /// Host k after its route: probes until the route's hub (which `laco run` stops once
    /// the simulator is done) no longer answers, at most `limit`, so that the next route's
    /// link meets the next route's hub only.
    fn await_hub_gone(&self, limit: Duration) {
        let since = Instant::now();
        let probe = Frame::Probe { host: self.host }.encode();
        while since.elapsed() < limit && self.send(0, &probe).is_ok() {
            match self.inbox.recv_timeout(Duration::from_millis(100)) {
                Ok(Ok(_)) => while self.inbox.try_recv().is_ok() {},
                _ => return,
            }
        }
    }
}

impl Bridge {
    fn send(&self, k: u32, frame: &[u8]) -> Result<(), RunError> {
        self.link.send(k, frame)
    }

    /// Where frames about `vehicle` go from here: the host of its agent (the hub), the hub
    /// (host k).
    fn toward(&self, vehicle: u32) -> u32 {
        if self.host == 0 { self.placement.get(vehicle as usize).copied().unwrap_or(0) } else { 0 }
    }

    /// One frame from the other side, published in this domain (and, at the hub, a
    /// payload passed on to the other hosts).
    fn arrived(&self, bytes: &[u8]) -> Result<(), RunError> {
        let h = self.host;
        let frame = Frame::decode(bytes).map_err(|e| RunError::Setup(format!("bridge of host {h}: {e}")))?;
        match frame {
            Frame::Probe { host } if h == 0 => self.send(host, &Frame::Session { host, json: &self.session_json }.encode())?,
            Frame::Probe { .. } | Frame::Session { .. } => {}
            Frame::Obs { vehicle, header, body } => {
                republish(port(&self.ends.obs_pubs, vehicle, h, "observation")?, header, body)?;
                if header.active == 0 {
                    let mut ended = self.ended.borrow_mut();
                    if !ended.contains(&vehicle) {
                        ended.push(vehicle);
                    }
                }
            }
            Frame::Ctrl { vehicle, header } => republish(port(&self.ends.ctrl_pubs, vehicle, h, "control")?, header, &[])?,
            Frame::Permit { vehicle, header } => republish(port(&self.ends.permit_pubs, vehicle, h, "permit")?, header, &[])?,
            Frame::Payload { sender, header, body } => {
                republish(port(&self.ends.v2v_pubs, sender, h, "payload")?, header, body)?;
                if h == 0 {
                    let from = self.toward(sender);
                    for k in (1..self.hosts).filter(|&k| k != from) {
                        self.send(k, bytes)?;
                    }
                }
            }
        }
        Ok(())
    }

    /// Sends out every payload this domain's agents published; returns how many.
    fn payloads_out(&self) -> Result<usize, RunError> {
        let mut frames = Vec::new();
        for (sender, sub) in &self.ends.v2v_subs {
            sub.drain(|s| {
                if s.header().sender == *sender {
                    frames.push(Frame::Payload { sender: *sender, header: *s.header(), body: s.payload() }.encode());
                }
            })?;
        }
        let targets: Vec<u32> = if self.host == 0 { (1..self.hosts).collect() } else { vec![0] };
        for f in &frames {
            for &k in &targets {
                self.send(k, f)?;
            }
        }
        Ok(frames.len())
    }

    /// One pass (the module docs' steps 1 to 4); returns how many samples it moved.
    fn pass(&self) -> Result<usize, RunError> {
        let mut moved = 0;
        loop {
            match self.link.inbox.try_recv() {
                Ok(Ok(bytes)) => {
                    self.arrived(&bytes)?;
                    moved += 1;
                }
                Ok(Err(e)) => return Err(RunError::Setup(format!("bridge of host {}: {e}", self.host))),
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => return Err(RunError::Setup(format!("bridge of host {}: the link's thread ended", self.host))),
            }
        }
        moved += self.payloads_out()?;
        let mut frames: Vec<(u32, Vec<u8>)> = Vec::new();
        for (v, sub) in &self.ends.obs_subs {
            sub.drain(|s| frames.push((*v, Frame::Obs { vehicle: *v, header: *s.header(), body: s.payload() }.encode())))?;
        }
        let observations = frames.len();
        for (v, sub) in &self.ends.permit_subs {
            sub.drain(|s| frames.push((*v, Frame::Permit { vehicle: *v, header: *s.header() }.encode())))?;
        }
        for (v, sub) in &self.ends.ctrl_subs {
            sub.drain(|s| frames.push((*v, Frame::Ctrl { vehicle: *v, header: *s.header() }.encode())))?;
        }
        if frames.len() > observations {
            // Permits and controls only after the payloads queued before them.
            moved += self.payloads_out()?;
        }
        for (v, f) in &frames {
            self.send(self.toward(*v), f)?;
        }
        Ok(moved + frames.len())
    }

    /// Whether every vehicle placed on this host has ended (host k).
    fn all_ended(&self) -> bool {
        let ended = self.ended.borrow();
        self.placement.iter().enumerate().filter(|(_, h)| **h == self.host).all(|(v, _)| ended.contains(&(v as u32)))
    }

    /// Passes until `done` says so after a pass, or the bridge is stopped (SIGTERM,
    /// SIGINT), sleeping on its domain's ports and its link in between.
    fn run(&self, node: &laco_bus::RunNode, done: impl Fn(&Bridge, Duration) -> bool) -> Result<(), RunError> {
        let waiter = Waiter::new(node)?;
        let e = &self.ends;
        let mut attached = vec![waiter.attach(&self.link.woken)?];
        for (_, s) in &e.obs_subs {
            attached.push(waiter.attach(s)?);
        }
        for (_, s) in &e.permit_subs {
            attached.push(waiter.attach(s)?);
        }
        for (_, s) in &e.ctrl_subs {
            attached.push(waiter.attach(s)?);
        }
        for (_, s) in &e.v2v_subs {
            attached.push(waiter.attach(s)?);
        }
        let mut last_heard = Instant::now();
        loop {
            let mut moved = self.pass()?;
            if moved == 0 {
                self.link.woken.clear()?;
                // Rung between the pass and the clear: look again before sleeping.
                moved = self.pass()?;
            }
            if moved > 0 {
                last_heard = Instant::now();
            }
            if done(self, last_heard.elapsed()) {
                return Ok(());
            }
            if moved == 0 && waiter.wait(IDLE_WAIT)? == WaitOutcome::Interrupted {
                return Err(RunError::Interrupted);
            }
        }
    }
}

/// The session's placement checked for host `host`: the number of hosts.
fn hosts_of(session: &Session, host: u32, what: &str) -> Result<u32, RunError> {
    let hosts = session.placement.iter().max().map_or(0, |&h| h + 1);
    if session.placement.is_empty() || host >= hosts {
        return Err(RunError::Setup(format!("bridge of host {host}: {what} places its vehicles on {hosts} host(s)")));
    }
    Ok(hosts)
}

/// Runs the bridge that `laco run` starts for host `host` of session `session_path`, in
/// the iceoryx2 run `run_id` of its domain, until it is stopped: its domain's ends, the
/// link (host k: once the hub answers), the ready file, then passes.
pub fn serve(session_path: &Path, run_id: &str, host: u32) -> Result<(), RunError> {
    let session = Session::load(session_path)?;
    let hosts = hosts_of(&session, host, &format!("the session {}", session_path.display()))?;
    let Some(hub) = session.hub.clone() else {
        return Err(RunError::Setup(format!("bridge of host {host}: the session {} names no hub to link to", session_path.display())));
    };
    let run = Run::new(RunId::parse(run_id)?)?;
    let node = run.node(&format!("bridge{host}"))?;
    let sends = session.comm != CommMode::Noncollab;
    let ends = if host == 0 { BridgeEnds::open_hub(&node, &session.placement, sends)? } else { BridgeEnds::create_host(&node, host, &session.placement, &Sizing::of(&session))? };
    let link = Link::open(&run, &node, host, hosts, &hub)?;
    if host != 0 {
        link.probe_hub(&node, &hub, LINK_TIMEOUT)?;
    }
    let session_json = std::fs::read(session_path).map_err(|e| RunError::Io { what: format!("{}", session_path.display()), source: e })?;
    let bridge = Bridge { host, hosts, placement: session.placement.clone(), ends, link, session_json, ended: Default::default() };
    let ready = ready_file(session_path, host);
    std::fs::write(&ready, b"").map_err(|e| RunError::Io { what: format!("{}", ready.display()), source: e })?;
    tracing::info!(host, hub, "bridge linked");
    match bridge.run(&node, |_, _| false) {
        Err(RunError::Interrupted) => Ok(()),
        other => other,
    }
}

/// What `laco host` does (see [`join`]).
#[derive(Clone, Debug)]
pub struct JoinOptions {
    /// The hub's endpoint, as this machine reaches it (`tcp/HOST:PORT`).
    pub hub: String,
    /// This host's index in the run's hosts (1, 2, …).
    pub host: u32,
    /// Where each route's session copy and agent logs go.
    pub work_dir: PathBuf,
    /// Routes to serve before returning (`None`: until stopped).
    pub routes: Option<usize>,
    /// How long to wait for a route's hub.
    pub wait: Duration,
    /// The binary to spawn agents from.
    pub program: PathBuf,
}

/// How long a joined host waits with nothing from the hub before it gives a route up.
const HUB_SILENCE: Duration = Duration::from_secs(120);

/// A host that joins a run from another machine (`laco host`): route after route, it links
/// to the hub, receives the route's session, creates its own domain with the services its
/// agents open, spawns the agents of the vehicles placed on it, and bridges until they have
/// all ended; then it removes its domain and waits for the next route. The orchestrator
/// on host 0 stays the one authority; this host only runs agents.
pub fn join(o: &JoinOptions) -> Result<usize, RunError> {
    if o.host == 0 {
        return Err(RunError::Setup("--host 0 is the orchestrator's (laco run); a joining host is 1 or more".into()));
    }
    let mut served = 0;
    let mut last = None;
    while o.routes.is_none_or(|n| served < n) {
        last = Some(join_route(o, last.as_deref())?);
        served += 1;
    }
    Ok(served)
}

/// One route of [`join`], after the route whose domain-0 run id is `last`; returns this
/// route's.
fn join_route(o: &JoinOptions, last: Option<&str>) -> Result<String, RunError> {
    let guard = RunGuard::generate()?;
    let run = guard.run().clone();
    let node = run.node(&format!("bridge{}", o.host))?;
    let since = Instant::now();
    // The link's host count is the hub's business: this side sends to the hub only.
    let link = Link::open(&run, &node, o.host, o.host + 1, &o.hub)?;
    let mut session = loop {
        let json = link.probe_hub(&node, &o.hub, o.wait.saturating_sub(since.elapsed()))?;
        let session: Session = serde_json::from_slice(&json).map_err(|e| RunError::Setup(format!("host {}: the hub at {} sent a session that cannot be read: {e}", o.host, o.hub)))?;
        // The last route's hub answers until `laco run` stops it: wait for the next one
        // (Zenoh connects again to the endpoint when the next route's hub listens there).
        if last != Some(session.run_id.as_str()) {
            break session;
        }
        std::thread::sleep(PROBE_EVERY);
    };
    let hosts = hosts_of(&session, o.host, &format!("the session from {}", o.hub))?;
    let dir = o.work_dir.join(guard.run().id().to_string());
    std::fs::create_dir_all(&dir).map_err(|e| RunError::Io { what: format!("{}", dir.display()), source: e })?;
    // Results and recordings are the simulator's, on host 0.
    session.record = None;
    let session_path = dir.join("session.json");
    session.save(&session_path)?;
    let ends = BridgeEnds::create_host(&node, o.host, &session.placement, &Sizing::of(&session))?;
    let placement = session.placement.clone();
    let bridge = Bridge { host: o.host, hosts, placement: placement.clone(), ends, link, session_json: Vec::new(), ended: Default::default() };
    let mut agents = Vec::new();
    for (v, _) in placement.iter().enumerate().filter(|(_, h)| **h == o.host) {
        let log = dir.join(format!("agent{v}.log"));
        let err = std::fs::File::create(&log).map_err(|e| RunError::Io { what: format!("{}", log.display()), source: e })?;
        let args = ["process".to_string(), "agent".into(), "--vehicle".into(), v.to_string(), "--run-id".into(), run.id().to_string(), "--session".into(), session_path.display().to_string()];
        let child = std::process::Command::new(&o.program)
            .args(&args)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::from(err))
            .spawn()
            .map_err(|e| RunError::Io { what: format!("spawning {} {}", o.program.display(), args.join(" ")), source: e })?;
        agents.push(child);
    }
    tracing::info!(host = o.host, hub = o.hub, route = session.route.name, agents = agents.len(), "joined a route");
    let result = bridge.run(&node, |b, silent| b.all_ended() || silent > HUB_SILENCE);
    if result.is_ok() && !bridge.all_ended() {
        tracing::warn!(host = o.host, "nothing from the hub for {} s: giving the route up", HUB_SILENCE.as_secs());
    }
    // Agents end with their vehicles; any still running (a route given up) is stopped.
    let deadline = Instant::now() + Duration::from_secs(5);
    for c in &mut agents {
        while matches!(c.try_wait(), Ok(None)) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
    bridge.link.await_hub_gone(Duration::from_secs(10));
    drop(bridge);
    drop(node);
    guard.cleanup()?;
    let _ = std::fs::remove_dir_all(&dir);
    result.map(|()| session.run_id)
}
