//! The V2V channel model the orchestrator enforces: range at send time, latency,
//! transmission delay from payload size and bandwidth, independent and bursty
//! loss, scheduled outages of a vehicle or a link, and corruption (flipped bytes,
//! truncation) that receivers must detect.
//!
//! The model only decides *when* (or whether) a message may be consumed by a
//! receiver; payloads themselves never pass through it. All randomness comes
//! from one seeded generator consumed in a fixed order (messages by sender and
//! sequence, receivers by id), so a non-measured latency model is deterministic.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Latency added to every delivery.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum Latency {
    #[default]
    None,
    Fixed {
        ms: f64,
    },
    Uniform {
        min_ms: f64,
        max_ms: f64,
    },
    Normal {
        mean_ms: f64,
        std_ms: f64,
    },
    /// The sender's measured payload generation time (scaled): realistic, but not deterministic.
    Measured {
        #[serde(default = "one")]
        scale: f64,
    },
}

fn one() -> f64 {
    1.0
}

impl Latency {
    pub fn is_deterministic(&self) -> bool {
        !matches!(self, Latency::Measured { .. })
    }
}

/// A channel setting (a latency model, an override) that cannot be used; the message says why.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ChannelSpecError(pub String);

impl FromStr for Latency {
    type Err = ChannelSpecError;
    /// `none`, `100` or `100ms` or `fixed:100`, `uniform:50-150`, `normal:100,20`, `measured`, `measured:0.5`.
    fn from_str(s: &str) -> Result<Self, ChannelSpecError> {
        Latency::parse(s).map_err(ChannelSpecError)
    }
}

impl Latency {
    fn parse(s: &str) -> Result<Self, String> {
        let s = s.trim();
        let num = |x: &str| -> Result<f64, String> {
            let v: f64 = x.trim().trim_end_matches("ms").parse().map_err(|_| format!("`{x}` is not a number of milliseconds"))?;
            if v.is_finite() && v >= 0.0 { Ok(v) } else { Err(format!("`{x}` must be a non-negative number")) }
        };
        let l = match s.split_once(':') {
            None if s == "none" => Latency::None,
            None if s == "measured" => Latency::Measured { scale: 1.0 },
            None => Latency::Fixed { ms: num(s)? },
            Some(("fixed", v)) => Latency::Fixed { ms: num(v)? },
            Some(("uniform", v)) => {
                let (a, b) = v.split_once('-').ok_or("uniform latency is `uniform:MIN-MAX` (ms)")?;
                let (a, b) = (num(a)?, num(b)?);
                if b < a {
                    return Err("uniform latency needs MIN <= MAX".into());
                }
                Latency::Uniform { min_ms: a, max_ms: b }
            }
            Some(("normal", v)) => {
                let (m, sd) = v.split_once(',').ok_or("normal latency is `normal:MEAN,STD` (ms)")?;
                Latency::Normal { mean_ms: num(m)?, std_ms: num(sd)? }
            }
            Some(("measured", v)) => Latency::Measured { scale: num(v)? },
            Some((k, _)) => return Err(format!("unknown latency model `{k}` (none, fixed, uniform, normal, measured)")),
        };
        Ok(l)
    }
}

impl fmt::Display for Latency {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Latency::None => write!(f, "none"),
            Latency::Fixed { ms } => write!(f, "fixed:{ms}"),
            Latency::Uniform { min_ms, max_ms } => write!(f, "uniform:{min_ms}-{max_ms}"),
            Latency::Normal { mean_ms, std_ms } => write!(f, "normal:{mean_ms},{std_ms}"),
            Latency::Measured { scale } => write!(f, "measured:{scale}"),
        }
    }
}

/// Message loss.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum Loss {
    #[default]
    None,
    /// Each delivery is lost with probability `p`.
    Independent { p: f64 },
    /// Gilbert–Elliott: each link is in a good or a bad state; it enters the bad state with
    /// `p_enter_bad` and leaves it with `p_leave_bad` per message, and loses messages with
    /// `p_good` / `p_bad` in either state.
    Bursty { p_enter_bad: f64, p_leave_bad: f64, p_good: f64, p_bad: f64 },
}

/// A scheduled outage: one vehicle (all its links) or one link (both directions).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Outage {
    pub from_s: f64,
    pub to_s: f64,
    #[serde(default)]
    pub vehicle: Option<u32>,
    #[serde(default)]
    pub link: Option<[u32; 2]>,
}

/// Corruption in transit, which receivers must detect and reject.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Corruption {
    /// Probability that a delivered message has bytes flipped.
    #[serde(default)]
    pub flip_p: f64,
    /// How many bytes are flipped then.
    #[serde(default = "one_usize")]
    pub flip_bytes: usize,
    /// Probability that a delivered message is truncated (to a random shorter length).
    #[serde(default)]
    pub truncate_p: f64,
}

fn one_usize() -> usize {
    1
}

impl Default for Corruption {
    fn default() -> Self {
        Self { flip_p: 0.0, flip_bytes: 1, truncate_p: 0.0 }
    }
}

/// A channel profile (`config/channels/*.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelConfig {
    /// Maximum distance between sender (at send time) and receiver, metres.
    #[serde(default = "default_range")]
    pub range_m: f64,
    #[serde(default)]
    pub latency: Latency,
    /// Shared broadcast bandwidth of each sender, Mbit/s (none: unlimited).
    #[serde(default)]
    pub bandwidth_mbps: Option<f64>,
    #[serde(default)]
    pub loss: Loss,
    #[serde(default, rename = "outage")]
    pub outages: Vec<Outage>,
    #[serde(default)]
    pub corruption: Corruption,
    /// Messages that cannot be delivered within this time are expired.
    #[serde(default = "default_expiry")]
    pub expiry_s: f64,
}

fn default_range() -> f64 {
    200.0
}
fn default_expiry() -> f64 {
    2.0
}

impl Default for ChannelConfig {
    fn default() -> Self {
        Self {
            range_m: default_range(),
            latency: Latency::None,
            bandwidth_mbps: None,
            loss: Loss::None,
            outages: Vec::new(),
            corruption: Corruption::default(),
            expiry_s: default_expiry(),
        }
    }
}

impl ChannelConfig {
    /// Checks every value; returns the field at fault and what is wrong.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |f: &str, m: &str| Err((f.to_string(), m.to_string()));
        let prob = |p: f64| (0.0..=1.0).contains(&p);
        if !(self.range_m.is_finite() && self.range_m >= 0.0) {
            return bad("range_m", "must be a non-negative number of metres");
        }
        if !(self.expiry_s.is_finite() && self.expiry_s > 0.0) {
            return bad("expiry_s", "must be positive");
        }
        if let Some(b) = self.bandwidth_mbps {
            if !(b.is_finite() && b > 0.0) {
                return bad("bandwidth_mbps", "must be a positive number of Mbit/s");
            }
        }
        match self.latency {
            Latency::Fixed { ms } if !(ms.is_finite() && ms >= 0.0) => return bad("latency.ms", "must be >= 0"),
            Latency::Uniform { min_ms, max_ms } if !(min_ms >= 0.0 && max_ms >= min_ms && max_ms.is_finite()) => {
                return bad("latency.max_ms", "needs 0 <= min_ms <= max_ms");
            }
            Latency::Normal { mean_ms, std_ms } if !(mean_ms >= 0.0 && std_ms >= 0.0 && mean_ms.is_finite() && std_ms.is_finite()) => {
                return bad("latency.std_ms", "mean and std must be >= 0");
            }
            Latency::Measured { scale } if !(scale.is_finite() && scale >= 0.0) => return bad("latency.scale", "must be >= 0"),
            _ => {}
        }
        match self.loss {
            Loss::Independent { p } if !prob(p) => return bad("loss.p", "must be a probability in [0, 1]"),
            Loss::Bursty { p_enter_bad, p_leave_bad, p_good, p_bad } => {
                for (f, p) in [("loss.p_enter_bad", p_enter_bad), ("loss.p_leave_bad", p_leave_bad), ("loss.p_good", p_good), ("loss.p_bad", p_bad)] {
                    if !prob(p) {
                        return bad(f, "must be a probability in [0, 1]");
                    }
                }
            }
            _ => {}
        }
        for (k, o) in self.outages.iter().enumerate() {
            if !(o.from_s.is_finite() && o.to_s.is_finite() && o.to_s >= o.from_s) {
                return Err((format!("outage[{k}].to_s"), "needs from_s <= to_s".into()));
            }
            if o.vehicle.is_none() == o.link.is_none() {
                return Err((format!("outage[{k}]"), "names either a vehicle or a link".into()));
            }
        }
        let c = &self.corruption;
        if !prob(c.flip_p) {
            return bad("corruption.flip_p", "must be a probability in [0, 1]");
        }
        if !prob(c.truncate_p) {
            return bad("corruption.truncate_p", "must be a probability in [0, 1]");
        }
        if c.flip_bytes == 0 {
            return bad("corruption.flip_bytes", "must be at least 1");
        }
        Ok(())
    }

    pub fn is_deterministic(&self) -> bool {
        self.latency.is_deterministic()
    }
}

/// What the orchestrator knows of a message: its header, nothing of its body.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MessageInfo {
    pub sender: u32,
    pub seq: u64,
    /// Tick during which it was sent.
    pub tick: u64,
    pub bytes: usize,
    /// The sender's measured generation time, seconds.
    pub generation_s: f64,
    /// The sender's position when it sent it.
    pub sender_pos: [f64; 2],
}

/// How a message is altered in transit for one receiver.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub enum Damage {
    /// Flip these byte offsets (xor 0xff).
    Flip(Vec<u64>),
    /// Keep only the first n bytes.
    Truncate(u64),
}

/// The channel's verdict for one message and one receiver.
#[derive(Clone, Debug, PartialEq)]
pub enum Fate {
    /// Readable by the receiver from tick `at_tick` on, after `delay_s` of simulated delay.
    Deliver { at_tick: u64, delay_s: f64, damage: Option<Damage> },
    OutOfRange,
    Lost,
    /// Its delay exceeds the channel's expiry.
    Expired,
}

/// The channel state: generator, link states, transmitters.
#[derive(Clone, Debug)]
pub struct Channel {
    pub cfg: ChannelConfig,
    tick_s: f64,
    rng: ChaCha8Rng,
    bad_links: BTreeMap<(u32, u32), bool>,
    busy_until: BTreeMap<u32, f64>,
}

impl Channel {
    pub fn new(cfg: ChannelConfig, tick_s: f64, seed: u64) -> Self {
        Self { cfg, tick_s, rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_c4a7), bad_links: BTreeMap::new(), busy_until: BTreeMap::new() }
    }

    fn in_outage(&self, sender: u32, receiver: u32, t: f64) -> bool {
        self.cfg.outages.iter().any(|o| {
            t >= o.from_s
                && t < o.to_s
                && (o.vehicle.is_some_and(|v| v == sender || v == receiver)
                    || o.link.is_some_and(|[a, b]| (a == sender && b == receiver) || (a == receiver && b == sender)))
        })
    }

    /// Transmission of a message on the sender's broadcast medium: returns the queueing plus
    /// transmission time from payload size and bandwidth. Call once per message, before its fates.
    pub fn transmit(&mut self, msg: &MessageInfo) -> f64 {
        let Some(mbps) = self.cfg.bandwidth_mbps else { return 0.0 };
        let send_t = msg.tick as f64 * self.tick_s;
        let busy = self.busy_until.get(&msg.sender).copied().unwrap_or(0.0);
        let start = busy.max(send_t);
        let tx = msg.bytes as f64 * 8.0 / (mbps * 1e6);
        self.busy_until.insert(msg.sender, start + tx);
        start - send_t + tx
    }

    /// The fate of `msg` for `receiver` at `receiver_pos` (its position at the send tick).
    /// `transmission_s` comes from [`Channel::transmit`] for this message.
    pub fn fate(&mut self, msg: &MessageInfo, transmission_s: f64, receiver: u32, receiver_pos: [f64; 2]) -> Fate {
        let dx = msg.sender_pos[0] - receiver_pos[0];
        let dy = msg.sender_pos[1] - receiver_pos[1];
        if dx.hypot(dy) > self.cfg.range_m {
            return Fate::OutOfRange;
        }
        let send_t = msg.tick as f64 * self.tick_s;
        if self.in_outage(msg.sender, receiver, send_t) {
            return Fate::Lost;
        }
        let lost = match self.cfg.loss {
            Loss::None => false,
            Loss::Independent { p } => self.rng.random_bool(p),
            Loss::Bursty { p_enter_bad, p_leave_bad, p_good, p_bad } => {
                let state = self.bad_links.entry((msg.sender, receiver)).or_insert(false);
                *state = if *state { !self.rng.random_bool(p_leave_bad) } else { self.rng.random_bool(p_enter_bad) };
                let p = if *state { p_bad } else { p_good };
                self.rng.random_bool(p)
            }
        };
        if lost {
            return Fate::Lost;
        }
        let latency_s = match self.cfg.latency {
            Latency::None => 0.0,
            Latency::Fixed { ms } => ms / 1e3,
            Latency::Uniform { min_ms, max_ms } => (min_ms + (max_ms - min_ms) * self.rng.random::<f64>()) / 1e3,
            Latency::Normal { mean_ms, std_ms } => {
                // Box–Muller from the seeded stream.
                let u1 = self.rng.random::<f64>().max(1e-12);
                let u2 = self.rng.random::<f64>();
                let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                ((mean_ms + std_ms * z) / 1e3).max(0.0)
            }
            Latency::Measured { scale } => msg.generation_s.max(0.0) * scale,
        };
        let delay_s = latency_s + transmission_s;
        if delay_s > self.cfg.expiry_s {
            return Fate::Expired;
        }
        let damage = self.damage(msg.bytes);
        Fate::Deliver { at_tick: msg.tick + delay_ticks(delay_s, self.tick_s), delay_s, damage }
    }

    fn damage(&mut self, bytes: usize) -> Option<Damage> {
        let c = self.cfg.corruption;
        if bytes == 0 {
            return None;
        }
        if c.truncate_p > 0.0 && self.rng.random_bool(c.truncate_p) {
            return Some(Damage::Truncate(self.rng.random_range(0..bytes as u64)));
        }
        if c.flip_p > 0.0 && self.rng.random_bool(c.flip_p) {
            let mut at: Vec<u64> = (0..c.flip_bytes).map(|_| self.rng.random_range(0..bytes as u64)).collect();
            at.sort_unstable();
            at.dedup();
            return Some(Damage::Flip(at));
        }
        None
    }
}

/// Ticks after the send tick at which a message with `delay_s` may be consumed: the payload of
/// tick k is produced after that tick's decision, so the earliest is k + 1; a delay of d seconds
/// makes it k + ceil(d / tick).
pub fn delay_ticks(delay_s: f64, tick_s: f64) -> u64 {
    ((delay_s / tick_s) - 1e-9).ceil().max(1.0) as u64
}

/// What the channel did to the messages a vehicle received (or sent), as the results report it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ChannelStats {
    pub sent: u64,
    pub delivered: u64,
    pub out_of_range: u64,
    pub lost: u64,
    pub delayed: u64,
    pub mean_delay_ms: f64,
    pub max_delay_ms: f64,
    pub rejected_corrupt: u64,
    pub expired: u64,
    pub mean_payload_bytes: f64,
    pub max_payload_bytes: u64,
    pub mean_latency_ms: f64,
    pub p95_latency_ms: f64,
    /// Every delivered message's latency and every sent payload's size (for pooling
    /// over routes; not in the results).
    #[serde(skip)]
    pub latencies_ms: Vec<f64>,
    #[serde(skip)]
    pub payload_sizes: Vec<u64>,
}

/// Accumulates [`ChannelStats`].
#[derive(Clone, Debug, Default)]
pub struct StatsBuilder {
    pub sent: u64,
    pub delivered: u64,
    pub out_of_range: u64,
    pub lost: u64,
    pub expired: u64,
    pub rejected_corrupt: u64,
    delays_ms: Vec<f64>,
    latencies_ms: Vec<f64>,
    payload_bytes: Vec<u64>,
}

impl StatsBuilder {
    /// A message this vehicle sent.
    pub fn sent(&mut self, bytes: usize) {
        self.sent += 1;
        self.payload_bytes.push(bytes as u64);
    }

    /// The fate of a message addressed to this vehicle; `latency_ms` is generation plus delay.
    pub fn received(&mut self, fate: &Fate, latency_ms: f64) {
        match fate {
            Fate::Deliver { delay_s, .. } => {
                self.delivered += 1;
                self.delays_ms.push(delay_s * 1e3);
                self.latencies_ms.push(latency_ms);
            }
            Fate::OutOfRange => self.out_of_range += 1,
            Fate::Lost => self.lost += 1,
            Fate::Expired => self.expired += 1,
        }
    }

    pub fn finish(&self) -> ChannelStats {
        let mean = |v: &[f64]| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
        let p95 = laco_common::stats::quantile(&self.latencies_ms, 0.95);
        ChannelStats {
            sent: self.sent,
            delivered: self.delivered,
            out_of_range: self.out_of_range,
            lost: self.lost,
            delayed: self.delays_ms.iter().filter(|&&d| d > 0.0).count() as u64,
            mean_delay_ms: mean(&self.delays_ms),
            max_delay_ms: self.delays_ms.iter().copied().fold(0.0, f64::max),
            rejected_corrupt: self.rejected_corrupt,
            expired: self.expired,
            mean_payload_bytes: if self.payload_bytes.is_empty() {
                0.0
            } else {
                self.payload_bytes.iter().sum::<u64>() as f64 / self.payload_bytes.len() as f64
            },
            max_payload_bytes: self.payload_bytes.iter().copied().max().unwrap_or(0),
            mean_latency_ms: mean(&self.latencies_ms),
            p95_latency_ms: p95,
            latencies_ms: self.latencies_ms.clone(),
            payload_sizes: self.payload_bytes.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(tick: u64, bytes: usize) -> MessageInfo {
        MessageInfo { sender: 0, seq: tick, tick, bytes, generation_s: 0.012, sender_pos: [0.0, 0.0] }
    }

    fn deliver(ch: &mut Channel, m: &MessageInfo, pos: [f64; 2]) -> Fate {
        let tx = ch.transmit(m);
        ch.fate(m, tx, 1, pos)
    }

    #[test]
    fn range_is_measured_at_send_time() {
        let mut ch = Channel::new(ChannelConfig { range_m: 200.0, ..ChannelConfig::default() }, 0.1, 1);
        assert!(matches!(deliver(&mut ch, &msg(0, 10), [150.0, 0.0]), Fate::Deliver { at_tick: 1, .. }));
        assert_eq!(deliver(&mut ch, &msg(1, 10), [200.1, 0.0]), Fate::OutOfRange);
    }

    #[test]
    fn drop_one_loses_all_and_drop_zero_none() {
        let mut all = Channel::new(ChannelConfig { loss: Loss::Independent { p: 1.0 }, ..ChannelConfig::default() }, 0.1, 1);
        let mut none = Channel::new(ChannelConfig { loss: Loss::Independent { p: 0.0 }, ..ChannelConfig::default() }, 0.1, 1);
        for t in 0..200 {
            assert_eq!(deliver(&mut all, &msg(t, 10), [1.0, 0.0]), Fate::Lost);
            assert!(matches!(deliver(&mut none, &msg(t, 10), [1.0, 0.0]), Fate::Deliver { .. }));
        }
    }

    #[test]
    fn a_fixed_latency_delivers_ceil_d_over_tick_later() {
        for (ms, ticks) in [(0.0, 1), (50.0, 1), (100.0, 1), (150.0, 2), (250.0, 3), (1000.0, 10)] {
            let mut ch = Channel::new(ChannelConfig { latency: Latency::Fixed { ms }, ..ChannelConfig::default() }, 0.1, 1);
            match deliver(&mut ch, &msg(5, 10), [0.0, 0.0]) {
                Fate::Deliver { at_tick, .. } => assert_eq!(at_tick, 5 + ticks, "{ms} ms"),
                f => panic!("{f:?}"),
            }
        }
    }

    #[test]
    fn bandwidth_turns_size_into_queued_delay() {
        let cfg = ChannelConfig { bandwidth_mbps: Some(8.0), ..ChannelConfig::default() };
        let mut ch = Channel::new(cfg, 0.1, 1);
        // 1 MB at 8 Mbit/s takes 1 s; a second one sent at the same tick waits for the first.
        let a = MessageInfo { bytes: 1_000_000, ..msg(0, 0) };
        let b = MessageInfo { seq: 1, ..a };
        assert!((ch.transmit(&a) - 1.0).abs() < 1e-9);
        assert!((ch.transmit(&b) - 2.0).abs() < 1e-9);
        let mut ch = Channel::new(ChannelConfig { bandwidth_mbps: Some(8.0), expiry_s: 1.5, ..ChannelConfig::default() }, 0.1, 1);
        let tx = ch.transmit(&a);
        assert!(matches!(ch.fate(&a, tx, 1, [0.0, 0.0]), Fate::Deliver { at_tick: 10, .. }));
        let tx = ch.transmit(&b);
        assert_eq!(ch.fate(&b, tx, 1, [0.0, 0.0]), Fate::Expired);
    }

    #[test]
    fn bursty_loss_clusters_losses() {
        let cfg = ChannelConfig {
            loss: Loss::Bursty { p_enter_bad: 0.05, p_leave_bad: 0.2, p_good: 0.0, p_bad: 1.0 },
            ..ChannelConfig::default()
        };
        let mut ch = Channel::new(cfg, 0.1, 3);
        let lost: Vec<bool> = (0..4000).map(|t| deliver(&mut ch, &msg(t, 10), [0.0, 0.0]) == Fate::Lost).collect();
        let rate = lost.iter().filter(|&&l| l).count() as f64 / lost.len() as f64;
        // Stationary share of the bad state: 0.05 / (0.05 + 0.2) = 0.2.
        assert!((rate - 0.2).abs() < 0.05, "{rate}");
        // Losses come in runs: a loss is far more often followed by a loss than the base rate.
        let after_loss = lost.windows(2).filter(|w| w[0]).count();
        let loss_loss = lost.windows(2).filter(|w| w[0] && w[1]).count();
        assert!(loss_loss as f64 / after_loss as f64 > 0.6);
    }

    #[test]
    fn outages_cut_a_vehicle_or_a_link_for_a_while() {
        let cfg = ChannelConfig {
            outages: vec![Outage { from_s: 1.0, to_s: 2.0, vehicle: Some(1), link: None }],
            ..ChannelConfig::default()
        };
        let mut ch = Channel::new(cfg, 0.1, 1);
        assert!(matches!(deliver(&mut ch, &msg(5, 1), [0.0, 0.0]), Fate::Deliver { .. }));
        assert_eq!(deliver(&mut ch, &msg(15, 1), [0.0, 0.0]), Fate::Lost);
        assert!(matches!(deliver(&mut ch, &msg(25, 1), [0.0, 0.0]), Fate::Deliver { .. }));
    }

    #[test]
    fn the_same_seed_decides_the_same() {
        let cfg = ChannelConfig {
            latency: Latency::Uniform { min_ms: 0.0, max_ms: 500.0 },
            loss: Loss::Independent { p: 0.3 },
            corruption: Corruption { flip_p: 0.1, flip_bytes: 3, truncate_p: 0.05 },
            ..ChannelConfig::default()
        };
        let run = |seed| {
            let mut ch = Channel::new(cfg.clone(), 0.1, seed);
            (0..300).map(|t| deliver(&mut ch, &msg(t, 1000), [0.0, 0.0])).collect::<Vec<_>>()
        };
        assert_eq!(run(9), run(9));
        assert_ne!(run(9), run(10));
        assert!(run(9).iter().any(|f| matches!(f, Fate::Deliver { damage: Some(_), .. })));
    }

    #[test]
    fn latency_specs_parse_and_bad_ones_say_why() {
        assert_eq!("none".parse::<Latency>(), Ok(Latency::None));
        assert_eq!("100ms".parse::<Latency>(), Ok(Latency::Fixed { ms: 100.0 }));
        assert_eq!("fixed:250".parse::<Latency>(), Ok(Latency::Fixed { ms: 250.0 }));
        assert_eq!("uniform:50-150".parse::<Latency>(), Ok(Latency::Uniform { min_ms: 50.0, max_ms: 150.0 }));
        assert_eq!("normal:100,20".parse::<Latency>(), Ok(Latency::Normal { mean_ms: 100.0, std_ms: 20.0 }));
        assert_eq!("measured".parse::<Latency>(), Ok(Latency::Measured { scale: 1.0 }));
        assert!("uniform:150-50".parse::<Latency>().unwrap_err().0.contains("MIN <= MAX"));
        assert!("bogus:3".parse::<Latency>().unwrap_err().0.contains("unknown latency model"));
        assert!("-5".parse::<Latency>().is_err());
    }

    #[test]
    fn stats_sum_up_what_happened() {
        let mut s = StatsBuilder::default();
        s.sent(100);
        s.sent(300);
        s.received(&Fate::Deliver { at_tick: 1, delay_s: 0.0, damage: None }, 10.0);
        s.received(&Fate::Deliver { at_tick: 2, delay_s: 0.2, damage: None }, 30.0);
        s.received(&Fate::Lost, 0.0);
        s.received(&Fate::OutOfRange, 0.0);
        let st = s.finish();
        assert_eq!((st.sent, st.delivered, st.lost, st.out_of_range, st.delayed), (2, 2, 1, 1, 1));
        assert_eq!(st.max_payload_bytes, 300);
        assert!((st.mean_payload_bytes - 200.0).abs() < 1e-9);
        assert!((st.max_delay_ms - 200.0).abs() < 1e-9);
        assert!((st.mean_latency_ms - 20.0).abs() < 1e-9);
        assert!((st.p95_latency_ms - 30.0).abs() < 1e-9);
    }
}
