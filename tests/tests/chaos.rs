//! A short fault campaign (`scripts/chaos`, issue 12): 10 seeded faults of every kind (`--kinds all`: kill -9
//! and SIGSTOP of each of the four processes, the sensor stream paused, stale, future-dated or jumping, the
//! serial link unplugged, a rogue publisher on `queue` or `plan`, the supervisor killed and started again)
//! against the supervised live system on the simulated car, following the figure 8 at 2.5 m/s, judged from
//! the simulator's ground truth. Asserts on its `--json` line and its `chaos.json`: every fault injected and
//! recovered from, no runaway, braking within the executor's watchdog path, no orphaned process, no
//! iceoryx2 file left, no record lost that the sequence numbers do not explain.

use std::process::Command;
use std::time::Instant;

use fkd_e2e::{bin, repo, temp_path};

#[test]
fn a_short_chaos_campaign_has_no_runaway_and_leaves_nothing_behind() {
    let bin_dir = bin("fkd-sim").parent().expect("the binaries' directory").to_path_buf();
    for b in ["fkd-estimator", "fkd-optimizer", "fkd-updater", "fkd-executor", "fkd-record", "fkd-rogue"] {
        bin(b); // asserts that each is built next to the simulator
    }
    let out_dir = temp_path("chaos");
    let t0 = Instant::now();
    let out = Command::new("python3")
        .arg(repo().join("scripts/chaos"))
        .args(["--faults", "10", "--seed", "3", "--json", "--recover-timeout", "20"])
        .args(["--kinds", "all"])
        .arg("--out")
        .arg(&out_dir)
        .arg("--bin-dir")
        .arg(&bin_dir)
        .output()
        .expect("python3 is needed for scripts/chaos (apt-get install python3)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stdout}{stderr}\nscripts/chaos took {:.1} s", t0.elapsed().as_secs_f64());
    let last = stdout.lines().last().unwrap_or_default();
    let j: serde_json::Value =
        serde_json::from_str(last).unwrap_or_else(|e| panic!("the last line is not JSON ({e}): {last:?}\n{stderr}"));
    assert_eq!(j["aborted"], serde_json::Value::Null, "{j}");
    assert_eq!(j["faults"], 10, "{j}");
    let kinds: u64 = j["kinds"].as_object().expect("kinds").values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(kinds, 10, "{j}");
    assert_eq!(j["not_recovered"], 0, "{j}");
    assert_eq!(j["orphans"], 0, "{j}");
    assert_eq!(j["shm_left"], 0, "{j}");
    assert_eq!(j["lost_records"], 0, "{j}");
    // Braking within the watchdog's path (a queue older than twice its producer's interval, at least 0.1 s,
    // then the next period), the truth's 50 ms onset window and some scheduling slack on a loaded machine
    // (measured at most 0.20 s in 100 faults); the VESC's timeout (0.25 s) catches the executor and serial faults.
    if let Some(b) = j["max_brake_s_non_executor"].as_f64() {
        assert!(b <= 0.45, "braked {b:.3} s after a fault: {j}");
    }
    // Following again within a stop's longest freeze (3 s) plus a restart and the speed-up.
    let r = j["max_resume_s"].as_f64().expect("max_resume_s");
    assert!(r <= 8.0, "followed again only {r:.2} s after a fault: {j}");
    // And counted from when the process, stream or link was back (the issue asks 1.5 s of the 100-fault
    // campaign, measured 1.04-1.21 s there): twice that for a loaded test machine.
    let b = j["max_resume_after_back_s"].as_f64().expect("max_resume_after_back_s");
    assert!(b <= 3.0, "followed again only {b:.2} s after the fault's cause was back: {j}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("chaos.json")).expect("chaos.json")).unwrap();
    let faults = report["faults"].as_array().expect("faults");
    assert_eq!(faults.len(), 10);
    for f in faults {
        assert_eq!(f["runaway"], false, "fault {} ({}): runaway: {}\n{f}", f["n"], f["kind"], f["runaway_why"]);
    }
    assert!(std::fs::read_to_string(out_dir.join("summary.md")).expect("summary.md").contains("| kind |"));
    assert_eq!(j["runaways"], 0, "{j}");
    assert_eq!(out.status.code(), Some(0), "scripts/chaos exited {:?}", out.status);
    let _ = std::fs::remove_dir_all(out_dir);
}
