//! Lockstep: the sim, estimator, executor and a control source — the random teleop policy (data collection)
//! or any [`Planner`] behind the updater (closed-loop control) — stepped in simulated time in one process, the
//! same cores the live processes run. The serial line between the executor and the simulated VESC is an
//! in-memory loopback; IPC is replaced by passing messages directly, with the same timestamps and provenance
//! the live processes would stamp. Every message goes to a [`Sink`]: a recording [`Writer`] (the same format
//! as `fkd-record`), or a [`Trace`] that keeps what the evaluation needs.
//!
//! **Planner driver** (what `fkd-optimizer` + `fkd-updater` do live, in simulated time):
//! every valid, fresh state estimate goes into a [`StateHistory`]; when the planner is free and a replan is due
//! it resamples the history at the planner's τ (the newest estimate is the origin ξ at its measurement time),
//! calls [`Planner::plan`], and charges the solve's latency to simulated time (`[lockstep] latency`: `fixed`
//! seconds, deterministic, or `measured` wall-clock time, rounded up to the 1 ms tick). The `ControlPlan` is
//! published at solve start + latency, with the provenance of its origin estimate, and passes through the
//! [`UpdaterCore`] (drop the elapsed controls, absolute slot times) to the executor's queue. The next solve
//! starts when the plan is published and a new estimate has come since the last solve's origin (as
//! `fkd-optimizer`: one plan per estimate), or `min_replan_period_s` after the previous start if that is later
//! (default 0: as fast as it solves and the estimates come). Before each solve the driver tells the planner its
//! committed controls ([`Commitment`], `[optimizer.commit]`): the executor's actuations and the queue in force up
//! to the time the plan will be published (solve start + the latency charged: the fixed latency, or with
//! measured latency the last solve's). A planner error publishes nothing (counted): the executor runs out its
//! queue and its watchdog brakes, as live.

use std::collections::VecDeque;
use std::time::Instant;

use fkd_common::clock::s_to_ns;
use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::estimate_flags::VALID;
use fkd_common::geometry::Path;
use fkd_common::record::{RecordError, Stream, Writer};
use fkd_common::{
    Actuation, Control, ControlPlan, ControlQueue, GroundTruth, SensorSample, State, StateEstimate, VescTelemetry,
};
use fkd_estimator::{EstimatorConfig, EstimatorCore};
use fkd_executor::core::{ExecutorConfig, ExecutorCore};
use fkd_executor::link::{LinkError, VescLink};
use fkd_executor::Executor;
use fkd_optimizer::commit::Commitment;
use fkd_optimizer::config::{CommitConfig, OptimizerConfig};
use fkd_optimizer::correction::{Gains, Hindcast};
use fkd_optimizer::history::StateHistory;
use fkd_optimizer::plan_message::control_plan;
use fkd_optimizer::{Plan, Planner, HISTORY};
use fkd_sim::world::SimWorld;
use fkd_sim::SimParams;
use fkd_updater::{UpdaterConfig, UpdaterCore};
use serde::Deserialize;

use crate::teleop::{constant_queue, RandomPolicy, TeleopConfig};

/// The serial line as two byte queues.
#[derive(Debug, Default)]
pub struct Loopback {
    pub to_vesc: Vec<u8>,
    pub from_vesc: VecDeque<u8>,
}

impl VescLink for Loopback {
    fn maintain(&mut self, _now_ns: u64) -> Option<String> {
        None
    }
    fn write_all(&mut self, bytes: &[u8], _now_ns: u64) -> Result<(), LinkError> {
        self.to_vesc.extend_from_slice(bytes);
        Ok(())
    }
    fn read(&mut self, buf: &mut [u8], _now_ns: u64) -> Result<usize, LinkError> {
        let n = buf.len().min(self.from_vesc.len());
        for (b, x) in buf.iter_mut().zip(self.from_vesc.drain(..n)) {
            *b = x;
        }
        Ok(n)
    }
    fn is_open(&self) -> bool {
        true
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LockstepError {
    #[error(transparent)]
    Config(#[from] fkd_common::config::ConfigError),
    #[error(transparent)]
    Sim(#[from] fkd_sim::params::SimConfigError),
    #[error("{0}")]
    Param(String),
    #[error(transparent)]
    Record(#[from] RecordError),
}

/// Where a lockstep run's messages go. Every method defaults to dropping the message.
pub trait Sink {
    fn sensor(&mut self, _m: &SensorSample) -> Result<(), RecordError> {
        Ok(())
    }
    fn state(&mut self, _m: &StateEstimate) -> Result<(), RecordError> {
        Ok(())
    }
    fn plan(&mut self, _m: &ControlPlan) -> Result<(), RecordError> {
        Ok(())
    }
    fn queue(&mut self, _m: &ControlQueue) -> Result<(), RecordError> {
        Ok(())
    }
    fn actuation(&mut self, _m: &Actuation) -> Result<(), RecordError> {
        Ok(())
    }
    fn telemetry(&mut self, _m: &VescTelemetry) -> Result<(), RecordError> {
        Ok(())
    }
    /// Ground truth, at `[sim] truth_hz`.
    fn truth(&mut self, _m: &GroundTruth) -> Result<(), RecordError> {
        Ok(())
    }
    fn flush(&mut self) -> Result<(), RecordError> {
        Ok(())
    }
}

/// Drops everything.
impl Sink for () {}

/// Forwards to the sink borrowed.
impl<S: Sink + ?Sized> Sink for &mut S {
    fn sensor(&mut self, m: &SensorSample) -> Result<(), RecordError> {
        (**self).sensor(m)
    }
    fn state(&mut self, m: &StateEstimate) -> Result<(), RecordError> {
        (**self).state(m)
    }
    fn plan(&mut self, m: &ControlPlan) -> Result<(), RecordError> {
        (**self).plan(m)
    }
    fn queue(&mut self, m: &ControlQueue) -> Result<(), RecordError> {
        (**self).queue(m)
    }
    fn actuation(&mut self, m: &Actuation) -> Result<(), RecordError> {
        (**self).actuation(m)
    }
    fn telemetry(&mut self, m: &VescTelemetry) -> Result<(), RecordError> {
        (**self).telemetry(m)
    }
    fn truth(&mut self, m: &GroundTruth) -> Result<(), RecordError> {
        (**self).truth(m)
    }
    fn flush(&mut self) -> Result<(), RecordError> {
        (**self).flush()
    }
}

/// Every message to both sinks (an evaluation's trace and a recording of the same run).
impl<A: Sink, B: Sink> Sink for (A, B) {
    fn sensor(&mut self, m: &SensorSample) -> Result<(), RecordError> {
        self.0.sensor(m)?;
        self.1.sensor(m)
    }
    fn state(&mut self, m: &StateEstimate) -> Result<(), RecordError> {
        self.0.state(m)?;
        self.1.state(m)
    }
    fn plan(&mut self, m: &ControlPlan) -> Result<(), RecordError> {
        self.0.plan(m)?;
        self.1.plan(m)
    }
    fn queue(&mut self, m: &ControlQueue) -> Result<(), RecordError> {
        self.0.queue(m)?;
        self.1.queue(m)
    }
    fn actuation(&mut self, m: &Actuation) -> Result<(), RecordError> {
        self.0.actuation(m)?;
        self.1.actuation(m)
    }
    fn telemetry(&mut self, m: &VescTelemetry) -> Result<(), RecordError> {
        self.0.telemetry(m)?;
        self.1.telemetry(m)
    }
    fn truth(&mut self, m: &GroundTruth) -> Result<(), RecordError> {
        self.0.truth(m)?;
        self.1.truth(m)
    }
    fn flush(&mut self) -> Result<(), RecordError> {
        self.0.flush()?;
        self.1.flush()
    }
}

/// A sink that may be absent (a run recorded only when asked).
impl<S: Sink> Sink for Option<S> {
    fn sensor(&mut self, m: &SensorSample) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.sensor(m))
    }
    fn state(&mut self, m: &StateEstimate) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.state(m))
    }
    fn plan(&mut self, m: &ControlPlan) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.plan(m))
    }
    fn queue(&mut self, m: &ControlQueue) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.queue(m))
    }
    fn actuation(&mut self, m: &Actuation) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.actuation(m))
    }
    fn telemetry(&mut self, m: &VescTelemetry) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.telemetry(m))
    }
    fn truth(&mut self, m: &GroundTruth) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.truth(m))
    }
    fn flush(&mut self) -> Result<(), RecordError> {
        self.as_mut().map_or(Ok(()), |s| s.flush())
    }
}

/// Records every stream.
impl Sink for Writer {
    fn sensor(&mut self, m: &SensorSample) -> Result<(), RecordError> {
        self.write(Stream::Sensor, m)
    }
    fn state(&mut self, m: &StateEstimate) -> Result<(), RecordError> {
        self.write(Stream::State, m)
    }
    fn plan(&mut self, m: &ControlPlan) -> Result<(), RecordError> {
        self.write(Stream::Plan, m)
    }
    fn queue(&mut self, m: &ControlQueue) -> Result<(), RecordError> {
        self.write(Stream::Queue, m)
    }
    fn actuation(&mut self, m: &Actuation) -> Result<(), RecordError> {
        self.write(Stream::Actuation, m)
    }
    fn telemetry(&mut self, m: &VescTelemetry) -> Result<(), RecordError> {
        self.write(Stream::Telemetry, m)
    }
    fn truth(&mut self, m: &GroundTruth) -> Result<(), RecordError> {
        self.write(Stream::Truth, m)
    }
    fn flush(&mut self) -> Result<(), RecordError> {
        Writer::flush(self)
    }
}

/// What the evaluation keeps of a run: the ground truth (at `[sim] truth_hz`, 100 Hz by default: 10 kB per
/// second of driving), every executor period's actuation (20 Hz), and the newest queue and plan.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    pub truth: Vec<GroundTruth>,
    pub actuation: Vec<Actuation>,
    pub last_queue: Option<ControlQueue>,
    pub last_plan: Option<Box<ControlPlan>>,
    pub plans: u64,
    pub queues: u64,
}

impl Sink for Trace {
    fn plan(&mut self, m: &ControlPlan) -> Result<(), RecordError> {
        self.plans += 1;
        match &mut self.last_plan {
            Some(p) => **p = *m,
            None => self.last_plan = Some(Box::new(*m)),
        }
        Ok(())
    }
    fn queue(&mut self, m: &ControlQueue) -> Result<(), RecordError> {
        self.queues += 1;
        self.last_queue = Some(*m);
        Ok(())
    }
    fn actuation(&mut self, m: &Actuation) -> Result<(), RecordError> {
        self.actuation.push(*m);
        Ok(())
    }
    fn truth(&mut self, m: &GroundTruth) -> Result<(), RecordError> {
        self.truth.push(*m);
        Ok(())
    }
}

/// How a solve's latency is charged to simulated time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LatencyMode {
    /// `latency_s` for every solve: deterministic.
    Fixed,
    /// The solve's wall-clock time (rounded up to the 1 ms tick): realistic, not reproducible.
    Measured,
}

/// `[lockstep]`: the planner driver.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LockstepConfig {
    pub latency: LatencyMode,
    pub latency_s: f64,
    pub min_replan_period_s: f64,
    pub history_s: f64,
    pub history_max_gap_s: f64,
    pub max_state_age_s: f64,
}

impl LockstepConfig {
    pub fn validate(&self) -> Result<(), LockstepError> {
        let bad = |key: &str, v: f64, what: &str| {
            Err(LockstepError::Param(format!("lockstep parameter `lockstep.{key}` = {v}: expected {what}")))
        };
        if !(self.latency_s.is_finite() && (0.0..=1.0).contains(&self.latency_s)) {
            return bad("latency_s", self.latency_s, "a number of seconds in [0, 1]");
        }
        if !(self.min_replan_period_s.is_finite() && (0.0..=1.0).contains(&self.min_replan_period_s)) {
            return bad("min_replan_period_s", self.min_replan_period_s, "a number of seconds in [0, 1]");
        }
        if self.latency == LatencyMode::Fixed && self.latency_s + self.min_replan_period_s < 1e-3 {
            return bad("latency_s", self.latency_s, "latency_s + min_replan_period_s >= 0.001 with fixed latency");
        }
        if !(self.history_s.is_finite() && (0.5..=10.0).contains(&self.history_s)) {
            return bad("history_s", self.history_s, "a number of seconds in [0.5, 10]");
        }
        for (k, v) in [("history_max_gap_s", self.history_max_gap_s), ("max_state_age_s", self.max_state_age_s)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(k, v, "a positive number of seconds");
            }
        }
        Ok(())
    }
}

/// Counts of the planner driver.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlannerStats {
    /// Calls of `plan`.
    pub solves: u64,
    /// Calls that returned an error (nothing published).
    pub plan_errors: u64,
    /// Replans that were due but had no whole, fresh history (the start, a dropout).
    pub history_unready: u64,
    pub published: u64,
    /// What the updater did with the published plans.
    pub forwarded: u64,
    pub dropped: u64,
    /// Wall-clock solve times [s].
    pub wall_solve_total_s: f64,
    pub wall_solve_max_s: f64,
    /// Simulated time charged per solve [s], summed.
    pub charged_total_s: f64,
    /// Committed controls handed to the planner ([`Planner::commit`]), summed over the solves.
    pub committed_steps: u64,
    /// Gauss-Newton iterations of the successful solves, summed.
    pub iterations: u64,
    /// The planner's online model correction after the last solve, and its hindcasts (`None`: off).
    pub correction: Option<(Gains, u64)>,
}

/// Counts of a lockstep run.
#[derive(Debug, Clone, Copy, Default)]
pub struct LockstepStats {
    pub sim_seconds: f64,
    pub sensor: u64,
    pub state: u64,
    pub queue: u64,
    pub actuation: u64,
    pub telemetry: u64,
    pub truth: u64,
    pub brake_periods: u64,
    pub arena_returns: u64,
    pub planner: PlannerStats,
}

/// The random teleop policy, as `fkd-teleop --random` runs it.
pub struct TeleopDriver {
    policy: RandomPolicy,
    slots: usize,
    max_state_age_ns: u64,
    latest: Option<StateEstimate>,
    seq: u64,
}

/// A planner behind the updater, as `fkd-optimizer` + `fkd-updater` run it.
pub struct PlannerDriver {
    planner: Box<dyn Planner>,
    cfg: LockstepConfig,
    history: StateHistory,
    updater: UpdaterCore,
    tau_ns: u64,
    buf: [State; HISTORY],
    plan: Plan,
    /// The newest estimate the history kept (the origin's provenance).
    origin: Option<StateEstimate>,
    /// The sequence number of the estimate the last solve started from: as `fkd-optimizer`, the driver plans
    /// once per new estimate, never twice from the same origin.
    planned_seq: Option<u64>,
    pending: Option<Box<ControlPlan>>,
    next_solve_ns: u64,
    seq: u64,
    stats: PlannerStats,
    last_error: Option<String>,
    /// Wall-clock time of every solve [s] (the harness's p50 / p99).
    solve_times_s: Vec<f64>,
    commit_cfg: CommitConfig,
    commitment: Commitment,
    committed: Vec<Control>,
    /// The controls executed over the history of the next solve.
    past: [Control; fkd_optimizer::HISTORY],
    /// The last second as driven, for the planner's online correction.
    hindcast: Hindcast,
    /// The latency charged to the last solve (`latency_s` before the first): the plan's expected arrival.
    last_charged_ns: u64,
}

impl PlannerDriver {
    pub fn new(
        planner: Box<dyn Planner>,
        cfg: LockstepConfig,
        updater: &UpdaterConfig,
        commit: CommitConfig,
        sensor_hz: f64,
    ) -> Self {
        let tau_ns = s_to_ns(planner.tau_s());
        let capacity = (cfg.history_s * sensor_hz).ceil() as usize + 8;
        Self {
            commit_cfg: commit,
            commitment: Commitment::new(tau_ns, s_to_ns(commit.max_actuation_age_s)),
            committed: Vec::with_capacity(fkd_common::MAX_STEPS),
            past: [Control::default(); fkd_optimizer::HISTORY],
            hindcast: Hindcast::new(),
            last_charged_ns: s_to_ns(cfg.latency_s),
            planner,
            cfg,
            history: StateHistory::new(capacity, s_to_ns(cfg.history_max_gap_s)),
            updater: UpdaterCore::new(updater),
            tau_ns,
            buf: [State::default(); HISTORY],
            plan: Plan::new(),
            origin: None,
            planned_seq: None,
            pending: None,
            next_solve_ns: 0,
            seq: 0,
            stats: PlannerStats::default(),
            last_error: None,
            solve_times_s: Vec::with_capacity(4096),
        }
    }

    pub fn planner(&self) -> &dyn Planner {
        self.planner.as_ref()
    }

    pub fn planner_mut(&mut self) -> &mut dyn Planner {
        self.planner.as_mut()
    }

    /// The last planner error, if any.
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }

    /// The wall-clock time of every solve so far [s], in order.
    pub fn solve_times_s(&self) -> &[f64] {
        &self.solve_times_s
    }

    fn on_state(&mut self, e: &StateEstimate) {
        if self.history.push(e) {
            self.origin = Some(*e);
        }
    }

    /// One tick: a due solve, then a due publication through the updater (returns the new queue).
    fn on_tick(&mut self, t: u64, tick_ns: u64, sink: &mut impl Sink) -> Result<Option<ControlQueue>, RecordError> {
        let new_origin = self.origin.is_some_and(|o| Some(o.seq) != self.planned_seq);
        if self.pending.is_none() && t >= self.next_solve_ns && new_origin {
            self.solve(t, tick_ns);
        }
        let Some(p) = self.pending.take_if(|p| t >= p.t_pub_ns) else {
            return Ok(None);
        };
        sink.plan(&p)?;
        self.stats.published += 1;
        let r = self.updater.on_plan(&p, t);
        let u = self.updater.stats();
        (self.stats.forwarded, self.stats.dropped) = (u.forwarded, u.dropped);
        match r {
            Ok(q) => {
                sink.queue(&q)?;
                self.commitment.on_queue(&q);
                Ok(Some(q))
            }
            Err(_) => Ok(None),
        }
    }

    fn solve(&mut self, t: u64, tick_ns: u64) {
        let fresh = self.origin.is_some_and(|o| t.saturating_sub(o.t_ns) <= s_to_ns(self.cfg.max_state_age_s));
        let t0 = match self.history.resample(self.tau_ns, &mut self.buf) {
            Ok(t0) if fresh => t0,
            _ => {
                self.stats.history_unready += 1;
                self.next_solve_ns = t + tick_ns;
                return;
            }
        };
        self.planned_seq = self.origin.map(|o| o.seq);
        self.committed.clear();
        if self.commit_cfg.enabled {
            // Fixed latency charges `latency_s` every solve (and `last_charged_ns` starts there); measured latency
            // expects the last solve's.
            let arrive = t + self.last_charged_ns;
            self.commitment.committed(t0, arrive, self.commit_cfg.max_steps, &mut self.committed);
            self.stats.committed_steps += self.committed.len() as u64;
        }
        let known = self.commitment.past(t0, &mut self.past);
        self.planner.commit(known.then_some(&self.past), &self.committed);
        let wall = Instant::now();
        // Only a planner that corrects its model hindcasts (the default is off: no work then).
        if self.planner.correction().is_some() && self.hindcast.fill(&self.history, &self.commitment, self.tau_ns) {
            self.planner.observe(&self.hindcast);
        }
        let r = self.planner.plan(&self.buf, t0, &mut self.plan);
        let wall_s = wall.elapsed().as_secs_f64();
        let charged_ns = match self.cfg.latency {
            LatencyMode::Fixed => s_to_ns(self.cfg.latency_s),
            LatencyMode::Measured => s_to_ns(wall_s).div_ceil(tick_ns).max(1) * tick_ns,
        };
        self.stats.solves += 1;
        self.stats.correction = self.planner.correction();
        self.stats.wall_solve_total_s += wall_s;
        self.stats.wall_solve_max_s = self.stats.wall_solve_max_s.max(wall_s);
        self.solve_times_s.push(wall_s);
        self.stats.charged_total_s += charged_ns as f64 * 1e-9;
        self.last_charged_ns = charged_ns;
        let t_pub = t + charged_ns;
        self.next_solve_ns = t_pub.max(t + s_to_ns(self.cfg.min_replan_period_s));
        match r {
            Ok(()) => {
                self.seq += 1;
                self.stats.iterations += u64::from(self.plan.iterations);
                let origin = self.origin.expect("a history has an origin");
                self.pending =
                    Some(Box::new(control_plan(&self.plan, self.seq, t_pub, &origin, t0, self.tau_ns, charged_ns)));
            }
            Err(e) => {
                self.stats.plan_errors += 1;
                self.last_error = Some(e.to_string());
            }
        }
    }
}

/// The control source of a lockstep run.
pub enum Driver {
    Teleop(Box<TeleopDriver>),
    Planner(Box<PlannerDriver>),
    /// A constant control every period, as `fkd-const-control` publishes it (change it between runs with
    /// [`Lockstep::driver_mut`]); `None` publishes nothing, and the executor's watchdog brakes.
    Constant {
        control: Option<Control>,
        slots: usize,
        seq: u64,
    },
}

impl Driver {
    /// The random teleop policy from `[teleop]` and `[calibration]`.
    pub fn teleop(cfg: &ConfigFile, tau_ns: u64) -> Result<Self, LockstepError> {
        let cal: Calibration = cfg.section("calibration")?;
        let tel: TeleopConfig = cfg.section("teleop")?;
        tel.validate().map_err(|e| LockstepError::Param(e.to_string()))?;
        cal.validate().map_err(|e| LockstepError::Param(e.to_string()))?;
        Ok(Driver::Teleop(Box::new(TeleopDriver {
            policy: RandomPolicy::new(tel.random, &cal),
            slots: ((tel.horizon_s / (tau_ns as f64 * 1e-9)).round() as usize).max(1),
            max_state_age_ns: s_to_ns(tel.max_state_age_s),
            latest: None,
            seq: 0,
        })))
    }

    /// `planner` behind the updater, from `[lockstep]`, `[updater]` and `[sim] sensor_hz`.
    pub fn planner(cfg: &ConfigFile, planner: Box<dyn Planner>) -> Result<Self, LockstepError> {
        let lc: LockstepConfig = cfg.section("lockstep")?;
        lc.validate()?;
        let up: UpdaterConfig = cfg.section("updater")?;
        up.validate().map_err(|e| LockstepError::Param(e.to_string()))?;
        let tau = planner.tau_s();
        if !(tau.is_finite() && tau > 0.0) {
            return Err(LockstepError::Param(format!("planner {}: tau {tau} s is not positive", planner.name())));
        }
        let sim = SimParams::from_config(cfg)?;
        let commit = OptimizerConfig::from_config(cfg).map_err(|e| LockstepError::Param(e.to_string()))?.commit;
        Ok(Driver::Planner(Box::new(PlannerDriver::new(planner, lc, &up, commit, sim.sensor_hz))))
    }
}

/// The whole system in one process.
pub struct Lockstep {
    world: SimWorld,
    est: EstimatorCore,
    exec: Executor<Loopback>,
    driver: Driver,
    t_ns: u64,
    next_control_ns: u64,
    tick_ns: u64,
    tau_ns: u64,
    queue: Option<ControlQueue>,
    stats: LockstepStats,
}

impl Lockstep {
    /// Data collection: the random teleop policy, built from the same configuration sections the live
    /// processes read.
    pub fn new(cfg: &ConfigFile, start_ns: u64) -> Result<Self, LockstepError> {
        let ex_cfg: ExecutorConfig = cfg.section("executor")?;
        let driver = Driver::teleop(cfg, ex_cfg.period_ns())?;
        Self::with_driver(cfg, start_ns, driver)
    }

    /// Closed-loop control by `planner` (module docs).
    pub fn with_planner(cfg: &ConfigFile, start_ns: u64, planner: Box<dyn Planner>) -> Result<Self, LockstepError> {
        let driver = Driver::planner(cfg, planner)?;
        Self::with_driver(cfg, start_ns, driver)
    }

    pub fn with_driver(cfg: &ConfigFile, start_ns: u64, driver: Driver) -> Result<Self, LockstepError> {
        let sim = SimParams::from_config(cfg)?;
        let est_cfg: EstimatorConfig = cfg.section("estimator")?;
        est_cfg.validate().map_err(|e| LockstepError::Param(e.to_string()))?;
        let ex_cfg: ExecutorConfig = cfg.section("executor")?;
        ex_cfg.validate().map_err(|e| LockstepError::Param(e.to_string()))?;
        let cal: Calibration = cfg.section("calibration")?;
        let tau_ns = ex_cfg.period_ns();
        let tick_ns = 1_000_000;
        if !tau_ns.is_multiple_of(tick_ns) {
            return Err(LockstepError::Param(format!(
                "executor.rate_hz = {}: the lockstep run needs a period that is a whole number of milliseconds",
                ex_cfg.rate_hz
            )));
        }
        Ok(Self {
            world: SimWorld::new(&sim, start_ns),
            est: EstimatorCore::new(&est_cfg),
            exec: Executor::new(ExecutorCore::new(ex_cfg, cal), Loopback::default()),
            driver,
            t_ns: start_ns,
            next_control_ns: start_ns + tau_ns,
            tick_ns,
            tau_ns,
            queue: None,
            stats: LockstepStats::default(),
        })
    }

    pub fn stats(&self) -> LockstepStats {
        let mut s = self.stats;
        match &self.driver {
            Driver::Teleop(d) => s.arena_returns = d.policy.returns(),
            Driver::Planner(d) => s.planner = d.stats,
            Driver::Constant { .. } => {}
        }
        s
    }

    pub fn now_ns(&self) -> u64 {
        self.t_ns
    }

    pub fn driver(&self) -> &Driver {
        &self.driver
    }

    pub fn driver_mut(&mut self) -> &mut Driver {
        &mut self.driver
    }

    /// The ground truth now.
    pub fn truth(&self) -> GroundTruth {
        self.world.truth()
    }

    /// The executor's current queue.
    pub fn queue(&self) -> Option<&ControlQueue> {
        self.queue.as_ref()
    }

    /// Runs for `seconds` of simulated time, every message to `sink`.
    pub fn run(&mut self, seconds: f64, sink: &mut impl Sink) -> Result<(), LockstepError> {
        let end = self.t_ns + s_to_ns(seconds);
        let mut err: Option<RecordError> = None;
        while self.t_ns < end {
            self.t_ns += self.tick_ns;
            let t = self.t_ns;
            let stats = &mut self.stats;
            self.world.advance_to(t, &mut |g| {
                stats.truth += 1;
                if let Err(e) = sink.truth(g) {
                    err.get_or_insert(e);
                }
            });
            while let Some(s) = self.world.pop_sensor(t) {
                self.stats.sensor += 1;
                sink.sensor(&s)?;
                if let Ok(e) = self.est.on_sample(&s, t) {
                    self.stats.state += 1;
                    sink.state(&e)?;
                    self.on_state(&e);
                }
            }
            if let Some(e) = self.est.on_idle(t) {
                sink.state(&e)?;
                self.on_state(&e);
            }
            if let Driver::Planner(d) = &mut self.driver {
                if let Some(q) = d.on_tick(t, self.tick_ns, sink)? {
                    self.stats.queue += 1;
                    self.queue = Some(q);
                }
            }
            if t >= self.next_control_ns {
                self.next_control_ns += self.tau_ns;
                self.control_period(t, sink)?;
            }
            if let Some(e) = err.take() {
                return Err(e.into());
            }
        }
        sink.flush()?;
        self.stats.sim_seconds += seconds;
        Ok(())
    }

    fn on_state(&mut self, e: &StateEstimate) {
        match &mut self.driver {
            Driver::Teleop(d) => d.latest = Some(*e),
            Driver::Planner(d) => d.on_state(e),
            Driver::Constant { .. } => {}
        }
    }

    fn control_period(&mut self, t: u64, sink: &mut impl Sink) -> Result<(), LockstepError> {
        let published = match &mut self.driver {
            Driver::Teleop(d) => {
                // Teleop: only with a fresh, valid state (as the live process).
                let fresh = d.latest.filter(|e| e.flags & VALID != 0 && t.saturating_sub(e.t_ns) <= d.max_state_age_ns);
                fresh.map(|e| {
                    let c = d.policy.step(&e.state, self.tau_ns as f64 * 1e-9);
                    d.seq += 1;
                    constant_queue(d.seq - 1, t, self.tau_ns, d.slots, c)
                })
            }
            Driver::Constant { control: Some(c), slots, seq } => {
                *seq += 1;
                Some(constant_queue(*seq - 1, t, self.tau_ns, *slots, *c))
            }
            Driver::Constant { control: None, .. } | Driver::Planner(_) => None,
        };
        if let Some(q) = published {
            self.stats.queue += 1;
            sink.queue(&q)?;
            self.queue = Some(q);
        }
        // Executor period, then the bytes cross the loopback to the simulated VESC and back.
        let (act, tel) = self.exec.tick(self.queue.as_ref(), t, t, &mut |_| {});
        self.stats.actuation += 1;
        if act.mode == fkd_common::actuation_mode::BRAKE {
            self.stats.brake_periods += 1;
        }
        sink.actuation(&act)?;
        if let Driver::Planner(d) = &mut self.driver {
            d.commitment.on_actuation(&act);
        }
        for t in tel {
            self.stats.telemetry += 1;
            sink.telemetry(t)?;
        }
        let link = self.exec.link_mut();
        self.world.on_serial(&link.to_vesc, t, &mut |r| link.from_vesc.extend(r));
        link.to_vesc.clear();
        Ok(())
    }
}

/// Sets `[sim] initial_x, initial_y, initial_theta` to the start of `path` (its first point, along its tangent).
pub fn start_on_path(cfg: &mut ConfigFile, path: &Path) -> Result<(), LockstepError> {
    let (x, y, h, _) = path.at(0.0);
    let h = fkd_common::geometry::wrap_angle(h);
    for (k, v) in [("sim.initial_x", x), ("sim.initial_y", y), ("sim.initial_theta", h)] {
        cfg.set(k, toml::Value::Float(v), "the path's start")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lockstep_config_errors_name_the_key() {
        let ok: LockstepConfig = ConfigFile::builtin().section("lockstep").unwrap();
        ok.validate().unwrap();
        assert_eq!(ok.latency, LatencyMode::Fixed);
        let e = LockstepConfig { latency_s: -0.1, ..ok }.validate().unwrap_err().to_string();
        assert!(e.contains("lockstep.latency_s"), "{e}");
        let e = LockstepConfig { latency_s: 0.0, min_replan_period_s: 0.0, ..ok }.validate().unwrap_err().to_string();
        assert!(e.contains("lockstep.latency_s"), "{e}");
        assert!(LockstepConfig { latency: LatencyMode::Measured, latency_s: 0.0, ..ok }.validate().is_ok());
        let e = LockstepConfig { history_max_gap_s: 0.0, ..ok }.validate().unwrap_err().to_string();
        assert!(e.contains("lockstep.history_max_gap_s"), "{e}");
        let mut cfg = ConfigFile::builtin();
        cfg.apply_str("[lockstep]\nlatency = \"sometimes\"\n", "bad.toml").unwrap();
        let e = cfg.section::<LockstepConfig>("lockstep").unwrap_err().to_string();
        assert!(e.contains("lockstep.latency") && e.contains("bad.toml"), "{e}");
    }
}
