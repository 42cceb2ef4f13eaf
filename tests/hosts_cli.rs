//! A run split across hosts (`laco run --hosts local,local`): each host an iceoryx2 domain
//! of its own, joined by Zenoh bridges over loopback. It prints what the same run on one
//! host prints, in every communication mode; a bridge that dies ends its host's vehicles
//! with a communication timeout and leaves nothing behind.

use std::path::PathBuf;

use serde_json::Value;

mod common;
use common::{laco, run_json};

/// `laco run --suite smoke --seed 3 --comm MODE --deterministic --json`, with `extra`; stdout.
fn smoke(mode: &str, extra: &[&str]) -> Vec<u8> {
    let out = laco()
        .args(["--threads", "1", "run", "--suite", "smoke", "--seed", "3", "--comm", mode, "--deterministic", "--json"])
        .args(extra)
        .output()
        .expect("laco runs");
    assert!(out.status.success(), "--comm {mode} {extra:?}: {}", String::from_utf8_lossy(&out.stderr));
    out.stdout
}

fn split_equals_one_host(mode: &str) {
    let one = smoke(mode, &[]);
    let split = smoke(mode, &["--hosts", "local,local"]);
    assert!(one == split, "--comm {mode}: the split run differs from the one on one host:\n{}\n---\n{}", String::from_utf8_lossy(&one), String::from_utf8_lossy(&split));
    let v: Value = serde_json::from_slice(&split).unwrap();
    let ticks = v["routes"][0]["ticks"].as_u64().unwrap_or(0);
    assert!(ticks > 100, "--comm {mode}: the route ran ({ticks} ticks)");
}

#[test]
fn noncollab_split_across_two_hosts_prints_the_one_host_json() {
    split_equals_one_host("noncollab");
}

#[test]
fn perception_split_across_two_hosts_prints_the_one_host_json() {
    split_equals_one_host("perception");
}

#[test]
fn language_split_across_two_hosts_prints_the_one_host_json() {
    split_equals_one_host("language");
}

#[test]
fn visual_split_across_two_hosts_prints_the_one_host_json() {
    split_equals_one_host("visual");
}

#[test]
fn naive_kv_split_across_two_hosts_prints_the_one_host_json() {
    split_equals_one_host("naive-kv");
}

#[test]
fn laco_split_across_two_hosts_prints_the_one_host_json() {
    split_equals_one_host("laco");
}

#[test]
fn three_vehicles_on_three_hosts_relay_payloads_between_the_other_hosts() {
    // Host 1's payloads reach host 2 through the hub, before the permits that name them.
    let one = smoke("laco", &["--vehicles", "3"]);
    let split = smoke("laco", &["--vehicles", "3", "--hosts", "local,local,local"]);
    assert!(one == split, "three hosts differ from one");
    let v: Value = serde_json::from_slice(&split).unwrap();
    for veh in v["routes"][0]["vehicles"].as_array().unwrap() {
        assert!(veh["comm"]["delivered"].as_u64().unwrap_or(0) > 100, "vehicle {} received payloads: {}", veh["id"], veh["comm"]);
        assert_eq!(veh["comm"]["rejected_corrupt"].as_u64(), Some(0));
    }
}

/// Files iceoryx2 left in any domain of the orchestrator whose route ran as `run_id`
/// (`laco_<pid>_<n>`: every host's domain has the orchestrator's pid).
fn leftovers_of(run_id: &str) -> Vec<PathBuf> {
    match run_id.rfind('_') {
        Some(i) => common::iceoryx2_files(&run_id[..=i]),
        None => panic!("run id {run_id:?}"),
    }
}

#[test]
fn a_bridge_killed_mid_run_ends_its_hosts_vehicle_with_a_timeout_and_leaves_nothing() {
    let dir = std::env::temp_dir().join(format!("laco-hosts-kill-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("kill_bridge.toml");
    std::fs::write(&f, "[[process]]\nkind = \"kill\"\nhost = 1\nat_s = 2.0\n").unwrap();
    let out = dir.join("out");
    let v = run_json(&["--suite", "smoke", "--hosts", "local,local", "--faults", f.to_str().unwrap(), "--comm-timeout-s", "1", "--out", out.to_str().unwrap()]);
    let route = &v["routes"][0];
    let vs = route["vehicles"].as_array().unwrap();
    assert_eq!(vs[1]["termination"].as_str(), Some("comm_timeout"), "vehicle 1 runs on host 1: {}", vs[1]);
    assert!(vs[1]["duration_s"].as_f64().unwrap() < 4.0, "it ended soon after the bridge died: {}", vs[1]["duration_s"]);
    assert_eq!(vs[0]["termination"].as_str(), Some("completed"), "vehicle 0 runs on host 0: {}", vs[0]);
    let id = route["run_id"].as_str().unwrap();
    assert!(leftovers_of(id).is_empty(), "left behind: {:?}", leftovers_of(id));
    // The route's process folder keeps the logs, the bridges' among them.
    let logs = out.join("processes").join(id);
    assert!(logs.join("bridge1.log").exists() && logs.join("agent1.log").exists(), "{} keeps the logs", logs.display());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn hosts_and_faults_that_cannot_be_used_are_named_before_anything_starts() {
    let fail = |args: &[&str]| {
        let out = laco().arg("run").args(args).output().expect("laco runs");
        assert!(!out.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let e = fail(&["--hosts", "local,gpu-box"]);
    assert!(e.contains("--hosts: host 1 is `gpu-box`") && e.contains("a host is `local`"), "{e}");
    let e = fail(&["--hosts", "local,remote"]);
    assert!(e.contains("host 1 is remote") && e.contains("hosts file"), "{e}");
    let e = fail(&["--hosts", "local,local,local"]);
    assert!(e.contains("3 hosts for 2 vehicles"), "{e}");
    let dir = std::env::temp_dir().join(format!("laco-hosts-faults-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("kill_bridge.toml");
    std::fs::write(&f, "[[process]]\nkind = \"kill\"\nhost = 1\nat_s = 2.0\n").unwrap();
    let e = fail(&["--faults", f.to_str().unwrap()]);
    assert!(e.contains("process[0].host") && e.contains("not split across hosts"), "{e}");
    let e = fail(&["--faults", f.to_str().unwrap(), "--hosts", "local,local", "--vehicles", "2", "--suite", "nowhere"]);
    assert!(!e.contains("process[0]"), "a fault naming host 1 of two is valid: {e}");
    let hosts = dir.join("hosts.toml");
    std::fs::write(&hosts, "hub = \"tcp/127.0.0.1:1\"\nhosts = [\"local\", \"remote\"]\n").unwrap();
    let e = fail(&["--faults", f.to_str().unwrap(), "--hosts", hosts.to_str().unwrap()]);
    assert!(e.contains("process[0] hits a process of host 1, another machine"), "{e}");
    std::fs::write(&hosts, "hub = \"127.0.0.1:7447\"\nhosts = [\"local\", \"remote\"]\n").unwrap();
    let e = fail(&["--hosts", hosts.to_str().unwrap()]);
    assert!(e.contains("hosts.toml:1") && e.contains("tcp/HOST:PORT"), "{e}");
    let host = |args: &[&str]| {
        let out = laco().arg("host").args(args).output().expect("laco runs");
        assert!(!out.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let e = host(&["--hub", "127.0.0.1:7447", "--host", "1"]);
    assert!(e.contains("--hub \"127.0.0.1:7447\": a Zenoh TCP endpoint"), "{e}");
    let e = host(&["--hub", "tcp/127.0.0.1:7447", "--host", "0"]);
    assert!(e.contains("--host 0 is the orchestrator's"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A free port of 127.0.0.1 (the kernel's pick, released at once).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn a_host_joining_as_another_machine_runs_its_agents_and_the_results_are_unchanged() {
    // Host 1 as if on another machine: `laco host` started on its own, which receives the
    // route's session from host 0's bridge and spawns its agents itself.
    let dir = std::env::temp_dir().join(format!("laco-hosts-remote-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let hub = format!("tcp/127.0.0.1:{}", free_port());
    let hosts = dir.join("hosts.toml");
    std::fs::write(&hosts, format!("hub = {hub:?}\nhosts = [\"local\", \"remote\"]\n")).unwrap();
    let mut host = laco()
        .args(["--threads", "1", "host", "--hub", &hub, "--host", "1", "--routes", "1", "--wait-s", "120", "--work-dir"])
        .arg(dir.join("host1"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("laco host starts");
    let split = smoke("laco", &["--hosts", hosts.to_str().unwrap()]);
    let status = host.wait().expect("laco host ends");
    let mut err = String::new();
    std::io::Read::read_to_string(host.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert!(status.success() && err.contains("host 1: served 1 route(s)"), "laco host: {status}: {err}");
    let one = smoke("laco", &[]);
    assert!(one == split, "the run with a joining host differs from the one on one host");
    let left = leftovers_of(&format!("laco_{}_0", host.id()));
    assert!(left.is_empty(), "the joining host left behind: {left:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
