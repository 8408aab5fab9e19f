//! Closed loop: the simulated plant (fkd-sim behind the executor's mapping) driven by `Connector` from
//! (0, 0, π/2) at rest to (−5, 0, 3π/2) at rest — a left U-turn.

mod common;

use std::f64::consts::PI;

use common::*;
use fkd_learn::model::KinematicBicycle;
use fkd_optimizer::connect::wrap_angle;
use fkd_optimizer::{Connector, Goal, OptimizerConfig, PlanStatus, Planner};

fn u_turn(plan_every: usize) {
    let cfg = OptimizerConfig::defaults();
    let model = KinematicBicycle::new(TAU, cfg.limits.wheelbase_m, cfg.limits.max_steer_rad);
    u_turn_with(Box::new(model), &cfg, plan_every);
}

fn u_turn_with(model: Box<dyn fkd_optimizer::ForwardModel + Send>, cfg: &OptimizerConfig, plan_every: usize) {
    let goal = Goal::at_rest(-5.0, 0.0, 3.0 * PI / 2.0);
    let mut c = Connector::new(model, goal, cfg).unwrap();
    let mut car = car_at(0.0, 0.0, PI / 2.0);
    let tr = run(&mut c, &mut car, (14.0 / TAU) as usize, plan_every);
    let mean_ms = tr.plan_ms.iter().sum::<f64>() / tr.plan_ms.len().max(1) as f64;
    let max_ms = tr.plan_ms.iter().cloned().fold(0.0, f64::max);
    let end = *tr.states.last().unwrap();
    let d = (end.x - goal.x).hypot(end.y - goal.y);
    let dh = wrap_angle(end.theta - goal.theta);
    let done_s = tr.done_at.map(|k| k as f64 * TAU);
    let it = tr.iterations.iter().map(|&i| i as f64).sum::<f64>() / tr.iterations.len() as f64;
    let turned = end.theta - PI / 2.0;
    let min_x = tr.states.iter().map(|s| s.x).fold(f64::INFINITY, f64::min);
    eprintln!(
        "connect every {plan_every} periods: end {end:?}; distance {d:.3} m, heading error {dh:.3} rad, turned \
         {turned:.2} rad, done at {done_s:?} s, {} plans, mean iterations per plan {it:.1}, min x {min_x:.2}; driving plans {} took mean {mean_ms:.1} ms, max {max_ms:.1} ms (this build)",
        tr.plans,
        tr.plan_ms.len()
    );
    assert!(done_s.is_some(), "never done");
    assert!(d < 0.2, "distance to the goal {d}");
    assert!(dh.abs() < 0.2, "heading error {dh}");
    assert!(end.vx.abs() < 0.02 && end.omega.abs() < 0.02, "not at rest: {end:?}");
    // The natural manoeuvre: a left U-turn (heading +π), not a right turn of −π or a loop.
    assert!((turned - PI).abs() < 0.3, "turned {turned}");
    // Done is kept while at rest.
    let k = tr.done_at.unwrap();
    assert!(tr.controls[k..].iter().all(|u| u.v == 0.0 && u.omega == 0.0));
    assert!(c.is_done());
    let mut plan = fkd_optimizer::Plan::new();
    let hist = [end; fkd_optimizer::HISTORY];
    c.plan(&hist, 99_000_000_000, &mut plan).unwrap();
    assert_eq!(plan.status, PlanStatus::Done);
    assert!(plan.controls.iter().all(|u| *u == Default::default()) && !plan.controls.is_empty());
}

#[test]
fn bicycle_connector_makes_the_u_turn_replanning_at_10_hz() {
    u_turn(2);
}

#[test]
fn bicycle_connector_makes_the_u_turn_replanning_at_5_hz() {
    u_turn(4);
}

/// The learned FKD: `models/fkd.onnx` of the repository (or `$FKD_TEST_MODEL`); skipped without one.
#[test]
fn fkd_connector_makes_the_u_turn() {
    if let Some((m, _)) = test_fkd() {
        u_turn_with(Box::new(m), &OptimizerConfig::defaults(), 4);
    }
}
