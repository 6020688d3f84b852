"""How strong and blend move with the grid: is "blend shorter than strong" a property of the optimum?

    python bench/bench_grid_convergence.py [--grids 20,40,80] [--continuation] [--tasks strong,blend]
                                           [--guesses "line 3 s,mirrored 3 s"] [--no-retries]

For each grid and task (6 kg, hanging start, upright target) it solves from four initial guesses,
the paper's line with initial durations 2, 3 and 4 s and the mirrored one (joint 1 to -pi), and
prints status, duration, cost (the objective of the last converged pass), RMS and peak joint-1
torque, interval error and solve time. ``--continuation`` then carries each grid's best plan
onto the next grid (sampled from its interpolant at the new knots and collocation points) and
re-solves it warm-started (IPOPT warm start at the cold tolerance), which finds lower-cost optima
the guesses miss. The last table compares the best strong and the best blend per grid. Grid 80
takes minutes per solve (IPOPT finishes where fatrop fails): ``--grids 20,40,80`` about 15-25 min.

Reliability (issue 16 item 6): the last table counts, per grid, the solves that ended ok and
which pass solved them: the cold fatrop pass, the restart from the grid-20 plan
(``fatrop_refine``), one of the retries (``planner.FATROP_RETRIES``) or the IPOPT fallback.
``--no-retries`` runs without the retries, the restart and the fine grids' early stop
(``planner.FINE_MAX_ITER_*``): fatrop (400 iterations), then IPOPT, as before. ``--tasks`` may
include fast, solved from its own guess (the underhand swing) only. Each row lists every pass
with its iterations and seconds.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from purpose_planner import planner as planner_module  # noqa: E402
from purpose_planner.plan import Plan  # noqa: E402
from purpose_planner.planner import Planner  # noqa: E402
from purpose_planner.tasks import InitialGuess, PlannerOptions, PlanRequest  # noqa: E402

GUESSES: dict[str, tuple[float, InitialGuess | None]] = {
    "line 2 s": (2.0, None), "line 3 s": (3.0, None), "line 4 s": (4.0, None),
    "mirrored 3 s": (3.0, InitialGuess(final_q_rad=(-math.pi, 0.0, 0.0))),
}
# the fast task has its own guess (the underhand swing; a final pose would override its release pose)
FAST_GUESS = "default"
U_SAMPLES_PER_INTERVAL = 16  # the torque of a new interval: the mean of the old plan's over it


def resampled(plan: Plan, grid: int) -> Plan:
    """``plan`` on another grid, as a warm start: states from its interpolant at the new knots
    and collocation points, torque averaged over each new interval."""
    T, t0, tau = plan.duration_s, plan.t[0], plan.colloc_tau
    knots = plan.sample_many(t0 + T * np.arange(grid + 1) / grid)
    colloc = plan.sample_many((t0 + T * (np.arange(grid)[:, None] + tau[None, :]) / grid).ravel())
    sub = (np.arange(U_SAMPLES_PER_INTERVAL)[None, :] + 0.5) / U_SAMPLES_PER_INTERVAL
    u = plan.sample_many((t0 + T * (np.arange(grid)[:, None] + sub) / grid).ravel())["u"]
    u = u.reshape(grid, U_SAMPLES_PER_INTERVAL, 3).mean(axis=1)
    return Plan(status="ok", message="resampled", task=plan.task, payload_kg=plan.payload_kg,
                t=t0 + T * np.arange(grid + 1) / grid, q=knots["q"], qd=knots["qd"], u=np.vstack([u, u[-1:]]),
                colloc_tau=tau, colloc_q=colloc["q"].reshape(grid, len(tau), 3),
                colloc_qd=colloc["qd"].reshape(grid, len(tau), 3))


def cost(plan: Any) -> float:
    done = [p for p in plan.passes if p.get("success")]
    return float(done[-1]["objective"]) if done else math.inf


def solved_by(plan: Any) -> str:
    """The interior-point pass whose solution the plan is ("" if none converged)."""
    done = [p["solver"] for p in plan.passes if p.get("success") and p["solver"] != "sqp"]
    return done[-1] if done else ""


def passes_text(plan: Any) -> str:
    """Each pass: its solver (x: failed), iterations and time."""
    return ", ".join(f"{p['solver']}{'' if p['success'] else ' x'} {p['iterations']} it {p['time_s']:.1f} s"
                     for p in plan.passes)


def row(grid: int, task: str, source: str, plan: Any) -> str:
    return (f"| {grid} | {task} | {source} | {plan.status} | {plan.duration_s:.2f} | {cost(plan):.0f} | "
            f"{plan.metrics['rms_torque_nm']:.2f} | {plan.metrics['peak_abs_torque_nm'][0]:.1f} | "
            f"{plan.interval_error_q_rad:.1e} | {plan.solve_time_s:.1f} | "
            f"{passes_text(plan)} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", default="20,40,80")
    ap.add_argument("--continuation", action="store_true", help="carry each grid's best plan to the next")
    ap.add_argument("--tasks", default="strong,blend")
    ap.add_argument("--guesses", default=",".join(GUESSES), help="comma-separated names of GUESSES")
    ap.add_argument("--no-retries", action="store_true", help="no fatrop retries: fatrop, then IPOPT")
    args = ap.parse_args()
    grids = [int(g) for g in args.grids.split(",")]
    tasks = args.tasks.split(",")
    guesses = {name: GUESSES[name] for name in args.guesses.split(",")}
    if args.no_retries:
        planner_module.FATROP_RETRIES = ()
        planner_module.COARSE_GRID = 10**6     # no grid is finer: no restart
    durations = {d for d, _ in guesses.values()} | ({3.0} if "fast" in tasks else set())
    planners = {d: Planner(options=PlannerOptions(initial_duration_s=d)) for d in durations}
    # continuation: IPOPT from the resampled plan (fatrop's warm start usually fails across grids)
    refiner = Planner(options=PlannerOptions(passes=("ipopt", "sqp"), warm_tol=PlannerOptions().tol))
    print("| grid | task | from | status | duration s | cost | RMS Nm | peak u1 Nm | interval error rad "
          "| solve s | passes (x: failed) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    best: dict[tuple[int, str], Any] = {}
    solved: dict[int, list[Any]] = {grid: [] for grid in grids}
    for i, grid in enumerate(grids):
        for task in tasks:
            candidates = []
            for name, (duration_s, guess) in (guesses.items() if task != "fast" else [(FAST_GUESS, (3.0, None))]):
                plan = planners[duration_s].plan(PlanRequest(task=task, grid=grid, initial_guess=guess))
                print(row(grid, task, name, plan), flush=True)
                candidates.append(plan)
                solved[grid].append(plan)
            if args.continuation and i > 0 and task != "fast":
                start = resampled(best[grids[i - 1], task], grid)
                plan = refiner.plan(PlanRequest(task=task, grid=grid), warm_start=start)
                print(row(grid, task, f"grid {grids[i - 1]}'s best", plan), flush=True)
                candidates.append(plan)
            ok = [p for p in candidates if p.ok]
            best[grid, task] = min(ok, key=cost) if ok else candidates[0]
    print("\n| grid | cold solves | ok | solved by fatrop | by the grid-20 restart | by a fatrop retry | by IPOPT "
          "| solve s median (max) |")
    print("|---|---|---|---|---|---|---|---|")
    for grid, plans in solved.items():
        by = [solved_by(p) for p in plans]
        times = sorted(p.solve_time_s for p in plans)
        print(f"| {grid} | {len(plans)} | {sum(p.ok for p in plans)} | {by.count('fatrop')} | "
              f"{sum(b.startswith('fatrop_refine') for b in by)} | "
              f"{sum(b in planner_module.FATROP_RETRIES for b in by)} | {by.count('ipopt')} | "
              f"{float(np.median(times)):.1f} ({times[-1]:.1f}) |")
    if tasks != ["strong", "blend"]:
        return 0
    print("\n| grid | strong duration s / cost / RMS Nm | blend duration s / cost / RMS Nm "
          "| blend shorter | blend more RMS torque |")
    print("|---|---|---|---|---|")
    for grid in grids:
        s, b = best[grid, "strong"], best[grid, "blend"]
        yes = {True: "yes", False: "no"}
        rms_s, rms_b = s.metrics["rms_torque_nm"], b.metrics["rms_torque_nm"]
        print(f"| {grid} | {s.duration_s:.2f} / {cost(s):.0f} / {rms_s:.2f} "
              f"| {b.duration_s:.2f} / {cost(b):.0f} / {rms_b:.2f} "
              f"| {yes[b.duration_s < s.duration_s]} | {yes[rms_b > rms_s]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
