"""The actuators' torque-speed envelope: what link torque a joint can deliver at a speed.

One pure model, read from :class:`~purpose_robot.description.Actuator`, for the planner (its
constraints), the simulator (its drive) and the tracker (its command limits). Torques and speeds
are joint side (after the gear); the link torque ``u`` is the series spring's torque, which the
high-level command asks for.

**The drive** (``sea_driver_sim.sim.SeaArmSim.step``): at motor speed ``w`` the motor torque
``tau_m`` is limited to

    motoring (tau_m, w same sign):  |tau_m| <= peak - slope |w|,   slope = peak / no_load_speed
    braking  (opposite signs):      |tau_m| <= peak

which, for |w| <= 2 no_load_speed, is exactly the four half-planes (no max, no sign)

    |tau_m| <= peak,    |tau_m + slope w| <= peak.                                     (1)

**The motor's own needs.** The motor drives the spring and its own rotor through the gear:

    tau_m = u + B a + c_v w + c_c sign(w)                                              (2)

with ``B = N^2 J_m`` the reflected rotor inertia, ``a`` the motor acceleration, ``c_v`` and
``c_c`` the gear's viscous and Coulomb friction. The motor angle is the link angle plus the
spring deflection u / k, so ``w = qd + u'/k`` and ``a = qdd + u''/k``: with a stiff spring (a
65 Nm torque deflects it 16 mrad) ``w`` is the link speed plus a small correction, which callers
that know the torque rate include. The Coulomb term is taken at its worst, ``|c_c sign(w)| <=
c_c`` on both sides (a margin of 2 Nm / 1 Nm, so the limits stay smooth through w = 0). Put (2)
into (1) and add the continuous torque the drive clips high-level commands to:

    |u + B a + c_v w|          <= peak - c_c
    |u + B a + (c_v + slope) w| <= peak - c_c                                           (3)
    |u|                        <= continuous

Six half-planes, linear in (u, w, a): :func:`envelope_rows` gives them as rows, and
:func:`link_torque_interval` the interval of u they leave at a speed and an acceleration.
Any (u, w, a) inside (3) is inside the drive's limits (1) for every friction value the model
allows; ``margin_nm`` shrinks the motor rows further (headroom for a controller's feedback).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from purpose_robot.description import Actuator, Robot

# Rows of :func:`envelope_rows`: coefficients of (u, w, a) and the bound, a_u u + a_w w + a_a a <= b.
ROW_NAMES = ("stall +", "stall -", "motoring +", "motoring -", "continuous +", "continuous -")


def slope_nm_s(act: Actuator) -> float:
    """How fast the motoring torque falls with speed, peak / no-load speed (Nm per rad/s)."""
    return act.peak_torque_nm / act.no_load_speed_rad_s


def motor_torque_limits(act: Actuator, w_rad_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """The drive's (lo, hi) limits of the motor torque at motor speed ``w`` (joint side), as the
    simulator applies them (beyond twice the no-load speed both collapse to pure braking)."""
    w = np.asarray(w_rad_s, dtype=float)
    peak, slope = act.peak_torque_nm, slope_nm_s(act)
    hi = np.where(w >= 0.0, peak - slope * w, peak)
    lo = np.where(w >= 0.0, -peak, -peak - slope * w)
    mid = 0.5 * (hi + lo)
    crossed = hi < lo
    return np.where(crossed, mid, lo), np.where(crossed, mid, hi)


def motor_torque_needed(act: Actuator, u_nm: np.ndarray | float, w_rad_s: np.ndarray | float,
                        a_rad_s2: np.ndarray | float, friction_smoothing_rad_s: float = 0.01) -> np.ndarray:
    """Motor torque (2) that delivers link torque ``u`` at motor speed ``w`` and acceleration
    ``a``, with the simulator's smoothed Coulomb friction (``c_c tanh(w / w_s)``)."""
    w = np.asarray(w_rad_s, dtype=float)
    return (np.asarray(u_nm, dtype=float) + act.reflected_inertia_kgm2 * np.asarray(a_rad_s2, dtype=float)
            + act.gear_viscous_nms_rad * w + act.gear_coulomb_nm * np.tanh(w / friction_smoothing_rad_s))


def envelope_rows(act: Actuator, margin_nm: float = 0.0) -> np.ndarray:
    """The six half-planes (3) as rows ``[a_u, a_w, a_a, b]`` meaning ``a_u u + a_w w + a_a a <= b``
    (order :data:`ROW_NAMES`); ``margin_nm`` >= 0 is taken off the four motor rows' bounds."""
    if margin_nm < 0.0:
        raise ValueError(f"margin_nm must be >= 0, got {margin_nm}")
    B, cv = act.reflected_inertia_kgm2, act.gear_viscous_nms_rad
    k = slope_nm_s(act)
    b = act.peak_torque_nm - act.gear_coulomb_nm - margin_nm
    c = act.continuous_torque_nm
    return np.array([
        [1.0, cv, B, b],
        [-1.0, -cv, -B, b],
        [1.0, cv + k, B, b],
        [-1.0, -(cv + k), -B, b],
        [1.0, 0.0, 0.0, c],
        [-1.0, 0.0, 0.0, c],
    ])


def link_torque_interval(act: Actuator, w_rad_s: np.ndarray | float, a_rad_s2: np.ndarray | float = 0.0,
                         margin_nm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the link torques (3) allows at motor speed ``w`` and acceleration ``a`` (arrays
    broadcast). Where lo > hi nothing is feasible (only at accelerations far beyond the plans')."""
    w = np.asarray(w_rad_s, dtype=float)
    a = np.asarray(a_rad_s2, dtype=float)
    rows = envelope_rows(act, margin_nm)
    hi = np.full(np.broadcast(w, a).shape, np.inf)
    lo = np.full_like(hi, -np.inf)
    for a_u, a_w, a_a, b in rows:
        bound = (b - a_w * w - a_a * a) / abs(a_u)
        if a_u > 0:
            hi = np.minimum(hi, bound)
        else:
            lo = np.maximum(lo, -bound)
    return lo, hi


def robot_torque_interval(robot: Robot, qd_rad_s: np.ndarray, qdd_rad_s2: np.ndarray | None = None,
                          margin_nm: float | Sequence[float] = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per joint (lo, hi) of :func:`link_torque_interval` for speeds ``(..., 3)`` (and accelerations
    of the same shape; default 0), the last axis the joints."""
    qd = np.asarray(qd_rad_s, dtype=float)
    qdd = np.zeros_like(qd) if qdd_rad_s2 is None else np.asarray(qdd_rad_s2, dtype=float)
    margins = np.broadcast_to(np.asarray(margin_nm, dtype=float), (len(robot.actuators),))
    lo = np.empty(np.broadcast(qd, qdd).shape)
    hi = np.empty_like(lo)
    for i, act in enumerate(robot.actuators):
        lo[..., i], hi[..., i] = link_torque_interval(act, qd[..., i], qdd[..., i], float(margins[i]))
    return lo, hi


def envelope_excess(robot: Robot, u_nm: np.ndarray, w_rad_s: np.ndarray, a_rad_s2: np.ndarray) -> np.ndarray:
    """How far (Nm, > 0: beyond) samples ``(..., 3)`` of (u, w, a) lie outside (3), per sample and
    joint: the largest row excess."""
    u = np.asarray(u_nm, dtype=float)
    w = np.asarray(w_rad_s, dtype=float)
    a = np.asarray(a_rad_s2, dtype=float)
    out = np.full(np.broadcast(u, w, a).shape, -np.inf)
    for i, act in enumerate(robot.actuators):
        for a_u, a_w, a_a, b in envelope_rows(act):
            out[..., i] = np.maximum(out[..., i], a_u * u[..., i] + a_w * w[..., i] + a_a * a[..., i] - b)
    return out
