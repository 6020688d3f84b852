"""The disturbance margin near singular poses (issue 16 item 2): request validation, the margin held
at the planned end pose (checked by an SVD of a finite-difference Jacobian, not the NLP's rows),
and the default plans unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from purpose_planner.collocation import N_PARAM
from purpose_planner.errors import InfeasibleTarget, InvalidRequest
from purpose_planner.planner import Planner
from purpose_planner.tasks import PlanRequest, max_sigma_min_at_distance
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.model import arm_model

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
    for bad in ({"force_margin_m": 0.5}, {"force_margin_m": 0}, {"force_margin_on_path": 1}):
        with pytest.raises(msgs_json.MessageError) as exc:
            msgs_json.decode("planning_request", json.dumps({"request_id": "m", **bad}))
        assert exc.value.field == "$." + next(iter(bad))
    out = subprocess.run([sys.executable, "-m", "purpose_planner", "plan", "--task", "strong",
                          "--target", "0", "0.84", "--force-margin", "0.5"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "force_margin_m: 0.5 m is outside" in out.stderr
