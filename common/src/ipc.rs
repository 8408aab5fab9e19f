//! Service names and the one place where every iceoryx2 service is opened.
//!
//! iceoryx2 refuses to open a service whose quality-of-service settings differ from the ones it was
//! created with, so every process opens a service through [`open`] with the settings of its [`Topic`].
//! Names are `<prefix>/<topic>`; the prefix (default `fkd`, config `ipc.prefix`) lets tests and several
//! cars on one machine run side by side.
//!
//! **Wake-ups.** Beside each publish-subscribe service runs an iceoryx2 *event* service of the same name
//! ([`open_event`]). [`Pub::send`] notifies it after every sample; [`Sub::wait`] sleeps in the kernel on its
//! listener until a notification or a timeout, so a process with nothing to do costs nothing and a sample
//! is taken within a wake-up (tens of µs) of its publication instead of a poll interval. A publisher in another
//! language does the same: publish the sample, then `notify()` a notifier of the event service with the
//! topic's name (default event id 0). A publisher that does not notify is still received, at the waiting
//! process's timeout.

use core::fmt::Debug;

use core::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;

use crate::messages::*;
use crate::producer::ProducerId;

/// A service of the system: its name below the prefix and its buffer sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Topic {
    pub name: &'static str,
    /// Samples the publisher keeps for subscribers that join late.
    pub history: usize,
    /// Samples a process's subscriber holds before the oldest is overwritten.
    pub buffer: usize,
    /// Samples an observer's subscriber holds (recorder, monitor: [`Sub::observer`]): at least 5 s, so a
    /// stalled observer loses nothing.
    pub deep: usize,
}

/// Pose and twist measurements (200 Hz).
pub const SENSOR: Topic = Topic { name: "sensor", history: 0, buffer: 64, deep: 1000 };
/// VESC telemetry (executor rate).
pub const TELEMETRY: Topic = Topic { name: "telemetry", history: 0, buffer: 16, deep: 100 };
/// State estimates: the state ring buffer, 5 s at 200 Hz kept for late joiners.
pub const STATE: Topic = Topic { name: "state", history: 1000, buffer: 1000, deep: 1000 };
/// Optimizer plans.
pub const PLAN: Topic = Topic { name: "plan", history: 1, buffer: 8, deep: 100 };
/// Control queue with absolute slot times (updater or teleop → executor).
pub const QUEUE: Topic = Topic { name: "queue", history: 1, buffer: 8, deep: 100 };
/// What the executor sent, after limits.
pub const ACTUATION: Topic = Topic { name: "actuation", history: 0, buffer: 64, deep: 100 };
/// Simulator ground truth, for evaluation only.
pub const TRUTH: Topic = Topic { name: "truth", history: 0, buffer: 256, deep: 500 };

impl Topic {
    /// The largest buffer any subscriber may ask for (the service's setting).
    pub fn max_buffer(&self) -> usize {
        self.buffer.max(self.deep).max(self.history).max(1)
    }
}

/// Every topic, in pipeline order (for the monitor and recorder).
pub const ALL_TOPICS: [Topic; 7] = [SENSOR, TELEMETRY, STATE, PLAN, QUEUE, ACTUATION, TRUTH];

const MAX_PUBLISHERS: usize = 4;
const MAX_SUBSCRIBERS: usize = 16;
const MAX_NODES: usize = 32;

/// The message type carried by each topic, checked at compile time where a topic is opened.
pub trait TopicType: Debug + ZeroCopySend + Copy + 'static {}
impl TopicType for SensorSample {}
impl TopicType for VescTelemetry {}
impl TopicType for StateEstimate {}
impl TopicType for ControlPlan {}
impl TopicType for ControlQueue {}
impl TopicType for Actuation {}
impl TopicType for GroundTruth {}

/// A failure to set up shared-memory communication, naming the service or node.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("invalid iceoryx2 name {name:?}: {reason}")]
    BadName { name: String, reason: String },
    #[error("cannot create iceoryx2 node {name:?}: {reason}")]
    Node { name: String, reason: String },
    #[error("cannot open service {service:?} (payload {payload}): {reason}")]
    Service { service: String, payload: &'static str, reason: String },
    #[error("cannot create {what} on service {service:?}: {reason}")]
    Port { service: String, what: &'static str, reason: String },
    #[error("cannot send on service {service:?}: {reason}")]
    Send { service: String, reason: String },
    #[error("cannot receive on service {service:?}: {reason}")]
    Receive { service: String, reason: String },
    #[error("cannot notify the event service {service:?} (the sample was sent): {reason}")]
    Notify { service: String, reason: String },
    #[error("cannot wait on the event service {service:?}: {reason}")]
    Wait { service: String, reason: String },
}

pub type Node = iceoryx2::node::Node<ipc::Service>;

/// `<prefix>/<topic>`.
pub fn service_name(prefix: &str, topic: &Topic) -> String {
    format!("{prefix}/{}", topic.name)
}

/// The node name of process `name` in the system with service prefix `prefix`: `name@prefix`, so the
/// monitor can tell the nodes of one system from another's.
pub fn node_name(name: &str, prefix: &str) -> String {
    format!("{name}@{prefix}")
}

/// A node named [`node_name`], with iceoryx2's own signal handling disabled: processes install their own
/// SIGINT/SIGTERM handlers with `signal-hook` (see DEPS.md).
///
/// iceoryx2's own log output is limited to errors unless `IOX2_LOG_LEVEL` says otherwise.
pub fn node(name: &str, prefix: &str) -> Result<Node, IpcError> {
    set_log_level_from_env_or(LogLevel::Error);
    let full = node_name(name, prefix);
    let name = full.as_str();
    let node_name: NodeName =
        name.try_into().map_err(|e| IpcError::BadName { name: name.to_string(), reason: format!("{e:?}") })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| IpcError::Node { name: name.to_string(), reason: format!("{e:?}{}", access_hint()) })
}

/// Why a node may not be creatable: iceoryx2's files (in `/tmp/iceoryx2`, owner-only) belong to another
/// account. Only the account that runs the car may use its services (docs/reliability.md).
fn access_hint() -> String {
    const ROOT: &str = "/tmp/iceoryx2";
    match std::fs::read_dir(std::path::Path::new(ROOT).join("nodes")) {
        Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => format!(
            " ({ROOT} belongs to another account: only the account that runs the car's processes may use \
             their services)"
        ),
        _ => String::new(),
    }
}

/// `name (pid N)` of the node a publisher `id` belongs to, as far as iceoryx2 still knows them.
fn node_label(node: &iceoryx2::identifiers::UniqueNodeId, id: ProducerId) -> String {
    let pid = node.pid::<ipc::Service>().map(|p| p.value()).ok();
    let mut name = None;
    let _ = iceoryx2::node::Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Alive(v) = &state {
            if v.id() == node {
                name = v.details().as_ref().map(|d| d.name().to_string());
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    });
    match (name, pid) {
        (Some(n), Some(p)) => format!("{n} (pid {p})"),
        (Some(n), None) => n,
        (None, Some(p)) => format!("a publisher of pid {p}"),
        (None, None) => format!("publisher {id:x}"),
    }
}

/// Opens (or creates) the service of `topic` with the settings every process shares.
pub fn open<T: TopicType>(
    node: &Node,
    prefix: &str,
    topic: &Topic,
) -> Result<PortFactory<ipc::Service, T, ()>, IpcError> {
    let name = service_name(prefix, topic);
    let service_name: ServiceName =
        name.as_str().try_into().map_err(|e| IpcError::BadName { name: name.clone(), reason: format!("{e:?}") })?;
    node.service_builder(&service_name)
        .publish_subscribe::<T>()
        .history_size(topic.history)
        .subscriber_max_buffer_size(topic.max_buffer())
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: name,
            // SAFETY: type_name only returns a static string.
            payload: unsafe { <T as ZeroCopySend>::type_name() },
            reason: format!("{e:?}"),
        })
}

/// Opens (or creates) the event service beside `topic`'s publish-subscribe service: the same name, the
/// settings every process shares.
pub fn open_event(node: &Node, prefix: &str, topic: &Topic) -> Result<EventFactory<ipc::Service>, IpcError> {
    let name = service_name(prefix, topic);
    let service_name: ServiceName =
        name.as_str().try_into().map_err(|e| IpcError::BadName { name: name.clone(), reason: format!("{e:?}") })?;
    node.service_builder(&service_name)
        .event()
        .max_notifiers(MAX_PUBLISHERS)
        .max_listeners(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| IpcError::Service { service: name, payload: "event", reason: format!("{e:?}") })
}

/// A publisher on `topic` that stamps nothing itself: callers fill `seq` and times. Every sample is
/// followed by a notification on the topic's event service (module docs).
pub struct Pub<T: TopicType> {
    service: String,
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    _factory: PortFactory<ipc::Service, T, ()>,
    _event: EventFactory<ipc::Service>,
}

impl<T: TopicType> Pub<T> {
    pub fn new(node: &Node, prefix: &str, topic: &Topic) -> Result<Self, IpcError> {
        let factory = open::<T>(node, prefix, topic)?;
        let service = service_name(prefix, topic);
        let publisher = factory.publisher_builder().create().map_err(|e| IpcError::Port {
            service: service.clone(),
            what: "publisher",
            reason: format!("{e:?}"),
        })?;
        let event = open_event(node, prefix, topic)?;
        let notifier = event.notifier_builder().create().map_err(|e| IpcError::Port {
            service: service.clone(),
            what: "notifier",
            reason: format!("{e:?}"),
        })?;
        Ok(Self { service, publisher, notifier, _factory: factory, _event: event })
    }

    /// Sends a copy of `value` to every subscriber (no allocation), then wakes the waiting ones.
    pub fn send(&self, value: &T) -> Result<(), IpcError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| IpcError::Send { service: self.service.clone(), reason: format!("{e:?}") })?;
        let sample = sample.write_payload(*value);
        sample.send().map_err(|e| IpcError::Send { service: self.service.clone(), reason: format!("{e:?}") })?;
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(|e| IpcError::Notify { service: self.service.clone(), reason: format!("{e:?}") })
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}

/// A subscriber on `topic`, with a listener on its event service for [`Sub::wait`].
pub struct Sub<T: TopicType> {
    service: String,
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
    _factory: PortFactory<ipc::Service, T, ()>,
    _event: EventFactory<ipc::Service>,
}

impl<T: TopicType> Sub<T> {
    /// A process's subscriber: holds `topic.buffer` samples.
    pub fn new(node: &Node, prefix: &str, topic: &Topic) -> Result<Self, IpcError> {
        Self::with_buffer(node, prefix, topic, topic.buffer.max(topic.history).max(1))
    }

    /// An observer's subscriber (recorder, monitor): holds `topic.deep` samples, so a stall of a few
    /// seconds loses nothing.
    pub fn observer(node: &Node, prefix: &str, topic: &Topic) -> Result<Self, IpcError> {
        Self::with_buffer(node, prefix, topic, topic.max_buffer())
    }

    fn with_buffer(node: &Node, prefix: &str, topic: &Topic, buffer: usize) -> Result<Self, IpcError> {
        let factory = open::<T>(node, prefix, topic)?;
        let service = service_name(prefix, topic);
        let subscriber = factory.subscriber_builder().buffer_size(buffer).create().map_err(|e| IpcError::Port {
            service: service.clone(),
            what: "subscriber",
            reason: format!("{e:?}"),
        })?;
        let event = open_event(node, prefix, topic)?;
        let listener = event.listener_builder().create().map_err(|e| IpcError::Port {
            service: service.clone(),
            what: "listener",
            reason: format!("{e:?}"),
        })?;
        Ok(Self { service, subscriber, listener, _factory: factory, _event: event })
    }

    /// Sleeps in the kernel until a publisher notifies this topic or `timeout` passes; returns at once
    /// when a sample is already pending. A wake-up is a hint: [`Sub::recv`] may still find nothing (a
    /// notification of a sample already taken), and a publisher that does not notify is only seen at the
    /// timeout. Pending notifications are consumed, so the next wait sleeps. A signal (SIGTERM on shutdown)
    /// ends the wait early like a notification: the caller looks at its shutdown flag.
    pub fn wait(&self, timeout: Duration) -> Result<(), IpcError> {
        let err = |e: &dyn Debug| IpcError::Wait { service: self.service.clone(), reason: format!("{e:?}") };
        let pending = self.subscriber.has_samples().map_err(|e| err(&e))?;
        if pending {
            self.listener.try_wait(|_| {}).map_err(|e| err(&e))?;
        } else {
            match self.listener.timed_wait(|_| {}, timeout) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(err(&e)),
            }
        }
        Ok(())
    }

    /// The next sample in arrival order, copied out, with the id of the publisher that sent it (for a
    /// [`crate::producer::ProducerGate`]; [`Sub::publisher_name`] names it).
    pub fn recv_from(&self) -> Result<Option<(T, ProducerId)>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Ok(Some((*sample.payload(), sample.header().publisher_id().value()))),
            Ok(None) => Ok(None),
            Err(e) => Err(IpcError::Receive { service: self.service.clone(), reason: format!("{e:?}") }),
        }
    }

    /// The node and process of publisher `id` on this service, as `name (pid N)`, for a log line: `None`
    /// once the publisher is gone. Allocates; not for a control loop's every period.
    pub fn publisher_name(&self, id: ProducerId) -> Option<String> {
        let mut name = None;
        self._factory.dynamic_config().list_publishers(|p| {
            if p.publisher_id.value() == id {
                name = Some(node_label(&p.node_id, id));
                return CallbackProgression::Stop;
            }
            CallbackProgression::Continue
        });
        name
    }

    /// [`Sub::publisher_name`], or `publisher <id> (gone)` once it left: for a log line.
    pub fn publisher_label(&self, id: ProducerId) -> String {
        self.publisher_name(id).unwrap_or_else(|| format!("publisher {id:x} (gone)"))
    }

    /// Every publisher on this service now, named as [`Sub::publisher_name`] (for the monitor).
    pub fn publishers(&self) -> Vec<String> {
        let mut names = Vec::new();
        self._factory.dynamic_config().list_publishers(|p| {
            names.push(node_label(&p.node_id, p.publisher_id.value()));
            CallbackProgression::Continue
        });
        names
    }

    /// The next sample in arrival order, copied out.
    pub fn recv(&self) -> Result<Option<T>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Ok(Some(*sample.payload())),
            Ok(None) => Ok(None),
            Err(e) => Err(IpcError::Receive { service: self.service.clone(), reason: format!("{e:?}") }),
        }
    }

    /// Drains every pending sample and returns the newest one (or `None` when nothing arrived).
    pub fn latest(&self) -> Result<Option<T>, IpcError> {
        let mut newest = None;
        while let Some(v) = self.recv()? {
            newest = Some(v);
        }
        Ok(newest)
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}
