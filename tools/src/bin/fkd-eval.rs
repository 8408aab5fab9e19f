//! `fkd-eval`: the experiment harness. `follow`: every controller on every path at every speed for N laps;
//! `connect`: the optimal-connectivity task; `lead`: the updater lead that drives a model best on a car. All in
//! lockstep simulated time, measured on the ground truth; JSON + CSV with every lap / run, and a Markdown summary.

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::{Args, Parser, Subcommand};
use fkd_common::cli::{exit_on_error, parse_pose, SystemArgs};
use fkd_common::config::ConfigFile;
use fkd_tools::closed_loop::Controller;
use fkd_tools::eval::{
    choose_lead, connect_all, connect_csv, connect_markdown, fitness, follow_all, follow_laps_csv, follow_markdown,
    lead_hf_ratios, lead_markdown, ConnectSpec, FitnessBounds, FollowRun, FollowSpec, LeadTrial,
};
use fkd_updater::UpdaterConfig;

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
    /// The updater lead ([updater] epsilon_s) for a model on a car: one controller drives the paths at the
    /// speeds once per lead; the lead with the lowest mean worst-lap Hausdorff distance (every run completed,
    /// none weaving beyond --max-steer-hf, steering HF at most --max-steer-hf-ratio times the smoothest lead's)
    /// is written to OUT/TAG.toml, an override file to drive with; OUT/TAG.json, OUT/TAG.md. With
    /// --fit-hausdorff, also the deployment check on the chosen lead's runs (follow's files under --fit-tag).
    /// Exit status 3 when no lead completes every run, or the check says not fit.
    Lead(LeadArgs),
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
    #[command(flatten)]
    fit: FitArgs,
    #[command(flatten)]
    common: Common,
}

/// The deployment check's bounds (follow, and lead on the chosen lead's runs).
#[derive(Args, Debug)]
struct FitArgs {
    /// Deployment check: after the runs, say whether the controller is fit to drive: every run completes its
    /// laps, every lap within this Hausdorff distance [m] and ...
    #[arg(long, value_name = "M")]
    fit_hausdorff: Option<f64>,
    /// ... every run's steering high-frequency RMS (weaving) at most this [rad/s]. Writes OUT/TAG_fitness.md;
    /// exit status 3 when not fit.
    #[arg(long, value_name = "RAD_PER_S", default_value_t = 1.0, requires = "fit_hausdorff")]
    fit_steer_hf: f64,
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
struct LeadArgs {
    /// The controller that drives (its model from --fkd-model).
    #[arg(long, default_value = "optim-fkd")]
    controller: String,
    /// Comma-separated path CSV files (seeded random paths, never the ones the model will be judged on).
    #[arg(long, value_delimiter = ',', required = true)]
    paths: Vec<PathBuf>,
    /// Comma-separated desired speeds [m/s].
    #[arg(long, value_delimiter = ',', default_value = "1.5,2.5")]
    speeds: Vec<f64>,
    #[arg(long, default_value_t = 1)]
    laps: usize,
    /// Comma-separated leads to try [s] (the executor runs at 20 Hz: steps of a quarter of its period).
    #[arg(long, value_delimiter = ',', default_value = "0.0375,0.05,0.0625,0.075,0.0875,0.1,0.1125")]
    leads: Vec<f64>,
    /// A lead with a run whose steering high-frequency RMS is above this (weaving) is never chosen [rad/s]
    /// (scripts/fitness passes the deployment check's bound).
    #[arg(long, value_name = "RAD_PER_S")]
    max_steer_hf: Option<f64>,
    /// The configured lead (from the configs) is kept unless another one's score is lower by more than this
    /// fraction.
    #[arg(long, default_value_t = 0.02)]
    margin: f64,
    /// A lead whose steering HF max is above this many times the smoothest lead's is never chosen (a stability
    /// margin: a lead that tracks these paths better only by steering harder weaves on sharper ones).
    #[arg(long, value_name = "RATIO", default_value_t = 1.2)]
    max_steer_hf_ratio: f64,
    #[command(flatten)]
    fit: FitArgs,
    /// With --fit-hausdorff: the deployment check judges the chosen lead's runs on these of the --paths
    /// (comma-separated; default all of them), written as `follow` writes them under --fit-tag: the same runs a
    /// `follow --config OUT/TAG.toml` would drive again (the lockstep is deterministic).
    #[arg(long, value_delimiter = ',', requires = "fit_hausdorff")]
    fit_paths: Vec<PathBuf>,
    /// The prefix of the deployment check's files (OUT/FIT_TAG.json, OUT/FIT_TAG_fitness.md, ...).
    #[arg(long, default_value = "fitness", requires = "fit_hausdorff")]
    fit_tag: String,
    #[command(flatten)]
    common: Common,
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
        Cmd::Lead(a) => lead(a),
    }
}

fn progress_line(n: usize, total: usize, r: &FollowRun) -> String {
    let h = r.mean.map_or(String::new(), |m| format!(", Hausdorff {:.3} m", m.hausdorff_m));
    format!(
        "[{n}/{total}] {} {} {} m/s: {} ({}/{} laps{h}; solve p50 {:.2} ms; {:.1} s sim in {:.1} s){}",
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
    )
}

fn check_laps_speeds(laps: usize, speeds: &[f64]) -> Res<()> {
    if laps == 0 {
        return Err("--laps 0: expected at least 1".into());
    }
    if let Some(v) = speeds.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
        return Err(format!("--speeds: {v} is not a positive speed").into());
    }
    Ok(())
}

fn follow(a: FollowArgs) -> Res<()> {
    let cfg = setup(&a.common)?;
    check_laps_speeds(a.laps, &a.speeds)?;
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
        eprintln!("fkd-eval {}", progress_line(n, total, r));
    })?;
    let wall_s = wall.elapsed().as_secs_f64();
    write_follow(&a.common, &tag, &spec, &mut runs, wall_s)?;
    if let Some(h) = a.fit.fit_hausdorff {
        let b = FitnessBounds { max_hausdorff_m: h, max_steer_hf_radps: a.fit.fit_steer_hf };
        if !deployment_check(&a.common, &tag, &runs, b, "")? {
            std::process::exit(3);
        }
    }
    Ok(())
}

/// `follow`'s files of `runs` (driven as `spec` says): OUT/traces/TAG/, OUT/TAG.json, OUT/TAG_laps.csv,
/// OUT/TAG_summary.md.
fn write_follow(c: &Common, tag: &str, spec: &FollowSpec, runs: &mut [FollowRun], wall_s: f64) -> Res<()> {
    let out = &c.out;
    let tdir = out.join("traces").join(tag);
    std::fs::create_dir_all(&tdir)?;
    for r in runs.iter_mut() {
        let f = tdir.join(format!("{}__{}__{}.csv", r.path, r.controller, r.speed_mps));
        r.outcome.write_trace(&f, out).map_err(|e| format!("{}: {e}", f.display()))?;
    }
    let json = serde_json::json!({
        "experiment": "follow",
        "meta": meta(c, wall_s),
        "controllers": spec.controllers.iter().map(|c| c.name()).collect::<Vec<_>>(),
        "paths": spec.paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "speeds": spec.speeds,
        "laps": spec.laps,
        "laps_for": spec.laps_for.iter().map(|(n, l)| serde_json::json!({"controller": n, "laps": l})).collect::<Vec<_>>(),
        "traces": tdir.display().to_string(),
        "runs": runs,
    });
    write(&out.join(format!("{tag}.json")), &(serde_json::to_string_pretty(&json)? + "\n"))?;
    write(&out.join(format!("{tag}_laps.csv")), &follow_laps_csv(runs))?;
    write(&out.join(format!("{tag}_summary.md")), &follow_markdown(runs))?;
    let bad = runs.iter().filter(|r| r.status != "ok").count();
    eprintln!("fkd-eval: {} runs ({bad} not ok) in {wall_s:.1} s -> {}/{tag}.json", runs.len(), out.display());
    Ok(())
}

/// The deployment check of `runs` within `b`: OUT/TAG_fitness.md and the verdict on stdout; `with` is added to
/// the configs in the file's header (the lead the runs drove with). True when fit to drive.
fn deployment_check(c: &Common, tag: &str, runs: &[FollowRun], b: FitnessBounds, with: &str) -> Res<bool> {
    let (h, hf) = (b.max_hausdorff_m, b.max_steer_hf_radps);
    let (fit, why) = fitness(runs, b);
    let mut text = format!(
        "# Deployment check\n\n{} runs (bounds: every lap within {h} m Hausdorff, steering HF <= {hf} rad/s, all \
         laps completed; configs {:?}{with}, model {})\n\n",
        runs.len(),
        c.sys.configs,
        c.fkd_model.display()
    );
    text.push_str(&follow_markdown(runs));
    text.push_str(if fit { "\n**FIT TO DRIVE**\n" } else { "\n**NOT FIT TO DRIVE**:\n" });
    for w in &why {
        text.push_str(&format!("- {w}\n"));
    }
    write(&c.out.join(format!("{tag}_fitness.md")), &text)?;
    if fit {
        println!("fkd-eval: FIT TO DRIVE: {} runs within {h} m and {hf} rad/s steering HF", runs.len());
    } else {
        println!("fkd-eval: NOT FIT TO DRIVE ({} problems, {}/{tag}_fitness.md):", why.len(), c.out.display());
        for w in &why {
            println!("  {w}");
        }
    }
    Ok(fit)
}

fn lead(a: LeadArgs) -> Res<()> {
    let cfg = setup(&a.common)?;
    check_laps_speeds(a.laps, &a.speeds)?;
    if let Some(e) = a.leads.iter().find(|e| !(e.is_finite() && (0.0..=1.0).contains(*e))) {
        return Err(format!("--leads: {e} is not a lead in [0, 1] s").into());
    }
    if !(a.margin.is_finite() && a.margin >= 0.0) {
        return Err(format!("--margin {}: expected a fraction >= 0", a.margin).into());
    }
    if !(a.max_steer_hf_ratio.is_finite() && a.max_steer_hf_ratio >= 1.0) {
        return Err(format!("--max-steer-hf-ratio {}: expected a ratio >= 1", a.max_steer_hf_ratio).into());
    }
    if let Some(p) = a.fit_paths.iter().find(|p| !a.paths.contains(p)) {
        return Err(format!(
            "--fit-paths {}: not one of --paths (the check judges runs the sweep drives)",
            p.display()
        )
        .into());
    }
    let current_s = cfg.section::<UpdaterConfig>("updater")?.epsilon_s;
    let spec = FollowSpec {
        controllers: controllers(std::slice::from_ref(&a.controller), &a.common)?,
        paths: a.paths.clone(),
        speeds: a.speeds.clone(),
        laps: a.laps,
        laps_for: Vec::new(),
        jobs: a.common.jobs,
        trace_hz: 20.0,
        record_dir: None,
    };
    let tag = a.common.tag.clone().unwrap_or_else(|| "lead".into());
    let wall = Instant::now();
    let per = spec.paths.len() * spec.speeds.len();
    let (mut trials, mut trial_wall_s) = (Vec::new(), Vec::new());
    for &e in &a.leads {
        let t0 = Instant::now();
        let mut c = cfg.clone();
        c.set("updater.epsilon_s", toml::Value::Float(e), "fkd-eval lead --leads")?;
        let done = std::sync::atomic::AtomicUsize::new(0);
        let runs = follow_all(&c, &spec, &|r| {
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            eprintln!("fkd-eval lead {e} s {}", progress_line(n, per, r));
        })?;
        let t = LeadTrial::new(e, runs, a.max_steer_hf.unwrap_or(f64::INFINITY));
        eprintln!(
            "fkd-eval lead {e} s: {}, steering HF max {:.2} rad/s",
            t.score_m.map_or("a run did not complete its laps or weaved: not eligible".into(), |s| format!(
                "mean worst-lap Hausdorff {s:.4} m"
            )),
            t.steer_hf_max_radps
        );
        trials.push(t);
        trial_wall_s.push(t0.elapsed().as_secs_f64());
    }
    let wall_s = wall.elapsed().as_secs_f64();
    lead_hf_ratios(&mut trials);
    let chosen = choose_lead(&trials, current_s, a.margin, a.max_steer_hf_ratio);
    let out = &a.common.out;
    let json = serde_json::json!({
        "experiment": "lead",
        "meta": meta(&a.common, wall_s),
        "controller": a.controller,
        "paths": spec.paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "speeds": spec.speeds,
        "laps": spec.laps,
        "configured_epsilon_s": current_s,
        "margin": a.margin,
        "max_steer_hf_ratio": a.max_steer_hf_ratio,
        "chosen_epsilon_s": chosen.map(|i| trials[i].epsilon_s),
        "trials": trials,
    });
    write(&out.join(format!("{tag}.json")), &(serde_json::to_string_pretty(&json)? + "\n"))?;
    let model = a.common.fkd_model.display();
    let mut md = format!(
        "# The updater lead\n\n{} with {model}, {per} runs of {} lap(s) per lead (configs {:?}); the configured \
         lead {current_s} s is kept unless another scores more than {:.0} % lower. Score: the mean over the runs of \
         the worst lap's Hausdorff distance; a lead with a run that does not complete its laps{} is not eligible \
         (-), nor is one whose steering HF max is above {} times the smoothest scored lead's (the stability \
         margin).\n\n",
        a.controller,
        spec.laps,
        a.common.sys.configs,
        a.margin * 100.0,
        a.max_steer_hf.map_or(String::new(), |b| format!(" or weaves (steering HF above {b} rad/s)")),
        a.max_steer_hf_ratio
    );
    md.push_str(&lead_markdown(&trials, chosen, current_s, a.max_steer_hf_ratio));
    let Some(i) = chosen else {
        md.push_str("\n**No lead completed every run**: the model does not hold these paths on this car.\n");
        write(&out.join(format!("{tag}.md")), &md)?;
        println!("fkd-eval: lead: no lead completed every run ({}/{tag}.md)", out.display());
        std::process::exit(3);
    };
    let e = trials[i].epsilon_s;
    md.push_str(&format!("\n**Chosen: {e} s** ({}/{tag}.toml)\n", out.display()));
    write(&out.join(format!("{tag}.md")), &md)?;
    let toml = format!(
        "# The updater lead for {model} on this car: fkd-eval lead chose it ({} with each of {:?} s on {per} runs, \
         lowest mean worst-lap Hausdorff among the leads steering at most {}x as hard as the smoothest; \
         {}/{tag}.md). Pass this file with --config after the car's own.\n\
         [updater]\nepsilon_s = {e}\n",
        a.controller,
        a.leads,
        a.max_steer_hf_ratio,
        out.display()
    );
    write(&out.join(format!("{tag}.toml")), &toml)?;
    println!(
        "fkd-eval: lead {e} s (configured {current_s} s; mean worst-lap Hausdorff {:.4} m) -> {}/{tag}.toml",
        trials[i].score_m.unwrap_or(f64::NAN),
        out.display()
    );
    if let Some(h) = a.fit.fit_hausdorff {
        // The chosen lead's runs on the check's paths, as `follow --config OUT/TAG.toml` would drive them again.
        let paths = if a.fit_paths.is_empty() { spec.paths.clone() } else { a.fit_paths.clone() };
        let keep: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
        let mut runs: Vec<FollowRun> =
            std::mem::take(&mut trials[i].runs).into_iter().filter(|r| keep.contains(&r.path_file)).collect();
        let fspec = FollowSpec { paths, ..spec };
        write_follow(&a.common, &a.fit_tag, &fspec, &mut runs, trial_wall_s[i])?;
        let b = FitnessBounds { max_hausdorff_m: h, max_steer_hf_radps: a.fit.fit_steer_hf };
        let with = format!(" with the chosen lead {e} s ({}/{tag}.toml)", out.display());
        if !deployment_check(&a.common, &a.fit_tag, &runs, b, &with)? {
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
