"""Piecewise-constant vs piecewise-linear planned torque, executed on the simulated SEA arm.

    .venv/bin/python bench/bench_torque_interpolation.py [--tasks strong,fast,blend] [--hold 0.5]

For each interpolation (``PlannerOptions.torque_interpolation``) and task: plan (envelope, margin
and everything else as the defaults), then execute the 1 ms plan with the tracker (TV-LQR,
eq. 9, delay compensation) on ``sea_driver_sim.SeaArmSim`` in the ROS-free lockstep loop of
``purpose_control.evaluation`` (measure, tick, step; the command acts one tick late), then hold
``--hold`` s. Prints one row per run:

* tracking: RMS and max joint error against the reference, final EE error after the hold;
* spring torque ripple: RMS and max of the measured spring torque (k x encoder deflection) minus
  its 25 ms centred moving average, over the plan (what the torque loop adds on top of the
  plan's own torque shape);
* executed vs planned: RMS of measured spring torque minus the planned torque, the largest
  excess of the measured spring torque over the actuator envelope at the measured speed
  (``purpose_robot.envelope``, as a fraction of the peak torque), ticks the simulator saturated
  (command clipped or motor at its limit), the fast task's release (measured EE speed and
  direction at the planned release time), and the largest |spring torque| in the hold after the
  plan against the last 0.1 s of the plan (a spike at the end).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from purpose_control.reference import Reference  # noqa: E402
from purpose_control.tracker import Tracker, TrackerOptions, prepare  # noqa: E402
from purpose_planner.plan import Plan  # noqa: E402
from purpose_planner.planner import Planner  # noqa: E402
from purpose_planner.tasks import PlannerOptions, PlanRequest  # noqa: E402
from purpose_robot.description import REFERENCE_ROBOT  # noqa: E402
from purpose_robot.envelope import robot_torque_interval  # noqa: E402
from purpose_robot.model import arm_model  # noqa: E402
from sea_driver_sim.sim import SeaArmSim, SimConfig  # noqa: E402

RIPPLE_WINDOW_S = 0.025


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over n samples along axis 0 (edges: the shorter window)."""
    pad = np.pad(x, ((n // 2, n - 1 - n // 2), (0, 0)), mode="edge")
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), pad]), axis=0)
    return (c[n:] - c[:-n]) / n


def execute(plan: Plan, hold_s: float) -> dict[str, Any]:
    """Run ``plan`` on the simulated arm under the tracker; the figures of the module docstring."""
    options = TrackerOptions(payload_kg=plan.payload_kg)
    ref = Reference.from_plan(plan)
    prepared = prepare(ref, options)
    q0 = tuple(float(x) for x in plan.q[0])
    sim = SeaArmSim(SimConfig(payload_kg=plan.payload_kg, q0_rad=(q0[0], q0[1], q0[2])))
    tracker = Tracker(options)
    m = sim.measure()
    tracker.tick(m.t_s, m.q_rad, m.qd_rad_s)
    tracker.activate(prepared, m.t_s)
    n_plan = prepared.reference.n_points
    n = n_plan + int(round(hold_s / options.lqr.dt_s))
    pipeline = [np.zeros(3)] * options.command_delay_ticks
    t = np.empty(n)
    q = np.empty((n, 3))
    qd = np.empty((n, 3))
    tau = np.empty((n, 3))
    ee_v = np.empty((n, 2))
    q_ref = np.empty((n, 3))
    sat = 0
    for i in range(n):
        cmd = tracker.tick(m.t_s, m.q_rad, m.qd_rad_s)
        assert cmd.tau_nm is not None, tracker.reason
        t[i], q[i], qd[i], tau[i], ee_v[i] = m.t_s, m.q_rad, m.qd_rad_s, m.tau_nm, m.ee_mps
        q_ref[i] = tracker.last_x_ref[:3]
        pipeline.append(cmd.tau_nm.copy())
        sim.step(pipeline.pop(0))
        m = sim.measure()
        sat += bool(m.saturated.any()) and i < n_plan
    sim.close()
    model = arm_model()
    d = plan.dense()
    k = min(n_plan, len(d["t"]))
    err = q[:k] - q_ref[:k]
    ripple = tau[:k] - moving_average(tau[:k], int(round(RIPPLE_WINDOW_S / options.lqr.dt_s)))
    lo, hi = robot_torque_interval(REFERENCE_ROBOT, qd[:k])
    peak = np.array([a.peak_torque_nm for a in REFERENCE_ROBOT.actuators])
    env = (np.maximum(tau[:k] - hi, lo - tau[:k]) / peak).max()
    p_end = np.asarray(model.fk(q[-1])).ravel()
    p_plan = np.asarray(model.fk(plan.q[-1])).ravel()
    last = slice(max(0, k - 100), k)
    out: dict[str, Any] = {
        "rms_err_deg": float(np.degrees(np.sqrt(np.mean(err**2)))),
        "max_err_deg": float(np.degrees(np.abs(err).max())),
        "final_ee_mm": float(1000 * np.linalg.norm(p_end - p_plan)),
        "ripple_rms_nm": np.sqrt(np.mean(ripple**2, axis=0)).round(2).tolist(),
        "ripple_max_nm": float(np.abs(ripple).max()),
        "tau_vs_plan_rms_nm": float(np.sqrt(np.mean((tau[:k] - d["u"][:k]) ** 2))),
        "envelope_excess": float(env),
        "saturated_ticks": float(sat),
        "hold_peak_nm": float(np.abs(tau[k:]).max()) if n > k else float("nan"),
        "end_peak_nm": float(np.abs(tau[last]).max()),
    }
    if plan.release_index is not None:
        rel = plan.metrics["release"]
        i = int(round(rel["time_s"] / options.lqr.dt_s))
        out["release_mps"] = float(np.hypot(*ee_v[i]))
        out["release_deg"] = float(math.degrees(math.atan2(ee_v[i, 1], ee_v[i, 0])))
        out["planned_release"] = f"{rel['speed_mps']:.2f} m/s at {rel['angle_deg']:.1f} deg"
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="strong,fast,blend")
    ap.add_argument("--hold", type=float, default=0.5)
    ap.add_argument("--interpolations", default="constant,linear")
    args = ap.parse_args()
    rows = []
    for interp in args.interpolations.split(","):
        planner = Planner(options=PlannerOptions(torque_interpolation=interp))
        for task in args.tasks.split(","):
            plan = planner.plan(PlanRequest(task=task))
            t0 = time.perf_counter()
            r = execute(plan, args.hold)
            rows.append((interp, task, plan, r, time.perf_counter() - t0))
            print(f"# {interp} {task}: plan {plan.status} {plan.duration_s:.2f} s, run {rows[-1][4]:.1f} s", flush=True)
    print("| torque | task | plan | RMS / max joint error deg | final EE error mm "
          "| spring-torque ripple RMS j1/j2/j3 (max) Nm | measured - planned torque RMS Nm "
          "| envelope excess (of peak) | saturated ticks | release measured (planned) "
          "| peak torque last 0.1 s / hold Nm |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for interp, task, plan, r, _ in rows:
        rel = (f"{r['release_mps']:.2f} m/s at {r['release_deg']:.1f} deg ({r['planned_release']})"
               if "release_mps" in r else "-")
        ripple = " / ".join(f"{x:.2f}" for x in r["ripple_rms_nm"])
        print(f"| {interp} | {task} | {plan.status}, {plan.duration_s:.2f} s, peak u1 "
              f"{plan.metrics['peak_abs_torque_nm'][0]:.1f} Nm | {r['rms_err_deg']:.2f} / {r['max_err_deg']:.2f} | "
              f"{r['final_ee_mm']:.2f} | {ripple} ({r['ripple_max_nm']:.1f}) | {r['tau_vs_plan_rms_nm']:.2f} | "
              f"{100 * float(r['envelope_excess']):+.1f} % | {r['saturated_ticks']:.0f} | {rel} | "
              f"{r['end_peak_nm']:.1f} / {r['hold_peak_nm']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
