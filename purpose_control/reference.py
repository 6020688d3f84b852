"""The reference a tracker follows: sampled states, accelerations and feedforward torques.

Shapes: ``t_s: (n,)`` s from the trajectory's start, ``q: (n, J)`` rad, ``qd: (n, J)`` rad/s,
``qdd: (n, J)`` rad/s^2, ``u_ff: (n, J)`` Nm, columns in the robot's joint order (J joints: 3 for
the reference arm, joint1..3; any robot's from its URDF, :class:`UrdfArm`).

Interpolation convention (``docs/architecture.md``): the planner publishes its interpolant
sampled exactly every 1 ms (the tracker's period), so the tracker interpolates *linearly*
between points (position error below 1e-6 rad at 1 ms spacing). Before the first point the
reference is the first point, after the last point it is the last point (clamped). Linear
interpolation of ``u_ff`` across a planner knot blends the two constant torques only inside the
one 1 ms sample interval that contains the knot; the tracker ticks on the 1 ms grid, so it reads
the planner's torques exactly.

Two sources:

* :meth:`Reference.from_joint_trajectory` reads a ``trajectory_msgs/JointTrajectory`` (or any
  object with ``joint_names`` and ``points`` with ``positions``, ``velocities``,
  ``accelerations``, ``effort`` and ``time_from_start`` as a ``builtin_interfaces/Duration``
  or a float in s). ``effort`` is the feedforward torque.
* :meth:`Reference.from_plan` / :meth:`Reference.from_dense` read the planner's ``Plan`` or its
  ``plan.dense()`` dict (``t, q, qd, qdd, u``).

:func:`validate_reference` checks a reference against the robot before it is accepted.

Any robot (issue 15 item 4): :class:`UrdfArm` wraps a ``RobotModel`` (URDF + actuator file) with
the attributes the tracker core reads from a ``Robot`` (limits, actuators, joint names, n); its
dynamics are the URDF's (``RobotModel.dynamics()``, adam-robotics). :func:`arm_dynamics` gives a
robot's CasADi model: the hand model (``purpose_robot.model.arm_model``) for a planar ``Robot``
(the reference arm: unchanged numbers), the URDF dynamics for a :class:`UrdfArm`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from purpose_control.errors import (
    JointNameMismatch,
    MalformedTrajectory,
    NonFiniteValue,
    NonIncreasingTime,
    PositionLimitViolation,
    SpeedLimitViolation,
    StartMismatch,
    TorqueLimitViolation,
)
from purpose_robot.description import JOINT_NAMES, REFERENCE_ROBOT, Actuator, JointLimits, LimitArrays, Robot

if TYPE_CHECKING:
    from purpose_robot.model import ArmModel
    from purpose_robot.robot_files import RobotModel
    from purpose_robot.urdf_dynamics import UrdfDynamics


class UrdfArm(LimitArrays):
    """A robot from its URDF and actuator file, as the tracker core sees a ``Robot``.

    Args:
        model: the loaded robot (``purpose_robot.robot_files.load_robot`` / ``shipped_robot``).

    Equal (and hashed) by its ``RobotModel``'s value, so the lru caches of the linearisation hit
    for a copy too (the gain worker receives the options pickled with every trajectory).
    """

    def __init__(self, model: RobotModel):
        self.model = model
        self.joint_names: tuple[str, ...] = tuple(model.joint_names)
        self.actuators: tuple[Actuator, ...] = tuple(model.actuators)
        self.limits = JointLimits(q_min_rad=tuple(model.q_min_rad), q_max_rad=tuple(model.q_max_rad),
                                  qd_max_rad_s=tuple(model.qd_max_rad_s), u_max_nm=tuple(model.u_max_nm))
        self.gravity_mps2 = float(model.gravity_mps2)
        self.payload_kg = 0.0

    def __repr__(self) -> str:
        return f"UrdfArm({self.model.name!r}, {self.n_joints} joints)"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, UrdfArm) and (other is self or other.model == self.model)

    def __hash__(self) -> int:
        return hash(self.model)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("dynamics", None)  # CasADi functions: rebuilt where needed (lru caches hit by value)
        return state

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @cached_property
    def dynamics(self) -> UrdfDynamics:
        """The URDF dynamics (built once, 0.4-2 s)."""
        return self.model.dynamics()


def arm_dynamics(robot: Robot | UrdfArm) -> ArmModel | UrdfDynamics:
    """The CasADi model of ``robot`` (same function names and signatures either way: ``fk``,
    ``jac``, ``mass``, ``bias``, ``gravity``, ``inverse_dynamics``, ``forward_dynamics``,
    ``ee_velocity``, numeric ``tau`` and ``qdd``): the hand model of a planar ``Robot``, the URDF's
    of a :class:`UrdfArm`."""
    if isinstance(robot, UrdfArm):
        return robot.dynamics
    from purpose_robot.model import arm_model

    return arm_model(robot)


def joint_count(robot: Robot | UrdfArm) -> int:
    """Number of joints of ``robot``."""
    return int(robot.n_joints)

# Largest trajectory accepted: a minute of 1 ms points (the planner's longest plan is 30 s). More
# points are refused before any array is allocated; a longer duration before it is resampled
# (two points a day apart would be 86 million 1 ms samples and gains).
MAX_POINTS = 60_000
MAX_DURATION_S = 60.0
MAX_SHOWN_CHARS = 200  # a rejection quotes at most this much of the offending value


def _shown(values: Any) -> str:
    text = repr(values)
    return text if len(text) <= MAX_SHOWN_CHARS else f"{text[:MAX_SHOWN_CHARS]}... ({len(text)} characters)"


def duration_to_s(d: Any) -> float:
    """A ``builtin_interfaces/Duration`` or ``Time`` (``sec``, ``nanosec``) or a number, in s."""
    if hasattr(d, "sec"):
        return float(d.sec) + 1e-9 * float(d.nanosec)
    return float(d)


@dataclass(frozen=True)
class TrajectoryPoint:
    """One point of a JointTrajectory-like structure (ROS-free stand-in for tests and tools)."""

    positions: Sequence[float]
    velocities: Sequence[float]
    accelerations: Sequence[float]
    effort: Sequence[float]
    time_from_start: float


@dataclass(frozen=True)
class JointTrajectoryLike:
    """ROS-free stand-in of ``trajectory_msgs/JointTrajectory`` (``start_stamp_s`` = header.stamp)."""

    joint_names: Sequence[str]
    points: Sequence[TrajectoryPoint]
    start_stamp_s: float = 0.0


@dataclass(frozen=True)
class Reference:
    """Sampled reference, see the module docstring for shapes and interpolation.

    Attributes:
        t_s: (n,) time from the start, s, strictly increasing after validation.
        q, qd, qdd: (n, J) joint positions (rad), velocities (rad/s), accelerations (rad/s^2).
        u_ff: (n, J) feedforward torque, Nm.
        start_stamp_s: requested start time on the node clock, s (0: start on receipt).
        payload_kg: payload the reference was planned for, if known (information only).
        source: where it came from ("joint_trajectory", "plan", "dense", ...).
    """

    t_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    u_ff: np.ndarray
    start_stamp_s: float = 0.0
    payload_kg: float | None = None
    source: str = "dense"

    def __post_init__(self) -> None:
        n = self.t_s.shape[0] if self.t_s.ndim == 1 else -1
        if n < 2:
            raise MalformedTrajectory(f"a reference needs at least 2 points in a 1-D time vector, got shape "
                                      f"{self.t_s.shape}")
        j = self.q.shape[1] if self.q.ndim == 2 and self.q.shape[1] >= 1 else -1
        if j < 0:
            raise MalformedTrajectory(f"q must have shape ({n}, joints), got {self.q.shape}")
        for name in ("q", "qd", "qdd", "u_ff"):
            arr = getattr(self, name)
            if arr.shape != (n, j):
                raise MalformedTrajectory(f"{name} must have shape ({n}, {j}), got {arr.shape}")

    @property
    def n_joints(self) -> int:
        return int(self.q.shape[1])

    @property
    def n_points(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    # ----------------------------------------------------------------------------------- sources
    @classmethod
    def from_dense(cls, dense: Mapping[str, Any], payload_kg: float | None = None,
                   source: str = "dense") -> Reference:
        """From a ``plan.dense()`` dict: ``t`` (n,) s, ``q, qd, qdd, u`` (n, 3)."""
        try:
            arrays = {k: np.array(dense[k], dtype=float) for k in ("t", "q", "qd", "qdd", "u")}
        except KeyError as exc:
            raise MalformedTrajectory(f"dense plan lacks field {exc}") from exc
        t = arrays["t"]
        return cls(t_s=t - (t[0] if t.size else 0.0), q=arrays["q"], qd=arrays["qd"], qdd=arrays["qdd"],
                   u_ff=arrays["u"], payload_kg=payload_kg, source=source)

    @classmethod
    def from_plan(cls, plan: Any) -> Reference:
        """From a planner ``Plan`` (its 1 ms dense interpolant)."""
        return cls.from_dense(plan.dense(), payload_kg=float(plan.payload_kg), source=f"plan:{plan.task}")

    @classmethod
    def from_joint_trajectory(cls, msg: Any, robot_joint_names: Sequence[str] = JOINT_NAMES) -> Reference:
        """From a JointTrajectory-like message; columns reordered to ``robot_joint_names``.

        ``velocities`` and ``effort`` are required on every point (the project's convention);
        empty ``accelerations`` read as zeros.

        Raises:
            JointNameMismatch: names are not exactly the robot's joints (any order, each once).
            MalformedTrajectory: fewer than 2 points, or a field of the wrong length.
        """
        names = list(msg.joint_names)
        if len(set(names)) != len(names) or set(names) != set(robot_joint_names):
            raise JointNameMismatch(f"joint_names {_shown(names)} must be the robot's joints "
                                    f"{list(robot_joint_names)} (any order, each once)")
        order = [names.index(j) for j in robot_joint_names]
        if len(msg.points) > MAX_POINTS:
            raise MalformedTrajectory(f"{len(msg.points)} points are more than the {MAX_POINTS} accepted")
        points = list(msg.points)
        if len(points) < 2:
            raise MalformedTrajectory(f"a trajectory needs at least 2 points, got {len(points)}")
        n = len(points)
        t = np.empty(n)
        nj = len(robot_joint_names)
        fields = {"positions": np.empty((n, nj)), "velocities": np.empty((n, nj)),
                  "accelerations": np.zeros((n, nj)), "effort": np.empty((n, nj))}
        for i, p in enumerate(points):
            t[i] = duration_to_s(p.time_from_start)
            for name, out in fields.items():
                values = list(getattr(p, name))
                if name == "accelerations" and not values:
                    continue
                if len(values) != len(names):
                    raise MalformedTrajectory(f"point {i}: {name} has {len(values)} values for "
                                              f"{len(names)} joints")
                out[i] = np.asarray(values, dtype=float)[order]
        header = getattr(msg, "header", None)
        source = "joint_trajectory"
        if header is not None:
            stamp = duration_to_s(header.stamp)
            frame = getattr(header, "frame_id", "")
            if isinstance(frame, str) and frame.startswith("replan:") and len(frame) <= 64:
                source = frame  # a re-planned segment's tag: "replan:<seq>:<state stamp ns>"
        else:
            stamp = float(getattr(msg, "start_stamp_s", 0.0))
        return cls(t_s=t, q=fields["positions"], qd=fields["velocities"], qdd=fields["accelerations"],
                   u_ff=fields["effort"], start_stamp_s=stamp, source=source)

    # ---------------------------------------------------------------------------------- sampling
    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, qdd, u_ff) at ``t_s`` by linear interpolation, clamped to [0, duration]."""
        t = self.t_s
        if t_s <= t[0]:
            return self.q[0].copy(), self.qd[0].copy(), self.qdd[0].copy(), self.u_ff[0].copy()
        if t_s >= t[-1]:
            return self.q[-1].copy(), self.qd[-1].copy(), self.qdd[-1].copy(), self.u_ff[-1].copy()
        k = int(np.searchsorted(t, t_s, side="right")) - 1
        a = (t_s - t[k]) / (t[k + 1] - t[k])
        b = 1.0 - a
        return (b * self.q[k] + a * self.q[k + 1], b * self.qd[k] + a * self.qd[k + 1],
                b * self.qdd[k] + a * self.qdd[k + 1], b * self.u_ff[k] + a * self.u_ff[k + 1])

    def resample(self, dt_s: float) -> Reference:
        """The reference on the uniform grid ``k * dt_s``, k = 0..ceil(duration / dt_s) (linear).

        The last grid time is clamped to the duration, so the end point is always included.
        """
        n = int(np.ceil(self.duration_s / dt_s - 1e-9)) + 1
        grid = np.minimum(dt_s * np.arange(n), self.t_s[-1])
        t_rel = self.t_s - self.t_s[0]

        def interp(a: np.ndarray) -> np.ndarray:
            return np.stack([np.interp(grid, t_rel, a[:, j]) for j in range(a.shape[1])], axis=1)

        return Reference(t_s=grid, q=interp(self.q), qd=interp(self.qd), qdd=interp(self.qdd),
                         u_ff=interp(self.u_ff), start_stamp_s=self.start_stamp_s,
                         payload_kg=self.payload_kg, source=self.source)


# ------------------------------------------------------------------------------------ validation
@dataclass(frozen=True)
class ValidationOptions:
    """Tolerances of :func:`validate_reference`.

    Attributes:
        position_tolerance_rad: allowed excursion beyond the joint range (the collocation
            polynomial may overshoot a bound a little between knots).
        speed_tolerance_rad_s: allowed excess over the planning speed cap.
        torque_tolerance_nm: allowed excess of ``effort`` over the continuous torque.
        start_tolerance_rad: largest |q_ref(0) - q_measured| per joint at acceptance.
        max_duration_s: longest time_from_start of the last point (s).
    """

    position_tolerance_rad: float = 0.01
    speed_tolerance_rad_s: float = 0.05
    torque_tolerance_nm: float = 0.5
    start_tolerance_rad: float = 0.05
    max_duration_s: float = MAX_DURATION_S


def _first_violation(values: np.ndarray, bound: np.ndarray, above: bool) -> tuple[int, int] | None:
    bad = values > bound if above else values < bound
    if not bad.any():
        return None
    i, j = np.argwhere(bad)[0]
    return int(i), int(j)


def validate_reference(ref: Reference, robot: Robot | UrdfArm = REFERENCE_ROBOT, q_now_rad: np.ndarray | None = None,
                       options: ValidationOptions = ValidationOptions()) -> None:
    """Check ``ref`` before it is executed; return None or raise the first problem found.

    Checks, in order: all numbers finite; times start at >= 0 and strictly increase, the last at
    most ``max_duration_s``, at most ``MAX_POINTS`` points; positions
    within the joint range, speeds within the caps, feedforward within the torque limits (each
    with its tolerance); and, if ``q_now_rad`` (J,) is given, the first point within
    ``start_tolerance_rad`` of it.

    Raises:
        NonFiniteValue, NonIncreasingTime, PositionLimitViolation, SpeedLimitViolation,
        TorqueLimitViolation, StartMismatch: with a message naming the joint, time and amount.
    """
    names = tuple(robot.joint_names) or JOINT_NAMES
    if ref.n_joints != robot.n_joints:
        raise MalformedTrajectory(f"the reference has {ref.n_joints} joints, the robot {robot.n_joints} "
                                  f"({list(names)})")
    for name in ("t_s", "q", "qd", "qdd", "u_ff"):
        arr = getattr(ref, name)
        if not np.all(np.isfinite(arr)):
            idx = np.argwhere(~np.isfinite(np.atleast_2d(arr.T).T))[0]
            raise NonFiniteValue(f"{name} has a non-finite value at point {int(idx[0])}")
    t = ref.t_s
    if t[0] < 0.0:
        raise NonIncreasingTime(f"time_from_start of the first point is negative ({t[0]:.6g} s)")
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        k = int(np.argmax(dt <= 0.0))
        raise NonIncreasingTime(f"time_from_start not strictly increasing at point {k + 1}: "
                                f"{t[k + 1]:.6f} s after {t[k]:.6f} s")
    if t[-1] > options.max_duration_s or len(t) > MAX_POINTS:
        raise MalformedTrajectory(f"{len(t)} points over {t[-1]:.6g} s: longer than the "
                                  f"{options.max_duration_s:.6g} s / {MAX_POINTS} points accepted")
    tol = options
    checks: list[tuple[type[Exception], np.ndarray, np.ndarray, bool, str, str]] = [
        (PositionLimitViolation, ref.q, robot.q_min - tol.position_tolerance_rad, False, "position", "rad"),
        (PositionLimitViolation, ref.q, robot.q_max + tol.position_tolerance_rad, True, "position", "rad"),
        (SpeedLimitViolation, np.abs(ref.qd), robot.qd_max + tol.speed_tolerance_rad_s, True, "speed",
         "rad/s"),
        (TorqueLimitViolation, np.abs(ref.u_ff), robot.u_max + tol.torque_tolerance_nm, True, "torque", "Nm"),
    ]
    for exc, values, bound, above, what, unit in checks:
        hit = _first_violation(values, bound, above)
        if hit is not None:
            i, j = hit
            side = "above" if above else "below"
            raise exc(f"{names[j]} {what} {values[i, j]:.4g} {unit} at t={t[i]:.3f} s is {side} the limit "
                      f"{bound[j]:.4g} {unit} (limit with tolerance)")
    if q_now_rad is not None:
        gap = np.abs(ref.q[0] - np.asarray(q_now_rad, dtype=float))
        if not np.all(gap <= options.start_tolerance_rad):
            j = int(np.argmax(gap))
            raise StartMismatch(f"the trajectory starts {gap[j]:.4g} rad away from the measured {names[j]} "
                                f"(q_ref(0)={ref.q[0, j]:.4f}, measured {float(q_now_rad[j]):.4f}; tolerance "
                                f"{options.start_tolerance_rad:.4g} rad)")
