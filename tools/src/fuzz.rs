//! The long fuzz run (`fkd-fuzz`, issue 12): every parser a user or a device feeds, with random and mutated
//! inputs in a loop, each input under `catch_unwind`. A panic, or a broken promise of the parser (a valid
//! frame lost after garbage, a damaged record read as intact, an error that does not name its input), is a
//! crash; an input running longer than the stall limit stops the run as a hang. The short, seeded versions
//! of these checks run in `cargo test` (common/tests/fuzz_*.rs, learn/tests/fuzz_onnx.rs, the teleop tests).
//!
//! Targets: `vesc-stream` (the VESC frame decoder on byte streams), `vesc-payload` (`Packet::decode`),
//! `config` (`ConfigFile` and every typed section with its validation), `path` (`Path::parse`), `record`
//! (the recording reader), `joystick` (Linux js events), `pose` (the `X,Y,THETA` flag), `onnx` (the model
//! loaders; needs ONNX Runtime, skipped without it).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path as FsPath, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fkd_common::config::{Calibration, ConfigError, ConfigFile, IpcConfig, DEFAULT_ORIGIN, DEFAULT_TOML};
use fkd_common::geometry::{Path, PathError, MAX_PATH_POINTS};
use fkd_common::record::{Header, Reader, Record, RecordError, Writer, FORMAT_VERSION, MAGIC};
use fkd_common::vesc::{self, crc16, FrameDecoder, FwVersion, Packet, Values, VescError, MAX_PAYLOAD};
use fkd_common::{Actuation, Control, ControlPlan, ControlQueue, SensorSample, State, StateEstimate};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::teleop::{gamepad_control, JsEvents, PadState, RandomPolicy, TeleopConfig, JS_EVENT_SIZE};

/// Every target, in the order they run.
pub const TARGETS: [&str; 8] = ["vesc-stream", "vesc-payload", "config", "path", "record", "joystick", "pose", "onnx"];

/// An input running longer than this is a hang: the run stops.
pub const STALL_LIMIT: Duration = Duration::from_secs(10);

/// What the parser said about one input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Accepted (a packet, a configuration, a path, records ...).
    Ok,
    /// Rejected with a typed error (or, for a stream, with bytes skipped as damaged).
    Rejected,
}

/// The counts of one target.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Counts {
    pub target: String,
    pub tried: u64,
    pub ok: u64,
    pub errors: u64,
    pub crashes: u64,
    /// The slowest input [ms].
    pub slowest_ms: f64,
    pub seconds: f64,
    /// Why the target did not run (ONNX Runtime missing).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
    /// The first crash: iteration, panic message, input.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_crash: Option<String>,
}

/// One target: makes an input from the random source, runs the parser on it and checks what it promises.
trait Target {
    /// Makes the next input and keeps it (for a crash report).
    fn generate(&mut self, rng: &mut StdRng);
    /// Runs the parser on the kept input; a broken promise panics.
    fn run(&mut self) -> Outcome;
    /// The kept input, for a crash report.
    fn describe(&self) -> String;
}

static LAST_PANIC: Mutex<Option<String>> = Mutex::new(None);

thread_local! {
    static FUZZING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// A panic on a fuzzing thread is kept for the crash report instead of printed; any other panic goes to the
/// hook that was there before (a test's own failure still prints).
fn quiet_panics() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !FUZZING.with(|f| f.get()) {
                return previous(info);
            }
            let msg = match (info.payload().downcast_ref::<&str>(), info.payload().downcast_ref::<String>()) {
                (Some(s), _) => s.to_string(),
                (_, Some(s)) => s.clone(),
                _ => "(no message)".to_string(),
            };
            let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
            *LAST_PANIC.lock().unwrap_or_else(|e| e.into_inner()) = Some(format!("{msg}{at}"));
        }));
    });
}

/// The random source of `target` for run seed `seed` (each target its own stream, so `--targets` does not
/// change another target's inputs).
fn target_rng(seed: u64, target: &str) -> StdRng {
    let h = target.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    StdRng::seed_from_u64(seed ^ h)
}

fn make_target(name: &str) -> Result<Box<dyn Target>, String> {
    Ok(match name {
        "vesc-stream" => Box::new(VescStream::default()),
        "vesc-payload" => Box::new(VescPayload::default()),
        "config" => Box::new(ConfigTarget::new()),
        "path" => Box::new(PathTarget::default()),
        "record" => Box::new(RecordTarget::new()?),
        "joystick" => Box::new(Joystick::default()),
        "pose" => Box::new(Pose::default()),
        "onnx" => Box::new(OnnxTarget::new()?),
        other => return Err(format!("unknown target {other:?} (targets: {})", TARGETS.join(", "))),
    })
}

/// Runs `targets` for `seconds` in all (an equal share each), and each for at least `min_inputs` inputs
/// whatever the time (so a short run tries the same first inputs on a slow or busy machine), seeded with
/// `seed`.
pub fn run(
    targets: &[String],
    seconds: f64,
    min_inputs: u64,
    seed: u64,
    mut progress: impl FnMut(&Counts),
) -> Vec<Counts> {
    quiet_panics();
    let share = Duration::from_secs_f64((seconds / targets.len().max(1) as f64).max(0.0));
    // The watchdog: an input that runs past the stall limit is a hang; say which and stop.
    let current = Arc::new(Mutex::new(String::new()));
    let started_ms = Arc::new(AtomicU64::new(0));
    let epoch = Instant::now();
    {
        let (current, started_ms) = (current.clone(), started_ms.clone());
        std::thread::spawn(move || loop {
            std::thread::sleep(Duration::from_millis(500));
            let s = started_ms.load(Ordering::Relaxed);
            if s > 0 && epoch.elapsed().as_millis() as u64 > s + STALL_LIMIT.as_millis() as u64 {
                let what = current.lock().map(|c| c.clone()).unwrap_or_default();
                eprintln!("fkd-fuzz: HANG: an input ran longer than {STALL_LIMIT:?}: {what}");
                println!("{{\"hang\": {}}}", serde_json::Value::String(what));
                std::process::exit(3);
            }
        });
    }
    let mut all = Vec::new();
    for name in targets {
        let mut counts = Counts { target: name.clone(), ..Default::default() };
        let mut target = match make_target(name) {
            Ok(t) => t,
            Err(e) => {
                counts.skipped = Some(e);
                progress(&counts);
                all.push(counts);
                continue;
            }
        };
        let mut rng = target_rng(seed, name);
        let start = Instant::now();
        while start.elapsed() < share || counts.tried < min_inputs {
            let i = counts.tried;
            target.generate(&mut rng);
            if let Ok(mut c) = current.lock() {
                c.clear();
                c.push_str(&format!("target {name}, seed {seed}, input {i}"));
            }
            let t0 = Instant::now();
            started_ms.store((epoch.elapsed().as_millis() as u64).max(1), Ordering::Relaxed);
            FUZZING.with(|f| f.set(true));
            let r = catch_unwind(AssertUnwindSafe(|| target.run()));
            FUZZING.with(|f| f.set(false));
            started_ms.store(0, Ordering::Relaxed);
            counts.slowest_ms = counts.slowest_ms.max(t0.elapsed().as_secs_f64() * 1e3);
            counts.tried += 1;
            match r {
                Ok(Outcome::Ok) => counts.ok += 1,
                Ok(Outcome::Rejected) => counts.errors += 1,
                Err(_) => {
                    counts.crashes += 1;
                    let msg = LAST_PANIC.lock().unwrap_or_else(|e| e.into_inner()).take().unwrap_or_default();
                    if counts.first_crash.is_none() {
                        let c = format!("input {i}: {msg}; input: {}", target.describe());
                        eprintln!("fkd-fuzz: {name}: CRASH {c}");
                        counts.first_crash = Some(c);
                    }
                }
            }
        }
        counts.seconds = start.elapsed().as_secs_f64();
        progress(&counts);
        all.push(counts);
    }
    all
}

fn short_hex(b: &[u8]) -> String {
    let shown: Vec<String> = b.iter().take(8000).map(|x| format!("{x:02x}")).collect();
    format!("{} bytes: {}{}", b.len(), shown.join(""), if b.len() > 8000 { "..." } else { "" })
}

fn short_text(s: &str) -> String {
    let t: String = s.chars().take(600).collect();
    format!("{t:?}{}", if s.chars().count() > 600 { "..." } else { "" })
}

fn random_bytes(rng: &mut StdRng, max: usize) -> Vec<u8> {
    let n = rng.random_range(0..=max);
    let biased = rng.random_bool(0.3);
    (0..n)
        .map(|_| {
            if biased && rng.random_bool(0.5) {
                [0x02, 0x03, 0x00, 0xff, 0x01][rng.random_range(0..5)]
            } else {
                rng.random()
            }
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------------------
// VESC

fn random_packet(rng: &mut StdRng) -> Packet {
    let f = |rng: &mut StdRng| rng.random_range(-1e5..1e5);
    match rng.random_range(0..8) {
        0 => Packet::FwVersionRequest,
        1 => Packet::GetValuesRequest,
        2 => Packet::Alive,
        3 => Packet::SetRpm(rng.random()),
        4 => Packet::SetServoPos(rng.random_range(0.0..=1.0)),
        5 => Packet::SetCurrentBrakeMa(rng.random()),
        6 => Packet::Values(Values {
            temp_fet: f(rng),
            avg_motor_current: f(rng),
            duty: rng.random_range(-1.0..1.0),
            rpm: f(rng),
            input_voltage: rng.random_range(0.0..60.0),
            tachometer: rng.random(),
            fault_code: rng.random(),
            pid_pos: rng.random_range(-1000.0..1000.0),
            controller_id: rng.random(),
            ..Default::default()
        }),
        _ => {
            let name: String = (0..rng.random_range(0..40)).map(|_| rng.random_range(b' '..=b'~') as char).collect();
            Packet::FwVersion(FwVersion::new(rng.random(), rng.random(), &name, rng.random()))
        }
    }
}

/// A valid frame: a packet of the protocol, or any payload (up to the 512-byte maximum, long headers too).
fn random_frame(rng: &mut StdRng) -> (Vec<u8>, Vec<u8>) {
    let payload = if rng.random_bool(0.7) {
        let mut out = [0u8; MAX_PAYLOAD];
        let n = random_packet(rng).encode_payload(&mut out);
        out[..n].to_vec()
    } else {
        let n = rng.random_range(1..=MAX_PAYLOAD);
        (0..n).map(|_| rng.random()).collect()
    };
    let mut frame = vec![0u8; vesc::MAX_FRAME];
    let n = vesc::encode_frame(&payload, &mut frame).expect("a payload of 1 to 512 bytes encodes");
    frame.truncate(n);
    (frame, payload)
}

/// A frame damaged so that it is no longer valid (or is a cut-off prefix).
fn damaged_frame(rng: &mut StdRng) -> Vec<u8> {
    let (mut f, _) = random_frame(rng);
    let n = f.len();
    let header = if f[0] == 0x02 { 2 } else { 3 };
    match rng.random_range(0..6) {
        0 => {
            let at = rng.random_range(header..n - 1); // payload or CRC: CRC-16 catches a single bit
            f[at] ^= 1 << rng.random_range(0..8);
        }
        1 => f.truncate(rng.random_range(0..n)),
        2 => {
            let at = rng.random_range(1..header);
            f[at] = f[at].wrapping_add(rng.random_range(1..=255));
        }
        3 => {
            let x: u16 = rng.random_range(1..=u16::MAX);
            let crc = u16::from_be_bytes([f[n - 3], f[n - 2]]) ^ x;
            f[n - 3..n - 1].copy_from_slice(&crc.to_be_bytes());
        }
        4 => {
            f[n - 1] = loop {
                let b: u8 = rng.random();
                if b != 0x03 {
                    break b;
                }
            }
        }
        _ => f[0] = if f[0] == 0x02 { 0x03 } else { 0x02 },
    }
    f
}

#[derive(Default)]
struct VescStream {
    stream: Vec<u8>,
    want: Vec<Vec<u8>>,
    chunk: usize,
}

impl Target for VescStream {
    fn generate(&mut self, rng: &mut StdRng) {
        self.stream.clear();
        self.want.clear();
        // Garbage and damaged frames are followed by four 0x55 bytes: without a gap the stream can be
        // ambiguous, not wrong (a frame cut just before its end byte, followed by a long frame, whose
        // start byte is 0x03, is a valid frame by its CRC, and the long frame has lost its start byte).
        // Not zeros: CRC-16 of the payload [0] is 0, so `02 01 00` + zeros + 0x03 is a valid frame too.
        for _ in 0..rng.random_range(0..12) {
            match rng.random_range(0..4) {
                0 => {
                    self.stream.extend(random_bytes(rng, 80));
                    self.stream.extend([0x55; 4]);
                }
                1 => {
                    self.stream.extend(damaged_frame(rng));
                    self.stream.extend([0x55; 4]);
                }
                _ => {
                    let (f, p) = random_frame(rng);
                    self.stream.extend(f);
                    self.want.push(p);
                }
            }
        }
        self.chunk = if rng.random_bool(0.2) { 1 } else { rng.random_range(1..600) };
    }

    fn run(&mut self) -> Outcome {
        let mut d = FrameDecoder::new();
        let mut got: Vec<Vec<u8>> = Vec::new();
        for c in self.stream.chunks(self.chunk) {
            d.feed(c, |p| {
                let _ = Packet::decode(p);
                got.push(p.to_vec());
            });
            assert!(d.pending() <= 2 * vesc::MAX_FRAME, "the decoder holds {} bytes", d.pending());
        }
        // Every valid frame, in order, after whatever garbage came before it.
        let mut it = got.iter();
        for (k, w) in self.want.iter().enumerate() {
            assert!(it.any(|g| g == w), "valid frame {k} of {} was lost", self.want.len());
        }
        for p in &got {
            let mut f = p.clone();
            f.extend_from_slice(&crc16(p).to_be_bytes());
            f.push(0x03);
            assert!(self.stream.windows(f.len()).any(|w| w == f.as_slice()), "a reported payload is not a frame");
        }
        let s = d.stats();
        if s.bad_frames > 0 || s.garbage_bytes > 0 {
            Outcome::Rejected
        } else {
            Outcome::Ok
        }
    }

    fn describe(&self) -> String {
        format!("chunks of {}, stream {}", self.chunk, short_hex(&self.stream))
    }
}

#[derive(Default)]
struct VescPayload {
    payload: Vec<u8>,
}

impl Target for VescPayload {
    fn generate(&mut self, rng: &mut StdRng) {
        self.payload = if rng.random_bool(0.4) {
            random_bytes(rng, 600)
        } else {
            let (_, mut p) = random_frame(rng);
            match rng.random_range(0..3) {
                0 => p.truncate(rng.random_range(0..=p.len())),
                1 => {
                    let at = rng.random_range(0..p.len());
                    p[at] = rng.random();
                }
                _ => p.extend(random_bytes(rng, 20)),
            }
            p
        };
    }

    fn run(&mut self) -> Outcome {
        match Packet::decode(&self.payload) {
            Ok(p) => {
                let mut out = [0u8; MAX_PAYLOAD];
                let n = p.encode_payload(&mut out);
                assert!(n >= 1 && out[0] == self.payload[0], "re-encoding changed the command");
                Outcome::Ok
            }
            Err(e) => {
                let msg = e.to_string();
                match e {
                    VescError::PayloadLength(0) => assert!(self.payload.is_empty(), "{msg}"),
                    VescError::Truncated { id, len, need } => {
                        assert!(id == self.payload[0] && len == self.payload.len() && need > len, "{msg}")
                    }
                    VescError::UnknownCommand(id) => assert!(id == self.payload[0], "{msg}"),
                    other => panic!("decode gave {other:?}"),
                }
                Outcome::Rejected
            }
        }
    }

    fn describe(&self) -> String {
        short_hex(&self.payload)
    }
}

// ---------------------------------------------------------------------------------------------------------
// Configuration

fn default_keys() -> Vec<(String, String)> {
    ConfigFile::builtin().leaves()
}

const BAD_VALUES: &[&str] = &[
    "nan",
    "-nan",
    "inf",
    "-inf",
    "-1.0",
    "-1",
    "0",
    "0.0",
    "1e308",
    "-1e308",
    "5e-324",
    "9223372036854775807",
    "-9223372036854775808",
    "true",
    "false",
    "\"fast\"",
    "\"\"",
    "[]",
    "[1, 2, 3]",
    "[nan, nan, nan]",
    "{}",
    "{ a = 1 }",
    "1979-05-27T07:32:00Z",
    "\"paths/does-not-exist.csv\"",
    "0.5",
    "2",
    "100000",
];

fn random_value(rng: &mut StdRng) -> String {
    match rng.random_range(0..4) {
        0 => format!("{:?}", f64::from_bits(rng.random())),
        1 => format!("{}", rng.random::<i64>()),
        2 => format!("{:.3}", rng.random_range(-10.0..10.0)),
        _ => BAD_VALUES[rng.random_range(0..BAD_VALUES.len())].to_string(),
    }
}

fn random_tomlish(rng: &mut StdRng, keys: &[(String, String)]) -> String {
    let mut lines = Vec::new();
    for _ in 0..rng.random_range(0..20) {
        let (s, k) = &keys[rng.random_range(0..keys.len())];
        lines.push(match rng.random_range(0..8) {
            0 => format!("[{s}]"),
            1 => format!("{k} = {}", random_value(rng)),
            2 => format!("{s}.{k} = {}", random_value(rng)),
            3 => format!("[{s}"),
            4 => format!("\"{k} = {}", random_value(rng)),
            5 => format!("[[{s}]]"),
            6 => String::from_utf8_lossy(&random_bytes(rng, 30)).into_owned(),
            _ => format!("# {k}"),
        });
    }
    lines.join("\n")
}

struct ConfigTarget {
    keys: Vec<(String, String)>,
    text: String,
    whole: bool,
}

impl ConfigTarget {
    fn new() -> Self {
        Self { keys: default_keys(), text: String::new(), whole: false }
    }
}

/// Every typed section and its validation: `Err` is the first problem's message.
fn load_sections(c: &ConfigFile) -> Result<(), String> {
    fn sec<T: serde::de::DeserializeOwned>(c: &ConfigFile, name: &str) -> Result<T, String> {
        c.section::<T>(name).map_err(|e| {
            let msg = e.to_string();
            match &e {
                ConfigError::Invalid { key, .. } => {
                    assert!(key.starts_with(name) && msg.contains(&format!("`{key}`")), "a bad key unnamed: {msg}")
                }
                ConfigError::MissingSection { .. } => {}
                other => panic!("unexpected section error: {other}"),
            }
            msg
        })
    }
    let s = |e: &dyn std::fmt::Display| e.to_string();
    sec::<IpcConfig>(c, "ipc")?;
    let cal: Calibration = sec(c, "calibration")?;
    cal.validate().map_err(|e| s(&e))?;
    let est: fkd_estimator::EstimatorConfig = sec(c, "estimator")?;
    est.validate().map_err(|e| s(&e))?;
    let _ = fkd_estimator::EstimatorCore::new(&est);
    let ex: fkd_executor::core::ExecutorConfig = sec(c, "executor")?;
    ex.validate().map_err(|e| s(&e))?;
    let mut core = fkd_executor::core::ExecutorCore::new(ex, cal);
    let q = ControlQueue { seq: 1, t_pub_ns: 0, t_start_ns: 0, dt_ns: 50_000_000, len: 1, ..Default::default() };
    let _ = core.step(Some(&q), 50_000_000, 1_000_000);
    let tel: TeleopConfig = sec(c, "teleop")?;
    tel.validate().map_err(|e| s(&e))?;
    let mut policy = RandomPolicy::new(tel.random, &cal);
    let mut st = State::default();
    for _ in 0..20 {
        let u = policy.step(&st, 0.05);
        st.x += u.v * 0.05;
        st.theta += u.omega * 0.05;
    }
    let _ = gamepad_control(&PadState::default(), &tel.gamepad, &cal);
    fkd_sim::params::SimParams::from_config(c).map_err(|e| s(&e))?;
    let up: fkd_updater::UpdaterConfig = sec(c, "updater")?;
    up.validate().map_err(|e| s(&e))?;
    sec::<fkd_optimizer::controller::TaskConfig>(c, "task")?;
    let pp: fkd_optimizer::baselines::pure_pursuit::PurePursuitConfig = sec(c, "pure_pursuit")?;
    pp.validate().map_err(|e| s(&e))?;
    let ikd: fkd_optimizer::baselines::ikd::IkdConfig = sec(c, "ikd")?;
    ikd.validate().map_err(|e| s(&e))?;
    let lc: crate::lockstep::LockstepConfig = sec(c, "lockstep")?;
    lc.validate().map_err(|e| s(&e))?;
    fkd_optimizer::OptimizerConfig::from_config(c).map_err(|e| s(&e))?;
    Ok(())
}

impl Target for ConfigTarget {
    fn generate(&mut self, rng: &mut StdRng) {
        self.whole = rng.random_bool(0.3);
        self.text = match rng.random_range(0..6) {
            0 => random_tomlish(rng, &self.keys),
            1 => String::from_utf8_lossy(&random_bytes(rng, 300)).into_owned(),
            2 => {
                let mut cut = rng.random_range(0..=DEFAULT_TOML.len());
                while !DEFAULT_TOML.is_char_boundary(cut) {
                    cut -= 1;
                }
                self.whole = true;
                DEFAULT_TOML[..cut].to_string()
            }
            3 => {
                let (s, k) = &self.keys[rng.random_range(0..self.keys.len())];
                format!("[{s}]\n{k}_{} = 1\n", rng.random_range(0..100))
            }
            _ => {
                // One to three values of the default replaced.
                let mut t = String::new();
                for _ in 0..rng.random_range(1..=3) {
                    let (s, k) = &self.keys[rng.random_range(0..self.keys.len())];
                    t.push_str(&format!("[{s}]\n{k} = {}\n", random_value(rng)));
                }
                t
            }
        };
    }

    fn run(&mut self) -> Outcome {
        let origin = "fuzz.toml";
        let loaded = if self.whole {
            ConfigFile::parse(&self.text, origin)
        } else {
            let mut c = ConfigFile::builtin();
            c.apply_str(&self.text, origin).map(|()| c)
        };
        match loaded {
            Err(e) => {
                assert!(e.to_string().contains(origin), "the error does not name the file: {e}");
                Outcome::Rejected
            }
            Ok(c) => match load_sections(&c) {
                Ok(()) => Outcome::Ok,
                Err(msg) => {
                    assert!(!msg.is_empty());
                    if msg.starts_with("config file") {
                        assert!(msg.contains(origin) || msg.contains(DEFAULT_ORIGIN), "no file named: {msg}");
                    }
                    Outcome::Rejected
                }
            },
        }
    }

    fn describe(&self) -> String {
        format!("{} {}", if self.whole { "whole file" } else { "override" }, short_text(&self.text))
    }
}

// ---------------------------------------------------------------------------------------------------------
// Path CSV

fn random_number(rng: &mut StdRng) -> String {
    match rng.random_range(0..12) {
        0 => "nan".into(),
        1 => "inf".into(),
        2 => "-inf".into(),
        3 => "1e308".into(),
        4 => "-1e308".into(),
        5 => "1e400".into(),
        6 => String::new(),
        7 => format!("{:e}", f64::from_bits(rng.random())),
        8 => "1e9".into(),
        _ => format!("{:.3}", rng.random_range(-50.0..50.0)),
    }
}

fn random_csv_line(rng: &mut StdRng) -> String {
    match rng.random_range(0..10) {
        0 => "x,y".into(),
        1 => "x,y,v".into(),
        2 => "# closed".into(),
        3 => String::new(),
        4 => String::from_utf8_lossy(&random_bytes(rng, 30)).into_owned(),
        _ => (0..rng.random_range(0..5)).map(|_| random_number(rng)).collect::<Vec<_>>().join(","),
    }
}

#[derive(Default)]
struct PathTarget {
    text: String,
    step: f64,
}

impl Target for PathTarget {
    fn generate(&mut self, rng: &mut StdRng) {
        self.step = match rng.random_range(0..12) {
            0 => 0.0,
            1 => -0.05,
            2 => f64::NAN,
            3 => 1e-300,
            4 => rng.random_range(0.001..10.0),
            _ => 0.05,
        };
        self.text = match rng.random_range(0..3) {
            0 => (0..rng.random_range(0..25)).map(|_| random_csv_line(rng)).collect::<Vec<_>>().join("\n"),
            1 => String::from_utf8_lossy(&random_bytes(rng, 500)).into_owned(),
            _ => {
                // A valid closed or open path with a few lines damaged, repeated or dropped.
                let n = rng.random_range(3..60);
                let r = rng.random_range(0.5..20.0);
                let mut lines: Vec<String> = (0..n)
                    .map(|k| {
                        let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                        format!("{:.4},{:.4}", r * a.cos(), r * a.sin())
                    })
                    .collect();
                for _ in 0..rng.random_range(0..3) {
                    let i = rng.random_range(0..lines.len());
                    match rng.random_range(0..3) {
                        0 => lines[i] = random_csv_line(rng),
                        1 => {
                            let l = lines[i].clone();
                            lines.insert(i, l);
                        }
                        _ => {
                            if lines.len() > 1 {
                                lines.remove(i);
                            }
                        }
                    }
                }
                if rng.random_bool(0.5) {
                    lines.insert(0, "# closed".into());
                }
                lines.join("\n")
            }
        };
    }

    fn run(&mut self) -> Outcome {
        let name = "fuzz.csv";
        match Path::parse(&self.text, name, self.step) {
            Ok(p) => {
                assert!(p.len() >= 2 && p.len() <= MAX_PATH_POINTS + 1, "{} points", p.len());
                assert!(p.length.is_finite() && p.length > 0.0, "length {}", p.length);
                assert!(p.x.iter().chain(&p.y).chain(&p.heading).all(|v| v.is_finite()), "a non-finite point");
                let _ = p.at(p.length * 0.5);
                Outcome::Ok
            }
            Err(e) => {
                let msg = e.to_string();
                assert!(msg.starts_with(name), "the error does not name the file: {msg}");
                if let PathError::Line { line, .. } = e {
                    assert!(line >= 1 && line <= self.text.lines().count() && msg.contains(&format!("line {line}")));
                }
                Outcome::Rejected
            }
        }
    }

    fn describe(&self) -> String {
        format!("step {}, text {}", self.step, short_text(&self.text))
    }
}

// ---------------------------------------------------------------------------------------------------------
// Recordings

struct RecordTarget {
    valid: Vec<u8>,
    records: Vec<Record>,
    header_end: usize,
    bytes: Vec<u8>,
    /// The input is a valid recording damaged: what it yields must be a prefix of `records`.
    from_valid: bool,
}

impl RecordTarget {
    fn new() -> Result<Self, String> {
        let mut records = Vec::new();
        for i in 0..20u64 {
            records.push(Record::Sensor(SensorSample { seq: i, t_meas_ns: i * 5, ..Default::default() }));
            let mut plan = ControlPlan { seq: i, len: 4, ..Default::default() };
            plan.controls[3] = Control { v: i as f64, omega: -1.0 };
            records.push(Record::Plan(Box::new(plan)));
            records.push(Record::State(StateEstimate { seq: i, ..Default::default() }));
            records.push(Record::Actuation(Actuation { seq: i, erpm: 1234.5, ..Default::default() }));
        }
        let p = std::env::temp_dir().join(format!("fkd-fuzz-{}.fkdlog", std::process::id()));
        let header = Header::new("fkd-fuzz".into(), "fkd".into(), DEFAULT_TOML.into(), 5);
        let mut w = Writer::create(&p, &header).map_err(|e| e.to_string())?;
        for r in &records {
            w.write_record(r).map_err(|e| e.to_string())?;
        }
        w.flush().map_err(|e| e.to_string())?;
        drop(w);
        let valid = std::fs::read(&p).map_err(|e| e.to_string())?;
        let _ = std::fs::remove_file(&p);
        let header_end = 8 + 4 + u32::from_le_bytes([valid[8], valid[9], valid[10], valid[11]]) as usize + 4;
        Ok(Self { valid, records, header_end, bytes: Vec::new(), from_valid: false })
    }
}

impl Target for RecordTarget {
    fn generate(&mut self, rng: &mut StdRng) {
        self.from_valid = true;
        let mut b = self.valid.clone();
        match rng.random_range(0..7) {
            0 => b.truncate(rng.random_range(0..=b.len())),
            1 => {
                for _ in 0..rng.random_range(1..6) {
                    let i = rng.random_range(0..b.len());
                    b[i] ^= rng.random_range(1..=255u8);
                }
            }
            2 => {
                // A run of random bytes over the records.
                let i = rng.random_range(self.header_end..b.len());
                let n = rng.random_range(1..64).min(b.len() - i);
                rng.fill(&mut b[i..i + n]);
            }
            3 => {
                let i = rng.random_range(self.header_end..=b.len());
                let junk = random_bytes(rng, 100);
                b.splice(i..i, junk);
            }
            4 => {
                // A length field that claims too much: the header's or a string's in it.
                self.from_valid = false;
                let big: u64 = 1 << rng.random_range(20..64);
                if rng.random_bool(0.5) {
                    b[8..12].copy_from_slice(&(big.min(u32::MAX as u64) as u32).to_le_bytes());
                } else {
                    let mut h = vec![FORMAT_VERSION as u8, 5];
                    h.extend_from_slice(&1.5f64.to_le_bytes());
                    h.push(253);
                    h.extend_from_slice(&big.to_le_bytes());
                    let mut f = MAGIC.to_vec();
                    f.extend_from_slice(&(h.len() as u32).to_le_bytes());
                    f.extend_from_slice(&h);
                    f.extend_from_slice(&crc32fast_hash(&h).to_le_bytes());
                    b = f;
                }
            }
            5 => {
                self.from_valid = false;
                b = MAGIC.to_vec();
                b.extend(random_bytes(rng, 600));
            }
            _ => {
                self.from_valid = false;
                b = random_bytes(rng, 600);
            }
        }
        self.bytes = b;
    }

    fn run(&mut self) -> Outcome {
        let name = FsPath::new("fuzz.fkdlog");
        match Reader::from_bytes(name, self.bytes.clone()) {
            Err(e) => {
                assert!(e.to_string().contains("fuzz.fkdlog"), "the error does not name the file: {e}");
                assert!(!matches!(e, RecordError::Encode { .. }), "{e}");
                Outcome::Rejected
            }
            Ok(mut r) => {
                let mut n = 0usize;
                while let Some(rec) = r.next_record() {
                    if self.from_valid {
                        assert!(n < self.records.len() && rec == self.records[n], "record {n} was read damaged");
                    }
                    n += 1;
                    assert!(n <= self.bytes.len() / 9, "more records than the bytes hold");
                }
                match r.cut() {
                    Some(c) => {
                        assert!(c.offset <= self.bytes.len() as u64 && !c.reason.is_empty());
                        Outcome::Rejected
                    }
                    None => Outcome::Ok,
                }
            }
        }
    }

    fn describe(&self) -> String {
        short_hex(&self.bytes)
    }
}

fn crc32fast_hash(b: &[u8]) -> u32 {
    // CRC-32 (IEEE), as the recording uses; computed here so the harness needs no extra dependency.
    let mut crc = !0u32;
    for &x in b {
        crc ^= x as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

// ---------------------------------------------------------------------------------------------------------
// Joystick and the pose flag

#[derive(Default)]
struct Joystick {
    bytes: Vec<u8>,
    chunk: usize,
}

impl Target for Joystick {
    fn generate(&mut self, rng: &mut StdRng) {
        self.bytes = if rng.random_bool(0.5) {
            random_bytes(rng, 400)
        } else {
            // Plausible events with a few random bytes cut in.
            let mut b = Vec::new();
            for _ in 0..rng.random_range(0..40) {
                if rng.random_bool(0.1) {
                    b.extend(random_bytes(rng, 7));
                }
                let v: i16 = rng.random();
                let v = v.to_le_bytes();
                let kind = [0x01, 0x02, 0x81, 0x82, rng.random()][rng.random_range(0..5)];
                b.extend_from_slice(&[0, 0, 0, 0, v[0], v[1], kind, rng.random_range(0..40)]);
            }
            b
        };
        self.chunk = rng.random_range(1..64);
    }

    fn run(&mut self) -> Outcome {
        let mut pad = PadState::default();
        let mut js = JsEvents::default();
        let (mut events, mut bad) = (0usize, 0usize);
        for c in self.bytes.chunks(self.chunk) {
            js.feed(c, |ev| {
                events += 1;
                if let Err(e) = pad.apply(ev) {
                    assert!(e.to_string().contains("joystick event"), "{e}");
                    bad += 1;
                }
            });
        }
        assert_eq!(events, self.bytes.len() / JS_EVENT_SIZE);
        assert_eq!(js.pending(), self.bytes.len() % JS_EVENT_SIZE);
        assert!(pad.axes.iter().all(|a| (-1.0..=1.0).contains(a)), "an axis outside [-1, 1]");
        if bad > 0 {
            Outcome::Rejected
        } else {
            Outcome::Ok
        }
    }

    fn describe(&self) -> String {
        format!("chunks of {}, {}", self.chunk, short_hex(&self.bytes))
    }
}

#[derive(Default)]
struct Pose {
    text: String,
}

impl Target for Pose {
    fn generate(&mut self, rng: &mut StdRng) {
        const ALPHABET: &[u8] = b"0123456789.,,,-+eEinfaNx ";
        self.text = if rng.random_bool(0.2) {
            String::from_utf8_lossy(&random_bytes(rng, 40)).into_owned()
        } else if rng.random_bool(0.25) {
            let mut v: Vec<String> = (0..3).map(|_| random_number(rng)).collect();
            v.truncate(rng.random_range(1..=3).max(if rng.random_bool(0.7) { 3 } else { 0 }));
            v.join(if rng.random_bool(0.5) { "," } else { ", " })
        } else {
            (0..rng.random_range(0..30)).map(|_| ALPHABET[rng.random_range(0..ALPHABET.len())] as char).collect()
        };
    }

    fn run(&mut self) -> Outcome {
        match fkd_common::cli::parse_pose(&self.text) {
            Ok((x, y, t)) => {
                assert!(x.is_finite() && y.is_finite() && t.is_finite());
                Outcome::Ok
            }
            Err(e) => {
                assert!(e.contains(&format!("`{}`", self.text)) && e.contains("X,Y,THETA"), "{e}");
                Outcome::Rejected
            }
        }
    }

    fn describe(&self) -> String {
        short_text(&self.text)
    }
}

// ---------------------------------------------------------------------------------------------------------
// ONNX model files

struct OnnxTarget {
    fkd: Vec<u8>,
    ikd: Vec<u8>,
    dir: PathBuf,
    file: PathBuf,
    bytes: Vec<u8>,
    as_ikd: bool,
}

impl OnnxTarget {
    fn new() -> Result<Self, String> {
        use fkd_learn::features::{FKD_IN, FKD_OUT, IKD_IN, IKD_OUT};
        use fkd_learn::onnx_export::{export_onnx, random_mlp};
        use fkd_learn::onnx_model::{fkd_metadata, ikd_metadata, runtime};
        runtime(None).map_err(|e| format!("ONNX Runtime not available: {e}"))?;
        let fkd = export_onnx(&random_mlp(&[FKD_IN, 16, FKD_OUT], 1), &fkd_metadata()).map_err(|e| e.to_string())?;
        let ikd = export_onnx(&random_mlp(&[IKD_IN, 16, IKD_OUT], 2), &ikd_metadata()).map_err(|e| e.to_string())?;
        let dir = std::env::temp_dir().join(format!("fkd-fuzz-onnx-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let file = dir.join("fuzz.onnx");
        Ok(Self { fkd, ikd, dir, file, bytes: Vec::new(), as_ikd: false })
    }
}

impl Drop for OnnxTarget {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

impl Target for OnnxTarget {
    fn generate(&mut self, rng: &mut StdRng) {
        use fkd_learn::features::{FKD_IN, FKD_OUT};
        use fkd_learn::onnx_export::{export_onnx, random_mlp};
        use fkd_learn::onnx_model::fkd_metadata;
        self.as_ikd = rng.random_bool(0.3);
        let base = if rng.random_bool(0.5) { &self.fkd } else { &self.ikd };
        let mut b = base.clone();
        match rng.random_range(0..5) {
            0 => b.truncate(rng.random_range(0..=b.len())),
            1 => {
                for _ in 0..rng.random_range(1..4) {
                    let i = rng.random_range(0..b.len());
                    b[i] ^= rng.random_range(1..=255u8);
                }
            }
            2 => b = random_bytes(rng, 3000),
            3 => {
                let i = rng.random_range(0..b.len());
                let n = rng.random_range(1..32).min(b.len() - i);
                rng.fill(&mut b[i..i + n]);
            }
            _ => {
                // A valid model with one metadata value replaced.
                let mut md = fkd_metadata();
                let k = rng.random_range(0..md.len());
                md[k].1 = match rng.random_range(0..4) {
                    0 => random_value(rng),
                    1 => String::from_utf8_lossy(&random_bytes(rng, 20)).into_owned(),
                    2 => String::new(),
                    _ => "optim-fkd/fkd-v2".into(),
                };
                b = export_onnx(&random_mlp(&[FKD_IN, 4, FKD_OUT], 3), &md).unwrap_or_default();
            }
        }
        self.bytes = b;
    }

    fn run(&mut self) -> Outcome {
        use fkd_learn::model::ModelError;
        use fkd_learn::onnx_model::{OnnxFkd, OnnxIkd};
        std::fs::write(&self.file, &self.bytes).expect("the fuzz model file can be written");
        let r = if self.as_ikd { OnnxIkd::load(&self.file).map(|_| ()) } else { OnnxFkd::load(&self.file).map(|_| ()) };
        match r {
            Ok(()) => Outcome::Ok,
            Err(e @ ModelError::Load { .. }) => {
                assert!(e.to_string().contains("fuzz.onnx"), "the error does not name the file: {e}");
                Outcome::Rejected
            }
            Err(e) => panic!("not a load error: {e}"),
        }
    }

    fn describe(&self) -> String {
        format!("{} {}", if self.as_ikd { "as IKD" } else { "as FKD" }, short_hex(&self.bytes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every target runs a short while without a crash (the long run is `fkd-fuzz`): 0.3 s each, and at
    /// least its first 200 inputs (under qemu-user the config target managed only 5 in 0.3 s, all rejected).
    #[test]
    fn every_target_runs_briefly_without_a_crash() {
        let targets: Vec<String> = TARGETS.iter().filter(|t| **t != "onnx").map(|t| t.to_string()).collect();
        let counts = run(&targets, 0.3 * targets.len() as f64, 200, 7, |_| {});
        for c in &counts {
            assert!(c.tried > 0 && c.crashes == 0, "{c:?}");
            assert!(c.ok > 0 || c.target == "record", "{c:?}: no input was accepted");
            assert!(c.errors > 0, "{c:?}: no input was rejected");
        }
    }

    #[test]
    fn the_crc_matches_the_recording() {
        assert_eq!(crc32fast_hash(b"123456789"), 0xCBF4_3926);
    }
}
