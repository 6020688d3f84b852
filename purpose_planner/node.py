"""The planner node: serves planning requests over topics, solving off the executor thread.

Topics (docs/architecture.md, docs/graph.md):

- ``/planner/request`` (sub, ``std_msgs/String``, JSON ``planning_request.schema.json``)
- ``/planner/result`` (pub, ``std_msgs/String``, JSON ``planning_result.schema.json``): exactly one
  result per request, carrying its ``request_id``.
- ``/planner/trajectory`` (pub, ``trajectory_msgs/JointTrajectory``): every accepted plan, 1 ms
  points of :meth:`purpose_planner.plan.Plan.dense`, ``effort`` = feedforward torque (Nm),
  ``header.stamp = 0`` ("start on receipt").
- ``/planner/status`` (pub, ``std_msgs/String``, JSON ``node_status.schema.json``): periodic and on
  every change; ``state`` is ``warming_up`` while the solvers are built, then ``ready``/``busy``.

Start "current" (``"start_q_rad": "current"``): the plan starts from the newest measured
``/joint_states``, at rest. The node keeps no standing subscription to the 1 kHz stream: the
worker, when it begins such a request, creates a raw keep-last-1 subscription, waits at most
``current_state_timeout_s`` (default 0.5 s) for one state, decodes it
(:func:`purpose_ros.fast_io.decode_joint_state`) and destroys the subscription. No state in time:
result status ``no_current_state``; any measured ``|qd|`` above ``current_state_max_speed_rad_s``
(default 0.05 rad/s): status ``arm_moving`` (the plans are rest-to-rest, so the node refuses
rather than plan from rest at a pose the arm is leaving). The resolved start is checked like any
other (joint range) when the worker takes the request, so it is the state of that moment.

Concurrency: requests are validated on the executor thread (schema, then
``PlanRequest.from_dict(d).validated()``: ranges and reach) and answered at once when invalid;
valid ones go into a bounded FIFO queue (``queue_depth``, default 4) served by ONE worker
thread, one solve at a time. A request that finds the queue full is refused at once with
status ``busy``. The executor keeps spinning
while the worker solves, so the node stays responsive (status, refusals).

The ROS-free part (:class:`PlannerService`, :func:`trajectory_arrays`) is unit-tested with a
fake planner; :class:`PlannerNode` only translates messages. Start with
``python -m purpose_planner.node [--ros-args -p queue_depth:=4 ...]``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import queue
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from purpose_ros import localhost, parent_watch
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

localhost.configure()  # before rclpy: this process's DDS stays on loopback (keeps ROS_DOMAIN_ID)

import rclpy  # noqa: E402
from builtin_interfaces.msg import Duration  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

import msgs_json  # noqa: E402
from purpose_planner.errors import PlanningError  # noqa: E402
from purpose_planner.tasks import ROUTES as PLANNER_ROUTES  # noqa: E402
from purpose_robot.description import JOINT_NAMES, REFERENCE_ROBOT  # noqa: E402

LOG = logging.getLogger("purpose_planner.node")

# Parameters, declared once (ROS parameters of the node use these defaults).
DEFAULT_QUEUE_DEPTH = 4  # requests waiting behind the one being solved; more are refused "busy"
DEFAULT_STATUS_PERIOD_S = 0.5  # /planner/status period, s
DEFAULT_WARM_UP_TASKS: tuple[str, ...] = ("strong", "fast", "blend")  # solvers built at start
DEFAULT_COMPILED_SOLVER = False  # compiled fatrop passes (needs gcc, compiles once per machine)
# plans within 2 % of the grid-converged optimum (PlannerOptions.route; the library's default is
# the paper's transcription, which the re-planner keeps)
DEFAULT_PLANNER_ROUTE = "near_optimal"
WORKER_POLL_S = 0.1  # worker wakes this often to notice a stop request, s
DEFAULT_CURRENT_STATE_TIMEOUT_S = 0.5  # start "current": longest wait for a measured state, s
# start "current": largest measured |qd| per joint taken as "at rest" (the plans start at rest;
# a held arm measures ~1e-4 rad/s), rad/s
DEFAULT_CURRENT_STATE_MAX_SPEED_RAD_S = 0.05


def _replan_defaults() -> Any:
    from purpose_planner.replan import ReplanOptions

    return ReplanOptions()


_RO = _replan_defaults()
# Every parameter, declared once, with its unit and rule (purpose_ros.params; docs/parameters.md).
PARAMETERS: tuple[Param, ...] = (
    Param("queue_depth", DEFAULT_QUEUE_DEPTH,
          "requests that may wait behind the running solve (requests; more are refused 'busy')", low=0, high=100),
    Param("status_period_s", DEFAULT_STATUS_PERIOD_S, "/planner/status period (s; also /planner/replan_status's)",
          low=0.01, high=60.0, read_only=False),
    Param("warm_up_tasks", list(DEFAULT_WARM_UP_TASKS),
          "solvers built at start (task names; [''] for none)", choices=None),
    Param("compiled_solver", DEFAULT_COMPILED_SOLVER,
          "solve with the compiled fatrop passes (1.5-2x faster per iteration; a machine's first start "
          "compiles them, 2-4 min per pass for the reference arm, about 20 min for a 7-joint arm's, later "
          "starts load them from the cache)"),
    Param("planner_route", DEFAULT_PLANNER_ROUTE,
          "how a plan is made: 'near_optimal' (a finer grid per task, within 2 % of the grid-converged optimum "
          "on the 11 problems measured; for requests on the default grid, no degree, the reference arm) or "
          "'paper' (the request's grid, the paper's transcription; the re-planned requests' always; "
          "docs/planner.md 'The near-optimal route')",
          choices=PLANNER_ROUTES),
    Param("solver_cache_dir", "",
          "folder of the compiled solvers ('': $PURPOSE_CACHE_DIR or ~/.cache/purpose)"),
    Param("current_state_timeout_s", DEFAULT_CURRENT_STATE_TIMEOUT_S,
          "start 'current': longest wait for a measured /joint_states (s; then no_current_state; live: "
          "requests taken after the set)", low=1e-3, high=60.0, read_only=False),
    Param("current_state_max_speed_rad_s", DEFAULT_CURRENT_STATE_MAX_SPEED_RAD_S,
          "start 'current': largest measured |qd| per joint taken as at rest (rad/s; above: arm_moving; live: "
          "requests taken after the set)", low=0.0, high=10.0, read_only=False),
    Param("replan", False,
          "re-plan every plan's rest during its execution (issue 14; a request's replan overrides it; "
          "needs /tracker/status, listens to /planner/target, figures on /planner/replan_status)"),
    Param("replan_rate_hz", float(_RO.rate_hz), "re-plan samples per second (Hz)", low=0.1, high=200.0),
    Param("replan_lead_s", float(_RO.lead_s),
          "least time from the measured state's stamp to the splice (s): covers the solve, the "
          "transport and the gains",
          low=0.01, high=1.99),
    Param("replan_splice", str(_RO.splice),
          "'rti': 'time' (a segment starts exactly a lead after its state, its first interval shortened) or "
          "'knot' (at the first knot a lead ahead: up to one interval later)",
          choices=("time", "knot")),
    Param("replan_fallback_lead_s", float(_RO.fallback_lead_s),
          "'rti': least time from the state to the splice of a full re-solve (a moved target, steps far "
          "from feasible) (s)", low=0.05, high=5.0),
    Param("replan_method", str(_RO.method),
          "'rti' (one condensed SQP step, HPIPM; measured better) or 'full' (a converged warm re-solve)",
          choices=("full", "rti")),
    Param("replan_use_estimate", True, "re-plan with the tracker's payload and force estimate"),
    Param("replan_rti_steps", int(_RO.rti_steps),
          "'rti': most SQP steps in one sample while the step is not usable (a further one only within a "
          "quarter of the lead)", low=1, high=5),
    Param("replan_rti_u0_band_nm", float(_RO.rti_u0_band_nm),
          "'rti': a step whose QP fails with the first knot torque fixed to the feedforward in force is taken "
          "again with it free within this (Nm; 0 = never; bounds the feedforward's jump at a splice)",
          low=0.0, high=0.5),
    Param("robot_urdf", "",
          "the robot's URDF file (with robot_actuators; '' = the reference arm); plans, trajectories and "
          "joint names are the robot's; re-planning is for the reference arm only"),
    Param("robot_actuators", "", "the robot's actuator file (YAML; with robot_urdf; '' = the reference arm)"),
    log_level_param(),
)


@options_of(PARAMETERS)
@dataclass(frozen=True)
class PlannerParameters:
    """The planner node's parameters as it reads them (one field per row of ``PARAMETERS``)."""

    queue_depth: int = 4
    status_period_s: float = 0.5
    warm_up_tasks: tuple[str, ...] = ("strong", "fast", "blend")
    compiled_solver: bool = False
    planner_route: str = "near_optimal"
    solver_cache_dir: str = ""
    current_state_timeout_s: float = 0.5
    current_state_max_speed_rad_s: float = 0.05
    replan: bool = False
    replan_rate_hz: float = 20.0
    replan_lead_s: float = 0.045
    replan_splice: str = "time"
    replan_fallback_lead_s: float = 0.4
    replan_method: str = "rti"
    replan_use_estimate: bool = True
    replan_rti_steps: int = 3
    replan_rti_u0_band_nm: float = 0.2
    robot_urdf: str = ""
    robot_actuators: str = ""
    log_level: str = "info"
START_CURRENT = "current"  # the value of start_q_rad that asks for the measured state
# start "current": a measured pose this close outside the joint range (the hold's and the
# encoders' error at a limit, e.g. the upright pose q1 = pi) is taken at the limit, rad
CURRENT_RANGE_SLACK_RAD = 0.01

REQUEST_SCHEMA = "planning_request"
RESULT_SCHEMA = "planning_result"
STATUS_SCHEMA = "node_status"
MAX_REQUEST_ID_CHARS = 128  # planning_request.schema.json's maxLength of request_id


# --------------------------------------------------------------------------------------------
# ROS-free core
# --------------------------------------------------------------------------------------------


def _first_non_finite(obj: Any, path: str = "$") -> str | None:
    """JSON path of the first NaN/Infinity in a parsed structure, or None."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return path
    if isinstance(obj, dict):
        for k, v in obj.items():
            p = _first_non_finite(v, f"{path}.{k}")
            if p:
                return p
    if isinstance(obj, list):
        for i, v in enumerate(obj):
            p = _first_non_finite(v, f"{path}[{i}]")
            if p:
                return p
    return None


def _request_id_of(text: str) -> str:
    """Best-effort request_id of a request that failed validation ("" if none, too long to be
    parsed, or not a valid id: the result echoes it)."""
    if len(text) > msgs_json.MAX_TEXT_CHARS:
        return ""
    try:
        obj = json.loads(text)
    except (ValueError, TypeError, RecursionError):
        return ""
    rid = obj.get("request_id") if isinstance(obj, dict) else None
    return rid if isinstance(rid, str) and 0 < len(rid) <= MAX_REQUEST_ID_CHARS else ""


def request_text(raw: bytes, max_chars: int = msgs_json.MAX_TEXT_CHARS) -> str:
    """The ``data`` of a serialised ``std_msgs/String`` (CDR bytes, as a raw subscription takes them).

    The node takes requests raw so that bytes rclpy could not turn into a String (truncated CDR,
    which the middleware drops unseen, or a megabyte string) are refused and counted like any other
    bad request; the length is checked before anything is decoded.

    Raises:
        msgs_json.MessageError: not CDR, truncated, longer than ``max_chars``, or not UTF-8.
    """
    if len(raw) < 8 or raw[0] != 0 or raw[1] not in (0, 1):  # encapsulation: CDR big / little endian
        raise msgs_json.MessageError(REQUEST_SCHEMA, "$", f"not a CDR std_msgs/String ({len(raw)} bytes)")
    (n,) = struct.unpack_from("<I" if raw[1] else ">I", raw, 4)  # length including the final NUL
    if n > max_chars + 1:
        raise msgs_json.MessageError(REQUEST_SCHEMA, "$", f"message of {n - 1} bytes is longer than the "
                                     f"{max_chars} allowed")
    if n == 0 or 8 + n > len(raw) or raw[7 + n] != 0:
        raise msgs_json.MessageError(REQUEST_SCHEMA, "$", f"truncated std_msgs/String ({len(raw)} bytes)")
    try:
        return raw[8:7 + n].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise msgs_json.MessageError(REQUEST_SCHEMA, "$", f"not UTF-8: {exc}") from exc


def decode_request(text: str) -> dict[str, Any]:
    """Parse and schema-check a request; raise :class:`msgs_json.MessageError` naming the field.

    Non-finite numbers (NaN, Infinity), which JSON does not allow, are reported with the path of
    the field that holds them.
    """
    try:
        result: dict[str, Any] = msgs_json.decode(REQUEST_SCHEMA, text)
        return result
    except msgs_json.MessageError as exc:
        if exc.field == "$" and "non-finite" in exc.reason:
            try:
                path = _first_non_finite(json.loads(text))
            except (ValueError, RecursionError):
                path = None
            if path:
                raise msgs_json.MessageError(
                    REQUEST_SCHEMA, path, "non-finite number (NaN or Infinity)") from exc
        raise


def _json_safe(obj: Any) -> Any:
    """numpy -> lists and floats; non-finite floats -> None, so the result always encodes."""
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, bool | str) or obj is None:
        return obj
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return f if math.isfinite(f) else None
    return str(obj)


def trajectory_arrays(plan: Any) -> dict[str, np.ndarray]:
    """The plan's 1 ms dense samples as the trajectory message carries them.

    Returns:
        dict with ``t_s`` (n,) s from 0, ``q_rad``, ``qd_rad_s``, ``qdd_rad_s2``, ``tau_ff_nm``
        (n, joints). Raises :class:`PlanningError` if any sample is non-finite or times do not
        strictly increase (a plan the tracker would refuse is never published).
    """
    d = plan.dense()
    out = {
        "t_s": np.asarray(d["t"], dtype=float),
        "q_rad": np.asarray(d["q"], dtype=float),
        "qd_rad_s": np.asarray(d["qd"], dtype=float),
        "qdd_rad_s2": np.asarray(d["qdd"], dtype=float),
        "tau_ff_nm": np.asarray(d["u"], dtype=float),
    }
    n = len(out["t_s"])
    if n < 2 or not np.all(np.diff(out["t_s"]) > 0.0):
        raise PlanningError("dense plan has fewer than 2 points or non-increasing times")
    joints = out["q_rad"].shape[1] if out["q_rad"].ndim == 2 else 0
    for name, arr in out.items():
        if name != "t_s" and (arr.shape != (n, joints) or joints == 0):
            raise PlanningError(f"dense plan field {name} has shape {arr.shape}, expected ({n}, {joints or 3})")
        if not np.all(np.isfinite(arr)):
            raise PlanningError(f"dense plan field {name} has non-finite values")
    return out


class NoCurrentState(PlanningError):
    """Start "current": no measured /joint_states arrived within the timeout."""

    status = "no_current_state"


class ArmMoving(PlanningError):
    """Start "current": the measured joint speed is above the at-rest threshold."""

    status = "arm_moving"


@dataclass
class _Job:
    request_id: str
    request: Any  # PlanRequest
    received_s: float
    warm_start: bool = False
    replan: bool | None = None  # the request's "replan" (None: the node's default)
    current_fields: dict[str, Any] | None = None  # start "current": the fields, start resolved later


@dataclass
class PlannerService:
    """Validation, bounded queue and the solve loop, without ROS.

    Args:
        planner: object with ``plan(request, warm_start=None) -> Plan`` (and optionally
            ``warm_up(requests, warm_start_pass=True)``).
        publish_result: called with each result dict (already schema-valid).
        publish_trajectory: called with ``(request_id, trajectory_arrays(plan))`` for accepted plans.
        parse_request: request dict (without ``request_id``) -> PlanRequest; raises
            :class:`purpose_planner.errors.InvalidRequest` naming the field.
        queue_depth: requests that may wait behind the one being solved.
        clock: monotonic time source, s (injected in tests).
        current_state: start "current": returns the measured ``(q, qd)`` (rad, rad/s; (3,) each)
            or raises :class:`NoCurrentState`; None: such requests are invalid.
        max_start_speed_rad_s: start "current": largest measured ``|qd|`` accepted as at rest.

    Re-planning: a request with ``"warm_start": true`` is solved warm-started from the last ok
    plan of the same task, grid and degree (receding horizon: the target or start moved a
    little); without one (or if the planner declines it) it is solved cold. The result's
    ``warm_started`` says which.
    """

    planner: Any
    publish_result: Callable[[dict[str, Any]], None]
    publish_trajectory: Callable[[str, dict[str, np.ndarray]], None]
    parse_request: Callable[[dict[str, Any]], Any]
    queue_depth: int = DEFAULT_QUEUE_DEPTH
    clock: Callable[[], float] = time.monotonic
    on_change: Callable[[], None] = lambda: None
    current_state: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None
    max_start_speed_rad_s: float = DEFAULT_CURRENT_STATE_MAX_SPEED_RAD_S
    # re-planning (issue 14): called after an ok plan is published, with (request, plan), when the
    # request asks for it ("replan", default replan_default); the planner is used under planner_lock
    on_plan: Callable[[Any, Any], None] | None = None
    # the planner of the requests that will be re-planned (None: ``planner``): the re-planner's
    # real-time iterations run on the paper's transcription (planner_route)
    replan_planner: Any = None
    replan_default: bool = False
    extra_warm_up: Callable[[list[Any]], None] | None = None  # the re-plan passes, after the solvers
    planner_lock: threading.Lock = field(default_factory=threading.Lock)
    state: str = "starting"
    current_request_id: str | None = None
    warm_up_s: float = 0.0
    counters: dict[str, int] = field(
        default_factory=lambda: {"received": 0, "ok": 0, "failed": 0, "invalid": 0, "refused_busy": 0}
    )

    def __post_init__(self) -> None:
        if self.queue_depth < 0:
            raise ValueError(f"queue_depth must be >= 0, got {self.queue_depth}")
        # Outstanding = waiting + solving is at most queue_depth + 1 (counted under the lock: a
        # job is outstanding from its put until its result is published).
        self._queue: queue.Queue[_Job] = queue.Queue(maxsize=self.queue_depth + 1)
        self._outstanding = 0
        self._lock = threading.Lock()  # guards counters/state between executor and worker
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_ok_plan: dict[tuple[Any, ...], Any] = {}  # (task, grid, degree) -> Plan (worker only)

    # -- executor side ---------------------------------------------------------------------

    def submit_raw(self, raw: bytes) -> dict[str, Any] | None:
        """:meth:`submit` for the CDR bytes of a ``std_msgs/String`` (see :func:`request_text`)."""
        try:
            text = request_text(raw)
        except msgs_json.MessageError as exc:
            with self._lock:
                self.counters["received"] += 1
            return self._refuse("", "invalid_request", str(exc), field_path=exc.field)
        return self.submit(text)

    def submit(self, text: str) -> dict[str, Any] | None:
        """Validate a request; queue it, or return the immediate error/busy result (also published).

        Returns:
            The result dict if the request was answered at once, None if it was queued.
        """
        with self._lock:
            self.counters["received"] += 1
        try:
            d = decode_request(text)
        except msgs_json.MessageError as exc:
            return self._refuse(_request_id_of(text), "invalid_request", str(exc), field_path=exc.field)
        request_id = d.pop("request_id")
        warm_start = bool(d.pop("warm_start", False))  # the service's option, not the problem's
        replan_field = d.pop("replan", None)
        replan_wanted = None if replan_field is None else bool(replan_field)
        if d.get("phases") is not None:     # the re-planning loop knows the three tasks only
            if replan_wanted:
                return self._refuse(request_id, "invalid_request", "replan: not available with phases",
                                    field_path="$.replan")
            replan_wanted = False
        current_fields = None
        if d.get("start_q_rad") == START_CURRENT:  # resolved by the worker; the rest checked now
            if self.current_state is None:
                return self._refuse(request_id, "invalid_request",
                                    "start_q_rad: 'current' needs the planner node (measured /joint_states)",
                                    field_path="$.start_q_rad")
            current_fields = dict(d)
            d = {k: v for k, v in d.items() if k != "start_q_rad"}
        try:
            request = self.parse_request(d)
        except PlanningError as exc:  # InvalidRequest, InfeasibleTarget found at parse time
            return self._refuse(request_id, exc.status, str(exc))
        except (ValueError, TypeError, KeyError) as exc:
            return self._refuse(request_id, "invalid_request", f"{type(exc).__name__}: {exc}")
        with self._lock:
            full = self._outstanding >= self.queue_depth + 1
            if not full:
                self._queue.put_nowait(_Job(request_id, request, self.clock(), warm_start, replan_wanted,
                                            current_fields))
                self._outstanding += 1
        if full:
            return self._refuse(
                request_id, "busy",
                f"planner busy: one solve running and {self.queue_depth} requests queued; retry later",
            )
        self.on_change()
        return None

    def _refuse(self, request_id: str, status: str, message: str, field_path: str | None = None,
                ) -> dict[str, Any]:
        result: dict[str, Any] = {
            "request_id": request_id, "status": status, "ok": False, "message": message,
            "solve_time_s": 0.0, "metrics": {},
        }
        if field_path is not None:
            result["field"] = field_path
        with self._lock:
            self.counters["refused_busy" if status == "busy" else "invalid"] += 1
        self.publish_result(result)
        return result

    def queue_length(self) -> int:
        return self._queue.qsize()

    def status(self, node_name: str, stamp_s: float, uptime_s: float) -> dict[str, Any]:
        with self._lock:
            return {
                "node": node_name,
                "state": self.state,
                "message": {"warming_up": "building solvers", "ready": "idle, serving requests",
                            "busy": f"solving {self.current_request_id}"}.get(self.state, ""),
                "stamp_s": stamp_s,
                "uptime_s": max(uptime_s, 0.0),
                "current_request_id": self.current_request_id,
                "queue_length": self._queue.qsize(),
                "queue_depth": self.queue_depth,
                "warm_up_s": self.warm_up_s,
                "counters": dict(self.counters),
            }

    # -- worker side -----------------------------------------------------------------------

    def warm_up(self, tasks: Sequence[str]) -> None:
        """Build the solvers of the reference ``tasks`` (names; if the planner supports it); then ready."""
        self._set_state("warming_up")
        t0 = self.clock()
        warm = getattr(self.planner, "warm_up", None)
        if warm is not None and tasks:  # with the warm re-solve's pass: re-plans pay no build
            warm([self.parse_request({"task": t}) for t in tasks], warm_start_pass=True)
        if self.extra_warm_up is not None and tasks:
            self.extra_warm_up([self.parse_request({"task": t}) for t in tasks])
        self.warm_up_s = self.clock() - t0
        self._set_state("ready")

    def _set_state(self, state: str) -> None:
        with self._lock:
            self.state = state
        self.on_change()

    def process_one(self, timeout_s: float = 0.0) -> dict[str, Any] | None:
        """Solve the next queued request (waiting up to ``timeout_s``); return its result."""
        try:
            job = self._queue.get(timeout=timeout_s) if timeout_s > 0 else self._queue.get_nowait()
        except queue.Empty:
            return None
        with self._lock:
            self.current_request_id = job.request_id
            self.state = "busy"
        self.on_change()
        try:
            result = self._solve(job)
        finally:
            with self._lock:
                self._outstanding -= 1
                self.current_request_id = None
                self.state = "ready"
            self.on_change()
        return result

    def _solve(self, job: _Job) -> dict[str, Any]:
        wait_s = max(self.clock() - job.received_s, 0.0)
        result: dict[str, Any] = {
            "request_id": job.request_id, "ok": False, "solve_time_s": 0.0, "queue_wait_s": wait_s,
            "metrics": {},
        }
        task = getattr(job.request, "task", None)
        if isinstance(task, str):
            result["task"] = task
        if job.current_fields is not None:
            try:
                job.request = self._resolve_current(job.current_fields)
            except PlanningError as exc:
                result.update(status=exc.status, message=str(exc))
                return self._finish(result)
            except (ValueError, TypeError, KeyError) as exc:
                result.update(status="invalid_request", message=f"{type(exc).__name__}: {exc}")
                return self._finish(result)
        key = _warm_start_key(job.request)
        previous = self._last_ok_plan.get(key) if job.warm_start else None
        result["warm_started"] = False
        t0 = self.clock()
        wanted = self.replan_default if job.replan is None else job.replan
        planner = self.replan_planner if wanted and self.on_plan is not None and self.replan_planner else self.planner
        try:
            with self.planner_lock:
                plan = (planner.plan(job.request) if previous is None
                        else planner.plan(job.request, warm_start=previous))
        except PlanningError as exc:
            result.update(status=exc.status, message=str(exc), solve_time_s=self.clock() - t0)
            return self._finish(result)
        except Exception as exc:  # noqa: BLE001 - the worker must survive any solver failure
            LOG.exception("planner raised for request %s", job.request_id)
            result.update(status="error", message=f"{type(exc).__name__}: {exc}",
                          solve_time_s=self.clock() - t0)
            return self._finish(result)
        solve_s = float(getattr(plan, "solve_time_s", 0.0) or 0.0)
        # the planner may decline a warm start (another grid, a singular end): it says so
        result["warm_started"] = previous is not None and bool(getattr(plan, "warm_started", False))
        result["plan_wall_s"] = self.clock() - t0
        result.update(
            status=str(plan.status), message=str(plan.message) or plan.status,
            solve_time_s=solve_s if math.isfinite(solve_s) and solve_s > 0 else self.clock() - t0,
            payload_kg=float(plan.payload_kg), task=str(plan.task),
            iterations=int(getattr(plan, "iterations", 0) or 0),
            metrics=_json_safe(dict(plan.metrics)),
        )
        if hasattr(plan, "transcription"):     # (a stand-in planner's plan may have none)
            result["transcription"] = plan.transcription
        if plan.ok:
            t_build = self.clock()
            try:
                arrays = trajectory_arrays(plan)
            except PlanningError as exc:
                result.update(status="error", message=f"plan not publishable: {exc}")
                return self._finish(result)
            self.publish_trajectory(job.request_id, arrays)
            self._last_ok_plan[key] = plan
            if wanted and self.on_plan is not None:
                self.on_plan(job.request, plan)
            result.update(ok=True, n_points=len(arrays["t_s"]), trajectory_build_s=self.clock() - t_build)
        return self._finish(result)

    def _resolve_current(self, fields: dict[str, Any]) -> Any:
        """The request with start "current" replaced by the measured pose (at rest), validated.

        Raises:
            NoCurrentState: no measured state (from ``current_state``).
            ArmMoving: a measured joint speed above ``max_start_speed_rad_s``.
            InvalidRequest: the measured pose is outside the joint range (from ``parse_request``).
        """
        assert self.current_state is not None
        q, qd = self.current_state()
        q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        speed = float(np.max(np.abs(qd)))
        if not speed <= self.max_start_speed_rad_s:  # NaN is moving too
            j = int(np.nanargmax(np.abs(qd))) if np.any(np.isfinite(qd)) else 0
            raise ArmMoving(
                f"start_q_rad 'current': the arm is moving (|qd| of joint{j + 1} = {speed:.3g} rad/s > "
                f"{self.max_start_speed_rad_s:g} rad/s at rest); the plans start at rest: retry when it holds")
        if not np.all(np.isfinite(q)):
            raise NoCurrentState("start_q_rad 'current': the measured position is not finite")
        lim = getattr(getattr(self.planner, "robot", None), "limits", REFERENCE_ROBOT.limits)
        lo, hi = np.asarray(lim.q_min_rad, dtype=float), np.asarray(lim.q_max_rad, dtype=float)
        near = (q >= lo - CURRENT_RANGE_SLACK_RAD) & (q <= hi + CURRENT_RANGE_SLACK_RAD)
        q = np.where(near, np.clip(q, lo, hi), q)  # farther outside: refused by parse_request
        return self.parse_request({**fields, "start_q_rad": [float(v) for v in q]})

    def _finish(self, result: dict[str, Any]) -> dict[str, Any]:
        result["metrics"] = _strip_none(result["metrics"])
        try:
            msgs_json.validate(RESULT_SCHEMA, result)
        except msgs_json.MessageError as exc:  # a metric of unexpected shape: report, keep serving
            LOG.error("result of %s does not match its schema: %s", result["request_id"], exc)
            result.update(ok=False, status="error", message=f"internal: result invalid: {exc}", metrics={})
            result.pop("n_points", None)
        with self._lock:
            self.counters["ok" if result["ok"] else "failed"] += 1
        self.publish_result(result)
        return result

    def start(self, warm_up_tasks: Sequence[str] = ()) -> None:
        """Start the worker thread (warm-up first, then serve the queue)."""

        def run() -> None:
            try:
                self.warm_up(warm_up_tasks)
            except Exception as exc:  # noqa: BLE001 - report, keep serving (solvers build lazily)
                LOG.exception("warm-up failed")
                with self._lock:
                    self.state = "ready"
                self.warm_up_s = 0.0
                LOG.error("warm-up failed (%s); solvers will be built on first use", exc)
            while not self._stop.is_set():
                self.process_one(WORKER_POLL_S)

        self._thread = threading.Thread(target=run, name="planner-worker", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Ask the worker to stop; True if it ended within ``timeout_s`` (a solve is not interrupted)."""
        self._stop.set()
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()


def _warm_start_key(request: Any) -> tuple[Any, ...]:
    """Plans that can warm-start each other: same task, grid and degree (same NLP shape)."""
    return tuple(getattr(request, name, None) for name in ("task", "grid", "degree"))


def _strip_none(metrics: dict[str, Any]) -> dict[str, Any]:
    """Drop metrics that are None (non-finite) so the typed schema fields stay numbers."""
    return {k: v for k, v in metrics.items() if v is not None}


# --------------------------------------------------------------------------------------------
# ROS node shell
# --------------------------------------------------------------------------------------------


# Requests, results and trajectories: reliable, transient-local, depth 10 (architecture.md), so a
# late subscriber still gets the last plan and its result.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
# start "current": a short-lived reader of the 1 kHz /joint_states; best effort, so the driver's
# reliable writer never waits on or resends to it; the newest state only.
CURRENT_STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)


def to_joint_trajectory(arrays: dict[str, np.ndarray], stamp_s: float = 0.0, frame_id: str = "",
                        joint_names: Sequence[str] = JOINT_NAMES) -> JointTrajectory:
    """``trajectory_arrays`` -> ``JointTrajectory`` (the robot's joint names, effort = feedforward
    Nm; stamp 0 = start on receipt, or a re-plan's splice time with its tag in ``frame_id``)."""
    msg = JointTrajectory()
    msg.joint_names = list(joint_names)
    if stamp_s > 0.0:
        ns = round(stamp_s * 1e9)
        msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
    msg.header.frame_id = frame_id
    t_ns = np.round(arrays["t_s"] * 1e9).astype(np.int64)
    q, qd, qdd, u = (arrays[k].tolist() for k in ("q_rad", "qd_rad_s", "qdd_rad_s2", "tau_ff_nm"))
    points = []
    for i, ns in enumerate(t_ns.tolist()):
        p = JointTrajectoryPoint()
        p.positions = q[i]
        p.velocities = qd[i]
        p.accelerations = qdd[i]
        p.effort = u[i]
        p.time_from_start = Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        points.append(p)
    msg.points = points
    return msg


class PlannerNode(Node):
    """Thin ROS shell around :class:`PlannerService`.

    Parameters: the table ``PARAMETERS`` (units, ranges, choices; docs/parameters.md).
    ``make_planner(compiled, cache_dir)`` and ``parse_request(fields)`` get the planner's robot
    as a third / second argument when ``robot_urdf`` and ``robot_actuators`` name another arm.
    """

    def __init__(self, make_planner: Callable[..., Any],
                 parse_request: Callable[..., Any], node_name: str = "planner",
                 context: Any = None) -> None:
        super().__init__(node_name, context=context)
        v = self.params = build(PlannerParameters, declare_all(self, PARAMETERS), PARAMETERS)
        if v.log_level != DEFAULT_LOG_LEVEL:
            apply_log_level(self, v.log_level, logging.getLogger("purpose_planner"))
        depth, period_s = v.queue_depth, v.status_period_s
        unknown_tasks = sorted(set(t for t in v.warm_up_tasks if t) - set(DEFAULT_WARM_UP_TASKS))
        if unknown_tasks:
            raise InvalidParameter(f"parameter {node_name}:warm_up_tasks: unknown task(s) {unknown_tasks}; "
                                   f"tasks are {list(DEFAULT_WARM_UP_TASKS)}")
        tasks = [t for t in v.warm_up_tasks if t]
        compiled = v.compiled_solver
        cache_dir = v.solver_cache_dir or None
        self._current_timeout_s = v.current_state_timeout_s
        max_speed = v.current_state_max_speed_rad_s
        from purpose_planner.replan import ReplanOptions

        replan_on = v.replan
        replan_opts = ReplanOptions(rate_hz=v.replan_rate_hz, lead_s=v.replan_lead_s, method=v.replan_method,
                                    rti_steps=v.replan_rti_steps, rti_u0_band_nm=v.replan_rti_u0_band_nm,
                                    splice=v.replan_splice, fallback_lead_s=v.replan_fallback_lead_s)
        use_estimate = v.replan_use_estimate
        robot = planner_node_robot(v)
        if robot is None:
            planner = make_planner(compiled, cache_dir)
            self.joint_names: tuple[str, ...] = tuple(JOINT_NAMES)
        else:  # another robot (issue 15): its planner, its requests' sizes, its joint names
            if replan_on:
                raise InvalidParameter(f"parameter {node_name}:replan: re-planning is for the reference arm only "
                                       f"(robot_urdf {v.robot_urdf})")
            planner = make_planner(compiled, cache_dir, robot)
            parse_for_robot = parse_request
            parse_request = lambda d: parse_for_robot(d, robot)  # noqa: E731
            self.joint_names = tuple(robot.joint_names)
        planner = _with_route(planner, v.planner_route)
        # re-planning runs on the paper's transcription (a stand-in planner without routes: itself)
        replan_planner = planner._route_step() if hasattr(planner, "_route_step") else None
        self._t0_s = time.monotonic()
        self._result_pub = self.create_publisher(String, "/planner/result", LATCHED_QOS)
        self._traj_pub = self.create_publisher(JointTrajectory, "/planner/trajectory", LATCHED_QOS)
        self._status_pub = self.create_publisher(String, "/planner/status", STATUS_QOS)
        self._pub_lock = threading.Lock()
        self.service = PlannerService(
            planner=planner, publish_result=self._publish_result,
            publish_trajectory=self._publish_trajectory, parse_request=parse_request,
            queue_depth=depth, on_change=self._publish_status,
            current_state=self._measure_current_state, max_start_speed_rad_s=max_speed,
            replan_default=replan_on, replan_planner=replan_planner,
        )
        self.replanner = None
        self._replan_status_timer: Any = None
        if replan_on:
            from geometry_msgs.msg import PointStamped

            from purpose_planner.replan_loop import ReplanLoop
            from purpose_ros.fast_io import PolledSubscription

            # /tracker/status is taken by the re-plan thread itself at each sample (the newest one,
            # its age from the DDS source timestamp): through the executor's callback it reached
            # the loop 0.1 s old or more while a solve held the GIL (docs/graph.md "Re-planning")
            self._tracker_status_sub = PolledSubscription(self, String, "/tracker/status", STATUS_QOS)
            self.replanner = ReplanLoop(replan_planner or planner, replan_opts, self._publish_replan,
                                        self.service.planner_lock, use_estimate=use_estimate,
                                        poll_status=self._poll_tracker_status,
                                        wait_status=self._tracker_status_sub.wait)
            self.service.on_plan = self.replanner.start_session
            self._replan_status_pub = self.create_publisher(String, "/planner/replan_status", STATUS_QOS)
            self.create_subscription(PointStamped, "/planner/target", self._on_target, STATUS_QOS)
            self._replan_status_timer = self.create_timer(period_s, self._publish_replan_status)
            self.service.extra_warm_up = self._replan_warm_up
            self.replanner.start()
        # raw: every message reaches submit_raw, even bytes rclpy could not deserialise
        self.create_subscription(String, "/planner/request", self._on_request, LATCHED_QOS, raw=True)
        self._status_timer = self.create_timer(period_s, self._publish_status)
        # ros2 param set: the live rows of PARAMETERS take effect at once (_apply_live)
        watch_live(self, PARAMETERS, PlannerParameters, lambda: self.params, self._apply_live)
        self._closing = False
        self.service.start(tasks)
        self.get_logger().info(f"planner node up: queue depth {depth}, warming up {tasks}"
                               + (" (compiled solvers: minutes on a machine's first start)" if compiled else ""))

    def _apply_live(self, old: PlannerParameters, new: PlannerParameters) -> None:
        """A live set accepted: the status period from the next period, the start-'current'
        limits for the requests taken after it."""
        self.params = new
        if new.status_period_s != old.status_period_s:
            for timer in (self._status_timer, self._replan_status_timer):
                if timer is not None:
                    timer.timer_period_ns = round(new.status_period_s * 1e9)
        self._current_timeout_s = new.current_state_timeout_s
        self.service.max_start_speed_rad_s = new.current_state_max_speed_rad_s
        if new.log_level != old.log_level:
            apply_log_level(self, new.log_level, logging.getLogger("purpose_planner"))
        LOG.info("parameters set live: %s", {k: v for k, v in vars(new).items() if vars(old)[k] != v})

    def _measure_current_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest measured (q, qd) from /joint_states, through a subscription that lives only
        for this call (worker thread; no executor takes it). Raises :class:`NoCurrentState`."""
        from sensor_msgs.msg import JointState

        from purpose_ros.fast_io import CdrError, PolledSubscription, decode_joint_state

        t0 = time.monotonic()
        sub = PolledSubscription(self, JointState, "/joint_states", CURRENT_STATE_QOS)
        try:
            raw = None
            deadline = t0 + self._current_timeout_s
            while raw is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise NoCurrentState(
                        f"start_q_rad 'current': no /joint_states within {self._current_timeout_s:g} s "
                        "(is the driver running?)")
                if sub.wait(min(left, 0.05)):
                    raw, _ = sub.take_latest()
        finally:
            self.destroy_subscription(sub.sub)
        try:
            st = decode_joint_state(raw)
            idx = [st.name.index(j) for j in self.joint_names]
            q = np.array([st.position[i] for i in idx])
            qd = np.array([st.velocity[i] for i in idx]) if len(st.velocity) == len(st.name) else np.zeros(len(idx))
        except (CdrError, ValueError, IndexError) as exc:
            raise NoCurrentState(f"start_q_rad 'current': unusable /joint_states: {exc}") from exc
        LOG.info("start 'current': q=%s rad, |qd|max=%.2g rad/s (stamp %.3f s, %.1f ms to get it)",
                 np.round(q, 4).tolist(), float(np.max(np.abs(qd))), st.stamp_ns * 1e-9,
                 (time.monotonic() - t0) * 1e3)
        return q, qd

    def _replan_warm_up(self, requests: list[Any]) -> None:
        from purpose_planner import replan

        assert self.replanner is not None
        for req in requests:  # (the fast task: the real-time iteration's grids of its throw)
            replan.warm_up(self.replanner.planner, req, self.replanner.options.method, self.replanner.options.splice)

    def _poll_tracker_status(self) -> tuple[dict[str, Any], float, int] | None:
        """Re-plan thread: every waiting /tracker/status taken, the newest decoded: (status, its age
        since the tracker published it in wall seconds, how many were taken), or None."""
        from rclpy.serialization import deserialize_message

        take = self._tracker_status_sub.sub.handle.take_message
        newest: Any = None
        n = 0
        while (r := take(String, True)) is not None:
            newest, n = r, n + 1
        if newest is None:
            return None
        raw, info = newest
        try:
            status = json.loads(deserialize_message(raw, String).data)
        except ValueError:
            return None
        if not (isinstance(status, dict) and "stamp_s" in status):
            return None
        published_ns = int(info.get("source_timestamp") or 0)  # the publisher's wall clock, ns
        age_s = (time.time_ns() - published_ns) * 1e-9 if published_ns > 0 else 0.0
        return status, age_s, n

    def _on_target(self, msg: Any) -> None:
        if self.replanner is not None and math.isfinite(msg.point.x) and math.isfinite(msg.point.y):
            self.replanner.set_target(msg.point.x, msg.point.y)

    def _publish_replan(self, plan: Any, splice_s: float, tag: str) -> None:
        # the CDR bytes built with numpy (the rclpy message of 3400 points took 0.05-0.17 s)
        from purpose_ros import trajectory_cdr

        a = trajectory_arrays(plan)
        raw = trajectory_cdr.encode(round(splice_s * 1e9), tag, JOINT_NAMES, a["t_s"], a["q_rad"], a["qd_rad_s"],
                                    a["qdd_rad_s2"], a["tau_ff_nm"])
        self._publish(self._traj_pub, raw)

    def _publish_replan_status(self) -> None:
        if self.replanner is not None:
            self._publish(self._replan_status_pub,
                          String(data=json.dumps(_json_safe(self.replanner.stats()), allow_nan=False)))

    def _on_request(self, raw: bytes) -> None:
        self.service.submit_raw(raw)  # an immediate refusal is published and logged by _publish_result

    def _publish(self, pub: Any, msg: Any) -> None:
        with self._pub_lock:
            if self._closing or not rclpy.ok(context=self.context):
                return
            pub.publish(msg)

    def _publish_result(self, result: dict[str, Any]) -> None:
        self._publish(self._result_pub, String(data=msgs_json.encode(RESULT_SCHEMA, result)))
        if result.get("ok"):
            self.get_logger().info(
                f"request {result['request_id']!r}: ok, {result.get('n_points')} points, "
                f"solve {result['solve_time_s']:.2f} s")
        else:
            rid, status, message = result["request_id"], result["status"], result["message"]
            self.get_logger().warning(f"request {rid!r}: {status}: {message}")

    def _publish_trajectory(self, request_id: str, arrays: dict[str, np.ndarray]) -> None:
        self._publish(self._traj_pub, to_joint_trajectory(arrays, joint_names=self.joint_names))

    def _publish_status(self) -> None:
        now_s = self.get_clock().now().nanoseconds * 1e-9
        status = self.service.status(self.get_name(), now_s, time.monotonic() - self._t0_s)
        self._publish(self._status_pub, String(data=msgs_json.encode(STATUS_SCHEMA, status)))

    def shutdown_service(self) -> bool:
        """Stop publishing and the worker (2 s wait); False if a solve was still running."""
        with self._pub_lock:
            self._closing = True
        if self.replanner is not None:
            self.replanner.stop(parent_watch.orphan_grace_s(2.0))
        stopped = self.service.stop(parent_watch.orphan_grace_s(2.0))  # run_stack dead: 0.2 s
        if not stopped:  # python logging: the rosout publisher may already be gone
            LOG.warning("a solve was still running at shutdown; abandoning it")
        return stopped


def _default_parse_request(d: dict[str, Any], robot: Any = None) -> Any:
    """JSON dict -> validated PlanRequest (ranges and reach checked here, on the executor thread),
    sized by ``robot`` (None: the reference arm); another robot's request without a grid gets the
    robot's grid for its task (``arm.default_grid``: the Panda's fast task does not converge on 20)."""
    from purpose_planner.planner import PlanRequest

    if robot is None:
        return PlanRequest.from_dict(d).validated()
    if isinstance(d, dict) and "grid" not in d and "phases" not in d:
        from purpose_planner.arm import default_grid, planner_robot

        d = {**d, "grid": default_grid(planner_robot(robot), d.get("task", "strong"))}
    return PlanRequest.from_dict(d).validated(robot)


def _default_planner(compiled: bool, cache_dir: str | None, robot: Any = None) -> Any:
    from purpose_planner.planner import Planner, PlannerOptions

    options = PlannerOptions(compiled=compiled, cache_dir=cache_dir)
    return Planner(options=options) if robot is None else Planner(options=options, robot=robot)


def _with_route(planner: Any, route: str) -> Any:
    """``planner`` (a ``Planner``) on ``route`` (``PlannerOptions.route``); another object (a
    stand-in of the tests) as it is."""
    from purpose_planner.planner import Planner

    if not isinstance(planner, Planner) or planner.options.route == route:
        return planner
    return Planner(planner.robot, dataclasses.replace(planner.options, route=route), progress=planner.progress)


def planner_node_robot(p: PlannerParameters) -> Any:
    """None for the reference arm (both robot parameters empty), else the planner's robot of the
    two files (``purpose_planner.arm.planner_robot``).

    Raises:
        InvalidParameter: only one given, or a file the robot loader refuses (its message)."""
    from purpose_planner.arm import planner_robot

    model = robot_parameters(p.robot_urdf, p.robot_actuators)
    if model is None:
        return None
    arm = planner_robot(model)
    return None if arm == REFERENCE_ROBOT else arm  # the shipped reference files: the reference arm


def main(args: list[str] | None = None) -> int:
    """Spin the planner node until SIGINT/SIGTERM, then shut down cleanly (exit code 0)."""
    parent_watch.start_from_env("planner")  # started by run_stack: stop when it dies
    logging.basicConfig(level=logging.INFO, format="[planner] %(levelname)s %(message)s")
    if os.environ.get("PURPOSE_REPLAN_DEBUG"):
        logging.getLogger("purpose_planner.replan_loop").setLevel(logging.DEBUG)
    rclpy.init(args=args)
    try:
        node = PlannerNode(_default_planner, _default_parse_request)
    except InvalidParameter as exc:  # a value out of range, a wrong type, an unknown name
        return refuse_start("planner", exc)
    except (KeyboardInterrupt, ExternalShutdownException):
        # SIGINT while the node was being built (its worker may publish "ready" from inside
        # the constructor): a clean exit like any other SIGINT, not a traceback
        rclpy.try_shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)  # a worker thread may be inside CasADi: no interpreter teardown race
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    stopped = True
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stopped = node.shutdown_service()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if not stopped:
        # The DDS participant is gone; do not let interpreter teardown race a solver thread still
        # inside CasADi.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
