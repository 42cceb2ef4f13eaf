//! `laco run --record` and `laco render`: a recorded route replays exactly into frames and a
//! GIF showing the V2V deliveries; a damaged recording is named, not drawn.

mod common;
use common::laco;

#[test]
fn a_recorded_route_renders_to_frames_and_a_gif() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let out = laco().args(["run", "--scenario", "r09", "--comm", "perception", "--record"]).arg(&rec).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let route = rec.join("r09");
    for f in ["session.json", "ticks.jsonl", "v2v.jsonl"] {
        assert!(route.join(f).exists(), "{f}");
    }
    let ticks = std::fs::read_to_string(route.join("ticks.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(ticks.lines().next().unwrap()).unwrap();
    assert_eq!(first["cavs"].as_array().unwrap().len(), 2);
    assert!(first["cavs"][0]["control"].is_array() && first["cavs"][0]["pose"].is_array());
    // r09: V1, waiting on the cross street, sees the red-light runner while V0 cannot.
    let hazards = |l: &str, i: usize| serde_json::from_str::<serde_json::Value>(l).unwrap()["cavs"][i]["hazards"].as_u64().unwrap();
    assert!(ticks.lines().any(|l| hazards(l, 1) > 0 && hazards(l, 0) == 0), "a tick where only V1 detects the scenario's hazard");
    let v2v = std::fs::read_to_string(route.join("v2v.jsonl")).unwrap();
    assert!(v2v.lines().any(|l| l.contains("\"fate\":\"deliver\"")), "deliveries are recorded");

    let frames = dir.path().join("frames");
    let gif = dir.path().join("r09.gif");
    let out = laco().arg("render").arg(&route).arg("--frames").arg(&frames).arg("--gif").arg(&gif).args(["--every", "50"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let n = ticks.lines().count();
    let pngs = std::fs::read_dir(&frames).unwrap().count();
    assert_eq!(pngs, n.div_ceil(50), "a frame every 50 of {n} ticks");
    assert_eq!(&std::fs::read(&gif).unwrap()[..6], b"GIF89a");

    // A recording whose poses do not match the replay is refused with the tick named.
    let tampered: String = ticks
        .lines()
        .enumerate()
        .map(|(i, l)| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            if i == 10 {
                v["cavs"][0]["pose"][0] = serde_json::json!(v["cavs"][0]["pose"][0].as_f64().unwrap() + 1.0);
            }
            v.to_string() + "\n"
        })
        .collect();
    std::fs::write(route.join("ticks.jsonl"), tampered).unwrap();
    let out = laco().arg("render").arg(&route).arg("--frames").arg(&frames).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("tick 10"), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::write(route.join("ticks.jsonl"), "{not json\n").unwrap();
    let out = laco().arg("render").arg(&route).arg("--frames").arg(&frames).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("line 1"));
}
