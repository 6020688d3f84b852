"""The robot figures of the README and docs/robot_model.md: each shipped robot's default task
planned (the planner's defaults for the robot, uncompiled) and its arm drawn along the plan
(``purpose_planner.plotting.plot_robot_path``): a planar arm with its velocity and force ellipses,
a spatial one in 3-D and projected on x-z and x-y with its ellipsoids' shadows.

    .venv/bin/python scripts/plot_robots.py                      # planar4_arm and panda, strong
    .venv/bin/python scripts/plot_robots.py --robots panda --tasks strong fast --out /tmp/figs

Writes OUT/robot_<robot>_<task>.png (and with --plan-figure also the planner CLI's full figure,
OUT/robot_<robot>_<task>_plan.png); exit 1 if a plan is not ok (no figure is written for it).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from purpose_planner.arm import default_grid, planner_robot
from purpose_planner.planner import Planner
from purpose_planner.plotting import plot_plan, plot_robot_path
from purpose_planner.tasks import PlannerOptions, PlanRequest
from purpose_robot.robot_files import shipped_robot

ROOT = Path(__file__).resolve().parents[1]

NAMES = {"planar4_arm": "4-link planar arm", "panda": "Franka Panda (7 joints)", "reference_arm": "reference arm"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", nargs="+", default=["planar4_arm", "panda"], choices=sorted(NAMES))
    p.add_argument("--tasks", nargs="+", default=["strong"], choices=["strong", "fast", "blend"])
    p.add_argument("--grid", type=int, default=None, help="collocation intervals (default: the robot's)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    p.add_argument("--plan-figure", action="store_true", help="also the planner CLI's full figure")
    args = p.parse_args(argv)
    failed = 0
    for name in args.robots:
        robot = planner_robot(shipped_robot(name))
        planner = Planner(robot=robot)
        for task in args.tasks:
            grid = args.grid or default_grid(robot, task)
            t0 = time.perf_counter()
            plan = planner.plan(PlanRequest(task=task, grid=grid))
            wall = time.perf_counter() - t0
            err = plan.metrics.get("target_error_m")
            print(f"{name} {task} grid {grid}: {plan.status}, {plan.iterations} iterations, solve "
                  f"{plan.solve_time_s:.1f} s (with the build {wall:.1f} s), plan {plan.duration_s:.2f} s"
                  + (f", EE error {1e3 * err:.3f} mm" if err is not None else ""))
            if not plan.ok:
                print(f"  {plan.message}")
                failed += 1
                continue
            title = f"{NAMES[name]}, {task}: {plan.payload_kg:g} kg, {plan.duration_s:.2f} s (grid {grid})"
            out = plot_robot_path(plan, args.out / f"robot_{name}_{task}.png", robot, title=title)
            print(f"  figure {out}")
            if args.plan_figure:
                full = plot_plan(plan, args.out / f"robot_{name}_{task}_plan.png", robot,
                                 margin=PlannerOptions().envelope_margin)
                print(f"  figure {full}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
