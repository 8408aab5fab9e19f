//! Closed-loop runs: a controller follows a path in the planner lockstep for a number of laps, and the run's
//! lap metrics. What `fkd-lockstep` and the closed-loop tests run; the experiment harness reuses it.

use std::path::Path as FsPath;

use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::geometry::{distance_to_polyline, Localizer, Path};
use fkd_common::record::{Header, Writer};
use fkd_executor::core::ExecutorConfig;
use fkd_optimizer::baselines::ControlLimits;
use fkd_optimizer::controller::Task;
use fkd_optimizer::Planner;

use crate::lockstep::{start_on_path, Lockstep, LockstepError, LockstepStats, Trace};
use crate::metrics::{lap_metrics, Pose, RunMetrics};

/// The controllers (the optimizer's factory, `fkd_optimizer::controller`: the same names and planners as the
/// `fkd-optimizer` process).
pub use fkd_optimizer::controller::{Controller, ModelKind};

/// Whether `c` is the paper's optimizer over some model.
pub fn is_optimizer(c: &Controller) -> bool {
    matches!(c, Controller::Optim(_))
}

/// The control limits of the configured executor and calibration.
pub fn limits(cfg: &ConfigFile) -> Result<ControlLimits, LockstepError> {
    let ex: ExecutorConfig = cfg.section("executor")?;
    let cal: Calibration = cfg.section("calibration")?;
    Ok(ControlLimits::new(&ex, &cal))
}

fn plan_err(e: fkd_optimizer::PlanError) -> LockstepError {
    LockstepError::Param(e.to_string())
}

/// The planner for `controller` following `path` at `speed_mps` (or the path's speed column), from the
/// configuration (`[pure_pursuit]`, `[ikd]`, `[optimizer]`, the oracle from `[sim]`).
pub fn build_planner(
    cfg: &ConfigFile,
    controller: &Controller,
    path: &Path,
    speed_mps: f64,
) -> Result<Box<dyn Planner>, LockstepError> {
    let task = Task::Follow { path: path.clone(), speed_mps };
    fkd_optimizer::controller::build_planner(cfg, controller, &task).map_err(plan_err)
}

/// The planner for `controller` reaching `(x, y, theta)` at rest (optimal connectivity; optimizers only).
pub fn build_reach_planner(
    cfg: &ConfigFile,
    controller: &Controller,
    goal: (f64, f64, f64),
) -> Result<Box<dyn Planner>, LockstepError> {
    let task = Task::Reach { x: goal.0, y: goal.1, theta: goal.2 };
    fkd_optimizer::controller::build_planner(cfg, controller, &task).map_err(plan_err)
}

/// A finished closed-loop run.
pub struct LapRun {
    pub trace: Trace,
    pub metrics: RunMetrics,
    pub stats: LockstepStats,
    /// The driver's last planner error, if any.
    pub last_error: Option<String>,
    /// The wall-clock time of every solve [s].
    pub solve_times_s: Vec<f64>,
    /// The run stopped early because the car left the path by more than 1 m.
    pub aborted: bool,
}

/// Runs `planner` on `path` from the path's start (`[sim] initial_*` are set to it) until `laps` laps are
/// driven, `max_s` seconds of simulated time have passed, or the car is more than 1 m from the path (a failed
/// run: it stops there, `aborted`), and measures the laps. With `record`, every stream of the run is also
/// written to that file in fkd-record's format (on-policy training data: the states the planner's own plans
/// lead to).
pub fn run_laps(
    cfg: &ConfigFile,
    planner: Box<dyn Planner>,
    path: &Path,
    laps: usize,
    max_s: f64,
    record: Option<&FsPath>,
) -> Result<LapRun, LockstepError> {
    let mut cfg = cfg.clone();
    start_on_path(&mut cfg, path)?;
    let start_ns = 1_000_000_000;
    let mut sys = Lockstep::with_planner(&cfg, start_ns, planner)?;
    let mut writer = match record {
        Some(f) => {
            let writer = format!("fkd-eval {} (lockstep, simulated time)", env!("CARGO_PKG_VERSION"));
            // No services in the lockstep: the prefix field says so.
            let header = Header::new(writer, "lockstep".into(), cfg.to_toml(), start_ns);
            Some(Writer::create(f, &header)?)
        }
        None => None,
    };
    let mut trace = Trace::default();
    let goal = if path.closed { laps as f64 * path.length } else { path.s[path.len() - 1] - 0.05 };
    let mut loc = Localizer::new(1.0, 2.0);
    let (mut seen, mut p0) = (0, None);
    let pts = path.points();
    let mut t = 0.0;
    let mut aborted = false;
    while t < max_s && !aborted {
        sys.run(0.25, &mut (&mut trace, &mut writer))?;
        t += 0.25;
        let mut progress = 0.0;
        for g in &trace.truth[seen..] {
            let l = loc.locate(path, g.state.x, g.state.y, g.state.theta);
            progress = l.progress - *p0.get_or_insert(l.progress);
            aborted |= distance_to_polyline((g.state.x, g.state.y), &pts, path.closed) > FAIL_DISTANCE_M;
        }
        seen = trace.truth.len();
        if progress >= goal + 0.05 {
            break;
        }
    }
    let poses: Vec<Pose> = trace.truth.iter().map(Pose::from).collect();
    let metrics = lap_metrics(path, &poses, FAIL_DISTANCE_M, Localizer::new(1.0, 2.0));
    let (last_error, solve_times_s) = planner_outcome(&sys);
    Ok(LapRun { trace, metrics, stats: sys.stats(), last_error, solve_times_s, aborted })
}

/// A run that leaves the path by more than this has failed [m].
pub const FAIL_DISTANCE_M: f64 = 1.0;

/// The planner driver's last error and solve times.
pub fn planner_outcome(sys: &Lockstep) -> (Option<String>, Vec<f64>) {
    match sys.driver() {
        crate::lockstep::Driver::Planner(d) => (d.last_error().map(str::to_string), d.solve_times_s().to_vec()),
        _ => (None, Vec::new()),
    }
}

/// Reads a path file at the evaluation step (0.05 m).
pub fn load_path(file: &FsPath) -> Result<Path, LockstepError> {
    Path::from_csv(file, 0.05).map_err(|e| LockstepError::Param(e.to_string()))
}

/// The truth trace as CSV: `t_s,x,y,theta,vx,vy,omega,steer,erpm` (time from the trace's start).
pub fn truth_csv(trace: &Trace) -> String {
    let mut s = String::from("t_s,x,y,theta,vx,vy,omega,steer,erpm\n");
    let t0 = trace.truth.first().map_or(0, |g| g.t_ns);
    for g in &trace.truth {
        let st = &g.state;
        s.push_str(&format!(
            "{:.3},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4},{:.4},{:.0}\n",
            (g.t_ns - t0) as f64 * 1e-9,
            st.x,
            st.y,
            st.theta,
            st.vx,
            st.vy,
            st.omega,
            g.steer,
            g.erpm
        ));
    }
    s
}
