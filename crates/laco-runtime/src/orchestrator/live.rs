//! `laco run --live [ADDR]`: the channels of a route's recording served while it runs, on
//! a Foxglove WebSocket (protocol `foxglove.websocket.v1`, JSON messages with JSON
//! Schemas: the same topics, schemas and bodies as the MCAP file,
//! `laco_proto::record::mcap`).
//!
//! One [`LiveServer`] serves a whole `laco run`, route after route. A thread accepts
//! connections: the handshake, `serverInfo` and the channels known so far (`advertise`).
//! The orchestrator's thread does everything else between ticks ([`LiveFeed::pump`]): it
//! reads the simulator's tick records as they are written (the recording's
//! `ticks.jsonl`), turns them into the recording's messages and sends each to the clients
//! subscribed to its channel, after reading their `subscribe` and `unsubscribe` requests.
//! With no client connected it only reads the new bytes of the file. Messages are stamped
//! with the wall clock (a live view follows the clock), their bodies as the MCAP file has
//! them otherwise. A client that stops reading or goes away is dropped; the run goes on.

use std::collections::BTreeMap;
use std::io::Read;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use laco_proto::record::mcap::{Channel, Message, channels, map_message, tick_messages, v2v_message};
use laco_proto::record::{TickRecord, V2vRecord};
use serde_json::{Value, json};
use tungstenite::handshake::server::{Request, Response};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message as WsMessage, WebSocket};

use crate::error::RunError;

/// The WebSocket subprotocol Foxglove speaks.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Where `--live` serves without an address.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";
/// What a client may leave unread before it is dropped.
const MAX_CLIENT_BACKLOG: usize = 64 << 20;

/// One connected viewer: its socket (non-blocking once connected) and, per channel id,
/// the subscription id it chose.
struct Client {
    ws: WebSocket<TcpStream>,
    subs: BTreeMap<u32, u32>,
    peer: SocketAddr,
}

#[derive(Default)]
struct State {
    clients: Vec<Client>,
    /// Every channel advertised so far, by id (topics keep their id across routes).
    channels: BTreeMap<u32, Channel>,
    /// The current route's map: sent to whoever subscribes to `/scene`.
    latched: Option<Message>,
}

impl State {
    fn id_of(&self, topic: &str) -> Option<u32> {
        self.channels.iter().find(|(_, c)| c.topic == topic).map(|(&id, _)| id)
    }
}

/// The live server of one run (see the module docs).
pub struct LiveServer {
    addr: SocketAddr,
    state: Arc<Mutex<State>>,
    stop: Arc<AtomicBool>,
    accept: Option<std::thread::JoinHandle<()>>,
}

impl std::fmt::Debug for LiveServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveServer").field("addr", &self.addr).finish_non_exhaustive()
    }
}

fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

fn advertise(channels: &BTreeMap<u32, Channel>) -> String {
    let list: Vec<Value> = channels
        .iter()
        .map(|(id, c)| json!({"id": id, "topic": c.topic, "encoding": "json", "schemaName": c.schema_name, "schema": c.schema, "schemaEncoding": "jsonschema"}))
        .collect();
    json!({"op": "advertise", "channels": list}).to_string()
}

/// A binary message frame: opcode 1, the subscription id, the time, the JSON body.
fn frame(sub: u32, ns: u64, body: &Value) -> WsMessage {
    let text = body.to_string();
    let mut b = Vec::with_capacity(13 + text.len());
    b.push(1u8);
    b.extend_from_slice(&sub.to_le_bytes());
    b.extend_from_slice(&ns.to_le_bytes());
    b.extend_from_slice(text.as_bytes());
    WsMessage::binary(b)
}

/// Whether a tungstenite error only says "not now" (a non-blocking socket).
fn would_block(e: &tungstenite::Error) -> bool {
    matches!(e, tungstenite::Error::Io(io) if io.kind() == std::io::ErrorKind::WouldBlock)
}

/// The handshake (answering with Foxglove's subprotocol), then `serverInfo` and the
/// channels known so far; the socket is non-blocking afterwards.
fn connect(stream: TcpStream, state: &Mutex<State>) -> Result<(), String> {
    let peer = stream.peer_addr().map_err(|e| e.to_string())?;
    stream.set_nodelay(true).map_err(|e| e.to_string())?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).map_err(|e| e.to_string())?;
    let answer = |req: &Request, mut resp: Response| {
        let asked = req.headers().get("Sec-WebSocket-Protocol").and_then(|v| v.to_str().ok()).unwrap_or("");
        if asked.split(',').any(|p| p.trim() == SUBPROTOCOL)
            && let Ok(v) = SUBPROTOCOL.parse()
        {
            resp.headers_mut().insert("Sec-WebSocket-Protocol", v);
        }
        Ok(resp)
    };
    let config = WebSocketConfig::default().max_write_buffer_size(MAX_CLIENT_BACKLOG);
    let mut ws = tungstenite::accept_hdr_with_config(stream, answer, Some(config)).map_err(|e| format!("handshake with {peer}: {e}"))?;
    let info = json!({"op": "serverInfo", "name": "laco", "capabilities": [], "supportedEncodings": ["json"], "metadata": {}, "sessionId": format!("{}", now_ns())});
    let mut st = state.lock().map_err(|_| "live state poisoned".to_string())?;
    ws.send(WsMessage::text(info.to_string())).map_err(|e| e.to_string())?;
    if !st.channels.is_empty() {
        ws.send(WsMessage::text(advertise(&st.channels))).map_err(|e| e.to_string())?;
    }
    ws.get_ref().set_nonblocking(true).map_err(|e| e.to_string())?;
    tracing::info!(%peer, "live viewer connected");
    st.clients.push(Client { ws, subs: BTreeMap::new(), peer });
    Ok(())
}

impl LiveServer {
    /// Listens on `addr` (`host:port`; port 0 picks a free one, see [`LiveServer::addr`]).
    pub fn start(addr: &str) -> Result<LiveServer, RunError> {
        let listener = TcpListener::bind(addr).map_err(|e| RunError::Io { what: format!("--live {addr}: cannot listen"), source: e })?;
        let bound = listener.local_addr().map_err(|e| RunError::Io { what: format!("--live {addr}"), source: e })?;
        listener.set_nonblocking(true).map_err(|e| RunError::Io { what: format!("--live {addr}"), source: e })?;
        let state = Arc::new(Mutex::new(State::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (st, halt) = (state.clone(), stop.clone());
        let accept = std::thread::Builder::new()
            .name("live-accept".into())
            .spawn(move || {
                while !halt.load(Ordering::Relaxed) {
                    match listener.accept() {
                        Ok((stream, _)) => {
                            let _ = stream.set_nonblocking(false);
                            if let Err(e) = connect(stream, &st) {
                                tracing::warn!("live viewer refused: {e}");
                            }
                        }
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(20)),
                        Err(e) => tracing::warn!("live: accepting a viewer failed: {e}"),
                    }
                }
            })
            .map_err(|e| RunError::Io { what: "--live: starting the accept thread".into(), source: e })?;
        Ok(LiveServer { addr: bound, state, stop, accept: Some(accept) })
    }

    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// A route begins with `vehicles` connected vehicles on `map`: its channels are
    /// advertised (those not known yet) and its map is latched and sent to `/scene`'s
    /// subscribers.
    pub fn begin_route(&self, vehicles: usize, map: &laco_sim::map::Map) {
        let Ok(mut st) = self.state.lock() else { return };
        let mut new = BTreeMap::new();
        for c in channels(vehicles) {
            if st.id_of(&c.topic).is_none() {
                let id = st.channels.keys().next_back().map_or(1, |k| k + 1) + new.len() as u32;
                new.insert(id, c);
            }
        }
        if !new.is_empty() {
            let text = advertise(&new);
            st.channels.extend(new);
            for c in &mut st.clients {
                let _ = c.ws.send(WsMessage::text(text.clone()));
            }
        }
        // Requests already waiting are answered with the last route's map, then the new
        // map goes to every `/scene` subscriber once.
        send_all(&mut st, &[]);
        let mut m = map_message(map);
        m.log_time = now_ns();
        st.latched = Some(m.clone());
        send_all(&mut st, &[m]);
    }

    /// Whether anyone is connected (nothing is built for no one).
    pub fn has_clients(&self) -> bool {
        self.state.lock().map(|s| !s.clients.is_empty()).unwrap_or(false)
    }

    /// Sends `msgs` to their channels' subscribers, after reading what the clients asked.
    pub fn publish(&self, msgs: &[Message]) {
        let Ok(mut st) = self.state.lock() else { return };
        if st.clients.is_empty() {
            return;
        }
        send_all(&mut st, msgs);
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
        if let Ok(mut st) = self.state.lock() {
            for c in &mut st.clients {
                let _ = c.ws.get_ref().set_nonblocking(false);
                let _ = c.ws.close(None);
                let _ = c.ws.flush();
            }
        }
    }
}

/// A client's pending requests: subscriptions (a new `/scene` subscriber gets the latched
/// map). Ok: the channels it subscribed to just now. Err: the client is gone.
fn read_requests(c: &mut Client, channels: &BTreeMap<u32, Channel>, latched: Option<&Message>) -> Result<Vec<u32>, String> {
    let mut fresh = Vec::new();
    loop {
        let text = match c.ws.read() {
            Ok(WsMessage::Text(t)) => t.to_string(),
            Ok(WsMessage::Close(_)) => return Err("closed".into()),
            Ok(_) => continue,
            Err(e) if would_block(&e) => return Ok(fresh),
            Err(e) => return Err(e.to_string()),
        };
        let Ok(req) = serde_json::from_str::<Value>(&text) else { continue };
        match req["op"].as_str() {
            Some("subscribe") => {
                for s in req["subscriptions"].as_array().map_or(&[][..], Vec::as_slice) {
                    let (Some(sub), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) else { continue };
                    let (sub, ch) = (sub as u32, ch as u32);
                    let Some(channel) = channels.get(&ch) else { continue };
                    c.subs.insert(ch, sub);
                    fresh.push(ch);
                    if channel.topic == "/scene"
                        && let Some(m) = latched
                    {
                        let _ = c.ws.write(frame(sub, m.log_time, &m.body));
                    }
                }
            }
            Some("unsubscribe") => {
                let gone: Vec<u64> = req["subscriptionIds"].as_array().map_or(Vec::new(), |a| a.iter().filter_map(Value::as_u64).collect());
                c.subs.retain(|_, sub| !gone.contains(&u64::from(*sub)));
            }
            _ => {}
        }
    }
}

/// Reads every client's requests, then writes each message to its subscribers; drops
/// the clients that fail.
fn send_all(st: &mut State, msgs: &[Message]) {
    let ids: Vec<Option<u32>> = msgs.iter().map(|m| st.id_of(&m.topic)).collect();
    let State { clients, channels, latched } = st;
    clients.retain_mut(|c| {
        let fresh = match read_requests(c, channels, latched.as_ref()) {
            Ok(f) => f,
            Err(e) => {
                tracing::info!(peer = %c.peer, "live viewer left: {e}");
                return false;
            }
        };
        for (m, id) in msgs.iter().zip(&ids) {
            let Some(sub) = id.and_then(|id| c.subs.get(&id)) else { continue };
            // A new `/scene` subscriber has just been sent the latched map.
            if id.is_some_and(|id| fresh.contains(&id)) && latched.as_ref() == Some(m) {
                continue;
            }
            match c.ws.write(frame(*sub, m.log_time, &m.body)) {
                Ok(()) => {}
                Err(e) if would_block(&e) => {}
                Err(e) => {
                    tracing::info!(peer = %c.peer, "live viewer dropped: {e}");
                    return false;
                }
            }
        }
        match c.ws.flush() {
            Ok(()) => true,
            Err(e) if would_block(&e) => true,
            Err(e) => {
                tracing::info!(peer = %c.peer, "live viewer dropped: {e}");
                false
            }
        }
    });
}

/// What the orchestrator feeds one route's ticks to the server with: the simulator's tick
/// records read as they are written, and the V2V events as the channel decides them.
pub struct LiveFeed {
    server: Arc<LiveServer>,
    ticks: PathBuf,
    /// Opened once the simulator has created it; read on from where the last call ended.
    file: Option<std::fs::File>,
    partial: Vec<u8>,
    rig: laco_sim::sensors::RigSpec,
    /// V2V events by the tick they show at (deliveries when readable, others when sent).
    shown: BTreeMap<u64, Vec<V2vRecord>>,
}

impl LiveFeed {
    /// The feed of a route whose simulator writes its tick records to `ticks`.
    pub fn new(server: Arc<LiveServer>, ticks: &Path, rig: laco_sim::sensors::RigSpec) -> LiveFeed {
        LiveFeed { server, ticks: ticks.to_path_buf(), file: None, partial: Vec::new(), rig, shown: BTreeMap::new() }
    }

    /// A V2V event as the channel decided it.
    pub fn v2v(&mut self, r: &V2vRecord) {
        if !self.server.has_clients() {
            return;
        }
        self.server.publish(&[v2v_message(r, now_ns())]);
        self.shown.entry(r.at_tick.unwrap_or(r.tick)).or_default().push(r.clone());
    }

    /// Sends every tick record written since the last call.
    pub fn pump(&mut self) {
        if self.file.is_none() {
            self.file = std::fs::File::open(&self.ticks).ok();
        }
        let Some(f) = self.file.as_mut() else { return };
        if f.read_to_end(&mut self.partial).is_err() {
            return;
        }
        let cut = self.partial.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        let lines: Vec<u8> = self.partial.drain(..cut).collect();
        if !self.server.has_clients() {
            // Nothing is built for no one; the unfinished line waits for its end.
            return;
        }
        for line in lines.split(|&b| b == b'\n').filter(|l| !l.is_empty()) {
            let Ok(t) = serde_json::from_slice::<TickRecord>(line) else { continue };
            let shown = self.shown.remove(&t.tick).unwrap_or_default();
            let refs: Vec<&V2vRecord> = shown.iter().collect();
            self.server.publish(&tick_messages(&t, &refs, &self.rig, now_ns()));
            self.shown.retain(|&k, _| k > t.tick);
        }
    }
}
