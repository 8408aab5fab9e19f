//! `fkd-eval`: the experiment harness. `follow`: every controller on every path at every speed for N laps;
//! `connect`: the optimal-connectivity task. Both in lockstep simulated time, measured on the ground truth;
//! JSON + CSV with every lap / run, and a Markdown summary.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::{Args, Parser, Subcommand};
use fkd_common::cli::{exit_on_error, parse_pose, SystemArgs};
use fkd_common::config::ConfigFile;
use fkd_tools::closed_loop::Controller;
use fkd_tools::eval::{
    connect_all, connect_csv, connect_markdown, fitness, follow_all, follow_laps_csv, follow_markdown, ConnectSpec,
    FitnessBounds, FollowSpec,
};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-eval",
    version,
    about = "The experiment harness: path following (controllers x paths x speeds x laps) and optimal connectivity",
    long_about = "Runs every controller in the planner lockstep (sim, estimator, planner with its latency charged, \
updater, executor in simulated time, deterministic with the default fixed latency) and measures the ground truth. \
Controllers: optim-fkd (the paper's optimizer over the learned FKD), ikd, pure-pursuit, optim-bicycle (the optimizer \
over the kinematic bicycle), optim-oracle (the optimizer over the simulator's own dynamics). --config FILE replaces \
any part of the car (ConfigFile overrides), so the comparison reruns for another vehicle."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Path following: OUT/TAG.json (every run, every lap), OUT/TAG_laps.csv, OUT/TAG_summary.md,
    /// OUT/traces/TAG/PATH__CONTROLLER__SPEED.csv.
    Follow(FollowArgs),
    /// Optimal connectivity: OUT/TAG.json, OUT/TAG.csv, OUT/TAG_summary.md, OUT/traces/TAG/CONTROLLER.csv.
    Connect(ConnectArgs),
}

#[derive(Args, Debug)]
struct Common {
    /// The learned FKD (optim-fkd).
    #[arg(long, value_name = "FILE", default_value = "models/fkd.onnx")]
    fkd_model: PathBuf,
    /// The learned IKD (ikd).
    #[arg(long, value_name = "FILE", default_value = "models/ikd.onnx")]
    ikd_model: PathBuf,
    /// Sets [sim].seed (sensor noise).
    #[arg(long)]
    seed: Option<u64>,
    /// Runs in parallel (threads; the solve times are wall clock, so parallel runs share the cores).
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Output folder.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Prefix of the output files.
    #[arg(long)]
    tag: Option<String>,
    #[command(flatten)]
    sys: SystemArgs,
}

#[derive(Args, Debug)]
struct FollowArgs {
    /// Comma-separated controllers.
    #[arg(long, value_delimiter = ',', default_value = "optim-fkd,ikd,pure-pursuit,optim-bicycle,optim-oracle")]
    controllers: Vec<String>,
    /// Comma-separated path CSV files.
    #[arg(long, value_delimiter = ',', default_value = "paths/rounded_rectangle.csv,paths/figure8.csv")]
    paths: Vec<PathBuf>,
    /// Comma-separated desired speeds [m/s].
    #[arg(long, value_delimiter = ',', default_value = "1.0,1.5,2.0,2.5,3.0")]
    speeds: Vec<f64>,
    #[arg(long, default_value_t = 5)]
    laps: usize,
    /// Laps for one controller in place of --laps, as NAME=N (e.g. optim-oracle=1: its solves are slow);
    /// may be given several times.
    #[arg(long, value_name = "NAME=N", value_parser = parse_laps_for)]
    laps_for: Vec<(String, usize)>,
    /// Rate of the written traces [Hz].
    #[arg(long, default_value_t = 20.0)]
    trace_hz: f64,
    /// Also record every run's streams in fkd-record's format into DIR/PATH__CONTROLLER__SPEED.fkdlog
    /// (on-policy training data for fkd-train: the states the controller's own plans lead to).
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// Deployment check: after the runs, say whether the controller is fit to drive: every run completes its
    /// laps, every lap within this Hausdorff distance [m] and ...
    #[arg(long, value_name = "M")]
    fit_hausdorff: Option<f64>,
    /// ... every run's steering high-frequency RMS (weaving) at most this [rad/s]. Writes OUT/TAG_fitness.md;
    /// exit status 3 when not fit.
    #[arg(long, value_name = "RAD_PER_S", default_value_t = 1.0, requires = "fit_hausdorff")]
    fit_steer_hf: f64,
    #[command(flatten)]
    common: Common,
}

fn parse_laps_for(s: &str) -> Result<(String, usize), String> {
    let (n, l) = s.split_once('=').ok_or_else(|| format!("`{s}`: expected NAME=N"))?;
    let l: usize = l.trim().parse().map_err(|e| format!("`{s}`: N: {e}"))?;
    if l == 0 {
        return Err(format!("`{s}`: expected at least 1 lap"));
    }
    Ok((n.trim().to_string(), l))
}

#[derive(Args, Debug)]
struct ConnectArgs {
    /// Comma-separated controllers (optimizers solve eq. 9; ikd and pure-pursuit follow the racing line).
    #[arg(long, value_delimiter = ',', default_value = "optim-fkd,optim-oracle,optim-bicycle,ikd")]
    controllers: Vec<String>,
    /// The racing line with a speed column (x,y,v) for the path-following controllers.
    #[arg(long, value_name = "FILE", default_value = "paths/racing_line.csv")]
    racing_line: PathBuf,
    /// Start state at rest: X,Y,THETA.
    #[arg(long, value_parser = parse_pose, default_value = "0,0,1.5707963267948966", allow_hyphen_values = true)]
    start: (f64, f64, f64),
    /// Goal state at rest: X,Y,THETA.
    #[arg(long, value_parser = parse_pose, default_value = "-5,0,4.71238898038469", allow_hyphen_values = true)]
    goal: (f64, f64, f64),
    /// Give up after this much simulated time [s].
    #[arg(long, default_value_t = 20.0)]
    max_time: f64,
    /// Reached: within this distance of the goal [m] ...
    #[arg(long, default_value_t = 0.2)]
    goal_tol: f64,
    /// ... and slower than this [m/s].
    #[arg(long, default_value_t = 0.1)]
    rest_speed: f64,
    /// Keep running this long after reaching, for the final errors [s].
    #[arg(long, default_value_t = 1.0)]
    settle: f64,
    #[command(flatten)]
    common: Common,
}

fn main() {
    exit_on_error("fkd-eval", run(Cli::parse()));
}

type Res<T> = Result<T, Box<dyn std::error::Error>>;

fn setup(c: &Common) -> Res<ConfigFile> {
    let (mut cfg, _) = c.sys.load()?;
    if let Some(s) = c.seed {
        cfg.set("sim.seed", toml::Value::Integer(s as i64), "--seed")?;
    }
    if c.jobs == 0 {
        return Err("--jobs 0: expected at least 1".into());
    }
    std::fs::create_dir_all(&c.out)?;
    Ok(cfg)
}

fn controllers(names: &[String], c: &Common) -> Res<Vec<Controller>> {
    let v: Vec<Controller> =
        names.iter().map(|n| Controller::parse(n.trim(), &c.fkd_model, &c.ikd_model)).collect::<Result<_, _>>()?;
    if v.is_empty() {
        return Err("--controllers: expected at least one".into());
    }
    Ok(v)
}

fn meta(c: &Common, wall_s: f64) -> serde_json::Value {
    serde_json::json!({
        "configs": c.sys.configs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "fkd_model": c.fkd_model.display().to_string(),
        "ikd_model": c.ikd_model.display().to_string(),
        "seed": c.seed,
        "jobs": c.jobs,
        "wall_seconds": wall_s,
    })
}

fn write(path: &Path, text: &str) -> Res<()> {
    std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()).into())
}

fn run(cli: Cli) -> Res<()> {
    match cli.cmd {
        Cmd::Follow(a) => follow(a),
        Cmd::Connect(a) => connect(a),
    }
}

fn follow(a: FollowArgs) -> Res<()> {
    let cfg = setup(&a.common)?;
    if a.laps == 0 {
        return Err("--laps 0: expected at least 1".into());
    }
    if let Some(v) = a.speeds.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
        return Err(format!("--speeds: {v} is not a positive speed").into());
    }
    let spec = FollowSpec {
        controllers: controllers(&a.controllers, &a.common)?,
        paths: a.paths.clone(),
        speeds: a.speeds.clone(),
        laps: a.laps,
        laps_for: a.laps_for.clone(),
        jobs: a.common.jobs,
        trace_hz: a.trace_hz,
        record_dir: a.record.clone(),
    };
    if let Some(d) = &spec.record_dir {
        std::fs::create_dir_all(d).map_err(|e| format!("--record {}: {e}", d.display()))?;
    }
    let tag = a.common.tag.clone().unwrap_or_else(|| "follow".into());
    let wall = Instant::now();
    let total = spec.paths.len() * spec.speeds.len() * spec.controllers.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let mut runs = follow_all(&cfg, &spec, &|r| {
        let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        let h = r.mean.map_or(String::new(), |m| format!(", Hausdorff {:.3} m", m.hausdorff_m));
        let mut e = std::io::stderr().lock();
        let _ = writeln!(
            e,
            "fkd-eval [{n}/{total}] {} {} {} m/s: {} ({}/{} laps{h}; solve p50 {:.2} ms; {:.1} s sim in {:.1} s){}",
            r.path,
            r.controller,
            r.speed_mps,
            r.status,
            r.laps_completed,
            r.laps_requested,
            r.outcome.solve.p50_ms,
            r.outcome.sim_seconds,
            r.outcome.wall_seconds,
            r.outcome.error.as_ref().map_or(String::new(), |e| format!(": {e}"))
        );
    })?;
    let wall_s = wall.elapsed().as_secs_f64();
    let out = &a.common.out;
    let tdir = out.join("traces").join(&tag);
    std::fs::create_dir_all(&tdir)?;
    for r in &mut runs {
        let f = tdir.join(format!("{}__{}__{}.csv", r.path, r.controller, r.speed_mps));
        r.outcome.write_trace(&f, out).map_err(|e| format!("{}: {e}", f.display()))?;
    }
    let json = serde_json::json!({
        "experiment": "follow",
        "meta": meta(&a.common, wall_s),
        "controllers": spec.controllers.iter().map(|c| c.name()).collect::<Vec<_>>(),
        "paths": spec.paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "speeds": spec.speeds,
        "laps": spec.laps,
        "laps_for": spec.laps_for.iter().map(|(n, l)| serde_json::json!({"controller": n, "laps": l})).collect::<Vec<_>>(),
        "traces": tdir.display().to_string(),
        "runs": runs,
    });
    write(&out.join(format!("{tag}.json")), &(serde_json::to_string_pretty(&json)? + "\n"))?;
    write(&out.join(format!("{tag}_laps.csv")), &follow_laps_csv(&runs))?;
    write(&out.join(format!("{tag}_summary.md")), &follow_markdown(&runs))?;
    let bad = runs.iter().filter(|r| r.status != "ok").count();
    eprintln!("fkd-eval: {} runs ({bad} not ok) in {wall_s:.1} s -> {}/{tag}.json", runs.len(), out.display());
    if let Some(h) = a.fit_hausdorff {
        let b = FitnessBounds { max_hausdorff_m: h, max_steer_hf_radps: a.fit_steer_hf };
        let (fit, why) = fitness(&runs, b);
        let mut text = format!(
            "# Deployment check\n\n{} runs (bounds: every lap within {h} m Hausdorff, steering HF <= {} rad/s, \
             all laps completed; configs {:?}, model {})\n\n",
            runs.len(),
            a.fit_steer_hf,
            a.common.sys.configs,
            a.common.fkd_model.display()
        );
        text.push_str(&follow_markdown(&runs));
        text.push_str(if fit { "\n**FIT TO DRIVE**\n" } else { "\n**NOT FIT TO DRIVE**:\n" });
        for w in &why {
            text.push_str(&format!("- {w}\n"));
        }
        write(&out.join(format!("{tag}_fitness.md")), &text)?;
        if fit {
            println!(
                "fkd-eval: FIT TO DRIVE: {} runs within {h} m and {} rad/s steering HF",
                runs.len(),
                a.fit_steer_hf
            );
        } else {
            println!("fkd-eval: NOT FIT TO DRIVE ({} problems, {}/{tag}_fitness.md):", why.len(), out.display());
            for w in &why {
                println!("  {w}");
            }
            std::process::exit(3);
        }
    }
    Ok(())
}

fn connect(a: ConnectArgs) -> Res<()> {
    let cfg = setup(&a.common)?;
    let spec = ConnectSpec {
        controllers: controllers(&a.controllers, &a.common)?,
        racing_line: a.racing_line.clone(),
        start: a.start,
        goal: a.goal,
        max_s: a.max_time,
        goal_tol_m: a.goal_tol,
        rest_mps: a.rest_speed,
        settle_s: a.settle,
        jobs: a.common.jobs,
    };
    let tag = a.common.tag.clone().unwrap_or_else(|| "connect".into());
    let wall = Instant::now();
    let mut runs = connect_all(&cfg, &spec, &|r| {
        eprintln!(
            "fkd-eval connect {} ({}): reached {}, time to goal {}, peak {:.2} m/s, final error {:.3} m / {:.3} rad{}",
            r.controller,
            r.method,
            r.reached,
            r.time_to_goal_s.map_or("-".into(), |t| format!("{t:.2} s")),
            r.peak_speed_mps,
            r.final_position_error_m,
            r.final_heading_error_rad,
            r.outcome.error.as_ref().map_or(String::new(), |e| format!(": {e}"))
        );
    });
    let wall_s = wall.elapsed().as_secs_f64();
    let out = &a.common.out;
    let tdir = out.join("traces").join(&tag);
    std::fs::create_dir_all(&tdir)?;
    for r in &mut runs {
        let f = tdir.join(format!("{}.csv", r.controller));
        r.outcome.write_trace(&f, out).map_err(|e| format!("{}: {e}", f.display()))?;
    }
    let json = serde_json::json!({
        "experiment": "connect",
        "meta": meta(&a.common, wall_s),
        "racing_line": spec.racing_line.display().to_string(),
        "start": [spec.start.0, spec.start.1, spec.start.2],
        "goal": [spec.goal.0, spec.goal.1, spec.goal.2],
        "goal_tol_m": spec.goal_tol_m,
        "rest_mps": spec.rest_mps,
        "settle_s": spec.settle_s,
        "max_s": spec.max_s,
        "traces": tdir.display().to_string(),
        "runs": runs,
    });
    write(&out.join(format!("{tag}.json")), &(serde_json::to_string_pretty(&json)? + "\n"))?;
    write(&out.join(format!("{tag}.csv")), &connect_csv(&runs))?;
    write(&out.join(format!("{tag}_summary.md")), &connect_markdown(&runs, &spec))?;
    eprintln!("fkd-eval: connect, {} controllers in {wall_s:.1} s -> {}/{tag}.json", runs.len(), out.display());
    Ok(())
}
