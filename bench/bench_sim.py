"""Speed of the simulated SEA driver: per-step cost, real-time factor, 1 kHz deadline keeping.

    .venv/bin/python bench/bench_sim.py               # 60 s real-time run
    .venv/bin/python bench/bench_sim.py --seconds 10  # shorter
    .venv/bin/python bench/bench_sim.py --no-ros      # real-time run of the bare sim (no publishing)

1. Free-running cost of ``SeaArmSim.step`` + ``measure`` (5, 10 (default) and 20 sub-steps,
   6 kg payload, a moving arm) on one thread; real-time factor = 1 ms / step cost, from the
   wall-clock mean, the wall-clock median and the process CPU time (the last two are what one
   free core would give; the mean includes preemption by other processes).
2. Real-time mode: the driver's own 1 kHz loop (:class:`RealtimeTicker`, catching up due
   ticks) for ``--seconds``; by default each tick is the node's tick (step, measure, publish
   /joint_states, diagnostics every 10th tick) on a node created in this process. Reports
   deadline misses (ticks started more than one period late) and percentiles of the tick
   period and of the lateness.

Prints a markdown table. Timing depends on the machine and its load: say which when quoting.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from purpose_ros import localhost  # noqa: E402

localhost.configure()  # before anything imports rclpy

from sea_driver_sim.realtime import RealtimeTicker, set_realtime_priority  # noqa: E402
from sea_driver_sim.sim import SeaArmSim, SimConfig  # noqa: E402


def _pin_one_core() -> str:
    try:
        cpu = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):
        return "not pinned"


def _command(k: int) -> list[float]:
    t = k * 1e-3
    return [20.0 * math.sin(2 * math.pi * 0.5 * t), 10.0 * math.sin(2 * math.pi * 0.7 * t), 0.0]


def free_running(steps: int, substeps: int) -> dict[str, float]:
    with SeaArmSim(SimConfig(payload_kg=6.0, q0_rad=(0.3, 0.3, 0.3), substeps=substeps)) as sim:
        costs = np.empty(steps)
        cpu0 = time.process_time()
        for k in range(steps):
            t0 = time.perf_counter()
            sim.step(_command(k))
            sim.measure()
            costs[k] = time.perf_counter() - t0
        cpu = (time.process_time() - cpu0) / steps
    mean = float(costs.mean())
    p50 = float(np.percentile(costs, 50))
    return {"mean_us": mean * 1e6, "p50_us": p50 * 1e6, "p99_us": float(np.percentile(costs, 99)) * 1e6,
            "cpu_us": cpu * 1e6, "rtf": 1e-3 / mean, "rtf_cpu": 1e-3 / cpu, "rtf_p50": 1e-3 / p50}


def realtime(seconds: float, use_ros: bool, rt_priority: int) -> dict[str, Any]:
    node = None
    if use_ros:
        import rclpy

        from sea_driver_sim.node import SeaDriverNode
        rclpy.init()
        node = SeaDriverNode()
        tick = node._tick
    else:
        sim = SeaArmSim(SimConfig(payload_kg=6.0, q0_rad=(0.0, 0.0, 0.0)))

        def tick() -> None:
            sim.step([0.0, 0.0, 0.0])
            sim.measure()

    ticker = RealtimeTicker(1e-3, max_lag_s=0.1, record=True)
    sched = set_realtime_priority(rt_priority)
    if node is not None:
        node._ticker = ticker
    end = time.monotonic() + seconds
    cpu0 = time.process_time()
    st = ticker.run(tick, lambda: time.monotonic() >= end)
    cpu = time.process_time() - cpu0
    if node is not None:
        import rclpy
        node.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    per = np.array(st.period_s) * 1e3
    late = np.array(st.lateness_s) * 1e3
    return {"ticks": st.ticks, "expected": round(seconds * 1000), "misses": st.deadline_misses,
            "dropped": st.dropped, "resyncs": st.resyncs,
            "per_p50": float(np.percentile(per, 50)), "per_p99": float(np.percentile(per, 99)),
            "per_max": float(per.max()), "late_p50": float(np.percentile(late, 50)),
            "late_p99": float(np.percentile(late, 99)), "late_max": float(late.max()),
            "cpu_core": cpu / seconds, "sched": sched}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="real-time run length (s, default 60)")
    ap.add_argument("--steps", type=int, default=5000, help="free-running steps per configuration")
    ap.add_argument("--no-ros", action="store_true", help="real-time run of the bare sim, no node")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority of the real-time loop (0: normal scheduling)")
    ap.add_argument("--pin", action="store_true",
                    help="pin the process to one CPU (the sim is single-threaded anyway; on a shared "
                    "machine pinning can land on the busy core)")
    args = ap.parse_args()
    pin = _pin_one_core() if args.pin else "not pinned, single-threaded"
    load = os.getloadavg()
    print(f"# bench_sim ({pin}, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, "
          f"{os.cpu_count()} CPUs)\n")
    print("| free-running step + measure (6 kg, moving arm) | wall mean | p50 | p99 | CPU time | "
          "real-time factor: wall mean / p50 / CPU |")
    print("|---|---|---|---|---|---|")
    for ns in (5, 10, 20):
        r = free_running(args.steps, ns)
        tag = " (default)" if ns == 10 else ""
        print(f"| {ns} x {1.0 / ns:.2f} ms sub-steps{tag} | {r['mean_us']:.0f} us | "
              f"{r['p50_us']:.0f} us | {r['p99_us']:.0f} us | {r['cpu_us']:.0f} us | "
              f"{r['rtf']:.1f}x / {r['rtf_p50']:.1f}x / {r['rtf_cpu']:.1f}x |")
    label = "bare sim" if args.no_ros else "node tick (step + publish)"
    r = realtime(args.seconds, use_ros=not args.no_ros, rt_priority=args.rt_priority)
    print(f"\n| real time, {label}, {args.seconds:.0f} s, {r['sched']} | value |")
    print("|---|---|")
    print(f"| ticks run / due | {r['ticks']} / {r['expected']} |")
    pct = 100.0 * r["misses"] / max(1, r["ticks"])
    print(f"| deadline misses (> 1 period late) | {r['misses']} ({pct:.2f} %) |")
    print(f"| dropped ticks / resyncs (lag > 100 ms) | {r['dropped']} / {r['resyncs']} |")
    print(f"| tick period p50 / p99 / max | {r['per_p50']:.3f} / {r['per_p99']:.3f} / "
          f"{r['per_max']:.1f} ms |")
    print(f"| lateness p50 / p99 / max | {r['late_p50']:.3f} / {r['late_p99']:.3f} / "
          f"{r['late_max']:.1f} ms |")
    print(f"| CPU used by the loop | {r['cpu_core']:.2f} core |")


if __name__ == "__main__":
    main()
