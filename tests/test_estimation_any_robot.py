"""The external-force estimator and the simulator's push for robots from their files (issue 15),
ROS-free: the 7-joint Panda (a spatial arm: a 3-D force at the end effector, the momentum
observer through its 3 x 7 position Jacobian) and the 4-link planar arm, against the force the
SEA simulator loading the robot's URDF applies (as ``test_estimation.py`` does for the
reference arm).

The arm is held at rest in a bent pose by the driver's hold law (gravity of the robot's URDF
dynamics + PD) with 5 physics sub-steps (as in the graph); the estimator sees what
``/joint_states`` carries (encoder q, qd, the measured spring torques).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pytest

from purpose_control.estimation import (
    EstimatorOptions,
    ExternalForceEstimator,
    force_dims,
    observer_function,
    up_direction,
)
from purpose_control.reference import UrdfArm
from purpose_robot.robot_files import shipped_robot
from sea_driver_sim.commands import parse_push
from sea_driver_sim.errors import InvalidSimInput
from sea_driver_sim.sim import SeaArmSim, SimConfig
from sea_driver_sim.watchdog import GravityTorque

SUBSTEPS = 5
K_O = EstimatorOptions().observer_gain_per_s
# Bent poses inside the URDF ranges, well away from singular ones (the smallest singular value of
# the position Jacobian 0.25 m for the Panda, 0.28 m for the 4-link arm).
POSES = {
    "panda": (0.3, -0.4, 0.2, -2.0, 0.3, 1.8, 0.5),
    "planar4_arm": (1.2, 0.9, 0.6, 0.4),
}
# hold law: stiff on the strong joints, softer on the light ones (Nm/rad, Nm s/rad)
KP = {"panda": (300.0,) * 4 + (40.0,) * 3, "planar4_arm": (200.0, 200.0, 60.0, 30.0)}
KD = {"panda": (25.0,) * 4 + (2.0,) * 3, "planar4_arm": (25.0, 25.0, 5.0, 2.0)}
PAYLOAD_KG = 1.0


@lru_cache(maxsize=4)
def _model(name: str):
    model = shipped_robot(name)
    return model, UrdfArm(model)


@dataclass
class Run:
    t_s: np.ndarray
    applied_n: np.ndarray     # (k, d) the force the simulator applied in the step before each state
    force_n: np.ndarray       # (k, d) the estimate at each state
    payload_kg: np.ndarray
    observability: np.ndarray

    def window(self, t0: float, t1: float) -> slice:
        return slice(int(np.searchsorted(self.t_s, t0 - 1e-9)), int(np.searchsorted(self.t_s, t1 - 1e-9)))


def hold_run(name: str, seconds: float, events: dict[float, Callable[[SeaArmSim], None]],
             options: EstimatorOptions, sim_payload_kg: float = PAYLOAD_KG) -> Run:
    """The robot held at its pose; ``events`` at their times (s); the estimator fed every state."""
    model, arm = _model(name)
    q_hold = np.array(POSES[name])
    est = ExternalForceEstimator(options, arm)
    d = est.force_dims
    g = GravityTorque(options.payload_kg, dynamics=arm.dynamics)
    kp, kd = np.array(KP[name]), np.array(KD[name])
    todo = sorted(events.items())
    k_n = int(round(seconds * 1000))
    out = Run(np.zeros(k_n), np.zeros((k_n, d)), np.zeros((k_n, d)), np.zeros(k_n), np.zeros(k_n))
    with SeaArmSim(SimConfig(model=model, payload_kg=sim_payload_kg, q0_rad=tuple(q_hold), substeps=SUBSTEPS)) as sim:
        applied = np.zeros(d)
        for k in range(k_n):
            q, qd, tau = sim.sensor_values()
            est.update(sim.t_s, q, qd, tau)
            out.t_s[k], out.applied_n[k] = sim.t_s, applied
            out.force_n[k], out.payload_kg[k], out.observability[k] = est.force_n, est.payload_kg, est.observability
            while todo and todo[0][0] <= sim.t_s + 1e-9:
                todo.pop(0)[1](sim)
            applied = np.array(sim.external_force_n())
            sim.step((np.array(g(q)) + kp * (q_hold - np.array(q)) - kd * np.array(qd)).tolist())
    return out


def test_the_observer_is_sized_from_the_robot():
    """2 force components for the planar arms, 3 for the Panda; the vertical of the payload fit is
    against the URDF's gravity; the reference arm's function is the one it always was."""
    panda = _model("panda")[1]
    planar4 = _model("planar4_arm")[1]
    assert force_dims(panda) == 3 and force_dims(planar4) == 2
    assert up_direction(panda) == pytest.approx((0.0, 0.0, 1.0)) and up_direction(planar4) == (0.0, 1.0)
    fn = observer_function(panda)
    assert fn.size1_in(0) == 21 and fn.size1_out(0) == 7 * 7 + 2 * 3 + 3 and fn.size1_out(1) == 2 * 3 + 3 + 7
    ref = observer_function()
    assert ref.size1_out(0) == 28 and ref.size1_out(1) == 10 and ref.n_instructions() == 852


@pytest.mark.parametrize("name, force", [
    ("panda", (12.0, -8.0, 15.0)),
    ("panda", (-20.0, 10.0, 0.0)),
    ("planar4_arm", (15.0, -10.0)),
])
def test_held_3d_force_is_estimated_at_the_end_effector(name, force):
    """A force held from 0.3 s (the payload known): the estimate reaches it with the observer's
    time constant and then stays on it, every component, at rest in the bent pose."""
    run = hold_run(name, 1.0, {0.3: lambda sim: sim.set_external_force(force)},
                   EstimatorOptions(payload_kg=PAYLOAD_KG, estimate_payload=False))
    before = run.window(0.1, 0.3)
    assert np.abs(run.force_n[before]).max() < 0.3            # no force, no estimate (measured 0.06 N)
    after = run.window(0.5, 1.0)                              # 10 time constants after the step
    np.testing.assert_allclose(run.applied_n[after], np.broadcast_to(force, run.applied_n[after].shape))
    err = run.force_n[after] - run.applied_n[after]
    # measured (2026-12-23): 0.053 N (Panda), 0.018 N (4-link) at most, of forces up to 22 N
    assert np.abs(err).max() < 0.3, np.abs(err).max(axis=0)
    # the step response: 63 % within 1/K_o (+ 2 ms for the step's timing; measured 20 ms)
    w = run.window(0.3, 0.6)
    main = int(np.argmax(np.abs(force)))
    frac = run.force_n[w, main] / force[main]
    assert 1e3 * (run.t_s[w][int(np.argmax(frac >= 0.63))] - 0.3) < 1e3 / K_O + 2.0
    assert run.observability[after].min() > 0.99


def test_3d_push_lasts_its_duration_and_the_estimate_follows_it():
    """A 3-D push of 0.2 s on the Panda (the driver's /sim/external_push): applied for exactly
    its duration; the estimate follows it there and falls back to zero after."""
    push = (0.0, 25.0, -10.0)
    run = hold_run("panda", 1.0, {0.3: lambda sim: sim.set_external_force(push, duration_s=0.2)},
                   EstimatorOptions(payload_kg=PAYLOAD_KG, estimate_payload=False))
    on = np.linalg.norm(run.applied_n, axis=1) > 0
    assert abs(on.sum() - 200) <= 1
    during, after = run.window(0.4, 0.5), run.window(0.7, 1.0)
    assert np.abs(run.force_n[during] - np.array(push)).max() < 0.5   # measured 0.19 N
    assert np.abs(run.force_n[after]).max() < 0.3                     # measured 0.04 N


def test_spatial_payload_fit_takes_the_vertical_and_leaves_a_horizontal_force():
    """The Panda, payload fit on: 1 kg more on the simulated arm is relabelled payload within a
    few payload time constants (the fit along the URDF's vertical, z), while a horizontal force
    held meanwhile stays force."""
    horizontal = (15.0, -10.0, 0.0)
    events = {0.3: lambda sim: sim.set_payload(PAYLOAD_KG + 1.0),
              0.4: lambda sim: sim.set_external_force(horizontal)}
    run = hold_run("panda", 4.0, events, EstimatorOptions(payload_kg=PAYLOAD_KG))
    end = run.window(3.5, 4.0)
    # measured: 1.99 kg, and the force within 0.14 N (z: the payload's share)
    assert abs(run.payload_kg[end].mean() - (PAYLOAD_KG + 1.0)) < 0.1
    assert np.abs(run.force_n[end] - np.array(horizontal)).max() < 1.0


def test_push_request_takes_as_many_components_as_the_robot():
    """/sim/external_push: (fx, fy) for a planar arm, (fx, fy, fz) for a spatial one; the other
    count is refused with the count in the message."""
    three = json.dumps({"force_n": [1.0, 2.0, 3.0], "duration_s": 0.2})
    two = json.dumps({"force_n": [1.0, 2.0], "duration_s": 0.2})
    assert parse_push(three, 3) == ((1.0, 2.0, 3.0), 0.2)
    assert parse_push(two) == ((1.0, 2.0), 0.2)
    with pytest.raises(InvalidSimInput, match="2 finite numbers"):
        parse_push(three)
    with pytest.raises(InvalidSimInput, match="3 finite numbers"):
        parse_push(two, 3)
    with pytest.raises(InvalidSimInput, match="sim_push"):
        parse_push(json.dumps({"force_n": [1.0, 2.0, 3.0, 4.0], "duration_s": 0.2}), 3)
