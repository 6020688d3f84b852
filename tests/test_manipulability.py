"""Velocity and force ellipse radii (seed eqs. 2-3) and the smooth relative-radius normaliser."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from purpose_planner.manipulability import (
    alpha,
    alpha_np,
    beta,
    beta_np,
    fk_np,
    inv_alpha,
    inv_beta,
    jacobian_np,
)
from purpose_planner.workspace import radius_normaliser
from purpose_robot.description import REFERENCE_ROBOT as ROBOT
from purpose_robot.model import jacobian

LENGTHS_M = ROBOT.lengths_m
# Singular poses: hanging straight down (the arm cannot move along y) and straight out
# horizontally (it cannot move along x). (pose, lost direction, direction it can still move)
SINGULAR = [
    (np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0]), np.array([1.0, 0.0])),
    (np.array([np.pi / 2, 0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0])),
]


def _random_nonsingular(n: int, seed: int, sigma_min: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """n poses in the joint range with smallest singular value of J above sigma_min, and unit v."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(ROBOT.q_min, ROBOT.q_max, size=(20 * n, 3))
    J = jacobian_np(q, LENGTHS_M)
    keep = np.linalg.svd(J, compute_uv=False)[:, -1] > sigma_min
    q = q[keep][:n]
    assert len(q) == n
    theta = rng.uniform(0, 2 * np.pi, n)
    return q, np.stack([np.cos(theta), np.sin(theta)], axis=1)


def _gram_inv(J: np.ndarray) -> np.ndarray:
    return np.linalg.inv(J @ np.swapaxes(J, -1, -2))


def test_jacobian_np_matches_casadi_model_and_finite_differences():
    q, _ = _random_nonsingular(20, seed=1)
    J = jacobian_np(q, LENGTHS_M)
    h = 1e-6
    for i in range(len(q)):
        np.testing.assert_allclose(J[i], np.asarray(jacobian(q[i])), atol=1e-12)
        fd = np.stack([(fk_np(q[i] + h * e, LENGTHS_M) - fk_np(q[i] - h * e, LENGTHS_M))[0] / (2 * h)
                       for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(J[i], fd, atol=1e-8)


def test_exact_radii_satisfy_eqs_2_and_3():
    q, v = _random_nonsingular(200, seed=2)
    J = jacobian_np(q, LENGTHS_M)
    A = J @ np.swapaxes(J, -1, -2)
    a = alpha_np(J, v, eps=0.0)
    b = beta_np(J, v, eps=0.0)
    av, bv = a[:, None] * v, b[:, None] * v
    eq2 = np.einsum("ni,nij,nj->n", av, _gram_inv(J), av)
    eq3 = np.einsum("ni,nij,nj->n", bv, A, bv)
    np.testing.assert_allclose(eq2, 1.0, atol=1e-9)
    np.testing.assert_allclose(eq3, 1.0, atol=1e-9)
    # a wrong radius fails the equation: the check is not vacuous
    assert np.all(np.abs(np.einsum("ni,nij,nj->n", 1.01 * av, _gram_inv(J), 1.01 * av) - 1) > 0.01)


def test_regularised_radii_are_within_1e_3_of_exact_away_from_singularities():
    q, v = _random_nonsingular(200, seed=3)
    J = jacobian_np(q, LENGTHS_M)
    np.testing.assert_allclose(alpha_np(J, v), alpha_np(J, v, eps=0.0), rtol=1e-3)
    np.testing.assert_allclose(beta_np(J, v), beta_np(J, v, eps=0.0), rtol=1e-3)


def test_alpha_times_beta_is_one_along_principal_axes():
    q, _ = _random_nonsingular(100, seed=4)
    J = jacobian_np(q, LENGTHS_M)
    evals, evecs = np.linalg.eigh(J @ np.swapaxes(J, -1, -2))
    for k in range(2):
        axis = evecs[:, :, k]
        a, b = alpha_np(J, axis, eps=0.0), beta_np(J, axis, eps=0.0)
        np.testing.assert_allclose(a * b, 1.0, atol=1e-9)
        np.testing.assert_allclose(a, np.sqrt(evals[:, k]), rtol=1e-9)   # semi-axis = sqrt(eig)
    # ... and only there: elsewhere (v'Av)(v'A^-1 v) > 1 (Cauchy-Schwarz), so alpha * beta < 1
    # strictly, e.g. along the diagonal between the axes of a non-circular ellipse
    diag = (evecs[:, :, 0] + evecs[:, :, 1]) / np.sqrt(2)
    ratio = evals[:, 1] / evals[:, 0]
    prod = alpha_np(J, diag, eps=0.0) * beta_np(J, diag, eps=0.0)
    assert np.all(prod[ratio > 1.5] < 0.99)
    assert np.all(prod <= 1 + 1e-12)


@pytest.mark.parametrize("q, lost, free", SINGULAR)
def test_singular_pose_force_radius_huge_velocity_radius_tiny(q, lost, free):
    J = jacobian_np(q[None, :], LENGTHS_M)
    assert np.linalg.matrix_rank(J[0] @ J[0].T, tol=1e-12) == 1
    b_lost, a_lost = float(beta_np(J, lost)[0]), float(alpha_np(J, lost)[0])
    assert np.isfinite(b_lost) and b_lost > 100.0
    assert np.isfinite(a_lost) and 0 < a_lost < 0.01
    # along the direction the arm can still move both radii are ordinary and exact:
    # the arm is straight, so |J_free| = sum of the lever arms (0.86, 0.51, 0.21 m)
    lever = np.cumsum(LENGTHS_M[::-1])[::-1]
    a_free = float(alpha_np(J, free)[0])
    # the regularised alpha is within 1e-3 relative of the exact one (smoothing of 1/alpha)
    np.testing.assert_allclose(a_free, np.linalg.norm(lever), rtol=2e-3)
    np.testing.assert_allclose(float(beta_np(J, free)[0]), 1 / np.linalg.norm(lever), rtol=1e-5)


@pytest.mark.parametrize("q, lost, free", SINGULAR)
def test_casadi_radii_and_gradients_finite_at_singular_poses(q, lost, free):
    qs = ca.SX.sym("q", 3)
    vs = ca.SX.sym("v", 2)
    Js = jacobian(qs)
    outs = [inv_alpha(Js, vs), inv_beta(Js, vs), alpha(Js, vs), beta(Js, vs)]
    grads = [ca.gradient(o, qs) for o in outs]
    f = ca.Function("radii", [qs, vs], outs + grads)
    theta = np.linspace(0, np.pi, 7)
    for v in [lost, free, *np.stack([np.cos(theta), np.sin(theta)], axis=1)]:
        vals = [np.asarray(x, dtype=float) for x in f(ca.DM(q), ca.DM(v))]
        for x in vals:
            assert np.all(np.isfinite(x)), (q, v, vals)
    ia, ib, a, b = (float(x) for x in f(ca.DM(q), ca.DM(lost))[:4])
    assert b > 100.0 and a < 0.01
    np.testing.assert_allclose(ia * a, 1.0, rtol=1e-12)
    np.testing.assert_allclose(ib * b, 1.0, rtol=1e-12)


def test_casadi_and_numpy_versions_agree():
    q, v = _random_nonsingular(50, seed=5)
    q = np.vstack([q, [s[0] for s in SINGULAR]])
    v = np.vstack([v, [s[1] for s in SINGULAR]])
    J = jacobian_np(q, LENGTHS_M)
    for i in range(len(q)):
        Jd, vd = ca.DM(J[i]), ca.DM(v[i])
        np.testing.assert_allclose(float(inv_alpha(Jd, vd)), 1 / alpha_np(J[i], v[i]), rtol=1e-12)
        np.testing.assert_allclose(float(inv_beta(Jd, vd)), 1 / beta_np(J[i], v[i]), rtol=1e-12)
        np.testing.assert_allclose(float(alpha(Jd, vd)), alpha_np(J[i], v[i]), rtol=1e-12)
        np.testing.assert_allclose(float(beta(Jd, vd)), beta_np(J[i], v[i]), rtol=1e-12)


def test_radius_is_symmetric_in_direction_sign():
    q, v = _random_nonsingular(50, seed=6)
    J = jacobian_np(q, LENGTHS_M)
    np.testing.assert_allclose(alpha_np(J, v), alpha_np(J, -v), rtol=1e-12)
    np.testing.assert_allclose(beta_np(J, v), beta_np(J, -v), rtol=1e-12)


# ----------------------------------------------------------------------------- normaliser


@pytest.fixture(scope="module")
def normaliser():
    return radius_normaliser()


def _random_poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(ROBOT.q_min, ROBOT.q_max, size=(n, 3))
    theta = rng.uniform(0, 2 * np.pi, n)
    return q, np.stack([np.cos(theta), np.sin(theta)], axis=1)


def test_relative_radii_in_range_and_smooth_max_tracks_knn_max(normaliser):
    q, v = _random_poses(150, seed=7)
    p = fk_np(q, LENGTHS_M)
    J = jacobian_np(q, LENGTHS_M)
    for name, radius in (("alpha", alpha_np), ("beta", beta_np)):
        r = radius(J, v)
        smooth = np.array([normaliser.max_radius_np(name, p[i], v[i]) for i in range(len(q))])
        exact = np.array([normaliser.exact_max_radius_np(name, p[i], v[i], q[i]) for i in range(len(q))])
        rel = r / smooth
        assert np.all(np.isfinite(rel))
        assert np.all(rel > 0) and np.all(rel <= 1.3), (name, rel.min(), rel.max())
        # the literal kNN maximum includes the point itself, so the literal relative radius is <= 1
        assert np.all(r / exact <= 1 + 1e-12)
        err = np.abs(smooth / exact - 1)
        assert np.median(err) < 0.10, (name, np.median(err))


def test_relative_radius_gradient_finite_including_singular_poses(normaliser):
    qs = ca.MX.sym("q", 3)
    vs = ca.MX.sym("v", 2)
    Js = jacobian(qs)
    p = ca.vertcat(*[sum(LENGTHS_M[i] * ca.sin(sum(qs[j] for j in range(i + 1))) for i in range(3)),
                     -sum(LENGTHS_M[i] * ca.cos(sum(qs[j] for j in range(i + 1))) for i in range(3))])
    outs = []
    for name, inv in (("alpha", inv_alpha), ("beta", inv_beta)):
        rel = 1 / (inv(Js, vs) * ca.exp(normaliser.log_max_radius(name, p, vs)))
        outs += [rel, ca.gradient(rel, qs)]
    f = ca.Function("rel", [qs, vs], outs)
    q, v = _random_poses(30, seed=8)
    q = np.vstack([q, [s[0] for s in SINGULAR]])
    v = np.vstack([v, [s[1] for s in SINGULAR]])
    for i in range(len(q)):
        vals = [np.asarray(x, dtype=float) for x in f(ca.DM(q[i]), ca.DM(v[i]))]
        assert all(np.all(np.isfinite(x)) for x in vals), (q[i], v[i], vals)
        assert vals[0].item() > 0 and vals[2].item() > 0


def test_joint_evaluation_of_both_normalisers_equals_each_alone(normaliser):
    """The planner evaluates alpha's and beta's normaliser with one B-spline call
    (log_max_radii); it must give exactly what each one alone gives."""
    q, v = _random_poses(20, seed=9)
    p = fk_np(q, LENGTHS_M)
    for i in range(len(q)):
        v_beta = np.array([0.6, -0.8])
        pi, va, vb = ca.DM(p[i]), ca.DM(v[i]), ca.DM(v_beta)
        la, lb = normaliser.log_max_radii(pi, va, vb)
        assert float(la) == pytest.approx(float(normaliser.log_max_radius("alpha", pi, va)), abs=1e-12)
        assert float(lb) == pytest.approx(float(normaliser.log_max_radius("beta", pi, vb)), abs=1e-12)
        # and the beta factor is the beta fit, not alpha's (the two differ by orders of magnitude)
        assert abs(float(la) - float(lb)) > 1e-3


# ---- 3-D (issue 15 item 3): eqs. 2-3 with a 3 x n position Jacobian ----

def test_3d_radii_are_the_singular_values_of_J():
    """Along the left singular vectors u_i of J (3 x 7), alpha = sigma_i and beta = 1 / sigma_i (SVD of J J');
    along random v, the closed forms of eqs. 2-3 with an explicit inverse."""
    rng = np.random.default_rng(30)
    for _ in range(20):
        J = rng.normal(size=(3, 7))
        U, S, _ = np.linalg.svd(J)
        for i in range(3):
            assert alpha_np(J, U[:, i], eps=0.0) == pytest.approx(S[i], rel=1e-12)
            assert beta_np(J, U[:, i], eps=0.0) == pytest.approx(1.0 / S[i], rel=1e-12)
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        A = J @ J.T
        assert alpha_np(J, v, eps=0.0) == pytest.approx((v @ np.linalg.inv(A) @ v) ** -0.5, rel=1e-12)
        assert beta_np(J, v, eps=0.0) == pytest.approx((v @ A @ v) ** -0.5, rel=1e-12)
        # the regularised CasADi forms: within the documented 1e-3 relative of the exact radii
        assert float(beta(ca.DM(J), ca.DM(v))) == pytest.approx(beta_np(J, v, eps=0.0), rel=1e-3)
        # (1/alpha is shifted by the SMOOTH_INV_ALPHA smoothing, < 1e-3 s/m)
        assert abs(float(inv_alpha(ca.DM(J), ca.DM(v))) - 1.0 / alpha_np(J, v, eps=0.0)) < 1.01e-3
        # numpy and CasADi regularised forms agree
        assert float(alpha(ca.DM(J), ca.DM(v))) == pytest.approx(float(alpha_np(J, v)), rel=1e-12)
        assert float(beta(ca.DM(J), ca.DM(v))) == pytest.approx(float(beta_np(J, v)), rel=1e-12)


def test_planar_two_link_embedded_in_3d():
    """A 2-link planar arm (l1, l2) as a 3 x 2 Jacobian with a zero z row: in-plane radii equal the 2-D
    forms (the z block decouples), the product of the principal radii is |det J| = l1 l2 |sin q2| (closed
    form), and along z the arm cannot move (alpha -> sqrt(eps) scale, beta saturates)."""
    l1, l2 = 0.4, 0.3
    rng = np.random.default_rng(31)
    for _ in range(10):
        q1, q2 = rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 2.8)
        J2 = np.array([[l1 * np.cos(q1) + l2 * np.cos(q1 + q2), l2 * np.cos(q1 + q2)],
                       [l1 * np.sin(q1) + l2 * np.sin(q1 + q2), l2 * np.sin(q1 + q2)]])
        J3 = np.vstack([J2, np.zeros(2)])
        th = rng.uniform(0, 2 * np.pi)
        v2 = np.array([np.cos(th), np.sin(th)])
        v3 = np.append(v2, 0.0)
        assert float(alpha(ca.DM(J3), ca.DM(v3))) == pytest.approx(float(alpha(ca.DM(J2), ca.DM(v2))), rel=1e-9)
        assert float(beta(ca.DM(J3), ca.DM(v3))) == pytest.approx(float(beta(ca.DM(J2), ca.DM(v2))), rel=1e-12)
        U, _, _ = np.linalg.svd(J2)
        radii = [float(alpha(ca.DM(J3), ca.DM(np.append(U[:, i], 0.0)))) for i in range(2)]
        # (the regularised radii: within the 1/alpha smoothing of 1e-3 s/m)
        assert radii[0] * radii[1] == pytest.approx(l1 * l2 * abs(np.sin(q2)), rel=5e-3)
        z = np.array([0.0, 0.0, 1.0])
        assert float(alpha(ca.DM(J3), ca.DM(z))) < 2e-3
        assert float(beta(ca.DM(J3), ca.DM(z))) == pytest.approx(1 / np.sqrt(1e-5), rel=1e-12)


@pytest.fixture(scope="module")
def panda():
    from purpose_robot.robot_files import shipped_robot

    robot = shipped_robot("panda")
    return robot, robot.dynamics()


def test_panda_radii_at_a_known_pose_use_pinocchios_jacobian(panda):
    """At the Panda's 'ready' pose the radii from our URDF Jacobian equal those from Pinocchio's."""
    import pinocchio as pin

    robot, dyn = panda
    model = pin.buildModelFromXML(robot.urdf_text)
    data = model.createData()
    q = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
    pin.computeJointJacobians(model, data, q)
    pin.framesForwardKinematics(model, data, q)
    J_pin = pin.getFrameJacobian(model, data, model.getFrameId(robot.payload_frame),
                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
    J = np.asarray(dyn.jac(q))
    assert J.shape == (3, 7)
    np.testing.assert_allclose(J, J_pin, atol=1e-12)
    rng = np.random.default_rng(32)
    for v in [np.array([0.0, 0.0, -1.0]), *rng.normal(size=(5, 3))]:
        v = v / np.linalg.norm(v)
        for fn in (alpha, beta):
            assert float(fn(ca.DM(J), ca.DM(v))) == pytest.approx(float(fn(ca.DM(J_pin), ca.DM(v))), rel=1e-10)


@pytest.mark.parametrize("degree", (4, 6))
def test_3d_normaliser_is_positive_smooth_and_fits_the_knn_maximum(panda, degree):
    from purpose_planner.workspace import (
        RadiusNormaliser3D,
        _sphere_features_np,
        hemisphere_directions,
        sample_joint_space_3d,
    )

    robot, _ = panda
    samples = sample_joint_space_3d(robot, n_samples=6000, seed=3)
    norm = RadiusNormaliser3D(robot, samples, grid_step_m=0.2, degree=degree)
    dirs = hemisphere_directions(48 if degree == 4 else 96)
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0) and np.all(dirs[:, 2] > 0)
    # at a grid node: exp(fit over the sphere of log of the literal kNN maximum), fitted here independently
    node = np.array([norm.grid[0][8], norm.grid[1][9], norm.grid[2][7]])
    for name, radius in (("alpha", alpha_np), ("beta", beta_np)):
        idx = samples.neighbours(node)[0]
        rmax = np.array([radius(samples.J[idx], d[None, :]).max() for d in dirs])
        coef, *_ = np.linalg.lstsq(_sphere_features_np(dirs, degree), np.log(rmax), rcond=None)
        v = np.array([0.3, -0.5, 0.8])
        v /= np.linalg.norm(v)
        expected = float(np.exp(_sphere_features_np(v, degree) @ coef))
        assert norm.max_radius_np(name, node, v) == pytest.approx(expected, rel=1e-9)
        assert norm.max_radius_np(name, node, -v) == pytest.approx(expected, rel=1e-9)   # antipodal
    with pytest.raises(ValueError, match="degree must be even"):
        RadiusNormaliser3D(robot, samples, degree=3)
    # positive and smooth (finite gradients) at random points and directions, also between nodes
    p_s, v_s = ca.MX.sym("p", 3), ca.MX.sym("v", 3)
    la, lb = norm.log_max_radii(p_s, v_s, v_s)
    grad = ca.Function("g", [p_s, v_s], [la, lb, ca.jacobian(ca.vertcat(la, lb), ca.vertcat(p_s, v_s))])
    rng = np.random.default_rng(33)
    for k in rng.integers(len(samples.p), size=20):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        a_, b_, G = grad(samples.p[k], v)
        assert np.isfinite(float(a_)) and np.isfinite(float(b_)) and np.all(np.isfinite(np.asarray(G)))
        assert np.exp(float(a_)) > 0 and np.exp(float(b_)) > 0


def test_four_link_planar_arm_keeps_the_2d_forms():
    """The shipped 4-link arm: the planar numpy Jacobian equals its hand model's, and the 2-D normaliser
    built on its own workspace (the point's own Jacobian from its own lengths) is positive and close to
    the literal kNN maximum at sample points."""
    from purpose_planner.workspace import RadiusNormaliser, sample_joint_space
    from purpose_robot.model import build_arm_model
    from purpose_robot.robot_files import shipped_robot

    robot = shipped_robot("planar4_arm").robot
    hand = build_arm_model(robot)
    rng = np.random.default_rng(40)
    q = rng.uniform(robot.q_min, robot.q_max, size=(10, 4))
    J = jacobian_np(q, robot.lengths_m)
    assert J.shape == (10, 2, 4)
    for i in range(10):
        np.testing.assert_allclose(J[i], np.asarray(hand.jac(q[i])), atol=1e-12)
        np.testing.assert_allclose(fk_np(q[i], robot.lengths_m)[0], np.asarray(hand.fk(q[i])).ravel(), atol=1e-12)
    samples = sample_joint_space(robot, step_rad=np.pi / 9)
    norm = RadiusNormaliser(robot, samples)
    errs = []
    for k in rng.integers(len(samples.q), size=40):
        th = rng.uniform(0, np.pi)
        v = np.array([np.cos(th), np.sin(th)])
        for name in ("alpha", "beta"):
            smooth = norm.max_radius_np(name, samples.p[k], v)
            assert smooth > 0
            errs.append(abs(smooth / norm.exact_max_radius_np(name, samples.p[k], v, samples.q[k]) - 1))
    assert np.median(errs) < 0.08, np.median(errs)  # measured 3.9 % (2026-12-23)
