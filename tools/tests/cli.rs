//! Every tool answers --help, and a bad argument or configuration key is an error that names it.
//! (Being an integration test of this package, it also makes `cargo test` build these binaries.)

use std::process::Command;

const TOOLS: [&str; 7] = [
    env!("CARGO_BIN_EXE_fkd-teleop"),
    env!("CARGO_BIN_EXE_fkd-record"),
    env!("CARGO_BIN_EXE_fkd-monitor"),
    env!("CARGO_BIN_EXE_fkd-collect-fast"),
    env!("CARGO_BIN_EXE_fkd-lockstep"),
    env!("CARGO_BIN_EXE_fkd-calibrate"),
    env!("CARGO_BIN_EXE_fkd-rogue"),
];

#[test]
fn every_tool_has_help() {
    for t in TOOLS {
        let out = Command::new(t).arg("--help").output().unwrap();
        assert!(out.status.success(), "{t} --help");
        assert!(String::from_utf8_lossy(&out.stdout).contains("Usage"), "{t}");
    }
}

#[test]
fn bad_inputs_are_named() {
    let cfg = std::env::temp_dir().join(format!("fkd_tools_cli_{}.toml", std::process::id()));
    std::fs::write(&cfg, "[teleop.random]\nv_max = 3.0\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-teleop"))
        .args(["--random", "--duration", "0.1", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("teleop.random.v_max") && err.contains(cfg.to_str().unwrap()),
        "{err}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-collect-fast"))
        .args(["--minutes", "-1", "--out", "/tmp/x"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--minutes"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-lockstep"))
        .args(["--controller", "pure-pursuit", "--path", "/nonexistent.csv", "--speed", "1", "--out", "/tmp/x"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/nonexistent.csv"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-lockstep"))
        .args(["--controller", "pure-pursuit", "--path", "p.csv", "--speed", "-1", "--out", "/tmp/x"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--speed"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-record"))
        .args(["export", "/nonexistent.fkdlog", "--out", "/tmp/x"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/nonexistent.fkdlog"), "{err}");
    let cases: [&[&str]; 2] = [&["export", "/nonexistent.fkdlog", "--mcap", "/tmp/x.mcap"], &["/nonexistent.fkdlog"]];
    for args in cases {
        let bin =
            if args[0] == "export" { env!("CARGO_BIN_EXE_fkd-record") } else { env!("CARGO_BIN_EXE_fkd-calibrate") };
        let out = Command::new(bin).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("/nonexistent.fkdlog"), "{bin}: {err}");
    }
    // export needs a target: --out DIR or --mcap FILE.
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-record")).args(["export", "/nonexistent.fkdlog"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--out") && err.contains("--mcap"), "{err}");
    // fkd-rogue: a mode that does not fit the topic, a bad duration (before it touches any service).
    for (args, named) in [
        (&["--topic", "sensor", "--mode", "nan"][..], "--topic sensor"),
        (&["--topic", "queue", "--mode", "jump"][..], "--mode jump"),
        (&["--topic", "queue", "--mode", "wild", "--duration=-1"][..], "--duration -1"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_fkd-rogue")).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(named), "fkd-rogue {args:?}: {err}");
    }
    // A bad calibration parameter is named.
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-calibrate"))
        .args(["/nonexistent.fkdlog", "--wheelbase", "0.3", "--settle", "-1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--settle -1"), "{err}");
    let _ = std::fs::remove_file(cfg);
}
