//! The paper's optimizer as a controller of the harness: the path follower (eq. 7) and the connector (eq. 9)
//! over the learned FKD, the kinematic bicycle or the simulator oracle.

use fkd_common::geometry::Path;
use fkd_optimizer::Planner;

use crate::closed_loop::Controller;
use crate::lockstep::LockstepError;
use fkd_common::config::ConfigFile;

/// A goal state at rest: x, y [m], heading [rad].
pub type GoalPose = (f64, f64, f64);

fn missing() -> LockstepError {
    LockstepError::Param("the optimizer (PathFollower, Connector) is not in this build yet".into())
}

/// The path follower over the controller's model.
pub fn path_follower(
    _cfg: &ConfigFile,
    _controller: &Controller,
    _path: &Path,
    _speed_mps: f64,
) -> Result<Box<dyn Planner>, LockstepError> {
    Err(missing())
}

/// The connector to `goal` over the controller's model.
pub fn connector(
    _cfg: &ConfigFile,
    _controller: &Controller,
    _goal: GoalPose,
) -> Result<Box<dyn Planner>, LockstepError> {
    Err(missing())
}
