//! `fkd-export`: (re)writes the ONNX models of a training run from its JSON weights and summary, or writes the
//! weight-space blend of two FKDs (a model and its fine-tuned version), or the ensemble of several (the mean of
//! their predictions).

use std::path::PathBuf;

use clap::Parser;
use fkd_learn::mlp::MlpWeights;
use fkd_learn::onnx_export::{
    ensemble_metadata, export_trained_members, read_members_onnx, write_ensemble_onnx, write_members_onnx, write_onnx,
};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-export",
    version,
    about = "Write DIR/fkd.onnx and DIR/ikd.onnx from DIR/fkd_weights.json, DIR/ikd_weights.json and DIR/summary.json \
(the files fkd-train writes; without ikd_weights.json, from fkd-train --fkd-only, the FKD alone). With --blend FROM TO \
--out FILE: the FKD whose weights are (1 - alpha) FROM + alpha TO, for a model TO fine-tuned from FROM (fkd-train \
--init FROM): the two share their normalization, so the blend lies between them (docs/training.md \"The halfway \
blend\"). With --ensemble M1 M2 ... --out FILE: one FKD whose prediction is the mean of the members' (each \
network with its own normalization, in one graph: the same ONNX contract; docs/training.md \"Ensembles\"). With --member K ENSEMBLE --out FILE: member K \
of an ensemble as a model of its own"
)]
struct Args {
    /// A training output directory (fkd-train --out).
    #[arg(long, value_name = "DIR", required_unless_present_any = ["blend", "ensemble", "member"], conflicts_with_all = ["blend", "ensemble", "member"])]
    dir: Option<PathBuf>,
    /// Two FKD models (ONNX): the one fine-tuning started from and the fine-tuned one. They must share their
    /// size, input layout, prior and normalization; the error names what differs.
    #[arg(long, num_args = 2, value_names = ["FROM.onnx", "TO.onnx"], requires = "out", conflicts_with = "ensemble")]
    blend: Option<Vec<PathBuf>>,
    /// Two or more FKD models (ONNX) with the same input layout, output and prior, e.g. trained on the same
    /// data from different initializations (fkd-train --init-seed): written as one model whose prediction is
    /// the mean of theirs. Each costs the optimizer one network evaluation.
    #[arg(long, num_args = 2.., value_name = "MODEL.onnx", requires = "out")]
    ensemble: Option<Vec<PathBuf>>,
    /// One member of an ensemble as a model of its own (K from 0, then the ensemble), e.g. for a computer too
    /// slow for the ensemble's solve times: `--member 0 models/fkd.onnx --out single.onnx`.
    #[arg(long, num_args = 2, value_names = ["K", "ENSEMBLE.onnx"], requires = "out", conflicts_with_all = ["blend", "ensemble"])]
    member: Option<Vec<String>>,
    /// With --blend: how far from FROM towards TO (0: FROM, 1: TO).
    #[arg(long, default_value_t = 0.5, requires = "blend")]
    alpha: f32,
    /// With --blend: the model to write (its metadata is TO's, plus `blend`: FROM, TO and alpha). With
    /// --ensemble: the model to write (its metadata is the first member's, plus `ensemble`: their number and files). With
    /// --member: the member's model (the ensemble's metadata, plus `member_of`).
    #[arg(long, value_name = "FILE")]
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
    if let (Some(m), Some(out)) = (&a.ensemble, &a.out) {
        return ensemble(m, out);
    }
    if let (Some(m), Some(out)) = (&a.member, &a.out) {
        return member(&m[0], &PathBuf::from(&m[1]), out);
    }
    if a.out.is_some() {
        return Err("--out is the model --blend, --ensemble or --member writes; with --dir the models go to DIR".into());
    }
    let dir = a.dir.expect("clap: --dir or --blend");
    let mut fkds = vec![weights(dir.join("fkd_weights.json"))?];
    // An ensemble's other members (fkd-train --init ENSEMBLE).
    while dir.join(format!("fkd_member{}_weights.json", fkds.len())).exists() {
        fkds.push(weights(dir.join(format!("fkd_member{}_weights.json", fkds.len())))?);
    }
    // A run of fkd-train --fkd-only has no IKD: export the FKD alone.
    let ikd_path = dir.join("ikd_weights.json");
    let ikd = if ikd_path.exists() { Some(weights(ikd_path)?) } else { None };
    let p = dir.join("summary.json");
    let summary: serde_json::Value =
        serde_json::from_str(&read(p.clone())?).map_err(|e| format!("{}: not JSON: {e}", p.display()))?;
    let (f, i) = export_trained_members(&dir, &fkds, ikd.as_ref(), &summary).map_err(|e| e.to_string())?;
    match i {
        Some(i) => eprintln!("fkd-export: wrote {} and {}", f.display(), i.display()),
        None => eprintln!("fkd-export: wrote {} (no ikd_weights.json: no IKD)", f.display()),
    }
    Ok(())
}

fn blend(from: &PathBuf, to: &PathBuf, alpha: f32, out: &PathBuf) -> Result<(), String> {
    let (wf, _) = read_members_onnx(from).map_err(|e| e.to_string())?;
    let (wt, meta) = read_members_onnx(to).map_err(|e| e.to_string())?;
    let what = format!("--blend {} {}", from.display(), to.display());
    if wf.len() != wt.len() {
        return Err(format!("{what}: {} and {} networks (an ensemble blends member by member)", wf.len(), wt.len()));
    }
    let w = wf
        .iter()
        .zip(&wt)
        .enumerate()
        .map(|(k, (a, b))| a.blend(b, alpha).map_err(|e| format!("{what}: member {k}: {e}")))
        .collect::<Result<Vec<MlpWeights>, String>>()?;
    let mut meta: Vec<(String, String)> = meta.into_iter().filter(|(k, _)| k != "blend").collect();
    let note =
        serde_json::json!({ "from": from.display().to_string(), "to": to.display().to_string(), "alpha": alpha });
    meta.push(("blend".into(), note.to_string()));
    write_members_onnx(out, &w, &meta).map_err(|e| e.to_string())?;
    eprintln!(
        "fkd-export: wrote {} = {:.3} x {} + {alpha:.3} x {}{}",
        out.display(),
        1.0 - alpha,
        from.display(),
        to.display(),
        if w.len() > 1 { format!(" (each of the {} members)", w.len()) } else { String::new() }
    );
    Ok(())
}

fn ensemble(paths: &[PathBuf], out: &PathBuf) -> Result<(), String> {
    let mut members = Vec::new();
    let mut meta = Vec::new();
    for (k, p) in paths.iter().enumerate() {
        let (mut m, md) = read_members_onnx(p).map_err(|e| e.to_string())?;
        if m.len() != 1 {
            return Err(format!(
                "--ensemble {}: already an ensemble of {} networks; pass single models",
                p.display(),
                m.len()
            ));
        }
        if k == 0 {
            meta = md;
        }
        members.push(m.remove(0));
    }
    let mut meta: Vec<(String, String)> = meta.into_iter().filter(|(k, _)| k != "blend" && k != "ensemble").collect();
    let names: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
    meta.push(("ensemble".into(), ensemble_metadata(members.len(), &names)));
    write_ensemble_onnx(out, &members, &meta).map_err(|e| format!("--ensemble: {e}"))?;
    eprintln!("fkd-export: wrote {}: the mean of {} FKDs ({})", out.display(), members.len(), names.join(", "));
    Ok(())
}

fn member(k: &str, path: &PathBuf, out: &PathBuf) -> Result<(), String> {
    let (members, meta) = read_members_onnx(path).map_err(|e| e.to_string())?;
    let n = members.len();
    let k: usize = k
        .parse()
        .ok()
        .filter(|k| *k < n)
        .ok_or_else(|| format!("--member {k} {}: expected a member number from 0 to {}", path.display(), n - 1))?;
    let mut meta: Vec<(String, String)> = meta.into_iter().filter(|(key, _)| key != "ensemble").collect();
    meta.push((
        "member_of".into(),
        serde_json::json!({ "ensemble": path.display().to_string(), "member": k, "of": n }).to_string(),
    ));
    write_onnx(out, &members[k], &meta).map_err(|e| e.to_string())?;
    eprintln!("fkd-export: wrote {}: member {k} of the {n} in {}", out.display(), path.display());
    Ok(())
}
