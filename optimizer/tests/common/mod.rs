//! A small deterministic closed loop for the optimizer's tests: the simulated plant behind the executor's
//! mapping (`SimCar`), the planner called every `plan_every` control periods with the true state history
//! (no latency, no noise), the control of the current slot applied.

#![allow(dead_code)]

use std::path::PathBuf;

use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::geometry::Path;
use fkd_common::{Control, State};
use fkd_executor::core::ExecutorConfig;
use fkd_optimizer::{Plan, PlanStatus, Planner, SimCar, HISTORY};
use fkd_sim::SimParams;

pub const TAU: f64 = 0.05;
pub const TAU_NS: u64 = 50_000_000;

pub fn repo_file(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

/// The learned FKD for the closed-loop tests: `models/fkd.onnx` of the repository (or `$FKD_TEST_MODEL`);
/// the model and its file, or `None` (the test is skipped, and says why) without one or when it does not load.
pub fn test_fkd() -> Option<(fkd_learn::onnx_model::OnnxFkd, PathBuf)> {
    let file = std::env::var_os("FKD_TEST_MODEL").map(PathBuf::from).unwrap_or_else(|| repo_file("models/fkd.onnx"));
    if !file.is_file() {
        eprintln!("skipped: no trained model at {} (set FKD_TEST_MODEL to use another)", file.display());
        return None;
    }
    match fkd_learn::onnx_model::OnnxFkd::load(&file) {
        Ok(m) => Some((m, file)),
        Err(e) => {
            eprintln!("skipped: {e}");
            None
        }
    }
}

pub fn figure8() -> Path {
    Path::from_csv(&repo_file("paths/figure8.csv"), 0.05).expect("paths/figure8.csv")
}

/// A car at rest at `(x, y, theta)`.
pub fn car_at(x: f64, y: f64, theta: f64) -> SimCar {
    let cfg = ConfigFile::builtin();
    let mut p = SimParams::from_config(&cfg).unwrap();
    p.initial_x = x;
    p.initial_y = y;
    p.initial_theta = theta;
    let e: ExecutorConfig = cfg.section("executor").unwrap();
    let c: Calibration = cfg.section("calibration").unwrap();
    SimCar::new(&p, e, c, TAU)
}

pub struct Trace {
    pub states: Vec<State>,
    pub plans: usize,
    pub iterations: Vec<u32>,
    pub done_at: Option<usize>,
    pub controls: Vec<Control>,
    /// Wall time of each plan that was not Done [ms] (this build, this machine: not a benchmark).
    pub plan_ms: Vec<f64>,
}

/// Runs `steps` control periods; the planner is asked every `plan_every` periods.
pub fn run(planner: &mut dyn Planner, car: &mut SimCar, steps: usize, plan_every: usize) -> Trace {
    let mut hist = [car.state(); HISTORY];
    let mut plan = Plan::new();
    let mut active: Option<(usize, Plan)> = None;
    let mut tr =
        Trace { states: vec![], plans: 0, iterations: vec![], done_at: None, controls: vec![], plan_ms: vec![] };
    for k in 0..steps {
        let t = 1_000_000_000 + k as u64 * TAU_NS;
        if k % plan_every == 0 {
            let t0 = std::time::Instant::now();
            planner.plan(&hist, t, &mut plan).expect("plan");
            if plan.status != PlanStatus::Done {
                tr.plan_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            tr.plans += 1;
            tr.iterations.push(plan.iterations);
            if plan.status == PlanStatus::Done && tr.done_at.is_none() {
                tr.done_at = Some(k);
            }
            active = Some((k, plan.clone()));
        }
        let c = match &active {
            Some((k0, p)) => p.controls.get(k - k0).copied().unwrap_or_default(),
            None => Control::default(),
        };
        tr.controls.push(c);
        car.step(c);
        hist.copy_within(1.., 0);
        hist[HISTORY - 1] = car.state();
        tr.states.push(car.state());
    }
    tr
}
