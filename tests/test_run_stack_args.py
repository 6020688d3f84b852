"""run_stack's ``--force``: the option -> the planning request (no graph), and the force read back
off a plan the way the tracker reads it (the summary's ``planned_external_force_n``)."""

from __future__ import annotations

import numpy as np
import pytest

import msgs_json
from purpose_control.reference import JointTrajectoryLike, TrajectoryPoint, arm_dynamics
from purpose_control.tvlqr import force_torques
from purpose_robot.description import JOINT_NAMES, REFERENCE_ROBOT
from purpose_tools import stack as run_stack
from purpose_tools.restart import Restarter
from purpose_tools.scenarios import SCENARIOS


def _request(*argv: str) -> dict:
    args = run_stack.parse_args(list(argv))
    run_stack.load_run_robot(args)
    return run_stack.build_request(args, "r1")


@pytest.mark.parametrize("extra", [(), ("--replan",), ("--scenario", "pull"), ("--scenario", "pull", "--replan"),
                                   ("--task", "fast"), ("--target", "0.02", "0.84")])
def test_the_request_carries_the_force(extra: tuple[str, ...]) -> None:
    req = _request("--force", "20", "0", *extra)
    assert req["external_force_n"] == [20.0, 0.0]
    msgs_json.encode("planning_request", req)             # schema-valid as sent
    if "--scenario" in extra:                              # the scenario's task and payload stay
        assert req["task"] == "strong" and req["payload_kg"] == SCENARIOS["pull"].payload_kg
    assert "external_force_n" not in _request(*extra)      # without --force: gravity only, as before


def test_a_restart_re_plan_carries_the_force_too() -> None:
    req = _request("--force", "20", "0", "--restart-failed")
    again = Restarter(run_stack.parse_args([]), None, req)._request_by_id("r1-restart1-1")
    assert again["external_force_n"] == [20.0, 0.0] and again["start_q_rad"] == "current"


@pytest.mark.parametrize("argv, expected", [
    (("--force", "20"), "takes 2 components for the reference arm"),
    (("--force", "20", "0", "1"), "takes 2 components for the reference arm"),
    (("--robot-name", "panda", "--force", "20", "0"), "takes 3 components for panda"),
])
def test_a_force_of_the_wrong_length_is_refused_naming_the_count(argv: tuple[str, ...], expected: str) -> None:
    with pytest.raises(msgs_json.MessageError, match=expected) as exc:
        _request(*argv)
    assert exc.value.field == "$.external_force_n"


def test_a_spatial_robot_takes_three_components() -> None:
    assert _request("--robot-name", "panda", "--force", "1", "2", "3")["external_force_n"] == [1.0, 2.0, 3.0]


@pytest.mark.parametrize("argv", [("--force", "20", "0", "--request", "x.json"),
                                  ("--force", "20", "0", "--phases", "x.json"),
                                  ("--force", "nan", "0")])
def test_force_option_conflicts_are_usage_errors(argv: tuple[str, ...], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        run_stack.parse_args(list(argv))
    assert exc.value.code == 2 and "--force" in capsys.readouterr().err


def _static_hold(force_n: tuple[float, float], payload_kg: float = 6.0) -> JointTrajectoryLike:
    """0.2 s at rest at one pose with the feedforward g(q) - J(q)' F: a plan for F."""
    q = np.array([0.6, 0.4, -0.3])
    g = np.asarray(arm_dynamics(REFERENCE_ROBOT).inverse_dynamics(q, np.zeros(3), np.zeros(3), payload_kg)).ravel()
    u = g - force_torques(q[None], np.asarray(force_n), REFERENCE_ROBOT)[0][0]
    pts = [TrajectoryPoint(q.tolist(), [0.0] * 3, [0.0] * 3, u.tolist(), 1e-3 * k) for k in range(200)]
    return JointTrajectoryLike(list(JOINT_NAMES), pts)


def test_the_summary_reads_the_planned_force_off_the_plan() -> None:
    f = run_stack.planned_force_n(_static_hold((20.0, -5.0)), 6.0)
    assert f is not None and np.allclose(f, [20.0, -5.0], atol=1e-6)
    assert run_stack.planned_force_n(_static_hold((0.0, 0.0)), 6.0) is None     # gravity only
    assert run_stack.planned_force_n(None, 6.0) is None


def test_another_robots_request_carries_its_default_grid() -> None:
    """The robot's grid for the task (arm.default_grid), as the planner CLI uses it: the Panda's
    fast task 12 (20 does not converge), its strong 20, the 4-link arm 30; --grid wins; the
    reference arm's request leaves it to the planner (20)."""
    assert _request("--robot-name", "panda", "--task", "fast")["grid"] == 12
    assert _request("--robot-name", "panda", "--task", "strong")["grid"] == 20
    assert _request("--robot-name", "planar4_arm")["grid"] == 30
    assert _request("--robot-name", "planar4_arm", "--grid", "20")["grid"] == 20
    assert "grid" not in _request("--task", "fast")


def test_a_phases_file_is_checked_against_the_runs_robot(tmp_path) -> None:
    """--phases with --robot-name: the phases are sized by that robot (a spatial arm's 3-D via
    point and release direction), not the reference arm's; the request carries the robot's start."""
    import json

    doc = {"payload_kg": 1.0, "phases": [
        {"task": "strong", "grid": 6, "duration_s": [0.3, 3.0], "end": {"type": "via", "target_m": [0.4, 0.0, 0.6]}},
        {"task": "fast", "grid": 8, "duration_s": [0.3, 3.0],
         "end": {"type": "release", "direction": [2**-0.5, 0.0, 2**-0.5], "speed_mps": 2.0}}]}
    f = tmp_path / "panda_phases.json"
    f.write_text(json.dumps(doc))
    req = _request("--robot-name", "panda", "--phases", str(f))
    assert req["task"] == "fast" and len(req["start_q_rad"]) == 7 and "grid" not in req
    with pytest.raises(msgs_json.MessageError, match="phases"):
        _request("--phases", str(f))                       # the reference arm: 3-D targets refused
