//! `cargo bench -p fkd-learn --bench rollout` (after `scripts/setup`).
//!
//! What the optimizer does per Jacobian: a batch of 41 rollouts of 1 s (20 steps at tau = 0.05 s, so 2
//! recurrent model calls of batch 41) through an 80 -> 6x256 -> 60 MLP with random weights, via
//! [`OnnxFkd`] (ONNX Runtime, one intra-op thread) and, in the same run, via [`MlpFkd`] (the same chunked
//! rollout with `MlpWeights::forward`, plain Rust loops: the baseline). First a percentile pass (median and
//! p99 of single rollouts, and of one raw batch-41 call), then criterion's own estimates of both.
//! Pass `--quick` (criterion's flag) for a short run; `FKD_BENCH_SECONDS` sets the percentile pass's
//! time per measurement (default 3).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::Criterion;
use fkd_common::{Control, State};
use fkd_learn::features::{FKD_IN, FKD_OUT};
use fkd_learn::model::{ForwardModel, HISTORY};
use fkd_learn::onnx_export::{random_mlp, write_onnx};
use fkd_learn::onnx_model::{fkd_metadata, MlpFkd, OnnxFkd, TAU_S};
use rand::{Rng, SeedableRng};

const BATCH: usize = 41;
const STEPS: usize = 20;

struct Case {
    histories: Vec<[State; HISTORY]>,
    controls: Vec<Control>,
    out: Vec<State>,
}

fn case() -> Case {
    let mut rng = rand::rngs::StdRng::seed_from_u64(42);
    let h: [State; HISTORY] = std::array::from_fn(|i| State { x: 0.1 * i as f64, vx: 2.0, ..Default::default() });
    let controls = (0..BATCH * STEPS)
        .map(|_| Control { v: rng.random_range(0.0..4.0), omega: rng.random_range(-2.0..2.0) })
        .collect();
    Case { histories: vec![h], controls, out: vec![State::default(); BATCH * STEPS] }
}

struct Stats {
    median: Duration,
    p99: Duration,
    mean: Duration,
    iters: usize,
}

/// Times `f` once per iteration for about `secs` seconds (at least 20 iterations) after a warm-up.
fn measure(secs: f64, mut f: impl FnMut()) -> Stats {
    let warm = Instant::now();
    while warm.elapsed().as_secs_f64() < secs.min(0.5) {
        f();
    }
    let mut t = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < secs || t.len() < 20 {
        let t0 = Instant::now();
        f();
        t.push(t0.elapsed());
    }
    let mean = t.iter().sum::<Duration>() / t.len() as u32;
    t.sort();
    let n = t.len();
    Stats { median: t[n / 2], p99: t[(n * 99 / 100).min(n - 1)], mean, iters: n }
}

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn row(name: &str, s: &Stats) {
    println!("{name:<50} {:>10.1} {:>10.1} {:>10.1} {:>8}", us(s.median), us(s.p99), us(s.mean), s.iters);
}

fn main() {
    let sizes = [FKD_IN, 256, 256, 256, 256, 256, 256, FKD_OUT];
    let w = random_mlp(&sizes, 1);
    let path = std::env::temp_dir().join(format!("fkd-bench-rollout-{}.onnx", std::process::id()));
    write_onnx(&path, &w, &fkd_metadata()).expect("export");
    let mut ort = OnnxFkd::load(&path).unwrap_or_else(|e| panic!("\n{e}\n(the benchmark needs `scripts/setup`)\n"));
    std::fs::remove_file(&path).ok();
    let mut reference = MlpFkd::new(w, TAU_S).unwrap();
    let mut c = case();
    let mut c2 = case();
    ort.rollout(&c.histories, &[[Control::default(); HISTORY]], &c.controls, STEPS, &mut c.out).unwrap();
    reference.rollout(&c2.histories, &[[Control::default(); HISTORY]], &c2.controls, STEPS, &mut c2.out).unwrap();
    let worst = c.out.iter().zip(&c2.out).map(|(a, b)| (a.x - b.x).abs().max((a.y - b.y).abs())).fold(0.0, f64::max);
    assert!(worst < 1e-3, "ort and the reference disagree by {worst} m");

    let quick = std::env::args().any(|a| a == "--quick");
    let secs: f64 =
        std::env::var("FKD_BENCH_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(if quick { 1.0 } else { 3.0 });
    println!(
        "rollout: batch {BATCH} x {STEPS} steps (2 calls of batch {BATCH}), MLP 80 -> 6x256 -> 60, ONNX Runtime {} \
         one intra-op thread",
        ort.library().display()
    );
    println!("{:<50} {:>10} {:>10} {:>10} {:>8}", "[µs]", "median", "p99", "mean", "iters");
    let s_ort = measure(secs, || {
        ort.rollout(&c.histories, &[[Control::default(); HISTORY]], &c.controls, STEPS, &mut c.out).unwrap();
        black_box(&c.out);
    });
    row("OnnxFkd::rollout (ort)", &s_ort);
    let rows: Vec<f32> = (0..BATCH * FKD_IN).map(|i| ((i % 17) as f32 - 8.0) * 0.1).collect();
    let s_call = measure(secs, || {
        black_box(ort.forward_rows(&rows).unwrap()[FKD_OUT - 1]);
    });
    row("  one call, batch 41 (forward_rows)", &s_call);
    let s_ref = measure(secs, || {
        reference.rollout(&c2.histories, &[[Control::default(); HISTORY]], &c2.controls, STEPS, &mut c2.out).unwrap();
        black_box(&c2.out);
    });
    row("MlpFkd::rollout (MlpWeights::forward, baseline)", &s_ref);
    println!(
        "baseline / ort: {:.1}x at the median, {:.1}x at p99",
        us(s_ref.median) / us(s_ort.median),
        us(s_ref.p99) / us(s_ort.p99)
    );
    println!();

    let mut crit = Criterion::default().configure_from_args();
    let mut g = crit.benchmark_group("rollout_41x20");
    g.bench_function("ort", |b| {
        b.iter(|| {
            ort.rollout(&c.histories, &[[Control::default(); HISTORY]], &c.controls, STEPS, &mut c.out).unwrap();
            black_box(&c.out);
        })
    });
    g.sample_size(10);
    g.bench_function("mlp_forward_baseline", |b| {
        b.iter(|| {
            reference
                .rollout(&c2.histories, &[[Control::default(); HISTORY]], &c2.controls, STEPS, &mut c2.out)
                .unwrap();
            black_box(&c2.out);
        })
    });
    g.finish();
    crit.final_summary();
}
