"""Collocation (the planner's) against multiple shooting (purpose_planner.shooting), side by side.

    python bench/bench_transcriptions.py [--tasks strong,fast,blend] [--runs 1] [--substeps 4]
                                         [--warm-moves 4] [--compiled]

Per task, in one process: the planner's cold solve (fatrop, then the SQP pass) and its warm
re-solves of ``bench_planner.resolve_moves`` (2 cm target moves; fast: 0.02 rad start moves),
then the shooting NLP's fatrop pass (the collocation's options) cold from the planner's guess
(hold torques), from the collocation optimum's knots (``fatrop_refine``: the warm barrier with
the cold tolerance and cap; shooting's own optimum near the collocation's, also when its cold
pass fails) and warm on the same moves (from its own
optimum of the moves' base). Reported: iterations; per iteration fatrop's own timers (total,
search direction = its Riccati recursion, Hessian, constraint Jacobian); the NLP functions'
instruction counts; cold and warm wall times; the optimum's cost (each NLP's own; and the
shooting cost of the collocation plan's knots) and duration; accuracy by a forward simulation
of the planned torque on the true dynamics (0.5 ms RK4: the per-interval defect at the next
knot, open loop over the whole plan, the 1 ms dense limit excess). ``--compiled`` compiles the
collocation's fatrop passes (cached); the shooting passes stay uncompiled (their Hessian is
~10 M instructions: see docs/planner.md), so without it both are uncompiled.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_planner import resolve_moves  # noqa: E402

from purpose_planner.planner import Planner, limit_excess  # noqa: E402
from purpose_planner.shooting import ShootingPlanner, forward_simulation  # noqa: E402
from purpose_planner.tasks import PlannerOptions, PlanRequest  # noqa: E402


def load() -> str:
    return os.getloadavg().__repr__() if hasattr(os, "getloadavg") else subprocess.getoutput("uptime")


def per_iteration(stats: dict[str, Any], iterations: int) -> dict[str, float]:
    """fatrop's own timers per iteration, ms."""
    f = stats.get("fatrop", {})
    n = max(iterations, 1)
    return {key: 1e3 * float(f.get(name, float("nan"))) / n
            for key, name in (("total", "time_total"), ("sd", "compute_sd_time"),
                              ("hess", "eval_hess_time"), ("jac", "eval_jac_time"))}


def instructions(solver: Any) -> str:
    try:
        return "/".join(f"{solver.get_function(fn).n_instructions() / 1e6:.2f}" for fn in ("nlp_hess_l", "nlp_jac_g"))
    except Exception:   # a compiled (loaded) solver does not expose them
        return "n/a"


def accuracy(plan: Any, robot: Any) -> dict[str, float]:
    sim = forward_simulation(plan, robot)
    excess, where = limit_excess(sim["dense"], robot)
    return {**{k: v for k, v in sim.items() if k != "dense"}, "limit_excess": excess, "limit_where": where}


def row_fmt(x: float, digits: int = 3) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}g}"


def stage_compiled(task: str, substeps: int, calls: int = 2000) -> dict[str, float]:
    """The shooting NLP's derivatives of one stage compiled to C (gcc, the collocation's
    ``JIT_FLAGS``): the stage Lagrangian's Hessian (sigma c + lam'F + mu'rows over [x, u]) and the
    stage Jacobian of [F; rows], us per call, their instructions and compile s; times the stages
    of the NLP this gives a compiled floor of fatrop's eval_hess / eval_jac per iteration (fatrop
    evaluates the whole NLP's, ``nlp_hess_l``, whose 10 M instructions are too many to compile)."""
    import casadi as ca

    from purpose_planner.collocation import JIT_FLAGS
    from purpose_planner.shooting import build_shooting
    from purpose_robot.description import REFERENCE_ROBOT

    st = build_shooting(task, 20, False, REFERENCE_ROBOT, PlannerOptions(), substeps)
    stage = st.funcs["stage0"]
    x, u, par = ca.SX.sym("x", st.nx), ca.SX.sym("u", 3), ca.SX.sym("par", 12)
    F, rows, c = stage(x, u, par)
    lam, mu, sigma = ca.SX.sym("lam", F.numel()), ca.SX.sym("mu", rows.numel()), ca.SX.sym("sigma")
    xu = ca.vertcat(x, u)
    H = ca.hessian(sigma * c + ca.dot(lam, F) + ca.dot(mu, rows), xu)[0]
    J = ca.jacobian(ca.vertcat(F, rows), xu)
    jit = {"flags": list(JIT_FLAGS), "verbose": False, "compiler": "gcc"}
    opts: dict[str, Any] = {"jit": True, "compiler": "shell", "jit_options": jit}
    out: dict[str, float] = {}
    cwd = os.getcwd()
    work = tempfile.mkdtemp(prefix="purpose-stage-jit-")
    os.chdir(work)   # CasADi writes the generated C to the working folder
    rng = np.random.default_rng(0)
    args_h = [rng.uniform(0.1, 1, st.nx), rng.uniform(-0.5, 0.5, 3), np.r_[0, 0.8, 2, 0, -1, np.ones(7)],
              rng.normal(size=F.numel()), rng.normal(size=rows.numel()), 1.0]
    for name, expr, ins in (("hess", H, [x, u, par, lam, mu, sigma]), ("jac", J, [x, u, par])):
        plain = ca.Function(f"stage_{name}", ins, [expr])
        t0 = time.perf_counter()
        fun = ca.Function(f"stage_{name}", ins, [ca.cse(expr)], opts)
        out[f"{name}_compile_s"] = time.perf_counter() - t0
        out[f"{name}_instr"] = plain.n_instructions()
        a = args_h if name == "hess" else args_h[:3]
        fun(*a)
        t0 = time.perf_counter()
        for _ in range(calls):
            fun(*a)
        out[f"{name}_us"] = 1e6 * (time.perf_counter() - t0) / calls
    os.chdir(cwd)
    shutil.rmtree(work, ignore_errors=True)
    out["stages"] = st.grid
    return out


HEAD = ("| task | transcription | cold status | cold iters | ms/iter total (Riccati / Hessian / Jacobian) "
        "| Hessian / Jacobian M instr | cold s | warm median s (iters, ok) | from the collocation optimum "
        "(ok, iters, s) | cost | shooting cost of the collocation knots | duration s "
        "| defect rad, rad/s | open loop rad, rad/s (end) | dense limit excess |")


def print_row(r: dict[str, Any]) -> None:
    p, a = r["per"], r["acc"]
    fc = r.get("from_coll")
    fc_s = "-" if fc is None else f"{'ok' if fc[0] else 'x'}, {fc[1]}, {fc[2]:.1f}"
    print(f"| {r['task']} | {r['tr']} | {r['ok']} | {r['iters']} | {p['total']:.1f} ({p['sd']:.2f} / "
          f"{p['hess']:.1f} / {p['jac']:.1f}) | {r['instr']} | {r['cold_s']:.2f} | {row_fmt(r['warm_s'])} "
          f"({row_fmt(r['warm_iters'])}, {r['warm_ok']}) | {fc_s} | {row_fmt(r['cost'], 6)} | "
          f"{row_fmt(r['cross'], 6)} | {r['T']:.3f} | {a['defect_q_rad']:.1e}, {a['defect_qd_rad_s']:.1e} | "
          f"{a['open_loop_q_rad']:.1e}, {a['open_loop_qd_rad_s']:.1e} ({a['end_q_rad']:.1e}, "
          f"{a['end_qd_rad_s']:.1e}) | {a['limit_excess']:.2g} {a['limit_where']} | load {load()}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="strong,fast,blend")
    ap.add_argument("--runs", type=int, default=1, help="cold solves per transcription (median)")
    ap.add_argument("--substeps", type=int, default=4)
    ap.add_argument("--warm-moves", type=int, default=4, help="how many of the four moves to re-solve warm")
    ap.add_argument("--compiled", action="store_true")
    ap.add_argument("--shooting-max-iter", type=int, default=150,
                    help="iteration cap of the shooting passes (uncompiled, ~1 s per iteration)")
    ap.add_argument("--stage-compiled", action="store_true",
                    help="only: the shooting stage's Hessian and Jacobian compiled, us per call (see stage_compiled)")
    args = ap.parse_args()
    if args.stage_compiled:
        for task in args.tasks.split(","):
            print(task, {k: round(v, 2) for k, v in stage_compiled(task, args.substeps).items()}, flush=True)
        return 0
    started = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    load0 = load()
    planner = Planner(options=PlannerOptions(compiled=args.compiled))
    shoot = ShootingPlanner(Planner(options=PlannerOptions(fatrop_max_iter=args.shooting_max_iter)),
                            substeps=args.substeps)
    robot = planner.robot
    rows: list[dict[str, Any]] = []
    print(f"started {started}, load {load0}; collocation {'compiled' if args.compiled else 'uncompiled'}, "
          f"shooting uncompiled, RK4 x {args.substeps}")
    print(HEAD)
    print("|" + "|".join(["---"] * (HEAD.count("|") - 1)) + "|", flush=True)
    for task in args.tasks.split(","):
        req = PlanRequest(task=task)
        near, moved = resolve_moves(req)
        moved = moved[:args.warm_moves]
        # --- collocation -------------------------------------------------------------
        planner.warm_up([req, near], warm_start_pass=True)
        tr = planner._transcription(req.validated(robot))
        c_times, plan = [], None
        for _ in range(args.runs):
            plan = planner.plan(req)
            c_times.append(plan.solve_time_s)
        assert plan is not None
        c_iters = plan.passes[0]["iterations"]
        c_per = per_iteration(tr.solver(plan.passes[0]["solver"]).stats(), c_iters)
        c_base = planner.plan(near)
        c_warm = [planner.plan(m, warm_start=c_base) for m in moved]
        c_acc = accuracy(plan, robot)
        rows.append({
            "task": task, "tr": "collocation d=5", "ok": plan.status, "iters": c_iters,
            "per": c_per, "instr": instructions(tr.solver("fatrop")),
            "cold_s": statistics.median(c_times),
            "warm_s": statistics.median([w.solve_time_s for w in c_warm]) if c_warm else float("nan"),
            "warm_iters": statistics.median([w.iterations for w in c_warm]) if c_warm else float("nan"),
            "warm_ok": sum(w.ok for w in c_warm),
            "cost": plan.passes[0]["objective"], "T": plan.duration_s, "acc": c_acc,
            "cross": float("nan"),
        })
        print_row(rows[-1])
        print(f"[{task}] collocation: {plan.status} {c_iters} it, {c_times} s", flush=True)
        # --- shooting ------------------------------------------------------------------
        st = shoot.transcription(req)
        t0 = time.perf_counter()
        st.solver("fatrop")
        st.solver("fatrop_warm")
        st.solver("fatrop_refine")
        build_s = time.perf_counter() - t0
        s_cold = [shoot.solve(req) for _ in range(args.runs)]
        cold = s_cold[-1]
        print(f"[{task}] shooting cold: success {cold.success} {cold.iterations} it {cold.time_s:.1f} s "
              f"(build {build_s:.0f} s)", flush=True)
        # from the collocation optimum's knots: shooting's own optimum near it
        _, _, lbz, ubz, par = shoot.problem(req)
        z_coll = st.pack(np.array([plan.duration_s]) if st.n_phases == 1 else
                         np.array([plan.t[plan.release_index], plan.duration_s - plan.t[plan.release_index]]),
                         np.hstack([plan.q, plan.qd]), plan.u / robot.u_max)
        cross = float(st.funcs["f"](np.clip(z_coll, lbz, ubz), par))
        from_coll = shoot.solve(req, warm_start=z_coll, name="fatrop_refine")
        best = cold if cold.success else from_coll
        print(f"[{task}] shooting from the collocation optimum: success {from_coll.success} "
              f"{from_coll.iterations} it {from_coll.time_s:.1f} s", flush=True)
        # the moves' base: shooting's optimum near the collocation base's knots (its own cold
        # solve of it is the task's, above)
        zc = st.pack(np.array([c_base.duration_s]) if st.n_phases == 1 else
                     np.array([c_base.t[c_base.release_index], c_base.duration_s - c_base.t[c_base.release_index]]),
                     np.hstack([c_base.q, c_base.qd]), c_base.u / robot.u_max)
        s_base = shoot.solve(near, warm_start=zc, name="fatrop_refine")
        s_warm = [shoot.solve(m, warm_start=s_base.z) for m in moved] if s_base.success else []
        s_per = per_iteration(cold.stats, cold.iterations)
        s_per_w = per_iteration(from_coll.stats, from_coll.iterations)
        rows.append({
            "task": task, "tr": f"shooting RK4x{args.substeps}", "ok": "converged" if cold.success else "failed",
            "iters": cold.iterations, "per": s_per, "instr": instructions(st.solver("fatrop")),
            "cold_s": statistics.median([r.time_s for r in s_cold]),
            "warm_s": statistics.median([w.time_s for w in s_warm]) if s_warm else float("nan"),
            "warm_iters": statistics.median([w.iterations for w in s_warm]) if s_warm else float("nan"),
            "warm_ok": sum(w.success for w in s_warm),
            "cost": best.objective if best.success else float("nan"), "T": best.plan.duration_s,
            "acc": accuracy(best.plan, robot), "cross": cross,
            "from_coll": (from_coll.success, from_coll.iterations, from_coll.time_s, s_per_w["total"]),
        })
        print_row(rows[-1])
    print(f"ended {datetime.now(UTC).strftime('%H:%M UTC')}, load {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
