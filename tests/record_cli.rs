//! `laco run --record` and `laco render`: a recorded route replays exactly into frames and a
//! GIF showing the V2V deliveries; a damaged recording is named, not drawn; every route is
//! also one MCAP file with Foxglove's schemas.

mod common;
use common::laco;

#[test]
fn a_recorded_route_renders_to_frames_and_a_gif() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let out = laco().args(["run", "--scenario", "r09", "--comm", "perception", "--record-jsonl", "--record"]).arg(&rec).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let route = rec.join("r09");
    assert!(rec.join("r09.mcap").exists());
    // Without --record-jsonl the MCAP file is all that stays.
    let only = dir.path().join("only");
    let out = laco().args(["run", "--scenario", "r09", "--comm", "noncollab", "--record"]).arg(&only).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let left: Vec<_> = std::fs::read_dir(&only).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert_eq!(left, ["r09.mcap"]);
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

#[test]
fn a_recorded_route_is_one_mcap_file_with_foxglove_schemas() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let out = laco().args(["run", "--scenario", "r09", "--comm", "perception", "--json", "--deterministic", "--record-jsonl", "--record"]).arg(&rec).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ticks: Vec<serde_json::Value> = std::fs::read_to_string(rec.join("r09/ticks.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let v2v_lines = std::fs::read_to_string(rec.join("r09/v2v.jsonl")).unwrap().lines().count();
    let bytes = std::fs::read(rec.join("r09.mcap")).unwrap();

    let mut counts = std::collections::BTreeMap::<String, usize>::new();
    let mut schemas = std::collections::BTreeMap::<String, (String, String, String)>::new();
    let mut poses: std::collections::BTreeMap<String, Vec<serde_json::Value>> = Default::default();
    let mut score = None;
    let mut scene = Vec::new();
    let mut others: std::collections::BTreeMap<String, Vec<serde_json::Value>> = Default::default();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().expect("every channel has a schema");
        schemas.insert(m.channel.topic.clone(), (schema.name.clone(), schema.encoding.clone(), m.channel.message_encoding.clone()));
        *counts.entry(m.channel.topic.clone()).or_default() += 1;
        let body: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        if m.channel.topic.ends_with("/decision") || m.channel.topic.ends_with("/comm") {
            others.entry(m.channel.topic.clone()).or_default().push(body);
        } else if m.channel.topic.ends_with("/pose") {
            poses.entry(m.channel.topic.clone()).or_default().push(body);
        } else if m.channel.topic == "/score" {
            score = Some(body);
        } else if m.channel.topic == "/scene" {
            scene.push(body);
        }
    }
    // Decisions and receive counters: one per tick a vehicle drives.
    let active = |v: usize| ticks.iter().filter(|t| t["cavs"][v]["active"] == true).count();
    assert!(active(0) > 100 && active(1) > 100);
    let expect = [
        ("/scene", "foxglove.SceneUpdate", ticks.len() + 1),
        ("/tf", "foxglove.FrameTransforms", ticks.len()),
        ("/cav0/pose", "foxglove.PoseInFrame", ticks.len()),
        ("/cav1/pose", "foxglove.PoseInFrame", ticks.len()),
        ("/cav0/state", "laco.CavState", ticks.len()),
        ("/cav1/state", "laco.CavState", ticks.len()),
        ("/cav0/decision", "laco.Decision", active(0)),
        ("/cav1/decision", "laco.Decision", active(1)),
        ("/cav0/comm", "laco.CommCounters", active(0)),
        ("/cav1/comm", "laco.CommCounters", active(1)),
        ("/v2v", "laco.V2vEvent", v2v_lines),
        ("/score", "laco.RouteScore", 1),
    ];
    assert_eq!(schemas.len(), expect.len(), "{schemas:?}");
    for (topic, schema, n) in expect {
        assert_eq!(schemas[topic], (schema.to_string(), "jsonschema".to_string(), "json".to_string()), "{topic}");
        assert_eq!(counts[topic], n, "{topic}: messages");
    }
    assert!(v2v_lines > 0);
    // The first and the last pose of each vehicle are the run's.
    for v in 0..2 {
        let recorded = &poses[&format!("/cav{v}/pose")];
        for (pose, tick) in [(&recorded[0], &ticks[0]), (recorded.last().unwrap(), ticks.last().unwrap())] {
            let p = &tick["cavs"][v]["pose"];
            assert_eq!(pose["frame_id"], "map");
            assert_eq!(pose["pose"]["position"]["x"].as_f64(), p[0].as_f64());
            assert_eq!(pose["pose"]["position"]["y"].as_f64(), p[1].as_f64());
            let yaw = 2.0 * pose["pose"]["orientation"]["z"].as_f64().unwrap().atan2(pose["pose"]["orientation"]["w"].as_f64().unwrap());
            let d = (yaw - p[2].as_f64().unwrap()).rem_euclid(std::f64::consts::TAU);
            assert!(d.min(std::f64::consts::TAU - d) < 1e-9, "vehicle {v}: yaw {yaw} against {p}");
        }
    }
    // The scene: the map first and kept, then per tick every road user near the vehicles as a
    // box, the scenario's hazard (r09's red-light runner) in red, and V2V deliveries as lines.
    let entity = |k: usize| &scene[k]["entities"][0];
    assert_eq!(entity(0)["id"], "map");
    assert!(entity(0)["lines"].as_array().unwrap().len() > 50 && !entity(0)["cubes"].as_array().unwrap().is_empty(), "lanes, crosswalks, buildings");
    let stop_lines = entity(0)["lines"].as_array().unwrap().iter().filter(|l| l["thickness"].as_f64() == Some(0.4) && l["points"].as_array().unwrap().len() == 2).count();
    assert!(stop_lines >= 8, "a stop line across every lane entering a junction: {stop_lines}");
    let boxes = |k: usize| entity(k)["cubes"].as_array().unwrap().len();
    assert!((1..scene.len()).all(|k| entity(k)["id"] == "road users" && boxes(k) >= 2), "both vehicles at every tick");
    let objects_at = |k: usize| ticks[k - 1]["objects"].as_array().unwrap().len();
    assert!((1..scene.len()).all(|k| boxes(k) == objects_at(k) + 2), "a box per recorded road user and vehicle");
    let red = |c: &serde_json::Value| c["color"]["r"].as_f64() == Some(0.9) && c["color"]["g"].as_f64() == Some(0.1);
    assert!((1..scene.len()).any(|k| entity(k)["cubes"].as_array().unwrap().iter().any(red)), "the hazard in red");
    // Each driving vehicle's sensor coverage (a fan per camera), then the V2V messages.
    let session: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(rec.join("r09/session.json")).unwrap()).unwrap();
    let cameras = session["episode"]["rig"]["cameras"].as_array().unwrap().len();
    let driving_at = |k: usize| ticks[k - 1]["cavs"].as_array().unwrap().iter().filter(|c| c["active"] == true).count();
    let lines = |k: usize| entity(k)["lines"].as_array().unwrap().len();
    assert!(cameras > 0 && (1..scene.len()).all(|k| lines(k) >= driving_at(k) * cameras), "every driving vehicle's coverage");
    assert!((1..scene.len()).any(|k| lines(k) > driving_at(k) * cameras), "V2V messages as lines");
    // The sensor expert says what it decided; perception sharing counts what it fused.
    let first = &others["/cav0/decision"][0];
    assert_eq!(first, &ticks[0]["cavs"][0]["decision"], "the decision recorded is the agent's");
    assert!(first["v_des"].as_f64().is_some_and(|v| v > 0.0) && first.get("stop_m").is_some(), "{first}");
    let last = others["/cav1/comm"].last().unwrap();
    assert!(last["accepted"].as_u64().is_some_and(|n| n > 0) && last["rejected"] == 0, "{last}");
    // The score is the route's, as the run reported it.
    let score = score.unwrap();
    for v in 0..2 {
        assert_eq!(score["vehicles"][v]["ds"], report["routes"][0]["vehicles"][v]["ds"], "vehicle {v}");
    }
    // laco render draws from the MCAP file exactly what it draws from the folder.
    let frames = |from: &std::path::Path, to: &str| {
        let dir_out = dir.path().join(to);
        let out = laco().arg("render").arg(from).arg("--frames").arg(&dir_out).args(["--every", "40"]).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let mut files: Vec<_> = std::fs::read_dir(&dir_out).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        files.iter().map(|f| std::fs::read(f).unwrap()).collect::<Vec<_>>()
    };
    let from_mcap = frames(&rec.join("r09.mcap"), "from-mcap");
    assert_eq!(from_mcap.len(), ticks.len().div_ceil(40));
    assert!(from_mcap == frames(&rec.join("r09"), "from-folder"), "the same frames");
    // A cut file is named, not drawn.
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = laco().arg("render").arg(&cut).arg("--frames").arg(dir.path().join("x")).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("cut.mcap"), "{}", String::from_utf8_lossy(&out.stderr));
    // The session rides along, and the route is named in the file's metadata.
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert_eq!(summary.attachment_indexes.iter().map(|a| a.name.as_str()).collect::<Vec<_>>(), ["session.json"]);
    assert_eq!(summary.metadata_indexes.iter().map(|m| m.name.as_str()).collect::<Vec<_>>(), ["laco"]);
}
