"""The URDF dynamics (adam-robotics' CasADi backend) equal three independent computations.

(a) the hand-written Lagrangian / Newton-Euler model of ``purpose_robot.model``, (b) PyBullet's
mass matrix, inverse dynamics and Jacobian on the URDF ``purpose_robot.urdf`` writes, (c)
Pinocchio's CRBA, RNEA, non-linear effects, gravity and frame kinematics. All at seeded random
states, to 1e-9 (relative to the largest entry). A spatial 4-joint arm (rotated base, skewed
axes, full inertia tensors) checks the 3-D path against PyBullet and
Pinocchio too. Wrong inputs give ``UrdfModelError`` with a message naming the problem.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet as pb
import pytest

from purpose_robot.description import JOINT_NAMES, REFERENCE_ROBOT, Link, Robot
from purpose_robot.model import build_arm_model
from purpose_robot.urdf import urdf_text, write_urdf
from purpose_robot.urdf_dynamics import UrdfModelError, build_urdf_dynamics, reference_urdf_dynamics

PAYLOADS_KG = (0.0, 0.7, 2.0, 6.0)
TOL = 1e-9


def _close(a, b, tol=TOL):
    a, b = (np.asarray(x, dtype=float) for x in (a, b))
    a, b = (x.ravel() if x.ndim == 2 and x.shape[1] == 1 else x for x in (a, b))  # (k, 1) DM -> (k,)
    assert a.shape == b.shape
    scale = max(1.0, float(np.max(np.abs(b))))
    err = float(np.max(np.abs(a - b)))
    assert err <= tol * scale, f"max error {err:.3e} > {tol:g} x {scale:.3g}"


def _states(n_joints=3, n=25, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield rng.uniform(-np.pi, np.pi, n_joints), rng.uniform(-5, 5, n_joints), rng.uniform(-30, 30, n_joints)


@pytest.fixture(scope="module")
def dyn():
    return reference_urdf_dynamics()


# An arm other than the reference one: other lengths, masses, CoMs and inertias (not rods).
OTHER_ROBOT = Robot(links=(Link(0.41, 3.1, 0.17, 0.071), Link(0.27, 1.4, 0.16, 0.013), Link(0.19, 0.6, 0.05, 0.004)),
                    gravity_mps2=9.80665)


@pytest.mark.parametrize("robot", [REFERENCE_ROBOT, OTHER_ROBOT], ids=["reference", "other"])
def test_matches_hand_written_model(robot):
    dyn = reference_urdf_dynamics(robot)
    hand = build_arm_model(robot)
    for i, (q, qd, qdd) in enumerate(_states(seed=1)):
        m = PAYLOADS_KG[i % len(PAYLOADS_KG)]
        _close(dyn.mass(q, m), hand.mass(q, m))
        _close(dyn.bias(q, qd, m), hand.bias(q, qd, m))
        _close(dyn.gravity(q, m), hand.gravity(q, m))
        _close(dyn.tau(q, qd, qdd, m), hand.tau(q, qd, qdd, m))
        _close(dyn.tau(q, qd, qdd, m), np.asarray(hand.rnea(q, qd, qdd, m)).ravel())
        _close(dyn.fk(q), hand.fk(q))
        _close(dyn.jac(q), hand.jac(q))
        _close(dyn.ee_velocity(q, qd), hand.ee_velocity(q, qd))


def test_hanging_pose_known_answers(dyn):
    """q = 0 hangs along -y: EE at (0, -0.86), no gravity torque; horizontal hold of 6 kg: 6 g 0.86 Nm more."""
    _close(dyn.fk(np.zeros(3)), [0.0, -REFERENCE_ROBOT.reach_m])
    _close(dyn.gravity(np.zeros(3), 6.0), np.zeros(3))
    horizontal = np.array([np.pi / 2, 0.0, 0.0])
    extra = np.asarray(dyn.gravity(horizontal, 6.0) - dyn.gravity(horizontal, 0.0)).ravel()
    assert extra[0] == pytest.approx(6 * 9.81 * 0.86, rel=1e-12)


@pytest.fixture(scope="module", params=PAYLOADS_KG, ids=lambda m: f"payload{m:g}kg")
def bullet(request, tmp_path_factory):
    payload = request.param
    cid = pb.connect(pb.DIRECT)
    path = write_urdf(REFERENCE_ROBOT.with_payload(payload), tmp_path_factory.mktemp("urdf"))
    body = pb.loadURDF(str(path), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
    pb.setGravity(0, -REFERENCE_ROBOT.gravity_mps2, 0, physicsClientId=cid)
    yield cid, body, payload
    pb.disconnect(cid)


def test_matches_pybullet(bullet, dyn):
    cid, body, payload = bullet
    payload_index = pb.getNumJoints(body, physicsClientId=cid) - 1
    assert pb.getJointInfo(body, payload_index, physicsClientId=cid)[12].decode() == "payload"
    for q, qd, qdd in _states(seed=2):
        M_pb = np.array(pb.calculateMassMatrix(body, q.tolist(), physicsClientId=cid))
        _close(dyn.mass(q, payload), M_pb)
        tau_pb = pb.calculateInverseDynamics(body, q.tolist(), qd.tolist(), qdd.tolist(), physicsClientId=cid)
        _close(dyn.tau(q, qd, qdd, payload), tau_pb)
        zero = [0.0] * 3
        g_pb = pb.calculateInverseDynamics(body, q.tolist(), zero, zero, physicsClientId=cid)
        _close(dyn.gravity(q, payload), g_pb)
        J_lin, _ = pb.calculateJacobian(body, payload_index, [0.0, 0.0, 0.0], q.tolist(), zero, zero,
                                        physicsClientId=cid)
        _close(dyn.jac(q), np.array(J_lin)[:2])
        pb.resetJointStatesMultiDof(body, [0, 1, 2], [[v] for v in q], physicsClientId=cid)
        pos = pb.getLinkState(body, payload_index, computeForwardKinematics=True, physicsClientId=cid)[4]
        _close(dyn.fk(q), pos[:2], tol=1e-6)  # getLinkState reports positions in single precision


def test_payload_input_is_the_difference_of_two_pybullet_urdfs(dyn, tmp_path):
    """d tau / d m (the symbolic input) equals PyBullet's tau(URDF with 1 kg) - tau(URDF with 0 kg)."""
    import casadi as ca

    q_s, qd_s, qdd_s, m_s = (ca.SX.sym(n, k) for n, k in (("q", 3), ("qd", 3), ("qdd", 3), ("m", 1)))
    dtau_dm = ca.Function("d", [q_s, qd_s, qdd_s, m_s],
                          [ca.jacobian(dyn.inverse_dynamics(q_s, qd_s, qdd_s, m_s), m_s)])
    taus = []
    for i, m in enumerate((0.0, 1.0)):
        cid = pb.connect(pb.DIRECT)
        body = pb.loadURDF(str(write_urdf(REFERENCE_ROBOT.with_payload(m), tmp_path / str(i))), useFixedBase=True,
                           flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        pb.setGravity(0, -REFERENCE_ROBOT.gravity_mps2, 0, physicsClientId=cid)
        taus.append([pb.calculateInverseDynamics(body, q.tolist(), qd.tolist(), qdd.tolist(), physicsClientId=cid)
                     for q, qd, qdd in _states(n=10, seed=3)])
        pb.disconnect(cid)
    for (q, qd, qdd), t0, t1 in zip(_states(n=10, seed=3), taus[0], taus[1], strict=True):
        _close(np.asarray(dtau_dm(q, qd, qdd, 3.0)).ravel(), np.subtract(t1, t0))


def test_payload_written_in_the_urdf_is_replaced_not_added(dyn):
    """A URDF written with a 3 kg payload gives the same functions (its payload link's inertial is dropped);
    with payload_link=False the 3 kg stay and the input adds on top."""
    text3 = urdf_text(REFERENCE_ROBOT.with_payload(3.0))
    replaced = build_urdf_dynamics(text3, JOINT_NAMES, "base", "payload", (0, -9.81, 0), (0, 1), payload_link=True)
    kept = build_urdf_dynamics(text3, JOINT_NAMES, "base", "payload", (0, -9.81, 0), (0, 1), payload_link=False)
    for q, qd, qdd in _states(n=10, seed=4):
        _close(replaced.tau(q, qd, qdd, 2.0), dyn.tau(q, qd, qdd, 2.0))
        _close(kept.tau(q, qd, qdd, 2.0), dyn.tau(q, qd, qdd, 5.0))
        _close(kept.mass(q, 0.0), dyn.mass(q, 3.0))


def _pinocchio(text, gravity_root):
    model = pin.buildModelFromXML(text)
    model.gravity.linear = np.asarray(gravity_root, dtype=float)
    return model, model.createData()


def _pin_mass(model, data, q):
    M = pin.crba(model, data, q)
    return np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle


@pytest.mark.parametrize("payload", PAYLOADS_KG)
def test_matches_pinocchio(dyn, payload):
    model, data = _pinocchio(urdf_text(REFERENCE_ROBOT.with_payload(payload)), (0, -REFERENCE_ROBOT.gravity_mps2, 0))
    assert [model.names[i] for i in range(1, model.njoints)] == list(JOINT_NAMES)
    frame = model.getFrameId("payload")
    for q, qd, qdd in _states(seed=5):
        _close(dyn.mass(q, payload), _pin_mass(model, data, q))
        _close(dyn.tau(q, qd, qdd, payload), pin.rnea(model, data, q, qd, qdd))
        _close(dyn.bias(q, qd, payload), pin.nonLinearEffects(model, data, q, qd))
        _close(dyn.gravity(q, payload), pin.computeGeneralizedGravity(model, data, q))
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        _close(dyn.fk(q), data.oMf[frame].translation[:2])
        J = pin.getFrameJacobian(model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        _close(dyn.jac(q), J[:2])


def test_unlisted_joints_are_locked_at_zero():
    """A prismatic finger (0.3 kg) not in joint_names is locked at 0: equal to Pinocchio's reduced model."""
    finger = ('<link name="finger"><inertial><origin xyz="0.02 -0.03 0" rpy="0 0 0"/><mass value="0.3"/>'
              '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial></link>'
              '<joint name="finger_slide" type="prismatic"><parent link="link3"/><child link="finger"/>'
              '<origin xyz="0 -0.1 0" rpy="0 0 0"/><axis xyz="1 0 0"/>'
              '<limit lower="0" upper="0.04" effort="10" velocity="1"/></joint></robot>')
    text = urdf_text().replace("</robot>", finger)
    dyn = _build(text)
    full, _ = _pinocchio(text, (0, -REFERENCE_ROBOT.gravity_mps2, 0))
    model = pin.buildReducedModel(full, [full.getJointId("finger_slide")], pin.neutral(full))
    data = model.createData()
    for q, qd, qdd in _states(n=10, seed=8):
        _close(dyn.mass(q, 0.0), _pin_mass(model, data, q))
        _close(dyn.tau(q, qd, qdd, 0.0), pin.rnea(model, data, q, qd, qdd))


def test_forward_dynamics_inverts_inverse_dynamics(dyn):
    for q, qd, qdd in _states(n=10, seed=6):
        _close(dyn.qdd(q, qd, dyn.tau(q, qd, qdd, 6.0), 6.0), qdd)


# ---- a spatial arm: the 3-D path (rotated base, skewed axes, full inertias) ----

def _spatial_urdf(payload_kg: float) -> str:
    rng = np.random.default_rng(11)

    def inertial(mass):
        # a solid box of random sides, rotated: off-diagonal terms, and PyBullet's triangle inequality holds
        x, y, z = rng.uniform(0.05, 0.4, 3)
        R = pin.rpy.rpyToMatrix(*rng.uniform(-np.pi, np.pi, 3))
        inertia = R @ np.diag([y * y + z * z, x * x + z * z, x * x + y * y]) @ R.T * mass / 12.0
        xyz = " ".join(f"{v:.17g}" for v in rng.uniform(-0.1, 0.1, 3))
        rpy = " ".join(f"{v:.17g}" for v in rng.uniform(-0.5, 0.5, 3))
        return (f'<inertial><origin xyz="{xyz}" rpy="{rpy}"/><mass value="{mass:.17g}"/>'
                f'<inertia ixx="{inertia[0, 0]:.17g}" ixy="{inertia[0, 1]:.17g}" ixz="{inertia[0, 2]:.17g}" '
                f'iyy="{inertia[1, 1]:.17g}" iyz="{inertia[1, 2]:.17g}" izz="{inertia[2, 2]:.17g}"/></inertial>')

    parts = ['<?xml version="1.0"?>', '<robot name="spatial">', '<link name="world"/>',
             f'<link name="base">{inertial(2.0)}</link>',
             '<joint name="mount" type="fixed"><parent link="world"/><child link="base"/>'
             '<origin xyz="0.1 -0.2 0.3" rpy="0.3 -0.2 0.7"/></joint>']
    axes = ["0 0 1", "0 1 0", "0.6 0 0.8", "1 0 0"]
    types = ["revolute"] * 4  # (a continuous joint is (cos, sin) in Pinocchio; adam: the same as revolute)
    parent = "base"
    for i in range(4):
        name = f"l{i + 1}"
        parts.append(f'<link name="{name}">{inertial(1.5 - 0.25 * i)}</link>')
        xyz = " ".join(f"{v:.17g}" for v in rng.uniform(-0.3, 0.3, 3))
        rpy = " ".join(f"{v:.17g}" for v in rng.uniform(-0.6, 0.6, 3))
        parts.append(f'<joint name="j{i + 1}" type="{types[i]}"><parent link="{parent}"/><child link="{name}"/>'
                     f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axes[i]}"/>'
                     '<limit lower="-10" upper="10" effort="100" velocity="10"/></joint>')
        parent = name
    parts.append(f'<link name="tool"><inertial><mass value="{payload_kg:.17g}"/>'
                 '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>')
    parts.append('<joint name="tool_mount" type="fixed"><parent link="l4"/><child link="tool"/>'
                 '<origin xyz="0.05 0.12 -0.08" rpy="0 0 0"/></joint>')
    parts.append("</robot>")
    return "\n".join(parts)


SPATIAL_JOINTS = ("j1", "j2", "j3", "j4")
# Gravity along -z of the world (the URDF root); the model takes it in the base frame.
_MOUNT = pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 0.7), np.array([0.1, -0.2, 0.3]))
G_WORLD = np.array([0.0, 0.0, -9.81])


@pytest.fixture(scope="module")
def spatial():
    return build_urdf_dynamics(_spatial_urdf(0.0), SPATIAL_JOINTS, "base", "tool",
                               gravity_mps2=_MOUNT.rotation.T @ G_WORLD)


@pytest.mark.parametrize("payload", (0.0, 1.3))
def test_spatial_arm_matches_pinocchio_and_pybullet(spatial, payload, tmp_path):
    text = _spatial_urdf(payload)
    model, data = _pinocchio(text, G_WORLD)
    assert [model.names[i] for i in range(1, model.njoints)] == list(SPATIAL_JOINTS)
    frame = model.getFrameId("tool")
    path = tmp_path / "spatial.urdf"
    path.write_text(text)
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(path), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        pb.setGravity(*G_WORLD, physicsClientId=cid)
        for q, qd, qdd in _states(n_joints=4, n=15, seed=7):
            M = _pin_mass(model, data, q)
            tau = pin.rnea(model, data, q, qd, qdd)
            _close(spatial.mass(q, payload), M)
            _close(spatial.tau(q, qd, qdd, payload), tau)
            _close(spatial.bias(q, qd, payload), pin.nonLinearEffects(model, data, q, qd))
            _close(spatial.gravity(q, payload), pin.computeGeneralizedGravity(model, data, q))
            pin.computeJointJacobians(model, data, q)
            pin.framesForwardKinematics(model, data, q)
            p_base = _MOUNT.actInv(data.oMf[frame]).translation
            _close(spatial.fk(q), p_base)
            J_world = pin.getFrameJacobian(model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
            _close(spatial.jac(q), _MOUNT.rotation.T @ J_world)
            _close(spatial.mass(q, payload), pb.calculateMassMatrix(body, q.tolist(), physicsClientId=cid))
            _close(spatial.tau(q, qd, qdd, payload),
                   pb.calculateInverseDynamics(body, q.tolist(), qd.tolist(), qdd.tolist(), physicsClientId=cid))
    finally:
        pb.disconnect(cid)


# ---- wrong inputs: clear errors ----

def _build(text=None, joints=JOINT_NAMES, base="base", ee="payload", **kw):
    return build_urdf_dynamics(urdf_text() if text is None else text, joints, base, ee, (0, -9.81, 0), (0, 1), **kw)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"joints": ("joint1", "joint2", "elbow")}, "joint 'elbow' is not in the URDF"),
    ({"joints": ("joint1", "joint2", "payload_mount")}, "joint 'payload_mount' is 'fixed'"),
    ({"joints": ("joint1", "joint1", "joint2")}, "without repeats"),
    ({"joints": ()}, "non-empty"),
    ({"joints": ("joint1", "joint2", "slider"), "text": urdf_text().replace('name="joint3" type="revolute"',
                                                                          'name="slider" type="prismatic"')},
     "joint 'slider' is 'prismatic'.*adam-robotics 0.5.0"),
    ({"ee": "gripper"}, "frame 'gripper' is not a link"),
    ({"base": "world"}, "frame 'world' is not a link"),
    ({"base": "link2"}, "base frame 'link2' moves with the joints"),
    ({"ee": "link3"}, "leaf link on a fixed joint"),
])
def test_wrong_names_are_clear_errors(kwargs, message):
    with pytest.raises(UrdfModelError, match=message):
        _build(**kwargs)


@pytest.mark.parametrize(("old", "new", "message"), [
    ('izz="0.014999999999999999"', 'izz="nan"', "link 'link2' inertia: izz='nan' is not finite"),
    ('<mass value="2"/>', '<mass value="inf"/>', "link 'link2' mass: value='inf' is not finite"),
    ('<mass value="2"/>', '<mass value="-2"/>', "link 'link2': mass"),
    ('izz="0.014999999999999999"', 'izz="-5"', "link 'link2': inertia tensor is not positive semi-definite"),
    ('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>', "axis"),
    ('xyz="0 -0.34999999999999998 0"', 'xyz="0 abc 0"', "not a list of numbers"),
    ("</robot>", "", "not well-formed XML"),
])
def test_bad_urdf_values_are_clear_errors(old, new, message):
    text = urdf_text()
    assert old in text
    with pytest.raises(UrdfModelError, match=message):
        _build(text.replace(old, new, 1))


def test_missing_file_and_other_inputs_are_clear_errors(tmp_path):
    with pytest.raises(UrdfModelError, match="URDF file not found"):
        _build(str(tmp_path / "none.urdf"))
    with pytest.raises(UrdfModelError, match="root element is <sdf>"):
        _build("<sdf/>")
    with pytest.raises(UrdfModelError, match="gravity must be a finite 3-vector"):
        build_urdf_dynamics(urdf_text(), JOINT_NAMES, "base", "payload", (0, float("nan"), 0))
    with pytest.raises(UrdfModelError, match="position_axes"):
        build_urdf_dynamics(urdf_text(), JOINT_NAMES, "base", "payload", (0, -9.81, 0), (0, 3))
    # a file path works as well as the text
    path = write_urdf(directory=tmp_path)
    dyn = build_urdf_dynamics(path, JOINT_NAMES, "base", "payload", (0, -9.81, 0), (0, 1))
    _close(dyn.fk(np.zeros(3)), [0.0, -0.86])


# ---- every shipped robot (purpose_robot/robots): its URDF dynamics equal PyBullet's and Pinocchio's ----

SHIPPED = ("reference_arm", "planar4_arm", "panda")


def _with_payload_link(text: str, frame: str, payload_kg: float) -> str:
    """The shipped URDF with the payload as its frame's own mass (PyBullet gives a link without
    <inertial> 1 kg, so the massless payload frame needs an explicit one even at 0 kg)."""
    empty = f'<link name="{frame}"/>'
    assert empty in text
    return text.replace(empty, f'<link name="{frame}"><inertial><origin xyz="0 0 0" rpy="0 0 0"/>'
                               f'<mass value="{payload_kg!r}"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" '
                               'izz="0"/></inertial></link>')


def _shipped_states(robot, n, seed):
    """Random states inside the URDF's joint range (the Panda's joint 4 range excludes 0)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(robot.q_min_rad), np.array(robot.q_max_rad)
    for _ in range(n):
        k = robot.n_joints
        yield rng.uniform(lo, hi), rng.uniform(-3, 3, k), rng.uniform(-20, 20, k)


@pytest.fixture(scope="module", params=SHIPPED)
def shipped(request):
    from purpose_robot.robot_files import shipped_robot

    robot = shipped_robot(request.param)
    return robot, robot.dynamics()


@pytest.mark.parametrize("payload", (0.0, 2.5))
def test_shipped_robot_matches_pybullet(shipped, payload, tmp_path):
    robot, dyn = shipped
    path = tmp_path / "arm.urdf"
    path.write_text(_with_payload_link(robot.urdf_text, robot.payload_frame, payload))
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(path), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        pb.setGravity(0, 0, -robot.gravity_mps2, physicsClientId=cid)   # REP 103: the root's -z
        movable = [i for i in range(pb.getNumJoints(body, physicsClientId=cid))
                   if pb.getJointInfo(body, i, physicsClientId=cid)[2] != pb.JOINT_FIXED]
        assert [pb.getJointInfo(body, i, physicsClientId=cid)[1].decode() for i in movable] == list(robot.joint_names)
        for q, qd, qdd in _shipped_states(robot, 12, seed=21):
            _close(dyn.mass(q, payload), pb.calculateMassMatrix(body, q.tolist(), physicsClientId=cid))
            _close(dyn.tau(q, qd, qdd, payload),
                   pb.calculateInverseDynamics(body, q.tolist(), qd.tolist(), qdd.tolist(), physicsClientId=cid))
            zero = [0.0] * robot.n_joints
            _close(dyn.gravity(q, payload), pb.calculateInverseDynamics(body, q.tolist(), zero, zero,
                                                                        physicsClientId=cid))
    finally:
        pb.disconnect(cid)


@pytest.mark.parametrize("payload", (0.0, 2.5))
def test_shipped_robot_matches_pinocchio(shipped, payload):
    robot, dyn = shipped
    model, data = _pinocchio(_with_payload_link(robot.urdf_text, robot.payload_frame, payload),
                             (0, 0, -robot.gravity_mps2))
    assert [model.names[i] for i in range(1, model.njoints)] == list(robot.joint_names)
    ee, base = model.getFrameId(robot.payload_frame), model.getFrameId(robot.base_frame)
    axes = list(dyn.position_axes)
    for q, qd, qdd in _shipped_states(robot, 12, seed=22):
        _close(dyn.mass(q, payload), _pin_mass(model, data, q))
        _close(dyn.tau(q, qd, qdd, payload), pin.rnea(model, data, q, qd, qdd))
        _close(dyn.bias(q, qd, payload), pin.nonLinearEffects(model, data, q, qd))
        _close(dyn.gravity(q, payload), pin.computeGeneralizedGravity(model, data, q))
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        R_wb = data.oMf[base].rotation
        _close(dyn.fk(q), data.oMf[base].actInv(data.oMf[ee]).translation[axes])
        J = pin.getFrameJacobian(model, data, ee, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        _close(dyn.jac(q), (R_wb.T @ J)[axes])


# ---- the generic recursive Newton-Euler (purpose_robot.rnea) against Pinocchio ----

@pytest.mark.parametrize("payload", (0.0, 2.5))
def test_generic_rnea_of_shipped_robots_matches_pinocchio(shipped, payload):
    robot, _ = shipped
    f = robot.rnea()
    model, data = _pinocchio(_with_payload_link(robot.urdf_text, robot.payload_frame, payload),
                             (0, 0, -robot.gravity_mps2))
    for q, qd, qdd in _shipped_states(robot, 12, seed=23):
        _close(np.asarray(f(q, qd, qdd, payload)).ravel(), pin.rnea(model, data, q, qd, qdd))


def test_generic_rnea_merges_fixed_children_and_rotated_bases():
    """The spatial test arm (rotated mount, skewed axes, rotated full inertias) with a 0.8 kg sensor fixed
    off-axis to l2 (rotated): equal to Pinocchio's RNEA (which merges fixed bodies its own way)."""
    from purpose_robot.rnea import build_rnea

    sensor = ('<link name="sensor"><inertial><origin xyz="0.03 -0.02 0.05" rpy="0.2 0.1 -0.3"/><mass value="0.8"/>'
              '<inertia ixx="2e-3" ixy="1e-4" ixz="0" iyy="3e-3" iyz="-2e-4" izz="1e-3"/></inertial></link>'
              '<joint name="sensor_mount" type="fixed"><parent link="l2"/><child link="sensor"/>'
              '<origin xyz="0.1 0.05 -0.07" rpy="0.4 -0.2 0.9"/></joint></robot>')
    for payload in (0.0, 1.3):
        text = _spatial_urdf(payload).replace("</robot>", sensor)
        f = build_rnea(text, "base", "tool", _MOUNT.rotation.T @ G_WORLD)
        model, data = _pinocchio(text, G_WORLD)
        for q, qd, qdd in _states(n_joints=4, n=12, seed=24):
            _close(np.asarray(f(q, qd, qdd, payload)).ravel(), pin.rnea(model, data, q, qd, qdd))
