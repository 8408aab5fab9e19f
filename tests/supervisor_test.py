#!/usr/bin/env python3
"""End-to-end tests of the process supervisor scripts/fkd (standard library only).

Runs the built binaries from $FKD_BIN_DIR (default: <repo>/target/debug) with the simulated car, each test
in its own run dir under /tmp and with its own --ipc-prefix. The override config starts only the executor
(next to the simulator), so the estimator is not needed.

    FKD_BIN_DIR=target/debug python3 tests/supervisor_test.py
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import unittest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FKD = os.path.join(REPO, "scripts", "fkd")
BIN_DIR = os.path.abspath(os.environ.get("FKD_BIN_DIR") or os.path.join(REPO, "target", "debug"))
BACKOFF_MIN_S = 0.5

_counter = 0


def pid_alive(pid):
    """Exists and is not a zombie (an orphan may stay a zombie where pid 1 does not reap)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
        return stat[stat.rindex(")") + 2] not in "ZX"
    except (OSError, ValueError, IndexError):
        return False


def wait_until(cond, timeout, step=0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(step)
    return cond()


class SupervisorTest(unittest.TestCase):
    def setUp(self):
        global _counter
        _counter += 1
        self.run_dir = tempfile.mkdtemp(prefix=f"fkd_sup_{os.getpid()}_{_counter}_", dir="/tmp")
        self.prefix = f"suptest_{os.getpid()}_{_counter}"
        self.override = self.write_config(
            "override.toml",
            f'[supervisor]\nprocesses = ["executor"]\nrestart_backoff_min_s = {BACKOFF_MIN_S}\nstop_timeout_s = 3.0\n',
        )
        self.pids = set()

    def tearDown(self):
        # Whatever happened, leave nothing running.
        self.fkd("down", check=False)
        for pid in self.pids:
            if pid_alive(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        shutil.rmtree(self.run_dir, ignore_errors=True)

    def write_config(self, name, text):
        path = os.path.join(self.run_dir, name)
        with open(path, "w") as f:
            f.write(text)
        return path

    def fkd(self, *args, check=True, timeout=30):
        argv = [sys.executable, FKD, *args]
        if args[0] in ("up", "status", "restart", "logs", "down"):
            argv += ["--run-dir", self.run_dir]
        r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
        if check:
            self.assertEqual(r.returncode, 0, f"fkd {' '.join(args)} failed ({r.returncode}):\n{r.stdout}{r.stderr}")
        return r

    def up(self, *extra):
        r = self.fkd("up", "--sim", "--config", self.override, "--ipc-prefix", self.prefix, "--bin-dir", BIN_DIR,
                     *extra)
        st = self.state()
        self.pids.add(st["supervisor"]["pid"])
        self.pids.update(p["pid"] for p in st["processes"] if p["pid"])
        return r

    def state(self):
        r = self.fkd("status", "--json")
        return json.loads(r.stdout)

    def procs(self):
        return {p["name"]: p for p in self.state()["processes"]}

    def log(self, name):
        with open(os.path.join(self.run_dir, "logs", f"{name}.log")) as f:
            return f.read()

    # ------------------------------------------------------------------------------------------------------

    def test_up_crash_restart_logs_down(self):
        r = self.up()
        self.assertIn("started sim (pid", r.stdout)
        self.assertIn("started executor (pid", r.stdout)

        # status shows both running
        p = self.procs()
        self.assertEqual(list(p), ["sim", "executor"])
        for name in ("sim", "executor"):
            self.assertEqual(p[name]["state"], "running", p[name])
            self.assertTrue(pid_alive(p[name]["pid"]), p[name])
        text = self.fkd("status").stdout
        self.assertRegex(text, r"(?m)^sim\s+%d\s+running\s+0\s" % p["sim"]["pid"])
        self.assertRegex(text, r"(?m)^executor\s+%d\s+running\s+0\s" % p["executor"]["pid"])
        self.assertIn(os.path.join(self.run_dir, "logs", "executor.log"), text)
        sim_pid, ex_pid = p["sim"]["pid"], p["executor"]["pid"]
        self.assertTrue(wait_until(lambda: "fkd-executor: driving" in self.log("executor"), 5), self.log("executor"))

        # kill -9 of the executor: restarted within the backoff + 2 s, the restart counted, the sim untouched
        os.kill(ex_pid, signal.SIGKILL)
        t0 = time.monotonic()

        def restarted():
            e = self.procs()["executor"]
            return e if e["state"] == "running" and e["pid"] not in (None, ex_pid) else None

        e = wait_until(restarted, BACKOFF_MIN_S + 2.0)
        self.assertTrue(e, f"executor not restarted within {BACKOFF_MIN_S + 2.0} s: {self.procs()['executor']}")
        took = time.monotonic() - t0
        self.assertLessEqual(took, BACKOFF_MIN_S + 2.0)
        self.assertEqual(e["restarts"], 1)
        self.assertIn("killed by SIGKILL", e["last_exit"]["status"])
        self.assertFalse(pid_alive(ex_pid))
        ex_pid2 = e["pid"]
        self.pids.add(ex_pid2)
        self.assertRegex(self.fkd("status").stdout, r"(?m)^executor\s+%d\s+running\s+1\s" % ex_pid2)
        self.assertEqual(self.procs()["sim"]["pid"], sim_pid)
        self.assertTrue(pid_alive(sim_pid))

        # restart executor: a new pid, the sim keeps its own
        r = self.fkd("restart", "executor")
        self.assertIn("SIGTERM", r.stdout)
        p = self.procs()
        ex_pid3 = p["executor"]["pid"]
        self.pids.add(ex_pid3)
        self.assertNotIn(ex_pid3, (ex_pid, ex_pid2))
        self.assertEqual(p["executor"]["state"], "running")
        self.assertEqual(p["executor"]["restarts"], 2)
        self.assertFalse(pid_alive(ex_pid2))
        self.assertEqual(p["sim"]["pid"], sim_pid)
        self.assertEqual(p["sim"]["restarts"], 0)
        self.assertTrue(pid_alive(sim_pid))

        # restart of an unknown name lists the valid ones
        r = self.fkd("restart", "nosuchproc", check=False)
        self.assertNotEqual(r.returncode, 0)
        self.assertIn("nosuchproc", r.stderr)
        self.assertIn("sim, executor", r.stderr)

        # logs: the executor's start line, one marker line per start
        self.assertTrue(wait_until(lambda: self.log("executor").count("fkd-executor: driving") >= 3, 5))
        r = self.fkd("logs", "executor")
        self.assertIn("fkd-executor: driving", r.stdout)
        markers = [line for line in r.stdout.splitlines() if line.startswith("==== ")]
        self.assertEqual(len(markers), 4, markers)  # three starts and the note on the crash
        self.assertEqual(r.stdout.count("starting executor"), 3)
        self.assertIn("exited on its own: killed by SIGKILL", r.stdout)
        self.assertIn(f"starting executor (pid {ex_pid3})", r.stdout)
        r = self.fkd("logs", "executor", "-n", "1")
        self.assertEqual(len(r.stdout.splitlines()), 1)
        r = self.fkd("logs", "nosuchproc", check=False)
        self.assertNotEqual(r.returncode, 0)
        self.assertIn("executor", r.stderr)

        # down: the executor first, then the sim; nothing left; the executor braked; status exits 3
        sup_pid = self.state()["supervisor"]["pid"]
        r = self.fkd("down")
        out = r.stdout
        self.assertIn(f"stopping executor (pid {ex_pid3}): SIGTERM", out)
        self.assertIn(f"stopping sim (pid {sim_pid}): SIGTERM", out)
        self.assertLess(out.index("stopping executor"), out.index("stopping sim"))
        for pid in (sim_pid, ex_pid, ex_pid2, ex_pid3, sup_pid):
            self.assertFalse(pid_alive(pid), f"pid {pid} still alive after down:\n{out}")
        lines = [line for line in self.log("executor").splitlines() if line.strip()]
        self.assertIn("fkd-executor: stopped: braked", lines[-1])
        r = self.fkd("status", check=False)
        self.assertEqual(r.returncode, 3, r.stdout + r.stderr)
        self.assertIn("no supervisor", r.stdout)
        self.assertFalse(os.path.lexists(os.path.join(self.run_dir, "vesc")))  # the sim removed its link
        r = self.fkd("down")
        self.assertIn("nothing to stop", r.stdout)

    def test_children_get_sigterm_when_the_supervisor_is_killed(self):
        self.up()
        st = self.state()
        pids = {p["name"]: p["pid"] for p in st["processes"]}
        self.assertTrue(wait_until(lambda: "fkd-executor: driving" in self.log("executor"), 5))
        r = self.fkd("up", "--sim", "--config", self.override, "--ipc-prefix", self.prefix + "x", check=False)
        self.assertNotEqual(r.returncode, 0)
        self.assertIn("already running", r.stderr)
        os.kill(st["supervisor"]["pid"], signal.SIGKILL)
        gone = wait_until(lambda: not any(pid_alive(p) for p in pids.values()), 5)
        self.assertTrue(gone, f"still alive after the supervisor was killed: {pids}")
        lines = [line for line in self.log("executor").splitlines() if line.strip()]
        self.assertIn("fkd-executor: stopped: braked", lines[-1])
        r = self.fkd("status", check=False)
        self.assertEqual(r.returncode, 3)
        self.assertIn("went away", r.stdout)
        self.assertEqual(self.fkd("down").returncode, 0)

    def test_config_errors(self):
        bad = self.write_config("bad.toml", "[supervisor]\nrestart_backof_min_s = 1.0\n")
        r = self.fkd("up", "--sim", "--config", bad, "--ipc-prefix", self.prefix, "--bin-dir", BIN_DIR, check=False)
        self.assertNotEqual(r.returncode, 0)
        self.assertIn("supervisor.restart_backof_min_s", r.stderr)
        self.assertIn(bad, r.stderr)

        unknown = self.write_config("unknown.toml", '[supervisor]\nprocesses = ["executor", "teleporter"]\n')
        r = self.fkd("up", "--sim", "--config", unknown, "--ipc-prefix", self.prefix, "--bin-dir", BIN_DIR,
                     check=False)
        self.assertNotEqual(r.returncode, 0)
        self.assertIn("'teleporter'", r.stderr)

        wrong = self.write_config("wrong.toml", '[supervisor]\nstop_timeout_s = "soon"\n')
        r = self.fkd("up", "--config", wrong, "--bin-dir", BIN_DIR, check=False)
        self.assertNotEqual(r.returncode, 0)
        self.assertIn("supervisor.stop_timeout_s", r.stderr)
        self.assertIn(wrong, r.stderr)

        empty = tempfile.mkdtemp(dir=self.run_dir)
        r = self.fkd("up", "--sim", "--config", self.override, "--ipc-prefix", self.prefix, "--bin-dir", empty,
                     check=False)
        self.assertNotEqual(r.returncode, 0)
        self.assertIn(os.path.join(empty, "fkd-sim"), r.stderr)

        r = self.fkd("status", check=False)
        self.assertEqual(r.returncode, 3)  # nothing was started
        r = self.fkd("restart", "executor", check=False)
        self.assertEqual(r.returncode, 3)

    def test_help(self):
        for cmd in ([], ["up"], ["status"], ["restart"], ["logs"], ["down"]):
            r = subprocess.run([sys.executable, FKD, *cmd, "--help"], capture_output=True, text=True, timeout=10)
            self.assertEqual(r.returncode, 0, r.stderr)
            self.assertIn("usage: fkd", r.stdout)


if __name__ == "__main__":
    unittest.main(verbosity=2)
