"""The motion direction toward the target and the magnitude weights (issue 16 items 3 and 4):
request validation, the options' effect on the NLP computed independently (the Hessian's
couplings; the magnitude factor from this file's own kinematics), and plans that are ok."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from purpose_planner import manipulability as mp
from purpose_planner.collocation import build_transcription
from purpose_planner.errors import InvalidRequest
from purpose_planner.planner import Planner
from purpose_planner.tasks import TABLE_I, PlannerOptions, PlanRequest
from purpose_robot.description import REFERENCE_ROBOT

L = np.asarray(REFERENCE_ROBOT.lengths_m)
G = REFERENCE_ROBOT.gravity_mps2


def jacobian(q: np.ndarray) -> np.ndarray:
    """dp/dq of p = sum L_i (sin a_i, -cos a_i), a_i the cumulative angles (this file's own)."""
    a = np.cumsum(q)
    J = np.zeros((2, 3))
    for i in range(3):
        J[0, i] = np.sum(L[i:] * np.cos(a[i:]))
        J[1, i] = np.sum(L[i:] * np.sin(a[i:]))
    return J


@pytest.mark.parametrize("fields, text", [
    ({"direction_mode": "sideways"}, "direction_mode: expected one of next_point, toward_target"),
    ({"task": "strong", "direction_mode": "toward_target"}, "the strong task has no motion-direction term"),
    ({"pose_magnitude": "yes"}, "pose_magnitude: must be true or false"),
])
def test_bad_options_are_refused_naming_the_field(fields, text):
    with pytest.raises(InvalidRequest) as exc:
        PlanRequest.from_dict(fields).validated()
    assert text in str(exc.value)


def hessian_nnz(tr) -> int:
    return int(ca.hessian(tr.nlp["f"], tr.nlp["x"])[0].nnz())


@pytest.mark.parametrize("task", ["blend", "fast"])
def test_toward_target_couples_fewer_variables_in_the_cost(task):
    """The paper: pointing from each grid point to the target instead of to the next point reduces
    the dependency between decision variables. Measured on the cost's Hessian (a small grid)."""
    opts = PlannerOptions()
    nnz = {mode: hessian_nnz(build_transcription(task, 3, 3, False, REFERENCE_ROBOT, opts, direction=mode))
           for mode in ("next_point", "toward_target")}
    assert nnz["toward_target"] < nnz["next_point"], nnz


def test_default_options_build_the_nlp_of_before():
    opts = PlannerOptions()
    a = build_transcription("blend", 3, 3, False, REFERENCE_ROBOT, opts)
    b = build_transcription("blend", 3, 3, False, REFERENCE_ROBOT, opts, direction="next_point", magnitude=False)

    def ser(tr) -> str:
        return ca.Function("n", [tr.nlp["x"], tr.nlp["p"]], [tr.nlp["f"], tr.nlp["g"]]).serialize()

    assert ser(a) == ser(b)
    c = build_transcription("blend", 3, 3, False, REFERENCE_ROBOT, opts, direction="toward_target")
    assert ser(c) != ser(a)


def test_magnitude_factor_is_one_at_rest_and_the_required_force_ratio_when_accelerating():
    """Strong, one interval: the cost with the magnitude weights minus without is exactly the
    knot's pose term times (r - 1), r = sqrt(|m a_EE - load|^2 + 1) / sqrt(|load|^2 + 1), with the
    EE acceleration a_EE = J qdd (qd = 0 at the knot) from this file's own Jacobian."""
    opts = PlannerOptions()
    off = build_transcription("strong", 1, 3, False, REFERENCE_ROBOT, opts)
    on = build_transcription("strong", 1, 3, False, REFERENCE_ROBOT, opts, magnitude=True)
    m, force = 3.0, np.array([5.0, -3.0 * G])          # the payload's weight and a 5 N push
    fdir = force / np.linalg.norm(force)
    w = TABLE_I["strong"]
    par_off = np.concatenate([[0.3, 0.5], [m], fdir, w.as_vector()])
    par_on = np.concatenate([par_off, force])
    q0, T = np.array([0.4, 0.7, -0.3]), 0.8
    ub0 = np.array([0.2, -0.1, 0.3])
    tau = off.tau

    def w_of(acc: np.ndarray):
        # q(t) = q0 + acc t^2 / 2, qd(t) = acc t: at the knot (t = 0) qd = 0, qdd = acc
        t = tau * T
        X = np.array([np.r_[q0, 0, 0, 0], np.r_[q0 + acc * T**2 / 2, acc * T]])
        Xc = np.array([[np.r_[q0 + acc * tj**2 / 2, acc * tj] for tj in t[1:]]])
        U = np.array([ub0, ub0])
        return off.pack(T, X, Xc, U)

    def cost(tr, par, acc):
        wv = w_of(acc)
        return float(tr.funcs["f"](tr.to_nlp(wv), par))

    rest = np.zeros(3)
    assert cost(on, par_on, rest) == pytest.approx(cost(off, par_off, rest), rel=1e-12)
    acc = np.array([8.0, -12.0, 15.0])
    J = jacobian(q0)
    a_ee = J @ acc
    r = math.sqrt(np.sum((m * a_ee - force) ** 2) + 1.0) / math.sqrt(np.sum(force**2) + 1.0)
    inv_beta = math.sqrt(float(fdir @ J @ J.T @ fdir) + mp.EPS_BETA)
    pose = T * w.R_pf * float(ub0 @ ub0) * inv_beta
    assert cost(on, par_on, acc) - cost(off, par_off, acc) == pytest.approx(pose * (r - 1.0), rel=1e-9)
    assert abs(r - 1.0) > 0.1        # the case tests something


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner()


def test_toward_target_blend_plan_is_ok_and_reaches_the_target(planner):
    plan = planner.plan(PlanRequest(task="blend", direction_mode="toward_target"))
    assert plan.ok, plan.message
    assert plan.metrics["target_error_m"] < 1e-4
    assert plan.request["direction_mode"] == "toward_target"


def test_options_reach_the_phases_transcription_and_the_cache_key():
    """A phases request with both options: its structure key carries them, and the NLP built from
    it evaluates (small grids; the release phase's direction is the constant release direction)."""
    from purpose_planner import phases as ph

    req = PlanRequest.from_dict({"payload_kg": 2.0, "direction_mode": "toward_target", "pose_magnitude": True,
                                 "phases": [
                                     {"task": "blend", "grid": 2, "end": {"type": "rest", "target_m": [-0.4, 0.1]}},
                                     {"task": "fast", "grid": 2, "end": {"type": "release", "angle_deg": 30}}]}
                                ).validated()
    opts = PlannerOptions(brake_grid=2)
    key = ph.structure_key(req, 3, opts)
    assert key[-2:] == ("toward_target", True)
    assert key != ph.structure_key(PlanRequest.from_dict({**req.to_dict(), "direction_mode": "next_point"}
                                                         ).validated(), 3, opts)
    tr = build_transcription(req.task, req.grid, 3, False, REFERENCE_ROBOT, opts, direction="toward_target",
                             magnitude=True, phases=ph.specs(req, opts))
    par = ph.parameters(req, REFERENCE_ROBOT, opts)
    assert tr.nlp["p"].numel() == len(par) == 5 + 12 * 3
    assert tr.release_knot == 4 and tr.phase_end_knots == (2, 4, 6)
    w = np.zeros(tr.n_w)
    w[:3] = 1.0                                       # durations
    z = tr.to_nlp(w)
    assert np.isfinite(float(tr.funcs["f"](z, par))) and np.all(np.isfinite(np.asarray(tr.funcs["g"](z, par))))
