"""The graph for any robot (issue 15 item 4): ``run_stack.py --robot ARM.urdf --actuators ARM.yaml``
(or ``--robot-name``) gives the robot's files to every node, writes the planner's defaults for
that robot into the request, and sizes the summary and the bag analysis from the robot.

ROS-free: the option checks (exit 2, one line), the children's command lines, the summary of a
synthetic perfect run of the 7-joint Panda (3-D EE) and the analysis of a 4-link recording.
One process run (domain 160): the 4-link planar arm's strong task planned by the planner node,
executed on the simulated SEA arm in simulated time, at the target. The Panda's run through the
planner node is the check ``bench/bench_graph_robots.py`` (its uncompiled solvers take minutes
to build on a fresh clone: docs/robot_model.md "The Panda end to end").
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from purpose_robot.robot_files import ROBOTS_DIR, shipped_robot
from purpose_tools import analyze_bag
from purpose_tools import bag_analysis as ba
from purpose_tools import graph as _graph
from purpose_tools import stack as run_stack

REPO = Path(__file__).resolve().parent.parent
DOMAIN_ID = 160
RUN_TIMEOUT_S = 420.0
TARGET_TOLERANCE_M = 0.02


def _refused(capsys, *argv: str) -> str:
    """run_stack refuses ``argv`` before starting anything: exit 2 and one line on stderr."""
    args = run_stack.parse_args([*argv, "--domain-id", str(DOMAIN_ID)])
    assert run_stack.run(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("argv, words", [
    (("--robot", str(ROBOTS_DIR / "panda.urdf")), "--robot and --actuators go together"),
    (("--actuators", str(ROBOTS_DIR / "panda.actuators.yaml")), "--robot and --actuators go together"),
    (("--robot-name", "panda", "--robot", str(ROBOTS_DIR / "panda.urdf")), "not with --robot"),
    (("--robot", "/nonexistent/arm.urdf", "--actuators", str(ROBOTS_DIR / "panda.actuators.yaml")),
     "/nonexistent/arm.urdf: no such file"),
    (("--robot", str(ROBOTS_DIR / "planar4_arm.urdf"), "--actuators", str(ROBOTS_DIR / "panda.actuators.yaml")),
     "is not a link of"),
    (("--robot-name", "planar4_arm", "--target", "0.1", "0.5", "0.2"), "planar4_arm is planar: X Y, got 3"),
    (("--robot-name", "panda", "--target", "0.3", "0.5"), "panda is spatial: X Y Z, got 2"),
    (("--robot-name", "panda", "--start", "0", "0", "0"), "panda has 7 joints, got 3 angles"),
    (("--robot-name", "planar4_arm", "--scenario", "push"), "--scenario runs the reference arm only"),
    (("--robot-name", "planar4_arm", "--replan"), "--replan runs the reference arm only"),
    (("--target", "0.1", "0.5", "0.2"), "the reference arm is planar"),
])
def test_bad_robot_options_are_refused_in_one_line(capsys, argv, words):
    err = _refused(capsys, *argv)
    assert words in err and "Traceback" not in err


def test_every_node_gets_the_robot_files_and_the_driver_starts_where_the_plan_does():
    args = run_stack.parse_args(["--robot-name", "panda", "--sim-time", "--markers", "--separate-loops"])
    model = run_stack.load_run_robot(args)
    assert model.n_joints == 7
    # its uncompiled solvers take minutes to build on a fresh start (docs/robot_model.md)
    assert args.startup_timeout == run_stack.ROBOT_STARTUP_TIMEOUT_S > run_stack.STARTUP_TIMEOUT_S
    req = {"request_id": "r", "task": "strong", "start_q_rad": [0.1] * 7, "payload_kg": 2.0}
    cmds = run_stack.child_commands(args, req)
    assert set(cmds) == {"driver", "tracker", "planner", "viz"}
    for name, cmd in cmds.items():
        assert f"robot_urdf:={ROBOTS_DIR / 'panda.urdf'}" in cmd, name
        assert f"robot_actuators:={ROBOTS_DIR / 'panda.actuators.yaml'}" in cmd, name
    driver = cmds["driver"]
    assert "initial_q_rad:=[0.1,0.1,0.1,0.1,0.1,0.1,0.1]" in driver and "payload_kg:=2.0" in driver
    # the reference arm: no robot parameter anywhere (every node at its default)
    ref = run_stack.parse_args(["--sim-time"])
    run_stack.load_run_robot(ref)
    assert ref.startup_timeout == run_stack.STARTUP_TIMEOUT_S
    # compiled: the reference arm's passes compile in minutes, a 7-joint arm's in pieces for ~20 min
    compiled = run_stack.parse_args(["--robot-name", "panda", "--compiled-planner"])
    assert compiled.startup_timeout == run_stack.ROBOT_COMPILED_STARTUP_TIMEOUT_S > run_stack.COMPILED_STARTUP_TIMEOUT_S
    assert run_stack.parse_args(["--compiled-planner"]).startup_timeout == run_stack.COMPILED_STARTUP_TIMEOUT_S
    assert not any("robot_urdf" in a for cmd in run_stack.child_commands(ref, {"task": "strong"}).values()
                   for a in cmd)


def _panda_ref(duration_s: float = 1.0) -> dict[str, np.ndarray]:
    q0 = np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.5])
    qf = np.array([0.5, -0.1, -0.3, -1.5, 0.4, 1.3, 1.0])
    t = np.arange(0.0, duration_s + 1e-9, 1e-3)
    s = t / duration_s
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    q = q0 + np.outer(blend, qf - q0)
    qd = np.gradient(q, t, axis=0)
    u = np.outer(np.cos(np.pi * s), np.arange(1.0, 8.0))
    return {"t_s": t, "q": q, "qd": qd, "u": u}


def test_summary_of_a_perfect_panda_run_is_sized_from_the_robot():
    """7 joints, a 3-D EE from the URDF's forward kinematics: a run equal to its plan has no
    tracking error and ends at the target; per-joint figures have 7 entries."""
    model = shipped_robot("panda")
    ref = _panda_ref()
    t0, hold = 50.0, 0.5
    tt = np.arange(0.0, ref["t_s"][-1] + hold, 1e-3)
    cols = {k: np.stack([np.interp(tt, ref["t_s"], ref[k][:, i]) for i in range(7)], axis=1) for k in ("q", "qd", "u")}
    cols["qd"][tt > ref["t_s"][-1]] = 0.0
    joints = {"t_s": tt + t0, "q": cols["q"], "qd": cols["qd"], "effort": cols["u"]}
    p_end = np.asarray(model.dynamics().fk(ref["q"][-1])).ravel()
    assert p_end.shape == (3,)
    np.testing.assert_allclose(_graph.ee_position_m(ref["q"][-1], model), p_end, atol=1e-15)
    result = {"request_id": "r", "n_points": len(ref["t_s"]), "metrics": {"duration_s": 1.0, "target_error_m": 0.0}}
    s = run_stack.summarise("strong", {"target_m": p_end.tolist()}, result, ref, joints, joints, t0, t0 + 1.0,
                            None, None, robot=model)
    assert s["joint_names"] == list(model.joint_names)
    assert s["robot"]["n_joints"] == 7 and s["robot"]["planar"] is False
    assert s["rms_tracking_error_rad"] == pytest.approx(0.0, abs=1e-12)
    assert len(s["max_abs_tracking_error_rad"]) == 7 and len(s["envelope_excess_max_nm"]) == 7
    assert len(s["measured_final_ee_position_m"]) == 3
    assert s["measured_final_ee_error_m"] == pytest.approx(0.0, abs=1e-12)
    # 5 cm off along z at the end: the 3-D distance
    s2 = run_stack.summarise("strong", {"target_m": (p_end + [0, 0, 0.05]).tolist()}, result, ref, joints, joints,
                             t0, t0 + 1.0, None, None, robot=model)
    assert s2["measured_final_ee_error_m"] == pytest.approx(0.05, abs=1e-12)
    assert "final EE error" in run_stack.format_summary(s2)
    # the run's target without one in the request: the planner's (the plan's end), never the reference arm's
    assert run_stack.run_target_m({}, {"metrics": {"ee_final_position_m": p_end.tolist()}}, model) == p_end.tolist()


def _joint_state(names, t_ns, q, qd, tau):
    return SimpleNamespace(name=list(names), position=list(q), velocity=list(qd), effort=list(tau),
                           header=SimpleNamespace(stamp=SimpleNamespace(sec=t_ns // 10**9, nanosec=t_ns % 10**9)))


def test_analysis_of_a_4_link_recording_uses_the_robot():
    """A 4-link recording (the plan's joints in another order than the states'): columns in the
    URDF's order, the EE from its kinematics; without the robot the bag is refused by name."""
    model = shipped_robot("planar4_arm")
    arm = analyze_bag.robot_arm(model)
    names = list(model.joint_names)
    t = np.arange(0.0, 1.0 + 1e-9, 1e-3)
    q = np.outer(t, [0.4, 0.3, 0.2, 0.1])
    qd = np.gradient(q, t, axis=0)
    order = [3, 1, 0, 2]  # the plan lists its joints shuffled
    plan = SimpleNamespace(joint_names=[names[i] for i in order], header=SimpleNamespace(
        stamp=SimpleNamespace(sec=0, nanosec=0)), points=[
        SimpleNamespace(positions=q[k, order], velocities=qd[k, order], effort=np.zeros(4),
                        time_from_start=SimpleNamespace(sec=int(t[k]), nanosec=int(round((t[k] % 1) * 1e9))))
        for k in range(len(t))])
    t0_ns = 5 * 10**9
    tt = np.arange(0.0, 2.0, 1e-3)
    qm = np.outer(np.minimum(tt, 1.0), [0.4, 0.3, 0.2, 0.1])
    states = [(t0_ns + int(round(x * 1e9)), _joint_state(names, t0_ns + int(round(x * 1e9)), qm[i], np.zeros(4),
                                                          np.ones(4))) for i, x in enumerate(tt)]
    status = [(t0_ns, {"state": "executing", "stamp_s": t0_ns * 1e-9, "trajectory": {"t_s": 0.0}}),
              (t0_ns + 10**9, {"state": "holding", "stamp_s": t0_ns * 1e-9 + 1.0})]
    raw = analyze_bag._Raw(plans=[(t0_ns - 10**8, plan)], states=states, status=status)
    rec = analyze_bag.build_recording(raw, -1, arm.joint_names)
    np.testing.assert_allclose(rec.plan_q, q, atol=1e-15)
    metrics = ba.compute_metrics(rec, arm.model)
    assert len(metrics["tracking_rms_rad"]) == 4 and max(metrics["tracking_max_abs_rad"]) < 2e-3
    p_end = np.asarray(model.dynamics().fk(q[-1])).ravel()
    np.testing.assert_allclose(metrics["ee_planned_final_m"], p_end, atol=1e-12)
    assert metrics["ee_error_final_m"] < 1e-9
    assert "joint4" in ba.format_metrics(metrics)
    with pytest.raises(ba.AnalysisError, match="give the run's robot"):
        analyze_bag.build_recording(raw, -1)


def _run_stack(tmp_path: Path, *argv: str) -> tuple[dict, str]:
    """run_stack with ``argv`` in simulated time: (its summary, its output); exit 0 asserted."""
    summary = tmp_path / "summary.json"
    cmd = [sys.executable, str(REPO / "scripts" / "run_stack.py"), *argv, "--sim-time", "--domain-id", str(DOMAIN_ID),
           "--summary-json", str(summary), "--log-dir", str(tmp_path / "logs")]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    return json.loads(summary.read_text()), out


def test_4_link_arm_strong_task_end_to_end_reaches_the_target(tmp_path):
    """run_stack --robot-name planar4_arm --task strong --target 0.3 0.6 --sim-time: the planner
    node plans the 4-link arm's strong task, the rt host executes it on the simulated 4-link SEA
    arm; the arm ends within 2 cm of the target (measured: see docs/robot_model.md "In the
    graph"). The target (0.3, 0.6) m rather than the default upright at full reach: the planner
    core solved it in 16 s at load 10 (grid 20, 1.49 s plan), the default one in 78 s, inaccurate
    at grid 20 (CI's budget)."""
    s, out = _run_stack(tmp_path, "--robot-name", "planar4_arm", "--task", "strong", "--target", "0.3", "0.6",
                        "--grid", "20")
    assert s["joint_names"] == ["joint1", "joint2", "joint3", "joint4"]
    assert s["robot"]["name"] == "planar4_arm" and s["robot"]["n_joints"] == 4
    assert s["target_m"] == [0.3, 0.6] and len(s["max_abs_tracking_error_rad"]) == 4
    assert s["final_ee_error_m"] < TARGET_TOLERANCE_M, out
    assert s["exit_codes"] == {"rt_host": 0, "planner": 0}, out


def test_panda_strong_task_end_to_end_reaches_the_target(tmp_path):
    """run_stack --robot-name panda --task strong --sim-time: the 7-DOF spatial arm's default
    strong lift (3 kg from its ready pose to (0.30, 0, 1.02) m), planned by the planner node at the
    robot's degree 3 (arm.default_degree: a 1.3 s solve here, where degree 5 made this a
    4-9 minute run, docs/robot_model.md) and executed on the simulated 7-joint SEA arm: it ends
    within 2 cm of the 3-D target, inside the actuator envelope, the summary sized from the URDF."""
    s, out = _run_stack(tmp_path, "--robot-name", "panda", "--task", "strong")
    assert s["joint_names"] == [f"panda_joint{i}" for i in range(1, 8)]
    assert s["robot"]["name"] == "panda" and s["robot"]["planar"] is False
    assert len(s["target_m"]) == 3 and len(s["max_abs_tracking_error_rad"]) == 7
    assert s["final_ee_error_m"] < TARGET_TOLERANCE_M, out
    assert max(s["envelope_excess_max_nm"]) == 0.0, out
    assert s["exit_codes"] == {"rt_host": 0, "planner": 0}, out
