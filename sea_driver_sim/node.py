"""ROS 2 shell of the simulated SEA driver (``python -m sea_driver_sim``).

Topics (docs/architecture.md): publishes ``/joint_states`` (1 kHz, position rad, velocity
rad/s, effort = measured spring torque Nm), ``/sea/diagnostics`` (JSON, schema
``msgs_json/sea_diagnostics.schema.json``) and, in sim clock mode, ``/clock``; subscribes to
``/sea/torque_command`` (JointState, name + effort Nm) and ``/sea/reset`` (JSON
``{"q_rad": [3], "payload_kg": x}``).

The simulated world's inputs (the simulator's, not a real driver's; docs/sea_driver_sim.md):
``/sim/external_wrench`` (``geometry_msgs/WrenchStamped``: force.x/y N at the end effector, world
frame, held until the next one; a zero wrench ends it; a spatial robot: force.x/y/z), ``/sim/external_push``
(JSON ``{"force_n": [fx, fy], "duration_s": d}``, a spatial robot ``[fx, fy, fz]``, schema
``msgs_json/sim_push.schema.json``: added to the held force for d s of the driver's time) and
``/sim/payload`` (``std_msgs/Float64``, kg, from the next step on). Bad values are refused,
counted in the diagnostics and logged; never applied.

Clock modes: ``realtime`` steps every due 1 ms tick against the wall clock on a dedicated
thread (:class:`~sea_driver_sim.realtime.RealtimeTicker`); ``sim`` publishes ``/clock`` (at
``clock_rate_hz``, default with every state) and either

- paces the steps by the wall clock at ``sim_speed`` times real time (``sim_speed = 0``: as fast
  as it can), applying the latest command received (it answers an earlier state: the command
  delay, in ticks, is counted), or
- with ``lockstep`` waits after publishing the state for step k for a command stamped with that
  state's stamp (up to ``lockstep_timeout_s`` of wall time): deterministic, but each step costs
  a DDS round trip. In lockstep it publishes nothing until a ``/joint_states`` subscriber has
  matched.

The stepping thread takes the torque commands itself (raw CDR, non-blocking at every tick, or a
bounded wait-set wait while it holds a step; ``purpose_ros.fast_io``) and publishes the states as
raw CDR: no executor on the 1 kHz path (an executor cost ~0.3 ms of CPU per message). The
executor on the main thread serves ``/sea/reset`` and the parameter services.

The node only translates messages and owns the loop: physics is in :mod:`sea_driver_sim.sim`,
input checks in :mod:`sea_driver_sim.commands`, the watchdog in :mod:`sea_driver_sim.watchdog`.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from purpose_ros import localhost, parent_watch
from purpose_ros.fast_io import (
    CdrError,
    JointStateEncoder,
    PolledSubscription,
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
    watch_live,
)
from purpose_ros.shutdown import stopping_by_signal

localhost.configure()  # before rclpy is imported: loopback-only DDS (idempotent)

import rclpy  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, String  # noqa: E402

import msgs_json  # noqa: E402
from purpose_robot.description import COMMAND_DELAY_TICKS, JOINT_NAMES, PAYLOAD_MAX_KG  # noqa: E402
from sea_driver_sim.commands import (  # noqa: E402
    parse_external_wrench,
    parse_push,
    parse_reset,
    parse_sim_payload,
    parse_torque_command,
)
from sea_driver_sim.errors import InvalidCommand, InvalidConfig, InvalidReset, InvalidSimInput  # noqa: E402
from sea_driver_sim.realtime import (  # noqa: E402
    SIM_MAX_DELAY_TICKS_DEFAULT,
    SIM_SPEED_DEFAULT,
    RealtimeTicker,
    set_realtime_priority,
)
from sea_driver_sim.report import ALL_COUNTER_NAMES, diagnostics  # noqa: E402
from sea_driver_sim.sim import Measurement, SeaArmSim, SimConfig  # noqa: E402
from sea_driver_sim.watchdog import (  # noqa: E402
    HOLD,
    HOLD_BLEND_S,
    HOLD_DAMPING_NMS_RAD,
    HOLD_STIFFNESS_NM_RAD,
    TRACKING,
    ZERO_TORQUE,
    GravityTorque,
    Watchdog,
    robot_hold_gains,
)

if TYPE_CHECKING:
    from purpose_robot.robot_files import RobotModel

# 1 kHz streams: reliable, keep-last 100 (a stall over 10 ms loses messages at depth 10).
# Paced sim time with the in-process tracker (the rt host): the longest stall the pacing catches up
# (s of wall time); longer, it restarts its schedule (the steps are counted as never run).
IN_PROCESS_SIM_MAX_LAG_S = 1.0
QOS_1KHZ = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
# The driver's reader of /sea/torque_command keeps only the newest commands: only the latest is
# applied, and after a stall a backlog would apply commands tens of ticks late. Lockstep is
# unaffected: one command is outstanding at a time. The stepping loop takes them itself
# (purpose_ros.fast_io.PolledSubscription), no executor in between.
QOS_COMMAND_IN = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE)
QOS_REQUEST = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
QOS_DIAGNOSTICS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE)

_DEFAULTS = SimConfig()
RTF_WINDOW_S = 1.0  # wall-clock window of the achieved real-time factor counter


# Every parameter, declared once: name, default, description with unit.
PARAMETERS: tuple[Param, ...] = (
    Param("robot_urdf", "",
          "the robot's URDF file (kinematics, inertias, limits; with robot_actuators; '' = the reference arm)"),
    Param("robot_actuators", "",
          "the robot's actuator file (YAML: one SEA per URDF joint; with robot_urdf; '' = the reference arm)"),
    Param("payload_kg", float(_DEFAULTS.payload_kg), "point mass at the end effector (kg)",
          low=0.0, high=PAYLOAD_MAX_KG),
    Param("initial_q_rad", [float(v) for v in _DEFAULTS.q0_rad],
          "initial link angles, one per joint (rad; the reference arm's 3; another robot left at this "
          "default starts at 0 clipped into each joint's URDF range)", low=-math.pi, high=math.pi),
    Param("watchdog_timeout_s", 0.05,
           "no fresh command for this long -> the safe mode, safe_mode (s; sim time in sim mode)", low=1e-3, high=10.0),
    Param("zero_torque_damping_nms_rad", 5.0, "joint damping rendered in zero-torque mode (Nm per rad/s)",
          low=0.0, high=100.0),
    Param("safe_mode", HOLD,
           "what the watchdog renders without a fresh command: 'hold' (gravity compensation of the model "
           "with this driver's payload, plus K_p towards the position where the hold began and damping) "
           "or 'zero_torque' (damped zero torque: the arm falls)", choices=(HOLD, ZERO_TORQUE)),
    Param("hold_stiffness_nm_rad", list(HOLD_STIFFNESS_NM_RAD),
           "hold: K_p per joint towards the position where the hold began (Nm/rad, one float >= 0 per "
           "joint or one for all; another robot left at this default: its continuous torque per rad)",
          low=0.0, high=1e4),
    Param("hold_damping_nms_rad", list(HOLD_DAMPING_NMS_RAD),
           "hold: joint damping per joint (Nm per rad/s, one float >= 0 per joint or one for all; above ~35 "
           "on joints 1-2 or ~9 on joint 3 the SEA loop buzzes; another robot left at this default: 0.3 "
           "(0.1 below 50 Nm) times its continuous torque)", low=0.0, high=1e3),
    Param("hold_blend_s", HOLD_BLEND_S,
           "hold: blend from the last command to the hold torque over this time after a watchdog trip (s)",
          low=0.0, high=10.0),
    Param("clock_mode", "realtime", "'realtime' (1 kHz against the wall clock) or 'sim' (publish /clock)",
          choices=("realtime", "sim")),
    Param("lockstep", False, "sim mode: wait for the command stamped like the last state before stepping"),
    Param("sim_speed", SIM_SPEED_DEFAULT,
           "sim mode without lockstep: target real-time factor of the wall-clock pacing (0: as fast as "
           "possible)", low=0.0, high=100.0),
    Param("sim_max_delay_ticks", SIM_MAX_DELAY_TICKS_DEFAULT,
           "sim pacing: while commands flow, hold a step until the latest command answers a state at "
           "most this many ticks old (ticks, >= 0; -1: never wait)", low=-1, high=1000),
    Param("sim_wait_timeout_s", 0.02,
           "sim pacing: longest wall-time hold of one step for a command (s; counted as a lockstep timeout)",
          low=0.0, high=10.0),
    Param("sim_max_lag_s", 0.005,
           "sim pacing: wall-clock backlog above which the pacing restarts instead of bursting (s; with an "
           "in-process controller, the rt host, the larger of max_lag_s and 1 s applies instead: its tracker "
           "answers every burst step)", low=1e-4, high=10.0),
    Param("lockstep_timeout_s", 1.0,
           "sim lockstep: longest wall-time wait for a command before stepping (s)", low=1e-3, high=60.0),
    Param("diagnostics_rate_hz", 100.0, "rate of /sea/diagnostics (Hz, divides 1 kHz)", low=0.1, high=1000.0,
          read_only=False),
    Param("max_lag_s", 0.1, "realtime: backlog above which the tick schedule restarts (s)", low=1e-3, high=10.0),
    Param("realtime_priority", 0,
           "realtime and paced sim time: SCHED_FIFO priority 1..99 of the stepping thread (0: normal "
           "scheduling; lockstep and unpaced sim time never sleep and keep normal scheduling)", low=0, high=99),
    Param("dds_thread_priority", 0,
           "realtime: SCHED_FIFO priority 1..99 of this process's Fast DDS threads, which deliver the "
           "commands and share the writers' locks with the loop's publishes (0: normal scheduling)", low=0, high=99),
    Param("clock_rate_hz", 1000.0,
           "sim mode: rate of /clock in simulated time (Hz, 1 kHz divided by an integer; every state "
           "is stamped anyway, /clock only drives the other nodes' ROS clocks)", low=0.1, high=1000.0),
    Param("timing_record_path", "",
           "if set: record every tick (wall time, lateness, command delay) and write them to this .npz "
           "file at exit (bench/bench_graph_timing.py; '' = off)"),
    Param("timing_record_max_ticks", 1_200_000, "timing record: ticks kept at most (ticks, 20 min at 1 kHz)",
          low=0, high=100_000_000),
    Param("substeps", int(_DEFAULTS.substeps), "physics sub-steps per 1 ms control period", low=1, high=100),
    Param("command_delay_ticks", COMMAND_DELAY_TICKS,
           "designed command delay (control periods, 0..5): the command answering the state of tick k "
           "is applied from tick k + d on, like a fieldbus that sends it with the next cycle; an older "
           "command applied instead is a late command", low=0, high=5),
    Param("dob_enabled", bool(_DEFAULTS.dob_enabled), "SEA disturbance observer on"),
    Param("encoder_quantization", bool(_DEFAULTS.encoder_quantization), "quantise encoder readings"),
    Param("soft_limit_margin_rad", float(_DEFAULTS.soft_limit_margin_rad),
           "soft-limit wall starts this far outside the joint range (rad)", low=0.0, high=1.0),
    Param("soft_limit_stiffness_nm_rad", float(_DEFAULTS.soft_limit_stiffness_nm_rad),
           "soft-limit wall stiffness (Nm/rad)", low=0.0, high=1e5),
    Param("soft_limit_damping_nms_rad", float(_DEFAULTS.soft_limit_damping_nms_rad),
           "soft-limit wall damping (Nm per rad/s)", low=0.0, high=1e4),
    log_level_param(),
)


@options_of(PARAMETERS)
@dataclass(frozen=True)
class DriverParameters:
    """The driver node's parameters as its core reads them (one field per row of ``PARAMETERS``)."""

    robot_urdf: str = ""
    robot_actuators: str = ""
    payload_kg: float = 0.0
    initial_q_rad: tuple[float, ...] = (0.0, 0.0, 0.0)
    watchdog_timeout_s: float = 0.05
    zero_torque_damping_nms_rad: float = 5.0
    safe_mode: str = "hold"
    hold_stiffness_nm_rad: tuple[float, ...] = (200.0, 200.0, 60.0)
    hold_damping_nms_rad: tuple[float, ...] = (25.0, 25.0, 5.0)
    hold_blend_s: float = 0.02
    clock_mode: str = "realtime"
    lockstep: bool = False
    sim_speed: float = 2.0
    sim_max_delay_ticks: int = 4
    sim_wait_timeout_s: float = 0.02
    sim_max_lag_s: float = 0.005
    lockstep_timeout_s: float = 1.0
    diagnostics_rate_hz: float = 100.0
    max_lag_s: float = 0.1
    realtime_priority: int = 0
    dds_thread_priority: int = 0
    clock_rate_hz: float = 1000.0
    timing_record_path: str = ""
    timing_record_max_ticks: int = 1200000
    substeps: int = 10
    command_delay_ticks: int = 1
    dob_enabled: bool = True
    encoder_quantization: bool = True
    soft_limit_margin_rad: float = 0.05
    soft_limit_stiffness_nm_rad: float = 500.0
    soft_limit_damping_nms_rad: float = 20.0
    log_level: str = "info"


def driver_robot(p: DriverParameters) -> RobotModel | None:
    """The robot of ``robot_urdf`` + ``robot_actuators`` (None: both empty, the reference arm).

    Raises:
        InvalidConfig: only one of them given, or a file the robot loader refuses (its message).
    """
    from purpose_robot.robot_files import RobotFileError, robot_from_parameters

    try:
        return robot_from_parameters(p.robot_urdf, p.robot_actuators)
    except RobotFileError as exc:
        raise InvalidConfig(str(exc)) from None


def sim_config(p: DriverParameters, model: RobotModel | None = None) -> SimConfig:
    """The simulator's configuration from the node's parameters (``model``: the robot of
    :func:`driver_robot`, None for the reference arm)."""
    q0 = tuple(float(v) for v in p.initial_q_rad)
    if model is not None:
        if q0 == tuple(DriverParameters.initial_q_rad) and model.n_joints != len(q0):
            q0 = tuple(min(max(0.0, lo), hi) for lo, hi in zip(model.q_min_rad, model.q_max_rad, strict=True))
        if len(q0) != model.n_joints:
            raise InvalidConfig(f"initial_q_rad has {len(q0)} values; {model.name} has {model.n_joints} joints "
                                f"{list(model.joint_names)}")
    elif len(q0) != 3:
        raise InvalidConfig(f"initial_q_rad must have 3 values for the reference arm, got {list(q0)}")
    return SimConfig(model=model, payload_kg=p.payload_kg, q0_rad=q0, substeps=p.substeps,
                     dob_enabled=p.dob_enabled, encoder_quantization=p.encoder_quantization,
                     soft_limit_margin_rad=p.soft_limit_margin_rad,
                     soft_limit_stiffness_nm_rad=p.soft_limit_stiffness_nm_rad,
                     soft_limit_damping_nms_rad=p.soft_limit_damping_nms_rad)


def _every(rate_hz: float, name: str) -> int:
    """Control periods per message at ``rate_hz`` (the rate divides 1 kHz after rounding)."""
    period_s = _DEFAULTS.control_period_s
    if not rate_hz > 0.0 or rate_hz * period_s > 1.0:
        raise InvalidConfig(f"{name} must be in (0, {1.0 / period_s}] Hz, got {rate_hz}")
    return max(1, round(1.0 / (rate_hz * period_s)))


class SeaDriverNode(Node):
    """The simulated SEA driver. Call :meth:`start` after adding it to an executor.

    Args:
        in_process_controller: the commands come from :attr:`controller`, called by the stepping
            thread with every new state (the rt host, ``purpose_control.rt_host``), instead of
            from ``/sea/torque_command`` (which is then not subscribed).
    """

    def __init__(self, in_process_controller: bool = False, context: Any = None) -> None:
        super().__init__("sea_driver_sim", context=context)
        # in process the rt host checks the names against both nodes' tables (shared overrides)
        values = declare_all(self, PARAMETERS, check_unknown=not in_process_controller)
        p = self.params = build(DriverParameters, values, PARAMETERS)
        if p.log_level != DEFAULT_LOG_LEVEL:
            apply_log_level(self, p.log_level)
        self.clock_mode = p.clock_mode
        if self.clock_mode not in ("realtime", "sim"):
            raise InvalidConfig(f"clock_mode must be 'realtime' or 'sim', got {self.clock_mode!r}")
        self.lockstep = p.lockstep
        self.lockstep_timeout_s = p.lockstep_timeout_s
        self.sim_speed = p.sim_speed
        paced = self.clock_mode == "realtime" or (not self.lockstep and self.sim_speed > 0.0)
        # the stepping thread's SCHED_FIFO priority (a loop that never sleeps must not have one)
        self.loop_priority = max(0, p.realtime_priority) if paced else 0
        if not (math.isfinite(self.sim_speed) and self.sim_speed >= 0.0):
            raise InvalidConfig(f"sim_speed must be a real-time factor >= 0, got {self.sim_speed!r}")
        self.sim_max_lag_s = p.sim_max_lag_s
        self.sim_max_delay_ticks = p.sim_max_delay_ticks
        self.sim_wait_timeout_s = p.sim_wait_timeout_s
        self.max_lag_s = p.max_lag_s
        period_s = _DEFAULTS.control_period_s
        self._diag_every = _every(p.diagnostics_rate_hz, "diagnostics_rate_hz")
        self._clock_every = _every(p.clock_rate_hz, "clock_rate_hz")
        self.robot_model = driver_robot(p)
        self.config = sim_config(p, self.robot_model)
        self.period_ns = round(period_s * 1e9)
        self.sim = SeaArmSim(self.config)
        self.joint_names = self.sim.joint_names
        hold_kp, hold_d = list(p.hold_stiffness_nm_rad), list(p.hold_damping_nms_rad)
        if self.robot_model is not None:  # the defaults are the reference arm's: scale them to this robot
            kp_r, d_r = robot_hold_gains(self.robot_model.u_max_nm)
            if tuple(hold_kp) == DriverParameters.hold_stiffness_nm_rad:
                hold_kp = kp_r
            if tuple(hold_d) == DriverParameters.hold_damping_nms_rad:
                hold_d = d_r
        # The payload the driver is configured with (parameter, /sea/reset): its hold compensates
        # this one. /sim/payload changes the simulated world only, as a real driver would not know.
        self.configured_payload_kg = self.sim.payload_kg
        safe_mode = p.safe_mode
        self.watchdog = Watchdog(p.watchdog_timeout_s, p.zero_torque_damping_nms_rad,
                                 safe_mode=safe_mode,
                                 hold_torque=(GravityTorque(lambda: self.configured_payload_kg,
                                                            dynamics=getattr(self.sim, "_dyn", None))
                                              if safe_mode == HOLD else None),
                                 hold_stiffness_nm_rad=hold_kp,
                                 hold_damping_nms_rad=hold_d,
                                 blend_s=p.hold_blend_s, n_joints=self.sim.n_joints)
        self.counters = {k: 0 for k in ALL_COUNTER_NAMES}
        self.last_rejection: str | None = None
        self._lock = threading.Lock()  # sim, watchdog, counters: the loop thread vs /sea/reset
        self._last_cmd_stamp_ns: int | None = None  # stamp of the newest command received
        # Commands received, oldest first, until their turn: the command answering state k is
        # applied at the step from state k + d (d = command_delay_ticks).
        self.command_delay_ticks = p.command_delay_ticks
        if not 0 <= self.command_delay_ticks <= 5:
            raise InvalidConfig(f"command_delay_ticks must be 0..5, got {self.command_delay_ticks}")
        self._cmd_queue: deque[tuple[int, list[float]]] = deque(maxlen=16)
        self._applied_stamp_ns: int | None = None  # stamp of the command applied last
        # In-process controller (the rt host): called with every new state, its answer is queued
        # like a received command; None = commands come over /sea/torque_command.
        self.controller: Callable[[int, Sequence[float], Sequence[float], Sequence[float]],
                                  Sequence[float] | None] | None = None
        self.post_tick: Callable[[], None] | None = None  # the controller's slack work (statuses)
        self.clock_follower: Callable[[int], None] | None = None  # told each /clock stamp (in process)
        # The rt host's sending thread (purpose_ros.loop_publisher): the states, /clock and the
        # diagnostics go to observers only there, so the loop hands them over instead of sending.
        self.offload: LoopPublisher | None = None
        self._tick_offset = 0  # ticks before the last reset: published time never goes back
        self._wall_t0_ns = time.time_ns()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ticker: RealtimeTicker | None = None  # real time: its misses are the deadline misses
        self._pacer: RealtimeTicker | None = None  # the running schedule (real time or paced sim)
        self._diag_validated = False
        self._loop_t0: float | None = None  # wall (monotonic) start of the stepping loop, s
        self._rtf_window: tuple[float, int] | None = None  # (wall s, steps) at the window start

        # Timing record (bench/bench_graph_timing.py): per tick, wall start (monotonic s), lateness
        # (s) and the command delay (ticks; -1 = no fresh command).
        self._record_path = p.timing_record_path
        self._record_max = p.timing_record_max_ticks if self._record_path else 0
        self._rec_t, self._rec_late, self._rec_delay = array("d"), array("d"), array("i")
        self._rec_pub = array("d")  # wall time (monotonic s) when the tick's state was published
        self._rec_end = array("d")  # wall time (monotonic s) when the tick's work ended
        self._rec_stamp = array("q")  # the stamp of that state (ns)

        self.pub_joint = self.create_publisher(JointState, "/joint_states", QOS_1KHZ)
        self._js = JointStateEncoder(self.joint_names)  # states go out as CDR bytes (no message object)
        self.pub_diag = self.create_publisher(String, "/sea/diagnostics", QOS_DIAGNOSTICS)
        self.pub_clock = (self.create_publisher(Clock, "/clock", QOS_1KHZ)
                          if self.clock_mode == "sim" else None)
        self.cmd_in: PolledSubscription | None = (
            None if in_process_controller else
            PolledSubscription(self, JointState, "/sea/torque_command", QOS_COMMAND_IN))
        self.create_subscription(String, "/sea/reset", self._on_reset, QOS_REQUEST)
        # the simulated world's inputs, with the message info: their log line says how late each
        # was taken (DDS source timestamp -> this callback; two-argument callbacks, rclpy's
        # annotation knows only one)
        self.create_subscription(WrenchStamped, "/sim/external_wrench", self._on_external_wrench, QOS_REQUEST)  # type: ignore[arg-type]
        self.create_subscription(String, "/sim/external_push", self._on_external_push, QOS_REQUEST)  # type: ignore[arg-type]
        self.create_subscription(Float64, "/sim/payload", self._on_sim_payload, QOS_REQUEST)  # type: ignore[arg-type]
        # ros2 param set: the live rows of PARAMETERS take effect at once (_apply_live)
        watch_live(self, PARAMETERS, DriverParameters, lambda: self.params, self._apply_live)
        self.get_logger().info(
            f"SEA driver: robot {'reference arm' if self.robot_model is None else self.robot_model.urdf_path} "
            f"({self.sim.n_joints} joints {list(self.joint_names)}), clock_mode={self.clock_mode} "
            f"lockstep={self.lockstep} "
            f"{'' if self.clock_mode != 'sim' or self.lockstep else f'sim_speed={self.sim_speed} '}"
            f"payload={self.config.payload_kg} kg "
            f"q0={list(self.config.q0_rad)} rad, watchdog {self.watchdog.timeout_s} s")

    def _apply_live(self, old: DriverParameters, new: DriverParameters) -> None:
        """A live set accepted (executor thread): the diagnostics rate takes effect at the next tick,
        the log level at once."""
        with self._lock:
            self.params = new
            self._diag_every = _every(new.diagnostics_rate_hz, "diagnostics_rate_hz")
        if new.log_level != old.log_level:
            apply_log_level(self, new.log_level)
        self.get_logger().info(f"parameters set live: diagnostics_rate_hz {new.diagnostics_rate_hz} Hz (every "
                               f"{self._diag_every} ticks), log_level {new.log_level}")

    # ----------------------------------------------------------------- time
    def _state_stamp_ns(self) -> int:
        """Stamp of the current state: sim time (sim mode) or its wall-clock deadline (realtime)."""
        ticks = self._tick_offset + self.sim.steps
        base = 0 if self.clock_mode == "sim" else self._wall_t0_ns
        return base + ticks * self.period_ns

    # ----------------------------------------------------------------- command intake (loop thread)
    def _intake(self) -> int:
        """Take every waiting torque command (non-blocking; keep-last 2), check each, feed the newest
        valid one to the watchdog. Called by the loop thread with ``_lock`` held.

        Returns:
            the number of commands taken.
        """
        n = 0
        if self.cmd_in is None:  # the in-process controller queues its commands itself
            return n
        take = self.cmd_in.take
        while True:
            raw = take()
            if raw is None:
                return n
            n += 1
            try:
                msg = decode_joint_state(raw)
                if _is_abstention(msg.name, msg.position, msg.velocity, msg.effort, self.joint_names):
                    # the tracker's "no command" (idle, fault): the state is answered (a lockstep
                    # wait ends), the watchdog is not fed, so the safe mode holds the arm
                    self.counters["abstentions"] += 1
                    self._last_cmd_stamp_ns = max(self._last_cmd_stamp_ns or 0,
                                                  min(msg.stamp_ns, self._state_stamp_ns()))
                    continue
                tau = parse_torque_command(msg.name, msg.effort, self.joint_names)
            except (CdrError, InvalidCommand) as exc:
                self.counters["commands_rejected"] += 1
                self.last_rejection = f"command: {exc}"
                self.get_logger().warning(f"rejected torque command: {exc}", throttle_duration_sec=1.0)
                continue
            self._queue_command(msg.stamp_ns, tau)

    def _queue_command(self, stamp_ns: int, tau: list[float]) -> None:
        """Queue an accepted command for the step it is due at (``_lock`` held).

        The stamp says which state the command answers. A stamp later than the current state's,
        or one older than a command already queued or applied (a hand-sent command stamped 0, a
        late answer), is taken as answering the current state; a second command for the same
        state replaces the first."""
        self.counters["commands_accepted"] += 1
        now_ns = self._state_stamp_ns()
        stamp_ns = min(int(stamp_ns), now_ns)
        queue = self._cmd_queue
        newest = queue[-1][0] if queue else self._applied_stamp_ns
        if newest is not None and (stamp_ns < newest or (not queue and stamp_ns == newest)):
            stamp_ns = now_ns
        if queue and stamp_ns == queue[-1][0]:
            queue[-1] = (stamp_ns, tau)
        else:
            queue.append((stamp_ns, tau))
        self._last_cmd_stamp_ns = stamp_ns

    def _select_command(self, state_stamp_ns: int) -> None:
        """Feed the watchdog with the newest queued command due for the step from the current
        state: the one answering the state ``command_delay_ticks`` ticks ago, or an older one if
        that is late (``_lock`` held)."""
        due_ns = state_stamp_ns - self.command_delay_ticks * self.period_ns
        queue = self._cmd_queue
        chosen = None
        while queue and queue[0][0] <= due_ns:
            chosen = queue.popleft()
        if chosen is not None:
            self._applied_stamp_ns = chosen[0]
            self.watchdog.feed(self.sim.t_s, chosen[1])

    def _wait_for_command(self, done: Any, timeout_s: float) -> bool:
        """Take commands until ``done()`` (checked with ``_lock`` held) or ``timeout_s`` of wall time.

        Returns:
            False if it timed out (or the node is stopping).
        """
        deadline = time.monotonic() + timeout_s
        if self.cmd_in is None:  # the in-process controller has answered already, or will not
            with self._lock:
                return bool(done())
        while True:
            with self._lock:
                self._intake()
                if done():
                    return True
            left = deadline - time.monotonic()
            if left <= 0.0 or self._stop.is_set():
                return False
            self.cmd_in.wait(min(left, 0.02))  # blocks without CPU; 20 ms chunks to see a stop

    # ----------------------------------------------------------------- callbacks (executor thread)
    def _on_reset(self, msg: String) -> None:
        try:
            q, payload = parse_reset(msg.data, self.sim.n_joints)
            with self._lock:
                self._tick_offset += self.sim.steps
                self.sim.reset(q, payload)
                self.configured_payload_kg = self.sim.payload_kg
                self.watchdog.reset()
                self._last_cmd_stamp_ns = None
                self._applied_stamp_ns = None
                self._cmd_queue.clear()
                self.counters["resets"] += 1
        except InvalidReset as exc:
            with self._lock:
                self.counters["resets_rejected"] += 1
                self.last_rejection = f"reset: {exc}"
            self.get_logger().warning(f"rejected reset: {exc}", throttle_duration_sec=1.0)
            return
        self.get_logger().info(f"reset to q={list(q)} rad, payload={self.sim.payload_kg} kg")

    def _sim_input_rejected(self, what: str, counter: str, exc: Exception) -> None:
        with self._lock:
            self.counters[counter] += 1
            self.last_rejection = f"{what}: {exc}"
        self.get_logger().warning(f"rejected {what}: {exc}", throttle_duration_sec=1.0)

    def _sim_input_timing(self, info: Any) -> str:
        """How late a /sim/* message was taken: its DDS source timestamp (the publisher's wall
        clock) to its reception by this process, and to now (the callback), ms; the driver's
        time now."""
        now_ns = time.time_ns()
        src = info.get("source_timestamp") if isinstance(info, dict) else None
        rcv = info.get("received_timestamp") if isinstance(info, dict) else None
        if not isinstance(src, int) or src <= 0:
            return ""
        rcv_ms = f"received {1e-6 * (rcv - src):.1f} ms, " if isinstance(rcv, int) and rcv > 0 else ""
        return (f" ({rcv_ms}taken {1e-6 * (now_ns - src):.1f} ms after it was sent; "
                f"driver time {1e-9 * self._state_stamp_ns():.3f} s)")

    def _on_external_wrench(self, msg: WrenchStamped, info: Any) -> None:
        """/sim/external_wrench: the held external force (world frame) from the next step on."""
        f, t = msg.wrench.force, msg.wrench.torque
        try:
            force = parse_external_wrench(msg.header.frame_id, (f.x, f.y, f.z), (t.x, t.y, t.z), self.sim.ee_dims)
            with self._lock:
                self.sim.set_external_force(force)
                self.counters["external_forces"] += 1
        except InvalidSimInput as exc:
            self._sim_input_rejected("external wrench", "external_forces_rejected", exc)
            return
        self.get_logger().info(f"external force held: {list(force)} N (world frame){self._sim_input_timing(info)}")

    def _on_external_push(self, msg: String, info: Any) -> None:
        """/sim/external_push: a force for a duration, on top of the held one."""
        try:
            force, duration_s = parse_push(msg.data, self.sim.ee_dims)
            with self._lock:
                self.sim.set_external_force(force, duration_s=duration_s)
                self.counters["external_forces"] += 1
        except InvalidSimInput as exc:
            self._sim_input_rejected("external push", "external_forces_rejected", exc)
            return
        self.get_logger().info(f"external push: {list(force)} N for {duration_s} s{self._sim_input_timing(info)}")

    def _on_sim_payload(self, msg: Float64, info: Any) -> None:
        """/sim/payload: the simulated payload (kg) from the next step on (the hold keeps the
        configured one)."""
        try:
            payload = parse_sim_payload(msg.data)
            with self._lock:
                self.sim.set_payload(payload)
                self.counters["payload_changes"] += 1
        except InvalidSimInput as exc:
            self._sim_input_rejected("payload", "payload_changes_rejected", exc)
            return
        self.get_logger().info(f"simulated payload now {payload} kg{self._sim_input_timing(info)}")

    # ----------------------------------------------------------------- loop
    def _tick(self) -> None:
        """Take the waiting commands, step the sim one period under the watchdog's command and
        publish the new state."""
        with self._lock:
            self._intake()
            self._select_command(self._state_stamp_ns())
            tau = self.watchdog.command(self.sim.t_s, self.sim.velocity_rad_s(), self.sim.sensor_values()[0])
            delay = -1
            if self.watchdog.mode == TRACKING and self._applied_stamp_ns is not None:
                # ticks between the state this command answered and the state it is applied to
                delay = max(0, round((self._state_stamp_ns() - self._applied_stamp_ns) / self.period_ns))
                c = self.counters
                c["commanded_steps"] += 1
                c["command_delay_ticks_sum"] += delay
                if delay > c["command_delay_ticks_max"]:
                    c["command_delay_ticks_max"] = delay
                if delay > self.command_delay_ticks:
                    c["late_commands"] += 1
            if len(self._rec_t) < self._record_max:
                self._rec_t.append(time.monotonic())
                self._rec_late.append(self._pacer.last_late_s if self._pacer is not None else 0.0)
                self._rec_delay.append(delay)
            self.sim.step(tau)
            q, qd, tau_meas = self.sim.sensor_values()
            stamp_ns = self._state_stamp_ns()
            if len(self._rec_stamp) < len(self._rec_t):
                self._rec_stamp.append(stamp_ns)
            self.counters["steps"] += 1
            self.counters["watchdog_trips"] = self.watchdog.trips
            if self.sim.saturated_any():
                self.counters["saturated_steps"] += 1
            if self._ticker is not None:
                self.counters["deadline_misses"] = self._ticker.stats.deadline_misses
            self._update_rate()
            steps = self.sim.steps
        self._publish_values(stamp_ns, q, qd, tau_meas, clock=steps % self._clock_every == 0)
        if len(self._rec_pub) < len(self._rec_t):
            self._rec_pub.append(time.monotonic())
        if self.controller is not None:
            self._control(stamp_ns, q, qd, tau_meas)
        diag_tick = steps % self._diag_every == 0
        if diag_tick:  # after the state: its ~0.1 ms must not delay the tracker
            with self._lock:
                diag = self._diagnostics(self.sim.measure(), stamp_ns)
            if self.offload is None:
                self._publish_diagnostics(diag)
            else:
                self.offload.send(self._publish_diagnostics, diag)  # json.dumps there too
        # The controller's statuses on another tick than the diagnostics: the two JSON texts in one
        # tick (0.3-0.6 ms under load) were the ticks that started the next one late.
        if self.post_tick is not None and (not diag_tick or self._diag_every == 1):
            self.post_tick()
        if self.offload is not None:
            self.offload.flush()
        if len(self._rec_end) < len(self._rec_t):
            self._rec_end.append(time.monotonic())

    def _control(self, stamp_ns: int, q: list[float], qd: list[float], tau: list[float]) -> None:
        """Ask the in-process controller for the answer to this state and queue it."""
        assert self.controller is not None
        cmd = self.controller(stamp_ns, q, qd, tau)
        if cmd is not None:
            with self._lock:
                self._queue_command(stamp_ns, list(cmd))

    def _update_rate(self) -> None:
        """Wall time of the loop and the real-time factor achieved over the last window."""
        if self._loop_t0 is None:
            return
        now = time.monotonic()
        steps = self.counters["steps"]
        self.counters["loop_wall_time_ms"] = int(1e3 * (now - self._loop_t0))
        if self._rtf_window is None:
            self._rtf_window = (now, steps)
        elif now - self._rtf_window[0] >= RTF_WINDOW_S:
            t_w, n_w = self._rtf_window
            rtf = (steps - n_w) * self.config.control_period_s / (now - t_w)
            self.counters["real_time_factor_permille"] = int(round(1e3 * rtf))
            self._rtf_window = (now, steps)

    def _publish_state(self, m: Measurement, stamp_ns: int, clock: bool = True) -> None:
        self._publish_values(stamp_ns, m.q_rad.tolist(), m.qd_rad_s.tolist(), m.tau_nm.tolist(), clock)

    def _publish_values(self, stamp_ns: int, q: list[float], qd: list[float], tau: list[float],
                        clock: bool = True) -> None:
        data = self._js.encode(stamp_ns, q, qd, tau)
        out = self.offload
        if out is None:
            self.pub_joint.publish(data)
            if self.pub_clock is not None and clock:
                self._send_clock(stamp_ns)
        else:
            out.send(self.pub_joint.publish, data)
            if self.pub_clock is not None and clock:
                out.send(self._send_clock, stamp_ns)

    def _send_clock(self, stamp_ns: int) -> None:
        assert self.pub_clock is not None
        msg = Clock()  # a new message: with an offload the previous one may still be queued
        msg.clock.sec, msg.clock.nanosec = stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000
        self.pub_clock.publish(msg)
        if self.clock_follower is not None:
            self.clock_follower(stamp_ns)

    def _publish_diagnostics(self, diag: dict[str, Any]) -> None:
        # Schema validation costs ~2.5 ms (jsonschema): it runs on the first report and in the
        # tests; the 100 Hz stream is only serialised (non-finite numbers still refused).
        if not self._diag_validated:
            msgs_json.validate("sea_diagnostics", diag)
            self._diag_validated = True
        self.pub_diag.publish(String(data=json.dumps(diag, allow_nan=False, separators=(",", ":"))))

    def _diagnostics(self, m: Measurement, stamp_ns: int) -> dict[str, Any]:
        return diagnostics(m, stamp_s=stamp_ns * 1e-9, mode=self.watchdog.mode, clock_mode=self.clock_mode,
                           lockstep=self.lockstep, payload_kg=self.sim.payload_kg, counters=self.counters,
                           last_rejection=self.last_rejection, external_force_n=self.sim.external_force_n(),
                           joint_names=self.joint_names)

    def _raise_loop_priority(self) -> None:
        priority = self.loop_priority
        if priority > 0:
            # The executor thread must hand the GIL back quickly when the loop wakes up (never
            # longer than what the process set already: the rt host asks for 0.2 ms).
            sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
        outcome = set_realtime_priority(priority)
        if priority > 0 and "refused" in outcome:
            self.get_logger().warning(f"{self.clock_mode} loop: {outcome}")
        else:
            self.get_logger().info(f"{self.clock_mode} loop: {outcome}")

    def _run_realtime(self) -> None:
        self._raise_loop_priority()
        dds_priority = self.params.dds_thread_priority
        if dds_priority > 0:
            outcome = raise_dds_threads(dds_priority)
            (self.get_logger().warning if "refused" in outcome else self.get_logger().info)(outcome)
        self._ticker = self._pacer = RealtimeTicker(self.config.control_period_s, max_lag_s=self.max_lag_s)
        self._ticker.run(self._tick, self._stop.is_set)

    def _run_sim(self) -> None:
        if not self.lockstep and self.sim_speed > 0.0:
            # Paced by the wall clock at sim_speed x real time; after a stall the pacing restarts
            # (sim time does not have to catch up with the wall clock) instead of bursting steps
            # a tracker in another process could not answer in time. An in-process tracker answers
            # every step whatever the burst: there the pacing catches up a stall of up to
            # IN_PROCESS_SIM_MAX_LAG_S, so the achieved factor is the one asked for (a 0.2 s stall
            # of the whole VM cost a run 400 steps with real time's 0.1 s).
            self._raise_loop_priority()  # paced: it sleeps between steps like the real-time loop
            period_s = self.config.control_period_s / self.sim_speed
            lag_s = (max(self.max_lag_s, IN_PROCESS_SIM_MAX_LAG_S) if self.controller is not None
                     else self.sim_max_lag_s)
            self._pacer = RealtimeTicker(period_s, max_lag_s=max(lag_s, period_s))
            self._pacer.run(self._paced_tick, self._stop.is_set)
            return
        while not self._stop.is_set():
            if not self.lockstep:
                self._paced_tick()  # as fast as possible, still holding for a late tracker
                continue
            with self._lock:
                want = self._state_stamp_ns()
            if not self._wait_for_command(lambda w=want: self._last_cmd_stamp_ns == w,
                                          self.lockstep_timeout_s):
                if self._stop.is_set():
                    return
                with self._lock:
                    self.counters["lockstep_timeouts"] += 1
            self._tick()

    def _paced_tick(self) -> None:
        """One paced step: while commands flow, first wait (bounded) until the latest command is at
        most ``sim_max_delay_ticks`` old, so a slow tracker slows the simulation instead of being
        answered later and later."""
        if self.sim_max_delay_ticks >= 0:
            with self._lock:
                self._intake()
                oldest_ns = self._state_stamp_ns() - self.sim_max_delay_ticks * self.period_ns
                hold = (self.watchdog.mode == TRACKING and self._last_cmd_stamp_ns is not None
                        and self._last_cmd_stamp_ns < oldest_ns)
            if hold and not self._wait_for_command(
                    lambda: self._last_cmd_stamp_ns is None or self._last_cmd_stamp_ns >= oldest_ns,
                    self.sim_wait_timeout_s):
                if self._stop.is_set():
                    return
                with self._lock:
                    self.counters["lockstep_timeouts"] += 1
        self._tick()

    def _loop(self) -> None:
        try:
            if self.clock_mode == "sim" and self.lockstep and self.controller is None:
                # The state at t = 0 must reach the tracker, or lockstep waits for an answer to a
                # message nobody received: hold until a /joint_states reader has matched (an
                # in-process controller gets it by a call).
                self.get_logger().info("lockstep: waiting for a /joint_states subscriber")
                while self.pub_joint.get_subscription_count() == 0 and not self._stop.wait(0.01):
                    pass
            with self._lock:
                m = self.sim.measure()
                stamp_ns = self._state_stamp_ns()
                diag = self._diagnostics(m, stamp_ns)
            self._publish_state(m, stamp_ns)  # the state at t = 0
            if self.controller is not None:
                self._control(stamp_ns, m.q_rad.tolist(), m.qd_rad_s.tolist(), m.tau_nm.tolist())
            self._publish_diagnostics(diag)
            self._loop_t0 = time.monotonic()
            if self.clock_mode == "sim":
                self._run_sim()
            else:
                self._run_realtime()
        except Exception as exc:  # noqa: BLE001 - the loop thread must not die silently
            if self._stop.is_set() or not self.context.ok():
                return  # publishing raced with shutdown (SIGINT/SIGTERM)
            self.get_logger().fatal(f"driver loop failed: {type(exc).__name__}: {exc}")
            self._failed = True
            rclpy.try_shutdown()

    def start(self) -> None:
        """Start the stepping thread (publishes the initial state first)."""
        self._failed = False
        self._thread = threading.Thread(target=self._loop, name="sea_driver_loop", daemon=True)
        self._thread.start()

    def timing_summary(self) -> str:
        """One line: steps, achieved real-time factor and command delay since the loop started."""
        c = self.counters
        wall_s = 1e-3 * c["loop_wall_time_ms"]
        rtf = c["steps"] * self.config.control_period_s / wall_s if wall_s > 0 else math.nan
        mean = c["command_delay_ticks_sum"] / c["commanded_steps"] if c["commanded_steps"] else math.nan
        cpu_us = 1e6 * time.process_time() / max(c["steps"], 1)
        return (f"{c['steps']} steps in {wall_s:.1f} s wall (real-time factor {rtf:.2f}, process CPU "
                f"{cpu_us:.0f} us per step), command delay "
                f"mean {mean:.2f} / max {c['command_delay_ticks_max']} ticks over {c['commanded_steps']} "
                f"commanded steps, {c['deadline_misses']} deadline misses, {c['lockstep_timeouts']} lockstep timeouts, "
                f"{c['watchdog_trips']} watchdog trips")

    def stop(self) -> None:
        """Stop the stepping thread and release the simulator."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.sim.close()
        print(f"sea_driver_sim: {self.timing_summary()}", file=sys.stderr, flush=True)
        if self._record_path:
            self.write_timing_record(Path(self._record_path))

    def write_timing_record(self, path: Path) -> None:
        """The per-tick timing record as ``.npz``: ``t_s`` (wall start of each tick, CLOCK_MONOTONIC
        s, comparable across processes), ``late_s`` (start minus deadline, s; 0 in lockstep and
        unpaced sim), ``delay_ticks`` (command delay; -1 = no fresh command), ``publish_s`` (when
        the tick's state was published, monotonic s), ``end_s`` (when its work ended, monotonic s),
        ``stamp_ns`` (the stamp of each tick's state),
        ``period_s`` and ``command_delay_ticks`` (the designed delay: a larger one is a late command)."""
        period = self.config.control_period_s
        if self.clock_mode == "sim" and not self.lockstep and self.sim_speed > 0.0:
            period /= self.sim_speed
        np.savez(path, t_s=np.frombuffer(self._rec_t, dtype=np.float64),
                 late_s=np.frombuffer(self._rec_late, dtype=np.float64),
                 delay_ticks=np.frombuffer(self._rec_delay, dtype=np.int32), period_s=np.float64(period),
                 publish_s=np.frombuffer(self._rec_pub, dtype=np.float64),
                 end_s=np.frombuffer(self._rec_end, dtype=np.float64),
                 stamp_ns=np.frombuffer(self._rec_stamp, dtype=np.int64),
                 clock_mode=np.str_(self.clock_mode), command_delay_ticks=np.int32(self.command_delay_ticks))

    @property
    def failed(self) -> bool:
        return bool(getattr(self, "_failed", False))


def _is_abstention(names: Sequence[str], position: Sequence[float], velocity: Sequence[float],
                   effort: Sequence[float], joint_names: Sequence[str] = JOINT_NAMES) -> bool:
    """A command message that says "no command": the joint names and nothing else."""
    return not effort and not position and not velocity and sorted(names) == sorted(joint_names)


def main(args: list[str] | None = None) -> int:
    """Entry point: configure loopback DDS, spin, exit 0 on SIGINT/SIGTERM."""
    parent_watch.start_from_env("sea_driver_sim")  # started by run_stack: stop when it dies
    localhost.configure()
    rclpy.init(args=args)
    node: SeaDriverNode | None = None
    code = 0
    try:
        node = SeaDriverNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node.start()
        executor.spin()  # /sea/reset and the parameter services; the loop thread takes the commands
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (InvalidConfig, InvalidReset, InvalidParameter) as exc:
        code = refuse_start("sea_driver_sim", exc, shutdown=False)  # (the finally shuts rclpy down)
    except Exception:
        # a signal during start-up (mid-construction) or inside rclpy's take_message
        if not stopping_by_signal():
            raise
    finally:
        if node is not None:
            node.stop()
            if node.failed:
                code = 1
            node.destroy_node()
        rclpy.try_shutdown()
    return code
