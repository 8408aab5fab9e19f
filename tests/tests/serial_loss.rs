//! The serial port missing at start, then lost while running (the simulated VESC is killed and restarted):
//! the executor names the port, keeps its loop (and its braking) going, and reopens the port with backoff.

use std::time::{Duration, Instant};

use fkd_common::ipc::{self, Sub};
use fkd_common::Actuation;
use fkd_e2e::{temp_path, unique_prefix, wait_for_path, Proc};

fn serial_ok_within(sub: &Sub<Actuation>, want: u8, timeout: Duration) -> Option<Actuation> {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        while let Some(a) = sub.recv().unwrap() {
            if a.serial_ok == want {
                return Some(a);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    None
}

#[test]
fn the_executor_survives_a_missing_and_a_lost_port() {
    let prefix = unique_prefix("loss");
    let link = temp_path("vesc");
    let link_s = link.to_str().unwrap().to_string();
    let node = ipc::node("e2e-serial-loss", &prefix).unwrap();
    let acts: Sub<Actuation> = Sub::new(&node, &prefix, &ipc::ACTUATION).unwrap();

    // Executor first: no port yet.
    let mut ex = Proc::start("fkd-executor", &["--port", &link_s, "--ipc-prefix", &prefix]);
    let a = serial_ok_within(&acts, 0, Duration::from_secs(5)).expect("actuation records while the port is missing");
    assert_eq!(a.mode, fkd_common::actuation_mode::BRAKE);

    // The VESC appears.
    let sim = Proc::start("fkd-sim", &["--serial-link", &link_s, "--ipc-prefix", &prefix]);
    assert!(wait_for_path(&link, Duration::from_secs(5)));
    serial_ok_within(&acts, 1, Duration::from_secs(5)).expect("the executor opens the port once it exists");

    // The VESC is unplugged (killed hard: its symlink stays behind, pointing nowhere).
    sim.signal(libc::SIGKILL);
    drop(sim);
    serial_ok_within(&acts, 0, Duration::from_secs(5)).expect("the executor notices the lost port");
    std::thread::sleep(Duration::from_millis(500));
    assert!(ex.alive(), "the executor must survive a lost port:\n{}", ex.stderr());

    // Plugged back in.
    let sim2 = Proc::start("fkd-sim", &["--serial-link", &link_s, "--ipc-prefix", &prefix]);
    serial_ok_within(&acts, 1, Duration::from_secs(6)).expect("the executor reopens the port");
    let log = ex.stderr();
    assert!(log.contains(&link_s), "the log names the port:\n{log}");
    assert!(log.contains("braking"), "the log says the car is braking:\n{log}");
    ex.signal(libc::SIGTERM);
    assert!(ex.wait_timeout(Duration::from_secs(3)).expect("exits").success());
    drop(sim2);
}
