//! Planar geometry shared by the map, the actors and the sensors.
//!
//! World frame: x east, y north, metres; yaw counter-clockwise from +x, radians.
//! Traffic drives on the right.

use serde::{Deserialize, Serialize};

/// A point or direction in the world frame.
pub type Vec2 = nalgebra::Vector2<f64>;

/// `Vec2::new` as a free function, for brevity in geometric code.
#[inline]
pub fn v2(x: f64, y: f64) -> Vec2 {
    Vec2::new(x, y)
}

/// Unit vector pointing along `yaw`.
#[inline]
pub fn dir(yaw: f64) -> Vec2 {
    v2(yaw.cos(), yaw.sin())
}

/// Wraps an angle into (-π, π].
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    } else if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    }
    a
}

/// 2D cross product (z component).
#[inline]
pub fn cross(a: Vec2, b: Vec2) -> f64 {
    a.x * b.y - a.y * b.x
}

/// A position and heading in the world frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose2 {
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }
    pub fn pos(&self) -> Vec2 {
        v2(self.x, self.y)
    }
    pub fn forward(&self) -> Vec2 {
        dir(self.yaw)
    }
    /// Expresses a world point in this pose's frame (x forward, y left).
    pub fn to_local(&self, p: Vec2) -> Vec2 {
        let d = p - self.pos();
        let (s, c) = self.yaw.sin_cos();
        v2(c * d.x + s * d.y, -s * d.x + c * d.y)
    }
    /// Rotates a world direction into this pose's frame.
    pub fn dir_to_local(&self, d: Vec2) -> Vec2 {
        let (s, c) = self.yaw.sin_cos();
        v2(c * d.x + s * d.y, -s * d.x + c * d.y)
    }
    /// Maps a point of this pose's frame into the world.
    pub fn to_world(&self, p: Vec2) -> Vec2 {
        let (s, c) = self.yaw.sin_cos();
        self.pos() + v2(c * p.x - s * p.y, s * p.x + c * p.y)
    }
}

/// An axis-aligned rectangle.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rect {
    pub min: [f64; 2],
    pub max: [f64; 2],
}

impl Rect {
    pub fn new(x0: f64, y0: f64, x1: f64, y1: f64) -> Self {
        Self { min: [x0.min(x1), y0.min(y1)], max: [x0.max(x1), y0.max(y1)] }
    }
    pub fn contains(&self, p: Vec2) -> bool {
        p.x >= self.min[0] && p.x <= self.max[0] && p.y >= self.min[1] && p.y <= self.max[1]
    }
    pub fn center(&self) -> Vec2 {
        v2(0.5 * (self.min[0] + self.max[0]), 0.5 * (self.min[1] + self.max[1]))
    }
    pub fn half_extents(&self) -> Vec2 {
        v2(0.5 * (self.max[0] - self.min[0]), 0.5 * (self.max[1] - self.min[1]))
    }
    pub fn width(&self) -> f64 {
        self.max[0] - self.min[0]
    }
    pub fn height(&self) -> f64 {
        self.max[1] - self.min[1]
    }
    pub fn inflate(&self, m: f64) -> Rect {
        Rect::new(self.min[0] - m, self.min[1] - m, self.max[0] + m, self.max[1] + m)
    }
    /// Distance from `p` to the rectangle (0 inside).
    pub fn distance(&self, p: Vec2) -> f64 {
        let dx = (self.min[0] - p.x).max(p.x - self.max[0]).max(0.0);
        let dy = (self.min[1] - p.y).max(p.y - self.max[1]).max(0.0);
        dx.hypot(dy)
    }
    /// Whether the segment a→b crosses or touches the rectangle.
    pub fn intersects_segment(&self, a: Vec2, b: Vec2) -> bool {
        // Liang–Barsky clipping.
        let d = b - a;
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (p, q) in [
            (-d.x, a.x - self.min[0]),
            (d.x, self.max[0] - a.x),
            (-d.y, a.y - self.min[1]),
            (d.y, self.max[1] - a.y),
        ] {
            if p == 0.0 {
                if q < 0.0 {
                    return false;
                }
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
                if t0 > t1 {
                    return false;
                }
            }
        }
        true
    }
}

/// Where segments p0→p1 and q0→q1 cross, as fractions (t along p, u along q).
pub fn segment_intersection(p0: Vec2, p1: Vec2, q0: Vec2, q1: Vec2) -> Option<(f64, f64)> {
    let r = p1 - p0;
    let s = q1 - q0;
    let den = cross(r, s);
    if den.abs() < 1e-12 {
        return None;
    }
    let qp = q0 - p0;
    let t = cross(qp, s) / den;
    let u = cross(qp, r) / den;
    ((0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)).then_some((t, u))
}

/// A polyline parameterised by arc length `s`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Path {
    pts: Vec<Vec2>,
    cum: Vec<f64>,
}

/// A point of a [`Path`] closest to a query point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Arc length of the closest point.
    pub s: f64,
    /// Signed lateral offset, positive to the left of the direction of travel.
    pub lateral: f64,
    /// Euclidean distance to the closest point.
    pub distance: f64,
}

impl Path {
    /// Builds a path from points; consecutive duplicates are dropped.
    pub fn new(points: impl IntoIterator<Item = Vec2>) -> Self {
        let mut pts: Vec<Vec2> = Vec::new();
        for p in points {
            if pts.last().is_none_or(|q| (p - q).norm() > 1e-6) {
                pts.push(p);
            }
        }
        let mut cum = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        for i in 0..pts.len() {
            if i > 0 {
                acc += (pts[i] - pts[i - 1]).norm();
            }
            cum.push(acc);
        }
        Self { pts, cum }
    }

    /// A circular arc from `start` heading `yaw0` turning to `yaw1`, as a path.
    pub fn arc(start: Vec2, yaw0: f64, yaw1: f64, radius: f64, step: f64) -> Self {
        let turn = wrap_angle(yaw1 - yaw0);
        let sign = turn.signum();
        let centre = start + radius * dir(yaw0 + sign * std::f64::consts::FRAC_PI_2);
        let n = ((radius * turn.abs() / step).ceil() as usize).max(2);
        let a0 = yaw0 - sign * std::f64::consts::FRAC_PI_2;
        Self::new((0..=n).map(|i| {
            let a = a0 + turn * (i as f64 / n as f64);
            centre + radius * dir(a)
        }))
    }

    pub fn len(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }
    pub fn is_empty(&self) -> bool {
        self.pts.len() < 2
    }
    pub fn points(&self) -> &[Vec2] {
        &self.pts
    }
    pub fn start(&self) -> Vec2 {
        self.pts.first().copied().unwrap_or_default()
    }
    pub fn end(&self) -> Vec2 {
        self.pts.last().copied().unwrap_or_default()
    }

    fn segment_at(&self, s: f64) -> usize {
        if self.pts.len() < 2 {
            return 0;
        }
        let i = self.cum.partition_point(|&c| c <= s);
        i.clamp(1, self.pts.len() - 1) - 1
    }

    /// The point at arc length `s` (clamped to the path; extrapolated linearly beyond the ends).
    pub fn point_at(&self, s: f64) -> Vec2 {
        match self.pts.len() {
            0 => Vec2::zeros(),
            1 => self.pts[0],
            _ => {
                let i = self.segment_at(s);
                let l = self.cum[i + 1] - self.cum[i];
                let t = (s - self.cum[i]) / l;
                self.pts[i] + (self.pts[i + 1] - self.pts[i]) * t
            }
        }
    }

    /// The heading of the path at arc length `s`.
    pub fn heading_at(&self, s: f64) -> f64 {
        if self.pts.len() < 2 {
            return 0.0;
        }
        let i = self.segment_at(s);
        let d = self.pts[i + 1] - self.pts[i];
        d.y.atan2(d.x)
    }

    /// Curvature (1/m, signed, positive to the left) around `s`, from headings `h` apart.
    pub fn curvature_at(&self, s: f64, h: f64) -> f64 {
        let a = self.heading_at(s - h);
        let b = self.heading_at(s + h);
        wrap_angle(b - a) / (2.0 * h)
    }

    /// Closest point over the whole path.
    pub fn project(&self, p: Vec2) -> Projection {
        self.project_range(p, 0, self.pts.len().saturating_sub(1))
    }

    /// Closest point searched only within `[s_lo, s_hi]` (cheap incremental tracking).
    pub fn project_window(&self, p: Vec2, s_lo: f64, s_hi: f64) -> Projection {
        if self.pts.len() < 2 {
            return self.project(p);
        }
        let i0 = self.segment_at(s_lo.max(0.0));
        let i1 = (self.segment_at(s_hi.min(self.len())) + 1).min(self.pts.len() - 1);
        self.project_range(p, i0, i1)
    }

    fn project_range(&self, p: Vec2, i0: usize, i1: usize) -> Projection {
        if self.pts.len() < 2 {
            let q = self.start();
            return Projection { s: 0.0, lateral: 0.0, distance: (p - q).norm() };
        }
        let mut best = Projection { s: 0.0, lateral: 0.0, distance: f64::INFINITY };
        let last = self.pts.len() - 2;
        for i in i0..i1.max(i0 + 1).min(last + 1) {
            let a = self.pts[i];
            let b = self.pts[i + 1];
            let ab = b - a;
            let l2 = ab.norm_squared();
            let mut t = ((p - a).dot(&ab) / l2).clamp(0.0, 1.0);
            // Beyond the ends the path is extended along its end segments.
            if i == 0 && (p - a).dot(&ab) < 0.0 {
                t = (p - a).dot(&ab) / l2;
            }
            if i == last && (p - a).dot(&ab) > l2 {
                t = (p - a).dot(&ab) / l2;
            }
            let q = a + ab * t;
            let d = (p - q).norm();
            if d < best.distance {
                let l = l2.sqrt();
                best = Projection {
                    s: self.cum[i] + t * l,
                    lateral: cross(ab, p - a) / l,
                    distance: d,
                };
            }
        }
        best
    }

    /// The sub-path between arc lengths `s0` and `s1`.
    pub fn slice(&self, s0: f64, s1: f64) -> Path {
        let (s0, s1) = (s0.max(0.0), s1.min(self.len()));
        let mut pts = vec![self.point_at(s0)];
        for (p, &c) in self.pts.iter().zip(&self.cum) {
            if c > s0 && c < s1 {
                pts.push(*p);
            }
        }
        pts.push(self.point_at(s1));
        Path::new(pts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_path_projection_and_lateral_sign() {
        let p = Path::new([v2(0.0, 0.0), v2(10.0, 0.0)]);
        let pr = p.project(v2(4.0, 2.0));
        assert!((pr.s - 4.0).abs() < 1e-9);
        assert!((pr.lateral - 2.0).abs() < 1e-9, "left of travel is positive");
        assert!((p.point_at(7.5) - v2(7.5, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn arc_has_the_right_length_and_end_heading() {
        let a = Path::arc(v2(0.0, 0.0), 0.0, std::f64::consts::FRAC_PI_2, 10.0, 0.2);
        let expect = 10.0 * std::f64::consts::FRAC_PI_2;
        assert!((a.len() - expect).abs() < 0.01, "{}", a.len());
        assert!((a.end() - v2(10.0, 10.0)).norm() < 1e-6);
        assert!((a.curvature_at(a.len() / 2.0, 1.0) - 0.1).abs() < 0.01);
    }

    #[test]
    fn pose_round_trip() {
        let pose = Pose2::new(3.0, -2.0, 0.7);
        let w = v2(10.0, 4.0);
        assert!((pose.to_world(pose.to_local(w)) - w).norm() < 1e-9);
    }

    #[test]
    fn rect_segment_intersection() {
        let r = Rect::new(0.0, 0.0, 2.0, 2.0);
        assert!(r.intersects_segment(v2(-1.0, 1.0), v2(3.0, 1.0)));
        assert!(!r.intersects_segment(v2(-1.0, 3.0), v2(3.0, 3.0)));
        assert!(r.intersects_segment(v2(1.0, 1.0), v2(1.5, 1.5)));
    }
}
