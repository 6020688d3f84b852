"""``ros2 param set`` on a running node, over ROS (issue 18): the tracker as its own process.

A client node calls the tracker's ``SetParameters`` service (what ``ros2 param set`` calls) and
measures ``/tracker/status``: a live set of ``status_rate_hz`` changes the measured period to
1 / rate; a refused set (read-only, out of range, NaN, wrong type) names the parameter and the
rule, and the old value stays, in the parameter and in the measured period. No driver runs: an
idle tracker publishes its status at ``status_rate_hz`` (checked every 1 / stale_check_rate_hz,
5 ms here, so a period is measured within about 5 ms).
"""

from __future__ import annotations

import math
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from purpose_ros import localhost

localhost.configure()

import rclpy  # noqa: E402
from rcl_interfaces.msg import ParameterType  # noqa: E402
from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import String  # noqa: E402

pytestmark = pytest.mark.graph

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 123  # this file's own (tests/test_domain_ids.py checks that no other file uses it)
START_RATE_HZ = 5.0
CHECK_RATE_HZ = 200.0  # the idle tracker looks at its status clock every 5 ms
# A measured median period is within [0.85 / rate, 1 / rate + SLACK_S]: never much shorter than the
# period (only an extra status on a change could be), longer by the 5 ms check grid plus the
# wake-up latency of a loaded machine (2 cores, load 10-15 while measured: medians 0-8 ms over).
SLACK_S = 0.02
QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE)


class Client:
    """The test's node in its own context: the tracker's parameter services and its status."""

    def __init__(self) -> None:
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node("param_live_client", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.arrivals: list[float] = []
        self.node.create_subscription(String, "/tracker/status", lambda _m: self.arrivals.append(time.monotonic()),
                                      QOS)
        self.set_cli = self.node.create_client(SetParameters, "/tracker/set_parameters")
        self.get_cli = self.node.create_client(GetParameters, "/tracker/get_parameters")

    def spin_until(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
            self.ex.spin_once(timeout_sec=0.01)

    def call(self, cli: Any, request: Any) -> Any:
        fut = cli.call_async(request)
        self.spin_until(fut.done, 10.0, f"answer from {cli.srv_name}")
        return fut.result()

    def set(self, name: str, value: Any) -> Any:
        """The result of one SetParameters call (as ``ros2 param set`` makes it)."""
        req = SetParameters.Request()
        req.parameters = [Parameter(name, value=value).to_parameter_msg()]
        [result] = self.call(self.set_cli, req).results
        return result

    def get(self, *names: str) -> list[Any]:
        req = GetParameters.Request()
        req.names = list(names)
        return list(self.call(self.get_cli, req).values)

    def median_period(self, n: int, timeout_s: float) -> float:
        """The median interval of the next ``n`` statuses (after the one in flight), s."""
        start = len(self.arrivals) + 1
        self.spin_until(lambda: len(self.arrivals) >= start + n + 1, timeout_s, f"{n + 1} statuses")
        times = self.arrivals[start:start + n + 1]
        return statistics.median(b - a for a, b in zip(times, times[1:], strict=False))

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture(scope="module")
def tracker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[subprocess.Popen[bytes], Client, Path]]:
    log_path = tmp_path_factory.mktemp("param_live") / "tracker.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "purpose_control", "--ros-args", "-p", f"status_rate_hz:={START_RATE_HZ}",
             "-p", f"stale_check_rate_hz:={CHECK_RATE_HZ}"],
            cwd=REPO, env=localhost.child_env(domain_id=DOMAIN_ID), stdout=log, stderr=subprocess.STDOUT)
    client = Client()
    try:
        client.spin_until(lambda: client.set_cli.service_is_ready() and client.get_cli.service_is_ready()
                          and len(client.arrivals) >= 2, 60.0, "tracker parameter services and statuses")
        yield proc, client, log_path
    finally:
        client.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        print(log_path.read_text())  # the node's log, shown on failure


def assert_period(measured_s: float, rate_hz: float, what: str) -> None:
    lo, hi = 0.85 / rate_hz, 1.0 / rate_hz + SLACK_S
    assert lo <= measured_s <= hi, f"{what}: median status period {measured_s:.4f} s, not in [{lo:.4f}, {hi:.4f}]"


def test_a_live_set_changes_the_measured_status_rate_and_a_refused_one_keeps_it(tracker):
    proc, c, log_path = tracker
    before = c.median_period(6, 20.0)
    assert_period(before, START_RATE_HZ, "at start")

    ok = c.set("status_rate_hz", 25.0)
    assert ok.successful, ok.reason
    after = c.median_period(20, 20.0)
    assert_period(after, 25.0, f"after the set (was {before:.4f} s)")

    refused = {
        "payload_kg": (3.0, ["read-only: restart the node to change payload_kg"]),
        "status_rate_hz": (0.0, ["status_rate_hz", "Min: 0.1", "Max: 1000.0"]),
    }
    for name, (value, words) in refused.items():
        r = c.set(name, value)
        assert not r.successful and all(w in r.reason for w in words), (name, value, r.reason)
    r = c.set("status_rate_hz", math.nan)
    assert not r.successful and "Min: 0.1" in r.reason, r.reason
    r = c.set("status_rate_hz", "fast")
    assert not r.successful and "type" in r.reason, r.reason
    r = c.set("q_position", [1.0, 2.0, 3.0])
    assert not r.successful and r.reason == "read-only: restart the node to change q_position", r.reason
    rate, payload = c.get("status_rate_hz", "payload_kg")
    assert (rate.double_value, payload.double_value) == (25.0, 6.0)
    kept = c.median_period(10, 20.0)
    assert_period(kept, 25.0, "after the refused sets")

    # ros2 param set types "10" as an integer: taken as 10.0 for the float parameter
    ok = c.set("status_rate_hz", 10)
    assert ok.successful, ok.reason
    [rate] = c.get("status_rate_hz")
    assert rate.type == ParameterType.PARAMETER_DOUBLE and rate.double_value == 10.0
    ten = c.median_period(6, 20.0)
    assert_period(ten, 10.0, "after the set to 10")
    print(f"median status periods: {before:.4f} s at {START_RATE_HZ} Hz, {after:.4f} / {kept:.4f} s at 25 Hz, "
          f"{ten:.4f} s at 10 Hz")
    assert proc.poll() is None, "the tracker exited"
    assert "parameters set live" in log_path.read_text()
