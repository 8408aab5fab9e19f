//! `fkd-fuzz`: the long fuzz run of every parser a user or a device feeds (see `fkd_tools::fuzz`). Not part
//! of CI: run it for minutes in release (`cargo run --release -p fkd-tools --bin fkd-fuzz -- --seconds 180`).

use clap::Parser;
use fkd_tools::fuzz::{self, TARGETS};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-fuzz",
    version,
    about = "Fuzz every input parser (VESC frames, config, path CSV, recordings, joystick, pose, ONNX models) with \
             random and mutated inputs; prints per-target counts and a final JSON line; exits 1 on any crash",
    after_help = "Targets: vesc-stream, vesc-payload, config, path, record, joystick, pose, onnx (onnx needs ONNX \
                  Runtime: scripts/setup or ORT_DYLIB_PATH; skipped without it). A crash report names the target, \
                  the seed and the input number; rerun with the same --seed and --targets to reproduce it."
)]
struct Args {
    /// Total run time [s], shared equally by the targets.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Seed of the random inputs (each target draws from its own stream of it).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Comma-separated targets (default: all).
    #[arg(long, value_delimiter = ',')]
    targets: Option<Vec<String>>,
}

fn main() {
    let args = Args::parse();
    let targets: Vec<String> = args.targets.unwrap_or_else(|| TARGETS.iter().map(|t| t.to_string()).collect());
    if let Some(bad) = targets.iter().find(|t| !TARGETS.contains(&t.as_str())) {
        eprintln!("fkd-fuzz: error: unknown target {bad:?} (targets: {})", TARGETS.join(", "));
        std::process::exit(2);
    }
    if !(args.seconds.is_finite() && args.seconds >= 0.0) {
        eprintln!("fkd-fuzz: error: --seconds {}: expected a number of seconds >= 0", args.seconds);
        std::process::exit(2);
    }
    println!("fkd-fuzz: seed {}, {} s over {} targets", args.seed, args.seconds, targets.len());
    println!(
        "{:<13} {:>10} {:>10} {:>10} {:>8} {:>12} {:>7}",
        "target", "tried", "ok", "errors", "crashes", "slowest_ms", "s"
    );
    let counts = fuzz::run(&targets, args.seconds, 0, args.seed, |c| match &c.skipped {
        Some(why) => println!("{:<13} skipped: {why}", c.target),
        None => println!(
            "{:<13} {:>10} {:>10} {:>10} {:>8} {:>12.3} {:>7.1}",
            c.target, c.tried, c.ok, c.errors, c.crashes, c.slowest_ms, c.seconds
        ),
    });
    let crashes: u64 = counts.iter().map(|c| c.crashes).sum();
    let tried: u64 = counts.iter().map(|c| c.tried).sum();
    let json = serde_json::json!({
        "seed": args.seed,
        "seconds": args.seconds,
        "tried": tried,
        "crashes": crashes,
        "targets": counts,
    });
    println!("{json}");
    if crashes > 0 {
        std::process::exit(1);
    }
}
