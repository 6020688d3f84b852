"""The CasADi arm model equals PyBullet's rigid-body dynamics on the URDF of the same description."""

import numpy as np
import pybullet as pb
import pytest

from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.model import arm_model, rk4_step
from purpose_robot.urdf import write_urdf


@pytest.fixture(scope="module", params=[0.0, 2.0, 6.0], ids=lambda m: f"payload{m:g}kg")
def bullet(request, tmp_path_factory):
    payload = request.param
    cid = pb.connect(pb.DIRECT)
    path = write_urdf(REFERENCE_ROBOT.with_payload(payload), tmp_path_factory.mktemp("urdf"))
    body = pb.loadURDF(str(path), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
    pb.setGravity(0, -REFERENCE_ROBOT.gravity_mps2, 0, physicsClientId=cid)
    yield cid, body, payload
    pb.disconnect(cid)


def _states(n=25, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield rng.uniform(-np.pi, np.pi, 3), rng.uniform(-5, 5, 3), rng.uniform(-30, 30, 3)


def test_mass_matrix_matches_pybullet(bullet):
    cid, body, payload = bullet
    model = arm_model()
    for q, _, _ in _states():
        M_pb = np.array(pb.calculateMassMatrix(body, q.tolist(), physicsClientId=cid))
        M = np.array(model.mass(q, payload))
        assert np.max(np.abs(M - M_pb)) <= 1e-9 * np.max(np.abs(M_pb))
        assert np.all(np.linalg.eigvalsh(M) > 0)


def test_inverse_dynamics_matches_pybullet(bullet):
    cid, body, payload = bullet
    model = arm_model()
    for q, qd, qdd in _states():
        tau_pb = np.array(pb.calculateInverseDynamics(body, q.tolist(), qd.tolist(), qdd.tolist(),
                                                      physicsClientId=cid))
        for tau in (model.tau(q, qd, qdd, payload), np.asarray(model.rnea(q, qd, qdd, payload)).ravel()):
            assert np.max(np.abs(tau - tau_pb)) <= 1e-9 * np.max(np.abs(tau_pb))


def test_forward_dynamics_inverts_inverse_dynamics():
    model = arm_model()
    for q, qd, qdd in _states(seed=3):
        u = model.tau(q, qd, qdd, 6.0)
        np.testing.assert_allclose(model.qdd(q, qd, u, 6.0), qdd, rtol=1e-9, atol=1e-9)


def test_gravity_figures_of_robot_model_doc():
    """robot-model.md: a straight horizontal hold needs 50.6 Nm for the 6 kg payload, ~72 Nm in all."""
    model = arm_model()
    horizontal = np.array([np.pi / 2, 0.0, 0.0])
    payload_only = model.gravity(horizontal, 6.0) - model.gravity(horizontal, 0.0)
    assert float(payload_only[0]) == pytest.approx(6 * 9.81 * 0.86, rel=1e-12)
    assert float(model.gravity(horizontal, 6.0)[0]) == pytest.approx(72.0, abs=0.5)
    assert REFERENCE_ROBOT.arm_mass_kg == pytest.approx(7.0)


def test_energy_is_conserved_without_torque():
    """RK4 of the model with u = 0 conserves kinetic + potential energy (a physics check of M, C, g)."""
    model = arm_model()
    lengths = REFERENCE_ROBOT.lengths_m

    def energy(q, qd):
        M = np.array(model.mass(q, 2.0))
        phi = np.cumsum(q)
        base, V = 0.0, 0.0
        for link, ang in zip(REFERENCE_ROBOT.links, phi, strict=True):
            V += link.mass_kg * 9.81 * (base - link.com_m * np.cos(ang))
            base -= link.length_m * np.cos(ang)
        V += 2.0 * 9.81 * base
        assert base == pytest.approx(-np.sum(lengths * np.cos(phi)))
        return 0.5 * qd @ M @ qd + V

    q, qd = np.array([1.0, 0.5, 0.3]), np.array([0.0, 1.0, -2.0])
    e0 = energy(q, qd)
    for _ in range(500):
        q, qd = rk4_step(model, q, qd, np.zeros(3), 2.0, 1e-3)
    assert energy(q, qd) == pytest.approx(e0, abs=1e-6)
