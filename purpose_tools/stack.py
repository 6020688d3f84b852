#!/usr/bin/env python3
"""Run the whole graph: driver, tracker, planner (and recorder), plan one task, execute it, report.

    python scripts/run_stack.py                          # strong task, real time
    python scripts/run_stack.py --task fast --sim-time   # simulated time, paced at up to 2x real time
    python scripts/run_stack.py --lockstep               # simulated time, deterministic (lockstep)
    python scripts/run_stack.py --task blend --payload 5 --bag /tmp/run1
    python scripts/run_stack.py --request my_request.json --summary-json out.json
    python scripts/run_stack.py --robot-name planar4_arm --sim-time     # a shipped robot
    python scripts/run_stack.py --robot ARM.urdf --actuators ARM.actuators.yaml --target 0.2 0.5

Steps: check the loopback DDS profile; start every node as its own process (own process group,
``purpose_ros.localhost.child_env(domain_id)``); wait until the graph is up (planner ``ready``,
driver and tracker publishing, the planner and tracker subscribed); check with ``ss -uanp`` that
every child's UDP socket is bound to 127.0.0.1; start the recorder (``--bag``); send the request;
wait for the result, for the tracker to execute and hold, and a settle time; stop every child
(SIGINT, then SIGTERM, then SIGKILL; the recorder last, so the bag is finalised); print the
summary; run ``scripts/analyze_bag.py`` on the bag if it exists.

Exit codes: 0 success; 1 a step failed (a node died, planning failed, a timeout, a tracker
fault); 2 bad arguments or request; 3 the loopback check failed (profile, or a socket bound
outside 127.0.0.1); 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import msgs_json
from purpose_robot.description import (
    HANGING_Q,
    JOINT_NAMES,
    REFERENCE_ROBOT,
    TASK_PAYLOAD_KG,
    UPRIGHT_TARGET_M,
)
from purpose_robot.envelope import envelope_excess
from purpose_ros import localhost
from purpose_tools import graph as _graph
from purpose_tools import netns as _netns  # (--split-hosts)
from purpose_tools import scenarios as _scenarios  # (--scenario)
from purpose_tools.graph import Child, GraphError
from sea_driver_sim.realtime import (
    REALTIME_PRIORITY_DEFAULT,
    SIM_MAX_DELAY_TICKS_DEFAULT,
    SIM_SPEED_DEFAULT,
)

# Timeouts and tolerances (s, m), each the default of an option below.
STARTUP_TIMEOUT_S = 120.0  # every node up and the planner's solvers built
COMPILED_STARTUP_TIMEOUT_S = 1200.0  # ... compiled: a machine's first run compiles them (minutes)
# ... another robot: its uncompiled solvers take minutes to build (the Panda's strong: warm-up 187 s
# at load 5-7, 337 s for fast at load 7-9, 2026-12-24; docs/robot_model.md "The Panda end to end")
ROBOT_STARTUP_TIMEOUT_S = 900.0
# ... both: a 7-joint arm's fatrop passes compile in pieces for about 20 min (the Panda's 19.2 min at
# load 4-12), then its uncompiled SQP pass is built
ROBOT_COMPILED_STARTUP_TIMEOUT_S = 2400.0
PLAN_TIMEOUT_S = 240.0  # the planner's answer
EXECUTION_START_TIMEOUT_S = 30.0  # tracker in "executing" after the plan was published
# ... another robot's first trajectory on a machine may compile its Riccati chunk (gcc, once, cached
# in ~/.cache/purpose; the linearisation of a URDF robot needs no compiler since 2026-12-24)
ROBOT_EXECUTION_START_TIMEOUT_S = 900.0
SETTLE_S = 1.0  # measured time (sim or real) after the tracker holds, before measuring the final pose
TARGET_TOLERANCE_M = 0.02  # "at the target" for the time-to-target figure
RECORDER_START_TIMEOUT_S = 20.0
# A node died: the others keep running this long (wall s) before the ordered shutdown, so the bag
# shows what the arm did meanwhile (the driver holds it in its safe mode once commands stop).
DEAD_CHILD_HOLD_S = 2.0
# Sim-time modes: a wall-clock stall of the machine stops simulated time too (the paced driver
# restarts its pacing, the lockstep driver waits up to its lockstep_timeout_s of 1 s for each
# command), so it does not change the physics; the tracker's wall-clock staleness timeout must be
# longer than such stalls or every stall of the loaded machine ends in a stale-state fault.
SIM_STALE_STATE_TIMEOUT_S = 2.0
# Sim-time modes: /clock rate (Hz of simulated time). Every state is stamped and the tracker runs on
# the stamps; /clock only drives the ROS clocks of the nodes (logs, pending-trajectory stamps), and
# each /clock message costs the tracker an executor callback (~0.2 ms CPU at 1 kHz): 100 Hz.
SIM_CLOCK_RATE_HZ = 100.0
# Physics sub-steps per 1 ms tick in the graph. The driver's step costs 0.35 ms at 10 sub-steps and
# 0.2 ms at 5, which change the reference run by 6.7e-4 rad / 0.23 Nm against 10 (within the
# documented sub-step tolerance, tests/test_sea_sim.py). Real time: the cheaper step leaves the
# loop its slack. Simulated time too: at 10 the rt host's loop (0.9 core) could not keep the
# default 2x pace with the recorder running (bench/bench_graph_timing.py --sim-time, 2026-12-18).
REALTIME_SUBSTEPS = 5
POLL_S = 0.05
PROGRESS_PERIOD_S = 1.0  # progress line period when stderr is not a terminal
STREAM_POLL_S = 0.005  # the monitor takes the 1 kHz streams every 5 ms (keep-last 1000 readers)
STREAM_KEEP_BEFORE_EXECUTION = 5000  # raw states kept from before the execution start (5 s at 1 kHz)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_NETWORK, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class Interrupted(Exception):
    """SIGINT or SIGTERM received."""


class LoopbackViolation(GraphError):
    """A process of the graph has a DDS socket bound outside 127.0.0.1."""


_SPLIT: dict[str, Any] = {}  # --split-hosts: "placement" (purpose_tools/netns.py), set by run()


# --------------------------------------------------------------------------------------------
# Arguments and request
# --------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--task", choices=("strong", "fast", "blend"), default="strong")
    p.add_argument("--payload", type=float, metavar="KG", help="payload (default: the task's, 6/2/6 kg)")
    p.add_argument("--target", type=float, nargs="+", metavar="X",
                   help="EE target X Y (a spatial robot: X Y Z), m, in the robot's base frame (strong, blend)")
    p.add_argument("--grid", type=int, help="collocation intervals (default: the planner's, 20)")
    p.add_argument("--force", type=float, nargs="+", metavar="F",
                   help="expected external force on the EE, FX FY (a spatial robot: FX FY FZ), N, in the robot's "
                   "base frame, constant over the plan: every request run_stack sends carries it "
                   "(external_force_n; the planner puts it in the dynamics, the tracker reads it off the plan and "
                   "holds about g - J'F); with --scenario pull, the pull planned for from the start. Nothing "
                   "applies it to the simulated arm but a scenario (pull); not with --request, --phases")
    p.add_argument(
        "--request",
        type=Path,
        metavar="FILE",
        help="custom planning request (JSON, planning_request schema); overrides the above",
    )
    p.add_argument(
        "--phases",
        type=Path,
        metavar="FILE",
        help="a request with phases, each with its own purpose (JSON: a request with \"phases\" or the list; "
        "e.g. purpose_planner/examples/lift_then_throw.json, docs/planner.md 'Phases'); not with --request, "
        "--task, --target, --grid",
    )
    p.add_argument("--robot", type=Path, metavar="ARM.urdf",
                   help="the robot's URDF (kinematics, inertias, limits), with --actuators (docs/robot_model.md); "
                   "given to every node as robot_urdf (default: the reference arm)")
    p.add_argument("--actuators", type=Path, metavar="ARM.yaml",
                   help="the robot's actuator file (one SEA per URDF joint), with --robot; every node's "
                   "robot_actuators")
    p.add_argument("--robot-name", choices=SHIPPED_ROBOTS, default=None,
                   help="a robot shipped in purpose_robot/robots: its two files (reference_arm is the default "
                   "without robot parameters); not with --robot, --actuators")
    p.add_argument("--bag", type=Path, metavar="DIR", help="record every topic into this rosbag2 (MCAP) bag")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--realtime", dest="sim_time", action="store_false", help="real time (default)")
    mode.add_argument(
        "--sim-time",
        dest="sim_time",
        action="store_true",
        help="simulated time (/clock), the driver paced at --sim-speed x real time and applying the "
        "latest command (1-3 ticks late)",
    )
    p.add_argument("--target-tolerance", type=float, default=0.02, metavar="M",
                   help="strong/blend: fail (exit 1) if the arm ends farther than this from the target (m)")
    p.set_defaults(sim_time=False)  # --realtime is the default (its store_false would default to True)
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="simulated time (implies --sim-time), driver in lockstep with the tracker: deterministic, "
        "but only as fast as a DDS round trip per 1 ms step allows (0.2-0.4x real time measured under load)",
    )
    p.add_argument(
        "--sim-speed",
        type=float,
        default=SIM_SPEED_DEFAULT,
        metavar="X",
        help=f"--sim-time: target real-time factor (default {SIM_SPEED_DEFAULT}; 0 = as fast as possible)",
    )
    p.add_argument(
        "--sim-max-delay",
        type=int,
        default=SIM_MAX_DELAY_TICKS_DEFAULT,
        metavar="TICKS",
        help="--sim-time: the driver holds a step until the latest command answers a state at most this "
        f"many 1 ms ticks old (default {SIM_MAX_DELAY_TICKS_DEFAULT}; -1 = never hold)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=REALTIME_PRIORITY_DEFAULT,
        metavar="N",
        help=f"SCHED_FIFO priority N of the 1 kHz loop (real time, and paced --sim-time), N - 1 of the rt "
        "host's sending thread (sim time); with --separate-loops (real time) N - 1 of both processes' Fast DDS "
        f"threads and N - 2 of the tracker's 1 kHz thread (at least 1; default {REALTIME_PRIORITY_DEFAULT}; "
        "0 = normal scheduling; a refusal is a warning)",
    )
    p.add_argument(
        "--substeps",
        type=int,
        default=None,
        metavar="N",
        help=f"physics sub-steps per 1 ms tick of the driver (default: {REALTIME_SUBSTEPS}, in real and "
        "simulated time; the driver's own default is 10)",
    )
    p.add_argument(
        "--domain-id", type=int, default=localhost.DEFAULT_DOMAIN_ID, help="ROS_DOMAIN_ID (default 42)"
    )
    p.add_argument(
        "--settle",
        type=float,
        default=SETTLE_S,
        metavar="S",
        help=f"time after the tracker holds before the final measurement, s (default {SETTLE_S})",
    )
    p.add_argument(
        "--compiled-planner",
        action="store_true",
        help="the planner solves with compiled solvers (1.5-2x faster); the first run on a machine "
        f"compiles them for 2-4 min per solver pass (a 7-joint arm's: about 20 min; start-up timeout then "
        f"{COMPILED_STARTUP_TIMEOUT_S:.0f} s, {ROBOT_COMPILED_STARTUP_TIMEOUT_S:.0f} s with another robot), "
        "later runs load them from ~/.cache/purpose",
    )
    p.add_argument("--startup-timeout", type=float, default=None, metavar="S",
                   help=f"default {STARTUP_TIMEOUT_S:.0f} s ({ROBOT_STARTUP_TIMEOUT_S:.0f} s with another "
                   f"robot, {COMPILED_STARTUP_TIMEOUT_S:.0f} s with --compiled-planner, "
                   f"{ROBOT_COMPILED_STARTUP_TIMEOUT_S:.0f} s with both)")
    p.add_argument("--plan-timeout", type=float, default=PLAN_TIMEOUT_S, metavar="S")
    p.add_argument(
        "--log-dir", type=Path, help="children's logs (default: a temporary folder, kept on failure)"
    )
    p.add_argument("--summary-json", type=Path, metavar="FILE", help="also write the summary as JSON")
    p.add_argument("--no-analyze", action="store_true", help="do not run analyze_bag.py on the bag")
    p.add_argument("--dead-child-hold", type=float, default=DEAD_CHILD_HOLD_S, metavar="S",
                   help="when a node dies, keep the others running (the driver holding, the bag recording) "
                   f"for S wall seconds before stopping them (default {DEAD_CHILD_HOLD_S}; 0 = at once)")
    p.add_argument("--separate-loops", action="store_true",
                   help="run the driver and the tracker as two processes whose 1 kHz loops talk over DDS "
                   "(default: one real-time host process, purpose_control.rt_host, whose one loop steps the "
                   "arm and calls the tracker: half the CPU, no command deadline across processes)")
    p.add_argument("--command-delay", type=int, choices=range(0, 6), metavar="TICKS",
                   help="designed command delay of the loop in 1 ms ticks (default 1: the command answering a "
                   "state acts from the next tick, as on a fieldbus)")
    p.add_argument("--no-delay-compensation", action="store_true",
                   help="the tracker answers each state for its own time instead of predicting across the delay")
    p.add_argument("--split-hosts", action="store_true",
                   help="two emulated hosts (root, iproute2): the planner and this orchestrator in network "
                   "namespace purpose_ws, driver, tracker (and recorder) in purpose_rt, joined by a veth pair "
                   "(10.213.7.1/2), unicast DDS discovery; created and removed by the run (purpose_tools/netns.py)")
    p.add_argument("--start", nargs="+", metavar="Q",
                   help='start of the plan: "current" (the measured pose, at rest: the planner node reads '
                   '/joint_states; refused with arm_moving if the arm moves) or three joint angles, rad '
                   "(default: the planner's, hanging [0, 0, 0]; the driver starts there either way)")
    p.add_argument("--restart-failed", action="store_true",
                   help="restart a tracker or planner that dies mid-run (same command, log <name>.2.log, ...) "
                   "while the driver holds the arm; after a tracker restart re-plan from the measured state "
                   '("current") to the original target and execute; after a planner restart send the '
                   "unanswered request again (unless the restarted planner got it replayed). A dead driver "
                   "(or recorder) is not restarted: exit 1 as without the flag (purpose_tools/restart.py)")
    p.add_argument("--planner-route", choices=("paper", "near_optimal"), default=None,
                   help="the planner's planner_route (default: the node's, near_optimal: a finer grid per task, within "
                   "2 %% of the grid-converged optimum; paper: the paper's grid 20; --replan plans on paper; "
                   "docs/planner.md 'The near-optimal route')")
    p.add_argument("--replan", action="store_true",
                   help="re-plan the rest of the task during its execution (issue 14, docs/graph.md "
                   "'Re-planning'): the planner re-solves at --replan-rate from the measured state and the "
                   "tracker's estimate; the tracker splices each segment in at its stamp and drops late ones")
    p.add_argument("--replan-rate", type=float, default=None, metavar="HZ",
                   help="re-plan rate (default: the planner's, 20 Hz)")
    p.add_argument("--replan-lead", type=float, default=None, metavar="S",
                   help="splice = state stamp + this (default: the planner's, 0.045 s)")
    p.add_argument("--replan-method", choices=("full", "rti"), default=None,
                   help="one SQP step per sample (rti, the planner's default) or a converged warm re-solve (full)")
    p.add_argument("--replan-splice", choices=("time", "knot"), default=None,
                   help="rti: a segment starts exactly --replan-lead after its state (time, the planner's default) "
                   "or at the first knot that far ahead (knot)")
    p.add_argument("--replan-fallback-lead", type=float, default=None, metavar="S",
                   help="rti: the splice of a full re-solve (a moved target, steps far from feasible) = state "
                   "stamp + this (default: the planner's)")
    p.add_argument("--markers", action="store_true",
                   help="start the marker node (python -m purpose_viz, docs/visualization.md): the arm, its "
                   "velocity and force ellipses and the plan as visualization_msgs/MarkerArray at 30 Hz, the URDF "
                   "on /robot_description; recorded with --bag (it reads the 50 Hz tracker status, no 1 kHz topic)")
    p.add_argument("--scenario", choices=_scenarios.NAMES, default=None,
                   help="issue 14's scenarios (purpose_tools.scenarios): strong lift with events at reference times "
                   "(moving-target: /planner/target at 1.0 s; push: 30 N +x for 0.2 s at 1.5 s; heavy-payload: 7.5 kg "
                   "on the sim, 6 kg planned; pull: 20 N +x held), open loop or with --replan; the summary gets the "
                   "scenario's figures")
    p.add_argument("--scenario-data", type=Path, metavar="FILE",
                   help="--scenario: also write the run's arrays (states, plan, re-planned segments, applied and "
                   "estimated force and payload) to this .npz (bench/bench_replan.py draws its figures from them)")
    args = p.parse_args(argv)
    if args.scenario is not None and (args.request is not None or args.task != "strong"
                                      or args.target is not None or args.payload is not None):
        p.error("--scenario sets the task (strong), target and payload: "
                "not with --request, --task, --target, --payload")
    if args.phases is not None and (args.request is not None or args.task != "strong"
                                    or args.target is not None or args.grid is not None
                                    or args.scenario is not None):
        p.error("--phases sets the task, grid and target from its phases: "
                "not with --request, --task, --target, --grid, --scenario")
    if args.force is not None and (args.request is not None or args.phases is not None):
        p.error("--force: not with --request (put external_force_n in the file), nor with --phases (the planner "
                "puts the force in the dynamics of one-phase plans only)")
    if args.force is not None and not all(math.isfinite(f) for f in args.force):
        p.error(f"--force must be finite, got {' '.join(map(str, args.force))}")
    if args.target is not None and len(args.target) not in (2, 3):
        p.error(f"--target takes X Y (or X Y Z for a spatial robot), got {len(args.target)} numbers")
    if args.scenario_data is not None and args.scenario is None:
        p.error("--scenario-data needs --scenario")
    if not 0 <= args.domain_id <= 232:
        p.error(f"--domain-id must be in [0, 232], got {args.domain_id}")
    if args.settle < 0:
        p.error("--settle must be >= 0")
    if not (math.isfinite(args.dead_child_hold) and args.dead_child_hold >= 0):
        p.error("--dead-child-hold must be >= 0")
    if not (math.isfinite(args.sim_speed) and args.sim_speed >= 0):
        p.error("--sim-speed must be >= 0")
    if not 0 <= args.rt_priority <= 99:
        p.error("--rt-priority must be in [0, 99]")
    if args.substeps is not None and not 1 <= args.substeps <= 100:
        p.error("--substeps must be in [1, 100]")
    if args.lockstep:
        args.sim_time = True
    if args.startup_timeout is None:
        other_robot = args.robot is not None or args.robot_name not in (None, "reference_arm")
        if args.compiled_planner:
            args.startup_timeout = ROBOT_COMPILED_STARTUP_TIMEOUT_S if other_robot else COMPILED_STARTUP_TIMEOUT_S
        else:
            args.startup_timeout = ROBOT_STARTUP_TIMEOUT_S if other_robot else STARTUP_TIMEOUT_S
    return args


SHIPPED_ROBOTS = ("reference_arm", "planar4_arm", "panda")
# Options that run the reference arm only (issue 14's scenarios and re-planning, the restart's
# re-plan): refused with another robot rather than run with the wrong model.
REFERENCE_ONLY_OPTIONS = (("scenario", "--scenario"), ("replan", "--replan"), ("restart_failed", "--restart-failed"))


class RobotArgumentError(ValueError):
    """--robot / --actuators / --robot-name cannot be used as given (the message says why, one line)."""


def robot_files(args: argparse.Namespace) -> tuple[Path, Path] | None:
    """The (URDF, actuator file) of the options, or None for the reference arm's defaults.

    Raises:
        RobotArgumentError: one of --robot / --actuators without the other, --robot-name with them,
            or a file that does not exist.
    """
    urdf, act, name = getattr(args, "robot", None), getattr(args, "actuators", None), getattr(args, "robot_name", None)
    if name is not None:
        if urdf is not None or act is not None:
            raise RobotArgumentError("--robot-name names the files itself: not with --robot, --actuators")
        if name == "reference_arm":
            return None
        from purpose_robot.robot_files import ROBOTS_DIR

        return ROBOTS_DIR / f"{name}.urdf", ROBOTS_DIR / f"{name}.actuators.yaml"
    if urdf is None and act is None:
        return None
    if urdf is None or act is None:
        raise RobotArgumentError("--robot and --actuators go together (a robot is a URDF plus an actuator file)")
    for flag, path in (("--robot", urdf), ("--actuators", act)):
        if not Path(path).is_file():
            raise RobotArgumentError(f"{flag} {path}: no such file")
    return Path(urdf).resolve(), Path(act).resolve()


def load_run_robot(args: argparse.Namespace) -> Any:
    """The ``RobotModel`` of the options (None: the reference arm, every node at its default),
    checked against the other options; sets ``args.robot_model``.

    Raises:
        RobotArgumentError: the files (the loader's message), a start or target of the wrong size,
            or an option that runs the reference arm only.
    """
    files = robot_files(args)
    args.robot_model = None
    if files is None:
        if getattr(args, "target", None) is not None and len(args.target) != 2:
            raise RobotArgumentError(f"--target: the reference arm is planar: X Y, got {len(args.target)} numbers")
        return None
    from purpose_robot.robot_files import RobotFileError, load_robot

    try:
        model = load_robot(*files)
    except (RobotFileError, OSError) as exc:
        raise RobotArgumentError(f"robot files refused: {' '.join(str(exc).split())}") from None
    for attr, flag in REFERENCE_ONLY_OPTIONS:
        if getattr(args, attr, None):
            raise RobotArgumentError(f"{flag} runs the reference arm only (issue 14's code paths): not with "
                                     f"--robot / --robot-name")
    dims = 2 if model.planar is not None else 3
    if getattr(args, "target", None) is not None and len(args.target) != dims:
        what = "planar: X Y" if dims == 2 else "spatial: X Y Z"
        raise RobotArgumentError(f"--target: {model.name} is {what}, got {len(args.target)} numbers")
    start = getattr(args, "start", None)
    if start is not None and start != ["current"] and len(start) != model.n_joints:
        raise RobotArgumentError(f"--start: {model.name} has {model.n_joints} joints, got {len(start)} angles")
    args.robot_model = model
    return model


def robot_request_defaults(model: Any, task: str) -> dict[str, Any]:
    """The planner's defaults of a ``task`` for another robot than the reference arm, as request
    fields (``purpose_planner.tasks.PlanRequest.for_robot``: the start, hanging for a planar arm
    and the ready pose of a spatial one; the strong / blend target; a spatial arm's payload; the
    robot's grid for the task, ``arm.default_grid``).
    run_stack writes them into the request, so the driver starts where the plan starts, the
    tracker carries the planned payload and the summary judges the planner's target."""
    from purpose_planner.tasks import PlanRequest

    if not hasattr(PlanRequest, "for_robot"):
        raise RobotArgumentError("this planner plans the reference arm only (no PlanRequest.for_robot)")
    from purpose_planner.arm import default_grid, planner_robot

    pr = PlanRequest(task=task).for_robot(model)
    out: dict[str, Any] = {"start_q_rad": [float(v) for v in pr.start_q_rad],
                           "grid": default_grid(planner_robot(model), task)}
    if pr.payload_kg is not None:
        out["payload_kg"] = float(pr.payload_kg)
    if pr.target_m is not None and task != "fast":
        out["target_m"] = [float(v) for v in pr.target_m]
    return out


def build_request(args: argparse.Namespace, request_id: str) -> dict[str, Any]:
    """The planning request from the options (or the --request file), schema-checked.

    Raises:
        msgs_json.MessageError: the request does not match the schema (names the field).
        OSError: the request file cannot be read.
    """
    if args.request is not None:
        req = msgs_json.decode(
            "planning_request", json.dumps({"request_id": request_id, **_load_json(args.request)})
        )
    elif getattr(args, "phases", None) is not None:
        req = _phases_request(args, request_id)
    else:
        req = {"request_id": request_id, "task": args.task}
        scenario = getattr(args, "scenario", None)
        if scenario is not None:
            req.update(_scenarios.SCENARIOS[scenario].request_overrides())
        if args.payload is not None:
            req["payload_kg"] = args.payload
        if args.target is not None:
            req["target_m"] = list(args.target)
        if args.grid is not None:
            req["grid"] = args.grid
        model = getattr(args, "robot_model", None)
        if getattr(args, "start", None) is not None:
            req["start_q_rad"] = _start_arg(args.start, 3 if model is None else model.n_joints)
        if getattr(args, "force", None) is not None:
            req["external_force_n"] = _force_arg(args.force, model)
    model = getattr(args, "robot_model", None)
    if model is not None:  # another robot: the planner's defaults written out (the driver starts there)
        for key, value in robot_request_defaults(model, str(req.get("task", "strong"))).items():
            if not (key == "grid" and "phases" in req):      # (each phase has its own grid)
                req.setdefault(key, value)
    msgs_json.encode("planning_request", req)  # validates, refuses NaN
    return req


def _phases_request(args: argparse.Namespace, request_id: str) -> dict[str, Any]:
    """The request of a ``--phases`` file, with the task and target the plan will have (derived from
    its last phase: ``fast`` after a release, else that phase's task and end target), which the
    run's summary judges the execution by."""
    from purpose_planner import phases  # (the planner's core: only for --phases)
    from purpose_planner.tasks import InfeasibleTarget, InvalidRequest, PlanRequest

    try:
        doc = phases.load_request(args.phases)
        model = getattr(args, "robot_model", None)      # sized by the run's robot (3-D phases on a spatial arm)
        parsed = PlanRequest.from_dict(doc)
        derived = (parsed.validated() if model is None else parsed.validated(model)).derived_phase_fields()
    except (InvalidRequest, InfeasibleTarget) as exc:
        raise msgs_json.MessageError("planning_request", "$.phases", str(exc)) from exc
    req = {"request_id": request_id, **doc}
    req.setdefault("task", derived["task"])  # (a different one is refused above)
    if args.payload is not None:
        req["payload_kg"] = args.payload
    if derived["target_m"] is not None and "target_m" not in req:
        req["target_m"] = [float(v) for v in derived["target_m"]]
    return msgs_json.decode("planning_request", json.dumps(req))


def _start_arg(values: list[str], n_joints: int = 3) -> str | list[float]:
    """``--start current`` or ``--start Q1 .. Qn`` (rad, one per joint) -> the request's ``start_q_rad``."""
    if values == ["current"]:
        return "current"
    try:
        q = [float(v) for v in values]
    except ValueError:
        q = []
    if len(q) != n_joints:
        raise msgs_json.MessageError("planning_request", "$.start_q_rad",
                                     f"--start takes 'current' or {n_joints} angles in rad (one per joint), "
                                     f"got {' '.join(values)!r}")
    return q


def _force_arg(values: list[float], model: Any = None) -> list[float]:
    """``--force FX FY [FZ]`` -> the request's ``external_force_n``: as many components as the
    robot's EE space (2 for a planar arm, the reference arm's; 3 for a spatial one)."""
    dims = 2 if model is None or model.planar is not None else 3
    if len(values) != dims:
        what = "the reference arm" if model is None else model.name
        space = "planar: FX FY" if dims == 2 else "spatial: FX FY FZ"
        raise msgs_json.MessageError("planning_request", "$.external_force_n",
                                     f"--force takes {dims} components for {what} ({space}, N, base frame), "
                                     f"got {len(values)}")
    return [float(v) for v in values]


def _load_json(path: Path) -> dict[str, Any]:
    text = path.read_text()
    try:
        obj = json.loads(text)
    except ValueError as exc:
        raise msgs_json.MessageError("planning_request", "$", f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise msgs_json.MessageError("planning_request", "$", f"{path}: expected a JSON object")
    return obj


def _ros_float_list(values: Any) -> str:
    return "[" + ",".join(repr(float(v)) for v in values) + "]"


def child_commands(args: argparse.Namespace, req: dict[str, Any]) -> dict[str, list[str]]:
    """argv of every node (the recorder separately)."""
    task = req.get("task", "strong")
    payload_kg = float(req.get("payload_kg", TASK_PAYLOAD_KG[task]))
    model = getattr(args, "robot_model", None)
    home = list(HANGING_Q) if model is None else robot_request_defaults(model, task)["start_q_rad"]
    start_q = req.get("start_q_rad", home)
    if isinstance(start_q, str):  # "current": the driver starts where it always does
        start_q = home
    py = _graph.PYTHON
    sim = "true" if args.sim_time else "false"
    lockstep = "true" if getattr(args, "lockstep", False) else "false"
    driver = ["-p", f"clock_mode:={'sim' if args.sim_time else 'realtime'}", "-p", f"lockstep:={lockstep}",
              "-p", f"payload_kg:={payload_kg!r}", "-p", f"initial_q_rad:={_ros_float_list(start_q)}"]
    tracker = ["-p", f"use_sim_time:={sim}", "-p", f"payload_kg:={payload_kg!r}"]
    if args.sim_time:
        tracker += ["-p", f"stale_state_timeout_s:={SIM_STALE_STATE_TIMEOUT_S!r}"]
        driver += ["-p", f"clock_rate_hz:={SIM_CLOCK_RATE_HZ!r}"]
        driver += ["-p", f"sim_speed:={float(getattr(args, 'sim_speed', SIM_SPEED_DEFAULT))!r}",
                   "-p", f"sim_max_delay_ticks:={int(getattr(args, 'sim_max_delay', SIM_MAX_DELAY_TICKS_DEFAULT))}"]
    separate = bool(getattr(args, "separate_loops", False))
    if not args.sim_time:
        prio = int(getattr(args, "rt_priority", REALTIME_PRIORITY_DEFAULT))
        if separate:
            # The driver loop (which also takes the commands) above everything; Fast DDS's receive
            # threads, which carry every state and command, one below; the tracker's 1 kHz thread
            # below those, so the driver's receive thread can preempt it to take a command it just
            # published (at equal FIFO priority it waited for the tracker to block: a traced miss).
            # Their executors (parameters, statuses, trajectories) stay normal.
            dds = max(prio - 1, 1) if prio > 0 else 0
            loop = max(prio - 2, 1) if prio > 0 else 0
            driver += ["-p", f"realtime_priority:={prio}", "-p", f"dds_thread_priority:={dds}"]
            tracker += ["-p", f"realtime_priority:={loop}", "-p", f"dds_thread_priority:={dds}"]
        else:
            # One loop thread. No 1 kHz input crosses DDS, but every write to the recorder takes
            # locks the Fast DDS threads of this process take too (acknowledgements, heartbeats):
            # at normal scheduling one preempted by another process while holding them stalled
            # the loop's publish for 3-12 ms (docs/graph.md, "Where the CPU goes"). One below it.
            dds = max(prio - 1, 1) if prio > 0 else 0
            driver += ["-p", f"realtime_priority:={prio}", "-p", f"dds_thread_priority:={dds}"]
    elif not separate:
        # paced sim time sleeps between steps like the real-time loop: the same priority keeps
        # other processes from slowing it below --sim-speed (lockstep and unpaced never sleep:
        # the driver leaves those at normal scheduling)
        driver += ["-p", f"realtime_priority:={int(getattr(args, 'rt_priority', REALTIME_PRIORITY_DEFAULT))}"]
    substeps = getattr(args, "substeps", None)
    if substeps is None:
        substeps = REALTIME_SUBSTEPS
    if substeps is not None:
        driver += ["-p", f"substeps:={int(substeps)}"]
    delay = getattr(args, "command_delay", None)
    if delay is not None:
        driver += ["-p", f"command_delay_ticks:={int(delay)}"]
        tracker += ["-p", f"command_delay_ticks:={int(delay)}"]
    if getattr(args, "no_delay_compensation", False):
        tracker += ["-p", "delay_compensation:=false"]
    planner = [py, "-m", "purpose_planner.node", "--ros-args", "-p", f"warm_up_tasks:=[{task}]",
               "-p", f"compiled_solver:={'true' if getattr(args, 'compiled_planner', False) else 'false'}"]
    if getattr(args, "planner_route", None):
        planner += ["-p", f"planner_route:={args.planner_route}"]
    if getattr(args, "replan", False):
        planner += ["-p", "replan:=true"]
        for name, value in (("replan_rate_hz", getattr(args, "replan_rate", None)),
                            ("replan_lead_s", getattr(args, "replan_lead", None)),
                            ("replan_fallback_lead_s", getattr(args, "replan_fallback_lead", None))):
            if value is not None:
                planner += ["-p", f"{name}:={float(value)!r}"]
        if getattr(args, "replan_method", None):
            planner += ["-p", f"replan_method:={args.replan_method}"]
        if getattr(args, "replan_splice", None):
            planner += ["-p", f"replan_splice:={args.replan_splice}"]
        tracker += ["-p", "drop_late_trajectories:=true"]
    viz = {"viz": [py, "-m", "purpose_viz"]} if getattr(args, "markers", False) else {}
    if model is not None:  # the robot's two files, to every node (the estimator runs in the tracker)
        files = ["-p", f"robot_urdf:={model.urdf_path}", "-p", f"robot_actuators:={model.actuators_path}"]
        driver += files
        tracker += files
        planner += files
        if viz:
            viz["viz"] += ["--ros-args", *files]
    if separate:
        return {
            "driver": [py, "-m", "sea_driver_sim", "--ros-args", *driver],
            "tracker": [py, "-m", "purpose_control", "--ros-args", *tracker],
            "planner": planner, **viz,
        }
    # The rt host: both nodes in one process, each -p scoped to its node.
    return {
        "rt_host": [py, "-m", "purpose_control.rt_host", "--ros-args", *_scoped("sea_driver_sim", driver),
               *_scoped("tracker", tracker)],
        "planner": planner, **viz,
    }


def _node_tables() -> tuple[dict[str, Any], dict[str, tuple[str, ...]]]:
    """Every node's parameter table by node name, and the nodes of each child."""
    from purpose_control.node import PARAMETERS as TRACKER
    from purpose_planner.node import PARAMETERS as PLANNER
    from purpose_viz.node import PARAMETERS as VIZ
    from sea_driver_sim.node import PARAMETERS as DRIVER

    tables = {"sea_driver_sim": DRIVER, "tracker": TRACKER, "planner": PLANNER, "purpose_viz": VIZ}
    by_child = {"rt_host": ("sea_driver_sim", "tracker"), "driver": ("sea_driver_sim",),
                "tracker": ("tracker",), "planner": ("planner",), "viz": ("purpose_viz",)}
    return tables, by_child


def check_robot_support(cmds: dict[str, list[str]]) -> None:
    """With another robot: every node of the run must take its files (a ``robot_urdf`` row in its
    parameter table); a node that does not yet (it would run the reference arm) is refused by name.

    Raises:
        RobotArgumentError: the first such node."""
    tables, by_child = _node_tables()
    for child, cmd in cmds.items():
        if not any("robot_urdf:=" in a for a in cmd):
            continue
        for node in by_child.get(child, ()):
            if not any(prm.name == "robot_urdf" for prm in tables[node]):
                raise RobotArgumentError(f"the {node} node takes no robot files yet (no robot_urdf parameter): "
                                         f"it runs the reference arm only")


def check_child_parameters(cmds: dict[str, list[str]]) -> None:
    """Every ``-p [node:]name:=value`` of the children against the nodes' parameter tables
    (``purpose_ros.params``): an unknown name or a value out of range stops the run before any
    process starts, with the node's own message. Raises ``purpose_ros.params.InvalidParameter``."""
    from purpose_ros.params import InvalidParameter, check_override

    tables, by_child = _node_tables()
    for child, cmd in cmds.items():
        nodes = by_child.get(child)
        if nodes is None:  # not a ROS node with a table (the recorder)
            continue
        pairs = [cmd[i + 1] for i, a in enumerate(cmd[:-1]) if a == "-p"]
        for pair in pairs:
            key, _, text = pair.partition(":=")
            node, _, name = key.rpartition(":")
            targets = (node,) if node else nodes
            if node and node not in nodes:
                raise InvalidParameter(f"{child}: -p {pair}: no node {node!r} in this process ({', '.join(nodes)})")
            errors = []
            for t in targets:
                try:
                    check_override(tables[t], name, text, t)
                except InvalidParameter as exc:
                    errors.append(str(exc))
            if len(errors) == len(targets):  # a global name must be right for one node at least
                raise InvalidParameter(f"{child}: {errors[0]}")


# A bag whose last /joint_states is older than the driver's last diagnostics by more than this
# lost its tail (the recorder stalled at the end): diagnostics come every 10 ms.
TAIL_SLACK_S = 0.05


def lost_tail(rec_summary: dict[str, Any], last_diagnostics: dict[str, Any] | None) -> int:
    """States the driver published after the bag's last /joint_states (1 ms each), as far as
    run_stack's last diagnostics show; 0 if the bag reaches them (within ``TAIL_SLACK_S``)."""
    entry = rec_summary.get("topics", {}).get("/joint_states", {})
    last_ns = entry.get("last_stamp_ns")
    stamp_s = (last_diagnostics or {}).get("stamp_s")
    if not isinstance(last_ns, int) or not isinstance(stamp_s, int | float):
        return 0
    behind_s = float(stamp_s) - last_ns * 1e-9
    return int(round(behind_s * 1e3)) if behind_s > TAIL_SLACK_S else 0


def recorder_priority(args: argparse.Namespace) -> int:
    """SCHED_FIFO priority of the recorder's polling and DDS threads: below the 1 kHz loop and its
    sending thread (in simulated time too: a starved recorder loses the writers' history), 0 with
    --rt-priority 0."""
    prio = int(getattr(args, "rt_priority", REALTIME_PRIORITY_DEFAULT))
    return max(prio - 5, 1) if prio > 0 else 0


def _scoped(node: str, ros_args: list[str]) -> list[str]:
    """``-p name:=value`` pairs rewritten as ``-p node:name:=value`` (a parameter of that node only)."""
    out = []
    for a in ros_args:
        out.append(a if a == "-p" else f"{node}:{a}")
    return out


# --------------------------------------------------------------------------------------------
# The orchestrator's own ROS node: listens to the graph, sends the request
# --------------------------------------------------------------------------------------------


def make_monitor(rclpy: Any) -> Any:
    """The monitor node class (rclpy is imported only after the loopback configuration)."""
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    latched = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    status_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE)
    # Reliable with a deep history: under load best effort lost a third of the states. The
    # publishers are keep-last 100, so a slow monitor cannot block them (they drop the oldest).
    stream_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                            reliability=ReliabilityPolicy.RELIABLE)

    class Monitor(Node):
        """Collects what the summary needs; callbacks only store (raw bytes for 1 kHz streams)."""

        def __init__(self) -> None:
            super().__init__("run_stack")
            self.lock = threading.Lock()
            self.planner_status: dict[str, Any] | None = None
            self.results: dict[str, dict[str, Any]] = {}
            self.tracker_status: list[tuple[float, dict[str, Any]]] = []  # (wall s, status)
            self.tracker_last: dict[str, Any] | None = None
            self.diagnostics_last: dict[str, Any] | None = None
            self.diag_count = 0
            self.trajectory: Any = None  # the plan (re-planned segments are counted, not kept)
            self.replan_segments = 0
            self.replan_status: dict[str, Any] | None = None
            self.segments: list[dict[str, Any]] = []  # re-planned segments (splice, tag, every 10th point)
            self.diag_history: list[tuple[float, float, float, float]] = []  # stamp, applied fx, fy, payload
            self.scenario_pubs: dict[str, Any] = {}
            self.scenario_events: Any = None  # the scenario's thread (ScenarioEvents), stopped with the streams
            self.joint_raw: list[bytes] = []
            self.cmd_raw: list[bytes] = []
            self.joint_names: tuple[str, ...] = tuple(JOINT_NAMES)  # the robot's (run_stack --robot)
            self.record_streams = False
            self._stream_qos = stream_qos
            self.request_pub = self.create_publisher(String, "/planner/request", latched)
            self.create_subscription(String, "/planner/status", self._on_planner_status, status_qos)
            self.create_subscription(String, "/planner/result", self._on_result, latched)
            self.create_subscription(JointTrajectory, "/planner/trajectory", self._on_traj, latched)
            self.create_subscription(String, "/tracker/status", self._on_tracker, status_qos)
            self.create_subscription(String, "/sea/diagnostics", self._on_diag, status_qos)
            self.create_subscription(String, "/planner/replan_status", self._on_replan_status, status_qos)

        def make_scenario_publishers(self) -> None:
            """The scenario's inputs to the graph (run_stack --scenario)."""
            from geometry_msgs.msg import PointStamped, WrenchStamped
            from std_msgs.msg import Float64

            from purpose_ros.fast_io import PolledSubscription

            req_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
            # The scenario thread's own reader of the tracker's statuses (ScenarioEvents): it waits
            # on it and takes them itself, so the execution's start and the driver's clock reach it
            # without this node's executor (behind the streams and the 440 kB plan, the executor
            # ran a status 1.0 s after it arrived at load 9.5, docs/replanning.md "Events on time").
            # Created with the publishers, before the graph starts: matched by the time it is used.
            self.scenario_status_in = PolledSubscription(self, String, "/tracker/status", status_qos)
            self.scenario_pubs = {
                "/planner/target": (self.create_publisher(PointStamped, "/planner/target", req_qos), PointStamped),
                "/sim/external_push": (self.create_publisher(String, "/sim/external_push", req_qos), String),
                "/sim/external_wrench": (self.create_publisher(WrenchStamped, "/sim/external_wrench", req_qos),
                                         WrenchStamped),
                "/sim/payload": (self.create_publisher(Float64, "/sim/payload", req_qos), Float64),
            }

        def publish_event(self, ev: Any) -> None:
            """One scenario event (purpose_tools.scenarios.Event) on its topic."""
            pub, cls = self.scenario_pubs[ev.topic]
            msg = cls()
            if ev.kind == "target":
                msg.header.frame_id = "world"
                msg.point.x, msg.point.y = float(ev.values[0]), float(ev.values[1])
            elif ev.kind == "push":
                msg.data = ev.push_json()
            elif ev.kind == "wrench":
                msg.header.frame_id = "world"
                msg.wrench.force.x, msg.wrench.force.y = float(ev.values[0]), float(ev.values[1])
            elif ev.kind == "payload":
                msg.data = float(ev.values[0])
            pub.publish(msg)

        def start_streams(self, dds_priority: int = 0) -> None:
            """Subscribe to the 1 kHz streams (only for the execution, they cost CPU the planner
            needs while it solves). No executor on this path: a thread drains both every
            ``STREAM_POLL_S`` (raw takes, 14 us a message; the executor cost ~0.3 ms a message,
            which took a third core's worth from the graph, docs/graph.md). ``dds_priority``:
            SCHED_FIFO of this process's Fast DDS threads (0: normal), as for the recorder: a
            reader's receive thread preempted while it holds its port's lock stalls the writer,
            the 1 kHz loop."""
            from purpose_ros.fast_io import PolledSubscription, raise_dds_threads

            self.record_streams = True
            qos = self._stream_qos
            subs = ((PolledSubscription(self, JointState, "/joint_states", qos), self.joint_raw),
                    (PolledSubscription(self, JointState, "/sea/torque_command", qos), self.cmd_raw))
            self._stream_stop = threading.Event()

            def drain() -> None:
                while not self._stream_stop.wait(STREAM_POLL_S):
                    for sub, out in subs:
                        while (raw := sub.take()) is not None:
                            if self.record_streams:
                                out.append(raw)

            self._stream_thread = threading.Thread(target=drain, name="streams", daemon=True)
            self._stream_thread.start()
            if dds_priority > 0:  # the receive threads exist once the subscriptions matched
                self.dds_scheduling = raise_dds_threads(dds_priority)

        def trim_streams(self, keep: int) -> None:
            """Keep only the newest ``keep`` raw messages of each 1 kHz stream (while waiting for
            the execution: the summary reads the samples from its start on; another robot's first
            trajectory can wait minutes for its compiled gains, 1,000 states a second)."""
            for raw in (self.joint_raw, self.cmd_raw):
                if len(raw) > 2 * keep:
                    del raw[:-keep]

        def stop_streams(self) -> None:
            """Stop recording the 1 kHz streams (and the thread taking them; and the scenario's)."""
            if self.scenario_events is not None:
                self.scenario_events.stop()
            self.record_streams = False
            stop = getattr(self, "_stream_stop", None)
            if stop is not None:
                stop.set()
                self._stream_thread.join(timeout=5.0)

        @property
        def now_s(self) -> float | None:
            """The graph's current time: stamp of the last state the tracker answered (50 Hz), s."""
            st = self.tracker_last
            v = st.get("stamp_s") if st else None
            return float(v) if isinstance(v, int | float) else None

        def _on_planner_status(self, msg: Any) -> None:
            try:
                self.planner_status = msgs_json.decode("node_status", msg.data)
            except msgs_json.MessageError as exc:
                self.get_logger().warning(f"bad planner status: {exc}")

        def _on_result(self, msg: Any) -> None:
            try:
                res = msgs_json.decode("planning_result", msg.data)
            except msgs_json.MessageError as exc:
                self.get_logger().warning(f"bad planner result: {exc}")
                return
            with self.lock:
                self.results[res["request_id"]] = res

        def _on_traj(self, msg: Any) -> None:
            with self.lock:
                if msg.header.frame_id.startswith("replan:"):
                    self.replan_segments += 1
                    pts = msg.points[::10]
                    self.segments.append({
                        "splice_s": msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec,
                        "tag": msg.header.frame_id,
                        "t_s": [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in pts],
                        "q": [list(p.positions) for p in pts]})
                else:
                    self.trajectory = msg

        def _on_replan_status(self, msg: Any) -> None:
            try:
                self.replan_status = json.loads(msg.data)
            except ValueError:
                return

        def _on_tracker(self, msg: Any) -> None:
            try:
                st = json.loads(msg.data)
            except ValueError:
                return
            with self.lock:
                self.tracker_last = st
                self.tracker_status.append((time.monotonic(), st))

        def _on_diag(self, msg: Any) -> None:
            try:
                d = json.loads(msg.data)
            except ValueError:
                return
            self.diagnostics_last = d
            self.diag_count += 1
            f, st, pl = d.get("external_force_n"), d.get("stamp_s"), d.get("payload_kg")
            if isinstance(f, list) and len(f) == 2 and isinstance(st, int | float) and isinstance(pl, int | float):
                self.diag_history.append((float(st), float(f[0]), float(f[1]), float(pl)))

        def joint_samples(self) -> dict[str, np.ndarray]:
            """Recorded /joint_states as arrays: t_s (k,), q, qd, effort (k, n joints), sorted by stamp."""
            return _decode_states([deserialize_message(b, JointState) for b in list(self.joint_raw)],
                                  self.joint_names)

        def command_samples(self) -> dict[str, np.ndarray]:
            return _decode_states([deserialize_message(b, JointState) for b in list(self.cmd_raw)],
                                  self.joint_names)

        def send(self, req: dict[str, Any]) -> None:
            self.request_pub.publish(String(data=msgs_json.encode("planning_request", req)))

    return Monitor


def _decode_states(msgs: list[Any], joint_names: tuple[str, ...] | list[str] = tuple(JOINT_NAMES)
                   ) -> dict[str, np.ndarray]:
    """JointState messages -> t_s (k,), q, qd, effort (k, n) in the order of ``joint_names`` (the
    robot's, from its URDF); a message without all of them is skipped."""
    n = len(joint_names)
    rows_t: list[float] = []
    rows_q: list[list[float]] = []
    rows_qd: list[list[float]] = []
    rows_e: list[list[float]] = []
    for m in msgs:
        try:
            idx = [list(m.name).index(j) for j in joint_names]
        except ValueError:
            continue
        rows_t.append(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec)
        for rows, arr in ((rows_q, m.position), (rows_qd, m.velocity), (rows_e, m.effort)):
            a = list(arr)
            rows.append([a[i] for i in idx] if len(a) == len(m.name) else [math.nan] * n)
    t = np.array(rows_t)
    order = np.argsort(t, kind="stable")
    out = {"t_s": t[order]}
    for key, rows in (("q", rows_q), ("qd", rows_qd), ("effort", rows_e)):
        out[key] = np.array(rows, dtype=float).reshape(-1, n)[order]
    return out


def trajectory_arrays(msg: Any) -> dict[str, np.ndarray]:
    """JointTrajectory -> t_s (n,), q, qd, u (n, 3)."""
    t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in msg.points])
    return {
        "t_s": t,
        "q": np.array([list(p.positions) for p in msg.points]),
        "qd": np.array([list(p.velocities) for p in msg.points]),
        "u": np.array([list(p.effort) for p in msg.points]),
    }


def planned_force_n(msg: Any, payload_kg: float | None, robot: Any = None) -> list[float] | None:
    """The constant EE force (N) the first plan was made for, read off its trajectory as the
    tracker reads it (``purpose_control.tvlqr.planned_external_force``: inverse dynamics less the
    feedforward, fitted as J' F); None for a gravity-only plan, and for another robot than the
    reference arm (the summary leaves it out)."""
    if robot is not None or msg is None or payload_kg is None:
        return None
    from purpose_control.reference import Reference
    from purpose_control.tvlqr import planned_external_force

    f = planned_external_force(Reference.from_joint_trajectory(msg), float(payload_kg))
    return None if f is None else [float(v) for v in f]


# --------------------------------------------------------------------------------------------
# Summary (pure)
# --------------------------------------------------------------------------------------------


def _rms_torque_nm(t_s: np.ndarray, u: np.ndarray) -> float:
    """sqrt(mean over joints of the time-mean of u_j^2), the planner's definition."""
    if len(t_s) < 2:
        return math.nan
    dt = np.diff(t_s)
    ms = (dt[:, None] * u[:-1] ** 2).sum(axis=0) / max(t_s[-1] - t_s[0], 1e-12)
    return float(np.sqrt(np.mean(ms)))


# Counters that say a deadline was missed: (source, counter, realtime only) -> meaning.
DEADLINE_COUNTERS = {
    ("driver", "deadline_misses", True): "real-time ticks run more than one period late",
    ("driver", "late_commands", False): "steps that applied a command older than the designed delay",
    ("driver", "lockstep_timeouts", False): "sim: steps taken after a hold for the tracker's command timed out",
    ("driver", "watchdog_trips", False): "no fresh command within the watchdog time",
    ("tracker", "late_ticks", True): "states arriving more than 1.5 ms apart (wall clock)",
    ("tracker", "missed_stamps", False): "1 ms stamps skipped in the driver's stream",
}


def deadline_misses(end: tuple[dict[str, Any] | None, dict[str, Any] | None],
                    start: tuple[dict[str, Any] | None, dict[str, Any] | None] = (None, None),
                    realtime: bool = True) -> dict[str, int]:
    """Deadline counters (driver diagnostics, tracker status) counted between ``start`` and ``end``.

    In simulated time the wall-clock counters (``realtime only``) are left out: the lockstep
    loop has no wall-clock deadline.
    """
    out: dict[str, int] = {}
    for source, name, rt_only in DEADLINE_COUNTERS:
        if rt_only and not realtime:
            continue
        i = 0 if source == "driver" else 1
        counters = (end[i] or {}).get("counters")
        if isinstance(counters, dict) and isinstance(counters.get(name), int):
            out[f"{source}.{name}"] = int(counters[name]) - _counter(start[i], name)
    return out


def summarise(
    task: str,
    req: dict[str, Any],
    result: dict[str, Any],
    ref: dict[str, np.ndarray],
    joints: dict[str, np.ndarray],
    cmds: dict[str, np.ndarray],
    t0_s: float,
    t_hold_s: float | None,
    driver_diag: dict[str, Any] | None,
    tracker_status: dict[str, Any] | None,
    tol_m: float = TARGET_TOLERANCE_M,
    realtime: bool = True,
    counters_at_start: tuple[dict[str, Any] | None, dict[str, Any] | None] = (None, None),
    robot: Any = None,
) -> dict[str, Any]:
    """Planned vs measured figures of one run.

    Args:
        ref: the published trajectory (t_s from 0, q, qd, u).
        joints: measured /joint_states (t_s, q, qd, effort) in the driver's time base.
        cmds: /sea/torque_command (t_s, effort).
        t0_s: execution start in the driver's time base; t_hold_s: when the tracker switched to holding.
        driver_diag, tracker_status: the last ones of the run; counters_at_start: the ones at the
            execution start (deadline counters are reported as the difference).
        realtime: False in simulated time (wall-clock deadline counters left out).
        robot: the run's ``RobotModel`` (run_stack --robot; None: the reference arm): joint count,
            EE kinematics (2-D planar, 3-D spatial), actuators; ``robot`` and ``joint_names`` in the
            summary name it.
    """
    m = result.get("metrics", {})
    n = int(ref["q"].shape[1]) if ref["q"].ndim == 2 else 3
    T = float(ref["t_s"][-1])
    in_exec = (joints["t_s"] >= t0_s) & (joints["t_s"] <= t0_s + T)
    tj, qj, qdj, ej = (joints[k][in_exec] for k in ("t_s", "q", "qd", "effort"))
    cm = (cmds["t_s"] >= t0_s) & (cmds["t_s"] <= t0_s + T)
    tc, ec = cmds["t_s"][cm], cmds["effort"][cm]
    summary: dict[str, Any] = {
        "task": task,
        "request_id": result["request_id"],
        "payload_kg": result.get("payload_kg"),
        "solve_time_s": result.get("solve_time_s"),
        "plan_wall_s": result.get("plan_wall_s"),
        "trajectory_build_s": result.get("trajectory_build_s"),
        "n_points": result.get("n_points"),
        "planned_duration_s": m.get("duration_s", T),
        "executed_duration_s": None if t_hold_s is None else t_hold_s - t0_s,
        "samples_in_execution": int(in_exec.sum()),
        "planned_peak_abs_torque_nm": m.get("peak_abs_torque_nm"),
        "planned_rms_torque_nm": m.get("rms_torque_nm"),
        "measured_peak_abs_torque_nm": np.abs(ej).max(axis=0).tolist() if len(ej) else None,
        "measured_rms_torque_nm": _rms_torque_nm(tj, ej) if len(ej) > 1 else None,
        "commanded_peak_abs_torque_nm": np.abs(ec).max(axis=0).tolist() if len(ec) else None,
        "commanded_rms_torque_nm": _rms_torque_nm(tc, ec) if len(ec) > 1 else None,
        # the expected external force on the EE the request was planned for (N; None: gravity only)
        "external_force_n": req.get("external_force_n"),
    }
    if len(tj):
        q_ref = np.stack([np.interp(tj - t0_s, ref["t_s"], ref["q"][:, i]) for i in range(n)], axis=1)
        err = qj - q_ref
        summary["rms_tracking_error_rad"] = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
        summary["max_abs_tracking_error_rad"] = np.abs(err).max(axis=0).tolist()
    after = joints["t_s"] >= t0_s
    p_all = _graph.ee_position_m(joints["q"][after], robot)
    t_all = joints["t_s"][after] - t0_s
    if robot is not None:
        summary["robot"] = {"name": robot.name, "urdf": robot.urdf_path, "actuators": robot.actuators_path,
                            "n_joints": robot.n_joints, "planar": robot.planar is not None}
    summary["joint_names"] = list(JOINT_NAMES if robot is None else robot.joint_names)
    if task != "fast" and len(p_all):
        target = np.array(run_target_m(req, result, robot), dtype=float)
        dist = np.linalg.norm(p_all - target, axis=1)
        summary["target_m"] = target.tolist()
        summary["planned_final_ee_error_m"] = m.get("target_error_m")
        summary["measured_final_ee_position_m"] = p_all[-1].tolist()
        summary["measured_final_ee_error_m"] = float(dist[-1])
        summary["measured_ee_error_at_plan_end_m"] = float(np.interp(T, t_all, dist))
        outside = np.nonzero(dist > tol_m)[0]
        reached = (
            (t_all[outside[-1] + 1] if outside[-1] + 1 < len(t_all) else None) if len(outside) else t_all[0]
        )
        summary["measured_time_to_target_s"] = None if reached is None else float(reached)
        summary["target_tolerance_m"] = tol_m
    if len(p_all):
        # The measured spring torque against the actuators' torque-speed envelope at the measured
        # speed (zero acceleration), over the execution and the settling after it (a braking spike
        # at the end shows here): the largest excess per joint, Nm and % of the continuous torque.
        # (envelope_excess reads only the actuators, which a RobotModel has too)
        arm: Any = REFERENCE_ROBOT if robot is None else robot
        u_max = np.asarray(REFERENCE_ROBOT.u_max if robot is None else robot.u_max_nm, dtype=float)
        excess = envelope_excess(arm, joints["effort"][after], joints["qd"][after], np.zeros(n))
        worst = np.maximum(excess.max(axis=0), 0.0)
        summary["envelope_excess_max_nm"] = worst.tolist()
        summary["envelope_excess_max_pct"] = (100.0 * worst / u_max).tolist()
        summary["measured_peak_abs_torque_with_settling_nm"] = np.abs(joints["effort"][after]).max(axis=0).tolist()
    release = m.get("release")
    if task == "fast" and len(tj) and isinstance(release, dict) and release.get("time_s") is not None:
        # a throw that brakes after the release: measured at the planned release time
        tr_s = float(release["time_s"])
        v_all = _graph.ee_velocity_mps(joints["q"][after], joints["qd"][after], robot)
        i_rel = int(np.argmin(np.abs(t_all - tr_s)))
        summary["planned_release"] = {k: release.get(k) for k in ("time_s", "speed_mps", "angle_deg")}
        summary["measured_release_speed_mps"] = float(np.linalg.norm(v_all[i_rel]))
        summary["measured_release_angle_deg"] = _direction_deg(v_all[i_rel])
        summary["measured_release_sample_offset_s"] = float(t_all[i_rel] - tr_s)
        if m.get("release_speed_bound_mps") is not None:
            summary["release_speed_bound_mps"] = m.get("release_speed_bound_mps")
    if task == "fast" and len(tj):
        v = _graph.ee_velocity_mps(qj, qdj, robot)
        speed = np.linalg.norm(v, axis=1)
        i_end = int(np.argmin(np.abs(tj - (t0_s + T))))
        planned_v = m.get("ee_final_velocity_mps")
        summary["planned_final_ee_speed_mps"] = None if planned_v is None else float(np.linalg.norm(planned_v))
        summary["planned_final_ee_direction_deg"] = (
            None if planned_v is None else _direction_deg(planned_v)
        )
        summary["measured_final_ee_speed_mps"] = float(speed[i_end])
        summary["measured_final_ee_direction_deg"] = _direction_deg(v[i_end])
        summary["measured_peak_ee_speed_mps"] = float(speed.max())
        summary["measured_time_of_peak_speed_s"] = float(tj[int(np.argmax(speed))] - t0_s)
        summary["measured_final_sample_offset_s"] = float(tj[i_end] - (t0_s + T))
    summary["deadline_misses"] = deadline_misses((driver_diag, tracker_status), counters_at_start, realtime)
    return summary


def _direction_deg(v: Any) -> float:
    """The direction of an EE velocity, deg: from +x toward +y (up) for a planar arm; for a
    spatial one (3 components) its elevation above the horizontal x-y plane (z up)."""
    v = [float(x) for x in v]
    if len(v) == 3:
        return math.degrees(math.atan2(v[2], math.hypot(v[0], v[1])))
    return math.degrees(math.atan2(v[1], v[0]))


def run_target_m(req: dict[str, Any], result: dict[str, Any], robot: Any = None) -> list[float]:
    """The EE target the run is judged by: the request's ``target_m``; without one, the reference
    arm's upright target, or for another robot the planner's (its result's ``metrics.target_m``, else
    the plan's final EE position ``metrics.ee_final_position_m``: the planner ends at its target)."""
    if "target_m" in req:
        return [float(v) for v in req["target_m"]]
    if robot is None:
        return list(UPRIGHT_TARGET_M)
    m = result.get("metrics", {})
    for key in ("target_m", "ee_final_position_m"):
        if isinstance(m.get(key), list):
            return [float(v) for v in m[key]]
    raise GraphError("the planner's result names no target (metrics.target_m) for this robot: give --target")


def _fmt(x: Any, unit: str = "", nd: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, list):
        return "[" + ", ".join(f"{v:.{nd}g}" if isinstance(v, float) else str(v) for v in x) + "]" + unit
    if isinstance(x, float):
        return f"{x:.{nd}g}{unit}"
    return f"{x}{unit}"


def format_summary(s: dict[str, Any]) -> str:
    """The summary as the table printed at the end of a run."""

    def g(key: str, unit: str = "", nd: int = 3) -> str:
        return _fmt(s.get(key), unit, nd)

    lines = [
        f"summary of {s['task']} (request {s['request_id']}, payload {g('payload_kg', ' kg')}, "
        f"solve {g('solve_time_s', ' s')}, {s['n_points']} trajectory points)",
        f"  duration           planned {g('planned_duration_s', ' s', 4)}   "
        f"executed {g('executed_duration_s', ' s', 4)}",
        f"  peak |torque|      planned {g('planned_peak_abs_torque_nm', ' Nm')}   "
        f"measured {g('measured_peak_abs_torque_nm', ' Nm')}   "
        f"commanded {g('commanded_peak_abs_torque_nm', ' Nm')}",
        f"  RMS torque         planned {g('planned_rms_torque_nm', ' Nm')}   "
        f"measured {g('measured_rms_torque_nm', ' Nm')}   commanded {g('commanded_rms_torque_nm', ' Nm')}",
        f"  tracking error     RMS {g('rms_tracking_error_rad', ' rad')}   "
        f"max |e| {g('max_abs_tracking_error_rad', ' rad')}",
    ]
    if "measured_final_ee_error_m" in s:
        lines.append(
            f"  final EE error     planned {g('planned_final_ee_error_m', ' m')}   "
            f"measured {g('measured_final_ee_error_m', ' m')} "
            f"(at plan end {g('measured_ee_error_at_plan_end_m', ' m')}), "
            f"within {s['target_tolerance_m']} m after {g('measured_time_to_target_s', ' s')}"
        )
    if "measured_release_speed_mps" in s:
        rel = s.get("planned_release") or {}
        lines.append(
            f"  release            planned {_fmt(rel.get('speed_mps'), ' m/s')} "
            f"at {_fmt(rel.get('angle_deg'), ' deg')} "
            f"(t = {_fmt(rel.get('time_s'), ' s')}; envelope bound {g('release_speed_bound_mps', ' m/s')})   "
            f"measured {g('measured_release_speed_mps', ' m/s')} at {g('measured_release_angle_deg', ' deg')}"
        )
    if "measured_replanned_release_speed_mps" in s:
        lines.append(
            f"  re-planned release at t = {g('replanned_release_time_s', ' s')} (the segment in force; planned at "
            f"the task's angle): measured {g('measured_replanned_release_speed_mps', ' m/s')} at "
            f"{g('measured_replanned_release_angle_deg', ' deg')}"
        )
    if "envelope_excess_max_nm" in s:
        lines.append(
            f"  torque envelope    largest excess of the measured spring torque "
            f"{g('envelope_excess_max_nm', ' Nm', 2)} "
            f"({g('envelope_excess_max_pct', ' %', 2)} of the continuous torque), peak |torque| with settling "
            f"{g('measured_peak_abs_torque_with_settling_nm', ' Nm')}"
        )
    if "measured_final_ee_speed_mps" in s and "measured_release_speed_mps" not in s:
        lines.append(
            f"  final EE speed     planned {g('planned_final_ee_speed_mps', ' m/s')} "
            f"at {g('planned_final_ee_direction_deg', ' deg')}   "
            f"measured {g('measured_final_ee_speed_mps', ' m/s')} "
            f"at {g('measured_final_ee_direction_deg', ' deg')}   "
            f"(peak {g('measured_peak_ee_speed_mps', ' m/s')})"
        )
    if s.get("external_force_n") is not None or s.get("planned_external_force_n") is not None:
        lines.append(f"  external force     requested {g('external_force_n', ' N')}   planned for (the tracker's fit "
                     f"of the plan) {g('planned_external_force_n', ' N')}")
    if "clock" in s:
        paced = (f"paced at {_fmt(s.get('sim_speed_target'))}x" if s.get("sim_speed_target") != 0
                 else "unpaced (as fast as possible)")
        clock = {"sim": f"simulated, {paced}",
                 "lockstep": "simulated, lockstep", "realtime": "real time"}.get(s["clock"], s["clock"])
        line = f"  clock              {clock}: achieved real-time factor {g('real_time_factor')}"
        if "command_delay_mean_ticks" in s:
            line += (f", command delay mean {g('command_delay_mean_ticks', '', 2)} / "
                     f"max {g('command_delay_max_ticks')} ticks")
        lines.append(line)
    if s.get("scenario"):
        fig = s.get("scenario_figures") or {}
        ev = "; ".join(f"{e['kind']} {e['values']} sent at {_fmt(e.get('sent_at_s'), ' s')}, applied at "
                       f"{_fmt(e.get('applied_at_s'), ' s')}" for e in fig.get("events", []))
        lines.append(f"  scenario           {s['scenario']}: {ev or 'no event sent'}; final EE error to "
                     f"{s.get('final_target_m')} {_fmt(s.get('final_ee_error_m'), ' m')}; largest deviation "
                     f"from the plan {_fmt(fig.get('max_deviation_from_plan_m'), ' m')}")
    rp = s.get("replan")
    if isinstance(rp, dict) and rp.get("enabled") is False:
        lines.append("  re-planning        off (open loop: plan once, TV-LQR)")
    elif isinstance(rp, dict):
        lat = rp.get("latency_s") or {}
        lines.append(
            f"  re-planning        {rp.get('segments_published')} segments published "
            f"({_fmt(rp.get('rate_hz'), ' Hz', 2)}), {rp.get('count')} spliced in, {rp.get('dropped')} dropped late; "
            f"state -> ready p50 {_fmt(lat.get('p50'), ' s')} p99 {_fmt(lat.get('p99'), ' s')}; "
            f"largest splice jump {_fmt(rp.get('max_splice_jump_rad'), ' rad', 4)}"
        )
    misses = s["deadline_misses"]
    reported = ", ".join(f"{k} = {v}" for k, v in misses.items())
    lines.append("  deadline misses    " + (reported or "n/a (not reported)"))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


class Progress:
    """One status line: rewritten in place on a terminal, a line per second otherwise."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self._last = 0.0
        self._text = ""

    def show(self, text: str) -> None:
        now = time.monotonic()
        if self.tty:
            sys.stderr.write("\r" + text.ljust(len(self._text)))
            sys.stderr.flush()
            self._text = text
        elif now - self._last >= PROGRESS_PERIOD_S:
            print(text, file=sys.stderr, flush=True)
            self._last = now

    def done(self, text: str | None = None) -> None:
        if self.tty and self._text:
            sys.stderr.write("\r" + " " * len(self._text) + "\r")
        self._text = ""
        self._last = 0.0
        if text:
            print(text, file=sys.stderr, flush=True)


def _counter(st: dict[str, Any] | None, name: str) -> int:
    counters = (st or {}).get("counters")
    v = counters.get(name) if isinstance(counters, dict) else None
    return int(v) if isinstance(v, int) else 0


def _tracker_state(st: dict[str, Any] | None) -> str | None:
    if st is None:
        return None
    v = st.get("state", st.get("mode"))
    return str(v) if v is not None else None


def _status_stamp_s(st: dict[str, Any]) -> float | None:
    for key in ("stamp_s", "t_s", "time_s"):
        v = st.get(key)
        if isinstance(v, int | float) and not isinstance(v, bool):
            return float(v)
    return None


def _reference_time_s(st: dict[str, Any]) -> float | None:
    """Time since the trajectory's start in a tracker status (``trajectory.t_s``), s."""
    traj = st.get("trajectory")
    v = traj.get("t_s") if isinstance(traj, dict) else None
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


class Stack:
    """Starts, watches and stops the children; every wait checks that they are alive."""

    placement: Any = None  # --split-hosts: purpose_tools/netns.py Placement (host of each child)

    def __init__(self, args: argparse.Namespace, log_dir: Path) -> None:
        self.args = args
        self.log_dir = log_dir
        self.env = localhost.child_env(args.domain_id)
        self.children: list[Child] = []
        self.progress = Progress()
        self.restarter: Any = None  # --restart-failed: purpose_tools/restart.py's Restarter

    def start(self, name: str, cmd: list[str]) -> Child:
        placement = getattr(self, "placement", None)
        run_cmd, env = placement.place(name, cmd) if placement is not None else (cmd, self.env)
        c = _graph.start_child(name, run_cmd, env, self.log_dir)
        self.children.append(c)
        print(f"started {name} (pid {c.pid}): {' '.join(cmd[1:])}", file=sys.stderr)
        return c

    def check_alive(self) -> None:
        for c in list(self.children):
            if not c.alive():
                if self.restarter is not None and self.restarter.handle(self, c):
                    continue  # restarted and recovered (--restart-failed)
                self._hold_after_death(c)
                raise GraphError(f"{c.name} died (exit code {c.proc.returncode}); last output:\n{c.tail()}")

    def _hold_after_death(self, dead: Child) -> None:
        """Keep the live children running ``--dead-child-hold`` s before the ordered shutdown."""
        hold_s = float(getattr(self.args, "dead_child_hold", DEAD_CHILD_HOLD_S))
        if hold_s > 0.0 and any(c.alive() for c in self.children):
            print(f"{dead.name} died: the other nodes keep running for {hold_s:g} s before the shutdown",
                  file=sys.stderr)
            time.sleep(hold_s)

    def wait_for(
        self,
        what: str,
        cond: Callable[[], bool],
        timeout_s: float,
        progress: Callable[[float], str] | None = None,
    ) -> None:
        t0 = time.monotonic()
        while not cond():
            self.check_alive()
            if getattr(self, "placement", None) is not None:
                self.placement.check_link(what)  # --split-hosts: the link to the real-time host
            elapsed = time.monotonic() - t0
            if elapsed > timeout_s:
                self.progress.done()
                raise GraphError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            if progress is not None:
                self.progress.show(progress(elapsed))
            time.sleep(POLL_S)
        self.progress.done()

    def stop(self) -> dict[str, int | None]:
        codes = _graph.stop_children(self.children)
        for c in self.children:
            if c.escalated:
                print(f"warning: {c.name} needed {'+'.join(c.escalated)} to stop", file=sys.stderr)
        return codes


def run(args: argparse.Namespace) -> int:
    try:
        localhost.check_profile()
        split = _netns.workstation(args.domain_id) if getattr(args, "split_hosts", False) else None
    except (localhost.LoopbackProfileError, _netns.NetnsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_NETWORK
    request_id = f"run_stack-{os.getpid()}-{int(time.time())}"
    try:
        load_run_robot(args)
    except RobotArgumentError as exc:
        print(f"run_stack: bad robot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        req = build_request(args, request_id)
    except RobotArgumentError as exc:
        print(f"run_stack: bad robot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (msgs_json.MessageError, OSError) as exc:
        print(f"error: bad planning request: {exc}", file=sys.stderr)
        return EXIT_USAGE
    task = req.get("task", "strong")
    if args.bag is not None:
        if args.bag.exists():
            print(f"error: bag folder {args.bag} exists already", file=sys.stderr)
            return EXIT_USAGE
    try:  # before any DDS configuration: reading the tables imports the node modules
        check_robot_support(child_commands(args, req))
    except RobotArgumentError as exc:
        print(f"run_stack: bad robot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        check_child_parameters(child_commands(args, req))
    except ValueError as exc:
        print(f"run_stack: invalid node parameter: {exc}", file=sys.stderr)
        return EXIT_USAGE
    keep_logs = args.log_dir is not None
    log_dir = args.log_dir or Path(tempfile.mkdtemp(prefix="run_stack_"))

    if split is not None:
        split.configure()
    else:
        localhost.configure(args.domain_id)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    def on_term(signum: int, frame: Any) -> None:
        raise Interrupted(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_term)
    signal.signal(signal.SIGTERM, on_term)

    stack = Stack(args, log_dir)
    stack.placement = _SPLIT["placement"] = split  # --split-hosts: children on their hosts
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    monitor = make_monitor(rclpy)()
    if args.restart_failed:
        from purpose_tools import restart as _restart

        stack.restarter = _restart.Restarter(args, monitor, req)
    executor = SingleThreadedExecutor()
    executor.add_node(monitor)
    spinner = threading.Thread(target=executor.spin, name="spin", daemon=True)
    spinner.start()
    code = EXIT_FAILED
    summary: dict[str, Any] | None = None
    try:
        summary = _run_steps(args, stack, monitor, req, task)
        code = EXIT_OK
    except Interrupted as exc:
        stack.progress.done(f"interrupted ({exc}): stopping every node")
        code = EXIT_INTERRUPTED
    except GraphError as exc:
        stack.progress.done(f"error: {exc}")
        code = EXIT_NETWORK if isinstance(exc, LoopbackViolation) else EXIT_FAILED
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # finish the shutdown even on a second Ctrl-C
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        codes = stack.stop()
        monitor.stop_streams()
        executor.shutdown()
        spinner.join(timeout=5.0)  # a daemon thread left inside rclpy aborts the interpreter at exit
        monitor.destroy_node()
        rclpy.try_shutdown()
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    print("exit codes: " + ", ".join(f"{k} {v}" for k, v in codes.items()), file=sys.stderr)
    bad_exit = {k: v for k, v in codes.items() if v not in (0, None)}
    if code == EXIT_OK and bad_exit:
        print(f"warning: nodes did not exit cleanly: {bad_exit}", file=sys.stderr)
    recorder = next((c for c in stack.children if c.name == "recorder"), None)
    if recorder is not None:
        print(f"recorder output:\n{recorder.tail(40)}", file=sys.stderr)
        rec_json = log_dir / "record_summary.json"
        if rec_json.exists():
            rec_summary = json.loads(rec_json.read_text())
            if summary is not None:
                summary["recorder"] = rec_summary
            tail = lost_tail(rec_summary, monitor.diagnostics_last)
            if tail:  # the counter checks compare reports the bag holds: a lost tail has none
                rec_summary.setdefault("lost", {})["/joint_states (tail)"] = tail
                rec_summary.setdefault("counter_checks", []).append(
                    {"topic": "/joint_states (tail)", "lost": tail, "published": tail,
                     "counter": "the driver's last /sea/diagnostics stamp seen by run_stack"})
            if rec_summary.get("lost"):  # the bag misses messages of a 1 kHz stream (record.py)
                lost = "; ".join(f"{c['topic']}: {c['lost']} of {c['published']} lost ({c['counter']})"
                                 for c in rec_summary.get("counter_checks", []) if c.get("lost", 0) > 0)
                counts = ", ".join(f"{t} {e.get('count')}" for t, e in sorted(rec_summary["topics"].items()))
                print(f"error: the recording lost messages: {lost}\nrecorded: {counts}", file=sys.stderr)
                if code == EXIT_OK:
                    code = EXIT_FAILED
    if summary is not None:
        print(format_summary(summary))
        summary["exit_codes"] = codes
        if stack.restarter is not None:
            summary["restarts"] = stack.restarter.events
        summary["pids"] = {c.name: c.pid for c in stack.children}
        if args.summary_json is not None:
            args.summary_json.write_text(
                json.dumps(_nan_to_none(summary), indent=2, allow_nan=False, default=_json_default)
            )
    if (
        code == EXIT_OK
        and args.bag is not None
        and not args.no_analyze
    ):
        import subprocess

        cmd = [
            _graph.PYTHON,
            "-m",
            "purpose_tools.analyze_bag",
            str(args.bag),
            "--plot",
            str(args.bag / "analysis.png"),
        ]
        model = getattr(args, "robot_model", None)
        if model is not None:  # the run's robot: its joints, kinematics and actuators
            cmd += ["--robot", model.urdf_path, "--actuators", model.actuators_path]
        print(f"running {' '.join(cmd[1:])}", file=sys.stderr)
        rc = subprocess.run(cmd, env=localhost.child_env(args.domain_id), check=False, timeout=300).returncode
        if rc != 0:
            print(f"warning: analyze_bag.py exited with {rc}", file=sys.stderr)
    if code == EXIT_OK and summary is not None:
        failure = outcome_failure(summary, args.target_tolerance)
        if failure:
            print(f"error: {failure}", file=sys.stderr)
            code = EXIT_FAILED
    if code != EXIT_OK or keep_logs:
        print(f"logs of the nodes: {log_dir}", file=sys.stderr)
    else:
        remove_temporary_log_dir(log_dir)
    return code


def remove_temporary_log_dir(log_dir: Path) -> None:
    """Delete run_stack's own temporary log folder after a successful run: the nodes' logs and
    whatever else the run left there (the recorder's summary with ``--bag``)."""
    shutil.rmtree(log_dir)


def outcome_failure(summary: dict[str, Any], target_tolerance_m: float) -> str | None:
    """Why a run that went through every step still failed its task, or None.

    strong / blend: the arm must end within ``target_tolerance_m`` of the target after settling.
    (fast: the release undershoots the planned speed where the motors' back-EMF limits joint 1,
    as the paper reports for its own fast run, so no pass/fail threshold is applied.)
    """
    err = summary.get("final_ee_error_m", summary.get("measured_final_ee_error_m"))
    if err is not None and not err <= target_tolerance_m:
        return (f"the arm ended {err:.3f} m from the target, more than --target-tolerance "
                f"{target_tolerance_m} m (see the tracking error and deadline misses above)")
    return None


def _nan_to_none(x: Any) -> Any:
    """A figure that could not be measured (NaN, e.g. after a restart cut the streams) is null in JSON."""
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_nan_to_none(v) for v in x]
    if isinstance(x, float | np.floating) and not math.isfinite(float(x)):
        return None
    if isinstance(x, np.ndarray):
        return _nan_to_none(x.tolist())
    return x


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _run_steps(
    args: argparse.Namespace,
    stack: Stack,
    monitor: Any,
    req: dict[str, Any],
    task: str,
) -> dict[str, Any]:
    t_start = time.monotonic()
    scenario = _scenarios.SCENARIOS[args.scenario] if getattr(args, "scenario", None) else None
    if scenario is not None:
        monitor.make_scenario_publishers()
    model = getattr(args, "robot_model", None)
    if model is not None:
        monitor.joint_names = tuple(model.joint_names)
        print(f"robot: {model.name} ({model.n_joints} joints, {'planar' if model.planar is not None else 'spatial'}; "
              f"{model.urdf_path}, {model.actuators_path})", file=sys.stderr)
    for name, cmd in child_commands(args, req).items():
        stack.start(name, cmd)

    def graph_up() -> bool:
        st = monitor.planner_status
        return (
            st is not None
            and st["state"] in ("ready", "busy")
            and monitor.count_publishers("/joint_states") > 0
            and monitor.count_publishers("/sea/torque_command") > 0
            and monitor.tracker_last is not None
            and monitor.count_subscribers("/planner/request") > 0
            and monitor.count_subscribers("/planner/trajectory") > 1
        )  # tracker (+ this node)

    def up_progress(el: float) -> str:
        st = monitor.planner_status
        return (
            f"starting the graph... {el:.0f} s (planner {st['state'] if st else 'not seen'}, "
            f"driver {'up' if monitor.count_publishers('/joint_states') else 'not seen'}, "
            f"tracker {_tracker_state(monitor.tracker_last) or 'not seen'})"
        )

    stack.wait_for("the graph to come up", graph_up, args.startup_timeout, up_progress)
    print(
        f"graph up after {time.monotonic() - t_start:.1f} s (planner warm-up "
        f"{monitor.planner_status.get('warm_up_s', 0):.1f} s)",
        file=sys.stderr,
    )
    check_loopback(_graph.group_pids([c.pid for c in stack.children]) + [os.getpid()])

    if args.bag is not None:
        before = monitor.count_subscribers("/joint_states")
        stack.start(
            "recorder",
            [_graph.PYTHON, "-m", "purpose_tools.record", "--out", str(args.bag),
             "--summary-json", str(stack.log_dir / "record_summary.json"),
             "--rt-priority", str(recorder_priority(args))],
        )
        stack.wait_for(
            "the recorder to subscribe",
            lambda: monitor.count_subscribers("/joint_states") > before,
            RECORDER_START_TIMEOUT_S,
        )
        time.sleep(0.5)  # its other subscriptions match within the same discovery round
        check_loopback(_graph.group_pids([c.pid for c in stack.children]))

    stack.wait_for(
        "the planner to see this node's request publisher",
        lambda: monitor.request_pub.get_subscription_count() > 0,
        10.0,
    )
    if scenario is not None:  # every event's topic has its subscriber (the target's: with --replan)
        topics = {ev.topic for ev in scenario.events if ev.topic != "/planner/target" or args.replan}
        stack.wait_for("the scenario's subscribers",
                       lambda: all(monitor.scenario_pubs[t][0].get_subscription_count() > 0 for t in topics), 10.0)
    rid = req["request_id"]
    t_req = time.monotonic()
    # statuses from here on count: a late result (this process stalled while planning) must not
    # hide an execution that already started
    n_status_at_request = len(monitor.tracker_status)
    rejected_at_request = _counter(monitor.tracker_last, "rejected")
    events = None
    if scenario is not None:  # from the request on: it sees the first executing status itself
        events = monitor.scenario_events = ScenarioEvents(
            monitor, scenario, args.sim_speed if args.sim_time and not args.lockstep else 1.0,
            priority=recorder_priority(args))
    monitor.send(req)
    print(f"sent request {json.dumps(req)}", file=sys.stderr)
    stack.wait_for(
        "the planning result",
        lambda: rid in monitor.results,
        args.plan_timeout,
        lambda el: f"planning... {el:.1f} s",
    )
    result = monitor.results[rid]
    if not result["ok"]:
        raise GraphError(f"planning failed: {result['status']}: {result['message']}")
    monitor.start_streams(dds_priority=recorder_priority(args))
    T = float(result["metrics"].get("duration_s", math.nan))
    print(
        f"plan ok after {time.monotonic() - t_req:.1f} s (solve {result['solve_time_s']:.2f} s, planner call "
        f"{result.get('plan_wall_s', math.nan):.2f} s, trajectory {result.get('trajectory_build_s', math.nan):.2f} s): "
        f"duration {T:.3f} s, {result.get('n_points')} points",
        file=sys.stderr,
    )
    stack.wait_for(
        "the trajectory",
        lambda: monitor.trajectory is not None and len(monitor.trajectory.points) == result.get("n_points"),
        30.0,
    )
    first_plan = monitor.trajectory
    ref = trajectory_arrays(first_plan)
    T = float(ref["t_s"][-1])

    def state_now() -> str | None:
        return _tracker_state(monitor.tracker_last)

    n_status_before = n_status_at_request
    rejected_before = rejected_at_request

    def executing_seen() -> bool:
        # A fault before this trajectory (e.g. a stale state at start-up) is left on accepting it;
        # a rejection of it is final.
        last = monitor.tracker_last
        if _counter(last, "rejected") > rejected_before:
            raise GraphError(f"the tracker rejected the trajectory: {last.get('last_rejection')}")
        monitor.trim_streams(STREAM_KEEP_BEFORE_EXECUTION)
        return any(_tracker_state(s) == "executing" for _, s in monitor.tracker_status[n_status_before:])

    stack.wait_for(
        "the tracker to start executing",
        executing_seen,
        EXECUTION_START_TIMEOUT_S if getattr(args, "robot_model", None) is None else ROBOT_EXECUTION_START_TIMEOUT_S,
        lambda el: f"waiting for the tracker... {el:.1f} s (state {state_now()})",
    )
    wall_exec, first_exec = next(
        (w, s) for w, s in monitor.tracker_status[n_status_before:] if _tracker_state(s) == "executing"
    )
    diag_start = monitor.diagnostics_last
    t0 = _status_stamp_s(first_exec)
    ref_t = _reference_time_s(first_exec)
    if t0 is not None and ref_t is not None:
        t0 -= ref_t
    exec_wall_limit = max(60.0, 10.0 * T + 30.0)

    def holding() -> bool:
        st = state_now()
        if st == "fault":
            raise GraphError(f"tracker fault during execution: {monitor.tracker_last}")
        return st == "holding"

    def exec_progress(el: float) -> str:
        now = monitor.now_s
        t_exec = (now - t0) if (now is not None and t0 is not None) else el
        return f"executing t={min(max(t_exec, 0.0), T):.1f}/{T:.1f} s"

    stack.wait_for("the end of the execution (tracker holding)", holding, exec_wall_limit, exec_progress)
    # The first "holding" status, not the latest one when the 50 ms poll noticed it: faster than
    # real time the poll alone would add up to 0.1 s of simulated time to the executed duration.
    wall_hold, hold_st = next(
        ((w, st) for w, st in monitor.tracker_status[n_status_before:] if _tracker_state(st) == "holding"),
        (time.monotonic(), monitor.tracker_last),
    )
    t_hold = _status_stamp_s(hold_st) if hold_st else None
    settle_from = monitor.now_s or 0.0
    stack.wait_for(
        f"{args.settle} s of settling",
        lambda: (monitor.now_s or 0.0) >= settle_from + args.settle,
        30.0 + 5 * args.settle,
        lambda el: f"settling... {(monitor.now_s or 0.0) - settle_from:.1f}/{args.settle} s",
    )
    stack.check_alive()
    if events is not None:
        events.stop()
    monitor.stop_streams()
    joints = monitor.joint_samples()
    cmds = monitor.command_samples()
    if t0 is None:
        raise GraphError("no time base: tracker status carried no stamp and no joint state was seen")
    if len(joints["t_s"]) == 0:
        raise GraphError("no /joint_states were received during the run")
    print(
        f"execution done: {len(joints['t_s'])} joint states, {len(cmds['t_s'])} torque commands, "
        f"{monitor.diag_count} diagnostics received",
        file=sys.stderr,
    )
    summary = summarise(task, req, result, ref, joints, cmds, t0, t_hold, monitor.diagnostics_last,
                        monitor.tracker_last, realtime=not args.sim_time,
                        counters_at_start=(diag_start, first_exec), robot=getattr(args, "robot_model", None))
    summary["planned_external_force_n"] = planned_force_n(first_plan, summary.get("payload_kg"),
                                                          getattr(args, "robot_model", None))
    summary["clock"] = ("lockstep" if args.lockstep else "sim") if args.sim_time else "realtime"
    if args.sim_time and not args.lockstep:
        summary["sim_speed_target"] = args.sim_speed
    summary["execution_wall_s"] = wall_hold - wall_exec
    if t_hold is not None and wall_hold > wall_exec:
        summary["real_time_factor"] = (t_hold - t0) / (wall_hold - wall_exec)
    summary.update(command_delay(diag_start, monitor.diagnostics_last))
    # every run carries the replan block (open loop: nothing re-planned) and the final EE error
    summary["replan"] = replan_block(monitor.replan_status if getattr(args, "replan", False) else None,
                                     monitor.tracker_last, monitor.replan_segments)
    summary["replan"]["enabled"] = bool(getattr(args, "replan", False))
    if task == "fast" and summary["replan"]["enabled"]:
        summary.update(replanned_release(summary["replan"].get("planner"), monitor.tracker_last, joints, t0,
                                         getattr(args, "robot_model", None)))
    summary["scenario"] = None if scenario is None else scenario.name
    final_target = (scenario.final_target_m if scenario is not None
                    else tuple(run_target_m(req, result, getattr(args, "robot_model", None))))
    p_final = summary.get("measured_final_ee_position_m")
    summary["final_target_m"] = None if task == "fast" else list(final_target)
    summary["final_ee_error_m"] = (None if task == "fast" or p_final is None
                                   else _scenarios.final_error_m(p_final, final_target))
    if scenario is not None and events is not None:
        summary["scenario_figures"] = scenario_figures(scenario, events, monitor, joints, ref, t0)
        if getattr(args, "scenario_data", None) is not None:
            write_scenario_data(args.scenario_data, scenario, events, monitor, joints, ref, t0)
    return summary


class ScenarioEvents:
    """A thread that publishes a scenario's events at their reference times (s since the
    execution's start on the driver's clock).

    Started before the execution, it takes the tracker's statuses from its own reader (the
    monitor's ``scenario_status_in``, no executor in between) and blocks on it between them: the
    first ``executing`` status gives the start (``stamp_s - trajectory.t_s``), and the driver's
    clock now is the newest status's stamp extrapolated from its DDS source timestamp (when the
    tracker sent it, same host clock) at the expected real-time factor, at most 50 ms ahead. A
    starved orchestrator thus neither learns the start late from a backlog nor takes an old
    status for a new one (before: the start by the main thread's 50 ms poll, the clock from when
    the executor ran the status; docs/replanning.md, "Events on time"). An event due at 0 goes out
    as soon as the first executing status is taken. When an event reached the simulated arm is
    read back from the driver's diagnostics (``applied_at_s`` in the summary).

    Args:
        monitor: the run_stack node (``make_scenario_publishers`` called).
        scenario: purpose_tools.scenarios.Scenario.
        rate: the expected real-time factor of the driver's clock.
        priority: SCHED_FIFO priority of the thread (0: normal scheduling).
    """

    STATUS_WAIT_S = 0.02  # the longest block on the reader (to see a stop, and a due event between statuses)

    def __init__(self, monitor: Any, scenario: Any, rate: float, priority: int = 0) -> None:
        self.monitor, self.rate, self.priority = monitor, rate, priority
        self.schedule = _scenarios.Schedule(scenario.events)
        self.sent: list[dict[str, Any]] = []
        self.t0_s: float | None = None  # the execution's start on the driver's clock
        self.start_taken_after_s: float | None = None  # first executing status: sent by the tracker -> taken here
        self.start_received_after_s: float | None = None  # ... -> received by this process's DDS
        self.scheduling = "normal scheduling"
        self.statuses_taken = 0
        self.stage = "starting"  # where the thread is (a stop with events unsent says it)
        self._last: tuple[float, float] | None = None  # newest status: (stamp s, its source time s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scenario", daemon=True)
        self._thread.start()

    def _take_statuses(self) -> None:
        """Take every waiting status: the newest stamp and its source time; the start from the
        first executing one."""
        sub = self.monitor.scenario_status_in.sub
        while (r := sub.handle.take_message(sub.msg_type, True)) is not None:
            raw, info = r
            self.statuses_taken += 1
            try:
                st = json.loads(_scenarios.cdr_string(raw))
            except ValueError:
                continue
            stamp = _status_stamp_s(st)
            src_ns = info.get("source_timestamp") if isinstance(info, dict) else None
            if stamp is None or not isinstance(src_ns, int) or src_ns <= 0:
                continue
            if self._last is None or stamp >= self._last[0]:
                self._last = (stamp, 1e-9 * src_ns)
            if self.t0_s is None and _tracker_state(st) == "executing":
                ref_t = _reference_time_s(st)
                self.t0_s = stamp - (ref_t or 0.0)
                self.start_taken_after_s = time.time() - 1e-9 * src_ns
                rcv_ns = info.get("received_timestamp") if isinstance(info, dict) else None
                self.start_received_after_s = (1e-9 * (rcv_ns - src_ns) if isinstance(rcv_ns, int) and rcv_ns > 0
                                               else None)

    def _run(self) -> None:
        if self.priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0),
                                      os.sched_param(self.priority))
                self.scheduling = f"SCHED_FIFO {self.priority}"
            except (AttributeError, OSError) as exc:
                self.scheduling = f"SCHED_FIFO {self.priority} refused ({exc})"
        sub = self.monitor.scenario_status_in
        while not self._stop.is_set() and not self.schedule.done:
            self.stage = "taking statuses"
            self._take_statuses()
            self.stage = "waiting"
            if self.t0_s is not None and self._last is not None:
                now = _scenarios.predicted_stamp_s(self._last[0], self._last[1], time.time(), self.rate)
                for ev in self.schedule.due(now - self.t0_s):
                    self.stage = f"publishing {ev.kind}"
                    self.monitor.publish_event(ev)
                    wall = time.time()
                    self.sent.append({**ev.to_dict(), "sent_at_s": now - self.t0_s, "sent_wall_s": wall,
                                      "start_stamp_s": self.t0_s,
                                      "status_age_s": wall - self._last[1],
                                      "start_taken_after_s": self.start_taken_after_s,
                                      "start_received_after_s": self.start_received_after_s})
                    print(f"scenario: {ev.kind} {list(ev.values)} on {ev.topic} at t={now - self.t0_s:.3f} s "
                          f"(the start received {1e3 * (self.start_received_after_s or 0.0):.1f} ms and taken "
                          f"{1e3 * (self.start_taken_after_s or 0.0):.1f} ms after the tracker sent it; "
                          f"{self.scheduling})", file=sys.stderr)
                if self.schedule.done:
                    return
                # wake for the next due event (driver's time / rate) or the next status
                left = (self.schedule.pending[0].t_s - (now - self.t0_s)) / max(self.rate, 1e-3)
                sub.wait(min(max(left, 1e-3), self.STATUS_WAIT_S))
            else:
                sub.wait(self.STATUS_WAIT_S)

    def stop(self) -> None:
        if self._stop.is_set():
            return  # (stopped already: run_stack stops it after the settling and with the streams)
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self.schedule.pending:
            print(f"warning: scenario: {len(self.schedule.pending)} event(s) never sent (thread "
                  f"{'alive' if self._thread.is_alive() else 'ended'}, {self.stage}; {self.statuses_taken} "
                  f"tracker statuses taken, start {'seen' if self.t0_s is not None else 'not seen'})",
                  file=sys.stderr)


def scenario_record(events: ScenarioEvents, monitor: Any, joints: dict[str, np.ndarray],
                    ref: dict[str, np.ndarray], t0_s: float) -> Any:
    """What the run recorded, as plain data for purpose_tools/scenarios.py's figures."""
    return _scenarios.RunRecord(sent=list(events.sent), diag_history=list(monitor.diag_history),
                                statuses=[st for _, st in list(monitor.tracker_status)],
                                segments=list(monitor.segments), joints=joints, ref=ref, t0_s=t0_s)


def scenario_figures(scenario: Any, events: ScenarioEvents, monitor: Any, joints: dict[str, np.ndarray],
                     ref: dict[str, np.ndarray], t0_s: float) -> dict[str, Any]:
    """The scenario's figures (issue 14, item 4): purpose_tools/scenarios.py's, from the recorded data."""
    return _scenarios.figures(scenario, scenario_record(events, monitor, joints, ref, t0_s), REFERENCE_ROBOT)


def write_scenario_data(path: Path, scenario: Any, events: ScenarioEvents, monitor: Any,
                        joints: dict[str, np.ndarray], ref: dict[str, np.ndarray], t0_s: float) -> None:
    """The run's arrays for the figures (reference time: s since the execution's start)."""
    np.savez_compressed(path, **_scenarios.data_arrays(scenario, scenario_record(events, monitor, joints, ref, t0_s)))


def replanned_release(planner_side: dict[str, Any] | None, tracker_last: dict[str, Any] | None,
                      joints: dict[str, np.ndarray], t0_s: float, robot: Any = None) -> dict[str, Any]:
    """A re-planned throw (the fast task with --replan): its release is the one of the segment the
    tracker followed at the end (found by its splice among the planner's published segments), which
    moves with the re-planned durations; measured there. {} when it is the first plan's (or the
    segment is not known): the summary's release is then the first plan's."""
    ps = planner_side or {}
    traj = (tracker_last or {}).get("trajectory")
    first, releases = ps.get("first_start_s"), ps.get("segment_releases_s") or []
    if not isinstance(traj, dict) or first is None or not releases or tracker_last is None:
        return {}
    start = float(tracker_last["stamp_s"]) - float(traj["t_s"])
    match = [r for s, r in releases if abs(s - start) < 2e-3]
    if not match:
        return {}
    rel_s = float(match[-1]) - float(first)
    after = joints["t_s"] >= t0_s
    t_all = joints["t_s"][after] - t0_s
    if not len(t_all):
        return {}
    v_all = _graph.ee_velocity_mps(joints["q"][after], joints["qd"][after], robot)
    i = int(np.argmin(np.abs(t_all - rel_s)))
    return {"replanned_release_time_s": rel_s, "measured_replanned_release_speed_mps": float(np.linalg.norm(v_all[i])),
            "measured_replanned_release_angle_deg": _direction_deg(v_all[i])}


def replan_block(planner_side: dict[str, Any] | None, tracker_last: dict[str, Any] | None,
                 segments_seen: int) -> dict[str, Any]:
    """The summary's ``replan`` block (issue 14): count = segments that took over at the tracker
    (splices), rate_hz = the planner's publishing rate, latency_s = state (the planner planned
    from) to the segment ready at the tracker with its gains (its splice, state + lead, is when it
    is in force), dropped = segments ready only after their splice (never applied), the largest
    reference jump at a splice; plus the planner's own figures."""
    sp = (tracker_last or {}).get("splice") or {}
    ready = sp.get("ready_latency_s") or {}
    ps = planner_side or {}
    return {
        "count": int(sp.get("count", 0)),
        "rate_hz": ps.get("rate_hz"),
        "latency_s": {"p50": ready.get("p50"), "p99": ready.get("p99"), "max": ready.get("max"),
                      "n": ready.get("n", 0)},
        "dropped": int(sp.get("dropped_late", 0)),
        "max_splice_jump_rad": sp.get("max_jump_q_rad"),
        "max_splice_jump_ff_nm": sp.get("max_jump_u_nm"),
        "ready_margin_s": sp.get("ready_margin_s"),
        "stages_s": sp.get("stages_s"),
        "in_force_latency_s": sp.get("in_force_latency_s"),
        "dropped_stages_s": sp.get("dropped_stages_s"),
        "segments_published": segments_seen,
        "planner": ps,
    }


def command_delay(start: dict[str, Any] | None, end: dict[str, Any] | None) -> dict[str, Any]:
    """Mean command delay (ticks) between two driver diagnostics, and the driver's maximum so far.

    Empty if the driver does not report the timing counters (schema without them).
    """
    n = _counter(end, "commanded_steps") - _counter(start, "commanded_steps")
    if "commanded_steps" not in ((end or {}).get("counters") or {}) or n <= 0:
        return {}
    total = _counter(end, "command_delay_ticks_sum") - _counter(start, "command_delay_ticks_sum")
    return {"command_delay_mean_ticks": total / n, "command_delay_max_ticks": _counter(end, "command_delay_ticks_max")}


def check_loopback(pids: list[int]) -> None:
    """Fail unless every UDP socket of ``pids`` is bound to 127.0.0.1 (shared/docs/ros2-from-pip.md §3)."""
    try:
        if _SPLIT.get("placement") is not None:  # --split-hosts: 127.0.0.1 or the host's veth address
            print(_SPLIT["placement"].check_sockets(pids, LoopbackViolation), file=sys.stderr)
            return
        bad = _graph.nonlocal_udp_sockets(pids)
        n = _graph.udp_socket_count(pids)
    except GraphError as exc:
        print(f"warning: could not check the sockets: {exc}", file=sys.stderr)
        return
    if bad:
        raise LoopbackViolation("DDS sockets bound outside 127.0.0.1:\n  " + "\n  ".join(bad))
    print(f"loopback check: {n} UDP sockets of {len(pids)} processes, all on 127.0.0.1", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.split_hosts and not _netns.inside_workstation():  # create the hosts, run this again in purpose_ws
        return _netns.run_outside(sys.argv[1:] if argv is None else argv, "purpose_tools.stack")
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
