//! The same case live (the processes under the supervisor, real time, real IPC) and in lockstep (the same cores
//! in simulated time in one process): optim-fkd on the figure 8 at 2 m/s for one lap. The two driven laps agree:
//! their lap metrics, and the traces themselves (Hausdorff distance between the live and the lockstep lap).
//! Measured here with `[updater] epsilon_s` = 0.075: lockstep lap 0.034 m from the path, live laps 0.035–0.038 m,
//! 0.010–0.011 m between the two (four runs). With the earlier 0.05 the live laps were 0.034–0.051 m off and up
//! to 0.051 m from the lockstep lap: the lead then sat near zero at the live solve latency (updater/src/lib.rs).

use std::path::Path;
use std::time::{Duration, Instant};

use fkd_common::config::ConfigFile;
use fkd_common::geometry::{hausdorff, Localizer};
use fkd_common::ipc::{self, Sub};
use fkd_common::GroundTruth;
use fkd_e2e::{repo, temp_path, Supervised};
use fkd_optimizer::controller::{build_planner, load_path, Controller, ModelKind, Task};
use fkd_tools::closed_loop::run_laps;
use fkd_tools::metrics::{lap_metrics, Pose};

/// The points of lap 0 of a trace.
fn lap0(trace: &[Pose], path: &fkd_common::geometry::Path) -> (Vec<(f64, f64)>, f64, f64) {
    let m = lap_metrics(path, trace, 1.0, Localizer::new(1.0, 2.0));
    let l = m.laps.first().unwrap_or_else(|| panic!("no complete lap: {m:?}"));
    let t0 = trace[0].t_ns;
    let pts = trace
        .iter()
        .filter(|p| {
            let t = (p.t_ns - t0) as f64 * 1e-9;
            t >= l.t_start_s && t <= l.t_start_s + l.lap_time_s
        })
        .map(|p| (p.x, p.y))
        .collect();
    (pts, l.hausdorff_m, l.mean_distance_m)
}

#[test]
fn live_and_lockstep_runs_of_the_same_case_agree() {
    let path_csv = repo().join("paths/figure8.csv");
    let model = repo().join("models/fkd.onnx");
    let path = load_path(&path_csv).unwrap();

    // Lockstep.
    let cfg = ConfigFile::builtin();
    let task = Task::Follow { path: path.clone(), speed_mps: 2.0 };
    let planner = build_planner(&cfg, &Controller::Optim(ModelKind::Fkd(model.clone())), &task).unwrap();
    let run = run_laps(&cfg, planner, &path, 1, 30.0, None).unwrap();
    let lock: Vec<Pose> = run.trace.truth.iter().map(Pose::from).collect();

    let (a, ha, ma) = lap0(&lock, &path);
    // A live run shares the machine with whatever else runs; one that another load disturbed gets a second try
    // (both attempts are printed).
    let mut last = String::new();
    for attempt in 1..=2 {
        let live = live_lap(&path_csv, &model);
        let (b, hb, mb) = lap0(&live, &path);
        let between = hausdorff(&b, &a, false);
        last = format!(
            "attempt {attempt}: lockstep lap: Hausdorff {ha:.3} m, mean {ma:.3} m; live lap: Hausdorff {hb:.3} m, mean \
             {mb:.3} m; Hausdorff between the two laps {between:.3} m"
        );
        eprintln!("{last}");
        if (ha - hb).abs() <= 0.05 && between <= 0.05 {
            return;
        }
    }
    panic!("the live and the lockstep laps do not agree within 0.05 m: {last}");
}

/// One live lap under the supervisor: the truth trace.
fn live_lap(path_csv: &Path, model: &Path) -> Vec<Pose> {
    let over = temp_path("agree.toml");
    std::fs::write(
        &over,
        format!(
            "[task]\ncontroller = \"optim-fkd\"\nkind = \"follow\"\npath = \"{}\"\nspeed_mps = 2.0\nlaps = 1\n\
             fkd_model = \"{}\"\n\n[sim]\ninitial_x = 0.0\ninitial_y = 0.0\ninitial_theta = 0.5235987755982988\n",
            path_csv.display(),
            model.display()
        ),
    )
    .unwrap();
    let sys = Supervised::up("agree", &over);
    let prefix = sys.prefix.clone();
    let node = ipc::node("e2e-agree", &prefix).unwrap();
    let truth: Sub<GroundTruth> = Sub::new(&node, &prefix, &ipc::TRUTH).unwrap();
    let mut live: Vec<Pose> = Vec::new();
    let end = Instant::now() + Duration::from_secs(40);
    let mut done_at = None;
    while Instant::now() < end {
        while let Some(g) = truth.recv().unwrap() {
            live.push(Pose::from(&g));
        }
        if done_at.is_none() && sys.log("optimizer").contains("laps driven") {
            done_at = Some(Instant::now());
        }
        if done_at.is_some_and(|t| t.elapsed() > Duration::from_secs(1)) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    sys.down();
    assert!(done_at.is_some(), "the live run did not finish its lap:\n{}", sys.log("optimizer"));

    live
}
