"""A robot is a URDF plus an actuator file (issue 15, item 1).

``load_robot(urdf_path, actuators_path)`` reads the pair into a :class:`RobotModel`:

- the **URDF** gives the kinematics, the inertias and the joint limits (``lower``/``upper``; the
  ``effort`` limit must be at least the actuator's continuous torque, the ``velocity`` limit at
  least its planning speed cap). The actuated joints are the moving joints on the chain from the
  URDF's root link to the payload frame, base to tip (the order of q).
- the **actuator file** (YAML) gives, per joint by the URDF's joint names, the series-elastic
  actuator (every field of :class:`~purpose_robot.description.Actuator`) and the planning speed
  cap, with the unit in every key's name (``spring_stiffness_nm_rad``), plus a ``robot`` block
  naming the base frame, the payload frame and the magnitude of gravity.
- **gravity** follows REP 103: the URDF's root link is the world, z up; gravity acts along its
  -z with the magnitude of the actuator file's ``gravity_mps2`` (default 9.81). The model takes
  it in the base frame (the rotation of the fixed joints from the root to the base applied).
- the **payload** is a point mass at the origin of the payload frame, a massless leaf link on a
  fixed joint (its mass is an input of the dynamics, ``purpose_robot.urdf_dynamics``).

A planar arm in the reference convention (joints about the base frame's +z, links along -y at
q = 0, gravity along base -y; docs/robot_model.md) also yields the planar
:class:`~purpose_robot.description.Robot` the planner, tracker and simulator use today
(``RobotModel.robot``); any serial arm yields its URDF dynamics (``RobotModel.dynamics()``).

Every problem in either file is a :class:`RobotFileError` (a ``ValueError``) whose message names
the file, the joint or key, and what is wrong.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from purpose_robot.description import Actuator, Robot
    from purpose_robot.urdf_dynamics import UrdfDynamics

ROBOTS_DIR = Path(__file__).resolve().parent / "robots"
FORMAT = "purpose-actuators/1"
DEFAULT_GRAVITY_MPS2 = 9.81

# Actuator-file keys per joint: name -> (unit suffix shown in errors, kind). The key names are the
# Actuator fields (their suffix is the unit) plus the planning speed cap.
#   kind "pos": finite > 0; "nonneg": finite >= 0; "count": integer > 0.
JOINT_KEYS: dict[str, str] = {
    "power_w": "pos",
    "gear_ratio": "pos",
    "rotor_inertia_kgm2": "pos",
    "spring_stiffness_nm_rad": "pos",
    "spring_damping_nms_rad": "nonneg",
    "peak_torque_nm": "pos",
    "continuous_torque_nm": "pos",
    "no_load_speed_rad_s": "pos",
    "gear_viscous_nms_rad": "nonneg",
    "gear_coulomb_nm": "nonneg",
    "motor_encoder_counts": "count",
    "link_encoder_counts": "count",
    "torque_kp": "pos",
    "torque_kd_s": "nonneg",
    "torque_derivative_filter_hz": "pos",
    "dob_cutoff_hz": "pos",
    "planning_speed_cap_rad_s": "pos",
}
# Quantity stems with a unit suffix: a key with the stem and another suffix has the wrong unit.
_UNIT_STEMS = {
    "power": "w", "rotor_inertia": "kgm2", "spring_stiffness": "nm_rad", "spring_damping": "nms_rad",
    "peak_torque": "nm", "continuous_torque": "nm", "no_load_speed": "rad_s", "gear_viscous": "nms_rad",
    "gear_coulomb": "nm", "torque_kd": "s", "torque_derivative_filter": "hz", "dob_cutoff": "hz",
    "planning_speed_cap": "rad_s",
}
ROBOT_KEYS = ("base_frame", "payload_frame", "gravity_mps2")
TOP_KEYS = ("format", "robot", "joints")
_MOVING = ("revolute", "continuous")


class RobotFileError(ValueError):
    """The URDF or the actuator file cannot describe the robot (the message says where and why)."""


@dataclass(frozen=True)
class RobotModel:
    """One robot read from its URDF and actuator file.

    Attributes:
        name: the URDF's robot name.
        urdf_path, actuators_path: the files read (str).
        urdf_text: the URDF as read.
        joint_names: the actuated joints, base to tip (the order of q).
        base_frame: frame of positions, Jacobians and gravity; payload_frame: where the payload sits.
        gravity_mps2: magnitude; gravity_base_mps2: the vector in the base frame (REP 103 world -z).
        q_min_rad, q_max_rad: joint range (URDF); velocity_limit_rad_s, effort_limit_nm: URDF limits.
        qd_max_rad_s: planning speed caps (actuator file); actuators: one SEA per joint.
        planar: the planar reference-convention ``Robot`` if the arm is one, else None;
        planar_reason: why it is not ("" if it is).
    """

    name: str
    urdf_path: str
    actuators_path: str
    urdf_text: str
    joint_names: tuple[str, ...]
    base_frame: str
    payload_frame: str
    gravity_mps2: float
    gravity_base_mps2: tuple[float, float, float]
    q_min_rad: tuple[float, ...]
    q_max_rad: tuple[float, ...]
    velocity_limit_rad_s: tuple[float, ...]
    effort_limit_nm: tuple[float, ...]
    qd_max_rad_s: tuple[float, ...]
    actuators: tuple[Actuator, ...]
    planar: Robot | None
    planar_reason: str

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def u_max_nm(self) -> tuple[float, ...]:
        """Continuous torques, the planner's |u| caps."""
        return tuple(a.continuous_torque_nm for a in self.actuators)

    @property
    def robot(self) -> Robot:
        """The planar ``Robot`` (planner, tracker, simulator); a clear error for other arms."""
        if self.planar is None:
            raise RobotFileError(f"{self.urdf_path}: not a planar arm in the reference convention "
                                 f"({self.planar_reason}); only its URDF dynamics are available")
        return self.planar

    def rnea(self) -> Any:
        """``rnea(q, qd, qdd, payload_kg) -> u``: the generic recursive Newton-Euler of
        ``purpose_robot.rnea`` (one SX ca.Function; equal to ``dynamics().inverse_dynamics``,
        ~9x fewer instructions on the Panda)."""
        from purpose_robot.rnea import build_rnea

        return build_rnea(self.rooted_at_base(), self.base_frame, self.payload_frame, self.gravity_base_mps2,
                          self.urdf_path)

    def dynamics(self) -> UrdfDynamics:
        """CasADi dynamics from the URDF (adam-robotics); positions (x, y) of the base frame for
        a planar arm, (x, y, z) otherwise; the payload mass is an input."""
        from purpose_robot.urdf_dynamics import build_urdf_dynamics

        return build_urdf_dynamics(self.rooted_at_base(), self.joint_names, self.base_frame, self.payload_frame,
                                   self.gravity_base_mps2, (0, 1) if self.planar is not None else (0, 1, 2),
                                   payload_link=True)

    def rooted_at_base(self) -> str:
        """The URDF with the base frame as its root (see :func:`rooted_at`)."""
        return rooted_at(self.urdf_text, self.base_frame, self.urdf_path)


# ---------------------------------------------------------------- the actuator file

def _number(value: Any, where: str, kind: str) -> float | int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RobotFileError(f"{where}: {value!r} is not a number")
    if not math.isfinite(value):
        raise RobotFileError(f"{where}: {value!r} is not finite")
    if kind == "count":
        if float(value) != int(value) or value <= 0:
            raise RobotFileError(f"{where}: {value!r} is not a whole number of counts > 0")
        return int(value)
    if kind == "pos" and value <= 0:
        raise RobotFileError(f"{where}: {value!r} must be > 0")
    if kind == "nonneg" and value < 0:
        raise RobotFileError(f"{where}: {value!r} must be >= 0")
    return float(value)


def _check_key(key: str, where: str, allowed: tuple[str, ...] | dict[str, str]) -> None:
    if key in allowed:
        return
    for stem, unit in _UNIT_STEMS.items():
        if allowed is JOINT_KEYS and key.startswith(stem + "_"):
            raise RobotFileError(f"{where}.{key}: wrong unit {key[len(stem) + 1:]!r} for {stem}: "
                                 f"give it in {unit} (key {stem}_{unit})")
    raise RobotFileError(f"{where}: unknown key {key!r} (allowed: {', '.join(allowed)})")


def read_actuator_file(path: str | Path) -> dict[str, Any]:
    """Parse and check an actuator file: {"robot": {...}, "joints": {name: {key: value}}} with
    numbers checked (finite, signs, counts) and units by key name; URDF cross-checks are
    :func:`load_robot`'s."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise RobotFileError(f"actuator file not found: {str(path)!r}")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise RobotFileError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise RobotFileError(f"{path}: expected a mapping with keys {', '.join(TOP_KEYS)}")
    for key in doc:
        _check_key(str(key), str(path), TOP_KEYS)
    if doc.get("format") != FORMAT:
        raise RobotFileError(f"{path}: format must be {FORMAT!r}, got {doc.get('format')!r}")
    robot = doc.get("robot")
    if not isinstance(robot, dict):
        raise RobotFileError(f"{path}: missing 'robot' block (base_frame, payload_frame, gravity_mps2)")
    for key in robot:
        _check_key(str(key), f"{path}: robot", ROBOT_KEYS)
    out_robot: dict[str, Any] = {}
    for key in ("base_frame", "payload_frame"):
        if not isinstance(robot.get(key), str) or not robot[key]:
            raise RobotFileError(f"{path}: robot.{key} must name a URDF link")
        out_robot[key] = robot[key]
    out_robot["gravity_mps2"] = _number(robot.get("gravity_mps2", DEFAULT_GRAVITY_MPS2),
                                        f"{path}: robot.gravity_mps2", "nonneg")
    joints = doc.get("joints")
    if not isinstance(joints, dict) or not joints:
        raise RobotFileError(f"{path}: missing 'joints' block (one entry per URDF joint)")
    out_joints: dict[str, dict[str, float | int]] = {}
    for name, block in joints.items():
        where = f"{path}: joints.{name}"
        if not isinstance(block, dict):
            raise RobotFileError(f"{where}: expected a mapping of actuator values")
        for key in block:
            _check_key(str(key), where, JOINT_KEYS)
        missing = [k for k in JOINT_KEYS if k not in block]
        if missing:
            raise RobotFileError(f"{where}: missing {', '.join(missing)}")
        vals = {k: _number(block[k], f"{where}.{k}", kind) for k, kind in JOINT_KEYS.items()}
        if vals["continuous_torque_nm"] > vals["peak_torque_nm"]:
            raise RobotFileError(f"{where}: continuous_torque_nm {vals['continuous_torque_nm']} exceeds "
                                 f"peak_torque_nm {vals['peak_torque_nm']}")
        if vals["planning_speed_cap_rad_s"] > vals["no_load_speed_rad_s"]:
            raise RobotFileError(f"{where}: planning_speed_cap_rad_s {vals['planning_speed_cap_rad_s']} exceeds "
                                 f"no_load_speed_rad_s {vals['no_load_speed_rad_s']} (the motor cannot reach it)")
        out_joints[str(name)] = vals
    return {"robot": out_robot, "joints": out_joints}


# ---------------------------------------------------------------- the URDF

def _vec(element: ET.Element | None, attr: str, default: str, where: str) -> np.ndarray:
    text = default if element is None else element.get(attr, default)
    try:
        v = np.array([float(x) for x in text.split()])
    except ValueError:
        raise RobotFileError(f"{where}: {attr}={text!r} is not a list of numbers") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise RobotFileError(f"{where}: {attr}={text!r} is not three finite numbers")
    return v


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    """URDF rotation: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@dataclass
class _Urdf:
    name: str
    links: dict[str, ET.Element]
    joints: dict[str, ET.Element]
    parent_joint: dict[str, ET.Element]   # child link -> joint
    root: str


def _parse(text: str, where: str) -> _Urdf:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RobotFileError(f"{where}: not well-formed XML: {exc}") from None
    if root.tag != "robot":
        raise RobotFileError(f"{where}: not a URDF (root element <{root.tag}>)")
    links = {str(lk.get("name")): lk for lk in root.findall("link")}
    joints = {str(j.get("name")): j for j in root.findall("joint")}
    parent_joint: dict[str, ET.Element] = {}
    for jname, j in joints.items():
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            raise RobotFileError(f"{where}: joint {jname!r} lacks a parent or child link")
        for end in (str(parent.get("link")), str(child.get("link"))):
            if end not in links:
                raise RobotFileError(f"{where}: joint {jname!r} refers to link {end!r}, which is not in the URDF")
        if str(child.get("link")) in parent_joint:
            raise RobotFileError(f"{where}: link {child.get('link')!r} has two parent joints")
        parent_joint[str(child.get("link"))] = j
    roots = [name for name in links if name not in parent_joint]
    if len(roots) != 1:
        raise RobotFileError(f"{where}: a URDF has one root link, found {roots}")
    return _Urdf(str(root.get("name", "robot")), links, joints, parent_joint, roots[0])


def _chain(u: _Urdf, tip: str) -> list[ET.Element]:
    """Joints from the root to ``tip``, root first."""
    out: list[ET.Element] = []
    link = tip
    while link in u.parent_joint:
        j = u.parent_joint[link]
        out.append(j)
        link = str(j.find("parent").get("link"))  # type: ignore[union-attr]
    return out[::-1]


def _limit(joint: ET.Element, attr: str, where: str) -> float:
    lim = joint.find("limit")
    if lim is None or lim.get(attr) is None:
        raise RobotFileError(f"{where}: joint {joint.get('name')!r} has no <limit {attr}=...>")
    try:
        value = float(str(lim.get(attr)))
    except ValueError:
        raise RobotFileError(f"{where}: joint {joint.get('name')!r} limit {attr}={lim.get(attr)!r} "
                             "is not a number") from None
    if not math.isfinite(value):
        raise RobotFileError(f"{where}: joint {joint.get('name')!r} limit {attr}={value!r} is not finite")
    return value


def _inertial(link: ET.Element, where: str) -> tuple[float, np.ndarray, np.ndarray, float]:
    """(mass, CoM xyz, inertial rpy, izz) of a link (zeros without an inertial)."""
    inertial = link.find("inertial")
    if inertial is None:
        return 0.0, np.zeros(3), np.zeros(3), 0.0
    mass_el, inertia_el = inertial.find("mass"), inertial.find("inertia")
    mass = float(mass_el.get("value", "0")) if mass_el is not None else 0.0
    izz = float(inertia_el.get("izz", "0")) if inertia_el is not None else 0.0
    origin = inertial.find("origin")
    return (mass, _vec(origin, "xyz", "0 0 0", where), _vec(origin, "rpy", "0 0 0", where), izz)


def _planar(u: _Urdf, chain: list[ET.Element], moving: list[ET.Element], base: str, payload: str,
            gravity_base: np.ndarray, g: float, where: str) -> tuple[list[tuple[float, float, float, float]],
                                                                      float, str]:
    """Links (length, mass, com, izz) and the base mass if the arm is planar in the reference
    convention, else ([], 0, reason)."""
    if g > 0 and float(np.max(np.abs(gravity_base - np.array([0.0, -g, 0.0])))) > 1e-9 * g:
        return [], 0.0, f"gravity in the base frame is {np.round(gravity_base, 6).tolist()}, not along -y"
    base_links = [base]
    base_mass = 0.0
    for j in chain[: chain.index(moving[0])]:
        base_links.append(str(j.find("child").get("link")))  # type: ignore[union-attr]
    base_links = [u.root] + base_links
    for name in dict.fromkeys(base_links):
        base_mass += _inertial(u.links[name], where)[0]
    after_base = chain[chain.index(moving[0]):]
    if len(after_base) != len(moving) + 1 or after_base[-1].get("type") != "fixed":
        return [], 0.0, "the moving joints must follow each other, then one fixed joint to the payload frame"
    if str(moving[0].find("parent").get("link")) != base:  # type: ignore[union-attr]
        return [], 0.0, f"the first joint's parent is not the base frame {base!r}"
    lengths: list[float] = []
    for k, j in enumerate(after_base):
        jw = f"joint {j.get('name')!r}"
        origin = j.find("origin")
        xyz, rpy = _vec(origin, "xyz", "0 0 0", where), _vec(origin, "rpy", "0 0 0", where)
        if np.any(rpy != 0.0):
            return [], 0.0, f"{jw} has a rotated origin"
        if j.get("type") != "fixed" and np.any(_vec(j.find("axis"), "xyz", "1 0 0", where) != [0.0, 0.0, 1.0]):
            return [], 0.0, f"{jw} does not rotate about +z"
        if xyz[0] != 0.0 or xyz[2] != 0.0 or (k > 0 and not xyz[1] < 0.0) or (k == 0 and xyz[1] != 0.0):
            return [], 0.0, f"{jw} is not placed along -y of its parent (the links hang along -y at q = 0)"
        if k > 0:
            lengths.append(-float(xyz[1]))
    links: list[tuple[float, float, float, float]] = []
    for k, j in enumerate(moving):
        name = str(j.find("child").get("link"))  # type: ignore[union-attr]
        mass, com, rpy, izz = _inertial(u.links[name], where)
        if np.any(rpy != 0.0) or com[0] != 0.0 or com[2] != 0.0:
            return [], 0.0, f"link {name!r}: its CoM is not on the link's -y axis (or the inertial is rotated)"
        links.append((lengths[k], mass, -float(com[1]), izz))
    side = [lk for lk, jt in u.parent_joint.items() if jt not in chain and lk != payload
            and _inertial(u.links[lk], where)[0] > 0.0]
    if side:
        return [], 0.0, f"links off the chain carry mass: {side}"
    return links, base_mass, ""


def rooted_at(text: str, base_frame: str, where: str = "URDF") -> str:
    """The URDF with ``base_frame`` as its root: the fixed joints and links above it dropped
    (they never move; gravity is then given in the base frame). adam then applies no constant
    mount rotation (cos(pi/2) = 6e-17 entries would survive into every expression: the
    reference arm's inverse dynamics was 1481 SX instructions through its world mount, 899
    without). Unchanged if anything else hangs off the links above the base."""
    u = _parse(text, where)
    upstream = _chain(u, base_frame)
    if not upstream:
        return text
    root = ET.fromstring(text)
    drop_links = {str(j.find("parent").get("link")) for j in upstream}  # type: ignore[union-attr]
    drop_joints = {str(j.get("name")) for j in upstream}
    for j in root.findall("joint"):
        if str(j.get("name")) not in drop_joints and str(j.find("parent").get("link")) in drop_links:  # type: ignore[union-attr]
            return text
    for el in list(root):
        name = el.get("name")
        if (el.tag == "link" and name in drop_links) or (el.tag == "joint" and name in drop_joints):
            root.remove(el)
    return ET.tostring(root, encoding="unicode")


def load_robot(urdf_path: str | Path, actuators_path: str | Path) -> RobotModel:
    """Read a robot from its URDF and actuator file (see the module docstring); RobotFileError
    with a clear message on any problem."""
    from purpose_robot.description import Actuator, JointLimits, Link, Robot
    from purpose_robot.urdf_dynamics import UrdfModelError, _validate

    urdf_path, actuators_path = Path(urdf_path), Path(actuators_path)
    if not urdf_path.is_file():
        raise RobotFileError(f"URDF file not found: {str(urdf_path)!r}")
    text = urdf_path.read_text()
    where = str(urdf_path)
    act_doc = read_actuator_file(actuators_path)
    u = _parse(text, where)
    base, payload = act_doc["robot"]["base_frame"], act_doc["robot"]["payload_frame"]
    for key, frame in (("base_frame", base), ("payload_frame", payload)):
        if frame not in u.links:
            raise RobotFileError(f"{actuators_path}: robot.{key} {frame!r} is not a link of {where} "
                                 f"(its links: {sorted(u.links)})")
    chain = _chain(u, payload)
    moving = [j for j in chain if j.get("type") != "fixed"]
    if not moving:
        raise RobotFileError(f"{where}: no moving joint between the root {u.root!r} and {payload!r}")
    for j in moving:
        if j.get("type") not in _MOVING:
            raise RobotFileError(f"{where}: joint {j.get('name')!r} is {j.get('type')!r}: only revolute "
                                 "joints are supported (adam-robotics 0.5.0 mis-sizes prismatic joints)")
        if j.get("type") != "revolute":
            raise RobotFileError(f"{where}: joint {j.get('name')!r} is {j.get('type')!r}: the planner needs "
                                 "a finite range, make it revolute with limits")
    names = tuple(str(j.get("name")) for j in moving)
    base_chain = _chain(u, base)
    if any(j.get("type") != "fixed" for j in base_chain):
        raise RobotFileError(f"{actuators_path}: robot.base_frame {base!r} moves (it must be fixed to the root "
                             f"{u.root!r})")
    # the actuator file names exactly the actuated joints
    file_joints = act_doc["joints"]
    for name in file_joints:
        if name not in u.joints:
            raise RobotFileError(f"{actuators_path}: joint {name!r} is not in {where} (its joints: {sorted(u.joints)})")
        if name not in names:
            raise RobotFileError(f"{actuators_path}: joint {name!r} is not a moving joint on the chain from "
                                 f"{u.root!r} to {payload!r} ({list(names)})")
    missing = [n for n in names if n not in file_joints]
    if missing:
        raise RobotFileError(f"{actuators_path}: missing joint(s) {missing} (the URDF's chain: {list(names)})")
    try:
        _validate(ET.fromstring(text), names, base, payload, payload_link=True)
    except UrdfModelError as exc:
        raise RobotFileError(f"{where}: {exc}") from None
    q_lo, q_hi, vel, eff = [], [], [], []
    for j in moving:
        jn = j.get("name")
        lo, hi = _limit(j, "lower", where), _limit(j, "upper", where)
        v, e = _limit(j, "velocity", where), _limit(j, "effort", where)
        if not lo < hi:
            raise RobotFileError(f"{where}: joint {jn!r} range [{lo}, {hi}] is empty")
        cap, cont = file_joints[jn]["planning_speed_cap_rad_s"], file_joints[jn]["continuous_torque_nm"]
        if cap > v:
            raise RobotFileError(f"{actuators_path}: joint {jn!r} planning_speed_cap_rad_s {cap} exceeds the URDF "
                                 f"velocity limit {v}")
        if cont > e:
            raise RobotFileError(f"{actuators_path}: joint {jn!r} continuous_torque_nm {cont} exceeds the URDF "
                                 f"effort limit {e}")
        q_lo.append(lo)
        q_hi.append(hi)
        vel.append(v)
        eff.append(e)
    actuator_fields = {f.name for f in fields(Actuator)}
    actuators = tuple(Actuator(**{k: v for k, v in file_joints[n].items() if k in actuator_fields})  # type: ignore[arg-type]
                      for n in names)
    caps = tuple(float(file_joints[n]["planning_speed_cap_rad_s"]) for n in names)
    # gravity: REP 103, along -z of the root link; in the base frame through the fixed joints
    R = np.eye(3)
    for j in base_chain:
        R = R @ _rpy(*_vec(j.find("origin"), "rpy", "0 0 0", where))
    g = float(act_doc["robot"]["gravity_mps2"])
    g_base = R.T @ np.array([0.0, 0.0, -g])
    g_base[np.abs(g_base) < 1e-12 * max(g, 1.0)] = 0.0   # cos(pi/2) = 6e-17: exactly 0
    links, base_mass, reason = _planar(u, chain, moving, base, payload, g_base, g, where)
    planar: Robot | None = None
    if not reason:
        planar = Robot(
            links=tuple(Link(length, mass, com, izz) for length, mass, com, izz in links),
            base_mass_kg=base_mass,
            payload_kg=0.0,
            limits=JointLimits(q_min_rad=tuple(q_lo), q_max_rad=tuple(q_hi), qd_max_rad_s=caps,
                               u_max_nm=tuple(a.continuous_torque_nm for a in actuators)),
            actuators=actuators,
            gravity_mps2=g,
            joint_names=names,
        )
    return RobotModel(
        name=u.name, urdf_path=where, actuators_path=str(actuators_path), urdf_text=text, joint_names=names,
        base_frame=base, payload_frame=payload, gravity_mps2=g,
        gravity_base_mps2=(float(g_base[0]), float(g_base[1]), float(g_base[2])),
        q_min_rad=tuple(q_lo), q_max_rad=tuple(q_hi), velocity_limit_rad_s=tuple(vel), effort_limit_nm=tuple(eff),
        qd_max_rad_s=caps, actuators=actuators, planar=planar, planar_reason=reason,
    )


def shipped_robot(name: str) -> RobotModel:
    """One of the robots shipped in ``purpose_robot/robots`` ("reference_arm", "planar4_arm", "panda")."""
    urdf, act = ROBOTS_DIR / f"{name}.urdf", ROBOTS_DIR / f"{name}.actuators.yaml"
    if not urdf.is_file():
        shipped = sorted(p.name.removesuffix(".urdf") for p in ROBOTS_DIR.glob("*.urdf"))
        raise RobotFileError(f"no shipped robot {name!r} (shipped: {shipped})")
    return load_robot(urdf, act)


def robot_from_parameters(urdf_path: str, actuators_path: str) -> RobotModel | None:
    """The robot a node's ``robot_urdf`` + ``robot_actuators`` parameters name: None when both are
    empty (the reference arm, the nodes' default), else the two files loaded.

    Raises:
        RobotFileError: only one of the two given, or a file the loader refuses (its message)."""
    if not urdf_path and not actuators_path:
        return None
    if not (urdf_path and actuators_path):
        raise RobotFileError("robot_urdf and robot_actuators go together (both empty: the reference arm)")
    return load_robot(urdf_path, actuators_path)


def planning_robot(urdf_path: str | Path, actuators_path: str | Path) -> Robot | RobotModel:
    """What the planner plans with, from a URDF and an actuator file: the planar ``Robot`` of a
    planar arm in the reference convention (any number of links; the hand model), else the
    ``RobotModel`` itself (``purpose_planner.arm.planner_robot`` makes it a spatial arm: URDF
    kinematics, the generic RNEA, 3-D targets)."""
    model = load_robot(urdf_path, actuators_path)
    return model.planar if model.planar is not None else model
