//! `laco bench collab`: the open-loop collaboration check on the smoke suite (its r00
//! hides a walker behind a kiosk from the vehicle it threatens): moments are found, every
//! mode is scored, and the caution tally says where the knowledge of the walker comes
//! from. Bad options are named.

use serde_json::Value;

mod common;
use common::laco;

#[test]
fn bench_collab_scores_every_mode_and_tallies_where_caution_comes_from() {
    let out = laco().args(["bench", "collab", "--suite", "smoke", "--seeds", "3", "--threads", "1", "--json"]).output().expect("laco runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let moments = v["moments"].as_u64().unwrap();
    assert!(moments > 0, "{v}");
    assert_eq!(v["routes_with_moments"], serde_json::json!(["r00"]));
    let modes: Vec<&str> = v["modes"].as_array().unwrap().iter().map(|m| m["mode"].as_str().unwrap()).collect();
    assert_eq!(modes, ["noncollab", "perception", "language", "visual", "naive-kv", "laco"]);
    for m in v["modes"].as_array().unwrap() {
        for k in ["brake_recall", "shared_brake_recall", "collab_brake_recall", "false_brakes"] {
            let x = m[k].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&x), "{k} = {x} in {m}");
        }
        assert_eq!(m["moments"].as_u64(), Some(moments));
    }
    // At the ticks where only the shared detections make the sensor expert cautious, the
    // walker is one the vehicle remembers of them; the collaborator no longer detects it,
    // so its v10 tokens do not hold it and its v11 tokens (what it remembers) do.
    let c = &v["caution_sources"];
    let n = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("{k} missing in {c}"));
    assert!(n("ticks") > 0 && n("walker_known") == n("ticks"), "{c}");
    assert!(n("walker_shared_now") <= n("walker_known") && n("walker_in_sender_tokens_v10") < n("walker_in_sender_tokens_v11"), "{c}");
    assert!(n("walker_in_sender_tokens_v11") <= n("walker_known"), "{c}");
}

#[test]
fn bench_collab_names_bad_options() {
    for (args, says) in [
        (vec!["--suite", "smoke", "--seeds", ""], "--seeds"),
        (vec!["--suite", "no-such-suite", "--seeds", "3"], "no-such-suite"),
        (vec!["--suite", "smoke", "--seeds", "3", "--chsa-ratio", "0"], "ratio"),
    ] {
        let out = laco().args(["bench", "collab"]).args(&args).output().expect("laco runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(says), "{args:?}: {err}");
    }
}
