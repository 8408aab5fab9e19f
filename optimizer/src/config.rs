//! The `[optimizer]` configuration: `[optimizer.limits]`, `[optimizer.solver]`, `[optimizer.follow]`,
//! `[optimizer.connect]`, `[optimizer.commit]`, `[optimizer.correction]`, `[optimizer.oracle]` (see
//! `config/default.toml` for every key, commented).

use fkd_common::config::{ConfigError, ConfigFile};
use fkd_common::MAX_STEPS;
use serde::Deserialize;

/// `[optimizer.limits]`: the controls' limits every plan respects.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    pub wheelbase_m: f64,
    pub max_steer_rad: f64,
    pub v_max_mps: f64,
}

impl LimitsConfig {
    /// The largest curvature the steering allows: tan(max steer) / L [1/m].
    pub fn kappa_max(&self) -> f64 {
        self.max_steer_rad.tan() / self.wheelbase_m
    }
}

/// `[optimizer.solver] method`: which Gauss-Newton runs (both over the same batched Jacobian).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SolverMethod {
    /// The engine's own Gauss-Newton over preallocated buffers: an iteration is two model calls, the
    /// Jacobian's batch and one batch of `line_search_batch` step lengths (`fkd_optimizer::nls`).
    GaussNewton,
    /// argmin's `GaussNewtonLS` with its backtracking line search: one model call per trial step length,
    /// and allocations per iteration (the baseline the engine's own is measured against).
    Argmin,
}

/// `[optimizer.solver]`: Gauss-Newton with a backtracking (Armijo) line search.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SolverConfig {
    pub method: SolverMethod,
    pub line_search_batch: u32,
    pub max_iterations: u64,
    /// Real-time iteration: a solve warm-started from the last plan stops after this many Gauss-Newton
    /// iterations (0: `max_iterations`, as a cold start).
    pub warm_max_iterations: u64,
    pub tolerance: f64,
    pub fd_step: f64,
    pub armijo_c: f64,
    pub backtrack_rho: f64,
    pub max_evaluations: u32,
    pub param_clip: f64,
}

impl SolverConfig {
    /// The settings of a solve warm-started from the last plan (`warm_max_iterations`).
    pub fn warm(&self) -> Self {
        let mut s = *self;
        if s.warm_max_iterations > 0 {
            s.max_iterations = s.warm_max_iterations;
        }
        s
    }
}

/// `[optimizer.follow] objective`: what the path follower minimizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FollowObjectiveKind {
    /// The paper's eq. 7: the distance to a time-indexed reference moving along the path at the requested
    /// speed (the speed is a promise: where the car cannot corner at it, the plan cuts or slides).
    Eq7,
    /// Contouring: the lateral distance to the path (each predicted state projected on it) is the primary
    /// cost, progress short of the requested speed's is charged lightly, and speed above the requested one
    /// is charged: the requested speed is a limit, and the car slows for a corner its model says it cannot
    /// hold.
    Contouring,
}

/// `[optimizer.follow]`: path following (paper eq. 7, or contouring).
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowConfig {
    pub objective: FollowObjectiveKind,
    pub horizon_s: f64,
    pub speed_mps: f64,
    pub v_min_mps: f64,
    pub w_position: f64,
    pub w_heading: f64,
    pub w_speed: f64,
    pub w_dv: f64,
    pub w_domega: f64,
    /// Weight on curvature changes between steps (and from ξ's) beyond the path's own changes [m]: the
    /// steering the servo sees, whatever the speed (an ω change at low speed is a large steering change).
    pub w_dkappa: f64,
    /// Weight on the curvature's second difference κᵢ − 2κᵢ₋₁ + κᵢ₋₂ [m]: steering that reverses from step
    /// to step (chatter) costs, a steady change of curvature (a ramp into a turn) does not.
    pub w_ddkappa: f64,
    pub w_reg: f64,
    /// Contouring: weight on the lateral distance to the path [1/m] (replaces w_position's x, y rows).
    pub w_contour: f64,
    /// Contouring: weight on the time behind the requested speed's schedule [1/s] (the pull forward): the
    /// progress short of the reference divided by the requested speed, so the pull is the same at every speed
    /// (a weight in metres that holds the line at 6 m/s left the car 10 % slow at 1 m/s: optimizer/README.md
    /// "Contouring").
    pub w_lag_time: f64,
    /// Contouring: weight on the predicted speed above the requested one [s/m] (replaces w_speed's row).
    pub w_overspeed: f64,
    /// The reference starts at the car's forward speed and speeds up to the requested one at this rate
    /// [m/s²], so a car that was stopped (a fault, the start) is not asked to be where it cannot be: a
    /// reference that starts at the requested speed made the plans overshoot it to catch up (up to 129 %).
    pub reference_accel_mps2: f64,
    /// The free controls at most at this many knots, linearly interpolated between them (as the connector's
    /// long horizons): the Jacobian is `2 knots + 1` rollouts. At least the free steps: one per step.
    pub max_knots: usize,
    pub localizer_back_m: f64,
    pub localizer_ahead_m: f64,
}

/// `[optimizer.connect]`: optimal connectivity (paper eq. 9).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConnectConfig {
    pub v_min_mps: f64,
    pub alpha: f64,
    pub n_min: usize,
    pub n_max: usize,
    pub n_search_step: usize,
    /// How many of a warm replan's three alternatives to the shifted plan (`n₀ − n_search_step` and
    /// `n₀ + n_search_step` warm, `n₀` from a fresh arc seed) it solves, taken in turn from one replan to the
    /// next (3: all of them every replan).
    pub alternatives: usize,
    pub max_knots: usize,
    pub cold_horizons_s: Vec<f64>,
    /// Real-time iteration for the connector too: a warm replan's solves (its warm horizons and its fresh arc
    /// seed) stop at `[optimizer.solver] warm_max_iterations`. Off by default: measured, it lengthens the
    /// time to the goal by about half (optimizer/README.md "Solver").
    pub warm_iterations: bool,
    pub w_position: f64,
    pub w_heading: f64,
    pub w_speed: f64,
    pub w_dv: f64,
    pub w_domega: f64,
    pub w_reg: f64,
    pub max_accel_mps2: f64,
    pub max_decel_mps2: f64,
    pub w_accel: f64,
    pub done_position_m: f64,
    pub done_heading_rad: f64,
    pub done_speed_mps: f64,
    pub release_position_m: f64,
    pub hold_steps: usize,
}

/// `[optimizer.commit]`: the committed controls of each plan (`crate::commit`).
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommitConfig {
    /// Roll out through the controls the executor sends before the plan arrives (false: optimize them too).
    pub enabled: bool,
    /// At most this many steps are committed [steps of tau].
    pub max_steps: usize,
    /// The newest actuation older than this at the origin: nothing is committed [s].
    pub max_actuation_age_s: f64,
    /// Live optimizer: the plan is expected at the executor this long after its solve would end by the
    /// recent solve times (updater and IPC hops) [s].
    pub arrival_margin_s: f64,
}

/// `[optimizer]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerConfig {
    pub limits: LimitsConfig,
    pub solver: SolverConfig,
    pub follow: FollowConfig,
    pub connect: ConnectConfig,
    pub commit: CommitConfig,
    pub correction: crate::correction::CorrectionConfig,
    pub oracle: OracleConfig,
}

/// `[optimizer.oracle]`: the oracle model (the simulator's dynamics as the optimizer's model).
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OracleConfig {
    /// Integration rate of the oracle's rollouts [Hz]; `[sim] physics_hz` (the plant's own) when 0.
    pub physics_hz: f64,
}

/// A value outside its range, named by its dotted key.
#[derive(Debug, thiserror::Error)]
#[error("optimizer parameter `{key}` = {value}: {expected}")]
pub struct OptimizerParamError {
    pub key: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

#[derive(Debug, thiserror::Error)]
pub enum OptimizerConfigError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Param(#[from] OptimizerParamError),
}

fn check(key: &'static str, value: f64, ok: bool, expected: &'static str) -> Result<(), OptimizerParamError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(OptimizerParamError { key, value, expected })
    }
}

impl OptimizerConfig {
    /// Reads `[optimizer]` and checks every value.
    pub fn from_config(cfg: &ConfigFile) -> Result<Self, OptimizerConfigError> {
        let c: OptimizerConfig = cfg.section("optimizer")?;
        c.validate()?;
        Ok(c)
    }

    /// The defaults of `config/default.toml`.
    pub fn defaults() -> Self {
        Self::from_config(&ConfigFile::builtin()).expect("the built-in [optimizer] section is valid (tested)")
    }

    pub fn validate(&self) -> Result<(), OptimizerParamError> {
        const POS: &str = "expected a finite number > 0";
        const NONNEG: &str = "expected a finite number >= 0";
        let (l, s, f, c) = (&self.limits, &self.solver, &self.follow, &self.connect);
        let m = &self.commit;
        let o = &self.oracle;
        let k = &self.correction;
        check("optimizer.correction.time_constant_s", k.time_constant_s, k.time_constant_s > 0.0, POS)?;
        for (key, v) in [
            ("optimizer.correction.max_along_gain", k.max_along_gain),
            ("optimizer.correction.max_course_gain", k.max_course_gain),
            ("optimizer.correction.max_heading_gain", k.max_heading_gain),
        ] {
            check(key, v, (0.0..=0.5).contains(&v), "expected 0 <= gain <= 0.5")?;
        }
        for (key, v) in [
            ("optimizer.correction.ridge_position_m2s", k.ridge_position_m2s),
            ("optimizer.correction.ridge_heading_rad2s", k.ridge_heading_rad2s),
        ] {
            check(key, v, v > 0.0, POS)?;
        }
        check(
            "optimizer.oracle.physics_hz",
            o.physics_hz,
            o.physics_hz >= 0.0 && o.physics_hz <= 1e5,
            "expected 0 or a rate in Hz",
        )?;
        check("optimizer.commit.max_steps", m.max_steps as f64, m.max_steps <= MAX_STEPS / 2, "expected 0..=50")?;
        check("optimizer.commit.max_actuation_age_s", m.max_actuation_age_s, m.max_actuation_age_s > 0.0, POS)?;
        check("optimizer.commit.arrival_margin_s", m.arrival_margin_s, m.arrival_margin_s >= 0.0, NONNEG)?;
        check("optimizer.limits.wheelbase_m", l.wheelbase_m, l.wheelbase_m > 0.0, POS)?;
        check(
            "optimizer.limits.max_steer_rad",
            l.max_steer_rad,
            l.max_steer_rad > 0.0 && l.max_steer_rad < 1.5,
            "expected 0 < max_steer_rad < 1.5",
        )?;
        check("optimizer.limits.v_max_mps", l.v_max_mps, l.v_max_mps > 0.0, POS)?;
        check("optimizer.solver.max_iterations", s.max_iterations as f64, s.max_iterations >= 1, "expected >= 1")?;
        check("optimizer.solver.tolerance", s.tolerance, s.tolerance > 0.0, POS)?;
        check("optimizer.solver.fd_step", s.fd_step, s.fd_step > 0.0 && s.fd_step < 0.1, "expected 0 < fd_step < 0.1")?;
        check("optimizer.solver.armijo_c", s.armijo_c, s.armijo_c > 0.0 && s.armijo_c < 1.0, "expected 0 < c < 1")?;
        check(
            "optimizer.solver.backtrack_rho",
            s.backtrack_rho,
            s.backtrack_rho > 0.0 && s.backtrack_rho < 1.0,
            "expected 0 < rho < 1",
        )?;
        check("optimizer.solver.max_evaluations", s.max_evaluations as f64, s.max_evaluations >= 2, "expected >= 2")?;
        check("optimizer.solver.param_clip", s.param_clip, s.param_clip > 0.0, POS)?;
        check(
            "optimizer.solver.line_search_batch",
            s.line_search_batch as f64,
            (1..=crate::nls::MAX_TRIALS as u32).contains(&s.line_search_batch),
            "expected 1..=16",
        )?;

        check(
            "optimizer.follow.horizon_s",
            f.horizon_s,
            f.horizon_s > 0.0 && f.horizon_s <= MAX_STEPS as f64 * 0.05 + 1e-9,
            "expected 0 < horizon_s <= 5 (100 steps of 0.05 s)",
        )?;
        check(
            "optimizer.follow.max_knots",
            f.max_knots as f64,
            f.max_knots >= 2 && f.max_knots <= MAX_STEPS,
            "expected 2 <= max_knots <= 100",
        )?;
        check(
            "optimizer.follow.v_min_mps",
            f.v_min_mps,
            f.v_min_mps < l.v_max_mps,
            "expected v_min_mps < optimizer.limits.v_max_mps",
        )?;
        check(
            "optimizer.follow.speed_mps",
            f.speed_mps,
            f.speed_mps > f.v_min_mps && f.speed_mps <= l.v_max_mps,
            "expected v_min_mps < speed_mps <= optimizer.limits.v_max_mps",
        )?;
        for (key, v) in [
            ("optimizer.follow.w_position", f.w_position),
            ("optimizer.follow.w_heading", f.w_heading),
            ("optimizer.follow.w_speed", f.w_speed),
            ("optimizer.follow.w_dv", f.w_dv),
            ("optimizer.follow.w_domega", f.w_domega),
            ("optimizer.follow.w_dkappa", f.w_dkappa),
            ("optimizer.follow.w_ddkappa", f.w_ddkappa),
            ("optimizer.follow.w_contour", f.w_contour),
            ("optimizer.follow.w_lag_time", f.w_lag_time),
            ("optimizer.follow.w_overspeed", f.w_overspeed),
            ("optimizer.follow.localizer_back_m", f.localizer_back_m),
            ("optimizer.connect.alpha", c.alpha),
            ("optimizer.connect.w_heading", c.w_heading),
            ("optimizer.connect.w_speed", c.w_speed),
            ("optimizer.connect.w_dv", c.w_dv),
            ("optimizer.connect.w_domega", c.w_domega),
            ("optimizer.connect.w_accel", c.w_accel),
        ] {
            check(key, v, v >= 0.0, NONNEG)?;
        }
        for (key, v) in [
            ("optimizer.follow.w_reg", f.w_reg),
            ("optimizer.follow.localizer_ahead_m", f.localizer_ahead_m),
            ("optimizer.follow.reference_accel_mps2", f.reference_accel_mps2),
            ("optimizer.connect.w_position", c.w_position),
            ("optimizer.connect.w_reg", c.w_reg),
            ("optimizer.connect.max_accel_mps2", c.max_accel_mps2),
            ("optimizer.connect.max_decel_mps2", c.max_decel_mps2),
            ("optimizer.connect.done_position_m", c.done_position_m),
            ("optimizer.connect.done_heading_rad", c.done_heading_rad),
            ("optimizer.connect.done_speed_mps", c.done_speed_mps),
        ] {
            check(key, v, v > 0.0, POS)?;
        }
        check(
            "optimizer.connect.v_min_mps",
            c.v_min_mps,
            c.v_min_mps < 0.0,
            "expected v_min_mps < 0 (rest must lie inside the speed range)",
        )?;
        check(
            "optimizer.connect.n_min",
            c.n_min as f64,
            c.n_min >= 1 && c.n_min <= c.n_max,
            "expected 1 <= n_min <= n_max",
        )?;
        check(
            "optimizer.connect.alternatives",
            c.alternatives as f64,
            c.alternatives <= 3,
            "expected 0 <= alternatives <= 3",
        )?;
        check(
            "optimizer.connect.max_knots",
            c.max_knots as f64,
            c.max_knots >= 2 && c.max_knots <= MAX_STEPS,
            "expected 2 <= max_knots <= 100",
        )?;
        check("optimizer.connect.n_max", c.n_max as f64, c.n_max <= MAX_STEPS, "expected n_max <= 100 (MAX_STEPS)")?;
        check(
            "optimizer.connect.hold_steps",
            c.hold_steps as f64,
            c.hold_steps >= 1 && c.hold_steps <= MAX_STEPS,
            "expected 1 <= hold_steps <= 100",
        )?;
        check(
            "optimizer.connect.release_position_m",
            c.release_position_m,
            c.release_position_m >= c.done_position_m,
            "expected release_position_m >= done_position_m",
        )?;
        if c.cold_horizons_s.is_empty() {
            return Err(OptimizerParamError {
                key: "optimizer.connect.cold_horizons_s",
                value: 0.0,
                expected: "expected at least one horizon",
            });
        }
        for &h in &c.cold_horizons_s {
            check(
                "optimizer.connect.cold_horizons_s",
                h,
                h > 0.0 && h <= MAX_STEPS as f64 * 0.05 + 1e-9,
                "expected every horizon in (0, 5] s",
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        let c = OptimizerConfig::defaults();
        assert_eq!(c.follow.horizon_s, 1.0);
        assert!((c.limits.kappa_max() - 0.499f64.tan() / 0.324).abs() < 1e-12);
    }

    #[test]
    fn a_bad_value_is_named() {
        let mut cfg = ConfigFile::builtin();
        cfg.apply_str("[optimizer.follow]\nhorizon_s = 7.0\n", "opt.toml").unwrap();
        let e = OptimizerConfig::from_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("optimizer.follow.horizon_s"), "{e}");
        let mut cfg = ConfigFile::builtin();
        cfg.apply_str("[optimizer.connect]\nv_min_mps = 0.0\n", "opt.toml").unwrap();
        let e = OptimizerConfig::from_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("optimizer.connect.v_min_mps"), "{e}");
        let mut cfg = ConfigFile::builtin();
        let e = cfg.apply_str("[optimizer.solver]\nmax_iter = 3\n", "opt.toml").unwrap_err().to_string();
        assert!(e.contains("max_iter"), "{e}");
        let mut cfg = ConfigFile::builtin();
        cfg.apply_str("[optimizer.correction]\nmax_course_gain = 0.8\n", "opt.toml").unwrap();
        let e = OptimizerConfig::from_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("optimizer.correction.max_course_gain") && e.contains("0.8") && e.contains("<= 0.5"), "{e}");
    }
}
