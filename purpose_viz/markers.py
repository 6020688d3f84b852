"""What the markers draw, without ROS: the arm, its velocity and force ellipses, the planned path.

Everything is in the plane of the arm (x-y, the URDF's base frame, which the node calls
"world"): q = [0, 0, 0] hangs straight down (-y), gravity acts along -y (seed eq. 1,
``purpose_robot/description.py``). Points are (n, 2) arrays in metres; the node adds z = 0.

The ellipses are the paper's (seed section II-A, eqs. 2 and 3, ``purpose_planner/manipulability.py``),
with the 2x3 position Jacobian J of eq. 1 and its SVD J = U S V':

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

The kinematics are the planner's own numeric ones (``manipulability.fk_np``, ``jacobian_np``),
so the markers show exactly what the planner optimised.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from purpose_planner.manipulability import fk_np, jacobian_np
from purpose_robot.description import N_JOINTS, REFERENCE_ROBOT, Robot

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


def check_q(q: Any) -> np.ndarray:
    """``q`` as a float array (3,) of finite joint angles (rad); raises :class:`InvalidPose`."""
    try:
        a = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidPose(f"joint angles are not numbers: {exc}") from exc
    if a.shape != (N_JOINTS,):
        raise InvalidPose(f"joint angles need shape ({N_JOINTS},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidPose(f"joint angles must be finite, got {a.tolist()}")
    return a


def arm_points(q: Any, robot: Robot = REFERENCE_ROBOT) -> np.ndarray:
    """Base, joint 2, joint 3 and EE positions (4, 2), m (eq. 1 over the first 1, 2, 3 links)."""
    qa = check_q(q)
    lengths = robot.lengths_m
    pts = [np.zeros(2)] + [fk_np(qa[None, : i + 1], lengths[: i + 1])[0] for i in range(N_JOINTS)]
    return np.array(pts)


def position_jacobian(q: Any, robot: Robot = REFERENCE_ROBOT) -> np.ndarray:
    """The 2x3 EE position Jacobian dp/dq of eq. 1 (m/rad)."""
    return jacobian_np(check_q(q)[None, :], robot.lengths_m)[0]


@dataclass(frozen=True)
class Ellipse:
    """One ellipse in the plane.

    Attributes:
        center_m: (2,) centre, the EE.
        directions: (2, 2) unit semi-axis directions, columns (U of the SVD, major first).
        semi_axes: (2,) semi-axis lengths in the ellipse's own unit (m/s per rad/s, or N per Nm;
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
        """Drawn semi-axis lengths (2,), m: scaled and capped."""
        with np.errstate(invalid="ignore"):  # inf * 0 (a zero scale) is drawn as 0
            drawn = np.nan_to_num(self.semi_axes * self.scale, nan=0.0, posinf=np.inf)
        return np.minimum(drawn, self.max_axis_m)

    @property
    def capped(self) -> np.ndarray:
        """(2,) bool: which semi-axes were drawn shorter than scale * length."""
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


def _svd(q: Any, robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EE point, U (2, 2) and singular values S (2,), major first, of the position Jacobian at q."""
    qa = check_q(q)
    J = jacobian_np(qa[None, :], robot.lengths_m)[0]
    U, S, _ = np.linalg.svd(J)
    return fk_np(qa[None, :], robot.lengths_m)[0], U, S


def velocity_ellipse(q: Any, robot: Robot = REFERENCE_ROBOT,
                     scale: float = DEFAULT_VELOCITY_SCALE_M_PER_MPS,
                     max_axis_m: float = DEFAULT_MAX_AXIS_M) -> Ellipse:
    """The velocity ellipse at the EE (eq. 2): semi-axes U S, m/s per rad/s."""
    p, U, S = _svd(q, robot)
    return Ellipse(p, U, S, float(scale), float(max_axis_m))


def force_ellipse(q: Any, robot: Robot = REFERENCE_ROBOT,
                  scale: float = DEFAULT_FORCE_SCALE_M_PER_N,
                  max_axis_m: float = DEFAULT_MAX_AXIS_M) -> Ellipse:
    """The force ellipse at the EE (eq. 3): semi-axes U / S, N per Nm (inf at an exact singularity)."""
    p, U, S = _svd(q, robot)
    with np.errstate(divide="ignore"):
        axes = 1.0 / S
    return Ellipse(p, U, axes, float(scale), float(max_axis_m))


def ellipses(q: Any, robot: Robot = REFERENCE_ROBOT, velocity_scale: float = DEFAULT_VELOCITY_SCALE_M_PER_MPS,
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
        ee_path_m: (m, 2) EE positions along the plan (decimated to at most ``path_points``).
        arms_m: (k, 4, 2) arm points (base, joints, EE) at the chosen samples.
        arm_times_s: (k,) the samples' times.
    """

    ee_path_m: np.ndarray
    arms_m: np.ndarray
    arm_times_s: np.ndarray


def check_plan(t: Any, q: Any) -> tuple[np.ndarray, np.ndarray]:
    """Knot times (n,) s and joint angles (n, 3) rad: finite, n >= 2, times strictly increasing."""
    try:
        ta = np.asarray(t, dtype=float)
        qa = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidPose(f"plan arrays are not numbers: {exc}") from exc
    if ta.ndim != 1 or ta.shape[0] < 2 or ta.shape[0] > MAX_PLAN_SAMPLES:
        raise InvalidPose(f"plan times need shape (n,) with 2 <= n <= {MAX_PLAN_SAMPLES}, got {ta.shape}")
    if qa.shape != (ta.shape[0], N_JOINTS):
        raise InvalidPose(f"plan joint angles need shape ({ta.shape[0]}, {N_JOINTS}), got {qa.shape}")
    if not (np.all(np.isfinite(ta)) and np.all(np.isfinite(qa))):
        raise InvalidPose("plan arrays must be finite")
    if not np.all(np.diff(ta) > 0.0):
        raise InvalidPose("plan times must strictly increase")
    return ta, qa


def plan_drawing(t: Any, q: Any, robot: Robot = REFERENCE_ROBOT, arm_poses: int | None = None,
                 path_points: int = 400) -> PlanDrawing:
    """The EE path of a plan and its arm at the samples.

    Args:
        t, q: sample times (n,) s and joint angles (n, 3) rad: a plan's knots (``plan.schema.json``
            ``t``, ``q``) or its 1 ms dense samples (``/planner/trajectory``).
        arm_poses: None: the arm at every sample (knots); k: at k samples evenly spread in time
            (first and last included; the nearest sample at or before each time).
        path_points: the EE path keeps at most this many samples (evenly strided, last kept).
    """
    ta, qa = check_plan(t, q)
    n = ta.shape[0]
    stride = max(1, math.ceil(n / max(2, path_points)))
    keep = np.unique(np.r_[np.arange(0, n, stride), n - 1])
    path = fk_np(qa[keep], robot.lengths_m)
    if arm_poses is None:
        idx = np.arange(n)
    elif arm_poses <= 0:
        idx = np.zeros(0, dtype=int)
    else:
        times = np.linspace(ta[0], ta[-1], arm_poses)
        idx = np.unique(np.clip(np.searchsorted(ta, times, side="right") - 1, 0, n - 1))
    arms = np.array([arm_points(qa[i], robot) for i in idx]).reshape(len(idx), N_JOINTS + 1, 2)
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


def _vec3(v: Any, what: str) -> np.ndarray:
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise InvalidPose(f"status {what} is not a list of numbers: {str(v)[:80]}")
    return check_q(v)


def measured_q(d: dict[str, Any]) -> np.ndarray | None:
    """``measured.q_rad`` (3,) of a parsed status; None when the tracker has no measurement."""
    if "measured" not in d:
        raise InvalidPose("status has no 'measured' field")
    m = d["measured"]
    if m is None:
        return None
    if not isinstance(m, dict) or "q_rad" not in m:
        raise InvalidPose("status 'measured' has no 'q_rad'")
    return _vec3(m["q_rad"], "measured.q_rad")


def reference_from_status(d: dict[str, Any]) -> np.ndarray | None:
    """The reference the tracker follows, rows ``q_rad``, ``qd_rad_s``, ``tau_ff_nm`` (3, 3), of a
    parsed status; None when it has none (idle, fault)."""
    ref = d.get("reference")
    if ref is None:
        return None
    if not isinstance(ref, dict):
        raise InvalidPose("status 'reference' is not an object")
    return np.array([_vec3(ref.get(k), f"reference.{k}") for k in ("q_rad", "qd_rad_s", "tau_ff_nm")])


def status_stamp_ns(d: dict[str, Any]) -> int:
    """The status' ``stamp_s`` (the joint state it answers) in ns; 0 without a finite positive one."""
    s = d.get("stamp_s")
    if isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s) and s > 0:
        return round(float(s) * 1e9)
    return 0


def measured_q_from_status(text: str) -> np.ndarray | None:
    """The measured joint angles (3,) of a ``/tracker/status`` JSON text (``measured.q_rad``).

    Returns None when the tracker has no measurement (``measured`` is null). Raises
    :class:`InvalidPose` for anything else it cannot use: not JSON (NaN and Infinity included),
    no ``measured`` object, or ``q_rad`` not 3 finite numbers. Only these fields are read (the
    tracker validates its status against ``tracker_status.schema.json`` when it sends it).
    """
    return measured_q(status_json(text))
