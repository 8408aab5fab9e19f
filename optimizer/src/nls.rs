//! The non-linear least-squares engine both planners share: the smooth reparametrization of the controls, the
//! batched forward-difference Jacobian, and argmin's Gauss-Newton with a backtracking line search.
//!
//! **Parametrization.** A plan of `n` controls is `2n` unconstrained parameters `(p_i, q_i)`:
//!
//! ```text
//! v_i = v_mid + v_half · tanh(p_i)              v_mid = (v_min + v_max) / 2, v_half = (v_max - v_min) / 2
//! ω_i = v_i · κ_max · tanh(q_i)                  κ_max = tan(δ_max) / L
//! ```
//!
//! so every parameter vector maps to controls inside the limits (`v ∈ (v_min, v_max)`,
//! `|ω| < |v| κ_max`) and Gauss-Newton needs no constraints. `q` is a normalized curvature, so a speed change
//! (`p`) keeps the path's shape. The cost of the choice: the limits are approached only asymptotically, and
//! near `tanh` saturation the gradient fades (starts are clipped to `|p|, |q| ≤ param_clip`; a small
//! `w_reg · (p, q)` residual keeps `JᵀJ` positive definite, so argmin's inversion never fails).
//!
//! **Jacobian.** Forward differences on the parameters: the base sequence and the `2n` sequences with one
//! parameter moved by `fd_step` are `2n + 1` candidates of ONE [`ForwardModel::rollout`] call (41 for
//! `n = 20`); column `j` is `(r(p + h e_j) − r(p)) / h`. Residuals that do not involve the model (smoothness,
//! regularization) are differenced the same way (they are exact up to `O(h)`).
//!
//! **Solvers** (`[optimizer.solver] method`). `"gauss-newton"` (default): the engine's own Gauss-Newton over
//! buffers allocated once in [`Engine::new`]: an iteration is the Jacobian's batch (candidate 0 is the point
//! itself) and ONE batched rollout of `line_search_batch` step lengths 1, ρ, ρ², …; the longest that passes
//! Armijo on Σr² is taken (a second batch further down if none does); `JᵀJ` and `Jᵀr` by dot products over the
//! Jacobian's contiguous columns, the step by an in-place Cholesky solve. No heap allocation per solve.
//! `"argmin"`: argmin 0.11's `GaussNewtonLS` with `BacktrackingLineSearch` + Armijo over nalgebra
//! `DVector`/`DMatrix`, the baseline. Its line search scores a point by `‖r‖` (not `‖r‖²`) with the gradient
//! `Jᵀr` (of `½‖r‖²`), stricter by the factor `‖r‖`, harmless with `c = 1e-4`; it has no iteration limit of
//! its own, so the engine counts single rollouts and stops the solve past `max_evaluations`; it allocates per
//! iteration (the residual and Jacobian it receives by value, `JᵀJ`, its inverse, parameter clones).
//! Whatever happens, the best point ever evaluated is the result.

use std::cell::RefCell;

use argmin::core::{Error as ArgminError, Executor, IterState, Jacobian, Operator, State as _, TerminationReason};
use argmin::solver::gaussnewton::GaussNewtonLS;
use argmin::solver::linesearch::condition::ArmijoCondition;
use argmin::solver::linesearch::BacktrackingLineSearch;
use fkd_common::{Control, State, MAX_STEPS};
use nalgebra::{DMatrix, DVector};

use crate::config::{SolverConfig, SolverMethod};
use crate::correction::{Correction, CorrectionConfig, Hindcast};
use crate::{ForwardModel, ModelError, PlanError, PlanStatus, HISTORY};

/// Residual value given to every row of a candidate whose rollout is not finite (the line search backs off).
const PENALTY: f64 = 1e3;

/// The most step lengths one batched line-search call tries (`[optimizer.solver] line_search_batch`).
pub const MAX_TRIALS: usize = 16;

/// The map from unconstrained parameters to controls within the limits (see the module doc).
#[derive(Debug, Clone, Copy)]
pub struct Mapping {
    pub v_min: f64,
    pub v_max: f64,
    pub kappa_max: f64,
}

impl Mapping {
    pub fn control(&self, p: f64, q: f64) -> Control {
        let mid = 0.5 * (self.v_min + self.v_max);
        let half = 0.5 * (self.v_max - self.v_min);
        let v = mid + half * p.tanh();
        Control { v, omega: v * self.kappa_max * q.tanh() }
    }

    /// The parameters of `c` (clipped to `±clip`; a control outside the limits maps to the nearest inside).
    pub fn params(&self, c: Control, clip: f64) -> (f64, f64) {
        let mid = 0.5 * (self.v_min + self.v_max);
        let half = 0.5 * (self.v_max - self.v_min);
        let t = ((c.v - mid) / half).clamp(-0.9999, 0.9999);
        let p = t.atanh().clamp(-clip, clip);
        let v = mid + half * p.tanh();
        let q = if v.abs() < 1e-9 {
            0.0
        } else {
            (c.omega / (v * self.kappa_max)).clamp(-0.9999, 0.9999).atanh().clamp(-clip, clip)
        };
        (p, q)
    }

    /// Controls of a parameter vector (`out.len()` = `params.len() / 2`).
    pub fn controls(&self, params: &[f64], out: &mut [Control]) {
        for (c, pq) in out.iter_mut().zip(params.chunks_exact(2)) {
            *c = self.control(pq[0], pq[1]);
        }
    }
}

/// A horizon of `n` steps whose controls are given at `knots` points (`knots == n`: one per step) and
/// interpolated linearly in between (in parameter space, so they stay within the limits). Long horizons
/// with few knots keep the Jacobian's batch (`2 knots + 1` candidates) and `JᵀJ` small.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Horizon {
    pub n: usize,
    pub knots: usize,
}

impl Horizon {
    pub fn per_step(n: usize) -> Self {
        Self { n, knots: n }
    }

    /// At most `max_knots` knots (at least 2, and never more than `n`).
    pub fn with_max_knots(n: usize, max_knots: usize) -> Self {
        Self { n, knots: n.min(max_knots.max(2)) }
    }

    /// Number of parameters (2 per knot).
    pub fn params(&self) -> usize {
        2 * self.knots
    }

    /// The (fractional) step of knot `j`.
    pub fn knot_step(&self, j: usize) -> f64 {
        if self.knots <= 1 {
            0.0
        } else {
            j as f64 * (self.n - 1) as f64 / (self.knots - 1) as f64
        }
    }

    /// Knot parameters (`2 knots`) sampled from per-step ones (`2n`), linearly between steps: the start of a
    /// solve on this horizon from a per-step plan. [`Horizon::expand`] then `sample` gives the knots back where
    /// they fall on steps; a knot between two steps reads the line between them.
    pub fn sample(&self, per_step: &[f64], out: &mut [f64]) {
        if self.knots == self.n {
            out[..2 * self.n].copy_from_slice(&per_step[..2 * self.n]);
            return;
        }
        for j in 0..self.knots {
            let f = self.knot_step(j);
            let i = (f.floor() as usize).min(self.n - 1);
            let t = f - i as f64;
            let i1 = (i + 1).min(self.n - 1);
            for c in 0..2 {
                out[2 * j + c] = per_step[2 * i + c] + t * (per_step[2 * i1 + c] - per_step[2 * i + c]);
            }
        }
    }

    /// Per-step parameters (`2n`) from knot parameters (`2 knots`).
    pub fn expand(&self, kp: &[f64], out: &mut [f64]) {
        if self.knots == self.n {
            out[..2 * self.n].copy_from_slice(&kp[..2 * self.n]);
            return;
        }
        let scale = (self.knots - 1) as f64 / (self.n - 1) as f64;
        for i in 0..self.n {
            let f = i as f64 * scale;
            let j = (f.floor() as usize).min(self.knots - 2);
            let t = f - j as f64;
            out[2 * i] = kp[2 * j] + t * (kp[2 * j + 2] - kp[2 * j]);
            out[2 * i + 1] = kp[2 * j + 1] + t * (kp[2 * j + 3] - kp[2 * j + 1]);
        }
    }
}

/// A least-squares objective over one candidate's rollout.
pub trait Objective {
    /// Residual rows for a horizon of `n` steps.
    fn rows(&self, n: usize) -> usize;
    /// Writes the residuals of a candidate: its per-step parameters (`2n`), its controls and its predicted
    /// states (`n`).
    fn residuals(&self, params: &[f64], controls: &[Control], states: &[State], out: &mut [f64]);
}

/// What a solve produced (the best point itself is in [`Engine::best_params`] and friends).
#[derive(Debug, Clone, Copy)]
pub struct Solved {
    /// Σ r² at the best point.
    pub cost: f64,
    /// Gauss-Newton iterations (Jacobians) done.
    pub iterations: u32,
    pub status: PlanStatus,
    /// Model calls: line-search calls (argmin: single trial rollouts; own: batches) and Jacobian batches.
    pub evaluations: u32,
}

/// The model and every buffer a solve needs, allocated once.
pub struct Engine {
    pub model: Box<dyn ForwardModel + Send>,
    pub history: [[State; HISTORY]; 1],
    /// The controls executed over the history (oldest first; the input of an FKD of layout v2): set with the
    /// history by [`Engine::set_history`].
    pub past: [[Control; HISTORY]; 1],
    /// The executed past controls given for the next solve ([`Engine::set_past`]).
    executed_past: Option<[Control; HISTORY]>,
    /// Committed controls (see [`Engine::set_committed`]): the first steps of every rollout, not optimized.
    committed: Vec<Control>,
    controls: Vec<Control>,
    states: Vec<State>,
    res: Vec<f64>,
    /// Knot parameters of every candidate of a batched rollout (Jacobian columns, line-search trials).
    cand: Vec<f64>,
    /// Gauss-Newton buffers: the point, the Jacobian (rows × params, column-major), JᵀJ, Jᵀr, the step.
    x: Vec<f64>,
    /// Knot parameters of the line search's trial points.
    trials: Vec<f64>,
    jac: Vec<f64>,
    jtj: Vec<f64>,
    grad: Vec<f64>,
    step: Vec<f64>,
    pq: Vec<f64>,
    last_params: Vec<f64>,
    last_res: Vec<f64>,
    have_last: bool,
    pub best_params: Vec<f64>,
    pub best_controls: Vec<Control>,
    pub best_states: Vec<State>,
    pub best_cost: f64,
    evaluations: u32,
    jacobians: u32,
    model_error: Option<ModelError>,
    /// The model's systematic error, measured by [`Engine::observe`] and taken out of every rollout.
    correction: Correction,
}

impl Engine {
    /// `rows_per_step`: the most residual rows per step any objective used with it has.
    pub fn new(model: Box<dyn ForwardModel + Send>, rows_per_step: usize) -> Self {
        let cand = 2 * MAX_STEPS + 1;
        let rows = rows_per_step * MAX_STEPS + 16;
        Self {
            model,
            history: [[State::default(); HISTORY]],
            past: [[Control::default(); HISTORY]],
            executed_past: None,
            committed: Vec::with_capacity(MAX_STEPS),
            controls: vec![Control::default(); cand * MAX_STEPS],
            states: vec![State::default(); cand * MAX_STEPS],
            res: vec![0.0; cand * rows],
            cand: vec![0.0; cand * 2 * MAX_STEPS],
            x: vec![0.0; 2 * MAX_STEPS],
            trials: vec![0.0; MAX_TRIALS * 2 * MAX_STEPS],
            jac: vec![0.0; rows * 2 * MAX_STEPS],
            jtj: vec![0.0; 4 * MAX_STEPS * MAX_STEPS],
            grad: vec![0.0; 2 * MAX_STEPS],
            step: vec![0.0; 2 * MAX_STEPS],
            // Per-step parameters of every Jacobian candidate (expanded once, used for controls and residuals).
            pq: vec![0.0; cand * 2 * MAX_STEPS],
            last_params: vec![0.0; 2 * MAX_STEPS],
            last_res: vec![0.0; rows],
            have_last: false,
            best_params: vec![0.0; 2 * MAX_STEPS],
            best_controls: vec![Control::default(); MAX_STEPS],
            best_states: vec![State::default(); MAX_STEPS],
            best_cost: f64::INFINITY,
            evaluations: 0,
            jacobians: 0,
            model_error: None,
            correction: Correction::new(CorrectionConfig::OFF),
        }
    }

    /// Corrects the model online with `cfg` from now on (the gains start at 0).
    pub fn set_correction(&mut self, cfg: CorrectionConfig) {
        self.correction = Correction::new(cfg);
    }

    /// The online correction (its gains, its hindcasts).
    pub fn correction(&self) -> &Correction {
        &self.correction
    }

    /// Forgets the correction's hindcasts (a new run): its gains are 0 again.
    pub fn reset_correction(&mut self) {
        self.correction.reset();
    }

    /// A hindcast (see [`crate::correction`]): the raw model predicts the second half of `h` from its first
    /// half with the controls executed, and the correction's gains take in how far the car was from it.
    pub fn observe(&mut self, h: &Hindcast) -> Result<(), ModelError> {
        if !self.correction.enabled() {
            return Ok(());
        }
        let before = [*h.before()];
        let past = [h.before_past().copied().unwrap_or_else(|| fkd_learn::features::implied_past_controls(h.before()))];
        self.model.rollout(&before, &past, h.executed(), HISTORY, &mut self.states[..HISTORY])?;
        let (origin, actual) = (h.before()[HISTORY - 1], h.after()[HISTORY - 1]);
        self.correction.update(h.t_origin_ns(), &origin, &self.states[..HISTORY], &actual);
        Ok(())
    }

    /// Fixes the first `controls.len()` steps of every rollout to `controls`: what the car executes from the
    /// origin state on before this solve's plan can reach the executor (the controls already sent, and those
    /// of the queue in force until the new plan arrives). The parameters then describe the steps after them,
    /// every rollout is `committed + hz.n` steps long, and an objective is given all of its controls and
    /// states (the parameters of the free steps only). At most `MAX_STEPS - hz.n` are used by a solve.
    pub fn set_committed(&mut self, controls: &[Control]) {
        self.committed.clear();
        self.committed.extend_from_slice(&controls[..controls.len().min(MAX_STEPS)]);
    }

    /// The controls the executor sent over the next history's steps (from the `actuation` stream), or `None`
    /// where they are not known: [`Engine::set_history`] then takes the ones the states imply.
    pub fn set_past(&mut self, past: Option<&[Control; HISTORY]>) {
        self.executed_past = past.copied();
    }

    /// The history of the next solves and its past controls: those given to [`Engine::set_past`] (which it
    /// forgets: they belong to one history) or else [`fkd_learn::features::implied_past_controls`].
    pub fn set_history(&mut self, history: &[State; HISTORY]) {
        self.history[0] = *history;
        self.past[0] = self.executed_past.take().unwrap_or_else(|| fkd_learn::features::implied_past_controls(history));
    }

    /// The committed controls of the next solves.
    pub fn committed(&self) -> &[Control] {
        &self.committed
    }

    /// Steps of every rollout of a solve over `hz`: the committed ones and `hz.n` free ones.
    pub fn total(&self, hz: Horizon) -> usize {
        self.committed.len() + hz.n
    }

    fn begin(&mut self) {
        self.have_last = false;
        self.best_cost = f64::INFINITY;
        self.evaluations = 0;
        self.jacobians = 0;
        self.model_error = None;
    }

    fn keep_if_best(&mut self, params: &[f64], cand: usize, n: usize, cost: f64) {
        // `n`: the total steps of a rollout (committed + free).
        if cost < self.best_cost {
            self.best_cost = cost;
            self.best_params[..params.len()].copy_from_slice(params);
            self.best_controls[..n].copy_from_slice(&self.controls[cand * n..(cand + 1) * n]);
            self.best_states[..n].copy_from_slice(&self.states[cand * n..(cand + 1) * n]);
        }
    }

    /// Residuals at `params` into `last_res` (cached: the same point twice costs one rollout).
    fn evaluate<O: Objective>(
        &mut self,
        obj: &O,
        map: &Mapping,
        hz: Horizon,
        params: &[f64],
        max_evals: u32,
    ) -> Result<(), ArgminError> {
        let (k, n) = (self.committed.len(), self.total(hz));
        let rows = obj.rows(n);
        let m = hz.params();
        if self.have_last && self.last_params[..m] == *params {
            return Ok(());
        }
        if self.evaluations >= max_evals {
            return Err(ArgminError::msg("evaluation budget spent"));
        }
        self.evaluations += 1;
        hz.expand(params, &mut self.pq);
        self.controls[..k].copy_from_slice(&self.committed);
        map.controls(&self.pq[..2 * hz.n], &mut self.controls[k..n]);
        let finite = match self.model.rollout(&self.history, &self.past, &self.controls[..n], n, &mut self.states[..n])
        {
            Ok(()) => {
                self.correction.apply(&self.history[0][HISTORY - 1], &mut self.states[..n], n);
                true
            }
            Err(ModelError::NonFinite { .. }) => false,
            Err(e) => {
                let msg = e.to_string();
                self.model_error = Some(e);
                return Err(ArgminError::msg(msg));
            }
        };
        let out = &mut self.last_res[..rows];
        obj.residuals(&self.pq[..2 * hz.n], &self.controls[..n], &self.states[..n], out);
        if finite && out.iter().all(|r| r.is_finite()) && self.states[..n].iter().all(State::is_finite) {
            let cost = out.iter().map(|r| r * r).sum();
            self.keep_if_best(params, 0, n, cost);
        } else {
            out.fill(PENALTY);
        }
        self.last_params[..m].copy_from_slice(params);
        self.have_last = true;
        Ok(())
    }

    /// The `2 knots + 1` candidates of a forward-difference Jacobian in one rollout call; residuals of
    /// candidate `b` in `res[b * rows..(b + 1) * rows]`.
    pub fn jacobian_rollout<O: Objective>(
        &mut self,
        obj: &O,
        map: &Mapping,
        hz: Horizon,
        params: &[f64],
        h: f64,
    ) -> Result<(), ModelError> {
        let rows = obj.rows(self.total(hz));
        let m = hz.params();
        let batch = m + 1;
        let mut cand = std::mem::take(&mut self.cand);
        for b in 0..batch {
            let pp = &mut cand[b * m..(b + 1) * m];
            pp.copy_from_slice(params);
            if b > 0 {
                pp[b - 1] += h;
            }
        }
        let r = self.rollout_candidates(obj, map, hz, &cand, batch);
        self.cand = cand;
        r?;
        if let Some(bad) = self.res[..batch * rows].iter().position(|r| !r.is_finite()) {
            let n = self.total(hz);
            return Err(ModelError::NonFinite { candidate: bad / rows, step: (bad % rows) * n / rows.max(1) });
        }
        Ok(())
    }

    /// Rolls out the candidates whose knot parameters are the first `batch` rows of `cand` (`hz.params()`
    /// each) in one model call; residuals of candidate `b` in `res[b * rows..(b + 1) * rows]`.
    fn rollout_candidates<O: Objective>(
        &mut self,
        obj: &O,
        map: &Mapping,
        hz: Horizon,
        cand: &[f64],
        batch: usize,
    ) -> Result<(), ModelError> {
        let (k, n, f) = (self.committed.len(), self.total(hz), hz.n);
        let rows = obj.rows(n);
        let m = hz.params();
        for b in 0..batch {
            let pq = &mut self.pq[b * 2 * f..(b + 1) * 2 * f];
            hz.expand(&cand[b * m..(b + 1) * m], pq);
            let c = &mut self.controls[b * n..(b + 1) * n];
            c[..k].copy_from_slice(&self.committed);
            map.controls(pq, &mut c[k..]);
        }
        self.model.rollout(&self.history, &self.past, &self.controls[..batch * n], n, &mut self.states[..batch * n])?;
        self.correction.apply(&self.history[0][HISTORY - 1], &mut self.states[..batch * n], n);
        for b in 0..batch {
            obj.residuals(
                &self.pq[b * 2 * f..(b + 1) * 2 * f],
                &self.controls[b * n..(b + 1) * n],
                &self.states[b * n..(b + 1) * n],
                &mut self.res[b * rows..(b + 1) * rows],
            );
        }
        Ok(())
    }

    /// Σ r² of candidate `b` of the last rollout, or infinity where a residual or a state is not finite.
    fn candidate_cost(&self, rows: usize, n: usize, b: usize) -> f64 {
        let r = &self.res[b * rows..(b + 1) * rows];
        if r.iter().all(|x| x.is_finite()) && self.states[b * n..(b + 1) * n].iter().all(State::is_finite) {
            r.iter().map(|x| x * x).sum()
        } else {
            f64::INFINITY
        }
    }

    /// Residuals of candidate `b` of the last [`Engine::jacobian_rollout`].
    pub fn candidate_residuals(&self, rows: usize, b: usize) -> &[f64] {
        &self.res[b * rows..(b + 1) * rows]
    }

    fn jacobian<O: Objective>(
        &mut self,
        obj: &O,
        map: &Mapping,
        hz: Horizon,
        params: &[f64],
        h: f64,
    ) -> Result<DMatrix<f64>, ArgminError> {
        let n = self.total(hz);
        let rows = obj.rows(n);
        self.jacobians += 1;
        if let Err(e) = self.jacobian_rollout(obj, map, hz, params, h) {
            let msg = e.to_string();
            if !matches!(e, ModelError::NonFinite { .. }) {
                self.model_error = Some(e);
            }
            return Err(ArgminError::msg(msg));
        }
        let cost = self.res[..rows].iter().map(|r| r * r).sum();
        self.keep_if_best(params, 0, n, cost);
        let res = &self.res;
        Ok(DMatrix::from_fn(rows, hz.params(), |r, j| (res[(j + 1) * rows + r] - res[r]) / h))
    }

    /// Minimizes `obj` over the horizon `hz` from the knot parameters `p0` (`2 knots`). The best point is
    /// left in `best_params` (knots), `best_controls`, `best_states` (`n` each).
    pub fn solve<O: Objective>(
        &mut self,
        obj: &O,
        map: Mapping,
        hz: Horizon,
        p0: &[f64],
        cfg: &SolverConfig,
    ) -> Result<Solved, PlanError> {
        self.begin();
        self.committed.truncate(MAX_STEPS.saturating_sub(hz.n));
        let status = match cfg.method {
            SolverMethod::GaussNewton => self.solve_gn(obj, &map, hz, p0, cfg),
            SolverMethod::Argmin => self.solve_argmin(obj, map, hz, p0, cfg)?,
        };
        if let Some(e) = self.model_error.take() {
            return Err(PlanError::Model(e));
        }
        if !self.best_cost.is_finite() {
            return Err(PlanError::NonFinitePlan(format!(
                "no finite rollout of {} from the start point (model {})",
                hz.n,
                self.model.name()
            )));
        }
        Ok(Solved {
            cost: self.best_cost,
            iterations: self.jacobians,
            status,
            evaluations: self.evaluations + self.jacobians,
        })
    }

    /// `method = "gauss-newton"`: Gauss-Newton over the engine's own buffers, two model calls an iteration.
    fn solve_gn<O: Objective>(
        &mut self,
        obj: &O,
        map: &Mapping,
        hz: Horizon,
        p0: &[f64],
        cfg: &SolverConfig,
    ) -> PlanStatus {
        let m = hz.params();
        let (mut x, mut trials) = (std::mem::take(&mut self.x), std::mem::take(&mut self.trials));
        x[..m].copy_from_slice(p0);
        let status = self.gn_iterations(obj, map, hz, &mut x[..m], &mut trials, cfg);
        (self.x, self.trials) = (x, trials);
        status
    }

    fn gn_iterations<O: Objective>(
        &mut self,
        obj: &O,
        map: &Mapping,
        hz: Horizon,
        x: &mut [f64],
        cand: &mut [f64],
        cfg: &SolverConfig,
    ) -> PlanStatus {
        let n = self.total(hz);
        let rows = obj.rows(n);
        let m = hz.params();
        let trials = cfg.line_search_batch as usize;
        for _ in 0..cfg.max_iterations {
            // 1. The Jacobian's 2m + 1 candidates in one call; candidate 0 is the point itself.
            self.jacobians += 1;
            if let Err(e) = self.jacobian_rollout(obj, map, hz, x, cfg.fd_step) {
                if !matches!(e, ModelError::NonFinite { .. }) {
                    self.model_error = Some(e);
                }
                return PlanStatus::MaxIterations;
            }
            let cost0: f64 = self.res[..rows].iter().map(|r| r * r).sum();
            self.keep_if_best(x, 0, n, cost0);
            // 2. The Gauss-Newton step: (JᵀJ) d = −Jᵀr.
            let h = cfg.fd_step;
            for j in 0..m {
                let (col, base) = (&self.res[(j + 1) * rows..(j + 2) * rows], &self.res[..rows]);
                for (o, (a, b)) in self.jac[j * rows..(j + 1) * rows].iter_mut().zip(col.iter().zip(base)) {
                    *o = (a - b) / h;
                }
            }
            for (j, g) in self.grad[..m].iter_mut().enumerate() {
                *g = dot(&self.jac[j * rows..(j + 1) * rows], &self.res[..rows]);
            }
            if !self.gn_direction(rows, m) {
                return PlanStatus::MaxIterations;
            }
            let slope: f64 = 2.0 * self.grad[..m].iter().zip(&self.step[..m]).map(|(g, d)| g * d).sum::<f64>();
            // 3. The line search: `trials` step lengths 1, ρ, ρ², … in one call (a second call further down
            // if none decreases enough); the longest that passes Armijo is taken.
            let mut taken = None;
            for round in 0..2 {
                if self.evaluations >= cfg.max_evaluations {
                    return PlanStatus::MaxIterations;
                }
                let a0 = cfg.backtrack_rho.powi((round * trials) as i32);
                for t in 0..trials {
                    let a = a0 * cfg.backtrack_rho.powi(t as i32);
                    for ((c, xi), d) in cand[t * m..(t + 1) * m].iter_mut().zip(x.iter()).zip(&self.step[..m]) {
                        *c = xi + a * d;
                    }
                }
                let costs = match self.trial_costs(obj, map, hz, cand, trials) {
                    Ok(c) => c,
                    Err(e) => {
                        self.model_error = Some(e);
                        return PlanStatus::MaxIterations;
                    }
                };
                // As a sequential backtracking search would: the longest step that passes.
                taken = (0..trials)
                    .find(|&t| costs[t] <= cost0 + cfg.armijo_c * a0 * cfg.backtrack_rho.powi(t as i32) * slope)
                    .map(|t| (t, costs[t]));
                if let Some((t, cost)) = taken {
                    x.copy_from_slice(&cand[t * m..(t + 1) * m]);
                    if (cost0.sqrt() - cost.sqrt()).abs() < cfg.tolerance {
                        return PlanStatus::Ok;
                    }
                    break;
                }
            }
            if taken.is_none() {
                // No step length decreases the cost: the point is as good as the model's differences tell.
                return PlanStatus::Ok;
            }
        }
        PlanStatus::MaxIterations
    }

    /// Solves `(JᵀJ) step = −Jᵀr` from `jac` and `grad` by Cholesky (a small multiple of the diagonal is
    /// added where the product is not numerically positive definite). False where it still is not.
    fn gn_direction(&mut self, rows: usize, m: usize) -> bool {
        for damping in [0.0, 1e-9, 1e-6] {
            // JᵀJ from the Jacobian's contiguous columns (no BLAS call: matrixmultiply allocates its packing
            // buffers on every call).
            let (jac, a) = (&self.jac[..rows * m], &mut self.jtj[..m * m]);
            for i in 0..m {
                for j in i..m {
                    let d = dot(&jac[i * rows..(i + 1) * rows], &jac[j * rows..(j + 1) * rows]);
                    a[i * m + j] = d;
                    a[j * m + i] = d;
                }
            }
            let scale = (0..m).map(|i| a[i * m + i]).fold(0.0, f64::max);
            for i in 0..m {
                a[i * m + i] += damping * scale;
            }
            for (s, g) in self.step[..m].iter_mut().zip(&self.grad[..m]) {
                *s = -g;
            }
            if cholesky_solve(&mut self.jtj[..m * m], m, &mut self.step[..m]) {
                return true;
            }
        }
        false
    }

    /// Σ r² of the first `batch` candidates of `cand` (infinity where not finite), each kept if best; one
    /// model call, or one call each where the batch has a non-finite rollout (the model then stops early).
    fn trial_costs<O: Objective>(
        &mut self,
        obj: &O,
        map: &Mapping,
        hz: Horizon,
        cand: &[f64],
        batch: usize,
    ) -> Result<[f64; MAX_TRIALS], ModelError> {
        let (n, m) = (self.total(hz), hz.params());
        let rows = obj.rows(n);
        let mut costs = [f64::INFINITY; MAX_TRIALS];
        self.evaluations += 1;
        match self.rollout_candidates(obj, map, hz, cand, batch) {
            Ok(()) => {
                for (b, c) in costs[..batch].iter_mut().enumerate() {
                    *c = self.candidate_cost(rows, n, b);
                    self.keep_if_best(&cand[b * m..(b + 1) * m], b, n, *c);
                }
            }
            Err(ModelError::NonFinite { .. }) => {
                for (b, c) in costs[..batch].iter_mut().enumerate() {
                    let p = &cand[b * m..(b + 1) * m];
                    match self.rollout_candidates(obj, map, hz, p, 1) {
                        Ok(()) => *c = self.candidate_cost(rows, n, 0),
                        Err(ModelError::NonFinite { .. }) => continue,
                        Err(e) => return Err(e),
                    }
                    self.keep_if_best(p, 0, n, *c);
                }
            }
            Err(e) => return Err(e),
        }
        Ok(costs)
    }

    /// `method = "argmin"`: argmin's `GaussNewtonLS` with its backtracking line search (single rollouts).
    fn solve_argmin<O: Objective>(
        &mut self,
        obj: &O,
        map: Mapping,
        hz: Horizon,
        p0: &[f64],
        cfg: &SolverConfig,
    ) -> Result<PlanStatus, PlanError> {
        let argmin_err = |e: ArgminError| PlanError::Config(format!("solver setup: {e}"));
        let ls = BacktrackingLineSearch::new(ArmijoCondition::new(cfg.armijo_c).map_err(argmin_err)?)
            .rho(cfg.backtrack_rho)
            .map_err(argmin_err)?;
        let solver = GaussNewtonLS::new(ls).with_tolerance(cfg.tolerance).map_err(argmin_err)?;
        let op = Nls { eng: RefCell::new(self), obj, map, hz, h: cfg.fd_step, max_evals: cfg.max_evaluations };
        let init = DVector::from_column_slice(p0);
        type St = IterState<DVector<f64>, DVector<f64>, DMatrix<f64>, (), (), f64>;
        let exec: Executor<_, _, St> = Executor::new(op, solver);
        let run = exec.configure(|s| s.param(init).max_iters(cfg.max_iterations)).ctrlc(false).timer(false).run();
        Ok(match &run {
            Ok(r) => match r.state.get_termination_reason() {
                Some(TerminationReason::SolverConverged) => PlanStatus::Ok,
                _ => PlanStatus::MaxIterations,
            },
            Err(_) => PlanStatus::MaxIterations,
        })
    }
}

/// `a · b` with four accumulators (so it vectorizes).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    acc[0] + acc[1] + acc[2] + acc[3] + tail
}

/// Solves `a x = b` for a symmetric positive definite `a` (`m × m`, column-major; overwritten by its
/// Cholesky factor in the lower triangle), `b` overwritten by `x`. False where `a` is not positive definite.
fn cholesky_solve(a: &mut [f64], m: usize, b: &mut [f64]) -> bool {
    for j in 0..m {
        let mut d = a[j * m + j];
        for k in 0..j {
            d -= a[k * m + j] * a[k * m + j];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        a[j * m + j] = d;
        for i in j + 1..m {
            let mut s = a[j * m + i];
            for k in 0..j {
                s -= a[k * m + i] * a[k * m + j];
            }
            a[j * m + i] = s / d;
        }
    }
    for i in 0..m {
        let mut s = b[i];
        for k in 0..i {
            s -= a[k * m + i] * b[k];
        }
        b[i] = s / a[i * m + i];
    }
    for i in (0..m).rev() {
        let mut s = b[i];
        for k in i + 1..m {
            s -= a[i * m + k] * b[k];
        }
        b[i] = s / a[i * m + i];
    }
    true
}

/// The problem as argmin sees it.
struct Nls<'a, O: Objective> {
    eng: RefCell<&'a mut Engine>,
    obj: &'a O,
    map: Mapping,
    hz: Horizon,
    h: f64,
    max_evals: u32,
}

impl<O: Objective> Operator for Nls<'_, O> {
    type Param = DVector<f64>;
    type Output = DVector<f64>;

    fn apply(&self, p: &DVector<f64>) -> Result<DVector<f64>, ArgminError> {
        let mut e = self.eng.borrow_mut();
        e.evaluate(self.obj, &self.map, self.hz, p.as_slice(), self.max_evals)?;
        Ok(DVector::from_column_slice(&e.last_res[..self.obj.rows(e.total(self.hz))]))
    }
}

impl<O: Objective> Jacobian for Nls<'_, O> {
    type Param = DVector<f64>;
    type Jacobian = DMatrix<f64>;

    fn jacobian(&self, p: &DVector<f64>) -> Result<DMatrix<f64>, ArgminError> {
        self.eng.borrow_mut().jacobian(self.obj, &self.map, self.hz, p.as_slice(), self.h)
    }
}

/// Resamples a plan's parameter pairs at steps `i + d` for a shift `d` that may be fractional or negative
/// (a replan less than a step after the last, or a plan that starts earlier because fewer of its steps are
/// committed), interpolating linearly between pairs and holding the first and last pair beyond the ends.
/// In place, no allocation. A whole `d` drops the first `d` pairs and pads with the last one.
pub fn resample_params(params: &mut [f64], d: f64) {
    let n = params.len() / 2;
    if n == 0 || d == 0.0 || !d.is_finite() {
        return;
    }
    let at = |params: &[f64], i: usize, c: usize| -> f64 {
        let f = (i as f64 + d).clamp(0.0, (n - 1) as f64);
        let j = (f.floor() as usize).min(n - 1);
        let t = f - j as f64;
        let a = params[2 * j + c];
        if t == 0.0 || j + 1 >= n {
            a
        } else {
            a + t * (params[2 * (j + 1) + c] - a)
        }
    };
    // A positive shift reads at or after the step it writes (ascending is safe in place), a negative one
    // at or before it (descending).
    for k in 0..n {
        let i = if d > 0.0 { k } else { n - 1 - k };
        let (p, q) = (at(params, i, 0), at(params, i, 1));
        (params[2 * i], params[2 * i + 1]) = (p, q);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_learn::model::KinematicBicycle;
    use fkd_learn::onnx_export::random_mlp;
    use fkd_learn::onnx_model::MlpFkd;
    use proptest::prelude::*;

    /// Every predicted state component and the parameters: a Jacobian of everything the model outputs.
    struct AllStates;
    impl Objective for AllStates {
        fn rows(&self, n: usize) -> usize {
            8 * n
        }
        fn residuals(&self, params: &[f64], _c: &[Control], states: &[State], out: &mut [f64]) {
            for (i, s) in states.iter().enumerate() {
                out[8 * i..8 * i + 6].copy_from_slice(&s.to_array());
                out[8 * i + 6] = params[2 * i];
                out[8 * i + 7] = params[2 * i + 1];
            }
        }
    }

    const MAP: Mapping = Mapping { v_min: -1.0, v_max: 6.0, kappa_max: 1.68 };

    /// The batched forward-difference Jacobian, the same forward differences from single rollouts, and
    /// central differences from single rollouts.
    fn both(
        model: Box<dyn ForwardModel + Send>,
        s0: State,
        params: &[f64],
        h_fd: f64,
        h_cd: f64,
    ) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
        let n = params.len() / 2;
        let hz = Horizon::per_step(n);
        let mut e = Engine::new(model, 8);
        e.history = [[s0; HISTORY]];
        let j_fd = e.jacobian(&AllStates, &MAP, hz, params, h_fd).unwrap();
        let rows = AllStates.rows(n);
        let mut single = |pp: &[f64]| -> Vec<f64> {
            e.begin();
            e.evaluate(&AllStates, &MAP, hz, pp, 10).unwrap();
            e.last_res[..rows].to_vec()
        };
        let base = single(params);
        let mut j_single = DMatrix::zeros(rows, 2 * n);
        let mut j_cd = DMatrix::zeros(rows, 2 * n);
        let mut pp = params.to_vec();
        for j in 0..2 * n {
            pp.copy_from_slice(params);
            pp[j] += h_fd;
            let r = single(&pp);
            pp.copy_from_slice(params);
            pp[j] += h_cd;
            let rp = single(&pp);
            pp[j] -= 2.0 * h_cd;
            let rm = single(&pp);
            for i in 0..rows {
                j_single[(i, j)] = (r[i] - base[i]) / h_fd;
                j_cd[(i, j)] = (rp[i] - rm[i]) / (2.0 * h_cd);
            }
        }
        (j_fd, j_single, j_cd)
    }

    /// Largest column error relative to the column's size (plus a floor for columns that are ~0).
    fn worst_column_error(a: &DMatrix<f64>, b: &DMatrix<f64>, floor: f64) -> f64 {
        (0..a.ncols())
            .map(|j| {
                let (ca, cb) = (a.column(j), b.column(j));
                (ca - cb).amax() / (cb.amax() + floor)
            })
            .fold(0.0, f64::max)
    }

    fn state_strategy() -> impl Strategy<Value = State> {
        (-5.0..5.0f64, -5.0..5.0f64, -4.0..4.0f64, 0.0..4.0f64, -0.3..0.3f64, -1.5..1.5f64)
            .prop_map(|(x, y, theta, vx, vy, omega)| State { x, y, theta, vx, vy, omega })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        #[test]
        fn batched_jacobian_matches_central_differences_on_the_bicycle(
            s0 in state_strategy(),
            params in proptest::collection::vec(-2.0..2.0f64, 40),
        ) {
            let m = Box::new(KinematicBicycle::new(0.05, 0.324, 0.499));
            let (fd, single, cd) = both(m, s0, &params, 1e-6, 1e-5);
            // The batch is the single rollouts, candidate by candidate.
            prop_assert!((&fd - &single).amax() <= 1e-9 * (1.0 + single.amax()));
            // f64 model, smooth in the parameters: forward differences agree to O(h) — a column out of
            // place, or a candidate rolled from the wrong controls, is off by O(1).
            let err = worst_column_error(&fd, &cd, 1e-3);
            prop_assert!(err < 1e-3, "relative column error {err}");
            // The perturbation of step j's controls cannot move the states before step j (causality).
            for j in 0..40 {
                for i in 0..(j / 2) {
                    for c in 0..6 {
                        prop_assert!(fd[(8 * i + c, j)] == 0.0, "state {i} depends on the controls of step {}", j / 2);
                    }
                }
            }
        }

        #[test]
        fn batched_jacobian_matches_central_differences_on_a_random_mlp(
            s0 in state_strategy(),
            params in proptest::collection::vec(-1.5..1.5f64, 30),
            seed in 0u64..1000,
        ) {
            let w = random_mlp(&[80, 64, 64, 60], seed);
            let m = Box::new(MlpFkd::new(w, 0.05).unwrap());
            // 15 steps: two chained model calls. The MLP runs in f32 and is piecewise linear (ReLU): with the
            // solver's step (1e-3) forward and central differences agree to a few percent, except in the
            // columns where a unit switches inside the step. A column out of place or a candidate rolled
            // from the wrong controls is off by O(1) everywhere. (Measured over 30 random MLPs: the relative
            // Frobenius error has median 0.13 %, 90th percentile 0.16 %, max 5.5 %; single columns can be
            // far off where a unit switches. A CI run drew a case at 15.7 %, so the bound is 30 %: still far
            // below the O(1) of a misplaced column.)
            let (fd, single, cd) = both(m, s0, &params, 1e-3, 1e-3);
            // The batch is the single rollouts, candidate by candidate (the MLP evaluates row by row).
            prop_assert!((&fd - &single).amax() <= 1e-9 * (1.0 + single.amax()));
            let rel = (&fd - &cd).norm() / (cd.norm() + 1e-9);
            prop_assert!(rel < 0.3, "relative Frobenius error {rel}");
        }
    }

    #[test]
    fn cholesky_solves_a_positive_definite_system_and_refuses_an_indefinite_one() {
        // A = BᵀB + I for a fixed B: positive definite; x known, b = A x.
        let m = 7;
        let bm = DMatrix::from_fn(9, m, |i, j| ((i * 7 + j * 3) % 11) as f64 / 5.0 - 1.0);
        let a = bm.transpose() * &bm + DMatrix::identity(m, m);
        let x = DVector::from_fn(m, |i, _| i as f64 - 3.0);
        let b = &a * &x;
        let (mut aa, mut bb) = (a.as_slice().to_vec(), b.as_slice().to_vec());
        assert!(cholesky_solve(&mut aa, m, &mut bb));
        for i in 0..m {
            assert!((bb[i] - x[i]).abs() < 1e-9, "x[{i}] = {} expected {}", bb[i], x[i]);
        }
        let mut ind = vec![1.0, 2.0, 2.0, 1.0]; // eigenvalues 3 and -1
        assert!(!cholesky_solve(&mut ind, 2, &mut [1.0, 1.0]));
    }

    /// The positions of a rollout against those of a known control sequence, plus a small regularization.
    struct Track {
        target: Vec<State>,
    }
    impl Objective for Track {
        fn rows(&self, n: usize) -> usize {
            4 * n
        }
        fn residuals(&self, params: &[f64], _c: &[Control], states: &[State], out: &mut [f64]) {
            for (i, (s, t)) in states.iter().zip(&self.target).enumerate() {
                out[4 * i] = s.x - t.x;
                out[4 * i + 1] = s.y - t.y;
                out[4 * i + 2] = 1e-3 * params[2 * i];
                out[4 * i + 3] = 1e-3 * params[2 * i + 1];
            }
        }
    }

    #[test]
    fn the_engines_gauss_newton_reaches_argmins_minimum() {
        let cfg = crate::OptimizerConfig::defaults().solver;
        let n = 20;
        let model = || Box::new(KinematicBicycle::new(0.05, 0.324, 0.499));
        let s0 = State { vx: 1.5, ..State::default() };
        // The target: a rollout of a curving, accelerating control sequence.
        let truth: Vec<f64> = (0..n).flat_map(|i| [0.3 + 0.02 * i as f64, 0.6 - 0.05 * i as f64]).collect();
        let mut e = Engine::new(model(), 4);
        e.history = [[s0; HISTORY]];
        e.begin();
        e.evaluate(&AllStates, &MAP, Horizon::per_step(n), &truth, 10).unwrap();
        let target = e.best_states[..n].to_vec();
        let obj = Track { target };
        let p0 = vec![0.0; 2 * n];
        let run = |method| {
            let mut e = Engine::new(model(), 4);
            e.history = [[s0; HISTORY]];
            let c = SolverConfig { method, max_iterations: 20, ..cfg };
            let s = e.solve(&obj, MAP, Horizon::per_step(n), &p0, &c).unwrap();
            (s, e.best_params[..2 * n].to_vec())
        };
        let (own, own_p) = run(SolverMethod::GaussNewton);
        let (arg, _) = run(SolverMethod::Argmin);
        let start: f64 = {
            let mut e = Engine::new(model(), 4);
            e.history = [[s0; HISTORY]];
            e.begin();
            e.evaluate(&obj, &MAP, Horizon::per_step(n), &p0, 10).unwrap();
            e.best_cost
        };
        // Both bring the cost down by orders of magnitude, to the same minimum (within 1 %).
        assert!(
            own.cost < 1e-3 * start && arg.cost < 1e-3 * start,
            "start {start} own {} argmin {}",
            own.cost,
            arg.cost
        );
        assert!(own.cost <= 1.01 * arg.cost + 1e-9, "own {} argmin {}", own.cost, arg.cost);
        // The controls found are those of the target (up to the regularization's pull).
        for (i, (a, b)) in own_p.iter().zip(&truth).enumerate() {
            assert!((a - b).abs() < 0.05, "parameter {i}: {a} expected {b}");
        }
        // At most three model calls an iteration: the Jacobian and one or two line-search batches.
        assert!(own.evaluations <= 3 * own.iterations, "{own:?}");
        assert_eq!(own.status, PlanStatus::Ok);
    }

    #[test]
    fn mapping_round_trips_and_respects_the_limits() {
        for &(p, q) in &[(0.0, 0.0), (1.3, -0.7), (-2.5, 2.9), (-0.2, 0.1)] {
            let c = MAP.control(p, q);
            assert!(c.v > MAP.v_min && c.v < MAP.v_max && c.omega.abs() < c.v.abs() * MAP.kappa_max + 1e-12);
            let (p2, q2) = MAP.params(c, 10.0);
            assert!((p - p2).abs() < 1e-9 && (q - q2).abs() < 1e-9, "{p} {q} -> {p2} {q2}");
        }
        let (p, q) = MAP.params(Control { v: 100.0, omega: -100.0 }, 3.0);
        assert!(p == 3.0 && q == -3.0);
    }

    #[test]
    fn knots_interpolate_and_per_step_is_the_identity() {
        let hz = Horizon::with_max_knots(100, 20);
        assert_eq!((hz.knots, hz.params()), (20, 40));
        let kp: Vec<f64> = (0..40).map(|i| if i % 2 == 0 { i as f64 } else { -(i as f64) }).collect();
        let mut out = vec![0.0; 200];
        hz.expand(&kp, &mut out);
        // The first and last steps are the first and last knots; in between, linear.
        assert_eq!((out[0], out[1]), (0.0, -1.0));
        assert!((out[198] - 38.0).abs() < 1e-12 && (out[199] + 39.0).abs() < 1e-12);
        for i in 1..100 {
            let f = i as f64 * 19.0 / 99.0;
            assert!((out[2 * i] - 2.0 * f).abs() < 1e-9, "step {i}");
        }
        let hz = Horizon::with_max_knots(12, 20);
        assert_eq!(hz, Horizon::per_step(12));
        let kp: Vec<f64> = (0..24).map(f64::from).collect();
        let mut out = vec![0.0; 24];
        hz.expand(&kp, &mut out);
        assert_eq!(out, kp);
        let mut back = vec![0.0; 24];
        hz.sample(&out, &mut back);
        assert_eq!(back, kp);
    }

    #[test]
    fn sampling_at_the_knots_inverts_expanding_and_reads_between_steps() {
        // Knots on every other step of 19: expanded and sampled back, they are the knots again.
        let hz = Horizon::with_max_knots(19, 10);
        let kp: Vec<f64> = (0..20).map(|i| (i as f64 * 0.7).sin()).collect();
        let mut per_step = vec![0.0; 38];
        hz.expand(&kp, &mut per_step);
        let mut back = vec![0.0; 20];
        hz.sample(&per_step, &mut back);
        for (a, b) in kp.iter().zip(&back) {
            assert!((a - b).abs() < 1e-12, "{kp:?} -> {back:?}");
        }
        // 18 steps: a per-step ramp sampled at knot j reads the ramp at step j * 17 / 9 (between two steps).
        let hz = Horizon::with_max_knots(18, 10);
        let ramp: Vec<f64> = (0..18).flat_map(|i| [i as f64, -(i as f64)]).collect();
        hz.sample(&ramp, &mut back);
        for j in 0..10 {
            let f = j as f64 * 17.0 / 9.0;
            assert!((back[2 * j] - f).abs() < 1e-12 && (back[2 * j + 1] + f).abs() < 1e-12, "knot {j}");
        }
    }

    #[test]
    fn resampling_interpolates_fractional_shifts_and_matches_whole_ones() {
        let orig: Vec<f64> = (0..10).map(f64::from).collect(); // pairs (0,1) (2,3) (4,5) (6,7) (8,9)
        let mut p = orig.clone();
        resample_params(&mut p, 0.25);
        assert_eq!(p, [0.5, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.0, 9.0]);
        // A negative shift holds the first pair before the start.
        let mut p = orig.clone();
        resample_params(&mut p, -0.5);
        assert_eq!(p, [0.0, 1.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
    }

    #[test]
    fn shift_drops_the_past_and_pads_with_the_last_control() {
        let mut p: Vec<f64> = (0..10).map(f64::from).collect(); // 5 pairs (0,1) (2,3) ... (8,9)
        resample_params(&mut p, 2.0);
        assert_eq!(p, [4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 8.0, 9.0, 8.0, 9.0]);
        let mut p: Vec<f64> = (0..10).map(f64::from).collect();
        resample_params(&mut p, 0.0);
        assert_eq!(p, (0..10).map(f64::from).collect::<Vec<_>>());
        resample_params(&mut p, 7.0);
        assert_eq!(p, [8.0, 9.0, 8.0, 9.0, 8.0, 9.0, 8.0, 9.0, 8.0, 9.0]);
    }
}
