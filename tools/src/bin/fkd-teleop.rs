//! `fkd-teleop`: drives the car through the executor's control path: a smooth random policy (data
//! collection in simulation) or a gamepad with a deadman button (a real car).

use std::io::Read;
use std::os::unix::fs::OpenOptionsExt;
use std::sync::atomic::Ordering;

use clap::Parser;
use fkd_common::cli::{exit_on_error, shutdown_flag, SystemArgs};
use fkd_common::clock::{s_to_ns, Clock, Deadlines, MonotonicClock};
use fkd_common::config::Calibration;
use fkd_common::estimate_flags::VALID;
use fkd_common::ipc::{self, Pub, Sub};
use fkd_common::{ControlQueue, StateEstimate};
use fkd_tools::teleop::{
    constant_queue, gamepad_control, JsEvents, PadState, RandomPolicy, TeleopConfig, JS_EVENT_SIZE,
};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-teleop",
    version,
    about = "Teleoperation: a smooth random driving policy (--random, simulation) or a gamepad (--gamepad)",
    long_about = "Publishes control queues on <prefix>/queue at [teleop].rate_hz, like the updater, so the executor \
drives the car. --random: a smooth random policy over speeds 0..[teleop.random].v_max_mps and the whole steering \
range, accelerating and braking, steering back before it leaves the arena; it needs fresh state estimates \
(<prefix>/state) and stops publishing when they go stale (the executor then brakes). --gamepad: the Linux \
joystick device [teleop.gamepad].device; hold the deadman button to drive, release it to stop."
)]
struct Args {
    /// Drive with the smooth random policy.
    #[arg(long, conflicts_with = "gamepad", required_unless_present = "gamepad")]
    random: bool,
    /// Drive with a gamepad (Linux joystick API).
    #[arg(long)]
    gamepad: bool,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Random policy seed (overrides [teleop.random].seed).
    #[arg(long)]
    seed: Option<u64>,
    #[command(flatten)]
    sys: SystemArgs,
}

fn main() {
    exit_on_error("fkd-teleop", run(Args::parse()));
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    let (mut cfg, prefix) = args.sys.load()?;
    if let Some(s) = args.seed {
        cfg.set("teleop.random.seed", toml::Value::Integer(s as i64), "--seed")?;
    }
    let t: TeleopConfig = cfg.section("teleop")?;
    let cal: Calibration = cfg.section("calibration")?;
    t.validate()?;
    cal.validate()?;

    let stop = shutdown_flag()?;
    let node = ipc::node("fkd-teleop", &prefix)?;
    let queue_pub: Pub<ControlQueue> = Pub::new(&node, &prefix, &ipc::QUEUE)?;
    let state_sub: Sub<StateEstimate> = Sub::new(&node, &prefix, &ipc::STATE)?;

    let clock = MonotonicClock;
    let tau = s_to_ns(1.0 / t.rate_hz);
    let slots = ((t.horizon_s * t.rate_hz).round() as usize).max(1);
    let start = clock.now_ns();
    let end = args.duration.map(|d| start + s_to_ns(d));
    let mut deadlines = Deadlines::new(start, tau);
    let max_age = s_to_ns(t.max_state_age_s);

    let mut random = if args.random { Some(RandomPolicy::new(t.random, &cal)) } else { None };
    let pad_cfg = t.gamepad.clone();
    let mut pad = PadState::default();
    let mut js_events = JsEvents::default();
    let mut device: Option<std::fs::File> = None;
    let mut next_open = 0u64;

    eprintln!(
        "fkd-teleop: {} -> {} at {} Hz",
        if args.random { "random policy".to_string() } else { format!("gamepad {}", pad_cfg.device) },
        queue_pub.service(),
        t.rate_hz
    );
    let mut latest: Option<StateEstimate> = None;
    let (mut published, mut withheld) = (0u64, 0u64);
    let mut was_fresh = true;
    while !stop.load(Ordering::Relaxed) {
        let now = clock.now_ns();
        if end.is_some_and(|e| now >= e) {
            break;
        }
        while let Some(e) = state_sub.recv()? {
            latest = Some(e);
        }
        let control = if let Some(policy) = random.as_mut() {
            // Only with a fresh, valid state: otherwise publish nothing and let the watchdog brake.
            let fresh = latest.filter(|e| e.flags & VALID != 0 && now.saturating_sub(e.t_ns) <= max_age);
            if fresh.is_some() != was_fresh {
                eprintln!(
                    "fkd-teleop: {}",
                    if fresh.is_some() {
                        "state is fresh again: driving"
                    } else {
                        "no fresh state: not publishing (the executor brakes)"
                    }
                );
                was_fresh = fresh.is_some();
            }
            fresh.map(|e| policy.step(&e.state, 1.0 / t.rate_hz))
        } else {
            if device.is_none() && now >= next_open {
                match std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK).open(&pad_cfg.device) {
                    Ok(f) => {
                        eprintln!(
                            "fkd-teleop: gamepad {} open; hold button {} to drive",
                            pad_cfg.device, pad_cfg.deadman_button
                        );
                        pad = PadState::default();
                        js_events = JsEvents::default();
                        device = Some(f);
                    }
                    Err(e) => {
                        eprintln!(
                            "fkd-teleop: cannot open gamepad {}: {e}; not publishing (the executor brakes); retrying",
                            pad_cfg.device
                        );
                        next_open = now + s_to_ns(1.0);
                    }
                }
            }
            let mut lost = false;
            if let Some(f) = device.as_mut() {
                let mut bytes = [0u8; 8 * JS_EVENT_SIZE];
                loop {
                    match f.read(&mut bytes) {
                        // An event this reader cannot use (another type, a button beyond 32) changes nothing.
                        Ok(n) if n > 0 => js_events.feed(&bytes[..n], |ev| {
                            let _ = pad.apply(ev);
                        }),
                        Ok(_) => break,
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                        Err(e) => {
                            eprintln!(
                                "fkd-teleop: gamepad {} lost: {e}; not publishing (the executor brakes)",
                                pad_cfg.device
                            );
                            lost = true;
                            break;
                        }
                    }
                }
            }
            if lost {
                device = None;
            }
            device.as_ref().map(|_| gamepad_control(&pad, &pad_cfg, &cal))
        };
        match control {
            Some(c) => {
                queue_pub.send(&constant_queue(published, now, tau, slots, c))?;
                published += 1;
            }
            None => withheld += 1,
        }
        clock.sleep_until(deadlines.advance(clock.now_ns()));
    }
    eprintln!(
        "fkd-teleop: stopped: {published} queues published, {withheld} periods withheld{}",
        random.map(|p| format!(", {} returns into the arena", p.returns())).unwrap_or_default()
    );
    Ok(())
}
