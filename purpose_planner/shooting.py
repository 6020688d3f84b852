"""Multiple shooting of the task-specific trajectory optimisation (the NLP of ``collocation``).

Measured against the degree-5 collocation (docs/planner.md, "Solve times": "Multiple
shooting"); not wired into the planner (its default stays collocation).

Transcription: the same grid of intervals as :mod:`purpose_planner.collocation` (equal length
h = T_p / N_p per phase p; the fast task's braking phase has its own duration). Stage k's state is
the knot x_k = [q, qd, ubar_k, T_1..T_P] (ubar = u / u_max: the torque is a state, so it stays
linear between the knots and continuous, issue 13 item 3; the durations ride along, T_k+1 = T_k,
as in the collocation), its control ubar_k+1, the next knot's torque (equivalently the torque
rate (ubar_k+1 - ubar_k) / h). The dynamics over an interval are ``substeps`` explicit RK4 steps
of the rigid model, forward dynamics qdd = M(q)^-1 (u - C qd - g) (``purpose_robot.model``,
``forward_dynamics``), under the linear torque, so the only equalities per stage are the
nx = 9 + P gap-closing rows x_k+1 = F(x_k, u_k): 10 variables + 3 controls per stage, against
the collocation's 44 variables and 30 equalities (fatrop's Riccati recursion is about cubic in
these).

Costs (the same as the collocation's, by the same pieces, ``manipulability``, ``workspace``):
R_t T; per interval the exact integral of u'R_u u for linear torque, h/3 (u0'R u0 + u0'R u1 +
u1'R u1); the pose term at the knot with the knot's torque, h R_p(x_k, u_k) / G(x_k), v_m from
the knot's EE to the integrator's end (the next knot when feasible; the collocation uses its
polynomial's end); the fast task's R_v / (pd'pd + eps) and 45 deg release at the release knot;
the hand-over cost |ubar_0 - g(q_0)/u_max|^2 (and at the end, at rest).

Limits: joint range and speed boxed at the knots and held at the RK4 substep points inside each
interval (rows of g); the continuous torque boxed at the knot torques (so everywhere, the torque
being linear); the actuator envelope (``purpose_robot.envelope``: |u + B qdd + c w| <= b, w = qd
+ u'/k) at the knots and the substep points, qdd from the integrator's own stage evaluations
(free at the substep starts; one more forward dynamics at each interval's end). Collocation
bounds all of them on the whole interval through Bernstein coefficients of its polynomials
(exact for its interpolant); here they hold at ``substeps + 1`` points per interval and may be
exceeded between them (the bench measures the dense excess on a forward simulation).

Not covered (``ValueError``): phases, the disturbance margin, pose magnitudes, the
"toward_target" direction, constant torque.

Decision vector (the solver's stage-wise z): [x_0, u_0, x_1, u_1, ..., x_N], x_k (9 + P,), u_k
(3,). A copy of a variable (the durations in every stage, a knot torque as the state of its
stage and the control of the stage before) is bounded on its first appearance only, as in
``Transcription.bounds_to_nlp``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from purpose_planner import manipulability as mp
from purpose_planner.collocation import (
    N_PARAM,
    OBJECTIVE_SCALE,
    Transcription,
    _layout,
    bounds,
    envelope_bounds,
    envelope_terms,
    make_solver,
    phase_grid_of,
    stagewise_nlp,
)
from purpose_planner.plan import Plan
from purpose_planner.tasks import PlannerOptions, PlanRequest
from purpose_planner.workspace import radius_normaliser
from purpose_robot.description import Robot
from purpose_robot.model import arm_model

SUBSTEPS = 4     # RK4 steps per interval (h ~ 0.15 s: 37 ms steps)


@dataclass
class ShootingTranscription:
    """A multiple-shooting NLP of one problem structure (task, grid, end condition, substeps)."""

    task: str
    grid: int                     # all intervals N (throw + braking for fast)
    substeps: int
    fixed_final_pose: bool
    phase_grid: tuple[int, ...]
    options: PlannerOptions
    nlp: dict[str, Any]
    structure: dict[str, Any]     # N, nx, nu, ng per stage, equality per row of g
    lbg: np.ndarray
    ubg: np.ndarray
    funcs: dict[str, ca.Function]   # "g", "f" (unscaled cost); per phase p "stage{p}" (x, u, par) ->
    #                                 (F, rows, cost) and "points{p}" (x, u, par) -> substep states (6, substeps + 1)
    layout: Transcription         # the collocation layout of the same problem: guess and bounds
    solvers: dict[str, Any] = field(default_factory=dict)

    @property
    def n_phases(self) -> int:
        return len(self.phase_grid)

    @property
    def nx(self) -> int:
        return 9 + self.n_phases

    @property
    def release_knot(self) -> int | None:
        return self.phase_grid[0] if self.task == "fast" else None

    def solver(self, name: str) -> Any:
        """The solver of pass ``name`` ("fatrop", "fatrop_warm"; the collocation's options)."""
        if name not in self.solvers:
            self.solvers[name] = make_solver(name, self.nlp, self.options, self.structure)
        return self.solvers[name]

    # --- z <-> (durations, X, Ubar) ---------------------------------------------------
    def pack(self, durations: np.ndarray, X: np.ndarray, Ubar: np.ndarray) -> np.ndarray:
        """z from the phases' durations (P,), the knot states X (N + 1, 6) and torques (N + 1, 3)."""
        N, T = self.grid, np.asarray(durations, dtype=float).ravel()
        parts: list[np.ndarray] = []
        for k in range(N + 1):
            parts += [X[k], Ubar[k], T]
            if k < N:
                parts.append(Ubar[k + 1])
        return np.concatenate(parts)

    def unpack(self, z: np.ndarray) -> dict[str, np.ndarray]:
        N, nx = self.grid, self.nx
        z = np.asarray(z, dtype=float).ravel()
        xs = np.stack([z[k * (nx + 3): k * (nx + 3) + nx] for k in range(N + 1)])
        return {"durations": xs[-1, 9:], "X": xs[:, :6], "Ubar": xs[:, 6:9]}

    def from_layout(self, w: np.ndarray) -> np.ndarray:
        """z from a vector in the collocation layout (the guess, the box bounds)."""
        parts = self.layout.unpack(np.asarray(w, dtype=float))
        return self.pack(parts["durations"], parts["X"], parts["Ubar"])

    def bounds_z(self, lbw: np.ndarray, ubw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The collocation's box bounds (its layout) as bounds on z, on first copies only."""
        lbz, ubz = self.from_layout(lbw), self.from_layout(ubw)
        N, nx = self.grid, self.nx
        for k in range(1, N + 1):
            o = k * (nx + 3)
            lbz[o + 6:o + nx] = -np.inf      # the knot torque (bounded as the control before) and T
            ubz[o + 6:o + nx] = np.inf
        return lbz, ubz

    def times(self, durations: np.ndarray) -> np.ndarray:
        return self.layout.knot_times(durations)

    def substep_states(self, z: np.ndarray, par: np.ndarray) -> np.ndarray:
        """(N, substeps + 1, 6) the integrator's states at the substep points of every interval."""
        N, nx = self.grid, self.nx
        z = np.asarray(z, dtype=float).ravel()
        out = np.empty((N, self.substeps + 1, 6))
        ends = np.cumsum(self.phase_grid)
        for k in range(N):
            p = int(np.searchsorted(ends, k, side="right"))
            o = k * (nx + 3)
            pts = self.funcs[f"points{p}"](z[o:o + nx], z[o + nx:o + nx + 3], par)
            out[k] = np.asarray(pts).T
        return out


def forward_dynamics(robot: Robot) -> ca.Function:
    """qdd(q, qd, u, payload) = M(q)^-1 (u - C(q, qd) qd - g(q)), an SX function of 286
    instructions for the reference arm (the model's ``forward_dynamics``, a symbolic QR solve of
    the Lagrangian M, takes 1219; its Hessian 5x as many): M column by column and the bias from
    recursive Newton-Euler (``purpose_robot.model.rnea``), the symmetric 3x3 system solved by
    Cramer's rule (M is positive definite, det > 0), common subexpressions merged."""
    n = len(robot.links)
    if n != 3:
        raise ValueError("the Cramer forward dynamics is written for 3 joints")
    model = arm_model(robot)
    q, qd, u = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("u", n)
    m = ca.SX.sym("payload_kg")
    zero = ca.DM.zeros(n)
    g = model.rnea(q, zero, zero, m)
    M = ca.horzcat(*[model.rnea(q, zero, ca.DM(np.eye(n)[i]), m) - g for i in range(n)])
    b = u - model.rnea(q, qd, zero, m)
    a, bb, c, d, e, f = M[0, 0], M[0, 1], M[0, 2], M[1, 1], M[1, 2], M[2, 2]
    c00, c01, c02 = d * f - e * e, c * e - bb * f, bb * e - c * d
    c11, c12, c22 = a * f - c * c, bb * c - a * e, a * d - bb * bb
    det = a * c00 + bb * c01 + c * c02
    qdd = ca.vertcat(c00 * b[0] + c01 * b[1] + c02 * b[2],
                     c01 * b[0] + c11 * b[1] + c12 * b[2],
                     c02 * b[0] + c12 * b[1] + c22 * b[2]) / det
    return ca.Function("forward_dynamics", [q, qd, u, m], [ca.cse(qdd)])


def layout_transcription(task: str, grid: int, fixed_final_pose: bool, options: PlannerOptions) -> Transcription:
    """A collocation :class:`Transcription` without an NLP: its layout, for the planner's initial
    guess and box bounds (``Planner._initial_guess``, ``collocation.bounds``)."""
    phase_grid = phase_grid_of(task, grid, options)
    N, d = sum(phase_grid), options.degree
    tau = np.append(0.0, ca.collocation_points(d, "legendre"))
    n = _layout(N, d, len(phase_grid), N + 1)["end"]
    return Transcription(task, N, d, fixed_final_pose, tau, {}, n, np.zeros(0), np.zeros(0), {}, options,
                         {}, {}, np.zeros(0, dtype=int), "linear", phase_grid)


def build_shooting(task: str, grid: int, fixed_final_pose: bool, robot: Robot, options: PlannerOptions,
                   substeps: int = SUBSTEPS) -> ShootingTranscription:
    """Build the multiple-shooting NLP (parameters: the collocation's :data:`N_PARAM` vector)."""
    if options.torque_interpolation != "linear":
        raise ValueError("shooting keeps the torque a state: linear torque only")
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    model = arm_model(robot)
    phase_grid = phase_grid_of(task, grid, options)
    kinds = [task] + ["brake"] * (len(phase_grid) - 1)
    P, N = len(phase_grid), sum(phase_grid)
    nx, nu = 9 + P, 3
    u_max, qd_max = robot.u_max, robot.qd_max
    par = ca.SX.sym("par", N_PARAM)
    payload, fdir = par[2], par[3:5]
    R_u, R_pf, R_pv = par[6:9], par[10], par[11]
    inertia, visc, slope, stiffness = envelope_terms(robot)
    env_b = envelope_bounds(robot, options)
    normaliser = radius_normaliser(robot) if task == "blend" else None

    xk = ca.SX.sym("xk", nx)
    uk = ca.SX.sym("uk", nu)
    ub0, ub1 = xk[6:9], uk
    u0, u1 = ub0 * u_max, ub1 * u_max

    fd = forward_dynamics(robot)

    def accel(x: Any, u: Any) -> Any:
        return fd(x[0:3], x[3:6], u, payload)

    stages, point_funcs = [], {}
    for p in range(P):
        h = xk[9 + p] / phase_grid[p]
        dt = h / substeps
        udot = (u1 - u0) / h
        x = xk[0:6]
        points, env_vals, path = [x], [], []
        a0 = accel(x, u0)
        for j in range(substeps):
            ua = u0 + udot * (j * dt)
            um = ua + udot * (dt / 2)
            ue = ua + udot * dt
            k1 = ca.vertcat(x[3:6], a0)
            xa = x + dt / 2 * k1
            k2 = ca.vertcat(xa[3:6], accel(xa, um))
            xb = x + dt / 2 * k2
            k3 = ca.vertcat(xb[3:6], accel(xb, um))
            xc = x + dt * k3
            k4 = ca.vertcat(xc[3:6], accel(xc, ue))
            # the envelope at the substep's start, with qdd of its first RK4 stage
            w_j = x[3:6] + udot / stiffness
            base = ua + inertia * a0 + visc * w_j
            env_vals.append(ca.vertcat(base, base + slope * w_j))
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            points.append(x)
            a0 = accel(x, ue)
            if j < substeps - 1:
                path.append(x)           # range and speed at the interior substep points
        w_e = x[3:6] + udot / stiffness
        base = u1 + inertia * a0 + visc * w_e
        env_vals.append(ca.vertcat(base, base + slope * w_e))   # at the interval's end
        x_end = x
        cost = h / 3.0 * (ca.dot(R_u * u0, u0) + ca.dot(R_u * u0, u1) + ca.dot(R_u * u1, u1))
        kind = kinds[p]
        if kind != "brake":
            q_k = xk[0:6]
            dp = model.fk(x_end[0:3]) - model.fk(q_k[0:3])
            v_m = dp / ca.sqrt(ca.dot(dp, dp) + options.direction_eps_m**2)
            qdbar = q_k[3:6] / qd_max
            Jq = model.jac(q_k[0:3])
            w_f, w_v = h * R_pf, h * R_pv
            if kind == "strong":
                cost += w_f * ca.dot(ub0, ub0) * mp.inv_beta(Jq, fdir)
            elif kind == "fast":
                cost += w_v * ca.dot(qdbar, qdbar) * mp.inv_alpha(Jq, v_m)
            else:
                assert normaliser is not None
                log_alpha_max, log_beta_max = normaliser.log_max_radii(model.fk(q_k[0:3]), v_m, fdir)
                cost += w_v * ca.dot(qdbar, qdbar) * mp.inv_alpha(Jq, v_m) * ca.exp(log_alpha_max)
                cost += w_f * ca.dot(ub0, ub0) * mp.inv_beta(Jq, fdir) * ca.exp(log_beta_max)
        F = ca.vertcat(x_end, ub1, xk[9:9 + P])
        rows = ca.vertcat(*path, *env_vals)
        stages.append(ca.Function(f"stage{p}", [xk, uk, par], [ca.cse(F), ca.cse(rows), ca.cse(cost)]))
        point_funcs[f"points{p}"] = ca.Function(f"points{p}", [xk, uk, par], [ca.horzcat(*points)])

    xlo, xhi = (np.concatenate([robot.q_min, -robot.qd_max * (1.0 - options.speed_margin)]),
                np.concatenate([robot.q_max, robot.qd_max * (1.0 - options.speed_margin)]))
    row_lo = np.concatenate([np.tile(xlo, substeps - 1), np.tile(-np.concatenate([env_b, env_b]), substeps + 1)])
    row_hi = np.concatenate([np.tile(xhi, substeps - 1), np.tile(np.concatenate([env_b, env_b]), substeps + 1)])

    pm = ca.MX.sym("par", N_PARAM)
    xs = [ca.MX.sym(f"x{k}", nx) for k in range(N + 1)]
    us = [ca.MX.sym(f"u{k}", nu) for k in range(N)]
    g_list: list[Any] = []
    lbg: list[float] = []
    ubg: list[float] = []
    equality: list[bool] = []
    ng = [len(row_lo)] * N + [0]
    J_cost: Any = 0
    release = phase_grid[0] if task == "fast" else None
    ends = np.cumsum(phase_grid)

    def release_rows(k: int) -> None:
        nonlocal J_cost
        pd_r = model.jac(xs[k][0:3]) @ xs[k][3:6]
        J_cost = J_cost + pm[9] / (ca.dot(pd_r, pd_r) + options.speed_eps_m2_s2)
        g_list.append(ca.vertcat(pd_r[0] - pd_r[1], pd_r[0]))
        lbg.extend([0.0, 0.0])
        ubg.extend([0.0, ca.inf])
        equality.extend([True, False])
        ng[k] += 2

    for k in range(N):
        p = int(np.searchsorted(ends, k, side="right"))
        F_k, rows_k, c_k = stages[p](xs[k], us[k], pm)
        g_list += [xs[k + 1] - F_k, rows_k]
        lbg += [0.0] * nx + row_lo.tolist()
        ubg += [0.0] * nx + row_hi.tolist()
        equality += [True] * nx + [False] * len(row_lo)
        J_cost = J_cost + c_k
        if release is not None and k == release and release < N:
            release_rows(k)
    x_F = xs[N]
    J_cost = J_cost + pm[5] * ca.sum1(x_F[9:9 + P])
    if release == N:
        release_rows(N)
    elif task != "fast" and not fixed_final_pose:
        g_list.append(model.fk(x_F[0:3]) - pm[0:2])
        lbg += [0.0, 0.0]
        ubg += [0.0, 0.0]
        equality += [True, True]
        ng[N] += 2
    if options.end_torque_weight > 0.0:
        zero = ca.DM.zeros(3)

        def hold_gap(x: Any) -> Any:
            return x[6:9] - model.rnea(x[0:3], zero, zero, pm[2]) / u_max

        J_cost = J_cost + options.end_torque_weight * ca.sumsqr(hold_gap(xs[0]))
        if release != N:
            J_cost = J_cost + options.end_torque_weight * ca.sumsqr(hold_gap(x_F))

    z, g, _, nlp = stagewise_nlp(xs, us, g_list, J_cost, pm)
    funcs = {"g": ca.Function("g", [z, pm], [g]), "f": ca.Function("f", [z, pm], [J_cost]), **point_funcs,
             **{f"stage{p}": s for p, s in enumerate(stages)}}
    structure = {"N": N, "nx": [nx] * (N + 1), "nu": [nu] * N + [0], "ng": ng, "equality": np.array(equality)}
    return ShootingTranscription(task, N, substeps, fixed_final_pose, phase_grid, options, nlp, structure,
                                 np.array(lbg), np.array(ubg), funcs,
                                 layout_transcription(task, grid, fixed_final_pose, options))


@dataclass
class ShootingResult:
    """One shooting solve: the solution z, its plan, the fatrop pass's figures."""

    z: np.ndarray
    plan: Plan
    success: bool
    iterations: int
    time_s: float                 # wall time of the solver call
    objective: float              # unscaled cost
    violation: float              # largest violation of g and the box bounds
    stats: dict[str, Any]


class ShootingPlanner:
    """Solves :class:`PlanRequest` s (strong, fast, blend; no phases) with multiple shooting,
    reusing the collocation planner's parameters, initial guess and box bounds (``planner``: a
    :class:`purpose_planner.planner.Planner`)."""

    def __init__(self, planner: Any, substeps: int = SUBSTEPS, torque_guess: str = "hold") -> None:
        if torque_guess not in ("hold", "zero"):
            raise ValueError(f"torque_guess must be 'hold' or 'zero', got {torque_guess!r}")
        self.torque_guess = torque_guess
        self.planner = planner
        self.robot = planner.robot
        self.options = planner.options
        self.substeps = substeps
        self._cache: dict[tuple[Any, ...], ShootingTranscription] = {}

    def transcription(self, req: PlanRequest) -> ShootingTranscription:
        req = req.validated(self.robot)
        if (req.phases is not None or req.force_margin_m is not None or req.pose_magnitude
                or req.direction_mode != "next_point"):
            raise ValueError("shooting covers the three tasks' default NLP only")
        fixed = req.task != "fast" and self.planner._at_full_reach(req.target)
        key = (req.task, req.grid, fixed, self.substeps)
        if key not in self._cache:
            self._cache[key] = build_shooting(req.task, req.grid, fixed, self.robot, self.options, self.substeps)
        return self._cache[key]

    def problem(self, req: PlanRequest) -> tuple[ShootingTranscription, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(transcription, guess z, lbz, ubz, par) of ``req``."""
        req = req.validated(self.robot)
        st = self.transcription(req)
        lay = st.layout
        final_q = self.planner._final_pose(req) if st.fixed_final_pose else None
        lbw, ubw = bounds(lay, self.robot, np.array(req.start_q_rad), final_q, self.options.min_duration_s,
                          req.max_duration_s or self.options.max_duration_s, req.payload)
        guess_w = np.clip(self.planner._initial_guess(lay, req, final_q), lbw, ubw)
        lbz, ubz = st.bounds_z(lbw, ubw)
        z0 = st.from_layout(guess_w)
        if self.torque_guess == "hold":
            # the planner's guess with the hold torque g(q_k) at its knots instead of zero: the
            # integrator then starts near rest (with zero torque the arm falls within an interval
            # and the envelope rows at the substep points start 100 Nm outside)
            parts = st.unpack(z0)
            model = arm_model(self.robot)
            hold = np.array([np.asarray(model.gravity(q, req.payload)).ravel() for q in parts["X"][:, :3]])
            ubar = np.clip(hold / self.robot.u_max, -1.0, 1.0)
            z0 = np.clip(st.pack(parts["durations"], parts["X"], ubar), lbz, ubz)
        return st, z0, lbz, ubz, self.planner._parameters(req)

    def solve(self, req: PlanRequest, warm_start: np.ndarray | None = None, name: str | None = None) -> ShootingResult:
        """Solve cold from the planner's guess, or (``warm_start``: a previous solution z of the
        same structure, clipped into the new bounds) with the warm fatrop pass; ``name``: another
        of the collocation's passes ("fatrop_refine": the warm barrier, the cold tolerance and cap)."""
        st, z0, lbz, ubz, par = self.problem(req)
        name = name or ("fatrop" if warm_start is None else "fatrop_warm")
        if warm_start is not None:
            z0 = np.clip(warm_start, lbz, ubz)
        solver = st.solver(name)
        t0 = time.perf_counter()
        sol = solver(x0=z0, p=par, lbx=lbz, ubx=ubz, lbg=st.lbg, ubg=st.ubg)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        z = np.asarray(sol["x"]).ravel()
        viol = violation(st, z, par, lbz, ubz)
        plan = to_plan(st, z, par, req.validated(self.robot), self.robot)
        return ShootingResult(z, plan, bool(stats.get("success", False)), int(stats.get("iter_count", 0)),
                              elapsed, float(sol["f"]) / OBJECTIVE_SCALE, viol, stats)


def violation(st: ShootingTranscription, z: np.ndarray, par: np.ndarray, lbz: np.ndarray, ubz: np.ndarray) -> float:
    """Largest violation of the NLP's rows and box bounds at z."""
    g = np.asarray(st.funcs["g"](z, par)).ravel()
    v = max(np.maximum(st.lbg - g, 0.0).max(initial=0.0), np.maximum(g - st.ubg, 0.0).max(initial=0.0),
            np.maximum(lbz - z, 0.0).max(initial=0.0), np.maximum(z - ubz, 0.0).max(initial=0.0))
    return float(v) if np.isfinite(v) else float("inf")


def to_plan(st: ShootingTranscription, z: np.ndarray, par: np.ndarray, req: PlanRequest, robot: Robot) -> Plan:
    """A :class:`Plan` of the solution: the knots, linear torque, and as its interpolant the
    polynomial through the integrator's states at the ``substeps + 1`` equally spaced substep
    points of each interval (``colloc_tau`` = 0, 1/substeps, .., 1)."""
    parts = st.unpack(z)
    pts = st.substep_states(z, par)
    X = parts["X"]
    return Plan(status="pending", message="", task=req.task, payload_kg=req.payload,
                t=st.times(parts["durations"]), q=X[:, :3].copy(), qd=X[:, 3:].copy(),
                u=parts["Ubar"] * robot.u_max, colloc_tau=np.linspace(0.0, 1.0, st.substeps + 1),
                colloc_q=pts[:, :, :3].copy(), colloc_qd=pts[:, :, 3:].copy(), request=req.to_dict(),
                torque_interpolation="linear", release_index=st.release_knot)


def _rk4_function(robot: Robot) -> ca.Function:
    """One RK4 step (x, u0, udot, dt, payload) -> x of the true dynamics under a linear torque."""
    model = arm_model(robot)
    x, u0, du = ca.SX.sym("x", 6), ca.SX.sym("u0", 3), ca.SX.sym("du", 3)
    dt, m = ca.SX.sym("dt"), ca.SX.sym("m")

    def f(xx: Any, uu: Any) -> Any:
        return ca.vertcat(xx[3:], model.forward_dynamics(xx[:3], xx[3:], uu, m))

    k1 = f(x, u0)
    k2 = f(x + dt / 2 * k1, u0 + dt / 2 * du)
    k3 = f(x + dt / 2 * k2, u0 + dt / 2 * du)
    k4 = f(x + dt * k3, u0 + dt * du)
    return ca.Function("rk4", [x, u0, du, dt, m], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)]).expand()


def forward_simulation(plan: Plan, robot: Robot, dt_s: float = 5e-4) -> dict[str, Any]:
    """The planned (linear) torque applied to the true rigid dynamics, RK4 with steps of about
    ``dt_s``, two ways: every interval from its own knot (``dense``: samples (m, 3) of t, q, qd,
    qdd, u, udot of these per-interval simulations, for the limit check; ``defect_q_rad``,
    ``defect_qd_rad_s``: the largest gap at the next knot, as ``planner.interval_error``) and the
    whole plan open loop from its start (``open_loop_q_rad``, ``open_loop_qd_rad_s``: the largest
    gap to the knots; ``end_q_rad``, ``end_qd_rad_s``: at the last knot)."""
    model = arm_model(robot)
    rk4 = _rk4_function(robot)
    N = len(plan.t) - 1
    h = np.diff(plan.t)
    n_steps = int(np.ceil(h.max() / dt_s))
    step = h / n_steps
    rate = np.diff(plan.u, axis=0) / h[:, None]                  # (N, 3) Nm/s
    rk4_map = rk4.map(N)
    xs = np.hstack([plan.q[:-1], plan.qd[:-1]]).T                # (6, N)
    us = plan.u[:-1].T.copy()
    samples_x, samples_u, samples_t = [xs], [us], [plan.t[:-1][None, :]]
    for i in range(n_steps):
        xs = np.asarray(rk4_map(xs, us, rate.T, step[None, :], plan.payload_kg))
        us = us + rate.T * step[None, :]
        samples_x.append(xs)
        samples_u.append(us)
        samples_t.append((plan.t[:-1] + (i + 1) * step)[None, :])
    target = np.hstack([plan.q[1:], plan.qd[1:]]).T
    gap = np.abs(xs - target)
    # dense samples, interval by interval (an interval's end is the next one's start: dropped)
    X = np.stack(samples_x[:-1], axis=0).transpose(2, 0, 1).reshape(-1, 6)    # (N * n_steps, 6)
    U = np.stack(samples_u[:-1], axis=0).transpose(2, 0, 1).reshape(-1, 3)
    T = np.concatenate(samples_t[:-1], axis=0).T.reshape(-1)
    UD = np.repeat(rate, n_steps, axis=0)
    fd = model.forward_dynamics.map(len(T))
    QDD = np.asarray(fd(X[:, :3].T, X[:, 3:].T, U.T, plan.payload_kg)).T
    dense = {"t": T, "q": X[:, :3], "qd": X[:, 3:], "qdd": QDD, "u": U, "udot": UD}
    # open loop from the start
    x = np.concatenate([plan.q[0], plan.qd[0]])
    worst_q = worst_qd = 0.0
    for k in range(N):
        u = plan.u[k].copy()
        for _ in range(n_steps):
            x = np.asarray(rk4(x, u, rate[k], step[k], plan.payload_kg)).ravel()
            u = u + rate[k] * step[k]
        worst_q = max(worst_q, float(np.abs(x[:3] - plan.q[k + 1]).max()))
        worst_qd = max(worst_qd, float(np.abs(x[3:] - plan.qd[k + 1]).max()))
    return {"dense": dense, "defect_q_rad": float(gap[:3].max()), "defect_qd_rad_s": float(gap[3:].max()),
            "open_loop_q_rad": worst_q, "open_loop_qd_rad_s": worst_qd,
            "end_q_rad": float(np.abs(x[:3] - plan.q[-1]).max()),
            "end_qd_rad_s": float(np.abs(x[3:] - plan.qd[-1]).max())}
