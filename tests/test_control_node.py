"""Process-level test of the tracker node: stamps echoed, rejection with reason, stale fault, SIGINT.

The test plays the driver (fake /joint_states at ~1 kHz, arm at rest) and the planner (a
JointTrajectory), and reads /sea/torque_command and /tracker/status (each status checked
against its schema).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Duration, Time
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

import msgs_json
from purpose_control.evaluation import quintic_reference
from purpose_ros.localhost import child_env

pytestmark = pytest.mark.graph

QOS_1KHZ = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
QOS_TRAJ = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
NAMES = ["joint1", "joint2", "joint3"]
STALE_S = 1.0
# A domain of its own: other test modules (or another engineer's run on this machine) may run
# a real driver or planner on the shared test domain at the same time.
DOMAIN_ID = 120  # this file's own (tests/test_domain_ids.py checks that no other file uses it)


def trajectory_msg(t_s: np.ndarray, q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> JointTrajectory:
    msg = JointTrajectory()
    msg.joint_names = NAMES
    for i in range(len(t_s)):
        p = JointTrajectoryPoint()
        p.positions = q[i].tolist()
        p.velocities = qd[i].tolist()
        p.accelerations = [0.0, 0.0, 0.0]
        p.effort = u[i].tolist()
        ns = int(round(t_s[i] * 1e9))
        p.time_from_start = Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        msg.points.append(p)
    return msg


class FakeGraph(Node):
    def __init__(self) -> None:
        super().__init__("fake_driver_and_planner")
        self.pub_state = self.create_publisher(JointState, "/joint_states", QOS_1KHZ)
        self.pub_traj = self.create_publisher(JointTrajectory, "/planner/trajectory", QOS_TRAJ)
        self.commands: list[tuple[int, list[float]]] = []
        self.abstentions: list[int] = []  # stamps answered with "no command" (names, no effort)
        self.statuses: list[dict[str, Any]] = []
        self.create_subscription(JointState, "/sea/torque_command", self._on_cmd, QOS_1KHZ)
        self.create_subscription(String, "/tracker/status", self._on_status, 10)
        self.sent: set[int] = set()
        self.k = 0

    def _on_cmd(self, msg: JointState) -> None:
        assert list(msg.name) == NAMES
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        if len(msg.effort) == 0:
            self.abstentions.append(stamp)
        else:
            self.commands.append((stamp, list(msg.effort)))

    def _on_status(self, msg: String) -> None:
        self.statuses.append(msgs_json.decode("tracker_status", msg.data))

    def publish_state(self) -> None:
        self.k += 1
        ns = 1_000_000_000 + self.k * 1_000_000  # 1 ms steps from t = 1 s
        js = JointState()
        js.header.stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
        js.name = NAMES
        js.position = [0.0, 0.0, 0.0]
        js.velocity = [0.0, 0.0, 0.0]
        js.effort = [0.0, 0.0, 0.0]
        self.pub_state.publish(js)
        self.sent.add(ns)


Graph = tuple[subprocess.Popen[bytes], FakeGraph, SingleThreadedExecutor]


RECORD = Path(tempfile.mkdtemp(prefix="tracker_test_")) / "tracker_timing.npz"


@pytest.fixture(scope="module")
def graph() -> Iterator[Graph]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "purpose_control", "--ros-args", "-p", f"stale_state_timeout_s:={STALE_S}",
         "-p", "status_rate_hz:=20.0", "-p", f"timing_record_path:={RECORD}"],
        env=child_env(domain_id=DOMAIN_ID), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    rclpy.init(domain_id=DOMAIN_ID)
    node = FakeGraph()
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        yield proc, node, ex
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None and not proc.stdout.closed:
            print(proc.stdout.read().decode())  # the node's log, shown on failure
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def pump(node: FakeGraph, ex: SingleThreadedExecutor, seconds: float, states: bool = True,
         until: Callable[[], bool] | None = None) -> bool:
    """Publish a state every ~1 ms (wall) and spin, for ``seconds`` or until ``until()``."""
    end = time.monotonic() + seconds
    next_t = time.monotonic()
    while time.monotonic() < end:
        now = time.monotonic()
        if states and now >= next_t:
            node.publish_state()
            next_t = max(next_t + 1e-3, now - 0.01)
        ex.spin_once(timeout_sec=0.0005)
        if until is not None and until():
            return True
    return until is None


def last_status(node: FakeGraph) -> dict[str, Any]:
    return node.statuses[-1] if node.statuses else {}


def test_tracker_node_end_to_end(graph: Graph) -> None:
    proc, node, ex = graph
    # messages built first: building them takes longer than the stale timeout
    ref = quintic_reference(np.array([0.3, 0.2, 0.1]), 1.5, 6.0)
    good = trajectory_msg(ref.t_s, ref.q, ref.qd, ref.u_ff)
    bad_t = ref.t_s.copy()
    bad_t[50] = bad_t[49]
    bad = trajectory_msg(bad_t, ref.q, ref.qd, ref.u_ff)

    def up() -> bool:
        return (node.pub_state.get_subscription_count() > 0 and bool(node.statuses)
                and last_status(node)["gains"]["worker_ready"])

    # wait for the node (and its gain worker) to come up
    assert pump(node, ex, 20.0, states=False, until=up), "tracker did not start"
    assert last_status(node)["state"] == "idle"

    # 1. idle, in lockstep like a simulated-time driver: each state is answered by one "no command"
    #    (names, no effort) stamped like the state it answers, so the driver steps on and holds
    for _ in range(200):
        n = len(node.abstentions)
        node.publish_state()
        assert pump(node, ex, 5.0, states=False, until=lambda n=n: len(node.abstentions) > n)  # type: ignore[misc]
        assert node.abstentions[-1] == max(node.sent)
    assert node.abstentions == sorted(node.sent)
    assert node.commands == []

    # 2. a valid trajectory from the measured pose: gains computed, executing
    node.pub_traj.publish(good)
    assert pump(node, ex, 10.0, until=lambda: last_status(node).get("state") == "executing"), \
        f"not executing: {last_status(node)}"
    st = last_status(node)
    assert st["trajectory"]["id"] == 1 and st["gains"]["state"] == "ready"
    assert st["gains"]["compute_time_s"] > 0.0 and st["gains"]["in_use"] == "tvlqr"
    assert st["gains"]["norm"] > 10.0
    # the fake arm stays at rest while the reference moves on: feedforward + feedback grow
    n_before = len(node.commands)

    def pushing() -> bool:
        return any(abs(v) > 5.0 for _, e in node.commands[n_before:] for v in e)

    assert pump(node, ex, 10.0, until=pushing)
    efforts = np.array([e for _, e in node.commands[n_before:]])
    assert np.all(np.abs(efforts) <= np.array([65.0, 65.0, 36.0]) + 1e-9)
    assert all(stamp in node.sent for stamp, _ in node.commands)

    # 3. an invalid trajectory (times not increasing) is rejected with its reason; execution goes on
    node.pub_traj.publish(bad)
    assert pump(node, ex, 10.0, until=lambda: last_status(node).get("last_rejection") is not None)
    rej = last_status(node)["last_rejection"]
    assert rej["trajectory_id"] == 2 and rej["reason"] == "time_not_increasing"
    assert "point 50" in rej["message"]
    assert last_status(node)["state"] in ("executing", "holding")
    assert last_status(node)["trajectory"]["id"] == 1

    # 4. stale state: stop publishing -> fault, no more commands; states resume -> still fault
    assert last_status(node)["counters"]["faults"] == 0
    assert pump(node, ex, 5.0, states=False, until=lambda: last_status(node).get("state") == "fault")
    assert last_status(node)["reason"].startswith("stale_state")
    pump(node, ex, 0.2, states=False)  # commands still in flight arrive
    last_before_fault = max(node.sent)
    n_fault = len(node.commands)
    pump(node, ex, 0.5)
    pump(node, ex, 0.2, states=False)
    assert len(node.commands) == n_fault, "commands were sent in fault"
    assert max(stamp for stamp, _ in node.commands) <= last_before_fault
    assert last_status(node)["state"] == "fault" and last_status(node)["counters"]["faults"] == 1
    # every state sent before the fault was answered or counted as skipped (the tracker answers
    # the newest waiting one): a count of this run's states, not of the machine's speed
    counters = last_status(node)["counters"]
    assert counters["ticks"] > 500
    assert counters["ticks"] + counters["missed_stamps"] >= 0.95 * len(node.sent)

    # ... and only a new trajectory recovers (states flowing again)
    node.pub_traj.publish(good)
    assert pump(node, ex, 10.0, until=lambda: last_status(node).get("state") == "executing")
    assert last_status(node)["trajectory"]["id"] == 3
    assert pump(node, ex, 5.0, until=lambda: len(node.commands) > n_fault), "no commands after recovery"

    # 5. SIGINT: clean exit 0
    proc.send_signal(signal.SIGINT)
    try:
        rc = proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert rc == 0, out
    assert "Traceback" not in out, out
    print(out)

    # 6. the timing record written at exit (bench/bench_graph_timing.py): one row per command sent,
    #    stamped like the state it answered, published after the state was taken
    rec = np.load(RECORD)
    stamps = rec["stamp_ns"].tolist()
    assert set(stamps) >= {stamp for stamp, _ in node.commands}
    assert set(stamps) <= node.sent and len(stamps) == len(set(stamps))
    assert stamps == sorted(stamps)
    assert np.all(rec["publish_s"] >= rec["take_s"]) and np.all(np.diff(rec["take_s"]) >= 0.0)


class _ScriptedSubscription:
    """take_latest / wait as the 1 kHz thread sees them, from a script; records the calls."""

    def __init__(self, script: list[Any], calls: list[str]) -> None:
        self.script, self.calls = script, calls

    def take_latest(self) -> tuple[bytes | None, int]:
        raw = self.script.pop(0)
        return raw, int(raw is not None)

    def wait(self, timeout_s: float) -> bool:
        self.calls.append("wait")
        return bool(self.script.pop(0))


def test_1khz_thread_answers_a_waiting_state_before_a_due_status():
    """A status that falls due while the thread waits must not delay the state that ended the
    wait: answer first, publish the status after (it costs ~0.3 ms of the 0.67 ms slack)."""
    from types import SimpleNamespace

    from purpose_control.node import TrackerNode as Node1kHz

    calls: list[str] = []
    fake = SimpleNamespace(
        _state_wait_s=0.01, _last_periodic=-1e9, _status_period_s=0.02,
        _on_state=lambda raw: calls.append(f"answer {raw!r}"),
        _publish_status=lambda: calls.append("status"),
        _publish_due_wrench=lambda: calls.append("wrench"),
        _check_stale=lambda: calls.append("stale check"),
    )
    # no state -> wait ends because one arrived -> take it; then a wait that times out
    sub = _ScriptedSubscription([None, True, b"s1", None, False], calls)
    for _ in range(3):
        Node1kHz._serve_once(fake, sub)
    # (the estimated wrench, when due, also goes out after the answer)
    assert calls == ["wait", "answer b's1'", "wrench", "status", "wait", "stale check", "status"]
