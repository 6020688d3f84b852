"""What the markers draw, without ROS: the arm, its velocity and force ellipses, the planned path.

The robot is the planner's (:func:`viz_robot`, ``purpose_planner.arm.planner_robot``): a planar
``Robot`` (the reference arm, the 4-link arm: any number of links) or a ``SpatialArm`` from its
URDF (the Panda). Every point is in the robot's base frame, which the node calls "world".

- **Planar arms**: everything is in the plane of the arm (x-y): q = 0 hangs straight down (-y),
  gravity acts along -y (seed eq. 1, ``purpose_robot/description.py``). Points are (m, 2)
  arrays in metres; the node adds z = 0.
- **Spatial arms**: points are (m, 3) in metres; the arm is the stick figure of the URDF's
  chain (``purpose_planner.arm.chain_points``: every moving joint's origin, then the payload
  frame, after the base frame's origin); J is the 3 x n position Jacobian of that chain's last
  point, and the ellipses are ellipsoids (:meth:`Ellipse.polylines`: the three principal
  sections).

The ellipses are the paper's (seed section II-A, eqs. 2 and 3, ``purpose_planner/manipulability.py``),
with the 2 x n position Jacobian J of eq. 1 (3 x n for a spatial arm) and its SVD J = U S V':

- velocity ellipse {x : x' (J J')^-1 x = 1}: the EE velocities of all joint speeds with
  |qd| = 1 rad/s; semi-axes U[:, i] * S[i] (m/s per rad/s). Its radius along a unit v is alpha.
- force ellipse {x : x' (J J') x = 1}: the EE forces the joints hold with |tau| = 1 Nm
  (tau = J' F); semi-axes U[:, i] / S[i] (N per Nm). Its radius along v is beta. Same axes,
  reciprocal lengths: the duality of the paper (the force ellipse is the reciprocal of the
  velocity ellipse; at a singularity one stretches to infinity where the other collapses).

Both are unweighted by the torque and speed limits, exactly as the planner's alpha and beta.
Drawn lengths are the semi-axes times a stated scale (``velocity_scale_m_per_mps``,
``force_scale_m_per_n``), each drawn semi-axis capped at ``max_axis_m`` (the force ellipse is
unbounded at a singularity); :class:`Ellipse` says which axes were capped.

The kinematics are the planner's own numeric ones (planar: ``manipulability.fk_np``,
``jacobian_np``; spatial: ``purpose_planner.arm.chain_points_function``, the FK the planner's
SpatialArm model is built from, and its CasADi Jacobian), so the markers show exactly what the
planner optimised. Joint counts come from the robot (``robot.n_joints``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from purpose_planner.arm import SpatialArm, planner_robot
from purpose_planner.manipulability import fk_np, jacobian_np
from purpose_robot.description import REFERENCE_ROBOT, Robot

VizRobot = Robot | SpatialArm  # what the markers draw: a planar arm or a spatial one

# Drawn metres per unit of each ellipse, chosen so both read at the scale of the 0.86 m arm
# (away from singularities the velocity semi-axes are 0.1-1.2 m/s per rad/s, drawn 2-30 cm; the
# force ones 0.8-15 N per Nm, drawn 4-75 cm).
DEFAULT_VELOCITY_SCALE_M_PER_MPS = 0.25  # m drawn per m/s of EE speed (at |qd| = 1 rad/s)
DEFAULT_FORCE_SCALE_M_PER_N = 0.05  # m drawn per N of EE force (at |tau| = 1 Nm)
DEFAULT_MAX_AXIS_M = 1.0  # longest drawn semi-axis (the force ellipse is unbounded at a singularity)
DEFAULT_ELLIPSE_POINTS = 64  # polyline vertices (the closed polyline repeats the first one)
MAX_PLAN_SAMPLES = 200_000  # longest plan accepted (samples): a 200 s plan at 1 ms


class InvalidPose(ValueError):
    """Joint angles or plan arrays the markers cannot be drawn from (wrong size, not finite)."""


def viz_robot(robot: Any = None) -> VizRobot:
    """The robot the markers draw: None is the reference arm; a ``Robot`` or ``SpatialArm`` as it
    is; a ``purpose_robot.robot_files.RobotModel`` (or an object holding one as ``.model``) as the
    planner sees it (``purpose_planner.arm.planner_robot``: planar arms their ``Robot``)."""
    return REFERENCE_ROBOT if robot is None else planner_robot(robot)


def dims(robot: VizRobot = REFERENCE_ROBOT) -> int:
    """2 (x, y) for a planar arm, 3 (x, y, z) for a spatial one."""
    return 3 if isinstance(robot, SpatialArm) else 2


def check_q(q: Any, robot: VizRobot = REFERENCE_ROBOT) -> np.ndarray:
    """``q`` as a float array (n,) of finite joint angles (rad), n the robot's joint count;
    raises :class:`InvalidPose`."""
    n = robot.n_joints
    try:
        a = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidPose(f"joint angles are not numbers: {exc}") from exc
    if a.shape != (n,):
        raise InvalidPose(f"joint angles need shape ({n},) (the robot has {n} joints), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidPose(f"joint angles must be finite, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class _SpatialKinematics:
    """CasADi functions of a spatial arm: chain points q -> (3, n + 1), EE fk q -> (3,), J q -> (3, n)."""

    points: ca.Function
    fk: ca.Function
    jac: ca.Function


@lru_cache(maxsize=8)
def _spatial(robot: SpatialArm) -> _SpatialKinematics:
    """The arm's own chain points (``SpatialArm.chain_points_function``), its last point and its
    Jacobian (built once per robot, ~10 ms for the Panda)."""
    q = ca.SX.sym("q", robot.n_joints)
    pts = robot.chain_points_function(q)
    ee = pts[:, -1]
    return _SpatialKinematics(robot.chain_points_function, ca.Function("viz_fk", [q], [ee]),
                              ca.Function("viz_jacobian", [q], [ca.jacobian(ee, q)]))


def arm_points(q: Any, robot: VizRobot = REFERENCE_ROBOT) -> np.ndarray:
    """The arm's stick figure, m. Planar: base, joints 2..n and EE (n + 1, 2) (eq. 1 over the
    first 1, ..., n links). Spatial: the base frame's origin, every moving joint's origin and the
    payload frame (n + 2, 3) (``purpose_planner.arm.chain_points``)."""
    qa = check_q(q, robot)
    if isinstance(robot, SpatialArm):
        return np.vstack([np.zeros(3), np.asarray(_spatial(robot).points(qa)).T])
    lengths = robot.lengths_m
    pts = [np.zeros(2)] + [fk_np(qa[None, : i + 1], lengths[: i + 1])[0] for i in range(robot.n_joints)]
    return np.array(pts)


def _ee_and_jacobian(qa: np.ndarray, robot: VizRobot) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(robot, SpatialArm):
        k = _spatial(robot)
        return np.asarray(k.fk(qa)).ravel(), np.asarray(k.jac(qa))
    return fk_np(qa[None, :], robot.lengths_m)[0], jacobian_np(qa[None, :], robot.lengths_m)[0]


def position_jacobian(q: Any, robot: VizRobot = REFERENCE_ROBOT) -> np.ndarray:
    """The EE position Jacobian dp/dq (m/rad): 2 x n of eq. 1 (planar), 3 x n (spatial)."""
    return _ee_and_jacobian(check_q(q, robot), robot)[1]


def ee_path(q: np.ndarray, robot: VizRobot = REFERENCE_ROBOT) -> np.ndarray:
    """EE positions (m, dims) of joint-angle rows q (m, n), already checked."""
    if isinstance(robot, SpatialArm):
        if len(q) == 0:
            return np.zeros((0, 3))
        return np.asarray(_spatial(robot).fk.map(len(q))(q.T)).T
    return fk_np(q, robot.lengths_m)


@dataclass(frozen=True)
class Ellipse:
    """One ellipse in the plane (k = 2), or an ellipsoid in space (k = 3).

    Attributes:
        center_m: (k,) centre, the EE.
        directions: (k, k) unit semi-axis directions, columns (U of the SVD, major first).
        semi_axes: (k,) semi-axis lengths in the ellipse's own unit (m/s per rad/s, or N per Nm;
            inf along a lost direction of the force ellipse at an exact singularity).
        scale: drawn metres per unit.
        max_axis_m: cap on each drawn semi-axis.
    """

    center_m: np.ndarray
    directions: np.ndarray
    semi_axes: np.ndarray
    scale: float
    max_axis_m: float

    @property
    def drawn_axes_m(self) -> np.ndarray:
        """Drawn semi-axis lengths (k,), m: scaled and capped."""
        with np.errstate(invalid="ignore"):  # inf * 0 (a zero scale) is drawn as 0
            drawn = np.nan_to_num(self.semi_axes * self.scale, nan=0.0, posinf=np.inf)
        return np.minimum(drawn, self.max_axis_m)

    @property
    def capped(self) -> np.ndarray:
        """(k,) bool: which semi-axes were drawn shorter than scale * length."""
        with np.errstate(invalid="ignore"):
            return np.nan_to_num(self.semi_axes * self.scale, nan=0.0, posinf=np.inf) > self.max_axis_m

    def radius_along(self, v: Sequence[float] | np.ndarray) -> float:
        """Radius along the unit direction ``v`` in the ellipse's own unit (alpha or beta of eqs. 2-3)."""
        w = self.directions.T @ np.asarray(v, dtype=float)
        with np.errstate(divide="ignore"):
            inv2 = float(np.sum((w / self.semi_axes) ** 2))
        return math.inf if inv2 == 0.0 else 1.0 / math.sqrt(inv2)

    def polyline(self, n: int = DEFAULT_ELLIPSE_POINTS) -> np.ndarray:
        """(n + 1, 2) points around the drawn ellipse, m; the last repeats the first (closed)."""
        if n < 3:
            raise ValueError(f"an ellipse needs at least 3 points, got {n}")
        th = np.linspace(0.0, 2.0 * math.pi, n + 1)
        th[-1] = 0.0  # exactly closed
        circle = np.stack([np.cos(th), np.sin(th)])  # (2, n + 1)
        return self.center_m + (self.directions @ (self.drawn_axes_m[:, None] * circle)).T

    def section(self, i: int, j: int, n: int = DEFAULT_ELLIPSE_POINTS) -> np.ndarray:
        """(n + 1, k) points around the drawn principal section through semi-axes i and j, m
        (closed: the last repeats the first); for k = 2, (0, 1) is :meth:`polyline`."""
        if n < 3:
            raise ValueError(f"an ellipse needs at least 3 points, got {n}")
        th = np.linspace(0.0, 2.0 * math.pi, n + 1)
        th[-1] = 0.0
        circle = np.stack([np.cos(th), np.sin(th)])
        d = self.drawn_axes_m[[i, j]]
        return self.center_m + (self.directions[:, [i, j]] @ (d[:, None] * circle)).T

    def polylines(self, n: int = DEFAULT_ELLIPSE_POINTS) -> list[np.ndarray]:
        """What is drawn: the ellipse's :meth:`polyline` (k = 2, one), or the ellipsoid's three
        principal sections (k = 3: the rings through semi-axes (0, 1), (0, 2), (1, 2))."""
        if len(self.semi_axes) == 2:
            return [self.polyline(n)]
        return [self.section(i, j, n) for i, j in ((0, 1), (0, 2), (1, 2))]


def _svd(q: Any, robot: VizRobot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EE point, U (k, k) and singular values S (k,), major first, of the position Jacobian at q."""
    p, J = _ee_and_jacobian(check_q(q, robot), robot)
    U, S, _ = np.linalg.svd(J)
    return p, U, S


def velocity_ellipse(q: Any, robot: VizRobot = REFERENCE_ROBOT,
                     scale: float = DEFAULT_VELOCITY_SCALE_M_PER_MPS,
                     max_axis_m: float = DEFAULT_MAX_AXIS_M) -> Ellipse:
    """The velocity ellipse at the EE (eq. 2): semi-axes U S, m/s per rad/s."""
    p, U, S = _svd(q, robot)
    return Ellipse(p, U, S, float(scale), float(max_axis_m))


def force_ellipse(q: Any, robot: VizRobot = REFERENCE_ROBOT,
                  scale: float = DEFAULT_FORCE_SCALE_M_PER_N,
                  max_axis_m: float = DEFAULT_MAX_AXIS_M) -> Ellipse:
    """The force ellipse at the EE (eq. 3): semi-axes U / S, N per Nm (inf at an exact singularity)."""
    p, U, S = _svd(q, robot)
    with np.errstate(divide="ignore"):
        axes = 1.0 / S
    return Ellipse(p, U, axes, float(scale), float(max_axis_m))


def ellipses(q: Any, robot: VizRobot = REFERENCE_ROBOT, velocity_scale: float = DEFAULT_VELOCITY_SCALE_M_PER_MPS,
             force_scale: float = DEFAULT_FORCE_SCALE_M_PER_N,
             max_axis_m: float = DEFAULT_MAX_AXIS_M) -> tuple[Ellipse, Ellipse]:
    """Both ellipses at q from one SVD: (velocity, force), as :func:`velocity_ellipse` and :func:`force_ellipse`."""
    p, U, S = _svd(q, robot)
    with np.errstate(divide="ignore"):
        inv = 1.0 / S
    return (Ellipse(p, U, S, float(velocity_scale), float(max_axis_m)),
            Ellipse(p, U, inv, float(force_scale), float(max_axis_m)))


@dataclass(frozen=True)
class PlanDrawing:
    """A plan drawn: the EE path and the arm at chosen samples.

    Attributes:
        ee_path_m: (m, dims) EE positions along the plan (decimated to at most ``path_points``).
        arms_m: (k, p, dims) arm points (:func:`arm_points`: p = n + 1 planar, n + 2 spatial) at
            the chosen samples.
        arm_times_s: (k,) the samples' times.
    """

    ee_path_m: np.ndarray
    arms_m: np.ndarray
    arm_times_s: np.ndarray


def check_plan(t: Any, q: Any, robot: VizRobot = REFERENCE_ROBOT) -> tuple[np.ndarray, np.ndarray]:
    """Knot times (m,) s and joint angles (m, n) rad (n the robot's joints): finite, m >= 2,
    times strictly increasing."""
    try:
        ta = np.asarray(t, dtype=float)
        qa = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidPose(f"plan arrays are not numbers: {exc}") from exc
    if ta.ndim != 1 or ta.shape[0] < 2 or ta.shape[0] > MAX_PLAN_SAMPLES:
        raise InvalidPose(f"plan times need shape (n,) with 2 <= n <= {MAX_PLAN_SAMPLES}, got {ta.shape}")
    n = robot.n_joints
    if qa.shape != (ta.shape[0], n):
        raise InvalidPose(f"plan joint angles need shape ({ta.shape[0]}, {n}) (the robot has {n} joints), "
                          f"got {qa.shape}")
    if not (np.all(np.isfinite(ta)) and np.all(np.isfinite(qa))):
        raise InvalidPose("plan arrays must be finite")
    if not np.all(np.diff(ta) > 0.0):
        raise InvalidPose("plan times must strictly increase")
    return ta, qa


def plan_drawing(t: Any, q: Any, robot: VizRobot = REFERENCE_ROBOT, arm_poses: int | None = None,
                 path_points: int = 400) -> PlanDrawing:
    """The EE path of a plan and its arm at the samples.

    Args:
        t, q: sample times (m,) s and joint angles (m, n) rad: a plan's knots (``plan.schema.json``
            ``t``, ``q``) or its 1 ms dense samples (``/planner/trajectory``).
        arm_poses: None: the arm at every sample (knots); k: at k samples evenly spread in time
            (first and last included; the nearest sample at or before each time).
        path_points: the EE path keeps at most this many samples (evenly strided, last kept).
    """
    ta, qa = check_plan(t, q, robot)
    n = ta.shape[0]
    stride = max(1, math.ceil(n / max(2, path_points)))
    keep = np.unique(np.r_[np.arange(0, n, stride), n - 1])
    path = ee_path(qa[keep], robot)
    if arm_poses is None:
        idx = np.arange(n)
    elif arm_poses <= 0:
        idx = np.zeros(0, dtype=int)
    else:
        times = np.linspace(ta[0], ta[-1], arm_poses)
        idx = np.unique(np.clip(np.searchsorted(ta, times, side="right") - 1, 0, n - 1))
    shape = arm_points(qa[0], robot).shape
    arms = np.array([arm_points(qa[i], robot) for i in idx]).reshape(len(idx), *shape)
    return PlanDrawing(path, arms, ta[idx])


def status_json(text: str) -> dict[str, Any]:
    """A ``/tracker/status`` JSON text as a dict; raises :class:`InvalidPose` if it is not a strict
    JSON object (NaN and Infinity refused) of at most 1 MiB."""
    import json

    def no_constant(token: str) -> float:
        raise InvalidPose(f"status is not strict JSON: {token}")

    if len(text) > 1 << 20:
        raise InvalidPose(f"status of {len(text)} characters is too long")
    try:
        d = json.loads(text, parse_constant=no_constant)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InvalidPose(f"status is not JSON: {exc}") from exc
    if not isinstance(d, dict):
        raise InvalidPose("status is not a JSON object")
    return d


def _joint_vector(v: Any, what: str, robot: VizRobot) -> np.ndarray:
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise InvalidPose(f"status {what} is not a list of numbers: {str(v)[:80]}")
    if len(v) != robot.n_joints:
        raise InvalidPose(f"status {what} has {len(v)} values, the robot has {robot.n_joints} joints")
    return check_q(v, robot)


def measured_q(d: dict[str, Any], robot: VizRobot = REFERENCE_ROBOT) -> np.ndarray | None:
    """``measured.q_rad`` (n,) of a parsed status; None when the tracker has no measurement."""
    if "measured" not in d:
        raise InvalidPose("status has no 'measured' field")
    m = d["measured"]
    if m is None:
        return None
    if not isinstance(m, dict) or "q_rad" not in m:
        raise InvalidPose("status 'measured' has no 'q_rad'")
    return _joint_vector(m["q_rad"], "measured.q_rad", robot)


def reference_from_status(d: dict[str, Any], robot: VizRobot = REFERENCE_ROBOT) -> np.ndarray | None:
    """The reference the tracker follows, rows ``q_rad``, ``qd_rad_s``, ``tau_ff_nm`` (3, n), of a
    parsed status; None when it has none (idle, fault)."""
    ref = d.get("reference")
    if ref is None:
        return None
    if not isinstance(ref, dict):
        raise InvalidPose("status 'reference' is not an object")
    return np.array([_joint_vector(ref.get(k), f"reference.{k}", robot) for k in ("q_rad", "qd_rad_s", "tau_ff_nm")])


def status_stamp_ns(d: dict[str, Any]) -> int:
    """The status' ``stamp_s`` (the joint state it answers) in ns; 0 without a finite positive one."""
    s = d.get("stamp_s")
    if isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s) and s > 0:
        return round(float(s) * 1e9)
    return 0


def measured_q_from_status(text: str, robot: VizRobot = REFERENCE_ROBOT) -> np.ndarray | None:
    """The measured joint angles (n,) of a ``/tracker/status`` JSON text (``measured.q_rad``).

    Returns None when the tracker has no measurement (``measured`` is null). Raises
    :class:`InvalidPose` for anything else it cannot use: not JSON (NaN and Infinity included),
    no ``measured`` object, or ``q_rad`` not n finite numbers (n the robot's joints). Only these
    fields are read (the tracker validates its status against ``tracker_status.schema.json``).
    """
    return measured_q(status_json(text), robot)
