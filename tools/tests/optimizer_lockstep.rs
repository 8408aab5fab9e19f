//! The paper's optimizer in the lockstep run (sim, estimator, optimizer, updater, executor cores in simulated
//! time, the solve latency charged as configured in [lockstep]): path following with the shipped FKD, and
//! optimal connectivity (the U-turn of the paper's experiment 2).

use std::path::{Path as FsPath, PathBuf};

use fkd_common::config::ConfigFile;
use fkd_optimizer::controller::{build_planner, load_path, Controller, ModelKind, Task};
use fkd_tools::closed_loop::run_laps;
use fkd_tools::lockstep::{Lockstep, Trace};

fn repo() -> PathBuf {
    FsPath::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The shipped model; the suite runs after `scripts/setup`, so ONNX Runtime must be there.
fn shipped_fkd() -> Option<PathBuf> {
    let m = repo().join("models/fkd.onnx");
    assert!(m.is_file(), "{} is shipped with the repository", m.display());
    if let Err(e) = fkd_learn::onnx_model::find_runtime_library(Some(&m)) {
        panic!("this test needs ONNX Runtime: {e}");
    }
    Some(m)
}

#[test]
fn optim_fkd_follows_the_figure_8_at_2_mps() {
    let Some(model) = shipped_fkd() else { return };
    let cfg = ConfigFile::builtin();
    let path = load_path(&repo().join("paths/figure8.csv")).unwrap();
    let task = Task::Follow { path: path.clone(), speed_mps: 2.0 };
    let planner = build_planner(&cfg, &Controller::Optim(ModelKind::Fkd(model)), &task).unwrap();
    let run = run_laps(&cfg, planner, &path, 2, 40.0, None).unwrap();
    let m = &run.metrics;
    for l in &m.laps {
        eprintln!(
            "lap {}: {:.2} s, Hausdorff {:.3} m, mean {:.3} m, p95 lateral {:.3} m",
            l.lap, l.lap_time_s, l.hausdorff_m, l.mean_distance_m, l.p95_lateral_m
        );
    }
    assert_eq!(m.laps.len(), 2, "two laps in 40 s: {m:?}; last error {:?}", run.last_error);
    assert!(!m.failed);
    for l in &m.laps {
        assert!(l.hausdorff_m <= 0.15, "lap {}: Hausdorff {:.3} m > 0.15 m", l.lap, l.hausdorff_m);
        assert!((l.lap_time_s - path.length / 2.0).abs() < 0.15 * path.length / 2.0, "lap time {}", l.lap_time_s);
    }
}

/// From (0, 0), heading pi/2, at rest to (-5, 0), heading 3 pi/2, at rest, in minimum time.
fn u_turn(controller: Controller) -> (f64, f64, f64, f64, f64) {
    let mut cfg = ConfigFile::builtin();
    for (k, v) in [("sim.initial_x", 0.0), ("sim.initial_y", 0.0), ("sim.initial_theta", std::f64::consts::FRAC_PI_2)] {
        cfg.set(k, toml::Value::Float(v), "the test").unwrap();
    }
    let goal = (-5.0, 0.0, 1.5 * std::f64::consts::PI);
    let task = Task::Reach { x: goal.0, y: goal.1, theta: goal.2 };
    let planner = build_planner(&cfg, &controller, &task).unwrap();
    let mut sys = Lockstep::with_planner(&cfg, 1_000_000_000, planner).unwrap();
    let mut trace = Trace::default();
    let err = |g: &fkd_common::GroundTruth| {
        let d = (g.state.x - goal.0).hypot(g.state.y - goal.1);
        let h = fkd_common::geometry::wrap_angle(g.state.theta - goal.2).abs();
        (d, h, g.state.vx.hypot(g.state.vy))
    };
    // Up to 12 s; done once the car has stood at the goal for 1 s.
    for _ in 0..24 {
        sys.run(0.5, &mut trace).unwrap();
        let n = trace.truth.len();
        let still = trace.truth[n.saturating_sub(100)..].iter().all(|g| {
            let (d, h, v) = err(g);
            d <= 0.2 && h <= 0.2 && v < 0.05
        });
        if still {
            break;
        }
    }
    let t0 = trace.truth[0].t_ns;
    let started = trace.truth.iter().find(|g| g.state.vx.abs() > 0.05).map_or(t0, |g| g.t_ns);
    // Arrival: the first time the car is within 0.2 m and 0.2 rad at rest and stays so to the end.
    let last_bad = trace.truth.iter().rposition(|g| {
        let (d, h, v) = err(g);
        !(d <= 0.2 && h <= 0.2 && v < 0.05)
    });
    let arrive = last_bad.map_or(t0, |i| trace.truth.get(i + 1).map_or(u64::MAX, |g| g.t_ns));
    let peak = trace.truth.iter().map(|g| g.state.vx).fold(0.0, f64::max);
    let (d, h, v) = err(trace.truth.last().unwrap());
    let time = if arrive == u64::MAX { f64::INFINITY } else { (arrive - started) as f64 * 1e-9 };
    eprintln!(
        "{}: at rest at the goal {:.2} s after starting; final error {d:.3} m, {h:.3} rad, speed {v:.3} m/s; peak speed {peak:.2} m/s",
        controller.name(),
        time
    );
    (time, d, h, v, peak)
}

#[test]
fn optimal_connectivity_reaches_the_goal_at_rest() {
    let Some(model) = shipped_fkd() else { return };
    let (time, d, h, v, peak) = u_turn(Controller::Optim(ModelKind::Fkd(model)));
    assert!(d <= 0.2 && h <= 0.2 && v < 0.05, "final error {d} m, {h} rad, {v} m/s");
    assert!(time.is_finite() && time < 10.0, "time to goal {time}");
    assert!(peak > 1.0, "a minimum-time U-turn of 5 m drives faster than {peak} m/s");
}
