//! `fkd-metrics`: lap metrics of a driven ground-truth trace (fkd-sim --truth-csv) against a path.

use std::path::PathBuf;

use clap::Parser;
use fkd_common::geometry::{Localizer, Path};
use fkd_tools::metrics::{lap_metrics, Pose};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-metrics",
    version,
    about = "Lap metrics (Hausdorff distance, mean distance, p95 lateral error, lap time) of a ground-truth trace against a path",
    long_about = "Reads a ground-truth CSV (fkd-sim --truth-csv: t,x,y,theta,...; t in seconds) and the path it \
followed, splits the trace into laps by the progress-aware localizer (lap 0 starts when the car starts moving), \
and prints per lap the symmetric Hausdorff distance between the lap's trace and the path, the mean distance from \
the driven points to the path, the 95th percentile lateral error and the lap time. A trace that is ever more \
than --fail-distance from the path is reported as failed (exit status 3)."
)]
struct Args {
    /// The path CSV the car followed.
    #[arg(long, value_name = "FILE")]
    path: PathBuf,
    /// The ground-truth CSV.
    #[arg(long, value_name = "FILE")]
    truth: PathBuf,
    /// Only the trace from this time on [s, the CSV's clock] (e.g. skip a previous run in an appended file).
    #[arg(long, value_name = "T")]
    from: Option<f64>,
    /// Distance from the path beyond which the run counts as failed [m].
    #[arg(long, default_value_t = 1.0)]
    fail_distance: f64,
    /// Also write the metrics as JSON here.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

fn main() {
    match run(Args::parse()) {
        Ok(failed) => std::process::exit(if failed { 3 } else { 0 }),
        Err(e) => {
            eprintln!("fkd-metrics: error: {e}");
            std::process::exit(1);
        }
    }
}

fn read_truth(file: &PathBuf, from: Option<f64>) -> Result<Vec<Pose>, String> {
    let text = std::fs::read_to_string(file).map_err(|e| format!("{}: {e}", file.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().ok_or_else(|| format!("{}: empty file", file.display()))?.split(',').collect();
    let col = |name: &str| {
        header.iter().position(|h| h.trim() == name).ok_or_else(|| {
            format!("{}: no `{name}` column in the header {:?} (expected fkd-sim's truth CSV)", file.display(), header)
        })
    };
    let (ct, cx, cy, ch) = (col("t")?, col("x")?, col("y")?, col("theta")?);
    let mut out = Vec::new();
    for (i, l) in lines.enumerate() {
        let f: Vec<&str> = l.split(',').collect();
        let num = |c: usize| -> Result<f64, String> {
            f.get(c).and_then(|s| s.trim().parse::<f64>().ok()).filter(|v| v.is_finite()).ok_or_else(|| {
                format!("{}: line {}: column {} is not a finite number: {l:?}", file.display(), i + 2, c + 1)
            })
        };
        let t = num(ct)?;
        if from.is_some_and(|t0| t < t0) {
            continue;
        }
        out.push(Pose { t_ns: (t * 1e9).round() as u64, x: num(cx)?, y: num(cy)?, theta: num(ch)? });
    }
    if out.len() < 2 {
        return Err(format!(
            "{}: fewer than 2 samples{}",
            file.display(),
            if from.is_some() { " after --from" } else { "" }
        ));
    }
    Ok(out)
}

fn run(a: Args) -> Result<bool, Box<dyn std::error::Error>> {
    let path = Path::from_csv(&a.path, 0.05)?;
    let trace = read_truth(&a.truth, a.from)?;
    let m = lap_metrics(&path, &trace, a.fail_distance, Localizer::new(1.0, 2.0));
    println!(
        "{:>4} {:>9} {:>13} {:>15} {:>15}",
        "lap", "time [s]", "Hausdorff [m]", "mean dist. [m]", "p95 lateral [m]"
    );
    for l in &m.laps {
        println!(
            "{:>4} {:>9.2} {:>13.3} {:>15.3} {:>15.3}",
            l.lap, l.lap_time_s, l.hausdorff_m, l.mean_distance_m, l.p95_lateral_m
        );
    }
    let worst = m.laps.iter().map(|l| l.hausdorff_m).fold(f64::NAN, f64::max);
    println!(
        "{} complete lap(s), {:.1} m driven: Hausdorff distance {:.3} m (worst lap), mean distance {:.3} m; largest \
         distance from the path {:.3} m{}",
        m.laps.len(),
        m.progress_m,
        worst,
        m.mean(|l| l.mean_distance_m),
        m.max_distance_m,
        if m.failed { format!(" -> FAILED (left the path by more than {} m)", a.fail_distance) } else { String::new() }
    );
    if let Some(j) = &a.json {
        std::fs::write(j, serde_json::to_string_pretty(&m)?).map_err(|e| format!("{}: {e}", j.display()))?;
    }
    Ok(m.failed)
}
