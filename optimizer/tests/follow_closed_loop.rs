//! Closed loop: the simulated plant (fkd-sim behind the executor's mapping) driven by `PathFollower` around
//! the shipped figure 8.

mod common;

use common::*;
use fkd_common::geometry::distance_to_polyline;
use fkd_learn::model::KinematicBicycle;
use fkd_optimizer::{OptimizerConfig, PathFollower, SimOracle};

/// Max and mean distance to the path of the states after `settle` periods.
fn deviation(tr: &Trace, path: &fkd_common::geometry::Path, settle: usize) -> (f64, f64) {
    let pts = path.points();
    let d: Vec<f64> = tr.states[settle..].iter().map(|s| distance_to_polyline((s.x, s.y), &pts, path.closed)).collect();
    (d.iter().cloned().fold(0.0, f64::max), d.iter().sum::<f64>() / d.len() as f64)
}

fn follow_with_bicycle(speed: f64, laps: f64) -> (f64, f64, f64) {
    let path = figure8();
    let (x0, y0, h0, _) = path.at(0.0);
    let mut car = car_at(x0, y0, h0);
    let cfg = OptimizerConfig::defaults();
    let model = KinematicBicycle::new(TAU, cfg.limits.wheelbase_m, cfg.limits.max_steer_rad);
    let mut f = PathFollower::new(Box::new(model), path.clone(), speed, &cfg).unwrap();
    let steps = (laps * path.length / speed / TAU) as usize;
    let tr = run(&mut f, &mut car, steps, 1);
    let (max, mean) = deviation(&tr, &path, (3.0 / TAU) as usize);
    let progress = f.located().unwrap().progress;
    let it = tr.iterations.iter().map(|&i| i as f64).sum::<f64>() / tr.iterations.len() as f64;
    eprintln!(
        "bicycle model, {speed} m/s: max deviation {max:.3} m, mean {mean:.3} m after 3 s; progress {progress:.1} m \
         of {:.1}; mean iterations {it:.2}",
        laps * path.length
    );
    // It went round (the localizer kept to its branch through the crossing, twice per lap).
    assert!(progress > 0.9 * laps * path.length, "progress {progress}");
    (max, mean, it)
}

#[test]
fn bicycle_model_follows_the_figure8_at_2_mps() {
    let (max, mean, _) = follow_with_bicycle(2.0, 1.1);
    assert!(max < 0.15, "max deviation {max}");
    assert!(mean < 0.05, "mean deviation {mean}");
}

#[test]
fn bicycle_model_follows_the_figure8_at_1_mps() {
    let (max, mean, _) = follow_with_bicycle(1.0, 0.6);
    assert!(max < 0.1, "max deviation {max}");
    assert!(mean < 0.03, "mean deviation {mean}");
}

#[test]
fn oracle_model_follows_the_figure8() {
    // The oracle simulates the plant at 1 kHz per candidate (41 × 1000 plant steps per Jacobian).
    let secs = 9.0;
    let path = figure8();
    let (x0, y0, h0, _) = path.at(0.0);
    let mut car = car_at(x0, y0, h0);
    let cfg = OptimizerConfig::defaults();
    let oracle = SimOracle::from_config(&fkd_common::config::ConfigFile::builtin(), TAU).unwrap();
    let mut f = PathFollower::new(Box::new(oracle), path.clone(), 2.0, &cfg).unwrap();
    let tr = run(&mut f, &mut car, (secs / TAU) as usize, 2);
    let (max, mean) = deviation(&tr, &path, (3.0 / TAU) as usize);
    eprintln!("oracle model, 2 m/s, {secs} s: max deviation {max:.3} m, mean {mean:.3} m after 3 s");
    assert!(max < 0.1 && mean < 0.03, "max deviation {max}, mean {mean}");
}

/// The learned FKD: `models/fkd.onnx` of the repository (or `$FKD_TEST_MODEL`); skipped without one.
#[test]
fn fkd_model_follows_the_figure8() {
    let Some((model, file)) = test_fkd() else {
        return;
    };
    let speed: f64 = std::env::var("FKD_TEST_SPEED").ok().and_then(|s| s.parse().ok()).unwrap_or(2.0);
    let path = figure8();
    let (x0, y0, h0, _) = path.at(0.0);
    let mut car = car_at(x0, y0, h0);
    let cfg = OptimizerConfig::defaults();
    let mut f = PathFollower::new(Box::new(model), path.clone(), speed, &cfg).unwrap();
    let tr = run(&mut f, &mut car, (1.1 * path.length / speed / TAU) as usize, 1);
    let (max, mean) = deviation(&tr, &path, (3.0 / TAU) as usize);
    let it = tr.iterations.iter().map(|&i| i as f64).sum::<f64>() / tr.iterations.len() as f64;
    eprintln!(
        "FKD model {}, {speed} m/s: max deviation {max:.3} m, mean {mean:.3} m after 3 s; mean iterations {it:.2}",
        file.display()
    );
    assert!(max < 0.3 && mean < 0.1, "max deviation {max}, mean {mean}");
}

/// Contouring (issue 10): asked for 6 m/s on a 1.5 m circle (the default car holds about sqrt(mu g r) = 3.6
/// m/s there), the oracle with the contouring objective slows down by itself and stays on the circle; with
/// eq. 7 as the paper has it (its reference at the requested speed from the first step) the same oracle chases
/// the reference and runs wide. Rollouts at 500 Hz ([optimizer.oracle] physics_hz) to keep the test short.
/// (eq. 7 with the default reference ramp, `reference_accel_mps2` 4, measured 0.299 m max / 0.264 m mean here,
/// against 0.638 / 0.426 m without it. Contouring with its lag charged per metre, `w_lag` 0.5, was 0.229 m off;
/// with the time behind the schedule charged, `w_lag_time` 0.3, 0.003 m at 3.09 m/s: it gives up more speed than
/// the tires need, the lap-time cost measured in optimizer/README.md.)
#[test]
fn contouring_slows_for_a_corner_the_model_says_it_cannot_hold() {
    let r = 1.5;
    let pts: Vec<(f64, f64)> = (0..600)
        .map(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / 600.0;
            (r * a.sin(), r - r * a.cos())
        })
        .collect();
    let path = fkd_common::geometry::Path::from_points(&pts, true, 0.05);
    let drive = |objective: &str, extra: &str| {
        let mut car = car_at(0.0, 0.0, 0.0);
        let mut cfg = fkd_common::config::ConfigFile::builtin();
        let text =
            format!("[optimizer.oracle]\nphysics_hz = 500.0\n[optimizer.follow]\nobjective = \"{objective}\"\n{extra}");
        cfg.apply_str(&text, "test").unwrap();
        let ocfg = OptimizerConfig::from_config(&cfg).unwrap();
        let oracle = SimOracle::from_config(&cfg, TAU).unwrap();
        let mut f = PathFollower::new(Box::new(oracle), path.clone(), 6.0, &ocfg).unwrap();
        let tr = run(&mut f, &mut car, (5.0 / TAU) as usize, 2);
        let (max, mean) = deviation(&tr, &path, (2.0 / TAU) as usize);
        let late = &tr.states[(2.0 / TAU) as usize..];
        let v = late.iter().map(|s| s.vx).sum::<f64>() / late.len() as f64;
        eprintln!("{objective} oracle, 6 m/s asked on r = {r} m, after 2 s: max deviation {max:.3} m, mean {mean:.3} m, speed {v:.2} m/s ({})", extra.replace('\n', " "));
        (max, mean, v)
    };
    let (max, mean, v) = drive("contouring", "");
    let (eq7_max, _, _) = drive("eq7", "reference_accel_mps2 = 1000.0\n");
    // Real-time iteration (2 Gauss-Newton iterations a warm solve) holds the corner too: measured 0.007 m (with
    // the lag charged per metre it ran 1.0 m wide, docs/realtime.md "Real-time iteration again").
    let (rti_max, rti_mean, _) = drive("contouring", "[optimizer.solver]\nwarm_max_iterations = 2\n");
    assert!(rti_max < 0.05 && rti_mean < 0.02, "RTI 2: max deviation {rti_max}, mean {rti_mean}");
    assert!(max < 0.05 && mean < 0.02, "max deviation {max}, mean {mean}");
    assert!(v < 4.0 && v > 2.5, "mean speed after 2 s {v} m/s: slowed to what the tires hold, not to a crawl");
    assert!(max < 0.5 * eq7_max, "contouring {max} m against eq. 7 {eq7_max} m");
}
