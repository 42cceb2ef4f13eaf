//! The words of the driving model: its instruction and the templated scene description it
//! learns to produce (object description, scene analysis, intent, action reasoning, as in
//! the paper's reasoning prompt).
//!
//! Positions in a description are world coordinates (metres, rounded to 2 m) and headings
//! are compass directions, for the same reason the tokens are in the world frame: a text
//! received from another vehicle must mean the same to the receiver.
//!
//! ```text
//! objects : first pedestrian at 20 30 moving east 2 ; second vehicle at 52 -38 standing .
//! scene : junction ahead , light red 12 m . intent : pedestrian crossing our path .
//! action : stop for the light .
//! ```

use laco_sim::actors::{ActorClass, ObjectState};
use laco_sim::geom::Vec2;
use laco_sim::map::LightState;
use laco_sim::observation::{Command, Observation};

use crate::features::{EgoMemory, road_users, route_world};

/// At most this many objects are described (the nearest ones).
pub const MAX_OBJECTS: usize = 4;
const _: () = assert!(MAX_OBJECTS <= crate::features::OBJECT_TOKENS, "the model sees every object a description mentions");
/// Coordinates and distances are rounded to this many metres.
const GRID_M: f64 = 2.0;
/// The coordinate range the vocabulary covers, m.
const COORD_MAX: i32 = 240;

/// Each mentioned object is introduced by its rank (nearest first), which is also its object
/// token's rank (`features`): the word says which token the rest of the entry describes.
pub const ORDINALS: [&str; MAX_OBJECTS] = ["first", "second", "third", "fourth"];

/// The classes a description names.
pub const CLASS_WORDS: [&str; 3] = ["vehicle", "pedestrian", "cyclist"];

pub fn class_word(c: ActorClass) -> Option<&'static str> {
    match c {
        ActorClass::Vehicle => Some("vehicle"),
        ActorClass::Pedestrian => Some("pedestrian"),
        ActorClass::Cyclist => Some("cyclist"),
        ActorClass::Static => None,
    }
}

/// The instruction for a navigation command.
pub fn instruction(cmd: Command) -> &'static str {
    match cmd {
        Command::Follow => "follow the lane",
        Command::Left => "turn left at the junction",
        Command::Straight => "go straight at the junction",
        Command::Right => "turn right at the junction",
    }
}

const COMPASS: [&str; 8] = ["east", "northeast", "north", "northwest", "west", "southwest", "south", "southeast"];

fn compass(v: Vec2) -> &'static str {
    let a = v.y.atan2(v.x).rem_euclid(std::f64::consts::TAU);
    COMPASS[((a / (std::f64::consts::TAU / 8.0)).round() as usize) % 8]
}

fn grid(x: f64) -> i32 {
    let g = ((x / GRID_M).round() * GRID_M) as i32;
    g.clamp(-COORD_MAX, COORD_MAX)
}

/// The objects a description mentions: the nearest detected road users, nearest first.
/// (They are the first of the model's object tokens, `features::road_users`.)
pub fn mentioned(obs: &Observation) -> Vec<&ObjectState> {
    let mut v = road_users(obs);
    v.truncate(MAX_OBJECTS);
    v
}

/// What a road user seems to be about to do relative to the ego's route, if notable.
fn intent(o: &ObjectState, obs: &Observation, route: &[Vec2]) -> Option<&'static str> {
    class_word(o.class)?;
    let v = o.vel();
    if v.norm() > 0.5 {
        let crosses = (1..=6).any(|k| {
            let p = o.pos() + v * (0.5 * k as f64);
            route.iter().any(|w| (p - w).norm() < 2.5)
        });
        if crosses && route.iter().all(|w| (o.pos() - w).norm() > 2.0) {
            return Some("crossing our path");
        }
        let heading = obs.pose.forward();
        if v.normalize().dot(&heading) < -0.7 {
            return Some("oncoming");
        }
    }
    if route.iter().take(6).any(|w| (o.pos() - w).norm() < 2.5) {
        return Some(if v.norm() < 0.3 { "blocking our path" } else { "ahead in our lane" });
    }
    None
}

/// The action phrase for an expert's reason (see the expert's `reason` strings).
pub fn action_for(reason: &str) -> &'static str {
    match reason {
        "leader" => "follow the road user ahead",
        "crossing" => "yield to crossing traffic",
        "kerb" => "slow down for pedestrians at the kerb",
        "threat" => "slow down for a possible hazard",
        "light" => "stop for the light",
        "stop_sign" => "stop at the sign",
        "stop_priority" | "stop_busy" | "stop_exit" => "wait for right of way",
        "yield" => "wait for a gap in oncoming traffic",
        _ => "keep speed",
    }
}

/// The templated description of what `obs` shows, ending in the expert's `action` phrase.
pub fn describe(obs: &Observation, mem: &EgoMemory, action: &str) -> String {
    let route = route_world(obs);
    let objs = mentioned(obs);
    let mut s = String::from("objects :");
    if objs.is_empty() {
        s.push_str(" none");
    }
    for (k, o) in objs.iter().enumerate() {
        if k > 0 {
            s.push_str(" ;");
        }
        let p = o.pos();
        s.push_str(&format!(" {} {} at {} {}", ORDINALS[k], class_word(o.class).unwrap_or("object"), grid(p.x), grid(p.y)));
        if o.speed() < 0.3 {
            s.push_str(" standing");
        } else {
            s.push_str(&format!(" moving {} {}", compass(o.vel()), o.speed().round().min(20.0) as i32));
        }
        if o.hazard_lights {
            s.push_str(" with hazard lights");
        }
    }
    s.push_str(" . scene :");
    s.push_str(match obs.command {
        Command::Follow => " road ahead",
        _ => " junction ahead",
    });
    if let Some((state, d)) = mem.light(obs) {
        let w = match state {
            LightState::Red => "red",
            LightState::Yellow => "yellow",
            LightState::Green => "green",
        };
        s.push_str(&format!(" , light {w} {} m", grid(d.clamp(0.0, 60.0))));
    }
    if let Some(d) = obs.stop_sign_m {
        s.push_str(&format!(" , stop sign {} m", grid(d.clamp(0.0, 60.0))));
    }
    s.push_str(" . intent :");
    let intents: Vec<String> = objs
        .iter()
        .filter_map(|o| intent(o, obs, &route).map(|i| format!(" {} {i}", class_word(o.class).unwrap_or("object"))))
        .take(2)
        .collect();
    if intents.is_empty() {
        s.push_str(" none");
    } else {
        s.push_str(&intents.join(" ;"));
    }
    s.push_str(" . action : ");
    s.push_str(action);
    s.push_str(" .");
    s
}

/// Every word an instruction, a description or a context tag can contain.
pub fn vocabulary() -> Vec<String> {
    let mut words: Vec<String> = Vec::new();
    let mut add = |text: &str| {
        for w in text.split_whitespace() {
            if !words.iter().any(|x| x == w) {
                words.push(w.to_string());
            }
        }
    };
    for c in [Command::Follow, Command::Left, Command::Straight, Command::Right] {
        add(instruction(c));
    }
    add("objects : none ; at standing moving with hazard lights . scene road junction ahead , light red yellow green m stop sign intent");
    add("crossing our path oncoming blocking ahead in lane action agent");
    for c in ORDINALS.iter().chain(&CLASS_WORDS) {
        add(c);
    }
    for c in COMPASS {
        add(c);
    }
    for r in ["leader", "crossing", "kerb", "threat", "light", "stop_sign", "stop_priority", "yield", "cruise"] {
        add(action_for(r));
    }
    for n in -COORD_MAX..=COORD_MAX {
        add(&n.to_string());
    }
    words
}

#[cfg(test)]
mod tests {
    use super::*;
    use laco_model::vla::Vocab;

    #[test]
    fn every_template_word_is_in_the_vocabulary() {
        let vocab = Vocab::new(&vocabulary()).unwrap();
        let texts = [
            describe_fixture(),
            instruction(Command::Right).to_string(),
            format!("agent 1 : {}", action_for("stop_busy")),
        ];
        for t in texts {
            for w in t.split_whitespace() {
                assert!(vocab.id(w).is_some(), "`{w}` of `{t}` is not in the vocabulary");
            }
        }
        assert!(vocab.len() < 600, "{}", vocab.len());
    }

    fn describe_fixture() -> String {
        use laco_sim::actors::ActorRef;
        use laco_sim::geom::Pose2;
        let mut obs = crate::features::tests_support::observation(Pose2::new(0.0, 0.0, 0.0));
        let walker = ObjectState {
            id: ActorRef::Walker(3),
            class: ActorClass::Pedestrian,
            pose: Pose2::new(12.0, 6.0, -1.57),
            velocity: [0.0, -1.5],
            size: [0.5, 0.5],
            lane: None,
            intent: None,
            hazard_lights: false,
            waiting_since: None,
            threat: None,
        };
        let car = ObjectState { id: ActorRef::Vehicle(1), class: ActorClass::Vehicle, pose: Pose2::new(30.3, 3.5, std::f64::consts::PI), velocity: [-6.0, 0.0], size: [4.5, 1.9], ..walker };
        obs.sensor.detections = vec![car, walker];
        obs.stop_sign_m = Some(17.0);
        let text = describe(&obs, &EgoMemory::default(), action_for("crossing"));
        assert_eq!(
            text,
            "objects : first pedestrian at 12 6 moving south 2 ; second vehicle at 30 4 moving west 6 . scene : road ahead , stop sign 18 m . \
             intent : pedestrian crossing our path ; vehicle oncoming . action : yield to crossing traffic ."
        );
        text
    }
}
