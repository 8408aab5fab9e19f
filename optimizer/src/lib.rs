//! Optim-FKD optimizer: the planners that turn the newest state history into a control plan.
//!
//! Every controller the system can run — the paper's optimizer over any [`ForwardModel`] (learned FKD,
//! kinematic bicycle, simulator oracle), and the baselines (IKD, pure pursuit) — is a [`Planner`]: a pure core
//! that is given the state history at τ and the time of its newest state, and fills a [`Plan`]. The process
//! (`fkd-optimizer`), the lockstep run and the evaluation harness all drive planners through this one trait.
//!
//! - [`follow::PathFollower`]: path following (paper eq. 7);
//! - [`connect::Connector`]: optimal connectivity to a goal state (paper eq. 9);
//! - [`oracle::SimOracle`]: the simulator's true dynamics as a [`ForwardModel`] ([`oracle::SimCar`]: the same
//!   plant behind the executor's mapping, stepped per control period);
//! - [`nls`]: the engine they share (reparametrization, knots, batched Jacobian, argmin Gauss-Newton);
//! - [`correction`]: the model's systematic error measured online (hindcasts) and taken out of its predictions;
//! - [`config::OptimizerConfig`]: `[optimizer.limits]`, `[optimizer.solver]`, `[optimizer.follow]`,
//!   `[optimizer.connect]`, `[optimizer.commit]`, `[optimizer.correction]`, `[optimizer.oracle]`.
//!
//! See `optimizer/README.md` for the problems, the choices and the measured figures.

pub mod baselines;
pub mod commit;
pub mod config;
pub mod connect;
pub mod controller;
pub mod correction;
pub mod follow;
pub mod history;
pub mod nls;
pub mod oracle;
pub mod plan_message;
pub mod reference;
pub mod replay;
pub mod runner;

pub use config::{ConnectConfig, FollowConfig, LimitsConfig, OptimizerConfig, SolverConfig, SolverMethod};
pub use connect::{Connector, Goal};
pub use fkd_learn::model::{ForwardModel, ModelError, HISTORY};
pub use follow::PathFollower;
pub use oracle::{SimCar, SimOracle};

use fkd_common::{Control, State, MAX_STEPS};

/// What a planner says about its plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u32)]
pub enum PlanStatus {
    /// A plan to follow.
    #[default]
    Ok = fkd_common::plan_status::CONVERGED,
    /// The solver stopped at its iteration limit; the plan is the best found.
    MaxIterations = fkd_common::plan_status::MAX_ITERATIONS,
    /// The task is done (the goal is reached, at rest): the plan holds the car still.
    Done = fkd_common::plan_status::DONE,
}

/// A planner's output: controls from the origin state on, the states it expects them to produce, and the
/// solver's statistics. Capacity is reserved once ([`Plan::new`]); planning reuses it (no allocation per cycle).
#[derive(Debug, Clone)]
pub struct Plan {
    /// `controls[i]` applies over `[t_origin + i τ, t_origin + (i + 1) τ)`; at most [`MAX_STEPS`].
    pub controls: Vec<Control>,
    /// `predicted[i]`: the state expected at `t_origin + (i + 1) τ`, world frame (same length as `controls`).
    pub predicted: Vec<State>,
    pub cost: f64,
    pub iterations: u32,
    pub status: PlanStatus,
}

impl Plan {
    pub fn new() -> Self {
        Self {
            controls: Vec::with_capacity(MAX_STEPS),
            predicted: Vec::with_capacity(MAX_STEPS),
            cost: 0.0,
            iterations: 0,
            status: PlanStatus::Ok,
        }
    }

    pub fn clear(&mut self) {
        self.controls.clear();
        self.predicted.clear();
        self.cost = 0.0;
        self.iterations = 0;
        self.status = PlanStatus::Ok;
    }
}

impl Default for Plan {
    fn default() -> Self {
        Self::new()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("state history is not finite at index {index}: {state:?}")]
    NonFiniteState { index: usize, state: State },
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("the plan is not finite: {0}")]
    NonFinitePlan(String),
    #[error("{0}")]
    Config(String),
}

/// A controller as the rest of the system sees it.
pub trait Planner {
    /// A short name for tables and logs ("optim-fkd", "ikd", "pure-pursuit", ...).
    fn name(&self) -> &str;

    /// The control step of the plans [s].
    fn tau_s(&self) -> f64;

    /// Plans from `history` (the last [`HISTORY`] states at τ, oldest first, world frame; the newest is the
    /// origin state ξ, valid at `t_origin_ns`). Fills `out` (cleared first). On error `out` is unspecified and
    /// must not be published.
    fn plan(&mut self, history: &[State; HISTORY], t_origin_ns: u64, out: &mut Plan) -> Result<(), PlanError>;

    /// Forgets warm starts and progress (a new run, or the car was moved).
    fn reset(&mut self);

    /// What the car executed and will execute around the next plan's origin (see [`commit::Commitment`]),
    /// for the next [`Planner::plan`] call only:
    /// - `past`: the controls the executor sent over the history's steps, oldest first (`past[HISTORY - 1]`
    ///   drove the car into the origin state), or `None` where they are not known; a model of FKD layout v2
    ///   takes them as input (unknown: the controls the states imply);
    /// - `committed`: the controls the car will execute from the origin state on, whatever the next plan says:
    ///   step `i` of them is in force over `[t(ξ) + i τ, t(ξ) + (i + 1) τ)`. A planner that predicts with a
    ///   model rolls out through them and optimizes only the steps after them, so its prediction starts from
    ///   the state the car will really be in; its plan then begins with them.
    ///
    /// Default: ignored (the baselines look at the present state only).
    fn commit(&mut self, _past: Option<&[Control; HISTORY]>, _committed: &[Control]) {}

    /// The last second as it was driven, for the next [`Planner::plan`] call: a planner that corrects its
    /// model online ([`correction`]) hindcasts it. Default: ignored.
    fn observe(&mut self, _hindcast: &correction::Hindcast) {}

    /// The online correction's gains and how many hindcasts they rest on, for a planner that corrects its
    /// model (`[optimizer.correction] enabled`); `None` otherwise.
    fn correction(&self) -> Option<(correction::Gains, u64)> {
        None
    }
}

/// Checks a history before it reaches a model.
pub fn check_history(history: &[State; HISTORY]) -> Result<(), PlanError> {
    for (index, s) in history.iter().enumerate() {
        if !s.to_array().iter().all(|v| v.is_finite()) {
            return Err(PlanError::NonFiniteState { index, state: *s });
        }
    }
    Ok(())
}
