//! Zero-copy `[u8]` slice channels with a `#[repr(C)]` user header, and event wake-ups.
//!
//! A [`SliceChannel`] is an iceoryx2 publish/subscribe service of `[u8]` with a user header
//! `H`, plus an event service of the same name ([`Wakeup`]). A [`SlicePublisher`] loans a
//! slice in shared memory, the caller writes the payload straight into it, and `send` hands
//! it to the subscribers and notifies the event. A [`SliceSubscriber`] sleeps in a `WaitSet`
//! on that event (no polling) and reads samples in place.
//!
//! Capacity is fixed when the channel is created ([`SliceChannelConfig`]): iceoryx2's static
//! allocation preallocates, per publisher, `max_subscribers × (subscriber_buffer +
//! subscriber_max_borrowed) + history + publisher_max_loans` samples of `max_slice_len`
//! bytes ([`SliceChannelConfig::publisher_shm_bytes`]), and a loan larger than
//! `max_slice_len` is refused with [`BusError::PayloadTooLarge`]. The maximum length and the
//! loan count are stored as service attributes, so processes that only open the channel
//! use the creator's values.

use std::fmt::Debug;
use std::marker::PhantomData;
use std::mem::MaybeUninit;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{
    AllocationStrategy, CallbackProgression, PortFactory as _, ServiceName, SignalHandlingMode, WaitSet, WaitSetBuilder, WaitSetGuard, ZeroCopySend, ipc,
};
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::attribute::{AttributeKey, AttributeSet, AttributeSpecifier, AttributeValue, AttributeVerifier};
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2::waitset::WaitSetRunResult;

use crate::error::{BusError, IpcOp};
use crate::isolation::RunNode;

/// What a slice channel's user header must be: `#[derive(Debug, Default, ZeroCopySend)]`,
/// `#[repr(C)]`, with a fixed `#[type_name("...")]` so every process agrees on it.
pub trait SliceHeader: Debug + Default + ZeroCopySend + 'static {}
impl<T: Debug + Default + ZeroCopySend + 'static> SliceHeader for T {}

const ATTR_MAX_SLICE_LEN: &str = "laco.max_slice_len";
const ATTR_MAX_LOANS: &str = "laco.publisher_max_loans";

/// Capacity of a slice channel, fixed by its creator.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SliceChannelConfig {
    /// Largest payload in bytes a publisher can loan.
    pub max_slice_len: usize,
    /// Samples a subscriber queues before the oldest is overwritten (or the publisher blocks,
    /// without `safe_overflow`).
    pub subscriber_buffer: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_max_borrowed: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Samples kept for late subscribers.
    pub history: usize,
    /// Samples a publisher may have loaned and not yet sent.
    pub publisher_max_loans: usize,
    /// Overwrite the oldest queued sample when a subscriber's buffer is full.
    pub safe_overflow: bool,
    /// Processes (nodes) that may open the channel.
    pub max_nodes: usize,
}

impl Default for SliceChannelConfig {
    fn default() -> Self {
        SliceChannelConfig {
            max_slice_len: 64 * 1024,
            subscriber_buffer: 2,
            subscriber_max_borrowed: 2,
            max_publishers: 1,
            max_subscribers: 4,
            history: 0,
            publisher_max_loans: 1,
            safe_overflow: true,
            max_nodes: 20,
        }
    }
}

impl SliceChannelConfig {
    /// A channel for payloads of up to `max_slice_len` bytes, other values default.
    pub fn with_max_slice_len(max_slice_len: usize) -> Self {
        SliceChannelConfig { max_slice_len, ..Default::default() }
    }

    /// Samples each publisher preallocates.
    pub fn samples_per_publisher(&self) -> usize {
        self.max_subscribers * (self.subscriber_buffer + self.subscriber_max_borrowed) + self.history + self.publisher_max_loans
    }

    /// Shared memory each publisher preallocates, in bytes (payload only).
    pub fn publisher_shm_bytes(&self) -> usize {
        self.samples_per_publisher().saturating_mul(self.max_slice_len)
    }

    fn validate(&self, channel: &str) -> Result<(), BusError> {
        let bad = |reason: &str| Err(BusError::InvalidCapacity { channel: channel.to_string(), reason: reason.to_string() });
        if self.max_slice_len == 0 {
            return bad("max_slice_len must be at least 1");
        }
        if self.subscriber_buffer == 0 || self.max_publishers == 0 || self.max_subscribers == 0 || self.publisher_max_loans == 0 || self.max_nodes == 0 {
            return bad("subscriber_buffer, max_publishers, max_subscribers, publisher_max_loans and max_nodes must be at least 1");
        }
        if !self.safe_overflow && self.history > self.subscriber_buffer {
            return bad("history must not exceed subscriber_buffer without safe_overflow");
        }
        Ok(())
    }
}

fn service_name(node: &RunNode, name: &str) -> Result<ServiceName, BusError> {
    ServiceName::new(name).map_err(|e| BusError::InvalidName {
        kind: "service",
        name: name.to_string(),
        run: node.run().id().to_string(),
        reason: format!("{e:?}"),
    })
}

fn attr_key(key: &'static str, channel: &str, node: &RunNode) -> Result<AttributeKey, BusError> {
    AttributeKey::try_from(key).map_err(|_| BusError::MissingAttribute { channel: channel.to_string(), run: node.run().id().to_string(), key })
}

fn attr_value(key: &'static str, v: usize, channel: &str, node: &RunNode) -> Result<AttributeValue, BusError> {
    AttributeValue::try_from(v.to_string().as_str())
        .map_err(|_| BusError::MissingAttribute { channel: channel.to_string(), run: node.run().id().to_string(), key })
}

/// The channel's two attributes, as (key, value) pairs.
fn attrs_of(config: &SliceChannelConfig, channel: &str, node: &RunNode) -> Result<[(AttributeKey, AttributeValue); 2], BusError> {
    Ok([
        (attr_key(ATTR_MAX_SLICE_LEN, channel, node)?, attr_value(ATTR_MAX_SLICE_LEN, config.max_slice_len, channel, node)?),
        (attr_key(ATTR_MAX_LOANS, channel, node)?, attr_value(ATTR_MAX_LOANS, config.publisher_max_loans, channel, node)?),
    ])
}

fn read_attr(attrs: &AttributeSet, key: &'static str, channel: &str, node: &RunNode) -> Result<usize, BusError> {
    attrs
        .key_value(&attr_key(key, channel, node)?, 0)
        .and_then(|v| v.to_string().parse().ok())
        .ok_or_else(|| BusError::MissingAttribute { channel: channel.to_string(), run: node.run().id().to_string(), key })
}

/// An event service used only to wake sleepers up (`*/ready`, `*/done`, and the wake-up half
/// of every [`SliceChannel`]).
pub struct Wakeup {
    name: String,
    run: String,
    service: event::PortFactory<ipc::Service>,
}

impl Wakeup {
    /// Opens the event service `name` of the node's run, creating it if needed.
    pub fn open_or_create(node: &RunNode, name: &str) -> Result<Wakeup, BusError> {
        Self::open_or_create_sized(node, name, 16, 16, 36)
    }

    fn open_or_create_sized(node: &RunNode, name: &str, notifiers: usize, listeners: usize, nodes: usize) -> Result<Wakeup, BusError> {
        let sname = service_name(node, name)?;
        let service = node
            .inner()
            .service_builder(&sname)
            .event()
            .max_notifiers(notifiers)
            .max_listeners(listeners)
            .max_nodes(nodes)
            .open_or_create()
            .map_err(|e| BusError::ipc(IpcOp::OpenOrCreateService, format!("{name} (event)"), node.run().id(), e))?;
        Ok(Wakeup { name: name.to_string(), run: node.run().id().to_string(), service })
    }

    fn open_existing(node: &RunNode, name: &str) -> Result<Wakeup, BusError> {
        let sname = service_name(node, name)?;
        let service = node
            .inner()
            .service_builder(&sname)
            .event()
            .open()
            .map_err(|e| BusError::ipc(IpcOp::OpenService, format!("{name} (event)"), node.run().id(), e))?;
        Ok(Wakeup { name: name.to_string(), run: node.run().id().to_string(), service })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// A port that wakes every listener of this event.
    pub fn notifier(&self) -> Result<WakeupNotifier, BusError> {
        let notifier = self
            .service
            .notifier_builder()
            .create()
            .map_err(|e| BusError::ipc(IpcOp::CreateNotifier, &self.name, &self.run, e))?;
        Ok(WakeupNotifier { name: self.name.clone(), run: self.run.clone(), notifier })
    }

    /// A port to sleep on (attach it to a [`Waiter`]).
    pub fn listener(&self) -> Result<WakeupListener, BusError> {
        let listener = self
            .service
            .listener_builder()
            .create()
            .map_err(|e| BusError::ipc(IpcOp::CreateListener, &self.name, &self.run, e))?;
        Ok(WakeupListener { name: self.name.clone(), run: self.run.clone(), listener })
    }
}

/// Wakes the listeners of a [`Wakeup`].
pub struct WakeupNotifier {
    name: String,
    run: String,
    notifier: Notifier<ipc::Service>,
}

impl WakeupNotifier {
    /// Wakes every listener; returns how many were reached.
    pub fn notify(&self) -> Result<usize, BusError> {
        self.notifier.notify().map_err(|e| BusError::ipc(IpcOp::Notify, &self.name, &self.run, e))
    }
}

/// The receiving end of a [`Wakeup`].
pub struct WakeupListener {
    name: String,
    run: String,
    listener: Listener<ipc::Service>,
}

impl WakeupListener {
    /// Consumes pending wake-ups without blocking; returns how many there were.
    pub fn clear(&self) -> Result<u64, BusError> {
        self.listener.try_wait(|_| {}).map_err(|e| BusError::ipc(IpcOp::Receive, &self.name, &self.run, e))
    }
}

/// Anything a [`Waiter`] can sleep on.
pub trait Wakeable {
    #[doc(hidden)]
    fn wakeup_listener(&self) -> &Listener<ipc::Service>;
}

impl Wakeable for WakeupListener {
    fn wakeup_listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }
}

/// How a wait ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitOutcome {
    /// Something was signalled (or samples were already queued).
    Ready,
    /// The timeout passed with nothing signalled.
    TimedOut,
    /// SIGINT or SIGTERM arrived (with the run's signal handling on).
    Interrupted,
}

/// A wait ended by a signal: with signal handling on, every later wait of this process ends
/// at once as well (see `run::TERMINATION_SEEN`).
fn interrupted(signals: SignalHandlingMode) -> WaitOutcome {
    if signals == SignalHandlingMode::HandleTerminationRequests {
        crate::isolation::record_termination();
    }
    WaitOutcome::Interrupted
}

/// A wait set: sleeps until one of its attachments is signalled or a timeout passes.
pub struct Waiter {
    waitset: WaitSet<ipc::Service>,
    signals: SignalHandlingMode,
    what: String,
    run: String,
}

/// Keeps an attachment in its [`Waiter`]; detaches when dropped.
pub struct Attachment<'w, 'a> {
    _guard: WaitSetGuard<'w, 'a, ipc::Service>,
}

impl Waiter {
    /// A wait set with the run's signal handling.
    pub fn new(node: &RunNode) -> Result<Waiter, BusError> {
        let what = format!("waiter of {}", node.name());
        let signals = node.run().signal_handling();
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(signals)
            .create::<ipc::Service>()
            .map_err(|e| BusError::ipc(IpcOp::CreateWaitSet, &what, node.run().id(), e))?;
        Ok(Waiter { waitset, signals, what, run: node.run().id().to_string() })
    }

    /// Adds `w` to the set until the returned guard is dropped.
    pub fn attach<'w, 'a, W: Wakeable>(&'w self, w: &'a W) -> Result<Attachment<'w, 'a>, BusError> {
        let guard = self
            .waitset
            .attach_notification(w.wakeup_listener())
            .map_err(|e| BusError::ipc(IpcOp::AttachWaitSet, &self.what, &self.run, e))?;
        Ok(Attachment { _guard: guard })
    }

    /// Sleeps until an attachment is signalled or `timeout` passes. After `Ready`, drain every
    /// attached subscriber ([`SliceSubscriber::drain`] also consumes its wake-ups).
    pub fn wait(&self, timeout: Duration) -> Result<WaitOutcome, BusError> {
        if crate::isolation::termination_seen(self.signals) {
            return Ok(WaitOutcome::Interrupted);
        }
        let mut fired = false;
        let res = self
            .waitset
            .wait_and_process_once_with_timeout(
                |_| {
                    fired = true;
                    CallbackProgression::Continue
                },
                timeout,
            )
            .map_err(|e| BusError::ipc(IpcOp::Wait, &self.what, &self.run, e))?;
        Ok(match res {
            WaitSetRunResult::Interrupt | WaitSetRunResult::TerminationRequest => interrupted(self.signals),
            _ if fired => WaitOutcome::Ready,
            _ => WaitOutcome::TimedOut,
        })
    }
}

/// A `[u8]` publish/subscribe service with user header `H` and its wake-up event.
pub struct SliceChannel<H: SliceHeader> {
    name: String,
    run: String,
    config: SliceChannelConfig,
    service: publish_subscribe::PortFactory<ipc::Service, [u8], H>,
    wakeup: Wakeup,
    signals: SignalHandlingMode,
}

impl<H: SliceHeader> SliceChannel<H> {
    /// Creates the channel `name` in the node's run with capacity `config`; fails if it exists.
    pub fn create(node: &RunNode, name: &str, config: &SliceChannelConfig) -> Result<Self, BusError> {
        config.validate(name)?;
        let sname = service_name(node, name)?;
        let [(k1, v1), (k2, v2)] = attrs_of(config, name, node)?;
        let attrs = AttributeSpecifier::new()
            .define(&k1, &v1)
            .and_then(|a| a.define(&k2, &v2))
            .map_err(|e| BusError::ipc(IpcOp::CreateService, name, node.run().id(), e))?;
        let service = Self::builder(node, &sname, config)
            .create_with_attributes(&attrs)
            .map_err(|e| BusError::ipc(IpcOp::CreateService, name, node.run().id(), e))?;
        Self::finish(node, name, config.clone(), service, true)
    }

    /// Opens the channel `name`, creating it with `config` if it does not exist yet; an
    /// existing channel must have the same maximum length and loan count.
    pub fn open_or_create(node: &RunNode, name: &str, config: &SliceChannelConfig) -> Result<Self, BusError> {
        config.validate(name)?;
        let sname = service_name(node, name)?;
        let [(k1, v1), (k2, v2)] = attrs_of(config, name, node)?;
        let verifier = AttributeVerifier::new()
            .require(&k1, &v1)
            .and_then(|a| a.require(&k2, &v2))
            .map_err(|e| BusError::ipc(IpcOp::OpenOrCreateService, name, node.run().id(), e))?;
        let service = Self::builder(node, &sname, config)
            .open_or_create_with_attributes(&verifier)
            .map_err(|e| BusError::ipc(IpcOp::OpenOrCreateService, name, node.run().id(), e))?;
        Self::finish(node, name, config.clone(), service, true)
    }

    /// Opens the existing channel `name` with the capacity its creator gave it.
    pub fn open(node: &RunNode, name: &str) -> Result<Self, BusError> {
        let sname = service_name(node, name)?;
        let service = node
            .inner()
            .service_builder(&sname)
            .publish_subscribe::<[u8]>()
            .user_header::<H>()
            .open()
            .map_err(|e| BusError::ipc(IpcOp::OpenService, name, node.run().id(), e))?;
        let attrs = service.attributes();
        let sc = service.static_config();
        let config = SliceChannelConfig {
            max_slice_len: read_attr(attrs, ATTR_MAX_SLICE_LEN, name, node)?,
            publisher_max_loans: read_attr(attrs, ATTR_MAX_LOANS, name, node)?,
            subscriber_buffer: sc.subscriber_max_buffer_size(),
            subscriber_max_borrowed: sc.subscriber_max_borrowed_samples(),
            max_publishers: sc.max_publishers(),
            max_subscribers: sc.max_subscribers(),
            history: sc.history_size(),
            safe_overflow: sc.has_safe_overflow(),
            max_nodes: sc.max_nodes(),
        };
        Self::finish(node, name, config, service, false)
    }

    fn builder(
        node: &RunNode,
        sname: &ServiceName,
        c: &SliceChannelConfig,
    ) -> iceoryx2::service::builder::publish_subscribe::Builder<[u8], H, ipc::Service> {
        node.inner()
            .service_builder(sname)
            .publish_subscribe::<[u8]>()
            .user_header::<H>()
            .max_publishers(c.max_publishers)
            .max_subscribers(c.max_subscribers)
            .subscriber_max_buffer_size(c.subscriber_buffer)
            .subscriber_max_borrowed_samples(c.subscriber_max_borrowed)
            .history_size(c.history)
            .enable_safe_overflow(c.safe_overflow)
            .max_nodes(c.max_nodes)
    }

    fn finish(
        node: &RunNode,
        name: &str,
        config: SliceChannelConfig,
        service: publish_subscribe::PortFactory<ipc::Service, [u8], H>,
        may_create: bool,
    ) -> Result<Self, BusError> {
        let wakeup = if may_create {
            Wakeup::open_or_create_sized(node, name, config.max_publishers.max(1), config.max_subscribers.max(1), config.max_nodes.max(2))?
        } else {
            Wakeup::open_existing(node, name)?
        };
        Ok(SliceChannel { name: name.to_string(), run: node.run().id().to_string(), config, service, wakeup, signals: node.run().signal_handling() })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The channel's capacity (the creator's, for an opened channel).
    pub fn config(&self) -> &SliceChannelConfig {
        &self.config
    }

    /// A publisher that loans up to `max_slice_len` bytes per sample.
    pub fn publisher(&self) -> Result<SlicePublisher<H>, BusError> {
        let publisher = self
            .service
            .publisher_builder()
            .initial_max_slice_len(self.config.max_slice_len)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(self.config.publisher_max_loans)
            .create()
            .map_err(|e| BusError::ipc(IpcOp::CreatePublisher, &self.name, &self.run, e))?;
        let notifier = self.wakeup.notifier()?;
        Ok(SlicePublisher { name: self.name.clone(), run: self.run.clone(), max_len: self.config.max_slice_len, publisher, notifier })
    }

    /// A subscriber with its own wake-up listener.
    pub fn subscriber(&self) -> Result<SliceSubscriber<H>, BusError> {
        let subscriber = self
            .service
            .subscriber_builder()
            .create()
            .map_err(|e| BusError::ipc(IpcOp::CreateSubscriber, &self.name, &self.run, e))?;
        let listener = self.wakeup.listener()?.listener;
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(self.signals)
            .create::<ipc::Service>()
            .map_err(|e| BusError::ipc(IpcOp::CreateWaitSet, &self.name, &self.run, e))?;
        Ok(SliceSubscriber { name: self.name.clone(), run: self.run.clone(), subscriber, listener, waitset, signals: self.signals })
    }
}

/// Sends slices on a [`SliceChannel`] and wakes its subscribers.
pub struct SlicePublisher<H: SliceHeader> {
    name: String,
    run: String,
    max_len: usize,
    publisher: Publisher<ipc::Service, [u8], H>,
    notifier: WakeupNotifier,
}

impl<H: SliceHeader> SlicePublisher<H> {
    /// Largest payload this publisher can loan.
    pub fn max_slice_len(&self) -> usize {
        self.max_len
    }

    /// Loans `len` bytes of shared memory to write a payload into. Larger than the channel's
    /// maximum is [`BusError::PayloadTooLarge`].
    pub fn loan(&self, len: usize) -> Result<SliceLoan<'_, H>, BusError> {
        if len > self.max_len {
            return Err(BusError::PayloadTooLarge { channel: self.name.clone(), run: self.run.clone(), len, max: self.max_len });
        }
        let sample = self.publisher.loan_slice_uninit(len).map_err(|e| BusError::ipc(IpcOp::Loan, &self.name, &self.run, e))?;
        Ok(SliceLoan { sample, publisher: self })
    }

    /// Copies `payload` into a loan and sends it with `header` (for payloads that already
    /// exist elsewhere; write into [`SlicePublisher::loan`] to avoid the copy).
    pub fn publish(&self, header: H, payload: &[u8]) -> Result<usize, BusError> {
        let mut loan = self.loan(payload.len())?;
        *loan.header_mut() = header;
        loan.payload_mut().copy_from_slice(payload);
        loan.send()
    }
}

/// A loaned sample: write the header and payload in place, then [`SliceLoan::send`].
/// Dropping it unsent returns the memory.
pub struct SliceLoan<'p, H: SliceHeader> {
    sample: SampleMutUninit<ipc::Service, [MaybeUninit<u8>], H>,
    publisher: &'p SlicePublisher<H>,
}

impl<H: SliceHeader> SliceLoan<'_, H> {
    pub fn header_mut(&mut self) -> &mut H {
        self.sample.user_header_mut()
    }

    /// The payload in shared memory. Its bytes are unspecified (zeros, or an earlier sample's
    /// bytes) until written.
    pub fn payload_mut(&mut self) -> &mut [u8] {
        let p = self.sample.payload_mut();
        // SAFETY: the slice lies in a file-backed shared-memory mapping, which the kernel
        // zero-fills and which only ever holds bytes written through this API; every byte
        // is therefore an initialised `u8`, so viewing `[MaybeUninit<u8>]` as `[u8]` is sound.
        unsafe { std::slice::from_raw_parts_mut(p.as_mut_ptr().cast::<u8>(), p.len()) }
    }

    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Delivers the sample to every subscriber and wakes them; returns how many got it.
    pub fn send(self) -> Result<usize, BusError> {
        let p = self.publisher;
        // SAFETY: see `payload_mut`: the bytes are initialised memory; the header was
        // initialised by iceoryx2 with `H::default()` when the sample was loaned.
        let sample = unsafe { self.sample.assume_init() };
        let n = sample.send().map_err(|e| BusError::ipc(IpcOp::Send, &p.name, &p.run, e))?;
        p.notifier.notify()?;
        Ok(n)
    }
}

/// Receives slices from a [`SliceChannel`], sleeping on its wake-up event.
pub struct SliceSubscriber<H: SliceHeader> {
    name: String,
    run: String,
    subscriber: Subscriber<ipc::Service, [u8], H>,
    listener: Listener<ipc::Service>,
    waitset: WaitSet<ipc::Service>,
    signals: SignalHandlingMode,
}

impl<H: SliceHeader> Wakeable for SliceSubscriber<H> {
    fn wakeup_listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }
}

impl<H: SliceHeader> SliceSubscriber<H> {
    /// The next queued sample, without blocking.
    pub fn receive(&self) -> Result<Option<SliceSample<H>>, BusError> {
        let s = self.subscriber.receive().map_err(|e| BusError::ipc(IpcOp::Receive, &self.name, &self.run, e))?;
        Ok(s.map(|sample| SliceSample { sample, _h: PhantomData }))
    }

    /// Consumes pending wake-ups, then hands every queued sample to `f`; returns how many.
    pub fn drain(&self, mut f: impl FnMut(SliceSample<H>)) -> Result<usize, BusError> {
        self.clear_wakeups()?;
        let mut n = 0;
        while let Some(s) = self.receive()? {
            f(s);
            n += 1;
        }
        Ok(n)
    }

    /// Whether samples are queued.
    pub fn has_samples(&self) -> Result<bool, BusError> {
        self.subscriber.has_samples().map_err(|e| BusError::ipc(IpcOp::Receive, &self.name, &self.run, e))
    }

    /// Sleeps until a sample is queued or `timeout` passes (a WaitSet on the channel's event;
    /// returns at once if samples are already queued). `Ready` means a sample can be
    /// received: wake-ups for samples already taken are consumed and slept through.
    pub fn wait(&self, timeout: Duration) -> Result<WaitOutcome, BusError> {
        let start = std::time::Instant::now();
        loop {
            if crate::isolation::termination_seen(self.signals) {
                return Ok(WaitOutcome::Interrupted);
            }
            // Wake-ups first, then the queue: a sample sent in between leaves its wake-up
            // pending, so the next sleep returns at once; none is missed.
            self.clear_wakeups()?;
            if self.has_samples()? {
                return Ok(WaitOutcome::Ready);
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Ok(WaitOutcome::TimedOut);
            }
            let guard = self
                .waitset
                .attach_notification(&self.listener)
                .map_err(|e| BusError::ipc(IpcOp::AttachWaitSet, &self.name, &self.run, e))?;
            let mut fired = false;
            let res = self
                .waitset
                .wait_and_process_once_with_timeout(
                    |_| {
                        fired = true;
                        CallbackProgression::Continue
                    },
                    left,
                )
                .map_err(|e| BusError::ipc(IpcOp::Wait, &self.name, &self.run, e))?;
            drop(guard);
            match res {
                WaitSetRunResult::Interrupt | WaitSetRunResult::TerminationRequest => return Ok(interrupted(self.signals)),
                _ if fired => continue,
                _ => return Ok(if self.has_samples()? { WaitOutcome::Ready } else { WaitOutcome::TimedOut }),
            }
        }
    }

    fn clear_wakeups(&self) -> Result<u64, BusError> {
        self.listener.try_wait(|_| {}).map_err(|e| BusError::ipc(IpcOp::Receive, &self.name, &self.run, e))
    }
}

/// A received sample, read in place in shared memory. Holding it keeps the slot borrowed
/// (at most `subscriber_max_borrowed` at once).
pub struct SliceSample<H: SliceHeader> {
    sample: Sample<ipc::Service, [u8], H>,
    _h: PhantomData<H>,
}

impl<H: SliceHeader> SliceSample<H> {
    pub fn header(&self) -> &H {
        self.sample.user_header()
    }

    pub fn payload(&self) -> &[u8] {
        self.sample.payload()
    }

    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
