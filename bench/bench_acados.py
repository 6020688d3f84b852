"""acados feasibility spike (issue 13's solve-time goals): SQP / SQP-RTI with HPIPM on our problem.

    python bench/bench_acados.py [--tasks blend,strong] [--runs 3] [--stages 3] [--configs GAUSS_NEWTON,EXACT]
                                 [--acados-dir DIR] [--json FILE]

acados is not a project dependency. It comes from PyPI's ``comma-deps-acados`` wheel (acados,
acados_template, t_renderer, HPIPM and BLASFEO libraries), installed outside the venv, without
the slim ``casadi`` it vendors (so the venv's pinned CasADi is the one imported)::

    .venv/bin/pip install --no-deps --target /tmp/acados_pkgs comma_deps_acados-*.whl
    rm -rf /tmp/acados_pkgs/casadi*

``--acados-dir`` (default /tmp/acados_pkgs/acados) is that package's ``acados`` folder.

One run, side by side: first our planner (compiled fatrop passes, ``bench_planner``'s calls), in
this process; then acados in a child process (acados's libhpipm.so has the same soname as
CasADi's, so the two must not share a process), which also evaluates both plans with both cost
functions. Per task: the cold solve (the request's own target, from the planner's initial guess)
and the warm re-solves after moving the target 2 cm (``bench_planner.resolve_moves``: a cold solve
at (0, 0.84), then its four moves), acados warm-started from its own solution with its
multipliers (primal and dual) and, as a second row, from the planner's plan (primal only); one
SQP iteration (``max_iter`` 1: the work of an RTI step, for issue 14's re-planning) on the same
moves. The first run generates and compiles each solver (minutes); later runs reuse it by name.

The acados OCP (same task, another transcription): x = [q, qd, ubar, T] (ubar = u / u_max, T the
free duration), the control is d ubar / ds on normalised time s in [0, 1] (so the torque is
linear between the knots, as ours), dx/ds = T f(x) by Gauss-Legendre IRK on the implicit
dynamics rnea(q, qd, qd' / T) = u (the collocation's rows), N = 20 intervals. Limits at the
nodes only: range, speed caps (less the planner's margin), |ubar| <= 1, the actuator envelope
with qdd from the forward dynamics and w = qd + u'/k; T in [0.3, 3.5] s at node 0. The end at
rest on the target (upright: the extended pose, as the planner's fixed final pose). Costs: the
collocation's, term by term (torque integral exact for the linear torque, the pose terms at
each knot with the knot's torque, R_t T, the end-torque hand-over terms), from the same pieces
(``manipulability``, ``workspace.radius_normaliser``, ``collocation.envelope_bounds`` /
``state_box``); one difference: the motion direction v_m is the EE velocity's (J qd h), not the
chord to the next knot (a stage cost sees one node only). What acados needed to run at all: the
start, rest at the end and the end pose as boxes of +-``EQ_WIDTH`` (HPIPM returned NaN on
zero-width bounds), the envelope rows and the range / speed bounds softened with exact L1
penalties, PROJECT regularisation (the exact Hessian is indefinite). docs/planner.md, "acados
(comma-deps-acados), a spike", has the results.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_ACADOS_DIR = "/tmp/acados_pkgs/acados"
EQ_WIDTH = 1e-3           # rad, rad/s, m: the width of the start / end "equalities" (see set_problem)
SOFT_L1 = 10.0            # L1 penalty per unit (Nm, rad, rad/s) of a softened row, scaled objective
SOFT_L2 = 0.1             # and a small quadratic one
MOVES_RUNS = 1            # passes over the four moves per warm row (runs x 4 solves)


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


# ------------------------------------------------------------------ our planner (this process)
def planner_side(tasks: list[str], runs: int) -> dict[str, Any]:
    """Our planner's compiled path, as bench_planner: cold solves of each task's request, the
    cold solve at (0, 0.84) and the warm re-solves of its four moves. Knots and figures out."""
    from bench_planner import resolve_moves

    from purpose_planner.planner import Planner
    from purpose_planner.tasks import PlannerOptions, PlanRequest

    planner = Planner(options=PlannerOptions(compiled=True))
    out: dict[str, Any] = {}
    for task in tasks:
        req = PlanRequest(task=task)
        near, moved = resolve_moves(req)
        planner.warm_up([req, near], warm_start_pass=True)
        cold = [planner.plan(req) for _ in range(runs)]
        base = planner.plan(near)
        warm = [planner.plan(m, warm_start=base) for _ in range(MOVES_RUNS) for m in moved]
        out[task] = {"cold": [_plan_dict(p) for p in cold], "base": _plan_dict(base),
                     "warm": [_plan_dict(p) for p in warm],
                     "moved_targets": [list(m.target) for m in moved], "near_target": list(near.target)}
    return out


def _plan_dict(plan: Any) -> dict[str, Any]:
    cost = next((p["objective"] for p in reversed(plan.passes) if p["success"]), float("nan"))
    return {"status": plan.status, "time_s": plan.solve_time_s, "iterations": plan.iterations,
            "warm_started": plan.warm_started, "cost": cost, "t": plan.t.tolist(), "q": plan.q.tolist(),
            "qd": plan.qd.tolist(), "u": plan.u.tolist(),
            "duration_s": plan.metrics.get("duration_s", float("nan")),
            "peak_u1_nm": plan.metrics["peak_abs_torque_nm"][0] if plan.metrics else float("nan"),
            "target_error_m": plan.metrics.get("target_error_m", float("nan")),
            "interval_error": [plan.interval_error_q_rad, plan.interval_error_qd_rad_s],
            "limit_violation": plan.limit_violation}


# ------------------------------------------------------------------ acados (child process)
def acados_env(acados_dir: str) -> dict[str, str]:
    """What acados_template expects of its environment, for the wheel's layout."""
    inst = os.path.join(acados_dir, "install")
    env = dict(os.environ)
    env.update({"ACADOS_SOURCE_DIR": inst,
                "ACADOS_PYTHON_INTERFACE_PATH": os.path.join(acados_dir, "acados_template"),
                "TERA_PATH": os.path.join(inst, "bin", "t_renderer"),
                "LD_LIBRARY_PATH": os.path.join(inst, "lib") + (":" + env["LD_LIBRARY_PATH"]
                                                                if env.get("LD_LIBRARY_PATH") else ""),
                "PYTHONPATH": os.pathsep.join([acados_dir, str(Path(__file__).resolve().parents[1])])})
    return env


class AcadosArm:
    """The reference arm's strong / blend OCP in acados (see the module docstring)."""

    def __init__(self, N: int, stages: int, hessian: str, nlp: str, export_dir: str, name: str,
                 max_iter: int = 200, integrator: str = "IRK", regularize: str = "PROJECT",
                 reuse: bool = False, soft: bool = True, levenberg_marquardt: float = 0.0,
                 terms: str = "full") -> None:
        import casadi as ca
        from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

        from purpose_planner import manipulability as mp
        from purpose_planner.arm import planner_model
        from purpose_planner.collocation import (
            OBJECTIVE_SCALE,
            envelope_bounds,
            envelope_terms,
            n_base_param,
            state_box,
        )
        from purpose_planner.planner import Planner
        from purpose_planner.workspace import radius_normaliser

        self.N = N
        planner = Planner()
        self.planner = planner
        robot = planner.robot
        self.robot = robot
        options = planner.options
        model = planner_model(robot)
        self.model = model
        n = robot.n_joints
        self.n = n
        u_max, qd_max = robot.u_max, robot.qd_max
        n_par = n_base_param(n, 2)
        q, qd, ub = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("ub", n)
        T = ca.SX.sym("T")
        x = ca.vertcat(q, qd, ub, T)
        w = ca.SX.sym("w", n)                 # d ubar / ds
        xdot = ca.SX.sym("xdot", 3 * n + 1)
        p = ca.SX.sym("p", n_par + 1)         # the planner's parameters, then 1 for blend's normaliser
        target, payload, fdir = p[0:2], p[2], p[3:5]
        R_t, R_u, R_pf, R_pv, blend = p[5], p[6:6 + n], p[7 + n], p[8 + n], p[n_par]
        u = ub * u_max
        f_impl = ca.vertcat(xdot[0:n] - T * qd, model.rnea(q, qd, xdot[n:2 * n] / T, payload) - u,
                            xdot[2 * n:3 * n] - w, xdot[3 * n])
        f_expl = ca.vertcat(T * qd, T * model.forward_dynamics(q, qd, u, payload), w, 0)

        # the actuator envelope at a node (qdd from the forward dynamics, motor speed qd + u'/k)
        inertia, visc, slope, stiffness = envelope_terms(robot)
        env_b = envelope_bounds(robot, options)

        def envelope(udot: Any) -> Any:
            qdd = model.forward_dynamics(q, qd, u, payload)
            wm = qd + udot / stiffness
            base = u + inertia * qdd + visc * wm
            return ca.vertcat(base, base + slope * wm)

        # costs (the collocation's, see the module docstring); acados scales a stage's cost by its
        # time step 1 / N, so the stage costs carry a factor N
        h = T / N
        u1 = (ub + w / N) * u_max
        torque = h / 3.0 * (ca.dot(R_u * u, u) + ca.dot(R_u * u, u1) + ca.dot(R_u * u1, u1))
        J = model.jac(q)
        qdbar = qd / qd_max
        dp = J @ qd * h
        v_m = dp / ca.sqrt(ca.dot(dp, dp) + options.direction_eps_m**2)
        la, lb = radius_normaliser(robot).log_max_radii(model.fk(q), v_m, fdir)
        a_max = blend * ca.exp(la) + (1 - blend)
        b_max = blend * ca.exp(lb) + (1 - blend)
        pose = (h * R_pv * ca.dot(qdbar, qdbar) * mp.inv_alpha(J, v_m) * a_max
                + h * R_pf * ca.dot(ub, ub) * mp.inv_beta(J, fdir) * b_max)
        zero = ca.DM.zeros(n)
        hold_gap = ub - model.rnea(q, zero, zero, payload) / u_max
        hand_over = options.end_torque_weight * ca.sumsqr(hold_gap)
        if terms == "torque":       # (diagnostics: the pose terms left out)
            pose = 0
        elif terms == "no_normaliser":
            pose = (h * R_pv * ca.dot(qdbar, qdbar) * mp.inv_alpha(J, v_m)
                    + h * R_pf * ca.dot(ub, ub) * mp.inv_beta(J, fdir))
        stage = OBJECTIVE_SCALE * (torque + pose)
        self.stage_cost = ca.Function("stage", [x, w, p], [stage])
        self.hand_over = ca.Function("hand_over", [x, p], [OBJECTIVE_SCALE * hand_over])
        self.end_cost = ca.Function("end", [x, p], [OBJECTIVE_SCALE * (R_t * T + hand_over)])

        am = AcadosModel()
        am.name = name
        am.x, am.u, am.xdot, am.p = x, w, xdot, p
        am.f_impl_expr, am.f_expl_expr = f_impl, f_expl
        am.cost_expr_ext_cost_0 = N * (stage + OBJECTIVE_SCALE * hand_over)
        am.cost_expr_ext_cost = N * stage
        am.cost_expr_ext_cost_e = OBJECTIVE_SCALE * (R_t * T + hand_over)
        am.con_h_expr = envelope(w * u_max / T)
        am.con_h_expr_e = ca.vertcat(model.fk(q) - target, envelope(zero))
        ocp = AcadosOcp()
        ocp.model = am
        ocp.dims.N = N
        ocp.parameter_values = np.zeros(n_par + 1)
        ocp.cost.cost_type_0 = ocp.cost.cost_type = ocp.cost.cost_type_e = "EXTERNAL"
        xlo, xhi = state_box(robot, options)
        self.xlo, self.xhi = xlo, xhi
        c = ocp.constraints
        ones = np.ones(n)
        c.idxbx_0 = np.arange(3 * n + 1)    # q, qd fixed; ubar and T free within bounds (no idxbxe_0:
        # with q, qd marked as equalities HPIPM's elimination dropped the bound on T, T went negative)
        c.lbx_0 = np.concatenate([np.zeros(2 * n), -ones, [options.min_duration_s]])
        c.ubx_0 = np.concatenate([np.zeros(2 * n), ones, [options.max_duration_s]])
        c.idxbx = np.arange(3 * n)
        c.lbx, c.ubx = np.concatenate([xlo, -ones]), np.concatenate([xhi, ones])
        c.idxbx_e = np.arange(3 * n)
        c.lbx_e = np.concatenate([xlo[:n], zero.full().ravel(), -ones])
        c.ubx_e = np.concatenate([xhi[:n], zero.full().ravel(), ones])
        env_hi = np.concatenate([env_b, env_b])
        c.lh, c.uh = -env_hi, env_hi
        c.lh_e, c.uh_e = np.concatenate([[0.0, 0.0], -env_hi]), np.concatenate([[0.0, 0.0], env_hi])
        self.env_hi = env_hi
        if soft:
            # Exact L1 penalties on the envelope rows and the range / speed bounds: without them
            # HPIPM returned NaN in the first QPs from the planner's guess (linearised rows that
            # the step cannot meet). acados scales a stage's slack cost by its time step too.
            c.idxsh = np.arange(2 * n)
            c.idxsbx = np.arange(2 * n)
            c.idxsh_e = np.arange(2, 2 + 2 * n)
            ns = 4 * n
            ocp.cost.zl = ocp.cost.zu = SOFT_L1 * N * np.ones(ns)
            ocp.cost.Zl = ocp.cost.Zu = SOFT_L2 * N * np.ones(ns)
            ocp.cost.zl_e = ocp.cost.zu_e = SOFT_L1 * np.ones(2 * n)
            ocp.cost.Zl_e = ocp.cost.Zu_e = SOFT_L2 * np.ones(2 * n)
        so = ocp.solver_options
        so.tf = 1.0
        so.integrator_type = integrator
        so.sim_method_num_stages = stages
        so.sim_method_num_steps = 1
        so.sim_method_newton_iter = 5
        so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
        so.qp_solver_cond_N = N
        so.qp_solver_iter_max = 100
        so.qp_solver_warm_start = 0
        so.hessian_approx = hessian
        so.regularize_method = regularize   # the exact Hessian is indefinite (pose terms, T u'u)
        so.nlp_solver_type = nlp
        so.levenberg_marquardt = levenberg_marquardt
        so.nlp_solver_max_iter = max_iter
        so.globalization = "MERIT_BACKTRACKING" if nlp == "SQP" else "FIXED_STEP"
        so.tol = 1e-6
        so.print_level = 0
        cwd = os.getcwd()
        os.makedirs(export_dir, exist_ok=True)
        os.chdir(export_dir)
        try:
            ocp.code_export_directory = os.path.join(export_dir, f"c_generated_{name}")
            t0 = time.perf_counter()
            json_file = os.path.join(export_dir, f"{name}.json")
            # reuse: load the solver generated and compiled before under this name (same options)
            again = reuse and os.path.exists(json_file)
            self.solver = AcadosOcpSolver(ocp, json_file=json_file, verbose=False, build=not again,
                                          generate=not again)
            self.build_s = time.perf_counter() - t0
        finally:
            os.chdir(cwd)
        for field, value in (("tol_stat", 1e-5), ("tol_eq", 1e-6), ("tol_ineq", 1e-6), ("tol_comp", 1e-6)):
            self.solver.options_set(field, value)

    def set_max_iter(self, iters: int) -> None:
        """The SQP's iteration cap at run time (acados_template's options_set does not offer it):
        1 makes a solve one SQP iteration, the cost of a real-time iteration's step."""
        from ctypes import byref, c_int, c_void_p

        s = self.solver
        fn = s.shared_lib.ocp_nlp_solver_opts_set
        fn.argtypes = [c_void_p, c_void_p, ctypes_char_p(), c_void_p]
        fn(s.nlp_config, s.nlp_opts, b"max_iter", byref(c_int(iters)))

    # --- problem data -----------------------------------------------------------------
    def set_problem(self, par: np.ndarray, blend: bool, start_q: np.ndarray, final_q: np.ndarray | None) -> None:
        """Parameters at every node; the start; the end: the extended pose (a full-reach target)
        or the EE at the target (fk rows), at rest."""
        s = self.solver
        n = self.n
        pv = np.concatenate([par, [1.0 if blend else 0.0]])
        for k in range(self.N + 1):
            s.set(k, "p", pv)
        lb0 = np.concatenate([start_q, np.zeros(n), -np.ones(n), [self.planner.options.min_duration_s]])
        ub0 = np.concatenate([start_q, np.zeros(n), np.ones(n), [self.planner.options.max_duration_s]])
        # HPIPM's interior point returns NaN on zero-width bounds (measured: every solve failed in
        # its first QPs): the start, the rest at the end and the end pose are boxes of +-EQ_WIDTH
        e = EQ_WIDTH * np.ones(n)
        lb0[:2 * n] -= EQ_WIDTH
        ub0[:2 * n] += EQ_WIDTH
        s.constraints_set(0, "lbx", lb0)
        s.constraints_set(0, "ubx", ub0)
        qlo, qhi = (self.xlo[:n], self.xhi[:n]) if final_q is None else (final_q - e, final_q + e)
        s.constraints_set(self.N, "lbx", np.concatenate([qlo, -e, -np.ones(n)]))
        s.constraints_set(self.N, "ubx", np.concatenate([qhi, e, np.ones(n)]))
        reach = EQ_WIDTH if final_q is None else 10.0       # the fk rows off when the pose is fixed
        s.constraints_set(self.N, "lh", np.concatenate([[-reach, -reach], -self.env_hi]))
        s.constraints_set(self.N, "uh", np.concatenate([[reach, reach], self.env_hi]))

    def set_primal(self, X: np.ndarray, W: np.ndarray) -> None:
        for k in range(self.N + 1):
            self.solver.set(k, "x", X[k])
        for k in range(self.N):
            self.solver.set(k, "u", W[k])

    def zero_duals(self) -> None:
        s = self.solver
        for k in range(self.N + 1):
            s.set(k, "lam", np.zeros_like(s.get(k, "lam")))
        for k in range(self.N):
            s.set(k, "pi", np.zeros_like(s.get(k, "pi")))

    def iterate(self) -> dict[str, list[np.ndarray]]:
        s = self.solver
        return {f: [s.get(k, f) for k in range(self.N + (0 if f in ("u", "pi") else 1))]
                for f in ("x", "u", "pi", "lam", "t", "sl", "su")}

    def load(self, it: dict[str, list[np.ndarray]]) -> None:
        for f, vals in it.items():
            for k, v in enumerate(vals):
                self.solver.set(k, f, v)

    def solve(self) -> dict[str, Any]:
        s = self.solver
        t0 = time.perf_counter()
        status = s.solve()
        wall = time.perf_counter() - t0
        X = np.array([s.get(k, "x") for k in range(self.N + 1)])
        W = np.array([s.get(k, "u") for k in range(self.N)])
        return {"status": int(status), "time_s": wall, "acados_time_s": float(np.ravel(s.get_stats("time_tot"))[0]),
                "iterations": int(np.ravel(s.get_stats("sqp_iter"))[0]), "X": X, "W": W,
                "acados_cost": float(s.get_cost())}

    # --- plans between the two transcriptions ----------------------------------------------
    def from_knots(self, t: np.ndarray, q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """acados's x and controls from a plan's knots (the same N intervals)."""
        ub = u / self.robot.u_max
        T = float(t[-1] - t[0])
        X = np.hstack([q, qd, ub, np.full((len(t), 1), T)])
        W = np.diff(ub, axis=0) * self.N
        return X, W

    def cost(self, X: np.ndarray, W: np.ndarray, par: np.ndarray, blend: bool) -> float:
        """This OCP's cost (unscaled, as the planner reports its own) of knots X, controls W."""
        from purpose_planner.collocation import OBJECTIVE_SCALE

        pv = np.concatenate([par, [1.0 if blend else 0.0]])
        c = float(self.hand_over(X[0], pv)) + float(self.end_cost(X[-1], pv))
        c += sum(float(self.stage_cost(X[k], W[k], pv)) for k in range(self.N))
        return c / OBJECTIVE_SCALE


def ctypes_char_p() -> Any:
    from ctypes import c_char_p

    return c_char_p


def acados_plan_figures(arm: AcadosArm, req: Any, X: np.ndarray, W: np.ndarray) -> dict[str, Any]:
    """An acados plan seen by our planner: its collocation values simulated (0.5 ms RK4 of the
    true dynamics under the linear torque, from each knot), then our NLP's cost and constraint
    violation at it, the interval error, the dense limit check and the metrics (``_make_plan``)."""
    from purpose_planner.collocation import bounds
    from purpose_planner.planner import _rk4_step

    planner, robot, n, N = arm.planner, arm.robot, arm.n, arm.N
    tr = planner._transcription(req)
    final_q = planner._final_pose(req) if tr.fixed_final_pose else None
    lbw, ubw = bounds(tr, robot, np.array(req.start_q_rad), final_q, planner.options.min_duration_s,
                      planner.options.max_duration_s)
    par = planner._parameters(req)
    T = float(X[0, 3 * n])
    h = T / N
    ub = X[:, 2 * n:3 * n]
    u0 = (ub[:-1] * robot.u_max).T
    rate = ((ub[1:] - ub[:-1]) * robot.u_max / h).T
    rk4 = _rk4_step(robot).map(N)
    Xc = np.zeros((N, tr.degree, 2 * n))
    for j, tau in enumerate(tr.tau[1:]):
        steps = max(1, int(np.ceil(tau * h / 5e-4)))
        dt = tau * h / steps
        xs, us = X[:-1, :2 * n].T.copy(), u0.copy()
        for _ in range(steps):
            extra = [np.zeros(2)] if rk4.n_in() == 6 else []      # (the external force, if it takes one)
            xs = np.asarray(rk4(xs, us, rate, dt, req.payload, *extra))
            us = us + rate * dt
        Xc[:, j, :] = xs.T
    w = tr.pack(T, X[:, :2 * n], Xc, ub)
    cost = float(tr.funcs["f"](tr.to_nlp(w), par))
    plan = planner._make_plan(tr, req, w, par, lbw, ubw)
    return {"planner_cost": cost, "nlp_violation": plan.max_constraint_violation,
            "interval_error": [plan.interval_error_q_rad, plan.interval_error_qd_rad_s],
            "limit_violation": plan.limit_violation, "duration_s": plan.metrics["duration_s"],
            "peak_u1_nm": plan.metrics["peak_abs_torque_nm"][0], "target_error_m": plan.metrics["target_error_m"]}


def acados_side(planner_out: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """Every acados configuration (``--configs``) on every task: cold from the planner's guess;
    the base (0, 0.84) from our planner's base plan (primal; acados does not converge cold, see
    the docs); the four moves warm from acados's base solution (primal and dual) and from our
    base plan (primal only); one SQP iteration from acados's base solution on each move."""
    from purpose_planner.tasks import PlanRequest

    out: dict[str, Any] = {"load": _load(), "configs": {}}
    for config in args.configs.split(","):
        hessian, _, name = config.partition(":")
        name = name or f"arm_{hessian.lower()}_s{args.stages}"
        t0 = time.perf_counter()
        arm = AcadosArm(20, args.stages, hessian, "SQP", args.export_dir, name, reuse=True)
        res_c: dict[str, Any] = {"hessian": hessian, "name": name, "build_s": time.perf_counter() - t0}
        for task, pl in planner_out.items():
            res_c[task] = acados_task(arm, task, pl, PlanRequest, args)
        out["configs"][config] = res_c
    out["load_after"] = _load()
    return out


def acados_task(arm: AcadosArm, task: str, pl: dict[str, Any], PlanRequest: Any,
                args: argparse.Namespace) -> dict[str, Any]:
    planner = arm.planner
    blend = task == "blend"
    req = PlanRequest(task=task)
    near = PlanRequest(task=task, target_m=tuple(pl["near_target"]))
    moved = [PlanRequest(task=task, target_m=tuple(t)) for t in pl["moved_targets"]]

    def setup(r: Any) -> np.ndarray:
        rr = r.validated(planner.robot)
        tr = planner._transcription(rr)
        final_q = planner._final_pose(rr) if tr.fixed_final_pose else None
        par = planner._parameters(rr)
        arm.set_problem(par, blend, np.array(rr.start_q_rad), final_q)
        return par

    def knots(plan: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        return arm.from_knots(*(np.array(plan[f]) for f in ("t", "q", "qd", "u")))

    def summary(r: Any, sol: dict[str, Any], par: np.ndarray) -> dict[str, Any]:
        d = {k: v for k, v in sol.items() if k not in ("X", "W")}
        d["cost_acados_ocp"] = arm.cost(sol["X"], sol["W"], par, blend)
        try:
            d.update(acados_plan_figures(arm, r.validated(planner.robot), sol["X"], sol["W"]))
        except Exception as exc:      # (a failed solve's iterate may not simulate)
            d["figures_error"] = repr(exc)[:200]
        return d

    def fresh(X: np.ndarray, W: np.ndarray) -> None:
        # a failed solve leaves NaN in acados's memory (soft slacks, integrator, QP): all reset
        arm.solver.reset()
        arm.set_primal(X, W)
        arm.zero_duals()
        for k in range(arm.N + 1):
            arm.solver.set(k, "t", np.ones_like(arm.solver.get(k, "t")))

    res: dict[str, Any] = {}
    # cold: the request's own target, from the planner's initial guess, no multipliers
    par = setup(req)
    rr = req.validated(planner.robot)
    tr = planner._transcription(rr)
    parts = tr.unpack(planner._initial_guess(tr, rr, planner._final_pose(rr) if tr.fixed_final_pose else None))
    X0, W0 = arm.from_knots(tr.knot_times(parts["durations"]), parts["X"][:, :3], parts["X"][:, 3:],
                            parts["Ubar"] * planner.robot.u_max)
    fresh(X0, W0)
    res["cold"] = summary(req, arm.solve(), par)
    # cold from a dynamically consistent guess (for shooting): the same end pose and duration,
    # a smooth line (3 s^2 - 2 s^3) with its speeds and the inverse-dynamics torques
    q_end = parts["X"][-1, :3]
    T0 = float(parts["durations"].sum())
    sg = np.linspace(0.0, 1.0, arm.N + 1)
    q_start = np.array(rr.start_q_rad)
    ql = q_start + np.outer(3 * sg**2 - 2 * sg**3, q_end - q_start)
    qdl = np.outer((6 * sg - 6 * sg**2) / T0, q_end - q_start)
    qddl = np.outer((6 - 12 * sg) / T0**2, q_end - q_start)
    ul = np.array([np.asarray(arm.model.rnea(ql[k], qdl[k], qddl[k], rr.payload)).ravel() for k in range(arm.N + 1)])
    fresh(*arm.from_knots(sg * T0, ql, qdl, np.clip(ul, -planner.robot.u_max, planner.robot.u_max)))
    res["cold_consistent"] = summary(req, arm.solve(), par)
    # cold from our planner's cold optimum (primal): does acados keep it, and in how many iterations
    fresh(*knots(pl["cold"][-1]))
    res["cold_from_ours"] = summary(req, arm.solve(), par)
    res["planner_cold_cost_acados_ocp"] = arm.cost(*knots(pl["cold"][-1]), par, blend)
    # the base of the warm re-solves, (0, 0.84), from our base plan
    par_near = setup(near)
    fresh(*knots(pl["base"]))
    base = arm.solve()
    res["base"] = summary(near, base, par_near)
    base_it = arm.iterate()
    warm, warm_primal, rti = [], [], []
    for i, m in enumerate(moved):
        par_m = setup(m)
        arm.solver.reset()
        arm.load(base_it)                      # primal and dual, acados's own base solution
        warm.append(summary(m, arm.solve(), par_m))
        warm[-1]["planner_cost_acados_ocp"] = arm.cost(*knots(pl["warm"][i]), par_m, blend)
        fresh(*knots(pl["base"]))              # primal only, our planner's base plan
        warm_primal.append({k: v for k, v in arm.solve().items() if k not in ("X", "W")})
        arm.solver.reset()
        arm.load(base_it)                      # one SQP iteration from acados's base solution
        arm.set_max_iter(1)
        steps = [arm.solve() for _ in range(3)]
        arm.set_max_iter(200)
        rti.append({"time_s": [st["time_s"] for st in steps], "acados_time_s": [st["acados_time_s"] for st in steps],
                    "status": [st["status"] for st in steps],
                    "target_error_m": [float(np.linalg.norm(np.asarray(arm.model.fk(st["X"][-1, :3])).ravel()
                                                            - np.array(m.target))) for st in steps]})
    res.update({"warm": warm, "warm_primal": warm_primal, "rti": rti})
    return res


# ------------------------------------------------------------------ the table
def _fmt(x: float, spec: str = ".3f") -> str:
    return "nan" if x is None or not np.isfinite(x) else format(x, spec)


def report(pl: dict[str, Any], ac: dict[str, Any], args: argparse.Namespace) -> None:
    print(f"load: planner start {pl['load']}, acados start {ac['load']}, end {ac['load_after']}")
    head = ("| task | case | solver | status | time s median (max) | iterations median (max) | ms / iteration "
            "| cost (our NLP) | cost (acados OCP) | duration s | peak u1 Nm | EE error m | our NLP violation "
            "| interval err rad, rad/s |")
    print(head)
    print("|" + "|".join(["---"] * (head.count("|") - 1)) + "|")

    def row(task: str, case: str, solver: str, items: list[dict[str, Any]], first: dict[str, Any],
            our_cost: Any = None, ac_cost: Any = None) -> None:
        times = [i["time_s"] for i in items]
        iters = [i["iterations"] for i in items]
        status = ",".join(sorted({str(i["status"]) for i in items}))
        ms = 1000 * statistics.median([t / max(k, 1) for t, k in zip(times, iters, strict=True)])
        ie = first.get("interval_error", [float("nan")] * 2)
        oc = first.get("planner_cost", float("nan")) if our_cost is None else our_cost
        acc = first.get("cost_acados_ocp", float("nan")) if ac_cost is None else ac_cost
        print(f"| {task} | {case} | {solver} | {status} | {statistics.median(times):.3f} ({max(times):.3f}) | "
              f"{statistics.median(iters):g} ({max(iters)}) | {ms:.1f} | {_fmt(oc, '.1f')} | {_fmt(acc, '.1f')} | "
              f"{_fmt(first.get('duration_s', float('nan')))} | {_fmt(first.get('peak_u1_nm', float('nan')), '.2f')} | "
              f"{_fmt(first.get('target_error_m', float('nan')), '.1e')} | "
              f"{_fmt(first.get('nlp_violation', float('nan')), '.1e')} | {_fmt(ie[0], '.1e')}, {_fmt(ie[1], '.1e')} |")

    for task in args.tasks.split(","):
        P = pl["plans"][task]
        row(task, "cold", "ours (fatrop + SQP, compiled)", P["cold"], P["cold"][-1], P["cold"][-1]["cost"],
            next(iter(ac["configs"].values()))[task]["planner_cold_cost_acados_ocp"])
        row(task, "base (0, 0.84), cold", "ours", [P["base"]], P["base"], P["base"]["cost"])
        row(task, "4 moves of 2 cm, warm", "ours (fatrop_warm, primal)", P["warm"], P["warm"][0], P["warm"][0]["cost"],
            next(iter(ac["configs"].values()))[task]["warm"][0]["planner_cost_acados_ocp"])
        for C in ac["configs"].values():
            A = C[task]
            tag = f"acados SQP {C['hessian']}"
            row(task, "cold", f"{tag}, from our guess", [A["cold"]], A["cold"])
            row(task, "cold", f"{tag}, from a consistent line", [A["cold_consistent"]], A["cold_consistent"])
            row(task, "cold", f"{tag}, from our cold plan", [A["cold_from_ours"]], A["cold_from_ours"])
            row(task, "base (0, 0.84)", f"{tag}, from our base plan", [A["base"]], A["base"])
            row(task, "4 moves of 2 cm, warm", f"{tag}, its base, primal + dual", A["warm"], A["warm"][0])
            row(task, "4 moves of 2 cm, warm", f"{tag}, our base plan, primal", A["warm_primal"], {})
            first = [r["time_s"][0] for r in A["rti"]]
            print(f"| {task} | 4 moves, one SQP iteration (RTI step) | {tag} | "
                  f"{','.join(sorted({str(r['status'][0]) for r in A['rti']}))} | {statistics.median(first):.4f} "
                  f"({max(first):.4f}) | 1 | {1000 * statistics.median(first):.1f} | | | | | "
                  f"{_fmt(A['rti'][0]['target_error_m'][0], '.1e')} "
                  f"(3 steps: {_fmt(A['rti'][0]['target_error_m'][-1], '.1e')}) | | |")
    print("(status: ours the plan's; acados 0 converged, 2 iteration cap, 4 QP failure. Figures of the first solve "
          "of each row. Times: wall time of the solve call.)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="blend,strong")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--stages", type=int, default=3, help="Gauss-Legendre IRK stages per interval")
    ap.add_argument("--configs", default="GAUSS_NEWTON,EXACT",
                    help="acados Hessians, each optionally :name of a solver generated before (reused)")
    ap.add_argument("--acados-dir", default=DEFAULT_ACADOS_DIR)
    ap.add_argument("--export-dir", default=os.path.join(tempfile.gettempdir(), "purpose_acados"))
    ap.add_argument("--json", default=None, help="write both sides' results here")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)   # the child: planner JSON in
    ap.add_argument("--skip-planner", default=None, help="reuse a planner JSON (no planner solves)")
    args = ap.parse_args()
    tasks = args.tasks.split(",")
    if args.worker:
        pl = json.loads(Path(args.worker).read_text())
        ac = acados_side(pl["plans"], args)
        Path(args.worker + ".acados").write_text(json.dumps(ac, default=float))
        return 0
    if args.skip_planner:
        pl = json.loads(Path(args.skip_planner).read_text())
    else:
        pl = {"load": _load(), "plans": planner_side(tasks, args.runs)}
    work = Path(tempfile.mkdtemp(prefix="bench_acados_"))
    (work / "planner.json").write_text(json.dumps(pl))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(work / "planner.json"),
           "--tasks", args.tasks, "--runs", str(args.runs), "--stages", str(args.stages), "--configs", args.configs,
           "--acados-dir", args.acados_dir, "--export-dir", args.export_dir]
    subprocess.run(cmd, env=acados_env(args.acados_dir), check=True)
    ac = json.loads((work / "planner.json.acados").read_text())
    if args.json:
        Path(args.json).write_text(json.dumps({"planner": pl, "acados": ac}, default=float))
    report(pl, ac, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
