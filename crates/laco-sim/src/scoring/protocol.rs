//! The scoring protocol: constants, presets and the RC / IS / DS formulas.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::error::ScoreError;
use super::summary::{EpisodeSummary, InfractionKind};

/// Largest IS reduction of one leaderboard 2.0 minimum-speed event (at speed
/// ratio 0): the factor is `1 - MIN_SPEED_MAX_PENALTY * (1 - ratio)`.
/// Origin: CARLA leaderboard 2.0 `statistics_manager.py`, `PENALTY_PERC_DICT`
/// (`MIN_SPEED_INFRACTION: [0.7, 'decreases']`).
pub const MIN_SPEED_MAX_PENALTY: f64 = 0.3;

/// Multiplicative IS penalty per infraction kind: IS = Π p_kind ^ n_kind.
///
/// The values of [`Penalties::CARLA`] are the CARLA leaderboard's
/// (`statistics_manager.py`, `PENALTY_*` / `PENALTY_VALUE_DICT`), which the
/// paper's supplementary "Metric Description" adopts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Penalties {
    pub collision_pedestrian: f64,
    pub collision_vehicle: f64,
    pub collision_static: f64,
    pub red_light: f64,
    pub stop_sign: f64,
    pub scenario_timeout: f64,
    pub yield_emergency: f64,
}

impl Penalties {
    /// The CARLA leaderboard multipliers: pedestrian 0.50, vehicle 0.60,
    /// static 0.65, red light 0.70, stop sign 0.80 (leaderboard 1.0 and 2.0),
    /// scenario timeout 0.70 and yield to emergency vehicle 0.70 (2.0 only;
    /// used by every preset here so that all kinds are always penalised).
    pub const CARLA: Penalties = Penalties {
        collision_pedestrian: 0.50,
        collision_vehicle: 0.60,
        collision_static: 0.65,
        red_light: 0.70,
        stop_sign: 0.80,
        scenario_timeout: 0.70,
        yield_emergency: 0.70,
    };

    /// The multiplier of one infraction of `kind`.
    pub fn get(&self, kind: InfractionKind) -> f64 {
        match kind {
            InfractionKind::CollisionPedestrian => self.collision_pedestrian,
            InfractionKind::CollisionVehicle => self.collision_vehicle,
            InfractionKind::CollisionStatic => self.collision_static,
            InfractionKind::RedLight => self.red_light,
            InfractionKind::StopSign => self.stop_sign,
            InfractionKind::ScenarioTimeout => self.scenario_timeout,
            InfractionKind::YieldEmergency => self.yield_emergency,
        }
    }
}

impl Default for Penalties {
    fn default() -> Self {
        Penalties::CARLA
    }
}

/// The named protocol variants: the paper's (default) and the two CARLA leaderboards.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum ScoringPreset {
    /// The paper's protocol (`"paper"`).
    #[default]
    Paper,
    /// CARLA leaderboard 1.0 (`"leaderboard-1.0"`).
    Leaderboard1,
    /// CARLA leaderboard 2.0 (`"leaderboard-2.0"`).
    Leaderboard2,
}

impl ScoringPreset {
    /// Every preset.
    pub const ALL: [ScoringPreset; 3] = [
        ScoringPreset::Paper,
        ScoringPreset::Leaderboard1,
        ScoringPreset::Leaderboard2,
    ];
    /// The accepted names, in [`ALL`](Self::ALL) order.
    pub const NAMES: [&'static str; 3] = ["paper", "leaderboard-1.0", "leaderboard-2.0"];

    /// The preset's name as accepted by [`FromStr`] and `laco score --preset`.
    pub fn name(self) -> &'static str {
        match self {
            ScoringPreset::Paper => Self::NAMES[0],
            ScoringPreset::Leaderboard1 => Self::NAMES[1],
            ScoringPreset::Leaderboard2 => Self::NAMES[2],
        }
    }
}

impl fmt::Display for ScoringPreset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ScoringPreset {
    type Err = ScoreError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| ScoreError::UnknownPreset { name: s.to_owned() })
    }
}

/// Scoring of one route.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RouteScore {
    /// Route completion, percent (0..=100).
    pub rc: f64,
    /// Infraction score, a factor in [0, 1].
    pub is: f64,
    /// Driving score RC * IS, percent (0..=100).
    pub ds: f64,
    /// Whether the route counts as completed under the protocol's success rule.
    pub success: bool,
}

/// Suite figures: means of per-route figures (the mean DS is the mean of the
/// per-route products, not the product of the means).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct MeanScore {
    pub rc: f64,
    pub is: f64,
    pub ds: f64,
}

/// Means of RC, IS and DS over `scores`; all zeros when `scores` is empty.
pub fn mean_scores(scores: &[RouteScore]) -> MeanScore {
    if scores.is_empty() {
        return MeanScore::default();
    }
    let n = scores.len() as f64;
    let (rc, is, ds) = scores.iter().fold((0.0, 0.0, 0.0), |(rc, is, ds), s| {
        (rc + s.rc, is + s.is, ds + s.ds)
    });
    MeanScore {
        rc: rc / n,
        is: is / n,
        ds: ds / n,
    }
}

/// The full scoring protocol: how a summary is scored and when the simulator
/// ends an episode. The simulator reads its termination thresholds from here.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoringProtocol {
    /// Preset name (`"paper"`, `"leaderboard-1.0"`, `"leaderboard-2.0"`) or a custom label.
    pub name: String,
    /// IS multiplier per infraction kind.
    pub penalties: Penalties,
    /// Success needs traversed / route length strictly above this fraction.
    /// Paper: 0.4 (supplementary "Metric Description"); leaderboard: 0.99
    /// (`RouteCompletionTest`, completion > 99 %).
    pub success_min_traversed_frac: f64,
    /// Success needs the final distance to the target strictly below this, metres.
    /// 10 m in the paper and the leaderboard (`RouteCompletionTest.DISTANCE_THRESHOLD`).
    pub success_max_distance_m: f64,
    /// End the episode when the ego is farther than this from the route, metres.
    /// Paper: 50 m; leaderboard: 30 m (`InRouteTest`, `offroad_max`).
    pub deviation_m: f64,
    /// Below this speed the ego counts as stopped, m/s.
    /// Paper: 0.5 m/s; leaderboard: 0.1 m/s (`ActorBlockedTest` / `ActorSpeedAboveThresholdTest`).
    pub blocked_speed_mps: f64,
    /// End the episode (blocked) after being stopped longer than this, seconds.
    /// Paper: 30 s; leaderboard: 180 s.
    pub blocked_s: f64,
    /// End the episode when no control has arrived for this long, seconds (60 s;
    /// LACO runtime rule from the paper's setup, not a leaderboard criterion).
    pub comm_timeout_s: f64,
    /// Route time budget per metre of route, seconds (0.8 s/m).
    pub route_timeout_s_per_m: f64,
    /// Route time budget base, seconds (8 s): budget = base + per_m * length.
    pub route_timeout_base_s: f64,
    /// Multiply IS by (1 - outside_route_lanes_pct / 100). Paper: false (reported
    /// only); leaderboard: true (`OUTSIDE_ROUTE_LANES_INFRACTION`).
    pub penalise_outside_lanes: bool,
    /// Multiply IS by `1 - 0.3 * (1 - ratio)` per minimum-speed event.
    /// Only leaderboard 2.0 (`MIN_SPEED_INFRACTION`).
    pub penalise_min_speed: bool,
}

impl ScoringProtocol {
    /// The paper's protocol (supplementary "Metric Description"): CARLA multipliers,
    /// success at > 40 % traversed and < 10 m to target, deviation 50 m, blocked
    /// below 0.5 m/s for 30 s, lane departure reported but not penalised.
    pub fn paper() -> Self {
        ScoringProtocol {
            name: ScoringPreset::Paper.name().to_owned(),
            penalties: Penalties::CARLA,
            success_min_traversed_frac: 0.4,
            success_max_distance_m: 10.0,
            deviation_m: 50.0,
            blocked_speed_mps: 0.5,
            blocked_s: 30.0,
            comm_timeout_s: 60.0,
            route_timeout_s_per_m: 0.8,
            route_timeout_base_s: 8.0,
            penalise_outside_lanes: false,
            penalise_min_speed: false,
        }
    }

    /// The protocol of a named preset. Leaderboard 1.0 (CARLA `statistics_manager.py`):
    /// outside-lanes factor, success at > 99 %, blocked below 0.1 m/s for 180 s,
    /// deviation 30 m. Leaderboard 2.0: as 1.0 plus the minimum-speed factor.
    pub fn preset(p: ScoringPreset) -> Self {
        match p {
            ScoringPreset::Paper => Self::paper(),
            ScoringPreset::Leaderboard1 | ScoringPreset::Leaderboard2 => ScoringProtocol {
                name: p.name().to_owned(),
                success_min_traversed_frac: 0.99,
                deviation_m: 30.0,
                blocked_speed_mps: 0.1,
                blocked_s: 180.0,
                penalise_outside_lanes: true,
                penalise_min_speed: p == ScoringPreset::Leaderboard2,
                ..Self::paper()
            },
        }
    }

    /// The multiplier of one infraction of `kind`.
    pub fn penalty(&self, kind: InfractionKind) -> f64 {
        self.penalties.get(kind)
    }

    /// Time budget of a route of `route_length_m` metres, seconds:
    /// `route_timeout_base_s + route_timeout_s_per_m * route_length_m`.
    pub fn route_timeout_s(&self, route_length_m: f64) -> f64 {
        self.route_timeout_base_s + self.route_timeout_s_per_m * route_length_m
    }

    /// Whether the summary counts as a completed route: traversed fraction strictly
    /// above [`success_min_traversed_frac`](Self::success_min_traversed_frac) and
    /// final distance strictly below [`success_max_distance_m`](Self::success_max_distance_m).
    pub fn is_success(&self, s: &EpisodeSummary) -> bool {
        traversed_frac(s) > self.success_min_traversed_frac
            && s.distance_to_target_m < self.success_max_distance_m
    }

    /// Scores one route: RC = 100 * traversed / length clamped to [0, 100] (100 on
    /// success), IS = Π p^n times the preset's extra factors, DS = RC * IS.
    ///
    /// Meant for summaries that pass [`EpisodeSummary::validate`]; other inputs give
    /// finite figures in range but no particular meaning.
    pub fn score(&self, s: &EpisodeSummary) -> RouteScore {
        let success = self.is_success(s);
        let rc = if success {
            100.0
        } else {
            (100.0 * traversed_frac(s)).clamp(0.0, 100.0)
        };

        let mut is: f64 = s
            .infractions
            .iter()
            .map(|(kind, n)| {
                self.penalty(kind)
                    .powi(i32::try_from(n).unwrap_or(i32::MAX))
            })
            .product();
        if self.penalise_outside_lanes {
            is *= unit(1.0 - s.outside_route_lanes_pct / 100.0);
        }
        if self.penalise_min_speed {
            for &ratio in &s.min_speed_ratios {
                is *= 1.0 - MIN_SPEED_MAX_PENALTY * (1.0 - unit(ratio));
            }
        }
        let is = unit(is);
        RouteScore {
            rc,
            is,
            ds: rc * is,
            success,
        }
    }

    /// Scores every summary, in order.
    pub fn score_all(&self, summaries: &[EpisodeSummary]) -> Vec<RouteScore> {
        summaries.iter().map(|s| self.score(s)).collect()
    }
}

impl Default for ScoringProtocol {
    fn default() -> Self {
        Self::paper()
    }
}

/// traversed / route length, 0 when the length is not a positive finite number
/// or the ratio is not a number.
fn traversed_frac(s: &EpisodeSummary) -> f64 {
    if !(s.route_length_m.is_finite() && s.route_length_m > 0.0) {
        return 0.0;
    }
    let f = s.traversed_m / s.route_length_m;
    if f.is_nan() { 0.0 } else { f }
}

/// Clamps to [0, 1], mapping NaN to 0.
fn unit(x: f64) -> f64 {
    if x.is_nan() { 0.0 } else { x.clamp(0.0, 1.0) }
}
