"""Each shipped robot end to end through the whole graph (issue 15 item 5): the check that the
Panda's run (too long for CI: its uncompiled solvers take minutes to build) still plans through
the planner node, executes on the simulated SEA arm and reaches the target.

    .venv/bin/python bench/bench_graph_robots.py                          # panda strong, sim time
    .venv/bin/python bench/bench_graph_robots.py --robots panda planar4_arm --tasks strong fast
    .venv/bin/python bench/bench_graph_robots.py --fresh-cache            # as a fresh clone: empty cache

Each run is ``scripts/run_stack.py --robot-name ROBOT --task TASK --sim-time`` (the planner's
defaults for the robot) with ``--summary-json``; one row per run: the wall times (graph up, the
planner's warm-up, planning, the whole run), the plan, the final EE error to the target
(strong / blend) or the release (fast: planned only), tracking RMS / max, envelope excess,
deadline misses. ``--fresh-cache`` points ``PURPOSE_CACHE_DIR`` at an empty folder (the planner's
and the tracker's compiled functions are rebuilt: what CI pays). Exit 1 if a run fails or ends
farther than ``--tolerance`` from its target.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DOMAIN_ID = 190
TIMEOUT_S = 3600.0
TOLERANCE_M = 0.02


def _grab(pattern: str, text: str) -> float | None:
    m = re.search(pattern, text)
    return float(m.group(1)) if m else None


def run_one(robot: str, task: str, args: argparse.Namespace, cache_dir: str | None) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-graph-robots-") as work:
        summary_path = Path(work) / "summary.json"
        cmd = [sys.executable, str(ROOT / "scripts" / "run_stack.py"), "--robot-name", robot, "--task", task,
               "--sim-time", "--domain-id", str(args.domain_id), "--summary-json", str(summary_path),
               "--log-dir", str(args.keep_logs / f"{robot}_{task}" if args.keep_logs else Path(work) / "logs"),
               "--startup-timeout", str(args.startup_timeout),
               *args.extra]
        env = dict(os.environ)
        if cache_dir is not None:
            env["PURPOSE_CACHE_DIR"] = cache_dir
        t0 = time.monotonic()
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
        wall = time.monotonic() - t0
        out = proc.stdout + proc.stderr
        row: dict[str, Any] = {"robot": robot, "task": task, "exit": proc.returncode, "wall_s": wall,
                               "graph_up_s": _grab(r"graph up after ([\d.]+) s", out),
                               "warm_up_s": _grab(r"planner warm-up ([\d.]+) s", out),
                               "plan_wall_s": _grab(r"plan ok after ([\d.]+) s", out)}
        if summary_path.is_file():
            s = json.loads(summary_path.read_text())
            row.update({k: s.get(k) for k in (
                "solve_time_s", "planned_duration_s", "final_ee_error_m", "rms_tracking_error_rad",
                "max_abs_tracking_error_rad", "envelope_excess_max_nm", "deadline_misses", "real_time_factor",
                "measured_release_speed_mps")})
        if proc.returncode != 0 or args.verbose:
            row["tail"] = "\n".join(out.strip().splitlines()[-25:])
        return row


def _f(x: Any, scale: float = 1.0, digits: int = 3) -> str:
    if isinstance(x, list):
        return "[" + ", ".join(_f(v, scale, digits) for v in x) + "]"
    return "-" if x is None else f"{scale * float(x):.{digits}g}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", nargs="+", default=["panda"], choices=["panda", "planar4_arm", "reference_arm"])
    p.add_argument("--tasks", nargs="+", default=["strong"], choices=["strong", "fast", "blend"])
    p.add_argument("--fresh-cache", action="store_true", help="an empty PURPOSE_CACHE_DIR for every run")
    p.add_argument("--domain-id", type=int, default=DOMAIN_ID)
    p.add_argument("--startup-timeout", type=float, default=900.0, help="s (the Panda's uncompiled solvers: minutes)")
    p.add_argument("--tolerance", type=float, default=TOLERANCE_M, help="strong / blend: final EE error allowed, m")
    p.add_argument("--json", type=Path, default=None, help="write the rows here")
    p.add_argument("--verbose", action="store_true", help="print each run's last lines")
    p.add_argument("--keep-logs", type=Path, default=None, metavar="DIR", help="the nodes' logs in DIR/ROBOT_TASK")
    p.add_argument("extra", nargs="*", help="more run_stack options (after --)")
    args = p.parse_args(argv)
    rows, failed = [], 0
    for robot in args.robots:
        for task in args.tasks:
            with tempfile.TemporaryDirectory(prefix="purpose-cache-") as fresh:
                row = run_one(robot, task, args, fresh if args.fresh_cache else None)
            rows.append(row)
            err = row.get("final_ee_error_m")
            bad = row["exit"] != 0 or (err is not None and err > args.tolerance)
            failed += bad
            rel = row.get("measured_release_speed_mps")
            print(f"{robot} {task}: exit {row['exit']}, wall {_f(row['wall_s'])} s (graph up "
                  f"{_f(row['graph_up_s'])} s, warm-up {_f(row['warm_up_s'])} s, plan "
                  f"{_f(row['plan_wall_s'])} s, solve {_f(row.get('solve_time_s'))} s); plan "
                  f"{_f(row.get('planned_duration_s'))} s; final EE error {_f(err, 1e3)} mm; tracking RMS "
                  f"{_f(row.get('rms_tracking_error_rad'))} rad, max {_f(row.get('max_abs_tracking_error_rad'))} "
                  f"rad; envelope excess {_f(row.get('envelope_excess_max_nm'), 1, 2)} Nm; misses "
                  f"{row.get('deadline_misses')}; real-time factor {_f(row.get('real_time_factor'))}"
                  + ("" if rel is None else f"; release measured {_f(rel)} m/s"), flush=True)
            if "tail" in row:
                print(row["tail"], flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
