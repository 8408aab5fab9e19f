//! `fkd-const-control`: publishes a constant control (v, omega) on the control queue for a while, the way
//! the updater publishes plans. A calibration check for a real car (it should drive a circle of radius
//! v / omega) and the driver of the first closed-loop demo.

use std::sync::atomic::Ordering;

use clap::Parser;
use fkd_common::cli::{exit_on_error, shutdown_flag, SystemArgs};
use fkd_common::clock::{s_to_ns, Clock, Deadlines, MonotonicClock};
use fkd_common::ipc::{self, Pub};
use fkd_common::{Control, ControlQueue, MAX_STEPS};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-const-control",
    version,
    about = "Publish a constant control (v, omega) on the control queue for a fixed time, then stop publishing",
    long_about = "Publishes a constant control (v [m/s], omega [rad/s]) on <prefix>/queue every period, each queue \
covering the next --horizon seconds with absolute slot times, like the updater. When it stops (after --duration \
or on SIGINT/SIGTERM) nothing more is published and the executor's watchdog brakes the car once the last queue \
runs out. On a real car: lift the wheels first, or make sure there is room for a circle of radius v / omega."
)]
struct Args {
    /// Commanded forward speed [m/s].
    #[arg(long, allow_negative_numbers = true)]
    v: f64,
    /// Commanded angular velocity [rad/s].
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.0)]
    omega: f64,
    /// How long to publish [s].
    #[arg(long, default_value_t = 5.0)]
    duration: f64,
    /// How far ahead each queue reaches [s] (at most 5 s).
    #[arg(long, default_value_t = 0.5)]
    horizon: f64,
    #[command(flatten)]
    sys: SystemArgs,
}

fn main() {
    exit_on_error("fkd-const-control", run(Args::parse()));
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    if !(args.v.is_finite() && args.omega.is_finite()) {
        return Err(format!("--v {} --omega {}: expected finite numbers", args.v, args.omega).into());
    }
    if !(args.duration.is_finite() && args.duration > 0.0) {
        return Err(format!("--duration {}: expected a positive number of seconds", args.duration).into());
    }
    let (cfg, prefix) = args.sys.load()?;
    let ex: fkd_executor::core::ExecutorConfig = cfg.section("executor")?;
    let tau = ex.period_ns();
    let slots = ((args.horizon / (tau as f64 * 1e-9)).round() as usize).clamp(1, MAX_STEPS);

    let stop = shutdown_flag()?;
    let node = ipc::node("fkd-const-control", &prefix)?;
    let publisher: Pub<ControlQueue> = Pub::new(&node, &prefix, &ipc::QUEUE)?;
    let clock = MonotonicClock;
    let start = clock.now_ns();
    let end = start + s_to_ns(args.duration);
    let mut deadlines = Deadlines::new(start, tau);
    let control = Control { v: args.v, omega: args.omega };
    eprintln!(
        "fkd-const-control: v = {} m/s, omega = {} rad/s for {} s on {}",
        args.v,
        args.omega,
        args.duration,
        publisher.service()
    );
    let mut q = ControlQueue {
        dt_ns: tau,
        len: slots as u32,
        source: fkd_common::queue_source::OPERATOR,
        ..Default::default()
    };
    q.controls[..slots].fill(control);
    let mut seq = 0;
    while !stop.load(Ordering::Relaxed) {
        let now = clock.now_ns();
        if now >= end {
            break;
        }
        q.seq = seq;
        q.t_pub_ns = now;
        q.t_start_ns = now - now % tau;
        publisher.send(&q)?;
        seq += 1;
        clock.sleep_until(deadlines.advance(now));
    }
    eprintln!("fkd-const-control: published {seq} queues; stopped publishing");
    Ok(())
}
