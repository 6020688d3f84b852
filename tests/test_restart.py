"""Restart without dropping the arm (issue 11, item 5).

1. A request's start may be ``"current"``: the planner service resolves it from an injected
   measured state (unit), the planner node from ``/joint_states`` (process, domain 82).
2. ``run_stack.py --restart-failed`` (process, simulated time, domain 81): a SIGKILLed tracker is
   restarted and the run still reaches the target; without the flag the run fails naming it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from purpose_planner.errors import InvalidRequest
from purpose_planner.node import NoCurrentState, PlannerService

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------
# The service (no ROS): start "current"
# --------------------------------------------------------------------------------------------


class _Req:
    def __init__(self, d):
        self.task = d.get("task", "strong")
        self.start_q_rad = tuple(d.get("start_q_rad", (0.0, 0.0, 0.0)))
        self.grid = d.get("grid", 20)


def _parse(d):
    if any(abs(v) > 3.2 for v in d.get("start_q_rad", ())):
        raise InvalidRequest("start_q_rad: outside the joint range")
    return _Req(d)


class _Planner:
    def __init__(self):
        self.calls = []

    def plan(self, req, warm_start=None):
        from test_graph_planner_node import linear_plan

        self.calls.append(req)
        return linear_plan()


def _service(state):
    results: list[dict] = []
    svc = PlannerService(_Planner(), results.append, lambda rid, a: None, _parse, current_state=state)
    return svc, results


def test_start_current_is_resolved_when_the_worker_takes_the_request():
    measured: list[int] = []

    def measure():
        measured.append(1)
        return np.array([0.1, -0.2, 0.3]), np.array([0.001, 0.0, -0.002])

    svc, results = _service(measure)
    assert svc.submit('{"request_id": "c", "start_q_rad": "current", "grid": 10}') is None
    assert measured == []  # not at receipt: the state of the moment the solve begins
    res = svc.process_one()
    assert res["ok"] and measured == [1]
    assert svc.planner.calls[0].start_q_rad == (0.1, -0.2, 0.3) and svc.planner.calls[0].grid == 10


@pytest.mark.parametrize(("state", "status", "needle"), [
    ((np.zeros(3), np.array([0.0, 0.3, 0.0])), "arm_moving", "joint2"),
    ((np.zeros(3), np.array([0.0, np.nan, 0.0])), "arm_moving", "moving"),
    ((np.array([0.0, 5.0, 0.0]), np.zeros(3)), "invalid_request", "joint range"),
    (NoCurrentState("no /joint_states within 0.5 s"), "no_current_state", "no /joint_states"),
])
def test_start_current_refusals_are_results_not_plans(state, status, needle):
    def measure():
        if isinstance(state, Exception):
            raise state
        return state

    svc, results = _service(measure)
    svc.submit('{"request_id": "c", "start_q_rad": "current"}')
    res = svc.process_one()
    assert (res["status"], res["ok"]) == (status, False) and needle in res["message"], res
    assert svc.planner.calls == [] and results == [res] and svc.counters["failed"] == 1


def test_start_current_needs_a_measured_state_source():
    svc, results = _service(None)
    res = svc.submit('{"request_id": "c", "start_q_rad": "current"}')
    assert res["status"] == "invalid_request" and res["field"] == "$.start_q_rad"


def test_run_stack_and_plan_request_build_start_current():
    from purpose_tools import stack as run_stack

    args = run_stack.parse_args(["--start", "current"])
    req = run_stack.build_request(args, "r")
    assert req["start_q_rad"] == "current"
    argv = " ".join(" ".join(c) for c in run_stack.child_commands(args, req).values())
    assert "initial_q_rad:=[0.0,0.0,0.0]" in argv  # the driver starts hanging
    assert run_stack.build_request(run_stack.parse_args(["--start", "0.1", "0", "-0.2"]), "r")["start_q_rad"] \
        == [0.1, 0.0, -0.2]
    import msgs_json

    with pytest.raises(msgs_json.MessageError, match="start_q_rad"):
        run_stack.build_request(run_stack.parse_args(["--start", "now"]), "r")


# --------------------------------------------------------------------------------------------
# The planner node as a process resolves "current" from /joint_states (ROS_DOMAIN_ID 82)
# --------------------------------------------------------------------------------------------

PLANNER_DOMAIN_ID = 82
KNOWN_Q = [0.2, 0.3, 0.4]  # joints 2 and 3 range over [0, pi]


@pytest.fixture(scope="module")
def planner_and_client(tmp_path_factory):
    import test_graph_planner_node
    from test_graph_planner_node import READY_TIMEOUT_S, Client

    from purpose_ros import localhost

    log = tmp_path_factory.mktemp("planner") / "planner.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "purpose_planner.node", "--ros-args", "-p", "warm_up_tasks:=[strong]"],
            env=localhost.child_env(PLANNER_DOMAIN_ID), stdout=out, stderr=subprocess.STDOUT,
            start_new_session=True, cwd=REPO)
    saved = test_graph_planner_node.DOMAIN_ID
    test_graph_planner_node.DOMAIN_ID = PLANNER_DOMAIN_ID  # the client class reads it
    try:
        client = Client()
    finally:
        test_graph_planner_node.DOMAIN_ID = saved
    try:
        client.spin_until(lambda: bool(client.status) and client.status[-1]["state"] == "ready",
                          READY_TIMEOUT_S, proc)
        yield proc, client, log
    finally:
        client.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _joint_state_publisher(client, q, qd):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    pub = client.node.create_publisher(
        JointState, "/joint_states",
        QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def tick():
        msg = JointState()
        msg.header.stamp = client.node.get_clock().now().to_msg()
        msg.name = ["joint3", "joint1", "joint2"]  # any order: matched by name
        msg.position = [q[2], q[0], q[1]]
        msg.velocity = [qd[2], qd[0], qd[1]]
        msg.effort = [0.0, 0.0, 0.0]
        pub.publish(msg)

    timer = client.node.create_timer(0.002, tick)  # 500 Hz, spun by the client's executor
    return pub, timer


@pytest.mark.graph
def test_planner_node_plans_from_the_measured_state(planner_and_client):
    from test_graph_planner_node import SOLVE_TIMEOUT_S

    proc, client, log = planner_and_client
    pub, timer = _joint_state_publisher(client, KNOWN_Q, [0.0, 0.0, 0.0])
    try:
        client.spin_until(lambda: pub.get_subscription_count() == 0, 1.0, proc)  # no standing subscription
        client.send(json.dumps({"request_id": "cur", "task": "strong", "target_m": [0.3, 0.5],
                                "start_q_rad": "current"}))
        client.spin_until(lambda: "cur" in client.results, SOLVE_TIMEOUT_S, proc)
        res = client.results["cur"]
        assert res["ok"], json.dumps(res)
        client.spin_until(lambda: len(client.trajectories) >= 1, 30.0, proc)
        first = client.trajectories[-1].points[0]
        np.testing.assert_allclose(first.positions, KNOWN_Q, atol=1e-9)  # the plan's first knot
        np.testing.assert_allclose(first.velocities, [0.0, 0.0, 0.0], atol=1e-9)
        # the subscription lived only for the request
        client.spin_until(lambda: pub.get_subscription_count() == 0, 5.0, proc)
        # moving: refused
        client.node.destroy_timer(timer)
        timer = _joint_state_publisher(client, KNOWN_Q, [0.0, 0.5, 0.0])[1]
        client.send(json.dumps({"request_id": "moving", "start_q_rad": "current"}))
        client.spin_until(lambda: "moving" in client.results, 30.0, proc)
        assert client.results["moving"]["status"] == "arm_moving", client.results["moving"]
    finally:
        client.node.destroy_timer(timer)
        client.node.destroy_publisher(pub)
    m = re.search(r"start 'current': .*?\(stamp [\d.]+ s, ([\d.]+) ms to get it\)", log.read_text())
    assert m, log.read_text()[-2000:]
    print(f"start 'current' resolved in {m.group(1)} ms")


@pytest.mark.graph
def test_planner_node_answers_no_current_state_without_a_publisher(planner_and_client):
    proc, client, _ = planner_and_client
    t0 = time.monotonic()
    client.send(json.dumps({"request_id": "none", "start_q_rad": "current"}))
    client.spin_until(lambda: "none" in client.results, 10.0, proc)
    res = client.results["none"]
    assert (res["status"], res["ok"]) == ("no_current_state", False), res
    assert time.monotonic() - t0 < 5.0  # bounded wait (0.5 s), not a hang
    assert proc.poll() is None


# --------------------------------------------------------------------------------------------
# run_stack --restart-failed (simulated time, ROS_DOMAIN_ID 81)
# --------------------------------------------------------------------------------------------

STACK_DOMAIN_ID = 81
STACK_TIMEOUT_S = 300.0
KILL_AFTER_S = 0.8  # wall time into the execution (a 3 s strong plan at ~1.8x real time)


def run_and_kill(tmp_path, *flags):
    """run_stack --sim-time; SIGKILL the tracker KILL_AFTER_S into the execution.

    Returns (exit code, stderr, summary or None, wall time of the kill)."""
    from purpose_ros import localhost
    from purpose_tools import stack as run_stack

    summary = tmp_path / "summary.json"
    if "separate_loops" in vars(run_stack.parse_args([])):  # default: driver and tracker in one process
        flags = ("--separate-loops", *flags)
    cmd = [sys.executable, "scripts/run_stack.py", "--sim-time", "--domain-id", str(STACK_DOMAIN_ID),
           "--summary-json", str(summary), "--log-dir", str(tmp_path / "logs"), *flags]
    proc = subprocess.Popen(cmd, cwd=REPO, env=localhost.child_env(STACK_DOMAIN_ID), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    assert proc.stdout is not None and proc.stderr is not None
    stdout, stderr = proc.stdout, proc.stderr
    lines: list[str] = []
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.extend(stdout), daemon=True)
    reader.start()
    pids: dict[str, int] = {}
    killed_at = None
    try:
        deadline = time.monotonic() + STACK_TIMEOUT_S
        for line in stderr:
            lines.append(line)
            m = re.match(r"started (\w+) \(pid (\d+)\)", line)
            if m:
                pids[m.group(1)] = int(m.group(2))
            if killed_at is None and line.startswith("executing t="):
                time.sleep(KILL_AFTER_S)
                os.kill(pids["tracker"], signal.SIGKILL)
                killed_at = time.monotonic()
            assert time.monotonic() < deadline, "run_stack took too long"
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=60)
    reader.join(5)
    assert killed_at is not None, "".join(lines[-40:])
    return rc, "".join(lines), json.loads(summary.read_text()) if summary.exists() else None, killed_at


@pytest.mark.graph
def test_a_killed_tracker_without_the_flag_fails_the_run_naming_it(tmp_path):
    rc, err, _, _ = run_and_kill(tmp_path)
    assert rc == 1, err[-3000:]
    assert "tracker died (exit code -9)" in err


@pytest.mark.graph
def test_a_killed_tracker_is_restarted_and_the_run_reaches_the_target(tmp_path):
    """The driver holds while the tracker is down (idle: no command), the restarted tracker
    executes a re-plan from the measured state, and the arm reaches the target."""
    rc, err, summary, _ = run_and_kill(tmp_path, "--restart-failed")
    assert rc == 0, err[-3000:]
    assert (tmp_path / "logs" / "tracker.2.log").exists()
    assert summary is not None and summary["restarts"][0]["child"] == "tracker"
    assert summary["restarts"][0]["replan_attempts"] >= 1
    assert summary["measured_final_ee_error_m"] < 0.005
    # the latched topic replays the first plan to the new tracker: refused, not run again from its start
    assert "stale_trajectory" in (tmp_path / "logs" / "tracker.2.log").read_text()
