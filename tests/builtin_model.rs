//! The shipped driving model (crates/laco-model/weights/, compiled into the binary): it
//! drives ego-only through the multi-process runtime about as well as the rule-based
//! sensor expert, and it describes scenes it never saw in training.

use std::process::Command;

use serde_json::Value;

fn laco_json(args: &[&str]) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_laco")).args(args).arg("--json").output().expect("laco runs");
    assert!(out.status.success(), "laco {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

struct Route {
    name: String,
    hidden: bool,
    ds: f64,
    rc: f64,
}

/// Per route, the mean DS and RC over its vehicles.
fn routes(v: &Value) -> Vec<Route> {
    v["routes"]
        .as_array()
        .expect("routes")
        .iter()
        .map(|r| {
            let vs = r["vehicles"].as_array().expect("vehicles");
            let mean = |k: &str| vs.iter().map(|x| x[k].as_f64().expect("a number")).sum::<f64>() / vs.len() as f64;
            Route { name: r["route"].as_str().unwrap_or("?").to_string(), hidden: r["hidden_hazard"].as_bool().expect("hidden_hazard"), ds: mean("ds"), rc: mean("rc") }
        })
        .collect()
}

fn mean(rs: &[&Route], f: impl Fn(&Route) -> f64) -> f64 {
    rs.iter().map(|r| f(r)).sum::<f64>() / rs.len().max(1) as f64
}

#[test]
fn the_built_in_model_drives_the_quick_suite_ego_only() {
    // The default driver of `laco run --comm noncollab` is the built-in model.
    let model = routes(&laco_json(&["run", "--suite", "quick", "--comm", "noncollab"]));
    let sensor = routes(&laco_json(&["run", "--suite", "quick", "--comm", "noncollab", "--driver", "sensor"]));
    assert_eq!(model.len(), 10);
    let table: Vec<String> = model.iter().zip(&sensor).map(|(m, s)| format!("{} ds {:.1}/{:.1} rc {:.1}", m.name, m.ds, s.ds, m.rc)).collect();
    let all_m: Vec<&Route> = model.iter().collect();
    let all_s: Vec<&Route> = sensor.iter().collect();
    let (dm, ds) = (mean(&all_m, |r| r.ds), mean(&all_s, |r| r.ds));
    assert!(dm >= 0.7 * ds, "model DS {dm:.2} < 70 % of the sensor expert's {ds:.2}: {table:?}");
    let open: Vec<&Route> = model.iter().filter(|r| !r.hidden).collect();
    assert!(!open.is_empty());
    let rc = mean(&open, |r| r.rc);
    assert!(rc >= 70.0, "RC on routes without hidden hazards {rc:.2} < 70: {table:?}");
}

#[test]
fn the_built_in_model_describes_held_out_scenes() {
    // The quick suite's routes are not trained on, and seed 7 is an evaluation seed
    // (training used seeds from 1000 on): these scenes were never seen.
    let v = laco_json(&["model", "describe", "--suite", "quick", "--seed", "7"]);
    let recall = v["recall"].as_array().expect("recall per class");
    assert_eq!(recall.len(), 3, "vehicle, pedestrian, cyclist");
    let mut mentioned_total = 0;
    for c in recall {
        let (named, mentioned) = (c["named"].as_u64().expect("named"), c["mentioned"].as_u64().expect("mentioned"));
        mentioned_total += mentioned;
        if mentioned > 0 {
            let r = named as f64 / mentioned as f64;
            assert!(r >= 0.8, "{}: named {named} of {mentioned} ({:.1} %)", c["class"], 100.0 * r);
        }
    }
    let vehicles = recall.iter().find(|c| c["class"] == "vehicle").expect("vehicle class");
    assert!(vehicles["mentioned"].as_u64().unwrap_or(0) >= 20, "enough vehicles to judge: {vehicles}");
    assert!(mentioned_total >= 40, "enough objects to judge: {recall:?}");
    // Naming objects that are not there does not count: of the class words the model
    // generates, at least 80 % match an object the template mentions (precision), and every
    // description is non-empty text of known words.
    let (mut said, mut right) = (0usize, 0usize);
    for s in v["scenes"].as_array().expect("scenes") {
        let g = s["generated"].as_str().expect("generated text");
        let t = s["template"].as_str().expect("template text");
        assert!(!g.trim().is_empty() && !g.contains("<unk>"), "{g:?}");
        for class in ["vehicle", "pedestrian", "cyclist"] {
            let count = |text: &str| text.split_whitespace().filter(|w| *w == class).count();
            said += count(g);
            right += count(g).min(count(t));
        }
    }
    assert!(right as f64 >= 0.8 * said as f64, "precision {right} of {said} class words");
}
