//! `fkd-updater`: control plans in, the executor's control queue out (event-driven on plans).

use std::sync::atomic::Ordering;
use std::time::Duration;

use clap::Parser;
use fkd_common::cli::{exit_on_error, shutdown_flag, SystemArgs};
use fkd_common::clock::{Clock, MonotonicClock};
use fkd_common::ipc::{self, Pub, Sub};
use fkd_common::producer::Admission;
use fkd_common::{ControlPlan, ControlQueue};
use fkd_updater::{UpdaterConfig, UpdaterCore};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-updater",
    version,
    about = "Updater: <prefix>/plan -> <prefix>/queue (drops the first gamma + epsilon of each plan, absolute slot times)",
    long_about = "Updater. For every control plan on <prefix>/plan, computes gamma = now - t(xi) (xi: the state the plan \
started from, at its measurement time), drops the controls that are already over (gamma + epsilon, [updater] \
epsilon_s) and publishes the rest on <prefix>/queue with absolute slot times, replacing the executor's queue. \
Plans that are too old, malformed, non-finite or out of order are dropped, counted and logged: the executor runs \
out its queue and brakes. One optimizer at a time: another publisher's plans are ignored (and logged) until the \
followed one has been silent for [updater].handover_s."
)]
struct Args {
    #[command(flatten)]
    sys: SystemArgs,
}

fn main() {
    exit_on_error("fkd-updater", run(Args::parse()));
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    let (cfg, prefix) = args.sys.load()?;
    let up_cfg: UpdaterConfig = cfg.section("updater")?;
    up_cfg.validate()?;

    let stop = shutdown_flag()?;
    let node = ipc::node("fkd-updater", &prefix)?;
    let plans: Sub<ControlPlan> = Sub::new(&node, &prefix, &ipc::PLAN)?;
    let queue_pub: Pub<ControlQueue> = Pub::new(&node, &prefix, &ipc::QUEUE)?;
    let mut core = UpdaterCore::new(&up_cfg);
    let clock = MonotonicClock;
    eprintln!("fkd-updater: {} -> {} (epsilon {} ms)", plans.service(), queue_pub.service(), up_cfg.epsilon_s * 1e3);

    let mut errors = 0u64;
    let mut report = |e: &dyn std::fmt::Display| {
        errors += 1;
        if errors.is_power_of_two() {
            eprintln!("fkd-updater: warning: {e} ({errors} so far)");
        }
    };
    // Sleeps on the plan topic's event until a plan is published (at most 100 ms: the shutdown flag).
    while !stop.load(Ordering::Relaxed) {
        loop {
            match plans.recv_from() {
                Ok(Some((p, from))) => {
                    let now = clock.now_ns();
                    match core.admit(from, now) {
                        Admission::Follow => {}
                        Admission::TakeOver { previous, .. } => eprintln!(
                            "fkd-updater: following the plans of {}{}",
                            plans.publisher_label(from),
                            previous.map(|p| format!(": {} fell silent", plans.publisher_label(p))).unwrap_or_default()
                        ),
                        Admission::Ignore { followed } => {
                            let n = core.stats().ignored;
                            if n.is_power_of_two() {
                                eprintln!(
                                    "fkd-updater: warning: IGNORING the plans of {}: following {}; {n} ignored so far",
                                    plans.publisher_label(from),
                                    plans.publisher_label(followed)
                                );
                            }
                            continue;
                        }
                    }
                    match core.on_plan(&p, now) {
                        Ok(q) => {
                            if let Err(e) = queue_pub.send(&q) {
                                report(&e);
                            }
                        }
                        Err(d) => report(&d),
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    report(&e);
                    break;
                }
            }
        }
        if let Err(e) = plans.wait(Duration::from_millis(100)) {
            report(&e);
            clock.sleep_until(clock.now_ns() + 1_000_000);
        }
    }
    let s = core.stats();
    eprintln!(
        "fkd-updater: stopped: {} plans forwarded, {} dropped, {} of other publishers ignored",
        s.forwarded, s.dropped, s.ignored
    );
    Ok(())
}
