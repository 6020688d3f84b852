"""The planner for every shipped robot (issue 15 item 4): the 4-link planar arm and the 7-DOF
Panda plan the tasks, sized from the robot; the reference arm's NLP is the one of before.

Each plan is checked on its own, not only by its status: the target reached by the robot's FK
at the dense plan's last sample, the interval error (RK4 of the true dynamics between knots)
within the planner's tolerance, the 1 ms dense plan inside every joint, speed, torque and
actuator-envelope limit, and (fast) the release along the requested direction. Small grids
(10-16 intervals) and the fatrop pass alone keep the file's cost down (docs/robot_model.md
has the times); iteration counts are deterministic, times are not asserted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from purpose_planner.arm import SpatialArm, chain_points, default_target, planner_model, planner_robot
from purpose_planner.errors import InvalidRequest
from purpose_planner.planner import Planner, interval_error, limit_excess
from purpose_planner.tasks import PlannerOptions, PlanRequest
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.robot_files import ROBOTS_DIR, shipped_robot

OPTIONS = PlannerOptions(passes=("fatrop",))    # the SQP pass stops at once after a converged fatrop pass


@pytest.fixture(scope="module")
def planar4() -> Planner:
    return Planner(robot=shipped_robot("planar4_arm"), options=OPTIONS)


@pytest.fixture(scope="module")
def panda() -> Planner:
    return Planner(robot=shipped_robot("panda"), options=OPTIONS)


def _check(planner: Planner, plan, req: PlanRequest) -> None:
    """A plan's own checks, recomputed: converged, accurate, within limits, at its target."""
    robot = planner.robot
    opts = planner.options
    assert plan.ok, (plan.status, plan.message)
    n = robot.n_joints
    assert plan.q.shape[1] == plan.qd.shape[1] == plan.u.shape[1] == n
    e_q, e_qd = interval_error(plan, robot)
    assert e_q <= opts.max_interval_error_q_rad and e_qd <= opts.max_interval_error_qd_rad_s, (e_q, e_qd)
    dense = plan.dense()
    worst, where = limit_excess({**dense, "udot": plan.torque_rate_many(dense["t"] + plan.t[0])}, robot)
    assert worst <= opts.limit_tol, where
    assert np.all(dense["q"] >= robot.q_min - 2e-3) and np.all(dense["q"] <= robot.q_max + 2e-3)
    model = planner_model(robot)
    req = req.validated(robot)
    assert np.allclose(dense["q"][0], req.start_q_rad, atol=1e-9)
    p_end = np.asarray(model.fk(dense["q"][-1])).ravel()
    if req.task != "fast":
        assert np.linalg.norm(p_end - np.array(req.target)) < 1e-4, (p_end, req.target)
        assert np.abs(dense["qd"][-1]).max() < 1e-6          # at rest
    else:
        k = plan.release_index
        pd = np.asarray(model.ee_velocity(plan.q[k], plan.qd[k])).ravel()
        r = (np.array(req.release_direction) if req.release_direction is not None
             else np.array([1.0, 1.0]) / np.sqrt(2.0))
        speed = float(np.linalg.norm(pd))
        assert speed > 1.0 and np.linalg.norm(pd / speed - r) < 1e-4, (pd, r)
        assert np.abs(dense["qd"][-1]).max() < 1e-6          # braked to rest


# --------------------------------------------------------------------------- the reference arm

# The reference arm's default transcriptions, pinned two ways (recorded from the 3-joint-only
# planner, the commit before the N-joint planner, and equal after it).
# 1. sha256 (first 16 hex digits) of the serialised NLP (x, p) -> (f, g): what the compiled-solver
#    cache keys on (collocation.solver_cache_path). Bit for bit on every machine since the interval
#    tables are computed in Python floats (collocation.collocation_tables; before, numpy's LAPACK
#    and BLAS rounded them differently on another CPU: a new machine, AMD EPYC with AVX-512, gave
#    other hashes, 2026-12-24). Re-recorded then, and only a CasADi upgrade may change them again.
#    Blend is not hashed: its normaliser is fitted from workspace samples with numpy's vectorised
#    sin/cos/log and LAPACK, whose last bits depend on the CPU's instruction set.
# 2. Every one, blend too: f and two sums of g at a fixed point, to 1e-9 relative: any change of a
#    cost term or a row moves them by far more, a CPU's rounding by about 1e-15.
REFERENCE_NLP_SHA = {
    ("strong", 20, True, None): "e164b6f700b9796e",      # the default strong NLP (compiled and cached)
    ("strong", 6, True, None): "d75621d47408224c",
    ("fast", 6, False, None): "a89ea7edf32462e5",
    ("strong", 6, False, "end"): "2d23ab722c7d390b",     # with the force margin's rows
}
REFERENCE_NLP_VALUES = {   # (n_x, n_p, n_g): f, sum_i (-1)^i (1 + i mod 7) g_i, sum |g_i|
    ("strong", 20, True, None): ((870, 12, 2000), (7.604958016784366, 59465.250009747135, 1052318.7167740716)),
    ("strong", 6, True, None): ((268, 12, 600), (7.079416368488477, 2702.279263788786, 124581.88934051966)),
    ("fast", 6, False, None): ((539, 12, 1214), (3.865438203981302, 2085.2769824530906, 185820.45140479342)),
    ("blend", 6, True, None): ((268, 12, 600), (7.126909621760335, 2702.279263788786, 124581.88934051966)),
    ("strong", 6, False, "end"): ((268, 13, 604), (7.079416368488477, 2711.8712303631296, 124589.3645890187)),
}
NLP_CASADI = "3.8.2"


# Built in a fresh process, as a planner node computes its cache keys at start: inside the test
# session the blend NLP's serialisation depends on what other tests built before (measured: a
# different hash after the full suite, the recorded one alone), so the key is what a new process sees.
_HASH_SCRIPT = """
import hashlib, json, math, sys
import casadi as ca
import numpy as np
from purpose_planner.collocation import build_transcription
from purpose_planner.tasks import PlannerOptions
from purpose_robot.description import REFERENCE_ROBOT
out = []
for task, grid, fixed, margin in json.loads(sys.argv[1]):
    tr = build_transcription(task, grid, 5, fixed, REFERENCE_ROBOT, PlannerOptions(), margin)
    fn = ca.Function("nlp", [tr.nlp["x"], tr.nlp["p"]], [tr.nlp["f"], tr.nlp["g"]])
    nx, n_p = fn.size1_in(0), fn.size1_in(1)
    x = [0.4 * math.sin(1.0 + 0.7 * i) + (1.0 if i == 0 else 0.0) for i in range(nx)]
    p = [1.0 + 0.2 * math.cos(0.3 * i) for i in range(n_p)]
    f, g = fn(x, p)
    g = np.asarray(g).ravel()
    w = np.array([(-1.0) ** i * (1 + i % 7) for i in range(len(g))])
    out.append([hashlib.sha256(fn.serialize().encode()).hexdigest()[:16], tr.n_joints, tr.dims,
                [nx, n_p, len(g)], [float(f), float(g @ w), float(np.abs(g).sum())]])
print(json.dumps(out))
"""


def test_reference_arm_nlp_is_the_one_of_before():
    if not ca.__version__.startswith(NLP_CASADI):
        pytest.skip(f"hashes recorded with CasADi {NLP_CASADI}, this is {ca.__version__}")
    keys = list(REFERENCE_NLP_VALUES)
    run = subprocess.run([sys.executable, "-c", _HASH_SCRIPT, json.dumps(keys)], capture_output=True, text=True,
                         timeout=600, check=False)
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout.strip().splitlines()[-1])
    for key, (sha, n_joints, dims, sizes, values) in zip(keys, got, strict=True):
        assert n_joints == 3 and dims == 2
        want_sizes, want_values = REFERENCE_NLP_VALUES[key]
        assert tuple(sizes) == want_sizes, key
        np.testing.assert_allclose(values, want_values, rtol=1e-9, err_msg=str(key))
        if key in REFERENCE_NLP_SHA:
            assert sha == REFERENCE_NLP_SHA[key], key


def test_the_interval_tables_are_exact_and_the_same_on_other_cpus():
    """collocation_tables: the Lagrange derivative matrix differentiates polynomials of degree d
    exactly, the Gauss weights integrate degree 2d - 1, the Bernstein inverse inverts; and the
    strong NLP's hash is the same with OpenBLAS forced to other CPU kernels (the LAPACK and BLAS
    that changed it before)."""
    from purpose_planner.collocation import bernstein_matrix, collocation_tables

    for d in range(1, 10):
        tau, C, D_end, w, inv = collocation_tables(d)
        for k in range(d + 1):
            np.testing.assert_allclose(C.T @ tau**k, k * tau ** max(k - 1, 0), atol=1e-12)
            assert abs(D_end @ tau**k - 1.0) < 1e-12
        for k in range(2 * d):
            assert abs(w @ tau[1:] ** k - 1.0 / (k + 1)) < 1e-13, (d, k)
        np.testing.assert_allclose(inv @ bernstein_matrix(tau, d), np.eye(d + 1), atol=1e-11)
    key = [["strong", 6, True, None]]
    for core in ("Prescott", "Sandybridge"):
        env = {**os.environ, "OPENBLAS_CORETYPE": core}
        run = subprocess.run([sys.executable, "-c", _HASH_SCRIPT, json.dumps(key)], capture_output=True, text=True,
                             timeout=600, check=False, env=env)
        assert run.returncode == 0, run.stderr
        sha = json.loads(run.stdout.strip().splitlines()[-1])[0][0]
        assert sha == REFERENCE_NLP_SHA[("strong", 6, True, None)], core


def test_planner_takes_a_robot_model_and_keeps_the_planar_robot():
    assert Planner().robot is REFERENCE_ROBOT
    assert Planner(robot=shipped_robot("reference_arm")).robot == REFERENCE_ROBOT
    assert isinstance(Planner(robot=shipped_robot("panda")).robot, SpatialArm)
    # the reference request is not rewritten for the reference arm
    req = PlanRequest(task="strong")
    assert req.validated(REFERENCE_ROBOT) is req


# --------------------------------------------------------------------------- requests sized by the robot

@pytest.mark.parametrize(("robot", "fields", "words"), [
    ("planar4_arm", {"start_q_rad": [0.1, 0.2, 0.3]}, "start_q_rad: expected 4 numbers for this robot (4 joints"),
    ("planar4_arm", {"target_m": [0.1, 0.2, 0.3]}, "target_m: expected 2 numbers for this robot (4 joints, planar"),
    ("panda", {"target_m": [0.3, 0.5]}, "target_m: expected 3 numbers for this robot (7 joints, spatial"),
    ("panda", {"external_force_n": [0.0, 1.0]}, "external_force_n: expected 3 numbers"),
    ("panda", {"task": "fast", "release_direction": [1.0, 0.0, 1.0]},
     "release_direction: [1.0, 0.0, 1.0] is not a unit"),
    ("panda", {"weights": {"R_u": [5.0, 5.0, 1.0]}}, "weights.R_u: expected 7 numbers"),
    ("panda", {"force_margin_m": 0.5}, "force_margin_m: 0.5 m is outside (0, 0.269] m (the largest"),
    ("reference_arm", {"target_m": [0.1, 0.2, 0.3]}, "target_m: expected 2 numbers for this robot (3 joints"),
    ("reference_arm", {"task": "fast", "release_direction": [1.0, 0.0]}, "release_direction: a planar arm"),
])
def test_requests_of_the_wrong_size_for_the_robot_are_refused_clearly(robot, fields, words):
    arm = planner_robot(shipped_robot(robot))
    with pytest.raises(InvalidRequest) as err:
        PlanRequest.from_dict(fields).validated(arm)
    assert words in str(err.value)


def test_robot_defaults():
    panda = planner_robot(shipped_robot("panda"))
    req = PlanRequest(task="strong").validated(panda)
    assert len(req.start_q_rad) == 7 and len(req.target) == 3 and len(req.task_weights.R_u) == 7
    assert req.payload == 3.0
    assert np.allclose(req.target, default_target(panda))
    fast = PlanRequest(task="fast").validated(panda)
    assert np.allclose(fast.release_direction, [2**-0.5, 0.0, 2**-0.5])
    four = planner_robot(shipped_robot("planar4_arm"))
    req4 = PlanRequest(task="strong").validated(four)
    assert req4.start_q_rad == (0.0,) * 4 and req4.target == (0.0, 0.9)    # the reference's upright, scaled
    # the collocation degree: 3 for a spatial arm's strong and blend (arm.default_degree), an
    # explicit one kept, the planner's 5 for the rest
    assert req.degree == 3 and PlanRequest(task="blend").validated(panda).degree == 3
    assert fast.degree is None and PlanRequest(task="strong", degree=5).validated(panda).degree == 5
    assert req4.degree is None and PlanRequest(task="strong").validated(REFERENCE_ROBOT).degree is None
    # a request to the planner node without a grid: the robot's for its task (arm.default_grid)
    from purpose_planner.node import _default_parse_request

    assert _default_parse_request({"task": "fast"}, panda).grid == 12
    assert _default_parse_request({"task": "fast", "grid": 20}, panda).grid == 20
    assert _default_parse_request({"task": "strong"}, four).grid == 30
    assert _default_parse_request({"task": "fast"}).grid == 20


def test_spatial_fk_equals_pinocchio():
    pin = pytest.importorskip("pinocchio")
    arm = planner_robot(shipped_robot("panda"))
    model = pin.buildModelFromUrdf(str(ROBOTS_DIR / "panda.urdf"))
    data = model.createData()
    frame = model.getFrameId("panda_link8")
    fk = planner_model(arm).fk
    assert np.allclose(np.asarray(fk(np.zeros(7))).ravel(), [0.088, 0.0, 0.926], atol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(arm.q_min, arm.q_max)
        pin.framesForwardKinematics(model, data, q)
        assert np.allclose(np.asarray(fk(q)).ravel(), data.oMf[frame].translation, atol=1e-12)


def test_spatial_chain_points_are_the_joint_origins():
    """The stick figure the plots draw: every joint's origin (Pinocchio's joint placements), and
    the payload frame last (the FK)."""
    pin = pytest.importorskip("pinocchio")
    arm = planner_robot(shipped_robot("panda"))
    model = pin.buildModelFromUrdf(str(ROBOTS_DIR / "panda.urdf"))
    data = model.createData()
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = rng.uniform(arm.q_min, arm.q_max)
        pin.forwardKinematics(model, data, q)
        pts = chain_points(arm, q)
        assert pts.shape == (8, 3)
        joints = np.array([data.oMi[model.getJointId(name)].translation for name in arm.joint_names])
        np.testing.assert_allclose(pts[:7], joints, atol=1e-12)
        np.testing.assert_allclose(pts[7], np.asarray(planner_model(arm).fk(q)).ravel(), atol=1e-15)


# --------------------------------------------------------------------------- plans

PLANAR4_REQUESTS = {
    # (the lift to upright needs 30 intervals on this arm: docs/robot_model.md; a shorter lift here)
    "strong": PlanRequest(task="strong", grid=16, payload_kg=2.0, target_m=(0.35, -0.55)),
    "blend": PlanRequest(task="blend", grid=16, payload_kg=4.0, target_m=(0.45, 0.55)),
}
# The fast task on the 4-link arm and on the Panda plans too (docs/robot_model.md: the CLI runs and
# `bench/bench_planner.py --robots`), but its uncompiled solves take minutes on this 2-core machine,
# outside CI's 20 min: the tests keep one task per arm kind that exercises the same N-joint rows
# (the release rows are the reference arm's, tested in tests/test_planner.py).


@pytest.mark.parametrize("task", list(PLANAR4_REQUESTS))
def test_planar4_arm_plans(planar4, task):
    req = PLANAR4_REQUESTS[task]
    plan = planar4.plan(req)
    _check(planar4, plan, req)


PANDA_REQUESTS = {
    # blend carries both pose terms (strong's force and fast's velocity radii in 3-D) and the 3-D
    # normaliser's B-spline as a call node in the SX stages (before: no SX expansion, no blend);
    # the Panda's strong plan is left to bench/bench_planner.py --robots for CI's time
    "blend": PlanRequest(task="blend", grid=10),
}


@pytest.mark.parametrize("task", list(PANDA_REQUESTS))
def test_panda_plans(panda, task):
    req = PANDA_REQUESTS[task]
    plan = panda.plan(req)
    _check(panda, plan, req)
    assert plan.q.shape[1] == 7 and len(plan.metrics["ee_final_position_m"]) == 3
