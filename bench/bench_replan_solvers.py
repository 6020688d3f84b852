"""Re-plan solvers side by side (issue 14, item 2): a full warm re-solve vs one real-time
iteration (one SQP step, its QP condensed per stage and solved by HPIPM), on the same re-plan
samples, without ROS.

The strong lift is planned once; then, every ``--every`` s along it, the rest is re-planned the
way the planner node's loop does it (``purpose_planner/replan_loop.py``): the splice is the first
knot of the plan in force at least ``--lead`` after the sample, the new problem is the plan in
force's remaining intervals on the same grid (a shrinking horizon); while a published segment
is pending (its splice ahead), a sample iterates on it (the same knot, its solution and
multipliers as the guess) if the splice is still ``--lead`` ahead, else it waits; at its splice
the segment is in force. The measured state is the reference in force plus ``--error`` rad per
joint, and the target moves by ``--shift`` m at ``--move-at`` s. Both methods see the same
sample times; their plans diverge (each continues from its own).

Prints, per method: samples, usable (the constraints hold: full converged, rti violation <=
1e-3; the 1 ms plan within its limits), solve time p50 / p99 / max, the largest constraint
violation, segments spliced, and where the last segment in force ends against the target.

    .venv/bin/python bench/bench_replan_solvers.py [--every 0.05] [--lead 0.05] [--methods rti full] \
        [--splices time knot]

``--splices``: the real-time iteration's splice (``ReplanOptions.splice``): "time", exactly the lead
after the sample, its first interval shortened; "knot", the first knot a lead ahead (a row each).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from typing import Any

import numpy as np

from purpose_planner import replan as rp
from purpose_planner.manipulability import fk_np
from purpose_planner.plan import Plan
from purpose_planner.planner import Planner, PlanRequest
from purpose_planner.replan_loop import FAR_STEPS_BEFORE_FULL


def prebuild(planner: Planner, req: PlanRequest, target: tuple[float, float], method: str, splice: str) -> float:
    """Build every grid's pass of both structures outside the timed samples; s."""
    t0 = time.perf_counter()
    for r in (req, replace(req, target_m=target)):
        rp.warm_up(planner, r, method, splice)
    return time.perf_counter() - t0


def run(planner: Planner, req: PlanRequest, plan: Plan, method: str, args: argparse.Namespace,
        target: tuple[float, float]) -> dict[str, object]:
    steps, band = args.variant
    opts = rp.ReplanOptions(method=method, lead_s=args.lead, rti_steps=steps, rti_u0_band_nm=band, splice=args.splice)
    lam_x, lam_g, _ = (rp.initial_multipliers(planner, req, plan, splice=args.splice) if method == "rti"
                       else (None, None, 0.0))
    in_force = rp.InForce(plan, 0.0, lam_x, lam_g)
    pending: rp.InForce | None = None     # published, its splice ahead
    moved = False
    used = True                           # the iterate is a usable solution
    iterate = in_force                    # the newest solution (published or not)
    solve, viol, qp_it, usable, n, spliced, in_time, fallbacks = [], [], [], 0, 0, 0, 0, 0
    jump_u = [0.0]
    splice_after = []
    full_next = False
    far = 0   # steps in a row far from feasible (splice "time": FAR_STEPS_BEFORE_FULL before a full solve)
    t = args.every
    while t < in_force.start_s + in_force.plan.duration_s:
        if pending is not None and pending.start_s <= t:
            in_force, pending = pending, None
            spliced += 1
        goal = target if t >= args.move_at else None
        if method == "rti" and goal is not None and not moved:
            full_next = moved = True      # as the loop: a moved target is re-solved fully once
        if pending is not None and t + args.lead > pending.start_s:
            t += args.every   # the pending segment takes over before a new one could
            continue
        rel = t - in_force.start_s
        q, qd, _, _ = in_force.plan.sample(in_force.plan.t[0] + rel)
        if not used and iterate.start_s < t + args.lead:
            iterate = in_force   # (as the loop: a step not used is iterated on its own knot only)
        res = rp.replan(planner, req, in_force, t, q + args.error, qd, opts, target_m=goal,
                        iterate=None if iterate is in_force else iterate, full=full_next)
        if res.status == "horizon_ended":
            break
        if res.status.startswith(("invalid", "unsupported")):
            raise SystemExit(f"sample at {t:.2f} s: {res.status}")
        n += 1
        solve.append(res.solve_s)
        viol.append(res.violation)
        if res.detail:
            qp_it.append(res.detail.get("qp_iterations", 0))
        if args.verbose:
            print(f"  {method}{'(full)' if res.method == 'full' else ''} t {t:.2f} knot {res.knot} N {res.intervals} "
                  f"{res.status[:50]} viol {res.violation:.2g} "
                  f"solve {res.solve_s:.3f} {'it' if iterate is not in_force else 'in force'}")
        new = res.plan if res.ok else res.candidate
        if new is not None and res.lam is not None:
            iterate = rp.InForce(new, res.splice_s, *res.lam)
            used = res.ok
        if method == "rti":
            if res.method == "full" and res.ok:
                full_next = False
                fallbacks += 1
            elif not res.ok and res.violation > rp.RTI_FALLBACK_VIOLATION:
                far += 1
                if args.splice != "time" or far >= FAR_STEPS_BEFORE_FULL:
                    full_next, far = True, 0
            if res.ok:
                far = 0
        if res.ok:
            usable += 1
            jump_u.append(res.jump_u_nm)
            splice_after.append(res.splice_s - t)
            pending = iterate
            # ready before its splice, were the solve as long in real time as here
            in_time += res.total_s <= res.splice_s - t
        t += args.every
    if pending is not None:
        in_force = pending
        spliced += 1
    robot: Any = planner.robot
    end = fk_np(in_force.plan.q[-1], robot.lengths_m)[0]
    a = np.array(solve) if solve else np.zeros(1)
    sa = np.array(splice_after) if splice_after else np.full(1, np.nan)
    return {"method": method, "samples": n, "usable": usable, "spliced": spliced, "in_time": in_time,
            "fallbacks": fallbacks, "jump_u": max(jump_u), "splice_after": (float(np.percentile(sa, 50)),
                                                                            float(np.percentile(sa, 99))),
            "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "viol": float(np.nanmax(viol)) if viol else float("nan"),
            "qp_it": (int(np.median(qp_it)), int(max(qp_it))) if qp_it else None,
            "end_err_mm": 1e3 * float(np.linalg.norm(end - np.asarray(target))),
            "end_speed": float(np.abs(in_force.plan.qd[-1]).max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--every", type=float, default=0.05, help="re-plan sample spacing (the loop's period), s")
    ap.add_argument("--lead", type=float, default=0.05, help="least time from a sample to its splice, s")
    ap.add_argument("--shift", type=float, default=0.02, help="target moved by this along +x and -y, m")
    ap.add_argument("--move-at", type=float, default=1.0, help="the target moves at this time, s")
    ap.add_argument("--error", type=float, default=0.003, help="tracking error added per joint, rad")
    ap.add_argument("--min-eig", type=float, nargs="+", default=[rp.HESSIAN_MIN_EIG],
                    help="rti: the condensed Hessian blocks' smallest eigenvalue (a row per value)")
    ap.add_argument("--variants", nargs="+", default=["1:0", "1:0.2", "3:0.2"],
                    help="rti: STEPS:BAND rows, at most STEPS SQP steps per sample and the first knot torque "
                         "within BAND Nm of the feedforward in force (ReplanOptions rti_steps, rti_u0_band_nm)")
    ap.add_argument("--verbose", action="store_true", help="a line per sample")
    ap.add_argument("--methods", nargs="+", default=["rti", "full"], choices=rp.METHODS)
    ap.add_argument("--splices", nargs="+", default=list(rp.SPLICES), choices=rp.SPLICES,
                    help="rti: where a segment starts (ReplanOptions.splice), a row each")
    args = ap.parse_args()
    planner = Planner()
    req = PlanRequest(task="strong")
    plan = planner.plan(req)
    if not plan.ok:
        print(f"plan failed: {plan.status}")
        return 1
    target = (req.target[0] + args.shift, req.target[1] - args.shift)  # (inside the reach)
    rows = []
    for method, splice in [(m, sp) for m in args.methods for sp in (args.splices if m == "rti" else ["knot"])]:
        args.splice = splice
        build = prebuild(planner, req, target, method, splice)
        print(f"{method}: built every grid's pass in {build:.1f} s")
        variants = [(int(v.split(":")[0]), float(v.split(":")[1])) for v in args.variants]
        for me in args.min_eig if method == "rti" else [None]:
            for tr in rp.rti_planner(planner, splice)._cache.values():
                rti = tr.solvers.get(rp.RTI_QP)
                if rti is not None and me is not None:
                    rti.min_eig = me
            for variant in variants if method == "rti" else variants[:1]:
                args.variant = variant
                row = run(planner, req, plan, method, args, target)
                if me is not None:
                    row["method"] = (f"rti (splice {splice}, min eig {me:g}, {variant[0]} step"
                                     f"{'s' if variant[0] > 1 else ''}, u0 band {variant[1]:g} Nm)")
                rows.append(row)
    load = os.getloadavg()
    print(f"\n{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
          f"strong lift {plan.duration_s:.2f} s ({len(plan.t) - 1} intervals), a sample every {args.every} s, "
          f"lead >= {args.lead} s, target moved to {target} m at {args.move_at} s, error {args.error} rad\n")
    print("| method | samples | usable | in time | full fallbacks | spliced | solve p50 (s) | p99 (s) | max (s) "
          "| worst violation | QP iterations p50 / max | splice feedforward jump max (Nm) "
          "| sample -> splice p50 / p99 (s) | end: to target, speed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        qp = "-" if r["qp_it"] is None else f"{r['qp_it'][0]} / {r['qp_it'][1]}"  # type: ignore[index]
        print(f"| {r['method']} | {r['samples']} | {r['usable']} | {r['in_time']} | {r['fallbacks']} | {r['spliced']} "
              f"| {r['p50']:.3f} | {r['p99']:.3f} "
              f"| {r['max']:.3f} | {r['viol']:.2g} | {qp} | {r['jump_u']:.3f} "
              f"| {r['splice_after'][0]:.3f} / {r['splice_after'][1]:.3f} "  # type: ignore[index]
              f"| {r['end_err_mm']:.2f} mm, {r['end_speed']:.1e} rad/s |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
