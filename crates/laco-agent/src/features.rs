//! The driving model's input features, computed from a vehicle's observation.
//!
//! # The spatial frame: the shared world frame
//! Every position and direction a token carries is expressed in the **world (map) frame**
//! that all vehicles share through GNSS/IMU, never relative to the vehicle that observed
//! it. A pedestrian seen by two vehicles from two sides therefore produces (nearly) the
//! same token features, and so the same layer-0 keys and values: a token or shallow K/V
//! received from another vehicle means to the receiver what it meant to the sender
//! (`tests::two_viewpoints_give_the_same_object_features`). The ego's own pose enters
//! once, in the state token, and the route ahead is given as world-frame route tokens, so
//! "is this object on my path" is a comparison of two world positions (which the
//! Fourier features below make a dot product), not a change of frame.
//!
//! Positions are encoded as raw coordinates / 200 m plus Fourier features
//! `cos, sin(2π x / λ), cos, sin(2π y / λ)` for λ = 4 … 512 m ([`WAVELENGTHS_M`]).
//!
//! # Observation tokens ([`Layout::obs_dim`] floats, one per [`RAYS_PER_TOKEN`] adjacent rays)
//! | floats | feature |
//! |---|---|
//! | 0..34 | nearest hit point of the patch (or the centre ray's end when nothing is hit): raw (2) + Fourier (32) |
//! | 34..66 | Fourier of that point moved on by its velocity for 1.5 s |
//! | 66..71 | class of the nearest hit, one-hot: none, static, vehicle, pedestrian, cyclist |
//! | 71..73 | its velocity, world frame, / 10 m/s |
//! | 73 | share of the patch's rays that hit something |
//! | 74..130 | per ray: class one-hot (5), hit point − nearest hit point, world axes, / 10 m (2) |
//! | 130..144 | 0 (the object tokens' own features) |
//!
//! # Object tokens (also `obs_dim` floats, [`Layout::object_tokens`] of them, after the patches)
//! The road users the ego's own sensor detected (hit by at least one ray, with what can be
//! observed of them: position, velocity, class, heading, size, hazard lights; no intent),
//! nearest first, as a VLM's detection queries would summarise them; padded with empty
//! tokens when fewer are seen. The patches say where something is; these say what it is,
//! in the same world frame, so a receiver reads a collaborator's object token as its own.
//! | floats | feature |
//! |---|---|
//! | 0..34 | position: raw (2) + Fourier (32) (all 0 for an empty token) |
//! | 34..66 | Fourier of the position moved on by the velocity for 1.5 s |
//! | 66..71 | class one-hot as for patches (none for an empty token) |
//! | 71..73 | velocity, world frame, / 10 m/s |
//! | 73 | 0 (the patches' hit share) |
//! | 74..130 | 0 (the patches' per-ray features) |
//! | 130 | 1: an object token |
//! | 131 | speed / 10 m/s |
//! | 132 | hazard lights on |
//! | 133..135 | heading, world frame: cos, sin |
//! | 135..137 | length, width / 5 m |
//! | `laco-world-v3` only: 137 | distance from the ego / 50 m |
//! | `laco-world-v3` only: 138..144 | its rank, one-hot (0 nearest; set on empty tokens too) |
//! | `laco-world-v5` and `-v6` only: 137 | pedestrians and cyclists: distance from the nearest carriageway / 5 m, at most 1 (0 for vehicles and empty tokens) |
//! | `laco-world-v5` and `-v6` only: 138 | pedestrians and cyclists: 1 when on a carriageway |
//! | v7–v11: 137, 138 | the kerb fields of v5 |
//! | `laco-world-v12`: 137, 138 | 0 |
//! | `laco-world-v12`: 139..145 | slot 0–5 in a description, one-hot, set only where the model describes; 143 and 144 also hold the kerb fields of v5 (see v12 below) |
//! | `laco-world-v13`: 137, 138 | the kerb fields of v5, as in v7–v11 |
//! | `laco-world-v13`: 139..145 | slot 0–5 in a description, as in v12, shared with nothing |
//!
//! # Layouts
//! A model records the layout it was trained on (`features` in its config) and is fed that
//! one ([`Layout::of`]):
//! * `laco-world-v3`: 6 object tokens, each with its distance from the observer and its
//!   rank; 144 floats per observation token (the ego-only model's,
//!   `crates/laco-model/weights/ego-only/`).
//! * `laco-world-v4`: 12 object tokens, world frame only (no field measured from the
//!   observer: a collaborator's object token means exactly what the receiver's own would);
//!   137 floats. Twelve because after the late-fusion merge the receiver's list holds 9
//!   road users at the median and 12 at the 90th percentile, and the six nearest leave the
//!   hidden hazard out at a third of the moments where only a collaborator sees it
//!   (`laco bench collab`'s `hazard_in_merged_tokens`).
//! * `laco-world-v5`: v4 and, per pedestrian or cyclist, where it stands against the
//!   carriageway (from the map, the same from any viewpoint); 139 floats. The experts
//!   slow down for a walker standing at the kerb ahead, and where only a collaborator sees
//!   that walker this is what collaboration changes (`laco bench collab`); from world
//!   positions alone the v4 models do not learn it (they pass a walker at the kerb at full
//!   speed on the quick suite's r03, given the collaborator's detections or not). A v4
//!   model is widened to v5 by fine-tuning it with `--features laco-world-v5`.
//! * `laco-world-v6`: v5 and, in the state token, the lead (below): the v4 and v5 models
//!   lose most of their driving score to rear-end collisions, and on the quick suite's
//!   r25 and r28 they drive on at 8 m/s behind a vehicle whose rear is 7 m ahead, where
//!   the expert follows it. A v4 or v5 model is widened to v6 likewise.
//! * `laco-world-v7`: v6 and, in the state token, where the expert's stop points would be
//!   (the front 0.8 m short of the light's or stop sign's line, the standstill distance
//!   behind the lead), on the motion head's own scale ([`root_distance`]: √(d / 40 m)).
//!   The head predicts a stop as √(stop_m / 40 m), whose slope grows without bound at the
//!   stop point, and v6 gives only the line's distance from the ego's centre, linear
//!   (/ 50 m): the v6 model stops 2.7 m long on average at traffic lights where the expert
//!   stands at the line (traces of five generated routes), about the 3.1 m from the centre
//!   to the front's stop point, so it creeps over red lights. A v4–v6 model is widened to
//!   v7 likewise.
//! * `laco-world-v8`: v7, but a line's field reads "none" (1) where the line does not bind:
//!   a green light, a yellow one the ego can no longer stop for (the expert's rule,
//!   `expert::yellow_stops`), a stop sign it has served. A v7 field says "the line is 0 m
//!   ahead" at a red light and at one that turned green, at a stop sign to serve and at
//!   one served, where the expert drives on; only the light's one-hot or the "stood ≥ 1 s"
//!   float tells them apart. A v4–v6 model is widened to v8 likewise (a v7 model is not:
//!   the same widths mean something else).
//! * `laco-world-v9`: v8, with the sensor expert's lead ([`tracked_lead`]): among what the
//!   ego remembers of its detections, obstacles included, in a corridor along the route's
//!   centre line prolonged to 50 m. The v6–v8 lead takes this tick's road users only, in a
//!   corridor from the ego's centre through 40 m of waypoints; where the sensor expert
//!   stops behind a leader within 6 m, the v6–v8 lead's stop point lies within 2 m of the
//!   expert's at 84.8 % of the ticks (394 of 3143 with no lead), v9's at 99.5 % (14)
//!   (`examples/trace --suite generated:20:77 --seed 11 --route all --summary`, the
//!   built-in model driving). A v4 or v5 model is widened to v9 likewise (v6–v8 models
//!   are not: their lead means something else).
//! * `laco-world-v10`: v9 and, in the state token, the sensor expert's speed cap for
//!   passing a walker standing at the kerb ahead ([`kerb_walker`]). From the walkers'
//!   world positions and kerb fields the models trained on v5–v9 do not learn that
//!   caution: where the sensor expert slows for a kerb walker, their desired speed is
//!   2.5–3.6 m/s above the expert's (`examples/trace … --summary`, rows "kerb" and
//!   "(cautious)"), and given the collaborator's detections they still brake at only
//!   15–18 % of the moments where the expert given them brakes (`laco bench collab`).
//!   The field is computed from what the ego knows, a collaborator's merged detections
//!   included, so late fusion gives it; a LACO receiver has to take it from the payload.
//!   A v4, v5 or v9 model is widened to v10 likewise.
//! * `laco-world-v11`: v10, with object tokens for the road users the ego knows, as the
//!   sensor expert perceives them: what it remembers of its detections (2 s, 30 s for one
//!   standing still, moved on at its last velocity) and this tick's, a collaborator's
//!   merged in ([`known_objects`]). Where the sensor expert given the collaborators'
//!   detections slows for caution and the one alone does not, the walker is in the
//!   collaborators' detections of the previous tick at none of 429 ticks: the
//!   collaborator saw it earlier and the expert remembers it. A LACO payload is cut from
//!   the sender's frame, so only a sender whose tokens hold what it remembers can tell of
//!   that walker: the nearest collaborator's v10 tokens hold it at none of the 429, its
//!   v11 tokens at 365 (`laco bench collab --suite full --seeds 7,8`, the line "ticks
//!   where only the collaborators' detections make the sensor expert cautious"). Same
//!   widths as v10, other meaning: no layout extends to v11.
//! * `laco-world-v12`: v11, and six floats at the end of every observation token: an
//!   object token's slot in a description (one-hot, the k-th road user a description
//!   mentions), set only in a frame the model describes from ([`describe_marks`]), 0 in
//!   every frame it drives from and so in every payload. Without them a v4–v11 model has
//!   no field that tells its k-th object token from the others (v3's rank one-hot is
//!   measured from the observer, so they dropped it), and no such model learnt to describe:
//!   validation describe loss 0.47–0.51 in every run, against 0.19 for the v3 model; the
//!   v11 candidate names pedestrians at 66 % recall with 60 % of its class words right
//!   (`laco model describe --suite quick --seed 7`). A v11 model is widened to v12.
//!   **As built, v12's kerb fields are not where v11 had them:** they are written at the
//!   token's last two floats, which are also description slots 5 and 6, and v11's two
//!   kerb floats (137, 138) stay 0. A widened v11 model so lost its kerb input and its
//!   v12 training relearnt it in the new floats; describing the fifth and sixth objects
//!   sets their tokens' kerb fields to 1. Every v12 model, the shipped one included, is
//!   trained on this, so it is v12's definition ([`Layout::obs_field_groups`] tells it;
//!   [`Layout::describe_only_floats`] are the slots no driving frame writes); v13 keeps
//!   them apart.
//! * `laco-world-v13`: v12 as it was meant: the kerb fields where v7–v11 have them, the
//!   six description slots after them and shared with nothing, so describing never
//!   changes a driving field and `laco train --train-only describe` may train all six. A
//!   v11 model is widened to v13 (its kerb input kept); v12 and v13 have the same widths
//!   and other meanings, so neither extends the other.
//!
//! Floats 0..74 mean the same in both kinds of token (what is at a point: its position,
//! motion and class), so a patch whose nearest hit is a road user resembles that road
//! user's object token; what only one kind has lies in slots the other leaves at 0
//! (patches: 74..130, objects: 130..144), so that the model's linear input projection can
//! tell an object from "a patch whose second ray hit a vehicle".
//!
//! # State token ([`Layout::state_dim`] floats)
//! ego position raw + Fourier (34), cos/sin yaw (2), speed / 10, steer, traffic light seen
//! (now or within 1.5 s) one-hot none/red/yellow/green (4) and its stop line / 50 m,
//! stop sign ahead, its line / 40 m, "stood at it ≥ 1 s", time stood still / 3 s,
//! navigation command one-hot (4), route left / 100 m; `laco-world-v6` only: the lead
//! ([`lead`], the nearest road user in the ego's corridor ahead): seen, gap / 50 m (1 when
//! none), speed along the route / 10 m/s (3) (`laco-world-v9`: the sensor expert's lead,
//! [`tracked_lead`]); `laco-world-v7` also: the expert's stop
//! point at the traffic light's line, at the stop sign's line and behind the lead as
//! [`root_distance`] (1 when there is none; `laco-world-v8`: also when it does not bind) (3);
//! `laco-world-v10` also: a walker at the kerb ahead ([`kerb_walker`]) seen, and the
//! expert's speed cap for passing it / 10 m/s, at most 1 (1 when none) (2). These are
//! measured from the ego, which is why they sit in the state token:
//! it is never part of a payload.
//!
//! # Route tokens ([`ROUTE_DIM`], one per waypoint, 4 m apart)
//! position raw + Fourier (34), direction of the route there, world frame (2), distance
//! along the route / 40 m.

use laco_model::vla::Frame;
use laco_sim::actors::ObjectState;
use laco_sim::geom::{Vec2, dir};
use laco_sim::map::LightState;
use laco_sim::observation::{Command, Observation, WAYPOINT_SPACING_M};
use laco_sim::sensors::{HitClass, RigSpec};

pub const RAYS_PER_TOKEN: usize = 8;
pub const WAVELENGTHS_M: [f64; 8] = [4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0];
const FOURIER: usize = 4 * WAVELENGTHS_M.len();
const POS: usize = 2 + FOURIER;
/// Floats of a patch's own features; an observation token has the object tokens' own ones
/// after them.
const PATCH_DIM: usize = POS + FOURIER + 5 + 2 + 1 + RAYS_PER_TOKEN * 7;
/// Floats only object tokens use, in every layout: object flag, speed, hazard lights,
/// heading (2), size (2).
const OBJECT_OWN: usize = 7;
/// Floats of [`Layout::kerb_fields`]: distance from the carriageway, on it.
const KERB_FIELDS: usize = 2;
/// Beyond this distance from the carriageway a walker's kerb field reads 1.
const KERB_SCALE_M: f64 = 5.0;
/// The description slots of `laco-world-v12` and `-v13`: one per object a description
/// mentions (`text::MAX_OBJECTS` is this).
pub const DESCRIBE_SLOTS: usize = 6;
/// Floats of [`Layout::lead_fields`]: a lead is seen, its gap, its speed.
const LEAD_FIELDS: usize = 3;
/// Floats of [`Layout::root_fields`]: the light's line, the stop sign's line, the lead's gap.
const ROOT_FIELDS: usize = 3;
/// Floats of [`Layout::kerb_cap`]: a walker at the kerb ahead is seen, the speed to pass it.
const KERB_CAP_FIELDS: usize = 2;
/// The kerb cap's speed field reads cap / this, at most 1 (1: none).
const KERB_CAP_SCALE_MPS: f64 = 10.0;
/// How far ahead along the route [`lead`] looks, m.
pub const LEAD_RANGE_M: f64 = 50.0;
/// Floats of the state token without the lead fields.
const STATE_DIM: usize = POS + 2 + 2 + 5 + 4 + 4 + 1;
pub const ROUTE_DIM: usize = POS + 2 + 1;

/// A feature layout: how many object tokens a frame has and what they carry (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Recorded in a model's config as `features`.
    pub name: &'static str,
    /// Object tokens per frame (the nearest detected road users).
    pub object_tokens: usize,
    /// Whether an object token also carries its distance from the observer and its rank.
    pub observer_fields: bool,
    /// Whether an object token also carries where a pedestrian or cyclist stands against the
    /// carriageway ([`ObjectState::kerb_m`]), after every other field.
    pub kerb_fields: bool,
    /// Whether the state token also carries the lead: the nearest detected road user in
    /// the ego's corridor along its route ([`lead`]), after every other field.
    pub lead_fields: bool,
    /// Whether the state token also carries the distances to the light's line, the stop
    /// sign's line and the lead as [`root_distance`], after every other field.
    pub root_fields: bool,
    /// Whether a line's root field reads "none" where the line does not bind the ego: a
    /// green light, a yellow one it can no longer stop for, a stop sign it has served
    /// ([`EgoMemory::stop_served`]).
    pub root_binding: bool,
    /// Whether the lead is the sensor expert's: found among what the ego remembers of its
    /// detections, obstacles included, in a corridor along the route's centre line
    /// ([`tracked_lead`]); else among this tick's road users in a corridor from the ego's
    /// centre ([`lead`]).
    pub lead_tracked: bool,
    /// Whether the state token also carries the sensor expert's speed cap for passing a
    /// walker standing at the kerb ahead ([`kerb_walker`]), after every other field.
    pub kerb_cap: bool,
    /// Whether the object tokens list the road users the ego knows, as the sensor expert
    /// perceives them: what it remembers of its detections (2 s, 30 s for one standing
    /// still, moved on at its last velocity) and this tick's ([`known_objects`]); else this
    /// tick's detections only.
    pub remembered_objects: bool,
    /// Whether observation tokens end in the description slots ([`describe_marks`]).
    pub describe_slots: bool,
    /// Whether the kerb fields sit in the token's last two floats, shared with description
    /// slots 5 and 6: `laco-world-v12` as built (module docs). Elsewhere they follow the
    /// object's own (and observer) fields.
    pub kerb_in_slots: bool,
}

impl Layout {
    pub const V3: Layout = Layout { name: "laco-world-v3", object_tokens: 6, observer_fields: true, kerb_fields: false, lead_fields: false, root_fields: false, root_binding: false, lead_tracked: false, kerb_cap: false, remembered_objects: false, describe_slots: false, kerb_in_slots: false };
    pub const V4: Layout = Layout { name: "laco-world-v4", object_tokens: 12, observer_fields: false, kerb_fields: false, lead_fields: false, root_fields: false, root_binding: false, lead_tracked: false, kerb_cap: false, remembered_objects: false, describe_slots: false, kerb_in_slots: false };
    pub const V5: Layout = Layout { kerb_fields: true, name: "laco-world-v5", ..Layout::V4 };
    pub const V6: Layout = Layout { lead_fields: true, name: "laco-world-v6", ..Layout::V5 };
    pub const V7: Layout = Layout { root_fields: true, name: "laco-world-v7", ..Layout::V6 };
    pub const V8: Layout = Layout { root_binding: true, name: "laco-world-v8", ..Layout::V7 };
    pub const V9: Layout = Layout { lead_tracked: true, name: "laco-world-v9", ..Layout::V8 };
    pub const V10: Layout = Layout { kerb_cap: true, name: "laco-world-v10", ..Layout::V9 };
    pub const V11: Layout = Layout { remembered_objects: true, name: "laco-world-v11", ..Layout::V10 };
    pub const V12: Layout = Layout { describe_slots: true, kerb_in_slots: true, name: "laco-world-v12", ..Layout::V11 };
    pub const V13: Layout = Layout { kerb_in_slots: false, name: "laco-world-v13", ..Layout::V12 };
    pub const ALL: [Layout; 11] = [Layout::V3, Layout::V4, Layout::V5, Layout::V6, Layout::V7, Layout::V8, Layout::V9, Layout::V10, Layout::V11, Layout::V12, Layout::V13];
    /// The layout `laco train` gives a new model.
    pub const TRAIN: Layout = Layout::V4;

    /// The layout called `name`.
    pub fn named(name: &str) -> Option<Layout> {
        Layout::ALL.into_iter().find(|l| l.name == name)
    }

    /// The layout `vla` was trained on. A model whose `features` names no layout this build
    /// knows is refused at load ([`crate::drive::check_model`]); for one that was not
    /// checked, the layout of its observation width, else [`Layout::TRAIN`] (its frames are
    /// then refused with the widths that differ).
    pub fn of(vla: &laco_model::vla::Vla) -> Layout {
        let c = vla.config();
        Layout::named(&c.features).or_else(|| Layout::ALL.into_iter().find(|l| l.obs_dim() == c.obs_dim)).unwrap_or(Layout::TRAIN)
    }

    /// Floats per observation token.
    pub const fn obs_dim(self) -> usize {
        let observer = if self.observer_fields { 1 + self.object_tokens } else { 0 };
        let kerb = if self.kerb_fields { KERB_FIELDS } else { 0 };
        let slots = if self.describe_slots { DESCRIBE_SLOTS } else { 0 };
        PATCH_DIM + OBJECT_OWN + observer + kerb + slots
    }

    /// Where an observation token's two kerb fields start (`None` without them).
    pub const fn kerb_at(self) -> Option<usize> {
        if !self.kerb_fields {
            return None;
        }
        if self.kerb_in_slots {
            return Some(self.obs_dim() - KERB_FIELDS);
        }
        let observer = if self.observer_fields { 1 + self.object_tokens } else { 0 };
        Some(PATCH_DIM + OBJECT_OWN + observer)
    }

    /// Floats of the state token.
    pub const fn state_dim(self) -> usize {
        STATE_DIM + if self.lead_fields { LEAD_FIELDS } else { 0 } + if self.root_fields { ROOT_FIELDS } else { 0 } + if self.kerb_cap { KERB_CAP_FIELDS } else { 0 }
    }

    /// Whether `self` is `base` with fields appended to its observation or state tokens
    /// (and nothing else changed): a model trained on `base` reads `self` unchanged once its
    /// input weights for the new fields are 0 ([`laco_model::vla::Vla::widen`]).
    pub fn extends(self, base: Layout) -> bool {
        // The kerb, lead, root, kerb-cap fields and the description slots are the ones a
        // layout appends, each after the ones before it in this list in its token (no
        // layout has root fields without lead fields).
        let same_tokens = self.object_tokens == base.object_tokens && self.observer_fields == base.observer_fields && self.remembered_objects == base.remembered_objects;
        // Root fields that read differently are not an extension, whatever the widths.
        let same_roots = !base.root_fields || self.root_binding == base.root_binding;
        // Nor is a lead found another way.
        let same_lead = !base.lead_fields || self.lead_tracked == base.lead_tracked;
        let flags = |l: Layout| [l.kerb_fields, l.lead_fields, l.root_fields, l.kerb_cap, l.describe_slots];
        let (mine, theirs) = (flags(self), flags(base));
        let keeps = mine.iter().zip(&theirs).all(|(m, t)| *m || !*t);
        let adds = mine.iter().zip(&theirs).any(|(m, t)| *m && !*t);
        same_tokens && same_roots && same_lead && keeps && adds
    }

    /// What each float of the state token holds, in order (the module docs): one name per
    /// float, the position's 34 all "position".
    pub fn state_fields(self) -> Vec<&'static str> {
        let mut v = vec!["position"; POS];
        v.extend([
            "yaw cos",
            "yaw sin",
            "speed",
            "steer",
            "light: none",
            "light: red",
            "light: yellow",
            "light: green",
            "light: its line",
            "stop sign: seen",
            "stop sign: its line",
            "stop sign: served",
            "stood still",
            "command: follow",
            "command: left",
            "command: straight",
            "command: right",
            "route left",
        ]);
        if self.lead_fields {
            v.extend(["lead: seen", "lead: gap", "lead: speed"]);
        }
        if self.root_fields {
            v.extend(["stop point: light's line", "stop point: stop sign's line", "stop point: behind the lead"]);
        }
        if self.kerb_cap {
            v.extend(["kerb walker: seen", "kerb walker: speed to pass it"]);
        }
        debug_assert_eq!(v.len(), self.state_dim());
        v
    }

    /// The observation token's floats in groups (the module docs), in order.
    pub fn obs_field_groups(self) -> Vec<(&'static str, std::ops::Range<usize>)> {
        let shared = PATCH_DIM - RAYS_PER_TOKEN * 7;
        let mut v = vec![("what is at a point (both kinds)", 0..shared), ("patch: its rays", shared..PATCH_DIM), ("object: its own fields", PATCH_DIM..PATCH_DIM + OBJECT_OWN)];
        let mut at = PATCH_DIM + OBJECT_OWN;
        if self.observer_fields {
            v.push(("object: distance and rank from the observer", at..at + 1 + self.object_tokens));
            at += 1 + self.object_tokens;
        }
        if self.kerb_fields && !self.kerb_in_slots {
            v.push(("object: kerb distance", at..at + 1));
            v.push(("object: on the carriageway", at + 1..at + KERB_FIELDS));
        }
        if self.kerb_fields {
            at += KERB_FIELDS;
        }
        if self.describe_slots {
            if self.kerb_in_slots {
                // v12 as built (module docs): the kerb fields moved to the last two floats,
                // which the fifth and sixth description slots share.
                v.push(("object: unused (0; v11's kerb fields)", at - KERB_FIELDS..at));
                v.push(("object: its slot in a description, 1-4", at..at + DESCRIBE_SLOTS - KERB_FIELDS));
                v.push(("object: kerb distance; description slot 5", at + DESCRIBE_SLOTS - KERB_FIELDS..at + DESCRIBE_SLOTS - 1));
                v.push(("object: on the carriageway; description slot 6", at + DESCRIBE_SLOTS - 1..at + DESCRIBE_SLOTS));
            } else {
                v.push(("object: its slot in a description", at..at + DESCRIBE_SLOTS));
            }
            at += DESCRIBE_SLOTS;
        }
        debug_assert_eq!(at, self.obs_dim());
        v
    }

    /// The floats of an observation token that only a frame the model describes from sets:
    /// the description slots that no driving field shares (v12: slots 1-4, its kerb fields
    /// sharing 5 and 6, see the module docs; v13: all six). Empty without description slots.
    pub fn describe_only_floats(self) -> std::ops::Range<usize> {
        if !self.describe_slots {
            return 0..0;
        }
        let d = self.obs_dim();
        let shared = if self.kerb_in_slots { KERB_FIELDS } else { 0 };
        d - DESCRIBE_SLOTS..d - shared
    }

    /// The lead this layout's state token carries (`None` in a layout without one).
    pub fn lead(self, obs: &Observation, mem: &EgoMemory) -> Option<Lead> {
        match (self.lead_fields || self.root_fields, self.lead_tracked) {
            (false, _) => None,
            (true, false) => lead(obs),
            (true, true) => tracked_lead(obs, mem),
        }
    }

    /// Every road user the ego's object tokens and its descriptions are drawn from, nearest
    /// first: those of `obs`, or with [`Layout::remembered_objects`] those the ego knows
    /// (`mem` and `obs`).
    pub fn users(self, obs: &Observation, mem: &EgoMemory) -> Vec<ObjectState> {
        if self.remembered_objects {
            let ego = obs.pose.pos();
            let mut known: Vec<ObjectState> = known_objects(obs, mem).into_iter().filter(|o| o.class != laco_sim::actors::ActorClass::Static).collect();
            known.sort_by(|a, b| (a.pos() - ego).norm().total_cmp(&(b.pos() - ego).norm()));
            known
        } else {
            road_users(obs).into_iter().copied().collect()
        }
    }

    /// The road users that get an object token, nearest first: the first of [`Layout::users`].
    pub fn object_users(self, obs: &Observation, mem: &EgoMemory) -> Vec<ObjectState> {
        let mut v = self.users(obs, mem);
        v.truncate(self.object_tokens);
        v
    }

    /// Whether `id` is among the road users that get an object token ([`Layout::object_users`]).
    pub fn in_object_tokens(self, obs: &Observation, mem: &EgoMemory, id: laco_sim::actors::ActorRef) -> bool {
        self.object_users(obs, mem).iter().any(|o| o.id == id)
    }
}

impl serde::Serialize for Layout {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name)
    }
}

impl<'de> serde::Deserialize<'de> for Layout {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Layout, D::Error> {
        let name = String::deserialize(d)?;
        Layout::named(&name).ok_or_else(|| {
            let known: Vec<&str> = Layout::ALL.iter().map(|l| l.name).collect();
            serde::de::Error::custom(format!("unknown feature layout `{name}` (this build knows {})", known.join(", ")))
        })
    }
}

/// A distance ahead on the motion head's stop scale: √(d / 40 m), 0 at or past the
/// point, at most 1 (laco-model's `Motion::targets` regresses a stop as √(stop_m / 40 m)).
pub fn root_distance(d: f64) -> f32 {
    (d.max(0.0) / laco_model::vla::STOP_HORIZON_M as f64).sqrt().min(1.0) as f32
}

/// Raw / 200 m and Fourier features of a world point.
fn push_pos(out: &mut Vec<f32>, p: Vec2) {
    out.push((p.x / 200.0) as f32);
    out.push((p.y / 200.0) as f32);
    push_fourier(out, p);
}

fn push_fourier(out: &mut Vec<f32>, p: Vec2) {
    for l in WAVELENGTHS_M {
        let w = std::f64::consts::TAU / l;
        out.push((w * p.x).cos() as f32);
        out.push((w * p.x).sin() as f32);
        out.push((w * p.y).cos() as f32);
        out.push((w * p.y).sin() as f32);
    }
}

fn class_slot(c: HitClass) -> usize {
    match c {
        HitClass::None => 0,
        HitClass::Static => 1,
        HitClass::Vehicle => 2,
        HitClass::Pedestrian => 3,
        HitClass::Cyclist => 4,
    }
}

/// What a vehicle remembers of its own recent driving (kept by its driver across ticks).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EgoMemory {
    /// Since when the ego has stood still.
    still_since: Option<f64>,
    /// The stop-sign line (route arc length) the ego has stood at for a second.
    served_stop: Option<f64>,
    /// The last traffic light seen: state, when, stop line's route arc length.
    light: Option<(LightState, f64, f64)>,
    /// The detected objects, remembered as the sensor expert remembers them (for
    /// [`tracked_lead`]).
    objects: laco_sim::expert::ObjectMemory,
}

/// Speed below which the ego counts as standing.
const STILL_MPS: f64 = 0.3;

impl EgoMemory {
    /// Takes this tick's observation into account (call once per tick, before [`frame`]).
    pub fn update(&mut self, obs: &Observation) {
        let t = obs.time_s;
        if obs.speed < STILL_MPS {
            self.still_since.get_or_insert(t);
        } else {
            self.still_since = None;
        }
        if let Some(d) = obs.stop_sign_m {
            let line = obs.route_s + d;
            if self.served_stop.is_some_and(|s| (s - line).abs() > 1.0) {
                self.served_stop = None;
            }
            if d < 4.0 && self.stood_for(t) >= 1.0 {
                self.served_stop = Some(line);
            }
        } else {
            self.served_stop = None;
        }
        if let Some(l) = obs.sensor.light {
            self.light = Some((l.state, t, obs.route_s + l.distance_m));
        }
        let p = laco_sim::expert::ExpertParams::default();
        let me = laco_sim::actors::ActorRef::Cav(obs.vehicle);
        self.objects.observe(obs.sensor.detections.iter().copied(), me, obs.pose.pos(), t, p.memory_s, p.still_memory_s);
    }

    /// How long the ego has stood still, s.
    pub fn stood_for(&self, t: f64) -> f64 {
        self.still_since.map_or(0.0, |t0| t - t0)
    }

    /// The light seen now or within 1.5 s, with the distance to its line.
    pub fn light(&self, obs: &Observation) -> Option<(LightState, f64)> {
        self.light.filter(|&(_, at, _)| obs.time_s - at < 1.5).map(|(s, _, line)| (s, line - obs.route_s))
    }

    /// Whether the stop sign ahead has been served (stood at for a second).
    pub fn stop_served(&self, obs: &Observation) -> bool {
        match (self.served_stop, obs.stop_sign_m) {
            (Some(line), Some(d)) => (line - (obs.route_s + d)).abs() <= 1.0,
            _ => false,
        }
    }
}

/// The road users (vehicles, pedestrians, cyclists) the ego's sensor detected, nearest first.
pub fn road_users(obs: &Observation) -> Vec<&ObjectState> {
    let ego = obs.pose.pos();
    let mut v: Vec<&ObjectState> = obs.sensor.detections.iter().filter(|o| o.class != laco_sim::actors::ActorClass::Static).collect();
    v.sort_by(|a, b| (a.pos() - ego).norm().total_cmp(&(b.pos() - ego).norm()));
    v
}

/// One object token (see the module docs); `None`: an empty one.
fn push_object(out: &mut Vec<f32>, layout: Layout, rank: usize, o: Option<&ObjectState>, ego: Vec2) {
    let before = out.len();
    match o {
        Some(o) => {
            let (p, v) = (o.pos(), o.vel());
            push_pos(out, p);
            push_fourier(out, p + v * 1.5);
            let mut one_hot = [0.0f32; 5];
            one_hot[class_slot(o.class.into())] = 1.0;
            out.extend_from_slice(&one_hot);
            out.extend_from_slice(&[(v.x / 10.0) as f32, (v.y / 10.0) as f32, 0.0]);
            out.resize(before + PATCH_DIM, 0.0);
            out.push(1.0);
            out.push((o.speed() / 10.0) as f32);
            out.push(if o.hazard_lights { 1.0 } else { 0.0 });
            out.extend_from_slice(&[o.pose.yaw.cos() as f32, o.pose.yaw.sin() as f32]);
            out.extend_from_slice(&[(o.size[0] / 5.0) as f32, (o.size[1] / 5.0) as f32]);
            if layout.observer_fields {
                out.push(((p - ego).norm() / 50.0) as f32);
            }
        }
        None => {
            out.resize(before + POS + FOURIER, 0.0);
            out.push(1.0); // class none
            out.resize(before + PATCH_DIM, 0.0);
            out.push(1.0);
        }
    }
    if layout.observer_fields {
        out.resize(before + PATCH_DIM + OBJECT_OWN + 1, 0.0);
        out.extend((0..layout.object_tokens).map(|k| if k == rank { 1.0 } else { 0.0 }));
    }
    if let Some(at) = layout.kerb_at() {
        // After the object's own fields; in v12 the token's last two floats, shared with
        // description slots 5 and 6 (module docs).
        out.resize(before + at, 0.0);
        let kerb = o.and_then(|o| o.kerb_m);
        out.push(kerb.map_or(0.0, |d| (d / KERB_SCALE_M).min(1.0) as f32));
        out.push(if kerb == Some(0.0) { 1.0 } else { 0.0 });
    }
    out.resize(before + layout.obs_dim(), 0.0);
}

/// The nearest road user ahead in the ego's corridor (see [`lead`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lead {
    /// From the ego's front to the near end of it, along the route, m (negative: overlapping).
    pub gap_m: f64,
    /// Its speed along the route there, m/s (0 when it moves against it).
    pub speed_mps: f64,
    /// The standstill distance the expert keeps behind it (laco-sim's
    /// `expert::standstill_behind`).
    pub standstill_m: f64,
}

/// The nearest detected road user whose centre lies within the ego's corridor (its half
/// width, half the road user's smaller extent and the expert's corridor margin) along the
/// route's waypoints, up to [`LEAD_RANGE_M`] ahead: what an ACC radar with the route
/// reports, measured from the ego and so only in the ego's own state token.
///
/// (The projection clamps to the polyline's segments and takes the direction of the
/// segment it lands on; `geom::Path::project` extrapolates past the ends and takes the
/// next segment's heading at a vertex, which would change the v6 models' inputs.)
pub fn lead(obs: &Observation) -> Option<Lead> {
    let car = laco_sim::actors::VehicleParams::CAR;
    let margin = laco_sim::expert::ExpertParams::default().corridor_margin;
    let mut path = vec![Vec2::zeros()];
    path.extend(obs.waypoints.iter().map(|w| Vec2::new(w[0], w[1])));
    let mut best: Option<Lead> = None;
    for o in road_users(obs) {
        let Some((s, lat, u)) = project(&path, 0.0, obs.pose.to_local(o.pos())) else { continue };
        let reach = 0.5 * o.size[0].max(o.size[1]);
        if s <= 0.0 || s > LEAD_RANGE_M || lat > 0.5 * car.width + 0.5 * o.size[0].min(o.size[1]) + margin {
            continue;
        }
        let along = obs.pose.dir_to_local(o.vel()).dot(&u).max(0.0);
        let gap = s - 0.5 * car.length - reach;
        if best.is_none_or(|b| gap < b.gap_m) {
            best = Some(Lead { gap_m: gap, speed_mps: along, standstill_m: laco_sim::expert::standstill_behind(o) });
        }
    }
    best
}

/// The nearest point of the polyline `path` (whose first point lies at arc length
/// `s_start`) to `p`: the arc length there, the lateral distance and the segment's
/// direction. The projection clamps to the segments and takes the direction of the segment
/// it lands on.
fn project(path: &[Vec2], s_start: f64, p: Vec2) -> Option<(f64, f64, Vec2)> {
    let mut s0 = s_start;
    let mut near: Option<(f64, f64, Vec2)> = None;
    for w in path.windows(2) {
        let d = w[1] - w[0];
        let len = d.norm();
        if len < 1e-9 {
            continue;
        }
        let u = d / len;
        let t = (p - w[0]).dot(&u).clamp(0.0, len);
        let lat = (p - (w[0] + u * t)).norm();
        if near.is_none_or(|(_, l, _)| lat < l) {
            near = Some((s0 + t, lat, u));
        }
        s0 += len;
    }
    near
}

/// The sensor expert's lead: the nearest object in its corridor along the route, as
/// laco-sim's `Expert::drive` finds the leader it follows when it is not overtaking.
/// The objects are those the ego remembers ([`EgoMemory`], kept as the expert keeps its
/// own: seen within 2 s, or 30 s for one standing still, moved on at its last velocity)
/// and any others in this tick's detections (a collaborator's merged in), obstacles
/// included. The corridor runs along the route's centre line, not from the ego's centre
/// (the route point at the ego's progress is the first waypoint less one spacing, and the
/// last segment is prolonged to [`LEAD_RANGE_M`]); an object is in it when its centre lies
/// within the ego's half width, half its own smaller extent and the corridor margin, from
/// half a car length behind the ego's centre (but not one whose far end is more than that
/// behind the ego's front) to [`LEAD_RANGE_M`] ahead.
pub fn tracked_lead(obs: &Observation, mem: &EgoMemory) -> Option<Lead> {
    let car = laco_sim::actors::VehicleParams::CAR;
    let margin = laco_sim::expert::ExpertParams::default().corridor_margin;
    let half_len = 0.5 * car.length;
    let path = centre_line(obs)?;
    let mut best: Option<Lead> = None;
    for o in &known_objects(obs, mem) {
        if (o.pos() - obs.pose.pos()).norm() > 60.0 {
            continue;
        }
        let Some((s, lat, u)) = project(&path, -3.0, obs.pose.to_local(o.pos())) else { continue };
        let reach = 0.5 * o.size[0].max(o.size[1]);
        let gap = s - half_len - reach;
        let inside = lat < 0.5 * car.width + 0.5 * o.size[0].min(o.size[1]) + margin && s > -half_len && s < LEAD_RANGE_M;
        if !inside || (s < -0.5 && gap < -half_len) {
            continue;
        }
        let along = obs.pose.dir_to_local(o.vel()).dot(&u).max(0.0);
        if best.is_none_or(|b| gap < b.gap_m) {
            best = Some(Lead { gap_m: gap, speed_mps: along, standstill_m: laco_sim::expert::standstill_behind(o) });
        }
    }
    best
}

/// The route's centre line in the ego's frame, as [`tracked_lead`] lays it: from arc
/// length -3 m (the route point at the ego's progress is the first waypoint less one
/// spacing) through the waypoints, the last segment prolonged to [`LEAD_RANGE_M`] + 5 m.
/// `None` without waypoints.
fn centre_line(obs: &Observation) -> Option<Vec<Vec2>> {
    let wps: Vec<Vec2> = obs.waypoints.iter().map(|w| Vec2::new(w[0], w[1])).collect();
    let (first, second) = (*wps.first()?, wps.get(1).copied());
    let unit = |a: Vec2, b: Vec2| {
        let d = b - a;
        (d.norm() > 1e-6).then(|| d / d.norm())
    };
    // The route's centre line from 3 m behind the ego's progress (arc length -3) onwards.
    let u0 = second.and_then(|b| unit(first, b)).or_else(|| unit(Vec2::zeros(), first)).unwrap_or(Vec2::new(1.0, 0.0));
    let start = first - u0 * WAYPOINT_SPACING_M;
    let mut path = vec![start - u0 * 3.0, start];
    path.extend(wps.iter().copied());
    let ends = wps.len() as f64 * WAYPOINT_SPACING_M;
    if let (Some(&last), Some(&before)) = (wps.last(), wps.len().checked_sub(2).and_then(|k| wps.get(k)))
        && let Some(u) = unit(before, last)
        && ends < LEAD_RANGE_M + 5.0
    {
        path.push(last + u * (LEAD_RANGE_M + 5.0 - ends));
    }
    Some(path)
}

/// What the ego knows of the objects around it: what it remembers ([`EgoMemory`]) and
/// any others in this tick's detections (a collaborator's merged in).
fn known_objects(obs: &Observation, mem: &EgoMemory) -> Vec<ObjectState> {
    let mut objects = mem.objects.objects(obs.time_s);
    let me = laco_sim::actors::ActorRef::Cav(obs.vehicle);
    let merged: Vec<ObjectState> = obs.sensor.detections.iter().filter(|o| o.id != me && !objects.iter().any(|m| m.id == o.id)).copied().collect();
    objects.extend(merged);
    objects
}

/// A walker standing at the kerb ahead, as the sensor expert slows down for it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KerbWalker {
    pub id: laco_sim::actors::ActorRef,
    /// From the ego's front to the walker, along the route, m.
    pub ahead_m: f64,
    /// The expert's speed cap for passing it (laco-sim's `expert::kerb_cap`), m/s.
    pub cap_mps: f64,
}

/// The walker standing at the kerb ahead that caps the sensor expert's speed most, among
/// what the ego knows ([`tracked_lead`]'s objects): a pedestrian or cyclist moving no
/// faster than `expert::KERB_STANDING_MPS`, off the carriageway but within the expert's
/// kerb band of it ([`ObjectState::kerb_m`]), whose position projects onto the route's
/// centre line ahead of the ego's progress, less than `expert::KERB_AHEAD_M` on and
/// within `expert::KERB_LATERAL_M` of it. The expert measures the band to the road its
/// route runs on there, this to the nearest carriageway: they differ only where two roads'
/// kerbs meet. Measured from the ego, so only in its own state token.
pub fn kerb_walker(obs: &Observation, mem: &EgoMemory) -> Option<KerbWalker> {
    use laco_sim::actors::ActorClass;
    use laco_sim::expert::{KERB_AHEAD_M, KERB_LATERAL_M, KERB_STANDING_MPS, kerb_cap};
    let p = laco_sim::expert::ExpertParams::default();
    let half_len = 0.5 * laco_sim::actors::VehicleParams::CAR.length;
    let path = centre_line(obs)?;
    let mut best: Option<KerbWalker> = None;
    for o in &known_objects(obs, mem) {
        let at_kerb = o.kerb_m.is_some_and(|k| k > 0.0 && k < p.kerb_band_m);
        if !matches!(o.class, ActorClass::Pedestrian | ActorClass::Cyclist) || o.speed() > KERB_STANDING_MPS || !at_kerb {
            continue;
        }
        let Some((s, lat, _)) = project(&path, -3.0, obs.pose.to_local(o.pos())) else { continue };
        if s <= 0.0 || s >= KERB_AHEAD_M || lat > KERB_LATERAL_M {
            continue;
        }
        let walker = KerbWalker { id: o.id, ahead_m: s - half_len, cap_mps: kerb_cap(s - half_len, &p) };
        if best.is_none_or(|b| walker.cap_mps < b.cap_mps) {
            best = Some(walker);
        }
    }
    best
}

/// The floats of `frame` (indices into [`Frame::obs`]) that a frame the model describes
/// from sets to 1, in a layout with description slots (else none): slot k of the k-th
/// object token, for the road users a description mentions (the first
/// [`DESCRIBE_SLOTS`] object tokens that hold one, in token order, as `text::mentioned`
/// lists them). Frames the model drives from, and so payloads, leave them at 0.
pub fn describe_marks(layout: Layout, frame: &Frame) -> Vec<u32> {
    if !layout.describe_slots || frame.n_obs < layout.object_tokens {
        return Vec::new();
    }
    let d = layout.obs_dim();
    let first = frame.n_obs - layout.object_tokens;
    // An empty object token's class is "none" (the first class slot after the positions).
    let holds_one = |t: usize| frame.obs.get(t * d + POS + FOURIER).is_some_and(|&none| none == 0.0);
    (first..frame.n_obs).filter(|&t| holds_one(t)).take(DESCRIBE_SLOTS).enumerate().map(|(k, t)| (t * d + d - DESCRIBE_SLOTS + k) as u32).collect()
}

/// `frame` with `marks` ([`describe_marks`]) set: the frame the model describes from.
pub fn describing(frame: &Frame, marks: &[u32]) -> Frame {
    let mut f = frame.clone();
    for &m in marks {
        if let Some(x) = f.obs.get_mut(m as usize) {
            *x = 1.0;
        }
    }
    f
}

/// The route waypoints of `obs` in the world frame.
pub fn route_world(obs: &Observation) -> Vec<Vec2> {
    obs.waypoints.iter().map(|w| obs.pose.to_world(Vec2::new(w[0], w[1]))).collect()
}

/// The model's input frame for `obs` (taken with `rig`) and the ego's memory, in `layout`:
/// the observation tokens (patches, then objects), the state, the route.
pub fn frame(layout: Layout, obs: &Observation, rig: &RigSpec, mem: &EgoMemory) -> Frame {
    let (obs_f, n_obs) = observation_tokens(layout, obs, rig, mem);
    let state = state_features(layout, obs, mem);
    let (route, n_route) = route_features(obs);
    Frame { obs: obs_f, n_obs, state, route, n_route }
}

/// The observation tokens, flattened (`layout.obs_dim()` floats each), and their count: one
/// patch token per `RAYS_PER_TOKEN` rays of each camera, then the object tokens.
fn observation_tokens(layout: Layout, obs: &Observation, rig: &RigSpec, mem: &EgoMemory) -> (Vec<f32>, usize) {
    let obs_dim = layout.obs_dim();
    let pose = obs.pose;
    let origin = pose.pos() + pose.forward() * rig.mount_forward_m;
    let rays = &obs.sensor.rays;
    let mut obs_f = Vec::with_capacity((rays.len().div_ceil(RAYS_PER_TOKEN) + layout.object_tokens) * obs_dim);
    let mut n_obs = 0;
    let mut start = 0;
    for cam in &rig.cameras {
        let cam_rays = &rays[start.min(rays.len())..(start + cam.rays).min(rays.len())];
        start += cam.rays;
        for patch in cam_rays.chunks(RAYS_PER_TOKEN) {
            let hit_point = |r: &laco_sim::sensors::RayHit| origin + dir(pose.yaw + r.bearing as f64) * r.range as f64;
            let world_vel = |r: &laco_sim::sensors::RayHit| pose.to_world(Vec2::new(r.velocity[0] as f64, r.velocity[1] as f64)) - pose.pos();
            let nearest = patch.iter().filter(|r| r.class != HitClass::None).min_by(|a, b| a.range.total_cmp(&b.range));
            let (p, vel, class) = match nearest {
                Some(r) => (hit_point(r), world_vel(r), r.class),
                None => (hit_point(&patch[patch.len() / 2]), Vec2::zeros(), HitClass::None),
            };
            let before = obs_f.len();
            push_pos(&mut obs_f, p);
            push_fourier(&mut obs_f, p + vel * 1.5);
            let mut one_hot = [0.0f32; 5];
            one_hot[class_slot(class)] = 1.0;
            obs_f.extend_from_slice(&one_hot);
            obs_f.push((vel.x / 10.0) as f32);
            obs_f.push((vel.y / 10.0) as f32);
            obs_f.push(patch.iter().filter(|r| r.class != HitClass::None).count() as f32 / RAYS_PER_TOKEN as f32);
            for k in 0..RAYS_PER_TOKEN {
                let mut ray = [0.0f32; 7];
                if let Some(r) = patch.get(k) {
                    ray[class_slot(r.class)] = 1.0;
                    if r.class != HitClass::None {
                        let d = hit_point(r) - p;
                        ray[5] = (d.x / 10.0).clamp(-3.0, 3.0) as f32;
                        ray[6] = (d.y / 10.0).clamp(-3.0, 3.0) as f32;
                    }
                }
                obs_f.extend_from_slice(&ray);
            }
            debug_assert_eq!(obs_f.len() - before, PATCH_DIM);
            obs_f.resize(before + obs_dim, 0.0);
            n_obs += 1;
        }
    }
    let users = layout.object_users(obs, mem);
    for k in 0..layout.object_tokens {
        push_object(&mut obs_f, layout, k, users.get(k), pose.pos());
        n_obs += 1;
    }
    (obs_f, n_obs)
}

/// The state vector: pose, speed, steer, the light and stop sign ahead, standing time, the
/// command, route left, and the layout's lead, stop-point and kerb fields.
fn state_features(layout: Layout, obs: &Observation, mem: &EgoMemory) -> Vec<f32> {
    let pose = obs.pose;
    let mut state = Vec::with_capacity(layout.state_dim());
    push_pos(&mut state, pose.pos());
    state.push(pose.yaw.cos() as f32);
    state.push(pose.yaw.sin() as f32);
    state.push((obs.speed / 10.0) as f32);
    state.push(obs.steer as f32);
    let mut light = [0.0f32; 5];
    match mem.light(obs) {
        Some((s, d)) => {
            light[match s {
                LightState::Red => 1,
                LightState::Yellow => 2,
                LightState::Green => 3,
            }] = 1.0;
            light[4] = (d / 50.0).clamp(-0.2, 1.5) as f32;
        }
        None => light[0] = 1.0,
    }
    state.extend_from_slice(&light);
    match obs.stop_sign_m {
        Some(d) => state.extend_from_slice(&[1.0, (d / 40.0) as f32, if mem.stop_served(obs) { 1.0 } else { 0.0 }]),
        None => state.extend_from_slice(&[0.0, 0.0, 0.0]),
    }
    state.push((mem.stood_for(obs.time_s) / 3.0).min(1.0) as f32);
    let mut cmd = [0.0f32; 4];
    cmd[match obs.command {
        Command::Follow => 0,
        Command::Left => 1,
        Command::Straight => 2,
        Command::Right => 3,
    }] = 1.0;
    state.extend_from_slice(&cmd);
    state.push(((obs.route_length - obs.route_s) / 100.0).clamp(0.0, 1.0) as f32);
    let lead = layout.lead(obs, mem);
    if layout.lead_fields {
        match lead {
            Some(l) => state.extend_from_slice(&[1.0, (l.gap_m / LEAD_RANGE_M).clamp(0.0, 1.0) as f32, (l.speed_mps / 10.0) as f32]),
            None => state.extend_from_slice(&[0.0, 1.0, 0.0]),
        }
    }
    if layout.root_fields {
        // Where the expert's stop point would be, on the head's scale: the front bumper
        // short of a line, the standstill distance behind the lead.
        let root = |d: Option<f64>| d.map_or(1.0, root_distance);
        let half_len = 0.5 * laco_sim::actors::VehicleParams::CAR.length;
        let line = |d: f64| laco_sim::expert::line_stop_point(d - half_len);
        // v8: only a line that binds (the expert's own rules for yellow and served signs).
        let binds = |s: LightState, d: f64| match s {
            LightState::Red => true,
            LightState::Yellow => laco_sim::expert::yellow_stops(obs.speed, d - half_len),
            LightState::Green => false,
        };
        let light = mem.light(obs).filter(|&(s, d)| !layout.root_binding || binds(s, d));
        state.push(root(light.map(|(_, d)| line(d))));
        let sign = obs.stop_sign_m.filter(|_| !layout.root_binding || !mem.stop_served(obs));
        state.push(root(sign.map(line)));
        state.push(root(lead.map(|l| l.gap_m - l.standstill_m)));
    }
    if layout.kerb_cap {
        match kerb_walker(obs, mem) {
            Some(k) => state.extend_from_slice(&[1.0, (k.cap_mps / KERB_CAP_SCALE_MPS).min(1.0) as f32]),
            None => state.extend_from_slice(&[0.0, 1.0]),
        }
    }
    debug_assert_eq!(state.len(), layout.state_dim());
    state
}

/// The route waypoints' features (position, direction, distance along) and their count.
fn route_features(obs: &Observation) -> (Vec<f32>, usize) {
    let pose = obs.pose;
    let wps = route_world(obs);
    let mut route = Vec::with_capacity(wps.len().max(1) * ROUTE_DIM);
    for (k, &w) in wps.iter().enumerate() {
        push_pos(&mut route, w);
        let next = wps.get(k + 1).copied();
        let prev = if k == 0 { pose.pos() } else { wps[k - 1] };
        let d = match next {
            Some(n) => n - prev,
            None => w - prev,
        };
        let d = if d.norm() > 1e-6 { d / d.norm() } else { pose.forward() };
        route.push(d.x as f32);
        route.push(d.y as f32);
        route.push((((k + 1) as f64 * WAYPOINT_SPACING_M) / 40.0) as f32);
    }
    let n_route = wps.len();
    (route, n_route)
}

#[cfg(test)]
pub(crate) mod tests_support {
    use laco_sim::geom::Pose2;
    use laco_sim::observation::{Command, Observation};

    /// An observation at `pose` driving at 5 m/s along a straight route ahead, no sensor data.
    pub fn observation(pose: Pose2) -> Observation {
        Observation {
            vehicle: 0,
            tick: 0,
            time_s: 0.0,
            pose,
            speed: 5.0,
            steer: 0.0,
            route_s: 0.0,
            route_length: 100.0,
            waypoints: (1..=10).map(|k| [4.0 * k as f64, 0.0]).collect(),
            command: Command::Follow,
            target: [30.0, 0.0],
            goal: [100.0, 0.0],
            stop_sign_m: None,
            sensor: Default::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use laco_sim::geom::Pose2;
    use laco_sim::sensors::RayHit;

    fn obs_with(pose: Pose2, rays: Vec<RayHit>) -> Observation {
        let mut o = super::tests_support::observation(pose);
        o.sensor.rays = rays;
        o
    }

    /// A single-camera rig of `n` rays, mounted at the centre.
    fn rig(n: usize) -> RigSpec {
        RigSpec { name: "t".into(), cameras: vec![laco_sim::sensors::CameraSpec { yaw_deg: 0.0, fov_deg: 360.0, rays: n, range_m: 50.0 }], rays_per_token: 4, mount_forward_m: 0.0 }
    }

    /// Rays of which one hits a pedestrian at world point `target` moving at `vel` (world).
    fn rays_seeing(pose: Pose2, target: Vec2, vel: Vec2) -> Vec<RayHit> {
        let local = pose.to_local(target);
        let lv = pose.dir_to_local(vel);
        (0..RAYS_PER_TOKEN)
            .map(|k| {
                let mut r = RayHit { camera: 0, bearing: local.y.atan2(local.x) as f32 + 0.3 * (k as f32 - 3.0), class: HitClass::None, range: 50.0, velocity: [0.0; 2], actor: None };
                if k == 3 {
                    r.class = HitClass::Pedestrian;
                    r.range = local.norm() as f32;
                    r.velocity = [lv.x as f32, lv.y as f32];
                }
                r
            })
            .collect()
    }

    #[test]
    fn two_viewpoints_give_the_same_object_features() {
        // The same walker seen by a vehicle driving east from the west and by one driving
        // north from the south: the object part of the token (position, prediction, class,
        // velocity) is the same in both frames.
        let walker = Vec2::new(20.0, 30.0);
        let vel = Vec2::new(1.5, -0.5);
        let a = Pose2::new(0.0, 30.0, 0.0);
        let b = Pose2::new(20.0, 10.0, std::f64::consts::FRAC_PI_2);
        for layout in Layout::ALL {
            let fa = frame(layout, &obs_with(a, rays_seeing(a, walker, vel)), &rig(RAYS_PER_TOKEN), &EgoMemory::default());
            let fb = frame(layout, &obs_with(b, rays_seeing(b, walker, vel)), &rig(RAYS_PER_TOKEN), &EgoMemory::default());
            assert_eq!((fa.n_obs, fb.n_obs), (1 + layout.object_tokens, 1 + layout.object_tokens));
            assert_eq!(fa.obs.len(), fa.n_obs * layout.obs_dim());
            let object = 0..74;
            let err = object.clone().map(|i| (fa.obs[i] - fb.obs[i]).abs()).fold(0.0f32, f32::max);
            assert!(err < 1e-4, "object features differ by {err}");
            assert_eq!(fa.obs[66 + 3], 1.0, "pedestrian one-hot");
            // (In the ego frames the walker is 20 m straight ahead of A but 20 m ahead of B
            // moving the other way across: an ego-relative token would differ.) The ego states do.
            assert!((fa.state[0] - fb.state[0]).abs() > 0.05, "the ego states are different");
        }
    }

    #[test]
    fn layouts_are_named_sized_and_read_back() {
        assert_eq!((Layout::V3.obs_dim(), Layout::V4.obs_dim(), Layout::V5.obs_dim(), Layout::V6.obs_dim()), (144, 137, 139, 139), "v3 is the ego-only model's width");
        assert_eq!((Layout::V5.state_dim(), Layout::V6.state_dim(), Layout::V7.state_dim()), (52, 55, 58));
        assert!(Layout::V7.extends(Layout::V6) && Layout::V7.extends(Layout::V4), "v7 appends the root distances");
        assert!(!Layout::V6.extends(Layout::V7) && !Layout::V7.extends(Layout::V7) && !Layout::V7.extends(Layout::V3));
        assert_eq!(Layout::V8.state_dim(), Layout::V7.state_dim());
        assert!(Layout::V8.extends(Layout::V6) && Layout::V8.extends(Layout::V4), "v8 appends the binding root distances");
        assert!(!Layout::V8.extends(Layout::V7) && !Layout::V7.extends(Layout::V8), "same widths, other meaning");
        assert!(Layout::V9.extends(Layout::V4) && Layout::V9.extends(Layout::V5), "v9 appends the expert's lead and stop points");
        for base in [Layout::V6, Layout::V7, Layout::V8] {
            assert!(!Layout::V9.extends(base) && !base.extends(Layout::V9), "{}: the lead is found another way", base.name);
        }
        assert_eq!(Layout::V10.state_dim(), Layout::V9.state_dim() + 2);
        assert!(Layout::V10.extends(Layout::V9) && Layout::V10.extends(Layout::V5) && Layout::V10.extends(Layout::V4), "v10 appends the kerb cap");
        for base in [Layout::V6, Layout::V8, Layout::V10] {
            assert!(!Layout::V10.extends(base), "v10 does not extend {}", base.name);
        }
        assert_eq!((Layout::V11.obs_dim(), Layout::V11.state_dim()), (Layout::V10.obs_dim(), Layout::V10.state_dim()));
        for base in Layout::ALL {
            assert!(!Layout::V11.extends(base), "{}: v11's object tokens mean something else", base.name);
            assert_eq!(base.extends(Layout::V11), base == Layout::V12 || base == Layout::V13, "{}", base.name);
            assert_eq!(Layout::V12.extends(base), base == Layout::V11, "v12 appends the description slots to v11 only, not to {}", base.name);
            assert_eq!(Layout::V13.extends(base), base == Layout::V11, "v13 appends the description slots to v11 only, not to {}", base.name);
        }
        assert!(Layout::V5.extends(Layout::V4), "v5 appends the kerb fields to v4");
        assert!(Layout::V6.extends(Layout::V5) && Layout::V6.extends(Layout::V4), "v6 appends the lead");
        for (a, b) in [(Layout::V4, Layout::V3), (Layout::V5, Layout::V3), (Layout::V4, Layout::V5), (Layout::V4, Layout::V4), (Layout::V5, Layout::V6), (Layout::V6, Layout::V3)] {
            assert!(!a.extends(b), "{} does not extend {}", a.name, b.name);
        }
        for l in Layout::ALL {
            assert_eq!(Layout::named(l.name), Some(l));
            assert_eq!(l.state_fields().len(), l.state_dim(), "{}: a name per state float", l.name);
            assert_eq!(l.obs_field_groups().last().map(|g| g.1.end), Some(l.obs_dim()), "{}: the groups cover the token", l.name);
            let json = serde_json::to_string(&l).unwrap();
            assert_eq!(serde_json::from_str::<Layout>(&json).unwrap(), l);
        }
        let err = serde_json::from_str::<Layout>("\"laco-world-v99\"").unwrap_err().to_string();
        assert!(err.contains("laco-world-v99") && err.contains("laco-world-v4"), "{err}");
    }

    fn detected(class: laco_sim::actors::ActorClass, at: Vec2, vel: Vec2, n: u32) -> ObjectState {
        ObjectState {
            id: laco_sim::actors::ActorRef::Walker(n),
            class,
            pose: Pose2::new(at.x, at.y, vel.y.atan2(vel.x)),
            velocity: [vel.x, vel.y],
            size: [0.6, 0.6],
            lane: None,
            intent: None,
            hazard_lights: false,
            waiting_since: None,
            threat: None,
            kerb_m: None,
        }
    }

    #[test]
    fn object_tokens_list_the_detected_road_users_nearest_first_in_the_world_frame() {
        use laco_sim::actors::ActorClass;
        let mut walker = detected(ActorClass::Pedestrian, Vec2::new(20.0, 30.0), Vec2::new(1.5, -0.5), 0);
        walker.kerb_m = Some(1.0);
        let mut far_car = detected(ActorClass::Vehicle, Vec2::new(60.0, 30.0), Vec2::new(-8.0, 0.0), 1);
        far_car.hazard_lights = true;
        let wall = detected(ActorClass::Static, Vec2::new(5.0, 30.0), Vec2::zeros(), 2);
        for layout in Layout::ALL {
            let d = layout.obs_dim();
            let tokens = |pose: Pose2| {
                let mut o = obs_with(pose, Vec::new());
                o.sensor.detections = vec![far_car.clone(), wall.clone(), walker.clone()];
                let f = frame(layout, &o, &rig(0), &EgoMemory::default());
                assert_eq!(f.n_obs, layout.object_tokens);
                f.obs
            };
            // Seen from the west driving east and from the south driving north.
            let (a, b) = (tokens(Pose2::new(0.0, 30.0, 0.0)), tokens(Pose2::new(20.0, 10.0, std::f64::consts::FRAC_PI_2)));
            let (wa, ca) = (&a[..d], &a[d..2 * d]);
            assert_eq!(wa[66 + 3], 1.0, "the nearer road user first: the walker (statics are no road users)");
            assert_eq!((ca[66 + 2], ca[132]), (1.0, 1.0), "then the vehicle, hazard lights on");
            assert!((wa[0] - 0.1).abs() < 1e-6 && (wa[1] - 0.15).abs() < 1e-6, "world position / 200 m");
            assert!((wa[131] - 0.158_113_9).abs() < 1e-5, "speed / 10");
            assert_eq!(wa[130], 1.0, "object flag");
            assert!(wa[74..130].iter().all(|x| *x == 0.0), "no per-ray features");
            if layout.observer_fields {
                assert_eq!(wa[138], 1.0, "rank 0");
                assert!((wa[137] - 0.4).abs() < 1e-6, "20 m from the ego / 50 m");
            }
            if let Some(k) = layout.kerb_at() {
                assert_eq!((wa[k], wa[k + 1]), (0.2, 0.0), "1 m from the carriageway / 5 m, not on it");
                assert_eq!((ca[k], ca[k + 1]), (0.0, 0.0), "vehicles have no kerb distance");
            }
            // Everything but the distance from the ego is the same from both viewpoints; in
            // v4, everything.
            for (k, (x, y)) in a.iter().zip(&b).enumerate() {
                if !(layout.observer_fields && k % d == 137) {
                    assert!((x - y).abs() < 1e-5, "{}: float {k} differs: {x} vs {y}", layout.name);
                }
            }
            assert_eq!(&a[2 * d..], &b[2 * d..], "empty tokens");
            assert_eq!(a[2 * d + 66], 1.0);
        }
    }

    #[test]
    fn the_lead_is_the_nearest_road_user_in_the_corridor_ahead() {
        use laco_sim::actors::ActorClass;
        // Driving north at (0, 0): the route runs straight ahead (the ego's +x).
        let pose = Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let mut o = obs_with(pose, Vec::new());
        let world = |ahead: f64, left: f64| pose.to_world(Vec2::new(ahead, left));
        let mut car = detected(ActorClass::Vehicle, world(20.0, 0.5), Vec2::new(0.0, 6.0), 1);
        car.size = [4.6, 2.0];
        let mut aside = detected(ActorClass::Vehicle, world(10.0, 3.5), Vec2::new(0.0, 6.0), 2);
        aside.size = [4.6, 2.0];
        let behind = detected(ActorClass::Pedestrian, world(-5.0, 0.0), Vec2::zeros(), 3);
        let oncoming_far = detected(ActorClass::Cyclist, world(35.0, 0.0), Vec2::new(0.0, -4.0), 4);
        o.sensor.detections = vec![aside, behind, oncoming_far, car];
        let l = lead(&o).expect("the car ahead");
        assert!((l.gap_m - (20.0 - 2.3 - 2.3)).abs() < 1e-9 && (l.speed_mps - 6.0).abs() < 1e-9, "{l:?}");
        o.sensor.detections = vec![aside, behind, oncoming_far];
        let l = lead(&o).expect("the cyclist");
        assert_eq!(l.speed_mps, 0.0, "coming the other way: no speed along the route");
        o.sensor.detections = vec![aside, behind];
        assert_eq!(lead(&o), None, "one lane over and behind are no leads");
        let f = frame(Layout::V6, &o, &rig(0), &EgoMemory::default());
        assert_eq!(&f.state[f.state.len() - 3..], &[0.0, 1.0, 0.0]);
        o.sensor.detections = vec![car];
        let f = frame(Layout::V6, &o, &rig(0), &EgoMemory::default());
        assert_eq!(f.state.len(), Layout::V6.state_dim());
        let gap = &f.state[f.state.len() - 3..];
        assert!(gap[0] == 1.0 && (gap[1] - 15.4 / 50.0).abs() < 1e-6 && (gap[2] - 0.6).abs() < 1e-6, "{gap:?}");
        assert_eq!(&frame(Layout::V5, &o, &rig(0), &EgoMemory::default()).state[..], &f.state[..f.state.len() - 3], "v6's state is v5's and the lead");
        // v7: v6 and the distances on the stop head's scale; no light, no stop sign here.
        let f7 = frame(Layout::V7, &o, &rig(0), &EgoMemory::default());
        assert_eq!(&f7.state[..f.state.len()], &f.state[..], "v7's state is v6's and the root distances");
        let roots = &f7.state[f.state.len()..];
        // The expert's stop points: 4 m behind the car, the front 0.8 m short of a line.
        assert!(roots[0] == 1.0 && roots[1] == 1.0 && (roots[2] - (11.4f32 / 40.0).sqrt()).abs() < 1e-6, "{roots:?}");
        o.stop_sign_m = Some(10.0);
        let f7 = frame(Layout::V7, &o, &rig(0), &EgoMemory::default());
        assert!((f7.state[f.state.len() + 1] - (6.9f32 / 40.0).sqrt()).abs() < 1e-6, "a stop line 10 m ahead of the centre: the front stops 6.9 m on");
        assert_eq!((root_distance(-1.0), root_distance(0.0), root_distance(90.0)), (0.0, 0.0, 1.0));
        assert_eq!(frame(Layout::V8, &o, &rig(0), &EgoMemory::default()).state, f7.state, "an unserved stop sign binds");
    }

    #[test]
    fn v9_takes_the_sensor_experts_lead() {
        use laco_sim::actors::ActorClass;
        let pose = Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let world = |ahead: f64, left: f64| pose.to_world(Vec2::new(ahead, left));
        let mut o = obs_with(pose, Vec::new());
        let mut car = detected(ActorClass::Vehicle, world(20.0, 0.5), Vec2::new(0.0, 6.0), 1);
        car.size = [4.6, 2.0];
        o.sensor.detections = vec![car];
        let mut mem = EgoMemory::default();
        mem.update(&o);
        assert_eq!(tracked_lead(&o, &mem), lead(&o), "a straight route from the ego's centre: both rules agree");
        // Obstacles are leads (the expert follows them until it pulls out), beyond the
        // waypoints' 40 m too.
        let mut cone = detected(ActorClass::Static, world(30.0, 0.0), Vec2::zeros(), 2);
        cone.size = [1.0, 1.0];
        let mut far = car;
        far.pose = Pose2::new(world(46.0, 0.0).x, world(46.0, 0.0).y, pose.yaw);
        for (what, x, gap) in [("a cone", cone, 30.0 - 2.3 - 0.5), ("a car 46 m ahead", far, 46.0 - 2.3 - 2.3)] {
            o.sensor.detections = vec![x];
            assert_eq!(lead(&o), None, "{what}: no lead by the v6-v8 rule");
            let l = tracked_lead(&o, &EgoMemory::default()).unwrap_or_else(|| panic!("{what}: the expert's lead"));
            assert!((l.gap_m - gap).abs() < 1e-9 && l.standstill_m == laco_sim::expert::standstill_behind(&x), "{what}: {l:?}");
        }
        // Remembered: one second after the car was last seen it is still led, moved on by
        // its speed; 2 s later it is forgotten.
        o.sensor.detections.clear();
        o.time_s = 1.0;
        mem.update(&o);
        let l = tracked_lead(&o, &mem).expect("the car, remembered");
        assert!((l.gap_m - (26.0 - 4.6)).abs() < 1e-9, "{l:?}");
        assert_eq!(lead(&o), None);
        o.time_s = 2.5;
        mem.update(&o);
        assert_eq!(tracked_lead(&o, &mem), None, "not seen for 2.5 s");
        // The corridor lies along the route's centre line: with the ego 1.5 m left of it, a
        // car on the centre line is led, one 2.6 m left of the centre line is not.
        o.waypoints = (1..=10).map(|k| [4.0 * k as f64, -1.5]).collect();
        let on = detected(ActorClass::Vehicle, world(15.0, -1.5), Vec2::zeros(), 3);
        let off = detected(ActorClass::Vehicle, world(15.0, 1.1), Vec2::zeros(), 4);
        o.sensor.detections = vec![off];
        assert_eq!(tracked_lead(&o, &EgoMemory::default()), None);
        o.sensor.detections = vec![on];
        let l = tracked_lead(&o, &EgoMemory::default()).expect("on the centre line");
        assert!((l.gap_m - (15.0 - 2.3 - 0.3)).abs() < 1e-9, "{l:?}");
        // The v9 state token is v8's but for the lead it reads.
        o.sensor.detections = vec![cone];
        let (f8, f9) = (frame(Layout::V8, &o, &rig(0), &EgoMemory::default()), frame(Layout::V9, &o, &rig(0), &EgoMemory::default()));
        let lead_at = Layout::V9.state_fields().iter().position(|&f| f == "lead: seen").unwrap();
        assert_eq!(f8.state[..lead_at], f9.state[..lead_at]);
        assert_eq!((f8.state[lead_at], f9.state[lead_at]), (0.0, 1.0), "the cone is seen as a lead by v9 only");
    }

    #[test]
    fn v10_gives_the_sensor_experts_speed_cap_for_a_walker_at_the_kerb() {
        use laco_sim::actors::ActorClass;
        let pose = Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let world = |ahead: f64, left: f64| pose.to_world(Vec2::new(ahead, left));
        let mut o = obs_with(pose, Vec::new());
        let at_kerb = |ahead: f64, left: f64, kerb: f64, n: u32| {
            let mut w = detected(ActorClass::Pedestrian, world(ahead, left), Vec2::zeros(), n);
            w.kerb_m = Some(kerb);
            w
        };
        let p = laco_sim::expert::ExpertParams::default();
        let fields = |o: &Observation, mem: &EgoMemory| {
            let f = frame(Layout::V10, o, &rig(0), mem);
            [f.state[f.state.len() - 2], f.state[f.state.len() - 1]]
        };
        assert_eq!(fields(&o, &EgoMemory::default()), [0.0, 1.0], "none");
        // 20 m ahead of the centre, 4 m left, 1 m from the carriageway: the expert's cap
        // with the front 17.7 m from it (sqrt(2² + 2·3·14.7) = 9.6 m/s).
        o.sensor.detections = vec![at_kerb(20.0, 4.0, 1.0, 0)];
        let k = kerb_walker(&o, &EgoMemory::default()).expect("a walker at the kerb");
        assert!((k.ahead_m - 17.7).abs() < 1e-9 && (k.cap_mps - laco_sim::expert::kerb_cap(17.7, &p)).abs() < 1e-12, "{k:?}");
        assert!((k.cap_mps - (4.0f64 + 6.0 * 14.7).sqrt()).abs() < 1e-9);
        assert_eq!(fields(&o, &EgoMemory::default()), [1.0, (k.cap_mps / 10.0) as f32]);
        // The nearer of two caps harder; a far one reads 1.
        o.sensor.detections = vec![at_kerb(20.0, 4.0, 1.0, 0), at_kerb(8.0, -3.0, 0.5, 1)];
        let k = kerb_walker(&o, &EgoMemory::default()).unwrap();
        assert!((k.ahead_m - 5.7).abs() < 1e-9 && (k.cap_mps - (4.0f64 + 6.0 * 2.7).sqrt()).abs() < 1e-9, "{k:?}");
        o.sensor.detections = vec![at_kerb(29.0, 0.0, 1.0, 0)];
        assert_eq!(fields(&o, &EgoMemory::default())[0], 1.0);
        assert_eq!(fields(&o, &EgoMemory::default())[1], 1.0, "capped at 10 m/s");
        // Not at the kerb: on the carriageway, beyond the band, walking, behind, too far
        // ahead or aside, a vehicle.
        let mut walking = at_kerb(15.0, 3.0, 1.0, 0);
        walking.velocity = [0.8, 0.0];
        let mut car = at_kerb(15.0, 3.0, 1.0, 0);
        car.class = ActorClass::Vehicle;
        for (what, w) in [
            ("on the carriageway", at_kerb(15.0, 3.0, 0.0, 0)),
            ("2 m from it", at_kerb(15.0, 3.0, 2.0, 0)),
            ("walking", walking),
            ("behind", at_kerb(-2.0, 3.0, 1.0, 0)),
            ("31 m ahead", at_kerb(31.0, 3.0, 1.0, 0)),
            ("13 m aside", at_kerb(15.0, 13.0, 1.0, 0)),
            ("a vehicle", car),
        ] {
            o.sensor.detections = vec![w];
            assert_eq!(kerb_walker(&o, &EgoMemory::default()), None, "{what}");
        }
        // Remembered once out of sight (the expert's memory), and given by a collaborator's
        // detection merged in.
        o.sensor.detections = vec![at_kerb(20.0, 4.0, 1.0, 0)];
        let mut mem = EgoMemory::default();
        mem.update(&o);
        o.sensor.detections.clear();
        o.time_s = 1.0;
        mem.update(&o);
        assert!(kerb_walker(&o, &mem).is_some(), "remembered");
        assert_eq!(kerb_walker(&o, &EgoMemory::default()), None);
        // The rest of the v10 state token is v9's.
        o.sensor.detections = vec![at_kerb(20.0, 4.0, 1.0, 0)];
        let (f9, f10) = (frame(Layout::V9, &o, &rig(0), &EgoMemory::default()), frame(Layout::V10, &o, &rig(0), &EgoMemory::default()));
        assert_eq!(f10.state[..f9.state.len()], f9.state[..]);
        assert_eq!(f10.obs, f9.obs);
    }

    #[test]
    fn v13_is_v11_with_description_slots_that_share_nothing() {
        use laco_sim::actors::ActorClass;
        let mut o = obs_with(Pose2::new(0.0, 0.0, 0.0), Vec::new());
        o.sensor.detections = (0..8).map(|k| detected(ActorClass::Pedestrian, Vec2::new(5.0 + 3.0 * k as f64, 4.0), Vec2::zeros(), k)).collect();
        for (k, d) in o.sensor.detections.iter_mut().enumerate() {
            d.kerb_m = Some(0.5 * k as f64);
        }
        let mem = EgoMemory::default();
        let (v11, v13) = (frame(Layout::V11, &o, &rig(0), &mem), frame(Layout::V13, &o, &rig(0), &mem));
        let (d11, d13) = (Layout::V11.obs_dim(), Layout::V13.obs_dim());
        assert_eq!((d13, Layout::V13.obs_dim()), (d11 + DESCRIBE_SLOTS, Layout::V12.obs_dim()));
        assert_eq!((Layout::V13.kerb_at(), Layout::V11.kerb_at(), Layout::V12.kerb_at()), (Some(d11 - KERB_FIELDS), Some(d11 - KERB_FIELDS), Some(d13 - KERB_FIELDS)));
        assert!(!Layout::V13.extends(Layout::V12) && !Layout::V12.extends(Layout::V13), "same widths, other meaning");
        // Driving: v11's frame with six zeros appended to every observation token.
        assert_eq!(v13.n_obs, v11.n_obs);
        for (a, b) in v13.obs.chunks(d13).zip(v11.obs.chunks(d11)) {
            assert_eq!(&a[..d11], b);
            assert!(a[d11..].iter().all(|&x| x == 0.0));
        }
        assert!(v11.obs.chunks(d11).any(|t| t[d11 - KERB_FIELDS] != 0.0), "the scene has walkers with a kerb field");
        assert_eq!(Layout::V13.describe_only_floats(), d11..d13, "all six slots are the description's alone");
        let groups = Layout::V13.obs_field_groups();
        assert_eq!(groups.iter().map(|g| g.1.len()).sum::<usize>(), d13);
        assert!(groups.windows(2).all(|w| w[0].1.end == w[1].1.start), "{groups:?}");
        assert!(groups.iter().any(|g| g.0 == "object: kerb distance" && g.1 == (d11 - 2..d11 - 1)), "{groups:?}");
        // Describing sets six floats, all in the slots.
        let marks = describe_marks(Layout::V13, &v13);
        assert_eq!(marks.len(), DESCRIBE_SLOTS);
        assert!(marks.iter().all(|&m| (m as usize % d13) >= d11), "{marks:?}");
        let described = describing(&v13, &marks);
        assert_eq!(described.obs.iter().zip(&v13.obs).filter(|(a, b)| a != b).count(), DESCRIBE_SLOTS);
    }

    #[test]
    fn v12_marks_the_description_slots_of_the_mentioned_objects_only_where_it_describes() {
        use laco_sim::actors::ActorClass;
        let pose = Pose2::new(0.0, 0.0, 0.0);
        let mut o = obs_with(pose, Vec::new());
        o.sensor.detections = (0..8).map(|k| detected(ActorClass::Pedestrian, Vec2::new(5.0 + 3.0 * k as f64, 4.0), Vec2::zeros(), k)).collect();
        for (k, d) in o.sensor.detections.iter_mut().enumerate() {
            d.kerb_m = Some(0.5 * k as f64);
        }
        let mem = EgoMemory::default();
        let (v11, v12) = (frame(Layout::V11, &o, &rig(0), &mem), frame(Layout::V12, &o, &rig(0), &mem));
        assert!(Layout::V12.extends(Layout::V11) && !Layout::V11.extends(Layout::V12));
        let (d11, d12) = (Layout::V11.obs_dim(), Layout::V12.obs_dim());
        assert_eq!(d12, d11 + DESCRIBE_SLOTS);
        // Driving: v11's frame, except that v12 (as built) writes the kerb fields at its
        // last two floats, description slots 5 and 6, and leaves v11's at 0.
        assert_eq!(v12.n_obs, v11.n_obs);
        let kerb11 = d11 - KERB_FIELDS..d11;
        for t in 0..v12.n_obs {
            let (a, b) = (&v12.obs[t * d12..(t + 1) * d12], &v11.obs[t * d11..(t + 1) * d11]);
            assert_eq!(&a[..kerb11.start], &b[..kerb11.start]);
            assert_eq!(&a[d12 - KERB_FIELDS..], &b[kerb11.clone()], "token {t}: the kerb fields");
            assert!(a[kerb11.clone()].iter().chain(&a[d11..d12 - KERB_FIELDS]).all(|&x| x == 0.0));
        }
        assert!(v11.obs.chunks(d11).any(|t| t[kerb11.start] != 0.0), "the scene has walkers with a kerb field to move");
        assert_eq!(Layout::V12.describe_only_floats(), d11..d12 - KERB_FIELDS);
        assert!(Layout::V11.describe_only_floats().is_empty());
        let groups = Layout::V12.obs_field_groups();
        assert_eq!(groups.iter().map(|g| g.1.len()).sum::<usize>(), d12);
        assert!(groups.windows(2).all(|w| w[0].1.end == w[1].1.start), "{groups:?}");
        assert!(describe_marks(Layout::V11, &v11).is_empty());
        // Describing: slot k of the k-th object token, for the six a description mentions.
        let marks = describe_marks(Layout::V12, &v12);
        let first = v12.n_obs - Layout::V12.object_tokens;
        let want: Vec<u32> = (0..DESCRIBE_SLOTS).map(|k| ((first + k) * d12 + d11 + k) as u32).collect();
        assert_eq!(marks, want);
        assert_eq!(DESCRIBE_SLOTS, crate::text::MAX_OBJECTS);
        let described = describing(&v12, &marks);
        assert_eq!(described.obs.iter().zip(&v12.obs).filter(|(a, b)| a != b).count(), DESCRIBE_SLOTS);
        // Two road users: two marks; none: none.
        o.sensor.detections.truncate(2);
        assert_eq!(describe_marks(Layout::V12, &frame(Layout::V12, &o, &rig(0), &mem)).len(), 2);
        o.sensor.detections.clear();
        assert!(describe_marks(Layout::V12, &frame(Layout::V12, &o, &rig(0), &mem)).is_empty());
    }

    #[test]
    fn v11_object_tokens_hold_what_the_ego_remembers() {
        use laco_sim::actors::ActorClass;
        let pose = Pose2::new(0.0, 0.0, 0.0);
        let mut o = obs_with(pose, Vec::new());
        let mut walker = detected(ActorClass::Pedestrian, Vec2::new(20.0, 4.0), Vec2::zeros(), 0);
        walker.kerb_m = Some(1.0);
        let runner = detected(ActorClass::Pedestrian, Vec2::new(10.0, -3.0), Vec2::new(0.0, 2.0), 1);
        let near_car = detected(ActorClass::Vehicle, Vec2::new(6.0, 0.0), Vec2::new(5.0, 0.0), 2);
        let cone = detected(ActorClass::Static, Vec2::new(8.0, 0.0), Vec2::zeros(), 3);
        o.sensor.detections = vec![walker, runner, near_car, cone];
        let mut mem = EgoMemory::default();
        mem.update(&o);
        let ids = |l: Layout, o: &Observation, mem: &EgoMemory| l.object_users(o, mem).iter().map(|u| u.id).collect::<Vec<_>>();
        // Seen now: the same tokens as v10's, nearest first, no statics.
        assert_eq!(ids(Layout::V11, &o, &mem), ids(Layout::V10, &o, &mem));
        assert_eq!(ids(Layout::V11, &o, &mem), vec![near_car.id, runner.id, walker.id]);
        assert_eq!(frame(Layout::V11, &o, &rig(0), &mem), frame(Layout::V10, &o, &rig(0), &mem));
        // 1.5 s later nothing is detected: v10 has no road user, v11 the three it
        // remembers, the moving ones moved on at their velocities.
        o.sensor.detections.clear();
        o.time_s = 1.5;
        mem.update(&o);
        assert!(ids(Layout::V10, &o, &mem).is_empty());
        let users = Layout::V11.object_users(&o, &mem);
        assert_eq!(users.len(), 3);
        let at = |id| users.iter().find(|u| u.id == id).unwrap().pos();
        assert!((at(runner.id) - Vec2::new(10.0, 0.0)).norm() < 1e-9 && (at(near_car.id) - Vec2::new(13.5, 0.0)).norm() < 1e-9);
        let f = frame(Layout::V11, &o, &rig(0), &mem);
        assert_eq!(f.n_obs, Layout::V11.object_tokens);
        assert_eq!(f.obs[69], 1.0, "the first token: a pedestrian (the runner, now nearest)");
        // 2.5 s on the moving ones are forgotten, the standing walker is not (30 s); a
        // collaborator's detection merged in this tick is listed as well.
        o.time_s = 2.6;
        mem.update(&o);
        let other = detected(ActorClass::Cyclist, Vec2::new(30.0, 2.0), Vec2::zeros(), 4);
        o.sensor.detections = vec![other];
        assert_eq!(ids(Layout::V11, &o, &EgoMemory::default()), vec![other.id]);
        assert_eq!(ids(Layout::V11, &o, &mem), vec![walker.id, other.id]);
    }

    #[test]
    fn v8_gives_a_line_only_where_it_binds() {
        let roots = |o: &Observation, mem: &EgoMemory, layout: Layout| {
            let f = frame(layout, o, &rig(0), mem);
            [f.state[f.state.len() - 3], f.state[f.state.len() - 2]]
        };
        let mut o = obs_with(Pose2::new(0.0, 0.0, 0.0), Vec::new());
        o.speed = 8.0;
        let line = (laco_sim::expert::line_stop_point(20.0 - 2.3) / 40.0).sqrt() as f32;
        for (state, binds) in [(LightState::Red, true), (LightState::Green, false)] {
            o.sensor.light = Some(laco_sim::sensors::LightObs { state, distance_m: 20.0 });
            let mut mem = EgoMemory::default();
            mem.update(&o);
            assert!((roots(&o, &mem, Layout::V7)[0] - line).abs() < 1e-6, "v7 gives the line whatever the light: {state:?}");
            let v8 = roots(&o, &mem, Layout::V8)[0];
            assert_eq!(v8 == 1.0, !binds, "v8, {state:?}: {v8}");
        }
        // Yellow 20 m on at 8 m/s: 8 m to stop in, 17.7 m left: it binds; at 18 m/s it does not.
        o.sensor.light = Some(laco_sim::sensors::LightObs { state: LightState::Yellow, distance_m: 20.0 });
        let mut mem = EgoMemory::default();
        mem.update(&o);
        assert!((roots(&o, &mem, Layout::V8)[0] - line).abs() < 1e-6);
        o.speed = 18.0;
        assert_eq!(roots(&o, &mem, Layout::V8)[0], 1.0);
        // A stop sign binds until the ego has stood at it for a second.
        o.sensor.light = None;
        o.stop_sign_m = Some(2.0);
        o.speed = 0.0;
        let mut mem = EgoMemory::default();
        mem.update(&o);
        assert!(roots(&o, &mem, Layout::V8)[1] < 1.0, "not served yet");
        for k in 0..12 {
            o.time_s = 0.1 * k as f64;
            mem.update(&o);
        }
        assert!(mem.stop_served(&o));
        assert_eq!(roots(&o, &mem, Layout::V8)[1], 1.0, "served");
        assert!(roots(&o, &mem, Layout::V7)[1] < 1.0, "v7 still gives it");
    }

    #[test]
    fn state_and_route_layout() {
        let pose = Pose2::new(10.0, -5.0, 0.3);
        let mut o = obs_with(pose, Vec::new());
        o.stop_sign_m = Some(2.0);
        o.speed = 0.0;
        let mut mem = EgoMemory::default();
        for k in 0..12 {
            o.time_s = 0.1 * k as f64;
            mem.update(&o);
        }
        for layout in Layout::ALL {
            let d = layout.obs_dim();
            let f = frame(layout, &o, &rig(0), &mem);
            assert_eq!(f.n_obs, layout.object_tokens, "no patches; the object tokens, all empty");
            for k in 0..layout.object_tokens {
                let t = &f.obs[k * d..(k + 1) * d];
                assert_eq!((t[66], t[130]), (1.0, 1.0), "an empty object token: class none, object flag");
                if layout.observer_fields {
                    assert_eq!(t[138 + k], 1.0, "its rank");
                }
                assert_eq!(t.iter().filter(|x| **x != 0.0).count(), 2 + usize::from(layout.observer_fields));
            }
        }
        let f = frame(Layout::V4, &o, &rig(0), &mem);
        assert_eq!(f.state.len(), Layout::V4.state_dim());
        assert_eq!(f.n_route, 10);
        assert_eq!(f.route.len(), 10 * ROUTE_DIM);
        // Stop sign seen, served after standing 1.1 s within 4 m of it.
        let base = POS + 2 + 2 + 5;
        assert_eq!(&f.state[base..base + 3], &[1.0, 0.05, 1.0]);
        // Route token 0: 4 m ahead along heading 0.3, in world coordinates.
        let w0 = pose.to_world(Vec2::new(4.0, 0.0));
        assert!((f.route[0] - (w0.x / 200.0) as f32).abs() < 1e-6);
        assert!((f.route[POS] - 0.3f32.cos()).abs() < 1e-5, "route direction in the world frame");
    }
}
