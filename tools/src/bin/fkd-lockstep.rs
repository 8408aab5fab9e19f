//! `fkd-lockstep`: a controller follows a path in the lockstep simulation (sim, estimator, planner, updater
//! and executor cores stepped in simulated time in one process), writing the ground truth and the lap metrics.

use std::path::PathBuf;
use std::time::Instant;

use clap::{Parser, ValueEnum};
use fkd_common::cli::{exit_on_error, SystemArgs};
use fkd_tools::closed_loop::{build_planner, load_path, run_laps, truth_csv, Controller};

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Kind {
    PurePursuit,
    Ikd,
}

#[derive(Parser, Debug)]
#[command(
    name = "fkd-lockstep",
    version,
    about = "A controller follows a path in lockstep simulated time; writes truth.csv and metrics.json",
    long_about = "Steps the simulated car, the estimator, the planner (with its solve latency charged to simulated \
time, [lockstep]), the updater and the executor (over an in-memory serial line) in one process, from the path's \
start, until --laps laps are driven. Writes OUT/truth.csv (ground truth at [sim].truth_hz) and OUT/metrics.json \
(per lap: Hausdorff, mean distance, 95th percentile |lateral error|, lap time; failed if the car left the path by \
more than 1 m). Deterministic for a seed with the default fixed latency."
)]
struct Args {
    #[arg(long, value_enum)]
    controller: Kind,
    /// Path CSV (paths/figure8.csv, paths/rounded_rectangle.csv).
    #[arg(long, value_name = "FILE")]
    path: PathBuf,
    /// Desired speed [m/s].
    #[arg(long)]
    speed: f64,
    #[arg(long, default_value_t = 1)]
    laps: usize,
    /// Sets [sim].seed (sensor noise).
    #[arg(long)]
    seed: Option<u64>,
    /// IKD model (ONNX) for --controller ikd.
    #[arg(long, value_name = "FILE", default_value = "models/ikd.onnx")]
    model: PathBuf,
    /// Give up after this much simulated time [s] (default: twice the laps at speed, plus 10 s).
    #[arg(long)]
    max_time: Option<f64>,
    /// Output folder.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    #[command(flatten)]
    sys: SystemArgs,
}

fn main() {
    exit_on_error("fkd-lockstep", run(Args::parse()));
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err(format!("--speed {}: expected a positive number", args.speed).into());
    }
    if args.laps == 0 {
        return Err("--laps 0: expected at least 1".into());
    }
    let (mut cfg, _) = args.sys.load()?;
    if let Some(s) = args.seed {
        cfg.set("sim.seed", toml::Value::Integer(s as i64), "--seed")?;
    }
    let path = load_path(&args.path)?;
    let controller = match args.controller {
        Kind::PurePursuit => Controller::PurePursuit,
        Kind::Ikd => Controller::Ikd(args.model.clone()),
    };
    let planner = build_planner(&cfg, &controller, &path, args.speed)?;
    let max_s = args.max_time.unwrap_or(2.0 * args.laps as f64 * path.length / args.speed + 10.0);
    let wall = Instant::now();
    let run = run_laps(&cfg, planner, &path, args.laps, max_s, None)?;
    let wall_s = wall.elapsed().as_secs_f64();
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(args.out.join("truth.csv"), truth_csv(&run.trace))?;
    let m = &run.metrics;
    let s = run.stats;
    let json = serde_json::json!({
        "controller": controller.name(),
        "path": args.path.display().to_string(),
        "speed_mps": args.speed,
        "laps_requested": args.laps,
        "seed": args.seed,
        "sim_seconds": s.sim_seconds,
        "wall_seconds": wall_s,
        "metrics": m,
        "mean": {
            "hausdorff_m": m.mean(|l| l.hausdorff_m),
            "mean_distance_m": m.mean(|l| l.mean_distance_m),
            "p95_lateral_m": m.mean(|l| l.p95_lateral_m),
            "lap_time_s": m.mean(|l| l.lap_time_s),
        },
        "planner": {
            "solves": s.planner.solves,
            "plan_errors": s.planner.plan_errors,
            "history_unready": s.planner.history_unready,
            "published": s.planner.published,
            "forwarded": s.planner.forwarded,
            "dropped": s.planner.dropped,
            "wall_solve_mean_s": s.planner.wall_solve_total_s / s.planner.solves.max(1) as f64,
            "wall_solve_max_s": s.planner.wall_solve_max_s,
            "last_error": run.last_error,
        },
        "brake_periods": s.brake_periods,
    });
    std::fs::write(args.out.join("metrics.json"), serde_json::to_string_pretty(&json)? + "\n")?;
    let status = if m.failed { "FAILED (left the path)" } else { "ok" };
    eprintln!(
        "fkd-lockstep: {} on {} at {} m/s: {} of {} laps, {status}; mean Hausdorff {:.3} m, mean distance {:.3} m, p95 |lateral| {:.3} m, lap {:.2} s; {:.1} s simulated in {:.1} s -> {}",
        controller.name(),
        args.path.display(),
        args.speed,
        m.laps.len(),
        args.laps,
        m.mean(|l| l.hausdorff_m),
        m.mean(|l| l.mean_distance_m),
        m.mean(|l| l.p95_lateral_m),
        m.mean(|l| l.lap_time_s),
        s.sim_seconds,
        wall_s,
        args.out.display()
    );
    if m.laps.len() < args.laps || m.failed {
        std::process::exit(2);
    }
    Ok(())
}
