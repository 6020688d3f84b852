"""Kinematic pose selection of seed section II-A (Figs. 2-3): strong, fast and balanced poses."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from purpose_planner.manipulability import alpha_np, beta_np, fk_np, jacobian_np
from purpose_planner.pose_selection import (
    EXAMPLE_PAYLOAD_KG,
    GRAVITY_DIRECTION,
    PoseSelectionError,
    example_path,
    kinematic_example,
    motion_directions,
    quasi_static_metrics,
    run_kinematic_example,
    select_poses,
    speed_potential_np,
)
from purpose_robot.description import GRAVITY_MPS2
from purpose_robot.description import REFERENCE_ROBOT as ROBOT
from purpose_robot.model import arm_model


@pytest.fixture(scope="module")
def ex():
    return kinematic_example()


def test_example_path_is_inside_reach_from_low_front_to_high(ex):
    w = ex.selection.waypoints_m
    assert 15 <= len(w) <= 20
    assert np.all(np.linalg.norm(w, axis=1) < ROBOT.reach_m - 0.1)
    assert w[0, 1] < -0.5 and w[-1, 1] > 0.5 and np.all(w[:, 0] > 0)
    d = ex.selection.directions
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(d[-1], d[-2])
    step = np.diff(w, axis=0)
    np.testing.assert_allclose(d[:-1], step / np.linalg.norm(step, axis=1, keepdims=True))


def test_chosen_poses_are_candidates_reaching_their_waypoints(ex):
    sel = ex.selection
    assert sel.neighbour_idx.shape == (len(sel.waypoints_m), 50)
    for name in ("strong", "fast", "balanced"):
        idx = getattr(sel, f"{name}_idx")
        q = getattr(sel, f"{name}_q_rad")
        assert all(idx[i] in sel.neighbour_idx[i] for i in range(len(idx)))
        assert np.all(q >= ROBOT.q_min - 1e-12) and np.all(q <= ROBOT.q_max + 1e-12)
        miss = np.linalg.norm(fk_np(q, ROBOT.lengths_m) - sel.waypoints_m, axis=1)
        assert np.all(miss <= sel.neighbour_radius_m + 1e-12), (name, miss, sel.neighbour_radius_m)
    # the 10 deg joint grid is dense enough that every candidate is within a few cm
    assert np.all(sel.neighbour_radius_m < 0.1)


def test_strong_maximises_beta_along_gravity_fast_maximises_alpha_along_motion(ex):
    sel, s, f = ex.selection, ex.strong, ex.fast
    J = ex.samples.J[sel.neighbour_idx]
    beta_all = beta_np(J, GRAVITY_DIRECTION[None, None, :])
    alpha_all = alpha_np(J, sel.directions[:, None, :])
    np.testing.assert_allclose(s.beta_gravity, beta_all.max(axis=1), rtol=1e-12)
    np.testing.assert_allclose(f.alpha_motion, alpha_all.max(axis=1), rtol=1e-12)
    assert np.all(s.beta_gravity >= f.beta_gravity)
    assert np.all(f.alpha_motion >= s.alpha_motion)
    # and the choice matters: on average clearly different
    assert s.beta_gravity.mean() > 1.2 * f.beta_gravity.mean()
    assert f.alpha_motion.mean() > 1.2 * s.alpha_motion.mean()
    # balanced lies between the extremes on both radii
    b = ex.balanced
    assert np.all(b.beta_gravity <= s.beta_gravity) and np.all(b.alpha_motion <= f.alpha_motion)


def test_quasi_static_strong_holds_with_less_torque_fast_has_more_speed(ex):
    s, f = ex.strong, ex.fast
    # the paper's Fig. 3 claims, on the means over the frames
    assert s.tau_total_norm_nm.mean() < f.tau_total_norm_nm.mean()
    assert s.tau_payload_norm_nm.mean() < f.tau_payload_norm_nm.mean()
    assert f.speed_potential_mps.mean() > s.speed_potential_mps.mean()
    # ... and frame by frame on most frames
    n = len(s.q_rad)
    assert np.sum(s.tau_total_norm_nm < f.tau_total_norm_nm) >= 0.8 * n
    assert np.sum(f.speed_potential_mps > s.speed_potential_mps) >= 0.75 * n
    # payload-only torque: |J' (0, m g)| = m g / beta, so strong is lowest on every frame
    assert np.all(s.tau_payload_norm_nm <= f.tau_payload_norm_nm + 1e-9)


def test_payload_torque_is_m_g_over_exact_beta_and_matches_lagrangian_gravity(ex):
    m = ex.fast
    J = jacobian_np(m.q_rad, ROBOT.lengths_m)
    beta_exact = beta_np(J, GRAVITY_DIRECTION[None, :], eps=0.0)
    np.testing.assert_allclose(m.tau_payload_norm_nm * beta_exact, EXAMPLE_PAYLOAD_KG * GRAVITY_MPS2,
                               rtol=1e-12)
    model = arm_model()
    for q, tau_p, tau_t in zip(m.q_rad, m.tau_payload_nm, m.tau_total_nm, strict=True):
        g_payload = np.asarray(model.gravity(q, EXAMPLE_PAYLOAD_KG)).ravel()
        g_arm = np.asarray(model.gravity(q, 0.0)).ravel()
        np.testing.assert_allclose(tau_t, g_payload, atol=1e-12)
        np.testing.assert_allclose(tau_p, g_payload - g_arm, atol=1e-9)


def test_horizontal_hold_and_speed_cap_limit_match_robot_model_doc():
    q = np.array([[np.pi / 2, 0.0, 0.0]])                       # straight out along +x
    m = quasi_static_metrics(q, np.array([[0.0, 1.0]]), payload_kg=6.0)
    np.testing.assert_allclose(m.tau_payload_nm[0, 0], 6 * 9.81 * 0.86, rtol=1e-12)   # 50.6 Nm
    assert 71.0 < m.tau_total_nm[0, 0] < 73.0                                             # ~72 Nm
    np.testing.assert_allclose(m.speed_potential_mps[0], 3 * 0.86 + 3 * 0.51 + 5 * 0.21, rtol=1e-12)


def test_speed_potential_is_the_best_corner_of_the_joint_speed_box():
    rng = np.random.default_rng(3)
    q = rng.uniform(ROBOT.q_min, ROBOT.q_max, size=(40, 3))
    th = rng.uniform(0, 2 * np.pi, 40)
    v = np.stack([np.cos(th), np.sin(th)], axis=1)
    J = jacobian_np(q, ROBOT.lengths_m)
    got = speed_potential_np(J, v, ROBOT.qd_max)
    corners = np.array(list(itertools.product((-1, 1), repeat=3))) * ROBOT.qd_max    # (8, 3)
    brute = np.einsum("nr,nrj,cj->nc", v, J, corners).max(axis=1)
    np.testing.assert_allclose(got, brute, rtol=1e-12)


@pytest.mark.parametrize("path, match", [
    (np.array([[0.3, 0.0]]), "n >= 2"),
    (np.array([[0.3, 0.0], [np.nan, 0.1]]), "finite"),
    (np.array([[0.3, 0.0], [0.3, 0.0], [0.3, 0.1]]), "differ"),
    (np.array([[0.3, 0.0], [0.9, 0.1]]), "reach"),
])
def test_bad_paths_raise_named_error(path, match):
    with pytest.raises(PoseSelectionError, match=match):
        select_poses(path)


def test_bad_inputs_of_metrics_and_path_raise_named_error():
    with pytest.raises(PoseSelectionError):
        example_path(1)
    with pytest.raises(PoseSelectionError):
        motion_directions(np.zeros((3, 3)))
    with pytest.raises(PoseSelectionError, match="payload"):
        quasi_static_metrics(np.zeros((2, 3)), np.array([[1.0, 0.0], [1.0, 0.0]]), payload_kg=-1.0)
    with pytest.raises(PoseSelectionError, match="shape|need"):
        quasi_static_metrics(np.zeros((2, 3)), np.array([[1.0, 0.0]]))


def test_run_kinematic_example_writes_both_figures(tmp_path):
    lines = run_kinematic_example(tmp_path / "figs")
    for name in ("fig2_pose_selection.png", "fig3_pose_metrics.png"):
        png = tmp_path / "figs" / name
        assert png.stat().st_size > 20_000
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = "\n".join(lines)
    assert "holding torque, total (Nm)" in text and "speed potential (m/s)" in text
