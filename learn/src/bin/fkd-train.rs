//! `fkd-train`: recordings → trained FKD and IKD weights and a training summary.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::Parser;
use fkd_learn::dataset::{Dataset, DatasetConfig};
use fkd_learn::features::{FkdLayout, Prior};
use fkd_learn::onnx_export::{export_trained_members, read_members_onnx};
use fkd_learn::train::{train_from, Backend, TrainConfig, TrainError, TrainSummary, Trained};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-train",
    version,
    about = "Train the FKD (recurrent over 3 s) and the IKD baseline on recordings, with candle on the CPU",
    long_about = "Reads recordings (fkd-record or fkd-collect-fast), resamples the valid state estimates and the \
executed controls to tau = 0.05 s, cuts them into trajectories, splits those into training and validation, and \
trains the FKD (80 -> hidden x layers -> 60, recurrent over 6 calls) and the IKD (120 -> ... -> 20) with the \
same batches. Writes DIR/fkd_weights.json, DIR/ikd_weights.json (MlpWeights, the input of the ONNX export) and \
DIR/summary.json (data, losses per epoch, throughput, validation errors at 0.5/1/2/3 s against the kinematic \
bicycle, by speed band), and the exported models DIR/fkd.onnx and DIR/ikd.onnx (normalization inside the graph, \
the contract and the training summary as metadata; `fkd-export --dir DIR` rewrites them from the JSON files)."
)]
struct Args {
    /// Recordings to train on (one or more).
    #[arg(long, value_name = "FILE", num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    /// Seed of the split, the initialization and the batch order.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seed of the initializations and the batch order only (default: --seed); the split stays --seed's.
    /// Models trained on the same data and --seed with different --init-seed share their validation windows
    /// and normalization: the members of an ensemble (fkd-export --ensemble).
    #[arg(long, value_name = "N")]
    init_seed: Option<u64>,
    /// Width of each hidden layer (default 256; with --init, the initial model's).
    #[arg(long)]
    hidden: Option<usize>,
    /// Number of hidden layers (default 6; with --init, the initial model's).
    #[arg(long)]
    layers: Option<usize>,
    /// Start the FKD from this trained model (ONNX, written by fkd-train or fkd-export) instead of a fresh
    /// initialization, and train it on the --data: fine-tuning, e.g. the shipped model on your own car's
    /// recordings (docs/training.md). Its size, layout, prior and normalization are kept; --layout, --prior,
    /// --hidden and --layers, if given, must agree with it. An ensemble (fkd-export --ensemble) is fine-tuned
    /// every member from itself, the members side by side, and written as an ensemble.
    #[arg(long, value_name = "MODEL.onnx")]
    init: Option<PathBuf>,
    /// With --init: the FKD's fine-tuning epochs (the IKD, trained afresh, keeps --epochs).
    #[arg(long, default_value_t = 20)]
    init_epochs: usize,
    /// With --init: the fine-tuning's starting learning rate (decayed to --lr-final; the IKD keeps --lr).
    #[arg(long, default_value_t = 3e-4)]
    init_lr: f64,
    /// Adam's learning rate at the start ...
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// ... decayed along a cosine to this at the end (pass the same as --lr for a constant rate).
    #[arg(long, default_value_t = 1e-5)]
    lr_final: f64,
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Steps between the start times of two training windows.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Trajectories are cut into pieces of this many seconds before the train / validation split.
    #[arg(long, value_name = "SECONDS", default_value_t = 30.0)]
    segment_s: f64,
    /// Share of the trajectory pieces used for validation.
    #[arg(long, default_value_t = 0.2)]
    val_fraction: f64,
    /// FKD input layout: v2 = past states, next controls and the 10 past controls (what the actuators were
    /// told over the history: a lagging servo's or ESC's hidden state; docs/onnx.md); v1 = the paper's (no
    /// past controls).
    /// Default v2 (with --init, the initial model's).
    #[arg(long, value_name = "v1|v2")]
    layout: Option<FkdLayout>,
    /// What the FKD adds to its network's output: unicycle = the states a unicycle reaches on the commanded
    /// controls, so the network learns only the residual (docs/training.md "Priors": half the error at
    /// 1.5 m/s); faded-unicycle = that prior whole up to a mean commanded speed of 1.5 m/s, none from 3 m/s;
    /// none = the paper's (the network's output is the prediction).
    /// Default unicycle (with --init, the initial model's).
    #[arg(long, value_enum)]
    prior: Option<Prior>,
    /// Clip the global gradient norm to this before each Adam step (0: no clipping): the recurrent rollout is
    /// an RNN, and one runaway batch can otherwise wreck a training run.
    #[arg(long, default_value_t = 10.0)]
    max_grad_norm: f64,
    /// The training step's implementation: native (forward, backward and Adam written out, the batch split
    /// over threads) or candle (autograd, one thread; the reference, 2.5x slower on 2 cores).
    #[arg(long, value_enum, default_value = "native")]
    backend: Backend,
    /// Threads of a native step (default: FKD_TRAIN_THREADS, else every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Train the FKD only (no IKD baseline: no ikd_weights.json, no ikd.onnx; any left in --out from an
    /// earlier run are removed). The FKD's weights are the same as with the IKD; it saves the IKD's share of
    /// the time (about a sixth), e.g. for the models of on-policy rounds, which only drive.
    #[arg(long)]
    fkd_only: bool,
    /// Train the IKD from this many initializations on the same batches and keep the one with the lowest
    /// validation loss (1: the paper's single IKD); each costs the IKD's share of the time again. The paper's
    /// IKD is a fragile baseline in closed loop from one initialization to the next (docs/training.md).
    #[arg(long, default_value_t = 1, value_name = "K")]
    ikd_candidates: usize,
    /// No progress line on stderr.
    #[arg(long)]
    quiet: bool,
}

fn main() {
    // One thread unless told otherwise: on a 2-core machine candle's worker pool spins against the main
    // thread on every small op, and training runs 16 times slower with 2 threads than with 1 (measured).
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    if let Err(e) = run(Args::parse()) {
        eprintln!("fkd-train: error: {e}");
        std::process::exit(1);
    }
}

fn run(a: Args) -> Result<(), Box<dyn std::error::Error>> {
    let dcfg = DatasetConfig {
        segment_s: a.segment_s,
        stride: a.stride,
        val_fraction: a.val_fraction,
        seed: a.seed,
        ..Default::default()
    };
    // With --init, the size, layout and prior are the initial model's; given ones must agree
    // (train_from names a difference).
    // An ensemble (fkd-export --ensemble): every member is fine-tuned from itself (below).
    let init_members = match &a.init {
        Some(p) => read_members_onnx(p)?.0,
        None => Vec::new(),
    };
    let init = init_members.first().cloned();
    let (hidden, layers, layout, prior) = match &init {
        Some(w) => (
            a.hidden.unwrap_or(w.layers[0].outputs),
            a.layers.unwrap_or(w.layers.len() - 1),
            a.layout.unwrap_or(FkdLayout::from_inputs(w.inputs()).unwrap_or(FkdLayout::V2)),
            a.prior.unwrap_or(w.prior),
        ),
        None => (
            a.hidden.unwrap_or(256),
            a.layers.unwrap_or(6),
            a.layout.unwrap_or(FkdLayout::V2),
            a.prior.unwrap_or(Prior::Unicycle),
        ),
    };
    let tcfg = TrainConfig {
        hidden,
        layers,
        epochs: a.epochs,
        lr: a.lr,
        lr_final: a.lr_final,
        batch: a.batch,
        seed: a.init_seed.unwrap_or(a.seed),
        fkd_layout: layout,
        prior,
        max_grad_norm: a.max_grad_norm,
        backend: a.backend,
        threads: a.threads,
        ikd: !a.fkd_only,
        ikd_candidates: a.ikd_candidates,
        init: a.init.as_ref().map(|p| p.display().to_string()),
        init_epochs: a.init_epochs,
        init_lr: a.init_lr,
        progress: !a.quiet,
        stop: (init_members.len() > 1).then(|| Arc::new(AtomicBool::new(false))),
    };
    tcfg.validate()?;
    let ds = Dataset::from_recordings(&a.data, dcfg)?;
    let c = &ds.counts;
    eprintln!(
        "fkd-train: {} file(s): {} trajectories ({:.2} h) -> train {} trajectories, {} windows ({:.2} h); \
         validation {} trajectories, {} windows ({:.2} h); lateral acceleration < 4 / 4-7 / > 7 m/s²: \
         {:.1} / {:.1} / {:.1} % of the states",
        c.files.len(),
        c.trajectories_read,
        c.hours_read,
        c.train_trajectories,
        c.train_windows,
        c.train_hours,
        c.val_trajectories,
        c.val_windows,
        c.val_hours,
        100.0 * c.lateral_share[0],
        100.0 * c.lateral_share[1],
        100.0 * c.lateral_share[2]
    );
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    // The ensemble's other members, each fine-tuned from itself on the same data and split (FKD only; member k's
    // batch order from the training seed + k), each on a thread of its own beside member 0. Each splits its
    // batches over the same threads as it would alone, so the weights are the same to the bit as one member
    // after the other; on 2 cores two members take less time than one after the other (a step's serial parts
    // leave a core idle). Only member 0 shows progress.
    if init_members.len() > 1 {
        eprintln!(
            "fkd-train: fine-tuning the {} members of {} side by side",
            init_members.len(),
            a.init.as_ref().unwrap().display()
        );
    }
    let (t, others) = std::thread::scope(|sc| {
        let handles: Vec<_> = init_members
            .iter()
            .enumerate()
            .skip(1)
            .map(|(k, w)| {
                let cfg =
                    TrainConfig { ikd: false, seed: tcfg.seed.wrapping_add(k as u64), progress: false, ..tcfg.clone() };
                let ds = &ds;
                sc.spawn(move || failed_stops_all(train_from(ds, &cfg, Some(w)), &cfg))
            })
            .collect();
        let t = failed_stops_all(train_from(&ds, &tcfg, init.as_ref()), &tcfg);
        (t, handles.into_iter().map(|h| h.join()).collect::<Vec<_>>())
    });
    let (mut trained, mut errors) = (Vec::new(), Vec::new());
    for (k, r) in std::iter::once(Ok(t)).chain(others).enumerate() {
        match r.map_err(|_| format!("the fine-tuning of member {k} panicked"))? {
            Ok(tk) => trained.push(tk),
            Err(e) => errors.push((k, e)),
        }
    }
    // A member's own failure is named, not the stop it caused in the members beside it.
    if let Some((k, e)) = errors.iter().find(|(_, e)| !matches!(e, TrainError::Stopped)).or(errors.first()) {
        return Err(if init_members.len() > 1 { format!("member {k}: {e}") } else { e.to_string() }.into());
    }
    let mut trained = trained.into_iter();
    let t = trained.next().expect("member 0 trained");
    let mut fkds = vec![t.fkd.clone()];
    let mut member_summaries = Vec::new();
    for tk in trained {
        fkds.push(tk.fkd);
        member_summaries.push(serde_json::to_value(&tk.summary)?);
    }
    let write = |name: &str, json: String| -> Result<(), String> {
        let p = a.out.join(name);
        std::fs::write(&p, json).map_err(|e| format!("{}: {e}", p.display()))
    };
    write("fkd_weights.json", serde_json::to_string(&t.fkd)?)?;
    for (k, w) in fkds.iter().enumerate().skip(1) {
        write(&format!("fkd_member{k}_weights.json"), serde_json::to_string(w)?)?;
    }
    // An earlier run's members here must not join this model (fkd-export --dir reads them).
    for k in fkds.len().. {
        let p = a.out.join(format!("fkd_member{k}_weights.json"));
        if !p.exists() {
            break;
        }
        std::fs::remove_file(&p).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    match &t.ikd {
        Some(ikd) => write("ikd_weights.json", serde_json::to_string(ikd)?)?,
        None => {
            // No IKD from this run: an earlier run's files must not pass for its.
            for stale in ["ikd_weights.json", "ikd.onnx"] {
                let p = a.out.join(stale);
                if p.exists() {
                    std::fs::remove_file(&p).map_err(|e| format!("{}: {e}", p.display()))?;
                }
            }
        }
    }
    let mut summary = serde_json::to_value(&t.summary)?;
    if !member_summaries.is_empty() {
        // The figures above are member 0's; the ensemble's own: fkd-evaluate --model DIR/fkd.onnx.
        summary["ensemble_members"] = serde_json::Value::from(fkds.len());
        summary["members_after_0"] = serde_json::Value::from(member_summaries);
    }
    write("summary.json", serde_json::to_string_pretty(&summary)?)?;
    let (f, i) = export_trained_members(&a.out, &fkds, t.ikd.as_ref(), &summary)?;
    report(&t.summary);
    if fkds.len() > 1 {
        eprintln!(
            "fkd-train: the FKD is an ensemble of {} members, each fine-tuned (the figures above are member 0's; \
             fkd-evaluate --model {} gives the ensemble's)",
            fkds.len(),
            f.display()
        );
    }
    match i {
        Some(i) => eprintln!(
            "fkd-train: wrote {}/{{fkd_weights,ikd_weights,summary}}.json, {} and {}",
            a.out.display(),
            f.display(),
            i.display()
        ),
        None => eprintln!(
            "fkd-train: wrote {}/{{fkd_weights,summary}}.json and {} (--fkd-only: no IKD)",
            a.out.display(),
            f.display()
        ),
    }
    Ok(())
}

fn report(s: &TrainSummary) {
    let ikd = match &s.ikd {
        Some(i) => {
            let mut t =
                format!("IKD {:.0} s, final loss {:.5} / {:.5}", i.seconds, i.final_train_loss, i.final_val_loss);
            let c = &s.ikd_candidates_val_loss;
            if c.len() > 1 {
                let losses = c.iter().map(|l| format!("{l:.5}")).collect::<Vec<_>>().join(", ");
                t += &format!(" (the lowest validation loss of {} candidates: {losses})", c.len());
            }
            t
        }
        None => "no IKD (--fkd-only)".into(),
    };
    eprintln!(
        "fkd-train: FKD {:.0} s ({:.0} samples/s), final loss train {:.5} / validation {:.5}; {ikd}",
        s.fkd.seconds, s.fkd.samples_per_s, s.fkd.final_train_loss, s.fkd.final_val_loss,
    );
    eprintln!(
        "fkd-train: FKD gradient norm median {:.2}, max {:.3e}, {:.1} % of the steps clipped",
        s.fkd.grad_norm_median,
        s.fkd.grad_norm_max,
        100.0 * s.fkd.clipped_fraction
    );
    for (name, m) in [("FKD", Some(&s.fkd)), ("IKD", s.ikd.as_ref())] {
        for b in m.map(|m| m.lr_backoffs.as_slice()).unwrap_or_default() {
            eprintln!(
                "fkd-train: {name}: the loss became non-finite in epoch {}; that epoch was restarted from its start \
                 at {} x the learning rate (summary.json lr_backoffs)",
                b.epoch, b.lr_scale
            );
        }
    }
    eprintln!("validation, median position error [m] (heading [rad]), FKD vs kinematic bicycle:");
    eprintln!("{:>12} {:>7}  {:>26}  {:>26}  {:>26}  {:>26}", "band", "windows", "0.5 s", "1 s", "2 s", "3 s");
    for b in &s.validation {
        let cell = |i: usize| {
            format!(
                "{:.3} ({:.3}) | {:.3} ({:.3})",
                b.fkd[i].pos_median_m,
                b.fkd[i].heading_median_rad,
                b.bicycle[i].pos_median_m,
                b.bicycle[i].heading_median_rad
            )
        };
        eprintln!(
            "{:>12} {:>7}  {:>26}  {:>26}  {:>26}  {:>26}",
            b.band,
            b.windows,
            cell(0),
            cell(1),
            cell(2),
            cell(3)
        );
    }
}

/// A training's result, having raised the flag it shares with the trainings beside it when it failed (they stop at
/// their next batch).
fn failed_stops_all(r: Result<Trained, TrainError>, cfg: &TrainConfig) -> Result<Trained, TrainError> {
    if let (Err(_), Some(f)) = (&r, &cfg.stop) {
        f.store(true, Ordering::Relaxed);
    }
    r
}
