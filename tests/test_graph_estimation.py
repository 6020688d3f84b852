"""Process level: forces and payloads applied through the driver's /sim/* topics, estimated by
the tracker and read back on /estimated_ee_wrench and /tracker/status (issue 14, item 1).

The rt host (driver and tracker in one process, paced simulated time: the messages go out
through its sending thread) and the separate-process layout (real time: the tracker takes the
spring torques from /joint_states' effort). Nothing commands the arm: the tracker is idle and the
driver's hold keeps it in a bent pose, where every direction is observable.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

import msgs_json
from purpose_ros.localhost import child_env

pytestmark = pytest.mark.graph

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 88  # this file's own (no other test file uses it)
BENT = "[2.4,1.2,0.6]"


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class Child:
    """A node process, its output in a temp file."""

    def __init__(self, module: str, *params: str) -> None:
        self.log = tempfile.NamedTemporaryFile("w+", prefix="estimation_", suffix=".log", delete=False)
        args = [sys.executable, "-m", module, "--ros-args"]
        for p in params:
            args += ["-p", p]
        self.proc = subprocess.Popen(args, cwd=REPO, env=child_env(domain_id=DOMAIN_ID), stdout=self.log,
                                     stderr=subprocess.STDOUT)

    def output(self) -> str:
        return Path(self.log.name).read_text()

    def stop(self, timeout_s: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(2)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise


class Client:
    """The test's node: the /sim/* inputs out, the estimate, statuses and diagnostics in."""

    def __init__(self) -> None:
        import rclpy
        from geometry_msgs.msg import WrenchStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float64, String

        self.WrenchStamped, self.Float64, self.String = WrenchStamped, Float64, String
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node("estimation_test", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.wrenches: list[tuple[int, str, float, float, float]] = []   # stamp ns, frame, fx, fy, fz+torques
        self.statuses: list[dict[str, Any]] = []
        self.diags: list[dict[str, Any]] = []
        self.node.create_subscription(WrenchStamped, "/estimated_ee_wrench", self._wrench, qos)
        self.node.create_subscription(String, "/tracker/status", self._status, qos)
        self.node.create_subscription(String, "/sea/diagnostics", self._diag, qos)
        self.pub_wrench = self.node.create_publisher(WrenchStamped, "/sim/external_wrench", 10)
        self.pub_push = self.node.create_publisher(String, "/sim/external_push", 10)
        self.pub_payload = self.node.create_publisher(Float64, "/sim/payload", 10)

    def _status(self, m: Any) -> None:
        self.statuses.append(msgs_json.decode("tracker_status", m.data))   # schema-checked

    def _diag(self, m: Any) -> None:
        self.diags.append(msgs_json.decode("sea_diagnostics", m.data))

    def _wrench(self, m: Any) -> None:
        w = m.wrench
        rest = abs(w.force.z) + abs(w.torque.x) + abs(w.torque.y) + abs(w.torque.z)
        self.wrenches.append((_ns(m.header.stamp), m.header.frame_id, w.force.x, w.force.y, rest))

    def spin_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return cond()

    def wrench(self, fx: float, fy: float, frame: str = "world", fz: float = 0.0, tz: float = 0.0) -> None:
        m = self.WrenchStamped()
        m.header.frame_id = frame
        m.wrench.force.x, m.wrench.force.y, m.wrench.force.z = fx, fy, fz
        m.wrench.torque.z = tz
        self.pub_wrench.publish(m)

    def push(self, text: str) -> None:
        self.pub_push.publish(self.String(data=text))

    def payload(self, kg: float) -> None:
        self.pub_payload.publish(self.Float64(data=kg))

    def latest_stamp_ns(self) -> int:
        return self.wrenches[-1][0] if self.wrenches else -1

    def wrenches_after(self, stamp_ns: int) -> list[tuple[int, str, float, float, float]]:
        return [w for w in self.wrenches if w[0] > stamp_ns]

    def settled(self, fx: float, fy: float, tol_n: float, after_ns: int, span_ns: int = 200_000_000) -> bool:
        """The estimate within ``tol_n`` of (fx, fy) over the last ``span_ns`` of stamps, all after ``after_ns``."""
        if not self.wrenches or self.wrenches[-1][0] - after_ns < span_ns:
            return False
        last = [w for w in self.wrenches if w[0] > self.wrenches[-1][0] - span_ns]
        return all(abs(w[2] - fx) <= tol_n and abs(w[3] - fy) <= tol_n for w in last)

    def counters(self) -> dict[str, int]:
        return self.diags[-1]["counters"] if self.diags else {}

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


@pytest.fixture
def client() -> Iterator[Client]:
    c = Client()
    yield c
    c.close()


def _exercise(client: Client, child: Child, sim_time: bool) -> None:
    """Bad inputs refused, a held force, its release, a push; the estimate read back."""
    c = client
    assert c.spin_until(lambda: len(c.wrenches) > 50 and len(c.diags) > 5, 60.0), child.output()
    assert c.spin_until(lambda: min(p.get_subscription_count() for p in (c.pub_wrench, c.pub_push, c.pub_payload))
                        > 0, 10.0)
    # --- the stream: world frame, planar, stamped with states' stamps (whole ms) at 100 Hz of them
    def last_steps() -> list[int]:
        stamps = [w[0] for w in c.wrenches[-40:]]
        return [b - a for a, b in zip(stamps, stamps[1:], strict=False)]

    def at_100_hz() -> bool:
        steps = last_steps()
        return sum(steps) / len(steps) == pytest.approx(10_000_000, rel=0.1)

    # A separate tracker's first second is irregular (its executor still warming up: 5-44 ms steps
    # measured, at load 0.1 too); the stream must settle to one per 10 ms slot, and stay whole ms.
    assert c.spin_until(at_100_hz, 20.0), f"the wrench stream did not settle at 100 Hz: steps {last_steps()}"
    steps = last_steps()
    assert all(w[1] == "world" and w[4] == 0.0 for w in c.wrenches), c.wrenches[:3]
    # one per 10 ms slot of the states' stamps (the first state in it: a separate tracker skips some)
    assert all(s > 0 and s % 1_000_000 == 0 for s in steps), steps
    if sim_time:  # the rt host's tracker answers every state
        assert set(steps) == {10_000_000}, steps
    # the arm settles in the hold (its springs start relaxed): no force, then
    t0 = c.latest_stamp_ns()
    assert c.spin_until(lambda: c.settled(0.0, 0.0, 0.5, t0), 30.0), c.wrenches[-5:]
    # --- bad inputs: refused, counted, the driver runs on
    for bad in ((math.nan, 0.0, "world", 0.0, 0.0), (250.0, 0.0, "world", 0.0, 0.0), (5.0, 0.0, "tool0", 0.0, 0.0),
                (5.0, 0.0, "world", 1.0, 0.0), (5.0, 0.0, "", 0.0, 0.5), (math.inf, 1.0, "", 0.0, 0.0)):
        c.wrench(*bad)
    for text in ('{"force_n": [5, 0]}', '{"force_n": [5, 0], "duration_s": -1}', "not json",
                 '{"force_n": [500, 0], "duration_s": 0.1}'):
        c.push(text)
    for kg in (math.nan, -1.0, 21.0, math.inf):
        c.payload(kg)
    assert c.spin_until(lambda: c.counters().get("external_forces_rejected", 0) == 10
                        and c.counters().get("payload_changes_rejected", 0) == 4, 10.0), c.diags[-1]
    assert c.counters()["external_forces"] == 0 and c.counters()["payload_changes"] == 0
    assert c.diags[-1]["external_force_n"] == [0.0, 0.0] and c.diags[-1]["payload_kg"] == 6.0
    n = len(c.wrenches)
    assert c.spin_until(lambda: len(c.wrenches) > n + 20, 10.0)                 # still streaming
    # --- a held force (a sideways pull; a vertical one would become payload at the fit's pace)
    c.wrench(20.0, 0.0)
    assert c.spin_until(lambda: bool(c.diags) and c.diags[-1]["external_force_n"] == [20.0, 0.0], 10.0)
    on_ns = int(c.diags[-1]["stamp_s"] * 1e9)   # the force acts from at most 10 ms before this state
    assert c.spin_until(lambda: any(w[2] > 0.632 * 20.0 for w in c.wrenches_after(on_ns - 10_000_000)), 10.0)
    first = next(w for w in c.wrenches_after(on_ns - 10_000_000) if w[2] > 0.632 * 20.0)
    # 63 % 1/K_o + 1 tick = 21 ms after the force's start (on_ns - 10 ms .. on_ns), on a 10 ms grid
    assert 8_000_000 <= first[0] - on_ns <= 40_000_000, (first, on_ns)
    assert c.spin_until(lambda: c.latest_stamp_ns() > on_ns + 1_000_000_000, 10.0)
    window = [w for w in c.wrenches if on_ns + 500_000_000 < w[0] < on_ns + 1_000_000_000]
    assert window and all(abs(w[2] - 20.0) < 0.5 and abs(w[3]) < 0.5 for w in window), window[:3]
    # --- released by a zero wrench
    c.wrench(0.0, 0.0)
    assert c.spin_until(lambda: c.diags[-1]["external_force_n"] == [0.0, 0.0], 10.0)
    off_ns = int(c.diags[-1]["stamp_s"] * 1e9)
    assert c.spin_until(lambda: c.settled(0.0, 0.0, 1.0, off_ns), 30.0), c.wrenches[-3:]
    # --- a push: -25 N along x for 0.2 s, seen in full and gone again
    before = c.latest_stamp_ns()
    c.push('{"force_n": [-25.0, 0.0], "duration_s": 0.2}')
    assert c.spin_until(lambda: any(w[2] < -23.0 for w in c.wrenches_after(before)), 10.0)
    assert c.spin_until(lambda: c.settled(0.0, 0.0, 1.0, before + 300_000_000), 30.0)
    assert c.counters()["external_forces"] == 3
    # --- the status carries the estimate (schema-checked by the client)
    assert c.spin_until(lambda: bool(c.statuses) and c.statuses[-1].get("estimate") is not None, 5.0)
    est = c.statuses[-1]["estimate"]
    # (the estimator runs on every 5th state: estimator_every_n_states)
    assert est["nominal_payload_kg"] == 6.0 and est["observability"] > 0.9 and est["counters"]["updates"] > 200
    assert c.statuses[-1]["counters"]["wrenches"] > 100


def test_rt_host_estimates_forces_and_payload_applied_through_the_sim_topics(client: Client):
    rt = Child("purpose_control.rt_host", "sea_driver_sim:clock_mode:=sim", "sea_driver_sim:sim_speed:=2.0",
               "sea_driver_sim:substeps:=5", "sea_driver_sim:clock_rate_hz:=100.0",
               f"sea_driver_sim:initial_q_rad:={BENT}", "payload_kg:=6.0", "tracker:use_sim_time:=true",
               "tracker:stale_state_timeout_s:=2.0")
    try:
        _exercise(client, rt, sim_time=True)
        # --- a payload change: first a vertical force, then payload (the fit's 1 s time constant)
        c = client
        c.payload(7.5)
        assert c.spin_until(lambda: c.diags[-1]["payload_kg"] == 7.5, 10.0)
        changed_s = c.diags[-1]["stamp_s"]
        assert c.counters()["payload_changes"] == 1

        def payload_now() -> float | None:
            st = [s for s in c.statuses if s.get("estimate") and s["estimate"]["stamp_s"] > changed_s + 3.0]
            return st[-1]["estimate"]["payload_kg"] if st else None

        assert c.spin_until(lambda: payload_now() is not None, 20.0), c.statuses[-1]
        assert payload_now() == pytest.approx(7.5, abs=0.15), c.statuses[-1]["estimate"]
        fx, fy = c.statuses[-1]["estimate"]["force_n"]
        assert abs(fx) < 1.0 and abs(fy) < 1.0
        assert rt.stop() == 0, rt.output()
        out = rt.output()
        # (the rejections' warnings are throttled to one a second: the first one is logged)
        assert "Traceback" not in out and "rejected external wrench" in out, out
    finally:
        rt.stop()


def test_separate_tracker_estimates_from_the_joint_states_effort(client: Client):
    driver = Child("sea_driver_sim", "substeps:=5", f"initial_q_rad:={BENT}", "payload_kg:=6.0")
    tracker = Child("purpose_control", "payload_kg:=6.0")
    try:
        _exercise(client, tracker, sim_time=False)
        est = client.statuses[-1]["estimate"]
        assert est["counters"]["no_torque"] == 0 and est["counters"]["rejected"] == 0
        assert tracker.stop() == 0, tracker.output()
        assert driver.stop() == 0, driver.output()
        assert "Traceback" not in tracker.output() + driver.output()
    finally:
        tracker.stop()
        driver.stop()


def test_wrench_encoder_matches_rclpy_serialisation():
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message

    from purpose_ros.fast_io import WrenchStampedEncoder

    for frame in ("", "world", "abcdefg"):
        enc = WrenchStampedEncoder(frame)
        for stamp, force, torque in ((0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                                     (1_797_090_144_123_456_789, (1.5, -2.0, 1e300), (0.25, -0.0, 7.0))):
            m = deserialize_message(enc.encode(stamp, force, torque), WrenchStamped)
            assert _ns(m.header.stamp) == stamp and m.header.frame_id == frame
            w = m.wrench
            assert (w.force.x, w.force.y, w.force.z) == force and (w.torque.x, w.torque.y, w.torque.z) == torque


def test_push_json_schema_round_trips():
    text = json.dumps({"force_n": [30.0, 0.0], "duration_s": 0.2})
    assert msgs_json.decode("sim_push", text) == {"force_n": [30.0, 0.0], "duration_s": 0.2}
    with pytest.raises(msgs_json.MessageError, match="duration_s"):
        msgs_json.decode("sim_push", '{"force_n": [30.0, 0.0], "duration_s": 61}')
