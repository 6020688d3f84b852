"""Tracker speed: gain computation for a 4 s reference and per-tick compute (prints tables).

    .venv/bin/python bench/bench_tracker.py [--repeats 5] [--ticks 20000] [--tracking]
    .venv/bin/python bench/bench_tracker.py --first-segment [--fresh-cache]
    .venv/bin/python bench/bench_tracker.py --weights [--powers 1 2]

``--tracking`` also solves the strong plan and prints the closed-loop comparison (TV-LQR vs
feedforward-only vs PD-only on the SEA simulator with +10 % payload), the table of the docs.
``--first-segment`` (only that): the gain worker as the tracker node starts it (a spawned
process, ``gain_worker.init_worker``), warmed up the way it was until 2026-12-24 (the reference
arm's linearisation and Riccati chunks, and the chunk of the run's weights) or for the run's
robot (``gain_worker.warm_up(options)``), then the first and second segment's ``prepare``
(decode, validation, gains) of a 1.5 s quintic move, 1 kg, for the reference arm (its hand model),
the 4-link arm and the Panda;
``--fresh-cache`` gives each worker an empty compile cache (a machine's first run).
``--weights`` (only that): the closed loop of ``tests/test_control_any_robot.py`` with the tracker
node's default weights of each rule (``default_weights``: torque rating, inertia), the 4-link arm
at 0, 0.25, 0.5, 1 and 3 kg, the Panda at 0, 1 and 3 kg (docs/robot_model.md's table).
The in-graph period statistics over 60 s: ``bench/bench_graph_timing.py``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Sequence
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


FIRST_SEGMENT_MOVES = {  # the moves of tests/test_control_any_robot.py (inside the URDF ranges)
    "reference_arm": ((0.3, 0.2, 0.2), (1.2, 0.6, 0.4)),   # its hand model, as the node runs it
    "planar4_arm": ((0.3, 0.2, 0.2, 0.1), (1.2, 0.6, 0.4, 0.3)),
    "panda": ((0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.5), (0.5, -0.1, -0.3, -1.5, 0.4, 1.3, 1.0)),
}


def _reference_arm_warm_up(lqr: tvlqr.LqrOptions) -> float:
    """The gain worker's warm-up until 2026-12-24 (``init_worker``'s ``warm_up()``, then the
    node's ``warm_up(options.lqr)``): the reference arm's linearisation (compiled) and 16-step
    chunk, and the chunk of the run's weights; returns its time, s."""
    t0 = time.perf_counter()
    for o in (tvlqr.LqrOptions(), lqr):
        tvlqr.linearization_function()
        tvlqr.fast_linearization_function()
        steps = tvlqr.riccati_chunk_steps(o.Q.shape[0])
        if steps > 1:
            tvlqr.riccati_chunk_function(tuple(float(v) for v in np.diag(o.Q)),
                                         tuple(float(v) for v in np.diag(o.R)), steps)
    from rclpy.serialization import deserialize_message  # noqa: F401
    from trajectory_msgs.msg import JointTrajectory  # noqa: F401
    return time.perf_counter() - t0


def _timed_prepare(raw: bytes, options: TrackerOptions, forget_robot: bool) -> tuple[float, float, str]:
    """In the worker: ``prepare_message``'s wall time, s, the gains' own, s, and its outcome.
    ``forget_robot``: as before 2026-12-24, the worker keeps no robot between trajectories (the
    pickled UrdfArm's dynamics are built again for every one)."""
    from purpose_control import gain_worker

    if forget_robot:
        gain_worker._ROBOTS.clear()
    t0 = time.perf_counter()
    out = gain_worker.prepare_message(raw, options, 1, None)
    wall = time.perf_counter() - t0
    if isinstance(out, gain_worker.Rejection):
        return wall, 0.0, f"rejected {out.code}"
    return wall, out.gains.compute_time_s, "ok"


def bench_first_segment(fresh_cache: bool) -> list[tuple[str, str, float, float, float, float]]:
    """(robot, warm-up, warm-up s, first prepare s (its gains s), second prepare s) per case."""
    import multiprocessing
    import tempfile
    from concurrent.futures import ProcessPoolExecutor
    from dataclasses import replace

    from purpose_control import gain_worker
    from purpose_control.node import TrackerParameters, tracker_options, tracker_robot
    from purpose_robot.robot_files import ROBOTS_DIR
    from purpose_ros import trajectory_cdr

    rows = []
    for name, (q0, qf) in FIRST_SEGMENT_MOVES.items():
        p = replace(TrackerParameters(), payload_kg=1.0)
        if name != "reference_arm":
            p = replace(p, robot_urdf=str(ROBOTS_DIR / f"{name}.urdf"),
                        robot_actuators=str(ROBOTS_DIR / f"{name}.actuators.yaml"))
        robot = tracker_robot(p)
        options = tracker_options(p, robot)
        ref = quintic_reference(np.array(qf), 1.5, 1.0, q_start_rad=np.array(q0), robot=robot)
        raw = trajectory_cdr.encode(0, "", robot.joint_names, ref.t_s, ref.q, ref.qd, ref.qdd, ref.u_ff)
        for mode in ("reference arm (before)", "run's robot (after)"):
            with tempfile.TemporaryDirectory(prefix="bench-cache-") as cache:
                old = os.environ.get("PURPOSE_CACHE_DIR")
                if fresh_cache:
                    os.environ["PURPOSE_CACHE_DIR"] = cache  # the spawned worker inherits it
                try:
                    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=gain_worker.init_worker) as pool:
                        before = mode.startswith("reference")
                        if before:
                            warm = pool.submit(_reference_arm_warm_up, options.lqr).result()
                        else:
                            warm = pool.submit(gain_worker.warm_up, options).result()
                        first, first_gains, status = pool.submit(_timed_prepare, raw, options, before).result()
                        second, _, status2 = pool.submit(_timed_prepare, raw, options, before).result()
                finally:
                    if old is None:
                        os.environ.pop("PURPOSE_CACHE_DIR", None)
                    else:
                        os.environ["PURPOSE_CACHE_DIR"] = old
            if (status, status2) != ("ok", "ok"):
                raise RuntimeError(f"{name}, {mode}: the segment was {status} / {status2}")
            rows.append((name, mode, warm, first, first_gains, second))
    return rows


WEIGHT_CASES = (("planar4_arm", 0.0), ("planar4_arm", 0.25), ("planar4_arm", 0.5), ("planar4_arm", 1.0),
                ("planar4_arm", 3.0), ("panda", 0.0), ("panda", 1.0), ("panda", 3.0))


def bench_weights(cases: Sequence[tuple[str, float]], rules: Sequence[str],
                  powers: Sequence[float]) -> list[tuple[str, float, str, tuple[float, ...], int, float, float, float]]:
    """The closed loop of tests/test_control_any_robot.py (1.5 s quintic rest-to-rest move, URDF
    inverse-dynamics feedforward, SEA simulator with the payload, one-tick delay, "reference"
    gains, 0.5 s hold) with the node's default weights of each rule: (robot, payload kg, rule,
    q_position, saturated ticks, final, max, largest over the hold's last 0.2 s joint error rad)."""
    from dataclasses import replace

    from purpose_control import evaluation, node
    from purpose_robot.robot_files import ROBOTS_DIR, shipped_robot
    from sea_driver_sim.sim import SeaArmSim, SimConfig

    rows = []
    for name, kg in cases:
        model = shipped_robot(name)
        q0, qf = (np.array(v) for v in FIRST_SEGMENT_MOVES[name])
        for rule in rules:
            for power in (powers if rule == "inertia" else (node.WEIGHT_INERTIA_POWER,)):
                node.WEIGHT_INERTIA_POWER = power
                p = replace(node.TrackerParameters(), robot_urdf=str(ROBOTS_DIR / f"{name}.urdf"),
                            robot_actuators=str(ROBOTS_DIR / f"{name}.actuators.yaml"), payload_kg=kg,
                            default_weights=rule)
                robot = node.tracker_robot(p)
                options = node.tracker_options(p, robot)
                ref = quintic_reference(qf, 1.5, kg, q_start_rad=q0, robot=robot)
                gains = tvlqr.compute_gains(ref.resample(options.lqr.dt_s), kg, options.lqr, robot, method="reference")
                prepared = prepare(ref, options, q_now_rad=q0, gains=gains)
                with SeaArmSim(SimConfig(model=model, payload_kg=kg, q0_rad=tuple(q0))) as sim:
                    r = evaluation.run(sim, prepared, options, hold_s=0.5)
                tail = float(np.abs(r.q - r.q_ref)[-200:].max())
                label = rule if rule != "inertia" else f"inertia, p = {power:g}"
                rows.append((name, kg, label, options.lqr.q_position, r.saturated_ticks,
                             float(np.abs(r.final_q_err_rad).max()), float(r.max_q_err_rad.max()), tail))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="gain computations (default 5)")
    ap.add_argument("--ticks", type=int, default=20000,
                    help="ticks per timing run (default 20000: 4 s + hold)")
    ap.add_argument("--tracking", action="store_true", help="also run the closed-loop comparison")
    ap.add_argument("--first-segment", action="store_true",
                    help="only the gain worker's warm-up and first segments per robot (before / after)")
    ap.add_argument("--fresh-cache", action="store_true",
                    help="--first-segment: each worker starts with an empty compile cache")
    ap.add_argument("--weights", action="store_true",
                    help="only the closed-loop table of the default weight rules on the 4-link arm and the Panda")
    ap.add_argument("--powers", type=float, nargs="+", default=None, metavar="P",
                    help="--weights: exponents of the inertia rule to run (default: the node's)")
    args = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    print(f"# bench_tracker  {time.strftime('%Y-%m-%d %H:%M')}  {cpu}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.2f}\n")
    if args.weights:
        from purpose_control import node

        powers = args.powers or [node.WEIGHT_INERTIA_POWER]
        print("| robot, payload | default weights | q_position (q_velocity = /1000) | saturated ticks | "
              "final joint error [rad] | max joint error [rad] | max over the last 0.2 s [rad] |\n"
              "|---|---|---|---|---|---|---|")
        for name, kg, rule, qp, sat, final, mx, tail in bench_weights(WEIGHT_CASES, ("torque_rating", "inertia"),
                                                                     powers):
            print(f"| {name}, {kg:g} kg | {rule} | {', '.join(f'{w:.3g}' for w in qp)} | {sat} | {final:.2g} | "
                  f"{mx:.2g} | {tail:.2g} |")
        print(f"\nload {os.getloadavg()[0]:.2f} at the end")
        return 0
    if args.first_segment:
        cache = "an empty compile cache" if args.fresh_cache else "the machine's compile cache"
        print(f"gain worker, 1.5 s quintic at 1 kg, {cache}\n\n| robot | warm-up | warm-up [s] | "
              "first prepare [s] (its gains) | second prepare [s] |\n|---|---|---|---|---|")
        for name, mode, warm, first, gains, second in bench_first_segment(args.fresh_cache):
            print(f"| {name} | {mode} | {warm:.2f} | {first:.2f} ({gains:.2f}) | {second:.2f} |")
        print(f"\nload {os.getloadavg()[0]:.2f} at the end")
        return 0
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
