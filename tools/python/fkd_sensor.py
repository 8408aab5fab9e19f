"""A pose source in Python: publishes `fkd::SensorSample` on the `<prefix>/sensor` service over iceoryx2
shared memory (PyPI `iceoryx2`, the same version as the Rust crate; scripts/setup installs it into .venv), so
the Rust estimator takes the samples as if the simulator or a tracking-camera driver had sent them.

The ctypes structures below have the memory layout of `common/src/messages.rs` (`#[repr(C)]`, pinned by the
layout tests there: State 48 bytes, SensorSample 72 bytes, both 8-aligned) and the same iceoryx2 type names;
the service is opened with the same settings as `common/src/ipc.rs` (`ipc::SENSOR`), otherwise iceoryx2
refuses to open it. Each sample is followed by a notification on the event service of the same name, which is
what wakes the estimator.

Conventions (DESIGN.md "Time, frames, units"):
- times are CLOCK_MONOTONIC nanoseconds (`time.clock_gettime_ns(time.CLOCK_MONOTONIC)`), `t_meas_ns` when
  the pose was measured, `t_pub_ns` when it is published (now);
- REP-103: x forward, y left, theta counter-clockwise [rad] in the world frame; vx, vy [m/s] in the BODY frame
  (x forward, y left), omega [rad/s];
- seq starts at 0 and grows by 1 per sample (the estimator and the monitor count gaps from it).

As a library:

    from fkd_sensor import SensorPublisher
    pub = SensorPublisher(prefix="fkd")
    pub.publish(x, y, theta, vx, vy, omega, t_meas_ns=...)   # t_meas_ns defaults to now

As a command (a test source): `python3 tools/python/fkd_sensor.py --help`.
"""
import argparse
import ctypes
import math
import sys
import time

import iceoryx2 as iox2

# ipc::SENSOR and the service settings every process shares (common/src/ipc.rs).
SENSOR_TOPIC = "sensor"
HISTORY = 0
MAX_BUFFER = 1000  # max(buffer 64, deep 1000, history 0)
MAX_PUBLISHERS = 4
MAX_SUBSCRIBERS = 16
MAX_NODES = 32


class State(ctypes.Structure):
    """`fkd::State`: x, y [m], theta [rad] in the world frame; vx, vy [m/s] in the body frame; omega [rad/s]."""

    _fields_ = [(n, ctypes.c_double) for n in ("x", "y", "theta", "vx", "vy", "omega")]

    @staticmethod
    def type_name() -> str:
        return "fkd::State"


class SensorSample(ctypes.Structure):
    """`fkd::SensorSample`."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("t_meas_ns", ctypes.c_uint64),
        ("t_pub_ns", ctypes.c_uint64),
        ("state", State),
    ]

    @staticmethod
    def type_name() -> str:
        return "fkd::SensorSample"


assert ctypes.sizeof(State) == 48 and ctypes.alignment(State) == 8
assert ctypes.sizeof(SensorSample) == 72 and ctypes.alignment(SensorSample) == 8


def now_ns() -> int:
    """CLOCK_MONOTONIC [ns], the clock of every message."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class SensorPublisher:
    """A publisher on `<prefix>/sensor` that numbers its samples."""

    def __init__(self, prefix: str = "fkd", node_name: str = "fkd-py-sensor"):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.service_name = f"{prefix}/{SENSOR_TOPIC}"
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(f"{node_name}@{prefix}"))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        try:
            self.service = (
                self.node.service_builder(iox2.ServiceName.new(self.service_name))
                .publish_subscribe(SensorSample)
                .history_size(HISTORY)
                .subscriber_max_buffer_size(MAX_BUFFER)
                .max_publishers(MAX_PUBLISHERS)
                .max_subscribers(MAX_SUBSCRIBERS)
                .max_nodes(MAX_NODES)
                .enable_safe_overflow(True)
                .open_or_create()
            )
        except Exception as e:  # iceoryx2 raises its own exception types
            raise RuntimeError(
                f"cannot open service {self.service_name!r} as fkd::SensorSample ({e!r}): a service of that name with "
                "other settings or another payload type exists (see common/src/ipc.rs)"
            ) from e
        self.publisher = self.service.publisher_builder().create()
        # The event service of the same name wakes the estimator (common/src/ipc.rs "Wake-ups"); without the
        # notification it would only see the sample at its next timeout.
        self.event = (
            self.node.service_builder(iox2.ServiceName.new(self.service_name))
            .event()
            .max_notifiers(MAX_PUBLISHERS)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
        )
        self.notifier = self.event.notifier_builder().create()
        self.seq = 0

    def publish(self, x, y, theta, vx, vy, omega, t_meas_ns=None) -> SensorSample:
        """Sends one sample; `t_meas_ns` (CLOCK_MONOTONIC) defaults to now. Returns what was sent."""
        t_pub = now_ns()
        values = (x, y, theta, vx, vy, omega)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"pose {values}: expected finite numbers")
        s = SensorSample(
            seq=self.seq,
            t_meas_ns=t_pub if t_meas_ns is None else int(t_meas_ns),
            t_pub_ns=t_pub,
            state=State(*values),
        )
        self.publisher.send_copy(s)
        self.notifier.notify()
        self.seq += 1
        return s


def main(argv=None):
    ap = argparse.ArgumentParser(
        description="Publish a synthetic pose stream on <prefix>/sensor: the car on a circle of --radius at --speed "
        "(a straight line along x with --radius 0), measured --latency before publication."
    )
    ap.add_argument("--prefix", default="fkd", help="iceoryx2 service prefix (default fkd)")
    ap.add_argument("--rate", type=float, default=200.0, help="samples per second (default 200)")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds to publish (default 5)")
    ap.add_argument("--speed", type=float, default=1.0, help="forward speed [m/s] (default 1)")
    ap.add_argument("--radius", type=float, default=0.0, help="circle radius [m], 0 for a straight line")
    ap.add_argument("--latency", type=float, default=0.005, help="measurement-to-publication delay [s]")
    a = ap.parse_args(argv)
    for name in ("rate", "duration"):
        if not (getattr(a, name) > 0 and math.isfinite(getattr(a, name))):
            ap.error(f"--{name} {getattr(a, name)}: expected a positive number")
    if not (a.radius >= 0 and a.latency >= 0):
        ap.error(f"--radius {a.radius} / --latency {a.latency}: expected non-negative numbers")
    pub = SensorPublisher(prefix=a.prefix)
    period = 1.0 / a.rate
    omega = a.speed / a.radius if a.radius > 0 else 0.0
    t0 = now_ns()
    n = int(a.duration * a.rate)
    for i in range(n):
        t = i * period
        if a.radius > 0:
            th = omega * t
            x, y = a.radius * math.sin(th), a.radius * (1 - math.cos(th))
        else:
            th, x, y = 0.0, a.speed * t, 0.0
        deadline = t0 + int((t + a.latency) * 1e9)
        while now_ns() < deadline:
            time.sleep(max(0.0, (deadline - now_ns()) * 1e-9))
        pub.publish(x, y, th, a.speed, 0.0, omega, t_meas_ns=t0 + int(t * 1e9))
    print(f"fkd_sensor: published {n} samples on {pub.service_name}", file=sys.stderr)


if __name__ == "__main__":
    main()
