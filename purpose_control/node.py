"""ROS 2 shell of the tracker (``python -m purpose_control [--ros-args -p name:=value ...]``).

Topics (``docs/architecture.md``):

- ``/joint_states`` (sub, ``sensor_msgs/JointState``, 1 kHz, reliable, keep-last **2** on this
  reader: the freshest state matters, a backlog would only add delay): taken by the node's own
  1 kHz thread (no executor on this path, ``purpose_ros.fast_io``); the newest state waiting is
  answered by exactly one tick (event-driven: the driver is the clock master, as on a real-time
  bus), so real time and simulated time (``use_sim_time``, lockstep) work alike.
- ``/sea/torque_command`` (pub, ``sensor_msgs/JointState``, name + effort Nm): one per state,
  ``header.stamp`` = the stamp of the state it answers. Nothing is sent in fault.
- ``/planner/trajectory`` (sub, ``trajectory_msgs/JointTrajectory``, reliable, transient-local,
  depth 10), taken as raw bytes and handed to a worker process (decode, validate, TV-LQR gains);
  the result is activated at the next tick (start re-checked against that state).
- ``/tracker/status`` (pub, ``std_msgs/String`` JSON ``msgs_json/tracker_status.schema.json``):
  at ``status_rate_hz`` and on every change of state or reason, and on every rejection; its
  ``estimate`` carries the estimator's latest force, payload and observability.
- ``/estimated_ee_wrench`` (pub, ``geometry_msgs/WrenchStamped``, ``estimated_wrench_rate_hz`` of
  the states' time, default 100 Hz): the external end-effector force the momentum observer
  (:mod:`purpose_control.estimation`) estimates from every 5th state answered (q, qd and the
  spring torques in effort), world frame (``frame_id`` "world"), stamped with the state's stamp;
  force.z is 0 for a planar arm (a spatial one's fz is estimated), torque is 0. Sent in the slack
  after the answer, like the periodic status.

Two steady-clock timers (they run whatever the ROS clock does): the staleness check and the
status; they, the trajectory intake and the statuses on change run on the executor (main)
thread, the 1 kHz path on its own thread (``tracker_1khz``), the two sharing the tracker under a
lock. The node only translates messages: the state machine and control law are in
:mod:`purpose_control.tracker`.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import struct
import sys
import threading
import time
from array import array
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from purpose_ros import localhost, parent_watch
from purpose_ros.fast_io import (
    CdrError,
    JointStateEncoder,
    PolledSubscription,
    WrenchStampedEncoder,
    decode_joint_state,
    raise_dds_threads,
)
from purpose_ros.loop_publisher import LoopPublisher
from purpose_ros.params import (
    DEFAULT_LOG_LEVEL,
    InvalidParameter,
    Param,
    apply_log_level,
    build,
    declare_all,
    log_level_param,
    options_of,
    refuse_start,
    robot_parameters,
    watch_live,
)
from purpose_ros.shutdown import stopping_by_signal

localhost.configure()  # before rclpy is imported: loopback-only DDS

import rclpy  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.clock import Clock, ClockType, ROSClock  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.time import Time  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

import msgs_json  # noqa: E402
from purpose_control import gain_worker  # noqa: E402
from purpose_control.errors import NoCurrentState, StartMismatch  # noqa: E402
from purpose_control.estimation import EstimatorOptions, ExternalForceEstimator  # noqa: E402
from purpose_control.reference import UrdfArm, ValidationOptions  # noqa: E402
from purpose_control.tracker import Mode, PreparedTrajectory, Tracker, TrackerOptions  # noqa: E402
from purpose_control.tvlqr import LqrOptions  # noqa: E402
from purpose_robot.description import PAYLOAD_MAX_KG, REFERENCE_ROBOT, Robot  # noqa: E402

QOS_1KHZ = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
# The tracker's own reader of /joint_states keeps only the newest states: a controller answers
# the freshest state; after a stall a 100-deep backlog would be answered up to 100 ms late.
# (Lockstep is unaffected: there is one outstanding state at a time.)
QOS_STATE_IN = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE)
QOS_TRAJECTORY = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
QOS_STATUS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)

_T = TrackerOptions()
_E = EstimatorOptions()


# Every parameter, declared once, with its unit; defaults come from the core's options.
PARAMETERS: tuple[Param, ...] = (
    Param("robot_urdf", "",
          "the robot's URDF file (with robot_actuators; '' = the reference arm and its hand model; another "
          "robot's model is its URDF dynamics)"),
    Param("robot_actuators", "", "the robot's actuator file (YAML; with robot_urdf; '' = the reference arm)"),
    Param("payload_kg", float(_T.payload_kg), "nominal payload of the tracker's model (kg)",
          low=0.0, high=PAYLOAD_MAX_KG),
    Param("q_position", [float(v) for v in _T.lqr.q_position],
          "TV-LQR weight on position error per joint (1/rad^2, per 1 ms step): one value per joint of the robot "
          "(base to tip) or one for all; the default is the reference arm's; another robot left at it gets "
          "joint 1's value scaled by each joint's continuous torque rating u_max_j: x (u_max_j / 65 Nm)^1.17, "
          "the power that maps the reference arm's 65 / 36 Nm joints onto its tuned 2:1 weights, capped by "
          "its inertia (default_weights)", low=0.0),
    Param("q_velocity", [float(v) for v in _T.lqr.q_velocity],
          "TV-LQR weight on velocity error per joint (1/(rad/s)^2, per step; n values or one; another robot "
          "left at the default: scaled by the torque rating and capped as q_position)", low=0.0),
    Param("default_weights", "inertia",
          "how another robot left at the default q_position / q_velocity is weighted: 'torque_rating' (joint 1's "
          "value x (u_max_j / 65 Nm)^1.17), or 'inertia' (the default): that, at most 1e5 (q_velocity 1e2) x "
          "(I_j / 0.0025 kg m^2)^2 per joint, I_j = 1 / (M^-1)_jj (kg m^2) the joint's inertia with the others "
          "free at the start pose (every joint at 0 rad, clipped into its range) carrying payload_kg "
          "(docs/robot_model.md); the reference arm keeps its tuned weights either way",
          choices=("torque_rating", "inertia")),
    Param("r_torque", [float(v) for v in _T.lqr.r_torque],
          "TV-LQR weight on torque per joint (1/Nm^2, per step; > 0: the Riccati recursion inverts it; n values "
          "or one; another robot left at the default: joint 1's value on every joint)", low=1e-12),
    Param("stale_state_timeout_s", float(_T.stale_state_timeout_s),
          "wall-clock gap without /joint_states before fault (s)", low=1e-3, high=1e10),
    Param("start_tolerance_rad", float(_T.validation.start_tolerance_rad),
          "largest |q_ref(0) - q_measured| per joint to accept a trajectory (rad)", low=0.0, high=math.pi),
    Param("status_rate_hz", 50.0, "rate of /tracker/status (Hz; plus one on every change)", low=0.1, high=1000.0,
          read_only=False),
    Param("stale_check_rate_hz", 50.0,
          "rate of the staleness check while no state arrives (Hz, steady clock; the 1 kHz thread's "
          "longest wait)", low=1.0, high=1000.0, read_only=False),
    Param("realtime_priority", 0,
          "SCHED_FIFO priority 1..99 of the 1 kHz thread that answers the states (0: normal "
          "scheduling; refused without CAP_SYS_NICE: a warning, not a failure)", low=0, high=99),
    Param("dds_thread_priority", 0,
          "SCHED_FIFO priority 1..99 of this process's Fast DDS threads, which deliver the states "
          "(0: normal scheduling)", low=0, high=99),
    Param("timing_record_path", "",
          "if set: record every answered state (take and publish wall time, stamp) and write them to "
          "this .npz file at exit (bench/bench_graph_timing.py; '' = off)"),
    Param("timing_record_max_ticks", 1_200_000, "timing record: ticks kept at most (ticks, 20 min at 1 kHz)",
          low=0, high=100_000_000),
    Param("command_delay_ticks", int(_T.command_delay_ticks),
          "the loop's designed command delay (control periods; the driver's parameter of the same "
          "name): a command answering the state of tick k acts from tick k + d", low=0, high=5),
    Param("delay_compensation", bool(_T.delay_compensation),
          "predict the state command_delay_ticks ahead (the gain schedule's discrete model and the "
          "commands in flight) and answer for that time; false: answer for the state's own time"),
    Param("accept_trajectories_from_before_start", False,
          "execute a trajectory published before this tracker started (the latched topic replays the last "
          "plan to a late or restarted tracker); false: reject it as stale_trajectory"),
    Param("drop_late_trajectories", bool(_T.drop_late_trajectories),
          "re-planning (issue 14): a trajectory with a start stamp accepted at or after that stamp is dropped and "
          "counted (a splice missed is never applied late); false: it starts part-way"),
    Param("late_period_s", 1.5e-3,
          "a state arriving this long (wall clock) after the previous one is a late tick (s; not "
          "counted with use_sim_time)", low=1e-4, high=1.0, read_only=False),
    Param("estimated_wrench_rate_hz", 100.0,
          "rate of /estimated_ee_wrench in the states' time (Hz; 0: not published, the "
          "estimator still runs and the status carries its estimate)", low=0.0, high=1000.0, read_only=False),
    Param("estimator_every_n_states", 5,
          "run the estimator on every n-th state answered (5: 200 Hz at 1 kHz, a divisor of the wrench period; "
          "about 10 us a tick saved on the 1 kHz path; the observer integrates over the states' own time steps)",
          low=1, high=10),
    Param("estimator_gain_per_s", float(_E.observer_gain_per_s),
          "momentum observer bandwidth K_o (1/s): a force step shows 63 % after 1/K_o", low=1e-3, high=1e4,
          read_only=False),
    Param("estimator_payload_time_constant_s", float(_E.payload_time_constant_s),
          "forgetting time of the payload fit (s): the payload estimate follows a change within about this",
          low=1e-3, high=1e4, read_only=False),
    Param("estimate_payload", bool(_E.estimate_payload),
          "fit the payload (false: it stays at payload_kg and the observer reports everything as external force)"),
    log_level_param(),
)


@options_of(PARAMETERS)
@dataclass(frozen=True)
class TrackerParameters:
    """The tracker node's parameters as its core reads them (one field per row of ``PARAMETERS``)."""

    robot_urdf: str = ""
    robot_actuators: str = ""
    payload_kg: float = 6.0
    q_position: tuple[float, ...] = (200000.0, 200000.0, 100000.0)
    q_velocity: tuple[float, ...] = (200.0, 200.0, 100.0)
    default_weights: str = "inertia"
    r_torque: tuple[float, ...] = (1.0, 1.0, 1.0)
    stale_state_timeout_s: float = 0.2
    start_tolerance_rad: float = 0.05
    status_rate_hz: float = 50.0
    stale_check_rate_hz: float = 50.0
    realtime_priority: int = 0
    dds_thread_priority: int = 0
    timing_record_path: str = ""
    timing_record_max_ticks: int = 1200000
    command_delay_ticks: int = 1
    delay_compensation: bool = True
    accept_trajectories_from_before_start: bool = False
    drop_late_trajectories: bool = False
    late_period_s: float = 0.0015
    estimated_wrench_rate_hz: float = 100.0
    estimator_every_n_states: int = 5
    estimator_gain_per_s: float = 50.0
    estimator_payload_time_constant_s: float = 1.0
    estimate_payload: bool = True
    log_level: str = "info"


# Another robot's default weights: the reference arm's joint-1 weight times (u_max_j / 65 Nm) ** p,
# p = ln 2 / ln(65 / 36) = 1.17: the power that maps the reference arm's ratings (65, 65, 36 Nm)
# onto its tuned weights (2e5, 2e5, 1e5) exactly. Measured (docs/robot_model.md "In the graph"):
# p = 1 (1.11e5 on the 4-link arm's 36 Nm joints) ended 0.05 rad off at 1 kg, p = 1.17 5e-5 rad.
WEIGHT_REFERENCE_TORQUE_NM = 65.0
WEIGHT_TORQUE_POWER = math.log(2.0) / math.log(65.0 / 36.0)


# The inertia-aware bound (``default_weights`` 'inertia', docs/robot_model.md "An inertia-aware
# default"). On a joint of inertia I the LQR's position loop crosses over near (q / r)^(1/4) /
# sqrt(I) and its velocity gain moves the joint by K_d dt / I per tick, so a weight proportional to
# I^2 keeps both where a joint that is known to work has them. I is the joint's inertia with the
# other joints free, 1 / (M^-1)_jj (the other SEAs are springs, not rigid): for the 4-link arm's
# joint 4 it separates what tracks from what does not at 1e5 (0.0026 kg m^2 at 1 kg: tracks;
# 0.0023 at 0.5 kg: 0.04 rad off), where M_jj does not (the reference arm's joint 3 at 0 kg tracks
# at 1e5 with M_33 = 0.0147 kg m^2, the 4-link's joint 4 at 0.5 kg does not with 0.0158). A joint
# gets at most the reference arm's lightest default (1e5 / 1e2) x (I / WEIGHT_INERTIA_REF_KGM2)^2
# (the rating rule's weight if it is lower); WEIGHT_INERTIA_REF_KGM2 is the lightest joint measured
# to track at 1e5 (that joint at 1 kg), rounded down (bench/bench_tracker.py --weights). At 0 kg
# (0.0013 kg m^2) the bound is 2.8e4: without saturation from 1e4 to 3e4, its torque alternating
# tick to tick from 3e4, a 2 Hz swing of joints 3-4 growing below 1.2e4, a narrow window. The
# reference arm's lightest joint (0.0044 kg m^2 at 0 kg, more with a payload) is far above it, so
# the rule leaves the reference arm as it is.
WEIGHT_INERTIA_POWER = 2.0
WEIGHT_INERTIA_REF_KGM2 = 0.0025


def start_pose(robot: Robot | UrdfArm) -> np.ndarray:
    """Every joint at 0 rad, clipped into its range (the driver's default start), rad."""
    return np.clip(np.zeros(robot.n_joints), robot.q_min, robot.q_max)


def joint_inertias(robot: Robot | UrdfArm, payload_kg: float, q_rad: np.ndarray | None = None) -> np.ndarray:
    """Each joint's inertia with the other joints free, 1 / (M^-1)_jj (kg m^2), at ``q_rad``
    (default :func:`start_pose`) carrying ``payload_kg``."""
    from purpose_control.reference import arm_dynamics

    q = start_pose(robot) if q_rad is None else np.asarray(q_rad, dtype=float)
    mass = np.asarray(arm_dynamics(robot).mass(q, float(payload_kg)), dtype=float)
    return 1.0 / np.diag(np.linalg.inv(mass))


def inertia_weights(robot: Robot | UrdfArm, payload_kg: float, reference_weights: Sequence[float]) -> tuple[float, ...]:
    """The inertia bound of each joint: the smallest of ``reference_weights`` (the reference arm's
    defaults) x (I_j / ``WEIGHT_INERTIA_REF_KGM2``) ** ``WEIGHT_INERTIA_POWER``."""
    w = min(float(v) for v in reference_weights)
    return tuple(w * (float(i) / WEIGHT_INERTIA_REF_KGM2) ** WEIGHT_INERTIA_POWER
                 for i in joint_inertias(robot, payload_kg))


def _weights(name: str, v: tuple[float, ...], default: tuple[float, ...], u_max: tuple[float, ...],
             reference_arm: bool = True, scale_by_rating: bool = True,
             bound: tuple[float, ...] | None = None) -> tuple[float, ...]:
    """One weight per joint of the robot (``u_max``: its continuous torques, Nm).

    ``v`` as given: n values (one per joint, base to tip) or one for every joint. Left at the
    table's default (the reference arm's tuned weights) on another robot: joint 1's default times
    (u_max_j / ``WEIGHT_REFERENCE_TORQUE_NM``) ** ``WEIGHT_TORQUE_POWER`` (``scale_by_rating``; the
    position and velocity weights: a stronger joint held stiffer; on the reference arm itself the
    rule gives its tuned weights), at most ``bound`` per joint if given (:func:`inertia_weights`),
    or joint 1's value on every joint (the torque weight).

    Raises:
        InvalidParameter: another count, naming the robot's."""
    n = len(u_max)
    if len(v) == 1:
        return (float(v[0]),) * n
    if not reference_arm and tuple(v) == tuple(default):
        if scale_by_rating:
            rated = tuple(float(default[0]) * (float(u) / WEIGHT_REFERENCE_TORQUE_NM) ** WEIGHT_TORQUE_POWER
                          for u in u_max)
            return rated if bound is None else tuple(min(w, b) for w, b in zip(rated, bound, strict=True))
        return (float(default[0]),) * n
    if len(v) != n:
        raise InvalidParameter(f"parameter {name} needs {n} values (one per joint of the robot) or one, "
                               f"got {len(v)}: {list(v)}")
    return tuple(float(x) for x in v)


def tracker_robot(p: TrackerParameters) -> Robot | UrdfArm:
    """The reference arm (both robot parameters empty) or the robot of the two files.

    Raises:
        InvalidParameter: only one given, or a file the robot loader refuses (its message)."""
    model = robot_parameters(p.robot_urdf, p.robot_actuators)
    return REFERENCE_ROBOT if model is None else UrdfArm(model)


def _is_reference_arm(robot: Robot | UrdfArm) -> bool:
    """The reference arm: the hand model's ``Robot``, or its shipped files loaded as a ``UrdfArm``
    (the same values: it keeps the weights tuned for it)."""
    if isinstance(robot, UrdfArm):
        return robot.model.planar is not None and bool(robot.model.planar == REFERENCE_ROBOT)
    return bool(robot == REFERENCE_ROBOT)


def tracker_options(p: TrackerParameters, robot: Robot | UrdfArm = REFERENCE_ROBOT) -> TrackerOptions:
    """The tracker core's options from the node's parameters (``robot``: :func:`tracker_robot`'s)."""
    u_max = tuple(float(v) for v in robot.u_max)
    d = TrackerParameters
    ref = _is_reference_arm(robot)
    inertia = p.default_weights == "inertia" and not ref
    qp_bound = inertia_weights(robot, p.payload_kg, d.q_position) if inertia else None
    qv_bound = inertia_weights(robot, p.payload_kg, d.q_velocity) if inertia else None
    return TrackerOptions(
        robot=robot,
        payload_kg=p.payload_kg,
        stale_state_timeout_s=p.stale_state_timeout_s,
        command_delay_ticks=p.command_delay_ticks,
        delay_compensation=p.delay_compensation,
        drop_late_trajectories=p.drop_late_trajectories,
        validation=replace(ValidationOptions(), start_tolerance_rad=p.start_tolerance_rad),
        lqr=LqrOptions(q_position=_weights("q_position", p.q_position, d.q_position, u_max, ref, bound=qp_bound),
                       q_velocity=_weights("q_velocity", p.q_velocity, d.q_velocity, u_max, ref, bound=qv_bound),
                       r_torque=_weights("r_torque", p.r_torque, d.r_torque, u_max, ref, scale_by_rating=False)),
    )


def estimator_options(p: TrackerParameters) -> EstimatorOptions:
    """The estimator's options from the node's parameters."""
    return EstimatorOptions(payload_kg=p.payload_kg, observer_gain_per_s=p.estimator_gain_per_s,
                            payload_time_constant_s=p.estimator_payload_time_constant_s,
                            estimate_payload=p.estimate_payload)


def _wrench_every_ns(rate_hz: float) -> int:
    """One wrench per slot of this many stamp ns (-1: none)."""
    return round(1e9 / rate_hz) if rate_hz > 0.0 else -1

STATUS_SCHEMA = "tracker_status"
# Periodic statuses are schema-checked by the executor thread every 10 s (~0.5 ms of Python each,
# which delays a state waiting for the GIL: every second cost 0.1 % of the deadlines).
VALIDATE_EVERY_S = 10.0
# the status's re-planning percentiles are recomputed this often, on the executor thread (s)
SPLICE_QUANTILES_EVERY_S = 0.2
# GIL switch interval (s) while the 1 kHz thread runs: the executor thread hands the GIL over
# within this (Python's default 5 ms would delay a state by up to 5 ms).
SWITCH_INTERVAL_S = 0.0002


def _vec(a: np.ndarray) -> list[float]:
    return [float(v) for v in a]


class TrackerNode(Node):
    """The tracker node; see the module docstring.

    Args:
        in_process: the states come from the driver's stepping thread in this process
            (:meth:`answer_state`, ``purpose_control.rt_host``): no ``/joint_states``
            subscription and no 1 kHz thread of its own.
        context: the rclpy context (default: the global one).
    """

    def __init__(self, in_process: bool = False, context: Any = None) -> None:
        super().__init__("tracker", context=context)
        self.in_process = in_process
        # in process: the rt host's sending thread for the command and periodic statuses (observers only)
        self.offload: LoopPublisher | None = None
        # in process the rt host checks the names against both nodes' tables (shared overrides)
        p = self.params = build(TrackerParameters, declare_all(self, PARAMETERS, check_unknown=not in_process),
                                PARAMETERS)
        if p.log_level != DEFAULT_LOG_LEVEL:
            apply_log_level(self, p.log_level)
        if in_process:
            # The driver in this process sets the ROS clock (follow_clock) whenever it publishes
            # /clock: the subscription would cost an executor wake-up per message, which takes
            # the GIL from the 1 kHz thread (docs/graph.md, "Where the CPU goes").
            for sub in list(self.subscriptions):
                if sub.topic_name == "/clock":
                    self.destroy_subscription(sub)
        self.options = tracker_options(p, tracker_robot(p))
        self.joint_names: tuple[str, ...] = tuple(self.options.robot.joint_names)
        self.n_joints = len(self.joint_names)
        self.late_period_s = p.late_period_s
        # The external EE force and payload from every state answered (issue 14), ~7 us a state
        # (the reference arm; a planar arm's force is (fx, fy), a spatial arm's (fx, fy, fz))
        self.estimator: ExternalForceEstimator | None = ExternalForceEstimator(estimator_options(p),
                                                                               self.options.robot)
        self.estimator_no_torque = 0  # states without 3 efforts (no spring torque: not estimated)
        self._estimate_every = p.estimator_every_n_states
        self._estimate_skip = 0
        # one wrench per slot of this many stamp ns (the first state in each: 100 Hz on average even
        # when the separate tracker skips states)
        self._wrench_every_ns = _wrench_every_ns(p.estimated_wrench_rate_hz)
        self._wrench_slot: int | None = None
        self._wrench_due: tuple[int, float, float, float] | None = None  # (stamp ns, fx, fy, fz) not yet sent
        self._accept_old = p.accept_trajectories_from_before_start
        self._started_ns = time.time_ns()  # the publishers' source timestamps are wall-clock ns
        # in simulated time the driver's pace is not the wall clock's: late ticks are not counted
        self._count_late = not bool(self.get_parameter("use_sim_time").value)
        clock = self.get_clock()
        self._sim_clock = clock if (in_process and not self._count_late and isinstance(clock, ROSClock)) else None
        self.tracker = Tracker(self.options)
        self._lock = threading.Lock()
        self._tick_lock = threading.Lock()  # the tracker and the timing figures: 1 kHz thread vs executor
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._record_path = p.timing_record_path
        self._record_max = p.timing_record_max_ticks if self._record_path else 0
        self._rec_take, self._rec_pub, self._rec_stamp = array("d"), array("d"), array("q")
        self._ready: PreparedTrajectory | gain_worker.Rejection | None = None
        self._latest_id = 0
        self._computing_id: int | None = None
        self._gains_info: dict[str, Any] = {"state": "none", "trajectory_id": None, "compute_time_s": None}
        self._last_rejection: dict[str, Any] | None = None
        self._splices_seen = 0  # tracker.splice.count at the last forced status (a splice's is quiet)
        self._worker_ready = False
        self._worker_rejected = 0
        self._superseded_rejected = 0  # rejections no tick took (a newer trajectory came first)
        self._names: tuple[str, ...] = ()
        self._order: list[int] = [0, 1, 2]
        self._last_stamp_ns: int | None = None
        self._last_wall: float | None = None
        self.counters = {"ticks": 0, "commands": 0, "abstentions": 0, "late_ticks": 0, "missed_stamps": 0,
                         "bad_states": 0, "trajectories_received": 0}
        self._max_period_s = 0.0
        self._max_compute_s = 0.0
        self._sum_compute_s = 0.0
        self._n_compute = 0
        self._last_state_key: tuple[str, str] = (self.tracker.mode.value, self.tracker.reason)
        self._requested_key = self._last_state_key  # the last change the 1 kHz path asked a status for
        self._stamp_s = 0.0
        # re-planned segments (source "replan:<seq>:<state ns>"): state stamp -> ready at this tracker
        # (gains done, accepted), the states' clock, s; and how long before its splice it was ready
        self._replan_ready_s: deque[float] = deque(maxlen=4000)
        self._replan_margin_s: deque[float] = deque(maxlen=4000)
        # their percentiles (and the stages' and the in-force latency's below), computed on the
        # executor thread by a timer when there is something new (``_update_splice_quantiles``): the
        # periodic status is built on the 1 kHz thread, where seven of them took 0.8-1.6 ms
        self._splice_q: dict[str, Any] = {}
        self._splice_q_key: tuple[int, int] = (0, 0)   # nothing yet: the status's empty figures
        self._replan_taken = 0   # re-planned segments taken by a tick (the quantiles' freshness)
        # where a re-planned segment's time goes here (s): the state -> its reception (the states'
        # clock at the newest tick), the worker (decode, checks, gains), the hand-over to and from
        # it less that, and the result -> the tick that took it; by trajectory id until taken
        self._splice_stage_s: dict[str, deque[float]] = {
            k: deque(maxlen=4000) for k in ("received", "worker", "handoff", "to_tick")}
        self._splice_walls: dict[int, list[float]] = {}   # id -> [stamp at reception, wall, wall ready]
        self._dropped_stages: deque[dict[str, Any]] = deque(maxlen=8)

        self.pool = self._start_pool()

        self.pub_cmd = self.create_publisher(JointState, "/sea/torque_command", QOS_1KHZ)
        self._cmd_cdr = JointStateEncoder(self.joint_names, with_position=False, with_velocity=False)
        # idle or fault: the answer "no command" (names, no effort), so that a lockstep driver steps on
        # (holding the arm) instead of waiting for a command that will not come
        self._abstain_cdr = JointStateEncoder(self.joint_names, with_position=False, with_velocity=False,
                                              with_effort=False)
        self.pub_status = self.create_publisher(String, "/tracker/status", QOS_STATUS)
        self.pub_wrench = self.create_publisher(WrenchStamped, "/estimated_ee_wrench", QOS_STATUS)
        self._wrench_cdr = WrenchStampedEncoder("world")
        self.counters["wrenches"] = 0
        self.state_in = (None if in_process else
                         PolledSubscription(self, JointState, "/joint_states", QOS_STATE_IN))
        # statuses asked for by the 1 kHz path are published by the executor thread (schema check)
        self._status_gc = self.create_guard_condition(lambda: self._publish_status(force=True))
        # (a two-argument callback gets the message info too: rclpy's annotation knows only one)
        self.create_subscription(JointTrajectory, "/planner/trajectory", self._on_trajectory,  # type: ignore[arg-type]
                                 QOS_TRAJECTORY, raw=True)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        # No 50 Hz timers on the executor: each executor wake-up holds the GIL for ~0.3 ms of Python
        # and made the 1 kHz thread miss a deadline every 20 ms (docs/graph.md). The 1 kHz thread
        # checks staleness itself whenever it waited this long for a state.
        self._state_wait_s = 1.0 / p.stale_check_rate_hz
        # Periodic statuses: published by the 1 kHz thread right after it answered a state (the
        # slack before the next one) or after a wait without one, so the executor thread does not
        # take the GIL from the 1 kHz path while a state waits; this timer schema-checks one every
        # VALIDATE_EVERY_S.
        self._status_period_s = 1.0 / p.status_rate_hz
        self._last_periodic = 0.0  # monotonic time of the last periodic status
        self._unvalidated: dict[str, Any] | None = None
        self.create_timer(VALIDATE_EVERY_S, self._validate_status, clock=steady)
        self.create_timer(SPLICE_QUANTILES_EVERY_S, self._update_splice_quantiles, clock=steady)
        # ros2 param set: the live rows of PARAMETERS take effect at once (_apply_live)
        watch_live(self, PARAMETERS, TrackerParameters, lambda: self.params, self._apply_live)
        self.get_logger().info(
            f"tracker: payload {p.payload_kg} kg, stale timeout {self.options.stale_state_timeout_s} s, "
            f"start tolerance {self.options.validation.start_tolerance_rad} rad; gain worker starting")

    def _apply_live(self, old: TrackerParameters, new: TrackerParameters) -> None:
        """A live set accepted (executor thread): the rates, the late-tick period and the estimator's
        filter constants take effect from the next state (the 1 kHz path reads them per pass)."""
        with self._tick_lock:
            self.params = new
            self._status_period_s = 1.0 / new.status_rate_hz
            self._state_wait_s = 1.0 / new.stale_check_rate_hz
            self.late_period_s = new.late_period_s
            if new.estimated_wrench_rate_hz != old.estimated_wrench_rate_hz:
                self._wrench_every_ns = _wrench_every_ns(new.estimated_wrench_rate_hz)
                self._wrench_slot = None
            if (new.estimator_gain_per_s, new.estimator_payload_time_constant_s) != (
                    old.estimator_gain_per_s, old.estimator_payload_time_constant_s):
                if self.estimator is not None:
                    self.estimator.retune(new.estimator_gain_per_s, new.estimator_payload_time_constant_s)
        if new.log_level != old.log_level:
            apply_log_level(self, new.log_level)
        changed = {f: getattr(new, f) for f in new.__dataclass_fields__ if getattr(new, f) != getattr(old, f)}
        self.get_logger().info(f"parameters set live: {changed}")

    # ------------------------------------------------------------------------------ worker side
    def _start_pool(self) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=gain_worker.init_worker)
        # the run's robot, weights and payload: what its first segment's gains use (nothing else)
        pool.submit(gain_worker.warm_up, self.options).add_done_callback(self._on_worker_ready)
        return pool

    def _on_worker_ready(self, fut: Future[float]) -> None:
        self._worker_ready = fut.exception() is None
        if self._worker_ready:
            self.get_logger().info("gain worker ready")
        else:
            self.get_logger().error(f"gain worker failed: {fut.exception()}")

    def _on_trajectory(self, raw: bytes, info: dict[str, Any]) -> None:  # (two arguments: rclpy passes the info)
        self.counters["trajectories_received"] += 1
        with self._lock:
            self._latest_id += 1
            traj_id = self._latest_id
        # The topic is transient-local: a tracker started (or restarted, --restart-failed) after a
        # plan was published still receives it, and would run it again from its start.
        sent_ns = info.get("source_timestamp") if isinstance(info, dict) else None
        if not self._accept_old and isinstance(sent_ns, int) and 0 < sent_ns < self._started_ns:
            self._worker_rejected += 1
            self._reject(traj_id, "stale_trajectory",
                         f"published {1e-9 * (self._started_ns - sent_ns):.1f} s before this tracker started "
                         "(replayed by the latched topic); publish it again to execute it, or set "
                         "accept_trajectories_from_before_start")
            return
        with self._lock:
            self._computing_id = traj_id
            self._gains_info = {"state": "computing", "trajectory_id": traj_id, "compute_time_s": None}
        q_now = self.tracker.last_state_q
        splice = self.options.drop_late_trajectories and _header_stamp_ns(raw) > 0
        if splice:
            # a splice (re-planning): its start is where the arm will be at its stamp, not where it
            # is now; activation checks it against the measured state predicted to the stamp
            q_now = None
        try:
            fut = self.pool.submit(gain_worker.prepare_message, bytes(raw), self.options, traj_id, q_now)
        except BrokenProcessPool as exc:  # the worker died (killed?): restart it, reject this one
            self._worker_ready = False
            self.pool = self._start_pool()
            self._worker_rejected += 1
            self._reject(traj_id, "gains_failed", f"gain worker died ({exc}); restarted, send again")
            return
        if splice:
            with self._lock:
                self._splice_walls[traj_id] = [self._stamp_s, time.monotonic(), math.nan]
                for old in [k for k in self._splice_walls if k < traj_id - 8]:
                    del self._splice_walls[old]
        fut.add_done_callback(self._on_prepared)
        if splice:
            # A re-planned segment (several a second): no log line and no schema-checked status of
            # its own (the next periodic status shows "computing"): they took 3-6 and 5-9 ms of the
            # executor thread per segment, in the GIL the loop shares (docs/results.md).
            return
        self.get_logger().info(f"trajectory {traj_id} received ({len(raw)} bytes); computing gains")
        self._publish_status(force=True)

    def _on_prepared(self, fut: Future[PreparedTrajectory | gain_worker.Rejection]) -> None:
        """Runs on the pool's thread: only hands the result over (the tick activates it)."""
        exc = fut.exception()
        if exc is not None:
            result: PreparedTrajectory | gain_worker.Rejection = gain_worker.Rejection(
                self._latest_id, "gains_failed", f"gain worker failed: {exc}")
        else:
            result = fut.result()
        with self._lock:
            if result.traj_id < self._latest_id:  # superseded by a newer trajectory while computing
                if isinstance(result, gain_worker.Rejection):
                    self._superseded_rejected += 1  # never shown as last_rejection, counted all the same
                return
            if isinstance(self._ready, gain_worker.Rejection):
                self._superseded_rejected += 1  # replaced before a tick took it
            self._ready = result
            walls = self._splice_walls.get(result.traj_id)
            if walls is not None:
                walls[2] = time.monotonic()
            self._computing_id = None
            if isinstance(result, PreparedTrajectory):
                self._gains_info = {"state": "ready", "trajectory_id": result.traj_id,
                                    "compute_time_s": result.gains.compute_time_s}

    def _reject(self, traj_id: int, code: str, message: str) -> None:
        self._last_rejection = {"trajectory_id": traj_id, "reason": code, "message": message}
        self.get_logger().warning(f"trajectory {traj_id} rejected ({code}): {message}")
        self._status_gc.trigger()  # published by the executor thread

    # ---------------------------------------------------------------------------- 1 kHz path
    def start(self) -> None:
        """Start the 1 kHz thread (it takes /joint_states itself; the executor never does); in
        process, the driver's thread calls :meth:`answer_state` instead."""
        if self.in_process:
            return
        self._thread = threading.Thread(target=self._state_loop, name="tracker_1khz", daemon=True)
        self._thread.start()

    def follow_clock(self, stamp_ns: int) -> None:
        """In process: the driver's simulated time now (what it just published on /clock)."""
        if self._sim_clock is not None:
            self._sim_clock.set_ros_time_override(Time(nanoseconds=stamp_ns))

    def stop(self) -> None:
        """Stop the 1 kHz thread; write the timing record if asked for."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._record_path:
            np.savez(self._record_path, take_s=np.frombuffer(self._rec_take, dtype=np.float64),
                     publish_s=np.frombuffer(self._rec_pub, dtype=np.float64),
                     stamp_ns=np.frombuffer(self._rec_stamp, dtype=np.int64))

    def _state_loop(self) -> None:
        priority = self.params.realtime_priority
        refused = set_thread_priority(priority)
        if refused is not None:
            self.get_logger().warning(f"SCHED_FIFO {priority} refused ({refused}); normal scheduling")
        elif priority > 0:
            self.get_logger().info(f"1 kHz thread: SCHED_FIFO priority {priority}")
        dds_priority = self.params.dds_thread_priority
        if dds_priority > 0:
            outcome = raise_dds_threads(dds_priority)
            (self.get_logger().warning if "refused" in outcome else self.get_logger().info)(outcome)
        sub = self.state_in
        assert sub is not None
        while not self._stop.is_set():
            try:
                self._serve_once(sub)
            except Exception as exc:  # noqa: BLE001 - a dead 1 kHz thread would leave the arm unanswered
                if self._stop.is_set() or not self.context.ok():
                    return  # publishing raced with shutdown
                self.get_logger().error(f"1 kHz path failed: {type(exc).__name__}: {exc}",
                                        throttle_duration_sec=1.0)

    def _serve_once(self, sub: Any) -> None:
        """One pass of the 1 kHz thread: answer the newest state, or wait for one.

        A due status goes out only after an answer (in the slack before the next state) or after
        a wait without one: publishing it between a state's arrival and its answer (~0.3 ms) made
        the command miss the driver's next tick (traced with perf sched events)."""
        raw, _ = sub.take_latest()  # older states waiting are skipped (counted in missed_stamps)
        if raw is None:
            if sub.wait(self._state_wait_s):
                return  # a state is waiting: answer it before any status work
            self._check_stale()
        else:
            self._on_state(raw)
            self._publish_due_wrench()
        if time.monotonic() - self._last_periodic >= self._status_period_s:
            self._publish_status()

    def _on_state(self, raw: bytes) -> None:
        with self._tick_lock:
            self._answer(raw)

    def _answer(self, raw: bytes) -> None:
        wall = time.monotonic()
        try:
            msg = decode_joint_state(raw)
        except CdrError:
            self.counters["bad_states"] += 1
            return
        names = msg.name
        n = self.n_joints
        if names != self._names or len(msg.position) != n or len(msg.velocity) != n:
            if sorted(names) != sorted(self.joint_names) or len(msg.position) != n or len(msg.velocity) != n:
                self.counters["bad_states"] += 1
                return
            self._names = names
            self._order = [names.index(j) for j in self.joint_names]
        pos, vel, eff, o = msg.position, msg.velocity, msg.effort, self._order
        if n != 3:
            self._respond(msg.stamp_ns, tuple(pos[i] for i in o), tuple(vel[i] for i in o), wall,
                          tuple(eff[i] for i in o) if len(eff) == n else ())
            return
        tau = (eff[o[0]], eff[o[1]], eff[o[2]]) if len(eff) == 3 else ()
        self._respond(msg.stamp_ns, (pos[o[0]], pos[o[1]], pos[o[2]]), (vel[o[0]], vel[o[1]], vel[o[2]]), wall,
                      tau)

    def answer_state(self, stamp_ns: int, q_rad: Sequence[float], qd_rad_s: Sequence[float],
                     tau_nm: Sequence[float] = ()) -> list[float] | None:
        """The in-process path (``purpose_control.rt_host``): answer the state measured at
        ``stamp_ns`` (joints in ``JOINT_NAMES`` order) with the torque command (Nm), or None in
        fault. Also published on ``/sea/torque_command``, for everyone else. The measured spring
        torques ``tau_nm`` feed the estimator (none: not estimated).

        In simulated time the states' own clock is the staleness clock: the loop that steps the arm
        is the one that calls here, so a stalled process (a debugger, SIGSTOP) froze the arm too
        and must not fault the tracker when it resumes. In real time the wall clock stays: a stall
        there is a missed deadline of the real arm."""
        wall = time.monotonic() if self._count_late else stamp_ns * 1e-9
        with self._tick_lock:
            return self._respond(stamp_ns, q_rad, qd_rad_s, wall, tau_nm)

    def publish_due_status(self) -> None:
        """The in-process path, after the answer: the estimated wrench and the periodic status if due."""
        self._publish_due_wrench()
        if time.monotonic() - self._last_periodic >= self._status_period_s:
            self._publish_status()

    def _publish_due_wrench(self) -> None:
        """After an answer (the slack before the next state): ``/estimated_ee_wrench`` if one is due,
        through the rt host's sending thread when there is one (like the command and the status)."""
        due = self._wrench_due
        if due is None:
            return
        self._wrench_due = None
        self.counters["wrenches"] += 1
        if self.offload is None:
            self._send_wrench(due)
        else:
            self.offload.send(self._send_wrench, due)

    def _send_wrench(self, due: tuple[int, float, float, float]) -> None:
        stamp_ns, fx, fy, fz = due
        self.pub_wrench.publish(self._wrench_cdr.encode(stamp_ns, (fx, fy, fz)))

    def _estimate(self, stamp_ns: int, t_s: float, q_rad: Sequence[float], qd_rad_s: Sequence[float],
                  tau_nm: Sequence[float]) -> None:
        """Feed the estimator (after the command went out: it never delays it) and mark a wrench
        due every ``estimated_wrench_rate_hz`` of the states' time."""
        if self.estimator is None:
            return
        if len(tau_nm) != self.n_joints:
            self.estimator_no_torque += 1
            return
        self._estimate_skip += 1
        if self._estimate_skip < self._estimate_every:
            return
        self._estimate_skip = 0
        est = self.estimator
        if not est.update(t_s, q_rad, qd_rad_s, tau_nm) or self._wrench_every_ns < 0:
            return
        slot = stamp_ns // self._wrench_every_ns
        if slot != self._wrench_slot:
            self._wrench_slot = slot
            f = est.force_n
            self._wrench_due = (stamp_ns, f[0], f[1], f[2] if len(f) > 2 else 0.0)

    def _respond(self, stamp_ns: int, q_rad: Sequence[float], qd_rad_s: Sequence[float],
                 wall: float, tau_nm: Sequence[float] = ()) -> list[float] | None:
        # (no CPU clock here: reading it took up to 3.4 ms in a node process with Fast DDS's threads;
        # the benches take the CPU from /proc)
        t_start = time.perf_counter()
        t_s = stamp_ns * 1e-9
        q = np.array(q_rad, dtype=float)
        qd = np.array(qd_rad_s, dtype=float)
        self.counters["ticks"] += 1
        if self._last_wall is not None:
            period = wall - self._last_wall
            if period > self.late_period_s and self._count_late:
                self.counters["late_ticks"] += 1
            self._max_period_s = max(self._max_period_s, period)
        if self._last_stamp_ns is not None and stamp_ns > self._last_stamp_ns:
            gap = round((stamp_ns - self._last_stamp_ns) / (self.options.lqr.dt_s * 1e9))
            if gap > 1:
                self.counters["missed_stamps"] += gap - 1
        self._last_wall = wall
        self._last_stamp_ns = stamp_ns
        self._stamp_s = t_s

        cmd = self.tracker.tick(t_s, q, qd, wall_s=wall)
        tau: list[float] | None = None
        if cmd.tau_nm is not None:
            tau = cmd.tau_nm.tolist()
            data = self._cmd_cdr.encode(stamp_ns, None, None, tau)
            if self.offload is None:
                self.pub_cmd.publish(data)
            else:  # in process the driver has it already: the topic is for observers
                self.offload.send(self.pub_cmd.publish, data)
            self.counters["commands"] += 1
            if len(self._rec_take) < self._record_max:
                self._rec_take.append(wall)
                self._rec_pub.append(time.monotonic())
                self._rec_stamp.append(stamp_ns)
        elif not self.in_process:
            self.pub_cmd.publish(self._abstain_cdr.encode(stamp_ns, None, None, None))
            self.counters["abstentions"] += 1
        self._estimate(stamp_ns, t_s, q_rad, qd_rad_s, tau_nm)
        if self._ready is not None:
            # Activated after answering this state: the start is checked against it and the new
            # trajectory's t = 0 is its stamp, so the next state reads the trajectory at 1 ms.
            with self._lock:
                ready, self._ready = self._ready, None
            if ready is not None:
                self._take(ready, t_s, wall)
        dt = time.perf_counter() - t_start
        self._max_compute_s = max(self._max_compute_s, dt)
        self._sum_compute_s += dt
        self._n_compute += 1
        key = (self.tracker.mode.value, self.tracker.reason)
        if key != self._requested_key:
            self._requested_key = key
            self._status_gc.trigger()  # published by the executor thread (schema check ~0.5 ms)
        return tau

    def _take(self, ready: PreparedTrajectory | gain_worker.Rejection, t_s: float, wall: float) -> None:
        if isinstance(ready, gain_worker.Rejection):
            self._worker_rejected += 1
            self._reject(ready.traj_id, ready.code, ready.message)
            return
        try:
            accepted = self.tracker.activate(ready, t_s, wall_s=wall)
        except (StartMismatch, NoCurrentState) as exc:
            self._reject(ready.traj_id, exc.code, str(exc))
            return
        source = ready.reference.source
        if source.startswith("replan:"):
            try:
                state_s: float | None = int(source.rsplit(":", 1)[1]) * 1e-9
            except ValueError:
                state_s = None
            if state_s is not None:
                self._replan_ready_s.append(t_s - state_s)
                self._replan_margin_s.append(ready.reference.start_stamp_s - t_s)
                self._replan_taken += 1
                with self._lock:
                    walls = self._splice_walls.pop(ready.traj_id, None)
                if walls is not None and math.isfinite(walls[2]):
                    st = self._splice_stage_s
                    st["received"].append(walls[0] - state_s)
                    st["worker"].append(ready.prepare_s)
                    st["handoff"].append(walls[2] - walls[1] - ready.prepare_s)
                    st["to_tick"].append(time.monotonic() - walls[2])
                    if not accepted:   # ready after its splice: where its time went (newest 8)
                        self._dropped_stages.append({
                            "state_s": state_s, "ready_after_state_s": t_s - state_s,
                            "splice_after_state_s": ready.reference.start_stamp_s - state_s,
                            **{k: float(v[-1]) for k, v in st.items()}, "gains_reused": ready.gains.reused})
            return  # dropped if late (counted); no log line per segment at 20 Hz
        if not accepted:
            self.get_logger().warning(f"trajectory {ready.traj_id} dropped: accepted after its start stamp")
            return
        if self.options.drop_late_trajectories and ready.reference.start_stamp_s <= 0.0:
            # (re-planning) the plan starts now: the gain worker's base for the segments to come
            try:
                self.pool.submit(gain_worker.seed_base, ready.traj_id, t_s)
            except BrokenProcessPool:
                pass
        self.get_logger().info(f"trajectory {ready.traj_id} accepted ({ready.duration_s:.3f} s, gains in "
                               f"{ready.gains.compute_time_s:.3f} s)")

    # ------------------------------------------------------------------------------- timers
    def _check_stale(self) -> None:
        with self._tick_lock:
            stale = self.tracker.check_stale(time.monotonic())
        if stale:
            self._status_gc.trigger()  # the fault status, schema-checked by the executor thread

    def status(self) -> dict[str, Any]:
        tr = self.tracker
        mode = tr.mode
        running = mode in (Mode.EXECUTING, Mode.HOLDING) and tr.active is not None
        have_state = tr.last_state_q is not None
        x = np.r_[tr.last_q, tr.last_qd]
        out: dict[str, Any] = {
            "stamp_s": self._stamp_s,
            "state": mode.value,
            "reason": tr.reason,
            "trajectory": None,
            "pending_trajectory_id": tr.pending.traj_id if tr.pending is not None else None,
            "gains": dict(self._gains_info, worker_ready=self._worker_ready,
                          in_use="none", norm=0.0),
            "reference": None,
            "measured": {"q_rad": _vec(tr.last_q), "qd_rad_s": _vec(tr.last_qd)} if have_state else None,
            "error": None,
            "command": {"tau_nm": _vec(tr.last_tau)} if mode != Mode.FAULT and have_state else None,
            "saturation": {"active": [bool(s) for s in tr.last_saturated],
                           "saturated_ticks": tr.counters.saturated_ticks},
            "last_rejection": self._last_rejection,
            "counters": dict(self.counters, accepted=tr.counters.accepted,
                             rejected=tr.counters.rejected + self._worker_rejected + self._superseded_rejected,
                             replaced=tr.counters.replaced, faults=tr.counters.faults,
                             saturated_ticks=tr.counters.saturated_ticks),
            "estimate": self._estimate_status(),
            "splice": self._splice_status(),
            "timing": {"max_period_ms": 1e3 * self._max_period_s, "max_compute_us": 1e6 * self._max_compute_s,
                       "mean_compute_us": 1e6 * self._sum_compute_s / max(1, self._n_compute),
                       "command_delay_ticks": self.options.command_delay_ticks,
                       "delay_compensation": self.options.delay_compensation},
        }
        if running:
            assert tr.active is not None
            progress = float(min(max(tr.last_progress, 0.0), 1.0))
            out["trajectory"] = {"id": tr.active.traj_id, "progress": progress,
                                 "t_s": float(tr.last_traj_time_s), "duration_s": tr.active.duration_s}
            n = self.n_joints
            out["reference"] = {"q_rad": _vec(tr.last_x_ref[:n]), "qd_rad_s": _vec(tr.last_x_ref[n:]),
                                "tau_ff_nm": _vec(tr.last_u_ff)}
            err = x - tr.last_x_ref
            out["error"] = {"q_rad": _vec(err[:n]), "qd_rad_s": _vec(err[n:])}
            out["gains"]["in_use"] = "tvlqr" if mode == Mode.EXECUTING else "hold"
            out["gains"]["norm"] = float(np.linalg.norm(tr.last_gain))
        return out

    def _update_splice_quantiles(self) -> None:
        """Executor thread, every SPLICE_QUANTILES_EVERY_S: the re-planning percentiles of the status
        when a segment was taken or a splice happened since (a new dict, swapped in whole)."""
        key = (self._replan_taken, self.tracker.splice.count)
        if key == self._splice_q_key:
            return

        def q(values: deque[float]) -> dict[str, Any]:
            a = np.array(list(values), dtype=float)   # (a copy: the 1 kHz thread appends)
            if a.size == 0:
                return {"n": 0, "p50": None, "p99": None, "max": None}
            p50, p99 = np.percentile(a, (50, 99))
            return {"n": int(a.size), "p50": float(p50), "p99": float(p99), "max": float(a.max())}

        self._splice_q = {"ready_latency_s": q(self._replan_ready_s), "ready_margin_s": q(self._replan_margin_s),
                          "stages_s": {k: q(v) for k, v in self._splice_stage_s.items()},
                          "in_force_latency_s": q(self.tracker.splice.in_force_s)}
        self._splice_q_key = key

    def _splice_status(self) -> dict[str, Any]:
        """The status's ``splice`` (re-planning: jumps at the splices, late drops, readiness; the
        percentiles as the executor last computed them, at most SPLICE_QUANTILES_EVERY_S old)."""
        sp = self.tracker.splice
        none = {"n": 0, "p50": None, "p99": None, "max": None}
        got = self._splice_q
        return {"count": sp.count, "dropped_late": self.tracker.counters.dropped_late,
                "last_jump_q_rad": sp.last_q_rad, "max_jump_q_rad": sp.max_q_rad,
                "last_jump_qd_rad_s": sp.last_qd_rad_s, "max_jump_qd_rad_s": sp.max_qd_rad_s,
                "last_jump_u_nm": sp.last_u_nm, "max_jump_u_nm": sp.max_u_nm,
                "ready_latency_s": got.get("ready_latency_s", none), "ready_margin_s": got.get("ready_margin_s", none),
                "stages_s": got.get("stages_s", {}), "in_force_latency_s": got.get("in_force_latency_s", none),
                "dropped_stages_s": list(self._dropped_stages)}

    def _estimate_status(self) -> dict[str, Any] | None:
        """The status's ``estimate`` (``msgs_json/tracker_status.schema.json``); None before the first."""
        est = self.estimator
        if est is None or est.updates == 0:
            return None
        return {"stamp_s": float(est.t_s), "force_n": [float(v) for v in est.force_n],
                "payload_kg": float(est.payload_kg),
                "nominal_payload_kg": float(est.options.payload_kg),
                "observability": float(min(max(est.observability, 0.0), 1.0)),
                "counters": {"updates": est.updates, "restarts": est.restarts, "rejected": est.rejected,
                             "no_torque": self.estimator_no_torque}}

    def _validate_status(self) -> None:
        """Executor thread, every ``VALIDATE_EVERY_S``: schema-check the latest periodic status."""
        pending = self._unvalidated
        if pending is not None:
            self._unvalidated = None
            try:
                msgs_json.validate(STATUS_SCHEMA, pending)
            except msgs_json.MessageError as exc:
                self.get_logger().error(f"status does not match its schema: {exc}", throttle_duration_sec=10.0)

    def _publish_status(self, force: bool = False) -> None:
        """Publish a status: periodic (``force`` False; either thread; ``json.dumps``, checked later
        by :meth:`_status_timer`) or on a change (executor thread; schema-checked at once)."""
        with self._tick_lock:
            status = self.status()
            key = (self.tracker.mode.value, self.tracker.reason)
            spliced = self.tracker.splice.count
            if not force:  # timing figures are per status period
                self._max_period_s = 0.0
                self._max_compute_s = 0.0
                self._sum_compute_s = 0.0
                self._n_compute = 0
                self._last_periodic = time.monotonic()
        if force and spliced != self._splices_seen and key[0] == Mode.EXECUTING.value:
            # A splice (re-planning, several a second) changed the reason: published without the
            # log line and the immediate schema check (the periodic check covers its layout): they
            # cost the executor thread 3-4 and 6-9 ms per segment, in the GIL the loop shares.
            self._splices_seen = spliced
            self._last_state_key = key
            self._unvalidated = status
            self._send_status(status)
            return
        if force:
            self._splices_seen = spliced
        if force and key != self._last_state_key:
            # Logged by the executor thread only (a change triggers a forced status there): a log
            # call writes a file and /rosout, and on the 1 kHz thread it stalled ticks for 3-5 ms
            # (once 0.3 s) while re-planning changed the reason with every segment.
            # (rclpy fixes a call site's severity: one call site per severity)
            if self.tracker.mode == Mode.FAULT:
                self.get_logger().error(f"fault: {key[1]}")
            else:
                self.get_logger().info(f"{key[0]}: {key[1]}")
            self._last_state_key = key
        if force:
            self.pub_status.publish(String(data=msgs_json.encode(STATUS_SCHEMA, status)))
            return
        self._unvalidated = status
        if self.offload is None:
            self._send_status(status)
        else:
            self.offload.send(self._send_status, status)

    def _send_status(self, status: dict[str, Any]) -> None:
        self.pub_status.publish(String(data=json.dumps(status, allow_nan=False, separators=(",", ":"))))

    def shutdown(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _header_stamp_ns(raw: bytes) -> int:
    """``header.stamp`` of a serialised message with a header (CDR: sec int32, nanosec uint32 after the
    4-byte encapsulation), ns; 0 if it cannot be read."""
    if len(raw) < 12 or raw[0] != 0 or raw[1] not in (0, 1):
        return 0
    sec, nsec = struct.unpack_from("<iI" if raw[1] else ">iI", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec) if sec >= 0 else 0


def set_thread_priority(priority: int) -> str | None:
    """Put the calling thread under SCHED_FIFO ``priority`` (with SCHED_RESET_ON_FORK, so the gain
    worker processes keep normal scheduling); 0 leaves it alone.

    Returns:
        None on success or for 0, else why the OS refused (the caller warns and carries on).
    """
    if priority <= 0:
        return None
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(int(priority)))
    except (AttributeError, OSError, ValueError) as exc:
        return str(exc)
    return None


def main(args: list[str] | None = None) -> int:
    """Spin the tracker until SIGINT/SIGTERM, then shut down cleanly (exit code 0)."""
    parent_watch.start_from_env("tracker")  # started by run_stack: stop when it dies
    rclpy.init(args=args)
    try:
        node = TrackerNode()
    except InvalidParameter as exc:  # a value out of range, a wrong type, an unknown name
        return refuse_start("tracker", exc)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    node.start()  # the 1 kHz thread; this (main) thread runs the executor for everything else
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        if not stopping_by_signal():  # a signal inside rclpy's take_message raises this
            raise
    finally:
        node.stop()
        node.shutdown()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
