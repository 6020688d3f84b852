"""External end-effector force and payload from what an SEA arm measures (issue 14, item 1). ROS-free.

Measured at 1 kHz: link angles q, link velocities qd and the spring torques tau (the SEA's
deflection times its stiffness: the torque the actuator puts on the link). Estimated: the planar
force f (N, world frame) something outside the arm applies at the end effector, and the payload
(kg, the point mass at the end effector the model carries).

**Method: the generalized-momentum observer** (De Luca and Mattone 2003; Haddadin et al. 2017),
on the rigid model of ``purpose_robot.model`` with the nominal payload m0. With
p = M(q) qd and beta(q, qd) = g(q) - C(q, qd)^T qd = g(q) - dT/dq (T = qd' M qd / 2, so no
Christoffel factorisation is needed), the link dynamics M qdd + C qd + g = tau + J^T f give
dp/dt = tau - beta + J^T f, and

    r = K_o (p(t) - p(0) - integral(tau - beta + r) dt)      ->      dr/dt = K_o (J^T f - r)

a first-order low-pass (time constant 1/K_o) of the generalized external torque, without
acceleration and without inverting M. Discretised exactly for the filter and with the trapezoid
for tau - beta between two states (any step dt: the separate tracker process may skip states):

    y_k = (p_k - p_{k-1}) / dt - ((tau - beta)_k + (tau - beta)_{k-1}) / 2     (~ J^T f over the step)
    r_k = a r_{k-1} + (1 - a) y_k,    a = exp(-K_o dt).

Why not the torque residual tau - (M qdd + C qd + g): it needs qdd, i.e. a second derivative
of the encoders, filtered; the observer gets the same first-order response from p alone.

**Force** f = (J^T)^+ r with the pseudo-inverse P = (J J^T + lambda^2 I)^-1 J (J the 2 x 3
planar EE Jacobian): the least-squares force of the three joint residuals. The low-pass runs in
task space, f_k = a f_{k-1} + (1 - a) P_k y_k (the same filter, the same noise): a force fixed
in the world is not a fixed J^T f while the arm moves, and filtering in joint space then mapping
with the current J lagged by J's change over 1/K_o (0.3 N of 30 N at 0.3 rad/s, measured). At a
stretched pose (hanging, upright) J loses rank and a force along the arm produces no joint torque
at all (the structure carries it): there the damping lambda (only below a smaller singular value
s of ``damping_below_m``) makes the estimate fade to the part the joints can sense instead of
blowing up, and ``observability`` = s^2 / (s^2 + lambda^2) says how much of the weakest
direction is seen (1 = all of it, 0 = none). A restart (first state, gap, jump) sets r = 0: the
integral starts there, right whatever the arm is doing.

**Payload.** The payload enters the model linearly: p = p_0 + m p_1, beta = beta_0 + m beta_1
(p_1 = J^T J qd, beta_1 = J^T (0, g) - d(|J qd|^2 / 2)/dq). The same filter on (p_1, beta_1)
gives psi ~ the low-passed (g + a_EE) in task space: the force one more kilogram at the end
effector takes. The nominal model's total EE force is then f_0 = f - dm psi with dm = payload -
m0. A point mass at the end effector acts only through the end effector, so at any instant a
payload is indistinguishable from an external force; what tells them apart is time and
direction: a payload's force is dm (g + a_EE(t)) with dm constant. The payload is the recursive
least squares (exponential forgetting, time constant ``payload_time_constant_s``) fit of dm to
the vertical component, -f_0,y = dm psi_y (the vertical only: no horizontal push or pull, with
the arm's horizontal accelerations in psi_x, ever counts as payload), and the external force is
what remains, f = f_0 + dm psi. Consequences (documented, tested): a horizontal force is force; a
payload change first shows as a vertical force and is relabelled payload within about the
payload time constant; a held vertical force is, to this arm's sensors, a payload, and becomes
one at that same pace; a short vertical push moves the payload estimate by about its duration
over that time constant. Where the vertical is not observable (hanging, upright) psi_y -> 0 and
the payload estimate holds its last value. ``estimate_payload=False`` freezes it (the payload
known).

Cost: the model terms, both filters, the pseudo-inverse and the payload fit are one CasADi SX
function evaluated through its preallocated buffer (``Function.buffer``, as the driver's
``GravityTorque``): about 7 us per call from Python (``python -m purpose_control.estimation``
measures it), so it runs on every 1 kHz state.

    est = ExternalForceEstimator(EstimatorOptions(payload_kg=6.0))
    est.update(t_s, q, qd, tau)       # every state, in order
    est.force_n, est.payload_kg, est.observability
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any

import casadi as ca

from purpose_control.reference import UrdfArm, arm_dynamics
from purpose_robot.description import REFERENCE_ROBOT, Robot


# Layout of the observer's state vector (one flat array, carried between calls), for n joints and
# a d-dimensional EE force (2 planar, 3 spatial): q, qd, p0, p1, v0, v1, r0 (n each), f0, psi
# (d each), dm, info, init.
def _layout(n: int, d: int = 2) -> tuple[list[slice], slice, slice, int, int, int, int]:
    joints = [slice(n * i, n * i + n) for i in range(7)]
    e = 7 * n
    return joints, slice(e, e + d), slice(e + d, e + 2 * d), e + 2 * d, e + 2 * d + 1, e + 2 * d + 2, e + 2 * d + 3


N_STATE = 28  # (the reference arm's 3 joints, planar: 7 n + 2 d + 3)
# Outputs: force (d), payload (1), observability (1), total EE force of the nominal model (d),
# re-initialised this call (1), the joint-space residual r_0 (n): 2 d + 3 + n.
N_OUT = 10
N_PAR = 9
MAX_PAYLOAD_ESTIMATE_KG = 50.0


@dataclass(frozen=True)
class EstimatorOptions:
    """Tuning of :class:`ExternalForceEstimator` (units in the names).

    Attributes:
        payload_kg: nominal payload m0 of the model (the tracker's); the payload estimate starts here.
        observer_gain_per_s: K_o, the momentum observer's bandwidth (rad/s): a step of force
            reaches 63 % after 1/K_o (20 ms at 50/s). Higher is faster and passes more of the
            measurement noise and of the model's errors in fast motion.
        damping_m: largest lambda of the damped pseudo-inverse (m, the unit of J's singular
            values; ours are 0.1-0.9 m away from stretched poses).
        damping_below_m: the damping acts only where J's smaller singular value s is below this,
            growing from 0 there to ``damping_m`` at s = 0 (lambda^2 = damping_m^2 (1 - s^2 /
            damping_below_m^2)): elsewhere the pseudo-inverse is exact (a constant lambda of 3 cm
            cost 2.4 % of the force in a bent pose).
        payload_time_constant_s: forgetting time of the payload fit: the estimate follows a
            payload change within about this long.
        estimate_payload: fit the payload (False: it stays at ``payload_kg`` and everything the
            observer sees is external force).
        max_gap_s: a step between two states longer than this (or not positive) restarts the
            observer from the new state (the payload estimate is kept).
        max_jump_rad: a state farther than this from where the previous one and the mean
            velocity put it (a reset of the arm) restarts the observer too.
        min_payload_info: floor of the payload fit's information (sum of psi . psi, (m/s^2)^2):
            bounds the gain after a long time without excitation. The default is a tenth of what
            1 s at rest in a bent pose gathers: the first second moves the estimate 10x faster.
    """

    payload_kg: float = 0.0
    observer_gain_per_s: float = 50.0
    damping_m: float = 0.03
    damping_below_m: float = 0.1
    payload_time_constant_s: float = 1.0
    estimate_payload: bool = True
    max_gap_s: float = 0.05
    max_jump_rad: float = 0.01
    min_payload_info: float = 9.81**2 * 100.0

    def validated(self) -> EstimatorOptions:
        """Itself, or ValueError naming the field out of range."""
        checks = {
            "payload_kg": self.payload_kg >= 0.0, "observer_gain_per_s": self.observer_gain_per_s > 0.0,
            "damping_m": self.damping_m > 0.0, "damping_below_m": self.damping_below_m > 0.0,
            "payload_time_constant_s": self.payload_time_constant_s > 0.0,
            "max_gap_s": self.max_gap_s > 0.0, "max_jump_rad": self.max_jump_rad > 0.0,
            "min_payload_info": self.min_payload_info > 0.0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and ok):
                raise ValueError(f"estimator option {name} out of range: {value!r}")
        return self


@dataclass(frozen=True)
class ForceEstimate:
    """One estimate, JSON-ready through :meth:`as_dict`.

    Attributes:
        t_s: time of the state it belongs to (s).
        force_n: external EE force (fx, fy), world frame (N); (fx, fy, fz) for a spatial arm.
        payload_kg: estimated payload (kg).
        observability: s^2 / (s^2 + lambda^2) of the weakest EE direction (0..1).
        total_force_n: what the nominal model cannot explain, as an EE force (N): external force
            plus the weight and inertia of the payload's deviation from nominal.
    """

    t_s: float
    force_n: tuple[float, ...]
    payload_kg: float
    observability: float
    total_force_n: tuple[float, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"force_n": list(self.force_n), "payload_kg": self.payload_kg,
                "observability": self.observability, "t_s": self.t_s}


def force_dims(robot: Robot | UrdfArm) -> int:
    """Components of the EE force the estimator gives for ``robot``: 2 (fx, fy) for a planar arm
    (its 2 x n Jacobian), 3 (fx, fy, fz) for a spatial one (3 x n)."""
    return int(arm_dynamics(robot).jac.size1_out(0))


def up_direction(robot: Robot | UrdfArm) -> tuple[float, ...]:
    """The unit vertical (against gravity) in the frame of the EE Jacobian's rows: (0, 1) for a
    planar arm (gravity along base -y, seed eq. 1), -g / |g| of the URDF's base frame for a
    spatial one (the Panda: (0, 0, 1))."""
    if force_dims(robot) == 2:
        return (0.0, 1.0)
    g = [float(v) for v in robot.model.gravity_base_mps2]  # type: ignore[union-attr]
    norm = math.sqrt(sum(v * v for v in g))
    if norm <= 0.0:
        raise ValueError(f"{robot!r}: no gravity, no vertical for the payload fit")
    return tuple(-v / norm for v in g)


def _smallest_eigenvalue(a: Any) -> Any:
    """The smaller eigenvalue of a symmetric 2 x 2 or the smallest of a 3 x 3 SX matrix (closed
    form; for 3 x 3 the trigonometric solution of the characteristic cubic, Smith 1961)."""
    if a.size1() == 2:
        tr = a[0, 0] + a[1, 1]
        det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
        return 0.5 * tr - ca.sqrt(ca.fmax(0.25 * tr * tr - det, 0))
    m = (a[0, 0] + a[1, 1] + a[2, 2]) / 3
    k = a - m * ca.SX.eye(3)
    p2 = (k[0, 0] ** 2 + k[1, 1] ** 2 + k[2, 2] ** 2 + 2 * (k[0, 1] ** 2 + k[0, 2] ** 2 + k[1, 2] ** 2)) / 6
    p = ca.sqrt(ca.fmax(p2, 1e-30))
    half_det = 0.5 * ca.det(k / p)
    phi = ca.acos(ca.fmin(ca.fmax(half_det, -1), 1)) / 3
    return m + 2 * p * ca.cos(phi + 2 * math.pi / 3)


def _inverse_sym(a: Any) -> Any:
    """Inverse of a symmetric positive definite 2 x 2 or 3 x 3 SX matrix (adjugate over the
    determinant, the determinant floored at 1e-12 so the dead branch of a restart stays finite)."""
    if a.size1() == 2:
        inv_det = 1 / ca.fmax(a[0, 0] * a[1, 1] - a[0, 1] * a[0, 1], 1e-12)
        return ca.vertcat(ca.horzcat(a[1, 1], -a[0, 1]), ca.horzcat(-a[0, 1], a[0, 0])) * inv_det
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[1, 2]
    c01 = a[0, 2] * a[1, 2] - a[0, 1] * a[2, 2]
    c02 = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    c11 = a[0, 0] * a[2, 2] - a[0, 2] * a[0, 2]
    c12 = a[0, 1] * a[0, 2] - a[0, 0] * a[1, 2]
    c22 = a[0, 0] * a[1, 1] - a[0, 1] * a[0, 1]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    adj = ca.vertcat(ca.horzcat(c00, c01, c02), ca.horzcat(c01, c11, c12), ca.horzcat(c02, c12, c22))
    return adj / ca.fmax(det, 1e-12)


@lru_cache(maxsize=4)
def observer_function(robot: Robot | UrdfArm = REFERENCE_ROBOT) -> ca.Function:
    """The observer step as one CasADi function (see the module docstring):
    ``step(meas[9] = q, qd, tau; dt; x[28]; par[9]) -> (x_next[28], out[10])`` with
    ``par = [m0, K_o, lambda^2, payload forgetting factor, max_gap_s, max_jump_rad,
    min_payload_info, estimate_payload, damping_below_m^2]`` (3 joints, planar; n joints and a
    d-dimensional force, d = :func:`force_dims`: meas[3 n], x[7 n + 2 d + 3], out[2 d + 3 + n]).

    A spatial arm (3 x n position Jacobian): the same observer with the force (fx, fy, fz) in the
    base frame, the damped pseudo-inverse (J J^T + lambda^2 I)^-1 J of the 3 x 3 J J^T, the
    observability of its smallest eigenvalue, and the payload fit along :func:`up_direction`."""
    model = arm_dynamics(robot)
    n = robot.n_joints
    d = int(model.jac.size1_out(0))
    if d not in (2, 3):
        raise ValueError(f"the external force estimator needs a 2- or 3-row EE Jacobian; {robot!r} has {d}")
    up = up_direction(robot)
    (_Q, _QD, _P0, _P1, _V0, _V1, _R0), _F0, _PSI, _DM, _INFO, _INIT, n_state = _layout(n, d)
    meas = ca.SX.sym("meas", 3 * n)
    dt = ca.SX.sym("dt")
    x = ca.SX.sym("x", n_state)
    par = ca.SX.sym("par", N_PAR)
    q, qd, tau = meas[0:n], meas[n:2 * n], meas[2 * n:3 * n]
    m0, k_o, lam2, forget, max_gap, max_jump, min_info, fit, s2_damp = (par[i] for i in range(N_PAR))
    m = ca.SX.sym("m")
    mass = model.mass(q, m)
    p = mass @ qd
    beta = model.gravity(q, m) - ca.gradient(0.5 * ca.dot(qd, p), q)
    p1 = ca.jacobian(p, m)        # exactly linear in the payload
    beta1 = ca.jacobian(beta, m)
    p0 = ca.substitute(p, m, m0)
    beta0 = ca.substitute(beta, m, m0)
    p1 = ca.substitute(p1, m, m0)
    beta1 = ca.substitute(beta1, m, m0)
    v0 = tau - beta0              # nominal dp/dt without external force
    v1 = beta1                    # per kg of payload: what the joints must add
    jac = model.jac(q)

    # restart: first call, a gap, a time step back, or a jump of the state (reset of the arm)
    q_pred = x[_Q] + 0.5 * dt * (qd + x[_QD])
    jump = ca.mmax(ca.fabs(q - q_pred))
    restart = ca.logic_or(ca.logic_or(x[_INIT] < 0.5, dt <= 0), ca.logic_or(dt > max_gap, jump > max_jump))
    dt_s = ca.if_else(restart, 1e-3, dt)  # (no division by a non-positive step in the dead branch)
    a = ca.exp(-k_o * dt_s)
    y0 = (p0 - x[_P0]) / dt_s - 0.5 * (v0 + x[_V0])
    y1 = (p1 - x[_P1]) / dt_s + 0.5 * (v1 + x[_V1])

    jjt = jac @ jac.T
    s2_min = _smallest_eigenvalue(jjt)   # smallest eigenvalue of J J^T (s^2)
    # damping only near a singular pose (Nakamura's variable damping): exact where s >= s_damp
    damp2 = lam2 * ca.fmax(0, 1 - s2_min / s2_damp)
    pinv = _inverse_sym(jjt + damp2 * ca.SX.eye(d)) @ jac   # (det >= (s2_min + damp2)^d > 0)
    # The low-pass in task space (the force is constant in the world, J^T f is not while the arm
    # moves: filtered in joint space and mapped with today's J it lagged by J's change over 1/K_o,
    # 0.3 N of a 30 N force at 0.3 rad/s). Restart: r = 0, i.e. p(0) = p and the integral starts
    # now (right whatever the arm's motion; the static residual would assume it at rest).
    r0 = ca.if_else(restart, 0, a * x[_R0] + (1 - a) * y0)        # joint space (diagnostics)
    f_tot = ca.if_else(restart, 0, a * x[_F0] + (1 - a) * (pinv @ y0))
    psi = ca.if_else(restart, 0, a * x[_PSI] + (1 - a) * (pinv @ y1))
    observability = s2_min / (s2_min + damp2)

    # payload: recursive least squares of -f_tot_v = dm psi_v with forgetting (v: the vertical,
    # y of a planar arm); the vertical only, so that no horizontal force (a push or pull, with the
    # arm's horizontal accelerations in psi) ever counts as payload
    if d == 2:
        psi_v, f_v = psi[1], f_tot[1]
    else:
        upv = ca.DM(list(up))
        psi_v, f_v = ca.dot(upv, psi), ca.dot(upv, f_tot)
    first = x[_INIT] < 0.5
    dm_prev = ca.if_else(first, 0, x[_DM])
    info_prev = ca.if_else(first, min_info, x[_INFO])
    info = ca.fmax(forget * info_prev + psi_v * psi_v, min_info)
    dm_fit = dm_prev + psi_v * (-f_v - dm_prev * psi_v) / info
    dm_fit = ca.fmin(ca.fmax(dm_fit, -m0), MAX_PAYLOAD_ESTIMATE_KG - m0)
    dm = ca.if_else(fit > 0.5, dm_fit, 0)
    info = ca.if_else(fit > 0.5, info, info_prev)
    force = f_tot + dm * psi

    x_next = ca.vertcat(q, qd, p0, p1, v0, v1, r0, f_tot, psi, dm, info, 1)
    out = ca.vertcat(force, m0 + dm, observability, f_tot, restart, r0)
    return ca.Function("ee_force_observer", [meas, dt, x, par], [x_next, out],
                       ["meas", "dt", "x", "par"], ["x_next", "out"], {"cse": True})  # 852 instructions


class ExternalForceEstimator:
    """The momentum observer with the payload fit (module docstring), for one stream of states.

    Not thread-safe (one caller: the tracker's 1 kHz path, under its tick lock).

    Args:
        options: tuning (validated).
        robot: the arm (default the reference robot).

    Raises:
        ValueError: an option out of range.
    """

    def __init__(self, options: EstimatorOptions | None = None, robot: Robot | UrdfArm = REFERENCE_ROBOT) -> None:
        self.options = (options if options is not None else EstimatorOptions()).validated()
        opt = self.options
        self._fn = observer_function(robot)
        self.n_joints = n = int(robot.n_joints)
        self.force_dims = d = (int(self._fn.size1_out(1)) - 3 - n) // 2   # 2 planar, 3 spatial
        self._n_state = _layout(n, d)[-1]
        self._meas = array("d", [0.0] * (3 * n))
        self._dt = array("d", [0.0])
        self._x = array("d", [0.0] * self._n_state)
        self._x_next = array("d", [0.0] * self._n_state)
        self._par = array("d", [0.0] * N_PAR)
        self._n_out = 2 * d + 3 + n
        self._out = array("d", [0.0] * self._n_out)
        buf, self._eval = self._fn.buffer()
        # (the stubs ask for a size argument; the SWIG binding takes it from the buffer itself)
        buf.set_arg(0, memoryview(self._meas))  # type: ignore[call-arg]
        buf.set_arg(1, memoryview(self._dt))  # type: ignore[call-arg]
        buf.set_arg(2, memoryview(self._x))  # type: ignore[call-arg]
        buf.set_arg(3, memoryview(self._par))  # type: ignore[call-arg]
        buf.set_res(0, memoryview(self._x_next))  # type: ignore[call-arg]
        buf.set_res(1, memoryview(self._out))  # type: ignore[call-arg]
        self._buf = buf  # keeps the buffer alive
        self._par[:] = array("d", [opt.payload_kg, opt.observer_gain_per_s, opt.damping_m**2, 0.0,
                                   opt.max_gap_s, opt.max_jump_rad, opt.min_payload_info,
                                   1.0 if opt.estimate_payload else 0.0, opt.damping_below_m**2])
        self._forget_dt = -1.0  # the step the forgetting factor in par was computed for
        self.reset()

    def retune(self, observer_gain_per_s: float, payload_time_constant_s: float) -> None:
        """Change the observer's bandwidth and the payload fit's forgetting time between two
        updates (a live parameter set), keeping the estimate. Raises ValueError out of range."""
        self.options = replace(self.options, observer_gain_per_s=observer_gain_per_s,
                               payload_time_constant_s=payload_time_constant_s).validated()
        self._par[1] = self.options.observer_gain_per_s
        self._forget_dt = -1.0  # the forgetting factor is recomputed at the next update

    def reset(self) -> None:
        """Forget everything (the payload estimate goes back to nominal)."""
        self._x[:] = array("d", [0.0] * self._n_state)
        self._out[:] = array("d", [0.0] * self._n_out)
        self._out[self.force_dims] = self.options.payload_kg
        self._t_prev: float | None = None
        self.t_s = math.nan
        self.updates = 0      # states taken
        self.restarts = 0     # observer restarts (first state, gaps, jumps)
        self.rejected = 0     # states refused (non-finite values)

    def update(self, t_s: float, q: Sequence[float], qd: Sequence[float], tau: Sequence[float]) -> bool:
        """Take the state measured at ``t_s`` (s): link angles (rad), velocities (rad/s) and spring
        torques (Nm), joints in order. States must come in time order; a gap or a jump restarts
        the observer (``restarts``).

        Returns:
            False if the state was refused (a non-finite value; nothing changes).
        """
        m = self._meas
        n = self.n_joints
        if n == 3:  # (the reference arm: element-wise is the cheapest on the 1 kHz path)
            m[0], m[1], m[2] = q[0], q[1], q[2]
            m[3], m[4], m[5] = qd[0], qd[1], qd[2]
            m[6], m[7], m[8] = tau[0], tau[1], tau[2]
            total = m[0] + m[1] + m[2] + m[3] + m[4] + m[5] + m[6] + m[7] + m[8]
        else:
            m[0:n], m[n:2 * n], m[2 * n:3 * n] = array("d", q), array("d", qd), array("d", tau)
            total = sum(m)
        if not math.isfinite(total):
            self.rejected += 1
            return False
        dt = 0.0 if self._t_prev is None else t_s - self._t_prev
        self._dt[0] = dt
        if dt > 0.0 and dt != self._forget_dt:  # (exp only when the step changes)
            self._forget_dt = dt
            self._par[3] = math.exp(-dt / self.options.payload_time_constant_s)
        self._eval()
        self._x[:] = self._x_next
        self._t_prev = t_s
        self.t_s = t_s
        self.updates += 1
        if self._out[2 * self.force_dims + 2] > 0.5:
            self.restarts += 1
        return True

    # ------------------------------------------------------------------ results
    @property
    def force_n(self) -> tuple[float, ...]:
        """External EE force (fx, fy) of a planar arm, (fx, fy, fz) of a spatial one, world (base) frame, N."""
        if self.force_dims == 2:
            return (self._out[0], self._out[1])
        return tuple(self._out[0:self.force_dims])

    @property
    def payload_kg(self) -> float:
        return self._out[self.force_dims]

    @property
    def observability(self) -> float:
        return self._out[self.force_dims + 1]

    @property
    def total_force_n(self) -> tuple[float, ...]:
        """External force plus the payload's deviation from nominal, as the nominal model sees it (N)."""
        d = self.force_dims
        return tuple(self._out[d + 2:2 * d + 2])

    @property
    def residual_nm(self) -> tuple[float, ...]:
        """The nominal model's generalized residual r (joint space, low-passed; Nm per joint)."""
        d = self.force_dims
        return tuple(self._out[2 * d + 3:2 * d + 3 + self.n_joints])

    def estimate(self) -> ForceEstimate:
        return ForceEstimate(self.t_s, self.force_n, self.payload_kg, self.observability, self.total_force_n)


def measure_cost(n: int = 20000) -> dict[str, float]:
    """Cost of one :meth:`ExternalForceEstimator.update` (us): median and lower quartile of 50 batches."""
    est = ExternalForceEstimator(EstimatorOptions(payload_kg=6.0))
    q, qd, tau = [1.0, 0.8, 0.4], [0.1, -0.2, 0.3], [20.0, 10.0, 3.0]
    batches = []
    per = max(1, n // 50)
    t = 0.0
    for _ in range(50):
        t0 = time.perf_counter()
        for _ in range(per):
            t += 1e-3
            est.update(t, q, qd, tau)
        batches.append((time.perf_counter() - t0) / per * 1e6)
    batches.sort()
    return {"median_us": batches[len(batches) // 2], "lower_quartile_us": batches[len(batches) // 4]}


if __name__ == "__main__":
    cost = measure_cost()
    print(f"ExternalForceEstimator.update: median {cost['median_us']:.2f} us, lower quartile "
          f"{cost['lower_quartile_us']:.2f} us per call")
