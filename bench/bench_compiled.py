"""Compiled against uncompiled planner solves, side by side in one run (issue 15 item 6).

    python bench/bench_compiled.py [--robots panda] [--tasks strong] [--runs 3]
        [--routes uncompiled,split,split:-O0] [--flags=-O1] [--max-instructions 150000] [--jobs 2]

Routes (``--routes``, comma-separated): "uncompiled" (CasADi's virtual machine); "jit"
(``PlannerOptions.compiled``: today's ``collocation.compiled_solver``, one C file per solver,
gcc ``collocation.JIT_FLAGS``); "split" (``purpose_planner.compiled.split_compiled_solver``:
the solver's functions cut into pieces of at most ``--max-instructions`` SX instructions at the
stage boundaries, one C file each, ``--jobs`` gcc side by side, ``--flags``; "split:-O0" with
other flags), put in place of ``compiled_solver`` in this process. The compiled routes cache
their libraries (~/.cache/purpose): the build column is the compile the first time, the load
later. Per robot, task and route: build, cold solves (both passes: fatrop, then SQP) median and
min over ``--runs`` with the fatrop pass's iterations and time per iteration, and the warm
re-solves of ``bench_planner.robot_moves`` (2 cm moves of the target), median and max. The
routes' solves alternate in one loop, so they share the machine's load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_planner import robot_moves  # noqa: E402

from purpose_planner import collocation  # noqa: E402
from purpose_planner import compiled as split  # noqa: E402
from purpose_planner.arm import default_grid, planner_robot  # noqa: E402
from purpose_planner.planner import Planner  # noqa: E402
from purpose_planner.tasks import PlannerOptions, PlanRequest  # noqa: E402
from purpose_robot.robot_files import shipped_robot  # noqa: E402

REPORTS: list[tuple[str, split.BuildReport]] = []
ROUTE = {"now": "jit"}                        # the route the planner being built compiles with


def _load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def use_split_route(flags: tuple[str, ...], max_instructions: int, jobs: int) -> None:
    """Make ``collocation.make_solver``'s compiled passes use the split route in this process
    while ``ROUTE["now"]`` is "split" or "split:FLAGS" (else today's ``compiled_solver``)."""
    jit_solver = collocation.compiled_solver

    def compiled_solver(name: str, plugin: str, nlp: dict[str, Any], solver_opts: dict[str, Any],
                        cache_dir: str | None) -> Any:
        if not ROUTE["now"].startswith("split"):
            return jit_solver(name, plugin, nlp, solver_opts, cache_dir)
        report = split.BuildReport()
        route_flags = tuple(ROUTE["now"].split(":", 1)[1].split()) if ":" in ROUTE["now"] else flags
        solver = split.split_compiled_solver(name, plugin, nlp, solver_opts, cache_dir, route_flags,
                                             max_instructions, jobs, report)
        REPORTS.append((name, report))
        return solver

    collocation.compiled_solver = compiled_solver   # type: ignore[assignment]


def fatrop_pass(plan: Any) -> dict[str, Any]:
    return next((p for p in plan.passes if p["solver"].startswith("fatrop")), {"iterations": 0, "time_s": 0.0})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", default="panda")
    ap.add_argument("--tasks", default="strong")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--grid", type=int, default=None, help="default: each robot's arm.default_grid")
    ap.add_argument("--routes", default="uncompiled,split")
    ap.add_argument("--flags", default=" ".join(split.SPLIT_FLAGS), help="gcc flags of the split route")
    ap.add_argument("--max-instructions", type=int, default=split.MAX_PIECE_INSTRUCTIONS)
    ap.add_argument("--jobs", type=int, default=split.COMPILE_JOBS)
    args = ap.parse_args()
    routes = args.routes.split(",")
    if any(r.startswith("split") for r in routes):
        use_split_route(tuple(args.flags.split()), args.max_instructions, args.jobs)
    print(f"routes {routes}, split flags {args.flags!r}, pieces <= {args.max_instructions} instructions, "
          f"{args.jobs} gcc jobs, {args.runs} runs, load {_load()}", flush=True)
    head = ("| robot | task | route | build s | cold median s (min) | fatrop iters "
            "| fatrop ms/iter | sqp pass s | warm median s (max) | warm iters | warm ms/iter "
            "| status, objective |")
    print(head)
    print("|" + "|".join(["---"] * (head.count("|") - 1)) + "|", flush=True)
    for robot_name in args.robots.split(","):
        robot = planner_robot(shipped_robot(robot_name))
        for task in args.tasks.split(","):
            grid = args.grid if args.grid is not None else default_grid(robot, task)
            planners, builds = {}, {}
            base = moved = None
            for route in routes:
                planner = Planner(robot=robot, options=PlannerOptions(compiled=route != "uncompiled"))
                base, moved = robot_moves(PlanRequest(task=task, grid=grid), planner.robot)
                REPORTS.clear()
                ROUTE["now"] = route
                t0 = time.perf_counter()
                planner.warm_up([base], warm_start_pass=True)
                builds[route] = time.perf_counter() - t0
                for name, rep in REPORTS:
                    print(f"  {robot_name} {task} {name}: {'cached' if rep.cached else 'compiled'}; "
                          f"CasADi functions {rep.build_s:.1f} s, split {rep.split_s:.1f} s, gcc {rep.compile_s:.1f} s,"
                          f" load {rep.load_s:.1f} s; {rep.instructions} instructions, {rep.pieces} pieces "
                          f"({rep.piece_instructions} instructions, {rep.c_bytes / 1e6:.1f} MB of C) "
                          f"{rep.functions}; load {_load()}", flush=True)
                planners[route] = planner
            assert base is not None and moved is not None
            cold: dict[str, list[Any]] = {r: [] for r in routes}
            warm: dict[str, list[Any]] = {r: [] for r in routes}
            for _ in range(args.runs):              # the routes alternate: the same load for each
                for route in routes:
                    cold[route].append(planners[route].plan(base))
            for _ in range(args.runs):
                for m in moved:
                    for route in routes:
                        if cold[route][-1].ok:
                            warm[route].append(planners[route].plan(m, warm_start=cold[route][-1]))
            for route in routes:
                plans = cold[route]
                t = [p.solve_time_s for p in plans]
                fp = fatrop_pass(plans[-1])
                sqp = [p["time_s"] for p in plans[-1].passes if p["solver"] == "sqp"]
                w = warm[route]
                wt = [p.solve_time_s for p in w] or [float("nan")]
                wi = [p.iterations for p in w] or [0]
                w_ok = sum(p.ok and p.warm_started for p in w)
                print(f"| {robot_name} | {task}, grid {grid} | {route} | {builds[route]:.1f} | "
                      f"{statistics.median(t):.3f} ({min(t):.3f}) | {fp['iterations']} | "
                      f"{1000 * fp['time_s'] / max(fp['iterations'], 1):.1f} | {sqp[0] if sqp else 0.0:.3f} | "
                      f"{statistics.median(wt):.3f} ({max(wt):.3f}; {w_ok}/{len(w)} ok) | {statistics.median(wi):g} | "
                      f"{1000 * statistics.median([a / max(b, 1) for a, b in zip(wt, wi, strict=True)]):.1f} | "
                      f"{plans[-1].status}, {plans[-1].passes[-1].get('objective', float('nan')):.6g} |",
                      flush=True)
    print(f"load after: {_load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
