//! The process supervisor `scripts/fkd` (Python, standard library only) against the built binaries:
//! `up --sim`, a crashed executor restarted with backoff, `restart`, `logs`, `down` in order, children
//! stopped when the supervisor is killed, configuration errors. See tests/supervisor_test.py.

use std::process::Command;

#[test]
fn the_supervisor_starts_restarts_and_stops_the_processes() {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/supervisor_test.py");
    let sim = fkd_e2e::bin("fkd-sim");
    fkd_e2e::bin("fkd-executor"); // asserts that it is built next to the simulator
    let bin_dir = sim.parent().expect("the binaries' directory");
    let out = Command::new("python3")
        .arg(script)
        .env("FKD_BIN_DIR", bin_dir)
        .output()
        .expect("python3 is needed for the supervisor test (apt-get install python3)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stdout}{stderr}");
    assert!(out.status.success(), "supervisor test failed:\n{stdout}{stderr}");
    assert!(stderr.contains("\nOK"), "{stderr}");
}
