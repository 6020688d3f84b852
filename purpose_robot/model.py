"""Symbolic rigid-body model of the arm in CasADi (seed eqs. 1 and 4).

    M(q) qdd + C(q, qd) qd + g(q) = u

derived by the Lagrangian method from the CoM Jacobians of the three links and of the point
payload. Every function accepts CasADi symbols or numbers; ``payload_kg`` may itself be a
symbol so one compiled solver serves every payload.

Shapes: q, qd, qdd, u are (n,) column vectors (n = len(robot.links): 3 for the reference arm,
any number of planar links works); p and pd are (2,).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from purpose_robot.description import REFERENCE_ROBOT, Robot

Sym = Any  # ca.SX | ca.MX | ca.DM | float


def _angles(q: Sym, n: int) -> list[Sym]:
    """Absolute link angles phi_i = q_1 + ... + q_i, measured from -y towards +x."""
    phi = [q[0]]
    for i in range(1, n):
        phi.append(phi[-1] + q[i])
    return phi


def _points(q: Sym, robot: Robot) -> tuple[list[Sym], Sym]:
    """Link CoM positions (list of (2,)) and the EE position (2,)."""
    phi = _angles(q, len(robot.links))
    base = ca.vertcat(0, 0)
    coms = []
    for i, link in enumerate(robot.links):
        direction = ca.vertcat(ca.sin(phi[i]), -ca.cos(phi[i]))
        coms.append(base + link.com_m * direction)
        base = base + link.length_m * direction
    return coms, base


def forward_kinematics(q: Sym, robot: Robot = REFERENCE_ROBOT) -> Sym:
    """EE position p(q) of eq. (1), (2,)."""
    return _points(q, robot)[1]


def jacobian(q: Sym, robot: Robot = REFERENCE_ROBOT) -> Sym:
    """EE linear-velocity Jacobian J(q) = dp/dq, (2, n)."""
    qs = ca.SX.sym("q", len(robot.links))
    J = ca.jacobian(forward_kinematics(qs, robot), qs)
    return ca.Function("J", [qs], [J])(q)


def _energies(q: Sym, qd: Sym, payload_kg: Sym, robot: Robot) -> tuple[Sym, Sym, Sym]:
    """Mass matrix, potential energy, for symbolic q (SX)."""
    coms, ee = _points(q, robot)
    n = len(robot.links)
    M = ca.SX.zeros(n, n)
    V = 0
    for i, link in enumerate(robot.links):
        Jv = ca.jacobian(coms[i], q)
        Jw = ca.DM([[1.0 if j <= i else 0.0 for j in range(n)]])
        M = M + link.mass_kg * (Jv.T @ Jv) + link.inertia_kgm2 * (Jw.T @ Jw)
        V = V + link.mass_kg * robot.gravity_mps2 * coms[i][1]
    Jp = ca.jacobian(ee, q)
    M = M + payload_kg * (Jp.T @ Jp)
    V = V + payload_kg * robot.gravity_mps2 * ee[1]
    return M, V, Jp


def _cross(r: Sym, f: Sym) -> Sym:
    """z-component of the planar cross product r x f."""
    return r[0] * f[1] - r[1] * f[0]


def rnea(q: Sym, qd: Sym, qdd: Sym, payload_kg: Sym, robot: Robot = REFERENCE_ROBOT) -> Sym:
    """Inverse dynamics u = M(q) qdd + C(q, qd) qd + g(q) by recursive Newton-Euler.

    The same equations as the Lagrangian model, in about a tenth of the operations (no mass
    matrix, no Christoffel symbols): what the collocation constraints evaluate thousands of
    times per solve. Planar: angular velocities and accelerations are scalars about z.
    """
    n = len(robot.links)
    phi = _angles(q, n)
    omega, alpha = [qd[0]], [qdd[0]]
    for i in range(1, n):
        omega.append(omega[-1] + qd[i])
        alpha.append(alpha[-1] + qdd[i])
    gravity = ca.vertcat(0, -robot.gravity_mps2)
    # forward: accelerations of each joint origin and CoM
    a_joint = ca.vertcat(0, 0)
    r_link, r_com, a_com = [], [], []
    for i, link in enumerate(robot.links):
        e = ca.vertcat(ca.sin(phi[i]), -ca.cos(phi[i]))
        e_perp = ca.vertcat(-e[1], e[0])  # z x e
        r_c, r_l = link.com_m * e, link.length_m * e

        def acc(r: Sym, length: float, i: int = i, e_perp: Sym = e_perp) -> Sym:
            return alpha[i] * length * e_perp - omega[i] ** 2 * r

        a_com.append(a_joint + acc(r_c, link.com_m))
        a_joint = a_joint + acc(r_l, link.length_m)
        r_link.append(r_l)
        r_com.append(r_c)
    a_ee = a_joint
    # backward: force and moment each link receives from its parent
    f_next = payload_kg * (a_ee - gravity)  # the payload hangs at the tip of the last link
    n_next = 0
    tau: list[Sym] = [0] * n
    for i in reversed(range(n)):
        link = robot.links[i]
        f_c = link.mass_kg * (a_com[i] - gravity)
        n = link.inertia_kgm2 * alpha[i] + n_next + _cross(r_com[i], f_c) + _cross(r_link[i], f_next)
        tau[i] = n
        f_next = f_c + f_next
        n_next = n
    return ca.vertcat(*tau)


@dataclass(frozen=True)
class ArmModel:
    """Compiled CasADi functions of one robot geometry (payload is an input).

    Attributes (all ``ca.Function``):
        fk(q) -> p (2,); jac(q) -> J (2, n);
        mass(q, m_p) -> M (n, n); bias(q, qd, m_p) -> C(q, qd) qd + g(q) (n,);
        gravity(q, m_p) -> g(q) (n,);
        inverse_dynamics(q, qd, qdd, m_p) -> u (n,) (Lagrangian: M qdd + h);
        rnea(q, qd, qdd, m_p) -> u (n,) (recursive Newton-Euler, same values, cheaper);
        forward_dynamics(q, qd, u, m_p) -> qdd (n,);
        ee_velocity(q, qd) -> pd (2,).
    """

    robot: Robot
    fk: ca.Function
    jac: ca.Function
    mass: ca.Function
    bias: ca.Function
    gravity: ca.Function
    inverse_dynamics: ca.Function
    rnea: ca.Function
    forward_dynamics: ca.Function
    ee_velocity: ca.Function

    def qdd(self, q: np.ndarray, qd: np.ndarray, u: np.ndarray, payload_kg: float) -> np.ndarray:
        """Numeric forward dynamics, (n,) rad/s^2."""
        return np.asarray(self.forward_dynamics(q, qd, u, payload_kg)).ravel()

    def tau(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, payload_kg: float) -> np.ndarray:
        """Numeric inverse dynamics, (n,) Nm."""
        return np.asarray(self.inverse_dynamics(q, qd, qdd, payload_kg)).ravel()


def build_arm_model(robot: Robot = REFERENCE_ROBOT) -> ArmModel:
    """Derive the Lagrangian model of ``robot`` (its ``payload_kg`` field is ignored)."""
    n = len(robot.links)
    q = ca.SX.sym("q", n)
    qd = ca.SX.sym("qd", n)
    qdd = ca.SX.sym("qdd", n)
    u = ca.SX.sym("u", n)
    m_p = ca.SX.sym("payload_kg")
    M, V, Jp = _energies(q, qd, m_p, robot)
    g = ca.gradient(V, q)
    # C(q, qd) qd = dM/dt qd - 1/2 d(qd' M qd)/dq  (Lagrange's equations)
    Mqd = M @ qd
    coriolis = ca.jacobian(Mqd, q) @ qd - 0.5 * ca.gradient(ca.dot(qd, Mqd), q)
    h = ca.simplify(coriolis + g)
    M = ca.simplify(M)
    return ArmModel(
        robot=robot,
        fk=ca.Function("fk", [q], [forward_kinematics(q, robot)], ["q"], ["p"]),
        jac=ca.Function("ee_jacobian", [q], [Jp], ["q"], ["J"]),
        mass=ca.Function("mass", [q, m_p], [M], ["q", "payload_kg"], ["M"]),
        bias=ca.Function("bias", [q, qd, m_p], [h], ["q", "qd", "payload_kg"], ["h"]),
        gravity=ca.Function("gravity", [q, m_p], [g], ["q", "payload_kg"], ["g"]),
        inverse_dynamics=ca.Function(
            "inverse_dynamics", [q, qd, qdd, m_p], [M @ qdd + h],
            ["q", "qd", "qdd", "payload_kg"], ["u"],
        ),
        rnea=ca.Function(
            "rnea", [q, qd, qdd, m_p], [rnea(q, qd, qdd, m_p, robot)],
            ["q", "qd", "qdd", "payload_kg"], ["u"],
        ),
        forward_dynamics=ca.Function(
            "forward_dynamics", [q, qd, u, m_p], [ca.solve(M, u - h)],
            ["q", "qd", "u", "payload_kg"], ["qdd"],
        ),
        ee_velocity=ca.Function("ee_velocity", [q, qd], [Jp @ qd], ["q", "qd"], ["pd"]),
    )


@lru_cache(maxsize=4)
def arm_model(robot: Robot = REFERENCE_ROBOT) -> ArmModel:
    """Cached :func:`build_arm_model` (the geometry is immutable)."""
    return build_arm_model(robot)


def rk4_step(model: ArmModel, q: np.ndarray, qd: np.ndarray, u: np.ndarray,
             payload_kg: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One RK4 step of the rigid dynamics under constant torque u over dt_s."""
    def f(qq: np.ndarray, vv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return vv, model.qdd(qq, vv, u, payload_kg)

    k1q, k1v = f(q, qd)
    k2q, k2v = f(q + 0.5 * dt_s * k1q, qd + 0.5 * dt_s * k1v)
    k3q, k3v = f(q + 0.5 * dt_s * k2q, qd + 0.5 * dt_s * k2v)
    k4q, k4v = f(q + dt_s * k3q, qd + dt_s * k3v)
    return (q + dt_s / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q),
            qd + dt_s / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v))
