//! Path following (paper eq. 7): [`PathFollower`].
//!
//! Each plan: the newest state ξ is localized on the path with the progress-aware [`Localizer`] (its search
//! window around the last progress keeps the car on its branch where a figure 8 crosses itself); the
//! reference x*₁…x*ₙ is taken along the path from ξ's progress at the desired speed (the path's own speed
//! column when it has one), `n = horizon_s / τ` (1 s → 20 steps); and
//!
//! ```text
//! min_u Σᵢ w_pos² ‖(x*ᵢ, y*ᵢ) − (x̂ᵢ, ŷᵢ)‖² + w_head² (θ*ᵢ − θ̂ᵢ)² + w_speed² (v*ᵢ − v̂xᵢ)²
//!         + w_dv² (vᵢ − vᵢ₋₁)² + w_dω² (ωᵢ − ωᵢ₋₁)² + w_reg² ‖(pᵢ, qᵢ)‖²
//! ```
//!
//! over the reparametrized controls (see [`crate::nls`]; `v ∈ (v_min, v_max)`, `|ω| < |v| tan δ_max / L`).
//! The position term is the paper's; the heading term makes the car arrive along the path (not only on it);
//! the small speed term lets a model that predicts the speed lag (FKD, the oracle) ask for it early; the
//! smoothness terms (with `v₀, ω₀` = ξ's measured `vx, ω`) damp bang-bang plans the servo and the ESC
//! cannot follow. Reference headings are unwrapped along the path from ξ's continuous heading, so they never
//! jump by 2π.
//!
//! **Warm start**: the previous plan's parameters shifted by the elapsed steps
//! `k = round((t_origin − t_prev) / τ)`, padded with its last control. **Cold start** (first plan, after
//! [`Planner::reset`], or `k ≥ n`): the reference speed and `ω = v κ(s)` of the path's curvature.

use fkd_common::geometry::{Localizer, Located, Path};
use fkd_common::{Control, State, MAX_STEPS};

use crate::config::{FollowConfig, LimitsConfig, OptimizerConfig, SolverConfig};
use crate::nls::{shift_params, Engine, Mapping, Objective, Solved};
use crate::{check_history, ForwardModel, Plan, PlanError, Planner, HISTORY};

/// Residual rows per step of the following objective.
const ROWS: usize = 8;

/// One reference state: where the car should be after step `i`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RefPoint {
    pub x: f64,
    pub y: f64,
    /// Continuous (unwrapped consistently with the car's heading).
    pub theta: f64,
    pub v: f64,
    /// Progress along the path [m] (laps included) and the path's curvature there.
    pub progress: f64,
    pub kappa: f64,
}

/// The path's speed at arc length `s` (interpolated), when the path has a speed column.
pub fn path_speed_at(path: &Path, s: f64) -> Option<f64> {
    let v = path.speed.as_ref()?;
    let m = v.len();
    let s = if path.closed { s.rem_euclid(path.length) } else { s.clamp(0.0, path.s[m - 1]) };
    let f = s / path.step;
    let i = (f.floor() as usize).min(m - 1);
    let j = if path.closed { (i + 1) % m } else { (i + 1).min(m - 1) };
    let t = f - i as f64;
    Some(v[i] + t * (v[j] - v[i]))
}

fn wrap(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI
}

/// The reference x*₁…x*ₙ from progress `progress` (the car's, heading `theta_car`) at `speed` (or the
/// path's speed column), one point per τ. On an open path the reference stops at the end (speed 0).
pub fn build_reference(path: &Path, progress: f64, theta_car: f64, speed: f64, tau: f64, out: &mut [RefPoint]) {
    let end = path.s[path.len() - 1];
    let mut s = progress;
    let (_, _, mut h_prev, _) = path.at(s);
    let mut theta = theta_car + wrap(h_prev - theta_car);
    for r in out.iter_mut() {
        let mut v = path_speed_at(path, s).unwrap_or(speed);
        if !path.closed && s >= end {
            v = 0.0;
        }
        s += v * tau;
        if !path.closed {
            s = s.min(end);
        }
        let (x, y, h, kappa) = path.at(s);
        theta += wrap(h - h_prev);
        h_prev = h;
        *r = RefPoint { x, y, theta, v, progress: s, kappa };
    }
}

struct FollowObjective<'a> {
    reference: &'a [RefPoint],
    v0: f64,
    w0: f64,
    cfg: &'a FollowConfig,
}

impl Objective for FollowObjective<'_> {
    fn rows(&self, n: usize) -> usize {
        ROWS * n
    }

    fn residuals(&self, params: &[f64], controls: &[Control], states: &[State], out: &mut [f64]) {
        let c = self.cfg;
        let (mut vp, mut wp) = (self.v0, self.w0);
        for (i, ((s, r), u)) in states.iter().zip(self.reference).zip(controls).enumerate() {
            let o = &mut out[ROWS * i..ROWS * (i + 1)];
            o[0] = c.w_position * (r.x - s.x);
            o[1] = c.w_position * (r.y - s.y);
            o[2] = c.w_heading * (r.theta - s.theta);
            o[3] = c.w_speed * (r.v - s.vx);
            o[4] = c.w_dv * (u.v - vp);
            o[5] = c.w_domega * (u.omega - wp);
            o[6] = c.w_reg * params[2 * i];
            o[7] = c.w_reg * params[2 * i + 1];
            vp = u.v;
            wp = u.omega;
        }
    }
}

/// The paper's path follower over any [`ForwardModel`].
pub struct PathFollower {
    engine: Engine,
    path: Path,
    localizer: Localizer,
    speed_mps: f64,
    cfg: FollowConfig,
    solver: SolverConfig,
    map: Mapping,
    n: usize,
    tau_s: f64,
    reference: Vec<RefPoint>,
    params: Vec<f64>,
    prev_t_ns: Option<u64>,
    located: Option<Located>,
    last: Option<Solved>,
    name: String,
}

impl PathFollower {
    /// A follower of `path` at `speed_mps` (used where the path has no speed column) with `model`, configured
    /// by `cfg` (`[optimizer.limits]`, `[optimizer.solver]`, `[optimizer.follow]`).
    pub fn new(
        model: Box<dyn ForwardModel + Send>,
        path: Path,
        speed_mps: f64,
        cfg: &OptimizerConfig,
    ) -> Result<Self, PlanError> {
        cfg.validate().map_err(|e| PlanError::Config(e.to_string()))?;
        Self::with_parts(model, path, speed_mps, cfg.follow, cfg.solver, cfg.limits)
    }

    pub fn with_parts(
        model: Box<dyn ForwardModel + Send>,
        path: Path,
        speed_mps: f64,
        cfg: FollowConfig,
        solver: SolverConfig,
        limits: LimitsConfig,
    ) -> Result<Self, PlanError> {
        if !(speed_mps.is_finite() && speed_mps > cfg.v_min_mps && speed_mps < limits.v_max_mps) {
            return Err(PlanError::Config(format!(
                "desired speed {speed_mps} m/s: expected optimizer.follow.v_min_mps ({}) < speed < \
                 optimizer.limits.v_max_mps ({})",
                cfg.v_min_mps, limits.v_max_mps
            )));
        }
        if path.len() < 2 {
            return Err(PlanError::Config("the path has fewer than 2 points".into()));
        }
        let tau_s = model.tau_s();
        let n = ((cfg.horizon_s / tau_s).round() as usize).clamp(1, MAX_STEPS);
        let name = format!("optim-{}", model.name());
        Ok(Self {
            engine: Engine::new(model, ROWS),
            localizer: Localizer::new(cfg.localizer_back_m, cfg.localizer_ahead_m),
            path,
            speed_mps,
            map: Mapping { v_min: cfg.v_min_mps, v_max: limits.v_max_mps, kappa_max: limits.kappa_max() },
            cfg,
            solver,
            n,
            tau_s,
            reference: vec![RefPoint::default(); n],
            params: vec![0.0; 2 * n],
            prev_t_ns: None,
            located: None,
            last: None,
            name,
        })
    }

    /// Changes the desired speed (paths without a speed column).
    pub fn set_speed(&mut self, speed_mps: f64) {
        self.speed_mps = speed_mps;
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Steps in the horizon.
    pub fn horizon_steps(&self) -> usize {
        self.n
    }

    /// The reference of the last plan.
    pub fn reference(&self) -> &[RefPoint] {
        &self.reference
    }

    /// Where the last plan's origin state was on the path.
    pub fn located(&self) -> Option<Located> {
        self.located
    }

    /// Statistics of the last solve.
    pub fn last_solve(&self) -> Option<Solved> {
        self.last
    }

    /// The parameters the next plan starts from (after a plan: its solution).
    pub fn params(&self) -> &[f64] {
        &self.params
    }

    /// The warm start for a plan at `t_origin_ns`: true if the previous plan was shifted into `params`.
    fn warm_start(&mut self, t_origin_ns: u64) -> bool {
        let Some(prev) = self.prev_t_ns else { return false };
        if t_origin_ns < prev {
            return false;
        }
        let tau_ns = self.tau_s * 1e9;
        let k = ((t_origin_ns - prev) as f64 / tau_ns).round() as usize;
        if k >= self.n {
            return false;
        }
        shift_params(&mut self.params, k);
        let clip = self.solver.param_clip;
        for p in self.params.iter_mut() {
            *p = p.clamp(-clip, clip);
        }
        true
    }

    fn cold_start(&mut self) {
        for (i, r) in self.reference.iter().enumerate() {
            let v = r.v.max(self.cfg.v_min_mps + 0.1 * (self.map.v_max - self.cfg.v_min_mps));
            let (p, q) = self.map.params(Control { v, omega: v * r.kappa }, self.solver.param_clip);
            self.params[2 * i] = p;
            self.params[2 * i + 1] = q;
        }
    }
}

impl Planner for PathFollower {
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
        let loc = self.localizer.locate(&self.path, xi.x, xi.y, xi.theta);
        self.located = Some(loc);
        build_reference(&self.path, loc.progress, xi.theta, self.speed_mps, self.tau_s, &mut self.reference);
        if !self.warm_start(t_origin_ns) {
            self.cold_start();
        }
        self.engine.history[0] = *history;
        let obj = FollowObjective { reference: &self.reference, v0: xi.vx, w0: xi.omega, cfg: &self.cfg };
        let n = self.n;
        let solved = match self.engine.solve(&obj, self.map, n, &self.params, &self.solver) {
            Ok(s) => s,
            Err(e) => {
                self.prev_t_ns = None;
                return Err(e);
            }
        };
        let e = &self.engine;
        if !(e.best_controls[..n].iter().all(Control::is_finite) && e.best_states[..n].iter().all(State::is_finite)) {
            self.prev_t_ns = None;
            return Err(PlanError::NonFinitePlan("the best plan has a non-finite control or state".into()));
        }
        self.params.copy_from_slice(&e.best_params[..2 * n]);
        self.prev_t_ns = Some(t_origin_ns);
        self.last = Some(solved);
        out.controls.extend_from_slice(&e.best_controls[..n]);
        out.predicted.extend_from_slice(&e.best_states[..n]);
        out.cost = solved.cost;
        out.iterations = solved.iterations;
        out.status = solved.status;
        Ok(())
    }

    fn reset(&mut self) {
        self.localizer = Localizer::new(self.cfg.localizer_back_m, self.cfg.localizer_ahead_m);
        self.prev_t_ns = None;
        self.located = None;
        self.last = None;
    }
}
