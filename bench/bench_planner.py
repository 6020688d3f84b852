"""Planner benchmark: solve time, iterations and the paper's figures for each reference task.

    python bench/bench_planner.py [--runs 5] [--tasks strong,fast,blend] [--grid 20] [--degree 5] [--compiled]
    python bench/bench_planner.py --robots reference_arm,planar4_arm,panda [--tasks strong] [--runs 3] [--compiled]

Prints one table row per task: compile time (once per problem structure, cached by the
planner), median / min cold solve time over ``--runs`` (both passes: fatrop, then SQP), the
same median with IPOPT + MUMPS as the first pass (with ``--compiled``: with the solver
uncompiled), measured in the same run, and the ratio; iterations, the warm re-solves after
moving the target by 2 cm in four directions (fast: start pose moved by 0.02 rad), and the
plan's accuracy and metrics. Timings on a shared 2-core machine are noisy: compare ratios
measured in the same run, not absolutes across runs. ``--compiled`` compiles each structure's
fatrop passes once (minutes, cached in ~/.cache/purpose): run it once before timing.

``--robots`` (shipped robot names; issue 15 item 6): the cost as the arm grows, one row per robot
and task in one run: its joints, the build (transcription and solvers, or the compile / cache
load), cold solve median and min over ``--runs`` with its iterations and time per iteration,
and the warm re-solves after moving the target by 2 cm along each task-space axis and one
diagonal (fast: joints 1 and 2 of the start moved by 0.02 rad), median and max, iterations and
time per iteration. Each robot's default request for the task (``PlanRequest.for_robot``; a
full-reach target is moved 2 cm inward first, as above) on ``--grid`` intervals.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from purpose_planner.planner import Planner  # noqa: E402
from purpose_planner.tasks import PlannerOptions, PlanRequest  # noqa: E402


def resolve_moves(req: PlanRequest) -> tuple[PlanRequest, list[PlanRequest]]:
    """A problem near ``req`` and four moves of it by 2 cm (fast: start pose moved 0.02 rad), in
    different directions: receding-horizon re-planning sees all of them.

    The upright target is at full reach, where a move outward leaves the workspace, so the
    strong/blend base is (0, 0.84), moved to (+-0.02, 0.84), (0, 0.82) and (0.014, 0.826).
    """
    if req.task == "fast":
        q = req.start_q_rad
        moves = [(0.02, 0.0), (-0.02, 0.0), (0.0, 0.02), (0.014, 0.014)]
        return req, [PlanRequest(task="fast", grid=req.grid, degree=req.degree, start_q_rad=(q[0] + a, q[1] + b, q[2]))
                     for a, b in moves]
    moves = [(0.02, 0.0), (-0.02, 0.0), (0.0, -0.02), (0.014, -0.014)]
    return (PlanRequest(task=req.task, grid=req.grid, degree=req.degree, target_m=(0.0, 0.84)),
            [PlanRequest(task=req.task, grid=req.grid, degree=req.degree, target_m=(dx, 0.84 + dy))
             for dx, dy in moves])


def robot_moves(req: PlanRequest, robot: Any) -> tuple[PlanRequest, list[PlanRequest]]:
    """``resolve_moves`` for any robot: the base request (a full-reach target moved 2 cm toward
    joint 1) and its 2 cm moves along each task-space axis and one diagonal (fast: 0.02 rad of
    joints 1 and 2 of the start)."""
    import dataclasses

    import numpy as np

    from purpose_planner.arm import reach_centre

    base = req.validated(robot)
    if base.task == "fast":
        q = np.array(base.start_q_rad)
        moves = []
        for dq in ((0.02, 0.0), (-0.02, 0.0), (0.0, 0.02), (0.014, 0.014)):
            moved = q.copy()
            moved[:2] += dq
            moves.append(dataclasses.replace(base, start_q_rad=tuple(np.clip(moved, robot.q_min, robot.q_max))))
        return base, moves
    target = np.array(base.target)
    centre = reach_centre(robot)
    if np.linalg.norm(target - centre) > robot.reach_m - 0.02:
        target = centre + (target - centre) * (1 - 0.02 / np.linalg.norm(target - centre))
    base = dataclasses.replace(base, target_m=tuple(target.tolist()))
    dims = len(target)
    steps = [0.02 * np.eye(dims)[i] for i in range(dims)] + [-0.02 * np.eye(dims)[0], 0.014 * np.ones(dims)]
    moves = []
    for st in steps:
        if np.linalg.norm(target + st - centre) > robot.reach_m - 0.005:
            st = -st                                   # stay inside the reach
        moves.append(dataclasses.replace(base, target_m=tuple((target + st).tolist())))
    return base, moves


def by_robot(args: argparse.Namespace) -> int:
    """The ``--robots`` table (see the module docstring)."""
    from purpose_planner.arm import default_grid, planner_robot
    from purpose_robot.robot_files import shipped_robot

    print(f"grid {args.grid or 'per robot (arm.default_grid)'}, "
          f"degree {args.degree or 'per robot and task (arm.default_degree, else 5)'}, {args.runs} runs"
          + (", fatrop passes compiled to C" if args.compiled else ", uncompiled") + f", load {_load()}")
    head = ("| robot | joints | task | status | build s | cold median s (min) | cold iters | cold ms/iter "
            "| warm median s (max) | warm median iters | warm ms/iter | interval err rad, rad/s |")
    print(head)
    print("|" + "|".join(["---"] * (head.count("|") - 1)) + "|", flush=True)
    for name in args.robots.split(","):
        planner = Planner(robot=planner_robot(shipped_robot(name)),
                          options=PlannerOptions(degree=args.degree or 5, compiled=args.compiled))
        for task in args.tasks.split(","):
            grid = args.grid if args.grid is not None else default_grid(planner.robot, task)
            base, moved = robot_moves(PlanRequest(task=task, grid=grid, degree=args.degree), planner.robot)
            t0 = time.perf_counter()
            planner.warm_up([base], warm_start_pass=True)
            build = time.perf_counter() - t0
            cold = [planner.plan(base) for _ in range(args.runs)]
            times = [p.solve_time_s for p in cold]
            plan = cold[-1]
            warm = [planner.plan(m, warm_start=plan) for _ in range(args.runs) for m in moved] if plan.ok else []
            w_t = [w.solve_time_s for w in warm] or [float("nan")]
            w_it = [w.iterations for w in warm] or [0]
            ok = sum(w.ok and w.warm_started for w in warm)
            print(f"| {name} | {planner.robot.n_joints} | {task}, grid {grid} | {plan.status} | {build:.1f} | "
                  f"{statistics.median(times):.2f} ({min(times):.2f}) | {plan.iterations} | "
                  f"{1000 * statistics.median(times) / max(plan.iterations, 1):.1f} | "
                  f"{statistics.median(w_t):.3f} ({max(w_t):.3f}; {ok}/{len(warm)} warm ok) | "
                  f"{statistics.median(w_it):g} | "
                  f"{1000 * statistics.median([t / max(i, 1) for t, i in zip(w_t, w_it, strict=True)]):.1f} | "
                  f"{plan.interval_error_q_rad:.1e}, {plan.interval_error_qd_rad_s:.1e} |", flush=True)
    print(f"load after: {_load()}")
    return 0


def _load() -> str:
    import os

    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--tasks", default="strong,fast,blend")
    ap.add_argument("--robots", default=None, metavar="NAMES",
                    help="shipped robots (reference_arm,planar4_arm,panda): the by-joint-count table")
    ap.add_argument("--grid", type=int, default=None,
                    help="collocation intervals (default 20; --robots: each robot's arm.default_grid)")
    ap.add_argument("--degree", type=int, default=None,
                    help="collocation degree (default 5; --robots: each robot's arm.default_degree, else 5)")
    ap.add_argument("--compiled", action="store_true",
                    help="fatrop passes compiled to C (PlannerOptions.compiled); the compile column is then "
                         "the one-off compile, or the load from the cache on later runs")
    args = ap.parse_args()
    if args.robots is not None:
        return by_robot(args)
    args.grid = 20 if args.grid is None else args.grid
    planner = Planner(options=PlannerOptions(degree=args.degree or 5, compiled=args.compiled))
    # the same NLP with IPOPT + MUMPS as the interior-point pass, timed in the same run
    # the comparison, timed in the same run: the same NLP with IPOPT + MUMPS as the interior-point
    # pass, or (--compiled) the same solver uncompiled
    ref_name = "uncompiled" if args.compiled else "IPOPT"
    ipopt_planner = Planner(options=PlannerOptions(degree=args.degree or 5) if args.compiled
                            else PlannerOptions(degree=args.degree or 5, passes=("ipopt", "sqp")))
    rows = []
    for task in args.tasks.split(","):
        req = PlanRequest(task=task, grid=args.grid)
        t0 = time.perf_counter()
        planner.warm_up([req])
        build = time.perf_counter() - t0
        times, plan = [], None
        for _ in range(args.runs):
            plan = planner.plan(req)
            times.append(plan.solve_time_s)
        assert plan is not None
        ipopt_planner.warm_up([req])
        ipopt_times = [ipopt_planner.plan(req).solve_time_s for _ in range(args.runs)]
        # warm re-solves: first a cold solve of the moved problems' structure, timed separately
        near, moved = resolve_moves(req)
        planner.warm_up([near], warm_start_pass=True)
        base = planner.plan(near)
        warm_times, warm_iters, warm_ok = [], [], 0
        for _ in range(args.runs):
            for target in moved:
                warm = planner.plan(target, warm_start=base)
                warm_times.append(warm.solve_time_s)
                warm_iters.append(warm.iterations)
                warm_ok += warm.ok
        m = plan.metrics
        rows.append({
            "task": task,
            "status": plan.status,
            "compile_s": build,
            "median_s": statistics.median(times),
            "min_s": min(times),
            "ipopt_median_s": statistics.median(ipopt_times),
            "iters": plan.iterations,
            "ip_s": plan.passes[0]["time_s"],
            "sqp_s": plan.passes[1]["time_s"] if len(plan.passes) > 1 else 0.0,
            "warm_median_s": statistics.median(warm_times),
            "warm_max_s": max(warm_times),
            "warm_iters": statistics.median(warm_iters),
            "warm_status": f"{warm_ok}/{len(warm_times)} ok",
            "err_q": plan.interval_error_q_rad,
            "err_qd": plan.interval_error_qd_rad_s,
            "T": m["duration_s"],
            "peak_u1": m["peak_abs_torque_nm"][0],
            "rms": m["rms_torque_nm"],
            "speed": m["release"]["speed_mps"] if "release" in m else m["ee_final_speed_mps"],
        })
    print(f"grid {args.grid}, degree {args.degree or 5}, {args.runs} runs per task"
          + (", fatrop passes compiled to C" if args.compiled else ""))
    head = (f"| task | status | compile s | cold median s | cold min s | {ref_name} cold median s (ratio) | iters "
            "| interior-point pass s | sqp s | warm median s (max) "
            "| warm median iters | interval err rad, rad/s | duration s | peak u1 Nm | RMS Nm "
            "| final (fast: release) EE speed m/s |")
    print(head)
    print("|" + "|".join(["---"] * (head.count("|") - 1)) + "|")
    for r in rows:
        print(f"| {r['task']} | {r['status']} | {r['compile_s']:.1f} | {r['median_s']:.2f} | {r['min_s']:.2f} | "
              f"{r['ipopt_median_s']:.2f} ({r['ipopt_median_s'] / r['median_s']:.1f}x) | "
              f"{r['iters']} | {r['ip_s']:.2f} | {r['sqp_s']:.3f} | {r['warm_median_s']:.3f} "
              f"({r['warm_max_s']:.3f}; {r['warm_status']}) | {r['warm_iters']:g} | "
              f"{r['err_q']:.1e}, {r['err_qd']:.1e} | {r['T']:.2f} | "
              f"{r['peak_u1']:.1f} | {r['rms']:.1f} | {r['speed']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
