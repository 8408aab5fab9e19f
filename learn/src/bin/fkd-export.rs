//! `fkd-export`: (re)writes the ONNX models of a training run from its JSON weights and summary, or writes the
//! weight-space blend of two FKDs (a model and its fine-tuned version).

use std::path::PathBuf;

use clap::Parser;
use fkd_learn::mlp::MlpWeights;
use fkd_learn::onnx_export::{export_trained, read_onnx, read_onnx_with_metadata, write_onnx};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-export",
    version,
    about = "Write DIR/fkd.onnx and DIR/ikd.onnx from DIR/fkd_weights.json, DIR/ikd_weights.json and DIR/summary.json \
(the files fkd-train writes; without ikd_weights.json, from fkd-train --fkd-only, the FKD alone). With --blend FROM TO \
--out FILE: the FKD whose weights are (1 - alpha) FROM + alpha TO, for a model TO fine-tuned from FROM (fkd-train \
--init FROM): the two share their normalization, so the blend lies between them (docs/training.md \"The halfway \
blend\")"
)]
struct Args {
    /// A training output directory (fkd-train --out).
    #[arg(long, value_name = "DIR", required_unless_present = "blend", conflicts_with = "blend")]
    dir: Option<PathBuf>,
    /// Two FKD models (ONNX): the one fine-tuning started from and the fine-tuned one. They must share their
    /// size, input layout, prior and normalization; the error names what differs.
    #[arg(long, num_args = 2, value_names = ["FROM.onnx", "TO.onnx"], requires = "out")]
    blend: Option<Vec<PathBuf>>,
    /// With --blend: how far from FROM towards TO (0: FROM, 1: TO).
    #[arg(long, default_value_t = 0.5, requires = "blend")]
    alpha: f32,
    /// With --blend: the model to write (its metadata is TO's, plus `blend`: FROM, TO and alpha).
    #[arg(long, value_name = "FILE", requires = "blend")]
    out: Option<PathBuf>,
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
    if let (Some(b), Some(out)) = (&a.blend, &a.out) {
        return blend(&b[0], &b[1], a.alpha, out);
    }
    let dir = a.dir.expect("clap: --dir or --blend");
    let fkd = weights(dir.join("fkd_weights.json"))?;
    // A run of fkd-train --fkd-only has no IKD: export the FKD alone.
    let ikd_path = dir.join("ikd_weights.json");
    let ikd = if ikd_path.exists() { Some(weights(ikd_path)?) } else { None };
    let p = dir.join("summary.json");
    let summary: serde_json::Value =
        serde_json::from_str(&read(p.clone())?).map_err(|e| format!("{}: not JSON: {e}", p.display()))?;
    let (f, i) = export_trained(&dir, &fkd, ikd.as_ref(), &summary).map_err(|e| e.to_string())?;
    match i {
        Some(i) => eprintln!("fkd-export: wrote {} and {}", f.display(), i.display()),
        None => eprintln!("fkd-export: wrote {} (no ikd_weights.json: no IKD)", f.display()),
    }
    Ok(())
}

fn blend(from: &PathBuf, to: &PathBuf, alpha: f32, out: &PathBuf) -> Result<(), String> {
    let wf = read_onnx(from).map_err(|e| e.to_string())?;
    let (wt, meta) = read_onnx_with_metadata(to).map_err(|e| e.to_string())?;
    let w = wf.blend(&wt, alpha).map_err(|e| format!("--blend {} {}: {e}", from.display(), to.display()))?;
    let mut meta: Vec<(String, String)> = meta.into_iter().filter(|(k, _)| k != "blend").collect();
    let note =
        serde_json::json!({ "from": from.display().to_string(), "to": to.display().to_string(), "alpha": alpha });
    meta.push(("blend".into(), note.to_string()));
    write_onnx(out, &w, &meta).map_err(|e| e.to_string())?;
    eprintln!(
        "fkd-export: wrote {} = {:.3} x {} + {alpha:.3} x {}",
        out.display(),
        1.0 - alpha,
        from.display(),
        to.display()
    );
    Ok(())
}
