//! `fkd-calibrate` recovers the simulated car's true ERPM and servo maps (`[sim.esc]`, `[sim.servo]`) from
//! constant-control runs driven with a deliberately wrong `[calibration]`, within 3 %.

use std::process::Command;

use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::record::{Header, Writer};
use fkd_common::Control;
use fkd_tools::lockstep::{Driver, Lockstep};

const WRONG: &str =
    "[calibration]\nerpm_per_mps = 4800.0\nerpm_offset = 400.0\nservo_per_rad = -1.0\nservo_offset = 0.53\n";

/// The runs of docs/calibration.md: speeds straight ahead, then turn rates at 1 m/s, 5 s each.
const STEPS: [(f64, f64); 7] = [(1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (1.0, -0.8), (1.0, -0.4), (1.0, 0.4), (1.0, 0.8)];

fn within(what: &str, got: f64, truth: f64, rel: f64) {
    assert!(
        ((got - truth) / truth).abs() <= rel,
        "{what}: estimated {got}, true {truth} (more than {}% off)",
        rel * 100.0
    );
}

#[test]
fn a_wrong_calibration_is_recovered_within_3_percent() {
    let mut cfg = ConfigFile::builtin();
    cfg.apply_str(WRONG, "the test's wrong calibration").unwrap();
    let dir = std::env::temp_dir().join(format!("fkd_calibrate_test_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("steps.fkdlog");
    let start = 1_000_000_000;
    let header = Header::new("calibrate test".into(), "t".into(), cfg.to_toml(), start);
    let mut w = Writer::create(&file, &header).unwrap();
    let driver = Driver::Constant { control: None, slots: 10, seq: 0 };
    let mut sys = Lockstep::with_driver(&cfg, start, driver).unwrap();
    for (v, omega) in STEPS {
        if let Driver::Constant { control, .. } = sys.driver_mut() {
            *control = Some(Control { v, omega });
        }
        sys.run(5.0, &mut w).unwrap();
    }
    drop(w);

    let out_file = dir.join("calibration.toml");
    let out =
        Command::new(env!("CARGO_BIN_EXE_fkd-calibrate")).arg(&file).arg("--out").arg(&out_file).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains(&format!("{} segments", STEPS.len())), "one segment per step expected:\n{err}");
    // The printed file is a valid override of the builtin configuration.
    let mut fitted = ConfigFile::builtin();
    fitted.apply_file(&out_file).unwrap();
    let got: Calibration = fitted.section("calibration").unwrap();
    let truth = fkd_sim::SimParams::from_config(&cfg).unwrap();
    within("erpm_per_mps", got.erpm_per_mps, truth.esc.erpm_per_mps, 0.03);
    within("erpm_offset", got.erpm_offset, truth.esc.erpm_offset, 0.03);
    within("servo_per_rad", got.servo_per_rad, truth.servo.servo_per_rad, 0.03);
    within("servo_offset", got.servo_offset, truth.servo.servo_offset, 0.03);
    // And it is far from the wrong one it was driven with (the test can fail).
    let wrong: Calibration = cfg.section("calibration").unwrap();
    assert!((wrong.erpm_per_mps - got.erpm_per_mps).abs() > 300.0);
    let _ = std::fs::remove_dir_all(dir);
}
