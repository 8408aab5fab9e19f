//! `fkd-rogue`: a second, misbehaving publisher on a running system's `queue`, `plan` or `sensor` service,
//! for fault injection (`scripts/chaos`). It publishes the real message types of `fkd-common` with bad
//! contents for `--duration` seconds at `--rate-hz`, then exits and prints one JSON line of what it sent.
//!
//! Modes (queue and plan):
//! - `nan`: every control `(NaN, NaN)`, stamped now;
//! - `wild`: `v = 20 m/s`, `|omega| = 20 rad/s` (sign seeded), stamped now;
//! - `stale`: a copy of the newest real message, its times 2 s in the past;
//! - `future`: a copy of the newest real message, its times 5 s in the future;
//! - `reorder`: the real messages of the second before the fault, replayed newest first.
//!
//! On `sensor`, `stale` and `future` send copies of the newest real sample with both times moved as above.
//!
//! Mode `jump` (sensor only): one sample, the newest real one with its pose moved by `--jump-m` in a seeded
//! direction, the next sequence number and a measurement time 1 ms after the real one.

use std::collections::VecDeque;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use fkd_common::cli::{exit_on_error, SystemArgs};
use fkd_common::clock::{s_to_ns, Clock, MonotonicClock, NS_PER_S};
use fkd_common::ipc::{self, Pub, Sub, TopicType};
use fkd_common::{Control, ControlPlan, ControlQueue, SensorSample, MAX_STEPS};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Topic {
    Queue,
    Plan,
    Sensor,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Mode {
    Nan,
    Wild,
    Stale,
    Future,
    Reorder,
    Jump,
}

#[derive(Parser, Debug)]
#[command(
    name = "fkd-rogue",
    version,
    about = "Fault injection: a second publisher on queue, plan or sensor sending bad messages (scripts/chaos)",
    long_about = "Fault injection (scripts/chaos): a second publisher on a running system's queue, plan or sensor \
service. queue/plan modes: nan (non-finite controls), wild (v 20 m/s, |omega| 20 rad/s), stale (the newest real \
message 2 s in the past), future (5 s in the future), reorder (the last second of real messages replayed newest \
first), each for --duration s at --rate-hz. sensor modes: jump (one sample with the pose moved by --jump-m), \
stale and future (copies of the newest real sample, its times moved as for queues). \
Prints one JSON line: topic, mode, sent, the time span. Exit 0 when it sent at least one message."
)]
struct Args {
    /// The service to publish on.
    #[arg(long, value_enum)]
    topic: Topic,
    /// What to send.
    #[arg(long, value_enum)]
    mode: Mode,
    /// How long to publish [s] (queue, plan).
    #[arg(long, default_value_t = 1.0, value_name = "SECONDS")]
    duration: f64,
    /// Messages per second (queue, plan).
    #[arg(long, default_value_t = 50.0, value_name = "HZ")]
    rate_hz: f64,
    /// Size of the pose jump [m] (sensor jump).
    #[arg(long, default_value_t = 1.0, value_name = "METRES")]
    jump_m: f64,
    /// Seed of the random choices (signs, the jump's direction).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[command(flatten)]
    sys: SystemArgs,
}

/// How far a stale (2 s into the past) or future-dated (5 s ahead) copy is moved from now [ns].
fn time_shift_ns(mode: Mode) -> i64 {
    if mode == Mode::Stale {
        -2 * NS_PER_S as i64
    } else {
        5 * NS_PER_S as i64
    }
}

fn main() {
    exit_on_error("fkd-rogue", run(Args::parse()));
}

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// The real messages of the last second, as a subscriber sees them (for stale, future, reorder).
struct Recent<T: TopicType> {
    sub: Sub<T>,
    seen: VecDeque<(u64, T)>,
    /// A message's publish time.
    t_pub: fn(&T) -> u64,
}

/// A message published further than this from now is not a real one: it is one of ours (stale: 2 s old,
/// future: 5 s ahead), which the subscriber receives too. Copying it would shift the times again.
const OWN_MARGIN_NS: u64 = NS_PER_S / 2;

impl<T: TopicType> Recent<T> {
    fn new(node: &ipc::Node, prefix: &str, topic: &ipc::Topic, t_pub: fn(&T) -> u64) -> Res<Self> {
        Ok(Self { sub: Sub::observer(node, prefix, topic)?, seen: VecDeque::new(), t_pub })
    }
    fn take(&mut self, now: u64) -> Res<()> {
        while let Some(m) = self.sub.recv()? {
            if (self.t_pub)(&m).abs_diff(now) <= OWN_MARGIN_NS {
                self.seen.push_back((now, m));
            }
        }
        while self.seen.front().is_some_and(|(t, _)| now.saturating_sub(*t) > NS_PER_S) {
            self.seen.pop_front();
        }
        Ok(())
    }
    /// Collects for up to `wait` until at least one real message is there.
    fn fill(&mut self, clock: &MonotonicClock, wait: Duration) -> Res<()> {
        let end = clock.now_ns() + wait.as_nanos() as u64;
        loop {
            self.take(clock.now_ns())?;
            if !self.seen.is_empty() || clock.now_ns() >= end {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    fn newest(&self, service: &str) -> Res<T> {
        self.seen.back().map(|(_, m)| *m).ok_or_else(|| format!("no real message on {service} to copy").into())
    }
}

fn shift(t: u64, by_ns: i64) -> u64 {
    if by_ns >= 0 {
        t.saturating_add(by_ns as u64)
    } else {
        t.saturating_sub(by_ns.unsigned_abs())
    }
}

fn bad_controls(mode: Mode, rng: &mut StdRng) -> [Control; MAX_STEPS] {
    let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let c = match mode {
        Mode::Nan => Control { v: f64::NAN, omega: f64::NAN },
        _ => Control { v: 20.0, omega: 20.0 * sign },
    };
    [c; MAX_STEPS]
}

fn run(args: Args) -> Res<()> {
    if !(args.duration.is_finite() && args.duration > 0.0 && args.duration <= 60.0) {
        return Err(format!("--duration {}: expected 0 < seconds <= 60", args.duration).into());
    }
    if !(args.rate_hz.is_finite() && args.rate_hz > 0.0 && args.rate_hz <= 1000.0) {
        return Err(format!("--rate-hz {}: expected 0 < Hz <= 1000", args.rate_hz).into());
    }
    match (args.topic, args.mode) {
        (Topic::Sensor, Mode::Jump | Mode::Stale | Mode::Future) => {}
        (Topic::Sensor, m) => {
            return Err(format!("--topic sensor takes --mode jump, stale or future, not {m:?}").into())
        }
        (t, Mode::Jump) => return Err(format!("--mode jump is for --topic sensor, not {t:?}").into()),
        _ => {}
    }
    let (_cfg, prefix) = args.sys.load()?;
    let node = ipc::node("fkd-rogue", &prefix)?;
    let clock = MonotonicClock;
    let mut rng = StdRng::seed_from_u64(args.seed);
    let t0 = clock.now_ns();
    let sent = match args.topic {
        Topic::Sensor if args.mode == Mode::Jump => jump(&node, &prefix, &clock, &mut rng, args.jump_m)?,
        Topic::Sensor => {
            let mut recent = Recent::<SensorSample>::new(&node, &prefix, &ipc::SENSOR, |s| s.t_pub_ns)?;
            let publ: Pub<SensorSample> = Pub::new(&node, &prefix, &ipc::SENSOR)?;
            let service = publ.service().to_string();
            flood(&args, &clock, &mut recent, |recent, _i, now, _rng| {
                let by = time_shift_ns(args.mode);
                let mut s = recent.newest(&service)?;
                let age = now.saturating_sub(s.t_pub_ns) as i64;
                s.t_pub_ns = shift(s.t_pub_ns, by + age);
                s.t_meas_ns = shift(s.t_meas_ns, by + age);
                publ.send(&s)?;
                Ok(())
            })?
        }
        Topic::Queue => {
            let mut recent = Recent::<ControlQueue>::new(&node, &prefix, &ipc::QUEUE, |q| q.t_pub_ns)?;
            let publ: Pub<ControlQueue> = Pub::new(&node, &prefix, &ipc::QUEUE)?;
            let service = publ.service().to_string();
            flood(&args, &clock, &mut recent, |recent, i, now, rng| {
                let q = match args.mode {
                    Mode::Nan | Mode::Wild => ControlQueue {
                        seq: 1_000_000 + i,
                        t_pub_ns: now,
                        t_start_ns: now,
                        dt_ns: 50_000_000,
                        len: MAX_STEPS as u32,
                        controls: bad_controls(args.mode, rng),
                        ..Default::default()
                    },
                    Mode::Stale | Mode::Future => {
                        let by = time_shift_ns(args.mode);
                        let mut q = recent.newest(&service)?;
                        let age = now.saturating_sub(q.t_pub_ns) as i64;
                        q.t_pub_ns = shift(q.t_pub_ns, by + age);
                        q.t_start_ns = shift(q.t_start_ns, by + age);
                        q
                    }
                    _ => reorder_pick(recent, i, &service)?,
                };
                publ.send(&q)?;
                Ok(())
            })?
        }
        Topic::Plan => {
            let mut recent = Recent::<ControlPlan>::new(&node, &prefix, &ipc::PLAN, |p| p.t_pub_ns)?;
            let publ: Pub<ControlPlan> = Pub::new(&node, &prefix, &ipc::PLAN)?;
            let service = publ.service().to_string();
            flood(&args, &clock, &mut recent, |recent, i, now, rng| {
                let p = match args.mode {
                    Mode::Nan | Mode::Wild => ControlPlan {
                        seq: 1_000_000 + i,
                        t_pub_ns: now,
                        src_t_ns: now,
                        t_origin_ns: now,
                        dt_ns: 50_000_000,
                        len: 20,
                        controls: bad_controls(args.mode, rng),
                        ..Default::default()
                    },
                    Mode::Stale | Mode::Future => {
                        let by = time_shift_ns(args.mode);
                        let mut p = recent.newest(&service)?;
                        let age = now.saturating_sub(p.t_pub_ns) as i64;
                        p.t_pub_ns = shift(p.t_pub_ns, by + age);
                        p.t_origin_ns = shift(p.t_origin_ns, by + age);
                        p.src_t_ns = shift(p.src_t_ns, by + age);
                        p
                    }
                    _ => reorder_pick(recent, i, &service)?,
                };
                publ.send(&p)?;
                Ok(())
            })?
        }
    };
    let t1 = clock.now_ns();
    println!(
        "{{\"topic\":\"{:?}\",\"mode\":\"{:?}\",\"sent\":{sent},\"t_start\":{:.6},\"t_end\":{:.6}}}",
        args.topic,
        args.mode,
        t0 as f64 * 1e-9,
        t1 as f64 * 1e-9
    );
    if sent == 0 {
        return Err("sent nothing".into());
    }
    Ok(())
}

/// The `i`-th message of a replay of the last second newest first (again from the newest when it runs out).
fn reorder_pick<T: TopicType>(recent: &Recent<T>, i: u64, service: &str) -> Res<T> {
    if recent.seen.is_empty() {
        return Err(format!("no real message on {service} to replay").into());
    }
    let n = recent.seen.len() as u64;
    Ok(recent.seen[(n - 1 - i % n) as usize].1)
}

/// Publishes `make(i)` at the rate for the duration; returns how many were sent.
fn flood<T: TopicType>(
    args: &Args,
    clock: &MonotonicClock,
    recent: &mut Recent<T>,
    mut make: impl FnMut(&Recent<T>, u64, u64, &mut StdRng) -> Res<()>,
) -> Res<u64> {
    let mut rng = StdRng::seed_from_u64(args.seed);
    let copies = matches!(args.mode, Mode::Stale | Mode::Future | Mode::Reorder);
    if copies {
        // The real messages to copy: what the subscriber has (history), else wait for up to a second.
        recent.fill(clock, Duration::from_secs(1))?;
        if args.mode == Mode::Reorder {
            // A full second of real messages to replay.
            let end = clock.now_ns() + NS_PER_S;
            while clock.now_ns() < end {
                recent.take(clock.now_ns())?;
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
    let period = s_to_ns(1.0 / args.rate_hz).max(1);
    let start = clock.now_ns();
    let end = start + s_to_ns(args.duration);
    let mut i = 0u64;
    let mut next = start;
    while clock.now_ns() < end {
        if copies && args.mode != Mode::Reorder {
            recent.take(clock.now_ns())?;
        }
        make(recent, i, clock.now_ns(), &mut rng)?;
        i += 1;
        next += period;
        clock.sleep_until(next);
    }
    Ok(i)
}

fn jump(node: &ipc::Node, prefix: &str, clock: &MonotonicClock, rng: &mut StdRng, d: f64) -> Res<u64> {
    if !(d.is_finite() && d > 0.0 && d <= 100.0) {
        return Err(format!("--jump-m {d}: expected 0 < metres <= 100").into());
    }
    let sub: Sub<SensorSample> = Sub::new(node, prefix, &ipc::SENSOR)?;
    let publ: Pub<SensorSample> = Pub::new(node, prefix, &ipc::SENSOR)?;
    let end = clock.now_ns() + NS_PER_S;
    let mut real = None;
    // The newest real sample: wait for one to arrive after we subscribed.
    while clock.now_ns() < end {
        if let Some(s) = sub.latest()? {
            real = Some(s);
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let real = real.ok_or_else(|| format!("no sample on {} within 1 s", sub.service()))?;
    let a = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
    let mut s = real;
    s.seq = real.seq + 1;
    s.t_meas_ns = real.t_meas_ns + 1_000_000;
    s.t_pub_ns = clock.now_ns();
    s.state.x += d * a.cos();
    s.state.y += d * a.sin();
    publ.send(&s)?;
    Ok(1)
}
