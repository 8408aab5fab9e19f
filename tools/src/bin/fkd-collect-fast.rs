//! `fkd-collect-fast`: faster-than-real-time data collection. The same sim, estimator, executor and random
//! teleop code as a live collection, stepped in simulated time in one process, writing the same recording
//! format as `fkd-record`.

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use fkd_common::cli::{exit_on_error, SystemArgs};
use fkd_common::clock::MonotonicClock;
use fkd_common::record::{Header, Writer};
use fkd_tools::lockstep::Lockstep;

#[derive(Parser, Debug)]
#[command(
    name = "fkd-collect-fast",
    version,
    about = "Faster-than-real-time data collection: sim + estimator + executor + random teleop in lockstep, recorded",
    long_about = "Steps the simulated car, the estimator, the executor (over an in-memory serial line) and the random \
teleop policy in simulated time in one process and records every stream in fkd-record's format, so an hour of \
driving does not take an hour. Vehicle and policy come from the configuration ([sim], [teleop.random], ...)."
)]
struct Args {
    /// Minutes of simulated driving.
    #[arg(long)]
    minutes: f64,
    /// Output recording (conventionally *.fkdlog).
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Seed: sets [teleop.random].seed to N and [sim].seed to N + 1.
    #[arg(long)]
    seed: Option<u64>,
    #[command(flatten)]
    sys: SystemArgs,
}

fn main() {
    exit_on_error("fkd-collect-fast", run(Args::parse()));
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    if !(args.minutes.is_finite() && args.minutes > 0.0) {
        return Err(format!("--minutes {}: expected a positive number", args.minutes).into());
    }
    let (mut cfg, prefix) = args.sys.load()?;
    if let Some(s) = args.seed {
        cfg.set("teleop.random.seed", toml::Value::Integer(s as i64), "--seed")?;
        cfg.set("sim.seed", toml::Value::Integer(s as i64 + 1), "--seed")?;
    }
    // Simulated time starts at the real monotonic time, so the timestamps look like a live run's.
    let start = MonotonicClock::now();
    let mut sys = Lockstep::new(&cfg, start)?;
    let header = Header::new(
        format!("fkd-collect-fast {} (lockstep, simulated time)", env!("CARGO_PKG_VERSION")),
        prefix,
        cfg.to_toml(),
        start,
    );
    let mut w = Writer::create(&args.out, &header)?;
    let wall = Instant::now();
    let total_s = args.minutes * 60.0;
    let mut done = 0.0;
    while done < total_s {
        let chunk = (total_s - done).min(60.0);
        sys.run(chunk, &mut w)?;
        done += chunk;
        eprintln!(
            "fkd-collect-fast: {:.1} / {:.1} min simulated ({:.1} s wall)",
            done / 60.0,
            args.minutes,
            wall.elapsed().as_secs_f64()
        );
    }
    let s = sys.stats();
    let wall_s = wall.elapsed().as_secs_f64();
    eprintln!(
        "fkd-collect-fast: {:.1} min of driving in {:.1} s ({:.0}x real time) -> {} ({:.1} MB): {} sensor, {} state, {} queue, {} actuation, {} telemetry, {} truth records; {} braking periods, {} returns into the arena",
        s.sim_seconds / 60.0,
        wall_s,
        s.sim_seconds / wall_s,
        args.out.display(),
        w.bytes() as f64 / 1e6,
        s.sensor,
        s.state,
        s.queue,
        s.actuation,
        s.telemetry,
        s.truth,
        s.brake_periods,
        s.arena_returns
    );
    Ok(())
}
