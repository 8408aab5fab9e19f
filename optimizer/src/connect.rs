//! Optimal connectivity (paper eq. 9): [`Connector`] drives from the present state to a goal state
//! `(x, y, θ, v)` (at rest by default) in as little time as it can, replanning as it drives.
//!
//! For a horizon of `n` steps it minimizes over the reparametrized controls (see [`crate::nls`])
//!
//! ```text
//! w_pos² ‖(x_g, y_g) − (x̂ₙ, ŷₙ)‖² + w_head² ‖(cos θ_g, sin θ_g) − (cos θ̂ₙ, sin θ̂ₙ)‖² + w_speed² ((v_g − v̂xₙ)² + ω̂ₙ²)
//!   + Σᵢ w_dv² (vᵢ − vᵢ₋₁)² + w_dω² (ωᵢ − ωᵢ₋₁)² + w_accel² τ² excess(Δvᵢ / τ)² + w_reg² ‖(pᵢ, qᵢ)‖²
//! ```
//!
//! and the plan's cost is that plus `(α n τ)²`. The heading error is the chord of the unit circle, so headings
//! compare modulo 2π with no wrap discontinuity (3π/2 ≡ −π/2; the turn direction is whatever the optimizer
//! finds cheaper). `excess` is how far a planned speed change exceeds the soft acceleration limits (the ESC
//! ramps its set-point; a plan that stops instantly would be a promise the car cannot keep).
//!
//! **Search over n.** The first plan (no warm start) solves every horizon of `cold_horizons_s`, each from a
//! geometric seed: the circular arc tangent to the car's heading through the goal, driven with a half-sine
//! speed profile that covers its length in `n τ` and ends at rest. Each later plan shifts the last best plan
//! by the elapsed steps `k` (rounded; its horizon becomes `n₀ = n_best − k`, at least `n_min`) and solves `n₀`
//! warm-started from it (truncated, or padded with its last control) and `alternatives` of
//! `n₀ − n_search_step`, `n₀ + n_search_step` (warm) and `n₀` from a fresh arc seed (so a bad local minimum is
//! left when a better one appears), taken in turn from one replan to the next. The lowest total cost wins.
//! `Plan::iterations` counts the Gauss-Newton iterations of all of them. A horizon longer than `max_knots`
//! steps is parametrized by `max_knots` knots, linearly interpolated ([`Horizon`]): the Jacobian stays at
//! `2 max_knots + 1` candidates and `JᵀJ` at `2 max_knots` square whatever `n` is (warm starts are the shifted
//! plan sampled at the knots).
//!
//! **Done.** Within `done_position_m`, `done_heading_rad` (mod 2π) and slower than `done_speed_mps`, the
//! plan is `hold_steps` zero controls with status [`PlanStatus::Done`]; it stays done until the car is
//! pushed more than `release_position_m` away.

use fkd_common::{Control, State, MAX_STEPS};

use crate::config::{ConnectConfig, LimitsConfig, OptimizerConfig, SolverConfig};
use crate::nls::{Engine, Horizon, Mapping, Objective};
use crate::{check_history, ForwardModel, Plan, PlanError, PlanStatus, Planner, HISTORY};

const FINAL_ROWS: usize = 6;
const STEP_ROWS: usize = 5;

/// Where to go: a pose and a forward speed (0: at rest).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Goal {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
    pub v: f64,
}

impl Goal {
    pub fn at_rest(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta, v: 0.0 }
    }
}

pub use fkd_common::geometry::wrap_angle;

/// The weights of the objective (a copy of the numbers of [`ConnectConfig`]).
#[derive(Debug, Clone, Copy)]
struct Weights {
    w_position: f64,
    w_heading: f64,
    w_speed: f64,
    w_dv: f64,
    w_domega: f64,
    w_accel: f64,
    w_reg: f64,
    max_accel_mps2: f64,
    max_decel_mps2: f64,
}

impl Weights {
    fn of(c: &ConnectConfig) -> Self {
        Self {
            w_position: c.w_position,
            w_heading: c.w_heading,
            w_speed: c.w_speed,
            w_dv: c.w_dv,
            w_domega: c.w_domega,
            w_accel: c.w_accel,
            w_reg: c.w_reg,
            max_accel_mps2: c.max_accel_mps2,
            max_decel_mps2: c.max_decel_mps2,
        }
    }
}

struct ConnectObjective {
    goal: Goal,
    v0: f64,
    w0: f64,
    tau: f64,
    cfg: Weights,
}

impl Objective for ConnectObjective {
    fn rows(&self, n: usize) -> usize {
        FINAL_ROWS + STEP_ROWS * n
    }

    fn residuals(&self, params: &[f64], controls: &[Control], states: &[State], out: &mut [f64]) {
        let (c, g) = (self.cfg, &self.goal);
        let n = controls.len();
        let f = &states[n - 1];
        out[0] = c.w_position * (g.x - f.x);
        out[1] = c.w_position * (g.y - f.y);
        out[2] = c.w_heading * (g.theta.cos() - f.theta.cos());
        out[3] = c.w_heading * (g.theta.sin() - f.theta.sin());
        out[4] = c.w_speed * (g.v - f.vx);
        out[5] = c.w_speed * (0.0 - f.omega);
        let (mut vp, mut wp) = (self.v0, self.w0);
        for (i, u) in controls.iter().enumerate() {
            let o = &mut out[FINAL_ROWS + STEP_ROWS * i..FINAL_ROWS + STEP_ROWS * (i + 1)];
            let dv = u.v - vp;
            let a = dv / self.tau;
            let speeding_up = u.v.abs() > vp.abs() && u.v * vp >= 0.0;
            let limit = if speeding_up { c.max_accel_mps2 } else { c.max_decel_mps2 };
            let excess = if a.abs() > limit { a - limit.copysign(a) } else { 0.0 };
            o[0] = c.w_dv * dv;
            o[1] = c.w_domega * (u.omega - wp);
            o[2] = c.w_accel * excess * self.tau;
            o[3] = c.w_reg * params[2 * i];
            o[4] = c.w_reg * params[2 * i + 1];
            vp = u.v;
            wp = u.omega;
        }
    }
}

/// The paper's optimal-connectivity planner over any [`ForwardModel`].
pub struct Connector {
    engine: Engine,
    goal: Goal,
    cfg: ConnectConfig,
    weights: Weights,
    solver: SolverConfig,
    map: Mapping,
    tau_s: f64,
    /// The last best plan: its horizon and controls, and its origin time.
    best_n: usize,
    prev_controls: Vec<Control>,
    prev_t_ns: Option<u64>,
    start: Vec<f64>,
    cand_n: Vec<(usize, bool)>,
    /// Which alternative a warm replan solves first (they are taken in turn).
    alt_turn: usize,
    out_controls: Vec<Control>,
    out_states: Vec<State>,
    done: bool,
    name: String,
}

impl Connector {
    /// A connector to `goal` with `model`, configured by `cfg` (`[optimizer.limits]`, `[optimizer.solver]`,
    /// `[optimizer.connect]`).
    pub fn new(model: Box<dyn ForwardModel + Send>, goal: Goal, cfg: &OptimizerConfig) -> Result<Self, PlanError> {
        cfg.validate().map_err(|e| PlanError::Config(e.to_string()))?;
        Self::with_parts(model, goal, cfg.connect.clone(), cfg.solver, cfg.limits)
    }

    pub fn with_parts(
        model: Box<dyn ForwardModel + Send>,
        goal: Goal,
        cfg: ConnectConfig,
        solver: SolverConfig,
        limits: LimitsConfig,
    ) -> Result<Self, PlanError> {
        if ![goal.x, goal.y, goal.theta, goal.v].iter().all(|v| v.is_finite()) {
            return Err(PlanError::Config(format!("the goal is not finite: {goal:?}")));
        }
        let tau_s = model.tau_s();
        let name = format!("connect-{}", model.name());
        Ok(Self {
            engine: Engine::new(model, STEP_ROWS + FINAL_ROWS),
            goal,
            map: Mapping { v_min: cfg.v_min_mps, v_max: limits.v_max_mps, kappa_max: limits.kappa_max() },
            weights: Weights::of(&cfg),
            cfg,
            solver,
            tau_s,
            best_n: 0,
            prev_controls: vec![Control::default(); MAX_STEPS],
            prev_t_ns: None,
            start: vec![0.0; 2 * MAX_STEPS],
            cand_n: Vec::with_capacity(16),
            alt_turn: 0,
            out_controls: vec![Control::default(); MAX_STEPS],
            out_states: vec![State::default(); MAX_STEPS],
            done: false,
            name,
        })
    }

    pub fn goal(&self) -> Goal {
        self.goal
    }

    /// A new goal (forgets the warm start and the done state).
    pub fn set_goal(&mut self, goal: Goal) {
        self.goal = goal;
        self.reset();
    }

    /// Whether the last plan was [`PlanStatus::Done`].
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The horizon of the last plan, in steps.
    pub fn horizon_steps(&self) -> usize {
        self.best_n
    }

    fn at_goal(&self, xi: &State, radius: f64) -> bool {
        let d = (xi.x - self.goal.x).hypot(xi.y - self.goal.y);
        d < radius
            && wrap_angle(xi.theta - self.goal.theta).abs() < self.cfg.done_heading_rad
            && (xi.vx - self.goal.v).abs() < self.cfg.done_speed_mps
    }

    /// The arc seed of horizon `hz` from `xi` (see the module doc) into `self.start`.
    fn arc_seed(&mut self, xi: &State, hz: Horizon) {
        let n = hz.n;
        let (s, c) = xi.theta.sin_cos();
        let (gx, gy) = (self.goal.x - xi.x, self.goal.y - xi.y);
        let (dx, dy) = (c * gx + s * gy, -s * gx + c * gy);
        let d2 = dx * dx + dy * dy;
        let kmax = 0.95 * self.map.kappa_max;
        let kappa = if d2 > 1e-9 { (2.0 * dy / d2).clamp(-kmax, kmax) } else { 0.0 };
        let phi = 2.0 * dy.atan2(dx);
        let length = if kappa.abs() < 1e-6 { d2.sqrt() } else { (phi / kappa).abs() };
        let pi = std::f64::consts::PI;
        let shape: f64 = (0..n).map(|i| (pi * (i as f64 + 0.5) / n as f64).sin()).sum();
        let v_peak = (length / (self.tau_s * shape)).min(0.9 * self.map.v_max);
        for j in 0..hz.knots {
            let v = v_peak * (pi * (hz.knot_step(j) + 0.5) / n as f64).sin();
            let (p, q) = self.map.params(Control { v, omega: v * kappa }, self.solver.param_clip);
            self.start[2 * j] = p;
            self.start[2 * j + 1] = q;
        }
    }

    /// The last plan shifted by `k` steps (padded with its last control), sampled at the knots of `hz`,
    /// into `self.start`.
    fn warm_seed(&mut self, k: usize, hz: Horizon) {
        for j in 0..hz.knots {
            let i = (hz.knot_step(j).round() as usize + k).min(self.best_n - 1);
            let (p, q) = self.map.params(self.prev_controls[i], self.solver.param_clip);
            self.start[2 * j] = p;
            self.start[2 * j + 1] = q;
        }
    }

    fn hold(&mut self, xi: &State, out: &mut Plan) {
        let rest = State { vx: 0.0, vy: 0.0, omega: 0.0, ..*xi };
        for _ in 0..self.cfg.hold_steps {
            out.controls.push(Control::default());
            out.predicted.push(rest);
        }
        out.status = PlanStatus::Done;
        self.prev_t_ns = None;
    }
}

impl Planner for Connector {
    fn name(&self) -> &str {
        &self.name
    }

    fn tau_s(&self) -> f64 {
        self.tau_s
    }

    fn plan(&mut self, history: &[State; HISTORY], t_origin_ns: u64, out: &mut Plan) -> Result<(), PlanError> {
        out.clear();
        check_history(history)?;
        let xi = history[HISTORY - 1];
        self.done = if self.done {
            (xi.x - self.goal.x).hypot(xi.y - self.goal.y) <= self.cfg.release_position_m
        } else {
            self.at_goal(&xi, self.cfg.done_position_m)
        };
        if self.done {
            self.hold(&xi, out);
            return Ok(());
        }

        // The horizons to try, each with its seed (true: warm).
        let (n_min, n_max) = (self.cfg.n_min, self.cfg.n_max);
        self.cand_n.clear();
        let warm = match self.prev_t_ns {
            Some(prev) if t_origin_ns >= prev && self.best_n > 0 => {
                let k = ((t_origin_ns - prev) as f64 / (self.tau_s * 1e9)).round() as usize;
                (k < self.best_n).then_some(k)
            }
            _ => None,
        };
        if let Some(k) = warm {
            let n0 = (self.best_n - k).clamp(n_min, n_max);
            let step = self.cfg.n_search_step;
            self.cand_n.push((n0, true));
            let alternatives =
                [(n0.saturating_sub(step).max(n_min), true), ((n0 + step).min(n_max), true), (n0, false)];
            for i in 0..self.cfg.alternatives {
                let c = alternatives[(self.alt_turn + i) % alternatives.len()];
                if !self.cand_n.contains(&c) {
                    self.cand_n.push(c);
                }
            }
            self.alt_turn = (self.alt_turn + self.cfg.alternatives) % alternatives.len();
        } else {
            for &h in &self.cfg.cold_horizons_s {
                let n = ((h / self.tau_s).round() as usize).clamp(n_min, n_max);
                if !self.cand_n.iter().any(|&(m, _)| m == n) {
                    self.cand_n.push((n, false));
                }
            }
        }

        self.engine.set_history(history);
        let obj = ConnectObjective { goal: self.goal, v0: xi.vx, w0: xi.omega, tau: self.tau_s, cfg: self.weights };
        let mut best: Option<(f64, usize, f64, PlanStatus)> = None;
        let mut iterations = 0;
        let mut last_err = None;
        for idx in 0..self.cand_n.len() {
            let (n, is_warm) = self.cand_n[idx];
            let hz = Horizon::with_max_knots(n, self.cfg.max_knots);
            match warm {
                Some(k) if is_warm => self.warm_seed(k, hz),
                _ => self.arc_seed(&xi, hz),
            }
            let solver = if warm.is_some() && self.cfg.warm_iterations { self.solver.warm() } else { self.solver };
            let solved = match self.engine.solve(&obj, self.map, hz, &self.start[..hz.params()], &solver) {
                Ok(s) => s,
                Err(e) => {
                    last_err = Some(e);
                    continue;
                }
            };
            iterations += solved.iterations;
            let time = self.cfg.alpha * n as f64 * self.tau_s;
            let total = solved.cost + time * time;
            if best.is_none_or(|b| total < b.0) {
                let e = &self.engine;
                self.out_controls[..n].copy_from_slice(&e.best_controls[..n]);
                self.out_states[..n].copy_from_slice(&e.best_states[..n]);
                best = Some((total, n, solved.cost, solved.status));
            }
        }
        let Some((total, n, _, status)) = best else {
            self.prev_t_ns = None;
            return Err(last_err.unwrap_or_else(|| PlanError::NonFinitePlan("no horizon was solved".into())));
        };
        if !(self.out_controls[..n].iter().all(Control::is_finite) && self.out_states[..n].iter().all(State::is_finite))
        {
            self.prev_t_ns = None;
            return Err(PlanError::NonFinitePlan("the best plan has a non-finite control or state".into()));
        }
        self.best_n = n;
        self.prev_controls[..n].copy_from_slice(&self.out_controls[..n]);
        self.prev_t_ns = Some(t_origin_ns);
        out.controls.extend_from_slice(&self.out_controls[..n]);
        out.predicted.extend_from_slice(&self.out_states[..n]);
        out.cost = total;
        out.iterations = iterations;
        out.status = status;
        Ok(())
    }

    fn reset(&mut self) {
        self.prev_t_ns = None;
        self.best_n = 0;
        self.done = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_learn::model::KinematicBicycle;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    fn connector(goal: Goal) -> Connector {
        let cfg = OptimizerConfig::defaults();
        let m = KinematicBicycle::new(0.05, cfg.limits.wheelbase_m, cfg.limits.max_steer_rad);
        Connector::new(Box::new(m), goal, &cfg).unwrap()
    }

    #[test]
    fn headings_compare_modulo_two_pi_and_done_holds_until_pushed_away() {
        let mut c = connector(Goal::at_rest(-5.0, 0.0, 3.0 * PI / 2.0));
        let mut plan = Plan::new();
        for theta in [-PI / 2.0, 3.0 * PI / 2.0, 3.0 * PI / 2.0 + 4.0 * PI, -PI / 2.0 - 0.05] {
            c.reset();
            let s = State { x: -5.03, y: 0.02, theta, ..Default::default() };
            c.plan(&[s; HISTORY], 0, &mut plan).unwrap();
            assert_eq!(plan.status, PlanStatus::Done, "theta {theta}");
            assert_eq!(plan.controls.len(), 10);
            assert!(plan.controls.iter().all(|u| *u == Control::default()));
            assert!(plan.predicted.iter().all(|p| p.x == s.x && p.vx == 0.0));
        }
        // Pushed 0.2 m (within the release radius): still done; 0.5 m: drives back.
        let s = State { x: -5.2, y: 0.0, theta: -PI / 2.0, ..Default::default() };
        c.plan(&[s; HISTORY], 1, &mut plan).unwrap();
        assert_eq!(plan.status, PlanStatus::Done);
        let s = State { x: -5.5, y: 0.0, theta: -PI / 2.0, ..Default::default() };
        c.plan(&[s; HISTORY], 2, &mut plan).unwrap();
        assert_ne!(plan.status, PlanStatus::Done);
        assert!(!plan.controls.is_empty() && plan.controls.len() <= MAX_STEPS);
        // Wrong heading at the right place, or moving: not done.
        let mut c = connector(Goal::at_rest(0.0, 0.0, 0.0));
        c.plan(&[State { theta: 0.5, ..Default::default() }; HISTORY], 0, &mut plan).unwrap();
        assert_ne!(plan.status, PlanStatus::Done);
        c.reset();
        c.plan(&[State { vx: 0.5, ..Default::default() }; HISTORY], 0, &mut plan).unwrap();
        assert_ne!(plan.status, PlanStatus::Done);
    }

    #[test]
    fn the_first_plan_reaches_the_goal_in_the_model() {
        let goal = Goal::at_rest(-5.0, 0.0, 3.0 * PI / 2.0);
        let mut c = connector(goal);
        let mut plan = Plan::new();
        c.plan(&[State { theta: PI / 2.0, ..Default::default() }; HISTORY], 0, &mut plan).unwrap();
        let f = plan.predicted.last().unwrap();
        let d = (f.x - goal.x).hypot(f.y - goal.y);
        assert!(d < 0.1 && wrap_angle(f.theta - goal.theta).abs() < 0.1 && f.vx.abs() < 0.1, "{f:?}");
        // A left U-turn of about 7.9 m at <= 6 m/s with soft acceleration limits: a few seconds.
        let t = plan.controls.len() as f64 * 0.05;
        assert!((2.0..=5.0).contains(&t), "horizon {t} s");
        let alpha = OptimizerConfig::defaults().connect.alpha;
        assert!(plan.cost.is_finite() && plan.cost > (alpha * t).powi(2) - 1e-9);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]

        #[test]
        fn every_connector_plan_respects_the_limits(
            gx in -6.0..6.0f64, gy in -6.0..6.0f64, gth in -4.0..4.0f64,
            v0 in 0.0..3.0f64, w0 in -1.0..1.0f64, replans in 1usize..3,
        ) {
            let cfg = OptimizerConfig::defaults();
            let mut c = connector(Goal::at_rest(gx, gy, gth));
            let mut hist = [State { vx: v0, omega: w0, ..Default::default() }; HISTORY];
            let mut plan = Plan::new();
            for k in 0..replans {
                c.plan(&hist, k as u64 * 200_000_000, &mut plan).unwrap();
                prop_assert!(!plan.controls.is_empty() && plan.controls.len() <= MAX_STEPS);
                prop_assert_eq!(plan.controls.len(), plan.predicted.len());
                for u in &plan.controls {
                    prop_assert!(u.v >= cfg.connect.v_min_mps && u.v <= cfg.limits.v_max_mps, "{:?}", u);
                    prop_assert!(u.omega.abs() <= u.v.abs() * cfg.limits.kappa_max() + 1e-12, "{:?}", u);
                }
                if plan.predicted.len() > 4 {
                    hist.copy_within(4.., 0);
                    for i in 0..4 {
                        hist[HISTORY - 4 + i] = plan.predicted[i];
                    }
                }
            }
        }
    }
}
