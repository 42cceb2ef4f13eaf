//! Traffic-light timing: a pure function of time, so every process agrees on it.

use serde::{Deserialize, Serialize};

/// What a light shows to an approach.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LightState {
    Green,
    Yellow,
    Red,
}

/// Two-phase plan: north–south green, yellow, all red; then east–west likewise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SignalPlan {
    pub green_s: f64,
    pub yellow_s: f64,
    pub all_red_s: f64,
}

impl SignalPlan {
    pub fn cycle_s(&self) -> f64 {
        2.0 * (self.green_s + self.yellow_s + self.all_red_s)
    }

    /// State shown to approaches of the north–south group (`vertical`) or the east–west group.
    pub fn state(&self, vertical: bool, offset_s: f64, t: f64) -> LightState {
        let half = self.green_s + self.yellow_s + self.all_red_s;
        let mut u = (t + offset_s).rem_euclid(self.cycle_s());
        if !vertical {
            u = (u + half).rem_euclid(self.cycle_s());
        }
        if u < self.green_s {
            LightState::Green
        } else if u < self.green_s + self.yellow_s {
            LightState::Yellow
        } else {
            LightState::Red
        }
    }

    /// Seconds until the group's light next turns green (0 while green).
    pub fn time_to_green(&self, vertical: bool, offset_s: f64, t: f64) -> f64 {
        let half = self.green_s + self.yellow_s + self.all_red_s;
        let mut u = (t + offset_s).rem_euclid(self.cycle_s());
        if !vertical {
            u = (u + half).rem_euclid(self.cycle_s());
        }
        if u < self.green_s { 0.0 } else { self.cycle_s() - u }
    }

    /// Whether pedestrians may start crossing an arm: crosswalks over a north/south arm
    /// walk with east–west traffic, and the other way round.
    pub fn walk(&self, arm_vertical: bool, offset_s: f64, t: f64) -> bool {
        self.state(!arm_vertical, offset_s, t) == LightState::Green
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_groups_are_never_green_together() {
        let p = SignalPlan { green_s: 12.0, yellow_s: 3.0, all_red_s: 2.0 };
        let mut t = 0.0;
        while t < 100.0 {
            let a = p.state(true, 5.0, t);
            let b = p.state(false, 5.0, t);
            assert!(!(a != LightState::Red && b != LightState::Red), "t={t}: {a:?} {b:?}");
            t += 0.05;
        }
        assert_eq!(p.state(true, 0.0, 1.0), LightState::Green);
        assert_eq!(p.state(true, 0.0, 13.0), LightState::Yellow);
        assert_eq!(p.state(true, 0.0, 16.0), LightState::Red);
        assert_eq!(p.state(false, 0.0, 18.0), LightState::Green);
        assert!((p.time_to_green(false, 0.0, 1.0) - 16.0).abs() < 1e-9);
    }
}
