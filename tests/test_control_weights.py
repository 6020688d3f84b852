"""The tracker's default weights for another robot: the inertia-aware rule (ROS-free).

``purpose_control.node``'s ``default_weights`` 'inertia' (the default): the torque-rating weights,
capped per joint at 1e5 x (I_j / 0.0025 kg m^2)^2 with I_j = 1 / (M^-1)_jj at the start pose and
the payload (docs/robot_model.md, "An inertia-aware default"). The reference arm keeps its tuned
weights; the 4-link arm at 0 kg, where the rating rule saturates for 771 ticks and ends 0.22 rad
off, tracks with the rule.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from purpose_control import evaluation
from purpose_control.node import (
    TrackerParameters,
    _weights,
    inertia_weights,
    joint_inertias,
    tracker_options,
    tracker_robot,
)
from purpose_control.reference import UrdfArm, arm_dynamics
from purpose_control.tracker import prepare
from purpose_control.tvlqr import compute_gains
from purpose_robot.description import PAYLOAD_MAX_KG, REFERENCE_ROBOT
from purpose_robot.robot_files import ROBOTS_DIR
from sea_driver_sim.sim import SeaArmSim, SimConfig

REFERENCE_Q = (2e5, 2e5, 1e5)
REFERENCE_QD = (2e2, 2e2, 1e2)
# Measured (2026-12-24, load 2.5-2.8, bench/bench_tracker.py --weights, the closed loop below):
# 0 saturated ticks, final joint error 1.7e-4 rad, largest 8.2e-3 rad (4.1e-4 over the hold's last
# 0.2 s); the rating rule: 771 ticks, 0.22 rad. Bounds with margin for that joint's sensitivity
# (its error over the hold ranges 2e-4 to 7e-3 rad for weights 1.4e4-3e4, docs/robot_model.md).
FINAL_Q_TOL_RAD = 3e-3
MAX_Q_TOL_RAD = 0.02
MOVE_4LINK = (np.array([0.3, 0.2, 0.2, 0.1]), np.array([1.2, 0.6, 0.4, 0.3]))  # test_control_any_robot's


def _files(name: str, payload_kg: float = 6.0, default_weights: str = "inertia") -> TrackerParameters:
    return replace(TrackerParameters(), robot_urdf=str(ROBOTS_DIR / f"{name}.urdf"),
                   robot_actuators=str(ROBOTS_DIR / f"{name}.actuators.yaml"), payload_kg=payload_kg,
                   default_weights=default_weights)


@pytest.mark.parametrize("payload_kg", [0.0, 1.0, 6.0, PAYLOAD_MAX_KG])
def test_the_rule_leaves_the_reference_arm_as_it_is(payload_kg: float) -> None:
    """Applied to the reference arm as to any other robot, the rule gives its tuned weights (every
    joint's inertia bound is above them); through the node's options they stay bit for bit, from
    the hand model and from its shipped files, with either rule."""
    u_max = tuple(float(v) for v in REFERENCE_ROBOT.u_max)
    for default in (REFERENCE_Q, REFERENCE_QD):
        bound = inertia_weights(REFERENCE_ROBOT, payload_kg, default)
        assert all(b > w for b, w in zip(bound, default, strict=True)), bound
        ruled = _weights("q", default, default, u_max, reference_arm=False, bound=bound)
        np.testing.assert_allclose(ruled, default, rtol=1e-12)
    for rule in ("inertia", "torque_rating"):
        p = replace(TrackerParameters(), payload_kg=payload_kg, default_weights=rule)
        for params in (p, _files("reference_arm", payload_kg, rule)):
            lqr = tracker_options(params, tracker_robot(params)).lqr
            assert lqr.q_position == REFERENCE_Q and lqr.q_velocity == REFERENCE_QD
            assert lqr.r_torque == (1.0, 1.0, 1.0)


def test_joint_inertia_is_the_inverse_of_the_inverse_mass_diagonal() -> None:
    """I_j = 1 / (M^-1)_jj: the torque on joint j over its acceleration when every other joint is
    free (no torque), here from forward dynamics at the start pose with gravity cancelled."""
    p = _files("planar4_arm", payload_kg=0.0)
    arm = tracker_robot(p)
    assert isinstance(arm, UrdfArm)
    q = np.zeros(4)
    dyn = arm_dynamics(arm)
    g = np.asarray(dyn.gravity(q, 0.0)).ravel()
    accel = [np.asarray(dyn.forward_dynamics(q, np.zeros(4), g + e, 0.0)).ravel()[j] for j, e in enumerate(np.eye(4))]
    np.testing.assert_allclose(joint_inertias(arm, 0.0), 1.0 / np.array(accel), rtol=1e-9)


def test_the_4_link_arm_at_0_kg_gets_its_light_joint_softened_and_nothing_else() -> None:
    """The 4-link arm's default weights with the rule: joints 1-3 keep the rating weights, joint 4
    (0.0013 kg m^2 with the others free) gets the bound, inside the window measured (its torque
    alternated tick to tick from 3e4, a 2 Hz swing grew below 1.2e4); at 1 kg the rating weights
    are left; the 'torque_rating' rule still gives the rating weights at 0 kg."""
    p = _files("planar4_arm", payload_kg=0.0)
    lqr = tracker_options(p, tracker_robot(p)).lqr
    np.testing.assert_allclose(lqr.q_position[:3], (2e5, 2e5, 1e5), rtol=1e-12)
    assert 1.4e4 < lqr.q_position[3] < 3e4, lqr.q_position
    np.testing.assert_allclose(np.array(lqr.q_velocity), np.array(lqr.q_position) / 1000, rtol=1e-12)
    at_1kg = tracker_options(replace(p, payload_kg=1.0), tracker_robot(p)).lqr
    np.testing.assert_allclose(at_1kg.q_position, (2e5, 2e5, 1e5, 1e5), rtol=1e-12)
    rating = tracker_options(replace(p, default_weights="torque_rating"), tracker_robot(p)).lqr
    np.testing.assert_allclose(rating.q_position, (2e5, 2e5, 1e5, 1e5), rtol=1e-12)
    given = tracker_options(replace(p, q_position=(1e5, 1e5, 1e5, 1e5)), tracker_robot(p)).lqr
    assert given.q_position == (1e5,) * 4   # weights given are used as given


def test_closed_loop_4_link_arm_at_0_kg_with_the_rule_does_not_saturate() -> None:
    """The closed loop of test_control_any_robot.py (1.5 s quintic move, URDF feedforward, SEA
    simulator, one-tick delay, "reference" gains, 0.5 s hold) at 0 kg with the node's default
    weights: no saturated tick, at the target within the measured bound."""
    p = _files("planar4_arm", payload_kg=0.0)
    arm = tracker_robot(p)
    assert isinstance(arm, UrdfArm)
    options = tracker_options(p, arm)
    q0, qf = MOVE_4LINK
    ref = evaluation.quintic_reference(qf, 1.5, 0.0, q_start_rad=q0, robot=arm)
    gains = compute_gains(ref.resample(options.lqr.dt_s), 0.0, options.lqr, arm, method="reference")
    prepared = prepare(ref, options, q_now_rad=q0, gains=gains)
    with SeaArmSim(SimConfig(model=arm.model, payload_kg=0.0, q0_rad=tuple(q0))) as sim:
        result = evaluation.run(sim, prepared, options, hold_s=0.5)
    assert result.saturated_ticks == 0
    assert np.abs(result.final_q_err_rad).max() < FINAL_Q_TOL_RAD, result.final_q_err_rad
    assert result.max_q_err_rad.max() < MAX_Q_TOL_RAD, result.max_q_err_rad
