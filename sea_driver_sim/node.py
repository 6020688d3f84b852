"""ROS 2 shell of the simulated SEA driver (``python -m sea_driver_sim``).

Topics (docs/architecture.md): publishes ``/joint_states`` (1 kHz, position rad, velocity
rad/s, effort = measured spring torque Nm), ``/sea/diagnostics`` (JSON, schema
``msgs_json/sea_diagnostics.schema.json``) and, in sim clock mode, ``/clock``; subscribes to
``/sea/torque_command`` (JointState, name + effort Nm) and ``/sea/reset`` (JSON
``{"q_rad": [3], "payload_kg": x}``).

Clock modes: ``realtime`` steps every due 1 ms tick against the wall clock on a dedicated
thread (:class:`~sea_driver_sim.realtime.RealtimeTicker`); ``sim`` publishes ``/clock`` with every
state and either

- paces the steps by the wall clock at ``sim_speed`` times real time (``sim_speed = 0``: as fast
  as it can), applying the latest command received (it answers an earlier state: the command
  delay, in ticks, is counted), or
- with ``lockstep`` waits after publishing the state for step k for a command stamped with that
  state's stamp (up to ``lockstep_timeout_s`` of wall time): deterministic, but each step costs
  a DDS round trip. In lockstep it publishes nothing until a ``/joint_states`` subscriber has
  matched.

The node only translates messages and owns the loop: physics is in :mod:`sea_driver_sim.sim`,
input checks in :mod:`sea_driver_sim.commands`, the watchdog in :mod:`sea_driver_sim.watchdog`.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from typing import Any

from purpose_ros import localhost
from purpose_ros.params import Param, declare_all

localhost.configure()  # before rclpy is imported: loopback-only DDS (idempotent)

import rclpy  # noqa: E402
from builtin_interfaces.msg import Time as TimeMsg  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402

import msgs_json  # noqa: E402
from purpose_robot.description import JOINT_NAMES  # noqa: E402
from sea_driver_sim.commands import parse_reset, parse_torque_command  # noqa: E402
from sea_driver_sim.errors import InvalidCommand, InvalidConfig, InvalidReset  # noqa: E402
from sea_driver_sim.realtime import (  # noqa: E402
    SIM_MAX_DELAY_TICKS_DEFAULT,
    SIM_SPEED_DEFAULT,
    RealtimeTicker,
    set_realtime_priority,
)
from sea_driver_sim.report import ALL_COUNTER_NAMES, diagnostics  # noqa: E402
from sea_driver_sim.sim import Measurement, SeaArmSim, SimConfig  # noqa: E402
from sea_driver_sim.watchdog import TRACKING, Watchdog  # noqa: E402

# 1 kHz streams: reliable, keep-last 100 (a stall over 10 ms loses messages at depth 10).
QOS_1KHZ = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
# The driver's reader of /sea/torque_command keeps only the newest commands: only the latest is
# applied, and a backlog (the executor thread losing the GIL to the stepping loop) would apply
# commands tens of ticks late. Lockstep is unaffected: one command is outstanding at a time.
QOS_COMMAND_IN = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE)
QOS_REQUEST = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
QOS_DIAGNOSTICS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE)

_DEFAULTS = SimConfig()
RTF_WINDOW_S = 1.0  # wall-clock window of the achieved real-time factor counter


# Every parameter, declared once: name, default, description with unit.
PARAMETERS: tuple[Param, ...] = (
    Param("payload_kg", float(_DEFAULTS.payload_kg), "point mass at the end effector (kg, >= 0)"),
    Param("initial_q_rad", [float(v) for v in _DEFAULTS.q0_rad], "initial link angles, 3 floats (rad)"),
    Param("watchdog_timeout_s", 0.05,
           "no fresh command for this long -> zero-torque mode (s; sim time in sim mode)"),
    Param("zero_torque_damping_nms_rad", 5.0, "joint damping rendered in zero-torque mode (Nm per rad/s)"),
    Param("clock_mode", "realtime", "'realtime' (1 kHz against the wall clock) or 'sim' (publish /clock)"),
    Param("lockstep", False, "sim mode: wait for the command stamped like the last state before stepping"),
    Param("sim_speed", SIM_SPEED_DEFAULT,
           "sim mode without lockstep: target real-time factor of the wall-clock pacing (0: as fast as "
           "possible)"),
    Param("sim_max_delay_ticks", SIM_MAX_DELAY_TICKS_DEFAULT,
           "sim pacing: while commands flow, hold a step until the latest command answers a state at "
           "most this many ticks old (ticks, >= 0; -1: never wait)"),
    Param("sim_wait_timeout_s", 0.02,
           "sim pacing: longest wall-time hold of one step for a command (s; counted as a lockstep timeout)"),
    Param("sim_max_lag_s", 0.005,
           "sim pacing: wall-clock backlog above which the pacing restarts instead of bursting (s)"),
    Param("lockstep_timeout_s", 1.0,
           "sim lockstep: longest wall-time wait for a command before stepping (s)"),
    Param("diagnostics_rate_hz", 100.0, "rate of /sea/diagnostics (Hz, divides 1 kHz)"),
    Param("max_lag_s", 0.1, "realtime: backlog above which the tick schedule restarts (s)"),
    Param("realtime_priority", 0,
           "realtime: SCHED_FIFO priority 1..99 of the stepping thread (0: normal scheduling)"),
    Param("executor_priority", 0,
           "realtime: SCHED_FIFO priority 1..99 of the executor thread that takes the torque commands "
           "(0: normal scheduling)"),
    Param("substeps", int(_DEFAULTS.substeps), "physics sub-steps per 1 ms control period"),
    Param("dob_enabled", bool(_DEFAULTS.dob_enabled), "SEA disturbance observer on"),
    Param("encoder_quantization", bool(_DEFAULTS.encoder_quantization), "quantise encoder readings"),
    Param("soft_limit_margin_rad", float(_DEFAULTS.soft_limit_margin_rad),
           "soft-limit wall starts this far outside the joint range (rad)"),
    Param("soft_limit_stiffness_nm_rad", float(_DEFAULTS.soft_limit_stiffness_nm_rad),
           "soft-limit wall stiffness (Nm/rad)"),
    Param("soft_limit_damping_nms_rad", float(_DEFAULTS.soft_limit_damping_nms_rad),
           "soft-limit wall damping (Nm per rad/s)"),
)


def _stamp(ns: int) -> TimeMsg:
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _stamp_ns(stamp: TimeMsg) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class SeaDriverNode(Node):
    """The simulated SEA driver. Call :meth:`start` after adding it to an executor."""

    def __init__(self) -> None:
        super().__init__("sea_driver_sim")
        declare_all(self, PARAMETERS)
        g = self._get
        self.clock_mode = str(g("clock_mode"))
        if self.clock_mode not in ("realtime", "sim"):
            raise InvalidConfig(f"clock_mode must be 'realtime' or 'sim', got {self.clock_mode!r}")
        self.lockstep = bool(g("lockstep"))
        self.lockstep_timeout_s = float(g("lockstep_timeout_s"))
        self.sim_speed = float(g("sim_speed"))
        if not (math.isfinite(self.sim_speed) and self.sim_speed >= 0.0):
            raise InvalidConfig(f"sim_speed must be a real-time factor >= 0, got {self.sim_speed!r}")
        self.sim_max_lag_s = float(g("sim_max_lag_s"))
        self.sim_max_delay_ticks = int(g("sim_max_delay_ticks"))
        self.sim_wait_timeout_s = float(g("sim_wait_timeout_s"))
        self.max_lag_s = float(g("max_lag_s"))
        rate = float(g("diagnostics_rate_hz"))
        period_s = _DEFAULTS.control_period_s
        if not rate > 0.0 or rate * period_s > 1.0:
            raise InvalidConfig(f"diagnostics_rate_hz must be in (0, {1.0 / period_s}] Hz, got {rate}")
        self._diag_every = max(1, round(1.0 / (rate * period_s)))
        self.config = SimConfig(
            payload_kg=float(g("payload_kg")),
            q0_rad=tuple(float(v) for v in g("initial_q_rad")),  # type: ignore[arg-type]
            substeps=int(g("substeps")),
            dob_enabled=bool(g("dob_enabled")),
            encoder_quantization=bool(g("encoder_quantization")),
            soft_limit_margin_rad=float(g("soft_limit_margin_rad")),
            soft_limit_stiffness_nm_rad=float(g("soft_limit_stiffness_nm_rad")),
            soft_limit_damping_nms_rad=float(g("soft_limit_damping_nms_rad")),
        )
        self.period_ns = round(period_s * 1e9)
        self.sim = SeaArmSim(self.config)
        self.watchdog = Watchdog(float(g("watchdog_timeout_s")), float(g("zero_torque_damping_nms_rad")))
        self.counters = {k: 0 for k in ALL_COUNTER_NAMES}
        self.last_rejection: str | None = None
        self._lock = threading.Lock()
        self._cmd_cv = threading.Condition(self._lock)
        self._last_cmd_stamp_ns: int | None = None
        self._tick_offset = 0  # ticks before the last reset: published time never goes back
        self._wall_t0_ns = time.time_ns()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ticker: RealtimeTicker | None = None
        self._diag_validated = False
        self._loop_t0: float | None = None  # wall (monotonic) start of the stepping loop, s
        self._rtf_window: tuple[float, int] | None = None  # (wall s, steps) at the window start

        self.pub_joint = self.create_publisher(JointState, "/joint_states", QOS_1KHZ)
        self.pub_diag = self.create_publisher(String, "/sea/diagnostics", QOS_DIAGNOSTICS)
        self.pub_clock = (self.create_publisher(Clock, "/clock", QOS_1KHZ)
                          if self.clock_mode == "sim" else None)
        self.create_subscription(JointState, "/sea/torque_command", self._on_command, QOS_COMMAND_IN)
        self.create_subscription(String, "/sea/reset", self._on_reset, QOS_REQUEST)
        self.get_logger().info(
            f"SEA driver: clock_mode={self.clock_mode} lockstep={self.lockstep} "
            f"{'' if self.clock_mode != 'sim' or self.lockstep else f'sim_speed={self.sim_speed} '}"
            f"payload={self.config.payload_kg} kg "
            f"q0={list(self.config.q0_rad)} rad, watchdog {self.watchdog.timeout_s} s")

    def _get(self, name: str) -> Any:
        return self.get_parameter(name).value

    # ----------------------------------------------------------------- time
    def _state_stamp_ns(self) -> int:
        """Stamp of the current state: sim time (sim mode) or its wall-clock deadline (realtime)."""
        ticks = self._tick_offset + self.sim.steps
        base = 0 if self.clock_mode == "sim" else self._wall_t0_ns
        return base + ticks * self.period_ns

    # ----------------------------------------------------------------- callbacks
    def _on_command(self, msg: JointState) -> None:
        try:
            tau = parse_torque_command(list(msg.name), list(msg.effort))
        except InvalidCommand as exc:
            with self._lock:
                self.counters["commands_rejected"] += 1
                self.last_rejection = f"command: {exc}"
            self.get_logger().warning(f"rejected torque command: {exc}", throttle_duration_sec=1.0)
            return
        stamp_ns = _stamp_ns(msg.header.stamp)
        with self._cmd_cv:
            self.counters["commands_accepted"] += 1
            self.watchdog.feed(self.sim.t_s, tau)
            self._last_cmd_stamp_ns = stamp_ns
            self._cmd_cv.notify_all()

    def _on_reset(self, msg: String) -> None:
        try:
            q, payload = parse_reset(msg.data)
            with self._cmd_cv:
                self._tick_offset += self.sim.steps
                self.sim.reset(q, payload)
                self.watchdog.reset()
                self._last_cmd_stamp_ns = None
                self.counters["resets"] += 1
                self._cmd_cv.notify_all()
        except InvalidReset as exc:
            with self._lock:
                self.counters["resets_rejected"] += 1
                self.last_rejection = f"reset: {exc}"
            self.get_logger().warning(f"rejected reset: {exc}", throttle_duration_sec=1.0)
            return
        self.get_logger().info(f"reset to q={list(q)} rad, payload={self.sim.payload_kg} kg")

    # ----------------------------------------------------------------- loop
    def _tick(self) -> None:
        """Step the sim one period under the watchdog's command and publish the new state."""
        with self._lock:
            tau = self.watchdog.command(self.sim.t_s, self.sim.velocity_rad_s())
            if self.watchdog.mode == TRACKING and self._last_cmd_stamp_ns is not None:
                # ticks between the state this command answered and the state it is applied to
                delay = max(0, round((self._state_stamp_ns() - self._last_cmd_stamp_ns) / self.period_ns))
                self.counters["commanded_steps"] += 1
                self.counters["command_delay_ticks_sum"] += delay
                self.counters["command_delay_ticks_max"] = max(self.counters["command_delay_ticks_max"], delay)
            self.sim.step(tau)
            m = self.sim.measure()
            stamp_ns = self._state_stamp_ns()
            self.counters["steps"] += 1
            self.counters["watchdog_trips"] = self.watchdog.trips
            if bool(m.saturated.any()):
                self.counters["saturated_steps"] += 1
            if self._ticker is not None:
                self.counters["deadline_misses"] = self._ticker.stats.deadline_misses
            self._update_rate()
            publish_diag = self.sim.steps % self._diag_every == 0
            diag = self._diagnostics(m, stamp_ns) if publish_diag else None
        self._publish(m, stamp_ns, diag)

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

    def _publish(self, m: Measurement, stamp_ns: int, diag: dict[str, Any] | None) -> None:
        if self.pub_clock is not None:
            self.pub_clock.publish(Clock(clock=_stamp(stamp_ns)))
        js = JointState()
        js.header.stamp = _stamp(stamp_ns)
        js.name = list(JOINT_NAMES)
        js.position = m.q_rad.tolist()
        js.velocity = m.qd_rad_s.tolist()
        js.effort = m.tau_nm.tolist()
        self.pub_joint.publish(js)
        if diag is not None:
            # Schema validation costs ~2.5 ms (jsonschema): it runs on the first report and in the
            # tests; the 100 Hz stream is only serialised (non-finite numbers still refused).
            if not self._diag_validated:
                msgs_json.validate("sea_diagnostics", diag)
                self._diag_validated = True
            self.pub_diag.publish(String(data=json.dumps(diag, allow_nan=False, separators=(",", ":"))))

    def _diagnostics(self, m: Measurement, stamp_ns: int) -> dict[str, Any]:
        return diagnostics(m, stamp_s=stamp_ns * 1e-9, mode=self.watchdog.mode, clock_mode=self.clock_mode,
                           lockstep=self.lockstep, payload_kg=self.sim.payload_kg, counters=self.counters,
                           last_rejection=self.last_rejection)

    def _run_realtime(self) -> None:
        priority = int(self._get("realtime_priority"))
        if priority > 0:
            # The executor thread must hand the GIL back quickly when the loop wakes up.
            sys.setswitchinterval(0.0005)
        outcome = set_realtime_priority(priority)
        if priority > 0 and "refused" in outcome:
            self.get_logger().warning(f"real-time loop: {outcome}")
        else:
            self.get_logger().info(f"real-time loop: {outcome}")
        self._ticker = RealtimeTicker(self.config.control_period_s, max_lag_s=self.max_lag_s)
        self._ticker.run(self._tick, self._stop.is_set)

    def _run_sim(self) -> None:
        if not self.lockstep and self.sim_speed > 0.0:
            # Paced by the wall clock at sim_speed x real time; after a stall the pacing restarts
            # (sim time does not have to catch up with the wall clock) instead of bursting steps
            # the tracker could not answer in time.
            period_s = self.config.control_period_s / self.sim_speed
            pacer = RealtimeTicker(period_s, max_lag_s=max(self.sim_max_lag_s, period_s))
            pacer.run(self._paced_tick, self._stop.is_set)
            return
        while not self._stop.is_set():
            if not self.lockstep:
                self._paced_tick()  # as fast as possible, still holding for a late tracker
                continue
            with self._cmd_cv:
                want = self._state_stamp_ns()
                deadline = time.monotonic() + self.lockstep_timeout_s
                while self._last_cmd_stamp_ns != want and not self._stop.is_set():
                    left = deadline - time.monotonic()
                    if left <= 0.0:
                        self.counters["lockstep_timeouts"] += 1
                        break
                    self._cmd_cv.wait(min(left, 0.05))
            self._tick()

    def _paced_tick(self) -> None:
        """One paced step: while commands flow, first wait (bounded) until the latest command is at
        most ``sim_max_delay_ticks`` old, so a slow tracker slows the simulation instead of being
        answered later and later."""
        if self.sim_max_delay_ticks >= 0:
            with self._cmd_cv:
                if self.watchdog.mode == TRACKING:
                    oldest_ns = self._state_stamp_ns() - self.sim_max_delay_ticks * self.period_ns
                    deadline = time.monotonic() + self.sim_wait_timeout_s
                    while (self._last_cmd_stamp_ns is not None and self._last_cmd_stamp_ns < oldest_ns
                           and not self._stop.is_set()):
                        left = deadline - time.monotonic()
                        if left <= 0.0:
                            self.counters["lockstep_timeouts"] += 1
                            break
                        self._cmd_cv.wait(left)
        self._tick()

    def _loop(self) -> None:
        try:
            if self.clock_mode == "sim" and self.lockstep:
                # The state at t = 0 must reach the tracker, or lockstep waits for an answer to a
                # message nobody received: hold until a /joint_states reader has matched.
                self.get_logger().info("lockstep: waiting for a /joint_states subscriber")
                while self.pub_joint.get_subscription_count() == 0 and not self._stop.wait(0.01):
                    pass
            with self._lock:
                m = self.sim.measure()
                stamp_ns = self._state_stamp_ns()
                diag = self._diagnostics(m, stamp_ns)
            self._publish(m, stamp_ns, diag)  # the state at t = 0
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
                f"commanded steps, {c['deadline_misses']} deadline misses, {c['watchdog_trips']} watchdog trips")

    def stop(self) -> None:
        """Stop the stepping thread and release the simulator."""
        self._stop.set()
        with self._cmd_cv:
            self._cmd_cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.sim.close()
        print(f"sea_driver_sim: {self.timing_summary()}", file=sys.stderr, flush=True)

    @property
    def failed(self) -> bool:
        return bool(getattr(self, "_failed", False))


def main(args: list[str] | None = None) -> int:
    """Entry point: configure loopback DDS, spin, exit 0 on SIGINT/SIGTERM."""
    localhost.configure()
    rclpy.init(args=args)
    node: SeaDriverNode | None = None
    code = 0
    try:
        node = SeaDriverNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node.start()
        if node.clock_mode == "realtime":
            exec_priority = int(node.get_parameter("executor_priority").value)
            outcome = set_realtime_priority(exec_priority)  # this (main) thread spins the executor
            if exec_priority > 0:
                log = node.get_logger()
                (log.warning if "refused" in outcome else log.info)(f"executor thread: {outcome}")
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (InvalidConfig, InvalidReset) as exc:
        print(f"sea_driver_sim: invalid parameter: {exc}", file=sys.stderr)
        code = 2
    except Exception:
        # SIGINT/SIGTERM during start-up invalidates the context mid-construction, and one that
        # lands inside rclpy's take_message surfaces as a RuntimeError ("Unable to convert call
        # argument") just before the signal handler shuts the context down: both are a clean stop.
        deadline = time.monotonic() + 0.5
        while rclpy.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.stop()
            if node.failed:
                code = 1
            node.destroy_node()
        rclpy.try_shutdown()
    return code
