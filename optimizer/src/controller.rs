//! Which controller drives, on which task: the one place that turns a controller name, a task and the
//! configuration into a [`Planner`]. The optimizer process, the lockstep runs and the evaluation harness all
//! build their planners here, so "optim-fkd on the figure 8 at 2 m/s" means the same everywhere.
//!
//! `[task]` in the configuration holds the defaults the process starts with (the supervisor starts
//! `fkd-optimizer` without arguments); command-line flags override them.

use std::path::{Path as FsPath, PathBuf};
use std::str::FromStr;

use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::geometry::Path;
use fkd_executor::core::ExecutorConfig;
use fkd_learn::model::{ForwardModel, KinematicBicycle};
use fkd_learn::onnx_model::OnnxFkd;
use serde::Deserialize;

use crate::baselines::ikd::{IkdConfig, IkdFollower};
use crate::baselines::pure_pursuit::{PurePursuit, PurePursuitConfig};
use crate::baselines::ControlLimits;
use crate::config::OptimizerConfig;
use crate::connect::{Connector, Goal};
use crate::follow::PathFollower;
use crate::oracle::SimOracle;
use crate::{PlanError, Planner};

/// The dynamics model inside the optimizer.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelKind {
    /// The learned FKD (ONNX file).
    Fkd(PathBuf),
    /// The kinematic bicycle (the ablation: what learning buys).
    Bicycle,
    /// The simulator's true dynamics (the bound on any model; only meaningful on the simulated car).
    Oracle,
}

/// A controller.
#[derive(Debug, Clone, PartialEq)]
pub enum Controller {
    /// The paper's optimizer over a model.
    Optim(ModelKind),
    /// The paper's baseline: the learned inverse model (ONNX file) fed the desired states.
    Ikd(PathBuf),
    /// The IKD fed pure pursuit's desired states from where the car is (the practitioner's IKD).
    IkdPursuit(PathBuf),
    /// The field's everyday controller.
    PurePursuit,
}

/// The controller names accepted on command lines and in `[task] controller`.
pub const CONTROLLER_NAMES: [&str; 6] =
    ["optim-fkd", "optim-bicycle", "optim-oracle", "ikd", "ikd-pursuit", "pure-pursuit"];

impl Controller {
    /// From a name of [`CONTROLLER_NAMES`], with the model files to use for the learned ones.
    pub fn parse(name: &str, fkd_model: &FsPath, ikd_model: &FsPath) -> Result<Self, PlanError> {
        Ok(match name {
            "optim-fkd" => Controller::Optim(ModelKind::Fkd(fkd_model.to_path_buf())),
            "optim-bicycle" => Controller::Optim(ModelKind::Bicycle),
            "optim-oracle" => Controller::Optim(ModelKind::Oracle),
            "ikd" => Controller::Ikd(ikd_model.to_path_buf()),
            "ikd-pursuit" => Controller::IkdPursuit(ikd_model.to_path_buf()),
            "pure-pursuit" => Controller::PurePursuit,
            other => {
                return Err(PlanError::Config(format!(
                    "unknown controller `{other}`: expected one of {}",
                    CONTROLLER_NAMES.join(", ")
                )))
            }
        })
    }

    pub fn name(&self) -> &'static str {
        match self {
            Controller::Optim(ModelKind::Fkd(_)) => "optim-fkd",
            Controller::Optim(ModelKind::Bicycle) => "optim-bicycle",
            Controller::Optim(ModelKind::Oracle) => "optim-oracle",
            Controller::Ikd(_) => "ikd",
            Controller::IkdPursuit(_) => "ikd-pursuit",
            Controller::PurePursuit => "pure-pursuit",
        }
    }
}

/// What to do.
#[derive(Debug, Clone)]
pub enum Task {
    /// Follow the path at the speed (where the path has no speed column).
    Follow { path: Path, speed_mps: f64 },
    /// Reach the goal pose at rest in minimum time (optimal connectivity, paper eq. 9).
    Reach { x: f64, y: f64, theta: f64 },
}

/// `[task]`: the process's defaults.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    pub controller: String,
    /// `"follow"` or `"reach"`.
    pub kind: String,
    pub path: String,
    pub speed_mps: f64,
    /// Follow: laps after which the car is brought to rest (0 = never).
    pub laps: u32,
    /// Reach: x, y, theta of the goal.
    pub goal: [f64; 3],
    pub fkd_model: String,
    pub ikd_model: String,
}

/// A file named in the configuration or on the command line: as given when it exists (relative to the
/// working directory), else relative to the repository the binary was built in (so `paths/figure8.csv`
/// and `models/fkd.onnx` work from anywhere on the machine that built it).
pub fn resolve_file(name: &str) -> PathBuf {
    let p = PathBuf::from(name);
    if p.is_absolute() || p.exists() {
        return p;
    }
    let repo = FsPath::new(env!("CARGO_MANIFEST_DIR")).parent().map(|r| r.join(name));
    match repo {
        Some(r) if r.exists() => r,
        _ => p,
    }
}

/// Step of the resampled paths the planners follow [m].
pub const PATH_STEP_M: f64 = 0.05;

/// Loads a path CSV (errors name the file and the problem).
pub fn load_path(file: &FsPath) -> Result<Path, PlanError> {
    Path::from_csv(file, PATH_STEP_M).map_err(|e| PlanError::Config(e.to_string()))
}

fn section<T: serde::de::DeserializeOwned>(cfg: &ConfigFile, name: &str) -> Result<T, PlanError> {
    cfg.section(name).map_err(|e| PlanError::Config(e.to_string()))
}

/// The control step of the configured executor [s].
pub fn tau_s(cfg: &ConfigFile) -> Result<f64, PlanError> {
    let ex: ExecutorConfig = section(cfg, "executor")?;
    Ok(1.0 / ex.rate_hz)
}

/// The model of `kind` (the oracle from `[sim]`, `[executor]`, `[calibration]` of `cfg`).
pub fn build_model(cfg: &ConfigFile, kind: &ModelKind) -> Result<Box<dyn ForwardModel + Send>, PlanError> {
    let tau = tau_s(cfg)?;
    Ok(match kind {
        ModelKind::Fkd(file) => Box::new(OnnxFkd::load(file)?),
        ModelKind::Bicycle => {
            let o = OptimizerConfig::from_config(cfg).map_err(|e| PlanError::Config(e.to_string()))?;
            Box::new(KinematicBicycle::new(tau, o.limits.wheelbase_m, o.limits.max_steer_rad))
        }
        ModelKind::Oracle => Box::new(SimOracle::from_config(cfg, tau).map_err(PlanError::Config)?),
    })
}

/// The planner of `controller` for `task`, configured by `cfg`.
pub fn build_planner(cfg: &ConfigFile, controller: &Controller, task: &Task) -> Result<Box<dyn Planner>, PlanError> {
    let ex: ExecutorConfig = section(cfg, "executor")?;
    let cal: Calibration = section(cfg, "calibration")?;
    cal.validate().map_err(|e| PlanError::Config(e.to_string()))?;
    let limits = ControlLimits::new(&ex, &cal);
    let tau = 1.0 / ex.rate_hz;
    match (controller, task) {
        (Controller::Optim(kind), task) => {
            let o = OptimizerConfig::from_config(cfg).map_err(|e| PlanError::Config(e.to_string()))?;
            let model = build_model(cfg, kind)?;
            Ok(match task {
                Task::Follow { path, speed_mps } => Box::new(PathFollower::new(model, path.clone(), *speed_mps, &o)?),
                Task::Reach { x, y, theta } => Box::new(Connector::new(model, Goal::at_rest(*x, *y, *theta), &o)?),
            })
        }
        (Controller::PurePursuit, Task::Follow { path, speed_mps }) => {
            let pc: PurePursuitConfig = section(cfg, "pure_pursuit")?;
            Ok(Box::new(PurePursuit::new(path.clone(), *speed_mps, pc, limits, tau)?))
        }
        (Controller::Ikd(model), Task::Follow { path, speed_mps }) => {
            let ic: IkdConfig = section(cfg, "ikd")?;
            Ok(Box::new(IkdFollower::load(model, path.clone(), *speed_mps, ic, limits)?))
        }
        (Controller::IkdPursuit(model), Task::Follow { path, speed_mps }) => {
            let ic: IkdConfig = section(cfg, "ikd")?;
            let pc: PurePursuitConfig = section(cfg, "pure_pursuit")?;
            let pp = PurePursuit::new(path.clone(), *speed_mps, pc, limits, tau)?;
            Ok(Box::new(IkdFollower::load(model, path.clone(), *speed_mps, ic, limits)?.with_pursuit(pp)))
        }
        (c, Task::Reach { .. }) => Err(PlanError::Config(format!(
            "controller `{}` follows paths; reaching a goal needs an optimizer (optim-fkd, optim-bicycle, \
             optim-oracle) — or give `{}` a racing line to follow with --path",
            c.name(),
            c.name()
        ))),
    }
}

impl FromStr for ModelKind {
    type Err = PlanError;
    fn from_str(s: &str) -> Result<Self, PlanError> {
        match s {
            "bicycle" => Ok(ModelKind::Bicycle),
            "oracle" => Ok(ModelKind::Oracle),
            other => Ok(ModelKind::Fkd(resolve_file(other))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_list_the_known_ones() {
        let (f, i) = (FsPath::new("f.onnx"), FsPath::new("i.onnx"));
        for n in CONTROLLER_NAMES {
            assert_eq!(Controller::parse(n, f, i).unwrap().name(), n);
        }
        let e = Controller::parse("mpc", f, i).unwrap_err().to_string();
        assert!(e.contains("`mpc`") && e.contains("pure-pursuit"), "{e}");
    }

    #[test]
    fn every_controller_builds_from_the_default_config_and_baselines_refuse_goals() {
        let cfg = ConfigFile::builtin();
        let t: TaskConfig = cfg.section("task").unwrap();
        let path = load_path(&resolve_file(&t.path)).unwrap();
        let follow = Task::Follow { path, speed_mps: t.speed_mps };
        for c in [Controller::Optim(ModelKind::Bicycle), Controller::Optim(ModelKind::Oracle), Controller::PurePursuit]
        {
            let p = build_planner(&cfg, &c, &follow).unwrap();
            assert!(!p.name().is_empty());
        }
        let reach = Task::Reach { x: -5.0, y: 0.0, theta: 4.712 };
        assert!(build_planner(&cfg, &Controller::Optim(ModelKind::Bicycle), &reach).is_ok());
        let e = build_planner(&cfg, &Controller::PurePursuit, &reach).err().unwrap().to_string();
        assert!(e.contains("pure-pursuit") && e.contains("optim-fkd"), "{e}");
        let e = build_planner(&cfg, &Controller::Optim(ModelKind::Fkd("/nonexistent/fkd.onnx".into())), &follow)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("/nonexistent/fkd.onnx"), "{e}");
    }
}
