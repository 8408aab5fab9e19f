//! Replayed planning cycles for timing: the one definition that the criterion bench
//! (`optimizer/benches/cycle.rs`) and `fkd-bench` (tools) share.
//!
//! - Path following: state histories recorded along the figure 8 (the sim plant driven by the bicycle
//!   follower for one lap at [`SPEED`], from rest; the first 2 s are skipped), replayed in order one τ apart,
//!   so each cycle is warm-started from the previous one exactly as in the real loop, with its first
//!   [`COMMITTED`] steps committed to the previous plan's controls as the live loop commits them ([`Replay`]).
//! - Optimal connectivity: the U-turn (0, 0, π/2) → [`GOAL`] at rest, one history per replan every
//!   [`CONNECT_EVERY`] periods, recorded from the plant driven by the bicycle connector ([`record_u_turn`]);
//!   [`connect_times`] replays them (the first plan of each run is the cold start).
//! - [`rollout41_times`]: one batched rollout of 41 candidates × 1 s (20 steps): of
//!   [`distinct_candidates`], the floor the model sets for one Gauss-Newton Jacobian of the 20-control problem
//!   (2n + 1 candidates); of [`jacobian_candidates`], what such a Jacobian costs with the chunks its columns
//!   share with candidate 0 not run.
//!
//! Nothing here reads a clock other than `Instant` around the timed call, and nothing allocates inside a timed
//! section except what the planner itself allocates (the sample vectors are reserved before).

use std::time::Instant;

use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::geometry::Path;
use fkd_common::{Control, State};
use fkd_executor::core::ExecutorConfig;
use fkd_learn::model::{ForwardModel, KinematicBicycle};
use fkd_sim::SimParams;

use crate::{Connector, Goal, OptimizerConfig, PathFollower, Plan, PlanStatus, Planner, SimCar, HISTORY};

/// Control period τ [s] and [ns].
pub const TAU: f64 = 0.05;
pub const TAU_NS: u64 = 50_000_000;
/// Desired speed of the path-following replay [m/s].
pub const SPEED: f64 = 2.0;
/// The connector's goal: (−5, 0, 3π/2) at rest.
pub const GOAL: Goal = Goal { x: -5.0, y: 0.0, theta: 3.0 * std::f64::consts::PI / 2.0, v: 0.0 };
/// Steps each replayed path-following cycle commits (from the previous plan), as the live loop does with the
/// default car: the state is 30 ms old when it arrives, and the plan reaches the executor a solve later.
pub const COMMITTED: usize = 2;
/// The connector replans every this many periods (0.2 s).
pub const CONNECT_EVERY: usize = 4;

/// The kinematic bicycle with the optimizer's limits (the baseline model).
pub fn bicycle(cfg: &OptimizerConfig) -> KinematicBicycle {
    KinematicBicycle::new(TAU, cfg.limits.wheelbase_m, cfg.limits.max_steer_rad)
}

/// The simulated car of the built-in configuration at pose (x, y, θ), at rest.
pub fn sim_car(x: f64, y: f64, theta: f64) -> SimCar {
    let file = ConfigFile::builtin();
    let mut p = SimParams::from_config(&file).expect("built-in [sim]");
    (p.initial_x, p.initial_y, p.initial_theta) = (x, y, theta);
    let e: ExecutorConfig = file.section("executor").expect("built-in [executor]");
    let c: Calibration = file.section("calibration").expect("built-in [calibration]");
    SimCar::new(&p, e, c, TAU)
}

/// Histories along `path`: the plant driven by the bicycle follower for one lap from rest at [`SPEED`]
/// (the first 2 s, the start from rest, are skipped).
pub fn record(path: &Path, cfg: &OptimizerConfig) -> Vec<[State; HISTORY]> {
    let (x0, y0, h0, _) = path.at(0.0);
    let mut car = sim_car(x0, y0, h0);
    let mut f = PathFollower::new(Box::new(bicycle(cfg)), path.clone(), SPEED, cfg).expect("bicycle follower");
    let mut hist = [car.state(); HISTORY];
    let mut plan = Plan::new();
    let mut out = Vec::new();
    let steps = (path.length / SPEED / TAU) as usize;
    for k in 0..steps {
        f.plan(&hist, 1_000_000_000 + k as u64 * TAU_NS, &mut plan).expect("bicycle plan");
        car.step(plan.controls[0]);
        hist.copy_within(1.., 0);
        hist[HISTORY - 1] = car.state();
        if k as f64 * TAU >= 2.0 {
            out.push(hist);
        }
    }
    out
}

/// The connector's search before issue 11 (the baseline of the benches): every warm replan solves all three
/// alternatives to the shifted plan, with controls at up to 20 knots (41 rollouts a Jacobian).
pub fn full_connect_search(cfg: &OptimizerConfig) -> OptimizerConfig {
    let mut c = cfg.clone();
    c.connect.alternatives = 3;
    c.connect.max_knots = 20;
    c
}

/// Histories of the U-turn to [`GOAL`] (one per replan, every [`CONNECT_EVERY`] periods) until the bicycle
/// connector is done.
pub fn record_u_turn(cfg: &OptimizerConfig) -> Vec<[State; HISTORY]> {
    let mut car = sim_car(0.0, 0.0, std::f64::consts::FRAC_PI_2);
    let mut c = Connector::new(Box::new(bicycle(cfg)), GOAL, cfg).expect("bicycle connector");
    let mut hist = [car.state(); HISTORY];
    let mut plan = Plan::new();
    let mut out = Vec::new();
    let mut k0 = 0;
    for k in 0..(10.0 / TAU) as usize {
        if k % CONNECT_EVERY == 0 {
            c.plan(&hist, k as u64 * TAU_NS, &mut plan).expect("bicycle connector plan");
            if plan.status == PlanStatus::Done {
                break;
            }
            out.push(hist);
            k0 = k;
        }
        car.step(plan.controls.get(k - k0).copied().unwrap_or_default());
        hist.copy_within(1.., 0);
        hist[HISTORY - 1] = car.state();
    }
    out
}

/// The path-following cycle replayed over recorded histories.
pub struct Replay {
    follower: PathFollower,
    hists: Vec<[State; HISTORY]>,
    k: usize,
    plan: Plan,
    committed: [Control; COMMITTED],
}

impl Replay {
    pub fn new(
        model: Box<dyn ForwardModel + Send>,
        path: &Path,
        cfg: &OptimizerConfig,
        hists: &[[State; HISTORY]],
    ) -> Self {
        let follower = PathFollower::new(model, path.clone(), SPEED, cfg).expect("path follower");
        Self { follower, hists: hists.to_vec(), k: 0, plan: Plan::new(), committed: [Control::default(); COMMITTED] }
    }

    /// The next cycle, one τ after the last (wrapping to the start: a cold start again every lap). Returns
    /// the Gauss-Newton iterations.
    pub fn cycle(&mut self) -> u32 {
        let i = self.k % self.hists.len();
        if i == 0 {
            self.follower.reset();
        } else if self.plan.controls.len() > COMMITTED {
            // The previous plan began one τ ago: its controls 1.. are the ones in force now.
            self.committed.copy_from_slice(&self.plan.controls[1..=COMMITTED]);
            self.follower.commit(None, &self.committed);
        }
        let t = 1_000_000_000 + self.k as u64 * TAU_NS;
        self.follower.plan(&self.hists[i], t, &mut self.plan).expect("follow plan");
        self.k += 1;
        self.plan.iterations
    }
}

/// Sorted durations [ms] and the mean iteration count of a timed run.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    /// Ascending.
    pub ms: Vec<f64>,
    pub mean_iterations: f64,
}

impl Timings {
    fn new(mut ms: Vec<f64>, iterations: u64, n: usize) -> Self {
        ms.sort_unstable_by(f64::total_cmp);
        Self { ms, mean_iterations: iterations as f64 / n.max(1) as f64 }
    }

    /// The `q` quantile (nearest rank) [ms]; NaN when empty.
    pub fn p(&self, q: f64) -> f64 {
        percentile(&self.ms, q)
    }

    pub fn max(&self) -> f64 {
        self.ms.last().copied().unwrap_or(f64::NAN)
    }
}

/// The `q` quantile (nearest rank) of an ascending slice; NaN when empty.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// `warmup` untimed cycles, then `cycles` timed ones.
pub fn follow_times(r: &mut Replay, warmup: usize, cycles: usize) -> Timings {
    for _ in 0..warmup {
        r.cycle();
    }
    let mut t = Vec::with_capacity(cycles);
    let mut iters = 0u64;
    for _ in 0..cycles {
        let s = Instant::now();
        iters += r.cycle() as u64;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    Timings::new(t, iters, cycles)
}

/// The connector's replans over the U-turn histories, `runs` times: (warm replans, cold starts — the first
/// plan of each run); the mean iterations are over every plan.
pub fn connect_times(
    model: Box<dyn ForwardModel + Send>,
    cfg: &OptimizerConfig,
    hists: &[[State; HISTORY]],
    runs: usize,
) -> (Timings, Timings) {
    let mut c = Connector::new(model, GOAL, cfg).expect("connector");
    let mut plan = Plan::new();
    let (mut t, mut cold, mut iters) = (Vec::new(), Vec::new(), 0u64);
    for _ in 0..runs {
        c.reset();
        for (i, h) in hists.iter().enumerate() {
            let s = Instant::now();
            c.plan(h, (i * CONNECT_EVERY) as u64 * TAU_NS, &mut plan).expect("connector plan");
            let ms = s.elapsed().as_secs_f64() * 1e3;
            iters += plan.iterations as u64;
            if i == 0 {
                cold.push(ms)
            } else {
                t.push(ms)
            }
        }
    }
    let n = runs * hists.len();
    let nc = cold.len();
    (Timings::new(t, iters, n), Timings::new(cold, 0, nc))
}

/// 41 candidates × 20 steps that share no chunk (candidate `b` turns at its own rate at every step): a batch
/// whose every row the model must run.
pub fn distinct_candidates() -> Vec<Control> {
    (0..41 * 20).map(|i| Control { v: 2.0, omega: 0.5 + 0.01 * (i / 20) as f64 }).collect()
}

/// A forward-difference Jacobian's batch of 41 × 20 steps: candidate 0 and, for each step, a copy with that
/// step's `v` and then its `omega` changed. A copy shares candidate 0's chunks before its step, and the FKD
/// runs no rows for them (`fkd_learn::onnx_model`), so this costs less than [`distinct_candidates`].
pub fn jacobian_candidates() -> Vec<Control> {
    let base = Control { v: 2.0, omega: 0.5 };
    let mut c = vec![base; 41 * 20];
    for j in 0..40 {
        let x = &mut c[(j + 1) * 20 + j / 2];
        if j % 2 == 0 {
            x.v += 1e-3;
        } else {
            x.omega += 1e-3;
        }
    }
    c
}

/// One rollout of the 41 candidates × 20 steps `controls` ([`distinct_candidates`]: the floor the model sets
/// for one Jacobian of the 20-control problem; [`jacobian_candidates`]: what a Jacobian costs) from `hist`,
/// `reps` times (after 5 untimed ones).
pub fn rollout41_times(
    m: &mut dyn ForwardModel,
    hist: &[State; HISTORY],
    controls: &[Control],
    reps: usize,
) -> Timings {
    assert_eq!(controls.len(), 41 * 20, "41 candidates of 20 steps");
    let mut out = vec![State::default(); 41 * 20];
    let h = [*hist];
    let past = [[Control::default(); HISTORY]];
    let mut t = Vec::with_capacity(reps);
    for i in 0..reps + 5 {
        let s = Instant::now();
        m.rollout(&h, &past, controls, 20, &mut out).expect("rollout");
        if i >= 5 {
            t.push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    Timings::new(t, 0, reps)
}
