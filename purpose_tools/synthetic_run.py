"""A stand-in recording for trying analyze_bag.py without the running graph (docs and checks only).

Plans a reference task with ``purpose_planner``, "executes" it on the rigid CasADi model (RK4,
1 ms) under feedforward + joint PD, with the measured torque lagging the command through a
first-order torque loop (``TORQUE_LAG_S``), and writes what the graph would record: request,
trajectory, tracker status, joint states and torque commands. This is NOT the SEA simulator or
the TV-LQR tracker; it only gives the analysis realistic data.

    python -m purpose_tools.synthetic_run --task fast --out /tmp/fast_bag
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from purpose_planner.planner import Planner
from purpose_planner.tasks import PlannerOptions, PlanRequest
from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.model import arm_model, rk4_step

DT_S = 1e-3
KP_NM_RAD = np.array([400.0, 300.0, 150.0])
KD_NMS_RAD = np.array([40.0, 30.0, 15.0])
TORQUE_LAG_S = 0.005  # first-order lag of the measured (spring) torque behind the command
PRE_S, POST_S = 0.3, 0.7  # recorded before the start and after the plan's end
T0_NS = 1_800_000_000_000_000_000
TS = get_typestore(Stores.ROS2_JAZZY)


def _stamp(t_ns: int) -> Any:
    return TS.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="fast", choices=["strong", "fast", "blend"])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    req = PlanRequest(task=args.task)
    plan = Planner(options=PlannerOptions(passes=("ipopt",))).plan(req)
    if not plan.ok and (plan.status != "limit_violation" or len(plan.t) < 2):
        print(f"error: planning failed: {plan.status}: {plan.message}", file=sys.stderr)
        return 1
    if not plan.ok:
        print(f"warning: using the plan anyway: {plan.status}: {plan.message}")
    dense = plan.dense(DT_S)
    model = arm_model()
    payload = req.payload
    u_max = REFERENCE_ROBOT.u_max

    H = TS.types["std_msgs/msg/Header"]
    JS = TS.types["sensor_msgs/msg/JointState"]
    JT = TS.types["trajectory_msgs/msg/JointTrajectory"]
    JTP = TS.types["trajectory_msgs/msg/JointTrajectoryPoint"]
    Dur = TS.types["builtin_interfaces/msg/Duration"]
    Str = TS.types["std_msgs/msg/String"]
    names = ["joint1", "joint2", "joint3"]
    writer = Writer(args.out, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {
        t: writer.add_connection(t, ty, typestore=TS)
        for t, ty in (
            ("/planner/request", "std_msgs/msg/String"),
            ("/planner/trajectory", "trajectory_msgs/msg/JointTrajectory"),
            ("/tracker/status", "std_msgs/msg/String"),
            ("/joint_states", "sensor_msgs/msg/JointState"),
            ("/sea/torque_command", "sensor_msgs/msg/JointState"),
        )
    }

    def put(topic: str, t_ns: int, msg: Any) -> None:
        writer.write(conns[topic], t_ns + 400_000, TS.serialize_cdr(msg, msg.__msgtype__))  # 0.4 ms latency

    put(
        "/planner/request",
        T0_NS - 500_000_000,
        Str(data=json.dumps({"request_id": "demo", "task": args.task})),
    )
    points = [
        JTP(
            positions=dense["q"][k],
            velocities=dense["qd"][k],
            accelerations=dense["qdd"][k],
            effort=dense["u"][k],
            time_from_start=Dur(sec=int(t // 1), nanosec=int(round((t % 1) * 1e9)) % 10**9),
        )
        for k, t in enumerate(dense["t"])
    ]
    put(
        "/planner/trajectory",
        T0_NS - 300_000_000,
        JT(header=H(stamp=_stamp(0), frame_id=""), joint_names=names, points=points),
    )
    q, qd = dense["q"][0].copy(), np.zeros(3)
    tau_meas = np.asarray(model.gravity(q, payload)).ravel()
    n_plan = len(dense["t"])
    state = "idle"
    for k in range(-int(PRE_S / DT_S), n_plan + int(POST_S / DT_S)):
        t_ns = T0_NS + k * 1_000_000
        i = int(np.clip(k, 0, n_plan - 1))
        q_ref, qd_ref = dense["q"][i], (dense["qd"][i] if 0 <= k < n_plan else np.zeros(3))
        u_ff = dense["u"][i] if 0 <= k < n_plan else np.asarray(model.gravity(q_ref, payload)).ravel()
        u = np.clip(u_ff + KP_NM_RAD * (q_ref - q) + KD_NMS_RAD * (qd_ref - qd), -u_max, u_max)
        new_state = "executing" if 0 <= k < n_plan else ("idle" if k < 0 else "holding")
        if new_state != state or k % 20 == 0:
            state = new_state
            put("/tracker/status", t_ns, Str(data=json.dumps({"state": state})))
        none = np.zeros(0)
        for topic, pos, vel, eff in (("/joint_states", q, qd, tau_meas), ("/sea/torque_command", none, none, u)):
            put(topic, t_ns, JS(header=H(stamp=_stamp(t_ns), frame_id=""), name=names,
                                position=pos.copy(), velocity=vel.copy(), effort=eff.copy()))
        tau_meas = tau_meas + DT_S / TORQUE_LAG_S * (u - tau_meas)
        q, qd = rk4_step(model, q, qd, tau_meas, payload, DT_S)
    writer.close()
    print(f"wrote {args.out}: {args.task} plan {plan.duration_s:.3f} s, {n_plan} points")
    return 0


if __name__ == "__main__":
    sys.exit(main())
