//! The multi-process runtime end to end: `laco run` spawns the simulator and one agent per
//! vehicle, enforces the channel, survives faults, and leaves nothing in /dev/shm. Every run
//! has its own iceoryx2 prefix, so these tests run in parallel.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;

mod common;
use common::{laco, run_json};

/// Files iceoryx2 left for a run prefix (none may stay).
fn leftovers(run_id: &str) -> Vec<PathBuf> {
    common::iceoryx2_files(&format!("{run_id}."))
}

/// The process directory (session, logs) of each route of a run without `--out`.
fn run_dirs(v: &Value) -> Vec<PathBuf> {
    v["routes"].as_array().expect("routes").iter().map(|r| std::env::temp_dir().join("laco-runs").join(r["run_id"].as_str().expect("run id"))).collect()
}

fn vehicles(v: &Value) -> Vec<&Value> {
    v["routes"].as_array().expect("routes").iter().flat_map(|r| r["vehicles"].as_array().expect("vehicles").iter()).collect()
}

fn assert_clean(v: &Value) {
    for r in v["routes"].as_array().expect("routes") {
        let id = r["run_id"].as_str().expect("run id");
        assert!(leftovers(id).is_empty(), "left behind: {:?}", leftovers(id));
    }
}

#[test]
fn two_four_and_eight_vehicles_complete_a_scenario() {
    for n in ["2", "4", "8"] {
        let v = run_json(&["--scenario", "r09", "--vehicles", n]);
        let vs = vehicles(&v);
        assert_eq!(vs.len(), n.parse::<usize>().unwrap());
        for veh in &vs {
            let t = veh["termination"].as_str().unwrap();
            assert!(t != "agent_crashed" && t != "comm_timeout", "{n} vehicles: {t}");
            assert!(veh["rc"].as_f64().unwrap() > 0.0);
            assert!(veh["comm"]["sent"].as_u64().unwrap() > 0, "every vehicle sends in perception mode");
        }
        assert_clean(&v);
        for d in run_dirs(&v) {
            assert!(!d.exists(), "the process directory of a route that ended normally stays: {}", d.display());
        }
    }
}

#[test]
fn range_decides_delivery() {
    // Oncoming vehicles start far apart and meet: some messages out of range, some delivered.
    let v = run_json(&["--scenario", "r00", "--range-m", "60"]);
    let vs = vehicles(&v);
    let out: u64 = vs.iter().map(|x| x["comm"]["out_of_range"].as_u64().unwrap()).sum();
    let delivered: u64 = vs.iter().map(|x| x["comm"]["delivered"].as_u64().unwrap()).sum();
    assert!(out > 0 && delivered > 0, "out of range {out}, delivered {delivered}");
    // Nothing is ever within 0 m.
    let v = run_json(&["--scenario", "r00", "--range-m", "0"]);
    for x in vehicles(&v) {
        assert_eq!(x["comm"]["delivered"].as_u64(), Some(0));
    }
}

#[test]
fn drop_one_delivers_nothing_and_drop_zero_everything_in_range() {
    let v = run_json(&["--scenario", "r00", "--drop", "1.0"]);
    for x in vehicles(&v) {
        assert_eq!(x["comm"]["delivered"].as_u64(), Some(0));
        assert!(x["comm"]["lost"].as_u64().unwrap() > 0);
    }
    let v = run_json(&["--scenario", "r00", "--drop", "0", "--range-m", "100000"]);
    for x in vehicles(&v) {
        let c = &x["comm"];
        assert_eq!(c["lost"].as_u64(), Some(0));
        assert_eq!(c["out_of_range"].as_u64(), Some(0));
        assert!(c["delivered"].as_u64().unwrap() > 100);
    }
}

#[test]
fn a_fixed_latency_delays_every_delivery_by_it() {
    let v = run_json(&["--scenario", "r00", "--latency", "250ms", "--range-m", "100000"]);
    for x in vehicles(&v) {
        let c = &x["comm"];
        assert!((c["mean_delay_ms"].as_f64().unwrap() - 250.0).abs() < 1e-6, "{c}");
        assert!((c["max_delay_ms"].as_f64().unwrap() - 250.0).abs() < 1e-6, "{c}");
        assert_eq!(c["delayed"].as_u64(), c["delivered"].as_u64());
    }
}

#[test]
fn corrupted_payloads_are_rejected_and_counted() {
    let faults = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/faults/corrupt.toml");
    let v = run_json(&["--scenario", "r00", "--range-m", "100000", "--faults", faults.to_str().unwrap()]);
    let rejected: u64 = vehicles(&v).iter().map(|x| x["comm"]["rejected_corrupt"].as_u64().unwrap()).sum();
    let delivered: u64 = vehicles(&v).iter().map(|x| x["comm"]["delivered"].as_u64().unwrap()).sum();
    assert!(rejected > 0, "some corrupted payloads were detected");
    assert!(rejected < delivered, "most payloads arrived intact");
    for x in vehicles(&v) {
        assert_ne!(x["termination"].as_str(), Some("agent_crashed"), "a bad payload never crashes an agent");
    }
}

#[test]
fn an_agent_killed_mid_run_ends_its_route_and_the_others_are_scored() {
    let dir = std::env::temp_dir().join(format!("laco-runtime-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let faults = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/faults/kill_v1.toml");
    let v = run_json(&["--scenario", "r00", "--faults", faults.to_str().unwrap(), "--out", dir.to_str().unwrap()]);
    let vs = vehicles(&v);
    assert_eq!(vs[1]["termination"].as_str(), Some("agent_crashed"));
    assert_eq!(vs[0]["termination"].as_str(), Some("completed"));
    assert!(dir.join("run.json").exists() && dir.join("config.json").exists());
    let lb: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("V1/results.json")).unwrap()).unwrap();
    assert_eq!(lb["_checkpoint"]["records"][0]["status"].as_str(), Some("Failed - Agent crashed"));
    assert_clean(&v);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_hung_agent_is_a_communication_timeout() {
    let dir = std::env::temp_dir().join(format!("laco-runtime-hang-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("hang.toml");
    std::fs::write(&f, "[[process]]\nkind = \"hang\"\nvehicle = 0\nat_s = 2.0\n").unwrap();
    let v = run_json(&["--scenario", "r00", "--faults", f.to_str().unwrap(), "--comm-timeout-s", "1.5"]);
    let vs = vehicles(&v);
    assert_eq!(vs[0]["termination"].as_str(), Some("comm_timeout"));
    assert_ne!(vs[1]["termination"].as_str(), Some("comm_timeout"));
    assert_clean(&v);
    // The hung agent's log stays for the user to read.
    for d in run_dirs(&v) {
        assert!(d.join("agent0.log").exists(), "{} has no agent0.log", d.display());
        let _ = std::fs::remove_dir_all(&d);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_same_seed_gives_identical_json_in_deterministic_mode() {
    let args = ["run", "--scenario", "r00", "--seed", "5", "--latency", "uniform:0-300", "--drop", "0.2", "--deterministic", "--json"];
    let a = laco().args(args).output().expect("runs");
    let b = laco().args(args).output().expect("runs");
    assert!(a.status.success() && b.status.success());
    assert_eq!(a.stdout, b.stdout);
    let v: Value = serde_json::from_slice(&a.stdout).unwrap();
    assert_eq!(v["deterministic"].as_bool(), Some(true));
}

#[test]
fn in_process_and_multi_process_agree_without_communication() {
    let run = run_json(&["--scenario", "r03", "--comm", "noncollab", "--driver", "sensor"]);
    let out = laco().args(["sim", "--suite", "full", "--route", "r03", "--driver", "sensor", "--json"]).output().unwrap();
    let sim: Value = serde_json::from_slice(&out.stdout).unwrap();
    for (a, b) in vehicles(&run).iter().zip(vehicles(&sim)) {
        assert_eq!(a["ds"], b["ds"]);
        assert_eq!(a["duration_s"], b["duration_s"]);
    }
}

#[test]
fn perception_sharing_raises_the_sensor_experts_score_on_hidden_hazards() {
    let routes = "r00,r03,r06";
    let mean = |v: &Value| {
        let vs = vehicles(v);
        vs.iter().map(|x| x["ds"].as_f64().unwrap()).sum::<f64>() / vs.len() as f64
    };
    let alone = run_json(&["--suite", "full", "--route", routes, "--comm", "noncollab", "--driver", "sensor"]);
    let shared = run_json(&["--suite", "full", "--route", routes, "--comm", "perception"]);
    assert!(mean(&shared) >= mean(&alone) + 10.0, "noncollab {:.1}, perception {:.1}", mean(&alone), mean(&shared));
}

#[test]
fn ctrl_c_reaps_every_child_and_cleans_up() {
    let child = laco()
        .args(["run", "--suite", "quick", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("runs");
    let pid = child.id();
    std::thread::sleep(Duration::from_millis(1500));
    let _ = Command::new("kill").args(["-INT", &pid.to_string()]).status();
    let out = child.wait_with_output().expect("ends");
    assert!(!out.status.success(), "an interrupted run does not claim success");
    // Run ids of that process are `laco_<pid>_<n>`: no child of it runs, nothing of it stays.
    let prefix = format!("laco_{pid}_");
    let ps = Command::new("pgrep").args(["-f", &prefix]).output().expect("pgrep runs");
    assert!(ps.stdout.is_empty(), "children left: {}", String::from_utf8_lossy(&ps.stdout));
    let left: Vec<_> = std::fs::read_dir("/dev/shm").unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&prefix)).collect();
    assert!(left.is_empty(), "{left:?}");
    // Nor its process folder: an interrupted route's logs explain no failure.
    let folders: Vec<_> = match std::fs::read_dir(std::env::temp_dir().join("laco-runs")) {
        Ok(rd) => rd.flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&prefix)).map(|e| e.path()).collect(),
        Err(_) => Vec::new(),
    };
    for f in &folders {
        let _ = std::fs::remove_dir_all(f);
    }
    assert!(folders.is_empty(), "process folders left: {folders:?}");
}

#[test]
fn malformed_channel_and_fault_files_are_named_before_anything_starts() {
    let dir = std::env::temp_dir().join(format!("laco-runtime-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ch = dir.join("channel.toml");
    std::fs::write(&ch, "range_m = 200.0\n[loss]\nmodel = \"independent\"\np = 7.0\n").unwrap();
    let out = laco().args(["run", "--channel", ch.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("channel.toml:4:") && err.contains("loss.p"), "{err}");
    let f = dir.join("faults.toml");
    std::fs::write(&f, "[[process]]\nkind = \"kill\"\nvehicle = 0\nat_s = -1.0\n").unwrap();
    let out = laco().args(["run", "--faults", f.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("faults.toml:4:") && err.contains("process[0].at_s"), "{err}");
    let out = laco().args(["run", "--latency", "sometimes"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--latency"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_process_started_by_hand_names_what_it_cannot_use() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-session.json");
    let bad = dir.path().join("bad-session.json");
    std::fs::write(&bad, "{\"run_id\": 3}").unwrap();
    for session in [&missing, &bad] {
        for role in [&["process", "simulator"][..], &["process", "agent", "--vehicle", "0"][..], &["process", "bridge", "--host", "1"][..]] {
            let out = laco().args(role).args(["--run-id", "laco-test-by-hand"]).arg("--session").arg(session).output().unwrap();
            assert!(!out.status.success(), "{role:?} with {}", session.display());
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(err.contains(&*session.to_string_lossy()), "{role:?}: the error names the session file: {err}");
        }
    }
    assert!(leftovers("laco-test-by-hand").is_empty());
}
