"""Time-varying LQR along a reference (seed section II-E, eq. 9).

Model: the same rigid-body arm the planner uses (``purpose_robot.model``), state
``x = [q, qd]`` (6,), input ``u`` (3,) Nm, ``xdot = f(x, u) = [qd, M(q)^-1 (u - h(q, qd))]``.

1. **Linearisation.** ``A_c = df/dx`` (6, 6) and ``B_c = df/du`` (6, 3) are CasADi Jacobians of
   the forward dynamics (one ``ca.Function``, mapped over every reference point), evaluated at
   ``(q_ref(t_k), qd_ref(t_k), u_ff(t_k))`` and the *nominal* payload.
2. **Discretisation** at the control period ``dt`` (1 ms) with a zero-order hold (the tracker
   holds each command for one period): ``[[A_d, B_d], [0, I]] = expm([[A_c, B_c], [0, 0]] dt)``.
3. **Finite-horizon Riccati pass** for ``min sum_k (dx_k' Q dx_k + du_k' R du_k) + dx_N' Q_f dx_N``
   on ``dx_{k+1} = A_k dx_k + B_k du_k``::

       P_N = Q_f
       K_k = (R + B_k' P_{k+1} B_k)^-1 B_k' P_{k+1} A_k
       P_k = Q + A_k' P_{k+1} (A_k - B_k K_k)

   giving ``du_k = -K_k dx_k``.
4. **Speed** (issue 14, the re-planning latency budget). Profiled on a 4 s (4000-step) plan:
   0.26-0.28 s, of which the linearisation (CasADi's SX virtual machine, mapped over every
   point) 0.08-0.15 s, the Riccati pass (a Python loop, ~20 us of numpy calls per step) 0.085 s
   and the batched discretisation 0.02-0.03 s. ``method="fast"`` (the default) runs the same
   arithmetic compiled: the linearisation JIT-compiled to C (bit-identical, 6 ms) and the
   Riccati recursion as one compiled step function iterated by CasADi's ``mapaccum`` (no
   Python per step); ``method="reference"`` keeps the numpy path the fast one is tested against
   (``tests/test_control_tvlqr.py``). Without a C compiler the fast path falls back to the
   uncompiled functions (still no Python loop).
5. **Hold.** After the end, the final state ``(q_N, 0)`` is held with the infinite-horizon gain
   of the DARE at ``(q_N, qd = 0, u = g(q_N))``; by default ``Q_f`` is that DARE's solution, so
   the schedule joins the hold gain without a jump.
6. **A planned external force** (issue 14's pull: the planner puts an expected force F on the
   EE into its dynamics, M qdd + h = u + J' F, so the feedforward carries J' F). The tracker is
   not told F; it reads it off the reference (:func:`planned_external_force`): a reference that
   ends at rest, where the imbalance between the model's inverse dynamics and the feedforward
   along the reference is one constant EE force (least squares, residual within
   ``PLANNED_FORCE_FIT_*``) whose joint torques reach ``PLANNED_FORCE_MIN_NM``. With it the
   model is M qdd + h = u + J(q)' F: the linearisation adds J' F to the input and M^-1 d(J' F)/dq
   to A's position columns (the force's stiffness, ~17 Nm/rad at full reach for 20 N), and the
   hold is ``(q_N, 0, g(q_N) - J(q_N)' F)``. A gravity-only plan (and any reference whose
   imbalance is no EE force) is tracked and held as before.

Sign convention: the LQR gives ``du = -K_lqr dx``; eq. (9) is written
``tau_cmd = tau_ref + K(t) (x - x_ref)``, so ``K(t) := -K_lqr(t)`` (stored in
:attr:`GainSchedule.feedback`).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from purpose_control.errors import GainComputationError
from purpose_control.reference import Reference, UrdfArm, arm_dynamics
from purpose_robot.description import REFERENCE_ROBOT, Robot

N_STATE = 6
N_INPUT = 3
CONTROL_PERIOD_S = 1e-3
# A planned external force (module docstring, 6): its joint torques J' F somewhere along the
# reference at least this (20 N at full reach is 17 Nm; a gravity-only plan's fit of its
# collocation error is far below) ...
PLANNED_FORCE_MIN_NM = 0.5
# ... at rest (rad/s) ...
PLANNED_FORCE_REST_RAD_S = 1e-3
# ... and the imbalance along the reference one EE force to within this RMS (Nm) + this fraction
PLANNED_FORCE_FIT_NM = 0.1
PLANNED_FORCE_FIT_REL = 0.05
PLANNED_FORCE_SAMPLES = 200   # reference points the force is fitted on (evenly spread, the end included)


@dataclass(frozen=True)
class LqrOptions:
    """Every option of the TV-LQR design (weights per joint: joint1..3 for the reference arm, one per
    joint of any other robot).

    Attributes:
        dt_s: control period = discretisation step, s.
        q_position: state weight on position error, 1/rad^2 (cost unit: Nm^2 per step).
        q_velocity: state weight on velocity error, 1/(rad/s)^2.
        r_torque: input weight, 1/Nm^2.
        qf_position, qf_velocity: explicit final cost Q_f (same units); ``None`` (default) uses
            the DARE solution at the hold point, so the schedule ends on the hold gain.
    """

    dt_s: float = CONTROL_PERIOD_S
    q_position: tuple[float, ...] = (2.0e5, 2.0e5, 1.0e5)
    q_velocity: tuple[float, ...] = (2.0e2, 2.0e2, 1.0e2)
    r_torque: tuple[float, ...] = (1.0, 1.0, 1.0)
    qf_position: tuple[float, ...] | None = None
    qf_velocity: tuple[float, ...] | None = None

    @property
    def Q(self) -> np.ndarray:
        return np.diag(np.r_[self.q_position, self.q_velocity]).astype(float)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r_torque).astype(float)

    def Qf(self) -> np.ndarray | None:
        if self.qf_position is None or self.qf_velocity is None:
            return None
        return np.diag(np.r_[self.qf_position, self.qf_velocity]).astype(float)


@dataclass(frozen=True)
class GainSchedule:
    """LQR gains on the uniform grid ``t_k = k dt``, and the hold gain after the end.

    Attributes:
        dt_s: grid step, s.
        k_lqr: (N, 3, 6) gains of steps k = 0..N-1, ``du = -K dx`` (Nm/rad, Nm/(rad/s)).
        k_hold_lqr: (3, 6) infinite-horizon gain that holds the final state.
        x_hold: (6,) held state ``[q_N, 0]``; u_hold: (3,) its static torque ``g(q_N)``, Nm.
        payload_kg: the nominal payload of the linearisation.
        compute_time_s: wall time of linearisation + Riccati pass.
        a_d: (N + 1, 6, 6) and b_d: (N + 1, 6, 3): the discrete error model
            ``dx_{k+1} = A_k dx_k + B_k du_k`` of every step, the last row the hold point's; the
            tracker predicts the state one loop delay ahead with it. None (constant schedules):
            no prediction.
        feedback: (N + 1, 3, 6) eq. (9) gains ``K := -K_lqr``; the last row is the hold gain.
    """

    dt_s: float
    k_lqr: np.ndarray
    k_hold_lqr: np.ndarray
    x_hold: np.ndarray
    u_hold: np.ndarray
    payload_kg: float
    compute_time_s: float = 0.0
    a_d: np.ndarray | None = None
    b_d: np.ndarray | None = None
    reused: bool = False   # taken from an earlier segment's schedule (:func:`reuse_gains`)
    feedback: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        fb = -np.concatenate([self.k_lqr, self.k_hold_lqr[None]], axis=0)
        object.__setattr__(self, "feedback", np.ascontiguousarray(fb))

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled without ``feedback`` (rebuilt): the gain worker's answer is unpickled in the rt host."""
        return (type(self), (self.dt_s, self.k_lqr, self.k_hold_lqr, self.x_hold, self.u_hold, self.payload_kg,
                             self.compute_time_s, self.a_d, self.b_d, self.reused))

    @property
    def n_steps(self) -> int:
        return int(self.k_lqr.shape[0])

    @classmethod
    def constant(cls, k_feedback: np.ndarray, n_steps: int, x_hold: np.ndarray, u_hold: np.ndarray,
                 dt_s: float = CONTROL_PERIOD_S, payload_kg: float = 0.0) -> GainSchedule:
        """A schedule with one eq. (9) gain everywhere (PD-only, or zeros for feedforward-only)."""
        k_in = np.asarray(k_feedback, dtype=float)
        nu = k_in.shape[0] if k_in.ndim == 2 else N_INPUT
        k = -k_in.reshape(nu, 2 * nu)
        return cls(dt_s=dt_s, k_lqr=np.repeat(k[None], n_steps, axis=0), k_hold_lqr=k.copy(),
                   x_hold=np.asarray(x_hold, float), u_hold=np.asarray(u_hold, float), payload_kg=payload_kg)


# ----------------------------------------------------------------------------- linearisation
@lru_cache(maxsize=4)
def linearization_function(robot: Robot | UrdfArm = REFERENCE_ROBOT) -> ca.Function:
    """``(q, qd, u, payload_kg) -> (A_c (6, 6), B_c (6, 3))`` of the continuous dynamics (an
    n-joint robot: (2n, 2n), (2n, n); a UrdfArm's from its URDF dynamics)."""
    if isinstance(robot, UrdfArm):
        return _rnea_linearization_function(robot)
    model = arm_dynamics(robot)
    nj = robot.n_joints
    q = ca.SX.sym("q", nj)
    qd = ca.SX.sym("qd", nj)
    u = ca.SX.sym("u", nj)
    m_p = ca.SX.sym("payload_kg")
    x = ca.vertcat(q, qd)
    f = ca.vertcat(qd, model.forward_dynamics(q, qd, u, m_p))
    # common-subexpression elimination halves the instruction count (6616 -> 3038)
    A, B = ca.cse([ca.jacobian(f, x), ca.jacobian(f, u)])
    return ca.Function("linearization", [q, qd, u, m_p], [A, B], ["q", "qd", "u", "payload_kg"], ["A", "B"])


def _rnea_linearization_function(robot: UrdfArm) -> ca.Function:
    """A UrdfArm's ``(A_c, B_c)`` from the derivatives of its inverse dynamics (the generic RNEA,
    ``RobotModel.rnea()``): with qdd = M^-1 (u - h), d qdd / d(q, qd) = -M^-1 d ID / d(q, qd) at
    that qdd and d qdd / du = M^-1, the 7x7 solves numeric (MX, QR) instead of symbolic. The same
    Jacobians to round-off (1e-13 relative on the Panda) in 12.4 k SX instructions instead of the
    symbolic M^-1's 115.6 k: 1500 Panda points in 0.16 s uncompiled, against 1.08 s for the
    symbolic form uncompiled and 0.063 s compiled after ~5 min of gcc (once per machine), so a
    robot's first trajectory waits for no compiler."""
    n = robot.n_joints
    rnea = robot.model.rnea()
    q, qd, qdd = (ca.SX.sym(s, n) for s in ("q", "qd", "qdd"))
    m_p = ca.SX.sym("payload_kg")
    tau = rnea(q, qd, qdd, m_p)
    d_state = ca.jacobian(tau, ca.vertcat(q, qd))
    zero = ca.SX.zeros(n)
    mass = ca.substitute(ca.jacobian(tau, qdd), qdd, zero)  # ID is linear in qdd: M (q)
    mass_bias = ca.Function("mass_bias", [q, qd, m_p], ca.cse([ca.densify(mass), ca.substitute(tau, qdd, zero)]))
    id_state = ca.Function("id_state_jacobian", [q, qd, qdd, m_p], ca.cse([ca.densify(d_state)]))
    Q, QD, U = (ca.MX.sym(s, n) for s in ("q", "qd", "u"))
    M_P = ca.MX.sym("payload_kg")
    M, h = mass_bias(Q, QD, M_P)
    m_inv = ca.solve(M, ca.MX.eye(n), "qr")
    d_x = id_state(Q, QD, m_inv @ (U - h), M_P)
    A = ca.vertcat(ca.horzcat(ca.MX.zeros(n, n), ca.MX.eye(n)), -m_inv @ d_x)
    B = ca.vertcat(ca.MX.zeros(n, n), m_inv)
    return ca.Function("linearization", [Q, QD, U, M_P], [ca.densify(A), ca.densify(B)],
                       ["q", "qd", "u", "payload_kg"], ["A", "B"])  # dense: the fast path's buffer writes all


COMPILE_FLAGS = ("-O1", "-fPIC", "-shared")


def compiled(fn: ca.Function, cache_dir: str | None = None) -> ca.Function:
    """``fn`` compiled to C with gcc and loaded (``ca.external``), cached on disk by a hash of the
    serialised function, the flags and the CasADi version (``$PURPOSE_CACHE_DIR`` or
    ``~/.cache/purpose``, like the planner's compiled solvers): seconds once per machine, then a
    load of a few ms. Returns ``fn`` itself if compiling fails (no compiler): same results."""
    digest = hashlib.sha256()
    for part in (ca.CasadiMeta.version(), " ".join(COMPILE_FLAGS), fn.serialize()):
        digest.update(part.encode())
    folder = Path(cache_dir or os.environ.get("PURPOSE_CACHE_DIR") or Path.home() / ".cache" / "purpose")
    lib = folder / f"{fn.name()}-{digest.hexdigest()[:20]}.so"
    try:
        if not lib.exists():
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(prefix="purpose-cc-") as work:
                src = Path(work) / f"{fn.name()}.c"
                gen = ca.CodeGenerator(src.name, {"with_header": False})
                gen.add(fn)
                gen.generate(f"{work}/")
                tmp_lib = lib.with_name(f"{lib.name}.{os.getpid()}.part")
                subprocess.run(["gcc", *COMPILE_FLAGS, str(src), "-o", str(tmp_lib)], check=True,
                               capture_output=True, timeout=600)
                tmp_lib.replace(lib)  # atomic: a concurrent process never loads half a file
        return ca.external(fn.name(), str(lib))
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return fn


@lru_cache(maxsize=4)
def fast_linearization_function(robot: Robot | UrdfArm = REFERENCE_ROBOT) -> ca.Function:
    """:func:`linearization_function` compiled to C (the same expression graph: equal results);
    a UrdfArm's RNEA form uncompiled (0.16 s per 1500 Panda points, no gcc; see above)."""
    fn = linearization_function(robot)
    if isinstance(robot, UrdfArm):
        return fn
    args = fn.sx_in()
    dense = ca.Function("linearization_dense", args, [ca.densify(v) for v in fn.call(args)],
                        fn.name_in(), fn.name_out())  # dense outputs: the buffer writes every entry
    return compiled(dense)


@lru_cache(maxsize=8)
def riccati_step_function(q_diag: tuple[float, ...], r_diag: tuple[float, ...]) -> ca.Function:
    """One Riccati step ``(P_next (6, 6), A (6, 6), B (6, 3)) -> (P, K)`` for diagonal Q and R
    (SX), the same arithmetic as :func:`riccati_backward` (3x3 solve by cofactors)."""
    n, m = len(q_diag), len(r_diag)
    P = ca.SX.sym("P", n, n)
    A = ca.SX.sym("A", n, n)
    B = ca.SX.sym("B", n, m)
    BtP = B.T @ P
    S = ca.DM(np.diag(r_diag)) + BtP @ B
    if m == 3:
        a, b, c, d, e, f, g, h, i = (S[r, col] for r in range(3) for col in range(3))
        c00, c10, c20 = e * i - f * h, f * g - d * i, d * h - e * g
        det = a * c00 + b * c10 + c * c20
        inv = ca.vertcat(ca.horzcat(c00, c * h - b * i, b * f - c * e),
                         ca.horzcat(c10, a * i - c * g, c * d - a * f),
                         ca.horzcat(c20, b * g - a * h, a * e - b * d)) / det
        K = inv @ (BtP @ A)
    else:
        K = ca.solve(S, BtP @ A)
    Pk = ca.DM(np.diag(q_diag)) + A.T @ P @ (A - B @ K)
    Pk = 0.5 * (Pk + Pk.T)
    Pk, K = ca.cse([Pk, K])
    return ca.Function("riccati_step", [P, A, B], [Pk, K], ["P_next", "A", "B"], ["P", "K"])


RICCATI_CHUNK = 16  # steps unrolled in one compiled function (28 k instructions, ~5 s of gcc once)


def riccati_chunk_steps(n_state: int) -> int:
    """Steps per compiled chunk: ``RICCATI_CHUNK`` for the 3-joint arm's 6 states, fewer as a
    step's instructions grow (~n^3) so a chunk stays near 28 k instructions (a 16-step chunk for
    the 7-joint Panda took 2.5 min of gcc)."""
    return max(1, RICCATI_CHUNK * 216 // n_state**3)


@lru_cache(maxsize=8)
def riccati_chunk_function(q_diag: tuple[float, ...], r_diag: tuple[float, ...],
                           steps: int = RICCATI_CHUNK) -> ca.Function:
    """``steps`` Riccati steps unrolled and compiled: ``(P_next (n, n), A (n, n steps),
    B (n, m steps)) -> (P (n, n), K (m, n steps))``, the blocks in backward order."""
    step = riccati_step_function(q_diag, r_diag)
    n, m = len(q_diag), len(r_diag)
    P = ca.SX.sym("P_next", n, n)
    A = ca.SX.sym("A", n, n * steps)
    B = ca.SX.sym("B", n, m * steps)
    Pk, Ks = P, []
    for j in range(steps):
        Pk, K = step(Pk, A[:, n * j:n * (j + 1)], B[:, m * j:m * (j + 1)])
        Ks.append(K)
    fn = ca.Function(f"riccati_chunk{steps}", [P, A, B], [Pk, ca.horzcat(*Ks)])
    return compiled(fn)


def riccati_backward_fast(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
                          Qf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`riccati_backward` compiled (diagonal Q and R): ``RICCATI_CHUNK`` steps per call of
    :func:`riccati_chunk_function`, the remainder by the numpy steps.

    Returns:
        K: (N, m, n) gains; P: (1, n, n) the cost-to-go at step 0 only (the recursion's
        intermediate P are not kept).

    Raises:
        GainComputationError: a non-finite matrix appeared; ValueError: Q or R not diagonal.
    """
    if np.count_nonzero(Q - np.diag(np.diag(Q))) or np.count_nonzero(R - np.diag(np.diag(R))):
        raise ValueError("riccati_backward_fast needs diagonal Q and R")
    N, n, _ = A.shape
    m = B.shape[2]
    c = riccati_chunk_steps(n)
    rest = N % c  # the last steps in time, done first (backwards) by the numpy pass
    K = np.empty((N, m, n))
    Pk = np.asarray(Qf, dtype=float)
    if rest:
        K[N - rest:], P_rest = riccati_backward(A[N - rest:], B[N - rest:], Q, R, Pk)
        Pk = P_rest[0]
    n_chunks = (N - rest) // c
    if n_chunks:
        fn = riccati_chunk_function(tuple(float(v) for v in np.diag(Q)), tuple(float(v) for v in np.diag(R)), c)
        buf, run = fn.buffer()
        # CasADi is column-major: a C-contiguous (steps n, n) array of the transposed blocks is its
        # (n, n steps) matrix of blocks A_k side by side; the steps in backward order
        At = np.ascontiguousarray(A[N - rest - 1::-1].transpose(0, 2, 1)) if N - rest else A[:0]
        Bt = np.ascontiguousarray(B[N - rest - 1::-1].transpose(0, 2, 1)) if N - rest else B[:0]
        Kt = np.empty((N - rest, n, m))  # transposed gains, backward order
        P_in = np.array(Pk, dtype=float, order="F")
        P_out = np.empty((n, n), order="F")
        for j in range(n_chunks):
            a_j = At[j * c:(j + 1) * c]
            b_j = Bt[j * c:(j + 1) * c]
            k_j = Kt[j * c:(j + 1) * c]
            _bind(buf.set_arg, 0, P_in.T)  # (the F-ordered array's transpose is C-contiguous)
            _bind(buf.set_arg, 1, a_j)
            _bind(buf.set_arg, 2, b_j)
            _bind(buf.set_res, 0, P_out.T)
            _bind(buf.set_res, 1, k_j)
            run()
            P_in, P_out = P_out, P_in
        K[:N - rest] = Kt[::-1].transpose(0, 2, 1)
        Pk = np.array(P_in)
    P0 = Pk[None]
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(P0))):
        raise GainComputationError("the Riccati pass produced non-finite gains")
    return K, P0


def linearize(q: np.ndarray, qd: np.ndarray, u: np.ndarray, payload_kg: float,
              robot: Robot | UrdfArm = REFERENCE_ROBOT, fast: bool = False,
              external_force_n: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Continuous Jacobians along n points: q, qd, u (n, 3) -> A_c (n, 6, 6), B_c (n, 6, 3)
    (``fast``: the compiled function, same expression graph). ``external_force_n``: a constant
    force F on the EE (a planar ``Robot``), the model M qdd + h = u + J(q)' F: the Jacobians at
    u + J' F, and M^-1 d(J' F)/dq added to A's position columns (B = [0; M^-1])."""
    if external_force_n is not None:
        if isinstance(robot, UrdfArm):
            raise ValueError("an external force in the linearisation needs a planar Robot")
        tau_f, dtau_f = force_torques(q, np.asarray(external_force_n, dtype=float), robot)
        A, B = linearize(q, qd, u + tau_f, payload_kg, robot, fast)
        nj = q.shape[1]
        A = np.array(A)
        A[:, nj:, :nj] += B[:, nj:, :] @ dtau_f
        return A, B
    n = q.shape[0]
    if fast:
        return _linearize_buffered(q, qd, u, payload_kg, robot)
    fn = linearization_function(robot).map(n)
    A, B = fn(q.T, qd.T, u.T, payload_kg)
    nu = q.shape[1]
    A = np.asarray(A).reshape(2 * nu, n, 2 * nu).transpose(1, 0, 2)
    B = np.asarray(B).reshape(2 * nu, n, nu).transpose(1, 0, 2)
    return A, B


def _bind(setter: Any, i: int, array: np.ndarray) -> None:
    """``FunctionBuffer.set_arg/set_res(i, memoryview(array))`` (CasADi's stubs do not know it)."""
    setter(i, memoryview(array))  # type: ignore[arg-type]


def _linearize_buffered(q: np.ndarray, qd: np.ndarray, u: np.ndarray, payload_kg: float,
                        robot: Robot | UrdfArm) -> tuple[np.ndarray, np.ndarray]:
    """The compiled linearisation evaluated straight into numpy arrays (no DM conversions)."""
    n = q.shape[0]
    buf, run = fast_linearization_function(robot).map(n, [False, False, False, True], [False, False]).buffer()
    # column-major (3, n) is the C-contiguous (n, 3); the outputs (6, 6 n) are (n, 6, 6) blocks transposed
    args = [np.ascontiguousarray(v, dtype=float) for v in (q, qd, u)] + [np.array([float(payload_kg)])]
    nu = q.shape[1]
    A_t = np.empty((n, 2 * nu, 2 * nu))
    B_t = np.empty((n, nu, 2 * nu))
    for i, a in enumerate(args):
        _bind(buf.set_arg, i, a)
    _bind(buf.set_res, 0, A_t)
    _bind(buf.set_res, 1, B_t)
    run()
    return A_t.transpose(0, 2, 1), B_t.transpose(0, 2, 1)


def discretize(A_c: np.ndarray, B_c: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation, batched: A_c (..., n, n), B_c (..., n, m)."""
    n = A_c.shape[-1]
    m = B_c.shape[-1]
    batch = A_c.shape[:-2]
    big = np.zeros((*batch, n + m, n + m))
    big[..., :n, :n] = A_c * dt_s
    big[..., :n, n:] = B_c * dt_s
    # Scaling and squaring with a 6th-order Taylor series (batched matmuls; a batched
    # scipy expm is 10-100x slower): exact to machine precision once the norm is <= 1/8.
    norm = float(np.max(np.abs(big).sum(axis=-1))) if big.size else 0.0
    squarings = max(0, int(np.ceil(np.log2(norm / 0.125)))) if norm > 0.125 else 0
    big = big / 2.0**squarings
    E = np.broadcast_to(np.eye(n + m), big.shape).copy()
    term = E.copy()
    for i in range(1, 7):
        term = term @ big / i
        E += term
    for _ in range(squarings):
        E = E @ E
    return E[..., :n, :n], E[..., :n, n:]


# ---------------------------------------------------------------------------------- Riccati
def riccati_backward(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
                     Qf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon discrete Riccati pass over N steps.

    Args:
        A: (N, n, n) and B: (N, n, m) discrete dynamics of each step.
        Q: (n, n) stage state cost, R: (m, m) input cost, Qf: (n, n) final cost.

    Returns:
        K: (N, m, n) gains, ``du_k = -K_k dx_k``; P: (N + 1, n, n) cost-to-go matrices.

    Raises:
        GainComputationError: a non-finite matrix appeared.
    """
    N, n, _ = A.shape
    m = B.shape[2]
    K = np.empty((N, m, n))
    P = np.empty((N + 1, n, n))
    P[N] = Qf
    Pk = np.asarray(Qf, dtype=float)
    AT = np.ascontiguousarray(A.transpose(0, 2, 1))
    BT = np.ascontiguousarray(B.transpose(0, 2, 1))
    solve = _solve3 if m == 3 else np.linalg.solve
    for k in range(N - 1, -1, -1):
        BtP = BT[k] @ Pk
        Kk = solve(R + BtP @ B[k], BtP @ A[k])
        Pk = Q + AT[k] @ Pk @ (A[k] - B[k] @ Kk)
        Pk = 0.5 * (Pk + Pk.T)
        K[k] = Kk
        P[k] = Pk
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(P))):
        raise GainComputationError("the Riccati pass produced non-finite gains")
    return K, P


def _solve3(S: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """S^-1 rhs for a 3x3 S by cofactors (2x faster than np.linalg.solve at this size)."""
    (a, b, c), (d, e, f), (g, h, i) = S.tolist()
    c00, c10, c20 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c00 + b * c10 + c * c20
    if det == 0.0 or not np.isfinite(det):
        raise GainComputationError("singular input-cost matrix R + B' P B in the Riccati pass")
    inv = np.array([[c00, c * h - b * i, b * f - c * e],
                    [c10, a * i - c * g, c * d - a * f],
                    [c20, b * g - a * h, a * e - b * d]]) / det
    return inv @ rhs


def dare_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR: (K (m, n), P (n, n)) with ``du = -K dx``.

    Raises:
        GainComputationError: the DARE has no stabilising solution.
    """
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise GainComputationError(f"the DARE at the hold point has no stabilising solution: {exc}") from exc
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


HOLD_CACHE_SIZE = 16
_hold_cache: dict[tuple[Any, ...], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
hold_cache_stats = {"hits": 0, "misses": 0}


def hold_lqr(x_hold: np.ndarray, u_hold: np.ndarray, payload_kg: float, robot: Robot | UrdfArm, dt_s: float,
             Q: np.ndarray, R: np.ndarray, external_force_n: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A_d, B_d, K, P) of the hold point: its discrete model and infinite-horizon LQR, cached on
    the exact hold point, payload, period, weights and external force. Re-planned segments of a
    task end at the same pose, and the DARE and the hold's linearisation were ~15 ms of every
    segment's gains (the fixed part that dominates short segments)."""
    f_key = b"" if external_force_n is None else np.asarray(external_force_n, dtype=float).tobytes()
    key = (robot, x_hold.tobytes(), u_hold.tobytes(), float(payload_kg), float(dt_s), Q.tobytes(), R.tobytes(), f_key)
    hit = _hold_cache.get(key)
    if hit is not None:
        hold_cache_stats["hits"] += 1
        return hit[0], hit[1], hit[2].copy(), hit[3].copy()
    hold_cache_stats["misses"] += 1
    nq = x_hold.shape[0] // 2
    Ah_c, Bh_c = linearize(x_hold[None, :nq], x_hold[None, nq:], u_hold[None], payload_kg, robot,
                           external_force_n=external_force_n)
    Ah, Bh = discretize(Ah_c[0], Bh_c[0], dt_s)
    K, P = dare_gain(Ah, Bh, Q, R)
    if len(_hold_cache) >= HOLD_CACHE_SIZE:
        _hold_cache.pop(next(iter(_hold_cache)))
    _hold_cache[key] = (Ah, Bh, K, P)
    return Ah, Bh, K, P


def hold_point(ref: Reference, payload_kg: float, robot: Robot | UrdfArm = REFERENCE_ROBOT,
               external_force_n: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(x_hold (6,), u_hold (3,)): final position at rest and its static torque, Nm: gravity's,
    less J' F under an external force F on the EE."""
    q_f = ref.q[-1].copy()
    zero = np.zeros_like(q_f)
    u = arm_dynamics(robot).tau(q_f, zero, zero, payload_kg)
    if external_force_n is not None:
        u = u - force_torques(q_f[None], np.asarray(external_force_n, dtype=float), robot)[0][0]
    return np.r_[q_f, zero], u


def force_torques(q: np.ndarray, force_n: np.ndarray, robot: Robot | UrdfArm = REFERENCE_ROBOT
                  ) -> tuple[np.ndarray, np.ndarray]:
    """J(q)' F of a planar arm at n poses q (n, J) and its derivative d(J' F)/dq (n, J, J).

    With the absolute link angles phi_k = q_1 + ... + q_k and p = sum_k L_k (sin phi_k, -cos phi_k):
    (J' F)_i = sum_{k >= i} L_k (cos phi_k, sin phi_k).F and d(J' F)_i/dq_j =
    sum_{k >= max(i, j)} L_k (-sin phi_k, cos phi_k).F."""
    if isinstance(robot, UrdfArm):
        raise ValueError("force_torques needs a planar Robot")
    lengths = np.asarray(robot.lengths_m, dtype=float)
    phi = np.cumsum(np.asarray(q, dtype=float), axis=1)
    fx, fy = float(force_n[0]), float(force_n[1])
    along = lengths * (np.cos(phi) * fx + np.sin(phi) * fy)
    across = lengths * (-np.sin(phi) * fx + np.cos(phi) * fy)
    tau = np.cumsum(along[:, ::-1], axis=1)[:, ::-1]
    tail = np.cumsum(across[:, ::-1], axis=1)[:, ::-1]
    nj = q.shape[1]
    ij = np.maximum.outer(np.arange(nj), np.arange(nj))
    return tau, tail[:, ij]


def planned_external_force(ref: Reference, payload_kg: float,
                           robot: Robot | UrdfArm = REFERENCE_ROBOT) -> np.ndarray | None:
    """The constant force on the EE (N, (2,)) a reference was planned against, or None (module
    docstring, 6): it ends at rest, and the model's inverse dynamics less the feedforward along
    it, at ``PLANNED_FORCE_SAMPLES`` points, is J(q)' F for one F (least squares; residual RMS
    within ``PLANNED_FORCE_FIT_NM`` + ``PLANNED_FORCE_FIT_REL`` of the imbalance's) with joint
    torques of at least ``PLANNED_FORCE_MIN_NM``. A planar ``Robot`` only (None otherwise).
    Costs ~1-2 ms (one mapped inverse dynamics)."""
    if isinstance(robot, UrdfArm) or ref.n_points < 2:
        return None
    if float(np.abs(ref.qd[-1]).max()) > PLANNED_FORCE_REST_RAD_S:
        return None
    idx = np.unique(np.linspace(0, ref.n_points - 1, PLANNED_FORCE_SAMPLES).round().astype(int))
    tau = np.asarray(_inverse_dynamics_map(robot, len(idx))(ref.q[idx].T, ref.qd[idx].T, ref.qdd[idx].T,
                                                             payload_kg)).T
    imbalance = tau - ref.u_ff[idx]                      # what the plan expects the world to add
    jt = np.stack([force_torques(ref.q[idx], e, robot)[0] for e in np.eye(2)], axis=2)   # (n, J, 2): J'
    force, *_ = np.linalg.lstsq(jt.reshape(-1, 2), imbalance.ravel(), rcond=None)
    explained = jt @ force
    if float(np.abs(explained).max()) < PLANNED_FORCE_MIN_NM:
        return None    # (a gravity-only plan: the fit of its collocation error)
    rms_fit = float(np.sqrt(np.mean((explained - imbalance) ** 2)))
    if rms_fit > PLANNED_FORCE_FIT_NM + PLANNED_FORCE_FIT_REL * float(np.sqrt(np.mean(imbalance**2))):
        return None
    return np.asarray(force, dtype=float)


@lru_cache(maxsize=8)
def _inverse_dynamics_map(robot: Robot, n: int) -> ca.Function:
    return arm_dynamics(robot).inverse_dynamics.map(n)


def compute_gains(ref: Reference, payload_kg: float, options: LqrOptions = LqrOptions(),
                  robot: Robot | UrdfArm = REFERENCE_ROBOT, method: str = "fast",
                  external_force_n: np.ndarray | None = None, infer_force: bool = True) -> GainSchedule:
    """TV-LQR schedule along ``ref`` (resampled to ``options.dt_s`` if it is not on that grid).

    Args:
        ref: the reference; its grid ``t_k = k dt`` defines the steps (N = n_points - 1).
        payload_kg: nominal payload of the model, kg.
        options: weights and period.
        robot: geometry.
        method: "fast" (compiled linearisation and Riccati recursion, module docstring) or
            "reference" (the numpy recursion); equal to round-off.
        external_force_n: a constant force on the EE in the model (N); None: the one the reference
            was planned against (:func:`planned_external_force`) if ``infer_force``, else none.

    Raises:
        GainComputationError: the Riccati pass or the hold DARE failed.
    """
    if method not in ("fast", "reference"):
        raise ValueError(f"method must be 'fast' or 'reference', got {method!r}")
    fast = method == "fast"
    t0 = time.perf_counter()
    dt = options.dt_s
    grid = ref if _on_grid(ref.t_s, dt) else ref.resample(dt)
    force = external_force_n
    if force is None and infer_force:
        force = planned_external_force(grid, payload_kg, robot)
    A_c, B_c = linearize(grid.q, grid.qd, grid.u_ff, payload_kg, robot, fast=fast, external_force_n=force)
    A_d, B_d = discretize(A_c[:-1], B_c[:-1], dt)
    x_hold, u_hold = hold_point(grid, payload_kg, robot, force)
    Q, R = options.Q, options.R
    Ah, Bh, K_hold, P_hold = hold_lqr(x_hold, u_hold, payload_kg, robot, dt, Q, R, force)
    Qf = options.Qf()
    # one compiled step per call (14 states and more: riccati_chunk_steps) is slower than the numpy
    # steps (Panda, 757 steps: 0.75 vs 0.33 s for the whole schedule) and costs a gcc run of its own
    riccati = riccati_backward_fast if fast and riccati_chunk_steps(A_d.shape[1]) > 1 else riccati_backward
    K, _ = riccati(A_d, B_d, Q, R, P_hold if Qf is None else Qf)
    return GainSchedule(dt_s=dt, k_lqr=K, k_hold_lqr=K_hold, x_hold=x_hold, u_hold=u_hold,
                        payload_kg=float(payload_kg), compute_time_s=time.perf_counter() - t0,
                        a_d=np.ascontiguousarray(np.concatenate([A_d, Ah[None]])),
                        b_d=np.ascontiguousarray(np.concatenate([B_d, Bh[None]])))


@dataclass(frozen=True)
class GainReuse:
    """When a re-planned segment takes its gains from an earlier segment's schedule
    (:func:`reuse_gains`): the two references agree within these at the same times, and end within
    ``end_s`` of each other at the same pose (to ``hold_q_rad``). A gain depends on the reference
    through the linearisation only. Measured (2026-12-24, the strong lift re-planned every 0.05 s
    from a state 3 mrad off, each segment against the one before: 0.6-21 mrad, 0.007-0.19 rad/s
    and 0.05-1.2 Nm apart), the gains taken from the one before differ from those computed by at
    most 0.34 % of the largest gain (the discrete model 1.3 %); tests/test_control_gain_reuse.py."""

    q_rad: float = 0.02
    qd_rad_s: float = 0.2
    u_nm: float = 1.5
    end_s: float = 5e-3
    hold_q_rad: float = 1e-6


def reference_gap(base_ref: Reference, ref: Reference, dt_s: float) -> tuple[int, np.ndarray] | None:
    """How far ``ref`` (on the control grid, from its ``start_stamp_s``) is from ``base_ref`` at the
    same times: (its first step in ``base_ref``, [max |dq|, max |dqd|, max |du|, |end - end|, max
    |q_end - q_end|]); None if it starts before ``base_ref`` or after its end."""
    if ref.n_points < 2 or base_ref.start_stamp_s <= 0.0:
        return None
    k0 = int(round((ref.start_stamp_s - base_ref.start_stamp_s) / dt_s))
    if k0 < 0 or k0 >= base_ref.n_points - 1:
        return None
    m = min(ref.n_points, base_ref.n_points - k0)      # rows of both
    gap = [float(np.abs(a[:m] - b[k0:k0 + m]).max()) for a, b in
           ((ref.q, base_ref.q), (ref.qd, base_ref.qd), (ref.u_ff, base_ref.u_ff))]
    end = abs(ref.start_stamp_s + float(ref.t_s[-1]) - base_ref.start_stamp_s - float(base_ref.t_s[-1]))
    return k0, np.array([*gap, end, float(np.abs(ref.q[-1] - base_ref.q[-1]).max())])


def gap_fraction(gap: np.ndarray, limits: GainReuse) -> float:
    """The largest of a :func:`reference_gap` over its limit (<= 1: reusable)."""
    return float(np.max(gap / np.array([limits.q_rad, limits.qd_rad_s, limits.u_nm, limits.end_s,
                                        limits.hold_q_rad])))


def reuse_gains(base_ref: Reference, base: GainSchedule, ref: Reference, limits: GainReuse = GainReuse()
                ) -> GainSchedule | None:
    """The schedule of ``ref`` (a re-planned segment, on the control grid, starting at its
    ``start_stamp_s`` inside ``base_ref``, the segment ``base`` was computed for) taken from
    ``base``: its steps from the same time on (the nearest step: splices are not on the 1 ms grid),
    the hold gain past its end; None where the references differ by more than ``limits`` (then
    compute them: :func:`compute_gains`). ~0.1 ms instead of ~4 ms per second of segment: the
    linearisation, discretisation and Riccati pass are the base's."""
    t0 = time.perf_counter()
    dt = base.dt_s
    found = reference_gap(base_ref, ref, dt)
    if base.a_d is None or base.b_d is None or found is None or gap_fraction(found[1], limits) > 1.0:
        return None
    k0 = found[0]
    n_new, n_base = ref.n_points - 1, base.n_steps
    idx = np.minimum(k0 + np.arange(n_new), n_base)     # past the base's end: its hold row
    k_all = np.concatenate([base.k_lqr, base.k_hold_lqr[None]])
    return GainSchedule(dt_s=dt, k_lqr=k_all[idx], k_hold_lqr=base.k_hold_lqr, x_hold=base.x_hold,
                        u_hold=base.u_hold, payload_kg=base.payload_kg, compute_time_s=time.perf_counter() - t0,
                        a_d=np.ascontiguousarray(base.a_d[np.r_[idx, n_base]]),
                        b_d=np.ascontiguousarray(base.b_d[np.r_[idx, n_base]]), reused=True)


def _on_grid(t_s: np.ndarray, dt_s: float) -> bool:
    k = np.arange(t_s.shape[0]) * dt_s
    return bool(np.allclose(t_s[:-1], k[:-1], atol=1e-9) and t_s[-1] > k[-2] + 1e-12
                and t_s[-1] <= k[-1] + 1e-9)
