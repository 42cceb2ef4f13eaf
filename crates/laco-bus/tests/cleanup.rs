//! Run isolation and cleanup: a run's files carry its prefix, and after a run (normal end,
//! or a child killed with SIGKILL mid-run) nothing with that prefix is left in /dev/shm or
//! /tmp/iceoryx2.

mod common;

use std::time::{Duration, Instant};

use common::TestHeader;
use laco_bus::{BusError, Run, RunGuard, RunId, SliceChannel, SliceChannelConfig, WaitOutcome, Wakeup};

#[test]
fn run_ids_are_checked_and_generated_ids_differ() {
    for bad in ["", "a.b", "a/b", "with space", "iox2_x", &"x".repeat(65)] {
        match RunId::parse(bad) {
            Err(BusError::InvalidRunId { id, .. }) => assert_eq!(id, bad),
            other => panic!("{bad:?} accepted: {other:?}"),
        }
    }
    let id = RunId::parse("laco_test-1").expect("valid");
    assert_eq!(id.prefix(), "laco_test-1.");
    let a = RunId::generate();
    let b = RunId::generate();
    assert_ne!(a, b);
    assert!(RunId::parse(a.as_str()).is_ok());
    let run = Run::new(a.clone()).expect("run");
    assert_eq!(run.config().global.prefix.as_str(), a.prefix());
}

fn busy_run(run: &Run) {
    let node = run.node("busy").expect("node");
    let ch = SliceChannel::<TestHeader>::create(&node, "sim/obs/0", &SliceChannelConfig::with_max_slice_len(1 << 20)).expect("channel");
    let p = ch.publisher().expect("publisher");
    let s = ch.subscriber().expect("subscriber");
    let ready = Wakeup::open_or_create(&node, "agent/ready").expect("event");
    let _n = ready.notifier().expect("notifier");
    let _l = ready.listener().expect("listener");
    p.publish(TestHeader { seq: 1, ..Default::default() }, &[1u8; 1000]).expect("publish");
    assert_eq!(s.wait(Duration::from_secs(5)).expect("wait"), WaitOutcome::Ready);
    let got = s.receive().expect("receive").expect("a sample");
    assert_eq!(got.payload(), &[1u8; 1000][..]);

    // While the run is live its files carry the prefix, in every place the docs name.
    let files = common::files_with_prefix(run.id());
    let listed = run.artefacts().expect("artefacts");
    for p in &files {
        assert!(listed.contains(p), "{} not listed by Run::artefacts", p.display());
    }
    let under = |dir: &str| files.iter().any(|p| p.starts_with(dir));
    assert!(under("/dev/shm/"), "no shared memory with the prefix: {files:?}");
    assert!(under("/tmp/iceoryx2/services/"), "no service files: {files:?}");
    assert!(under("/tmp/iceoryx2/nodes/"), "no node files: {files:?}");
    assert!(files.iter().any(|p| p.to_string_lossy().ends_with(".event")), "no event socket: {files:?}");
}

#[test]
fn an_explicit_cleanup_leaves_nothing_with_the_prefix() {
    let guard = RunGuard::generate().expect("run");
    let run = guard.run().clone();
    busy_run(&run);
    // iceoryx2 itself leaves the per-prefix global_mgmt file behind after a clean exit.
    let leftovers = common::files_with_prefix(run.id());
    assert!(leftovers.iter().all(|p| p.starts_with("/dev/shm")), "{leftovers:?}");
    let report = guard.cleanup().expect("cleanup");
    assert_eq!(report.alive_nodes, 0);
    assert!(common::files_with_prefix(run.id()).is_empty());
    assert!(run.artefacts().expect("artefacts").is_empty());
}

#[test]
fn dropping_the_guard_cleans_up() {
    let id;
    {
        let guard = RunGuard::generate().expect("run");
        id = guard.run().id().clone();
        busy_run(guard.run());
    }
    assert!(common::files_with_prefix(&id).is_empty());
}

#[test]
fn a_second_guard_for_a_live_run_is_refused() {
    let guard = RunGuard::generate().expect("run");
    let node = guard.run().node("alive").expect("node");
    match RunGuard::new(guard.run().clone()) {
        Err(BusError::RunInUse { alive, .. }) => assert_eq!(alive, 1),
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a live run was taken over"),
    }
    drop(node);
    // Nodes gone: the id is free again (and the guard cleans up the leftovers).
    let again = RunGuard::new(guard.run().clone()).expect("free again");
    drop(again);
    assert!(common::files_with_prefix(guard.run().id()).is_empty());
}

#[test]
fn after_a_child_is_killed_mid_run_cleanup_leaves_nothing() {
    let guard = RunGuard::generate().expect("run");
    let run = guard.run().clone();
    let child_node_dirs: Vec<std::path::PathBuf>;
    {
        let node = run.node("parent").expect("node");
        let ch = SliceChannel::<TestHeader>::create(&node, "v2v/out/1", &SliceChannelConfig::with_max_slice_len(2 << 20)).expect("channel");
        let sub = ch.subscriber().expect("subscriber");
        let before = common::node_dirs_of(run.id());
        let mut child = common::spawn_child("child_process_entry", "stream", run.id());
        // The child publishes without pause; take a few samples, then kill it mid-stream.
        let mut seen = 0;
        let start = Instant::now();
        while seen < 20 {
            assert!(start.elapsed() < Duration::from_secs(30), "child sent only {seen} samples");
            if sub.wait(Duration::from_secs(1)).expect("wait") == WaitOutcome::Ready {
                while let Some(s) = sub.receive().expect("receive") {
                    assert_eq!(s.header().sender, 9);
                    seen += 1;
                }
            }
        }
        assert_eq!(run.alive_nodes().expect("list"), 2, "parent and child nodes alive");
        child_node_dirs = common::node_dirs_of(run.id()).into_iter().filter(|d| !before.contains(d)).collect();
        assert!(!child_node_dirs.is_empty(), "the child's node folder was seen");
        child.kill().expect("SIGKILL");
        let status = child.wait().expect("reap");
        assert!(!status.success());
        // The parent's ports are dropped here too (end of scope).
    }
    // Dropping the parent's node already let iceoryx2 clean up after the dead child
    // (cleanup_dead_nodes_on_destruction); the sweep removes the rest.
    let report = guard.cleanup().expect("cleanup");
    assert_eq!(report.alive_nodes, 0);
    let left = common::files_with_prefix(run.id());
    assert!(left.is_empty(), "left behind: {left:?}");
    for d in &child_node_dirs {
        assert!(!d.exists(), "node folder {} left behind", d.display());
    }
}

#[test]
fn a_killed_process_alone_is_cleaned_up_through_its_dead_node() {
    let guard = RunGuard::generate().expect("run");
    let run = guard.run().clone();
    let mut child = common::spawn_child("child_process_entry", "stream-alone", run.id());
    // No node of ours: nothing but our cleanup will look after the dead child.
    let start = Instant::now();
    while !common::files_with_prefix(run.id()).iter().any(|p| p.to_string_lossy().ends_with(".data")) {
        assert!(start.elapsed() < Duration::from_secs(30), "the child never created its data segment");
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(run.alive_nodes().expect("list"), 1);
    child.kill().expect("SIGKILL");
    child.wait().expect("reap");
    assert_eq!(run.alive_nodes().expect("list"), 0, "reaped: its node is dead");
    assert!(!common::files_with_prefix(run.id()).is_empty(), "a killed process leaves files behind");
    let report = guard.cleanup().expect("cleanup");
    assert_eq!(report.dead_nodes_cleaned, 1, "{report:?}");
    let left = common::files_with_prefix(run.id());
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// The child side of the SIGKILL tests (does nothing when run as a normal test).
#[test]
fn child_process_entry() {
    let Ok(role) = std::env::var(common::ROLE_VAR) else { return };
    let run = Run::new(RunId::parse(&std::env::var(common::RUN_VAR).expect("run id")).expect("id")).expect("run");
    let node = run.node("child").expect("node");
    let ch = match role.as_str() {
        "stream" => SliceChannel::<TestHeader>::open(&node, "v2v/out/1").expect("open"),
        "stream-alone" => {
            SliceChannel::<TestHeader>::create(&node, "v2v/out/1", &SliceChannelConfig::with_max_slice_len(1 << 20)).expect("create")
        }
        other => panic!("unknown role {other}"),
    };
    let p = ch.publisher().expect("publisher");
    let start = Instant::now();
    let mut seq = 0u64;
    // Runs until killed (or gives up after a minute).
    while start.elapsed() < Duration::from_secs(60) {
        let mut loan = p.loan(1 << 20).expect("loan");
        loan.payload_mut().fill(seq as u8);
        *loan.header_mut() = TestHeader { seq, sender: 9, flags: 0 };
        loan.send().expect("send");
        seq += 1;
        std::thread::sleep(Duration::from_millis(1));
    }
}
