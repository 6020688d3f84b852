"""Process-level tests of the driver node: start it, talk to it over loopback DDS, stop it."""

from __future__ import annotations

import json
import math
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

import msgs_json
from purpose_robot.description import COMMAND_DELAY_TICKS
from purpose_ros.localhost import child_env

pytestmark = pytest.mark.graph

REPO = Path(__file__).resolve().parents[1]
# A domain of our own: other engineers' graphs on this machine use the default test domain and
# would cross-talk on /sea/torque_command.
DOMAIN_ID = 121  # this file's own (tests/test_domain_ids.py checks that no other file uses it)


class Driver:
    """The node as a child process, its log in a temp file."""

    def __init__(self, *params: str):
        self.log = tempfile.NamedTemporaryFile("w+", prefix="sea_node_", suffix=".log", delete=False)
        args = [sys.executable, "-m", "sea_driver_sim", "--ros-args"]
        for p in params:
            args += ["-p", p]
        self.proc = subprocess.Popen(args, cwd=REPO, env=child_env(domain_id=DOMAIN_ID), stdout=self.log,
                                     stderr=subprocess.STDOUT)

    def output(self) -> str:
        return Path(self.log.name).read_text()

    def interrupt(self, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> int:
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


class Client:
    """An rclpy node in the test process (own context) with the driver's topics."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        self.JointState, self.String = JointState, String
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node("sea_node_test", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.states: list[Any] = []
        self.diags: list[dict[str, Any]] = []
        self.clocks: list[Any] = []
        self.on_state: Callable[[Any], None] | None = None
        self.node.create_subscription(JointState, "/joint_states", self._state, qos)
        self.node.create_subscription(String, "/sea/diagnostics",
                                      lambda m: self.diags.append(json.loads(m.data)), 10)
        self.node.create_subscription(Clock, "/clock", self.clocks.append, qos)
        self.cmd = self.node.create_publisher(JointState, "/sea/torque_command", qos)
        self.reset = self.node.create_publisher(String, "/sea/reset", 10)

    def _state(self, msg: Any) -> None:
        self.states.append(msg)
        if self.on_state is not None:
            self.on_state(msg)

    def spin_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return cond()

    def spin_for(self, duration_s: float) -> None:
        self.spin_until(lambda: False, duration_s)

    def command(self, efforts: list[float], names: list[str] | None = None, stamp: Any = None) -> None:
        msg = self.JointState()
        msg.name = ["joint1", "joint2", "joint3"] if names is None else names
        msg.effort = efforts
        if stamp is not None:
            msg.header.stamp = stamp
        self.cmd.publish(msg)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


@pytest.fixture
def client() -> Iterator[Client]:
    c = Client()
    yield c
    c.close()


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def test_realtime_driver_publishes_rejects_nan_falls_back_and_exits_cleanly(client: Client):
    drv = Driver("watchdog_timeout_s:=0.05", "payload_kg:=6.0")
    try:
        assert client.spin_until(lambda: len(client.states) > 0, 20.0), drv.output()
        # --- 1 kHz stream: consecutive stamps 1 ms apart, names and sizes right
        # (No wall-clock rate assertion: the machine is shared; the 1 kHz is checked on the stamps,
        # which are the driver's tick deadlines, and bench/bench_sim.py measures the timing.)
        client.states.clear()
        client.spin_for(2.0)
        msgs = list(client.states)
        assert len(msgs) >= 200, len(msgs)
        steps = [_ns(b.header.stamp) - _ns(a.header.stamp) for a, b in zip(msgs, msgs[1:], strict=False)]
        # Stamps are tick deadlines: always whole milliseconds apart, almost always exactly one
        # (a loaded test process can lose a few samples even with reliable keep-last 100).
        assert all(s > 0 and s % 1_000_000 == 0 for s in steps), sorted(set(steps))[:10]
        assert sum(s == 1_000_000 for s in steps) >= 0.9 * len(steps), sorted(set(steps))[:10]
        assert list(msgs[-1].name) == ["joint1", "joint2", "joint3"]
        assert len(msgs[-1].position) == len(msgs[-1].velocity) == len(msgs[-1].effort) == 3
        # --- no command yet: the safe mode (hold by default), reported with a schema-valid report
        assert client.spin_until(lambda: len(client.diags) > 0, 2.0)
        msgs_json.validate("sea_diagnostics", client.diags[-1])
        assert client.diags[-1]["mode"] == "hold"
        # --- a NaN command is rejected and counted, never applied
        # (spaced: the driver's command reader keeps only the newest 2, as only the latest counts)
        client.command([math.nan, 0.0, 0.0])
        client.spin_for(0.05)
        client.command([1.0, 2.0])
        client.spin_for(0.05)
        client.command([0.0, 0.0, 0.0], names=["joint1", "joint2", "wrist"])
        assert client.spin_until(lambda: client.diags[-1]["counters"]["commands_rejected"] >= 3, 3.0)
        assert client.diags[-1]["counters"]["commands_accepted"] == 0
        assert client.diags[-1]["mode"] == "hold"
        assert "unknown joint names" in (client.diags[-1]["last_rejection"] or ""), client.diags[-1]
        # --- fresh commands: tracking; then silence: back to the hold (one watchdog trip)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            client.command([0.0, 0.0, 0.0])
            client.spin_for(0.005)
        assert any(d["mode"] == "tracking" for d in client.diags[-30:])
        assert client.spin_until(lambda: client.diags[-1]["mode"] == "hold", 2.0)
        assert client.diags[-1]["counters"]["watchdog_trips"] >= 1
        # --- reset to a pose and payload
        first = len(client.states)
        client.reset.publish(client.String(data=json.dumps({"q_rad": [0.5, 0.6, 0.7], "payload_kg": 2.0})))
        assert client.spin_until(lambda: client.diags[-1]["counters"]["resets"] == 1, 3.0)
        assert client.diags[-1]["payload_kg"] == 2.0

        def at_reset_pose() -> bool:  # (the hold keeps it there; look for the first states)
            return any(max(abs(a - b) for a, b in zip(m.position, (0.5, 0.6, 0.7), strict=True)) < 0.01
                       for m in client.states[first:])

        assert client.spin_until(at_reset_pose, 2.0)
        # --- SIGINT: clean exit
        assert drv.interrupt() == 0, drv.output()
        assert "Traceback" not in drv.output(), drv.output()
    finally:
        drv.kill()


def test_sim_lockstep_waits_for_the_matching_command(client: Client, tmp_path: Path):
    record = tmp_path / "driver_timing.npz"
    drv = Driver("clock_mode:=sim", "lockstep:=true", "lockstep_timeout_s:=10.0", "payload_kg:=6.0",
                 "clock_rate_hz:=100.0", f"timing_record_path:={record}")
    replying = [True]

    def reply(msg: Any) -> None:
        if replying[0]:
            client.command([0.0, 0.0, 0.0], stamp=msg.header.stamp)

    client.on_state = reply
    try:
        assert client.spin_until(lambda: len(client.states) >= 300, 30.0), drv.output()
        stamps = [_ns(m.header.stamp) for m in client.states]
        assert stamps[:300] == [k * 1_000_000 for k in range(300)]   # sim time from 0, no gaps
        assert len(client.clocks) > 0 and _ns(client.clocks[-1].clock) <= stamps[-1] + 1_000_000
        # /clock at clock_rate_hz = 100 Hz of simulated time: every 10th state
        assert all(_ns(c.clock) % 10_000_000 == 0 for c in client.clocks), [_ns(c.clock) for c in client.clocks[:5]]
        # --- stop answering: the driver holds (lockstep timeout 10 s) instead of running on
        replying[0] = False
        client.spin_for(0.3)
        n = len(client.states)
        client.spin_for(0.7)
        assert len(client.states) == n
        assert client.diags and client.diags[-1]["counters"]["lockstep_timeouts"] == 0
        assert client.diags[-1]["mode"] == "tracking" and client.diags[-1]["clock_mode"] == "sim"
        # --- answering again resumes it (at once: no lockstep timeout)
        replying[0] = True
        reply(client.states[-1])
        assert client.spin_until(lambda: len(client.states) >= n + 100, 10.0), (
            n, len(client.states), _ns(client.states[-1].header.stamp), client.diags[-1], drv.output())
        # --- SIGTERM: clean exit too
        assert drv.interrupt(signal.SIGTERM) == 0, drv.output()
        assert "Traceback" not in drv.output(), drv.output()
        assert " 0 lockstep timeouts" in drv.output(), drv.output()
        # --- the timing record written at exit: in lockstep every commanded tick applies the
        # command answering the state the designed delay before it (1 tick); before the first
        # one, none (-1)
        rec = np.load(record)
        delay = rec["delay_ticks"]
        d = COMMAND_DELAY_TICKS
        assert len(delay) >= n + 100 - 1 and set(delay.tolist()) <= {-1, d}, (np.nonzero(delay), drv.output())
        assert int(np.sum(delay == d)) >= 300 and np.all(np.diff(rec["t_s"]) >= 0.0)
    finally:
        drv.kill()


def test_sim_paced_runs_on_without_the_tracker_and_never_faster_than_its_speed(client: Client):
    # paced at 0.5x real time: the wall clock bounds the step count from above whatever the load
    drv = Driver("clock_mode:=sim", "sim_speed:=0.5", "sim_max_delay_ticks:=2", "payload_kg:=6.0")

    def reply(msg: Any) -> None:
        client.command([0.0, 0.0, 0.0], stamp=msg.header.stamp)

    client.on_state = reply
    try:
        assert client.spin_until(lambda: len(client.states) >= 200, 30.0), drv.output()
        t0, n0 = time.monotonic(), len(client.states)
        client.spin_for(1.0)
        wall_s, n1 = time.monotonic() - t0, len(client.states)
        assert n1 - n0 <= 0.5 * 1000 * wall_s + 20   # never faster than 0.5 x real time (+ the queue)
        stamps = [_ns(m.header.stamp) for m in client.states]
        # sim time in 1 ms steps (the first states went before discovery; like the realtime test,
        # a loaded test process may lose a few samples even with reliable keep-last 100)
        steps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
        assert all(s > 0 and s % 1_000_000 == 0 for s in steps), sorted(set(steps))[:10]
        assert sum(s == 1_000_000 for s in steps) >= 0.9 * len(steps), sorted(set(steps))[:10]
        assert len(client.clocks) > 0
        assert client.spin_until(lambda: bool(client.diags) and client.diags[-1]["mode"] == "tracking", 5.0)
        # --- the tracker goes silent: unlike lockstep the driver holds each step only briefly, the
        # watchdog (in sim time) drops to the hold and simulated time runs on
        client.on_state = None
        client.spin_for(0.5)
        n = len(client.states)
        assert client.spin_until(lambda: len(client.states) >= n + 100, 20.0), drv.output()
        assert client.spin_until(lambda: client.diags[-1]["mode"] == "hold", 5.0), client.diags[-1]
        counters = client.diags[-1]["counters"]
        assert counters["watchdog_trips"] == 1 and counters["lockstep_timeouts"] > 0
        assert drv.interrupt() == 0, drv.output()
        out = drv.output()
        assert "Traceback" not in out, out
        # the exit line reports the achieved real-time factor and the command delay
        assert "real-time factor" in out and "command delay mean" in out, out
    finally:
        drv.kill()


def test_sim_lockstep_steps_on_no_command_answers_and_holds(client: Client):
    """The tracker idle or in fault answers "no command" (names, no effort): a lockstep driver
    takes it as the state's answer, steps on at once, and its safe mode holds the arm."""
    drv = Driver("clock_mode:=sim", "lockstep:=true", "lockstep_timeout_s:=10.0", "payload_kg:=6.0",
                 "initial_q_rad:=[1.0,0.8,0.4]", "clock_rate_hz:=100.0")

    def abstain(msg: Any) -> None:
        client.command([], stamp=msg.header.stamp)

    client.on_state = abstain
    try:
        # a 10 s lockstep timeout: without the answer 300 steps would take 50 minutes
        assert client.spin_until(lambda: len(client.states) >= 300, 30.0), drv.output()
        assert client.spin_until(lambda: bool(client.diags) and client.diags[-1]["counters"]["abstentions"] > 200,
                                 10.0), drv.output()
        last = client.diags[-1]
        assert last["counters"]["lockstep_timeouts"] == 0 and last["counters"]["commands_rejected"] == 0
        assert last["counters"]["commands_accepted"] == 0
        assert last["mode"] != "tracking"  # the safe mode acts (hold by default)
        assert drv.interrupt(signal.SIGTERM) == 0, drv.output()
    finally:
        drv.kill()
