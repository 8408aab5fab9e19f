//! The same case live (the processes under the supervisor, real time, real IPC) and in lockstep (the same cores
//! in simulated time in one process): optim-fkd on the figure 8 at 2 m/s for one lap. The two driven laps agree:
//! their lap metrics, and the traces themselves (Hausdorff distance between the live and the lockstep lap).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use fkd_common::config::ConfigFile;
use fkd_common::geometry::{hausdorff, Localizer};
use fkd_common::ipc::{self, Sub};
use fkd_common::GroundTruth;
use fkd_e2e::{bin, temp_path, unique_prefix};
use fkd_optimizer::controller::{build_planner, load_path, Controller, ModelKind, Task};
use fkd_tools::closed_loop::run_laps;
use fkd_tools::metrics::{lap_metrics, Pose};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn fkd(args: &[&str]) -> std::process::Output {
    Command::new(repo().join("scripts/fkd")).args(args).output().expect("scripts/fkd runs (python3)")
}

struct Down(String);
impl Drop for Down {
    fn drop(&mut self) {
        let _ = fkd(&["down", "--run-dir", &self.0]);
    }
}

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
    let run = run_laps(&cfg, planner, &path, 1, 30.0).unwrap();
    let lock: Vec<Pose> = run.trace.truth.iter().map(Pose::from).collect();

    // Live.
    let prefix = unique_prefix("agree");
    let run_dir = temp_path("agreerun");
    let rd = run_dir.to_str().unwrap().to_string();
    let bin_dir = bin("fkd-sim").parent().unwrap().to_str().unwrap().to_string();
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
    let up = fkd(&[
        "up",
        "--sim",
        "--run-dir",
        &rd,
        "--ipc-prefix",
        &prefix,
        "--bin-dir",
        &bin_dir,
        "--config",
        over.to_str().unwrap(),
    ]);
    assert!(
        up.status.success(),
        "fkd up failed:\n{}{}",
        String::from_utf8_lossy(&up.stdout),
        String::from_utf8_lossy(&up.stderr)
    );
    let down = Down(rd.clone());
    let node = ipc::node("e2e-agree", &prefix).unwrap();
    let truth: Sub<GroundTruth> = Sub::new(&node, &prefix, &ipc::TRUTH).unwrap();
    let mut live: Vec<Pose> = Vec::new();
    let log = run_dir.join("logs/optimizer.log");
    let end = Instant::now() + Duration::from_secs(40);
    let mut done_at = None;
    while Instant::now() < end {
        while let Some(g) = truth.recv().unwrap() {
            live.push(Pose::from(&g));
        }
        if done_at.is_none() && std::fs::read_to_string(&log).unwrap_or_default().contains("laps driven") {
            done_at = Some(Instant::now());
        }
        if done_at.is_some_and(|t| t.elapsed() > Duration::from_secs(1)) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    drop(down);
    assert!(
        done_at.is_some(),
        "the live run did not finish its lap:\n{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );

    let (a, ha, ma) = lap0(&lock, &path);
    let (b, hb, mb) = lap0(&live, &path);
    let between = hausdorff(&b, &a, false);
    eprintln!(
        "lockstep lap: Hausdorff {ha:.3} m, mean {ma:.3} m; live lap: Hausdorff {hb:.3} m, mean {mb:.3} m; \
         Hausdorff between the two laps {between:.3} m"
    );
    assert!((ha - hb).abs() <= 0.05, "lap Hausdorff distances differ: lockstep {ha:.3} m, live {hb:.3} m");
    assert!(between <= 0.05, "the live and the lockstep laps are {between:.3} m apart (Hausdorff)");
}
