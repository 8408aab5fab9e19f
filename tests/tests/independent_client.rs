//! A VESC client written independently of the project's codec (Python, standard library only) drives
//! `fkd-sim` through its pty and decodes its replies: see tests/independent_vesc.py.

use std::process::Command;

#[test]
fn an_independent_vesc_client_moves_the_car_as_the_calibration_says() {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/independent_vesc.py");
    let sim = fkd_e2e::bin("fkd-sim");
    let out = Command::new("python3")
        .arg(script)
        .arg("--sim")
        .arg(&sim)
        .output()
        .expect("python3 is needed for the independent-client test (apt-get install python3)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "independent client failed:\n{stdout}");
    assert!(stdout.contains(" 0 failed"), "{stdout}");
}
