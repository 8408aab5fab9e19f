//! One FKD training step (batch 256, the paper's 6 x 256 network, layout v2: forward over the 6 recurrent
//! calls, backward, clipping, Adam) with candle's autograd on one thread, the baseline, against the native
//! step on 1 thread and on every core. Read the ratios; the windows per second are batch / time.
//!
//! `cargo bench -p fkd-learn --bench train_step`

use criterion::{criterion_group, criterion_main, Criterion};
use fkd_learn::features::{FKD_IN_V2, FKD_OUT, IKD_IN, IKD_OUT};
use fkd_learn::onnx_export::random_mlp;
use fkd_learn::train::{Backend, Rows, Stepper};
use rand::{Rng, SeedableRng};

const BATCH: usize = 256;

fn rows(rng: &mut impl Rng) -> Rows {
    let mut v = |k: usize, a: f32| (0..k).map(|_| rng.random_range(-a..a)).collect::<Vec<f32>>();
    Rows {
        n: BATCH,
        hist: v(BATCH * 60, 0.5),
        controls: v(BATCH * 120, 1.0),
        past: v(BATCH * 20, 1.0),
        future: v(BATCH * 360, 1.0),
        ikd_in: v(BATCH * IKD_IN, 1.0),
        ikd_out: v(BATCH * IKD_OUT, 1.0),
    }
}

fn bench(c: &mut Criterion) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let w = random_mlp(&[FKD_IN_V2, 256, 256, 256, 256, 256, 256, FKD_OUT], 1);
    let r = rows(&mut rng);
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mut g = c.benchmark_group("fkd training step, batch 256");
    g.sample_size(20);
    for (name, backend, threads) in [
        ("candle (baseline)".to_string(), Backend::Candle, 1),
        ("native, 1 thread".to_string(), Backend::Native, 1),
        (format!("native, {cores} threads"), Backend::Native, cores),
    ] {
        let mut s = Stepper::new(backend, &w, BATCH, threads).expect("a stepper");
        g.bench_function(name, |b| b.iter(|| s.step(&r).expect("a step")));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
