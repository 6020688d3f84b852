"""Tracker speed: gain computation for a 4 s reference and per-tick compute (prints tables).

    .venv/bin/python bench/bench_tracker.py [--repeats 5] [--ticks 20000] [--tracking]

``--tracking`` also solves the strong plan and prints the closed-loop comparison (TV-LQR vs
feedforward-only vs PD-only on the SEA simulator with +10 % payload), the table of the docs.
The in-graph period statistics over 60 s: ``bench/bench_graph_timing.py``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from purpose_ros import localhost  # noqa: E402

localhost.configure()  # message classes below; no node is created

from purpose_control import tvlqr  # noqa: E402
from purpose_control.evaluation import quintic_reference  # noqa: E402
from purpose_control.tracker import Tracker, TrackerOptions, prepare  # noqa: E402
from purpose_robot.description import JOINT_NAMES  # noqa: E402
from purpose_ros.fast_io import JointStateEncoder, decode_joint_state  # noqa: E402


def bench_gains(repeats: int) -> list[tuple[str, float, float]]:
    ref = quintic_reference(np.array([2.0, 1.0, 0.8]), 4.0, 6.0)
    grid = ref.resample(1e-3)
    opts = tvlqr.LqrOptions()
    tvlqr.compute_gains(grid, 6.0, opts)  # build / cache the CasADi functions first
    parts: dict[str, list[float]] = {"linearise (CasADi, 4001 points)": [], "discretise (ZOH, batched)": [],
                                     "Riccati pass (4000 steps, 6x6)": [], "hold DARE": [],
                                     "total compute_gains": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        A_c, B_c = tvlqr.linearize(grid.q, grid.qd, grid.u_ff, 6.0)
        t1 = time.perf_counter()
        A, B = tvlqr.discretize(A_c[:-1], B_c[:-1], 1e-3)
        t2 = time.perf_counter()
        x_h, u_h = tvlqr.hold_point(grid, 6.0)
        Ah_c, Bh_c = tvlqr.linearize(x_h[None, :3], x_h[None, 3:], u_h[None], 6.0)
        Ah, Bh = tvlqr.discretize(Ah_c[0], Bh_c[0], 1e-3)
        _, P = tvlqr.dare_gain(Ah, Bh, opts.Q, opts.R)
        t3 = time.perf_counter()
        tvlqr.riccati_backward(A, B, opts.Q, opts.R, P)
        t4 = time.perf_counter()
        sched = tvlqr.compute_gains(grid, 6.0, opts)
        parts["linearise (CasADi, 4001 points)"].append(t1 - t0)
        parts["discretise (ZOH, batched)"].append(t2 - t1)
        parts["hold DARE"].append(t3 - t2)
        parts["Riccati pass (4000 steps, 6x6)"].append(t4 - t3)
        parts["total compute_gains"].append(sched.compute_time_s)
    return [(k, statistics.median(v), max(v)) for k, v in parts.items()]


def bench_ticks(n_ticks: int) -> list[tuple[str, float, float, float, float, float]]:
    """Wall time (includes preemption by other processes) and thread CPU time per tick, us."""
    opts = TrackerOptions(payload_kg=6.0, stale_state_timeout_s=1e9)
    prepared = prepare(quintic_reference(np.array([2.0, 1.0, 0.8]), 4.0, 6.0), opts)
    rng = np.random.default_rng(0)
    noise = 1e-3 * rng.normal(size=(n_ticks, 6))

    def run(with_messages: bool) -> tuple[np.ndarray, np.ndarray]:
        tr = Tracker(opts)
        tr.tick(0.0, prepared.reference.q[0], np.zeros(3))
        tr.activate(prepared, 0.0)
        ref = prepared.reference
        n_ref = ref.n_points
        times = np.empty(n_ticks)
        cpu = np.empty(n_ticks)
        state_cdr = JointStateEncoder(JOINT_NAMES)
        cmd_cdr = JointStateEncoder(JOINT_NAMES, with_position=False, with_velocity=False)
        for i in range(n_ticks):
            k = min(i, n_ref - 1)
            t_s = 1e-3 * i
            if with_messages:  # what the node's 1 kHz thread does between take and publish
                raw = state_cdr.encode(i * 1_000_000, (ref.q[k] + noise[i, :3]).tolist(),
                                       (ref.qd[k] + noise[i, 3:]).tolist(), [0.0, 0.0, 0.0])
                c0 = time.thread_time()
                t0 = time.perf_counter()
                msg = decode_joint_state(raw)
                pos, vel = msg.position, msg.velocity
                q = np.array([pos[0], pos[1], pos[2]])
                qd = np.array([vel[0], vel[1], vel[2]])
                cmd = tr.tick(msg.stamp_ns * 1e-9, q, qd)
                assert cmd.tau_nm is not None
                cmd_cdr.encode(msg.stamp_ns, None, None, cmd.tau_nm.tolist())
                times[i] = time.perf_counter() - t0
                cpu[i] = time.thread_time() - c0
            else:
                q = ref.q[k] + noise[i, :3]
                qd = ref.qd[k] + noise[i, 3:]
                c0 = time.thread_time()
                t0 = time.perf_counter()
                tr.tick(t_s, q, qd)
                times[i] = time.perf_counter() - t0
                cpu[i] = time.thread_time() - c0
        return times * 1e6, cpu * 1e6

    rows = []
    cases = (("Tracker.tick (core)", False), ("tick + CDR decode/encode (node path, no DDS)", True))
    for name, flag in cases:
        us, cpu_us = run(flag)
        rows.append((name, float(np.percentile(us, 50)), float(np.percentile(us, 99)), float(us.max()),
                     float(np.percentile(cpu_us, 50)), float(np.percentile(cpu_us, 99))))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="gain computations (default 5)")
    ap.add_argument("--ticks", type=int, default=20000,
                    help="ticks per timing run (default 20000: 4 s + hold)")
    ap.add_argument("--tracking", action="store_true", help="also run the closed-loop comparison")
    args = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    print(f"# bench_tracker  {time.strftime('%Y-%m-%d %H:%M')}  {cpu}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.2f}\n")
    print("| gain computation, 4 s reference | median [s] | max [s] |\n|---|---|---|")
    for name, med, mx in bench_gains(args.repeats):
        print(f"| {name} | {med:.3f} | {mx:.3f} |")
    print(f"\n| per-tick compute ({args.ticks} ticks) | wall p50 [us] | wall p99 [us] | wall max [us] | "
          "CPU p50 [us] | CPU p99 [us] |\n|---|---|---|---|---|---|")
    for name, p50, p99, mx, c50, c99 in bench_ticks(args.ticks):
        print(f"| {name} | {p50:.1f} | {p99:.1f} | {mx:.0f} | {c50:.1f} | {c99:.1f} |")
    print("\n(wall time includes preemption by other processes on a loaded machine; CPU = thread_time)")
    if args.tracking:
        from purpose_control import evaluation
        from purpose_control.reference import Reference
        from purpose_planner.planner import Planner, PlanRequest
        from sea_driver_sim.sim import SeaArmSim, SimConfig

        plan = Planner().plan(PlanRequest(task="strong"))
        ref = Reference.from_plan(plan)
        opts = TrackerOptions(payload_kg=plan.payload_kg)
        print(f"\nstrong plan ({plan.status}, {plan.duration_s:.2f} s), tracker model {plan.payload_kg} kg, "
              f"simulated SEA arm {1.1 * plan.payload_kg:.1f} kg, 0.5 s hold\n")
        print(evaluation.RunResult.HEADER)
        for name, prepared in evaluation.variants(ref, opts).items():
            with SeaArmSim(SimConfig(payload_kg=1.1 * plan.payload_kg)) as sim:
                print(evaluation.run(sim, prepared, opts, hold_s=0.5, name=name).row())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
