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
from purpose_robot.model import arm_model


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


@pytest.mark.parametrize("torque", ["linear", "constant"])
def test_stagewise_layout_round_trips_and_has_the_stage_structure(torque):
    opts = PlannerOptions(torque_interpolation=torque)
    tr = build_transcription("strong", 6, 5, False, REFERENCE_ROBOT, opts)
    w = 1.0 + np.arange(tr.n_w, dtype=float)  # distinct, nonzero values: a copy shows where it came from
    z = tr.to_nlp(w)
    assert z.size == tr.nlp["x"].numel()
    np.testing.assert_array_equal(tr.from_nlp(z), w)
    st = tr.structure
    nx, nu = (10, 33) if torque == "linear" else (7, 33)
    assert st["nx"] == [nx] * 7 and st["nu"] == [nu] * 6 + [0]
    assert st["N"] == 6 and sum(st["nx"]) + sum(st["nu"]) == z.size
    assert sum(st["nx"][1:]) + sum(st["ng"]) == len(tr.lbg) == len(st["equality"])
    # every stage carries the duration T as its 7th state, a copy of w[T] (the first variable)
    assert tr.index()["T"] == 0
    np.testing.assert_array_equal(z[[k * (nx + nu) + 6 for k in range(7)]], w[0])
    if torque == "linear":
        # the knot torque is the state of its stage and the end torque (control) of the one before
        ix = tr.index()
        for k in range(1, 6):
            state = z[k * (nx + nu) + 7: k * (nx + nu) + 10]
            control = z[(k - 1) * (nx + nu) + nx + 30: k * (nx + nu)]
            np.testing.assert_array_equal(state, w[ix["U"] + 3 * k: ix["U"] + 3 * k + 3])
            np.testing.assert_array_equal(control, state)
    # each variable of w is bounded on exactly one of its copies in z (bounds on two copies tied by
    # an equality would be linearly dependent)
    lb, ub = tr.bounds_to_nlp(-w, w)
    bounded = np.isfinite(lb)
    assert np.array_equal(np.sort(tr.order[bounded]), np.arange(tr.n_w))
    assert np.all(np.isfinite(ub) == bounded)


def test_fast_transcription_has_a_braking_phase_with_its_own_duration():
    opts = PlannerOptions(brake_grid=4)
    tr = build_transcription("fast", 6, 5, False, REFERENCE_ROBOT, opts)
    assert tr.phase_grid == (6, 4) and tr.grid == 10 and tr.release_knot == 6
    t = tr.knot_times(np.array([1.2, 0.4]))
    np.testing.assert_allclose(np.diff(t)[:6], 0.2)
    np.testing.assert_allclose(np.diff(t)[6:], 0.1)
    assert t[6] == pytest.approx(1.2) and t[-1] == pytest.approx(1.6)
    # the release rows (45 deg: pd_x - pd_y = 0, pd_x >= 0) belong to the release knot's stage
    n_path = 6 * 5 + 6 * 4 + 6 * 6
    assert tr.structure["ng"][6] == n_path + 2 and tr.structure["ng"][5] == n_path
    assert tr.structure["ng"][10] == 0  # at rest at the end: bounds, no rows
    without = build_transcription("fast", 6, 5, False, REFERENCE_ROBOT, PlannerOptions(brake_grid=0))
    assert without.phase_grid == (6,) and without.structure["ng"][6] == 2


def _lagrange_at(tau: np.ndarray, s: float) -> np.ndarray:
    return np.array([np.prod([(s - tau[m]) / (tau[r] - tau[m]) for m in range(len(tau)) if m != r])
                     for r in range(len(tau))])


def test_envelope_rows_bound_the_motor_torque_on_the_whole_interval():
    """The envelope rows of g are the Bernstein coefficients of e(s) = u + B qdd + c w on each
    interval: at a random point, their extremes bound e sampled densely from the polynomial (an
    independent NumPy evaluation of the interpolant), and the end coefficients are e's ends."""
    robot = REFERENCE_ROBOT
    N, d = 3, 5
    tr = build_transcription("strong", N, d, False, robot, PlannerOptions())
    rng = np.random.default_rng(5)
    T = 1.5
    X = np.hstack([rng.uniform(0.2, 1.0, (N + 1, 3)), rng.uniform(-2.0, 2.0, (N + 1, 3))])
    Xc = X[:-1, None, :] + rng.normal(scale=0.3, size=(N, d, 6))
    Ubar = rng.uniform(-0.8, 0.8, (N + 1, 3))
    w = tr.pack(T, X, Xc, Ubar)
    par = np.concatenate([[0.0, 0.86], [6.0], [0.0, -1.0], [5.0, 5.0, 5.0, 5.0, 0.0, 50.0, 0.0]])
    g = np.asarray(tr.funcs["g"](tr.to_nlp(w), par)).ravel()
    n_path = 6 * d + 6 * (d - 1) + 6 * (d + 1)
    h = T / N
    s = np.linspace(0.0, 1.0, 401)
    Lag = np.array([_lagrange_at(tr.tau, x) for x in s])
    basis = [np.polyfit(tr.tau, np.eye(d + 1)[r], d) for r in range(d + 1)]   # exact: d+1 points
    dLag = np.array([np.polyval(np.polyder(b), s) for b in basis]).T
    acts = robot.actuators
    B = np.array([a.reflected_inertia_kgm2 for a in acts])
    cv = np.array([a.gear_viscous_nms_rad for a in acts])
    slope = np.array([a.peak_torque_nm / a.no_load_speed_rad_s for a in acts])
    k_s = np.array([a.spring_stiffness_nm_rad for a in acts])
    for k in range(N):
        start = k * (10 + n_path) + 10 + 6 * d + 6 * (d - 1)
        coeff = g[start:start + 6 * (d + 1)].reshape(d + 1, 2, 3)
        pts = np.vstack([X[k], Xc[k]])
        qd, qdd = Lag @ pts[:, 3:], dLag @ pts[:, 3:] / h
        u0, u1 = Ubar[k] * robot.u_max, Ubar[k + 1] * robot.u_max
        u = u0 + s[:, None] * (u1 - u0)
        wm = qd + (u1 - u0) / h / k_s
        for row, c in enumerate((cv, cv + slope)):
            e = u + B * qdd + c * wm
            assert np.all(e <= coeff[:, row].max(axis=0) + 1e-6) and np.all(e >= coeff[:, row].min(axis=0) - 1e-6)
            np.testing.assert_allclose(coeff[0, row], e[0], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(coeff[-1, row], e[-1], rtol=1e-6, atol=1e-6)


def _lagrange_at(tau: np.ndarray, s: float) -> np.ndarray:
    return np.array([np.prod([(s - tau[m]) / (tau[r] - tau[m]) for m in range(len(tau)) if m != r])
                     for r in range(len(tau))])


@pytest.mark.parametrize("torque", ["linear", "constant"])
@pytest.mark.parametrize("task", ["strong", "fast", "blend"])
def test_objective_is_torque_cost_plus_pose_terms_at_the_grid_points(task, torque):
    """The compiled objective at a random point equals an independent NumPy evaluation of
    R_t T + sum_k (int_k u' R_u u dt + h R_p(x_k, u_k) / G(x_k)), the pose term at each knot with
    the knot's torque and the motion direction from the knot to the interval polynomial's end;
    the torque integral exact for the interpolation (linear: h/3 (u0'R u0 + u0'R u1 + u1'R u1));
    fast: + R_v / |pd_r|^2 at the release knot, and its braking intervals carry the torque cost
    only; linear: + the hand-over terms W |u_0 - g(q_0)|^2 (and at the end, at rest)."""
    robot = REFERENCE_ROBOT
    N, d = 6, 5
    opts = PlannerOptions(torque_interpolation=torque, brake_grid=3)
    tr = build_transcription(task, N, d, False, robot, opts)
    n_all = tr.grid
    rng = np.random.default_rng(11)
    durations = np.array([2.5, 0.6]) if task == "fast" else np.array([2.5])
    X = np.hstack([rng.uniform([-2.0, 0.3, 0.3], [2.0, 2.5, 2.5], (n_all + 1, 3)),
                   rng.uniform(-2.0, 2.0, (n_all + 1, 3))])
    Xc = X[:-1, None, :] + rng.normal(scale=0.1, size=(n_all, d, 6))
    Ubar = rng.uniform(-0.6, 0.6, (tr.n_torque_knots, 3))
    w = tr.pack(durations, X, Xc, Ubar)
    weights = {"strong": (50.0, 0.0, 0.0), "fast": (0.0, 50.0, 1e6), "blend": (1000.0, 1000.0, 0.0)}[task]
    R_pf, R_pv, R_v = weights
    R_t, R_u, payload, fdir = 5.0, np.array([5.0, 6.0, 7.0]), 6.0, np.array([0.0, -1.0])
    par = np.concatenate([[0.0, 0.86], [payload], fdir, [R_t], R_u, [R_v, R_pf, R_pv]])
    no_pose = np.concatenate([[0.0, 0.86], [payload], fdir, [R_t], R_u, [R_v, 0.0, 0.0]])
    compiled = float(tr.funcs["f"](tr.to_nlp(w), par))
    compiled_no_pose = float(tr.funcs["f"](tr.to_nlp(w), no_pose))

    t = tr.knot_times(durations)
    end = _lagrange_at(tr.tau, 1.0)
    normaliser = radius_normaliser(robot)
    regular, pose = R_t * durations.sum(), 0.0
    for k in range(n_all):
        h = t[k + 1] - t[k]
        q, qd = X[k, :3], X[k, 3:]
        ub0 = Ubar[k]
        ub1 = Ubar[k + 1] if torque == "linear" else ub0
        u0, u1 = ub0 * robot.u_max, ub1 * robot.u_max
        regular += h / 3 * (u0 @ (R_u * u0) + u0 @ (R_u * u1) + u1 @ (R_u * u1))
        if k >= N:
            continue   # the fast task's braking: no pose term
        q_end = end @ np.vstack([X[k], Xc[k]])[:, :3]
        dp = fk_np(q_end[None], robot.lengths_m)[0] - fk_np(q[None], robot.lengths_m)[0]
        v_m = dp / np.sqrt(dp @ dp + opts.direction_eps_m**2)   # the transcription's regularised direction
        J = jacobian_np(q[None], robot.lengths_m)
        p = fk_np(q[None], robot.lengths_m)[0]
        qdbar = qd / robot.qd_max
        beta = float(beta_np(J, fdir[None])[0])
        alpha = float(alpha_np(J, v_m[None])[0])
        if task == "blend":
            beta /= normaliser.max_radius_np("beta", p, fdir)
            alpha /= normaliser.max_radius_np("alpha", p, v_m)
        pose += h * (R_pf * (ub0 @ ub0) / beta + R_pv * (qdbar @ qdbar) / alpha)
    if task == "fast":
        pd = jacobian_np(X[N, :3][None], robot.lengths_m)[0] @ X[N, 3:]
        regular += R_v / (pd @ pd + 1e-2)
    if torque == "linear":
        model = arm_model(robot)
        for k in (0, n_all):
            hold = np.asarray(model.gravity(X[k, :3], payload)).ravel() / robot.u_max
            regular += opts.end_torque_weight * np.sum((Ubar[k] - hold) ** 2)
    assert compiled_no_pose == pytest.approx(regular, rel=1e-9)
    assert compiled - compiled_no_pose == pytest.approx(pose, rel=1e-3)
