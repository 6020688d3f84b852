"""The one description of the reference robot (``shared/docs/robot-model.md``).

Every part of the project (planner model, tracker model, simulator URDF, tests, benchmarks)
reads the arm from here, and this module reads it from the robot's pair of files,
``purpose_robot/robots/reference_arm.urdf`` (kinematics, inertias, joint limits) and
``reference_arm.actuators.yaml`` (the series-elastic actuators and planning caps), through
:func:`purpose_robot.robot_files.load_robot`: the files are the one source of truth. Units are SI
and stated on every field: lengths in m, masses in kg, angles in rad, speeds in rad/s, torques
in Nm.

Conventions (seed paper eq. 1): planar arm in the x-y plane, joints rotate about +z, joint
angles are relative, ``q = [0, 0, 0]`` hangs straight down, gravity acts along -y. The classes
hold any number of planar links (the 4-link shipped arm); most of the stack still assumes 3
(docs/robot_model.md lists where).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


def _ref(attr: str):  # type: ignore[no-untyped-def]
    """Default of a field: the reference robot's value (read from its files at import)."""
    return lambda: getattr(REFERENCE_ROBOT, attr)


def _ref_limit(attr: str):  # type: ignore[no-untyped-def]
    return lambda: getattr(REFERENCE_ROBOT.limits, attr)


@dataclass(frozen=True)
class Link:
    """One rigid link.

    Attributes:
        length_m: joint-to-joint length l_i.
        mass_kg: link mass m_i.
        com_m: distance of the centre of mass from the proximal joint, c_i.
        inertia_kgm2: inertia about the CoM around z (thin rod: m l^2 / 12).
    """

    length_m: float
    mass_kg: float
    com_m: float
    inertia_kgm2: float


@dataclass(frozen=True)
class JointLimits:
    """Limits of seed section II-B and eq. (5), per joint.

    Attributes:
        q_min_rad, q_max_rad: joint range.
        qd_max_rad_s: planning speed cap (below the 4 rad/s rated speed, for back-EMF margin;
            joint 3's cap of 5 rad/s is the paper's).
        u_max_nm: continuous torque, symmetric (|u_i| <= u_max_i).
    """

    q_min_rad: tuple[float, ...] = field(default_factory=_ref_limit("q_min_rad"))
    q_max_rad: tuple[float, ...] = field(default_factory=_ref_limit("q_max_rad"))
    qd_max_rad_s: tuple[float, ...] = field(default_factory=_ref_limit("qd_max_rad_s"))
    u_max_nm: tuple[float, ...] = field(default_factory=_ref_limit("u_max_nm"))


@dataclass(frozen=True)
class Actuator:
    """Series-elastic actuator of one joint (motor, strain-wave gear, torsional spring) and its drive.

    No defaults: every value comes from the robot's actuator file (``robots/*.actuators.yaml``).

    The paper gives only power, continuous torque and rated speed (and the 30 Hz DOB); the rest
    are plausible values for a 400 W / 200 W brushless SEA chosen by the simulator
    (``sea_driver_sim``) and justified in ``docs/sea_driver_sim.md``. Torques and speeds are
    joint side (after the gear) unless the name says motor side.

    Attributes:
        power_w: motor rated power.
        gear_ratio: strain-wave reduction N (motor angle = N * gear output angle).
        rotor_inertia_kgm2: rotor (plus wave generator) inertia on the motor side; the joint
            side sees N^2 times it.
        spring_stiffness_nm_rad: series spring stiffness between gear output and link.
        spring_damping_nms_rad: series spring (material) damping.
        peak_torque_nm: joint-side torque the motor can produce at stall (current limit).
        continuous_torque_nm: rated continuous joint-side torque; high-level commands are
            clipped to it (the planner's u_max).
        no_load_speed_rad_s: joint-side speed at which back-EMF cancels the supply (48 V); the
            motoring torque falls linearly from peak at stall to zero there.
        gear_viscous_nms_rad: viscous friction of motor and gear, joint side.
        gear_coulomb_nm: Coulomb (dry) friction of motor and gear, joint side.
        motor_encoder_counts: counts per motor-shaft revolution (motor-side encoder).
        link_encoder_counts: counts per revolution of the link-side absolute encoder.
        torque_kp: proportional gain of the spring-torque loop (Nm of motor torque per Nm of
            torque error, dimensionless).
        torque_kd_s: derivative gain of the spring-torque loop (Nm per Nm/s, in s).
        torque_derivative_filter_hz: first-order low-pass on the torque-error derivative.
        dob_cutoff_hz: -3 dB frequency of the disturbance observer's Q-filter (2nd-order
            Butterworth), the paper's 30 Hz rejection frequency.
    """

    power_w: float
    gear_ratio: float
    rotor_inertia_kgm2: float
    spring_stiffness_nm_rad: float
    spring_damping_nms_rad: float
    peak_torque_nm: float
    continuous_torque_nm: float
    no_load_speed_rad_s: float
    gear_viscous_nms_rad: float
    gear_coulomb_nm: float
    motor_encoder_counts: int
    link_encoder_counts: int
    torque_kp: float
    torque_kd_s: float
    torque_derivative_filter_hz: float
    dob_cutoff_hz: float

    @property
    def reflected_inertia_kgm2(self) -> float:
        """Rotor inertia seen at the joint, N^2 J_m."""
        return self.gear_ratio**2 * self.rotor_inertia_kgm2


class LimitArrays:
    """The joint limits of ``self.limits`` (a :class:`JointLimits`) as numpy arrays; shared by the
    planar :class:`Robot` and the tracker's URDF arm."""

    limits: JointLimits

    @property
    def q_min(self) -> np.ndarray:
        return np.array(self.limits.q_min_rad)

    @property
    def q_max(self) -> np.ndarray:
        return np.array(self.limits.q_max_rad)

    @property
    def qd_max(self) -> np.ndarray:
        return np.array(self.limits.qd_max_rad_s)

    @property
    def u_max(self) -> np.ndarray:
        return np.array(self.limits.u_max_nm)


@dataclass(frozen=True)
class Robot(LimitArrays):
    """The arm plus its payload.

    Every default is the reference robot's value (from its files); ``Robot()`` is the
    reference arm.

    Attributes:
        links: the links, base to tip (three for the reference arm).
        base_mass_kg: the fixed base actuator (never moves; only for the 7 kg total).
        payload_kg: point mass rigidly fixed at the end effector, l_n along the last link.
        limits: joint limits.
        actuators: one SEA per joint.
        gravity_mps2: magnitude of gravity along -y.
        joint_names: the URDF's joint names, base to tip.
    """

    links: tuple[Link, ...] = field(default_factory=_ref("links"))
    base_mass_kg: float = field(default_factory=_ref("base_mass_kg"))
    payload_kg: float = 0.0
    limits: JointLimits = field(default_factory=_ref("limits"))
    actuators: tuple[Actuator, ...] = field(default_factory=_ref("actuators"))
    gravity_mps2: float = field(default_factory=_ref("gravity_mps2"))
    joint_names: tuple[str, ...] = field(default_factory=_ref("joint_names"))

    def with_payload(self, payload_kg: float) -> Robot:
        """Same arm carrying another payload (kg, finite and >= 0)."""
        if not math.isfinite(payload_kg) or payload_kg < 0.0:
            raise ValueError(f"payload must be a finite mass >= 0 kg, got {payload_kg!r}")
        return replace(self, payload_kg=float(payload_kg))

    @property
    def lengths_m(self) -> np.ndarray:
        return np.array([lk.length_m for lk in self.links])

    @property
    def reach_m(self) -> float:
        """Distance from joint 1 to the end effector when fully extended (0.86 m for the reference)."""
        return float(sum(lk.length_m for lk in self.links))

    @property
    def arm_mass_kg(self) -> float:
        return float(self.base_mass_kg + sum(lk.mass_kg for lk in self.links))

    @property
    def n_joints(self) -> int:
        return len(self.links)


# The reference robot without payload, read from its two files; tasks attach theirs with
# ``with_payload``.
from purpose_robot.robot_files import ROBOTS_DIR, load_robot  # noqa: E402  (needs the classes above)

REFERENCE_URDF = ROBOTS_DIR / "reference_arm.urdf"
REFERENCE_ACTUATORS = ROBOTS_DIR / "reference_arm.actuators.yaml"
REFERENCE_ROBOT: Robot = load_robot(REFERENCE_URDF, REFERENCE_ACTUATORS).robot
GRAVITY_MPS2 = REFERENCE_ROBOT.gravity_mps2
JOINT_NAMES: tuple[str, ...] = REFERENCE_ROBOT.joint_names
N_JOINTS = len(JOINT_NAMES)

# Payloads of the reference tasks (robot-model.md): strong and blend lift 6 kg, fast throws 2 kg.
TASK_PAYLOAD_KG = {"strong": 6.0, "fast": 2.0, "blend": 6.0}
PAYLOAD_MAX_KG = 20.0  # the largest payload planned or tracked (kg): beyond it the arm cannot hold itself

# q = 0 hangs down: the start of every reference task, EE at (0, -0.86).
HANGING_Q = (0.0, 0.0, 0.0)
# The 1 kHz loop's designed command delay, in control periods: the command answering the state
# measured at tick k acts from tick k + 1 on (as on a real fieldbus, where it goes out with the
# next cycle's frame). The driver applies commands this late; the tracker predicts across it.
COMMAND_DELAY_TICKS = 1
# The upright target of the strong and blend tasks.
UPRIGHT_TARGET_M = (0.0, 0.86)
