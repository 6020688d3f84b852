"""The simulated arm: PyBullet rigid links driven through one series-elastic actuator per joint.

Per joint i (all quantities joint side, i.e. motor angles divided by the gear ratio N):

    B theta''  = tau_m - tau_s - tau_f(theta') + d      motor + gear, B = N^2 J_m  (integrated here)
    tau_s      = k (theta - q) + b (theta' - q')         series spring, applied to the link
    M(q) q'' + C(q, q') q' + g(q) = tau_s                rigid arm                  (PyBullet)

with tau_f = gear viscous + smoothed Coulomb friction, d an optional injected disturbance and
tau_m the motor torque after the drive's limits: the motoring torque falls linearly with
speed from the peak (stall) torque to zero at the no-load speed (back-EMF at 48 V); braking
torque is limited by the peak torque. Both sides are integrated with semi-implicit (symplectic)
Euler on the same sub-step (``SimConfig.substeps`` per 1 ms control period); PyBullet's
TORQUE_CONTROL is re-sent before every ``stepSimulation``.

Once per control period the low-level torque loop (:class:`~sea_driver_sim.torque_loop.TorqueLoop`,
PD + DOB) turns the desired spring torque into the motor torque command. The desired spring
torque is the high-level command (clipped to the continuous torque) plus the soft-limit
walls; a zero command is the zero-torque mode. Sensors are the hardware's: a motor-side and a
link-side encoder (quantised), measured torque = k * encoder deflection.

World inputs (the simulated world, not the robot's sensors): an external force on the end
effector, planar (x, y) N in the world frame, held (a pull) or for a duration (a push), applied
by PyBullet at the EE point (``applyExternalForce`` on the payload link, world frame, every
sub-step: checked against M qdd + h = u + J^T f in ``tests/test_estimation.py``); and the payload
changed at run time (``changeDynamics`` of the payload link: no URDF reload, cheap enough for the
1 kHz loop).

    sim = SeaArmSim(SimConfig(payload_kg=6.0, q0_rad=(0.0, 0.0, 0.0)))
    sim.step(tau_cmd_nm)        # (n,) Nm, one control period
    m = sim.measure()           # Measurement
    sim.set_external_force((20.0, 0.0))                  # held from the next step on (N, world)
    sim.set_external_force((30.0, 0.0), duration_s=0.2)  # a push on top of it, for 0.2 s
    sim.set_payload(7.5)                                  # kg, from the next step on

Any robot (issue 15 item 4): ``SimConfig(model=shipped_robot("panda"), q0_rad=...)`` builds the
arm from a :class:`~purpose_robot.robot_files.RobotModel` (URDF + actuator file): PyBullet loads
that robot's URDF (end stops moved out by ``hard_stop_margin_rad``, the payload the mass of its
named frame, every link without an ``<inertial>`` given mass 0: PyBullet would give it 1 kg),
gravity along the URDF root's -z (REP 103), one SEA per joint from the actuator file, every
array (n,) and the EE position/velocity from the URDF dynamics' FK in the base frame ((x, y) for
a planar arm, (x, y, z) otherwise); the external force then has as many components, in the base
frame. Without ``model`` the simulator is the planar ``SimConfig.robot`` (the reference arm by
default) in the URDF ``purpose_robot.urdf`` writes, exactly as before.
"""

from __future__ import annotations

import math
import numbers
import re
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pybullet

from purpose_robot.description import N_JOINTS, REFERENCE_ROBOT, Robot
from purpose_robot.urdf import _OFF_PLANE_INERTIA_KGM2, urdf_text
from sea_driver_sim.errors import InvalidCommand, InvalidConfig, InvalidReset, InvalidSimInput
from sea_driver_sim.torque_loop import TorqueLoop

if TYPE_CHECKING:
    from purpose_robot.robot_files import RobotModel

# Bounds of the world inputs (larger values are refused as InvalidSimInput, never applied). The
# arm's joints carry 65/65/36 Nm continuous: 200 N at the end effector is far beyond what it can
# resist anywhere, a payload of 20 kg too (it lifts 6-7.5 kg).
MAX_EXTERNAL_FORCE_N = 200.0      # norm of the planar force
MAX_PUSH_DURATION_S = 60.0
MAX_SIM_PAYLOAD_KG = 20.0
# The payload link of the reference arm's URDF (purpose_robot.urdf: link3 -> payload on the fixed joint
# payload_mount); an n-link planar Robot's is link n, a RobotModel's the link of its payload frame
PAYLOAD_LINK = 3


@dataclass(frozen=True)
class SimConfig:
    """Options of one simulated arm (every field has its unit in the name).

    Attributes:
        payload_kg: point mass at the end effector.
        q0_rad: initial link angles (arm at rest, springs relaxed).
        control_period_s: period of ``step`` and of the SEA torque loops (1 kHz).
        substeps: physics sub-steps per control period (10 -> 0.1 ms).
        dob_enabled: disturbance observer on (False: PD + feedforward only, for comparison).
        torque_loop_enabled: False leaves the motors unpowered (no torque loop at all): the link
            then drags the reflected rotor inertia and gear friction, for comparison.
        locked_output: links clamped at ``q0_rad`` (blocked-output test bench for the torque
            loop); PyBullet is not stepped.
        encoder_quantization: round encoder readings to their counts (hardware-like).
        hard_stop_margin_rad: mechanical end stops this far outside the joint range (PyBullet
            joint limits); None: no end stops.
        soft_limit_margin_rad: the soft-limit wall starts this far outside the joint range.
        soft_limit_stiffness_nm_rad, soft_limit_damping_nms_rad: the wall (a spring-damper
            torque added to the desired torque, only outside the range plus margin).
        friction_smoothing_rad_s: speed over which Coulomb friction reaches its value (tanh).
        robot: the planar arm (its actuators carry every SEA number and gain), used without ``model``.
        model: a robot read from its URDF and actuator file (``purpose_robot.robot_files``);
            when given it is the simulated arm and ``robot`` is not used.
    """

    payload_kg: float = 0.0
    q0_rad: tuple[float, ...] = (0.0, 0.0, 0.0)
    control_period_s: float = 1e-3
    substeps: int = 10
    dob_enabled: bool = True
    torque_loop_enabled: bool = True
    locked_output: bool = False
    encoder_quantization: bool = True
    hard_stop_margin_rad: float | None = 0.35
    soft_limit_margin_rad: float = 0.05
    soft_limit_stiffness_nm_rad: float = 500.0
    soft_limit_damping_nms_rad: float = 20.0
    friction_smoothing_rad_s: float = 0.01
    robot: Robot = field(default=REFERENCE_ROBOT)
    model: RobotModel | None = None


@dataclass(frozen=True)
class Measurement:
    """What the hardware's sensors and drives report at time ``t_s`` (arrays are copies).

    Attributes (n = the robot's joints, k = 2 for a planar arm, 3 for a spatial one):
        t_s: simulated time.
        q_rad: (n,) link-side encoder angles.
        qd_rad_s: (n,) link velocities.
        tau_nm: (n,) measured spring torque k * (motor_q - q) from the encoders.
        motor_q_rad: (n,) motor encoder angle divided by the gear ratio (gear output side).
        deflection_rad: (n,) spring deflection motor_q - q.
        dob_estimate_nm: (n,) disturbance the DOB estimated (joint side).
        saturated: (n,) the command was clipped to the continuous torque, or the motor hit its
            speed-dependent (back-EMF) or peak limit during the last period.
        ee_m: (k,) end-effector position; ee_mps: (k,) its velocity (base frame).
        tau_ref_nm: (n,) desired spring torque after clipping and soft limits.
        motor_torque_nm: (n,) mean joint-side motor torque produced over the last period.
        soft_limit_active: (n,) the soft-limit wall acted on the last command.
    """

    t_s: float
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    tau_nm: np.ndarray
    motor_q_rad: np.ndarray
    deflection_rad: np.ndarray
    dob_estimate_nm: np.ndarray
    saturated: np.ndarray
    ee_m: np.ndarray
    ee_mps: np.ndarray
    tau_ref_nm: np.ndarray
    motor_torque_nm: np.ndarray
    soft_limit_active: np.ndarray


def check_pose(q_rad: object, what: str = "q_rad", n_joints: int = N_JOINTS) -> tuple[float, ...]:
    """``n_joints`` finite angles (rad) as a tuple, or :class:`InvalidReset`."""
    try:
        arr = np.asarray(q_rad, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidReset(f"{what} must be {n_joints} numbers: {exc}") from exc
    if arr.shape != (n_joints,) or not np.all(np.isfinite(arr)):
        raise InvalidReset(f"{what} must be {n_joints} finite angles in rad, got {q_rad!r}")
    return tuple(float(v) for v in arr)


def check_payload(payload_kg: object) -> float:
    """A finite mass >= 0 (kg), or :class:`InvalidReset`."""
    try:
        m = float(payload_kg)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidReset(f"payload_kg must be a number: {exc}") from exc
    if not math.isfinite(m) or m < 0.0:
        raise InvalidReset(f"payload_kg must be a finite mass >= 0 kg, got {payload_kg!r}")
    return m


def check_torque(tau_cmd_nm: object, n_joints: int = N_JOINTS) -> list[float]:
    """``n_joints`` finite torques (Nm) as a list, or :class:`InvalidCommand` (never applied).

    Accepts a flat sequence of n real numbers (bools and strings are refused) or a numeric
    array of shape (n,).
    """
    if type(tau_cmd_nm) is list and len(tau_cmd_nm) == n_joints and all(type(v) is float for v in tau_cmd_nm):
        if not all(math.isfinite(v) for v in tau_cmd_nm):  # the common case, cheaply
            raise InvalidCommand(f"torque command has a non-finite value: {tau_cmd_nm}")
        return list(tau_cmd_nm)
    if isinstance(tau_cmd_nm, np.ndarray):
        if tau_cmd_nm.shape != (n_joints,):
            raise InvalidCommand(f"torque command must have shape ({n_joints},), got {tau_cmd_nm.shape}")
        if tau_cmd_nm.dtype.kind not in "fiu":
            raise InvalidCommand(f"torque command is not numeric (dtype {tau_cmd_nm.dtype})")
        values = tau_cmd_nm.tolist()
    elif isinstance(tau_cmd_nm, list | tuple):
        if len(tau_cmd_nm) != n_joints:
            raise InvalidCommand(f"torque command must have {n_joints} values, got {len(tau_cmd_nm)}")
        values = list(tau_cmd_nm)
        if not all(isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_) for v in values):
            raise InvalidCommand(f"torque command is not {n_joints} numbers: {tau_cmd_nm!r}")
    else:
        raise InvalidCommand(f"torque command must be a sequence of {n_joints} numbers, got {tau_cmd_nm!r}")
    vals = [float(v) for v in values]
    if not all(math.isfinite(v) for v in vals):
        raise InvalidCommand(f"torque command has a non-finite value: {vals}")
    return vals


def check_external_force(force_n: object, dims: int = 2) -> tuple[float, ...]:
    """A force (fx, fy) N (``dims`` 3: (fx, fy, fz)), finite, norm <= MAX_EXTERNAL_FORCE_N, or
    :class:`InvalidSimInput`."""
    names = "(fx, fy)" if dims == 2 else "(fx, fy, fz)"
    try:
        arr = np.asarray(force_n, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidSimInput(f"external force must be {dims} numbers {names} in N: {exc}") from exc
    if arr.shape != (dims,) or not np.all(np.isfinite(arr)):
        raise InvalidSimInput(f"external force must be {dims} finite numbers {names} in N, got {force_n!r}")
    norm = float(math.hypot(*arr))
    if norm > MAX_EXTERNAL_FORCE_N:
        raise InvalidSimInput(f"external force of {norm:.1f} N is above the {MAX_EXTERNAL_FORCE_N:.0f} N accepted")
    return tuple(float(v) for v in arr)


def check_push_duration(duration_s: object) -> float:
    """A push duration in (0, MAX_PUSH_DURATION_S] s, or :class:`InvalidSimInput`."""
    try:
        d = float(duration_s)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidSimInput(f"push duration must be a number of s: {exc}") from exc
    if not (math.isfinite(d) and 0.0 < d <= MAX_PUSH_DURATION_S):
        raise InvalidSimInput(f"push duration must be in (0, {MAX_PUSH_DURATION_S:.0f}] s, got {duration_s!r}")
    return d


def check_sim_payload(payload_kg: object) -> float:
    """A run-time payload in [0, MAX_SIM_PAYLOAD_KG] kg, or :class:`InvalidSimInput`."""
    try:
        m = float(payload_kg)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidSimInput(f"payload must be a number of kg: {exc}") from exc
    if not (math.isfinite(m) and 0.0 <= m <= MAX_SIM_PAYLOAD_KG):
        raise InvalidSimInput(f"payload must be a finite mass in [0, {MAX_SIM_PAYLOAD_KG:.0f}] kg, got {payload_kg!r}")
    return m


def _sim_urdf(robot: Robot, hard_stop_margin_rad: float | None) -> str:
    """The project URDF with its joint limits moved out to the simulator's end stops.

    PyBullet enforces URDF revolute limits as hard constraints; the arm's range is a planning
    range (q = 0 hangs on the lower bound of joints 2 and 3), so the end stops sit
    ``hard_stop_margin_rad`` outside it, or are removed (lower > upper) when None.
    """
    lim = robot.limits
    count = [0]

    def sub(_m: re.Match[str]) -> str:
        i = count[0]
        count[0] += 1
        if hard_stop_margin_rad is None:
            return 'lower="1" upper="-1"'
        lo = lim.q_min_rad[i] - hard_stop_margin_rad
        hi = lim.q_max_rad[i] + hard_stop_margin_rad
        return f'lower="{lo:.17g}" upper="{hi:.17g}"'

    text = re.sub(r'lower="[^"]*" upper="[^"]*"', sub, urdf_text(robot))
    if count[0] != robot.n_joints:
        raise InvalidConfig(f"expected {robot.n_joints} joint limits in the URDF, found {count[0]}")
    return text


def _model_sim_urdf(model: RobotModel, payload_kg: float, hard_stop_margin_rad: float | None) -> str:
    """A robot's own URDF as the simulator loads it: the actuated joints' limits moved out to the
    end stops (removed when None, as :func:`_sim_urdf`), the payload as its frame's mass (a point
    mass: zero inertia) and every other link without ``<inertial>`` given mass 0 (PyBullet would
    give it 1 kg)."""
    root = ET.fromstring(model.urdf_text)
    joints = {str(j.get("name")): j for j in root.findall("joint")}
    for i, name in enumerate(model.joint_names):
        lim = joints[name].find("limit")
        if lim is None:
            raise InvalidConfig(f"joint {name!r} of {model.urdf_path} has no <limit>")
        if hard_stop_margin_rad is None:
            lim.set("lower", "1")
            lim.set("upper", "-1")
        else:
            lim.set("lower", f"{model.q_min_rad[i] - hard_stop_margin_rad:.17g}")
            lim.set("upper", f"{model.q_max_rad[i] + hard_stop_margin_rad:.17g}")
    for link in root.findall("link"):
        is_payload = link.get("name") == model.payload_frame
        old = link.find("inertial")
        if old is not None and not is_payload:
            continue
        if old is not None:
            link.remove(old)
        mass = payload_kg if is_payload else 0.0
        ET.SubElement(link, "inertial").extend([
            ET.Element("origin", {"xyz": "0 0 0", "rpy": "0 0 0"}),
            ET.Element("mass", {"value": f"{mass:.17g}"}),
            ET.Element("inertia", {k: "0" for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")})])
    return ET.tostring(root, encoding="unicode")


def forward_kinematics(robot: Robot, q: Sequence[float], qd: Sequence[float]) -> tuple[list[float], list[float]]:
    """EE position (2,) m and velocity (2,) m/s, seed eq. (1), in plain floats."""
    px = py = vx = vy = 0.0
    phi = phid = 0.0
    for i, link in enumerate(robot.links):
        phi += q[i]
        phid += qd[i]
        s, c = math.sin(phi), math.cos(phi)
        px += link.length_m * s
        py -= link.length_m * c
        vx += link.length_m * c * phid
        vy += link.length_m * s * phid
    return [px, py], [vx, vy]


class SeaArmSim:
    """One simulated arm with one SEA per joint, in its own PyBullet DIRECT client.

    Args:
        config: options (payload, initial pose, sub-steps, ...).

    Raises:
        InvalidConfig: a config value is out of range.
        InvalidReset: the initial pose or payload is malformed.
    """

    def __init__(self, config: SimConfig | None = None):
        cfg = config if config is not None else SimConfig()
        if cfg.substeps < 1 or not cfg.control_period_s > 0.0:
            raise InvalidConfig("substeps must be >= 1 and control_period_s > 0")
        self.config = cfg
        self.robot = cfg.robot
        self.model = cfg.model
        if self.model is not None:
            acts = self.model.actuators
            q_min, q_max = self.model.q_min_rad, self.model.q_max_rad
            self.joint_names = tuple(self.model.joint_names)
            # the EE in the base frame from the one kinematics (the URDF dynamics' FK)
            self._dyn = self.model.dynamics()
            self.ee_dims = len(self._dyn.position_axes)
        else:
            acts = self.robot.actuators
            q_min, q_max = self.robot.limits.q_min_rad, self.robot.limits.q_max_rad
            self.joint_names = tuple(self.robot.joint_names)
            self.ee_dims = 2
        self.n_joints = n = len(acts)
        self._k = [a.spring_stiffness_nm_rad for a in acts]
        self._b = [a.spring_damping_nms_rad for a in acts]
        self._visc = [a.gear_viscous_nms_rad for a in acts]
        self._coul = [a.gear_coulomb_nm for a in acts]
        self._peak = [a.peak_torque_nm for a in acts]
        self._cont = [a.continuous_torque_nm for a in acts]
        self._peak_slope = [a.peak_torque_nm / a.no_load_speed_rad_s for a in acts]  # Nm per rad/s
        self._inv_inertia = [1.0 / a.reflected_inertia_kgm2 for a in acts]
        self._res_link = [2.0 * math.pi / a.link_encoder_counts for a in acts]
        self._res_motor = [2.0 * math.pi / (a.motor_encoder_counts * a.gear_ratio) for a in acts]
        self._q_min = list(q_min)
        self._q_max = list(q_max)
        self._dt_sub = cfg.control_period_s / cfg.substeps
        self.loop = TorqueLoop(acts, cfg.control_period_s, dob_enabled=cfg.dob_enabled)
        self._cid = pybullet.connect(pybullet.DIRECT)
        self._body = -1
        self._payload_loaded: float | None = None
        self._joints = list(range(n))
        self._payload_link = n  # purpose_robot.urdf: link1..n, then the payload link
        self._base_rotation = np.eye(3)  # base frame -> PyBullet world (the URDF root)
        self._disturbance = [0.0] * n
        self._lengths = [] if self.model is not None else [lk.length_m for lk in self.robot.links]
        self.reset(cfg.q0_rad, cfg.payload_kg)

    # ------------------------------------------------------------------ setup
    def _load(self, payload_kg: float) -> None:
        cid = self._cid
        if self._body >= 0:
            pybullet.removeBody(self._body, physicsClientId=cid)
        model = self.model
        if model is None:
            robot = self.robot.with_payload(payload_kg)
            text = _sim_urdf(robot, self.config.hard_stop_margin_rad)
        else:
            text = _model_sim_urdf(model, payload_kg, self.config.hard_stop_margin_rad)
        with tempfile.TemporaryDirectory(prefix="sea_sim_") as tmp:
            path = Path(tmp) / "arm.urdf"
            path.write_text(text)
            self._body = pybullet.loadURDF(str(path), useFixedBase=True,
                                           flags=pybullet.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        if model is None:
            pybullet.setGravity(0.0, -robot.gravity_mps2, 0.0, physicsClientId=cid)
        else:
            self._index_model_joints()
            pybullet.setGravity(0.0, 0.0, -model.gravity_mps2, physicsClientId=cid)  # REP 103: the root's -z
        pybullet.setPhysicsEngineParameter(fixedTimeStep=self._dt_sub, numSubSteps=0, physicsClientId=cid)
        for j in range(pybullet.getNumJoints(self._body, physicsClientId=cid)):
            pybullet.changeDynamics(self._body, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                                    physicsClientId=cid)
        pybullet.setJointMotorControlArray(self._body, self._joints, pybullet.VELOCITY_CONTROL,
                                           forces=[0.0] * self.n_joints, physicsClientId=cid)
        self._payload_loaded = payload_kg

    def _index_model_joints(self) -> None:
        """PyBullet's joint indices of the model's joints (in q order), of the payload link and
        of the base frame's rotation in the world (a RobotModel's URDF)."""
        assert self.model is not None
        cid, body = self._cid, self._body
        by_name, by_child = {}, {}
        for j in range(pybullet.getNumJoints(body, physicsClientId=cid)):
            info = pybullet.getJointInfo(body, j, physicsClientId=cid)
            by_name[info[1].decode()] = j
            by_child[info[12].decode()] = j
        self._joints = [by_name[name] for name in self.model.joint_names]
        self._payload_link = by_child[self.model.payload_frame]
        base = self.model.base_frame
        if base in by_child:
            orn = pybullet.getLinkState(body, by_child[base], computeForwardKinematics=True, physicsClientId=cid)[5]
        else:  # the root link
            orn = pybullet.getBasePositionAndOrientation(body, physicsClientId=cid)[1]
        self._base_rotation = np.array(pybullet.getMatrixFromQuaternion(orn)).reshape(3, 3)

    def reset(self, q0_rad: object, payload_kg: float | None = None) -> None:
        """Put the arm at rest at ``q0_rad`` with relaxed springs (and a new payload if given).

        Raises:
            InvalidReset: pose not n finite angles or payload not a finite mass >= 0.
        """
        n = self.n_joints
        q0 = check_pose(q0_rad, "q0_rad", n)
        payload = self._payload_loaded if payload_kg is None else check_payload(payload_kg)
        if payload is None:
            payload = check_payload(self.config.payload_kg)
        if payload != self._payload_loaded or self._body < 0:
            self._load(payload)
        for i, j in enumerate(self._joints):
            pybullet.resetJointState(self._body, j, q0[i], 0.0, physicsClientId=self._cid)
        self.payload_kg = payload
        self._q = list(q0)
        self._qd = [0.0] * n
        self._th = list(q0)  # motor angle / N, rad
        self._thd = [0.0] * n
        self._lock_q = list(q0)
        self.t_s = 0.0
        self.steps = 0
        self._sensed: tuple[int, list[float], list[float], list[float]] | None = None
        self.loop.reset()
        self._sat = [False] * n
        self._soft = [False] * n
        self._tau_ref = [0.0] * n
        self._um_mean = [0.0] * n
        self._ts_mean = [0.0] * n
        # world inputs: a reset starts a fresh experiment without external force
        self._held_force: tuple[float, ...] = (0.0,) * self.ee_dims
        self._push_force: tuple[float, ...] = (0.0,) * self.ee_dims
        self._push_end_step = 0  # the push acts in the steps before this one

    def close(self) -> None:
        """Disconnect the PyBullet client (the object is unusable afterwards)."""
        if self._cid >= 0:
            pybullet.disconnect(physicsClientId=self._cid)
            self._cid = -1

    def __enter__(self) -> SeaArmSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_motor_disturbance(self, tau_nm: object) -> None:
        """Joint-side disturbance torque (n,) Nm acting on the motors from now on (test input)."""
        self._disturbance = check_torque(tau_nm, self.n_joints)

    # ------------------------------------------------------------------ world inputs
    def set_external_force(self, force_n: object, duration_s: float | None = None) -> None:
        """An external force (fx, fy) N on the end effector, in the world frame, from the next step.

        Without ``duration_s`` it is the held force (a pull), until replaced; (0, 0) ends it. With
        ``duration_s`` it is a push, added to the held force for that long (rounded to whole
        control periods, at least one) of simulated time; a new push replaces a running one.

        Raises:
            InvalidSimInput: not 2 finite numbers, a norm above ``MAX_EXTERNAL_FORCE_N``, or a
                duration outside (0, ``MAX_PUSH_DURATION_S``]; nothing changes.
        """
        f = check_external_force(force_n, self.ee_dims)
        if duration_s is None:
            self._held_force = f
            return
        d = check_push_duration(duration_s)
        self._push_force = f
        self._push_end_step = self.steps + max(1, round(d / self.config.control_period_s))

    def external_force_n(self) -> tuple[float, ...]:
        """The external force (fx, fy) N (a spatial robot: (fx, fy, fz)) the next step applies
        (held plus a running push)."""
        if self.steps < self._push_end_step:
            return tuple(h + p for h, p in zip(self._held_force, self._push_force, strict=True))
        return self._held_force

    def set_payload(self, payload_kg: object) -> None:
        """Change the payload (kg, point mass at the end effector) from the next step on, keeping
        the motion (``changeDynamics`` of the payload link; no reload, no reset).

        Raises:
            InvalidSimInput: not a finite mass in [0, ``MAX_SIM_PAYLOAD_KG``] kg; nothing changes.
        """
        m = check_sim_payload(payload_kg)
        # the inertia the URDF gives the point mass (purpose_robot.urdf; 0 in a model's URDF), or
        # PyBullet invents one
        off = _OFF_PLANE_INERTIA_KGM2 if self.model is None else 0.0
        pybullet.changeDynamics(self._body, self._payload_link, mass=m, localInertiaDiagonal=[off, off, 0.0],
                                physicsClientId=self._cid)
        self.payload_kg = m
        self._payload_loaded = m

    # ------------------------------------------------------------------ sensors
    def _encoders(self) -> tuple[list[float], list[float]]:
        """(link angles, motor angles / N) as the encoders read them."""
        if not self.config.encoder_quantization:
            return list(self._q), list(self._th)
        q = [round(self._q[i] / r) * r for i, r in enumerate(self._res_link)]
        th = [round(self._th[i] / r) * r for i, r in enumerate(self._res_motor)]
        return q, th

    def _measured_torque(self) -> tuple[list[float], list[float], list[float]]:
        """(measured spring torque, link encoders, motor encoders); read once per state (the
        1 kHz path asks for it twice: the state it publishes, the torque loop's next input)."""
        cached = self._sensed
        if cached is not None and cached[0] == self.steps:
            return cached[1], cached[2], cached[3]
        q, th = self._encoders()
        tau = [self._k[i] * (th[i] - q[i]) for i in range(self.n_joints)]
        self._sensed = (self.steps, tau, q, th)
        return tau, q, th

    # ------------------------------------------------------------------ stepping
    def step(self, tau_cmd_nm: object) -> None:
        """Advance one control period under the high-level torque command (n,) Nm.

        Raises:
            InvalidCommand: NaN/inf or not n values; nothing is applied.
        """
        n = self.n_joints
        cmd = check_torque(tau_cmd_nm, n)
        # Desired spring torque: command clipped to the continuous torque, plus soft-limit walls.
        tau_meas, q_enc, _ = self._measured_torque()
        sat = [False] * n
        soft = [False] * n
        ref = [0.0] * n
        cfg = self.config
        for i in range(n):
            c = cmd[i]
            if c > self._cont[i]:
                c, sat[i] = self._cont[i], True
            elif c < -self._cont[i]:
                c, sat[i] = -self._cont[i], True
            lo = self._q_min[i] - cfg.soft_limit_margin_rad
            hi = self._q_max[i] + cfg.soft_limit_margin_rad
            if q_enc[i] < lo:
                c += cfg.soft_limit_stiffness_nm_rad * (lo - q_enc[i]) - cfg.soft_limit_damping_nms_rad * min(
                    self._qd[i], 0.0)
                soft[i] = True
            elif q_enc[i] > hi:
                c -= cfg.soft_limit_stiffness_nm_rad * (q_enc[i] - hi) + cfg.soft_limit_damping_nms_rad * max(
                    self._qd[i], 0.0)
                soft[i] = True
            ref[i] = c
        u = self.loop.update(ref, tau_meas)
        if not cfg.torque_loop_enabled:
            u = [0.0] * n

        dt = self._dt_sub
        k, b, visc, coul, dist = self._k, self._b, self._visc, self._coul, self._disturbance
        peak, slope, inv_inertia = self._peak, self._peak_slope, self._inv_inertia
        inv_ws = 1.0 / cfg.friction_smoothing_rad_s
        q, qd, th, thd = self._q, self._qd, self._th, self._thd
        um_sum = [0.0] * n
        ts_sum = [0.0] * n
        tau_link = [0.0] * n
        locked = cfg.locked_output
        cid, body, joints = self._cid, self._body, self._joints
        set_torques, step_sim, get_states = (pybullet.setJointMotorControlArray, pybullet.stepSimulation,
                                             pybullet.getJointStates)
        torque_mode = pybullet.TORQUE_CONTROL
        tanh = math.tanh
        rng = range(n)
        force = self.external_force_n()
        has_force = any(f != 0.0 for f in force)
        apply_force, world_frame = pybullet.applyExternalForce, pybullet.WORLD_FRAME
        sin, cos = math.sin, math.cos
        lengths = self._lengths
        payload_link = self._payload_link
        model_force = None
        if has_force and self.model is not None:  # base-frame force, in the world
            f3 = np.zeros(3)
            f3[: len(force)] = force
            model_force = (self._base_rotation @ f3).tolist()
        for _ in range(cfg.substeps):
            for i in rng:
                w = thd[i]
                ts = k[i] * (th[i] - q[i]) + b[i] * (w - qd[i])
                # Drive limits: the motoring torque falls linearly from the peak (stall) torque to
                # 0 at the no-load speed (back-EMF); braking is limited by the peak torque.
                if w >= 0.0:
                    hi_lim, lo_lim = peak[i] - slope[i] * w, -peak[i]
                else:
                    hi_lim, lo_lim = peak[i], -peak[i] - slope[i] * w
                if hi_lim < lo_lim:  # beyond twice the no-load speed: pure braking
                    hi_lim = lo_lim = 0.5 * (hi_lim + lo_lim)
                um = u[i]
                if um > hi_lim:
                    um = hi_lim
                    sat[i] = True
                elif um < lo_lim:
                    um = lo_lim
                    sat[i] = True
                w += dt * (um + dist[i] - ts - visc[i] * w - coul[i] * tanh(w * inv_ws)) * inv_inertia[i]
                thd[i] = w
                th[i] += dt * w
                um_sum[i] += um
                ts_sum[i] += ts
                tau_link[i] = ts
            if locked:
                continue
            set_torques(body, joints, torque_mode, forces=tau_link, physicsClientId=cid)
            if model_force is not None:  # at the payload frame's origin, world frame
                point = pybullet.getLinkState(body, payload_link, computeForwardKinematics=True,
                                              physicsClientId=cid)[4]
                apply_force(body, payload_link, model_force, point, world_frame, physicsClientId=cid)
            elif has_force:  # at the EE point, world frame; PyBullet clears it after every step
                a = sx = sy = 0.0
                for i, li in enumerate(lengths):
                    a += q[i]
                    sx += li * sin(a)
                    sy += li * cos(a)
                apply_force(body, payload_link, [force[0], force[1], 0.0], [sx, -sy, 0.0], world_frame,
                            physicsClientId=cid)
            step_sim(physicsClientId=cid)
            for i, st in enumerate(get_states(body, joints, physicsClientId=cid)):
                q[i] = st[0]
                qd[i] = st[1]
        if locked:
            for i in range(n):
                q[i], qd[i] = self._lock_q[i], 0.0
        inv = 1.0 / cfg.substeps
        self._um_mean = [s * inv for s in um_sum]
        self._ts_mean = [s * inv for s in ts_sum]
        self.loop.record_applied(self._um_mean)
        self._sat, self._soft, self._tau_ref = sat, soft, ref
        self.steps += 1
        self.t_s = self.steps * cfg.control_period_s

    # ------------------------------------------------------------------ output
    def measure(self) -> Measurement:
        """The sensors' reading now (see :class:`Measurement`)."""
        tau, q_enc, th_enc = self._measured_torque()
        if self.model is None:
            ee, ee_v = forward_kinematics(self.robot, q_enc, self._qd)
        else:
            ee = np.asarray(self._dyn.fk(q_enc)).ravel().tolist()
            ee_v = np.asarray(self._dyn.ee_velocity(q_enc, self._qd)).ravel().tolist()
        return Measurement(
            t_s=self.t_s,
            q_rad=np.array(q_enc),
            qd_rad_s=np.array(self._qd),
            tau_nm=np.array(tau),
            motor_q_rad=np.array(th_enc),
            deflection_rad=np.array(th_enc) - np.array(q_enc),
            dob_estimate_nm=np.array(self.loop.dob_estimate_nm),
            saturated=np.array(self._sat, dtype=bool),
            ee_m=np.array(ee),
            ee_mps=np.array(ee_v),
            tau_ref_nm=np.array(self._tau_ref),
            motor_torque_nm=np.array(self._um_mean),
            soft_limit_active=np.array(self._soft, dtype=bool),
        )

    def sensor_values(self) -> tuple[list[float], list[float], list[float]]:
        """What ``/joint_states`` carries, as plain lists (cheap, for the 1 kHz path): encoder link
        angles (rad), link velocities (rad/s), measured spring torque (Nm)."""
        tau, q_enc, _ = self._measured_torque()
        return q_enc, list(self._qd), tau

    def saturated_any(self) -> bool:
        """Some joint's command or motor was at a limit during the last period."""
        return True in self._sat

    def velocity_rad_s(self) -> list[float]:
        """Link velocities (n,) rad/s as a list (cheap; what the velocity sensor reads)."""
        return list(self._qd)

    def true_state(self) -> dict[str, np.ndarray]:
        """Exact internal state, for tests (not a sensor): q, qd, motor angle and speed (joint side),
        the spring torque on the link averaged over the last period (damping included), and the
        external force the next step applies (world frame, N)."""
        return {"q_rad": np.array(self._q), "qd_rad_s": np.array(self._qd),
                "motor_q_rad": np.array(self._th), "motor_qd_rad_s": np.array(self._thd),
                "spring_torque_mean_nm": np.array(self._ts_mean),
                "external_force_n": np.array(self.external_force_n())}
