//! The TOML form of a map (`config/maps/*.toml`).

use serde::{Deserialize, Serialize};

/// A town laid out on a grid of two-way roads.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapConfig {
    pub name: String,
    #[serde(default = "default_lane_width")]
    pub lane_width_m: f64,
    #[serde(default = "default_sidewalk")]
    pub sidewalk_width_m: f64,
    /// Extra space between a crossing road's edge and the stop line; room for the
    /// crosswalk and the turning radius.
    #[serde(default = "default_corner")]
    pub corner_radius_m: f64,
    #[serde(default = "default_speed_limit")]
    pub speed_limit_mps: f64,
    pub grid: GridConfig,
    #[serde(default)]
    pub junctions: JunctionConfig,
    #[serde(default)]
    pub signals: SignalConfig,
    #[serde(default)]
    pub buildings: BuildingConfig,
    #[serde(default, rename = "prop")]
    pub props: Vec<PropConfig>,
}

fn default_lane_width() -> f64 {
    3.5
}
fn default_sidewalk() -> f64 {
    4.0
}
fn default_corner() -> f64 {
    6.0
}
fn default_speed_limit() -> f64 {
    8.33
}

/// Road centre lines: vertical roads at `xs`, horizontal roads at `ys`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridConfig {
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    /// Lanes per direction of each vertical road (one entry per `xs`), default 2.
    #[serde(default)]
    pub lanes_vertical: Vec<usize>,
    /// Lanes per direction of each horizontal road (one entry per `ys`), default 2.
    #[serde(default)]
    pub lanes_horizontal: Vec<usize>,
}

/// How junctions with three or four arms are controlled. Bends (two arms) need none.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JunctionConfig {
    #[serde(default = "default_control")]
    pub default: ControlKind,
    /// Grid indices `[i, j]` (i along xs, j along ys) of all-way-stop junctions.
    #[serde(default)]
    pub stop: Vec<[usize; 2]>,
    /// Grid indices of signalised junctions (overrides `default`).
    #[serde(default)]
    pub signal: Vec<[usize; 2]>,
    /// Two-way stops: the major road has right of way, the minor arms stop and yield.
    #[serde(default)]
    pub priority: Vec<PriorityConfig>,
}

impl Default for JunctionConfig {
    fn default() -> Self {
        Self { default: default_control(), stop: Vec::new(), signal: Vec::new(), priority: Vec::new() }
    }
}

/// A two-way-stop junction.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorityConfig {
    pub at: [usize; 2],
    pub major: Axis,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    Vertical,
    Horizontal,
}

fn default_control() -> ControlKind {
    ControlKind::Signal
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlKind {
    Signal,
    Stop,
}

/// Two-phase signal timing (north–south, then east–west), with per-junction offsets.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignalConfig {
    #[serde(default = "default_green")]
    pub green_s: f64,
    #[serde(default = "default_yellow")]
    pub yellow_s: f64,
    #[serde(default = "default_all_red")]
    pub all_red_s: f64,
    /// Offset of junction `[i, j]` is `(i + j) * offset_step_s` modulo the cycle.
    #[serde(default = "default_offset_step")]
    pub offset_step_s: f64,
}

impl Default for SignalConfig {
    fn default() -> Self {
        Self {
            green_s: default_green(),
            yellow_s: default_yellow(),
            all_red_s: default_all_red(),
            offset_step_s: default_offset_step(),
        }
    }
}

fn default_green() -> f64 {
    12.0
}
fn default_yellow() -> f64 {
    3.0
}
fn default_all_red() -> f64 {
    2.0
}
fn default_offset_step() -> f64 {
    7.0
}

/// Buildings fill each block behind its sidewalk, split into lots by alleys.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BuildingConfig {
    #[serde(default = "default_setback")]
    pub setback_m: f64,
    #[serde(default = "default_min_lot")]
    pub min_lot_m: f64,
    #[serde(default = "default_max_lot")]
    pub max_lot_m: f64,
    #[serde(default = "default_alley")]
    pub alley_m: f64,
    /// Seed of the lot generator.
    #[serde(default)]
    pub seed: u64,
}

impl Default for BuildingConfig {
    fn default() -> Self {
        Self {
            setback_m: default_setback(),
            min_lot_m: default_min_lot(),
            max_lot_m: default_max_lot(),
            alley_m: default_alley(),
            seed: 0,
        }
    }
}

fn default_setback() -> f64 {
    1.0
}
fn default_min_lot() -> f64 {
    14.0
}
fn default_max_lot() -> f64 {
    30.0
}
fn default_alley() -> f64 {
    5.0
}

/// A static street prop that blocks sight (kiosk, parked truck, ...).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PropConfig {
    pub kind: PropKind,
    pub position: [f64; 2],
    /// Length along `heading_deg` and width, metres; defaults per kind.
    #[serde(default)]
    pub size: Option<[f64; 2]>,
    #[serde(default)]
    pub heading_deg: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PropKind {
    Kiosk,
    Truck,
    Bus,
    Hedge,
}

impl PropKind {
    /// Default (length, width) in metres.
    pub fn default_size(self) -> [f64; 2] {
        match self {
            PropKind::Kiosk => [2.5, 2.5],
            PropKind::Truck => [8.0, 2.6],
            PropKind::Bus => [12.0, 2.6],
            PropKind::Hedge => [6.0, 1.2],
        }
    }
}
