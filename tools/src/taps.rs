//! Taps on every service of a system, for the tools that watch it (`fkd-monitor`, `fkd-viz`): observer
//! subscribers (deep buffers: a watcher never slows a publisher, and a stall of a few seconds loses
//! nothing) whose samples come out as [`Record`]s, and the list of the system's nodes.

use fkd_common::ipc::{self, IpcError, Sub};
use fkd_common::record::Record;
use fkd_common::*;
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;

/// One observer subscriber per service of the system.
pub struct Taps {
    sensor: Sub<SensorSample>,
    telemetry: Sub<VescTelemetry>,
    state: Sub<StateEstimate>,
    plan: Sub<ControlPlan>,
    queue: Sub<ControlQueue>,
    actuation: Sub<Actuation>,
    truth: Sub<GroundTruth>,
}

impl Taps {
    /// Subscribes to every service of `prefix`. The state service replays its history to a new subscriber;
    /// that history is skipped (it is not live traffic).
    pub fn open(node: &ipc::Node, prefix: &str) -> Result<Self, IpcError> {
        let taps = Taps {
            sensor: Sub::observer(node, prefix, &ipc::SENSOR)?,
            telemetry: Sub::observer(node, prefix, &ipc::TELEMETRY)?,
            state: Sub::observer(node, prefix, &ipc::STATE)?,
            plan: Sub::observer(node, prefix, &ipc::PLAN)?,
            queue: Sub::observer(node, prefix, &ipc::QUEUE)?,
            actuation: Sub::observer(node, prefix, &ipc::ACTUATION)?,
            truth: Sub::observer(node, prefix, &ipc::TRUTH)?,
        };
        while taps.state.recv()?.is_some() {}
        Ok(taps)
    }

    /// Hands every pending sample to `f`, service by service; returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(Record)) -> Result<usize, IpcError> {
        let mut n = 0;
        let mut each = |r: Record| {
            n += 1;
            f(r)
        };
        while let Some(x) = self.sensor.recv()? {
            each(Record::Sensor(x));
        }
        while let Some(x) = self.telemetry.recv()? {
            each(Record::Telemetry(x));
        }
        while let Some(x) = self.state.recv()? {
            each(Record::State(x));
        }
        while let Some(x) = self.plan.recv()? {
            each(Record::Plan(Box::new(x)));
        }
        while let Some(x) = self.queue.recv()? {
            each(Record::Queue(Box::new(x)));
        }
        while let Some(x) = self.actuation.recv()? {
            each(Record::Actuation(x));
        }
        while let Some(x) = self.truth.recv()? {
            each(Record::Truth(x));
        }
        Ok(n)
    }
}

/// The nodes of the system `prefix` (`name@prefix`, listed without the suffix), alive and dead, except
/// those whose name starts with `except` (the watcher itself).
pub fn nodes(prefix: &str, except: &str) -> (Vec<String>, Vec<String>) {
    let suffix = format!("@{prefix}");
    let (mut alive, mut dead) = (Vec::new(), Vec::new());
    let _ = iceoryx2::node::Node::<iceoryx2::service::ipc::Service>::list(Config::global_config(), |state| {
        let (name, list) = match &state {
            NodeState::Alive(v) => (v.details().as_ref().map(|d| d.name().to_string()), &mut alive),
            NodeState::Dead(v) => (v.details().as_ref().map(|d| d.name().to_string()), &mut dead),
            _ => return CallbackProgression::Continue,
        };
        if let Some(n) = name.filter(|n| n.ends_with(&suffix) && !n.starts_with(except)) {
            list.push(n.trim_end_matches(&suffix).to_string());
        }
        CallbackProgression::Continue
    });
    alive.sort();
    dead.sort();
    (alive, dead)
}
