//! Taps on every service of a system, for the tools that watch it (`fkd-monitor`, `fkd-viz`): observer
//! subscribers (deep buffers: a watcher never slows a publisher, and a stall of a few seconds loses
//! nothing) whose samples come out as [`Record`]s, the list of the system's nodes, and their processes' CPU
//! shares.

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
    /// The publishers on `queue` and `plan` now (more than one: a second program sends controls; the
    /// executor and the updater follow one of them, `fkd_common::producer`).
    pub fn producers(&self) -> (Vec<String>, Vec<String>) {
        (self.queue.publishers(), self.plan.publishers())
    }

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

/// The alive nodes of the system `prefix` with the process id that created each (`name` without the
/// suffix), except those whose name starts with `except`.
pub fn node_pids(prefix: &str, except: &str) -> Vec<(String, i32)> {
    let suffix = format!("@{prefix}");
    let mut out = Vec::new();
    let _ = iceoryx2::node::Node::<iceoryx2::service::ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Alive(v) = &state {
            let name = v.details().as_ref().map(|d| d.name().to_string());
            if let (Some(n), Ok(pid)) = (name, v.id().pid::<iceoryx2::service::ipc::Service>()) {
                if n.ends_with(&suffix) && !n.starts_with(except) {
                    out.push((n.trim_end_matches(&suffix).to_string(), pid.value()));
                }
            }
        }
        CallbackProgression::Continue
    });
    out.sort();
    out
}

/// CPU time of a process [ns] from `/proc/<pid>/stat` (utime + stime, in clock ticks).
pub fn cpu_time_ns(pid: i32) -> Result<u64, String> {
    let p = format!("/proc/{pid}/stat");
    let s = std::fs::read_to_string(&p).map_err(|e| format!("{p}: {e}"))?;
    let rest = &s[s.rfind(')').ok_or(format!("{p}: {s:?}"))? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<u64>().ok()).ok_or(format!("{p}: field {}", i + 3));
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
    Ok((ticks(11)? + ticks(12)?) * 1_000_000_000 / hz)
}

/// One process's share of one CPU between two samples [%] (100: a whole core).
#[derive(Debug, Clone, serde::Serialize, PartialEq)]
pub struct ProcessCpu {
    pub name: String,
    pub pid: i32,
    pub percent: f64,
}

/// CPU shares of processes from their CPU time between successive [`CpuShares::sample`] calls.
#[derive(Debug, Default)]
pub struct CpuShares {
    last: std::collections::HashMap<i32, (u64, u64)>,
}

impl CpuShares {
    /// The share of each process since its last sample (a process seen for the first time is left out;
    /// one that cannot be read, e.g. gone, too).
    pub fn sample(&mut self, procs: &[(String, i32)], now_ns: u64) -> Vec<ProcessCpu> {
        let mut out = Vec::new();
        let mut next = std::collections::HashMap::new();
        for (name, pid) in procs {
            let Ok(cpu) = cpu_time_ns(*pid) else { continue };
            if let Some(&(c0, t0)) = self.last.get(pid) {
                if now_ns > t0 {
                    let percent = 100.0 * cpu.saturating_sub(c0) as f64 / (now_ns - t0) as f64;
                    out.push(ProcessCpu { name: name.clone(), pid: *pid, percent });
                }
            }
            next.insert(*pid, (cpu, now_ns));
        }
        self.last = next;
        out
    }
}
