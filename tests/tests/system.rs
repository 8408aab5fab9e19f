//! The system under the supervisor: `scripts/fkd up --sim`, the random teleop driving, the recorder and the
//! monitor watching. The monitor reports every running hop at its nominal rate; a `kill -9` of the estimator
//! is restarted by the supervisor, the state stream resumes within 2 s and the executor braked in between;
//! a recorder killed with SIGKILL leaves a file that exports cleanly up to the kill.

use std::process::Command;
use std::time::{Duration, Instant};

use fkd_common::actuation_mode::BRAKE;
use fkd_common::clock::MonotonicClock;
use fkd_common::estimate_flags::VALID;
use fkd_common::ipc::{self, Sub};
use fkd_common::{Actuation, StateEstimate};
use fkd_e2e::{bin, temp_path, Proc, Supervised};

#[test]
fn supervised_system_survives_a_killed_estimator_and_a_killed_recorder() {
    let cfg = temp_path("sys.toml");
    std::fs::write(&cfg, "[supervisor]\nprocesses = [\"estimator\", \"executor\"]\nrestart_backoff_min_s = 1.0\n")
        .unwrap();
    let sys = Supervised::up("sys", &cfg);
    let prefix = sys.prefix.clone();

    let node = ipc::node("e2e-system", &prefix).unwrap();
    let states: Sub<StateEstimate> = Sub::new(&node, &prefix, &ipc::STATE).unwrap();
    let acts: Sub<Actuation> = Sub::new(&node, &prefix, &ipc::ACTUATION).unwrap();
    let log = temp_path("sys.fkdlog");
    let log_s = log.to_str().unwrap().to_string();
    let mut rec = Proc::start("fkd-record", &["record", "--out", &log_s, "--ipc-prefix", &prefix]);
    let teleop = Proc::start("fkd-teleop", &["--random", "--ipc-prefix", &prefix]);

    // 1. The monitor sees every running hop at its nominal rate.
    let mon = Command::new(bin("fkd-monitor"))
        .args(["--json", "--ipc-prefix", &prefix, "--duration", "7.5", "--window", "5"])
        .output()
        .unwrap();
    assert!(mon.status.success(), "{}", String::from_utf8_lossy(&mon.stderr));
    let last =
        String::from_utf8_lossy(&mon.stdout).lines().last().map(str::to_string).expect("monitor printed reports");
    let report: serde_json::Value = serde_json::from_str(&last).unwrap();
    eprintln!("monitor: {last}");
    for hop in report["hops"].as_array().unwrap() {
        let name = hop["name"].as_str().unwrap();
        let Some(nominal) = hop["nominal_hz"].as_f64() else { continue };
        let rate = hop["rate_hz"].as_f64().unwrap();
        assert!((rate - nominal).abs() <= 0.05 * nominal, "hop {name}: {rate:.2} Hz, nominal {nominal} Hz");
        eprintln!(
            "hop {name}: {rate:.2} Hz, latency p50 {} ms, p99 {} ms, max {} ms",
            hop["latency_ms"]["p50"], hop["latency_ms"]["p99"], hop["latency_ms"]["max"]
        );
    }
    assert_eq!(report["executor"]["watchdog"], "drive", "teleop drives: {}", report["executor"]);
    let alive: Vec<&str> = report["nodes_alive"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    for n in ["fkd-sim", "fkd-estimator", "fkd-executor", "fkd-teleop", "fkd-record"] {
        assert!(alive.contains(&n), "{n} not among the live nodes {alive:?}");
    }

    // 2. kill -9 the estimator.
    while states.recv().unwrap().is_some() {}
    while acts.recv().unwrap().is_some() {}
    let old = sys.pid_of("estimator");
    // SAFETY: kill(2) of a process this test's supervisor started.
    unsafe { libc::kill(old, libc::SIGKILL) };
    let t_kill = MonotonicClock::now();
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut resumed = None;
    let mut braked_at = None;
    while Instant::now() < deadline && resumed.is_none() {
        while let Some(a) = acts.recv().unwrap() {
            if a.mode == BRAKE && a.t_ns > t_kill && braked_at.is_none() {
                braked_at = Some(a.t_ns);
            }
        }
        while let Some(s) = states.recv().unwrap() {
            // A new estimator's estimates: published after the kill, valid.
            if s.t_pub_ns > t_kill && s.flags & VALID != 0 {
                resumed = Some(s.t_pub_ns);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let resumed = resumed.expect("state stream resumed");
    let gap = (resumed - t_kill) as f64 * 1e-9;
    eprintln!("estimator killed: state resumed after {gap:.3} s");
    assert!(gap <= 2.0, "state stream resumed after {gap:.3} s");
    let braked = braked_at.expect("the executor braked between the kill and the resumed state stream");
    assert!(braked < resumed, "braked at {braked}, state resumed at {resumed}");
    eprintln!("executor braked {:.3} s after the kill", (braked - t_kill) as f64 * 1e-9);
    assert_ne!(sys.pid_of("estimator"), old, "a new estimator process");

    // 3. SIGKILL the recorder halfway; its file exports cleanly up to the kill.
    std::thread::sleep(Duration::from_secs(2));
    rec.signal(libc::SIGKILL);
    rec.wait_timeout(Duration::from_secs(2)).expect("recorder gone");
    drop(teleop);
    let out_dir = temp_path("export");
    let ex =
        Command::new(bin("fkd-record")).args(["export", &log_s, "--out", out_dir.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&ex.stderr);
    eprintln!("{err}");
    assert!(ex.status.success(), "export of a killed recording failed:\n{err}");
    let sensor = std::fs::read_to_string(out_dir.join("sensor.csv")).unwrap();
    let rows = sensor.lines().count() - 1;
    assert!(rows > 200 * 10, "only {rows} sensor rows for ~12 s of recording");
    for l in sensor.lines().skip(1) {
        assert_eq!(l.split(',').count(), 9, "malformed row {l:?}");
    }
    let _ = std::fs::remove_dir_all(out_dir);
    let _ = std::fs::remove_file(log);
    let _ = std::fs::remove_file(cfg);
}
