"""The expected external force on the EE in the planner's dynamics (issue 14, the pull scenario):
M qdd + C qd + g = u + J(q)' F_ext, F_ext from the request's ``external_force_n``.

Numeric checks: a plan made for a 20 N pull, integrated between its knots with the same pull
applied (an independent numpy RK4), reaches its own knots, and without the pull it does not; at
a static pose the planned torque is the gravity-only plan's less J' F; a zero force leaves the
transcription as it was (its serialised NLP; the pinned hashes of the default NLPs are in
tests/test_planner_any_robot.py); the TV-LQR holds and linearises about the planned force.
"""

from __future__ import annotations

import hashlib

import casadi as ca
import numpy as np
import pytest

from purpose_control.reference import Reference
from purpose_control.tvlqr import compute_gains, linearize, planned_external_force
from purpose_planner.collocation import build_transcription, n_base_param
from purpose_planner.planner import Planner, interval_error
from purpose_planner.tasks import PlannerOptions, PlanRequest
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.model import arm_model

PULL_N = (20.0, 0.0)          # the pull scenario's force, +x
OPTIONS = PlannerOptions(passes=("fatrop",))
GRID = 20


def _nlp_hash(tr) -> str:
    f = ca.Function("nlp", [tr.nlp["x"], tr.nlp["p"]], [tr.nlp["f"], tr.nlp["g"]])
    return hashlib.sha256(f.serialize().encode()).hexdigest()[:16]


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner(options=OPTIONS)


@pytest.fixture(scope="module")
def pulled(planner: Planner):
    """The strong lift (hanging to upright) planned for the pull and for gravity alone."""
    with_force = planner.plan(PlanRequest(task="strong", grid=GRID, external_force_n=PULL_N))
    return with_force, planner.plan(PlanRequest(task="strong", grid=GRID))


def _knot_to_knot_error(plan, f_ext: np.ndarray) -> float:
    """Largest |q| miss at the next knot of a numpy RK4 (0.5 ms steps at most, the torque linear
    between the knots, held at each step's midpoint) of M qdd + h = u + J' f_ext, from every knot
    (all intervals side by side)."""
    model = arm_model()
    N = len(plan.t) - 1
    h = np.diff(plan.t)
    n = int(np.ceil(h.max() / 5e-4))
    dt = (h / n)[:, None]
    fd, jac = model.forward_dynamics.map(N), model.jac.map(N)

    def f(qq: np.ndarray, vv: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        J = np.asarray(jac(qq.T)).reshape(2, N, 3).transpose(1, 0, 2)   # (N, 2, 3)
        tau = u + np.einsum("kij,i->kj", J, f_ext)
        return vv, np.asarray(fd(qq.T, vv.T, tau.T, plan.payload_kg)).T

    q, qd = plan.q[:-1].copy(), plan.qd[:-1].copy()
    for i in range(n):
        u = plan.u[:-1] + (i + 0.5) / n * (plan.u[1:] - plan.u[:-1])
        k1 = f(q, qd, u)
        k2 = f(q + 0.5 * dt * k1[0], qd + 0.5 * dt * k1[1], u)
        k3 = f(q + 0.5 * dt * k2[0], qd + 0.5 * dt * k2[1], u)
        k4 = f(q + dt * k3[0], qd + dt * k3[1], u)
        q = q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        qd = qd + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return float(np.abs(q - plan.q[1:]).max())


def test_zero_force_keeps_the_nlp_and_a_force_adds_its_parameters():
    opts = PlannerOptions()
    before = build_transcription("strong", 3, 3, True, REFERENCE_ROBOT, opts)
    off = build_transcription("strong", 3, 3, True, REFERENCE_ROBOT, opts, external_force=False)
    on = build_transcription("strong", 3, 3, True, REFERENCE_ROBOT, opts, external_force=True)
    assert _nlp_hash(off) == _nlp_hash(before)
    assert _nlp_hash(on) != _nlp_hash(before)
    assert before.nlp["p"].shape[0] == n_base_param() and on.nlp["p"].shape[0] == n_base_param() + 2
    assert on.nlp["g"].shape == before.nlp["g"].shape and on.external_force and not before.external_force
    # a zero force is the structure of before (the planner's cache key and parameters)
    p = Planner()
    zero = PlanRequest(task="strong", external_force_n=(0.0, 0.0)).validated()
    pull = PlanRequest(task="strong", external_force_n=PULL_N).validated()
    assert p._structure(zero) == p._structure(PlanRequest(task="strong").validated())
    assert p._structure(pull) == p._structure(zero) + ("external_force",)
    assert len(p._parameters(zero)) == n_base_param()
    np.testing.assert_array_equal(p._parameters(pull, True)[-2:], PULL_N)


def test_a_pulled_plan_integrated_with_the_pull_reaches_its_knots(pulled):
    plan, gravity_only = pulled
    assert plan.ok, plan.message
    assert gravity_only.ok, gravity_only.message
    f = np.array(PULL_N)
    with_pull = _knot_to_knot_error(plan, f)
    without = _knot_to_knot_error(plan, np.zeros(2))
    # the planner's own check integrates with the force, and agrees with the independent one
    assert with_pull == pytest.approx(plan.interval_error_q_rad, rel=0.05, abs=1e-5)
    assert with_pull < 0.01
    assert without > 10 * with_pull           # the pull is in the torques: without it they miss
    assert interval_error(plan)[0] > 10 * plan.interval_error_q_rad
    # the plan's torque carries the pull's share: at the hanging start (held there) g(q) - J' F
    model = arm_model()
    q0 = plan.q[0]
    hold = np.asarray(model.gravity(q0, plan.payload_kg)).ravel() - np.asarray(model.jac(q0)).T @ f
    assert abs(hold[0]) > 15.0
    np.testing.assert_allclose(plan.u[0], hold, atol=2.0)
    np.testing.assert_allclose(gravity_only.u[0], 0.0, atol=0.5)


def test_at_a_static_pose_the_torque_differs_by_jt_f(planner: Planner):
    """At rest at a pose the dynamics rows of the pulled transcription hold with the torque
    gravity's less J' F, and the gravity-only torque misses them by J' F (Nm); the zero-force
    transcription holds with gravity's."""
    req = PlanRequest(task="strong", grid=4, target_m=(0.3, 0.4), external_force_n=PULL_N).validated()
    tr = planner._transcription(req)
    tr0 = planner._transcription(PlanRequest(task="strong", grid=4, target_m=(0.3, 0.4)).validated())
    assert tr.external_force and not tr0.external_force
    q_s = np.array([2.6, -0.3, -0.2])
    model = arm_model()
    g = np.asarray(model.gravity(q_s, req.payload)).ravel()
    JtF = np.asarray(model.jac(q_s)).T @ np.array(PULL_N)
    assert np.abs(JtF).max() > 10.0
    N, d, n = tr.grid, tr.degree, 3
    X = np.tile(np.r_[q_s, np.zeros(n)], (N + 1, 1))
    Xc = np.tile(np.r_[q_s, np.zeros(n)], (N, d, 1))
    u_max = planner.robot.u_max

    def dynamics_rows(t, u: np.ndarray, force: bool) -> np.ndarray:
        w = t.pack(1.0, X, Xc, np.tile(u / u_max, (t.n_torque_knots, 1)))
        rows = np.asarray(t.funcs["g"](t.to_nlp(w), planner._parameters(req, force))).ravel()
        nx, ng = t.structure["nx"][0], t.structure["ng"]
        starts = np.r_[0, np.cumsum([nx + ng[k] for k in range(N)])]
        # per stage: the gap rows, then per collocation point n kinematics rows and n dynamics rows
        return np.stack([rows[s0 + nx + 2 * n * j + n: s0 + nx + 2 * n * (j + 1)]
                         for s0 in starts[:N] for j in range(d)])

    np.testing.assert_allclose(dynamics_rows(tr, g - JtF, True), 0.0, atol=1e-9)
    np.testing.assert_allclose(dynamics_rows(tr, g, True), np.tile(-JtF, (N * d, 1)), atol=1e-9)
    np.testing.assert_allclose(dynamics_rows(tr0, g, False), 0.0, atol=1e-9)


def test_the_tracker_holds_and_linearises_about_the_planned_force(pulled):
    plan, gravity_only = pulled
    payload = plan.payload_kg
    ref, ref0 = Reference.from_plan(plan), Reference.from_plan(gravity_only)
    f = planned_external_force(ref, payload)
    assert f is not None and np.allclose(f, PULL_N, atol=0.5)
    assert planned_external_force(ref0, payload) is None       # a gravity-only plan: none
    gains = compute_gains(ref, payload)
    model = arm_model()
    q_end = ref.q[-1]
    hold = np.asarray(model.gravity(q_end, payload)).ravel() - np.asarray(model.jac(q_end)).T @ f
    np.testing.assert_allclose(gains.u_hold, hold, atol=1e-9)   # the hold carries the pull
    g0 = compute_gains(ref0, payload)
    np.testing.assert_allclose(g0.u_hold, np.asarray(model.gravity(ref0.q[-1], payload)).ravel(), atol=1e-9)
    # the linearisation with the force: A's q columns by finite differences of M^-1 (u + J' F - h)
    k = len(ref.t_s) // 2
    q, qd, u = ref.q[k], ref.qd[k], ref.u_ff[k]
    A, _ = linearize(q[None], qd[None], u[None], payload, external_force_n=f)

    def qdd(qq: np.ndarray) -> np.ndarray:
        return model.qdd(qq, qd, u + np.asarray(model.jac(qq)).T @ f, payload)

    eps = 1e-6
    fd = np.stack([(qdd(q + eps * e) - qdd(q - eps * e)) / (2 * eps) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(A[0, 3:, :3], fd, atol=1e-5)
    A_plain, _ = linearize(q[None], qd[None], u[None], payload)
    assert np.abs(A_plain[0, 3:, :3] - fd).max() > 1e-2      # (without it the q columns differ)


def test_a_replan_with_the_estimated_pull_carries_it_in_its_dynamics(pulled, planner: Planner):
    """From the gravity-only plan, 0.3 s in, with the estimate 20 N: real-time iterations on one
    knot approach a plan consistent with the pull (the first steps are not usable: the fixed first
    knot torque is the gravity-only feedforward in force), and a full re-solve reaches one."""
    from purpose_planner import replan as rp

    _, plan0 = pulled
    req = PlanRequest(task="strong", grid=GRID)
    lx, lg, _ = rp.initial_multipliers(planner, req, plan0)
    in_force = rp.InForce(plan0, 0.0, lx, lg)
    q, qd, _, _ = plan0.sample(plan0.t[0] + 0.3)
    opts = rp.ReplanOptions(method="rti", lead_s=0.05)
    it: rp.InForce | None = None
    viols = []
    for _ in range(5):
        res = rp.replan(planner, req, in_force, 0.3, q, qd, opts, external_force_n=PULL_N, iterate=it)
        assert res.candidate is not None and res.lam is not None, res.status
        viols.append(res.violation)
        it = rp.InForce(res.candidate, res.splice_s, *res.lam)
    # the first step is far from feasible (the loop's next sample re-solves fully); the iterations
    # close the gap (10.7, 6.4, 2.4, 0.33, 0.016 Nm measured; 0.0095 after 10)
    assert viols[0] > rp.RTI_FALLBACK_VIOLATION and all(b < a for a, b in zip(viols, viols[1:], strict=False))
    assert viols[-1] < viols[0] / 100, viols
    assert res.candidate is not None
    e_pull, e_none = interval_error(res.candidate, external_force_n=PULL_N)[0], interval_error(res.candidate)[0]
    assert e_pull < 0.01 < e_none
    full = rp.replan(planner, req, in_force, 0.3, q, qd, opts, external_force_n=PULL_N, full=True)
    assert full.ok and full.method == "full" and full.plan is not None, full.status
    assert interval_error(full.plan, external_force_n=PULL_N)[0] < 1e-3 < interval_error(full.plan)[0]
    # the end at rest, upright: the pull's share there is J' F (gravity's is 0)
    model = arm_model()
    JtF = np.asarray(model.jac(full.plan.q[-1])).T @ np.array(PULL_N)
    assert np.abs(full.plan.u[-1] + JtF).max() < 0.2 * np.abs(JtF).max()


def test_the_replan_loop_puts_the_estimated_force_into_the_dynamics(pulled, planner: Planner):
    """The tracker status's estimate (payload, force) reaches the re-plan's dynamics: the
    published segment is consistent with the pull and ends holding against it."""
    import threading

    from purpose_planner.replan import ReplanOptions
    from purpose_planner.replan_loop import ReplanLoop

    _, plan0 = pulled
    req = PlanRequest(task="strong", grid=GRID)
    published: list = []
    loop = ReplanLoop(planner, ReplanOptions(method="full", lead_s=0.5),
                      lambda p, s, tag: published.append((p, s)), threading.Lock())
    loop.start_session(req, plan0)
    q, qd, _, _ = plan0.sample(plan0.t[0] + 0.5)
    loop.on_tracker_status({"stamp_s": 0.5, "state": "executing", "trajectory": {"t_s": 0.5},
                            "measured": {"q_rad": q.tolist(), "qd_rad_s": qd.tolist()},
                            "estimate": {"payload_kg": 6.0, "force_n": list(PULL_N)}})
    res = loop.sample()
    assert res is not None and res.ok and len(published) == 1, None if res is None else res.status
    seg = published[0][0]
    assert tuple(seg.request["external_force_n"]) == PULL_N
    assert interval_error(seg, external_force_n=PULL_N)[0] < 1e-3 < interval_error(seg)[0]
    f = planned_external_force(Reference.from_plan(seg), 6.0)
    assert f is not None and np.allclose(f, PULL_N, atol=0.5)
