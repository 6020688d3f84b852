"""Transcription details: the Bernstein bound of the limits, the stage-wise solver layout and the
objective (torque cost and pose terms at the grid points)."""

import casadi as ca
import numpy as np
import pytest

from purpose_planner.collocation import bernstein_matrix, build_transcription
from purpose_planner.manipulability import alpha_np, beta_np, fk_np, jacobian_np
from purpose_planner.tasks import PlannerOptions
from purpose_planner.workspace import radius_normaliser
from purpose_robot.description import REFERENCE_ROBOT


def test_bernstein_coefficients_bound_the_collocation_polynomial():
    """Random degree-5 polynomials through the Legendre points: every value on [0, 1] lies
    between the smallest and largest Bernstein coefficient, and the end coefficients are the
    end values."""
    d = 5
    tau = np.append(0.0, ca.collocation_points(d, "legendre"))
    to_bernstein = np.linalg.inv(bernstein_matrix(tau, d))
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 2001)
    dense_basis = bernstein_matrix(s, d)
    for _ in range(200):
        values = rng.normal(size=d + 1) * rng.uniform(0.1, 5.0)
        b = to_bernstein @ values
        p = dense_basis @ b
        np.testing.assert_allclose(bernstein_matrix(tau, d) @ b, values, atol=1e-9)
        assert p.min() >= b.min() - 1e-9 and p.max() <= b.max() + 1e-9
        np.testing.assert_allclose([p[0], p[-1]], [b[0], b[-1]], atol=1e-12)


def test_stagewise_layout_round_trips_and_has_the_stage_structure():
    tr = build_transcription("strong", 6, 5, False, REFERENCE_ROBOT, PlannerOptions())
    w = np.arange(tr.n_w, dtype=float)
    z = tr.to_nlp(w)
    assert z.size == tr.nlp["x"].numel()
    np.testing.assert_array_equal(tr.from_nlp(z), w)
    st = tr.structure
    assert st["N"] == 6 and sum(st["nx"]) + sum(st["nu"]) == z.size
    assert sum(st["nx"][1:]) + sum(st["ng"]) == len(tr.lbg) == len(st["equality"])
    # every stage carries the duration T as its 7th state, a copy of w[0]
    assert np.all(z[[k * (7 + 33) + 6 for k in range(6)]] == 0.0)


def _lagrange_at(tau: np.ndarray, s: float) -> np.ndarray:
    return np.array([np.prod([(s - tau[m]) / (tau[r] - tau[m]) for m in range(len(tau)) if m != r])
                     for r in range(len(tau))])


@pytest.mark.parametrize("task", ["strong", "fast", "blend"])
def test_objective_is_torque_cost_plus_pose_terms_at_the_grid_points(task):
    """The compiled objective at a random point equals an independent NumPy evaluation of
    R_t T + sum_k h (u_k' R_u u_k + R_p(x_k, u_k) / G(x_k)), the pose term at each knot, with the
    motion direction from the knot to the interval polynomial's end (fast: + R_v / |pd_F|^2)."""
    robot = REFERENCE_ROBOT
    N, d = 6, 5
    tr = build_transcription(task, N, d, False, robot, PlannerOptions())
    rng = np.random.default_rng(11)
    T = 2.5
    X = np.hstack([rng.uniform([-2.0, 0.3, 0.3], [2.0, 2.5, 2.5], (N + 1, 3)),
                   rng.uniform(-2.0, 2.0, (N + 1, 3))])
    Xc = X[:-1, None, :] + rng.normal(scale=0.1, size=(N, d, 6))
    Ubar = rng.uniform(-0.6, 0.6, (N, 3))
    w = tr.pack(T, X, Xc, Ubar)
    weights = {"strong": (50.0, 0.0, 0.0), "fast": (0.0, 50.0, 1e6), "blend": (1000.0, 1000.0, 0.0)}[task]
    R_pf, R_pv, R_v = weights
    R_t, R_u, payload, fdir = 5.0, np.array([5.0, 6.0, 7.0]), 6.0, np.array([0.0, -1.0])
    par = np.concatenate([[0.0, 0.86], [payload], fdir, [R_t], R_u, [R_v, R_pf, R_pv]])
    no_pose = np.concatenate([[0.0, 0.86], [payload], fdir, [R_t], R_u, [R_v, 0.0, 0.0]])
    compiled = float(tr.funcs["f"](tr.to_nlp(w), par))
    compiled_no_pose = float(tr.funcs["f"](tr.to_nlp(w), no_pose))

    h = T / N
    end = _lagrange_at(tr.tau, 1.0)
    normaliser = radius_normaliser(robot)
    regular, pose = R_t * T, 0.0
    for k in range(N):
        q, qd = X[k, :3], X[k, 3:]
        u = Ubar[k] * robot.u_max
        q_end = end @ np.vstack([X[k], Xc[k]])[:, :3]
        dp = fk_np(q_end[None], robot.lengths_m)[0] - fk_np(q[None], robot.lengths_m)[0]
        v_m = dp / np.linalg.norm(dp)
        J = jacobian_np(q[None], robot.lengths_m)
        p = fk_np(q[None], robot.lengths_m)[0]
        qdbar = qd / robot.qd_max
        beta = float(beta_np(J, fdir[None])[0])
        alpha = float(alpha_np(J, v_m[None])[0])
        if task == "blend":
            beta /= normaliser.max_radius_np("beta", p, fdir)
            alpha /= normaliser.max_radius_np("alpha", p, v_m)
        regular += h * (u @ (R_u * u))
        pose += h * (R_pf * (Ubar[k] @ Ubar[k]) / beta + R_pv * (qdbar @ qdbar) / alpha)
    if task == "fast":
        pd = jacobian_np(X[N, :3][None], robot.lengths_m)[0] @ X[N, 3:]
        regular += R_v / (pd @ pd + 1e-2)
    assert compiled_no_pose == pytest.approx(regular, rel=1e-9)
    assert compiled - compiled_no_pose == pytest.approx(pose, rel=1e-3)
