"""The disturbance margin near singular poses (issue 16 item 2): request validation, the margin held
at the planned end pose (checked by an SVD of a finite-difference Jacobian, not the NLP's rows),
and the default plans unchanged; on every shipped robot (issue 15 item 4: the 4-link arm, the
Panda's 3 x 7 Jacobian)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from purpose_planner import tasks as tasks_module
from purpose_planner.arm import default_target, planner_model, planner_robot, reach_centre
from purpose_planner.collocation import N_PARAM
from purpose_planner.errors import InfeasibleTarget, InvalidRequest
from purpose_planner.planner import Planner
from purpose_planner.tasks import (
    PlannerOptions,
    PlanRequest,
    largest_sigma_min,
    max_sigma_min_at_distance,
    max_sigma_min_at_target,
)
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.model import arm_model
from purpose_robot.robot_files import shipped_robot

NEAR_UPRIGHT = (0.0, 0.84)   # 2 cm inside the reach: the largest attainable sigma_min is 0.0884 m
MARGIN = 0.085               # the default plan there ends at 0.081 m: the margin is active
# The default strong plan before the option existed (commit 59d8605, measured): the option off
# must build the same NLP and find the same plan.
DEFAULT_STRONG_DURATION_S = 3.3655370784509877
DEFAULT_STRONG_OBJECTIVE = 3291.6758992374175


def sigma_min_fd(q: np.ndarray, h: float = 1e-6) -> float:
    """Smallest singular value of dp/dq by central differences of the model's forward kinematics."""
    fk = arm_model(REFERENCE_ROBOT).fk
    J = np.empty((2, 3))
    for i in range(3):
        dq = np.zeros(3)
        dq[i] = h
        J[:, i] = (np.asarray(fk(q + dq)).ravel() - np.asarray(fk(q - dq)).ravel()) / (2 * h)
    return float(np.linalg.svd(J, compute_uv=False)[-1])


def objective(plan) -> float:
    return next(p["objective"] for p in reversed(plan.passes) if p["success"])


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner()


@pytest.mark.parametrize("fields, error, text", [
    ({"force_margin_m": 0.0}, InvalidRequest, "force_margin_m: 0.0 m is outside"),
    ({"force_margin_m": -0.05}, InvalidRequest, "force_margin_m: -0.05 m is outside"),
    ({"force_margin_m": 0.4}, InvalidRequest, "force_margin_m: 0.4 m is outside"),
    ({"force_margin_m": math.nan}, InvalidRequest, "force_margin_m: must be finite"),
    ({"force_margin_m": "big"}, InvalidRequest, "force_margin_m: must be a number"),
    ({"force_margin_m": True}, InvalidRequest, "force_margin_m: must be a number"),
    ({"force_margin_on_path": True}, InvalidRequest, "force_margin_on_path: needs force_margin_m"),
    ({"force_margin_m": 0.05, "force_margin_on_path": "yes"}, InvalidRequest, "force_margin_on_path: must be true"),
    # the reference upright target is at full reach: its only end pose is singular
    ({"force_margin_m": 0.05}, InfeasibleTarget, "at full reach"),
    ({"force_margin_m": 0.1, "target_m": list(NEAR_UPRIGHT)}, InfeasibleTarget, "about 0.088 m"),
])
def test_bad_margin_refused_with_the_field_named(fields, error, text):
    with pytest.raises(error) as exc:
        PlanRequest.from_dict({"task": "strong", **fields}).validated()
    assert text in str(exc.value)


def test_attainable_margin_against_an_independent_search():
    """The validation's bound (closed-form self-motion) against random poses' FD-Jacobian SVDs: no
    pose beats the bound at its own distance, and the best of those near 0.84 m comes close to it."""
    rng = np.random.default_rng(1)
    fk = arm_model(REFERENCE_ROBOT).fk
    near = []
    for q in rng.uniform([0.0, 0.0, 0.0], [0.0, math.pi, math.pi], (150, 3)):
        dist = float(np.hypot(*np.asarray(fk(q)).ravel()))
        assert sigma_min_fd(q) <= max_sigma_min_at_distance(REFERENCE_ROBOT, dist) + 1e-6
    for q3 in np.linspace(0.0, 1.0, 400):     # poses near 0.84 m: q2 by bisection on the distance
        lo, hi = 0.0, math.pi
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if float(np.hypot(*np.asarray(fk([0.0, mid, q3])).ravel())) > 0.84 else (lo, mid)
        if abs(float(np.hypot(*np.asarray(fk([0.0, lo, q3])).ravel())) - 0.84) < 1e-6:
            near.append(sigma_min_fd(np.array([0.0, lo, q3])))
    bound = max_sigma_min_at_distance(REFERENCE_ROBOT, 0.84)
    assert max(near) <= bound + 1e-6
    assert bound - max(near) < 1e-3


def test_request_round_trip_and_default_dict_unchanged():
    req = PlanRequest.from_dict({"request_id": "m", "task": "strong", "target_m": list(NEAR_UPRIGHT),
                                 "force_margin_m": MARGIN, "force_margin_on_path": True})
    assert (req.force_margin_m, req.force_margin_on_path) == (MARGIN, True)
    back = PlanRequest.from_dict(req.to_dict())
    assert (back.force_margin_m, back.force_margin_on_path) == (MARGIN, True)
    assert "force_margin_m" not in PlanRequest(task="strong").to_dict()   # off: the request dict of before


def test_default_plan_unchanged(planner):
    """Option off: the default NLP (no margin rows, no extra parameter) and the default plan."""
    req = PlanRequest(task="strong")
    plan = planner.plan(req)
    assert plan.ok
    assert plan.duration_s == pytest.approx(DEFAULT_STRONG_DURATION_S, rel=1e-5)
    assert objective(plan) == pytest.approx(DEFAULT_STRONG_OBJECTIVE, rel=1e-5)
    tr = planner._transcription(req.validated())
    assert tr.force_margin is None and tr.nlp["p"].numel() == N_PARAM
    assert len(planner._parameters(req)) == N_PARAM


def test_margin_held_at_the_end_pose(planner):
    base = planner.plan(PlanRequest(task="strong", target_m=NEAR_UPRIGHT))
    assert base.ok
    assert sigma_min_fd(base.q[-1]) < MARGIN - 1e-3          # without it the plan ends closer to singular
    plan = planner.plan(PlanRequest(task="strong", target_m=NEAR_UPRIGHT, force_margin_m=MARGIN))
    assert plan.ok, plan.message
    assert sigma_min_fd(plan.q[-1]) >= MARGIN - 1e-5
    assert plan.metrics["target_error_m"] < 1e-4
    tr = planner._transcription(PlanRequest(task="strong", target_m=NEAR_UPRIGHT, force_margin_m=MARGIN).validated())
    assert tr.force_margin == "end" and tr.nlp["p"].numel() == N_PARAM + 1
    # the margin costs little here: the objective rises, but by less than 1 %
    assert objective(base) <= objective(plan) + 1e-3 * objective(base)
    assert objective(plan) < 1.01 * objective(base)


def test_margin_on_the_path(planner):
    plan = planner.plan(PlanRequest(task="strong", target_m=NEAR_UPRIGHT, force_margin_m=MARGIN,
                                    force_margin_on_path=True))
    assert plan.ok, plan.message
    assert sigma_min_fd(plan.q[0]) < 1e-6                    # the hanging start is singular, and given
    assert min(sigma_min_fd(q) for q in plan.q[1:]) >= MARGIN - 1e-5


def test_schema_and_cli_take_the_option():
    import json
    import subprocess
    import sys

    import msgs_json

    ok = msgs_json.decode("planning_request", json.dumps({"request_id": "m", "target_m": list(NEAR_UPRIGHT),
                                                          "force_margin_m": MARGIN, "force_margin_on_path": True}))
    assert PlanRequest.from_dict({k: v for k, v in ok.items()}).validated().force_margin_m == MARGIN
    for bad in ({"force_margin_m": 1.5}, {"force_margin_m": 0}, {"force_margin_on_path": 1}):
        with pytest.raises(msgs_json.MessageError) as exc:
            msgs_json.decode("planning_request", json.dumps({"request_id": "m", **bad}))
        assert exc.value.field == "$." + next(iter(bad))
    out = subprocess.run([sys.executable, "-m", "purpose_planner", "plan", "--task", "strong",
                          "--target", "0", "0.84", "--force-margin", "0.5"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "force_margin_m: 0.5 m is outside" in out.stderr


# --------------------------------------------------------------------------- any arm (issue 15 item 4)

FAST_OPTIONS = PlannerOptions(passes=("fatrop",))    # (the SQP pass stops at once after a converged fatrop)
# 4-link arm: 4 cm inside its 0.90 m reach, where the best pose's sigma_min is 0.1386 m (estimate);
# measured: the default plan (grid 12, degree 7) ends at 0.1225 m
PLANAR4_TARGET, PLANAR4_MARGIN = (0.0, 0.86), 0.13
# Panda: its default target (0.75 m from joint 1; best found 0.176 m); the default plan (grid 8)
# ends at 0.1233 m
PANDA_MARGIN = 0.15


def sigma_min_fd_any(robot, q: np.ndarray, h: float = 1e-6) -> float:
    """Smallest singular value of dp/dq by central differences of the robot model's FK (D x n)."""
    fk = planner_model(robot).fk
    cols = []
    for i in range(robot.n_joints):
        dq = np.zeros(robot.n_joints)
        dq[i] = h
        cols.append((np.asarray(fk(q + dq)).ravel() - np.asarray(fk(q - dq)).ravel()) / (2 * h))
    return float(np.linalg.svd(np.stack(cols, axis=1), compute_uv=False)[-1])


@pytest.fixture(scope="module")
def planar4_arm():
    return planner_robot(shipped_robot("planar4_arm"))


@pytest.fixture(scope="module")
def panda_arm():
    return planner_robot(shipped_robot("panda"))


def test_largest_sigma_min_against_random_poses(planar4_arm, panda_arm):
    """The robot-derived range: no random pose (another seed) beats it, and the reference arm's
    search finds the 0.32 m its fixed range names."""
    rng = np.random.default_rng(7)
    for robot in (planar4_arm, panda_arm):
        best = largest_sigma_min(robot)
        qs = rng.uniform(robot.q_min, robot.q_max, (300, robot.n_joints))
        assert max(sigma_min_fd_any(robot, q) for q in qs) <= best + 1e-6
    assert largest_sigma_min(REFERENCE_ROBOT) == pytest.approx(0.3246, abs=5e-4)
    assert 0.40 < largest_sigma_min(planar4_arm) < 0.42 and 0.26 < largest_sigma_min(panda_arm) < 0.28


def test_target_estimate_equals_the_closed_form_on_the_reference_arm(planar4_arm):
    """The numeric best-at-target estimate (used for other arms) against the exact 3-link bound."""
    for dist in (0.84, 0.82, 0.7):
        exact = max_sigma_min_at_distance(REFERENCE_ROBOT, dist)
        assert max_sigma_min_at_target(REFERENCE_ROBOT, (0.0, dist)) == pytest.approx(exact, abs=1e-5)
    # the 4-link arm: the margin of the plan test lies between its default plan and the bound
    assert 0.135 < max_sigma_min_at_target(planar4_arm, PLANAR4_TARGET) < 0.14


@pytest.mark.parametrize("robot_name, fields, error, text", [
    ("planar4_arm", {"force_margin_m": 0.5, "target_m": [0.0, 0.86]}, InvalidRequest,
     "force_margin_m: 0.5 m is outside (0, 0.412] m"),
    ("planar4_arm", {"force_margin_m": -0.1, "target_m": [0.0, 0.86]}, InvalidRequest, "is outside (0,"),
    ("planar4_arm", {"force_margin_m": 0.05}, InfeasibleTarget, "at full reach (0.9000 m from the base"),
    ("planar4_arm", {"force_margin_m": 0.05, "target_m": [0.6, 0.6705]}, InfeasibleTarget, "at full reach"),
    ("planar4_arm", {"force_margin_m": 0.15, "target_m": [0.0, 0.86]}, InfeasibleTarget,
     "0.15 m cannot be kept at the target [0.0, 0.86], 0.860 m from the base"),
    ("panda", {"force_margin_m": 0.3}, InvalidRequest, "force_margin_m: 0.3 m is outside (0, 0.269] m"),
    ("panda", {"force_margin_m": 0.2}, InfeasibleTarget, "above about 0.176 m (a numeric estimate"),
    ("panda", {"force_margin_m": 0.1, "force_margin_on_path": 1}, InvalidRequest, "force_margin_on_path: must be"),
])
def test_bad_margin_refused_on_other_arms(robot_name, fields, error, text):
    robot = planner_robot(shipped_robot(robot_name))
    with pytest.raises(error) as exc:
        PlanRequest.from_dict({"task": "strong", **fields}).validated(robot)
    assert text in str(exc.value)


def test_panda_full_reach_target_refused(panda_arm):
    target = reach_centre(panda_arm) + panda_arm.reach_m * np.array([0.6, 0.0, 0.8]) * (1 - 1e-4)
    with pytest.raises(InfeasibleTarget) as exc:
        PlanRequest(task="strong", target_m=tuple(target.tolist()), force_margin_m=0.05).validated(panda_arm)
    assert "at full reach" in str(exc.value) and "from the first joint" in str(exc.value)


@pytest.mark.parametrize("robot_name, request_fields, margin", [
    ("planar4_arm", {"grid": 12, "degree": 7, "target_m": PLANAR4_TARGET}, PLANAR4_MARGIN),
    ("panda", {"grid": 8}, PANDA_MARGIN),
])
def test_margin_held_at_the_end_pose_on_other_arms(robot_name, request_fields, margin):
    """The 4-link arm and the Panda: without the option the strong plan ends below the margin, with
    it at or above it (FD Jacobian of the robot's FK at the last knot, not the NLP's rows), the
    target reached."""
    planner = Planner(robot=shipped_robot(robot_name), options=FAST_OPTIONS)
    robot = planner.robot
    base = planner.plan(PlanRequest(task="strong", **request_fields))
    assert base.ok, base.message
    assert sigma_min_fd_any(robot, base.q[-1]) < margin - 5e-3
    req = PlanRequest(task="strong", force_margin_m=margin, **request_fields)
    plan = planner.plan(req)
    assert plan.ok, plan.message
    assert sigma_min_fd_any(robot, plan.q[-1]) >= margin - 1e-6
    target = np.array(req.validated(robot).target if "target_m" in request_fields else default_target(robot))
    assert np.linalg.norm(np.asarray(planner_model(robot).fk(plan.q[-1])).ravel() - target) < 1e-4
    tr = planner._transcription(req.validated(robot))
    assert tr.force_margin == "end"


def test_margin_that_cannot_be_kept_says_so(monkeypatch):
    """A margin the validation's estimate lets through but the solver cannot keep: the plan's
    status is solver_failed and its message names the margin (the estimate bypassed here so that
    an infeasible margin reaches the solver; few iterations keep the failure short)."""
    monkeypatch.setattr(tasks_module, "max_sigma_min_at_target", lambda robot, target: 1.0)
    options = PlannerOptions(passes=("fatrop",), fallback=None, fatrop_max_iter=30)
    planner = Planner(robot=shipped_robot("planar4_arm"), options=options)
    plan = planner.plan(PlanRequest(task="strong", grid=6, target_m=PLANAR4_TARGET, force_margin_m=0.25))
    assert plan.status == "solver_failed"
    assert plan.message.startswith("the force margin could not be kept: force_margin_m 0.25 m")
