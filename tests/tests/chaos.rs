//! A short fault campaign (`scripts/chaos`, issue 12): 10 seeded faults of the kinds the system survives today
//! (kill -9 and SIGSTOP of the estimator, optimizer and updater, the sensor stream paused, a pose jump, the
//! supervisor killed and started again) against the supervised live system on the simulated car, following the
//! figure 8 at 2.5 m/s, judged from the simulator's ground truth. Asserts on its `--json` line and its
//! `chaos.json`: every fault injected and recovered from, no runaway (but for the known catch-up overspeed), braking within the executor's watchdog path, no orphaned process,
//! no iceoryx2 file left, no record lost that the sequence numbers do not explain.
//!
//! Left out, because the campaign finds them unsafe today (docs/reliability.md): the executor killed or frozen
//! (the VESC holds the last command for its 1 s firmware timeout) and a rogue publisher on `queue`/`plan`.

use std::process::Command;
use std::time::Instant;

use fkd_e2e::{bin, repo, temp_path};

/// The kinds the system survives today.
const KINDS: [&str; 9] = [
    "kill-estimator",
    "kill-optimizer",
    "kill-updater",
    "stop-estimator",
    "stop-optimizer",
    "stop-updater",
    "sensor-pause",
    "sensor-jump",
    "kill-supervisor",
];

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
        .arg("--kinds")
        .arg(KINDS.join(","))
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
    // Braking within the watchdog's path (max_queue_age_s 0.3 + max_staleness_s 0.2 + two periods), a truth
    // sample and some scheduling slack on a loaded machine (measured 0.48-0.57 s); following again within a stop's longest freeze (3 s) plus a restart and the speed-up.
    if let Some(b) = j["max_brake_s"].as_f64() {
        assert!(b <= 0.65, "braked {b:.3} s after a fault: {j}");
    }
    let r = j["max_resume_s"].as_f64().expect("max_resume_s");
    assert!(r <= 8.0, "followed again only {r:.2} s after a fault: {j}");
    // No runaway, except the known one (docs/reliability.md, finding 3): restarting from rest, the optimizer's
    // eq. 7 reference makes the car catch up at up to 129 % of the requested speed (measured), which the
    // campaign's 120 % rule calls a runaway. Every other reason fails the test, and so does a faster catch-up.
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("chaos.json")).expect("chaos.json")).unwrap();
    let faults = report["faults"].as_array().expect("faults");
    assert_eq!(faults.len(), 10);
    for f in faults {
        let why: Vec<&str> =
            f["runaway_why"].as_array().expect("runaway_why").iter().filter_map(|w| w.as_str()).collect();
        let other: Vec<&&str> = why.iter().filter(|w| !w.starts_with("speed ")).collect();
        assert!(other.is_empty(), "fault {} ({}): runaway: {why:?}\n{f}", f["n"], f["kind"]);
        let v = f["max_speed"].as_f64().expect("max_speed");
        assert!(v <= 1.4 * 2.5, "fault {} ({}): {v:.2} m/s for a 2.5 m/s task\n{f}", f["n"], f["kind"]);
    }
    assert!(std::fs::read_to_string(out_dir.join("summary.md")).expect("summary.md").contains("| kind |"));
    // Exit 1 means a runaway (checked above) or something left behind (asserted above); anything else fails.
    let runaways = j["runaways"].as_u64().unwrap_or(0);
    assert!(
        out.status.code() == Some(0) || (out.status.code() == Some(1) && runaways > 0),
        "scripts/chaos exited {:?}",
        out.status
    );
    let _ = std::fs::remove_dir_all(out_dir);
}
