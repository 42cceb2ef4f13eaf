//! Ctrl-C stops every wait of the process, not only the one that happens to fetch it.
//!
//! iceoryx2 resets its termination flag when a wait reads it, so with several threads each
//! driving a route (`laco bench suite --jobs 2`) only one of them would stop. This file is
//! its own test binary: the signal it sends itself reaches no other test.

use std::time::{Duration, Instant};

use laco_bus::{Run, RunGuard, RunId, SliceChannel, SliceChannelConfig, WaitOutcome, Waiter, Wakeup};

mod common;

use common::TestHeader;

#[test]
fn a_termination_request_ends_every_later_wait_of_the_process() {
    let guard = RunGuard::generate().expect("run");
    let run = guard.run().clone();
    let node = run.node("first").expect("node");
    let event = Wakeup::open_or_create(&node, "test/wake").expect("event");
    let first = event.listener().expect("listener");
    let waiter = Waiter::new(&node).expect("waiter");
    let _a = waiter.attach(&first).expect("attach");
    // Installs iceoryx2's handler (else SIGINT would end this process).
    assert!(!node.termination_requested());

    let quiet = Run::new(RunId::generate()).expect("run").with_signal_handling(false);
    let quiet_guard = RunGuard::new(quiet.clone()).expect("guard");
    let quiet_node = quiet.node("quiet").expect("node");
    let quiet_event = Wakeup::open_or_create(&quiet_node, "test/wake").expect("event");
    let quiet_listener = quiet_event.listener().expect("listener");
    let quiet_waiter = Waiter::new(&quiet_node).expect("waiter");
    let _q = quiet_waiter.attach(&quiet_listener).expect("attach");

    let ch = SliceChannel::<TestHeader>::create(&node, "test/slices", &SliceChannelConfig::with_max_slice_len(64)).expect("channel");
    let sub = ch.subscriber().expect("subscriber");

    let status = std::process::Command::new("kill").args(["-INT", &std::process::id().to_string()]).status().expect("kill runs");
    assert!(status.success());
    // The first wait fetches the request (delivery is asynchronous: wait for it).
    let start = Instant::now();
    loop {
        match waiter.wait(Duration::from_millis(100)).expect("wait") {
            WaitOutcome::Interrupted => break,
            _ => assert!(start.elapsed() < Duration::from_secs(10), "SIGINT never reached a wait"),
        }
    }

    // Every later wait of the process ends too: another waiter of another thread, a
    // subscriber's own wait and the node's check.
    let other = std::thread::spawn(move || {
        let node = run.node("second").expect("node");
        let event = Wakeup::open_or_create(&node, "test/wake").expect("event");
        let listener = event.listener().expect("listener");
        let waiter = Waiter::new(&node).expect("waiter");
        let _a = waiter.attach(&listener).expect("attach");
        let outcome = waiter.wait(Duration::from_millis(500)).expect("wait");
        (outcome, node.termination_requested())
    });
    let (outcome, requested) = other.join().expect("thread");
    assert_eq!(outcome, WaitOutcome::Interrupted, "a second thread's wait drove on after Ctrl-C");
    assert!(requested, "the node's check says no termination was requested");
    assert_eq!(sub.wait(Duration::from_millis(500)).expect("wait"), WaitOutcome::Interrupted);
    assert_eq!(waiter.wait(Duration::from_millis(100)).expect("wait"), WaitOutcome::Interrupted, "it stays stopped");

    // A run that asked for no signal handling is not stopped by it.
    assert_eq!(quiet_waiter.wait(Duration::from_millis(200)).expect("wait"), WaitOutcome::TimedOut);
    drop(quiet_guard);
}
