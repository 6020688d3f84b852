"""The simulated arm: physics against the rigid model, integration, inputs, resets, sensors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.model import arm_model
from sea_driver_sim import identify
from sea_driver_sim.errors import InvalidCommand, InvalidReset
from sea_driver_sim.sim import SeaArmSim, SimConfig


def test_zero_torque_fall_follows_rigid_model():
    sea = identify.zero_torque_fall(duration_s=0.3)
    pd_only = identify.zero_torque_fall(duration_s=0.3, dob_enabled=False)
    unpowered = identify.zero_torque_fall(duration_s=0.3, torque_loop_enabled=False)
    # The rigid arm swings through ~0.7 rad at up to 3.5 rad/s in 0.3 s.
    assert sea["rigid_qd_max_rad_s"] > 3.0
    assert sea["gap_q_rad"] < 0.06, sea           # measured 0.045 rad (small-inertia q2/q3 mode)
    assert sea["gap_ee_m"] < 0.002, sea           # measured 0.5 mm at the end effector
    assert pd_only["gap_ee_m"] > 5 * sea["gap_ee_m"], (pd_only, sea)
    assert unpowered["gap_ee_m"] > 50 * sea["gap_ee_m"], (unpowered, sea)  # reflected inertia + friction


def test_hanging_arm_with_zero_command_stays_put():
    with SeaArmSim(SimConfig(payload_kg=6.0)) as sim:
        for _ in range(300):
            sim.step([0.0, 0.0, 0.0])
        m = sim.measure()
    assert np.abs(m.q_rad).max() < 1e-3
    assert np.abs(m.tau_nm).max() < 0.1
    np.testing.assert_allclose(m.ee_m, [0.0, -0.86], atol=1e-3)


def test_gravity_compensation_holds_a_pose_with_deflected_springs():
    q0 = (0.3, 0.3, 0.3)
    g = np.array(identify.gravity_nm(q0, 6.0))
    with SeaArmSim(SimConfig(payload_kg=6.0, q0_rad=q0)) as sim:
        for _ in range(1500):
            sim.step(g)
        m = sim.measure()
        true = sim.true_state()
    np.testing.assert_allclose(m.tau_nm, g, atol=0.3)
    k = np.array([a.spring_stiffness_nm_rad for a in REFERENCE_ROBOT.actuators])
    np.testing.assert_allclose(m.deflection_rad, g / k, atol=1e-4)     # springs carry the load
    # The sensors against the true state: the encoder deflection is the true motor-minus-link angle
    # to within half a count of each encoder, and the sensed torque k * deflection is the spring
    # torque the simulator actually applied to the link (period mean, damping included) to within
    # k times that plus what the springs' damping adds while the arm still creeps.
    res = np.array([2 * math.pi / a.link_encoder_counts + 2 * math.pi / (a.motor_encoder_counts * a.gear_ratio)
                    for a in REFERENCE_ROBOT.actuators]) / 2
    true_deflection = true["motor_q_rad"] - true["q_rad"]
    assert np.all(np.abs(m.deflection_rad - true_deflection) <= res), (m.deflection_rad - true_deflection, res)
    b = np.array([a.spring_damping_nms_rad for a in REFERENCE_ROBOT.actuators])
    creep = b * np.abs(true["motor_qd_rad_s"] - true["qd_rad_s"])
    # measured: within 0.02 Nm of the applied spring torque (k * res is 0.016-0.032 Nm)
    assert np.all(np.abs(m.tau_nm - true["spring_torque_mean_nm"]) <= k * res + 2 * creep + 1e-3), (
        m.tau_nm - true["spring_torque_mean_nm"], k * res, creep)


def test_substep_halving_converges_first_order():
    conv = identify.substep_convergence(substeps=(5, 10, 20), duration_s=0.3)
    c5, c10 = conv
    # Documented tolerance: halving the 0.1 ms sub-step changes q by < 1e-3 rad and the
    # measured torque by < 0.3 Nm (torques span ~60 Nm in this run).
    assert c10["dq_rad"] < 1e-3 and c10["dtau_nm"] < 0.3, c10
    assert c5["dq_rad"] > 1.5 * c10["dq_rad"], conv      # the change shrinks with the step
    assert c5["dtau_nm"] > 1.5 * c10["dtau_nm"], conv


@pytest.mark.parametrize("bad", [
    [math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf],
    [1.0, 2.0], [1.0, 2.0, 3.0, 4.0], [], [[1.0, 2.0, 3.0]], ["a", "b", "c"], None,
])
def test_invalid_commands_are_rejected_and_never_applied(bad):
    with SeaArmSim(identify.BENCH) as sim:
        sim.step([5.0, 5.0, 5.0])
        before = sim.measure()
        state = sim.true_state()
        with pytest.raises(InvalidCommand):
            sim.step(bad)
        after = sim.measure()
        assert after.t_s == before.t_s and sim.steps == 1
        for key, val in sim.true_state().items():
            np.testing.assert_array_equal(val, state[key])


@pytest.mark.parametrize("q, payload", [
    ([0.0, 0.0], None), ([0.0, math.nan, 0.0], None), ([0.0, 0.0, 0.0], -1.0), ([0.0, 0.0, 0.0], math.inf),
])
def test_invalid_resets_are_rejected(q, payload):
    with SeaArmSim(identify.BENCH) as sim:
        with pytest.raises(InvalidReset):
            sim.reset(q, payload)


def test_reset_restores_pose_time_and_payload():
    with SeaArmSim(SimConfig(payload_kg=2.0, q0_rad=(0.5, 0.5, 0.5))) as sim:
        for _ in range(100):
            sim.step([0.0, 0.0, 0.0])
        sim.reset((0.2, 0.4, 0.6), payload_kg=6.0)
        m = sim.measure()
        assert m.t_s == 0.0 and sim.payload_kg == 6.0
        np.testing.assert_allclose(m.q_rad, [0.2, 0.4, 0.6], atol=2e-5)
        np.testing.assert_allclose(m.qd_rad_s, 0.0)
        # The new payload is really there: gravity compensation for 6 kg holds the arm.
        g = np.array(identify.gravity_nm((0.2, 0.4, 0.6), 6.0))
        for _ in range(500):
            sim.step(g)
        assert np.abs(sim.measure().q_rad - [0.2, 0.4, 0.6]).max() < 0.02


def test_several_sims_coexist_and_are_deterministic():
    cfg_a = SimConfig(payload_kg=6.0, q0_rad=(0.5, 0.5, 0.5))
    cfg_b = SimConfig(payload_kg=2.0, q0_rad=(0.2, 0.3, 0.4))
    with SeaArmSim(cfg_a) as a, SeaArmSim(cfg_b) as b, SeaArmSim(cfg_a) as a2:
        for k in range(200):
            cmd = [3.0 * math.sin(0.05 * k), 1.0, -1.0]
            a.step(cmd)
            b.step([0.0, 0.0, 0.0])
            a2.step(cmd)
        np.testing.assert_array_equal(a.measure().q_rad, a2.measure().q_rad)
        assert np.abs(a.measure().q_rad - b.measure().q_rad).max() > 0.05


def test_end_effector_matches_model_kinematics():
    q0 = (0.4, 0.7, 1.1)
    with SeaArmSim(SimConfig(q0_rad=q0, encoder_quantization=False)) as sim:
        for _ in range(50):
            sim.step([0.0, 0.0, 0.0])
        m = sim.measure()
    model = arm_model()
    np.testing.assert_allclose(m.ee_m, np.asarray(model.fk(m.q_rad)).ravel(), atol=1e-12)
    ee_v = np.asarray(model.ee_velocity(m.q_rad, m.qd_rad_s)).ravel()
    np.testing.assert_allclose(m.ee_mps, ee_v, atol=1e-12)


def test_encoders_are_quantised_to_their_counts():
    with SeaArmSim(SimConfig(q0_rad=(0.123456789, 0.5, 0.5))) as sim:
        m = sim.measure()
    res = 2 * math.pi / REFERENCE_ROBOT.actuators[0].link_encoder_counts
    assert abs(m.q_rad[0] - 0.123456789) <= res / 2
    assert abs(m.q_rad[0] / res - round(m.q_rad[0] / res)) < 1e-6


def test_soft_limit_pushes_back_outside_the_range():
    # Joint 2 driven below its 0 rad lower limit: the wall engages and stops it near the margin.
    cfg = SimConfig(payload_kg=0.0, q0_rad=(0.0, 0.2, 0.5))
    with SeaArmSim(cfg) as sim:
        active, q2 = [], []
        for _ in range(600):
            sim.step([0.0, -8.0, 0.0])
            m = sim.measure()
            active.append(m.soft_limit_active[1])
            q2.append(m.q_rad[1])
    assert any(active)
    assert min(q2) > -cfg.soft_limit_margin_rad - 0.05   # the 0.35 rad end stop is never reached
    assert q2[-1] < 0.0                                   # but the command does push past the range
