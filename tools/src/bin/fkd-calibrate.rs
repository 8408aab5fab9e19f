//! `fkd-calibrate`: estimates the ERPM and servo maps of `[calibration]` from a recording of constant-control
//! runs and prints them as an override file.

use std::path::PathBuf;

use clap::Parser;
use fkd_common::cli::exit_on_error;
use fkd_common::clock::ns_to_s;
use fkd_tools::calibrate::{calibrate_file, recorded_wheelbase, CalibrateParams};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-calibrate",
    version,
    about = "Estimate [calibration] (ERPM and servo maps) from a recording of fkd-const-control runs",
    long_about = "Reads a recording (fkd-record) of constant-control runs (fkd-const-control: a few speeds straight \
ahead, a few turn rates at a low speed, several seconds each; docs/calibration.md), finds the steady segments (the \
executor sending the same ERPM and servo position), averages the estimated forward speed and yaw rate after the \
settling time, and fits ERPM = erpm_per_mps * vx + erpm_offset and servo = servo_per_rad * steer + servo_offset with \
steer = atan(L * omega / vx) (the ERPM map from the segments that drove nearly straight). Prints the [calibration] override file on stdout (or to --out) and the segments on \
stderr. Use it with --config FILE on every process."
)]
struct Args {
    /// The recording (*.fkdlog).
    file: PathBuf,
    /// Write the override file here instead of stdout.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Wheelbase L [m] (default: [calibration].wheelbase_m of the recorded configuration).
    #[arg(long, allow_negative_numbers = true, value_name = "M")]
    wheelbase: Option<f64>,
    /// Seconds skipped at the start of each segment.
    #[arg(long, allow_negative_numbers = true, value_name = "S", default_value_t = 1.0)]
    settle: f64,
    /// Shortest averaging window after the settling time [s].
    #[arg(long, allow_negative_numbers = true, value_name = "S", default_value_t = 1.0)]
    min_window: f64,
    /// Segments slower than this are not used [m/s].
    #[arg(long, allow_negative_numbers = true, value_name = "MPS", default_value_t = 0.3)]
    min_speed: f64,
    /// Only segments that steered less than this fit the ERPM map [rad] (tires slip more in a turn).
    #[arg(long, allow_negative_numbers = true, value_name = "RAD", default_value_t = 0.1)]
    straight_steer: f64,
}

fn main() {
    exit_on_error("fkd-calibrate", run(Args::parse()));
}

fn run(a: Args) -> Result<(), Box<dyn std::error::Error>> {
    let wheelbase_m = match a.wheelbase {
        Some(l) => l,
        None => recorded_wheelbase(&a.file)?,
    };
    let p = CalibrateParams {
        settle_s: a.settle,
        min_window_s: a.min_window,
        min_speed_mps: a.min_speed,
        wheelbase_m,
        straight_steer_rad: a.straight_steer,
    };
    let fit = calibrate_file(&a.file, &p)?;
    eprintln!("fkd-calibrate: {} segments in {} (L = {} m):", fit.segments.len(), a.file.display(), wheelbase_m);
    eprintln!(
        "  {:>8} {:>6} {:>9} {:>7} {:>8} {:>8} {:>7}",
        "start_s", "len_s", "erpm", "servo", "vx", "omega", "states"
    );
    let t0 = fit.segments.first().map_or(0, |s| s.t_start_ns);
    for s in &fit.segments {
        eprintln!(
            "  {:>8.1} {:>6.1} {:>9.0} {:>7.4} {:>8.3} {:>8.3} {:>7}",
            ns_to_s(s.t_start_ns - t0),
            ns_to_s(s.t_end_ns - s.t_start_ns),
            s.erpm,
            s.servo,
            s.vx,
            s.omega,
            s.samples
        );
    }
    let toml = fit.to_toml();
    match &a.out {
        Some(path) => {
            std::fs::write(path, &toml).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
            eprintln!("fkd-calibrate: wrote {}", path.display());
        }
        None => print!("{toml}"),
    }
    Ok(())
}
