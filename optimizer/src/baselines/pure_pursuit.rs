//! Pure pursuit: steer along the arc through the point on the path one lookahead distance ahead.
//!
//! Each plan: localize the origin state ξ on the path (progress-aware, so a figure 8's crossing keeps its
//! branch), take the lookahead `L = clamp(k · |vx|, L_min, L_max)` (`vx` the measured speed), find the first
//! path point ahead of the car's progress at distance `L` from the rear axle, and command the arc's curvature
//! `κ = 2 sin α / L` (`α` the point's bearing in the car frame), `ω = v κ` at the desired speed `v`. The plan
//! holds that control for `steps` steps; the predicted states are the kinematic bicycle's.
//!
//! Tuned on the simulated car in lockstep (`config/default.toml` `[pure_pursuit]`, docs/baselines.md).

use fkd_common::geometry::{Localizer, Path};
use fkd_common::{Control, State, MAX_STEPS};
use fkd_learn::model::KinematicBicycle;
use serde::Deserialize;

use super::{check_positive, ControlLimits};
use crate::{check_history, ForwardModel, Plan, PlanError, PlanStatus, Planner, HISTORY};

/// `[pure_pursuit]`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PurePursuitConfig {
    /// Lookahead per m/s of measured speed [s].
    pub lookahead_gain_s: f64,
    /// Lookahead bounds [m].
    pub lookahead_min_m: f64,
    pub lookahead_max_m: f64,
    /// Controls per plan (the same control repeated).
    pub steps: usize,
    /// Localizer search window around the last progress [m].
    pub localizer_back_m: f64,
    pub localizer_ahead_m: f64,
    /// Speed cap for the corners: at most the speed from which braking at `corner_brake_mps2` keeps the
    /// lateral acceleration `v² |κ|` of every path point within `corner_preview_m` at this [m/s²] (0: off,
    /// the paper's pure pursuit at the requested speed).
    pub lat_accel_max_mps2: f64,
    pub corner_brake_mps2: f64,
    pub corner_preview_m: f64,
}

impl PurePursuitConfig {
    pub fn validate(&self) -> Result<(), PlanError> {
        check_positive("pure_pursuit.lookahead_gain_s", self.lookahead_gain_s)?;
        check_positive("pure_pursuit.lookahead_min_m", self.lookahead_min_m)?;
        check_positive("pure_pursuit.lookahead_max_m", self.lookahead_max_m)?;
        if self.lookahead_max_m < self.lookahead_min_m {
            return Err(PlanError::Config(format!(
                "`pure_pursuit.lookahead_max_m` = {}: expected at least lookahead_min_m = {}",
                self.lookahead_max_m, self.lookahead_min_m
            )));
        }
        if self.steps == 0 || self.steps > MAX_STEPS {
            return Err(PlanError::Config(format!(
                "`pure_pursuit.steps` = {}: expected an integer in [1, {MAX_STEPS}]",
                self.steps
            )));
        }
        check_positive("pure_pursuit.localizer_back_m", self.localizer_back_m)?;
        check_positive("pure_pursuit.localizer_ahead_m", self.localizer_ahead_m)?;
        if !(self.lat_accel_max_mps2.is_finite() && self.lat_accel_max_mps2 >= 0.0) {
            return Err(PlanError::Config(format!(
                "`pure_pursuit.lat_accel_max_mps2` = {}: expected 0 (off) or a positive number",
                self.lat_accel_max_mps2
            )));
        }
        check_positive("pure_pursuit.corner_brake_mps2", self.corner_brake_mps2)?;
        check_positive("pure_pursuit.corner_preview_m", self.corner_preview_m)
    }
}

/// Deceleration assumed when stopping at the end of an open path [m/s²].
const STOP_DECEL_MPS2: f64 = 2.0;

pub struct PurePursuit {
    path: Path,
    speed_mps: f64,
    cfg: PurePursuitConfig,
    limits: ControlLimits,
    tau_s: f64,
    localizer: Localizer,
    bicycle: KinematicBicycle,
    /// The last plan's lookahead distance and curvature (for tests and logs).
    pub last_lookahead_m: f64,
    pub last_curvature: f64,
}

impl PurePursuit {
    pub fn new(
        path: Path,
        speed_mps: f64,
        cfg: PurePursuitConfig,
        limits: ControlLimits,
        tau_s: f64,
    ) -> Result<Self, PlanError> {
        cfg.validate()?;
        if !(speed_mps.is_finite() && speed_mps >= 0.0) {
            return Err(PlanError::Config(format!("pure pursuit speed {speed_mps} m/s: expected a number >= 0")));
        }
        check_positive("tau_s", tau_s)?;
        if path.len() < 2 {
            return Err(PlanError::Config("pure pursuit: the path has fewer than 2 points".into()));
        }
        Ok(Self {
            path,
            speed_mps,
            cfg,
            limits,
            tau_s,
            localizer: Localizer::new(cfg.localizer_back_m, cfg.localizer_ahead_m),
            bicycle: KinematicBicycle::new(tau_s, limits.wheelbase_m, limits.max_steer_rad),
            last_lookahead_m: 0.0,
            last_curvature: 0.0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The lookahead distance at measured speed `v`.
    pub fn lookahead(&self, v: f64) -> f64 {
        (self.cfg.lookahead_gain_s * v.abs()).clamp(self.cfg.lookahead_min_m, self.cfg.lookahead_max_m)
    }

    /// The speed to command at `progress`: the requested one, under the corner speed cap when it is on, and
    /// braking to rest at the end of an open path (`true` once there).
    pub fn speed_at(&self, progress: f64) -> (f64, bool) {
        let mut v = self.speed_mps;
        let c = &self.cfg;
        if c.lat_accel_max_mps2 > 0.0 {
            v = v.min(self.path.corner_speed_cap(
                progress,
                c.lat_accel_max_mps2,
                c.corner_brake_mps2,
                c.corner_preview_m,
            ));
        }
        if !self.path.closed {
            let remaining = self.path.s[self.path.len() - 1] - progress;
            if remaining < 0.05 {
                return (0.0, true);
            }
            v = v.min((2.0 * STOP_DECEL_MPS2 * remaining).sqrt());
        }
        (v, false)
    }

    /// The pursuit arc of a car in state `s` at `progress`: its curvature `2 sin α / L` towards the path point
    /// one lookahead ahead (clipped to the steering's), and the distance to that point.
    pub fn arc(&self, progress: f64, s: &State) -> (f64, f64) {
        let l = self.lookahead(s.vx);
        let (px, py) = self.target(progress, s.x, s.y, l);
        let (sn, cs) = s.theta.sin_cos();
        let (dx, dy) = (px - s.x, py - s.y);
        let (lx, ly) = (cs * dx + sn * dy, -sn * dx + cs * dy);
        let d = lx.hypot(ly).max(1e-3);
        let alpha = ly.atan2(lx);
        ((2.0 * alpha.sin() / d).clamp(-self.limits.kappa_max, self.limits.kappa_max), d)
    }

    /// Where pure pursuit would take the car: `out.len()` states at τ steps from `s0` (at `progress`), each
    /// step the kinematic bicycle on the pursuit arc of the state before at [`Self::speed_at`] (its progress
    /// followed with [`Path::project_near`]). The desired states of the IKD as practitioners run it: they lead
    /// from where the car is back onto the path, instead of starting on it.
    pub fn pursuit_states(&self, progress: f64, s0: &State, out: &mut [State]) {
        let (mut s, mut p) = (*s0, progress);
        for slot in out.iter_mut() {
            let (v, _) = self.speed_at(p);
            let (kappa, _) = self.arc(p, &State { vx: v, ..s });
            let omega = v * kappa;
            let mid = s.theta + 0.5 * omega * self.tau_s;
            s = State {
                x: s.x + v * mid.cos() * self.tau_s,
                y: s.y + v * mid.sin() * self.tau_s,
                theta: s.theta + omega * self.tau_s,
                vx: v,
                vy: 0.0,
                omega,
            };
            p = self.path.project_near(p + v * self.tau_s, s.x, s.y, 0.5).progress;
            *slot = s;
        }
    }

    /// The first path point ahead of `progress` at least `l` from `(x, y)` (the end of an open path, or the
    /// point `3 l` ahead if none is that far).
    fn target(&self, progress: f64, x: f64, y: f64, l: f64) -> (f64, f64) {
        let end = self.path.s[self.path.len() - 1];
        let step = self.path.step;
        let n = ((3.0 * l) / step).ceil() as usize + 1;
        let mut s = progress;
        for _ in 0..n {
            s += step;
            if !self.path.closed && s >= end {
                let (px, py, _, _) = self.path.at(end);
                return (px, py);
            }
            let (px, py, _, _) = self.path.at(s);
            if (px - x).hypot(py - y) >= l {
                return (px, py);
            }
        }
        let (px, py, _, _) = self.path.at(s);
        (px, py)
    }
}

impl Planner for PurePursuit {
    fn name(&self) -> &str {
        "pure-pursuit"
    }

    fn tau_s(&self) -> f64 {
        self.tau_s
    }

    fn plan(&mut self, history: &[State; HISTORY], _t_origin_ns: u64, out: &mut Plan) -> Result<(), PlanError> {
        check_history(history)?;
        out.clear();
        let xi = history[HISTORY - 1];
        let located = self.localizer.locate(&self.path, xi.x, xi.y, xi.theta);
        let (v, done) = self.speed_at(located.progress);
        if done {
            out.status = PlanStatus::Done;
        }
        let (kappa, d) = self.arc(located.progress, &xi);
        self.last_lookahead_m = d;
        self.last_curvature = kappa;
        let c = self.limits.clip(Control { v, omega: v * kappa });
        out.controls.resize(self.cfg.steps, c);
        out.predicted.resize(self.cfg.steps, State::default());
        self.bicycle.rollout(
            std::slice::from_ref(history),
            &[[Control::default(); HISTORY]],
            &out.controls,
            self.cfg.steps,
            &mut out.predicted,
        )?;
        out.cost = located.lateral * located.lateral;
        out.iterations = 0;
        Ok(())
    }

    fn reset(&mut self) {
        self.localizer = Localizer::new(self.cfg.localizer_back_m, self.cfg.localizer_ahead_m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::config::ConfigFile;
    use fkd_common::geometry::shapes;

    fn cfg() -> PurePursuitConfig {
        ConfigFile::builtin().section("pure_pursuit").unwrap()
    }

    fn straight() -> Path {
        let pts: Vec<(f64, f64)> = (0..=100).map(|i| (i as f64 * 0.1, 0.0)).collect();
        Path::from_points(&pts, false, 0.05)
    }

    fn hist(s: State) -> [State; HISTORY] {
        [s; HISTORY]
    }

    #[test]
    fn steers_back_towards_the_path_and_holds_the_control() {
        let mut pp = PurePursuit::new(straight(), 2.0, cfg(), ControlLimits::default_car(), 0.05).unwrap();
        let mut plan = Plan::new();
        // 0.3 m left of the path, heading along it: turn right (negative omega).
        let s = State { x: 2.0, y: 0.3, theta: 0.0, vx: 2.0, ..Default::default() };
        pp.plan(&hist(s), 0, &mut plan).unwrap();
        assert_eq!(plan.controls.len(), cfg().steps);
        assert!(plan.controls.iter().all(|c| *c == plan.controls[0]));
        assert_eq!(plan.controls[0].v, 2.0);
        assert!(plan.controls[0].omega < 0.0, "{:?}", plan.controls[0]);
        // Curvature: the arc through the target point, 2 sin(alpha) / L.
        let l = pp.last_lookahead_m;
        let want = 2.0 * (-0.3f64).atan2((l * l - 0.09).sqrt()).sin() / l;
        assert!((pp.last_curvature - want).abs() < 0.02, "{} vs {want}", pp.last_curvature);
        // Right of the path: turn left; on the path heading along it: straight.
        pp.reset();
        pp.plan(&hist(State { y: -0.3, ..s }), 0, &mut plan).unwrap();
        assert!(plan.controls[0].omega > 0.0);
        pp.reset();
        pp.plan(&hist(State { y: 0.0, ..s }), 0, &mut plan).unwrap();
        assert!(plan.controls[0].omega.abs() < 1e-9);
        // Predicted states move forward at v tau per step.
        assert!((plan.predicted[0].x - (2.0 + 0.1)).abs() < 1e-9);
    }

    #[test]
    fn lookahead_grows_with_speed_within_bounds() {
        let c = cfg();
        let pp = PurePursuit::new(straight(), 2.0, c, ControlLimits::default_car(), 0.05).unwrap();
        assert_eq!(pp.lookahead(0.0), c.lookahead_min_m);
        assert_eq!(pp.lookahead(100.0), c.lookahead_max_m);
        let mid = (c.lookahead_min_m + c.lookahead_max_m) / 2.0 / c.lookahead_gain_s;
        assert!((pp.lookahead(mid) - c.lookahead_gain_s * mid).abs() < 1e-12);
    }

    #[test]
    fn on_a_circle_the_curvature_is_the_circles_and_the_end_of_an_open_path_stops() {
        let pts = shapes::rounded_rectangle(4.0, 4.0, 2.0, 0.02);
        let path = Path::from_points(&pts, true, 0.02);
        let mut pp = PurePursuit::new(path.clone(), 1.0, cfg(), ControlLimits::default_car(), 0.05).unwrap();
        let (x, y, h, _) = path.at(1.0);
        let mut plan = Plan::new();
        pp.plan(&hist(State { x, y, theta: h, vx: 1.0, ..Default::default() }), 0, &mut plan).unwrap();
        assert!((pp.last_curvature - 0.5).abs() < 0.01, "{}", pp.last_curvature);
        let mut pp = PurePursuit::new(straight(), 2.0, cfg(), ControlLimits::default_car(), 0.05).unwrap();
        pp.plan(&hist(State { x: 9.99, ..Default::default() }), 0, &mut plan).unwrap();
        assert_eq!(plan.status, PlanStatus::Done);
        assert_eq!(plan.controls[0].v, 0.0);
    }

    #[test]
    fn pursuit_states_lead_from_the_car_back_onto_the_path() {
        // 0.4 m left of a straight path, heading along it: the states start at the car (one step ahead) and
        // come back towards y = 0 without crossing far over; the speed is the requested one.
        let pp = PurePursuit::new(straight(), 2.0, cfg(), ControlLimits::default_car(), 0.05).unwrap();
        let s0 = State { x: 1.0, y: 0.4, theta: 0.0, vx: 2.0, ..Default::default() };
        let mut out = [State::default(); 10];
        pp.pursuit_states(1.0, &s0, &mut out);
        assert!((out[0].x - 1.1).abs() < 0.01 && (out[0].y - 0.4).abs() < 0.02, "{:?}", out[0]);
        assert!(out[9].y < 0.25 && out[9].y > -0.1, "{:?}", out[9]);
        assert!(out.windows(2).all(|w| w[1].x > w[0].x) && out.iter().all(|s| s.vx == 2.0));
        assert!(out[0].omega < 0.0, "turning right, back to the path: {:?}", out[0]);
    }

    #[test]
    fn the_corner_speed_cap_slows_for_a_turn_only_when_on() {
        // A radius-2 corner of a rounded rectangle at 6 m/s asked: with lat_accel_max 8 m/s² the command is
        // sqrt(8 * 2) = 4 m/s; off (0, the default), the requested 6.
        let pts = shapes::rounded_rectangle(6.0, 6.0, 2.0, 0.02);
        let path = Path::from_points(&pts, true, 0.02);
        let (x, y, h, k) = (0..1000).map(|i| path.at(0.05 * i as f64)).find(|p| (p.3 - 0.5).abs() < 0.01).unwrap();
        let s = State { x, y, theta: h, vx: 4.0, omega: 4.0 * k, ..Default::default() };
        let limits = ControlLimits { v_max_mps: 6.0, ..ControlLimits::default_car() };
        let mut plan = Plan::new();
        let mut pp = PurePursuit::new(path.clone(), 6.0, cfg(), limits, 0.05).unwrap();
        pp.plan(&hist(s), 0, &mut plan).unwrap();
        assert_eq!(plan.controls[0].v, 6.0);
        let capped = PurePursuitConfig { lat_accel_max_mps2: 8.0, ..cfg() };
        let mut pp = PurePursuit::new(path, 6.0, capped, limits, 0.05).unwrap();
        pp.plan(&hist(s), 0, &mut plan).unwrap();
        assert!((plan.controls[0].v - 4.0).abs() < 0.05, "{:?}", plan.controls[0]);
    }

    #[test]
    fn bad_config_and_histories_are_named() {
        let mut c = cfg();
        c.lookahead_max_m = 0.1;
        let e = PurePursuit::new(straight(), 2.0, c, ControlLimits::default_car(), 0.05).err().unwrap();
        assert!(e.to_string().contains("pure_pursuit.lookahead_max_m"), "{e}");
        let mut pp = PurePursuit::new(straight(), 2.0, cfg(), ControlLimits::default_car(), 0.05).unwrap();
        let mut h = hist(State::default());
        h[3].x = f64::NAN;
        assert!(matches!(pp.plan(&h, 0, &mut Plan::new()), Err(PlanError::NonFiniteState { index: 3, .. })));
    }
}
