#!/usr/bin/env python3
"""An independent VESC client (standard library only; none of the project's codec) against fkd-sim.

It frames commands itself, writes them into the simulator's pseudo-terminal like a real VESC client would,
decodes the replies with its own decoder, and checks the simulated car moves as the calibration says
(ERPM = 5356 v + 180, servo = -0.9015 delta + 0.5, wheelbase 0.324 m) by reading --truth-csv.

usage: independent_vesc.py --sim PATH/TO/fkd-sim [--keep DIR]
"""
import argparse
import csv
import math
import os
import select
import struct
import subprocess
import sys
import tempfile
import termios
import time
import tty

ERPM_PER_MPS, ERPM_OFFSET = 5356.0, 180.0
SERVO_PER_RAD, SERVO_OFFSET = -0.9015, 0.5
WHEELBASE = 0.324


def crc16_xmodem(data: bytes) -> int:
    crc = 0
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def frame(payload: bytes) -> bytes:
    assert 0 < len(payload) <= 255
    return bytes([2, len(payload)]) + payload + struct.pack(">H", crc16_xmodem(payload)) + b"\x03"


def set_rpm(erpm: float) -> bytes:
    return frame(struct.pack(">Bi", 8, int(round(erpm))))


def set_servo(pos: float) -> bytes:
    return frame(struct.pack(">Bh", 12, int(round(pos * 1000))))


GET_VALUES = frame(b"\x04")
FW_VERSION = frame(b"\x00")


def unframe(buf: bytearray):
    """Yields payloads of complete valid frames in buf (consumed), skipping garbage."""
    while True:
        while buf and buf[0] != 2:
            del buf[0]
        if len(buf) < 2:
            return
        n = buf[1]
        if len(buf) < n + 5:
            return
        payload, crc, end = bytes(buf[2:2 + n]), struct.unpack(">H", buf[2 + n:4 + n])[0], buf[4 + n]
        if end == 3 and crc == crc16_xmodem(payload):
            del buf[:n + 5]
            yield payload
        else:
            del buf[0]


def parse_values(p: bytes) -> dict:
    # COMM_GET_VALUES: temp_fet i16/10, temp_motor i16/10, 4 x i32/100 currents, duty i16/1000, rpm i32,
    # v_in i16/10, 4 x i32/1e4 (Ah, Wh), tachometer i32, tachometer_abs i32, fault u8
    (cmd, t_fet, t_mot, i_mot, i_in, i_d, i_q, duty, rpm, v_in, ah, ahc, wh, whc, tach, tach_abs, fault) = \
        struct.unpack(">BhhiiiihihiiiiiiB", p[:54])
    assert cmd == 4
    return {"rpm": rpm, "duty": duty / 1000.0, "v_in": v_in / 10.0, "motor_current": i_mot / 100.0,
            "tachometer": tach, "fault": fault}


class Port:
    def __init__(self, path):
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd, termios.TCSANOW)
        self.buf = bytearray()

    def send(self, data: bytes):
        os.write(self.fd, data)

    def request(self, data: bytes, cmd: int, timeout=1.0) -> bytes:
        self.send(data)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            r, _, _ = select.select([self.fd], [], [], 0.05)
            if r:
                self.buf += os.read(self.fd, 4096)
                for p in unframe(self.buf):
                    if p[0] == cmd:
                        return p
        raise AssertionError(f"no reply to command {cmd} within {timeout} s")


def read_truth(path):
    with open(path) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def drive(port, erpm, servo, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        port.send(set_rpm(erpm) + set_servo(servo))
        time.sleep(0.05)


def window(rows, t0, t1):
    return [r for r in rows if t0 <= r["t"] <= t1]


def mean(xs):
    return sum(xs) / len(xs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim", required=True)
    args = ap.parse_args()
    work = tempfile.mkdtemp(prefix="fkd_indep_")
    link, truth = os.path.join(work, "vesc"), os.path.join(work, "truth.csv")
    # A stock VESC: the firmware's factory command timeout (1 s, then the motor released), not the 0.25 s and
    # 20 A brake config/default.toml gives the simulated car (what the README says to set on a real one).
    stock = os.path.join(work, "stock_vesc.toml")
    with open(stock, "w") as f:
        f.write("[sim]\ncommand_timeout_s = 1.0\ntimeout_brake_current_a = 0.0\n")
    sim = subprocess.Popen([args.sim, "--serial-link", link, "--truth-csv", truth, "--config", stock,
                            "--ipc-prefix", f"indep_{os.getpid()}"], stderr=subprocess.PIPE)
    passed, failed = 0, 0
    try:
        for _ in range(200):
            if os.path.exists(link):
                break
            time.sleep(0.05)
        port = Port(link)

        def check(name, cond, detail):
            nonlocal passed, failed
            print(f"{'ok  ' if cond else 'FAIL'} {name}: {detail}")
            if cond:
                passed += 1
            else:
                failed += 1

        fw = port.request(FW_VERSION, 0)
        name = fw[3:].split(b"\x00")[0].decode()
        check("FW_VERSION", fw[1] >= 1 and name == "FKD_SIM", f"firmware {fw[1]}.{fw[2]}, hardware {name!r}")

        # Straight at 2 m/s.
        v = 2.0
        t0 = time.clock_gettime(time.CLOCK_MONOTONIC)
        drive(port, ERPM_PER_MPS * v + ERPM_OFFSET, SERVO_OFFSET, 4.0)
        vals = parse_values(port.request(GET_VALUES, 4))
        time.sleep(0.3)
        rows = window(read_truth(truth), t0 + 3.0, t0 + 4.0)
        vx = mean([r["vx"] for r in rows])
        check("SET_RPM speed", abs(vx - v) < 0.02 * v, f"commanded {v} m/s through the calibration, drove {vx:.4f} m/s")
        expected_rpm = ERPM_PER_MPS * v + ERPM_OFFSET
        check("GET_VALUES rpm", abs(vals["rpm"] - expected_rpm) < 0.02 * expected_rpm,
              f"reported {vals['rpm']} ERPM, expected {expected_rpm:.0f}; v_in {vals['v_in']} V, tach {vals['tachometer']}")
        heading = [r["theta"] for r in rows]
        check("straight", max(heading) - min(heading) < 0.01, f"heading spread {max(heading) - min(heading):.5f} rad")

        # Turning at 1 m/s with delta = 0.2 rad: curvature tan(delta) / L at the rear axle.
        v, delta = 1.0, 0.2
        t0 = time.clock_gettime(time.CLOCK_MONOTONIC)
        drive(port, ERPM_PER_MPS * v + ERPM_OFFSET, SERVO_PER_RAD * delta + SERVO_OFFSET, 5.0)
        t_stop = time.clock_gettime(time.CLOCK_MONOTONIC) - 0.05  # the last command went out then
        time.sleep(0.3)
        rows = window(read_truth(truth), t0 + 3.0, t0 + 5.0)
        kappa = mean([r["omega"] / r["vx"] for r in rows])
        expected_kappa = math.tan(delta) / WHEELBASE
        check("SET_SERVO_POS curvature", abs(kappa - expected_kappa) < 0.03 * expected_kappa,
              f"curvature {kappa:.4f} 1/m, expected tan(delta)/L = {expected_kappa:.4f}")
        steer = mean([r["steer"] for r in rows])
        check("steering angle", abs(steer - delta) < 0.005, f"{steer:.4f} rad for {delta} rad")

        # Silence: the firmware timeout (1 s) releases the motor; the car coasts down.
        time.sleep(3.5)
        rows = read_truth(truth)
        before = mean([r["vx"] for r in window(rows, t_stop + 0.6, t_stop + 0.9)])
        after = mean([r["vx"] for r in window(rows, t_stop + 3.0, t_stop + 3.3)])
        check("command timeout", before > 0.9 and after < 0.5 * before,
              f"speed {before:.3f} m/s 0.6-0.9 s after the last command (still driven), {after:.3f} m/s at 3 s (coasting)")
    finally:
        sim.terminate()
        try:
            sim.wait(timeout=5)
        except subprocess.TimeoutExpired:
            sim.kill()
    print(f"independent VESC client: {passed} passed, {failed} failed")
    return 0 if failed == 0 and passed > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
