//! The IKD follower (the paper's baseline): the learned inverse kinodynamic model asked directly for the
//! controls that reach the reference.
//!
//! Each plan: localize the origin state ξ on the path (progress-aware), build the desired next 10 states
//! along the path at the desired speed ([`reference_states`]: x, y, θ from the path, `vx = v`, `vy = 0`,
//! `ω = v · curvature`), give the last 10 states and the desired 10 to the IKD (in the frame of ξ, as it was
//! trained) and plan its 10 controls, clipped to the executor's limits. The predicted states are the desired
//! ones (what the inverse model claims its controls reach).
//!
//! `ikd-pursuit` ([`IkdFollower::with_pursuit`]) is the IKD as practitioners run it: the desired states are
//! where pure pursuit (with its corner speed cap) would take the car from where it is, so off the path they
//! lead back onto it, and the IKD corrects pure pursuit's commands for what the car really does.

use std::path::Path as FsPath;

use fkd_common::geometry::{Localizer, Path};
use fkd_common::State;
use fkd_learn::model::CHUNK;
use fkd_learn::onnx_model::OnnxIkd;
use serde::Deserialize;

use super::pure_pursuit::PurePursuit;
use super::{check_positive, ControlLimits};
use crate::reference::reference_states;
use crate::{check_history, Plan, PlanError, PlanStatus, Planner, HISTORY};

/// `[ikd]`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IkdConfig {
    /// Localizer search window around the last progress [m].
    pub localizer_back_m: f64,
    pub localizer_ahead_m: f64,
}

impl IkdConfig {
    pub fn validate(&self) -> Result<(), PlanError> {
        check_positive("ikd.localizer_back_m", self.localizer_back_m)?;
        check_positive("ikd.localizer_ahead_m", self.localizer_ahead_m)
    }
}

pub struct IkdFollower {
    model: OnnxIkd,
    /// `Some`: the desired states are where pure pursuit would take the car from where it is
    /// ([`PurePursuit::pursuit_states`], the IKD as practitioners run it); `None`: the paper's, on the path
    /// from the car's progress.
    pursuit: Option<PurePursuit>,
    path: Path,
    speed_mps: f64,
    cfg: IkdConfig,
    limits: ControlLimits,
    localizer: Localizer,
    desired: [State; CHUNK],
}

impl IkdFollower {
    pub fn new(
        model: OnnxIkd,
        path: Path,
        speed_mps: f64,
        cfg: IkdConfig,
        limits: ControlLimits,
    ) -> Result<Self, PlanError> {
        cfg.validate()?;
        if !(speed_mps.is_finite() && speed_mps >= 0.0) {
            return Err(PlanError::Config(format!("IKD speed {speed_mps} m/s: expected a number >= 0")));
        }
        if path.len() < 2 {
            return Err(PlanError::Config("IKD follower: the path has fewer than 2 points".into()));
        }
        Ok(Self {
            model,
            pursuit: None,
            path,
            speed_mps,
            cfg,
            limits,
            localizer: Localizer::new(cfg.localizer_back_m, cfg.localizer_ahead_m),
            desired: [State::default(); CHUNK],
        })
    }

    /// Loads the IKD model file (ONNX, `[batch, 120] -> [batch, 20]`).
    pub fn load(
        model_path: impl AsRef<FsPath>,
        path: Path,
        speed_mps: f64,
        cfg: IkdConfig,
        limits: ControlLimits,
    ) -> Result<Self, PlanError> {
        Self::new(OnnxIkd::load(model_path)?, path, speed_mps, cfg, limits)
    }

    /// Desired states from `pursuit` (on the same path and speed) instead of on the path: the IKD correcting
    /// pure pursuit's plan to what the car really does.
    pub fn with_pursuit(mut self, pursuit: PurePursuit) -> Self {
        self.pursuit = Some(pursuit);
        self
    }

    /// The desired states of the last plan.
    pub fn desired(&self) -> &[State; CHUNK] {
        &self.desired
    }
}

impl Planner for IkdFollower {
    fn name(&self) -> &str {
        if self.pursuit.is_some() {
            "ikd-pursuit"
        } else {
            "ikd"
        }
    }

    fn tau_s(&self) -> f64 {
        self.model.tau_s()
    }

    fn plan(&mut self, history: &[State; HISTORY], _t_origin_ns: u64, out: &mut Plan) -> Result<(), PlanError> {
        check_history(history)?;
        out.clear();
        let xi = history[HISTORY - 1];
        let located = self.localizer.locate(&self.path, xi.x, xi.y, xi.theta);
        match &self.pursuit {
            Some(pp) => pp.pursuit_states(located.progress, &xi, &mut self.desired),
            None => {
                reference_states(&self.path, &located, xi.theta, self.speed_mps, self.model.tau_s(), &mut self.desired)
            }
        }
        let controls = self.model.controls(history, &self.desired)?;
        for c in controls {
            out.controls.push(self.limits.clip(c));
        }
        out.predicted.extend_from_slice(&self.desired);
        if !self.path.closed && self.desired[0].vx == 0.0 {
            out.status = PlanStatus::Done;
        }
        out.cost = located.lateral * located.lateral;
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
    use fkd_learn::onnx_export::{random_mlp, write_onnx};
    use fkd_learn::onnx_model::{find_runtime_library, ikd_metadata};

    #[test]
    fn a_random_ikd_plans_ten_clipped_controls_towards_the_reference() {
        if let Err(e) = find_runtime_library(None) {
            eprintln!("skipped: no ONNX Runtime library: {e}");
            return;
        }
        let dir = std::env::temp_dir().join(format!("fkd-ikd-follower-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("ikd.onnx");
        write_onnx(&file, &random_mlp(&[120, 32, 20], 3), &ikd_metadata()).unwrap();
        let pts: Vec<(f64, f64)> = (0..=100).map(|i| (i as f64 * 0.1, 0.0)).collect();
        let path = Path::from_points(&pts, false, 0.05);
        let cfg: IkdConfig = ConfigFile::builtin().section("ikd").unwrap();
        let limits = ControlLimits { v_max_mps: 0.5, ..ControlLimits::default_car() };
        let mut f = IkdFollower::load(&file, path, 2.0, cfg, limits).unwrap();
        let h: [State; HISTORY] =
            std::array::from_fn(|i| State { x: 1.0 + 0.1 * i as f64, vx: 2.0, ..Default::default() });
        let mut plan = Plan::new();
        f.plan(&h, 0, &mut plan).unwrap();
        assert_eq!(plan.controls.len(), CHUNK);
        assert_eq!(plan.predicted.len(), CHUNK);
        for c in &plan.controls {
            assert!(c.v <= 0.5 && c.v >= limits.v_min_mps, "{c:?}");
            assert!(c.omega.abs() <= limits.kappa_max * c.v.abs().max(limits.min_speed_for_steer_mps) + 1e-12);
        }
        // The reference starts v tau ahead of the newest state, along the path.
        assert!((f.desired()[0].x - 2.0).abs() < 1e-6 && f.desired()[0].y.abs() < 1e-9);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
