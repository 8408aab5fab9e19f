//! `fkd-bench --quick --json` runs every part and reports every figure: finite, positive, and in relations
//! that hold whatever the machine (p99 ≥ p50, ratios consistent with their parts). No timing thresholds.
//!
//! The idle-CPU and pipeline parts start `fkd-estimator`, `fkd-optimizer` and `fkd-updater` from the same
//! target folder: build them first (`cargo build [--release] -p fkd-estimator -p fkd-optimizer -p fkd-updater
//! --bins`; `scripts/test` builds every binary).

use std::process::Command;

use fkd_tools::bench::KEYS;
use serde_json::Value;

#[test]
fn quick_run_reports_every_figure_finite_and_consistent() {
    let out =
        Command::new(env!("CARGO_BIN_EXE_fkd-bench")).args(["--quick", "--json"]).output().expect("run fkd-bench");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "fkd-bench failed: {}\n{stdout}\n{stderr}", out.status);
    let last = stdout.lines().last().unwrap_or_default();
    let m: serde_json::Map<String, Value> =
        serde_json::from_str(last).unwrap_or_else(|e| panic!("last line is not a JSON object ({e}): {last}\n{stderr}"));

    let f = |k: &str| -> f64 {
        let v = m.get(k).unwrap_or_else(|| panic!("key {k} missing: {last}"));
        let x = v.as_f64().unwrap_or_else(|| panic!("{k} is {v}, not a number\nstderr:\n{stderr}"));
        assert!(x.is_finite() && x > 0.0, "{k} = {x}");
        x
    };
    for k in KEYS {
        f(k);
    }
    for (p50, p99) in [
        ("shm_hop_p50_us", "shm_hop_p99_us"),
        ("shm_plan_hop_p50_us", "shm_plan_hop_p99_us"),
        ("udp_hop_p50_us", "udp_hop_p99_us"),
        ("uds_hop_p50_us", "uds_hop_p99_us"),
        ("follow_p50_ms", "follow_p99_ms"),
        ("bicycle_follow_p50_ms", "bicycle_follow_p99_ms"),
        ("connect_p50_ms", "connect_p99_ms"),
        ("connect_full_search_p50_ms", "connect_full_search_p99_ms"),
        ("pipeline_overhead_p50_ms", "pipeline_overhead_p99_ms"),
    ] {
        assert!(f(p99) >= f(p50), "{p99} {} < {p50} {}", f(p99), f(p50));
    }
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs());
    assert!(close(f("follow_p99_rollouts"), f("follow_p99_ms") / f("rollout41_p50_ms")));
    assert!(close(f("connect_p99_rollouts"), f("connect_p99_ms") / f("rollout41_p50_ms")));
    assert!(f("follow_mean_iterations") >= 1.0 && f("connect_mean_iterations") >= 1.0);
    // Two CPUs' worth at most: the figure is a share of one core summed over two processes.
    assert!(f("idle_cpu_percent") <= 200.0 && f("idle_cpu_percent_stat") <= 200.0);

    let machine = m.get("machine").and_then(Value::as_object).expect("machine object");
    assert!(machine.get("nproc").and_then(Value::as_u64).is_some_and(|n| n >= 1), "{machine:?}");
    assert!(machine.get("cpu_model").and_then(Value::as_str).is_some_and(|s| !s.is_empty()), "{machine:?}");
    assert!(m.get("cycles_cpu").and_then(Value::as_u64).is_some(), "cycles_cpu: {last}");
}
