//! `fkd-optimizer`: the newest states in, control plans out, as fast as the planner solves.

use std::path::PathBuf;
use std::sync::atomic::Ordering;

use clap::Parser;
use fkd_common::cli::{exit_on_error, parse_pose, shutdown_flag, SystemArgs};
use fkd_common::clock::{s_to_ns, Clock, MonotonicClock};
use fkd_common::ipc::{self, Pub, Sub};
use fkd_common::producer::ProducerGate;
use fkd_common::{Actuation, ControlPlan, ControlQueue, State, StateEstimate};
use fkd_optimizer::commit::Commitment;
use fkd_optimizer::config::OptimizerConfig;
use fkd_optimizer::controller::{build_planner, load_path, resolve_file, Controller, Task, TaskConfig};
use fkd_optimizer::correction::Hindcast;
use fkd_optimizer::history::StateHistory;
use fkd_optimizer::plan_message::control_plan;
use fkd_optimizer::runner::{LapWatch, SolveTimes};
use fkd_optimizer::{Plan, PlanStatus, HISTORY};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-optimizer",
    version,
    about = "Optimizer: <prefix>/state -> <prefix>/plan (non-linear least squares over the learned FKD, or a baseline)",
    long_about = "Optimizer. Keeps the newest state estimates from <prefix>/state, resamples the last 0.5 s at tau \
(ending at the newest estimate, the origin state xi), and plans from it: path following (paper eq. 7: the \
states the model predicts for the controls against the reference along the path at the desired speed) or \
optimal connectivity (eq. 9: reach a goal pose at rest in minimum time). Publishes each plan on <prefix>/plan \
with the origin state's measurement time, the predicted states, cost, iterations and solve time; fkd-updater \
turns it into the executor's queue. It also reads <prefix>/actuation and <prefix>/queue: the controls the \
executor sends before a new plan can reach it are committed, the model is rolled out through them and only \
the steps after them are optimized ([optimizer.commit]). A non-finite state or model output publishes nothing (the error is \
counted and logged) and the executor's watchdog stops the car. Without flags the task comes from [task]."
)]
struct Args {
    #[command(flatten)]
    sys: SystemArgs,
    /// Follow this path (CSV: x,y[,v]); default [task] path.
    #[arg(long, value_name = "FILE", conflicts_with = "goal")]
    path: Option<String>,
    /// Desired speed on the path [m/s] (where the path has no speed column); default [task] speed_mps.
    #[arg(long, value_name = "V")]
    speed: Option<f64>,
    /// Reach this pose at rest in minimum time: X,Y,THETA (m, m, rad).
    #[arg(long, value_name = "X,Y,THETA", allow_hyphen_values = true)]
    goal: Option<String>,
    /// optim-fkd | optim-bicycle | optim-oracle | ikd | pure-pursuit; default [task] controller.
    #[arg(long)]
    controller: Option<String>,
    /// The FKD model file (optim-fkd); default [task] fkd_model.
    #[arg(long, value_name = "FILE")]
    model: Option<String>,
    /// The IKD model file (ikd); default [task] ikd_model.
    #[arg(long, value_name = "FILE")]
    ikd_model: Option<String>,
    /// Following: bring the car to rest after this many laps (0 = never); default [task] laps.
    #[arg(long)]
    laps: Option<u32>,
}

/// The executor's hand-over time on `queue` (`[executor] max_queue_age_s`), so the optimizer commits the
/// queue of the producer the executor follows.
#[derive(serde::Deserialize)]
struct ExecutorHandover {
    max_queue_age_s: f64,
}

fn main() {
    exit_on_error("fkd-optimizer", run(Args::parse()));
}

fn run(a: Args) -> Result<(), Box<dyn std::error::Error>> {
    let (cfg, prefix) = a.sys.load()?;
    let t: TaskConfig = cfg.section("task")?;
    let name = a.controller.clone().unwrap_or(t.controller.clone());
    let fkd_model = resolve_file(a.model.as_deref().unwrap_or(&t.fkd_model));
    let ikd_model = resolve_file(a.ikd_model.as_deref().unwrap_or(&t.ikd_model));
    let controller = Controller::parse(&name, &fkd_model, &ikd_model)?;
    let goal = match (&a.goal, &a.path) {
        (Some(g), _) => Some(parse_pose(g).map_err(|e| format!("--goal {e}"))?),
        (None, Some(_)) => None,
        (None, None) => match t.kind.as_str() {
            "reach" => Some((t.goal[0], t.goal[1], t.goal[2])),
            "follow" => None,
            other => return Err(format!("[task] kind = \"{other}\": expected \"follow\" or \"reach\"").into()),
        },
    };
    let task = match goal {
        Some((x, y, theta)) => Task::Reach { x, y, theta },
        None => {
            let file: PathBuf = resolve_file(a.path.as_deref().unwrap_or(&t.path));
            Task::Follow { path: load_path(&file)?, speed_mps: a.speed.unwrap_or(t.speed_mps) }
        }
    };
    let laps = a.laps.unwrap_or(t.laps);
    let mut planner = build_planner(&cfg, &controller, &task)?;
    let tau_ns = s_to_ns(planner.tau_s());
    let mut laps_watch = match &task {
        Task::Follow { path, .. } if laps > 0 => Some(LapWatch::new(path.clone(), laps)),
        _ => None,
    };

    let stop = shutdown_flag()?;
    let node = ipc::node("fkd-optimizer", &prefix)?;
    let states: Sub<StateEstimate> = Sub::new(&node, &prefix, &ipc::STATE)?;
    let plan_pub: Pub<ControlPlan> = Pub::new(&node, &prefix, &ipc::PLAN)?;
    let actuations: Sub<Actuation> = Sub::new(&node, &prefix, &ipc::ACTUATION)?;
    let queues: Sub<ControlQueue> = Sub::new(&node, &prefix, &ipc::QUEUE)?;
    let commit_cfg = OptimizerConfig::from_config(&cfg)?.commit;
    let mut commitment = Commitment::new(tau_ns, s_to_ns(commit_cfg.max_actuation_age_s));
    let handover: ExecutorHandover = cfg.section("executor")?;
    let mut queue_gate = ProducerGate::new(s_to_ns(handover.max_queue_age_s));
    let mut committed = Vec::with_capacity(fkd_common::MAX_STEPS);
    let mut past = [fkd_common::Control::default(); HISTORY];
    let mut hindcast = Hindcast::new();
    let clock = MonotonicClock;
    let what = match &task {
        Task::Follow { path, speed_mps } => {
            format!(
                "follow a {:.1} m path at {speed_mps} m/s{}",
                path.length,
                if laps > 0 { format!(" for {laps} laps") } else { String::new() }
            )
        }
        Task::Reach { x, y, theta } => format!("reach ({x}, {y}, {theta} rad) at rest"),
    };
    eprintln!(
        "fkd-optimizer: {} ({}): {what}; {} -> {}",
        controller.name(),
        planner.name(),
        states.service(),
        plan_pub.service()
    );

    // 2 s of estimates at 200 Hz; a gap over 0.1 s breaks the history (the planner waits for it to fill).
    let mut history = StateHistory::new(400, 100_000_000);
    let mut hist = [State::default(); HISTORY];
    let mut plan = Plan::new();
    let mut latest: Option<StateEstimate> = None;
    let mut planned_seq = None;
    let mut seq = 0u64;
    // Reach: the first plan's time and the plans since, for the "at the goal" line (replan rate).
    let reaching = matches!(task, Task::Reach { .. });
    let (mut reach_t0, mut reach_plans, mut at_goal) = (None, 0u64, false);
    let mut times = SolveTimes::new();
    let (mut errors, mut waits, mut sent) = (0u64, 0u64, 0u64);
    let mut resting = false;
    while !stop.load(Ordering::Relaxed) {
        loop {
            match states.recv() {
                Ok(Some(e)) => {
                    if history.push(&e) {
                        latest = Some(e);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    errors += 1;
                    if errors.is_power_of_two() {
                        eprintln!("fkd-optimizer: warning: {e} ({errors} errors so far)");
                    }
                    break;
                }
            }
        }
        while let Ok(Some(a)) = actuations.recv() {
            commitment.on_actuation(&a);
        }
        // The queue in force is the one the executor follows: the same gate over the same publishers.
        let mut newest = None;
        while let Ok(Some((q, from))) = queues.recv_from() {
            if queue_gate.admit(from, fkd_common::queue_source::rank(q.source), clock.now_ns()).accepted() {
                newest = Some(q);
            }
        }
        if let Some(q) = newest {
            commitment.on_queue(&q);
        }
        let Some(origin) = latest.filter(|e| Some(e.seq) != planned_seq) else {
            // Nothing new: sleep on the state topic's event until the estimator publishes (at most 100 ms: the
            // shutdown flag).
            if let Err(e) = states.wait(std::time::Duration::from_millis(100)) {
                errors += 1;
                if errors.is_power_of_two() {
                    eprintln!("fkd-optimizer: warning: {e} ({errors} errors so far)");
                }
                clock.sleep_until(clock.now_ns() + 1_000_000);
            }
            continue;
        };
        planned_seq = Some(origin.seq);
        let t_origin = match history.resample(tau_ns, &mut hist) {
            Ok(t) => t,
            Err(e) => {
                waits += 1;
                if waits.is_power_of_two() {
                    eprintln!("fkd-optimizer: waiting for state history: {e} ({waits} times)");
                }
                continue;
            }
        };
        let t0 = clock.now_ns();
        if !resting {
            committed.clear();
            if commit_cfg.enabled {
                let arrive = t0 + times.recent_max_ns(8) + s_to_ns(commit_cfg.arrival_margin_s);
                commitment.committed(t_origin, arrive, commit_cfg.max_steps, &mut committed);
            }
            let known = commitment.past(t_origin, &mut past);
            planner.commit(known.then_some(&past), &committed);
            // Only a planner that corrects its model hindcasts (the default is off: no work then).
            if planner.correction().is_some() && hindcast.fill(&history, &commitment, tau_ns) {
                planner.observe(&hindcast);
            }
        }
        let r = if resting { Ok(rest_plan(&mut plan, &hist)) } else { planner.plan(&hist, t_origin, &mut plan) };
        let solve_ns = clock.now_ns() - t0;
        match r {
            Ok(()) => {
                times.push(solve_ns);
                if let Some(w) = laps_watch.as_mut() {
                    if !resting && w.update(&hist[HISTORY - 1]) {
                        resting = true;
                        eprintln!("fkd-optimizer: {laps} laps driven: bringing the car to rest");
                        rest_plan(&mut plan, &hist);
                    }
                }
                if reaching && !resting {
                    let now = clock.now_ns();
                    let t0 = *reach_t0.get_or_insert(now);
                    reach_plans += 1;
                    let done = plan.status == PlanStatus::Done;
                    if done && !at_goal {
                        let s = (now - t0) as f64 * 1e-9;
                        let (p50, p99, max) = times.summary_ms();
                        eprintln!(
                            "fkd-optimizer: at the goal {s:.2} s after the first plan: {reach_plans} plans, {:.1} \
                             replans/s; solve p50 {p50:.2} ms, p99 {p99:.2} ms, max {max:.2} ms",
                            (reach_plans - 1) as f64 / s.max(1e-9)
                        );
                    }
                    at_goal = done;
                }
                seq += 1;
                let m = control_plan(&plan, seq, clock.now_ns(), &origin, t_origin, tau_ns, solve_ns);
                match plan_pub.send(&m) {
                    Ok(()) => sent += 1,
                    Err(e) => eprintln!("fkd-optimizer: warning: cannot publish plan {seq}: {e}"),
                }
            }
            Err(e) => {
                errors += 1;
                if errors.is_power_of_two() {
                    eprintln!("fkd-optimizer: error: no plan published: {e} ({errors} errors so far)");
                }
            }
        }
    }
    if let Some((g, n)) = planner.correction() {
        eprintln!(
            "fkd-optimizer: model correction after {n} hindcasts: along {:+.4}, course {:+.4}, heading {:+.4}",
            g.along, g.course, g.heading
        );
    }
    let (p50, p99, max) = times.summary_ms();
    eprintln!(
        "fkd-optimizer: stopped: {sent} plans published, {errors} errors, {waits} waits for history; solve time \
         p50 {p50:.2} ms, p99 {p99:.2} ms, max {max:.2} ms (last {} plans)",
        times.len()
    );
    Ok(())
}

/// A plan that brings the car to rest and holds it (the laps are driven).
fn rest_plan(plan: &mut Plan, hist: &[State; HISTORY]) {
    plan.clear();
    let s = hist[HISTORY - 1];
    for _ in 0..20 {
        plan.controls.push(fkd_common::Control { v: 0.0, omega: 0.0 });
        plan.predicted.push(State { vx: 0.0, vy: 0.0, omega: 0.0, ..s });
    }
    plan.status = PlanStatus::Done;
}
