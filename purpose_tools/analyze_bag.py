"""The paper's Figs. 5-7 and metrics from a recording: planned trajectory against the robot.

Usage (from the repo root)::

    python scripts/analyze_bag.py BAG [--plot out.png] [--json out.json] [--plan-index -1]
    python scripts/analyze_bag.py BAG --robot ARM.urdf --actuators ARM.yaml   # another robot's run

Reads (rosbags, no ROS runtime needed):

* ``/planner/trajectory`` (``trajectory_msgs/JointTrajectory``): the plan; positions,
  velocities and ``effort`` = feedforward torque; the last one in the bag by default;
* ``/joint_states``: measured angles, speeds and spring torque (``effort``), timed by
  ``header.stamp`` (by the bag time when unstamped);
* ``/sea/torque_command``: the commanded torque (optional);
* ``/tracker/status`` (JSON): execution start = first ``"state": "executing"`` after the plan
  was received: its ``stamp_s - trajectory.t_s`` (the tracker's own statement), or if it lacks
  them, the stamp of the last joint state received before it; without such a status, the first
  torque command after the plan; without that, the plan's receive time;
* ``/planner/request`` (JSON, optional): the task name;
* ``/clock`` (optional, simulated time): maps bag times of unstamped messages to ROS time when
  the joint states are unstamped (normally the last joint state's stamp is used, see
  ``_event_clock``).

Prints the metrics of ``purpose_tools.bag_analysis.compute_metrics``; ``--plot`` draws planned vs measured
joint angles, speeds and torques (feedforward, commanded, measured) per joint, the EE speed and
the EE path; ``--json`` writes the metrics; ``--robot`` / ``--actuators`` (or ``--robot-name``,
as run_stack's): the robot of the run (joint names from its URDF, its forward kinematics, its
actuators; a spatial arm's EE path in 3-D, drawn as x-z); a bag whose plan names other joints
than the reference arm's is refused without them; ``--report`` (by default ``report.html`` next to the
``--plot`` figure) writes one HTML page with the summary table and the figure (``purpose_tools.report``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import ReaderError
from rosbags.typesys import Stores, get_typestore

from purpose_robot.description import REFERENCE_ROBOT
from purpose_robot.envelope import link_torque_interval, motor_torque_limits
from purpose_robot.model import arm_model
from purpose_tools import bag_analysis as ba
from purpose_tools import report
from purpose_viz import bag as viz_bag

TOPIC_PLAN = "/planner/trajectory"
TOPIC_STATES = "/joint_states"
TOPIC_COMMAND = "/sea/torque_command"
TOPIC_STATUS = "/tracker/status"
TOPIC_REQUEST = "/planner/request"
TOPIC_CLOCK = "/clock"
JOINT_NAMES = [f"joint{i + 1}" for i in range(3)]
PLOT_PRE_S = 0.2  # plot this long before the start ...
PLOT_POST_S = 0.5  # ... and after the plan's end
PRE_READ_S = 1.0  # streams are read from this long before the plan arrived ...
ANALYSIS_POST_S = 1.5  # ... until this long after the plan's end (the hold; "final" EE error is here)


@dataclass
class _Raw:
    plans: list[tuple[int, Any]] = field(default_factory=list)  # (bag time ns, msg)
    states: list[tuple[int, Any]] = field(default_factory=list)
    commands: list[tuple[int, Any]] = field(default_factory=list)
    status: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    requests: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    clock: list[tuple[int, int]] = field(default_factory=list)  # (bag time ns, ROS time ns)


def _json(data: str) -> dict[str, Any]:
    try:
        value = json.loads(data)
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _plan_duration_ns(plan: Any) -> int:
    if not plan.points:
        return 0
    d = plan.points[-1].time_from_start
    return int(d.sec) * 1_000_000_000 + int(d.nanosec)


def read_bag(path: Path, plan_index: int = -1) -> _Raw:
    """Deserialise what the analysis of plan ``plan_index`` needs.

    Two passes: the small topics first (plans, status, requests); then the 1 kHz streams only
    from ``PRE_READ_S`` before the chosen plan arrived until their stamps pass the plan's end by
    ``ANALYSIS_POST_S`` (a whole session's bag holds minutes of streams before and after).

    Raises:
        ba.AnalysisError: not a readable bag, or no plan in it.
    """
    raw = _Raw()
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:

            def conns(topics: set[str]) -> list[Any]:
                return [c for c in reader.connections if c.topic in topics]

            if sum(c.msgcount for c in conns({TOPIC_PLAN})) == 0:
                raise ba.AnalysisError(f"no {TOPIC_PLAN} message in the bag")
            for conn, t_ns, data in reader.messages(
                connections=conns({TOPIC_PLAN, TOPIC_STATUS, TOPIC_REQUEST})
            ):
                msg: Any = reader.deserialize(data, conn.msgtype)
                if conn.topic == TOPIC_PLAN:
                    raw.plans.append((t_ns, msg))
                elif conn.topic == TOPIC_STATUS:
                    raw.status.append((t_ns, _json(msg.data)))
                else:
                    raw.requests.append((t_ns, _json(msg.data)))
            try:
                plan_bag_ns, plan = raw.plans[plan_index]
            except IndexError as exc:
                raise ba.AnalysisError(
                    f"--plan-index {plan_index}: the bag has {len(raw.plans)} plans"
                ) from exc
            anchor_ns = next(
                (t for t, st in raw.status if st.get("state") == "executing" and t >= plan_bag_ns),
                plan_bag_ns,
            )
            tail_ns = _plan_duration_ns(plan) + int(ANALYSIS_POST_S * 1e9)
            stamp_at_anchor: int | None = None
            start = max(reader.start_time, plan_bag_ns - int(PRE_READ_S * 1e9))
            streams = conns({TOPIC_STATES, TOPIC_COMMAND, TOPIC_CLOCK})
            for conn, t_ns, data in reader.messages(connections=streams, start=start):
                msg = reader.deserialize(data, conn.msgtype)
                if conn.topic == TOPIC_STATES:
                    stamp = _stamp_ns(msg.header.stamp)
                    if t_ns <= anchor_ns or stamp_at_anchor is None:
                        stamp_at_anchor = stamp  # the last state before the start (or the first after)
                    elif 0 < stamp_at_anchor + tail_ns < stamp:
                        break  # past the plan's end + ANALYSIS_POST_S
                    raw.states.append((t_ns, msg))
                elif conn.topic == TOPIC_COMMAND:
                    raw.commands.append((t_ns, msg))
                else:
                    raw.clock.append((t_ns, _stamp_ns(msg.clock)))
    except (AnyReaderError, ReaderError, OSError) as exc:
        raise ba.AnalysisError(f"cannot read bag {path}: {exc}") from exc
    return raw


@dataclass(frozen=True)
class Arm:
    """The robot a bag is analysed for: the reference arm (default) or one from its files.

    Attributes:
        joint_names: the order of the columns (the URDF's, base to tip).
        model: forward kinematics and EE velocity (``fk``, ``ee_velocity`` CasADi functions: the
            reference arm's hand model or the robot's URDF dynamics).
        actuators: one per joint (the torque-speed plane); qd_max, u_max: the planning caps.
        spatial: the EE is 3-D (x, y, z) instead of planar (x, y).
        name: for the figure's title.
    """

    joint_names: tuple[str, ...]
    model: Any
    actuators: tuple[Any, ...]
    qd_max: tuple[float, ...]
    u_max: tuple[float, ...]
    spatial: bool = False
    name: str = "reference arm"

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)


def reference_arm() -> Arm:
    """The reference arm: its hand model, names, actuators."""
    r = REFERENCE_ROBOT
    return Arm(tuple(JOINT_NAMES), arm_model(), tuple(r.actuators), tuple(float(v) for v in r.qd_max),
               tuple(float(v) for v in r.u_max))


def robot_arm(model: Any) -> Arm:
    """The robot of a ``purpose_robot.robot_files.RobotModel`` (its URDF dynamics)."""
    return Arm(tuple(model.joint_names), model.dynamics(), tuple(model.actuators),
               tuple(float(v) for v in model.qd_max_rad_s), tuple(float(v) for v in model.u_max_nm),
               spatial=model.planar is None, name=model.name)


def _order(names: list[str], ref: list[str] | tuple[str, ...]) -> list[int]:
    """Indices that put ``names`` in ``ref`` order (identity if names are missing or different)."""
    if len(names) >= len(ref) and all(n in names for n in ref):
        return [names.index(n) for n in ref]
    return list(range(len(ref)))


def _joint_series(msgs: list[tuple[int, Any]], to_ros_ns: Any, attr: str,
                  joint_names: list[str] | tuple[str, ...] = tuple(JOINT_NAMES)) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns (k,) int64, values (k, n)) of one JointState field in ``joint_names`` order; rows
    without n values are dropped.

    Times stay integer nanoseconds: a float in seconds since the epoch resolves only 0.24 us.
    """
    n = len(joint_names)
    ts, rows = [], []
    for t_bag, m in msgs:
        values = np.asarray(getattr(m, attr), dtype=float)
        if len(values) < n:
            continue
        idx = _order(list(m.name), joint_names)
        stamp = _stamp_ns(m.header.stamp)
        ts.append(stamp if stamp > 0 else to_ros_ns(t_bag))
        rows.append(values[idx])
    return np.asarray(ts, dtype=np.int64), np.asarray(rows, dtype=float).reshape(-1, n)


def _event_clock(raw: _Raw) -> Callable[[int], int]:
    """Map a bag (receive) time to the joint states' stamp clock, for unstamped events.

    An event received at bag time t gets the stamp of the last joint state received before it:
    that is the state the tracker held when it acted (it starts a plan at the latest state's
    stamp), so this is exact to one 1 ms tick in real and in simulated time. Without stamped
    joint states, ``/clock`` is interpolated; without that, the bag time is used as is.
    """
    stamped = [(t, _stamp_ns(m.header.stamp)) for t, m in raw.states if _stamp_ns(m.header.stamp) > 0]
    if stamped:
        pairs = np.asarray(sorted(stamped), dtype=np.int64)

        def from_states(t_bag: int) -> int:
            i = int(np.searchsorted(pairs[:, 0], t_bag, side="right")) - 1
            return int(pairs[max(i, 0), 1])

        return from_states
    if raw.clock:
        clock = np.asarray(raw.clock, dtype=np.int64)
        origin_bag, origin_ros = int(clock[0, 0]), int(clock[0, 1])

        def from_clock(t_bag: int) -> int:
            return origin_ros + int(
                round(
                    float(np.interp(t_bag - origin_bag, clock[:, 0] - origin_bag, clock[:, 1] - origin_ros))
                )
            )

        return from_clock
    return int


def _declared_start_ns(status: dict[str, Any]) -> int | None:
    """Execution start the tracker's status states: ``stamp_s - trajectory.t_s`` (both on the
    joint states' clock, msgs_json/tracker_status.schema.json), or None if it lacks them."""
    stamp, traj = status.get("stamp_s"), status.get("trajectory")
    t_in = traj.get("t_s") if isinstance(traj, dict) else None
    if isinstance(stamp, int | float) and isinstance(t_in, int | float) and stamp > 0:
        return int(round((stamp - t_in) * 1e9))
    return None


def build_recording(raw: _Raw, plan_index: int = -1,
                    joint_names: list[str] | tuple[str, ...] = tuple(JOINT_NAMES)) -> ba.Recording:
    """Pick the plan, find its execution start and cut the series (columns in ``joint_names``
    order: the robot's).

    Raises:
        ba.AnalysisError: no plan or no joint states in the bag, or a plan of other joints.
    """
    if not raw.plans:
        raise ba.AnalysisError(f"no {TOPIC_PLAN} message in the bag")
    if not raw.states:
        raise ba.AnalysisError(f"no {TOPIC_STATES} message in the bag")
    try:
        plan_bag_ns, plan = raw.plans[plan_index]
    except IndexError as exc:
        raise ba.AnalysisError(f"--plan-index {plan_index}: the bag has {len(raw.plans)} plans") from exc

    to_ros_ns = _event_clock(raw)
    next_plan_ns = next((t for t, _ in raw.plans if t > plan_bag_ns), None)
    executing = [
        t
        for t, s in raw.status
        if s.get("state") == "executing" and t >= plan_bag_ns and (next_plan_ns is None or t < next_plan_ns)
    ]
    if executing:
        first = next(s for t, s in raw.status if t == executing[0] and s.get("state") == "executing")
        declared = _declared_start_ns(first)
        if declared is not None:
            start_ns, source = declared, "tracker_status.stamp_s-trajectory.t_s"
        else:
            start_ns, source = to_ros_ns(executing[0]), "tracker_status"
        after = [
            (t, s) for t, s in raw.status if t > executing[0] and s.get("state") not in (None, "executing")
        ]
        if after:
            t_end, st_end = after[0]
            stamp_end = st_end.get("stamp_s")
            end_ns = int(round(stamp_end * 1e9)) if isinstance(stamp_end, int | float) else to_ros_ns(t_end)
            executing_s = (end_ns - start_ns) / 1e9
        else:
            executing_s = float("nan")
    else:
        executing_s = float("nan")
        cmd_after = [m for t, m in raw.commands if t >= plan_bag_ns]
        if cmd_after:
            stamp = _stamp_ns(cmd_after[0].header.stamp)
            t_first = next(t for t, _ in raw.commands if t >= plan_bag_ns)
            start_ns, source = (stamp if stamp > 0 else to_ros_ns(t_first)), "first_torque_command"
        elif _stamp_ns(plan.header.stamp) > 0:
            start_ns, source = _stamp_ns(plan.header.stamp), "plan_header_stamp"
        else:
            start_ns, source = to_ros_ns(plan_bag_ns), "plan_receive_time"

    names = list(plan.joint_names)
    if names and (len(names) != len(joint_names) or set(names) != set(joint_names)):
        raise ba.AnalysisError(f"the plan's joints {names} are not the robot's {list(joint_names)}: give the run's "
                               "robot (--robot ARM.urdf --actuators ARM.yaml, or --robot-name)")
    nj = len(joint_names)
    idx = _order(names, joint_names)
    pts = plan.points

    def col(attr: str) -> np.ndarray:
        rows = [np.asarray(getattr(p, attr), dtype=float) for p in pts]
        if not rows or any(len(r) < nj for r in rows):
            return np.full((len(pts), nj), np.nan) if attr != "effort" else np.zeros((len(pts), nj))
        return np.asarray(rows)[:, idx]

    plan_t = np.asarray([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in pts])
    meas_t, meas_q = _joint_series(raw.states, to_ros_ns, "position", joint_names)
    _, meas_qd = _joint_series(raw.states, to_ros_ns, "velocity", joint_names)
    _, meas_tau = _joint_series(raw.states, to_ros_ns, "effort", joint_names)
    n = min(len(meas_t), len(meas_q), len(meas_qd), len(meas_tau))
    start_ns = int(start_ns)
    cmd_t, cmd_tau = _joint_series(raw.commands, to_ros_ns, "effort", joint_names)
    task = next((str(r.get("task", "")) for t, r in reversed(raw.requests) if t <= plan_bag_ns), "")
    return ba.Recording(
        plan_t_s=plan_t,
        plan_q=col("positions"),
        plan_qd=col("velocities"),
        plan_tau_ff=col("effort"),
        t_start_s=0.0,
        start_source=source,
        t_origin_ns=start_ns,
        meas_t_s=(meas_t[:n] - start_ns) / 1e9,
        meas_q=meas_q[:n],
        meas_qd=meas_qd[:n],
        meas_tau=meas_tau[:n],
        cmd_t_s=(cmd_t - start_ns) / 1e9,
        cmd_tau=cmd_tau,
        executing_s=executing_s,
        task=task,
    )


def plot(rec: ba.Recording, metrics: dict[str, Any], out: Path, arm: Arm | None = None) -> None:
    """Figs. 5-7 style: per joint angle, speed, torque; EE speed and EE path; each joint on the
    torque-speed plane inside its actuator envelope (``arm``: the robot, default the reference
    arm; one column per joint, a spatial arm's EE path as x-z)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arm = reference_arm() if arm is None else arm
    model = arm.model
    nj = arm.n_joints
    T = rec.duration_s
    t_plan = rec.plan_t_s - rec.plan_t_s[0]
    t_meas = rec.meas_t_s - rec.t_start_s
    t_cmd = rec.cmd_t_s - rec.t_start_s
    show = ba._window(t_meas, -PLOT_PRE_S, T + PLOT_POST_S)
    show_cmd = ba._window(t_cmd, -PLOT_PRE_S, T + PLOT_POST_S)
    u_max = arm.u_max
    cols = max(nj, 3)

    fig = plt.figure(figsize=(5 * cols, 17), constrained_layout=True)
    grid = fig.add_gridspec(5, cols)
    rows = (("angle", "rad", rec.plan_q, rec.meas_q), ("speed", "rad/s", rec.plan_qd, rec.meas_qd))
    for r, (what, unit, planned, measured) in enumerate(rows):
        for j in range(nj):
            ax = fig.add_subplot(grid[r, j])
            ax.plot(t_plan, planned[:, j], "k--", lw=1.6, label="planned")
            ax.plot(t_meas[show], measured[show, j], "C0", lw=1.2, label="measured")
            ax.set_title(f"joint {j + 1} {what}")
            ax.set_ylabel(f"{what} [{unit}]")
            ax.set_xlabel("time from execution start [s]")
            ax.axvline(T, color="0.6", lw=0.8, ls=":")
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=8)
    for j in range(nj):
        ax = fig.add_subplot(grid[2, j])
        ax.plot(t_plan, rec.plan_tau_ff[:, j], "k--", lw=1.6, label="feedforward (plan)")
        if len(rec.cmd_t_s):
            ax.plot(t_cmd[show_cmd], rec.cmd_tau[show_cmd, j], "C1", lw=1.0, label="commanded")
        ax.plot(t_meas[show], rec.meas_tau[show, j], "C0", lw=1.0, label="measured (spring)")
        lo, hi = ax.get_ylim()
        if max(abs(lo), abs(hi)) > 0.5 * u_max[j]:  # show the limit only when the torque comes near it
            for sign in (-1, 1):
                ax.axhline(sign * u_max[j], color="C3", lw=0.8, ls=":", label="limit" if sign > 0 else None)
        ax.set_title(f"joint {j + 1} torque")
        ax.set_ylabel("torque [Nm]")
        ax.set_xlabel("time from execution start [s]")
        ax.axvline(T, color="0.6", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)

    ax = fig.add_subplot(grid[3, :cols - 1])
    v_plan = np.linalg.norm(ba.ee_velocities(model, rec.plan_q, rec.plan_qd), axis=1)
    v_meas = np.linalg.norm(ba.ee_velocities(model, rec.meas_q[show], rec.meas_qd[show]), axis=1)
    ax.plot(t_plan, v_plan, "k--", lw=1.6, label="planned")
    ax.plot(t_meas[show], v_meas, "C0", lw=1.2, label="measured")
    ax.set_title("end-effector speed |J(q) qdot|")
    ax.set_ylabel("EE speed [m/s]")
    ax.set_xlabel("time from execution start [s]")
    ax.axvline(T, color="0.6", lw=0.8, ls=":", label="plan end")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)

    ax = fig.add_subplot(grid[3, cols - 1])
    p_plan = ba.ee_positions(model, rec.plan_q)
    p_meas = ba.ee_positions(model, rec.meas_q[show])
    up = 2 if arm.spatial else 1  # (a spatial arm: the x-z plane, z up)
    ax.plot(p_plan[:, 0], p_plan[:, up], "k--", lw=1.6, label="planned")
    ax.plot(p_meas[:, 0], p_meas[:, up], "C0", lw=1.2, label="measured")
    ax.plot(p_plan[0, 0], p_plan[0, up], "ko", ms=5, label="start")
    ax.plot(p_plan[-1, 0], p_plan[-1, up], "k*", ms=10, label="plan end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("end-effector path" + (" (x-z)" if arm.spatial else ""))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]" if arm.spatial else "y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)

    # The torque-speed plane (issue 13): the drive's motor-torque limits and the link torque the
    # envelope leaves at steady speed (purpose_robot.envelope, the planner's and tracker's
    # model), the planned feedforward and the measured spring torque over the run.
    for j, act in enumerate(arm.actuators):
        ax = fig.add_subplot(grid[4, j])
        span = 1.15 * max(float(arm.qd_max[j]), float(np.abs(rec.meas_qd[show, j]).max(initial=0.0)))
        ws = np.linspace(-span, span, 301)
        env_lo, env_hi = link_torque_interval(act, ws)
        m_lo, m_hi = motor_torque_limits(act, ws)
        ax.fill_between(ws, env_lo, env_hi, color="0.85", label="envelope (link torque, steady speed)")
        ax.plot(ws, m_hi, "k-", lw=1.0, label="drive limit (motor torque)")
        ax.plot(ws, m_lo, "k-", lw=1.0)
        ax.plot(rec.plan_qd[:, j], rec.plan_tau_ff[:, j], "k--", lw=1.4, label="planned")
        ax.plot(rec.meas_qd[show, j], rec.meas_tau[show, j], "C3", lw=0.8, alpha=0.8, label="measured (spring)")
        ax.set_xlim(-span, span)
        ax.set_ylim(-1.1 * act.peak_torque_nm, 1.1 * act.peak_torque_nm)
        ax.set_title(f"joint {j + 1} on the torque-speed plane")
        ax.set_xlabel("joint speed [rad/s]")
        ax.set_ylabel("torque [Nm]")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=7)

    ff = metrics["torque_feedforward"]
    fig.suptitle(
        ("" if arm.name == "reference arm" else f"{arm.name}, ")
        + f"task {rec.task or '?'}: planned {T:.2f} s, peak feedforward "
        f"{max(ff['peak_abs_nm']):.1f} Nm, RMS {ff['rms_all_nm']:.1f} Nm; tracking RMS "
        f"{max(metrics['tracking_rms_rad']):.4f} rad (worst joint); "
        f"final EE error {1000 * metrics['ee_error_final_m']:.1f} mm; "
        f"max EE speed {metrics['ee_speed_max_measured_m_s'] or float('nan'):.2f} m/s",
        fontsize=12,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="analyze_bag.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--plot", type=Path, default=None, help="write the figure here (PNG)")
    parser.add_argument("--json", type=Path, default=None, help="write the metrics here")
    parser.add_argument(
        "--report", type=Path, default=None,
        help="write the HTML report (summary table and figure) here; default with --plot: "
        f"{report.REPORT_NAME} next to the figure; without --plot the figure is drawn next to the report",
    )
    parser.add_argument("--no-report", action="store_true", help="no HTML report")
    parser.add_argument(
        "--add-markers", type=Path, default=None, metavar="DST",
        help="also write a copy of the bag with the arm, ellipse and plan markers added (purpose_viz.bag; "
        "opens in Foxglove with purpose_viz/layouts/purpose.foxglove-layout.json)",
    )
    parser.add_argument(
        "--plan-index", type=int, default=-1, help="which /planner/trajectory message (default: the last)"
    )
    parser.add_argument("--robot", type=Path, metavar="ARM.urdf", help="the run's robot: its URDF, with --actuators "
                        "(default: the reference arm)")
    parser.add_argument("--actuators", type=Path, metavar="ARM.yaml", help="the run's robot: its actuator file")
    parser.add_argument("--robot-name", default=None, help="a shipped robot (purpose_robot/robots: planar4_arm, panda, "
                        "reference_arm) instead of --robot / --actuators")
    parser.add_argument(
        "--settle-tol",
        type=float,
        default=ba.SETTLE_TOL_RAD,
        help="settling tolerance per joint, rad (default %(default)s)",
    )
    args = parser.parse_args(argv)
    try:
        arm = _arm_of(args)
    except ValueError as exc:
        print(f"analyze_bag.py: bad robot: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    try:
        raw = read_bag(args.bag, args.plan_index)
        rec = build_recording(raw, args.plan_index, arm.joint_names)
        metrics = ba.compute_metrics(rec, arm.model, settle_tol_rad=args.settle_tol)
    except ba.AnalysisError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if arm.name != "reference arm":
        metrics["robot"] = arm.name
        metrics["joint_names"] = list(arm.joint_names)
    metrics["n_plans_in_bag"] = len(raw.plans)
    print(ba.format_metrics(metrics))
    page = None if args.no_report else args.report
    if page is None and args.plot and not args.no_report:
        page = args.plot.parent / report.REPORT_NAME
    figure = args.plot if args.plot or page is None else page.parent / "analysis.png"
    try:
        if args.json:
            args.json.write_text(json.dumps(metrics, indent=2) + "\n")
        if figure:
            if arm.name == "reference arm":
                plot(rec, metrics, figure)
            else:
                plot(rec, metrics, figure, arm)
            print(f"figure: {figure}")
        if page is not None:
            report.write_report(page, metrics, [figure] if figure else [], source=str(args.bag),
                                text_summary=ba.format_metrics(metrics))
            print(f"report: {page}")
        if args.add_markers is not None:
            robot = viz_bag.robot_of(urdf=args.robot, actuators=args.actuators, robot_name=args.robot_name)
            added = viz_bag.add_markers(args.bag, args.add_markers, robot=robot)
            print(f"markers: {args.add_markers} ({sum(added['added'].values())} messages added)")
    except viz_bag.BagError as exc:
        print(f"error: cannot add the markers: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: cannot write the output: {exc}", file=sys.stderr)
        return 2
    return 0


def _arm_of(args: argparse.Namespace) -> Arm:
    """The robot of the options (ValueError with the reason: one of the two files, both with a
    name, a file the loader refuses)."""
    from purpose_robot.robot_files import ROBOTS_DIR, load_robot

    urdf, act, name = args.robot, args.actuators, args.robot_name
    if name is not None:
        if urdf is not None or act is not None:
            raise ValueError("--robot-name names the files itself: not with --robot, --actuators")
        if name == "reference_arm":
            return reference_arm()
        urdf, act = ROBOTS_DIR / f"{name}.urdf", ROBOTS_DIR / f"{name}.actuators.yaml"
        if not urdf.is_file():
            raise ValueError(f"no shipped robot {name!r}")
    if urdf is None and act is None:
        return reference_arm()
    if urdf is None or act is None:
        raise ValueError("--robot and --actuators go together")
    try:
        return robot_arm(load_robot(urdf, act))
    except OSError as exc:
        raise ValueError(str(exc)) from None


if __name__ == "__main__":
    sys.exit(main())
