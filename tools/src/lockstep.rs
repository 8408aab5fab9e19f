//! Lockstep data collection: the same sim, estimator, executor and random-teleop cores the live processes run,
//! stepped in simulated time in one process, writing the same recording format. The serial line between the
//! executor and the simulated VESC is an in-memory loopback; IPC is replaced by passing messages directly,
//! with the same timestamps and provenance the live processes would stamp.

use std::collections::VecDeque;

use fkd_common::clock::s_to_ns;
use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::estimate_flags::VALID;
use fkd_common::record::{RecordError, Stream, Writer};
use fkd_common::{ControlQueue, StateEstimate};
use fkd_estimator::{EstimatorConfig, EstimatorCore};
use fkd_executor::core::{ExecutorConfig, ExecutorCore};
use fkd_executor::link::{LinkError, VescLink};
use fkd_executor::Executor;
use fkd_sim::world::SimWorld;
use fkd_sim::SimParams;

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
}

/// The whole data-collection system in one process.
pub struct Lockstep {
    world: SimWorld,
    est: EstimatorCore,
    exec: Executor<Loopback>,
    policy: RandomPolicy,
    t_ns: u64,
    next_control_ns: u64,
    tick_ns: u64,
    tau_ns: u64,
    slots: usize,
    max_state_age_ns: u64,
    latest: Option<StateEstimate>,
    queue: Option<ControlQueue>,
    queue_seq: u64,
    stats: LockstepStats,
}

impl Lockstep {
    /// Built from the same configuration sections the live processes read.
    pub fn new(cfg: &ConfigFile, start_ns: u64) -> Result<Self, LockstepError> {
        let sim = SimParams::from_config(cfg)?;
        let est_cfg: EstimatorConfig = cfg.section("estimator")?;
        est_cfg.validate().map_err(|e| LockstepError::Param(e.to_string()))?;
        let ex_cfg: ExecutorConfig = cfg.section("executor")?;
        ex_cfg.validate().map_err(|e| LockstepError::Param(e.to_string()))?;
        let cal: Calibration = cfg.section("calibration")?;
        let tel: TeleopConfig = cfg.section("teleop")?;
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
            policy: RandomPolicy::new(tel.random, &cal),
            t_ns: start_ns,
            next_control_ns: start_ns + tau_ns,
            tick_ns,
            tau_ns,
            slots: ((tel.horizon_s / (tau_ns as f64 * 1e-9)).round() as usize).max(1),
            max_state_age_ns: s_to_ns(tel.max_state_age_s),
            latest: None,
            queue: None,
            queue_seq: 0,
            stats: LockstepStats::default(),
        })
    }

    pub fn stats(&self) -> LockstepStats {
        let mut s = self.stats;
        s.arena_returns = self.policy.returns();
        s
    }

    pub fn now_ns(&self) -> u64 {
        self.t_ns
    }

    /// Runs for `seconds` of simulated time, writing every stream to `w`.
    pub fn run(&mut self, seconds: f64, w: &mut Writer) -> Result<(), LockstepError> {
        let end = self.t_ns + s_to_ns(seconds);
        let mut err: Option<RecordError> = None;
        while self.t_ns < end {
            self.t_ns += self.tick_ns;
            let t = self.t_ns;
            let stats = &mut self.stats;
            self.world.advance_to(t, &mut |g| {
                stats.truth += 1;
                if let Err(e) = w.write(Stream::Truth, g) {
                    err.get_or_insert(e);
                }
            });
            while let Some(s) = self.world.pop_sensor(t) {
                self.stats.sensor += 1;
                w.write(Stream::Sensor, &s)?;
                if let Ok(e) = self.est.on_sample(&s, t) {
                    self.stats.state += 1;
                    w.write(Stream::State, &e)?;
                    self.latest = Some(e);
                }
            }
            if let Some(e) = self.est.on_idle(t) {
                w.write(Stream::State, &e)?;
                self.latest = Some(e);
            }
            if t >= self.next_control_ns {
                self.next_control_ns += self.tau_ns;
                self.control_period(t, w)?;
            }
            if let Some(e) = err.take() {
                return Err(e.into());
            }
        }
        w.flush()?;
        self.stats.sim_seconds += seconds;
        Ok(())
    }

    fn control_period(&mut self, t: u64, w: &mut Writer) -> Result<(), LockstepError> {
        // Teleop: only with a fresh, valid state (as the live process).
        let fresh = self.latest.filter(|e| e.flags & VALID != 0 && t.saturating_sub(e.t_ns) <= self.max_state_age_ns);
        if let Some(e) = fresh {
            let c = self.policy.step(&e.state, self.tau_ns as f64 * 1e-9);
            let q = constant_queue(self.queue_seq, t, self.tau_ns, self.slots, c);
            self.queue_seq += 1;
            self.stats.queue += 1;
            w.write(Stream::Queue, &q)?;
            self.queue = Some(q);
        }
        // Executor period, then the bytes cross the loopback to the simulated VESC and back.
        let (act, tel) = self.exec.tick(self.queue.as_ref(), t, t, &mut |_| {});
        self.stats.actuation += 1;
        if act.mode == fkd_common::actuation_mode::BRAKE {
            self.stats.brake_periods += 1;
        }
        w.write(Stream::Actuation, &act)?;
        for t in tel {
            self.stats.telemetry += 1;
            w.write(Stream::Telemetry, t)?;
        }
        let link = self.exec.link_mut();
        self.world.on_serial(&link.to_vesc, t, &mut |r| link.from_vesc.extend(r));
        link.to_vesc.clear();
        Ok(())
    }
}
