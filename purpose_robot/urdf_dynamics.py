"""Rigid-body dynamics of any serial arm from its URDF, as CasADi functions (issue 15, item 2).

The kinematics and dynamics come from adam-robotics' CasADi backend
(``adam.casadi.KinDynComputations``: CRBA for M(q), reduced recursive Newton-Euler for
C(q, qd) qd + g(q)), not from hand-written equations; ``purpose_robot.model`` stays the
reference it is checked against (``tests/test_urdf_dynamics.py``: equal to it, to PyBullet and to
Pinocchio to 1e-9).

The base is fixed (adam's floating base held at the identity with zero velocity: the joint block
of its equations is the fixed-base dynamics).

The payload is a symbolic input, as in the hand model: a point mass ``m`` at the origin of the
EE frame, added exactly on top of the URDF (its terms are linear in m)::

    M_p(q)     = m Jp^T Jp
    bias_p     = m Jp^T (Jdot_p qd) - m Jp^T g_vec
    gravity_p  = -m Jp^T g_vec

with Jp the 3 x n position Jacobian of the EE origin (in the URDF's root frame, where gravity
``g_vec`` is given). With ``payload_link=True`` (the layout ``purpose_robot.urdf`` writes: the
payload is its own leaf link on a fixed joint at the EE) the URDF's inertial of that link is
dropped first, so whatever payload mass the file was written with does not count twice and the
payload is exactly the input ``m``.

Shapes: q, qd, qdd, u are (n,) column vectors, n = len(joint_names); the EE position p and its
Jacobian have ``len(position_axes)`` rows (2 for a planar arm, 3 in general), expressed in the
base frame.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

if TYPE_CHECKING:  # description imports this module's checks while it loads the robot files
    from purpose_robot.description import Robot

# adam-robotics 0.5.0 builds a prismatic joint's motion subspace as 12 x 1 (three 3-vectors of
# zeros where 3 zeros belong: std_joint.py), which breaks its Jacobian; only revolute joints here.
_MOVING_JOINT_TYPES = ("revolute", "continuous")


class UrdfModelError(ValueError):
    """The URDF or the names given with it cannot describe the arm (the message says why)."""


@dataclass(frozen=True)
class UrdfDynamics:
    """CasADi functions of one URDF arm (payload mass is an input, ``payload_kg``).

    Attributes (all ``ca.Function`` on SX, accept numbers, SX or MX):
        fk(q) -> p (k,); jac(q) -> J (k, n) (k = len(position_axes));
        mass(q, m_p) -> M (n, n); bias(q, qd, m_p) -> C(q, qd) qd + g(q) (n,);
        gravity(q, m_p) -> g(q) (n,);
        inverse_dynamics(q, qd, qdd, m_p) -> u = M qdd + bias (n,);
        forward_dynamics(q, qd, u, m_p) -> qdd (n,);
        ee_velocity(q, qd) -> pd (k,).
    """

    joint_names: tuple[str, ...]
    base_frame: str
    ee_frame: str
    position_axes: tuple[int, ...]
    gravity_vector_mps2: tuple[float, float, float]
    fk: ca.Function
    jac: ca.Function
    mass: ca.Function
    bias: ca.Function
    gravity: ca.Function
    inverse_dynamics: ca.Function
    forward_dynamics: ca.Function
    ee_velocity: ca.Function

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def tau(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, payload_kg: float) -> np.ndarray:
        """Numeric inverse dynamics, (n,) Nm."""
        return np.asarray(self.inverse_dynamics(q, qd, qdd, payload_kg)).ravel()

    def qdd(self, q: np.ndarray, qd: np.ndarray, u: np.ndarray, payload_kg: float) -> np.ndarray:
        """Numeric forward dynamics, (n,) rad/s^2."""
        return np.asarray(self.forward_dynamics(q, qd, u, payload_kg)).ravel()


def _read_urdf_text(urdf: str | Path) -> str:
    if isinstance(urdf, Path):
        path = urdf
    elif isinstance(urdf, str) and urdf.lstrip().startswith("<"):
        return urdf
    else:
        path = Path(urdf)
    if not path.is_file():
        raise UrdfModelError(f"URDF file not found: {str(path)!r}")
    return path.read_text()


def _floats(element: ET.Element | None, attr: str, default: str, what: str) -> list[float]:
    text = default if element is None else element.get(attr, default)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise UrdfModelError(f"{what}: {attr}={text!r} is not a list of numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise UrdfModelError(f"{what}: {attr}={text!r} is not finite")
    return values


def _check_inertial(link: ET.Element) -> None:
    inertial = link.find("inertial")
    if inertial is None:
        return
    name = link.get("name")
    mass_el = inertial.find("mass")
    masses = _floats(mass_el, "value", "0", f"link {name!r} mass")
    if len(masses) != 1 or masses[0] < 0.0:
        raise UrdfModelError(f"link {name!r}: mass {masses} is not one number >= 0 kg")
    mass = masses[0]
    if mass < 0.0:
        raise UrdfModelError(f"link {name!r}: negative mass {mass!r} kg")
    _floats(inertial.find("origin"), "xyz", "0 0 0", f"link {name!r} inertial origin")
    _floats(inertial.find("origin"), "rpy", "0 0 0", f"link {name!r} inertial origin")
    inertia = inertial.find("inertia")
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    vals = {k: _floats(inertia, k, "0", f"link {name!r} inertia")[0] for k in keys}
    tensor = np.array([
        [vals["ixx"], vals["ixy"], vals["ixz"]],
        [vals["ixy"], vals["iyy"], vals["iyz"]],
        [vals["ixz"], vals["iyz"], vals["izz"]],
    ])
    if np.min(np.linalg.eigvalsh(tensor)) < -1e-12 * max(1.0, float(np.max(np.abs(tensor)))):
        raise UrdfModelError(f"link {name!r}: inertia tensor is not positive semi-definite")


def _validate(
    root: ET.Element, joint_names: Sequence[str], base_frame: str, ee_frame: str, payload_link: bool
) -> str:
    """Check names and inertials; return the URDF text adam gets (payload inertial dropped)."""
    if root.tag != "robot":
        raise UrdfModelError(f"not a URDF: the root element is <{root.tag}>, not <robot>")
    links = {str(lk.get("name")): lk for lk in root.findall("link")}
    joints = {str(j.get("name")): j for j in root.findall("joint")}
    if len(set(joint_names)) != len(joint_names) or not joint_names:
        raise UrdfModelError(f"joint names must be a non-empty list without repeats, got {list(joint_names)}")
    for name in joint_names:
        if name not in joints:
            raise UrdfModelError(f"joint {name!r} is not in the URDF (its joints: {sorted(joints)})")
        jtype = joints[name].get("type")
        if jtype not in _MOVING_JOINT_TYPES:
            hint = " (adam-robotics 0.5.0 mis-sizes prismatic joints)" if jtype == "prismatic" else ""
            raise UrdfModelError(f"joint {name!r} is {jtype!r}, not one of {_MOVING_JOINT_TYPES}{hint}")
        axis = _floats(joints[name].find("axis"), "xyz", "1 0 0", f"joint {name!r} axis")
        if len(axis) != 3 or np.linalg.norm(axis) == 0.0:
            raise UrdfModelError(f"joint {name!r}: axis {axis} is not a non-zero 3-vector")
    for jname, joint in joints.items():
        _floats(joint.find("origin"), "xyz", "0 0 0", f"joint {jname!r} origin")
        _floats(joint.find("origin"), "rpy", "0 0 0", f"joint {jname!r} origin")
        if jname not in joint_names and joint.get("type") != "fixed":
            # locked at 0, which is exactly a fixed joint at its origin (and spares adam's prismatic bug)
            joint.set("type", "fixed")
    for frame in (base_frame, ee_frame):
        if frame not in links:
            raise UrdfModelError(f"frame {frame!r} is not a link of the URDF (its links: {sorted(links)})")
    for link in links.values():
        _check_inertial(link)
    if payload_link:
        parent_joint = [j for j in joints.values() if any(c.get("link") == ee_frame for c in j.findall("child"))]
        children = [j for j in joints.values() if any(c.get("link") == ee_frame for c in j.findall("parent"))]
        if len(parent_joint) != 1 or parent_joint[0].get("type") != "fixed" or children:
            raise UrdfModelError(
                f"payload_link=True needs {ee_frame!r} to be a leaf link on a fixed joint "
                "(the payload's own link); pass payload_link=False to keep its inertial and add "
                "the payload on top"
            )
        inertial = links[ee_frame].find("inertial")
        if inertial is not None:
            links[ee_frame].remove(inertial)
    return ET.tostring(root, encoding="unicode")


def build_urdf_dynamics(
    urdf: str | Path,
    joint_names: Sequence[str],
    base_frame: str,
    ee_frame: str,
    gravity_mps2: Sequence[float],
    position_axes: Sequence[int] = (0, 1, 2),
    payload_link: bool = True,
) -> UrdfDynamics:
    """Build the CasADi dynamics of the arm in ``urdf`` (XML text or a file path).

    Args:
        urdf: URDF XML text, or the path of a URDF file.
        joint_names: the actuated joints, in the order of q (revolute or continuous: prismatic
            joints are refused, adam-robotics 0.5.0 gets them wrong); joints not listed are
            locked at 0 (made fixed joints before adam reads the URDF).
        base_frame: the URDF's root link, or a link fixed to it: p and J are expressed in it.
        ee_frame: the link whose origin is the EE point and carries the payload.
        gravity_mps2: gravity vector (3,) in the base frame, m/s^2 (the reference arm: (0, -9.81, 0)).
        position_axes: rows of p and J kept, e.g. (0, 1) for an arm in the x-y plane.
        payload_link: drop ``ee_frame``'s URDF inertial (it must be a leaf on a fixed joint, the
            payload's own link) so the payload mass is exactly the input; False keeps it.

    Raises:
        UrdfModelError: unparsable URDF, unknown joint or frame, a fixed joint in joint_names,
            non-finite or negative inertial values, a base frame that moves with q.
    """
    from adam.casadi import KinDynComputations  # heavy import, only when a model is built

    text = _read_urdf_text(urdf)
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise UrdfModelError(f"URDF is not well-formed XML: {exc}") from None
    joint_names = tuple(joint_names)
    axes = tuple(int(a) for a in position_axes)
    if not axes or any(a not in (0, 1, 2) for a in axes) or len(set(axes)) != len(axes):
        raise UrdfModelError(f"position_axes must be distinct indices in (0, 1, 2), got {position_axes}")
    g_base = np.asarray(gravity_mps2, dtype=float).ravel()
    if g_base.shape != (3,) or not np.all(np.isfinite(g_base)):
        raise UrdfModelError(f"gravity must be a finite 3-vector in m/s^2, got {gravity_mps2!r}")
    adam_text = _validate(root, joint_names, base_frame, ee_frame, payload_link)

    n = len(joint_names)
    q = ca.SX.sym("q", n)
    qd = ca.SX.sym("qd", n)
    qdd = ca.SX.sym("qdd", n)
    u = ca.SX.sym("u", n)
    m_p = ca.SX.sym("payload_kg")

    # Base frame pose in the URDF root (constant, checked), so gravity can be given in it.
    probe = KinDynComputations(adam_text, list(joint_names))
    H_rb = probe.forward_kinematics(base_frame, ca.SX.eye(4), q)
    if ca.depends_on(H_rb, q):
        raise UrdfModelError(f"base frame {base_frame!r} moves with the joints {list(joint_names)}")
    H_rb_num = np.array(ca.evalf(H_rb))
    R_rb = H_rb_num[:3, :3]
    g_root = R_rb @ g_base
    kin = KinDynComputations(adam_text, list(joint_names), gravity=np.concatenate([g_root, np.zeros(3)]))

    eye = ca.SX.eye(4)
    zero_v = ca.SX.zeros(6)
    H_ee = kin.forward_kinematics(ee_frame, eye, q)
    p_root = H_ee[:3, 3]
    # adam's (mixed-representation) Jacobian: linear rows = d p_root / dt, joint columns after the base's 6.
    Jp_root = kin.jacobian(ee_frame, eye, q)[:3, 6:]
    M_arm = kin.mass_matrix(eye, q)[6:, 6:]
    h_arm = kin.bias_force(eye, q, zero_v, qd)[6:]
    g_arm = kin.gravity_term(eye, q)[6:]
    # Point payload (exact, linear in m): Jdot_p qd = d(Jp qd)/dq qd.
    jdot_qd = ca.jacobian(Jp_root @ qd, q) @ qd
    g_vec = ca.DM(g_root)
    M = M_arm + m_p * (Jp_root.T @ Jp_root)
    g_q = g_arm - m_p * (Jp_root.T @ g_vec)
    h = h_arm + m_p * (Jp_root.T @ jdot_qd) - m_p * (Jp_root.T @ g_vec)

    R_br = ca.DM(R_rb.T)
    p_base = R_br @ (p_root - ca.DM(H_rb_num[:3, 3]))
    J_base = R_br @ Jp_root
    rows = list(axes)
    p_out, J_out = p_base[rows], J_base[rows, :]
    return UrdfDynamics(
        joint_names=joint_names,
        base_frame=base_frame,
        ee_frame=ee_frame,
        position_axes=axes,
        gravity_vector_mps2=(float(g_base[0]), float(g_base[1]), float(g_base[2])),
        fk=ca.Function("fk", [q], [p_out], ["q"], ["p"]),
        jac=ca.Function("ee_jacobian", [q], [J_out], ["q"], ["J"]),
        mass=ca.Function("mass", [q, m_p], [M], ["q", "payload_kg"], ["M"]),
        bias=ca.Function("bias", [q, qd, m_p], [h], ["q", "qd", "payload_kg"], ["h"]),
        gravity=ca.Function("gravity", [q, m_p], [g_q], ["q", "payload_kg"], ["g"]),
        inverse_dynamics=ca.Function(
            "inverse_dynamics", [q, qd, qdd, m_p], [M @ qdd + h], ["q", "qd", "qdd", "payload_kg"], ["u"],
        ),
        forward_dynamics=ca.Function(
            "forward_dynamics", [q, qd, u, m_p], [ca.solve(M, u - h)], ["q", "qd", "u", "payload_kg"], ["qdd"],
        ),
        ee_velocity=ca.Function("ee_velocity", [q, qd], [J_out @ qd], ["q", "qd"], ["pd"]),
    )


def reference_urdf_dynamics(robot: Robot | None = None) -> UrdfDynamics:
    """A planar ``Robot`` (default: the reference arm) through the URDF ``purpose_robot.urdf``
    writes from it: x-y plane, gravity along -y."""
    from purpose_robot.description import REFERENCE_ROBOT
    from purpose_robot.urdf import urdf_text

    robot = REFERENCE_ROBOT if robot is None else robot
    return build_urdf_dynamics(
        urdf_text(robot), robot.joint_names, base_frame="base", ee_frame="payload",
        gravity_mps2=(0.0, -robot.gravity_mps2, 0.0), position_axes=(0, 1), payload_link=True,
    )
