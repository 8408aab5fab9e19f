//! Who may drive the car: the system's shared-memory services belong to the account that runs it, and a
//! second local account can neither publish controls to it nor read its streams.
//!
//! Runs the second account as `nobody` through `setpriv`, so it needs root (CI runs as root); as another
//! user it says why and checks nothing.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use fkd_common::ipc::{self, Pub, Sub};
use fkd_common::{ControlQueue, StateEstimate};
use fkd_e2e::{bin, temp_path, unique_prefix};

const NOBODY: &str = "65534";

/// `binary` copied where any account may execute it (a checkout under /root is not).
fn runnable_copy(binary: &Path, dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let to = dir.join(binary.file_name().unwrap());
    std::fs::copy(binary, &to).unwrap();
    std::fs::set_permissions(&to, std::fs::Permissions::from_mode(0o755)).unwrap();
    to
}

fn as_nobody(program: &Path, args: &[&str]) -> std::process::Output {
    Command::new("setpriv")
        .args(["--reuid", NOBODY, "--regid", NOBODY, "--clear-groups", "--"])
        .arg(program)
        .args(args)
        .env("HOME", "/tmp")
        .output()
        .expect("setpriv runs")
}

#[test]
fn a_second_account_cannot_publish_controls_or_read_the_cars_streams() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 || Command::new("setpriv").arg("--version").output().is_err() {
        eprintln!("skipped: switching to a second account (nobody) needs root and setpriv");
        return;
    }
    let prefix = unique_prefix("perm");
    let node = ipc::node("e2e-permissions", &prefix).unwrap();
    // The car's side: the executor's queue subscriber, and a state stream with a sample in its history.
    let queues: Sub<ControlQueue> = Sub::new(&node, &prefix, &ipc::QUEUE).unwrap();
    let states: Pub<StateEstimate> = Pub::new(&node, &prefix, &ipc::STATE).unwrap();
    let own: Sub<StateEstimate> = Sub::new(&node, &prefix, &ipc::STATE).unwrap();
    states.send(&StateEstimate { seq: 1, ..Default::default() }).unwrap();

    let dir = temp_path("perm_bin");
    let rogue = runnable_copy(&bin("fkd-rogue"), &dir);
    let monitor = runnable_copy(&bin("fkd-monitor"), &dir);
    // The copy runs as nobody at all (so a failure below is the services' doing, not the file system's).
    let help = as_nobody(&rogue, &["--help"]);
    assert!(help.status.success(), "nobody cannot even run {}: {help:?}", rogue.display());

    // Publishing: a wild control queue for half a second.
    let t0 = Instant::now();
    let out = as_nobody(&rogue, &["--topic", "queue", "--mode", "wild", "--duration", "0.5", "--ipc-prefix", &prefix]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "nobody published on {prefix}/queue:\n{err}");
    assert!(err.contains("fkd-rogue:") && err.contains("belongs to another account"), "the refusal says why:\n{err}");
    while t0.elapsed() < Duration::from_millis(700) {
        assert!(queues.recv().unwrap().is_none(), "a queue of nobody reached the executor's subscriber");
        std::thread::sleep(Duration::from_millis(20));
    }

    // Reading: the monitor as nobody sees nothing of the system.
    let out = as_nobody(&monitor, &["--json", "--duration", "1", "--ipc-prefix", &prefix]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success(), "nobody read {prefix}'s services:\n{stdout}");
    assert!(!stdout.contains("\"state\""), "nobody's monitor reported the state stream:\n{stdout}");

    // The owner still can.
    states.send(&StateEstimate { seq: 2, ..Default::default() }).unwrap();
    assert_eq!(own.latest().unwrap().map(|s| s.seq), Some(2));
    let _ = std::fs::remove_dir_all(&dir);
}
