"""Re-planning in the loop (issue 14, item 2): re-solve the rest of a task during its execution.

Shrinking horizon, as a model-predictive controller: at every re-plan sample the planner

1. takes the newest measured state ``x_meas`` at ``t_meas`` and predicts it to the splice time
   ``t_splice = t_meas + lead`` (``lead`` covers the solve, the transport and the tracker's
   gains) with the tracking error held: ``x_splice = x_ref(t_splice) + (x_meas - x_ref(t_meas))``
   of the plan in force (the TV-LQR only shrinks the error over 40 ms; holding it is the
   conservative guess and makes the reference jump at the splice exactly the tracking error);
2. fixes the new problem's start to ``x_splice`` and its first knot torque to the plan in
   force's feedforward at ``t_splice`` (so the feedforward does not step at the splice), keeps
   the grid (the same transcription: no new solver build) over the remaining duration, which
   stays free within ``[0.5, 1.5] x`` the remaining time of the plan in force;
3. takes the current target, payload and force direction (gravity plus the estimated external
   force: :meth:`purpose_planner.planner.Planner._parameters`);
4. warm-starts from the plan in force shifted in time: knots, collocation values and torques
   sampled over ``[t_splice, end]`` on the new grid, and the previous solve's multipliers;
5. solves either fully (``method="full"``: the warm interior-point pass to convergence) or by
   one real-time iteration (``method="rti"``: one SQP step, the QP solved by HPIPM, as acados'
   RTI scheme), and checks the result lean (constraint violation, the 1 ms limits; not the
   one-off plan's metrics and RK4 consistency check, which cost more than the period).

The result is a :class:`~purpose_planner.plan.Plan` whose ``t = 0`` is the splice. This module is
ROS-free; the planner node runs it at ``replan_rate_hz`` and publishes the trajectory with
``header.stamp`` = the splice time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from purpose_planner.collocation import Transcription, bounds, make_solver, state_box
from purpose_planner.manipulability import fk_np, jacobian_np
from purpose_planner.plan import Plan
from purpose_planner.planner import Planner, limit_excess
from purpose_planner.tasks import PlanRequest

METHODS = ("rti", "full")
RTI_PASS = "sqp_rti"  # the one-iteration SQP pass (cached in the transcription's solvers)
# A real-time iteration is not converged by construction; it is used if the NLP's constraints
# hold to this (the dynamics' defects are second order in the step) and the 1 ms plan is within
# its limits.
RTI_MAX_VIOLATION = 1e-3
FULL_MAX_VIOLATION = 1e-5
DURATION_RANGE = (0.5, 1.5)  # the remaining duration's bounds, x the plan in force's remaining time
MIN_DURATION_S = 0.05
# The target moved by more than this from the in-force plan's end: the guess's end is bent to a
# pose at the new target (a moved target from the extended upright pose did not converge in 6 of
# 6 samples from the shifted plan alone: the end-point constraint is singular there).
RETARGET_MIN_M = 1e-3


@dataclass(frozen=True)
class ReplanOptions:
    """Re-planning options (the planner node's ``replan_*`` parameters).

    Attributes:
        rate_hz: re-plan samples per second.
        lead_s: splice time after the measured state's stamp, s: covers the solve, the transport and
            the tracker's gains; a plan that reaches the tracker after its splice is dropped. The
            default covers a full warm re-solve on this 2-core machine (0.15-0.5 s measured in the
            graph, docs/graph.md "Re-planning"), not the 50 ms of the 20 Hz target.
        method: "full" (a converged warm re-solve, the default: measured better) or "rti" (one
            SQP step per sample: 0.03 s alone, 0.42-0.46 s in the graph, and its result violated
            the constraints by 0.01-0.9 in every sample measured, so none was usable).
        min_remaining_s: below this remaining time of the plan in force, re-planning stops (the
            tail runs as planned; the tracker then holds).
    """

    rate_hz: float = 20.0
    lead_s: float = 0.8
    method: str = "full"
    min_remaining_s: float = 0.25

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"replan method must be one of {METHODS}, got {self.method!r}")
        if not (0.0 < self.rate_hz <= 200.0 and 0.0 < self.lead_s < 2.0 and self.min_remaining_s >= 0.0):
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


def _rti_solver(tr: Transcription) -> Any:
    if RTI_PASS not in tr.solvers:
        tr.solvers[RTI_PASS] = make_solver("sqp", tr.nlp, replace(tr.options, sqp_max_iter=1), tr.structure)
    return tr.solvers[RTI_PASS]


def warm_up(planner: Planner, request: PlanRequest, method: str) -> None:
    """Build the re-plan pass of ``request``'s transcription (outside any timed sample), and, for a
    target at full reach (the fixed extended pose), that of a target inside the reach too: a
    target moved there is another problem structure, whose build (1-2 s) at the move made the
    first re-plan miss its splice."""
    req = request.validated(planner.robot)
    reqs = [req]
    tr = planner._transcription(req)
    if tr.fixed_final_pose and req.task != "fast":
        x, y = req.target
        k = (planner.robot.reach_m - 0.05) / max(float(np.hypot(x, y)), 1e-9)
        reqs.append(replace(req, target_m=(k * x, k * y)).validated(planner.robot))
    for r in reqs:
        tr = planner._transcription(r)
        if method == "rti":
            _rti_solver(tr)
        else:
            tr.solver(_full_pass(planner))


def _full_pass(planner: Planner) -> str:
    first = planner.options.passes[0]
    return first + "_warm" if first in ("fatrop", "ipopt") else first


def shifted_guess(tr: Transcription, plan: Plan, t_from: float, duration_s: float, x0: np.ndarray,
                  u0: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """w of ``plan`` from its time ``t_from`` over ``duration_s`` on ``tr``'s grid (one phase),
    its start replaced by ``x0`` and first knot torque by ``u0`` (Nm)."""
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
    Xc = np.concatenate([co["q"], co["qd"] * scale], axis=1).reshape(N, d, 6)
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
    """A pose reaching ``target_m`` near ``q_ref``, the one of a few elbow seeds that needs the
    least normalised joint torque to hold a unit force along ``force_dir`` (None: none reached)."""
    L = robot.lengths_m
    best: tuple[float, np.ndarray] | None = None
    for bend in ((0.0, 0.3, 0.3), (0.0, -0.3, -0.3), (0.0, 0.3, -0.3), (0.0, -0.3, 0.3)):
        q = np.asarray(q_ref, float) + np.asarray(bend)
        for _ in range(60):  # damped least squares, pulled towards q_ref in the null space
            J = jacobian_np(q, L)[0]
            e = np.asarray(target_m, float) - fk_np(q, L)[0]
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(2), e)
            null = np.eye(3) - np.linalg.pinv(J) @ J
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
    off = np.r_[np.asarray(q_end, float) - X[-1, :3], np.zeros(3)]
    s_k = np.arange(N + 1) / N
    s_c = (np.arange(N)[:, None] + tr.tau[None, 1:]) / N
    X = X + (3 * s_k**2 - 2 * s_k**3)[:, None] * off
    Xc = Xc + (3 * s_c**2 - 2 * s_c**3)[:, :, None] * off[None, None, :]
    return tr.pack(parts["durations"], X, Xc, parts["Ubar"])


def replan(planner: Planner, base: PlanRequest, in_force: InForce, state_stamp_s: float,
           q_meas: np.ndarray, qd_meas: np.ndarray, options: ReplanOptions,
           target_m: tuple[float, float] | None = None, payload_kg: float | None = None,
           external_force_n: tuple[float, float] | None = None) -> ReplanResult:
    """One re-plan sample; see the module docstring. ``base`` is the task's request (target,
    payload and force replaced when given). Never raises for a failed solve (``ok`` False)."""
    t_wall = time.perf_counter()
    old = in_force.plan
    splice_s = state_stamp_s + options.lead_s
    t_meas_rel = state_stamp_s - in_force.start_s
    t_rel = splice_s - in_force.start_s
    remaining = old.duration_s - t_rel
    if remaining < options.min_remaining_s:
        return ReplanResult(False, None, splice_s, state_stamp_s, status="horizon_ended",
                            total_s=time.perf_counter() - t_wall)
    ref_meas = old.sample(old.t[0] + max(t_meas_rel, 0.0))
    ref_splice = old.sample(old.t[0] + t_rel)
    err = np.r_[np.asarray(q_meas, float) - ref_meas[0], np.asarray(qd_meas, float) - ref_meas[1]]
    x0 = np.r_[ref_splice[0], ref_splice[1]] + err
    u0 = ref_splice[3]
    robot = planner.robot
    # the start must be inside the NLP's box (the encoders' error at a range bound)
    lo_q, hi_q = robot.q_min, robot.q_max
    x0[:3] = np.clip(x0[:3], lo_q, hi_q)
    kw: dict[str, Any] = {"start_q_rad": tuple(float(v) for v in x0[:3])}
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
    tr = planner._transcription(req)
    if tr.n_phases > 1:
        return ReplanResult(False, None, splice_s, state_stamp_s, status="unsupported: a task with phases (fast)",
                            total_s=time.perf_counter() - t_wall)
    final_q = planner._final_pose(req) if tr.fixed_final_pose else None
    T_lo = max(MIN_DURATION_S, DURATION_RANGE[0] * remaining)
    T_hi = max(T_lo, DURATION_RANGE[1] * remaining)
    lbw, ubw = bounds(tr, robot, x0[:3], final_q, T_lo, T_hi, req.payload)
    ix = tr.index()
    xlo, xhi = lbw[ix["X"]:ix["X"] + 6].copy(), ubw[ix["X"]:ix["X"] + 6].copy()
    # the start: measured (predicted) position and speed, speed inside the box
    box_lo, box_hi = state_box(robot, tr.options)
    x0[3:] = np.clip(x0[3:], box_lo[3:], box_hi[3:])
    xlo[:] = xhi[:] = x0
    lbw[ix["X"]:ix["X"] + 6] = xlo
    ubw[ix["X"]:ix["X"] + 6] = xhi
    u0_bar = np.clip(u0 / robot.u_max, -1.0, 1.0)
    lbw[ix["U"]:ix["U"] + 3] = u0_bar
    ubw[ix["U"]:ix["U"] + 3] = u0_bar
    par = planner._parameters(req)
    w0 = shifted_guess(tr, old, t_rel, remaining, x0, u0_bar * robot.u_max, robot.u_max)
    if final_q is None and req.task != "fast":
        target = np.asarray(req.target, float)
        if np.linalg.norm(fk_np(old.q[-1], robot.lengths_m)[0] - target) > RETARGET_MIN_M:
            q_end = strong_pose_at(robot, target, old.q[-1], par[3:5])
            if q_end is not None:
                w0 = retarget_guess(tr, w0, q_end)
    w0 = np.clip(w0, lbw, ubw)
    if options.method == "rti":
        _rti_solver(tr)
        name, max_viol = RTI_PASS, RTI_MAX_VIOLATION
    else:
        name, max_viol = _full_pass(planner), FULL_MAX_VIOLATION
    mult = (in_force.lam_x, in_force.lam_g) if in_force.lam_x is not None else None
    if mult is not None and (mult[0] is None or len(mult[0]) != tr.n_w or mult[1] is None
                             or len(mult[1]) != len(tr.lbg)):
        mult = None
    t_solve = time.perf_counter()
    out = planner._solve_pass(tr, name, w0, par, lbw, ubw, mult if options.method == "rti" else None)
    solve_s = time.perf_counter() - t_solve
    rep = out["report"]
    viol = float(rep["constraint_violation"])
    res = ReplanResult(False, None, splice_s, state_stamp_s, solve_s=solve_s, iterations=int(rep["iterations"]),
                       violation=viol, status=str(rep["status"]), lam=(out["lam_x"], out["lam_g"]))
    if not (np.all(np.isfinite(out["w"])) and viol <= max_viol
            and (options.method == "rti" or bool(out["converged"]))):
        res.status = f"not used: {rep['status']}, violation {viol:.3g}"
        res.total_s = time.perf_counter() - t_wall
        return res
    plan = lean_plan(planner, tr, req, out["w"])
    dense = plan.dense()
    excess, where = limit_excess({**dense, "udot": plan.torque_rate_many(dense["t"] + plan.t[0])}, robot)
    if excess > planner.options.limit_tol:
        res.status = f"limit_violation: {excess:.3g} ({where})"
        res.total_s = time.perf_counter() - t_wall
        return res
    plan.status, plan.message = "ok", f"re-plan ({options.method}, {rep['status']})"
    plan.solve_time_s = solve_s
    plan.passes = [rep]
    plan.iterations = res.iterations
    plan.warm_started = True
    plan.max_constraint_violation = viol
    plan.limit_violation = excess
    res.ok, res.plan, res.status = True, plan, "ok"
    res.jump_q_rad = float(np.max(np.abs(plan.q[0] - ref_splice[0])))
    res.jump_qd_rad_s = float(np.max(np.abs(plan.qd[0] - ref_splice[1])))
    res.jump_u_nm = float(np.max(np.abs(plan.u[0] - ref_splice[3])))
    res.total_s = time.perf_counter() - t_wall
    return res


def lean_plan(planner: Planner, tr: Transcription, req: PlanRequest, w: np.ndarray) -> Plan:
    """The :class:`Plan` of ``w`` without the one-off plan's checks and metrics (status "pending")."""
    parts = tr.unpack(w)
    X, Xc = parts["X"], parts["Xc"]
    u = parts["Ubar"] * planner.robot.u_max
    t = tr.knot_times(parts["durations"])
    colloc = np.concatenate([X[:-1, None, :], Xc], axis=1)
    return Plan(status="pending", message="", task=req.task, payload_kg=req.payload, t=t,
                q=X[:, :3].copy(), qd=X[:, 3:].copy(),
                u=u if tr.torque == "linear" else np.vstack([u, u[-1:]]),
                colloc_tau=tr.tau.copy(), colloc_q=colloc[:, :, :3].copy(), colloc_qd=colloc[:, :, 3:].copy(),
                request=req.to_dict(), torque_interpolation=tr.torque, release_index=tr.release_knot,
                metrics={"duration_s": float(t[-1] - t[0])})
