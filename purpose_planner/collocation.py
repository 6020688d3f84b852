"""Direct collocation of the task-specific trajectory optimisation (seed eqs. 5-8).

Transcription: ``grid`` intervals of equal length h = T / grid over the free duration
T = tF - t0 (the dynamics are time invariant, so t0 = 0 loses nothing); the fast task adds a
braking phase after its release, ``options.brake_grid`` intervals over a free duration of its
own. In each interval the state x = [q, qd] is a polynomial of degree ``d`` through the knot and
``d`` Legendre points (orthogonal collocation); the torque is linear between the knots (a
first-order hold, ``options.torque_interpolation = "linear"``, continuous in time) or constant
per interval ("constant"). At every collocation point:

    qd_poly'(t) = qd                                   (kinematics)
    M(q) qd_poly'(t) + C(q, qd) qd + g(q) = u(t)       (eq. 4, implicit: no inverse of M)

The left side is evaluated by recursive Newton-Euler (``purpose_robot.model.rnea``). With
``external_force=True`` (a request's nonzero ``external_force_n``; issue 14's pull) the right
side is ``u(t) + J(q)' F_ext``, F_ext a constant force on the EE over the plan (D more
parameters, the last ones), and the hand-over costs aim at the hold under it, g(q) - J(q)' F_ext.
Off (the default) the NLP is the one of before, bit for bit (its hashes are pinned in
tests/test_planner_any_robot.py): the force is a switch of the problem structure, not a
parameter that is zero, so the compiled default solvers keep their cache keys.

The implicit form keeps every constraint a short polynomial of sin/cos terms, so the exact
derivatives are cheap and sparse. Joint range and speed limits hold on the whole interval, not
only at points: the state polynomial lies in the convex hull of its Bernstein coefficients, so
bounding the d - 1 interior coefficients (linear in the point values; the end ones are the
knots) bounds the polynomial everywhere. The continuous torque bounds the knots (so every
interval). The actuator envelope (``purpose_robot.envelope``: |u + B qdd + c w| <= b per joint,
for c the viscous friction and viscous plus back-EMF slope, w = qd + u'/k the motor speed)
holds on the whole interval the same way: u + B qdd + c w is a polynomial of degree d, fixed
by its values at the knot and the d points, and all d + 1 of its Bernstein coefficients are
bounded (``options.envelope_margin`` below the envelope).

Costs: R_t T plus, per interval, the exact integral of u'R_u u (linear torque: h/3 (u0'R u0 +
u0'R u1 + u1'R u1)) and the pose term ("request pose on demand") evaluated at the interval's
grid point (knot) with the knot's torque, h R_p(x_k, u_k) / G(x_k), the rectangle rule on the
paper's grid:

    strong  R_pf ubar'ubar / beta(x, v_f)               v_f: gravity + external force
    fast    R_pv qdbar'qdbar / alpha(x, v_m)            v_m: this knot -> next knot
    blend   both, with the relative radii alpha_bar, beta_bar (workspace.RadiusNormaliser),
            the neighbourhood maximum taken at each grid point (knot) as in the paper

The fast task's R_v / (pd'pd) and its 45 deg condition act at the release knot (the end of
the throw phase); its braking intervals carry the torque cost only.

Options of the paper's discussion (issue 16; docs/planner.md): ``direction="toward_target"``
points v_m from the knot's EE to the target (the fast task: its release direction), coupling no
knots; ``magnitude=True`` weights each knot's pose terms by the required force (|m a_EE - load| /
|load|) and speed (|pd| / 1 m/s); ``phases`` (:class:`PhaseSpec`) makes one NLP of stages with
their own pose terms, weights, durations and end conditions (via, rest, release), sharing the
boundary knots. With linear torque,
``options.end_torque_weight`` |ubar_0 - g(q_0)/u_max|^2 (and the same at the end of plans that
end at rest) hands the torque over from and to the hold without a step.

The pose terms are weights that steer the pose, not a physical quantity. Integrated at the d
collocation points instead (measured, reference tasks, constant torque): strong and fast end at
the same plans (2.961 s; 1.387 vs 1.386 s), blend at another of its many local optima, and the
blend solve takes 1.5x as long (d pose and normaliser evaluations per interval instead of one).
``options.pose_quadrature = "collocation"`` (off by default) integrates them so: Gauss weights at
the d Legendre points, the torque interpolated, v_m the direction of the EE velocity (h J qd, the
same regulariser); the knot rule is exploited between knots on blend (its default plan's pose
terms integrated on the interpolant are 23 % above the NLP's sum; docs/planner.md, "Plans near
the optimum").

``options.free_intervals = (s_min, s_max)`` (off by default: the NLP of before, bit for bit) frees
the interval lengths: h_k = (T_p / N_p) s_k, the scale s_k one more control of stage k in
[s_min, s_max] and its running sum sigma_k one more state, fixed to 0 at the start and to the
intervals so far at each phase's end (so sum s_k = N_p and the phase still lasts T_p). w then
ends with S (N,) and Sigma (N + 1,).

The solvers see the NLP stage by stage (see ``build_transcription``), the layout fatrop's
Riccati-based linear algebra exploits; the planner works in the layout below and converts at
the solver boundary (``Transcription.to_nlp`` / ``from_nlp``).

Decision vector ``w`` (all scaled ~1): [T_1..T_P (one per phase), X (N+1, 2n), Xc (N, d, 2n),
Ubar (N+1, n) linear / (N, n) constant] with Ubar = u / u_max, N all intervals and n the robot's
joints (3 for the reference arm).
"""

from __future__ import annotations

import gzip
import hashlib
import math
import os
import tempfile
import time
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from purpose_planner import manipulability as mp
from purpose_planner.arm import Arm, is_spatial, planner_model, task_dims
from purpose_planner.tasks import PlannerOptions
from purpose_planner.workspace import radius_normaliser, radius_normaliser_3d
from purpose_robot.envelope import envelope_rows, slope_nm_s

QP_MAX_ITER = 100       # HPIPM iterations per QP of the SQP pass
WARM_MU_INIT = 1e-4     # fatrop warm start: initial barrier parameter ...
WARM_BOUND_PUSH = 1e-2  # ... and how far the start is pushed inside the bounds
# "fatrop_refine_mu": a refinement that stalls from the warm barrier, again from a larger one
# (measured, blend on grid 40 at degree 3 from the default plan: mu 1e-4 failed after 176
# iterations, 1e-2 converged in 47; strong and fast converge faster from 1e-4: docs/planner.md)
REFINE_RETRY_MU_INIT = 1e-2
# The retries of a failed cold fatrop pass, in order (planner.FATROP_RETRIES): the start pushed
# further inside its bounds, then a large initial barrier (docs/planner.md, "Fine grids").
FATROP_RETRY_OPTIONS: dict[str, dict[str, float]] = {
    "fatrop_push": {"bound_push": 0.1, "bound_frac": 0.1},
    "fatrop_mu1": {"mu_init": 1.0},
}
JIT_FLAGS = ("-O1",)     # -O1: 4-5x faster than CasADi's virtual machine; -O2 compiles far longer
POSE_QUADRATURES = ("knot", "collocation")
OBJECTIVE_SCALE = 1e-3  # the Table I costs are O(1e4); IPOPT converges better near O(10)
N_PARAM = 2 + 1 + 2 + 7  # the reference arm's: target (2), payload (1), force direction (2), weights (7)
N_RELEASE_PARAM = 9      # a spatial arm's fast task: release direction r (3), two unit normals of it (3 + 3)


def n_base_param(n_joints: int = 3, dims: int = 2) -> int:
    """Parameters of a task transcription before the optional ones: target (dims), payload,
    force direction (dims), R_t, R_u (n_joints), R_v, R_pf, R_pv (N_PARAM for the reference arm)."""
    return 2 * dims + 5 + n_joints
TORQUE_INTERPOLATIONS = ("linear", "constant")
FORCE_MARGINS = (None, "end", "path")   # where the disturbance margin holds (None: off)
# Motion direction v_m of the velocity pose term (the paper's discussion): "next_point", from the
# knot to the next (the paper's, couples neighbouring knots), or "toward_target", from the knot's
# EE straight to the target (the fast task, without a target: along its release direction).
DIRECTION_MODES = ("next_point", "toward_target")
# A phases transcription's parameters: payload, force direction (2), load force (2), then
# phase_npar(n, D) per phase: R_t, R_u (n), R_v, R_pf, R_pv, target (D), release direction (a
# planar arm: 2; a spatial one: r and two unit normals of it, 3 + 3 + 3), speed (PHASE_NPAR = 12
# for the reference arm's 3 joints in 2-D). Before them phase_par0(D): payload, force direction
# (D), load (D) (PHASE_PAR0 = 5 in 2-D).
PHASE_PAR0 = 5


def phase_par0(dims: int = 2) -> int:
    """A phases transcription's parameters before the phases' (payload, force direction, load)."""
    return 1 + 2 * dims


def phase_release_npar(dims: int = 2) -> int:
    """A phase's release-direction parameters: (cos, sin) planar, r, n1, n2 spatial."""
    return 2 if dims == 2 else N_RELEASE_PARAM


def phase_npar(n_joints: int = 3, dims: int = 2) -> int:
    """A phases transcription's parameters per phase for an arm of ``n_joints`` joints in ``dims``-D."""
    return 5 + n_joints + dims + phase_release_npar(dims)


PHASE_NPAR = phase_npar(3)
PHASE_KINDS = ("strong", "fast", "blend", "brake")
PHASE_ENDS = ("rest", "via", "release", "stop")
MAGNITUDE_SPEED_MPS = 1.0   # the velocity pose term's magnitude weight is |pd| / this


@dataclass(frozen=True)
class PhaseSpec:
    """The structure of one phase of a multi-phase transcription (``purpose_planner.phases``
    makes them from a request's ``phases``).

    kind: the pose terms of its intervals ("strong", "fast", "blend"; "brake": torque cost only);
    grid: its intervals; end: its last knot's condition ("rest": the EE at the phase's target at
    rest, "via": at the target at any speed, "release": the EE velocity along the phase's
    release direction, "stop": at rest anywhere, the braking's); release_speed: the release
    speed is given (an equality) instead of maximised; weights_of: the phase whose parameters
    (weights, target) it uses (a braking phase: its release phase's)."""

    kind: str
    grid: int
    end: str
    release_speed: bool = False
    weights_of: int | None = None
# The SQP pass stops at once on a converged interior-point solution: its primal tolerance is
# the planner's acceptance (CONSTRAINT_TOL 1e-5) / 5, not fatrop's scaled 1e-7, which fatrop's
# fast-task solutions miss by 1e-6 (measured: 5 SQP iterations, 0.5 s each, that change nothing).
SQP_TOL_PR = 2e-6


@dataclass
class Transcription:
    """A compiled NLP of one problem structure (task, grid, degree, end condition, torque
    interpolation, braking phase)."""

    task: str
    grid: int                    # all intervals, N = sum(phase_grid)
    degree: int
    fixed_final_pose: bool
    tau: np.ndarray              # (d+1,) collocation points in [0, 1], 0 first
    solvers: dict[str, Any]      # pass name -> ca.nlpsol
    n_w: int
    lbg: np.ndarray
    ubg: np.ndarray
    funcs: dict[str, ca.Function]
    options: PlannerOptions
    nlp: dict[str, Any]
    structure: dict[str, Any]    # stage structure: N, nx, nu, ng per stage, equality per row of g
    order: np.ndarray            # z = w[order]: the solver's stage-wise layout from w
    torque: str = "linear"       # "linear" (first-order hold between knots) or "constant" per interval
    phase_grid: tuple[int, ...] = ()   # intervals per phase: (grid,), fast with braking (grid, brake_grid)
    force_margin: str | None = None    # None, "end" or "path": the margin rows; its square is par[N_PARAM]
    direction: str = "next_point"      # the motion direction of the velocity pose term (DIRECTION_MODES)
    magnitude: bool = False            # pose terms weighted by the required force / speed magnitude
    phases: tuple[PhaseSpec, ...] | None = None   # a request's phases (None: the task's own phases)
    n_joints: int = 3                  # joints of the robot (q has n_joints entries, x = [q, qd] 2 n_joints)
    dims: int = 2                      # task-space dimensions: 2 planar (x, y), 3 spatial (x, y, z)
    external_force: bool = False       # J(q)' F_ext in the dynamics, F_ext the last ``dims`` parameters
    free_intervals: tuple[float, float] | None = None   # (s_min, s_max) of h_k = (T_p / N_p) s_k; None: equal

    def __post_init__(self) -> None:
        if not self.phase_grid:
            self.phase_grid = (self.grid,)

    @property
    def n_phases(self) -> int:
        return len(self.phase_grid)

    @property
    def release_knot(self) -> int | None:
        """Knot index of the fast task's release (the end of the throw phase); None otherwise."""
        if self.phases is not None:
            ends = np.cumsum(self.phase_grid)
            return next((int(ends[i]) for i, ph in enumerate(self.phases) if ph.end == "release"), None)
        return self.phase_grid[0] if self.task == "fast" else None

    @property
    def phase_end_knots(self) -> tuple[int, ...]:
        """Knot index of each phase's end."""
        return tuple(int(k) for k in np.cumsum(self.phase_grid))

    @property
    def n_torque_knots(self) -> int:
        return self.grid + 1 if self.torque == "linear" else self.grid

    def phase_of(self, k: int) -> int:
        """Phase of interval k."""
        return int(np.searchsorted(np.cumsum(self.phase_grid), k, side="right"))

    def knot_times(self, durations: np.ndarray, s: np.ndarray | None = None) -> np.ndarray:
        """(N + 1,) knot times of the phases' durations (equal intervals within each phase, or with
        free intervals the scales ``s`` (N,): h_k = (T_p / N_p) s_k)."""
        t = [np.zeros(1)]
        start = 0.0
        k0 = 0
        for n, T in zip(self.phase_grid, np.atleast_1d(durations), strict=True):
            if s is None:
                t.append(start + np.linspace(0.0, float(T), n + 1)[1:])
            else:
                t.append(start + float(T) / n * np.cumsum(np.asarray(s, dtype=float)[k0:k0 + n]))
            start += float(T)
            k0 += n
        return np.concatenate(t)

    def interval_scales(self, t: np.ndarray) -> np.ndarray:
        """(N,) s_k of knot times ``t`` (N + 1,): each interval over its phase's mean, (T_p / N_p)."""
        h = np.diff(np.asarray(t, dtype=float))
        s, k0 = np.empty(len(h)), 0
        for n in self.phase_grid:
            s[k0:k0 + n] = h[k0:k0 + n] * n / h[k0:k0 + n].sum()
            k0 += n
        return s

    def to_nlp(self, w: np.ndarray) -> np.ndarray:
        """The planner's layout w -> the solver's stage-wise z (the durations copied per stage)."""
        return np.asarray(w, dtype=float)[self.order]

    def bounds_to_nlp(self, lbw: np.ndarray, ubw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box bounds of w in the solver's layout. A variable with copies in z (the durations in
        every stage, a knot torque as the state of its stage and the control of the stage before)
        is bounded on one copy only: bounds active on two copies tied by an equality are linearly
        dependent (unbounded multipliers; fatrop stalls)."""
        lbz, ubz = self.to_nlp(lbw), self.to_nlp(ubw)
        first = np.zeros(len(self.order), dtype=bool)
        seen: set[int] = set()
        for i, j in enumerate(self.order):
            if int(j) not in seen:
                seen.add(int(j))
                first[i] = True
        lbz[~first] = -np.inf
        ubz[~first] = np.inf
        return lbz, ubz

    def from_nlp(self, z: np.ndarray) -> np.ndarray:
        """The solver's z -> w (the durations from the last stage; all copies agree when feasible)."""
        w = np.empty(self.n_w)
        w[self.order] = np.asarray(z, dtype=float).ravel()
        return w

    def solver(self, name: str) -> Any:
        """The compiled solver of pass ``name`` (built on first use, then cached)."""
        if name not in self.solvers:
            self.solvers[name] = make_solver(name, self.nlp, self.options, self.structure)
        return self.solvers[name]

    # --- layout of w ---------------------------------------------------------------
    def index(self) -> dict[str, Any]:
        return _layout(self.grid, self.degree, self.n_phases, self.n_torque_knots, self.n_joints,
                       self.free_intervals is not None)

    def unpack(self, w: np.ndarray) -> dict[str, Any]:
        ix = self.index()
        N, d, n = self.grid, self.degree, self.n_joints
        T = np.asarray(w[ix["T"]:ix["X"]], dtype=float)
        parts = {
            "T": float(T.sum()),
            "durations": T,
            "X": w[ix["X"]:ix["Xc"]].reshape(N + 1, 2 * n),
            "Xc": w[ix["Xc"]:ix["U"]].reshape(N, d, 2 * n),
            "Ubar": w[ix["U"]:ix["U"] + self.n_torque_knots * n].reshape(self.n_torque_knots, n),
        }
        if self.free_intervals is not None:
            parts["s"] = np.asarray(w[ix["S"]:ix["S"] + N], dtype=float)
        return parts

    def pack(self, T: float | np.ndarray, X: np.ndarray, Xc: np.ndarray, Ubar: np.ndarray,
             s: np.ndarray | None = None) -> np.ndarray:
        """w from the phases' durations (a number: one duration for every phase), the knots, the
        collocation values and the torques (n_torque_knots, n_joints); with free intervals also
        their scales ``s`` (N,; None: equal intervals) and their running sums."""
        durations = np.broadcast_to(np.asarray(T, dtype=float).ravel(), (self.n_phases,))
        parts = [durations, np.ravel(X), np.ravel(Xc), np.ravel(Ubar)]
        if self.free_intervals is not None:
            scales = np.ones(self.grid) if s is None else np.asarray(s, dtype=float).ravel()
            parts += [scales, np.concatenate([[0.0], np.cumsum(scales)])]
        return np.concatenate(parts)


def _layout(N: int, d: int, n_phases: int, n_uk: int, n: int = 3, free: bool = False) -> dict[str, int]:
    """Offsets in w; with free intervals (``free``) the scales S (N) and their running sums Sigma
    (N + 1) follow the torques."""
    i_X = n_phases
    i_Xc = i_X + (N + 1) * 2 * n
    i_U = i_Xc + N * d * 2 * n
    i_S = i_U + n_uk * n
    if not free:
        return {"T": 0, "X": i_X, "Xc": i_Xc, "U": i_U, "end": i_S}
    return {"T": 0, "X": i_X, "Xc": i_Xc, "U": i_U, "S": i_S, "Sigma": i_S + N, "end": i_S + 2 * N + 1}


EXPAND = True


@lru_cache(maxsize=16)
def collocation_tables(d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The constants of a degree-d interval, the same to the last bit on every machine.

    Returns (tau (d+1,): 0 and CasADi's Legendre points; C[r, j]: the derivative of Lagrange basis
    r at point j; D_end[r]: basis r at s = 1; the quadrature weights of the d Legendre points on
    [0, 1] (the integrals of their Lagrange basis, i.e. Gauss-Legendre's); the inverse of
    ``bernstein_matrix(tau, d)``: Bernstein coefficients from point values).

    Why in plain Python floats: numpy's LAPACK (inv, the eigenvalues behind ``leggauss``) and its
    BLAS dot products (``poly1d`` products) round differently on different CPUs (OpenBLAS picks
    kernels by CPU: three core types gave three NLP hashes), and these numbers are baked into the
    NLP, whose serialisation keys the compiled-solver cache and the reference arm's pinned hashes.
    Python's float + - * / are IEEE operations in a fixed order, so these tables do not depend on
    the machine."""
    tau = [0.0] + [float(t) for t in ca.collocation_points(d, "legendre")]
    n = d + 1
    # barycentric weights lam_r = 1 / prod_{m != r} (tau_r - tau_m): the well-conditioned forms
    lam = [1.0 / math.prod(tau[r] - tau[m] for m in range(n) if m != r) for r in range(n)]
    C = np.zeros((n, n))
    for j in range(n):
        for r in range(n):
            if r != j:
                C[r, j] = (lam[r] / lam[j]) / (tau[j] - tau[r])
        C[j, j] = -sum(C[r, j] for r in range(n) if r != j)
    D_end = np.array([math.prod((1.0 - tau[m]) / (tau[r] - tau[m]) for m in range(n) if m != r) for r in range(n)])
    weights = np.zeros(d)
    for i in range(d):                                # Gauss-Legendre: 1 / ((1 - x^2) P_d'(x)^2) on [0, 1]
        x = 2.0 * tau[i + 1] - 1.0
        p_prev, p = 1.0, x                            # P_0, P_1, then Bonnet's recurrence up to P_d
        for k in range(2, d + 1):
            p_prev, p = p, ((2 * k - 1) * x * p - (k - 1) * p_prev) / k
        dp = d * (x * p - p_prev) / (x * x - 1.0) if d > 1 else 1.0
        weights[i] = 1.0 / ((1.0 - x * x) * dp * dp)
    V = [[float(math.comb(d, k)) * _power(s, k) * _power(1.0 - s, d - k) for k in range(n)] for s in tau]
    return np.array(tau), C, D_end, weights, np.array(_inverse(V))


def _power(x: float, k: int) -> float:
    out = 1.0
    for _ in range(k):
        out *= x
    return out


def _inverse(A: list[list[float]]) -> list[list[float]]:
    """Gauss-Jordan with partial pivoting in Python floats (a small matrix, machine-independent)."""
    n = len(A)
    M = [list(row) + [1.0 if i == j else 0.0 for j in range(n)] for i, row in enumerate(A)]
    for col in range(n):
        piv = max(range(col, n), key=lambda i: abs(M[i][col]))
        M[col], M[piv] = M[piv], M[col]
        p = M[col][col]
        M[col] = [v / p for v in M[col]]
        for i in range(n):
            if i != col and M[i][col] != 0.0:
                f = M[i][col]
                M[i] = [a - f * b for a, b in zip(M[i], M[col], strict=True)]
    return [row[n:] for row in M]


def bernstein_matrix(s: np.ndarray, d: int) -> np.ndarray:
    """V[r, k] = b_k(s[r]): the Bernstein basis of degree d at the points s in [0, 1]."""
    k = np.arange(d + 1)
    binom = np.array([math.comb(d, int(i)) for i in k], dtype=float)
    s = np.asarray(s, dtype=float)[:, None]
    return binom * s**k * (1.0 - s) ** (d - k)


def envelope_bounds(robot: Arm, options: PlannerOptions) -> np.ndarray:
    """(n,) bound b of the envelope rows |u + B a + c w| <= b per joint (``purpose_robot.envelope``),
    less the planner's headroom ``options.envelope_margin`` (a fraction of the peak torque)."""
    return np.array([envelope_rows(a, options.envelope_margin * a.peak_torque_nm)[0, 3] for a in robot.actuators])


def phase_grid_of(task: str, grid: int, options: PlannerOptions) -> tuple[int, ...]:
    """Intervals per phase: the throw and its braking for the fast task (``options.brake_grid`` > 0),
    else one phase."""
    if task == "fast" and options.brake_grid > 0:
        return (grid, options.brake_grid)
    return (grid,)


def force_margin_rows(J: Any, margin_sq: Any) -> Any:
    """Rows, all >= 0 exactly when the smallest singular value of J is >= the margin.

    Planar (J: 2 x n, any n): with A = J J' and s = margin^2, det(A - s I) >= 0 and
    tr(A) - 2 s >= 0 (both eigenvalues of the symmetric 2x2 A - s I are then >= 0). Polynomial in
    J, so smooth everywhere, unlike the closed-form lambda_min = (tr - sqrt((a11 - a22)^2 + 4
    a12^2)) / 2, whose square root has no derivative where the eigenvalues meet. Scaled by 10 and
    4 (A is O(0.1-0.7) m^2).

    Spatial (J: 3 x n): the eigenvalues of the symmetric 3x3 B = A - s I are all >= 0 exactly when
    the coefficients of its characteristic polynomial are (Descartes' rule of signs, the roots
    being real): tr B >= 0, the sum of its 2x2 principal minors >= 0 and det B >= 0. Three rows,
    polynomial in J as well; scaled by 4, 10 and 30 (m^-2, m^-4, m^-6: each row O(1) where the
    margin binds on a Panda-sized arm, eigenvalues of A 0.02-0.5 m^2)."""
    if int(J.shape[0]) == 3:
        A = mp._gram3(J)
        B = [[A[i][k] - (margin_sq if i == k else 0.0) for k in range(3)] for i in range(3)]
        adj, det = mp._adj_det3(B)
        return ca.vertcat(4.0 * (B[0][0] + B[1][1] + B[2][2]), 10.0 * (adj[0][0] + adj[1][1] + adj[2][2]),
                          30.0 * det)
    a11, a12, a22 = mp._gram(J)
    return ca.vertcat(10.0 * ((a11 - margin_sq) * (a22 - margin_sq) - a12**2), 4.0 * (a11 + a22 - 2.0 * margin_sq))


def stagewise_nlp(xs: list[Any], us: list[Any], g_list: list[Any], J_cost: Any,
                  pm: Any) -> tuple[Any, Any, Any, dict[str, Any]]:
    """The NLP in fatrop's stage order: w = [x_0, u_0, x_1, u_1, ..., x_N], the constraints as
    listed, the cost scaled by ``OBJECTIVE_SCALE`` (shared by every stage-wise transcription).

    Returns:
        (w, g, f, the nlp dict for ``ca.nlpsol``)."""
    parts: list[Any] = []
    for k in range(len(us)):
        parts += [xs[k], us[k]]
    parts.append(xs[len(us)])
    z = ca.vertcat(*parts)
    g = ca.vertcat(*g_list)
    f = OBJECTIVE_SCALE * J_cost
    return z, g, f, {"x": z, "p": pm, "f": f, "g": g}


def build_transcription(task: str, grid: int, degree: int, fixed_final_pose: bool,
                        robot: Arm, options: PlannerOptions, force_margin: str | None = None,
                        direction: str = "next_point", magnitude: bool = False,
                        phases: tuple[PhaseSpec, ...] | None = None,
                        external_force: bool = False) -> Transcription:
    """Build and compile the NLP; parameters are set per solve (see :data:`N_PARAM`).

    ``force_margin`` ("end", "path"; None: off, the NLP of before) adds the disturbance margin
    rows (:func:`force_margin_rows`) at the last knot ("end") or at every knot after the start
    ("path"), with one more parameter, the margin squared (par[N_PARAM], m^2).

    ``grid`` is the number of intervals of the task's motion (the fast task's throw, to its
    release); the fast task's braking adds ``options.brake_grid`` intervals of its own duration.

    ``direction`` (:data:`DIRECTION_MODES`): the motion direction of the velocity pose term
    (fast, blend). ``magnitude``: the pose terms weighted at each knot by the required magnitude,
    the force ellipse's term by |F| / |F_static| (F = m a_EE - load: the force the EE applies to
    accelerate the payload against its load; at rest 1) and the velocity ellipse's by |pd| / (1
    m/s); two more parameters, the load force (x, y) in N, after the margin's.

    ``phases`` (a request's phases, :class:`PhaseSpec`; ``purpose_planner.phases``): one NLP over
    all of them, each phase with its own duration, pose terms, weights and end condition, the
    knots shared at the boundaries (state and torque continuous); its parameters are laid out as
    :func:`phase_par0` + :func:`phase_npar` per phase. ``task`` is then only the plan's label.

    ``robot``: a planar ``Robot`` (any number of links; the hand model) or a spatial
    ``purpose_planner.arm.SpatialArm`` (generic RNEA, 3-D task space: targets, force and release
    directions are 3-vectors; the fast task's release direction and two unit normals of it are
    :data:`N_RELEASE_PARAM` more parameters). Sizes come from its joint count n: x = [q, qd] has
    2 n entries, the torque n; for the reference arm the NLP is the one of before, bit for bit.
    Phases and the force margin take any arm (a spatial arm's phase targets are 3-D, its releases
    along r with two normals; the margin: two rows per knot planar, three spatial).

    ``external_force``: the dynamics rows carry J(q)' F_ext, F_ext (N, the robot's task-space
    size) the last parameters, constant over the plan; so does the hold the end-torque costs aim
    at. Not with phases. False: no such term and no such parameters (the NLP of before).
    """
    if options.torque_interpolation not in TORQUE_INTERPOLATIONS:
        raise ValueError(f"torque_interpolation must be one of {TORQUE_INTERPOLATIONS}, "
                         f"got {options.torque_interpolation!r}")
    linear = options.torque_interpolation == "linear"
    if force_margin not in FORCE_MARGINS:
        raise ValueError(f"force_margin must be one of {FORCE_MARGINS}, got {force_margin!r}")
    if direction not in DIRECTION_MODES:
        raise ValueError(f"direction must be one of {DIRECTION_MODES}, got {direction!r}")
    if options.pose_quadrature not in POSE_QUADRATURES:
        raise ValueError(f"pose_quadrature must be one of {POSE_QUADRATURES}, got {options.pose_quadrature!r}")
    if phases is not None:
        if force_margin is not None:
            raise ValueError("force_margin is not available with phases")
        if external_force:
            raise ValueError("the external force in the dynamics is not available with phases")
        for ph in phases:
            if ph.kind not in PHASE_KINDS or ph.end not in PHASE_ENDS or ph.grid < 1:
                raise ValueError(f"bad phase {ph}")
    free = options.free_intervals is not None
    if free:
        lo_s, hi_s = options.free_intervals   # type: ignore[misc]
        if not 0.0 < lo_s <= 1.0 <= hi_s:
            raise ValueError(f"free_intervals (s_min, s_max) need 0 < s_min <= 1 <= s_max, "
                             f"got {options.free_intervals}")
        if phases is not None:
            raise ValueError("free_intervals is not available with phases")
    n = robot.n_joints
    D = task_dims(robot)
    spatial = is_spatial(robot)
    model = planner_model(robot)
    n_base = n_base_param(n, D)
    i_Rt, i_Ru, i_Rv = 2 * D + 1, 2 * D + 2, 2 * D + 2 + n
    n_release = N_RELEASE_PARAM if spatial and task == "fast" and phases is None else 0
    if phases is None:
        phase_grid = phase_grid_of(task, grid, options)
        kinds = [task] + ["brake"] * (len(phase_grid) - 1)
        n_par = n_base + (0 if force_margin is None else 1) + (D if magnitude else 0) + n_release
    else:
        phase_grid = tuple(ph.grid for ph in phases)
        kinds = [ph.kind for ph in phases]
        n_par = phase_par0(D) + phase_npar(n, D) * len(phases)
    # F_ext: the last D parameters (after every other, so the indices above stay as they were)
    i_fext = n_par
    if external_force:
        n_par += D
    P = len(phase_grid)
    N, d = sum(phase_grid), degree
    tau, C, D_end, gauss_weights, to_bernstein_all = collocation_tables(d)

    u_max = robot.u_max
    qd_max = robot.qd_max
    par = ca.SX.sym("par", n_par)
    f_ext = par[i_fext:i_fext + D] if external_force else None

    def external_torque(q: Any) -> Any:
        """J(q)' F_ext: the joint torques of the external force on the EE (0 without it)."""
        return model.jac(q).T @ f_ext

    if phases is None:
        # par = [target (D), payload, force direction (D), R_t, R_u (n), R_v, R_pf, R_pv, (margin^2), (load (D)),
        #        (release direction, its normals (3 + 3 + 3): a spatial arm's fast task)]
        payload, fdir = par[D], par[D + 1:2 * D + 1]
        i_load = i_fext - n_release - D
        i_release = i_fext - n_release

        def slot(p: int) -> dict[str, Any]:
            return {"R_u": par[i_Ru:i_Ru + n], "R_pf": par[i_Rv + 1], "R_pv": par[i_Rv + 2], "target": par[0:D]}
    else:
        # par = [payload, force direction (D), load (D), per phase: R_t, R_u (n), R_v, R_pf, R_pv,
        #        target (D), release direction (2; spatial: r, n1, n2), release speed]
        payload, fdir = par[0], par[1:1 + D]
        i_load = 1 + D
        o_target, o_rdir = 4 + n, 4 + n + D       # (offsets within a phase's parameters)
        o_speed = o_rdir + phase_release_npar(D)

        def slot(p: int) -> dict[str, Any]:
            ph = phases[p]
            o = phase_par0(D) + phase_npar(n, D) * (p if ph.weights_of is None else ph.weights_of)
            return {"R_t": par[o], "R_u": par[o + 1:o + 1 + n], "R_v": par[o + 1 + n], "R_pf": par[o + 2 + n],
                    "R_pv": par[o + 3 + n], "target": par[o + o_target:o + o_target + D],
                    "rdir": par[o + o_rdir:o + o_rdir + D], "speed": par[o + o_speed]}

    # Between collocation points the state polynomial can overshoot the limits (~5 %). Its
    # Bernstein coefficients bound it on the whole interval (convex hull property), and they
    # are linear in the point values: limits on the d - 1 interior coefficients (the end ones
    # are the knots) hold the polynomial within the limits everywhere, exactly, with few rows.
    to_bernstein = to_bernstein_all[1:d]                          # (d-1, d+1)

    # Actuator envelope (purpose_robot.envelope, rows (3)): per joint |u + B a + c_v w| <= b and
    # |u + B a + (c_v + slope) w| <= b, with a = qdd and w = qd + u'/k (the motor turns the link
    # and winds the spring). Along an interval e(s) = u(s) + B qdd(s) + c w(s) is a polynomial of
    # degree d (qd has degree d, qdd d - 1, u is linear), so its values at the knot and the d
    # collocation points fix it, and bounding its d + 1 Bernstein coefficients bounds it on the
    # whole interval, like the state limits.
    inertia, visc, slope, stiffness = envelope_terms(robot)
    env_b = envelope_bounds(robot, options)

    # --- one interval (stage) as a small SX function per phase --------------------------
    # Stage k's variables: the knot state x_k = [q, qd, T_1..T_P, (ubar_k)] (the durations ride
    # along as states, T_k+1 = T_k, so every constraint couples only neighbouring stages; with
    # linear torque the knot torque too) and its "controls" [Xc_k (d points x 6), ubar] with
    # ubar the torque at the interval's end (linear) or on the interval (constant). The motion
    # direction v_m points from the knot to the polynomial's end, which equals the next knot at
    # any feasible point.
    # Free intervals (options.free_intervals): the scale s_k of the interval's length is one more
    # control, h_k = (T_p / N_p) s_k, and its running sum sigma_k one more state (sigma_k+1 =
    # sigma_k + s_k; its bounds fix sigma at each phase's end, so sum s_k = N_p).
    n2 = 2 * n
    nx = n2 + P + (n if linear else 0) + (1 if free else 0)
    nu = n2 * d + n + (1 if free else 0)
    xk = ca.SX.sym("xk", nx)
    uk = ca.SX.sym("uk", nu)
    q_k = xk[0:n2]
    xc = ca.reshape(uk[: n2 * d], n2, d)
    ub1 = uk[n2 * d:n2 * d + n] if free else uk[n2 * d:]
    ub0 = xk[n2 + P: n2 + P + n] if linear else ub1
    normaliser: Any = None
    if "blend" in kinds:
        normaliser = radius_normaliser_3d(robot.model) if spatial else radius_normaliser(robot)  # type: ignore[union-attr]
    pts = [q_k] + [xc[:, j] for j in range(d)]
    x_end = sum(D_end[r] * pts[r] for r in range(d + 1))
    dp = model.fk(x_end[0:n]) - model.fk(q_k[0:n])
    v_next = dp / ca.sqrt(ca.dot(dp, dp) + options.direction_eps_m**2)   # motion direction, knot -> next

    def motion_direction(p: int) -> Any:
        """v_m of phase p: to the next knot, or toward the phase's target (the release direction)."""
        if direction == "next_point":
            return v_next
        if phases is None:
            if task == "fast":
                if spatial:
                    return par[i_release:i_release + 3]
                return ca.DM([1.0 / math.sqrt(2.0), 1.0 / math.sqrt(2.0)])
            to_target = slot(p)["target"] - model.fk(q_k[0:n])
        else:
            if phases[p].end == "release":
                return slot(p)["rdir"]
            to_target = slot(p)["target"] - model.fk(q_k[0:n])
        return to_target / ca.sqrt(ca.dot(to_target, to_target) + options.direction_eps_m**2)

    stages = []
    n_eq = n2 * d
    n_env = 2 * n * (d + 1)
    for p in range(P):
        h = xk[n2 + p] / phase_grid[p]
        if free:
            h = h * uk[nu - 1]
        W = slot(p)
        R_u, R_pf, R_pv = W["R_u"], W["R_pf"], W["R_pv"]
        u0, u1 = ub0 * u_max, ub1 * u_max
        udot = (u1 - u0) / h if linear else ca.DM.zeros(n)
        path = []
        env_vals = []
        qdd_knot = None
        for j in range(d + 1):
            xdot = sum(C[r, j] * pts[r] for r in range(d + 1)) / h
            q_j, qd_j = pts[j][0:n], pts[j][n:n2]
            u_j = u0 + tau[j] * (u1 - u0) if linear else u1
            if j > 0:
                path.append(xdot[0:n] - qd_j)
                if f_ext is None:
                    path.append(model.rnea(q_j, qd_j, xdot[n:n2], payload) - u_j)
                else:
                    path.append(model.rnea(q_j, qd_j, xdot[n:n2], payload) - u_j - external_torque(q_j))
            else:
                qdd_knot = xdot[n:n2]
            w_j = qd_j + udot / stiffness
            base = u_j + inertia * xdot[n:n2] + visc * w_j
            env_vals.append(ca.vertcat(base, base + slope * w_j))
        env = [sum(to_bernstein_all[k, r] * env_vals[r] for r in range(d + 1)) for k in range(d + 1)]
        # Torque cost: exact for the interpolation (linear: h/3 (u0'R u0 + u0'R u1 + u1'R u1)).
        if linear:
            cost = h / 3.0 * (ca.dot(R_u * u0, u0) + ca.dot(R_u * u0, u1) + ca.dot(R_u * u1, u1))
        else:
            cost = h * ca.dot(R_u * u1, u1)
        kind = kinds[p]
        if kind != "brake":
            # Pose terms: at the grid point (the knot) with the knot's torque, h * R_p(x_k, u_k) /
            # G(x_k), as the paper evaluates them "for each grid point"; a heuristic weight needs
            # no higher-order quadrature, and one evaluation per interval instead of d keeps the
            # Hessian cheap. (The fast task's braking phase has no pose term: it only stops.)
            v_m = motion_direction(p)
            ub = ub0
            qdbar = q_k[n:n2] / qd_max
            Jq = model.jac(q_k[0:n])
            w_f, w_v = h * R_pf, h * R_pv
            if magnitude:
                assert qdd_knot is not None
                pd_k = Jq @ q_k[n:n2]
                a_k = Jq @ qdd_knot + ca.jtimes(pd_k, q_k[0:n], q_k[n:n2])
                load = par[i_load:i_load + D]
                force = payload * a_k - load
                w_f = w_f * ca.sqrt(ca.dot(force, force) + 1.0) / ca.sqrt(ca.dot(load, load) + 1.0)
                w_v = w_v * ca.sqrt(ca.dot(pd_k, pd_k) + options.direction_eps_m**2) / MAGNITUDE_SPEED_MPS
            # (point weight, state, torque / u_max, motion direction) of each pose-term evaluation
            # (options.pose_quadrature): the knot (the paper's), or the d Legendre points with
            # their Gauss weights, the torque interpolated and v_m the EE velocity's direction
            nq = len(qd_max)
            evals = [(1.0, q_k, ub, v_m)]
            if options.pose_quadrature == "collocation":
                evals = []
                for j in range(1, d + 1):
                    x_j = pts[j]
                    v_j = v_m
                    if direction == "next_point":
                        dp_j = model.jac(x_j[0:nq]) @ x_j[nq:2 * nq] * h
                        v_j = dp_j / ca.sqrt(ca.dot(dp_j, dp_j) + options.direction_eps_m**2)
                    evals.append((float(gauss_weights[j - 1]), x_j,
                                  ub0 + tau[j] * (ub1 - ub0) if linear else ub1, v_j))
            for weight, x_e, ub, v_m in evals:
                if x_e is not q_k:
                    qdbar = x_e[nq:2 * nq] / qd_max
                    Jq = model.jac(x_e[0:nq])
                if normaliser is not None and kind == "blend":
                    # The relative radii divide by the neighbourhood maximum at each grid point (the
                    # knot), as in the paper (or at each collocation point).
                    log_alpha_max, log_beta_max = normaliser.log_max_radii(model.fk(x_e[0:nq]), v_m, fdir)
                    alpha_max, beta_max = ca.exp(log_alpha_max), ca.exp(log_beta_max)
                if kind == "strong":
                    cost += weight * w_f * ca.dot(ub, ub) * mp.inv_beta(Jq, fdir)
                elif kind == "fast":
                    cost += weight * w_v * ca.dot(qdbar, qdbar) * mp.inv_alpha(Jq, v_m)
                else:
                    # 1 / alpha_bar = alpha_max(p, v) / alpha(q, v); the same for beta
                    cost += weight * w_v * ca.dot(qdbar, qdbar) * mp.inv_alpha(Jq, v_m) * alpha_max
                    cost += weight * w_f * ca.dot(ub, ub) * mp.inv_beta(Jq, fdir) * beta_max
        path += [sum(to_bernstein[k, r] * pts[r] for r in range(d + 1)) for k in range(d - 1)]
        path += env
        nxt = [x_end, xk[n2:n2 + P]] + ([ub1] if linear else []) + ([xk[nx - 1] + uk[nu - 1]] if free else [])
        stages.append(ca.Function(f"stage{p}", [xk, uk, par], [ca.vertcat(*nxt), ca.vertcat(*path), cost]))

    # --- the NLP, stage by stage: [x_0, u_0, x_1, u_1, ..., x_N] and, per stage, the
    # gap-closing rows x_k+1 - F(x_k, u_k) followed by the stage's path rows. This is the
    # layout structure-exploiting solvers (fatrop) detect; IPOPT does not mind it.
    pm = ca.MX.sym("par", n_par)
    xs = [ca.MX.sym(f"x{k}", nx) for k in range(N + 1)]
    us = [ca.MX.sym(f"u{k}", nu) for k in range(N)]
    xlo, xhi = state_box(robot, options)
    bern_lo, bern_hi = np.tile(xlo, d - 1), np.tile(xhi, d - 1)
    env_hi = np.tile(np.concatenate([env_b, env_b]), d + 1)
    n_path = n_eq + len(bern_lo) + n_env
    g_list: list[Any] = []
    lbg: list[float] = []
    ubg: list[float] = []
    equality: list[bool] = []
    ng = [n_path] * N + [0]
    J_cost: Any = 0
    release = phase_grid[0] if task == "fast" and phases is None else None
    ends = np.cumsum(phase_grid)

    def add_rows(k: int, rows: Any, lo: list[float], hi: list[float]) -> None:
        g_list.append(rows)
        lbg.extend(lo)
        ubg.extend(hi)
        equality.extend([a == b for a, b in zip(lo, hi, strict=True)])
        ng[k] += len(lo)

    def release_rows(k: int) -> None:
        """The fast task's release at knot k: EE velocity along 45 deg, pd_x = pd_y > 0 (a
        spatial arm: along the release direction r, n1'pd = n2'pd = 0, r'pd >= 0), and the
        final-speed cost R_v / (pd'pd + eps) of eq. (7)."""
        nonlocal J_cost
        pd_r = model.jac(xs[k][0:n]) @ xs[k][n:n2]
        J_cost = J_cost + pm[i_Rv] / (ca.dot(pd_r, pd_r) + options.speed_eps_m2_s2)
        if spatial:
            r, n1, n_2 = (pm[i_release + 3 * i:i_release + 3 * i + 3] for i in range(3))
            add_rows(k, ca.vertcat(ca.dot(n1, pd_r), ca.dot(n_2, pd_r), ca.dot(r, pd_r)),
                     [0.0, 0.0, 0.0], [0.0, 0.0, ca.inf])
            return
        g_list.append(ca.vertcat(pd_r[0] - pd_r[1], pd_r[0]))
        lbg.extend([0.0, 0.0])
        ubg.extend([0.0, ca.inf])
        equality.extend([True, False])
        ng[k] += 2

    def phase_end_rows(p: int) -> None:
        """Phase p's end condition at its last knot (rest is a bound on w, see bounds())."""
        nonlocal J_cost
        assert phases is not None
        k, ph = int(ends[p]), phases[p]
        o = phase_par0(D) + phase_npar(n, D) * p
        if ph.end in ("rest", "via"):
            add_rows(k, model.fk(xs[k][0:n]) - pm[o + o_target:o + o_target + D], [0.0] * D, [0.0] * D)
        elif ph.end == "release":
            # the EE velocity along the release direction r: n'pd = 0 (n normal to r; spatial: the
            # two normals n1, n2), r'pd >= 0 (or = the given speed); as fast as possible:
            # R_v / (pd'pd + eps) (eq. 7)
            pd_r = model.jac(xs[k][0:n]) @ xs[k][n:n2]
            if spatial:
                r, n1, n_2 = (pm[o + o_rdir + 3 * i:o + o_rdir + 3 * i + 3] for i in range(3))
                across = [ca.dot(n1, pd_r), ca.dot(n_2, pd_r)]
                along = ca.dot(r, pd_r)
            else:
                r = pm[o + o_rdir:o + o_rdir + 2]
                across = [r[0] * pd_r[1] - r[1] * pd_r[0]]
                along = r[0] * pd_r[0] + r[1] * pd_r[1]
            zeros = [0.0] * len(across)
            if ph.release_speed:
                add_rows(k, ca.vertcat(*across, along - pm[o + o_speed]), zeros + [0.0], zeros + [0.0])
            else:
                J_cost = J_cost + pm[o + 1 + n] / (ca.dot(pd_r, pd_r) + options.speed_eps_m2_s2)
                add_rows(k, ca.vertcat(*across, along), zeros + [0.0], zeros + [ca.inf])

    def margin_rows(k: int) -> None:
        """The disturbance margin at knot k: sigma_min(J(q_k)) >= sqrt(par[N_PARAM])."""
        rows = force_margin_rows(model.jac(xs[k][0:n]), pm[n_base])
        g_list.append(rows)
        lbg.extend([0.0] * rows.numel())
        ubg.extend([ca.inf] * rows.numel())
        equality.extend([False] * rows.numel())
        ng[k] += rows.numel()

    for k in range(N):
        p = int(np.searchsorted(ends, k, side="right"))
        F, g_path, c_k = stages[p](xs[k], us[k], pm)
        g_list += [xs[k + 1] - F, g_path]
        lbg += [0.0] * nx + [0.0] * n_eq + bern_lo.tolist() + (-env_hi).tolist()
        ubg += [0.0] * nx + [0.0] * n_eq + bern_hi.tolist() + env_hi.tolist()
        equality += [True] * (nx + n_eq) + [False] * (len(bern_lo) + n_env)
        J_cost = J_cost + c_k
        if release is not None and k == release and release < N:
            release_rows(k)
        if phases is not None and k > 0 and int(np.searchsorted(ends, k - 1, side="right")) != p:
            phase_end_rows(p - 1)   # knot k ends phase p - 1
        if force_margin == "path" and k > 0:
            margin_rows(k)      # (the start is given: often the singular hanging pose)
    x_F = xs[N]
    q_F = x_F[0:n]
    if phases is None:
        J_cost = J_cost + pm[i_Rt] * ca.sum1(x_F[n2:n2 + P])
    else:
        for p in range(P):
            J_cost = J_cost + slot_index_rt(pm, phases, p, n, D) * x_F[n2 + p]
        phase_end_rows(P - 1)
    if release == N:
        release_rows(N)      # fast without braking: the plan ends at the release
    elif task != "fast" and not fixed_final_pose and phases is None:
        g_list.append(model.fk(q_F) - pm[0:D])
        lbg += [0.0] * D
        ubg += [0.0] * D
        equality += [True] * D
        ng[N] += D
    if force_margin is not None:
        margin_rows(N)
    ends_at_rest = release != N and (phases is None or phases[-1].end in ("rest", "stop"))
    if linear and options.end_torque_weight > 0.0:
        # The hold before the plan applies g(q_0), the hold after it g(q_N): the plan's torque
        # starts at the one and, where it ends at rest, ends at the other, so neither hand-over
        # steps. As costs, not constraints: with a joint riding its range bound (the strong task
        # keeps q2 = q3 = 0 at both ends) fixed end torques make the active constraints linearly
        # dependent (fatrop's multipliers diverge).
        zero = ca.DM.zeros(n)
        i_pay = D if phases is None else 0

        def hold_gap(x: Any) -> Any:
            hold = model.rnea(x[0:n], zero, zero, pm[i_pay])
            if external_force:   # the hold under the external force: g(q) - J(q)' F_ext
                hold = hold - model.jac(x[0:n]).T @ pm[i_fext:i_fext + D]
            return x[n2 + P: n2 + P + n] - hold / u_max

        J_cost = J_cost + options.end_torque_weight * ca.sumsqr(hold_gap(xs[0]))
        if ends_at_rest:
            J_cost = J_cost + options.end_torque_weight * ca.sumsqr(hold_gap(x_F))
    # (the start, rest at the end and a fixed final pose are bounds on w, see bounds())

    z, g, f, nlp = stagewise_nlp(xs, us, g_list, J_cost, pm)
    solvers: dict[str, Any] = {}
    funcs = {"g": ca.Function("g", [z, pm], [g]), "f": ca.Function("f", [z, pm], [f / OBJECTIVE_SCALE])}
    n_uk = N + 1 if linear else N
    lay = _layout(N, d, P, n_uk, n, free)
    return Transcription(task, N, d, fixed_final_pose, tau, solvers, lay["end"],
                         np.array(lbg), np.array(ubg), funcs, options, nlp,
                         {"N": N, "nx": [nx] * (N + 1), "nu": [nu] * N + [0], "ng": ng,
                          "equality": np.array(equality)},
                         _nlp_order(N, d, P, linear, n, free), options.torque_interpolation, phase_grid, force_margin,
                         direction, magnitude, phases, n, D, external_force, options.free_intervals)


def slot_index_rt(pm: Any, phases: tuple[PhaseSpec, ...], p: int, n_joints: int = 3, dims: int = 2) -> Any:
    """R_t of phase p in a phases transcription's parameters (a braking phase: its release phase's)."""
    ph = phases[p]
    return pm[phase_par0(dims) + phase_npar(n_joints, dims) * (p if ph.weights_of is None else ph.weights_of)]


def _nlp_order(N: int, d: int, P: int, linear: bool, n: int = 3, free: bool = False) -> np.ndarray:
    """z[i] = w[order[i]]: the solver's stage-wise vector z from the planner's layout w."""
    lay = _layout(N, d, P, N + 1 if linear else N, n, free)
    i_X, i_Xc, i_U = lay["X"], lay["Xc"], lay["U"]
    n2 = 2 * n
    order: list[int] = []
    for k in range(N + 1):
        order += list(range(i_X + n2 * k, i_X + n2 * k + n2)) + list(range(P))    # q, qd, durations
        if linear:
            order += list(range(i_U + n * k, i_U + n * k + n))                # knot torque
        if free:
            order.append(lay["Sigma"] + k)                                     # running sum of the scales
        if k < N:
            order += list(range(i_Xc + n2 * d * k, i_Xc + n2 * d * (k + 1)))   # d points x 2n
            j = k + 1 if linear else k
            order += list(range(i_U + n * j, i_U + n * j + n))
            if free:
                order.append(lay["S"] + k)                                     # the interval's scale
    return np.array(order)


def state_box(robot: Arm, options: PlannerOptions) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of x = [q, qd] used in the NLP: the joint range, and the speed caps shrunk by
    ``options.speed_margin`` (headroom for the tracker's feedback on top of the plan)."""
    qd_cap = robot.qd_max * (1.0 - options.speed_margin)
    return np.concatenate([robot.q_min, -qd_cap]), np.concatenate([robot.q_max, qd_cap])


def bounds(tr: Transcription, robot: Arm, start_q: np.ndarray, final_q: np.ndarray | None,
           min_duration_s: float, max_duration_s: float, payload_kg: float = 0.0,
           phase_durations_s: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds on w: limits, the fixed start at rest, rest (and pose) at the end; the fast
    task's braking phase lasts within ``options.brake_duration_s``. (``payload_kg``: unused,
    kept for callers.) A phases transcription: every phase ending at rest ends with qd = 0, and
    ``phase_durations_s`` (one (lo, hi) per phase of the request; a braking phase's are
    ``options.brake_duration_s``) bounds the durations instead of the two numbers."""
    N, d, n = tr.grid, tr.degree, tr.n_joints
    xlo, xhi = state_box(robot, tr.options)
    Xlo = np.tile(xlo, (N + 1, 1))
    Xhi = np.tile(xhi, (N + 1, 1))
    Xlo[0] = Xhi[0] = np.concatenate([start_q, np.zeros(n)])
    if tr.phases is not None:
        spans = iter(phase_durations_s or [])
        T_lo, T_hi = [], []
        for ph, k in zip(tr.phases, tr.phase_end_knots, strict=True):
            if ph.end in ("rest", "stop"):
                Xlo[k, n:] = Xhi[k, n:] = 0.0
            span = (min_duration_s, max_duration_s)
            lo, hi = tr.options.brake_duration_s if ph.kind == "brake" else next(spans, span)
            T_lo.append(lo)
            T_hi.append(hi)
        Xclo = np.full((N, d, 2 * n), -np.inf)
        Ulo = -np.ones((tr.n_torque_knots, n))
        return tr.pack(np.array(T_lo), Xlo, Xclo, Ulo), tr.pack(np.array(T_hi), Xhi, -Xclo, -Ulo)
    if tr.task != "fast" or tr.n_phases > 1:
        Xlo[N, n:] = Xhi[N, n:] = 0.0
        if final_q is not None:
            Xlo[N, :n] = Xhi[N, :n] = final_q
    # The collocation values are bounded through the Bernstein rows of g; boxing them as well
    # would make the active constraints of a polynomial resting on a limit linearly dependent
    # (unbounded multipliers, IPOPT stalls).
    Xclo = np.full((N, d, 2 * n), -np.inf)
    Xchi = np.full((N, d, 2 * n), np.inf)
    Ulo = -np.ones((tr.n_torque_knots, n))
    Uhi = np.ones((tr.n_torque_knots, n))
    T_lo = [min_duration_s] + [tr.options.brake_duration_s[0]] * (tr.n_phases - 1)
    T_hi = [max_duration_s] + [tr.options.brake_duration_s[1]] * (tr.n_phases - 1)
    lbw = tr.pack(np.array(T_lo), Xlo, Xclo, Ulo)
    ubw = tr.pack(np.array(T_hi), Xhi, Xchi, Uhi)
    if tr.free_intervals is not None:
        # the scales within (s_min, s_max); their running sum starts at 0 and is N_1 + .. + N_p at
        # the end of phase p (so every phase's scales sum to its intervals)
        ix = tr.index()
        lbw[ix["S"]:ix["S"] + N], ubw[ix["S"]:ix["S"] + N] = tr.free_intervals
        lbw[ix["Sigma"]:ix["end"]], ubw[ix["Sigma"]:ix["end"]] = 0.0, float(N)
        for k in (0, *tr.phase_end_knots):
            lbw[ix["Sigma"] + k] = ubw[ix["Sigma"] + k] = float(k)
    return lbw, ubw


def envelope_terms(robot: Any) -> tuple[Any, Any, Any, Any]:
    """Per joint, as CasADi column vectors: the reflected motor inertia B (kg m^2), the gear's
    viscous coefficient c (Nm s/rad), the envelope's slope (Nm s/rad) and the spring stiffness
    (Nm/rad): the terms of the drive's torque e = u + B qdd + c w, w = qd + u' / k."""
    acts = robot.actuators
    return (ca.DM([a.reflected_inertia_kgm2 for a in acts]), ca.DM([a.gear_viscous_nms_rad for a in acts]),
            ca.DM([slope_nm_s(a) for a in acts]), ca.DM([a.spring_stiffness_nm_rad for a in acts]))


# Stages larger than the reference arm's (10-11 states) compile in pieces (purpose_planner.compiled):
# the expanded NLP inlines every stage, and the Panda's whole-horizon Hessian (2.6 M SX instructions
# in one C function) had not compiled after 32 min of gcc; in pieces, 19 min. The reference arm keeps
# the whole-horizon compile (the same time per iteration either way, measured: docs/robot_model.md).
SPLIT_COMPILE_ABOVE_STAGE_STATES = 11
# Horizons longer than the default plans' (the fast task's 20 + 6 stages) compile in pieces too: the
# whole-horizon Hessian grows with the stages (a grid-40 degree-5 compile of the reference arm ran
# 20 min and ran out of memory, docs/planner.md), the pieces stay bounded (the near-optimal route's grids).
SPLIT_COMPILE_ABOVE_STAGES = 26


def make_solver(name: str, nlp: dict[str, Any], options: PlannerOptions, structure: dict[str, Any]) -> Any:
    """One solver pass.

    "fatrop" / "fatrop_warm": interior point exploiting the stage structure (Riccati-based
    linear algebra, the default first pass; warm: small initial barrier and bound push);
    "fatrop_push" / "fatrop_mu1": the retries of a failed cold pass (``FATROP_RETRY_OPTIONS``;
    never compiled); "fatrop_refine": a fine grid from a coarse grid's plan (warm barrier, cold
    tolerance and cap; never compiled); "fatrop_refine_mu": the same from a larger barrier
    (``REFINE_RETRY_MU_INIT``, its retry);
    "ipopt" / "ipopt_warm": interior point with MUMPS (the fallback when fatrop fails);
    "sqp": CasADi's sqpmethod with the structure-exploiting QP solver HPIPM, warm-started
    from the previous pass, at most ``options.sqp_max_iter`` iterations (the paper's second pass).
    """
    ipopt_common: dict[str, Any] = {
        "print_level": 5 if options.solver_log else 0, "sb": "yes", "max_iter": options.ipopt_max_iter,
        "tol": options.tol,
        "acceptable_tol": 1e-5, "linear_solver": "mumps",
    }
    if name == "ipopt":
        return ca.nlpsol("ipopt_pass", "ipopt", nlp, {
            "expand": EXPAND, "print_time": False,
            "ipopt": {**ipopt_common, "mu_strategy": "adaptive"},
        })
    if name == "ipopt_warm":
        return ca.nlpsol("ipopt_warm_pass", "ipopt", nlp, {
            "expand": EXPAND, "print_time": False,
            "ipopt": {**ipopt_common, "tol": options.warm_tol, "warm_start_init_point": "yes", "mu_init": 1e-5,
                      "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                      "warm_start_slack_bound_push": 1e-6, "warm_start_slack_bound_frac": 1e-6,
                      "warm_start_bound_frac": 1e-6},
        })
    if name in ("fatrop", "fatrop_warm", "fatrop_refine", "fatrop_refine_mu", *FATROP_RETRY_OPTIONS):
        # the retries are rare: CasADi's virtual machine, not a compile of minutes in a solve
        compiled = options.compiled and name in ("fatrop", "fatrop_warm")
        log = options.solver_log and not compiled   # the compiled (cached) solvers stay quiet
        fatrop_opts: dict[str, Any] = {"print_level": 5 if log else 0, "max_iter": options.fatrop_max_iter,
                                       "tol": options.tol, **FATROP_RETRY_OPTIONS.get(name, {})}
        if name == "fatrop_warm":
            # fatrop takes no initial multipliers: start close to the (primal) solution instead
            fatrop_opts.update({"mu_init": WARM_MU_INIT, "bound_push": WARM_BOUND_PUSH,
                                "bound_frac": WARM_BOUND_PUSH, "tol": options.warm_tol,
                                "max_iter": options.warm_max_iter})
        if name == "fatrop_refine":
            # a fine grid from a coarse grid's plan: the warm start's barrier, the cold tolerance
            # and iteration cap (measured at grid 60: 59 iterations, at the warm pass's cap of 60)
            fatrop_opts.update({"mu_init": WARM_MU_INIT, "bound_push": WARM_BOUND_PUSH,
                                "bound_frac": WARM_BOUND_PUSH})
        if name == "fatrop_refine_mu":
            fatrop_opts.update({"mu_init": REFINE_RETRY_MU_INIT, "bound_push": WARM_BOUND_PUSH,
                                "bound_frac": WARM_BOUND_PUSH})
        solver_opts: dict[str, Any] = {"expand": EXPAND, "print_time": False, "structure_detection": "auto",
                                       "equality": [bool(e) for e in structure["equality"]], "fatrop": fatrop_opts}
        if compiled:
            try:
                if (max(structure["nx"]) > SPLIT_COMPILE_ABOVE_STAGE_STATES
                        or structure["N"] > SPLIT_COMPILE_ABOVE_STAGES):
                    from purpose_planner.compiled import split_compiled_solver

                    return split_compiled_solver(name + "_pass", "fatrop", nlp, solver_opts, options.cache_dir)
                return compiled_solver(name + "_pass", "fatrop", nlp, solver_opts, options.cache_dir)
            except RuntimeError as exc:   # no C compiler, or it failed: the same solver, uncompiled
                warnings.warn(f"compiling the {name} solver failed, using CasADi's virtual machine: "
                              f"{str(exc).strip().splitlines()[-1][:200]}", RuntimeWarning, stacklevel=2)
        return ca.nlpsol(name + "_pass", "fatrop", nlp, solver_opts)
    if name == "sqp":
        return ca.nlpsol("sqp_pass", "sqpmethod", nlp, {
            "expand": EXPAND, "print_time": False, "print_header": False,
            "print_iteration": options.solver_log, "print_status": False,
            "max_iter": options.sqp_max_iter, "tol_pr": SQP_TOL_PR, "tol_du": 1e-5,
            "convexify_strategy": "regularize", "qpsol": "hpipm",
            "qpsol_options": {"error_on_fail": False, "N": structure["N"], "nx": structure["nx"],
                              "nu": structure["nu"], "ng": structure["ng"],
                              "hpipm": {"iter_max": QP_MAX_ITER, "warm_start": 0}},
            "error_on_fail": False,
        })
    raise ValueError(f"unknown solver pass {name!r}")


def solver_cache_path(name: str, plugin: str, nlp: dict[str, Any], solver_opts: dict[str, Any],
                      cache_dir: str | None) -> Path:
    """Where the compiled solver of this exact NLP and these options is cached: the key hashes
    the CasADi version, the solver, its options, the compiler flags and the serialised NLP, so a
    change anywhere in the transcription makes a new entry."""
    digest = hashlib.sha256()
    for part in (ca.CasadiMeta.version(), plugin, name, repr(sorted(solver_opts.items())), " ".join(JIT_FLAGS)):
        digest.update(part.encode())
    digest.update(ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).serialize().encode())
    folder = Path(cache_dir or os.environ.get("PURPOSE_CACHE_DIR") or Path.home() / ".cache" / "purpose")
    return folder / f"{name}-{digest.hexdigest()[:20]}.casadi.gz"


def compiled_solver(name: str, plugin: str, nlp: dict[str, Any], solver_opts: dict[str, Any],
                    cache_dir: str | None) -> Any:
    """The solver with its NLP functions compiled to C (gcc, ``JIT_FLAGS``), loaded from the disk
    cache when this NLP was compiled before; otherwise compiled (minutes: the expanded Hessian is
    megabytes of C) and saved, gzipped (~8-15 MB), with the binary embedded. Raises RuntimeError
    if compiling fails (no C compiler)."""
    path = solver_cache_path(name, plugin, nlp, solver_opts, cache_dir)
    if path.exists():
        try:
            return _load_function(gzip.decompress(path.read_bytes()), path.parent / "load")
        except (RuntimeError, OSError, EOFError):
            path.unlink(missing_ok=True)   # truncated or from another build: compile anew
    path.parent.mkdir(parents=True, exist_ok=True)
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="purpose-jit-") as work:
        # CasADi writes the generated source to the working folder whatever its options say (its
        # shell compiler's "directory" moves only the objects), so compile from a scratch folder
        os.chdir(work)
        try:
            solver = ca.nlpsol(name, plugin, nlp, {
                **solver_opts, "jit": True, "compiler": "shell", "jit_serialize": "embed",
                "jit_options": {"flags": list(JIT_FLAGS), "verbose": False, "compiler": "gcc"},
            })
            solver.save("solver.casadi")          # embeds the compiled library
            del solver
            data = Path("solver.casadi").read_bytes()
        finally:
            os.chdir(cwd)
    partial = path.with_suffix(f".{os.getpid()}.part")
    partial.write_bytes(gzip.compress(data, compresslevel=1))
    partial.replace(path)   # atomic: a concurrent planner never loads half a file
    return _load_function(data, path.parent / "load")


def _load_function(data: bytes, work: Path) -> Any:
    """A CasADi Function from the bytes ``Function.save`` wrote (``load`` reads only files).

    Loading an embedded JIT library makes a jit_tmp*.c in the working folder (removed by CasADi
    with the solver), so it loads from ``work`` (the cache's ``load`` folder), not the user's."""
    work.mkdir(parents=True, exist_ok=True)
    file = work / f"solver-{os.getpid()}-{time.monotonic_ns()}.casadi"
    file.write_bytes(data)
    cwd = os.getcwd()
    os.chdir(work)
    try:
        solver = ca.Function.load(str(file))
    finally:
        os.chdir(cwd)
        file.unlink(missing_ok=True)
    if solver.is_null():
        raise RuntimeError("the cached solver did not load")
    return solver
