"""Re-plan solvers side by side (issue 14, item 2): a full warm re-solve vs one real-time
iteration (one SQP step, HPIPM QP), on the same re-plan samples, without ROS.

The strong lift is planned once; then, every ``--every`` s along it, the rest is re-planned from
the plan's own state (a few mm of tracking error added) with the target moved by ``--shift`` m:
each sample starts from the plan in force, which is the last usable re-plan of the same method
(its multipliers too, for the real-time iteration). Prints, per method: samples, usable (the
constraints hold: full converged, rti violation <= 1e-3), solve time p50 / p99 / max, and the
largest constraint violation.

    .venv/bin/python bench/bench_replan_solvers.py [--every 0.1] [--lead 0.05]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from purpose_planner import replan as rp
from purpose_planner.planner import Planner, PlanRequest


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--every", type=float, default=0.1, help="re-plan sample spacing along the plan, s")
    ap.add_argument("--lead", type=float, default=0.05, help="splice lead, s")
    ap.add_argument("--shift", type=float, default=0.02, help="target moved by this along +x and -y, m")
    ap.add_argument("--error", type=float, default=0.003, help="tracking error added per joint, rad")
    args = ap.parse_args()
    planner = Planner()
    req = PlanRequest(task="strong")
    plan = planner.plan(req)
    if not plan.ok:
        print(f"plan failed: {plan.status}")
        return 1
    target = (req.target[0] + args.shift, req.target[1] - args.shift)  # (inside the reach)
    rows = []
    for method in ("full", "rti"):
        rp.warm_up(planner, req, method)
        opts = rp.ReplanOptions(method=method, lead_s=args.lead)
        in_force = rp.InForce(plan, 0.0)
        times, viol, usable, n = [], [], 0, 0
        t = args.every
        while True:
            rel = t - in_force.start_s
            if rel > in_force.plan.duration_s - opts.min_remaining_s - args.lead:
                break
            q, qd, _, _ = in_force.plan.sample(in_force.plan.t[0] + rel)
            res = rp.replan(planner, req, in_force, t, q + args.error, qd, opts, target_m=target)
            if res.status.startswith("invalid"):
                print(f"sample at {t:.2f} s: {res.status}")
                return 1
            n += 1
            times.append(res.solve_s)
            viol.append(res.violation)
            if res.ok and res.plan is not None:
                usable += 1
                in_force = rp.InForce(res.plan, res.splice_s, *(res.lam or (None, None)))
            elif res.lam is not None:
                in_force = rp.InForce(in_force.plan, in_force.start_s, *res.lam)
            t += args.every
        a = np.array(times)
        rows.append((method, n, usable, np.percentile(a, 50), np.percentile(a, 99), a.max(), np.nanmax(viol)))
    load = os.getloadavg()
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
          f"strong lift {plan.duration_s:.2f} s, samples every {args.every} s, target moved to {target} m, "
          f"error {args.error} rad\n")
    print("| method | samples | usable | solve p50 (s) | p99 (s) | max (s) | worst violation |")
    print("|---|---|---|---|---|---|---|")
    for m, n, u, p50, p99, mx, v in rows:
        print(f"| {m} | {n} | {u} | {p50:.3f} | {p99:.3f} | {mx:.3f} | {v:.2g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
