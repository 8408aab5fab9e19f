//! The live view under the supervisor: the four processes follow the figure 8 on the simulated car with the
//! shipped FKD, `fkd-viz` runs beside them, and an independent Foxglove WebSocket client
//! (tools/python/fkd_viz_client.py, PyPI `websockets`) connects with the `foxglove.sdk.v1` subprotocol (the
//! SDK's name for `foxglove.websocket.v1`), sees the advertised channels and receives messages on the pose, path, plan, scene, status and
//! monitor channels. Then `kill -9` of fkd-viz changes nothing for the car: the executor keeps driving.

use std::process::Command;
use std::time::{Duration, Instant};

use fkd_common::actuation_mode::DRIVE;
use fkd_common::ipc::{self, Sub};
use fkd_common::Actuation;
use fkd_e2e::{repo, temp_path, Supervised};

/// The port fkd-viz printed in its log ("serving ... on ws://HOST:PORT").
fn viz_url(sys: &Supervised) -> Option<String> {
    let log = sys.log("viz");
    let line = log.lines().rev().find(|l| l.contains("fkd-viz: serving"))?;
    let url = line.split_whitespace().find(|w| w.starts_with("ws://"))?;
    Some(url.to_string())
}

#[test]
fn a_foxglove_client_sees_the_pose_path_and_plan_and_killing_the_view_changes_nothing_for_the_car() {
    let python = repo().join(".venv/bin/python3");
    assert!(python.is_file(), "this test needs {} with `websockets`: run scripts/setup", python.display());
    let cfg = temp_path("viz.toml");
    std::fs::write(
        &cfg,
        format!(
            "[supervisor]\nprocesses = [\"estimator\", \"optimizer\", \"updater\", \"executor\", \"viz\"]\n\n\
             [viz]\nport = 0\n\n[task]\ncontroller = \"optim-fkd\"\nkind = \"follow\"\npath = \"{}\"\n\
             speed_mps = 1.5\nfkd_model = \"{}\"\n\n[sim]\ninitial_x = 0.0\ninitial_y = 0.0\n\
             initial_theta = 0.5235987755982988\n",
            repo().join("paths/figure8.csv").display(),
            repo().join("models/fkd.onnx").display()
        ),
    )
    .unwrap();
    let sys = Supervised::up("viz", &cfg);
    let start = Instant::now();
    let url = loop {
        if let Some(u) = viz_url(&sys) {
            break u;
        }
        assert!(start.elapsed() < Duration::from_secs(20), "fkd-viz did not start serving:\n{}", sys.log("viz"));
        std::thread::sleep(Duration::from_millis(100));
    };

    let required = "/fkd/state/pose,/fkd/path,/fkd/plan/predicted,/fkd/scene,/fkd/status,/fkd/monitor,/tf";
    let out = Command::new(&python)
        .arg(repo().join("tools/python/fkd_viz_client.py"))
        .args(["--url", &url, "--require", required, "--timeout", "30", "--json"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stderr}");
    let last = stdout.lines().last().unwrap_or_else(|| panic!("no output from the client:\n{stderr}"));
    let v: serde_json::Value = serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: {last}\n{stderr}"));
    assert!(
        out.status.success() && v["required_ok"] == true,
        "missing {}: {last}\n{stderr}\nviz log:\n{}",
        v["missing"],
        sys.log("viz")
    );
    let ch = &v["channels"];
    for (topic, schema) in [
        ("/fkd/state/pose", "foxglove.PoseInFrame"),
        ("/fkd/truth/pose", "foxglove.PoseInFrame"),
        ("/tf", "foxglove.FrameTransform"),
        ("/fkd/plan/predicted", "foxglove.PosesInFrame"),
        ("/fkd/path", "foxglove.SceneUpdate"),
        ("/fkd/scene", "foxglove.SceneUpdate"),
        ("/fkd/plan", "fkd.ControlPlan"),
        ("/fkd/actuation", "fkd.Actuation"),
    ] {
        assert_eq!(ch[topic]["schema"], schema, "channel {topic}: {ch}");
        assert_eq!(ch[topic]["encoding"], "json", "channel {topic}: {ch}");
    }
    assert!(v["server"].as_str().is_some_and(|s| s.starts_with("fkd-viz")), "server name: {}", v["server"]);
    assert_eq!(v["subprotocol"], "foxglove.sdk.v1");

    // kill -9 of the view while the car drives: the executor keeps driving, period after period.
    let node = ipc::node("e2e-viz", &sys.prefix).unwrap();
    let acts: Sub<Actuation> = Sub::new(&node, &sys.prefix, &ipc::ACTUATION).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    while acts.recv().unwrap().is_some() {}
    let viz = sys.pid_of("viz");
    // SAFETY: kill(2) of a process this test's supervisor started.
    unsafe { libc::kill(viz, libc::SIGKILL) };
    let end = Instant::now() + Duration::from_secs(3);
    let mut modes = Vec::new();
    while Instant::now() < end {
        while let Some(a) = acts.recv().unwrap() {
            modes.push(a.mode);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(modes.len() >= 50, "{} executor periods in 3 s after killing fkd-viz", modes.len());
    assert!(modes.iter().all(|&m| m == DRIVE), "the executor left DRIVE after fkd-viz was killed: {modes:?}");
    eprintln!("after kill -9 of fkd-viz: {} executor periods, all DRIVE", modes.len());
}
