"""Template: a ROS 2 `nav_msgs/msg/Odometry` topic -> the `<prefix>/sensor` service (docs/pose-source.md).

Not run by the test suite (no ROS 2 here); the part that talks to the car's stack, `fkd_sensor.SensorPublisher`,
is tested (tests/tests/python_sensor.rs). Run it in a ROS 2 environment (rclpy) with this folder on PYTHONPATH
and the project's iceoryx2 wheel installed, e.g.

    PYTHONPATH=tools/python python3 tools/python/ros2_odometry_bridge.py --topic /odom --prefix fkd

Conventions, and what this bridge does about each:

- Frames. `Odometry.pose` is the pose of `child_frame_id` (the car, `base_link`: REP-103, x forward, y left)
  in `header.frame_id` (a fixed world frame, `odom` or `map`); fkd wants the same: x, y [m] and the yaw theta
  [rad, counter-clockwise] in a fixed frame. The yaw comes from the quaternion (z-axis rotation; roll and pitch
  are ignored, the car is planar). Use one frame for the whole run and for the path file: a path in `map`
  needs poses in `map`.
- Twist. `Odometry.twist` is expressed in `child_frame_id`, i.e. the BODY frame: `linear.x` forward,
  `linear.y` left, `angular.z` yaw rate. That is exactly fkd's vx, vy, omega; nothing is rotated. (A driver that
  fills the twist in the world frame breaks REP-105; rotate it by -theta first, see `--twist-in-world`.)
- Time. fkd stamps everything with CLOCK_MONOTONIC; ROS stamps `header.stamp` with the ROS clock, normally
  the system (Unix) clock. The bridge maps a stamp to the monotonic clock with the offset between the two
  clocks measured when the message arrives: t_meas = stamp - (CLOCK_REALTIME - CLOCK_MONOTONIC). So the
  estimator sees the measurement time (not the arrival time), and the latency from measurement to
  publication stays visible in the monitor. With `use_sim_time` (a bag replay) the stamps are not the system
  clock: then pass `--stamp arrival` to stamp on arrival instead (the latency is lost).
- Rate and order. One sample per message, numbered from 0. The estimator drops out-of-order, duplicate,
  non-finite and future-stamped samples (counted on its stderr); a pose source at 100-200 Hz is what the
  defaults expect (`[estimator] stale_after_s = 0.05`).
"""
import argparse
import math
import time

import rclpy
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data

from fkd_sensor import SensorPublisher


def yaw_of(q) -> float:
    """The z-axis rotation of a quaternion (x, y, z, w)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def realtime_minus_monotonic_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_REALTIME) - time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class OdometryBridge(Node):
    def __init__(self, topic: str, prefix: str, stamp: str, twist_in_world: bool):
        super().__init__("fkd_odometry_bridge")
        self.pub = SensorPublisher(prefix=prefix, node_name="fkd-ros2-odometry")
        self.stamp = stamp
        self.twist_in_world = twist_in_world
        self.create_subscription(Odometry, topic, self.on_odometry, qos_profile_sensor_data)
        self.get_logger().info(f"{topic} -> {self.pub.service_name}")

    def on_odometry(self, m: Odometry):
        p, q, v, w = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist.linear, m.twist.twist.angular
        theta = yaw_of(q)
        vx, vy = v.x, v.y
        if self.twist_in_world:
            c, s = math.cos(theta), math.sin(theta)
            vx, vy = c * v.x + s * v.y, -s * v.x + c * v.y
        if self.stamp == "header":
            stamp_ns = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            t_meas = stamp_ns - realtime_minus_monotonic_ns()
        else:
            t_meas = None  # now
        self.pub.publish(p.x, p.y, theta, vx, vy, w.z, t_meas_ns=t_meas)


def main():
    ap = argparse.ArgumentParser(description="Bridge a ROS 2 nav_msgs/Odometry topic to the fkd <prefix>/sensor service")
    ap.add_argument("--topic", default="/odom")
    ap.add_argument("--prefix", default="fkd")
    ap.add_argument("--stamp", choices=["header", "arrival"], default="header",
                    help="t_meas from header.stamp (system clock) or the arrival time (use_sim_time replays)")
    ap.add_argument("--twist-in-world", action="store_true",
                    help="the driver's twist is in header.frame_id, not child_frame_id: rotate it into the body frame")
    a = ap.parse_args()
    rclpy.init()
    node = OdometryBridge(a.topic, a.prefix, a.stamp, a.twist_in_world)
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
