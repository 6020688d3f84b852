"""The planner node: request handling without ROS (fake planner, deterministic), then the real
node as a process (real planner) answering good and bad requests over topics."""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass

import numpy as np
import pytest

from msgs_json import validate
from purpose_planner.errors import InfeasibleTarget, InvalidRequest
from purpose_planner.node import PlannerService, decode_request, to_joint_trajectory, trajectory_arrays
from purpose_planner.plan import Plan


@dataclass
class FakeRequest:
    task: str
    target_m: tuple[float, float]


def fake_parse(d):
    task = d.get("task", "strong")
    if "payload_kg" in d and d["payload_kg"] > 20:
        raise InvalidRequest(f"payload_kg: {d['payload_kg']} kg is above what the arm can lift")
    return FakeRequest(task, tuple(d.get("target_m", (0.0, 0.86))))


def linear_plan(duration_s=0.1, grid=5, status="ok"):
    """A plan whose state is linear in time per interval (degree-1 interpolant), q = t * [1, 2, 3]."""
    t = np.linspace(0.0, duration_s, grid + 1)
    q = t[:, None] * np.array([1.0, 2.0, 3.0])
    qd = np.ones_like(q) * np.array([1.0, 2.0, 3.0])
    u = np.tile([10.0, 5.0, 1.0], (grid + 1, 1))
    cq = np.stack([q[:-1], q[1:]], axis=1)
    cqd = np.stack([qd[:-1], qd[1:]], axis=1)
    return Plan(status=status, message="fake", task="strong", payload_kg=6.0, t=t, q=q, qd=qd, u=u,
                colloc_tau=np.array([0.0, 1.0]), colloc_q=cq, colloc_qd=cqd, solve_time_s=0.25,
                metrics={"duration_s": duration_s, "peak_abs_torque_nm": np.array([10.0, 5.0, 1.0]),
                         "rms_torque_nm": 6.5, "ee_final_position_m": [0.0, 0.86],
                         "ee_final_velocity_mps": [0.0, 0.0], "nan_metric": float("nan")})


class FakePlanner:
    def __init__(self):
        self.calls = []
        self.warm_starts = []
        self.returned = []
        self.warmed = None
        self.warmed_warm_pass = None

    def warm_up(self, tasks, warm_start_pass=False):
        self.warmed = tasks
        self.warmed_warm_pass = warm_start_pass

    def plan(self, req, warm_start=None):
        self.calls.append(req)
        self.warm_starts.append(warm_start)
        if req.target_m[1] > 0.86:
            raise InfeasibleTarget(f"target_m {list(req.target_m)} is outside the 0.86 m reach")
        plan = linear_plan(status="solver_failed") if req.task == "blend" else linear_plan()
        plan.warm_started = warm_start is not None
        self.returned.append(plan)
        return plan


def make_service(depth=2):
    results, trajs = [], []
    svc = PlannerService(FakePlanner(), results.append, lambda rid, a: trajs.append((rid, a)), fake_parse,
                         queue_depth=depth)
    return svc, results, trajs


def test_valid_request_is_queued_then_solved_and_published():
    svc, results, trajs = make_service()
    assert svc.submit('{"request_id": "a", "task": "strong"}') is None
    assert results == [] and svc.queue_length() == 1
    res = svc.process_one()
    assert res is results[0]
    assert res["ok"] and res["status"] == "ok" and res["request_id"] == "a"
    assert res["solve_time_s"] == 0.25 and res["n_points"] == 101
    assert res["metrics"]["peak_abs_torque_nm"] == [10.0, 5.0, 1.0]
    assert "nan_metric" not in res["metrics"]  # non-finite metrics dropped, result stays valid JSON
    rid, arrays = trajs[0]
    assert rid == "a"
    np.testing.assert_allclose(np.diff(arrays["t_s"]), 1e-3, atol=1e-12)
    np.testing.assert_allclose(arrays["q_rad"][-1], [0.1, 0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(arrays["tau_ff_nm"][0], [10.0, 5.0, 1.0])
    assert svc.counters == {"received": 1, "ok": 1, "failed": 0, "invalid": 0, "refused_busy": 0}


def test_warm_start_request_resolves_from_the_last_ok_plan_of_its_task():
    svc, results, _ = make_service(depth=4)
    svc.submit('{"request_id": "w0", "task": "strong", "warm_start": true}')  # nothing to start from
    svc.submit('{"request_id": "c", "task": "strong"}')
    svc.submit('{"request_id": "w1", "task": "strong", "target_m": [0.02, 0.84], "warm_start": true}')
    svc.submit('{"request_id": "wf", "task": "fast", "warm_start": true}')  # other task: no plan yet
    for _ in range(4):
        svc.process_one()
    by_id = {r["request_id"]: r for r in results}
    assert [by_id[r]["warm_started"] for r in ("w0", "c", "w1", "wf")] == [False, False, True, False]
    starts = svc.planner.warm_starts
    assert starts[0] is None and starts[1] is None and starts[3] is None
    assert starts[2] is svc.planner.returned[1]  # the newest ok strong plan: c's
    assert svc.planner.calls[2].target_m == (0.02, 0.84)
    for r in results:
        validate("planning_result", r)


def test_failed_plans_never_become_warm_starts():
    svc, results, _ = make_service(depth=4)
    svc.submit('{"request_id": "b0", "task": "blend"}')  # the fake planner fails blend
    svc.submit('{"request_id": "b1", "task": "blend", "warm_start": true}')
    svc.process_one()
    svc.process_one()
    assert results[1]["warm_started"] is False and svc.planner.warm_starts == [None, None]


def test_warm_up_builds_the_warm_resolve_pass_too():
    svc, _, _ = make_service()
    svc.warm_up(["strong"])
    assert svc.planner.warmed_warm_pass is True


@pytest.mark.parametrize(
    ("text", "rid", "status", "needle"),
    [
        ("{not json", "", "invalid_request", "not valid JSON"),
        ('{"request_id": "n", "payload_kg": NaN}', "n", "invalid_request", "$.payload_kg"),
        ('{"request_id": "n", "target_m": [0, Infinity]}', "n", "invalid_request", "$.target_m[1]"),
        ('{"request_id": "u", "task": "jump"}', "u", "invalid_request", "$.task"),
        ('{"request_id": "g", "grid": 100000}', "g", "invalid_request", "$.grid"),
        ('{"request_id": "p", "payload_kg": 30}', "p", "invalid_request", "payload_kg"),
        ('{"task": "strong"}', "", "invalid_request", "request_id"),
        ('{"request_id": "w", "warm_start": "yes"}', "w", "invalid_request", "$.warm_start"),
    ],
)
def test_bad_requests_are_answered_at_once_naming_the_field(text, rid, status, needle):
    svc, results, trajs = make_service()
    res = svc.submit(text)
    assert res is not None and results == [res]
    assert res["request_id"] == rid and res["status"] == status and not res["ok"]
    assert needle in res["message"]
    assert svc.queue_length() == 0 and trajs == []


def test_infeasible_and_failed_plans_give_error_results_and_no_trajectory():
    svc, results, trajs = make_service()
    svc.submit('{"request_id": "far", "target_m": [0.0, 2.0]}')
    svc.submit('{"request_id": "bl", "task": "blend"}')
    svc.submit('{"request_id": "good"}')
    for _ in range(3):
        svc.process_one()
    assert [(r["request_id"], r["status"], r["ok"]) for r in results] == [
        ("far", "infeasible_target", False), ("bl", "solver_failed", False), ("good", "ok", True)]
    assert "0.86 m reach" in results[0]["message"]
    assert [rid for rid, _ in trajs] == ["good"]


def test_queue_is_bounded_and_refuses_with_busy():
    svc, results, _ = make_service(depth=2)
    svc.submit(json.dumps({"request_id": "solving"}))
    started = threading.Event()
    release = threading.Event()
    plan = svc.planner.plan

    def slow_plan(req):
        started.set()
        release.wait(5.0)
        return plan(req)

    svc.planner.plan = slow_plan
    worker = threading.Thread(target=svc.process_one)
    worker.start()
    assert started.wait(5.0)  # one solve running, the queue empty
    for i in range(4):
        svc.submit(json.dumps({"request_id": f"r{i}"}))
    assert [(r["request_id"], r["status"]) for r in results] == [("r2", "busy"), ("r3", "busy")]
    assert "busy" in results[0]["message"] and svc.queue_length() == 2 and svc.counters["refused_busy"] == 2
    release.set()
    worker.join(5.0)
    assert results[-1]["request_id"] == "solving" and results[-1]["ok"]
    assert [svc.process_one()["request_id"] for _ in range(2)] == ["r0", "r1"]  # FIFO
    svc.submit(json.dumps({"request_id": "r4"}))  # room again
    assert svc.queue_length() == 1


def test_warm_up_reports_states():
    svc, _, _ = make_service()
    assert svc.status("planner", 0.0, 0.0)["state"] == "starting"
    svc.warm_up(["strong"])
    assert [r.task for r in svc.planner.warmed] == ["strong"]
    st = svc.status("planner", 1.0, 1.0)
    assert st["state"] == "ready" and st["queue_depth"] == 2


def test_planner_exception_is_an_error_result_and_service_continues():
    svc, results, _ = make_service()

    def boom(req):
        raise RuntimeError("casadi exploded")

    svc.planner.plan = boom
    svc.submit('{"request_id": "x"}')
    svc.process_one()
    assert results[0]["status"] == "error" and "casadi exploded" in results[0]["message"]
    svc.planner.plan = FakePlanner().plan
    svc.submit('{"request_id": "y"}')
    assert svc.process_one()["ok"]


def test_trajectory_message_follows_the_convention():
    msg = to_joint_trajectory(trajectory_arrays(linear_plan(duration_s=0.01, grid=2)))
    assert msg.joint_names == ["joint1", "joint2", "joint3"]
    assert msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0
    assert len(msg.points) == 11
    p = msg.points[7]
    assert (p.time_from_start.sec, p.time_from_start.nanosec) == (0, 7_000_000)
    np.testing.assert_allclose(p.positions, [0.007, 0.014, 0.021], atol=1e-12)
    np.testing.assert_allclose(p.velocities, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(p.effort, [10.0, 5.0, 1.0])
    assert len(p.accelerations) == 3


def test_decode_request_keeps_valid_requests():
    assert decode_request('{"request_id": "a", "grid": 10}') == {"request_id": "a", "grid": 10}


# --------------------------------------------------------------------------------------------
# The real node as a process, real planner, over topics (ROS_DOMAIN_ID 51: no cross-talk)
# --------------------------------------------------------------------------------------------

DOMAIN_ID = 51
SIGINT_DOMAIN_ID = 101  # the SIGINT test's own planner (no other test file uses it)
READY_TIMEOUT_S = 120.0
SOLVE_TIMEOUT_S = 180.0


class Client:
    """A node in its own rclpy context on DOMAIN_ID that talks to the planner."""

    def __init__(self, domain_id=None):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory

        from purpose_planner.node import LATCHED_QOS, STATUS_QOS

        self.rclpy = rclpy
        self.String = String
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID if domain_id is None else domain_id)
        self.node = rclpy.create_node("test_client", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.results, self.trajectories, self.status = {}, [], []
        self.node.create_subscription(String, "/planner/result", self._on_result, LATCHED_QOS)
        self.node.create_subscription(JointTrajectory, "/planner/trajectory", self.trajectories.append,
                                      LATCHED_QOS)
        self.node.create_subscription(String, "/planner/status",
                                      lambda m: self.status.append(json.loads(m.data)), STATUS_QOS)
        self.pub = self.node.create_publisher(String, "/planner/request", LATCHED_QOS)

    def _on_result(self, msg):
        r = json.loads(msg.data)
        self.results[r["request_id"]] = r

    def spin_until(self, cond, timeout_s, proc=None):
        import time

        t0 = time.monotonic()
        while not cond():
            assert proc is None or proc.poll() is None, f"planner died with {proc.returncode}"
            assert time.monotonic() - t0 < timeout_s, "timed out"
            self.executor.spin_once(timeout_sec=0.05)

    def send(self, text):
        self.pub.publish(self.String(data=text))

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


def _start_planner(log, *params, domain_id=None):
    """The planner node as a process on ``domain_id`` (default DOMAIN_ID) with ``-p`` ``params``,
    and a client on the same domain, once the planner reports ready."""
    import subprocess
    import sys

    from purpose_ros import localhost

    domain_id = DOMAIN_ID if domain_id is None else domain_id
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "purpose_planner.node", "--ros-args", *[a for p in params for a in ("-p", p)]],
            env=localhost.child_env(domain_id), stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    client = Client(domain_id)
    try:
        client.spin_until(lambda: bool(client.status) and client.status[-1]["state"] == "ready",
                          READY_TIMEOUT_S, proc)
    except BaseException:
        _stop_planner(proc, client)
        raise
    return proc, client


def _stop_planner(proc, client):
    client.close()
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def planner_process(tmp_path_factory):
    """One planner shared by the tests that leave it running; each test checks only what it
    caused (counter increments, its own requests and trajectories), in any order."""
    proc, client = _start_planner(tmp_path_factory.mktemp("planner") / "planner.log", "warm_up_tasks:=[strong]")
    try:
        yield proc, client
    finally:
        _stop_planner(proc, client)


BAD_REQUESTS = [
    # (request_id, text, expected status, text the message must contain)
    ("", '{"request_id": "broken", ', "invalid_request", "not valid JSON"),
    ("nan", '{"request_id": "nan", "task": "strong", "payload_kg": NaN}', "invalid_request", "$.payload_kg"),
    ("jump", '{"request_id": "jump", "task": "jump"}', "invalid_request", "$.task"),
    ("far", '{"request_id": "far", "target_m": [0.0, 1.5]}', "infeasible_target", "target_m"),
    ("huge", '{"request_id": "huge", "task": "strong", "grid": 5000}', "invalid_request", "$.grid"),
]


@pytest.mark.graph
def test_planner_node_answers_bad_requests_then_serves_a_valid_one(planner_process):
    from purpose_robot.model import forward_kinematics

    proc, client = planner_process
    client.spin_until(lambda: bool(client.status) and client.status[-1]["state"] == "ready", SOLVE_TIMEOUT_S, proc)
    before = dict(client.status[-1]["counters"])
    n_traj = len(client.trajectories)
    for _, text, _, _ in BAD_REQUESTS:
        client.send(text)
    client.send(json.dumps({"request_id": "good", "task": "strong"}))
    client.spin_until(lambda: "good" in client.results and all(r in client.results for r, *_ in BAD_REQUESTS),
                      SOLVE_TIMEOUT_S, proc)
    for rid, _, status, needle in BAD_REQUESTS:
        res = client.results[rid]
        assert (res["status"], res["ok"]) == (status, False), res
        assert needle in res["message"], res
    good = client.results["good"]
    assert good["ok"] and good["status"] == "ok", good
    assert good["solve_time_s"] > 0
    client.spin_until(lambda: len(client.trajectories) >= n_traj + 1, 30.0, proc)
    assert len(client.trajectories) == n_traj + 1  # no trajectory for any bad request
    traj = client.trajectories[n_traj]
    assert traj.joint_names == ["joint1", "joint2", "joint3"]
    assert (traj.header.stamp.sec, traj.header.stamp.nanosec) == (0, 0)
    assert len(traj.points) == good["n_points"]
    t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in traj.points])
    assert t[0] == 0.0
    np.testing.assert_allclose(np.diff(t)[:-1], 1e-3, atol=1e-9)
    assert t[-1] == pytest.approx(good["metrics"]["duration_s"], abs=1e-6)
    u = np.array([p.effort for p in traj.points])
    # the metric is the plan's exact peak (the torque is linear between knots, which need not fall
    # on the 1 ms samples): the samples reach it to a fraction of the torque change per ms
    peak = np.asarray(good["metrics"]["peak_abs_torque_nm"])
    assert np.all(np.abs(u).max(axis=0) <= peak * (1 + 1e-9))
    np.testing.assert_allclose(np.abs(u).max(axis=0), peak, rtol=1e-3)
    q_end = np.array(traj.points[-1].positions)
    p_end = np.asarray(forward_kinematics(q_end)).ravel()
    np.testing.assert_allclose(p_end, [0.0, 0.86], atol=5e-3)  # the strong task ends upright
    np.testing.assert_allclose(traj.points[0].positions, [0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(traj.points[-1].velocities, [0.0, 0.0, 0.0], atol=1e-3)
    # the result is counted just before the worker goes back to "ready": wait for that status
    client.spin_until(lambda: client.status[-1]["counters"]["ok"] == before["ok"] + 1
                      and client.status[-1]["state"] == "ready", 5.0, proc)
    status = client.status[-1]
    assert status["state"] == "ready" and status["queue_length"] == 0
    assert status["counters"]["invalid"] - before["invalid"] == len(BAD_REQUESTS)
    assert status["counters"]["received"] - before["received"] == 6


@pytest.mark.graph
def test_planner_node_replans_warm_started_from_its_last_plan(planner_process, tmp_path):
    """Through ``scripts/plan_request.py``, the command-line client (a service call)."""
    import subprocess
    import sys

    from purpose_robot.model import forward_kinematics
    from purpose_ros import localhost

    proc, client = planner_process
    # the last ok plan is set here, whatever ran before: a strong plan, which ends fully extended
    n_traj = len(client.trajectories)
    client.send(json.dumps({"request_id": "replan-base", "task": "strong"}))
    client.spin_until(lambda: "replan-base" in client.results, SOLVE_TIMEOUT_S, proc)
    assert client.results["replan-base"]["ok"], client.results["replan-base"]
    client.spin_until(lambda: len(client.trajectories) >= n_traj + 1, 30.0, proc)

    def replan(rid, target):
        out = tmp_path / f"{rid}.json"
        cmd = [sys.executable, "scripts/plan_request.py", "--task", "strong", "--target", *map(str, target),
               "--warm-start", "--id", rid, "--out", str(out)]
        done = subprocess.run(cmd, env=localhost.child_env(DOMAIN_ID), capture_output=True, text=True,
                              timeout=SOLVE_TIMEOUT_S)
        assert done.returncode == 0, done.stderr
        res = json.loads(done.stdout.strip().splitlines()[-1])
        assert json.loads(out.read_text()) == res and res["ok"], res
        return res

    # "replan-base" ends fully extended (singular): the planner declines it as a start for a target inside
    first = replan("replan-1", (0.02, 0.84))
    assert first["warm_started"] is False
    second = replan("replan-2", (0.0, 0.82))  # from replan-1's plan
    assert second["warm_started"] is True
    assert second["iterations"] < first["iterations"]  # started from the plan, not the paper's guess
    client.spin_until(lambda: len(client.trajectories) >= n_traj + 3, 30.0, proc)
    p_end = np.asarray(forward_kinematics(np.array(client.trajectories[-1].points[-1].positions))).ravel()
    np.testing.assert_allclose(p_end, [0.0, 0.82], atol=1e-3)


@pytest.mark.graph
def test_planner_node_exits_cleanly_on_sigint(tmp_path):
    import signal

    # a planner of its own (no warm-up: ready at once) on a domain of its own (the shared one, which
    # stays up for the others, would answer its "ready" on DOMAIN_ID)
    log = tmp_path / "planner.log"
    proc, client = _start_planner(log, "warm_up_tasks:=['']", domain_id=SIGINT_DOMAIN_ID)
    try:
        # Without a warm-up the worker reports "ready" from inside the node's constructor, before
        # the executor spins (a SIGINT then is not handled: reported, not tested here). Wait until
        # the node is spinning: its constructor has logged, and two more statuses came (at least
        # one from the status timer, which only the executor runs).
        client.spin_until(lambda: "planner node up" in log.read_text(), 30.0, proc)
        n = len(client.status)
        client.spin_until(lambda: len(client.status) >= n + 2, 30.0, proc)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    finally:
        _stop_planner(proc, client)


def test_node_parameters_choose_the_compiled_solver_and_its_cache(tmp_path):
    from purpose_planner.node import _default_planner

    assert _default_planner(False, None).options.compiled is False
    compiled = _default_planner(True, str(tmp_path))
    assert compiled.options.compiled is True and compiled.options.cache_dir == str(tmp_path)


@pytest.mark.parametrize("argv, needle", [
    (["--grid", "1000"], "$.grid"),
    (["--payload", "nan"], "payload_kg"),
])
def test_plan_request_refuses_a_bad_request_before_sending(argv, needle):
    import subprocess
    import sys

    from purpose_ros import localhost

    done = subprocess.run([sys.executable, "scripts/plan_request.py", *argv], env=localhost.child_env(DOMAIN_ID),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and needle in done.stderr and "Traceback" not in done.stderr
