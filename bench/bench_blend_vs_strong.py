"""Is blend (eq. 8) shorter than strong (eq. 6), as the paper reports? Over neighbouring problems.

    python bench/bench_blend_vs_strong.py [--grids 20,25,30] [--payloads 5,6,7] [--initial 2,3,4]
                                          [--guess-q1 -3.1416]

For every grid, payload and initial-guess duration, plans strong and blend with the Table I
weights from the paper's initial guess (joint 1 to +pi; ``--guess-q1 -3.1416``: the mirrored
swing, another family of local optima) and prints one row: durations, RMS torques and whether
blend is shorter. Both costs have several local optima; this shows how the paper's claim
(blend 2.3 s vs strong 4 s, RMS 17.2 vs 11.7 Nm) fares beyond the one reference problem, and
how long the solves take there.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from purpose_planner.planner import Planner  # noqa: E402
from purpose_planner.tasks import InitialGuess, PlannerOptions, PlanRequest  # noqa: E402


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", default="20,25,30")
    ap.add_argument("--payloads", default="5,6,7", help="kg")
    ap.add_argument("--initial", default="2,3,4", help="initial-guess durations, s")
    ap.add_argument("--guess-q1", type=float, default=None,
                    help="end of joint 1 in the initial guess, rad (default: the paper's +pi; -3.1416 swings "
                         "the other way)")
    args = ap.parse_args()
    print("| grid | payload kg | initial s | strong s | strong RMS Nm | blend s | blend RMS Nm "
          "| blend shorter | blend more torque | strong / blend solve s | strong / blend iterations |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    shorter = more = total = 0
    times: dict[str, list[float]] = {"strong": [], "blend": []}
    planners: dict[float, Planner] = {}
    for grid in [int(g) for g in floats(args.grids)]:
        for payload in floats(args.payloads):
            for t0 in floats(args.initial):
                planner = planners.setdefault(t0, Planner(options=PlannerOptions(initial_duration_s=t0)))
                guess = None if args.guess_q1 is None else InitialGuess(final_q_rad=(args.guess_q1, 0.0, 0.0))
                plans = {task: planner.plan(PlanRequest(task=task, grid=grid, payload_kg=payload, initial_guess=guess))
                         for task in ("strong", "blend")}
                s, b = plans["strong"], plans["blend"]
                if not (s.ok and b.ok):
                    print(f"| {grid} | {payload:g} | {t0:g} | {s.status} | | {b.status} | | | |")
                    continue
                rs, rb = s.metrics["rms_torque_nm"], b.metrics["rms_torque_nm"]
                total += 1
                shorter += b.duration_s < s.duration_s
                more += rb > rs
                print(f"| {grid} | {payload:g} | {t0:g} | {s.duration_s:.3f} | {rs:.2f} | {b.duration_s:.3f} | "
                      f"{rb:.2f} | {'yes' if b.duration_s < s.duration_s else 'no'} | {'yes' if rb > rs else 'no'} | "
                      f"{s.solve_time_s:.2f} / {b.solve_time_s:.2f} | {s.iterations} / {b.iterations} |", flush=True)
                times["strong"].append(s.solve_time_s)
                times["blend"].append(b.solve_time_s)
    print(f"\nblend shorter than strong in {shorter} of {total} ok pairs; more RMS torque in {more} of {total}")
    if total:
        print(f"median solve time: strong {statistics.median(times['strong']):.2f} s, "
              f"blend {statistics.median(times['blend']):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
