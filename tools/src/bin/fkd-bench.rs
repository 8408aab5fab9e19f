//! `fkd-bench`: the real-time figures of the system in one run on this machine (`fkd_tools::bench`).

use std::path::PathBuf;

use clap::Parser;
use fkd_common::config::ConfigFile;
use fkd_optimizer::OptimizerConfig;
use fkd_tools::bench::{self, Options};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-bench",
    version,
    about = "Real-time benchmark: IPC hops (shared memory vs UDP vs Unix socket), planning cycles on one core, idle CPU, pipeline overhead",
    long_about = "Real-time benchmark of Optim-FKD on this machine, in one run (docs/realtime.md). Measures: the \
event-driven iceoryx2 hop between two processes for StateEstimate and ControlPlan against UDP loopback and a \
Unix-domain datagram socket carrying the same bytes (samples 1 ms apart: cold wake-ups); the path-following cycle \
and the connector's replan with the shipped FKD (ONNX Runtime, one thread) and the bicycle baseline, pinned to one \
CPU, and one batch-41 rollout of 1 s; the CPU share of the real fkd-estimator + fkd-updater with a 200 Hz sensor \
stream and no plans; and the pipeline overhead (sensor sample published -> control queue received, minus the \
solve time) through the real fkd-estimator, fkd-optimizer (bicycle model) and fkd-updater. Every part uses its \
own service prefix, so a running system is not disturbed. The system binaries are looked up in FKD_BIN_DIR, else \
beside this binary. A figure that cannot be measured is null, with the reason on stderr."
)]
struct Args {
    /// Print one JSON object as the last line of stdout (after the summary).
    #[arg(long)]
    json: bool,
    /// A short run (a few seconds of each part; for tests): the figures are noisier.
    #[arg(long)]
    quick: bool,
    /// Pin the cycle timings to this CPU (default: the last CPU this process may run on).
    #[arg(long, value_name = "N")]
    cpu: Option<usize>,
    /// The FKD model (default models/fkd.onnx of the working directory, else of the repository).
    #[arg(long, value_name = "FILE")]
    model: Option<PathBuf>,
    /// Folder of fkd-estimator, fkd-optimizer, fkd-updater (default FKD_BIN_DIR, else this binary's folder).
    #[arg(long, value_name = "DIR")]
    bin_dir: Option<PathBuf>,
    /// Configuration override file for the cycle timings' optimizer (e.g. `[optimizer.follow] objective`);
    /// may be given several times. The pipeline and idle-CPU parts run the built-in configuration.
    #[arg(long, value_name = "FILE")]
    config: Vec<PathBuf>,
    /// Internal: the receiving process of a hop measurement (TRANSPORT,MSG,TARGET).
    #[arg(long, hide = true, value_name = "SPEC")]
    child: Option<String>,
}

fn main() {
    let a = Args::parse();
    if let Some(spec) = &a.child {
        if let Err(e) = bench::child(spec) {
            eprintln!("fkd-bench --child: error: {e}");
            std::process::exit(1);
        }
        return;
    }
    let optimizer = match ConfigFile::load(&a.config)
        .map_err(|e| e.to_string())
        .and_then(|c| OptimizerConfig::from_config(&c).map_err(|e| e.to_string()))
    {
        Ok(o) => o,
        Err(e) => {
            eprintln!("fkd-bench: error: --config {:?}: {e}", a.config);
            std::process::exit(2);
        }
    };
    let o = Options { quick: a.quick, cpu: a.cpu, model: a.model, bin_dir: a.bin_dir, optimizer };
    let m = bench::run(&o);
    print!("{}", bench::summary(&m));
    if a.json {
        println!("{}", serde_json::Value::Object(m));
    }
}
