"""Re-planning in the loop (issue 14, item 2): re-solve the rest of a task during its execution.

Shrinking horizon, as a model-predictive controller, on the grid of the newest solution (the
*iterate*: the plan in force, a segment published, or a step not used). At every sample:

1. the splice is the iterate's first knot at least ``lead`` after the newest measured state's
   stamp (``lead`` covers the solve, the transport and the tracker's gains; the iterate's own
   start if it is still that far ahead: the same knot iterated again);
2. the measured state is predicted to the splice with the tracking error held on the plan in
   force: ``x_splice = x_ref(t_splice) + (x_meas - x_ref(t_meas))`` (the TV-LQR only shrinks the
   error over 40 ms; holding it is the conservative guess and makes the reference jump at the
   splice exactly the tracking error); the new problem's start is fixed to it and its first knot
   torque to the in-force feedforward there (a full solve: within ``U0_BAND_NM``);
3. the current target, payload, force direction (gravity plus the estimated external force:
   :meth:`purpose_planner.planner.Planner._parameters`) and the external force itself are the
   problem's parameters, the duration free within ``[0.5, 1.5] x`` the remaining time. The
   force is in the dynamics, M qdd + C qd + g = u + J' F_ext (``FORCE_DYNAMICS``: every re-plan's
   transcription has the term, zero force included, so one structure per grid serves whatever
   the estimate is), so a held force's torque is in the new feedforward;
4. ``method="rti"`` (the real-time iteration, acados-style): the problem is the iterate's
   remaining intervals (a grid per length, built at warm-up), warm-started from the iterate's
   own polynomials on the same intervals (no defects but the start's offset, faded out) and its
   multipliers shifted with it (:func:`shift_multipliers`); one SQP step whose QP is condensed
   per stage and solved by HPIPM (:class:`CondensedRti`), with a trust radius and backtracking.
   A moved target or a step far from feasible makes the next sample a full solve,
   ``fallback_lead_s`` ahead. The fast task (a throw to its release, a braking phase after it)
   shrinks its throw: the release stays a knot of the grid (the iterate's release less the
   splice's knot), the braking phase keeps its intervals and its own duration bounds, and the
   release knot's rows and cost enter the condensed QP as that stage's own; it is re-planned by
   real-time iterations only (no full fallback), and not past ``MIN_INTERVALS`` before the release.
   ``method="full"``: the warm interior-point pass to convergence on
   the task's grid over the remaining time (the old polynomials re-gridded: one solver per
   structure);
5. the result is checked lean (constraint violation, the 1 ms limits; not the one-off plan's
   metrics and RK4 consistency check, which cost more than the period).

The result is a :class:`~purpose_planner.plan.Plan` whose ``t = 0`` is the splice. This module is
ROS-free; the planner node runs it at ``replan_rate_hz`` (``purpose_planner/replan_loop.py``) and
publishes the trajectory with ``header.stamp`` = the splice time. Measured: docs/graph.md
"Re-planning".
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from purpose_planner.arm import is_spatial
from purpose_planner.collocation import OBJECTIVE_SCALE, Transcription, bounds, state_box
from purpose_planner.manipulability import fk_np, jacobian_np
from purpose_planner.plan import Plan
from purpose_planner.planner import Planner, limit_excess
from purpose_planner.tasks import PlanRequest

METHODS = ("rti", "full")
SPLICES = ("time", "knot")
# splice "time": the real-time iteration's first interval runs from the splice to the iterate's
# next knot; the new problem is on free intervals with the scales fixed by bounds (the first
# interval's own, the rest equal), which the free-interval transcription is built for. A first
# interval shorter than this fraction of the iterate's interval there moves the splice onto that
# knot (< 1 ms later: in force a lead after the state, to the tick). Measured (strong lift, one
# step from the one-off plan 2 mrad off, a splice before each of 8 knots): first intervals of
# 0.005, 0.01, 0.03, 0.1 and 0.3 h gave 8, 7, 7, 7 and 7 usable steps (the worst 0.011-0.026);
# their guesses start 0.03-0.25 off (the old polynomial's own collocation error near its end).
# Merging a short one into the next interval instead broke the Bernstein rows by up to 32 (the
# guess's polynomial over two of the old pieces).
MIN_FIRST_INTERVAL = 0.005
SPLICE_SCALES = (MIN_FIRST_INTERVAL, 1.0)   # the transcription's option (the scales are fixed per sample)
# A real-time iteration is not converged by construction; it is used if the NLP's constraints
# hold to this (the dynamics' defects are second order in the step; rows in Nm and rad/s) and the
# 1 ms plan is within its limits. Measured (strong lift, 3 mrad start error): the first step off
# the shifted plan leaves 1.3e-3, and its plan's RK4 interval error (3.07e-4 rad) is that of the
# converged one (3.09e-4 rad, violation 1.6e-6): below 1e-2 the defects are not what limits it.
RTI_MAX_VIOLATION = 1e-2
RTI_MAX_STEP = 0.25   # the real-time iteration's trust radius (largest change of any scaled variable)
RTI_BACKTRACKS = 4
# a step not used this far from feasible: the next sample re-solves fully (``replan(full=True)``)
RTI_FALLBACK_VIOLATION = 0.05
U0_BAND_NM = 0.5   # the first knot torque within this of the feedforward in force at the splice
FULL_MAX_VIOLATION = 1e-5
DURATION_RANGE = (0.5, 1.5)  # the remaining duration's bounds, x the plan in force's remaining time
MIN_DURATION_S = 0.05
# The target moved by more than this from the in-force plan's end: the guess's end is bent to a
# pose at the new target (a moved target from the extended upright pose did not converge in 6 of
# 6 samples from the shifted plan alone: the end-point constraint is singular there).
RETARGET_MIN_M = 1e-3
MIN_INTERVALS = 3   # the shrinking horizon's shortest grid (the request's GRID_MIN)
# Re-plans put the (estimated) external force into the dynamics (J' F_ext; issue 14's pull): one
# transcription per grid with F_ext a parameter, built at warm-up (zero force: the same numbers as
# the NLP without the term, J' 0 = 0).
FORCE_DYNAMICS = True


@dataclass(frozen=True)
class ReplanOptions:
    """Re-planning options (the planner node's ``replan_*`` parameters).

    Attributes:
        rate_hz: re-plan samples per second.
        lead_s: the time from the measured state's stamp to the splice (splice "time": exactly;
            "knot": the first knot at least this far ahead), s: covers the sample, the transport
            and the tracker's gains; a plan that reaches the tracker after its splice is dropped.
            The default 0.045 s puts a segment in force within the 0.05 s period of 20 Hz; measured
            in the graph (2026-12-24, the new machine, quiet): state -> ready p50 0.026 s, p99
            0.06 s, 9-12 % of the segments ready too late and dropped (2-5 % before samples on a
            pending segment were planned: fewer splices); with both cores busy 32 %, where 10 Hz
            with 0.08 s drops 1 of 78 (docs/graph.md "State -> new trajectory in force within the
            period"). On a loaded machine use more (0.5 s held at load 6-9 on the
            old one, where a step took 0.14 s).
        method: "rti" (one condensed SQP step per sample, HPIPM; the default: measured better, 0.09
            vs 0.39 s median and usable in 93 % of the samples) or "full" (a converged warm re-solve).
        min_remaining_s: below this remaining time of the plan in force, re-planning stops (the
            tail runs as planned; the tracker then holds).
        fallback_lead_s: "rti": a sample that must re-solve fully (the target moved: the guess bent
            to the new end has defects one step does not remove; or steps far from feasible)
            splices at least this after its state. 0.4 s: a warm full re-solve takes 0.07-0.08 s
            offline and up to 0.25 s in the graph on the new machine (on the old, loaded one it took
            0.5-1.45 s and 1.2 s was the default).
        rti_steps: "rti": at most this many SQP steps in one sample while the step is not usable
            and the sample has used under ``rti_step_budget`` x the lead (a second step only when
            the first left the rows above ``RTI_MAX_VIOLATION``: near an active speed cap or range
            bound one step leaves 0.01-0.25; measured in docs/graph.md "Re-planning").
        rti_step_budget: the fraction of the lead a sample may have used and still take a further
            step (the rest is the transport and the tracker's gains).
        rti_u0_band_nm: "rti": a step whose QP fails with the first knot torque fixed to the
            feedforward in force at the splice is taken again with it free within this, Nm (0:
            never). Fixed, a splice on an active speed cap made HPIPM's QP infeasible (its
            100-iteration cap, violation 0.26-0.32 after the step, 7 samples in a row on the strong
            lift's joint-2 cap); the band bounds the feedforward's jump at the splice.
        splice: "rti": "time" (the default) splices exactly ``lead_s`` after the state, the first
            interval shortened to reach the iterate's next knot (the plan in force is in force a
            lead after its state); "knot": at the iterate's first knot at least ``lead_s`` ahead
            (in force a lead plus up to one interval, 0.17 s on the strong lift's 20, after it).
    """

    rate_hz: float = 20.0
    lead_s: float = 0.045
    method: str = "rti"
    min_remaining_s: float = 0.25
    fallback_lead_s: float = 0.4
    rti_steps: int = 3
    rti_step_budget: float = 0.25
    rti_u0_band_nm: float = 0.2
    splice: str = "time"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"replan method must be one of {METHODS}, got {self.method!r}")
        if self.splice not in SPLICES:
            raise ValueError(f"replan splice must be one of {SPLICES}, got {self.splice!r}")
        if not (0.0 < self.rate_hz <= 200.0 and 0.0 < self.lead_s < 2.0 and self.min_remaining_s >= 0.0
                and self.rti_steps >= 1 and 0.0 < self.rti_step_budget <= 10.0
                and 0.0 <= self.rti_u0_band_nm <= U0_BAND_NM):
            raise ValueError(f"bad replan options: {self}")


@dataclass
class InForce:
    """The plan the tracker follows and when its ``t = 0`` is (the states' clock, s)."""

    plan: Plan
    start_s: float
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None


@dataclass
class ReplanResult:
    """One re-plan sample.

    Attributes:
        ok: the plan can be published.
        plan: the new plan (``t = 0`` at the splice), or None.
        splice_s: its start, the states' clock, s.
        state_stamp_s: the measured state it started from.
        solve_s: wall time of the solver pass; total_s: of the whole sample (incl. sampling).
        jump_q_rad, jump_qd_rad_s, jump_u_nm: largest |new - in force| at the splice (reference
            position, speed, feedforward); the position and speed jumps are the tracking error.
        status: "ok" or why not (solver status, "limit_violation", "horizon_ended").
    """

    ok: bool
    plan: Plan | None
    splice_s: float
    state_stamp_s: float
    solve_s: float = 0.0
    total_s: float = 0.0
    iterations: int = 0
    violation: float = float("nan")
    jump_q_rad: float = float("nan")
    jump_qd_rad_s: float = float("nan")
    jump_u_nm: float = float("nan")
    status: str = "ok"
    lam: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    knot: int | None = None      # the iterate's knot the splice is on (splice "time": its first interval's end)
    intervals: int = 0           # the new plan's intervals (rti: the iterate's less ``knot``)
    detail: dict[str, Any] = field(default_factory=dict)   # the real-time iteration's timings
    candidate: Plan | None = field(default=None, repr=False)  # rti: this step's iterate (used or not)
    method: str = ""             # the solve this sample ran ("rti", or "full": its fallback)


def rti_planner(planner: Planner, splice: str) -> Planner:
    """The planner whose transcriptions the real-time iterations run on: splice "time", the
    free-interval sibling of ``planner`` (the first interval shortened); "knot", ``planner``."""
    return planner.free_interval_planner(SPLICE_SCALES) if splice == "time" else planner


def warm_up(planner: Planner, request: PlanRequest, method: str, splice: str = "time") -> None:
    """Build the re-plan pass of ``request``'s transcription (outside any timed sample; "rti": of
    every grid of the shrinking horizon, ~1-3 s each, on :func:`rti_planner`'s transcriptions),
    and, for a target at full reach (the fixed extended pose), that of a target inside the reach
    too: a target moved there is another problem structure, whose build (1-2 s) at the move made
    the first re-plan miss its splice."""
    req = request.validated(planner.robot)
    reqs = [req]
    tr = planner._transcription(req, FORCE_DYNAMICS)
    if tr.fixed_final_pose and req.task != "fast":
        x, y = req.target
        k = (planner.robot.reach_m - 0.05) / max(float(np.hypot(x, y)), 1e-9)
        reqs.append(replace(req, target_m=(k * x, k * y)).validated(planner.robot))
    for r in reqs:
        tr = planner._transcription(r, FORCE_DYNAMICS)
        if tr.phases is not None:
            continue
        if method == "full":
            if r.task != "fast":   # (the fast task is re-planned by real-time iterations only)
                tr.solver(_full_pass(planner))
            continue
        # the shrinking horizon: every grid from the task's down to MIN_INTERVALS intervals (the
        # fast task's throw: its braking phase stays); the full fallback's pass on the task's grid
        if r.task != "fast":
            tr.solver(_full_pass(planner))
        rp = rti_planner(planner, splice)
        for n in range(r.grid, MIN_INTERVALS - 1, -1):
            rti_solver(rp._transcription(replace(r, grid=n).validated(planner.robot), FORCE_DYNAMICS))


def _full_pass(planner: Planner) -> str:
    first = planner.options.passes[0]
    return first + "_warm" if first in ("fatrop", "ipopt") else first


def shifted_guess(tr: Transcription, plan: Plan, t_from: float, duration_s: float, x0: np.ndarray,
                  u0: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """w of ``plan`` from its time ``t_from`` over ``duration_s`` on ``tr``'s grid (one phase),
    its start replaced by ``x0`` and first knot torque by ``u0`` (Nm): the old polynomials
    re-gridded onto other intervals (defects of 1-5 Nm; the full solve's guess on the task's grid,
    which needs no solver per grid)."""
    N, d = tr.grid, tr.degree
    T_old = plan.duration_s
    # the remaining part of the old plan, stretched onto the new duration
    scale = max(T_old - t_from, 1e-6) / duration_s
    s_knots = np.arange(N + 1) / N
    s_col = (np.arange(N)[:, None] + tr.tau[None, 1:]) / N
    t_knots = plan.t[0] + t_from + scale * duration_s * s_knots
    t_col = plan.t[0] + t_from + scale * duration_s * s_col.ravel()
    kn = plan.sample_many(t_knots)
    co = plan.sample_many(t_col)
    X = np.hstack([kn["q"], kn["qd"] * scale])
    Xc = np.concatenate([co["q"], co["qd"] * scale], axis=1).reshape(N, d, 2 * tr.n_joints)
    # the start's offset fades out along the horizon (the error the tracker removes)
    offset = x0 - X[0]
    X = X + (1.0 - s_knots)[:, None] * offset
    Xc = Xc + (1.0 - s_col)[:, :, None] * offset[None, None, :]
    U = kn["u"] / u_max
    n_uk = tr.n_torque_knots
    U = U[:n_uk] if n_uk <= N + 1 else np.vstack([U, U[-1:]])
    U[0] = u0 / u_max
    return tr.pack(np.array([duration_s]), X, Xc, U)


def strong_pose_at(robot: Any, target_m: np.ndarray, q_ref: np.ndarray, force_dir: np.ndarray) -> np.ndarray | None:
    """A pose reaching ``target_m`` near ``q_ref`` (a planar arm of any number of joints), the one
    of a few elbow seeds (joints 2.. bent by +-0.3 rad: all one way, all the other, alternating
    both ways) that needs the least normalised joint torque to hold a unit force along
    ``force_dir`` (None: none reached)."""
    L = robot.lengths_m
    n = len(L)
    alt = (-1.0) ** np.arange(n - 1)
    best: tuple[float, np.ndarray] | None = None
    for signs in (np.ones(n - 1), -np.ones(n - 1), alt, -alt):
        q = np.asarray(q_ref, float) + np.r_[0.0, 0.3 * signs]
        for _ in range(60):  # damped least squares, pulled towards q_ref in the null space
            J = jacobian_np(q, L)[0]
            e = np.asarray(target_m, float) - fk_np(q, L)[0]
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(2), e)
            null = np.eye(n) - np.linalg.pinv(J) @ J
            q = q + dq + 0.1 * null @ (np.asarray(q_ref, float) - q)
        q = np.clip(q, robot.q_min, robot.q_max)
        if np.linalg.norm(fk_np(q, L)[0] - target_m) > 1e-5:
            continue
        cost = float(np.linalg.norm(jacobian_np(q, L)[0].T @ force_dir / robot.u_max))
        if best is None or cost < best[0]:
            best = (cost, q)
    return None if best is None else best[1]


def retarget_guess(tr: Transcription, w: np.ndarray, q_end: np.ndarray) -> np.ndarray:
    """``w`` with its knots and collocation positions bent smoothly (zero at the start, full at
    the end) so that its end pose is ``q_end``."""
    parts = tr.unpack(w)
    X, Xc = parts["X"].copy(), parts["Xc"].copy()
    N = tr.grid
    n = tr.n_joints
    off = np.r_[np.asarray(q_end, float) - X[-1, :n], np.zeros(n)]
    s_k = np.arange(N + 1) / N
    s_c = (np.arange(N)[:, None] + tr.tau[None, 1:]) / N
    X = X + (3 * s_k**2 - 2 * s_k**3)[:, None] * off
    Xc = Xc + (3 * s_c**2 - 2 * s_c**3)[:, :, None] * off[None, None, :]
    return tr.pack(parts["durations"], X, Xc, parts["Ubar"], parts.get("s"))


# ---------------------------------------------------------------------------------------------
# The real-time iteration, acados-style: one SQP step whose QP has the OCP's stage structure and
# is solved by HPIPM. The collocation values of an interval are eliminated inside its stage (as
# acados' collocation integrators do): the 6 d collocation rows determine them from the knot state
# and the interval's torque, so HPIPM sees per stage only x = [q, qd, T, ubar_k] and the knot
# torque ubar_k+1 (13 variables instead of 43) and the inequality rows (Bernstein and envelope).
RTI_QP = "rti_condensed"
# HPIPM on the condensed QP (measured, strong lift, 20 intervals, load 6): mode "speed" does not
# converge (100 iterations); "robust" with the previous step's primal-dual point (warm_start 2)
# takes ~40 iterations where a cold start takes ~90.
HPIPM_OPTIONS: dict[str, Any] = {"iter_max": 100, "warm_start": 2, "mode": "robust"}
HESSIAN_MIN_EIG = 1e-6   # each stage's condensed Hessian block: eigenvalues mirrored, at least this
ZERO_WIDTH = 1e-8         # equalities given to HPIPM as [v - eps, v + eps] (an IPM needs an interior)


class CondensedRti:
    """One real-time iteration on a transcription (built once per transcription: ~1-3 s).

    The full NLP's stage blocks (Jacobian rows of stage k over its variables, the Lagrangian's
    Hessian block, which is block-diagonal per stage here) come from the transcription's stage
    functions (one per phase, expanded); the collocation values are condensed out per stage in
    numpy, the QP goes to CasADi's HPIPM interface with its stage dimensions given (N, nx, nu, ng),
    and the step and the multipliers of all rows (the collocation rows' from the stationarity in
    those values) are expanded back. ``step`` returns the new z, lam_x, lam_g and timings.

    Knots with rows of their own (the fast task's release knot: its EE velocity along 45 deg, and
    its cost R_v / |pd|^2) get them as the stage's extra general rows on the knot state, their
    cost's gradient and Hessian added to the stage's blocks (:meth:`_knot_function`), so a task
    with a braking phase after its release is iterated like a one-phase one."""

    def __init__(self, tr: Transcription) -> None:
        S = tr.structure
        N = int(S["N"])
        nx, nu = int(S["nx"][0]), int(S["nu"][0])
        n_q = tr.n_joints
        nc = 2 * n_q * tr.degree
        ng = [int(v) for v in S["ng"]]
        if tr.phases is not None:
            raise ValueError("the real-time iteration does not handle a request's phases")
        self.N, self.nx, self.nc, self.nv, self.ng = N, nx, nc, nu - nc, ng
        self.min_eig = HESSIAN_MIN_EIG
        self.ny = ny = nx + self.nv
        nlp = tr.nlp
        n, m = int(nlp["x"].shape[0]), int(nlp["g"].shape[0])
        self.col0 = [k * (nx + nu) for k in range(N + 1)]
        self.row0 = [int(v) for v in np.r_[0, np.cumsum([nx + ng[k] for k in range(N)])]]
        ns = nx + nu
        # The stage functions, one per phase (every interval of a phase calls the same one; built
        # in ~0.1 s, where the derivatives of the whole expanded NLP took 2-7 s per grid).
        funcs = _stage_functions(nlp)
        phase_of = [tr.phase_of(k) for k in range(N)]
        n_path = int(funcs[0].size1_out(1))
        for f in funcs.values():
            if f.size1_out(1) != n_path or f.size1_in(0) != nx or f.size1_in(1) != nu:
                raise ValueError("the real-time iteration needs the same stage rows in every phase")
        if sorted(funcs) != sorted(set(phase_of)):
            raise ValueError(f"stage functions {sorted(funcs)} for the phases {sorted(set(phase_of))}")
        self.extra = [ng[k] - n_path for k in range(N)]
        if min(self.extra) < 0 or self.extra[0] != 0:
            raise ValueError("unexpected rows at the start knot")
        nr = nx + n_path
        self.nr = nr
        xs_, us_ = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        ps, lam = ca.SX.sym("p", nlp["p"].shape[0]), ca.SX.sym("lam", nr)
        v = ca.vertcat(xs_, us_)
        # per phase: its stage blocks mapped over its (contiguous) stages
        self.stage_maps: list[tuple[Any, int, int]] = []
        for p in sorted(funcs):
            nxt, path, cost = funcs[p](xs_, us_, ps)
            rows = ca.vertcat(-nxt, path)          # the gap rows x_k+1 - next(x_k, u_k), less x_k+1
            lag = OBJECTIVE_SCALE * cost + ca.dot(lam, rows)
            blocks = ca.Function(f"rti_stage{p}", [xs_, us_, ps, lam], [
                nxt, path, OBJECTIVE_SCALE * ca.gradient(cost, v), ca.densify(ca.jacobian(rows, v)),
                ca.densify(ca.hessian(lag, v)[0])]).expand()
            ks = [k for k in range(N) if phase_of[k] == p]
            if ks != list(range(ks[0], ks[-1] + 1)):
                raise ValueError("a phase's stages are not contiguous")
            self.stage_maps.append((blocks.map(len(ks), "serial"), ks[0], ks[-1] + 1))
        # the NLP's f and g with every variable but one knot's a constant (CasADi folds the rest)
        fg = ca.Function("fg", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).expand()
        # the last knot: its rows and costs (the time, the hand-over to the hold)
        xN, lamN = ca.SX.sym("xN", nx), ca.SX.sym("lamN", m - self.row0[N])
        f_end, g_all = fg(ca.vertcat(ca.DM.ones(self.col0[N]), xN), ps)
        g_end = g_all[self.row0[N]:]
        # the first knot's own cost (the hand-over from the hold): the NLP's f with stage 0's
        # variables free, less stage 0's cost
        x0s, u0s = ca.SX.sym("x0", nx), ca.SX.sym("u0", nu)
        f_0 = (fg(ca.vertcat(x0s, u0s, ca.DM.ones(n - ns)), ps)[0]
               - OBJECTIVE_SCALE * funcs[phase_of[0]](x0s, u0s, ps)[2])
        self.start = ca.Function("rti_start", [x0s, u0s, ps], [
            ca.gradient(f_0, x0s), ca.densify(ca.hessian(f_0, x0s)[0])])
        self.end = ca.Function("rti_end", [xN, ps, lamN], [
            g_end, ca.gradient(f_end, xN), ca.densify(ca.jacobian(g_end, xN)),
            ca.densify(ca.hessian(f_end + ca.dot(lamN, g_end), xN)[0])])
        # inner knots with rows of their own: (k, their NLP rows, the knot function)
        self.knots: list[tuple[int, np.ndarray, Any]] = []
        for k in range(1, N):
            if self.extra[k]:
                rows_k = self.row0[k] + nr + np.arange(self.extra[k])
                self.knots.append((k, rows_k, self._knot_function(fg, funcs[phase_of[k]], k, rows_k, n, nx, nu, ps)))
        eq = np.asarray(S["equality"], bool)
        for k in range(N):   # the gap rows, then the collocation rows: equalities
            if not eq[self.row0[k]:self.row0[k] + nx + nc].all():
                raise ValueError("unexpected row layout of the transcription")
        # stage rows the QP keeps: the gap rows and the rows after the collocation rows, then the
        # knot's own rows
        self.rest = np.r_[np.arange(nx), np.arange(nx + nc, nr)]
        self.nrow = nrow = len(self.rest)
        self.std_rows = np.array([self.row0[k] + np.arange(nr) for k in range(N)])       # (N, nr)
        self.qrow0 = [int(v) for v in np.r_[0, np.cumsum([nrow + e for e in self.extra])]]
        self.qp_std = np.array([self.qrow0[k] + np.arange(nrow) for k in range(N)])      # (N, nrow)
        # the condensed QP's sparsity: dense stage blocks; the gap rows negated (-I on x_k+1)
        nz = N * ny + nx
        hr, hc, ar, ac = [], [], [], []
        for k in range(N + 1):
            s = ny if k < N else nx
            ii, jj = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
            hr.append((k * ny + ii).ravel())
            hc.append((k * ny + jj).ravel())
        for k in range(N):
            ii, jj = np.meshgrid(np.arange(nrow), np.arange(ny), indexing="ij")
            ar.append((self.qrow0[k] + ii).ravel())
            ac.append((k * ny + jj).ravel())
            ar.append(self.qrow0[k] + np.arange(nx))
            ac.append((k + 1) * ny + np.arange(nx))
            if self.extra[k]:
                ii, jj = np.meshgrid(np.arange(self.extra[k]), np.arange(nx), indexing="ij")
                ar.append((self.qrow0[k] + nrow + ii).ravel())
                ac.append((k * ny + jj).ravel())
        if ng[N]:
            ii, jj = np.meshgrid(np.arange(ng[N]), np.arange(nx), indexing="ij")
            ar.append((self.qrow0[N] + ii).ravel())
            ac.append((N * ny + jj).ravel())
        self.nqrow = self.qrow0[N] + ng[N]
        self.nz = nz
        self.h_sp, self.h_perm = _sparsity(np.concatenate(hr), np.concatenate(hc), nz, nz)
        self.a_sp, self.a_perm = _sparsity(np.concatenate(ar), np.concatenate(ac), self.nqrow, nz)
        self.conic = ca.conic("rti_qp", "hpipm", {"h": self.h_sp, "a": self.a_sp}, {
            "N": N, "nx": [nx] * (N + 1), "nu": [self.nv] * N + [0],
            "ng": [nrow - nx + e for e in self.extra] + [ng[N]], "error_on_fail": False,
            "hpipm": dict(HPIPM_OPTIONS)})
        keep: list[int] = []
        for k in range(N):
            c0 = self.col0[k]
            keep += list(range(c0, c0 + nx)) + list(range(c0 + nx + nc, c0 + ns))
        keep += list(range(self.col0[N], n))
        self.keep = np.array(keep)
        self._last: tuple[tuple[np.ndarray, ...], tuple[Any, ...]] | None = None   # step(): the last QP

    @staticmethod
    def _knot_function(fg: Any, stage: Any, k: int, rows_k: np.ndarray, n: int, nx: int, nu: int, ps: Any) -> Any:
        """Knot k's own rows and cost as a function of its state alone: the NLP's f and g with
        every other variable a constant (1), less stage k's cost (which has its own blocks).
        Returns (rows, cost gradient, rows' Jacobian, Hessian of cost + lam' rows)."""
        xk, lam = ca.SX.sym(f"x{k}", nx), ca.SX.sym(f"lam{k}", len(rows_k))
        c0 = k * (nx + nu)
        ones_u = ca.DM.ones(nu)
        f, g = fg(ca.vertcat(ca.DM.ones(c0), xk, ones_u, ca.DM.ones(n - c0 - nx - nu)), ps)
        f_k = f - OBJECTIVE_SCALE * stage(xk, ones_u, ps)[2]
        g_k = g[[int(r) for r in rows_k]]
        return ca.Function(f"rti_knot{k}", [xk, ps, lam], [
            g_k, ca.gradient(f_k, xk), ca.densify(ca.jacobian(g_k, xk)),
            ca.densify(ca.hessian(f_k + ca.dot(lam, g_k), xk)[0])])

    def _qp_rows(self, v: np.ndarray) -> np.ndarray:
        """Values on the full rows -> on the QP's rows (gap rows negated)."""
        nx = self.nx
        out = np.empty(self.nqrow)
        st = v[self.std_rows][:, self.rest].copy()
        st[:, :nx] *= -1.0
        out[self.qp_std.ravel()] = st.ravel()
        for k, rows_k, _ in self.knots:
            out[self.qrow0[k] + self.nrow: self.qrow0[k + 1]] = v[rows_k]
        out[self.qrow0[self.N]:] = v[self.row0[self.N]:]
        return out

    def _matrices(self, z: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray, par: np.ndarray, lbg: np.ndarray,
                  ubg: np.ndarray) -> tuple[Any, ...]:
        """The step's condensed QP at ``z`` (its matrices, gradient and row bounds) and what the
        expansion needs: (T, o, H, grs, R, Ec, h_vals, a_vals, qg, lba, uba, t_eval)."""
        N, nx, nc, nv, ny = self.N, self.nx, self.nc, self.nv, self.ny
        ns, nr, nrow = nx + nc + nv, self.nr, self.nrow
        t0 = time.perf_counter()
        zs = z[: N * ns].reshape(N, ns)
        lgs = lam_g[self.std_rows]
        outs = [[np.asarray(o) for o in fn(zs[a:b, :nx].T, zs[a:b, nx:].T, par, lgs[a:b].T)]
                for fn, a, b in self.stage_maps]
        nxt, path, grc, Jb, Hb = (np.concatenate([o[i] for o in outs], axis=1) for i in range(5))
        rN = self.row0[N]
        g_end, grad_end, JN, HN = (np.asarray(o) for o in self.end(z[self.col0[N]:], par, lam_g[rN:]))
        x_next = np.vstack([zs[1:, :nx], z[self.col0[N]:][None, :]])
        gs = np.concatenate([x_next - nxt.T, path.T], axis=1)          # (N, rows)
        grs = grc.T.copy()                                               # (N, stage vars)
        g0, H0 = (np.asarray(o) for o in self.start(zs[0, :nx], zs[0, nx:], par))
        grs[0, :nx] += g0.ravel()
        J = Jb.reshape(nr, N, ns).transpose(1, 0, 2)
        H = Hb.reshape(ns, N, ns).transpose(1, 0, 2).copy()
        H[0, :nx, :nx] += H0
        knot_vals = []
        for k, rows_k, fn in self.knots:
            gk, gradk, Jk, Hk = (np.asarray(o) for o in fn(zs[k, :nx], par, lam_g[rows_k]))
            grs[k, :nx] += gradk.ravel()
            H[k, :nx, :nx] += Hk
            knot_vals.append((k, rows_k, gk.ravel(), Jk))
        grad = np.concatenate([grs.ravel(), grad_end.ravel()])
        t_eval = time.perf_counter() - t0
        xs, cs, vs = slice(0, nx), slice(nx, nx + nc), slice(nx + nc, ns)
        E = J[:, nx:nx + nc, :]                                # collocation rows
        Ec = E[:, :, cs]
        rhs = np.concatenate([gs[:, nx:nx + nc, None], E[:, :, xs], E[:, :, vs]], axis=2)
        M = np.linalg.solve(Ec, rhs)                           # dc = -(Me + Mx dx + Mv dv)
        T = np.zeros((N, ns, ny))
        T[:, xs, :nx] = np.eye(nx)
        T[:, cs, :] = -M[:, :, 1:]
        T[:, vs, nx:] = np.eye(nv)
        o = np.zeros((N, ns))
        o[:, cs] = -M[:, :, 0]
        Hr = np.einsum("kia,kij,kjb->kab", T, H, T)
        w_, V = np.linalg.eigh(0.5 * (Hr + Hr.transpose(0, 2, 1)))
        Hr = np.einsum("kia,ka,kja->kij", V, np.maximum(np.abs(w_), self.min_eig), V)
        qg = np.empty(self.nz)
        qg[: N * ny] = np.einsum("kia,ki->ka", T, grs + np.einsum("kij,kj->ki", H, o)).ravel()
        qg[N * ny:] = grad[self.col0[N]:]
        R = J[:, self.rest, :]
        Ar = np.einsum("kri,kia->kra", R, T)
        rc = gs[:, self.rest] + np.einsum("kri,ki->kr", R, o)
        Ar[:, :nx] *= -1.0
        a_vals = [np.concatenate([Ar[k].ravel(), -np.ones(nx)]) for k in range(N)]
        lo = lbg[self.std_rows][:, self.rest] - rc
        hi = ubg[self.std_rows][:, self.rest] - rc
        lo[:, :nx] = hi[:, :nx] = rc[:, :nx]
        lba, uba = np.empty(self.nqrow), np.empty(self.nqrow)
        lba[self.qp_std.ravel()], uba[self.qp_std.ravel()] = lo.ravel(), hi.ravel()
        for k, rows_k, gk, Jk in knot_vals:
            a_vals[k] = np.concatenate([a_vals[k], Jk.ravel()])
            q0 = self.qrow0[k] + nrow
            lba[q0:q0 + len(rows_k)] = lbg[rows_k] - gk
            uba[q0:q0 + len(rows_k)] = ubg[rows_k] - gk
        w2, V2 = np.linalg.eigh(0.5 * (HN + HN.T))
        h_vals = [Hr.reshape(N, -1).ravel(), ((V2 * np.maximum(np.abs(w2), self.min_eig)) @ V2.T).ravel()]
        if self.ng[N]:
            a_vals.append(JN.ravel())
            lba[self.qrow0[N]:] = lbg[rN:] - g_end.ravel()
            uba[self.qrow0[N]:] = ubg[rN:] - g_end.ravel()
        fix = lba == uba
        lba, uba = np.where(fix, lba - ZERO_WIDTH, lba), np.where(fix, uba + ZERO_WIDTH, uba)
        return T, o, H, grs, R, Ec, h_vals, a_vals, qg, lba, uba, t_eval

    def step(self, z: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray, par: np.ndarray, lbz: np.ndarray,
             ubz: np.ndarray, lbg: np.ndarray, ubg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                          dict[str, Any]]:
        N, nx, nc, nv, ny = self.N, self.nx, self.nc, self.nv, self.ny
        ns, nr, nrow = nx + nc + nv, self.nr, self.nrow
        cs = slice(nx, nx + nc)
        t0 = time.perf_counter()
        # The QP's matrices depend on the point, its multipliers and the rows' bounds, not on the
        # variables' bounds: the same step again with other bounds (the first knot torque banded
        # after the QP with it fixed failed) reuses them (measured: evaluation 3 ms, condensing
        # 5 ms of a 14 ms step).
        key = (z, lam_x, lam_g, par, lbg, ubg, np.array([self.min_eig]))
        last = self._last
        if last is not None and all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(last[0], key,
                                                                                              strict=True)):
            mats, reused = last[1], True
        else:
            mats, reused = self._matrices(z, lam_x, lam_g, par, lbg, ubg), False
            self._last = (tuple(np.array(a, copy=True) for a in key), mats)
        T, o, H, grs, R, Ec, h_vals, a_vals, qg, lba, uba, t_eval = mats
        rN = self.row0[N]
        zk = z[self.keep]
        lbx, ubx = lbz[self.keep] - zk, ubz[self.keep] - zk
        fix = lbx == ubx
        lbx, ubx = np.where(fix, lbx - ZERO_WIDTH, lbx), np.where(fix, ubx + ZERO_WIDTH, ubx)
        if reused:
            t_eval = 0.0
        t_cond = time.perf_counter() - t0 - t_eval
        t1 = time.perf_counter()
        sol = self.conic(h=ca.DM(self.h_sp, np.concatenate(h_vals)[self.h_perm]),
                         a=ca.DM(self.a_sp, np.concatenate(a_vals)[self.a_perm]), g=qg,
                         lbx=lbx, ubx=ubx, lba=lba, uba=uba, x0=np.zeros(self.nz),
                         lam_x0=lam_x[self.keep], lam_a0=self._qp_rows(lam_g))
        t_qp = time.perf_counter() - t1
        st = self.conic.stats()
        dy = np.asarray(sol["x"]).ravel()
        lam_a = np.asarray(sol["lam_a"]).ravel()
        lam_y = np.asarray(sol["lam_x"]).ravel()
        # expand: the collocation values, the multipliers of all rows
        dys = dy[: N * ny].reshape(N, ny)
        dzs = np.einsum("kia,ka->ki", T, dys) + o
        la = lam_a[self.qp_std].copy()
        la[:, :nx] *= -1.0
        r_c = (np.einsum("kij,kj->ki", H[:, cs, :], dzs) + grs[:, cs]
               + np.einsum("kri,kr->ki", R[:, :, cs], la))
        lam_c = -np.linalg.solve(Ec.transpose(0, 2, 1), r_c[:, :, None])[:, :, 0]
        dz = np.empty_like(z)
        dz[: N * ns] = dzs.ravel()
        dz[self.col0[N]:] = dy[N * ny:]
        lx = np.zeros_like(z)
        lx[self.keep] = lam_y
        lgn = np.empty_like(lam_g)
        full = np.empty((N, nr))
        full[:, self.rest] = la
        full[:, nx:nx + nc] = lam_c
        lgn[self.std_rows] = full
        for k, rows_k, _ in self.knots:
            lgn[rows_k] = lam_a[self.qrow0[k] + nrow: self.qrow0[k + 1]]
        lgn[rN:] = lam_a[self.qrow0[N]:]
        return z + dz, lx, lgn, {"t_eval_s": t_eval, "t_condense_s": t_cond, "t_qp_s": t_qp, "qp_reused": reused,
                                 "t_step_s": time.perf_counter() - t0, "qp_iterations": int(st.get("iter_count", -1)),
                                 "qp_status": st.get("return_status"), "step_max": float(np.abs(dz).max())}


def _stage_functions(nlp: dict[str, Any]) -> dict[int, Any]:
    """The stage functions (x_k, u_k, par) -> (next state, path rows, cost) the intervals of the
    transcription call, by phase (``stage0``, ``stage1``, ...: one per phase)."""
    f = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])
    found = {}
    for k in range(f.n_instructions()):
        if f.instruction_id(k) == ca.OP_CALL:
            fun = f.instruction_MX(k).which_function()
            if fun.n_in() == 3 and fun.n_out() == 3:
                found[fun.name()] = fun
    if not found or not all(name.startswith("stage") and name[5:].isdigit() for name in found):
        raise ValueError(f"expected stage functions stage0, stage1, ..., found {sorted(found)}")
    return {int(name[5:]): fun for name, fun in found.items()}


def _sparsity(r: np.ndarray, c: np.ndarray, nr: int, nc: int) -> tuple[Any, np.ndarray]:
    """A CasADi sparsity of the entries (r, c) and the permutation of values given in that order
    into its column-major nonzeros."""
    order = np.lexsort((r, c))
    sp = ca.Sparsity.triplet(nr, nc, r[order].tolist(), c[order].tolist())
    if sp.nnz() != len(r):
        raise ValueError("duplicate entries in the QP's sparsity")
    return sp, order


def rti_solver(tr: Transcription) -> CondensedRti:
    """The transcription's real-time iteration (built on first use, cached with its solvers)."""
    if RTI_QP not in tr.solvers:
        tr.solvers[RTI_QP] = CondensedRti(tr)
    return tr.solvers[RTI_QP]


def shift_multipliers(tr: Transcription, j: int, lam_x: np.ndarray, lam_g: np.ndarray
                      ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The multipliers of a problem with the stage layout of ``tr`` and ``j`` more intervals, for
    ``tr``'s (its first ``j`` intervals dropped: the shrinking horizon on the same grid). The new
    start x_0 (the old x_j) is fixed by bounds: its bound multiplier takes over the dropped gap
    row's (stationarity in x_j: lam_x(x_j) + lam_g(gap_j-1) + ... = 0), but for the duration's copy
    (its bound is inactive). The end rows follow the new problem (a target moved off full reach
    adds two: zero). None, None if the layouts do not fit."""
    S = tr.structure
    nx, nu, ngs = int(S["nx"][0]), int(S["nu"][0]), int(S["ng"][0])
    # the stages' rows (a knot with rows of its own, the fast task's release, has more); the old
    # problem's stages before the splice have none (the release is after it)
    n_stage_rows = sum(nx + int(S["ng"][k]) for k in range(int(S["N"])))
    c, r = j * (nx + nu), j * (nx + ngs)
    if len(lam_x) - c != len(tr.order) or len(lam_g) - r < n_stage_rows or j < 0:
        return None, None
    lx, lg = np.array(lam_x[c:], float), np.array(lam_g[r:], float)
    if j > 0:
        lx[:nx] += lam_g[r - nx - ngs: r - ngs]
        lx[2 * tr.n_joints:2 * tr.n_joints + tr.n_phases] = 0.0
    tail = np.zeros(len(tr.lbg) - n_stage_rows)
    old_tail = lg[n_stage_rows:]
    if len(old_tail) == len(tail):
        tail = old_tail
    return lx, np.concatenate([lg[:n_stage_rows], tail])


def initial_multipliers(planner: Planner, request: PlanRequest, plan: Plan, steps: int = 2,
                        splice: str = "time") -> tuple[np.ndarray, np.ndarray, float]:
    """Multipliers of ``plan``'s own problem (a one-off plan carries none): real-time iterations
    at its solution, from zero multipliers. At a KKT point the QP's step is ~0 whatever its
    Hessian, and its multipliers are the NLP's; the second step has the Lagrangian's curvature.
    ``splice`` "time": of the free-interval problem the re-plans iterate (its scales fixed to 1).
    Returns lam_x, lam_g (the solver's layout) and the largest step (rad, a check)."""
    req = request.validated(planner.robot)
    tr = planner._transcription(req, FORCE_DYNAMICS)   # (the re-plans' structure, its rows the plan's)
    final_q = planner._final_pose(req) if tr.fixed_final_pose else None
    max_T = req.max_duration_s or planner.options.max_duration_s
    lbw, ubw = bounds(tr, planner.robot, np.array(req.start_q_rad), final_q, planner.options.min_duration_s, max_T)
    par = planner._parameters(req, tr.external_force)
    return multipliers_at(rti_planner(planner, splice), req, tr, planner._pack_plan(tr, plan), par, lbw, ubw, steps)


def on_free_intervals(tr_free: Transcription, tr: Transcription, w: np.ndarray) -> np.ndarray:
    """``w`` (or a bound vector) of the equal-interval ``tr`` on ``tr_free``'s layout, unit scales."""
    p = tr.unpack(w)
    return tr_free.pack(p["durations"], p["X"], p["Xc"], p["Ubar"], np.ones(tr.grid))


def multipliers_at(rp: Planner, req: PlanRequest, tr: Transcription, w: np.ndarray, par: np.ndarray,
                   lbw: np.ndarray, ubw: np.ndarray, steps: int = 2) -> tuple[np.ndarray, np.ndarray, float]:
    """The multipliers at ``w`` (a solution of ``tr`` within ``lbw``, ``ubw``) for the real-time
    iterations on ``rp``'s transcription of ``req`` (``tr``'s own, or its free-interval twin with
    the scales fixed to 1): ``steps`` iterations there from zero multipliers."""
    tr_r = rp._transcription(req, FORCE_DYNAMICS)
    if tr_r is not tr:
        if tr.free_intervals is not None or tr_r.grid != tr.grid:
            raise ValueError("multipliers_at converts equal intervals onto free ones of the same grid")
        w, lbw, ubw = (on_free_intervals(tr_r, tr, v) for v in (w, lbw, ubw))
    lbz, ubz = tr_r.bounds_to_nlp(lbw, ubw)
    z = tr_r.to_nlp(np.clip(w, lbw, ubw))
    lx, lg = np.zeros_like(z), np.zeros(len(tr_r.lbg))
    step = 0.0
    rti = rti_solver(tr_r)
    for _ in range(steps):
        _, lx, lg, info = rti.step(z, lx, lg, par, lbz, ubz, tr_r.lbg, tr_r.ubg)
        step = float(info["step_max"])
    return lx, lg, step


def horizon_end(plan: Plan, fast: bool) -> int:
    """The knot the shrinking horizon shrinks to: the fast task's release (its braking phase after
    it keeps its intervals), else the plan's last knot."""
    if fast and plan.release_index is not None:
        return int(plan.release_index)
    return len(plan.t) - 1


def splice_knot(plan: Plan, t_rel_min: float, allow_start: bool = False) -> int | None:
    """The first knot of ``plan`` at or after its time ``t_rel_min`` (relative to its start); the
    start itself only with ``allow_start``; None past the last knot."""
    t = plan.t - plan.t[0]
    ks = np.nonzero(t >= t_rel_min - 1e-9)[0]
    if not allow_start:
        ks = ks[ks >= 1]
    return int(ks[0]) if ks.size else None


def knot_guess(tr: Transcription, plan: Plan, j: int, x0: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """w of ``plan`` from its knot ``j`` on, on ``tr``'s grid (``plan``'s intervals less ``j``):
    the same polynomials on the same intervals, so the guess has no defects but those of its
    start, replaced by ``x0``. With phases (the fast task's throw, then its braking) each phase
    keeps its end knot (the release stays on the shrinking grid) and its duration; the start's
    offset fades out over the first phase."""
    X = np.hstack([plan.q, plan.qd])[j:].copy()
    Xc = np.concatenate([plan.colloc_q[:, 1:, :], plan.colloc_qd[:, 1:, :]], axis=2)[j:].copy()
    U = (plan.u if tr.torque == "linear" else plan.u[:-1])[j:] / u_max
    # The start's offset fades out linearly over the horizon (the error the tracker removes):
    # replacing the first knot alone puts it all into the first interval's collocation rows
    # (3 mrad: 0.25 rad/s there, and steps that diverged mid-lift); faded, every row sees offset / T.
    N = len(X) - 1
    if N != tr.grid:
        raise ValueError(f"the plan has {N} intervals from knot {j}, the transcription {tr.grid}")
    ends = np.r_[0, tr.phase_end_knots]
    durations = np.diff(plan.t[j + ends])
    _fade_start(tr, X, Xc, x0)
    scales = tr.interval_scales(plan.t[j:]) if tr.free_intervals is not None else None
    return tr.pack(durations, X, Xc, U, scales)


def _fade_start(tr: Transcription, X: np.ndarray, Xc: np.ndarray, x0: np.ndarray) -> None:
    """The guess's start replaced by ``x0``, its offset faded out linearly over the first phase
    (in place)."""
    N = len(X) - 1
    n1 = int(tr.phase_end_knots[0])
    s_k = np.minimum(np.arange(N + 1) / n1, 1.0)
    s_c = np.minimum((np.arange(N)[:, None] + tr.tau[None, 1:]) / n1, 1.0)
    offset = np.asarray(x0, float) - X[0]
    X += (1.0 - s_k)[:, None] * offset
    Xc += (1.0 - s_c)[:, :, None] * offset
    X[0] = x0


def time_splice(plan: Plan, t_rel: float, end_knot: int) -> tuple[int, float] | None:
    """A splice at the iterate's time ``t_rel`` (relative to its start): (the knot its first
    interval runs to, the splice's time): the first knot after ``t_rel``; where the first interval
    would be shorter than ``MIN_FIRST_INTERVAL`` of the iterate's there the splice is that knot
    (then (j + 1, t_j): its first interval is the iterate's next); None: none before ``end_knot``."""
    t = plan.t - plan.t[0]
    j = int(np.searchsorted(t, t_rel, side="right"))
    if j < 1 or j > end_knot:
        return None
    if t[j] - t_rel < MIN_FIRST_INTERVAL * (t[j] - t[j - 1]):
        return (j + 1, float(t[j])) if j + 1 <= end_knot else None
    return j, float(t_rel)


def time_guess(tr: Transcription, plan: Plan, t_rel: float, j: int, x0: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """w of ``plan`` from its time ``t_rel`` on, on ``tr``'s free intervals: the first interval
    from ``t_rel`` to knot ``j`` (``plan``'s polynomial on it sampled at its collocation points:
    defects of the interpolation only), then ``plan``'s own intervals from ``j`` (as
    :func:`knot_guess`), the scales those lengths; the start replaced by ``x0`` with its offset
    faded out over the first phase."""
    if tr.free_intervals is None:
        raise ValueError("a splice between knots needs the free-interval transcription")
    t = plan.t - plan.t[0]
    h0 = float(t[j] - t_rel)
    first = plan.sample_many(plan.t[0] + t_rel + h0 * tr.tau)        # the start and the d points
    X = np.vstack([np.r_[first["q"][0], first["qd"][0]][None, :], np.hstack([plan.q, plan.qd])[j:]])
    Xc = np.concatenate([np.hstack([first["q"][1:], first["qd"][1:]])[None],
                         np.concatenate([plan.colloc_q[:, 1:, :], plan.colloc_qd[:, 1:, :]], axis=2)[j:]])
    if tr.torque == "linear":
        U = np.vstack([first["u"][:1], plan.u[j:]]) / u_max
    else:
        U = plan.u[j - 1:-1] / u_max     # the interval's constant torque, from its own start
    N = len(X) - 1
    if N != tr.grid:
        raise ValueError(f"the plan has {N} intervals from its time {t_rel:.4f} s, the transcription {tr.grid}")
    t_new = np.r_[t_rel, t[j:]]
    _fade_start(tr, X, Xc, x0)
    return tr.pack(np.diff(t_new[np.r_[0, tr.phase_end_knots]]), X, Xc, U, tr.interval_scales(t_new))


def with_force_share(tr: Transcription, w: np.ndarray, plan: Plan, req: PlanRequest, robot: Any) -> np.ndarray:
    """``w`` (a guess from ``plan``) with the torque of every knot after the first shifted by the
    change of the external force since ``plan`` was made, -J(q_k)' (F_new - F_old): the held part
    of the force's share, so a new estimate (the pull's 20 N: up to 17 Nm at full reach) does not
    start the step as defects of the dynamics rows (the first knot is the feedforward in force)."""
    old = np.asarray(plan.request.get("external_force_n") or (0.0, 0.0), dtype=float)
    delta = np.asarray(req.external_force_n, dtype=float) - old
    if not tr.external_force or not np.any(delta):
        return w
    parts = tr.unpack(w)
    U = parts["Ubar"].copy()
    k = np.arange(1, len(U))
    J = jacobian_np(parts["X"][k, :tr.n_joints], robot.lengths_m)          # (knots, 2, n)
    U[k] -= np.einsum("kij,i->kj", J, delta) / robot.u_max
    return tr.pack(parts["durations"], parts["X"], parts["Xc"], np.clip(U, -1.0, 1.0), parts.get("s"))


def replan(planner: Planner, base: PlanRequest, in_force: InForce, state_stamp_s: float,
           q_meas: np.ndarray, qd_meas: np.ndarray, options: ReplanOptions,
           target_m: tuple[float, float] | None = None, payload_kg: float | None = None,
           external_force_n: tuple[float, float] | None = None, iterate: InForce | None = None,
           full: bool = False, in_force_at_splice: InForce | None = None) -> ReplanResult:
    """One re-plan sample; see the module docstring. ``base`` is the task's request (target,
    payload and force replaced when given). ``iterate``: the newest solution of the re-planning
    (a segment published, pending or not, or a step not used), with its start on the states'
    clock and its multipliers; None: the plan in force. The splice is the first knot of the
    iterate at least ``lead_s`` after the state (its own start if that is far enough ahead: the
    same knot iterated again); the new problem is the iterate's intervals from there (a
    shrinking horizon on its grid), the start the in-force plan's state there predicted from the
    measured one. ``full``: a converged re-solve whatever the method, ``fallback_lead_s`` ahead.
    ``in_force_at_splice``: a pending segment that takes over before this splice (the tracker
    follows it there): the state is predicted on it (the tracking error measured against
    ``in_force``), and the first knot torque is its feedforward.
    Never raises for a failed solve (``ok`` False)."""
    t_wall = time.perf_counter()
    if is_spatial(planner.robot):
        return ReplanResult(False, None, state_stamp_s + options.lead_s, state_stamp_s,
                            status="unsupported: re-planning is for planar arms (a spatial arm's guesses, IK and "
                                   "force share are not written for 3-D)", total_s=time.perf_counter() - t_wall)
    if planner.options.free_intervals is not None:
        return ReplanResult(False, None, state_stamp_s + options.lead_s, state_stamp_s,
                            status="unsupported: re-planning keeps equal intervals (a planner with free_intervals)",
                            total_s=time.perf_counter() - t_wall)
    fast = base.task == "fast"
    if fast and options.method == "full":
        return ReplanResult(False, None, state_stamp_s + options.lead_s, state_stamp_s,
                            status="unsupported: the fast task is re-planned by real-time iterations only (rti)",
                            total_s=time.perf_counter() - t_wall)
    if fast:
        full = False   # (no full fallback: its release knot would need a fatrop solver per grid)
    method = "full" if full else options.method
    asked = options
    if full and options.method == "rti":
        options = replace(options, lead_s=max(options.lead_s, options.fallback_lead_s))
    elif full:
        full = False
    old = in_force.plan
    it = in_force if iterate is None else iterate
    t_meas_rel = state_stamp_s - in_force.start_s
    # splice "time" (a real-time iteration): exactly a lead after the state, its first interval to
    # the iterate's knot j (then the problem has the iterate's intervals from j - 1, the first
    # shortened); an iterate whose own start is still a lead ahead is iterated on that start
    between = method == "rti" and options.splice == "time"
    t_want = state_stamp_s + options.lead_s - it.start_s
    if between and not (iterate is not None and t_want <= 1e-9):
        found = time_splice(it.plan, t_want, horizon_end(it.plan, fast))
        if iterate is not None and (found is None or horizon_end(it.plan, fast) - found[0] + 1 < MIN_INTERVALS):
            it = in_force   # an iterate overtaken (a step not used): the plan in force
            found = time_splice(it.plan, state_stamp_s + options.lead_s - it.start_s, horizon_end(it.plan, fast))
        j, t_first = (None, None) if found is None else found
        n_left = 0 if j is None else horizon_end(it.plan, fast) - j + 1
    else:
        between = False
        j = splice_knot(it.plan, t_want, allow_start=iterate is not None)
        n_left = 0 if j is None else horizon_end(it.plan, fast) - j
        if iterate is not None and (j is None or n_left < MIN_INTERVALS):
            # an iterate with no knot left that far ahead (a step not used, overtaken): the plan in force
            it = in_force
            j = splice_knot(it.plan, state_stamp_s + options.lead_s - it.start_s)
            n_left = 0 if j is None else horizon_end(it.plan, fast) - j
        t_first = None if j is None else float(it.plan.t[j] - it.plan.t[0])
    if (j is None or t_first is None or n_left < MIN_INTERVALS
            or it.plan.t[horizon_end(it.plan, fast)] - it.plan.t[0] - t_first < options.min_remaining_s):
        if full and options.method == "rti":
            # no knot left the fallback's lead ahead: a real-time iteration at the usual lead
            return replan(planner, base, in_force, state_stamp_s, q_meas, qd_meas, asked,
                          target_m, payload_kg, external_force_n, iterate)
        return ReplanResult(False, None, state_stamp_s + options.lead_s, state_stamp_s, status="horizon_ended",
                            total_s=time.perf_counter() - t_wall)
    splice_s = it.start_s + t_first
    # the shrinking phase's remaining time (the fast task's: to its release; the braking after it
    # keeps its own bounds)
    remaining = float(it.plan.t[horizon_end(it.plan, fast)] - it.plan.t[0] - t_first)
    ref_meas = old.sample(old.t[0] + max(t_meas_rel, 0.0))
    at = in_force if in_force_at_splice is None else in_force_at_splice
    ref_splice = at.plan.sample(at.plan.t[0] + splice_s - at.start_s)
    err = np.r_[np.asarray(q_meas, float) - ref_meas[0], np.asarray(qd_meas, float) - ref_meas[1]]
    x0 = np.r_[ref_splice[0], ref_splice[1]] + err
    robot: Any = planner.robot   # (a planar arm's lengths_m below)
    nq = robot.n_joints
    # the start must be inside the NLP's box (the encoders' error at a range bound)
    x0[:nq] = np.clip(x0[:nq], robot.q_min, robot.q_max)
    # rti: the iterate's remaining intervals (a shrinking horizon on its grid; the fast task's
    # throw intervals to the release, its braking phase after it); full: the task's grid over the
    # remaining time (one solver per structure, not one per grid: fatrop's build is
    # 1-7 s a grid)
    grid = n_left if method == "rti" else int(base.grid)
    kw: dict[str, Any] = {"start_q_rad": tuple(float(v) for v in x0[:nq]), "grid": grid}
    if target_m is not None:
        kw["target_m"] = (float(target_m[0]), float(target_m[1]))
    if payload_kg is not None:
        kw["payload_kg"] = float(payload_kg)
    if external_force_n is not None:
        kw["external_force_n"] = (float(external_force_n[0]), float(external_force_n[1]))
    try:
        req = replace(base, **kw).validated(robot)
    except Exception as exc:  # noqa: BLE001 - an unreachable target etc.: no re-plan this sample
        return ReplanResult(False, None, splice_s, state_stamp_s, status=f"invalid: {exc}",
                            total_s=time.perf_counter() - t_wall)
    if method == "rti":
        planner = rti_planner(planner, options.splice)   # (splice "time": the free-interval transcriptions)
    tr = planner._transcription(req, FORCE_DYNAMICS)
    if tr.phases is not None or (tr.n_phases > 1 and not fast):
        return ReplanResult(False, None, splice_s, state_stamp_s, status="unsupported: a request with phases",
                            total_s=time.perf_counter() - t_wall)
    final_q = planner._final_pose(req) if tr.fixed_final_pose else None
    T_lo = max(MIN_DURATION_S, DURATION_RANGE[0] * remaining)
    T_hi = max(T_lo, DURATION_RANGE[1] * remaining)
    lbw, ubw = bounds(tr, robot, x0[:nq], final_q, T_lo, T_hi, req.payload)
    ix = tr.index()
    # the start: measured (predicted) position and speed, speed inside the box
    box_lo, box_hi = state_box(robot, tr.options)
    x0[nq:] = np.clip(x0[nq:], box_lo[nq:], box_hi[nq:])
    lbw[ix["X"]:ix["X"] + 2 * nq] = ubw[ix["X"]:ix["X"] + 2 * nq] = x0
    if between:
        w0 = time_guess(tr, it.plan, t_first, j, x0, robot.u_max)
    elif grid == n_left:
        w0 = knot_guess(tr, it.plan, j, x0, robot.u_max)
    else:
        w0 = shifted_guess(tr, it.plan, t_first, remaining, x0, ref_splice[3], robot.u_max)
    if tr.free_intervals is not None:
        # the intervals' scales are the guess's (the first interval's own, the rest equal), fixed
        lbw[ix["S"]:ix["S"] + tr.grid] = ubw[ix["S"]:ix["S"] + tr.grid] = tr.unpack(w0)["s"]
    # the first knot torque: the in-force plan's feedforward at the splice. A full solve moves it
    # within U0_BAND_NM (a start on a speed cap with the torque fixed and a few mrad of error is
    # infeasible: the gravity torque of the error accelerates it over the cap). A real-time
    # iteration keeps it fixed (banded from the start, the first step off the shifted plan left
    # 0.038 instead of < 0.01: the freedom enlarges the step) unless that step's QP fails, when
    # the step is taken again with the band ``rti_u0_band_nm`` (freed entirely: 0.54 moved).
    u0_bar = np.clip(ref_splice[3] / robot.u_max, -1.0, 1.0)
    band = (U0_BAND_NM if method == "full" else 0.0) / robot.u_max
    lbw[ix["U"]:ix["U"] + nq] = np.clip(u0_bar - band, -1.0, 1.0)
    ubw[ix["U"]:ix["U"] + nq] = np.clip(u0_bar + band, -1.0, 1.0)
    lbw_band, ubw_band = lbw.copy(), ubw.copy()
    rti_band = options.rti_u0_band_nm / robot.u_max
    lbw_band[ix["U"]:ix["U"] + nq] = np.clip(u0_bar - rti_band, -1.0, 1.0)
    ubw_band[ix["U"]:ix["U"] + nq] = np.clip(u0_bar + rti_band, -1.0, 1.0)
    par = planner._parameters(req, tr.external_force)
    w0 = with_force_share(tr, w0, it.plan, req, robot)
    if final_q is None and req.task != "fast":
        target = np.asarray(req.target, float)
        if np.linalg.norm(fk_np(it.plan.q[-1], robot.lengths_m)[0] - target) > RETARGET_MIN_M:
            q_end = strong_pose_at(robot, target, it.plan.q[-1], par[3:5])
            if q_end is not None:
                w0 = retarget_guess(tr, w0, q_end)
    w0 = np.clip(w0, lbw, ubw)
    # the multipliers: the iterate's, shifted by the dropped intervals
    lam_x = lam_g = None
    if it.lam_x is not None and it.lam_g is not None and grid == n_left:
        # (splice "time": the interval the splice is in is the new first one)
        lam_x, lam_g = shift_multipliers(tr, j - 1 if between else j, it.lam_x, it.lam_g)
    t_solve = time.perf_counter()
    detail: dict[str, Any] = {}
    if method == "rti":
        max_viol = RTI_MAX_VIOLATION
        try:
            rti = rti_solver(tr)
        except ValueError as exc:
            return ReplanResult(False, None, splice_s, state_stamp_s, status=f"unsupported: {exc}",
                                total_s=time.perf_counter() - t_wall)
        lbz, ubz = tr.bounds_to_nlp(lbw, ubw)
        z = tr.to_nlp(w0)
        lx = np.zeros_like(z) if lam_x is None else lam_x
        lg = np.zeros(len(tr.lbg)) if lam_g is None else lam_g
        w1, viol, steps = w0, float("inf"), 0
        viol_guess = planner._violation(tr, w0, par, lbw, ubw)
        banded = False
        while steps < options.rti_steps and viol > max_viol:
            if steps and time.perf_counter() - t_wall > options.rti_step_budget * options.lead_s:
                break   # no time for another step: the segment must reach the tracker within the lead
            step = _rti_step(planner, tr, rti, z, lx, lg, par, lbw, ubw, lbz, ubz, max_viol)
            if step[5]["qp_status"] != 0 and not banded and options.rti_u0_band_nm > 0.0:
                # the QP with the first knot torque fixed failed (infeasible at an active cap): the
                # same step with it banded
                banded = True
                lbw, ubw = lbw_band, ubw_band
                lbz, ubz = tr.bounds_to_nlp(lbw, ubw)
                step = _rti_step(planner, tr, rti, z, lx, lg, par, lbw, ubw, lbz, ubz, max_viol)
            z, lx, lg, w1, viol, detail = step
            steps += 1
            if viol > max_viol and not banded and options.rti_u0_band_nm > 0.0:
                banded = True   # (the next step, if there is time for it, with the torque banded)
                lbw, ubw = lbw_band, ubw_band
                lbz, ubz = tr.bounds_to_nlp(lbw, ubw)
        detail.update({"violation_guess": viol_guess, "steps": steps, "u0_banded": banded})
        out = {"w": w1, "lam_x": lx, "lam_g": lg, "converged": False,
               "report": {"solver": "rti", "status": f"qp {detail['qp_status']}, {detail['qp_iterations']} it",
                          "success": viol <= max_viol, "iterations": steps, "time_s": time.perf_counter() - t_solve,
                          "constraint_violation": viol, **detail}}
    else:
        name, max_viol = _full_pass(planner), FULL_MAX_VIOLATION
        out = planner._solve_pass(tr, name, w0, par, lbw, ubw, None)
    solve_s = time.perf_counter() - t_solve
    rep = out["report"]
    viol = float(rep["constraint_violation"])
    res = ReplanResult(False, None, splice_s, state_stamp_s, solve_s=solve_s, iterations=int(rep["iterations"]),
                       violation=viol, status=str(rep["status"]), lam=(out["lam_x"], out["lam_g"]),
                       knot=j, intervals=grid, detail=detail, method=method)
    if not np.all(np.isfinite(out["w"])):
        res.status = f"not used: {rep['status']}, not finite"
        res.total_s = time.perf_counter() - t_wall
        return res
    plan = lean_plan(planner, tr, req, out["w"])
    if method == "rti":
        # the next sample on this knot iterates from this step, used or not (the RTI scheme)
        res.candidate = plan
    if not (viol <= max_viol and (method == "rti" or bool(out["converged"]))):
        res.status = f"not used: {rep['status']}, violation {viol:.3g}"
        res.total_s = time.perf_counter() - t_wall
        return res
    dense = plan.dense()
    excess, where = limit_excess({**dense, "udot": plan.torque_rate_many(dense["t"] + plan.t[0])}, robot)
    if excess > planner.options.limit_tol:
        res.status = f"limit_violation: {excess:.3g} ({where})"
        res.total_s = time.perf_counter() - t_wall
        return res
    plan.status, plan.message = "ok", f"re-plan ({method}, {rep['status']})"
    plan.solve_time_s = solve_s
    plan.passes = [rep]
    plan.iterations = res.iterations
    plan.warm_started = True
    plan.max_constraint_violation = viol
    plan.limit_violation = excess
    if method == "full" and options.method == "rti" and options.splice == "time":
        # the real-time iterations after this fallback run on its free-interval twin: their
        # multipliers at its solution (two steps, ~40 ms, inside the fallback's longer lead)
        lx, lg, _ = multipliers_at(rti_planner(planner, "time"), req, tr, out["w"], par, lbw, ubw)
        res.lam = (lx, lg)
    res.ok, res.plan, res.status = True, plan, "ok"
    res.jump_q_rad = float(np.max(np.abs(plan.q[0] - ref_splice[0])))
    res.jump_qd_rad_s = float(np.max(np.abs(plan.qd[0] - ref_splice[1])))
    res.jump_u_nm = float(np.max(np.abs(plan.u[0] - ref_splice[3])))
    res.total_s = time.perf_counter() - t_wall
    return res


def _rti_step(planner: Planner, tr: Transcription, rti: CondensedRti, z0: np.ndarray, lx0: np.ndarray,
              lg0: np.ndarray, par: np.ndarray, lbw: np.ndarray, ubw: np.ndarray, lbz: np.ndarray,
              ubz: np.ndarray, max_viol: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, dict[str, Any]]:
    """One globalised SQP step from ``z0`` (NLP scaling) with multipliers ``lx0``, ``lg0``: the new
    point, its multipliers, the same point as decision vector ``w``, its violation, the QP's detail.

    Globalisation (measured: a full step of 6.7 mid-lift diverged, violations 56 -> 1e7 over the
    next samples): the step is capped to a trust radius and halved while it leaves the constraints
    worse than the guess did (each try is one evaluation of g, ~1-2 ms)."""
    z1, lx1, lg1, detail = rti.step(z0, lx0, lg0, par, lbz, ubz, tr.lbg, tr.ubg)
    dz = z1 - z0
    viol0 = planner._violation(tr, tr.from_nlp(z0), par, lbw, ubw)
    alpha = min(1.0, RTI_MAX_STEP / max(float(np.abs(dz).max()), 1e-12))
    for _ in range(RTI_BACKTRACKS + 1):
        w1 = tr.from_nlp(z0 + alpha * dz)
        viol = planner._violation(tr, w1, par, lbw, ubw)
        if viol <= max(viol0, max_viol):
            break
        alpha *= 0.5
    detail = {**detail, "alpha": alpha}
    return z0 + alpha * dz, lx0 + alpha * (lx1 - lx0), lg0 + alpha * (lg1 - lg0), w1, viol, detail


def lean_plan(planner: Planner, tr: Transcription, req: PlanRequest, w: np.ndarray) -> Plan:
    """The :class:`Plan` of ``w`` without the one-off plan's checks and metrics (status "pending")."""
    parts = tr.unpack(w)
    X, Xc = parts["X"], parts["Xc"]
    n = tr.n_joints
    u = parts["Ubar"] * planner.robot.u_max
    t = tr.knot_times(parts["durations"], parts.get("s"))
    colloc = np.concatenate([X[:-1, None, :], Xc], axis=1)
    return Plan(status="pending", message="", task=req.task, payload_kg=req.payload, t=t,
                q=X[:, :n].copy(), qd=X[:, n:].copy(),
                u=u if tr.torque == "linear" else np.vstack([u, u[-1:]]),
                colloc_tau=tr.tau.copy(), colloc_q=colloc[:, :, :n].copy(), colloc_qd=colloc[:, :, n:].copy(),
                request=req.to_dict(), torque_interpolation=tr.torque, release_index=tr.release_knot,
                metrics={"duration_s": float(t[-1] - t[0])})
