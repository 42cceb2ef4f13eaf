//! Episode summaries: the record of one driven route that scoring consumes.

use std::fmt;

use serde::de::{self, DeserializeSeed, MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::error::ScoreError;

/// The infractions that reduce the infraction score (IS), one penalty each.
///
/// The set is that of the CARLA leaderboard 2.0 `statistics_manager.py`
/// (`PENALTY_VALUE_DICT`), which the paper uses unchanged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InfractionKind {
    /// Collision with a pedestrian.
    CollisionPedestrian,
    /// Collision with another vehicle.
    CollisionVehicle,
    /// Collision with static geometry (buildings, poles, parked props).
    CollisionStatic,
    /// Entering a junction against a red light.
    RedLight,
    /// Not stopping at a stop sign.
    StopSign,
    /// A scenario was not resolved in time (the agent held it up).
    ScenarioTimeout,
    /// Not yielding to an emergency vehicle.
    YieldEmergency,
}

impl InfractionKind {
    /// Every kind, in the canonical order used for serialisation and tables.
    pub const ALL: [InfractionKind; 7] = [
        InfractionKind::CollisionPedestrian,
        InfractionKind::CollisionVehicle,
        InfractionKind::CollisionStatic,
        InfractionKind::RedLight,
        InfractionKind::StopSign,
        InfractionKind::ScenarioTimeout,
        InfractionKind::YieldEmergency,
    ];

    /// The snake_case key used in JSON, e.g. `"collision_pedestrian"`.
    pub fn key(self) -> &'static str {
        match self {
            InfractionKind::CollisionPedestrian => "collision_pedestrian",
            InfractionKind::CollisionVehicle => "collision_vehicle",
            InfractionKind::CollisionStatic => "collision_static",
            InfractionKind::RedLight => "red_light",
            InfractionKind::StopSign => "stop_sign",
            InfractionKind::ScenarioTimeout => "scenario_timeout",
            InfractionKind::YieldEmergency => "yield_emergency",
        }
    }

    /// The kind whose [`key`](Self::key) is `key`, if any.
    pub fn from_key(key: &str) -> Option<InfractionKind> {
        Self::ALL.into_iter().find(|k| k.key() == key)
    }

    /// Position in [`ALL`](Self::ALL).
    pub(crate) fn index(self) -> usize {
        self as usize
    }
}

impl fmt::Display for InfractionKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.key())
    }
}

/// Infraction counts per kind.
///
/// Serialises as a JSON object with all 7 snake_case keys in [`InfractionKind::ALL`]
/// order. Deserialisation accepts any subset of the keys (missing = 0) and rejects
/// unknown keys, duplicate keys and values that are not non-negative integers,
/// naming the key.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Infractions {
    counts: [u32; 7],
}

impl Infractions {
    /// Records one infraction of `kind` (saturating at `u32::MAX`).
    pub fn add(&mut self, kind: InfractionKind) {
        let c = &mut self.counts[kind.index()];
        *c = c.saturating_add(1);
    }

    /// Sets the count of `kind`.
    pub fn set(&mut self, kind: InfractionKind, count: u32) {
        self.counts[kind.index()] = count;
    }

    /// How many infractions of `kind` were recorded.
    pub fn count(&self, kind: InfractionKind) -> u32 {
        self.counts[kind.index()]
    }

    /// Total number of infractions of all kinds.
    pub fn total(&self) -> u32 {
        self.counts
            .iter()
            .fold(0u32, |acc, &c| acc.saturating_add(c))
    }

    /// `(kind, count)` for every kind (zeros included), in [`InfractionKind::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (InfractionKind, u32)> + '_ {
        InfractionKind::ALL.into_iter().map(|k| (k, self.count(k)))
    }
}

impl FromIterator<InfractionKind> for Infractions {
    fn from_iter<I: IntoIterator<Item = InfractionKind>>(iter: I) -> Self {
        let mut out = Infractions::default();
        for kind in iter {
            out.add(kind);
        }
        out
    }
}

impl Serialize for Infractions {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(InfractionKind::ALL.len()))?;
        for (kind, count) in self.iter() {
            map.serialize_entry(kind.key(), &count)?;
        }
        map.end()
    }
}

/// A JSON number as serde presents it, before it is checked to be a count.
#[derive(Clone, Copy, Debug)]
pub(crate) enum RawNumber {
    Unsigned(u64),
    Signed(i64),
    Float(f64),
}

impl fmt::Display for RawNumber {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RawNumber::Unsigned(v) => write!(f, "{v}"),
            RawNumber::Signed(v) => write!(f, "{v}"),
            RawNumber::Float(v) => write!(f, "{v:?}"),
        }
    }
}

/// The reason text used for every bad infraction count, so that the serde path
/// and the diagnostic path of [`parse_summaries`](super::parse_summaries) agree.
pub(crate) const COUNT_EXPECTED: &str = "expected a non-negative integer";

/// Checks that a number is a count: a non-negative integer that fits `u32`
/// (integral floats such as `2.0` are accepted). Returns the reason on failure.
pub(crate) fn count_from_number(n: RawNumber) -> Result<u32, String> {
    let bad = || format!("{COUNT_EXPECTED}, got {n}");
    match n {
        RawNumber::Unsigned(v) => {
            u32::try_from(v).map_err(|_| format!("{}, got {n} (too large)", COUNT_EXPECTED))
        }
        RawNumber::Signed(v) if v < 0 => Err(bad()),
        RawNumber::Signed(v) => {
            u32::try_from(v).map_err(|_| format!("{}, got {n} (too large)", COUNT_EXPECTED))
        }
        RawNumber::Float(v) if v.is_finite() && v >= 0.0 && v.fract() == 0.0 => {
            if v <= f64::from(u32::MAX) {
                // Exact: v is integral and within u32 range.
                Ok(v as u32)
            } else {
                Err(format!("{}, got {n} (too large)", COUNT_EXPECTED))
            }
        }
        RawNumber::Float(_) => Err(bad()),
    }
}

impl<'de> Deserialize<'de> for Infractions {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_map(InfractionsVisitor)
    }
}

struct InfractionsVisitor;

impl<'de> Visitor<'de> for InfractionsVisitor {
    type Value = Infractions;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an object mapping infraction kinds to non-negative integer counts")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Infractions, A::Error> {
        const KEYS: &[&str] = &[
            "collision_pedestrian",
            "collision_vehicle",
            "collision_static",
            "red_light",
            "stop_sign",
            "scenario_timeout",
            "yield_emergency",
        ];
        let mut out = Infractions::default();
        let mut seen = [false; 7];
        while let Some(key) = map.next_key::<String>()? {
            let Some(kind) = InfractionKind::from_key(&key) else {
                return Err(de::Error::unknown_field(&key, KEYS));
            };
            if std::mem::replace(&mut seen[kind.index()], true) {
                return Err(de::Error::custom(format_args!(
                    "infraction \"{key}\": duplicate key"
                )));
            }
            let count = map.next_value_seed(CountSeed { key: kind.key() })?;
            out.set(kind, count);
        }
        Ok(out)
    }
}

/// Deserialises one infraction count, naming its key in any error.
struct CountSeed {
    key: &'static str,
}

impl CountSeed {
    fn check<E: de::Error>(&self, n: RawNumber) -> Result<u32, E> {
        count_from_number(n)
            .map_err(|reason| E::custom(format_args!("infraction \"{}\": {reason}", self.key)))
    }

    fn wrong<E: de::Error>(&self, got: impl fmt::Display) -> E {
        E::custom(format_args!(
            "infraction \"{}\": {COUNT_EXPECTED}, got {got}",
            self.key
        ))
    }
}

impl<'de> DeserializeSeed<'de> for CountSeed {
    type Value = u32;

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<u32, D::Error> {
        deserializer.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for CountSeed {
    type Value = u32;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "a non-negative integer count for infraction \"{}\"",
            self.key
        )
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<u32, E> {
        self.check(RawNumber::Unsigned(v))
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<u32, E> {
        self.check(RawNumber::Signed(v))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<u32, E> {
        self.check(RawNumber::Float(v))
    }

    fn visit_bool<E: de::Error>(self, v: bool) -> Result<u32, E> {
        Err(self.wrong(v))
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<u32, E> {
        Err(self.wrong(format_args!("the string {v:?}")))
    }

    fn visit_unit<E: de::Error>(self) -> Result<u32, E> {
        Err(self.wrong("null"))
    }

    fn visit_none<E: de::Error>(self) -> Result<u32, E> {
        Err(self.wrong("null"))
    }

    fn visit_seq<A: de::SeqAccess<'de>>(self, _seq: A) -> Result<u32, A::Error> {
        Err(self.wrong("an array"))
    }

    fn visit_map<A: MapAccess<'de>>(self, _map: A) -> Result<u32, A::Error> {
        Err(self.wrong("an object"))
    }
}

/// Why an episode ended. Recorded in the summary; scoring itself only looks at
/// distances and infractions, as in the CARLA leaderboard.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The route was driven to its end.
    Completed,
    /// The ego left the route by more than [`ScoringProtocol::deviation_m`](super::ScoringProtocol::deviation_m).
    RouteDeviation,
    /// The ego stayed below the blocked speed for longer than the blocked time.
    Blocked,
    /// No control arrived for [`ScoringProtocol::comm_timeout_s`](super::ScoringProtocol::comm_timeout_s).
    CommTimeout,
    /// The agent process died; set by the multi-process runtime, never by the
    /// simulator itself.
    AgentCrashed,
    /// The route's time budget ([`ScoringProtocol::route_timeout_s`](super::ScoringProtocol::route_timeout_s)) ran out.
    RouteTimeout,
}

impl Termination {
    /// Every termination reason.
    pub const ALL: [Termination; 6] = [
        Termination::Completed,
        Termination::RouteDeviation,
        Termination::Blocked,
        Termination::CommTimeout,
        Termination::AgentCrashed,
        Termination::RouteTimeout,
    ];

    /// The snake_case name used in JSON, e.g. `"route_deviation"`.
    pub fn key(self) -> &'static str {
        match self {
            Termination::Completed => "completed",
            Termination::RouteDeviation => "route_deviation",
            Termination::Blocked => "blocked",
            Termination::CommTimeout => "comm_timeout",
            Termination::AgentCrashed => "agent_crashed",
            Termination::RouteTimeout => "route_timeout",
        }
    }

    /// The reason whose [`key`](Self::key) is `key`, if any.
    pub fn from_key(key: &str) -> Option<Termination> {
        Self::ALL.into_iter().find(|t| t.key() == key)
    }
}

impl fmt::Display for Termination {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.key())
    }
}

/// What one episode (one route) produced: the simulator's output and the input
/// of [`ScoringProtocol::score`](super::ScoringProtocol::score) and `laco score`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeSummary {
    /// Length of the planned route, metres (> 0).
    pub route_length_m: f64,
    /// Route distance covered by the ego, metres; may slightly exceed the route length.
    pub traversed_m: f64,
    /// Straight-line distance from the ego's final position to the route's end, metres.
    pub distance_to_target_m: f64,
    /// Infraction counts; missing in JSON means none.
    #[serde(default)]
    pub infractions: Infractions,
    /// Why the episode ended.
    pub termination: Termination,
    /// Share of the driven distance outside the route's lanes, percent (0..=100).
    /// Reported always, penalised only by the leaderboard presets.
    #[serde(default)]
    pub outside_route_lanes_pct: f64,
    /// Leaderboard 2.0 minimum-speed events: ego speed over surrounding traffic
    /// speed, each in [0, 1]. Empty means no such events.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub min_speed_ratios: Vec<f64>,
}

/// The top-level keys of an [`EpisodeSummary`] in JSON, in declaration order.
pub(crate) const SUMMARY_FIELDS: [&str; 7] = [
    "route_length_m",
    "traversed_m",
    "distance_to_target_m",
    "infractions",
    "termination",
    "outside_route_lanes_pct",
    "min_speed_ratios",
];

impl EpisodeSummary {
    /// Checks the ranges scoring relies on: a positive finite route length,
    /// non-negative finite distances, a percentage in [0, 100] and ratios in [0, 1].
    pub fn validate(&self) -> Result<(), ScoreError> {
        if !(self.route_length_m.is_finite() && self.route_length_m > 0.0) {
            return Err(ScoreError::field(
                "route_length_m",
                format!(
                    "must be a positive finite number, got {}",
                    self.route_length_m
                ),
            ));
        }
        for (name, v) in [
            ("traversed_m", self.traversed_m),
            ("distance_to_target_m", self.distance_to_target_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ScoreError::field(
                    name,
                    format!("must be a non-negative finite number, got {v}"),
                ));
            }
        }
        let pct = self.outside_route_lanes_pct;
        if !(0.0..=100.0).contains(&pct) {
            return Err(ScoreError::field(
                "outside_route_lanes_pct",
                format!("must be in [0, 100], got {pct}"),
            ));
        }
        for (i, &r) in self.min_speed_ratios.iter().enumerate() {
            if !(0.0..=1.0).contains(&r) {
                return Err(ScoreError::field(
                    format!("min_speed_ratios[{i}]"),
                    format!("must be in [0, 1], got {r}"),
                ));
            }
        }
        Ok(())
    }
}
