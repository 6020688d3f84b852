"""Recursive Newton-Euler inverse dynamics of a serial URDF arm, as one CasADi SX function.

adam's CasADi backend has no inverse dynamics with accelerations (``M(q) qdd + bias`` is what
``urdf_dynamics`` builds: CRBA plus the reduced RNEA, quadratic in the joint count). This is the
textbook recursion (Luh, Walker, Paul; body frames), linear in the joint count, for the arms of
``purpose_robot.robot_files``:

    forward  (base to tip):  w_i = R_i' w_p + z qd_i
                             dw_i = R_i' dw_p + z qdd_i + (R_i' w_p) x (z qd_i)
                             a_i = R_i' (a_p + dw_p x p_i + w_p x (w_p x p_i)),   a_0 = -g
    backward (tip to base):  F_i = m_i (a_i + dw_i x c_i + w_i x (w_i x c_i))
                             f_i = F_i + R_{i+1} f_{i+1}
                             n_i = I_i dw_i + w_i x (I_i w_i) + c_i x F_i + R_{i+1} n_{i+1}
                                   + p_{i+1} x (R_{i+1} f_{i+1})
                             tau_i = z . n_i

with R_i, p_i the joint's origin (rotation about the joint axis z by q_i applied after it), c_i
and I_i the link's CoM and inertia about it (rotated into the link frame), gravity g in the base
frame. Links hanging off a moving link by fixed joints are merged into it (parallel axes); the
payload frame's own inertial is dropped and the payload is a point mass input at its origin, as
in ``urdf_dynamics``. Checked against Pinocchio's RNEA in ``tests/test_urdf_dynamics.py``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from purpose_robot.robot_files import _chain, _parse, _rpy, _vec, rooted_at


def _origin(joint: ET.Element, where: str) -> tuple[np.ndarray, np.ndarray]:
    o = joint.find("origin")
    return _rpy(*_vec(o, "rpy", "0 0 0", where)), _vec(o, "xyz", "0 0 0", where)


def _inertial(link: ET.Element, where: str) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, CoM, inertia about the CoM) in the link frame."""
    inertial = link.find("inertial")
    if inertial is None:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    mass_el, inertia_el, origin = inertial.find("mass"), inertial.find("inertia"), inertial.find("origin")
    mass = float(mass_el.get("value", "0")) if mass_el is not None else 0.0
    v = {k: float(inertia_el.get(k, "0")) if inertia_el is not None else 0.0
         for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
    inertia = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]], [v["ixz"], v["iyz"], v["izz"]]])
    R = _rpy(*_vec(origin, "rpy", "0 0 0", where))
    return mass, _vec(origin, "xyz", "0 0 0", where), R @ inertia @ R.T


def _merge(parts: list[tuple[float, np.ndarray, np.ndarray]]) -> tuple[float, np.ndarray, np.ndarray]:
    """One rigid body from parts (mass, CoM, inertia about CoM), all in one frame."""
    m = float(sum(p[0] for p in parts))
    if m == 0.0:
        return 0.0, np.zeros(3), np.sum([p[2] for p in parts], axis=0) if parts else np.zeros((3, 3))
    c = np.sum([p[0] * p[1] for p in parts], axis=0) / m
    inertia = np.zeros((3, 3))
    for mi, ci, Ii in parts:
        d = ci - c
        inertia += Ii + mi * (float(d @ d) * np.eye(3) - np.outer(d, d))
    return m, c, inertia


def _cross(a: Any, b: Any) -> Any:
    return ca.cross(a, b)


def build_rnea(urdf_text: str, base_frame: str, payload_frame: str, gravity_base_mps2: Sequence[float],
               where: str = "URDF") -> ca.Function:
    """``rnea(q, qd, qdd, payload_kg) -> u`` (n,), SX: the moving joints on the chain from
    ``base_frame`` (re-rooted there) to ``payload_frame`` are q, in order; gravity (3,) is in the
    base frame. ``RobotModel.rnea()`` calls it with the robot's files."""
    text = rooted_at(urdf_text, base_frame, where)
    u = _parse(text, where)
    payload = payload_frame
    chain = _chain(u, payload)
    moving = [j for j in chain if j.get("type") != "fixed"]
    n = len(moving)
    # per moving joint: origin (R0, p0) from the previous moving link's frame, axis
    joints = []
    T = (np.eye(3), np.zeros(3))   # accumulated fixed transform since the last moving link
    for j in chain:
        R, p = _origin(j, where)
        R_acc, p_acc = T[0] @ R, T[0] @ p + T[1]
        if j.get("type") == "fixed":
            T = (R_acc, p_acc)
            continue
        axis = _vec(j.find("axis"), "xyz", "1 0 0", where)
        joints.append((R_acc, p_acc, axis / np.linalg.norm(axis), str(j.find("child").get("link"))))  # type: ignore[union-attr]
        T = (np.eye(3), np.zeros(3))
    r_payload = T[1]   # payload frame origin in the last moving link's frame
    # bodies: each moving link with everything fixed to it (the payload frame's inertial dropped)
    children: dict[str, list[ET.Element]] = {}
    for j in u.joints.values():
        children.setdefault(str(j.find("parent").get("link")), []).append(j)  # type: ignore[union-attr]

    def collect(link: str, R: np.ndarray, p: np.ndarray, out: list[tuple[float, np.ndarray, np.ndarray]]) -> None:
        if link != payload:
            m, c, inertia = _inertial(u.links[link], where)
            out.append((m, R @ c + p, R @ inertia @ R.T))
        for j in children.get(link, []):
            if j.get("type") == "fixed":
                Rj, pj = _origin(j, where)
                collect(str(j.find("child").get("link")), R @ Rj, R @ pj + p, out)  # type: ignore[union-attr]

    bodies = []
    for _, _, _, link in joints:
        parts: list[tuple[float, np.ndarray, np.ndarray]] = []
        collect(link, np.eye(3), np.zeros(3), parts)
        bodies.append(_merge(parts))

    q, qd, qdd = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("qdd", n)
    m_p = ca.SX.sym("payload_kg")
    w = ca.SX.zeros(3)
    dw = ca.SX.zeros(3)
    a = -ca.DM(list(gravity_base_mps2))
    Rs, ps, ws, dws, accs = [], [], [], [], []
    for i, (R0, p0, z, _) in enumerate(joints):
        zc = ca.DM(z)
        # rotation by q about z (Rodrigues), after the fixed origin rotation
        K = ca.DM([[0, -z[2], z[1]], [z[2], 0, -z[0]], [-z[1], z[0], 0]])
        Rq = ca.DM.eye(3) + ca.sin(q[i]) * K + (1 - ca.cos(q[i])) * (K @ K)
        R_i = ca.DM(R0) @ Rq
        p_i = ca.DM(p0)
        Rt = R_i.T
        w_p_in = Rt @ w
        a = Rt @ (a + _cross(dw, p_i) + _cross(w, _cross(w, p_i)))
        dw = Rt @ dw + zc * qdd[i] + _cross(w_p_in, zc * qd[i])
        w = w_p_in + zc * qd[i]
        Rs.append(R_i)
        ps.append(p_i)
        ws.append(w)
        dws.append(dw)
        accs.append(a)
    tau: list[Any] = [None] * n
    f_next = ca.SX.zeros(3)
    n_next = ca.SX.zeros(3)
    for i in reversed(range(n)):
        m, c, inertia = bodies[i]
        cc, Ic = ca.DM(c), ca.DM(inertia)
        w, dw, a = ws[i], dws[i], accs[i]
        F = m * (a + _cross(dw, cc) + _cross(w, _cross(w, cc)))
        N = Ic @ dw + _cross(w, Ic @ w) + _cross(cc, F)
        if i == n - 1:   # the payload, a point mass at the payload frame's origin
            r = ca.DM(r_payload)
            Fp = m_p * (a + _cross(dw, r) + _cross(w, _cross(w, r)))
            F, N = F + Fp, N + _cross(r, Fp)
        else:
            R1, p1 = Rs[i + 1], ps[i + 1]
            f_child = R1 @ f_next
            F, N = F + f_child, N + R1 @ n_next + _cross(p1, f_child)
        tau[i] = ca.dot(ca.DM(joints[i][2]), N)
        f_next, n_next = F, N
    return ca.Function("rnea", [q, qd, qdd, m_p], [ca.vertcat(*tau)], ["q", "qd", "qdd", "payload_kg"], ["u"])
