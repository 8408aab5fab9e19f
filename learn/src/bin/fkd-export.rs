//! `fkd-export`: (re)writes the ONNX models of a training run from its JSON weights and summary.

use std::path::PathBuf;

use clap::Parser;
use fkd_learn::mlp::MlpWeights;
use fkd_learn::onnx_export::export_trained;

#[derive(Parser, Debug)]
#[command(
    name = "fkd-export",
    version,
    about = "Write DIR/fkd.onnx and DIR/ikd.onnx from DIR/fkd_weights.json, DIR/ikd_weights.json and DIR/summary.json \
(the files fkd-train writes; without ikd_weights.json, from fkd-train --fkd-only, the FKD alone)"
)]
struct Args {
    /// A training output directory (fkd-train --out).
    #[arg(long, value_name = "DIR")]
    dir: PathBuf,
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("fkd-export: error: {e}");
        std::process::exit(1);
    }
}

fn read(p: PathBuf) -> Result<String, String> {
    std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))
}

fn weights(p: PathBuf) -> Result<MlpWeights, String> {
    serde_json::from_str(&read(p.clone())?).map_err(|e| format!("{}: not MLP weights JSON: {e}", p.display()))
}

fn run(a: Args) -> Result<(), String> {
    let fkd = weights(a.dir.join("fkd_weights.json"))?;
    // A run of fkd-train --fkd-only has no IKD: export the FKD alone.
    let ikd_path = a.dir.join("ikd_weights.json");
    let ikd = if ikd_path.exists() { Some(weights(ikd_path)?) } else { None };
    let p = a.dir.join("summary.json");
    let summary: serde_json::Value =
        serde_json::from_str(&read(p.clone())?).map_err(|e| format!("{}: not JSON: {e}", p.display()))?;
    let (f, i) = export_trained(&a.dir, &fkd, ikd.as_ref(), &summary).map_err(|e| e.to_string())?;
    match i {
        Some(i) => eprintln!("fkd-export: wrote {} and {}", f.display(), i.display()),
        None => eprintln!("fkd-export: wrote {} (no ikd_weights.json: no IKD)", f.display()),
    }
    Ok(())
}
