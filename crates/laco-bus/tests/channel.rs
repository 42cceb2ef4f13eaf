//! Slice channels: bytes and header arrive intact across threads and processes, oversized
//! payloads are refused, waits wake up on a send and time out otherwise.

mod common;

use std::time::{Duration, Instant};

use common::{OtherHeader, TestHeader};
use laco_bus::{BusError, Run, RunGuard, RunId, SliceChannel, SliceChannelConfig, WaitOutcome, Waiter, Wakeup};

const CHANNEL: &str = "v2v/out/0";
const DONE: &str = "test/done";

fn payload(seq: u64, len: usize) -> Vec<u8> {
    (0..len).map(|i| (i as u64).wrapping_mul(31).wrapping_add(seq) as u8).collect()
}

/// Waits until the subscriber has a sample, failing after `timeout`.
fn receive_within(sub: &laco_bus::SliceSubscriber<TestHeader>, timeout: Duration) -> laco_bus::SliceSample<TestHeader> {
    let start = Instant::now();
    loop {
        if let Some(s) = sub.receive().expect("receive") {
            return s;
        }
        let left = timeout.checked_sub(start.elapsed()).expect("a sample within the timeout");
        assert_ne!(sub.wait(left).expect("wait"), WaitOutcome::Interrupted);
    }
}

#[test]
fn a_message_from_another_thread_arrives_with_its_bytes_and_header() {
    let guard = RunGuard::generate().expect("run");
    let run = guard.run().clone();
    let node = run.node("receiver").expect("node");
    let cfg = SliceChannelConfig::with_max_slice_len(1 << 20);
    let ch = SliceChannel::<TestHeader>::create(&node, CHANNEL, &cfg).expect("channel");
    let sub = ch.subscriber().expect("subscriber");

    let sender_run = run.clone();
    let (read_tx, read_rx) = std::sync::mpsc::channel::<()>();
    let sender = std::thread::spawn(move || {
        let node = sender_run.node("sender").expect("node");
        let ch = SliceChannel::<TestHeader>::open(&node, CHANNEL).expect("open");
        assert_eq!(ch.config().max_slice_len, 1 << 20, "an opener sees the creator's capacity");
        let p = ch.publisher().expect("publisher");
        let body = payload(7, 300_000);
        let mut loan = p.loan(body.len()).expect("loan");
        *loan.header_mut() = TestHeader { seq: 7, sender: 3, flags: 0xabcd };
        loan.payload_mut().copy_from_slice(&body);
        assert_eq!(loan.send().expect("send"), 1, "one subscriber reached");
        // Queued samples live in the publisher's memory: keep it until they are read.
        let _ = read_rx.recv_timeout(Duration::from_secs(20));
    });
    let s = receive_within(&sub, Duration::from_secs(10));
    read_tx.send(()).expect("sender waits");
    sender.join().expect("sender thread");
    assert_eq!(*s.header(), TestHeader { seq: 7, sender: 3, flags: 0xabcd });
    assert_eq!(s.len(), 300_000);
    assert!(s.payload() == payload(7, 300_000).as_slice(), "payload bytes differ");
    drop(s);
    drop((sub, ch, node));
    guard.cleanup().expect("cleanup");
    assert!(common::files_with_prefix(run.id()).is_empty());
}

#[test]
fn messages_from_another_process_arrive_in_order_with_bytes_and_headers() {
    let guard = RunGuard::generate().expect("run");
    let run = guard.run().clone();
    {
        let node = run.node("receiver").expect("node");
        let cfg = SliceChannelConfig { max_slice_len: 4 << 20, subscriber_buffer: 8, ..Default::default() };
        let ch = SliceChannel::<TestHeader>::create(&node, CHANNEL, &cfg).expect("channel");
        let sub = ch.subscriber().expect("subscriber");
        let done = Wakeup::open_or_create(&node, DONE).expect("done event").notifier().expect("notifier");
        let mut child = common::spawn_child("child_process_entry", "publish", run.id());
        for seq in 0..5u64 {
            let s = receive_within(&sub, Duration::from_secs(20));
            assert_eq!(s.header().seq, seq);
            assert_eq!(s.header().sender, 42);
            let len = 1000 + seq as usize * 500_000;
            assert_eq!(s.len(), len);
            assert!(s.payload() == payload(seq, len).as_slice(), "payload {seq} differs");
        }
        done.notify().expect("notify");
        let status = common::wait_exit(&mut child, Duration::from_secs(20));
        assert!(status.success(), "child failed: {status}");
    }
    guard.cleanup().expect("cleanup");
    assert!(common::files_with_prefix(run.id()).is_empty());
}

/// The child side of the cross-process test (does nothing when run as a normal test).
#[test]
fn child_process_entry() {
    let Ok(role) = std::env::var(common::ROLE_VAR) else { return };
    let run = Run::new(RunId::parse(&std::env::var(common::RUN_VAR).expect("run id")).expect("valid id")).expect("run");
    assert_eq!(role, "publish");
    let node = run.node("sender").expect("node");
    let ch = SliceChannel::<TestHeader>::open(&node, CHANNEL).expect("open");
    let p = ch.publisher().expect("publisher");
    let done = Wakeup::open_or_create(&node, DONE).expect("done event").listener().expect("listener");
    // The receiver's subscriber exists before we start, so nothing is lost; a buffer of 8
    // holds all five.
    for seq in 0..5u64 {
        let len = 1000 + seq as usize * 500_000;
        p.publish(TestHeader { seq, sender: 42, flags: 0 }, &payload(seq, len)).expect("publish");
    }
    // Stay until the receiver has read them: samples live in this publisher's memory.
    let waiter = Waiter::new(&node).expect("waiter");
    let _a = waiter.attach(&done).expect("attach");
    assert_eq!(waiter.wait(Duration::from_secs(20)).expect("wait"), WaitOutcome::Ready, "the receiver says done");
}

#[test]
fn a_payload_larger_than_the_maximum_is_a_clear_error() {
    let guard = RunGuard::generate().expect("run");
    let node = guard.run().node("n").expect("node");
    let ch = SliceChannel::<TestHeader>::create(&node, CHANNEL, &SliceChannelConfig::with_max_slice_len(4096)).expect("channel");
    let p = ch.publisher().expect("publisher");
    assert!(p.loan(4096).is_ok(), "the maximum itself fits");
    for res in [p.loan(4097).map(|_| ()), p.publish(TestHeader::default(), &[0u8; 5000]).map(|_| ())] {
        match res {
            Err(BusError::PayloadTooLarge { len, max, ref channel, .. }) => {
                assert!(len > 4096 && max == 4096 && channel == CHANNEL);
                let msg = res.unwrap_err().to_string();
                assert!(msg.contains("4096") && msg.contains(CHANNEL), "{msg}");
            }
            Err(e) => panic!("wrong error: {e}"),
            Ok(()) => panic!("an oversized payload was accepted"),
        }
    }
}

#[test]
fn waits_time_out_when_nothing_is_sent_and_wake_up_on_a_send() {
    let guard = RunGuard::generate().expect("run");
    let node = guard.run().node("n").expect("node");
    let ch = SliceChannel::<TestHeader>::create(&node, CHANNEL, &SliceChannelConfig::default()).expect("channel");
    let p = ch.publisher().expect("publisher");
    let sub = ch.subscriber().expect("subscriber");

    let t = Instant::now();
    assert_eq!(sub.wait(Duration::from_millis(100)).expect("wait"), WaitOutcome::TimedOut);
    let waited = t.elapsed();
    assert!(waited >= Duration::from_millis(90) && waited < Duration::from_secs(5), "waited {waited:?}");

    let waiter = Waiter::new(&node).expect("waiter");
    let attached = waiter.attach(&sub).expect("attach");
    let t = Instant::now();
    assert_eq!(waiter.wait(Duration::from_millis(100)).expect("wait"), WaitOutcome::TimedOut);
    assert!(t.elapsed() >= Duration::from_millis(90));

    p.publish(TestHeader { seq: 1, ..Default::default() }, b"hello").expect("publish");
    let t = Instant::now();
    assert_eq!(waiter.wait(Duration::from_secs(5)).expect("wait"), WaitOutcome::Ready);
    assert!(t.elapsed() < Duration::from_secs(1), "woke up late: {:?}", t.elapsed());
    let mut got = Vec::new();
    assert_eq!(sub.drain(|s| got.push((s.header().seq, s.payload().to_vec()))).expect("drain"), 1);
    assert_eq!(got, vec![(1, b"hello".to_vec())]);
    // The wake-up was consumed: the next wait sleeps again.
    assert_eq!(waiter.wait(Duration::from_millis(50)).expect("wait"), WaitOutcome::TimedOut);
    drop(attached);

    // A subscriber's own wait returns at once while samples are queued.
    p.publish(TestHeader { seq: 2, ..Default::default() }, b"x").expect("publish");
    assert_eq!(sub.wait(Duration::from_secs(5)).expect("wait"), WaitOutcome::Ready);
    assert_eq!(sub.wait(Duration::from_secs(5)).expect("wait"), WaitOutcome::Ready, "still queued");
    assert_eq!(sub.receive().expect("receive").map(|s| s.header().seq), Some(2));
    assert_eq!(sub.wait(Duration::from_millis(50)).expect("wait"), WaitOutcome::TimedOut);
}

#[test]
fn opening_with_another_header_type_or_capacity_is_refused() {
    let guard = RunGuard::generate().expect("run");
    let node = guard.run().node("n").expect("node");
    let cfg = SliceChannelConfig::with_max_slice_len(1000);
    let _ch = SliceChannel::<TestHeader>::create(&node, CHANNEL, &cfg).expect("channel");
    let err = SliceChannel::<OtherHeader>::open(&node, CHANNEL).err().expect("header mismatch refused");
    assert!(err.to_string().contains(CHANNEL), "{err}");
    let err = SliceChannel::<TestHeader>::open_or_create(&node, CHANNEL, &SliceChannelConfig::with_max_slice_len(2000))
        .err()
        .expect("capacity mismatch refused");
    assert!(err.to_string().contains(CHANNEL), "{err}");
    assert!(SliceChannel::<TestHeader>::open_or_create(&node, CHANNEL, &cfg).is_ok());
    assert!(SliceChannel::<TestHeader>::create(&node, CHANNEL, &cfg).is_err(), "create refuses an existing channel");
    let bad = SliceChannelConfig { subscriber_buffer: 0, ..cfg };
    assert!(matches!(SliceChannel::<TestHeader>::create(&node, "other", &bad), Err(BusError::InvalidCapacity { .. })));
}

#[test]
fn capacity_arithmetic_matches_the_preallocation() {
    let c = SliceChannelConfig {
        max_slice_len: 8 << 20,
        subscriber_buffer: 2,
        subscriber_max_borrowed: 2,
        max_subscribers: 3,
        history: 1,
        publisher_max_loans: 1,
        ..Default::default()
    };
    assert_eq!(c.samples_per_publisher(), 3 * 4 + 1 + 1);
    assert_eq!(c.publisher_shm_bytes(), 14 * (8 << 20));
}
