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
//! The recording, the replay and the percentiles are `fkd_optimizer::replay`, shared with `fkd-bench` (tools).
//!
//! `cargo bench -p fkd-optimizer --bench cycle` (add `-- --quick` for a shorter criterion run).

use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use criterion::Criterion;
use fkd_common::geometry::Path;
use fkd_common::{Control, State};
use fkd_learn::model::ForwardModel;
use fkd_learn::onnx_model::OnnxFkd;
use fkd_optimizer::replay::{
    bicycle, connect_times, distinct_candidates, follow_times, full_connect_search, jacobian_candidates, record,
    record_u_turn, rollout41_times, Replay, SPEED,
};
use fkd_optimizer::{OptimizerConfig, SolverMethod, HISTORY};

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

fn connect_report(
    label: &str,
    model: Box<dyn ForwardModel + Send>,
    cfg: &OptimizerConfig,
    hists: &[[State; HISTORY]],
    runs: usize,
) {
    let (t, cold) = connect_times(model, cfg, hists, runs);
    println!(
        "{label:<22} replans {:>4}  p50 {:>7.2} ms  p99 {:>7.2} ms  max {:>7.2} ms  cold start p50 {:.2} ms  \
         mean iterations per plan {:.1}",
        t.ms.len(),
        t.p(0.5),
        t.p(0.99),
        t.max(),
        cold.p(0.5),
        t.mean_iterations
    );
}

fn timing_report(label: &str, r: &mut Replay, cycles: usize) -> f64 {
    follow_times(r, 20, 0); // warm up
                            // (the sample vector's one allocation is negligible over `cycles`)
    let a0 = ALLOCS.load(Ordering::Relaxed);
    let t = follow_times(r, 0, cycles);
    let allocs = ALLOCS.load(Ordering::Relaxed) - a0;
    println!(
        "{label:<22} cycles {cycles:>5}  p50 {:>7.3} ms  p99 {:>7.3} ms  max {:>7.3} ms  mean iterations {:.2}  \
         allocations/cycle {:.0}",
        t.p(0.5),
        t.p(0.99),
        t.max(),
        t.mean_iterations,
        allocs as f64 / cycles as f64
    );
    t.p(0.5)
}

/// The solver before the engine's own Gauss-Newton (the baseline): argmin, every solve to `max_iterations`.
fn with_argmin(cfg: &OptimizerConfig) -> OptimizerConfig {
    let mut a = cfg.clone();
    a.solver.method = SolverMethod::Argmin;
    a.solver.warm_max_iterations = 0;
    a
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
    let argmin = with_argmin(&cfg);
    timing_report("bicycle", &mut Replay::new(Box::new(bicycle(&cfg)), &path, &cfg, &hists), cycles);
    timing_report("bicycle, argmin", &mut Replay::new(Box::new(bicycle(&cfg)), &path, &argmin, &hists), cycles);
    if fkd_path.is_some() {
        let m = load();
        println!("FKD model {} (ONNX Runtime {})", m.path().display(), m.library().display());
        let h = &hists[hists.len() / 2];
        let r41 = rollout41_times(&mut load(), h, &distinct_candidates(), 200).p(0.5);
        let j41 = rollout41_times(&mut load(), h, &jacobian_candidates(), 200).p(0.5);
        let gn = timing_report("FKD (ort, 1 thread)", &mut Replay::new(Box::new(m), &path, &cfg, &hists), cycles);
        let am = timing_report("FKD, argmin", &mut Replay::new(Box::new(load()), &path, &argmin, &hists), cycles);
        println!(
            "FKD one batch-41 rollout of 1 s: p50 {r41:.3} ms (a Jacobian's batch of 41, chunks shared: {j41:.3} ms, \
             {:.2}x); cycle p50 = {:.1} rollouts (argmin {:.1}); argmin / own {:.2}x",
            r41 / j41,
            gn / r41,
            am / r41,
            am / gn
        );
    }

    let u = record_u_turn(&cfg);
    println!("connector, U-turn to (-5, 0, 3 pi / 2) at rest, replanning every 0.2 s, {} plans per run", u.len());
    connect_report("bicycle", Box::new(bicycle(&cfg)), &cfg, &u, 10);
    connect_report("bicycle, argmin", Box::new(bicycle(&cfg)), &argmin, &u, 10);
    if fkd_path.is_some() {
        connect_report("FKD (ort, 1 thread)", Box::new(load()), &cfg, &u, 10);
        connect_report("FKD, argmin", Box::new(load()), &argmin, &u, 10);
        connect_report("FKD, full search", Box::new(load()), &full_connect_search(&cfg), &u, 10);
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
        // The Jacobian's batch alone: 41 candidates × 20 steps in one rollout call (candidates that share no
        // chunk: every row runs).
        let mut g = c.benchmark_group("rollout_41x1s");
        let controls = distinct_candidates();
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
