"""Where a 1 kHz tick's CPU goes, per layer (issue 12): the rt host's loop taken apart.

    .venv/bin/python bench/bench_tick_cost.py            # 5 sub-steps (real time's), 3000 ticks
    .venv/bin/python bench/bench_tick_cost.py --substeps 10

Builds the rt host's two nodes in this process (``purpose_control.rt_host``: driver and tracker,
the tracker executing a 6 kg move with its TV-LQR gains), then times each layer of a tick on its
own: PyBullet's calls, the SEA sub-step loop (motor, gear, spring, drive limits) and torque loop
(PD + DOB), the sensors, the state's CDR encoding and raw publish, the tracker's control law,
the tracker node's bookkeeping and command publish, the driver node's (command queue, watchdog,
counters, timing record), and the 100 Hz diagnostics and 50 Hz status amortised per tick. Each
figure is the lower quartile of the wall time over batches of 20 calls (a batch in which another
process took the core does not count); the last row is a whole tick, timed the same way, for the
sum to be checked against.

The separate-process layout pays, on top, what no function here shows: every message crossing
processes wakes Fast DDS's receive thread and the waiting loop thread (py-spy: the tracker's
1 kHz thread spent half its samples in the wait set, docs/graph.md "Where the CPU goes").
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from purpose_ros import localhost  # noqa: E402

DOMAIN_ID = 96


def per_call_us(fn: Callable[[], object], calls: int, batch: int = 20) -> float:
    """Time of one call (us): the lower quartile over batches of ``batch`` calls, so that batches
    in which another process took the core do not count (the process CPU clock is no help: in a
    process with Fast DDS's threads one reading took milliseconds)."""
    times = []
    for _ in range(max(calls // batch, 1)):
        t = time.perf_counter()
        for _ in range(batch):
            fn()
        times.append((time.perf_counter() - t) / batch)
    return 1e6 * float(statistics.quantiles(times, n=4)[0])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--substeps", type=int, default=5, help="physics sub-steps per tick (real time: 5)")
    p.add_argument("--ticks", type=int, default=3000, help="calls per figure")
    a = p.parse_args(argv)

    localhost.configure(DOMAIN_ID)
    import pybullet
    import rclpy

    from purpose_control.evaluation import quintic_reference
    from purpose_control.node import TrackerNode
    from purpose_control.tracker import prepare
    from sea_driver_sim.node import SeaDriverNode

    # (no stale-state fault while the layers are timed one by one)
    rclpy.init(args=["--ros-args", "-p", f"sea_driver_sim:substeps:={a.substeps}", "-p", "payload_kg:=6.0",
                     "-p", "tracker:stale_state_timeout_s:=1.0e9"])
    tracker = TrackerNode(in_process=True)
    driver = SeaDriverNode(in_process_controller=True)
    driver.controller = tracker.answer_state
    driver.post_tick = tracker.publish_due_status
    try:
        n = a.ticks
        # a move the tracker executes through the whole measurement (its gains computed here)
        q0 = np.array(driver.sim.sensor_values()[0])
        ref = quintic_reference(q0 + np.array([0.8, 0.6, 0.4]), 2.0 * n / 1000.0 + 1.0, 6.0, q_start_rad=q0)
        prepared = prepare(ref, tracker.options, traj_id=1)
        for _ in range(3):
            driver._tick()
        tracker.tracker.activate(prepared, driver._state_stamp_ns() * 1e-9, wall_s=time.monotonic())

        sim = driver.sim
        tau = [1.0, 2.0, 0.5]
        body, joints, cid = sim._body, sim._joints, sim._cid
        forces = [0.1, 0.1, 0.1]

        def bullet() -> None:
            for _ in range(sim.config.substeps):
                pybullet.setJointMotorControlArray(body, joints, pybullet.TORQUE_CONTROL, forces=forces,
                                                   physicsClientId=cid)
                pybullet.stepSimulation(physicsClientId=cid)
                pybullet.getJointStates(body, joints, physicsClientId=cid)

        rows: list[tuple[str, float]] = []
        whole = per_call_us(driver._tick, n)
        step = per_call_us(lambda: sim.step(tau), n)
        py_bullet = per_call_us(bullet, n)
        rows.append((f"physics: PyBullet, {sim.config.substeps} x (torques, stepSimulation, joint states)", py_bullet))
        rows.append(("SEA: sub-step loop (motor, gear, spring, drive limits) + PD/DOB torque loop", step - py_bullet))

        def sensors() -> None:
            sim._sensed = None  # read anew, as after a step
            sim.sensor_values()

        rows.append(("sensors: encoders, measured spring torque", per_call_us(sensors, n)))
        q, qd, tq = sim.sensor_values()
        stamp = driver._state_stamp_ns()
        rows.append(("state: CDR encode + raw publish /joint_states",
                     per_call_us(lambda: driver._publish_values(stamp, q, qd, tq, False), n)))
        qa, qda = np.array(q), np.array(qd)
        t_s = stamp * 1e-9
        core = per_call_us(lambda: tracker.tracker.tick(t_s, qa, qda, wall_s=time.monotonic()), n)
        rows.append(("tracker: eq. 9 control law with the delay prediction (purpose_control.tracker)", core))
        answer = per_call_us(lambda: tracker.answer_state(stamp, q, qd), n)   # (no torques: no estimate)
        rows.append(("tracker node: bookkeeping, CDR encode + raw publish /sea/torque_command", answer - core))
        estimated = per_call_us(lambda: tracker.answer_state(stamp, q, qd, tq), n)
        rows.append(("estimator: EE force + payload (purpose_control.estimation; /estimated_ee_wrench at 100 Hz "
                     "not included, ~2 us per tick)", estimated - answer))
        diag = per_call_us(lambda: driver._publish_diagnostics(driver._diagnostics(sim.measure(), stamp)), n // 10)
        rows.append(("diagnostics: measure, JSON, publish (100 Hz, per tick)", diag / driver._diag_every))
        status = per_call_us(tracker._publish_status, n // 20)
        rows.append((f"tracker status: JSON, publish ({1.0 / tracker._status_period_s:.0f} Hz, per tick)",
                     status * 1e-3 / tracker._status_period_s))
        parts = sum(v for _, v in rows)
        rows.append(("driver node: command queue, watchdog, counters, records (the rest of a tick)",
                     max(whole - parts, 0.0)))
    finally:
        tracker.shutdown()
        driver.sim.close()
        driver.destroy_node()
        tracker.destroy_node()
        rclpy.try_shutdown()

    load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    print(f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, load {load}, {a.substeps} sub-steps, "
          f"lower quartile of batches of 20 calls; tracker {tracker.tracker.mode.value}\n")
    print("| layer | us per tick | share |")
    print("|---|---|---|")
    for name, us in rows:
        print(f"| {name} | {us:.1f} | {100 * us / whole:.0f} % |")
    print(f"| **whole tick** (driver._tick with the in-process tracker) | **{whole:.1f}** | 100 % |")
    print(f"\n= {whole / 1000.0:.2f} core at 1 kHz for the loop thread alone")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
