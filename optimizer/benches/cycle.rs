//! One path-following cycle (Δt = 1 s, n = 20, figure 8 at 2 m/s) with the learned FKD (ONNX Runtime, one
//! intra-op thread) and with the kinematic bicycle as the baseline, in the same run.
//!
//! The cycles replay state histories recorded along the figure 8 (the sim plant driven by the bicycle
//! follower for one lap), in order, one τ apart, so each cycle is warm-started from the previous one exactly
//! as in the real loop. First a timing loop prints p50 / p99 / max over every replayed cycle, the mean
//! Gauss-Newton iterations and the heap allocations per cycle (a counting allocator); then criterion measures
//! the same cycle (and the batched Jacobian rollout, 41 candidates × 1 s, alone).
//!
//! Model: `models/fkd.onnx` of the repository, else `/tmp/models/fkd.onnx`, else `$FKD_MODEL`; without one
//! the FKD rows are skipped with a message.
//!
//! Last, the connector (eq. 9) on the U-turn (0, 0, π/2) → (−5, 0, 3π/2) at rest, replanning every 0.2 s:
//! histories recorded from the plant driven by the bicycle connector, replayed (the first plan of each run is
//! the cold start over every horizon of `cold_horizons_s`), p50 / p99 / max per plan.
//!
//! `cargo bench -p fkd-optimizer --bench cycle` (add `-- --quick` for a shorter criterion run).

use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use criterion::Criterion;
use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::geometry::Path;
use fkd_common::{Control, State};
use fkd_executor::core::ExecutorConfig;
use fkd_learn::model::{ForwardModel, KinematicBicycle};
use fkd_learn::onnx_model::OnnxFkd;
use fkd_optimizer::{Connector, Goal, OptimizerConfig, PathFollower, Plan, PlanStatus, Planner, SimCar, HISTORY};
use fkd_sim::SimParams;

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;

const TAU: f64 = 0.05;
const TAU_NS: u64 = 50_000_000;
const SPEED: f64 = 2.0;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn model_path() -> Option<PathBuf> {
    let mut c = vec![repo().join("models/fkd.onnx"), PathBuf::from("/tmp/models/fkd.onnx")];
    if let Some(p) = std::env::var_os("FKD_MODEL") {
        c.push(PathBuf::from(p));
    }
    c.into_iter().find(|p| p.is_file())
}

fn bicycle(cfg: &OptimizerConfig) -> KinematicBicycle {
    KinematicBicycle::new(TAU, cfg.limits.wheelbase_m, cfg.limits.max_steer_rad)
}

/// Histories along the figure 8: the plant driven by the bicycle follower for one lap from rest.
fn record(path: &Path, cfg: &OptimizerConfig) -> Vec<[State; HISTORY]> {
    let file = ConfigFile::builtin();
    let mut p = SimParams::from_config(&file).unwrap();
    let (x0, y0, h0, _) = path.at(0.0);
    (p.initial_x, p.initial_y, p.initial_theta) = (x0, y0, h0);
    let e: ExecutorConfig = file.section("executor").unwrap();
    let c: Calibration = file.section("calibration").unwrap();
    let mut car = SimCar::new(&p, e, c, TAU);
    let mut f = PathFollower::new(Box::new(bicycle(cfg)), path.clone(), SPEED, cfg).unwrap();
    let mut hist = [car.state(); HISTORY];
    let mut plan = Plan::new();
    let mut out = Vec::new();
    let steps = (path.length / SPEED / TAU) as usize;
    for k in 0..steps {
        f.plan(&hist, 1_000_000_000 + k as u64 * TAU_NS, &mut plan).unwrap();
        car.step(plan.controls[0]);
        hist.copy_within(1.., 0);
        hist[HISTORY - 1] = car.state();
        if k as f64 * TAU >= 2.0 {
            out.push(hist); // skip the start from rest
        }
    }
    out
}

fn sim_car(x: f64, y: f64, theta: f64) -> SimCar {
    let file = ConfigFile::builtin();
    let mut p = SimParams::from_config(&file).unwrap();
    (p.initial_x, p.initial_y, p.initial_theta) = (x, y, theta);
    let e: ExecutorConfig = file.section("executor").unwrap();
    let c: Calibration = file.section("calibration").unwrap();
    SimCar::new(&p, e, c, TAU)
}

const GOAL: Goal = Goal { x: -5.0, y: 0.0, theta: 3.0 * std::f64::consts::PI / 2.0, v: 0.0 };
const CONNECT_EVERY: usize = 4;

/// Histories of the U-turn (one per replan, every 0.2 s) until the bicycle connector is done.
fn record_u_turn(cfg: &OptimizerConfig) -> Vec<[State; HISTORY]> {
    let mut car = sim_car(0.0, 0.0, std::f64::consts::FRAC_PI_2);
    let mut c = Connector::new(Box::new(bicycle(cfg)), GOAL, cfg).unwrap();
    let mut hist = [car.state(); HISTORY];
    let mut plan = Plan::new();
    let mut out = Vec::new();
    let mut k0 = 0;
    for k in 0..(10.0 / TAU) as usize {
        if k % CONNECT_EVERY == 0 {
            c.plan(&hist, k as u64 * TAU_NS, &mut plan).unwrap();
            if plan.status == PlanStatus::Done {
                break;
            }
            out.push(hist);
            k0 = k;
        }
        car.step(plan.controls.get(k - k0).copied().unwrap_or_default());
        hist.copy_within(1.., 0);
        hist[HISTORY - 1] = car.state();
    }
    out
}

fn connect_report(
    label: &str,
    model: Box<dyn ForwardModel + Send>,
    cfg: &OptimizerConfig,
    hists: &[[State; HISTORY]],
    runs: usize,
) {
    let mut c = Connector::new(model, GOAL, cfg).unwrap();
    let mut plan = Plan::new();
    let (mut t, mut cold, mut iters) = (Vec::new(), Vec::new(), 0u64);
    for _ in 0..runs {
        c.reset();
        for (i, h) in hists.iter().enumerate() {
            let s = Instant::now();
            c.plan(h, (i * CONNECT_EVERY) as u64 * TAU_NS, &mut plan).unwrap();
            let ms = s.elapsed().as_secs_f64() * 1e3;
            iters += plan.iterations as u64;
            if i == 0 {
                cold.push(ms)
            } else {
                t.push(ms)
            }
        }
    }
    t.sort_by(f64::total_cmp);
    cold.sort_by(f64::total_cmp);
    println!(
        "{label:<22} replans {:>4}  p50 {:>7.2} ms  p99 {:>7.2} ms  max {:>7.2} ms  cold start p50 {:.2} ms  \
         mean iterations per plan {:.1}",
        t.len(),
        percentile(&t, 0.5),
        percentile(&t, 0.99),
        t[t.len() - 1],
        percentile(&cold, 0.5),
        iters as f64 / (runs * hists.len()) as f64
    );
}

struct Replay {
    follower: PathFollower,
    hists: Vec<[State; HISTORY]>,
    k: usize,
    plan: Plan,
}

impl Replay {
    fn new(
        model: Box<dyn ForwardModel + Send>,
        path: &Path,
        cfg: &OptimizerConfig,
        hists: &[[State; HISTORY]],
    ) -> Self {
        let follower = PathFollower::new(model, path.clone(), SPEED, cfg).unwrap();
        Self { follower, hists: hists.to_vec(), k: 0, plan: Plan::new() }
    }

    /// The next cycle, one τ after the last (wrapping to the start: a cold start again every lap).
    fn cycle(&mut self) -> u32 {
        let i = self.k % self.hists.len();
        if i == 0 {
            self.follower.reset();
        }
        let t = 1_000_000_000 + self.k as u64 * TAU_NS;
        self.follower.plan(&self.hists[i], t, &mut self.plan).unwrap();
        self.k += 1;
        self.plan.iterations
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn timing_report(label: &str, r: &mut Replay, cycles: usize) {
    for _ in 0..20 {
        r.cycle(); // warm up
    }
    let mut t = Vec::with_capacity(cycles);
    let mut iters = 0u64;
    let a0 = ALLOCS.load(Ordering::Relaxed);
    for _ in 0..cycles {
        let s = Instant::now();
        iters += r.cycle() as u64;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    let allocs = ALLOCS.load(Ordering::Relaxed) - a0;
    t.sort_by(f64::total_cmp);
    println!(
        "{label:<22} cycles {cycles:>5}  p50 {:>7.3} ms  p99 {:>7.3} ms  max {:>7.3} ms  mean iterations {:.2}  \
         allocations/cycle {:.0}",
        percentile(&t, 0.5),
        percentile(&t, 0.99),
        t[t.len() - 1],
        iters as f64 / cycles as f64,
        allocs as f64 / cycles as f64
    );
}

fn main() {
    let cfg = OptimizerConfig::defaults();
    let path = Path::from_csv(&repo().join("paths/figure8.csv"), 0.05).expect("paths/figure8.csv");
    let hists = record(&path, &cfg);
    let fkd_path = model_path();
    if fkd_path.is_none() {
        println!("FKD: skipped (no models/fkd.onnx, /tmp/models/fkd.onnx or $FKD_MODEL)");
    }
    let load = || OnnxFkd::load(fkd_path.as_ref().unwrap()).unwrap_or_else(|e| panic!("{e}"));

    let cycles = 2 * hists.len();
    println!("path following cycle, figure 8 at {SPEED} m/s, horizon 1 s (n = 20), {} recorded states", hists.len());
    timing_report("bicycle", &mut Replay::new(Box::new(bicycle(&cfg)), &path, &cfg, &hists), cycles);
    if fkd_path.is_some() {
        let m = load();
        println!("FKD model {} (ONNX Runtime {})", m.path().display(), m.library().display());
        timing_report("FKD (ort, 1 thread)", &mut Replay::new(Box::new(m), &path, &cfg, &hists), cycles);
    }

    let u = record_u_turn(&cfg);
    println!("connector, U-turn to (-5, 0, 3 pi / 2) at rest, replanning every 0.2 s, {} plans per run", u.len());
    connect_report("bicycle", Box::new(bicycle(&cfg)), &cfg, &u, 10);
    if fkd_path.is_some() {
        connect_report("FKD (ort, 1 thread)", Box::new(load()), &cfg, &u, 10);
    }

    let mut c = Criterion::default().configure_from_args();
    {
        let mut g = c.benchmark_group("follow_cycle");
        let mut r = Replay::new(Box::new(bicycle(&cfg)), &path, &cfg, &hists);
        g.bench_function("bicycle", |b| b.iter(|| black_box(r.cycle())));
        if fkd_path.is_some() {
            let mut r = Replay::new(Box::new(load()), &path, &cfg, &hists);
            g.bench_function("fkd", |b| b.iter(|| black_box(r.cycle())));
        }
        g.finish();
    }
    {
        // The Jacobian's batch alone: 41 candidates × 20 steps in one rollout call.
        let mut g = c.benchmark_group("rollout_41x1s");
        let controls = vec![Control { v: 2.0, omega: 0.5 }; 41 * 20];
        let mut out = vec![State::default(); 41 * 20];
        let h = [hists[hists.len() / 2]];
        let mut m = bicycle(&cfg);
        g.bench_function("bicycle", |b| {
            b.iter(|| m.rollout(&h, &[[Control::default(); HISTORY]], &controls, 20, &mut out).unwrap())
        });
        if fkd_path.is_some() {
            let mut m = load();
            g.bench_function("fkd", |b| {
                b.iter(|| m.rollout(&h, &[[Control::default(); HISTORY]], &controls, 20, &mut out).unwrap())
            });
        }
        g.finish();
    }
    c.final_summary();
}
