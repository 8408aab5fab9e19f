//! A pose source in another language: tools/python/fkd_sensor.py (PyPI `iceoryx2` with ctypes structures of
//! the Rust layout and type name) publishes on `<prefix>/sensor`, and the Rust estimator takes its samples:
//! its state estimates carry the Python samples' sequence numbers and poses.

use std::process::Command;
use std::time::{Duration, Instant};

use fkd_common::estimate_flags::VALID;
use fkd_common::ipc::{self, Sub};
use fkd_common::StateEstimate;
use fkd_e2e::{repo, unique_prefix, Proc};

#[test]
fn the_estimator_takes_the_python_publishers_samples() {
    let python = repo().join(".venv/bin/python3");
    assert!(python.is_file(), "this test needs {} with `iceoryx2`: run scripts/setup", python.display());
    let prefix = unique_prefix("pysensor");
    let est = Proc::start("fkd-estimator", &["--ipc-prefix", &prefix]);
    assert!(est.wait_for_stderr(Duration::from_secs(10), |e| e.contains("->")), "estimator: {}", est.stderr());
    let node = ipc::node("python-sensor-test", &prefix).unwrap();
    let states: Sub<StateEstimate> = Sub::observer(&node, &prefix, &ipc::STATE).unwrap();

    // 2 s at 200 Hz along x at 1 m/s: sample n is at x = n * 0.005 m.
    let out = Command::new(&python)
        .arg(repo().join("tools/python/fkd_sensor.py"))
        .args(["--prefix", &prefix, "--rate", "200", "--duration", "2", "--speed", "1.0"])
        .output()
        .unwrap();
    assert!(out.status.success(), "fkd_sensor.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("published 400 samples"));

    let mut got = Vec::new();
    let end = Instant::now() + Duration::from_secs(2);
    while Instant::now() < end {
        while let Some(e) = states.recv().unwrap() {
            if e.flags & VALID != 0 {
                got.push(e);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(got.len() >= 380, "{} valid estimates of 400 samples; estimator: {}", got.len(), est.stderr());
    for e in &got {
        let x = e.src_seq as f64 * 0.005;
        assert!((e.state.x - x).abs() < 1e-9, "estimate from sample {}: x {} (expected {x})", e.src_seq, e.state.x);
        assert!((e.state.vx - 1.0).abs() < 1e-9 && e.state.y == 0.0 && e.state.theta == 0.0, "{e:?}");
    }
    // In order, from the start of the stream to its end.
    assert!(got.windows(2).all(|w| w[1].src_seq > w[0].src_seq));
    assert!(got.last().unwrap().src_seq >= 390);
}
