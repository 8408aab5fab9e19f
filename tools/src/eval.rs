//! The experiment harness behind `fkd-eval`: every controller on every path at every speed for a number of
//! laps (path following, the paper's Fig. 3 / 4), and the optimal-connectivity task (Fig. 6), all in the
//! planner lockstep ([`crate::closed_loop`]), measured on the ground truth.
//!
//! Path following, per run: the lap metrics of [`crate::metrics`] (Hausdorff, mean distance, 95th percentile
//! |lateral error|, lap time per lap), the planner's wall-clock solve times (p50 / p99 / max), and a status:
//! `ok` (every lap driven, never more than 1 m off the path), `failed` (left the path by more than 1 m: the run
//! stops there and its means are not reported), `incomplete` (fewer laps than asked within the time limit),
//! `error` (the controller could not be built or planned nothing).
//!
//! Connectivity, per controller: from a start state at rest to a goal state at rest; the optimizers solve
//! eq. 9 (`Connector`), the IKD follows a racing line with a speed profile (a path CSV with a speed column).
//! Time to goal is counted from the first motion to the first sample within `goal_tol_m` of the goal slower
//! than `rest_mps`; the final errors are those at the end of the run (`settle_s` after reaching, or the time
//! limit).

use std::path::{Path as FsPath, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use fkd_common::config::ConfigFile;
use fkd_common::geometry::wrap_angle;
use fkd_common::geometry::Path;
use serde::Serialize;

use crate::closed_loop::{
    build_planner, build_reach_planner, is_optimizer, load_path, planner_outcome, run_laps, Controller, LapRun,
};
use crate::lockstep::{Lockstep, LockstepError, LockstepStats, PlannerStats, Trace};
use crate::metrics::{quantile, LapMetrics};

/// Wall-clock solve times of a run.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct SolveStats {
    pub count: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    /// Gauss-Newton iterations per successful solve, mean (0: a planner without iterations).
    pub mean_iterations: f64,
}

impl SolveStats {
    /// From every solve's wall-clock time and the driver's counts (the iterations of the successful solves).
    pub fn of(times_s: &[f64], planner: &PlannerStats) -> Self {
        if times_s.is_empty() {
            return Self::default();
        }
        let mut v: Vec<f64> = times_s.iter().map(|t| t * 1e3).collect();
        let mean_ms = v.iter().sum::<f64>() / v.len() as f64;
        let p50_ms = quantile(&mut v, 0.5);
        let p99_ms = quantile(&mut v, 0.99);
        let ok = planner.solves - planner.plan_errors;
        let mean_iterations = if ok == 0 { 0.0 } else { planner.iterations as f64 / ok as f64 };
        Self { count: v.len(), p50_ms, p99_ms, max_ms: v[v.len() - 1], mean_ms, mean_iterations }
    }
}

/// What every run (follow or connect) reports about the planner and the simulation, and its trace.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RunOutcome {
    pub solve: SolveStats,
    pub plan_errors: u64,
    pub sim_seconds: f64,
    pub wall_seconds: f64,
    /// Why the run could not start, or else the planner's last error.
    pub error: Option<String>,
    /// Where the trace was written (set by [`RunOutcome::write_trace`]).
    pub trace_file: Option<String>,
    /// Weaving: RMS of the commanded steering rate above its 0.5 s moving mean [rad/s] ([`steer_hf_rms`]).
    pub steer_hf_rms_radps: f64,
    /// The online model correction's gains at the end of the run (`[optimizer.correction]`; absent: off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub correction: Option<fkd_optimizer::correction::Gains>,
    /// The hindcasts those gains rest on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub correction_hindcasts: Option<u64>,
    /// Ground truth `t, x, y, vx` at the trace rate (written to its own CSV, not to the JSON).
    #[serde(skip)]
    pub trace: Vec<[f64; 4]>,
}

impl RunOutcome {
    /// The outcome of a finished lockstep run: its solve times, counters, the planner's last error (unless an
    /// error is already recorded) and its ground truth decimated to `trace_hz`.
    pub fn record(
        &mut self,
        solve_times_s: &[f64],
        stats: &LockstepStats,
        last_error: Option<String>,
        trace: &Trace,
        trace_hz: f64,
    ) {
        self.solve = SolveStats::of(solve_times_s, &stats.planner);
        self.plan_errors = stats.planner.plan_errors;
        self.sim_seconds = stats.sim_seconds;
        if self.error.is_none() {
            self.error = last_error;
        }
        self.trace = decimate(trace, trace_hz);
        self.steer_hf_rms_radps = steer_hf_rms(&trace.actuation);
        (self.correction, self.correction_hindcasts) = stats.planner.correction.unzip();
    }

    /// Writes the trace as CSV to `file` and records its path relative to `out`.
    pub fn write_trace(&mut self, file: &FsPath, out: &FsPath) -> std::io::Result<()> {
        std::fs::write(file, trace_csv(&self.trace))?;
        self.trace_file = Some(file.strip_prefix(out).unwrap_or(file).display().to_string());
        Ok(())
    }
}

/// The high-frequency energy of the steering a run commanded: the RMS over the run of the steering rate
/// (between consecutive executor periods, `steer` after the executor's limits) minus its centred moving
/// mean over 0.5 s (11 periods at 20 Hz). Following a path's curvature changes the rate slowly and leaves
/// little; a controller that weaves or chatters (the rate flips sign period after period) leaves most of its
/// rate in it. Braking periods are skipped. NaN with fewer than 12 driving periods.
pub fn steer_hf_rms(actuation: &[fkd_common::Actuation]) -> f64 {
    const HALF: usize = 5;
    let drive: Vec<&fkd_common::Actuation> =
        actuation.iter().filter(|a| a.mode != fkd_common::actuation_mode::BRAKE).collect();
    let rate: Vec<f64> = drive
        .windows(2)
        .filter_map(|w| {
            let dt = w[1].t_ns.saturating_sub(w[0].t_ns) as f64 * 1e-9;
            (dt > 0.0 && dt < 0.2).then(|| (w[1].steer - w[0].steer) / dt)
        })
        .collect();
    if rate.len() < 2 * HALF + 1 {
        return f64::NAN;
    }
    let mut sum = 0.0;
    let mut n = 0usize;
    for i in HALF..rate.len() - HALF {
        let mean = rate[i - HALF..=i + HALF].iter().sum::<f64>() / (2 * HALF + 1) as f64;
        sum += (rate[i] - mean).powi(2);
        n += 1;
    }
    (sum / n as f64).sqrt()
}

/// The bounds of the deployment check ([`fitness`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitnessBounds {
    /// Every lap of every run within this Hausdorff distance of the path [m].
    pub max_hausdorff_m: f64,
    /// Every run's steering high-frequency RMS ([`steer_hf_rms`]) at most this [rad/s].
    pub max_steer_hf_radps: f64,
}

/// The deployment check's verdict on a set of runs: fit to drive when every run completed its laps within
/// the bounds; else every reason, one per run and bound.
pub fn fitness(runs: &[FollowRun], b: FitnessBounds) -> (bool, Vec<String>) {
    let mut why = Vec::new();
    for r in runs {
        let case = format!("{} {} at {} m/s", r.controller, r.path, r.speed_mps);
        if r.status != "ok" {
            why.push(format!("{case}: {} ({}/{} laps)", r.status, r.laps_completed, r.laps_requested));
            continue;
        }
        let h = r.worst_hausdorff_m.unwrap_or(f64::NAN);
        if !(h <= b.max_hausdorff_m) {
            why.push(format!("{case}: Hausdorff {h:.3} m > {:.3} m (tracking)", b.max_hausdorff_m));
        }
        let hf = r.outcome.steer_hf_rms_radps;
        if !(hf <= b.max_steer_hf_radps) {
            why.push(format!("{case}: steering HF {hf:.2} rad/s > {:.2} rad/s (weaving)", b.max_steer_hf_radps));
        }
    }
    (why.is_empty() && !runs.is_empty(), why)
}

/// One updater lead (`[updater] epsilon_s`) tried by `fkd-eval lead`: the runs driven with it and their score.
#[derive(Debug, Clone, Serialize)]
pub struct LeadTrial {
    /// The lead [s].
    pub epsilon_s: f64,
    /// [`lead_score`] of the runs: `None` when one of them did not complete its laps.
    pub score_m: Option<f64>,
    /// The highest steering high-frequency RMS over the runs [rad/s].
    pub steer_hf_max_radps: f64,
    /// `steer_hf_max_radps` over the lowest one among the scored leads (the smoothest lead): how much more this
    /// lead steers at high frequency than it, for the sweep's JSON ([`lead_hf_ratios`] fills it; `None` when no
    /// lead is scored). [`choose_lead`] and [`lead_markdown`] compute it themselves.
    pub steer_hf_ratio: Option<f64>,
    pub runs: Vec<FollowRun>,
}

impl LeadTrial {
    /// A trial of lead `epsilon_s` with its runs, scored by [`lead_score`] (ratio unset: [`lead_hf_ratios`]).
    pub fn new(epsilon_s: f64, runs: Vec<FollowRun>, max_steer_hf_radps: f64) -> Self {
        let score_m = lead_score(&runs, max_steer_hf_radps);
        let steer_hf_max_radps = runs.iter().map(|r| r.outcome.steer_hf_rms_radps).fold(f64::NAN, f64::max);
        Self { epsilon_s, score_m, steer_hf_max_radps, steer_hf_ratio: None, runs }
    }
}

/// A lead's score: the mean over the runs of each run's worst lap's Hausdorff distance [m]; `None` when there
/// are no runs, one did not complete its laps or one weaves (steering HF above `max_steer_hf_radps`, the
/// deployment check's bound): such a lead is never chosen.
pub fn lead_score(runs: &[FollowRun], max_steer_hf_radps: f64) -> Option<f64> {
    if runs.is_empty() {
        return None;
    }
    let mut sum = 0.0;
    for r in runs {
        if r.outcome.steer_hf_rms_radps > max_steer_hf_radps {
            return None;
        }
        sum += r.worst_hausdorff_m.filter(|h| r.status == "ok" && h.is_finite())?;
    }
    Some(sum / runs.len() as f64)
}

/// The lowest steering HF max among the scored trials (the smoothest lead's); `None` when no trial is scored.
fn smoothest_hf(trials: &[LeadTrial]) -> Option<f64> {
    let s = trials
        .iter()
        .filter(|t| t.score_m.is_some() && t.steer_hf_max_radps.is_finite())
        .map(|t| t.steer_hf_max_radps)
        .fold(f64::INFINITY, f64::min);
    s.is_finite().then_some(s.max(1e-9))
}

/// Sets each trial's `steer_hf_ratio` (for the sweep's JSON): its steering HF max over the smoothest scored
/// lead's.
pub fn lead_hf_ratios(trials: &mut [LeadTrial]) {
    let smoothest = smoothest_hf(trials);
    for t in trials.iter_mut() {
        t.steer_hf_ratio = smoothest.map(|s| t.steer_hf_max_radps / s);
    }
}

/// The lead to drive with, as an index into `trials`: among the scored leads whose steering HF max is at most
/// `max_hf_ratio` times the smoothest lead's (a lead that tracks these paths better only by steering harder is
/// near the edge of weaving, and weaves on sharper ones: docs/training.md "A stability margin for the lead"),
/// the lowest score, except that the configured lead `current_s`, when it is one of them, is kept unless the
/// best score is lower than its own by more than the fraction `margin` (a change of lead has to buy something).
/// `None` when no lead is eligible.
pub fn choose_lead(trials: &[LeadTrial], current_s: f64, margin: f64, max_hf_ratio: f64) -> Option<usize> {
    let smoothest = smoothest_hf(trials);
    let eligible =
        |t: &LeadTrial| t.score_m.filter(|_| smoothest.is_some_and(|s| t.steer_hf_max_radps / s <= max_hf_ratio));
    let (best, best_score) = trials
        .iter()
        .enumerate()
        .filter_map(|(i, t)| eligible(t).map(|s| (i, s)))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    let current = trials.iter().position(|t| (t.epsilon_s - current_s).abs() < 1e-9);
    match current.and_then(|c| eligible(&trials[c]).map(|s| (c, s))) {
        Some((c, s)) if s <= best_score * (1.0 + margin) => Some(c),
        _ => Some(best),
    }
}

/// The Markdown table of a lead sweep: one row per lead, the chosen and the configured one marked.
pub fn lead_markdown(trials: &[LeadTrial], chosen: Option<usize>, current_s: f64, max_hf_ratio: f64) -> String {
    let mut s = String::from(
        "| lead ε [s] | mean worst-lap Hausdorff [m] | worst run [m] | steering HF max [rad/s] | × the smoothest lead's \
         | runs completed | |\n|---|---|---|---|---|---|---|\n",
    );
    let smoothest = smoothest_hf(trials);
    for (i, t) in trials.iter().enumerate() {
        let worst =
            t.runs.iter().filter_map(|r| r.worst_hausdorff_m.filter(|_| r.status == "ok")).fold(f64::NAN, f64::max);
        let hf = t.steer_hf_max_radps;
        let ok = t.runs.iter().filter(|r| r.status == "ok").count();
        let mut mark = Vec::new();
        if Some(i) == chosen {
            mark.push("**chosen**");
        }
        if (t.epsilon_s - current_s).abs() < 1e-9 {
            mark.push("configured");
        }
        let ratio = smoothest.map(|s| t.steer_hf_max_radps / s);
        if t.score_m.is_some() && ratio.is_some_and(|r| r > max_hf_ratio) {
            mark.push("steers harder: not eligible");
        }
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {ok} of {} | {} |\n",
            t.epsilon_s,
            t.score_m.map_or("-".into(), |v| format!("{v:.4}")),
            f3(worst),
            if hf.is_finite() { format!("{hf:.2}") } else { String::new() },
            ratio.map_or(String::new(), |r| format!("{r:.2}")),
            t.runs.len(),
            mark.join(", ")
        ));
    }
    s
}

/// Means over the laps of a run that succeeded.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LapMeans {
    pub hausdorff_m: f64,
    pub mean_distance_m: f64,
    pub p95_lateral_m: f64,
    pub lap_time_s: f64,
}

/// One path-following run.
#[derive(Debug, Clone, Serialize)]
pub struct FollowRun {
    pub controller: String,
    /// The path file's stem (`figure8`).
    pub path: String,
    pub path_file: String,
    pub speed_mps: f64,
    pub laps_requested: usize,
    pub laps_completed: usize,
    /// `ok`, `failed`, `incomplete` or `error` (module docs).
    pub status: String,
    pub max_distance_m: f64,
    /// Every complete lap (also of a failed run, up to where it failed).
    pub laps: Vec<LapMetrics>,
    /// Means over the laps; only for `ok` runs.
    pub mean: Option<LapMeans>,
    /// The worst lap's Hausdorff distance; only for `ok` runs.
    pub worst_hausdorff_m: Option<f64>,
    #[serde(flatten)]
    pub outcome: RunOutcome,
}

/// What a path-following experiment runs.
#[derive(Debug, Clone)]
pub struct FollowSpec {
    pub controllers: Vec<Controller>,
    pub paths: Vec<PathBuf>,
    pub speeds: Vec<f64>,
    pub laps: usize,
    /// Laps for a controller by name, in place of `laps` (an expensive one, such as the oracle).
    pub laps_for: Vec<(String, usize)>,
    /// Runs in parallel (threads).
    pub jobs: usize,
    /// Ground truth kept in the traces [Hz] (of the sim's `truth_hz`).
    pub trace_hz: f64,
    /// Record every run's streams (fkd-record's format) into this folder as PATH__CONTROLLER__SPEED.fkdlog.
    pub record_dir: Option<PathBuf>,
}

fn stem(p: &FsPath) -> String {
    p.file_stem().map_or_else(|| p.display().to_string(), |s| s.to_string_lossy().into_owned())
}

fn decimate(trace: &Trace, hz: f64) -> Vec<[f64; 4]> {
    let t0 = trace.truth.first().map_or(0, |g| g.t_ns);
    let step_ns = (1e9 / hz.max(1e-3)) as u64;
    let mut next = 0u64;
    let mut out = Vec::new();
    for g in &trace.truth {
        let t = g.t_ns - t0;
        if t >= next {
            out.push([t as f64 * 1e-9, g.state.x, g.state.y, g.state.vx]);
            next = t + step_ns.saturating_sub(step_ns / 10);
        }
    }
    out
}

/// Maps `f` over `items` on `jobs` threads, in order.
pub fn par_map<T: Sync, R: Send>(items: &[T], jobs: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|sc| {
        for _ in 0..jobs.clamp(1, items.len().max(1)) {
            sc.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= items.len() {
                    break;
                }
                let r = f(&items[i]);
                out.lock().expect("no worker panicked")[i] = Some(r);
            });
        }
    });
    out.into_inner().expect("no worker panicked").into_iter().map(|r| r.expect("every item ran")).collect()
}

/// The simulated time a run may take: twice the laps at speed, plus 10 s.
pub fn max_time_s(path: &Path, laps: usize, speed: f64) -> f64 {
    2.0 * laps as f64 * path.length / speed + 10.0
}

/// One path-following run of `controller` on `path` at `speed` (never an `Err`: a run that cannot start is
/// reported with status `error`).
pub fn follow_one(
    cfg: &ConfigFile,
    controller: &Controller,
    path_file: &FsPath,
    path: &Path,
    speed: f64,
    laps: usize,
    trace_hz: f64,
    record: Option<&FsPath>,
) -> FollowRun {
    let mut run = FollowRun {
        controller: controller.name().to_string(),
        path: stem(path_file),
        path_file: path_file.display().to_string(),
        speed_mps: speed,
        laps_requested: laps,
        laps_completed: 0,
        status: "error".into(),
        max_distance_m: f64::NAN,
        laps: Vec::new(),
        mean: None,
        worst_hausdorff_m: None,
        outcome: RunOutcome::default(),
    };
    let wall = Instant::now();
    let r: Result<LapRun, LockstepError> = build_planner(cfg, controller, path, speed)
        .and_then(|p| run_laps(cfg, p, path, laps, max_time_s(path, laps, speed), record));
    run.outcome.wall_seconds = wall.elapsed().as_secs_f64();
    let lr = match r {
        Ok(lr) => lr,
        Err(e) => {
            run.outcome.error = Some(e.to_string());
            return run;
        }
    };
    let m = &lr.metrics;
    run.laps_completed = m.laps.len().min(laps);
    run.laps = m.laps.iter().take(laps).copied().collect();
    run.max_distance_m = m.max_distance_m;
    run.outcome.record(&lr.solve_times_s, &lr.stats, lr.last_error.clone(), &lr.trace, trace_hz);
    run.status = if m.failed || lr.aborted {
        "failed"
    } else if lr.stats.planner.published == 0 {
        "error"
    } else if run.laps_completed < laps {
        "incomplete"
    } else {
        "ok"
    }
    .into();
    if run.status == "ok" {
        let n = run.laps.len() as f64;
        let mean = |f: fn(&LapMetrics) -> f64| run.laps.iter().map(f).sum::<f64>() / n;
        run.mean = Some(LapMeans {
            hausdorff_m: mean(|l| l.hausdorff_m),
            mean_distance_m: mean(|l| l.mean_distance_m),
            p95_lateral_m: mean(|l| l.p95_lateral_m),
            lap_time_s: mean(|l| l.lap_time_s),
        });
        run.worst_hausdorff_m = Some(run.laps.iter().map(|l| l.hausdorff_m).fold(0.0, f64::max));
    }
    run
}

/// Every run of `spec`, in the order path, speed, controller. `progress` is told each finished run.
pub fn follow_all(
    cfg: &ConfigFile,
    spec: &FollowSpec,
    progress: &(dyn Fn(&FollowRun) + Sync),
) -> Result<Vec<FollowRun>, LockstepError> {
    let paths: Vec<(PathBuf, Path)> =
        spec.paths.iter().map(|f| load_path(f).map(|p| (f.clone(), p))).collect::<Result<_, _>>()?;
    let mut jobs = Vec::new();
    for (pi, _) in paths.iter().enumerate() {
        for &v in &spec.speeds {
            for c in &spec.controllers {
                jobs.push((pi, v, c.clone()));
            }
        }
    }
    Ok(par_map(&jobs, spec.jobs, |(pi, v, c)| {
        let (file, path) = &paths[*pi];
        let laps = spec.laps_for.iter().find(|(n, _)| n == c.name()).map_or(spec.laps, |&(_, l)| l);
        let record = spec.record_dir.as_ref().map(|d| d.join(format!("{}__{}__{v}.fkdlog", stem(file), c.name())));
        let r = follow_one(cfg, c, file, path, *v, laps, spec.trace_hz, record.as_deref());
        progress(&r);
        r
    }))
}

fn f3(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.3}")
    } else {
        String::new()
    }
}

/// Every lap of every run as CSV (a run without a complete lap gets one row with empty lap fields).
pub fn follow_laps_csv(runs: &[FollowRun]) -> String {
    let mut s = String::from(
        "controller,path,speed_mps,status,lap,lap_time_s,hausdorff_m,mean_distance_m,p95_lateral_m,max_lateral_m,\
solve_p50_ms,solve_p99_ms\n",
    );
    for r in runs {
        let head = format!("{},{},{},{}", r.controller, r.path, r.speed_mps, r.status);
        let tail = format!("{},{}", f3(r.outcome.solve.p50_ms), f3(r.outcome.solve.p99_ms));
        if r.laps.is_empty() {
            s.push_str(&format!("{head},,,,,,,{tail}\n"));
        }
        for l in &r.laps {
            s.push_str(&format!(
                "{head},{},{:.3},{:.4},{:.4},{:.4},{:.4},{tail}\n",
                l.lap, l.lap_time_s, l.hausdorff_m, l.mean_distance_m, l.p95_lateral_m, l.max_lateral_m
            ));
        }
    }
    s
}

/// The summary: per path, one row per speed and controller.
pub fn follow_markdown(runs: &[FollowRun]) -> String {
    let mut s = String::new();
    let mut paths: Vec<&str> = runs.iter().map(|r| r.path.as_str()).collect();
    paths.dedup();
    for p in paths {
        s.push_str(&format!(
            "\n**{p}** (means over the laps; `FAILED`: left the path by more than 1 m, not averaged)\n\n\
| v [m/s] | controller | status | laps | Hausdorff [m] | worst lap [m] | mean dist. [m] | p95 \\|lat\\| [m] | lap time [s] | solve p50 / p99 [ms] | steer HF [rad/s] |\n\
|---|---|---|---|---|---|---|---|---|---|---|\n"
        ));
        for r in runs.iter().filter(|r| r.path == p) {
            let solve = if r.outcome.solve.count > 0 {
                format!("{:.2} / {:.2}", r.outcome.solve.p50_ms, r.outcome.solve.p99_ms)
            } else {
                String::new()
            };
            let status = match r.status.as_str() {
                "ok" => "ok".to_string(),
                "failed" => format!("**FAILED** ({:.2} m off)", r.max_distance_m),
                other => format!("**{}**", other.to_uppercase()),
            };
            let (h, w, md, p95, lt) = match &r.mean {
                Some(m) => (
                    f3(m.hausdorff_m),
                    f3(r.worst_hausdorff_m.unwrap_or(f64::NAN)),
                    f3(m.mean_distance_m),
                    f3(m.p95_lateral_m),
                    format!("{:.2}", m.lap_time_s),
                ),
                None => Default::default(),
            };
            s.push_str(&format!(
                "| {} | {} | {status} | {}/{} | {h} | {w} | {md} | {p95} | {lt} | {solve} | {} |\n",
                r.speed_mps,
                r.controller,
                r.laps_completed,
                r.laps_requested,
                f3(r.outcome.steer_hf_rms_radps)
            ));
        }
    }
    s
}

/// The driven trace as CSV: `t_s,x,y,vx`.
pub fn trace_csv(trace: &[[f64; 4]]) -> String {
    let mut s = String::from("t_s,x,y,vx\n");
    for p in trace {
        s.push_str(&format!("{:.3},{:.4},{:.4},{:.3}\n", p[0], p[1], p[2], p[3]));
    }
    s
}

/// What the connectivity experiment runs.
#[derive(Debug, Clone)]
pub struct ConnectSpec {
    pub controllers: Vec<Controller>,
    /// The racing line (with a speed column) the IKD follows.
    pub racing_line: PathBuf,
    /// Start and goal: x, y [m], heading [rad], both at rest.
    pub start: (f64, f64, f64),
    pub goal: (f64, f64, f64),
    pub max_s: f64,
    pub goal_tol_m: f64,
    pub rest_mps: f64,
    pub settle_s: f64,
    pub jobs: usize,
}

/// One connectivity run.
#[derive(Debug, Clone, Serialize)]
pub struct ConnectRun {
    pub controller: String,
    /// `connector (eq. 9)` or `racing line`.
    pub method: String,
    pub reached: bool,
    /// From the first motion to within the goal tolerance at rest [s].
    pub time_to_goal_s: Option<f64>,
    /// The first time within the goal tolerance at any speed, from the first motion [s].
    pub time_first_within_s: Option<f64>,
    pub peak_speed_mps: f64,
    pub final_x: f64,
    pub final_y: f64,
    pub final_position_error_m: f64,
    pub final_heading_error_rad: f64,
    pub final_speed_mps: f64,
    pub path_length_m: f64,
    #[serde(flatten)]
    pub outcome: RunOutcome,
}

/// One connectivity run of `controller` (never an `Err`: failures are in the run).
pub fn connect_one(cfg: &ConfigFile, spec: &ConnectSpec, controller: &Controller) -> ConnectRun {
    let method = if is_optimizer(controller) { "connector (eq. 9)" } else { "racing line" };
    let mut run = ConnectRun {
        controller: controller.name().into(),
        method: method.into(),
        reached: false,
        time_to_goal_s: None,
        time_first_within_s: None,
        peak_speed_mps: 0.0,
        final_x: f64::NAN,
        final_y: f64::NAN,
        final_position_error_m: f64::NAN,
        final_heading_error_rad: f64::NAN,
        final_speed_mps: f64::NAN,
        path_length_m: 0.0,
        outcome: RunOutcome::default(),
    };
    let wall = Instant::now();
    let r = connect_run(cfg, spec, controller, &mut run);
    run.outcome.wall_seconds = wall.elapsed().as_secs_f64();
    if let Err(e) = r {
        run.outcome.error = Some(e.to_string());
    }
    run
}

fn connect_run(
    cfg: &ConfigFile,
    spec: &ConnectSpec,
    controller: &Controller,
    run: &mut ConnectRun,
) -> Result<(), LockstepError> {
    let planner = if is_optimizer(controller) {
        build_reach_planner(cfg, controller, spec.goal)?
    } else {
        let line = load_path(&spec.racing_line)?;
        if line.speed.is_none() {
            return Err(LockstepError::Param(format!(
                "{}: the racing line needs a speed column (x,y,v)",
                spec.racing_line.display()
            )));
        }
        let v0 = line.speed.as_ref().map_or(0.0, |v| v.iter().copied().fold(0.0, f64::max));
        build_planner(cfg, controller, &line, v0)?
    };
    let mut cfg = cfg.clone();
    for (k, v) in
        [("sim.initial_x", spec.start.0), ("sim.initial_y", spec.start.1), ("sim.initial_theta", spec.start.2)]
    {
        cfg.set(k, toml::Value::Float(v), "the connectivity start")?;
    }
    let mut sys = Lockstep::with_planner(&cfg, 1_000_000_000, planner)?;
    let mut trace = Trace::default();
    let (gx, gy, gth) = spec.goal;
    let mut seen = 0;
    let mut t_move: Option<u64> = None;
    let mut t_reached: Option<u64> = None;
    let mut t_within: Option<u64> = None;
    let mut last: Option<(f64, f64)> = None;
    let mut t = 0.0;
    while t < spec.max_s {
        sys.run(0.1, &mut trace)?;
        t += 0.1;
        for g in &trace.truth[seen..] {
            let st = &g.state;
            let speed = st.vx.hypot(st.vy);
            run.peak_speed_mps = run.peak_speed_mps.max(speed);
            if let Some((px, py)) = last {
                run.path_length_m += (st.x - px).hypot(st.y - py);
            }
            last = Some((st.x, st.y));
            if t_move.is_none() && speed > 0.02 {
                t_move = Some(g.t_ns);
            }
            let d = (st.x - gx).hypot(st.y - gy);
            if t_move.is_some() && d < spec.goal_tol_m {
                t_within.get_or_insert(g.t_ns);
                if speed < spec.rest_mps && t_reached.is_none() {
                    t_reached = Some(g.t_ns);
                }
            }
        }
        seen = trace.truth.len();
        if t_reached.is_some_and(|r| sys.now_ns().saturating_sub(r) as f64 * 1e-9 >= spec.settle_s) {
            break;
        }
    }
    let since = |t: Option<u64>| t.zip(t_move).map(|(a, b)| a.saturating_sub(b) as f64 * 1e-9);
    run.reached = t_reached.is_some();
    run.time_to_goal_s = since(t_reached);
    run.time_first_within_s = since(t_within);
    if let Some(g) = trace.truth.last() {
        let st = &g.state;
        run.final_x = st.x;
        run.final_y = st.y;
        run.final_position_error_m = (st.x - gx).hypot(st.y - gy);
        run.final_heading_error_rad = wrap_angle(st.theta - gth).abs();
        run.final_speed_mps = st.vx.hypot(st.vy);
    }
    let (last_error, times) = planner_outcome(&sys);
    run.outcome.record(&times, &sys.stats(), last_error, &trace, 50.0);
    Ok(())
}

/// Every controller of `spec`.
pub fn connect_all(cfg: &ConfigFile, spec: &ConnectSpec, progress: &(dyn Fn(&ConnectRun) + Sync)) -> Vec<ConnectRun> {
    par_map(&spec.controllers, spec.jobs, |c| {
        let r = connect_one(cfg, spec, c);
        progress(&r);
        r
    })
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "—".to_string(), |v| format!("{v:.digits$}"))
}

/// One row per controller.
pub fn connect_csv(runs: &[ConnectRun]) -> String {
    let mut s = String::from(
        "controller,method,reached,time_to_goal_s,time_first_within_s,peak_speed_mps,final_x,final_y,\
final_position_error_m,final_heading_error_rad,final_speed_mps,path_length_m,solve_p50_ms,solve_p99_ms\n",
    );
    for r in runs {
        s.push_str(&format!(
            "{},{},{},{},{},{:.3},{:.4},{:.4},{:.4},{:.4},{:.3},{:.3},{},{}\n",
            r.controller,
            r.method,
            r.reached,
            r.time_to_goal_s.map_or(String::new(), |v| format!("{v:.3}")),
            r.time_first_within_s.map_or(String::new(), |v| format!("{v:.3}")),
            r.peak_speed_mps,
            r.final_x,
            r.final_y,
            r.final_position_error_m,
            r.final_heading_error_rad,
            r.final_speed_mps,
            r.path_length_m,
            f3(r.outcome.solve.p50_ms),
            f3(r.outcome.solve.p99_ms)
        ));
    }
    s
}

/// The connectivity table.
pub fn connect_markdown(runs: &[ConnectRun], spec: &ConnectSpec) -> String {
    let mut s = format!(
        "\nFrom ({}, {}) heading {:.3} rad at rest to ({}, {}) heading {:.3} rad at rest; reached = within {} m of \
the goal and slower than {} m/s; final errors {} s after reaching (or at the {} s limit).\n\n\
| controller | method | reached | time to goal [s] | first within {} m [s] | peak speed [m/s] | final position error [m] | final heading error [rad] | driven length [m] | solve p50 / p99 [ms] |\n\
|---|---|---|---|---|---|---|---|---|---|\n",
        spec.start.0,
        spec.start.1,
        spec.start.2,
        spec.goal.0,
        spec.goal.1,
        spec.goal.2,
        spec.goal_tol_m,
        spec.rest_mps,
        spec.settle_s,
        spec.max_s,
        spec.goal_tol_m
    );
    for r in runs {
        let solve = if r.outcome.solve.count > 0 {
            format!("{:.2} / {:.2}", r.outcome.solve.p50_ms, r.outcome.solve.p99_ms)
        } else {
            String::new()
        };
        let reached = match (&r.outcome.error, r.reached) {
            (_, true) => "yes".to_string(),
            (Some(e), false) => format!("**no** ({e})"),
            (None, false) => "**no**".to_string(),
        };
        s.push_str(&format!(
            "| {} | {} | {reached} | {} | {} | {:.2} | {:.3} | {:.3} | {:.2} | {solve} |\n",
            r.controller,
            r.method,
            opt(r.time_to_goal_s, 2),
            opt(r.time_first_within_s, 2),
            r.peak_speed_mps,
            r.final_position_error_m,
            r.final_heading_error_rad,
            r.path_length_m
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::{actuation_mode, Actuation};

    fn acts(steer: impl Fn(usize) -> f64, n: usize) -> Vec<Actuation> {
        (0..n)
            .map(|k| Actuation {
                t_ns: k as u64 * 50_000_000,
                steer: steer(k),
                mode: actuation_mode::DRIVE,
                ..Default::default()
            })
            .collect()
    }

    #[test]
    fn steering_hf_is_small_for_smooth_steering_and_large_for_chatter() {
        // A slow sweep (0.2 Hz, 0.3 rad) against the same plus a 0.02 rad alternation every period.
        let smooth = acts(|k| 0.3 * (k as f64 * 0.05 * 0.4 * std::f64::consts::PI).sin(), 200);
        let chatter = acts(
            |k| 0.3 * (k as f64 * 0.05 * 0.4 * std::f64::consts::PI).sin() + if k % 2 == 0 { 0.02 } else { -0.02 },
            200,
        );
        let (a, b) = (steer_hf_rms(&smooth), steer_hf_rms(&chatter));
        assert!(a < 0.01, "{a}");
        // A 0.04 rad step every 50 ms is a 0.8 rad/s rate flipping sign.
        assert!((b - 0.8).abs() < 0.1, "{b}");
        // Braking periods are skipped; too few periods give NaN.
        let mut braking = chatter.clone();
        for a in braking.iter_mut() {
            a.mode = actuation_mode::BRAKE;
        }
        assert!(steer_hf_rms(&braking).is_nan());
    }

    /// A one-lap run at 2.5 m/s on `path` with worst Hausdorff `h` (only when ok) and steering HF `hf`.
    fn run(path: &str, status: &str, h: f64, hf: f64) -> FollowRun {
        FollowRun {
            controller: "optim-fkd".into(),
            path: path.into(),
            path_file: String::new(),
            speed_mps: 2.5,
            laps_requested: 1,
            laps_completed: usize::from(status == "ok"),
            status: status.into(),
            max_distance_m: h,
            laps: Vec::new(),
            mean: None,
            worst_hausdorff_m: (status == "ok").then_some(h),
            outcome: RunOutcome { steer_hf_rms_radps: hf, ..Default::default() },
        }
    }

    #[test]
    fn fitness_names_every_run_and_bound_that_fails() {
        let b = FitnessBounds { max_hausdorff_m: 0.1, max_steer_hf_radps: 1.0 };
        assert_eq!(fitness(&[run("a", "ok", 0.05, 0.3), run("b", "ok", 0.09, 0.9)], b), (true, vec![]));
        let (fit, why) =
            fitness(&[run("a", "ok", 0.12, 1.2), run("b", "failed", 1.5, 0.1), run("c", "ok", 0.05, 0.2)], b);
        assert!(!fit);
        assert_eq!(why.len(), 3, "{why:?}");
        assert!(why[0].contains("a at 2.5 m/s") && why[0].contains("0.120 m > 0.100 m"), "{why:?}");
        assert!(why[1].contains("weaving") && why[2].contains("b at 2.5 m/s: failed"), "{why:?}");
        assert!(!fitness(&[], b).0, "no runs is not fit");
    }

    fn lead_run(status: &str, h: f64) -> FollowRun {
        run("p", status, h, 0.0)
    }

    #[test]
    fn a_lead_is_scored_by_its_mean_worst_lap_and_disqualified_by_one_lost_or_weaving_run() {
        let s = lead_score(&[lead_run("ok", 0.02), lead_run("ok", 0.04)], f64::INFINITY).unwrap();
        assert!((s - 0.03).abs() < 1e-12, "{s}");
        assert_eq!(lead_score(&[lead_run("ok", 0.02), lead_run("failed", 0.5)], f64::INFINITY), None);
        assert_eq!(lead_score(&[], f64::INFINITY), None);
        // Weaving disqualifies too, with a bound.
        let mut weave = lead_run("ok", 0.02);
        weave.outcome.steer_hf_rms_radps = 1.2;
        assert_eq!(lead_score(&[weave.clone()], f64::INFINITY), Some(0.02));
        assert_eq!(lead_score(&[weave], 1.0), None);
    }

    /// A scored trial of lead `e` with one run of Hausdorff `h` [m] (`None`: lost) and steering HF `hf` [rad/s].
    fn trial(e: f64, h: Option<f64>, hf: f64) -> LeadTrial {
        let mut r = lead_run(if h.is_some() { "ok" } else { "failed" }, h.unwrap_or(0.9));
        r.outcome.steer_hf_rms_radps = hf;
        LeadTrial::new(e, vec![r], f64::INFINITY)
    }

    /// The choice, from trials whose `steer_hf_ratio` was never filled: it does not depend on it.
    fn choose(t: Vec<LeadTrial>, current_s: f64, margin: f64, ratio: f64) -> Option<usize> {
        assert!(t.iter().all(|t| t.steer_hf_ratio.is_none()));
        choose_lead(&t, current_s, margin, ratio)
    }

    #[test]
    fn the_configured_lead_is_kept_unless_another_is_clearly_better() {
        let t = || vec![trial(0.05, Some(0.0300), 0.4), trial(0.075, Some(0.0305), 0.4), trial(0.1, None, 0.4)];
        // 0.05 is better by 1.6 %, within a 2 % margin: keep the configured 0.075.
        assert_eq!(choose(t(), 0.075, 0.02, 1.2), Some(1));
        // Without the margin, or with 0.05 better by more, the best is chosen.
        assert_eq!(choose(t(), 0.075, 0.0, 1.2), Some(0));
        assert_eq!(
            choose(vec![trial(0.05, Some(0.020), 0.4), trial(0.075, Some(0.030), 0.4)], 0.075, 0.02, 1.2),
            Some(0)
        );
        // A configured lead that was not tried, or lost the path, does not count.
        assert_eq!(choose(t(), 0.0625, 0.02, 1.2), Some(0));
        assert_eq!(choose(t(), 0.1, 0.5, 1.2), Some(0));
        assert_eq!(choose(vec![trial(0.05, None, 0.4), trial(0.1, None, 0.4)], 0.05, 0.02, 1.2), None);
        let tr = vec![trial(0.05, Some(0.03), 0.4), trial(0.1, None, 0.9)];
        let md = lead_markdown(&tr, Some(0), 0.1, 1.2);
        assert!(md.contains("| 0.05 | 0.0300 | 0.030 | 0.40 | 1.00 |") && md.contains("1 of 1 | **chosen** |"), "{md}");
        assert!(md.contains("| 0.1 | - |") && md.contains("0 of 1 | configured |"), "{md}");
    }

    #[test]
    fn a_lead_that_tracks_better_only_by_steering_harder_is_not_chosen() {
        // Car 572's fine-tuned model in its deployment check (stop 41): 0.0375 s scored 17 % below the configured
        // 0.075 s with 1.31 times its steering HF, and weaved on the rounded rectangle at 2.5 m/s (0.182 m).
        let t = || {
            vec![
                trial(0.0375, Some(0.0131), 0.55),
                trial(0.05, Some(0.0157), 0.42),
                trial(0.075, Some(0.0157), 0.42),
                trial(0.1125, Some(0.0229), 0.42),
            ]
        };
        assert_eq!(choose(t(), 0.075, 0.02, 1.2), Some(2), "the stability margin keeps the configured lead");
        assert_eq!(choose(t(), 0.075, 0.02, 1.4), Some(0), "a looser margin lets the harder-steering lead in");
        // Better tracking with smoother steering (car 571's pattern) is still taken.
        let smooth = vec![trial(0.0375, Some(0.0124), 0.38), trial(0.075, Some(0.0163), 0.48)];
        assert_eq!(choose(smooth, 0.075, 0.02, 1.2), Some(0));
        // The smoothest lead is measured among the scored ones only: a lost lead's low HF does not count, and a
        // configured lead that steers too hard is not kept.
        let mut t = vec![trial(0.05, Some(0.020), 0.50), trial(0.075, Some(0.019), 0.70), trial(0.1, None, 0.1)];
        lead_hf_ratios(&mut t);
        assert_eq!(t[0].steer_hf_ratio, Some(1.0));
        assert!((t[1].steer_hf_ratio.unwrap() - 1.4).abs() < 1e-12);
        assert_eq!(choose_lead(&t, 0.075, 0.02, 1.2), Some(0));
        assert!(lead_markdown(&t, Some(0), 0.075, 1.2).contains("configured, steers harder: not eligible"));
    }
}
