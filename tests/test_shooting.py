"""The multiple-shooting transcription (purpose_planner.shooting): its dynamics, layout, cost and
optimum against the collocation planner's. Speed is measured in bench/bench_transcriptions.py."""

from __future__ import annotations

import numpy as np
import pytest

from purpose_planner.planner import Planner
from purpose_planner.shooting import ShootingPlanner, build_shooting, forward_dynamics
from purpose_planner.tasks import PlannerOptions, PlanRequest
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.model import arm_model


def test_cramer_forward_dynamics_matches_the_model() -> None:
    model = arm_model(REFERENCE_ROBOT)
    fd = forward_dynamics(REFERENCE_ROBOT)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, qd, u = rng.uniform(-3, 3, 3), rng.uniform(-4, 4, 3), rng.uniform(-60, 60, 3)
        m = float(rng.uniform(0, 6))
        a = np.asarray(fd(q, qd, u, m)).ravel()
        np.testing.assert_allclose(a, model.qdd(q, qd, u, m), rtol=1e-9, atol=1e-9)
        # and it is the inverse of the inverse dynamics
        np.testing.assert_allclose(model.tau(q, qd, a, m), u, atol=1e-8)


def test_pack_unpack_and_first_copy_bounds() -> None:
    st = build_shooting("fast", 20, False, REFERENCE_ROBOT, PlannerOptions())
    N, nx = st.grid, st.nx
    assert (N, nx, st.n_phases) == (26, 11, 2)
    rng = np.random.default_rng(0)
    T, X, U = rng.uniform(0.2, 1, 2), rng.normal(size=(N + 1, 6)), rng.uniform(-1, 1, (N + 1, 3))
    parts = st.unpack(st.pack(T, X, U))
    np.testing.assert_array_equal(parts["X"], X)
    np.testing.assert_array_equal(parts["Ubar"], U)
    np.testing.assert_array_equal(parts["durations"], T)
    lbw = st.layout.pack(np.array([0.3, 0.1]), -np.ones((N + 1, 6)), np.zeros((N, 5, 6)), -np.ones((N + 1, 3)))
    lbz, _ = st.bounds_z(lbw, -lbw)
    # durations and the knot torque bounded in stage 0 only; later knot torques as controls
    assert np.all(np.isfinite(lbz[:nx]))
    assert np.all(np.isinf(lbz[(nx + 3) + 6:(nx + 3) + nx]))
    np.testing.assert_array_equal(lbz[nx:nx + 3], -1.0)
    assert len(lbz) == (N + 1) * nx + N * 3


def test_integrator_tracks_the_true_dynamics() -> None:
    """The stage's 4 RK4 substeps over a 0.15 s interval against a 0.5 ms RK4 of the true model,
    under a linear torque from the hold torque g(q0) (accelerations of the plans' size), at a
    fast state (3 rad/s). (Far from the hold, 100-200 rad/s^2, 4 substeps miss by 0.04 rad and
    1.2 rad/s: the plans' accuracy is measured on forward simulations, in the bench.)"""
    st = build_shooting("strong", 20, False, REFERENCE_ROBOT, PlannerOptions())
    par = np.zeros(12)
    par[2] = 6.0
    x0 = np.array([0.8, -0.4, 0.6, 3.0, -2.0, 1.5])
    u0 = np.asarray(arm_model(REFERENCE_ROBOT).gravity(x0[:3], 6.0)).ravel()
    u1 = u0 + np.array([10.0, -5.0, 3.0])
    T = 0.15 * 20
    xk = np.concatenate([x0, u0 / REFERENCE_ROBOT.u_max, [T]])
    pts = np.asarray(st.funcs["points0"](xk, u1 / REFERENCE_ROBOT.u_max, par)).T   # (5, 6)
    ref = forward_simulation_interval(x0, u0, u1, 0.15, 6.0)
    err = np.abs(pts[-1] - ref)
    assert err[:3].max() < 1e-3 and err[3:].max() < 1e-2, err
    assert np.abs(pts[-1] - x0).max() > 0.3      # it moved (not a trivial pass)


def forward_simulation_interval(x0: np.ndarray, u0: np.ndarray, u1: np.ndarray, h: float, m: float) -> np.ndarray:
    model = arm_model(REFERENCE_ROBOT)
    n = 300
    dt = h / n
    q, qd = x0[:3].copy(), x0[3:].copy()
    for i in range(n):
        def f(qq: np.ndarray, vv: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
            return vv, model.qdd(qq, vv, u0 + (u1 - u0) * s / h, m)
        t = i * dt
        k1 = f(q, qd, t)
        k2 = f(q + dt / 2 * k1[0], qd + dt / 2 * k1[1], t + dt / 2)
        k3 = f(q + dt / 2 * k2[0], qd + dt / 2 * k2[1], t + dt / 2)
        k4 = f(q + dt * k3[0], qd + dt * k3[1], t + dt)
        q = q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        qd = qd + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return np.concatenate([q, qd])


@pytest.fixture(scope="module")
def strong_pair() -> tuple[Planner, object, ShootingPlanner, object]:
    planner = Planner()
    req = PlanRequest(task="strong", target_m=(0.0, 0.84))
    plan = planner.plan(req)
    assert plan.ok
    return planner, plan, ShootingPlanner(Planner()), req


def test_same_cost_at_the_collocation_optimum(strong_pair: tuple) -> None:
    """Both NLPs price the same knots alike: the shooting objective at the collocation plan's
    knots equals the collocation objective (they differ only in v_m's end point and, here,
    not at all for strong, whose pose term has no motion direction)."""
    _, plan, shoot, req = strong_pair
    st, _, lbz, ubz, par = shoot.problem(req)
    z = st.pack(np.array([plan.duration_s]), np.hstack([plan.q, plan.qd]), plan.u / REFERENCE_ROBOT.u_max)
    cost = float(st.funcs["f"](z, par))
    assert cost == pytest.approx(plan.passes[0]["objective"], rel=1e-9)


# The shooting optimum itself (from the collocation optimum: feasible, within the planner's
# interval-error tolerances, 1.2 % below collocation's cost) is measured by
# bench/bench_transcriptions.py, not here: the module is a measured alternative the planner does
# not use, and that solve takes 30-60 s uncompiled (CI's budget is 20 min).
