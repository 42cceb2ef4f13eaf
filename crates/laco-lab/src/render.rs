//! Top-down PNG frames: roads, sidewalks, crosswalks, buildings, lights and
//! stop signs, actors, connected vehicles with their routes and sensor
//! coverage. For people to see what happened in an episode.
//!
//! Colours: connected vehicles orange (V0), green (V1), then purple, teal...;
//! background vehicles blue, parked ones grey-blue; pedestrians magenta,
//! cyclists cyan; buildings dark grey, props brown; sensor rays pale yellow; a
//! scenario's hazard actors (the walker behind the kiosk, the red-light runner) ringed red.

use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Rect as SkRect, Stroke, Transform};

use laco_sim::actors::ActorClass;
use laco_sim::geom::{Pose2, Rect, Vec2, dir};
use laco_sim::map::{JunctionControl, LightState, Map, PropKind};
use laco_sim::sensors::SensorFrame;
use laco_sim::world::World;

/// What part of the world a frame shows.
#[derive(Clone, Copy, Debug)]
pub struct View {
    pub center: Vec2,
    /// Width and height shown, metres.
    pub span_m: f64,
    pub px_per_m: f64,
}

impl View {
    /// Centred on the active connected vehicles (or all of them when none is active).
    pub fn around_cavs(world: &World, span_m: f64, px_per_m: f64) -> View {
        let active: Vec<Vec2> = world.cavs.iter().filter(|c| c.active()).map(|c| c.state.pose.pos()).collect();
        let pts = if active.is_empty() { world.cavs.iter().map(|c| c.state.pose.pos()).collect() } else { active };
        let c = pts.iter().fold(Vec2::zeros(), |a, p| a + p) / pts.len().max(1) as f64;
        View { center: c, span_m, px_per_m }
    }

    fn size(&self) -> u32 {
        (self.span_m * self.px_per_m).round().max(16.0) as u32
    }
    fn px(&self, p: Vec2) -> (f32, f32) {
        let half = self.span_m / 2.0;
        (((p.x - self.center.x + half) * self.px_per_m) as f32, ((half - (p.y - self.center.y)) * self.px_per_m) as f32)
    }
}

fn paint(r: u8, g: u8, b: u8, a: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(Color::from_rgba8(r, g, b, a));
    p.anti_alias = true;
    p
}

pub use laco_proto::record::cav_color;

struct Canvas {
    pix: Pixmap,
    view: View,
}

impl Canvas {
    fn rect(&mut self, r: &Rect, p: &Paint) {
        let (x0, y0) = self.view.px(laco_sim::geom::v2(r.min[0], r.max[1]));
        let (x1, y1) = self.view.px(laco_sim::geom::v2(r.max[0], r.min[1]));
        if let Some(rr) = SkRect::from_ltrb(x0.min(x1), y0.min(y1), x0.max(x1), y0.max(y1)) {
            self.pix.fill_rect(rr, p, Transform::identity(), None);
        }
    }

    fn poly(&mut self, pts: &[Vec2], p: &Paint) {
        let mut pb = PathBuilder::new();
        for (k, q) in pts.iter().enumerate() {
            let (x, y) = self.view.px(*q);
            if k == 0 { pb.move_to(x, y) } else { pb.line_to(x, y) }
        }
        pb.close();
        if let Some(path) = pb.finish() {
            self.pix.fill_path(&path, p, FillRule::Winding, Transform::identity(), None);
        }
    }

    fn line(&mut self, pts: &[Vec2], width_m: f64, p: &Paint) {
        let mut pb = PathBuilder::new();
        for (k, q) in pts.iter().enumerate() {
            let (x, y) = self.view.px(*q);
            if k == 0 { pb.move_to(x, y) } else { pb.line_to(x, y) }
        }
        if let Some(path) = pb.finish() {
            let stroke = Stroke { width: (width_m * self.view.px_per_m).max(1.0) as f32, ..Stroke::default() };
            self.pix.stroke_path(&path, p, &stroke, Transform::identity(), None);
        }
    }

    fn boxed(&mut self, pose: &Pose2, len: f64, width: f64, p: &Paint) {
        let (h, w) = (len / 2.0, width / 2.0);
        let corners = [(h, w), (h, -w), (-h, -w), (-h, w)].map(|(a, b)| pose.to_world(laco_sim::geom::v2(a, b)));
        self.poly(&corners, p);
    }

    fn disc(&mut self, c: Vec2, r_m: f64, p: &Paint) {
        let (x, y) = self.view.px(c);
        if let Some(path) = PathBuilder::from_circle(x, y, (r_m * self.view.px_per_m).max(1.5) as f32) {
            self.pix.fill_path(&path, p, FillRule::Winding, Transform::identity(), None);
        }
    }
}

impl Canvas {
    /// Sidewalks (blocks), then roads and junctions over them.
    fn ground(&mut self, map: &Map) {
        for b in &map.blocks {
            self.rect(&b.area, &paint(190, 190, 185, 255));
            self.rect(&b.area.inflate(-map.sidewalk_width), &paint(140, 160, 120, 255));
        }
        let road = paint(70, 70, 72, 255);
        for r in &map.roads {
            self.rect(&r.area, &road);
        }
        for j in &map.junctions {
            let hv = j.arms.iter().flatten().filter(|&&r| map.roads[r].vertical).map(|&r| map.roads[r].lanes_per_dir).max().unwrap_or(1) as f64 * map.lane_width;
            let hh = j.arms.iter().flatten().filter(|&&r| !map.roads[r].vertical).map(|&r| map.roads[r].lanes_per_dir).max().unwrap_or(1) as f64 * map.lane_width;
            let c = j.center;
            self.rect(&Rect::new(c.x - hv, j.area.min[1], c.x + hv, j.area.max[1]), &road);
            self.rect(&Rect::new(j.area.min[0], c.y - hh, j.area.max[0], c.y + hh), &road);
        }
    }

    /// Lane markings (centre lines yellow, lane dividers white) and crosswalk stripes.
    fn markings(&mut self, map: &Map) {
        for r in &map.roads {
            let (a, b) = (r.center[0], r.center[1]);
            self.line(&[a, b], 0.15, &paint(230, 200, 40, 255));
            for lanes in [&r.lanes_up, &r.lanes_down] {
                for w in lanes.windows(2) {
                    let (p, q) = (map.lanes[w[0]].path.points()[0], map.lanes[w[1]].path.points()[0]);
                    let off = (q - p) * 0.5;
                    let l = &map.lanes[w[0]].path;
                    self.line(&[l.start() + off, l.end() + off], 0.12, &paint(220, 220, 220, 200));
                }
            }
        }
        for cw in &map.crosswalks {
            let a = cw.area;
            let vertical_stripes = a.width() > a.height();
            let (len, n) = if vertical_stripes { (a.width(), (a.width() / 1.0) as usize) } else { (a.height(), (a.height() / 1.0) as usize) };
            for k in 0..n {
                if k % 2 == 1 {
                    continue;
                }
                let t0 = k as f64 * len / n as f64;
                let t1 = t0 + len / n as f64;
                let stripe = if vertical_stripes {
                    Rect::new(a.min[0] + t0, a.min[1] + 0.3, a.min[0] + t1, a.max[1] - 0.3)
                } else {
                    Rect::new(a.min[0] + 0.3, a.min[1] + t0, a.max[0] - 0.3, a.min[1] + t1)
                };
                self.rect(&stripe, &paint(235, 235, 235, 230));
            }
        }
    }

    /// Buildings, props and scenario obstacles.
    fn statics(&mut self, world: &World) {
        for (i, o) in world.statics.iter().enumerate() {
            let p = match o.prop {
                None => paint(80, 80, 90, 255),
                Some(PropKind::Kiosk) => paint(150, 90, 40, 255),
                Some(PropKind::Truck) | Some(PropKind::Bus) => paint(110, 110, 150, 255),
                Some(PropKind::Hedge) => paint(40, 100, 40, 255),
            };
            if o.heading == 0.0 {
                self.rect(&world.static_rect(i), &p);
            } else {
                self.boxed(&Pose2::new(o.center.x, o.center.y, o.heading), o.size[0], o.size[1], &p);
            }
        }
    }

    /// Lights (in their current state) and stop signs at the stop lines.
    fn junction_controls(&mut self, world: &World) {
        let map = &world.map;
        for l in &map.lanes {
            let Some(app) = l.approach else { continue };
            match app.control {
                JunctionControl::Signal => {
                    if let (Some(pos), Some(state)) = (map.light_position(l.id), map.light_for(l.id, world.time)) {
                        let p = match state {
                            LightState::Green => paint(0, 230, 0, 255),
                            LightState::Yellow => paint(250, 210, 0, 255),
                            LightState::Red => paint(240, 0, 0, 255),
                        };
                        self.disc(pos, 0.7, &p);
                        let heading = l.heading().map_or(0.0, |h| h.yaw());
                        let n = dir(heading + std::f64::consts::FRAC_PI_2) * (0.5 * map.lane_width);
                        let e = l.path.end();
                        self.line(&[e - n, e + n], 0.3, &p);
                    }
                }
                JunctionControl::Stop => {
                    let heading = l.heading().map_or(0.0, |h| h.yaw());
                    let e = l.path.end();
                    let n = dir(heading + std::f64::consts::FRAC_PI_2) * (0.5 * map.lane_width);
                    self.line(&[e - n, e + n], 0.4, &paint(250, 250, 250, 255));
                    self.disc(e - n * 2.3, 0.6, &paint(200, 0, 0, 255));
                }
                JunctionControl::None => {}
            }
        }
    }

    /// Routes and sensor coverage of the connected vehicles.
    fn coverage(&mut self, world: &World, frames: &[Option<SensorFrame>]) {
        for (i, cav) in world.cavs.iter().enumerate() {
            let (r, g, b) = cav_color(i);
            self.line(cav.route.path.points(), 0.35, &paint(r, g, b, 150));
            if let Some(Some(f)) = frames.get(i) {
                let pose = cav.state.pose;
                let origin = pose.pos();
                for pair in f.rays.windows(2) {
                    if pair[0].camera != pair[1].camera {
                        continue;
                    }
                    let q0 = origin + dir(pose.yaw + pair[0].bearing as f64) * pair[0].range as f64;
                    let q1 = origin + dir(pose.yaw + pair[1].bearing as f64) * pair[1].range as f64;
                    self.poly(&[origin, q0, q1], &paint(255, 255, 150, 45));
                }
            }
        }
    }

    /// Walkers, vehicles and the connected vehicles (a white nose shows the heading).
    fn actors(&mut self, world: &World) {
        for w in &world.walkers {
            if w.is_down() {
                self.disc(w.pos, 0.4, &paint(60, 60, 60, 255));
                continue;
            }
            match w.class {
                ActorClass::Cyclist => self.boxed(&w.pose(), 1.8, 0.7, &paint(0, 220, 230, 255)),
                _ => self.disc(w.pos, 0.35, &paint(230, 0, 200, 255)),
            }
        }
        for v in &world.vehicles {
            let p = if v.behavior.parked { paint(120, 130, 160, 255) } else { paint(40, 90, 220, 255) };
            self.boxed(&v.state.pose, v.params.length, v.params.width, &p);
        }
        for (i, cav) in world.cavs.iter().enumerate() {
            let (r, g, b) = cav_color(i);
            let a = if cav.active() { 255 } else { 90 };
            self.boxed(&cav.state.pose, cav.params.length, cav.params.width, &paint(r, g, b, a));
            // A white nose shows the heading.
            let nose = cav.state.pose.to_world(laco_sim::geom::v2(0.5 * cav.params.length - 0.5, 0.0));
            self.disc(nose, 0.35, &paint(255, 255, 255, a));
        }
    }

    /// Scenario hazards (a red ring) and the lines jaywalkers cross.
    fn hazards(&mut self, world: &World) {
        for s in &world.scenarios {
            for &a in &s.actors {
                if let Some(o) = world.object_index(a).and_then(|k| world.objects().get(k)) {
                    let r = 0.5 * o.size[0].max(o.size[1]) + 1.2;
                    let ring: Vec<Vec2> = (0..=24).map(|k| o.pos() + dir(k as f64 * std::f64::consts::TAU / 24.0) * r).collect();
                    self.line(&ring, 0.3, &paint(230, 20, 20, 255));
                }
            }
        }
        // Walk graph edges over roads are crosswalks; show jaywalkers' lines faintly.
        for w in &world.walkers {
            if let laco_sim::actors::walker::WalkMode::Crossing { from, to, .. } = w.mode {
                self.line(&[from, to], 0.1, &paint(230, 0, 200, 120));
            }
        }
    }
}

/// Draws one frame. `frames[i]` is connected vehicle i's sensor frame, if it has one.
pub fn frame(world: &World, frames: &[Option<SensorFrame>], view: View) -> Option<Pixmap> {
    let size = view.size();
    let mut cv = Canvas { pix: Pixmap::new(size, size)?, view };
    cv.pix.fill(Color::from_rgba8(118, 150, 100, 255));
    cv.ground(&world.map);
    cv.markings(&world.map);
    cv.statics(world);
    cv.junction_controls(world);
    cv.coverage(world, frames);
    cv.actors(world);
    cv.hazards(world);
    Some(cv.pix)
}

/// Writes a frame as PNG.
pub fn save(pix: &Pixmap, path: &std::path::Path) -> Result<(), laco_sim::error::FileError> {
    pix.save_png(path).map_err(|e| laco_sim::error::FileError::new(path, e.to_string()))
}

/// Draws V2V deliveries over a frame drawn with `view`: a line from each sender to each
/// receiver in the sender's colour, with a dot at the receiving end.
pub fn draw_links(pix: Pixmap, view: View, links: &[(Vec2, Vec2, (u8, u8, u8))]) -> Pixmap {
    let mut cv = Canvas { pix, view };
    for &(from, to, (r, g, b)) in links {
        cv.line(&[from, to], 0.5, &paint(r, g, b, 220));
        cv.disc(to, 1.0, &paint(r, g, b, 255));
    }
    cv.pix
}
