"""TV-LQR against known answers: linear systems, the DARE, finite differences of the model."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from purpose_control import tvlqr
from purpose_control.evaluation import quintic_reference
from purpose_control.reference import Reference
from purpose_robot.model import arm_model

DT = 1e-3


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of x = [p, v], pdd = u (by hand)."""
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.5 * dt**2], [dt]])


def batch_lqr_gains(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, Qf: np.ndarray,
                    N: int) -> np.ndarray:
    """First-step gain of the N-step LQR by solving it as one least-squares problem (no Riccati).

    Stacking x_k = Phi_k x0 + Gamma_k U, the cost is U'HU + 2 x0'F'U + const, so U* = -H^-1 F x0 and
    the first input is -K_0 x0 with K_0 = (H^-1 F)[:m].
    """
    n, m = B.shape
    Phi = [np.linalg.matrix_power(A, k) for k in range(N + 1)]
    Gam = np.zeros((N + 1, n, N * m))
    for k in range(1, N + 1):
        for j in range(k):
            Gam[k, :, j * m:(j + 1) * m] = Phi[k - 1 - j] @ B
    H = np.kron(np.eye(N), R)
    F = np.zeros((N * m, n))
    for k in range(N + 1):
        W = Qf if k == N else Q
        H += Gam[k].T @ W @ Gam[k]
        F += Gam[k].T @ W @ Phi[k]
    return np.linalg.solve(H, F)[:m]


def test_discretize_double_integrator_is_exact() -> None:
    A_c = np.array([[0.0, 1.0], [0.0, 0.0]])
    B_c = np.array([[0.0], [1.0]])
    A, B = tvlqr.discretize(A_c, B_c, DT)
    A_ref, B_ref = double_integrator(DT)
    np.testing.assert_allclose(A, A_ref, atol=1e-15)
    np.testing.assert_allclose(B, B_ref, atol=1e-18)


def test_discretize_matches_expm_for_large_steps() -> None:
    rng = np.random.default_rng(1)
    A_c = rng.normal(size=(5, 6, 6)) * 30.0
    B_c = rng.normal(size=(5, 6, 3))
    A, B = tvlqr.discretize(A_c, B_c, 0.05)  # norm >> 1/8: scaling and squaring is exercised
    for i in range(5):
        big = np.zeros((9, 9))
        big[:6, :6] = A_c[i] * 0.05
        big[:6, 6:] = B_c[i] * 0.05
        E = scipy.linalg.expm(big)
        np.testing.assert_allclose(A[i], E[:6, :6], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(B[i], E[:6, 6:], rtol=1e-9, atol=1e-9)


def test_finite_horizon_gains_equal_the_batch_solution_on_a_double_integrator() -> None:
    A, B = double_integrator(0.05)
    Q = np.diag([10.0, 1.0])
    R = np.array([[0.1]])
    Qf = np.diag([100.0, 5.0])
    N = 30
    K, P = tvlqr.riccati_backward(np.repeat(A[None], N, 0), np.repeat(B[None], N, 0), Q, R, Qf)
    assert K.shape == (N, 1, 2) and P.shape == (N + 1, 2, 2)
    for k in (0, 7, 20, N - 1):
        # the gain of step k is the first gain of the (N - k)-step problem
        np.testing.assert_allclose(K[k], batch_lqr_gains(A, B, Q, R, Qf, N - k), rtol=1e-8)
    # and the cost-to-go: x0'P_k x0 is the cost of the closed-loop rollout from step k under the
    # gains, summed directly (sum x'Qx + u'Ru over the steps, plus x_N'Qf x_N), for random x0
    rng = np.random.default_rng(7)
    for k in (0, 13, N - 1):
        for x0 in rng.normal(size=(3, 2)):
            x, cost = x0.copy(), 0.0
            for j in range(k, N):
                u = -K[j] @ x
                cost += x @ Q @ x + u @ R @ u
                x = A @ x + B @ u
            cost += x @ Qf @ x
            np.testing.assert_allclose(x0 @ P[k] @ x0, cost, rtol=1e-9)


def test_time_varying_system_matches_batch_at_step_zero() -> None:
    # A time-varying scalar-input system: check step 0 against an explicit backward recursion
    # written independently (textbook form with the full inverse).
    rng = np.random.default_rng(3)
    N = 12
    A = np.eye(3) + 0.05 * rng.normal(size=(N, 3, 3))
    B = 0.1 * rng.normal(size=(N, 3, 2))
    Q = np.diag([1.0, 2.0, 3.0])
    R = np.diag([0.5, 0.2])
    Qf = 4.0 * np.eye(3)
    K, P = tvlqr.riccati_backward(A, B, Q, R, Qf)
    S = Qf.copy()
    for k in range(N - 1, -1, -1):
        G = np.linalg.inv(R + B[k].T @ S @ B[k]) @ B[k].T @ S @ A[k]
        S = Q + G.T @ R @ G + (A[k] - B[k] @ G).T @ S @ (A[k] - B[k] @ G)  # Joseph form
        np.testing.assert_allclose(K[k], G, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(P[k], S, rtol=1e-9, atol=1e-12)  # and the cost-to-go


def test_long_horizon_gain_converges_to_the_dare_gain() -> None:
    A, B = double_integrator(DT)
    Q = np.diag([1e4, 1e1])
    R = np.array([[1.0]])
    N = 4000
    K, _ = tvlqr.riccati_backward(np.repeat(A[None], N, 0), np.repeat(B[None], N, 0), Q, R, np.zeros((2, 2)))
    K_inf, P_inf = tvlqr.dare_gain(A, B, Q, R)
    np.testing.assert_allclose(K[0], K_inf, rtol=1e-6)
    # the final step with Qf = 0 has zero gain: the horizon effect is real
    np.testing.assert_allclose(K[-1], 0.0, atol=1e-12)
    assert np.all(np.abs(np.linalg.eigvals(A - B @ K_inf)) < 1.0)
    # per-step costs are the continuous ones times dt, so at 1 ms the gain is the CARE's: for
    # pdd = u with weights (q1, q2, r): kp = sqrt(q1 / r), kd = sqrt(q2 / r + 2 kp)
    kp = np.sqrt(1e4)
    np.testing.assert_allclose(K_inf[0], [kp, np.sqrt(10.0 + 2 * kp)], rtol=2e-2)


def test_linearization_matches_finite_differences_of_the_model() -> None:
    model = arm_model()
    q = np.array([0.4, 1.1, 0.7])
    qd = np.array([0.5, -1.0, 2.0])
    u = np.array([10.0, -5.0, 3.0])
    A, B = tvlqr.linearize(q[None], qd[None], u[None], 6.0)
    A, B = A[0], B[0]
    h = 1e-6

    def f(x: np.ndarray, uu: np.ndarray) -> np.ndarray:
        return np.r_[x[3:], model.qdd(x[:3], x[3:], uu, 6.0)]

    x = np.r_[q, qd]
    A_fd = np.stack([(f(x + h * e, u) - f(x - h * e, u)) / (2 * h) for e in np.eye(6)], axis=1)
    B_fd = np.stack([(f(x, u + h * e) - f(x, u - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(A[:3, 3:], np.eye(3))
    np.testing.assert_allclose(B[3:], np.linalg.inv(np.asarray(model.mass(q, 6.0))), rtol=1e-9)


def test_constant_equilibrium_reference_gives_the_dare_gain_everywhere() -> None:
    # At rest at an equilibrium with Q_f = P_dare, the finite-horizon schedule is stationary.
    q = np.array([0.3, 0.5, 0.2])
    g = np.asarray(arm_model().gravity(q, 6.0)).ravel()
    n = 200
    ref = Reference(t_s=DT * np.arange(n), q=np.tile(q, (n, 1)), qd=np.zeros((n, 3)), qdd=np.zeros((n, 3)),
                    u_ff=np.tile(g, (n, 1)))
    sched = tvlqr.compute_gains(ref, 6.0)
    assert sched.n_steps == n - 1
    np.testing.assert_allclose(sched.k_lqr, np.broadcast_to(sched.k_hold_lqr, sched.k_lqr.shape), rtol=1e-6)
    np.testing.assert_allclose(sched.u_hold, g, atol=1e-9)
    # eq. (9) sign: feedback = -K_lqr, a restoring (negative) diagonal position gain
    np.testing.assert_allclose(sched.feedback[-1], -sched.k_hold_lqr)
    assert np.all(np.diag(sched.feedback[0][:, :3]) < 0.0)


def test_schedule_of_a_moving_reference_is_time_varying_and_joins_the_hold_gain() -> None:
    ref = quintic_reference(np.array([2.0, 1.0, 0.5]), 1.0, 6.0)
    sched = tvlqr.compute_gains(ref, 6.0)
    assert sched.n_steps == 1000
    assert np.all(np.isfinite(sched.feedback))
    spread = np.abs(sched.feedback[:, 0, 0] - sched.feedback[0, 0, 0]).max()
    assert spread > 10.0  # Nm/rad: the gains follow the configuration
    np.testing.assert_allclose(sched.feedback[-2], sched.feedback[-1], rtol=2e-2, atol=0.5)
    np.testing.assert_allclose(sched.x_hold, np.r_[ref.q[-1], np.zeros(3)])


def test_options_reject_nothing_but_build_matrices() -> None:
    o = tvlqr.LqrOptions(qf_position=(1.0, 2.0, 3.0), qf_velocity=(4.0, 5.0, 6.0))
    assert o.Q.shape == (6, 6) and o.R.shape == (3, 3)
    Qf = o.Qf()
    assert Qf is not None and np.allclose(np.diag(Qf), [1, 2, 3, 4, 5, 6])
    assert tvlqr.LqrOptions().Qf() is None


def test_dare_failure_is_a_named_error() -> None:
    A = np.array([[2.0]])
    B = np.array([[0.0]])  # unstabilisable
    with pytest.raises(tvlqr.GainComputationError):
        tvlqr.dare_gain(A, B, np.eye(1), np.eye(1))
