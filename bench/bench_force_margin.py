"""What the disturbance margin near singular poses buys and costs (issue 16 item 2; prints a table).

    .venv/bin/python bench/bench_force_margin.py [--target 0 0.84] [--margins 0 0.085]
                                                 [--push 20 0] [--on-path]
                                                 [--robot-name planar4_arm --grid 30 --degree 7]

The strong task (6 kg) from hanging to ``--target`` (default (0, 0.84) m: the upright target
pulled 2 cm inside the reach, since at full reach the only end pose is the extended, singular,
arm and no margin can be kept), planned with each ``--margins`` value (0: off, the default
plan), then run closed loop on the simulated SEA arm (``sea_driver_sim.sim.SeaArmSim``, 6 kg)
with the TV-LQR tracker (``purpose_control.tracker``, the lockstep loop of
``purpose_control.evaluation.run``): 1 s into the hold after the plan, a push ``--push`` N on the
EE (default 20 N sideways, +x, in the world frame) for 0.2 s; then 3 s more of holding.

Per plan: its duration, objective, peak planned torque and smallest singular value of J at the
end pose; per run: the largest EE deviation from where the EE was before the push, the time
from the push's start until the EE stays within 1 mm / 1 cm of that position, and the peak
commanded torque per joint over the push and recovery.

``--robot-name`` (a shipped robot, ``purpose_robot/robots/``): the planner, the tracker
(``UrdfArm``, the reference arm's LQR weights sized to its joints: 2e5 / 2e2 on joints 1-2, 1e5 /
1e2 on the others) and the simulator (``SimConfig(model=...)``) all from that robot's files; its
target and push in its task space (2 numbers planar, 3 spatial).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from purpose_control.reference import Reference, UrdfArm  # noqa: E402
from purpose_control.tracker import Tracker, TrackerOptions, prepare  # noqa: E402
from purpose_control.tvlqr import LqrOptions  # noqa: E402
from purpose_planner.arm import default_grid, planner_model, planner_robot, task_dims  # noqa: E402
from purpose_planner.errors import PlanningError  # noqa: E402
from purpose_planner.planner import Planner, PlanRequest  # noqa: E402
from purpose_robot.robot_files import ROBOTS_DIR, RobotModel, shipped_robot  # noqa: E402
from sea_driver_sim.sim import SeaArmSim, SimConfig  # noqa: E402

PUSH_AT_S = 1.0         # into the hold after the plan
PUSH_DURATION_S = 0.2
AFTER_S = 3.0           # holding after the push


def sigma_min(planner: Planner, q: np.ndarray) -> float:
    """Smallest singular value of the position Jacobian at q (numpy SVD of the planner's model)."""
    return float(np.linalg.svd(np.asarray(planner_model(planner.robot).jac(q)), compute_uv=False)[-1])


def tracker_options(model: RobotModel | None, payload_kg: float) -> TrackerOptions:
    """The reference arm's tracker (model None), or one from a robot's files with the reference
    weights sized to its joints."""
    if model is None:
        return TrackerOptions(payload_kg=payload_kg)
    n = model.n_joints
    lqr = LqrOptions(q_position=tuple([2e5] * 2 + [1e5] * (n - 2)), q_velocity=tuple([2e2] * 2 + [1e2] * (n - 2)),
                     r_torque=(1.0,) * n)
    return TrackerOptions(payload_kg=payload_kg, robot=UrdfArm(model), lqr=lqr)


def push_run(plan: object, push_n: tuple[float, ...], planner: Planner,
             model: RobotModel | None) -> dict[str, float | np.ndarray]:
    """Execute ``plan`` on the SEA simulator, hold, push; the push's figures."""
    ref = Reference.from_plan(plan)
    opts = tracker_options(model, plan.payload_kg)  # type: ignore[attr-defined]
    prepared = prepare(ref, opts, traj_id=1)
    fk = planner_model(planner.robot).fk
    nj = planner.robot.n_joints
    dt = opts.lqr.dt_s
    t_push = prepared.duration_s + PUSH_AT_S
    n = int(round((t_push + PUSH_DURATION_S + AFTER_S) / dt))
    pipeline = [np.zeros(nj)] * opts.command_delay_ticks
    config = SimConfig(payload_kg=plan.payload_kg, q0_rad=tuple(plan.q[0]), model=model)  # type: ignore[attr-defined]
    with SeaArmSim(config) as sim:
        tracker = Tracker(opts)
        m = sim.measure()
        tracker.tick(m.t_s, m.q_rad, m.qd_rad_s)
        t0 = m.t_s
        tracker.activate(prepared, t0)
        ts, ee, tau = np.empty(n), np.empty((n, len(push_n))), np.empty((n, nj))
        pushed = False
        for i in range(n):
            cmd = tracker.tick(m.t_s, m.q_rad, m.qd_rad_s)
            assert cmd.tau_nm is not None, tracker.reason
            ts[i] = m.t_s - t0
            ee[i] = np.asarray(fk(m.q_rad)).ravel()
            tau[i] = cmd.tau_nm
            if not pushed and ts[i] >= t_push:
                sim.set_external_force(push_n, duration_s=PUSH_DURATION_S)
                pushed = True
            pipeline.append(cmd.tau_nm.copy())
            sim.step(pipeline.pop(0))
            m = sim.measure()
    before = (ts >= t_push - 0.2) & (ts < t_push)
    after = ts >= t_push
    p_rest = ee[before].mean(axis=0)
    dev = np.linalg.norm(ee[after] - p_rest, axis=1)
    t_after = ts[after] - t_push

    def settle(tol: float) -> float:
        out = np.nonzero(dev > tol)[0]
        if len(out) == 0:
            return 0.0
        if out[-1] == len(dev) - 1:
            return float("inf")
        return float(t_after[out[-1] + 1])

    return {"max_dev_m": float(dev.max()), "settle_1mm_s": settle(1e-3), "settle_1cm_s": settle(1e-2),
            "peak_tau_nm": np.abs(tau[after]).max(axis=0), "pre_push_drift_m": float(np.ptp(ee[before], axis=0).max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot-name", default="reference_arm",
                    choices=sorted(p.name.removesuffix(".urdf") for p in ROBOTS_DIR.glob("*.urdf")),
                    help="a shipped robot (default the reference arm)")
    ap.add_argument("--target", type=float, nargs="+", default=None, metavar="X",
                    help="EE target, m (default (0, 0.84) on the reference arm, the robot's default otherwise)")
    ap.add_argument("--margins", type=float, nargs="+", default=(0.0, 0.085),
                    help="smallest singular value of J kept at the end pose, m (0: off)")
    ap.add_argument("--push", type=float, nargs="+", default=None, metavar="F",
                    help="push on the EE, N, world frame (default 20 N along +x)")
    ap.add_argument("--on-path", action="store_true", help="keep the margin at every knot, not only the end")
    ap.add_argument("--grid", type=int, default=None, help="collocation intervals (default: the CLI's for the robot)")
    ap.add_argument("--degree", type=int, default=None, help="collocation degree (default: the planner's)")
    ap.add_argument("--no-sim", action="store_true", help="the planning side only (no closed-loop push)")
    args = ap.parse_args()
    reference = args.robot_name == "reference_arm"
    model = None if reference else shipped_robot(args.robot_name)
    planner = Planner() if reference else Planner(robot=planner_robot(model))
    D = task_dims(planner.robot)
    target = tuple(args.target) if args.target is not None else ((0.0, 0.84) if reference else None)
    push = tuple(args.push) if args.push is not None else (20.0,) + (0.0,) * (D - 1)
    grid = args.grid or (20 if reference else default_grid(planner.robot))
    print(f"# bench_force_margin  {time.strftime('%Y-%m-%d %H:%M')}  {platform.machine()}, "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    print(f"{args.robot_name}: strong, target {target or 'default'} m, grid {grid}, degree {args.degree or 'default'}; "
          f"push {push} N for {PUSH_DURATION_S} s {PUSH_AT_S} s into the hold; SEA simulator, TV-LQR tracker\n")
    joints = "/".join(f"j{i + 1}" for i in range(planner.robot.n_joints))
    print(f"| margin [m] | plan | duration [s] | objective | peak planned torque {joints} [Nm] | "
          f"sigma_min(J) end [m] | end pose q [rad] | max EE deviation [mm] | back within 1 mm [s] | "
          f"within 1 cm [s] | peak torque, push {joints} [Nm] | solve [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for margin in args.margins:
        req = PlanRequest(task="strong", target_m=target, grid=grid, degree=args.degree,
                          force_margin_m=margin if margin > 0 else None,
                          force_margin_on_path=bool(args.on_path and margin > 0))
        try:
            plan = planner.plan(req)
        except PlanningError as exc:
            print(f"| {margin:g} | refused: {exc} |", flush=True)
            continue
        obj = next((p["objective"] for p in reversed(plan.passes) if p["success"]), float("nan"))
        peak = " / ".join(f"{v:.1f}" for v in plan.metrics.get("peak_abs_torque_nm", [np.nan] * 3))
        name = "off" if margin <= 0 else (f"{margin:g}" + (" path" if args.on_path else ""))
        row = (f"| {name} | {plan.status} | {plan.duration_s:.3f} | {obj:.1f} | {peak} | "
               f"{sigma_min(planner, plan.q[-1]):.4f} | {np.array2string(plan.q[-1], precision=2)} |")
        if not plan.ok or args.no_sim:
            print(row + " - | - | - | - | " + f"{plan.solve_time_s:.2f} |", flush=True)
            continue
        r = push_run(plan, push, planner, model)
        ptau = " / ".join(f"{v:.1f}" for v in r["peak_tau_nm"])  # type: ignore[union-attr]
        print(row + f" {1000 * r['max_dev_m']:.1f} | {r['settle_1mm_s']:.3f} | {r['settle_1cm_s']:.3f} | "
              f"{ptau} | {plan.solve_time_s:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
