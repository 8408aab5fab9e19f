//! `fkd-estimator`: sensor samples in, state estimates out (event-driven, at the sensor rate).

use std::sync::atomic::Ordering;
use std::time::Duration;

use clap::Parser;
use fkd_common::cli::{exit_on_error, shutdown_flag, SystemArgs};
use fkd_common::clock::{Clock, MonotonicClock};
use fkd_common::ipc::{self, Pub, Sub};
use fkd_common::{SensorSample, StateEstimate};
use fkd_estimator::{EstimatorConfig, EstimatorCore};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-estimator",
    version,
    about = "State estimator: <prefix>/sensor -> <prefix>/state (measurement-time stamped, continuous heading)",
    long_about = "State estimator. Reads pose + body-twist samples from <prefix>/sensor (a tracking camera driver, \
or fkd-sim) and publishes one state estimate per valid sample on <prefix>/state, stamped with the measurement \
time; the service keeps the last 5 s for subscribers that join late. Heading is continuous (unwrapped). \
Non-finite, out-of-order, duplicate and future-stamped samples are dropped and counted; a sensor dropout \
publishes STALE estimates instead of repeating the last one as fresh."
)]
struct Args {
    #[command(flatten)]
    sys: SystemArgs,
}

fn main() {
    exit_on_error("fkd-estimator", run(Args::parse()));
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    let (cfg, prefix) = args.sys.load()?;
    let est_cfg: EstimatorConfig = cfg.section("estimator")?;
    est_cfg.validate()?;

    let stop = shutdown_flag()?;
    let node = ipc::node("fkd-estimator", &prefix)?;
    let sensor: Sub<SensorSample> = Sub::new(&node, &prefix, &ipc::SENSOR)?;
    let state_pub: Pub<StateEstimate> = Pub::new(&node, &prefix, &ipc::STATE)?;
    let mut core = EstimatorCore::new(&est_cfg);
    let clock = MonotonicClock;
    eprintln!("fkd-estimator: {} -> {}", sensor.service(), state_pub.service());

    let mut errors = 0u64;
    let mut report = |e: &dyn std::fmt::Display| {
        errors += 1;
        if errors.is_power_of_two() {
            eprintln!("fkd-estimator: warning: {e} ({errors} so far)");
        }
    };
    // Sleeps on the sensor topic's event until a sample is published or on_idle has a STALE estimate due,
    // at most 100 ms (the shutdown flag is looked at).
    while !stop.load(Ordering::Relaxed) {
        let mut got = false;
        loop {
            match sensor.recv() {
                Ok(Some(s)) => {
                    got = true;
                    if let Ok(e) = core.on_sample(&s, clock.now_ns()) {
                        if let Err(err) = state_pub.send(&e) {
                            report(&err);
                        }
                    }
                }
                Ok(None) => break,
                Err(err) => {
                    report(&err);
                    break;
                }
            }
        }
        if !got {
            if let Some(e) = core.on_idle(clock.now_ns()) {
                if e.seq == 0 || core.stats().stale_published == 1 {
                    eprintln!(
                        "fkd-estimator: sensor silent for {} ms: publishing STALE estimates",
                        est_cfg.stale_after_s * 1e3
                    );
                }
                if let Err(err) = state_pub.send(&e) {
                    report(&err);
                }
            }
        }
        let now = clock.now_ns();
        let timeout_ns = core.next_idle_deadline_ns().map_or(100_000_000, |d| d.saturating_sub(now)).min(100_000_000);
        if let Err(err) = sensor.wait(Duration::from_nanos(timeout_ns)) {
            report(&err);
            clock.sleep_until(clock.now_ns() + 1_000_000);
        }
    }
    let s = core.stats();
    eprintln!(
        "fkd-estimator: stopped: {} estimates ({} stale), dropped {} non-finite, {} out of order, {} duplicates, {} from the future; {} sensor samples never arrived",
        s.published, s.stale_published, s.non_finite, s.out_of_order, s.duplicates, s.from_the_future, s.sensor_gaps
    );
    Ok(())
}
