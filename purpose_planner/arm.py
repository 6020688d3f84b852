"""The robot as the planner sees it: a planar ``Robot`` or a spatial arm from its URDF (issue 15).

A planar arm in the reference convention (the reference arm, the 4-link arm: ``Robot``) keeps
the hand-written model (``purpose_robot.model.arm_model``: the same NLP as before for the
reference arm, bit for bit) with 2-D task space (x, y). Any other serial arm (the Panda) is a
:class:`SpatialArm`: the generic recursive Newton-Euler of ``purpose_robot.rnea`` in the
collocation rows, FK, the 3 x n position Jacobian and the forward dynamics from the URDF
dynamics (``RobotModel.dynamics()``), 3-D task space (x, y, z) in the base frame.

``planner_robot(x)`` turns what a caller has (a ``Robot``, a ``RobotModel``, the tracker's
``UrdfArm``) into one of the two; ``planner_model(robot)`` is its CasADi model, with the
function names of ``purpose_robot.model.ArmModel`` (``fk``, ``jac``, ``rnea``, ``gravity``,
``forward_dynamics``, ``ee_velocity``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from purpose_robot.description import JointLimits, LimitArrays, Robot
from purpose_robot.model import arm_model
from purpose_robot.robot_files import RobotModel, _chain, _parse, _rpy, _vec

# Franka's "ready" pose (franka_ros, panda_moveit_config): the spatial arm's default start when
# its ranges hold it, else the middle of the ranges.
PANDA_READY_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)


class SpatialArm(LimitArrays):
    """A serial arm from its URDF and actuator file, as the planner sees it (the fields of a
    planar ``Robot`` it reads: ``joint_names``, ``actuators``, ``limits``, ``gravity_mps2``,
    ``n_joints``, ``reach_m``). Equal and hashed by its ``RobotModel`` (lru caches hit by value).
    """

    spatial = True
    dims = 3

    def __init__(self, model: RobotModel):
        self.model = model
        self.joint_names = tuple(model.joint_names)
        self.actuators = tuple(model.actuators)
        self.limits = JointLimits(q_min_rad=tuple(model.q_min_rad), q_max_rad=tuple(model.q_max_rad),
                                  qd_max_rad_s=tuple(model.qd_max_rad_s), u_max_nm=tuple(model.u_max_nm))
        self.gravity_mps2 = float(model.gravity_mps2)
        self.gravity_vector_mps2 = np.array(model.gravity_base_mps2, dtype=float)
        self.payload_kg = 0.0

    def __repr__(self) -> str:
        return f"SpatialArm({self.model.name!r}, {self.n_joints} joints)"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SpatialArm) and (other is self or other.model == self.model)

    def __hash__(self) -> int:
        return hash(self.model)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("casadi_model", None)
        state.pop("chain_points_function", None)
        return state

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @cached_property
    def lever_arms_m(self) -> np.ndarray:
        """(n,) upper bound of each joint's distance to the payload frame over all poses: the sum
        of the joint-origin offsets after it on the chain (triangle inequality), so |J_i(q)| <= it."""
        u = _parse(self.model.rooted_at_base(), self.model.urdf_path)
        chain = _chain(u, self.model.payload_frame)
        offsets = [float(np.linalg.norm(_vec(j.find("origin"), "xyz", "0 0 0", self.model.urdf_path))) for j in chain]
        names = [str(j.get("name")) for j in chain]
        idx = [names.index(n) for n in self.joint_names]
        return np.array([sum(offsets[i + 1:]) for i in idx])

    @property
    def reach_m(self) -> float:
        """Upper bound of the payload frame's distance from joint 1's origin (:attr:`reach_centre_m`):
        a target farther is out of reach; one closer may still be (the solver says)."""
        return float(self.lever_arms_m[0])

    @cached_property
    def reach_centre_m(self) -> np.ndarray:
        """Joint 1's origin in the base frame (3,), which no joint moves."""
        u = _parse(self.model.rooted_at_base(), self.model.urdf_path)
        R, p = np.eye(3), np.zeros(3)
        for j in _chain(u, self.model.payload_frame):
            o = j.find("origin")
            p = p + R @ _vec(o, "xyz", "0 0 0", self.model.urdf_path)
            if j.get("type") != "fixed":
                break
            R = R @ _rpy(*_vec(o, "rpy", "0 0 0", self.model.urdf_path))
        return p

    @cached_property
    def casadi_model(self) -> SpatialModel:
        """FK, J and the dynamics from the URDF (no adam: its forward dynamics takes 15-20 s to
        build for the Panda; the generic RNEA gives M and the bias in a fraction of that)."""
        model = self.model
        rnea = model.rnea()
        n = self.n_joints
        q, qd, qdd, u = (ca.SX.sym(s, n) for s in ("q", "qd", "qdd", "u"))
        m = ca.SX.sym("payload_kg")
        p = _fk_sx(model, q)
        J = ca.jacobian(p, q)
        zero = ca.SX.zeros(n)
        g = rnea(q, zero, zero, m)
        bias = rnea(q, qd, zero, m)
        M = ca.horzcat(*[rnea(q, zero, ca.DM.eye(n)[:, i], m) - g for i in range(n)])
        fns = {
            "fk": ca.Function("fk", [q], [p], ["q"], ["p"]),
            "jac": ca.Function("ee_jacobian", [q], [J], ["q"], ["J"]),
            "rnea": rnea,
            "gravity": ca.Function("gravity", [q, m], [g], ["q", "payload_kg"], ["g"]),
            "mass": ca.Function("mass", [q, m], [M], ["q", "payload_kg"], ["M"]),
            "bias": ca.Function("bias", [q, qd, m], [bias], ["q", "qd", "payload_kg"], ["h"]),
            "forward_dynamics": ca.Function("forward_dynamics", [q, qd, u, m], [ca.solve(M, u - bias)],
                                            ["q", "qd", "u", "payload_kg"], ["qdd"]),
            "ee_velocity": ca.Function("ee_velocity", [q, qd], [J @ qd], ["q", "qd"], ["pd"]),
        }
        return SpatialModel(**fns)

    @cached_property
    def chain_points_function(self) -> ca.Function:
        """``q -> (3, n + 1)``: :func:`chain_points` as one CasADi function."""
        q = ca.SX.sym("q", self.n_joints)
        return ca.Function("chain_points", [q], [ca.horzcat(*_chain_points_sx(self.model, q))], ["q"], ["points"])

    def default_start_q(self) -> np.ndarray:
        q = np.array(PANDA_READY_Q[: self.n_joints]) if self.n_joints == len(PANDA_READY_Q) else None
        if q is None or np.any(q < self.q_min) or np.any(q > self.q_max):
            q = 0.5 * (self.q_min + self.q_max)
        return q


@dataclass(frozen=True)
class SpatialModel:
    """The CasADi functions of a spatial arm (ArmModel's names; positions (3,), J (3, n))."""

    fk: ca.Function
    jac: ca.Function
    rnea: ca.Function
    gravity: ca.Function
    forward_dynamics: ca.Function
    ee_velocity: ca.Function
    mass: ca.Function
    bias: ca.Function


Arm = Robot | SpatialArm


def _fk_sx(model: RobotModel, q: Any) -> Any:
    """Position (3,) of the payload frame's origin in the base frame: the chain's joint origins
    and rotations about their axes (Rodrigues), as ``purpose_robot.rnea`` walks it."""
    return _chain_points_sx(model, q)[-1]


def _chain_points_sx(model: RobotModel, q: Any) -> list[Any]:
    """Positions (3,) in the base frame of every moving joint's origin (base to tip) and, last,
    of the payload frame (what :func:`_fk_sx` returns): the arm's stick figure."""
    where = model.urdf_path
    u = _parse(model.rooted_at_base(), where)
    R: Any = ca.DM.eye(3)
    p: Any = ca.DM.zeros(3)
    points = []
    i = 0
    for j in _chain(u, model.payload_frame):
        o = j.find("origin")
        R0, p0 = _rpy(*_vec(o, "rpy", "0 0 0", where)), _vec(o, "xyz", "0 0 0", where)
        p = p + R @ ca.DM(p0)
        R = R @ ca.DM(R0)
        if j.get("type") != "fixed":
            points.append(p)
            z = _vec(j.find("axis"), "xyz", "1 0 0", where)
            z = z / np.linalg.norm(z)
            K = ca.DM([[0, -z[2], z[1]], [z[2], 0, -z[0]], [-z[1], z[0], 0]])
            R = R @ (ca.DM.eye(3) + ca.sin(q[i]) * K + (1 - ca.cos(q[i])) * (K @ K))
            i += 1
    return [*points, p]


def chain_points(robot: SpatialArm, q: np.ndarray) -> np.ndarray:
    """(n + 1, 3): the base-frame positions of a spatial arm's joint origins and its payload
    frame at ``q`` (n,) (the stick figure the plots draw; the last row is the FK)."""
    return np.asarray(robot.chain_points_function(np.asarray(q, dtype=float))).T


def planner_robot(robot: Any) -> Arm:
    """A ``Robot`` or :class:`SpatialArm` from a ``Robot``, ``SpatialArm``, ``RobotModel`` or an
    object holding one as ``.model`` (the tracker's ``UrdfArm``): planar arms in the reference
    convention become their planar ``Robot`` (hand model), others a ``SpatialArm``."""
    if isinstance(robot, Robot | SpatialArm):
        return robot
    model = robot if isinstance(robot, RobotModel) else getattr(robot, "model", None)
    if not isinstance(model, RobotModel):
        raise TypeError(f"not a robot: {robot!r}")
    return model.planar if model.planar is not None else SpatialArm(model)


def is_spatial(robot: Any) -> bool:
    return isinstance(robot, SpatialArm)


def task_dims(robot: Any) -> int:
    """2 for a planar arm (x, y), 3 for a spatial one (x, y, z)."""
    return 3 if is_spatial(robot) else 2


def planner_model(robot: Arm) -> Any:
    """The CasADi model of ``robot``: the hand model of a planar ``Robot`` (cached), the URDF's of
    a ``SpatialArm`` (generic RNEA for the collocation rows)."""
    if isinstance(robot, SpatialArm):
        return robot.casadi_model
    return arm_model(robot)


def lever_arms(robot: Arm) -> np.ndarray:
    """(n,) largest distance of joint i to the EE over all poses (planar: the extended arm)."""
    if isinstance(robot, SpatialArm):
        return robot.lever_arms_m
    return np.cumsum(robot.lengths_m[::-1])[::-1]


def gravity_vector(robot: Arm) -> np.ndarray:
    """Gravity in the task space of the planner (m/s^2): planar (0, -g), spatial the base frame's."""
    if isinstance(robot, SpatialArm):
        return robot.gravity_vector_mps2.copy()
    return np.array([0.0, -robot.gravity_mps2])


def default_start_q(robot: Arm) -> np.ndarray:
    """The start of the default tasks: hanging (all zeros) for a planar arm; a spatial arm's
    ready pose (:data:`PANDA_READY_Q` for 7 joints when inside the range)."""
    if isinstance(robot, SpatialArm):
        return robot.default_start_q()
    return np.zeros(robot.n_joints)


# Default task targets of a spatial arm (the reference tasks' purposes in 3-D; docs/robot_model.md):
# strong and blend lift the payload from the start (the ready pose) to a point in front of and
# above joint 1, SPATIAL_LIFT_M x its reach bound (x, z); the fast task throws forward and up at
# 45 deg in the x-z plane.
SPATIAL_LIFT_M = (0.3, 0.0, 0.7)
SPATIAL_RELEASE_DIRECTION = (1.0 / math.sqrt(2.0), 0.0, 1.0 / math.sqrt(2.0))
# Default payloads of a spatial arm (kg): the Panda's rated 3 kg lifted, 1 kg thrown.
SPATIAL_TASK_PAYLOAD_KG = {"strong": 3.0, "fast": 1.0, "blend": 3.0}


def reach_centre(robot: Arm) -> np.ndarray:
    """Centre of the reach ball (joint 1's origin): the base origin of a planar arm."""
    return robot.reach_centre_m.copy() if isinstance(robot, SpatialArm) else np.zeros(2)


def default_target(robot: Arm) -> np.ndarray:
    """The strong / blend tasks' default target: upright at full reach for a planar arm (the
    reference arm's (0, 0.86) scaled by the reach: the 4-link arm's (0, 0.90)); a spatial arm:
    :data:`SPATIAL_LIFT_M` times the reach bound from joint 1 (forward and up)."""
    if isinstance(robot, SpatialArm):
        return robot.reach_centre_m + robot.reach_m * np.array(SPATIAL_LIFT_M)
    return np.array([0.0, robot.reach_m])


def default_payload_kg(robot: Arm, task: str) -> float | None:
    """A task's default payload for this robot (None: the reference defaults, 6 / 2 / 6 kg)."""
    return SPATIAL_TASK_PAYLOAD_KG[task] if isinstance(robot, SpatialArm) else None


def default_grid(robot: Arm, task: str | None = None) -> int:
    """Collocation intervals of the default plans of ``task`` for this robot: the paper's 20 for a
    3-joint planar arm and a spatial arm; 30 for other planar arms (measured on the 4-link arm:
    its strong and blend plans take 3-3.5 s, and on 20 intervals of 0.17 s they miss the true
    dynamics by 0.2-1.6 rad/s ("inaccurate"); on 30 they are within 1e-3 rad, 0.06 rad/s); 12 for
    a spatial arm's fast task (the Panda, 2026-12-24: on 20 its cold solve took 1485 iterations
    at degree 3 and had not ended after 25 min at degree 5; on 12, degree 5, 128 iterations, 21 s
    uncompiled, release 3.71 m/s exactly along the requested direction)."""
    if isinstance(robot, SpatialArm):
        return 12 if task == "fast" else 20
    if robot.n_joints == 3:
        return 20
    return 30


# Collocation degree of a spatial arm's strong and blend plans (issue 15 item 6; measured on the
# Panda, grid 20, uncompiled, one run, 2026-12-24 06:00-06:25 UTC, load 1-3): strong at degree 3
# takes 79 fatrop iterations of 16 ms (degree 5: 83 of 32 ms; fatrop's Riccati recursion runs on
# stages of 22 states and 7 + 14 d controls), cold 1.29 s against 2.65 s, warm 0.27 s against
# 0.59 s, the same plan (cost 3379.09 against 3378.90, +0.006 %; duration 0.7563 s against
# 0.7565 s), interval error 2.5e-7 rad (degree 5: 1.6e-11; the planner's tolerance is 1e-3).
# Fast keeps 5: at degree 3 its cold solve took 1485 iterations on grid 20.
SPATIAL_DEGREE = {"strong": 3, "blend": 3}


def default_degree(robot: Arm, task: str | None) -> int | None:
    """Collocation degree of this robot's default plans of ``task`` (None: the planner's
    ``PlannerOptions.degree``, 5): :data:`SPATIAL_DEGREE` for a spatial arm."""
    if isinstance(robot, SpatialArm) and task is not None:
        return SPATIAL_DEGREE.get(task)
    return None


def release_frame(r: np.ndarray) -> np.ndarray:
    """(9,) the unit release direction r and two unit normals of it (r, n1, n2 orthonormal)."""
    r = np.asarray(r, dtype=float) / np.linalg.norm(r)
    helper = np.array([0.0, 1.0, 0.0]) if abs(r[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n1 = np.cross(r, helper)
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(r, n1)
    return np.concatenate([r, n1, n2])


def ik_numeric(robot: Arm, target: np.ndarray, seeds: list[np.ndarray], iters: int = 200) -> np.ndarray | None:
    """A pose inside the joint range reaching ``target`` (damped least squares with clipping into
    the range, from each seed in turn); None if none gets within 1 mm."""
    model = planner_model(robot)
    best, best_err = None, math.inf
    for seed in seeds:
        q = np.clip(np.asarray(seed, dtype=float), robot.q_min, robot.q_max)
        for _ in range(iters):
            e = np.asarray(target, dtype=float) - np.asarray(model.fk(q)).ravel()
            if np.linalg.norm(e) < 1e-6:
                break
            J = np.asarray(model.jac(q))
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(len(e)), e)
            q = np.clip(q + np.clip(dq, -0.3, 0.3), robot.q_min, robot.q_max)
        err = float(np.linalg.norm(np.asarray(target) - np.asarray(model.fk(q)).ravel()))
        if err < best_err:
            best, best_err = q, err
        if err < 1e-3:
            return q
    return best if best_err < 1e-3 else None
