"""A small publisher node for trying the tools and for their tests (not part of the robot graph).

Publishes, on loopback DDS:

* ``/joint_states`` (``sensor_msgs/JointState``, names ``joint1..3``) at ``--rate-hz`` (default
  1000), reliable keep-last 1000, stamped ``start + k / rate`` so a consumer can spot gaps;
  every due tick is published by the wall clock (no skipped ticks after a stall);
* ``/demo/status`` (``std_msgs/String``, JSON ``{"seq": k, "state": "idle"}``) at 10 Hz;
* ``/sea/diagnostics`` (``std_msgs/String``), standing in for the driver's: after every 10th
  joint state, ``{"stamp_s": <that state's stamp>, "counters": {"steps": <states published>}}``;
* ``/demo/trajectory`` (``trajectory_msgs/JointTrajectory``, 3 points), reliable transient local
  (latched), once at start.

With ``--count N`` it publishes exactly N joint states (after a subscriber of /joint_states has
matched, with ``--wait-subscriber``), prints ``published /joint_states N`` and keeps the node
alive (the latched trajectory stays available) until SIGINT/SIGTERM. SIGUSR1 prints
``count /joint_states K``: the joint states published so far (printed within 0.1 s, at the next
executor wake-up; K is counted when the line is printed).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import threading
import time

from purpose_ros import localhost  # noqa: E402

localhost.configure()

import rclpy  # noqa: E402
from builtin_interfaces.msg import Duration, Time  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

STATUS_PERIOD_S = 0.1
DIAG_EVERY = 10  # joint states per diagnostics report (100 Hz at 1 kHz, like the driver)
JOINT_NAMES = ["joint1", "joint2", "joint3"]


def _time(t_ns: int) -> Time:
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


class DemoPublisher(Node):
    """The publishers above; the 1 kHz stream runs in its own thread, stepping every due tick."""

    def __init__(self, rate_hz: float, count: int | None, wait_subscriber: bool, start_delay_s: float = 0.0) -> None:
        super().__init__("demo_publisher")
        self.period_ns = int(round(1e9 / rate_hz))
        self.count = count
        self.wait_subscriber = wait_subscriber
        self.start_delay_s = start_delay_s
        stream_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        latched_qos = QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        self.joint_pub = self.create_publisher(JointState, "/joint_states", stream_qos)
        self.status_pub = self.create_publisher(String, "/demo/status", QoSProfile(depth=10))
        self.diag_pub = self.create_publisher(String, "/sea/diagnostics", QoSProfile(depth=100))
        self.traj_pub = self.create_publisher(JointTrajectory, "/demo/trajectory", latched_qos)
        self.status_seq = 0
        self.published = 0
        self.create_timer(STATUS_PERIOD_S, self._status)
        self.traj_pub.publish(self._trajectory())
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._stream, daemon=True)
        self.thread.start()

    def _trajectory(self) -> JointTrajectory:
        msg = JointTrajectory(joint_names=JOINT_NAMES)
        for k in range(3):
            msg.points.append(
                JointTrajectoryPoint(
                    positions=[0.1 * k, 0.2 * k, 0.3 * k],
                    velocities=[0.0] * 3,
                    accelerations=[0.0] * 3,
                    effort=[1.0 * k, 2.0 * k, 3.0 * k],
                    time_from_start=Duration(sec=0, nanosec=500_000_000 * k),
                )
            )
        return msg

    def _status(self) -> None:
        self.status_pub.publish(String(data=json.dumps({"seq": self.status_seq, "state": "idle"})))
        self.status_seq += 1

    def _stream(self) -> None:
        while (
            self.wait_subscriber and not self.stop.is_set() and self.joint_pub.get_subscription_count() == 0
        ):
            time.sleep(0.01)
        if self.start_delay_s > 0 and self.stop.wait(self.start_delay_s):
            return
        msg = JointState(name=JOINT_NAMES)
        start_ns = time.time_ns()
        next_ns = time.monotonic_ns()
        k = 0
        while not self.stop.is_set() and (self.count is None or k < self.count):
            now = time.monotonic_ns()
            if now < next_ns:
                time.sleep((next_ns - now) / 1e9)
                continue
            t_s = k * self.period_ns / 1e9
            msg.header.stamp = _time(start_ns + k * self.period_ns)
            msg.position = [math.sin(t_s), math.cos(t_s), 0.5 * math.sin(2 * t_s)]
            msg.velocity = [math.cos(t_s), -math.sin(t_s), math.cos(2 * t_s)]
            msg.effort = [float(k), 0.0, -1.0]
            try:
                self.joint_pub.publish(msg)
            except Exception:  # noqa: BLE001 - SIGINT shut the context down under this thread
                if self.stop.is_set() or not self.context.ok():
                    return
                raise
            k += 1
            self.published = k
            if k % DIAG_EVERY == 0:
                stamp_s = (start_ns + (k - 1) * self.period_ns) * 1e-9
                diag = {"stamp_s": stamp_s, "counters": {"steps": k, "deadline_misses": 0}}
                self.diag_pub.publish(String(data=json.dumps(diag)))
            next_ns += self.period_ns
        if self.count is not None:
            print(f"published /joint_states {self.published}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--rate-hz", type=float, default=1000.0, help="joint state rate, Hz (default %(default)s)"
    )
    parser.add_argument("--count", type=int, default=None, help="publish exactly N joint states")
    parser.add_argument(
        "--wait-subscriber", action="store_true", help="start the joint states once a subscriber has matched"
    )
    parser.add_argument(
        "--start-delay", type=float, default=0.0, metavar="S",
        help="start the joint states S seconds later (after the subscriber matched, with --wait-subscriber)",
    )
    args = parser.parse_args()
    rclpy.init()
    node = DemoPublisher(args.rate_hz, args.count, args.wait_subscriber, args.start_delay)
    signal.signal(signal.SIGUSR1, lambda *_: print(f"count /joint_states {node.published}", flush=True))
    print("ready", flush=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: BLE001 - an rcl error raised because SIGINT shut the context down is a clean stop
        if rclpy.ok():
            raise
    finally:
        node.stop.set()
        node.thread.join(timeout=1.0)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
