//! `laco run --live`: a route served on a Foxglove WebSocket while it runs. A client that
//! speaks Foxglove's protocol gets the server's info, the recording's channels, and, on
//! its subscriptions, poses, decisions and the scene (the map first) as binary message
//! frames; the run's results are those of the same run without a viewer.

mod common;
use common::laco;

use std::io::{BufRead, BufReader};
use std::process::Stdio;
use std::time::{Duration, Instant};

use tungstenite::client::IntoClientRequest;

#[test]
fn a_live_route_streams_the_recordings_channels_to_a_foxglove_client() {
    let mut child = laco()
        .args(["run", "--scenario", "r09", "--comm", "perception", "--json", "--deterministic", "--live", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The address it listens on, from its first lines on stderr.
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut addr = None;
    let mut line = String::new();
    while addr.is_none() && err.read_line(&mut line).unwrap() > 0 {
        addr = line.split("ws://").nth(1).and_then(|r| r.split_whitespace().next()).map(str::to_string);
        line.clear();
    }
    let addr = addr.expect("the server's address on stderr");
    assert!(addr.starts_with("127.0.0.1:"), "{addr}");
    std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));

    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().unwrap());
    let (mut ws, resp) = tungstenite::connect(req).unwrap();
    assert_eq!(resp.headers().get("Sec-WebSocket-Protocol").and_then(|v| v.to_str().ok()), Some("foxglove.websocket.v1"));
    let mut channels = std::collections::BTreeMap::<String, (u64, String)>::new();
    let mut subscribed = false;
    let mut got = std::collections::BTreeMap::<u32, Vec<serde_json::Value>>::new();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(60) {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(e) => {
                eprintln!("the connection ended: {e}");
                break;
            }
        };
        match msg {
            tungstenite::Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(&t).unwrap();
                match v["op"].as_str() {
                    Some("serverInfo") => assert_eq!(v["supportedEncodings"][0], "json"),
                    Some("advertise") => {
                        for c in v["channels"].as_array().unwrap() {
                            assert_eq!((c["encoding"].as_str(), c["schemaEncoding"].as_str()), (Some("json"), Some("jsonschema")));
                            channels.insert(c["topic"].as_str().unwrap().to_string(), (c["id"].as_u64().unwrap(), c["schemaName"].as_str().unwrap().to_string()));
                        }
                    }
                    _ => {}
                }
            }
            tungstenite::Message::Binary(b) => {
                assert_eq!(b[0], 1, "a message data frame");
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                let body: serde_json::Value = serde_json::from_slice(&b[13..]).unwrap();
                got.entry(sub).or_default().push(body);
                if got.get(&2).is_some_and(|v| v.len() >= 50) && got.get(&3).is_some_and(|v| v.len() >= 50) {
                    break;
                }
            }
            tungstenite::Message::Close(_) => break,
            _ => {}
        }
        if !subscribed && channels.contains_key("/cav0/decision") {
            // Subscription ids 1, 2, 3 for the scene, V0's pose and V0's decision.
            let subs: Vec<serde_json::Value> = ["/scene", "/cav0/pose", "/cav0/decision"].iter().enumerate().map(|(k, t)| serde_json::json!({"id": k + 1, "channelId": channels[*t].0})).collect();
            ws.send(tungstenite::Message::text(serde_json::json!({"op": "subscribe", "subscriptions": subs}).to_string())).unwrap();
            subscribed = true;
        }
    }
    for (topic, schema) in [("/scene", "foxglove.SceneUpdate"), ("/tf", "foxglove.FrameTransforms"), ("/cav0/pose", "foxglove.PoseInFrame"), ("/cav1/state", "laco.CavState"), ("/cav0/decision", "laco.Decision"), ("/cav1/comm", "laco.CommCounters"), ("/v2v", "laco.V2vEvent")] {
        assert_eq!(channels.get(topic).map(|c| c.1.as_str()), Some(schema), "{topic}");
    }
    let scene = &got[&1];
    assert_eq!(scene[0]["entities"][0]["id"], "map", "a new /scene subscriber gets the map first");
    assert!(scene.len() > 1 && scene[1]["entities"][0]["id"] == "road users");
    let pose = &got[&2];
    assert!(pose.len() >= 50 && pose.iter().all(|p| p["frame_id"] == "map" && p["pose"]["position"]["x"].is_f64()), "{}", pose[0]);
    assert!(got[&3].iter().all(|d| d["v_des"].is_f64()), "{}", got[&3][0]);
    drop(ws);
    // The run goes on without its viewer and reports what a run without --live reports.
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let plain = laco().args(["run", "--scenario", "r09", "--comm", "perception", "--json", "--deterministic"]).output().unwrap();
    assert!(plain.status.success());
    assert_eq!(String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&plain.stdout));
}

#[test]
fn a_live_address_that_cannot_be_served_is_named() {
    let out = laco().args(["run", "--scenario", "r09", "--comm", "noncollab", "--live", "not-an-address"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--live not-an-address") && !err.contains("panicked"), "{err}");
}
