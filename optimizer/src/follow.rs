//! Path following (paper eq. 7): [`PathFollower`].
//!
//! Each plan: the newest state ξ is localized on the path with the progress-aware [`Localizer`] (its search
//! window around the last progress keeps the car on its branch where a figure 8 crosses itself); the
//! reference x*₁…x*ₙ is taken along the path from ξ's progress at the desired speed (the path's own speed
//! column when it has one), `n = horizon_s / τ` (1 s → 20 steps); and
//!
//! ```text
//! min_u Σᵢ w_pos² ‖(x*ᵢ, y*ᵢ) − (x̂ᵢ, ŷᵢ)‖² + w_head² (θ*ᵢ − θ̂ᵢ)² + w_speed² (v*ᵢ − v̂xᵢ)²
//!         + w_dv² (vᵢ − vᵢ₋₁)² + w_dω² (ωᵢ − ωᵢ₋₁)² + w_dκ² ((κᵢ − κᵢ₋₁) − (κ*ᵢ − κ*ᵢ₋₁))²
//!         + w_ddκ² (κᵢ − 2κᵢ₋₁ + κᵢ₋₂)² + w_reg² ‖(pᵢ, qᵢ)‖²
//! ```
//!
//! over the reparametrized controls (see [`crate::nls`]; `v ∈ (v_min, v_max)`, `|ω| < |v| tan δ_max / L`).
//! The position term is the paper's; the heading term makes the car arrive along the path (not only on it);
//! the small speed term lets a model that predicts the speed lag (FKD, the oracle) ask for it early; the
//! smoothness terms (with `v₀, ω₀` = ξ's measured `vx, ω`) damp bang-bang plans the servo and the ESC
//! cannot follow. The curvature term (κ = ω / max(|v|, 0.3), the steering the servo sees) penalizes the plan's
//! curvature changes *beyond the path's own* (κ*₀ is the path's curvature at ξ's progress): on an arc it damps
//! steering chatter; where the path's curvature jumps (a figure 8's straight into its circle) the plan may jump
//! with it, so the term does not pull the car off a path that demands the change. Reference headings are unwrapped along the path from ξ's continuous heading, so they never
//! jump by 2π.
//!
//! **Contouring** (`objective = "contouring"`): eq. 7 makes the requested speed a promise; where the
//! reference runs away faster than the car can corner, the cheapest plan cuts the corner or slides. With
//! contouring, each predicted state is projected on the path ([`Path::project_near`], from the previous
//! state's projection, so it keeps to its branch) and the x, y, heading and speed rows become
//!
//! ```text
//! w_contour² eᵢ² + w_lag_time² ((s*ᵢ − sᵢ) / v*ᵢ)² + w_head² (θ_path(sᵢ) − θ̂ᵢ)² + w_over² max(0, v̂xᵢ − v*ᵢ)²
//! ```
//!
//! (eᵢ the lateral offset, sᵢ the projection's progress, s*ᵢ the time-indexed reference's, v*ᵢ the requested
//! speed there, so the second row is the time the plan is behind the requested speed's schedule): the path is
//! the primary cost, time behind the schedule a light pull forward (the same at every speed), speed above the
//! requested one a cost.
//! A plan slows for a corner when its model predicts that holding the line at speed costs more lateral
//! error than the progress it gives up; nothing but the model's predictions says where the limit is. The
//! curvature term then uses the path's curvature at each projection.
//!
//! **Warm start**: the previous plan's parameters shifted by the elapsed steps
//! `k = round((t_origin − t_prev) / τ)`, padded with its last control. **Cold start** (first plan, after
//! [`Planner::reset`], or `k ≥ n`): the reference speed and `ω = v κ(s)` of the path's curvature.

use fkd_common::geometry::wrap_angle;
use fkd_common::geometry::{Localizer, Located, Path};
use fkd_common::{Control, State, MAX_STEPS};

use crate::config::{FollowConfig, FollowObjectiveKind, LimitsConfig, OptimizerConfig, SolverConfig};
use crate::correction::{Gains, Hindcast};
use crate::nls::{resample_params, Engine, Horizon, Mapping, Objective, Solved};
use crate::reference::path_speed_at;
use crate::{check_history, ForwardModel, Plan, PlanError, Planner, HISTORY};

/// Curvature of a control or state is ω / max(|v|, this) [m/s] (the executor's `min_speed_for_steer_mps`).
const KAPPA_MIN_SPEED: f64 = 0.3;

/// Residual rows per step of the following objective.
const ROWS: usize = 10;

/// Contouring: a predicted state is projected on the path by Newton steps of at most this [m] from the last
/// state's projection (6 m/s is 0.3 m a step at τ = 0.05 s).
const CONTOUR_MAX_STEP_M: f64 = 0.5;

/// Contouring: the progress short of the reference is charged as time at the requested speed, at least this
/// [m/s] (an open path's end asks for 0).
const LAG_MIN_SPEED: f64 = 0.5;

/// One reference state: where the car should be after step `i`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RefPoint {
    pub x: f64,
    pub y: f64,
    /// Continuous (unwrapped consistently with the car's heading).
    pub theta: f64,
    pub v: f64,
    /// The requested speed here before the start's ramp (the path's speed column or the requested speed; 0 at
    /// an open path's end): contouring charges the progress short of the reference as time at this speed.
    pub v_schedule: f64,
    /// Progress along the path in metres (laps included) and the path's curvature there.
    pub progress: f64,
    pub kappa: f64,
}

/// How the reference's speed starts: from the car's forward speed `v_car`, speeding up at `accel` [m/s²]
/// towards the requested speed (never above it; a faster car gets the requested speed at once).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedRamp {
    pub v_car: f64,
    pub accel: f64,
}

impl SpeedRamp {
    /// No ramp: the requested speed from the first step (the paper's reference).
    pub const NONE: SpeedRamp = SpeedRamp { v_car: f64::INFINITY, accel: 0.0 };

    /// The speed allowed in step `i` (0-based) of `tau` seconds.
    fn cap(&self, i: usize, tau: f64) -> f64 {
        self.v_car.max(0.0) + self.accel * tau * (i + 1) as f64
    }
}

/// The reference x*₁…x*ₙ from progress `progress` (the car's, heading `theta_car`) at `speed` (or the
/// path's speed column), one point per τ, its speed ramped up from the car's by `ramp`. On an open path the
/// reference stops at the end (speed 0).
pub fn build_reference(
    path: &Path,
    progress: f64,
    theta_car: f64,
    speed: f64,
    ramp: SpeedRamp,
    tau: f64,
    out: &mut [RefPoint],
) {
    let end = path.s[path.len() - 1];
    let mut s = progress;
    let (_, _, mut h_prev, _) = path.at(s);
    let mut theta = theta_car + wrap_angle(h_prev - theta_car);
    for (i, r) in out.iter_mut().enumerate() {
        let mut v_schedule = path_speed_at(path, s).unwrap_or(speed);
        if !path.closed && s >= end {
            v_schedule = 0.0;
        }
        let v = v_schedule.min(ramp.cap(i, tau));
        s += v * tau;
        if !path.closed {
            s = s.min(end);
        }
        let (x, y, h, kappa) = path.at(s);
        theta += wrap_angle(h - h_prev);
        h_prev = h;
        *r = RefPoint { x, y, theta, v, v_schedule, progress: s, kappa };
    }
}

struct FollowObjective<'a> {
    reference: &'a [RefPoint],
    /// The path and ξ's progress on it (contouring projects each predicted state from there).
    path: &'a Path,
    progress0: f64,
    v0: f64,
    w0: f64,
    /// The path's curvature at ξ's progress (the reference's κ*₀).
    kappa0_ref: f64,
    /// The curvature one τ before ξ (from the history): the second difference's κ₋₂.
    kappa_before: f64,
    cfg: &'a FollowConfig,
}

impl Objective for FollowObjective<'_> {
    fn rows(&self, n: usize) -> usize {
        ROWS * n
    }

    /// Over every step of the rollout; the first `controls.len() - params.len() / 2` are committed (their
    /// state errors count, their controls are fixed, so their rows only move with the rollout).
    fn residuals(&self, params: &[f64], controls: &[Control], states: &[State], out: &mut [f64]) {
        let c = self.cfg;
        let k = controls.len() - params.len() / 2;
        let (mut vp, mut wp) = (self.v0, self.w0);
        let mut kp = self.w0 / self.v0.abs().max(KAPPA_MIN_SPEED);
        let mut kp_ref = self.kappa0_ref;
        let mut kpp = self.kappa_before;
        let (mut s_prev, mut prev_xy, mut prev_heading) = (self.progress0, None::<(f64, f64)>, 0.0);
        for (i, ((s, r), u)) in states.iter().zip(self.reference).zip(controls).enumerate() {
            let o = &mut out[ROWS * i..ROWS * (i + 1)];
            let kappa_ref = match c.objective {
                FollowObjectiveKind::Eq7 => {
                    o[0] = c.w_position * (r.x - s.x);
                    o[1] = c.w_position * (r.y - s.y);
                    o[2] = c.w_heading * (r.theta - s.theta);
                    o[3] = c.w_speed * (r.v - s.vx);
                    r.kappa
                }
                FollowObjectiveKind::Contouring => {
                    // The guess: the last projection moved by this step's displacement along its tangent.
                    let guess = match prev_xy {
                        Some((px, py)) => {
                            let (sn, cs) = f64::sin_cos(prev_heading);
                            s_prev + (s.x - px) * cs + (s.y - py) * sn
                        }
                        None => s_prev,
                    };
                    let q = self.path.project_near(guess, s.x, s.y, CONTOUR_MAX_STEP_M);
                    (s_prev, prev_xy, prev_heading) = (q.progress, Some((s.x, s.y)), q.heading);
                    o[0] = c.w_contour * q.lateral;
                    o[1] = c.w_lag_time * (r.progress - q.progress) / r.v_schedule.max(LAG_MIN_SPEED);
                    o[2] = c.w_heading * wrap_angle(q.heading - s.theta);
                    o[3] = c.w_overspeed * (s.vx - r.v).max(0.0);
                    q.kappa
                }
            };
            o[4] = c.w_dv * (u.v - vp);
            o[5] = c.w_domega * (u.omega - wp);
            let (p, q) = if i >= k { (params[2 * (i - k)], params[2 * (i - k) + 1]) } else { (0.0, 0.0) };
            o[6] = c.w_reg * p;
            o[7] = c.w_reg * q;
            let kappa = u.omega / u.v.abs().max(KAPPA_MIN_SPEED);
            o[8] = c.w_dkappa * ((kappa - kp) - (kappa_ref - kp_ref));
            o[9] = c.w_ddkappa * (kappa - 2.0 * kp + kpp);
            kpp = kp;
            kp = kappa;
            kp_ref = kappa_ref;
            vp = u.v;
            wp = u.omega;
        }
    }
}

/// Fills the parameter pairs after the first `kept` with the last kept pair (the steps a plan with fewer free
/// steps did not optimize, for the next warm start).
fn pad_params(params: &mut [f64], kept: usize) {
    if kept == 0 {
        return;
    }
    let (p, q) = (params[2 * kept - 2], params[2 * kept - 1]);
    for pq in params[2 * kept..].chunks_exact_mut(2) {
        (pq[0], pq[1]) = (p, q);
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
    /// The warm or cold start sampled at the knots (`[optimizer.follow] max_knots`).
    knot_params: Vec<f64>,
    /// Start time of the previous plan's first free (optimized) step: the warm start's reference.
    prev_t_ns: Option<u64>,
    /// Steps of the last plan that were committed (not optimized), and its free (optimized) steps.
    committed_steps: usize,
    free_steps: usize,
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
        let mut f = Self::with_parts(model, path, speed_mps, cfg.follow, cfg.solver, cfg.limits)?;
        f.engine.set_correction(cfg.correction);
        Ok(f)
    }

    pub fn with_parts(
        model: Box<dyn ForwardModel + Send>,
        path: Path,
        speed_mps: f64,
        cfg: FollowConfig,
        solver: SolverConfig,
        limits: LimitsConfig,
    ) -> Result<Self, PlanError> {
        if !(speed_mps.is_finite() && speed_mps > cfg.v_min_mps && speed_mps <= limits.v_max_mps) {
            return Err(PlanError::Config(format!(
                "desired speed {speed_mps} m/s: expected optimizer.follow.v_min_mps ({}) < speed <= \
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
            reference: vec![RefPoint::default(); MAX_STEPS],
            params: vec![0.0; 2 * n],
            knot_params: vec![0.0; 2 * n],
            prev_t_ns: None,
            committed_steps: 0,
            free_steps: n,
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

    /// Steps in the horizon, counted from the origin state (committed steps included; see [`Self::free_steps`]).
    pub fn horizon_steps(&self) -> usize {
        self.n
    }

    /// The free (optimized) steps of a plan after `committed` committed ones: the horizon's remainder, at
    /// least half the horizon. So a plan's rollout stays `n` steps long (a whole number of the FKD's 10-step
    /// calls for a 1 s horizon) unless more than half of it is committed.
    pub fn free_steps(&self, committed: usize) -> usize {
        self.n.saturating_sub(committed).max(self.n.div_ceil(2))
    }

    /// The reference of the last plan (one point per step, committed steps first).
    pub fn reference(&self) -> &[RefPoint] {
        &self.reference[..self.committed_steps + self.free_steps]
    }

    /// Steps of the last plan that were committed (fixed to [`Planner::commit`]'s controls).
    pub fn committed_steps(&self) -> usize {
        self.committed_steps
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

    /// The warm start for a plan whose first free step starts at `t_origin_ns`: true if the previous plan was
    /// shifted into `params`.
    fn warm_start(&mut self, t_origin_ns: u64) -> bool {
        let Some(prev) = self.prev_t_ns else { return false };
        // The shift in steps, fractional: a replan can come less than a step after the last (a new state
        // estimate every 5 ms), and its first free step can start up to a step earlier (one fewer committed).
        let d = (t_origin_ns as f64 - prev as f64) / (self.tau_s * 1e9);
        if !(-1.0..self.n as f64).contains(&d) {
            return false;
        }
        resample_params(&mut self.params, d);
        let clip = self.solver.param_clip;
        for p in self.params.iter_mut() {
            *p = p.clamp(-clip, clip);
        }
        true
    }

    fn cold_start(&mut self) {
        let (k, free) = (self.committed_steps, self.free_steps);
        for (i, r) in self.reference[k..k + free].iter().enumerate() {
            let v = r.v.max(self.cfg.v_min_mps + 0.1 * (self.map.v_max - self.cfg.v_min_mps));
            let (p, q) = self.map.params(Control { v, omega: v * r.kappa }, self.solver.param_clip);
            self.params[2 * i] = p;
            self.params[2 * i + 1] = q;
        }
        pad_params(&mut self.params, free);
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
        let k = self.engine.committed().len().min(MAX_STEPS - self.n.div_ceil(2));
        let free = self.free_steps(k);
        (self.committed_steps, self.free_steps) = (k, free);
        let total = k + free;
        let ramp = SpeedRamp { v_car: xi.vx, accel: self.cfg.reference_accel_mps2 };
        build_reference(
            &self.path,
            loc.progress,
            xi.theta,
            self.speed_mps,
            ramp,
            self.tau_s,
            &mut self.reference[..total],
        );
        let t_free_ns = t_origin_ns + (k as f64 * self.tau_s * 1e9).round() as u64;
        let warm = self.warm_start(t_free_ns);
        if !warm {
            self.cold_start();
        }
        self.engine.set_history(history);
        let kappa0_ref = self.path.at(loc.progress).3;
        let before = history[HISTORY - 2];
        let obj = FollowObjective {
            reference: &self.reference[..total],
            path: &self.path,
            progress0: loc.progress,
            v0: xi.vx,
            w0: xi.omega,
            kappa0_ref,
            kappa_before: before.omega / before.vx.abs().max(KAPPA_MIN_SPEED),
            cfg: &self.cfg,
        };
        let solver = if warm { self.solver.warm() } else { self.solver };
        let hz = Horizon::with_max_knots(free, self.cfg.max_knots);
        hz.sample(&self.params[..2 * free], &mut self.knot_params[..hz.params()]);
        let r = self.engine.solve(&obj, self.map, hz, &self.knot_params[..hz.params()], &solver);
        self.engine.set_committed(&[]);
        let solved = match r {
            Ok(s) => s,
            Err(e) => {
                self.prev_t_ns = None;
                return Err(e);
            }
        };
        let (e, n) = (&self.engine, total);
        if !(e.best_controls[..n].iter().all(Control::is_finite) && e.best_states[..n].iter().all(State::is_finite)) {
            self.prev_t_ns = None;
            return Err(PlanError::NonFinitePlan("the best plan has a non-finite control or state".into()));
        }
        hz.expand(&e.best_params[..hz.params()], &mut self.params[..2 * free]);
        pad_params(&mut self.params, free);
        self.prev_t_ns = Some(t_free_ns);
        self.last = Some(solved);
        out.controls.extend_from_slice(&e.best_controls[..n]);
        out.predicted.extend_from_slice(&e.best_states[..n]);
        out.cost = solved.cost;
        out.iterations = solved.iterations;
        out.status = solved.status;
        Ok(())
    }

    fn commit(&mut self, past: Option<&[Control; HISTORY]>, committed: &[Control]) {
        self.engine.set_past(past);
        self.engine.set_committed(committed);
    }

    fn correction(&self) -> Option<(Gains, u64)> {
        let c = self.engine.correction();
        c.enabled().then(|| (c.gains(), c.hindcasts()))
    }

    fn observe(&mut self, hindcast: &Hindcast) {
        // A model error here surfaces in the next plan, which calls the same model.
        let _ = self.engine.observe(hindcast);
    }

    fn reset(&mut self) {
        self.localizer = Localizer::new(self.cfg.localizer_back_m, self.cfg.localizer_ahead_m);
        self.engine.reset_correction();
        self.engine.set_committed(&[]);
        self.engine.set_past(None);
        self.prev_t_ns = None;
        self.located = None;
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_learn::features::implied_past_controls;
    use fkd_learn::model::KinematicBicycle;
    use proptest::prelude::*;

    const TAU_NS: u64 = 50_000_000;

    fn figure8() -> Path {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../paths/figure8.csv");
        Path::from_csv(&p, 0.05).unwrap()
    }

    fn follower(path: Path, speed: f64) -> PathFollower {
        let cfg = OptimizerConfig::defaults();
        let m = KinematicBicycle::new(0.05, cfg.limits.wheelbase_m, cfg.limits.max_steer_rad);
        PathFollower::new(Box::new(m), path, speed, &cfg).unwrap()
    }

    #[test]
    fn the_curvature_terms_charge_changes_beyond_the_paths_own_and_reversals() {
        // A reference whose curvature steps from 0 to 0.5 1/m at step 3: controls that step with it cost
        // nothing in the relative first-difference row; the same step one step early costs; a plan that
        // alternates its curvature (chatter) costs in the second-difference row, a steady ramp does not.
        // Eq. 7: the curvature term takes the reference's curvature (contouring takes the projection's).
        let mut cfg = OptimizerConfig::defaults().follow;
        (cfg.objective, cfg.w_dkappa, cfg.w_ddkappa) = (FollowObjectiveKind::Eq7, 1.0, 1.0);
        let v = 2.0;
        let kref = |i: usize| if i >= 3 { 0.5 } else { 0.0 };
        let reference: Vec<RefPoint> = (0..8).map(|i| RefPoint { v, kappa: kref(i), ..Default::default() }).collect();
        let path = figure8();
        let obj = FollowObjective {
            reference: &reference,
            path: &path,
            progress0: 0.0,
            v0: v,
            w0: 0.0,
            kappa0_ref: 0.0,
            kappa_before: 0.0,
            cfg: &cfg,
        };
        let rows = |kappas: &[f64]| {
            let controls: Vec<Control> = kappas.iter().map(|k| Control { v, omega: v * k }).collect();
            let states = vec![State::default(); controls.len()];
            let mut out = vec![0.0; ROWS * controls.len()];
            obj.residuals(&vec![0.0; 2 * controls.len()], &controls, &states, &mut out);
            let dk: f64 = (0..controls.len()).map(|i| out[ROWS * i + 8].powi(2)).sum();
            let ddk: f64 = (0..controls.len()).map(|i| out[ROWS * i + 9].powi(2)).sum();
            (dk, ddk)
        };
        let with_path: Vec<f64> = (0..8).map(kref).collect();
        assert!(rows(&with_path).0 < 1e-12, "{:?}", rows(&with_path));
        let early: Vec<f64> = (0..8).map(|i| kref(i + 1)).collect();
        assert!((rows(&early).0 - 2.0 * 0.25).abs() < 1e-9, "{:?}", rows(&early));
        let ramp: Vec<f64> = (0..8).map(|i| 0.05 * i as f64).collect();
        let chatter: Vec<f64> = (0..8).map(|i| if i % 2 == 0 { 0.05 } else { -0.05 }).collect();
        let (r, c) = (rows(&ramp).1, rows(&chatter).1);
        assert!(r < 0.05 * 0.05 + 1e-12, "a ramp costs only its start: {r}");
        assert!(c > 20.0 * r, "chatter {c} against a ramp {r}");
    }

    #[test]
    fn contouring_charges_the_distance_from_the_path_not_the_lag_behind_the_reference() {
        // On a circle of radius 3 m: a reference point 1 m ahead of a state that is on the path costs eq. 7
        // about 1 m of position error; contouring charges only w_lag_time times the 0.5 s that 1 m of progress
        // is at the requested 2 m/s. A state 0.3 m
        // outside the circle costs w_contour times 0.3 whatever its progress; speed counts only above the
        // requested one.
        let pts: Vec<(f64, f64)> = (0..600)
            .map(|k| {
                let a = 2.0 * std::f64::consts::PI * k as f64 / 600.0;
                (3.0 * a.cos(), 3.0 * a.sin())
            })
            .collect();
        let path = Path::from_points(&pts, true, 0.05);
        let mut cfg = OptimizerConfig::defaults().follow;
        (cfg.w_position, cfg.w_contour, cfg.w_lag_time, cfg.w_overspeed, cfg.w_heading) = (1.0, 2.0, 1.0, 1.0, 0.0);
        let v = 2.0;
        // One step: ξ at progress 1.0, the reference at 2.0.
        let (rx, ry, rh, rk) = path.at(2.0);
        let reference = [RefPoint { x: rx, y: ry, theta: rh, v, v_schedule: v, progress: 2.0, kappa: rk }];
        let mut rows = |objective, s_at: f64, radius: f64, vx: f64| {
            cfg.objective = objective;
            let obj = FollowObjective {
                reference: &reference,
                path: &path,
                progress0: 1.0,
                v0: v,
                w0: 0.0,
                kappa0_ref: rk,
                kappa_before: rk,
                cfg: &cfg,
            };
            let a = s_at / 3.0;
            let st = State {
                x: radius * a.cos(),
                y: radius * a.sin(),
                theta: a + std::f64::consts::FRAC_PI_2,
                vx,
                vy: 0.0,
                omega: 0.0,
            };
            let mut out = [0.0; ROWS];
            obj.residuals(&[0.0, 0.0], &[Control { v, omega: v / 3.0 }], &[st], &mut out);
            out
        };
        let e = rows(FollowObjectiveKind::Eq7, 1.0, 3.0, v);
        assert!((e[0].hypot(e[1]) - 1.0).abs() < 0.03, "eq. 7 charges the 1 m lag as position error: {e:?}");
        let c = rows(FollowObjectiveKind::Contouring, 1.0, 3.0, v);
        assert!(c[0].abs() < 1e-3 && (c[1] - 0.5).abs() < 1e-3 && c[3] == 0.0, "{c:?}");
        let off = rows(FollowObjectiveKind::Contouring, 2.0, 3.3, v);
        assert!((off[0] + 2.0 * 0.3).abs() < 2e-3 && off[1].abs() < 1e-3, "outside the circle is right of it: {off:?}");
        assert!((rows(FollowObjectiveKind::Contouring, 2.0, 3.0, v + 1.0)[3] - 1.0).abs() < 1e-12);
        assert_eq!(rows(FollowObjectiveKind::Contouring, 2.0, 3.0, v - 1.0)[3], 0.0);
    }

    /// The car exactly on the path at progress `s`, moving along it at `v`.
    fn on_path(path: &Path, s: f64, v: f64, theta_offset: f64) -> [State; HISTORY] {
        let mut h = [State::default(); HISTORY];
        for (k, st) in h.iter_mut().enumerate() {
            let sk = s - (HISTORY - 1 - k) as f64 * v * 0.05;
            let (x, y, th, kappa) = path.at(sk);
            *st = State { x, y, theta: th + theta_offset, vx: v, vy: 0.0, omega: v * kappa };
        }
        h
    }

    #[test]
    fn the_reference_keeps_to_its_branch_through_the_crossing() {
        let path = figure8();
        let mut f = follower(path.clone(), 2.0);
        let mut plan = Plan::new();
        let (mut last_progress, mut t) = (f64::NEG_INFINITY, 1_000_000_000u64);
        let mut s = 0.0;
        let mut crossings = 0;
        // Two laps, 0.1 m (one τ at 2 m/s) per plan; the car's heading counts whole turns as the estimator's does.
        while s < 2.0 * path.length {
            let hist = on_path(&path, s, 2.0, 0.0);
            f.plan(&hist, t, &mut plan).unwrap();
            let loc = f.located().unwrap();
            assert!(loc.progress > last_progress && (loc.progress - s).abs() < 0.05, "s {s}: located {loc:?}");
            last_progress = loc.progress;
            let theta = hist[HISTORY - 1].theta;
            let r = f.reference();
            assert!((r[0].theta - theta).abs() < 0.1, "s {s}: reference heading {} vs car {theta}", r[0].theta);
            for (i, p) in r.iter().enumerate() {
                let expect = loc.progress + 2.0 * 0.05 * (i + 1) as f64;
                assert!((p.progress - expect).abs() < 1e-9, "s {s}: point {i} at progress {}", p.progress);
                let (x, y, _, _) = path.at(expect);
                assert!((p.x - x).abs() < 1e-9 && (p.y - y).abs() < 1e-9);
                if i > 0 {
                    assert!((p.theta - r[i - 1].theta).abs() < 0.1, "heading jump at s {s}, point {i}");
                }
            }
            if (hist[HISTORY - 1].x.hypot(hist[HISTORY - 1].y)) < 0.05 {
                crossings += 1;
            }
            s += 0.1;
            t += TAU_NS * 2;
        }
        assert!(crossings >= 4, "{crossings} plans at the crossing");
    }

    #[test]
    fn the_speed_column_sets_the_reference_speed() {
        let text = "# closed\nx,y,v\n0,0,1\n4,0,3\n4,4,3\n0,4,1\n";
        let path = Path::parse(text, "sq", 0.05).unwrap();
        let mut r = [RefPoint::default(); 3];
        build_reference(&path, 2.0, 0.0, 9.0, SpeedRamp::NONE, 0.05, &mut r);
        assert!((r[0].v - 2.0).abs() < 1e-6, "{:?}", r[0]);
        assert!((r[0].progress - (2.0 + 2.0 * 0.05)).abs() < 1e-6);
        // An open path: the reference stops at the end.
        let path = Path::parse("x,y\n0,0\n1,0\n2,0\n", "line", 0.05).unwrap();
        let mut r = [RefPoint::default(); 20];
        build_reference(&path, 1.9, 0.0, 1.0, SpeedRamp::NONE, 0.05, &mut r);
        assert!((r[19].x - 2.0).abs() < 1e-9 && r[19].v == 0.0);
    }

    #[test]
    fn the_reference_speeds_up_from_the_cars_speed_and_never_beyond_the_requested_one() {
        let path = Path::parse("x,y\n0,0\n50,0\n100,0\n", "line", 0.05).unwrap();
        let mut r = [RefPoint::default(); 20];
        // From rest at 4 m/s²: 0.2, 0.4, ..., 2.4 m/s, then the requested 2.5 m/s from the 13th step on.
        build_reference(&path, 0.0, 0.0, 2.5, SpeedRamp { v_car: 0.0, accel: 4.0 }, 0.05, &mut r);
        assert!((r[0].v - 0.2).abs() < 1e-12 && (r[4].v - 1.0).abs() < 1e-12, "{:?}", &r[..5]);
        assert!(r[12..].iter().all(|p| p.v == 2.5) && r[11].v < 2.5, "{:?}", &r[11..]);
        let expect: f64 = (0..20).map(|i| (0.2 * (i + 1) as f64).min(2.5) * 0.05).sum();
        assert!((r[19].progress - expect).abs() < 1e-9);
        // A car already faster than requested gets the requested speed at once.
        build_reference(&path, 0.0, 0.0, 2.5, SpeedRamp { v_car: 3.0, accel: 4.0 }, 0.05, &mut r);
        assert!(r.iter().all(|p| p.v == 2.5));
    }

    #[test]
    fn the_warm_start_is_the_last_plan_shifted_by_the_elapsed_steps() {
        let path = figure8();
        let mut f = follower(path.clone(), 2.0);
        let mut plan = Plan::new();
        let t0 = 5_000_000_000u64;
        f.plan(&on_path(&path, 1.0, 2.0, 0.0), t0, &mut plan).unwrap();
        let solved = f.params().to_vec();
        // 3 steps later: the plan moved 3 pairs earlier, padded with its last pair.
        assert!(f.warm_start(t0 + 3 * TAU_NS));
        let n = f.horizon_steps();
        let w = f.params();
        assert_eq!(&w[..2 * (n - 3)], &solved[6..]);
        for i in n - 3..n {
            assert_eq!(&w[2 * i..2 * i + 2], &solved[2 * n - 2..]);
        }
        // A replan a tenth of a step later: each pair a tenth of the way to the next.
        f.prev_t_ns = Some(t0);
        f.params.copy_from_slice(&solved);
        assert!(f.warm_start(t0 + TAU_NS / 10));
        for i in 0..n - 1 {
            let expect = solved[2 * i] + 0.1 * (solved[2 * i + 2] - solved[2 * i]);
            assert!((f.params()[2 * i] - expect).abs() < 1e-9, "pair {i}");
        }
        // Too late (a whole horizon) or more than a step back in time: cold start.
        assert!(!f.warm_start(t0 + 3 * TAU_NS + n as u64 * TAU_NS));
        f.prev_t_ns = Some(t0);
        assert!(!f.warm_start(t0 - TAU_NS - 1));
        // A cold start asks for the reference speed and the path's curvature.
        f.cold_start();
        let c = f.map.control(f.params()[0], f.params()[1]);
        assert!((c.v - f.reference()[0].v).abs() < 1e-6 && (c.omega - c.v * f.reference()[0].kappa).abs() < 1e-6);
    }

    #[test]
    fn committed_controls_lead_the_plan_and_the_rollout_goes_through_them() {
        let path = figure8();
        let mut f = follower(path.clone(), 2.0);
        let mut plan = Plan::new();
        let hist = on_path(&path, 1.0, 2.0, 0.0);
        // Three committed steps that steer hard left: the model must roll out through them.
        let committed = [Control { v: 2.0, omega: 1.5 }; 3];
        f.commit(None, &committed);
        f.plan(&hist, 1_000_000_000, &mut plan).unwrap();
        // The horizon counts from the origin state: 3 committed steps and n − 3 free ones.
        let n = f.horizon_steps();
        assert_eq!((plan.controls.len(), plan.predicted.len(), f.committed_steps()), (n, n, 3));
        assert_eq!(f.free_steps(3), n - 3);
        assert_eq!(&plan.controls[..3], &committed);
        assert_eq!(f.reference().len(), n);
        let cfg = OptimizerConfig::defaults();
        let mut m = KinematicBicycle::new(0.05, cfg.limits.wheelbase_m, cfg.limits.max_steer_rad);
        let mut expect = [State::default(); 3];
        m.rollout(&[hist], &[implied_past_controls(&hist)], &committed, 3, &mut expect).unwrap();
        for (a, b) in plan.predicted[..3].iter().zip(&expect) {
            assert!((a.x - b.x).abs() < 1e-9 && (a.theta - b.theta).abs() < 1e-9, "{a:?} vs {b:?}");
        }
        // The next plan without a commit optimizes every step again (a commit applies to one plan only).
        f.plan(&hist, 1_050_000_000, &mut plan).unwrap();
        assert_eq!((plan.controls.len(), f.committed_steps()), (n, 0));
    }

    /// The bicycle, remembering the past controls of every rollout it is asked for.
    struct PastSpy {
        inner: KinematicBicycle,
        seen: std::sync::Arc<std::sync::Mutex<Vec<[Control; HISTORY]>>>,
    }

    impl ForwardModel for PastSpy {
        fn name(&self) -> &str {
            "spy"
        }
        fn tau_s(&self) -> f64 {
            0.05
        }
        fn rollout(
            &mut self,
            h: &[[State; HISTORY]],
            past: &[[Control; HISTORY]],
            c: &[Control],
            n: usize,
            out: &mut [State],
        ) -> Result<(), crate::ModelError> {
            self.seen.lock().unwrap().extend_from_slice(past);
            self.inner.rollout(h, past, c, n, out)
        }
    }

    #[test]
    fn the_model_gets_the_executed_past_controls_for_one_plan_else_those_the_states_imply() {
        let cfg = OptimizerConfig::defaults();
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let inner = KinematicBicycle::new(0.05, cfg.limits.wheelbase_m, cfg.limits.max_steer_rad);
        let spy = PastSpy { inner, seen: seen.clone() };
        let path = figure8();
        let mut f = PathFollower::new(Box::new(spy), path.clone(), 2.0, &cfg).unwrap();
        let mut plan = Plan::new();
        let hist = on_path(&path, 1.0, 2.0, 0.0);
        let executed: [Control; HISTORY] = std::array::from_fn(|j| Control { v: 1.0 + 0.1 * j as f64, omega: 0.3 });
        f.commit(Some(&executed), &[]);
        f.plan(&hist, 1_000_000_000, &mut plan).unwrap();
        let got = std::mem::take(&mut *seen.lock().unwrap());
        assert!(!got.is_empty() && got.iter().all(|p| *p == executed), "every rollout sees the executed controls");
        // The next plan without them: the controls the states imply.
        f.plan(&hist, 1_050_000_000, &mut plan).unwrap();
        let got = std::mem::take(&mut *seen.lock().unwrap());
        let implied = implied_past_controls(&hist);
        assert!(!got.is_empty() && got.iter().all(|p| *p == implied));
        assert_ne!(implied, executed);
    }

    #[test]
    fn non_finite_history_is_an_error() {
        let path = figure8();
        let mut f = follower(path.clone(), 2.0);
        let mut h = on_path(&path, 1.0, 2.0, 0.0);
        h[3].vx = f64::NAN;
        let e = f.plan(&h, 0, &mut Plan::new()).unwrap_err();
        assert!(matches!(e, PlanError::NonFiniteState { index: 3, .. }), "{e}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        /// Whatever the state (off the path, turned, fast), every plan respects the limits.
        #[test]
        fn every_plan_respects_the_limits(
            s in 0.0..17.0f64,
            lateral in -1.0..1.0f64,
            heading in -1.0..1.0f64,
            v in 0.0..5.0f64,
            speed in 0.5..5.5f64,
            replans in 1usize..4,
        ) {
            let path = figure8();
            let mut f = follower(path.clone(), speed);
            let mut hist = on_path(&path, s, v, heading);
            for st in hist.iter_mut() {
                st.x -= lateral * st.theta.sin();
                st.y += lateral * st.theta.cos();
            }
            let cfg = OptimizerConfig::defaults();
            let kappa_max = cfg.limits.kappa_max();
            let mut plan = Plan::new();
            for k in 0..replans {
                f.plan(&hist, 1_000_000_000 + k as u64 * TAU_NS, &mut plan).unwrap();
                prop_assert_eq!(plan.controls.len(), 20);
                prop_assert_eq!(plan.predicted.len(), 20);
                prop_assert!(plan.cost.is_finite() && plan.iterations >= 1);
                for c in &plan.controls {
                    prop_assert!(c.v >= cfg.follow.v_min_mps && c.v <= cfg.limits.v_max_mps, "{:?}", c);
                    prop_assert!(c.omega.abs() <= c.v.abs() * kappa_max + 1e-12, "{:?}", c);
                }
                hist.copy_within(1.., 0);
                hist[HISTORY - 1] = plan.predicted[0];
            }
        }
    }
}
