//! A [`Plan`] as the `ControlPlan` message the optimizer publishes (the live process and the lockstep run
//! build it the same way, with the same provenance).

use fkd_common::{ControlPlan, StateEstimate, MAX_STEPS};

use crate::Plan;

/// The message for `plan`, planned from the origin state estimate `origin` (its `seq` and publish time are the
/// provenance; `t_origin_ns` is the time the history's newest state is valid for), published at `t_pub_ns`
/// after a solve of `solve_ns`. At most [`MAX_STEPS`] controls are carried.
///
/// `status`: [`crate::PlanStatus`] as its `u32` (`fkd_common::plan_status`: 0 converged / ok, 1 iteration
/// limit, 3 done).
pub fn control_plan(
    plan: &Plan,
    seq: u64,
    t_pub_ns: u64,
    origin: &StateEstimate,
    t_origin_ns: u64,
    dt_ns: u64,
    solve_ns: u64,
) -> ControlPlan {
    let n = plan.controls.len().min(MAX_STEPS);
    let mut m = ControlPlan {
        seq,
        t_pub_ns,
        src_seq: origin.seq,
        src_t_ns: origin.t_pub_ns,
        t_origin_ns,
        dt_ns,
        len: n as u32,
        status: plan.status as u32,
        iterations: plan.iterations,
        cost: plan.cost,
        solve_ns,
        ..Default::default()
    };
    m.controls[..n].copy_from_slice(&plan.controls[..n]);
    let np = plan.predicted.len().min(n);
    m.predicted[..np].copy_from_slice(&plan.predicted[..np]);
    m
}
