"""The TV-LQR linearisation of a robot from its URDF (issue 15): from the derivatives of the
generic RNEA with numeric 7x7 solves, not the symbolic M^-1 (115.6 k SX instructions on the
Panda, ~5 min of gcc on a machine's first run). It must equal the Jacobian of the URDF forward
dynamics, and the tracker's fast path must not need a compiler for it."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from purpose_control import tvlqr
from purpose_control.reference import Reference, UrdfArm
from purpose_robot.robot_files import shipped_robot


@pytest.fixture(scope="module", params=["panda", "planar4_arm"])
def arm(request):
    return UrdfArm(shipped_robot(request.param))


def _symbolic_jacobians(arm: UrdfArm) -> ca.Function:
    """d/dx [qd; M^-1 (u - h)] and d/du, by AD of the URDF dynamics' own forward dynamics."""
    n = arm.n_joints
    q, qd, u = (ca.SX.sym(s, n) for s in ("q", "qd", "u"))
    m = ca.SX.sym("m")
    f = ca.vertcat(qd, arm.dynamics.forward_dynamics(q, qd, u, m))
    return ca.Function("symbolic", [q, qd, u, m], [ca.jacobian(f, ca.vertcat(q, qd)), ca.jacobian(f, u)])


def test_urdf_linearisation_equals_the_forward_dynamics_jacobian(arm):
    n = arm.n_joints
    rng = np.random.default_rng(7)
    k = 6
    q = rng.uniform(arm.q_min, arm.q_max, (k, n))
    qd = rng.uniform(-1.0, 1.0, (k, n))
    u = rng.uniform(-10.0, 10.0, (k, n))
    ref = _symbolic_jacobians(arm)
    for payload in (0.0, 3.0):
        A, B = tvlqr.linearize(q, qd, u, payload, arm)
        for i in range(k):
            A_s, B_s = (np.asarray(v) for v in ref(q[i], qd[i], u[i], payload))
            np.testing.assert_allclose(A[i], A_s, rtol=0, atol=1e-10 * np.abs(A_s).max())
            np.testing.assert_allclose(B[i], B_s, rtol=0, atol=1e-10 * np.abs(B_s).max())
        assert np.array_equal(A[:, :n, n:], np.broadcast_to(np.eye(n), (k, n, n)))


def test_fast_linearisation_of_a_urdf_arm_needs_no_compiler(arm, tmp_path, monkeypatch):
    """The fast path's function is the uncompiled one (nothing written to a fresh cache) and gives
    the reference path's numbers exactly."""
    monkeypatch.setenv("PURPOSE_CACHE_DIR", str(tmp_path))
    fn = tvlqr.fast_linearization_function(arm)
    assert fn is tvlqr.linearization_function(arm)
    n = arm.n_joints
    rng = np.random.default_rng(8)
    q, qd, u = rng.uniform(-0.5, 0.5, (3, 40, n))
    q = np.clip(q + 0.5 * (arm.q_min + arm.q_max), arm.q_min, arm.q_max)
    fast = tvlqr.linearize(q, qd, u, 1.0, arm, fast=True)
    slow = tvlqr.linearize(q, qd, u, 1.0, arm, fast=False)
    assert np.array_equal(fast[0], slow[0]) and np.array_equal(fast[1], slow[1])
    assert list(tmp_path.iterdir()) == []


def test_panda_fast_gains_need_no_compiler(tmp_path, monkeypatch):
    """The Panda's 14 states take the numpy Riccati steps on the fast path too (a compiled chunk
    would be one step: slower, and a gcc run): its gains equal the reference method's, nothing
    is compiled into a fresh cache."""
    monkeypatch.setenv("PURPOSE_CACHE_DIR", str(tmp_path))
    arm = UrdfArm(shipped_robot("panda"))
    t = np.arange(0.0, 0.2 + 1e-9, 1e-3)
    s = t / t[-1]
    q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    q = q0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, np.full(7, 0.05))
    qd = np.gradient(q, t, axis=0)
    qdd = np.gradient(qd, t, axis=0)
    u = np.stack([arm.dynamics.tau(q[i], qd[i], qdd[i], 2.0) for i in range(len(t))])
    ref = Reference(t_s=t, q=q, qd=qd, qdd=qdd, u_ff=u, payload_kg=2.0, source="test")
    lqr = tvlqr.LqrOptions(q_position=(2e5,) * 7, q_velocity=(2e2,) * 7, r_torque=(1.0,) * 7)
    fast = tvlqr.compute_gains(ref, 2.0, lqr, arm, method="fast")
    slow = tvlqr.compute_gains(ref, 2.0, lqr, arm, method="reference")
    assert fast.k_lqr.shape == (len(t) - 1, 7, 14)
    assert np.array_equal(fast.k_lqr, slow.k_lqr) and np.all(np.isfinite(fast.k_lqr))
    assert list(tmp_path.iterdir()) == []
