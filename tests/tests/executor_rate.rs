//! `fkd-executor` pointed at one end of a pty pair, with nothing publishing controls: it must write valid
//! brake and centred-servo frames at 20 Hz, and on SIGTERM brake, centre and exit 0.

use std::io::Read;
use std::time::{Duration, Instant};

use fkd_common::vesc::{FrameDecoder, Packet};
use fkd_e2e::{unique_prefix, Proc};
use serialport::{SerialPort, TTYPort};

#[test]
fn with_nothing_publishing_the_executor_brakes_at_20_hz_and_stops_cleanly() {
    let (mut master, slave) = TTYPort::pair().expect("pty pair");
    master.set_timeout(Duration::from_millis(5)).unwrap();
    let slave_path = slave.name().expect("slave name");
    let prefix = unique_prefix("rate");
    let mut ex = Proc::start("fkd-executor", &["--port", &slave_path, "--ipc-prefix", &prefix]);

    let start = Instant::now();
    let mut frames: Vec<(f64, Packet)> = Vec::new();
    let mut dec = FrameDecoder::new();
    let mut buf = [0u8; 4096];
    let mut read_for = |frames: &mut Vec<(f64, Packet)>, dur: Duration| {
        let end = Instant::now() + dur;
        while Instant::now() < end {
            if let Ok(n) = master.read(&mut buf) {
                let t = start.elapsed().as_secs_f64();
                dec.feed(&buf[..n], |p| frames.push((t, Packet::decode(p).expect("a valid VESC command"))));
            }
        }
    };
    // The steady window starts at the executor's first frame: its start-up (a debug binary on a busy machine
    // took over 2 s in one CI run) is not what is measured.
    let deadline = Instant::now() + Duration::from_secs(20);
    while frames.is_empty() && Instant::now() < deadline {
        read_for(&mut frames, Duration::from_millis(50));
    }
    assert!(!frames.is_empty(), "no frame within 20 s of the start:\n{}", ex.stderr());
    let first = frames[0].0;
    read_for(&mut frames, Duration::from_millis(3500));
    assert!(ex.alive(), "executor died:\n{}", ex.stderr());
    let before_stop = frames.len();
    ex.signal(libc::SIGTERM);
    read_for(&mut frames, Duration::from_millis(600));
    let status = ex.wait_timeout(Duration::from_secs(3)).expect("executor exits after SIGTERM");
    assert!(status.success(), "exit status {status:?}\n{}", ex.stderr());
    assert!(ex.stderr().contains("braked"), "{}", ex.stderr());

    // Every frame is a brake, a centred servo or a telemetry request; nothing else is ever sent.
    for (_, p) in &frames {
        assert!(
            matches!(p, Packet::SetCurrentBrakeMa(20000) | Packet::SetServoPos(_) | Packet::GetValuesRequest),
            "unexpected frame {p:?}"
        );
        if let Packet::SetServoPos(s) = p {
            assert_eq!(*s, 0.5, "servo must be centred while braking");
        }
    }
    // Rate of brake frames in the steady window (after start-up, before the stop).
    let brakes: Vec<f64> = frames[..before_stop]
        .iter()
        .filter(|(t, p)| *t > first + 0.5 && matches!(p, Packet::SetCurrentBrakeMa(_)))
        .map(|(t, _)| *t)
        .collect();
    assert!(brakes.len() > 50, "only {} brake frames", brakes.len());
    let rate = (brakes.len() - 1) as f64 / (brakes.last().unwrap() - brakes[0]);
    eprintln!("brake frames: {} at {rate:.3} Hz", brakes.len());
    assert!((19.0..=21.0).contains(&rate), "rate {rate:.3} Hz is not 20 Hz +- 5 %");
    // The last thing on the wire is a brake with the servo centred.
    let last_motor = frames.iter().rev().find(|(_, p)| !matches!(p, Packet::SetServoPos(_) | Packet::GetValuesRequest));
    assert_eq!(last_motor.map(|f| f.1), Some(Packet::SetCurrentBrakeMa(20000)));
    drop(slave);
}

#[test]
fn a_missing_port_is_named_and_the_executor_keeps_running() {
    let prefix = unique_prefix("noport");
    let path = fkd_e2e::temp_path("no_such_port");
    let path = path.to_str().unwrap();
    let mut ex = Proc::start("fkd-executor", &["--port", path, "--ipc-prefix", &prefix]);
    assert!(
        ex.wait_for_stderr(Duration::from_secs(5), |s| s.contains(path) && s.contains("braking")),
        "stderr should name the port and say it brakes:\n{}",
        ex.stderr()
    );
    std::thread::sleep(Duration::from_millis(500));
    assert!(ex.alive(), "the executor must not die without its port:\n{}", ex.stderr());
    ex.signal(libc::SIGINT);
    let st = ex.wait_timeout(Duration::from_secs(3)).expect("exits on SIGINT");
    assert!(st.success(), "{st:?}");
}

#[test]
fn help_and_bad_config_are_clear() {
    let out = std::process::Command::new(fkd_e2e::bin("fkd-executor")).arg("--help").output().unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("--port"));
    let cfg = fkd_e2e::temp_path("bad.toml");
    std::fs::write(&cfg, "[executor]\nrate_hz = \"fast\"\n").unwrap();
    let out = std::process::Command::new(fkd_e2e::bin("fkd-executor"))
        .args(["--port", "/dev/null", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("executor.rate_hz") && err.contains(cfg.to_str().unwrap()), "{err}");
    let _ = std::fs::remove_file(cfg);
}
