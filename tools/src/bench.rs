//! `fkd-bench`: the real-time figures of the system, measured in one run on this machine (issue 11).
//!
//! 1. **Hops** between two processes (this binary re-spawns itself as a hidden child, the receiver): the
//!    iceoryx2 shared-memory hop, event-driven (the child sleeps in [`Sub::wait`]), for the real message types
//!    `StateEstimate` and `ControlPlan`, against UDP loopback and a Unix-domain datagram socket carrying the
//!    same bytes, the receiver blocked in `recv`. Samples are spaced [`HOP_SPACING_NS`] apart, so every
//!    delivery is a cold wake-up of a sleeping process; the latency is the receiver's `CLOCK_MONOTONIC` when
//!    it has the sample minus the `t_pub_ns` the sender stamped just before sending.
//! 2. **Cycles** on one core (the process pinned with `sched_setaffinity`): the path-following cycle and the
//!    connector's replan with the shipped FKD (ort, one intra-op thread) and the bicycle baseline, and one
//!    batch-41 rollout of 1 s, all from [`fkd_optimizer::replay`] (the criterion bench's code).
//! 3. **Idle CPU**: the real `fkd-estimator` and `fkd-updater` with a 200 Hz sensor stream and no plans; their
//!    CPU time (the kernel's per-thread `schedstat` run time, ns; `/proc/<pid>/stat` utime + stime as a
//!    cross-check) over the window, in percent of one core, summed.
//! 4. **Pipeline**: the real estimator, optimizer (bicycle model) and updater; this process is the sensor
//!    source and subscribes to the queue like the executor. Per queue, by provenance (queue → plan → estimate
//!    → sensor sample): arrival of the queue here − the sample's `t_pub_ns` − the plan's `solve_ns`.
//!
//! Every figure is measured; one that cannot be is `null` in the JSON, with the reason on stderr. Each part
//! uses its own service prefix (`fkdbench_<pid>_<n>`), so a running system is never disturbed.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path as FsPath, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fkd_common::clock::{Clock, MonotonicClock};
use fkd_common::geometry::{wrap_angle, Path};
use fkd_common::ipc::{self, Pub, Sub, TopicType};
use fkd_common::{Control, ControlPlan, ControlQueue, SensorSample, State, StateEstimate, MAX_STEPS};
use fkd_learn::onnx_model::OnnxFkd;
use fkd_optimizer::controller::{load_path, resolve_file};
use fkd_optimizer::replay::{self, Replay};
use fkd_optimizer::OptimizerConfig;
use serde_json::{Map, Value};

/// Spacing of the hop samples: long enough that the receiver is asleep when each one is sent.
pub const HOP_SPACING_NS: u64 = 1_000_000;
/// Untimed samples before the timed ones (connections, page faults).
const HOP_WARMUP: u64 = 50;
const SENSOR_PERIOD_NS: u64 = 5_000_000;
const SENTINEL: u64 = u64::MAX;

/// What to measure and how long.
#[derive(Debug, Clone)]
pub struct Options {
    /// A short run (for tests): fewer samples, shorter windows.
    pub quick: bool,
    /// The CPU the cycle timings are pinned to (default: the last CPU this process may run on).
    pub cpu: Option<usize>,
    /// The FKD model (default `models/fkd.onnx`).
    pub model: Option<PathBuf>,
    /// Where `fkd-estimator`, `fkd-optimizer`, `fkd-updater` are (default `$FKD_BIN_DIR`, else this binary's
    /// folder).
    pub bin_dir: Option<PathBuf>,
    /// The optimizer's settings of the cycle timings (`OptimizerConfig::defaults()`, or a user's overrides:
    /// `fkd-bench --config`).
    pub optimizer: OptimizerConfig,
}

/// All keys the JSON object always carries (numbers or null), in output order, except `machine`.
pub const KEYS: &[&str] = &[
    "shm_hop_p50_us",
    "shm_hop_p99_us",
    "shm_plan_hop_p50_us",
    "shm_plan_hop_p99_us",
    "udp_hop_p50_us",
    "udp_hop_p99_us",
    "udp_plan_hop_p99_us",
    "uds_hop_p50_us",
    "uds_hop_p99_us",
    "uds_plan_hop_p99_us",
    "follow_p50_ms",
    "follow_p99_ms",
    "follow_mean_iterations",
    "bicycle_follow_p50_ms",
    "bicycle_follow_p99_ms",
    "connect_p50_ms",
    "connect_p99_ms",
    "connect_cold_p50_ms",
    "connect_mean_iterations",
    "connect_full_search_p50_ms",
    "connect_full_search_p99_ms",
    "rollout41_p50_ms",
    "jacobian41_p50_ms",
    "follow_p99_rollouts",
    "connect_p99_rollouts",
    "idle_cpu_percent",
    "idle_cpu_percent_stat",
    "pipeline_overhead_p50_ms",
    "pipeline_overhead_p99_ms",
    "sensor_to_state_p99_ms",
    "state_to_plan_p99_ms",
    "plan_to_queue_p99_ms",
];

type Res<T> = Result<T, String>;
/// Sends one sample over the transport under test.
type SendFn<T> = Box<dyn Fn(&T) -> Res<()>>;

fn unique_prefix(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!("fkdbench_{tag}_{}_{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

fn sleep_until(t: u64) {
    MonotonicClock.sleep_until(t)
}

/// p50 / p99 of unsorted samples, scaled.
fn p50_p99(mut v: Vec<f64>, scale: f64) -> (f64, f64) {
    v.sort_unstable_by(f64::total_cmp);
    (replay::percentile(&v, 0.5) * scale, replay::percentile(&v, 0.99) * scale)
}

// ------------------------------------------------------------------------------------------------------------
// hops

/// A message type carried in the hop measurement: stamped with `seq` and `t_pub_ns`.
trait Stamped: TopicType {
    const NAME: &'static str;
    const TOPIC: ipc::Topic;
    fn make(seq: u64, t_pub_ns: u64) -> Self;
    fn seq(&self) -> u64;
    fn t_pub(&self) -> u64;
}

impl Stamped for StateEstimate {
    const NAME: &'static str = "state";
    const TOPIC: ipc::Topic = ipc::STATE;
    fn make(seq: u64, t_pub_ns: u64) -> Self {
        let state = State { x: 1.0, y: 2.0, theta: 0.5, vx: 2.0, vy: 0.0, omega: 0.3 };
        StateEstimate { seq, t_ns: t_pub_ns, t_pub_ns, src_seq: seq, src_t_ns: t_pub_ns, state, flags: 1, _pad: 0 }
    }
    fn seq(&self) -> u64 {
        self.seq
    }
    fn t_pub(&self) -> u64 {
        self.t_pub_ns
    }
}

impl Stamped for ControlPlan {
    const NAME: &'static str = "plan";
    const TOPIC: ipc::Topic = ipc::PLAN;
    fn make(seq: u64, t_pub_ns: u64) -> Self {
        let mut p = ControlPlan { seq, t_pub_ns, len: MAX_STEPS as u32, dt_ns: 50_000_000, ..Default::default() };
        for (i, (c, s)) in p.controls.iter_mut().zip(p.predicted.iter_mut()).enumerate() {
            *c = Control { v: 2.0, omega: 0.01 * i as f64 };
            *s = State { x: 0.1 * i as f64, vx: 2.0, ..Default::default() };
        }
        p
    }
    fn seq(&self) -> u64 {
        self.seq
    }
    fn t_pub(&self) -> u64 {
        self.t_pub_ns
    }
}

fn bytes_of<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: T is a #[repr(C)] message of plain numbers with explicit padding fields; reading its bytes is
    // what the shared-memory hop transports too.
    unsafe { std::slice::from_raw_parts(v as *const T as *const u8, std::mem::size_of::<T>()) }
}

fn from_bytes<T: Copy>(b: &[u8]) -> Option<T> {
    // SAFETY: every bit pattern is a valid message (u64, u32, f64 fields only); the length is checked.
    (b.len() == std::mem::size_of::<T>()).then(|| unsafe { std::ptr::read_unaligned(b.as_ptr() as *const T) })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Transport {
    Shm,
    Udp,
    Uds,
}

impl Transport {
    fn name(self) -> &'static str {
        match self {
            Transport::Shm => "shm",
            Transport::Udp => "udp",
            Transport::Uds => "uds",
        }
    }
    fn parse(s: &str) -> Res<Self> {
        match s {
            "shm" => Ok(Transport::Shm),
            "udp" => Ok(Transport::Udp),
            "uds" => Ok(Transport::Uds),
            _ => Err(format!("unknown transport {s:?}")),
        }
    }
}

/// The hidden child mode: `--child TRANSPORT,MSG,TARGET`. Prints `ready ADDR`, receives until the sentinel
/// (or 5 s of silence), then prints `hops N` and the N latencies [ns] on one line.
pub fn child(spec: &str) -> Res<()> {
    let parts: Vec<&str> = spec.split(',').collect();
    let [transport, msg, target] = parts[..] else {
        return Err(format!("--child {spec:?}: expected TRANSPORT,MSG,TARGET"));
    };
    let t = Transport::parse(transport)?;
    let hops = match msg {
        "state" => child_recv::<StateEstimate>(t, target)?,
        "plan" => child_recv::<ControlPlan>(t, target)?,
        _ => return Err(format!("--child: unknown message {msg:?}")),
    };
    let mut out = std::io::stdout().lock();
    write!(out, "hops {}", hops.len()).map_err(|e| e.to_string())?;
    for h in &hops {
        write!(out, " {h}").map_err(|e| e.to_string())?;
    }
    writeln!(out).map_err(|e| e.to_string())?;
    Ok(())
}

fn ready(addr: &str) -> Res<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "ready {addr}").and_then(|_| out.flush()).map_err(|e| e.to_string())
}

/// Receives datagrams with `recv` until it fails (the silence timeout) or `take` says stop.
fn datagrams<T: Stamped>(
    mut recv: impl FnMut(&mut [u8]) -> std::io::Result<usize>,
    take: &mut impl FnMut(&T, u64) -> bool,
) {
    let mut buf = vec![0u8; std::mem::size_of::<T>() + 64];
    while let Ok(n) = recv(&mut buf) {
        let now = MonotonicClock::now();
        match from_bytes::<T>(&buf[..n]) {
            Some(v) if !take(&v, now) => break,
            _ => {}
        }
    }
}

fn child_recv<T: Stamped>(t: Transport, target: &str) -> Res<Vec<u64>> {
    let mut hops = Vec::with_capacity(20_000);
    let mut take = |v: &T, now: u64| -> bool {
        if v.seq() == SENTINEL {
            return false;
        }
        if v.seq() >= HOP_WARMUP {
            hops.push(now.saturating_sub(v.t_pub()));
        }
        true
    };
    let silence = Duration::from_secs(5);
    match t {
        Transport::Shm => {
            let node = ipc::node("fkd-bench-child", target).map_err(|e| e.to_string())?;
            let sub: Sub<T> = Sub::new(&node, target, &T::TOPIC).map_err(|e| e.to_string())?;
            ready(target)?;
            let mut last = Instant::now();
            'outer: loop {
                sub.wait(Duration::from_millis(500)).map_err(|e| e.to_string())?;
                while let Some(v) = sub.recv().map_err(|e| e.to_string())? {
                    let now = MonotonicClock::now();
                    last = Instant::now();
                    if !take(&v, now) {
                        break 'outer;
                    }
                }
                if last.elapsed() > silence {
                    break;
                }
            }
        }
        Transport::Udp => {
            let s = std::net::UdpSocket::bind("127.0.0.1:0").map_err(|e| format!("udp bind: {e}"))?;
            s.set_read_timeout(Some(silence)).map_err(|e| e.to_string())?;
            ready(&s.local_addr().map_err(|e| e.to_string())?.to_string())?;
            datagrams::<T>(|b| s.recv(b), &mut take);
        }
        Transport::Uds => {
            let _ = std::fs::remove_file(target);
            let s = std::os::unix::net::UnixDatagram::bind(target).map_err(|e| format!("uds bind {target}: {e}"))?;
            s.set_read_timeout(Some(silence)).map_err(|e| e.to_string())?;
            ready(target)?;
            datagrams::<T>(|b| s.recv(b), &mut take);
            let _ = std::fs::remove_file(target);
        }
    }
    Ok(hops)
}

/// One hop measurement: `n` samples of `T` over `t` to a child process; the latencies [µs].
fn hop<T: Stamped>(t: Transport, n: u64) -> Res<Vec<f64>> {
    let target = match t {
        Transport::Shm => unique_prefix("hop"),
        Transport::Udp => "-".to_string(),
        Transport::Uds => std::env::temp_dir().join(format!("{}.sock", unique_prefix("uds"))).display().to_string(),
    };
    let exe = std::env::current_exe().map_err(|e| format!("current_exe: {e}"))?;
    let mut child = ChildGuard(
        Command::new(exe)
            .args(["--child", &format!("{},{},{target}", t.name(), T::NAME)])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| format!("cannot start the receiver: {e}"))?,
    );
    let mut lines = BufReader::new(child.0.stdout.take().expect("piped stdout")).lines();
    let first = lines.next().ok_or("the receiver exited before it was ready")?.map_err(|e| e.to_string())?;
    let addr = first.strip_prefix("ready ").ok_or_else(|| format!("the receiver said {first:?}"))?.to_string();

    let send: SendFn<T> = match t {
        Transport::Shm => {
            let node = ipc::node("fkd-bench", &addr).map_err(|e| e.to_string())?;
            let p: Pub<T> = Pub::new(&node, &addr, &T::TOPIC).map_err(|e| e.to_string())?;
            Box::new(move |v| {
                let _ = &node;
                p.send(v).map_err(|e| e.to_string())
            })
        }
        Transport::Udp => {
            let s = std::net::UdpSocket::bind("127.0.0.1:0").map_err(|e| format!("udp bind: {e}"))?;
            Box::new(move |v| s.send_to(bytes_of(v), &addr).map(|_| ()).map_err(|e| format!("udp send: {e}")))
        }
        Transport::Uds => {
            let s = std::os::unix::net::UnixDatagram::unbound().map_err(|e| e.to_string())?;
            Box::new(move |v| s.send_to(bytes_of(v), &addr).map(|_| ()).map_err(|e| format!("uds send: {e}")))
        }
    };
    let mut next = MonotonicClock::now() + HOP_SPACING_NS;
    for seq in 0..HOP_WARMUP + n {
        sleep_until(next);
        next += HOP_SPACING_NS;
        send(&T::make(seq, MonotonicClock::now()))?;
    }
    for _ in 0..3 {
        sleep_until(next);
        next += HOP_SPACING_NS;
        let _ = send(&T::make(SENTINEL, MonotonicClock::now()));
    }
    let line = lines.next().ok_or("the receiver printed no result")?.map_err(|e| e.to_string())?;
    let _ = child.0.wait();
    let mut it = line.split_whitespace();
    if it.next() != Some("hops") {
        return Err(format!("the receiver said {line:?}"));
    }
    it.next();
    let v: Vec<f64> = it.filter_map(|x| x.parse::<u64>().ok()).map(|ns| ns as f64 * 1e-3).collect();
    if v.len() < (n / 2) as usize {
        return Err(format!("only {} of {n} samples arrived", v.len()));
    }
    Ok(v)
}

/// Kills the child when dropped (a failed measurement never leaks a process).
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

// ------------------------------------------------------------------------------------------------------------
// the system's processes

/// A system process started by the bench (stderr to a temp file); killed when dropped.
struct SysProc {
    name: String,
    child: Option<Child>,
    log: PathBuf,
}

impl SysProc {
    fn start(bin_dir: &FsPath, name: &str, args: &[&str]) -> Res<Self> {
        let exe = bin_dir.join(name);
        if !exe.is_file() {
            return Err(format!(
                "{} is not built (cargo build --release -p {name} --bins, or set FKD_BIN_DIR)",
                exe.display()
            ));
        }
        let log = std::env::temp_dir().join(format!("{}_{name}.log", unique_prefix("log")));
        let err = std::fs::File::create(&log).map_err(|e| format!("{}: {e}", log.display()))?;
        let child = Command::new(&exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .map_err(|e| format!("cannot start {}: {e}", exe.display()))?;
        Ok(Self { name: name.to_string(), child: Some(child), log })
    }

    fn pid(&self) -> i32 {
        self.child.as_ref().map_or(-1, |c| c.id() as i32)
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn alive(&mut self) -> Res<()> {
        match self.child.as_mut().map(|c| c.try_wait()) {
            Some(Ok(None)) => Ok(()),
            _ => Err(format!("{} exited early:\n{}", self.name, self.stderr())),
        }
    }

    /// SIGTERM, then waits up to 5 s for the exit (SIGKILL after that).
    fn stop(&mut self) -> Res<ExitStatus> {
        let Some(mut c) = self.child.take() else { return Err(format!("{} was not running", self.name)) };
        // SAFETY: kill(2) of our own child.
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end {
            if let Ok(Some(st)) = c.try_wait() {
                return Ok(st);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = c.kill();
        let _ = c.wait();
        Err(format!("{} did not exit within 5 s of SIGTERM (killed)", self.name))
    }
}

impl Drop for SysProc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = std::fs::remove_file(&self.log);
    }
}

/// Stops every process with SIGTERM; an error names each that did not exit cleanly.
fn stop_all(procs: &mut [SysProc]) -> Res<()> {
    let mut bad = Vec::new();
    for p in procs.iter_mut().rev() {
        match p.stop() {
            Ok(st) if st.success() => {}
            Ok(st) => bad.push(format!("{} exited with {st}:\n{}", p.name, p.stderr())),
            Err(e) => bad.push(e),
        }
    }
    if bad.is_empty() {
        Ok(())
    } else {
        Err(bad.join("\n"))
    }
}

/// CPU time of a process [ns]: the sum of its threads' run time from `/proc/<pid>/task/*/schedstat`.
fn schedstat_ns(pid: i32) -> Res<u64> {
    let dir = format!("/proc/{pid}/task");
    let mut sum = 0;
    for e in std::fs::read_dir(&dir).map_err(|e| format!("{dir}: {e}"))? {
        let p = e.map_err(|e| e.to_string())?.path().join("schedstat");
        let s = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        sum +=
            s.split_whitespace().next().and_then(|x| x.parse::<u64>().ok()).ok_or(format!("{}: {s:?}", p.display()))?;
    }
    Ok(sum)
}

/// The sensor sample of a car driving `path` at `speed` m/s, `t_s` after the start.
fn sensor_sample(path: &Path, speed: f64, seq: u64, t_s: f64, now: u64) -> SensorSample {
    let s = speed * t_s;
    let (x, y, h, _) = path.at(s);
    let (_, _, h2, _) = path.at(s + 0.05);
    let omega = wrap_angle(h2 - h) / 0.05 * speed;
    SensorSample { seq, t_meas_ns: now, t_pub_ns: now, state: State { x, y, theta: h, vx: speed, vy: 0.0, omega } }
}

/// Publishes a 200 Hz sensor stream from a thread of its own (its own node) until `stop`; records each
/// sample's `t_pub_ns` by `seq` (from 1) in `log`.
fn sensor_thread(
    prefix: String,
    path: Path,
    stop: Arc<AtomicBool>,
    log: Arc<Mutex<Vec<u64>>>,
) -> std::thread::JoinHandle<Res<()>> {
    std::thread::spawn(move || {
        let node = ipc::node("fkd-bench-sensor", &prefix).map_err(|e| e.to_string())?;
        let p: Pub<SensorSample> = Pub::new(&node, &prefix, &ipc::SENSOR).map_err(|e| e.to_string())?;
        let t0 = MonotonicClock::now();
        let mut next = t0;
        let mut seq = 0;
        while !stop.load(Ordering::Relaxed) {
            next += SENSOR_PERIOD_NS;
            sleep_until(next);
            seq += 1;
            let now = MonotonicClock::now();
            let s = sensor_sample(&path, replay::SPEED, seq, (now - t0) as f64 * 1e-9, now);
            p.send(&s).map_err(|e| e.to_string())?;
            log.lock().expect("sensor log").push(now);
        }
        Ok(())
    })
}

fn bin_dir(o: &Options) -> Res<PathBuf> {
    if let Some(d) = &o.bin_dir {
        return Ok(d.clone());
    }
    if let Some(d) = std::env::var_os("FKD_BIN_DIR").filter(|d| !d.is_empty()) {
        return Ok(PathBuf::from(d));
    }
    let exe = std::env::current_exe().map_err(|e| format!("current_exe: {e}"))?;
    exe.parent().map(FsPath::to_path_buf).ok_or("no folder of the binary".into())
}

/// `(schedstat %, stat %)` of one core, the estimator + updater summed, with a 200 Hz sensor stream.
fn idle_cpu(o: &Options, path: &Path) -> Res<(f64, f64)> {
    let dir = bin_dir(o)?;
    let prefix = unique_prefix("idle");
    let mut procs = vec![
        SysProc::start(&dir, "fkd-estimator", &["--ipc-prefix", &prefix])?,
        SysProc::start(&dir, "fkd-updater", &["--ipc-prefix", &prefix])?,
    ];
    let stop = Arc::new(AtomicBool::new(false));
    let log = Arc::new(Mutex::new(Vec::new()));
    let th = sensor_thread(prefix.clone(), path.clone(), stop.clone(), log);
    let r = (|| {
        // Up when the estimator answers the stream and the updater has opened its services.
        let node = ipc::node("fkd-bench", &prefix).map_err(|e| e.to_string())?;
        let states: Sub<StateEstimate> = Sub::new(&node, &prefix, &ipc::STATE).map_err(|e| e.to_string())?;
        let end = Instant::now() + Duration::from_secs(20);
        loop {
            for p in procs.iter_mut() {
                p.alive()?;
            }
            let up =
                states.latest().map_err(|e| e.to_string())?.is_some() && procs[1].stderr().contains("fkd-updater:");
            if up {
                break;
            }
            if Instant::now() > end {
                return Err("the estimator published no state within 20 s of the sensor stream".to_string());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        drop(states);
        std::thread::sleep(Duration::from_millis(500));
        let window = Duration::from_secs_f64(if o.quick { 2.0 } else { 5.0 });
        let pids: Vec<i32> = procs.iter().map(SysProc::pid).collect();
        let read = || -> Res<(u64, u64, u64)> {
            let (mut a, mut b) = (0, 0);
            for &p in &pids {
                a += schedstat_ns(p)?;
                b += crate::taps::cpu_time_ns(p)?;
            }
            Ok((MonotonicClock::now(), a, b))
        };
        let (t0, a0, b0) = read()?;
        std::thread::sleep(window);
        let (t1, a1, b1) = read()?;
        let dt = (t1 - t0) as f64;
        Ok((100.0 * (a1 - a0) as f64 / dt, 100.0 * (b1 - b0) as f64 / dt))
    })();
    stop.store(true, Ordering::Relaxed);
    let sent = th.join().map_err(|_| "the sensor thread panicked".to_string())?;
    let stopped = stop_all(&mut procs);
    let v = r?;
    sent?;
    stopped.map_err(|e| format!("after the idle window: {e}"))?;
    Ok(v)
}

/// The pipeline figures [ms]: (overhead p50, overhead p99, sensor→state p99, state→plan − solve p99,
/// plan→queue p99).
fn pipeline(o: &Options, path: &Path, path_file: &FsPath) -> Res<[f64; 5]> {
    let dir = bin_dir(o)?;
    let prefix = unique_prefix("pipe");
    let path_arg = path_file.display().to_string();
    let speed = replay::SPEED.to_string();
    let mut procs = vec![
        SysProc::start(&dir, "fkd-estimator", &["--ipc-prefix", &prefix])?,
        SysProc::start(
            &dir,
            "fkd-optimizer",
            &["--ipc-prefix", &prefix, "--controller", "optim-bicycle", "--path", &path_arg, "--speed", &speed],
        )?,
        SysProc::start(&dir, "fkd-updater", &["--ipc-prefix", &prefix])?,
    ];
    let stop = Arc::new(AtomicBool::new(false));
    let log = Arc::new(Mutex::new(Vec::new()));
    let node = ipc::node("fkd-bench", &prefix).map_err(|e| e.to_string())?;
    // Observers of state and plan without a listener (so the publishers notify no extra process); the queue is
    // waited on like the executor would.
    let sf = ipc::open::<StateEstimate>(&node, &prefix, &ipc::STATE).map_err(|e| e.to_string())?;
    let pf = ipc::open::<ControlPlan>(&node, &prefix, &ipc::PLAN).map_err(|e| e.to_string())?;
    let states = sf.subscriber_builder().buffer_size(ipc::STATE.deep).create().map_err(|e| format!("{e:?}"))?;
    let plans = pf.subscriber_builder().buffer_size(ipc::PLAN.deep).create().map_err(|e| format!("{e:?}"))?;
    let queues: Sub<ControlQueue> = Sub::new(&node, &prefix, &ipc::QUEUE).map_err(|e| e.to_string())?;
    let th = sensor_thread(prefix.clone(), path.clone(), stop.clone(), log.clone());

    let warm = Duration::from_secs_f64(2.0);
    let window = Duration::from_secs_f64(if o.quick { 3.0 } else { 10.0 });
    let start = Instant::now();
    let mut est: HashMap<u64, StateEstimate> = HashMap::new();
    let mut pl: HashMap<u64, (u64, u64, u64)> = HashMap::new();
    let mut arrivals: Vec<(u64, ControlQueue)> = Vec::new();
    let r = (|| -> Res<()> {
        while start.elapsed() < warm + window {
            for p in procs.iter_mut() {
                p.alive()?;
            }
            queues.wait(Duration::from_millis(100)).map_err(|e| e.to_string())?;
            let now = MonotonicClock::now();
            while let Some(q) = queues.recv().map_err(|e| e.to_string())? {
                if start.elapsed() >= warm {
                    arrivals.push((now, q));
                }
            }
            while let Ok(Some(s)) = states.receive() {
                est.insert(s.payload().seq, *s.payload());
            }
            while let Ok(Some(s)) = plans.receive() {
                let p = s.payload();
                pl.insert(p.seq, (p.src_seq, p.t_pub_ns, p.solve_ns));
            }
        }
        Ok(())
    })();
    stop.store(true, Ordering::Relaxed);
    let sent = th.join().map_err(|_| "the sensor thread panicked".to_string())?;
    let stopped = stop_all(&mut procs);
    r?;
    sent?;
    stopped.map_err(|e| format!("after the pipeline window: {e}"))?;

    let sensors = log.lock().expect("sensor log");
    let (mut over, mut s2e, mut e2p, mut p2q) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut missing = 0;
    for (t_arrive, q) in &arrivals {
        let Some(&(plan_src, plan_pub, solve)) = pl.get(&q.src_seq) else {
            missing += 1;
            continue;
        };
        let Some(e) = est.get(&plan_src) else {
            missing += 1;
            continue;
        };
        let Some(&t_sensor) = (e.src_seq as usize).checked_sub(1).and_then(|i| sensors.get(i)) else {
            missing += 1;
            continue;
        };
        let ns = |a: u64, b: u64| a as f64 - b as f64;
        over.push(ns(*t_arrive, t_sensor) - solve as f64);
        s2e.push(ns(e.t_pub_ns, t_sensor));
        e2p.push(ns(plan_pub, e.t_pub_ns) - solve as f64);
        p2q.push(ns(*t_arrive, plan_pub));
    }
    if over.len() < 10 {
        return Err(format!(
            "only {} queues traced back to a sensor sample ({} arrived, {missing} without provenance)",
            over.len(),
            arrivals.len()
        ));
    }
    if missing > 0 {
        eprintln!("fkd-bench: pipeline: {missing} of {} queues not traced back (observer buffer)", arrivals.len());
    }
    let (o50, o99) = p50_p99(over, 1e-6);
    Ok([o50, o99, p50_p99(s2e, 1e-6).1, p50_p99(e2p, 1e-6).1, p50_p99(p2q, 1e-6).1])
}

// ------------------------------------------------------------------------------------------------------------
// cycles, pinned

/// Pins the calling thread to `cpu`; returns the previous mask (restored by [`unpin`]).
fn pin(cpu: Option<usize>) -> Res<(libc::cpu_set_t, usize)> {
    // SAFETY: cpu_set_t is plain data; sched_{get,set}affinity write/read the set we own.
    unsafe {
        let mut old: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut old) != 0 {
            return Err(format!("sched_getaffinity: {}", std::io::Error::last_os_error()));
        }
        let allowed: Vec<usize> = (0..libc::CPU_SETSIZE as usize).filter(|&c| libc::CPU_ISSET(c, &old)).collect();
        let c = match cpu {
            Some(c) => c,
            None => *allowed.last().ok_or("no CPU allowed")?,
        };
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(c, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(format!("sched_setaffinity to CPU {c}: {}", std::io::Error::last_os_error()));
        }
        Ok((old, c))
    }
}

fn unpin(old: &libc::cpu_set_t) {
    // SAFETY: as in `pin`.
    unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), old) };
}

/// The FKD figures: follow cycle, connector replans (warm), connector cold starts, batch-41 rollout.
struct Fkd {
    follow: replay::Timings,
    connect: replay::Timings,
    cold: replay::Timings,
    /// The same replans with the search before issue 11 (`replay::full_connect_search`): the baseline.
    connect_full: replay::Timings,
    rollout: replay::Timings,
    /// A forward-difference Jacobian's batch of the same size (rows shared with candidate 0 are not run).
    jacobian: replay::Timings,
}

struct Cycles {
    bicycle: replay::Timings,
    fkd: Res<Fkd>,
}

fn cycles(o: &Options, path: &Path) -> Cycles {
    let cfg = o.optimizer.clone();
    let hists = replay::record(path, &cfg);
    let (warm, n) = if o.quick { (10, 40) } else { (20, 2 * hists.len()) };
    let bicycle = replay::follow_times(&mut Replay::new(Box::new(replay::bicycle(&cfg)), path, &cfg, &hists), warm, n);
    let fkd = (|| {
        let model = o.model.clone().unwrap_or_else(|| resolve_file("models/fkd.onnx"));
        let load = || OnnxFkd::load(&model).map_err(|e| format!("FKD {}: {e}", model.display()));
        let m = load()?;
        eprintln!("fkd-bench: FKD {} (ONNX Runtime {})", m.path().display(), m.library().display());
        let follow = replay::follow_times(&mut Replay::new(Box::new(m), path, &cfg, &hists), warm, n);
        let u = replay::record_u_turn(&cfg);
        let runs = if o.quick { 1 } else { 10 };
        let (connect, cold) = replay::connect_times(Box::new(load()?), &cfg, &u, runs);
        let full = replay::full_connect_search(&cfg);
        let (connect_full, _) = replay::connect_times(Box::new(load()?), &full, &u, runs);
        let mut m = load()?;
        let (h, reps) = (&hists[hists.len() / 2], if o.quick { 30 } else { 300 });
        let rollout = replay::rollout41_times(&mut m, h, &replay::distinct_candidates(), reps);
        let jacobian = replay::rollout41_times(&mut m, h, &replay::jacobian_candidates(), reps);
        Ok(Fkd { follow, connect, cold, connect_full, rollout, jacobian })
    })();
    Cycles { bicycle, fkd }
}

// ------------------------------------------------------------------------------------------------------------
// the run

fn machine() -> Value {
    // SAFETY: sysconf has no preconditions.
    let nproc = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_string());
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|x| x.parse::<f64>().ok()));
    serde_json::json!({ "nproc": nproc, "cpu_model": model, "loadavg_1m_at_start": load })
}

/// Runs every measurement; the JSON object (every key of [`KEYS`] and `machine`). Progress and the reason of
/// every `null` go to stderr.
pub fn run(o: &Options) -> Map<String, Value> {
    let mut out = Map::new();
    out.insert("machine".into(), machine());
    let mut put = |k: &str, v: Option<f64>| {
        let v = v.filter(|x| x.is_finite());
        out.insert(k.to_string(), v.map_or(Value::Null, Value::from));
    };
    let fail = |what: &str, e: &str| eprintln!("fkd-bench: {what}: not measured: {e}");
    let n_hop: u64 = if o.quick { 200 } else { 3000 };

    eprintln!("fkd-bench: hops ({n_hop} samples each, {} ms apart)", HOP_SPACING_NS / 1_000_000);
    let hops = |t: Transport, plan: bool| -> Option<(f64, f64)> {
        let r = if plan { hop::<ControlPlan>(t, n_hop) } else { hop::<StateEstimate>(t, n_hop) };
        match r {
            Ok(v) => Some(p50_p99(v, 1.0)),
            Err(e) => {
                fail(&format!("{} hop ({})", t.name(), if plan { "ControlPlan" } else { "StateEstimate" }), &e);
                None
            }
        }
    };
    let shm = hops(Transport::Shm, false);
    let shm_plan = hops(Transport::Shm, true);
    let udp = hops(Transport::Udp, false);
    let udp_plan = hops(Transport::Udp, true);
    let uds = hops(Transport::Uds, false);
    let uds_plan = hops(Transport::Uds, true);
    put("shm_hop_p50_us", shm.map(|v| v.0));
    put("shm_hop_p99_us", shm.map(|v| v.1));
    put("shm_plan_hop_p50_us", shm_plan.map(|v| v.0));
    put("shm_plan_hop_p99_us", shm_plan.map(|v| v.1));
    put("udp_hop_p50_us", udp.map(|v| v.0));
    put("udp_hop_p99_us", udp.map(|v| v.1));
    put("udp_plan_hop_p99_us", udp_plan.map(|v| v.1));
    put("uds_hop_p50_us", uds.map(|v| v.0));
    put("uds_hop_p99_us", uds.map(|v| v.1));
    put("uds_plan_hop_p99_us", uds_plan.map(|v| v.1));

    let path_file = resolve_file("paths/figure8.csv");
    let path = match load_path(&path_file) {
        Ok(p) => Some(p),
        Err(e) => {
            fail("cycles, idle CPU and pipeline", &format!("{}: {e}", path_file.display()));
            None
        }
    };

    eprintln!("fkd-bench: idle CPU (fkd-estimator + fkd-updater, 200 Hz sensor stream, no plans)");
    let idle = path.as_ref().map(|p| idle_cpu(o, p));
    if let Some(Err(e)) = &idle {
        fail("idle_cpu_percent", e);
    }
    let idle = idle.and_then(Result::ok);
    put("idle_cpu_percent", idle.map(|v| v.0));
    put("idle_cpu_percent_stat", idle.map(|v| v.1));

    eprintln!("fkd-bench: pipeline (fkd-estimator, fkd-optimizer --controller optim-bicycle, fkd-updater)");
    let pipe = path.as_ref().map(|p| pipeline(o, p, &path_file));
    if let Some(Err(e)) = &pipe {
        fail("pipeline", e);
    }
    let pipe = pipe.and_then(Result::ok);
    put("pipeline_overhead_p50_ms", pipe.map(|v| v[0]));
    put("pipeline_overhead_p99_ms", pipe.map(|v| v[1]));
    put("sensor_to_state_p99_ms", pipe.map(|v| v[2]));
    put("state_to_plan_p99_ms", pipe.map(|v| v[3]));
    put("plan_to_queue_p99_ms", pipe.map(|v| v[4]));

    let mut cpu = None;
    let c = path.as_ref().map(|p| match pin(o.cpu) {
        Ok((old, c)) => {
            eprintln!("fkd-bench: cycles, pinned to CPU {c}");
            cpu = Some(c);
            let r = cycles(o, p);
            unpin(&old);
            Ok(r)
        }
        Err(e) => Err(e),
    });
    if let Some(Err(e)) = &c {
        fail("cycles", e);
    }
    let c = c.and_then(Result::ok);
    put("bicycle_follow_p50_ms", c.as_ref().map(|c| c.bicycle.p(0.5)));
    put("bicycle_follow_p99_ms", c.as_ref().map(|c| c.bicycle.p(0.99)));
    let f = c.as_ref().and_then(|c| match &c.fkd {
        Ok(v) => Some(v),
        Err(e) => {
            fail("FKD cycles", e);
            None
        }
    });
    put("follow_p50_ms", f.map(|f| f.follow.p(0.5)));
    put("follow_p99_ms", f.map(|f| f.follow.p(0.99)));
    put("follow_mean_iterations", f.map(|f| f.follow.mean_iterations));
    put("connect_p50_ms", f.map(|f| f.connect.p(0.5)));
    put("connect_p99_ms", f.map(|f| f.connect.p(0.99)));
    put("connect_cold_p50_ms", f.map(|f| f.cold.p(0.5)));
    put("connect_mean_iterations", f.map(|f| f.connect.mean_iterations));
    put("connect_full_search_p50_ms", f.map(|f| f.connect_full.p(0.5)));
    put("connect_full_search_p99_ms", f.map(|f| f.connect_full.p(0.99)));
    put("rollout41_p50_ms", f.map(|f| f.rollout.p(0.5)));
    put("jacobian41_p50_ms", f.map(|f| f.jacobian.p(0.5)));
    put("follow_p99_rollouts", f.map(|f| f.follow.p(0.99) / f.rollout.p(0.5)));
    put("connect_p99_rollouts", f.map(|f| f.connect.p(0.99) / f.rollout.p(0.5)));
    out.insert("cycles_cpu".into(), cpu.map_or(Value::Null, Value::from));
    out.insert("quick".into(), Value::from(o.quick));
    out
}

/// The human-readable summary of `run`'s object, one figure a line.
pub fn summary(m: &Map<String, Value>) -> String {
    let mut s = String::new();
    for k in KEYS {
        let v = m.get(*k).and_then(Value::as_f64).map_or("null".to_string(), |v| format!("{v:.3}"));
        s.push_str(&format!("{k:<28} {v}\n"));
    }
    s.push_str(&format!("{:<28} {}\n", "machine", m.get("machine").unwrap_or(&Value::Null)));
    s
}
