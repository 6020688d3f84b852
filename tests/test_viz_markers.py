"""The marker geometry without ROS (purpose_viz.markers): the arm from forward kinematics, the
velocity and force ellipses of seed eqs. 2-3 checked against a finite-difference Jacobian of the
test's own eq. 1, their duality, closed polylines, plans, and bad input refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from purpose_planner.manipulability import alpha_np, beta_np
from purpose_robot.description import REFERENCE_ROBOT
from purpose_viz import markers

L = np.array([link.length_m for link in REFERENCE_ROBOT.links])


def fk_eq1(q):
    """Seed eq. (1), written out: EE position (2,)."""
    q1, q2, q3 = q
    return np.array([
        L[0] * math.sin(q1) + L[1] * math.sin(q1 + q2) + L[2] * math.sin(q1 + q2 + q3),
        -L[0] * math.cos(q1) - L[1] * math.cos(q1 + q2) - L[2] * math.cos(q1 + q2 + q3),
    ])


def jacobian_fd(q, h=1e-6):
    """Central finite differences of fk_eq1."""
    q = np.asarray(q, float)
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        cols.append((fk_eq1(q + e) - fk_eq1(q - e)) / (2 * h))
    return np.stack(cols, axis=1)


def random_poses(n=40, seed=7):
    rng = np.random.default_rng(seed)
    lim = REFERENCE_ROBOT.limits
    return rng.uniform(lim.q_min_rad, lim.q_max_rad, size=(n, 3))


def regular(q):
    """Away from singularities (both singular values clearly non-zero), for tight tolerances."""
    return np.linalg.svd(jacobian_fd(q), compute_uv=False)[1] > 0.02


BIG = 1e6  # max_axis_m that never caps


@pytest.mark.parametrize("q", [q for q in random_poses() if regular(q)][:25])
def test_ellipse_semi_axes_are_the_svd_of_a_finite_difference_jacobian(q):
    U, S, _ = np.linalg.svd(jacobian_fd(q))
    vel = markers.velocity_ellipse(q, max_axis_m=BIG)
    force = markers.force_ellipse(q, max_axis_m=BIG)
    np.testing.assert_allclose(vel.semi_axes, S, rtol=1e-7)
    np.testing.assert_allclose(force.semi_axes, 1.0 / S, rtol=1e-7)
    for e in (vel, force):
        # same axes up to sign
        np.testing.assert_allclose(np.abs(np.sum(e.directions * U, axis=0)), [1.0, 1.0], atol=1e-7)
        np.testing.assert_allclose(e.center_m, fk_eq1(q), atol=1e-12)


@pytest.mark.parametrize("q", [q for q in random_poses(seed=11) if regular(q)][:15])
def test_drawn_polylines_lie_on_the_ellipses_of_eqs_2_and_3(q):
    J = jacobian_fd(q)
    A = J @ J.T
    p = fk_eq1(q)
    sv, sf = 0.25, 0.05
    vel = markers.velocity_ellipse(q, scale=sv, max_axis_m=BIG).polyline(48)
    force = markers.force_ellipse(q, scale=sf, max_axis_m=BIG).polyline(48)
    x = (vel - p) / sv  # back in m/s per rad/s
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", x, np.linalg.inv(A), x), 1.0, rtol=1e-6)  # eq. 2
    f = (force - p) / sf  # back in N per Nm
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", f, A, f), 1.0, rtol=1e-6)  # eq. 3
    # the velocity ellipse is the image of the unit joint-speed circle: for a random unit qd the
    # EE velocity J qd is inside it (x' A^-1 x <= 1), with equality along the row space of J
    rng = np.random.default_rng(3)
    qd = rng.normal(size=(200, 3))
    qd /= np.linalg.norm(qd, axis=1, keepdims=True)
    v = qd @ J.T
    assert np.all(np.einsum("ni,ij,nj->n", v, np.linalg.inv(A), v) <= 1.0 + 1e-9)
    qd_row = np.linalg.pinv(J) @ (vel[:-1] - p).T / sv  # minimum-norm joint speeds of the outline
    np.testing.assert_allclose(np.linalg.norm(qd_row, axis=0), 1.0, rtol=1e-6)


@pytest.mark.parametrize("q", [q for q in random_poses(seed=5) if regular(q)][:15])
def test_force_ellipse_is_the_reciprocal_of_the_velocity_ellipse(q):
    vel = markers.velocity_ellipse(q, max_axis_m=BIG)
    force = markers.force_ellipse(q, max_axis_m=BIG)
    np.testing.assert_allclose(vel.semi_axes * force.semi_axes, [1.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(force.directions, vel.directions)
    # radii along a direction are the paper's alpha and beta (the planner's exact, eps = 0)
    J = jacobian_fd(q)[None]
    for ang in np.linspace(0.0, math.pi, 7):
        v = np.array([math.cos(ang), math.sin(ang)])
        assert vel.radius_along(v) == pytest.approx(float(alpha_np(J, v[None], eps=0.0)[0]), rel=1e-6)
        assert force.radius_along(v) == pytest.approx(float(beta_np(J, v[None], eps=0.0)[0]), rel=1e-6)
    # along the principal axes the radii are reciprocal: alpha * beta = 1
    for i in range(2):
        u = vel.directions[:, i]
        assert vel.radius_along(u) * force.radius_along(u) == pytest.approx(1.0, rel=1e-9)


def test_polyline_is_closed_and_has_n_distinct_vertices():
    e = markers.velocity_ellipse([0.4, 1.0, 0.7])
    pts = e.polyline(32)
    assert pts.shape == (33, 2)
    assert np.array_equal(pts[0], pts[-1])
    d = np.linalg.norm(pts[:-1, None] - pts[None, :-1], axis=2) + np.eye(32)
    assert d.min() > 1e-4
    with pytest.raises(ValueError):
        e.polyline(2)


def test_singular_force_ellipse_is_capped_and_says_so():
    q = [0.3, 0.0, 0.0]  # straight arm: the Jacobian loses rank along the arm
    force = markers.force_ellipse(q, scale=0.05, max_axis_m=0.7)
    vel = markers.velocity_ellipse(q, scale=0.25, max_axis_m=0.7)
    assert force.capped.tolist() == [False, True]
    assert force.drawn_axes_m[1] == pytest.approx(0.7)
    assert vel.semi_axes[1] < 1e-9 and not vel.capped.any()
    pts = force.polyline(16)
    assert np.all(np.isfinite(pts)) and np.max(np.linalg.norm(pts - fk_eq1(q), axis=1)) <= 0.7 + 1e-12
    # the long axis is along the arm (the structure carries the force), the lost velocity direction
    along = fk_eq1(q) / np.linalg.norm(fk_eq1(q))
    assert abs(force.directions[:, 1] @ along) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("q", list(random_poses(n=10, seed=2)) + [np.zeros(3)])
def test_arm_points_are_the_joints_and_the_ee_of_forward_kinematics(q):
    from purpose_robot.model import forward_kinematics

    pts = markers.arm_points(q)
    assert pts.shape == (4, 2)
    np.testing.assert_array_equal(pts[0], [0.0, 0.0])
    np.testing.assert_allclose(pts[-1], fk_eq1(q), atol=1e-12)
    np.testing.assert_allclose(pts[-1], np.array(forward_kinematics(q)).ravel(), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1), L, rtol=1e-12)
    phi1 = q[0]
    np.testing.assert_allclose(pts[1], [L[0] * math.sin(phi1), -L[0] * math.cos(phi1)], atol=1e-12)


def test_hanging_arm_points_straight_down():
    np.testing.assert_allclose(markers.arm_points([0.0, 0.0, 0.0])[-1], [0.0, -L.sum()], atol=1e-15)


BAD_Q = [[0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [[0.0, 0.0, 0.0]], [math.nan, 0.0, 0.0], [0.0, math.inf, 0.0],
         ["a", 0.0, 0.0], None, "abc"]


@pytest.mark.parametrize("q", BAD_Q, ids=[repr(q) for q in BAD_Q])
def test_bad_joint_angles_are_refused(q):
    for f in (markers.arm_points, markers.velocity_ellipse, markers.force_ellipse, markers.position_jacobian):
        with pytest.raises(markers.InvalidPose):
            f(q)


def test_plan_drawing_at_knots_and_at_chosen_times():
    t = np.linspace(0.0, 2.0, 11)
    q = np.stack([np.linspace(0.0, 2.0, 11), np.linspace(0.5, 0.1, 11), np.full(11, 0.3)], axis=1)
    d = markers.plan_drawing(t, q)  # every knot
    assert d.arms_m.shape == (11, 4, 2) and d.ee_path_m.shape == (11, 2)
    for k in range(11):
        np.testing.assert_allclose(d.arms_m[k, -1], fk_eq1(q[k]), atol=1e-12)
        np.testing.assert_allclose(d.ee_path_m[k], fk_eq1(q[k]), atol=1e-12)
    d = markers.plan_drawing(t, q, arm_poses=3, path_points=4)
    np.testing.assert_allclose(d.arm_times_s, [0.0, 1.0, 2.0])
    assert 2 <= len(d.ee_path_m) <= 4 + 1
    np.testing.assert_allclose(d.ee_path_m[0], fk_eq1(q[0]), atol=1e-12)
    np.testing.assert_allclose(d.ee_path_m[-1], fk_eq1(q[-1]), atol=1e-12)
    assert markers.plan_drawing(t, q, arm_poses=0).arms_m.shape == (0, 4, 2)


@pytest.mark.parametrize("t, q", [
    ([0.0], [[0.0, 0.0, 0.0]]),
    ([0.0, 1.0], [[0.0, 0.0, 0.0]]),
    ([0.0, 1.0], [[0.0, 0.0], [0.0, 0.0]]),
    ([0.0, 0.0], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
    ([1.0, 0.0], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
    ([0.0, math.nan], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
    ([0.0, 1.0], [[0.0, 0.0, 0.0], [0.0, math.inf, 0.0]]),
])
def test_bad_plans_are_refused(t, q):
    with pytest.raises(markers.InvalidPose):
        markers.plan_drawing(t, q)


def test_measured_pose_from_the_tracker_status():
    import json

    q = markers.measured_q_from_status(json.dumps({"measured": {"q_rad": [0.1, 0.2, 0.3], "qd_rad_s": [0, 0, 0]},
                                                   "state": "idle"}))
    assert q is not None and q.tolist() == [0.1, 0.2, 0.3]
    assert markers.measured_q_from_status('{"measured": null}') is None
    for text in ["", "{", "[1, 2]", '{"state": "idle"}', '{"measured": {"q_rad": [NaN, 0, 0]}}',
                 '{"measured": {"q_rad": [0, 0]}}', '{"measured": {"q_rad": [true, 0, 0]}}',
                 '{"measured": {"q_rad": "abc"}}', '{"measured": 3}', '{"measured": {"q_rad": [1e999, 0, 0]}}',
                 "[" * 100000]:
        with pytest.raises(markers.InvalidPose):
            markers.measured_q_from_status(text)


@pytest.mark.parametrize("q", list(random_poses(n=5, seed=9)) + [[0.3, 0.0, 0.0]])
def test_both_ellipses_at_once_equal_the_single_ones(q):
    vel, force = markers.ellipses(q, velocity_scale=0.3, force_scale=0.07, max_axis_m=0.8)
    v1 = markers.velocity_ellipse(q, scale=0.3, max_axis_m=0.8)
    f1 = markers.force_ellipse(q, scale=0.07, max_axis_m=0.8)
    np.testing.assert_array_equal(vel.polyline(20), v1.polyline(20))
    np.testing.assert_array_equal(force.polyline(20), f1.polyline(20))
