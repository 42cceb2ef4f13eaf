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
//! scene : junction ahead , light red 12 m , traffic 3 vehicles 1 pedestrian , risk high .
//! intent : first pedestrian crossing our path ; second vehicle clear of our path .
//! action : stop for the light because light red 12 m .
//! ```

use laco_sim::actors::{ActorClass, ObjectState};
use laco_sim::geom::Vec2;
use laco_sim::map::LightState;
use laco_sim::observation::{Command, Observation};

use crate::features::{EgoMemory, Layout, route_world};

/// At most this many objects are described (the nearest ones): one per description slot
/// of the layouts that have them.
pub const MAX_OBJECTS: usize = crate::features::DESCRIBE_SLOTS;
/// Coordinates and distances are rounded to this many metres.
const GRID_M: f64 = 2.0;
/// The coordinate range the vocabulary covers, m.
const COORD_MAX: i32 = 240;

/// Each mentioned object is introduced by its rank (nearest first), which is also its object
/// token's rank (`features`): the word says which token the rest of the entry describes.
pub const ORDINALS: [&str; MAX_OBJECTS] = ["first", "second", "third", "fourth", "fifth", "sixth"];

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

/// The objects a description in `layout` mentions: the nearest road users the ego's
/// object tokens list, nearest first (the first of [`Layout::object_users`], so the k-th
/// mentioned object is the k-th object token: this tick's detections, or in a layout with
/// remembered objects what the ego knows).
pub fn mentioned(layout: Layout, obs: &Observation, mem: &EgoMemory) -> Vec<ObjectState> {
    let mut v = layout.users(obs, mem);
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

/// How risky the scene looks to the ego (the "potential risks" of the scene analysis).
fn risk(intents: &[Option<&'static str>], light: Option<LightState>, stop_sign: bool) -> &'static str {
    if intents.iter().any(|i| matches!(i, Some("crossing our path" | "blocking our path"))) {
        "high"
    } else if intents.iter().any(|i| i.is_some()) || matches!(light, Some(LightState::Red | LightState::Yellow)) || stop_sign {
        "medium"
    } else {
        "low"
    }
}

/// "3 vehicles 1 pedestrian": every road user of `users` by class (the traffic conditions).
fn traffic(users: &[ObjectState]) -> String {
    let mut parts = Vec::new();
    for (class, word) in [(ActorClass::Vehicle, "vehicle"), (ActorClass::Pedestrian, "pedestrian"), (ActorClass::Cyclist, "cyclist")] {
        let n = users.iter().filter(|o| o.class == class).count();
        if n > 0 {
            parts.push(format!("{} {word}{}", n.min(COORD_MAX as usize), if n == 1 { "" } else { "s" }));
        }
    }
    if parts.is_empty() { "none".into() } else { parts.join(" ") }
}

/// Why the expert's `reason` calls for its action, naming the object behind it when one of
/// the mentioned objects fits (by its ordinal, as in the object list).
fn because(reason: &str, named: &[(usize, &'static str, Option<&'static str>)], light: Option<(LightState, f64)>, stop_sign_m: Option<f64>) -> String {
    let object_with = |wanted: &[&str]| named.iter().find(|(_, _, i)| i.is_some_and(|i| wanted.contains(&i)));
    let name = |&(k, class, intent): &(usize, &'static str, Option<&'static str>)| object_intent(k, class, intent);
    match reason {
        "light" => match light {
            Some((state, d)) => format!("light {} {} m", light_word(state), grid(d.clamp(0.0, 60.0))),
            None => "the light".into(),
        },
        "stop_sign" => match stop_sign_m {
            Some(d) => format!("stop sign {} m", grid(d.clamp(0.0, 60.0))),
            None => "of the stop sign".into(),
        },
        "leader" => object_with(&["ahead in our lane", "blocking our path"]).map(name).unwrap_or_else(|| "a road user is ahead".into()),
        "crossing" | "threat" => object_with(&["crossing our path"]).map(name).unwrap_or_else(|| "traffic may cross our path".into()),
        "kerb" => named.iter().find(|(_, c, _)| *c == "pedestrian").map(|(k, _, _)| format!("{} pedestrian near our path", ORDINALS[*k])).unwrap_or_else(|| "pedestrians at the kerb".into()),
        "yield" => object_with(&["oncoming"]).map(name).unwrap_or_else(|| "oncoming traffic has priority".into()),
        "stop_priority" | "stop_busy" | "stop_exit" => "another road user has priority".into(),
        _ => "our path is clear".into(),
    }
}

/// "second vehicle oncoming": a mentioned object by its rank and class, with its intent.
fn object_intent(rank: usize, class: &str, intent: Option<&str>) -> String {
    format!("{} {class} {}", ORDINALS[rank], intent.unwrap_or("clear of our path"))
}

fn light_word(state: LightState) -> &'static str {
    match state {
        LightState::Red => "red",
        LightState::Yellow => "yellow",
        LightState::Green => "green",
    }
}

/// The templated description of what `obs` shows, after the paper's reasoning prompt: the
/// objects (type, position, motion), the scene (road structure, traffic, risk), every
/// mentioned object's intent, and the action with its reason (`reason` is the expert's).
/// The objects and the traffic are the road users of `layout`'s object tokens
/// ([`Layout::users`]): for a layout without remembered objects, this tick's detections.
pub fn describe(layout: Layout, obs: &Observation, mem: &EgoMemory, reason: &str) -> String {
    let route = route_world(obs);
    let users = layout.users(obs, mem);
    // The first of them, as `mentioned` lists them (the users are sorted once).
    let objs = &users[..users.len().min(MAX_OBJECTS)];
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
    let intents: Vec<Option<&'static str>> = objs.iter().map(|o| intent(o, obs, &route)).collect();
    let light = mem.light(obs);
    s.push_str(" . scene :");
    s.push_str(match obs.command {
        Command::Follow => " road ahead",
        _ => " junction ahead",
    });
    if let Some((state, d)) = light {
        s.push_str(&format!(" , light {} {} m", light_word(state), grid(d.clamp(0.0, 60.0))));
    }
    if let Some(d) = obs.stop_sign_m {
        s.push_str(&format!(" , stop sign {} m", grid(d.clamp(0.0, 60.0))));
    }
    s.push_str(&format!(" , traffic {} , risk {}", traffic(&users), risk(&intents, light.map(|l| l.0), obs.stop_sign_m.is_some())));
    s.push_str(" . intent :");
    let named: Vec<(usize, &'static str, Option<&'static str>)> =
        objs.iter().zip(&intents).enumerate().map(|(k, (o, &i))| (k, class_word(o.class).unwrap_or("object"), i)).collect();
    if named.is_empty() {
        s.push_str(" none");
    }
    for (k, class, i) in &named {
        if *k > 0 {
            s.push_str(" ;");
        }
        s.push_str(&format!(" {}", object_intent(*k, class, *i)));
    }
    s.push_str(" . action : ");
    s.push_str(action_for(reason));
    s.push_str(" because ");
    s.push_str(&because(reason, &named, light, obs.stop_sign_m));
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
    add("traffic vehicles pedestrians cyclists risk low medium high clear of near because the a is may cross another has priority");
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

    #[test]
    fn every_reason_explains_itself_in_vocabulary_words() {
        use laco_sim::geom::Pose2;
        let vocab = Vocab::new(&vocabulary()).unwrap();
        let empty = crate::features::tests_support::observation(Pose2::new(0.0, 0.0, 0.0));
        let reasons = ["leader", "crossing", "kerb", "threat", "light", "stop_sign", "stop_priority", "stop_busy", "stop_exit", "yield", "cruise"];
        let mut seen = std::collections::HashSet::new();
        for r in reasons {
            let t = describe(Layout::V3, &empty, &EgoMemory::default(), r);
            let why = t.split(" because ").nth(1).unwrap_or_else(|| panic!("no reason in `{t}`"));
            assert!(why.ends_with(" ."), "{t}");
            assert!(why.split_whitespace().count() >= 2, "{t}");
            seen.insert(why.to_string());
            for w in t.split_whitespace() {
                assert!(vocab.id(w).is_some(), "`{w}` of `{t}` is not in the vocabulary");
            }
        }
        // Without objects each family of reasons has its own explanation.
        assert!(seen.len() >= 7, "{seen:?}");
        assert!(describe(Layout::V3, &empty, &EgoMemory::default(), "cruise").contains("objects : none . scene : road ahead , traffic none , risk low . intent : none ."));
    }

    #[test]
    fn a_layout_with_remembered_objects_describes_its_object_tokens_in_their_order() {
        use laco_sim::actors::ActorRef;
        use laco_sim::geom::Pose2;
        let mut obs = crate::features::tests_support::observation(Pose2::new(0.0, 0.0, 0.0));
        let walker = ObjectState { kerb_m: Some(1.0), ..walker_3(Pose2::new(20.0, 6.0, 0.0), [0.0, 0.0]) };
        let car = ObjectState { id: ActorRef::Vehicle(1), class: ActorClass::Vehicle, pose: Pose2::new(30.0, -3.5, 0.0), size: [4.5, 1.9], kerb_m: None, ..walker };
        obs.sensor.detections = vec![walker, car];
        let mut mem = EgoMemory::default();
        mem.update(&obs);
        // A second later the walker is hidden (remembered, it stands) and the car still seen.
        obs.time_s = 1.0;
        obs.sensor.detections = vec![car];
        mem.update(&obs);
        let ids = |l: Layout| mentioned(l, &obs, &mem).iter().map(|o| o.id).collect::<Vec<_>>();
        assert_eq!(ids(Layout::V10), vec![car.id], "this tick's detections only");
        assert_eq!(ids(Layout::V11), vec![walker.id, car.id], "what the ego knows, nearest first");
        // The k-th mentioned object is the k-th object token.
        let tokens: Vec<ActorRef> = Layout::V11.object_users(&obs, &mem).iter().map(|o| o.id).collect();
        assert_eq!(ids(Layout::V11), tokens);
        let v11 = describe(Layout::V11, &obs, &mem, "kerb");
        assert!(v11.starts_with("objects : first pedestrian at 20 6 standing ; second vehicle at 30 -4 standing ."), "{v11}");
        assert!(v11.contains("traffic 1 vehicle 1 pedestrian"), "{v11}");
        assert!(v11.ends_with("because first pedestrian near our path ."), "{v11}");
        let v10 = describe(Layout::V10, &obs, &mem, "kerb");
        assert!(v10.starts_with("objects : first vehicle at 30 -4 standing ."), "{v10}");
    }

    /// Pedestrian `Walker(3)` at `pose`, moving at `velocity`.
    fn walker_3(pose: laco_sim::geom::Pose2, velocity: [f64; 2]) -> ObjectState {
        ObjectState {
            id: laco_sim::actors::ActorRef::Walker(3),
            class: ActorClass::Pedestrian,
            pose,
            velocity,
            size: [0.5, 0.5],
            lane: None,
            intent: None,
            hazard_lights: false,
            waiting_since: None,
            threat: None,
            kerb_m: None,
        }
    }

    fn describe_fixture() -> String {
        use laco_sim::actors::ActorRef;
        use laco_sim::geom::Pose2;
        let mut obs = crate::features::tests_support::observation(Pose2::new(0.0, 0.0, 0.0));
        let walker = walker_3(Pose2::new(12.0, 6.0, -1.57), [0.0, -1.5]);
        let car = ObjectState { id: ActorRef::Vehicle(1), class: ActorClass::Vehicle, pose: Pose2::new(30.3, 3.5, std::f64::consts::PI), velocity: [-6.0, 0.0], size: [4.5, 1.9], ..walker };
        obs.sensor.detections = vec![car, walker];
        obs.stop_sign_m = Some(17.0);
        let text = describe(Layout::V3, &obs, &EgoMemory::default(), "crossing");
        assert_eq!(
            text,
            "objects : first pedestrian at 12 6 moving south 2 ; second vehicle at 30 4 moving west 6 . \
             scene : road ahead , stop sign 18 m , traffic 1 vehicle 1 pedestrian , risk high . \
             intent : first pedestrian crossing our path ; second vehicle oncoming . \
             action : yield to crossing traffic because first pedestrian crossing our path ."
        );
        text
    }
}
