//! Helpers for the multi-process tests: locating the built binaries, unique service prefixes, child
//! processes that are always reaped.

use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// The path of a workspace binary built in the same profile as this test. `cargo test --workspace` builds
/// `fkd-sim` and `fkd-executor` (their packages have integration tests); `scripts/test` builds every binary.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    // target/<profile>/deps/<test>-<hash> -> target/<profile>/<name>
    let dir = exe.parent().and_then(|d| d.parent()).expect("target dir");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is not built; run `cargo build --workspace --bins` (scripts/test does) before the end-to-end tests",
        path.display()
    );
    path
}

/// A service prefix no other test (or running system) uses.
pub fn unique_prefix(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!("e2e_{tag}_{}_{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// A temporary path under the system temp dir, unique to this test process.
pub fn temp_path(tag: &str) -> PathBuf {
    static N: AtomicU32 = AtomicU32::new(0);
    std::env::temp_dir().join(format!("fkd_e2e_{tag}_{}_{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed)))
}

/// A child process that is killed when dropped (a failing test never leaks processes).
pub struct Proc {
    pub name: String,
    child: Option<Child>,
    stderr_path: PathBuf,
}

impl Proc {
    /// Starts `bin(name)` with `args`; its stderr goes to a temp file (see [`Proc::stderr`]).
    pub fn start(name: &str, args: &[&str]) -> Proc {
        let stderr_path = temp_path(&format!("{name}_stderr"));
        let err = std::fs::File::create(&stderr_path).expect("stderr file");
        let child = Command::new(bin(name))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Proc { name: name.to_string(), child: Some(child), stderr_path }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().map(|c| c.id() as i32).unwrap_or(-1)
    }

    /// What the process wrote to stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// Still running?
    pub fn alive(&mut self) -> bool {
        matches!(self.child.as_mut().map(|c| c.try_wait()), Some(Ok(None)))
    }

    /// Waits up to `timeout` for the process to exit.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Some(Ok(Some(st))) = self.child.as_mut().map(|c| c.try_wait()) {
                self.child = None;
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }

    /// Waits until `cond(stderr)` holds, up to `timeout`.
    pub fn wait_for_stderr(&self, timeout: Duration, cond: impl Fn(&str) -> bool) -> bool {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if cond(&self.stderr()) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = std::fs::remove_file(&self.stderr_path);
    }
}

/// Waits until `path` exists, up to `timeout`.
pub fn wait_for_path(path: &std::path::Path, timeout: Duration) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if path.exists() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

/// The repository root.
pub fn repo() -> PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("repo root").to_path_buf()
}

/// Runs the supervisor `scripts/fkd` with `args`.
pub fn fkd(args: &[&str]) -> std::process::Output {
    Command::new(repo().join("scripts/fkd")).args(args).output().expect("scripts/fkd runs (python3)")
}

/// A system under the supervisor (`fkd up --sim` with the built binaries and the override file `config`),
/// shut down (`fkd down`) when dropped, so a failing test leaves nothing running.
pub struct Supervised {
    pub run_dir: PathBuf,
    pub prefix: String,
}

impl Supervised {
    /// Starts it; panics with the supervisor's output when `fkd up` fails.
    pub fn up(tag: &str, config: &std::path::Path) -> Self {
        let prefix = unique_prefix(tag);
        let run_dir = temp_path(&format!("{tag}run"));
        let s = Self { run_dir, prefix };
        let bin_dir = bin("fkd-sim").parent().expect("bin dir").to_str().expect("utf-8 path").to_string();
        let up = fkd(&[
            "up",
            "--sim",
            "--run-dir",
            s.run(),
            "--ipc-prefix",
            &s.prefix,
            "--bin-dir",
            &bin_dir,
            "--config",
            config.to_str().expect("utf-8 path"),
        ]);
        assert!(
            up.status.success(),
            "fkd up failed:\n{}{}",
            String::from_utf8_lossy(&up.stdout),
            String::from_utf8_lossy(&up.stderr)
        );
        s
    }

    pub fn run(&self) -> &str {
        self.run_dir.to_str().expect("utf-8 path")
    }

    /// The pid of a supervised process (`fkd status --json`).
    pub fn pid_of(&self, name: &str) -> i32 {
        let out = fkd(&["status", "--json", "--run-dir", self.run()]);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
            panic!(
                "status --json: {e}\n{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            )
        });
        let procs = v["processes"].as_array().unwrap_or_else(|| panic!("no processes in status: {v}"));
        procs
            .iter()
            .find(|p| p["name"] == name)
            .and_then(|p| p["pid"].as_i64())
            .unwrap_or_else(|| panic!("no pid of {name}: {v}")) as i32
    }

    /// A process's log so far.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.run_dir.join("logs").join(format!("{name}.log"))).unwrap_or_default()
    }

    pub fn down(&self) {
        let _ = fkd(&["down", "--run-dir", self.run()]);
    }
}

impl Drop for Supervised {
    fn drop(&mut self) {
        self.down();
    }
}
