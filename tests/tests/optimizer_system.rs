//! The four processes under the supervisor on the simulated car: the optimizer (the shipped FKD) follows the
//! figure 8; `kill -9` of the optimizer makes the executor brake within its watchdog bound (the last queue is
//! dropped once older than `max_queue_age_s`, then `max_staleness_s` of hold), before the supervisor's restart
//! returns; the restarted optimizer resumes following.

use std::time::{Duration, Instant};

use fkd_common::actuation_mode::{BRAKE, DRIVE};
use fkd_common::clock::MonotonicClock;
use fkd_common::geometry::{distance_to_polyline, Path as GeoPath};
use fkd_common::ipc::{self, Sub};
use fkd_common::{Actuation, ControlPlan, GroundTruth};
use fkd_e2e::{repo, temp_path, Supervised};

struct Watch {
    truth: Sub<GroundTruth>,
    acts: Sub<Actuation>,
    plans: Sub<ControlPlan>,
    t: Vec<GroundTruth>,
    a: Vec<Actuation>,
    p: Vec<(u64, u64)>,
}

impl Watch {
    fn drain(&mut self) {
        while let Some(g) = self.truth.recv().unwrap() {
            self.t.push(g);
        }
        while let Some(a) = self.acts.recv().unwrap() {
            self.a.push(a);
        }
        while let Some(p) = self.plans.recv().unwrap() {
            self.p.push((p.t_pub_ns, p.solve_ns));
        }
    }
    fn run_for(&mut self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.drain();
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Largest distance from the path and mean speed of the truth samples in `[from, to)`.
fn following(w: &Watch, pts: &[(f64, f64)], from: u64, to: u64) -> (f64, f64, usize) {
    let s: Vec<&GroundTruth> = w.t.iter().filter(|g| g.t_ns >= from && g.t_ns < to).collect();
    let d = s.iter().map(|g| distance_to_polyline((g.state.x, g.state.y), pts, true)).fold(0.0, f64::max);
    let v = s.iter().map(|g| g.state.vx).sum::<f64>() / s.len().max(1) as f64;
    (d, v, s.len())
}

#[test]
fn killing_the_optimizer_brakes_the_car_and_its_restart_resumes_following() {
    let path_csv = repo().join("paths/figure8.csv");
    let cfg = temp_path("opt.toml");
    std::fs::write(
        &cfg,
        format!(
            "[supervisor]\nprocesses = [\"estimator\", \"optimizer\", \"updater\", \"executor\"]\n\
             restart_backoff_min_s = 1.0\n\n[task]\ncontroller = \"optim-fkd\"\nkind = \"follow\"\npath = \"{}\"\n\
             speed_mps = 1.5\nfkd_model = \"{}\"\n\n[sim]\ninitial_x = 0.0\ninitial_y = 0.0\n\
             initial_theta = 0.5235987755982988\n",
            path_csv.display(),
            repo().join("models/fkd.onnx").display()
        ),
    )
    .unwrap();
    let sys = Supervised::up("opt", &cfg);
    let prefix = sys.prefix.clone();
    let pts = GeoPath::from_csv(&path_csv, 0.05).unwrap().points();

    let node = ipc::node("e2e-optimizer", &prefix).unwrap();
    let mut w = Watch {
        truth: Sub::new(&node, &prefix, &ipc::TRUTH).unwrap(),
        acts: Sub::new(&node, &prefix, &ipc::ACTUATION).unwrap(),
        plans: Sub::new(&node, &prefix, &ipc::PLAN).unwrap(),
        t: Vec::new(),
        a: Vec::new(),
        p: Vec::new(),
    };
    let t_up = MonotonicClock::now();
    w.run_for(Duration::from_secs(9));
    let t_kill_plan = MonotonicClock::now();
    let log = || sys.log("optimizer");
    assert!(w.p.len() > 100, "plans published in 9 s: {}\n{}", w.p.len(), log());
    let (d, v, n) = following(&w, &pts, t_up + 4_000_000_000, t_kill_plan);
    eprintln!("following at 1.5 m/s: max distance {d:.3} m, mean speed {v:.2} m/s ({n} samples)");
    assert!(n > 100 && d < 0.3 && v > 1.2, "not following: max distance {d:.3} m, mean speed {v:.2} m/s\n{}", log());

    // kill -9 the optimizer.
    let old = sys.pid_of("optimizer");
    // SAFETY: kill(2) of a process this test's supervisor started.
    unsafe { libc::kill(old, libc::SIGKILL) };
    let t_kill = MonotonicClock::now();
    w.run_for(Duration::from_secs(4));
    let brake = w.a.iter().find(|a| a.t_deadline_ns > t_kill && a.mode == BRAKE).expect("the executor braked");
    let after = (brake.t_deadline_ns - t_kill) as f64 * 1e-9;
    let new_plan = w.p.iter().find(|(t, _)| *t > t_kill).map(|(t, _)| *t).expect("the restarted optimizer plans");
    eprintln!(
        "optimizer killed: brake {after:.3} s later; the restarted optimizer's first plan {:.3} s after the kill",
        (new_plan - t_kill) as f64 * 1e-9
    );
    // Bound: max_queue_age_s 0.3 + max_staleness_s 0.2 + two periods (0.1).
    assert!(after <= 0.6 + 0.02, "brake {after:.3} s after the kill");
    assert!(brake.t_deadline_ns < new_plan, "braked before the restarted optimizer planned");
    assert_ne!(sys.pid_of("optimizer"), old, "the supervisor restarted the optimizer");

    // Following resumes.
    w.run_for(Duration::from_secs(6));
    let t_end = MonotonicClock::now();
    assert!(w.a.iter().rev().take(20).all(|a| a.mode == DRIVE), "driving again at the end");
    let (d, v, n) = following(&w, &pts, t_end - 3_000_000_000, t_end);
    eprintln!("after the restart: max distance {d:.3} m, mean speed {v:.2} m/s ({n} samples)");
    assert!(n > 100 && d < 0.3 && v > 1.2, "not following after the restart: {d:.3} m, {v:.2} m/s\n{}", log());
}
