//! `fkd-executor`: drives the VESC at a fixed rate from the control queue; brakes when no fresh control is
//! there, when the serial port is lost, and on SIGINT/SIGTERM.

use std::sync::atomic::Ordering;

use clap::Parser;
use fkd_common::cli::{exit_on_error, shutdown_flag, SystemArgs};
use fkd_common::clock::{ns_to_s, Clock, Deadlines, MonotonicClock};
use fkd_common::config::Calibration;
use fkd_common::ipc::{self, Pub, Sub};
use fkd_common::producer::{Admission, ProducerId};
use fkd_common::{queue_source, Actuation, ControlQueue, VescTelemetry, MAX_STEPS};
use fkd_executor::core::{ExecutorConfig, ExecutorCore};
use fkd_executor::link::SerialLink;
use fkd_executor::Executor;

#[derive(Parser, Debug)]
#[command(
    name = "fkd-executor",
    version,
    about = "Fixed-rate executor: control queue -> VESC commands on a serial port, with a braking watchdog",
    long_about = "Fixed-rate executor. Every period (absolute deadlines, [executor].rate_hz, 20 Hz by default) it takes \
the control of the current slot from <prefix>/queue, turns (v, omega) into ERPM and servo position through \
[calibration] with clipping and rate limits, writes SET_RPM + SET_SERVO_POS (+ GET_VALUES) to the VESC, and \
publishes what it sent on <prefix>/actuation and the VESC's replies on <prefix>/telemetry. It follows one \
producer on <prefix>/queue at a time: another publisher's queues are ignored (and logged) until the followed one \
is silent for [executor].max_queue_age_s, except that an operator's queues (fkd-teleop) take over from autonomy \
at once. A queue older than twice its producer's recent publication interval (within [executor].min_queue_age_s \
and max_queue_age_s) is not followed: the producer is gone and the car brakes at once. With a fresh queue but no \
control for the current slot it holds the last one for [executor].max_staleness_s, then brakes (SET_CURRENT_BRAKE, \
servo centred) and keeps sending every period. SIGINT/SIGTERM: brake, centre, exit 0. A missing or lost serial port is reopened with backoff."
)]
struct Args {
    /// Serial port of the VESC (e.g. /dev/ttyACM0, or the simulator's --serial-link).
    #[arg(long, value_name = "PATH")]
    port: String,
    #[command(flatten)]
    sys: SystemArgs,
}

fn log(msg: &str) {
    eprintln!("fkd-executor: {msg}");
}

fn take_over_line(
    sub: &Sub<ControlQueue>,
    from: ProducerId,
    source: u32,
    previous: Option<ProducerId>,
    preempted: bool,
) -> String {
    let who = format!("{} ({})", sub.publisher_label(from), queue_source::name(source));
    match previous {
        None => format!("following control queues of {who}"),
        Some(p) if preempted => format!("{who} TAKES OVER from {}", sub.publisher_label(p)),
        Some(p) => format!("following control queues of {who}: {} fell silent", sub.publisher_label(p)),
    }
}

fn main() {
    exit_on_error("fkd-executor", run(Args::parse()));
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    let (cfg, prefix) = args.sys.load()?;
    let ex_cfg: ExecutorConfig = cfg.section("executor")?;
    ex_cfg.validate()?;
    let cal: Calibration = cfg.section("calibration")?;
    cal.validate()?;

    let stop = shutdown_flag()?;

    let node = ipc::node("fkd-executor", &prefix)?;
    let queue_sub: Sub<ControlQueue> = Sub::new(&node, &prefix, &ipc::QUEUE)?;
    let act_pub: Pub<Actuation> = Pub::new(&node, &prefix, &ipc::ACTUATION)?;
    let tel_pub: Pub<VescTelemetry> = Pub::new(&node, &prefix, &ipc::TELEMETRY)?;

    let link = SerialLink::new(&args.port, ex_cfg.baud, ex_cfg.reconnect_min_s, ex_cfg.reconnect_max_s);
    let mut exec = Executor::new(ExecutorCore::new(ex_cfg, cal), link);
    let clock = MonotonicClock;
    let period = ex_cfg.period_ns();
    let start = clock.now_ns();
    let mut deadlines = Deadlines::new(start + period, period);
    log(&format!(
        "driving {} at {} Hz from {}; watchdog {} ms",
        args.port,
        ex_cfg.rate_hz,
        queue_sub.service(),
        ex_cfg.max_staleness_s * 1e3
    ));

    let mut queue = ControlQueue::default();
    let mut have_queue = false;
    let mut rejected = 0u64;
    let mut ipc_errors = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let deadline = deadlines.current();
        clock.sleep_until(deadline);
        if stop.load(Ordering::Relaxed) {
            break;
        }
        if clock.now_ns() < deadline {
            continue; // woken early by a signal that was not a stop request
        }
        // The newest queue of the followed producer replaces the previous one whole; a malformed one is
        // dropped; another producer's is ignored while the followed one lives (fkd_common::producer).
        loop {
            match queue_sub.recv_from() {
                Ok(Some((q, from))) => {
                    if !(q.dt_ns > 0 && (q.len as usize) <= MAX_STEPS) {
                        rejected += 1;
                        if rejected.is_power_of_two() {
                            log(&format!(
                                "dropped malformed control queue seq {} (dt_ns {}, len {}; expected dt_ns > 0, len <= {MAX_STEPS}); {rejected} so far",
                                q.seq, q.dt_ns, q.len
                            ));
                        }
                        continue;
                    }
                    match exec.core_mut().admit(&q, from, clock.now_ns()) {
                        Admission::Follow => {}
                        Admission::TakeOver { previous, preempted } => {
                            log(&take_over_line(&queue_sub, from, q.source, previous, preempted));
                        }
                        Admission::Ignore { followed } => {
                            let n = exec.core().gate().ignored();
                            if n.is_power_of_two() {
                                log(&format!(
                                    "IGNORING control queues of {} ({}): following {}; {n} ignored so far",
                                    queue_sub.publisher_label(from),
                                    queue_source::name(q.source),
                                    queue_sub.publisher_label(followed)
                                ));
                            }
                            continue;
                        }
                    }
                    queue = q;
                    have_queue = true;
                }
                Ok(None) => break,
                Err(e) => {
                    ipc_errors += 1;
                    if ipc_errors.is_power_of_two() {
                        log(&e.to_string());
                    }
                    break;
                }
            }
        }
        let now = clock.now_ns();
        let (mut act, telemetry) = exec.tick(have_queue.then_some(&queue), deadline, now, &mut |m| log(m));
        act.t_ns = clock.now_ns();
        let sent = std::iter::once(act_pub.send(&act).err()).chain(telemetry.iter().map(|t| tel_pub.send(t).err()));
        for e in sent.flatten() {
            ipc_errors += 1;
            if ipc_errors.is_power_of_two() {
                log(&e.to_string());
            }
        }
        deadlines.advance(clock.now_ns());
    }

    let act = exec.brake_now(clock.now_ns(), 3, &mut |m| log(m));
    let _ = act_pub.send(&act);
    let s = exec.stats();
    log(&format!(
        "stopped: braked and centred the servo; {} periods ({} braking, {} skipped), {} serial errors, {} telemetry replies, ran {:.1} s",
        s.periods,
        s.brake_periods,
        deadlines.skipped(),
        s.serial_errors,
        s.telemetry,
        ns_to_s(clock.now_ns() - start)
    ));
    Ok(())
}
