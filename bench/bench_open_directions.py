"""The paper's open directions as planner options, measured side by side (issue 16 items 1, 3, 4).

    .venv/bin/python bench/bench_open_directions.py [--runs 3] [--compiled] [--targets reference]
                                                    [--only direction,magnitude,control,phases]

- direction: ``direction_mode`` "next_point" (the paper's) against "toward_target" on the tasks
  with a motion-direction term (fast, blend; blend also at two other targets);
- magnitude: ``pose_magnitude`` off against on, on the three reference tasks (and blend at the
  two other targets);
- control: is the magnitude weights' effect their distribution over the grid points? Blend with
  the paper's cost but R_pv, R_pf scaled by the magnitude plan's time-averaged factors
  (|pd| / (1 m/s) and |F| / |F_static| at its knots), against the magnitude plan;
- phases: the reference example ``purpose_planner/examples/lift_then_throw.json``.

Each variant is planned cold ``--runs`` times, the variants of one task alternating in one
process (solvers built, and with ``--compiled`` compiled, before the timed runs), so their solve
times are comparable with each other on this shared machine, not across machines or runs. Per
variant: status,
iterations, the median (min) solve time, the objective (its own cost), duration, peak and RMS
torque and the fast task's release speed. The objectives of two variants are different costs
(the options change the cost), so they are not compared with each other; the task's figures are.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from purpose_planner.phases import EXAMPLES  # noqa: E402
from purpose_planner.planner import Planner, PlanRequest  # noqa: E402
from purpose_planner.tasks import TABLE_I, PlannerOptions  # noqa: E402
from purpose_robot.description import REFERENCE_ROBOT  # noqa: E402
from purpose_robot.model import arm_model  # noqa: E402

# other blend targets (6 kg from hanging): is the magnitude weights' effect more than one local optimum?
MAGNITUDE_TARGETS: list[tuple[float, float]] = [(0.4, 0.6), (-0.3, 0.7)]


def mean_factors(plan: Any) -> tuple[float, float]:
    """Time-averaged magnitude factors of a plan at its knots: |pd| / (1 m/s) and |F| / |F_static|,
    F = m a_EE - load (numpy, the model's Jacobian; dJ/dt qd by central differences)."""
    model = arm_model(REFERENCE_ROBOT)
    load = np.array([0.0, -plan.payload_kg * REFERENCE_ROBOT.gravity_mps2])
    h = np.diff(plan.t)
    rv, rf = [], []
    for k in range(len(plan.t) - 1):
        q, qd, qdd, _ = plan.sample(plan.t[k])
        J = np.asarray(model.jac(q))
        e = 1e-6
        a = J @ qdd + (np.asarray(model.jac(q + e * qd)) - np.asarray(model.jac(q - e * qd))) / (2 * e) @ qd
        force = plan.payload_kg * a - load
        rf.append(np.sqrt(force @ force + 1.0) / np.sqrt(load @ load + 1.0))
        rv.append(np.hypot(*(J @ qd)))
    return float(h @ np.array(rv) / h.sum()), float(h @ np.array(rf) / h.sum())


def objective(plan: Any) -> float:
    ok = [p for p in plan.passes if p["success"]]
    return float(ok[-1]["objective"]) if ok else float("nan")


def row(name: str, plans: list[Any]) -> str:
    p = plans[0]
    m = p.metrics
    times = [q.solve_time_s for q in plans]
    peak = "/".join(f"{x:.1f}" for x in m.get("peak_abs_torque_nm", [float("nan")] * 3))
    release = m.get("release", {}).get("speed_mps")
    rel = "-" if release is None else f"{release:.3f}"
    return (f"| {name} | {p.status} | {p.iterations} | {statistics.median(times):.2f} ({min(times):.2f}) | "
            f"{objective(p):.1f} | {m.get('duration_s', float('nan')):.3f} | {peak} | "
            f"{m.get('rms_torque_nm', float('nan')):.2f} | {rel} |")


HEADER = ("| variant | status | iterations | solve median (min) s | objective | duration s | "
          "peak torque j1/j2/j3 Nm | RMS torque Nm | release m/s |\n|---|---|---|---|---|---|---|---|---|")


def side_by_side(planner: Planner, variants: dict[str, PlanRequest], runs: int) -> dict[str, list[Any]]:
    for req in variants.values():
        planner.warm_up([req])           # build (uncompiled) outside the timed runs
    out: dict[str, list[Any]] = {k: [] for k in variants}
    for _ in range(runs):
        for name, req in variants.items():
            out[name].append(planner.plan(req))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--only", default="direction,magnitude,control,phases")
    ap.add_argument("--compiled", action="store_true",
                    help="compiled solvers (each new structure compiles for minutes first, outside the timing)")
    ap.add_argument("--targets", default="all", choices=("all", "reference"),
                    help="reference: only the reference tasks' own targets")
    args = ap.parse_args()
    parts = set(args.only.split(","))
    if args.targets == "reference":
        MAGNITUDE_TARGETS[:] = []
    planner = Planner(options=PlannerOptions(compiled=args.compiled))
    print(f"# bench_open_directions, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{platform.node()}, load {os.getloadavg()[0]:.1f}, runs {args.runs}, "
          f"{'compiled' if args.compiled else 'uncompiled'}")
    if "direction" in parts:
        print("\n## direction_mode (items 3)\n" + HEADER)
        for task, target in [("fast", None), ("blend", None)] + [("blend", t) for t in MAGNITUDE_TARGETS]:
            at = "" if target is None else f" to ({target[0]}, {target[1]})"
            res = side_by_side(planner, {
                f"{task}{at} next_point": PlanRequest(task=task, target_m=target),
                f"{task}{at} toward_target": PlanRequest(task=task, target_m=target,
                                                         direction_mode="toward_target")}, args.runs)
            for name, plans in res.items():
                print(row(name, plans), flush=True)
    if "magnitude" in parts:
        print("\n## pose_magnitude (item 4)\n" + HEADER)
        cases: list[tuple[str, tuple[float, float] | None]] = [(task, None) for task in ("strong", "fast", "blend")]
        cases += [("blend", t) for t in MAGNITUDE_TARGETS]
        for task, target in cases:
            at = "" if target is None else f" to ({target[0]}, {target[1]})"
            res = side_by_side(planner, {
                f"{task}{at} off": PlanRequest(task=task, target_m=target),
                f"{task}{at} magnitude": PlanRequest(task=task, target_m=target, pose_magnitude=True)}, args.runs)
            for name, plans in res.items():
                print(row(name, plans), flush=True)
    if "control" in parts:
        print("\n## control: constant weights scaled by the magnitude plan's mean factors\n" + HEADER)
        for target in (None, *MAGNITUDE_TARGETS):
            at = "" if target is None else f" to ({target[0]}, {target[1]})"
            mag = planner.plan(PlanRequest(task="blend", target_m=target, pose_magnitude=True))
            rv, rf = mean_factors(mag)
            w = TABLE_I["blend"]
            scaled = replace(w, R_pv=w.R_pv * rv, R_pf=w.R_pf * rf)
            ctl = planner.plan(PlanRequest(task="blend", target_m=target, weights=scaled))
            print(row(f"blend{at} magnitude (mean factors v {rv:.3f}, f {rf:.3f})", [mag]))
            print(row(f"blend{at} constant scale", [ctl]), flush=True)
    if "phases" in parts:
        print("\n## phases (item 1): examples/lift_then_throw.json\n" + HEADER)
        doc = json.loads((EXAMPLES / "lift_then_throw.json").read_text())
        req = PlanRequest.from_dict(doc).validated()
        res = side_by_side(planner, {"lift then throw": req}, args.runs)
        print(row("lift then throw", res["lift then throw"]))
        for ph in res["lift then throw"][0].metrics["phases"]:
            print("  ", {k: (round(v, 4) if isinstance(v, float) else v) for k, v in ph.items()})
    print(f"\n(load at the end {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
