"""How far are the plans from the grid-converged optimum of their own cost? (issue 16 item 5)

    python bench/bench_near_optimum.py [--tasks strong,blend,fast] [--settings "grid 20;grid 40"]
                                       [--cases default|"strong:0.1,0.8:0;fast::2"]
                                       [--reference-quadrature both|auto|knot|collocation]
                                       [--no-reference] [--timing --compiled --runs 3]

For each task (the reference problems; ``--cases``: other targets and payloads, ``task:x,y:kg``
separated by ';', the target empty for fast; "default": ``CASES``) it solves the problem with
each setting (``SETTINGS``: the default grid 20, the pose terms at the collocation points, grid
40, grid 20 refined to 40, free interval lengths ``PlannerOptions.free_intervals`` at grid 20
and 24; ``ROUTES``: the planner's own routes, ``PlannerOptions.route`` "paper" and "near_optimal",
from the request at grid 20) and prints the status, duration, the NLP's cost, the same plan's cost with the pose terms
integrated on its interpolant (``integrated_cost``: 5-point Gauss on 8 pieces of every interval,
the motion direction the EE velocity's; the torque and duration terms are exact already), the
gaps to the converged optimum, iterations and solve time. The converged optimum (``--no-reference``
skips it, minutes): the default plan carried to grid 40 and 80 (resampled, then ``fatrop_refine``;
IPOPT warm from the same start if that fails), for the knot rule and for the collocation-point
quadrature; the gaps are to the grid-80 NLP cost of the same quadrature and to the lowest
integrated cost of the grid-80 plans. ``--reference-quadrature auto`` continues only the
quadrature that matters for the task's integrated cost (blend: collocation, strong and fast:
knot; their pose terms are a small part, docs/planner.md) to halve the minutes.

``--timing`` instead times each setting (``--compiled``: fatrop compiled to C, minutes per
problem structure the first time): the median cold solve over ``--runs`` and the warm re-solves
of ``bench_planner.py`` (target moved 2 cm four ways; fast: start moved 0.02 rad).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_planner import resolve_moves  # noqa: E402

from purpose_planner import manipulability as mp  # noqa: E402
from purpose_planner.collocation import collocation_tables  # noqa: E402
from purpose_planner.plan import Plan  # noqa: E402
from purpose_planner.plan import subdivided as subdivided_plan  # noqa: E402
from purpose_planner.planner import NEAR_OPTIMAL_ROUTE, Planner  # noqa: E402
from purpose_planner.tasks import PlannerOptions, PlanRequest  # noqa: E402
from purpose_planner.workspace import radius_normaliser  # noqa: E402
from purpose_robot.model import arm_model  # noqa: E402

FREE = (0.6, 1.2)   # free_intervals (s_min, s_max) of the free settings (1.3-2.0: inaccurate plans)
# name: (grid, pose quadrature, refined from grid 20, free_intervals)
SETTINGS: dict[str, tuple[int, str, bool, tuple[float, float] | None]] = {
    "grid 20": (20, "knot", False, None),
    "grid 20, collocation": (20, "collocation", False, None),
    "grid 40": (40, "knot", False, None),
    "grid 40, collocation": (40, "collocation", False, None),
    "grid 20 -> 40": (40, "knot", True, None),
    "grid 20 -> 40, collocation": (40, "collocation", True, None),
    "grid 20, free": (20, "knot", False, FREE),
    "grid 24, free": (24, "knot", False, FREE),
    "grid 20, collocation, free": (20, "collocation", False, FREE),
    "grid 24, collocation, free": (24, "collocation", False, FREE),
    "grid 40, degree 3": (40, "knot", False, None),
    "grid 40, collocation, degree 3": (40, "collocation", False, None),
    "grid 30, collocation, degree 3": (30, "collocation", False, None),
    "grid 20 -> 40, degree 3": (40, "knot", True, None),
    "grid 20 -> 40, collocation, degree 3": (40, "collocation", True, None),
    "default -> grid 40, collocation, degree 3": (40, "collocation", True, None),
    "default -> grid 40, degree 3": (40, "knot", True, None),
}
# settings that are a planner route (PlannerOptions.route), solved from the request at grid 20
ROUTES = {"near-optimal route": "near_optimal", "paper route": "paper"}
# refined settings whose coarse plan is the default one (grid 20, degree 5, knot quadrature),
# resampled onto the finer grid's collocation points of the setting's degree
FROM_DEFAULT = {"default -> grid 40, collocation, degree 3", "default -> grid 40, degree 3"}
# the collocation degree of a setting (the rest: the planner's 5); cubic state polynomials
# halve an iteration's linear algebra (stages of 8 + 6 d variables), so twice the intervals
# cost about what grid 20 at degree 5 does
DEGREE = {name: 3 for name in SETTINGS if name.endswith("degree 3")}
PIECES = 8          # integrated_cost: Gauss pieces per interval
# --cases default: other targets and payloads (issue 16 item 5), one payload per target
CASES = ("strong:0.1,0.8:0;strong:-0.2,0.75:2;strong:0.3,0.6:6;"
         "blend:0.1,0.8:0;blend:-0.2,0.75:2;blend:0.3,0.6:6;"
         "fast::0.5;fast::2;fast::4")


def parse_cases(text: str) -> list[tuple[str, dict[str, Any]]]:
    """``task:x,y:kg;...`` -> [(label, PlanRequest fields)] (x,y empty: the task's default target)."""
    out = []
    for item in (CASES if text == "default" else text).split(";"):
        task, target, kg = (item.split(":") + ["", ""])[:3]
        fields: dict[str, Any] = {"task": task}
        if target:
            fields["target_m"] = tuple(float(v) for v in target.split(","))
        if kg:
            fields["payload_kg"] = float(kg)
        out.append((item, fields))
    return out


def subdivided(plan: Plan, factors: tuple[int, int], degree: int | None = None) -> Plan:
    """``purpose_planner.plan.subdivided`` onto ``degree``'s collocation points (None: the plan's)."""
    return subdivided_plan(plan, factors, None if degree is None else collocation_tables(degree)[0])


_INTEGRANDS: dict[str, Any] = {}


def pose_integrand(planner: Planner, task: str) -> Any:
    """The pose terms' integrand (per second) at (q, qd, u / u_max), v_m the EE velocity's
    direction: the continuous limit of the NLP's pose terms."""
    if task not in _INTEGRANDS:
        robot = planner.robot
        model = arm_model(robot)
        q, qd, ub, fdir = ca.SX.sym("q", 3), ca.SX.sym("qd", 3), ca.SX.sym("ub", 3), ca.SX.sym("fdir", 2)
        R_pf, R_pv = ca.SX.sym("R_pf"), ca.SX.sym("R_pv")
        J = model.jac(q)
        pd = J @ qd
        v = pd / ca.sqrt(ca.dot(pd, pd) + 1e-6)
        qdbar = qd / robot.qd_max
        if task == "strong":
            e = R_pf * ca.dot(ub, ub) * mp.inv_beta(J, fdir)
        elif task == "fast":
            e = R_pv * ca.dot(qdbar, qdbar) * mp.inv_alpha(J, v)
        else:
            la, lb = radius_normaliser(robot).log_max_radii(model.fk(q), v, fdir)
            e = (R_pv * ca.dot(qdbar, qdbar) * mp.inv_alpha(J, v) * ca.exp(la)
                 + R_pf * ca.dot(ub, ub) * mp.inv_beta(J, fdir) * ca.exp(lb))
        _INTEGRANDS[task] = ca.Function("pose_integrand", [q, qd, ub, fdir, R_pf, R_pv], [e])
    return _INTEGRANDS[task]


def integrated_cost(planner: Planner, req: PlanRequest, plan: Plan) -> tuple[float, float, float]:
    """(the plan's cost with its pose terms integrated, the NLP's cost, the NLP's pose terms)."""
    req = req.validated(planner.robot)
    tr = planner._transcription(req)
    z = tr.to_nlp(planner._pack_plan(tr, plan))
    par = np.asarray(planner._parameters(req), dtype=float)
    weights = req.task_weights
    i_w = 5                                  # par: target (2), payload, force direction (2), weights
    no_pose = par.copy()
    no_pose[i_w + 5:i_w + 7] = 0.0           # R_pf, R_pv
    assert np.isclose(par[i_w + 5], weights.R_pf) and np.isclose(par[i_w + 6], weights.R_pv)
    nlp = float(tr.funcs["f"](z, par))
    rest = float(tr.funcs["f"](z, no_pose))
    end = plan.release_index if plan.release_index is not None else len(plan.t) - 1
    gx, gw = np.polynomial.legendre.leggauss(5)
    a, b = plan.t[:end], plan.t[1:end + 1]
    lo = a[:, None] + (b - a)[:, None] * np.arange(PIECES)[None, :] / PIECES       # (end, PIECES)
    width = ((b - a) / PIECES)[:, None, None]
    ts = (lo[:, :, None] + width * (gx + 1)[None, None, :] / 2).ravel()
    ws = (np.broadcast_to(width, (end, PIECES, 5)) * gw[None, None, :] / 2).ravel()
    s = plan.sample_many(ts)
    f = pose_integrand(planner, req.task).map(len(ts))
    vals = np.asarray(f(s["q"].T, s["qd"].T, (s["u"] / planner.robot.u_max).T,
                        np.tile(par[3:5, None], (1, len(ts))), weights.R_pf, weights.R_pv)).ravel()
    return rest + float(vals @ ws), nlp, nlp - rest


def planner_for(quadrature: str, free: tuple[float, float] | None = None, **kw: Any) -> Planner:
    return Planner(options=PlannerOptions(pose_quadrature=quadrature, free_intervals=free, **kw))


def refined(planners: dict[str, Planner], req: PlanRequest, start: Plan) -> Plan:
    """``req`` (a finer grid) solved from ``start`` (subdivided onto it): fatrop_refine, then from a
    larger barrier (fatrop_refine_mu), else IPOPT warm."""
    failed: list[dict[str, Any]] = []
    for name in ("refine", "refine_mu", "ipopt"):
        plan = planners[name].plan(req, warm_start=start)
        if plan.ok:
            break
        failed += [{**p, "success": False} for p in plan.passes]
    plan.passes = failed + plan.passes
    plan.iterations += sum(p["iterations"] for p in failed)
    plan.solve_time_s += sum(float(p.get("time_s", 0.0)) for p in failed)
    return plan


def request(case: dict[str, Any], grid: int, degree: int | None = None) -> PlanRequest:
    return PlanRequest(**{**case, "grid": grid, "degree": degree})


def route_planner(setting: str, cache: dict[Any, Any], compiled: bool = False) -> Planner:
    return cache.setdefault(("route", setting, compiled),
                            Planner(options=PlannerOptions(route=ROUTES[setting], compiled=compiled)))


def layout(setting: str, case: dict[str, Any], cache: dict[Any, Any]) -> tuple[PlanRequest, Planner | None]:
    """(the request a setting's plan solves, a planner of its transcription; None: the bench's judge)."""
    if setting in ROUTES:
        planner = route_planner(setting, cache)
        if setting == "paper route" or case["task"] not in NEAR_OPTIMAL_ROUTE:
            return request(case, 20), planner
        _, fine, step = planner._near_optimal_request(request(case, 20))
        return fine, step
    return request(case, SETTINGS[setting][0], DEGREE.get(setting)), None


def solve(setting: str, case: dict[str, Any], cache: dict[Any, dict[str, Planner]]) -> Plan:
    if setting in ROUTES:
        return route_planner(setting, cache).plan(request(case, 20))
    grid, quad, refine, free = SETTINGS[setting]
    if free is not None:
        planner = cache.setdefault((quad, free), {"cold": planner_for(quad, free)})["cold"]
        return planner.plan(request(case, grid))
    degree = DEGREE.get(setting)
    planners = cache.setdefault(quad, {
        "cold": planner_for(quad),
        "refine": planner_for(quad, passes=("fatrop_refine",), fallback=None),
        "refine_mu": planner_for(quad, passes=("fatrop_refine_mu",), fallback=None),
        "ipopt": planner_for(quad, passes=("ipopt",), fallback=None, warm_tol=PlannerOptions().tol)})
    if not refine:
        return planners["cold"].plan(request(case, grid, degree))
    if setting in FROM_DEFAULT:
        coarse = cache.setdefault("default", {"cold": Planner()})["cold"].plan(request(case, 20))
    else:
        coarse = planners["cold"].plan(request(case, 20, degree))
    plan = refined(planners, request(case, grid, degree), subdivided(coarse, (grid // 20, 1), degree))
    plan.passes = [{**p, "solver": "grid 20 " + p["solver"]} for p in coarse.passes] + plan.passes
    plan.iterations += coarse.iterations
    plan.solve_time_s += coarse.solve_time_s
    return plan


def passes_text(plan: Plan) -> str:
    return ", ".join(f"{p['solver']}{'' if p['success'] else ' x'} {p['iterations']}" for p in plan.passes)


def reference(case: dict[str, Any], quad: str, cache: dict[Any, dict[str, Planner]]) -> Plan:
    """The continuation of the grid-20 plan to grid 40 and 80."""
    plan = solve("grid 20" if quad == "knot" else "grid 20, collocation", case, cache)
    for grid in (40, 80):
        f = grid // (plan.release_index or len(plan.t) - 1)
        plan = refined(cache[quad], request(case, grid), subdivided(plan, (f, 1)))
        print(f"  reference {case} {quad} grid {grid}: {plan.status}, {plan.duration_s:.3f} s, "
              f"{passes_text(plan)} ({plan.solve_time_s:.1f} s)", flush=True)
    return plan


def timing(args: argparse.Namespace, settings: list[str], tasks: list[str]) -> int:
    print(f"{args.runs} runs, fatrop {'compiled' if args.compiled else 'uncompiled'}")
    print("| task | setting | status | cold median s (min) | iterations | warm median s (max), ok | warm iterations |")
    print("|---|---|---|---|---|---|---|")
    for setting in settings:
        if setting in ROUTES:
            grid, degree, planner = 20, None, route_planner(setting, {}, args.compiled)
        else:
            grid, quad, refine, free = SETTINGS[setting]
            if refine:
                continue
            degree, planner = DEGREE.get(setting), planner_for(quad, free, compiled=args.compiled)
        for task in tasks:
            req = PlanRequest(task=task, grid=grid, degree=degree)
            planner.warm_up([req])
            plans = [planner.plan(req) for _ in range(args.runs)]
            times = [p.solve_time_s for p in plans]
            near, moved = resolve_moves(req)
            planner.warm_up([near], warm_start_pass=True)
            base = planner.plan(near)
            warm = [planner.plan(m, warm_start=base) for m in moved for _ in range(max(1, args.runs // 2))]
            wt = [p.solve_time_s for p in warm]
            print(f"| {task} | {setting} | {plans[0].status} | {statistics.median(times):.3f} ({min(times):.3f}) | "
                  f"{plans[0].iterations} | {statistics.median(wt):.3f} ({max(wt):.3f}), {sum(p.ok for p in warm)}"
                  f"/{len(warm)} | {statistics.median([p.iterations for p in warm]):g} |", flush=True)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="strong,blend,fast")
    ap.add_argument("--settings", default=";".join(SETTINGS), help="names of SETTINGS or ROUTES, separated by ';'")
    ap.add_argument("--cases", default=None, help='"default" (CASES) or task:x,y:kg;... (instead of --tasks)')
    ap.add_argument("--reference-quadrature", default="both", choices=("both", "auto", "knot", "collocation"),
                    help="the quadratures continued to grid 80 (auto: blend collocation, else knot)")
    ap.add_argument("--no-reference", action="store_true", help="skip the continuation to grid 80")
    ap.add_argument("--timing", action="store_true", help="time the settings instead (cold, warm)")
    ap.add_argument("--compiled", action="store_true")
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    tasks, settings = args.tasks.split(","), args.settings.split(";")
    if args.timing:
        return timing(args, settings, tasks)
    cache: dict[Any, dict[str, Planner]] = {}
    judges: dict[Any, Planner] = {}

    def judge(quad: str, free: tuple[float, float] | None = None) -> Planner:
        """A planner of the plan's own layout (free intervals: its scales) to evaluate its cost."""
        return judges.setdefault((quad, free), planner_for(quad, free))

    cases = parse_cases(args.cases) if args.cases else [(task, {"task": task}) for task in tasks]
    rows = []
    for label, case in cases:
        task = case["task"]
        ref: dict[str, tuple[float, float]] = {}
        quads = {"both": ("knot", "collocation"), "knot": ("knot",), "collocation": ("collocation",),
                 "auto": ("collocation",) if task == "blend" else ("knot",)}[args.reference_quadrature]
        if not args.no_reference:
            for quad in quads:
                plan = reference(case, quad, cache)
                integ, nlp, _ = integrated_cost(judge(quad), request(case, 80), plan)
                ref[quad] = (nlp, integ)
                rows.append(f"| {label} | converged (grid 80), {quad} | {plan.status} | {plan.duration_s:.3f} | "
                            f"{nlp:.1f} | - | {integ:.1f} | | {plan.iterations} | {plan.solve_time_s:.1f} | "
                            f"{passes_text(plan)} |")
        best_integ = min((v[1] for v in ref.values()), default=float("nan"))
        for setting in settings:
            if setting in ROUTES:
                quad, free = "route", None
            else:
                _, quad, _, free = SETTINGS[setting]
            plan = solve(setting, case, cache)
            req, own = layout(setting, case, cache)
            integ, nlp, _ = (integrated_cost(own or judge(quad, free), req, plan) if plan.ok
                             else (float("nan"),) * 3)
            gap = 100 * (nlp / ref[quad][0] - 1) if quad in ref else float("nan")
            rows.append(f"| {label} | {setting} | {plan.status} | {plan.duration_s:.3f} | {nlp:.1f} | {gap:+.1f} % | "
                        f"{integ:.1f} | {100 * (integ / best_integ - 1):+.1f} % | {plan.iterations} | "
                        f"{plan.solve_time_s:.1f} | {passes_text(plan)} |")
            print(rows[-1], flush=True)
    print("\n| case | setting | status | duration s | NLP cost | vs converged NLP (same quadrature) "
          "| integrated cost | vs lowest converged integrated | iterations | solve s | passes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
