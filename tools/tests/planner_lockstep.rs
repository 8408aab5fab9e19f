//! Closed-loop control in the planner lockstep: the sim, estimator, planner, updater and executor cores in
//! simulated time. Pure pursuit follows the figure 8; the run is deterministic for a seed; a planner that
//! starts failing leaves the executor's watchdog to stop the car.

use std::path::PathBuf;

use fkd_common::actuation_mode::BRAKE;
use fkd_common::config::ConfigFile;
use fkd_common::geometry::Path;
use fkd_common::State;
use fkd_executor::core::ExecutorConfig;
use fkd_optimizer::{Plan, PlanError, Planner, HISTORY};
use fkd_tools::closed_loop::{build_planner, load_path, run_laps, Controller};
use fkd_tools::lockstep::{start_on_path, Lockstep, Trace};

fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

fn figure8() -> Path {
    load_path(&repo("paths/figure8.csv")).unwrap()
}

#[test]
fn pure_pursuit_follows_the_figure8_at_2_mps() {
    let cfg = ConfigFile::builtin();
    let path = figure8();
    let planner = build_planner(&cfg, &Controller::PurePursuit, &path, 2.0).unwrap();
    let run = run_laps(&cfg, planner, &path, 1, 30.0, None).unwrap();
    let m = &run.metrics;
    eprintln!("{m:?}\n{:?}", run.stats.planner);
    assert_eq!(m.laps.len(), 1, "{m:?}");
    assert!(!m.failed);
    let lap = m.laps[0];
    // Measured with the default config (seed 1): Hausdorff 0.045 m, p95 |lateral| 0.041 m, mean 0.019 m.
    // The bound leaves room for noise and tuning changes; a lookahead that oscillates (0.5 m at 2 m/s) gives
    // 0.30 m, a localizer that jumps branches at the crossing leaves the path by metres.
    assert!(lap.hausdorff_m < 0.08, "{lap:?}");
    assert!(lap.p95_lateral_m < 0.07, "{lap:?}");
    // One lap of 22.96 m at about 2 m/s, from a standing start.
    assert!((lap.lap_time_s - 11.7).abs() < 0.5, "{lap:?}");
    let p = run.stats.planner;
    assert_eq!((p.plan_errors, p.dropped), (0, 0), "{p:?}");
    assert!(p.forwarded > 400, "{p:?}");
    // Provenance: the plan starts from a state estimate at its measurement time, 30 ms sensor latency (plus
    // up to one 5 ms sample period) and the 20 ms charged solve before its publication.
    let plan = run.trace.last_plan.as_deref().unwrap();
    let gamma = (plan.t_pub_ns - plan.t_origin_ns) as f64 * 1e-9;
    assert!((0.05 - 1e-9..=0.056).contains(&gamma), "gamma {gamma}");
    assert_eq!(plan.solve_ns, 20_000_000);
    let q = run.trace.last_queue.unwrap();
    assert_eq!((q.src_seq, q.src_t_ns), (plan.seq, plan.t_pub_ns));
    // The updater dropped the elapsed controls: the queue's first slot contains its publication time.
    assert!(q.t_start_ns <= q.t_pub_ns && q.t_pub_ns < q.t_start_ns + q.dt_ns);
}

fn run_seconds(cfg: &ConfigFile, seconds: f64) -> Trace {
    let path = figure8();
    let mut cfg = cfg.clone();
    start_on_path(&mut cfg, &path).unwrap();
    let planner = build_planner(&cfg, &Controller::PurePursuit, &path, 2.5).unwrap();
    let mut sys = Lockstep::with_planner(&cfg, 1_000_000_000, planner).unwrap();
    let mut trace = Trace::default();
    sys.run(seconds, &mut trace).unwrap();
    trace
}

#[test]
fn the_planner_lockstep_is_deterministic_for_a_seed() {
    let mut cfg = ConfigFile::builtin();
    cfg.set("sim.seed", toml::Value::Integer(11), "test").unwrap();
    let a = run_seconds(&cfg, 4.0);
    let b = run_seconds(&cfg, 4.0);
    assert_eq!(a.truth.len(), 400);
    assert!(a.truth == b.truth, "same seed, different trace");
    assert!(a.actuation == b.actuation);
    assert!(a.truth.last().unwrap().state.vx > 2.0, "the car drives");
    cfg.set("sim.seed", toml::Value::Integer(12), "test").unwrap();
    let c = run_seconds(&cfg, 4.0);
    assert!(a.truth != c.truth, "another seed, other sensor noise, another trace");
}

/// A planner with a hook called with each plan's origin time before the inner planner plans: an error from the
/// hook is the plan's error (an injected failure), or the hook just records.
struct Hooked<F: FnMut(u64) -> Result<(), PlanError>> {
    inner: Box<dyn Planner>,
    hook: F,
}

impl<F: FnMut(u64) -> Result<(), PlanError>> Planner for Hooked<F> {
    fn name(&self) -> &str {
        "hooked"
    }
    fn tau_s(&self) -> f64 {
        self.inner.tau_s()
    }
    fn plan(&mut self, history: &[State; HISTORY], t_origin_ns: u64, out: &mut Plan) -> Result<(), PlanError> {
        (self.hook)(t_origin_ns)?;
        self.inner.plan(history, t_origin_ns, out)
    }
    fn reset(&mut self) {
        self.inner.reset()
    }
}

/// As `fkd-optimizer`, the driver plans once per new estimate: a planner faster than the sensor (pure pursuit
/// with the measured latency, a 1 ms tick charged) is not asked again for the origin it just planned from.
/// (Before, it replanned every tick from the same estimate, so a fast solver replanned 5x as often in the
/// lockstep as it does live.)
#[test]
fn a_planner_faster_than_the_sensor_plans_once_per_estimate() {
    let mut cfg = ConfigFile::builtin();
    cfg.apply_str("[lockstep]\nlatency = \"measured\"\n", "test").unwrap();
    let path = figure8();
    start_on_path(&mut cfg, &path).unwrap();
    let origins = std::rc::Rc::new(std::cell::RefCell::new(Vec::new()));
    let inner = build_planner(&cfg, &Controller::PurePursuit, &path, 2.0).unwrap();
    let seen = origins.clone();
    let planner = Box::new(Hooked {
        inner,
        hook: move |t| {
            seen.borrow_mut().push(t);
            Ok(())
        },
    });
    let mut sys = Lockstep::with_planner(&cfg, 1_000_000_000, planner).unwrap();
    let mut trace = Trace::default();
    let seconds = 3.0;
    sys.run(seconds, &mut trace).unwrap();
    let o = origins.borrow();
    let sim: toml::Table = cfg.section("sim").unwrap();
    let sensor_hz = sim["sensor_hz"].as_float().unwrap();
    eprintln!("{} plans in {seconds} s at {sensor_hz} Hz estimates; {:?}", o.len(), sys.stats().planner);
    assert!(o.windows(2).all(|w| w[1] > w[0]), "a plan from the same (or an older) origin as the one before");
    // Strictly later origins: at most one plan per estimate; and none skipped: one for (nearly) every one.
    let span_s = (o[o.len() - 1] - o[0]) as f64 * 1e-9;
    assert!(span_s > 2.0, "plans from {span_s} s of the {seconds} s run");
    assert!(o.len() as f64 >= 0.95 * span_s * sensor_hz, "{} plans over {span_s} s of estimates", o.len());
    assert!(trace.truth.last().unwrap().state.vx > 1.5, "the car drives");
}

#[test]
fn a_failing_planner_leaves_the_watchdog_to_brake_and_the_car_stops() {
    let mut cfg = ConfigFile::builtin();
    let path = figure8();
    start_on_path(&mut cfg, &path).unwrap();
    let ex: ExecutorConfig = cfg.section("executor").unwrap();
    let start = 1_000_000_000;
    let fail_at = start + 4_000_000_000;
    let inner = build_planner(&cfg, &Controller::PurePursuit, &path, 2.0).unwrap();
    // Pure pursuit that fails every plan from `fail_at` on.
    let fails_later =
        move |t: u64| if t >= fail_at { Err(PlanError::Config("injected failure".into())) } else { Ok(()) };
    let planner = Box::new(Hooked { inner, hook: fails_later });
    let mut sys = Lockstep::with_planner(&cfg, start, planner).unwrap();
    let mut trace = Trace::default();
    sys.run(7.0, &mut trace).unwrap();
    let p = sys.stats().planner;
    assert!(p.plan_errors > 50, "{p:?}");
    let q = trace.last_queue.expect("queues before the failure");
    assert!(q.t_pub_ns < fail_at + 100_000_000);
    // Nobody republishes: the last queue is ignored once older than max_queue_age_s (long before its 1 s end),
    // the executor holds its last control for at most max_staleness_s after that slot, then brakes.
    let s_ns = fkd_common::clock::s_to_ns;
    let bound =
        (q.t_pub_ns + s_ns(ex.max_queue_age_s) + s_ns(ex.max_staleness_s) + 2 * ex.period_ns()).min(q.t_end_ns());
    let brake = trace.actuation.iter().find(|a| a.t_deadline_ns > q.t_pub_ns && a.mode == BRAKE).expect("a brake");
    let t_stop = trace.truth.iter().find(|g| g.t_ns >= brake.t_deadline_ns && g.state.vx.abs() < 0.05).map(|g| g.t_ns);
    eprintln!(
        "failing from {:.3} s: last queue ends {:.3} s, brake from {:.3} s (bound {:.3} s), |vx| < 0.05 m/s at {:?} s",
        (fail_at - start) as f64 * 1e-9,
        (q.t_end_ns() - start) as f64 * 1e-9,
        (brake.t_deadline_ns - start) as f64 * 1e-9,
        (bound - start) as f64 * 1e-9,
        t_stop.map(|t| (t - start) as f64 * 1e-9)
    );
    assert!(brake.t_deadline_ns <= bound, "brake at {} ns, bound {bound} ns", brake.t_deadline_ns);
    assert!(trace.actuation.iter().filter(|a| a.t_deadline_ns >= brake.t_deadline_ns).all(|a| a.mode == BRAKE));
    // Driving before (about 2 m/s); from the brake on it decelerates to a stop: 20 A x 0.3 m/s^2/A = 6 m/s^2,
    // 2 m/s in 0.35 s; allow 1 s.
    let v_at = |t: u64| trace.truth.iter().find(|g| g.t_ns >= t).unwrap().state.vx;
    assert!(v_at(brake.t_deadline_ns) > 1.5, "{}", v_at(brake.t_deadline_ns));
    let stopped = brake.t_deadline_ns + 1_000_000_000;
    assert!(trace.truth.iter().filter(|g| g.t_ns >= stopped).all(|g| g.state.vx.abs() < 0.05));
    assert!(trace.truth.last().unwrap().t_ns > stopped + 500_000_000);
}

#[test]
fn the_ikd_follower_plans_through_the_lockstep() {
    let model = repo("models/ikd.onnx");
    let cfg = ConfigFile::builtin();
    let path = load_path(&repo("paths/rounded_rectangle.csv")).unwrap();
    if let Err(e) = fkd_learn::onnx_model::find_runtime_library(None) {
        eprintln!("skipped: no ONNX Runtime library: {e}");
        return;
    }
    if model.exists() {
        // The shipped model: a lap of the rounded rectangle at 2 m/s.
        let planner = build_planner(&cfg, &Controller::Ikd(model.clone()), &path, 2.0).unwrap();
        let run = run_laps(&cfg, planner, &path, 1, 30.0, None).unwrap();
        eprintln!("ikd with {}: {:?}", model.display(), run.metrics);
        assert_eq!(run.metrics.laps.len(), 1);
        assert!(!run.metrics.failed);
        return;
    }
    eprintln!("{} not present: plumbing only, with a random IKD", model.display());
    let dir = std::env::temp_dir().join(format!("fkd-planner-lockstep-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("ikd.onnx");
    let w = fkd_learn::onnx_export::random_mlp(&[120, 32, 20], 5);
    fkd_learn::onnx_export::write_onnx(&file, &w, &fkd_learn::onnx_model::ikd_metadata()).unwrap();
    let planner = build_planner(&cfg, &Controller::Ikd(file), &path, 1.0).unwrap();
    let run = run_laps(&cfg, planner, &path, 1, 2.0, None).unwrap();
    let p = run.stats.planner;
    assert_eq!(p.plan_errors, 0, "{:?}", run.last_error);
    assert!(p.forwarded > 50, "{p:?}");
    assert_eq!(run.trace.last_plan.unwrap().len, 10);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn with_a_long_latency_the_committed_controls_keep_the_optimizer_from_weaving() {
    // The bicycle optimizer on the figure 8 at 2 m/s with a 60 ms sensor latency (issue 13's car has it): with
    // the 20 ms solve each plan reaches the executor 80 ms after its origin. Optimizing those first steps as if
    // they were free puts the corrections where they are never executed; measured (deterministic lockstep,
    // seed 1) without the curvature smoothness (w_dkappa = 0, to see the committed controls alone): Hausdorff
    // 0.045 m with the committed controls, 0.313 m without (the car weaves). With the default w_dkappa = 0.1 the
    // run without them is damped to 0.080 m; with them it stays 0.045 m.
    let path = figure8();
    let mut h = Vec::new();
    for enabled in [true, false] {
        let mut cfg = ConfigFile::builtin();
        cfg.apply_str(
            &format!(
                "[sim]\nsensor_latency_s = 0.06\n[optimizer.commit]\nenabled = {enabled}\n\
                 [optimizer.follow]\nw_dkappa = 0.0\n"
            ),
            "test.toml",
        )
        .unwrap();
        let planner =
            build_planner(&cfg, &Controller::Optim(fkd_tools::closed_loop::ModelKind::Bicycle), &path, 2.0).unwrap();
        let run = run_laps(&cfg, planner, &path, 1, 30.0, None).unwrap();
        let p = run.stats.planner;
        eprintln!("commit {enabled}: {:?}\n{p:?}", run.metrics.laps);
        assert_eq!(run.metrics.laps.len(), 1, "{:?}", run.metrics);
        assert_eq!(p.plan_errors, 0, "{p:?}");
        // The plan holds the committed steps first, then the free ones up to the 1 s horizon (20 steps from
        // the origin state): 80 ms from the origin to the plan's arrival commit 1 to 3 steps of 50 ms.
        let plan = run.trace.last_plan.as_deref().unwrap();
        let per_plan = p.committed_steps as f64 / p.solves as f64;
        if enabled {
            assert!((1.0..=3.0).contains(&per_plan), "{per_plan} committed steps per plan");
            assert_eq!(plan.len, 20, "last plan {} steps", plan.len);
        } else {
            assert_eq!((p.committed_steps, plan.len), (0, 20));
        }
        h.push(run.metrics.laps[0].hausdorff_m);
    }
    assert!(h[0] < 0.08, "with the committed controls: Hausdorff {:.3} m", h[0]);
    assert!(h[1] > 2.0 * h[0], "without them the car weaves: {:.3} m against {:.3} m", h[1], h[0]);
}

#[test]
fn the_online_correction_learns_that_the_car_slips_where_the_kinematic_bicycle_does_not() {
    // The bicycle optimizer on the figure 8 at 1.5 m/s with `[optimizer.correction]` on: each solve hindcasts
    // the last 0.5 s with the kinematic bicycle and the controls the executor sent. The bicycle has no slip, so
    // the car's course turns less than it predicts: the course gain comes out negative (measured, seed 1: at its
    // clamp, -0.03; unclamped it is about -0.08), and the heading gain too (-0.026). Off, nothing is reported.
    let path = figure8();
    for enabled in [true, false] {
        let mut cfg = ConfigFile::builtin();
        cfg.apply_str(&format!("[optimizer.correction]\nenabled = {enabled}\n"), "test.toml").unwrap();
        let planner =
            build_planner(&cfg, &Controller::Optim(fkd_tools::closed_loop::ModelKind::Bicycle), &path, 1.5).unwrap();
        let run = run_laps(&cfg, planner, &path, 1, 30.0, None).unwrap();
        let p = run.stats.planner;
        eprintln!("correction {enabled}: {:?}\n{p:?}", run.metrics.laps);
        assert_eq!(run.metrics.laps.len(), 1, "{:?}", run.metrics);
        assert!(run.metrics.laps[0].hausdorff_m < 0.05, "{:?}", run.metrics.laps);
        if !enabled {
            assert_eq!(p.correction, None);
            continue;
        }
        let (g, n) = p.correction.expect("the correction is on");
        // A hindcast per solve once a second of history and its controls are there (the first second is not).
        assert!(n > p.solves / 2 && n <= p.solves, "{n} hindcasts in {} solves", p.solves);
        assert!(g.course < -0.01 && g.course >= -0.03, "{g:?}");
        assert!(g.heading < -0.01 && g.heading >= -0.03, "{g:?}");
        assert_eq!(g.along, 0.0, "the along gain is off by default: {g:?}");
    }
}
