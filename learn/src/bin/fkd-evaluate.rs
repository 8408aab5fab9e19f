//! `fkd-evaluate`: open-loop rollout errors of the learned FKD, the kinematic bicycle and constant velocity on
//! the validation trajectories of recordings.

use std::path::PathBuf;

use clap::Parser;
use fkd_learn::dataset::{Dataset, DatasetConfig};
use fkd_learn::evaluate::evaluate;
use fkd_learn::model::{ConstantVelocity, ForwardModel, KinematicBicycle};
use fkd_learn::onnx_model::OnnxFkd;

#[derive(Parser, Debug)]
#[command(
    name = "fkd-evaluate",
    version,
    about = "Open-loop rollout errors (position, heading at 0.5/1/2/3 s, by speed band) of an FKD model, the kinematic \
bicycle and constant velocity on validation trajectories",
    long_about = "Builds the data set from the recordings with the split the model was trained with (its \
`dataset_config` metadata, so the validation trajectories are the ones training never saw), rolls each \
validation window's 3 s of executed controls out from its history through every model (the ForwardModel the \
optimizer uses), and writes DIR/evaluation.json and DIR/evaluation.md (median position and heading errors per \
band and horizon, and the signed errors in the true car's frame: along its heading, + = the model expects more \
speed; towards the outside of the turn, + = a wider turn than the car drove, e.g. a model cautious about grip). \
`scripts/plot_evaluation.py` draws the PNG."
)]
struct Args {
    /// The FKD model (ONNX, the optim-fkd/fkd-v1 contract).
    #[arg(long, value_name = "FILE")]
    model: PathBuf,
    /// The recordings the model was trained on (the split picks their validation part).
    #[arg(long, value_name = "FILE", num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Windows per model call.
    #[arg(long, default_value_t = 512)]
    batch: usize,
    /// Use this split seed instead of the model's (e.g. to evaluate on recordings it was not trained on, pass
    /// --val-fraction close to 1).
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    val_fraction: Option<f64>,
    /// Steps between evaluated window starts (1 = every window).
    #[arg(long)]
    stride: Option<usize>,
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("fkd-evaluate: error: {e}");
        std::process::exit(1);
    }
}

fn run(a: Args) -> Result<(), Box<dyn std::error::Error>> {
    let mut fkd = OnnxFkd::load(&a.model)?;
    let mut cfg = match fkd.metadata().iter().find(|(k, _)| k == "dataset_config") {
        Some((_, v)) => serde_json::from_str::<DatasetConfig>(v).map_err(|e| {
            format!("{}: metadata `dataset_config` is not a dataset configuration: {e}", a.model.display())
        })?,
        None => {
            eprintln!(
                "fkd-evaluate: {} carries no `dataset_config` metadata: using the default split (seed 0, 20 % \
                 validation); pass --seed / --val-fraction to choose",
                a.model.display()
            );
            DatasetConfig::default()
        }
    };
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(f) = a.val_fraction {
        cfg.val_fraction = f;
    }
    if let Some(s) = a.stride {
        cfg.stride = s;
    }
    let tau = cfg.tau_s;
    let ds = Dataset::from_recordings(&a.data, cfg)?;
    eprintln!(
        "fkd-evaluate: {} validation trajectories ({:.2} h), {} windows",
        ds.counts.val_trajectories, ds.counts.val_hours, ds.counts.val_windows
    );
    let mut bicycle = KinematicBicycle::new(tau, 0.324, 0.499);
    let mut cv = ConstantVelocity { tau_s: tau };
    let t = std::time::Instant::now();
    let models: &mut [&mut dyn ForwardModel] = &mut [&mut fkd, &mut bicycle, &mut cv];
    let e = evaluate(&ds, models, a.batch)?;
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let md = e.markdown();
    let name = models[0].name().to_string();
    let write = |file: &str, text: &str| -> Result<(), String> {
        let p = a.out.join(file);
        std::fs::write(&p, text).map_err(|e| format!("{}: {e}", p.display()))
    };
    write("evaluation.json", &serde_json::to_string_pretty(&e)?)?;
    write("evaluation.md", &md)?;
    println!("Median open-loop error on the validation trajectories, position [m] (heading [rad]):\n\n{md}");
    for band in ["all", "> 2.5 m/s"] {
        if let Some(r) = e.ratio(band, 3.0, &name, "kinematic bicycle") {
            println!("{band}: 3 s median position error, kinematic bicycle / FKD = {r:.2}x");
        }
    }
    eprintln!("fkd-evaluate: {:.1} s; wrote {}/evaluation.{{json,md}}", t.elapsed().as_secs_f64(), a.out.display());
    Ok(())
}
