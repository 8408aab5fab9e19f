//! The baseline controllers the paper's optimizer is compared against, each a [`Planner`](crate::Planner):
//! pure pursuit (the field's everyday path follower) and the learned inverse model (IKD, the paper's
//! baseline). Both follow a [`Path`](fkd_common::geometry::Path) at a desired speed.

pub mod ikd;
pub mod pure_pursuit;

pub use ikd::{IkdConfig, IkdFollower};
pub use pure_pursuit::{PurePursuit, PurePursuitConfig};

use fkd_common::config::Calibration;
use fkd_common::Control;

/// What the executor will let through: the speed clip and the steering limit (the servo range through the
/// calibration). A baseline clips its controls to these, so its plan is what the car is actually asked to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlLimits {
    pub v_min_mps: f64,
    pub v_max_mps: f64,
    /// Largest curvature the steering reaches: tan(max steer) / wheelbase [1/m].
    pub kappa_max: f64,
    /// The executor turns `ω` into curvature `ω / max(|v|, this)`.
    pub min_speed_for_steer_mps: f64,
    pub wheelbase_m: f64,
    pub max_steer_rad: f64,
}

impl ControlLimits {
    /// From `[executor]` and `[calibration]`.
    pub fn new(ex: &fkd_executor::core::ExecutorConfig, cal: &Calibration) -> Self {
        let max_steer = cal.max_steer();
        Self {
            v_min_mps: ex.v_min_mps,
            v_max_mps: ex.v_max_mps,
            kappa_max: max_steer.tan() / cal.wheelbase_m,
            min_speed_for_steer_mps: ex.min_speed_for_steer_mps,
            wheelbase_m: cal.wheelbase_m,
            max_steer_rad: max_steer,
        }
    }

    /// The default car's limits (`config/default.toml`).
    pub fn default_car() -> Self {
        let cfg = fkd_common::config::ConfigFile::builtin();
        let ex = cfg.section("executor").expect("[executor] in the built-in config");
        let cal = cfg.section("calibration").expect("[calibration] in the built-in config");
        Self::new(&ex, &cal)
    }

    /// `c` with its speed clipped and its angular velocity limited to what the steering reaches at that speed.
    pub fn clip(&self, c: Control) -> Control {
        let v = c.v.clamp(self.v_min_mps, self.v_max_mps);
        let w_max = v.abs().max(self.min_speed_for_steer_mps) * self.kappa_max;
        Control { v, omega: c.omega.clamp(-w_max, w_max) }
    }
}

/// A localizer window must be positive and finite; shared validation of the baselines' configs.
pub(crate) fn check_positive(key: &'static str, v: f64) -> Result<(), crate::PlanError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(crate::PlanError::Config(format!("`{key}` = {v}: expected a positive number")))
    }
}
